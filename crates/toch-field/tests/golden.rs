//! Golden tests: fields against an independent implementation of Algorithm 1 with
//! trimesh 4.5.3 (`xtask/golden/field_reference.py`, the official code's procedure) on two
//! YCB fixtures with the built-in hand in contact.

use std::path::{Path, PathBuf};

use glam::{DVec3, Vec3};
use toch_field::{FieldComputer, FieldConfig, ObjectPoints};
use toch_formats::Npz;
use toch_geom::{MeshBvh, clean, read_mesh};
use toch_mano::{HandModel, Side};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn check(name: &str) {
    let z = Npz::read(root().join(format!("fixtures/golden/field/{name}.npz"))).unwrap();
    let f64s = |k: &str| z.require(k).unwrap().to_f64().unwrap();
    let (pts, nrm) = (f64s("points"), f64s("normals"));
    let n = pts.len() / 3;
    let v3 =
        |v: &[f64], i: usize| Vec3::new(v[3 * i] as f32, v[3 * i + 1] as f32, v[3 * i + 2] as f32);
    let points = ObjectPoints {
        points: (0..n).map(|i| v3(&pts, i)).collect(),
        normals: (0..n).map(|i| v3(&nrm, i).normalize()).collect(),
    };
    let hands_raw = f64s("hands");
    let model = HandModel::builtin(Side::Right).unwrap();
    let nv = model.num_vertices();
    let t = hands_raw.len() / (nv * 3);
    let hands: Vec<Vec<DVec3>> = (0..t)
        .map(|f| {
            (0..nv)
                .map(|i| DVec3::from_slice(&hands_raw[(f * nv + i) * 3..(f * nv + i) * 3 + 3]))
                .collect()
        })
        .collect();
    let (object, _) =
        clean(&read_mesh(root().join(format!("fixtures/objects/{name}.ply"))).unwrap()).unwrap();
    let fc = FieldComputer::new(&object, &points, &model, FieldConfig::default()).unwrap();
    let field = fc.compute(&hands).unwrap();
    let (c_ref, d_ref, y_ref) = (f64s("c"), f64s("d"), f64s("y"));
    let (mut agree, mut both, mut total) = (0usize, 0usize, 0usize);
    let (mut worst_d, mut worst_y) = (0f64, 0f64);
    for f in 0..t {
        let bvh = MeshBvh::new(&model.sealed_mesh(&hands[f]).unwrap()).unwrap();
        for i in 0..n {
            total += 1;
            let (ours, theirs) = (field.c[f][i], c_ref[f * n + i] != 0.0);
            if ours == theirs {
                agree += 1;
            } else {
                // Explain the disagreement: it must be a point within 0.1 mm of the hand
                // surface (trimesh's ray-parity `contains` against our exact test) or a
                // ray grazing within 0.1 mm of the object or hand.
                let sd = bvh.signed_distance(points.points[i]).abs();
                eprintln!(
                    "{name} f{f} p{i}: ours {ours} trimesh {theirs}, point {sd:.2e} m from the hand"
                );
            }
            if ours && theirs {
                both += 1;
                worst_d = worst_d.max((field.d[f][i] as f64 - d_ref[f * n + i]).abs());
                let yr = DVec3::from_slice(&y_ref[(f * n + i) * 3..(f * n + i) * 3 + 3]);
                worst_y = worst_y.max((field.y[f][i].as_dvec3() - yr).length());
            }
        }
    }
    let rate = agree as f64 / total as f64;
    eprintln!(
        "{name}: c agrees on {agree}/{total} ({:.3} %), {both} shared, max |Δd| {worst_d:.2e} m, max |Δy| {worst_y:.2e}",
        rate * 100.0
    );
    assert!(rate >= 0.995, "{name}: c agreement {rate}");
    assert!(
        both > 500,
        "{name}: the reference must exercise real contact"
    );
    assert!(worst_d <= 1e-5, "{name}: |Δd| {worst_d:e} m");
    // y in canonical units (about 1 per hand length): 1e-4 is 20 µm on the hand.
    assert!(worst_y <= 1e-4, "{name}: |Δy| {worst_y:e}");
}

#[test]
fn apple_matches_trimesh() {
    check("013_apple");
}

#[test]
fn bowl_matches_trimesh_including_self_occlusion() {
    check("024_bowl");
}
