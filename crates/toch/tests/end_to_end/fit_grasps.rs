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
//! Figures of every variant: the ignored `objective_ablation`, `random_starts_basin` and
//! `penetration_term_sweep` (docs/BENCHMARKS.md).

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
    start: f64,
    fit: f64,
    /// Depth of the fitted hand's deepest vertex inside the object (0 if none).
    fit_depth: f64,
    /// The same for the ground truth.
    gt_depth: f64,
}

fn contact_frames(config: &FitConfig, objects: &[(&str, u64)]) -> Vec<FrameScore> {
    let model = HandModel::builtin(Side::Right).unwrap();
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
        for t in 0..gt.len() {
            if field.c[t].iter().filter(|c| **c).count() >= 30 {
                out.push(FrameScore {
                    start: mean_error(&in_v[t], &gt_v[t]),
                    fit: mean_error(&fit_v[t], &gt_v[t]),
                    fit_depth: depth(&fit_o[t]),
                    gt_depth: depth(&gt_o[t]),
                });
            }
        }
    }
    out
}

const BOTH: &[(&str, u64)] = &[("005_tomato_soup_can", 3), ("061_foam_brick", 5)];

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[test]
fn default_weights_improve_the_contact_frames() {
    let errors = contact_frame_errors(&FitConfig::default(), BOTH);
    assert!(errors.len() >= 100, "{} contact frames", errors.len());
    // An approach frame or two, seen through a few fingertips only, may get worse.
    let improved = errors
        .iter()
        .filter(|(before, after)| after < before)
        .count();
    assert!(
        improved * 100 >= errors.len() * 95,
        "{improved} of {} frames improved",
        errors.len()
    );
    let m = median(errors.iter().map(|e| e.1).collect());
    eprintln!(
        "default weights: median contact-frame MPVPE {:.2} mm",
        m * 1e3
    );
    assert!(m < 2.5e-3, "median MPVPE {m:e} m");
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
/// with 300 + 1,500 L-BFGS iterations. Measured over seeds 0–7 on the can (2026-12-15,
/// block-preconditioned L-BFGS): median contact-frame MPVPE 2.4, 4.4, 3.4, 3.7, 3.5, 2.4,
/// 4.4, 4.0 mm — every start reaches the basin the tracker's start gives (2.9 mm on both
/// objects). (With the earlier Jacobi preconditioning: 5.5–24.3 mm, 3 of 8 within 10 mm.)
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
        ("default weights (official + weak input terms)", d.weights),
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
