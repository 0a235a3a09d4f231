//! `synth`, `field`, `fit` and `refine` write the same bytes with one thread and with two
//! (RAYON_NUM_THREADS, which both rayon and candle's CPU kernels follow).

use std::path::Path;
use std::process::Command;

use crate::common::fixture;

fn run(threads: usize, args: &[&str]) {
    let out = Command::new(env!("CARGO_BIN_EXE_toch-cli"))
        .args(args)
        .env("RAYON_NUM_THREADS", threads.to_string())
        .output()
        .expect("the binary runs");
    assert!(
        out.status.success(),
        "{args:?} with {threads} threads: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Runs the chain in `dir` with `threads` threads.
fn chain(dir: &Path, threads: usize) {
    let d = |p: &str| dir.join(p).display().to_string();
    let brick = fixture("061_foam_brick.ply").display().to_string();
    run(
        threads,
        &[
            "synth",
            "--objects",
            &brick,
            "--sequences",
            "2",
            "--side",
            "both",
            "--out",
            &d("seq"),
            "--min-frames",
            "40",
            "--max-frames",
            "50",
            "--seed",
            "9",
        ],
    );
    let gt = d("seq/061_foam_brick_right_000.npz");
    run(
        threads,
        &[
            "perturb",
            "--seq",
            &gt,
            "--out",
            &d("noisy.npz"),
            "--protocol",
            "B",
            "--seed",
            "2",
        ],
    );
    run(
        threads,
        &[
            "field",
            "--object",
            &brick,
            "--seq",
            &gt,
            "--out",
            &d("field.npz"),
            "--points",
            "1000",
        ],
    );
    run(
        threads,
        &[
            "fit",
            "--object",
            &brick,
            "--field",
            &d("field.npz"),
            "--init",
            &d("noisy.npz"),
            "--out",
            &d("fit.npz"),
            "--stages",
            "30",
            "60",
        ],
    );
    run(
        threads,
        &[
            "refine",
            "--object",
            &brick,
            "--seq",
            &d("noisy.npz"),
            "--out",
            &d("refined.npz"),
            "--points",
            "500",
        ],
    );
}

#[test]
fn one_and_two_threads_write_identical_files() {
    let one = tempfile::tempdir().unwrap();
    let two = tempfile::tempdir().unwrap();
    chain(one.path(), 1);
    chain(two.path(), 2);
    for file in [
        "seq/061_foam_brick_right_000.npz",
        "seq/061_foam_brick_right_001.npz",
        "seq/061_foam_brick_left_000.npz",
        "seq/report.json",
        "noisy.npz",
        "field.npz",
        "fit.npz",
        "refined.npz",
    ] {
        let a = std::fs::read(one.path().join(file)).unwrap();
        let b = std::fs::read(two.path().join(file)).unwrap();
        assert!(a == b, "{file} differs between 1 and 2 threads");
    }
}
