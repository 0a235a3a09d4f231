//! Minimisers: argmin's L-BFGS (the production path) and the official Adam schedule (for
//! comparison), both on the same analytic gradients, with a mask for staged fitting.

use std::sync::Mutex;

use argmin::core::{CostFunction, Error, Executor, Gradient, State, TerminationStatus};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;

use crate::objective::Objective;

/// Which minimiser.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Solver {
    /// L-BFGS (memory `m`) with a Moré–Thuente line search, block-Jacobi preconditioned
    /// (each frame's Gauss-Newton block), at most `max_iters` per stage.
    Lbfgs {
        /// Iteration cap per stage.
        max_iters: u64,
        /// History length.
        memory: usize,
        /// Convergence, metres: the stage stops once the decrease still to come (as the
        /// preconditioned gradient predicts it, ½‖∇_z E‖²) is below what a change of the
        /// correspondences' RMS error by this much costs. 0 runs to the cap or to
        /// machine precision.
        tolerance_m: f64,
    },
    /// Adam with the official schedule: `iters` iterations, learning rate `lr`, halved
    /// every `step` iterations, in the parameters' own units (radians, metres).
    Adam {
        /// Iterations.
        iters: usize,
        /// Learning rate.
        lr: f64,
        /// Halve the rate every this many iterations.
        step: usize,
    },
}

impl Solver {
    /// L-BFGS with the defaults: memory 10, converged at a 3 µm change of the
    /// correspondence RMS error (far below the field's own precision).
    pub fn lbfgs(max_iters: u64) -> Solver {
        Solver::Lbfgs {
            max_iters,
            memory: 10,
            tolerance_m: 3e-6,
        }
    }
}

/// What one stage did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StageReport {
    /// Iterations run.
    pub iterations: u64,
    /// Objective evaluations (cost and gradient together).
    pub evaluations: u64,
    /// Final objective value.
    pub cost: f64,
    /// Why it stopped.
    pub stopped: String,
}

/// The last evaluation: (point, cost, gradient).
type CachedEval = (Vec<f64>, f64, Vec<f64>);

/// A linear change of variables `x = base + P z` over the free parameters, with `P`
/// block-diagonal: `L⁻ᵀ` per block, `L Lᵀ` the block's Gauss-Newton Hessian. In `z` the
/// curvature within each frame is about the identity, which lets L-BFGS converge in
/// about a hundred iterations on a problem whose raw conditioning (distal finger joints
/// seen by few points next to a translation seen by all) needs many hundreds.
struct Preconditioner {
    /// Per block: the parameter indices (into `x`) and the lower Cholesky factor; `None`
    /// is the identity.
    blocks: Vec<(Vec<usize>, Option<faer::Mat<f64>>)>,
}

impl Preconditioner {
    /// The identity on `free` (the official Adam runs in the parameters' own units).
    fn identity(free: &[usize]) -> Preconditioner {
        Preconditioner {
            blocks: vec![(free.to_vec(), None)],
        }
    }

    /// From the Gauss-Newton blocks at `x`, restricted to `free`.
    fn gauss_newton(objective: &Objective, x: &[f64], free: &[usize]) -> Preconditioner {
        let hb = objective.hessian_blocks(x);
        let (s, fl) = (objective.model.num_betas(), objective.frame_len());
        let mut blocks = Vec::with_capacity(hb.frames.len() + 1);
        let shape: Vec<usize> = free.iter().copied().filter(|&i| i < s).collect();
        if !shape.is_empty() {
            blocks.push(Self::factor(shape, 0, &hb.shape, s));
        }
        // Each frame's block is freed once it is factored: at 4,000 frames the blocks
        // alone are ~80 MB, which would otherwise sit beside their factors.
        for (t, block) in hb.frames.into_iter().enumerate() {
            let o = s + t * fl;
            let idx: Vec<usize> = free
                .iter()
                .copied()
                .filter(|&i| (o..o + fl).contains(&i))
                .collect();
            if !idx.is_empty() {
                blocks.push(Self::factor(idx, o, &block, fl));
            }
        }
        Preconditioner { blocks }
    }

    /// The block of the parameters `idx` (into `x`) of the row-major `n × n` Hessian
    /// block `h` that starts at `o` in `x`: the indices and the damped block's lower
    /// Cholesky factor (`None` when it is not finite).
    fn factor(
        idx: Vec<usize>,
        o: usize,
        h: &[f64],
        n: usize,
    ) -> (Vec<usize>, Option<faer::Mat<f64>>) {
        let m = idx.len();
        let at = |p: usize, q: usize| h[(idx[p] - o) * n + (idx[q] - o)];
        // Damping caps each block's condition number near 1e5: directions whose only
        // curvature is a weak prior, or none (fingers nothing observes), would otherwise
        // take Newton steps that fling them about — steps the cost does not see and the
        // hand does.
        let top = (0..m).map(|p| at(p, p)).fold(0.0, f64::max);
        let damp = top * 1e-5 + f64::MIN_POSITIVE.sqrt();
        let a = faer::Mat::<f64>::from_fn(m, m, |p, q| at(p, q) + if p == q { damp } else { 0.0 });
        let l = match a.llt(faer::Side::Lower) {
            Ok(llt) => llt.L().to_owned(),
            // Not positive definite (only with non-finite input): the diagonal.
            Err(_) => faer::Mat::<f64>::from_fn(m, m, |p, q| {
                if p == q {
                    at(p, p).max(damp).sqrt()
                } else {
                    0.0
                }
            }),
        };
        let finite = (0..m).all(|q| (0..m).all(|p| l[(p, q)].is_finite()));
        (idx, finite.then_some(l))
    }

    /// Number of free parameters.
    fn len(&self) -> usize {
        self.blocks.iter().map(|(i, _)| i.len()).sum()
    }

    /// `x = base + P z`.
    fn to_x(&self, base: &[f64], z: &[f64]) -> Vec<f64> {
        let mut x = base.to_vec();
        let mut o = 0;
        for (idx, l) in &self.blocks {
            let m = idx.len();
            let zb = &z[o..o + m];
            match l {
                None => {
                    for (&i, v) in idx.iter().zip(zb) {
                        x[i] += v;
                    }
                }
                Some(l) => {
                    let mut y = faer::Mat::<f64>::from_fn(m, 1, |p, _| zb[p]);
                    faer::linalg::triangular_solve::solve_upper_triangular_in_place(
                        l.transpose(),
                        y.as_mut(),
                        faer::Par::Seq,
                    );
                    for (p, &i) in idx.iter().enumerate() {
                        x[i] += y[(p, 0)];
                    }
                }
            }
            o += m;
        }
        x
    }

    /// `∂E/∂z = Pᵀ ∂E/∂x`.
    fn gradient(&self, gx: &[f64]) -> Vec<f64> {
        let mut g = Vec::with_capacity(self.len());
        for (idx, l) in &self.blocks {
            match l {
                None => g.extend(idx.iter().map(|&i| gx[i])),
                Some(l) => {
                    let mut y = faer::Mat::<f64>::from_fn(idx.len(), 1, |p, _| gx[idx[p]]);
                    faer::linalg::triangular_solve::solve_lower_triangular_in_place(
                        l.as_ref(),
                        y.as_mut(),
                        faer::Par::Seq,
                    );
                    g.extend((0..idx.len()).map(|p| y[(p, 0)]));
                }
            }
        }
        g
    }
}

/// The objective over the free parameters, in preconditioned coordinates `z` (the
/// others stay at `base`).
struct Masked<'a, 'b> {
    objective: &'a Objective<'b>,
    base: Vec<f64>,
    map: Preconditioner,
    cache: Mutex<Option<CachedEval>>,
    evaluations: Mutex<u64>,
}

impl<'a, 'b> Masked<'a, 'b> {
    fn new(objective: &'a Objective<'b>, x: &[f64], map: Preconditioner) -> Masked<'a, 'b> {
        Masked {
            objective,
            base: x.to_vec(),
            map,
            cache: Mutex::new(None),
            evaluations: Mutex::new(0),
        }
    }

    fn evaluations(&self) -> u64 {
        *self.evaluations.lock().expect("no panics while counting")
    }

    fn full(&self, z: &[f64]) -> Vec<f64> {
        self.map.to_x(&self.base, z)
    }

    /// Cost and gradient from one evaluation, cached for argmin's separate calls.
    fn eval(&self, z: &[f64]) -> (f64, Vec<f64>) {
        let mut cache = self
            .cache
            .lock()
            .expect("no panics while holding the cache");
        if let Some((zc, c, g)) = cache.as_ref()
            && zc.as_slice() == z
        {
            return (*c, g.clone());
        }
        let e = self.objective.evaluate(&self.full(z));
        *self.evaluations.lock().expect("no panics while counting") += 1;
        let g = self.map.gradient(&e.gradient);
        // Non-finite values (degenerate input) become an infinite cost, so line searches
        // step back rather than walk into NaN.
        let cost = if e.cost.is_finite() && g.iter().all(|v| v.is_finite()) {
            e.cost
        } else {
            f64::INFINITY
        };
        *cache = Some((z.to_vec(), cost, g.clone()));
        (cost, g)
    }
}

/// What argmin owns: a reference, so that the cache and counters stay readable.
struct Shared<'r, 'a, 'b>(&'r Masked<'a, 'b>);

impl CostFunction for Shared<'_, '_, '_> {
    type Param = Vec<f64>;
    type Output = f64;
    fn cost(&self, z: &Vec<f64>) -> Result<f64, Error> {
        Ok(self.0.eval(z).0)
    }
}

impl Gradient for Shared<'_, '_, '_> {
    type Param = Vec<f64>;
    type Gradient = Vec<f64>;
    fn gradient(&self, z: &Vec<f64>) -> Result<Vec<f64>, Error> {
        Ok(self.0.eval(z).1)
    }
}

/// Minimises `objective` over the parameters in `free` (sorted), starting at `x`
/// (updated).
pub(crate) fn minimise(
    objective: &Objective,
    x: &mut Vec<f64>,
    free: Vec<usize>,
    solver: Solver,
) -> StageReport {
    if free.is_empty() {
        return StageReport {
            iterations: 0,
            evaluations: 0,
            cost: objective.evaluate(x).cost,
            stopped: "nothing to fit".into(),
        };
    }
    let map = match solver {
        Solver::Adam { .. } => Preconditioner::identity(&free),
        Solver::Lbfgs { .. } => Preconditioner::gauss_newton(objective, x, &free),
    };
    let problem = Masked::new(objective, x, map);
    let z0 = vec![0.0; problem.map.len()];
    let (z, iterations, cost, stopped) = match solver {
        Solver::Adam { iters, lr, step } => adam(&problem, z0, iters, lr, step),
        Solver::Lbfgs {
            max_iters,
            memory,
            tolerance_m,
        } => {
            // The correspondence term costs corr/3 per squared metre of RMS error.
            let per_m2 = if objective.weights.corr > 0.0 {
                objective.weights.corr / 3.0
            } else {
                1.0
            };
            let tol_grad = (2.0 * per_m2).sqrt() * tolerance_m;
            lbfgs(&problem, z0, max_iters, memory, tol_grad)
        }
    };
    *x = problem.full(&z);
    StageReport {
        iterations,
        evaluations: problem.evaluations(),
        cost,
        stopped,
    }
}

fn lbfgs(
    problem: &Masked,
    z0: Vec<f64>,
    max_iters: u64,
    memory: usize,
    tol_grad: f64,
) -> (Vec<f64>, u64, f64, String) {
    let fallback = |why: String| {
        let (c, _) = problem.eval(&z0);
        (z0.clone(), 0, c, why)
    };
    let Ok(ls) = MoreThuenteLineSearch::new().with_c(1e-4, 0.9) else {
        return fallback("line-search set-up failed".into());
    };
    let Ok(solver) = LBFGS::new(ls, memory)
        .with_tolerance_grad(tol_grad)
        .and_then(|s| s.with_tolerance_cost(1e-15))
    else {
        return fallback("solver set-up failed".into());
    };
    let run = Executor::new(Shared(problem), solver)
        .configure(|s| s.param(z0.clone()).max_iters(max_iters))
        .timer(false)
        .run();
    match run {
        Ok(res) => {
            let st = res.state();
            let z = st.get_best_param().cloned().unwrap_or_else(|| z0.clone());
            let why = match st.get_termination_status() {
                TerminationStatus::Terminated(r) => format!("{r:?}"),
                TerminationStatus::NotTerminated => "not terminated".into(),
            };
            (z, st.get_iter(), st.get_best_cost(), why)
        }
        // argmin stops with an error when the line search cannot make progress (at the
        // optimum to machine precision, typically): keep the best point seen.
        Err(e) => {
            let best = problem.cache.lock().expect("no panics").clone();
            match best {
                Some((z, c, _)) if c.is_finite() && c <= problem.eval(&z0).0 => {
                    (z, 0, c, format!("stopped: {e}"))
                }
                _ => fallback(format!("stopped: {e}")),
            }
        }
    }
}

fn adam(
    problem: &Masked,
    mut z: Vec<f64>,
    iters: usize,
    lr: f64,
    step: usize,
) -> (Vec<f64>, u64, f64, String) {
    let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8);
    let mut m = vec![0.0; z.len()];
    let mut v = vec![0.0; z.len()];
    for it in 0..iters {
        let (_, g) = problem.eval(&z);
        let rate = lr * 0.5f64.powi((it / step.max(1)) as i32);
        let (c1, c2) = (1.0 - b1.powi(it as i32 + 1), 1.0 - b2.powi(it as i32 + 1));
        for k in 0..z.len() {
            m[k] = b1 * m[k] + (1.0 - b1) * g[k];
            v[k] = b2 * v[k] + (1.0 - b2) * g[k] * g[k];
            z[k] -= rate * (m[k] / c1) / ((v[k] / c2).sqrt() + eps);
        }
    }
    let (c, _) = problem.eval(&z);
    (z, iters as u64, c, "iteration budget".into())
}
