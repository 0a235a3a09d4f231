//! The GRAB importer: reads the release's per-sequence `.npz` files (nested dicts stored as
//! pickled 0-d object arrays, read with the project's non-executing pickle reader) and
//! reproduces TOCH's preprocessing, writing one sequence file per clip.
//!
//! TOCH's preprocessing (`data/grab/preprocessing.py`), as done here:
//! 1. Downsample 120 → 30 fps (every `framerate / 30`-th frame).
//! 2. For each hand, drop frames where the *other* hand touches the object (GRAB's
//!    per-object-vertex contact ids: left hand 21 and 26–40, right hand 22 and 41–55).
//! 3. Hands from MANO with the subject's personal template (`vtemp`), 24 PCA
//!    coefficients, flat mean, betas = 0, exactly as GRAB and TOCH build them.
//! 4. Drop frames whose wrist (mean of MANO's 16 wrist-ring vertices) is more than
//!    0.15 m from the object.
//! 5. Cut clips at every gap and keep clips of at least 30 frames.
//!
//! Bugs of the official script that are fixed, not copied:
//! - it never saved the last clip of its array;
//! - it renumbered frames after step 2, so frames removed mid-sequence left no gap and the
//!   clip ran across them; here clips are cut at every removed frame;
//! - its left-hand samples mirrored the object centre and points but kept offsets that
//!   did not match; here no centring happens at all: every sequence is stored in the world
//!   frame with the object's pose (object frame = GRAB's mesh frame), and left hands stay
//!   left hands (`is_left = 1`, the left MANO model). TOCH's mirroring of left hands into
//!   the right-hand frame happens exactly, later, when fields are computed
//!   (`toch_field::FieldComputer` mirrors left hands), so shards match TOCH's layout.
//!
//! Other choices, documented: the wrist distance is to the object's surface (the official
//! code used the nearest of its 8000 samples, larger by up to the sample spacing); GRAB's
//! row-vector object transform `v·R + t` becomes `Rᵀ` in this project's `R·v + t`; the
//! personal template is kept exactly in `hand_verts`, and `hand_betas` holds the
//! least-squares shape of the model closest to it (its residual is reported) so that
//! tools working from parameters get the nearest standard-template hand.

use std::path::{Path, PathBuf};

use glam::{DMat3, DVec3};
use toch_field::Sequence;
use toch_formats::numpy::array_of;
use toch_formats::pickle::{AllowList, Value};
use toch_formats::{Array, Npz};
use toch_geom::{MeshBvh, clean, read_mesh};
use toch_mano::rotation::{rodrigues, rotation_vector};
use toch_mano::{Articulation, HandModel, HandParams, MANO_WRIST_RING, PoseMean, Side};

use crate::error::{DataError, Result};

/// GRAB's (and TOCH's) test objects.
pub const GRAB_TEST_OBJECTS: [&str; 6] = [
    "mug",
    "wineglass",
    "camera",
    "binoculars",
    "fryingpan",
    "toothpaste",
];
/// GRAB's (and TOCH's) validation objects.
pub const GRAB_VAL_OBJECTS: [&str; 4] = ["apple", "toothbrush", "elephant", "hand"];

/// `train`, `val` or `test` for a GRAB object.
pub fn grab_split(object: &str) -> &'static str {
    if GRAB_TEST_OBJECTS.contains(&object) {
        "test"
    } else if GRAB_VAL_OBJECTS.contains(&object) {
        "val"
    } else {
        "train"
    }
}

/// One hand's parameters in a GRAB sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct GrabHand {
    /// Root rotation per frame, axis-angle.
    pub global_orient: Vec<DVec3>,
    /// PCA coefficients per frame (GRAB: 24).
    pub hand_pose: Vec<Vec<f64>>,
    /// Translation per frame, metres.
    pub transl: Vec<DVec3>,
    /// Personal template path as stored (relative to the GRAB root).
    pub vtemp: String,
}

/// A GRAB sequence, as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct GrabSequence {
    /// Subject id (`s1` … `s10`).
    pub subject: String,
    /// Gender (`male`/`female`): part of the template paths.
    pub gender: String,
    /// Object name.
    pub object: String,
    /// Motion intent.
    pub intent: String,
    /// Frame rate (120).
    pub framerate: f64,
    /// Frames.
    pub frames: usize,
    /// Right hand.
    pub rhand: GrabHand,
    /// Left hand.
    pub lhand: GrabHand,
    /// Object axis-angle per frame, GRAB's row-vector convention (`v·R + t`).
    pub object_orient_rowvec: Vec<DVec3>,
    /// Object translation per frame.
    pub object_transl: Vec<DVec3>,
    /// Object mesh path as stored.
    pub object_mesh: String,
    /// Per-frame contact ids on the object's vertices (T × vertices), if present.
    pub contact_object: Option<(usize, Vec<i64>)>,
}

fn pickle_dict(z: &Npz, key: &str, name: &str) -> Result<Value> {
    let a = z
        .get(key)
        .ok_or_else(|| DataError::Invalid(format!("{name}: missing `{key}`")))?;
    let (_, items) = a
        .object_items(&AllowList::numpy())
        .map_err(|e| DataError::Invalid(format!("{name}: `{key}`: {e}")))?;
    items
        .into_iter()
        .next()
        .ok_or_else(|| DataError::Invalid(format!("{name}: `{key}` is an empty object array")))
}

/// A scalar stored as a 0-d unicode, numeric, bytes or object array, as text.
fn scalar_text(a: &Array) -> Option<String> {
    if let Ok(t) = a.to_text() {
        return Some(t);
    }
    if let Ok((_, items)) = a.object_items(&AllowList::numpy()) {
        return items.first().and_then(Value::as_text);
    }
    a.to_f64()
        .ok()
        .and_then(|v| v.first().map(|x| x.to_string()))
}

fn scalar_f64(a: &Array) -> Option<f64> {
    if let Ok(v) = a.to_f64() {
        return v.first().copied();
    }
    if let Ok((_, items)) = a.object_items(&AllowList::numpy()) {
        return match items.first()? {
            Value::Int(i) => Some(*i as f64),
            Value::Float(f) => Some(*f),
            v => v.as_text()?.parse().ok(),
        };
    }
    a.to_text().ok()?.parse().ok()
}

fn dict_array(d: &Value, path: &[&str], name: &str) -> Result<Array> {
    let mut v = d;
    for k in path {
        v = v
            .get(k)
            .ok_or_else(|| DataError::Invalid(format!("{name}: missing `{}`", path.join("."))))?;
    }
    array_of(v).map_err(|e| DataError::Invalid(format!("{name}: `{}`: {e}", path.join("."))))
}

fn rows(
    a: &Array,
    width: Option<usize>,
    frames: usize,
    what: &str,
    name: &str,
) -> Result<Vec<Vec<f64>>> {
    let v = a
        .to_f64()
        .map_err(|e| DataError::Invalid(format!("{name}: `{what}`: {e}")))?;
    let ok = match (a.shape.as_slice(), width) {
        ([t, w], Some(want)) => *t == frames && *w == want,
        ([t, w], None) => *t == frames && *w > 0,
        _ => false,
    };
    if !ok {
        return Err(DataError::Invalid(format!(
            "{name}: `{what}` has shape {:?}, expected ({frames}, {})",
            a.shape,
            width.map_or("K".to_string(), |w| w.to_string())
        )));
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err(DataError::Invalid(format!(
            "{name}: `{what}` contains NaN or infinite values"
        )));
    }
    let w = a.shape[1];
    Ok(v.chunks(w).map(<[f64]>::to_vec).collect())
}

fn vec3s(a: &Array, frames: usize, what: &str, name: &str) -> Result<Vec<DVec3>> {
    Ok(rows(a, Some(3), frames, what, name)?
        .iter()
        .map(|r| DVec3::new(r[0], r[1], r[2]))
        .collect())
}

/// The members of a GRAB sequence file that [`grab_sequence_from_npz`] uses; the others
/// (the body, the table) are not read.
pub const GRAB_MEMBERS: &[&str] = &[
    "framerate",
    "n_frames",
    "sbj_id",
    "gender",
    "obj_name",
    "motion_intent",
    "rhand",
    "lhand",
    "object",
    "contact",
];

/// Reads one GRAB sequence file (its [`GRAB_MEMBERS`] only).
pub fn read_grab_sequence(path: &Path) -> Result<GrabSequence> {
    let z = Npz::read_members(path, GRAB_MEMBERS).map_err(|e| DataError::file(path, e))?;
    grab_sequence_from_npz(&z, &path.display().to_string())
}

/// One GRAB sequence from an already-read archive (`name` is used in errors). The
/// pickled dictionaries go through the allow-listed pickle reader, which never executes.
pub fn grab_sequence_from_npz(z: &Npz, name: &str) -> Result<GrabSequence> {
    let text = |k: &str| -> Result<String> {
        z.get(k)
            .and_then(scalar_text)
            .ok_or_else(|| DataError::Invalid(format!("{name}: missing or unreadable `{k}`")))
    };
    let number = |k: &str| -> Result<f64> {
        z.get(k)
            .and_then(scalar_f64)
            .filter(|x| x.is_finite())
            .ok_or_else(|| DataError::Invalid(format!("{name}: missing or unreadable `{k}`")))
    };
    let framerate = number("framerate")?;
    let frames = number("n_frames")?;
    if framerate <= 0.0 || frames < 1.0 || frames.fract() != 0.0 {
        return Err(DataError::Invalid(format!(
            "{name}: bad framerate or n_frames"
        )));
    }
    let frames = frames as usize;
    let hand = |key: &str| -> Result<GrabHand> {
        let d = pickle_dict(z, key, name)?;
        let vtemp = d
            .get("vtemp")
            .and_then(Value::as_text)
            .ok_or_else(|| DataError::Invalid(format!("{name}: `{key}.vtemp` missing")))?;
        Ok(GrabHand {
            global_orient: vec3s(
                &dict_array(&d, &["params", "global_orient"], name)?,
                frames,
                "global_orient",
                name,
            )?,
            hand_pose: rows(
                &dict_array(&d, &["params", "hand_pose"], name)?,
                None,
                frames,
                "hand_pose",
                name,
            )?,
            transl: vec3s(
                &dict_array(&d, &["params", "transl"], name)?,
                frames,
                "transl",
                name,
            )?,
            vtemp,
        })
    };
    let obj = pickle_dict(z, "object", name)?;
    let object_mesh = obj
        .get("object_mesh")
        .and_then(Value::as_text)
        .ok_or_else(|| DataError::Invalid(format!("{name}: `object.object_mesh` missing")))?;
    let contact_object = match z.get("contact") {
        None => None,
        Some(_) => {
            let c = pickle_dict(z, "contact", name)?;
            match c.get("object") {
                None => None,
                Some(v) => {
                    let a = array_of(v).map_err(|e| {
                        DataError::Invalid(format!("{name}: `contact.object`: {e}"))
                    })?;
                    match a.shape.as_slice() {
                        [t, n] if *t == frames => Some((
                            *n,
                            a.to_i64().map_err(|e| {
                                DataError::Invalid(format!("{name}: `contact.object`: {e}"))
                            })?,
                        )),
                        s => {
                            return Err(DataError::Invalid(format!(
                                "{name}: `contact.object` has shape {s:?}, expected ({frames}, vertices)"
                            )));
                        }
                    }
                }
            }
        }
    };
    Ok(GrabSequence {
        subject: text("sbj_id")?,
        gender: text("gender")?,
        object: text("obj_name")?,
        intent: text("motion_intent").unwrap_or_default(),
        framerate,
        frames,
        rhand: hand("rhand")?,
        lhand: hand("lhand")?,
        object_orient_rowvec: vec3s(
            &dict_array(&obj, &["params", "global_orient"], name)?,
            frames,
            "object.global_orient",
            name,
        )?,
        object_transl: vec3s(
            &dict_array(&obj, &["params", "transl"], name)?,
            frames,
            "object.transl",
            name,
        )?,
        object_mesh,
        contact_object,
    })
}

/// Finds a mesh path stored in a GRAB file: as stored under the root, then under
/// `tools/`, then as `<gender>/<basename>` under `tools/subject_meshes` and the root (the
/// layouts different copies of the release extract to).
pub fn resolve_grab_path(root: &Path, stored: &str, gender: &str) -> Result<PathBuf> {
    let stored_path = Path::new(stored);
    let base = stored_path
        .file_name()
        .map(PathBuf::from)
        .unwrap_or_default();
    let candidates = [
        root.join(stored_path),
        root.join("tools").join(stored_path),
        root.join("tools")
            .join("subject_meshes")
            .join(gender)
            .join(&base),
        root.join(gender).join(&base),
        root.join("tools").join(gender).join(&base),
    ];
    candidates
        .iter()
        .find(|c| c.is_file())
        .cloned()
        .ok_or_else(|| {
            DataError::file(
                &root.join(stored_path),
                format!(
                    "not found (also tried under tools/ and {gender}/{})",
                    base.display()
                ),
            )
        })
}

/// Settings of the preprocessing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GrabConfig {
    /// Target frame rate (TOCH: 30).
    pub fps: f64,
    /// Maximum wrist-to-object distance, metres (TOCH: 0.15).
    pub wrist_max_m: f64,
    /// Shortest clip kept, frames at the target rate (TOCH: 30).
    pub min_clip: usize,
}

impl Default for GrabConfig {
    fn default() -> Self {
        GrabConfig {
            fps: 30.0,
            wrist_max_m: 0.15,
            min_clip: 30,
        }
    }
}

/// One clip of one hand.
#[derive(Debug, Clone)]
pub struct GrabClip {
    /// The clip (world frame, target rate, exact personal-template `hand_verts`).
    pub sequence: Sequence,
    /// Which hand.
    pub side: Side,
    /// Source frame index (at the original rate) of the clip's first frame.
    pub first_frame: usize,
    /// RMS distance between the personal template and the model with `hand_betas`,
    /// metres.
    pub betas_residual_m: f64,
}

// Index arithmetic over the flattened V × 3 × S shape directions reads best as loops.
#[allow(clippy::needless_range_loop)]
/// Least-squares betas of `target` vertices against the model's template and shape
/// directions, with the RMS residual.
fn fit_betas(model: &HandModel, target: &[DVec3]) -> (Vec<f64>, f64) {
    let s = model.num_betas();
    let p = model.parts();
    let v = model.num_vertices();
    let mut ata = vec![0.0; s * s];
    let mut atb = vec![0.0; s];
    for i in 0..v {
        let d = target[i] - p.v_template[i];
        for a in 0..3 {
            let di = d[a];
            let row = |k: usize| p.shapedirs[(i * 3 + a) * s + k];
            for k in 0..s {
                atb[k] += row(k) * di;
                for l in 0..s {
                    ata[k * s + l] += row(k) * row(l);
                }
            }
        }
    }
    // Tiny ridge keeps this solvable for models with dependent directions.
    for k in 0..s {
        ata[k * s + k] += 1e-12;
    }
    let betas = solve_spd(&mut ata, &mut atb, s);
    let mut res = 0.0;
    for i in 0..v {
        let mut m = p.v_template[i];
        for a in 0..3 {
            for k in 0..s {
                m[a] += p.shapedirs[(i * 3 + a) * s + k] * betas[k];
            }
        }
        res += (m - target[i]).length_squared();
    }
    (betas, (res / v.max(1) as f64).sqrt())
}

/// Gaussian elimination with partial pivoting (small dense systems).
fn solve_spd(a: &mut [f64], b: &mut [f64], n: usize) -> Vec<f64> {
    for c in 0..n {
        let piv = (c..n)
            .max_by(|&i, &j| a[i * n + c].abs().total_cmp(&a[j * n + c].abs()))
            .unwrap_or(c);
        if a[piv * n + c].abs() < 1e-300 {
            continue;
        }
        for k in 0..n {
            a.swap(c * n + k, piv * n + k);
        }
        b.swap(c, piv);
        for r in c + 1..n {
            let f = a[r * n + c] / a[c * n + c];
            for k in c..n {
                a[r * n + k] -= f * a[c * n + k];
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = vec![0.0; n];
    for c in (0..n).rev() {
        let mut s = b[c];
        for k in c + 1..n {
            s -= a[c * n + k] * x[k];
        }
        x[c] = if a[c * n + c].abs() < 1e-300 {
            0.0
        } else {
            s / a[c * n + c]
        };
    }
    x
}

/// GRAB's contact ids of each hand (object contact labels).
fn hand_ids(side: Side) -> impl Fn(i64) -> bool {
    move |id| match side {
        Side::Left => id == 21 || (26..=40).contains(&id),
        Side::Right => id == 22 || (41..=55).contains(&id),
    }
}

/// Preprocesses one sequence: clips of both hands. `models` are MANO right and left
/// (MANO topology, 778 vertices, with a pose PCA basis of at least the sequence's
/// coefficients).
pub fn preprocess_sequence(
    seq: &GrabSequence,
    root: &Path,
    right: &HandModel,
    left: &HandModel,
    object: &MeshBvh,
    config: &GrabConfig,
) -> Result<Vec<GrabClip>> {
    let step = (seq.framerate / config.fps).round().max(1.0) as usize;
    let mut clips = Vec::new();
    for (side, hand, model) in [
        (Side::Right, &seq.rhand, right),
        (Side::Left, &seq.lhand, left),
    ] {
        let k = hand.hand_pose.first().map_or(0, Vec::len);
        if model.num_pca_components() < k {
            return Err(DataError::Invalid(format!(
                "`{}` has {} pose components, GRAB uses {k}",
                model.name(),
                model.num_pca_components()
            )));
        }
        let tpl_path = resolve_grab_path(root, &hand.vtemp, &seq.gender)?;
        let tpl = read_mesh(&tpl_path)?;
        if tpl.num_vertices() != model.num_vertices() {
            return Err(DataError::file(
                &tpl_path,
                format!(
                    "has {} vertices, the hand model {}",
                    tpl.num_vertices(),
                    model.num_vertices()
                ),
            ));
        }
        let personal: Vec<DVec3> = tpl.vertices().iter().map(|v| v.as_dvec3()).collect();
        let (betas, residual) = fit_betas(model, &personal);
        let mut parts = model.parts().clone();
        parts.v_template = personal;
        parts.name = format!("{} + {}", model.name(), hand.vtemp);
        let personal_model = HandModel::new(parts)?;
        let other_touches = hand_ids(side.opposite());
        let ring: Vec<usize> = match model.wrist_ring() {
            Some(r) => r.iter().map(|&v| v as usize).collect(),
            None => MANO_WRIST_RING.iter().map(|&v| v as usize).collect(),
        };
        // Frame selection.
        let mut keep: Vec<usize> = Vec::new();
        let mut outs = Vec::new();
        for f in (0..seq.frames).step_by(step) {
            if let Some((n, ids)) = &seq.contact_object
                && ids[f * n..(f + 1) * n].iter().any(|&id| other_touches(id))
            {
                continue;
            }
            let params = HandParams {
                global_orient: hand.global_orient[f],
                articulation: Articulation::Pca(hand.hand_pose[f].clone()),
                mean: PoseMean::Flat,
                betas: vec![],
                transl: hand.transl[f],
            };
            let out = personal_model.forward(&params)?;
            let wrist = ring.iter().map(|&v| out.vertices[v]).sum::<DVec3>() / ring.len() as f64;
            let (r, t) = object_pose(seq, f);
            let local = r.transpose() * (wrist - t);
            let d = object
                .closest_point(local.as_vec3())
                .map_or(f64::INFINITY, |c| {
                    if c.inside { 0.0 } else { c.distance as f64 }
                });
            if d > config.wrist_max_m {
                continue;
            }
            keep.push(f);
            outs.push((params, out));
        }
        // Clips: runs of consecutive kept frames (a removed frame always cuts).
        let mut start = 0;
        for i in 1..=keep.len() {
            if i == keep.len() || keep[i] != keep[i - 1] + step {
                if i - start >= config.min_clip {
                    clips.push(make_clip(
                        seq,
                        side,
                        model,
                        &personal_model,
                        &betas,
                        residual,
                        &keep[start..i],
                        &outs[start..i],
                        config.fps,
                    )?);
                }
                start = i;
            }
        }
    }
    Ok(clips)
}

fn object_pose(seq: &GrabSequence, f: usize) -> (DMat3, DVec3) {
    // GRAB: world = v·R + t (row vectors) = Rᵀ v + t.
    (
        rodrigues(seq.object_orient_rowvec[f]).transpose(),
        seq.object_transl[f],
    )
}

#[allow(clippy::too_many_arguments)]
fn make_clip(
    seq: &GrabSequence,
    side: Side,
    model: &HandModel,
    personal: &HandModel,
    betas: &[f64],
    residual: f64,
    frames: &[usize],
    outs: &[(HandParams, toch_mano::HandOutput)],
    fps: f64,
) -> Result<GrabClip> {
    let pose = |p: &HandParams| model.articulated_pose(p);
    let sequence = Sequence {
        hand_global_orient: outs.iter().map(|(p, _)| p.global_orient).collect(),
        hand_pose: outs
            .iter()
            .map(|(p, _)| pose(p))
            .collect::<std::result::Result<_, _>>()?,
        hand_transl: outs.iter().map(|(p, _)| p.transl).collect(),
        hand_betas: betas.to_vec(),
        side,
        obj_global_orient: frames
            .iter()
            .map(|&f| rotation_vector(object_pose(seq, f).0))
            .collect(),
        obj_transl: frames.iter().map(|&f| object_pose(seq, f).1).collect(),
        fps,
        hand_verts: Some(outs.iter().map(|(_, o)| o.vertices.clone()).collect()),
        hand_joints: Some(
            outs.iter()
                .map(|(_, o)| personal.joints_with_tips(o))
                .collect(),
        ),
        contact: None,
        object_name: Some(seq.object.clone()),
    };
    Ok(GrabClip {
        sequence,
        side,
        first_frame: frames[0],
        betas_residual_m: residual,
    })
}

/// One written clip, for the import manifest.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct GrabClipEntry {
    /// Output file, relative to the output folder.
    pub file: String,
    /// Source sequence, relative to the GRAB root.
    pub source: String,
    /// Object.
    pub object: String,
    /// `train`, `val` or `test` (GRAB's object split).
    pub split: String,
    /// `right` or `left`.
    pub side: String,
    /// Source frame (original rate) of the first frame.
    pub first_frame: usize,
    /// Frames at the target rate.
    pub frames: usize,
    /// RMS personal-template residual of the fitted betas, mm.
    pub betas_residual_mm: f64,
}

/// What an import run did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct GrabReport {
    /// This worker's shard `i` of `n`.
    pub shard: (usize, usize),
    /// Sequence files seen by this shard.
    pub sequences: usize,
    /// Clips written.
    pub clips: Vec<GrabClipEntry>,
}

/// All GRAB sequence files under `root/grab/` (`s*/<name>.npz`), sorted, so every worker
/// of a job array sees the same list.
pub fn grab_sequence_files(root: &Path) -> Result<Vec<PathBuf>> {
    let grab = root.join("grab");
    let mut out = Vec::new();
    let subjects = std::fs::read_dir(&grab).map_err(|e| DataError::file(&grab, e))?;
    for s in subjects.flatten() {
        let p = s.path();
        if p.is_dir() {
            for f in std::fs::read_dir(&p)
                .map_err(|e| DataError::file(&p, e))?
                .flatten()
            {
                let f = f.path();
                if f.extension().is_some_and(|e| e == "npz") {
                    out.push(f);
                }
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Imports GRAB at `root` into `out`: clip sequence files `out/sequences/<split>/…` and
/// `out/import_<i>_of_<n>.json`. Shard `(i, n)` handles the sorted sequence files with
/// index ≡ i (mod n), so a job array splits the work deterministically. Already written
/// clips are rewritten identically, so a re-run after an interruption is safe.
pub fn preprocess_grab(
    root: &Path,
    right: &HandModel,
    left: &HandModel,
    out: &Path,
    shard: (usize, usize),
    config: &GrabConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<GrabReport> {
    use rayon::prelude::*;
    let (i, n) = shard;
    if n == 0 || i >= n {
        return Err(DataError::Invalid(format!("shard {i}/{n}: need 0 ≤ i < n")));
    }
    let files: Vec<PathBuf> = grab_sequence_files(root)?
        .into_iter()
        .enumerate()
        .filter(|(k, _)| k % n == i)
        .map(|(_, f)| f)
        .collect();
    for split in ["train", "val", "test"] {
        let d = out.join("sequences").join(split);
        std::fs::create_dir_all(&d).map_err(|e| DataError::file(&d, e))?;
    }
    let results: Vec<Result<Vec<GrabClipEntry>>> = files
        .par_iter()
        .map(|f| {
            let r = import_file(root, f, right, left, out, config);
            progress();
            r
        })
        .collect();
    let mut clips = Vec::new();
    for r in results {
        clips.extend(r?);
    }
    let report = GrabReport {
        shard,
        sequences: files.len(),
        clips,
    };
    let json =
        serde_json::to_string_pretty(&report).map_err(|e| DataError::Invalid(e.to_string()))?;
    let path = out.join(format!("import_{i}_of_{n}.json"));
    toch_formats::write_atomic(&path, json.as_bytes())?;
    Ok(report)
}

fn import_file(
    root: &Path,
    file: &Path,
    right: &HandModel,
    left: &HandModel,
    out: &Path,
    config: &GrabConfig,
) -> Result<Vec<GrabClipEntry>> {
    let seq = read_grab_sequence(file)?;
    let mesh_path = resolve_grab_path(root, &seq.object_mesh, &seq.gender)?;
    let raw = read_mesh(&mesh_path)?;
    let (mesh, _) =
        clean(&raw).ok_or_else(|| DataError::file(&mesh_path, "no face survives cleaning"))?;
    let bvh = MeshBvh::new(&mesh)?;
    let clips = preprocess_sequence(&seq, root, right, left, &bvh, config)?;
    let stem = file
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let split = grab_split(&seq.object);
    let source = file
        .strip_prefix(root)
        .unwrap_or(file)
        .display()
        .to_string();
    let mut entries = Vec::new();
    for c in &clips {
        let rel = format!(
            "sequences/{split}/{}_{stem}_{}_{:05}.npz",
            seq.subject,
            c.side.as_str(),
            c.first_frame
        );
        c.sequence.write(out.join(&rel))?;
        entries.push(GrabClipEntry {
            file: rel,
            source: source.clone(),
            object: seq.object.clone(),
            split: split.into(),
            side: c.side.as_str().into(),
            first_frame: c.first_frame,
            frames: c.sequence.len(),
            betas_residual_mm: c.betas_residual_m * 1000.0,
        });
    }
    Ok(entries)
}
