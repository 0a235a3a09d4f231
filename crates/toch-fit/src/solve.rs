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
    /// L-BFGS (memory `m`) with a Moré–Thuente line search, at most `max_iters` per stage.
    Lbfgs {
        /// Iteration cap per stage.
        max_iters: u64,
        /// History length.
        memory: usize,
    },
    /// Adam with the official schedule: `iters` iterations, learning rate `lr`, halved
    /// every `step` iterations.
    Adam {
        /// Iterations.
        iters: usize,
        /// Learning rate.
        lr: f64,
        /// Halve the rate every this many iterations.
        step: usize,
    },
}

/// What one stage did.
#[derive(Debug, Clone, PartialEq)]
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

/// The objective restricted to the unmasked parameters (masked ones stay at `base`).
struct Masked<'a, 'b> {
    objective: &'a Objective<'b>,
    base: Vec<f64>,
    free: Vec<usize>,
    /// x_i = scale_i · z_i: a diagonal (Jacobi) preconditioner.
    scale: Vec<f64>,
    cache: Mutex<Option<CachedEval>>,
    evaluations: Mutex<u64>,
}

impl Masked<'_, '_> {
    fn full(&self, z: &[f64]) -> Vec<f64> {
        let mut x = self.base.clone();
        for (k, &i) in self.free.iter().enumerate() {
            x[i] = z[k] * self.scale[k];
        }
        x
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
        let g: Vec<f64> = self
            .free
            .iter()
            .zip(&self.scale)
            .map(|(&i, s)| e.gradient[i] * s)
            .collect();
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

/// Minimises `objective` over the parameters in `free`, starting at `x` (updated).
pub(crate) fn minimise(
    objective: &Objective,
    x: &mut Vec<f64>,
    free: Vec<usize>,
    solver: Solver,
) -> StageReport {
    // Jacobi preconditioning: each variable scaled by 1/√(Gauss-Newton diagonal).
    let diag = objective.hessian_diagonal(x);
    let floor = diag.iter().copied().fold(0.0, f64::max) * 1e-12 + f64::MIN_POSITIVE;
    let scale: Vec<f64> = free
        .iter()
        .map(|&i| 1.0 / diag[i].max(floor).sqrt())
        .collect();
    let problem = Masked {
        objective,
        base: x.clone(),
        free,
        scale,
        cache: Mutex::new(None),
        evaluations: Mutex::new(0),
    };
    let z0: Vec<f64> = problem
        .free
        .iter()
        .zip(&problem.scale)
        .map(|(&i, s)| x[i] / s)
        .collect();
    if z0.is_empty() {
        return StageReport {
            iterations: 0,
            evaluations: 0,
            cost: objective.evaluate(x).cost,
            stopped: "nothing to fit".into(),
        };
    }
    let (z, iterations, cost, stopped) = match solver {
        Solver::Lbfgs { max_iters, memory } => lbfgs(&problem, z0, max_iters, memory),
        Solver::Adam { iters, lr, step } => adam(&problem, z0, iters, lr, step),
    };
    *x = problem.full(&z);
    let evaluations = *problem
        .evaluations
        .lock()
        .expect("no panics while counting");
    StageReport {
        iterations,
        evaluations,
        cost,
        stopped,
    }
}

fn lbfgs(
    problem: &Masked,
    z0: Vec<f64>,
    max_iters: u64,
    memory: usize,
) -> (Vec<f64>, u64, f64, String) {
    let fallback = |why: String| {
        let (c, _) = problem.eval(&z0);
        (z0.clone(), 0, c, why)
    };
    let Ok(ls) = MoreThuenteLineSearch::new().with_c(1e-4, 0.9) else {
        return fallback("line-search set-up failed".into());
    };
    let Ok(solver) = LBFGS::new(ls, memory)
        .with_tolerance_grad(1e-12)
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
