//! Per-column standardization, shared by the exact and the sparse GP.

use crate::gp::error::{GpError, check_finite, check_rows};

/// z = (x − μ) / σ per column, fitted from training data.
///
/// σ is the population standard deviation (divide by N, as numpy's `std` and scikit-learn's
/// `normalize_y`). A constant column (σ ≤ 1e-12·max(1, |μ|)) gets σ = 1: it is centred but not
/// divided, so it maps to 0 and contributes nothing to the kernel distance.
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
    /// (Welford's update, O(width) memory).
    pub fn fit(data: &[f64], width: usize) -> Result<Self, GpError> {
        let rows = check_rows("standardizer data", data, width)?;
        if rows == 0 {
            return Err(GpError::EmptyData);
        }
        let mut mean = vec![0.0; width];
        let mut m2 = vec![0.0; width];
        for (r, row) in data.chunks_exact(width).enumerate() {
            let n = (r + 1) as f64;
            for d in 0..width {
                let delta = row[d] - mean[d];
                mean[d] += delta / n;
                m2[d] += delta * (row[d] - mean[d]);
            }
        }
        let scale = mean
            .iter()
            .zip(&m2)
            .map(|(mu, s2)| {
                let sd = (s2 / rows as f64).max(0.0).sqrt();
                if sd <= 1e-12 * mu.abs().max(1.0) {
                    1.0
                } else {
                    sd
                }
            })
            .collect();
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
