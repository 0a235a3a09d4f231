//! A hand model the checkpoint was not trained on: the remeshed, reordered MANO-layout
//! derivative of the built-in hand (`fixtures/hand/remeshed_right.pkl`, 790 vertices),
//! through synth → perturb → refine (the fields mapped into the checkpoint's canonical
//! space and back) → eval, `fit` on a field of the built-in hand, and a checkpoint whose
//! hand model cannot be rebuilt.

use toch_field::Sequence;

use crate::common::{fixture, root, toch, toch_ok};

/// One synthetic sequence of 45–50 frames on the soup can; returns its path.
fn synth_one(out: &str, seed: &str, model: &str) -> String {
    let can = fixture("005_tomato_soup_can.ply").display().to_string();
    toch_ok(&[
        "synth",
        "--objects",
        &can,
        "--sequences",
        "1",
        "--out",
        out,
        "--min-frames",
        "45",
        "--max-frames",
        "50",
        "--seed",
        seed,
        "--hand-model",
        model,
    ]);
    format!("{out}/005_tomato_soup_can_right_000.npz")
}

#[test]
fn refine_with_a_model_the_checkpoint_was_not_trained_on() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    let model = root()
        .join("fixtures/hand/remeshed_right.pkl")
        .display()
        .to_string();
    let can = fixture("005_tomato_soup_can.ply").display().to_string();
    let gt = synth_one(&d("seq"), "5", &model);
    toch_ok(&[
        "perturb",
        "--seq",
        &gt,
        "--protocol",
        "B",
        "--out",
        &d("noisy.npz"),
        "--seed",
        "2",
        "--hand-model",
        &model,
    ]);
    let noisy = d("noisy.npz");
    let refine = |extra: &[&str], out: &str| -> serde_json::Value {
        let out = d(out);
        let mut args = vec![
            "refine",
            "--object",
            &can,
            "--seq",
            &noisy,
            "--out",
            &out,
            "--points",
            "500",
            "--hand-model",
            &model,
            "--json",
        ];
        args.extend_from_slice(extra);
        serde_json::from_str(&toch_ok(&args)).unwrap()
    };
    let builtin_right = toch_mano::HandModel::builtin(toch_mano::Side::Right).unwrap();
    // The shipped checkpoint: mapped, whatever it then produces.
    let report = refine(&[], "refined.npz");
    assert_eq!(report["template_map_through"], builtin_right.name());
    assert_eq!(report["checkpoint_prefit_differs"], false, "{report}");
    // A checkpoint that does produce correspondences, on the mapped fields.
    let residual = root()
        .join("fixtures/checkpoints/residual-cascade")
        .display()
        .to_string();
    let report = refine(
        &["--checkpoint", &residual, "--max-distance-mm", "10"],
        "refined_residual.npz",
    );
    assert_eq!(report["template_map_through"], builtin_right.name());
    // It was trained on temporal-fit fields before hold averaging and the object's terms,
    // and records no prefit: refine says the fields differ from its training fields.
    assert_eq!(report["field_source"], "temporal-fit");
    assert_eq!(report["checkpoint_prefit_differs"], true, "{report}");
    assert!(
        report["correspondences"]["fitted_field"].as_u64().unwrap() > 0,
        "{report}"
    );
    assert!(
        report["fit"]["correspondences"].as_u64().unwrap() > 0,
        "{report}"
    );
    let refined = Sequence::read(d("refined_residual.npz")).unwrap();
    assert_eq!(refined.hand_verts.as_ref().unwrap()[0].len(), 790);
    // No map is needed without the network.
    let report = refine(&["--denoiser", "consensus"], "refined_consensus.npz");
    assert!(report["template_map_through"].is_null(), "{report}");
    assert_eq!(report["input_pose"]["convention"], "axis-angle");
    // This model's pose-PCA basis is the identity with a zero mean, so its 45 PCA
    // coefficients are the axis-angle pose: the converted input refines to the same hand,
    // and the output records what the input was.
    let report = refine(
        &[
            "--denoiser",
            "consensus",
            "--pose",
            "pca",
            "--pose-mean",
            "model",
        ],
        "refined_pca.npz",
    );
    assert_eq!(report["input_pose"]["convention"], "pca");
    assert_eq!(report["input_pose"]["mean"], "model");
    assert_eq!(report["input_pose"]["values_per_frame"], 45);
    assert_eq!(
        Sequence::read(d("refined_pca.npz")).unwrap().hand_verts,
        Sequence::read(d("refined_consensus.npz"))
            .unwrap()
            .hand_verts
    );
    // The refined sequence scores against the truth with the same model.
    let table = toch_ok(&[
        "eval",
        "--object",
        &can,
        "--gt",
        &gt,
        "--pred",
        &d("refined_residual.npz"),
        "--hand-model",
        &model,
        "--json",
    ]);
    let metrics: serde_json::Value = serde_json::from_str(&table).unwrap();
    let mpjpe = metrics["prediction"]["all"]["mpjpe_mm"].as_f64().unwrap();
    assert!(mpjpe.is_finite() && mpjpe < 30.0, "{metrics}");

    // `fit` with this model on a field of the built-in hand maps the field and says so.
    let builtin_gt = synth_one(&d("builtin"), "5", "builtin");
    toch_ok(&[
        "field",
        "--object",
        &can,
        "--seq",
        &builtin_gt,
        "--out",
        &d("field.npz"),
        "--points",
        "500",
    ]);
    let o = toch(&[
        "fit",
        "--object",
        &can,
        "--field",
        &d("field.npz"),
        "--init",
        &without_vertices(&builtin_gt, &d("init.npz")),
        "--out",
        &d("fitted.npz"),
        "--hand-model",
        &model,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("mapped from hand model"), "{stderr}");
    assert_eq!(
        Sequence::read(d("fitted.npz"))
            .unwrap()
            .hand_verts
            .as_ref()
            .unwrap()[0]
            .len(),
        790
    );
}

/// `fit --init` needs a sequence of the fitting model; the synthetic one of the built-in
/// hand holds parameters of the same skeleton, so it serves once its stored vertices (of
/// the built-in hand's size) are dropped. Returns `out`.
fn without_vertices(seq: &str, out: &str) -> String {
    let mut seq = Sequence::read(seq).unwrap();
    seq.hand_verts = None;
    seq.hand_joints = None;
    seq.write(out).unwrap();
    out.to_string()
}

#[test]
fn a_checkpoint_of_a_model_that_cannot_be_rebuilt_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    let ck = root().join("fixtures/checkpoints/small");
    let mut meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ck.with_extension("json")).unwrap()).unwrap();
    meta["hand_models"] = serde_json::json!(["MANO_RIGHT.pkl"]);
    meta["canonical_scale"] = serde_json::json!(5.180721556271635);
    std::fs::write(d("mano_ck.json"), meta.to_string()).unwrap();
    std::fs::copy(ck.with_extension("safetensors"), d("mano_ck.safetensors")).unwrap();
    let can = fixture("005_tomato_soup_can.ply").display().to_string();
    let seq = synth_one(&d("seq"), "1", "builtin");
    let o = toch(&[
        "refine",
        "--object",
        &can,
        "--seq",
        &seq,
        "--out",
        &d("out.npz"),
        "--checkpoint",
        &d("mano_ck"),
    ]);
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("trained on hand model MANO_RIGHT.pkl")
            && stderr.contains("only the built-in hand can be rebuilt"),
        "{stderr}"
    );
    assert!(!dir.path().join("out.npz").exists());
}
