//! Approach–grasp–hold–release motions at 30 fps, like GRAB's: an open hand approaches
//! from 5–15 cm along a minimum-jerk path while the fingers close, holds the object while
//! both move together in the world, and (sometimes) releases it and retreats.

use glam::{DMat3, DQuat, DVec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use toch_field::Sequence;
use toch_formats::Array;
use toch_mano::rotation::{rodrigues, rotation_vector};
use toch_mano::{Articulation, HandModel, HandParams};

use crate::anatomy::{AnatomicalPose, HandAnatomy};
use crate::error::{DataError, Result};
use crate::grasp::{GraspConfig, GraspFamily, GraspObject, GraspTally, synthesize_grasp};

/// Version of the generator, recorded in reports and dataset manifests; bump it whenever
/// the same seed would produce different sequences.
pub const GENERATOR_VERSION: &str = "toch-data-synth-1";

/// Minimum-jerk profile `10τ³ − 15τ⁴ + 6τ⁵` on τ ∈ [0, 1] (clamped outside).
pub fn min_jerk(tau: f64) -> f64 {
    let t = tau.clamp(0.0, 1.0);
    t * t * t * (10.0 + t * (-15.0 + 6.0 * t))
}

/// Physiological tremor: band-limited oscillation of a few sinusoids (8–12 Hz).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tremor {
    /// RMS amplitude on the hand translation, metres.
    pub transl_m: f64,
    /// RMS amplitude on the root rotation, radians.
    pub orient_rad: f64,
    /// RMS amplitude on each articulated axis-angle component, radians.
    pub pose_rad: f64,
    /// Factor applied while the object is held (a grip damps tremor and it must not
    /// push the hand into the object).
    pub hold_scale: f64,
}

impl Default for Tremor {
    fn default() -> Self {
        Tremor {
            transl_m: 0.0004,
            orient_rad: 0.003,
            pose_rad: 0.006,
            hold_scale: 0.25,
        }
    }
}

/// Settings of the sequence generator.
#[derive(Debug, Clone, PartialEq)]
pub struct MotionConfig {
    /// Frames per second.
    pub fps: f64,
    /// Inclusive range of sequence lengths, frames.
    pub frames: (usize, usize),
    /// Range of the pre-grasp distance along the approach normal, metres.
    pub pre_grasp_m: (f64, f64),
    /// Probability that the hand puts the object down, releases it and retreats.
    pub release_probability: f64,
    /// Probability of a power grasp (otherwise precision).
    pub power_probability: f64,
    /// Standard deviation of each shape coefficient.
    pub beta_sigma: f64,
    /// Tremor amplitudes.
    pub tremor: Tremor,
    /// Grasp acceptance and search settings.
    pub grasp: GraspConfig,
    /// Contact threshold for the per-vertex `contact` labels, metres.
    pub contact_m: f64,
}

impl Default for MotionConfig {
    fn default() -> Self {
        MotionConfig {
            fps: 30.0,
            frames: (60, 300),
            pre_grasp_m: (0.05, 0.15),
            release_probability: 0.5,
            power_probability: 0.5,
            beta_sigma: 0.6,
            tremor: Tremor::default(),
            grasp: GraspConfig::default(),
            contact_m: 0.002,
        }
    }
}

/// What happened in one generated sequence.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SequenceStats {
    /// Object name.
    pub object: String,
    /// The sequence's seed.
    pub seed: u64,
    /// Frames.
    pub frames: usize,
    /// Frames of the approach phase (object static, hand not yet holding).
    pub approach_frames: usize,
    /// Frames of the hold phase.
    pub hold_frames: usize,
    /// Frames of the release-and-retreat phase (0 when the object is not released).
    pub release_frames: usize,
    /// Grasp family.
    pub family: GraspFamily,
    /// Digits in contact in the grasp (thumb, index, middle, ring, pinky).
    pub digits_in_contact: [bool; 5],
    /// Palm in contact in the grasp.
    pub palm_contact: bool,
    /// Deepest penetration of the grasp pose, mm.
    pub grasp_penetration_mm: f64,
    /// Deepest penetration over all frames (tremor and the approach included), mm.
    pub max_penetration_mm: f64,
    /// Mean over approach frames of the closest hand-vertex distance to the object, mm.
    pub mean_approach_distance_mm: f64,
    /// Grasp search counts.
    pub tally: GraspTally,
}

/// A generated sequence with its statistics.
#[derive(Debug, Clone)]
pub struct SynthSequence {
    /// The motion (world frame, ground truth; `contact` holds per-vertex labels).
    pub sequence: Sequence,
    /// What happened.
    pub stats: SequenceStats,
}

/// Tremor signal: three sinusoids per channel with random 8–12 Hz frequencies and phases.
struct TremorSignal {
    waves: Vec<[(f64, f64, f64); 3]>,
}

impl TremorSignal {
    fn new(channels: usize, rng: &mut impl Rng) -> TremorSignal {
        let waves = (0..channels)
            .map(|_| {
                [(); 3].map(|_| {
                    (
                        rng.random_range(8.0..12.0) * std::f64::consts::TAU,
                        rng.random_range(0.0..std::f64::consts::TAU),
                        rng.random_range(0.5..1.0),
                    )
                })
            })
            .collect();
        TremorSignal { waves }
    }

    /// Channel `c` at time `t` seconds, RMS ≈ `amplitude`.
    fn at(&self, c: usize, t: f64, amplitude: f64) -> f64 {
        let w = &self.waves[c];
        let norm: f64 = w.iter().map(|x| x.2 * x.2 / 2.0).sum::<f64>().sqrt();
        amplitude
            * w.iter()
                .map(|&(f, p, a)| a * (f * t + p).sin())
                .sum::<f64>()
            / norm
    }
}

fn random_rotation(rng: &mut impl Rng, max_angle: f64) -> DMat3 {
    let n = Normal::new(0.0, 1.0).expect("unit normal");
    let axis = DVec3::new(n.sample(rng), n.sample(rng), n.sample(rng)).normalize_or(DVec3::Z);
    rodrigues(axis * rng.random_range(0.0..=max_angle))
}

/// Generates one sequence for `object` with `model` (any side; grasps are synthesised in
/// the model's own frame). `Ok(None)` when no grasp is found with either family.
pub fn synthesize_sequence(
    object: &GraspObject,
    model: &HandModel,
    config: &MotionConfig,
    seed: u64,
) -> Result<Option<SynthSequence>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let beta = Normal::new(0.0, config.beta_sigma.max(0.0))
        .map_err(|e| DataError::Invalid(format!("beta sigma: {e}")))?;
    let betas: Vec<f64> = (0..model.num_betas())
        .map(|_| beta.sample(&mut rng).clamp(-2.5, 2.5))
        .collect();
    let anatomy = HandAnatomy::new(model, &betas)?;
    let first = if rng.random_bool(config.power_probability.clamp(0.0, 1.0)) {
        GraspFamily::Power
    } else {
        GraspFamily::Precision
    };
    let mut tally = GraspTally::default();
    let mut grasp = None;
    for family in [first, other(first)] {
        let (g, t) = synthesize_grasp(object, model, &anatomy, family, &config.grasp, &mut rng)?;
        tally.tried += t.tried;
        tally.missed += t.missed;
        tally.penetrating += t.penetrating;
        tally.few_contacts += t.few_contacts;
        if g.is_some() {
            grasp = g;
            break;
        }
    }
    let Some(grasp) = grasp else {
        return Ok(None);
    };

    // Phases.
    let (lo, hi) = (
        config.frames.0.max(30),
        config.frames.1.max(config.frames.0.max(30)),
    );
    let frames = rng.random_range(lo..=hi);
    let release = rng.random_bool(config.release_probability.clamp(0.0, 1.0));
    let approach = ((frames as f64 * rng.random_range(0.2..0.35)).round() as usize).max(25);
    let release_frames = if release {
        ((frames as f64 * rng.random_range(0.15..0.25)).round() as usize).max(20)
    } else {
        0
    };
    let hold = frames.saturating_sub(approach + release_frames).max(10);
    let frames = approach + hold + release_frames;

    // The object's world trajectory: resting, lifted and moved, then either put down
    // (release) or held in the air to the end.
    let yaw = rng.random_range(0.0..std::f64::consts::TAU);
    let r0 = DMat3::from_rotation_z(yaw);
    let t0 = DVec3::new(
        rng.random_range(-0.3..0.3),
        rng.random_range(-0.3..0.3),
        rng.random_range(0.7..0.9),
    );
    let r1 = random_rotation(&mut rng, 0.6) * r0;
    let t1 = t0
        + DVec3::new(
            rng.random_range(-0.1..0.1),
            rng.random_range(-0.1..0.1),
            rng.random_range(0.08..0.25),
        );
    let (r2, t2) = if release {
        (
            DMat3::from_rotation_z(rng.random_range(-0.8..0.8)) * r0,
            DVec3::new(
                t0.x + rng.random_range(-0.2..0.2),
                t0.y + rng.random_range(-0.2..0.2),
                t0.z,
            ),
        )
    } else {
        (
            random_rotation(&mut rng, 0.6) * r1,
            t1 + DVec3::new(
                rng.random_range(-0.15..0.15),
                rng.random_range(-0.15..0.15),
                rng.random_range(-0.05..0.1),
            ),
        )
    };
    let (q0, q1, q2) = (
        DQuat::from_mat3(&r0),
        DQuat::from_mat3(&r1),
        DQuat::from_mat3(&r2),
    );
    let object_pose = |f: usize| -> (DMat3, DVec3) {
        if f < approach {
            return (r0, t0);
        }
        let h = (f - approach) as f64 / hold.max(1) as f64;
        let (qa, qb, ta, tb, s) = if f >= approach + hold {
            (q2, q2, t2, t2, 1.0)
        } else if h < 0.1 {
            (q0, q0, t0, t0, 0.0)
        } else if h < 0.55 {
            (q0, q1, t0, t1, min_jerk((h - 0.1) / 0.45))
        } else {
            (q1, q2, t1, t2, min_jerk((h - 0.55) / 0.45))
        };
        (DMat3::from_quat(qa.slerp(qb, s)), ta.lerp(tb, s))
    };

    // The hand in the object's frame.
    let n = grasp.approach_normal;
    let g = &grasp.params;
    let rg = rodrigues(g.global_orient);
    let pre_dist = rng.random_range(config.pre_grasp_m.0..=config.pre_grasp_m.1);
    let lateral = {
        let t = n.any_orthonormal_vector();
        let u = n.cross(t);
        (t * rng.random_range(-1.0..1.0) + u * rng.random_range(-1.0..1.0)) * 0.03
    };
    let q_pre = DQuat::from_mat3(&(random_rotation(&mut rng, 0.4) * rg));
    let q_g = DQuat::from_mat3(&rg);
    let retreat = rng.random_range(config.pre_grasp_m.0..=config.pre_grasp_m.1);
    let tremor = TremorSignal::new(6 + model.articulated_len(), &mut rng);
    let pose_at = |a: &AnatomicalPose| anatomy.axis_angle(a);
    let hand_obj = |f: usize| -> HandParams {
        let time = f as f64 / config.fps;
        let (orient, transl, art, scale) = if f < approach {
            let tau = f as f64 / (approach - 1).max(1) as f64;
            let s = min_jerk(tau);
            let fingers = min_jerk((tau - 0.35) / 0.65);
            let transl = g.transl + n * pre_dist * (1.0 - s) + lateral * (1.0 - s).powi(2);
            (
                DMat3::from_quat(q_pre.slerp(q_g, s)),
                transl,
                pose_at(&grasp.open.lerp(&grasp.closed, fingers)),
                1.0,
            )
        } else if f < approach + hold {
            (
                rg,
                g.transl,
                pose_at(&grasp.closed),
                config.tremor.hold_scale,
            )
        } else {
            let tau = (f - approach - hold) as f64 / (release_frames - 1).max(1) as f64;
            let opening = min_jerk(tau / 0.7);
            let s = min_jerk(tau);
            (
                rg,
                g.transl + n * retreat * s,
                pose_at(&grasp.closed.lerp(&grasp.open, opening)),
                1.0,
            )
        };
        let tr = &config.tremor;
        let jitter = |c: usize, amp: f64| tremor.at(c, time, amp * scale);
        let d_rot = DVec3::new(
            jitter(0, tr.orient_rad),
            jitter(1, tr.orient_rad),
            jitter(2, tr.orient_rad),
        );
        let d_t = DVec3::new(
            jitter(3, tr.transl_m),
            jitter(4, tr.transl_m),
            jitter(5, tr.transl_m),
        );
        let art: Vec<f64> = art
            .iter()
            .enumerate()
            .map(|(k, a)| a + jitter(6 + k, tr.pose_rad))
            .collect();
        HandParams {
            global_orient: rotation_vector(rodrigues(d_rot) * orient),
            articulation: Articulation::AxisAngle(art),
            mean: toch_mano::PoseMean::Flat,
            betas: betas.clone(),
            transl: transl + d_t,
        }
    };
    let local: Vec<HandParams> = (0..frames).map(hand_obj).collect();
    let outs = model.forward_batch(&local)?;

    // Contact labels and statistics, in the object frame.
    let mut contact = vec![0u8; frames * model.num_vertices()];
    let mut max_pen = 0.0f64;
    let mut approach_dist = 0.0;
    for (f, out) in outs.iter().enumerate() {
        let mut closest = f64::INFINITY;
        for (v, p) in out.vertices.iter().enumerate() {
            let sd = object.signed_distance_near(*p, config.contact_m.max(0.05));
            closest = closest.min(sd);
            max_pen = max_pen.max(-sd);
            if sd <= config.contact_m {
                contact[f * model.num_vertices() + v] = 1;
            }
        }
        if f < approach {
            approach_dist += closest.max(0.0);
        }
    }
    let root = model.root_joint(&betas)?;
    let world: Vec<HandParams> = local
        .iter()
        .enumerate()
        .map(|(f, p)| {
            let (r, t) = object_pose(f);
            p.from_frame(r, t, root)
        })
        .collect();
    let sequence = Sequence {
        hand_global_orient: world.iter().map(|p| p.global_orient).collect(),
        hand_pose: world
            .iter()
            .map(|p| match &p.articulation {
                Articulation::AxisAngle(a) => a.clone(),
                Articulation::Pca(_) => unreachable!("the generator poses in axis-angle"),
            })
            .collect(),
        hand_transl: world.iter().map(|p| p.transl).collect(),
        hand_betas: betas.clone(),
        side: model.side(),
        obj_global_orient: (0..frames)
            .map(|f| rotation_vector(object_pose(f).0))
            .collect(),
        obj_transl: (0..frames).map(|f| object_pose(f).1).collect(),
        fps: config.fps,
        hand_verts: None,
        hand_joints: None,
        contact: Some(Array::from_u8(&[frames, model.num_vertices()], &contact)?),
        object_name: Some(object.name.clone()),
    };
    let stats = SequenceStats {
        object: object.name.clone(),
        seed,
        frames,
        approach_frames: approach,
        hold_frames: hold,
        release_frames,
        family: grasp.family,
        digits_in_contact: grasp.digits_in_contact,
        palm_contact: grasp.palm_contact,
        grasp_penetration_mm: grasp.max_penetration_m * 1000.0,
        max_penetration_mm: max_pen * 1000.0,
        mean_approach_distance_mm: approach_dist / approach as f64 * 1000.0,
        tally,
    };
    Ok(Some(SynthSequence { sequence, stats }))
}

fn other(f: GraspFamily) -> GraspFamily {
    match f {
        GraspFamily::Power => GraspFamily::Precision,
        GraspFamily::Precision => GraspFamily::Power,
    }
}

/// The seed of sequence `k` of object `object_index` in a set seeded with `seed`
/// (SplitMix64 of the three, so every sequence has an independent stream and the set is
/// the same whatever the thread count).
pub fn sequence_seed(seed: u64, object_index: usize, k: usize) -> u64 {
    let mut z = seed
        ^ (object_index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (k as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Quality report of a generated set: enough for a reader to see that the data is sane.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct QualityReport {
    /// [`GENERATOR_VERSION`].
    pub generator_version: String,
    /// Hand model name.
    pub hand_model: String,
    /// Side of the generated hands.
    pub side: String,
    /// The set's seed.
    pub seed: u64,
    /// Sequences asked for.
    pub sequences_requested: usize,
    /// Sequences generated (a sequence fails when no grasp is found).
    pub sequences_generated: usize,
    /// Grasp approaches tried, over all sequences.
    pub grasps_tried: usize,
    /// Grasps accepted (one per generated sequence).
    pub grasps_accepted: usize,
    /// Rejected approaches: hand missed the object or started inside it.
    pub rejected_missed: usize,
    /// Rejected approaches: deeper than the penetration limit.
    pub rejected_penetrating: usize,
    /// Rejected approaches: fewer than the required digits (or no thumb) in contact.
    pub rejected_few_contacts: usize,
    /// Power grasps among the generated sequences.
    pub power_grasps: usize,
    /// Precision grasps among the generated sequences.
    pub precision_grasps: usize,
    /// Mean number of digits in contact per grasp.
    pub mean_contact_digits: f64,
    /// Fraction of grasps with each digit in contact (thumb, index, middle, ring, pinky).
    pub digit_contact_rate: [f64; 5],
    /// Fraction of grasps with the palm in contact.
    pub palm_contact_rate: f64,
    /// Deepest penetration of any accepted grasp pose, mm.
    pub max_grasp_penetration_mm: f64,
    /// Deepest penetration over every frame of every sequence, mm.
    pub max_penetration_mm: f64,
    /// Mean over sequences of the mean closest hand-object distance in approach frames, mm.
    pub mean_approach_distance_mm: f64,
    /// Total frames.
    pub frames: usize,
    /// Every sequence's statistics.
    pub sequences: Vec<SequenceStats>,
}

/// Generates `per_object` sequences for each object, in parallel over sequences.
/// `progress` is called once per finished sequence. Sequences whose grasp search fails
/// are counted in the report and skipped.
pub fn synthesize_set(
    objects: &[GraspObject],
    model: &HandModel,
    config: &MotionConfig,
    per_object: usize,
    seed: u64,
    progress: &(dyn Fn() + Sync),
) -> Result<(Vec<SynthSequence>, QualityReport)> {
    let jobs: Vec<(usize, usize)> = (0..objects.len())
        .flat_map(|o| (0..per_object).map(move |k| (o, k)))
        .collect();
    let results: Vec<Result<Option<SynthSequence>>> = jobs
        .par_iter()
        .map(|&(o, k)| {
            let r = synthesize_sequence(&objects[o], model, config, sequence_seed(seed, o, k));
            progress();
            r
        })
        .collect();
    let mut out = Vec::new();
    let mut failed_tally = GraspTally::default();
    for r in results {
        if let Some(s) = r? {
            out.push(s);
        } else {
            failed_tally.tried += config.grasp.max_attempts * 2;
        }
    }
    let stats: Vec<SequenceStats> = out.iter().map(|s| s.stats.clone()).collect();
    let n = stats.len().max(1) as f64;
    let sum_t = |f: fn(&GraspTally) -> usize| stats.iter().map(|s| f(&s.tally)).sum::<usize>();
    let report = QualityReport {
        generator_version: GENERATOR_VERSION.into(),
        hand_model: model.name().into(),
        side: model.side().as_str().into(),
        seed,
        sequences_requested: jobs.len(),
        sequences_generated: stats.len(),
        grasps_tried: sum_t(|t| t.tried) + failed_tally.tried,
        grasps_accepted: stats.len(),
        rejected_missed: sum_t(|t| t.missed),
        rejected_penetrating: sum_t(|t| t.penetrating),
        rejected_few_contacts: sum_t(|t| t.few_contacts),
        power_grasps: stats
            .iter()
            .filter(|s| s.family == GraspFamily::Power)
            .count(),
        precision_grasps: stats
            .iter()
            .filter(|s| s.family == GraspFamily::Precision)
            .count(),
        mean_contact_digits: stats
            .iter()
            .map(|s| s.digits_in_contact.iter().filter(|&&d| d).count() as f64)
            .sum::<f64>()
            / n,
        digit_contact_rate: std::array::from_fn(|d| {
            stats.iter().filter(|s| s.digits_in_contact[d]).count() as f64 / n
        }),
        palm_contact_rate: stats.iter().filter(|s| s.palm_contact).count() as f64 / n,
        max_grasp_penetration_mm: stats
            .iter()
            .map(|s| s.grasp_penetration_mm)
            .fold(0.0, f64::max),
        max_penetration_mm: stats
            .iter()
            .map(|s| s.max_penetration_mm)
            .fold(0.0, f64::max),
        mean_approach_distance_mm: stats
            .iter()
            .map(|s| s.mean_approach_distance_mm)
            .sum::<f64>()
            / n,
        frames: stats.iter().map(|s| s.frames).sum(),
        sequences: stats,
    };
    Ok((out, report))
}
