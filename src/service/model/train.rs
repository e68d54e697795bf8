//! The blocking part of Train: read the selected rows, fit the hyperparameters unless they
//! are given, train the model and measure its training error.

use super::TRAIN_NMSE_ROWS;
use super::plan::TrainPlan;
use super::predict::predict_blocks;
use crate::align::RowSource;
use crate::error::Error;
use crate::gp::GpError;
use crate::gp::{
    self, Dataset, ExactGpParams, GpModel, ModelKind, NoiseGroups, NoiseMode, PredictOptions,
    ResidualFilter, SeArdParams, SogpParams, SogpSettings,
};
use crate::names::Named;
use crate::proto;
use crate::service::sources::StoredRows;
use crate::work::Work;
use std::time::Instant;

/// Shares of a job's progress: reading the rows, the residual filter (if any), the
/// hyperparameter fit, then training.
const READ_SHARE: f64 = 0.05;
const FILTER_UNTIL: f64 = 0.25;
const HYPER_UNTIL: f64 = 0.85;
const FIT_UNTIL: f64 = 0.97;

/// What training did with one data set's rows.
pub(super) struct SourceReport {
    /// Rows read.
    pub(super) rows: u64,
    /// Rows trained on.
    pub(super) kept: u64,
    /// Rows the residual filter dropped.
    pub(super) filtered: u64,
    /// The noise variance its rows had (unset when none was kept).
    pub(super) noise_var: Option<f64>,
    pub(super) mode: proto::NoiseMode,
    /// Its rows in the hyperparameter fit's subsample.
    pub(super) hyper_fit_rows: u64,
    pub(super) train_nmse: Option<f64>,
}

/// What the blocking part of Train produces.
pub(super) struct Trained {
    pub(super) model: GpModel,
    pub(super) hyper_fit: Option<proto::HyperFitReport>,
    pub(super) train_nmse: f64,
    pub(super) seconds: f64,
    /// One per data set, in the request's order.
    pub(super) sources: Vec<SourceReport>,
}

/// Reads every selected row, filters the transferred rows if asked, fits the hyperparameters
/// (with each data set's noise fitted, given or shared) if needed and trains the model with a
/// noise variance per data set. `given` holds the request's hyperparameters, already
/// validated for the `inputs`. A column the core refuses is named by its data-set name
/// ([`named_column`]).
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
    let mut counts = Vec::with_capacity(sources.len());
    for source in sources {
        let before = x.len();
        let read = source.for_each_chunk(&mut |chunk| {
            for row in chunk.chunks_exact(width) {
                x.extend_from_slice(&row[..n_in]);
                y.extend_from_slice(&row[n_in..]);
            }
            Ok(())
        });
        StoredRows::core_result(read, &[source])?;
        counts.push((x.len() - before) / n_in.max(1));
    }
    if work.is_cancelled() {
        return Err(Error::Cancelled);
    }
    work.report(READ_SHARE, format!("read {} rows", x.len() / n_in.max(1)));
    let mut filtered = vec![0usize; counts.len()];
    let filter_until = match plan.filter_sigma {
        Some(k) => {
            filtered = filter_rows(
                plan,
                k,
                &mut x,
                &mut y,
                &counts,
                (n_in, n_out),
                &work.part(READ_SHARE, FILTER_UNTIL),
            )
            .map_err(named)?;
            FILTER_UNTIL
        }
        None => READ_SHARE,
    };
    let kept: Vec<usize> = counts.iter().zip(&filtered).map(|(c, f)| c - f).collect();
    let row_groups = NoiseGroups::from_counts(&kept, Vec::new()).row_groups;
    // A data set left without rows carries no noise: shared, so the core sees no parameter
    // without data.
    let modes: Vec<NoiseMode> = plan
        .noise
        .iter()
        .zip(&kept)
        .enumerate()
        .map(|(i, (m, &k))| {
            if i > 0 && k == 0 {
                NoiseMode::Shared
            } else {
                *m
            }
        })
        .collect();
    let data = Dataset::new(&x, n_in, &y, n_out).map_err(named)?;
    let fitted = given.is_none();
    let fit_from = if given.is_some() {
        filter_until
    } else {
        HYPER_UNTIL
    };
    let (kernel, noise_vars, hyper_fit, hyper_rows) = match given {
        Some(k) => {
            let vars = modes
                .iter()
                .map(|m| match m {
                    NoiseMode::Given(v) => *v,
                    // Fitted is refused with given hyperparameters, except for the first
                    // data set, whose noise is the given kernel's.
                    _ => k.noise_var,
                })
                .collect();
            (k, vars, None, vec![0; kept.len()])
        }
        None => {
            let t = Instant::now();
            let fit = gp::fit_hyperparameters_grouped(
                &plan.hyper_fit,
                &data,
                &row_groups,
                &modes,
                &work.part(filter_until, HYPER_UNTIL),
            )
            .map_err(named)?;
            let report = proto::HyperFitReport {
                log_marginal_likelihood: fit.log_marginal_likelihood,
                rows_used: fit.rows_used as u64,
                restarts: plan.hyper_fit.restarts as u32,
                fit_seconds: t.elapsed().as_secs_f64(),
            };
            (
                fit.params,
                fit.group_noise_vars,
                Some(report),
                fit.rows_per_group,
            )
        }
    };
    // One noise for every row is the model without groups (the layout before them).
    let noise = if noise_vars.iter().all(|v| *v == kernel.noise_var) {
        NoiseGroups::single(data.rows(), kernel.noise_var)
    } else {
        NoiseGroups {
            row_groups: row_groups.clone(),
            noise_vars: noise_vars.clone(),
        }
    };
    let model = match plan.kind {
        ModelKind::Exact => {
            let params = ExactGpParams {
                max_rows: plan.max_rows as usize,
                ..ExactGpParams::new(kernel)
            };
            GpModel::Exact(params.fit_grouped(&data, &noise).map_err(named)?)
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
                    .fit_grouped_with(&data, &noise, &work.part(fit_from, FIT_UNTIL))
                    .map_err(named)?,
            )
        }
    };
    if work.is_cancelled() {
        return Err(Error::Cancelled);
    }
    work.report(FIT_UNTIL, "measuring the training error");
    let (train_nmse, per_set) =
        training_nmse_by_group(&model, &x, &y, &row_groups, counts.len(), (n_in, n_out))?;
    if !train_nmse.is_finite() {
        // A model that cannot predict its own training rows is a numerical breakdown of the
        // core, not something to store and serve. Bad input never gets here: the kernel's
        // ranges and the standardizer's column check refuse it first, so this guards bugs.
        return Err(Error::Internal(format!(
            "the trained {} model predicts non-finite values on its training rows",
            plan.kind.name()
        )));
    }
    let sources = (0..counts.len())
        .map(|i| SourceReport {
            rows: counts[i] as u64,
            kept: kept[i] as u64,
            filtered: filtered[i] as u64,
            noise_var: (kept[i] > 0).then_some(noise_vars[i]),
            mode: match (i, plan.noise[i]) {
                (0, _) if fitted => proto::NoiseMode::Fitted,
                (0, _) => proto::NoiseMode::Given,
                (_, NoiseMode::Fitted) => proto::NoiseMode::Fitted,
                (_, NoiseMode::Given(_)) => proto::NoiseMode::Given,
                (_, NoiseMode::Shared) => proto::NoiseMode::Shared,
            },
            hyper_fit_rows: hyper_rows.get(i).copied().unwrap_or(0) as u64,
            train_nmse: per_set[i],
        })
        .collect();
    Ok(Trained {
        model,
        hyper_fit,
        train_nmse,
        seconds: started.elapsed().as_secs_f64(),
        sources,
    })
}

/// Runs the residual filter of every data set after the first against the first's rows and
/// compacts `x`, `y` to the kept rows; returns the rows dropped per data set (0 for the
/// first). A data set whose every row fails keeps none of them (it is reported so).
fn filter_rows(
    plan: &TrainPlan,
    k: f64,
    x: &mut Vec<f64>,
    y: &mut Vec<f64>,
    counts: &[usize],
    (n_in, n_out): (usize, usize),
    work: &Work,
) -> Result<Vec<usize>, GpError> {
    let own = counts[0];
    let (own_x, rest_x) = x.split_at(own * n_in);
    let (own_y, rest_y) = y.split_at(own * n_out);
    let outcome = gp::residual_filter(
        &ResidualFilter {
            k,
            fit: plan.hyper_fit,
        },
        &Dataset::new(own_x, n_in, own_y, n_out)?,
        &Dataset::new(rest_x, n_in, rest_y, n_out)?,
        work,
    )?;
    let mut filtered = vec![0; counts.len()];
    let mut set = 1;
    let mut left_in_set = counts.get(1).copied().unwrap_or(0);
    let mut write = own;
    for (r, keep) in outcome.keep.iter().enumerate() {
        while left_in_set == 0 {
            set += 1;
            left_in_set = counts[set];
        }
        left_in_set -= 1;
        let from = own + r;
        if *keep {
            x.copy_within(from * n_in..(from + 1) * n_in, write * n_in);
            y.copy_within(from * n_out..(from + 1) * n_out, write * n_out);
            write += 1;
        } else {
            filtered[set] += 1;
        }
    }
    x.truncate(write * n_in);
    y.truncate(write * n_out);
    for (i, f) in filtered.iter().enumerate() {
        if *f > 0 && *f == counts[i] {
            tracing::warn!(
                data_set = i,
                rows = counts[i],
                "the residual filter dropped every row of a data set; it contributes none"
            );
        }
    }
    Ok(filtered)
}

/// nMSE on at most [`TRAIN_NMSE_ROWS`] evenly spaced training rows, overall and per group
/// (each group's own rows among them; `None` for a group without any).
pub(super) fn training_nmse_by_group(
    model: &GpModel,
    x: &[f64],
    y: &[f64],
    row_groups: &[u32],
    groups: usize,
    (n_in, n_out): (usize, usize),
) -> Result<(f64, Vec<Option<f64>>), Error> {
    let rows = x.len() / n_in;
    let step = rows.div_ceil(TRAIN_NMSE_ROWS).max(1);
    let (mut xs, mut ys, mut gs) = (Vec::new(), Vec::new(), Vec::new());
    for r in (0..rows).step_by(step) {
        xs.extend_from_slice(&x[r * n_in..(r + 1) * n_in]);
        ys.extend_from_slice(&y[r * n_out..(r + 1) * n_out]);
        gs.push(row_groups[r]);
    }
    let p = predict_blocks(model, &xs, PredictOptions::default())?;
    let overall = gp::nmse(&p.mean, &ys, n_out);
    let mut per = vec![None; groups];
    for (g, slot) in per.iter_mut().enumerate() {
        let (mut pm, mut tm) = (Vec::new(), Vec::new());
        for (i, _) in gs.iter().enumerate().filter(|(_, h)| **h as usize == g) {
            pm.extend_from_slice(&p.mean[i * n_out..(i + 1) * n_out]);
            tm.extend_from_slice(&ys[i * n_out..(i + 1) * n_out]);
        }
        if !tm.is_empty() {
            *slot = Some(gp::nmse(&pm, &tm, n_out));
        }
    }
    Ok((overall, per))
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
