//! Dataset shards: TOCH fields of whole clips stored sparsely (only points with a
//! correspondence), a clean field and any number of noisy variants per clip, plus the
//! dataset manifest. Written by `toch-data`, read by `toch-net`'s training loop.
//!
//! Sparse storage matters: a dense field is 17 bytes per point per frame (136 kB per frame
//! at N = 8000); typically well under a fifth of the points have a correspondence.

use std::path::Path;

use glam::Vec3;
use toch_formats::{Array, Npz};

use crate::error::{FieldError, Result, read_npz, write_npz};
use crate::field::{ObjectPoints, TochField};

/// Version string of the shard and manifest layout.
pub const DATASET_FORMAT: &str = "toch-dataset-1";

/// A field over T frames stored as compressed rows: frame `t`'s correspondences are
/// entries `ptr[t]..ptr[t+1]` of `idx` (point index), `d` (metres) and `y` (canonical).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SparseField {
    /// Number of object points N.
    pub num_points: usize,
    /// Row offsets, T + 1 values, `ptr[0] = 0`, non-decreasing.
    pub ptr: Vec<usize>,
    /// Point indices (< N), increasing within a frame.
    pub idx: Vec<u32>,
    /// Signed distances, metres.
    pub d: Vec<f32>,
    /// Canonical hand points.
    pub y: Vec<Vec3>,
}

impl SparseField {
    /// The sparse form of `field`.
    pub fn from_field(field: &TochField) -> SparseField {
        let mut s = SparseField {
            num_points: field.num_points(),
            ptr: vec![0],
            ..SparseField::default()
        };
        for t in 0..field.num_frames() {
            for i in 0..field.num_points() {
                if field.c[t][i] {
                    s.idx.push(i as u32);
                    s.d.push(field.d[t][i]);
                    s.y.push(field.y[t][i]);
                }
            }
            s.ptr.push(s.idx.len());
        }
        s
    }

    /// Number of frames.
    pub fn num_frames(&self) -> usize {
        self.ptr.len().saturating_sub(1)
    }

    /// Frame `t`'s entries: point indices, distances, canonical points.
    pub fn frame(&self, t: usize) -> (&[u32], &[f32], &[Vec3]) {
        let (a, b) = (self.ptr[t], self.ptr[t + 1]);
        (&self.idx[a..b], &self.d[a..b], &self.y[a..b])
    }

    fn insert(&self, z: &mut Npz, prefix: &str) -> Result<()> {
        let fmt = |e: toch_formats::FormatError| FieldError::Mismatch(e.to_string());
        let ptr: Vec<i64> = self.ptr.iter().map(|&p| p as i64).collect();
        let idx: Vec<i32> = self.idx.iter().map(|&i| i as i32).collect();
        let y: Vec<f32> = self.y.iter().flat_map(|v| v.to_array()).collect();
        z.insert(
            format!("{prefix}_ptr"),
            Array::from_i64(&[ptr.len()], &ptr).map_err(fmt)?,
        );
        z.insert(
            format!("{prefix}_idx"),
            Array::from_i32(&[idx.len()], &idx).map_err(fmt)?,
        );
        z.insert(
            format!("{prefix}_d"),
            Array::from_f32(&[self.d.len()], &self.d).map_err(fmt)?,
        );
        z.insert(
            format!("{prefix}_y"),
            Array::from_f32(&[self.y.len(), 3], &y).map_err(fmt)?,
        );
        Ok(())
    }

    fn from_npz(z: &Npz, prefix: &str, num_points: usize, name: &str) -> Result<SparseField> {
        let invalid = |m: String| FieldError::Invalid {
            path: name.to_string(),
            message: m,
        };
        let get = |k: &str| {
            z.get(&format!("{prefix}_{k}"))
                .ok_or_else(|| invalid(format!("missing `{prefix}_{k}`")))
        };
        let ptr = get("ptr")?.to_i64().map_err(|e| invalid(e.to_string()))?;
        let idx = get("idx")?.to_i64().map_err(|e| invalid(e.to_string()))?;
        let d = get("d")?.to_f32().map_err(|e| invalid(e.to_string()))?;
        let y = get("y")?.to_f32().map_err(|e| invalid(e.to_string()))?;
        let nnz = idx.len();
        if ptr.first() != Some(&0)
            || ptr.last().copied() != Some(nnz as i64)
            || ptr.windows(2).any(|w| w[1] < w[0])
        {
            return Err(invalid(format!("`{prefix}_ptr` is not a valid row index")));
        }
        if d.len() != nnz || y.len() != 3 * nnz {
            return Err(invalid(format!("`{prefix}` arrays disagree in length")));
        }
        if idx.iter().any(|&i| i < 0 || i as usize >= num_points) {
            return Err(invalid(format!(
                "`{prefix}_idx` points past the {num_points} object points"
            )));
        }
        if d.iter().chain(&y).any(|v| !v.is_finite()) {
            return Err(invalid(format!(
                "`{prefix}` contains NaN or infinite values"
            )));
        }
        Ok(SparseField {
            num_points,
            ptr: ptr.iter().map(|&p| p as usize).collect(),
            idx: idx.iter().map(|&i| i as u32).collect(),
            d,
            y: y.chunks_exact(3)
                .map(|c| Vec3::new(c[0], c[1], c[2]))
                .collect(),
        })
    }
}

/// One clip's fields: clean, and noisy variants from independent noise draws.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldShard {
    /// Object name (its point set is `objects/<object>.npz` in the dataset).
    pub object: String,
    /// The sequence file the clip came from.
    pub sequence: String,
    /// First frame of the clip in that sequence.
    pub first_frame: usize,
    /// A left hand mirrored into the right-hand frame: use the object points with x → −x.
    pub mirrored: bool,
    /// Field of the ground-truth hand.
    pub clean: SparseField,
    /// Fields of perturbed hands (same frames).
    pub noisy: Vec<SparseField>,
    /// Start frames of the training windows.
    pub windows: Vec<usize>,
    /// Window length, frames.
    pub window: usize,
}

impl FieldShard {
    /// Number of frames.
    pub fn num_frames(&self) -> usize {
        self.clean.num_frames()
    }

    /// The archive form.
    pub fn to_npz(&self) -> Result<Npz> {
        let fmt = |e: toch_formats::FormatError| FieldError::Mismatch(e.to_string());
        let mut z = Npz::new();
        z.insert("format", Array::from_text(DATASET_FORMAT));
        z.insert("object", Array::from_text(&self.object));
        z.insert("sequence", Array::from_text(&self.sequence));
        z.insert(
            "first_frame",
            Array::from_i64(&[], &[self.first_frame as i64]).map_err(fmt)?,
        );
        z.insert(
            "mirrored",
            Array::from_u8(&[], &[self.mirrored as u8]).map_err(fmt)?,
        );
        z.insert(
            "num_points",
            Array::from_i64(&[], &[self.clean.num_points as i64]).map_err(fmt)?,
        );
        z.insert(
            "window",
            Array::from_i64(&[], &[self.window as i64]).map_err(fmt)?,
        );
        let w: Vec<i64> = self.windows.iter().map(|&s| s as i64).collect();
        z.insert("windows", Array::from_i64(&[w.len()], &w).map_err(fmt)?);
        z.insert(
            "noisy_variants",
            Array::from_i64(&[], &[self.noisy.len() as i64]).map_err(fmt)?,
        );
        self.clean.insert(&mut z, "clean")?;
        for (k, n) in self.noisy.iter().enumerate() {
            n.insert(&mut z, &format!("noisy{k}"))?;
        }
        Ok(z)
    }

    /// Writes the shard atomically.
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        write_npz(&self.to_npz()?, path.as_ref())
    }

    /// Reads and validates a shard.
    pub fn read(path: impl AsRef<Path>) -> Result<FieldShard> {
        let (z, name) = read_npz(path.as_ref(), None)?;
        FieldShard::from_npz(&z, &name)
    }

    /// Parses and validates an archive (`name` is used in errors).
    pub fn from_npz(z: &Npz, name: &str) -> Result<FieldShard> {
        let invalid = |m: String| FieldError::Invalid {
            path: name.to_string(),
            message: m,
        };
        let text = |k: &str| -> Result<String> {
            z.get(k)
                .ok_or_else(|| invalid(format!("missing `{k}`")))?
                .to_text()
                .map_err(|e| invalid(format!("`{k}`: {e}")))
        };
        let int = |k: &str| -> Result<i64> {
            z.get(k)
                .ok_or_else(|| invalid(format!("missing `{k}`")))?
                .to_i64()
                .map_err(|e| invalid(format!("`{k}`: {e}")))?
                .first()
                .copied()
                .ok_or_else(|| invalid(format!("`{k}` is empty")))
        };
        let format = text("format")?;
        if format != DATASET_FORMAT {
            return Err(invalid(format!(
                "format `{format}`, this build reads `{DATASET_FORMAT}`"
            )));
        }
        let n = int("num_points")?;
        let window = int("window")?;
        let variants = int("noisy_variants")?;
        let first_frame = int("first_frame")?;
        if n <= 0 || window <= 0 || !(0..=1024).contains(&variants) || first_frame < 0 {
            return Err(invalid(
                "bad sizes (num_points, window, noisy_variants, first_frame)".into(),
            ));
        }
        let n = n as usize;
        let clean = SparseField::from_npz(z, "clean", n, name)?;
        let noisy = (0..variants as usize)
            .map(|k| SparseField::from_npz(z, &format!("noisy{k}"), n, name))
            .collect::<Result<Vec<_>>>()?;
        if noisy.iter().any(|f| f.num_frames() != clean.num_frames()) {
            return Err(invalid("noisy and clean fields differ in length".into()));
        }
        let windows = z
            .get("windows")
            .ok_or_else(|| invalid("missing `windows`".into()))?
            .to_i64()
            .map_err(|e| invalid(e.to_string()))?;
        let t = clean.num_frames() as i64;
        if windows.iter().any(|&s| s < 0 || s + window > t) {
            return Err(invalid(format!("a window runs past the clip's {t} frames")));
        }
        Ok(FieldShard {
            object: text("object")?,
            sequence: text("sequence")?,
            first_frame: first_frame as usize,
            mirrored: int("mirrored")? != 0,
            clean,
            noisy,
            windows: windows.iter().map(|&s| s as usize).collect(),
            window: window as usize,
        })
    }
}

/// Window start frames for a clip of `frames` frames: every `stride` frames, plus a last
/// window flush with the end so no frame is left out (the official script dropped tails).
/// Clips shorter than `window` get none.
pub fn window_starts(frames: usize, window: usize, stride: usize) -> Vec<usize> {
    if window == 0 || frames < window {
        return Vec::new();
    }
    let stride = stride.max(1);
    let mut s: Vec<usize> = (0..=frames - window).step_by(stride).collect();
    if s.last() != Some(&(frames - window)) {
        s.push(frames - window);
    }
    s
}

impl ObjectPoints {
    /// The archive form: `points` and `normals`, (N, 3) f4.
    pub fn to_npz(&self) -> Result<Npz> {
        let fmt = |e: toch_formats::FormatError| FieldError::Mismatch(e.to_string());
        let flat = |v: &[Vec3]| v.iter().flat_map(|x| x.to_array()).collect::<Vec<f32>>();
        let mut z = Npz::new();
        let n = self.points.len();
        z.insert(
            "points",
            Array::from_f32(&[n, 3], &flat(&self.points)).map_err(fmt)?,
        );
        z.insert(
            "normals",
            Array::from_f32(&[n, 3], &flat(&self.normals)).map_err(fmt)?,
        );
        Ok(z)
    }

    /// Writes the point set atomically.
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        write_npz(&self.to_npz()?, path.as_ref())
    }

    /// Reads and validates a point set.
    pub fn read(path: impl AsRef<Path>) -> Result<ObjectPoints> {
        let (z, name) = read_npz(path.as_ref(), None)?;
        let invalid = |m: String| FieldError::Invalid {
            path: name.clone(),
            message: m,
        };
        let v3 = |k: &str| -> Result<Vec<Vec3>> {
            let a = z.get(k).ok_or_else(|| invalid(format!("missing `{k}`")))?;
            if a.shape.len() != 2 || a.shape[1] != 3 {
                return Err(invalid(format!(
                    "`{k}` has shape {:?}, expected (N, 3)",
                    a.shape
                )));
            }
            let v = a.to_f32().map_err(|e| invalid(e.to_string()))?;
            Ok(v.chunks_exact(3)
                .map(|c| Vec3::new(c[0], c[1], c[2]))
                .collect())
        };
        let p = ObjectPoints {
            points: v3("points")?,
            normals: v3("normals")?,
        };
        p.validate().map_err(|e| invalid(e.to_string()))?;
        Ok(p)
    }
}

/// One object of a dataset.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ManifestObject {
    /// Object name (mesh file stem).
    pub name: String,
    /// `train`, `val` or `test`.
    pub split: String,
    /// The point set, relative to the dataset folder.
    pub points_file: String,
    /// The mesh it was sampled from, as given to the builder.
    pub mesh: String,
}

/// One shard of a dataset.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ManifestShard {
    /// Shard file, relative to the dataset folder.
    pub file: String,
    /// Object name.
    pub object: String,
    /// Split.
    pub split: String,
    /// Frames in the clip.
    pub frames: usize,
    /// Training windows in the clip.
    pub windows: usize,
    /// A mirrored left hand.
    pub mirrored: bool,
}

/// Counts of one split.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct SplitCounts {
    /// Clips.
    pub clips: usize,
    /// Frames.
    pub frames: usize,
    /// Windows.
    pub windows: usize,
}

/// `manifest.json` of a dataset folder: what was built, from what, and how.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Manifest {
    /// [`DATASET_FORMAT`].
    pub format: String,
    /// Where the sequences came from (generator version, or the GRAB importer's).
    pub source: String,
    /// Hand model names (right, left).
    pub hand_models: Vec<String>,
    /// Canonical space of `y`: scale (1/m) and centre (m).
    pub canonical_scale: f64,
    /// Canonical centre, metres.
    pub canonical_centre: [f64; 3],
    /// Points per object.
    pub num_points: usize,
    /// Window length and stride, frames.
    pub window: usize,
    /// Window stride, frames.
    pub stride: usize,
    /// Field cut-off, metres.
    pub cutoff_m: f32,
    /// Noisy variants per clip.
    pub noisy_variants: usize,
    /// The noise settings, as the builder recorded them.
    pub noise: serde_json::Value,
    /// Which hand the noisy fields were computed from: `input` (the perturbed hand) or
    /// the builder's prefit (e.g. `temporal-fit`). Older manifests: `input`.
    #[serde(default = "input_hand_default")]
    pub input_hand: String,
    /// What the builder's prefit did, as it recorded it (`null` without a prefit, and in
    /// older manifests).
    #[serde(default)]
    pub prefit: serde_json::Value,
    /// Seed of point sampling and noise.
    pub seed: u64,
    /// Objects with their splits.
    pub objects: Vec<ManifestObject>,
    /// Shards.
    pub shards: Vec<ManifestShard>,
    /// Counts per split.
    pub counts: std::collections::BTreeMap<String, SplitCounts>,
}

fn input_hand_default() -> String {
    "input".into()
}

impl Manifest {
    /// Reads `dir/manifest.json`.
    pub fn read(dir: impl AsRef<Path>) -> Result<Manifest> {
        let path = dir.as_ref().join("manifest.json");
        let name = path.display().to_string();
        let text = std::fs::read_to_string(&path).map_err(|e| FieldError::Invalid {
            path: name.clone(),
            message: if e.kind() == std::io::ErrorKind::NotFound {
                format!(
                    "{}: not a dataset folder (one holds manifest.json, objects/ and \
                     shards/<split>/; `toch-cli dataset build` makes one)",
                    dir.as_ref().display()
                )
            } else {
                e.to_string()
            },
        })?;
        let m: Manifest = serde_json::from_str(&text).map_err(|e| FieldError::Invalid {
            path: name.clone(),
            message: e.to_string(),
        })?;
        if m.format != DATASET_FORMAT {
            return Err(FieldError::Invalid {
                path: name,
                message: format!("format `{}`, this build reads `{DATASET_FORMAT}`", m.format),
            });
        }
        Ok(m)
    }

    /// Writes `dir/manifest.json` atomically.
    pub fn write(&self, dir: impl AsRef<Path>) -> Result<()> {
        let path = dir.as_ref().join("manifest.json");
        let text =
            serde_json::to_string_pretty(self).map_err(|e| FieldError::Mismatch(e.to_string()))?;
        toch_formats::write_atomic(&path, text.as_bytes()).map_err(|e| FieldError::Invalid {
            path: path.display().to_string(),
            message: e.to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_cover_every_frame() {
        assert_eq!(window_starts(29, 30, 15), Vec::<usize>::new());
        assert_eq!(window_starts(30, 30, 15), vec![0]);
        assert_eq!(window_starts(50, 30, 15), vec![0, 15, 20]);
        assert_eq!(window_starts(60, 30, 15), vec![0, 15, 30]);
    }

    #[test]
    fn shards_round_trip_and_reject_corruption() {
        let f = SparseField {
            num_points: 4,
            ptr: vec![0, 2, 2, 3],
            idx: vec![0, 3, 1],
            d: vec![0.01, -0.002, 0.05],
            y: vec![Vec3::X, Vec3::Y, Vec3::Z],
        };
        let s = FieldShard {
            object: "cube".into(),
            sequence: "cube_0.npz".into(),
            first_frame: 5,
            mirrored: true,
            clean: f.clone(),
            noisy: vec![f.clone(), f],
            windows: vec![0],
            window: 3,
        };
        let z = s.to_npz().unwrap();
        let back =
            FieldShard::from_npz(&Npz::from_bytes(&z.to_bytes().unwrap()).unwrap(), "x").unwrap();
        assert_eq!(back, s);
        assert_eq!(back.clean.frame(0).0, &[0, 3]);
        let mut bad = z.clone();
        bad.insert("clean_idx", Array::from_i32(&[3], &[0, 9, 1]).unwrap());
        let e = FieldShard::from_npz(&bad, "x.npz").unwrap_err().to_string();
        assert!(e.contains("x.npz") && e.contains("clean_idx"), "{e}");
        let mut bad = z;
        bad.insert("windows", Array::from_i64(&[1], &[1]).unwrap());
        assert!(FieldShard::from_npz(&bad, "x").is_err());
    }
}
