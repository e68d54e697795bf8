//! The one error type of the Gaussian-process core.

use std::fmt;

/// Everything that can go wrong in `crate::gp`. No function of this module panics on bad input;
/// it returns one of these instead.
#[derive(Debug, Clone, PartialEq)]
pub enum GpError {
    /// A matrix or vector has the wrong width or length (`what` names it).
    DimensionMismatch {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// A NaN or infinity was found in `what` at flat index `index`.
    NonFinite { what: &'static str, index: usize },
    /// A fit was asked for with no rows.
    EmptyData,
    /// A sparse GP was configured with a basis-vector budget of zero.
    ZeroCapacity,
    /// A hyperparameter or setting is out of its domain (e.g. a length scale ≤ 0).
    InvalidParameter { name: &'static str, reason: String },
    /// The exact GP was asked to fit more rows than its configured limit (it is O(n³)).
    TooManyRows { rows: usize, limit: usize },
    /// The kernel matrix stayed indefinite even with the largest allowed jitter.
    NotPositiveDefinite { max_jitter: f64 },
    /// A `GpState` snapshot is inconsistent (shapes, symmetry, positivity).
    InvalidState { reason: String },
}

impl fmt::Display for GpError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GpError::DimensionMismatch {
                what,
                expected,
                got,
            } => write!(f, "{what}: expected {expected}, got {got}"),
            GpError::NonFinite { what, index } => {
                write!(f, "{what}: non-finite value at index {index}")
            }
            GpError::EmptyData => write!(f, "no training rows"),
            GpError::ZeroCapacity => write!(f, "sparse GP capacity must be at least 1"),
            GpError::InvalidParameter { name, reason } => write!(f, "{name}: {reason}"),
            GpError::TooManyRows { rows, limit } => write!(
                f,
                "exact GP limited to {limit} rows, got {rows}; use the sparse GP"
            ),
            GpError::NotPositiveDefinite { max_jitter } => write!(
                f,
                "kernel matrix not positive definite even with jitter {max_jitter:e}"
            ),
            GpError::InvalidState { reason } => write!(f, "invalid GP state: {reason}"),
        }
    }
}

impl std::error::Error for GpError {}

/// Checks that `data` is finite; `what` names it in the error.
pub(crate) fn check_finite(what: &'static str, data: &[f64]) -> Result<(), GpError> {
    match data.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(GpError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// Checks that `data` is a row-major matrix of `width` columns and returns its row count.
pub(crate) fn check_rows(what: &'static str, data: &[f64], width: usize) -> Result<usize, GpError> {
    if width == 0 {
        return Err(GpError::DimensionMismatch {
            what,
            expected: 1,
            got: 0,
        });
    }
    if !data.len().is_multiple_of(width) {
        return Err(GpError::DimensionMismatch {
            what,
            expected: data.len().div_ceil(width) * width,
            got: data.len(),
        });
    }
    check_finite(what, data)?;
    Ok(data.len() / width)
}
