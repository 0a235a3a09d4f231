//! Fitting speed: `cargo bench -p toch-fit`. An 8-frame window of the built-in hand on
//! 013_apple (2,000 object points, ~450 correspondences per frame), fitted from the
//! ground truth perturbed by the official noise, L-BFGS (30 + 200 iterations) against the
//! official Adam schedule (100 + 2,000 iterations) on the same analytic gradients.

use std::hint::black_box;
use std::path::Path;

use criterion::{Criterion, criterion_group, criterion_main};
use glam::DVec3;
use toch_field::{CanonicalTemplate, FieldComputer, FieldConfig, ObjectPoints};
use toch_fit::{FitConfig, correspondences, fit_window};
use toch_formats::Npz;
use toch_geom::{clean, read_mesh};
use toch_mano::{Articulation, HandModel, HandParams, PoseMean, Side};

fn bench(c: &mut Criterion) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let model = HandModel::builtin(Side::Right).unwrap();
    let (apple, _) =
        clean(&read_mesh(root.join("fixtures/objects/013_apple.ply")).unwrap()).unwrap();
    // The golden fixture's first placement, as vertices; fit in the object frame.
    let z = Npz::read(root.join("fixtures/golden/field/013_apple.npz")).unwrap();
    let raw = z.require("hands").unwrap().to_f64().unwrap();
    let nv = model.num_vertices();
    let placed: Vec<DVec3> = (0..nv)
        .map(|i| DVec3::from_slice(&raw[i * 3..i * 3 + 3]))
        .collect();
    let hands = vec![placed; 8];
    let pts = ObjectPoints::sample(&apple, 2000, 0).unwrap();
    let field = FieldComputer::new(&apple, &pts, &model, FieldConfig::default())
        .unwrap()
        .compute(&hands)
        .unwrap();
    let template = CanonicalTemplate::new(&model).unwrap();
    let corrs = correspondences(&field, &template);
    // Start: the rest hand translated to the placement's centroid (a rough tracker guess).
    let centroid = hands[0].iter().sum::<DVec3>() / nv as f64;
    let rest_c = model.v_template().iter().sum::<DVec3>() / nv as f64;
    let init: Vec<HandParams> = (0..8)
        .map(|_| HandParams {
            global_orient: DVec3::ZERO,
            articulation: Articulation::AxisAngle(vec![0.0; 45]),
            mean: PoseMean::Flat,
            betas: vec![0.0; 10],
            transl: centroid - rest_c,
        })
        .collect();
    let mut g = c.benchmark_group("fit_8frames_apple_builtin");
    g.sample_size(10);
    for (label, cfg) in [
        ("lbfgs_30_200", FitConfig::default()),
        ("official_adam_100_2000", FitConfig::official_adam()),
    ] {
        g.bench_function(label, |b| {
            b.iter(|| black_box(fit_window(&model, &template, &corrs, &init, &cfg).unwrap()))
        });
        let (_, report) = fit_window(&model, &template, &corrs, &init, &cfg).unwrap();
        eprintln!(
            "{label}: final correspondence RMSE {:.3} mm, {report:?}",
            report.corr_rmse_m * 1e3
        );
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
