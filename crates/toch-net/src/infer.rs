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
use crate::data::NormalisedPoints;
use crate::error::{NetError, Result};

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
}

impl Default for InferOptions {
    fn default() -> Self {
        InferOptions {
            stride: 15,
            stitch: Stitch::Blend,
            threshold: 0.5,
            batch: 4,
        }
    }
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
            "the checkpoint's `{}` model corrects the field at its own points and cannot decode on another object's (grasp transfer): use a checkpoint without a residual decoder, such as the shipped `small`",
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
    let (ns, nt) = (src.points.len(), dst.points.len());
    let starts = inference_windows(frames, t, opts.stride.max(1));
    let mut acc_p = vec![0.0f32; frames * nt];
    let mut acc_y = vec![Vec3::ZERO; frames * nt];
    let mut acc_d = vec![0.0f32; frames * nt];
    let mut acc_w = vec![0.0f32; frames];
    let mut owner = vec![f32::INFINITY; frames];
    let query: Vec<f32> = dst
        .points
        .iter()
        .zip(&dst.normals)
        .flat_map(|(p, n)| [p.x, p.y, p.z, n.x, n.y, n.z])
        .collect();
    for chunk in starts.chunks(opts.batch.max(1)) {
        let b = chunk.len();
        let mut input = vec![0.0f32; b * t * ns * 11];
        // With a residual decoder each frame's query carries the field at its (own) points.
        let mut frame_query = vec![0.0f32; if cfg.query_field { b * t * nt * qd } else { 0 }];
        for (bi, &s) in chunk.iter().enumerate() {
            for ft in 0..t {
                let f = (s + ft).min(frames - 1);
                let base = (bi * t + ft) * ns * 11;
                for i in 0..ns {
                    let o = base + i * 11;
                    input[o..o + 3].copy_from_slice(&src.points[i].to_array());
                    input[o + 8..o + 11].copy_from_slice(&src.normals[i].to_array());
                    if source.c[f][i] {
                        input[o + 3] = 1.0;
                        input[o + 4..o + 7].copy_from_slice(&source.y[f][i].to_array());
                        input[o + 7] = source.d[f][i];
                    }
                }
                if cfg.query_field {
                    let base = (bi * t + ft) * nt * qd;
                    for i in 0..nt {
                        let o = base + i * qd;
                        frame_query[o..o + 6].copy_from_slice(&query[i * 6..i * 6 + 6]);
                        if source.c[f][i] {
                            frame_query[o + 6] = 1.0;
                            frame_query[o + 7..o + 10].copy_from_slice(&source.y[f][i].to_array());
                            frame_query[o + 10] = source.d[f][i];
                        }
                    }
                }
            }
        }
        let input = Tensor::from_vec(input, (b, t, ns, 11), device)?;
        let q = if cfg.query_field {
            Tensor::from_vec(frame_query, (b, t, nt, qd), device)?
        } else {
            Tensor::from_slice(&query, (1, 1, nt, 6), device)?
                .broadcast_as((b, t, nt, 6))?
                .contiguous()?
        };
        let pred = ck.model.forward(&input, &q)?;
        let prob: Vec<f32> = candle_nn::ops::sigmoid(&pred.c_logit)?
            .flatten_all()?
            .to_vec1()?;
        let y: Vec<f32> = pred.y.flatten_all()?.to_vec1()?;
        let d: Vec<f32> = pred.d_dm.flatten_all()?.to_vec1()?;
        for (bi, &s) in chunk.iter().enumerate() {
            for ft in 0..t {
                let f = s + ft;
                if f >= frames {
                    break;
                }
                let centre_dist = (ft as f32 + 0.5 - t as f32 / 2.0).abs();
                let w = match opts.stitch {
                    Stitch::Blend => (t as f32 / 2.0 - centre_dist).max(0.5),
                    Stitch::Owner => {
                        if centre_dist >= owner[f] {
                            continue;
                        }
                        owner[f] = centre_dist;
                        acc_w[f] = 0.0;
                        for i in 0..nt {
                            acc_p[f * nt + i] = 0.0;
                            acc_y[f * nt + i] = Vec3::ZERO;
                            acc_d[f * nt + i] = 0.0;
                        }
                        1.0
                    }
                };
                acc_w[f] += w;
                let base = (bi * t + ft) * nt;
                for i in 0..nt {
                    let k = base + i;
                    acc_p[f * nt + i] += w * prob[k];
                    acc_y[f * nt + i] += w * Vec3::new(y[3 * k], y[3 * k + 1], y[3 * k + 2]);
                    acc_d[f * nt + i] += w * d[k] * 0.1;
                }
            }
        }
    }
    let mut out = TochField {
        points: target.points.clone(),
        normals: target.normals.clone(),
        c: vec![vec![false; nt]; frames],
        d: vec![vec![0.0; nt]; frames],
        y: vec![vec![Vec3::ZERO; nt]; frames],
        cutoff_m: source.cutoff_m,
        space: source.space,
        model: source.model.clone(),
        mirrored: source.mirrored,
    };
    for (f, w) in acc_w.iter().enumerate() {
        let w = w.max(1e-12);
        for i in 0..nt {
            let k = f * nt + i;
            if acc_p[k] / w > opts.threshold {
                out.c[f][i] = true;
                out.d[f][i] = (acc_d[k] / w).min(source.cutoff_m);
                out.y[f][i] = acc_y[k] / w;
            }
        }
    }
    Ok(out)
}
