//! Building blocks: shared per-point linear layers, the parameter-free channel LayerNorm,
//! the per-frame PointNet block, and a (bidirectional) GRU.
//!
//! Layout: point features are 3-D tensors `(F, N, C)`, F = batch × frames, N points per
//! frame, C channels; per-point layers are matmuls over the flattened `(F·N, C)` rows,
//! which is what a 1×1 `Conv1d` over T·N points computes.

use candle_core::{Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};

use crate::block_kernel::BlockShape;

/// What [`PointLinear`] adds after `W x`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Epilogue {
    /// `W x` alone (the bias is added later by the caller, e.g. after a max).
    None,
    /// `W x + b`.
    Bias,
    /// `ReLU(W x + b)`, the ReLU fused with the bias.
    BiasRelu,
}

/// A shared per-point affine map (a 1×1 convolution).
#[derive(Debug, Clone)]
pub struct PointLinear {
    inner: Linear,
}

impl PointLinear {
    /// `in_dim → out_dim`, parameters `weight` (out, in) and `bias` under `vb`.
    pub fn new(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<PointLinear> {
        Ok(PointLinear {
            inner: linear(in_dim, out_dim, vb)?,
        })
    }

    /// Applies the map to the last dimension of any tensor.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, Epilogue::Bias)
    }

    /// `ReLU(W x + b)`, the ReLU fused with the bias.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, Epilogue::BiasRelu)
    }

    fn forward_with(&self, x: &Tensor, epilogue: Epilogue) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let c = dims[dims.len() - 1];
        let rows = x.elem_count() / c.max(1);
        let w = self.inner.weight();
        let mut y = x.reshape((rows, c))?.matmul(&w.t()?)?;
        match (self.inner.bias(), epilogue) {
            (_, Epilogue::None) => {}
            (Some(b), Epilogue::Bias) => y = crate::fused::add_bias(&y, b, false)?,
            (Some(b), Epilogue::BiasRelu) => y = crate::fused::add_bias(&y, b, true)?,
            (None, Epilogue::Bias) => {}
            (None, Epilogue::BiasRelu) => y = y.relu()?,
        }
        let mut out = dims;
        let last = out.len() - 1;
        out[last] = y.dim(1)?;
        y.reshape(out)
    }

    fn bias(&self) -> Option<&Tensor> {
        self.inner.bias()
    }
}

/// TOCH's LayerNorm: per element, across channels (the last dimension),
/// `(x − mean) / sqrt(var + 1e−5)` with the *unbiased* variance and no affine parameters.
pub fn channel_layer_norm(x: &Tensor) -> Result<Tensor> {
    crate::fused::channel_norm(x, false)
}

/// `STPointNetBlock(in, [a, a, a], global)`: a per-frame PointNet.
///
/// `l = ReLU(W0 x)`, `m = ReLU(W1 l)`, `g = max_N(W2 m)`. Global blocks return `LN(g)`
/// (one vector per frame); the others return `LN(h + W3 h)` with `h = [g broadcast, l]`.
/// The official model follows every block with a ReLU; here it is part of the block
/// (fused with the LayerNorm), so `forward` returns `ReLU(LN(…))`.
///
/// Concatenations along channels are never materialised (they dominate the time on a
/// CPU): `W3 h + h = l (W3_l + E_l)ᵀ + broadcast(g (W3_g + E_g)ᵀ) + b3`, with `E` the
/// identity embeddings of the two halves, and inputs given in parts (per-frame features
/// broadcast over the points, per-point features) go through column blocks of `W0`.
/// `W2`'s bias is added after the max (`max_N(W2 m + b) = max_N(W2 m) + b`), on one
/// vector per frame instead of every point.
///
/// On the CPU (f32) `forward` runs the whole block as one fused operation with a
/// hand-derived backward (`block_kernel.rs`); the composition above is the reference it
/// is tested against and the path on other devices.
#[derive(Debug, Clone)]
pub struct PointNetBlock {
    w0: PointLinear,
    w1: PointLinear,
    w2: PointLinear,
    w3: Option<PointLinear>,
    width: usize,
}

impl PointNetBlock {
    /// A block of width `a`; `global` blocks have no residual layer.
    pub fn new(in_dim: usize, a: usize, global: bool, vb: VarBuilder) -> Result<PointNetBlock> {
        Ok(PointNetBlock {
            w0: PointLinear::new(in_dim, a, vb.pp("w0"))?,
            w1: PointLinear::new(a, a, vb.pp("w1"))?,
            w2: PointLinear::new(a, a, vb.pp("w2"))?,
            w3: if global {
                None
            } else {
                Some(PointLinear::new(2 * a, 2 * a, vb.pp("w3"))?)
            },
            width: a,
        })
    }

    /// `ReLU(block(x))`: `(F, N, in)` → `(F, N, 2a)`, or `(F, a)` for a global block.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_parts(None, &[x])
    }

    /// The block on the channel concatenation `[frame broadcast over N, points…]`:
    /// `frame` is `(F, c_f)`, each of `points` `(F, N, c_i)`.
    pub fn forward_parts(&self, frame: Option<&Tensor>, points: &[&Tensor]) -> Result<Tensor> {
        let first = points
            .first()
            .ok_or_else(|| candle_core::Error::Msg("no point features".into()))?;
        if first.device().is_cpu()
            && first.dtype() == candle_core::DType::F32
            && let Some(params) = self.packed_params()?
        {
            let x = if points.len() == 1 {
                (*first).clone()
            } else {
                Tensor::cat(points, 2)?
            };
            let shape = BlockShape {
                frame_dim: frame.map_or(Ok(0), |f| f.dim(1))?,
                point_dim: x.dim(2)?,
                width: self.width,
                global: self.w3.is_none(),
            };
            return crate::block_kernel::pointnet_block(shape, frame, &x, &params);
        }
        self.forward_parts_composed(frame, points)
    }

    /// The parameters in [`BlockShape::param_count`]'s order, or `None` when a layer
    /// has no bias (the fused kernel assumes all of them).
    fn packed_params(&self) -> Result<Option<Tensor>> {
        let mut parts = Vec::with_capacity(8);
        for layer in [
            Some(&self.w0),
            Some(&self.w1),
            Some(&self.w2),
            self.w3.as_ref(),
        ]
        .into_iter()
        .flatten()
        {
            let Some(b) = layer.bias() else {
                return Ok(None);
            };
            parts.push(layer.inner.weight().flatten_all()?);
            parts.push(b.clone());
        }
        Ok(Some(Tensor::cat(&parts, 0)?))
    }

    /// [`PointNetBlock::forward_parts`] composed from tensor operations: the reference
    /// for the fused CPU kernel, and the path on other devices.
    pub(crate) fn forward_parts_composed(
        &self,
        frame: Option<&Tensor>,
        points: &[&Tensor],
    ) -> Result<Tensor> {
        let w = self.w0.inner.weight();
        let mut col = 0;
        let mut frame_term = None;
        if let Some(fr) = frame {
            let c = fr.dim(1)?;
            frame_term = Some(fr.matmul(&w.narrow(1, col, c)?.t()?)?);
            col += c;
        }
        let mut acc: Option<Tensor> = None;
        for p in points {
            let (f, n, c) = p.dims3()?;
            let part = p
                .reshape((f * n, c))?
                .matmul(&w.narrow(1, col, c)?.t()?)?
                .reshape((f, n, self.width))?;
            col += c;
            acc = Some(match acc {
                None => part,
                Some(a) => (a + part)?,
            });
        }
        let y = acc.ok_or_else(|| candle_core::Error::Msg("no point features".into()))?;
        let mut frame_bias = frame_term;
        if let Some(b) = self.w0.inner.bias() {
            frame_bias = Some(match frame_bias {
                Some(ft) => ft.broadcast_add(b)?,
                None => b
                    .unsqueeze(0)?
                    .broadcast_as((y.dim(0)?, self.width))?
                    .contiguous()?,
            });
        }
        let l = match frame_bias {
            Some(fb) => crate::fused::add_over_points_relu(&y, &fb)?,
            None => y.relu()?,
        };
        let m = self.w1.forward_relu(&l)?;
        let mut g = crate::fused::max_over_points(&self.w2.forward_with(&m, Epilogue::None)?)?;
        if let Some(b2) = self.w2.bias() {
            g = g.broadcast_add(b2)?;
        }
        match &self.w3 {
            None => crate::fused::channel_norm(&g, true),
            Some(w3) => {
                let a = self.width;
                let (f, n, _) = l.dims3()?;
                let dev = l.device();
                let eye = Tensor::eye(a, l.dtype(), dev)?;
                let zero = Tensor::zeros((a, a), l.dtype(), dev)?;
                let w3w = w3.inner.weight();
                let e_g = Tensor::cat(&[&eye, &zero], 0)?;
                let e_l = Tensor::cat(&[&zero, &eye], 0)?;
                let wg = (w3w.narrow(1, 0, a)? + e_g)?;
                let wl = (w3w.narrow(1, a, a)? + e_l)?;
                let mut z = l
                    .reshape((f * n, a))?
                    .matmul(&wl.t()?)?
                    .reshape((f, n, 2 * a))?;
                let mut gt = g.matmul(&wg.t()?)?;
                if let Some(b) = w3.bias() {
                    gt = gt.broadcast_add(b)?;
                }
                z = crate::fused::add_over_points(&z, &gt)?;
                crate::fused::channel_norm(&z, true)
            }
        }
    }
}

/// Per-point temporal context: two dilated temporal convolutions over each point's
/// features across the window's frames, added back through a projection,
/// `h + P·ReLU(K₂ ⋆ ReLU(K₁ ⋆ h))`. `K₁` has kernel `2r + 1` at dilation 1, `K₂` the same
/// at dilation `r`, so each point sees `±r(r + 1)` frames of its own history (±12 at
/// r = 3). Frames outside the window read as zeros. Object points are fixed in the object
/// frame, so a point's features over time are a time series; this layer lets the decoder
/// read it (the rest of the decoder sees one frame at a time, plus the global latent).
///
/// Each convolution is one [`PointLinear`] over the `2r + 1` shifted copies concatenated
/// along channels (the taps' order: offsets `−r … r` times the dilation).
#[derive(Debug, Clone)]
pub struct PointTemporal {
    taps: [PointLinear; 2],
    proj: PointLinear,
    radius: usize,
}

impl PointTemporal {
    /// On `channels` features, radius `r ≥ 1`; parameters `t0`, `t1`, `proj` under `vb`.
    pub fn new(channels: usize, radius: usize, vb: VarBuilder) -> Result<PointTemporal> {
        if radius == 0 {
            return Err(candle_core::Error::Msg(
                "a temporal context needs a radius of at least 1".into(),
            ));
        }
        let k = 2 * radius + 1;
        Ok(PointTemporal {
            taps: [
                PointLinear::new(k * channels, channels, vb.pp("t0"))?,
                PointLinear::new(k * channels, channels, vb.pp("t1"))?,
            ],
            proj: PointLinear::new(channels, channels, vb.pp("proj"))?,
            radius,
        })
    }

    /// `(B, T, N, C)` → `(B, T, N, C)`.
    pub fn forward(&self, h: &Tensor) -> Result<Tensor> {
        let r = self.radius;
        let a = self.taps[0].forward_relu(&shifted_taps(h, r, 1)?)?;
        let b = self.taps[1].forward_relu(&shifted_taps(&a, r, r)?)?;
        h + self.proj.forward(&b)?
    }
}

/// `[x(t − r·s), …, x(t), …, x(t + r·s)]` along channels, zeros outside `0..T`:
/// `(B, T, N, C)` → `(B, T, N, (2r + 1)·C)`.
pub(crate) fn shifted_taps(x: &Tensor, r: usize, s: usize) -> Result<Tensor> {
    let t = x.dim(1)?;
    let mut taps = Vec::with_capacity(2 * r + 1);
    for i in 0..=2 * r {
        let o = (i as isize - r as isize) * s as isize;
        let m = o.unsigned_abs();
        taps.push(if m >= t {
            x.zeros_like()?
        } else if o > 0 {
            // Frame t reads t + o: drop the first o frames, pad at the end.
            x.narrow(1, m, t - m)?.pad_with_zeros(1, 0, m)?
        } else if o < 0 {
            x.narrow(1, 0, t - m)?.pad_with_zeros(1, m, 0)?
        } else {
            x.clone()
        });
    }
    Tensor::cat(&taps, 3)
}

/// One direction of a GRU with PyTorch's equations and gate order (r, z, n):
/// `r = σ(W_ir x + b_ir + W_hr h + b_hr)`, `z = σ(W_iz x + b_iz + W_hz h + b_hz)`,
/// `n = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn))`, `h' = (1 − z) ⊙ n + z ⊙ h`, h₀ = 0.
/// The input projection is computed for all steps in one matmul.
#[derive(Debug, Clone)]
pub struct Gru {
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
    hidden: usize,
}

impl Gru {
    /// `in_dim → hidden`, parameters `weight_ih`, `weight_hh`, `bias_ih`, `bias_hh`.
    pub fn new(in_dim: usize, hidden: usize, vb: VarBuilder) -> Result<Gru> {
        let bound = 1.0 / (hidden as f64).sqrt();
        let init = candle_nn::Init::Uniform {
            lo: -bound,
            up: bound,
        };
        Ok(Gru {
            w_ih: vb.get_with_hints((3 * hidden, in_dim), "weight_ih", init)?,
            w_hh: vb.get_with_hints((3 * hidden, hidden), "weight_hh", init)?,
            b_ih: vb.get_with_hints(3 * hidden, "bias_ih", init)?,
            b_hh: vb.get_with_hints(3 * hidden, "bias_hh", init)?,
            hidden,
        })
    }

    /// `(B, T, in)` → `(B, T, hidden)`; `reverse` runs from the last step to the first
    /// (outputs stay aligned with their input steps).
    pub fn forward(&self, x: &Tensor, reverse: bool) -> Result<Tensor> {
        let (b, t, c) = x.dims3()?;
        let h3 = 3 * self.hidden;
        let xi = x
            .reshape((b * t, c))?
            .matmul(&self.w_ih.t()?)?
            .broadcast_add(&self.b_ih)?
            .reshape((b, t, h3))?;
        let mut h = Tensor::zeros((b, self.hidden), x.dtype(), x.device())?;
        let mut out = vec![None; t];
        let hsz = self.hidden;
        for step in 0..t {
            let s = if reverse { t - 1 - step } else { step };
            let xs = xi.narrow(1, s, 1)?.squeeze(1)?;
            let hh = h.matmul(&self.w_hh.t()?)?.broadcast_add(&self.b_hh)?;
            let r = candle_nn::ops::sigmoid(&(xs.narrow(1, 0, hsz)? + hh.narrow(1, 0, hsz)?)?)?;
            let z = candle_nn::ops::sigmoid(&(xs.narrow(1, hsz, hsz)? + hh.narrow(1, hsz, hsz)?)?)?;
            let n = (xs.narrow(1, 2 * hsz, hsz)? + (r * hh.narrow(1, 2 * hsz, hsz)?)?)?.tanh()?;
            h = ((z.affine(-1.0, 1.0)? * n)? + (z * &h)?)?;
            out[s] = Some(h.clone());
        }
        let outs: Vec<Tensor> = out.into_iter().flatten().collect();
        Tensor::stack(&outs, 1)
    }
}

/// A bidirectional GRU: forward and backward directions concatenated, `(B, T, 2H)`.
#[derive(Debug, Clone)]
pub struct BiGru {
    fwd: Gru,
    bwd: Gru,
}

impl BiGru {
    /// Parameters under `vb.pp("fwd")` and `vb.pp("bwd")`.
    pub fn new(in_dim: usize, hidden: usize, vb: VarBuilder) -> Result<BiGru> {
        Ok(BiGru {
            fwd: Gru::new(in_dim, hidden, vb.pp("fwd"))?,
            bwd: Gru::new(in_dim, hidden, vb.pp("bwd"))?,
        })
    }

    /// `(B, T, in)` → `(B, T, 2H)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Tensor::cat(
            &[self.fwd.forward(x, false)?, self.bwd.forward(x, true)?],
            2,
        )
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    /// The taps of a ramp over frames: tap i of frame t reads frame t + (i − r)·s, and
    /// zero outside the window, including a shift longer than the window.
    #[test]
    fn shifted_taps_read_the_frames_they_name() {
        let t = 5;
        // (B, T, N, C) = (1, 5, 1, 1), x(t) = t + 1.
        let x = Tensor::arange(1f32, (t + 1) as f32, &Device::Cpu)
            .unwrap()
            .reshape((1, t, 1, 1))
            .unwrap();
        for (r, s) in [(1, 1), (2, 2), (1, 7)] {
            let taps = super::shifted_taps(&x, r, s).unwrap();
            assert_eq!(taps.dims(), &[1, t, 1, 2 * r + 1]);
            let v = taps.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for f in 0..t {
                for i in 0..=2 * r {
                    let src = f as isize + (i as isize - r as isize) * s as isize;
                    let want = if (0..t as isize).contains(&src) {
                        (src + 1) as f32
                    } else {
                        0.0
                    };
                    assert_eq!(
                        v[f * (2 * r + 1) + i],
                        want,
                        "r {r}, s {s}, frame {f}, tap {i}"
                    );
                }
            }
        }
    }
}
