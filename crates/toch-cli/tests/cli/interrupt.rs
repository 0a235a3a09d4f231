//! Long jobs killed at an arbitrary moment (SIGKILL: no clean-up runs) lose nothing: every
//! file already in the output folder is complete, and a re-run (`synth`) or `--resume`
//! (`train`) ends with exactly what an uninterrupted run writes.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::{fixture, toch_ok};
use toch_field::Sequence;

/// Starts `toch-cli args`, waits until `ready` holds, kills it. Returns false when the
/// job had already ended by itself.
fn kill_when(args: &[&str], ready: impl Fn() -> bool) -> bool {
    let mut child = Command::new(env!("CARGO_BIN_EXE_toch-cli"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while !ready() && start.elapsed() < Duration::from_secs(300) {
        if child.try_wait().unwrap().is_some() {
            return false;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let running = child.try_wait().unwrap().is_none();
    let _ = child.kill();
    let _ = child.wait();
    running
}

fn npz_count(dir: &Path) -> usize {
    std::fs::read_dir(dir).map_or(0, |r| {
        r.filter(|e| {
            e.as_ref()
                .is_ok_and(|e| e.path().extension().is_some_and(|x| x == "npz"))
        })
        .count()
    })
}

#[test]
fn killed_synth_leaves_only_complete_files_and_a_rerun_completes_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    let brick = fixture("061_foam_brick.ply").display().to_string();
    let synth = |out: &str| {
        vec![
            "synth".to_string(),
            "--objects".into(),
            brick.clone(),
            "--sequences".into(),
            "6".into(),
            "--out".into(),
            out.to_string(),
            "--min-frames".into(),
            "60".into(),
            "--max-frames".into(),
            "80".into(),
            "--seed".into(),
            "4".into(),
        ]
    };
    let args = synth(&d("killed"));
    let argv: Vec<&str> = args.iter().map(String::as_str).collect();
    assert!(
        kill_when(&argv, || npz_count(&dir.path().join("killed")) >= 2),
        "synth ended before it could be killed"
    );
    // Whatever was there when it died is a complete, readable sequence.
    for e in std::fs::read_dir(dir.path().join("killed")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "npz") {
            Sequence::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        }
    }
    toch_ok(&argv);
    let clean = synth(&d("clean"));
    toch_ok(&clean.iter().map(String::as_str).collect::<Vec<_>>());
    for k in 0..6 {
        let name = format!("061_foam_brick_right_{k:03}.npz");
        assert_eq!(
            std::fs::read(dir.path().join("killed").join(&name)).unwrap(),
            std::fs::read(dir.path().join("clean").join(&name)).unwrap(),
            "{name}"
        );
    }
}

#[test]
fn killed_training_resumes_to_the_uninterrupted_result() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    let brick = fixture("061_foam_brick.ply").display().to_string();
    toch_ok(&[
        "synth",
        "--objects",
        &brick,
        "--sequences",
        "2",
        "--out",
        &d("seq"),
        "--min-frames",
        "60",
        "--max-frames",
        "70",
        "--seed",
        "1",
    ]);
    toch_ok(&[
        "dataset",
        "build",
        "--sequences",
        &d("seq"),
        "--objects",
        &brick,
        "--out",
        &d("ds"),
        "--points",
        "400",
        "--variants",
        "2",
    ]);
    let train = |out: &str, resume: bool| {
        let mut a = vec![
            "train".to_string(),
            "--data".into(),
            d("ds"),
            "--out".into(),
            out.to_string(),
            "--config".into(),
            "tiny".into(),
            "--epochs".into(),
            "4".into(),
            "--batch-size".into(),
            "2".into(),
            "--seed".into(),
            "5".into(),
        ];
        if resume {
            a.push("--resume".into());
        }
        a
    };
    let straight = train(&d("straight"), false);
    let o = crate::common::toch(&straight.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // The foam brick is a training object: no validation clips, and train says what that
    // means for `best`.
    let manifest = toch_field::Manifest::read(d("ds")).unwrap();
    assert!(manifest.shards.iter().all(|s| s.split != "val"));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("no validation clips") && stderr.contains("training loss"),
        "{stderr}"
    );
    assert!(String::from_utf8_lossy(&o.stdout).contains("training loss"));
    let killed = train(&d("killed"), false);
    let resume_file = dir.path().join("killed/resume.safetensors");
    assert!(
        kill_when(
            &killed.iter().map(String::as_str).collect::<Vec<_>>(),
            || resume_file.is_file(),
        ),
        "training ended before it could be killed"
    );
    let resumed = train(&d("killed"), true);
    toch_ok(&resumed.iter().map(String::as_str).collect::<Vec<_>>());
    // (resume.safetensors also holds the run log, whose timings differ.)
    for file in ["last.safetensors", "best.safetensors"] {
        assert!(
            std::fs::read(dir.path().join("straight").join(file)).unwrap()
                == std::fs::read(dir.path().join("killed").join(file)).unwrap(),
            "{file} differs from the uninterrupted run's"
        );
    }
}
