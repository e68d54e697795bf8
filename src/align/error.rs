//! The error type of the alignment core.

use std::fmt;

use crate::linalg::ChunkError;

/// Which data set an error refers to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    Source,
    Target,
}

impl fmt::Display for Side {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Side::Source => "source",
            Side::Target => "target",
        })
    }
}

/// Errors of fitting, transferring and resampling. Every variant is bad input except
/// [`AlignError::Numerical`], which means a factorization failed after regularization.
#[derive(Debug, Clone, PartialEq)]
pub enum AlignError {
    /// Direct correspondence needs paired rows.
    UnequalRowCounts { source: u64, target: u64 },
    /// The requested latent dimension exceeds a data set's numerical rank.
    LatentDimAboveRank { side: Side, j: usize, rank: usize },
    /// The latent dimension must be at least 1.
    LatentDimZero,
    /// Not enough rows for the operation.
    TooFewRows { side: Side, needed: u64, got: u64 },
    /// A chunk's length is not a multiple of the column count, or paired chunks disagree.
    BadChunk { side: Side, reason: String },
    /// A value is NaN or infinite.
    NonFinite { side: Side },
    /// Column count differs from what the model or parameters expect.
    ColumnMismatch {
        side: Side,
        expected: usize,
        got: usize,
    },
    /// The time column index is outside the data's columns.
    BadTimeColumn { index: usize, cols: usize },
    /// Time is not strictly increasing at this row.
    NonIncreasingTime { row: usize },
    /// Too few samples for a not-a-knot cubic spline.
    TooFewPoints { needed: usize, got: usize },
    /// The requested time grid does not overlap the data's time range.
    EmptyGrid { data_start: f64, data_end: f64 },
    /// A parameter is out of range.
    InvalidParameter { name: &'static str, reason: String },
    /// A pair index refers to a row that does not exist.
    PairIndexOutOfRange { side: Side, index: u64, rows: u64 },
    /// A stored model is inconsistent.
    InvalidModel { reason: String },
    /// A factorization failed even after regularization, or a solver failed numerically.
    Numerical { reason: String },
    /// A constrained problem has no feasible point; `reason` names the conflicting bounds.
    Infeasible { reason: String },
    /// A solver stopped at an iteration or time limit before converging (never a success).
    SolverLimit { what: String, iterations: u32 },
}

impl fmt::Display for AlignError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use AlignError::*;
        match self {
            UnequalRowCounts { source, target } => write!(
                f,
                "direct correspondence needs paired rows, but the source has {source} rows and \
                 the target {target}; resample both onto a common time grid first (or use rough \
                 alignment)"
            ),
            LatentDimAboveRank { side, j, rank } => write!(
                f,
                "latent dimension J = {j} exceeds the numerical rank of the {side} data ({rank}); \
                 choose J <= {rank}"
            ),
            LatentDimZero => write!(f, "latent dimension J must be at least 1"),
            TooFewRows { side, needed, got } => {
                write!(
                    f,
                    "the {side} data has {got} rows; at least {needed} are needed"
                )
            }
            BadChunk { side, reason } => write!(f, "bad {side} chunk: {reason}"),
            NonFinite { side } => write!(f, "the {side} data contains NaN or infinite values"),
            ColumnMismatch {
                side,
                expected,
                got,
            } => write!(f, "the {side} data has {got} columns; expected {expected}"),
            BadTimeColumn { index, cols } => write!(
                f,
                "time column {index} does not exist (the data has {cols} columns)"
            ),
            NonIncreasingTime { row } => {
                write!(f, "time is not strictly increasing at row {row}")
            }
            TooFewPoints { needed, got } => write!(
                f,
                "cubic-spline resampling needs at least {needed} samples, got {got}"
            ),
            EmptyGrid {
                data_start,
                data_end,
            } => write!(
                f,
                "the requested time grid does not overlap the data's time range \
                 [{data_start}, {data_end}]"
            ),
            InvalidParameter { name, reason } => write!(f, "invalid parameter {name}: {reason}"),
            PairIndexOutOfRange { side, index, rows } => write!(
                f,
                "pair refers to {side} row {index}, but the {side} data has {rows} rows"
            ),
            InvalidModel { reason } => write!(f, "invalid alignment model: {reason}"),
            Numerical { reason } => write!(f, "numerical failure: {reason}"),
            Infeasible { reason } => write!(f, "infeasible constraints: {reason}"),
            SolverLimit { what, iterations } => write!(
                f,
                "not solved: {what} (after {iterations} interior-point iterations in all)"
            ),
        }
    }
}

impl std::error::Error for AlignError {}

impl AlignError {
    /// Converts a chunk error of one side.
    pub fn from_chunk(side: Side, e: ChunkError) -> Self {
        match e {
            ChunkError::NonFinite => AlignError::NonFinite { side },
            ChunkError::Ragged { len, cols } => AlignError::BadChunk {
                side,
                reason: format!("length {len} is not a multiple of {cols} columns"),
            },
            ChunkError::UnequalPairRows { left, right } => AlignError::BadChunk {
                side,
                reason: format!("paired chunk has {left} source rows but {right} target rows"),
            },
        }
    }
}

/// Result alias of the alignment core.
pub type Result<T> = std::result::Result<T, AlignError>;
