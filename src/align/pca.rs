//! PCA with per-column standardization.
//!
//! # Math
//!
//! With column means `μ` and population standard deviations `σ` (ddof = 0), a row `d` is
//! standardized as `z = (d − μ) / σ`. A column is *constant* when
//! `σ_j ≤ constant_rel_tol · |μ_j|` or `σ_j = 0`; then `σ_j` is set to 1 and the column is
//! flagged, so `z_j = d_j − μ_j` (zero on the training data) and nothing is divided by 0.
//!
//! The covariance of `z` is the correlation matrix `C_ij = Σ_ij / (σ_i σ_j)` (rows and columns of
//! constant columns are set to 0). Its eigendecomposition `C = V Λ Vᵀ` is sorted with
//! `λ_1 ≥ … ≥ λ_D ≥ 0` (rounding negatives clamped to 0), each eigenvector signed so its
//! largest-|loading| entry is positive. The latent coordinates of rank `J` are `s = V_Jᵀ z`
//! (uncorrelated, `Cov(s) = Λ_J`) and the reconstruction is `d = μ + σ ∘ (V_J s)`.
//!
//! The numerical rank is the number of eigenvalues `λ_i > rank_rel_tol · λ_1` (default
//! `rank_rel_tol = 1e-10`; 0 if `λ_1 = 0`). Explained variance ratios are `λ_i / Σ_k λ_k`.
//!
//! Compared with scikit-learn (`StandardScaler` then `PCA`): the standardization is identical,
//! and `PCA.explained_variance_` uses ddof = 1, i.e. it equals `λ_i · N / (N − 1)`.

use faer::Mat;

use super::data::RowSource;
use super::error::{AlignError, Result, Side};
use crate::linalg::{Matrix, Moments, sorted_symmetric_eigen};

/// Hyperparameters of the standardized PCA.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PcaParams {
    /// A column with `σ_j ≤ constant_rel_tol · |μ_j|` (or `σ_j = 0`) is treated as constant.
    pub constant_rel_tol: f64,
    /// Eigenvalues `≤ rank_rel_tol · λ_1` do not count towards the numerical rank.
    pub rank_rel_tol: f64,
}

impl Default for PcaParams {
    fn default() -> Self {
        Self {
            constant_rel_tol: 1e-10,
            rank_rel_tol: 1e-10,
        }
    }
}

/// A fitted standardized PCA (plain data).
#[derive(Debug, Clone, PartialEq)]
pub struct PcaModel {
    /// Column means `μ`.
    pub mean: Vec<f64>,
    /// Column scales `σ` (1 for constant columns).
    pub scale: Vec<f64>,
    /// `true` for constant columns.
    pub constant: Vec<bool>,
    /// All `D` eigenvalues of the correlation matrix, decreasing, `≥ 0`.
    pub eigenvalues: Vec<f64>,
    /// `D × D`; column `k` is the `k`-th eigenvector.
    pub components: Matrix,
    /// `λ_k / Σ λ` for every `k`.
    pub explained_variance_ratio: Vec<f64>,
    /// Numerical rank (see the module docs for the tolerance).
    pub rank: usize,
    /// Number of rows the model was fitted on.
    pub n_rows: u64,
}

/// `(μ, σ, constant)` from moments, with the constant-column rule of the module docs.
pub fn standardization(m: &Moments, params: &PcaParams) -> (Vec<f64>, Vec<f64>, Vec<bool>) {
    let mean = m.mean();
    let sd = m.std();
    let mut scale = Vec::with_capacity(sd.len());
    let mut constant = Vec::with_capacity(sd.len());
    for (s, mu) in sd.iter().zip(&mean) {
        let c = *s == 0.0 || *s <= params.constant_rel_tol * mu.abs();
        constant.push(c);
        scale.push(if c { 1.0 } else { *s });
    }
    (mean, scale, constant)
}

/// Standardized covariance block `Σ_ij / (σ_i σ_j)` of `rows × cols` (zero for constant columns).
pub fn standardized_block(
    m: &Moments,
    rows: std::ops::Range<usize>,
    cols: std::ops::Range<usize>,
    scale: &[f64],
    constant: &[bool],
) -> Mat<f64> {
    let b = m.covariance_block(rows.clone(), cols.clone());
    Mat::from_fn(rows.len(), cols.len(), |i, j| {
        let (gi, gj) = (rows.start + i, cols.start + j);
        if constant[gi] || constant[gj] {
            0.0
        } else {
            b[(i, j)] / (scale[gi] * scale[gj])
        }
    })
}

impl PcaModel {
    /// Fits from moments of the data (one pass already done).
    pub fn from_moments(m: &Moments, params: &PcaParams, side: Side) -> Result<Self> {
        if m.count() < 2 {
            return Err(AlignError::TooFewRows {
                side,
                needed: 2,
                got: m.count(),
            });
        }
        if let Some(column) = m.overflowed_column() {
            return Err(AlignError::ColumnOverflow { side, column });
        }
        let d = m.dim();
        let (mean, scale, constant) = standardization(m, params);
        let corr = standardized_block(m, 0..d, 0..d, &scale, &constant);
        let eig =
            sorted_symmetric_eigen(&corr).map_err(|reason| AlignError::Numerical { reason })?;
        let eigenvalues: Vec<f64> = eig.values.iter().map(|v| v.max(0.0)).collect();
        let total: f64 = eigenvalues.iter().sum();
        let explained_variance_ratio = eigenvalues
            .iter()
            .map(|v| if total > 0.0 { v / total } else { 0.0 })
            .collect();
        let lmax = eigenvalues.first().copied().unwrap_or(0.0);
        let rank = if lmax > 0.0 {
            eigenvalues
                .iter()
                .filter(|v| **v > params.rank_rel_tol * lmax)
                .count()
        } else {
            0
        };
        Ok(Self {
            mean,
            scale,
            constant,
            eigenvalues,
            components: Matrix::from_faer(eig.vectors.as_ref()),
            explained_variance_ratio,
            rank,
            n_rows: m.count(),
        })
    }

    /// Fits with one streaming pass over `data`.
    pub fn fit(data: &dyn RowSource, params: &PcaParams, side: Side) -> Result<Self> {
        let m = moments_of(data, side)?;
        Self::from_moments(&m, params, side)
    }

    /// Number of data columns `D`.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// First `j` eigenvectors as a `D × j` faer matrix.
    pub fn basis(&self, j: usize) -> Mat<f64> {
        Mat::from_fn(self.dim(), j, |r, c| self.components.get(r, c))
    }

    /// Standardizes a row-major chunk into an `m × D` matrix `Z`.
    pub fn standardize(&self, chunk: &[f64]) -> Mat<f64> {
        let d = self.dim();
        let m = chunk.len() / d.max(1);
        Mat::from_fn(m, d, |i, j| {
            (chunk[i * d + j] - self.mean[j]) / self.scale[j]
        })
    }

    /// Latent coordinates `S = Z V_J` of a chunk (`m × j`, row-major).
    pub fn latent_chunk(&self, chunk: &[f64], j: usize) -> Result<Vec<f64>> {
        check_chunk(chunk, self.dim(), Side::Source)?;
        let s = self.standardize(chunk) * self.basis(j);
        Ok(Matrix::from_faer(s.as_ref()).data)
    }

    /// Reconstruction `d = μ + σ ∘ (V_J s)` of a row-major `m × j` latent chunk.
    pub fn reconstruct_chunk(&self, latent: &[f64], j: usize) -> Result<Vec<f64>> {
        check_chunk(latent, j, Side::Target)?;
        let s = crate::linalg::matrix::chunk_to_faer(latent, j);
        let z = s * self.basis(j).transpose();
        Ok(self.destandardize(&z))
    }

    /// `μ + σ ∘ z` for each row of `z`, row-major.
    pub fn destandardize(&self, z: &Mat<f64>) -> Vec<f64> {
        let d = self.dim();
        let mut out = Vec::with_capacity(z.nrows() * d);
        for i in 0..z.nrows() {
            for j in 0..d {
                out.push(self.mean[j] + self.scale[j] * z[(i, j)]);
            }
        }
        out
    }

    /// Sum of the first `j` explained variance ratios.
    pub fn explained_variance(&self, j: usize) -> f64 {
        self.explained_variance_ratio.iter().take(j).sum()
    }

    /// Checks internal consistency (used by [`super::AlignmentModel::from_parts`]).
    pub fn validate(&self, side: Side) -> Result<()> {
        let d = self.dim();
        let bad = |reason: String| {
            Err(AlignError::InvalidModel {
                reason: format!("{side} PCA: {reason}"),
            })
        };
        if d == 0 {
            return bad("no columns".into());
        }
        if self.scale.len() != d
            || self.constant.len() != d
            || self.eigenvalues.len() != d
            || self.explained_variance_ratio.len() != d
            || self.components.rows != d
            || self.components.cols != d
            || self.components.data.len() != d * d
        {
            return bad(format!("field lengths disagree with D = {d}"));
        }
        if !self.components.is_finite()
            || self
                .mean
                .iter()
                .chain(&self.eigenvalues)
                .any(|x| !x.is_finite())
        {
            return bad("non-finite values".into());
        }
        if self.scale.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return bad("scales must be positive".into());
        }
        if self.eigenvalues.windows(2).any(|w| w[0] < w[1])
            || self.eigenvalues.iter().any(|v| *v < 0.0)
        {
            return bad("eigenvalues must be non-negative and decreasing".into());
        }
        if self.rank > d {
            return bad(format!("rank {} exceeds D = {d}", self.rank));
        }
        Ok(())
    }
}

/// One streaming pass of [`Moments`] over a row source.
pub fn moments_of(data: &dyn RowSource, side: Side) -> Result<Moments> {
    let mut m = Moments::new(data.cols());
    data.for_each_chunk(&mut |c| m.push_chunk(c).map_err(|e| AlignError::from_chunk(side, e)))?;
    Ok(m)
}

/// Checks that a chunk is a whole number of rows of `cols` columns; returns the rows.
pub fn check_chunk_shape(chunk: &[f64], cols: usize, side: Side) -> Result<usize> {
    if cols == 0 || !chunk.len().is_multiple_of(cols) {
        return Err(AlignError::BadChunk {
            side,
            reason: format!("length {} is not a multiple of {cols} columns", chunk.len()),
        });
    }
    Ok(chunk.len() / cols)
}

/// Checks that a chunk is a whole number of rows of `cols` columns and finite.
pub fn check_chunk(chunk: &[f64], cols: usize, side: Side) -> Result<usize> {
    check_chunk_shape(chunk, cols, side)?;
    if chunk.iter().any(|x| !x.is_finite()) {
        return Err(AlignError::NonFinite { side });
    }
    Ok(chunk.len() / cols)
}
