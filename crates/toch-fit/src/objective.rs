//! The fitting objective over a window of frames, with its exact gradient.

use glam::{DVec3, Vec3};
use rayon::prelude::*;
use toch_mano::{Articulation, HandModel, HandParams, PoseMean};

/// Term weights. The defaults are the official code's (`reconstruct_grab_seq.py`), applied
/// to the same **mean**-normalised terms, so they mean the same thing:
/// `E = corr·mean‖h−t‖² + pose_velocity·mean(θ_{t+1}−θ_t)² + joint_accel·mean‖J̈‖² +
/// shape·mean(β²) + pose·mean(θ²)`, each mean over its own elements (correspondences × xyz,
/// (T−1) × pose parameters, (T−2) × joints, S, T × pose parameters).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitWeights {
    /// Correspondence term (official 20).
    pub corr: f64,
    /// Pose velocity (official 0.05).
    pub pose_velocity: f64,
    /// Joint acceleration (official 1.0).
    pub joint_accel: f64,
    /// Shape prior (official 0.001).
    pub shape: f64,
    /// Pose prior (official 0.0001).
    pub pose: f64,
    /// Data term to the input translation (mean of squared metres; not in the official
    /// code; 0 = off).
    pub input_transl: f64,
    /// Data term to the input root orientation and articulation (mean of squared radians;
    /// not in the official code; 0 = off).
    pub input_pose: f64,
}

impl Default for FitWeights {
    fn default() -> Self {
        FitWeights {
            corr: 20.0,
            pose_velocity: 0.05,
            joint_accel: 1.0,
            shape: 0.001,
            pose: 1e-4,
            input_transl: 0.0,
            input_pose: 0.0,
        }
    }
}

/// One correspondence: a point fixed on the (sealed) template surface and its target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    /// Triangle of the sealed template.
    pub triangle: u32,
    /// Barycentric coordinates on it.
    pub barycentric: [f32; 3],
    /// Where the point should be (object frame, metres).
    pub target: Vec3,
}

/// How the articulated pose is parametrised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseParam {
    /// 3(J − 1) axis-angle values per frame.
    AxisAngle,
    /// The first k pose-PCA coefficients (no mean), as the official code (k = 24).
    Pca(usize),
}

/// The objective for T frames sharing one shape. Parameter layout:
/// `[β (S) | frame 0: orient (3), transl (3), pose (P) | frame 1: … ]`.
pub struct Objective<'a> {
    pub(crate) model: &'a HandModel,
    pub(crate) faces: &'a [[u32; 3]],
    pub(crate) correspondences: &'a [Vec<Correspondence>],
    pub(crate) weights: FitWeights,
    pub(crate) pose: PoseParam,
    /// The input parameters the data terms pull toward (same layout as `x`).
    pub(crate) anchor: Option<Vec<f64>>,
}

/// Per-element factors of the mean-normalised terms.
struct TermScales {
    corr: f64,
    accel: f64,
    shape: f64,
    pose: f64,
    velocity: f64,
    input_transl: f64,
    input_pose: f64,
}

/// Cost and gradient at a point.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// Objective value.
    pub cost: f64,
    /// Its gradient.
    pub gradient: Vec<f64>,
    /// Mean squared correspondence error (m²), for reporting.
    pub corr_mse: f64,
}

impl<'a> Objective<'a> {
    /// The objective of `correspondences` (one list per frame) for `model`, whose sealed
    /// faces are `faces` (the canonical template's).
    pub fn new(
        model: &'a HandModel,
        faces: &'a [[u32; 3]],
        correspondences: &'a [Vec<Correspondence>],
        weights: FitWeights,
        pose: PoseParam,
    ) -> Objective<'a> {
        Objective {
            model,
            faces,
            correspondences,
            weights,
            pose,
            anchor: None,
        }
    }

    /// Pulls the parameters toward `x0` (the input) with the `input_*` weights.
    pub fn with_anchor(mut self, x0: Vec<f64>) -> Self {
        self.anchor = Some(x0);
        self
    }

    pub(crate) fn frames(&self) -> usize {
        self.correspondences.len()
    }

    /// Pose parameters per frame.
    pub(crate) fn pose_len(&self) -> usize {
        match self.pose {
            PoseParam::AxisAngle => self.model.articulated_len(),
            PoseParam::Pca(k) => k,
        }
    }

    /// The mean-normalisation factor of each term (weight / number of elements).
    fn scales(&self) -> TermScales {
        let (nt, s, np) = (self.frames(), self.model.num_betas(), self.pose_len());
        let w = self.weights;
        let n_corr: usize = self.correspondences.iter().map(Vec::len).sum();
        let per = |weight: f64, n: usize| if n > 0 { weight / n as f64 } else { 0.0 };
        TermScales {
            corr: per(w.corr, 3 * n_corr),
            accel: per(
                w.joint_accel,
                nt.saturating_sub(2) * self.model.num_joints(),
            ),
            shape: per(w.shape, s),
            pose: per(w.pose, nt * np),
            velocity: per(w.pose_velocity, nt.saturating_sub(1) * np),
            input_transl: if self.anchor.is_some() {
                per(w.input_transl, 3 * nt)
            } else {
                0.0
            },
            input_pose: if self.anchor.is_some() {
                per(w.input_pose, nt * (3 + np))
            } else {
                0.0
            },
        }
    }

    /// The posed vertices a correspondence point is made of, with their weights: its
    /// triangle's corners by barycentrics, the seal's centre spread over the wrist ring
    /// (the posed centre is the ring's mean).
    fn vertex_weights(&self, c: &Correspondence, mut f: impl FnMut(usize, f64)) {
        let nv = self.model.num_vertices();
        let ring = self.model.wrist_ring();
        for (&v, &b) in self.faces[c.triangle as usize].iter().zip(&c.barycentric) {
            let b = b as f64;
            if (v as usize) < nv {
                f(v as usize, b);
            } else if let Some(r) = ring {
                for k in r {
                    f(*k as usize, b / r.len() as f64);
                }
            }
        }
    }

    /// The Gauss-Newton diagonal of the Hessian at `x` (data terms through the closed-form
    /// vertex Jacobians, priors exactly), for Jacobi preconditioning.
    pub(crate) fn hessian_diagonal(&self, x: &[f64]) -> Vec<f64> {
        let (nt, s, fl, np) = (
            self.frames(),
            self.model.num_betas(),
            self.frame_len(),
            self.pose_len(),
        );
        let sc = self.scales();
        let per_frame: Vec<Vec<f64>> = (0..nt)
            .into_par_iter()
            .map(|t| {
                let mut d = vec![0.0; s + fl];
                let state = self
                    .model
                    .forward_state(&self.params(x, t))
                    .expect("sizes checked");
                let mut cache: std::collections::HashMap<usize, toch_mano::PointJacobian> =
                    std::collections::HashMap::new();
                for c in &self.correspondences[t] {
                    // Columns of ∂h/∂x for this point: Σ_k b_k ∂v_k/∂x.
                    let mut cols = vec![DVec3::ZERO; 3 + np + s];
                    self.vertex_weights(c, |v, b| {
                        let j = cache
                            .entry(v)
                            .or_insert_with(|| state.vertex_jacobian(self.model, v));
                        for (col, g) in cols.iter_mut().zip(&j.global_orient) {
                            *col += *g * b;
                        }
                        for (k, col) in j.pose.iter().enumerate() {
                            cols[3 + k] += *col * b;
                        }
                        for (k, col) in j.betas.iter().enumerate() {
                            cols[3 + np + k] += *col * b;
                        }
                    });
                    let g = 2.0 * sc.corr;
                    for a in 0..3 {
                        d[s + a] += g * cols[a].length_squared();
                        d[s + 3 + a] += g; // ∂h/∂transl is the identity
                    }
                    for k in 0..np {
                        d[s + 6 + k] += g * cols[3 + k].length_squared();
                    }
                    for k in 0..s {
                        d[k] += g * cols[3 + np + k].length_squared();
                    }
                }
                d
            })
            .collect();
        let mut diag = vec![0.0; self.len()];
        for (t, d) in per_frame.iter().enumerate() {
            for k in 0..s {
                diag[k] += d[k];
            }
            let o = s + t * fl;
            for k in 0..fl {
                diag[o + k] += d[s + k];
            }
        }
        for t in 0..nt {
            for p in 0..np {
                diag[s + t * fl + 6 + p] += 2.0 * sc.pose + 4.0 * sc.velocity;
            }
        }
        for d in diag[..s].iter_mut() {
            *d += 2.0 * sc.shape;
        }
        if self.anchor.is_some() {
            for t in 0..nt {
                let o = s + t * fl;
                for k in 0..fl {
                    diag[o + k] += 2.0
                        * if (3..6).contains(&k) {
                            sc.input_transl
                        } else {
                            sc.input_pose
                        };
                }
            }
        }
        diag
    }

    pub(crate) fn frame_len(&self) -> usize {
        6 + self.pose_len()
    }

    /// Total number of parameters.
    pub fn len(&self) -> usize {
        self.model.num_betas() + self.frames() * self.frame_len()
    }

    /// True when there is nothing to fit.
    pub fn is_empty(&self) -> bool {
        self.frames() == 0
    }

    pub(crate) fn params(&self, x: &[f64], t: usize) -> HandParams {
        let s = self.model.num_betas();
        let o = s + t * self.frame_len();
        let pose = x[o + 6..o + self.frame_len()].to_vec();
        HandParams {
            global_orient: DVec3::new(x[o], x[o + 1], x[o + 2]),
            transl: DVec3::new(x[o + 3], x[o + 4], x[o + 5]),
            articulation: match self.pose {
                PoseParam::AxisAngle => Articulation::AxisAngle(pose),
                PoseParam::Pca(_) => Articulation::Pca(pose),
            },
            mean: PoseMean::Flat,
            betas: x[..s].to_vec(),
        }
    }

    /// Cost and gradient, from one forward pass per frame (frames in parallel; the
    /// reduction order is fixed, so the result does not depend on the thread count).
    pub fn evaluate(&self, x: &[f64]) -> Evaluation {
        let (nt, s, fl, np) = (
            self.frames(),
            self.model.num_betas(),
            self.frame_len(),
            self.pose_len(),
        );
        let nj = self.model.num_joints();
        let nv = self.model.num_vertices();
        let n_corr: usize = self.correspondences.iter().map(Vec::len).sum();
        let sc = self.scales();
        let states: Vec<toch_mano::LbsState> = (0..nt)
            .into_par_iter()
            .map(|t| {
                self.model
                    .forward_state(&self.params(x, t))
                    .expect("parameters have the model's sizes")
            })
            .collect();
        // Joint accelerations and their residuals per frame.
        let mut joint_res: Vec<Vec<DVec3>> = vec![vec![DVec3::ZERO; nj]; nt];
        let mut cost_acc = 0.0;
        if nt >= 3 {
            #[allow(clippy::needless_range_loop)] // three frames are read at once
            for t in 1..nt - 1 {
                for k in 0..nj {
                    let a = states[t + 1].output.joints[k] - states[t].output.joints[k] * 2.0
                        + states[t - 1].output.joints[k];
                    cost_acc += a.length_squared();
                    let g = a * (2.0 * sc.accel);
                    joint_res[t + 1][k] += g;
                    joint_res[t][k] -= g * 2.0;
                    joint_res[t - 1][k] += g;
                }
            }
        }
        // Correspondences: residuals, scattered onto the vertices, then Jᵀr per frame.
        let per_frame: Vec<(f64, toch_mano::ParamGradient)> = (0..nt)
            .into_par_iter()
            .map(|t| {
                let verts = &states[t].output.vertices;
                let mut vres = vec![DVec3::ZERO; nv];
                let mut sq = 0.0;
                for c in &self.correspondences[t] {
                    let mut h = DVec3::ZERO;
                    self.vertex_weights(c, |v, b| h += verts[v] * b);
                    let r = h - c.target.as_dvec3();
                    sq += r.length_squared();
                    let g = r * (2.0 * sc.corr);
                    self.vertex_weights(c, |v, b| vres[v] += g * b);
                }
                (sq, states[t].jtr(self.model, &vres, Some(&joint_res[t])))
            })
            .collect();
        let mut grad = vec![0.0; self.len()];
        let mut cost_corr_sq = 0.0;
        for (t, (sq, g)) in per_frame.iter().enumerate() {
            cost_corr_sq += sq;
            let o = s + t * fl;
            grad[o..o + 3].copy_from_slice(&g.global_orient.to_array());
            grad[o + 3..o + 6].copy_from_slice(&g.transl.to_array());
            grad[o + 6..o + fl].copy_from_slice(&g.pose);
            for (gb, b) in grad[..s].iter_mut().zip(&g.betas) {
                *gb += b;
            }
        }
        // Priors and pose velocity, directly on the parameters.
        let mut cost_shape = 0.0;
        for b in 0..s {
            cost_shape += x[b] * x[b];
            grad[b] += 2.0 * sc.shape * x[b];
        }
        let (mut cost_pose, mut cost_vel) = (0.0, 0.0);
        for t in 0..nt {
            let o = s + t * fl + 6;
            for p in 0..np {
                let v = x[o + p];
                cost_pose += v * v;
                grad[o + p] += 2.0 * sc.pose * v;
                if t + 1 < nt {
                    let dv = x[o + fl + p] - v;
                    cost_vel += dv * dv;
                    grad[o + fl + p] += 2.0 * sc.velocity * dv;
                    grad[o + p] -= 2.0 * sc.velocity * dv;
                }
            }
        }
        let mut cost_input = 0.0;
        if let Some(x0) = &self.anchor {
            for t in 0..nt {
                let o = s + t * fl;
                for k in 0..fl {
                    let w = if (3..6).contains(&k) {
                        sc.input_transl
                    } else {
                        sc.input_pose
                    };
                    let r = x[o + k] - x0[o + k];
                    cost_input += w * r * r;
                    grad[o + k] += 2.0 * w * r;
                }
            }
        }
        let cost = sc.corr * cost_corr_sq
            + sc.accel * cost_acc
            + sc.shape * cost_shape
            + sc.pose * cost_pose
            + sc.velocity * cost_vel
            + cost_input;
        Evaluation {
            cost,
            gradient: grad,
            corr_mse: if n_corr > 0 {
                cost_corr_sq / n_corr as f64
            } else {
                0.0
            },
        }
    }
}
