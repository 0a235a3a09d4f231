//! The sequence file: round trip, validation, posing in the object frame.

use glam::DVec3;
use toch_field::Sequence;
use toch_formats::Array;
use toch_mano::{HandModel, Side};

fn seq(t: usize) -> Sequence {
    Sequence {
        hand_global_orient: (0..t)
            .map(|k| DVec3::new(0.1 * k as f64, 0.0, 0.0))
            .collect(),
        hand_pose: vec![vec![0.05; 45]; t],
        hand_transl: vec![DVec3::new(0.0, 0.1, 0.0); t],
        hand_betas: vec![0.5; 10],
        side: Side::Right,
        obj_global_orient: vec![DVec3::new(0.0, 0.0, 1.0); t],
        obj_transl: vec![DVec3::new(1.0, 2.0, 3.0); t],
        fps: 30.0,
        hand_verts: None,
        hand_joints: None,
        contact: None,
        object_name: None,
    }
}

#[test]
fn round_trip_and_object_frame() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.npz");
    let s = seq(4);
    s.write(&p).unwrap();
    assert_eq!(Sequence::read(&p).unwrap(), s);
    let m = HandModel::builtin(Side::Right).unwrap();
    let world = s.hand_vertices_world(&m).unwrap();
    let local = s.hand_vertices_object_frame(&m).unwrap();
    for f in 0..4 {
        let r = s.object_rotation(f);
        for (w, l) in world[f].iter().zip(&local[f]) {
            assert!((r * *l + s.obj_transl[f] - *w).length() < 1e-12);
        }
    }
    assert!(
        s.hand_vertices_world(&HandModel::builtin(Side::Left).unwrap())
            .is_err(),
        "side mismatch"
    );
}

#[test]
fn invalid_files_are_errors() {
    let good = seq(3).to_npz().unwrap();
    let cases: Vec<(&str, &str, Array)> = vec![
        ("is_left", "0 or 1", Array::from_f64(&[], &[2.0]).unwrap()),
        ("fps", "fps", Array::from_f64(&[], &[0.0]).unwrap()),
        (
            "hand_transl",
            "frames",
            Array::from_f64(&[2, 3], &[0.0; 6]).unwrap(),
        ),
        (
            "obj_transl",
            "NaN",
            Array::from_f64(&[3, 3], &[0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap(),
        ),
        (
            "hand_global_orient",
            "expected (T, 3)",
            Array::from_f64(&[3, 2], &[0.0; 6]).unwrap(),
        ),
    ];
    for (key, needle, value) in cases {
        let mut z = good.clone();
        z.insert(key, value);
        let e = Sequence::from_npz(&z, "bad.npz").unwrap_err().to_string();
        assert!(e.contains("bad.npz") && e.contains(needle), "{key}: {e}");
    }
    let mut z = good.clone();
    z.insert("hand_pose", Array::from_f64(&[3, 12], &[0.0; 36]).unwrap());
    let s = Sequence::from_npz(&z, "p.npz").unwrap();
    let e = s
        .validate(Some(&HandModel::builtin(Side::Right).unwrap()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("hand_pose"), "{e}");
    assert!(Sequence::read("/nonexistent/s.npz").is_err());
}

/// MANO's input conventions: PCA coefficients relative to the model's mean, converted to
/// the format's axis-angle with a flat mean, on the golden MANO-layout model (random
/// orthonormal components and a non-zero mean, so neither step is an identity).
#[test]
fn pca_and_mean_relative_poses_convert_to_flat_axis_angle() {
    use toch_field::PoseConvention;
    use toch_mano::{LoadOptions, PoseMean};
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/golden/mano/mano_py3.pkl");
    let m = HandModel::load(&path, LoadOptions::default()).unwrap();
    let parts = m.parts();
    let (n, k) = (m.articulated_len(), m.num_pca_components());
    assert_eq!(k, 45);
    let want = seq(3);
    // Full-rank PCA coefficients of (pose − mean): c = C (p − μ), C orthonormal.
    let mut pca = want.clone();
    for (p, w) in pca.hand_pose.iter_mut().zip(&want.hand_pose) {
        *p = (0..k)
            .map(|c| {
                (0..n)
                    .map(|i| parts.pca_components[c * n + i] * (w[i] - parts.pca_mean[i]))
                    .sum()
            })
            .collect();
    }
    let got = pca
        .clone()
        .with_standard_pose(&m, PoseConvention::Pca, PoseMean::Model)
        .unwrap();
    for (g, w) in got.hand_pose.iter().zip(&want.hand_pose) {
        for (a, b) in g.iter().zip(w) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
    }
    // Twelve components: the pose is the truncated expansion, the same the forward pass
    // gives those coefficients.
    let mut twelve = pca.clone();
    for p in &mut twelve.hand_pose {
        p.truncate(12);
    }
    let got = twelve
        .clone()
        .with_standard_pose(&m, PoseConvention::Pca, PoseMean::Model)
        .unwrap();
    let direct = m
        .forward(&toch_mano::HandParams {
            articulation: toch_mano::Articulation::Pca(twelve.hand_pose[0].clone()),
            mean: PoseMean::Model,
            ..twelve.hand_params(0)
        })
        .unwrap();
    let via = m.forward(&got.hand_params(0)).unwrap();
    for (a, b) in direct.vertices.iter().zip(&via.vertices) {
        assert!((*a - *b).length() < 1e-12);
    }
    // Axis-angle relative to the mean: the mean is added.
    let got = want
        .clone()
        .with_standard_pose(&m, PoseConvention::AxisAngle, PoseMean::Model)
        .unwrap();
    assert!((got.hand_pose[0][7] - (want.hand_pose[0][7] + parts.pca_mean[7])).abs() < 1e-15);
    // More coefficients than components, with the frame named.
    let mut bad = want.clone();
    bad.hand_pose[1] = vec![0.0; 46];
    let e = bad
        .with_standard_pose(&m, PoseConvention::Pca, PoseMean::Flat)
        .unwrap_err()
        .to_string();
    assert!(e.contains("frame 1") && e.contains("46"), "{e}");
}
