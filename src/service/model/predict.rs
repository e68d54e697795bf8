//! Client matrices in, predictions out: width checks, blockwise prediction and the answer
//! size limit.

use super::PREDICT_BLOCK_ROWS;
use crate::error::Error;
use crate::gp::{GpModel, PredictOptions, Prediction, Regressor};
use crate::proto;
use crate::service::convert::{matrix_from_proto, matrix_to_proto};

/// A client matrix of `width` columns (INVALID_ARGUMENT naming `field` otherwise); a missing
/// matrix is zero rows.
pub(super) fn rows_of(
    m: Option<&proto::Matrix>,
    field: &str,
    width: usize,
    columns: &[proto::Column],
) -> Result<Vec<f64>, Error> {
    let Some(m) = m else {
        return Ok(Vec::new());
    };
    if m.rows == 0 && m.data.is_empty() {
        return Ok(Vec::new());
    }
    if m.cols as usize != width {
        let names: Vec<&str> = columns.iter().map(|c| c.name.as_str()).collect();
        return Err(Error::invalid(
            field,
            format!(
                "{} columns, but the model has {width} ({})",
                m.cols,
                names.join(", ")
            ),
        ));
    }
    Ok(matrix_from_proto(m, field)?.data)
}

/// Prediction matrices for the wire.
pub(super) fn prediction_to_proto(
    p: &Prediction,
) -> (proto::Matrix, proto::Matrix, Option<proto::Matrix>) {
    let m = |cols: usize, data: &[f64]| matrix_to_proto(p.rows, cols, data);
    (
        m(p.n_out, &p.mean),
        m(p.n_out, &p.variance),
        p.jacobian.as_deref().map(|j| m(p.n_out * p.n_in, j)),
    )
}

/// Predicts in blocks of [`PREDICT_BLOCK_ROWS`] rows, so the exact GP's cross-kernel matrix
/// stays small whatever the batch size; the result is the same as one call.
pub(super) fn predict_blocks(
    model: &GpModel,
    x: &[f64],
    opts: PredictOptions,
) -> Result<Prediction, Error> {
    let d = model.input_dim();
    let mut all: Option<Prediction> = None;
    for block in x.chunks(PREDICT_BLOCK_ROWS * d) {
        let p = model.predict(block, opts)?;
        match all.as_mut() {
            None => all = Some(p),
            Some(a) => {
                a.rows += p.rows;
                a.mean.extend(p.mean);
                a.variance.extend(p.variance);
                if let (Some(j), Some(pj)) = (a.jacobian.as_mut(), p.jacobian) {
                    j.extend(pj);
                }
            }
        }
    }
    match all {
        Some(p) => Ok(p),
        None => Ok(model.predict(x, opts)?),
    }
}

/// INVALID_ARGUMENT (naming `field`) when the answer for `rows` rows would not fit in one
/// gRPC message.
pub(super) fn check_answer_size(
    rows: usize,
    n_in: usize,
    n_out: usize,
    jacobian: bool,
    field: &str,
) -> Result<(), Error> {
    let per_row = 8 * (2 * n_out + if jacobian { n_out * n_in } else { 0 });
    // Leave room for the message framing.
    let max_rows = (crate::transport::MAX_MESSAGE_BYTES - (64 << 10)) / per_row.max(1);
    if rows > max_rows {
        return Err(Error::invalid(
            field,
            format!(
                "{rows} rows would need a {} MB answer, above the {} MiB message limit; send at \
                 most {max_rows} rows per request",
                rows * per_row / 1_000_000,
                crate::transport::MAX_MESSAGE_BYTES >> 20
            ),
        ));
    }
    Ok(())
}

pub(super) fn predict_options(jacobian: bool, include_noise: bool) -> PredictOptions {
    PredictOptions {
        jacobian,
        include_noise,
    }
}
