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

static FORCE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Turns `--force` (accept physically implausible sequences) on or off.
pub fn set_force(on: bool) {
    FORCE.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// Reads a sequence the way every command does: the file's structure and values are
/// checked on reading ([`toch_field::Sequence::read`]), then its plausibility
/// ([`toch_field::Sequence::check_physical`]) unless `--force` is given.
pub fn read_sequence(path: &Path) -> Result<toch_field::Sequence> {
    let seq = toch_field::Sequence::read(path)?;
    if !FORCE.load(std::sync::atomic::Ordering::Relaxed) {
        seq.check_physical()
            .with_context(|| format!("{} (pass --force to use it anyway)", path.display()))?;
    }
    Ok(seq)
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

/// The fitting objective's weights as a user sets them: a JSON file, then single
/// assignments (`fit` and `refine` share these flags).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct WeightArgs {
    /// Fitting weights from a JSON object, `{"NAME": VALUE, …}`, over the defaults (names:
    /// corr, pose_velocity, joint_accel, shape, pose, input_transl, input_pose,
    /// penetration, corr_scale_m, observability; each is documented on
    /// `toch_fit::FitWeights`, measured in docs/BENCHMARKS.md). The observability
    /// weighting (trust the field where it sees the hand) defaults to 1e5 in `fit` and to
    /// 0 in `refine`, whose denoised fields are not yet right enough for it.
    #[arg(long, value_name = "FILE.json")]
    pub weights: Option<PathBuf>,
    /// One fitting weight, NAME=VALUE (repeatable; applied after --weights and the
    /// single-weight flags).
    #[arg(long = "weight", value_name = "NAME=VALUE")]
    pub weight: Vec<String>,
}

impl WeightArgs {
    /// `base` with the file's weights, then `flags` (a dedicated flag's name and value,
    /// when given), then the `--weight` assignments; every value checked.
    pub fn resolve(
        &self,
        mut base: toch_fit::FitWeights,
        flags: &[(&str, Option<f64>)],
    ) -> Result<toch_fit::FitWeights> {
        if let Some(path) = &self.weights {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("{}: cannot read the weights", path.display()))?;
            let value: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("{}: not JSON", path.display()))?;
            let Some(object) = value.as_object() else {
                bail!(
                    "{}: the weights must be a JSON object of NAME: number",
                    path.display()
                );
            };
            for (name, v) in object {
                let Some(x) = v.as_f64() else {
                    bail!(
                        "{}: the fitting weight `{name}` must be a number, not {v}",
                        path.display()
                    );
                };
                base.set(name, x)
                    .with_context(|| path.display().to_string())?;
            }
        }
        for (name, value) in flags {
            if let Some(v) = value {
                base.set(name, *v)?;
            }
        }
        for a in &self.weight {
            base.assign(a).context("--weight")?;
        }
        Ok(base)
    }
}

/// The weights as a JSON object by name (what the outputs record).
pub fn weights_json(w: &toch_fit::FitWeights) -> serde_json::Value {
    serde_json::Value::Object(
        w.named()
            .iter()
            .map(|(k, v)| (k.to_string(), serde_json::json!(v)))
            .collect(),
    )
}

/// Name of the npz member in which `fit` and `refine` record how a sequence was made
/// (JSON text: the fitting weights and the pipeline's settings; docs/FORMATS.md).
pub const PROVENANCE_MEMBER: &str = "toch_provenance";

/// Writes `seq` to `path` (atomically) with `provenance` in [`PROVENANCE_MEMBER`].
pub fn write_sequence(
    seq: &toch_field::Sequence,
    path: &Path,
    provenance: &serde_json::Value,
) -> Result<()> {
    let mut z = seq.to_npz()?;
    z.insert(
        PROVENANCE_MEMBER,
        toch_formats::Array::from_text(&provenance.to_string()),
    );
    z.write(path)
        .with_context(|| format!("{}: cannot write", path.display()))?;
    Ok(())
}

/// Fails before any work when `path` cannot be written: a directory, socket or block
/// device, or a folder that is missing or read-only (`toch_formats::check_writable`).
pub fn check_output(path: &Path) -> Result<()> {
    toch_formats::check_writable(path)
        .with_context(|| "the output cannot be written".to_string())?;
    Ok(())
}
