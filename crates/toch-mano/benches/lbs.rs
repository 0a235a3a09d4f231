//! Forward pass and forward + Jᵀr per frame, single-threaded: `cargo bench -p toch-mano`.
//! `forward_subset_all` is the fitter's pass before it shared the rest shape,
//! `forward_from_rest_shape` its pass now.
//!
//! Models: the built-in hand (1,159 vertices, no pose blend shapes) and the MANO-layout
//! golden model (778 vertices, 10 betas, full 135-column pose blend shapes, i.e. the
//! cost profile of real MANO).

use std::hint::black_box;
use std::path::Path;

use criterion::{Criterion, criterion_group, criterion_main};
use glam::DVec3;
use toch_mano::{Articulation, HandModel, HandParams, LoadOptions, PoseMean, Side};

fn params(m: &HandModel) -> HandParams {
    let n = m.articulated_len();
    HandParams {
        global_orient: DVec3::new(0.3, -0.5, 0.2),
        articulation: Articulation::AxisAngle(
            (0..n).map(|k| ((k as f64) * 0.37).sin() * 0.4).collect(),
        ),
        mean: PoseMean::Flat,
        betas: (0..m.num_betas()).map(|k| (k as f64 * 0.7).cos()).collect(),
        transl: DVec3::new(0.01, 0.02, 0.3),
    }
}

fn bench(c: &mut Criterion) {
    let mano = HandModel::load(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/golden/mano/mano.npz"),
        LoadOptions {
            side: Some(Side::Right),
            ..LoadOptions::default()
        },
    )
    .unwrap();
    for (label, m) in [
        ("builtin_1159v", HandModel::builtin(Side::Right).unwrap()),
        ("mano_layout_778v", mano),
    ] {
        let p = params(&m);
        let mut g = c.benchmark_group(label);
        g.bench_function("forward", |b| {
            b.iter(|| black_box(m.forward(black_box(&p)).unwrap()))
        });
        let r: Vec<DVec3> = (0..m.num_vertices())
            .map(|i| DVec3::splat((i as f64 * 0.1).sin()))
            .collect();
        // A fitter's frame: every vertex posed from the sequence's rest shape, computed
        // once outside the loop (`HandModel::shaped`).
        let all: Vec<u32> = (0..m.num_vertices() as u32).collect();
        let shaped = m.shaped(&p.betas).unwrap();
        g.bench_function("forward_from_rest_shape", |b| {
            b.iter(|| {
                black_box(
                    m.forward_state_shaped(&shaped, black_box(&p), &all)
                        .unwrap(),
                )
            })
        });
        g.bench_function("forward_subset_all", |b| {
            b.iter(|| black_box(m.forward_state_subset(black_box(&p), &all).unwrap()))
        });
        g.bench_function("forward_plus_jtr", |b| {
            b.iter(|| {
                let s = m.forward_state(black_box(&p)).unwrap();
                black_box(s.jtr(&m, &r, None))
            })
        });
        g.finish();
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(3));
    targets = bench
}
criterion_main!(benches);
