//! A small synthetic MANO-structured model for tests: an open ellipsoid "finger" with a
//! 5-joint tree, random blend shapes and PCA basis, seeded.

use glam::{DVec3, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use toch_mano::{HandModel, HandModelParts, Side};

pub fn toy_model(seed: u64) -> HandModel {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let segments = 12;
    let rings = 10;
    let closed = toch_geom::shapes::ellipsoid(Vec3::new(0.02, 0.015, 0.08), segments, rings);
    // Open the bottom: drop the south pole's fan (its faces come second in each pair).
    let south = closed.num_vertices() as u32 - 1;
    let faces: Vec<[u32; 3]> = closed
        .faces()
        .iter()
        .copied()
        .filter(|f| !f.contains(&south))
        .collect();
    let mut v_template: Vec<DVec3> = closed.vertices()[..south as usize]
        .iter()
        .map(|v| v.as_dvec3())
        .collect();
    for v in &mut v_template {
        *v += DVec3::new(0.0, 0.0, 0.08);
    }
    let nv = v_template.len();
    let ring: Vec<u32> = (0..segments)
        .map(|s| 1 + (rings - 2) * segments + s)
        .collect();
    // Joints: 0 at the base, 1–2 up the middle, 3–4 a branch.
    let parents = vec![-1, 0, 1, 0, 3];
    let joint_pos = [
        DVec3::new(0.0, 0.0, 0.01),
        DVec3::new(0.0, 0.0, 0.06),
        DVec3::new(0.0, 0.0, 0.11),
        DVec3::new(0.01, 0.0, 0.04),
        DVec3::new(0.012, 0.002, 0.09),
    ];
    let nj = parents.len();
    // Skinning weights: softmax of −distance², sparse-ish.
    let mut weights = vec![0.0; nv * nj];
    for (i, v) in v_template.iter().enumerate() {
        let e: Vec<f64> = joint_pos
            .iter()
            .map(|j| (-(*v - *j).length_squared() / 4e-4).exp())
            .collect();
        let z: f64 = e.iter().sum();
        for k in 0..nj {
            let w = e[k] / z;
            weights[i * nj + k] = if w < 1e-3 { 0.0 } else { w };
        }
        let z2: f64 = weights[i * nj..(i + 1) * nj].iter().sum();
        for k in 0..nj {
            weights[i * nj + k] /= z2;
        }
    }
    // Regressor: each joint is the mean of its 4 nearest vertices.
    let mut j_regressor = Vec::new();
    for (k, j) in joint_pos.iter().enumerate() {
        let mut idx: Vec<usize> = (0..nv).collect();
        idx.sort_by(|a, b| {
            (v_template[*a] - *j)
                .length()
                .total_cmp(&(v_template[*b] - *j).length())
        });
        for &i in &idx[..4] {
            j_regressor.push((k as u32, i as u32, 0.25));
        }
    }
    let s = 4;
    let shapedirs = (0..nv * 3 * s)
        .map(|_| rng.random_range(-0.01..0.01))
        .collect();
    let np = 9 * (nj - 1);
    let posedirs = (0..nv * 3 * np)
        .map(|_| rng.random_range(-0.002..0.002))
        .collect();
    let n_art = 3 * (nj - 1);
    let k = 6;
    let pca_components = (0..k * n_art)
        .map(|_| rng.random_range(-0.5..0.5))
        .collect();
    let pca_mean = (0..n_art).map(|_| rng.random_range(-0.2..0.2)).collect();
    HandModel::new(HandModelParts {
        name: "toy".into(),
        side: Side::Right,
        v_template,
        faces,
        shapedirs,
        num_betas: s,
        posedirs,
        j_regressor,
        weights,
        parents,
        pca_components,
        pca_mean,
        fingertips: [0, 1, 2, 3, 4],
        wrist_ring: Some(ring),
    })
    .unwrap()
}
