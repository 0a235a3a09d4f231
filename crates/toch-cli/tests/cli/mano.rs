//! `toch-cli mano` end to end: against smplx's outputs on the golden MANO-layout model,
//! on the built-in hand, and on bad input.

use crate::common::{root, toch};

use toch_formats::{Array, Npz};

#[test]
fn matches_smplx_on_the_golden_model() {
    let dir = tempfile::tempdir().unwrap();
    let expected = Npz::read(root().join("fixtures/golden/mano/expected.npz")).unwrap();
    let mut params = Npz::new();
    for k in ["global_orient", "hand_pose", "betas", "transl"] {
        params.insert(k, expected.require(k).unwrap().clone());
    }
    let p = dir.path().join("p.npz");
    params.write(&p).unwrap();
    let o = dir.path().join("o.npz");
    let model = root().join("fixtures/golden/mano/mano_py2.pkl");
    let out = toch(&[
        "mano",
        "--model",
        model.to_str().unwrap(),
        "--side",
        "right",
        "--params",
        p.to_str().unwrap(),
        "--out",
        o.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got = Npz::read(&o).unwrap();
    let v = got.require("vertices").unwrap();
    assert_eq!(v.shape, vec![8, 778, 3]);
    let (a, b) = (
        v.to_f64().unwrap(),
        expected.require("vertices").unwrap().to_f64().unwrap(),
    );
    let worst = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-6, "f32 output vs smplx: {worst:e}");
    assert_eq!(got.require("joints21").unwrap().shape, vec![8, 21, 3]);
    assert_eq!(got.require("faces").unwrap().shape, vec![1538, 3]);
}

#[test]
fn builtin_with_absent_arrays_and_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let mut params = Npz::new();
    params.insert(
        "transl",
        Array::from_f64(&[2, 3], &[0.0, 0.0, 0.0, 0.1, 0.0, 0.0]).unwrap(),
    );
    let p = dir.path().join("p.npz");
    params.write(&p).unwrap();
    let o = dir.path().join("o.npz");
    let out = toch(&[
        "mano",
        "--model",
        "builtin",
        "--params",
        p.to_str().unwrap(),
        "--out",
        o.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got = Npz::read(&o).unwrap();
    let v = got.require("vertices").unwrap().to_f64().unwrap();
    let nv = 1159;
    // frame 1 is frame 0 shifted by 10 cm in x
    for i in 0..nv {
        assert!((v[(nv + i) * 3] - v[i * 3] - 0.1).abs() < 1e-6);
    }
    // Bad inputs: a clear one-line error naming the file, and no output file.
    let cases: Vec<(&str, Npz)> = vec![
        ("columns", {
            let mut z = Npz::new();
            z.insert("hand_pose", Array::from_f64(&[1, 5], &[0.0; 5]).unwrap());
            z
        }),
        ("frames", {
            let mut z = Npz::new();
            z.insert("transl", Array::from_f64(&[2, 3], &[0.0; 6]).unwrap());
            z.insert(
                "global_orient",
                Array::from_f64(&[3, 3], &[0.0; 9]).unwrap(),
            );
            z
        }),
        ("NaN", {
            let mut z = Npz::new();
            z.insert(
                "transl",
                Array::from_f64(&[1, 3], &[0.0, f64::NAN, 0.0]).unwrap(),
            );
            z
        }),
        ("none of", Npz::new()),
    ];
    for (needle, z) in cases {
        let p = dir
            .path()
            .join(format!("bad_{}.npz", needle.replace(' ', "_")));
        z.write(&p).unwrap();
        let o = dir.path().join("never.npz");
        let out = toch(&[
            "mano",
            "--params",
            p.to_str().unwrap(),
            "--out",
            o.to_str().unwrap(),
        ]);
        assert!(!out.status.success());
        let err = String::from_utf8(out.stderr).unwrap();
        assert!(err.contains(needle) && err.contains("bad_"), "{err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(!o.exists());
    }
}
