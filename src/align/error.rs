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
    /// The requested latent dimension exceeds a data set's numerical rank. `field` names the
    /// parameter the caller set (`latent_dim` for a fit).
    LatentDimAboveRank {
        field: &'static str,
        side: Side,
        j: usize,
        rank: usize,
    },
    /// The requested latent dimension exceeds a data set's column count (checked before
    /// anything is sized from it).
    LatentDimAboveColumns {
        field: &'static str,
        side: Side,
        j: usize,
        cols: usize,
    },
    /// The latent dimension must be at least 1; `field` names the parameter the caller set.
    LatentDimZero { field: &'static str },
    /// A column's values are so large that its variance (a sum of squares) overflows `f64`.
    ColumnOverflow { side: Side, column: usize },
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
    /// A time step so small (relative to the values) that the spline's divided differences
    /// overflow `f64`; `row` is the row that ends the smallest step.
    TimeStepTooSmall {
        time_col: usize,
        row: usize,
        step: f64,
    },
    /// The spline produced a non-finite value in `column` although the data are finite.
    SplineNonFinite {
        column: usize,
        time_col: usize,
        min_step: f64,
        max_step: f64,
    },
    /// The requested output would have more values than the caller's limit allows. `field`
    /// names the request parameter that sized it; `rows` saturates at `u64::MAX`.
    GridTooLarge {
        field: &'static str,
        rows: u64,
        cols: usize,
        max_values: u64,
    },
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
    /// The caller cancelled the work ([`crate::work::Work::cancel`]).
    Cancelled,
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
            LatentDimAboveRank {
                field,
                side,
                j,
                rank,
            } => write!(
                f,
                "latent dimension {field} = {j} exceeds the numerical rank of the {side} data \
                 ({rank}); choose {field} <= {rank}"
            ),
            LatentDimAboveColumns {
                field,
                side,
                j,
                cols,
            } => write!(
                f,
                "latent dimension {field} = {j} exceeds the {cols} columns of the {side} data; \
                 it can be at most the smaller numerical rank of the two data sets (<= {cols})"
            ),
            LatentDimZero { field } => write!(f, "latent dimension {field} must be at least 1"),
            ColumnOverflow { side, column } => write!(
                f,
                "column {column} of the {side} data has values too large for its variance to be \
                 computed (the sum of squared deviations overflows f64, |x| >~ 1e150); rescale \
                 that column"
            ),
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
            TimeStepTooSmall {
                time_col,
                row,
                step,
            } => write!(
                f,
                "time column {time_col}: the step of {step:.3e} ending at row {row} is too small \
                 for cubic-spline resampling (the spline's second derivatives, ~ value / step², \
                 overflow f64); rescale the time column (e.g. to seconds)"
            ),
            SplineNonFinite {
                column,
                time_col,
                min_step,
                max_step,
            } => write!(
                f,
                "cubic-spline resampling of column {column} produced non-finite values from \
                 finite data: the steps of time column {time_col} range from {min_step:.3e} to \
                 {max_step:.3e}, too extreme for f64 arithmetic; rescale the time column (e.g. to \
                 seconds) or the values"
            ),
            GridTooLarge {
                field,
                rows,
                cols,
                max_values,
            } => {
                // `rows` saturates at u64::MAX (times of 1e300, rates of 1e300 Hz).
                let rows = if *rows == u64::MAX {
                    format!("more than {:e}", u64::MAX as f64)
                } else {
                    rows.to_string()
                };
                write!(
                    f,
                    "{field} asks for {rows} output rows x {cols} columns, more than the limit \
                     of {max_values} values"
                )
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
            Cancelled => f.write_str("cancelled"),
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
