//! Fused CPU kernels for the two operations that dominate PointNet training time when
//! composed from elementwise tensor ops: the channel LayerNorm and the max over a frame's
//! points. Each has an exact hand-derived backward. Rows are independent, so results do
//! not depend on the thread count.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

/// The contiguous f32 data of a CPU storage; `what` names it in errors.
pub(crate) fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match s {
        CpuStorage::F32(v) => match l.contiguous_offsets() {
            Some((a, b)) => Ok(&v[a..b]),
            None => bail!("{what} must be contiguous"),
        },
        _ => bail!("{what}: only f32 is supported"),
    }
}

/// The LayerNorm's ε.
pub(crate) const EPS: f32 = 1e-5;

/// A row's mean and `1 / sqrt(var_unbiased + ε)`: what the norm and its gradient share.
fn row_stats(row: &[f32]) -> (f32, f32) {
    let c = row.len();
    let mean = row.iter().sum::<f32>() / c as f32;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / (c.max(2) - 1) as f32;
    (mean, 1.0 / (var + EPS).sqrt())
}

/// `(x − mean) / sqrt(var_unbiased + 1e−5)` over the last dimension, followed by a ReLU
/// when `relu` (every PointNet block of the model is followed by one; fusing it saves
/// the four tensor passes of a composed ReLU backward).
struct ChannelNorm {
    relu: bool,
}

impl CustomOp1 for ChannelNorm {
    fn name(&self) -> &'static str {
        "toch-channel-norm"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "fused op input")?;
        let c = *l.dims().last().unwrap_or(&1);
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(c * 64)
            .zip(x.par_chunks(c * 64))
            .for_each(|(o, xi)| {
                for (orow, xrow) in o.chunks_mut(c).zip(xi.chunks(c)) {
                    let (mean, inv) = row_stats(xrow);
                    for (ov, xv) in orow.iter_mut().zip(xrow) {
                        *ov = (xv - mean) * inv;
                    }
                    if self.relu {
                        relu_in_place(orow);
                    }
                }
            });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = relu_masked(self.relu, res, grad)?;
        Ok(Some(arg.apply_op2_no_bwd(&g, &ChannelNormGrad)?))
    }
}

pub(crate) fn relu_in_place(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// The gradient through a ReLU whose output is `res`: `grad` where `res > 0`, else 0
/// (PyTorch's convention at 0). Without `relu`, `grad` itself.
fn relu_masked(relu: bool, res: &Tensor, grad: &Tensor) -> Result<Tensor> {
    let grad = grad.contiguous()?;
    if relu {
        res.contiguous()?.apply_op2_no_bwd(&grad, &ReluMask)
    } else {
        Ok(grad)
    }
}

/// `g · [y > 0]` for a ReLU output `y` and its output gradient `g`, in one pass.
struct ReluMask;

impl CustomOp2 for ReluMask {
    fn name(&self) -> &'static str {
        "toch-relu-mask"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = f32_slice(s1, l1, "fused op input")?;
        let g = f32_slice(s2, l2, "fused op input")?;
        if y.len() != g.len() {
            bail!("relu mask: {} outputs, {} gradients", y.len(), g.len());
        }
        let mut out = vec![0f32; y.len()];
        out.par_chunks_mut(1 << 14)
            .zip(y.par_chunks(1 << 14).zip(g.par_chunks(1 << 14)))
            .for_each(|(o, (yc, gc))| {
                for ((ov, yv), gv) in o.iter_mut().zip(yc).zip(gc) {
                    *ov = if *yv > 0.0 { *gv } else { 0.0 };
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// `dx = (g − mean(g) − ŷ · Σ(g ŷ)/(C − 1)) / s` (unbiased variance).
struct ChannelNormGrad;

impl CustomOp2 for ChannelNormGrad {
    fn name(&self) -> &'static str {
        "toch-channel-norm-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "fused op input")?;
        let g = f32_slice(s2, l2, "fused op input")?;
        let c = *l1.dims().last().unwrap_or(&1);
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(c * 64)
            .zip(x.par_chunks(c * 64).zip(g.par_chunks(c * 64)))
            .for_each(|(o, (xi, gi))| {
                for ((orow, xrow), grow) in o.chunks_mut(c).zip(xi.chunks(c)).zip(gi.chunks(c)) {
                    let (mean, inv) = row_stats(xrow);
                    let gmean = grow.iter().sum::<f32>() / c as f32;
                    let gy = xrow
                        .iter()
                        .zip(grow)
                        .map(|(xv, gv)| (xv - mean) * inv * gv)
                        .sum::<f32>();
                    let k = gy / (c.max(2) - 1) as f32;
                    for ((ov, xv), gv) in orow.iter_mut().zip(xrow).zip(grow) {
                        *ov = inv * (gv - gmean - (xv - mean) * inv * k);
                    }
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Max over dimension 1 of `(F, N, C)` → `(F, C)`.
struct MaxOverPoints;

impl CustomOp1 for MaxOverPoints {
    fn name(&self) -> &'static str {
        "toch-max-over-points"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "fused op input")?;
        let &[f, n, c] = l.dims() else {
            bail!("max over points: expected (F, N, C), got {:?}", l.dims())
        };
        let mut out = vec![f32::NEG_INFINITY; f * c];
        out.par_chunks_mut(c).enumerate().for_each(|(fi, orow)| {
            for row in x[fi * n * c..(fi + 1) * n * c].chunks(c) {
                for (o, v) in orow.iter_mut().zip(row) {
                    if *v > *o {
                        *o = *v;
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((f, c))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.apply_op2_no_bwd(
            &grad.contiguous()?,
            &MaxOverPointsGrad,
        )?))
    }
}

/// The gradient goes to the first point holding each maximum.
struct MaxOverPointsGrad;

impl CustomOp2 for MaxOverPointsGrad {
    fn name(&self) -> &'static str {
        "toch-max-over-points-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "fused op input")?;
        let g = f32_slice(s2, l2, "fused op input")?;
        let &[_, n, c] = l1.dims() else {
            bail!("max over points: expected (F, N, C)")
        };
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(n * c).enumerate().for_each(|(fi, o)| {
            let xs = &x[fi * n * c..(fi + 1) * n * c];
            for ch in 0..c {
                let mut best = 0;
                for p in 1..n {
                    if xs[p * c + ch] > xs[best * c + ch] {
                        best = p;
                    }
                }
                o[best * c + ch] = g[fi * c + ch];
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// `x + v` with `x` `(F, N, C)` and `v` `(F, C)` broadcast over N (a bias when F = 1),
/// followed by a ReLU when `relu`.
struct AddOverPoints {
    relu: bool,
}

impl CustomOp2 for AddOverPoints {
    fn name(&self) -> &'static str {
        "toch-add-over-points"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "fused op input")?;
        let v = f32_slice(s2, l2, "fused op input")?;
        let &[_, n, c] = l1.dims() else {
            bail!("add over points: expected (F, N, C)")
        };

        if v.len() != l1.dims()[0] * c {
            bail!("add over points: {} values for (F, {c})", v.len());
        }
        let mut out = x.to_vec();
        out.par_chunks_mut(c * 256).enumerate().for_each(|(k, o)| {
            let first_row = k * 256;
            for (r, row) in o.chunks_mut(c).enumerate() {
                let fi = (first_row + r) / n;
                for (a, b) in row.iter_mut().zip(&v[fi * c..fi * c + c]) {
                    *a += b;
                }
                if self.relu {
                    relu_in_place(row);
                }
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        v: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = relu_masked(self.relu, res, grad)?;
        let gv = g.apply_op1_no_bwd(&SumOverPoints)?.reshape(v.shape())?;
        Ok((Some(g), Some(gv)))
    }
}

/// Sum over dimension 1 of `(F, N, C)` in fixed blocks of rows added in order, so the
/// result does not depend on the thread count.
struct SumOverPoints;

impl CustomOp1 for SumOverPoints {
    fn name(&self) -> &'static str {
        "toch-sum-over-points"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        const BLOCK: usize = 1024;
        let x = f32_slice(s, l, "fused op input")?;
        let &[f, n, c] = l.dims() else {
            bail!("sum over points: expected (F, N, C)")
        };
        let mut out = vec![0f32; f * c];
        for fi in 0..f {
            let frame = &x[fi * n * c..(fi + 1) * n * c];
            let partial: Vec<Vec<f32>> = frame
                .par_chunks(BLOCK * c)
                .map(|blk| {
                    let mut acc = vec![0f32; c];
                    for row in blk.chunks(c) {
                        for (a, v) in acc.iter_mut().zip(row) {
                            *a += v;
                        }
                    }
                    acc
                })
                .collect();
            let o = &mut out[fi * c..(fi + 1) * c];
            for p in partial {
                for (a, v) in o.iter_mut().zip(p) {
                    *a += v;
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((f, c))))
    }
}

/// `x + v` broadcast over the points: `x` `(F, N, C)`, `v` `(F, C)`.
pub fn add_over_points(x: &Tensor, v: &Tensor) -> Result<Tensor> {
    add_over_points_with(x, v, false)
}

/// `ReLU(x + v)`, broadcast as in [`add_over_points`].
pub fn add_over_points_relu(x: &Tensor, v: &Tensor) -> Result<Tensor> {
    add_over_points_with(x, v, true)
}

fn add_over_points_with(x: &Tensor, v: &Tensor, relu: bool) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?
            .apply_op2(&v.contiguous()?, AddOverPoints { relu })
    } else {
        let y = x.broadcast_add(&v.unsqueeze(1)?)?;
        if relu { y.relu() } else { Ok(y) }
    }
}

/// `x + bias` over the last dimension of any tensor, followed by a ReLU when `relu`.
pub fn add_bias(x: &Tensor, bias: &Tensor, relu: bool) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let c = *dims.last().unwrap_or(&1);
    let rows = x.elem_count() / c.max(1);
    add_over_points_with(&x.reshape((1, rows, c))?, &bias.reshape((1, c))?, relu)?.reshape(dims)
}

/// TOCH's LayerNorm over the last dimension, followed by a ReLU when `relu` (fused on the
/// CPU; composed ops elsewhere).
pub fn channel_norm(x: &Tensor, relu: bool) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1(ChannelNorm { relu })
    } else {
        let c = x.dim(candle_core::D::Minus1)?;
        let mean = x.mean_keepdim(candle_core::D::Minus1)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = (centred.sqr()?.sum_keepdim(candle_core::D::Minus1)? / (c.max(2) - 1) as f64)?;
        let y = centred.broadcast_div(&(var + 1e-5)?.sqrt()?)?;
        if relu { y.relu() } else { Ok(y) }
    }
}

/// Max over the points (dimension 1) of `(F, N, C)`.
pub fn max_over_points(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1(MaxOverPoints)
    } else {
        x.max(1)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::{Device, Var};

    pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    /// The gradients of `Σ w ⊙ f(inputs)` for the fused and the composed `f` agree.
    fn assert_same_gradients(
        fused: &Tensor,
        composed: &Tensor,
        w: &Tensor,
        wrt: &[&Var],
        tol: f32,
    ) {
        let ga = (fused * w).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (composed * w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for v in wrt {
            let d = max_abs_diff(
                ga.get(v.as_tensor()).unwrap(),
                gb.get(v.as_tensor()).unwrap(),
            );
            assert!(d < tol, "gradient differs by {d}");
        }
    }

    /// Fused kernels equal the composed tensor ops, values and gradients, with and
    /// without the fused ReLU.
    #[test]
    fn fused_ops_match_composed_ops() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1f32, (3, 7, 5), &dev).unwrap()).unwrap();
        let w = Tensor::randn(0f32, 1f32, (3, 7, 5), &dev).unwrap();
        let v = Var::from_tensor(&Tensor::randn(0f32, 1f32, (3, 5), &dev).unwrap()).unwrap();
        let norm = |x: &Tensor| {
            let c = 5.0;
            let mean = x.mean_keepdim(2).unwrap();
            let cen = x.broadcast_sub(&mean).unwrap();
            let var = (cen.sqr().unwrap().sum_keepdim(2).unwrap() / (c - 1.0)).unwrap();
            cen.broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap())
                .unwrap()
        };
        for relu in [false, true] {
            let act = |t: Tensor| if relu { t.relu().unwrap() } else { t };
            let a = channel_norm(x.as_tensor(), relu).unwrap();
            let b = act(norm(x.as_tensor()));
            assert!(max_abs_diff(&a, &b) < 1e-5);
            assert_same_gradients(&a, &b, &w, &[&x], 1e-4);

            let a = add_over_points_with(x.as_tensor(), v.as_tensor(), relu).unwrap();
            let b = act(x
                .as_tensor()
                .broadcast_add(&v.as_tensor().unsqueeze(1).unwrap())
                .unwrap());
            assert_eq!(a.to_vec3::<f32>().unwrap(), b.to_vec3::<f32>().unwrap());
            assert_same_gradients(&a, &b, &w, &[&x, &v], 1e-5);
        }
        // The ReLU really is applied (a test of the ReLU path that cannot pass vacuously).
        let r = channel_norm(x.as_tensor(), true).unwrap();
        assert!(r.min_all().unwrap().to_scalar::<f32>().unwrap() == 0.0);

        let m = max_over_points(x.as_tensor()).unwrap();
        let m2 = x.as_tensor().max(1).unwrap();
        assert_eq!(m.to_vec2::<f32>().unwrap(), m2.to_vec2::<f32>().unwrap());
        let w2 = Tensor::randn(0f32, 1f32, (3, 5), &dev).unwrap();
        assert_same_gradients(&m, &m2, &w2, &[&x], 1e-6);
    }
}
