//! Building dataset shards from sequence files: per object a fixed set of sampled points,
//! per clip the clean TOCH field and noisy variants from fresh perturbation draws, cut
//! into training windows, split by object, with a manifest.
//!
//! Re-running a build over the same output folder keeps every shard that is already
//! complete and valid (they are written atomically), so an interrupted build resumes.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use glam::DVec3;
use rayon::prelude::*;
use toch_field::{
    FieldComputer, FieldConfig, FieldShard, Manifest, ManifestObject, ManifestShard, ObjectPoints,
    Sequence, SparseField, SplitCounts, window_starts,
};
use toch_geom::Mesh;
use toch_mano::{HandModel, Side};

use crate::error::{DataError, Result};
use crate::motion::sequence_seed;
use crate::perturb::{PerturbConfig, Protocol, perturb};

/// Which objects are held out. Everything not named is `train`.
#[derive(Debug, Clone, PartialEq)]
pub struct SplitSpec {
    /// Test objects (never seen in training).
    pub test: Vec<String>,
    /// Validation objects.
    pub val: Vec<String>,
}

impl Default for SplitSpec {
    /// The split of the 13 fixture objects: test = mustard bottle, orange, large marker
    /// (a bottle, a sphere and a thin cylinder: shapes whose close relatives, the soup can,
    /// apple and screwdriver, are in training); val = gelatin box.
    fn default() -> Self {
        SplitSpec {
            test: vec![
                "006_mustard_bottle".into(),
                "017_orange".into(),
                "040_large_marker".into(),
            ],
            val: vec!["009_gelatin_box".into()],
        }
    }
}

impl SplitSpec {
    /// `train`, `val` or `test` for an object name.
    pub fn split_of(&self, name: &str) -> &'static str {
        if self.test.iter().any(|t| t == name) {
            "test"
        } else if self.val.iter().any(|t| t == name) {
            "val"
        } else {
            "train"
        }
    }
}

/// Settings of a build.
#[derive(Debug, Clone, PartialEq)]
pub struct BuildConfig {
    /// Points per object (TOCH: 8000).
    pub num_points: usize,
    /// Window length, frames.
    pub window: usize,
    /// Window stride, frames.
    pub stride: usize,
    /// Noise of the noisy variants: variant k draws from `noise[k % noise.len()]`, so
    /// one dataset can mix protocols (i.i.d. and correlated). Not empty.
    pub noise: Vec<PerturbConfig>,
    /// Which hand the noisy variants' fields are computed from: `"input"` (the perturbed
    /// hand, as TOCH) or the name of the [`Prefit`] given to [`build_dataset_with`].
    pub input_hand: String,
    /// What the [`Prefit`] does, in its own words (`Null` without one): recorded in the
    /// settings and the manifest, so that a resumed build cannot mix shards of two
    /// prefits and a checkpoint can say which one its fields came from.
    pub prefit_settings: serde_json::Value,
    /// Noisy variants per clip (each an independent draw; training picks a different one
    /// each epoch).
    pub noisy_variants: usize,
    /// Seed of point sampling and noise.
    pub seed: u64,
    /// Field settings.
    pub field: FieldConfig,
    /// Object split.
    pub split: SplitSpec,
    /// Provenance recorded in the manifest.
    pub source: String,
    /// Rebuild an output folder that holds a dataset made with other settings (its
    /// shards, object points, manifest and settings record are removed first). Without
    /// it such a folder is refused ([`build_dataset_with`]).
    pub overwrite: bool,
}

impl Default for BuildConfig {
    fn default() -> Self {
        BuildConfig {
            num_points: 8000,
            window: 30,
            stride: 15,
            noise: vec![PerturbConfig::protocol(Protocol::B, None)],
            input_hand: "input".into(),
            prefit_settings: serde_json::Value::Null,
            noisy_variants: 4,
            seed: 0,
            field: FieldConfig::default(),
            split: SplitSpec::default(),
            source: "sequences".into(),
            overwrite: false,
        }
    }
}

/// The file in a dataset folder that records the settings its shards were made with,
/// written before the first shard, so that a resumed build can check them.
pub const SETTINGS_FILE: &str = "build-settings.json";

/// The settings that shape every shard: what a resumed build must share with the
/// folder's (the names are the manifest's fields).
fn shard_settings(
    config: &BuildConfig,
    right: &HandModel,
    left: &HandModel,
) -> Result<serde_json::Value> {
    Ok(serde_json::json!({
        "hand_models": [right.name(), left.name()],
        "num_points": config.num_points,
        "window": config.window,
        "stride": config.stride,
        "cutoff_m": config.field.cutoff_m,
        "noisy_variants": config.noisy_variants,
        "noise": serde_json::to_value(&config.noise).map_err(|e| DataError::Invalid(e.to_string()))?,
        "input_hand": config.input_hand,
        "prefit": config.prefit_settings,
        "seed": config.seed,
    }))
}

/// What the folder `out` says its shards were made with: its settings record, or (for a
/// folder from before the record) the same fields of its manifest; `None` for a folder
/// with neither.
fn recorded_settings(out: &Path, keys: &serde_json::Value) -> Result<Option<serde_json::Value>> {
    for name in [SETTINGS_FILE, "manifest.json"] {
        let path = out.join(name);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
            Err(e) => return Err(DataError::file(&path, e)),
        };
        let all: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| DataError::file(&path, format!("not a settings record ({e})")))?;
        let picked: serde_json::Map<String, serde_json::Value> = keys
            .as_object()
            .into_iter()
            .flatten()
            .filter_map(|(k, _)| all.get(k).map(|v| (k.clone(), v.clone())))
            .collect();
        return Ok(Some(serde_json::Value::Object(picked)));
    }
    Ok(None)
}

/// Refuses to add shards to a folder whose shards were made with other settings, naming
/// each setting that differs; with [`BuildConfig::overwrite`], clears the folder's
/// dataset instead. Then records this build's settings.
fn check_folder_settings(out: &Path, settings: &serde_json::Value, overwrite: bool) -> Result<()> {
    if let Some(old) = recorded_settings(out, settings)? {
        let differ: Vec<String> = settings
            .as_object()
            .into_iter()
            .flatten()
            // A setting newer than the folder's record is absent there: null.
            .filter(|(k, v)| old.get(k.as_str()).unwrap_or(&serde_json::Value::Null) != *v)
            .map(|(k, v)| {
                let was = old
                    .get(k.as_str())
                    .map_or("nothing".to_string(), |o| o.to_string());
                format!("`{k}` {was} there, {v} now")
            })
            .collect();
        if !differ.is_empty() {
            if !overwrite {
                return Err(DataError::SettingsDiffer {
                    folder: out.display().to_string(),
                    differences: differ.join("; "),
                });
            }
            for dir in ["shards", "objects"] {
                match std::fs::remove_dir_all(out.join(dir)) {
                    Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                        return Err(DataError::file(&out.join(dir), e));
                    }
                    _ => {}
                }
            }
            for file in [SETTINGS_FILE, "manifest.json"] {
                match std::fs::remove_file(out.join(file)) {
                    Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                        return Err(DataError::file(&out.join(file), e));
                    }
                    _ => {}
                }
            }
        }
    }
    std::fs::create_dir_all(out).map_err(|e| DataError::file(out, e))?;
    let text =
        serde_json::to_string_pretty(settings).map_err(|e| DataError::Invalid(e.to_string()))?;
    toch_formats::write_atomic(&out.join(SETTINGS_FILE), text.as_bytes())?;
    Ok(())
}

/// An object mesh for the builder.
#[derive(Debug, Clone)]
pub struct DatasetObject {
    /// Name (sequence files refer to it by `object_name`).
    pub name: String,
    /// The mesh, closed (cleaned).
    pub mesh: Mesh,
    /// Where it came from, for the manifest.
    pub mesh_path: String,
}

fn name_hash(s: &str) -> u64 {
    // FNV-1a: stable across platforms and Rust versions (unlike `DefaultHasher`).
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Hand vertices in the object frame: the recorded `hand_verts` when present (exact for
/// imported data such as GRAB's personal templates), else the model's.
pub fn object_frame_hands(seq: &Sequence, model: &HandModel) -> Result<Vec<Vec<DVec3>>> {
    match &seq.hand_verts {
        Some(world) => {
            if world.first().map(Vec::len) != Some(model.num_vertices()) {
                return Err(DataError::Invalid(format!(
                    "hand_verts has {} vertices per frame, the model {}",
                    world.first().map_or(0, Vec::len),
                    model.num_vertices()
                )));
            }
            Ok(world
                .iter()
                .enumerate()
                .map(|(f, vs)| {
                    let rt = seq.object_rotation(f).transpose();
                    let t = seq.obj_transl[f];
                    vs.iter().map(|v| rt * (*v - t)).collect()
                })
                .collect())
        }
        None => Ok(seq.hand_vertices_object_frame(model)?),
    }
}

/// A map from a perturbed sequence to the sequence whose hand the noisy fields are
/// computed from (for example the fitter's temporal fit of it, for a denoiser that runs
/// after it). Errors are reported with the sequence file's name.
pub type Prefit<'a> =
    &'a (dyn Fn(&Sequence, &HandModel) -> std::result::Result<Sequence, String> + Sync);

/// Builds (or resumes) a dataset in `out` from `sequences` (files whose `object_name`
/// names one of `objects`). `progress` is called once per sequence. Every sequence is
/// read (which validates it) before `out` is created or touched.
pub fn build_dataset(
    sequences: &[PathBuf],
    objects: &[DatasetObject],
    right: &HandModel,
    left: &HandModel,
    out: &Path,
    config: &BuildConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<Manifest> {
    build_dataset_with(sequences, objects, right, left, out, config, None, progress)
}

/// [`build_dataset`] whose noisy fields are computed from `prefit` of each perturbed
/// sequence (`None`: from the perturbed sequence itself; `config.input_hand` names it).
#[allow(clippy::too_many_arguments)]
pub fn build_dataset_with(
    sequences: &[PathBuf],
    objects: &[DatasetObject],
    right: &HandModel,
    left: &HandModel,
    out: &Path,
    config: &BuildConfig,
    prefit: Option<Prefit>,
    progress: &(dyn Fn() + Sync),
) -> Result<Manifest> {
    if config.noise.is_empty() {
        return Err(DataError::Invalid("no noise settings given".into()));
    }
    if prefit.is_none() != (config.input_hand == "input") {
        return Err(DataError::Invalid(format!(
            "input hand `{}` needs {} prefit",
            config.input_hand,
            if prefit.is_none() { "a" } else { "no" }
        )));
    }
    if config.window == 0 || config.num_points == 0 {
        return Err(DataError::Invalid(
            "window and point count must be positive".into(),
        ));
    }
    if right.side() != Side::Right || left.side() != Side::Left {
        return Err(DataError::Invalid(
            "need a right and a left hand model".into(),
        ));
    }
    if right.num_vertices() != left.num_vertices() {
        return Err(DataError::Invalid(
            "the right and left models differ in topology".into(),
        ));
    }
    // Every input is read and checked before anything is written, so a broken file in the
    // list fails the build without leaving a half-made dataset behind.
    sequences
        .par_iter()
        .try_for_each(|p| Sequence::read(p).map(drop))?;
    check_folder_settings(out, &shard_settings(config, right, left)?, config.overwrite)?;
    for split in ["train", "val", "test"] {
        std::fs::create_dir_all(out.join("shards").join(split))
            .map_err(|e| DataError::file(out, e))?;
    }
    std::fs::create_dir_all(out.join("objects")).map_err(|e| DataError::file(out, e))?;

    // Object point sets and one field computer per object and side.
    let mut computers: HashMap<(String, Side), FieldComputer> = HashMap::new();
    let mut manifest_objects = Vec::new();
    for o in objects {
        let points =
            ObjectPoints::sample(&o.mesh, config.num_points, config.seed ^ name_hash(&o.name))?;
        let file = format!("objects/{}.npz", o.name);
        points.write(out.join(&file))?;
        for model in [right, left] {
            let fc = FieldComputer::new(&o.mesh, &points, model, config.field)?;
            computers.insert((o.name.clone(), model.side()), fc);
        }
        manifest_objects.push(ManifestObject {
            name: o.name.clone(),
            split: config.split.split_of(&o.name).into(),
            points_file: file,
            mesh: o.mesh_path.clone(),
        });
    }

    let shards: Vec<Result<Option<ManifestShard>>> = sequences
        .par_iter()
        .map(|path| {
            let r = build_one(path, &computers, right, left, out, config, prefit);
            progress();
            r
        })
        .collect();
    let mut manifest_shards = Vec::new();
    for s in shards {
        if let Some(s) = s? {
            manifest_shards.push(s);
        }
    }
    manifest_shards.sort_by(|a, b| a.file.cmp(&b.file));
    let mut counts: BTreeMap<String, SplitCounts> = BTreeMap::new();
    for s in &manifest_shards {
        let c = counts.entry(s.split.clone()).or_default();
        c.clips += 1;
        c.frames += s.frames;
        c.windows += s.windows;
    }
    let space = computers
        .values()
        .next()
        .map(|c| c.template().space)
        .ok_or_else(|| DataError::Invalid("no objects given".into()))?;
    let manifest = Manifest {
        format: toch_field::DATASET_FORMAT.into(),
        source: config.source.clone(),
        hand_models: vec![right.name().into(), left.name().into()],
        canonical_scale: space.scale,
        canonical_centre: space.centre.to_array(),
        num_points: config.num_points,
        window: config.window,
        stride: config.stride,
        cutoff_m: config.field.cutoff_m,
        noisy_variants: config.noisy_variants,
        noise: serde_json::to_value(&config.noise)
            .map_err(|e| DataError::Invalid(e.to_string()))?,
        input_hand: config.input_hand.clone(),
        prefit: config.prefit_settings.clone(),
        seed: config.seed,
        objects: manifest_objects,
        shards: manifest_shards,
        counts,
    };
    manifest.write(out)?;
    Ok(manifest)
}

fn build_one(
    path: &Path,
    computers: &HashMap<(String, Side), FieldComputer>,
    right: &HandModel,
    left: &HandModel,
    out: &Path,
    config: &BuildConfig,
    prefit: Option<Prefit>,
) -> Result<Option<ManifestShard>> {
    let seq = Sequence::read(path)?;
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let stem = path
        .file_stem()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let object = seq.object_name.clone().ok_or_else(|| {
        DataError::file(
            path,
            "has no `object_name`: cannot tell which object it belongs to",
        )
    })?;
    let model = if seq.side == Side::Left { left } else { right };
    let fc = computers.get(&(object.clone(), seq.side)).ok_or_else(|| {
        DataError::file(
            path,
            format!("object `{object}` is not among the given meshes"),
        )
    })?;
    let windows = window_starts(seq.len(), config.window, config.stride);
    if windows.is_empty() {
        return Ok(None);
    }
    let split = config.split.split_of(&object);
    let rel = format!("shards/{split}/{stem}.npz");
    let target = out.join(&rel);
    let entry = ManifestShard {
        file: rel,
        object: object.clone(),
        split: split.into(),
        frames: seq.len(),
        windows: windows.len(),
        mirrored: seq.side == Side::Left,
    };
    // Resume: keep a complete shard of the same clip.
    if let Ok(existing) = FieldShard::read(&target)
        && existing.object == object
        && existing.num_frames() == seq.len()
        && existing.noisy.len() == config.noisy_variants
        && existing.clean.num_points == config.num_points
    {
        return Ok(Some(entry));
    }
    seq.validate(Some(model))
        .map_err(|e| DataError::file(path, e))?;
    let recorded = object_frame_hands(&seq, model)?;
    let clean = fc.compute(&recorded)?;
    let model_clean = match seq.hand_verts {
        Some(_) => Some(seq.hand_vertices_object_frame(model)?),
        None => None,
    };
    let base = name_hash(&file_name);
    let noisy = (0..config.noisy_variants)
        .map(|k| {
            let mut noisy = perturb(
                &seq,
                model,
                &config.noise[k % config.noise.len()],
                sequence_seed(config.seed, base as usize, k),
            )?;
            noisy.hand_verts = None;
            if let Some(prefit) = prefit {
                noisy = prefit(&noisy, model).map_err(|e| DataError::file(path, e))?;
                noisy.hand_verts = None;
                noisy.hand_joints = None;
            }
            let mut hands = noisy.hand_vertices_object_frame(model)?;
            if let Some(model_clean) = &model_clean {
                // Recorded vertices (e.g. a personal template): apply the noise as the
                // model's displacement, so the shape stays the recorded one.
                for ((h, c), r) in hands.iter_mut().zip(model_clean).zip(&recorded) {
                    for ((v, vc), vr) in h.iter_mut().zip(c).zip(r) {
                        *v = *vr + (*v - *vc);
                    }
                }
            }
            let field = fc.compute(&hands)?;
            Ok(SparseField::from_field(&field))
        })
        .collect::<Result<Vec<_>>>()?;
    let shard = FieldShard {
        object,
        sequence: file_name,
        first_frame: 0,
        mirrored: seq.side == Side::Left,
        clean: SparseField::from_field(&clean),
        noisy,
        windows,
        window: config.window,
    };
    shard.write(&target)?;
    Ok(Some(entry))
}
