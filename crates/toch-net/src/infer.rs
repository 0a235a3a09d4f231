//! Denoising whole sequences with sliding windows, and grasp transfer.
//!
//! Windows of T frames start every `stride` frames, with a last window flush with the
//! end; a sequence shorter than T is padded by repeating its last frame. Overlapping
//! predictions are combined by [`Stitch`]: `Blend` (the default) averages contact
//! probabilities, y and d with triangular weights peaking at each window's centre;
//! `Owner` takes each frame from the window whose centre is nearest (the official script
//! kept one window per frame).

use candle_core::{Device, Tensor};
use glam::Vec3;
use toch_field::{ObjectPoints, TochField};

use crate::checkpoint::Checkpoint;
use crate::config::query_channel::{END, FIELD, FIELD_D, FIELD_Y, NEIGHBOURS};
use crate::data::NormalisedPoints;
use crate::error::{NetError, Result};
use crate::model::{TemporalPointAE, frames_per_pass};
use crate::neighbours::{NeighbourTable, neighbour_field};

/// How overlapping windows are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stitch {
    /// Triangular-weighted average of overlapping predictions.
    Blend,
    /// The prediction of the window whose centre is nearest.
    Owner,
}

/// Inference settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InferOptions {
    /// Window stride, frames.
    pub stride: usize,
    /// Overlap rule.
    pub stitch: Stitch,
    /// Contact probability above which c = 1.
    pub threshold: f32,
    /// Windows per forward pass.
    pub batch: usize,
    /// Whether the denoised field carries each correspondence's confidence
    /// ([`TochField::confidence`], from [`contact_confidence`]), so that a fit weights a
    /// correspondence barely over the threshold less than a certain one.
    pub confidence: bool,
    /// With a residual model ([`crate::NetConfig::query_field`]; others ignore it): the
    /// denoised field keeps, drops and corrects the input's correspondences and adds none
    /// where the input has none. Only the points with a correspondence in some frame of a
    /// batch are decoded (the decoder sees one point at a time, so their outputs are
    /// those of decoding every point). Refine's default: the contacts the shipped
    /// checkpoint adds were measured to change nothing (docs/TRAINING.md), and skipping
    /// them took a quarter off the network's time on the demo (docs/BENCHMARKS.md).
    pub corrections_only: bool,
}

impl Default for InferOptions {
    fn default() -> Self {
        InferOptions {
            stride: 15,
            stitch: Stitch::Blend,
            threshold: 0.5,
            batch: 4,
            confidence: false,
            corrections_only: false,
        }
    }
}

/// The confidence of a correspondence whose mean contact probability σ(logit) is `p`,
/// when c = 1 above `threshold`: the probability recalibrated so that the threshold reads
/// as 0.5 (σ(logit − log w) with w = threshold / (1 − threshold), as a positive-class
/// weight w shifts the logit by log w), mapped linearly from [0.5, 1] onto [0, 1]. So the
/// weight grows continuously from 0 at the threshold, and a correspondence that only just
/// passed it barely pulls.
pub fn contact_confidence(p: f32, threshold: f32) -> f32 {
    let w = threshold / (1.0 - threshold);
    let calibrated = p / (p + w * (1.0 - p));
    (2.0 * calibrated - 1.0).clamp(0.0, 1.0)
}

/// The window starts used for `frames` frames.
pub fn inference_windows(frames: usize, window: usize, stride: usize) -> Vec<usize> {
    if frames <= window {
        return vec![0];
    }
    toch_field::window_starts(frames, window, stride)
}

/// Checks that a field was computed like the checkpoint's training fields.
pub fn check_compatible(ck: &Checkpoint, field: &TochField) -> Result<()> {
    check_space(ck, &field.space, &field.model)
}

/// Checks that fields in canonical space `space`, computed with the hand model named
/// `model`, are what the checkpoint was trained on: callers check this before computing
/// any field, so that a wrong hand model fails at once.
pub fn check_space(ck: &Checkpoint, space: &toch_field::CanonicalSpace, model: &str) -> Result<()> {
    let m = &ck.meta;
    if !m.has_canonical_space(space.scale, space.centre.to_array()) {
        return Err(NetError::Invalid(format!(
            "the field's canonical space (hand model `{model}`) is not the checkpoint's (trained on {}): use the hand model the checkpoint was trained with",
            m.hand_models.join(", ")
        )));
    }
    Ok(())
}

/// Denoises `field` (any length) with the checkpoint's model, decoding on the field's own
/// points.
pub fn denoise(
    ck: &Checkpoint,
    field: &TochField,
    opts: &InferOptions,
    device: &Device,
) -> Result<TochField> {
    let target = ObjectPoints {
        points: field.points.clone(),
        normals: field.normals.clone(),
    };
    transfer(ck, field, &target, opts, device)
}

/// Encodes `source` and decodes on `target` points (in the same frame convention:
/// mirrored in x when the source is): TOCH's grasp transfer (paper §4.5). With
/// `target` = the source's points this is denoising.
pub fn transfer(
    ck: &Checkpoint,
    source: &TochField,
    target: &ObjectPoints,
    opts: &InferOptions,
    device: &Device,
) -> Result<TochField> {
    check_compatible(ck, source)?;
    let cfg = &ck.meta.config;
    if cfg.query_field && (target.points != source.points || target.normals != source.normals) {
        return Err(NetError::Invalid(format!(
            "the checkpoint's `{}` model corrects the field at its own points and cannot decode on another object's (grasp transfer): use a checkpoint without a residual decoder, such as `small`, transfer's shipped one",
            cfg.name
        )));
    }
    let frames = source.num_frames();
    if frames == 0 {
        return Err(NetError::Invalid("the field has no frames".into()));
    }
    if source.num_points() == 0 || target.points.is_empty() {
        return Err(NetError::Invalid("no object points".into()));
    }
    let t = cfg.window;
    let qd = cfg.query_dim();
    let src = NormalisedPoints::new(&source.points, &source.normals);
    let dst = NormalisedPoints::new(&target.points, &target.normals);
    let nt = dst.points.len();
    let starts = inference_windows(frames, t, opts.stride.max(1));
    let model = ck.inference_model()?;
    // Overlapping predictions are accumulated for the frames still open (from `lo`, the
    // first frame a later window can reach); a frame is final, and leaves the
    // accumulators, once no remaining window covers it. The buffers stay a window long
    // whatever the sequence's length.
    // The head's probabilities are stitched only when the field is to carry them.
    let mut acc = Stitcher::new(nt, cfg.confidence_head && opts.confidence);
    let mut out = TochField {
        points: target.points.clone(),
        normals: target.normals.clone(),
        c: Vec::with_capacity(frames),
        d: Vec::with_capacity(frames),
        y: Vec::with_capacity(frames),
        cutoff_m: source.cutoff_m,
        space: source.space,
        model: source.model.clone(),
        mirrored: source.mirrored,
        confidence: opts.confidence.then(|| Vec::with_capacity(frames)),
    };
    let query: Vec<f32> = dst
        .points
        .iter()
        .zip(&dst.normals)
        .flat_map(|(p, n)| [p.x, p.y, p.z, n.x, n.y, n.z])
        .collect();
    // With neighbours, each frame's queries also carry their neighbours' field.
    let table = cfg
        .reads_neighbours()
        .then(|| NeighbourTable::new(&dst.points, cfg.neighbours));
    let mut features = FrameFeatures::new(&model, source, &src, device);
    let batch = opts.batch.max(1);
    let corrects_only = opts.corrections_only && cfg.query_field;
    for (ci, chunk) in starts.chunks(batch).enumerate() {
        let b = chunk.len();
        // The frame read at each of the batch's window slots (window by window; the
        // padding repeats the last frame).
        let window_frames: Vec<usize> = chunk
            .iter()
            .flat_map(|&s| (0..t).map(move |ft| (s + ft).min(frames - 1)))
            .collect();
        // Corrections only count where the input has a correspondence, and the decoder
        // sees one point at a time: so only the points that have one in some frame of
        // these windows are decoded, and the others read as no correspondence.
        let decoded: Vec<usize> = if corrects_only {
            let mut any = vec![false; nt];
            for &f in &window_frames {
                for (a, c) in any.iter_mut().zip(&source.c[f]) {
                    *a |= *c;
                }
            }
            (0..nt).filter(|&i| any[i]).collect()
        } else {
            (0..nt).collect()
        };
        let nq = decoded.len();
        // Each frame is encoded once, and only when a batch that reads it is decoded.
        let mut window_features = Vec::new();
        if nq > 0 {
            features.ensure(&window_frames)?;
            window_features.reserve(window_frames.len() * features.width);
            for &f in &window_frames {
                window_features.extend_from_slice(features.of(f));
            }
        }
        // With a residual decoder each frame's query carries the field at its (own) points.
        let mut frame_query = vec![0.0f32; if cfg.query_field { b * t * nq * qd } else { 0 }];
        if cfg.query_field {
            for (w, &f) in window_frames.iter().enumerate() {
                let base = w * nq * qd;
                for (k, &i) in decoded.iter().enumerate() {
                    let o = base + k * qd;
                    frame_query[o..o + FIELD].copy_from_slice(&query[i * 6..i * 6 + 6]);
                    if source.c[f][i] {
                        frame_query[o + FIELD] = 1.0;
                        frame_query[o + FIELD_Y..o + FIELD_D]
                            .copy_from_slice(&source.y[f][i].to_array());
                        frame_query[o + FIELD_D] = source.d[f][i];
                    }
                    if let Some(table) = &table {
                        frame_query[o + NEIGHBOURS..o + END].copy_from_slice(&neighbour_field(
                            table.of(i),
                            &source.c[f],
                            &source.y[f],
                            &source.d[f],
                        ));
                    }
                }
            }
        }
        let (mut prob, mut y, mut d, mut head) = if nq == 0 {
            (Vec::new(), Vec::new(), Vec::new(), acc.head.then(Vec::new))
        } else {
            let g = Tensor::from_vec(window_features, (b, t, features.width), device)?;
            let q = if cfg.query_field {
                Tensor::from_vec(frame_query, (b, t, nq, qd), device)?
            } else {
                Tensor::from_slice(&query, (1, 1, nt, 6), device)?
                    .broadcast_as((b, t, nt, 6))?
                    .contiguous()?
            };
            let pred = model.infer_from_features(&g, &q)?;
            let prob: Vec<f32> = candle_nn::ops::sigmoid(&pred.c_logit)?
                .flatten_all()?
                .to_vec1()?;
            let y: Vec<f32> = pred.y.flatten_all()?.to_vec1()?;
            let d: Vec<f32> = pred.d_dm.flatten_all()?.to_vec1()?;
            let head: Option<Vec<f32>> = match &pred.conf_logit {
                Some(q) if acc.head => Some(candle_nn::ops::sigmoid(q)?.flatten_all()?.to_vec1()?),
                _ => None,
            };
            (prob, y, d, head)
        };
        if nq < nt {
            // Back onto every point: probability 0 (no correspondence) where not decoded.
            let scatter = |part: &[f32], width: usize| {
                let mut full = vec![0.0f32; b * t * nt * width];
                for (frame, values) in part.chunks(nq.max(1) * width).enumerate() {
                    for (k, &i) in decoded.iter().enumerate() {
                        let (to, from) = ((frame * nt + i) * width, k * width);
                        full[to..to + width].copy_from_slice(&values[from..from + width]);
                    }
                }
                full
            };
            prob = scatter(&prob, 1);
            y = scatter(&y, 3);
            d = scatter(&d, 1);
            head = head.map(|h| scatter(&h, 1));
        }
        for (bi, &s) in chunk.iter().enumerate() {
            for ft in 0..t {
                let f = s + ft;
                if f >= frames {
                    break;
                }
                let centre_dist = (ft as f32 + 0.5 - t as f32 / 2.0).abs();
                let base = (bi * t + ft) * nt;
                let w = match opts.stitch {
                    Stitch::Blend => (t as f32 / 2.0 - centre_dist).max(0.5),
                    Stitch::Owner => {
                        if !acc.claim(f, centre_dist) {
                            continue;
                        }
                        1.0
                    }
                };
                acc.add(
                    f,
                    w,
                    &prob[base..base + nt],
                    &y[3 * base..3 * (base + nt)],
                    &d[base..base + nt],
                );
                if let Some(h) = &head {
                    acc.add_confidence(f, w, &h[base..base + nt]);
                }
            }
        }
        // Frames before the earliest window still to come are final.
        let open_from = starts[((ci + 1) * batch).min(starts.len())..]
            .iter()
            .copied()
            .min()
            .unwrap_or(frames);
        acc.finish_before(open_from.min(frames), opts.threshold, &mut out);
    }
    acc.finish_before(frames, opts.threshold, &mut out);
    if corrects_only {
        // The decoded points without a correspondence in this frame.
        for (out_c, in_c) in out.c.iter_mut().zip(&source.c) {
            for (o, i) in out_c.iter_mut().zip(in_c) {
                *o &= *i;
            }
        }
    }
    Ok(out)
}

/// The encoder's per-frame features of `source`'s frames (`a3` values a frame;
/// [`TemporalPointAE::frame_features_in_passes`]), each computed once, when the first
/// batch of windows that is decoded reads it: the windows overlap (by half at the
/// default stride), and a frame's feature does not depend on the window it is in. Frames
/// that no decoded batch reads are never encoded (with corrections only, a batch of
/// windows none of whose frames has a correspondence is neither encoded nor decoded).
/// The input is built a pass at a time, so that only
/// [`INFER_POINTS_PER_PASS`](crate::INFER_POINTS_PER_PASS) points' input lives at once.
struct FrameFeatures<'a> {
    model: &'a TemporalPointAE,
    source: &'a TochField,
    src: &'a NormalisedPoints,
    device: &'a Device,
    /// Values a frame (the encoder's last width).
    width: usize,
    /// `frames × width`, row major; a row is valid once `done`.
    values: Vec<f32>,
    done: Vec<bool>,
    /// Frames encoded so far.
    encoded: usize,
}

impl<'a> FrameFeatures<'a> {
    fn new(
        model: &'a TemporalPointAE,
        source: &'a TochField,
        src: &'a NormalisedPoints,
        device: &'a Device,
    ) -> FrameFeatures<'a> {
        let width = model.config().encoder_widths[3];
        let frames = source.num_frames();
        FrameFeatures {
            model,
            source,
            src,
            device,
            width,
            values: vec![0.0; frames * width],
            done: vec![false; frames],
            encoded: 0,
        }
    }

    /// Computes the features of those of `frames` not yet computed.
    fn ensure(&mut self, frames: &[usize]) -> Result<()> {
        let mut todo: Vec<usize> = frames.iter().copied().filter(|&f| !self.done[f]).collect();
        todo.sort_unstable();
        todo.dedup();
        let ns = self.src.points.len();
        let per_pass = frames_per_pass(ns);
        for pass in todo.chunks(per_pass) {
            let mut input = vec![0.0f32; pass.len() * ns * 11];
            for (k, &f) in pass.iter().enumerate() {
                for i in 0..ns {
                    let o = (k * ns + i) * 11;
                    input[o..o + 3].copy_from_slice(&self.src.points[i].to_array());
                    input[o + 8..o + 11].copy_from_slice(&self.src.normals[i].to_array());
                    if self.source.c[f][i] {
                        input[o + 3] = 1.0;
                        input[o + 4..o + 7].copy_from_slice(&self.source.y[f][i].to_array());
                        input[o + 7] = self.source.d[f][i];
                    }
                }
            }
            let input = Tensor::from_vec(input, (pass.len(), ns, 11), self.device)?;
            let g: Vec<f32> = self
                .model
                .frame_features_in_passes(&input, per_pass)?
                .flatten_all()?
                .to_vec1()?;
            for (k, &f) in pass.iter().enumerate() {
                self.values[f * self.width..(f + 1) * self.width]
                    .copy_from_slice(&g[k * self.width..(k + 1) * self.width]);
                self.done[f] = true;
            }
            self.encoded += pass.len();
        }
        Ok(())
    }

    /// The feature of frame `f` (computed by [`FrameFeatures::ensure`]).
    fn of(&self, f: usize) -> &[f32] {
        debug_assert!(self.done[f]);
        &self.values[f * self.width..(f + 1) * self.width]
    }
}

/// Weighted sums of overlapping window predictions for the frames from `lo` on.
struct Stitcher {
    points: usize,
    /// First frame still open.
    lo: usize,
    /// Per open frame: the weight sum and, for `Owner`, the claiming window's distance
    /// from its centre.
    weight: Vec<f32>,
    owner: Vec<f32>,
    /// Per open frame and point: Σ w·p, Σ w·y, Σ w·d (metres).
    p: Vec<f32>,
    y: Vec<Vec3>,
    d: Vec<f32>,
    /// Σ w·(the confidence head's probability) with `head` (a model with the head, and
    /// a field that carries confidences), else empty.
    q: Vec<f32>,
    head: bool,
}

impl Stitcher {
    /// For `points` query points, with the confidence head's sums when `head`.
    fn new(points: usize, head: bool) -> Stitcher {
        Stitcher {
            points,
            lo: 0,
            weight: Vec::new(),
            owner: Vec::new(),
            p: Vec::new(),
            y: Vec::new(),
            d: Vec::new(),
            q: Vec::new(),
            head,
        }
    }

    /// The open slot of frame `f` (≥ `lo`), growing the buffers to reach it.
    fn slot(&mut self, f: usize) -> usize {
        let k = f - self.lo;
        if k >= self.weight.len() {
            let (n, more) = (self.points, k + 1 - self.weight.len());
            self.weight.extend(std::iter::repeat_n(0.0, more));
            self.owner.extend(std::iter::repeat_n(f32::INFINITY, more));
            self.p.extend(std::iter::repeat_n(0.0, more * n));
            self.y.extend(std::iter::repeat_n(Vec3::ZERO, more * n));
            self.d.extend(std::iter::repeat_n(0.0, more * n));
            if self.head {
                self.q.extend(std::iter::repeat_n(0.0, more * n));
            }
        }
        k
    }

    /// Adds one window's confidence-head probabilities for frame `f` with weight `w`
    /// (after [`Stitcher::add`] of the same window and frame).
    fn add_confidence(&mut self, f: usize, w: f32, q: &[f32]) {
        let k = self.slot(f);
        let n = self.points;
        for (sum, q) in self.q[k * n..(k + 1) * n].iter_mut().zip(q) {
            *sum += w * q;
        }
    }

    /// `Owner`: whether the window at `centre_dist` from its centre takes frame `f` (it
    /// is nearer than any before); if so the frame's sums restart.
    fn claim(&mut self, f: usize, centre_dist: f32) -> bool {
        let k = self.slot(f);
        if centre_dist >= self.owner[k] {
            return false;
        }
        self.owner[k] = centre_dist;
        self.weight[k] = 0.0;
        let n = self.points;
        self.p[k * n..(k + 1) * n].fill(0.0);
        self.y[k * n..(k + 1) * n].fill(Vec3::ZERO);
        self.d[k * n..(k + 1) * n].fill(0.0);
        if self.head {
            self.q[k * n..(k + 1) * n].fill(0.0);
        }
        true
    }

    /// Adds one window's prediction for frame `f` with weight `w`: probabilities,
    /// y (3 per point) and d in decimetres.
    fn add(&mut self, f: usize, w: f32, prob: &[f32], y: &[f32], d_dm: &[f32]) {
        let k = self.slot(f);
        let n = self.points;
        self.weight[k] += w;
        for i in 0..n {
            self.p[k * n + i] += w * prob[i];
            self.y[k * n + i] += w * Vec3::new(y[3 * i], y[3 * i + 1], y[3 * i + 2]);
            self.d[k * n + i] += w * d_dm[i] * 0.1;
        }
    }

    /// Closes the frames before `end`: each becomes a frame of `out` (c where the mean
    /// probability exceeds `threshold`; y and d their weighted means there; and, when
    /// `out` carries confidences, there the confidence head's mean probability, or
    /// [`contact_confidence`] for a model without the head, 0 elsewhere).
    fn finish_before(&mut self, end: usize, threshold: f32, out: &mut TochField) {
        let n = self.points;
        let count = end.saturating_sub(self.lo);
        for k in 0..count {
            let w = self.weight.get(k).copied().unwrap_or(0.0).max(1e-12);
            let (mut c, mut d, mut y) = (vec![false; n], vec![0.0; n], vec![Vec3::ZERO; n]);
            let mut conf = out.confidence.as_ref().map(|_| vec![0.0; n]);
            if k < self.weight.len() {
                for i in 0..n {
                    let j = k * n + i;
                    let p = self.p[j] / w;
                    if p > threshold {
                        c[i] = true;
                        d[i] = (self.d[j] / w).min(out.cutoff_m);
                        y[i] = self.y[j] / w;
                        if let Some(conf) = conf.as_mut() {
                            conf[i] = if self.head {
                                (self.q[j] / w).clamp(0.0, 1.0)
                            } else {
                                contact_confidence(p, threshold)
                            };
                        }
                    }
                }
            }
            out.c.push(c);
            out.d.push(d);
            out.y.push(y);
            if let (Some(all), Some(conf)) = (out.confidence.as_mut(), conf) {
                all.push(conf);
            }
        }
        let drop = count.min(self.weight.len());
        self.weight.drain(..drop);
        self.owner.drain(..drop);
        self.p.drain(..drop * n);
        self.y.drain(..drop * n);
        self.d.drain(..drop * n);
        if self.head {
            self.q.drain(..drop * n);
        }
        self.lo = self.lo.max(end);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The streaming stitcher against whole-sequence sums (the earlier implementation),
    /// for both rules, several batch sizes and lengths: the same fields to the bit.
    #[test]
    fn streamed_stitching_is_the_whole_sequence_sum() {
        let (t, n) = (30usize, 5usize);
        for frames in [31usize, 95, 121] {
            let starts = inference_windows(frames, t, 15);
            // A made-up prediction per window, frame and point.
            let value = |s: usize, ft: usize, i: usize, k: usize| -> f32 {
                let h = (s * 7919 + ft * 104_729 + i * 1_299_709 + k * 15_485_863) % 10_007;
                h as f32 / 10_007.0
            };
            for stitch in [Stitch::Blend, Stitch::Owner] {
                // Reference: sums over the whole sequence.
                let mut ref_w = vec![0.0f32; frames];
                let mut owner = vec![f32::INFINITY; frames];
                let mut ref_p = vec![0.0f32; frames * n];
                let mut ref_d = vec![0.0f32; frames * n];
                for &s in &starts {
                    for ft in 0..t {
                        let f = s + ft;
                        if f >= frames {
                            break;
                        }
                        let cd = (ft as f32 + 0.5 - t as f32 / 2.0).abs();
                        let w = match stitch {
                            Stitch::Blend => (t as f32 / 2.0 - cd).max(0.5),
                            Stitch::Owner => {
                                if cd >= owner[f] {
                                    continue;
                                }
                                owner[f] = cd;
                                ref_w[f] = 0.0;
                                ref_p[f * n..(f + 1) * n].fill(0.0);
                                ref_d[f * n..(f + 1) * n].fill(0.0);
                                1.0
                            }
                        };
                        ref_w[f] += w;
                        for i in 0..n {
                            ref_p[f * n + i] += w * value(s, ft, i, 0);
                            ref_d[f * n + i] += w * value(s, ft, i, 1) * 0.1;
                        }
                    }
                }
                for batch in [1usize, 3, 4, 100] {
                    let mut out = TochField {
                        points: vec![Vec3::ZERO; n],
                        normals: vec![Vec3::Z; n],
                        c: vec![],
                        d: vec![],
                        y: vec![],
                        cutoff_m: 1.0,
                        space: toch_field::CanonicalSpace {
                            scale: 1.0,
                            centre: glam::DVec3::ZERO,
                        },
                        model: String::new(),
                        mirrored: false,
                        confidence: None,
                    };
                    let mut acc = Stitcher::new(n, false);
                    for (ci, chunk) in starts.chunks(batch).enumerate() {
                        for &s in chunk {
                            for ft in 0..t {
                                let f = s + ft;
                                if f >= frames {
                                    break;
                                }
                                let cd = (ft as f32 + 0.5 - t as f32 / 2.0).abs();
                                let w = match stitch {
                                    Stitch::Blend => (t as f32 / 2.0 - cd).max(0.5),
                                    Stitch::Owner => {
                                        if !acc.claim(f, cd) {
                                            continue;
                                        }
                                        1.0
                                    }
                                };
                                let p: Vec<f32> = (0..n).map(|i| value(s, ft, i, 0)).collect();
                                let d: Vec<f32> = (0..n).map(|i| value(s, ft, i, 1)).collect();
                                acc.add(f, w, &p, &vec![0.0; 3 * n], &d);
                            }
                        }
                        let open = starts[((ci + 1) * batch).min(starts.len())..]
                            .iter()
                            .copied()
                            .min()
                            .unwrap_or(frames);
                        acc.finish_before(open, 0.5, &mut out);
                    }
                    acc.finish_before(frames, 0.5, &mut out);
                    assert_eq!(out.c.len(), frames, "{frames} {stitch:?} {batch}");
                    for f in 0..frames {
                        let w = ref_w[f].max(1e-12);
                        for i in 0..n {
                            let c = ref_p[f * n + i] / w > 0.5;
                            assert_eq!(out.c[f][i], c, "{frames} {stitch:?} {batch} {f} {i}");
                            let d = if c { ref_d[f * n + i] / w } else { 0.0 };
                            assert_eq!(out.d[f][i].to_bits(), d.to_bits());
                        }
                    }
                }
            }
        }
    }

    /// Frame features are computed only for the frames asked for, once each (in passes
    /// of 5 frames at 3,000 points), and equal the per-frame PointNet run in one pass on
    /// an input built here as the network reads it (`[p, c, y, d, n]`), to the bit.
    #[test]
    fn frame_features_are_computed_once_and_only_where_asked() {
        let config = crate::NetConfig::tiny();
        let meta = crate::CheckpointMeta {
            format: crate::CHECKPOINT_FORMAT.into(),
            config: config.clone(),
            hand_models: vec!["toy".into()],
            canonical_scale: 1.0,
            canonical_centre: [0.0; 3],
            training: serde_json::Value::Null,
            metrics: serde_json::Value::Null,
            input_hand: "input".into(),
        };
        let device = Device::Cpu;
        let ck = Checkpoint::init(&config, meta, 5, &device).unwrap();
        let model = ck.inference_model().unwrap();
        let (frames, n) = (14usize, 3000usize);
        assert!(frames_per_pass(n) < 7, "several passes");
        let points: Vec<Vec3> = (0..n)
            .map(|i| Vec3::new((i % 17) as f32, (i % 23) as f32, (i % 29) as f32) * 0.003)
            .collect();
        let normals: Vec<Vec3> = (0..n)
            .map(|i| Vec3::new(1.0, (i % 5) as f32 - 2.0, 0.5).normalize())
            .collect();
        let field = TochField {
            c: (0..frames)
                .map(|f| (0..n).map(|i| (i + 3 * f) % 7 == 0).collect())
                .collect(),
            d: (0..frames)
                .map(|f| (0..n).map(|i| 0.0001 * ((i + f) % 50) as f32).collect())
                .collect(),
            y: (0..frames)
                .map(|f| {
                    (0..n)
                        .map(|i| Vec3::new(0.1 * f as f32, (i % 11) as f32 * 0.05, -0.2))
                        .collect()
                })
                .collect(),
            points: points.clone(),
            normals: normals.clone(),
            cutoff_m: 0.1,
            space: toch_field::CanonicalSpace {
                scale: 1.0,
                centre: glam::DVec3::ZERO,
            },
            model: "toy".into(),
            mirrored: false,
            confidence: None,
        };
        let src = NormalisedPoints::new(&points, &normals);
        let asked = [11usize, 1, 4, 11, 6, 2, 9, 4, 13, 0, 12];
        let mut features = FrameFeatures::new(&model, &field, &src, &device);
        features.ensure(&asked).unwrap();
        features.ensure(&[4, 1]).unwrap();
        let mut unique = asked.to_vec();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(features.encoded, unique.len(), "each frame encoded once");
        for f in 0..frames {
            assert_eq!(features.done[f], unique.contains(&f), "frame {f}");
        }
        // The reference: the input of every frame, built here, in one pass.
        let mut x = vec![0f32; frames * n * 11];
        for f in 0..frames {
            for i in 0..n {
                let o = (f * n + i) * 11;
                x[o..o + 3].copy_from_slice(&src.points[i].to_array());
                x[o + 8..o + 11].copy_from_slice(&src.normals[i].to_array());
                if field.c[f][i] {
                    x[o + 3] = 1.0;
                    x[o + 4..o + 7].copy_from_slice(&field.y[f][i].to_array());
                    x[o + 7] = field.d[f][i];
                }
            }
        }
        let x = Tensor::from_vec(x, (frames, n, 11), &device).unwrap();
        let all: Vec<f32> = model
            .frame_features_in_passes(&x, usize::MAX)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let width = features.width;
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for &f in &unique {
            assert_eq!(
                bits(features.of(f)),
                bits(&all[f * width..(f + 1) * width]),
                "frame {f}"
            );
        }
        // Frames differ, so the rows are not one value copied.
        assert_ne!(bits(features.of(0)), bits(features.of(1)));
    }
}
