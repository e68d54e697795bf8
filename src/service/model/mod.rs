//! `mantra.v1.ModelService`: train, query, teach online and manage forward-kinematics GPs.
//!
//! Training reads the selected columns of the stored data sets on the blocking pool, fits the
//! hyperparameters unless they are given, and stores the portable `FittedModel`. Predict
//! answers from the stored version (decoded models are cached by id and version, because
//! rebuilding an exact GP refactors its kernel matrix). A Learn stream owns its model: it
//! loads it once, learns and predicts in memory, and writes it back every `persist_every`
//! samples and when the stream ends; a second stream on the same model is ABORTED.
//!
//! The handlers live here; the request planning, training, prediction, the Learn loop and the
//! decoded-model cache have a module each.

mod cache;
mod learn;
mod plan;
mod predict;
mod train;

use super::compute;
use super::convert::page_size;
use super::model_codec::{
    self, fitted_to_proto, hyper_from_proto, hyper_to_proto, model_from_proto,
};
use super::sources::StoredRows;
use crate::align::Side;
use crate::auth::caller_of;
use crate::error::Error;
use crate::gp::{GpModel, ModelKind, PredictOptions, Prediction};
use crate::ids::ModelId;
use crate::names::Named;
use crate::proto;
use crate::store::{ModelRecord, Store, now_rfc3339};
use crate::tenant::{Caller, Tenant};
use crate::work::Work;
pub(crate) use cache::Decoded;
use cache::ModelCache;
use learn::{LearnLease, LearnSession};
use plan::{TrainPlan, resolve_training_sets};
use predict::{check_answer_size, predict_blocks, predict_options, prediction_to_proto, rows_of};
use prost::Message;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tonic::{Request, Response, Status, Streaming};
use train::{basis_vectors, kernel_of, train_blocking};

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
pub(crate) const MAX_NAME_BYTES: usize = 256;
/// The largest sparse GP budget. A stored sparse model is one `FittedModel` message, which
/// `Export` returns whole under the gRPC limit ([`crate::transport::MAX_MESSAGE_BYTES`], 64 MiB),
/// and it holds four B × B matrices (C, Q, the Cholesky factor and Σ̃): 32·B² bytes, 44 MiB at
/// 1200, leaving about 20 MiB for the B × (inputs + 2·outputs) rows and the metadata. A larger
/// model could be trained but never exported. (The bound with the widths is checked per request,
/// [`model_codec::sparse_encoded_bytes`]; a unit test encodes a model at this capacity.)
pub const MAX_CAPACITY: u32 = 1200;
/// Sgpr: the inducing inputs when the request sets none.
pub const DEFAULT_INDUCING: u32 = 500;
/// Sgpr: the L-BFGS iterations on every row when the request sets none, and the most (the
/// sample stage before them is the core's default, [`crate::gp::SgprSettings`]).
pub const DEFAULT_SGPR_ITERATIONS: u32 = 40;
pub const MAX_SGPR_ITERATIONS: u32 = 1000;
const _: () = assert!(
    model_codec::sparse_encoded_bytes(MAX_CAPACITY as usize, 0, 0)
        < crate::transport::MAX_MESSAGE_BYTES - (16 << 20)
);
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

/// A validated Train request with its resolved data sets ([`ModelService::prepare_train`]).
pub(crate) struct PreparedTrain {
    tenant: Tenant,
    req: proto::TrainModelRequest,
    plan: TrainPlan,
    sets: plan::TrainingSets,
    given: Option<crate::gp::SeArdParams>,
    total: u64,
}

/// The model service.
#[derive(Clone)]
pub struct ModelService {
    store: Store,
    /// Decoded models by id, with the version they hold.
    cache: ModelCache,
    /// Turns true when the server shuts down: open Learn streams persist and end.
    shutdown: tokio::sync::watch::Receiver<bool>,
}

impl ModelService {
    /// `shutdown` turning true ends every open Learn stream after persisting its model.
    pub fn new(store: Store, shutdown: tokio::sync::watch::Receiver<bool>) -> Self {
        ModelService {
            store,
            cache: ModelCache::default(),
            shutdown,
        }
    }

    /// The stored version of `id`, decoded (from the cache when it holds that version).
    /// The tenant check is the version lookup, before the cache (which is keyed by id).
    pub(crate) async fn load(&self, tenant: &Tenant, id: &ModelId) -> Result<Decoded, Error> {
        let stored_version = self.store.model_version(tenant, id).await?;
        self.load_at(tenant, id, stored_version).await
    }

    /// [`Self::load`] when the stored version was just read by a query that checked the
    /// tenant (the inference protocol's name lookup reads it with the id).
    pub(crate) async fn load_at(
        &self,
        tenant: &Tenant,
        id: &ModelId,
        stored_version: u64,
    ) -> Result<Decoded, Error> {
        if let Some(hit) = self.cache.get(id.as_str(), stored_version) {
            return Ok(hit);
        }
        let record = self.store.model(tenant, id).await?;
        let version = record.version;
        let decoded = compute::try_run("model decode", move || decode(&record)).await?;
        let decoded = Arc::new(decoded);
        self.cache.insert(id.as_str(), version, decoded.clone());
        Ok(decoded)
    }

    /// Predicts the rows `x` (row-major, the model's input width) with a loaded model, in
    /// blocks on the compute pool; INVALID_ARGUMENT naming `field` when the answer would not
    /// fit in one message. Predict and the Open Inference Protocol's ModelInfer share it.
    pub(crate) async fn predict_loaded(
        &self,
        loaded: Decoded,
        x: Vec<f64>,
        opts: PredictOptions,
        field: &str,
    ) -> Result<Prediction, Error> {
        let (n_in, n_out) = (loaded.0.inputs.len(), loaded.0.outputs.len());
        check_answer_size(x.len() / n_in.max(1), n_in, n_out, opts.jacobian, field)?;
        compute::try_run("predict", move || predict_blocks(&loaded.1, &x, opts)).await
    }

    /// Validates a Train request and resolves its data sets and columns (no training yet).
    pub(crate) async fn prepare_train(
        &self,
        caller: &Caller,
        req: proto::TrainModelRequest,
    ) -> Result<PreparedTrain, Error> {
        let plan = TrainPlan::from_request(&req)?;
        let sets = resolve_training_sets(&self.store, &caller.tenant, &req).await?;
        let (n_in, n_out) = (sets.inputs.len(), sets.outputs.len());
        plan.check_encoded_size(n_in, n_out)?;
        let given = plan
            .hyper
            .as_ref()
            .map(|h| hyper_from_proto(h, n_in, "hyperparameters"))
            .transpose()?;
        let total: u64 = sets.records.iter().map(|r| r.rows).sum();
        if total == 0 {
            return Err(Error::invalid("dataset_ids", "the data sets hold no rows"));
        }
        if let (Some(folds), Some(first)) = (plan.guard_folds, sets.records.first()) {
            // The residual filter never drops the first data set's rows, so its stored count
            // is what the guard's blocks divide.
            if first.rows < 2 * folds as u64 {
                return Err(Error::invalid(
                    "transfer_guard.folds",
                    format!(
                        "the first data set has {} rows; {folds} held-out blocks need at least {}",
                        first.rows,
                        2 * folds
                    ),
                ));
            }
        }
        if plan.kind == ModelKind::Exact && total > u64::from(plan.max_rows) {
            return Err(Error::invalid(
                "max_rows",
                format!(
                    "the exact GP takes at most {} rows and the data sets hold {total}; raise \
                     max_rows (up to {EXACT_MAX_ROWS_LIMIT}, O(n³) time) or train kind sogp",
                    plan.max_rows
                ),
            ));
        }
        Ok(PreparedTrain {
            tenant: caller.tenant.clone(),
            req,
            plan,
            sets,
            given,
            total,
        })
    }

    /// Trains a prepared request on the compute pool, reporting to `work`, and stores the
    /// model.
    pub(crate) async fn run_train(
        &self,
        prepared: PreparedTrain,
        work: Work,
    ) -> Result<proto::ModelInfo, Error> {
        let PreparedTrain {
            tenant,
            req,
            plan,
            sets,
            given,
            total,
        } = prepared;
        let mut sources = Vec::new();
        for (record, select) in sets.records.iter().zip(&sets.selects) {
            sources
                .push(StoredRows::open(&self.store, record, select.clone(), Side::Source).await?);
        }
        tracing::info!(kind = plan.kind.name(), rows = total, "training a model");
        let columns = (sets.inputs.clone(), sets.outputs.clone());
        let (plan, trained) = compute::run("train", move || {
            let trained = train_blocking(&plan, given, &sources, &columns.0, &columns.1, &work);
            (plan, trained)
        })
        .await?;
        let trained = trained?;
        let id = ModelId::generate();
        let now = now_rfc3339();
        let info = proto::ModelInfo {
            id: id.to_string(),
            name: req.name.clone(),
            kind: proto::ModelKind::from(plan.kind) as i32,
            inputs: sets.inputs,
            outputs: sets.outputs,
            hyperparameters: Some(hyper_to_proto(kernel_of(&trained.model))),
            hyper_fit: trained.hyper_fit,
            capacity: plan.capacity,
            tolerance: plan.tolerance,
            max_rows: plan.max_rows,
            basis_vectors: basis_vectors(&trained.model),
            samples_seen: trained.sources.iter().map(|s| s.kept).sum(),
            training: sets
                .records
                .iter()
                .zip(&trained.sources)
                .map(|(r, s)| proto::TrainingSource {
                    dataset_id: r.id.to_string(),
                    dataset_sha256: r.sha256.clone(),
                    rows: s.rows,
                    noise_variance: s.noise_var,
                    noise_mode: s.mode as i32,
                    rows_kept: s.kept,
                    rows_filtered: s.filtered,
                    rows_guarded: s.guarded,
                    hyper_fit_rows: s.hyper_fit_rows,
                    train_nmse: s.train_nmse,
                })
                .collect(),
            filter_sigma: plan.filter_sigma,
            transfer_guard: trained.guard,
            train_nmse: Some(trained.train_nmse),
            version: 0,
            created_at: now.clone(),
            updated_at: now.clone(),
            train_seconds: trained.seconds,
        };
        // Forming a sparse GP's C and Q for the portable form is O(B³): on the compute pool.
        let (info, info_bytes, model_bytes) = compute::run("model encode", move || {
            let (info_bytes, model_bytes) = encode(&info, &trained.model);
            (info, info_bytes, model_bytes)
        })
        .await?;
        self.store
            .insert_model(
                &tenant,
                &ModelRecord {
                    id: id.clone(),
                    kind: plan.kind.name().into(),
                    name: info.name.clone(),
                    version: 0,
                    info: info_bytes,
                    model: model_bytes,
                    created_at: now.clone(),
                    updated_at: now,
                },
            )
            .await?;
        tracing::info!(%id, seconds = info.train_seconds, nmse = ?info.train_nmse, "model trained");
        Ok(info)
    }
}

/// Fills the name column of models stored before it existed (migration 0010), from their
/// infos, in batches; returns how many were filled. Idempotent, so replicas that start
/// together may both run it. A model whose info does not decode gets an empty name (it can
/// still be called by its id) and a warning.
pub(crate) async fn backfill_model_names(store: &Store) -> Result<u64, Error> {
    backfill_names(store, None).await
}

/// [`backfill_model_names`] for one tenant's models only (a name that found nothing may be
/// the name of a model another replica, still on an older binary, stored without it).
pub(crate) async fn backfill_model_names_of(store: &Store, tenant: &Tenant) -> Result<u64, Error> {
    backfill_names(store, Some(tenant)).await
}

async fn backfill_names(store: &Store, tenant: Option<&Tenant>) -> Result<u64, Error> {
    let mut filled = 0;
    loop {
        let batch = store.models_without_name(tenant, 500).await?;
        if batch.is_empty() {
            return Ok(filled);
        }
        for (id, info) in batch {
            let name = match decode_info(&info) {
                Ok(info) => info.name,
                Err(e) => {
                    tracing::warn!(%id, error = %e, "model info does not decode; its name is left empty");
                    String::new()
                }
            };
            store.set_model_name(&id, &name).await?;
            filled += 1;
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

pub(crate) fn decode_info(bytes: &[u8]) -> Result<proto::ModelInfo, Error> {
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

#[tonic::async_trait]
impl proto::model_service_server::ModelService for ModelService {
    async fn train(
        &self,
        request: Request<proto::TrainModelRequest>,
    ) -> Result<Response<proto::ModelInfo>, Status> {
        let caller = caller_of(&request)?;
        let prepared = self.prepare_train(&caller, request.into_inner()).await?;
        Ok(Response::new(self.run_train(prepared, Work::none()).await?))
    }

    async fn predict(
        &self,
        request: Request<proto::PredictRequest>,
    ) -> Result<Response<proto::PredictResponse>, Status> {
        let caller = caller_of(&request)?;
        let req = request.into_inner();
        let id = ModelId::parse(&req.model_id, "model_id")?;
        let loaded = self.load(&caller.tenant, &id).await?;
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
        let version = info.version;
        let prediction = self
            .predict_loaded(
                loaded,
                x,
                predict_options(req.jacobian, req.include_noise),
                "inputs",
            )
            .await?;
        let (mean, variance, jacobian) = prediction_to_proto(&prediction);
        Ok(Response::new(proto::PredictResponse {
            mean: Some(mean),
            variance: Some(variance),
            jacobian,
            version,
        }))
    }

    type LearnStream = learn::LearnStream;

    async fn learn(
        &self,
        request: Request<Streaming<proto::LearnRequest>>,
    ) -> Result<Response<Self::LearnStream>, Status> {
        let caller = caller_of(&request)?;
        let mut inbound = request.into_inner();
        let first = inbound.message().await?.ok_or_else(|| {
            Error::invalid("model_id", "the stream ended before its first message")
        })?;
        let id = ModelId::parse(&first.model_id, "model_id")?;
        // The tenant check comes first, so another tenant's id is NOT_FOUND, never ABORTED;
        // the state is read after the lease is held, so it is the latest.
        self.store.model_version(&caller.tenant, &id).await?;
        let lease = LearnLease::acquire(&self.store, &id).await?;
        let record = self.store.model(&caller.tenant, &id).await?;
        let (info, mut model) = compute::try_run("model decode", move || decode(&record)).await?;
        if let GpModel::Sparse(m) = &mut model {
            m.set_refresh_deferred(true);
        }
        let persist_every = match first.persist_every {
            0 => DEFAULT_PERSIST_EVERY,
            n => n,
        };
        let session = LearnSession {
            store: self.store.clone(),
            tenant: caller.tenant.clone(),
            id,
            persisted_version: info.version,
            info,
            model: Some(model),
            persist_every: u64::from(persist_every),
            since_persist: 0,
            lease_owner: lease.owner().to_owned(),
        };
        let stream = learn::serve(session, first, inbound, lease, self.shutdown.clone());
        Ok(Response::new(stream))
    }

    async fn get(
        &self,
        request: Request<proto::GetModelRequest>,
    ) -> Result<Response<proto::ModelInfo>, Status> {
        let caller = caller_of(&request)?;
        let id = ModelId::parse(&request.get_ref().id, "id")?;
        Ok(Response::new(decode_info(
            &self.store.model_info(&caller.tenant, &id).await?,
        )?))
    }

    async fn list(
        &self,
        request: Request<proto::ListModelsRequest>,
    ) -> Result<Response<proto::ListModelsResponse>, Status> {
        let caller = caller_of(&request)?;
        let req = request.into_inner();
        let size = page_size(req.page_size)?;
        let after = self
            .store
            .parse_page_token(&caller.tenant, "models", &req.page_token)?;
        let (infos, last) = self
            .store
            .list_model_infos(&caller.tenant, after, size)
            .await?;
        let models = infos
            .iter()
            .map(|b| decode_info(b))
            .collect::<Result<_, _>>()?;
        Ok(Response::new(proto::ListModelsResponse {
            models,
            next_page_token: last
                .map(|seq| self.store.page_token(&caller.tenant, "models", seq))
                .unwrap_or_default(),
        }))
    }

    async fn delete(
        &self,
        request: Request<proto::DeleteModelRequest>,
    ) -> Result<Response<proto::DeleteModelResponse>, Status> {
        let caller = caller_of(&request)?;
        let id = ModelId::parse(&request.get_ref().id, "id")?;
        // Another tenant's id is NOT_FOUND before anything else is said about it.
        self.store.model_version(&caller.tenant, &id).await?;
        if self
            .store
            .learn_lease_held(id.as_str(), self.store.now_ms())
            .await?
        {
            return Err(Error::FailedPrecondition(format!(
                "model {id} has an open Learn stream (on this server or another one); end it \
                 before deleting the model"
            ))
            .into());
        }
        self.store.delete_model(&caller.tenant, &id).await?;
        self.cache.remove(id.as_str());
        Ok(Response::new(proto::DeleteModelResponse {}))
    }

    async fn export(
        &self,
        request: Request<proto::ExportModelRequest>,
    ) -> Result<Response<proto::ExportModelResponse>, Status> {
        let caller = caller_of(&request)?;
        let id = ModelId::parse(&request.get_ref().id, "id")?;
        let record = self.store.model(&caller.tenant, &id).await?;
        Ok(Response::new(proto::ExportModelResponse {
            data: record.model,
        }))
    }
}
