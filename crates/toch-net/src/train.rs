//! Training: the official loss, Adam with L2 weight decay, cosine annealing with warm
//! restarts, per-epoch validation, best and last checkpoints, and resumption.

use std::path::Path;
use std::time::Instant;

use candle_core::{D, Device, Tensor, Var};
use glam::Vec3;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{Checkpoint, CheckpointMeta};
use crate::config::query_channel;
use crate::data::{Batch, FieldDataset, Sampling};
use crate::error::{NetError, Result};
use crate::model::Prediction;

/// Settings of a run (official defaults where they exist).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Epochs (official: 400 on GRAB).
    pub epochs: usize,
    /// Windows per batch (official: 32).
    pub batch_size: usize,
    /// Peak learning rate (official: 8e-4).
    pub lr: f64,
    /// Floor of the cosine schedule (official: 1e-4).
    pub lr_min: f64,
    /// Length of each cosine cycle, epochs (official: 50).
    pub restart_epochs: f64,
    /// L2 weight decay inside Adam (official: 1e-6; not AdamW's decoupled decay).
    pub weight_decay: f64,
    /// BCE positive weight on c (official: 6).
    pub pos_weight: f64,
    /// Weight of the y loss (official: 20).
    pub y_weight: f64,
    /// Weight of the d loss (official: 5).
    pub d_weight: f64,
    /// Weight, on every loss term, of the query points whose input c differs from the
    /// truth's: the contacts a residual denoiser ([`crate::NetConfig::query_field`]) must
    /// add or drop rather than copy. 1 is the official loss; configurations without the
    /// query field ignore it (their queries carry no input c). Older runs: 1.
    #[serde(default = "one")]
    pub change_weight: f64,
    /// Weight of the confidence head's loss ([`crate::NetConfig::confidence_head`]): a BCE,
    /// over the points that are or would be correspondences (the truth's contacts and
    /// the points the contact head puts above 0.5), against the soft target
    /// `c·exp(−‖Δy‖²/τ_y² − Δd²/τ_d²)` of the prediction's own (detached) errors.
    /// Configurations without the head ignore it. Older runs: 1.
    #[serde(default = "one")]
    pub confidence_weight: f64,
    /// τ_y of the confidence target, canonical units (0.05 ≈ 10 mm at TOCH's scale of
    /// 5.18 per metre).
    #[serde(default = "confidence_tolerance_y")]
    pub confidence_tolerance_y: f64,
    /// τ_d of the confidence target, metres.
    #[serde(default = "confidence_tolerance_d_m")]
    pub confidence_tolerance_d_m: f64,
    /// Train the confidence head alone, every other weight frozen at its warm start: the
    /// denoised field stays the warm start's, and only its weighting is learned.
    #[serde(default)]
    pub train_only_confidence: bool,
    /// Weight of the anchor classification's cross-entropy ([`crate::NetConfig::y_anchors`]),
    /// over the truth's contacts: the target is the anchor nearest the true y.
    /// Configurations without anchors ignore it. Older runs: 1.
    #[serde(default = "one")]
    pub anchor_weight: f64,
    /// The loss covers only the query points where the input has a correspondence
    /// (needs [`crate::NetConfig::query_field`]): the model is trained to keep, drop and
    /// correct the input's correspondences, and nothing of it goes into generating
    /// contacts where the input has none. For models decoded with
    /// [`crate::InferOptions::corrections_only`]. Older runs: false.
    #[serde(default)]
    pub input_correspondences_only: bool,
    /// With [`TrainConfig::input_correspondences_only`], the contact flag's BCE still
    /// covers every query point; only the y and d terms are restricted to the input's
    /// correspondences. The encoder then still learns where the truth's contacts are,
    /// without the regeneration of y and d that a random start does not learn. Older
    /// runs: false.
    #[serde(default)]
    pub contact_loss_everywhere: bool,
    /// The contact flag's target where the input has a correspondence is a decision:
    /// keep it only if it is right, that is if the truth has a contact there and the
    /// input's y and d are within [`TrainConfig::keep_tolerance_y`] and
    /// [`TrainConfig::keep_tolerance_d_m`] of the truth's. Refine keeps or drops
    /// the input's correspondences by the flag, so the flag is trained on what makes one
    /// worth keeping, not on the truth's contact alone. Elsewhere, and in the y and d
    /// terms, the target is the truth's. Needs [`crate::NetConfig::query_field`]. Older
    /// runs: false.
    #[serde(default)]
    pub keep_target: bool,
    /// τ_y of [`TrainConfig::keep_target`], canonical units (the default 0.05 ≈ 10 mm at
    /// TOCH's scale of 5.18 per metre). Canonical units are the dataset's: a tolerance in
    /// millimetres on the hand is that times the manifest's canonical scale per metre
    /// (`toch-cli train --keep-tolerance-mm` converts it so).
    #[serde(default = "confidence_tolerance_y")]
    pub keep_tolerance_y: f64,
    /// τ_d of [`TrainConfig::keep_target`], metres.
    #[serde(default = "confidence_tolerance_d_m")]
    pub keep_tolerance_d_m: f64,
    /// Seed of sampling and augmentation.
    pub seed: u64,
    /// Cap on training windows per epoch (0: all).
    pub max_windows_per_epoch: usize,
    /// Random rotation and time reversal (on in the official training).
    pub augment: bool,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            epochs: 400,
            batch_size: 32,
            lr: 8e-4,
            lr_min: 1e-4,
            restart_epochs: 50.0,
            weight_decay: 1e-6,
            pos_weight: 6.0,
            y_weight: 20.0,
            d_weight: 5.0,
            change_weight: 1.0,
            confidence_weight: 1.0,
            confidence_tolerance_y: confidence_tolerance_y(),
            confidence_tolerance_d_m: confidence_tolerance_d_m(),
            train_only_confidence: false,
            anchor_weight: 1.0,
            input_correspondences_only: false,
            contact_loss_everywhere: false,
            keep_target: false,
            keep_tolerance_y: confidence_tolerance_y(),
            keep_tolerance_d_m: confidence_tolerance_d_m(),
            seed: 0,
            max_windows_per_epoch: 0,
            augment: true,
        }
    }
}

fn one() -> f64 {
    1.0
}

fn confidence_tolerance_y() -> f64 {
    0.05
}

fn confidence_tolerance_d_m() -> f64 {
    0.005
}

impl TrainConfig {
    /// Refuses the options that need a model reading the input field at its query
    /// points ([`crate::NetConfig::query_field`]) when the model does not.
    pub fn check_query_field(&self, model_reads_field: bool) -> Result<()> {
        let needs = if model_reads_field {
            return Ok(());
        } else if self.input_correspondences_only {
            "a loss over the input's correspondences alone"
        } else if self.keep_target {
            "a keep-or-drop target"
        } else {
            return Ok(());
        };
        Err(NetError::Invalid(format!(
            "{needs} needs a model that reads the input field at its query points (a \
             residual decoder)"
        )))
    }

    /// The learning rate at fractional epoch `e` (PyTorch's CosineAnnealingWarmRestarts
    /// stepped every iteration).
    pub fn lr_at(&self, e: f64) -> f64 {
        let t0 = self.restart_epochs.max(1e-9);
        let phase = (e % t0) / t0;
        self.lr_min + 0.5 * (self.lr - self.lr_min) * (1.0 + (std::f64::consts::PI * phase).cos())
    }
}

/// The loss and its parts.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LossParts {
    /// Total `L_c + w_y L_y + w_d L_d`.
    pub total: f64,
    /// BCE on c over all query points.
    pub c: f64,
    /// MSE on y over ground-truth contact points.
    pub y: f64,
    /// Weighted MSE on d (decimetres) over ground-truth contact points.
    pub d: f64,
    /// The confidence head's BCE (0 without the head). Older logs: 0.
    #[serde(default)]
    pub conf: f64,
    /// The anchor classification's cross-entropy (0 without anchors). Older logs: 0.
    #[serde(default)]
    pub anchor: f64,
}

impl LossParts {
    /// The parts times `w` added to these (for running sums).
    fn add_scaled(&mut self, p: &LossParts, w: f64) {
        self.total += p.total * w;
        self.c += p.c * w;
        self.y += p.y * w;
        self.d += p.d * w;
        self.conf += p.conf * w;
        self.anchor += p.anchor * w;
    }

    /// The parts divided by `n`.
    fn divided(&self, n: f64) -> LossParts {
        LossParts {
            total: self.total / n,
            c: self.c / n,
            y: self.y / n,
            d: self.d / n,
            conf: self.conf / n,
            anchor: self.anchor / n,
        }
    }
}

/// Batch targets as tensors.
#[derive(Debug, Clone)]
pub struct BatchTensors {
    /// `(B, T, Ne, 11)`.
    pub input: Tensor,
    /// `(B, T, Nq, Q)`, Q = [`crate::NetConfig::query_dim`].
    pub query: Tensor,
    /// `(B, T, Nq)`.
    pub c: Tensor,
    /// `(B, T, Nq, 3)`.
    pub y: Tensor,
    /// `(B, T, Nq)` metres.
    pub d: Tensor,
    /// `(B, T, Nq)`.
    pub w: Tensor,
}

impl Batch {
    /// Moves the batch onto `device`.
    pub fn to_tensors(&self, device: &Device) -> Result<BatchTensors> {
        let (b, t, ne, nq) = self.dims;
        Ok(BatchTensors {
            input: Tensor::from_slice(&self.input, (b, t, ne, 11), device)?,
            query: Tensor::from_slice(&self.query, (b, t, nq, self.query_dim), device)?,
            c: Tensor::from_slice(&self.c, (b, t, nq), device)?,
            y: Tensor::from_slice(&self.y, (b, t, nq, 3), device)?,
            d: Tensor::from_slice(&self.d, (b, t, nq), device)?,
            w: Tensor::from_slice(&self.w, (b, t, nq), device)?,
        })
    }
}

/// `softplus(x) = max(x, 0) + log(1 + e^{−|x|})`, stable for large |x|.
fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// The official loss: BCE with logits (positive weight) on c over all query points, plus
/// `w_y`·MSE on y and `w_d`·weighted MSE on d (decimetres) over ground-truth contacts.
/// With [`TrainConfig::change_weight`] ≠ 1 and the query field, each term is a mean
/// weighted per point by that weight where the input's c differs from the truth's. With
/// [`TrainConfig::input_correspondences_only`] every term covers only the query points
/// where the input has a correspondence.
pub fn loss(
    pred: &Prediction,
    t: &BatchTensors,
    config: &TrainConfig,
) -> Result<(Tensor, LossParts)> {
    let corrects_only = config.input_correspondences_only;
    let c = &t.c;
    let reads_field = t.query.dim(D::Minus1)? > query_channel::FIELD;
    config.check_query_field(reads_field)?;
    let c_in = if reads_field {
        Some(
            t.query
                .narrow(D::Minus1, query_channel::FIELD, 1)?
                .squeeze(D::Minus1)?,
        )
    } else {
        None
    };
    // Per-point weight: 1, or `change_weight` where c_in (query channel 6) ≠ c; times
    // c_in when only the input's correspondences count.
    let changed = match &c_in {
        Some(c_in) if config.change_weight != 1.0 => {
            Some((c - c_in)?.abs()?.affine(config.change_weight - 1.0, 1.0)?)
        }
        _ => None,
    };
    let restrict = c_in.clone().filter(|_| corrects_only);
    let weight = match (changed.clone(), restrict) {
        (Some(w), Some(s)) => Some((w * s)?),
        (w, s) => w.or(s),
    };
    // The contact flag's own weight: the same, or unrestricted when asked.
    let c_weight = if config.contact_loss_everywhere {
        changed
    } else {
        weight.clone()
    };
    // The flag's target: the truth's contact, or where the input has a correspondence
    // whether that one is right (`keep_target`).
    let c_flag = match (&c_in, config.keep_target) {
        (Some(c_in), true) => {
            let y_in = t.query.narrow(D::Minus1, query_channel::FIELD_Y, 3)?;
            let d_in = t
                .query
                .narrow(D::Minus1, query_channel::FIELD_D, 1)?
                .squeeze(D::Minus1)?;
            let ty = config.keep_tolerance_y;
            let y_ok = (y_in - &t.y)?.sqr()?.sum(D::Minus1)?.le(ty * ty)?;
            let d_ok = (d_in - &t.d)?.abs()?.le(config.keep_tolerance_d_m)?;
            let right = (y_ok.to_dtype(c.dtype())? * d_ok.to_dtype(c.dtype())?)?;
            // c · (c_in·right + 1 − c_in)
            (c * ((c_in * right)? + c_in.affine(-1.0, 1.0)?)?)?
        }
        _ => c.clone(),
    };
    // −[pw·c·log σ(x) + (1 − c)·log(1 − σ(x))] = pw·c·softplus(−x) + (1 − c)·softplus(x)
    let bce_points = ((&c_flag * config.pos_weight)? * softplus(&pred.c_logit.neg()?)?)?
        .add(&(c_flag.affine(-1.0, 1.0)? * softplus(&pred.c_logit)?)?)?;
    let bce = match &c_weight {
        Some(w) => {
            let total_w = w.sum_all()?.to_scalar::<f32>()? as f64;
            (bce_points * w)?
                .sum_all()?
                .affine(1.0 / total_w.max(1e-12), 0.0)?
        }
        None => bce_points.mean_all()?,
    };
    let contacts = match &weight {
        Some(w) => (c * w)?,
        None => c.clone(),
    };
    let m = (contacts.sum_all()?.to_scalar::<f32>()? as f64).max(1.0);
    let ly = (pred.y.broadcast_sub(&t.y)?.sqr()?.sum(D::Minus1)? * &contacts)?
        .sum_all()?
        .affine(1.0 / (3.0 * m), 0.0)?;
    let ld = ((pred.d_dm.broadcast_sub(&(&t.d * 10.0)?)?.sqr()? * &t.w)? * &contacts)?
        .sum_all()?
        .affine(1.0 / m, 0.0)?;
    let mut total = ((&bce + (&ly * config.y_weight)?)? + (&ld * config.d_weight)?)?;
    let mut conf = 0.0;
    if let Some(q) = &pred.conf_logit {
        let lq = confidence_loss(pred, q, t, config)?;
        conf = lq.to_scalar::<f32>()? as f64;
        total = (total + (lq * config.confidence_weight)?)?;
    }
    let mut anchor = 0.0;
    if let Some((logits, anchors)) = &pred.y_anchor_logit {
        let la = anchor_loss(logits, anchors, &t.y, &contacts, m)?;
        anchor = la.to_scalar::<f32>()? as f64;
        total = (total + (la * config.anchor_weight)?)?;
    }
    let parts = LossParts {
        total: total.to_scalar::<f32>()? as f64,
        c: bce.to_scalar::<f32>()? as f64,
        y: ly.to_scalar::<f32>()? as f64,
        d: ld.to_scalar::<f32>()? as f64,
        conf,
        anchor,
    };
    Ok((total, parts))
}

/// The anchor classification's cross-entropy: `−log softmax(l)_{k*}` with `k*` the anchor
/// nearest the true y, weighted per point by `contacts` and divided by `m`.
fn anchor_loss(
    logits: &Tensor,
    anchors: &Tensor,
    y: &Tensor,
    contacts: &Tensor,
    m: f64,
) -> Result<Tensor> {
    let k = anchors.dim(0)?;
    let dims = y.dims().to_vec(); // (B, T, N, 3)
    let flat_y = y.reshape(((), 3))?;
    let a = anchors.detach();
    // ‖y − a‖² = ‖y‖² − 2 y·a + ‖a‖²; the ‖y‖² term does not change the argmin.
    let score = (flat_y.matmul(&a.t()?)? * -2.0)?.broadcast_add(&a.sqr()?.sum(1)?.unsqueeze(0)?)?;
    let nearest = score.argmin_keepdim(1)?; // (P, 1) u32
    let logp = candle_nn::ops::log_softmax(&logits.reshape(((), k))?, 1)?;
    let picked = logp.gather(&nearest, 1)?.reshape(&dims[..3])?;
    Ok((picked.neg()? * contacts)?
        .sum_all()?
        .affine(1.0 / m, 0.0)?)
}

/// The confidence head's loss (see [`TrainConfig::confidence_weight`]): its target is
/// how right the prediction's own y and d are, so no gradient flows into them from it.
fn confidence_loss(
    pred: &Prediction,
    q: &Tensor,
    t: &BatchTensors,
    config: &TrainConfig,
) -> Result<Tensor> {
    let c = &t.c;
    let ty = config.confidence_tolerance_y;
    let td_dm = config.confidence_tolerance_d_m * 10.0;
    let ey = pred.y.detach().broadcast_sub(&t.y)?.sqr()?.sum(D::Minus1)?;
    let ed = (pred.d_dm.detach() - (&t.d * 10.0)?)?.sqr()?;
    let target =
        ((ey.affine(-1.0 / (ty * ty), 0.0)? + ed.affine(-1.0 / (td_dm * td_dm), 0.0)?)?.exp()?
            * c)?;
    // The points that are, or would be, correspondences.
    let candidate = pred.c_logit.detach().gt(0.0)?.to_dtype(c.dtype())?;
    let mask = c.maximum(&candidate)?;
    let bce = ((&target * softplus(&q.neg()?)?)? + (target.affine(-1.0, 1.0)? * softplus(q)?)?)?;
    let m = (mask.sum_all()?.to_scalar::<f32>()? as f64).max(1.0);
    Ok((bce * mask)?.sum_all()?.affine(1.0 / m, 0.0)?)
}

/// Adam with L2 weight decay added to the gradient (PyTorch `Adam(weight_decay=…)`).
#[derive(Debug)]
pub struct Adam {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: usize,
    weight_decay: f64,
}

impl Adam {
    /// Over `vars` (sorted by name for a deterministic order).
    pub fn new(mut vars: Vec<(String, Var)>, weight_decay: f64) -> Result<Adam> {
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars
            .iter()
            .map(|(_, v)| v.zeros_like())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Adam {
            vars,
            m,
            v,
            step: 0,
            weight_decay,
        })
    }

    /// One step at learning rate `lr` from the gradients of `loss`.
    pub fn backward_step(&mut self, loss: &Tensor, lr: f64) -> Result<()> {
        const B1: f64 = 0.9;
        const B2: f64 = 0.999;
        const EPS: f64 = 1e-8;
        let grads = loss.backward()?;
        self.step += 1;
        let bc1 = 1.0 - B1.powi(self.step as i32);
        let bc2 = 1.0 - B2.powi(self.step as i32);
        for (k, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            // Detached: an expression of a variable records its operation, so moments
            // computed from `var` would each hold the previous step's moments, and the
            // chain would grow by a few parameter-sized tensors per step (it did: a
            // training process grew by ~1 GB per epoch).
            let w = var.as_tensor().detach();
            let g = (g.detach() + (&w * self.weight_decay)?)?;
            self.m[k] = ((&self.m[k] * B1)? + (&g * (1.0 - B1))?)?.detach();
            self.v[k] = ((&self.v[k] * B2)? + (g.sqr()? * (1.0 - B2))?)?.detach();
            let update = ((&self.m[k] / bc1)? / ((&self.v[k] / bc2)?.sqrt()? + EPS)?)?;
            // Flushed: see `flush_subnormal` (subnormal weights made steps ~2× slower).
            var.set(&crate::checkpoint::flush_subnormal(&(w - (update * lr)?)?)?)?;
        }
        Ok(())
    }

    /// The moment estimates and step count, for resumable checkpoints.
    pub fn state(&self) -> (usize, Vec<(String, Tensor, Tensor)>) {
        (
            self.step,
            self.vars
                .iter()
                .zip(self.m.iter().zip(&self.v))
                .map(|((n, _), (m, v))| (n.clone(), m.clone(), v.clone()))
                .collect(),
        )
    }

    /// Restores moments saved by [`Adam::state`].
    pub fn restore(
        &mut self,
        step: usize,
        moments: &std::collections::HashMap<String, Tensor>,
    ) -> Result<()> {
        for (k, (name, _)) in self.vars.iter().enumerate() {
            let (m, v) = (
                moments.get(&format!("m.{name}")),
                moments.get(&format!("v.{name}")),
            );
            match (m, v) {
                (Some(m), Some(v)) if m.dims() == self.m[k].dims() => {
                    self.m[k] = m.clone();
                    self.v[k] = v.clone();
                }
                _ => return Err(NetError::Invalid(format!("optimiser state lacks `{name}`"))),
            }
        }
        self.step = step;
        Ok(())
    }
}

/// One epoch's record in the run log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochLog {
    /// Epoch (1-based).
    pub epoch: usize,
    /// Mean training loss.
    pub train: LossParts,
    /// Validation loss (no augmentation, fixed noise variant and points).
    pub val: Option<LossParts>,
    /// Learning rate at the end of the epoch.
    pub lr: f64,
    /// Training windows per second.
    pub windows_per_s: f64,
    /// Share of the epoch spent assembling batches (input pipeline).
    pub input_fraction: f64,
    /// Wall time of the epoch, seconds.
    pub seconds: f64,
}

/// The run log (`log.json` beside the checkpoints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunLog {
    /// Settings.
    pub config: TrainConfig,
    /// Epochs so far.
    pub epochs: Vec<EpochLog>,
    /// Best validation loss and its epoch.
    pub best: Option<(usize, f64)>,
}

/// Progress reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// Epoch (1-based).
    pub epoch: usize,
    /// Batch within the epoch.
    pub batch: usize,
    /// Batches per epoch.
    pub batches: usize,
    /// Running mean loss of the epoch.
    pub loss: f64,
    /// Windows per second so far this epoch.
    pub windows_per_s: f64,
}

/// Mean loss of `data` without augmentation (fixed points and noise variant).
pub fn evaluate(
    ck: &Checkpoint,
    data: &FieldDataset,
    config: &TrainConfig,
    device: &Device,
) -> Result<LossParts> {
    let ids: Vec<usize> = (0..data.num_windows()).collect();
    let mut sum = LossParts::default();
    let mut count = 0.0;
    for chunk in ids.chunks(config.batch_size.max(1)) {
        let batch = data.batch(
            chunk,
            &ck.meta.config,
            Sampling {
                augment: false,
                epoch: 0,
                seed: config.seed ^ 0xA5A5,
            },
        )?;
        let t = batch.to_tensors(device)?;
        let pred = ck.model.forward(&t.input, &t.query)?;
        let (_, p) = loss(&pred, &t, config)?;
        let w = chunk.len() as f64;
        sum.add_scaled(&p, w);
        count += w;
    }
    Ok(sum.divided(count.max(1.0)))
}

/// Name of the file that holds everything a resumed run needs (weights, Adam moments and
/// step, the run log and the checkpoint description). It is one file written atomically
/// after each epoch, so an interruption at any moment leaves either the previous epoch's
/// state or the new one, never a mixture.
pub const RESUME_FILE: &str = "resume.safetensors";

fn json_tensor(value: &impl Serialize) -> Result<Tensor> {
    let bytes = serde_json::to_vec(value).map_err(|e| NetError::Invalid(e.to_string()))?;
    let n = bytes.len();
    Ok(Tensor::from_vec(bytes, n, &Device::Cpu)?)
}

fn tensor_json<T: serde::de::DeserializeOwned>(t: Option<&Tensor>, what: &str) -> Result<T> {
    let t = t.ok_or_else(|| NetError::Invalid(format!("the resume state lacks `{what}`")))?;
    let bytes = t.to_vec1::<u8>()?;
    serde_json::from_slice(&bytes)
        .map_err(|e| NetError::Invalid(format!("the resume state's `{what}`: {e}")))
}

fn save_resume_state(ck: &Checkpoint, opt: &Adam, log: &RunLog, out: &Path) -> Result<()> {
    let (step, state) = opt.state();
    let mut map = std::collections::HashMap::new();
    for (name, m, v) in state {
        map.insert(format!("m.{name}"), m);
        map.insert(format!("v.{name}"), v);
    }
    for (name, var) in ck.named_vars()? {
        map.insert(format!("w.{name}"), var.as_tensor().clone());
    }
    map.insert(
        "step".to_string(),
        Tensor::new(&[step as i64], &Device::Cpu)?,
    );
    map.insert("log".to_string(), json_tensor(log)?);
    map.insert("meta".to_string(), json_tensor(&ck.meta)?);
    let path = out.join(RESUME_FILE);
    toch_formats::replace_file(&path, |tmp| {
        candle_core::safetensors::save(&map, tmp).map_err(|e| std::io::Error::other(e.to_string()))
    })
    .map_err(|e| match e {
        toch_formats::FormatError::Io { error, .. } => NetError::Io {
            path: path.display().to_string(),
            source: error,
        },
        other => NetError::Invalid(other.to_string()),
    })
}

/// Restores weights, optimiser and log from `out/resume.safetensors`; `None` when no epoch
/// has completed yet.
fn load_resume_state(
    ck: &mut Checkpoint,
    opt: &mut Adam,
    out: &Path,
    device: &Device,
) -> Result<Option<RunLog>> {
    let path = out.join(RESUME_FILE);
    if !path.is_file() {
        return Ok(None);
    }
    let path_name = path.display().to_string();
    let bad = crate::checkpoint::checkpoint_error(&path_name);
    let stored = candle_core::safetensors::load(&path, device).map_err(|e| bad(e.to_string()))?;
    let meta: CheckpointMeta = tensor_json(stored.get("meta"), "meta")?;
    if meta.config != ck.meta.config {
        return Err(bad(format!(
            "it was written by a `{}` run, this run is `{}`",
            meta.config.name, ck.meta.config.name
        )));
    }
    for (name, var) in ck.named_vars()? {
        let t = stored
            .get(&format!("w.{name}"))
            .ok_or_else(|| bad(format!("no weights `{name}`")))?;
        // A state saved before Adam flushed its weights may hold subnormals.
        let t = crate::checkpoint::flush_subnormal(t)?;
        var.set(&t).map_err(|e| bad(format!("`{name}`: {e}")))?;
    }
    let step = stored
        .get("step")
        .ok_or_else(|| bad("no `step`".into()))?
        .to_vec1::<i64>()?
        .first()
        .copied()
        .unwrap_or(0) as usize;
    opt.restore(step, &stored)?;
    let log: RunLog = tensor_json(stored.get("log"), "log")?;
    let now = std::mem::take(&mut ck.meta.training);
    ck.meta = with_resume_recorded(meta, now, log.epochs.len());
    Ok(Some(log))
}

/// The run's stored description with this invocation's training record (`now`) added to
/// its `training.resumed` list, so a checkpoint written after a resume says every way it
/// was run (a resume may lengthen the schedule), not only how the run began.
fn with_resume_recorded(
    mut meta: CheckpointMeta,
    now: serde_json::Value,
    after_epoch: usize,
) -> CheckpointMeta {
    use serde_json::{Value, json};
    let mut training = match std::mem::take(&mut meta.training) {
        Value::Object(m) => m,
        Value::Null => serde_json::Map::new(),
        other => [("original".to_string(), other)].into_iter().collect(),
    };
    let entry = json!({ "after_epoch": after_epoch, "training": now });
    match training.get_mut("resumed") {
        Some(Value::Array(list)) => list.push(entry),
        _ => {
            training.insert("resumed".into(), Value::Array(vec![entry]));
        }
    }
    meta.training = Value::Object(training);
    meta
}

/// Anchors for [`crate::NetConfig::y_anchors`]: a k-means (farthest-point start, 20
/// Lloyd steps) of the true y of the contacts in up to 200 windows of `train`, spread
/// evenly over it. Deterministic; canonical units.
pub fn y_anchors_from(train: &FieldDataset, config: &crate::NetConfig) -> Result<Vec<[f32; 3]>> {
    let k = config.y_anchors;
    let n = train.num_windows();
    let take = n.min(200);
    let ids: Vec<usize> = (0..take).map(|i| i * n / take.max(1)).collect();
    let mut ys: Vec<Vec3> = Vec::new();
    for chunk in ids.chunks(16) {
        let b = train.batch(
            chunk,
            config,
            Sampling {
                augment: false,
                epoch: 1,
                seed: 0,
            },
        )?;
        for (i, &c) in b.c.iter().enumerate() {
            if c > 0.5 {
                ys.push(Vec3::new(b.y[3 * i], b.y[3 * i + 1], b.y[3 * i + 2]));
            }
        }
    }
    // Every 1 in `stride`: at most 40,000 points for the k-means.
    let stride = ys.len().div_ceil(40_000).max(1);
    let ys: Vec<Vec3> = ys.into_iter().step_by(stride).collect();
    if ys.len() < k {
        return Err(NetError::Data(format!(
            "{} contacts in the training windows, fewer than the {k} y anchors",
            ys.len()
        )));
    }
    let mut centres = vec![ys[0]];
    let mut nearest: Vec<f32> = ys.iter().map(|y| y.distance_squared(ys[0])).collect();
    while centres.len() < k {
        let (far, _) = nearest
            .iter()
            .enumerate()
            .fold((0, -1.0f32), |b, (i, &d)| if d > b.1 { (i, d) } else { b });
        centres.push(ys[far]);
        for (d, y) in nearest.iter_mut().zip(&ys) {
            *d = d.min(y.distance_squared(ys[far]));
        }
    }
    for _ in 0..20 {
        let mut sum = vec![Vec3::ZERO; k];
        let mut count = vec![0usize; k];
        for y in &ys {
            let j = (0..k)
                .min_by(|&a, &b| {
                    y.distance_squared(centres[a])
                        .total_cmp(&y.distance_squared(centres[b]))
                })
                .unwrap_or(0);
            sum[j] += *y;
            count[j] += 1;
        }
        for j in 0..k {
            if count[j] > 0 {
                centres[j] = sum[j] / count[j] as f32;
            }
        }
    }
    Ok(centres.iter().map(|c| c.to_array()).collect())
}

// The run's inputs are all distinct things a caller chooses; a struct would only rename them.
#[allow(clippy::too_many_arguments)]
/// Trains `ck` on `train` (validating on `val`) writing into `out`: after every epoch the
/// resume state ([`RESUME_FILE`]), `last.*` (weights and description) and `log.json`, and
/// `best.*` whenever the validation loss improves; every file is replaced atomically. With
/// `resume`, continues after the last completed epoch (from the start when there is none),
/// and the result equals an uninterrupted run's.
pub fn train(
    ck: &mut Checkpoint,
    train: &FieldDataset,
    val: Option<&FieldDataset>,
    out: &Path,
    config: &TrainConfig,
    resume: bool,
    device: &Device,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunLog> {
    std::fs::create_dir_all(out).map_err(|e| NetError::Io {
        path: out.display().to_string(),
        source: e,
    })?;
    config.check_query_field(ck.meta.config.query_field)?;
    let mut named = ck.named_vars()?;
    if config.train_only_confidence {
        if !ck.meta.config.confidence_head {
            return Err(NetError::Invalid(format!(
                "training the confidence head alone needs a configuration with one \
                 (residual-confidence); `{}` has none",
                ck.meta.config.name
            )));
        }
        named.retain(|(k, _)| k.starts_with("dec_conf."));
    }
    let mut opt = Adam::new(named, config.weight_decay)?;
    let mut log = RunLog {
        config: config.clone(),
        epochs: Vec::new(),
        best: None,
    };
    let log_path = out.join("log.json");
    if resume && let Some(saved) = load_resume_state(ck, &mut opt, out, device)? {
        log = saved;
        log.config = config.clone();
    }
    let first_epoch = log.epochs.len() + 1;
    let mut ids: Vec<usize> = (0..train.num_windows()).collect();
    let per_epoch = if config.max_windows_per_epoch > 0 {
        config.max_windows_per_epoch.min(ids.len())
    } else {
        ids.len()
    };
    let batches = per_epoch.div_ceil(config.batch_size.max(1));
    for epoch in first_epoch..=config.epochs {
        let started = Instant::now();
        let mut input_time = 0.0;
        let mut rng = ChaCha8Rng::seed_from_u64(
            config.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
        );
        // The order depends on the epoch alone, so a resumed run sees the same batches.
        ids.sort_unstable();
        ids.shuffle(&mut rng);
        let mut sum = LossParts::default();
        let mut lr = config.lr;
        for (bi, chunk) in ids[..per_epoch]
            .chunks(config.batch_size.max(1))
            .enumerate()
        {
            let t0 = Instant::now();
            let batch = train.batch(
                chunk,
                &ck.meta.config,
                Sampling {
                    augment: config.augment,
                    epoch,
                    seed: config.seed,
                },
            )?;
            let t = batch.to_tensors(device)?;
            input_time += t0.elapsed().as_secs_f64();
            let pred = ck.model.forward(&t.input, &t.query)?;
            let (total, parts) = loss(&pred, &t, config)?;
            if !parts.total.is_finite() {
                return Err(NetError::Invalid(format!(
                    "the loss became {} at epoch {epoch}, batch {bi}",
                    parts.total
                )));
            }
            lr = config.lr_at((epoch - 1) as f64 + bi as f64 / batches as f64);
            opt.backward_step(&total, lr)?;
            sum.add_scaled(&parts, 1.0);
            let k = (bi + 1) as f64;
            progress(Progress {
                epoch,
                batch: bi + 1,
                batches,
                loss: sum.total / k,
                windows_per_s: ((bi + 1) * config.batch_size) as f64
                    / started.elapsed().as_secs_f64().max(1e-9),
            });
        }
        let train_parts = sum.divided(batches.max(1) as f64);
        let val_parts = match val {
            Some(v) => Some(evaluate(ck, v, config, device)?),
            None => None,
        };
        let seconds = started.elapsed().as_secs_f64();
        log.epochs.push(EpochLog {
            epoch,
            train: train_parts,
            val: val_parts,
            lr,
            windows_per_s: per_epoch as f64 / seconds.max(1e-9),
            input_fraction: input_time / seconds.max(1e-9),
            seconds,
        });
        let score = val_parts.map_or(train_parts.total, |v| v.total);
        ck.meta.metrics = serde_json::json!({
            "epoch": epoch,
            "train_loss": train_parts,
            "val_loss": val_parts,
        });
        if log.best.is_none_or(|(_, b)| score < b) {
            log.best = Some((epoch, score));
            ck.save(&out.join("best"))?;
        }
        save_resume_state(ck, &opt, &log, out)?;
        ck.save(&out.join("last"))?;
        let text =
            serde_json::to_string_pretty(&log).map_err(|e| NetError::Invalid(e.to_string()))?;
        toch_formats::write_atomic(&log_path, text.as_bytes())
            .map_err(|e| NetError::Invalid(e.to_string()))?;
    }
    Ok(log)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    /// Two query points, both true contacts at y = 0, d = 0; the input has a
    /// correspondence at the first only (query channels: x (3), n (3), c_in, y_in (3),
    /// d_in).
    fn two_contacts_one_in_the_input(dev: &Device) -> BatchTensors {
        let mut query = vec![0.0f32; 22];
        query[6] = 1.0;
        BatchTensors {
            input: Tensor::zeros((1, 1, 1, 11), candle_core::DType::F32, dev).unwrap(),
            query: Tensor::from_slice(&query, (1, 1, 2, 11), dev).unwrap(),
            c: Tensor::new(&[[[1.0f32, 1.0]]], dev).unwrap(),
            y: Tensor::zeros((1, 1, 2, 3), candle_core::DType::F32, dev).unwrap(),
            d: Tensor::zeros((1, 1, 2), candle_core::DType::F32, dev).unwrap(),
            w: Tensor::ones((1, 1, 2), candle_core::DType::F32, dev).unwrap(),
        }
    }

    /// Two query points, both true contacts; the input has a correspondence at the
    /// first only. The loss with `change_weight` is the per-point weighted mean computed
    /// by hand, and `change_weight = 1` is the official loss.
    #[test]
    fn change_weight_weights_the_points_whose_contact_changes() {
        let dev = Device::Cpu;
        let t = two_contacts_one_in_the_input(&dev);
        // Logit 0 everywhere; y errors 0.3 and 0.6 (one coordinate); d errors 1, 2 dm.
        let pred = Prediction {
            c_logit: Tensor::zeros((1, 1, 2), candle_core::DType::F32, &dev).unwrap(),
            y: Tensor::new(&[[[[0.3f32, 0.0, 0.0], [0.6, 0.0, 0.0]]]], &dev).unwrap(),
            d_dm: Tensor::new(&[[[1.0f32, 2.0]]], &dev).unwrap(),
            conf_logit: None,
            y_anchor_logit: None,
        };
        let base = TrainConfig {
            y_weight: 1.0,
            d_weight: 1.0,
            ..TrainConfig::default()
        };
        let softplus0 = std::f64::consts::LN_2;
        let (_, official) = loss(&pred, &t, &base).unwrap();
        assert!((official.c - 6.0 * softplus0).abs() < 1e-6, "{official:?}");
        assert!(
            (official.y - (0.09 + 0.36) / 6.0).abs() < 1e-6,
            "{official:?}"
        );
        assert!(
            (official.d - (1.0 + 4.0) / 2.0).abs() < 1e-6,
            "{official:?}"
        );
        let weighted = TrainConfig {
            change_weight: 4.0,
            ..base
        };
        let (_, parts) = loss(&pred, &t, &weighted).unwrap();
        // Weights 1 (unchanged) and 4 (a contact the input lacks): sum 5.
        assert!((parts.c - 6.0 * softplus0).abs() < 1e-6, "{parts:?}");
        assert!(
            (parts.y - (0.09 + 4.0 * 0.36) / 15.0).abs() < 1e-6,
            "{parts:?}"
        );
        assert!(
            (parts.d - (1.0 + 4.0 * 4.0) / 5.0).abs() < 1e-6,
            "{parts:?}"
        );
    }

    /// With `input_correspondences_only` the loss is the official one over the query
    /// points where the input has a correspondence: here the first of two, so the second
    /// point's prediction, however wrong, costs nothing. A model without the query field
    /// is refused.
    #[test]
    fn a_corrector_is_scored_only_where_the_input_has_a_correspondence() {
        let dev = Device::Cpu;
        let t = two_contacts_one_in_the_input(&dev);
        let predict = |second: f32| Prediction {
            c_logit: Tensor::new(&[[[0.5f32, -second]]], &dev).unwrap(),
            y: Tensor::new(&[[[[0.3f32, 0.0, 0.0], [second, 0.0, 0.0]]]], &dev).unwrap(),
            d_dm: Tensor::new(&[[[1.0f32, second]]], &dev).unwrap(),
            conf_logit: None,
            y_anchor_logit: None,
        };
        let all_points = TrainConfig {
            y_weight: 1.0,
            d_weight: 1.0,
            ..TrainConfig::default()
        };
        let config = TrainConfig {
            input_correspondences_only: true,
            ..all_points
        };
        let (_, a) = loss(&predict(0.0), &t, &config).unwrap();
        let (_, b) = loss(&predict(7.0), &t, &config).unwrap();
        assert_eq!(a, b);
        // Point 1 alone: BCE 6·softplus(−0.5), y error 0.3 in one coordinate, d error 1 dm.
        let bce = 6.0 * (1.0 + (-0.5f64).exp()).ln();
        assert!((a.c - bce).abs() < 1e-6, "{a:?}");
        assert!((a.y - 0.09 / 3.0).abs() < 1e-6, "{a:?}");
        assert!((a.d - 1.0).abs() < 1e-6, "{a:?}");
        let (_, all) = loss(&predict(7.0), &t, &all_points).unwrap();
        assert!(all.total > a.total + 1.0, "{all:?} {a:?}");
        let plain = BatchTensors {
            query: Tensor::zeros((1, 1, 2, 6), candle_core::DType::F32, &dev).unwrap(),
            ..t
        };
        assert!(loss(&predict(0.0), &plain, &config).is_err());
    }

    /// With `contact_loss_everywhere` as well, the contact flag's BCE is the mean over
    /// both points while y and d still cost nothing at the second: the second point's
    /// y and d are free, its logit is not.
    #[test]
    fn a_corrector_can_keep_the_contact_loss_over_every_point() {
        let dev = Device::Cpu;
        let t = two_contacts_one_in_the_input(&dev);
        let predict = |logit: f32, second: f32| Prediction {
            c_logit: Tensor::new(&[[[0.5f32, logit]]], &dev).unwrap(),
            y: Tensor::new(&[[[[0.3f32, 0.0, 0.0], [second, 0.0, 0.0]]]], &dev).unwrap(),
            d_dm: Tensor::new(&[[[1.0f32, second]]], &dev).unwrap(),
            conf_logit: None,
            y_anchor_logit: None,
        };
        let config = TrainConfig {
            y_weight: 1.0,
            d_weight: 1.0,
            input_correspondences_only: true,
            contact_loss_everywhere: true,
            ..TrainConfig::default()
        };
        let (_, a) = loss(&predict(-1.0, 0.0), &t, &config).unwrap();
        let (_, b) = loss(&predict(-1.0, 7.0), &t, &config).unwrap();
        assert_eq!(a, b);
        let sp = |x: f64| (1.0 + (-x).exp()).ln();
        let bce = 6.0 * (sp(0.5) + sp(-1.0)) / 2.0;
        assert!((a.c - bce).abs() < 1e-6, "{a:?}");
        assert!((a.y - 0.09 / 3.0).abs() < 1e-6, "{a:?}");
        assert!((a.d - 1.0).abs() < 1e-6, "{a:?}");
        let (_, c) = loss(&predict(3.0, 0.0), &t, &config).unwrap();
        assert!(c.c < a.c - 1.0, "{c:?} {a:?}");
    }

    /// With `keep_target` the flag's target at an input correspondence is whether it is
    /// right. Three true contacts with an input correspondence: A right, B with y off by
    /// more than τ_y, C with d off by more than τ_d; D a true contact the input lacks
    /// (target 1 whatever the input says there). Logit 0 everywhere, so each point costs
    /// 6·ln 2 with target 1 and ln 2 with target 0.
    #[test]
    fn the_keep_target_keeps_only_the_right_correspondences() {
        let dev = Device::Cpu;
        let ty = TrainConfig::default().keep_tolerance_y as f32;
        let td = TrainConfig::default().keep_tolerance_d_m as f32;
        let mut query = vec![0.0f32; 4 * 11];
        for p in 0..3 {
            query[p * 11 + 6] = 1.0;
        }
        query[11 + 7] = 1.5 * ty; // B: y off
        query[22 + 10] = -1.5 * td; // C: d off
        query[7] = 0.5 * ty; // A: y and d within the tolerances
        query[10] = 0.5 * td;
        query[33 + 7] = 9.0; // D: no input correspondence, its y channel ignored
        let t = BatchTensors {
            input: Tensor::zeros((1, 1, 1, 11), candle_core::DType::F32, &dev).unwrap(),
            query: Tensor::from_slice(&query, (1, 1, 4, 11), &dev).unwrap(),
            c: Tensor::new(&[[[1.0f32, 1.0, 1.0, 1.0]]], &dev).unwrap(),
            y: Tensor::zeros((1, 1, 4, 3), candle_core::DType::F32, &dev).unwrap(),
            d: Tensor::zeros((1, 1, 4), candle_core::DType::F32, &dev).unwrap(),
            w: Tensor::ones((1, 1, 4), candle_core::DType::F32, &dev).unwrap(),
        };
        let pred = Prediction {
            c_logit: Tensor::zeros((1, 1, 4), candle_core::DType::F32, &dev).unwrap(),
            y: Tensor::zeros((1, 1, 4, 3), candle_core::DType::F32, &dev).unwrap(),
            d_dm: Tensor::zeros((1, 1, 4), candle_core::DType::F32, &dev).unwrap(),
            conf_logit: None,
            y_anchor_logit: None,
        };
        let ln2 = std::f64::consts::LN_2;
        let keep = TrainConfig {
            keep_target: true,
            ..TrainConfig::default()
        };
        let (_, k) = loss(&pred, &t, &keep).unwrap();
        // Targets 1, 0, 0, 1.
        assert!(
            (k.c - (6.0 + 1.0 + 1.0 + 6.0) * ln2 / 4.0).abs() < 1e-6,
            "{k:?}"
        );
        // Without it every target is 1; y and d are scored alike either way.
        let (_, plain) = loss(&pred, &t, &TrainConfig::default()).unwrap();
        assert!((plain.c - 6.0 * ln2).abs() < 1e-6, "{plain:?}");
        assert_eq!((k.y, k.d), (plain.y, plain.d));
        // Over the input's correspondences alone: A, B, C with targets 1, 0, 0.
        let restricted = TrainConfig {
            input_correspondences_only: true,
            ..keep
        };
        let (_, r) = loss(&pred, &t, &restricted).unwrap();
        assert!((r.c - (6.0 + 1.0 + 1.0) * ln2 / 3.0).abs() < 1e-6, "{r:?}");
        let plain_query = BatchTensors {
            query: Tensor::zeros((1, 1, 4, 6), candle_core::DType::F32, &dev).unwrap(),
            ..t
        };
        assert!(loss(&pred, &plain_query, &keep).is_err());
    }

    /// The confidence loss by hand. Points: A a true contact predicted exactly (target
    /// 1); B not a contact and not a candidate (logit < 0: left out); C not a contact but
    /// a candidate (target 0); D a true contact whose y is τ_y off (target e⁻¹).
    #[test]
    fn the_confidence_target_is_how_right_the_prediction_is() {
        let dev = Device::Cpu;
        let t = BatchTensors {
            input: Tensor::zeros((1, 1, 1, 11), candle_core::DType::F32, &dev).unwrap(),
            query: Tensor::zeros((1, 1, 4, 11), candle_core::DType::F32, &dev).unwrap(),
            c: Tensor::new(&[[[1.0f32, 0.0, 0.0, 1.0]]], &dev).unwrap(),
            y: Tensor::zeros((1, 1, 4, 3), candle_core::DType::F32, &dev).unwrap(),
            d: Tensor::zeros((1, 1, 4), candle_core::DType::F32, &dev).unwrap(),
            w: Tensor::ones((1, 1, 4), candle_core::DType::F32, &dev).unwrap(),
        };
        let config = TrainConfig::default();
        let ty = config.confidence_tolerance_y as f32;
        let pred = Prediction {
            c_logit: Tensor::new(&[[[1.0f32, -1.0, 1.0, 1.0]]], &dev).unwrap(),
            y: Tensor::new(
                &[[[
                    [0.0f32, 0.0, 0.0],
                    [0.3, 0.0, 0.0],
                    [0.0, 0.0, 0.0],
                    [0.0, ty, 0.0],
                ]]],
                &dev,
            )
            .unwrap(),
            d_dm: Tensor::zeros((1, 1, 4), candle_core::DType::F32, &dev).unwrap(),
            conf_logit: Some(Tensor::new(&[[[2.0f32, 5.0, -1.0, 1.0]]], &dev).unwrap()),
            y_anchor_logit: None,
        };
        let sp = |x: f64| (1.0 + x.exp()).ln();
        let e = (-1.0f64).exp();
        let want = (sp(-2.0) + sp(-1.0) + (e * sp(-1.0) + (1.0 - e) * sp(1.0))) / 3.0;
        let (_, parts) = loss(&pred, &t, &config).unwrap();
        assert!((parts.conf - want).abs() < 1e-5, "{} vs {want}", parts.conf);
        let (_, without) = loss(
            &Prediction {
                conf_logit: None,
                y_anchor_logit: None,
                ..pred.clone()
            },
            &t,
            &config,
        )
        .unwrap();
        assert_eq!(without.conf, 0.0);
        assert!(
            (parts.total - without.total - config.confidence_weight * want).abs() < 1e-4,
            "{parts:?} {without:?}"
        );
    }

    /// The anchor loss by hand: two anchors, three points (the third not a contact); the
    /// target of each contact is its nearest anchor, and the loss is the mean over the
    /// contacts of `−log softmax(l)` there.
    #[test]
    fn the_anchor_loss_is_the_cross_entropy_of_the_nearest_anchor() {
        let dev = Device::Cpu;
        let anchors = Tensor::new(&[[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0]], &dev).unwrap();
        let logits = Tensor::new(&[[[[2.0f32, 0.0], [0.5, 1.5], [3.0, -3.0]]]], &dev).unwrap();
        let y = Tensor::new(
            &[[[[0.1f32, 0.0, 0.0], [0.9, 0.2, 0.0], [1.0, 0.0, 0.0]]]],
            &dev,
        )
        .unwrap();
        let contacts = Tensor::new(&[[[1.0f32, 1.0, 0.0]]], &dev).unwrap();
        let got = anchor_loss(&logits, &anchors, &y, &contacts, 2.0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64;
        let nll = |own: f64, other: f64| -(own - (own.exp() + other.exp()).ln());
        let want = (nll(2.0, 0.0) + nll(1.5, 0.5)) / 2.0;
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    }

    /// The moments hold values, not the expressions that made them: a moment that
    /// recorded its operation would keep every earlier step's moments alive (a leak of a
    /// few parameter-sized tensors per step, which is what training had).
    #[test]
    fn adam_moments_do_not_record_their_history() {
        let dev = Device::Cpu;
        let w = Var::from_tensor(&Tensor::new(&[1.0f32, -2.0, 3.0], &dev).unwrap()).unwrap();
        let mut opt = Adam::new(vec![("w".into(), w.clone())], 1e-6).unwrap();
        for _ in 0..3 {
            let loss = w.as_tensor().sqr().unwrap().sum_all().unwrap();
            opt.backward_step(&loss, 0.1).unwrap();
        }
        let (step, state) = opt.state();
        assert_eq!(step, 3);
        for (_, m, v) in state {
            assert!(!m.track_op() && !v.track_op());
        }
        // Three steps of 0.1 toward the minimum at 0.
        let after = w.as_tensor().to_vec1::<f32>().unwrap();
        for (a, b) in after.iter().zip([1.0f32, -2.0, 3.0]) {
            assert!((a.abs() - (b.abs() - 0.3)).abs() < 0.01, "{a} from {b}");
        }
    }

    /// A weight with no gradient but the L2 decay shrinks geometrically under Adam (each
    /// step by about lr·decay/ε of itself); it must reach zero without passing through
    /// subnormal values, which slow every matmul that reads them.
    #[test]
    fn adam_never_leaves_a_subnormal_weight() {
        let dev = Device::Cpu;
        let w = Var::from_tensor(&Tensor::new(&[1.0f32, 1e-3], &dev).unwrap()).unwrap();
        let mut opt = Adam::new(vec![("w".into(), w.clone())], 1e-6).unwrap();
        let mut smallest = f32::INFINITY;
        // Without the flush this weight is subnormal from step ~1,406 on (f32 arithmetic).
        for step in 0..1600 {
            // Only the first weight is in the loss: the second is an idle unit's.
            let loss = w
                .as_tensor()
                .narrow(0, 0, 1)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap();
            opt.backward_step(&loss, 0.005).unwrap();
            let idle = w.as_tensor().to_vec1::<f32>().unwrap()[1];
            assert!(
                idle == 0.0 || idle.abs() >= f32::MIN_POSITIVE,
                "step {step}: subnormal weight {idle:e}"
            );
            if idle != 0.0 {
                smallest = smallest.min(idle.abs());
            }
        }
        // The decay did go down to where subnormals begin.
        assert!(
            smallest < 1e-30,
            "smallest nonzero idle weight {smallest:e}"
        );
    }
}
