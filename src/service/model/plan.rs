//! Validating a Train request and resolving its data sets and columns.

use super::{
    DEFAULT_CAPACITY, DEFAULT_EXACT_MAX_ROWS, DEFAULT_HYPER_ROWS, DEFAULT_INDUCING,
    DEFAULT_RESTARTS, DEFAULT_SGPR_ITERATIONS, DEFAULT_TOLERANCE, EXACT_MAX_ROWS_LIMIT,
    MAX_CAPACITY, MAX_HYPER_ROWS, MAX_NAME_BYTES, MAX_RESTARTS, MAX_SGPR_ITERATIONS,
};
use crate::dataset::Role;
use crate::error::Error;
use crate::gp::{HyperFitSettings, ModelKind, NOISE_VAR_MAX, NoiseMode};
use crate::ids::DatasetId;
use crate::proto;
use crate::service::convert::{
    column_to_proto, model_kind_from_proto, role_to_proto, select_columns,
};
use crate::service::model_codec::sparse_encoded_bytes;
use crate::store::{DatasetRecord, Store};

/// The validated settings of a Train request.
pub(super) struct TrainPlan {
    pub(super) kind: ModelKind,
    /// Sogp: the basis-vector budget; sgpr: the inducing inputs.
    pub(super) capacity: u32,
    pub(super) tolerance: f64,
    /// Sgpr: L-BFGS iterations of the bound's fit at most.
    pub(super) max_iterations: usize,
    pub(super) max_rows: u32,
    pub(super) hyper: Option<proto::Hyperparameters>,
    pub(super) hyper_fit: HyperFitSettings,
    /// The noise of each data set (in `dataset_ids` order), defaults applied. Entry 0 is
    /// always `Fitted` in the core's sense: the kernel's noise, fitted with the
    /// hyperparameters or given in them.
    pub(super) noise: Vec<NoiseMode>,
    /// The residual filter's cut k, if any.
    pub(super) filter_sigma: Option<f64>,
    /// The transfer guard's held-out blocks, if any (`TrainModelRequest.transfer_guard`).
    pub(super) guard_folds: Option<usize>,
}

/// The transfer guard's default and largest number of held-out blocks.
pub(super) const DEFAULT_GUARD_FOLDS: u32 = 5;
pub(super) const MAX_GUARD_FOLDS: u32 = 20;

impl TrainPlan {
    pub(super) fn from_request(req: &proto::TrainModelRequest) -> Result<Self, Error> {
        let kind = model_kind_from_proto(req.kind)
            .map_err(|raw| {
                Error::invalid(
                    "kind",
                    format!("unknown model kind {raw}; choose exact, sogp or sgpr"),
                )
            })?
            .unwrap_or(ModelKind::Sogp);
        let sogp_only = |field: &str| {
            Error::invalid(
                field,
                "applies to kind sogp only; the exact GP keeps every row",
            )
        };
        let (capacity, tolerance) = match kind {
            ModelKind::Sogp => {
                let capacity = req.capacity.unwrap_or(DEFAULT_CAPACITY);
                if capacity == 0 {
                    return Err(Error::invalid(
                        "capacity",
                        "must be at least 1 basis vector",
                    ));
                }
                if capacity > MAX_CAPACITY {
                    return Err(Error::invalid(
                        "capacity",
                        format!(
                            "{capacity} is above the maximum of {MAX_CAPACITY} basis vectors: \
                             a sparse model stores four B x B matrices and is exported as one \
                             message of at most {} MiB",
                            crate::transport::MAX_MESSAGE_BYTES >> 20
                        ),
                    ));
                }
                let tolerance = req.tolerance.unwrap_or(DEFAULT_TOLERANCE);
                // Novelty is relative to σ_f² and never exceeds 1: a tolerance of 1 or more
                // would keep no basis vector, and the model would learn nothing.
                if !(tolerance.is_finite() && (0.0..1.0).contains(&tolerance)) {
                    return Err(Error::invalid(
                        "tolerance",
                        format!(
                            "must be in [0, 1): the novelty of a sample is relative to the \
                             signal variance and never exceeds 1, so a tolerance of 1 or more \
                             keeps no basis vector; got {tolerance}"
                        ),
                    ));
                }
                (capacity, tolerance)
            }
            ModelKind::Sgpr => {
                let m = req.capacity.unwrap_or(DEFAULT_INDUCING);
                if !(1..=MAX_CAPACITY).contains(&m) {
                    return Err(Error::invalid(
                        "capacity",
                        format!(
                            "kind sgpr: the inducing inputs must be 1..={MAX_CAPACITY} (a sparse \
                             model stores four M x M matrices and is exported as one message), \
                             got {m}"
                        ),
                    ));
                }
                if req.tolerance.is_some() {
                    return Err(sogp_only("tolerance"));
                }
                (m, 0.0)
            }
            ModelKind::Exact => {
                if req.capacity.is_some() {
                    return Err(sogp_only("capacity"));
                }
                if req.tolerance.is_some() {
                    return Err(sogp_only("tolerance"));
                }
                (0, 0.0)
            }
        };
        let max_rows = match (kind, req.max_rows) {
            (ModelKind::Exact, None) => DEFAULT_EXACT_MAX_ROWS,
            (ModelKind::Exact, Some(n)) if (1..=EXACT_MAX_ROWS_LIMIT).contains(&n) => n,
            (ModelKind::Exact, Some(n)) => {
                return Err(Error::invalid(
                    "max_rows",
                    format!("must be 1..={EXACT_MAX_ROWS_LIMIT}, got {n}"),
                ));
            }
            (_, Some(_)) => {
                return Err(Error::invalid(
                    "max_rows",
                    "applies to kind exact only; a sparse GP is bounded by its capacity",
                ));
            }
            (_, None) => 0,
        };
        let max_iterations = match (kind, req.max_iterations) {
            (ModelKind::Sgpr, None) => DEFAULT_SGPR_ITERATIONS,
            (ModelKind::Sgpr, Some(n)) if n <= MAX_SGPR_ITERATIONS => n,
            (ModelKind::Sgpr, Some(n)) => {
                return Err(Error::invalid(
                    "max_iterations",
                    format!("must be 0..={MAX_SGPR_ITERATIONS}, got {n}"),
                ));
            }
            (_, Some(_)) => {
                return Err(Error::invalid(
                    "max_iterations",
                    "applies to kind sgpr only (the exact fit's iterations are fixed)",
                ));
            }
            (_, None) => 0,
        } as usize;
        if kind == ModelKind::Sgpr
            && let Some(i) = (1..req.dataset_noise.len()).find(|&i| {
                matches!(
                    proto::NoiseMode::try_from(req.dataset_noise[i].mode),
                    Ok(proto::NoiseMode::Fitted | proto::NoiseMode::Given)
                )
            })
        {
            return Err(Error::invalid(
                format!("dataset_noise[{i}].mode"),
                "kind sgpr has one noise variance for all its rows: every data set shares the \
                 first's (use kind exact or sogp to weigh data sets by their own noise)",
            ));
        }
        let fit = req.hyper_fit.unwrap_or_default();
        let hyper_rows = match fit.max_rows {
            0 => DEFAULT_HYPER_ROWS,
            n if n <= MAX_HYPER_ROWS => n,
            n => {
                return Err(Error::invalid(
                    "hyper_fit.max_rows",
                    format!("{n} is above the maximum of {MAX_HYPER_ROWS} (the fit is O(n³))"),
                ));
            }
        };
        let restarts = match fit.restarts {
            0 => DEFAULT_RESTARTS,
            n if n <= MAX_RESTARTS => n,
            n => {
                return Err(Error::invalid(
                    "hyper_fit.restarts",
                    format!("{n} is above the maximum of {MAX_RESTARTS}"),
                ));
            }
        };
        if req.name.len() > MAX_NAME_BYTES {
            return Err(Error::invalid(
                "name",
                format!(
                    "{} bytes is longer than the limit of {MAX_NAME_BYTES}",
                    req.name.len()
                ),
            ));
        }
        let mut noise = noise_plan(req)?;
        if kind == ModelKind::Sgpr {
            // One noise for every row (refused above when asked otherwise).
            noise
                .iter_mut()
                .skip(1)
                .for_each(|m| *m = NoiseMode::Shared);
        }
        let filter_sigma = match req.filter_sigma {
            None => None,
            Some(k) if !(k.is_finite() && k > 0.0) => {
                return Err(Error::invalid(
                    "filter_sigma",
                    format!("must be finite and > 0 (predictive standard deviations), got {k}"),
                ));
            }
            Some(_) if req.dataset_ids.len() < 2 => {
                return Err(Error::invalid(
                    "filter_sigma",
                    "needs two or more data sets: it filters the others' rows against a model \
                     of the first's",
                ));
            }
            Some(k) => Some(k),
        };
        let guard_folds = match &req.transfer_guard {
            None => None,
            Some(_) if req.dataset_ids.len() < 2 => {
                return Err(Error::invalid(
                    "transfer_guard",
                    "needs two or more data sets: it weighs the others against the first's \
                     own rows",
                ));
            }
            Some(g) => {
                let folds = if g.folds == 0 {
                    DEFAULT_GUARD_FOLDS
                } else {
                    g.folds
                };
                if !(2..=MAX_GUARD_FOLDS).contains(&folds) {
                    return Err(Error::invalid(
                        "transfer_guard.folds",
                        format!(
                            "must be 2..={MAX_GUARD_FOLDS} (0 means {DEFAULT_GUARD_FOLDS}), got {folds}"
                        ),
                    ));
                }
                Some(folds as usize)
            }
        };
        Ok(TrainPlan {
            kind,
            guard_folds,
            capacity,
            tolerance,
            max_rows,
            max_iterations,
            noise,
            filter_sigma,
            hyper: req.hyperparameters.clone(),
            hyper_fit: HyperFitSettings {
                restarts: restarts as usize,
                max_rows: hyper_rows as usize,
                seed: fit.seed,
                ..HyperFitSettings::default()
            },
        })
    }

    /// INVALID_ARGUMENT naming `capacity` when a sparse model of this budget with `n_in`
    /// inputs and `n_out` outputs could not be exported as one message.
    pub(super) fn check_encoded_size(&self, n_in: usize, n_out: usize) -> Result<(), Error> {
        if self.kind == ModelKind::Exact {
            return Ok(());
        }
        let bytes = sparse_encoded_bytes(self.capacity as usize, n_in, n_out);
        let limit = crate::transport::MAX_MESSAGE_BYTES - ENCODED_MARGIN_BYTES;
        if bytes > limit {
            return Err(Error::invalid(
                "capacity",
                format!(
                    "{} basis vectors with {n_in} inputs and {n_out} outputs encode to about {} \
                     MiB, above the {} MiB a model may take to be exported as one message; \
                     lower the capacity or select fewer columns",
                    self.capacity,
                    bytes >> 20,
                    limit >> 20
                ),
            ));
        }
        Ok(())
    }
}

/// The noise mode of every data set from `dataset_noise` and the defaults (see the proto):
/// the first data set's is the kernel's; the others' default to fitted with fitted
/// hyperparameters and to shared with given ones. Errors name `dataset_noise[i].mode` or
/// `dataset_noise[i].value`.
fn noise_plan(req: &proto::TrainModelRequest) -> Result<Vec<NoiseMode>, Error> {
    let sets = req.dataset_ids.len().max(1);
    let fitted = req.hyperparameters.is_none();
    if req.dataset_noise.len() > sets {
        return Err(Error::invalid(
            format!("dataset_noise[{sets}]"),
            format!(
                "no data set at index {sets}: dataset_ids lists {sets}, and entry i is the \
                 noise of dataset_ids[i]"
            ),
        ));
    }
    let mut modes = vec![NoiseMode::Fitted];
    for _ in 1..sets {
        modes.push(if fitted {
            NoiseMode::Fitted
        } else {
            NoiseMode::Shared
        });
    }
    for (i, entry) in req.dataset_noise.iter().enumerate() {
        let mode_field = format!("dataset_noise[{i}].mode");
        let value_field = format!("dataset_noise[{i}].value");
        let mode = proto::NoiseMode::try_from(entry.mode).map_err(|_| {
            Error::invalid(
                &mode_field,
                format!(
                    "unknown noise mode {}; choose fitted, given or shared",
                    entry.mode
                ),
            )
        })?;
        if entry.value.is_some() && mode != proto::NoiseMode::Given {
            return Err(Error::invalid(
                value_field,
                "applies to mode given only (a fitted or shared noise takes no value)",
            ));
        }
        if i == 0 {
            match mode {
                proto::NoiseMode::Unspecified | proto::NoiseMode::Shared => {}
                proto::NoiseMode::Fitted if fitted => {}
                proto::NoiseMode::Fitted => {
                    return Err(Error::invalid(
                        mode_field,
                        "the first data set's noise is the kernel's noise_variance, which the \
                         request gives in hyperparameters; leave this entry unspecified",
                    ));
                }
                proto::NoiseMode::Given => {
                    return Err(Error::invalid(
                        mode_field,
                        "the first data set's noise is the kernel's noise_variance: give it in \
                         hyperparameters.noise_variance (with the other hyperparameters), or \
                         leave it fitted",
                    ));
                }
            }
            continue;
        }
        modes[i] = match mode {
            proto::NoiseMode::Unspecified => modes[i],
            proto::NoiseMode::Shared => NoiseMode::Shared,
            proto::NoiseMode::Fitted if fitted => NoiseMode::Fitted,
            proto::NoiseMode::Fitted => {
                return Err(Error::invalid(
                    mode_field,
                    "fitted needs a hyperparameter fit, and the request gives the \
                     hyperparameters; give a value (mode given) or share the first data \
                     set's noise (mode shared)",
                ));
            }
            proto::NoiseMode::Given => {
                let v = entry
                    .value
                    .ok_or_else(|| Error::invalid(&value_field, "mode given needs a value"))?;
                if !(v.is_finite() && v > 0.0 && v <= NOISE_VAR_MAX) {
                    return Err(Error::invalid(
                        value_field,
                        format!(
                            "must be in (0, {NOISE_VAR_MAX:e}] (a variance in the model's \
                             standardized output units), got {v}"
                        ),
                    ));
                }
                NoiseMode::Given(v)
            }
        };
    }
    Ok(modes)
}

/// Room left in a message for the model's metadata (names, hyperparameters, sources).
pub(super) const ENCODED_MARGIN_BYTES: usize = 1 << 20;

/// The training data sets with the indices of their input and output columns.
pub(super) struct TrainingSets {
    pub(super) records: Vec<DatasetRecord>,
    /// Per data set: input column indices, then output column indices.
    pub(super) selects: Vec<Vec<usize>>,
    pub(super) inputs: Vec<proto::Column>,
    pub(super) outputs: Vec<proto::Column>,
}

pub(super) fn default_roles(
    sel: Option<&proto::ColumnSelection>,
    role: Role,
) -> proto::ColumnSelection {
    match sel {
        Some(s) if !s.roles.is_empty() || !s.names.is_empty() || !s.entries.is_empty() => s.clone(),
        _ => proto::ColumnSelection {
            roles: vec![role_to_proto(role) as i32],
            ..Default::default()
        },
    }
}

/// Resolves the selections on the first data set, then finds the same column names in the
/// others (the column mapping: transferred data sets carry the target's names).
pub(super) async fn resolve_training_sets(
    store: &Store,
    tenant: &crate::tenant::Tenant,
    req: &proto::TrainModelRequest,
) -> Result<TrainingSets, Error> {
    if req.dataset_ids.is_empty() {
        return Err(Error::invalid("dataset_ids", "give at least one data set"));
    }
    let mut records = Vec::new();
    for (i, raw) in req.dataset_ids.iter().enumerate() {
        let id = DatasetId::parse(raw, &format!("dataset_ids[{i}]"))?;
        if records.iter().any(|r: &DatasetRecord| r.id == id) {
            return Err(Error::invalid(
                format!("dataset_ids[{i}]"),
                format!("data set {id} is listed twice"),
            ));
        }
        records.push(store.dataset(tenant, &id).await?);
    }
    let first = &records[0];
    let in_sel = default_roles(req.inputs.as_ref(), Role::JointPosition);
    let out_sel = default_roles(req.outputs.as_ref(), Role::EndEffectorPosition);
    let in_idx = select_columns(first, Some(&in_sel), "inputs")?;
    let out_idx = select_columns(first, Some(&out_sel), "outputs")?;
    for (field, idx) in [("inputs", &in_idx), ("outputs", &out_idx)] {
        if let Some((_, &twice)) = idx.iter().enumerate().find(|(k, i)| idx[..*k].contains(i)) {
            return Err(Error::invalid(
                field,
                format!("column '{}' is listed twice", first.columns[twice].name),
            ));
        }
    }
    if let Some(&both) = in_idx.iter().find(|i| out_idx.contains(i)) {
        return Err(Error::invalid(
            "outputs",
            format!(
                "column '{}' is selected as an input and as an output",
                first.columns[both].name
            ),
        ));
    }
    let names: Vec<&str> = in_idx
        .iter()
        .chain(&out_idx)
        .map(|&i| first.columns[i].name.as_str())
        .collect();
    let mut selects = Vec::new();
    for record in &records {
        let select = names
            .iter()
            .enumerate()
            .map(|(k, name)| {
                record
                    .columns
                    .iter()
                    .position(|c| c.name == *name)
                    .ok_or_else(|| {
                        let field = if k < in_idx.len() {
                            "inputs"
                        } else {
                            "outputs"
                        };
                        Error::invalid(
                            field,
                            format!(
                                "data set {} has no column '{name}' (the model's columns come \
                                 from {}: {})",
                                record.id,
                                first.id,
                                names.join(", ")
                            ),
                        )
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        selects.push(select);
    }
    let column = |i: &usize| column_to_proto(&first.columns[*i]);
    Ok(TrainingSets {
        inputs: in_idx.iter().map(column).collect(),
        outputs: out_idx.iter().map(column).collect(),
        selects,
        records,
    })
}
