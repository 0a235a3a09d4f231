//! The interaction-sequence file shared by every crate that reads or writes motions
//! (`docs/FORMATS.md`): per-frame hand parameters and object poses, in metres, with
//! `world = R·v + t` (column vectors).

use std::path::Path;

use glam::{DMat3, DVec3};
use toch_formats::{Array, Npz};
use toch_mano::rotation::rodrigues;
use toch_mano::{Articulation, HandModel, HandParams, PoseMean, Side};

use crate::error::{FieldError, Result, read_npz, write_npz};

/// The largest |β| (in σ of the shape space) [`Sequence::check_physical`] accepts.
pub const MAX_ABS_BETA: f64 = 10.0;

/// How a tracker's `hand_pose` is written, for [`Sequence::with_standard_pose`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseConvention {
    /// Axis-angle per joint, 3(J − 1) values: this format's own.
    AxisAngle,
    /// Coefficients of the model's pose-PCA basis (the first K components).
    Pca,
}

impl PoseConvention {
    /// `axis-angle` or `pca`.
    pub fn name(&self) -> &'static str {
        match self {
            PoseConvention::AxisAngle => "axis-angle",
            PoseConvention::Pca => "pca",
        }
    }

    /// The inverse of [`PoseConvention::name`].
    pub fn parse(s: &str) -> Option<PoseConvention> {
        match s {
            "axis-angle" => Some(PoseConvention::AxisAngle),
            "pca" => Some(PoseConvention::Pca),
            _ => None,
        }
    }
}

/// A hand-object interaction sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct Sequence {
    /// Root rotation per frame, axis-angle (radians), about the model's joint 0.
    pub hand_global_orient: Vec<DVec3>,
    /// Articulated pose per frame, axis-angle, 3(J − 1) values each (no mean added).
    pub hand_pose: Vec<Vec<f64>>,
    /// Hand translation per frame, metres.
    pub hand_transl: Vec<DVec3>,
    /// Hand shape, shared by all frames.
    pub hand_betas: Vec<f64>,
    /// Which hand.
    pub side: Side,
    /// Object rotation per frame, axis-angle: world = R(orient)·v + transl.
    pub obj_global_orient: Vec<DVec3>,
    /// Object translation per frame, metres.
    pub obj_transl: Vec<DVec3>,
    /// Frames per second.
    pub fps: f64,
    /// Optional posed hand vertices per frame (world, metres), as written by fitting.
    pub hand_verts: Option<Vec<Vec<DVec3>>>,
    /// Optional posed joints (J + 5 with tips) per frame (world, metres).
    pub hand_joints: Option<Vec<Vec<DVec3>>>,
    /// Optional per-frame, per-hand-vertex contact flags from the generator.
    pub contact: Option<Array>,
    /// Optional: the name of the object the hand interacts with (the mesh's file stem),
    /// so dataset tools can find its mesh.
    pub object_name: Option<String>,
}

impl Sequence {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.hand_transl.len()
    }

    /// True for a sequence of no frames.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Checks lengths and values against each other and against `model` if given.
    pub fn validate(&self, model: Option<&HandModel>) -> Result<()> {
        let t = self.len();
        let mismatch = |m: String| FieldError::Mismatch(m);
        if t == 0 {
            return Err(mismatch("the sequence has no frames".into()));
        }
        for (name, n) in [
            ("hand_global_orient", self.hand_global_orient.len()),
            ("hand_pose", self.hand_pose.len()),
            ("obj_global_orient", self.obj_global_orient.len()),
            ("obj_transl", self.obj_transl.len()),
        ] {
            if n != t {
                return Err(mismatch(format!(
                    "{name} has {n} frames, hand_transl has {t}"
                )));
            }
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return Err(mismatch(format!("fps must be positive, got {}", self.fps)));
        }
        // NaN and infinities, named by key and frame.
        fn bad_frame(key: &str, mut frames: impl Iterator<Item = bool>) -> Result<()> {
            match frames.position(|ok| !ok) {
                Some(f) => Err(FieldError::Mismatch(format!(
                    "frame {f}: `{key}` holds NaN or infinite values"
                ))),
                None => Ok(()),
            }
        }
        for (key, v) in [
            ("hand_global_orient", &self.hand_global_orient),
            ("hand_transl", &self.hand_transl),
            ("obj_global_orient", &self.obj_global_orient),
            ("obj_transl", &self.obj_transl),
        ] {
            bad_frame(key, v.iter().map(|x| x.is_finite()))?;
        }
        bad_frame(
            "hand_pose",
            self.hand_pose
                .iter()
                .map(|p| p.iter().all(|x| x.is_finite())),
        )?;
        if !self.hand_betas.iter().all(|x| x.is_finite()) {
            return Err(mismatch("`hand_betas` holds NaN or infinite values".into()));
        }
        // The optional posed points: one list per frame, the same size in every frame.
        for (key, points) in [
            ("hand_verts", &self.hand_verts),
            ("hand_joints", &self.hand_joints),
        ] {
            let Some(points) = points else { continue };
            if points.len() != t {
                return Err(mismatch(format!(
                    "`{key}` has {} frames, the sequence {t}",
                    points.len()
                )));
            }
            let n = points[0].len();
            if let Some(f) = points.iter().position(|p| p.len() != n) {
                return Err(mismatch(format!(
                    "frame {f}: `{key}` has {} points, frame 0 has {n}",
                    points[f].len()
                )));
            }
            bad_frame(key, points.iter().map(|p| p.iter().all(|x| x.is_finite())))?;
        }
        if let Some(m) = model {
            if let Some((f, p)) = self
                .hand_pose
                .iter()
                .enumerate()
                .find(|(_, p)| p.len() != m.articulated_len())
            {
                return Err(mismatch(format!(
                    "frame {f}: `hand_pose` has {} values, the hand model needs {}",
                    p.len(),
                    m.articulated_len()
                )));
            }
            if self.hand_betas.len() > m.num_betas() {
                return Err(mismatch(format!(
                    "`hand_betas` has {} values, the hand model has {}",
                    self.hand_betas.len(),
                    m.num_betas()
                )));
            }
            if let Some(v) = &self.hand_verts
                && let Some(frame) = v.iter().find(|f| f.len() != m.num_vertices())
            {
                return Err(mismatch(format!(
                    "`hand_verts` has shape (T, {}, 3), the hand model `{}` has {} vertices: \
                     expected (T, {}, 3)",
                    frame.len(),
                    m.name(),
                    m.num_vertices(),
                    m.num_vertices()
                )));
            }
            let nj = m.num_joints();
            if let Some(j) = &self.hand_joints
                && let Some(frame) = j.iter().find(|f| f.len() != nj && f.len() != nj + 5)
            {
                return Err(mismatch(format!(
                    "`hand_joints` has shape (T, {}, 3), expected (T, {nj}, 3) or, with the \
                     fingertips, (T, {}, 3) for the hand model `{}`",
                    frame.len(),
                    nj + 5,
                    m.name()
                )));
            }
        }
        Ok(())
    }

    /// Values no hand has: shape coefficients beyond ±[`MAX_ABS_BETA`] σ (a hand several
    /// times any human's size, or a unit error). [`Sequence::validate`] checks structure;
    /// this checks plausibility, and callers may let a user override it (`--force`).
    pub fn check_physical(&self) -> Result<()> {
        if let Some((k, b)) = self
            .hand_betas
            .iter()
            .enumerate()
            .find(|(_, b)| b.abs() > MAX_ABS_BETA)
        {
            return Err(FieldError::Mismatch(format!(
                "`hand_betas`[{k}] = {b} is beyond ±{MAX_ABS_BETA} σ of the shape space: no human \
                 hand is that far from the mean"
            )));
        }
        Ok(())
    }

    /// This sequence with `hand_pose` converted from the convention a tracker wrote it in
    /// to this format's own (axis-angle, flat mean): MANO's pose-PCA coefficients (any
    /// number up to the model's components; MANO users keep 6, 12 or 45) and/or a pose
    /// relative to the model's mean (smplx's `flat_hand_mean=False`). Errors name the
    /// frame.
    pub fn with_standard_pose(
        mut self,
        model: &HandModel,
        convention: PoseConvention,
        mean: PoseMean,
    ) -> Result<Sequence> {
        if convention == PoseConvention::AxisAngle && mean == PoseMean::Flat {
            return Ok(self);
        }
        if convention == PoseConvention::Pca && model.num_pca_components() == 0 {
            return Err(FieldError::Mismatch(format!(
                "hand model `{}` has no pose-PCA basis, so `hand_pose` cannot be PCA coefficients",
                model.name()
            )));
        }
        for (f, pose) in self.hand_pose.iter_mut().enumerate() {
            let params = HandParams {
                articulation: match convention {
                    PoseConvention::AxisAngle => Articulation::AxisAngle(std::mem::take(pose)),
                    PoseConvention::Pca => Articulation::Pca(std::mem::take(pose)),
                },
                mean,
                ..HandParams::rest(model)
            };
            *pose = model
                .articulated_pose(&params)
                .map_err(|e| FieldError::Mismatch(format!("frame {f}: {e}")))?;
        }
        Ok(self)
    }

    /// The model parameters of frame `f`.
    pub fn hand_params(&self, f: usize) -> HandParams {
        HandParams {
            global_orient: self.hand_global_orient[f],
            articulation: Articulation::AxisAngle(self.hand_pose[f].clone()),
            mean: PoseMean::Flat,
            betas: self.hand_betas.clone(),
            transl: self.hand_transl[f],
        }
    }

    /// Object rotation of frame `f`.
    pub fn object_rotation(&self, f: usize) -> DMat3 {
        rodrigues(self.obj_global_orient[f])
    }

    /// The model's output for every frame (world coordinates), after checking the
    /// sequence against the model.
    fn posed(&self, model: &HandModel) -> Result<Vec<toch_mano::HandOutput>> {
        self.validate(Some(model))?;
        if model.side() != self.side {
            return Err(FieldError::Mismatch(format!(
                "the sequence is a {} hand, the model a {} hand",
                self.side.as_str(),
                model.side().as_str()
            )));
        }
        let params: Vec<HandParams> = (0..self.len()).map(|f| self.hand_params(f)).collect();
        Ok(model.forward_batch(&params)?)
    }

    /// Posed hand vertices of every frame, in world coordinates.
    pub fn hand_vertices_world(&self, model: &HandModel) -> Result<Vec<Vec<DVec3>>> {
        Ok(self.posed(model)?.into_iter().map(|o| o.vertices).collect())
    }

    /// The sequence with `hand_verts` and `hand_joints` (J + 5, fingertips included) set
    /// from `model`, in world coordinates, so any tool can score it without a hand model.
    pub fn with_posed_hand(mut self, model: &HandModel) -> Result<Sequence> {
        let outs = self.posed(model)?;
        self.hand_joints = Some(outs.iter().map(|o| model.joints_with_tips(o)).collect());
        self.hand_verts = Some(outs.into_iter().map(|o| o.vertices).collect());
        Ok(self)
    }

    /// Posed hand vertices of every frame in the object's frame: `Rᵀ (v − t)`.
    pub fn hand_vertices_object_frame(&self, model: &HandModel) -> Result<Vec<Vec<DVec3>>> {
        let world = self.hand_vertices_world(model)?;
        Ok(world
            .into_iter()
            .enumerate()
            .map(|(f, vs)| {
                let rt = self.object_rotation(f).transpose();
                let t = self.obj_transl[f];
                vs.into_iter().map(|v| rt * (v - t)).collect()
            })
            .collect())
    }

    /// The members of a sequence file that [`Sequence::from_npz`] reads (docs/FORMATS.md);
    /// any other member of the file, such as `toch_provenance`, is not read.
    pub const MEMBERS: &'static [&'static str] = &[
        "hand_global_orient",
        "hand_pose",
        "hand_transl",
        "hand_betas",
        "is_left",
        "obj_global_orient",
        "obj_transl",
        "fps",
        "hand_verts",
        "hand_joints",
        "contact",
        "object_name",
    ];

    /// Reads a sequence file (its [`Sequence::MEMBERS`] only).
    pub fn read(path: impl AsRef<Path>) -> Result<Sequence> {
        let (npz, name) = read_npz(path.as_ref(), Some(Self::MEMBERS))?;
        Self::from_npz(&npz, &name)
    }

    /// Reads a sequence from an in-memory archive; `name` is used in messages.
    pub fn from_npz(npz: &Npz, name: &str) -> Result<Sequence> {
        let invalid = |m: String| FieldError::Invalid {
            path: name.to_string(),
            message: m,
        };
        let rows = |key: &str, width: Option<usize>| -> Result<Vec<Vec<f64>>> {
            let a = npz.require(key).map_err(|e| invalid(e.to_string()))?;
            let v = a.to_f64().map_err(|e| invalid(format!("`{key}`: {e}")))?;
            match (a.shape.as_slice(), width) {
                ([t, w], Some(want)) if *w == want => {
                    Ok(v.chunks_exact(want).map(<[f64]>::to_vec).take(*t).collect())
                }
                ([t, w], None) if *w > 0 => {
                    Ok(v.chunks_exact(*w).map(<[f64]>::to_vec).take(*t).collect())
                }
                ([0, _], _) => Ok(vec![]),
                (s, Some(want)) => Err(invalid(format!(
                    "`{key}` has shape {s:?}, expected (T, {want})"
                ))),
                (s, None) => Err(invalid(format!("`{key}` has shape {s:?}, expected (T, D)"))),
            }
        };
        let vec3s = |key: &str| -> Result<Vec<DVec3>> {
            Ok(rows(key, Some(3))?
                .into_iter()
                .map(|r| DVec3::new(r[0], r[1], r[2]))
                .collect())
        };
        let scalar = |key: &str| -> Result<f64> {
            let a = npz.require(key).map_err(|e| invalid(e.to_string()))?;
            let v = a.to_f64().map_err(|e| invalid(format!("`{key}`: {e}")))?;
            if v.len() != 1 {
                return Err(invalid(format!(
                    "`{key}` must be a scalar, has shape {:?}",
                    a.shape
                )));
            }
            Ok(v[0])
        };
        let is_left = scalar("is_left")?;
        let side = if is_left == 0.0 {
            Side::Right
        } else if is_left == 1.0 {
            Side::Left
        } else {
            return Err(invalid(format!("`is_left` must be 0 or 1, got {is_left}")));
        };
        let betas = npz
            .require("hand_betas")
            .map_err(|e| invalid(e.to_string()))?;
        let points = |key: &str| -> Result<Option<Vec<Vec<DVec3>>>> {
            let Some(a) = npz.get(key) else {
                return Ok(None);
            };
            let v = a.to_f64().map_err(|e| invalid(format!("`{key}`: {e}")))?;
            match a.shape.as_slice() {
                [t, n, 3] => Ok(Some(
                    (0..*t)
                        .map(|f| {
                            (0..*n)
                                .map(|i| {
                                    DVec3::from_slice(&v[(f * n + i) * 3..(f * n + i) * 3 + 3])
                                })
                                .collect()
                        })
                        .collect(),
                )),
                s => Err(invalid(format!(
                    "`{key}` has shape {s:?}, expected (T, N, 3)"
                ))),
            }
        };
        let seq = Sequence {
            hand_global_orient: vec3s("hand_global_orient")?,
            hand_pose: rows("hand_pose", None)?,
            hand_transl: vec3s("hand_transl")?,
            hand_betas: {
                let v = betas
                    .to_f64()
                    .map_err(|e| invalid(format!("`hand_betas`: {e}")))?;
                // One shape for the whole sequence: (B,) or (1, B); per-frame rows (T, B)
                // are accepted when they are all the same, as smplx users often save them.
                match betas.shape.as_slice() {
                    [_] => v,
                    [1, _] => v,
                    [rows, b] if *b > 0 && v.chunks_exact(*b).all(|r| r == &v[..*b]) => {
                        let _ = rows;
                        v[..*b].to_vec()
                    }
                    s => {
                        return Err(invalid(format!(
                            "`hand_betas` has shape {s:?}, expected (B,): one set of shape \
                             coefficients for the sequence (rows of a (T, B) array differ)"
                        )));
                    }
                }
            },
            side,
            obj_global_orient: vec3s("obj_global_orient")?,
            obj_transl: vec3s("obj_transl")?,
            fps: scalar("fps")?,
            hand_verts: points("hand_verts")?,
            hand_joints: points("hand_joints")?,
            contact: npz.get("contact").cloned(),
            object_name: match npz.get("object_name") {
                None => None,
                Some(a) => Some(
                    a.to_text()
                        .map_err(|e| invalid(format!("`object_name`: {e}")))?,
                ),
            },
        };
        seq.validate(None).map_err(|e| invalid(e.to_string()))?;
        Ok(seq)
    }

    /// The sequence as an archive.
    pub fn to_npz(&self) -> Result<Npz> {
        let t = self.len();
        let fmt = |e: toch_formats::FormatError| FieldError::Mismatch(e.to_string());
        let flat3 = |v: &[DVec3]| v.iter().flat_map(|x| x.to_array()).collect::<Vec<f64>>();
        let mut z = Npz::new();
        z.insert(
            "hand_global_orient",
            Array::from_f64(&[t, 3], &flat3(&self.hand_global_orient)).map_err(fmt)?,
        );
        let w = self.hand_pose.first().map_or(0, Vec::len);
        let pose: Vec<f64> = self.hand_pose.iter().flatten().copied().collect();
        z.insert("hand_pose", Array::from_f64(&[t, w], &pose).map_err(fmt)?);
        z.insert(
            "hand_transl",
            Array::from_f64(&[t, 3], &flat3(&self.hand_transl)).map_err(fmt)?,
        );
        z.insert(
            "hand_betas",
            Array::from_f64(&[self.hand_betas.len()], &self.hand_betas).map_err(fmt)?,
        );
        z.insert(
            "is_left",
            Array::from_u8(&[], &[(self.side == Side::Left) as u8]).map_err(fmt)?,
        );
        z.insert(
            "obj_global_orient",
            Array::from_f64(&[t, 3], &flat3(&self.obj_global_orient)).map_err(fmt)?,
        );
        z.insert(
            "obj_transl",
            Array::from_f64(&[t, 3], &flat3(&self.obj_transl)).map_err(fmt)?,
        );
        z.insert("fps", Array::from_f64(&[], &[self.fps]).map_err(fmt)?);
        for (key, pts) in [
            ("hand_verts", &self.hand_verts),
            ("hand_joints", &self.hand_joints),
        ] {
            if let Some(p) = pts {
                let n = p.first().map_or(0, Vec::len);
                let flat: Vec<f32> = p
                    .iter()
                    .flatten()
                    .flat_map(|x| x.as_vec3().to_array())
                    .collect();
                z.insert(key, Array::from_f32(&[t, n, 3], &flat).map_err(fmt)?);
            }
        }
        if let Some(c) = &self.contact {
            z.insert("contact", c.clone());
        }
        if let Some(name) = &self.object_name {
            z.insert("object_name", Array::from_text(name));
        }
        Ok(z)
    }

    /// Writes the sequence atomically.
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        write_npz(&self.to_npz()?, path.as_ref())
    }
}
