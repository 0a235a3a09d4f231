//! Helpers shared by subcommands: object loading, progress bars, argument checks.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use toch_geom::{Mesh, clean, read_mesh};

static VERBOSE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Turns `-v` logging on or off.
pub fn set_verbose(on: bool) {
    VERBOSE.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// Prints a log line to stderr under `-v`.
pub fn log(message: impl FnOnce() -> String) {
    if VERBOSE.load(std::sync::atomic::Ordering::Relaxed) {
        eprintln!("[toch] {}", message());
    }
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
pub fn progress(len: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{msg:>12} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

/// Mesh files named directly or found (non-recursively) in folders: `.ply`, `.obj`,
/// `.stl`, sorted by name.
pub fn mesh_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("{}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| {
                    f.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                        matches!(e.to_ascii_lowercase().as_str(), "ply" | "obj" | "stl")
                    })
                })
                .collect();
            found.sort();
            if found.is_empty() {
                bail!(
                    "{}: no .ply, .obj or .stl meshes in this folder",
                    p.display()
                );
            }
            out.extend(found);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

/// Reads and cleans an object mesh (the four-step cleaning of `toch_geom::clean`).
pub fn load_object(path: &Path) -> Result<(String, Mesh)> {
    let raw = read_mesh(path)?;
    let (mesh, _) =
        clean(&raw).with_context(|| format!("{}: no face survives cleaning", path.display()))?;
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "object".into());
    Ok((name, mesh))
}

/// Sequence files (`.npz`) in a folder and its subfolders (e.g. `sequences/<split>/` as
/// the GRAB importer writes them), sorted.
pub fn npz_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).with_context(|| format!("{}", d.display()))? {
            let p = e?.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|e| e == "npz") {
                v.push(p);
            }
        }
    }
    v.sort();
    Ok(v)
}

/// Fails, naming the flag, unless each `(flag, value)` is a finite number ≥ 0 (weights
/// and tolerances: a negative weight would reward what its term penalises).
pub fn require_non_negative(values: &[(&str, f64)]) -> Result<()> {
    for (flag, v) in values {
        if !(*v >= 0.0 && v.is_finite()) {
            bail!("{flag} must be a finite number ≥ 0");
        }
    }
    Ok(())
}
