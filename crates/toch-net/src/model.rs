//! `TemporalPointAE`: TOCH's temporal denoising auto-encoder (paper §3.2, official
//! `model.py`).

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::{NetConfig, query_channel};
use crate::layers::{BiGru, PointLinear, PointNetBlock, PointTemporal};

/// What the decoder predicts for each query point of each frame.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// Correspondence logits, `(B, T, N)`.
    pub c_logit: Tensor,
    /// Canonical hand points, `(B, T, N, 3)`.
    pub y: Tensor,
    /// Signed distances in decimetres (the official head's unit), `(B, T, N)`.
    pub d_dm: Tensor,
    /// With [`NetConfig::confidence_head`]: logits of the probability that the point is a
    /// contact with a right y and d, `(B, T, N)`.
    pub conf_logit: Option<Tensor>,
    /// With [`NetConfig::y_anchors`], in training ([`TemporalPointAE::forward`]) only: the
    /// anchor logits `(B, T, N, K)` and the anchors `(K, 3)` (canonical), for the loss.
    pub y_anchor_logit: Option<(Tensor, Tensor)>,
}

/// The auto-encoder. Encoder: four per-frame PointNet blocks (the last global), a
/// bidirectional GRU over time, a linear map to one latent per frame. Decoder: a
/// bidirectional GRU over the latents, broadcast to every query point with its position
/// and normal, three PointNet blocks, the contact head, a fourth block conditioned on the
/// contact probability, and the y and d heads.
#[derive(Debug, Clone)]
pub struct TemporalPointAE {
    config: NetConfig,
    enc: [PointNetBlock; 4],
    enc_rnn: BiGru,
    fc_latent: PointLinear,
    dec_rnn: BiGru,
    dec: [PointNetBlock; 3],
    dec_mask: PointLinear,
    dec_block3: PointNetBlock,
    dec_corr: PointLinear,
    dec_dist: PointLinear,
    /// With [`NetConfig::query_field`]: the corrections of the input's y and d.
    dec_res: Option<(PointLinear, PointLinear)>,
    /// With [`NetConfig::neighbour_heads`]: the corrections of the neighbours' mean y and d.
    dec_nb: Option<(PointLinear, PointLinear)>,
    /// With [`NetConfig::confidence_head`]: the confidence head.
    dec_conf: Option<PointLinear>,
    /// With [`NetConfig::y_anchors`]: the anchor logits' head and the anchors `(K, 3)`.
    dec_anchor: Option<(PointLinear, Tensor)>,
    /// With [`NetConfig::point_temporal_radius`]: each query point's temporal context.
    dec_temporal: Option<PointTemporal>,
}

impl TemporalPointAE {
    /// Builds the layers under `vb`.
    pub fn new(config: &NetConfig, vb: VarBuilder) -> Result<TemporalPointAE> {
        let [a0, a1, a2, a3] = config.encoder_widths;
        let [b0, b1, b2] = config.decoder_widths;
        let cond = 2 * config.decoder_gru + config.query_dim();
        Ok(TemporalPointAE {
            config: config.clone(),
            enc: [
                PointNetBlock::new(config.input_dim, a0, false, vb.pp("enc0"))?,
                PointNetBlock::new(2 * a0, a1, false, vb.pp("enc1"))?,
                PointNetBlock::new(2 * a1, a2, false, vb.pp("enc2"))?,
                PointNetBlock::new(2 * a2, a3, true, vb.pp("enc3"))?,
            ],
            enc_rnn: BiGru::new(a3, config.encoder_gru, vb.pp("enc_rnn"))?,
            fc_latent: PointLinear::new(
                2 * config.encoder_gru,
                config.latent_dim,
                vb.pp("fc_latent"),
            )?,
            dec_rnn: BiGru::new(config.latent_dim, config.decoder_gru, vb.pp("dec_rnn"))?,
            dec: [
                PointNetBlock::new(cond, b0, false, vb.pp("dec0"))?,
                PointNetBlock::new(2 * b0, b1, false, vb.pp("dec1"))?,
                PointNetBlock::new(2 * b1, b2, false, vb.pp("dec2"))?,
            ],
            dec_mask: PointLinear::new(2 * b2, 1, vb.pp("dec_mask"))?,
            dec_block3: PointNetBlock::new(2 * b2 + 1, config.head_width, false, vb.pp("dec3"))?,
            dec_corr: PointLinear::new(2 * config.head_width, 3, vb.pp("dec_corr"))?,
            dec_dist: PointLinear::new(2 * config.head_width, 1, vb.pp("dec_dist"))?,
            dec_res: if config.query_field {
                Some((
                    PointLinear::new(2 * config.head_width, 3, vb.pp("dec_corr_res"))?,
                    PointLinear::new(2 * config.head_width, 1, vb.pp("dec_dist_res"))?,
                ))
            } else {
                None
            },
            dec_nb: if config.reads_neighbours() && config.neighbour_heads {
                Some((
                    PointLinear::new(2 * config.head_width, 3, vb.pp("dec_corr_nb"))?,
                    PointLinear::new(2 * config.head_width, 1, vb.pp("dec_dist_nb"))?,
                ))
            } else {
                None
            },
            dec_conf: if config.confidence_head {
                Some(PointLinear::new(
                    2 * config.head_width,
                    1,
                    vb.pp("dec_conf"),
                )?)
            } else {
                None
            },
            dec_anchor: if config.y_anchors > 0 {
                Some((
                    PointLinear::new(2 * config.head_width, config.y_anchors, vb.pp("dec_anchor"))?,
                    vb.get((config.y_anchors, 3), "y_anchors")?,
                ))
            } else {
                None
            },
            dec_temporal: match config.point_temporal_radius {
                0 => None,
                r => Some(PointTemporal::new(2 * b2, r, vb.pp("dec_tconv"))?),
            },
        })
    }

    /// The anchors of [`NetConfig::y_anchors`] `(K, 3)`, canonical; `None` without.
    pub fn y_anchors(&self) -> Option<&Tensor> {
        self.dec_anchor.as_ref().map(|(_, a)| a)
    }

    /// The configuration.
    pub fn config(&self) -> &NetConfig {
        &self.config
    }

    /// Per-frame latents `z = W · BiGRU(PointNet(x))`: `(B, T, N, 11)` → `(B, T, latent)`.
    pub fn encode(&self, input: &Tensor) -> Result<Tensor> {
        self.encode_in_passes(input, usize::MAX)
    }

    /// [`TemporalPointAE::encode`] with the per-frame PointNet run on at most
    /// `frames_per_pass` frames at a time. The PointNet sees one frame at a time, so the
    /// result is the same to the bit; only the size of the live activations changes.
    fn encode_in_passes(&self, input: &Tensor, frames_per_pass: usize) -> Result<Tensor> {
        let (b, t, n, c) = input.dims4()?;
        let g = self.frame_features_in_passes(&input.reshape((b * t, n, c))?, frames_per_pass)?;
        self.latents(&g.reshape((b, t, ()))?)
    }

    /// The encoder's per-frame PointNet: frames `(F, N, 11)` → one global feature per
    /// frame `(F, a3)`, run on at most `frames_per_pass` frames at a time. It sees one
    /// frame at a time, so a frame's feature is the same to the bit whatever else is in
    /// the pass; inference computes it once per frame for all the windows that overlap
    /// there ([`TemporalPointAE::latents`] then reads them).
    pub fn frame_features_in_passes(
        &self,
        frames: &Tensor,
        frames_per_pass: usize,
    ) -> Result<Tensor> {
        let g = in_passes(frames.dim(0)?, frames_per_pass, |start, len| {
            let mut h = frames.narrow(0, start, len)?;
            // Every block ends in its ReLU (see `PointNetBlock`).
            for block in &self.enc[..3] {
                h = block.forward(&h)?;
            }
            Ok(vec![self.enc[3].forward(&h)?]) // (frames, a3)
        })?;
        Ok(g.into_iter().next().expect("one output"))
    }

    /// The encoder's temporal part: per-frame features `(B, T, a3)` (of
    /// [`TemporalPointAE::frame_features_in_passes`]) → latents `z = W · BiGRU(g)`
    /// `(B, T, latent)`.
    pub fn latents(&self, features: &Tensor) -> Result<Tensor> {
        self.fc_latent.forward(&self.enc_rnn.forward(features)?)
    }

    /// Decodes latents `(B, T, latent)` on query points `(B, T, N, Q)`: position and
    /// normal, then with [`NetConfig::query_field`] the input field there, `c, y, d`
    /// (metres), then with [`NetConfig::neighbours`] the neighbours' field there
    /// ([`crate::neighbour_field`]) (`Q` = [`NetConfig::query_dim`]).
    pub fn decode(&self, z: &Tensor, query: &Tensor) -> Result<Prediction> {
        self.decode_in_passes(z, query, usize::MAX, true)
    }

    /// [`TemporalPointAE::decode`] with the per-point layers run on at most
    /// `frames_per_pass` frames at a time (the same result to the bit). `with_logits`
    /// keeps the anchor logits (training's loss needs them; inference does not).
    fn decode_in_passes(
        &self,
        z: &Tensor,
        query: &Tensor,
        frames_per_pass: usize,
        with_logits: bool,
    ) -> Result<Prediction> {
        let (b, t, n, _) = query.dims4()?;
        let r = self.dec_rnn.forward(z)?; // (B, T, 2Hd)
        let hd = r.dim(2)?;
        let r = r.reshape((b * t, hd))?;
        let q = query.reshape((b * t, n, self.config.query_dim()))?;
        let out = match &self.dec_temporal {
            None => in_passes(b * t, frames_per_pass, |start, len| {
                let (r, q) = (r.narrow(0, start, len)?, q.narrow(0, start, len)?);
                self.decode_heads(&self.decode_features(&r, &q)?, &q, with_logits)
            })?,
            Some(temporal) => {
                // The temporal context needs every frame of a point at once: the blocks
                // in passes, the context on the whole window, the heads in passes.
                let h = in_passes(b * t, frames_per_pass, |start, len| {
                    let f =
                        self.decode_features(&r.narrow(0, start, len)?, &q.narrow(0, start, len)?)?;
                    Ok(vec![f])
                })?;
                let c = h[0].dim(2)?;
                let h = h[0].reshape((b, t, n, c))?;
                // The context is per point: on as many points at a time as the passes'
                // budget allows over the whole window (its 2r + 1 shifted copies are
                // the live activations).
                let per_pass = (frames_per_pass.saturating_mul(n) / (b * t).max(1)).clamp(1, n);
                let mut parts = Vec::with_capacity(n.div_ceil(per_pass));
                for start in (0..n).step_by(per_pass) {
                    parts.push(temporal.forward(&h.narrow(
                        2,
                        start,
                        per_pass.min(n - start),
                    )?)?);
                }
                let h = match parts.len() {
                    1 => parts.remove(0),
                    _ => Tensor::cat(&parts, 2)?,
                }
                .reshape((b * t, n, c))?;
                in_passes(b * t, frames_per_pass, |start, len| {
                    self.decode_heads(
                        &h.narrow(0, start, len)?,
                        &q.narrow(0, start, len)?,
                        with_logits,
                    )
                })?
            }
        };
        let mut extra = out[3..].iter();
        let conf_logit = match &self.dec_conf {
            Some(_) => extra.next().map(|q| q.reshape((b, t, n))).transpose()?,
            None => None,
        };
        let y_anchor_logit = match (&self.dec_anchor, with_logits) {
            (Some((_, anchors)), true) => extra
                .next()
                .map(|l| l.reshape((b, t, n, ())))
                .transpose()?
                .map(|l| (l, anchors.clone())),
            _ => None,
        };
        Ok(Prediction {
            c_logit: out[0].reshape((b, t, n))?,
            y: out[1].reshape((b, t, n, 3))?,
            d_dm: out[2].reshape((b, t, n))?,
            conf_logit,
            y_anchor_logit,
        })
    }

    /// The decoder's first three blocks on F frames: the GRU state `(F, 2Hd)` and the
    /// queries `(F, N, Q)` → per-point features `(F, N, 2·b2)`.
    fn decode_features(&self, r: &Tensor, q: &Tensor) -> Result<Tensor> {
        // [GRU state broadcast to every point | query position and normal (| field)]
        let mut h = self.dec[0].forward_parts(Some(r), &[q])?;
        for block in &self.dec[1..] {
            h = block.forward(&h)?;
        }
        Ok(h)
    }

    /// The decoder's heads on F frames' features `(F, N, 2·b2)` and queries `(F, N, Q)`
    /// → the contact logit `(F, N, 1)`, y `(F, N, 3)`, d `(F, N, 1)` and, with the
    /// confidence head, its logit `(F, N, 1)`, then with the anchors and `with_logits`
    /// their logits `(F, N, K)`.
    fn decode_heads(&self, h: &Tensor, q: &Tensor, with_logits: bool) -> Result<Vec<Tensor>> {
        let c_logit = self.dec_mask.forward(h)?; // (F, N, 1)
        // The y and d heads see the contact probability: [h | σ(c)].
        let p = candle_nn::ops::sigmoid(&c_logit)?;
        let h = self.dec_block3.forward_parts(None, &[h, &p])?;
        let mut anchor_logit = None;
        let mut y = match &self.dec_anchor {
            Some((head, anchors)) => {
                // y = Σ_k softmax(l)_k · a_k: a point on the hand, not between its parts.
                let l = head.forward(&h)?; // (F, N, K)
                let p = candle_nn::ops::softmax_last_dim(&l)?;
                let y = p.broadcast_matmul(anchors)?;
                anchor_logit = Some(l);
                y
            }
            None => self.dec_corr.forward(&h)?,
        };
        let mut d_dm = self.dec_dist.forward(&h)?;
        if let Some((corr_nb, dist_nb)) = &self.dec_nb {
            // Where some neighbours have a correspondence, a correction of their mean y
            // and d; where none has, the decoder's own y and d.
            let near = q
                .narrow(2, query_channel::NEIGHBOURS, 1)?
                .gt(0f32)?
                .to_dtype(h.dtype())?;
            let far = (1.0 - &near)?;
            let y_nb = (q.narrow(2, query_channel::NEIGHBOURS_Y, 3)? + corr_nb.forward(&h)?)?;
            let d_nb =
                ((q.narrow(2, query_channel::NEIGHBOURS_D, 1)? * 10.0)? + dist_nb.forward(&h)?)?;
            y = (y.broadcast_mul(&far)? + y_nb.broadcast_mul(&near)?)?;
            d_dm = (d_dm.broadcast_mul(&far)? + d_nb.broadcast_mul(&near)?)?;
        }
        if let Some((corr_res, dist_res)) = &self.dec_res {
            // Where the input has a correspondence, a correction of its y and d (d in
            // decimetres); elsewhere the decoder's own y and d, as without the field.
            let c_in = q.narrow(2, query_channel::FIELD, 1)?;
            let keep = (1.0 - &c_in)?;
            let y_in = (q.narrow(2, query_channel::FIELD_Y, 3)? + corr_res.forward(&h)?)?;
            let d_in =
                ((q.narrow(2, query_channel::FIELD_D, 1)? * 10.0)? + dist_res.forward(&h)?)?;
            y = (y.broadcast_mul(&keep)? + y_in.broadcast_mul(&c_in)?)?;
            d_dm = (d_dm.broadcast_mul(&keep)? + d_in.broadcast_mul(&c_in)?)?;
        }
        let mut out = vec![c_logit, y, d_dm];
        if let Some(head) = &self.dec_conf {
            // From the features the y and d heads read: what they know of their own error.
            out.push(head.forward(&h)?);
        }
        if let (Some(l), true) = (anchor_logit, with_logits) {
            out.push(l);
        }
        Ok(out)
    }

    /// Encode the noisy fields, decode on the query points.
    pub fn forward(&self, input: &Tensor, query: &Tensor) -> Result<Prediction> {
        self.decode(&self.encode(input)?, query)
    }

    /// [`TemporalPointAE::forward`] for inference: the same result to the bit, with the
    /// per-frame layers run on about [`INFER_POINTS_PER_PASS`] points at a time, so that
    /// the live activations stay a few megabytes whatever the batch (a batch of four
    /// 30-frame windows of 2,000 points held ~250 MB per layer at once).
    pub fn infer(&self, input: &Tensor, query: &Tensor) -> Result<Prediction> {
        let per_pass = frames_per_pass(input.dim(2)?.max(query.dim(2)?));
        let z = self.encode_in_passes(input, per_pass)?;
        self.decode_in_passes(&z, query, per_pass, false)
    }

    /// [`TemporalPointAE::infer`] from the per-frame features `(B, T, a3)` of the input
    /// ([`TemporalPointAE::frame_features_in_passes`]) instead of the input itself: the
    /// same result to the bit.
    pub fn infer_from_features(&self, features: &Tensor, query: &Tensor) -> Result<Prediction> {
        let per_pass = frames_per_pass(query.dim(2)?);
        self.decode_in_passes(&self.latents(features)?, query, per_pass, false)
    }
}

/// Points (frames × points per frame) per pass of the per-frame layers in
/// [`TemporalPointAE::infer`].
pub const INFER_POINTS_PER_PASS: usize = 16 * 1024;

/// Frames per pass of the per-frame layers at `points` points a frame: as many as fit in
/// [`INFER_POINTS_PER_PASS`], at least one.
pub(crate) fn frames_per_pass(points: usize) -> usize {
    (INFER_POINTS_PER_PASS / points.max(1)).max(1)
}

/// Runs `f(start, len)` over `frames` in passes of at most `per_pass` frames and
/// concatenates each of its outputs along the first axis (no copy for a single pass).
fn in_passes(
    frames: usize,
    per_pass: usize,
    f: impl Fn(usize, usize) -> Result<Vec<Tensor>>,
) -> Result<Vec<Tensor>> {
    let per_pass = per_pass.clamp(1, frames.max(1));
    if per_pass >= frames {
        return f(0, frames);
    }
    let mut parts: Vec<Vec<Tensor>> = Vec::new();
    for start in (0..frames).step_by(per_pass) {
        let len = per_pass.min(frames - start);
        for (k, t) in f(start, len)?.into_iter().enumerate() {
            if parts.len() <= k {
                parts.push(Vec::new());
            }
            parts[k].push(t);
        }
    }
    parts.iter().map(|p| Tensor::cat(p, 0)).collect()
}
