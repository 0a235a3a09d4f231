//! Training windows from dataset shards: point subsets, augmentation, and batches.
//!
//! Per window (official `GRAB_Dataset.__getitem__`, with the noise fix): draw disjoint
//! encoder and query point subsets (the same for all frames); centre the object points on
//! their mean and divide by their bounding radius (TOCH divides by the radius of its
//! centred object); a random rotation with rotvec ~ N(0, I₃) applied to points and
//! normals (TOCH fields are invariant to it); time reversal with p = 0.5; and the noisy
//! input from a different pre-drawn noise variant each epoch (the official code reused
//! one fixed noisy copy for every epoch).

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use glam::{Mat3, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use toch_field::{FieldShard, Manifest, ObjectPoints, SparseField};

use crate::config::NetConfig;
use crate::config::query_channel::{FIELD, FIELD_D, FIELD_Y, NEIGHBOURS, POSITION};
use crate::error::{NetError, Result};
use crate::neighbours::{NeighbourTable, neighbour_field};

/// Object points normalised for the network: centred on their mean, divided by their
/// bounding radius.
#[derive(Debug, Clone)]
pub struct NormalisedPoints {
    /// Normalised positions.
    pub points: Vec<Vec3>,
    /// Unit normals.
    pub normals: Vec<Vec3>,
}

impl NormalisedPoints {
    /// Normalises `points` (metres) with their own centre and radius.
    pub fn new(points: &[Vec3], normals: &[Vec3]) -> NormalisedPoints {
        let n = points.len().max(1) as f32;
        let centre = points.iter().copied().sum::<Vec3>() / n;
        let radius = points
            .iter()
            .map(|p| (*p - centre).length())
            .fold(0.0f32, f32::max)
            .max(1e-6);
        NormalisedPoints {
            points: points.iter().map(|p| (*p - centre) / radius).collect(),
            normals: normals.to_vec(),
        }
    }
}

/// The windows of one split of a dataset, in memory.
#[derive(Debug)]
pub struct FieldDataset {
    /// The dataset's manifest.
    pub manifest: Manifest,
    objects: HashMap<(String, bool), NormalisedPoints>,
    shards: Vec<FieldShard>,
    windows: Vec<(usize, usize)>,
    /// Neighbour tables by object, mirroring and k, built when a batch first needs one
    /// ([`NetConfig::neighbours`]).
    neighbours: Mutex<HashMap<(String, bool, usize), Arc<NeighbourTable>>>,
}

/// A batch ready for the model, as flat row-major arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// Windows B, frames T, encoder points Ne, query points Nq.
    pub dims: (usize, usize, usize, usize),
    /// `(B, T, Ne, 11)`: x, c, y, d (metres), n.
    pub input: Vec<f32>,
    /// `(B, T, Nq, Q)`: x, n (Q = 6), then the noisy field's c, y, d (metres) there
    /// (Q = 11, [`NetConfig::query_field`]).
    pub query: Vec<f32>,
    /// Q, channels per query point.
    pub query_dim: usize,
    /// `(B, T, Nq)` ground-truth correspondence flags.
    pub c: Vec<f32>,
    /// `(B, T, Nq, 3)` ground-truth canonical points.
    pub y: Vec<f32>,
    /// `(B, T, Nq)` ground-truth distances, metres.
    pub d: Vec<f32>,
    /// `(B, T, Nq)` per-frame softmax weights of the distance loss (0 where c = 0).
    pub w: Vec<f32>,
}

/// How a window is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sampling {
    /// Random rotation and time reversal.
    pub augment: bool,
    /// Epoch (selects the noise variant and the random stream).
    pub epoch: usize,
    /// Seed of the run.
    pub seed: u64,
}

fn mix(a: u64, b: u64, c: u64) -> u64 {
    let mut z = a ^ b.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ c.wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl FieldDataset {
    /// Loads every shard of `split` (`train`, `val`, `test`) of the dataset in `dir`.
    pub fn open(dir: impl AsRef<Path>, split: &str) -> Result<FieldDataset> {
        let dir = dir.as_ref();
        let manifest = Manifest::read(dir)?;
        let entries: Vec<_> = manifest
            .shards
            .iter()
            .filter(|s| s.split == split)
            .collect();
        if entries.is_empty() {
            return Err(NetError::Data(format!(
                "{}: no `{split}` shards in the manifest",
                dir.display()
            )));
        }
        let shards: Vec<FieldShard> = entries
            .par_iter()
            .map(|e| FieldShard::read(dir.join(&e.file)).map_err(NetError::from))
            .collect::<Result<_>>()?;
        let mut objects = HashMap::new();
        for s in &shards {
            let key = (s.object.clone(), s.mirrored);
            if objects.contains_key(&key) {
                continue;
            }
            let entry = manifest
                .objects
                .iter()
                .find(|o| o.name == s.object)
                .ok_or_else(|| {
                    NetError::Data(format!(
                        "shard of `{}`: object not in the manifest",
                        s.object
                    ))
                })?;
            let p = ObjectPoints::read(dir.join(&entry.points_file))?;
            let p = if s.mirrored { p.mirrored() } else { p };
            if p.points.len() != s.clean.num_points {
                return Err(NetError::Data(format!(
                    "`{}`: {} points in the point set, {} in its shards",
                    s.object,
                    p.points.len(),
                    s.clean.num_points
                )));
            }
            objects.insert(key, NormalisedPoints::new(&p.points, &p.normals));
        }
        let windows = shards
            .iter()
            .enumerate()
            .flat_map(|(k, s)| s.windows.iter().map(move |&w| (k, w)))
            .collect();
        Ok(FieldDataset {
            manifest,
            objects,
            shards,
            windows,
            neighbours: Mutex::new(HashMap::new()),
        })
    }

    fn neighbour_table(&self, object: &str, mirrored: bool, k: usize) -> Arc<NeighbourTable> {
        let key = (object.to_string(), mirrored, k);
        let mut tables = self.neighbours.lock().unwrap_or_else(|e| e.into_inner());
        tables
            .entry(key)
            .or_insert_with(|| {
                Arc::new(NeighbourTable::new(
                    &self.objects[&(object.to_string(), mirrored)].points,
                    k,
                ))
            })
            .clone()
    }

    /// Number of windows.
    pub fn num_windows(&self) -> usize {
        self.windows.len()
    }

    /// Total frames over all clips.
    pub fn num_frames(&self) -> usize {
        self.shards.iter().map(FieldShard::num_frames).sum()
    }

    /// Assembles windows `ids` into a batch for `config`.
    pub fn batch(&self, ids: &[usize], config: &NetConfig, sampling: Sampling) -> Result<Batch> {
        let (ne, nq, t) = (config.input_points, config.query_points, config.window);
        let b = ids.len();
        let qd = config.query_dim();
        let mut out = Batch {
            dims: (b, t, ne, nq),
            input: vec![0.0; b * t * ne * 11],
            query: vec![0.0; b * t * nq * qd],
            query_dim: qd,
            c: vec![0.0; b * t * nq],
            y: vec![0.0; b * t * nq * 3],
            d: vec![0.0; b * t * nq],
            w: vec![0.0; b * t * nq],
        };
        for (bi, &id) in ids.iter().enumerate() {
            let &(si, start) = self
                .windows
                .get(id)
                .ok_or_else(|| NetError::Data(format!("window {id} out of range")))?;
            let shard = &self.shards[si];
            if shard.window != t {
                return Err(NetError::Data(format!(
                    "the dataset's windows are {} frames, the model's {t}",
                    shard.window
                )));
            }
            if shard.noisy.is_empty() {
                return Err(NetError::Data("the dataset has no noisy variants".into()));
            }
            let obj = &self.objects[&(shard.object.clone(), shard.mirrored)];
            let n = obj.points.len();
            if ne + nq > n {
                return Err(NetError::Data(format!(
                    "{} + {} points asked per window, the dataset has {n}",
                    ne, nq
                )));
            }
            let mut rng =
                ChaCha8Rng::seed_from_u64(mix(sampling.seed, sampling.epoch as u64, id as u64));
            // Disjoint subsets: a partial Fisher–Yates shuffle.
            let mut perm: Vec<u32> = (0..n as u32).collect();
            for k in 0..ne + nq {
                let j = rng.random_range(k..n);
                perm.swap(k, j);
            }
            let (rot, reverse) = if sampling.augment {
                let v = Vec3::new(
                    StandardNormal.sample(&mut rng),
                    StandardNormal.sample(&mut rng),
                    StandardNormal.sample(&mut rng),
                );
                let angle = v.length();
                let r = if angle > 1e-9 {
                    Mat3::from_axis_angle(v / angle, angle)
                } else {
                    Mat3::IDENTITY
                };
                (r, rng.random_bool(0.5))
            } else {
                (Mat3::IDENTITY, false)
            };
            let variant =
                (sampling.epoch + mix(sampling.seed, 1, id as u64) as usize) % shard.noisy.len();
            let noisy = &shard.noisy[variant];
            let clean = &shard.clean;
            let table = config
                .reads_neighbours()
                .then(|| self.neighbour_table(&shard.object, shard.mirrored, config.neighbours));
            let mut dense = DenseFrame::new(if table.is_some() { n } else { 0 });
            // slot[i] = position of point i in the encoder (≥ 0) or query (< 0) subset.
            let mut slot = vec![i32::MIN; n];
            for (k, &p) in perm[..ne].iter().enumerate() {
                slot[p as usize] = k as i32;
            }
            for (k, &p) in perm[ne..ne + nq].iter().enumerate() {
                slot[p as usize] = -(k as i32) - 1;
            }
            for ft in 0..t {
                let frame = if reverse {
                    start + t - 1 - ft
                } else {
                    start + ft
                };
                let base_in = ((bi * t + ft) * ne) * 11;
                let base_q = (bi * t + ft) * nq;
                for (k, &p) in perm[..ne].iter().enumerate() {
                    let x = rot * obj.points[p as usize];
                    let nn = rot * obj.normals[p as usize];
                    let o = base_in + k * 11;
                    out.input[o..o + 3].copy_from_slice(&x.to_array());
                    out.input[o + 8..o + 11].copy_from_slice(&nn.to_array());
                }
                for (k, &p) in perm[ne..ne + nq].iter().enumerate() {
                    let x = rot * obj.points[p as usize];
                    let nn = rot * obj.normals[p as usize];
                    let o = (base_q + k) * qd;
                    out.query[o + POSITION..o + POSITION + 3].copy_from_slice(&x.to_array());
                    out.query[o + POSITION + 3..o + FIELD].copy_from_slice(&nn.to_array());
                }
                if config.query_field {
                    fill_query_field(noisy, frame, &slot, base_q, qd, &mut out.query);
                }
                if let Some(table) = &table {
                    dense.set(noisy, frame);
                    for (k, &p) in perm[ne..ne + nq].iter().enumerate() {
                        let o = (base_q + k) * qd + NEIGHBOURS;
                        out.query[o..o + 5].copy_from_slice(&neighbour_field(
                            table.of(p as usize),
                            &dense.c,
                            &dense.y,
                            &dense.d,
                        ));
                    }
                }
                fill_input(
                    noisy,
                    frame,
                    &slot,
                    &mut out.input[base_in..base_in + ne * 11],
                );
                fill_targets(clean, frame, &slot, base_q, &mut out);
            }
        }
        Ok(out)
    }
}

fn fill_input(field: &SparseField, frame: usize, slot: &[i32], input: &mut [f32]) {
    let (idx, d, y) = field.frame(frame);
    for ((&i, &dv), yv) in idx.iter().zip(d).zip(y) {
        let s = slot[i as usize];
        if s >= 0 {
            let o = s as usize * 11;
            input[o + 3] = 1.0;
            input[o + 4..o + 7].copy_from_slice(&yv.to_array());
            input[o + 7] = dv;
        }
    }
}

/// One frame of a sparse field at every point.
struct DenseFrame {
    c: Vec<bool>,
    y: Vec<Vec3>,
    d: Vec<f32>,
}

impl DenseFrame {
    fn new(n: usize) -> DenseFrame {
        DenseFrame {
            c: vec![false; n],
            y: vec![Vec3::ZERO; n],
            d: vec![0.0; n],
        }
    }

    fn set(&mut self, field: &SparseField, frame: usize) {
        self.c.fill(false);
        let (idx, d, y) = field.frame(frame);
        for ((&i, &dv), yv) in idx.iter().zip(d).zip(y) {
            let i = i as usize;
            self.c[i] = true;
            self.y[i] = *yv;
            self.d[i] = dv;
        }
    }
}

/// The noisy field at the query points (`qd` channels each): channels 6..11, `c, y, d`.
fn fill_query_field(
    field: &SparseField,
    frame: usize,
    slot: &[i32],
    base_q: usize,
    qd: usize,
    query: &mut [f32],
) {
    let (idx, d, y) = field.frame(frame);
    for ((&i, &dv), yv) in idx.iter().zip(d).zip(y) {
        let s = slot[i as usize];
        if s < 0 && s != i32::MIN {
            let o = (base_q + (-(s + 1)) as usize) * qd;
            query[o + FIELD] = 1.0;
            query[o + FIELD_Y..o + FIELD_D].copy_from_slice(&yv.to_array());
            query[o + FIELD_D] = dv;
        }
    }
}

fn fill_targets(field: &SparseField, frame: usize, slot: &[i32], base_q: usize, out: &mut Batch) {
    let (idx, d, y) = field.frame(frame);
    let mut total = 0.0f32;
    let mut count = 0usize;
    for ((&i, &dv), yv) in idx.iter().zip(d).zip(y) {
        let s = slot[i as usize];
        if s < 0 && s != i32::MIN {
            let q = base_q + (-(s + 1)) as usize;
            out.c[q] = 1.0;
            out.d[q] = dv;
            out.y[q * 3..q * 3 + 3].copy_from_slice(&yv.to_array());
            let e = (-(10.0 * dv).abs()).exp();
            out.w[q] = e;
            total += e;
            count += 1;
        }
    }
    if count > 0 {
        let nq = out.dims.3;
        let scale = count as f32 / total;
        for w in &mut out.w[base_q..base_q + nq] {
            *w *= scale;
        }
    }
}
