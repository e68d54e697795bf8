//! The blocking part of Train: read the selected rows, fit the hyperparameters unless they
//! are given, train the model and measure its training error.

use super::TRAIN_NMSE_ROWS;
use super::plan::TrainPlan;
use super::predict::predict_blocks;
use crate::align::RowSource;
use crate::error::Error;
use crate::gp::GpError;
use crate::gp::{
    self, Dataset, DatasetChunks, ExactGpParams, GpModel, HyperFit, HyperFitSettings, ModelKind,
    NoiseGroups, NoiseMode, PredictOptions, ResidualFilter, SeArdParams, SgprFit, SgprSettings,
    SogpParams, SogpSettings,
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
    /// Rows the transfer guard dropped.
    pub(super) guarded: u64,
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
    /// What the transfer guard measured, when it ran.
    pub(super) guard: Option<proto::TransferGuardReport>,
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
    let mut kept: Vec<usize> = counts.iter().zip(&filtered).map(|(c, f)| c - f).collect();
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
    let given_kernel = given.clone();
    // Sgpr fits its hyperparameters with the model, by its bound on every row.
    let mut sgpr_model = None;
    let (mut kernel, mut noise_vars, mut hyper_fit, mut hyper_rows) = match given {
        None if plan.kind == ModelKind::Sgpr => {
            let t = Instant::now();
            let fit = fit_sgpr_model(plan, None, &data, &work.part(filter_until, HYPER_UNTIL))
                .map_err(named)?;
            let report = sgpr_fit_report(&fit, t.elapsed().as_secs_f64());
            let kernel = fit.model.kernel().clone();
            sgpr_model = Some(GpModel::Sparse(fit.model));
            (
                kernel.clone(),
                vec![kernel.noise_var; kept.len()],
                Some(report),
                kept.clone(),
            )
        }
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
            let report = exact_fit_report(&fit, &plan.hyper_fit, t.elapsed().as_secs_f64());
            (
                fit.params,
                fit.group_noise_vars,
                Some(report),
                fit.rows_per_group,
            )
        }
    };
    let mut noise = noise_groups(&kept, &noise_vars, kernel.noise_var);
    let others = kept[1..].iter().sum::<usize>();
    let (guard, guard_until) = match plan.guard_folds {
        Some(folds) if others > 0 => {
            let until = fit_from + 0.8 * (FIT_UNTIL - fit_from);
            let outcome = run_guard(
                plan,
                folds,
                given_kernel,
                (&x, &y),
                (n_in, n_out),
                &kept,
                (kernel.clone(), &noise_vars),
                &named,
                &work.part(fit_from, until),
            )?;
            (Some(outcome), until)
        }
        _ => (None, fit_from),
    };
    let guard_report = guard.as_ref().map(|g| g.report);
    // When the guard drops the other data sets, the model is the first data set's alone, with
    // its own hyperparameters.
    let mut guarded = vec![0; counts.len()];
    if let Some(g) = guard.filter(|g| !g.report.transfer_kept) {
        let own = kept[0];
        x.truncate(own * n_in);
        y.truncate(own * n_out);
        for i in 1..kept.len() {
            guarded[i] = std::mem::take(&mut kept[i]);
            hyper_rows[i] = 0;
        }
        hyper_rows[0] = g.own_fit.as_ref().map_or(0, |r| r.rows_used as usize);
        noise_vars[0] = g.own_kernel.noise_var;
        noise = NoiseGroups::single(own, g.own_kernel.noise_var);
        hyper_fit = g.own_fit;
        kernel = g.own_kernel;
        sgpr_model = None;
    }
    let data = Dataset::new(&x, n_in, &y, n_out).map_err(named)?;
    let row_groups = NoiseGroups::from_counts(&kept, Vec::new()).row_groups;
    let model = match sgpr_model {
        Some(model) => model,
        None => fit_model(
            plan,
            kernel,
            &data,
            &noise,
            &work.part(guard_until, FIT_UNTIL),
        )
        .map_err(named)?,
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
            guarded: guarded[i] as u64,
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
        guard: guard_report,
    })
}

/// The training rows' noise: one variance per data set (`kept` rows each), or the layout
/// without groups when every data set has the kernel's noise.
fn noise_groups(kept: &[usize], noise_vars: &[f64], kernel_noise: f64) -> NoiseGroups {
    if noise_vars.iter().all(|v| *v == kernel_noise) {
        NoiseGroups::single(kept.iter().sum(), kernel_noise)
    } else {
        NoiseGroups::from_counts(kept, noise_vars.to_vec())
    }
}

/// Trains the plan's kind of model on `data` with this kernel and noise.
fn fit_model(
    plan: &TrainPlan,
    kernel: SeArdParams,
    data: &Dataset<'_>,
    noise: &NoiseGroups,
    work: &Work,
) -> Result<GpModel, GpError> {
    Ok(match plan.kind {
        ModelKind::Exact => {
            let params = ExactGpParams {
                max_rows: plan.max_rows as usize,
                ..ExactGpParams::new(kernel)
            };
            GpModel::Exact(params.fit_grouped(data, noise)?)
        }
        ModelKind::Sogp => {
            let params = SogpParams {
                kernel,
                settings: SogpSettings {
                    novelty_tol: plan.tolerance,
                    ..SogpSettings::with_capacity(plan.capacity as usize)
                },
            };
            GpModel::Sparse(params.fit_grouped_with(data, noise, work)?)
        }
        // One noise for all rows (the plan refuses per-data-set noise for sgpr); the
        // inducing inputs are fitted with the given kernel.
        ModelKind::Sgpr => GpModel::Sparse(fit_sgpr_model(plan, Some(kernel), data, work)?.model),
    })
}

/// The sgpr fit of `data` (hyperparameters fitted unless `kernel` is given).
fn fit_sgpr_model(
    plan: &TrainPlan,
    kernel: Option<SeArdParams>,
    data: &Dataset<'_>,
    work: &Work,
) -> Result<SgprFit, GpError> {
    let settings = SgprSettings {
        inducing: plan.capacity as usize,
        max_iter: plan.max_iterations,
        seed: plan.hyper_fit.seed,
        bounds: plan.hyper_fit.bounds,
        kernel,
        ..SgprSettings::default()
    };
    gp::fit_sgpr(
        &settings,
        &DatasetChunks::new(data, settings.chunk_rows),
        work,
    )
}

/// The report of an exact-GP hyperparameter fit: the chosen fit's iterations and stop reason
/// (without screening the best start's run; with screening the refinement stages', summed,
/// and the last stage's stop), and the hyperparameters left at a bound of the box.
pub(super) fn exact_fit_report(
    fit: &HyperFit,
    settings: &HyperFitSettings,
    seconds: f64,
) -> proto::HyperFitReport {
    let (iterations, stop) = match fit.refinement.last() {
        Some(last) => (
            fit.refinement.iter().map(|r| r.iterations).sum::<usize>(),
            last.stop.name(),
        ),
        None => fit
            .restarts
            .iter()
            .max_by(|a, b| {
                a.log_marginal_likelihood
                    .total_cmp(&b.log_marginal_likelihood)
            })
            .map_or((0, ""), |b| (b.iterations, b.stop.name())),
    };
    proto::HyperFitReport {
        log_marginal_likelihood: fit.log_marginal_likelihood,
        rows_used: fit.rows_used as u64,
        restarts: settings.restarts as u32,
        fit_seconds: seconds,
        iterations: iterations as u32,
        stop_reason: stop.into(),
        warnings: gp::at_bounds(&fit.params, &settings.bounds),
        objective: "exact_log_marginal_likelihood".into(),
    }
}

/// The report of an sgpr fit.
fn sgpr_fit_report(fit: &SgprFit, seconds: f64) -> proto::HyperFitReport {
    proto::HyperFitReport {
        log_marginal_likelihood: fit.bound,
        rows_used: fit.rows as u64,
        restarts: 1,
        fit_seconds: seconds,
        iterations: fit.iterations as u32,
        stop_reason: fit.stop.name().into(),
        warnings: fit.at_bounds.clone(),
        objective: "sgpr_evidence_lower_bound".into(),
    }
}

/// What the transfer guard decided, with the first data set's own hyperparameters (and their
/// fit's report, when fitted) for the model without the others.
struct GuardOutcome {
    report: proto::TransferGuardReport,
    own_kernel: SeArdParams,
    own_fit: Option<proto::HyperFitReport>,
}

/// The transfer guard (`TrainModelRequest.transfer_guard`): blocked cross-validation on the
/// first data set's rows, with and without the other data sets.
///
/// `x`, `y` hold the kept rows, the first data set's `kept[0]` first. The first data set's
/// rows are cut into `folds` contiguous blocks; block b held out, model A is trained on the
/// rest of the first data set alone (its own kernel: `given`, or fitted on all its rows) and
/// model B on the rest plus every other data set (`with` = the request's kernel and per-data-
/// set noises). Both predict block b; the held-out nMSE is Σ_b Σ_rows (y − m)² over the
/// first data set's rows, divided by each output's variance over those rows and averaged
/// over outputs. The others are kept when nMSE_B ≤ nMSE_A. The kernels are fitted once on
/// all rows, not per fold (a fit per fold would cost folds × the fit). That favours A a
/// little more than B: A's kernel saw each held-out block among the own rows alone, B's among
/// a subsample shared with the other data sets. The guard leans toward dropping, the safe
/// side for a guard against negative transfer.
#[allow(clippy::too_many_arguments)]
fn run_guard(
    plan: &TrainPlan,
    folds: usize,
    given: Option<SeArdParams>,
    (x, y): (&[f64], &[f64]),
    (n_in, n_out): (usize, usize),
    kept: &[usize],
    with: (SeArdParams, &[f64]),
    named: &dyn Fn(GpError) -> Error,
    work: &Work,
) -> Result<GuardOutcome, Error> {
    let own = kept[0];
    // Train's preparation refused fewer rows (the filter never drops the first data set's).
    debug_assert!(own >= 2 * folds, "{own} rows for {folds} blocks");
    let (own_x, own_y) = (&x[..own * n_in], &y[..own * n_out]);
    let (own_kernel, own_fit) = match given {
        Some(k) => (k, None),
        None => {
            let t = Instant::now();
            let own_data = Dataset::new(own_x, n_in, own_y, n_out).map_err(named)?;
            let fit =
                gp::fit_hyperparameters_with(&plan.hyper_fit, &own_data, &work.part(0.0, 0.2))
                    .map_err(named)?;
            let report = exact_fit_report(&fit, &plan.hyper_fit, t.elapsed().as_secs_f64());
            (fit.params, Some(report))
        }
    };
    let (with_kernel, with_vars) = with;
    // Each output's variance over the first data set's rows.
    let var: Vec<f64> = (0..n_out)
        .map(|j| {
            let col = own_y.iter().skip(j).step_by(n_out);
            let mean = col.clone().sum::<f64>() / own as f64;
            let v = col.map(|v| (v - mean).powi(2)).sum::<f64>() / own as f64;
            if v > 0.0 { v } else { 1.0 }
        })
        .collect();
    let (mut sse_own, mut sse_with) = (vec![0.0; n_out], vec![0.0; n_out]);
    for b in 0..folds {
        if work.is_cancelled() {
            return Err(Error::Cancelled);
        }
        let (lo, hi) = (b * own / folds, (b + 1) * own / folds);
        let held_x = &own_x[lo * n_in..hi * n_in];
        let held_y = &own_y[lo * n_out..hi * n_out];
        // The first data set without block b, then (for B) the others.
        let mut fx = own_x[..lo * n_in].to_vec();
        fx.extend_from_slice(&own_x[hi * n_in..]);
        let mut fy = own_y[..lo * n_out].to_vec();
        fy.extend_from_slice(&own_y[hi * n_out..]);
        let rest = own - (hi - lo);
        let part = |k: usize| {
            let span = 0.2 + 0.8 * (b as f64 + k as f64 / 2.0) / folds as f64;
            work.part(span, span + 0.4 / folds as f64)
        };
        let a = fit_model(
            plan,
            own_kernel.clone(),
            &Dataset::new(&fx, n_in, &fy, n_out).map_err(named)?,
            &NoiseGroups::single(rest, own_kernel.noise_var),
            &part(0),
        )
        .map_err(named)?;
        fx.extend_from_slice(&x[own * n_in..]);
        fy.extend_from_slice(&y[own * n_out..]);
        let mut counts = kept.to_vec();
        counts[0] = rest;
        let with_model = fit_model(
            plan,
            with_kernel.clone(),
            &Dataset::new(&fx, n_in, &fy, n_out).map_err(named)?,
            &noise_groups(&counts, with_vars, with_kernel.noise_var),
            &part(1),
        )
        .map_err(named)?;
        for (model, sse) in [(&a, &mut sse_own), (&with_model, &mut sse_with)] {
            let p = predict_blocks(model, held_x, PredictOptions::default())?;
            for (m, t) in p.mean.chunks_exact(n_out).zip(held_y.chunks_exact(n_out)) {
                for j in 0..n_out {
                    sse[j] += (m[j] - t[j]).powi(2);
                }
            }
        }
    }
    let nmse = |sse: &[f64]| {
        sse.iter()
            .zip(&var)
            .map(|(s, v)| s / own as f64 / v)
            .sum::<f64>()
            / n_out as f64
    };
    let (own_only_nmse, with_transfer_nmse) = (nmse(&sse_own), nmse(&sse_with));
    // A model that predicts non-finite values loses; both doing so is a breakdown of the core
    // (bad input is refused before training), not a decision.
    let transfer_kept = match (own_only_nmse.is_finite(), with_transfer_nmse.is_finite()) {
        (true, true) => with_transfer_nmse <= own_only_nmse,
        (false, true) => true,
        (true, false) => false,
        (false, false) => {
            return Err(Error::Internal(
                "the transfer guard's held-out predictions are non-finite with and without the \
                 other data sets"
                    .into(),
            ));
        }
    };
    Ok(GuardOutcome {
        report: proto::TransferGuardReport {
            folds: folds as u32,
            own_only_nmse,
            with_transfer_nmse,
            transfer_kept,
        },
        own_kernel,
        own_fit,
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
