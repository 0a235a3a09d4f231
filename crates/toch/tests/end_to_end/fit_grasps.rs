//! The fitting issue's accuracy target on real grasps: synthetic grasp sequences (the
//! auto-grasp of `toch-data`, fingers closed on the object), their ground-truth fields at
//! 2,000 points, and a start perturbed by the official noise (protocol B: 1 cm, 0.05 rad,
//! σ = 0.3 articulation), scored on frames with ≥ 30 correspondences.
//!
//! Measured (can + brick, 112 such frames; 2026-12-15, block-preconditioned L-BFGS): with
//! the official weights the median MPVPE is 2.87 mm (worst 15.6 mm, an approach frame that
//! sees only fingertips) — the shape and pose priors pull the solution off the ground
//! truth (1.29 mm without them). With the priors and temporal terms off, the
//! correspondences alone bring the median to 0.34 mm, which meets the ≤ 1 mm target;
//! frames that see only a few fingers stay worse (the unobserved fingers are free).
//! The default objective weights every other term by what the field observes
//! (2026-12-18): mean 0.90 mm, median 0.41 mm, against 2.42 / 2.06 mm with fixed
//! weights, and better on the frames that see little as well.
//! Figures of every variant: the ignored `objective_ablation`, `observability_sweep`,
//! `random_starts_basin` and `penetration_term_sweep` (docs/BENCHMARKS.md).

use std::path::Path;

use glam::DVec3;
use toch_data::grasp::GraspObject;
use toch_data::motion::{MotionConfig, synthesize_sequence};
use toch_data::perturb::{PerturbConfig, Protocol, perturb};
use toch_field::{FieldComputer, FieldConfig, ObjectPoints};
use toch_fit::{FitConfig, Solver, fit_sequence_with_object};
use toch_geom::{Mesh, clean, read_mesh};
use toch_mano::{HandModel, Side};

fn mesh(name: &str) -> Mesh {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/objects")
        .join(format!("{name}.ply"));
    clean(&read_mesh(&p).unwrap()).unwrap().0
}

fn mean_error(a: &[DVec3], b: &[DVec3]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x - *y).length())
        .sum::<f64>()
        / a.len() as f64
}

/// (MPVPE of the start, MPVPE of the fit) on every frame with ≥ 30 correspondences.
fn contact_frame_errors(config: &FitConfig, objects: &[(&str, u64)]) -> Vec<(f64, f64)> {
    contact_frames(config, objects)
        .into_iter()
        .map(|f| (f.start, f.fit))
        .collect()
}

/// One contact frame's scores, metres.
struct FrameScore {
    /// Correspondences of the frame's ground-truth field.
    correspondences: usize,
    /// The fewest correspondences on any one finger (points whose triangle is skinned
    /// most to one of the finger's joints): 0 when a finger is unseen.
    finger_min: usize,
    start: f64,
    fit: f64,
    /// Depth of the fitted hand's deepest vertex inside the object (0 if none).
    fit_depth: f64,
    /// The same for the ground truth.
    gt_depth: f64,
}

/// Per model vertex, the finger (0–4, by the chain hanging from the root) of the joint it
/// is skinned to most; `None` for the palm.
fn vertex_fingers(model: &HandModel) -> Vec<Option<usize>> {
    let parents = model.parents();
    let nj = model.num_joints();
    let roots: Vec<usize> = (1..nj).filter(|&j| parents[j] == 0).collect();
    let finger_of = |mut j: usize| -> Option<usize> {
        while j != 0 {
            if let Some(f) = roots.iter().position(|&r| r == j) {
                return Some(f);
            }
            j = parents[j] as usize;
        }
        None
    };
    (0..model.num_vertices())
        .map(|v| {
            let j = (0..nj)
                .max_by(|&a, &b| model.weight(v, a).total_cmp(&model.weight(v, b)))
                .unwrap();
            finger_of(j)
        })
        .collect()
}

/// Correspondences per finger (by the finger of their triangle's first corner).
fn finger_counts(
    corrs: &[toch_fit::Correspondence],
    template: &toch_field::CanonicalTemplate,
    fingers: &[Option<usize>],
) -> [usize; 5] {
    let mut per_finger = [0usize; 5];
    for c in corrs {
        let v = template.faces[c.triangle as usize][0] as usize;
        if let Some(Some(f)) = fingers.get(v) {
            per_finger[*f] += 1;
        }
    }
    per_finger
}

/// Every frame with ≥ 30 correspondences (see [`all_frames`]).
fn contact_frames(config: &FitConfig, objects: &[(&str, u64)]) -> Vec<FrameScore> {
    all_frames(config, objects)
        .into_iter()
        .filter(|f| f.correspondences >= 30)
        .collect()
}

/// Every frame's scores.
fn all_frames(config: &FitConfig, objects: &[(&str, u64)]) -> Vec<FrameScore> {
    let model = HandModel::builtin(Side::Right).unwrap();
    let fingers = vertex_fingers(&model);
    let template = toch_field::CanonicalTemplate::new(&model).unwrap();
    let mut out = Vec::new();
    for &(name, seed) in objects {
        let object = mesh(name);
        let g = GraspObject::new(name, object.clone(), 0).unwrap();
        let motion = MotionConfig {
            frames: (60, 60),
            ..MotionConfig::default()
        };
        let gt = synthesize_sequence(&g, &model, &motion, seed)
            .unwrap()
            .unwrap()
            .sequence;
        let points = ObjectPoints::sample(&object, 2000, 1).unwrap();
        let fc = FieldComputer::new(&object, &points, &model, FieldConfig::default()).unwrap();
        let field = fc
            .compute(&gt.hand_vertices_object_frame(&model).unwrap())
            .unwrap();
        let start = perturb(&gt, &model, &PerturbConfig::protocol(Protocol::B, None), 9).unwrap();
        let grid = toch_fit::penetration_grid(&object).unwrap();
        let (fitted, _) =
            fit_sequence_with_object(&model, &field, &start, config, Some(&grid)).unwrap();
        let gt_v = gt.hand_vertices_world(&model).unwrap();
        let in_v = start.hand_vertices_world(&model).unwrap();
        let fit_v = fitted.hand_verts.clone().unwrap();
        // Object frame = world here only if the object does not move: measure depth in
        // the object's frame through the sequences' own transforms.
        let gt_o = gt.hand_vertices_object_frame(&model).unwrap();
        let fit_o = fitted.hand_vertices_object_frame(&model).unwrap();
        let depth = |v: &[DVec3]| {
            v.iter()
                .filter_map(|p| grid.sample(p.as_vec3()).map(|(d, _)| (-d).max(0.0) as f64))
                .fold(0.0, f64::max)
        };
        let corrs = toch_fit::correspondences(&field, &template);
        for t in 0..gt.len() {
            let per_finger = finger_counts(&corrs[t], &template, &fingers);
            out.push(FrameScore {
                correspondences: corrs[t].len(),
                finger_min: per_finger.iter().copied().min().unwrap_or(0),
                start: mean_error(&in_v[t], &gt_v[t]),
                fit: mean_error(&fit_v[t], &gt_v[t]),
                fit_depth: depth(&fit_o[t]),
                gt_depth: depth(&gt_o[t]),
            });
        }
    }
    out
}

const BOTH: &[(&str, u64)] = &[("005_tomato_soup_can", 3), ("061_foam_brick", 5)];

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn mean(v: impl IntoIterator<Item = f64>) -> f64 {
    let (sum, n) = v
        .into_iter()
        .fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    sum / n.max(1) as f64
}

fn worst(v: impl IntoIterator<Item = f64>) -> f64 {
    v.into_iter().fold(0.0, f64::max)
}

/// The fitting issue's targets with the default objective (observability weighting on):
/// contact frames (≥ 30 correspondences) ≤ 1 mm mean MPVPE, worst ≤ 3 mm among those
/// the field sees every finger of (≥ 3 correspondences each), no contact frame worse
/// than the fixed weights' 6.1 mm; the frames with fewer correspondences no worse than
/// with the fixed weights. Measured (2026-12-18): 0.90 mm mean, 0.41 mm median, worst
/// 5.1 mm (an approach frame that sees the palm and thumb only) and 0.88 mm where every
/// finger is seen; frames with < 30 correspondences 3.35 mm mean, 4.7 mm worst. The
/// fixed weights: 2.42 mm mean, 6.1 mm worst; 5.87 and 8.8 mm.
#[test]
fn default_weights_reach_a_millimetre_where_the_field_sees_the_hand() {
    let frames = all_frames(&FitConfig::default(), BOTH);
    let fixed = FitConfig {
        weights: toch_fit::FitWeights {
            observability: 0.0,
            ..toch_fit::FitWeights::default()
        },
        ..FitConfig::default()
    };
    let frames_fixed = all_frames(&fixed, BOTH);
    let contact: Vec<&FrameScore> = frames.iter().filter(|f| f.correspondences >= 30).collect();
    assert!(contact.len() >= 100, "{} contact frames", contact.len());
    let m = mean(contact.iter().map(|f| f.fit));
    let seen: Vec<f64> = contact
        .iter()
        .filter(|f| f.finger_min >= 3)
        .map(|f| f.fit)
        .collect();
    assert!(seen.len() >= 30, "{} frames see every finger", seen.len());
    eprintln!(
        "default weights: contact-frame MPVPE mean {:.2} mm, median {:.2} mm, worst {:.1} mm; \
         every finger seen: worst {:.2} mm ({} frames)",
        m * 1e3,
        median(contact.iter().map(|f| f.fit).collect()) * 1e3,
        worst(contact.iter().map(|f| f.fit)) * 1e3,
        worst(seen.iter().copied()) * 1e3,
        seen.len()
    );
    assert!(m <= 1.0e-3, "mean contact-frame MPVPE {m:e} m");
    assert!(worst(seen.iter().copied()) <= 3e-3, "{seen:?}");
    assert!(worst(contact.iter().map(|f| f.fit)) <= 6.1e-3);
    // Frames that see little keep the fixed weights' behaviour (the weighting leaves
    // what the field does not see alone).
    let sparse = |fs: &[FrameScore]| -> Vec<f64> {
        fs.iter()
            .filter(|f| f.correspondences < 30)
            .map(|f| f.fit)
            .collect()
    };
    let (a, b) = (sparse(&frames), sparse(&frames_fixed));
    assert!(!a.is_empty());
    eprintln!(
        "frames with < 30 correspondences: mean {:.2} mm (fixed weights {:.2}), worst {:.1} mm ({:.1})",
        mean(a.iter().copied()) * 1e3,
        mean(b.iter().copied()) * 1e3,
        worst(a.iter().copied()) * 1e3,
        worst(b.iter().copied()) * 1e3
    );
    assert!(mean(a.iter().copied()) <= mean(b.iter().copied()) * 1.05 + 1e-4);
    assert!(worst(a.iter().copied()) <= worst(b.iter().copied()) * 1.05 + 1e-4);
    // And every contact frame is better than its start.
    assert!(contact.iter().all(|f| f.fit < f.start));
}

#[test]
fn correspondences_alone_recover_the_hand_to_a_millimetre() {
    let defaults = FitConfig::default();
    let config = FitConfig {
        stage2: Solver::lbfgs(1000),
        weights: toch_fit::FitWeights {
            shape: 0.0,
            pose: 0.0,
            pose_velocity: 0.0,
            joint_accel: 0.0,
            ..toch_fit::FitWeights::official()
        },
        ..defaults
    };
    let errors = contact_frame_errors(&config, BOTH);
    let m = median(errors.iter().map(|e| e.1).collect());
    eprintln!(
        "correspondences only: median contact-frame MPVPE {:.2} mm",
        m * 1e3
    );
    assert!(m <= 1e-3, "median MPVPE {m:e} m");
}

/// The official random start (every parameter ~ N(0, 1), the hand about a metre away)
/// with 300 + 1,500 L-BFGS iterations, default objective. Measured over seeds 0–7 on the
/// can (2026-12-18): median contact-frame MPVPE 1.9, 3.1, 1.9, 2.0, 2.1, 2.1, 2.7, 1.9 mm
/// — every start reaches the right basin (fixed weights, 2026-12-15: 2.4–4.4 mm; with the
/// earlier Jacobi preconditioning: 5.5–24.3 mm, 3 of 8 within 10 mm).
/// A minute on two cores, so not part of `cargo xtask ci`: run with
/// `cargo test -p toch --test end_to_end -- --ignored --nocapture fit_grasps::random`.
#[test]
#[ignore = "a one-minute measurement"]
fn random_starts_basin() {
    let mut medians = Vec::new();
    for seed in 0..8 {
        let config = FitConfig {
            init: toch_fit::Init::Random { seed },
            stage1: Solver::lbfgs(300),
            stage2: Solver::lbfgs(1500),
            ..FitConfig::default()
        };
        let errors = contact_frame_errors(&config, &BOTH[..1]);
        medians.push(median(errors.iter().map(|e| e.1).collect()));
    }
    assert!(medians.iter().all(|m| *m < 0.006), "{medians:?}");
    eprintln!(
        "random-start medians (mm): {:?}",
        medians
            .iter()
            .map(|m| (m * 1e4).round() / 10.0)
            .collect::<Vec<_>>()
    );
}

/// The optional penetration term on the same contact frames, at weights 0, 10, 100 and
/// 1,000 (official weights otherwise): median MPVPE and the median depth of the deepest
/// vertex inside the object. A measurement (figures in docs/BENCHMARKS.md), so ignored:
/// `cargo test -p toch --test end_to_end -- --ignored --nocapture fit_grasps::penetration`.
#[test]
#[ignore = "a measurement"]
fn penetration_term_sweep() {
    for w in [0.0, 10.0, 100.0, 1000.0] {
        let defaults = FitConfig::default();
        let config = FitConfig {
            weights: toch_fit::FitWeights {
                penetration: w,
                ..defaults.weights
            },
            ..defaults
        };
        let f = contact_frames(&config, BOTH);
        let gt_depth = median(f.iter().map(|s| s.gt_depth).collect());
        eprintln!(
            "penetration weight {w}: median MPVPE {:.2} mm, median deepest vertex {:.2} mm \
             (ground truth {:.2} mm), {} frames",
            median(f.iter().map(|s| s.fit).collect()) * 1e3,
            median(f.iter().map(|s| s.fit_depth).collect()) * 1e3,
            gt_depth * 1e3,
            f.len()
        );
    }
}

/// The observability weighting λ swept (default weights otherwise): contact frames' mean,
/// median and worst MPVPE, the worst frame that sees every finger, and the frames with
/// fewer correspondences. A measurement (figures in docs/BENCHMARKS.md):
/// `cargo test -p toch --test end_to_end -- --ignored --nocapture fit_grasps::observability`.
#[test]
#[ignore = "a measurement"]
fn observability_sweep() {
    for lambda in [0.0, 1.0, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7] {
        let d = FitConfig::default();
        let config = FitConfig {
            weights: toch_fit::FitWeights {
                observability: lambda,
                ..d.weights
            },
            ..d
        };
        let frames = all_frames(&config, BOTH);
        let contact: Vec<f64> = frames
            .iter()
            .filter(|f| f.correspondences >= 30)
            .map(|f| f.fit)
            .collect();
        let seen = frames
            .iter()
            .filter(|f| f.correspondences >= 30 && f.finger_min >= 3)
            .map(|f| f.fit);
        let sparse: Vec<f64> = frames
            .iter()
            .filter(|f| f.correspondences < 30)
            .map(|f| f.fit)
            .collect();
        eprintln!(
            "observability {lambda:e}: contact frames mean {:.2} mm, median {:.2}, worst {:.1}; \
             every finger seen: worst {:.2}; < 30 correspondences: mean {:.2}, worst {:.1}",
            mean(contact.iter().copied()) * 1e3,
            median(contact.clone()) * 1e3,
            worst(contact.iter().copied()) * 1e3,
            worst(seen) * 1e3,
            mean(sparse.iter().copied()) * 1e3,
            worst(sparse.iter().copied()) * 1e3
        );
    }
}

/// The objective's terms switched off one group at a time (default solver settings):
/// median and worst contact-frame MPVPE. A measurement (figures in docs/BENCHMARKS.md):
/// `cargo test -p toch --test end_to_end -- --ignored --nocapture fit_grasps::ablation`.
#[test]
#[ignore = "a measurement"]
fn objective_ablation() {
    let d = FitConfig::default();
    let w = toch_fit::FitWeights::official();
    let no_priors = toch_fit::FitWeights {
        shape: 0.0,
        pose: 0.0,
        ..w
    };
    let no_temporal = toch_fit::FitWeights {
        pose_velocity: 0.0,
        joint_accel: 0.0,
        ..w
    };
    let corr_only = toch_fit::FitWeights {
        pose_velocity: 0.0,
        joint_accel: 0.0,
        ..no_priors
    };
    for (label, weights) in [
        (
            "default weights (official + weak input terms + observability weighting)",
            d.weights,
        ),
        (
            "fixed weights (the default without observability weighting)",
            toch_fit::FitWeights {
                observability: 0.0,
                ..d.weights
            },
        ),
        ("official weights", w),
        ("no shape/pose priors", no_priors),
        ("no temporal terms", no_temporal),
        ("correspondences only", corr_only),
    ] {
        let f = contact_frames(&FitConfig { weights, ..d }, BOTH);
        let fit: Vec<f64> = f.iter().map(|s| s.fit).collect();
        eprintln!(
            "{label}: median MPVPE {:.2} mm, worst {:.1} mm, {} frames",
            median(fit.clone()) * 1e3,
            fit.iter().copied().fold(0.0, f64::max) * 1e3,
            fit.len()
        );
    }
}

/// A motion the project's generator did not make: the hand (unrotated, so its palm side
/// meets the box) sweeps along a straight line through the sugar box's side, from 6 cm
/// out to 2 cm in, its fingers curling and opening again over the 90 frames. The
/// ground-truth field from the official noise start, with the default objective.
/// Measured (2026-12-18): every frame has ≥ 30 correspondences and sees every finger;
/// MPVPE mean 0.68 mm, worst 1.23 mm (fixed weights: 1.60 and 3.34 mm). Turned a
/// quarter about z, the same sweep sees the fingertips only and both stay near 2 mm (2.01
/// against 2.17 mean): what the field does not see, no weighting recovers.
#[test]
fn a_sweep_through_the_surface_with_changing_curl_is_recovered() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let object = mesh("004_sugar_box");
    let bb = object.aabb();
    let centre = bb.center().as_dvec3();
    let half = (bb.extents() * 0.5).as_dvec3();
    let t_len = 90;
    let z = DVec3::ZERO;
    let np = model.articulated_len();
    let mut pose = Vec::new();
    let mut transl = Vec::new();
    for t in 0..t_len {
        let s = t as f64 / (t_len - 1) as f64;
        // Curl every finger joint about its local z axis, 0 → 0.9 → 0 rad.
        let curl = 0.9 * (std::f64::consts::PI * s).sin();
        let mut p = vec![0.0; np];
        for j in 0..np / 3 {
            p[3 * j + 2] = curl * if j % 3 == 0 { 0.5 } else { 1.0 };
        }
        pose.push(p);
        // Along +x from outside the box's side to 2 cm inside it.
        transl.push(centre + DVec3::new(half.x + 0.06 - 0.08 * s, 0.0, 0.0));
    }
    let gt = toch_field::Sequence {
        hand_global_orient: vec![z; t_len],
        hand_pose: pose,
        hand_transl: transl,
        hand_betas: vec![0.0; model.num_betas()],
        side: Side::Right,
        obj_global_orient: vec![z; t_len],
        obj_transl: vec![z; t_len],
        fps: 30.0,
        hand_verts: None,
        hand_joints: None,
        contact: None,
        object_name: None,
    };
    let points = ObjectPoints::sample(&object, 2000, 1).unwrap();
    let fc = FieldComputer::new(&object, &points, &model, FieldConfig::default()).unwrap();
    let field = fc
        .compute(&gt.hand_vertices_object_frame(&model).unwrap())
        .unwrap();
    let start = perturb(&gt, &model, &PerturbConfig::protocol(Protocol::B, None), 4).unwrap();
    let score = |config: &FitConfig| -> Vec<(usize, f64)> {
        let (fitted, _) = toch_fit::fit_sequence(&model, &field, &start, config).unwrap();
        let gt_v = gt.hand_vertices_world(&model).unwrap();
        let fit_v = fitted.hand_verts.unwrap();
        (0..t_len)
            .map(|t| {
                let n = field.c[t].iter().filter(|c| **c).count();
                (n, mean_error(&fit_v[t], &gt_v[t]))
            })
            .collect()
    };
    let fixed = FitConfig {
        weights: toch_fit::FitWeights {
            observability: 0.0,
            ..toch_fit::FitWeights::default()
        },
        ..FitConfig::default()
    };
    let (ours, theirs) = (score(&FitConfig::default()), score(&fixed));
    let contact = |s: &[(usize, f64)]| -> Vec<f64> {
        s.iter()
            .filter(|(n, _)| *n >= 30)
            .map(|(_, e)| *e)
            .collect()
    };
    let (a, b) = (contact(&ours), contact(&theirs));
    assert!(a.len() >= 30, "{} contact frames", a.len());
    eprintln!(
        "sweep: {} contact frames, MPVPE mean {:.2} mm (fixed weights {:.2}), worst {:.2} mm ({:.2}); \
         all {t_len} frames mean {:.2} mm ({:.2})",
        a.len(),
        mean(a.iter().copied()) * 1e3,
        mean(b.iter().copied()) * 1e3,
        worst(a.iter().copied()) * 1e3,
        worst(b.iter().copied()) * 1e3,
        mean(ours.iter().map(|p| p.1)) * 1e3,
        mean(theirs.iter().map(|p| p.1)) * 1e3,
    );
    assert!(mean(a.iter().copied()) <= 1.0e-3);
    assert!(worst(a.iter().copied()) <= 3.0e-3);
    assert!(mean(ours.iter().map(|p| p.1)) < mean(theirs.iter().map(|p| p.1)));
}
