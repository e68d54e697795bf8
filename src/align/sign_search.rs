//! The `search` sign policy: the orientation of rough alignment chosen from the data.
//!
//! # Problem
//!
//! Rough alignment maps source latents to target latents by `A = diag(σ_i a_i)`,
//! `a_i = sqrt(λ_t,i / λ_s,i)` ([`super::rough`]). Every sign pattern `σ ∈ {±1}^J` gives the
//! same latent covariance `A Λ_s Aᵀ = Λ_t`, hence the same KL divergence: the paper's criterion
//! cannot tell the `2^J` patterns apart. The `skewness` policy breaks the tie with third
//! moments, which are near zero for periodic robot motion (their signs are then noise). This
//! policy scores the patterns with more of the data than the second moments and keeps the
//! best.
//!
//! # Samples
//!
//! One streaming pass per side picks a seeded uniform subsample of at most `max_rows` rows
//! (default [`DEFAULT_SEARCH_ROWS`] = 512; reservoir sampling, Algorithm R, with a ChaCha8
//! generator seeded with `seed` on stream 0 for the source and stream 1 for the target; all
//! rows if there are fewer). Their latents are `s = V_{s,J}ᵀ z_s` and `t = V_{t,J}ᵀ z_t`
//! (standardized with the PCA's `μ, σ`). The memory is `O(max_rows · (D + max_rows))`,
//! independent of `N`.
//!
//! # Criteria
//!
//! * **`energy-distance`** (no target outputs named): the energy distance between the
//!   transferred source latents `X = A s` and the target latents `Y = t` in the
//!   `J`-dimensional target latent space,
//!   `E(P, Q) = 2 E‖X − Y‖ − E‖X − X'‖ − E‖Y − Y'‖`,
//!   as V-statistics over the subsamples (means over all `n_s n_t`, `n_s²` and `n_t²` pairs).
//!   It is ≥ 0 and zero only for equal distributions, so it sees every moment, not only the
//!   second. A sign flip is an isometry of the transferred set (`‖σ∘(x − x')‖ = ‖x − x'‖`),
//!   so only the cross term depends on `σ`: the search ranks patterns by `E‖A s − t‖` and
//!   reports the full energy distance (the two within-sample terms computed once).
//! * **`model-consistency`** (target output columns named): an exact GP ([`crate::gp`]:
//!   hyperparameters by [`fit_hyperparameters`] on a seeded subsample of at most
//!   [`DEFAULT_MODEL_ROWS`] = 400 rows of the target sample with [`DEFAULT_MODEL_RESTARTS`] = 2
//!   restarts, then [`ExactGp`]) from the target's other columns to its output columns, fitted
//!   on the target's own rows. For each pattern the source sample is transferred into the
//!   target's space, `ẑ_t = V_{t,J} A s`, and scored by the mean squared residual
//!   `mean_{rows, outputs} (ẑ_out − m̄(ẑ_in))²`, `m̄` the GP's posterior mean in the target's
//!   standardized units (`(m − μ_c)/σ_c` per output column `c`). The right orientation puts
//!   transferred rows where the target's own relation (e.g. forward kinematics) holds.
//!   **Only the mean is used**: it costs `O(n_gp (D_in + m))` per transferred row, while the
//!   posterior variance needs a triangular solve, `O(n_gp²)` per row and pattern (about 400×
//!   more at 400 model rows; 1024 patterns × 512 rows × 400² ≈ 8·10¹⁰ flops at `J = 10`).
//!   A wrong pattern that moves inputs away from the target's data gets the prior mean there,
//!   so its residual is about the outputs' variance: it still scores badly without the
//!   variance.
//!
//! # Search
//!
//! * **Exhaustive** for `J ≤ exhaustive_max_j` (default [`EXHAUSTIVE_MAX_J`] = 10, i.e. up to
//!   1024 patterns), in Gray-code order: consecutive patterns differ in one sign, so the
//!   energy criterion keeps the squared distances `D²_ab = ‖x_a − y_b‖²` and updates them for
//!   a flip of coordinate `i` by `D²_ab += 4 x_ai y_bi` (`x_ai` before the flip): `O(n_s n_t)`
//!   per pattern instead of `O(n_s n_t J)`. The model criterion updates the transferred rows by
//!   a rank-one term per flip and evaluates the GP mean.
//! * **Greedy** above that: the starts are the skewness pattern, all `+1` (in the canonical
//!   coordinates below, i.e. the `positive` policy) and `random_starts` (default 4) seeded
//!   random patterns (stream 2). From **each** distinct start, repeatedly take the single flip
//!   that improves the score most, until none does; keep the best end. Each step evaluates
//!   `J` patterns, so a search costs `O(starts · J · steps)` evaluations instead of `2^J`; it
//!   finds a local optimum (every single flip is worse), not necessarily the global one.
//!   Descending from the best start only (the cheaper variant) found the exhaustive optimum
//!   of the periodic-curve test at `J = 7` in 8 of 20 seeds; from every start, in 20 of 20
//!   (`greedy_search_finds_the_exhaustive_optimum_or_an_equally_right_pattern`).
//!
//! # Independence of the eigensolver's sign conventions
//!
//! Before searching, each latent is put in canonical coordinates: `c_i` is the sign of the
//! largest-|loading| entry of eigenvector `v_i` (first on ties), `s̃_i = c_{s,i} s_i`,
//! `t̃_i = c_{t,i} t_i`, and the search runs over patterns `τ` of `s̃ ↦ τ ∘ a ∘ s̃`; the
//! signs of the model are `σ_i = c_{s,i} c_{t,i} τ_i`. Flipping an eigenvector flips its latent
//! and its `c_i` together, so `s̃`, `t̃` (bit for bit: negation is exact), the search, `τ` and
//! the transferred rows `V_t A V_sᵀ z` are unchanged while `σ_i` flips.
//!
//! # Report
//!
//! [`SignSearch`]: the criterion, the search kind, the chosen pattern's score, the runner-up
//! (the best other pattern the search evaluated) with its signs and score, the margin between
//! them (absolute, and relative to the runner-up's score), the patterns evaluated and the rows
//! used. Scores of the chosen pattern and the runner-up are recomputed directly (not from the
//! incremental updates). A margin near 0 says the data do not decide; symmetries of the data
//! (a periodic motion shifted by half a period flips its odd harmonics together) make several
//! patterns equally right, and any of them is a correct answer.

use std::collections::HashSet;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::data::{Reservoir, RowSource};
use super::error::{AlignError, Result, Side};
use super::pca::{PcaModel, check_chunk};
use super::rough::latent_skewness;
use crate::gp::{Dataset, ExactGp, ExactGpParams, GpError, HyperFitSettings, fit_hyperparameters};

/// Default rows per side of the subsamples the criteria are computed on.
pub const DEFAULT_SEARCH_ROWS: usize = 512;
/// Most rows per side a request may ask for (the energy criterion keeps `n_s × n_t` squared
/// distances: 128 MiB at this size).
pub const MAX_SEARCH_ROWS: usize = 4096;
/// Largest `J` searched exhaustively by default (`2^10 = 1024` patterns).
pub const EXHAUSTIVE_MAX_J: usize = 10;
/// Default rows of the target model of the model-consistency criterion.
pub const DEFAULT_MODEL_ROWS: usize = 400;
/// Default restarts of the target model's hyperparameter fit.
pub const DEFAULT_MODEL_RESTARTS: usize = 2;
/// Default seeded random starts of the greedy search (besides skewness and all `+1`).
pub const DEFAULT_RANDOM_STARTS: usize = 4;

/// Settings of the search (module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct SignSearchParams {
    /// Rows per side of the seeded subsamples (≥ 2, ≤ [`MAX_SEARCH_ROWS`]).
    pub max_rows: usize,
    /// Seed of the subsamples, the random starts and the target model.
    pub seed: u64,
    /// Indices into the target's columns of the outputs of the model criterion; empty: the
    /// energy criterion.
    pub target_outputs: Vec<usize>,
    /// Largest `J` searched exhaustively; greedy above.
    pub exhaustive_max_j: usize,
    /// Seeded random starts of the greedy search.
    pub random_starts: usize,
    /// Rows of the target model (model criterion).
    pub model_rows: usize,
    /// Restarts of the target model's hyperparameter fit.
    pub model_restarts: usize,
}

impl Default for SignSearchParams {
    fn default() -> Self {
        Self {
            max_rows: DEFAULT_SEARCH_ROWS,
            seed: 0,
            target_outputs: Vec::new(),
            exhaustive_max_j: EXHAUSTIVE_MAX_J,
            random_starts: DEFAULT_RANDOM_STARTS,
            model_rows: DEFAULT_MODEL_ROWS,
            model_restarts: DEFAULT_MODEL_RESTARTS,
        }
    }
}

/// What the search minimized.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SignCriterion {
    /// Energy distance between transferred source latents and target latents.
    EnergyDistance,
    /// Mean squared residual of transferred rows against a GP of the target's own rows.
    ModelConsistency,
}

/// How the patterns were searched.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SearchKind {
    /// Every one of the `2^J` patterns.
    Exhaustive,
    /// Single flips from each of a few starts until none improves; the best end wins.
    Greedy,
}

/// The report of a sign search (module docs), stored with the model.
#[derive(Debug, Clone, PartialEq)]
pub struct SignSearch {
    pub criterion: SignCriterion,
    pub kind: SearchKind,
    /// The chosen pattern's score (energy distance, or mean squared residual in target
    /// standardized units); lower is better.
    pub score: f64,
    /// The best pattern other than the chosen one that the search evaluated (model signs,
    /// like [`super::AlignmentModel::signs`]).
    pub runner_up_signs: Vec<f64>,
    pub runner_up_score: f64,
    /// `runner_up_score − score` (≥ 0).
    pub margin: f64,
    /// `margin / runner_up_score` (0 if that is 0).
    pub relative_margin: f64,
    /// Greedy: the score of the start whose descent ended at the chosen pattern.
    pub start_score: Option<f64>,
    /// Distinct patterns scored (`2^J` when exhaustive).
    pub patterns_evaluated: u64,
    /// Rows of the source and target subsamples.
    pub source_rows: usize,
    pub target_rows: usize,
    /// The settings that reproduce it.
    pub seed: u64,
    pub max_rows: usize,
    /// Target output columns of the model criterion (indices into the target's columns).
    pub target_outputs: Vec<usize>,
    /// Rows the target model was fitted on (model criterion; 0 otherwise).
    pub model_rows: usize,
}

/// Chooses the signs of rough alignment by the search of the module docs. `a` holds the
/// magnitudes `sqrt(λ_t,i / λ_s,i)`; returns the model signs `σ` and the report.
pub fn search_signs(
    ps: &PcaModel,
    pt: &PcaModel,
    source: &dyn RowSource,
    target: &dyn RowSource,
    a: &[f64],
    params: &SignSearchParams,
) -> Result<(Vec<f64>, SignSearch)> {
    let j = a.len();
    validate(params, pt.dim(), j)?;
    let greedy = j > params.exhaustive_max_j;
    let sample_s = reservoir(
        source,
        ps.dim(),
        params.max_rows,
        params.seed,
        0,
        Side::Source,
    )?;
    let sample_t = reservoir(
        target,
        pt.dim(),
        params.max_rows,
        params.seed,
        1,
        Side::Target,
    )?;
    let (n_s, n_t) = (sample_s.len() / ps.dim(), sample_t.len() / pt.dim());
    let (c_s, c_t) = (canonical_signs(ps, j), canonical_signs(pt, j));
    // w = a ∘ s̃ and t̃, row-major.
    let s = ps.standardize(&sample_s) * ps.basis(j);
    let t = pt.standardize(&sample_t) * pt.basis(j);
    let w: Vec<f64> = (0..n_s)
        .flat_map(|r| (0..j).map(move |i| (r, i)))
        .map(|(r, i)| a[i] * c_s[i] * s[(r, i)])
        .collect();
    let tc: Vec<f64> = (0..n_t)
        .flat_map(|r| (0..j).map(move |i| (r, i)))
        .map(|(r, i)| c_t[i] * t[(r, i)])
        .collect();

    let (criterion, mut objective, model_rows): (_, Box<dyn Objective>, _) =
        if params.target_outputs.is_empty() {
            (
                SignCriterion::EnergyDistance,
                Box::new(EnergyObjective::new(w, tc, j)),
                0,
            )
        } else {
            let m = ModelObjective::new(pt, &sample_t, &c_t, w, j, params)?;
            let rows = m.gp.rows();
            (SignCriterion::ModelConsistency, Box::new(m), rows)
        };

    let mut top = Top2::default();
    let (kind, start_score) = if greedy {
        // The skewness pattern in canonical coordinates: σ_skew ∘ c_s ∘ c_t.
        let skew_s = latent_skewness(ps, source, j, Side::Source)?;
        let skew_t = latent_skewness(pt, target, j, Side::Target)?;
        let skewness: Vec<f64> = (0..j)
            .map(|i| sign_of(skew_s[i] * skew_t[i]) * c_s[i] * c_t[i])
            .collect();
        let mut starts = vec![skewness, vec![1.0; j]];
        let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
        rng.set_stream(2);
        for _ in 0..params.random_starts {
            starts.push(
                (0..j)
                    .map(|_| if rng.random_bool(0.5) { -1.0 } else { 1.0 })
                    .collect(),
            );
        }
        let start = greedy_search(objective.as_mut(), &starts, &mut top);
        (SearchKind::Greedy, Some(start))
    } else {
        exhaustive_search(objective.as_mut(), j, &mut top);
        (SearchKind::Exhaustive, None)
    };

    let (Some(mut best), Some(mut second)) = (top.best, top.second) else {
        return Err(AlignError::Numerical {
            reason: "the sign search evaluated fewer than two patterns".into(),
        });
    };
    // Exact scores of the two reported patterns, not the incremental ones.
    best.0 = objective.exact(&best.1);
    second.0 = objective.exact(&second.1);
    if second.0 < best.0 {
        std::mem::swap(&mut best, &mut second);
    }
    if !(best.0.is_finite() && second.0.is_finite()) {
        return Err(AlignError::Numerical {
            reason: format!(
                "the sign search's scores are not finite ({} and {})",
                best.0, second.0
            ),
        });
    }
    let model_signs =
        |tau: &[f64]| -> Vec<f64> { (0..j).map(|i| c_s[i] * c_t[i] * tau[i]).collect() };
    let margin = (second.0 - best.0).max(0.0);
    let report = SignSearch {
        criterion,
        kind,
        score: best.0,
        runner_up_signs: model_signs(&second.1),
        runner_up_score: second.0,
        margin,
        relative_margin: if second.0 > 0.0 {
            margin / second.0
        } else {
            0.0
        },
        start_score,
        patterns_evaluated: top.evaluated,
        source_rows: n_s,
        target_rows: n_t,
        seed: params.seed,
        max_rows: params.max_rows,
        target_outputs: params.target_outputs.clone(),
        model_rows,
    };
    Ok((model_signs(&best.1), report))
}

fn validate(params: &SignSearchParams, target_cols: usize, j: usize) -> Result<()> {
    if !(2..=MAX_SEARCH_ROWS).contains(&params.max_rows) {
        return Err(AlignError::InvalidParameter {
            name: "sign_search.max_rows",
            reason: format!("must be in 2..={MAX_SEARCH_ROWS}, got {}", params.max_rows),
        });
    }
    if j >= 64 && j <= params.exhaustive_max_j {
        return Err(AlignError::InvalidParameter {
            name: "exhaustive_max_j",
            reason: format!("2^{j} patterns cannot be enumerated"),
        });
    }
    let outputs = &params.target_outputs;
    if let Some(&c) = outputs.iter().find(|&&c| c >= target_cols) {
        return Err(AlignError::InvalidParameter {
            name: "target_outputs",
            reason: format!("column {c} is not among the {target_cols} target columns"),
        });
    }
    for (k, c) in outputs.iter().enumerate() {
        if outputs[..k].contains(c) {
            return Err(AlignError::InvalidParameter {
                name: "target_outputs",
                reason: format!("column {c} is named twice"),
            });
        }
    }
    if !outputs.is_empty() && outputs.len() >= target_cols {
        return Err(AlignError::InvalidParameter {
            name: "target_outputs",
            reason: "every target column is an output: leave at least one as the target \
                     model's input"
                .into(),
        });
    }
    if !outputs.is_empty() && params.model_rows < 2 {
        return Err(AlignError::InvalidParameter {
            name: "model_rows",
            reason: format!("must be at least 2, got {}", params.model_rows),
        });
    }
    Ok(())
}

fn sign_of(x: f64) -> f64 {
    if x < 0.0 { -1.0 } else { 1.0 }
}

/// `c_i`: the sign of the largest-|loading| entry of eigenvector `i` (first on ties).
fn canonical_signs(p: &PcaModel, j: usize) -> Vec<f64> {
    let d = p.dim();
    (0..j)
        .map(|i| {
            let mut best = 0.0f64;
            for r in 0..d {
                let v = p.components.get(r, i);
                if v.abs() > best.abs() {
                    best = v;
                }
            }
            sign_of(best)
        })
        .collect()
}

/// A seeded uniform subsample of at most `k` rows in one pass (Algorithm R): row `i ≥ k`
/// replaces slot `u ~ U{0..=i}` if `u < k`. Row-major, `cols` columns.
fn reservoir(
    data: &dyn RowSource,
    cols: usize,
    k: usize,
    seed: u64,
    stream: u64,
    side: Side,
) -> Result<Vec<f64>> {
    let mut sample = Reservoir::new(k, cols, seed, stream);
    data.for_each_chunk(&mut |c| {
        let m = check_chunk(c, cols, side)?;
        sample.push(&c[..m * cols]);
        Ok(())
    })?;
    let seen = sample.seen();
    if seen < 2 {
        return Err(AlignError::TooFewRows {
            side,
            needed: 2,
            got: seen,
        });
    }
    Ok(sample.data)
}

/// A score over sign patterns `τ` (canonical coordinates) with a current pattern that single
/// flips move.
trait Objective {
    /// Makes `tau` the current pattern and returns its score.
    fn reset(&mut self, tau: &[f64]) -> f64;
    /// The score of the current pattern with sign `i` flipped (the current one unchanged).
    fn flipped(&self, i: usize) -> f64;
    /// Flips sign `i` of the current pattern and returns the new score.
    fn flip(&mut self, i: usize) -> f64;
    /// The score of `tau` computed from scratch (the reported scores).
    fn exact(&mut self, tau: &[f64]) -> f64 {
        self.reset(tau)
    }
}

/// The best and the second-best distinct pattern seen, and how many distinct patterns were
/// scored.
#[derive(Default)]
struct Top2 {
    best: Option<(f64, Vec<f64>)>,
    second: Option<(f64, Vec<f64>)>,
    /// Patterns scored, as bits (`τ_i = −1` ↦ bit `i`), so one reached twice counts once.
    seen: HashSet<Vec<u64>>,
    evaluated: u64,
}

impl Top2 {
    fn push(&mut self, tau: &[f64], score: f64) {
        let mut bits = vec![0u64; tau.len().div_ceil(64)];
        for (i, t) in tau.iter().enumerate() {
            if *t < 0.0 {
                bits[i / 64] |= 1 << (i % 64);
            }
        }
        if self.seen.insert(bits) {
            self.evaluated += 1;
        }
        let score = if score.is_nan() { f64::INFINITY } else { score };
        let better = |slot: &Option<(f64, Vec<f64>)>| slot.as_ref().is_none_or(|b| score < b.0);
        if self.best.as_ref().is_some_and(|b| b.1 == tau) {
            return;
        }
        if better(&self.best) {
            self.second = self.best.take();
            self.best = Some((score, tau.to_vec()));
        } else if self.second.as_ref().is_none_or(|b| b.1 != tau) && better(&self.second) {
            self.second = Some((score, tau.to_vec()));
        }
    }
}

/// Every pattern in Gray-code order from all `+1`: pattern `k` flips sign
/// `trailing_zeros(k)` of pattern `k − 1`.
fn exhaustive_search(obj: &mut dyn Objective, j: usize, top: &mut Top2) {
    let mut tau = vec![1.0; j];
    top.push(&tau, obj.reset(&tau));
    for k in 1..(1u64 << j) {
        let i = k.trailing_zeros() as usize;
        let score = obj.flip(i);
        tau[i] = -tau[i];
        top.push(&tau, score);
    }
}

/// Greedy single flips from each distinct start (every start is scored first); returns the
/// score of the start whose descent ended lowest.
fn greedy_search(obj: &mut dyn Objective, starts: &[Vec<f64>], top: &mut Top2) -> f64 {
    let distinct: Vec<&Vec<f64>> = starts
        .iter()
        .enumerate()
        .filter(|(k, st)| !starts[..*k].contains(st))
        .map(|(_, st)| st)
        .collect();
    let mut scored: Vec<(f64, &Vec<f64>)> = distinct
        .into_iter()
        .map(|st| {
            let score = obj.reset(st);
            top.push(st, score);
            (score, st)
        })
        .collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut best: Option<(f64, f64)> = None;
    for (start_score, start) in scored {
        let end = descend(obj, start, top);
        if best.is_none_or(|b| end < b.0) {
            best = Some((end, start_score));
        }
    }
    best.map_or(f64::INFINITY, |b| b.1)
}

/// From `start`, repeatedly takes the single flip that lowers the score most, until none
/// does; returns the final score (every flip scored is pushed to `top`).
fn descend(obj: &mut dyn Objective, start: &[f64], top: &mut Top2) -> f64 {
    let mut tau = start.to_vec();
    let mut current = obj.reset(&tau);
    let j = tau.len();
    // Each accepted flip lowers the score, so no pattern repeats; the bound is a guard.
    for _ in 0..(64 * j) {
        let mut step: Option<(f64, usize)> = None;
        for i in 0..j {
            let score = obj.flipped(i);
            tau[i] = -tau[i];
            top.push(&tau, score);
            tau[i] = -tau[i];
            if step.is_none_or(|s| score < s.0) {
                step = Some((score, i));
            }
        }
        match step {
            Some((score, i)) if score < current => {
                current = obj.flip(i);
                tau[i] = -tau[i];
            }
            _ => break,
        }
    }
    current
}

/// The energy criterion (module docs): `x_a = τ ∘ w_a` against `y_b`, with the squared
/// distances of the current pattern kept for single-flip updates.
struct EnergyObjective {
    j: usize,
    n_s: usize,
    n_t: usize,
    /// `n_s × J`, row-major: `a ∘ s̃`.
    w: Vec<f64>,
    /// `n_t × J`, row-major: `t̃`.
    y: Vec<f64>,
    /// `J × n_t`: column `i` of `y`, contiguous.
    y_cols: Vec<f64>,
    tau: Vec<f64>,
    /// `n_s × n_t` squared distances of the current pattern.
    d2: Vec<f64>,
    /// `E‖X − X'‖ + E‖Y − Y'‖`, the same for every pattern.
    within: f64,
}

/// Mean Euclidean distance between the rows of `a` and of `b` (`J` columns each), over all
/// pairs: the V-statistic `E‖A − B‖`.
pub fn mean_distance(a: &[f64], b: &[f64], j: usize) -> f64 {
    let (na, nb) = (a.len() / j, b.len() / j);
    let mut total = 0.0;
    for ra in a.chunks_exact(j) {
        let mut row = 0.0;
        for rb in b.chunks_exact(j) {
            let d2: f64 = ra.iter().zip(rb).map(|(x, y)| (x - y) * (x - y)).sum();
            row += d2.sqrt();
        }
        total += row;
    }
    total / (na * nb) as f64
}

/// The energy distance `2 E‖X − Y‖ − E‖X − X'‖ − E‖Y − Y'‖` of two row sets (V-statistics,
/// module docs), computed directly.
pub fn energy_distance(x: &[f64], y: &[f64], j: usize) -> f64 {
    2.0 * mean_distance(x, y, j) - mean_distance(x, x, j) - mean_distance(y, y, j)
}

impl EnergyObjective {
    fn new(w: Vec<f64>, y: Vec<f64>, j: usize) -> Self {
        let (n_s, n_t) = (w.len() / j, y.len() / j);
        let y_cols = (0..j)
            .flat_map(|i| (0..n_t).map(move |b| (i, b)))
            .map(|(i, b)| y[b * j + i])
            .collect();
        let within = mean_distance(&w, &w, j) + mean_distance(&y, &y, j);
        Self {
            j,
            n_s,
            n_t,
            w,
            y,
            y_cols,
            tau: vec![1.0; j],
            d2: vec![0.0; n_s * n_t],
            within,
        }
    }

    fn score_of(&self, cross_sum: f64) -> f64 {
        2.0 * cross_sum / (self.n_s * self.n_t) as f64 - self.within
    }

    /// Flips sign `i` in `D²` (`D²_ab += 4 x_ai y_bi`, clamped at 0) and returns
    /// `Σ_ab sqrt(D²_ab)` of the new pattern.
    fn flip_in_place(&mut self, i: usize) -> f64 {
        let (j, n_t) = (self.j, self.n_t);
        let y_col = &self.y_cols[i * n_t..(i + 1) * n_t];
        let (w, tau_i) = (&self.w, self.tau[i]);
        let half = self.n_s / 2;
        let (lo, hi) = self.d2.split_at_mut(half * n_t);
        let rows = |d2: &mut [f64], first: usize| -> f64 {
            d2.chunks_exact_mut(n_t)
                .enumerate()
                .map(|(a, row)| flip_row(row, y_col, 4.0 * tau_i * w[(first + a) * j + i]))
                .sum()
        };
        let (a, b) = in_halves(self.n_s * n_t, || rows(lo, 0), || rows(hi, half));
        self.tau[i] = -self.tau[i];
        a + b
    }
}

/// Runs the two halves of a row range on both cores when there are at least `work` ≥ 2¹⁵
/// pairs (else one after the other); callers add the two results in this order, so the sum
/// is the same either way.
fn in_halves<A, B>(work: usize, a: A, b: B) -> (f64, f64)
where
    A: FnOnce() -> f64,
    B: FnOnce() -> f64 + Send,
{
    if work >= 1 << 15 {
        crate::linalg::pool::join(a, b)
    } else {
        (a(), b())
    }
}

/// Lanes of the row sums below: eight fixed partial sums, so the compiler may vectorize the
/// square roots (any width gives the same sums) while the result stays bit for bit the same.
const LANES: usize = 8;

/// `Σ_b sqrt(max(d_b + coef · y_b, 0))`, writing the new `d_b` back.
#[inline]
fn flip_row(d: &mut [f64], y: &[f64], coef: f64) -> f64 {
    let mut acc = [0.0f64; LANES];
    let mut dc = d.chunks_exact_mut(LANES);
    let mut yc = y.chunks_exact(LANES);
    for (d8, y8) in (&mut dc).zip(&mut yc) {
        for k in 0..LANES {
            let v = (d8[k] + coef * y8[k]).max(0.0);
            d8[k] = v;
            acc[k] += v.sqrt();
        }
    }
    for (k, (v, yv)) in dc
        .into_remainder()
        .iter_mut()
        .zip(yc.remainder())
        .enumerate()
    {
        *v = (*v + coef * yv).max(0.0);
        acc[k] += v.sqrt();
    }
    acc.iter().sum()
}

/// [`flip_row`] without writing back.
#[inline]
fn flipped_row(d: &[f64], y: &[f64], coef: f64) -> f64 {
    let mut acc = [0.0f64; LANES];
    let (dc, yc) = (d.chunks_exact(LANES), y.chunks_exact(LANES));
    let (dr, yr) = (dc.remainder(), yc.remainder());
    for (d8, y8) in dc.zip(yc) {
        for k in 0..LANES {
            acc[k] += (d8[k] + coef * y8[k]).max(0.0).sqrt();
        }
    }
    for (k, (v, yv)) in dr.iter().zip(yr).enumerate() {
        acc[k] += (v + coef * yv).max(0.0).sqrt();
    }
    acc.iter().sum()
}

impl Objective for EnergyObjective {
    fn reset(&mut self, tau: &[f64]) -> f64 {
        self.tau.copy_from_slice(tau);
        let (j, n_t) = (self.j, self.n_t);
        let mut total = 0.0;
        for a in 0..self.n_s {
            let x: Vec<f64> = (0..j).map(|i| self.tau[i] * self.w[a * j + i]).collect();
            for b in 0..n_t {
                let yb = &self.y[b * j..(b + 1) * j];
                let d2: f64 = x.iter().zip(yb).map(|(p, q)| (p - q) * (p - q)).sum();
                self.d2[a * n_t + b] = d2;
                total += d2.sqrt();
            }
        }
        self.score_of(total)
    }

    fn flipped(&self, i: usize) -> f64 {
        let (j, n_t) = (self.j, self.n_t);
        let y_col = &self.y_cols[i * n_t..(i + 1) * n_t];
        let half = self.n_s / 2;
        let (lo, hi) = self.d2.split_at(half * n_t);
        let rows = |d2: &[f64], first: usize| -> f64 {
            d2.chunks_exact(n_t)
                .enumerate()
                .map(|(a, row)| {
                    flipped_row(row, y_col, 4.0 * self.tau[i] * self.w[(first + a) * j + i])
                })
                .sum()
        };
        let (a, b) = in_halves(self.n_s * n_t, || rows(lo, 0), || rows(hi, half));
        self.score_of(a + b)
    }

    fn flip(&mut self, i: usize) -> f64 {
        let total = self.flip_in_place(i);
        self.score_of(total)
    }

    fn exact(&mut self, tau: &[f64]) -> f64 {
        let j = self.j;
        let x: Vec<f64> = self
            .w
            .chunks_exact(j)
            .flat_map(|r| r.iter().zip(tau).map(|(w, t)| w * t).collect::<Vec<_>>())
            .collect();
        2.0 * mean_distance(&x, &self.y, j) - self.within
    }
}

/// The model criterion (module docs): transferred rows against a GP of the target's rows.
struct ModelObjective {
    gp: ExactGp,
    /// `n_s × J`: `a ∘ s̃`.
    w: Vec<f64>,
    j: usize,
    /// `D_t × J`, row-major: the canonical target basis `V_{t,J} diag(c_t)`.
    basis: Vec<f64>,
    d: usize,
    mean: Vec<f64>,
    scale: Vec<f64>,
    inputs: Vec<usize>,
    outputs: Vec<usize>,
    tau: Vec<f64>,
    /// `n_s × D_t`: the current pattern's transferred rows, target standardized units.
    z: Vec<f64>,
}

impl ModelObjective {
    fn new(
        pt: &PcaModel,
        sample_t: &[f64],
        c_t: &[f64],
        w: Vec<f64>,
        j: usize,
        params: &SignSearchParams,
    ) -> Result<Self> {
        let d = pt.dim();
        let outputs = params.target_outputs.clone();
        let inputs: Vec<usize> = (0..d).filter(|c| !outputs.contains(c)).collect();
        let n_t = sample_t.len() / d;
        let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
        rng.set_stream(3);
        let rows: Vec<usize> = if n_t > params.model_rows {
            let mut idx = rand::seq::index::sample(&mut rng, n_t, params.model_rows).into_vec();
            idx.sort_unstable();
            idx
        } else {
            (0..n_t).collect()
        };
        let pick = |cols: &[usize]| -> Vec<f64> {
            rows.iter()
                .flat_map(|&r| cols.iter().map(move |&c| sample_t[r * d + c]))
                .collect()
        };
        let (x, y) = (pick(&inputs), pick(&outputs));
        let gp = fit_target_model(&x, inputs.len(), &y, outputs.len(), params)?;
        let basis = (0..d)
            .flat_map(|r| (0..j).map(move |i| (r, i)))
            .map(|(r, i)| pt.components.get(r, i) * c_t[i])
            .collect();
        Ok(Self {
            gp,
            w,
            j,
            basis,
            d,
            mean: pt.mean.clone(),
            scale: pt.scale.clone(),
            inputs,
            outputs,
            tau: vec![1.0; j],
            z: Vec::new(),
        })
    }

    /// Mean squared residual of transferred rows `z` (module docs).
    fn score(&self, z: &[f64]) -> f64 {
        let d = self.d;
        let x: Vec<f64> = z
            .chunks_exact(d)
            .flat_map(|row| {
                self.inputs
                    .iter()
                    .map(move |&c| self.mean[c] + self.scale[c] * row[c])
            })
            .collect();
        let Ok(pred) = self.gp.predict_mean(&x) else {
            return f64::INFINITY;
        };
        let m = self.outputs.len();
        let mut sse = 0.0;
        for (row, p) in z.chunks_exact(d).zip(pred.chunks_exact(m)) {
            for (k, &c) in self.outputs.iter().enumerate() {
                let e = row[c] - (p[k] - self.mean[c]) / self.scale[c];
                sse += e * e;
            }
        }
        sse / (pred.len().max(1)) as f64
    }

    /// `z ± 2 τ_i w_ai v_i` for a flip of sign `i` (in place).
    fn apply_flip(&self, z: &mut [f64], i: usize) {
        let (d, j) = (self.d, self.j);
        for (a, row) in z.chunks_exact_mut(d).enumerate() {
            let coef = -2.0 * self.tau[i] * self.w[a * j + i];
            for (r, v) in row.iter_mut().enumerate() {
                *v += coef * self.basis[r * j + i];
            }
        }
    }
}

impl Objective for ModelObjective {
    fn reset(&mut self, tau: &[f64]) -> f64 {
        self.tau.copy_from_slice(tau);
        let (d, j) = (self.d, self.j);
        let n = self.w.len() / j;
        let mut z = vec![0.0; n * d];
        for a in 0..n {
            for r in 0..d {
                z[a * d + r] = (0..j)
                    .map(|i| self.basis[r * j + i] * tau[i] * self.w[a * j + i])
                    .sum();
            }
        }
        self.z = z;
        self.score(&self.z)
    }

    fn flipped(&self, i: usize) -> f64 {
        let mut z = self.z.clone();
        self.apply_flip(&mut z, i);
        self.score(&z)
    }

    fn flip(&mut self, i: usize) -> f64 {
        let mut z = std::mem::take(&mut self.z);
        self.apply_flip(&mut z, i);
        self.z = z;
        self.tau[i] = -self.tau[i];
        self.score(&self.z)
    }
}

/// The target model: hyperparameters by marginal likelihood, then the exact GP.
fn fit_target_model(
    x: &[f64],
    n_in: usize,
    y: &[f64],
    n_out: usize,
    params: &SignSearchParams,
) -> Result<ExactGp> {
    let gp_error = |e: GpError| match e {
        GpError::NotPositiveDefinite { .. } => AlignError::Numerical {
            reason: format!("the target model of target_outputs: {e}"),
        },
        GpError::Cancelled => AlignError::Cancelled,
        other => AlignError::InvalidParameter {
            name: "target_outputs",
            reason: format!("the target model of these outputs cannot be fitted: {other}"),
        },
    };
    let data = Dataset::new(x, n_in, y, n_out).map_err(gp_error)?;
    let settings = HyperFitSettings {
        restarts: params.model_restarts.max(1),
        max_rows: params.model_rows,
        seed: params.seed,
        ..HyperFitSettings::default()
    };
    let hyper = fit_hyperparameters(&settings, &data).map_err(gp_error)?;
    let mut gp_params = ExactGpParams::new(hyper.params);
    gp_params.max_rows = params.model_rows.max(data.rows());
    gp_params.fit(&data).map_err(gp_error)
}
