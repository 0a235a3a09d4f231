//! A whole PointNet block as one CPU operation with a hand-derived backward.
//!
//! Composed from tensor ops, a block's backward costs ~5× its forward on a CPU: candle
//! adds every gradient into a freshly zeroed tensor, materialises transposes, pushes a
//! dense gradient through the max over points, and splits the weight-gradient matmuls
//! (a long reduction over F·N rows into a small matrix) badly across threads. Here the
//! block runs frame by frame, each frame's intermediates are kept for the backward pass
//! when a gradient is needed, the gradient through the max touches only the winning
//! points, and the weight gradients are summed over fixed groups of frames in a fixed
//! order, so results do not depend on the thread count.
//!
//! The equations are those of [`crate::layers::PointNetBlock`], whose composed tensor
//! implementation stays the reference (and the path on other devices); the tests check
//! this kernel against it, values and every gradient.

use std::sync::Mutex;

use candle_core::{
    CpuStorage, CustomOp2, CustomOp3, Device, Layout, Result, Shape, Storage, Tensor, bail,
};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use crate::fused::{EPS, f32_slice, relu_in_place};

/// Frames per task in the backward pass: each task sums its frames' weight gradients
/// into one partial, and the partials are added in order.
const FRAMES_PER_TASK: usize = 4;

/// The sizes of a block: `frame_dim` per-frame input channels broadcast over the points
/// (0 when none), `point_dim` per-point input channels, width `a`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct BlockShape {
    pub frame_dim: usize,
    pub point_dim: usize,
    pub width: usize,
    pub global: bool,
}

impl BlockShape {
    fn in_dim(&self) -> usize {
        self.frame_dim + self.point_dim
    }

    /// Channels of the block's output: `a` for a global block, else `2a`.
    pub fn out_dim(&self) -> usize {
        if self.global {
            self.width
        } else {
            2 * self.width
        }
    }

    /// Length of the packed parameter vector: `W0, b0, W1, b1, W2, b2[, W3, b3]`, each
    /// weight row-major `(out, in)` as in [`candle_nn::Linear`].
    pub fn param_count(&self) -> usize {
        let a = self.width;
        let base = a * self.in_dim() + a + 2 * (a * a + a);
        if self.global {
            base
        } else {
            base + 4 * a * a + 2 * a
        }
    }

    fn split<'a>(&self, p: &'a [f32]) -> Params<'a> {
        let a = self.width;
        let (w0, p) = p.split_at(a * self.in_dim());
        let (b0, p) = p.split_at(a);
        let (w1, p) = p.split_at(a * a);
        let (b1, p) = p.split_at(a);
        let (w2, p) = p.split_at(a * a);
        let (b2, p) = p.split_at(a);
        let (w3, b3) = if self.global {
            (&p[..0], &p[..0])
        } else {
            p.split_at(4 * a * a)
        };
        Params {
            w0,
            b0,
            w1,
            b1,
            w2,
            b2,
            w3,
            b3,
        }
    }

    fn split_mut<'a>(&self, p: &'a mut [f32]) -> ParamsMut<'a> {
        let a = self.width;
        let (w0, p) = p.split_at_mut(a * self.in_dim());
        let (b0, p) = p.split_at_mut(a);
        let (w1, p) = p.split_at_mut(a * a);
        let (b1, p) = p.split_at_mut(a);
        let (w2, p) = p.split_at_mut(a * a);
        let (b2, p) = p.split_at_mut(a);
        let (w3, b3) = if self.global {
            p.split_at_mut(0)
        } else {
            p.split_at_mut(4 * a * a)
        };
        ParamsMut {
            w0,
            b0,
            w1,
            b1,
            w2,
            b2,
            w3,
            b3,
        }
    }
}

struct Params<'a> {
    w0: &'a [f32],
    b0: &'a [f32],
    w1: &'a [f32],
    b1: &'a [f32],
    w2: &'a [f32],
    b2: &'a [f32],
    w3: &'a [f32],
    b3: &'a [f32],
}

struct ParamsMut<'a> {
    w0: &'a mut [f32],
    b0: &'a mut [f32],
    w1: &'a mut [f32],
    b1: &'a mut [f32],
    w2: &'a mut [f32],
    b2: &'a mut [f32],
    w3: &'a mut [f32],
    b3: &'a mut [f32],
}

/// A row-major `(rows, cols)` view.
fn view(s: &[f32], rows: usize, cols: usize) -> MatRef<'_, f32> {
    MatRef::from_row_major_slice(s, rows, cols)
}

fn view_mut(s: &mut [f32], rows: usize, cols: usize) -> MatMut<'_, f32> {
    MatMut::from_row_major_slice_mut(s, rows, cols)
}

/// `dst (+)= lhs · rhs`, single-threaded (parallelism is over frames).
fn mm(dst: MatMut<'_, f32>, accum: Accum, lhs: MatRef<'_, f32>, rhs: MatRef<'_, f32>) {
    matmul(dst, accum, lhs, rhs, 1.0, Par::Seq);
}

/// `Σ x` over eight interleaved accumulators (vectorisable; the order is fixed, so the
/// result is too).
fn lane_sum(x: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = x.chunks_exact(8);
    let tail = chunks.remainder().iter().sum::<f32>();
    for c in chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += v;
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `Σ x·y`, accumulated as in [`lane_sum`].
fn lane_dot(x: &[f32], y: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (cx, cy) = (x.chunks_exact(8), y.chunks_exact(8));
    let tail = cx
        .remainder()
        .iter()
        .zip(cy.remainder())
        .map(|(a, b)| a * b)
        .sum::<f32>();
    for (a8, b8) in cx.zip(cy) {
        for ((acc, a), b) in acc.iter_mut().zip(a8).zip(b8) {
            *acc += a * b;
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `x ← (x − mean) / sqrt(var_unbiased + ε)` in place; returns `1 / sqrt(var + ε)`.
fn normalise_row(row: &mut [f32]) -> f32 {
    let c = row.len();
    let mean = lane_sum(row) / c as f32;
    for v in row.iter_mut() {
        *v -= mean;
    }
    let var = lane_dot(row, row) / (c.max(2) - 1) as f32;
    let inv = 1.0 / (var + EPS).sqrt();
    for v in row.iter_mut() {
        *v *= inv;
    }
    inv
}

/// The gradient through `ReLU(normalise(z))`, in place on `g` (the output gradient),
/// given the normalised row `ŷ` and its `inv`:
/// `dz = inv · (g' − mean(g') − ŷ · Σ(g' ŷ) / (C − 1))`, `g' = g · [ŷ > 0]`.
fn norm_relu_backward_row(g: &mut [f32], yhat: &[f32], inv: f32) {
    let c = g.len();
    relu_mask(g, yhat);
    let gmean = lane_sum(g) / c as f32;
    let k = lane_dot(g, yhat) / (c.max(2) - 1) as f32;
    for (gv, y) in g.iter_mut().zip(yhat) {
        *gv = inv * (*gv - gmean - y * k);
    }
}

/// Zeroes `g` where the ReLU output `y` is not positive.
fn relu_mask(g: &mut [f32], y: &[f32]) {
    for (gv, yv) in g.iter_mut().zip(y) {
        *gv = if *yv > 0.0 { *gv } else { 0.0 };
    }
}

/// Adds each row of `(rows, cols)` `x` into `acc` (`cols`).
fn add_rows(acc: &mut [f32], x: &[f32], cols: usize) {
    for row in x.chunks(cols) {
        for (a, v) in acc.iter_mut().zip(row) {
            *a += v;
        }
    }
}

/// One frame's intermediates: what the backward pass needs.
struct FrameState<'a> {
    /// `ReLU(W0 x + b0)`, `(N, a)`.
    l: &'a mut [f32],
    /// `ReLU(W1 l + b1)`, `(N, a)`.
    m: &'a mut [f32],
    /// `max_N(W2 m) + b2`, `(a)`.
    g: &'a mut [f32],
    /// The first point holding each maximum, `(a)`.
    arg: &'a mut [u32],
    /// The normalised pre-ReLU output, `(N, 2a)` (or `(a)` for a global block).
    yhat: &'a mut [f32],
    /// `1 / sqrt(var + ε)` of each output row, `(N)` (or 1).
    inv: &'a mut [f32],
}

/// The sizes of all saved intermediates for `f` frames of `n` points.
fn state_len(s: &BlockShape, n: usize) -> [usize; 6] {
    let a = s.width;
    let rows = if s.global { 1 } else { n };
    [n * a, n * a, a, a, rows * s.out_dim(), rows]
}

/// The block's forward pass for one frame: `x` `(N, point_dim)`, `fr` `(frame_dim)`,
/// writes `out` `(N, 2a)` or `(a)`, intermediates into `st`; `u` is `(N, a)` scratch.
#[allow(clippy::too_many_arguments)]
fn forward_frame(
    s: &BlockShape,
    p: &Params,
    n: usize,
    x: &[f32],
    fr: &[f32],
    st: FrameState,
    u: &mut [f32],
    out: &mut [f32],
) {
    let (a, cf, cp, cin) = (s.width, s.frame_dim, s.point_dim, s.in_dim());
    let w0 = view(p.w0, a, cin);
    // l = ReLU(x W0_pᵀ + (W0_f fr + b0))
    let mut bias0 = p.b0.to_vec();
    for (j, b) in bias0.iter_mut().enumerate() {
        *b += lane_dot(fr, &p.w0[j * cin..j * cin + cf]);
    }
    mm(
        view_mut(st.l, n, a),
        Accum::Replace,
        view(x, n, cp),
        w0.subcols(cf, cp).transpose(),
    );
    for row in st.l.chunks_mut(a) {
        for (v, b) in row.iter_mut().zip(&bias0) {
            *v = (*v + b).max(0.0);
        }
    }
    // m = ReLU(l W1ᵀ + b1)
    mm(
        view_mut(st.m, n, a),
        Accum::Replace,
        view(st.l, n, a),
        view(p.w1, a, a).transpose(),
    );
    for row in st.m.chunks_mut(a) {
        for (v, b) in row.iter_mut().zip(p.b1) {
            *v = (*v + b).max(0.0);
        }
    }
    // g = max_N(m W2ᵀ) + b2, remembering the first maximising point
    mm(
        view_mut(u, n, a),
        Accum::Replace,
        view(st.m, n, a),
        view(p.w2, a, a).transpose(),
    );
    st.g.fill(f32::NEG_INFINITY);
    st.arg.fill(0);
    for (pi, row) in u.chunks(a).enumerate() {
        for ((gv, av), v) in st.g.iter_mut().zip(st.arg.iter_mut()).zip(row) {
            let better = *v > *gv;
            *gv = if better { *v } else { *gv };
            *av = if better { pi as u32 } else { *av };
        }
    }
    for (gv, b) in st.g.iter_mut().zip(p.b2) {
        *gv += b;
    }
    if s.global {
        st.yhat.copy_from_slice(st.g);
        st.inv[0] = normalise_row(st.yhat);
        out.copy_from_slice(st.yhat);
        relu_in_place(out);
        return;
    }
    // z = l (W3_l + E_l)ᵀ + broadcast(g (W3_g + E_g)ᵀ + b3); out = ReLU(LN(z))
    let w3 = view(p.w3, 2 * a, 2 * a);
    let mut gt = p.b3.to_vec();
    for (i, t) in gt.iter_mut().enumerate() {
        *t += lane_dot(st.g, &p.w3[i * 2 * a..i * 2 * a + a]);
    }
    for (t, gv) in gt.iter_mut().zip(st.g.iter()) {
        *t += gv;
    }
    let z = &mut *st.yhat;
    mm(
        view_mut(z, n, 2 * a),
        Accum::Replace,
        view(st.l, n, a),
        w3.subcols(a, a).transpose(),
    );
    for ((zrow, lrow), (o, inv)) in z
        .chunks_mut(2 * a)
        .zip(st.l.chunks(a))
        .zip(out.chunks_mut(2 * a).zip(st.inv.iter_mut()))
    {
        for (zv, t) in zrow.iter_mut().zip(&gt) {
            *zv += t;
        }
        for (zv, lv) in zrow[a..].iter_mut().zip(lrow) {
            *zv += lv;
        }
        *inv = normalise_row(zrow);
        for (ov, zv) in o.iter_mut().zip(zrow.iter()) {
            *ov = zv.max(0.0);
        }
    }
}

/// Read-only view of one frame's saved state.
struct FrameSaved<'a> {
    l: &'a [f32],
    m: &'a [f32],
    g: &'a [f32],
    arg: &'a [u32],
    yhat: &'a [f32],
    inv: &'a [f32],
}

/// The backward pass for one frame: `dout` (consumed as scratch) → `dx` `(N,
/// point_dim)` and `dfr` `(frame_dim)`; weight gradients are added into `gp`.
#[allow(clippy::too_many_arguments)]
fn backward_frame(
    s: &BlockShape,
    p: &Params,
    n: usize,
    x: &[f32],
    fr: &[f32],
    st: FrameSaved,
    dout: &mut [f32],
    gp: &mut ParamsMut,
    dx: &mut [f32],
    dfr: &mut [f32],
) {
    let (a, cf, cp, cin) = (s.width, s.frame_dim, s.point_dim, s.in_dim());
    let mut dl = vec![0f32; n * a];
    let mut dg = vec![0f32; a];
    if s.global {
        norm_relu_backward_row(dout, st.yhat, st.inv[0]);
        dg.copy_from_slice(dout);
    } else {
        let w3 = view(p.w3, 2 * a, 2 * a);
        let dz = dout;
        let mut dzs = vec![0f32; 2 * a];
        for ((grow, yrow), inv) in dz.chunks_mut(2 * a).zip(st.yhat.chunks(2 * a)).zip(st.inv) {
            norm_relu_backward_row(grow, yrow, *inv);
            for (acc, v) in dzs.iter_mut().zip(grow.iter()) {
                *acc += v;
            }
        }
        for (b, v) in gp.b3.iter_mut().zip(&dzs) {
            *b += v;
        }
        // W3's columns for g: an outer product (g is broadcast over the points).
        for (i, dzi) in dzs.iter().enumerate() {
            for (w, gv) in gp.w3[i * 2 * a..i * 2 * a + a].iter_mut().zip(st.g) {
                *w += dzi * gv;
            }
        }
        mm(
            view_mut(gp.w3, 2 * a, 2 * a).subcols_mut(a, a),
            Accum::Add,
            view(dz, n, 2 * a).transpose(),
            view(st.l, n, a),
        );
        // dg = dzs (W3_g + E_g); dl = dz (W3_l + E_l)
        for (j, d) in dg.iter_mut().enumerate() {
            *d = dzs[j]
                + (0..2 * a)
                    .map(|i| dzs[i] * p.w3[i * 2 * a + j])
                    .sum::<f32>();
        }
        mm(
            view_mut(&mut dl, n, a),
            Accum::Replace,
            view(dz, n, 2 * a),
            w3.subcols(a, a),
        );
        for (drow, zrow) in dl.chunks_mut(a).zip(dz.chunks(2 * a)) {
            for (d, zv) in drow.iter_mut().zip(&zrow[a..]) {
                *d += zv;
            }
        }
    }
    // Through the max: only each channel's winning point receives a gradient.
    let mut dm = vec![0f32; n * a];
    for (b, v) in gp.b2.iter_mut().zip(&dg) {
        *b += v;
    }
    for (c, (dgc, pi)) in dg.iter().zip(st.arg).enumerate() {
        let pi = *pi as usize;
        let mrow = &st.m[pi * a..pi * a + a];
        for (w, mv) in gp.w2[c * a..c * a + a].iter_mut().zip(mrow) {
            *w += dgc * mv;
        }
        for (d, w) in dm[pi * a..pi * a + a]
            .iter_mut()
            .zip(&p.w2[c * a..c * a + a])
        {
            *d += dgc * w;
        }
    }
    relu_mask(&mut dm, st.m);
    add_rows(gp.b1, &dm, a);
    mm(
        view_mut(gp.w1, a, a),
        Accum::Add,
        view(&dm, n, a).transpose(),
        view(st.l, n, a),
    );
    mm(
        view_mut(&mut dl, n, a),
        Accum::Add,
        view(&dm, n, a),
        view(p.w1, a, a),
    );
    relu_mask(&mut dl, st.l);
    let mut dft = vec![0f32; a];
    add_rows(&mut dft, &dl, a);
    for (b, v) in gp.b0.iter_mut().zip(&dft) {
        *b += v;
    }
    mm(
        view_mut(gp.w0, a, cin).subcols_mut(cf, cp),
        Accum::Add,
        view(&dl, n, a).transpose(),
        view(x, n, cp),
    );
    for (j, dj) in dft.iter().enumerate() {
        for (w, f) in gp.w0[j * cin..j * cin + cf].iter_mut().zip(fr) {
            *w += dj * f;
        }
    }
    mm(
        view_mut(dx, n, cp),
        Accum::Replace,
        view(&dl, n, a),
        view(p.w0, a, cin).subcols(cf, cp),
    );
    for (k, d) in dfr.iter_mut().enumerate() {
        *d = (0..a).map(|j| dft[j] * p.w0[j * cin + k]).sum::<f32>();
    }
}

/// Every frame's intermediates, kept between the forward and the backward pass.
struct Saved {
    l: Vec<f32>,
    m: Vec<f32>,
    g: Vec<f32>,
    arg: Vec<u32>,
    yhat: Vec<f32>,
    inv: Vec<f32>,
}

/// The fused block as a candle operation: `(points, params)` or `(points, frame,
/// params)`.
struct BlockOp {
    shape: BlockShape,
    /// Keep the intermediates for the backward pass (only when a gradient is needed).
    save: bool,
    saved: Mutex<Option<Saved>>,
}

impl BlockOp {
    /// Checks the argument shapes; returns (F, N).
    fn check(
        &self,
        points: &Layout,
        frame: Option<&Layout>,
        params: &Layout,
    ) -> Result<(usize, usize)> {
        let s = &self.shape;
        let &[f, n, c] = points.dims() else {
            bail!(
                "pointnet block: points must be (F, N, C), got {:?}",
                points.dims()
            )
        };
        if c != s.point_dim {
            bail!(
                "pointnet block: {c} point channels, expected {}",
                s.point_dim
            );
        }
        if let Some(fl) = frame
            && fl.dims() != [f, s.frame_dim]
        {
            bail!(
                "pointnet block: frame features {:?}, expected ({f}, {})",
                fl.dims(),
                s.frame_dim
            );
        }
        if params.shape().elem_count() != s.param_count() {
            bail!(
                "pointnet block: {} parameters, expected {}",
                params.shape().elem_count(),
                s.param_count()
            );
        }
        Ok((f, n))
    }

    fn forward(
        &self,
        f: usize,
        n: usize,
        x: &[f32],
        fr: &[f32],
        params: &[f32],
    ) -> (Vec<f32>, Shape) {
        let s = self.shape;
        let p = s.split(params);
        let od = s.out_dim();
        let (cf, cp) = (s.frame_dim, s.point_dim);
        let out_rows = if s.global { 1 } else { n };
        let mut out = vec![0f32; f * out_rows * od];
        let lens = state_len(&s, n);
        let run = |fi: usize, st: FrameState, o: &mut [f32]| {
            let mut u = vec![0f32; n * s.width];
            forward_frame(
                &s,
                &p,
                n,
                &x[fi * n * cp..(fi + 1) * n * cp],
                &fr[fi * cf..(fi + 1) * cf],
                st,
                &mut u,
                o,
            );
        };
        if self.save {
            let mut sv = Saved {
                l: vec![0.0; f * lens[0]],
                m: vec![0.0; f * lens[1]],
                g: vec![0.0; f * lens[2]],
                arg: vec![0; f * lens[3]],
                yhat: vec![0.0; f * lens[4]],
                inv: vec![0.0; f * lens[5]],
            };
            out.par_chunks_mut(out_rows * od)
                .zip(sv.l.par_chunks_mut(lens[0]))
                .zip(sv.m.par_chunks_mut(lens[1]))
                .zip(sv.g.par_chunks_mut(lens[2]))
                .zip(sv.arg.par_chunks_mut(lens[3]))
                .zip(sv.yhat.par_chunks_mut(lens[4]))
                .zip(sv.inv.par_chunks_mut(lens[5]))
                .enumerate()
                .for_each(|(fi, ((((((o, l), m), g), arg), yhat), inv))| {
                    run(
                        fi,
                        FrameState {
                            l,
                            m,
                            g,
                            arg,
                            yhat,
                            inv,
                        },
                        o,
                    )
                });
            *self.saved.lock().unwrap_or_else(|e| e.into_inner()) = Some(sv);
        } else {
            out.par_chunks_mut(out_rows * od)
                .enumerate()
                .for_each(|(fi, o)| {
                    let mut l = vec![0.0; lens[0]];
                    let mut m = vec![0.0; lens[1]];
                    let mut g = vec![0.0; lens[2]];
                    let mut arg = vec![0; lens[3]];
                    let mut yhat = vec![0.0; lens[4]];
                    let mut inv = vec![0.0; lens[5]];
                    let st = FrameState {
                        l: &mut l,
                        m: &mut m,
                        g: &mut g,
                        arg: &mut arg,
                        yhat: &mut yhat,
                        inv: &mut inv,
                    };
                    run(fi, st, o)
                });
        }
        let shape = if s.global {
            Shape::from((f, od))
        } else {
            Shape::from((f, n, od))
        };
        (out, shape)
    }

    /// Gradients `(d points, d frame, d params)` for the output gradient `grad`.
    fn backward(
        &self,
        points: &Tensor,
        frame: Option<&Tensor>,
        params: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Tensor)> {
        let s = self.shape;
        let (f, n, _) = points.dims3()?;
        let grad = grad.contiguous()?;
        let (xs, xl) = points.storage_and_layout();
        let (ps, pl) = params.storage_and_layout();
        let (gs, gl) = grad.storage_and_layout();
        let (Storage::Cpu(xs), Storage::Cpu(ps), Storage::Cpu(gs)) = (&*xs, &*ps, &*gs) else {
            bail!("pointnet block: the fused kernel runs on the CPU only")
        };
        let x = f32_slice(xs, xl, "pointnet block points")?;
        let params_v = f32_slice(ps, pl, "pointnet block parameters")?;
        let gout = f32_slice(gs, gl, "pointnet block output gradient")?;
        let frame_guard = frame.map(|t| t.storage_and_layout());
        let fr: &[f32] = match &frame_guard {
            None => &[],
            Some((st, l)) => match &**st {
                Storage::Cpu(cs) => f32_slice(cs, l, "pointnet block frame features")?,
                _ => bail!("pointnet block: the fused kernel runs on the CPU only"),
            },
        };
        let saved = self.saved.lock().unwrap_or_else(|e| e.into_inner()).take();
        let saved = match saved {
            Some(sv) => sv,
            None => {
                // Backward without a saved forward (e.g. a second backward): recompute.
                let again = BlockOp {
                    shape: s,
                    save: true,
                    saved: Mutex::new(None),
                };
                again.forward(f, n, x, fr, params_v);
                let sv = again.saved.lock().unwrap_or_else(|e| e.into_inner()).take();
                sv.ok_or_else(|| candle_core::Error::Msg("pointnet block: no saved state".into()))?
            }
        };
        let p = s.split(params_v);
        let (cf, cp, od) = (s.frame_dim, s.point_dim, s.out_dim());
        let out_rows = if s.global { 1 } else { n };
        let lens = state_len(&s, n);
        let want_dx = points.track_op();
        let want_dfr = frame.is_some_and(|t| t.track_op());
        // Frame features may have no channels: chunk their buffer by at least 1.
        let cf1 = cf.max(1);
        let mut dx = vec![0f32; f * n * cp];
        let mut dfr = vec![0f32; f * cf1];
        let partials: Vec<Vec<f32>> = dx
            .par_chunks_mut(FRAMES_PER_TASK * n * cp)
            .zip(dfr.par_chunks_mut(FRAMES_PER_TASK * cf1))
            .enumerate()
            .map(|(t, (dx_t, dfr_t))| {
                let mut gpv = vec![0f32; s.param_count()];
                let mut gp = s.split_mut(&mut gpv);
                let mut dout = vec![0f32; out_rows * od];
                let first = t * FRAMES_PER_TASK;
                for (k, (dx_f, dfr_f)) in dx_t
                    .chunks_mut(n * cp)
                    .zip(dfr_t.chunks_mut(cf1))
                    .enumerate()
                {
                    let fi = first + k;
                    let part = |v: usize| fi * lens[v]..(fi + 1) * lens[v];
                    dout.copy_from_slice(&gout[fi * out_rows * od..(fi + 1) * out_rows * od]);
                    let st = FrameSaved {
                        l: &saved.l[part(0)],
                        m: &saved.m[part(1)],
                        g: &saved.g[part(2)],
                        arg: &saved.arg[part(3)],
                        yhat: &saved.yhat[part(4)],
                        inv: &saved.inv[part(5)],
                    };
                    backward_frame(
                        &s,
                        &p,
                        n,
                        &x[fi * n * cp..(fi + 1) * n * cp],
                        &fr[fi * cf..(fi + 1) * cf],
                        st,
                        &mut dout,
                        &mut gp,
                        dx_f,
                        &mut dfr_f[..cf],
                    );
                }
                gpv
            })
            .collect();
        // Partials added in task order: independent of the thread count.
        let mut gparams = vec![0f32; s.param_count()];
        for part in partials {
            for (a, v) in gparams.iter_mut().zip(part) {
                *a += v;
            }
        }
        let dev = Device::Cpu;
        let dx = if want_dx {
            Some(Tensor::from_vec(dx, (f, n, cp), &dev)?)
        } else {
            None
        };
        let dfr = if want_dfr {
            dfr.truncate(f * cf);
            Some(Tensor::from_vec(dfr, (f, cf), &dev)?)
        } else {
            None
        };
        let gparams = Tensor::from_vec(gparams, params.shape(), &dev)?;
        Ok((dx, dfr, gparams))
    }
}

impl CustomOp2 for BlockOp {
    fn name(&self) -> &'static str {
        "toch-pointnet-block"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (f, n) = self.check(l1, None, l2)?;
        let x = f32_slice(s1, l1, "pointnet block points")?;
        let params = f32_slice(s2, l2, "pointnet block parameters")?;
        let (out, shape) = self.forward(f, n, x, &[], params);
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(
        &self,
        points: &Tensor,
        params: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, _, dp) = self.backward(points, None, params, grad)?;
        Ok((dx, Some(dp)))
    }
}

impl CustomOp3 for BlockOp {
    fn name(&self) -> &'static str {
        "toch-pointnet-block"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (f, n) = self.check(l1, Some(l2), l3)?;
        let x = f32_slice(s1, l1, "pointnet block points")?;
        let fr = f32_slice(s2, l2, "pointnet block frame features")?;
        let params = f32_slice(s3, l3, "pointnet block parameters")?;
        let (out, shape) = self.forward(f, n, x, fr, params);
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(
        &self,
        points: &Tensor,
        frame: &Tensor,
        params: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dfr, dp) = self.backward(points, Some(frame), params, grad)?;
        Ok((dx, dfr, Some(dp)))
    }
}

/// The block on `points` `(F, N, point_dim)` and optional per-frame features `frame`
/// `(F, frame_dim)` broadcast over the points, with the packed parameters `params`
/// (see [`BlockShape::param_count`]): `(F, N, 2a)`, or `(F, a)` for a global block, the
/// final ReLU included. CPU and f32 only.
pub(crate) fn pointnet_block(
    shape: BlockShape,
    frame: Option<&Tensor>,
    points: &Tensor,
    params: &Tensor,
) -> Result<Tensor> {
    let save = points.track_op() || params.track_op() || frame.is_some_and(|t| t.track_op());
    let op = BlockOp {
        shape,
        save,
        saved: Mutex::new(None),
    };
    let points = points.contiguous()?;
    let params = params.contiguous()?;
    match frame {
        Some(fr) => points.apply_op3(&fr.contiguous()?, &params, op),
        None => points.apply_op2(&params, op),
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor, Var};
    use candle_nn::{VarBuilder, VarMap};

    use crate::fused::tests::max_abs_diff;
    use crate::layers::PointNetBlock;

    fn random_var(shape: &[usize]) -> Var {
        Var::from_tensor(&Tensor::randn(0f32, 1f32, shape, &Device::Cpu).unwrap()).unwrap()
    }

    /// The fused kernel equals the composed block in value and in every gradient
    /// (inputs and parameters), for plain, frame-conditioned, two-part and global
    /// blocks, over more frames than one backward task holds.
    #[test]
    fn fused_block_matches_composed_block() {
        let (f, n, a) = (2 * super::FRAMES_PER_TASK + 1, 7, 6);
        // (frame channels, point part channels, global)
        let cases: [(usize, &[usize], bool); 4] = [
            (0, &[5], false),
            (4, &[3], false),
            (0, &[5, 1], false),
            (0, &[5], true),
        ];
        for (cf, parts, global) in cases {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
            let cin = cf + parts.iter().sum::<usize>();
            let block = PointNetBlock::new(cin, a, global, vb).unwrap();
            // Random biases (the default initialisation is small) so every term matters.
            for (name, v) in vm.data().lock().unwrap().iter() {
                if name.ends_with("bias") {
                    v.set(&Tensor::randn(0f32, 0.5, v.shape(), &Device::Cpu).unwrap())
                        .unwrap();
                }
            }
            let frame = (cf > 0).then(|| random_var(&[f, cf]));
            let points: Vec<Var> = parts.iter().map(|&c| random_var(&[f, n, c])).collect();
            let pts: Vec<&Tensor> = points.iter().map(|v| v.as_tensor()).collect();
            let fr = frame.as_ref().map(|v| v.as_tensor());
            let fused = block.forward_parts(fr, &pts).unwrap();
            let composed = block.forward_parts_composed(fr, &pts).unwrap();
            assert_eq!(fused.dims(), composed.dims());
            let d = max_abs_diff(&fused, &composed);
            assert!(
                d < 1e-4,
                "case {cf}/{parts:?}/{global}: outputs differ by {d}"
            );
            // Not vacuous: the ReLU cuts and the output varies.
            let zeros = fused.eq(0f32).unwrap().to_dtype(DType::F32).unwrap();
            let frac = zeros.mean_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(frac > 0.05 && frac < 0.95, "zero fraction {frac}");

            let w = Tensor::randn(0f32, 1f32, fused.dims(), &Device::Cpu).unwrap();
            let ga = (&fused * &w)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let gb = (&composed * &w)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let mut wrt: Vec<(String, Var)> = vm
                .data()
                .lock()
                .unwrap()
                .iter()
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect();
            wrt.extend(points.iter().map(|v| ("points".to_string(), v.clone())));
            wrt.extend(frame.iter().map(|v| ("frame".to_string(), v.clone())));
            for (name, v) in &wrt {
                let (a, b) = (ga.get(v.as_tensor()), gb.get(v.as_tensor()));
                let (Some(a), Some(b)) = (a, b) else {
                    panic!("case {cf}/{parts:?}/{global}: no gradient for {name}")
                };
                let scale = b
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                let d = max_abs_diff(a, b);
                assert!(
                    d <= 1e-4 * scale.max(1.0),
                    "case {cf}/{parts:?}/{global}: gradient of {name} differs by {d} (scale {scale})"
                );
            }
        }
    }

    /// Same values and gradients, bit for bit, on one thread and on three.
    #[test]
    fn fused_block_is_independent_of_thread_count() {
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let vm = VarMap::new();
                let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
                let block = PointNetBlock::new(5, 8, false, vb).unwrap();
                // Deterministic parameters (the initialiser is not seeded).
                for (k, v) in vm.data().lock().unwrap().iter() {
                    let len = v.elem_count();
                    let phase = k.len() as f32;
                    let t = Tensor::arange(phase, phase + len as f32, &Device::Cpu)
                        .unwrap()
                        .sin()
                        .unwrap()
                        .reshape(v.shape())
                        .unwrap();
                    v.set(&(t * 0.4).unwrap()).unwrap();
                }
                let x = Var::from_tensor(
                    &Tensor::arange(0f32, 21.0 * 50.0 * 5.0, &Device::Cpu)
                        .unwrap()
                        .reshape((21, 50, 5))
                        .unwrap()
                        .sin()
                        .unwrap(),
                )
                .unwrap();
                let y = block.forward(x.as_tensor()).unwrap();
                let grads = (&y * &y).unwrap().sum_all().unwrap().backward().unwrap();
                let mut out = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                out.extend(
                    grads
                        .get(x.as_tensor())
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap(),
                );
                let data = vm.data().lock().unwrap();
                let mut names: Vec<_> = data.keys().cloned().collect();
                names.sort();
                for name in names {
                    let g = grads.get(data[&name].as_tensor()).unwrap();
                    out.extend(g.flatten_all().unwrap().to_vec1::<f32>().unwrap());
                }
                out
            })
        };
        let one = run(1);
        let three = run(3);
        assert_eq!(one.len(), three.len());
        assert!(
            one.iter()
                .zip(&three)
                .all(|(a, b)| a.to_bits() == b.to_bits())
        );
    }
}
