//! Dense linear-algebra helpers shared by the alignment core.
//!
//! * [`moments`]: one streaming routine for mean / covariance / cross-covariance of row chunks
//!   (Chan et al. pairwise merge), plus streaming third moments of latent projections.
//! * [`eigen`]: symmetric eigendecomposition sorted in decreasing order with a deterministic
//!   sign convention.
//! * [`solve`]: regularized symmetric positive-definite solves (Cholesky, LU fallback); never an
//!   explicit inverse.
//! * [`spline`]: the one not-a-knot cubic spline (value, first and second derivative), used
//!   by resampling and by joint trajectories.
//! * [`Matrix`]: a plain-data, row-major matrix used in fitted-model structs (easy to convert to
//!   protobuf or numpy bytes), with conversions to and from `faer::Mat`.

pub mod eigen;
pub mod matrix;
pub mod moments;
pub mod solve;
pub mod spline;

pub use eigen::{SortedEigen, sorted_symmetric_eigen};
pub use matrix::Matrix;
pub use moments::{ChunkError, Moments, ProjectedSkewness};
pub use solve::{SolveError, condition_number, spd_solve};
pub use spline::{CubicSpline, NotAKnot, SplineError};

#[cfg(test)]
mod tests;
