//! Fitting speed: `cargo bench -p toch-fit`. The setting: a 30-frame window, the
//! built-in hand on 013_apple (2,000 object points, ~420 correspondences per frame),
//! started from the ground truth perturbed by the official noise, **single-threaded**
//! (a one-thread rayon pool). Block-preconditioned L-BFGS (30 + 300 iterations, stopping
//! at convergence) against the official Adam schedule (100 + 2,000 iterations) on the
//! official objective and the same analytic gradients, then the default (L-BFGS with the
//! weak data terms to the input and the observability weighting) and the same without
//! the weighting; each one's final objective, correspondence RMSE, MPVPE
//! and iteration counts are printed once. Then the default with refine's object terms
//! (penetration and contact against the apple's grid). Then hold averaging of a 300-frame sequence
//! whose object moves throughout (every frame averaged, the worst case).

mod common;

use std::hint::black_box;

use common::{field_of, ground_truth, perturbed};
use criterion::{Criterion, criterion_group, criterion_main};
use toch_fit::{FitConfig, FitWeights, HoldConfig, average_holds, fit_sequence};
use toch_mano::{HandModel, Side};

const FRAMES: usize = 30;

fn bench(c: &mut Criterion) {
    let model = HandModel::builtin(Side::Right).unwrap();
    let (apple, gt) = ground_truth(&model, FRAMES);
    let field = field_of(&apple, &gt, &model, 2000);
    let noisy = perturbed(&gt, 7);
    let gt_v = gt.hand_vertices_world(&model).unwrap();
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let mut g = c.benchmark_group("fit_30frames_apple_1thread");
    g.sample_size(10);
    let official = FitConfig {
        weights: FitWeights::official(),
        ..FitConfig::default()
    };
    for (label, cfg) in [
        ("lbfgs_official_objective", official),
        ("official_adam_100_2000", FitConfig::official_adam()),
        ("lbfgs_default", FitConfig::default()),
        (
            "lbfgs_default_fixed_weights",
            FitConfig {
                weights: FitWeights {
                    observability: 0.0,
                    ..FitWeights::default()
                },
                ..FitConfig::default()
            },
        ),
    ] {
        g.bench_function(label, |b| {
            b.iter(|| {
                one.install(|| black_box(fit_sequence(&model, &field, &noisy, &cfg).unwrap()))
            })
        });
        let (fit, report) = one.install(|| fit_sequence(&model, &field, &noisy, &cfg).unwrap());
        let v = fit.hand_verts.unwrap();
        let mpvpe: f64 = v
            .iter()
            .zip(&gt_v)
            .map(|(a, b)| {
                a.iter()
                    .zip(b)
                    .map(|(x, y)| (*x - *y).length())
                    .sum::<f64>()
                    / a.len() as f64
            })
            .sum::<f64>()
            / v.len() as f64;
        eprintln!(
            "{label}: objective {:.6e}, correspondence RMSE {:.4} mm, MPVPE {:.3} mm, \
             {} correspondences/frame, stage 1 {} iterations / {} evaluations ({}), \
             stage 2 {} / {} ({})",
            report.stage2.cost,
            report.corr_rmse_m * 1e3,
            mpvpe * 1e3,
            report.correspondences / FRAMES,
            report.stage1.iterations,
            report.stage1.evaluations,
            report.stage1.stopped,
            report.stage2.iterations,
            report.stage2.evaluations,
            report.stage2.stopped,
        );
    }
    // Refine's object terms (penetration 100 in every frame; contact 3 while the object
    // is carried, which this apple never is): each evaluation then poses every vertex.
    let grid = toch_fit::penetration_grid(&apple).unwrap();
    let with_object = FitConfig {
        weights: FitWeights {
            penetration: 100.0,
            contact: 3.0,
            ..FitWeights::default()
        },
        ..FitConfig::default()
    };
    g.bench_function("lbfgs_default_with_object_terms", |b| {
        b.iter(|| {
            one.install(|| {
                black_box(
                    toch_fit::fit_sequence_with_object(
                        &model,
                        &field,
                        &noisy,
                        &with_object,
                        Some(&grid),
                    )
                    .unwrap(),
                )
            })
        })
    });
    g.finish();
}

fn bench_hold(c: &mut Criterion) {
    let model = HandModel::builtin(Side::Right).unwrap();
    let (_, mut gt) = ground_truth(&model, 300);
    // Carried at 3 cm/s while turning slowly: every frame is held.
    for f in 0..gt.len() {
        gt.obj_transl[f] = glam::DVec3::new(0.001 * f as f64, 0.0, 0.0);
        gt.obj_global_orient[f] = glam::DVec3::new(0.0, 0.002 * f as f64, 0.0);
    }
    let noisy = perturbed(&gt, 7);
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let cfg = HoldConfig::default();
    let (_, report) = average_holds(&noisy, &model, &cfg).unwrap();
    assert_eq!(report.frames(), 300);
    let mut g = c.benchmark_group("hold_300frames_1thread");
    g.sample_size(20);
    g.bench_function("average_holds", |b| {
        b.iter(|| one.install(|| black_box(average_holds(&noisy, &model, &cfg).unwrap())))
    });
    g.finish();
}

criterion_group!(benches, bench, bench_hold);
criterion_main!(benches);
