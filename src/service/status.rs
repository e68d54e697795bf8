//! The one map from domain errors to gRPC status codes.

use crate::error::Error;
use tonic::{Code, Status};

/// The gRPC code for each kind of domain error.
pub fn code_of(error: &Error) -> Code {
    match error {
        Error::InvalidArgument { .. } => Code::InvalidArgument,
        Error::NotFound { .. } => Code::NotFound,
        Error::FailedPrecondition(_) => Code::FailedPrecondition,
        Error::ResourceExhausted(_) => Code::ResourceExhausted,
        Error::Aborted(_) => Code::Aborted,
        Error::Internal(_) => Code::Internal,
        Error::Cancelled => Code::Cancelled,
    }
}

impl From<Error> for Status {
    fn from(error: Error) -> Status {
        let code = code_of(&error);
        if code == Code::Internal {
            tracing::error!(%error, "internal error");
        }
        Status::new(code, error.to_string())
    }
}
