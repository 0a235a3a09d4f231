//! TOCH fields (paper §3.1, Algorithm 1; the official code's exact behaviour).

use std::path::Path;

use glam::{DVec3, Vec3};
use rayon::prelude::*;
use toch_formats::{Array, Npz};
use toch_geom::{Mesh, RayMesh, sample_surface, winding_number};
use toch_mano::{HandModel, Side};

use crate::canonical::{CanonicalSpace, CanonicalTemplate};
use crate::error::{FieldError, Result, read_npz, write_npz};

/// Parameters of the field computation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldConfig {
    /// Correspondences with `d` above this are dropped (metres; negative `d`,
    /// penetration, is never cut). The official code applies 0.10 m at load time.
    pub cutoff_m: f32,
    /// Offset of the object self-occlusion ray's origin along the ray (metres).
    pub epsilon_m: f32,
}

impl Default for FieldConfig {
    fn default() -> Self {
        FieldConfig {
            cutoff_m: 0.10,
            epsilon_m: 1e-4,
        }
    }
}

/// Object surface points with unit normals (object frame), sampled once per object.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectPoints {
    /// Positions, metres.
    pub points: Vec<Vec3>,
    /// Unit outward normals.
    pub normals: Vec<Vec3>,
}

impl ObjectPoints {
    /// `n` area-weighted samples with face normals, deterministic in `seed`.
    pub fn sample(object: &Mesh, n: usize, seed: u64) -> Result<ObjectPoints> {
        if n == 0 {
            return Err(FieldError::Mismatch("cannot sample 0 object points".into()));
        }
        let s = sample_surface(object, n, seed)?;
        Ok(ObjectPoints {
            points: s.points,
            normals: s.normals,
        })
    }

    /// Checks sizes and normals (unit length, finite).
    pub fn validate(&self) -> Result<()> {
        if self.points.is_empty() || self.points.len() != self.normals.len() {
            return Err(FieldError::Mismatch(format!(
                "{} object points with {} normals",
                self.points.len(),
                self.normals.len()
            )));
        }
        if let Some(i) = self
            .normals
            .iter()
            .position(|n| !n.is_finite() || (n.length() - 1.0).abs() > 1e-3)
        {
            return Err(FieldError::Mismatch(format!(
                "object normal {i} is not a unit vector: {:?}",
                self.normals[i]
            )));
        }
        if self.points.iter().any(|p| !p.is_finite()) {
            return Err(FieldError::Mismatch("object points contain NaN".into()));
        }
        Ok(())
    }

    /// The set mirrored in x (x → −x), the frame TOCH uses for left hands.
    pub fn mirrored(&self) -> ObjectPoints {
        let m = |v: &Vec3| Vec3::new(-v.x, v.y, v.z);
        ObjectPoints {
            points: self.points.iter().map(m).collect(),
            normals: self.normals.iter().map(m).collect(),
        }
    }
}

/// Correspondences of a field: in all, and the frames that have at least one.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct CorrespondenceCounts {
    /// Correspondences over every frame.
    pub total: usize,
    /// Frames with at least one.
    pub frames: usize,
}

/// A TOCH field over T frames and N object points.
#[derive(Debug, Clone, PartialEq)]
pub struct TochField {
    /// Object points (object frame; mirrored in x when `mirrored`).
    pub points: Vec<Vec3>,
    /// Their unit normals.
    pub normals: Vec<Vec3>,
    /// Correspondence flags, T × N.
    pub c: Vec<Vec<bool>>,
    /// Signed distances along the ray, metres (negative: the point is inside the hand),
    /// T × N; 0 where `c` is false.
    pub d: Vec<Vec<f32>>,
    /// Canonical hand points, T × N; zero where `c` is false.
    pub y: Vec<Vec<Vec3>>,
    /// The distance cut-off used, metres.
    pub cutoff_m: f32,
    /// The canonical space `y` lives in.
    pub space: CanonicalSpace,
    /// The hand model's name.
    pub model: String,
    /// True when a left hand was mirrored into the right-hand frame (x → −x), as TOCH does.
    pub mirrored: bool,
    /// How far a fit should trust each correspondence, in [0, 1], T × N: a denoiser's own
    /// estimate (`toch_net::InferOptions::confidence`). `None`, as for every field
    /// computed from a hand, trusts each one fully. Read only where `c` holds.
    pub confidence: Option<Vec<Vec<f32>>>,
}

impl TochField {
    /// Number of frames.
    pub fn num_frames(&self) -> usize {
        self.c.len()
    }

    /// Number of object points.
    pub fn num_points(&self) -> usize {
        self.points.len()
    }

    /// How many correspondences the field holds, and in how many frames.
    pub fn correspondence_counts(&self) -> CorrespondenceCounts {
        self.c
            .iter()
            .fold(CorrespondenceCounts::default(), |acc, frame| {
                let k = frame.iter().filter(|&&c| c).count();
                CorrespondenceCounts {
                    total: acc.total + k,
                    frames: acc.frames + (k > 0) as usize,
                }
            })
    }

    /// The mean confidence of the field's correspondences, `None` when it carries no
    /// confidence or has no correspondence.
    pub fn mean_confidence(&self) -> Option<f32> {
        let conf = self.confidence.as_ref()?;
        let (mut sum, mut n) = (0.0f64, 0usize);
        for (c, w) in self.c.iter().flatten().zip(conf.iter().flatten()) {
            if *c {
                sum += *w as f64;
                n += 1;
            }
        }
        (n > 0).then(|| (sum / n as f64) as f32)
    }

    /// The confidence of point `i`'s correspondence in frame `t` (1 without
    /// [`TochField::confidence`]).
    pub fn confidence_of(&self, t: usize, i: usize) -> f32 {
        self.confidence.as_ref().map_or(1.0, |c| c[t][i])
    }

    /// The fitting targets of frame `t`: `o + d·n` where `c` holds (the hand surface point
    /// the correspondence found), else `None`.
    pub fn targets(&self, t: usize) -> Vec<Option<Vec3>> {
        (0..self.num_points())
            .map(|i| self.c[t][i].then(|| self.points[i] + self.normals[i] * self.d[t][i]))
            .collect()
    }

    /// Writes the field as `.npz`: `points` (N,3) f32, `normals` (N,3) f32, `c` (T,N) u8,
    /// `d` (T,N) f32, `y` (T,N,3) f32, `cutoff` () f32, `canonical_scale` () f64,
    /// `canonical_centre` (3,) f64, `model` (text), `mirrored` () u8, and `confidence`
    /// (T,N) f32 when the field has one.
    pub fn to_npz(&self) -> Result<Npz> {
        let (t, n) = (self.num_frames(), self.num_points());
        let fmt = |e: toch_formats::FormatError| FieldError::Mismatch(e.to_string());
        let v3 = |v: &[Vec3]| v.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>();
        let mut z = Npz::new();
        z.insert(
            "points",
            Array::from_f32(&[n, 3], &v3(&self.points)).map_err(fmt)?,
        );
        z.insert(
            "normals",
            Array::from_f32(&[n, 3], &v3(&self.normals)).map_err(fmt)?,
        );
        let c: Vec<u8> = self.c.iter().flatten().map(|b| *b as u8).collect();
        z.insert("c", Array::from_u8(&[t, n], &c).map_err(fmt)?);
        let d: Vec<f32> = self.d.iter().flatten().copied().collect();
        z.insert("d", Array::from_f32(&[t, n], &d).map_err(fmt)?);
        let y: Vec<f32> = self.y.iter().flatten().flat_map(|p| p.to_array()).collect();
        z.insert("y", Array::from_f32(&[t, n, 3], &y).map_err(fmt)?);
        z.insert(
            "cutoff",
            Array::from_f32(&[], &[self.cutoff_m]).map_err(fmt)?,
        );
        z.insert(
            "canonical_scale",
            Array::from_f64(&[], &[self.space.scale]).map_err(fmt)?,
        );
        z.insert(
            "canonical_centre",
            Array::from_f64(&[3], &self.space.centre.to_array()).map_err(fmt)?,
        );
        z.insert("model", Array::from_text(&self.model));
        z.insert(
            "mirrored",
            Array::from_u8(&[], &[self.mirrored as u8]).map_err(fmt)?,
        );
        if let Some(conf) = &self.confidence {
            let v: Vec<f32> = conf.iter().flatten().copied().collect();
            z.insert("confidence", Array::from_f32(&[t, n], &v).map_err(fmt)?);
        }
        Ok(z)
    }

    /// Writes the field atomically.
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        write_npz(&self.to_npz()?, path.as_ref())
    }

    /// The members of a field file (docs/FORMATS.md); any other member is not read.
    pub const MEMBERS: &'static [&'static str] = &[
        "points",
        "normals",
        "c",
        "d",
        "y",
        "cutoff",
        "canonical_scale",
        "canonical_centre",
        "model",
        "mirrored",
        "confidence",
    ];

    /// Reads a field file (its [`TochField::MEMBERS`] only).
    pub fn read(path: impl AsRef<Path>) -> Result<TochField> {
        let (z, name) = read_npz(path.as_ref(), Some(Self::MEMBERS))?;
        TochField::from_npz(&z, &name)
    }

    /// A field from an already-read archive (`name` is used in errors). Every shape is
    /// checked against `points` and `c` and every value must be finite.
    pub fn from_npz(z: &Npz, name: &str) -> Result<TochField> {
        let invalid = |m: String| FieldError::Invalid {
            path: name.to_string(),
            message: m,
        };
        let get = |k: &str| z.require(k).map_err(|e| invalid(e.to_string()));
        let pts = get("points")?;
        let n = match pts.shape.as_slice() {
            [n, 3] => *n,
            s => return Err(invalid(format!("`points` has shape {s:?}"))),
        };
        let t = match get("c")?.shape.as_slice() {
            [t, m] if *m == n => *t,
            s => return Err(invalid(format!("`c` has shape {s:?}, expected (T, {n})"))),
        };
        let f32s = |k: &str, shape: &[usize]| -> Result<Vec<f32>> {
            let a = get(k)?;
            a.expect_shape(shape)
                .map_err(|e| invalid(format!("`{k}`: {e}")))?;
            let v = a.to_f32().map_err(|e| invalid(format!("`{k}`: {e}")))?;
            if v.iter().any(|x| !x.is_finite()) {
                return Err(invalid(format!("`{k}` contains NaN or infinite values")));
            }
            Ok(v)
        };
        let v3 = |v: Vec<f32>| {
            v.chunks_exact(3)
                .map(|c| Vec3::new(c[0], c[1], c[2]))
                .collect::<Vec<_>>()
        };
        let points = v3(f32s("points", &[n, 3])?);
        let normals = v3(f32s("normals", &[n, 3])?);
        let c_raw = get("c")?
            .to_i64()
            .map_err(|e| invalid(format!("`c`: {e}")))?;
        let d_raw = f32s("d", &[t, n])?;
        let y_raw = v3(f32s("y", &[t, n, 3])?);
        let scalar = |k: &str| -> Result<f64> {
            let v = get(k)?
                .to_f64()
                .map_err(|e| invalid(format!("`{k}`: {e}")))?;
            v.first()
                .copied()
                .ok_or_else(|| invalid(format!("`{k}` is empty")))
        };
        let centre = get("canonical_centre")?
            .to_f64()
            .map_err(|e| invalid(e.to_string()))?;
        if centre.len() != 3 {
            return Err(invalid("`canonical_centre` must hold 3 values".into()));
        }
        let confidence = match z.get("confidence") {
            None => None,
            Some(_) => {
                let v = f32s("confidence", &[t, n])?;
                if v.iter().any(|w| !(0.0..=1.0).contains(w)) {
                    return Err(invalid("`confidence` holds values outside [0, 1]".into()));
                }
                Some(v.chunks(n.max(1)).take(t).map(<[f32]>::to_vec).collect())
            }
        };
        Ok(TochField {
            points,
            normals,
            c: c_raw
                .chunks(n.max(1))
                .take(t)
                .map(|r| r.iter().map(|x| *x != 0).collect())
                .collect(),
            d: d_raw
                .chunks(n.max(1))
                .take(t)
                .map(<[f32]>::to_vec)
                .collect(),
            y: y_raw
                .chunks(n.max(1))
                .take(t)
                .map(<[Vec3]>::to_vec)
                .collect(),
            cutoff_m: scalar("cutoff")? as f32,
            space: CanonicalSpace {
                scale: scalar("canonical_scale")?,
                centre: DVec3::from_slice(&centre),
            },
            model: get("model")?.to_text().unwrap_or_default(),
            mirrored: scalar("mirrored")? != 0.0,
            confidence,
        })
    }
}

/// Computes TOCH fields for one object and one hand model.
///
/// Per frame and object point `o` with normal `n` (Algorithm 1):
/// 1. the ray `(o, n)` is cast against the (sealed) hand; `o` is inside the hand when the
///    first hit is a back face (the ray leaves the closed surface), which shares the
///    inside test with the ray cast. Hits within 1e-5 (barycentric) of a triangle edge,
///    or closer than 1 µm, are decided by the exact winding number instead;
/// 2. inside points cast `(o, −n)`; `s` = −1 inside, +1 outside;
/// 3. a hit is kept unless the object itself is hit first from `o + ε·s·n`;
/// 4. `c = 1`, `d = s·distance`, `y` = the hit's barycentrics on the same triangle of the
///    canonical template; `d > cutoff` drops the correspondence.
///
/// Frames run in parallel; each worker refits its own copy of one BVH structure, so the
/// output is identical for any thread count.
#[derive(Debug, Clone)]
pub struct FieldComputer {
    object: RayMesh,
    points: ObjectPoints,
    template: CanonicalTemplate,
    hand_faces: Vec<[u32; 3]>,
    wrist_ring: Option<Vec<u32>>,
    hand_rest: RayMesh,
    side: Side,
    model_name: String,
    num_vertices: usize,
    config: FieldConfig,
}

impl FieldComputer {
    /// Prepares the object (object frame) and the hand model. Left-hand models are handled
    /// in the right-hand frame by mirroring object and hand (x → −x), as TOCH does.
    pub fn new(
        object: &Mesh,
        points: &ObjectPoints,
        model: &HandModel,
        config: FieldConfig,
    ) -> Result<FieldComputer> {
        points.validate()?;
        if !(config.cutoff_m > 0.0 && config.epsilon_m >= 0.0) {
            return Err(FieldError::Mismatch(format!(
                "invalid field config {config:?}"
            )));
        }
        let left = model.side() == Side::Left;
        let (object, points) = if left {
            let mirrored = Mesh::new(
                object
                    .vertices()
                    .iter()
                    .map(|v| Vec3::new(-v.x, v.y, v.z))
                    .collect(),
                object.faces().iter().map(|f| [f[0], f[2], f[1]]).collect(),
            )?;
            (mirrored, points.mirrored())
        } else {
            (object.clone(), points.clone())
        };
        let template = CanonicalTemplate::new(model)?;
        // The sealed faces in the right-hand frame: the template comes from the right-side
        // model (a left model is mirrored first, which also reverses its winding), and a
        // mirrored left hand keeps the left model's vertex order.
        let hand_faces = template.faces.clone();
        let rest: Vec<Vec3> = template
            .vertices
            .iter()
            .map(|y| template.space.from_canonical(*y).as_vec3())
            .collect();
        let hand_rest = RayMesh::new(&Mesh::new(rest, hand_faces.clone())?);
        Ok(FieldComputer {
            object: RayMesh::new(&object),
            points,
            template,
            hand_faces,
            wrist_ring: model.wrist_ring().map(<[u32]>::to_vec),
            hand_rest,
            side: model.side(),
            model_name: model.name().to_string(),
            num_vertices: model.num_vertices(),
            config,
        })
    }

    /// The object points used (in the frame the field is computed in).
    pub fn points(&self) -> &ObjectPoints {
        &self.points
    }

    /// The canonical template.
    pub fn template(&self) -> &CanonicalTemplate {
        &self.template
    }

    /// Fields of a sequence of posed hands given in the object's frame (one vertex list
    /// per frame, the model's own side and vertex order).
    pub fn compute(&self, hands: &[Vec<DVec3>]) -> Result<TochField> {
        if let Some((f, h)) = hands
            .iter()
            .enumerate()
            .find(|(_, h)| h.len() != self.num_vertices)
        {
            return Err(FieldError::Mismatch(format!(
                "frame {f} has {} hand vertices, the model has {}",
                h.len(),
                self.num_vertices
            )));
        }
        if hands.iter().flatten().any(|v| !v.is_finite()) {
            return Err(FieldError::Mismatch(
                "hand vertices contain NaN or infinite values".into(),
            ));
        }
        let frames: Vec<(Vec<bool>, Vec<f32>, Vec<Vec3>)> = hands
            .par_iter()
            .map_init(|| self.hand_rest.clone(), |bvh, hand| self.frame(bvh, hand))
            .collect::<Result<_>>()?;
        let (mut c, mut d, mut y) = (Vec::new(), Vec::new(), Vec::new());
        for (cc, dd, yy) in frames {
            c.push(cc);
            d.push(dd);
            y.push(yy);
        }
        Ok(TochField {
            points: self.points.points.clone(),
            normals: self.points.normals.clone(),
            c,
            d,
            y,
            cutoff_m: self.config.cutoff_m,
            space: self.template.space,
            model: self.model_name.clone(),
            mirrored: self.side == Side::Left,
            confidence: None,
        })
    }

    /// The sealed hand surface of one frame, in the right-hand frame.
    fn sealed_vertices(&self, hand: &[DVec3]) -> Vec<Vec3> {
        let mirror = self.side == Side::Left;
        let mut v: Vec<Vec3> = hand
            .iter()
            .map(|p| {
                let p = p.as_vec3();
                if mirror { Vec3::new(-p.x, p.y, p.z) } else { p }
            })
            .collect();
        if let Some(ring) = &self.wrist_ring {
            let c: DVec3 = ring
                .iter()
                .map(|k| v[*k as usize].as_dvec3())
                .sum::<DVec3>()
                / ring.len() as f64;
            v.push(c.as_vec3());
        }
        v
    }

    fn frame(&self, bvh: &mut RayMesh, hand: &[DVec3]) -> Result<(Vec<bool>, Vec<f32>, Vec<Vec3>)> {
        let verts = self.sealed_vertices(hand);
        bvh.update_vertices(&verts)?;
        let mut exact: Option<Mesh> = None; // built only if a ray needs the winding number
        let n = self.points.points.len();
        let (mut c, mut d, mut y) = (vec![false; n], vec![0f32; n], vec![Vec3::ZERO; n]);
        for i in 0..n {
            let (o, nrm) = (self.points.points[i], self.points.normals[i]);
            let first = bvh.ray_cast(o, nrm, f32::INFINITY);
            let inside = match &first {
                None => false,
                Some(h) => {
                    let near_edge = h.barycentric.iter().any(|b| *b < 1e-5) || h.distance < 1e-6;
                    if near_edge {
                        let m = match &exact {
                            Some(m) => m,
                            None => {
                                exact.insert(Mesh::new(verts.clone(), self.hand_faces.clone())?)
                            }
                        };
                        winding_number(m, o) > 0.5
                    } else {
                        h.back_face
                    }
                }
            };
            let (s, hit) = if inside {
                (-1.0f32, bvh.ray_cast(o, -nrm, f32::INFINITY))
            } else {
                (1.0, first)
            };
            let Some(hit) = hit else { continue };
            let dir = nrm * s;
            let eps = self.config.epsilon_m;
            if self
                .object
                .ray_hits_within(o + dir * eps, dir, hit.distance - eps)
            {
                continue; // the object is in the way
            }
            let dist = s * hit.distance;
            if dist > self.config.cutoff_m {
                continue;
            }
            c[i] = true;
            d[i] = dist;
            y[i] = self.template.point(hit.triangle, hit.barycentric).as_vec3();
        }
        Ok((c, d, y))
    }
}
