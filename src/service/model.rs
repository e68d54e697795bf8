//! `mantra.v1.ModelService`: train, query, teach online and manage forward-kinematics GPs.
//!
//! Training reads the selected columns of the stored data sets on the blocking pool, fits the
//! hyperparameters unless they are given, and stores the portable `FittedModel`. Predict
//! answers from the stored version (decoded models are cached by id and version, because
//! rebuilding an exact GP refactors its kernel matrix). A Learn stream owns its model: it
//! loads it once, learns and predicts in memory, and writes it back every `persist_every`
//! samples and when the stream ends; a second stream on the same model is ABORTED.

use super::alignment::{matrix_from_proto, matrix_to_proto, select_columns};
use super::convert::column_to_proto;
use super::dataset::{page_size, page_token, parse_page_token};
use super::model_codec::{
    fitted_to_proto, hyper_from_proto, hyper_to_proto, kind_name, model_from_proto,
};
use super::sources::StoredRows;
use crate::align::{RowSource, Side};
use crate::dataset::Role;
use crate::error::Error;
use crate::gp::{
    self, Dataset, ExactGp, ExactGpParams, GpModel, HyperFitSettings, PredictOptions, Prediction,
    Regressor, SeArdParams, SogpParams, SogpSettings,
};
use crate::ids::{DatasetId, ModelId};
use crate::linalg::Matrix;
use crate::proto;
use crate::store::{DatasetRecord, ModelRecord, Store, now_rfc3339};
use prost::Message;
use std::collections::{HashMap, HashSet};
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

/// Sparse GP budget when the request leaves it unset.
pub const DEFAULT_CAPACITY: u32 = 200;
/// Sparse GP novelty tolerance (relative to σ_f²) when the request leaves it unset.
pub const DEFAULT_TOLERANCE: f64 = 1e-6;
/// Exact GP row limit when the request leaves it unset.
pub const DEFAULT_EXACT_MAX_ROWS: u32 = 5000;
/// The largest exact GP the server builds: its kernel matrix alone is 800 MB at 10 000 rows.
pub const EXACT_MAX_ROWS_LIMIT: u32 = 10_000;
/// Hyperparameter-fit defaults and limit on the rows it uses.
pub const DEFAULT_HYPER_ROWS: u32 = 2000;
pub const MAX_HYPER_ROWS: u32 = 5000;
pub const DEFAULT_RESTARTS: u32 = 3;
pub const MAX_RESTARTS: u32 = 50;
/// A Learn stream persists after this many samples unless told otherwise.
pub const DEFAULT_PERSIST_EVERY: u32 = 1000;
/// `train_nmse` is measured on at most this many training rows, evenly spaced.
pub const TRAIN_NMSE_ROWS: usize = 10_000;
const MAX_NAME_BYTES: usize = 256;
/// The largest sparse GP budget: its whitened posterior and factor are 2·B² f64 (1.6 GB at
/// this size), and an update costs O(B²).
pub const MAX_CAPACITY: u32 = 10_000;
/// Rows predicted per block: bounds the exact GP's cross-kernel matrix (block × training
/// rows) whatever the batch size.
const PREDICT_BLOCK_ROWS: usize = 1024;
/// Budget for decoded models kept for Predict, by their estimated size.
const CACHE_BYTES: usize = 1 << 30;
/// A Learn stream that sends nothing for this long is ended (its model persisted first).
pub const LEARN_IDLE_TIMEOUT: Duration = Duration::from_secs(600);
/// How long a Learn stream waits for its client to take a response before giving up.
const LEARN_SEND_TIMEOUT: Duration = Duration::from_secs(60);
/// Work (in multiply-adds, roughly) above which a Learn message runs on the blocking pool.
const INLINE_WORK: usize = 10_000_000;

/// A decoded model in the Predict cache: its version, estimated bytes and last use.
struct Cached {
    version: u64,
    bytes: usize,
    used: Instant,
    model: Arc<(proto::ModelInfo, GpModel)>,
}

/// The model service.
#[derive(Clone)]
pub struct ModelService {
    store: Store,
    /// Ids with an open Learn stream.
    learning: Arc<Mutex<HashSet<String>>>,
    /// Decoded models by id, with the version they hold.
    cache: Arc<Mutex<HashMap<String, Cached>>>,
    /// Turns true when the server shuts down: open Learn streams persist and end.
    shutdown: tokio::sync::watch::Receiver<bool>,
}

impl ModelService {
    /// `shutdown` turning true ends every open Learn stream after persisting its model.
    pub fn new(store: Store, shutdown: tokio::sync::watch::Receiver<bool>) -> Self {
        ModelService {
            store,
            learning: Arc::default(),
            cache: Arc::default(),
            shutdown,
        }
    }

    /// The stored version of `id`, decoded (from the cache when it holds that version).
    async fn load(&self, id: &ModelId) -> Result<Arc<(proto::ModelInfo, GpModel)>, Error> {
        let stored_version = self.store.model_version(id).await?;
        if let Some(hit) = lock(&self.cache).get_mut(id.as_str())
            && hit.version == stored_version
        {
            hit.used = Instant::now();
            return Ok(hit.model.clone());
        }
        let record = self.store.model(id).await?;
        let version = record.version;
        let decoded = tokio::task::spawn_blocking(move || decode(&record))
            .await
            .map_err(join_error)??;
        let bytes = model_bytes(&decoded.1);
        let decoded = Arc::new(decoded);
        let mut cache = lock(&self.cache);
        cache.remove(id.as_str());
        // Evict the least recently used models until this one fits the budget.
        while !cache.is_empty()
            && cache.values().map(|c| c.bytes).sum::<usize>() + bytes > CACHE_BYTES
        {
            let lru = cache
                .iter()
                .min_by_key(|(_, c)| c.used)
                .map(|(k, _)| k.clone());
            if let Some(k) = lru {
                cache.remove(&k);
            }
        }
        if bytes <= CACHE_BYTES {
            cache.insert(
                id.to_string(),
                Cached {
                    version,
                    bytes,
                    used: Instant::now(),
                    model: decoded.clone(),
                },
            );
        }
        Ok(decoded)
    }

    /// Claims `id` for one Learn stream.
    fn lease(&self, id: &ModelId) -> Result<LearnLease, Error> {
        if !lock(&self.learning).insert(id.to_string()) {
            return Err(Error::Aborted(format!(
                "model {id} is being learned by another stream; one Learn stream per model"
            )));
        }
        Ok(LearnLease {
            set: self.learning.clone(),
            id: id.to_string(),
        })
    }
}

/// Rough memory of a decoded model: the exact GP's factor and rows, or the sparse GP's
/// B × B matrices.
fn model_bytes(model: &GpModel) -> usize {
    let n = basis_vectors(model) as usize;
    let width = model.input_dim() + model.output_dim();
    8 * (n * n * 3 + n * width)
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Releases the model's Learn claim when the stream's task ends, however it ends.
struct LearnLease {
    set: Arc<Mutex<HashSet<String>>>,
    id: String,
}

impl Drop for LearnLease {
    fn drop(&mut self) {
        lock(&self.set).remove(&self.id);
    }
}

fn join_error(e: tokio::task::JoinError) -> Error {
    Error::Internal(format!("the model task failed: {e}"))
}

fn decode_info(bytes: &[u8]) -> Result<proto::ModelInfo, Error> {
    proto::ModelInfo::decode(bytes)
        .map_err(|e| Error::Internal(format!("stored model info does not decode: {e}")))
}

fn decode(record: &ModelRecord) -> Result<(proto::ModelInfo, GpModel), Error> {
    let fitted = proto::FittedModel::decode(&record.model[..])
        .map_err(|e| Error::Internal(format!("stored model does not decode: {e}")))?;
    model_from_proto(&fitted)
}

fn encode(info: &proto::ModelInfo, model: &GpModel) -> (Vec<u8>, Vec<u8>) {
    (
        info.encode_to_vec(),
        fitted_to_proto(info, model).encode_to_vec(),
    )
}

/// The validated settings of a Train request.
struct TrainPlan {
    kind: proto::ModelKind,
    capacity: u32,
    tolerance: f64,
    max_rows: u32,
    hyper: Option<proto::Hyperparameters>,
    hyper_fit: HyperFitSettings,
}

impl TrainPlan {
    fn from_request(req: &proto::TrainModelRequest) -> Result<Self, Error> {
        let kind = match proto::ModelKind::try_from(req.kind) {
            Ok(proto::ModelKind::Unspecified | proto::ModelKind::Sogp) => proto::ModelKind::Sogp,
            Ok(proto::ModelKind::Exact) => proto::ModelKind::Exact,
            Err(_) => {
                return Err(Error::invalid(
                    "kind",
                    format!("unknown model kind {}; choose exact or sogp", req.kind),
                ));
            }
        };
        let sogp_only = |field: &str| {
            Error::invalid(
                field,
                "applies to kind sogp only; the exact GP keeps every row",
            )
        };
        let (capacity, tolerance) = match kind {
            proto::ModelKind::Sogp => {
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
                            "{capacity} is above the maximum of {MAX_CAPACITY} basis vectors \
                             (memory grows with its square)"
                        ),
                    ));
                }
                let tolerance = req.tolerance.unwrap_or(DEFAULT_TOLERANCE);
                if !(tolerance.is_finite() && tolerance >= 0.0) {
                    return Err(Error::invalid(
                        "tolerance",
                        format!("must be finite and >= 0, got {tolerance}"),
                    ));
                }
                (capacity, tolerance)
            }
            _ => {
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
            (proto::ModelKind::Exact, None) => DEFAULT_EXACT_MAX_ROWS,
            (proto::ModelKind::Exact, Some(n)) if (1..=EXACT_MAX_ROWS_LIMIT).contains(&n) => n,
            (proto::ModelKind::Exact, Some(n)) => {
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
        Ok(TrainPlan {
            kind,
            capacity,
            tolerance,
            max_rows,
            hyper: req.hyperparameters.clone(),
            hyper_fit: HyperFitSettings {
                restarts: restarts as usize,
                max_rows: hyper_rows as usize,
                seed: fit.seed,
                ..HyperFitSettings::default()
            },
        })
    }
}

/// The training data sets with the indices of their input and output columns.
struct TrainingSets {
    records: Vec<DatasetRecord>,
    /// Per data set: input column indices, then output column indices.
    selects: Vec<Vec<usize>>,
    inputs: Vec<proto::Column>,
    outputs: Vec<proto::Column>,
}

fn default_roles(sel: Option<&proto::ColumnSelection>, role: Role) -> proto::ColumnSelection {
    match sel {
        Some(s) if !s.roles.is_empty() || !s.names.is_empty() => s.clone(),
        _ => proto::ColumnSelection {
            roles: vec![super::convert::role_to_proto(role) as i32],
            names: Vec::new(),
        },
    }
}

/// Resolves the selections on the first data set, then finds the same column names in the
/// others (the column mapping: transferred data sets carry the target's names).
async fn resolve_training_sets(
    store: &Store,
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
        records.push(store.dataset(&id).await?);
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

/// What the blocking part of Train produces.
struct Trained {
    model: GpModel,
    hyper_fit: Option<proto::HyperFitReport>,
    train_nmse: f64,
    seconds: f64,
}

/// Reads every selected row, fits the hyperparameters if needed and trains the model.
/// `given` holds the request's hyperparameters, already validated for `n_in` inputs.
fn train_blocking(
    plan: &TrainPlan,
    given: Option<SeArdParams>,
    sources: &[StoredRows],
    n_in: usize,
    n_out: usize,
) -> Result<Trained, Error> {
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
    let data =
        Dataset::new(&x, n_in, &y, n_out).map_err(|e| Error::invalid("data", e.to_string()))?;
    let (kernel, hyper_fit) = match given {
        Some(k) => (k, None),
        None => {
            let t = Instant::now();
            let fit = gp::fit_hyperparameters(&plan.hyper_fit, &data)?;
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
        proto::ModelKind::Exact => {
            let params = ExactGpParams {
                max_rows: plan.max_rows as usize,
                ..ExactGpParams::new(kernel)
            };
            GpModel::Exact(params.fit(&data)?)
        }
        _ => {
            let params = SogpParams {
                kernel,
                settings: SogpSettings {
                    novelty_tol: plan.tolerance,
                    ..SogpSettings::with_capacity(plan.capacity as usize)
                },
            };
            GpModel::Sparse(params.fit(&data)?)
        }
    };
    let train_nmse = training_nmse(&model, &x, &y, n_in, n_out)?;
    if !train_nmse.is_finite() {
        // A model that cannot predict its own training rows is a numerical breakdown of the
        // core, not something to store and serve.
        return Err(Error::Internal(format!(
            "the trained {} model predicts non-finite values on its training rows",
            kind_name(plan.kind)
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
fn training_nmse(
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

fn basis_vectors(model: &GpModel) -> u32 {
    match model {
        GpModel::Exact(m) => m.rows() as u32,
        GpModel::Sparse(m) => m.len() as u32,
    }
}

fn kernel_of(model: &GpModel) -> &SeArdParams {
    match model {
        GpModel::Exact(m) => m.kernel(),
        GpModel::Sparse(m) => m.kernel(),
    }
}

/// A client matrix of `width` columns (INVALID_ARGUMENT naming `field` otherwise); a missing
/// matrix is zero rows.
fn rows_of(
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
fn prediction_to_proto(p: &Prediction) -> (proto::Matrix, proto::Matrix, Option<proto::Matrix>) {
    let m = |cols: usize, data: &[f64]| {
        matrix_to_proto(&Matrix {
            rows: p.rows,
            cols,
            data: data.to_vec(),
        })
    };
    (
        m(p.n_out, &p.mean),
        m(p.n_out, &p.variance),
        p.jacobian.as_deref().map(|j| m(p.n_out * p.n_in, j)),
    )
}

/// Predicts in blocks of [`PREDICT_BLOCK_ROWS`] rows, so the exact GP's cross-kernel matrix
/// stays small whatever the batch size; the result is the same as one call.
fn predict_blocks(model: &GpModel, x: &[f64], opts: PredictOptions) -> Result<Prediction, Error> {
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
fn check_answer_size(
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

fn predict_options(jacobian: bool, include_noise: bool) -> PredictOptions {
    PredictOptions {
        jacobian,
        include_noise,
    }
}

/// Learns `rows` samples and returns how many were applied, with the failure if one stopped
/// it: sparse updates one by one (a failure leaves the earlier ones applied); an exact GP
/// appends them all and refactors, or applies none (FAILED_PRECONDITION past its row limit,
/// which it keeps in `info.max_rows`).
fn learn_rows(
    model: &mut GpModel,
    info: &proto::ModelInfo,
    x: &[f64],
    y: &[f64],
) -> (usize, Result<(), Error>) {
    let (n_in, n_out) = (model.input_dim(), model.output_dim());
    match model {
        GpModel::Sparse(m) => {
            for (i, (xr, yr)) in x.chunks_exact(n_in).zip(y.chunks_exact(n_out)).enumerate() {
                if let Err(e) = m.update(xr, yr) {
                    return (i, Err(e.into()));
                }
            }
            (x.len() / n_in, Ok(()))
        }
        GpModel::Exact(m) => match learn_exact(m, info, x, y) {
            Ok(()) => (x.len() / n_in, Ok(())),
            Err(e) => (0, Err(e)),
        },
    }
}

/// Appends rows to an exact GP (standardized with its own statistics) and refactors; the
/// jitter grows tenfold up to five times if the extended kernel matrix is not positive
/// definite with the trained one (near-duplicate samples).
fn learn_exact(
    m: &mut ExactGp,
    info: &proto::ModelInfo,
    x: &[f64],
    y: &[f64],
) -> Result<(), Error> {
    let rows = x.len() / m.input_dim();
    let limit = info.max_rows as usize;
    if m.rows() + rows > limit {
        return Err(Error::FailedPrecondition(format!(
            "exact model {} holds {} rows and its limit is {limit}; {rows} more would exceed it \
             (train a sogp model to learn without bound)",
            info.id,
            m.rows()
        )));
    }
    let mut state = m.to_state();
    let (xs, ys) = m.scalers();
    state.inputs_std.extend(xs.apply(x));
    state.outputs_std.extend(ys.apply(y));
    let floor = 1e-10 * state.kernel.signal_var;
    let mut last = None;
    for _ in 0..6 {
        match ExactGp::from_state(state.clone()) {
            Ok(rebuilt) => {
                *m = rebuilt;
                return Ok(());
            }
            Err(e @ gp::GpError::NotPositiveDefinite { .. }) => {
                last = Some(e);
                state.jitter = (state.jitter * 10.0).max(floor);
            }
            Err(e) => return Err(e.into()),
        }
    }
    Err(last
        .map(Error::from)
        .unwrap_or_else(|| Error::Internal("the exact refit neither succeeded nor failed".into())))
}

/// One Learn stream's model and bookkeeping.
struct LearnSession {
    store: Store,
    id: ModelId,
    info: proto::ModelInfo,
    /// `None` only while a blocking step holds it.
    model: Option<GpModel>,
    persist_every: u64,
    since_persist: u64,
    persisted_version: u64,
}

impl LearnSession {
    async fn step(&mut self, msg: proto::LearnRequest) -> Result<proto::LearnResponse, Error> {
        if !msg.model_id.is_empty() && msg.model_id != self.id.as_str() {
            return Err(Error::invalid(
                "model_id",
                format!(
                    "a Learn stream serves one model: {} after {}",
                    msg.model_id, self.id
                ),
            ));
        }
        let (n_in, n_out) = (self.info.inputs.len(), self.info.outputs.len());
        let x = rows_of(msg.inputs.as_ref(), "inputs", n_in, &self.info.inputs)?;
        let y = rows_of(msg.outputs.as_ref(), "outputs", n_out, &self.info.outputs)?;
        let query = rows_of(msg.query.as_ref(), "query", n_in, &self.info.inputs)?;
        let rows = x.len() / n_in;
        if y.len() / n_out != rows {
            return Err(Error::invalid(
                "outputs",
                format!(
                    "{} rows of outputs for {rows} rows of inputs",
                    y.len() / n_out
                ),
            ));
        }
        let q_rows = query.len() / n_in;
        check_answer_size(q_rows, n_in, n_out, msg.jacobian, "query")?;
        let opts = predict_options(msg.jacobian, msg.include_noise);
        let mut model = self
            .model
            .take()
            .ok_or_else(|| Error::Internal("the Learn stream lost its model".into()))?;
        let info = self.info.clone();
        // An exact refit is O(n³); otherwise each row costs about B² (sparse update or
        // variance) or n² (exact variance).
        let b = basis_vectors(&model) as usize;
        let heavy = matches!(model, GpModel::Exact(_) if rows > 0)
            || (rows + q_rows).saturating_mul(b * b) > INLINE_WORK;
        let work = move |model: &mut GpModel| -> (usize, Result<Option<Prediction>, Error>) {
            let (applied, learned) = learn_rows(model, &info, &x, &y);
            if let Err(e) = learned {
                return (applied, Err(e));
            }
            if query.is_empty() {
                return (applied, Ok(None));
            }
            (applied, predict_blocks(model, &query, opts).map(Some))
        };
        let (model, (applied, result)) = if heavy {
            tokio::task::spawn_blocking(move || {
                let r = work(&mut model);
                (model, r)
            })
            .await
            .map_err(join_error)?
        } else {
            let r = work(&mut model);
            (model, r)
        };
        let bvs = basis_vectors(&model);
        self.model = Some(model);
        // Count what was applied even when a failure ends the stream, so the persisted
        // version always matches the persisted state.
        self.info.version += applied as u64;
        self.info.samples_seen += applied as u64;
        self.info.basis_vectors = bvs;
        self.since_persist += applied as u64;
        let prediction = result?;
        if self.since_persist >= self.persist_every {
            self.persist().await?;
        }
        let (mean, variance, jacobian) = match &prediction {
            Some(p) => {
                let (m, v, j) = prediction_to_proto(p);
                (Some(m), Some(v), j)
            }
            None => (None, None, None),
        };
        Ok(proto::LearnResponse {
            mean,
            variance,
            jacobian,
            version: self.info.version,
            learned: rows as u32,
            basis_vectors: bvs,
            persisted_version: self.persisted_version,
        })
    }

    /// Writes the current version back, if it is newer than the stored one.
    async fn persist(&mut self) -> Result<(), Error> {
        if self.info.version == self.persisted_version {
            return Ok(());
        }
        let Some(model) = self.model.take() else {
            return Ok(());
        };
        self.info.updated_at = now_rfc3339();
        // Forming C and Q for the portable form is O(B³): off the runtime.
        let info = self.info.clone();
        let (model, (info, bytes)) = tokio::task::spawn_blocking(move || {
            let encoded = encode(&info, &model);
            (model, encoded)
        })
        .await
        .map_err(join_error)?;
        self.model = Some(model);
        self.store
            .update_model(
                &self.id,
                self.info.version,
                &info,
                &bytes,
                &self.info.updated_at,
            )
            .await?;
        self.persisted_version = self.info.version;
        self.since_persist = 0;
        Ok(())
    }
}

type LearnStream = Pin<Box<dyn Stream<Item = Result<proto::LearnResponse, Status>> + Send>>;

#[tonic::async_trait]
impl proto::model_service_server::ModelService for ModelService {
    async fn train(
        &self,
        request: Request<proto::TrainModelRequest>,
    ) -> Result<Response<proto::ModelInfo>, Status> {
        let req = request.into_inner();
        let plan = TrainPlan::from_request(&req)?;
        let sets = resolve_training_sets(&self.store, &req).await?;
        let (n_in, n_out) = (sets.inputs.len(), sets.outputs.len());
        let given = plan
            .hyper
            .as_ref()
            .map(|h| hyper_from_proto(h, n_in, "hyperparameters"))
            .transpose()?;
        let total: u64 = sets.records.iter().map(|r| r.rows).sum();
        if total == 0 {
            return Err(Error::invalid("dataset_ids", "the data sets hold no rows").into());
        }
        if plan.kind == proto::ModelKind::Exact && total > u64::from(plan.max_rows) {
            return Err(Error::invalid(
                "max_rows",
                format!(
                    "the exact GP takes at most {} rows and the data sets hold {total}; raise \
                     max_rows (up to {EXACT_MAX_ROWS_LIMIT}, O(n³) time) or train kind sogp",
                    plan.max_rows
                ),
            )
            .into());
        }
        let mut sources = Vec::new();
        for (record, select) in sets.records.iter().zip(&sets.selects) {
            sources
                .push(StoredRows::open(&self.store, record, select.clone(), Side::Source).await?);
        }
        tracing::info!(
            kind = kind_name(plan.kind),
            rows = total,
            "training a model"
        );
        let (plan, trained) = tokio::task::spawn_blocking(move || {
            let trained = train_blocking(&plan, given, &sources, n_in, n_out);
            (plan, trained)
        })
        .await
        .map_err(join_error)?;
        let trained = trained?;
        let id = ModelId::generate();
        let now = now_rfc3339();
        let info = proto::ModelInfo {
            id: id.to_string(),
            name: req.name.clone(),
            kind: plan.kind as i32,
            inputs: sets.inputs,
            outputs: sets.outputs,
            hyperparameters: Some(hyper_to_proto(kernel_of(&trained.model))),
            hyper_fit: trained.hyper_fit,
            capacity: plan.capacity,
            tolerance: plan.tolerance,
            max_rows: plan.max_rows,
            basis_vectors: basis_vectors(&trained.model),
            samples_seen: total,
            training: sets
                .records
                .iter()
                .map(|r| proto::TrainingSource {
                    dataset_id: r.id.to_string(),
                    dataset_sha256: r.sha256.clone(),
                    rows: r.rows,
                })
                .collect(),
            train_nmse: Some(trained.train_nmse),
            version: 0,
            created_at: now.clone(),
            updated_at: now.clone(),
            train_seconds: trained.seconds,
        };
        let (info_bytes, model_bytes) = encode(&info, &trained.model);
        self.store
            .insert_model(&ModelRecord {
                id: id.clone(),
                kind: kind_name(plan.kind).into(),
                version: 0,
                info: info_bytes,
                model: model_bytes,
                created_at: now.clone(),
                updated_at: now,
            })
            .await?;
        tracing::info!(%id, seconds = trained.seconds, nmse = trained.train_nmse, "model trained");
        Ok(Response::new(info))
    }

    async fn predict(
        &self,
        request: Request<proto::PredictRequest>,
    ) -> Result<Response<proto::PredictResponse>, Status> {
        let req = request.into_inner();
        let id = ModelId::parse(&req.model_id, "model_id")?;
        let loaded = self.load(&id).await?;
        let (info, _) = &*loaded;
        let x = rows_of(
            req.inputs.as_ref(),
            "inputs",
            info.inputs.len(),
            &info.inputs,
        )?;
        if x.is_empty() {
            return Err(Error::invalid("inputs", "give at least one row to predict").into());
        }
        let (n_in, n_out) = (info.inputs.len(), info.outputs.len());
        check_answer_size(x.len() / n_in, n_in, n_out, req.jacobian, "inputs")?;
        let version = info.version;
        let opts = predict_options(req.jacobian, req.include_noise);
        let prediction = tokio::task::spawn_blocking(move || predict_blocks(&loaded.1, &x, opts))
            .await
            .map_err(join_error)??;
        let (mean, variance, jacobian) = prediction_to_proto(&prediction);
        Ok(Response::new(proto::PredictResponse {
            mean: Some(mean),
            variance: Some(variance),
            jacobian,
            version,
        }))
    }

    type LearnStream = LearnStream;

    async fn learn(
        &self,
        request: Request<Streaming<proto::LearnRequest>>,
    ) -> Result<Response<Self::LearnStream>, Status> {
        let mut inbound = request.into_inner();
        let first = inbound.message().await?.ok_or_else(|| {
            Error::invalid("model_id", "the stream ended before its first message")
        })?;
        let id = ModelId::parse(&first.model_id, "model_id")?;
        let lease = self.lease(&id)?;
        let record = self.store.model(&id).await?;
        let (info, model) = tokio::task::spawn_blocking(move || decode(&record))
            .await
            .map_err(join_error)??;
        let persist_every = match first.persist_every {
            0 => DEFAULT_PERSIST_EVERY,
            n => n,
        };
        let mut session = LearnSession {
            store: self.store.clone(),
            id,
            persisted_version: info.version,
            info,
            model: Some(model),
            persist_every: u64::from(persist_every),
            since_persist: 0,
        };
        let (tx, rx) = mpsc::channel(16);
        let mut shutdown = self.shutdown.clone();
        tokio::spawn(async move {
            let mut next = Some(first);
            let failure = loop {
                let msg = match next.take() {
                    Some(m) => m,
                    None => {
                        let received = tokio::select! {
                            r = tokio::time::timeout(LEARN_IDLE_TIMEOUT, inbound.message()) => r,
                            _ = shutdown.wait_for(|down| *down) => {
                                break Some(Error::Aborted(
                                    "the server is shutting down; the model was persisted, \
                                     reconnect to continue".into(),
                                ));
                            }
                        };
                        match received {
                            Ok(Ok(Some(m))) => m,
                            Ok(Ok(None)) => break None,
                            // The client went away or broke the stream: keep what was learned.
                            Ok(Err(status)) => {
                                tracing::debug!(%status, "Learn stream ended by the client");
                                break None;
                            }
                            Err(_) => {
                                break Some(Error::Aborted(format!(
                                    "no message for {} s; the Learn stream was closed and its \
                                     model persisted",
                                    LEARN_IDLE_TIMEOUT.as_secs()
                                )));
                            }
                        }
                    }
                };
                match session.step(msg).await {
                    Ok(response) => {
                        // A client that stops reading must not hold the model forever.
                        if tx
                            .send_timeout(Ok(response), LEARN_SEND_TIMEOUT)
                            .await
                            .is_err()
                        {
                            break None;
                        }
                    }
                    Err(e) => break Some(e),
                }
            };
            let persisted = session.persist().await;
            // Free the model before the last message, so a client that reconnects at once
            // is not refused.
            drop(lease);
            let outcome = match (failure, persisted) {
                (Some(e), _) | (None, Err(e)) => Err(Status::from(e)),
                (None, Ok(())) => Ok(()),
            };
            if let Err(status) = outcome {
                let _ = tx.send_timeout(Err(status), LEARN_SEND_TIMEOUT).await;
            }
            tracing::info!(id = %session.id, version = session.info.version, "Learn stream ended");
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn get(
        &self,
        request: Request<proto::GetModelRequest>,
    ) -> Result<Response<proto::ModelInfo>, Status> {
        let id = ModelId::parse(&request.get_ref().id, "id")?;
        Ok(Response::new(decode_info(
            &self.store.model_info(&id).await?,
        )?))
    }

    async fn list(
        &self,
        request: Request<proto::ListModelsRequest>,
    ) -> Result<Response<proto::ListModelsResponse>, Status> {
        let req = request.into_inner();
        let size = page_size(req.page_size)?;
        let after = parse_page_token(&req.page_token)?;
        let (infos, last) = self.store.list_model_infos(after, size).await?;
        let models = infos
            .iter()
            .map(|b| decode_info(b))
            .collect::<Result<_, _>>()?;
        Ok(Response::new(proto::ListModelsResponse {
            models,
            next_page_token: last.map(page_token).unwrap_or_default(),
        }))
    }

    async fn delete(
        &self,
        request: Request<proto::DeleteModelRequest>,
    ) -> Result<Response<proto::DeleteModelResponse>, Status> {
        let id = ModelId::parse(&request.get_ref().id, "id")?;
        if lock(&self.learning).contains(id.as_str()) {
            return Err(Error::FailedPrecondition(format!(
                "model {id} has an open Learn stream; end it before deleting the model"
            ))
            .into());
        }
        self.store.delete_model(&id).await?;
        lock(&self.cache).remove(id.as_str());
        Ok(Response::new(proto::DeleteModelResponse {}))
    }

    async fn export(
        &self,
        request: Request<proto::ExportModelRequest>,
    ) -> Result<Response<proto::ExportModelResponse>, Status> {
        let id = ModelId::parse(&request.get_ref().id, "id")?;
        let record = self.store.model(&id).await?;
        Ok(Response::new(proto::ExportModelResponse {
            data: record.model,
        }))
    }
}
