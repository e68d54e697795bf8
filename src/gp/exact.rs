//! Exact GP regression by Cholesky factorization, and its log marginal likelihood.
//!
//! With standardized inputs Z (n × D), standardized outputs Y (n × m) and
//! K_y = K(Z, Z) + diag(σ²_{g(i)}) + δ I, where δ ≥ 0 is the adaptive jitter and σ²_{g(i)} the
//! noise of row i's group ([`NoiseGroups`]; one group, σ²_{g(i)} = σ_n², without them):
//!
//! * L Lᵀ = K_y, A = K_y⁻¹ Y (n × m; one Cholesky shared by all outputs);
//! * mean m_j(z*) = k*ᵀ A_j, latent variance σ²(z*) = σ_f² − ‖L⁻¹ k*‖² (clamped at 0),
//!   observation variance σ²(z*) + σ_n²; both scaled by σ_y,j² in raw units;
//! * multi-output hyperparameters are **shared**: the objective is the sum of the per-output
//!   log marginal likelihoods
//!   log p(Y) = Σ_j [−½ Y_jᵀ A_j] − m Σ_i ln L_ii − (n m / 2) ln 2π,
//!   with gradient w.r.t. each log hyperparameter θ_p
//!   ∂ log p / ∂θ_p = ½ tr((A Aᵀ − m K_y⁻¹) ∂K_y/∂θ_p), where
//!   ∂K/∂ln ℓ_d = K_f ∘ (Δ_d² / ℓ_d²), ∂K/∂ln σ_f² = K_f, ∂K/∂ln σ²_g = σ²_g diag(1[g(i) = g]),
//!   so ∂ log p/∂ln σ²_g = ½ σ²_g Σ_{i∈g} (Σ_j A_ij² − m (K_y⁻¹)_ii);
//! * the observation variance of a prediction adds σ²_0 = σ_n², the noise of group 0 (the
//!   model's own rows): the other groups' noise only weighs their rows in training.
//!
//! The jitter policy: try δ = 0; on failure δ = `initial`·mean(diag K_y), multiplied by
//! `factor` until `max`·mean(diag K_y); the δ used is reported by [`ExactGp::jitter`].

use faer::Mat;
use faer::prelude::*;

use crate::gp::error::GpError;
use crate::gp::kernel::{
    Dataset, PredictOptions, Prediction, SeArdParams, check_query, exp_scaled_in_place,
    expansion_mean_jacobian, kernel_vector,
};
use crate::gp::noise::NoiseGroups;
use crate::gp::scale::Standardizer;
use crate::gp::spd::{
    cholesky_lower, cholesky_solve, lower_columns_half, parallel, spd_inverse_lower,
};
use crate::gp::{Regressor, emit_raw};

/// Jitter schedule for the Cholesky factorization (relative to the mean diagonal).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JitterPolicy {
    pub initial: f64,
    pub factor: f64,
    pub max: f64,
}

impl JitterPolicy {
    /// `initial` and `max` finite and ≥ 0, `factor` finite (values ≤ 1.5 are raised to 1.5
    /// by the schedule, so it always ends).
    pub fn validate(&self) -> Result<(), GpError> {
        for (name, v) in [
            ("jitter.initial", self.initial),
            ("jitter.factor", self.factor),
            ("jitter.max", self.max),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(GpError::InvalidParameter {
                    name,
                    reason: format!("must be finite and >= 0, got {v}"),
                });
            }
        }
        Ok(())
    }
}

impl Default for JitterPolicy {
    fn default() -> Self {
        Self {
            initial: 1e-10,
            factor: 10.0,
            max: 1e-4,
        }
    }
}

/// Hard ceiling on the rows of any exact-GP factorization (a fit's `max_rows`, a hyperparameter
/// fit's subset): the kernel matrix is n² doubles, 3.2 GB at 20 000 rows, so a caller-given limit
/// above this could only end in an aborted allocation.
pub const MAX_EXACT_ROWS: usize = 20_000;

/// Settings of an exact GP: the (frozen) kernel, the row limit and the jitter schedule.
#[derive(Debug, Clone, PartialEq)]
pub struct ExactGpParams {
    pub kernel: SeArdParams,
    /// Largest training set accepted (O(n³) time, O(n²) memory). Default 5000; never more
    /// than [`MAX_EXACT_ROWS`] whatever this says.
    pub max_rows: usize,
    pub jitter: JitterPolicy,
}

impl ExactGpParams {
    /// Default row limit and jitter for `kernel`.
    pub fn new(kernel: SeArdParams) -> Self {
        Self {
            kernel,
            max_rows: 5000,
            jitter: JitterPolicy::default(),
        }
    }

    /// Fits the exact GP: standardizes inputs and outputs with μ, σ from `data`, factors K_y.
    pub fn fit(&self, data: &Dataset<'_>) -> Result<ExactGp, GpError> {
        ExactGp::fit(self, data)
    }

    /// [`ExactGpParams::fit`] with a noise variance per row group:
    /// K_y = K_f + diag(σ²_{g(i)}) (+ jitter). `noise` labels every row of `data` and its
    /// group 0's noise must be the kernel's `noise_var`.
    pub fn fit_grouped(&self, data: &Dataset<'_>, noise: &NoiseGroups) -> Result<ExactGp, GpError> {
        ExactGp::fit_grouped(self, data, noise)
    }
}

/// A fitted exact GP.
#[derive(Debug, Clone)]
pub struct ExactGp {
    kernel: SeArdParams,
    inv_l2: Vec<f64>,
    x_scaler: Standardizer,
    y_scaler: Standardizer,
    n_in: usize,
    n_out: usize,
    z: Vec<f64>,
    ys: Vec<f64>,
    chol: Mat<f64>,
    alpha: Vec<f64>,
    jitter: f64,
    lml: f64,
    noise: NoiseGroups,
}

/// Plain-data snapshot of an [`ExactGp`]: enough to rebuild it bit for bit (the Cholesky factor is
/// recomputed from the stored standardized data with the stored jitter, no retries).
#[derive(Debug, Clone, PartialEq)]
pub struct ExactState {
    pub kernel: SeArdParams,
    pub x_scaler: Standardizer,
    pub y_scaler: Standardizer,
    pub n_in: usize,
    pub n_out: usize,
    /// Standardized training inputs, rows × n_in.
    pub inputs_std: Vec<f64>,
    /// Standardized training outputs, rows × n_out.
    pub outputs_std: Vec<f64>,
    /// Jitter δ added to the diagonal at fit time.
    pub jitter: f64,
    /// The group g(i) of every training row, or empty: every row in group 0 (one noise, the
    /// kernel's; what a state written before row groups holds).
    pub row_groups: Vec<u32>,
    /// σ²_g of every group (standardized units; entry 0 is the kernel's noise_var), or empty
    /// with `row_groups` empty.
    pub group_noise_vars: Vec<f64>,
}

/// The columns of the row-major n × d matrix `z` (one vector per input dimension).
fn columns_of(z: &[f64], n: usize, d: usize) -> Vec<Vec<f64>> {
    (0..d)
        .map(|t| (0..n).map(|i| z[i * d + t]).collect())
        .collect()
}

/// The lower triangle of K_f(Z, Z) for standardized rows (the upper triangle is zero: the
/// factorization and the gradient read only the lower one). Column j holds k(z_i, z_j) for
/// i ≥ j, written contiguously: its exponents are accumulated one input dimension at a time
/// down the column (Z by columns, so the loop is element-wise and vectorizes), in the order
/// of `se`'s sum, then exponentiated in one pass: each entry is the same bits as `se` for its
/// pair. From `spd::PARALLEL_MIN` rows the columns are computed in two halves of equal work at
/// once (column j costs O(n − j)).
pub(crate) fn gram(
    kernel: &SeArdParams,
    inv_l2: &[f64],
    z: &[f64],
    n: usize,
    d: usize,
) -> Mat<f64> {
    let z_cols = columns_of(z, n, d);
    let mut k = Mat::<f64>::zeros(n, n);
    let fill = |mut cols: faer::MatMut<'_, f64>, first: usize| {
        for c in 0..cols.ncols() {
            let j = first + c;
            let col = cols
                .rb_mut()
                .col_mut(c)
                .try_as_col_major_mut()
                .expect("contiguous");
            let col = &mut col.as_slice_mut()[j..];
            col[0] = kernel.signal_var;
            let below = &mut col[1..];
            // The zeros above are the sum's start, as in `se`.
            for (zc, &w) in z_cols.iter().zip(inv_l2) {
                let zj = zc[j];
                for (o, zi) in below.iter_mut().zip(&zc[j + 1..]) {
                    let diff = zi - zj;
                    *o += diff * diff * w;
                }
            }
            for o in below.iter_mut() {
                *o *= -0.5;
            }
            exp_scaled_in_place(below, kernel.signal_var);
        }
    };
    if !parallel(n) {
        fill(k.as_mut(), 0);
    } else {
        let split = lower_columns_half(n);
        let (left, right) = k.as_mut().split_at_col_mut(split);
        crate::linalg::pool::join(|| fill(left, 0), || fill(right, split));
    }
    k
}

/// Cholesky factor L of K_f + diag(σ²_{g(i)}) + δ I following the jitter schedule (δ relative
/// to the mean diagonal); `fixed` forces one δ. On two cores from `spd::PARALLEL_MIN` rows
/// ([`crate::gp::spd`]).
fn factor(
    kf: &Mat<f64>,
    noise: &NoiseGroups,
    policy: &JitterPolicy,
    fixed: Option<f64>,
) -> Result<(Mat<f64>, f64), GpError> {
    let n = kf.nrows();
    // Mean of the diagonal as a sum of d_i / n, which cannot overflow where the sum would.
    let mean_diag = (0..n).map(|i| kf[(i, i)] / n.max(1) as f64).sum::<f64>() + noise.mean_noise();
    let try_with = |delta: f64| {
        let mut k = kf.clone();
        for i in 0..n {
            k[(i, i)] += noise.row_noise(i) + delta;
        }
        cholesky_lower(k.as_ref())
    };
    if let Some(delta) = fixed {
        return try_with(delta)
            .map(|l| (l, delta))
            .ok_or(GpError::NotPositiveDefinite { max_jitter: delta });
    }
    if let Some(l) = try_with(0.0) {
        return Ok((l, 0.0));
    }
    // Guard against a zero or negative initial jitter (which would never grow).
    let mut rel = policy.initial.max(1e-16);
    let mut tried = 0.0;
    while rel <= policy.max * (1.0 + 1e-12) {
        let delta = rel * mean_diag;
        // Validated hyperparameters keep δ finite; a non-finite δ would only "succeed" on a
        // matrix of infinities, so the schedule stops instead of reaching ∞.
        if !delta.is_finite() {
            break;
        }
        tried = delta;
        if let Some(l) = try_with(delta) {
            return Ok((l, delta));
        }
        rel *= policy.factor.max(1.5);
    }
    Err(GpError::NotPositiveDefinite { max_jitter: tried })
}

/// Log marginal likelihood (summed over outputs) and, if `want_grad`, its gradient w.r.t.
/// θ = (ln ℓ, ln σ_f², ln σ_n²), for standardized `z` (n × d) and `ys` (n × m).
/// Returns (lml, gradient, jitter used).
pub fn log_marginal_likelihood(
    kernel: &SeArdParams,
    z: &[f64],
    ys: &[f64],
    d: usize,
    m: usize,
    policy: &JitterPolicy,
    want_grad: bool,
) -> Result<(f64, Vec<f64>, f64), GpError> {
    let n = z.len() / d.max(1);
    let noise = NoiseGroups::single(n, kernel.noise_var);
    log_marginal_likelihood_grouped(kernel, &noise, z, ys, d, m, policy, want_grad)
}

/// [`log_marginal_likelihood`] with a noise variance per row group (`noise`, group 0's the
/// kernel's). The gradient is w.r.t. (ln ℓ_1, …, ln ℓ_D, ln σ_f², ln σ²_0, …, ln σ²_{G−1}):
/// one entry per group's noise, ∂ log p/∂ln σ²_g = ½ σ²_g Σ_{i∈g} (Σ_j A_ij² − m (K_y⁻¹)_ii).
#[allow(clippy::too_many_arguments)]
pub fn log_marginal_likelihood_grouped(
    kernel: &SeArdParams,
    noise: &NoiseGroups,
    z: &[f64],
    ys: &[f64],
    d: usize,
    m: usize,
    policy: &JitterPolicy,
    want_grad: bool,
) -> Result<(f64, Vec<f64>, f64), GpError> {
    let f = LmlFactor::new(kernel, noise, z, ys, d, m, policy)?;
    let g = if want_grad { f.gradient(z) } else { Vec::new() };
    Ok((f.lml, g, f.jitter))
}

/// K_y factored for one θ: the log marginal likelihood, and what its gradient needs, so that
/// a line search pays the O(n³/3) factorization for every trial point and the gradient's
/// O(2n³/3) (K_y⁻¹ from the factor) only for the accepted one.
pub(crate) struct LmlFactor {
    pub(crate) lml: f64,
    pub(crate) jitter: f64,
    inv_l2: Vec<f64>,
    kf: Mat<f64>,
    /// L with L Lᵀ = K_y.
    chol: Mat<f64>,
    a: Mat<f64>,
    d: usize,
    m: usize,
    noise: NoiseGroups,
}

impl LmlFactor {
    /// Validates the inputs, builds K_f and factors K_y = K_f + diag(σ²_{g(i)}) (jitter
    /// schedule `policy`).
    pub(crate) fn new(
        kernel: &SeArdParams,
        noise: &NoiseGroups,
        z: &[f64],
        ys: &[f64],
        d: usize,
        m: usize,
        policy: &JitterPolicy,
    ) -> Result<Self, GpError> {
        kernel.validate(d)?;
        let n = crate::gp::error::check_rows("inputs", z, d)?;
        let ny = crate::gp::error::check_rows("outputs", ys, m)?;
        if n != ny {
            return Err(GpError::DimensionMismatch {
                what: "output rows",
                expected: n,
                got: ny,
            });
        }
        if n == 0 {
            return Err(GpError::EmptyData);
        }
        noise.validate(n, kernel.noise_var)?;
        let inv_l2 = kernel.inv_sq_lengths();
        let kf = gram(kernel, &inv_l2, z, n, d);
        let (chol, jitter) = factor(&kf, noise, policy, None)?;
        let y = Mat::<f64>::from_fn(n, m, |i, j| ys[i * m + j]);
        let a = cholesky_solve(chol.as_ref(), y.as_ref());
        let l = &chol;
        let mut lml = 0.0;
        for j in 0..m {
            for i in 0..n {
                lml -= 0.5 * y[(i, j)] * a[(i, j)];
            }
        }
        let logdet_half: f64 = (0..n).map(|i| l[(i, i)].ln()).sum();
        lml -= m as f64 * logdet_half;
        lml -= 0.5 * (n * m) as f64 * (2.0 * std::f64::consts::PI).ln();
        Ok(Self {
            lml,
            jitter,
            inv_l2,
            kf,
            chol,
            a,
            d,
            m,
            noise: noise.clone(),
        })
    }

    /// σ²_g of every group of this factor.
    pub(crate) fn noise_vars(&self) -> &[f64] {
        &self.noise.noise_vars
    }

    /// ∂ log p / ∂θ for θ = (ln ℓ_1, …, ln ℓ_D, ln σ_f², ln σ²_0, …, ln σ²_{G−1}) (one noise
    /// entry per group; D + 2 entries with one group, the kernel's θ).
    ///
    /// ∂ log p / ∂θ = ½ tr(W ∂K_y/∂θ) with W = A Aᵀ − m K_y⁻¹ (symmetric), summed over the
    /// lower triangle column by column (contiguous in faer's column-major storage, so the
    /// inner loops run over rows without index checks). `z` as given to [`LmlFactor::new`].
    pub(crate) fn gradient(&self, z: &[f64]) -> Vec<f64> {
        let (d, m) = (self.d, self.m);
        let n = self.kf.nrows();
        let kinv = spd_inverse_lower(self.chol.as_ref());
        let col = |mat: &Mat<f64>, k: usize| -> Vec<f64> {
            (0..mat.nrows()).map(|i| mat[(i, k)]).collect::<Vec<_>>()
        };
        // Columns of A and of Z (one per output / input dimension).
        let a_cols: Vec<Vec<f64>> = (0..m).map(|j| col(&self.a, j)).collect();
        let z_cols = columns_of(z, n, d);
        let columns =
            |range: std::ops::Range<usize>| self.gradient_columns(&kinv, &a_cols, &z_cols, range);
        if !parallel(n) {
            return columns(0..n);
        }
        // Column k costs O(n − k).
        let split = lower_columns_half(n);
        let (mut grad, rest) =
            crate::linalg::pool::join(|| columns(0..split), || columns(split..n));
        for (g, r) in grad.iter_mut().zip(&rest) {
            *g += r;
        }
        grad
    }

    /// The terms of [`LmlFactor::gradient`] from the lower triangle's columns `range`.
    fn gradient_columns(
        &self,
        kinv: &Mat<f64>,
        a_cols: &[Vec<f64>],
        z_cols: &[Vec<f64>],
        range: std::ops::Range<usize>,
    ) -> Vec<f64> {
        let d = self.d;
        let n = self.kf.nrows();
        let mf = self.m as f64;
        let mut grad = vec![0.0; d + 1 + self.noise.groups()];
        let mut w = vec![0.0; n];
        for k in range {
            let kinv_k = &kinv
                .col(k)
                .try_as_col_major()
                .expect("contiguous")
                .as_slice()[k..];
            let kf_k = &self
                .kf
                .col(k)
                .try_as_col_major()
                .expect("contiguous")
                .as_slice()[k..];
            let w = &mut w[..n - k];
            // w_i = Σ_j a_ij a_kj − m K⁻¹_ik for i ≥ k.
            for (wi, ki) in w.iter_mut().zip(kinv_k) {
                *wi = -mf * ki;
            }
            for ac in a_cols {
                let akj = ac[k];
                for (wi, ai) in w.iter_mut().zip(&ac[k..]) {
                    *wi += ai * akj;
                }
            }
            // Diagonal entry (i = k): ∂K_ii/∂ln σ_f² = K_ii, ∂K_ii/∂ln σ²_{g(i)} = σ²_{g(i)}.
            grad[d] += 0.5 * w[0] * kf_k[0];
            let g = self.noise.row_groups[k] as usize;
            grad[d + 1 + g] += 0.5 * w[0] * self.noise.noise_vars[g];
            // Off-diagonal entries appear twice in the trace; w_i ← w_i K_ik.
            let mut sf = 0.0;
            for (wi, kik) in w[1..].iter_mut().zip(&kf_k[1..]) {
                *wi *= kik;
                sf += *wi;
            }
            grad[d] += sf;
            for (dd, zc) in z_cols.iter().enumerate() {
                grad[dd] += weighted_sq_diff_sum(&w[1..], &zc[k + 1..], zc[k]) * self.inv_l2[dd];
            }
        }
        grad
    }
}

/// Σ_i w_i (z_i − c)² in eight interleaved partial sums (independent chains, so the loop is
/// bound by throughput rather than by the latency of one chain of additions), combined in a
/// fixed order.
#[inline]
fn weighted_sq_diff_sum(w: &[f64], z: &[f64], c: f64) -> f64 {
    let mut acc = [0.0; 8];
    let (cw, cz) = (w.chunks_exact(8), z.chunks_exact(8));
    let (rw, rz) = (cw.remainder(), cz.remainder());
    for (ws, zs) in cw.zip(cz) {
        for t in 0..8 {
            let diff = zs[t] - c;
            acc[t] += ws[t] * diff * diff;
        }
    }
    let mut tail = 0.0;
    for (wi, zi) in rw.iter().zip(rz) {
        let diff = zi - c;
        tail += wi * diff * diff;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

impl ExactGp {
    /// See [`ExactGpParams::fit`].
    pub fn fit(params: &ExactGpParams, data: &Dataset<'_>) -> Result<Self, GpError> {
        Self::fit_grouped(
            params,
            data,
            &NoiseGroups::single(data.rows, params.kernel.noise_var),
        )
    }

    /// See [`ExactGpParams::fit_grouped`].
    pub fn fit_grouped(
        params: &ExactGpParams,
        data: &Dataset<'_>,
        noise: &NoiseGroups,
    ) -> Result<Self, GpError> {
        if data.rows == 0 {
            return Err(GpError::EmptyData);
        }
        let limit = params.max_rows.min(MAX_EXACT_ROWS);
        if data.rows > limit {
            return Err(GpError::TooManyRows {
                rows: data.rows,
                limit,
            });
        }
        params.jitter.validate()?;
        params.kernel.validate(data.n_in)?;
        noise.validate(data.rows, params.kernel.noise_var)?;
        let x_scaler = Standardizer::fit_named("inputs", data.x, data.n_in)?;
        let y_scaler = Standardizer::fit_named("outputs", data.y, data.n_out)?;
        let z = x_scaler.apply(data.x);
        let ys = y_scaler.apply(data.y);
        Self::build(
            params.kernel.clone(),
            noise.clone(),
            &params.jitter,
            None,
            x_scaler,
            y_scaler,
            data.n_in,
            data.n_out,
            z,
            ys,
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn build(
        kernel: SeArdParams,
        noise: NoiseGroups,
        policy: &JitterPolicy,
        fixed_jitter: Option<f64>,
        x_scaler: Standardizer,
        y_scaler: Standardizer,
        n_in: usize,
        n_out: usize,
        z: Vec<f64>,
        ys: Vec<f64>,
    ) -> Result<Self, GpError> {
        let n = z.len() / n_in;
        let inv_l2 = kernel.inv_sq_lengths();
        let kf = gram(&kernel, &inv_l2, &z, n, n_in);
        let (chol, jitter) = factor(&kf, &noise, policy, fixed_jitter)?;
        let y = Mat::<f64>::from_fn(n, n_out, |i, j| ys[i * n_out + j]);
        let a = cholesky_solve(chol.as_ref(), y.as_ref());
        let mut alpha = vec![0.0; n * n_out];
        let mut lml = -0.5 * (n * n_out) as f64 * (2.0 * std::f64::consts::PI).ln();
        for i in 0..n {
            for j in 0..n_out {
                alpha[i * n_out + j] = a[(i, j)];
                lml -= 0.5 * y[(i, j)] * a[(i, j)];
            }
            lml -= n_out as f64 * chol[(i, i)].ln();
        }
        Ok(Self {
            kernel,
            inv_l2,
            x_scaler,
            y_scaler,
            n_in,
            n_out,
            z,
            ys,
            chol,
            alpha,
            jitter,
            lml,
            noise,
        })
    }

    /// For one raw input row: its standardized form into `z`, the kernel vector `k*` into `k`,
    /// the standardized mean `k*ᵀ A` into `mean` and, if asked, its Jacobian.
    fn standardized_mean(
        &self,
        x: &[f64],
        z: &mut [f64],
        k: &mut [f64],
        mean: &mut [f64],
        jac: Option<&mut [f64]>,
    ) {
        self.x_scaler.apply_into(x, z);
        kernel_vector(self.kernel.signal_var, &self.inv_l2, &self.z, z, k);
        expansion_mean_jacobian(
            &self.inv_l2,
            &self.z,
            &self.alpha,
            self.n_out,
            z,
            k,
            mean,
            jac,
        );
    }

    /// The posterior mean alone, in raw units (rows × n_out, row-major): `m_j(z*) = k*ᵀ A_j`,
    /// the same values as [`Regressor::predict`]'s `mean`. It costs `O(n (D + m))` per row;
    /// `predict` also pays the variance's triangular solve, `O(n²)` per row, which callers
    /// that only rank candidate inputs by the mean (the sign search of
    /// [`crate::align::sign_search`]) skip.
    pub fn predict_mean(&self, x: &[f64]) -> Result<Vec<f64>, GpError> {
        let rows = check_query(x, self.n_in)?;
        let (d, m) = (self.n_in, self.n_out);
        let mut out = vec![0.0; rows * m];
        let mut z = vec![0.0; d];
        let mut k = vec![0.0; self.rows()];
        let mut mean = vec![0.0; m];
        for r in 0..rows {
            self.standardized_mean(&x[r * d..(r + 1) * d], &mut z, &mut k, &mut mean, None);
            for j in 0..m {
                out[r * m + j] = self.y_scaler.mean[j] + self.y_scaler.scale[j] * mean[j];
            }
        }
        Ok(out)
    }

    /// Jitter δ that was added to the diagonal (0 if none was needed).
    pub fn jitter(&self) -> f64 {
        self.jitter
    }

    /// Log marginal likelihood of the standardized training outputs, summed over outputs.
    pub fn log_marginal_likelihood(&self) -> f64 {
        self.lml
    }

    /// The frozen kernel hyperparameters (standardized space).
    pub fn kernel(&self) -> &SeArdParams {
        &self.kernel
    }

    /// Input and output standardizers.
    pub fn scalers(&self) -> (&Standardizer, &Standardizer) {
        (&self.x_scaler, &self.y_scaler)
    }

    /// Number of training rows.
    pub fn rows(&self) -> usize {
        self.z.len() / self.n_in
    }

    /// The training rows' groups and the noise variance of each group (group 0's is the
    /// kernel's `noise_var`).
    pub fn noise_groups(&self) -> &NoiseGroups {
        &self.noise
    }

    /// Plain-data snapshot.
    pub fn to_state(&self) -> ExactState {
        ExactState {
            kernel: self.kernel.clone(),
            x_scaler: self.x_scaler.clone(),
            y_scaler: self.y_scaler.clone(),
            n_in: self.n_in,
            n_out: self.n_out,
            inputs_std: self.z.clone(),
            outputs_std: self.ys.clone(),
            jitter: self.jitter,
            // One group is the layout before row groups (and what it means).
            row_groups: if self.noise.groups() > 1 {
                self.noise.row_groups.clone()
            } else {
                Vec::new()
            },
            group_noise_vars: if self.noise.groups() > 1 {
                self.noise.noise_vars.clone()
            } else {
                Vec::new()
            },
        }
    }

    /// Rebuilds a model from a snapshot after validating it.
    pub fn from_state(state: ExactState) -> Result<Self, GpError> {
        let invalid = |reason: String| GpError::InvalidState { reason };
        if state.n_in == 0 || state.n_out == 0 {
            return Err(invalid("n_in and n_out must be positive".into()));
        }
        state.kernel.validate(state.n_in)?;
        state.x_scaler.validate(state.n_in)?;
        state.y_scaler.validate(state.n_out)?;
        let n = crate::gp::error::check_rows("inputs_std", &state.inputs_std, state.n_in)?;
        let ny = crate::gp::error::check_rows("outputs_std", &state.outputs_std, state.n_out)?;
        if n == 0 || n != ny {
            return Err(invalid(format!("{n} input rows vs {ny} output rows")));
        }
        if !(state.jitter.is_finite() && state.jitter >= 0.0) {
            return Err(invalid(format!("jitter {} must be ≥ 0", state.jitter)));
        }
        let noise = match (
            state.row_groups.is_empty(),
            state.group_noise_vars.is_empty(),
        ) {
            (true, true) => NoiseGroups::single(n, state.kernel.noise_var),
            (false, false) => NoiseGroups {
                row_groups: state.row_groups,
                noise_vars: state.group_noise_vars,
            },
            _ => {
                return Err(invalid(
                    "row_groups and group_noise_vars must be given together".into(),
                ));
            }
        };
        noise
            .validate(n, state.kernel.noise_var)
            .map_err(|e| invalid(e.to_string()))?;
        Self::build(
            state.kernel,
            noise,
            &JitterPolicy::default(),
            Some(state.jitter),
            state.x_scaler,
            state.y_scaler,
            state.n_in,
            state.n_out,
            state.inputs_std,
            state.outputs_std,
        )
    }
}

impl Regressor for ExactGp {
    fn input_dim(&self) -> usize {
        self.n_in
    }

    fn output_dim(&self) -> usize {
        self.n_out
    }

    fn noise_var(&self) -> f64 {
        self.kernel.noise_var
    }

    fn predict(&self, x: &[f64], opts: PredictOptions) -> Result<Prediction, GpError> {
        let rows = check_query(x, self.n_in)?;
        let (d, m) = (self.n_in, self.n_out);
        let n = self.rows();
        let mut out = Prediction {
            rows,
            n_in: d,
            n_out: m,
            mean: vec![0.0; rows * m],
            variance: vec![0.0; rows * m],
            jacobian: opts.jacobian.then(|| vec![0.0; rows * m * d]),
        };
        if rows == 0 {
            return Ok(out);
        }
        // K* as an n × rows matrix; its columns are solved against L in one call.
        let mut kstar = Mat::<f64>::zeros(n, rows);
        let mut z = vec![0.0; d];
        let mut k = vec![0.0; n];
        let mut mean = vec![0.0; m];
        let mut jac = vec![0.0; m * d];
        for r in 0..rows {
            self.standardized_mean(
                &x[r * d..(r + 1) * d],
                &mut z,
                &mut k,
                &mut mean,
                opts.jacobian.then_some(&mut jac[..]),
            );
            for (i, ki) in k.iter().enumerate() {
                kstar[(i, r)] = *ki;
            }
            emit_raw(
                &mut out,
                r,
                &mean,
                0.0,
                opts.jacobian.then_some(&jac[..]),
                &self.x_scaler,
                &self.y_scaler,
            );
        }
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(
            self.chol.as_ref(),
            kstar.as_mut(),
            Par::Seq,
        );
        for r in 0..rows {
            let mut v = self.kernel.signal_var;
            for i in 0..n {
                v -= kstar[(i, r)] * kstar[(i, r)];
            }
            let mut v = v.max(0.0);
            if opts.include_noise {
                v += self.kernel.noise_var;
            }
            for j in 0..m {
                let s = self.y_scaler.scale[j];
                out.variance[r * m + j] = v * s * s;
            }
        }
        Ok(out)
    }
}
