//! Sorted symmetric eigendecomposition with a deterministic sign convention.

use faer::{Mat, Side};

/// `C = V diag(λ) Vᵀ` with `λ_1 ≥ λ_2 ≥ … ≥ λ_D` and each column of `V` signed so that its
/// entry of largest absolute value is positive (the first such entry on exact ties).
#[derive(Debug, Clone)]
pub struct SortedEigen {
    /// Eigenvalues, decreasing. Not clamped: tiny negative values from rounding are kept so
    /// that callers can report them; [`crate::align::pca`] clamps at 0.
    pub values: Vec<f64>,
    /// Orthonormal eigenvectors as columns, `D × D`.
    pub vectors: Mat<f64>,
}

/// Eigendecomposition of a symmetric matrix (only the lower triangle is read after
/// symmetrizing `(C + Cᵀ)/2`).
pub fn sorted_symmetric_eigen(c: &Mat<f64>) -> Result<SortedEigen, String> {
    let d = c.nrows();
    let sym = Mat::from_fn(d, d, |i, j| 0.5 * (c[(i, j)] + c[(j, i)]));
    let evd = sym
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| format!("eigendecomposition failed: {e:?}"))?;
    let s = evd.S().column_vector();
    let u = evd.U();
    // faer returns nondecreasing order; reverse it.
    let values: Vec<f64> = (0..d).rev().map(|i| s[i]).collect();
    let mut vectors = Mat::from_fn(d, d, |i, j| u[(i, d - 1 - j)]);
    apply_sign_convention(&mut vectors);
    Ok(SortedEigen { values, vectors })
}

/// Flips each column so that its largest-|entry| is positive.
pub fn apply_sign_convention(v: &mut Mat<f64>) {
    for j in 0..v.ncols() {
        let mut best = 0usize;
        for i in 0..v.nrows() {
            if v[(i, j)].abs() > v[(best, j)].abs() {
                best = i;
            }
        }
        if v.nrows() > 0 && v[(best, j)] < 0.0 {
            for i in 0..v.nrows() {
                v[(i, j)] = -v[(i, j)];
            }
        }
    }
}
