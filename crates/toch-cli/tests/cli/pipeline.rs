//! The data and refinement commands end to end on fixture objects: synth → perturb →
//! dataset build → refine → eval → export, the demo, and bad inputs failing cleanly.

use crate::common::{fixture, root, toch, toch_ok};
use toch_field::{Manifest, Sequence};

fn one_line_error(out: &std::process::Output, needles: &[&str]) {
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert_eq!(e.trim().lines().count(), 1, "{e}");
    for n in needles {
        assert!(e.contains(n), "`{n}` not in: {e}");
    }
}

#[test]
fn synth_perturb_build_refine_eval_export() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    let can = fixture("005_tomato_soup_can.ply").display().to_string();
    let report = toch_ok(&[
        "synth",
        "--objects",
        &can,
        "--sequences",
        "2",
        "--side",
        "both",
        "--out",
        &d("seq"),
        "--min-frames",
        "60",
        "--max-frames",
        "70",
        "--seed",
        "3",
    ]);
    assert!(
        report.contains("right hand: 2/2") && report.contains("left hand: 2/2"),
        "{report}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d("seq/report.json")).unwrap()).unwrap();
    assert_eq!(json["reports"][0]["sequences_generated"], 2);
    assert_eq!(json["schema_version"], 1);
    let gt = d("seq/005_tomato_soup_can_right_000.npz");
    let seq = Sequence::read(&gt).unwrap();
    assert_eq!(seq.object_name.as_deref(), Some("005_tomato_soup_can"));
    // Same seed, same bytes.
    toch_ok(&[
        "synth",
        "--objects",
        &can,
        "--sequences",
        "2",
        "--out",
        &d("again"),
        "--min-frames",
        "60",
        "--max-frames",
        "70",
        "--seed",
        "3",
    ]);
    assert_eq!(
        std::fs::read(&gt).unwrap(),
        std::fs::read(d("again/005_tomato_soup_can_right_000.npz")).unwrap()
    );

    toch_ok(&[
        "perturb",
        "--seq",
        &gt,
        "--out",
        &d("noisy.npz"),
        "--protocol",
        "T",
        "--seed",
        "1",
    ]);
    let noisy = Sequence::read(d("noisy.npz")).unwrap();
    let shift = (noisy.hand_transl[0] - seq.hand_transl[0]).length();
    assert!(shift > 0.0 && shift < 0.06, "{shift}");
    assert_eq!(
        noisy.hand_pose, seq.hand_pose,
        "protocol T moves the translation only"
    );
    toch_ok(&[
        "perturb",
        "--seq",
        &gt,
        "--out",
        &d("noisy_c.npz"),
        "--correlated",
    ]);

    let built = toch_ok(&[
        "dataset",
        "build",
        "--sequences",
        &d("seq"),
        "--objects",
        &can,
        "--out",
        &d("ds"),
        "--points",
        "500",
        "--variants",
        "2",
        "--test",
        "none",
    ]);
    assert!(built.contains("train: 4 clips"), "{built}");
    let m = Manifest::read(d("ds")).unwrap();
    assert_eq!(m.shards.len(), 4);
    assert_eq!(m.num_points, 500);
    // The same folder with another seed: refused, naming it and the way out.
    let o = toch(&[
        "dataset",
        "build",
        "--sequences",
        &d("seq"),
        "--objects",
        &can,
        "--out",
        &d("ds"),
        "--points",
        "500",
        "--variants",
        "2",
        "--test",
        "none",
        "--seed",
        "5",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("`seed` 0 there, 5 now") && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(Manifest::read(d("ds")).unwrap(), m);

    let said = toch_ok(&[
        "refine",
        "--object",
        &can,
        "--seq",
        &d("noisy.npz"),
        "--out",
        &d("refined.npz"),
        "--points",
        "500",
    ]);
    // Refine says how many frames hold averaging replaced: those where the object moves.
    let held: usize = toch_fit::hold_segments(&noisy, &toch_fit::HoldConfig::default())
        .unwrap()
        .iter()
        .map(|s| s.len())
        .sum();
    assert!(held > 0, "the synthetic grasp carries its object");
    assert!(
        said.contains(&format!("hold averaging: {held} of {} frames", noisy.len())),
        "{said}"
    );
    // … and that the contact term pulled the hand onto the object in those frames (the
    // default hold settings mark the same ones), never in the approach.
    assert!(
        said.contains(&format!(
            "contact term 3 in the {held} of {} frames where the object moves",
            noisy.len()
        )) && said.contains("penetration penalty 100 in every frame"),
        "{said}"
    );
    let refined = Sequence::read(d("refined.npz")).unwrap();
    assert_eq!(refined.len(), seq.len());
    assert!(refined.hand_verts.is_some() && refined.hand_joints.is_some());
    // refine --json on the noisy sequence with `extra` flags: the report and stderr.
    let refine_json = |extra: &[&str], out: &str| {
        let (noisy, out) = (d("noisy.npz"), d(out));
        let mut args = vec![
            "refine", "--object", &can, "--seq", &noisy, "--out", &out, "--points", "500", "--json",
        ];
        args.extend_from_slice(extra);
        let o = toch(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        (report, String::from_utf8_lossy(&o.stderr).into_owned())
    };
    // What refine says about its denoiser: which checkpoint it ran, how many
    // correspondences it produced, and a warning when there were none (the fit was then
    // the temporal model alone); the consensus denoiser reports its count.
    let denoise = |denoiser: &str, out: &str| refine_json(&["--denoiser", denoiser], out);
    let (report, stderr) = denoise("network", "refined_net.npz");
    assert_eq!(report["denoiser"], "network");
    assert_eq!(
        report["checkpoint"],
        "the shipped `residual-cascade-v2` (embedded)"
    );
    let produced = report["correspondences"]["fitted_field"].as_u64().unwrap();
    assert!(produced > 0, "{report}");
    assert!(!stderr.contains("produced no correspondences"), "{stderr}");
    // By default the network only keeps, drops and corrects the correspondences of the
    // field it is given; `--new-contacts` lets it add some, so the same network then has
    // at least as many (the default's are a subset of them).
    assert_eq!(report["corrections_only"], true, "{report}");
    let (free, _) = refine_json(&["--new-contacts"], "refined_new_contacts.npz");
    assert_eq!(free["corrections_only"], false, "{free}");
    assert!(
        free["correspondences"]["fitted_field"].as_u64().unwrap() >= produced,
        "{free}"
    );
    // The output records how it was made: the same report, fitting weights included
    // (refine's default leaves the observability weighting off).
    let z = toch_formats::Npz::read(d("refined_net.npz")).unwrap();
    let recorded: serde_json::Value =
        serde_json::from_str(&z.get("toch_provenance").unwrap().to_text().unwrap()).unwrap();
    assert_eq!(recorded["command"], "refine");
    assert_eq!(recorded["fit"]["weights"], report["fit"]["weights"]);
    assert_eq!(recorded["fit"]["weights"]["observability"], 0.0);
    assert_eq!(report["hold"]["report"]["frames"], held);
    assert!(
        report["correspondences"]["fitted_field_mean_confidence"].is_null(),
        "{report}"
    );
    // `--confidence` with a checkpoint that produces correspondences: the same ones, each
    // weighted (the mean is reported in the JSON and the summary line), so another hand.
    let residual = root()
        .join("fixtures/checkpoints/residual-cascade")
        .display()
        .to_string();
    let with_checkpoint = |checkpoint: &str, extra: &[&str], out: &str| {
        let mut args = vec!["--checkpoint", checkpoint];
        args.extend_from_slice(extra);
        refine_json(&args, out)
    };
    let (full, _) = with_checkpoint(&residual, &[], "refined_full.npz");
    let (weighted, _) = with_checkpoint(&residual, &["--confidence"], "refined_weighted.npz");
    let counts = |r: &serde_json::Value| r["correspondences"]["fitted_field"].as_u64().unwrap();
    assert!(counts(&full) > 0);
    assert_eq!(counts(&full), counts(&weighted));
    assert!(full["correspondences"]["fitted_field_mean_confidence"].is_null());
    let mean = weighted["correspondences"]["fitted_field_mean_confidence"]
        .as_f64()
        .unwrap();
    assert!(mean > 0.0 && mean < 1.0, "{mean}");
    // The summary says so too.
    let summary = toch_ok(&[
        "refine",
        "--object",
        &can,
        "--seq",
        &d("noisy.npz"),
        "--out",
        &d("refined_weighted_text.npz"),
        "--points",
        "500",
        "--checkpoint",
        &residual,
        "--confidence",
    ]);
    assert!(
        summary.contains(&format!("mean confidence {mean:.2}; input field")),
        "{summary}"
    );
    let verts = |f: &str| {
        toch_formats::Npz::read(d(f))
            .unwrap()
            .get("hand_verts")
            .unwrap()
            .to_f32()
            .unwrap()
    };
    assert_ne!(verts("refined_full.npz"), verts("refined_weighted.npz"));
    let (report, stderr) = denoise("consensus", "refined_consensus.npz");
    assert_eq!(report["denoiser"], "consensus");
    assert!(report["correspondences"]["fitted_field"].as_u64().unwrap() > 0);
    assert!(!stderr.contains("produced no correspondences"), "{stderr}");
    // The consensus denoiser runs no network: no checkpoint is named.
    assert!(report["checkpoint"].is_null(), "{report}");
    // A checkpoint that yields no correspondence at the calibrated threshold (`small` on
    // this input): refine warns that the fit was the temporal model alone.
    let small = root()
        .join("fixtures/checkpoints/small")
        .display()
        .to_string();
    let (report, stderr) = with_checkpoint(&small, &[], "refined_small.npz");
    assert_eq!(report["checkpoint"], small.as_str());
    assert_eq!(report["correspondences"]["fitted_field"], 0, "{report}");
    assert!(stderr.contains("produced no correspondences"), "{stderr}");
    // Transfer's default is its own shipped checkpoint, which decodes on another object.
    let brick = root()
        .join("fixtures/objects/061_foam_brick.ply")
        .display()
        .to_string();
    let said = toch_ok(&[
        "transfer",
        "--source-object",
        &can,
        "--target-object",
        &brick,
        "--seq",
        &gt,
        "--out",
        &d("transferred.npz"),
    ]);
    assert!(
        said.contains("the network's transfer (the shipped `small` (embedded))"),
        "{said}"
    );
    let z = toch_formats::Npz::read(d("transferred.npz")).unwrap();
    let recorded: serde_json::Value =
        serde_json::from_str(&z.get("toch_provenance").unwrap().to_text().unwrap()).unwrap();
    assert_eq!(recorded["checkpoint"], "the shipped `small` (embedded)");
    assert_eq!(recorded["command"], "transfer");
    let table = toch_ok(&[
        "eval",
        "--object",
        &can,
        "--pred",
        &d("noisy.npz"),
        "--gt",
        &gt,
        "--report",
        &d("eval.json"),
    ]);
    assert!(
        table.contains("MPJPE unaligned") && table.contains("IV solid, pitch 2 mm"),
        "{table}"
    );
    let ev: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d("eval.json")).unwrap()).unwrap();
    let mpjpe = ev["prediction"]["all"]["mpjpe_mm"].as_f64().unwrap();
    assert!(mpjpe > 1.0 && mpjpe < 60.0, "{mpjpe}");
    assert_eq!(ev["ground_truth"]["all"]["mpjpe_mm"].as_f64().unwrap(), 0.0);

    toch_ok(&[
        "export",
        "--object",
        &can,
        "--seq",
        &gt,
        "--out",
        &d("seq.glb"),
    ]);
    let glb = std::fs::read(d("seq.glb")).unwrap();
    assert_eq!(&glb[..4], b"glTF");
    let doc = gltf::Gltf::from_slice(&glb).expect("a valid glTF binary");
    assert_eq!(doc.animations().count(), 1);
    // The object and one skinned hand (tests/cli/export.rs checks the skin).
    assert_eq!(doc.meshes().count(), 2);
    assert_eq!(doc.skins().count(), 1);
    toch_ok(&[
        "export",
        "--object",
        &can,
        "--seq",
        &gt,
        "--out",
        &d("ply"),
        "--format",
        "ply",
    ]);
    assert!(
        dir.path().join("ply/hand_0000.ply").is_file()
            && dir.path().join("ply/object_0000.ply").is_file()
    );

    // Bad inputs: one line naming the file, no output left behind.
    std::fs::write(d("cut.npz"), &std::fs::read(&gt).unwrap()[..100]).unwrap();
    one_line_error(
        &toch(&[
            "refine",
            "--object",
            &can,
            "--seq",
            &d("cut.npz"),
            "--out",
            &d("x.npz"),
        ]),
        &["cut.npz"],
    );
    assert!(!dir.path().join("x.npz").exists());
    one_line_error(
        &toch(&[
            "perturb",
            "--seq",
            &gt,
            "--out",
            &d("y.npz"),
            "--protocol",
            "Q",
        ]),
        &["protocol"],
    );
    one_line_error(
        &toch(&[
            "refine",
            "--object",
            &can,
            "--seq",
            &gt,
            "--out",
            &d("x.npz"),
            "--checkpoint",
            &d("nothing"),
        ]),
        &["nothing.json"],
    );
    one_line_error(
        &toch(&[
            "synth",
            "--objects",
            &d("seq"),
            "--sequences",
            "1",
            "--out",
            &d("z"),
        ]),
        &["no .ply"],
    );
}

#[test]
fn the_demo_runs_with_no_arguments_but_the_folder() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let stdout = toch_ok(&["demo", "--out", &out.display().to_string()]);
    assert!(
        stdout.contains("refined") && stdout.contains("contact IoU"),
        "{stdout}"
    );
    for f in [
        "ground_truth.npz",
        "input.npz",
        "refined.npz",
        "ground_truth.glb",
        "input.glb",
        "refined.glb",
        "report.json",
        "per_frame.png",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let png = std::fs::read(out.join("per_frame.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
}
