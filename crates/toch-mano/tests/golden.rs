//! Golden tests: toch-mano against smplx 0.1.28 (torch, float64) on a random model
//! stored in MANO's real file layouts (`xtask/golden/mano_reference.py`).

use std::path::{Path, PathBuf};

use glam::DVec3;
use toch_formats::Npz;
use toch_mano::{Articulation, HandModel, HandParams, LoadOptions, PoseMean, Side};

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/golden/mano")
}

fn load(name: &str) -> HandModel {
    HandModel::load(
        dir().join(name),
        LoadOptions {
            side: Some(Side::Right),
            ..LoadOptions::default()
        },
    )
    .unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn f64s(npz: &Npz, k: &str) -> Vec<f64> {
    npz.require(k).unwrap().to_f64().unwrap()
}

#[test]
fn three_layouts_load_to_the_same_model() {
    let py2 = load("mano_py2.pkl");
    let py3 = load("mano_py3.pkl");
    let npz = load("mano.npz");
    for other in [&py3, &npz] {
        let (a, b) = (py2.parts(), other.parts());
        assert_eq!(a.v_template, b.v_template);
        assert_eq!(a.shapedirs, b.shapedirs);
        assert_eq!(a.posedirs, b.posedirs);
        assert_eq!(a.weights, b.weights);
        assert_eq!(a.parents, b.parents);
        assert_eq!(a.faces, b.faces);
        assert_eq!(a.pca_components, b.pca_components);
        assert_eq!(a.pca_mean, b.pca_mean);
        for (x, y) in py2.joints_template().iter().zip(other.joints_template()) {
            assert!((*x - *y).length() < 1e-15);
        }
    }
    assert_eq!(py2.num_vertices(), 778);
    assert_eq!(py2.num_joints(), 16);
    assert_eq!(py2.num_betas(), 10);
    assert_eq!(py2.num_pca_components(), 45);
    assert_eq!(
        py2.parents(),
        &[-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]
    );
    assert!(py2.warnings().is_empty(), "{:?}", py2.warnings());
}

fn compare(model: &HandModel, expected: &Npz, pca: bool) {
    let go = f64s(expected, "global_orient");
    let hp = f64s(expected, if pca { "pca_coeffs" } else { "hand_pose" });
    let betas = f64s(expected, "betas");
    let transl = f64s(expected, "transl");
    let verts = f64s(expected, if pca { "pca_vertices" } else { "vertices" });
    let joints = f64s(expected, if pca { "pca_joints" } else { "joints" });
    let b = go.len() / 3;
    let k = hp.len() / b;
    let (nv, nj) = (model.num_vertices(), model.num_joints());
    let mut worst = 0.0f64;
    for f in 0..b {
        let pose = hp[f * k..(f + 1) * k].to_vec();
        let params = HandParams {
            global_orient: DVec3::from_slice(&go[3 * f..3 * f + 3]),
            articulation: if pca {
                Articulation::Pca(pose)
            } else {
                Articulation::AxisAngle(pose)
            },
            mean: if pca { PoseMean::Model } else { PoseMean::Flat },
            betas: betas[f * 10..(f + 1) * 10].to_vec(),
            transl: DVec3::from_slice(&transl[3 * f..3 * f + 3]),
        };
        let out = model.forward(&params).unwrap();
        for (i, v) in out.vertices.iter().enumerate() {
            let e = DVec3::from_slice(&verts[(f * nv + i) * 3..(f * nv + i) * 3 + 3]);
            worst = worst.max((*v - e).length());
        }
        for (j, p) in out.joints.iter().enumerate() {
            let e = DVec3::from_slice(&joints[(f * nj + j) * 3..(f * nj + j) * 3 + 3]);
            worst = worst.max((*p - e).length());
        }
    }
    // Target: 1e-6 m. Both sides compute in float64; what remains (~2e-8 m) is smplx's
    // Rodrigues, which takes the angle as |θ + 1e-8| (batch_rodrigues), where ours is exact.
    assert!(
        worst < 1e-7,
        "largest deviation from smplx: {worst:e} m (pca: {pca})"
    );
    eprintln!("largest deviation from smplx (pca: {pca}): {worst:.2e} m");
}

#[test]
fn forward_matches_smplx_axis_angle() {
    let expected = Npz::read(dir().join("expected.npz")).unwrap();
    for name in ["mano_py2.pkl", "mano.npz"] {
        compare(&load(name), &expected, false);
    }
}

#[test]
fn forward_matches_smplx_pca_with_model_mean() {
    let expected = Npz::read(dir().join("expected.npz")).unwrap();
    compare(&load("mano_py3.pkl"), &expected, true);
}

#[test]
fn official_layout_seals_to_779_vertices_and_1554_faces() {
    let m = load("mano_py2.pkl");
    assert_eq!(m.wrist_ring().map(|r| r.len()), Some(16));
    let out = m.forward(&HandParams::rest(&m)).unwrap();
    let sealed = m.sealed_mesh(&out.vertices).unwrap();
    assert_eq!((sealed.num_vertices(), sealed.num_faces()), (779, 1554));
    assert_eq!(m.fingertips(), toch_mano::MANO_FINGERTIPS);
}

#[test]
fn broken_and_hostile_model_files_are_errors() {
    let bytes = std::fs::read(dir().join("mano_py2.pkl")).unwrap();
    for cut in [0, 2, 100, bytes.len() / 2, bytes.len() - 1] {
        let e =
            HandModel::from_pickle_bytes(&bytes[..cut], "cut.pkl", None, LoadOptions::default())
                .unwrap_err();
        assert!(e.to_string().contains("cut.pkl"), "{e}");
    }
    // A global that is not on MANO's allow-list, where `numpy.dtype` should be.
    let mut evil = bytes.clone();
    let at = evil
        .windows(12)
        .position(|w| w == b"cnumpy\ndtype")
        .unwrap();
    evil.splice(at..at + 12, b"cposix\nsystem".iter().copied())
        .for_each(drop);
    let e =
        HandModel::from_pickle_bytes(&evil, "evil.pkl", None, LoadOptions::default()).unwrap_err();
    assert!(e.to_string().contains("posix.system"), "{e}");
    // A well-formed pickle of the wrong shape.
    let e = HandModel::load(dir().join("expected.npz"), LoadOptions::default()).unwrap_err();
    assert!(e.to_string().contains("v_template"), "{e}");
}
