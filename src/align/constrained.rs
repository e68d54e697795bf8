//! Constrained alignments, solved as convex quadratic programs with clarabel.
//!
//! The paper leaves constrained alignment to future work; as convex programs these problems
//! are tractable. Each is stated here in clarabel's form
//!
//! ```text
//! minimize ½ xᵀ P x + qᵀ x   subject to   G x + s = h,  s ∈ K,
//! ```
//!
//! (clarabel calls `G, h` `A, b`; here `A` is the alignment map). `K` is always a nonnegative
//! orthant, so every constraint is a row `gᵀ x ≤ h`.
//!
//! # Variables
//!
//! `x = vec_r(A)`, the `J × J` map stacked row by row: `x[i·J + k] = A_ik`. With latent source
//! and target coordinates `s = V_sᵀ z_s`, `t = V_tᵀ z_t` and their population covariances
//! `Σ_ss`, `Σ_ts`, `Σ_tt` (one streaming pass of joint moments, as for [`super::direct`]):
//!
//! ```text
//! E‖t − A s‖² + λ‖A‖²_F = xᵀ (I_J ⊗ H) x − 2 vec_r(Σ_ts)ᵀ x + tr Σ_tt,   H = Σ_ss + λ I.
//! ```
//!
//! # `bounded`
//!
//! `P = 2 (I_J ⊗ H)`, `q = −2 vec_r(Σ_ts)`, plus the bound rows below. The reported objective
//! is `½xᵀPx + qᵀx + tr Σ_tt = E‖t − A s‖² + λ‖A‖²_F`; without bounds its minimizer is the
//! closed-form direct fit.
//!
//! # `sparse`
//!
//! The same objective plus `ℓ‖A‖₁`, with auxiliary `u ∈ ℝ^{J²}`, variables `(x, u)`:
//! `P = blkdiag(2 (I_J ⊗ H), 0)`, `q = (−2 vec_r(Σ_ts), ℓ 1)`, rows `x − u ≤ 0`, `−x − u ≤ 0`
//! (so `u = |x|` at the optimum). Bounds may be added. Entries with
//! `|A_ik| ≤ 1e-7 · max|A₀|` (`A₀` the unconstrained fit) are interior-point round-off of exact
//! zeros and are set to 0 (the count is reported as `zeros`).
//!
//! # `rough-bounded`
//!
//! The `A` closest in Frobenius norm to the rough solution `A_r` (see [`super::rough`]):
//! `P = 2 I`, `q = −2 vec_r(A_r)`, objective `‖A − A_r‖²_F` (constant `‖A_r‖²_F` added back),
//! subject to the bound rows on the transferred *source* rows.
//!
//! # Bound rows
//!
//! A source row with latent `s` is transferred to `d̂_c = μ_c + σ_c (V_t A s)_c`, the
//! de-standardized reconstruction of [`AlignmentModel`]. As `(V_t A s)_c = Σ_ik V_t[c,i] s_k
//! A_ik`, the bound `lo_c ≤ d̂_c ≤ hi_c` is the pair of rows
//!
//! ```text
//!  (V_t[c,:] ⊗ sᵀ) x ≤ (hi_c − μ_c)/σ_c − δ_c,    −(V_t[c,:] ⊗ sᵀ) x ≤ (μ_c − lo_c)/σ_c − δ_c,
//! ```
//!
//! with the bounds tightened by `δ_c = ½ τ (hi_c − lo_c)/σ_c` so that the solver's own
//! feasibility tolerance cannot push a row outside `[lo_c, hi_c]`.
//!
//! # The constraint subset (constraint generation)
//!
//! One row per sample, column and side would be `2 N D_t` dense rows of `J²` entries (30k × 28
//! × 2 rows of 324 entries at J = 18), so constraints are generated:
//!
//! 1. one streaming pass with the unconstrained `A₀` (the direct or rough fit) finds, per
//!    bounded column, the row with the largest and the row with the smallest transferred value;
//!    their upper and lower rows form the initial set (so the set always contains every
//!    column's extremes under the unconstrained solution);
//! 2. solve; one streaming pass over all training rows with the new `A` measures every
//!    violation `max(lo − d̂, d̂ − hi, 0) / (hi − lo)`;
//! 3. if the largest is `≤ τ` (default `1e-8`), stop: the bounds hold at every training row;
//!    else add, per bounded column and side, the `add_per_round` (default 8) worst violators
//!    and go to 2 (at most `max_rounds`, default 50).
//!
//! The result's `max_violation` is that of the last pass over *all* training rows (source rows
//! for rough-bounded), so the guarantee is stated for the training samples, and only for them.
//!
//! # Feasibility
//!
//! The latent coordinates have mean 0 over the training rows, so for *every* linear map the
//! transferred training rows have mean `μ_c` in column `c`. Hence `lo_c < μ_c < hi_c` is
//! necessary, and it is also sufficient (`A = 0` then satisfies every bound strictly). It is
//! checked before solving, and a failure names every conflicting column with its mean. If the
//! solver still reports infeasibility (round-off at a bound that barely contains the mean),
//! each bounded column is solved alone to name the columns that conflict.
//!
//! # Solver status
//!
//! The status is checked before any value is read: `Solved` is success; `AlmostSolved`
//! (reduced accuracy) is accepted only because step 2 re-checks every training row against
//! the bounds independently of the solver, and it is reported as `almost_solved`;
//! `PrimalInfeasible` (also reduced-accuracy) is [`AlignError::Infeasible`]; `MaxIterations`
//! and `MaxTime` are [`AlignError::SolverLimit`], never success; `DualInfeasible` (an
//! unbounded objective, i.e. a singular latent covariance) and numerical failures are
//! [`AlignError::Numerical`].

use std::collections::HashSet;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus as ClarabelStatus,
};
use faer::Mat;

use super::data::{PairedSource, RowSource, SourceHalf};
use super::direct::{DirectParams, fit_direct_from_moments, joint_moments, latent_covariances};
use super::error::{AlignError, Result, Side};
use super::model::{AlignmentModel, Method, residual_mse_from_moments};
use super::pca::{PcaModel, check_chunk, moments_of};
use super::rough::{RoughParams, fit_rough_with_pcas};
use crate::linalg::Matrix;
use crate::work::Work;

/// A bound `lo ≤ d̂_c ≤ hi` on one target column, in the target's data units.
#[derive(Debug, Clone, PartialEq)]
pub struct ColumnBound {
    /// Index into the target's (selected) columns.
    pub column: usize,
    /// The column's name, for messages.
    pub name: String,
    pub lo: f64,
    pub hi: f64,
}

/// Solver and constraint-generation settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolverSettings {
    /// clarabel's iteration limit per solve.
    pub max_iter: u32,
    /// clarabel's time limit per solve, seconds (`f64::INFINITY`: none).
    pub time_limit_s: f64,
    /// Largest accepted violation `τ` on any training row, relative to `hi − lo`.
    pub tolerance: f64,
    /// Most constraint-generation rounds.
    pub max_rounds: usize,
    /// Worst violators added per bounded column and side in each round.
    pub add_per_round: usize,
}

impl Default for SolverSettings {
    fn default() -> Self {
        Self {
            max_iter: 200,
            time_limit_s: f64::INFINITY,
            tolerance: 1e-8,
            max_rounds: 50,
            add_per_round: 8,
        }
    }
}

/// What to add to the unconstrained fit.
#[derive(Debug, Clone)]
pub struct ConstraintParams {
    /// Bounds on target columns (each column at most once).
    pub bounds: Vec<ColumnBound>,
    /// L1 weight `ℓ ≥ 0` on the entries of `A` (direct-correspondence methods only).
    pub l1: f64,
    pub solver: SolverSettings,
    /// Checked before each constraint-generation round (and reported to): a cancelled fit
    /// stops with [`AlignError::Cancelled`] after the solve in progress.
    pub work: Work,
}

/// Equal problems: the progress handle is not part of the problem.
impl PartialEq for ConstraintParams {
    fn eq(&self, other: &Self) -> bool {
        self.bounds == other.bounds && self.l1 == other.l1 && self.solver == other.solver
    }
}

impl ConstraintParams {
    pub fn bounds(bounds: Vec<ColumnBound>) -> Self {
        Self {
            bounds,
            l1: 0.0,
            solver: SolverSettings::default(),
            work: Work::none(),
        }
    }
    pub fn l1(l1: f64) -> Self {
        Self {
            bounds: Vec::new(),
            l1,
            solver: SolverSettings::default(),
            work: Work::none(),
        }
    }
}

/// The solver's terminal status when a result is returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolveStatus {
    Solved,
    /// Reduced accuracy; accepted because every training row was checked independently.
    AlmostSolved,
}

impl SolveStatus {
    pub fn name(self) -> &'static str {
        match self {
            SolveStatus::Solved => "solved",
            SolveStatus::AlmostSolved => "almost_solved",
        }
    }
}

/// What the solver did.
#[derive(Debug, Clone, PartialEq)]
pub struct SolverReport {
    /// Status of the last solve (`almost_solved` if any round was).
    pub status: SolveStatus,
    /// Interior-point iterations, summed over all rounds.
    pub iterations: u32,
    /// The objective of the module docs at the returned `A` (constant included).
    pub objective: f64,
    /// The same objective at the unconstrained fit `A₀` (a lower bound for `objective` when
    /// `ℓ = 0`).
    pub unconstrained_objective: f64,
    /// Solver time summed over all rounds, milliseconds.
    pub solve_ms: f64,
    /// Largest violation over all training rows, relative to `hi − lo` (0 without bounds).
    pub max_violation: f64,
    /// Bound rows in the final problem.
    pub constraints: usize,
    /// Rows checked in each violation pass (the training rows).
    pub rows_checked: u64,
    /// Solves (constraint-generation rounds).
    pub rounds: usize,
    /// QP variables (`J²`, or `2J²` with L1).
    pub variables: usize,
    /// Exact zeros in `A` (after thresholding, see the module docs).
    pub zeros: usize,
}

/// A constrained fit: the model (transfer as usual) and the solver's report.
#[derive(Debug, Clone, PartialEq)]
pub struct ConstrainedFit {
    pub model: AlignmentModel,
    pub report: SolverReport,
}

/// Bounds from the target data's range: `[min − m·r, max + m·r]`, `r = max − min`, for every
/// column (constant columns are skipped: every map transfers them to their constant value).
pub fn target_range_bounds(
    target: &dyn RowSource,
    names: &[String],
    margin: f64,
) -> Result<Vec<ColumnBound>> {
    if !(margin.is_finite() && margin >= 0.0) {
        return Err(AlignError::InvalidParameter {
            name: "bounds_from_target_margin",
            reason: format!("must be finite and >= 0, got {margin}"),
        });
    }
    let d = target.cols();
    let mut lo = vec![f64::INFINITY; d];
    let mut hi = vec![f64::NEG_INFINITY; d];
    target.for_each_chunk(&mut |c| {
        check_chunk(c, d, Side::Target)?;
        for row in c.chunks_exact(d) {
            for (k, v) in row.iter().enumerate() {
                lo[k] = lo[k].min(*v);
                hi[k] = hi[k].max(*v);
            }
        }
        Ok(())
    })?;
    Ok((0..d)
        .filter(|&k| hi[k] > lo[k])
        .map(|k| {
            let r = hi[k] - lo[k];
            ColumnBound {
                column: k,
                name: names.get(k).cloned().unwrap_or_else(|| format!("#{k}")),
                lo: lo[k] - margin * r,
                hi: hi[k] + margin * r,
            }
        })
        .collect())
}

/// `bounded` or `sparse` (by `params`: bounds and/or L1) on paired rows.
///
/// `method` must be [`Method::Bounded`] (bounds required) or [`Method::Sparse`].
pub fn fit_direct_constrained(
    data: &dyn PairedSource,
    direct: &DirectParams,
    method: Method,
    params: &ConstraintParams,
) -> Result<ConstrainedFit> {
    match method {
        Method::Bounded if params.bounds.is_empty() => {
            return Err(AlignError::InvalidParameter {
                name: "bounds",
                reason: "bounded alignment needs at least one bound".into(),
            });
        }
        Method::Bounded | Method::Sparse => {}
        _ => {
            return Err(AlignError::InvalidParameter {
                name: "method",
                reason: format!("{} is not a direct constrained method", method.name()),
            });
        }
    }
    check_l1(params.l1)?;
    check_settings(&params.solver)?;
    let (ds, dt) = data.cols();
    super::direct::check_j_against_columns(direct.j, ds, dt, "latent_dim")?;
    let joint = joint_moments(data)?;
    let base = fit_direct_from_moments(&joint, ds, direct)?;
    check_bounds(&params.bounds, &base.target)?;
    let j = base.j;
    let cov = latent_covariances(&joint, ds, &base.source, &base.target, j, &direct.pca);
    let reg = direct.ridge + base.eigen_floor;
    let h = Mat::from_fn(j, j, |a, b| cov.ss[(a, b)] + if a == b { reg } else { 0.0 });
    let q: Vec<f64> = (0..j * j).map(|x| -2.0 * cov.ts[(x / j, x % j)]).collect();
    let constant: f64 = (0..j).map(|i| cov.tt[(i, i)]).sum();
    let objective = Objective {
        h,
        q,
        constant,
        l1: params.l1,
    };
    let source = SourceHalf(data);
    let (a, report) = solve_generated(&base, &source, &objective, params)?;
    let mut model = base;
    model.method = method;
    model.a = a;
    let m = model.forward_matrix();
    model.train_mse = Some(residual_mse_from_moments(&joint, &model, &m));
    Ok(ConstrainedFit { model, report })
}

/// `rough-bounded` on unpaired rows: PCA of both sides, the rough fit, then the QP.
pub fn fit_rough_bounded(
    source: &dyn RowSource,
    target: &dyn RowSource,
    rough: &RoughParams,
    params: &ConstraintParams,
) -> Result<ConstrainedFit> {
    let ps = PcaModel::from_moments(&moments_of(source, Side::Source)?, &rough.pca, Side::Source)?;
    let pt = PcaModel::from_moments(&moments_of(target, Side::Target)?, &rough.pca, Side::Target)?;
    fit_rough_bounded_with_pcas(ps, pt, source, target, rough, params)
}

/// [`fit_rough_bounded`] from already fitted PCAs.
pub fn fit_rough_bounded_with_pcas(
    ps: PcaModel,
    pt: PcaModel,
    source: &dyn RowSource,
    target: &dyn RowSource,
    rough: &RoughParams,
    params: &ConstraintParams,
) -> Result<ConstrainedFit> {
    if params.bounds.is_empty() {
        return Err(AlignError::InvalidParameter {
            name: "bounds",
            reason: "rough-bounded alignment needs at least one bound".into(),
        });
    }
    if params.l1 != 0.0 {
        return Err(AlignError::InvalidParameter {
            name: "l1",
            reason: "rough-bounded has no L1 term (its objective is ‖A − A_rough‖²_F)".into(),
        });
    }
    check_settings(&params.solver)?;
    check_bounds(&params.bounds, &pt)?;
    let base = fit_rough_with_pcas(ps, pt, source, target, rough)?;
    let j = base.j;
    let ar = &base.a;
    let objective = Objective {
        h: Mat::identity(j, j),
        q: ar.data.iter().map(|v| -2.0 * v).collect(),
        constant: ar.data.iter().map(|v| v * v).sum(),
        l1: 0.0,
    };
    let (a, report) = solve_generated(&base, source, &objective, params)?;
    let mut model = base;
    model.method = Method::RoughBounded;
    model.a = a;
    // The pairs' MSE of the rough fit no longer describes this A.
    model.train_mse = None;
    Ok(ConstrainedFit { model, report })
}

fn check_l1(l1: f64) -> Result<()> {
    if l1.is_finite() && l1 >= 0.0 {
        Ok(())
    } else {
        Err(AlignError::InvalidParameter {
            name: "l1",
            reason: format!("must be finite and >= 0, got {l1}"),
        })
    }
}

fn check_settings(s: &SolverSettings) -> Result<()> {
    let bad = |reason: &str| {
        Err(AlignError::InvalidParameter {
            name: "solver",
            reason: reason.into(),
        })
    };
    if s.max_iter == 0 || s.max_rounds == 0 || s.add_per_round == 0 {
        return bad("max_iter, max_rounds and add_per_round must be positive");
    }
    if !(s.tolerance.is_finite() && s.tolerance > 0.0 && s.tolerance < 1.0) {
        return bad("tolerance must be in (0, 1)");
    }
    if s.time_limit_s.is_nan() || s.time_limit_s <= 0.0 {
        return bad("time_limit_s must be positive");
    }
    Ok(())
}

/// Columns in range, each at most once, finite, `lo < hi`.
fn check_bounds(bounds: &[ColumnBound], target: &PcaModel) -> Result<()> {
    let d = target.dim();
    let mut seen = HashSet::new();
    for b in bounds {
        let bad = |reason: String| {
            Err(AlignError::InvalidParameter {
                name: "bounds",
                reason,
            })
        };
        if b.column >= d {
            return bad(format!(
                "column {} ('{}') does not exist: the target has {d} columns",
                b.column, b.name
            ));
        }
        if !seen.insert(b.column) {
            return bad(format!("column '{}' is bounded twice", b.name));
        }
        if !(b.lo.is_finite() && b.hi.is_finite()) {
            return bad(format!(
                "'{}': bounds must be finite, got {}:{}",
                b.name, b.lo, b.hi
            ));
        }
        if b.lo >= b.hi {
            return bad(format!(
                "'{}': lo must be less than hi, got {}:{}",
                b.name, b.lo, b.hi
            ));
        }
    }
    Ok(())
}

/// `xᵀ (I ⊗ H) x + qᵀ x + constant + ℓ‖x‖₁` (the QP has `P = 2 (I ⊗ H)`).
struct Objective {
    h: Mat<f64>,
    q: Vec<f64>,
    constant: f64,
    l1: f64,
}

impl Objective {
    fn value(&self, x: &[f64]) -> f64 {
        let j = self.h.nrows();
        let mut v = self.constant;
        for r in 0..j {
            let a = &x[r * j..(r + 1) * j];
            for p in 0..j {
                let hp: f64 = (0..j).map(|k| self.h[(p, k)] * a[k]).sum();
                v += a[p] * hp;
            }
        }
        v + self.q.iter().zip(x).map(|(q, x)| q * x).sum::<f64>()
            + self.l1 * x.iter().map(|x| x.abs()).sum::<f64>()
    }
}

/// One generated bound row: source latent `s` at `row`, target column `column`, `upper` side.
#[derive(Debug, Clone)]
struct BoundRow {
    row: u64,
    bound: usize,
    upper: bool,
    s: Vec<f64>,
}

/// A bound in standardized units, with the rows of `V_t` it needs.
struct StdBound {
    mu: f64,
    sigma: f64,
    lo: f64,
    hi: f64,
    /// `V_t[c, 0..J]`.
    v: Vec<f64>,
}

impl StdBound {
    /// `(V_t[c,:] A) ∈ ℝ^J` for row-major `a`.
    fn w(&self, a: &[f64]) -> Vec<f64> {
        let j = self.v.len();
        (0..j)
            .map(|k| (0..j).map(|i| self.v[i] * a[i * j + k]).sum())
            .collect()
    }
    fn range(&self) -> f64 {
        self.hi - self.lo
    }
    /// Relative violation of the data-space value `d`.
    fn violation(&self, d: f64) -> f64 {
        (self.lo - d).max(d - self.hi).max(0.0) / self.range()
    }
}

/// `f(row, bound index, transferred value, latent s)`.
type RowBoundFn<'a> = dyn FnMut(u64, usize, f64, &[f64]) + 'a;

/// Streams the source rows with map `a`, calling `f(row, bound index, value, s)` for every row
/// and bound; `s` is the row's latent.
fn for_each_transferred(
    model: &AlignmentModel,
    source: &dyn RowSource,
    bounds: &[StdBound],
    a: &[f64],
    f: &mut RowBoundFn<'_>,
) -> Result<u64> {
    let p = &model.source;
    let j = model.j;
    let vs = p.basis(j);
    let ws: Vec<Vec<f64>> = bounds.iter().map(|b| b.w(a)).collect();
    let mut row0 = 0u64;
    let mut s_row = vec![0.0; j];
    source.for_each_chunk(&mut |c| {
        let m = check_chunk(c, p.dim(), Side::Source)?;
        let s = p.standardize(c) * &vs;
        for r in 0..m {
            for (k, v) in s_row.iter_mut().enumerate() {
                *v = s[(r, k)];
            }
            for (bi, (b, w)) in bounds.iter().zip(&ws).enumerate() {
                let y: f64 = w.iter().zip(&s_row).map(|(w, s)| w * s).sum();
                f(row0 + r as u64, bi, b.mu + b.sigma * y, &s_row);
            }
        }
        row0 += m as u64;
        Ok(())
    })?;
    Ok(row0)
}

/// The constraint-generation loop of the module docs. Returns `A` and the report.
fn solve_generated(
    base: &AlignmentModel,
    source: &dyn RowSource,
    objective: &Objective,
    params: &ConstraintParams,
) -> Result<(Matrix, SolverReport)> {
    let j = base.j;
    let settings = &params.solver;
    let vt = base.target.basis(j);
    let bounds: Vec<StdBound> = params
        .bounds
        .iter()
        .map(|b| StdBound {
            mu: base.target.mean[b.column],
            sigma: base.target.scale[b.column],
            lo: b.lo,
            hi: b.hi,
            v: (0..j).map(|i| vt[(b.column, i)]).collect(),
        })
        .collect();
    check_means(&params.bounds, &bounds, settings.tolerance)?;

    let a0 = base.a.data.clone();
    let unconstrained_objective = objective.value(&a0);
    let variables = if objective.l1 > 0.0 { 2 * j * j } else { j * j };

    // Step 1: each bounded column's extremes under A₀ (rows whose V_t row is 0 are skipped:
    // such a column is transferred to μ_c by every map).
    let nb = bounds.len();
    let mut max: Vec<Option<(f64, BoundRow)>> = vec![None; nb];
    let mut min: Vec<Option<(f64, BoundRow)>> = vec![None; nb];
    for_each_transferred(base, source, &bounds, &a0, &mut |row, bi, d, s| {
        if max[bi].as_ref().is_none_or(|(v, _)| d > *v) {
            max[bi] = Some((d, bound_row(row, bi, true, s)));
        }
        if min[bi].as_ref().is_none_or(|(v, _)| d < *v) {
            min[bi] = Some((d, bound_row(row, bi, false, s)));
        }
    })?;
    let mut rows: Vec<BoundRow> = max
        .into_iter()
        .chain(min)
        .flatten()
        .map(|(_, r)| r)
        .filter(|r| bounds[r.bound].v.iter().any(|v| *v != 0.0))
        .collect();
    let mut present: HashSet<(u64, usize, bool)> =
        rows.iter().map(|r| (r.row, r.bound, r.upper)).collect();

    let mut iterations = 0u32;
    let mut solve_ms = 0.0;
    let mut almost = false;
    for round in 1..=settings.max_rounds {
        if params.work.is_cancelled() {
            return Err(AlignError::Cancelled);
        }
        params.work.report(
            (round - 1) as f64 / settings.max_rounds as f64,
            format!(
                "constraint generation: round {round}, {} bound rows",
                rows.len()
            ),
        );
        let qp = build_qp(objective, &bounds, &rows, settings.tolerance);
        let sol = match solve_qp(&qp, settings) {
            Ok(sol) => sol,
            Err(QpFailure::Infeasible) => {
                return Err(diagnose_infeasible(
                    objective,
                    &bounds,
                    &rows,
                    &params.bounds,
                    settings,
                ));
            }
            Err(QpFailure::Other(e)) => return Err(e),
        };
        iterations += sol.iterations;
        solve_ms += sol.solve_ms;
        almost |= sol.almost;
        let mut a: Vec<f64> = sol.x[..j * j].to_vec();
        let mut zeros = 0;
        if objective.l1 > 0.0 {
            let big = a0.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for v in a.iter_mut() {
                if v.abs() <= 1e-7 * big {
                    *v = 0.0;
                }
            }
        }
        zeros += a.iter().filter(|v| **v == 0.0).count();

        // Step 2: every training row against the bounds.
        let k = settings.add_per_round;
        let mut worst: Vec<Vec<(f64, BoundRow)>> = vec![Vec::new(); 2 * nb];
        let mut max_violation = 0.0f64;
        let rows_checked = if nb == 0 {
            source.rows_hint().unwrap_or(0)
        } else {
            for_each_transferred(base, source, &bounds, &a, &mut |row, bi, d, s| {
                let b = &bounds[bi];
                let viol = b.violation(d);
                max_violation = max_violation.max(viol);
                if viol > settings.tolerance {
                    let upper = d > b.hi;
                    let list = &mut worst[2 * bi + usize::from(upper)];
                    if list.len() < k || viol > list[list.len() - 1].0 {
                        let at = list.partition_point(|(v, _)| *v >= viol);
                        list.insert(at, (viol, bound_row(row, bi, upper, s)));
                        list.truncate(k);
                    }
                }
            })?
        };
        if max_violation <= settings.tolerance {
            let report = SolverReport {
                status: if almost {
                    SolveStatus::AlmostSolved
                } else {
                    SolveStatus::Solved
                },
                iterations,
                objective: objective.value(&a),
                unconstrained_objective,
                solve_ms,
                max_violation,
                constraints: rows.len(),
                rows_checked,
                rounds: round,
                variables,
                zeros,
            };
            return Ok((Matrix::from_row_major(j, j, a).expect("J × J"), report));
        }
        // Step 3: add the worst violators not yet in the set.
        let before = rows.len();
        for r in worst.into_iter().flatten().map(|(_, r)| r) {
            if present.insert((r.row, r.bound, r.upper)) {
                rows.push(r);
            }
        }
        if rows.len() == before {
            return Err(AlignError::Numerical {
                reason: format!(
                    "the solver's accuracy leaves a violation of {max_violation:.3e} (relative \
                     to the bound range) at rows already constrained; tolerance {:.1e}",
                    settings.tolerance
                ),
            });
        }
    }
    Err(AlignError::SolverLimit {
        what: format!(
            "constraint generation did not reach violation <= {:.1e} within {} rounds ({} bound \
             rows)",
            settings.tolerance,
            settings.max_rounds,
            rows.len()
        ),
        iterations,
    })
}

fn bound_row(row: u64, bound: usize, upper: bool, s: &[f64]) -> BoundRow {
    BoundRow {
        row,
        bound,
        upper,
        s: s.to_vec(),
    }
}

/// `lo_c < μ_c < hi_c` (tightened) for every bound: necessary, see the module docs.
fn check_means(given: &[ColumnBound], bounds: &[StdBound], tolerance: f64) -> Result<()> {
    let bad: Vec<String> = given
        .iter()
        .zip(bounds)
        .filter(|(_, b)| {
            let d = 0.5 * tolerance * b.range();
            !(b.lo + d < b.mu && b.mu < b.hi - d)
        })
        .map(|(g, b)| {
            format!(
                "'{}' (mean {:.6}, bounds [{}, {}])",
                g.name, b.mu, g.lo, g.hi
            )
        })
        .collect();
    if bad.is_empty() {
        return Ok(());
    }
    Err(AlignError::Infeasible {
        reason: format!(
            "no linear map can meet the bounds on {}: every map transfers the training rows \
             to the column's mean on average (the latent coordinates have mean 0), so the mean \
             must lie strictly inside the bounds",
            bad.join(", ")
        ),
    })
}

/// Dense QP data in clarabel's form: `P` upper triangle, `q`, rows `G x ≤ h`.
struct Qp {
    n: usize,
    /// Upper-triangular entries `(row, col, value)` of `P`.
    p: Vec<(usize, usize, f64)>,
    q: Vec<f64>,
    /// Sparse rows `(entries, h)` of `G x ≤ h`.
    g: Vec<(Vec<(usize, f64)>, f64)>,
}

fn build_qp(objective: &Objective, bounds: &[StdBound], rows: &[BoundRow], tolerance: f64) -> Qp {
    let j = objective.h.nrows();
    let jj = j * j;
    let l1 = objective.l1 > 0.0;
    let n = if l1 { 2 * jj } else { jj };
    let mut p = Vec::new();
    for r in 0..j {
        for a in 0..j {
            for b in a..j {
                let v = 2.0 * objective.h[(a, b)];
                if v != 0.0 {
                    p.push((r * j + a, r * j + b, v));
                }
            }
        }
    }
    let mut q = objective.q.clone();
    let mut g = Vec::new();
    if l1 {
        q.extend(std::iter::repeat_n(objective.l1, jj));
        for k in 0..jj {
            g.push((vec![(k, 1.0), (jj + k, -1.0)], 0.0));
            g.push((vec![(k, -1.0), (jj + k, -1.0)], 0.0));
        }
    }
    for r in rows {
        let b = &bounds[r.bound];
        let delta = 0.5 * tolerance * b.range() / b.sigma;
        let sign = if r.upper { 1.0 } else { -1.0 };
        let h = if r.upper {
            (b.hi - b.mu) / b.sigma - delta
        } else {
            (b.mu - b.lo) / b.sigma - delta
        };
        let mut e = Vec::with_capacity(jj);
        for i in 0..j {
            for k in 0..j {
                let v = sign * b.v[i] * r.s[k];
                if v != 0.0 {
                    e.push((i * j + k, v));
                }
            }
        }
        g.push((e, h));
    }
    Qp { n, p, q, g }
}

struct QpSolution {
    x: Vec<f64>,
    iterations: u32,
    solve_ms: f64,
    almost: bool,
}

enum QpFailure {
    Infeasible,
    Other(AlignError),
}

/// Column-compressed form of `(row, col, value)` triplets (no duplicates).
fn csc(m: usize, n: usize, mut t: Vec<(usize, usize, f64)>) -> CscMatrix<f64> {
    t.sort_by_key(|&(r, c, _)| (c, r));
    let mut colptr = vec![0usize; n + 1];
    for &(_, c, _) in &t {
        colptr[c + 1] += 1;
    }
    for c in 0..n {
        colptr[c + 1] += colptr[c];
    }
    let rowval = t.iter().map(|&(r, _, _)| r).collect();
    let nzval = t.iter().map(|&(_, _, v)| v).collect();
    CscMatrix::new(m, n, colptr, rowval, nzval)
}

/// Solves one QP; the status is checked before `x` is read.
fn solve_qp(qp: &Qp, s: &SolverSettings) -> std::result::Result<QpSolution, QpFailure> {
    let m = qp.g.len();
    let p = csc(qp.n, qp.n, qp.p.clone());
    let g = csc(
        m,
        qp.n,
        qp.g.iter()
            .enumerate()
            .flat_map(|(i, (e, _))| e.iter().map(move |&(c, v)| (i, c, v)))
            .collect(),
    );
    let h: Vec<f64> = qp.g.iter().map(|(_, h)| *h).collect();
    let cones = if m > 0 {
        vec![NonnegativeConeT(m)]
    } else {
        Vec::new()
    };
    let settings = DefaultSettings {
        verbose: false,
        max_iter: s.max_iter,
        time_limit: s.time_limit_s,
        tol_gap_abs: 1e-10,
        tol_gap_rel: 1e-10,
        tol_feas: 1e-10,
        ..DefaultSettings::default()
    };
    let mut solver = DefaultSolver::new(&p, &qp.q, &g, &h, &cones, settings).map_err(|e| {
        QpFailure::Other(AlignError::Numerical {
            reason: format!("the solver rejected the problem data: {e}"),
        })
    })?;
    solver.solve();
    let sol = &solver.solution;
    let almost = match sol.status {
        ClarabelStatus::Solved => false,
        ClarabelStatus::AlmostSolved => true,
        ClarabelStatus::PrimalInfeasible | ClarabelStatus::AlmostPrimalInfeasible => {
            return Err(QpFailure::Infeasible);
        }
        ClarabelStatus::MaxIterations | ClarabelStatus::MaxTime => {
            return Err(QpFailure::Other(AlignError::SolverLimit {
                what: format!(
                    "the solver stopped at its {} ({} iterations, limit {}, time limit {} s) \
                     before converging",
                    if sol.status == ClarabelStatus::MaxTime {
                        "time limit"
                    } else {
                        "iteration limit"
                    },
                    sol.iterations,
                    s.max_iter,
                    s.time_limit_s
                ),
                iterations: sol.iterations,
            }));
        }
        ClarabelStatus::DualInfeasible | ClarabelStatus::AlmostDualInfeasible => {
            return Err(QpFailure::Other(AlignError::Numerical {
                reason: "the objective is unbounded (dual infeasible): the latent covariance \
                         is singular; add a ridge"
                    .into(),
            }));
        }
        other => {
            return Err(QpFailure::Other(AlignError::Numerical {
                reason: format!(
                    "the solver failed with status {other:?} after {} iterations",
                    sol.iterations
                ),
            }));
        }
    };
    if sol.x.iter().any(|v| !v.is_finite()) {
        return Err(QpFailure::Other(AlignError::Numerical {
            reason: "the solver returned non-finite values".into(),
        }));
    }
    Ok(QpSolution {
        x: sol.x.clone(),
        iterations: sol.iterations,
        solve_ms: sol.solve_time * 1e3,
        almost,
    })
}

/// Names the bounded columns whose rows are infeasible on their own (each solved alone); if
/// none is, the conflict is joint.
fn diagnose_infeasible(
    objective: &Objective,
    bounds: &[StdBound],
    rows: &[BoundRow],
    given: &[ColumnBound],
    settings: &SolverSettings,
) -> AlignError {
    let mut alone = Vec::new();
    for (bi, g) in given.iter().enumerate() {
        let own: Vec<BoundRow> = rows.iter().filter(|r| r.bound == bi).cloned().collect();
        let qp = build_qp(objective, bounds, &own, settings.tolerance);
        if let Err(QpFailure::Infeasible) = solve_qp(&qp, settings) {
            alone.push(format!("'{}' [{}, {}]", g.name, g.lo, g.hi));
        }
    }
    let reason = if alone.is_empty() {
        let all: Vec<&str> = given.iter().map(|g| g.name.as_str()).collect();
        format!(
            "the bounds are infeasible together, though each column's bounds are feasible \
             alone; they conflict among {}",
            all.join(", ")
        )
    } else {
        format!(
            "no linear map keeps the transferred training rows within the bounds on {}",
            alone.join(", ")
        )
    };
    AlignError::Infeasible { reason }
}

#[cfg(test)]
pub(crate) fn solve_rows_for_test(
    h: Mat<f64>,
    q: Vec<f64>,
    rows: Vec<(Vec<(usize, f64)>, f64)>,
    settings: &SolverSettings,
) -> Result<Vec<f64>> {
    let j = h.nrows();
    let objective = Objective {
        h,
        q,
        constant: 0.0,
        l1: 0.0,
    };
    let mut qp = build_qp(&objective, &[], &[], settings.tolerance);
    debug_assert_eq!(qp.n, j * j);
    qp.g = rows;
    match solve_qp(&qp, settings) {
        Ok(s) => Ok(s.x),
        Err(QpFailure::Infeasible) => Err(AlignError::Infeasible {
            reason: "test problem".into(),
        }),
        Err(QpFailure::Other(e)) => Err(e),
    }
}
