//! Fitting speed: `cargo bench -p toch-fit`. An 8-frame window: the built-in hand on
//! 013_apple (2,000 object points, ~450 correspondences per frame), started from the
//! ground truth perturbed by the official noise. L-BFGS (30 + 800 iterations, which
//! converges here) against the official Adam schedule (100 + 2,000 iterations) on the
//! same analytic gradients; the final correspondence RMSE and MPVPE of each are printed.

mod common;

use std::hint::black_box;

use common::{ground_truth, perturbed};
use criterion::{Criterion, criterion_group, criterion_main};
use toch_field::{FieldComputer, FieldConfig, ObjectPoints};
use toch_fit::{FitConfig, fit_sequence};
use toch_mano::{HandModel, Side};

fn bench(c: &mut Criterion) {
    let model = HandModel::builtin(Side::Right).unwrap();
    let (apple, gt) = ground_truth(&model, 8);
    let pts = ObjectPoints::sample(&apple, 2000, 0).unwrap();
    let field = FieldComputer::new(&apple, &pts, &model, FieldConfig::default())
        .unwrap()
        .compute(&gt.hand_vertices_object_frame(&model).unwrap())
        .unwrap();
    let noisy = perturbed(&gt, 7);
    let gt_v = gt.hand_vertices_world(&model).unwrap();
    let lbfgs = FitConfig::default(); // L-BFGS, 30 + 800 iterations
    let mut g = c.benchmark_group("fit_8frames_apple_builtin");
    g.sample_size(10);
    for (label, cfg) in [
        ("lbfgs_30_800", lbfgs),
        ("official_adam_100_2000", FitConfig::official_adam()),
    ] {
        g.bench_function(label, |b| {
            b.iter(|| black_box(fit_sequence(&model, &field, &noisy, &cfg).unwrap()))
        });
        let (fit, report) = fit_sequence(&model, &field, &noisy, &cfg).unwrap();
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
            "{label}: correspondence RMSE {:.3} mm, MPVPE {:.2} mm, {report:?}",
            report.corr_rmse_m * 1e3,
            mpvpe * 1e3
        );
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
