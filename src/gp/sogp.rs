//! Sparse online Gaussian process (Csató & Opper, *Sparse on-line Gaussian processes*, 2002).
//!
//! The posterior over f after t samples is that of Csató & Opper, parameterized by a set of
//! basis vectors (BV) b_1..b_B (standardized inputs), a weight matrix α (B × m, one column per
//! output) and a symmetric B × B matrix C shared by all outputs:
//!
//! m_j(z) = Σ_i α_ij k(z, b_i),  σ²(z) = k(z, z) + k_zᵀ C k_z  (latent),
//!
//! with Q = K_BB⁻¹. **It is not stored that way.** On smooth data with long length scales
//! (the WAM's forward kinematics) K_BB is singular to working precision after a few BVs, the
//! entries of Q and C grow like its condition number, and σ_z² = k** + kᵀCk or
//! γ = k** − kᵀQk are then differences of huge numbers: a recursively updated Q and C lose
//! positive definiteness within tens of samples and the predictions turn NaN. Instead:
//!
//! * L, the lower **Cholesky factor of K_BB** (K_BB = L Lᵀ), is maintained: a new BV appends
//!   the row [wᵀ, √γ] with w = L⁻¹k (forward substitution, backward stable), a deletion
//!   re-triangularizes with Givens rotations, and after every `refresh_every` deletions it is
//!   recomputed from the basis vectors (appends are exact Cholesky rows; only the rotations
//!   accumulate rounding);
//! * the posterior lives in **whitened coordinates** u = L⁻¹ f_B (prior N(0, I)): mean β
//!   (B × m) and covariance Σ̃ (0 ≼ Σ̃ ≼ I, lower triangle stored). Then
//!   γ = k** − ‖w‖², m_j(z) = wᵀβ_j, σ²(z) = γ + wᵀΣ̃w, and every quantity is O(1);
//! * α = L⁻ᵀβ and diag(Q + C) = diag(L⁻ᵀΣ̃L⁻¹) are maintained for the deletion scores:
//!   α is recomputed by every update (one back substitution with [v, β], which the update
//!   needs anyway), diag(Q + C) is updated by r s² and one entry every second update is
//!   recomputed exactly in turn, and both are recomputed at each refresh; C = L⁻ᵀ(Σ̃ − I)L⁻¹ and Q are
//!   formed only for snapshots.
//! * A one-row prediction leaves k and w of its input in a small cache, and an update at
//!   that same input (what a control loop does next) starts from them, so the pair costs one
//!   kernel vector and one forward substitution, plus the prediction's quadratic form wᵀΣ̃w
//!   (over Σ̃'s lower triangle) and the update's product v = Σ̃w.
//!
//! **Update** with a sample (z, y) (standardized), k = k(B, z), k** = σ_f², w = L⁻¹k:
//! novelty γ = k** − ‖w‖² (clamped at ≥ 0), σ_z² = γ + wᵀΣ̃w,
//! q_j = (y_j − wᵀβ_j)/(σ_n² + σ_z²), r = −1/(σ_n² + σ_z²).
//! σ_n² is the sample's own noise variance: the kernel's for the model's own samples
//! ([`Sogp::update`], and online learning), a training group's for transferred ones
//! ([`Sogp::update_with_noise`], [`SogpParams::fit_grouped_with`]): a noisier sample moves the
//! posterior less (DESIGN §3, transferred rows are evidence, not truth). The noise is absorbed
//! into the posterior; nothing of it is stored.
//! * γ > tol·σ_f² (**full update**, z becomes a BV): L ← [L 0; wᵀ √γ], β ← [β; 0],
//!   Σ̃ ← [Σ̃ 0; 0 1] (the new coordinate has its prior), w ← [w; √γ];
//! * otherwise (**projection update**) the basis is unchanged;
//!
//! then, with v = Σ̃w: β ← β + v qᵀ, Σ̃ ← Σ̃ + r v vᵀ (a Kalman step: the posterior of u given
//! the projected observation, so Σ̃ stays a covariance). In Csató–Opper terms s = L⁻ᵀv equals
//! Ck + Qk (projection) or [Ck; 1] (full update), and α ← α + s qᵀ, C ← C + r s sᵀ.
//!
//! **Deletion** when B exceeds the capacity: the BV with the lowest score
//! ε_i = ‖α_i‖² / (Q_ii + C_ii) (α_i the i-th row, summed over outputs) is removed. The
//! Csató–Opper equations (q* = Q_ii, c* = C_ii, Q*, C* the rest of the i-th columns, α* the
//! i-th row: α̂ = α − Q* α*/q*, Ĉ = C + c* Q*Q*ᵀ/q*² − (Q*C*ᵀ + C*Q*ᵀ)/q*, Q̂ = Q − Q*Q*ᵀ/q*)
//! are, in whitened coordinates, a marginalization: once BV i is last in the factor's order,
//! its own coordinate is dropped from β and Σ̃ ([`Sogp::delete_basis_vector`]). If the
//! lowest-scoring BV is the one just added, add-then-delete equals the projection update.
//! Deleting a BV that carries no information (α_i = 0, C_i· = 0) restores the previous state,
//! and with unlimited capacity and tolerance ~0 every sample is a full update, so
//! α = (K + σ_n² I)⁻¹ Y and C = −(K + σ_n² I)⁻¹: the exact GP.
//!
//! Every step is O(B²): forward/back substitutions with L, one product with Σ̃, rank-one
//! updates, and for a deletion B − i Givens rotations on L and Σ̃.

use faer::{Mat, Side};

use crate::gp::dense::{
    Lower, Square, backward_solve, backward_solve_x4, forward_solve, forward_solve_from, mat_vec,
    quad_form_from,
};
use crate::gp::error::{GpError, check_finite};
use crate::gp::kernel::{
    Dataset, NOISE_VAR_MAX, PredictOptions, Prediction, SeArdParams, check_query, dot,
    expansion_jacobian, kernel_vector, se,
};
use crate::gp::noise::NoiseGroups;
use crate::gp::scale::Standardizer;
use crate::gp::{OnlineRegressor, Regressor, emit_raw};
use crate::work::Work;

/// Budget and numerical settings of the sparse GP.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SogpSettings {
    /// Maximum number of basis vectors (≥ 1; `usize::MAX` = unlimited).
    pub capacity: usize,
    /// Full update when γ > `novelty_tol`·σ_f², projection update otherwise (the threshold
    /// is never below 1e-12·σ_f², the smallest pivot the Cholesky factor accepts).
    pub novelty_tol: f64,
    /// Recompute the Cholesky factor of K_BB from the basis vectors (and α, diag(Q + C) from
    /// it) after every this many deletions of a BV other than the one just added (0 = never).
    /// O(B³) when it happens. Those deletions are the only updates that perturb the factor
    /// (Givens rotations): appending a BV adds the exact Cholesky row, deleting it again drops
    /// that row, every update recomputes α = L⁻ᵀβ and every second one re-anchors an entry of
    /// diag(Q + C), so a model below its budget never pauses for a refresh.
    pub refresh_every: usize,
    /// Floor on the noise variance used by the updates (standardized units), default 1e-6.
    /// Each Kalman step on Σ̃ amplifies rounding by about σ_f²/σ_n², so the floor bounds that
    /// amplification. The effective σ_n² = max(kernel.noise_var, min_noise_var) is what
    /// [`Regressor::noise_var`] reports.
    pub min_noise_var: f64,
}

impl SogpSettings {
    /// `capacity` BVs, tolerance 1e-6, refresh after every 256 deletions.
    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            capacity,
            novelty_tol: 1e-6,
            refresh_every: 256,
            min_noise_var: 1e-6,
        }
    }

    /// Unlimited capacity and tolerance 1e-12: reproduces the exact GP.
    pub fn unlimited() -> Self {
        Self {
            capacity: usize::MAX,
            novelty_tol: 1e-12,
            refresh_every: 256,
            min_noise_var: 1e-6,
        }
    }

    fn validate(&self) -> Result<(), GpError> {
        if self.capacity == 0 {
            return Err(GpError::ZeroCapacity);
        }
        // γ/σ_f² is a conditional variance over the prior one, so it lies in [0, 1]: a
        // tolerance of 1 or more would never take a basis vector, and the model would learn
        // nothing from any sample.
        if !(self.novelty_tol.is_finite() && (0.0..1.0).contains(&self.novelty_tol)) {
            return Err(GpError::InvalidParameter {
                name: "novelty_tol",
                reason: format!(
                    "must be in [0, 1) (novelty is relative to σ_f² and never exceeds 1, so a \
                     tolerance of 1 or more keeps no basis vector), got {}",
                    self.novelty_tol
                ),
            });
        }
        if !(self.min_noise_var.is_finite() && self.min_noise_var >= 0.0) {
            return Err(GpError::InvalidParameter {
                name: "min_noise_var",
                reason: format!("must be finite and ≥ 0, got {}", self.min_noise_var),
            });
        }
        Ok(())
    }
}

/// Hyperparameters (frozen kernel) and settings of a sparse GP.
#[derive(Debug, Clone, PartialEq)]
pub struct SogpParams {
    pub kernel: SeArdParams,
    pub settings: SogpSettings,
}

/// Rows [`SogpParams::fit_with`] streams between two looks at its [`Work`] handle (at
/// capacity 1200 a row costs about 10 µs, so a few tens of milliseconds).
pub const FIT_CHECK_ROWS: usize = 2048;

impl SogpParams {
    /// An empty model with given standardizers (e.g. [`Standardizer::identity`] or fitted on a
    /// first batch), ready for [`Sogp::update`].
    pub fn empty(&self, x_scaler: Standardizer, y_scaler: Standardizer) -> Result<Sogp, GpError> {
        Sogp::new(self, x_scaler, y_scaler)
    }

    /// Batch training: fits the standardizers on `data` (one pass), then streams its rows
    /// through [`Sogp::update`] in order.
    pub fn fit(&self, data: &Dataset<'_>) -> Result<Sogp, GpError> {
        self.fit_with(data, &Work::none())
    }

    /// [`SogpParams::fit`] that reports the rows streamed to `work` and stops with
    /// [`GpError::Cancelled`] within [`FIT_CHECK_ROWS`] rows of `work` being cancelled.
    pub fn fit_with(&self, data: &Dataset<'_>, work: &Work) -> Result<Sogp, GpError> {
        self.fit_streaming(data, None, work)
    }

    /// [`SogpParams::fit_with`] with a noise variance per row group: row i is learned by
    /// [`Sogp::update_with_noise`] with its group's σ²_{g(i)} (group 0's must be the kernel's
    /// `noise_var`, which the model keeps for prediction and online learning).
    pub fn fit_grouped_with(
        &self,
        data: &Dataset<'_>,
        noise: &NoiseGroups,
        work: &Work,
    ) -> Result<Sogp, GpError> {
        noise.validate(data.rows, self.kernel.noise_var)?;
        self.fit_streaming(data, Some(noise), work)
    }

    fn fit_streaming(
        &self,
        data: &Dataset<'_>,
        noise: Option<&NoiseGroups>,
        work: &Work,
    ) -> Result<Sogp, GpError> {
        if data.rows == 0 {
            return Err(GpError::EmptyData);
        }
        let xs = Standardizer::fit_named("inputs", data.x, data.n_in)?;
        let ys = Standardizer::fit_named("outputs", data.y, data.n_out)?;
        let mut model = Sogp::new(self, xs, ys)?;
        let (d, m) = (data.n_in, data.n_out);
        for (block, (x, y)) in data
            .x
            .chunks(FIT_CHECK_ROWS * d)
            .zip(data.y.chunks(FIT_CHECK_ROWS * m))
            .enumerate()
        {
            if work.is_cancelled() {
                return Err(GpError::Cancelled);
            }
            match noise {
                None => model.update_batch(x, y)?,
                Some(noise) => {
                    let first = block * FIT_CHECK_ROWS;
                    for (i, (xr, yr)) in x.chunks_exact(d).zip(y.chunks_exact(m)).enumerate() {
                        model.update_with_noise(xr, yr, noise.row_noise(first + i))?;
                    }
                }
            }
            let done = (block * FIT_CHECK_ROWS + x.len() / d).min(data.rows);
            work.report(
                done as f64 / data.rows as f64,
                format!("sparse GP: {done} of {} rows", data.rows),
            );
        }
        Ok(model)
    }
}

/// What an update did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UpdateKind {
    /// Full update: the sample became a basis vector.
    Added,
    /// Full update followed by the deletion of the lowest-scoring BV (possibly the new one).
    AddedAndDeleted,
    /// Projection update: the BV set is unchanged.
    Projected,
}

/// Health figures of a sparse GP (see [`Sogp::invariants`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Invariants {
    pub size: usize,
    pub capacity: usize,
    /// max |Σ̃_ij − Σ̃_ji| of the whitened posterior covariance (C = L⁻ᵀ(Σ̃ − I)L⁻¹), as read
    /// by the model: 0 by construction (one triangle stored).
    pub asymmetry_c: f64,
    /// max |Q_ij − Q_ji|: 0, Q = L⁻ᵀL⁻¹ is never stored (only its Cholesky factor).
    pub asymmetry_q: f64,
    /// min_i (Q_ii + C_ii), which must stay > 0 (+∞ when empty).
    pub min_q_plus_c: f64,
}

/// Runs `f` in a function compiled for AVX2 when the CPU has it, so that the O(B²) loops
/// inlined into `f` use 4-wide vectors. Only the vector width changes: Rust does not contract
/// a·b + c into FMAs and every reduction order is fixed in the code, so the results are bit
/// for bit those of the baseline (SSE2) build.
#[inline(always)]
fn with_simd<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        fn avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { avx2(f) };
        }
    }
    f()
}

/// k and w = L⁻¹k of the last one-row prediction, at its standardized input `z`, for an
/// update at the same input (a control loop predicts at the state it will learn at
/// next). Valid while the model is unchanged: every mutation clears it. A clone starts empty.
/// The buffers stay allocated between steps; `valid` says whether they hold a projection.
#[derive(Default)]
struct StepCache(std::sync::Mutex<Projection>);

#[derive(Default)]
struct Projection {
    valid: bool,
    z: Vec<f64>,
    k: Vec<f64>,
    w: Vec<f64>,
    /// Scratch of a one-row prediction (standardized mean and Jacobian).
    mean: Vec<f64>,
    jac: Vec<f64>,
}

impl Clone for StepCache {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl std::fmt::Debug for StepCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("StepCache")
    }
}

impl StepCache {
    /// Drops the cached projection (the model is about to change).
    #[inline]
    fn clear(&mut self) {
        if let Ok(c) = self.0.get_mut() {
            c.valid = false;
        }
    }
}

/// A fitted (and still learning) sparse online GP.
///
/// Internally the posterior is kept in **whitened** coordinates: with L the lower Cholesky
/// factor of K_BB (K_BB = L Lᵀ), f_B = L u and u has prior N(0, I); the posterior over u is
/// N(β, Σ̃). For an input z with k = k(B, z) and w = L⁻¹ k:
/// γ = k** − ‖w‖², m_j(z) = wᵀβ_j, σ²(z) = γ + wᵀΣ̃w.
/// Every entry of w, β and Σ̃ is O(1) whatever the conditioning of K_BB (0 ≼ Σ̃ ≼ I), which is
/// what keeps the recursion finite when K_BB is nearly singular. The Csató–Opper quantities
/// are α = K_BB⁻¹ m_B = L⁻ᵀβ, Q = K_BB⁻¹ = L⁻ᵀL⁻¹ and C = L⁻ᵀ(Σ̃ − I)L⁻¹ (so Q + C =
/// L⁻ᵀΣ̃L⁻¹ ≽ 0); α and diag(Q + C) are maintained for the deletion scores.
#[derive(Debug, Clone)]
pub struct Sogp {
    kernel: SeArdParams,
    inv_l2: Vec<f64>,
    noise: f64,
    settings: SogpSettings,
    x_scaler: Standardizer,
    y_scaler: Standardizer,
    n_in: usize,
    n_out: usize,
    basis: Vec<f64>,
    /// Lower Cholesky factor of K_BB (stored by columns).
    l: Lower,
    /// Whitened mean β (B × n_out).
    beta: Vec<f64>,
    /// Whitened posterior covariance Σ̃ (lower triangle).
    sigma: Square,
    /// α = L⁻ᵀβ (B × n_out), maintained (recomputed at each refresh).
    alpha: Vec<f64>,
    /// diag(Q + C), maintained (recomputed at each refresh).
    p_diag: Vec<f64>,
    since_refresh: usize,
    /// Whether a due refresh waits for [`Sogp::refresh_if_due`] (runtime only, not in the
    /// state): see [`Sogp::set_refresh_deferred`].
    refresh_deferred: bool,
    samples_seen: u64,
    last_refresh_jitter: f64,
    /// The deletion score the latest update re-anchored (runtime only, not in the state).
    last_reanchored: Option<usize>,
    // Scratch buffers (not part of the state).
    z: Vec<f64>,
    k: Vec<f64>,
    w: Vec<f64>,
    v: Vec<f64>,
    s: Vec<f64>,
    e: Vec<f64>,
    qv: Vec<f64>,
    t1: Vec<f64>,
    t2: Vec<f64>,
    /// Right-hand sides [v, β] (column by column, padded to a multiple of 4 columns) of the
    /// combined back substitution.
    rhs: Vec<f64>,
    /// Givens rotations of a deletion.
    rot: Vec<(f64, f64)>,
    /// The deleted BV's row of α.
    a_star: Vec<f64>,
    cache: StepCache,
}

/// Plain-data snapshot of a [`Sogp`]; [`Sogp::from_state`] rebuilds it exactly.
///
/// `alpha`, `c` and `q` are the Csató–Opper parameters (α, C, Q = K_BB⁻¹), derived from the
/// whitened representation in `chol`, `beta`, `sigma` and `p_diag`. A snapshot whose whitened
/// fields are empty (an older snapshot) is rebuilt from `basis`, `alpha` and `c` instead,
/// which is exact in exact arithmetic but loses accuracy when K_BB is ill-conditioned.
#[derive(Debug, Clone, PartialEq)]
pub struct SogpState {
    pub kernel: SeArdParams,
    pub settings: SogpSettings,
    pub x_scaler: Standardizer,
    pub y_scaler: Standardizer,
    pub n_in: usize,
    pub n_out: usize,
    /// Standardized basis vectors, B × n_in.
    pub basis: Vec<f64>,
    /// B × n_out.
    pub alpha: Vec<f64>,
    /// B × B.
    pub c: Vec<f64>,
    /// B × B, Q = K_BB⁻¹.
    pub q: Vec<f64>,
    /// Deletions with rotations since the last refresh (see [`SogpSettings::refresh_every`]).
    pub updates_since_refresh: usize,
    pub samples_seen: u64,
    /// B × B, lower Cholesky factor L of K_BB (zeros above the diagonal); empty = rebuild.
    pub chol: Vec<f64>,
    /// B × n_out, whitened mean β = Lᵀα.
    pub beta: Vec<f64>,
    /// B × B, whitened posterior covariance Σ̃ = I + LᵀCL.
    pub sigma: Vec<f64>,
    /// B, diag(Q + C) as maintained for the deletion scores.
    pub p_diag: Vec<f64>,
}

impl Sogp {
    fn new(
        params: &SogpParams,
        x_scaler: Standardizer,
        y_scaler: Standardizer,
    ) -> Result<Self, GpError> {
        params.settings.validate()?;
        let n_in = params.kernel.dim();
        if n_in == 0 {
            return Err(GpError::DimensionMismatch {
                what: "length_scales",
                expected: 1,
                got: 0,
            });
        }
        params.kernel.validate(n_in)?;
        x_scaler.validate(n_in)?;
        let n_out = y_scaler.width();
        if n_out == 0 {
            return Err(GpError::DimensionMismatch {
                what: "outputs",
                expected: 1,
                got: 0,
            });
        }
        y_scaler.validate(n_out)?;
        Ok(Self {
            inv_l2: params.kernel.inv_sq_lengths(),
            noise: params.kernel.noise_var.max(params.settings.min_noise_var),
            kernel: params.kernel.clone(),
            settings: params.settings,
            x_scaler,
            y_scaler,
            n_in,
            n_out,
            basis: Vec::new(),
            l: Lower::default(),
            beta: Vec::new(),
            sigma: Square::default(),
            alpha: Vec::new(),
            p_diag: Vec::new(),
            since_refresh: 0,
            refresh_deferred: false,
            samples_seen: 0,
            last_refresh_jitter: 0.0,
            last_reanchored: None,
            z: vec![0.0; n_in],
            k: Vec::new(),
            w: Vec::new(),
            v: Vec::new(),
            s: Vec::new(),
            e: Vec::new(),
            qv: vec![0.0; n_out],
            t1: Vec::new(),
            t2: Vec::new(),
            rhs: Vec::new(),
            rot: Vec::new(),
            a_star: vec![0.0; n_out],
            cache: StepCache::default(),
        })
    }

    /// Number of basis vectors.
    pub fn len(&self) -> usize {
        self.l.n()
    }

    /// True when no basis vector has been added yet.
    pub fn is_empty(&self) -> bool {
        self.l.n() == 0
    }

    /// Settings in force.
    pub fn settings(&self) -> &SogpSettings {
        &self.settings
    }

    /// The frozen kernel hyperparameters.
    pub fn kernel(&self) -> &SeArdParams {
        &self.kernel
    }

    /// Input and output standardizers.
    pub fn scalers(&self) -> (&Standardizer, &Standardizer) {
        (&self.x_scaler, &self.y_scaler)
    }

    /// Deletions (of a BV other than the one just added) since the last refresh; it runs when
    /// this reaches [`SogpSettings::refresh_every`], and then reads 0.
    pub fn deletions_since_refresh(&self) -> usize {
        self.since_refresh
    }

    /// Samples learned so far.
    pub fn samples_seen(&self) -> u64 {
        self.samples_seen
    }

    /// Defers the O(B³) [`Sogp::refresh`] out of [`Sogp::update`]: with `on`, an update
    /// that makes a refresh due leaves it for the caller to run with [`Sogp::refresh_if_due`]
    /// when it is idle (a control loop between ticks, the Learn stream after its answer has
    /// gone out), so the refresh never lands on the step that made it due. An update still
    /// refreshes by itself once `2 × refresh_every` deletions have passed without one.
    pub fn set_refresh_deferred(&mut self, on: bool) {
        self.refresh_deferred = on;
    }

    /// Whether `refresh_every` deletions have passed since the last refresh.
    pub fn refresh_due(&self) -> bool {
        self.settings.refresh_every > 0 && self.since_refresh >= self.settings.refresh_every
    }

    /// Runs [`Sogp::refresh`] if it is due; returns whether it ran.
    pub fn refresh_if_due(&mut self) -> Result<bool, GpError> {
        if !self.refresh_due() {
            return Ok(false);
        }
        self.refresh()?;
        Ok(true)
    }

    /// Jitter used by the last refresh (always 0: a K_BB that needs jitter keeps its
    /// incrementally maintained factor instead).
    pub fn last_refresh_jitter(&self) -> f64 {
        self.last_refresh_jitter
    }

    /// The index whose deletion score the latest update re-anchored (O((B − i)²) work; every
    /// second update does one), or `None` if it re-anchored none. For latency breakdowns.
    pub fn last_reanchored(&self) -> Option<usize> {
        self.last_reanchored
    }

    /// Standardized basis vectors (B × n_in).
    pub fn basis_std(&self) -> &[f64] {
        &self.basis
    }

    /// Smallest pivot L_ii² of the Cholesky factor of K_BB, relative to σ_f² (+∞ when empty):
    /// a conditioning figure, ≥ the effective novelty threshold whenever no deletion reordered
    /// the basis.
    pub fn min_relative_pivot(&self) -> f64 {
        (0..self.len())
            .map(|i| {
                let d = self.l.diag(i);
                d * d / self.kernel.signal_var
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// The novelty threshold γ_min: a sample with γ > γ_min becomes a basis vector. It is
    /// `novelty_tol`·σ_f², but never below 1e-12·σ_f² (a smaller pivot would make the
    /// Cholesky factor of K_BB singular to working precision).
    fn novelty_threshold(&self) -> f64 {
        self.settings.novelty_tol.max(1e-12) * self.kernel.signal_var
    }

    fn resize_scratch(&mut self) {
        let b = self.len() + 1;
        for v in [
            &mut self.k,
            &mut self.w,
            &mut self.v,
            &mut self.s,
            &mut self.e,
            &mut self.t1,
            &mut self.t2,
        ] {
            if v.len() < b {
                v.resize(b, 0.0);
            }
        }
        if self.rot.len() < b {
            self.rot.resize(b, (1.0, 0.0));
        }
    }

    /// k = k(B, z) and w = L⁻¹k for the standardized `z` (the one code path of both a
    /// prediction and an update, so that a cached projection equals a fresh one bit for bit).
    #[inline(always)]
    fn fill_whitened(&self, z: &[f64], k: &mut [f64], w: &mut [f64]) {
        kernel_vector(self.kernel.signal_var, &self.inv_l2, &self.basis, z, k);
        w.copy_from_slice(k);
        forward_solve(&self.l, w);
    }

    /// [`Sogp::fill_whitened`], then v = Σ̃w (what an update needs beyond a prediction).
    #[inline(always)]
    fn fill_projection(&self, z: &[f64], k: &mut [f64], w: &mut [f64], v: &mut [f64]) {
        self.fill_whitened(z, k, w);
        mat_vec(&self.sigma, w, v);
    }

    /// For the standardized `self.z`: k = k(B, z), w = L⁻¹k, v = Σ̃w; returns (σ_z², γ) with
    /// γ = k** − ‖w‖² and σ_z² = γ + wᵀΣ̃w, each clamped at ≥ 0.
    /// If the last one-row prediction was at this `z` and the model has not changed since,
    /// its k and w are taken from the cache (computed by the same code, so bit for bit).
    #[inline(always)]
    fn project(&mut self) -> (f64, f64) {
        self.resize_scratch();
        let b = self.len();
        let hit = match self.cache.0.get_mut() {
            Ok(p) if p.valid && p.z == self.z && p.w.len() == b => {
                p.valid = false;
                self.k[..b].copy_from_slice(&p.k);
                self.w[..b].copy_from_slice(&p.w);
                // The prediction left v out (its variance is the quadratic form wᵀΣ̃w, half
                // the work of Σ̃w); computed here as `fill_projection` computes it.
                mat_vec(&self.sigma, &self.w[..b], &mut self.v[..b]);
                true
            }
            _ => false,
        };
        if !hit {
            let (mut k, mut w, mut v) = (
                std::mem::take(&mut self.k),
                std::mem::take(&mut self.w),
                std::mem::take(&mut self.v),
            );
            self.fill_projection(&self.z, &mut k[..b], &mut w[..b], &mut v[..b]);
            (self.k, self.w, self.v) = (k, w, v);
        }
        let ww = dot(&self.w[..b], &self.w[..b]);
        let wsw = dot(&self.w[..b], &self.v[..b]).max(0.0);
        let gamma = (self.kernel.signal_var - ww).max(0.0);
        (gamma + wsw, gamma)
    }

    /// Appends the standardized `self.z` as a BV with zero weight (β and α rows 0, Σ̃'s new
    /// row and column those of the prior, e_B), L ← [L 0; wᵀ √γ]; then w ← [w; √γ] and
    /// v ← [v; √γ] are the whitened kernel vector and Σ̃w of z in the grown basis. Needs
    /// `project` first. diag(Q) grows by ê²/γ (ê = Q k = L⁻ᵀw), the new entry is 1/γ.
    fn append_bv(&mut self, gamma: f64) {
        with_simd(
            #[inline(always)]
            || self.append_bv_inner(gamma),
        )
    }

    #[inline(always)]
    fn append_bv_inner(&mut self, gamma: f64) {
        self.cache.clear();
        let b = self.len();
        self.e[..b].copy_from_slice(&self.w[..b]);
        backward_solve(&self.l, &mut self.e[..b]);
        for (p, e) in self.p_diag.iter_mut().zip(&self.e[..b]) {
            *p += e * e / gamma;
        }
        self.p_diag.push(1.0 / gamma);
        self.basis.extend_from_slice(&self.z);
        self.alpha.extend(std::iter::repeat_n(0.0, self.n_out));
        self.beta.extend(std::iter::repeat_n(0.0, self.n_out));
        let sg = gamma.sqrt();
        self.l.grow(self.settings.capacity);
        self.sigma.grow(self.settings.capacity);
        for c in 0..b {
            self.l.set(b, c, self.w[c]);
        }
        self.l.set(b, b, sg);
        self.sigma.row_mut(b)[b] = 1.0;
        self.w[b] = sg;
        self.v[b] = sg;
    }

    /// Learns one raw sample.
    ///
    /// With v = Σ̃w (w, v of the grown basis after a full update), σ_z² = γ + wᵀΣ̃w,
    /// q = (y − wᵀβ)/(σ_n² + σ_z²), r = −1/(σ_n² + σ_z²):
    /// β ← β + v qᵀ, Σ̃ ← Σ̃ + r v vᵀ (a Kalman update, so 0 ≼ Σ̃ ≼ I is kept), and with
    /// s = L⁻ᵀv (the Csató–Opper s = Ck + ê or [Ck; 1]) α ← α + s qᵀ, diag(Q + C) += r s².
    /// Over the budget, the BV with the lowest score is deleted; if that is the new one, the
    /// result is the projection update and `Projected` is returned.
    pub fn update(&mut self, x: &[f64], y: &[f64]) -> Result<UpdateKind, GpError> {
        let noise = self.noise;
        with_simd(
            #[inline(always)]
            || self.update_inner(x, y, noise),
        )
    }

    /// [`Sogp::update`] for a sample with its own noise variance σ² (standardized units, in
    /// (0, 1e4]): q = (y − m)/(σ² + σ_z²), r = −1/(σ² + σ_z²), with σ² floored at
    /// `min_noise_var` like the kernel's. `update_with_noise(x, y, kernel.noise_var)` is
    /// `update(x, y)` bit for bit. The model's own noise ([`Regressor::noise_var`]) is
    /// unchanged: later [`Sogp::update`]s use it.
    pub fn update_with_noise(
        &mut self,
        x: &[f64],
        y: &[f64],
        noise_var: f64,
    ) -> Result<UpdateKind, GpError> {
        if !(noise_var.is_finite() && noise_var > 0.0 && noise_var <= NOISE_VAR_MAX) {
            return Err(GpError::InvalidParameter {
                name: "noise_var",
                reason: format!(
                    "must be in (0, {NOISE_VAR_MAX:e}] (standardized units), got {noise_var:e}"
                ),
            });
        }
        let noise = noise_var.max(self.settings.min_noise_var);
        with_simd(
            #[inline(always)]
            || self.update_inner(x, y, noise),
        )
    }

    #[inline(always)]
    fn update_inner(&mut self, x: &[f64], y: &[f64], noise: f64) -> Result<UpdateKind, GpError> {
        if x.len() != self.n_in {
            return Err(GpError::DimensionMismatch {
                what: "input",
                expected: self.n_in,
                got: x.len(),
            });
        }
        if y.len() != self.n_out {
            return Err(GpError::DimensionMismatch {
                what: "output",
                expected: self.n_out,
                got: y.len(),
            });
        }
        check_finite("input", x)?;
        check_finite("output", y)?;
        let mut z = std::mem::take(&mut self.z);
        self.x_scaler.apply_into(x, &mut z);
        self.z = z;
        let (var_z, gamma) = self.project();
        let b = self.len();
        let m = self.n_out;
        // σ_n² > 0, so the denominator is bounded away from 0.
        let denom = noise + var_z;
        let r = -1.0 / denom;
        for j in 0..m {
            let yj = (y[j] - self.y_scaler.mean[j]) / self.y_scaler.scale[j];
            let mj: f64 = (0..b).map(|i| self.w[i] * self.beta[i * m + j]).sum();
            self.qv[j] = (yj - mj) / denom;
        }
        let full = gamma > self.novelty_threshold();
        let n = if full {
            self.append_bv(gamma);
            b + 1
        } else {
            b
        };
        self.kalman_step(n, r);
        let mut kind = if full {
            UpdateKind::Added
        } else {
            UpdateKind::Projected
        };
        if self.len() > self.settings.capacity {
            let worst = self.lowest_score();
            kind = if worst == self.len() - 1 {
                UpdateKind::Projected
            } else {
                UpdateKind::AddedAndDeleted
            };
            // Only a deletion with rotations perturbs the factor (deleting the BV just added
            // drops its exact row; appending a BV adds the exact Cholesky row), and α is
            // recomputed by every update.
            if worst != self.len() - 1 {
                self.since_refresh += 1;
            }
            self.delete_index(worst);
        }
        self.reanchor_p_diag();
        self.samples_seen += 1;
        // A deferred refresh still runs here once twice its interval has passed, so the
        // rotations' drift stays bounded when the caller never finds the time.
        let due_at = if self.refresh_deferred { 2 } else { 1 };
        if self.settings.refresh_every > 0
            && self.since_refresh >= self.settings.refresh_every.saturating_mul(due_at)
        {
            self.refresh()?;
        }
        Ok(kind)
    }

    /// β += v qᵀ, Σ̃ += r v vᵀ, s = L⁻ᵀv, α += s qᵀ, diag(Q + C) += r s² over the first `n`
    /// coordinates (`self.v`, `self.qv` set).
    ///
    /// s and α come from one back substitution with the 1 + n_out right-hand sides [v, β]
    /// (one pass over L with the right-hand sides in the four lanes, for 3 outputs), so
    /// α = L⁻ᵀβ is exact after every update rather than accumulated; diag(Q + C) += r s² is
    /// re-anchored one entry every second update ([`Sogp::reanchor_p_diag`]).
    #[inline(always)]
    fn kalman_step(&mut self, n: usize, r: f64) {
        self.cache.clear();
        if n == 0 {
            // No basis vectors: nothing holds the sample's information (and no blocks of
            // 4·n right-hand sides to solve).
            return;
        }
        let m = self.n_out;
        for i in 0..n {
            let vi = self.v[i];
            for j in 0..m {
                self.beta[i * m + j] += vi * self.qv[j];
            }
        }
        self.sigma.rank1(r, &self.v[..n]);
        // Σ̃ is a covariance: keep its diagonal ≥ 0 against rounding.
        for i in 0..n {
            let d = &mut self.sigma.lower_mut(i)[i];
            if *d < 0.0 {
                *d = 0.0;
            }
        }
        // Right-hand sides t = 0..=m: [v, β_1, …, β_m], in groups of four interleaved by row
        // (group g holds t = 4g..4g + 4 at rhs[g·4n + 4i + t − 4g]; missing ones are zero).
        let groups = (m + 1).div_ceil(4);
        self.rhs.clear();
        self.rhs.resize(groups * 4 * n, 0.0);
        for (i, (row, b)) in self.rhs[..4 * n]
            .chunks_exact_mut(4)
            .zip(self.beta.chunks_exact(m))
            .enumerate()
        {
            row[0] = self.v[i];
            for (x, bj) in row[1..].iter_mut().zip(b) {
                *x = *bj;
            }
        }
        for t in 4..=m {
            let (g, k) = (t / 4, t % 4);
            for (i, b) in self.beta.chunks_exact(m).enumerate() {
                self.rhs[g * 4 * n + 4 * i + k] = b[t - 1];
            }
        }
        for block in self.rhs.chunks_exact_mut(4 * n) {
            backward_solve_x4(&self.l, block);
        }
        for i in 0..n {
            let si = self.rhs[4 * i];
            self.s[i] = si;
            for j in 0..m {
                let t = j + 1;
                self.alpha[i * m + j] = self.rhs[(t / 4) * 4 * n + 4 * i + t % 4];
            }
            self.p_diag[i] += r * si * si;
        }
    }

    /// Recomputes diag(Q + C)_i = x_iᵀΣ̃x_i exactly, x_i = L⁻¹e_i (zero above i), at every
    /// second update for one index i in turn (O((B − i)²)), so that the incremental updates
    /// of the deletion scores never drift for more than 2B updates. A non-positive or non-finite
    /// result (rounding at a near-singular pivot) keeps the incremental value.
    #[inline(always)]
    fn reanchor_p_diag(&mut self) {
        let n = self.len();
        if n == 0 || self.samples_seen % 2 == 1 {
            self.last_reanchored = None;
            return;
        }
        let i = ((self.samples_seen / 2) % n as u64) as usize;
        self.reanchor_at(i);
        self.last_reanchored = Some(i);
    }

    /// diag(Q + C)_i ← x_iᵀΣ̃x_i, x_i = L⁻¹e_i, if that is positive and finite. O((B − i)²).
    #[inline(always)]
    fn reanchor_at(&mut self, i: usize) {
        let n = self.len();
        let x = &mut self.t1[..n];
        x[i..].iter_mut().for_each(|v| *v = 0.0);
        x[i] = 1.0;
        forward_solve_from(&self.l, x, i);
        let p = quad_form_from(&self.sigma, x, i);
        if p.is_finite() && p > 0.0 {
            self.p_diag[i] = p;
        }
    }

    /// Streams many rows through [`Sogp::update`].
    pub fn update_batch(&mut self, x: &[f64], y: &[f64]) -> Result<(), GpError> {
        let rows = crate::gp::error::check_rows("inputs", x, self.n_in)?;
        let ry = crate::gp::error::check_rows("outputs", y, self.n_out)?;
        if rows != ry {
            return Err(GpError::DimensionMismatch {
                what: "output rows",
                expected: rows,
                got: ry,
            });
        }
        for (xr, yr) in x.chunks_exact(self.n_in).zip(y.chunks_exact(self.n_out)) {
            self.update(xr, yr)?;
        }
        Ok(())
    }

    fn score(&self, i: usize) -> f64 {
        let m = self.n_out;
        let a2: f64 = self.alpha[i * m..(i + 1) * m].iter().map(|a| a * a).sum();
        a2 / self.p_diag[i].max(f64::MIN_POSITIVE)
    }

    /// Scores ε_i = ‖α_i‖² / (Q_ii + C_ii); returns the index of the smallest (the last one
    /// among ties).
    fn lowest_score(&self) -> usize {
        let mut best = (f64::INFINITY, self.len() - 1);
        for i in (0..self.len()).rev() {
            let score = self.score(i);
            if score < best.0 {
                best = (score, i);
            }
        }
        best.1
    }

    /// The deletion scores ε_i = ‖α_i‖² / (Q_ii + C_ii), one per BV.
    pub fn scores(&self) -> Vec<f64> {
        (0..self.len()).map(|i| self.score(i)).collect()
    }

    /// Removes BV `idx` (Csató–Opper deletion, see the module docs).
    ///
    /// In whitened coordinates the deletion is a marginalization: the rows of L are reordered
    /// so that BV `idx` comes last, Givens rotations G on adjacent columns make the factor
    /// lower-triangular again (u ← Gᵀu, so β ← Gᵀβ, Σ̃ ← GᵀΣ̃G), and the last coordinate, the
    /// only one BV `idx` has on its own, is dropped. α and diag(Q + C) follow the Csató–Opper
    /// equations with Q_{·i}/Q_ii = −K_rr⁻¹k_r = −L_r⁻ᵀl_r and (Q + C)_{·i} from the last
    /// column of the rotated Σ̃. O(B²).
    fn delete_index(&mut self, idx: usize) {
        with_simd(
            #[inline(always)]
            || self.delete_index_inner(idx),
        )
    }

    #[inline(always)]
    fn delete_index_inner(&mut self, idx: usize) {
        self.cache.clear();
        let n = self.len();
        let (d, m) = (self.n_in, self.n_out);
        self.resize_scratch();
        // L loses BV idx (t1 = its row as rotated, the factor's last row before the drop);
        // the whitened coordinates follow the same rotations.
        self.l.delete_row(idx, &mut self.t1, &mut self.rot);
        for p in idx..n - 1 {
            let (c, sn) = self.rot[p];
            if c == 1.0 && sn == 0.0 {
                continue;
            }
            // u ← Gᵀu on coordinates (p, p + 1).
            for j in 0..m {
                let (x, y) = (self.beta[p * m + j], self.beta[(p + 1) * m + j]);
                self.beta[p * m + j] = c * x + sn * y;
                self.beta[(p + 1) * m + j] = c * y - sn * x;
            }
        }
        self.sigma.rotate_sequence(idx, &self.rot[..n - 1]);
        let last = n - 1;
        let lii = self.t1[last];
        // L now holds L_r (order last); the factor's last row was t1 = [l_r, l_ii].
        // Two back substitutions in the lanes of one (rhs[4x], rhs[4x + 1]):
        // u = Q_{ri}/Q_ii = −L_r⁻ᵀ l_r, and (Q + C)_{·i} = L'⁻ᵀ Σ̃'_{·,last}/l_ii
        // (x = (Σ̃'_{·,last}/l_ii − l_r p*) before the solve, p* = Σ̃'_{last,last}/l_ii²).
        let pstar = self.sigma.at(last, last) / lii / lii;
        self.rhs.clear();
        self.rhs.resize(4 * last, 0.0);
        for (x, row) in self.rhs.chunks_exact_mut(4).enumerate() {
            row[0] = -self.t1[x];
            row[1] = self.sigma.at(x, last) / lii - self.t1[x] * pstar;
        }
        backward_solve_x4(&self.l, &mut self.rhs);
        for (x, row) in self.rhs.chunks_exact(4).enumerate() {
            self.t2[x] = row[0];
            self.e[x] = row[1];
        }
        // Remove BV idx from the BV-indexed arrays, then apply the Csató–Opper equations.
        self.a_star
            .copy_from_slice(&self.alpha[idx * m..(idx + 1) * m]);
        self.alpha.copy_within((idx + 1) * m.., idx * m);
        self.alpha.truncate(last * m);
        self.p_diag.remove(idx);
        self.basis.copy_within((idx + 1) * d.., idx * d);
        self.basis.truncate(last * d);
        for x in 0..last {
            let u = self.t2[x];
            for j in 0..m {
                self.alpha[x * m + j] -= u * self.a_star[j];
            }
            self.p_diag[x] += u * (pstar * u - 2.0 * self.e[x]);
        }
        self.beta.truncate(last * m);
        self.sigma.n = last;
    }

    /// Adds the raw input `x` as a basis vector **without** an observation (α_i = 0, the
    /// posterior is unchanged, only the representation grows).
    /// Fails if `x` is already spanned (γ ≤ novelty threshold) or the budget is full.
    pub fn insert_basis_vector(&mut self, x: &[f64]) -> Result<(), GpError> {
        if x.len() != self.n_in {
            return Err(GpError::DimensionMismatch {
                what: "input",
                expected: self.n_in,
                got: x.len(),
            });
        }
        check_finite("input", x)?;
        if self.len() >= self.settings.capacity {
            return Err(GpError::InvalidParameter {
                name: "capacity",
                reason: "basis-vector budget is full".into(),
            });
        }
        let mut z = std::mem::take(&mut self.z);
        self.x_scaler.apply_into(x, &mut z);
        self.z = z;
        let (_, gamma) = with_simd(
            #[inline(always)]
            || self.project(),
        );
        if gamma <= self.novelty_threshold() {
            return Err(GpError::InvalidParameter {
                name: "x",
                reason: format!("already spanned by the basis (γ = {gamma:e})"),
            });
        }
        self.append_bv(gamma);
        Ok(())
    }

    /// Deletes basis vector `index` with the Csató–Opper deletion equations.
    pub fn delete_basis_vector(&mut self, index: usize) -> Result<(), GpError> {
        if index >= self.len() {
            return Err(GpError::InvalidParameter {
                name: "index",
                reason: format!("{index} ≥ {} basis vectors", self.len()),
            });
        }
        self.delete_index(index);
        Ok(())
    }

    /// K_BB from the basis vectors.
    fn kbb(&self) -> Mat<f64> {
        let d = self.n_in;
        let b = self.basis.len() / d;
        let mut kbb = Mat::<f64>::zeros(b, b);
        for i in 0..b {
            kbb[(i, i)] = self.kernel.signal_var;
            for j in 0..i {
                let v = se(
                    self.kernel.signal_var,
                    &self.inv_l2,
                    &self.basis[i * d..(i + 1) * d],
                    &self.basis[j * d..(j + 1) * d],
                );
                kbb[(i, j)] = v;
                kbb[(j, i)] = v;
            }
        }
        kbb
    }

    /// Recomputes the Cholesky factor of K_BB from the basis vectors and moves β, Σ̃ into its
    /// coordinates (u ← T u, T = L_new⁻¹ L_old, orthogonal up to the drift being removed),
    /// then recomputes α = L⁻ᵀβ and diag(Q + C) = diag(L⁻ᵀΣ̃L⁻¹) exactly. If K_BB is not
    /// numerically positive definite, the incrementally maintained factor is kept. O(B³).
    pub fn refresh(&mut self) -> Result<(), GpError> {
        self.cache.clear();
        self.since_refresh = 0;
        let b = self.len();
        if b == 0 {
            return Ok(());
        }
        let m = self.n_out;
        let l_old = self.l_dense();
        if let Ok(llt) = self.kbb().llt(Side::Lower) {
            let l_new = llt.L().to_owned();
            let mut t = l_old;
            faer::linalg::triangular_solve::solve_lower_triangular_in_place(
                l_new.as_ref(),
                t.as_mut(),
                faer::Par::Seq,
            );
            let sig = self.sigma_dense();
            let ts = &t * &sig;
            let tst = &ts * t.transpose();
            let beta = faer::MatRef::from_row_major_slice(&self.beta, b, m);
            let tb = &t * beta;
            for i in 0..b {
                for j in 0..=i {
                    self.l.set(i, j, l_new[(i, j)]);
                }
                let row = self.sigma.row_mut(i);
                for (j, v) in row.iter_mut().enumerate() {
                    *v = 0.5 * (tst[(i, j)] + tst[(j, i)]);
                }
                for j in 0..m {
                    self.beta[i * m + j] = tb[(i, j)];
                }
            }
        }
        self.last_refresh_jitter = 0.0;
        self.recompute_alpha_and_p_diag();
        Ok(())
    }

    /// α = L⁻ᵀβ and diag(L⁻ᵀΣ̃L⁻¹) from the current factor. O(B³).
    fn recompute_alpha_and_p_diag(&mut self) {
        self.alpha = self.alpha_exact();
        // M = L⁻¹, diag(MᵀΣ̃M)_i = Σ_kl M_ki Σ̃_kl M_li.
        let minv = self.l_inverse();
        let sm = &self.sigma_dense() * &minv;
        for (i, p) in self.p_diag.iter_mut().enumerate() {
            *p = (0..minv.nrows()).map(|k| minv[(k, i)] * sm[(k, i)]).sum();
        }
    }

    /// L⁻¹ (dense).
    fn l_inverse(&self) -> Mat<f64> {
        let b = self.len();
        let mut minv = Mat::<f64>::identity(b, b);
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(
            self.l_dense().as_ref(),
            minv.as_mut(),
            faer::Par::Seq,
        );
        minv
    }

    fn l_dense(&self) -> Mat<f64> {
        let b = self.len();
        Mat::from_fn(b, b, |i, j| if j <= i { self.l.at(i, j) } else { 0.0 })
    }

    fn sigma_dense(&self) -> Mat<f64> {
        let b = self.len();
        Mat::from_fn(b, b, |i, j| self.sigma.at(i, j))
    }

    /// Symmetry, positivity and size figures of the current state.
    pub fn invariants(&self) -> Invariants {
        let min_qc = self.p_diag.iter().copied().fold(f64::INFINITY, f64::min);
        Invariants {
            size: self.len(),
            capacity: self.settings.capacity,
            asymmetry_c: self.sigma.logical_asymmetry(),
            asymmetry_q: 0.0,
            min_q_plus_c: min_qc,
        }
    }

    /// Plain-data snapshot (C and Q are derived from the whitened representation, O(B³)).
    pub fn to_state(&self) -> SogpState {
        let b = self.len();
        let minv = self.l_inverse();
        let q = minv.transpose() * &minv;
        let mut sm = self.sigma_dense();
        for i in 0..b {
            sm[(i, i)] -= 1.0;
        }
        let c = minv.transpose() * (&sm * &minv);
        let sym = |a: &Mat<f64>| -> Vec<f64> {
            (0..b * b)
                .map(|t| {
                    let (i, j) = (t / b, t % b);
                    0.5 * (a[(i, j)] + a[(j, i)])
                })
                .collect()
        };
        SogpState {
            kernel: self.kernel.clone(),
            settings: self.settings,
            x_scaler: self.x_scaler.clone(),
            y_scaler: self.y_scaler.clone(),
            n_in: self.n_in,
            n_out: self.n_out,
            basis: self.basis.clone(),
            alpha: self.alpha.clone(),
            c: sym(&c),
            q: sym(&q),
            updates_since_refresh: self.since_refresh,
            samples_seen: self.samples_seen,
            chol: self.l.to_row_major(),
            beta: self.beta.clone(),
            sigma: self.sigma.to_dense(),
            p_diag: self.p_diag.clone(),
        }
    }

    /// A sparse GP from a posterior over the values at `basis` given in whitened form: the
    /// lower Cholesky factor `chol` (B × B, row-major) of K_BB (with whatever jitter the
    /// caller used), β (B × n_out, row-major) and Σ̃ (B × B, row-major, symmetric), as the
    /// variational sparse GP ([`crate::gp::sgpr`]) produces them. α and diag(Q + C) are
    /// derived here, so the model predicts and learns online like one built sample by sample.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn from_whitened(
        params: &SogpParams,
        x_scaler: Standardizer,
        y_scaler: Standardizer,
        basis: Vec<f64>,
        chol: &[f64],
        beta: Vec<f64>,
        sigma: &[f64],
        samples_seen: u64,
    ) -> Result<Self, GpError> {
        let mut model = Sogp::new(params, x_scaler, y_scaler)?;
        let (d, m) = (model.n_in, model.n_out);
        let b = basis.len() / d.max(1);
        if basis.len() != b * d
            || chol.len() != b * b
            || beta.len() != b * m
            || sigma.len() != b * b
        {
            return Err(GpError::InvalidState {
                reason: format!("shapes inconsistent with {b} basis vectors"),
            });
        }
        if b > params.settings.capacity {
            return Err(GpError::InvalidState {
                reason: format!(
                    "{b} basis vectors exceed capacity {}",
                    params.settings.capacity
                ),
            });
        }
        model.basis = basis;
        model.l = Lower::from_row_major(chol, b);
        model.beta = beta;
        model.sigma = Square::from_dense(sigma, b);
        model.p_diag = vec![0.0; b];
        model.samples_seen = samples_seen;
        model.recompute_alpha_and_p_diag();
        Ok(model)
    }

    /// Rebuilds a model from a snapshot after checking shapes, finiteness, symmetry
    /// (|A_ij − A_ji| ≤ 1e-8·max|A| for C, Q and Σ̃), size ≤ capacity, Q_ii + C_ii > 0 and a
    /// positive diagonal of the Cholesky factor. A snapshot without the whitened fields is
    /// rebuilt from the basis (L = chol K_BB), α (β = Lᵀα) and C (Σ̃ = I + LᵀCL).
    pub fn from_state(state: SogpState) -> Result<Self, GpError> {
        let invalid = |reason: String| GpError::InvalidState { reason };
        let params = SogpParams {
            kernel: state.kernel.clone(),
            settings: state.settings,
        };
        if state.n_in != state.kernel.dim() || state.n_out != state.y_scaler.width() {
            return Err(invalid(
                "n_in/n_out disagree with kernel/standardizer".into(),
            ));
        }
        let mut model = Sogp::new(&params, state.x_scaler, state.y_scaler)?;
        let (d, m) = (state.n_in, state.n_out);
        let b = state.basis.len() / d.max(1);
        let whitened = !state.chol.is_empty();
        // b² from a stored (client-uploadable) snapshot: checked, so a huge b cannot wrap.
        let Some(bb) = b.checked_mul(b) else {
            return Err(invalid(format!("{b} basis vectors: b² overflows")));
        };
        if state.basis.len() != b * d
            || state.alpha.len() != b * m
            || state.c.len() != bb
            || state.q.len() != bb
            || (whitened
                && (state.chol.len() != bb
                    || state.beta.len() != b * m
                    || state.sigma.len() != bb
                    || state.p_diag.len() != b))
        {
            return Err(invalid(format!(
                "shapes inconsistent with {b} basis vectors"
            )));
        }
        if b > state.settings.capacity {
            return Err(invalid(format!(
                "{b} basis vectors exceed capacity {}",
                state.settings.capacity
            )));
        }
        for (what, v) in [
            ("basis", &state.basis),
            ("alpha", &state.alpha),
            ("c", &state.c),
            ("q", &state.q),
            ("chol", &state.chol),
            ("beta", &state.beta),
            ("sigma", &state.sigma),
            ("p_diag", &state.p_diag),
        ] {
            check_finite(what, v)?;
        }
        let c = Square::from_dense(&state.c, b);
        let q = Square::from_dense(&state.q, b);
        let sigma = Square::from_dense(&state.sigma, if whitened { b } else { 0 });
        for (name, mat) in [("c", &c), ("q", &q), ("sigma", &sigma)] {
            let scale = mat
                .data
                .iter()
                .fold(0.0_f64, |a, v| a.max(v.abs()))
                .max(1.0);
            if mat.raw_asymmetry() > 1e-8 * scale {
                return Err(invalid(format!("{name} is not symmetric")));
            }
        }
        if (0..b).any(|i| q.at(i, i) + c.at(i, i) <= 0.0) {
            return Err(invalid("Q_ii + C_ii must be positive".into()));
        }
        model.basis = state.basis;
        model.alpha = state.alpha;
        model.since_refresh = state.updates_since_refresh;
        model.samples_seen = state.samples_seen;
        if whitened {
            if (0..b).any(|i| state.chol[i * b + i] <= 0.0)
                || (0..b).any(|i| (i + 1..b).any(|j| state.chol[i * b + j] != 0.0))
            {
                return Err(invalid(
                    "chol must be lower-triangular with a positive diagonal".into(),
                ));
            }
            if state.p_diag.iter().any(|p| *p <= 0.0) {
                return Err(invalid("p_diag must be positive".into()));
            }
            model.l = Lower::from_row_major(&state.chol, b);
            model.sigma = sigma;
            model.beta = state.beta;
            model.p_diag = state.p_diag;
        } else {
            let llt = model.kbb().llt(Side::Lower).map_err(|_| {
                invalid("K_BB of the basis vectors is not positive definite".into())
            })?;
            let l = llt.L().to_owned();
            let alpha = faer::MatRef::from_row_major_slice(&model.alpha, b, m);
            let beta = l.transpose() * alpha;
            let cd = Mat::<f64>::from_fn(b, b, |i, j| c.at(i, j));
            let mut sig = l.transpose() * (&cd * &l);
            for i in 0..b {
                sig[(i, i)] += 1.0;
            }
            model.l = Lower::from_row_major(
                &(0..b * b).map(|t| l[(t / b, t % b)]).collect::<Vec<_>>(),
                b,
            );
            model.sigma = Square::from_dense(
                &(0..b * b)
                    .map(|t| 0.5 * (sig[(t / b, t % b)] + sig[(t % b, t / b)]))
                    .collect::<Vec<_>>(),
                b,
            );
            model.beta = (0..b * m).map(|t| beta[(t / m, t % m)]).collect();
            model.p_diag = vec![0.0; b];
            model.recompute_alpha_and_p_diag();
        }
        Ok(model)
    }

    /// Standardized mean (`mean`, n_out) and latent variance of one standardized input `z`,
    /// with k and w = L⁻¹k left in `k`, `w`.
    #[inline(always)]
    fn predict_std(&self, z: &[f64], k: &mut [f64], w: &mut [f64], mean: &mut [f64]) -> f64 {
        let m = self.n_out;
        // k and w as the update computes them (so an update at z can reuse them).
        self.fill_whitened(z, k, w);
        mean.iter_mut().for_each(|v| *v = 0.0);
        for (wi, row) in w.iter().zip(self.beta.chunks_exact(m)) {
            for (mj, bj) in mean.iter_mut().zip(row) {
                *mj += wi * bj;
            }
        }
        let gamma = (self.kernel.signal_var - dot(w, w)).max(0.0);
        (gamma + quad_form_from(&self.sigma, w, 0).max(0.0)).max(0.0)
    }

    /// α = L⁻ᵀβ computed afresh.
    fn alpha_exact(&self) -> Vec<f64> {
        let (b, m) = (self.len(), self.n_out);
        let mut alpha = vec![0.0; b * m];
        let mut col = vec![0.0; b];
        for j in 0..m {
            for i in 0..b {
                col[i] = self.beta[i * m + j];
            }
            backward_solve(&self.l, &mut col);
            for i in 0..b {
                alpha[i * m + j] = col[i];
            }
        }
        alpha
    }
}

impl Regressor for Sogp {
    fn input_dim(&self) -> usize {
        self.n_in
    }

    fn output_dim(&self) -> usize {
        self.n_out
    }

    fn noise_var(&self) -> f64 {
        self.noise
    }

    fn predict(&self, x: &[f64], opts: PredictOptions) -> Result<Prediction, GpError> {
        with_simd(
            #[inline(always)]
            || self.predict_inner(x, opts),
        )
    }
}

impl Sogp {
    #[inline(always)]
    fn predict_inner(&self, x: &[f64], opts: PredictOptions) -> Result<Prediction, GpError> {
        let rows = check_query(x, self.n_in)?;
        let (d, m, b) = (self.n_in, self.n_out, self.len());
        let mut out = Prediction {
            rows,
            n_in: d,
            n_out: m,
            mean: vec![0.0; rows * m],
            variance: vec![0.0; rows * m],
            jacobian: opts.jacobian.then(|| vec![0.0; rows * m * d]),
        };
        // One row: compute in the cache's buffers and leave them there for the next update.
        let mut guard = if rows == 1 {
            self.cache.0.try_lock().ok()
        } else {
            None
        };
        let mut local = Projection::default();
        let p = match guard.as_deref_mut() {
            Some(slot) => slot,
            None => &mut local,
        };
        p.valid = false;
        p.z.resize(d, 0.0);
        for v in [&mut p.k, &mut p.w] {
            v.resize(b, 0.0);
        }
        p.mean.resize(m, 0.0);
        p.jac.resize(m * d, 0.0);
        let Projection {
            valid,
            z,
            k,
            w,
            mean,
            jac,
        } = p;
        for r in 0..rows {
            self.x_scaler.apply_into(&x[r * d..(r + 1) * d], z);
            let mut var = self.predict_std(z, k, w, mean);
            if opts.jacobian {
                // ∂m/∂z = (∂k/∂z)ᵀα with the maintained α = L⁻ᵀβ.
                expansion_jacobian(&self.inv_l2, &self.basis, &self.alpha, m, z, k, jac);
            }
            if opts.include_noise {
                var += self.noise;
            }
            emit_raw(
                &mut out,
                r,
                mean,
                var,
                opts.jacobian.then_some(&jac[..]),
                &self.x_scaler,
                &self.y_scaler,
            );
        }
        *valid = rows == 1;
        Ok(out)
    }
}

impl OnlineRegressor for Sogp {
    fn update(&mut self, x: &[f64], y: &[f64]) -> Result<UpdateKind, GpError> {
        Sogp::update(self, x, y)
    }
}
