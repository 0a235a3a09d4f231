//! Helpers shared by the CLI tests.
#![allow(dead_code)] // each test module uses its own subset

use std::path::{Path, PathBuf};
use std::process::Command;

/// The workspace root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A fixture object mesh.
pub fn fixture(name: &str) -> PathBuf {
    root().join("fixtures/objects").join(name)
}

/// Runs the real `toch-cli` binary.
pub fn toch(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_toch-cli"))
        .args(args)
        .output()
        .expect("the binary runs")
}

/// Runs `toch-cli` and fails the test, with its stderr, unless it succeeds; returns stdout.
pub fn toch_ok(args: &[&str]) -> String {
    let out = toch(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}
