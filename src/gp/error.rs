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
    /// Column `column` of `what` (`inputs` or `outputs`) is finite but so spread out that its
    /// standard deviation exceeds [`crate::gp::scale::MAX_SCALE`] (or its sum of squares
    /// overflows `f64`), so standardized variances could not be brought back to raw units.
    ColumnOverflow { what: &'static str, column: usize },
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
    /// The caller cancelled the work ([`crate::work::Work::cancel`]).
    Cancelled,
}

impl GpError {
    /// The field a bad-input error is about, if it names one (`what` or `name`).
    pub fn field(&self) -> Option<&'static str> {
        match self {
            GpError::DimensionMismatch { what, .. }
            | GpError::NonFinite { what, .. }
            | GpError::ColumnOverflow { what, .. } => Some(what),
            GpError::InvalidParameter { name, .. } => Some(name),
            _ => None,
        }
    }

    /// The message without the leading field name: `Display` is `"{field}: {reason}"` for
    /// errors with a [`GpError::field`], so a caller that reports the field separately (the
    /// domain error does) uses this and does not repeat it.
    pub fn reason(&self) -> String {
        match self {
            GpError::DimensionMismatch { expected, got, .. } => {
                format!("expected {expected}, got {got}")
            }
            GpError::NonFinite { index, .. } => format!("non-finite value at index {index}"),
            GpError::ColumnOverflow { column, .. } => format!(
                "column {column} is too spread out: its standard deviation exceeds {:e} (or its \
                 sum of squares overflows f64), so variances in raw units (variance x scale²) \
                 would not be finite; rescale that column",
                crate::gp::scale::MAX_SCALE
            ),
            GpError::InvalidParameter { reason, .. } => reason.clone(),
            GpError::EmptyData => "no training rows".into(),
            GpError::ZeroCapacity => "sparse GP capacity must be at least 1".into(),
            GpError::TooManyRows { rows, limit } => {
                format!("exact GP limited to {limit} rows, got {rows}; use the sparse GP")
            }
            GpError::NotPositiveDefinite { max_jitter } => format!(
                "kernel matrix not positive definite even with jitter {max_jitter:e}; the \
                 inputs are (near) duplicates at these length scales: raise noise_var or the \
                 length scales"
            ),
            GpError::InvalidState { reason } => format!("invalid GP state: {reason}"),
            GpError::Cancelled => "cancelled".into(),
        }
    }
}

impl fmt::Display for GpError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.field() {
            Some(field) => write!(f, "{field}: {}", self.reason()),
            None => f.write_str(&self.reason()),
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
