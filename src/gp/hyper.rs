//! Hyperparameter fitting: maximize the exact GP's log marginal likelihood (summed over outputs,
//! one shared kernel) over θ = (ln ℓ, ln σ_f², ln σ_n²) with L-BFGS and seeded restarts.
//!
//! * Data: inputs and outputs are standardized with μ, σ of **all** rows (the same
//!   standardization a model fitted on the same data uses); if there are more than `max_rows`
//!   rows (default 2000), a seeded uniform subsample without replacement is used (indices
//!   sorted, so the result depends only on the seed and the data).
//! * Objective: f(θ) = −log p(Y | θ) / (n m), minimized inside the box `bounds` (trial points
//!   are projected into the box; components at an active bound are frozen for that step).
//! * L-BFGS: two-loop recursion with memory 8, initial scaling sᵀy/yᵀy, backtracking
//!   (Armijo, c₁ = 1e-4) line search; pairs with sᵀy ≤ 1e-12‖s‖‖y‖ are skipped. Stops when the
//!   projected gradient's ∞-norm is below `grad_tol`, the relative decrease is below 1e-12, or
//!   after `max_iter` iterations.
//! * Restarts: the first start is ℓ = 1, σ_f² = 1, σ_n² = 0.01 (standardized units); the others
//!   are drawn log-uniformly from ℓ ∈ [0.1, 10], σ_f² ∈ [0.1, 10], σ_n² ∈ [1e-4, 0.3]
//!   (clipped to the box) by a ChaCha8 generator seeded with `seed`.
//!
//! The best restart wins; its hyperparameters are then frozen into an exact or sparse GP.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::gp::error::GpError;
use crate::gp::exact::{JitterPolicy, MAX_EXACT_ROWS, log_marginal_likelihood};
use crate::gp::kernel::{Dataset, SeArdParams};
use crate::gp::scale::Standardizer;
use crate::work::Work;

/// Box on the hyperparameters (natural units, standardized space). Defaults: ℓ ∈ [1e-2, 1e3],
/// σ_f² ∈ [1e-3, 1e3], σ_n² ∈ [1e-6, 10] (the noise floor matches the sparse GP's
/// `min_noise_var`; on noise-free data the fit ends at it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HyperBounds {
    pub length_scale: (f64, f64),
    pub signal_var: (f64, f64),
    pub noise_var: (f64, f64),
}

impl Default for HyperBounds {
    fn default() -> Self {
        Self {
            length_scale: (1e-2, 1e3),
            signal_var: (1e-3, 1e3),
            noise_var: (1e-6, 10.0),
        }
    }
}

/// Most restarts [`fit_hyperparameters`] accepts (each is a full L-BFGS run on up to
/// `max_rows` rows; the outcome list is sized from it).
pub const MAX_RESTARTS: usize = 1000;

/// Settings of [`fit_hyperparameters`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HyperFitSettings {
    /// Number of starts (≥ 1).
    pub restarts: usize,
    pub max_iter: usize,
    /// Rows used at most (subsampled deterministically above). Default 2000.
    pub max_rows: usize,
    pub seed: u64,
    pub grad_tol: f64,
    pub bounds: HyperBounds,
    pub jitter: JitterPolicy,
}

impl Default for HyperFitSettings {
    fn default() -> Self {
        Self {
            restarts: 3,
            max_iter: 100,
            max_rows: 2000,
            seed: 0,
            grad_tol: 1e-5,
            bounds: HyperBounds::default(),
            jitter: JitterPolicy::default(),
        }
    }
}

/// Result of one start.
#[derive(Debug, Clone, PartialEq)]
pub struct RestartOutcome {
    pub start: SeArdParams,
    pub params: SeArdParams,
    pub log_marginal_likelihood: f64,
    pub iterations: usize,
    pub converged: bool,
}

/// Result of [`fit_hyperparameters`].
#[derive(Debug, Clone, PartialEq)]
pub struct HyperFit {
    /// Best hyperparameters (standardized space), ready to freeze.
    pub params: SeArdParams,
    /// Their log marginal likelihood on the rows used (summed over outputs).
    pub log_marginal_likelihood: f64,
    pub rows_used: usize,
    /// The standardizers the hyperparameters refer to.
    pub x_scaler: Standardizer,
    pub y_scaler: Standardizer,
    pub restarts: Vec<RestartOutcome>,
}

/// Fits shared SE-ARD hyperparameters to `data` (see module docs).
pub fn fit_hyperparameters(
    settings: &HyperFitSettings,
    data: &Dataset<'_>,
) -> Result<HyperFit, GpError> {
    fit_hyperparameters_with(settings, data, &Work::none())
}

/// [`fit_hyperparameters`] that reports each restart's progress (its objective evaluations
/// against `max_iter`) to `work`, and stops with [`GpError::Cancelled`] at the next
/// evaluation of the marginal likelihood once `work` is cancelled.
pub fn fit_hyperparameters_with(
    settings: &HyperFitSettings,
    data: &Dataset<'_>,
    work: &Work,
) -> Result<HyperFit, GpError> {
    if settings.restarts == 0 || settings.restarts > MAX_RESTARTS {
        return Err(GpError::InvalidParameter {
            name: "restarts",
            reason: format!("must be in 1..={MAX_RESTARTS}, got {}", settings.restarts),
        });
    }
    if settings.max_rows == 0 || settings.max_rows > MAX_EXACT_ROWS {
        return Err(GpError::InvalidParameter {
            name: "max_rows",
            reason: format!("must be in 1..={MAX_EXACT_ROWS}, got {}", settings.max_rows),
        });
    }
    settings.jitter.validate()?;
    if data.rows == 0 {
        return Err(GpError::EmptyData);
    }
    let bounds = settings.bounds;
    use crate::gp::kernel::{LENGTH_SCALE_RANGE, NOISE_VAR_MAX, SIGNAL_VAR_RANGE};
    for (name, (lo, hi), (min, max)) in [
        (
            "bounds.length_scale",
            bounds.length_scale,
            LENGTH_SCALE_RANGE,
        ),
        ("bounds.signal_var", bounds.signal_var, SIGNAL_VAR_RANGE),
        ("bounds.noise_var", bounds.noise_var, (0.0, NOISE_VAR_MAX)),
    ] {
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo < hi) {
            return Err(GpError::InvalidParameter {
                name,
                reason: format!("need 0 < lo < hi, got ({lo}, {hi})"),
            });
        }
        // The box must lie inside the ranges a model accepts (SeArdParams::validate), or the
        // fit could end on hyperparameters no model can be built with.
        if lo < min || hi > max {
            return Err(GpError::InvalidParameter {
                name,
                reason: format!("({lo:e}, {hi:e}) must lie within [{min:e}, {max:e}]"),
            });
        }
    }
    let (d, m) = (data.n_in, data.n_out);
    let x_scaler = Standardizer::fit_named("inputs", data.x, d)?;
    let y_scaler = Standardizer::fit_named("outputs", data.y, m)?;
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let rows: Vec<usize> = if data.rows > settings.max_rows {
        let mut idx = rand::seq::index::sample(&mut rng, data.rows, settings.max_rows).into_vec();
        idx.sort_unstable();
        idx
    } else {
        (0..data.rows).collect()
    };
    let mut z = Vec::with_capacity(rows.len() * d);
    let mut ys = Vec::with_capacity(rows.len() * m);
    let mut buf_x = vec![0.0; d];
    let mut buf_y = vec![0.0; m];
    for &r in &rows {
        x_scaler.apply_into(&data.x[r * d..(r + 1) * d], &mut buf_x);
        y_scaler.apply_into(&data.y[r * m..(r + 1) * m], &mut buf_y);
        z.extend_from_slice(&buf_x);
        ys.extend_from_slice(&buf_y);
    }
    let n = rows.len();
    let scale = 1.0 / (n * m) as f64;
    let b = settings.bounds;
    let mut lo = vec![b.length_scale.0.ln(); d];
    let mut hi = vec![b.length_scale.1.ln(); d];
    lo.push(b.signal_var.0.ln());
    hi.push(b.signal_var.1.ln());
    lo.push(b.noise_var.0.ln());
    hi.push(b.noise_var.1.ln());
    let evaluations = std::cell::Cell::new(0usize);
    let restart = std::cell::Cell::new(0usize);
    let objective = |theta: &[f64]| -> Option<(f64, Vec<f64>)> {
        // A cancelled fit fails every evaluation, which ends the line search at once; the
        // loop below then reports the cancellation rather than a result.
        if work.is_cancelled() {
            return None;
        }
        let e = evaluations.get() + 1;
        evaluations.set(e);
        let within = (e as f64 / settings.max_iter.max(1) as f64).min(1.0);
        work.report(
            (restart.get() as f64 + within) / settings.restarts as f64,
            format!(
                "hyperparameter fit: restart {} of {}, evaluation {e}",
                restart.get() + 1,
                settings.restarts
            ),
        );
        let p = SeArdParams::from_log(theta);
        let (lml, g, _) =
            log_marginal_likelihood(&p, &z, &ys, d, m, &settings.jitter, true).ok()?;
        if !lml.is_finite() {
            return None;
        }
        Some((-lml * scale, g.iter().map(|v| -v * scale).collect()))
    };
    let mut outcomes = Vec::with_capacity(settings.restarts);
    for r in 0..settings.restarts {
        if work.is_cancelled() {
            return Err(GpError::Cancelled);
        }
        restart.set(r);
        evaluations.set(0);
        let mut theta0 = if r == 0 {
            SeArdParams::default_for(d).to_log()
        } else {
            let mut t: Vec<f64> = (0..d)
                .map(|_| rng.random_range(0.1f64.ln()..10f64.ln()))
                .collect();
            t.push(rng.random_range(0.1f64.ln()..10f64.ln()));
            t.push(rng.random_range(1e-4f64.ln()..0.3f64.ln()));
            t
        };
        for ((t, l), h) in theta0.iter_mut().zip(&lo).zip(&hi) {
            *t = t.clamp(*l, *h);
        }
        let start = SeArdParams::from_log(&theta0);
        let Some(res) = lbfgs(
            &objective,
            theta0,
            &lo,
            &hi,
            settings.max_iter,
            settings.grad_tol,
        ) else {
            continue;
        };
        if work.is_cancelled() {
            return Err(GpError::Cancelled);
        }
        outcomes.push(RestartOutcome {
            start,
            params: SeArdParams::from_log(&res.x),
            log_marginal_likelihood: -res.f / scale,
            iterations: res.iterations,
            converged: res.converged,
        });
    }
    if work.is_cancelled() {
        return Err(GpError::Cancelled);
    }
    let best = outcomes
        .iter()
        .max_by(|a, b| {
            a.log_marginal_likelihood
                .total_cmp(&b.log_marginal_likelihood)
        })
        .ok_or(GpError::NotPositiveDefinite {
            max_jitter: settings.jitter.max,
        })?;
    Ok(HyperFit {
        params: best.params.clone(),
        log_marginal_likelihood: best.log_marginal_likelihood,
        rows_used: n,
        x_scaler,
        y_scaler,
        restarts: outcomes,
    })
}

struct LbfgsResult {
    x: Vec<f64>,
    f: f64,
    iterations: usize,
    converged: bool,
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Box-projected L-BFGS with backtracking; `None` if the start itself cannot be evaluated.
/// Objective: value and gradient, `None` where it cannot be evaluated.
type Objective<'a> = &'a dyn Fn(&[f64]) -> Option<(f64, Vec<f64>)>;

fn lbfgs(
    f: Objective<'_>,
    mut x: Vec<f64>,
    lo: &[f64],
    hi: &[f64],
    max_iter: usize,
    grad_tol: f64,
) -> Option<LbfgsResult> {
    const MEMORY: usize = 8;
    let n = x.len();
    let (mut fx, mut g) = f(&x)?;
    let mut hist: Vec<(Vec<f64>, Vec<f64>, f64)> = Vec::new();
    let mut converged = false;
    let mut it = 0;
    while it < max_iter {
        // Free variables: not at a bound with the gradient pushing outwards.
        let free: Vec<bool> = (0..n)
            .map(|i| !((x[i] <= lo[i] && g[i] > 0.0) || (x[i] >= hi[i] && g[i] < 0.0)))
            .collect();
        let pg: Vec<f64> = (0..n).map(|i| if free[i] { g[i] } else { 0.0 }).collect();
        if pg.iter().fold(0.0_f64, |a, v| a.max(v.abs())) < grad_tol {
            converged = true;
            break;
        }
        it += 1;
        // Two-loop recursion.
        let mut dir = pg.clone();
        let mut alphas = Vec::with_capacity(hist.len());
        for (s, y, rho) in hist.iter().rev() {
            let a = rho * dot(s, &dir);
            dir.iter_mut().zip(y).for_each(|(d, yi)| *d -= a * yi);
            alphas.push(a);
        }
        let gamma = hist
            .last()
            .map(|(s, y, _)| dot(s, y) / dot(y, y))
            .unwrap_or_else(|| 1.0 / pg.iter().fold(0.0_f64, |a, v| a.max(v.abs())).max(1.0));
        dir.iter_mut().for_each(|d| *d *= gamma);
        for ((s, y, rho), a) in hist.iter().zip(alphas.iter().rev()) {
            let bcoef = rho * dot(y, &dir);
            dir.iter_mut()
                .zip(s)
                .for_each(|(d, si)| *d += (a - bcoef) * si);
        }
        for (i, d) in dir.iter_mut().enumerate() {
            *d = if free[i] { -*d } else { 0.0 };
        }
        if dot(&dir, &pg) >= 0.0 {
            hist.clear();
            dir = pg.iter().map(|v| -v).collect();
        }
        // Backtracking on the projected path.
        let mut t = 1.0;
        let mut accepted = None;
        for _ in 0..40 {
            let xt: Vec<f64> = (0..n)
                .map(|i| (x[i] + t * dir[i]).clamp(lo[i], hi[i]))
                .collect();
            let step: Vec<f64> = xt.iter().zip(&x).map(|(a, b)| a - b).collect();
            if let Some((ft, gt)) = f(&xt)
                && ft <= fx + 1e-4 * dot(&g, &step)
            {
                accepted = Some((xt, ft, gt, step));
                break;
            }
            t *= 0.5;
        }
        let Some((xt, ft, gt, s)) = accepted else {
            break;
        };
        let y: Vec<f64> = gt.iter().zip(&g).map(|(a, b)| a - b).collect();
        let sy = dot(&s, &y);
        if sy > 1e-12 * dot(&s, &s).sqrt() * dot(&y, &y).sqrt() {
            if hist.len() == MEMORY {
                hist.remove(0);
            }
            hist.push((s, y, 1.0 / sy));
        }
        let decrease = fx - ft;
        x = xt;
        fx = ft;
        g = gt;
        if decrease.abs() <= 1e-12 * fx.abs().max(1.0) {
            converged = true;
            break;
        }
    }
    Some(LbfgsResult {
        x,
        f: fx,
        iterations: it,
        converged,
    })
}
