//! The domain error type. Every failure a client can cause is one of these variants; the
//! service layer maps them to gRPC codes in exactly one place (`service::status`).

use std::fmt;

/// What went wrong, in terms a client can act on.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// Bad data from the client: names the field and the reason.
    InvalidArgument { field: String, reason: String },
    /// An id that does not exist (or is of the wrong kind).
    NotFound { kind: &'static str, id: String },
    /// The request is well-formed but the state does not allow it.
    FailedPrecondition(String),
    /// A configured limit was exceeded.
    ResourceExhausted(String),
    /// The caller's token may not do this (a read-only token that writes).
    PermissionDenied(String),
    /// A concurrent change got in the way (for example, deleted mid-download).
    Aborted(String),
    /// A bug or an infrastructure failure; never caused by client input alone.
    Internal(String),
    /// The work was cancelled by its owner (a cancelled job).
    Cancelled,
}

impl Error {
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::InvalidArgument {
            field: field.into(),
            reason: reason.into(),
        }
    }

    pub fn not_found(kind: &'static str, id: impl Into<String>) -> Self {
        Error::NotFound {
            kind,
            id: id.into(),
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::InvalidArgument { field, reason } => write!(f, "{field}: {reason}"),
            Error::NotFound { kind, id } => write!(f, "{kind} {id} not found"),
            Error::FailedPrecondition(m)
            | Error::ResourceExhausted(m)
            | Error::PermissionDenied(m)
            | Error::Aborted(m)
            | Error::Internal(m) => f.write_str(m),
            Error::Cancelled => f.write_str("cancelled"),
        }
    }
}

impl std::error::Error for Error {}

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// The one conversion of alignment-core errors into domain errors (and so, through
/// `service::status`, into gRPC codes). Unpaired rows for a direct fit are a state problem
/// the user fixes by resampling (FAILED_PRECONDITION); a stored model that does not decode
/// is a bug (INTERNAL); a factorization that fails even after regularization, and bounds that
/// no map can meet, are properties of the data (FAILED_PRECONDITION); a solver stopped at its
/// iteration or time limit, and a resample output above the caller's size limit, are over a limit
/// (RESOURCE_EXHAUSTED); everything else is bad input (INVALID_ARGUMENT), under the field the
/// error names (`latent_dim` or `max_dim` for latent dimensions, `time` for time columns whose
/// steps break the spline, `data` for values that overflow).
impl From<crate::align::AlignError> for Error {
    fn from(e: crate::align::AlignError) -> Self {
        use crate::align::AlignError as A;
        let message = e.to_string();
        match e {
            A::UnequalRowCounts { .. } | A::Numerical { .. } | A::Infeasible { .. } => {
                Error::FailedPrecondition(message)
            }
            A::SolverLimit { .. } | A::GridTooLarge { .. } => Error::ResourceExhausted(message),
            A::InvalidModel { .. } => Error::Internal(message),
            A::LatentDimAboveRank { field, .. }
            | A::LatentDimAboveColumns { field, .. }
            | A::LatentDimZero { field } => Error::invalid(field, message),
            A::ColumnOverflow { .. } => Error::invalid("data", message),
            A::TimeStepTooSmall { .. } | A::SplineNonFinite { .. } => {
                Error::invalid("time", message)
            }
            A::TooFewRows { .. } | A::TooFewPoints { .. } => Error::invalid("rows", message),
            A::BadChunk { .. } | A::NonFinite { .. } => Error::invalid("data", message),
            A::ColumnMismatch { .. } => Error::invalid("columns", message),
            A::BadTimeColumn { .. } | A::NonIncreasingTime { .. } => {
                Error::invalid("time", message)
            }
            A::EmptyGrid { .. } => Error::invalid("grid", message),
            A::InvalidParameter { name, reason } => Error::invalid(name, reason),
            A::PairIndexOutOfRange { .. } => Error::invalid("pairs", message),
            A::Cancelled => Error::Cancelled,
        }
    }
}

/// The one conversion of GP-core errors into domain errors. Handlers validate requests
/// before calling the core, so what reaches this is mostly data-dependent: a training set
/// too large for the exact GP or a kernel matrix that stays indefinite is a state the user
/// changes (FAILED_PRECONDITION); a stored model that does not rebuild is a bug (INTERNAL);
/// the rest is bad input (INVALID_ARGUMENT) naming the offending value, with the field once (the
/// reason is [`crate::gp::GpError::reason`], which does not repeat it).
impl From<crate::gp::GpError> for Error {
    fn from(e: crate::gp::GpError) -> Self {
        use crate::gp::GpError as G;
        let message = e.to_string();
        match e {
            G::TooManyRows { .. } | G::NotPositiveDefinite { .. } => {
                Error::FailedPrecondition(message)
            }
            G::InvalidState { .. } => Error::Internal(message),
            G::DimensionMismatch { what, .. }
            | G::NonFinite { what, .. }
            | G::ColumnOverflow { what, .. } => Error::invalid(what, e.reason()),
            G::InvalidParameter { name, reason } => Error::invalid(name, reason),
            G::ZeroCapacity => Error::invalid("capacity", message),
            G::EmptyData => Error::invalid("dataset_ids", message),
            G::Cancelled => Error::Cancelled,
        }
    }
}

/// The one conversion of smoothing-spline errors into domain errors: all bad input
/// (INVALID_ARGUMENT), under `time` for the times (too close, unsorted), `rows` for too few,
/// `data` for values, `weights`, and the parameter's own name (`lambda`, `noise`).
impl From<crate::linalg::SmoothingError> for Error {
    fn from(e: crate::linalg::SmoothingError) -> Self {
        use crate::linalg::SmoothingError as S;
        let message = e.to_string();
        match e {
            S::TooFewPoints { .. } => Error::invalid("rows", message),
            S::NotIncreasing { .. } | S::StepTooSmall { .. } => Error::invalid("time", message),
            S::NonFiniteValue { .. } | S::NonFiniteFit | S::Length { .. } => {
                Error::invalid("data", message)
            }
            S::BadWeight { .. } => Error::invalid("weights", message),
            S::BadParameter { name, .. } => Error::invalid(name, message),
        }
    }
}

/// Not-a-knot spline errors are bad times: `rows` for too few, `time` otherwise.
impl From<crate::linalg::SplineError> for Error {
    fn from(e: crate::linalg::SplineError) -> Self {
        use crate::linalg::SplineError as S;
        let message = e.to_string();
        match e {
            S::TooFewKnots { .. } => Error::invalid("rows", message),
            S::NotIncreasing { .. } => Error::invalid("time", message),
        }
    }
}
