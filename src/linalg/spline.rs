//! The crate's one cubic spline: **not-a-knot** interpolation with value, first and second
//! derivative.
//!
//! # Math
//!
//! On knots `x_0 < … < x_{n−1}` (n ≥ 4) with values `y_i`, the spline is cubic on every
//! segment `[x_i, x_{i+1}]`, twice continuously differentiable, and its third derivative is
//! also continuous at `x_1` and `x_{n−2}` (not-a-knot). A not-a-knot spline through samples
//! of a cubic polynomial is that polynomial, so cubics are reproduced exactly (to rounding).
//!
//! With second derivatives `M_i`, `h_i = x_{i+1} − x_i` and `Δ_i = (y_{i+1} − y_i) / h_i`,
//! the interior equations
//! `h_{i−1} M_{i−1} + 2(h_{i−1} + h_i) M_i + h_i M_{i+1} = 6(Δ_i − Δ_{i−1})` plus the two
//! not-a-knot equations `M_0 = ((h_0+h_1) M_1 − h_0 M_2) / h_1` and
//! `M_{n−1} = ((a+b) M_{n−2} − b M_{n−3}) / a` (`a = h_{n−3}`, `b = h_{n−2}`) are reduced to a
//! diagonally dominant tridiagonal system in `M_1 … M_{n−2}`. [`NotAKnot`] factorizes it once
//! for the knots (Thomas algorithm), so many columns on the same knots cost O(n) each.
//!
//! On segment i, with `A = x_{i+1} − x` and `B = x − x_i`:
//!
//! ```text
//! s(x)   = M_i A³/(6h) + M_{i+1} B³/(6h) + (y_i/h − M_i h/6) A + (y_{i+1}/h − M_{i+1} h/6) B
//! s'(x)  = −M_i A²/(2h) + M_{i+1} B²/(2h) + Δ_i − (M_{i+1} − M_i) h/6
//! s''(x) = (M_i A + M_{i+1} B) / h
//! ```
//!
//! Outside `[x_0, x_{n−1}]` the end segments' cubics extend (extrapolate); callers that must
//! not extrapolate clip or hold first.

use std::fmt;

/// Why knots cannot carry a spline.
#[derive(Clone, Debug, PartialEq)]
pub enum SplineError {
    /// Fewer than 4 knots (a not-a-knot spline needs 4).
    TooFewKnots {
        /// Knots given.
        got: usize,
    },
    /// Knot `index` is not finite or not strictly greater than the one before.
    NotIncreasing {
        /// Index of the offending knot.
        index: usize,
    },
}

impl fmt::Display for SplineError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SplineError::TooFewKnots { got } => {
                write!(f, "a cubic spline needs at least 4 knots, got {got}")
            }
            SplineError::NotIncreasing { index } => write!(
                f,
                "knot {index} is not finite or not strictly greater than the one before"
            ),
        }
    }
}

impl std::error::Error for SplineError {}

/// Knots `x_0 < … < x_{n−1}` with their steps `h_i = x_{i+1} − x_i`: the segment lookup and
/// the piecewise-cubic evaluation from values and second derivatives at the knots (the module
/// formulas), shared by every cubic spline of the crate (this not-a-knot interpolant and the
/// smoothing spline of [`crate::linalg::smoothing`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Knots {
    x: Vec<f64>,
    h: Vec<f64>,
}

impl Knots {
    /// Checks that `x` has at least `min` (≥ 2) entries, all finite and strictly increasing.
    pub fn new(x: &[f64], min: usize) -> Result<Knots, SplineError> {
        let n = x.len();
        if n < min.max(2) {
            return Err(SplineError::TooFewKnots { got: n });
        }
        if let Some(index) = (0..n).find(|&i| !x[i].is_finite() || (i > 0 && x[i] <= x[i - 1])) {
            return Err(SplineError::NotIncreasing { index });
        }
        Ok(Knots {
            x: x.to_vec(),
            h: x.windows(2).map(|w| w[1] - w[0]).collect(),
        })
    }

    /// The knots.
    pub fn x(&self) -> &[f64] {
        &self.x
    }

    /// The steps `h_i = x_{i+1} − x_i` (one fewer than the knots).
    pub fn steps(&self) -> &[f64] {
        &self.h
    }

    /// The segment `i` (`0 ≤ i ≤ n − 2`) whose interval `[x_i, x_{i+1}]` holds `x`; the end
    /// segments for points outside.
    pub fn segment(&self, x: f64) -> usize {
        let n = self.x.len();
        // first knot index > x, minus one, kept in 0..=n-2
        self.x.partition_point(|&k| k <= x).clamp(1, n - 1) - 1
    }

    /// Value on segment `i` at `x`, for values `y` and second derivatives `mm` at the knots.
    pub fn eval(&self, y: &[f64], mm: &[f64], i: usize, x: f64) -> f64 {
        let h = self.h[i];
        let (a, b) = (self.x[i + 1] - x, x - self.x[i]);
        mm[i] * a * a * a / (6.0 * h)
            + mm[i + 1] * b * b * b / (6.0 * h)
            + (y[i] / h - mm[i] * h / 6.0) * a
            + (y[i + 1] / h - mm[i + 1] * h / 6.0) * b
    }

    /// Value, first and second derivative on segment `i` at `x`.
    pub fn eval_derivatives(&self, y: &[f64], mm: &[f64], i: usize, x: f64) -> (f64, f64, f64) {
        let h = self.h[i];
        let (a, b) = (self.x[i + 1] - x, x - self.x[i]);
        let slope = (y[i + 1] - y[i]) / h;
        (
            self.eval(y, mm, i, x),
            (-mm[i] * a * a + mm[i + 1] * b * b) / (2.0 * h) + slope
                - (mm[i + 1] - mm[i]) * h / 6.0,
            (mm[i] * a + mm[i + 1] * b) / h,
        )
    }
}

/// The factorized not-a-knot system for fixed knots; values are passed per column.
#[derive(Clone, Debug, PartialEq)]
pub struct NotAKnot {
    knots: Knots,
    /// Tridiagonal system on M_1..M_{n-2}: sub-diagonal, and the Thomas factors.
    sub: Vec<f64>,
    cprime: Vec<f64>,
    denom: Vec<f64>,
}

impl NotAKnot {
    /// Factorizes the system for knots `x` (finite, strictly increasing, at least 4).
    pub fn new(x: &[f64]) -> Result<NotAKnot, SplineError> {
        let knots = Knots::new(x, 4)?;
        let n = x.len();
        let h = knots.steps();
        let m = n - 2;
        let mut sub = vec![0.0; m];
        let mut diag = vec![0.0; m];
        let mut sup = vec![0.0; m];
        for k in 0..m {
            let i = k + 1;
            sub[k] = h[i - 1];
            diag[k] = 2.0 * (h[i - 1] + h[i]);
            sup[k] = h[i];
        }
        // M_0 = ((h0+h1) M_1 − h0 M_2) / h1 substituted into the first interior row.
        let (h0, h1) = (h[0], h[1]);
        diag[0] = (h0 + h1) * (h0 + 2.0 * h1) / h1;
        sup[0] = (h1 * h1 - h0 * h0) / h1;
        // M_{n−1} = ((a+b) M_{n−2} − b M_{n−3}) / a with a = h_{n−3}, b = h_{n−2}.
        let (a, b) = (h[n - 3], h[n - 2]);
        diag[m - 1] = (a + b) * (2.0 * a + b) / a;
        sub[m - 1] = (a * a - b * b) / a;
        let mut cprime = vec![0.0; m];
        let mut denom = vec![0.0; m];
        for k in 0..m {
            let d = diag[k] - if k > 0 { sub[k] * cprime[k - 1] } else { 0.0 };
            denom[k] = d;
            cprime[k] = if k + 1 < m { sup[k] / d } else { 0.0 };
        }
        Ok(NotAKnot {
            knots,
            sub,
            cprime,
            denom,
        })
    }

    /// The knots.
    pub fn knots(&self) -> &[f64] {
        self.knots.x()
    }

    /// Writes the second derivatives `M_i` of the spline through `y` (one value per knot)
    /// into `mm` (same length).
    pub fn second_derivatives(&self, y: &[f64], mm: &mut [f64]) {
        let n = self.knots.x.len();
        debug_assert!(y.len() == n && mm.len() == n);
        let m = n - 2;
        let h = &self.knots.h;
        let mut dprime = vec![0.0; m];
        for k in 0..m {
            let i = k + 1;
            let r = 6.0 * ((y[i + 1] - y[i]) / h[i] - (y[i] - y[i - 1]) / h[i - 1]);
            let prev = if k > 0 {
                self.sub[k] * dprime[k - 1]
            } else {
                0.0
            };
            dprime[k] = (r - prev) / self.denom[k];
        }
        for k in (0..m).rev() {
            let next = if k + 1 < m {
                self.cprime[k] * mm[k + 2]
            } else {
                0.0
            };
            mm[k + 1] = dprime[k] - next;
        }
        let (h0, h1) = (h[0], h[1]);
        mm[0] = ((h0 + h1) * mm[1] - h0 * mm[2]) / h1;
        let (a, b) = (h[n - 3], h[n - 2]);
        mm[n - 1] = ((a + b) * mm[n - 2] - b * mm[n - 3]) / a;
    }

    /// The segment holding `x` (see [`Knots::segment`]).
    pub fn segment(&self, x: f64) -> usize {
        self.knots.segment(x)
    }

    /// Value on segment `i` at `x`, for values `y` and second derivatives `mm`.
    pub fn eval(&self, y: &[f64], mm: &[f64], i: usize, x: f64) -> f64 {
        self.knots.eval(y, mm, i, x)
    }

    /// Value, first and second derivative on segment `i` at `x`.
    pub fn eval_derivatives(&self, y: &[f64], mm: &[f64], i: usize, x: f64) -> (f64, f64, f64) {
        self.knots.eval_derivatives(y, mm, i, x)
    }
}

/// A not-a-knot spline through one column of values: [`NotAKnot`] plus the values and their
/// second derivatives.
#[derive(Clone, Debug, PartialEq)]
pub struct CubicSpline {
    system: NotAKnot,
    y: Vec<f64>,
    mm: Vec<f64>,
}

impl CubicSpline {
    /// The spline through `(x_i, y_i)`; `y` must have one value per knot.
    pub fn new(x: &[f64], y: &[f64]) -> Result<CubicSpline, SplineError> {
        Self::on(NotAKnot::new(x)?, y)
    }

    /// The spline through `y` on an already factorized system (`y.len()` must equal the
    /// number of knots; otherwise `TooFewKnots` reports the length given).
    pub fn on(system: NotAKnot, y: &[f64]) -> Result<CubicSpline, SplineError> {
        if y.len() != system.knots.x.len() {
            return Err(SplineError::TooFewKnots { got: y.len() });
        }
        let mut mm = vec![0.0; y.len()];
        system.second_derivatives(y, &mut mm);
        Ok(CubicSpline {
            system,
            y: y.to_vec(),
            mm,
        })
    }

    /// The segment holding `x` (see [`NotAKnot::segment`]).
    pub fn segment(&self, x: f64) -> usize {
        self.system.segment(x)
    }

    /// Value at `x`.
    pub fn value(&self, x: f64) -> f64 {
        let i = self.system.segment(x);
        self.system.eval(&self.y, &self.mm, i, x)
    }

    /// Value, first and second derivative at `x`.
    pub fn derivatives(&self, x: f64) -> (f64, f64, f64) {
        let i = self.system.segment(x);
        self.system.eval_derivatives(&self.y, &self.mm, i, x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Uneven knots: a fixed irregular pattern, so the not-a-knot algebra is exercised with
    /// h_i all different.
    fn uneven_knots(n: usize) -> Vec<f64> {
        let mut x = vec![-0.7];
        for i in 1..n {
            let prev = x[i - 1];
            x.push(prev + 0.05 + 0.13 * ((i * 7919) % 11) as f64 / 11.0);
        }
        x
    }

    #[test]
    fn the_spline_through_samples_of_a_cubic_is_that_cubic_with_its_derivatives() {
        let p = |x: f64| 0.3 - 1.2 * x + 0.8 * x * x - 2.5 * x * x * x;
        let dp = |x: f64| -1.2 + 1.6 * x - 7.5 * x * x;
        let ddp = |x: f64| 1.6 - 15.0 * x;
        for n in [4, 5, 9, 40] {
            let x = uneven_knots(n);
            let y: Vec<f64> = x.iter().map(|&v| p(v)).collect();
            let s = CubicSpline::new(&x, &y).unwrap();
            let (lo, hi) = (x[0], x[n - 1]);
            for k in 0..=200 {
                let t = lo + (hi - lo) * k as f64 / 200.0;
                let (v, d, dd) = s.derivatives(t);
                assert!((v - p(t)).abs() < 1e-12, "n {n} value at {t}");
                assert!((d - dp(t)).abs() < 1e-10, "n {n} slope at {t}");
                assert!((dd - ddp(t)).abs() < 1e-9, "n {n} curvature at {t}");
                assert_eq!(v, s.value(t));
            }
        }
    }

    #[test]
    fn first_and_second_derivatives_match_finite_differences_of_the_value() {
        let x = uneven_knots(30);
        let y: Vec<f64> = x.iter().map(|&v| (3.0 * v).sin() + 0.2 * v.exp()).collect();
        let s = CubicSpline::new(&x, &y).unwrap();
        let h = 1e-6;
        // points strictly inside segments, so the finite differences see one cubic
        for w in x.windows(2) {
            let t = w[0] + 0.37 * (w[1] - w[0]);
            let (_, d, dd) = s.derivatives(t);
            let fd = (s.value(t + h) - s.value(t - h)) / (2.0 * h);
            let (_, dp, _) = s.derivatives(t + h);
            let (_, dm, _) = s.derivatives(t - h);
            assert!((fd - d).abs() < 1e-7, "slope at {t}: {fd} vs {d}");
            assert!(
                ((dp - dm) / (2.0 * h) - dd).abs() < 1e-6,
                "curvature at {t}"
            );
        }
        // it interpolates, and its first two derivatives are continuous at the knots
        for (i, &k) in x.iter().enumerate() {
            assert!((s.value(k) - y[i]).abs() < 1e-12);
            if i > 0 && i + 1 < x.len() {
                let (_, dl, ddl) = s.derivatives(k - 1e-9);
                let (_, dr, ddr) = s.derivatives(k + 1e-9);
                assert!(
                    (dl - dr).abs() < 1e-6 && (ddl - ddr).abs() < 1e-5,
                    "knot {i}"
                );
            }
        }
    }

    #[test]
    fn segments_cover_the_knots_and_the_ends_extend() {
        let s = NotAKnot::new(&[0.0, 1.0, 2.0, 3.0, 4.0]).unwrap();
        assert_eq!(s.segment(-5.0), 0);
        assert_eq!(s.segment(0.0), 0);
        assert_eq!(s.segment(1.0), 1);
        assert_eq!(s.segment(3.5), 3);
        assert_eq!(s.segment(4.0), 3);
        assert_eq!(s.segment(9.0), 3);
    }

    #[test]
    fn too_few_or_unordered_knots_are_errors() {
        assert_eq!(
            NotAKnot::new(&[0.0, 1.0, 2.0]),
            Err(SplineError::TooFewKnots { got: 3 })
        );
        assert_eq!(
            NotAKnot::new(&[0.0, 1.0, 1.0, 2.0]),
            Err(SplineError::NotIncreasing { index: 2 })
        );
        assert_eq!(
            NotAKnot::new(&[0.0, f64::NAN, 1.0, 2.0]),
            Err(SplineError::NotIncreasing { index: 1 })
        );
        assert!(CubicSpline::new(&[0.0, 1.0, 2.0, 3.0], &[1.0, 2.0]).is_err());
    }
}
