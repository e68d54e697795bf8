//! Regularized symmetric positive-definite solves.

use faer::linalg::solvers::Solve;
use faer::{Mat, Side};

/// Why a solve could not be carried out.
#[derive(Debug, Clone, PartialEq)]
pub enum SolveError {
    /// Shapes do not agree.
    Shape,
    /// The regularized matrix is still numerically singular (LU produced non-finite values).
    Singular,
}

/// Solves `(S + λ I) X = B` for symmetric positive semi-definite `S`.
///
/// Cholesky (`LLᵀ`) of `S + λI` first; if it fails (indefinite from rounding), LU with partial
/// pivoting. Never forms an inverse. Returns `Singular` rather than non-finite values.
pub fn spd_solve(s: &Mat<f64>, b: &Mat<f64>, ridge: f64) -> Result<Mat<f64>, SolveError> {
    let n = s.nrows();
    if s.ncols() != n || b.nrows() != n {
        return Err(SolveError::Shape);
    }
    let reg = Mat::from_fn(n, n, |i, j| {
        0.5 * (s[(i, j)] + s[(j, i)]) + if i == j { ridge } else { 0.0 }
    });
    let x = match reg.llt(Side::Lower) {
        Ok(llt) => llt.solve(b),
        Err(_) => reg.partial_piv_lu().solve(b),
    };
    let finite = (0..x.nrows()).all(|i| (0..x.ncols()).all(|j| x[(i, j)].is_finite()));
    if finite {
        Ok(x)
    } else {
        Err(SolveError::Singular)
    }
}

/// 2-norm condition number `λ_max / λ_min` of a symmetric positive semi-definite matrix given
/// its eigenvalues; `f64::INFINITY` if `λ_min ≤ 0`.
pub fn condition_number(eigenvalues: &[f64]) -> f64 {
    let max = eigenvalues
        .iter()
        .cloned()
        .fold(f64::NEG_INFINITY, f64::max);
    let min = eigenvalues.iter().cloned().fold(f64::INFINITY, f64::min);
    if eigenvalues.is_empty() {
        1.0
    } else if min <= 0.0 {
        f64::INFINITY
    } else {
        max / min
    }
}
