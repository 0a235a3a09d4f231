//! Fitting a hand motion to TOCH fields: staged L-BFGS over a whole window.

use glam::{DMat3, DVec3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use std::borrow::Cow;
use toch_field::{CanonicalTemplate, Sequence, TochField};
use toch_geom::SdfGrid;
use toch_mano::mirror::mirror_params;
use toch_mano::{Articulation, HandModel, HandParams, PoseMean, Side};

use crate::error::{FitError, Result};
use crate::objective::{Correspondence, FitWeights, Objective, PoseParam};
use crate::solve::{Solver, StageReport, minimise};

/// Where the fit starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// From the input (noisy) hand: a refiner should use what the tracker gave it.
    Input,
    /// The official code's start: every parameter drawn from N(0, 1) (translation in
    /// metres), seeded.
    Random {
        /// Seed.
        seed: u64,
    },
}

/// Settings of a fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitConfig {
    /// Term weights.
    pub weights: FitWeights,
    /// Pose parametrisation.
    pub pose: PoseParam,
    /// Stage 1: global orientation and translation only.
    pub stage1: Solver,
    /// Stage 2: everything.
    pub stage2: Solver,
    /// Starting point.
    pub init: Init,
    /// Agreement gate (metres; `None`: keep every correspondence, as the official code):
    /// with [`Init::Input`], a correspondence whose target the starting hand misses by
    /// more than this is dropped before fitting. The tracker's error bounds how far a
    /// correct target can be from the tracked hand; one much farther usually comes from
    /// a wrong template point y, and a single one pulls a whole finger to the wrong place.
    pub gate_m: Option<f64>,
    /// Distance cap (metres; `None`: no cap, as the official code): points whose field
    /// distance |d| exceeds this are not made correspondences. A denoised field's d and y
    /// are most reliable near contact, and a far point says where the hand is only
    /// through a long ray, so one wrong y there moves the hand as much as a contact does.
    /// Applied where the correspondences are built, by [`fit_sequence`]; [`fit_window`]
    /// takes them built (see [`correspondences_within`]).
    pub max_distance_m: Option<f64>,
}

impl Default for FitConfig {
    fn default() -> Self {
        FitConfig {
            weights: FitWeights::default(),
            pose: PoseParam::AxisAngle,
            stage1: Solver::lbfgs(30),
            stage2: Solver::lbfgs(300),
            init: Init::Input,
            gate_m: None,
            max_distance_m: None,
        }
    }
}

impl FitConfig {
    /// The official schedule on the official objective: Adam, 100 + 2,000 iterations at
    /// lr 0.1 (halved after 1,000), [`FitWeights::official`].
    pub fn official_adam() -> FitConfig {
        FitConfig {
            weights: FitWeights::official(),
            stage1: Solver::Adam {
                iters: 100,
                lr: 0.1,
                step: usize::MAX,
            },
            stage2: Solver::Adam {
                iters: 2000,
                lr: 0.1,
                step: 1000,
            },
            ..FitConfig::default()
        }
    }
}

/// What a fit did.
#[derive(Debug, Clone, PartialEq)]
pub struct FitReport {
    /// Stage 1 (orientation and translation).
    pub stage1: StageReport,
    /// Stage 2 (all parameters).
    pub stage2: StageReport,
    /// Root-mean-square correspondence error at the end, metres (0 without correspondences).
    pub corr_rmse_m: f64,
    /// Number of correspondences used over all frames.
    pub correspondences: usize,
    /// Number dropped by the agreement gate ([`FitConfig::gate_m`]).
    pub gated: usize,
    /// Frames the contact term applied in ([`FitWeights::contact`]; 0 when it is off).
    pub contact_frames: usize,
}

/// The fitting targets of a field: per frame, Proj_Y of every stored `y` (computed once),
/// its target `o + d·n` and its weight (the field's confidence, 1 when it has none).
pub fn correspondences(
    field: &TochField,
    template: &CanonicalTemplate,
) -> Vec<Vec<Correspondence>> {
    correspondences_within(field, template, f32::INFINITY)
}

/// [`correspondences`] of the points whose distance |d| is at most `max_distance_m`.
pub fn correspondences_within(
    field: &TochField,
    template: &CanonicalTemplate,
    max_distance_m: f32,
) -> Vec<Vec<Correspondence>> {
    (0..field.num_frames())
        .map(|t| {
            field
                .targets(t)
                .into_iter()
                .enumerate()
                .filter_map(|(i, target)| {
                    let target = target?;
                    if field.d[t][i].abs() > max_distance_m {
                        return None;
                    }
                    let (triangle, barycentric) = template.project(field.y[t][i])?;
                    Some(Correspondence {
                        triangle,
                        barycentric,
                        target,
                        weight: field.confidence_of(t, i),
                    })
                })
                .collect()
        })
        .collect()
}

/// Refuses a correspondence that no field produces, naming its frame and place: a
/// triangle outside the template, barycentric coordinates or a target that are not
/// finite, or a weight outside [0, 1] (a downstream caller's own correspondences are
/// checked here; those of [`correspondences`] always pass).
fn check_correspondences(corrs: &[Vec<Correspondence>], triangles: usize) -> Result<()> {
    for (t, frame) in corrs.iter().enumerate() {
        for (k, c) in frame.iter().enumerate() {
            let what = if c.triangle as usize >= triangles {
                format!("triangle {} (the template has {triangles})", c.triangle)
            } else if !c.barycentric.iter().all(|b| b.is_finite()) {
                format!("barycentric coordinates {:?}", c.barycentric)
            } else if !c.target.is_finite() {
                format!("target {}", c.target)
            } else if !(0.0..=1.0).contains(&c.weight) {
                format!("weight {} (not in [0, 1])", c.weight)
            } else {
                continue;
            };
            return Err(FitError::Mismatch(format!(
                "correspondence {k} of frame {t}: {what}"
            )));
        }
    }
    Ok(())
}

/// Fits one window in the field's frame. `model` must be the right-side model the field
/// was computed for (its sealed faces are `template.faces`); `init` gives one frame's
/// parameters each (axis-angle, flat mean) and `betas` the shared shape.
pub fn fit_window(
    model: &HandModel,
    template: &CanonicalTemplate,
    corrs: &[Vec<Correspondence>],
    init: &[HandParams],
    config: &FitConfig,
) -> Result<(Vec<HandParams>, FitReport)> {
    fit_window_impl(model, template, corrs, init, None, config, None, Vec::new())
}

/// [`fit_window`] with the object's signed distance for the penetration and contact
/// terms (see [`Objective::with_object`]), the contact term applying in the frames
/// flagged in `contact_frames`. With [`Init::Input`], `start` (when given) replaces `init`
/// as the starting point; `init` stays the anchor of the data terms and of the gate.
#[allow(clippy::too_many_arguments)] // private: the public entry points name each
fn fit_window_impl(
    model: &HandModel,
    template: &CanonicalTemplate,
    corrs: &[Vec<Correspondence>],
    init: &[HandParams],
    start: Option<&[HandParams]>,
    config: &FitConfig,
    object: Option<(&SdfGrid, bool)>,
    contact_frames: Vec<bool>,
) -> Result<(Vec<HandParams>, FitReport)> {
    let uses_object = config.weights.uses_object();
    if config.weights.contact > 0.0 && 3.0 * config.weights.contact_scale_m > OBJECT_GRID_MARGIN_M {
        return Err(FitError::Mismatch(format!(
            "the contact term's scale `contact_scale_m` is {} m; its reach, 3× that, must stay within the object grid's {} m margin",
            config.weights.contact_scale_m, OBJECT_GRID_MARGIN_M
        )));
    }
    let n_contact = if config.weights.contact > 0.0 {
        contact_frames.iter().filter(|&&c| c).count()
    } else {
        0
    };
    if uses_object && object.is_none() {
        return Err(FitError::Mismatch(
            "the penetration and contact terms need the object (fit_sequence_with_object)".into(),
        ));
    }
    config.weights.validate()?;
    check_correspondences(corrs, template.faces.len())?;
    if init.len() != corrs.len() || start.is_some_and(|s| s.len() != corrs.len()) {
        return Err(FitError::Mismatch(format!(
            "{} initial frames (start: {:?}) for {} field frames",
            init.len(),
            start.map(<[HandParams]>::len),
            corrs.len()
        )));
    }
    let mut objective = Objective::new(model, &template.faces, corrs, config.weights, config.pose);
    let (s, fl) = (model.num_betas(), objective.frame_len());
    let gated = match (config.gate_m, config.init) {
        (Some(gate), Init::Input) => {
            require_distance("the agreement gate", gate)?;
            objective.retain_within(&input_vector(model, init, config.pose, s, fl)?, gate)
        }
        _ => 0,
    };
    if let Some((grid, mirrored)) = object
        && uses_object
    {
        objective = objective
            .with_object(grid, mirrored)
            .with_contact_frames(contact_frames);
    }
    if let PoseParam::Pca(k) = config.pose
        && (k == 0 || k > model.num_pca_components())
    {
        return Err(FitError::Mismatch(format!(
            "{k} PCA components requested, the model has {}",
            model.num_pca_components()
        )));
    }
    let mut x = vec![0.0; objective.len()];
    match config.init {
        Init::Input => x = input_vector(model, start.unwrap_or(init), config.pose, s, fl)?,
        Init::Random { seed } => {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            for v in x.iter_mut() {
                *v = StandardNormal.sample(&mut rng);
            }
        }
    }
    // The data terms pull toward the input; from a random start there is none.
    if config.init == Init::Input && config.weights.uses_input() {
        objective = objective.with_anchor(input_vector(model, init, config.pose, s, fl)?);
    }
    let objective = objective.with_observability(&x);
    let n_corr = objective.correspondences.iter().map(Vec::len).sum();
    // Stage 1: orientation and translation of every frame.
    let rigid: Vec<usize> = (0..corrs.len())
        .flat_map(|t| (s + t * fl..s + t * fl + 6).collect::<Vec<_>>())
        .collect();
    let stage1 = minimise(&objective, &mut x, rigid, config.stage1);
    let all: Vec<usize> = (0..x.len()).collect();
    let stage2 = minimise(&objective, &mut x, all, config.stage2);
    let e = objective.evaluate(&x);
    let out: Vec<HandParams> = (0..corrs.len())
        .map(|t| {
            let p = objective.params(&x, t);
            match &p.articulation {
                Articulation::Pca(_) => HandParams {
                    articulation: Articulation::AxisAngle(
                        model.articulated_pose(&p).expect("sizes checked"),
                    ),
                    ..p
                },
                Articulation::AxisAngle(_) => p,
            }
        })
        .collect();
    Ok((
        out,
        FitReport {
            stage1,
            stage2,
            corr_rmse_m: e.corr_mse.sqrt(),
            correspondences: n_corr,
            gated,
            contact_frames: n_contact,
        },
    ))
}

/// Refuses a setting `what` that should be a distance (metres) but is negative or NaN.
fn require_distance(what: &str, v: f64) -> Result<()> {
    if v.is_nan() || v < 0.0 {
        return Err(FitError::Mismatch(format!(
            "{what} must be a distance ≥ 0, not {v}"
        )));
    }
    Ok(())
}

/// Projects an axis-angle articulation onto the first k PCA components (least squares for
/// orthonormal components, which MANO's are).
fn pca_project(model: &HandModel, aa: &[f64], k: usize) -> Vec<f64> {
    let n = model.articulated_len();
    let c = &model.parts().pca_components;
    (0..k)
        .map(|r| {
            c[r * n..(r + 1) * n]
                .iter()
                .zip(aa)
                .map(|(a, b)| a * b)
                .sum()
        })
        .collect()
}

/// The rest position of joint 0 for shape `betas` (the point the root rotates about).
/// The input parameters in the objective's layout.
fn input_vector(
    model: &HandModel,
    init: &[HandParams],
    pose: PoseParam,
    s: usize,
    fl: usize,
) -> Result<Vec<f64>> {
    let mut x = vec![0.0; s + init.len() * fl];
    if let Some(p0) = init.first() {
        for (b, v) in x[..s].iter_mut().zip(&p0.betas) {
            *b = *v;
        }
    }
    for (t, p) in init.iter().enumerate() {
        let o = s + t * fl;
        x[o..o + 3].copy_from_slice(&p.global_orient.to_array());
        x[o + 3..o + 6].copy_from_slice(&p.transl.to_array());
        let aa = model.articulated_pose(&HandParams {
            mean: PoseMean::Flat,
            ..p.clone()
        })?;
        let q = match pose {
            PoseParam::AxisAngle => aa,
            PoseParam::Pca(k) => pca_project(model, &aa, k),
        };
        x[o + 6..o + fl].copy_from_slice(&q);
    }
    Ok(x)
}

/// Fits `model` to `field` for the whole sequence `init` (world parameters, any side),
/// returning the fitted sequence (with `hand_verts` and `hand_joints`) and the report.
///
/// Left hands are fitted in the field's mirrored frame with the mirrored model, then
/// mirrored back, so results are in the user's frame and model.
pub fn fit_sequence(
    model: &HandModel,
    field: &TochField,
    init: &Sequence,
    config: &FitConfig,
) -> Result<(Sequence, FitReport)> {
    fit_sequence_with_object(model, field, init, config, None)
}

/// How far beyond the object's bounding box [`penetration_grid`] reaches (metres): the
/// contact term's reach, 3σ, must stay within it.
pub const OBJECT_GRID_MARGIN_M: f64 = 0.01;

/// The object's signed distance as the penetration and contact terms use it: nodes every
/// 2 mm (the terms act over a few millimetres) over its bounding box plus
/// [`OBJECT_GRID_MARGIN_M`].
pub fn penetration_grid(object: &toch_geom::Mesh) -> toch_geom::Result<SdfGrid> {
    SdfGrid::new(object, 0.002, OBJECT_GRID_MARGIN_M as f32)
}

/// [`fit_sequence`] with the object, for the penetration and contact terms
/// ([`FitWeights::penetration`], [`FitWeights::contact`]): `object` is its signed
/// distance in the object's own frame (the field's, before any mirroring), e.g.
/// [`penetration_grid`] of its mesh. The contact term applies in the frames where
/// `init`'s object moves ([`hold_segments`](crate::hold_segments) with the default
/// settings). Without either weight the object is not used.
pub fn fit_sequence_with_object(
    model: &HandModel,
    field: &TochField,
    init: &Sequence,
    config: &FitConfig,
    object: Option<&SdfGrid>,
) -> Result<(Sequence, FitReport)> {
    fit_sequence_from(model, field, init, None, config, object)
}

/// [`fit_sequence_with_object`] of a field it owns: the field is freed as soon as its
/// correspondences are built, before the solver runs (at 2,000 points a field takes
/// ~34 kB a frame; the correspondences a tenth of that). The same fit, to the bit.
pub fn fit_sequence_with_object_owned(
    model: &HandModel,
    field: TochField,
    init: &Sequence,
    config: &FitConfig,
    object: Option<&SdfGrid>,
) -> Result<(Sequence, FitReport)> {
    fit_sequence_impl(model, Cow::Owned(field), init, None, config, object)
}

/// [`fit_sequence_with_object`] started from `start` instead of `init` (with
/// [`Init::Input`]): `init` stays what the data terms pull toward, what the gate measures
/// against and where the object is. A start from a temporal fit of `init` (the optimum
/// of every term but the correspondences) leaves the solver less way to go, but the
/// objective is not convex, and such a start can settle in a worse basin than `init`
/// (refine therefore starts from the input; docs/BENCHMARKS.md). `start` must have
/// `init`'s frames, side and object poses. The
/// objective does not depend on the start, except for the observability weighting
/// ([`FitWeights::observability`]), whose gains are computed where the fit starts.
pub fn fit_sequence_from(
    model: &HandModel,
    field: &TochField,
    init: &Sequence,
    start: Option<&Sequence>,
    config: &FitConfig,
    object: Option<&SdfGrid>,
) -> Result<(Sequence, FitReport)> {
    fit_sequence_impl(model, Cow::Borrowed(field), init, start, config, object)
}

/// [`fit_sequence_from`]; an owned `field` is dropped once its correspondences are
/// built.
fn fit_sequence_impl(
    model: &HandModel,
    field: Cow<'_, TochField>,
    init: &Sequence,
    start: Option<&Sequence>,
    config: &FitConfig,
    object: Option<&SdfGrid>,
) -> Result<(Sequence, FitReport)> {
    if let Some(st) = start {
        st.validate(Some(model))?;
        if st.len() != init.len()
            || st.side != init.side
            || st.obj_transl != init.obj_transl
            || st.obj_global_orient != init.obj_global_orient
        {
            return Err(FitError::Mismatch(
                "the starting sequence must have the input's frames, side and object poses".into(),
            ));
        }
    }
    init.validate(Some(model))?;
    if init.len() != field.num_frames() {
        return Err(FitError::Mismatch(format!(
            "the sequence has {} frames, the field {}",
            init.len(),
            field.num_frames()
        )));
    }
    let left = init.side == Side::Left;
    if left != field.mirrored || model.side() != init.side {
        return Err(FitError::Mismatch(
            "the field, the sequence and the hand model disagree on the side".into(),
        ));
    }
    let fit_model = if left {
        model.mirrored()
    } else {
        model.clone()
    };
    let template = CanonicalTemplate::new(model)?;
    // y of another model's space would be projected onto this template as if it were
    // its own: a silently wrong fit. (An empty field, the temporal fit's, has none.)
    if field.c.iter().any(|f| f.contains(&true)) && !field.space.same_as(&template.space) {
        return Err(FitError::Mismatch(format!(
            "the field's y live in the canonical space of hand model `{}`, not in `{}`'s: \
             map them first (toch_field::TemplateMap) or fit with the model the field was computed with",
            field.model,
            model.name()
        )));
    }
    let cap = match config.max_distance_m {
        Some(cap) => {
            require_distance("the distance cap", cap)?;
            cap as f32
        }
        None => f32::INFINITY,
    };
    let corrs = correspondences_within(&field, &template, cap);
    drop(field);
    let m = DMat3::from_diagonal(DVec3::new(-1.0, 1.0, 1.0));
    let frame_pose = |f: usize| {
        let (r, t) = (init.object_rotation(f), init.obj_transl[f]);
        if left { (m * r * m, m * t) } else { (r, t) }
    };
    let in_frame = |seq: &Sequence| -> Result<Vec<HandParams>> {
        let j0 = fit_model.root_joint(&seq.hand_betas)?;
        Ok((0..seq.len())
            .map(|f| {
                let p = seq.hand_params(f);
                let q = if left { mirror_params(&p) } else { p };
                let (r, t) = frame_pose(f);
                q.to_frame(r, t, j0)
            })
            .collect())
    };
    let anchor = in_frame(init)?;
    let start = start.map(in_frame).transpose()?;
    // The contact term's frames: where the object is carried.
    let mut contact_frames = vec![false; init.len()];
    if config.weights.contact > 0.0 {
        for segment in crate::hold_segments(init, &crate::HoldConfig::default())? {
            contact_frames[segment].iter_mut().for_each(|c| *c = true);
        }
    }
    let (fitted, report) = fit_window_impl(
        &fit_model,
        &template,
        &corrs,
        &anchor,
        start.as_deref(),
        config,
        object.map(|g| (g, left)),
        contact_frames,
    )?;
    let betas = fitted.first().map(|p| p.betas.clone()).unwrap_or_default();
    let j0 = fit_model.root_joint(&betas)?;
    let world: Vec<HandParams> = fitted
        .iter()
        .enumerate()
        .map(|(f, p)| {
            let (r, t) = frame_pose(f);
            let q = p.from_frame(r, t, j0);
            if left { mirror_params(&q) } else { q }
        })
        .collect();
    let mut seq = init.clone();
    seq.hand_betas = betas;
    for (f, p) in world.iter().enumerate() {
        seq.hand_global_orient[f] = p.global_orient;
        seq.hand_transl[f] = p.transl;
        if let Articulation::AxisAngle(a) = &p.articulation {
            seq.hand_pose[f] = a.clone();
        }
    }
    Ok((seq.with_posed_hand(model)?, report))
}
