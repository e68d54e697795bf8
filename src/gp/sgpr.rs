//! The variational sparse GP of Titsias (2009), also called SGPR or VFE: M inducing inputs Z,
//! their kernel hyperparameters and the noise fitted to **every** training row through the
//! collapsed evidence lower bound, streamed over the rows in chunks.
//!
//! With standardized rows X (n × D), Y (n × P), the SE-ARD kernel k (shared by the P
//! outputs), K = K_ZZ + δI (δ = `jitter`·σ_f²), K_nm = k(X, Z), Q_nn = K_nm K⁻¹ K_mn and the
//! noise s = σ_n², the bound on Σ_j log p(y_j) is
//!
//! F = Σ_j log N(y_j | 0, Q_nn + sI) − P/(2s) · tr(K_nn − Q_nn).
//!
//! It needs only the sums A = K_mn K_nm (M × M), b = K_mn Y (M × P), yy = Σ y² and n, which
//! one pass over the rows accumulates (O(n·M²) time, O(M²) memory whatever n). With
//! L Lᵀ = K, Φ = L⁻¹AL⁻ᵀ, B = I + Φ/s, u = L⁻¹b and v = B⁻¹u:
//!
//! F = −(nP/2) ln 2π − (P/2)(n ln s + ln|B|) − yy/(2s) + Σ u∘v/(2s²) − P(nσ_f² − tr Φ)/(2s).
//!
//! **Gradient.** With C = K + A/s (so ln|C| − ln|K| = ln|B| and bᵀC⁻¹b = uᵀv), F is
//! −(P/2)(n ln s + ln|C| − ln|K|) − yy/(2s) + tr(bᵀC⁻¹b)/(2s²) − P(t − tr(K⁻¹A))/(2s) + c
//! with t = tr K_nn = nσ_f². Its adjoints (dF = tr(K̄ dK) + tr(Ā dA) + tr(b̄ᵀ db) + s̄ ds +
//! t̄ dt), in whitened form with L⁻¹ (C⁻¹ = L⁻ᵀB⁻¹L⁻¹, C⁻¹b = L⁻ᵀv, K⁻¹AK⁻¹ = L⁻ᵀΦL⁻¹):
//!
//! * K̄ = L⁻ᵀ[−(P/2)B⁻¹ − vvᵀ/(2s²) + (P/2)I − (P/(2s))Φ]L⁻¹,
//! * Ā = L⁻ᵀ[(−(P/2)B⁻¹ − vvᵀ/(2s²))/s + (P/(2s))I]L⁻¹,
//! * b̄ = L⁻ᵀv/s², t̄ = −P/(2s),
//! * s̄ = −Pn/(2s) + yy/(2s²) − uᵀv/s³ + P(t − tr Φ)/(2s²) + ((P/2)tr(B⁻¹Φ) + tr(vᵀΦv)/(2s²))/s².
//!
//! A and b depend on K_mn, so a second pass over the rows turns Ā, b̄ into the gradient:
//! G = 2ĀK_mn + b̄Yᵀ (M × c per chunk), H = G ∘ K_mn, and for the SE kernel
//! ∂k/∂ln σ_f² = k, ∂k/∂ln ℓ_d = k(z_d − x_d)²/ℓ_d², ∂k(z, x)/∂z_d = −k(z_d − x_d)/ℓ_d², so
//! every entry is a sum over H, its row sums r = H1 and HX (O(n·M·D)). K̄ ∘ K gives the
//! K_ZZ part the same way (each pair counted twice). The chain rule to log parameters
//! multiplies by the parameter.
//!
//! **Exactness.** With Z = X and δ = 0, Q_nn = K_nn, the trace term vanishes and F is the
//! exact log marginal likelihood; the posterior below then is the exact GP's (tested).
//!
//! **Posterior.** q(f_Z) = N(m, S) with m = K C⁻¹b/s and S = K C⁻¹K; whitened (f_Z = L w):
//! β = L⁻¹m = v/s and Σ̃ = L⁻¹SL⁻ᵀ = B⁻¹. That is exactly the sparse online GP's state
//! ([`Sogp`]: mean wᵀβ, variance k** − ‖w‖² + wᵀΣ̃w with w = L⁻¹k), so the fitted model is a
//! [`Sogp`] with the inducing inputs as basis vectors: it predicts, exports and learns online
//! like any other.
//!
//! **The fit.** Inducing inputs start from a seeded k-means on a reservoir sample of the rows
//! (k-means++ seeding, then Lloyd steps; a cluster left empty keeps its centre), the kernel
//! from a quick exact fit on at most 500 of those rows (or from the given hyperparameters).
//! Then L-BFGS (the same projected L-BFGS as [`crate::gp::hyper`]) maximizes F/(nP) over
//! (ln ℓ, ln σ_f², ln σ_n²) inside the hyperparameter box and, unless turned off, over Z.
//!
//! **Determinism.** The rows are cut into chunks of `chunk_rows`; chunk i goes to lane
//! i mod 4, each lane sums its chunks in order, and the four lanes are added in order. Up to
//! four threads run the lanes, so the result does not depend on the number of cores.

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::BlockStructure;
use faer::linalg::solvers::DenseSolveCore;
use faer::{Accum, Mat, Par, Side};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::gp::error::{GpError, check_finite};
use crate::gp::hyper::{
    HyperBounds, HyperFitSettings, Objective, Stop, at_bounds, fit_hyperparameters, lbfgs,
};
use crate::gp::kernel::{Dataset, SeArdParams, exp_scaled_in_place};
use crate::gp::scale::{Moments, Standardizer};
use crate::gp::sogp::{Sogp, SogpParams, SogpSettings};
use crate::work::Work;

/// Lanes the row chunks are summed in (see the module docs).
const LANES: usize = 4;

/// Rows of training data, read one chunk at a time, in any order and from several threads.
/// A source must return the same rows for the same chunk every time.
pub trait RowChunks: Sync {
    /// Inputs per row.
    fn n_in(&self) -> usize;
    /// Outputs per row.
    fn n_out(&self) -> usize;
    /// Number of chunks.
    fn chunks(&self) -> usize;
    /// Writes chunk `i`'s raw rows into `x` (rows × n_in) and `y` (rows × n_out), row-major,
    /// replacing what they held.
    fn read(&self, i: usize, x: &mut Vec<f64>, y: &mut Vec<f64>) -> Result<(), GpError>;
}

/// A [`Dataset`] in memory, as chunks of `rows` rows.
pub struct DatasetChunks<'a> {
    data: &'a Dataset<'a>,
    rows: usize,
}

impl<'a> DatasetChunks<'a> {
    /// Chunks of `rows` rows (at least 1).
    pub fn new(data: &'a Dataset<'a>, rows: usize) -> Self {
        Self {
            data,
            rows: rows.max(1),
        }
    }
}

impl RowChunks for DatasetChunks<'_> {
    fn n_in(&self) -> usize {
        self.data.n_in
    }
    fn n_out(&self) -> usize {
        self.data.n_out
    }
    fn chunks(&self) -> usize {
        self.data.rows.div_ceil(self.rows)
    }
    fn read(&self, i: usize, x: &mut Vec<f64>, y: &mut Vec<f64>) -> Result<(), GpError> {
        let (lo, hi) = (i * self.rows, ((i + 1) * self.rows).min(self.data.rows));
        let (d, p) = (self.data.n_in, self.data.n_out);
        x.clear();
        y.clear();
        x.extend_from_slice(&self.data.x[lo * d..hi * d]);
        y.extend_from_slice(&self.data.y[lo * p..hi * p]);
        Ok(())
    }
}

/// Settings of [`fit_sgpr`].
#[derive(Debug, Clone, PartialEq)]
pub struct SgprSettings {
    /// Inducing inputs M (≥ 1); fewer when the data have fewer distinct rows.
    pub inducing: usize,
    /// L-BFGS iterations on every row at most (0 with `sample_iter` 0: no optimization, the
    /// starting point is the model).
    pub max_iter: usize,
    /// L-BFGS iterations at most on the reservoir sample first, when there are more than
    /// twice `sample_rows` rows (0: no sample stage).
    pub sample_iter: usize,
    /// Seeds the reservoir sample, k-means and the starting fit.
    pub seed: u64,
    /// The box of the fitted hyperparameters.
    pub bounds: HyperBounds,
    /// Fixed hyperparameters (then only Z is optimized, if `optimize_inducing`); `None`: fitted.
    pub kernel: Option<SeArdParams>,
    /// Whether the inducing inputs are optimized (else they stay at the k-means centres).
    pub optimize_inducing: bool,
    /// Rows per chunk of a pass.
    pub chunk_rows: usize,
    /// Diagonal jitter of K_ZZ relative to σ_f² (≥ 0).
    pub jitter: f64,
    /// Stop when the projected gradient of F/(nP) is below this (∞-norm).
    pub grad_tol: f64,
    /// Stop when a step decreases −F/(nP) by less than this, relatively.
    pub ftol: f64,
    /// Rows of the reservoir sample (at least M) that k-means, the starting fit and the
    /// sample stage run on.
    pub sample_rows: usize,
    /// Threads at most (1..=4; results do not depend on it).
    pub threads: usize,
}

impl Default for SgprSettings {
    fn default() -> Self {
        Self {
            inducing: 500,
            max_iter: 40,
            sample_iter: 200,
            seed: 0,
            bounds: HyperBounds::default(),
            kernel: None,
            optimize_inducing: true,
            chunk_rows: 2048,
            jitter: 1e-6,
            grad_tol: 1e-6,
            ftol: 1e-9,
            sample_rows: 10_000,
            threads: std::thread::available_parallelism().map_or(1, |n| n.get().min(LANES)),
        }
    }
}

/// What [`fit_sgpr`] produced and how the fit ended.
#[derive(Debug, Clone)]
pub struct SgprFit {
    /// The model (inducing inputs as basis vectors).
    pub model: Sogp,
    /// The bound F at the end (summed over outputs, standardized units).
    pub bound: f64,
    /// The bound at the start.
    pub start_bound: f64,
    /// The starting hyperparameters.
    pub start: SeArdParams,
    /// L-BFGS iterations and bound evaluations on every row.
    pub iterations: usize,
    pub evaluations: usize,
    /// Rows of the sample stage (0: none), and its iterations and evaluations.
    pub sample_rows: usize,
    pub sample_iterations: usize,
    pub sample_evaluations: usize,
    /// Why the fit on every row stopped.
    pub stop: Stop,
    /// Inducing inputs used.
    pub inducing: usize,
    /// Rows the bound summed over.
    pub rows: usize,
    /// The fitted hyperparameters that ended at a bound of the box ([`at_bounds`]); empty with
    /// fixed hyperparameters.
    pub at_bounds: Vec<String>,
}

/// Fits a variational sparse GP to every row of `source` (see the module docs).
pub fn fit_sgpr(
    settings: &SgprSettings,
    source: &dyn RowChunks,
    work: &Work,
) -> Result<SgprFit, GpError> {
    let (d, p) = (source.n_in(), source.n_out());
    validate(settings, d)?;
    work.report(0.0, "reading the rows: standardization and a sample");
    let first = first_pass(settings, source, work)?;
    let n = first.rows;
    let sample_n = first.sample_x.len() / d;
    // The starting kernel: given, or a quick exact fit on part of the sample.
    let start = match &settings.kernel {
        Some(k) => k.clone(),
        None => {
            work.report(0.02, "a starting kernel from an exact fit on a sample");
            let rows = sample_n.min(500);
            let mut rng = ChaCha8Rng::seed_from_u64(settings.seed ^ 0x0073_7461_7274);
            let mut pick = rand::seq::index::sample(&mut rng, sample_n, rows).into_vec();
            pick.sort_unstable();
            let sx: Vec<f64> = pick
                .iter()
                .flat_map(|&r| first.sample_x[r * d..(r + 1) * d].iter().copied())
                .collect();
            let sy: Vec<f64> = pick
                .iter()
                .flat_map(|&r| first.sample_y[r * p..(r + 1) * p].iter().copied())
                .collect();
            let data = Dataset::new(&sx, d, &sy, p)?;
            let fit = fit_hyperparameters(
                &HyperFitSettings {
                    restarts: 1,
                    max_rows: rows,
                    seed: settings.seed,
                    bounds: settings.bounds,
                    screen_rows: 0,
                    ..HyperFitSettings::default()
                },
                &data,
            )?;
            fit.params
        }
    };
    work.report(0.05, "k-means for the inducing inputs");
    let zs: Vec<f64> = first
        .sample_x
        .chunks_exact(d)
        .flat_map(|r| {
            let mut o = vec![0.0; d];
            first.x_scaler.apply_into(r, &mut o);
            o
        })
        .collect();
    let z0 = kmeans(&zs, d, settings.inducing, settings.seed, 8);
    let m = z0.len() / d;
    let fit_hyper = settings.kernel.is_none();
    let fixed = (
        settings.kernel.clone(),
        (!settings.optimize_inducing).then(|| z0.clone()),
    );
    let scalers = (&first.x_scaler, &first.y_scaler);
    let mut theta = Vec::new();
    if fit_hyper {
        theta.extend(start.to_log());
    }
    if settings.optimize_inducing {
        theta.extend_from_slice(&z0);
    }
    let staged = n > 2 * sample_n && settings.sample_iter > 0 && !theta.is_empty();
    let full_work = if staged {
        work.part(0.5, 1.0)
    } else {
        work.part(0.06, 1.0)
    };
    let mut bound = Bound::new(
        settings,
        source,
        scalers,
        (n, first.yy),
        m,
        fixed.clone(),
        &full_work,
    );
    let (lo, hi) = bound.box_of(theta.len());
    for ((t, l), h) in theta.iter_mut().zip(&lo).zip(&hi) {
        *t = t.clamp(*l, *h);
    }
    let not_pd = GpError::NotPositiveDefinite {
        max_jitter: settings.jitter,
    };
    let start_f = bound.value(&theta);
    if let Some(e) = bound.failure() {
        return Err(e);
    }
    let start_f = start_f.ok_or(not_pd.clone())?;
    // The sample stage: the same bound on the reservoir sample's rows, whose L-BFGS state
    // (f is per row and output) the stage on every row continues.
    let (mut hist, mut sample_iterations, mut sample_evaluations) = (Vec::new(), 0, 0);
    if staged {
        let sample = Dataset::new(&first.sample_x, d, &first.sample_y, p)?;
        let src = DatasetChunks::new(&sample, settings.chunk_rows);
        let yy = sum_of_squares(&first.sample_y, &first.y_scaler);
        let stage_work = work.part(0.06, 0.5);
        let mut on_sample = Bound::new(
            settings,
            &src,
            scalers,
            (sample_n, yy),
            m,
            fixed,
            &stage_work,
        );
        on_sample.expected_evaluations = settings.sample_iter * 6 / 5;
        let r = lbfgs(
            &mut on_sample,
            theta.clone(),
            (&lo, &hi),
            settings.sample_iter,
            settings.grad_tol,
            settings.ftol,
            Vec::new(),
        );
        if let Some(e) = on_sample.failure() {
            return Err(e);
        }
        sample_evaluations = on_sample.evaluations;
        if let Some(r) = r {
            theta = r.x;
            hist = r.hist;
            sample_iterations = r.iterations;
        }
    }
    let result = if theta.is_empty() || settings.max_iter == 0 {
        None
    } else {
        lbfgs(
            &mut bound,
            theta.clone(),
            (&lo, &hi),
            settings.max_iter,
            settings.grad_tol,
            settings.ftol,
            hist,
        )
    };
    if let Some(e) = bound.failure() {
        return Err(e);
    }
    let (theta, iterations, stop) = match result {
        Some(r) => (r.x, r.iterations, r.stop),
        None => (theta, 0, Stop::MaxIterations),
    };
    // The state at the optimum (the last evaluation may have been a rejected trial point).
    if bound.last.as_ref().is_none_or(|e| e.theta != theta) {
        bound.value(&theta);
        if let Some(e) = bound.failure() {
            return Err(e);
        }
    }
    let eval = match bound.last.take() {
        Some(e) if e.theta == theta => e,
        _ => return Err(not_pd),
    };
    let (kernel, z) = bound.split(&theta);
    let model = posterior(settings, &kernel, z, &eval, &first, n)?;
    let at_bounds = if fit_hyper {
        at_bounds(&kernel, &settings.bounds)
    } else {
        Vec::new()
    };
    Ok(SgprFit {
        model,
        bound: eval.f,
        start_bound: -start_f * (n * p) as f64,
        start,
        iterations,
        evaluations: bound.evaluations,
        sample_rows: if staged { sample_n } else { 0 },
        sample_iterations,
        sample_evaluations,
        stop,
        inducing: m,
        rows: n,
        at_bounds,
    })
}

/// Σ of the squared standardized outputs of the row-major `y`.
fn sum_of_squares(y: &[f64], scaler: &Standardizer) -> f64 {
    let p = scaler.width();
    let mut out = vec![0.0; p];
    let mut total = 0.0;
    for row in y.chunks_exact(p) {
        scaler.apply_into(row, &mut out);
        total += out.iter().map(|v| v * v).sum::<f64>();
    }
    total
}

fn validate(s: &SgprSettings, d: usize) -> Result<(), GpError> {
    let bad = |name: &'static str, reason: String| Err(GpError::InvalidParameter { name, reason });
    if s.inducing == 0 {
        return bad("inducing", "must be at least 1 inducing input".into());
    }
    if s.chunk_rows == 0 {
        return bad("chunk_rows", "must be at least 1".into());
    }
    if !(s.jitter.is_finite() && (0.0..=1e-2).contains(&s.jitter)) {
        return bad("jitter", format!("must be in [0, 1e-2], got {}", s.jitter));
    }
    if !(s.grad_tol.is_finite() && s.grad_tol >= 0.0 && s.ftol.is_finite() && s.ftol >= 0.0) {
        return bad("grad_tol", "tolerances must be finite and ≥ 0".into());
    }
    if s.threads == 0 {
        return bad("threads", "must be at least 1".into());
    }
    if let Some(k) = &s.kernel {
        k.validate(d)?;
    }
    if d == 0 {
        return Err(GpError::DimensionMismatch {
            what: "inputs",
            expected: 1,
            got: 0,
        });
    }
    Ok(())
}

/// What the first pass over the rows finds.
struct FirstPass {
    rows: usize,
    x_scaler: Standardizer,
    y_scaler: Standardizer,
    /// Σ of squared standardized outputs.
    yy: f64,
    /// A seeded reservoir sample of raw rows (Algorithm R), in reservoir order.
    sample_x: Vec<f64>,
    sample_y: Vec<f64>,
}

/// Welford's moments row by row in stored order (the same standardizers as
/// [`Standardizer::fit_named`] on all rows at once), a reservoir sample, and Σy² (from the
/// moments: Σ_i ((y_i − μ)/σ)² = M2/σ² per column).
fn first_pass(
    settings: &SgprSettings,
    source: &dyn RowChunks,
    work: &Work,
) -> Result<FirstPass, GpError> {
    let (d, p) = (source.n_in(), source.n_out());
    let cap = settings.sample_rows.max(settings.inducing);
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed ^ 0x5167_7072);
    let (mut mx, mut my) = (Moments::new(d), Moments::new(p));
    let (mut sx, mut sy) = (Vec::new(), Vec::new());
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for c in 0..source.chunks() {
        if work.is_cancelled() {
            return Err(GpError::Cancelled);
        }
        source.read(c, &mut x, &mut y)?;
        check_finite("inputs", &x)?;
        check_finite("outputs", &y)?;
        let rows = x.len() / d;
        if x.len() != rows * d || y.len() != rows * p {
            return Err(GpError::DimensionMismatch {
                what: "output rows",
                expected: rows,
                got: y.len() / p.max(1),
            });
        }
        for r in 0..rows {
            let (xr, yr) = (&x[r * d..(r + 1) * d], &y[r * p..(r + 1) * p]);
            mx.push(xr);
            my.push(yr);
            let n = mx.rows();
            if n <= cap {
                sx.extend_from_slice(xr);
                sy.extend_from_slice(yr);
            } else {
                let j = rng.random_range(0..n);
                if j < cap {
                    sx[j * d..(j + 1) * d].copy_from_slice(xr);
                    sy[j * p..(j + 1) * p].copy_from_slice(yr);
                }
            }
        }
    }
    let x_scaler = mx.standardizer("inputs")?;
    let y_scaler = my.standardizer("outputs")?;
    let yy = my.sum_of_squares_under(&y_scaler);
    Ok(FirstPass {
        rows: mx.rows(),
        x_scaler,
        y_scaler,
        yy,
        sample_x: sx,
        sample_y: sy,
    })
}

/// At most `k` centres of the rows of `z` (n × d): k-means++ seeding from a ChaCha8 generator
/// seeded with `seed`, then `iterations` Lloyd steps (a cluster left empty keeps its centre).
/// Seeding stops early when every row coincides with a centre, so the centres are distinct.
pub(crate) fn kmeans(z: &[f64], d: usize, k: usize, seed: u64, iterations: usize) -> Vec<f64> {
    let n = z.len() / d;
    if n == 0 {
        return Vec::new();
    }
    let row = |i: usize| &z[i * d..(i + 1) * d];
    let sq = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6b6d_6561_6e73);
    let mut centres: Vec<f64> = row(rng.random_range(0..n)).to_vec();
    let mut nearest: Vec<f64> = (0..n).map(|i| sq(row(i), &centres[..d])).collect();
    while centres.len() / d < k {
        let total: f64 = nearest.iter().sum();
        if total.is_nan() || total <= 0.0 {
            break;
        }
        let mut target = rng.random_range(0.0..total);
        let mut pick = n - 1;
        for (i, w) in nearest.iter().enumerate() {
            if target < *w {
                pick = i;
                break;
            }
            target -= w;
        }
        if nearest[pick] <= 0.0 {
            // Rounding landed on a covered row: take the farthest one instead.
            pick = (0..n)
                .max_by(|a, b| nearest[*a].total_cmp(&nearest[*b]))
                .unwrap_or(0);
        }
        let c = row(pick).to_vec();
        for (i, w) in nearest.iter_mut().enumerate() {
            *w = w.min(sq(row(i), &c));
        }
        centres.extend_from_slice(&c);
    }
    let kk = centres.len() / d;
    let mut assign = vec![0usize; n];
    for _ in 0..iterations {
        for (i, a) in assign.iter_mut().enumerate() {
            let r = row(i);
            let mut best = (f64::INFINITY, 0);
            for c in 0..kk {
                let dist = sq(r, &centres[c * d..(c + 1) * d]);
                if dist < best.0 {
                    best = (dist, c);
                }
            }
            *a = best.1;
        }
        let mut sums = vec![0.0; kk * d];
        let mut counts = vec![0usize; kk];
        for (i, a) in assign.iter().enumerate() {
            counts[*a] += 1;
            for (s, v) in sums[a * d..(a + 1) * d].iter_mut().zip(row(i)) {
                *s += v;
            }
        }
        for c in 0..kk {
            if counts[c] > 0 {
                for t in 0..d {
                    centres[c * d + t] = sums[c * d + t] / counts[c] as f64;
                }
            }
        }
    }
    // Lloyd steps can merge two centres onto one point; keep the first of each.
    let mut distinct: Vec<f64> = Vec::with_capacity(centres.len());
    for c in centres.chunks_exact(d) {
        if distinct.chunks_exact(d).all(|e| sq(e, c) > 0.0) {
            distinct.extend_from_slice(c);
        }
    }
    distinct
}

/// The bound at one θ, with what the gradient needs.
struct Eval {
    theta: Vec<f64>,
    kernel: SeArdParams,
    /// Z (M × D, column-major) in standardized units.
    z: Mat<f64>,
    /// K = K_ZZ + δI and its Cholesky factor L, L⁻¹.
    k: Mat<f64>,
    l: Mat<f64>,
    linv: Mat<f64>,
    phi: Mat<f64>,
    binv: Mat<f64>,
    /// u = L⁻¹b, v = B⁻¹u (M × P).
    u: Mat<f64>,
    v: Mat<f64>,
    /// F (summed over outputs).
    f: f64,
}

/// The bound as an L-BFGS objective: f(θ) = −F/(nP).
struct Bound<'a> {
    settings: &'a SgprSettings,
    source: &'a dyn RowChunks,
    x_scaler: &'a Standardizer,
    y_scaler: &'a Standardizer,
    d: usize,
    p: usize,
    m: usize,
    n: usize,
    yy: f64,
    /// The given kernel, when the hyperparameters are not fitted.
    fixed: Option<SeArdParams>,
    /// Z, when it is not optimized (row-major).
    z_fixed: Option<Vec<f64>>,
    work: &'a Work,
    evaluations: usize,
    /// For the progress fraction: about 1.2 evaluations per iteration.
    expected_evaluations: usize,
    last: Option<Eval>,
    /// The first error of a pass (a source that failed, a cancelled fit).
    error: Option<GpError>,
}

/// What a pass does with one chunk: add its standardized rows (X, Y) to a lane's sums.
type ChunkStep<'a, T> = dyn Fn(&mut T, &Mat<f64>, &Mat<f64>) + Sync + 'a;

/// Per-lane sums of the value pass.
struct ValueSums {
    a: Mat<f64>,
    b: Mat<f64>,
}

/// Per-lane sums of the gradient pass.
struct GradSums {
    /// Row sums of H (M).
    r: Vec<f64>,
    /// H X (M × D).
    hx: Mat<f64>,
    /// Σ_i x_id² Σ_m H_mi (D).
    sx2: Vec<f64>,
    /// Σ H.
    total: f64,
}

impl<'a> Bound<'a> {
    fn new(
        settings: &'a SgprSettings,
        source: &'a dyn RowChunks,
        (x_scaler, y_scaler): (&'a Standardizer, &'a Standardizer),
        (n, yy): (usize, f64),
        m: usize,
        (fixed, z_fixed): (Option<SeArdParams>, Option<Vec<f64>>),
        work: &'a Work,
    ) -> Self {
        Self {
            settings,
            source,
            x_scaler,
            y_scaler,
            d: source.n_in(),
            p: source.n_out(),
            m,
            n,
            yy,
            fixed,
            z_fixed,
            work,
            evaluations: 0,
            expected_evaluations: (settings.max_iter * 6 / 5).max(1),
            last: None,
            error: None,
        }
    }

    /// The box of θ: the hyperparameter box in logs, then ±1e3 (standardized units) for Z.
    fn box_of(&self, len: usize) -> (Vec<f64>, Vec<f64>) {
        let b = self.settings.bounds;
        let (mut lo, mut hi) = (Vec::with_capacity(len), Vec::with_capacity(len));
        if self.fixed.is_none() {
            lo.extend(std::iter::repeat_n(b.length_scale.0.ln(), self.d));
            hi.extend(std::iter::repeat_n(b.length_scale.1.ln(), self.d));
            lo.extend([b.signal_var.0.ln(), b.noise_var.0.ln()]);
            hi.extend([b.signal_var.1.ln(), b.noise_var.1.ln()]);
        }
        while lo.len() < len {
            lo.push(-1e3);
            hi.push(1e3);
        }
        (lo, hi)
    }

    /// The kernel and Z (row-major) of θ.
    fn split(&self, theta: &[f64]) -> (SeArdParams, Vec<f64>) {
        let (kernel, rest) = match &self.fixed {
            Some(k) => (k.clone(), theta),
            None => (
                SeArdParams::from_log(&theta[..self.d + 2]),
                &theta[self.d + 2..],
            ),
        };
        let z = match &self.z_fixed {
            Some(z) => z.clone(),
            None => rest.to_vec(),
        };
        (kernel, z)
    }

    /// Runs `step` over every chunk (standardized rows) in [`LANES`] lanes and adds the lanes
    /// up in order.
    fn pass<T: Send>(
        &self,
        init: &(dyn Fn() -> T + Sync),
        step: &ChunkStep<'_, T>,
        merge: &dyn Fn(&mut T, T),
    ) -> Result<T, GpError> {
        let chunks = self.source.chunks();
        let threads = self.settings.threads.clamp(1, LANES);
        let lane = |l: usize| -> Result<T, GpError> {
            let mut acc = init();
            let (mut x, mut y) = (Vec::new(), Vec::new());
            let (d, p) = (self.d, self.p);
            let (mut zx, mut zy) = (vec![0.0; d], vec![0.0; p]);
            for c in (l..chunks).step_by(LANES) {
                if self.work.is_cancelled() {
                    return Err(GpError::Cancelled);
                }
                self.source.read(c, &mut x, &mut y)?;
                let rows = x.len() / d;
                let mut xs = Mat::<f64>::zeros(rows, d);
                let mut ys = Mat::<f64>::zeros(rows, p);
                for r in 0..rows {
                    self.x_scaler.apply_into(&x[r * d..(r + 1) * d], &mut zx);
                    self.y_scaler.apply_into(&y[r * p..(r + 1) * p], &mut zy);
                    for t in 0..d {
                        xs[(r, t)] = zx[t];
                    }
                    for t in 0..p {
                        ys[(r, t)] = zy[t];
                    }
                }
                step(&mut acc, &xs, &ys);
            }
            Ok(acc)
        };
        let mut results: Vec<Option<Result<T, GpError>>> = (0..LANES).map(|_| None).collect();
        if threads == 1 {
            for (l, slot) in results.iter_mut().enumerate() {
                *slot = Some(lane(l));
            }
        } else {
            let lane = &lane;
            let done: Vec<Vec<(usize, Result<T, GpError>)>> = std::thread::scope(|scope| {
                let handles: Vec<_> = (0..threads)
                    .map(|t| {
                        scope.spawn(move || {
                            (t..LANES)
                                .step_by(threads)
                                .map(|l| (l, lane(l)))
                                .collect::<Vec<_>>()
                        })
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| h.join().expect("a lane of the bound panicked"))
                    .collect()
            });
            for (l, r) in done.into_iter().flatten() {
                results[l] = Some(r);
            }
        }
        let mut total: Option<T> = None;
        for r in results {
            let r = r.expect("every lane ran")?;
            match total.as_mut() {
                None => total = Some(r),
                Some(t) => merge(t, r),
            }
        }
        Ok(total.expect("four lanes"))
    }

    /// K_mn for one chunk: σ_f² exp(−½ Σ_d (z_d − x_d)²/ℓ_d²) from ‖z/ℓ‖² + ‖x/ℓ‖² − 2(z/ℓ)ᵀ(x/ℓ).
    fn cross_kernel(kernel: &SeArdParams, zl: &Mat<f64>, zn: &[f64], xs: &Mat<f64>) -> Mat<f64> {
        let (m, c, d) = (zl.nrows(), xs.nrows(), xs.ncols());
        let xl = Mat::<f64>::from_fn(c, d, |i, t| xs[(i, t)] / kernel.length_scales[t]);
        let mut k = Mat::<f64>::zeros(m, c);
        matmul(
            k.as_mut(),
            Accum::Replace,
            zl.as_ref(),
            xl.transpose(),
            -2.0,
            Par::Seq,
        );
        for i in 0..c {
            let xn: f64 = (0..d).map(|t| xl[(i, t)] * xl[(i, t)]).sum();
            let col = k.col_as_slice_mut(i);
            for (v, z2) in col.iter_mut().zip(zn) {
                *v = -0.5 * (*v + z2 + xn).max(0.0);
            }
            exp_scaled_in_place(col, kernel.signal_var);
        }
        k
    }

    fn scaled_z(kernel: &SeArdParams, z: &Mat<f64>) -> (Mat<f64>, Vec<f64>) {
        let zl = Mat::<f64>::from_fn(z.nrows(), z.ncols(), |i, t| {
            z[(i, t)] / kernel.length_scales[t]
        });
        let zn = (0..z.nrows())
            .map(|i| (0..z.ncols()).map(|t| zl[(i, t)] * zl[(i, t)]).sum())
            .collect();
        (zl, zn)
    }

    /// F and its intermediates at θ; `None` when K is not positive definite there.
    fn evaluate(&self, theta: &[f64]) -> Result<Option<Eval>, GpError> {
        let (kernel, zrow) = self.split(theta);
        if kernel.validate(self.d).is_err() || zrow.iter().any(|v| !v.is_finite()) {
            return Ok(None);
        }
        let (m, d, p, n) = (self.m, self.d, self.p, self.n);
        let z = Mat::<f64>::from_fn(m, d, |i, t| zrow[i * d + t]);
        let (zl, zn) = Self::scaled_z(&kernel, &z);
        let sums = self.pass(
            &|| ValueSums {
                a: Mat::zeros(m, m),
                b: Mat::zeros(m, p),
            },
            &|acc, xs, ys| {
                let k = Self::cross_kernel(&kernel, &zl, &zn, xs);
                // A is symmetric: its lower triangle only (the upper is filled below).
                faer::linalg::matmul::triangular::matmul(
                    acc.a.as_mut(),
                    BlockStructure::TriangularLower,
                    Accum::Add,
                    k.as_ref(),
                    BlockStructure::Rectangular,
                    k.transpose(),
                    BlockStructure::Rectangular,
                    1.0,
                    Par::Seq,
                );
                matmul(
                    acc.b.as_mut(),
                    Accum::Add,
                    k.as_ref(),
                    ys.as_ref(),
                    1.0,
                    Par::Seq,
                );
            },
            &|t, o| {
                t.a += &o.a;
                t.b += &o.b;
            },
        )?;
        let mut sums = sums;
        for j in 0..m {
            for i in j + 1..m {
                sums.a[(j, i)] = sums.a[(i, j)];
            }
        }
        let s = kernel.noise_var;
        let delta = self.settings.jitter * kernel.signal_var;
        let mut kk = Self::cross_kernel(&kernel, &zl, &zn, &z);
        symmetrize(&mut kk);
        for i in 0..m {
            kk[(i, i)] = kernel.signal_var + delta;
        }
        let Ok(llt) = kk.llt(Side::Lower) else {
            return Ok(None);
        };
        let l = llt.L().to_owned();
        let mut linv = Mat::<f64>::identity(m, m);
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(
            l.as_ref(),
            linv.as_mut(),
            Par::Seq,
        );
        let la = &linv * &sums.a;
        let mut phi = &la * linv.transpose();
        symmetrize(&mut phi);
        let mut bmat = Mat::<f64>::from_fn(m, m, |i, j| phi[(i, j)] / s);
        for i in 0..m {
            bmat[(i, i)] += 1.0;
        }
        let Ok(lb) = bmat.llt(Side::Lower) else {
            return Ok(None);
        };
        let logdet_b: f64 = (0..m).map(|i| 2.0 * lb.L()[(i, i)].ln()).sum();
        let mut binv = lb.inverse();
        symmetrize(&mut binv);
        let u = &linv * &sums.b;
        let v = &binv * &u;
        let uv: f64 = (0..p)
            .map(|j| (0..m).map(|i| u[(i, j)] * v[(i, j)]).sum::<f64>())
            .sum();
        let tr_phi: f64 = (0..m).map(|i| phi[(i, i)]).sum();
        let (nf, pf) = (n as f64, p as f64);
        let f = -0.5 * nf * pf * (2.0 * std::f64::consts::PI).ln()
            - 0.5 * pf * (nf * s.ln() + logdet_b)
            - self.yy / (2.0 * s)
            + uv / (2.0 * s * s)
            - pf * (nf * kernel.signal_var - tr_phi) / (2.0 * s);
        if !f.is_finite() {
            return Ok(None);
        }
        Ok(Some(Eval {
            theta: theta.to_vec(),
            kernel,
            z,
            k: kk,
            l,
            linv,
            phi,
            binv,
            u,
            v,
            f,
        }))
    }

    /// ∇F at `e` w.r.t. θ (see the module docs).
    fn grad_of(&self, e: &Eval) -> Result<Vec<f64>, GpError> {
        let (m, d, p, n) = (self.m, self.d, self.p, self.n);
        let (pf, nf) = (p as f64, n as f64);
        let s = e.kernel.noise_var;
        let sf2 = e.kernel.signal_var;
        // Whitened adjoints.
        let vvt = &e.v * e.v.transpose();
        let core = Mat::<f64>::from_fn(m, m, |i, j| {
            -0.5 * pf * e.binv[(i, j)] - vvt[(i, j)] / (2.0 * s * s)
        });
        let mut wk =
            Mat::<f64>::from_fn(m, m, |i, j| core[(i, j)] - pf / (2.0 * s) * e.phi[(i, j)]);
        let mut wa = Mat::<f64>::from_fn(m, m, |i, j| core[(i, j)] / s);
        for i in 0..m {
            wk[(i, i)] += 0.5 * pf;
            wa[(i, i)] += pf / (2.0 * s);
        }
        let mut kbar = e.linv.transpose() * (&wk * &e.linv);
        let mut abar = e.linv.transpose() * (&wa * &e.linv);
        symmetrize(&mut kbar);
        symmetrize(&mut abar);
        let w = e.linv.transpose() * &e.v;
        let bbar = Mat::<f64>::from_fn(m, p, |i, j| w[(i, j)] / (s * s));
        let (zl, zn) = Self::scaled_z(&e.kernel, &e.z);
        let kernel = &e.kernel;
        let sums = self.pass(
            &|| GradSums {
                r: vec![0.0; m],
                hx: Mat::zeros(m, d),
                sx2: vec![0.0; d],
                total: 0.0,
            },
            &|acc, xs, ys| {
                let k = Self::cross_kernel(kernel, &zl, &zn, xs);
                let c = xs.nrows();
                let mut g = Mat::<f64>::zeros(m, c);
                matmul(
                    g.as_mut(),
                    Accum::Replace,
                    abar.as_ref(),
                    k.as_ref(),
                    2.0,
                    Par::Seq,
                );
                matmul(
                    g.as_mut(),
                    Accum::Add,
                    bbar.as_ref(),
                    ys.transpose(),
                    1.0,
                    Par::Seq,
                );
                for i in 0..c {
                    let kc = k.col_as_slice(i);
                    let gc = g.col_as_slice_mut(i);
                    let mut col = 0.0;
                    for ((h, kv), r) in gc.iter_mut().zip(kc).zip(acc.r.iter_mut()) {
                        *h *= kv;
                        *r += *h;
                        col += *h;
                    }
                    acc.total += col;
                    for t in 0..d {
                        acc.sx2[t] += xs[(i, t)] * xs[(i, t)] * col;
                    }
                }
                matmul(
                    acc.hx.as_mut(),
                    Accum::Add,
                    g.as_ref(),
                    xs.as_ref(),
                    1.0,
                    Par::Seq,
                );
            },
            &|t, o| {
                for (a, b) in t.r.iter_mut().zip(&o.r) {
                    *a += b;
                }
                t.hx += &o.hx;
                for (a, b) in t.sx2.iter_mut().zip(&o.sx2) {
                    *a += b;
                }
                t.total += o.total;
            },
        )?;
        // The K_ZZ part: H_K = K̄ ∘ K (the jittered diagonal is σ_f²(1 + jitter), ∝ σ_f²).
        let hk = Mat::<f64>::from_fn(m, m, |i, j| kbar[(i, j)] * e.k[(i, j)]);
        let rk: Vec<f64> = (0..m).map(|i| (0..m).map(|j| hk[(i, j)]).sum()).collect();
        let hkz = &hk * &e.z;
        let inv_l2 = e.kernel.inv_sq_lengths();
        // ∂F/∂ln σ_f²: K_mn and K_ZZ are ∝ σ_f², and t = nσ_f².
        let t_bar = -pf / (2.0 * s);
        let g_sf = sums.total + rk.iter().sum::<f64>() + t_bar * nf * sf2;
        // ∂F/∂s.
        let tr_phi: f64 = (0..m).map(|i| e.phi[(i, i)]).sum();
        let uv: f64 = (0..p)
            .map(|j| (0..m).map(|i| e.u[(i, j)] * e.v[(i, j)]).sum::<f64>())
            .sum();
        let tr_binv_phi: f64 = (0..m)
            .map(|i| (0..m).map(|j| e.binv[(i, j)] * e.phi[(j, i)]).sum::<f64>())
            .sum();
        let phiv = &e.phi * &e.v;
        let vphiv: f64 = (0..p)
            .map(|j| (0..m).map(|i| e.v[(i, j)] * phiv[(i, j)]).sum::<f64>())
            .sum();
        let s_bar = -pf * nf / (2.0 * s) + self.yy / (2.0 * s * s) - uv / (s * s * s)
            + pf * (nf * sf2 - tr_phi) / (2.0 * s * s)
            + (0.5 * pf * tr_binv_phi + vphiv / (2.0 * s * s)) / (s * s);
        let mut grad = Vec::with_capacity(e.theta.len());
        if self.fixed.is_none() {
            for t in 0..d {
                let mut data_part = sums.sx2[t];
                let mut kzz_part = 0.0;
                for i in 0..m {
                    let z = e.z[(i, t)];
                    data_part += z * z * sums.r[i] - 2.0 * z * sums.hx[(i, t)];
                    kzz_part += 2.0 * z * z * rk[i] - 2.0 * z * hkz[(i, t)];
                }
                grad.push((data_part + kzz_part) * inv_l2[t]);
            }
            grad.push(g_sf);
            grad.push(s * s_bar);
        }
        if self.z_fixed.is_none() {
            for i in 0..m {
                for t in 0..d {
                    let z = e.z[(i, t)];
                    let data_part = -(z * sums.r[i] - sums.hx[(i, t)]);
                    let kzz_part = -2.0 * (z * rk[i] - hkz[(i, t)]);
                    grad.push((data_part + kzz_part) * inv_l2[t]);
                }
            }
        }
        Ok(grad)
    }

    /// The error a pass met, or `Cancelled` when the work was cancelled.
    fn failure(&mut self) -> Option<GpError> {
        if self.work.is_cancelled() {
            return Some(GpError::Cancelled);
        }
        self.error.take()
    }
}

fn symmetrize(a: &mut Mat<f64>) {
    let n = a.nrows();
    for j in 0..n {
        for i in j + 1..n {
            let v = 0.5 * (a[(i, j)] + a[(j, i)]);
            a[(i, j)] = v;
            a[(j, i)] = v;
        }
    }
}

impl Objective for Bound<'_> {
    fn value(&mut self, theta: &[f64]) -> Option<f64> {
        if self.error.is_some() {
            return None;
        }
        self.evaluations += 1;
        self.work.report(
            0.1 + 0.89 * (self.evaluations as f64 / self.expected_evaluations as f64).min(1.0),
            format!(
                "bound evaluation {} on {} rows, {} inducing inputs",
                self.evaluations, self.n, self.m
            ),
        );
        match self.evaluate(theta) {
            Ok(Some(e)) => {
                let f = -e.f / (self.n * self.p) as f64;
                self.last = Some(e);
                Some(f)
            }
            Ok(None) => None,
            Err(err) => {
                self.error = Some(err);
                None
            }
        }
    }

    fn gradient(&mut self) -> Option<Vec<f64>> {
        if self.error.is_some() {
            return None;
        }
        let e = self.last.as_ref()?;
        match self.grad_of(e) {
            Ok(g) => {
                let scale = -1.0 / (self.n * self.p) as f64;
                Some(g.into_iter().map(|v| v * scale).collect())
            }
            Err(err) => {
                self.error = Some(err);
                None
            }
        }
    }
}

/// The fitted model: the posterior at `e` as a [`Sogp`] with Z as basis vectors.
fn posterior(
    settings: &SgprSettings,
    kernel: &SeArdParams,
    z: Vec<f64>,
    e: &Eval,
    first: &FirstPass,
    n: usize,
) -> Result<Sogp, GpError> {
    let (m, p) = (e.v.nrows(), e.v.ncols());
    let s = kernel.noise_var;
    let chol: Vec<f64> = (0..m * m)
        .map(|t| {
            let (i, j) = (t / m, t % m);
            if j <= i { e.l[(i, j)] } else { 0.0 }
        })
        .collect();
    let beta: Vec<f64> = (0..m * p).map(|t| e.v[(t / p, t % p)] / s).collect();
    let sigma: Vec<f64> = (0..m * m).map(|t| e.binv[(t / m, t % m)]).collect();
    let params = SogpParams {
        kernel: kernel.clone(),
        settings: SogpSettings::with_capacity(settings.inducing.max(m)),
    };
    Sogp::from_whitened(
        &params,
        first.x_scaler.clone(),
        first.y_scaler.clone(),
        z,
        &chol,
        beta,
        &sigma,
        n as u64,
    )
}

#[cfg(test)]
pub(crate) mod testing {
    //! The bound and its gradient at a given point, for the tests.
    use super::*;

    /// The bound of `data` (in the units of its own standardizers) evaluated at θ, with Z
    /// and the kernel free (`fixed` = None) or both fixed; returns the evaluation, its
    /// gradient w.r.t. the free parameters, and the first pass.
    fn evaluate_at(
        data: &Dataset<'_>,
        settings: &SgprSettings,
        m: usize,
        fixed: (Option<SeArdParams>, Option<Vec<f64>>),
        theta: &[f64],
    ) -> (Eval, Vec<f64>, FirstPass) {
        let src = DatasetChunks::new(data, settings.chunk_rows);
        let work = Work::none();
        let first = first_pass(settings, &src, &work).unwrap();
        let bound = Bound::new(
            settings,
            &src,
            (&first.x_scaler, &first.y_scaler),
            (first.rows, first.yy),
            m,
            fixed,
            &work,
        );
        let e = bound.evaluate(theta).unwrap().expect("positive definite");
        let g = bound.grad_of(&e).unwrap();
        (e, g, first)
    }

    /// (F, ∇F) at (kernel, Z row-major) on `data`, in the standardized units of `data`'s own
    /// standardizers; the gradient is w.r.t. (ln ℓ, ln σ_f², ln σ_n², Z).
    pub(crate) fn bound_and_gradient(
        data: &Dataset<'_>,
        kernel: &SeArdParams,
        z: &[f64],
        jitter: f64,
        chunk_rows: usize,
        threads: usize,
    ) -> (f64, Vec<f64>) {
        let m = z.len() / data.n_in;
        let settings = SgprSettings {
            inducing: m,
            jitter,
            chunk_rows,
            threads,
            ..SgprSettings::default()
        };
        let mut theta = kernel.to_log();
        theta.extend_from_slice(z);
        let (e, g, _) = evaluate_at(data, &settings, m, (None, None), &theta);
        (e.f, g)
    }

    /// The model of the posterior at (kernel, Z) without optimizing.
    pub(crate) fn posterior_at(
        data: &Dataset<'_>,
        kernel: &SeArdParams,
        z: &[f64],
        jitter: f64,
    ) -> Sogp {
        let m = z.len() / data.n_in;
        let settings = SgprSettings {
            inducing: m,
            jitter,
            chunk_rows: 64,
            ..SgprSettings::default()
        };
        let fixed = (Some(kernel.clone()), Some(z.to_vec()));
        let (e, _, first) = evaluate_at(data, &settings, m, fixed, &[]);
        posterior(&settings, kernel, z.to_vec(), &e, &first, first.rows).unwrap()
    }
}
