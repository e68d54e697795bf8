//! Per-column standardization, shared by the exact and the sparse GP.

use crate::gp::error::{GpError, check_finite, check_rows};

/// Largest column scale σ a fitted standardizer accepts. Predictive variances are reported in raw
/// units as `v · σ_y²` with `v ≤ σ_f² + σ_n² ≤ 1e6 + 1e4` ([`crate::gp::SeArdParams::validate`]),
/// so `σ ≤ 1e150` keeps them below `1e306 < f64::MAX`; a column spread over more than 1e150 is
/// a unit or encoding error, and is refused by name rather than turned into infinities.
pub const MAX_SCALE: f64 = 1e150;

/// z = (x − μ) / σ per column, fitted from training data.
///
/// σ is the population standard deviation (divide by N, as numpy's `std` and scikit-learn's
/// `normalize_y`). A constant column (σ ≤ 1e-12·max(1, |μ|)) gets σ = 1: it is centred but not
/// divided, so it maps to 0 and contributes nothing to the kernel distance. A column whose σ
/// exceeds [`MAX_SCALE`] or whose sum of squared deviations overflows is refused
/// ([`GpError::ColumnOverflow`]), for inputs and outputs alike, so the exact and the sparse GP
/// (which share this type) reject the same data with the same error.
#[derive(Debug, Clone, PartialEq)]
pub struct Standardizer {
    /// Column means μ.
    pub mean: Vec<f64>,
    /// Column scales σ (always > 0).
    pub scale: Vec<f64>,
}

impl Standardizer {
    /// The identity map for `width` columns (μ = 0, σ = 1).
    pub fn identity(width: usize) -> Self {
        Self {
            mean: vec![0.0; width],
            scale: vec![1.0; width],
        }
    }

    /// Fits μ and σ from a row-major `data` matrix of `width` columns in one streaming pass
    /// (Welford's update, O(width) memory). Errors name the data `standardizer data`; models
    /// use [`Standardizer::fit_named`].
    pub fn fit(data: &[f64], width: usize) -> Result<Self, GpError> {
        Self::fit_named("standardizer data", data, width)
    }

    /// [`Standardizer::fit`] with errors naming the data `what` (`inputs`, `outputs`).
    pub fn fit_named(what: &'static str, data: &[f64], width: usize) -> Result<Self, GpError> {
        let rows = check_rows(what, data, width)?;
        if rows == 0 {
            return Err(GpError::EmptyData);
        }
        let mut moments = Moments::new(width);
        for row in data.chunks_exact(width) {
            moments.push(row);
        }
        moments.standardizer(what)
    }

    /// The standardizer of `rows` rows with column means `mean` and sums of squared
    /// deviations `m2` (Welford's M2), with [`Standardizer::fit_named`]'s rules: a column
    /// whose standard deviation is within 1e-12 of its mean's magnitude (constant) keeps
    /// scale 1, and one that overflows is refused, naming it.
    fn from_moments(
        what: &'static str,
        mean: Vec<f64>,
        m2: &[f64],
        rows: usize,
    ) -> Result<Self, GpError> {
        let width = mean.len();
        let mut scale = Vec::with_capacity(width);
        for (column, (mu, s2)) in mean.iter().zip(m2).enumerate() {
            // Finite data overflow only here: a delta beyond f64::MAX (mean not finite) or a
            // sum of squares beyond it (m2 = ∞, then NaN once ∞ − ∞ appears).
            let sd = (s2 / rows as f64).max(0.0).sqrt();
            if !(mu.is_finite() && s2.is_finite() && sd <= MAX_SCALE) {
                return Err(GpError::ColumnOverflow { what, column });
            }
            scale.push(if sd <= 1e-12 * mu.abs().max(1.0) {
                1.0
            } else {
                sd
            });
        }
        Ok(Self { mean, scale })
    }

    /// Number of columns.
    pub fn width(&self) -> usize {
        self.mean.len()
    }

    /// Checks lengths, finiteness and σ > 0.
    pub fn validate(&self, width: usize) -> Result<(), GpError> {
        if self.mean.len() != width || self.scale.len() != width {
            return Err(GpError::InvalidState {
                reason: format!(
                    "standardizer has {}/{} columns, expected {width}",
                    self.mean.len(),
                    self.scale.len()
                ),
            });
        }
        check_finite("standardizer mean", &self.mean)?;
        check_finite("standardizer scale", &self.scale)?;
        if self.scale.iter().any(|s| *s <= 0.0) {
            return Err(GpError::InvalidState {
                reason: "standardizer scale must be positive".into(),
            });
        }
        Ok(())
    }

    /// Writes the standardized `row` into `out`.
    #[inline]
    pub fn apply_into(&self, row: &[f64], out: &mut [f64]) {
        for (((o, x), mu), s) in out.iter_mut().zip(row).zip(&self.mean).zip(&self.scale) {
            *o = (x - mu) / s;
        }
    }

    /// Standardizes a whole row-major matrix.
    pub fn apply(&self, data: &[f64]) -> Vec<f64> {
        let w = self.width();
        let mut out = vec![0.0; data.len()];
        for (row, o) in data.chunks_exact(w).zip(out.chunks_exact_mut(w)) {
            self.apply_into(row, o);
        }
        out
    }
}

/// Column means and sums of squared deviations by Welford's update, one row at a time, for a
/// [`Standardizer`] of rows that arrive in pieces (the sparse GP's chunks); the same
/// arithmetic in the same order as [`Standardizer::fit_named`] on all rows at once.
#[derive(Debug, Clone)]
pub(crate) struct Moments {
    rows: usize,
    mean: Vec<f64>,
    m2: Vec<f64>,
}

impl Moments {
    pub(crate) fn new(width: usize) -> Self {
        Self {
            rows: 0,
            mean: vec![0.0; width],
            m2: vec![0.0; width],
        }
    }

    pub(crate) fn push(&mut self, row: &[f64]) {
        self.rows += 1;
        let n = self.rows as f64;
        for ((mu, m2), v) in self.mean.iter_mut().zip(&mut self.m2).zip(row) {
            let delta = v - *mu;
            *mu += delta / n;
            *m2 += delta * (v - *mu);
        }
    }

    pub(crate) fn rows(&self) -> usize {
        self.rows
    }

    /// Σ over the rows of each column's squared standardized value under `scaler`, from the
    /// moments: M2 / σ² per column, summed (the scaler's mean is these rows' mean).
    pub(crate) fn sum_of_squares_under(&self, scaler: &Standardizer) -> f64 {
        self.m2
            .iter()
            .zip(&scaler.scale)
            .map(|(m2, s)| m2 / (s * s))
            .sum()
    }

    /// The standardizer of the rows pushed so far (errors name the data `what`).
    pub(crate) fn standardizer(&self, what: &'static str) -> Result<Standardizer, GpError> {
        if self.rows == 0 {
            return Err(GpError::EmptyData);
        }
        Standardizer::from_moments(what, self.mean.clone(), &self.m2, self.rows)
    }
}
