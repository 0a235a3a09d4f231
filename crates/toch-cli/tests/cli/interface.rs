//! One interface across commands: `--json` prints JSON instead of the table, every JSON
//! has the same head (schema version, command, inputs) and no Rust `Debug` strings, float
//! noise or seeds beyond 2^53; defaults are in `--help`; the hand-model flag has one name.

use crate::common::{fixture, toch, toch_ok};

#[test]
fn json_outputs_share_one_head_and_carry_no_debug_strings() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).display().to_string();
    let cube = fixture("077_rubiks_cube.ply").display().to_string();
    let synth = toch_ok(&[
        "synth",
        "--objects",
        &cube,
        "--sequences",
        "1",
        "--out",
        &d("s"),
        "--min-frames",
        "40",
        "--max-frames",
        "45",
        "--seed",
        "18446744073709551615",
        "--json",
    ]);
    let gt = d("s/077_rubiks_cube_right_000.npz");
    let perturb = toch_ok(&["perturb", "--seq", &gt, "--out", &d("n.npz"), "--seed", "3"]);
    assert!(
        perturb.contains("n.npz") && perturb.contains("protocol B"),
        "{perturb}"
    );
    let refine = toch_ok(&[
        "refine",
        "--object",
        &cube,
        "--seq",
        &d("n.npz"),
        "--out",
        &d("r.npz"),
        "--points",
        "300",
        "--snap-mm",
        "5",
        "--json",
    ]);
    let eval = toch_ok(&[
        "eval",
        "--object",
        &cube,
        "--pred",
        &d("r.npz"),
        "--gt",
        &gt,
        "--json",
    ]);
    let inspect = toch_ok(&["inspect", &cube, "--json"]);
    for (command, text) in [
        ("synth", &synth),
        ("refine", &refine),
        ("eval", &eval),
        ("inspect", &inspect),
    ] {
        let v: serde_json::Value =
            serde_json::from_str(text).unwrap_or_else(|e| panic!("{command}: {e}: {text}"));
        assert_eq!(v["schema_version"], 1, "{command}");
        assert_eq!(v["command"], command);
        assert!(
            v["inputs"].as_object().is_some_and(|m| !m.is_empty()),
            "{command}"
        );
        assert!(
            !text.contains(" { ") && !text.contains("StageReport"),
            "{command}: {text}"
        );
        assert!(
            !text.contains("0000000"),
            "{command}: float noise in {text}"
        );
    }
    // Long commands say which stage they are in (on a terminal, or under -v as here).
    let o = toch(&[
        "refine",
        "-v",
        "--object",
        &cube,
        "--seq",
        &d("n.npz"),
        "--out",
        &d("r2.npz"),
        "--points",
        "300",
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("refine 1/3: computing the fields") && e.contains("refine 3/3"),
        "{e}"
    );
    let o = toch(&[
        "eval",
        "-v",
        "--object",
        &cube,
        "--pred",
        &d("r.npz"),
        "--gt",
        &gt,
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("eval 1/2") && e.contains("eval 2/2"), "{e}");
    let out = toch_ok(&[
        "export",
        "--object",
        &cube,
        "--seq",
        &gt,
        "--out",
        &d("e.glb"),
    ]);
    assert!(out.contains("e.glb") && out.contains("frames"), "{out}");
    let synth: serde_json::Value = serde_json::from_str(&synth).unwrap();
    assert_eq!(synth["seed"], "18446744073709551615");
    let refine: serde_json::Value = serde_json::from_str(&refine).unwrap();
    assert_eq!(refine["snap_mm"], 5.0);
    assert!(refine["fit"]["stage2"]["iterations"].is_u64());
    assert_eq!(refine["inputs"]["object"], cube);
    let eval: serde_json::Value = serde_json::from_str(&eval).unwrap();
    assert!(eval["prediction"]["all"]["mpjpe_mm"].is_f64());
    // Metric keys say their variant: the intersection volume's pitch.
    let all = &eval["prediction"]["all"];
    assert!(
        all["iv_2mm_cm3"].is_f64() && all["iv_5mm_cm3"].is_f64(),
        "{all}"
    );
    assert!(all.get("iv_cm3").is_none() && all.get("iv2_cm3").is_none());
}

#[test]
fn flags_have_one_name_units_and_shown_defaults() {
    let help = |cmd: &str| toch_ok(&[cmd, "--help"]);
    assert!(help("demo").contains("default: the source tree's"));
    let top = toch_ok(&["--help"]);
    assert!(
        top.contains("Refine noisy 3D hand-object") && !top.contains("as the crates below grow")
    );
    assert!(help("synth").contains("mirrored"));
    assert!(help("refine").contains("default: 6/7"));
    assert!(help("field").contains("--cutoff-mm") && help("field").contains("default: 100"));
    // The hand model is `--hand-model` everywhere; `mano --model` stays as an alias.
    for cmd in [
        "field", "fit", "refine", "eval", "export", "perturb", "synth", "mano",
    ] {
        assert!(help(cmd).contains("--hand-model"), "{cmd}");
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("p.npz");
    let mut z = toch_formats::Npz::new();
    z.insert(
        "hand_pose",
        toch_formats::Array::from_f64(&[1, 45], &[0.1; 45]).unwrap(),
    );
    z.write(&p).unwrap();
    for flag in ["--hand-model", "--model"] {
        let out = dir.path().join(format!("o{flag}.npz"));
        let o = toch(&[
            "mano",
            flag,
            "builtin",
            "--params",
            p.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(
            o.status.success(),
            "{flag}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
}
