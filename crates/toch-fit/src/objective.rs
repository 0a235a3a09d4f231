//! The fitting objective over a window of frames, with its exact gradient.

use std::borrow::Cow;

use glam::{DVec3, Vec3};
use rayon::prelude::*;
use toch_geom::SdfGrid;
use toch_mano::{Articulation, HandModel, HandParams, PoseMean};

use crate::error::FitError;

/// Term weights. [`FitWeights::official`] are the official code's
/// (`reconstruct_grab_seq.py`), applied to the same **mean**-normalised terms, so they
/// mean the same thing:
/// `E = corr·mean‖h−t‖² + pose_velocity·mean(θ_{t+1}−θ_t)² + joint_accel·mean‖J̈‖² +
/// shape·mean(β²) + pose·mean(θ²)`, each mean over its own elements (correspondences × xyz,
/// (T−1) × pose parameters, (T−2) × joints, S, T × pose parameters).
///
/// The default adds weak data terms to the input (`input_transl` 0.05, `input_pose`
/// 0.005; used only when the fit starts from the input; `input_shape`, off here, is
/// refine's). The official objective has
/// nothing that holds a frame without correspondences except the priors, whose optimum
/// there is the flat hand: a solver that converges (ours does; the official Adam did not)
/// then pulls such frames toward it. Measured on synthetic validation/training
/// sequences (gelatin box, can, banana; protocols T, R, B) with the `small` checkpoint:
/// mean MPJPE 26.9 mm with the official weights, 5.6 mm with these; fitting the noisy
/// fields without the network, 13.1 → 11.0 mm (docs/BENCHMARKS.md).
///
/// It also weights every other term by what the field observes
/// ([`FitWeights::observability`], 1e5): on ground-truth fields from the official noise
/// start, the contact frames' mean MPVPE goes from 2.4 to 0.9 mm (docs/BENCHMARKS.md).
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
    /// code; 0 = off; default 0.05).
    pub input_transl: f64,
    /// Data term to the input root orientation and articulation (mean of squared radians;
    /// not in the official code; 0 = off; default 0.005).
    pub input_pose: f64,
    /// Data term to the input shape β (mean over its S coefficients of the squared
    /// difference; not in the official code; 0 = off, the default). Without it the shape
    /// prior is the only term on β besides the correspondences, so a fit with few or none
    /// (refine's temporal fit) returns the mean shape whatever hand the input had: a
    /// root-relative error of several millimetres for a hand far from the mean. Off by
    /// default because a field that is right knows the shape better than an input may:
    /// from a start with a wrong shape, the observability weighting does not release the
    /// coefficients whose effect the pose can mimic, and a fit to the true field kept
    /// the wrong ones (2.2 → 3.4 mm MPJPE at 0.1). `refine`, whose fields come from the
    /// input hand, turns it on.
    pub input_shape: f64,
    /// Penetration of the object: mean over frames × hand vertices of the squared depth
    /// (m²) of vertices inside it, from the object's sampled signed distance (not in the
    /// official code; 0 = off; needs the object, see
    /// [`fit_sequence_with_object`](crate::fit_sequence_with_object)).
    pub penetration: f64,
    /// Contact while the object is carried: mean over the contact frames × hand vertices
    /// of the Geman–McClure cost σ²·h²/(σ² + h²) of each vertex's height h above the
    /// object's surface, h clamped to [0, 3σ], σ = [`FitWeights::contact_scale_m`] (not
    /// in the official code; 0 = off; needs the object). A carried object is touched, so
    /// the vertices a few millimetres from it are pulled onto it; those 3σ or more away
    /// are not pulled at all. The contact frames are those where the object moves
    /// ([`hold_segments`](crate::hold_segments) with the default settings), never the
    /// approach, so the hand is not snapped to an object it has not reached.
    pub contact: f64,
    /// Scale σ of the contact term (metres; default 3 mm; a fit refuses more than
    /// [`OBJECT_GRID_MARGIN_M`](crate::OBJECT_GRID_MARGIN_M)/3, so that the term's reach
    /// 3σ stays within the object's grid): its pull peaks at h = σ/√3 and falls to 12 %
    /// of that at 3σ, beyond which it is 0.
    pub contact_scale_m: f64,
    /// Scale σ of a robust correspondence term (metres; 0 = the official squared error):
    /// each squared residual s costs the Geman–McClure σ²·s/(σ² + s) instead, the same
    /// for s ≪ σ² and at most σ², so a correspondence whose template point is wrong by
    /// several σ stops pulling while the right ones still do.
    pub corr_scale_m: f64,
    /// Observability weighting λ (dimensionless; 0 = off, fixed weights as in the official
    /// code; default 1e5). Every term that is not the correspondence term pulls a hand
    /// the field sees away from the field: the data terms toward the noisy input, the
    /// priors toward the flat hand and the mean shape, the temporal terms toward a
    /// smoother motion than the true one. So each is scaled, per frame and parameter, by
    /// `1 / (1 + λ·C/H)`: `H` is the term's own curvature there and `C` the information
    /// the correspondences carry about the parameter with the others free (the marginal
    /// `1/[(C_b + D)⁻¹]_kk − D_kk` of the frame's Gauss–Newton block `C_b` over every
    /// correspondence at the start, `D` the other terms' curvature; computed twice, the
    /// second time with `D` at the first round's gains). For the input and pose terms
    /// the parameter is one of the frame's; for the pose velocity the mean of its two
    /// frames; for the shape prior the shared β; for the joint accelerations the frame's
    /// translation (the least of the three frames the acceleration spans).
    /// A parameter the field does not see (`C = 0`) keeps every term at full weight; one
    /// that the correspondences hold λ times more strongly than a term does has that
    /// term halved. The scales are fixed when the objective is built, so the objective
    /// stays one smooth function. Trusting the field is right when the field is right:
    /// keep it 0 for fields that are not (refine's default).
    pub observability: f64,
}

impl Default for FitWeights {
    fn default() -> Self {
        FitWeights {
            input_transl: 0.05,
            input_pose: 0.005,
            observability: 1e5,
            ..FitWeights::official()
        }
    }
}

impl FitWeights {
    /// Every weight by its name (the names of the JSON form and of the CLI's
    /// `--weight NAME=VALUE`), in declaration order.
    pub fn named(&self) -> [(&'static str, f64); 13] {
        [
            ("corr", self.corr),
            ("pose_velocity", self.pose_velocity),
            ("joint_accel", self.joint_accel),
            ("shape", self.shape),
            ("pose", self.pose),
            ("input_transl", self.input_transl),
            ("input_pose", self.input_pose),
            ("input_shape", self.input_shape),
            ("penetration", self.penetration),
            ("contact", self.contact),
            ("contact_scale_m", self.contact_scale_m),
            ("corr_scale_m", self.corr_scale_m),
            ("observability", self.observability),
        ]
    }

    /// Sets the weight called `name` (see [`FitWeights::named`]) after checking it.
    pub fn set(&mut self, name: &str, value: f64) -> Result<(), FitError> {
        check_weight(name, value)?;
        let slot = match name {
            "corr" => &mut self.corr,
            "pose_velocity" => &mut self.pose_velocity,
            "joint_accel" => &mut self.joint_accel,
            "shape" => &mut self.shape,
            "pose" => &mut self.pose,
            "input_transl" => &mut self.input_transl,
            "input_pose" => &mut self.input_pose,
            "input_shape" => &mut self.input_shape,
            "penetration" => &mut self.penetration,
            "contact" => &mut self.contact,
            "contact_scale_m" => &mut self.contact_scale_m,
            "corr_scale_m" => &mut self.corr_scale_m,
            "observability" => &mut self.observability,
            _ => {
                let known: Vec<&str> = self.named().iter().map(|(n, _)| *n).collect();
                return Err(FitError::Mismatch(format!(
                    "unknown fitting weight `{name}` (known: {})",
                    known.join(", ")
                )));
            }
        };
        *slot = value;
        Ok(())
    }

    /// Applies `NAME=VALUE` (as `--weight` takes it), checking both.
    pub fn assign(&mut self, assignment: &str) -> Result<(), FitError> {
        let (name, value) = assignment.split_once('=').ok_or_else(|| {
            FitError::Mismatch(format!(
                "a fitting weight is given as NAME=VALUE, not `{assignment}`"
            ))
        })?;
        let name = name.trim();
        let value: f64 = value.trim().parse().map_err(|_| {
            FitError::Mismatch(format!(
                "the fitting weight `{name}` must be a number, not `{}`",
                value.trim()
            ))
        })?;
        self.set(name, value)
    }

    /// Whether a data term to the input (translation, pose, shape) is on.
    pub fn uses_input(&self) -> bool {
        self.input_transl > 0.0 || self.input_pose > 0.0 || self.input_shape > 0.0
    }

    /// Whether a term that needs the object (penetration, contact) is on.
    pub fn uses_object(&self) -> bool {
        self.penetration > 0.0 || self.contact > 0.0
    }

    /// Refuses a weight that is NaN, infinite or negative, naming it.
    pub fn validate(&self) -> Result<(), FitError> {
        self.named()
            .iter()
            .try_for_each(|(name, value)| check_weight(name, *value))
    }

    /// The official objective alone: no data terms to the input, no penetration term.
    pub fn official() -> FitWeights {
        FitWeights {
            corr: 20.0,
            pose_velocity: 0.05,
            joint_accel: 1.0,
            shape: 0.001,
            pose: 1e-4,
            input_transl: 0.0,
            input_pose: 0.0,
            input_shape: 0.0,
            penetration: 0.0,
            contact: 0.0,
            contact_scale_m: 0.003,
            corr_scale_m: 0.0,
            observability: 0.0,
        }
    }
}

/// Per parameter, the information a curvature block `c` (n × n, row-major, symmetric
/// positive semi-definite) carries about it when the others are free, regularised by the
/// diagonal `d` (the other terms' curvatures): `1/[(C + D)⁻¹]_kk − d_k`, at least 0. It
/// is at most `C_kk`, and small for a parameter whose effect others can mimic.
fn marginal_information(c: &[f64], d: &[f64], n: usize) -> Vec<f64> {
    use faer::linalg::solvers::DenseSolveCore;
    let top = (0..n).map(|k| c[k * n + k] + d[k]).fold(0.0, f64::max);
    // A floor keeps C + D invertible where nothing else curves a direction.
    let dk: Vec<f64> = d.iter().map(|v| v.max(top * 1e-12).max(1e-300)).collect();
    let a = faer::Mat::<f64>::from_fn(n, n, |p, q| c[p * n + q] + if p == q { dk[p] } else { 0.0 });
    match a.llt(faer::Side::Lower) {
        Ok(llt) => {
            let inv = llt.inverse();
            (0..n)
                .map(|k| (1.0 / inv[(k, k)] - dk[k]).clamp(0.0, c[k * n + k]))
                .collect()
        }
        // Only with non-finite input: the diagonal.
        Err(_) => (0..n).map(|k| c[k * n + k]).collect(),
    }
}

/// The contact term's cost of one vertex at height `h` above the surface (metres;
/// negative inside) and its derivative: the Geman–McClure ρ(u) = σ²u²/(σ² + u²) of u = h
/// clamped to [0, 3σ], less ρ(3σ). So the cost is 0 for vertices 3σ or more away, at
/// most −0.9σ² at the surface and inside, and continuous everywhere: a vertex that
/// leaves the object's grid (at least 1 cm away, more than 3σ for σ ≤ 3.3 mm) changes
/// nothing ([`crate::fit_sequence_with_object`] refuses a larger σ). The pull peaks at
/// h = σ/√3.
pub(crate) fn contact_well(h: f64, sigma: f64) -> (f64, f64) {
    let k = sigma * sigma;
    if k <= 0.0 {
        return (0.0, 0.0);
    }
    let reach = 3.0 * sigma;
    let gm = |u: f64| k * u * u / (k + u * u);
    let u = h.clamp(0.0, reach);
    let drho = if h > 0.0 && h < reach {
        let q = k + h * h;
        2.0 * k * k * h / (q * q)
    } else {
        0.0
    };
    (gm(u) - gm(reach), drho)
}

/// A weight must be finite and ≥ 0.
fn check_weight(name: &str, value: f64) -> Result<(), FitError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(FitError::Mismatch(format!(
            "the fitting weight `{name}` must be a finite number ≥ 0, not {value}"
        )))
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
    /// How much it counts, in [0, 1]: its squared residual is multiplied by this
    /// (1 for a fully trusted correspondence; see [`toch_field::TochField::confidence`]).
    /// The term stays a mean over the correspondences' number, so a set of uncertain
    /// correspondences pulls less in all than as many certain ones.
    pub weight: f32,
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
    /// Borrowed as given; owned once [`Objective::retain_within`] has dropped some.
    pub(crate) correspondences: Cow<'a, [Vec<Correspondence>]>,
    pub(crate) weights: FitWeights,
    pub(crate) pose: PoseParam,
    /// The input parameters the data terms pull toward (same layout as `x`).
    pub(crate) anchor: Option<Vec<f64>>,
    /// Per frame, the vertices its correspondences are made of (sorted): the only ones a
    /// forward pass needs to pose.
    pub(crate) observed: Vec<Vec<u32>>,
    /// Per frame, each correspondence's posed vertices and weights (see
    /// [`Objective::vertex_weights`]), flattened once.
    stencils: Vec<Stencils>,
    /// The object's signed distance in the fitting frame, and whether that frame is the
    /// x-mirror of the grid's (left hands are fitted mirrored).
    object: Option<(&'a SdfGrid, bool)>,
    /// Per frame, whether the contact term applies there (empty: nowhere).
    contact_frames: Vec<bool>,
    /// Observability gains (see [`FitWeights::observability`]), `None` when off.
    gains: Option<Gains>,
}

/// Per-parameter factors (the layout of `x`) of the terms the observability weighting
/// scales, fixed when the objective is built so that it stays one smooth function.
#[derive(Debug, Clone)]
struct Gains {
    /// Of the data terms to the input (frame parameters, and the shape).
    input: Vec<f64>,
    /// Of the shape prior (shape entries) and the pose prior (pose entries).
    prior: Vec<f64>,
    /// Of the pose velocity between frame t and t + 1, at frame t's pose entries.
    velocity: Vec<f64>,
    /// Of the acceleration of joint k centred at frame t, at `t * joints + k`.
    accel: Vec<f64>,
}

/// Per correspondence of one frame, the (vertex, weight) pairs its point is made of.
struct Stencils {
    /// Where correspondence k's pairs start in `pairs` (one more entry than points).
    starts: Vec<usize>,
    pairs: Vec<(u32, f64)>,
}

impl Stencils {
    /// No correspondences yet.
    fn new() -> Self {
        Stencils {
            starts: vec![0],
            pairs: Vec::new(),
        }
    }

    fn iter(&self) -> impl Iterator<Item = &[(u32, f64)]> {
        self.starts.windows(2).map(|w| &self.pairs[w[0]..w[1]])
    }

    /// The vertices (sorted, each once) of a model with `n` vertices that the pairs use.
    fn vertices(&self, n: usize) -> Vec<u32> {
        let mut seen = vec![false; n];
        for &(v, _) in &self.pairs {
            seen[v as usize] = true;
        }
        (0..n as u32).filter(|&v| seen[v as usize]).collect()
    }
}

/// Where a correspondence's template point is on the posed vertices `verts`, from its
/// stencil `pairs`.
fn posed_point(verts: &[DVec3], pairs: &[(u32, f64)]) -> DVec3 {
    pairs.iter().map(|&(v, b)| verts[v as usize] * b).sum()
}

/// The Gauss-Newton approximation of the Hessian's diagonal blocks: one dense block per
/// frame over `[orient | transl | pose]` and one over the shape, row-major. The temporal
/// terms contribute their diagonal blocks; their couplings between frames (and the
/// shape–frame couplings) are left out.
pub(crate) struct HessianBlocks {
    /// S × S.
    pub(crate) shape: Vec<f64>,
    /// One (6 + P) × (6 + P) block per frame.
    pub(crate) frames: Vec<Vec<f64>>,
}

/// Which terms [`Objective::gauss_newton_blocks`] sums.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BlockTerms {
    /// Every term, the correspondences on a stride (the preconditioner).
    All,
    /// The correspondence term alone, every correspondence (what the field observes).
    Correspondences,
    /// Every term but the correspondences.
    Others,
}

/// Correspondences per frame the preconditioner looks at (an even stride through the
/// frame's list, reweighted to the full count): a preconditioner need not be exact, and
/// this keeps its cost a small part of a fit.
/// Frames whose LBS states [`Objective::evaluate`] holds at once.
const EVALUATE_BLOCK_FRAMES: usize = 256;

const PRECONDITIONER_POINTS: usize = 96;

/// Per-element factors of the mean-normalised terms.
struct TermScales {
    corr: f64,
    accel: f64,
    shape: f64,
    pose: f64,
    velocity: f64,
    input_transl: f64,
    input_pose: f64,
    input_shape: f64,
    penetration: f64,
    contact: f64,
}

impl TermScales {
    /// The input data term's factor for parameter `k` of a frame (`[orient | transl |
    /// pose]`): translation or rotation.
    fn input(&self, k: usize) -> f64 {
        if (3..6).contains(&k) {
            self.input_transl
        } else {
            self.input_pose
        }
    }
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
        let mut objective = Objective {
            model,
            faces,
            correspondences: Cow::Borrowed(correspondences),
            weights,
            pose,
            anchor: None,
            observed: Vec::new(),
            stencils: Vec::new(),
            object: None,
            contact_frames: Vec::new(),
            gains: None,
        };
        for frame in correspondences {
            let mut st = Stencils::new();
            for c in frame {
                objective.vertex_weights(c, |v, b| st.pairs.push((v as u32, b)));
                st.starts.push(st.pairs.len());
            }
            objective.observed.push(st.vertices(model.num_vertices()));
            objective.stencils.push(st);
        }
        objective
    }

    /// Drops the correspondences whose template point the hand at `x` puts more than
    /// `max_m` metres from its target (the agreement gate); returns how many it dropped.
    /// The kept ones keep their stencils, so nothing is sealed or weighted again.
    pub fn retain_within(&mut self, x: &[f64], max_m: f64) -> usize {
        let distances = self.correspondence_distances(x);
        let mut dropped = 0;
        let mut kept = Vec::with_capacity(self.frames());
        let mut stencils = Vec::with_capacity(self.frames());
        for ((frame, st), dist) in self
            .correspondences
            .iter()
            .zip(&self.stencils)
            .zip(&distances)
        {
            let mut kept_st = Stencils::new();
            let mut kept_frame = Vec::new();
            for ((c, pairs), &d) in frame.iter().zip(st.iter()).zip(dist) {
                if d <= max_m {
                    kept_frame.push(*c);
                    kept_st.pairs.extend_from_slice(pairs);
                    kept_st.starts.push(kept_st.pairs.len());
                } else {
                    dropped += 1;
                }
            }
            kept.push(kept_frame);
            stencils.push(kept_st);
        }
        // With the object every vertex stays posed (see `with_object`).
        if self.object.is_none() {
            let n = self.model.num_vertices();
            self.observed = stencils.iter().map(|st| st.vertices(n)).collect();
        }
        self.stencils = stencils;
        self.correspondences = Cow::Owned(kept);
        dropped
    }

    /// Adds the object for the penetration and contact terms: its signed distance
    /// `grid`, sampled in the frame the correspondences' targets are in, or in that
    /// frame's x-mirror when `mirrored`. Every vertex is then posed in each evaluation
    /// (any may penetrate or touch).
    pub fn with_object(mut self, grid: &'a SdfGrid, mirrored: bool) -> Self {
        self.object = Some((grid, mirrored));
        let all: Vec<u32> = (0..self.model.num_vertices() as u32).collect();
        self.observed.iter_mut().for_each(|o| *o = all.clone());
        self
    }

    /// Applies the contact term ([`FitWeights::contact`]) in the frames marked in `frames`
    /// (one flag per frame); needs the object ([`Objective::with_object`]).
    pub fn with_contact_frames(mut self, frames: Vec<bool>) -> Self {
        self.contact_frames = frames;
        self
    }

    /// Pulls the parameters toward `x0` (the input) with the `input_*` weights.
    pub fn with_anchor(mut self, x0: Vec<f64>) -> Self {
        self.anchor = Some(x0);
        self
    }

    /// Fixes the observability gains ([`FitWeights::observability`]) from the
    /// correspondences' Gauss–Newton curvature at `x0` (the start). Call it after the
    /// anchor and after [`Objective::retain_within`]; with λ = 0 it does nothing.
    pub fn with_observability(mut self, x0: &[f64]) -> Self {
        let lambda = self.weights.observability;
        self.gains = None;
        if lambda <= 0.0 || !lambda.is_finite() {
            return self;
        }
        let corr = self.gauss_newton_blocks(x0, BlockTerms::Correspondences);
        // Twice: the first round judges each parameter with the others held by their
        // terms at full weight; but those terms are then released too, and a direction
        // that several released parameters share (the palm's position, seen only through
        // a thumb tip) is no longer held. The second round judges with the released
        // terms, so such parameters keep their pull. (A third changes little: grasp
        // sequences, contact-frame mean 0.91 mm with two rounds, 0.94 with four, as first measured.)
        for _ in 0..2 {
            let others = self.gauss_newton_blocks(x0, BlockTerms::Others);
            self.gains = Some(self.observability_gains(&corr, &others, lambda));
        }
        self
    }

    /// The gains for the correspondences' curvature `corr` and the other terms' `others`
    /// (at the current gains).
    fn observability_gains(
        &self,
        corr: &HessianBlocks,
        others: &HessianBlocks,
        lambda: f64,
    ) -> Gains {
        let (s, fl) = (self.model.num_betas(), self.frame_len());
        let sc = self.scales();
        // 1 / (1 + λ C/H) for a term of curvature H (2 × its per-element factor).
        let gain = |c: f64, term_scale: f64| {
            if term_scale > 0.0 {
                1.0 / (1.0 + lambda * c / (2.0 * term_scale))
            } else {
                1.0
            }
        };
        let nj = self.model.num_joints();
        let mut gains = Gains {
            input: vec![1.0; self.len()],
            prior: vec![1.0; self.len()],
            velocity: vec![1.0; self.len()],
            accel: vec![1.0; self.frames() * nj],
        };
        // What the correspondences tell about each parameter once the others are free to
        // explain them too (the marginal information): a parameter whose effect another
        // can mimic — the root's rotation and a finger's, seen through a few fingertip
        // points — is not released by them.
        let marginal_of = |c: &[f64], o: &[f64], n: usize| -> Vec<f64> {
            let d: Vec<f64> = (0..n).map(|k| o[k * n + k].max(0.0)).collect();
            marginal_information(c, &d, n)
        };
        let shape_c = marginal_of(&corr.shape, &others.shape, s);
        for (k, c) in shape_c.iter().enumerate() {
            gains.prior[k] = gain(*c, sc.shape);
            gains.input[k] = gain(*c, sc.input_shape);
        }
        let info: Vec<Vec<f64>> = corr
            .frames
            .iter()
            .zip(&others.frames)
            .map(|(c, o)| marginal_of(c, o, fl))
            .collect();
        for (t, here) in info.iter().enumerate() {
            let o = s + t * fl;
            let next = info.get(t + 1);
            for (k, c) in here.iter().enumerate() {
                gains.input[o + k] = gain(*c, sc.input(k));
                if k >= 6 {
                    gains.prior[o + k] = gain(*c, sc.pose);
                    if let Some(next) = next {
                        gains.velocity[o + k] = gain(0.5 * (c + next[k]), sc.velocity);
                    }
                }
            }
        }
        // A joint acceleration is released where the three frames it spans all have
        // their position seen (the translation's information, per axis).
        let seen: Vec<f64> = info.iter().map(|i| (i[3] + i[4] + i[5]) / 3.0).collect();
        for t in 1..self.frames().saturating_sub(1) {
            let c = seen[t - 1].min(seen[t]).min(seen[t + 1]);
            gains.accel[t * nj..(t + 1) * nj].fill(gain(c, sc.accel));
        }
        gains
    }

    /// The factor of parameter `i` in the data term to the input.
    fn input_gain(&self, i: usize) -> f64 {
        self.gains.as_ref().map_or(1.0, |g| g.input[i])
    }

    /// The factor of the acceleration of joint `k` centred at frame `t`.
    fn accel_gain(&self, t: usize, k: usize) -> f64 {
        self.gains
            .as_ref()
            .map_or(1.0, |g| g.accel[t * self.model.num_joints() + k])
    }

    /// The factor of pose parameter `i` (frame t) in the velocity between t and t + 1.
    fn velocity_gain(&self, i: usize) -> f64 {
        self.gains.as_ref().map_or(1.0, |g| g.velocity[i])
    }

    /// The factor of parameter `i` in the shape or pose prior.
    fn prior_gain(&self, i: usize) -> f64 {
        self.gains.as_ref().map_or(1.0, |g| g.prior[i])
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
            input_shape: if self.anchor.is_some() {
                per(w.input_shape, s)
            } else {
                0.0
            },
            penetration: if self.object.is_some() {
                per(w.penetration, nt * self.model.num_vertices())
            } else {
                0.0
            },
            contact: match self.contact_frames.iter().filter(|&&c| c).count() {
                n if n > 0 && self.object.is_some() => {
                    per(w.contact, n * self.model.num_vertices())
                }
                _ => 0.0,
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

    /// The rest shape every frame at `x` shares (one β per sequence), computed once per
    /// evaluation rather than once per frame.
    fn rest_shape(&self, x: &[f64]) -> toch_mano::ShapedHand {
        self.model
            .shaped(&x[..self.model.num_betas()])
            .expect("the parameters hold the model's S betas")
    }

    /// The pass a frame's cost needs: joints, and the vertices its correspondences use
    /// (from `shaped`, the [`Objective::rest_shape`] at `x`).
    fn frame_state(
        &self,
        shaped: &toch_mano::ShapedHand,
        x: &[f64],
        t: usize,
    ) -> toch_mano::LbsState {
        self.model
            .forward_state_shaped(shaped, &self.params(x, t), &self.observed[t])
            .expect("parameters have the model's sizes and observed vertices exist")
    }

    /// Each correspondence's distance from its target (metres) at `x`, frame by frame.
    pub fn correspondence_distances(&self, x: &[f64]) -> Vec<Vec<f64>> {
        let shaped = self.rest_shape(x);
        (0..self.frames())
            .into_par_iter()
            .map(|t| {
                let verts = self.frame_state(&shaped, x, t).output.vertices;
                self.correspondences[t]
                    .iter()
                    .zip(self.stencils[t].iter())
                    .map(|(c, pairs)| (posed_point(&verts, pairs) - c.target.as_dvec3()).length())
                    .collect()
            })
            .collect()
    }

    /// The Gauss-Newton blocks of the Hessian at `x` (data terms through the closed-form
    /// vertex and joint Jacobians, priors exactly), for block-Jacobi preconditioning.
    pub(crate) fn hessian_blocks(&self, x: &[f64]) -> HessianBlocks {
        self.gauss_newton_blocks(x, BlockTerms::All)
    }

    /// [`Objective::hessian_blocks`] of the chosen terms.
    fn gauss_newton_blocks(&self, x: &[f64], terms: BlockTerms) -> HessianBlocks {
        let (nt, s, fl, np) = (
            self.frames(),
            self.model.num_betas(),
            self.frame_len(),
            self.pose_len(),
        );
        let nj = self.model.num_joints();
        let sc = self.scales();
        let accel_terms = |t: usize, j: usize| -> f64 {
            // Frame t enters the accelerations centred at t − 1, t, t + 1 with
            // coefficients 1, −2, 1: Σ coefficient² × each one's gain.
            (t.saturating_sub(1)..=t + 1)
                .filter(|&c| c >= 1 && c + 1 < nt)
                .map(|c| if c == t { 4.0 } else { 1.0 } * self.accel_gain(c, j))
                .sum()
        };
        // Adds w·colsᵀcols to `block` (n × n) over the first n columns, upper triangle.
        fn add_outer(block: &mut [f64], n: usize, cols: &[DVec3], w: f64) {
            for p in 0..n {
                let cp = cols[p] * w;
                for q in p..n {
                    block[p * n + q] += cp.dot(cols[q]);
                }
            }
        }
        let shaped = self.rest_shape(x);
        let per_frame: Vec<(Vec<f64>, Vec<f64>)> = (0..nt)
            .into_par_iter()
            .map(|t| {
                let mut frame = vec![0.0; fl * fl];
                let mut shape = vec![0.0; s * s];
                let state = self.frame_state(&shaped, x, t);
                let corrs = &self.correspondences[t];
                // The observability needs every point: a finger seen by two of them may
                // fall between the preconditioner's strided samples.
                let (stride, sampled) = match terms {
                    BlockTerms::All => (
                        corrs.len().div_ceil(PRECONDITIONER_POINTS).max(1),
                        corrs.len(),
                    ),
                    BlockTerms::Correspondences => (1, corrs.len()),
                    BlockTerms::Others => (1, 0),
                };
                let used = corrs.len().div_ceil(stride);
                let g = 2.0 * sc.corr * corrs.len() as f64 / used.max(1) as f64;
                // Vertex Jacobians, each computed once per frame.
                let mut jacobians: Vec<Option<toch_mano::PointJacobian>> =
                    vec![None; self.model.num_vertices()];
                // Columns ∂h/∂[orient | transl | pose | β] of one point.
                let mut cols = vec![DVec3::ZERO; fl + s];
                // Every point's three rows of ∂h/∂[orient | transl | pose | β], for one
                // AᵀA product (faer's kernels, sequential so the sums do not depend on
                // the thread count).
                let n_rows = 3 * self.stencils[t]
                    .iter()
                    .take(sampled)
                    .step_by(stride)
                    .count();
                let mut a = faer::Mat::<f64>::zeros(n_rows, fl + s);
                for (i, (pairs, corr)) in self.stencils[t]
                    .iter()
                    .zip(corrs.iter())
                    .take(sampled)
                    .step_by(stride)
                    .enumerate()
                {
                    // The rows of a weighted residual are scaled by √weight.
                    let root_w = (corr.weight as f64).sqrt();
                    cols.iter_mut().for_each(|col| *col = DVec3::ZERO);
                    cols[3..6].copy_from_slice(&[DVec3::X, DVec3::Y, DVec3::Z]);
                    for &(v, b) in pairs {
                        let j = jacobians[v as usize]
                            .get_or_insert_with(|| state.vertex_jacobian(self.model, v as usize));
                        for (col, g) in cols.iter_mut().zip(&j.global_orient) {
                            *col += *g * b;
                        }
                        for (k, col) in j.pose.iter().enumerate() {
                            cols[6 + k] += *col * b;
                        }
                        for (k, col) in j.betas.iter().enumerate() {
                            cols[fl + k] += *col * b;
                        }
                    }
                    for (k, col) in cols.iter().enumerate() {
                        a[(3 * i, k)] = col.x * root_w;
                        a[(3 * i + 1, k)] = col.y * root_w;
                        a[(3 * i + 2, k)] = col.z * root_w;
                    }
                }
                if n_rows > 0 {
                    let mut ata = faer::Mat::<f64>::zeros(fl + s, fl + s);
                    faer::linalg::matmul::matmul(
                        ata.as_mut(),
                        faer::Accum::Replace,
                        a.transpose(),
                        a.as_ref(),
                        g,
                        faer::Par::Seq,
                    );
                    for p in 0..fl {
                        for q in p..fl {
                            frame[p * fl + q] += ata[(p, q)];
                        }
                    }
                    for p in 0..s {
                        for q in p..s {
                            shape[p * s + q] += ata[(fl + p, fl + q)];
                        }
                    }
                }
                if terms == BlockTerms::Correspondences {
                    return (frame, shape);
                }
                let o = s + t * fl;
                if nt >= 3 {
                    for j in 0..nj {
                        let ka = accel_terms(t, j);
                        if ka <= 0.0 {
                            continue;
                        }
                        let jac = state.joint_jacobian(self.model, j);
                        cols[..3].copy_from_slice(&jac.global_orient);
                        cols[3..6].copy_from_slice(&[DVec3::X, DVec3::Y, DVec3::Z]);
                        cols[6..fl].copy_from_slice(&jac.pose);
                        add_outer(&mut frame, fl, &cols, 2.0 * sc.accel * ka);
                    }
                }
                for p in 0..np {
                    let mut neighbours = 0.0;
                    if t > 0 {
                        neighbours += self.velocity_gain(o - fl + 6 + p);
                    }
                    if t + 1 < nt {
                        neighbours += self.velocity_gain(o + 6 + p);
                    }
                    frame[(6 + p) * fl + 6 + p] +=
                        2.0 * sc.pose * self.prior_gain(o + 6 + p) + 2.0 * sc.velocity * neighbours;
                }
                if self.anchor.is_some() {
                    for k in 0..fl {
                        frame[k * fl + k] += 2.0 * sc.input(k) * self.input_gain(o + k);
                    }
                }
                (frame, shape)
            })
            .collect();
        let mut shape = vec![0.0; s * s];
        if terms != BlockTerms::Correspondences {
            for k in 0..s {
                shape[k * s + k] =
                    2.0 * sc.shape * self.prior_gain(k) + 2.0 * sc.input_shape * self.input_gain(k);
            }
        }
        let mut frames = Vec::with_capacity(nt);
        for (frame, sh) in per_frame {
            for (a, b) in shape.iter_mut().zip(&sh) {
                *a += b;
            }
            frames.push(frame);
        }
        // Mirror the upper triangles.
        let symmetrise = |m: &mut [f64], n: usize| {
            for p in 0..n {
                for q in 0..p {
                    m[p * n + q] = m[q * n + p];
                }
            }
        };
        symmetrise(&mut shape, s);
        for f in frames.iter_mut() {
            symmetrise(f, fl);
        }
        HessianBlocks { shape, frames }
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
        self.evaluate_in_blocks(x, EVALUATE_BLOCK_FRAMES)
    }

    /// [`Objective::evaluate`] with the LBS states of at most `block_frames` frames
    /// alive at once (plus the four around each block that its accelerations reach). The
    /// result does not depend on `block_frames`, to the bit; only the memory and the
    /// parallelism of a block do.
    pub fn evaluate_in_blocks(&self, x: &[f64], block_frames: usize) -> Evaluation {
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
        let shaped = self.rest_shape(x);
        // The frames go in blocks, so that only a block's LBS states (~55 kB a frame) are
        // alive at once, not the sequence's; each block also poses the two frames on
        // either side that its joint accelerations reach. Sums run in the same order as
        // over the whole sequence at once, so the result is the same to the bit.
        let accel_centre = |c: usize| c >= 1 && c + 1 < nt;
        let mut cost_acc = 0.0;
        let mut per_frame: Vec<((f64, f64), f64, toch_mano::ParamGradient)> =
            Vec::with_capacity(nt);
        let block_frames = block_frames.max(1);
        for a in (0..nt).step_by(block_frames) {
            let b = (a + block_frames).min(nt);
            let lo = a.saturating_sub(2);
            let states: Vec<toch_mano::LbsState> = (lo..(b + 2).min(nt))
                .into_par_iter()
                .map(|t| self.frame_state(&shaped, x, t))
                .collect();
            let state = |t: usize| &states[t - lo];
            // Acceleration of the joints centred at c, times its gradient factor.
            let accel_grad = |c: usize, k: usize| -> (DVec3, f64) {
                let acc = state(c + 1).output.joints[k] - state(c).output.joints[k] * 2.0
                    + state(c - 1).output.joints[k];
                let ga = self.accel_gain(c, k);
                (acc * (2.0 * sc.accel * ga), ga * acc.length_squared())
            };
            for c in (a..b).filter(|&c| accel_centre(c)) {
                for k in 0..nj {
                    cost_acc += accel_grad(c, k).1;
                }
            }
            // Each frame's joint residual: the accelerations centred at t − 1, t and
            // t + 1, added in that order.
            let joint_res: Vec<Vec<DVec3>> = (a..b)
                .map(|t| {
                    (0..nj)
                        .map(|k| {
                            let mut r = DVec3::ZERO;
                            if t >= 1 && accel_centre(t - 1) {
                                r += accel_grad(t - 1, k).0;
                            }
                            if accel_centre(t) {
                                r -= accel_grad(t, k).0 * 2.0;
                            }
                            if accel_centre(t + 1) {
                                r += accel_grad(t + 1, k).0;
                            }
                            r
                        })
                        .collect()
                })
                .collect();
            // Correspondences: residuals, scattered onto the vertices, then Jᵀr per frame.
            let block: Vec<((f64, f64), f64, toch_mano::ParamGradient)> = (a..b)
                .into_par_iter()
                .map(|t| {
                    let verts = &state(t).output.vertices;
                    let mut vres = vec![DVec3::ZERO; nv];
                    let (mut sq, mut robust) = (0.0, 0.0);
                    let k = self.weights.corr_scale_m * self.weights.corr_scale_m;
                    for (c, pairs) in self.correspondences[t].iter().zip(self.stencils[t].iter()) {
                        let h = posed_point(verts, pairs);
                        let r = h - c.target.as_dvec3();
                        let q = r.length_squared();
                        sq += q;
                        // ρ(q) and dρ/dq: Geman–McClure, or q itself.
                        let (rho, drho) = if k > 0.0 {
                            (k * q / (k + q), (k / (k + q)).powi(2))
                        } else {
                            (q, 1.0)
                        };
                        let w = c.weight as f64;
                        robust += w * rho;
                        let g = r * (2.0 * sc.corr * w * drho);
                        for &(v, b) in pairs {
                            vres[v as usize] += g * b;
                        }
                    }
                    // Penetration: d² for vertices at depth d < 0, gradient 2d∇d.
                    // Contact (contact frames): `contact_well` of every vertex's height.
                    let mut object_cost = 0.0;
                    let contact = if self.contact_frames.get(t).copied().unwrap_or(false) {
                        sc.contact
                    } else {
                        0.0
                    };
                    if let Some((grid, mirrored)) = self.object
                        && (sc.penetration > 0.0 || contact > 0.0)
                    {
                        let flip = if mirrored {
                            DVec3::new(-1.0, 1.0, 1.0)
                        } else {
                            DVec3::ONE
                        };
                        let sigma = self.weights.contact_scale_m;
                        for (v, p) in verts.iter().enumerate() {
                            let Some((d, n)) = grid.sample((*p * flip).as_vec3()) else {
                                continue;
                            };
                            let d = d as f64;
                            if d < 0.0 && sc.penetration > 0.0 {
                                object_cost += sc.penetration * d * d;
                                vres[v] += n.as_dvec3() * flip * (2.0 * sc.penetration * d);
                            }
                            if contact > 0.0 {
                                let (rho, drho) = contact_well(d, sigma);
                                object_cost += contact * rho;
                                vres[v] += n.as_dvec3() * flip * (contact * drho);
                            }
                        }
                    }
                    (
                        (sq, robust),
                        object_cost,
                        state(t).jtr(self.model, &vres, Some(&joint_res[t - a])),
                    )
                })
                .collect();
            per_frame.extend(block);
        }
        let mut grad = vec![0.0; self.len()];
        let (mut cost_corr_sq, mut cost_corr) = (0.0, 0.0);
        let mut cost_object = 0.0;
        for (t, ((sq, robust), object_cost, g)) in per_frame.iter().enumerate() {
            cost_corr_sq += sq;
            cost_corr += robust;
            cost_object += object_cost;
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
            let g = self.prior_gain(b);
            cost_shape += g * x[b] * x[b];
            grad[b] += 2.0 * sc.shape * g * x[b];
        }
        let (mut cost_pose, mut cost_vel) = (0.0, 0.0);
        for t in 0..nt {
            let o = s + t * fl + 6;
            for p in 0..np {
                let v = x[o + p];
                let g = self.prior_gain(o + p);
                cost_pose += g * v * v;
                grad[o + p] += 2.0 * sc.pose * g * v;
                if t + 1 < nt {
                    let dv = x[o + fl + p] - v;
                    let gv = self.velocity_gain(o + p);
                    cost_vel += gv * dv * dv;
                    grad[o + fl + p] += 2.0 * sc.velocity * gv * dv;
                    grad[o + p] -= 2.0 * sc.velocity * gv * dv;
                }
            }
        }
        let mut cost_input = 0.0;
        if let Some(x0) = &self.anchor {
            for b in 0..s {
                let w = sc.input_shape * self.input_gain(b);
                let r = x[b] - x0[b];
                cost_input += w * r * r;
                grad[b] += 2.0 * w * r;
            }
            for t in 0..nt {
                let o = s + t * fl;
                for k in 0..fl {
                    let w = sc.input(k) * self.input_gain(o + k);
                    let r = x[o + k] - x0[o + k];
                    cost_input += w * r * r;
                    grad[o + k] += 2.0 * w * r;
                }
            }
        }
        let cost = sc.corr * cost_corr
            + sc.accel * cost_acc
            + sc.shape * cost_shape
            + sc.pose * cost_pose
            + sc.velocity * cost_vel
            + cost_object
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
