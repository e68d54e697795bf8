//! The blocking part of Train: read the selected rows, fit the hyperparameters unless they
//! are given, train the model and measure its training error.

use super::TRAIN_NMSE_ROWS;
use super::plan::TrainPlan;
use super::predict::predict_blocks;
use crate::align::RowSource;
use crate::error::Error;
use crate::gp::GpError;
use crate::gp::{
    self, Dataset, ExactGpParams, GpModel, ModelKind, PredictOptions, SeArdParams, SogpParams,
    SogpSettings,
};
use crate::names::Named;
use crate::proto;
use crate::service::sources::StoredRows;
use crate::work::Work;
use std::time::Instant;

/// Shares of a job's progress: reading the rows, the hyperparameter fit, then training.
const READ_SHARE: f64 = 0.05;
const HYPER_UNTIL: f64 = 0.85;
const FIT_UNTIL: f64 = 0.97;

/// What the blocking part of Train produces.
pub(super) struct Trained {
    pub(super) model: GpModel,
    pub(super) hyper_fit: Option<proto::HyperFitReport>,
    pub(super) train_nmse: f64,
    pub(super) seconds: f64,
}

/// Reads every selected row, fits the hyperparameters if needed and trains the model.
/// `given` holds the request's hyperparameters, already validated for the `inputs`. A column
/// the core refuses is named by its data-set name ([`named_column`]).
pub(super) fn train_blocking(
    plan: &TrainPlan,
    given: Option<SeArdParams>,
    sources: &[StoredRows],
    inputs: &[proto::Column],
    outputs: &[proto::Column],
    work: &Work,
) -> Result<Trained, Error> {
    let named = |e: GpError| named_column(e, inputs, outputs);
    let (n_in, n_out) = (inputs.len(), outputs.len());
    let started = Instant::now();
    let width = n_in + n_out;
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for source in sources {
        let read = source.for_each_chunk(&mut |chunk| {
            for row in chunk.chunks_exact(width) {
                x.extend_from_slice(&row[..n_in]);
                y.extend_from_slice(&row[n_in..]);
            }
            Ok(())
        });
        StoredRows::core_result(read, &[source])?;
    }
    if work.is_cancelled() {
        return Err(Error::Cancelled);
    }
    work.report(READ_SHARE, format!("read {} rows", x.len() / n_in.max(1)));
    let data = Dataset::new(&x, n_in, &y, n_out).map_err(named)?;
    let fit_from = if given.is_some() {
        READ_SHARE
    } else {
        HYPER_UNTIL
    };
    let (kernel, hyper_fit) = match given {
        Some(k) => (k, None),
        None => {
            let t = Instant::now();
            let fit = gp::fit_hyperparameters_with(
                &plan.hyper_fit,
                &data,
                &work.part(READ_SHARE, HYPER_UNTIL),
            )
            .map_err(named)?;
            let report = proto::HyperFitReport {
                log_marginal_likelihood: fit.log_marginal_likelihood,
                rows_used: fit.rows_used as u64,
                restarts: plan.hyper_fit.restarts as u32,
                fit_seconds: t.elapsed().as_secs_f64(),
            };
            (fit.params, Some(report))
        }
    };
    let model = match plan.kind {
        ModelKind::Exact => {
            let params = ExactGpParams {
                max_rows: plan.max_rows as usize,
                ..ExactGpParams::new(kernel)
            };
            GpModel::Exact(params.fit(&data).map_err(named)?)
        }
        ModelKind::Sogp => {
            let params = SogpParams {
                kernel,
                settings: SogpSettings {
                    novelty_tol: plan.tolerance,
                    ..SogpSettings::with_capacity(plan.capacity as usize)
                },
            };
            GpModel::Sparse(
                params
                    .fit_with(&data, &work.part(fit_from, FIT_UNTIL))
                    .map_err(named)?,
            )
        }
    };
    if work.is_cancelled() {
        return Err(Error::Cancelled);
    }
    work.report(FIT_UNTIL, "measuring the training error");
    let train_nmse = training_nmse(&model, &x, &y, n_in, n_out)?;
    if !train_nmse.is_finite() {
        // A model that cannot predict its own training rows is a numerical breakdown of the
        // core, not something to store and serve. Bad input never gets here: the kernel's
        // ranges and the standardizer's column check refuse it first, so this guards bugs.
        return Err(Error::Internal(format!(
            "the trained {} model predicts non-finite values on its training rows",
            plan.kind.name()
        )));
    }
    Ok(Trained {
        model,
        hyper_fit,
        train_nmse,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// nMSE on at most [`TRAIN_NMSE_ROWS`] evenly spaced training rows.
pub(super) fn training_nmse(
    model: &GpModel,
    x: &[f64],
    y: &[f64],
    n_in: usize,
    n_out: usize,
) -> Result<f64, Error> {
    let rows = x.len() / n_in;
    let step = rows.div_ceil(TRAIN_NMSE_ROWS).max(1);
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for r in (0..rows).step_by(step) {
        xs.extend_from_slice(&x[r * n_in..(r + 1) * n_in]);
        ys.extend_from_slice(&y[r * n_out..(r + 1) * n_out]);
    }
    let p = predict_blocks(model, &xs, PredictOptions::default())?;
    Ok(gp::nmse(&p.mean, &ys, n_out))
}

pub(super) fn basis_vectors(model: &GpModel) -> u32 {
    match model {
        GpModel::Exact(m) => m.rows() as u32,
        GpModel::Sparse(m) => m.len() as u32,
    }
}

pub(super) fn kernel_of(model: &GpModel) -> &SeArdParams {
    match model {
        GpModel::Exact(m) => m.kernel(),
        GpModel::Sparse(m) => m.kernel(),
    }
}

/// The core's column overflow, with the column named as in the data set under the field it
/// was selected by (`inputs` or `outputs`); every other error through the one map.
pub(super) fn named_column(
    e: GpError,
    inputs: &[proto::Column],
    outputs: &[proto::Column],
) -> Error {
    match e {
        GpError::ColumnOverflow { what, column } => {
            let columns = if what == "outputs" { outputs } else { inputs };
            let name = columns.get(column).map_or("?", |c| c.name.as_str());
            Error::invalid(what, format!("'{name}': {}", e.reason()))
        }
        other => other.into(),
    }
}
