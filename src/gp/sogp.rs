//! Sparse online Gaussian process (Csató & Opper, *Sparse on-line Gaussian processes*, 2002).
//!
//! The posterior over f after t samples is parameterized by a set of basis vectors (BV)
//! b_1..b_B (standardized inputs), a weight matrix α (B × m, one column per output) and a
//! symmetric B × B matrix C shared by all outputs:
//!
//! m_j(z) = Σ_i α_ij k(z, b_i),  σ²(z) = k(z, z) + k_zᵀ C k_z  (latent; clamped at ≥ 0),
//!
//! and Q = K_BB⁻¹ is kept alongside (updated recursively, recomputed from a Cholesky factor of
//! K_BB every `refresh_every` updates). C and Q are stored as lower triangles, so they are
//! symmetric by construction and every O(B²) pass touches half of each matrix.
//!
//! **Update** with a sample (z, y) (standardized), k = k(B, z), k** = σ_f²:
//! σ_z² = k** + kᵀCk, q_j = (y_j − kᵀα_j)/(σ_n² + σ_z²), r = −1/(σ_n² + σ_z²);
//! ê = Q k, novelty γ = k** − kᵀê (clamped at ≥ 0).
//! * γ > tol·σ_f² (**full update**, z becomes a BV): s = [Ck; 1],
//!   α ← [α; 0] + s qᵀ, C ← [C 0; 0 0] + r s sᵀ, Q ← [Q 0; 0 0] + γ⁻¹ [ê; −1][ê; −1]ᵀ.
//! * otherwise (**projection update**, z is represented by its projection Σ ê_i k(·, b_i)):
//!   s = Ck + ê, α ← α + s qᵀ, C ← C + r s sᵀ.
//!
//! **Deletion** when B exceeds the capacity: the BV with the lowest score
//! ε_i = ‖α_i‖² / (Q_ii + C_ii) (α_i the i-th row, summed over outputs) is removed. With
//! q* = Q_ii, c* = C_ii, Q*, C* the rest of the i-th columns and α* the i-th row:
//! α̂ = α − Q* α*/q*, Ĉ = C + c* Q*Q*ᵀ/q*² − (Q*C*ᵀ + C*Q*ᵀ)/q*, Q̂ = Q − Q*Q*ᵀ/q*.
//! Deleting a BV that carries no information (α_i = 0, C_i· = 0) restores the previous state
//! exactly, and with unlimited capacity and tolerance ~0 every sample is a full update, so
//! α = (K + σ_n² I)⁻¹ Y and C = −(K + σ_n² I)⁻¹: the exact GP.

use faer::linalg::solvers::DenseSolveCore;
use faer::{Mat, Side};

use crate::gp::error::{GpError, check_finite};
use crate::gp::kernel::{
    Dataset, PredictOptions, Prediction, SeArdParams, check_query, dot, expansion_mean_jacobian,
    kernel_vector, se,
};
use crate::gp::scale::Standardizer;
use crate::gp::{OnlineRegressor, Regressor, emit_raw};

/// Budget and numerical settings of the sparse GP.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SogpSettings {
    /// Maximum number of basis vectors (≥ 1; `usize::MAX` = unlimited).
    pub capacity: usize,
    /// Full update when γ > `novelty_tol`·σ_f², projection update otherwise.
    pub novelty_tol: f64,
    /// Recompute Q from a Cholesky factor of K_BB (and symmetrize C) every this many updates
    /// (0 = never).
    pub refresh_every: usize,
    /// Floor on the noise variance used by the updates (standardized units), default 1e-6.
    /// The C parameterization computes σ_z² = k** + kᵀCk by cancellation with an absolute
    /// error ≈ ε_mach·‖C‖·B·σ_f², and ‖C‖ ≈ 1/σ_n²; below ~1e-6 that error exceeds σ_n² and
    /// the recursion diverges. The effective σ_n² = max(kernel.noise_var, min_noise_var) is
    /// what [`Regressor::noise_var`] reports.
    pub min_noise_var: f64,
}

impl SogpSettings {
    /// `capacity` BVs, tolerance 1e-6, refresh every 256 updates.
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
        if !(self.novelty_tol.is_finite() && self.novelty_tol >= 0.0) {
            return Err(GpError::InvalidParameter {
                name: "novelty_tol",
                reason: format!("must be finite and ≥ 0, got {}", self.novelty_tol),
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

impl SogpParams {
    /// An empty model with given standardizers (e.g. [`Standardizer::identity`] or fitted on a
    /// first batch), ready for [`Sogp::update`].
    pub fn empty(&self, x_scaler: Standardizer, y_scaler: Standardizer) -> Result<Sogp, GpError> {
        Sogp::new(self, x_scaler, y_scaler)
    }

    /// Batch training: fits the standardizers on `data` (one pass), then streams its rows
    /// through [`Sogp::update`] in order.
    pub fn fit(&self, data: &Dataset<'_>) -> Result<Sogp, GpError> {
        if data.rows == 0 {
            return Err(GpError::EmptyData);
        }
        let xs = Standardizer::fit(data.x, data.n_in)?;
        let ys = Standardizer::fit(data.y, data.n_out)?;
        let mut model = Sogp::new(self, xs, ys)?;
        model.update_batch(data.x, data.y)?;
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
    /// max |C_ij − C_ji|.
    pub asymmetry_c: f64,
    /// max |Q_ij − Q_ji|.
    pub asymmetry_q: f64,
    /// min_i (Q_ii + C_ii), which must stay > 0 (+∞ when empty).
    pub min_q_plus_c: f64,
}

/// A symmetric matrix with spare stride so that adding a BV does not reallocate every time.
/// Only the lower triangle (j ≤ i) is authoritative and updated, which halves the memory
/// traffic of every O(B²) step and makes the matrix symmetric by construction; the upper
/// triangle is a stale scratch area, mirrored only when a full matrix is needed.
#[derive(Debug, Clone, Default)]
struct Square {
    data: Vec<f64>,
    stride: usize,
    n: usize,
}

impl Square {
    #[inline]
    fn row_mut(&mut self, i: usize) -> &mut [f64] {
        let (s, n) = (self.stride, self.n);
        &mut self.data[i * s..i * s + n]
    }
    /// Entry (i, j) of the symmetric matrix (read from the lower triangle).
    #[inline]
    fn at(&self, i: usize, j: usize) -> f64 {
        let (a, b) = if i >= j { (i, j) } else { (j, i) };
        self.data[a * self.stride + b]
    }
    /// Row `i` of the lower triangle, entries 0..=i.
    #[inline]
    fn lower(&self, i: usize) -> &[f64] {
        &self.data[i * self.stride..i * self.stride + i + 1]
    }
    /// Appends a zero row and column.
    fn grow(&mut self, capacity: usize) {
        let n = self.n + 1;
        if n > self.stride {
            let new_stride = (self.stride * 2)
                .max(16)
                .min(capacity.saturating_add(1))
                .max(n);
            let mut data = vec![0.0; new_stride * new_stride];
            for i in 0..self.n {
                data[i * new_stride..i * new_stride + self.n]
                    .copy_from_slice(&self.data[i * self.stride..i * self.stride + self.n]);
            }
            self.data = data;
            self.stride = new_stride;
        }
        self.n = n;
        let last = n - 1;
        for j in 0..n {
            self.data[last * self.stride + j] = 0.0;
            self.data[j * self.stride + last] = 0.0;
        }
    }
    /// Swaps rows and columns `a` and `b` (mirrors the lower triangle first).
    fn swap(&mut self, a: usize, b: usize) {
        if a == b {
            return;
        }
        self.symmetrize();
        let s = self.stride;
        for j in 0..self.n {
            self.data.swap(a * s + j, b * s + j);
        }
        for i in 0..self.n {
            self.data.swap(i * s + a, i * s + b);
        }
    }
    /// Adds `scale · u vᵀ` to the lower triangle of the leading `u.len()` block (callers pass
    /// u = v, or the two halves u vᵀ + v uᵀ of a symmetric rank-2 term).
    #[inline]
    fn rank1(&mut self, scale: f64, u: &[f64], v: &[f64]) {
        let s = self.stride;
        for (i, ui) in u.iter().enumerate() {
            let f = scale * ui;
            let row = &mut self.data[i * s..i * s + i + 1];
            for (x, vj) in row.iter_mut().zip(v) {
                *x += f * vj;
            }
        }
    }
    /// out = A v, reading only the lower triangle.
    fn mat_vec(&self, v: &[f64], out: &mut [f64]) {
        let n = self.n;
        out[..n].iter_mut().for_each(|o| *o = 0.0);
        for i in 0..n {
            let row = self.lower(i);
            let vi = v[i];
            let (off, diag) = row.split_at(i);
            let mut acc = dot(off, &v[..i]) + diag[0] * vi;
            for (o, a) in out[..i].iter_mut().zip(off) {
                *o += a * vi;
            }
            acc += out[i];
            out[i] = acc;
        }
    }
    /// vᵀ A v = Σ_i v_i (A_ii v_i + 2 Σ_{j<i} A_ij v_j), reading only the lower triangle.
    fn quad(&self, v: &[f64]) -> f64 {
        (0..self.n)
            .map(|i| {
                let row = self.lower(i);
                v[i] * (row[i] * v[i] + 2.0 * dot(&row[..i], &v[..i]))
            })
            .sum()
    }
    /// max |A_ij − A_ji| of the matrix as read through [`Square::at`]: 0 by construction.
    fn logical_asymmetry(&self) -> f64 {
        let mut m: f64 = 0.0;
        for i in 0..self.n {
            for j in 0..i {
                m = m.max((self.at(i, j) - self.at(j, i)).abs());
            }
        }
        m
    }
    /// Mirrors the lower triangle into the upper one.
    fn symmetrize(&mut self) {
        let s = self.stride;
        for i in 0..self.n {
            for j in 0..i {
                self.data[j * s + i] = self.data[i * s + j];
            }
        }
    }
    /// max |A_ij − A_ji| of the stored entries (meaningful on a mirrored or loaded matrix).
    fn raw_asymmetry(&self) -> f64 {
        let s = self.stride;
        let mut m: f64 = 0.0;
        for i in 0..self.n {
            for j in 0..i {
                m = m.max((self.data[i * s + j] - self.data[j * s + i]).abs());
            }
        }
        m
    }
    fn to_dense(&self) -> Vec<f64> {
        let n = self.n;
        (0..n * n).map(|t| self.at(t / n, t % n)).collect()
    }
    fn from_dense(data: &[f64], n: usize) -> Self {
        Self {
            data: data.to_vec(),
            stride: n,
            n,
        }
    }
}

/// A fitted (and still learning) sparse online GP.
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
    alpha: Vec<f64>,
    c: Square,
    q: Square,
    since_refresh: usize,
    samples_seen: u64,
    last_refresh_jitter: f64,
    // Scratch buffers (not part of the state).
    z: Vec<f64>,
    k: Vec<f64>,
    ck: Vec<f64>,
    e: Vec<f64>,
    s: Vec<f64>,
    qv: Vec<f64>,
    t1: Vec<f64>,
    t2: Vec<f64>,
}

/// Plain-data snapshot of a [`Sogp`]; [`Sogp::from_state`] rebuilds it exactly.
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
    pub updates_since_refresh: usize,
    pub samples_seen: u64,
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
            alpha: Vec::new(),
            c: Square::default(),
            q: Square::default(),
            since_refresh: 0,
            samples_seen: 0,
            last_refresh_jitter: 0.0,
            z: vec![0.0; n_in],
            k: Vec::new(),
            ck: Vec::new(),
            e: Vec::new(),
            s: Vec::new(),
            qv: vec![0.0; n_out],
            t1: Vec::new(),
            t2: Vec::new(),
        })
    }

    /// Number of basis vectors.
    pub fn len(&self) -> usize {
        self.c.n
    }

    /// True when no basis vector has been added yet.
    pub fn is_empty(&self) -> bool {
        self.c.n == 0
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

    /// Samples learned so far.
    pub fn samples_seen(&self) -> u64 {
        self.samples_seen
    }

    /// Jitter used by the last refresh of Q (0 if none was needed).
    pub fn last_refresh_jitter(&self) -> f64 {
        self.last_refresh_jitter
    }

    /// Standardized basis vectors (B × n_in).
    pub fn basis_std(&self) -> &[f64] {
        &self.basis
    }

    fn resize_scratch(&mut self) {
        let b = self.len() + 1;
        for v in [
            &mut self.k,
            &mut self.ck,
            &mut self.e,
            &mut self.s,
            &mut self.t1,
            &mut self.t2,
        ] {
            if v.len() < b {
                v.resize(b, 0.0);
            }
        }
    }

    /// k = k(B, z), ck = C k, ê = Q k for the standardized `self.z`; returns (σ_z², γ).
    fn project(&mut self) -> (f64, f64) {
        self.resize_scratch();
        let b = self.len();
        kernel_vector(
            self.kernel.signal_var,
            &self.inv_l2,
            &self.basis,
            &self.z,
            &mut self.k[..b],
        );
        self.c.mat_vec(&self.k[..b], &mut self.ck[..b]);
        self.q.mat_vec(&self.k[..b], &mut self.e[..b]);
        let kss = self.kernel.signal_var;
        let kck: f64 = self.k[..b]
            .iter()
            .zip(&self.ck[..b])
            .map(|(a, c)| a * c)
            .sum();
        let kqk: f64 = self.k[..b]
            .iter()
            .zip(&self.e[..b])
            .map(|(a, c)| a * c)
            .sum();
        ((kss + kck).max(0.0), (kss - kqk).max(0.0))
    }

    /// Appends the standardized `self.z` as a BV with zero weight: α row 0, C row/column 0,
    /// Q ← [Q 0; 0 0] + γ⁻¹ [ê; −1][ê; −1]ᵀ. Needs `project` first.
    fn append_bv(&mut self, gamma: f64) {
        let b = self.len();
        self.basis.extend_from_slice(&self.z);
        self.alpha.extend(std::iter::repeat_n(0.0, self.n_out));
        self.c.grow(self.settings.capacity);
        self.q.grow(self.settings.capacity);
        self.e[b] = -1.0;
        self.q.rank1(1.0 / gamma, &self.e[..=b], &self.e[..=b]);
    }

    /// Learns one raw sample.
    pub fn update(&mut self, x: &[f64], y: &[f64]) -> Result<UpdateKind, GpError> {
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
        let denom = self.noise + var_z;
        let r = -1.0 / denom;
        for j in 0..self.n_out {
            let yj = (y[j] - self.y_scaler.mean[j]) / self.y_scaler.scale[j];
            let mj: f64 = (0..b)
                .map(|i| self.k[i] * self.alpha[i * self.n_out + j])
                .sum();
            self.qv[j] = (yj - mj) / denom;
        }
        let full = gamma > self.settings.novelty_tol * self.kernel.signal_var;
        let kind;
        if full && b >= self.settings.capacity {
            kind = self.replace_update(gamma, r);
        } else if full {
            // s = [Ck; 1]; copy before append_bv overwrites e.
            self.s[..b].copy_from_slice(&self.ck[..b]);
            self.s[b] = 1.0;
            self.append_bv(gamma);
            self.apply_s(b + 1, r);
            kind = if self.len() > self.settings.capacity {
                let worst = self.lowest_score();
                self.delete_index(worst);
                UpdateKind::AddedAndDeleted
            } else {
                UpdateKind::Added
            };
        } else {
            for i in 0..b {
                self.s[i] = self.ck[i] + self.e[i];
            }
            self.apply_s(b, r);
            kind = UpdateKind::Projected;
        }
        self.samples_seen += 1;
        self.since_refresh += 1;
        if self.settings.refresh_every > 0 && self.since_refresh >= self.settings.refresh_every {
            self.refresh()?;
        }
        Ok(kind)
    }

    /// Full update followed by deletion, fused into one pass over C and one over Q (the budget
    /// is full). The scores after the full update are known in O(B m) without forming it:
    /// ε_x = ‖α_x + ck_x q‖² / (Q_xx + ê_x²/γ + C_xx + r ck_x²) for the old BVs and
    /// ε_new = ‖q‖² / (1/γ + r) for the new one. If the new BV scores lowest, adding and
    /// deleting it equals the projection update exactly, which is done instead. Otherwise
    /// BV i is deleted from the updated (α', C', Q') with the deletion equations, where
    /// u = Q'_{·i} = Q_{·i} + v ê_i/γ, w = C'_{·i} = C_{·i} + r s ck_i (v = [ê; −1], s = [ck; 1]),
    /// and the new BV takes slot i.
    fn replace_update(&mut self, gamma: f64, r: f64) -> UpdateKind {
        let b = self.len();
        let m = self.n_out;
        let q2: f64 = self.qv.iter().map(|v| v * v).sum();
        let mut worst = (q2 / (1.0 / gamma + r).max(f64::MIN_POSITIVE), b);
        for x in 0..b {
            let ckx = self.ck[x];
            let num: f64 = (0..m)
                .map(|j| {
                    let a = self.alpha[x * m + j] + ckx * self.qv[j];
                    a * a
                })
                .sum();
            let den =
                self.q.at(x, x) + self.e[x] * self.e[x] / gamma + self.c.at(x, x) + r * ckx * ckx;
            let score = num / den.max(f64::MIN_POSITIVE);
            if score < worst.0 {
                worst = (score, x);
            }
        }
        let i = worst.1;
        if i == b {
            for x in 0..b {
                self.s[x] = self.ck[x] + self.e[x];
            }
            self.apply_s(b, r);
            return UpdateKind::Projected;
        }
        // Slot vectors (slot i holds the new BV): S = s, V = v, U = u, W = w.
        let (ei, cki) = (self.e[i], self.ck[i]);
        let qstar = self.q.at(i, i) + ei * ei / gamma;
        let cstar = self.c.at(i, i) + r * cki * cki;
        let mut sv = std::mem::take(&mut self.s);
        let mut vv = std::mem::take(&mut self.t1);
        let mut uu = std::mem::take(&mut self.t2);
        let mut ww = std::mem::take(&mut self.ck);
        // ww aliases ck: read ck into sv first.
        for x in 0..b {
            let (sx, vx) = if x == i {
                (1.0, -1.0)
            } else {
                (ww[x], self.e[x])
            };
            sv[x] = sx;
            vv[x] = vx;
        }
        for x in 0..b {
            let (qxi, cxi) = if x == i {
                (0.0, 0.0)
            } else {
                (self.q.at(x, i), self.c.at(x, i))
            };
            uu[x] = qxi + vv[x] * ei / gamma;
            ww[x] = cxi + r * sv[x] * cki;
        }
        // α̂ = α' − U a*/q*, a* = α_i + ck_i q.
        for j in 0..m {
            let astar = self.alpha[i * m + j] + cki * self.qv[j];
            for x in 0..b {
                let ax = if x == i { 0.0 } else { self.alpha[x * m + j] };
                self.alpha[x * m + j] = ax + sv[x] * self.qv[j] - uu[x] * astar / qstar;
            }
        }
        let cu = cstar / (qstar * qstar);
        let iq = 1.0 / qstar;
        let ig = 1.0 / gamma;
        let stride = self.c.stride;
        for k in 0..b {
            let (sk, vk, uk, wk) = (sv[k], vv[k], uu[k], ww[k]);
            let (a1, a2, a3, a4) = (r * sk, cu * uk - iq * wk, iq * uk, ig * vk);
            // Lower triangle only: l ≤ k.
            let crow = &mut self.c.data[k * stride..k * stride + k + 1];
            let qrow = &mut self.q.data[k * stride..k * stride + k + 1];
            if k == i {
                crow.iter_mut().for_each(|x| *x = 0.0);
                qrow.iter_mut().for_each(|x| *x = 0.0);
            } else if k > i {
                crow[i] = 0.0;
                qrow[i] = 0.0;
            }
            // Ĉ_kl += r S_k S_l + (c*/q*²) U_k U_l − (U_k W_l + W_k U_l)/q*
            for (((x, sl), ul), wl) in crow.iter_mut().zip(&sv[..=k]).zip(&uu[..=k]).zip(&ww[..=k])
            {
                *x += a1 * sl + a2 * ul - a3 * wl;
            }
            // Q̂_kl += V_k V_l/γ − U_k U_l/q*
            for ((x, vl), ul) in qrow.iter_mut().zip(&vv[..=k]).zip(&uu[..=k]) {
                *x += a4 * vl - a3 * ul;
            }
        }
        let d = self.n_in;
        self.basis[i * d..(i + 1) * d].copy_from_slice(&self.z);
        self.s = sv;
        self.t1 = vv;
        self.t2 = uu;
        self.ck = ww;
        UpdateKind::AddedAndDeleted
    }

    /// α ← α + s qᵀ, C ← C + r s sᵀ over the first `n` entries of s.
    fn apply_s(&mut self, n: usize, r: f64) {
        let m = self.n_out;
        for i in 0..n {
            let si = self.s[i];
            for j in 0..m {
                self.alpha[i * m + j] += si * self.qv[j];
            }
        }
        self.c.rank1(r, &self.s[..n], &self.s[..n]);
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

    /// Scores ε_i = ‖α_i‖² / (Q_ii + C_ii); returns the index of the smallest.
    fn lowest_score(&self) -> usize {
        let m = self.n_out;
        let mut best = (f64::INFINITY, 0);
        for i in 0..self.len() {
            let a2: f64 = self.alpha[i * m..(i + 1) * m].iter().map(|a| a * a).sum();
            let den = (self.q.at(i, i) + self.c.at(i, i)).max(f64::MIN_POSITIVE);
            let score = a2 / den;
            if score < best.0 {
                best = (score, i);
            }
        }
        best.1
    }

    /// The deletion scores ε_i = ‖α_i‖² / (Q_ii + C_ii), one per BV.
    pub fn scores(&self) -> Vec<f64> {
        let m = self.n_out;
        (0..self.len())
            .map(|i| {
                let a2: f64 = self.alpha[i * m..(i + 1) * m].iter().map(|a| a * a).sum();
                a2 / (self.q.at(i, i) + self.c.at(i, i)).max(f64::MIN_POSITIVE)
            })
            .collect()
    }

    /// Removes BV `idx` with the Csató–Opper deletion equations (see module docs).
    fn delete_index(&mut self, idx: usize) {
        let last = self.len() - 1;
        let (d, m) = (self.n_in, self.n_out);
        if idx != last {
            for t in 0..d {
                self.basis.swap(idx * d + t, last * d + t);
            }
            for t in 0..m {
                self.alpha.swap(idx * m + t, last * m + t);
            }
            self.c.swap(idx, last);
            self.q.swap(idx, last);
        }
        self.resize_scratch();
        let qstar = self.q.at(last, last);
        let cstar = self.c.at(last, last);
        self.t1[..last].copy_from_slice(&self.q.lower(last)[..last]);
        self.t2[..last].copy_from_slice(&self.c.lower(last)[..last]);
        let (qs, cs) = (&self.t1[..last], &self.t2[..last]);
        for k in 0..last {
            for t in 0..m {
                self.alpha[k * m + t] -= self.alpha[last * m + t] * qs[k] / qstar;
            }
        }
        self.c.rank1(cstar / (qstar * qstar), qs, qs);
        self.c.rank1(-1.0 / qstar, qs, cs);
        self.c.rank1(-1.0 / qstar, cs, qs);
        self.q.rank1(-1.0 / qstar, qs, qs);
        self.basis.truncate(last * d);
        self.alpha.truncate(last * m);
        self.c.n = last;
        self.q.n = last;
    }

    /// Adds the raw input `x` as a basis vector **without** an observation (α_i = 0, C's new
    /// row and column 0): the posterior is unchanged, only the representation grows.
    /// Fails if `x` is already spanned (γ ≤ novelty tolerance) or the budget is full.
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
        let (_, gamma) = self.project();
        if gamma <= self.settings.novelty_tol.max(1e-14) * self.kernel.signal_var {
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

    /// Recomputes Q = K_BB⁻¹ from a Cholesky factor (growing jitter if needed) and symmetrizes C.
    pub fn refresh(&mut self) -> Result<(), GpError> {
        self.since_refresh = 0;
        self.c.symmetrize();
        let b = self.len();
        if b == 0 {
            return Ok(());
        }
        let d = self.n_in;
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
        let mut jitter = 0.0;
        let mut rel = 1e-12;
        let inv = loop {
            let mut k = kbb.clone();
            for i in 0..b {
                k[(i, i)] += jitter;
            }
            if let Ok(llt) = k.llt(Side::Lower) {
                break llt.inverse();
            }
            if rel > 1e-4 {
                // Keep the recursive Q rather than fail the update.
                self.q.symmetrize();
                return Ok(());
            }
            jitter = rel * self.kernel.signal_var;
            rel *= 10.0;
        };
        self.last_refresh_jitter = jitter;
        for i in 0..b {
            let row = self.q.row_mut(i);
            for (j, v) in row.iter_mut().enumerate() {
                *v = 0.5 * (inv[(i, j)] + inv[(j, i)]);
            }
        }
        Ok(())
    }

    /// Symmetry, positivity and size figures of the current state.
    pub fn invariants(&self) -> Invariants {
        let b = self.len();
        let mut min_qc = f64::INFINITY;
        for i in 0..b {
            min_qc = min_qc.min(self.q.at(i, i) + self.c.at(i, i));
        }
        Invariants {
            size: b,
            capacity: self.settings.capacity,
            asymmetry_c: self.c.logical_asymmetry(),
            asymmetry_q: self.q.logical_asymmetry(),
            min_q_plus_c: min_qc,
        }
    }

    /// Plain-data snapshot.
    pub fn to_state(&self) -> SogpState {
        SogpState {
            kernel: self.kernel.clone(),
            settings: self.settings,
            x_scaler: self.x_scaler.clone(),
            y_scaler: self.y_scaler.clone(),
            n_in: self.n_in,
            n_out: self.n_out,
            basis: self.basis.clone(),
            alpha: self.alpha.clone(),
            c: self.c.to_dense(),
            q: self.q.to_dense(),
            updates_since_refresh: self.since_refresh,
            samples_seen: self.samples_seen,
        }
    }

    /// Rebuilds a model from a snapshot after checking shapes, finiteness, symmetry
    /// (|A_ij − A_ji| ≤ 1e-8·max|A|), size ≤ capacity and Q_ii + C_ii > 0.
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
        let b = state.basis.len() / state.n_in.max(1);
        if state.basis.len() != b * state.n_in
            || state.alpha.len() != b * state.n_out
            || state.c.len() != b * b
            || state.q.len() != b * b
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
        ] {
            check_finite(what, v)?;
        }
        let c = Square::from_dense(&state.c, b);
        let q = Square::from_dense(&state.q, b);
        for (name, m) in [("c", &c), ("q", &q)] {
            let scale = m.data.iter().fold(0.0_f64, |a, v| a.max(v.abs())).max(1.0);
            if m.raw_asymmetry() > 1e-8 * scale {
                return Err(invalid(format!("{name} is not symmetric")));
            }
        }
        if (0..b).any(|i| q.at(i, i) + c.at(i, i) <= 0.0) {
            return Err(invalid("Q_ii + C_ii must be positive".into()));
        }
        model.basis = state.basis;
        model.alpha = state.alpha;
        model.c = c;
        model.q = q;
        model.since_refresh = state.updates_since_refresh;
        model.samples_seen = state.samples_seen;
        Ok(model)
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
        let mut z = vec![0.0; d];
        let mut kstar = vec![0.0; rows * b];
        let mut mean = vec![0.0; m];
        let mut jac = vec![0.0; m * d];
        for r in 0..rows {
            self.x_scaler.apply_into(&x[r * d..(r + 1) * d], &mut z);
            let k = &mut kstar[r * b..(r + 1) * b];
            kernel_vector(self.kernel.signal_var, &self.inv_l2, &self.basis, &z, k);
            expansion_mean_jacobian(
                &self.inv_l2,
                &self.basis,
                &self.alpha,
                m,
                &z,
                k,
                &mut mean,
                opts.jacobian.then_some(&mut jac[..]),
            );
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
        // σ²(z_r) = σ_f² + k_rᵀ C k_r; for a batch, K* C is one matrix product.
        let mut var = vec![0.0; rows];
        if rows >= 16 && b > 0 {
            let ks = faer::MatRef::from_row_major_slice(&kstar, rows, b);
            let cd = Mat::<f64>::from_fn(b, b, |i, j| self.c.at(i, j));
            let mut kc = Mat::<f64>::zeros(rows, b);
            faer::linalg::matmul::matmul(
                kc.as_mut(),
                faer::Accum::Replace,
                ks,
                cd.as_ref(),
                1.0,
                faer::Par::Seq,
            );
            for (r, v) in var.iter_mut().enumerate() {
                *v = (0..b).map(|i| kstar[r * b + i] * kc[(r, i)]).sum();
            }
        } else {
            for (r, v) in var.iter_mut().enumerate() {
                *v = self.c.quad(&kstar[r * b..(r + 1) * b]);
            }
        }
        for (r, kc) in var.iter().enumerate() {
            let mut v = (self.kernel.signal_var + kc).max(0.0);
            if opts.include_noise {
                v += self.noise;
            }
            for j in 0..m {
                let sc = self.y_scaler.scale[j];
                out.variance[r * m + j] = v * sc * sc;
            }
        }
        Ok(out)
    }
}

impl OnlineRegressor for Sogp {
    fn update(&mut self, x: &[f64], y: &[f64]) -> Result<UpdateKind, GpError> {
        Sogp::update(self, x, y)
    }
}
