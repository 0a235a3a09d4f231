//! The forward pass: shape blend → joints → pose blend → kinematic chain → skinning.
//!
//! Semantics match smplx's `lbs()` and manopth exactly: joints are regressed from the
//! shaped rest vertices; the pose feature is `R − I` of the non-root joints (row-major);
//! the root rotates about joint 0; translation is added last. All arithmetic is f64.

use glam::{DMat3, DVec3};

use crate::error::{ManoError, Result};
use crate::model::HandModel;
use crate::rotation::{rodrigues, rotation_vector};

/// Whether the model's mean articulated pose is added to the given pose.
///
/// smplx calls this `flat_hand_mean` (`Flat` = `flat_hand_mean=True`). Datasets differ
/// (GRAB/TOCH and HO-3D: `Flat`; DexYCB and smplx's default: `Model`), so there is no
/// default: say which one your data uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseMean {
    /// Nothing is added: zero pose is the flat template hand.
    Flat,
    /// The model's `hands_mean` is added.
    Model,
}

/// The articulated (non-root) pose.
#[derive(Debug, Clone, PartialEq)]
pub enum Articulation {
    /// Axis-angle per non-root joint, 3(J − 1) values, radians.
    AxisAngle(Vec<f64>),
    /// Coefficients on the first k pose-PCA components (no whitening).
    Pca(Vec<f64>),
}

/// Parameters of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct HandParams {
    /// Root rotation, axis-angle (radians), about joint 0.
    pub global_orient: DVec3,
    /// Articulated pose.
    pub articulation: Articulation,
    /// Mean-pose convention (see [`PoseMean`]).
    pub mean: PoseMean,
    /// Shape coefficients (S values; fewer are zero-padded).
    pub betas: Vec<f64>,
    /// Translation added last, metres.
    pub transl: DVec3,
}

impl HandParams {
    /// The rest pose: zero rotation, zero shape, zero translation, flat mean.
    pub fn rest(model: &HandModel) -> HandParams {
        HandParams {
            global_orient: DVec3::ZERO,
            articulation: Articulation::AxisAngle(vec![0.0; model.articulated_len()]),
            mean: PoseMean::Flat,
            betas: vec![0.0; model.num_betas()],
            transl: DVec3::ZERO,
        }
    }

    /// The same hand expressed in a frame `F` where `world = R·x + t`: the posed vertices
    /// satisfy `v_F = Rᵀ (v_world − t)`. Only the root rotation and translation change;
    /// `root` is joint 0 of the model for these betas (see [`HandModel::root_joint`]),
    /// because the root rotation acts about it.
    pub fn to_frame(&self, r: DMat3, t: DVec3, root: DVec3) -> HandParams {
        let rt = r.transpose();
        HandParams {
            global_orient: rotation_vector(rt * rodrigues(self.global_orient)),
            transl: rt * (root + self.transl - t) - root,
            ..self.clone()
        }
    }

    /// The inverse of [`HandParams::to_frame`]: parameters given in frame `F` back in the
    /// world, where `world = R·x_F + t`.
    pub fn from_frame(&self, r: DMat3, t: DVec3, root: DVec3) -> HandParams {
        HandParams {
            global_orient: rotation_vector(r * rodrigues(self.global_orient)),
            transl: r * (self.transl + root) + t - root,
            ..self.clone()
        }
    }
}

/// Posed vertices and joints of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct HandOutput {
    /// Posed vertices, metres.
    pub vertices: Vec<DVec3>,
    /// The J model joints (MANO order for MANO), metres.
    pub joints: Vec<DVec3>,
}

/// Everything the forward pass computed for one frame, kept for the Jacobians.
#[derive(Debug, Clone)]
pub struct LbsState {
    /// The output.
    pub output: HandOutput,
    /// Per-joint axis-angle actually used (root first), after PCA and mean.
    pub(crate) theta: Vec<DVec3>,
    /// Per-joint local rotations.
    pub(crate) rot: Vec<DMat3>,
    /// Rest joints of the shaped hand.
    pub(crate) rest_joints: Vec<DVec3>,
    /// Vertices after shape and pose blend shapes, before skinning.
    pub(crate) v_posed: Vec<DVec3>,
    /// World rotation of each joint.
    pub(crate) g_rot: Vec<DMat3>,
    /// World position of each joint (without the final translation).
    pub(crate) g_pos: Vec<DVec3>,
    /// Whether the articulation was given as PCA coefficients (and how many).
    pub(crate) pca_len: Option<usize>,
}

/// The rest shape of a hand model for one set of shape coefficients
/// ([`HandModel::shaped`]): the shaped template vertices and the rest joints, metres.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapedHand {
    /// The shape coefficients, zero-padded to the model's S.
    betas: Vec<f64>,
    /// Template vertices after the shape blend shapes.
    v_shaped: Vec<DVec3>,
    /// Rest joints (from the regressed shape blend shapes).
    rest_joints: Vec<DVec3>,
}

impl ShapedHand {
    /// The shape coefficients (S values).
    pub fn betas(&self) -> &[f64] {
        &self.betas
    }
}

/// `vertices` at the indices in `subset` (in range) and NaN elsewhere, so that a use of an
/// unposed vertex is loud.
fn only_subset(vertices: &[DVec3], subset: &[u32]) -> Vec<DVec3> {
    let mut out = vec![DVec3::NAN; vertices.len()];
    for &i in subset {
        out[i as usize] = vertices[i as usize];
    }
    out
}

/// Dot product with four independent accumulators: the compiler can then use SIMD lanes
/// (a single running sum forces strict sequential order). The order is fixed, so results
/// are deterministic.
#[inline]
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f64; 4];
    let chunks = n / 4;
    for k in 0..chunks {
        for l in 0..4 {
            acc[l] += a[4 * k + l] * b[4 * k + l];
        }
    }
    let mut tail = 0.0;
    for k in 4 * chunks..n {
        tail += a[k] * b[k];
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

impl HandModel {
    /// Resolves the articulated axis-angle pose (3(J − 1) values) of `params`.
    pub fn articulated_pose(&self, params: &HandParams) -> Result<Vec<f64>> {
        let n = self.articulated_len();
        let mut pose = match &params.articulation {
            Articulation::AxisAngle(a) => {
                if a.len() != n {
                    return Err(ManoError::InvalidParams(format!(
                        "hand_pose has {} values, the model needs 3 × {} = {n}",
                        a.len(),
                        self.num_joints() - 1
                    )));
                }
                a.clone()
            }
            Articulation::Pca(c) => {
                let k = self.num_pca_components();
                if c.len() > k {
                    return Err(ManoError::InvalidParams(format!(
                        "{} PCA coefficients given, the model has {k} components",
                        c.len()
                    )));
                }
                let mut pose = vec![0.0; n];
                for (ci, coeff) in c.iter().enumerate() {
                    let row = &self.p.pca_components[ci * n..(ci + 1) * n];
                    for (p, r) in pose.iter_mut().zip(row) {
                        *p += coeff * r;
                    }
                }
                pose
            }
        };
        if params.mean == PoseMean::Model {
            for (p, m) in pose.iter_mut().zip(&self.p.pca_mean) {
                *p += m;
            }
        }
        Ok(pose)
    }

    fn check(&self, params: &HandParams) -> Result<()> {
        if params.betas.len() > self.num_betas() {
            return Err(ManoError::InvalidParams(format!(
                "{} betas given, the model has {}",
                params.betas.len(),
                self.num_betas()
            )));
        }
        let finite = params.global_orient.is_finite()
            && params.transl.is_finite()
            && params.betas.iter().all(|b| b.is_finite())
            && match &params.articulation {
                Articulation::AxisAngle(a) | Articulation::Pca(a) => {
                    a.iter().all(|x| x.is_finite())
                }
            };
        if !finite {
            return Err(ManoError::InvalidParams("NaN or infinite parameter".into()));
        }
        Ok(())
    }

    /// Joint 0 (the root, about which the global rotation acts) of the rest-pose hand
    /// with shape `betas`, metres.
    pub fn root_joint(&self, betas: &[f64]) -> Result<DVec3> {
        let mut p = HandParams::rest(self);
        p.betas = betas.to_vec();
        Ok(self.forward(&p)?.joints[0])
    }

    /// Posed vertices and joints of one frame.
    pub fn forward(&self, params: &HandParams) -> Result<HandOutput> {
        Ok(self.forward_state(params)?.output)
    }

    /// Forward pass over many frames, in parallel; output order matches input order.
    pub fn forward_batch(&self, params: &[HandParams]) -> Result<Vec<HandOutput>> {
        use rayon::prelude::*;
        params.par_iter().map(|p| self.forward(p)).collect()
    }

    /// The forward pass, keeping the intermediate values the Jacobians need.
    pub fn forward_state(&self, params: &HandParams) -> Result<LbsState> {
        self.forward_state_impl(params, None)
    }

    /// The forward pass for the vertices in `subset` only (the joints are complete).
    ///
    /// A fitter that observes a few hundred vertices skips the blend shapes and skinning
    /// of the rest, which dominate the cost. Vertices outside `subset` are NaN in the
    /// output, so any use of them is loud; [`LbsState::jtr`] with zero residuals there and
    /// [`LbsState::vertex_jacobian`] of subset vertices are exact. The rest joints come
    /// from the shape-blended joint regressor (`J·shapedirs`), equal to regressing the
    /// shaped vertices up to rounding. Indices past the vertex count are an error.
    pub fn forward_state_subset(&self, params: &HandParams, subset: &[u32]) -> Result<LbsState> {
        self.check_subset(subset)?;
        self.forward_state_impl(params, Some(subset))
    }

    /// The rest shape of this model with `betas` (fewer than S are zero-padded): the
    /// part of a forward pass that every frame with these betas shares. A fitter whose
    /// frames share one shape computes it once per evaluation and poses each frame with
    /// [`HandModel::forward_state_shaped`]; the result is [`forward_state_subset`]'s to
    /// the bit.
    ///
    /// [`forward_state_subset`]: HandModel::forward_state_subset
    pub fn shaped(&self, betas: &[f64]) -> Result<ShapedHand> {
        let mut p = HandParams::rest(self);
        p.betas = betas.to_vec();
        self.check(&p)?;
        let betas = self.padded_betas(&p);
        let mut v_shaped = self.p.v_template.clone();
        self.add_shape_blend(&betas, &mut v_shaped, 0..self.num_vertices() as u32);
        let rest_joints = self.regressed_rest_joints(&betas);
        Ok(ShapedHand {
            betas,
            v_shaped,
            rest_joints,
        })
    }

    /// [`HandModel::forward_state_subset`] from the rest shape `shaped` computed by
    /// [`HandModel::shaped`]; `params.betas` must be its betas (an error otherwise).
    pub fn forward_state_shaped(
        &self,
        shaped: &ShapedHand,
        params: &HandParams,
        subset: &[u32],
    ) -> Result<LbsState> {
        self.check(params)?;
        self.check_subset(subset)?;
        if self.padded_betas(params) != shaped.betas {
            return Err(ManoError::InvalidParams(
                "the frame's betas are not those of its rest shape".into(),
            ));
        }
        if shaped.v_shaped.len() != self.num_vertices()
            || shaped.rest_joints.len() != self.num_joints()
        {
            return Err(ManoError::InvalidParams(
                "the rest shape is of another model".into(),
            ));
        }
        let v_shaped = only_subset(&shaped.v_shaped, subset);
        self.pose_shaped(params, subset, v_shaped, shaped.rest_joints.clone())
    }

    /// The betas of `params`, zero-padded to S.
    fn padded_betas(&self, params: &HandParams) -> Vec<f64> {
        (0..self.num_betas())
            .map(|k| params.betas.get(k).copied().unwrap_or(0.0))
            .collect()
    }

    /// Adds the shape blend shapes of `betas` (S values) to the vertices `posed`.
    fn add_shape_blend(
        &self,
        betas: &[f64],
        v_shaped: &mut [DVec3],
        posed: impl IntoIterator<Item = u32>,
    ) {
        let s = self.num_betas();
        if betas.iter().any(|b| *b != 0.0) {
            for i in posed {
                let i = i as usize;
                let vs = &mut v_shaped[i];
                for c in 0..3 {
                    let row = &self.p.shapedirs[(i * 3 + c) * s..(i * 3 + c + 1) * s];
                    vs[c] += dot(row, betas);
                }
            }
        }
    }

    /// The rest joints through the regressor applied to the shape blend shapes once, at
    /// load (`J·shapedirs`; equal to regressing the shaped vertices up to rounding).
    fn regressed_rest_joints(&self, betas: &[f64]) -> Vec<DVec3> {
        let s = self.num_betas();
        self.joints_template
            .iter()
            .enumerate()
            .map(|(j, t)| {
                let d = &self.shapedirs_joints[j * 3 * s..(j + 1) * 3 * s];
                *t + DVec3::new(
                    dot(&d[..s], betas),
                    dot(&d[s..2 * s], betas),
                    dot(&d[2 * s..], betas),
                )
            })
            .collect()
    }

    fn check_subset(&self, subset: &[u32]) -> Result<()> {
        match subset.iter().find(|&&i| i as usize >= self.num_vertices()) {
            Some(bad) => Err(ManoError::InvalidParams(format!(
                "vertex {bad} requested, the model has {}",
                self.num_vertices()
            ))),
            None => Ok(()),
        }
    }

    fn forward_state_impl(&self, params: &HandParams, subset: Option<&[u32]>) -> Result<LbsState> {
        self.check(params)?;
        let v = self.num_vertices();
        let betas = self.padded_betas(params);

        // The vertices this pass poses (all of them unless a subset is asked for).
        let all: Vec<u32>;
        let posed: &[u32] = match subset {
            Some(sub) => sub,
            None => {
                all = (0..v as u32).collect();
                &all
            }
        };

        // 1. Shape blend shapes.
        let mut v_shaped = match subset {
            None => self.p.v_template.clone(),
            Some(sub) => only_subset(&self.p.v_template, sub),
        };
        self.add_shape_blend(&betas, &mut v_shaped, posed.iter().copied());

        // 2. Joints regressed from the shaped rest vertices (for a subset, through the
        // regressor applied to the shape blend shapes once, at load).
        let rest_joints: Vec<DVec3> = match subset {
            None => self
                .regressor_rows
                .iter()
                .map(|row| row.iter().map(|(k, w)| v_shaped[*k as usize] * *w).sum())
                .collect(),
            Some(_) => self.regressed_rest_joints(&betas),
        };
        self.pose_shaped(params, posed, v_shaped, rest_joints)
    }

    /// Steps 3–8 of the forward pass on the shaped rest vertices (NaN outside `posed`)
    /// and joints.
    fn pose_shaped(
        &self,
        params: &HandParams,
        posed: &[u32],
        v_shaped: Vec<DVec3>,
        rest_joints: Vec<DVec3>,
    ) -> Result<LbsState> {
        let nj = self.num_joints();
        let v = self.num_vertices();

        // 3. Rotations.
        let articulated = self.articulated_pose(params)?;
        let mut theta = Vec::with_capacity(nj);
        theta.push(params.global_orient);
        for k in 0..nj - 1 {
            theta.push(DVec3::new(
                articulated[3 * k],
                articulated[3 * k + 1],
                articulated[3 * k + 2],
            ));
        }
        let rot: Vec<DMat3> = theta.iter().map(|t| rodrigues(*t)).collect();

        // 4–5. Pose blend shapes from (R − I) of the non-root joints, row-major.
        let mut v_posed = v_shaped;
        if self.has_posedirs {
            let np = 9 * (nj - 1);
            let mut feature = vec![0.0; np];
            for (k, r) in rot.iter().enumerate().skip(1) {
                let m = r.transpose().to_cols_array(); // rows of R
                for (e, val) in m.iter().enumerate() {
                    let id = if e % 4 == 0 { 1.0 } else { 0.0 };
                    feature[9 * (k - 1) + e] = val - id;
                }
            }
            for &i in posed {
                let i = i as usize;
                let vp = &mut v_posed[i];
                for c in 0..3 {
                    let row = &self.p.posedirs[(i * 3 + c) * np..(i * 3 + c + 1) * np];
                    vp[c] += dot(row, &feature);
                }
            }
        }

        // 6. Kinematic chain: the root rotates about joint 0.
        let mut g_rot = Vec::with_capacity(nj);
        let mut g_pos = Vec::with_capacity(nj);
        for k in 0..nj {
            match self.p.parents[k] {
                -1 => {
                    g_rot.push(rot[k]);
                    g_pos.push(rest_joints[k]);
                }
                par => {
                    let par = par as usize;
                    g_rot.push(g_rot[par] * rot[k]);
                    g_pos.push(g_pos[par] + g_rot[par] * (rest_joints[k] - rest_joints[par]));
                }
            }
        }

        // 7–8. Linear blend skinning with the rest pose removed; translation last.
        // Every vertex is written when all are posed; a subset leaves the rest NaN.
        let mut vertices = vec![DVec3::NAN; v];
        // Each joint's rigid translation with the rest pose removed, once per joint
        // rather than once per skinning weight (the same arithmetic, so the same bits).
        let offset: Vec<DVec3> = (0..nj)
            .map(|k| g_pos[k] - g_rot[k] * rest_joints[k])
            .collect();
        for &i in posed {
            let i = i as usize;
            let mut m = DMat3::ZERO;
            let mut t = DVec3::ZERO;
            for &(k, w) in &self.skin[i] {
                let k = k as usize;
                m += g_rot[k] * w;
                t += offset[k] * w;
            }
            vertices[i] = m * v_posed[i] + t + params.transl;
        }
        let joints = g_pos.iter().map(|p| *p + params.transl).collect();
        Ok(LbsState {
            output: HandOutput { vertices, joints },
            theta,
            rot,
            rest_joints,
            v_posed,
            g_rot,
            g_pos,
            pca_len: match &params.articulation {
                Articulation::Pca(c) => Some(c.len()),
                Articulation::AxisAngle(_) => None,
            },
        })
    }

    /// The J model joints followed by the 5 fingertip vertices (thumb, index, middle,
    /// ring, pinky): J + 5 points. See [`crate::joints`] for 21-joint orders.
    pub fn joints_with_tips(&self, out: &HandOutput) -> Vec<DVec3> {
        let mut j = out.joints.clone();
        j.extend(self.p.fingertips.iter().map(|t| out.vertices[*t as usize]));
        j
    }
}
