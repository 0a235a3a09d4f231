//! Field computation per frame: `cargo bench -p toch-field`.
//!
//! 013_apple (16,384 triangles) with the built-in hand (2,314 triangles) in contact: the
//! four hand placements of the golden fixture, repeated to 32 frames. Reported per batch
//! of 32 frames; divide by 32 for ms per frame. Single-threaded (a 1-thread rayon pool)
//! and with every thread of the machine.

use std::hint::black_box;
use std::path::Path;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use glam::DVec3;
use toch_field::{FieldComputer, FieldConfig, ObjectPoints};
use toch_formats::Npz;
use toch_geom::{clean, read_mesh};
use toch_mano::{HandModel, Side};

fn bench(c: &mut Criterion) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let (object, _) =
        clean(&read_mesh(root.join("fixtures/objects/013_apple.ply")).unwrap()).unwrap();
    let model = HandModel::builtin(Side::Right).unwrap();
    let z = Npz::read(root.join("fixtures/golden/field/013_apple.npz")).unwrap();
    let raw = z.require("hands").unwrap().to_f64().unwrap();
    let nv = model.num_vertices();
    let four: Vec<Vec<DVec3>> = (0..4)
        .map(|f| {
            (0..nv)
                .map(|i| DVec3::from_slice(&raw[(f * nv + i) * 3..(f * nv + i) * 3 + 3]))
                .collect()
        })
        .collect();
    let hands: Vec<Vec<DVec3>> = (0..32).map(|k| four[k % 4].clone()).collect();
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let mut g = c.benchmark_group("field_apple16k_builtin_hand");
    g.throughput(Throughput::Elements(32));
    for n in [2000usize, 8000] {
        let pts = ObjectPoints::sample(&object, n, 0).unwrap();
        let fc = FieldComputer::new(&object, &pts, &model, FieldConfig::default()).unwrap();
        g.bench_function(format!("N{n}_1thread_32frames"), |b| {
            b.iter(|| one.install(|| black_box(fc.compute(&hands).unwrap())))
        });
        g.bench_function(format!("N{n}_all_threads_32frames"), |b| {
            b.iter(|| black_box(fc.compute(&hands).unwrap()))
        });
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10).measurement_time(std::time::Duration::from_secs(4));
    targets = bench
}
criterion_main!(benches);
