//! `toch-cli field` end to end on a fixture object and a sequence built in the test.

use crate::common::{root, toch};

use std::path::Path;

use glam::DVec3;
use toch_field::{Sequence, TochField};
use toch_mano::Side;

fn sequence(t: usize, side: Side) -> Sequence {
    Sequence {
        hand_global_orient: vec![DVec3::new(0.0, 0.0, 0.3); t],
        hand_pose: vec![vec![0.0; 45]; t],
        hand_transl: (0..t)
            .map(|k| DVec3::new(0.0, -0.05 + 0.001 * k as f64, 0.0))
            .collect(),
        hand_betas: vec![0.0; 10],
        side,
        obj_global_orient: vec![DVec3::new(0.1, 0.0, 0.0); t],
        obj_transl: vec![DVec3::new(0.0, 0.0, 0.0); t],
        fps: 30.0,
        hand_verts: None,
        hand_joints: None,
        contact: None,
        object_name: None,
    }
}

#[test]
fn field_of_a_sequence_and_bad_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let seq_path = dir.path().join("s.npz");
    sequence(5, Side::Right).write(&seq_path).unwrap();
    let out = dir.path().join("f.npz");
    let apple = root().join("fixtures/objects/013_apple.ply");
    let run = |seq: &Path, out: &Path| {
        toch(&[
            "field",
            "--object",
            apple.to_str().unwrap(),
            "--seq",
            seq.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--points",
            "500",
        ])
    };
    let o = run(&seq_path, &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let f = TochField::read(&out).unwrap();
    assert_eq!((f.num_frames(), f.num_points()), (5, 500));
    assert!(f.model.contains("builtin"));

    // A left-hand sequence runs through the mirrored frame.
    let left = dir.path().join("left.npz");
    sequence(3, Side::Left).write(&left).unwrap();
    let o = run(&left, &dir.path().join("fl.npz"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(TochField::read(dir.path().join("fl.npz")).unwrap().mirrored);

    // Bad sequences: wrong pose width, NaN, mismatched lengths, truncated file.
    let mut bad_pose = sequence(2, Side::Right);
    bad_pose.hand_pose = vec![vec![0.0; 12]; 2];
    let mut nan = sequence(2, Side::Right);
    nan.hand_transl[1].x = f64::NAN;
    let short = sequence(3, Side::Right);
    let truncated = dir.path().join("cut.npz");
    let bytes = std::fs::read(&seq_path).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let cases = [
        ("pose", Some(bad_pose)),
        ("NaN", Some(nan)),
        ("frames", Some(short)),
        ("cut", None),
    ];
    for (needle, s) in cases {
        let p = if let Some(s) = s {
            let p = dir.path().join(format!("bad_{needle}.npz"));
            // Written without validation, so that the CLI sees the broken file.
            let mut z = s.to_npz().unwrap();
            if needle == "frames" {
                z.insert(
                    "obj_transl",
                    toch_formats::Array::from_f64(&[2, 3], &[0.0; 6]).unwrap(),
                );
            }
            z.write(&p).unwrap();
            p
        } else {
            truncated.clone()
        };
        let never = dir.path().join("never.npz");
        let o = run(&p, &never);
        assert!(!o.status.success(), "{needle}");
        let err = String::from_utf8(o.stderr).unwrap();
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(
            err.contains(p.file_name().unwrap().to_str().unwrap()),
            "{needle}: {err}"
        );
        assert!(!never.exists());
    }
}

#[test]
fn field_then_fit_recovers_the_sequence() {
    let dir = tempfile::tempdir().unwrap();
    let gt = sequence(4, Side::Right);
    let seq_path = dir.path().join("gt.npz");
    gt.write(&seq_path).unwrap();
    let field = dir.path().join("f.npz");
    let apple = root().join("fixtures/objects/013_apple.ply");
    let o = toch(&[
        "field",
        "--object",
        apple.to_str().unwrap(),
        "--seq",
        seq_path.to_str().unwrap(),
        "--out",
        field.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Start from a shifted hand.
    let mut start = gt.clone();
    for t in &mut start.hand_transl {
        t.x += 0.01;
    }
    let init = dir.path().join("init.npz");
    start.write(&init).unwrap();
    let out = dir.path().join("r.npz");
    // `fit` of the field from the start into `out`, with `extra` flags.
    let fit = |out: &Path, extra: &[&str]| {
        let mut a = vec![
            "fit",
            "--object",
            apple.to_str().unwrap(),
            "--field",
            field.to_str().unwrap(),
            "--init",
            init.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        a.extend_from_slice(extra);
        toch(&a)
    };
    let o = fit(&out, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = Sequence::read(&out).unwrap();
    let v = r.hand_verts.as_ref().unwrap();
    assert_eq!(v.len(), 4);
    let m = toch_mano::HandModel::builtin(Side::Right).unwrap();
    let gt_v = gt.hand_vertices_world(&m).unwrap();
    let err = v[0]
        .iter()
        .zip(&gt_v[0])
        .map(|(a, b)| (*a - *b).length())
        .sum::<f64>()
        / v[0].len() as f64;
    assert!(err < 2e-3, "MPVPE {err}");
    // The output records the objective it was fitted with.
    let provenance = |path: &Path| -> serde_json::Value {
        let z = toch_formats::Npz::read(path).unwrap();
        serde_json::from_str(&z.get("toch_provenance").unwrap().to_text().unwrap()).unwrap()
    };
    let meta = provenance(&out);
    assert_eq!(meta["command"], "fit");
    assert_eq!(
        meta["fit"]["weights"]["observability"],
        toch_fit::FitWeights::default().observability
    );
    // Weights from a file, then single assignments over it.
    let weights = dir.path().join("w.json");
    std::fs::write(&weights, r#"{"observability": 0, "corr": 10.0}"#).unwrap();
    let out2 = dir.path().join("r2.npz");
    let o = fit(
        &out2,
        &["--weights", weights.to_str().unwrap(), "--weight", "corr=5"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let w = &provenance(&out2)["fit"]["weights"];
    assert_eq!(w["observability"], 0.0);
    assert_eq!(w["corr"], 5.0);
    assert_eq!(w["shape"], toch_fit::FitWeights::default().shape);
    // A different objective gives a different fit.
    let r2 = Sequence::read(&out2).unwrap();
    assert_ne!(r2.hand_verts, r.hand_verts);
    // Bad weights are refused before any work, naming the weight; nothing is written.
    for (bad_file, bad_arg, says) in [
        (r#"{"corrr": 1}"#, None, "unknown fitting weight `corrr`"),
        (r#"{"pose": -1}"#, None, "`pose` must be a finite number"),
        (r#"{"shape": "big"}"#, None, "`shape` must be a number"),
        (r#"[1, 2]"#, None, "JSON object"),
        ("not json", None, "not JSON"),
        (
            "{}",
            Some("observability=NaN"),
            "`observability` must be a finite number",
        ),
    ] {
        std::fs::write(&weights, bad_file).unwrap();
        let out3 = dir.path().join("r3.npz");
        let mut extra = vec!["--weights", weights.to_str().unwrap()];
        if let Some(b) = bad_arg {
            extra.extend(["--weight", b]);
        }
        let o = fit(&out3, &extra);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(says),
            "{bad_file}: {err}"
        );
        assert!(!out3.exists());
    }
}
