//! Hyperparameter fitting: maximize the exact GP's log marginal likelihood (summed over outputs,
//! one shared kernel) over θ = (ln ℓ, ln σ_f², ln σ_n²) with L-BFGS and seeded restarts.
//!
//! **Row groups** ([`fit_hyperparameters_grouped`]): the rows may come in groups (the data sets
//! of a training set, group 0 the model's own), each with its own noise variance σ²_g,
//! K_y = K_f + diag(σ²_{g(i)}). Group 0's σ²_0 is the kernel's σ_n² and is fitted; every other
//! group's noise is [`NoiseMode::Fitted`], [`NoiseMode::Given`] (fixed) or
//! [`NoiseMode::Shared`] (σ²_g = σ²_0: its rows' contribution to the gradient goes to
//! ln σ_n²). One group is the fit without groups, bit for bit.
//!
//! A fitted group's noise is **never below the own rows'**: σ²_g = min(σ²_0 e^{δ_g}, σ²_max)
//! with δ_g ≥ 0 appended to θ (in group order, δ_g ∈ [0, ln(σ²_max/σ²_min)] for the noise box
//! [σ²_min, σ²_max]), so σ²_g ∈ [σ²_0, σ²_max]. Transferred rows are evidence, not truth: they
//! may be as good as the arm's own measurements, never better. Without this order the
//! likelihood cannot tell which data set is the truth: given 80 own rows of f and 320 rows
//! of a wrong map (2-D, observed while developing the weighting test of `tests_noise`), it
//! fitted the 320 and called the own rows noise (σ²_0 = 2.4, σ²_1 = 0.02). The gradient follows by the chain rule from
//! ∂ log p/∂ln σ²_g: ∂/∂δ_g = ∂/∂ln σ²_g, and ln σ²_0 collects it too (zero where the cap
//! binds).
//!
//! * Data: inputs and outputs are standardized with μ, σ of **all** rows (the same
//!   standardization a model fitted on the same data uses); if there are more than `max_rows`
//!   rows (default 2000), a seeded subsample without replacement is used, **stratified by
//!   group** so that a large group cannot swamp a small one: each group gets an equal share of
//!   `max_rows`, or all its rows if it has fewer, and the rest is redistributed equally among
//!   the others ([`stratified_shares`]); within each group the rows are a uniform sample
//!   (groups drawn in order from one generator, indices sorted, so the result depends only on
//!   the seed and the data). With one group this is a uniform subsample.
//! * Objective: f(θ) = −log p(Y | θ) / (n m), minimized inside the box `bounds` (trial points
//!   are projected into the box; components at an active bound are frozen for that step).
//! * L-BFGS: two-loop recursion with memory 8, initial scaling sᵀy/yᵀy, backtracking
//!   (Armijo, c₁ = 1e-4) line search; pairs with sᵀy ≤ 1e-12‖s‖‖y‖ are skipped. Stops when the
//!   projected gradient's ∞-norm is below `grad_tol`, the relative decrease is below 1e-12
//!   (2.2e-9, scipy's default, for the screened fit below), or after `max_iter` iterations.
//! * Restarts: the first start is ℓ = 1, σ_f² = 1, σ_n² = 0.01 (standardized units), and
//!   δ_g = ln 100 (σ²_g = 1, the output's variance: transferred rows start as weak evidence)
//!   for every fitted group noise; the others are drawn log-uniformly from ℓ ∈ [0.1, 10],
//!   σ_f² ∈ [0.1, 10], σ_n² ∈ [1e-4, 0.3], and δ_g uniformly from [0, ln 1000] (clipped to the
//!   box), by a ChaCha8 generator seeded with `seed`. The skeptical first start matters: from
//!   σ²_g = σ²_0 a wrong transfer that outnumbers the own rows ended in the local optimum of
//!   one large common noise (δ_g = 0, both data sets half explained) during development.
//!   Which optimum the likelihood prefers depends on the balance of the fit's rows (the
//!   stratified subsample above): see docs/dataset-noise.md.
//!
//! * Screening (issue 12): when the subset has more than 2 × `screen_rows` rows, the restarts
//!   run on a seeded `screen_rows`-row subsample of it (in parallel, one thread per core),
//!   and only the best of them (ranked by its value on the first refinement stage's rows, as
//!   few rows can rank the optima wrongly) is refined, on nested subsamples of doubling size up to the
//!   whole subset (e.g. 500 → 1000 → 2000 rows), each stage starting from the previous
//!   optimum with its L-BFGS curvature pairs (f is per row and output, so they carry over).
//!   The nested subsamples are stratified by group with the same rule (the shares grow with
//!   the size, so each stage's rows contain the previous stage's).
//!   The full-size factorization, O(n³) per evaluation, is then paid for a few refinement
//!   steps instead of every step of every restart. `screen_rows = 0` runs every restart on
//!   the whole subset (the algorithm before screening).
//! * Each trial point of the line search costs one Cholesky factorization (the value); the
//!   gradient, which needs K_y⁻¹ from that same factor, is computed only for accepted points.
//!   From 512 rows the Gram matrix, the factorization, K_y⁻¹ and the gradient's sum run on
//!   two cores (`gp::spd`; the refinement stages, one start at a time, were on one).
//!
//! The best restart wins; its hyperparameters are then frozen into an exact or sparse GP.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::gp::error::GpError;
use crate::gp::exact::{JitterPolicy, LmlFactor, MAX_EXACT_ROWS};
use crate::gp::kernel::{Dataset, SeArdParams};
use crate::gp::noise::{NoiseGroups, NoiseMode, group_counts, stratified_shares};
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
    /// Rows of the screening subsample the restarts run on before the best is refined on the
    /// whole subset (see the module docs). Default 500; screening happens only when the
    /// subset has more than twice as many rows, and 0 turns it off.
    pub screen_rows: usize,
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
            screen_rows: 500,
        }
    }
}

/// Result of one start.
#[derive(Debug, Clone, PartialEq)]
pub struct RestartOutcome {
    pub start: SeArdParams,
    pub params: SeArdParams,
    /// σ²_g of every group at the optimum (entry 0 is `params.noise_var`).
    pub group_noise_vars: Vec<f64>,
    /// On the `rows` rows it was fitted on.
    pub log_marginal_likelihood: f64,
    /// Rows of the objective: the whole subset, or the screening subsample.
    pub rows: usize,
    pub iterations: usize,
    pub converged: bool,
    /// Why its L-BFGS run ended.
    pub stop: Stop,
}

/// Result of [`fit_hyperparameters`].
#[derive(Debug, Clone, PartialEq)]
pub struct HyperFit {
    /// Best hyperparameters (standardized space), ready to freeze; `noise_var` is group 0's.
    pub params: SeArdParams,
    /// σ²_g of every group (fitted, given or shared; entry 0 is `params.noise_var`), ready for
    /// [`NoiseGroups`] with the training rows' groups.
    pub group_noise_vars: Vec<f64>,
    /// Rows of each group in the subsample the fit used (stratified, see the module docs).
    pub rows_per_group: Vec<usize>,
    /// Their log marginal likelihood on the rows used (summed over outputs).
    pub log_marginal_likelihood: f64,
    pub rows_used: usize,
    /// The standardizers the hyperparameters refer to.
    pub x_scaler: Standardizer,
    pub y_scaler: Standardizer,
    /// One outcome per start (on the screening subsample when there was one).
    pub restarts: Vec<RestartOutcome>,
    /// The refinement stages of the best screened start, smallest first (empty without
    /// screening); the last one is the result, on all `rows_used` rows.
    pub refinement: Vec<RestartOutcome>,
}

/// Fits shared SE-ARD hyperparameters to `data` (see module docs).
pub fn fit_hyperparameters(
    settings: &HyperFitSettings,
    data: &Dataset<'_>,
) -> Result<HyperFit, GpError> {
    fit_hyperparameters_with(settings, data, &Work::none())
}

/// [`fit_hyperparameters`] that reports each restart's progress (its objective evaluations
/// against `max_iter`; with screening, "restart r of R on s of n rows", then "refining on s
/// of n rows" for each refinement stage) to `work`, and stops with [`GpError::Cancelled`] at
/// the next evaluation of the marginal likelihood (or of its gradient) once `work` is
/// cancelled.
pub fn fit_hyperparameters_with(
    settings: &HyperFitSettings,
    data: &Dataset<'_>,
    work: &Work,
) -> Result<HyperFit, GpError> {
    fit_hyperparameters_grouped(
        settings,
        data,
        &vec![0; data.rows],
        &[NoiseMode::Fitted],
        work,
    )
}

/// [`fit_hyperparameters_with`] for rows in groups with a noise variance each (see the module
/// docs): `row_groups[i]` is row i's group, `modes[g]` how group g's noise is set. Group 0's
/// noise is the kernel's and is fitted (`modes[0]` must be [`NoiseMode::Fitted`]). Every fitted
/// noise (group 0's with the groups sharing it, each other fitted group's) needs at least one
/// row in the subsample.
pub fn fit_hyperparameters_grouped(
    settings: &HyperFitSettings,
    data: &Dataset<'_>,
    row_groups: &[u32],
    modes: &[NoiseMode],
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
    let layout = Layout::new(data.n_in, modes, settings.bounds.noise_var.1)?;
    let n_groups = modes.len();
    // Checks the labels (the noise values are placeholders here).
    NoiseGroups {
        row_groups: row_groups.to_vec(),
        noise_vars: vec![1.0; n_groups],
    }
    .validate(data.rows, 1.0)?;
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
    let rows = subsample_rows(row_groups, n_groups, settings.max_rows, &mut rng);
    let mut z = Vec::with_capacity(rows.len() * d);
    let mut ys = Vec::with_capacity(rows.len() * m);
    let mut groups = Vec::with_capacity(rows.len());
    let mut buf_x = vec![0.0; d];
    let mut buf_y = vec![0.0; m];
    for &r in &rows {
        x_scaler.apply_into(&data.x[r * d..(r + 1) * d], &mut buf_x);
        y_scaler.apply_into(&data.y[r * m..(r + 1) * m], &mut buf_y);
        z.extend_from_slice(&buf_x);
        ys.extend_from_slice(&buf_y);
        groups.push(row_groups[r]);
    }
    let rows_per_group = group_counts(&groups, n_groups);
    layout.check_identifiable(&group_counts(row_groups, n_groups), &rows_per_group)?;
    let n = rows.len();
    let b = settings.bounds;
    let mut lo = vec![b.length_scale.0.ln(); d];
    let mut hi = vec![b.length_scale.1.ln(); d];
    lo.push(b.signal_var.0.ln());
    hi.push(b.signal_var.1.ln());
    lo.push(b.noise_var.0.ln());
    hi.push(b.noise_var.1.ln());
    for _ in 0..layout.fitted_extra() {
        lo.push(0.0);
        hi.push((b.noise_var.1 / b.noise_var.0).ln());
    }
    // The starts, drawn in order from the generator that drew the subset.
    let starts: Vec<Vec<f64>> = (0..settings.restarts)
        .map(|r| {
            let mut theta0 = if r == 0 {
                let mut t = SeArdParams::default_for(d).to_log();
                t.extend(std::iter::repeat_n(100f64.ln(), layout.fitted_extra()));
                t
            } else {
                let mut t: Vec<f64> = (0..d)
                    .map(|_| rng.random_range(0.1f64.ln()..10f64.ln()))
                    .collect();
                t.push(rng.random_range(0.1f64.ln()..10f64.ln()));
                t.push(rng.random_range(1e-4f64.ln()..0.3f64.ln()));
                for _ in 0..layout.fitted_extra() {
                    t.push(rng.random_range(0.0..1000f64.ln()));
                }
                t
            };
            for ((t, l), h) in theta0.iter_mut().zip(&lo).zip(&hi) {
                *t = t.clamp(*l, *h);
            }
            theta0
        })
        .collect();
    let problem = Problem {
        settings,
        work,
        d,
        m,
        lo: &lo,
        hi: &hi,
        layout: &layout,
    };
    let screen = settings.screen_rows;
    let (outcomes, refinement) = if screen == 0 || n <= 2 * screen {
        let full = Rows {
            z: &z,
            ys: &ys,
            groups: &groups,
        };
        (screen_sequential(&problem, &full, &starts)?, Vec::new())
    } else {
        screened(&problem, &z, &ys, &groups, &starts)?
    };
    if work.is_cancelled() {
        return Err(GpError::Cancelled);
    }
    let best = match refinement.last() {
        Some(r) => r,
        None => outcomes
            .iter()
            .max_by(|a, b| {
                a.log_marginal_likelihood
                    .total_cmp(&b.log_marginal_likelihood)
            })
            .ok_or(GpError::NotPositiveDefinite {
                max_jitter: settings.jitter.max,
            })?,
    };
    Ok(HyperFit {
        params: best.params.clone(),
        group_noise_vars: best.group_noise_vars.clone(),
        rows_per_group,
        log_marginal_likelihood: best.log_marginal_likelihood,
        rows_used: best.rows,
        x_scaler,
        y_scaler,
        restarts: outcomes,
        refinement,
    })
}

/// Every hyperparameter of `p` that ended at an end of the box `bounds` (within 1e-6 of it
/// in log space), one sentence each, for a fit's report: a parameter at a bound is a fit that
/// the box, not the data, decided (a signal variance at its upper bound on pooled rows from
/// two arms, say). A length scale at its upper bound is the usual sign of an input the
/// outputs do not depend on.
pub fn at_bounds(p: &SeArdParams, bounds: &HyperBounds) -> Vec<String> {
    let mut out = Vec::new();
    let mut check = |name: String, v: f64, (lo, hi): (f64, f64)| {
        let tol = 1e-6;
        if (v.ln() - lo.ln()).abs() <= tol {
            out.push(format!("{name} ended at its lower bound {lo:e}"));
        } else if (v.ln() - hi.ln()).abs() <= tol {
            out.push(format!("{name} ended at its upper bound {hi:e}"));
        }
    };
    for (d, l) in p.length_scales.iter().enumerate() {
        check(format!("length_scales[{d}]"), *l, bounds.length_scale);
    }
    check("signal_variance".into(), p.signal_var, bounds.signal_var);
    check("noise_variance".into(), p.noise_var, bounds.noise_var);
    out
}

/// Relative decrease of f below which the screened fit's L-BFGS runs stop: scipy's L-BFGS-B
/// default (factr 1e7 × machine ε), which scikit-learn's GP fit uses. Below it the decrease is
/// within the rounding of an ill-conditioned log determinant, and the backtracking line search
/// spends tens of factorizations chasing it.
const FTOL: f64 = 1e7 * f64::EPSILON;
/// The same tolerance of the unscreened fit (`screen_rows = 0`), as it always was.
const FTOL_UNSCREENED: f64 = 1e-12;

/// The row indices of a subsample of at most `budget` rows, stratified by group
/// ([`stratified_shares`]): group by group in order, a uniform sample of its share drawn from
/// `rng` (a group that keeps all its rows draws nothing), all indices sorted. With one group,
/// `rand::seq::index::sample(rng, n, budget)`, the subsample before row groups.
pub(crate) fn subsample_rows(
    row_groups: &[u32],
    groups: usize,
    budget: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<usize> {
    if row_groups.len() <= budget {
        return (0..row_groups.len()).collect();
    }
    let counts = group_counts(row_groups, groups);
    let shares = stratified_shares(&counts, budget);
    let mut members: Vec<Vec<usize>> = counts.iter().map(|&c| Vec::with_capacity(c)).collect();
    for (i, &g) in row_groups.iter().enumerate() {
        members[g as usize].push(i);
    }
    let mut idx = Vec::with_capacity(budget);
    for (rows, &share) in members.iter().zip(&shares) {
        if share == rows.len() {
            idx.extend_from_slice(rows);
        } else if share > 0 {
            let pick = rand::seq::index::sample(rng, rows.len(), share);
            idx.extend(pick.into_iter().map(|k| rows[k]));
        }
    }
    idx.sort_unstable();
    idx
}

/// Where each group's noise lives in the optimizer's θ = (ln ℓ_1..D, ln σ_f², ln σ²_0,
/// δ_g for each fitted group g ≥ 1 in order), σ²_g = min(σ²_0 e^{δ_g}, cap) (module docs).
struct Layout {
    d: usize,
    modes: Vec<NoiseMode>,
    /// θ index of each group's fitted parameter (group 0: d + 1, its ln σ²_0; others: δ_g),
    /// `None` for given or shared.
    slot: Vec<Option<usize>>,
    /// σ²_max, the top of the noise box: a fitted group's noise is capped there.
    cap: f64,
}

impl Layout {
    fn new(d: usize, modes: &[NoiseMode], cap: f64) -> Result<Self, GpError> {
        let bad = |reason: String| GpError::InvalidParameter {
            name: "noise_modes",
            reason,
        };
        match modes.first() {
            Some(NoiseMode::Fitted) => {}
            Some(other) => {
                return Err(bad(format!(
                    "group 0's noise is the kernel's noise_var and is fitted with it, got                      {other:?}"
                )));
            }
            None => return Err(bad("give the mode of at least group 0".into())),
        }
        let mut slot = vec![Some(d + 1)];
        let mut next = d + 2;
        for (g, mode) in modes.iter().enumerate().skip(1) {
            match mode {
                NoiseMode::Fitted => {
                    slot.push(Some(next));
                    next += 1;
                }
                NoiseMode::Given(v) => {
                    if !(v.is_finite() && *v > 0.0 && *v <= crate::gp::kernel::NOISE_VAR_MAX) {
                        return Err(bad(format!(
                            "group {g}: a given noise must be in (0, {:e}], got {v:e}",
                            crate::gp::kernel::NOISE_VAR_MAX
                        )));
                    }
                    slot.push(None);
                }
                NoiseMode::Shared => slot.push(None),
            }
        }
        Ok(Self {
            d,
            modes: modes.to_vec(),
            slot,
            cap,
        })
    }

    /// Fitted noises of groups ≥ 1.
    fn fitted_extra(&self) -> usize {
        self.slot.iter().skip(1).flatten().count()
    }

    /// Each fitted noise needs a row: group 0's (with the groups sharing it) and every other
    /// fitted group's, in the data (`all`) and in the subsample (`sub`).
    fn check_identifiable(&self, all: &[usize], sub: &[usize]) -> Result<(), GpError> {
        let carried = |counts: &[usize], g: usize| -> usize {
            if g == 0 {
                (0..counts.len())
                    .filter(|&h| h == 0 || self.modes[h] == NoiseMode::Shared)
                    .map(|h| counts[h])
                    .sum()
            } else {
                counts[g]
            }
        };
        for g in 0..self.modes.len() {
            if self.slot[g].is_none() {
                continue;
            }
            if carried(all, g) == 0 {
                return Err(GpError::InvalidParameter {
                    name: "noise_modes",
                    reason: format!(
                        "group {g}'s noise is fitted but no row carries it (group {g} has no                          rows{})",
                        if g == 0 {
                            " and no group shares its noise"
                        } else {
                            ""
                        }
                    ),
                });
            }
            if carried(sub, g) == 0 {
                return Err(GpError::InvalidParameter {
                    name: "max_rows",
                    reason: format!(
                        "{} rows leave group {g}, whose noise is fitted, without a row in the                          subsample; allow at least one row per group",
                        sub.iter().sum::<usize>()
                    ),
                });
            }
        }
        Ok(())
    }

    /// The kernel (σ_n² = σ²_0) and every group's σ²_g at θ.
    fn split(&self, theta: &[f64]) -> (SeArdParams, Vec<f64>) {
        let p = SeArdParams::from_log(&theta[..self.d + 2]);
        let vars = self
            .modes
            .iter()
            .zip(&self.slot)
            .map(|(mode, slot)| match (slot, mode) {
                (Some(k), _) if *k == self.d + 1 => p.noise_var,
                (Some(k), _) => self.capped(p.noise_var, theta[*k]),
                (None, NoiseMode::Given(v)) => *v,
                (None, _) => p.noise_var,
            })
            .collect();
        (p, vars)
    }

    /// min(σ²_0 e^δ, cap), and never below σ²_0 (a cap under σ²_0 cannot happen inside the
    /// box, but the order is the point).
    fn capped(&self, s0: f64, delta: f64) -> f64 {
        (s0 * delta.exp()).min(self.cap).max(s0)
    }

    /// θ of a kernel and its groups' noises (inverse of [`Layout::split`]).
    fn theta(&self, p: &SeArdParams, vars: &[f64]) -> Vec<f64> {
        let mut t = p.to_log();
        for (g, slot) in self.slot.iter().enumerate().skip(1) {
            if slot.is_some() {
                t.push((vars[g].ln() - p.noise_var.ln()).max(0.0));
            }
        }
        t
    }

    /// ∂/∂θ at `vars` (the groups' noises at θ) from the gradient w.r.t. (ln ℓ, ln σ_f²,
    /// ln σ²_0..G−1), by the chain rule: a shared group's ln σ²_g is ln σ²_0; a fitted one's is
    /// ln σ²_0 + δ_g while below the cap (constant at it); a given one is not a parameter.
    fn reduce(&self, full: &[f64], vars: &[f64]) -> Vec<f64> {
        let d = self.d;
        let mut g = full[..d + 2].to_vec();
        g.resize(d + 2 + self.fitted_extra(), 0.0);
        for (h, (mode, slot)) in self.modes.iter().zip(&self.slot).enumerate().skip(1) {
            match (slot, mode) {
                (Some(k), _) => {
                    if vars[h] < self.cap {
                        g[*k] += full[d + 1 + h];
                        g[d + 1] += full[d + 1 + h];
                    }
                }
                (None, NoiseMode::Shared) => g[d + 1] += full[d + 1 + h],
                (None, _) => {}
            }
        }
        g
    }
}

/// What every stage of a fit shares.
struct Problem<'a> {
    settings: &'a HyperFitSettings,
    work: &'a Work,
    d: usize,
    m: usize,
    lo: &'a [f64],
    hi: &'a [f64],
    layout: &'a Layout,
}

/// Standardized rows of one stage's objective, with their groups.
struct Rows<'a> {
    z: &'a [f64],
    ys: &'a [f64],
    groups: &'a [u32],
}

impl Rows<'_> {
    fn n(&self, d: usize) -> usize {
        self.z.len() / d
    }
}

/// f(θ) = −log p(Y | θ) / (n m) on `rows`, the last factor kept for its gradient. A
/// cancelled fit fails every evaluation, which ends the line search at once; the callers
/// then report the cancellation rather than a result. `report(e)` is told of evaluation e.
struct LmlObjective<'a, R: Fn(usize)> {
    problem: &'a Problem<'a>,
    rows: &'a Rows<'a>,
    report: R,
    evaluations: usize,
    last: Option<LmlFactor>,
}

impl<R: Fn(usize)> Objective for LmlObjective<'_, R> {
    fn value(&mut self, theta: &[f64]) -> Option<f64> {
        self.last = None;
        if self.problem.work.is_cancelled() {
            return None;
        }
        self.evaluations += 1;
        (self.report)(self.evaluations);
        let (p, vars) = self.problem.layout.split(theta);
        let noise = NoiseGroups {
            row_groups: self.rows.groups.to_vec(),
            noise_vars: vars,
        };
        let (d, m) = (self.problem.d, self.problem.m);
        let f = LmlFactor::new(
            &p,
            &noise,
            self.rows.z,
            self.rows.ys,
            d,
            m,
            &self.problem.settings.jitter,
        )
        .ok()?;
        if !f.lml.is_finite() {
            return None;
        }
        let v = -f.lml * self.scale();
        self.last = Some(f);
        Some(v)
    }

    fn gradient(&mut self) -> Option<Vec<f64>> {
        if self.problem.work.is_cancelled() {
            return None;
        }
        let scale = self.scale();
        let last = self.last.as_ref()?;
        let g = self
            .problem
            .layout
            .reduce(&last.gradient(self.rows.z), last.noise_vars());
        g.iter()
            .all(|v| v.is_finite())
            .then(|| g.iter().map(|v| -v * scale).collect())
    }
}

impl<R: Fn(usize)> LmlObjective<'_, R> {
    fn scale(&self) -> f64 {
        1.0 / (self.rows.n(self.problem.d) * self.problem.m) as f64
    }
}

/// One L-BFGS run from `theta0` on `rows` (with curvature pairs `hist` to start from).
fn run(
    problem: &Problem<'_>,
    rows: &Rows<'_>,
    theta0: Vec<f64>,
    hist: Vec<Pair>,
    ftol: f64,
    report: impl Fn(usize),
) -> Option<(RestartOutcome, Vec<Pair>)> {
    let mut obj = LmlObjective {
        problem,
        rows,
        report,
        evaluations: 0,
        last: None,
    };
    let (start, _) = problem.layout.split(&theta0);
    let res = lbfgs(
        &mut obj,
        theta0,
        (problem.lo, problem.hi),
        problem.settings.max_iter,
        problem.settings.grad_tol,
        ftol,
        hist,
    )?;
    let n = rows.n(problem.d);
    let (params, group_noise_vars) = problem.layout.split(&res.x);
    Some((
        RestartOutcome {
            start,
            params,
            group_noise_vars,
            log_marginal_likelihood: -res.f * (n * problem.m) as f64,
            rows: n,
            iterations: res.iterations,
            converged: res.converged,
            stop: res.stop,
        },
        res.hist,
    ))
}

/// Every start on all rows, one after the other, reporting "restart r of R, evaluation e"
/// (the algorithm without screening).
fn screen_sequential(
    problem: &Problem<'_>,
    rows: &Rows<'_>,
    starts: &[Vec<f64>],
) -> Result<Vec<RestartOutcome>, GpError> {
    let restarts = starts.len();
    let max_iter = problem.settings.max_iter.max(1) as f64;
    let mut outcomes = Vec::with_capacity(restarts);
    for (r, theta0) in starts.iter().enumerate() {
        if problem.work.is_cancelled() {
            return Err(GpError::Cancelled);
        }
        let report = |e: usize| {
            let within = (e as f64 / max_iter).min(1.0);
            problem.work.report(
                (r as f64 + within) / restarts as f64,
                format!(
                    "hyperparameter fit: restart {} of {restarts}, evaluation {e}",
                    r + 1
                ),
            );
        };
        let Some((outcome, _)) = run(
            problem,
            rows,
            theta0.clone(),
            Vec::new(),
            FTOL_UNSCREENED,
            report,
        ) else {
            continue;
        };
        if problem.work.is_cancelled() {
            return Err(GpError::Cancelled);
        }
        outcomes.push(outcome);
    }
    Ok(outcomes)
}

/// The screened fit: every start on a `screen_rows` subsample (in parallel, each thread
/// taking the next start), then the best
/// refined on nested subsamples doubling up to all rows. The screening covers the first
/// fifth of the reported progress, the refinement stages the rest in proportion to n³.
fn screened(
    problem: &Problem<'_>,
    z: &[f64],
    ys: &[f64],
    groups: &[u32],
    starts: &[Vec<f64>],
) -> Result<(Vec<RestartOutcome>, Vec<RestartOutcome>), GpError> {
    let (d, m) = (problem.d, problem.m);
    let n = z.len() / d;
    let settings = problem.settings;
    // Nested subsamples, stratified by group: each group's rows in one seeded permutation
    // (groups in order from one generator), a subsample of `size` rows takes the prefix of
    // each group's permutation of its share (the shares grow with the size, so the
    // subsamples are nested), the rows then in order. One group: prefixes of one permutation.
    let n_groups = problem.layout.modes.len();
    let counts = group_counts(groups, n_groups);
    let mut members: Vec<Vec<usize>> = counts.iter().map(|&c| Vec::with_capacity(c)).collect();
    for (i, &g) in groups.iter().enumerate() {
        members[g as usize].push(i);
    }
    let mut perm_rng = ChaCha8Rng::seed_from_u64(settings.seed ^ 0x5c3e_e41e_d0c5_a11d);
    let perms: Vec<Vec<usize>> = members
        .iter()
        .map(|rows| {
            if rows.is_empty() {
                return Vec::new();
            }
            rand::seq::index::sample(&mut perm_rng, rows.len(), rows.len())
                .into_iter()
                .map(|k| rows[k])
                .collect()
        })
        .collect();
    let mut sizes = vec![settings.screen_rows];
    while sizes.last().is_some_and(|&s| 2 * s < n) {
        sizes.push(2 * sizes.last().copied().unwrap_or(n));
    }
    sizes.push(n);
    let subset = |size: usize| -> (Vec<f64>, Vec<f64>, Vec<u32>) {
        let shares = stratified_shares(&counts, size);
        let mut idx: Vec<usize> = perms
            .iter()
            .zip(&shares)
            .flat_map(|(p, &s)| p[..s].iter().copied())
            .collect();
        idx.sort_unstable();
        let mut zs = Vec::with_capacity(size * d);
        let mut yss = Vec::with_capacity(size * m);
        let mut gs = Vec::with_capacity(size);
        for &r in &idx {
            zs.extend_from_slice(&z[r * d..(r + 1) * d]);
            yss.extend_from_slice(&ys[r * m..(r + 1) * m]);
            gs.push(groups[r]);
        }
        (zs, yss, gs)
    };
    let cost = |s: usize| (s as f64).powi(3);
    let refine_cost: f64 = sizes[1..].iter().map(|&s| cost(s)).sum();
    let screen_share = 0.2;
    let restarts = starts.len();
    let max_iter = settings.max_iter.max(1) as f64;

    let screen_rows = sizes[0];
    let (z0, y0, g0) = subset(screen_rows);
    let rows0 = Rows {
        z: &z0,
        ys: &y0,
        groups: &g0,
    };
    let threads = std::thread::available_parallelism()
        .map_or(1, |t| t.get())
        .clamp(1, restarts);
    let done = std::sync::atomic::AtomicUsize::new(0);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut screened: Vec<Option<(RestartOutcome, Vec<Pair>)>> = vec![None; restarts];
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                let (rows0, done, next) = (&rows0, &done, &next);
                scope.spawn(move || {
                    let mut mine = Vec::new();
                    loop {
                        let r = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if r >= restarts || problem.work.is_cancelled() {
                            break;
                        }
                        let report = |e: usize| {
                            let finished = done.load(std::sync::atomic::Ordering::Relaxed);
                            let within = (e as f64 / max_iter).min(1.0);
                            problem.work.report(
                                screen_share * (finished as f64 + within) / restarts as f64,
                                format!(
                                    "hyperparameter fit: restart {} of {restarts} on {} of \
                                     {n} rows, evaluation {e}",
                                    r + 1,
                                    screen_rows
                                ),
                            );
                        };
                        let out = run(problem, rows0, starts[r].clone(), Vec::new(), FTOL, report);
                        done.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        mine.push((r, out));
                    }
                    mine
                })
            })
            .collect();
        for h in handles {
            for (r, out) in h.join().expect("a screening thread panicked") {
                screened[r] = out;
            }
        }
    });
    if problem.work.is_cancelled() {
        return Err(GpError::Cancelled);
    }
    let outcomes: Vec<RestartOutcome> = screened.iter().flatten().map(|(o, _)| o.clone()).collect();
    // The subsample can rank the optima wrongly (on few rows a white-noise fit can win), so
    // they are ranked by their value on the first refinement stage's rows: one
    // factorization each, no gradient.
    let (z1, y1, g1) = subset(sizes[1]);
    let rows1 = Rows {
        z: &z1,
        ys: &y1,
        groups: &g1,
    };
    let mut ranker = LmlObjective {
        problem,
        rows: &rows1,
        report: |_| {},
        evaluations: 0,
        last: None,
    };
    let Some((_, (best, hist))) = screened
        .into_iter()
        .flatten()
        .filter_map(|s| {
            let theta = problem.layout.theta(&s.0.params, &s.0.group_noise_vars);
            Some((ranker.value(&theta)?, s))
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
    else {
        if problem.work.is_cancelled() {
            return Err(GpError::Cancelled);
        }
        return Ok((outcomes, Vec::new()));
    };
    let mut theta = problem.layout.theta(&best.params, &best.group_noise_vars);
    let mut hist = hist;
    let mut refinement = Vec::new();
    let mut before = 0.0;
    for &size in &sizes[1..] {
        if problem.work.is_cancelled() {
            return Err(GpError::Cancelled);
        }
        let (zs, yss, gs) = subset(size);
        let rows = Rows {
            z: &zs,
            ys: &yss,
            groups: &gs,
        };
        let (from, span) = (
            screen_share + (1.0 - screen_share) * before / refine_cost,
            (1.0 - screen_share) * cost(size) / refine_cost,
        );
        let report = |e: usize| {
            problem.work.report(
                from + span * (e as f64 / (e as f64 + 5.0)),
                format!("hyperparameter fit: refining on {size} of {n} rows, evaluation {e}"),
            );
        };
        let Some((outcome, h)) = run(problem, &rows, theta.clone(), hist.clone(), FTOL, report)
        else {
            // The larger subset cannot be factored where the smaller one could: keep what
            // the last stage found, reported on the rows it was fitted on.
            break;
        };
        if problem.work.is_cancelled() {
            return Err(GpError::Cancelled);
        }
        theta = problem
            .layout
            .theta(&outcome.params, &outcome.group_noise_vars);
        hist = h;
        refinement.push(outcome);
        before += cost(size);
    }
    Ok((outcomes, refinement))
}

pub(crate) struct LbfgsResult {
    pub(crate) x: Vec<f64>,
    pub(crate) f: f64,
    pub(crate) iterations: usize,
    pub(crate) converged: bool,
    /// Why the run ended.
    pub(crate) stop: Stop,
    /// The curvature pairs at the end, for a next stage to start from.
    pub(crate) hist: Vec<Pair>,
}

/// Why an L-BFGS run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stop {
    /// The projected gradient's ∞-norm fell below the tolerance.
    Gradient,
    /// The relative decrease of one step fell below the tolerance.
    Decrease,
    /// The iteration limit was reached.
    MaxIterations,
    /// No step along the search direction decreased the objective (40 halvings).
    LineSearch,
}

impl Stop {
    /// A short name for reports: `gradient`, `decrease`, `max_iterations`, `line_search`.
    pub fn name(self) -> &'static str {
        match self {
            Stop::Gradient => "gradient",
            Stop::Decrease => "decrease",
            Stop::MaxIterations => "max_iterations",
            Stop::LineSearch => "line_search",
        }
    }

    /// Whether the run ended at a (numerically) stationary point.
    pub fn converged(self) -> bool {
        matches!(self, Stop::Gradient | Stop::Decrease)
    }
}

/// An L-BFGS curvature pair (s, y, 1/sᵀy).
pub(crate) type Pair = (Vec<f64>, Vec<f64>, f64);

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// An objective in two calls, so that rejected line-search trials cost only the value.
pub(crate) trait Objective {
    /// f(x), `None` where it cannot be evaluated.
    fn value(&mut self, x: &[f64]) -> Option<f64>;
    /// ∇f at the point of the last successful [`Objective::value`].
    fn gradient(&mut self) -> Option<Vec<f64>>;
}

/// Box-projected L-BFGS with backtracking, starting from the curvature pairs `hist`; `None`
/// if the start itself cannot be evaluated.
pub(crate) fn lbfgs(
    f: &mut dyn Objective,
    mut x: Vec<f64>,
    (lo, hi): (&[f64], &[f64]),
    max_iter: usize,
    grad_tol: f64,
    ftol: f64,
    mut hist: Vec<Pair>,
) -> Option<LbfgsResult> {
    const MEMORY: usize = 8;
    let n = x.len();
    let mut fx = f.value(&x)?;
    let mut g = f.gradient()?;
    let mut stop = Stop::MaxIterations;
    let mut it = 0;
    while it < max_iter {
        // Free variables: not at a bound with the gradient pushing outwards.
        let free: Vec<bool> = (0..n)
            .map(|i| !((x[i] <= lo[i] && g[i] > 0.0) || (x[i] >= hi[i] && g[i] < 0.0)))
            .collect();
        let pg: Vec<f64> = (0..n).map(|i| if free[i] { g[i] } else { 0.0 }).collect();
        if pg.iter().fold(0.0_f64, |a, v| a.max(v.abs())) < grad_tol {
            stop = Stop::Gradient;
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
        // Backtracking on the projected path; the gradient only at the accepted point.
        let mut t = 1.0;
        let mut accepted = None;
        for _ in 0..40 {
            let xt: Vec<f64> = (0..n)
                .map(|i| (x[i] + t * dir[i]).clamp(lo[i], hi[i]))
                .collect();
            let step: Vec<f64> = xt.iter().zip(&x).map(|(a, b)| a - b).collect();
            if let Some(ft) = f.value(&xt)
                && ft <= fx + 1e-4 * dot(&g, &step)
            {
                if let Some(gt) = f.gradient() {
                    accepted = Some((xt, ft, gt, step));
                }
                break;
            }
            t *= 0.5;
        }
        let Some((xt, ft, gt, s)) = accepted else {
            stop = Stop::LineSearch;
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
        if decrease.abs() <= ftol * fx.abs().max(1.0) {
            stop = Stop::Decrease;
            break;
        }
    }
    Some(LbfgsResult {
        x,
        f: fx,
        iterations: it,
        converged: stop.converged(),
        stop,
        hist,
    })
}
