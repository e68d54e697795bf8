//! Sweep of the latent dimension `J` with held-out contiguous blocks.
//!
//! # Method
//!
//! Rows are split into contiguous blocks by row index (time order is kept, so neighbouring,
//! strongly correlated samples do not straddle train and test). One streaming pass accumulates
//! [`Moments`] per block; training moments of an evaluation are the Chan merge of its training
//! blocks, so k folds cost one pass. For each `J = 1..=J_max` a direct fit on the training
//! moments is scored on the held-out moments with [`residual_mse_from_moments`]: the MSE of
//! the transferred held-out rows in the *training* target's standardized units (mean over rows
//! and target columns), averaged over evaluations weighted by held-out rows. No rows are
//! stored.
//!
//! # The `auto` rule
//!
//! The paper picks "the largest `J` before the error stops falling". Held-out MSE curves come in
//! two shapes: on low-noise data they drop by **decades** at the true latent dimension and then
//! lie on a noise floor; on real data they decay **gradually** and flatten. A threshold on the
//! absolute MSE (the former rule, `mse − min ≤ 1 % · (mse_0 − min)`) stops too early on the
//! first shape (6e-3 at J = 5 against 2.5e-8 at J = 6 counts as "all but 1 %"), so the rule works
//! on `log mse`, relative to the curve's own fall. With `msẽ = max(mse, ε · mse_0)`, the whole
//! fall `L = ln msẽ_0 − min_J ln msẽ(J)` (≥ 0) and the fall still to come after `J`,
//! `G(J) = ln msẽ(J) − min_{J' > J} ln msẽ(J')`:
//!
//! ```text
//! auto_J = min { J : G(J) ≤ τ · L },   τ = 0.05 by default,
//! ```
//!
//! the smallest `J` after which no larger `J` lowers the log held-out MSE by more than 5 % of its
//! whole fall from `J = 0` ([`AutoRule`]). Why this form and this value:
//! * a drop by decades at `r` is never crossed: at `J = r − 1` most of the fall is still to come
//!   (rank 6, noise 1e-3: 81 % of it at J = 5);
//! * above the knee the held-out floor is not flat: on the seeded rank-r data of the tests it
//!   still falls, by a few percent per component and once by 24 % in one step (4.5e-8 → 3.6e-8),
//!   while the whole fall is ln(1/3.6e-8) ≈ 17; a factor 1.24 is 1.3 % of that, so the floor
//!   and its wiggles are ignored whatever their shape, where a fixed factor (per component or
//!   in all) has to be tuned against them;
//! * comparing with the minimum over **every** later `J` catches a second drop after a plateau;
//! * a curve that decays gradually is followed until the fall still to come is 5 % of the whole
//!   (for `mse ∝ 1 + 10 · 0.7^J`, a fall of ln 100, until 1.26× the final value); a uniform slow
//!   decay with no knee is followed almost to its end;
//! * a curve that rises again above the knee (over-fitting) does not move the choice;
//! * `ε = 1e-12` (relative to the baseline `mse_0 ≈ 1`) puts everything below rounding level on
//!   one floor, so noise-free data do not chase ratios of rounding errors.

//! # The cap on `J`
//!
//! `J_max` is `min(requested, rank_s, rank_t)`, with each rank the smallest over the training
//! sets of all evaluations. A request above the ranks is not an error: the sweep stops at the
//! cap and reports it ([`SweepResult::capped_by`], [`SweepResult::source_rank`],
//! [`SweepResult::target_rank`]).

use super::data::{PairedSource, count_pairs};
use super::direct::{DirectParams, fit_direct_from_moments};
use super::error::{AlignError, Result, Side};
use super::model::residual_mse_from_moments;
use super::pca::{PcaModel, PcaParams};
use crate::linalg::Moments;
use crate::work::Work;

/// Which rows are held out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Holdout {
    /// The last fraction `p ∈ (0, 1)` of the rows (one evaluation).
    LastFraction(f64),
    /// `k ≥ 2` contiguous folds of (nearly) equal size (k evaluations).
    KFold(usize),
}

/// Hyperparameters of the sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepParams {
    /// Largest `J` asked for (the caller's `max_dim`); `None` = the smallest training rank over
    /// both sides and all evaluations. A value above that rank is capped (module docs).
    pub j_max: Option<usize>,
    pub holdout: Holdout,
    pub ridge: f64,
    /// The `auto` rule (module docs).
    pub auto: AutoRule,
    pub pca: PcaParams,
}

/// Most folds a [`Holdout::KFold`] may ask for: each fold holds an `O(D²)` accumulator and each
/// evaluation a list of its training folds, so `k` must not grow with the rows.
pub const MAX_FOLDS: usize = 100;

/// The `auto` rule of the module docs, as data, so a report can state which rule chose `J`
/// ([`AutoRule::NAME`], [`AutoRule::description`]) and with which threshold
/// ([`AutoRule::threshold`], the share `τ`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutoRule {
    /// `τ ∈ (0, 1)`: the largest share of the whole fall of `ln mse` that may still come after
    /// the chosen `J`.
    pub rel_log_gain: f64,
    /// `ε ≥ 0`: MSE values below `ε · mse_0` count as equal (rounding level).
    pub floor_rel: f64,
}

impl Default for AutoRule {
    fn default() -> Self {
        Self {
            rel_log_gain: 0.05,
            floor_rel: 1e-12,
        }
    }
}

impl AutoRule {
    /// Stable name of the rule, for reports (`rule` in the sweep's JSON).
    pub const NAME: &'static str = "log-mse-knee";

    /// The share `τ` (`threshold` in the sweep's JSON).
    pub fn threshold(&self) -> f64 {
        self.rel_log_gain
    }

    /// One sentence that states the rule with its numbers.
    pub fn description(&self) -> String {
        format!(
            "smallest J after which no larger J lowers ln(held-out MSE) by more than {} of its \
             whole fall from J = 0 to the best J (MSE below {:e} x the J = 0 baseline counts as \
             equal)",
            self.rel_log_gain, self.floor_rel
        )
    }

    /// Checks `τ ∈ (0, 1)` and `ε ≥ 0` (finite).
    pub fn validate(&self) -> Result<()> {
        if !(self.rel_log_gain > 0.0 && self.rel_log_gain < 1.0) {
            return Err(AlignError::InvalidParameter {
                name: "auto.rel_log_gain",
                reason: format!("must be in (0, 1), got {}", self.rel_log_gain),
            });
        }
        if !(self.floor_rel.is_finite() && self.floor_rel >= 0.0) {
            return Err(AlignError::InvalidParameter {
                name: "auto.floor_rel",
                reason: format!("must be finite and >= 0, got {}", self.floor_rel),
            });
        }
        Ok(())
    }

    /// `J` chosen from a sweep's points (in increasing `J`) and its baseline `mse_0`; `None` if
    /// there are no points. Non-finite MSE values count as +∞.
    pub fn pick(&self, points: &[SweepPoint], baseline: f64) -> Option<usize> {
        if points.is_empty() {
            return None;
        }
        let floor = if baseline.is_finite() {
            self.floor_rel * baseline.max(0.0)
        } else {
            0.0
        };
        // ln msẽ; ln 0 = −∞ only when ε = 0 and an MSE is exactly 0.
        let ln_level = |m: f64| {
            if m.is_nan() {
                f64::INFINITY
            } else {
                m.max(floor).ln()
            }
        };
        let logs: Vec<f64> = points.iter().map(|p| ln_level(p.mse)).collect();
        // later[i] = min over the points after i (+∞ after the last).
        let mut later = vec![f64::INFINITY; logs.len()];
        for i in (0..logs.len() - 1).rev() {
            later[i] = later[i + 1].min(logs[i + 1]);
        }
        let best = logs.iter().copied().fold(f64::INFINITY, f64::min);
        let fall = (ln_level(baseline) - best).max(0.0);
        let allowed = if fall.is_finite() {
            self.rel_log_gain * fall
        } else {
            0.0
        };
        let to_come = |i: usize| {
            if later[i] >= logs[i] {
                0.0 // no later gain (also covers ∞ ≥ ∞ and −∞ ≥ −∞)
            } else {
                logs[i] - later[i]
            }
        };
        (0..logs.len())
            .find(|&i| to_come(i) <= allowed)
            .map(|i| points[i].j)
    }
}

impl Default for SweepParams {
    fn default() -> Self {
        Self {
            j_max: None,
            holdout: Holdout::LastFraction(0.2),
            ridge: 0.0,
            auto: AutoRule::default(),
            pca: PcaParams::default(),
        }
    }
}

/// One point of the sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepPoint {
    pub j: usize,
    /// Held-out MSE in target standardized units.
    pub mse: f64,
}

/// Result of a sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepResult {
    pub points: Vec<SweepPoint>,
    /// `J` chosen by the `auto` rule.
    pub auto_j: usize,
    /// The rule that chose it.
    pub rule: AutoRule,
    /// The largest `J` swept: `min(requested, source_rank, target_rank)`.
    pub j_max: usize,
    /// The caller's `J_max`, if any.
    pub requested_j_max: Option<usize>,
    /// The side whose rank lowered the requested `J_max` (`None` if nothing was capped; the
    /// source on a tie).
    pub capped_by: Option<Side>,
    /// Smallest numerical rank of the source training rows over all evaluations.
    pub source_rank: usize,
    /// Smallest numerical rank of the target training rows over all evaluations.
    pub target_rank: usize,
    /// Held-out MSE of `J = 0` (predicting the training target mean).
    pub baseline_mse: f64,
    pub n_rows: u64,
}

/// [`AutoRule::pick`] with `rule` (module docs). `None` if `points` is empty.
pub fn auto_j(points: &[SweepPoint], baseline: f64, rule: &AutoRule) -> Option<usize> {
    rule.pick(points, baseline)
}

/// Runs the sweep (one counting pass if the source gives no row hint, plus one data pass).
pub fn sweep_direct(data: &dyn PairedSource, params: &SweepParams) -> Result<SweepResult> {
    sweep_direct_with(data, params, &Work::none())
}

/// [`sweep_direct`] that reports its progress to `work` (the data pass, then each J) and
/// stops with [`AlignError::Cancelled`] at the next chunk or J once `work` is cancelled.
pub fn sweep_direct_with(
    data: &dyn PairedSource,
    params: &SweepParams,
    work: &Work,
) -> Result<SweepResult> {
    const DATA_PASS: f64 = 0.6;
    let (ds, dt) = data.cols();
    params.auto.validate()?;
    if params.j_max == Some(0) {
        return Err(AlignError::LatentDimZero { field: "max_dim" });
    }
    let n = count_pairs(data)?;
    if n < 8 {
        return Err(AlignError::TooFewRows {
            side: Side::Source,
            needed: 8,
            got: n,
        });
    }
    // Block boundaries and evaluations (train blocks, test block).
    let (bounds, evals): (Vec<u64>, Vec<(Vec<usize>, usize)>) = match params.holdout {
        Holdout::LastFraction(p) => {
            if !(p > 0.0 && p < 1.0) {
                return Err(AlignError::InvalidParameter {
                    name: "holdout",
                    reason: format!("fraction must be in (0, 1), got {p}"),
                });
            }
            let h = ((p * n as f64).ceil() as u64).clamp(1, n - 2);
            (vec![0, n - h, n], vec![(vec![0], 1)])
        }
        Holdout::KFold(k) => {
            let k_max = (n / 4).min(MAX_FOLDS as u64);
            if k < 2 || k as u64 > k_max {
                return Err(AlignError::InvalidParameter {
                    name: "holdout",
                    reason: format!(
                        "k must be in 2..={k_max} (at most n/4 and at most {MAX_FOLDS}), got {k}"
                    ),
                });
            }
            let b = (0..=k as u64).map(|f| f * n / k as u64).collect();
            let e = (0..k)
                .map(|f| ((0..k).filter(|g| *g != f).collect(), f))
                .collect();
            (b, e)
        }
    };
    let nblocks = bounds.len() - 1;
    let mut blocks: Vec<Moments> = (0..nblocks).map(|_| Moments::new(ds + dt)).collect();
    let mut row0 = 0u64;
    data.for_each_pair_chunk(&mut |a, b| {
        if work.is_cancelled() {
            return Err(AlignError::Cancelled);
        }
        let m = (a.len() / ds.max(1)) as u64;
        let mut r = 0u64;
        while r < m {
            let g = row0 + r;
            let blk = bounds
                .partition_point(|x| *x <= g)
                .saturating_sub(1)
                .min(nblocks - 1);
            let end = (bounds[blk + 1] - row0).min(m).max(r + 1);
            let (ra, rb) = (r as usize, end as usize);
            blocks[blk]
                .push_pair_chunk(&a[ra * ds..rb * ds], ds, &b[ra * dt..rb * dt])
                .map_err(|e| AlignError::from_chunk(Side::Source, e))?;
            r = end;
        }
        row0 += m;
        work.report(
            DATA_PASS * row0 as f64 / n as f64,
            format!("sweep: read {row0} of {n} rows"),
        );
        Ok(())
    })?;
    let trains: Vec<Moments> = evals
        .iter()
        .map(|(tr, _)| {
            let mut acc = Moments::new(ds + dt);
            for &i in tr {
                acc.merge(&blocks[i]);
            }
            acc
        })
        .collect();
    let (mut source_rank, mut target_rank) = (usize::MAX, usize::MAX);
    for t in &trains {
        let ps = PcaModel::from_moments(&t.sub(0..ds), &params.pca, Side::Source)?;
        let pt = PcaModel::from_moments(&t.sub(ds..ds + dt), &params.pca, Side::Target)?;
        source_rank = source_rank.min(ps.rank);
        target_rank = target_rank.min(pt.rank);
    }
    let (rank_cap, rank_side) = if source_rank <= target_rank {
        (source_rank, Side::Source)
    } else {
        (target_rank, Side::Target)
    };
    if rank_cap == 0 {
        return Err(AlignError::LatentDimAboveRank {
            field: "max_dim",
            side: rank_side,
            j: 1,
            rank: 0,
        });
    }
    let (j_max, capped_by) = match params.j_max {
        Some(jm) if jm <= rank_cap => (jm, None),
        Some(_) => (rank_cap, Some(rank_side)),
        None => (rank_cap, None),
    };
    let mut points = Vec::with_capacity(j_max);
    let (mut num0, mut den0) = (0.0, 0.0);
    for j in 1..=j_max {
        if work.is_cancelled() {
            return Err(AlignError::Cancelled);
        }
        work.report(
            DATA_PASS + (1.0 - DATA_PASS) * (j - 1) as f64 / j_max as f64,
            format!("sweep: J = {j} of {j_max}"),
        );
        let (mut num, mut den) = (0.0, 0.0);
        for ((_, test), train) in evals.iter().zip(&trains) {
            let p = DirectParams {
                j,
                ridge: params.ridge,
                pca: params.pca,
            };
            let model = fit_direct_from_moments(train, ds, &p)?;
            let m = model.forward_matrix();
            let w = blocks[*test].count() as f64;
            num += w * residual_mse_from_moments(&blocks[*test], &model, &m);
            den += w;
            if j == 1 {
                let zero = faer::Mat::<f64>::zeros(m.nrows(), m.ncols());
                num0 += w * residual_mse_from_moments(&blocks[*test], &model, &zero);
                den0 += w;
            }
        }
        points.push(SweepPoint { j, mse: num / den });
    }
    let baseline_mse = num0 / den0;
    let auto_j = params
        .auto
        .pick(&points, baseline_mse)
        .ok_or(AlignError::LatentDimZero { field: "max_dim" })?;
    Ok(SweepResult {
        points,
        auto_j,
        rule: params.auto,
        j_max,
        requested_j_max: params.j_max,
        capped_by,
        source_rank,
        target_rank,
        baseline_mse,
        n_rows: n,
    })
}
