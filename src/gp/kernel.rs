//! Squared-exponential kernel with automatic relevance determination (ARD).
//!
//! k(x, x') = σ_f² exp(−½ Σ_d (x_d − x'_d)² / ℓ_d²), observations y = f(x) + ε, ε ~ N(0, σ_n²).
//!
//! All hyperparameters live in the model's **standardized** space: ℓ_d is measured in units of
//! input column d's standard deviation, σ_f² and σ_n² in units of each output's variance (one
//! set shared by all outputs). The log-parameter vector used by the optimizer is
//! θ = (ln ℓ_1, …, ln ℓ_D, ln σ_f², ln σ_n²), the same convention as scikit-learn's `theta`.

use crate::gp::error::{GpError, check_finite};

/// Accepted range of each length scale ℓ_d (standardized input units, see [`SeArdParams::validate`]).
pub const LENGTH_SCALE_RANGE: (f64, f64) = (1e-4, 1e4);
/// Accepted range of the signal variance σ_f² (standardized output units).
pub const SIGNAL_VAR_RANGE: (f64, f64) = (1e-6, 1e6);
/// Largest accepted noise variance σ_n² (standardized output units); the lower end is open (> 0).
pub const NOISE_VAR_MAX: f64 = 1e4;

/// Hyperparameters of the SE-ARD kernel plus the Gaussian noise variance.
#[derive(Debug, Clone, PartialEq)]
pub struct SeArdParams {
    /// Signal variance σ_f² (> 0).
    pub signal_var: f64,
    /// One length scale ℓ_d per input (> 0), in standardized input units.
    pub length_scales: Vec<f64>,
    /// Noise variance σ_n² (> 0), in standardized output units.
    pub noise_var: f64,
}

impl SeArdParams {
    /// σ_f² = 1, ℓ_d = 1, σ_n² = 0.01 for `dim` inputs: a neutral start on standardized data.
    pub fn default_for(dim: usize) -> Self {
        Self {
            signal_var: 1.0,
            length_scales: vec![1.0; dim],
            noise_var: 0.01,
        }
    }

    /// Number of inputs.
    pub fn dim(&self) -> usize {
        self.length_scales.len()
    }

    /// Checks the width and that every hyperparameter lies in its documented range. The ranges
    /// are in the model's standardized units, where inputs and outputs have unit variance and
    /// fitted values sit near 1 (the fit's default box is ℓ ∈ [1e-2, 1e3], σ_f² ∈ [1e-3, 1e3],
    /// σ_n² ∈ [1e-6, 10]):
    /// * ℓ_d ∈ [1e-4, 1e4] ([`LENGTH_SCALE_RANGE`]): below, the kernel decorrelates within 1e-4
    ///   standard deviations, i.e. it is white noise on any data set, and 1/ℓ² heads for
    ///   overflow (ℓ = 1e-300 gives 1/ℓ² = ∞ and ∞ · 0 = NaN on the diagonal); above, it is
    ///   constant to within 1e-8 over ±20 σ, a rank-one kernel matrix.
    /// * σ_f² ∈ [1e-6, 1e6] ([`SIGNAL_VAR_RANGE`]): a signal a million times below or above the
    ///   output's variance is no model of it; the bound also keeps kernel sums, the jitter
    ///   schedule (relative to the mean diagonal) and raw-unit variances finite.
    /// * σ_n² ∈ (0, 1e4] ([`NOISE_VAR_MAX`]): tiny noise is legitimate (noise-free data; the
    ///   jitter schedule takes over), noise 1e4 times the output's variance explains nothing.
    pub fn validate(&self, dim: usize) -> Result<(), GpError> {
        if self.length_scales.len() != dim {
            return Err(GpError::DimensionMismatch {
                what: "length_scales",
                expected: dim,
                got: self.length_scales.len(),
            });
        }
        let within = |name: &'static str, v: f64, (lo, hi): (f64, f64)| -> Result<(), GpError> {
            // A hair of slack: exp(ln(bound)) from the optimizer's log space may round past it.
            if v.is_finite() && v >= lo * (1.0 - 1e-12) && v <= hi * (1.0 + 1e-12) {
                Ok(())
            } else {
                Err(GpError::InvalidParameter {
                    name,
                    reason: format!("must be in [{lo:e}, {hi:e}] (standardized units), got {v:e}"),
                })
            }
        };
        within("signal_var", self.signal_var, SIGNAL_VAR_RANGE)?;
        if !(self.noise_var.is_finite() && self.noise_var > 0.0 && self.noise_var <= NOISE_VAR_MAX)
        {
            return Err(GpError::InvalidParameter {
                name: "noise_var",
                reason: format!(
                    "must be in (0, {NOISE_VAR_MAX:e}] (standardized units), got {:e}",
                    self.noise_var
                ),
            });
        }
        for l in &self.length_scales {
            within("length_scales", *l, LENGTH_SCALE_RANGE)?;
        }
        Ok(())
    }

    /// θ = (ln ℓ_1, …, ln ℓ_D, ln σ_f², ln σ_n²).
    pub fn to_log(&self) -> Vec<f64> {
        let mut t: Vec<f64> = self.length_scales.iter().map(|l| l.ln()).collect();
        t.push(self.signal_var.ln());
        t.push(self.noise_var.ln());
        t
    }

    /// Inverse of [`SeArdParams::to_log`].
    pub fn from_log(theta: &[f64]) -> Self {
        let d = theta.len().saturating_sub(2);
        Self {
            length_scales: theta[..d].iter().map(|t| t.exp()).collect(),
            signal_var: theta.get(d).copied().unwrap_or(0.0).exp(),
            noise_var: theta.get(d + 1).copied().unwrap_or(0.0).exp(),
        }
    }

    /// Length scales expressed in the raw input units of a model whose input standardizer has
    /// column scales `input_scale` (ℓ_raw,d = ℓ_d σ_x,d).
    pub fn length_scales_in_input_units(&self, input_scale: &[f64]) -> Vec<f64> {
        self.length_scales
            .iter()
            .zip(input_scale)
            .map(|(l, s)| l * s)
            .collect()
    }

    /// Precomputed 1/ℓ_d².
    pub(crate) fn inv_sq_lengths(&self) -> Vec<f64> {
        self.length_scales.iter().map(|l| 1.0 / (l * l)).collect()
    }
}

/// Dot product with sixteen accumulators in four groups of four (with AVX2, four independent
/// vector registers, so the loop is bound by load throughput rather than by the latency of one
/// chain of additions), then four, then scalar for the tail. The summation order is fixed, so
/// results are deterministic and the same with or without AVX2.
#[inline(always)]
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0; 16];
    let mut ca = a.chunks_exact(16);
    let mut cb = b.chunks_exact(16);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for k in 0..16 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut acc4 = [0.0; 4];
    for k in 0..4 {
        acc4[k] = (acc[k] + acc[k + 8]) + (acc[k + 4] + acc[k + 12]);
    }
    let (ra, rb) = (ca.remainder(), cb.remainder());
    let mut ca = ra.chunks_exact(4);
    let mut cb = rb.chunks_exact(4);
    for (x, y) in (&mut ca).zip(&mut cb) {
        acc4[0] += x[0] * y[0];
        acc4[1] += x[1] * y[1];
        acc4[2] += x[2] * y[2];
        acc4[3] += x[3] * y[3];
    }
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    (acc4[0] + acc4[2]) + (acc4[1] + acc4[3]) + tail
}

/// e^x for kernel evaluations. Cody–Waite reduction x = k ln 2 + r with |r| ≤ ½ ln 2 (ln 2
/// split in a 32-bit-exact head and a tail), a degree-13 Taylor polynomial for e^r (truncation
/// error < 5e-18 relative) and the scaling by 2^k through the exponent bits; the result is
/// within a few ulp of `f64::exp`. It exists because the system libm's `exp` on this
/// platform was measured to take a slow path of 300–600 ns for some ordinary arguments
/// (e.g. x ≈ −3.07), which dominated prediction time.
///
/// k is rounded by adding and subtracting 1.5·2⁵² (round half to even), not by `f64::round`,
/// which the baseline x86-64 target compiles to a call into libm: that call was 10 % of an
/// sgpr fit's time. The two roundings differ only at exact ties x·log₂e = j + ½, where
/// either k leaves |r| ≤ ½ ln 2 and the same e^x to within the polynomial's accuracy. The
/// result is accurate up to x ≈ 709.43 (k = 1024 above it: ∞, where e^x is finite up to
/// 709.78); kernel arguments are ≤ 0, and the scaled form below never takes its fast path
/// above 709. [`exp_scaled_in_place`] is the same computation over a slice, written so
/// that it vectorizes, and agrees with this function bit for bit.
#[inline]
pub(crate) fn exp_kernel(x: f64) -> f64 {
    if x.is_nan() {
        return x;
    }
    if x < -745.2 {
        return 0.0;
    }
    if x > 709.7 {
        return f64::INFINITY;
    }
    let (p, k) = exp_parts(x);
    if k < -1020 {
        // Subnormal result: scale in two steps.
        let s = f64::from_bits(((k + 60 + 1023) as u64) << 52);
        return p * s * f64::from_bits(((1023 - 60) as u64) << 52);
    }
    p * f64::from_bits(((k + 1023) as u64) << 52)
}

/// 1.5·2⁵²: x + ROUND_MAGIC − ROUND_MAGIC is x rounded to an integer (half to even) for
/// |x| < 2⁵¹, and the low bits of x + ROUND_MAGIC hold that integer.
const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;

/// e^r with x = k ln 2 + r, and k, for |x| ≤ 746 (see [`exp_kernel`]).
#[inline(always)]
fn exp_parts(x: f64) -> (f64, i64) {
    // fdlibm's split of ln 2: head with 32 trailing zero bits, tail.
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
    const INV_LN2: f64 = std::f64::consts::LOG2_E;
    let t = x * INV_LN2 + ROUND_MAGIC;
    let kf = t - ROUND_MAGIC;
    let k = t.to_bits().wrapping_sub(ROUND_MAGIC.to_bits()) as i64;
    let r = (x - kf * LN2_HI) - kf * LN2_LO;
    // 1/n! for n = 13 down to 1.
    const C: [f64; 13] = [
        1.0 / 6_227_020_800.0,
        1.0 / 479_001_600.0,
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5_040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
    ];
    let mut p = C[0];
    for c in &C[1..] {
        p = p * r + c;
    }
    (p * r + 1.0, k)
}

/// The arguments [`exp_scaled_in_place`] takes its branch-free path for: k ≥ −1020 (no
/// subnormal result) and no overflow.
const EXP_FAST: (f64, f64) = (-707.0, 709.0);

/// v ← scale · e^v for every entry, bit for bit `scale * exp_kernel(v)`. Runs in a function
/// compiled for AVX2 when the CPU has it: the arguments in [`EXP_FAST`] go through a
/// branch-free loop that LLVM vectorizes (the integer k and the exponent bits are 64-bit lane
/// operations), and the few others (underflow, overflow, NaN) are redone by [`exp_kernel`].
pub(crate) fn exp_scaled_in_place(v: &mut [f64], scale: f64) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        fn avx2(v: &mut [f64], scale: f64) {
            exp_scaled_body(v, scale)
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { avx2(v, scale) };
        }
    }
    exp_scaled_body(v, scale)
}

#[inline(always)]
fn exp_scaled_body(v: &mut [f64], scale: f64) {
    const BLOCK: usize = 64;
    let mut keep = [0.0f64; BLOCK];
    for chunk in v.chunks_mut(BLOCK) {
        let keep = &mut keep[..chunk.len()];
        keep.copy_from_slice(chunk);
        let mut slow = false;
        for (o, &x) in chunk.iter_mut().zip(keep.iter()) {
            slow |= !(x >= EXP_FAST.0 && x <= EXP_FAST.1);
            let (p, k) = exp_parts(x.clamp(EXP_FAST.0, EXP_FAST.1));
            *o = scale * (p * f64::from_bits((k.wrapping_add(1023) as u64) << 52));
        }
        if slow {
            for (o, &x) in chunk.iter_mut().zip(keep.iter()) {
                if !(x >= EXP_FAST.0 && x <= EXP_FAST.1) {
                    *o = scale * exp_kernel(x);
                }
            }
        }
    }
}

/// k(a, b) given precomputed 1/ℓ².
#[inline(always)]
pub(crate) fn se(signal_var: f64, inv_l2: &[f64], a: &[f64], b: &[f64]) -> f64 {
    signal_var * exp_kernel(-0.5 * weighted_sq_dist(inv_l2, a, b))
}

/// Writes k(z, c_i) for every row c_i of `centers` into `out` (standardized space).
#[inline(always)]
pub(crate) fn kernel_vector(
    signal_var: f64,
    inv_l2: &[f64],
    centers: &[f64],
    z: &[f64],
    out: &mut [f64],
) {
    let d = z.len();
    // The exponents first, then one vectorized pass of exponentials: the same bits as
    // `se(signal_var, inv_l2, z, c)` for each center c.
    for (o, c) in out.iter_mut().zip(centers.chunks_exact(d)) {
        *o = -0.5 * weighted_sq_dist(inv_l2, z, c);
    }
    let n = (centers.len() / d.max(1)).min(out.len());
    exp_scaled_in_place(&mut out[..n], signal_var);
}

/// Σ_d (a_d − b_d)² w_d, summed in order (the exponent of [`se`]).
#[inline(always)]
fn weighted_sq_dist(inv_l2: &[f64], a: &[f64], b: &[f64]) -> f64 {
    let mut s = 0.0;
    for ((x, y), w) in a.iter().zip(b).zip(inv_l2) {
        let d = x - y;
        s += d * d * w;
    }
    s
}

/// A borrowed, validated training set: row-major inputs (rows × n_in) and outputs
/// (rows × n_out).
#[derive(Debug, Clone, Copy)]
/// Fields are private so that every `Dataset` has passed [`Dataset::new`].
pub struct Dataset<'a> {
    pub(crate) x: &'a [f64],
    pub(crate) y: &'a [f64],
    pub(crate) n_in: usize,
    pub(crate) n_out: usize,
    pub(crate) rows: usize,
}

impl<'a> Dataset<'a> {
    /// Row-major inputs.
    pub fn x(&self) -> &'a [f64] {
        self.x
    }
    /// Row-major outputs.
    pub fn y(&self) -> &'a [f64] {
        self.y
    }
    /// Inputs per row.
    pub fn n_in(&self) -> usize {
        self.n_in
    }
    /// Outputs per row.
    pub fn n_out(&self) -> usize {
        self.n_out
    }
    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Validates widths, row counts and finiteness.
    pub fn new(x: &'a [f64], n_in: usize, y: &'a [f64], n_out: usize) -> Result<Self, GpError> {
        let rows = crate::gp::error::check_rows("inputs", x, n_in)?;
        let rows_y = crate::gp::error::check_rows("outputs", y, n_out)?;
        if rows != rows_y {
            return Err(GpError::DimensionMismatch {
                what: "output rows",
                expected: rows,
                got: rows_y,
            });
        }
        Ok(Self {
            x,
            y,
            n_in,
            n_out,
            rows,
        })
    }
}

/// Options of a batch prediction.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PredictOptions {
    /// Also return the Jacobian of the mean with respect to the raw inputs.
    pub jacobian: bool,
    /// Add the observation noise σ_n² to the variance (predictive variance of a new y rather
    /// than of the latent f). Default: latent variance.
    pub include_noise: bool,
}

/// A batch prediction in raw (unstandardized) units, all row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    pub rows: usize,
    pub n_in: usize,
    pub n_out: usize,
    /// rows × n_out.
    pub mean: Vec<f64>,
    /// rows × n_out: latent variance of f_j(x), or of y_j if `include_noise`.
    pub variance: Vec<f64>,
    /// rows × n_out × n_in: ∂mean_j/∂x_d at flat index (r·n_out + j)·n_in + d.
    pub jacobian: Option<Vec<f64>>,
}

/// Mean (standardized) and its Jacobian w.r.t. the standardized input for a kernel expansion
/// m_j(z) = Σ_i k(z, c_i) w_ij, given the kernel vector `k`:
/// ∂m_j/∂z_d = −(1/ℓ_d²) Σ_i w_ij k_i (z_d − c_id).
#[allow(clippy::too_many_arguments)]
pub(crate) fn expansion_mean_jacobian(
    inv_l2: &[f64],
    centers: &[f64],
    weights: &[f64],
    n_out: usize,
    z: &[f64],
    k: &[f64],
    mean: &mut [f64],
    jac: Option<&mut [f64]>,
) {
    mean.iter_mut().for_each(|m| *m = 0.0);
    for (ki, w) in k.iter().zip(weights.chunks_exact(n_out)) {
        for (m, wj) in mean.iter_mut().zip(w) {
            *m += ki * wj;
        }
    }
    if let Some(jac) = jac {
        expansion_jacobian(inv_l2, centers, weights, n_out, z, k, jac);
    }
}

/// The Jacobian part of [`expansion_mean_jacobian`] alone, for inlining into a caller's
/// vectorized code: jac_jd = −(1/ℓ_d²) Σ_i w_ij k_i (z_d − c_id), with z − c_i formed once
/// per center.
#[inline(always)]
pub(crate) fn expansion_jacobian(
    inv_l2: &[f64],
    centers: &[f64],
    weights: &[f64],
    n_out: usize,
    z: &[f64],
    k: &[f64],
    jac: &mut [f64],
) {
    let d = z.len();
    jac.iter_mut().for_each(|v| *v = 0.0);
    if d == 4 {
        let (zz, il) = (
            [z[0], z[1], z[2], z[3]],
            [inv_l2[0], inv_l2[1], inv_l2[2], inv_l2[3]],
        );
        for ((ki, w), c) in k
            .iter()
            .zip(weights.chunks_exact(n_out))
            .zip(centers.chunks_exact(4))
        {
            let t = [zz[0] - c[0], zz[1] - c[1], zz[2] - c[2], zz[3] - c[3]];
            for (row, wj) in jac.chunks_exact_mut(4).zip(w) {
                let f = ki * wj;
                for dd in 0..4 {
                    row[dd] -= f * t[dd] * il[dd];
                }
            }
        }
        return;
    }
    for ((ki, w), c) in k
        .iter()
        .zip(weights.chunks_exact(n_out))
        .zip(centers.chunks_exact(d))
    {
        for (row, wj) in jac.chunks_exact_mut(d).zip(w) {
            let f = ki * wj;
            for dd in 0..d {
                row[dd] -= f * (z[dd] - c[dd]) * inv_l2[dd];
            }
        }
    }
}

/// Validates a prediction input and returns its row count.
pub(crate) fn check_query(x: &[f64], n_in: usize) -> Result<usize, GpError> {
    let rows = crate::gp::error::check_rows("query inputs", x, n_in)?;
    check_finite("query inputs", x)?;
    Ok(rows)
}
