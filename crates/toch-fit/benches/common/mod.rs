//! Shared by the fitting tests and benchmark: a ground-truth interaction on a fixture
//! and its noisy start, its field, and a push into the object.

use std::path::Path;

use glam::{DMat3, DVec3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use toch_field::Sequence;
use toch_formats::Npz;
use toch_geom::{Mesh, clean, read_mesh};
use toch_mano::{HandModel, Side};

/// The workspace root.
pub fn root() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A ground-truth sequence: the golden field fixture's first hand placement on the apple
/// (recovered as a rigid pose by Kabsch), with fingers curling slowly over `t` frames.
pub fn ground_truth(model: &HandModel, t: usize) -> (Mesh, Sequence) {
    let (apple, _) =
        clean(&read_mesh(root().join("fixtures/objects/013_apple.ply")).unwrap()).unwrap();
    let z = Npz::read(root().join("fixtures/golden/field/013_apple.npz")).unwrap();
    let raw = z.require("hands").unwrap().to_f64().unwrap();
    let nv = model.num_vertices();
    let placed: Vec<DVec3> = (0..nv)
        .map(|i| DVec3::from_slice(&raw[i * 3..i * 3 + 3]))
        .collect();
    let rest = model.v_template();
    let (cr, cp) = (
        rest.iter().sum::<DVec3>() / nv as f64,
        placed.iter().sum::<DVec3>() / nv as f64,
    );
    let mut h = DMat3::ZERO;
    for (a, b) in rest.iter().zip(&placed) {
        let (a, b) = (*a - cr, *b - cp);
        h.x_axis += b * a.x;
        h.y_axis += b * a.y;
        h.z_axis += b * a.z;
    }
    // Polar decomposition by averaging with the inverse transpose (h is well conditioned).
    let mut r = h * (1.0 / h.x_axis.length().max(1e-12));
    for _ in 0..100 {
        r = (r + r.inverse().transpose()) * 0.5;
    }
    let j0 = model.joints_template()[0];
    let go = toch_mano::rotation::rotation_vector(r);
    let transl = cp - r * (cr - j0) - j0;
    let seq = Sequence {
        hand_global_orient: vec![go; t],
        hand_pose: (0..t)
            .map(|f| {
                (0..45)
                    .map(|k| {
                        if k % 3 == 2 && k >= 3 {
                            0.15 + 0.01 * f as f64
                        } else {
                            0.0
                        }
                    })
                    .collect()
            })
            .collect(),
        hand_transl: (0..t)
            .map(|f| transl + DVec3::new(0.0, 0.0, 0.0005 * f as f64))
            .collect(),
        hand_betas: vec![0.0; 10],
        side: Side::Right,
        obj_global_orient: vec![DVec3::ZERO; t],
        obj_transl: vec![DVec3::ZERO; t],
        fps: 30.0,
        hand_verts: None,
        hand_joints: None,
        contact: None,
        object_name: None,
    };
    (apple, seq)
}

/// The official synthetic noise: 1 cm on translation, 0.05 rad on orientation, and
/// articulation noise equal in norm to σ = 0.3 on 24 orthonormal PCA coefficients
/// (σ = 0.3·√(24/45) per axis-angle component).
pub fn perturbed(gt: &Sequence, seed: u64) -> Sequence {
    let mut noisy = gt.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = |s: f64| Normal::new(0.0, s).unwrap();
    let art = 0.3 * (24.0f64 / 45.0).sqrt();
    for f in 0..gt.len() {
        noisy.hand_transl[f] += DVec3::new(
            n(0.01).sample(&mut rng),
            n(0.01).sample(&mut rng),
            n(0.01).sample(&mut rng),
        );
        noisy.hand_global_orient[f] += DVec3::new(
            n(0.05).sample(&mut rng),
            n(0.05).sample(&mut rng),
            n(0.05).sample(&mut rng),
        );
        for v in noisy.hand_pose[f].iter_mut() {
            *v += n(art).sample(&mut rng);
        }
    }
    noisy
}

/// The ground-truth TOCH field of `seq` on `points` object points of `mesh` (seed 0).
pub fn field_of(
    mesh: &Mesh,
    seq: &Sequence,
    model: &HandModel,
    points: usize,
) -> toch_field::TochField {
    let pts = toch_field::ObjectPoints::sample(mesh, points, 0).unwrap();
    toch_field::FieldComputer::new(mesh, &pts, model, toch_field::FieldConfig::default())
        .unwrap()
        .compute(&seq.hand_vertices_object_frame(model).unwrap())
        .unwrap()
}

/// A translation of `depth` metres from the hand of `seq`'s first frame (its vertex
/// centroid) toward the centroid of `mesh`'s vertices: added to the hand's translation,
/// it pushes the hand into the object.
#[allow(dead_code)] // the tests use it, the benchmark does not
pub fn push_toward(mesh: &Mesh, seq: &Sequence, model: &HandModel, depth: f64) -> DVec3 {
    let centre =
        mesh.vertices().iter().map(|v| v.as_dvec3()).sum::<DVec3>() / mesh.vertices().len() as f64;
    let v0 = seq.hand_vertices_world(model).unwrap();
    let hand = v0[0].iter().sum::<DVec3>() / v0[0].len() as f64;
    (centre - hand).normalize() * depth
}
