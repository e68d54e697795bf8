//! Dense linear-algebra helpers shared by the alignment core.
//!
//! * [`moments`]: one streaming routine for mean / covariance / cross-covariance of row chunks
//!   (Chan et al. pairwise merge), plus streaming third moments of latent projections.
//! * [`eigen`]: symmetric eigendecomposition sorted in decreasing order with a deterministic
//!   sign convention.
//! * [`solve`]: regularized symmetric positive-definite solves (Cholesky, LU fallback); never an
//!   explicit inverse.
//! * [`pool`]: a fixed set of threads for matrix work ([`ComputePool`], [`pool::global`]):
//!   faer keeps a per-thread packing buffer of 2 · L3 (960 MiB of address space on the build
//!   machine), so the number of threads that multiply matrices must be bounded.
//! * [`kernels`]: the two register-tiled kernels under the one-pass fits, the lower triangle
//!   of `YᵀY` and the row product `Y W` (AVX2 with FMA when present, plain loops otherwise).
//! * [`rowmap`]: the affine row map `(x − c) W + b` of the transfer and the latent projections
//!   ([`CentredMap`]), one GEMM per cache-sized block, on both cores for large chunks.
//! * [`spline`]: the one not-a-knot cubic spline (value, first and second derivative), used
//!   by resampling and by joint trajectories; its [`spline::Knots`] evaluate every cubic spline.
//! * [`smoothing`]: the cubic smoothing spline (Reinsch) for noisy samples, λ by GCV, by a
//!   stated noise level or given, O(n) with banded solves; f, f', f'' at any time.
//! * [`Matrix`]: a plain-data, row-major matrix used in fitted-model structs (easy to convert to
//!   protobuf or numpy bytes), with conversions to and from `faer::Mat`.

pub mod eigen;
pub mod kernels;
pub mod matrix;
pub mod moments;
pub mod pool;
pub mod rowmap;
pub mod smoothing;
pub mod solve;
pub mod spline;

pub use eigen::{SortedEigen, sorted_symmetric_eigen};
pub use matrix::Matrix;
pub use moments::{ChunkError, Moments, ProjectedSkewness};
pub use pool::ComputePool;
pub use rowmap::CentredMap;
pub use smoothing::{Smoother, Smoothing, SmoothingError, SmoothingFit, SmoothingSpline};
pub use solve::{SolveError, condition_number, spd_solve};
pub use spline::{CubicSpline, Knots, NotAKnot, SplineError};

#[cfg(test)]
mod tests;
