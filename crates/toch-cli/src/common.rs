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

/// An error and its causes on one line, each said once: a cause whose text the line
/// already holds (a context that repeats the path and the OS error of the error it wraps)
/// is left out, and so is a part repeated right after itself (a path named by two layers).
pub fn error_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string().replace(['\n', '\r'], " ");
        if line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    // Layers that each name the file: `a.npz: a.npz: is a directory` says it once.
    let mut parts: Vec<&str> = line.split(": ").collect();
    parts.dedup();
    parts.join(": ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_error_line_says_each_cause_once() {
        let os = std::io::Error::new(std::io::ErrorKind::IsADirectory, "Is a directory");
        let e = anyhow::Error::new(os)
            .context("/x/synth: Is a directory")
            .context("/x/synth: /x/synth: Is a directory");
        assert_eq!(error_line(&e), "/x/synth: Is a directory");
        let e = anyhow::anyhow!("no faces").context("mesh.ply");
        assert_eq!(error_line(&e), "mesh.ply: no faces");
    }

    #[test]
    fn sizes_outside_hand_held_objects_name_the_likely_unit() {
        assert!(size_warning(glam::Vec3::new(0.1, 0.05, 0.2)).is_none());
        let mm = size_warning(glam::Vec3::new(160.0, 80.0, 60.0)).unwrap();
        assert!(
            mm.contains("160.0 m") && mm.contains("millimetres") && mm.contains("16.0 cm"),
            "{mm}"
        );
        let cm = size_warning(glam::Vec3::new(3.0, 1.0, 1.0)).unwrap();
        assert!(cm.contains("centimetres") && cm.contains("3.0 cm"), "{cm}");
        let tiny = size_warning(glam::Vec3::new(0.001, 0.001, 0.002)).unwrap();
        assert!(
            tiny.contains("smaller") && tiny.contains("2.00 mm"),
            "{tiny}"
        );
    }
}

/// Says on stderr which stage a long command has reached: on a terminal (as the progress
/// bars, so that scripts reading stderr see only errors and warnings) or under `-v`.
pub fn stage(message: impl FnOnce() -> String) {
    use std::io::IsTerminal;
    if std::io::stderr().is_terminal() || VERBOSE.load(std::sync::atomic::Ordering::Relaxed) {
        eprintln!("{}", message());
    }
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

/// What a command does with its object mesh.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectUse {
    /// Signed distances, rays from inside, volumes: the mesh must be closed.
    Compute,
    /// Drawing only (`export`): an open mesh is drawn as it is.
    Display,
}

/// Reads an object mesh the way every command does, returning its name (the file stem)
/// and the cleaned mesh:
/// - a folder, a missing file or an unknown format is an error naming the path
///   ([`toch_geom::read_mesh`]);
/// - for [`ObjectUse::Compute`], a mesh that is open after cleaning is refused, with what
///   to do about it (every command that computes with the object: one policy);
/// - when `seq` names its object (`object_name`), a mesh of another name is refused
///   unless `--force`;
/// - a mesh whose size is outside that of hand-held objects gets a warning naming the
///   likely unit.
pub fn load_object(
    path: &Path,
    usage: ObjectUse,
    seq: Option<&toch_field::Sequence>,
) -> Result<(String, Mesh)> {
    let raw = read_mesh(path)?;
    let (mesh, _) =
        clean(&raw).with_context(|| format!("{}: no face survives cleaning", path.display()))?;
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "object".into());
    let report = toch_geom::MeshReport::of(&mesh);
    if usage == ObjectUse::Compute
        && let Some(reason) = report.open_reason()
    {
        bail!(
            "{}: the mesh is not closed after cleaning ({reason}), so inside and outside are \
             undefined: close its holes (MeshLab: Filters > Remeshing > Close Holes; Blender: \
             Select > All by Trait > Non Manifold, then Face > Fill; trimesh: \
             `mesh.fill_holes()`) and pass the closed mesh (`toch-cli inspect` shows what is open)",
            path.display()
        );
    }
    if let Some(recorded) = seq.and_then(|s| s.object_name.as_deref())
        && recorded != name
        && !FORCE.load(std::sync::atomic::Ordering::Relaxed)
    {
        bail!(
            "{}: the sequence was recorded with the object `{recorded}`, not `{name}`: pass \
             `{recorded}`'s mesh, or --force if this file is that object under another name",
            path.display()
        );
    }
    if let Some(warning) = size_warning(report.extents()) {
        eprintln!("warning: {}: {warning}", path.display());
    }
    Ok((name, mesh))
}

/// A warning when a mesh's largest side (metres) is outside the range of hand-held
/// objects (5 mm to 2 m), with the unit it was likely written in.
pub fn size_warning(extents_m: glam::Vec3) -> Option<String> {
    let side = extents_m.max_element() as f64;
    if (0.005..=2.0).contains(&side) {
        return None;
    }
    let plausible = |m: f64| (0.01..=1.0).contains(&m);
    let hint = if side > 2.0 {
        [
            ("millimetres", 1e-3, "0.001"),
            ("centimetres", 1e-2, "0.01"),
        ]
        .iter()
        .find(|(_, k, _)| plausible(side * k))
        .map(|(unit, k, by)| {
            format!(
                ": if it is in {unit}, it is {:.1} cm across (scale it by {by} to metres)",
                side * k * 100.0
            )
        })
        .unwrap_or_default()
    } else {
        String::new()
    };
    Some(format!(
        "the mesh is {} across, {} than a hand-held object (lengths are read as metres){hint}",
        if side >= 1.0 {
            format!("{side:.1} m")
        } else {
            format!("{:.2} mm", side * 1000.0)
        },
        if side > 2.0 { "larger" } else { "smaller" }
    ))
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

/// How the input sequence's `hand_pose` is written (`refine`, `transfer`): MANO users'
/// trackers often write PCA coefficients, or a pose relative to the model's mean.
#[derive(clap::Args, Debug, Clone)]
pub struct PoseArgs {
    /// `hand_pose` of the input: `axis-angle` (3 per joint, this format's own) or `pca`
    /// (coefficients of the hand model's pose-PCA basis: MANO's 6, 12 or 45, or any count
    /// up to the model's). The output is always axis-angle with a flat mean.
    #[arg(long = "pose", value_parser = ["axis-angle", "pca"], default_value = "axis-angle")]
    pub convention: String,
    /// Whether the input's `hand_pose` is relative to the model's mean pose (`model`,
    /// smplx's `flat_hand_mean=False`) or not (`flat`, as GRAB and TOCH).
    #[arg(long = "pose-mean", value_parser = ["flat", "model"], default_value = "flat")]
    pub mean: String,
}

impl PoseArgs {
    /// `seq` in the format's own convention, and what the input's was (for the output's
    /// provenance).
    pub fn standardise(
        &self,
        seq: toch_field::Sequence,
        model: &toch_mano::HandModel,
    ) -> Result<(toch_field::Sequence, serde_json::Value)> {
        let convention = toch_field::PoseConvention::parse(&self.convention)
            .unwrap_or(toch_field::PoseConvention::AxisAngle);
        let mean = if self.mean == "model" {
            toch_mano::PoseMean::Model
        } else {
            toch_mano::PoseMean::Flat
        };
        let width = seq.hand_pose.first().map_or(0, Vec::len);
        let record = serde_json::json!({
            "convention": convention.name(),
            "values_per_frame": width,
            "mean": self.mean,
            "converted_to": "axis-angle, flat mean",
        });
        let seq = seq
            .with_standard_pose(model, convention, mean)
            .with_context(|| format!("--pose {} --pose-mean {}", self.convention, self.mean))?;
        Ok((seq, record))
    }
}

/// The fitting objective's weights as a user sets them: a JSON file, then single
/// assignments (`fit` and `refine` share these flags).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct WeightArgs {
    /// Fitting weights from a JSON object, `{"NAME": VALUE, …}`, over the defaults (names:
    /// corr, pose_velocity, joint_accel, shape, pose, input_transl, input_pose,
    /// input_shape, penetration, contact, contact_scale_m, corr_scale_m, observability; each is
    /// documented on `toch_fit::FitWeights`, measured in docs/BENCHMARKS.md). The
    /// observability weighting (trust the field where it sees the hand) defaults to 1e5
    /// in `fit` and to 0 in `refine`, whose denoised fields are not yet right enough for
    /// it; the penetration, contact and input-shape terms default to 0 in `fit` and to
    /// 100, 3 and 0.1 in `refine`.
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

/// Version of the layout of every JSON this CLI writes (reports, `--json`, provenance):
/// raised when a key changes meaning or goes away.
pub const JSON_SCHEMA_VERSION: u32 = 1;

/// The head of every JSON document this CLI writes: the schema version, the command and
/// its input files by role (`object`, `seq`, …), followed by `body`'s keys.
pub fn json_document(
    command: &str,
    inputs: &[(&str, &Path)],
    body: serde_json::Value,
) -> serde_json::Value {
    let mut doc = serde_json::Map::new();
    doc.insert("schema_version".into(), JSON_SCHEMA_VERSION.into());
    doc.insert("command".into(), command.into());
    doc.insert(
        "inputs".into(),
        serde_json::Value::Object(
            inputs
                .iter()
                .map(|(role, p)| (role.to_string(), p.display().to_string().into()))
                .collect(),
        ),
    );
    match body {
        serde_json::Value::Object(m) => doc.extend(m),
        other => {
            doc.insert("result".into(), other);
        }
    }
    serde_json::Value::Object(doc)
}

/// `doc` as the provenance member records it: its inputs by file name only, so that the
/// same inputs give the same bytes wherever they are.
pub fn provenance_of(doc: &serde_json::Value) -> serde_json::Value {
    let mut doc = doc.clone();
    if let Some(inputs) = doc.get_mut("inputs").and_then(|v| v.as_object_mut()) {
        for v in inputs.values_mut() {
            if let Some(p) = v.as_str() {
                let name = Path::new(p)
                    .file_name()
                    .map_or(p.to_string(), |n| n.to_string_lossy().into_owned());
                *v = name.into();
            }
        }
    }
    doc
}

/// An `f32` setting as JSON shows it: its shortest decimal (0.05, not the
/// 0.05000000074505806 of its widening to `f64`).
pub fn json_f32(x: f32) -> f64 {
    format!("{x}").parse().unwrap_or(x as f64)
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
