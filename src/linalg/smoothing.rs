//! The cubic **smoothing spline** (Reinsch 1967): value, first and second derivative of a
//! smooth curve through noisy samples, with the smoothing parameter chosen from the data.
//!
//! # Problem
//!
//! Given times `t_0 < … < t_{n−1}` (n ≥ 4, any spacing), values `y_i` and weights `w_i > 0`
//! (default 1), find the function minimizing
//!
//! ```text
//! Σ_i w_i (y_i − f(t_i))² + λ ∫ f''(t)² dt.
//! ```
//!
//! The minimizer is a natural cubic spline with knots at the data times (f'' = 0 at both
//! ends, linear outside), so it is fixed by its values `g_i = f(t_i)` and interior second
//! derivatives `γ_j = f''(t_j)`. With `h_i = t_{i+1} − t_i`, the n × (n−2) matrix `Q`
//! (column j: `1/h_{j−1}`, `−1/h_{j−1} − 1/h_j`, `1/h_j` in rows j−1, j, j+1) and the
//! tridiagonal (n−2)² matrix `R` (`R_jj = (h_{j−1} + h_j)/3`, `R_{j,j+1} = h_j/6`), a natural
//! spline satisfies `Qᵀg = Rγ` and `∫ f''² = γᵀRγ`. **Reinsch's algorithm**: with
//! `W = diag(w)`,
//!
//! ```text
//! (R + λ QᵀW⁻¹Q) γ = Qᵀy,        g = y − λ W⁻¹Q γ.
//! ```
//!
//! `B = R + λQᵀW⁻¹Q` is symmetric positive definite and pentadiagonal: one banded LDLᵀ
//! factorization and two banded substitutions, O(n). The residual `y − g = λW⁻¹Qγ` is formed
//! directly, so it has no cancellation even when λ is tiny.
//!
//! # Choosing λ
//!
//! The fit is `g = A(λ) y` with the hat matrix `A = (W + λQR⁻¹Qᵀ)⁻¹W`, and
//! `I − A = λW⁻¹Q B⁻¹ Qᵀ`, so `tr(I − A) = λ tr(B⁻¹ · QᵀW⁻¹Q)`. `QᵀW⁻¹Q` is pentadiagonal,
//! so only the entries of `B⁻¹` within two diagonals are needed; **Hutchinson & de Hoog
//! (1985)** get exactly those from the LDLᵀ factor by the backward recurrence
//! `Σ_kl = −Σ_{p>k} L_pk Σ_pl` (l > k), `Σ_kk = 1/d_k − Σ_{p>k} L_pk Σ_pk`, in O(n). The
//! effective degrees of freedom are `df = tr A = n − tr(I − A)` (n at λ → 0, interpolation; 2
//! at λ → ∞, the weighted least-squares line).
//!
//! * [`Smoothing::Gcv`]: minimize the generalized cross-validation score (Craven & Wahba 1979)
//!   `V(λ) = n Σ w_i (y_i − g_i)² / (n − df)²`. V is evaluated on a grid in log λ, half a decade
//!   apart, over equivalent bandwidths `(λ h̄ / w̄)^{1/4}` from a tenth of the mean step `h̄` to
//!   the whole time span (about 23 decades of λ for 30 000 rows); the grid's best point and
//!   its two neighbours bracket the minimum, which golden-section search refines to 10⁻⁴ of a
//!   decade. A coarse grid first, not a local search from one start: V can be flat or have
//!   shallow local minima far from the main one over such a range, and 50–70 evaluations of
//!   O(n) each are cheap (30 000 rows: tens of milliseconds).
//! * [`Smoothing::NoiseStd`]: a stated noise level σ: the λ at which the residual mean square
//!   `Σ w_i (y_i − g_i)² / n` equals σ² (Reinsch's own condition; the residual sum of squares
//!   grows monotonically with λ, so there is one such λ: bracketed on the same grid, then
//!   bisection in log λ). This is the discrepancy principle: it smooths somewhat more than
//!   GCV, because the residual of a good fit has only `n − df` degrees of freedom. Matching
//!   the unbiased `Σ w r² / (n − df)` instead would be ill-posed: for white noise that ratio
//!   approaches σ² from below over decades of λ, so the sample's own noise picks the crossing.
//! * [`Smoothing::Lambda`]: a given λ (> 0, in the units of the problem: time in the data's
//!   units, values squared times weights).
//!
//! When the choice falls on an end of the search range (a GCV minimum at the range's end,
//! or a σ above the straight line's residual or below the interpolant's),
//! [`SmoothingFit::at_search_bound`] says so.
//!
//! # Numerics
//!
//! Internally time is mapped to [0, 1] (`u = (t − t_0)/T`), weights divided by their mean and
//! values centred and divided by their largest deviation, so λ is searched on a scale-free
//! range and nothing overflows for any finite data; λ is reported back in the data's units
//! (`λ = λ_u T³ w̄`). Steps shorter than 10⁻¹² of the span are refused. For even steps the
//! condition number of B is at most `3 + 48 λ_u (n−1)³` (R's eigenvalues lie in [h/3, h],
//! QᵀQ's in (0, 16/h²]); the searches stop where that bound reaches 10¹², so long series are
//! searched up to a smaller bandwidth than the whole span (30 000 rows: 1.3 % of the span,
//! 0.76 s of a 60 s recording, against GCV choices of ~0.01 s for joint motion with 1e-4 rad
//! noise). A given λ above that is used as is; its fit is a near-straight line whose reported
//! degrees of freedom may then be off by a few tenths.

use super::spline::{Knots, SplineError};
use std::fmt;

/// Fewest samples a smoothing spline accepts.
pub const MIN_POINTS: usize = 4;

/// Shortest step accepted, relative to the time span.
const MIN_RELATIVE_STEP: f64 = 1e-12;

/// Largest condition bound of B searched: above it the banded trace loses its digits (at
/// 30 000 rows and the whole span as bandwidth the bound is 4e19 and tr A came out below 2).
const MAX_CONDITION: f64 = 1e12;

/// Grid spacing of the λ search, in decades.
const GRID_DECADES: f64 = 0.5;

/// Golden-section tolerance of the GCV refinement, in decades.
const GCV_TOLERANCE_DECADES: f64 = 1e-4;

/// How the smoothing parameter λ is chosen.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Smoothing {
    /// Minimize the generalized cross-validation score.
    Gcv,
    /// The λ whose root mean square residual is this noise level (> 0, the values' units).
    NoiseStd(f64),
    /// This λ (> 0).
    Lambda(f64),
}

impl fmt::Display for Smoothing {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Smoothing::Gcv => f.write_str("gcv"),
            Smoothing::NoiseStd(s) => write!(f, "noise={s}"),
            Smoothing::Lambda(l) => write!(f, "lambda={l}"),
        }
    }
}

/// What a fit chose and how well it fits.
#[derive(Clone, Debug, PartialEq)]
pub struct SmoothingFit {
    /// The rule asked for.
    pub smoothing: Smoothing,
    /// The smoothing parameter, in the data's units.
    pub lambda: f64,
    /// GCV score `n Σ w r² / (n − df)²` at λ (values' units squared times weights).
    pub gcv: f64,
    /// Effective degrees of freedom `tr A(λ)`, between 2 and n.
    pub dof: f64,
    /// Residual standard deviation `sqrt(Σ w r² / (n − df))`: the noise estimate.
    pub residual_std: f64,
    /// Root mean square residual `sqrt(Σ w r² / n)` (σ for [`Smoothing::NoiseStd`]).
    pub rms_residual: f64,
    /// λ lies at an end of the search range (see the module docs); never for a given λ.
    pub at_search_bound: bool,
    /// Factorizations done to choose λ and fit.
    pub evaluations: usize,
}

/// Why samples cannot be smoothed.
#[derive(Clone, Debug, PartialEq)]
pub enum SmoothingError {
    /// Fewer than [`MIN_POINTS`] samples.
    TooFewPoints {
        /// Samples given.
        got: usize,
    },
    /// Time `index` is not finite or not strictly greater than the one before.
    NotIncreasing {
        /// Index of the offending time.
        index: usize,
    },
    /// A step shorter than 10⁻¹² of the time span.
    StepTooSmall {
        /// Index of the later time of the step.
        index: usize,
        /// The step.
        step: f64,
        /// The time span.
        span: f64,
    },
    /// `what` (values or weights) has the wrong length.
    Length {
        /// Which input.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The number of times.
        expected: usize,
    },
    /// A value is not finite.
    NonFiniteValue {
        /// Its index.
        index: usize,
        /// The value.
        value: f64,
    },
    /// A weight is not finite and positive.
    BadWeight {
        /// Its index.
        index: usize,
        /// The weight.
        value: f64,
    },
    /// λ or σ is not finite and positive.
    BadParameter {
        /// `lambda` or `noise`.
        name: &'static str,
        /// The value given.
        value: f64,
    },
    /// The fit is not finite although the inputs are (values so large that their second
    /// differences overflow).
    NonFiniteFit,
}

impl fmt::Display for SmoothingError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SmoothingError::TooFewPoints { got } => write!(
                f,
                "a smoothing spline needs at least {MIN_POINTS} samples, got {got}"
            ),
            SmoothingError::NotIncreasing { index } => write!(
                f,
                "time {index} is not finite or not strictly greater than the one before"
            ),
            SmoothingError::StepTooSmall { index, step, span } => write!(
                f,
                "the step to time {index} is {step}, shorter than 1e-12 of the span {span}"
            ),
            SmoothingError::Length {
                what,
                got,
                expected,
            } => write!(f, "{got} {what} for {expected} times"),
            SmoothingError::NonFiniteValue { index, value } => {
                write!(f, "value {index} is {value}, not finite")
            }
            SmoothingError::BadWeight { index, value } => {
                write!(
                    f,
                    "weight {index} is {value}; weights must be finite and > 0"
                )
            }
            SmoothingError::BadParameter { name, value } => {
                write!(f, "{name} must be finite and > 0, got {value}")
            }
            SmoothingError::NonFiniteFit => f.write_str(
                "the smoothing spline is not finite (values too large for their time steps)",
            ),
        }
    }
}

impl std::error::Error for SmoothingError {}

/// Times and weights, normalized, with the bands of R, Q and QᵀW⁻¹Q: everything that does
/// not depend on the values, so many columns on the same times share it.
#[derive(Clone, Debug)]
pub struct Smoother {
    knots: Knots,
    /// Time span T = t_{n−1} − t_0.
    span: f64,
    /// Mean weight w̄.
    mean_weight: f64,
    /// Normalized weights w_i / w̄ and their inverses.
    w: Vec<f64>,
    var: Vec<f64>,
    /// Q's three entries per column k (knot k+1): rows k, k+1, k+2 (normalized time).
    q_lo: Vec<f64>,
    q_mid: Vec<f64>,
    q_hi: Vec<f64>,
    /// R: diagonal and first super-diagonal.
    r0: Vec<f64>,
    r1: Vec<f64>,
    /// P = QᵀW⁻¹Q: diagonal, first and second super-diagonal.
    p0: Vec<f64>,
    p1: Vec<f64>,
    p2: Vec<f64>,
}

/// One column's normalized values and right-hand side.
struct Column<'a> {
    y: &'a [f64],
    /// Largest |y − mean| (1 for a constant column).
    scale: f64,
    /// Qᵀ ỹ with ỹ = y / scale (the centring cancels in Qᵀ).
    rhs: Vec<f64>,
}

/// Banded LDLᵀ of B: pivots d, sub-diagonals a (L_{k+1,k}) and c (L_{k+2,k}).
struct Factor {
    d: Vec<f64>,
    a: Vec<f64>,
    c: Vec<f64>,
}

/// The fit at one λ (normalized units).
#[derive(Clone, Copy, Debug)]
struct Point {
    log_lam: f64,
    /// Σ w̃ r̃².
    rss: f64,
    /// n − df = tr(I − A).
    resid_dof: f64,
}

impl Point {
    fn gcv(&self, n: usize) -> f64 {
        let v = n as f64 * self.rss / (self.resid_dof * self.resid_dof);
        if v.is_finite() { v } else { f64::INFINITY }
    }

    /// Σ w̃ r̃² / n.
    fn mean_square(&self, n: usize) -> f64 {
        self.rss / n as f64
    }
}

impl Smoother {
    /// Prepares times `t` (finite, strictly increasing, at least [`MIN_POINTS`]) with optional
    /// weights (finite, > 0; default all 1).
    pub fn new(t: &[f64], weights: Option<&[f64]>) -> Result<Smoother, SmoothingError> {
        let knots = Knots::new(t, MIN_POINTS).map_err(|e| match e {
            SplineError::TooFewKnots { got } => SmoothingError::TooFewPoints { got },
            SplineError::NotIncreasing { index } => SmoothingError::NotIncreasing { index },
        })?;
        let n = t.len();
        let span = t[n - 1] - t[0];
        if !span.is_finite() {
            return Err(SmoothingError::NotIncreasing { index: n - 1 });
        }
        if let Some((i, &step)) = knots
            .steps()
            .iter()
            .enumerate()
            .find(|(_, h)| **h < MIN_RELATIVE_STEP * span)
        {
            return Err(SmoothingError::StepTooSmall {
                index: i + 1,
                step,
                span,
            });
        }
        let raw: Vec<f64> = match weights {
            None => vec![1.0; n],
            Some(w) => {
                if w.len() != n {
                    return Err(SmoothingError::Length {
                        what: "weights",
                        got: w.len(),
                        expected: n,
                    });
                }
                if let Some((index, &value)) = w
                    .iter()
                    .enumerate()
                    .find(|(_, v)| !(v.is_finite() && **v > 0.0))
                {
                    return Err(SmoothingError::BadWeight { index, value });
                }
                w.to_vec()
            }
        };
        // Mean without overflow for weights near f64::MAX.
        let mean_weight = raw.iter().map(|v| v / n as f64).sum::<f64>();
        let w: Vec<f64> = raw.iter().map(|v| v / mean_weight).collect();
        let var: Vec<f64> = w.iter().map(|v| 1.0 / v).collect();
        let h: Vec<f64> = knots.steps().iter().map(|s| s / span).collect();
        let m = n - 2;
        let (mut q_lo, mut q_mid, mut q_hi) = (vec![0.0; m], vec![0.0; m], vec![0.0; m]);
        let (mut r0, mut r1) = (vec![0.0; m], vec![0.0; m]);
        for k in 0..m {
            q_lo[k] = 1.0 / h[k];
            q_hi[k] = 1.0 / h[k + 1];
            q_mid[k] = -q_lo[k] - q_hi[k];
            r0[k] = (h[k] + h[k + 1]) / 3.0;
            if k + 1 < m {
                r1[k] = h[k + 1] / 6.0;
            }
        }
        let (mut p0, mut p1, mut p2) = (vec![0.0; m], vec![0.0; m], vec![0.0; m]);
        for k in 0..m {
            p0[k] = q_lo[k] * q_lo[k] * var[k]
                + q_mid[k] * q_mid[k] * var[k + 1]
                + q_hi[k] * q_hi[k] * var[k + 2];
            if k + 1 < m {
                p1[k] = q_mid[k] * q_lo[k + 1] * var[k + 1] + q_hi[k] * q_mid[k + 1] * var[k + 2];
            }
            if k + 2 < m {
                p2[k] = q_hi[k] * q_lo[k + 2] * var[k + 2];
            }
        }
        Ok(Smoother {
            knots,
            span,
            mean_weight,
            w,
            var,
            q_lo,
            q_mid,
            q_hi,
            r0,
            r1,
            p0,
            p1,
            p2,
        })
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.w.len()
    }

    /// Always false: a smoother has at least [`MIN_POINTS`] samples.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// The times.
    pub fn times(&self) -> &[f64] {
        self.knots.x()
    }

    /// The smoothing spline of values `y` (one per time) with λ chosen by `smoothing`.
    pub fn fit(&self, y: &[f64], smoothing: Smoothing) -> Result<SmoothingSpline, SmoothingError> {
        let n = self.len();
        if y.len() != n {
            return Err(SmoothingError::Length {
                what: "values",
                got: y.len(),
                expected: n,
            });
        }
        if let Some((index, &value)) = y.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(SmoothingError::NonFiniteValue { index, value });
        }
        match smoothing {
            Smoothing::Gcv => {}
            Smoothing::NoiseStd(value) | Smoothing::Lambda(value) => {
                if !(value.is_finite() && value > 0.0) {
                    let name = if matches!(smoothing, Smoothing::Lambda(_)) {
                        "lambda"
                    } else {
                        "noise"
                    };
                    return Err(SmoothingError::BadParameter { name, value });
                }
            }
        }
        let column = self.column(y);
        let mut factor = Factor {
            d: vec![0.0; n - 2],
            a: vec![0.0; n - 2],
            c: vec![0.0; n - 2],
        };
        let mut gamma = vec![0.0; n - 2];
        let mut evaluations = 0;
        let mut eval = |log_lam: f64| {
            evaluations += 1;
            self.evaluate(&column, log_lam, &mut factor, &mut gamma)
        };
        let (point, at_search_bound) = match smoothing {
            Smoothing::Lambda(lam) => {
                let lam_u = lam / (self.span.powi(3) * self.mean_weight);
                if !(lam_u.is_finite() && lam_u > 0.0) {
                    return Err(SmoothingError::BadParameter {
                        name: "lambda",
                        value: lam,
                    });
                }
                (eval(lam_u.log10()), false)
            }
            Smoothing::Gcv => self.choose_gcv(&mut eval),
            Smoothing::NoiseStd(sigma) => {
                let target = (sigma / column.scale).powi(2) / self.mean_weight;
                self.choose_noise(target, &mut eval)
            }
        };
        // The last evaluation must be the chosen λ, so `gamma` holds its solution.
        let point = eval(point.log_lam);
        self.spline(
            &column,
            point,
            gamma,
            smoothing,
            at_search_bound,
            evaluations,
        )
    }

    fn column<'a>(&self, y: &'a [f64]) -> Column<'a> {
        let n = y.len();
        let mean = y.iter().map(|v| v / n as f64).sum::<f64>();
        let dev = y.iter().fold(0.0f64, |m, v| m.max((v - mean).abs()));
        let scale = if dev > 0.0 && dev.is_finite() {
            dev
        } else {
            1.0
        };
        let rhs = (0..n - 2)
            .map(|k| {
                let (a, b, c) = (y[k] / scale, y[k + 1] / scale, y[k + 2] / scale);
                (c - b) * self.q_hi[k] - (b - a) * self.q_lo[k]
            })
            .collect();
        Column { y, scale, rhs }
    }

    /// The search grid in log10 λ_u: bandwidths from h̄/10 to the whole span, or to where
    /// B's condition bound `3 + 48 λ_u (n−1)³` reaches [`MAX_CONDITION`], if that is lower.
    fn grid(&self) -> Vec<f64> {
        let steps = (self.len() - 1) as f64;
        // λ_u = b⁴ / h̄ with h̄ = 1/steps: b = h̄/10 gives 1e-4 h̄³, b = 1 gives 1/h̄.
        let lo = -4.0 - 3.0 * steps.log10();
        let hi = steps
            .log10()
            .min((MAX_CONDITION / 48.0).log10() - 3.0 * steps.log10());
        let count = ((hi - lo) / GRID_DECADES).ceil() as usize;
        (0..=count)
            .map(|i| lo + (hi - lo) * i as f64 / count as f64)
            .collect()
    }

    fn choose_gcv(&self, eval: &mut impl FnMut(f64) -> Point) -> (Point, bool) {
        let n = self.len();
        let grid: Vec<Point> = self.grid().into_iter().map(&mut *eval).collect();
        let best = (0..grid.len())
            .min_by(|&i, &j| grid[i].gcv(n).total_cmp(&grid[j].gcv(n)))
            .unwrap_or(0);
        let last = grid.len() - 1;
        let (mut a, mut b) = (
            grid[best.saturating_sub(1)].log_lam,
            grid[(best + 1).min(last)].log_lam,
        );
        // Golden section on [a, b], which holds the grid's best point.
        let inv_phi = (5f64.sqrt() - 1.0) / 2.0;
        let mut c = b - inv_phi * (b - a);
        let mut d = a + inv_phi * (b - a);
        let (mut fc, mut fd) = (eval(c), eval(d));
        while b - a > GCV_TOLERANCE_DECADES {
            if fc.gcv(n) <= fd.gcv(n) {
                (b, d, fd) = (d, c, fc);
                c = b - inv_phi * (b - a);
                fc = eval(c);
            } else {
                (a, c, fc) = (c, d, fd);
                d = a + inv_phi * (b - a);
                fd = eval(d);
            }
        }
        let refined = if fc.gcv(n) <= fd.gcv(n) { fc } else { fd };
        let chosen = if grid[best].gcv(n) < refined.gcv(n) {
            grid[best]
        } else {
            refined
        };
        let at_bound = (best == 0 || best == last)
            && (chosen.log_lam - grid[best].log_lam).abs() < 2.0 * GCV_TOLERANCE_DECADES;
        (chosen, at_bound)
    }

    fn choose_noise(&self, target: f64, eval: &mut impl FnMut(f64) -> Point) -> (Point, bool) {
        let n = self.len();
        let mut below: Option<Point> = None;
        for g in self.grid() {
            let p = eval(g);
            if p.mean_square(n) < target {
                below = Some(p);
                continue;
            }
            let Some(mut lo) = below else {
                return (p, true); // even the least smoothing leaves more than σ²
            };
            // Bisection in log λ between the last point below and this one.
            let mut hi = p;
            for _ in 0..60 {
                let mid = eval(0.5 * (lo.log_lam + hi.log_lam));
                if (mid.mean_square(n) / target - 1.0).abs() < 1e-10 {
                    return (mid, false);
                }
                if mid.mean_square(n) >= target {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            return (hi, false);
        }
        // σ² above even the straight line's residual mean square: the smoothest fit searched.
        (below.expect("the grid has points"), true)
    }

    /// Factorizes B at λ_u = 10^log_lam, solves for γ (into `gamma`), and returns the
    /// residual sum of squares and tr(I − A).
    fn evaluate(&self, column: &Column, log_lam: f64, f: &mut Factor, gamma: &mut [f64]) -> Point {
        let lam = 10f64.powf(log_lam);
        let m = self.len() - 2;
        // LDLᵀ of the pentadiagonal B = R + λP.
        for k in 0..m {
            let b0 = self.r0[k] + lam * self.p0[k];
            let b1 = self.r1[k] + lam * self.p1[k];
            let b2 = lam * self.p2[k];
            let mut d = b0;
            if k >= 1 {
                d -= f.a[k - 1] * f.a[k - 1] * f.d[k - 1];
            }
            if k >= 2 {
                d -= f.c[k - 2] * f.c[k - 2] * f.d[k - 2];
            }
            f.d[k] = d;
            let mut a = b1;
            if k >= 1 {
                a -= f.c[k - 1] * f.d[k - 1] * f.a[k - 1];
            }
            f.a[k] = if k + 1 < m { a / d } else { 0.0 };
            f.c[k] = if k + 2 < m { b2 / d } else { 0.0 };
        }
        // B γ = Qᵀỹ: L z = rhs, then Lᵀ γ = D⁻¹ z.
        for k in 0..m {
            let mut z = column.rhs[k];
            if k >= 1 {
                z -= f.a[k - 1] * gamma[k - 1];
            }
            if k >= 2 {
                z -= f.c[k - 2] * gamma[k - 2];
            }
            gamma[k] = z;
        }
        for k in (0..m).rev() {
            let mut g = gamma[k] / f.d[k];
            if k + 1 < m {
                g -= f.a[k] * gamma[k + 1];
            }
            if k + 2 < m {
                g -= f.c[k] * gamma[k + 2];
            }
            gamma[k] = g;
        }
        // r̃ = λ W̃⁻¹ Q γ, and Σ w̃ r̃².
        let mut rss = 0.0;
        for i in 0..m + 2 {
            let r = lam * self.var[i] * self.q_gamma(gamma, i);
            rss += self.w[i] * r * r;
        }
        // tr(B⁻¹P) from the band of B⁻¹ (Hutchinson & de Hoog), backward.
        let (mut s0_1, mut s0_2, mut s1_1) = (0.0, 0.0, 0.0); // Σ_{k+1,k+1}, Σ_{k+2,k+2}, Σ_{k+1,k+2}
        let mut trace = 0.0;
        for k in (0..m).rev() {
            let (a, c) = (f.a[k], f.c[k]);
            let s2 = -a * s1_1 - c * s0_2;
            let s1 = -a * s0_1 - c * s1_1;
            let s0 = 1.0 / f.d[k] - a * s1 - c * s2;
            trace += s0 * self.p0[k] + 2.0 * (s1 * self.p1[k] + s2 * self.p2[k]);
            (s0_2, s0_1, s1_1) = (s0_1, s0, s1);
        }
        Point {
            log_lam,
            rss,
            resid_dof: lam * trace,
        }
    }

    /// (Qγ)_i for interior second derivatives γ (γ at the ends is 0).
    fn q_gamma(&self, gamma: &[f64], i: usize) -> f64 {
        let m = gamma.len();
        let mut v = 0.0;
        if i < m {
            v += self.q_lo[i] * gamma[i];
        }
        if i >= 1 && i - 1 < m {
            v += self.q_mid[i - 1] * gamma[i - 1];
        }
        if i >= 2 && i - 2 < m {
            v += self.q_hi[i - 2] * gamma[i - 2];
        }
        v
    }

    fn spline(
        &self,
        column: &Column,
        point: Point,
        gamma: Vec<f64>,
        smoothing: Smoothing,
        at_search_bound: bool,
        evaluations: usize,
    ) -> Result<SmoothingSpline, SmoothingError> {
        let n = self.len();
        let lam = 10f64.powf(point.log_lam);
        let s = column.scale;
        let values: Vec<f64> = (0..n)
            .map(|i| column.y[i] - s * lam * self.var[i] * self.q_gamma(&gamma, i))
            .collect();
        let t2 = self.span * self.span;
        let mut second = vec![0.0; n];
        for (k, g) in gamma.iter().enumerate() {
            second[k + 1] = s * g / t2;
        }
        let rss = s * s * self.mean_weight * point.rss;
        let resid_dof = point.resid_dof;
        let fit = SmoothingFit {
            smoothing,
            lambda: lam * self.span.powi(3) * self.mean_weight,
            gcv: n as f64 * rss / (resid_dof * resid_dof),
            dof: n as f64 - resid_dof,
            residual_std: (rss / resid_dof).sqrt(),
            rms_residual: (rss / n as f64).sqrt(),
            at_search_bound,
            evaluations,
        };
        if values.iter().chain(&second).any(|v| !v.is_finite())
            || !(fit.lambda.is_finite() && fit.dof.is_finite())
        {
            return Err(SmoothingError::NonFiniteFit);
        }
        Ok(SmoothingSpline {
            knots: self.knots.clone(),
            values,
            second,
            fit,
        })
    }
}

/// Values and derivatives of a curve at its knots.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AtKnots {
    /// f(t_i).
    pub value: Vec<f64>,
    /// f'(t_i).
    pub first: Vec<f64>,
    /// f''(t_i).
    pub second: Vec<f64>,
}

/// A fitted smoothing spline: a natural cubic spline with knots at the data times, linear
/// outside them.
#[derive(Clone, Debug, PartialEq)]
pub struct SmoothingSpline {
    knots: Knots,
    /// f(t_i).
    values: Vec<f64>,
    /// f''(t_i), zero at both ends.
    second: Vec<f64>,
    fit: SmoothingFit,
}

impl SmoothingSpline {
    /// [`Smoother::new`] then [`Smoother::fit`], for one column.
    pub fn fit(
        t: &[f64],
        y: &[f64],
        weights: Option<&[f64]>,
        smoothing: Smoothing,
    ) -> Result<SmoothingSpline, SmoothingError> {
        Smoother::new(t, weights)?.fit(y, smoothing)
    }

    /// What was chosen and how well it fits.
    pub fn fit_info(&self) -> &SmoothingFit {
        &self.fit
    }

    /// The fitted values f(t_i) at the data times.
    pub fn fitted(&self) -> &[f64] {
        &self.values
    }

    /// The segment holding `t` (see [`Knots::segment`]).
    pub fn segment(&self, t: f64) -> usize {
        self.knots.segment(t)
    }

    /// Value at `t`.
    pub fn value(&self, t: f64) -> f64 {
        self.derivatives(t).0
    }

    /// Value, first and second derivative at `t`; outside the data's times the spline
    /// continues as a straight line (the natural spline's extension: f'' = 0 there).
    pub fn derivatives(&self, t: f64) -> (f64, f64, f64) {
        let x = self.knots.x();
        let n = x.len();
        let end = if t < x[0] {
            0
        } else if t > x[n - 1] {
            n - 1
        } else {
            let i = self.knots.segment(t);
            return self
                .knots
                .eval_derivatives(&self.values, &self.second, i, t);
        };
        let (v, d, _) =
            self.knots
                .eval_derivatives(&self.values, &self.second, end.min(n - 2), x[end]);
        (v + d * (t - x[end]), d, 0.0)
    }

    /// f, f' and f'' at every data time.
    pub fn at_knots(&self) -> AtKnots {
        let x = self.knots.x();
        let n = x.len();
        let mut out = AtKnots {
            value: Vec::with_capacity(n),
            first: Vec::with_capacity(n),
            second: Vec::with_capacity(n),
        };
        for (i, &t) in x.iter().enumerate() {
            let (v, d, dd) =
                self.knots
                    .eval_derivatives(&self.values, &self.second, i.min(n - 2), t);
            out.value.push(v);
            out.first.push(d);
            out.second.push(dd);
        }
        out
    }
}

#[cfg(test)]
#[path = "smoothing_tests.rs"]
mod tests;
