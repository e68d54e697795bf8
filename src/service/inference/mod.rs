//! `inference.GRPCInferenceService`: the Open Inference Protocol (KServe v2), so that stock
//! inference clients and gateways (tritonclient, the KServe clients) can list, describe and
//! call trained GPs and fitted alignments.
//!
//! It is served on the same port, behind the same tokens, tenants, limits and metrics as the
//! `mantra.v1` services: a tenant is the model repository, and every call sees only its own
//! models. `ServerLive` and `ServerReady` are open, like gRPC health, so probes need no token,
//! and never refused for load.
//! GP inference is `ModelService.Predict` (the same decoded-model cache and blockwise
//! prediction); alignment inference is `AlignmentService.Transform` on the given rows. What a
//! model is here — names, versions and tensors — is in [`served`]; the tensor forms in
//! [`tensor`].

pub mod rest;
mod served;
mod tensor;

use super::alignment_codec::model_from_proto;
use super::compute;
use super::model::{backfill_model_names, decode_info};
use crate::auth::caller_of;
use crate::error::Error;
use crate::gp::PredictOptions;
use crate::names::Named;
use crate::proto;
use crate::proto::inference as oip;
use crate::service::ModelService;
use crate::store::Store;
use crate::tenant::Tenant;
use prost::Message;
use served::{
    ALIGNMENT_SOURCE, ALIGNMENT_TARGET, ALIGNMENT_VERSION, GP_INPUT, GP_OUTPUTS, Served,
    check_version, parameters, resolve, tensor,
};
use std::collections::HashMap;
use tensor::{Outputs, bool_parameter, read_input, requested_outputs};
use tonic::{Request, Response, Status};

/// What `ServerMetadata` reports as the server's name.
pub const SERVER_NAME: &str = "mantra";
/// The protocol extensions served.
pub const EXTENSIONS: &[&str] = &["model_repository"];

/// The inference service.
#[derive(Clone)]
pub struct InferenceService {
    store: Store,
    models: ModelService,
    /// Turns true when the server shuts down (ServerReady turns false).
    shutdown: tokio::sync::watch::Receiver<bool>,
}

impl InferenceService {
    /// Serves `models` (sharing its decoded-model cache) from `store`.
    pub fn new(
        store: Store,
        models: ModelService,
        shutdown: tokio::sync::watch::Receiver<bool>,
    ) -> Self {
        InferenceService {
            store,
            models,
            shutdown,
        }
    }

    /// Makes every stored model callable by name: fills the name column of models stored
    /// before it existed. Run once at start.
    pub async fn prepare(store: &Store) -> Result<(), Error> {
        let filled = backfill_model_names(store).await?;
        if filled > 0 {
            tracing::info!(filled, "model names indexed for the inference protocol");
        }
        Ok(())
    }

    /// Whether the server serves inference now (false once it shuts down).
    fn is_ready(&self) -> bool {
        !*self.shutdown.borrow()
    }

    fn server_metadata_response() -> oip::ServerMetadataResponse {
        oip::ServerMetadataResponse {
            name: SERVER_NAME.into(),
            version: env!("CARGO_PKG_VERSION").into(),
            extensions: EXTENSIONS.iter().map(|e| (*e).to_owned()).collect(),
        }
    }

    /// Whether a model can be called now: it resolves, at the requested version, and the
    /// server is not shutting down. As Triton answers, a model that does not exist (or not at
    /// that version, or not for this tenant) is not ready rather than an error, so a probe
    /// can poll for a model to appear; a malformed or ambiguous name is still refused.
    async fn model_is_ready(
        &self,
        tenant: &Tenant,
        req: oip::ModelReadyRequest,
    ) -> Result<bool, Error> {
        let found = async {
            let served = resolve(&self.store, tenant, &req.name, "name").await?;
            self.version_of(tenant, &served, &req.name, &req.version, "version")
                .await
        };
        match found.await {
            Ok(_) => Ok(self.is_ready()),
            Err(Error::NotFound { .. }) => Ok(false),
            Err(e) => Err(e),
        }
    }

    async fn gp_info(
        &self,
        tenant: &Tenant,
        id: &crate::ids::ModelId,
    ) -> Result<proto::ModelInfo, Error> {
        decode_info(&self.store.model_info(tenant, id).await?)
    }

    async fn alignment(
        &self,
        tenant: &Tenant,
        id: &crate::ids::AlignmentId,
    ) -> Result<(crate::store::AlignmentRecord, proto::FittedAlignment), Error> {
        let record = self.store.alignment(tenant, id).await?;
        let fitted = proto::FittedAlignment::decode(&record.model[..])
            .map_err(|e| Error::Internal(format!("stored alignment does not decode: {e}")))?;
        Ok((record, fitted))
    }

    /// The served version of a resolved model, checked against the requested one.
    async fn version_of(
        &self,
        tenant: &Tenant,
        served: &Served,
        name: &str,
        requested: &str,
        field: &str,
    ) -> Result<u64, Error> {
        let current = match served {
            Served::Gp(_, Some(version)) => *version,
            Served::Gp(id, None) => self.store.model_version(tenant, id).await?,
            Served::Alignment(id) => {
                // Existence and tenant: the record (an alignment never changes).
                self.store.alignment(tenant, id).await?;
                ALIGNMENT_VERSION
            }
        };
        check_version(requested, current, name, field)?;
        Ok(current)
    }

    async fn metadata(
        &self,
        tenant: &Tenant,
        req: oip::ModelMetadataRequest,
    ) -> Result<oip::ModelMetadataResponse, Error> {
        let served = resolve(&self.store, tenant, &req.name, "name").await?;
        match served {
            Served::Gp(id, _) => {
                let info = self.gp_info(tenant, &id).await?;
                check_version(&req.version, info.version, &req.name, "version")?;
                let (d, p) = (info.inputs.len() as i64, info.outputs.len() as i64);
                let inputs: Vec<String> = info.inputs.iter().map(|c| c.name.clone()).collect();
                let outputs: Vec<String> = info.outputs.iter().map(|c| c.name.clone()).collect();
                let kind = match crate::wire::model_kind_from_proto(info.kind) {
                    Ok(Some(kind)) => kind.name().to_owned(),
                    _ => "unknown".to_owned(),
                };
                Ok(oip::ModelMetadataResponse {
                    name: req.name,
                    versions: vec![info.version.to_string()],
                    platform: format!("mantra_gp_{kind}"),
                    inputs: vec![tensor(GP_INPUT, &[-1, d], &inputs)],
                    outputs: vec![
                        tensor(GP_OUTPUTS[0], &[-1, p], &outputs),
                        tensor(GP_OUTPUTS[1], &[-1, p], &outputs),
                        tensor(GP_OUTPUTS[2], &[-1, p, d], &outputs),
                    ],
                    parameters: parameters(&[
                        ("id", info.id.clone()),
                        ("model_name", info.name.clone()),
                        ("kind", kind),
                        ("jacobian_layout", "[row, output, input]".into()),
                    ]),
                })
            }
            Served::Alignment(id) => {
                let (record, fitted) = self.alignment(tenant, &id).await?;
                check_version(&req.version, ALIGNMENT_VERSION, &req.name, "version")?;
                let columns = |side: Option<&proto::AlignmentSide>| -> Vec<String> {
                    side.map(|s| s.columns.iter().map(|c| c.name.clone()).collect())
                        .unwrap_or_default()
                };
                let (source, target) = (
                    columns(fitted.source.as_ref()),
                    columns(fitted.target.as_ref()),
                );
                Ok(oip::ModelMetadataResponse {
                    name: req.name,
                    versions: vec![ALIGNMENT_VERSION.to_string()],
                    platform: format!("mantra_alignment_{}", record.method.replace('-', "_")),
                    inputs: vec![tensor(
                        ALIGNMENT_SOURCE,
                        &[-1, source.len() as i64],
                        &source,
                    )],
                    outputs: vec![tensor(
                        ALIGNMENT_TARGET,
                        &[-1, target.len() as i64],
                        &target,
                    )],
                    parameters: parameters(&[
                        ("id", record.id.to_string()),
                        ("method", record.method.clone()),
                        ("latent_dim", record.latent_dim.to_string()),
                        ("source_dataset_id", record.source_id.clone()),
                        ("target_dataset_id", record.target_id.clone()),
                        (
                            "inverse",
                            "request parameter inverse=true: input 'target', output 'source'"
                                .into(),
                        ),
                    ]),
                })
            }
        }
    }

    async fn infer(
        &self,
        tenant: &Tenant,
        req: oip::ModelInferRequest,
    ) -> Result<oip::ModelInferResponse, Error> {
        let served = resolve(&self.store, tenant, &req.model_name, "model_name").await?;
        match served {
            Served::Gp(id, version) => self.infer_gp(tenant, &id, version, req).await,
            Served::Alignment(id) => self.infer_alignment(tenant, &id, req).await,
        }
    }

    async fn infer_gp(
        &self,
        tenant: &Tenant,
        id: &crate::ids::ModelId,
        version: Option<u64>,
        req: oip::ModelInferRequest,
    ) -> Result<oip::ModelInferResponse, Error> {
        let loaded = match version {
            Some(v) => self.models.load_at(tenant, id, v).await?,
            None => self.models.load(tenant, id).await?,
        };
        let info = &loaded.0;
        check_version(
            &req.model_version,
            info.version,
            &req.model_name,
            "model_version",
        )?;
        let (d, p) = (info.inputs.len(), info.outputs.len());
        let input = read_input(&req, GP_INPUT, d)?;
        let wanted = requested_outputs(&req, &GP_OUTPUTS)?;
        let opts = PredictOptions {
            jacobian: wanted.contains(&"jacobian"),
            include_noise: bool_parameter(&req.parameters, "include_noise")?,
        };
        let version = info.version;
        let outputs: Vec<String> = info.outputs.iter().map(|c| c.name.clone()).collect();
        let rows = input.rows;
        let prediction = self
            .models
            .predict_loaded(loaded, input.data, opts, &format!("inputs[{GP_INPUT}]"))
            .await?;
        let mut out = Outputs::new(input.raw);
        for name in wanted {
            match name {
                "mean" => out.push(name, &[rows, p], &prediction.mean, &outputs),
                "variance" => out.push(name, &[rows, p], &prediction.variance, &outputs),
                _ => out.push(
                    name,
                    &[rows, p, d],
                    prediction.jacobian.as_deref().unwrap_or_default(),
                    &outputs,
                ),
            }
        }
        Ok(response(req, version, out))
    }

    async fn infer_alignment(
        &self,
        tenant: &Tenant,
        id: &crate::ids::AlignmentId,
        req: oip::ModelInferRequest,
    ) -> Result<oip::ModelInferResponse, Error> {
        let (_, fitted) = self.alignment(tenant, id).await?;
        check_version(
            &req.model_version,
            ALIGNMENT_VERSION,
            &req.model_name,
            "model_version",
        )?;
        let inverse = bool_parameter(&req.parameters, "inverse")?;
        let (from, to, in_name, out_name) = if inverse {
            (
                &fitted.target,
                &fitted.source,
                ALIGNMENT_TARGET,
                ALIGNMENT_SOURCE,
            )
        } else {
            (
                &fitted.source,
                &fitted.target,
                ALIGNMENT_SOURCE,
                ALIGNMENT_TARGET,
            )
        };
        let (from, to) = match (from, to) {
            (Some(f), Some(t)) => (f, t),
            _ => return Err(Error::Internal("stored alignment lacks a side".into())),
        };
        let input = read_input(&req, in_name, from.columns.len())?;
        requested_outputs(&req, &[out_name])?;
        let out_columns: Vec<String> = to.columns.iter().map(|c| c.name.clone()).collect();
        let width = out_columns.len();
        let max_rows = (crate::transport::MAX_MESSAGE_BYTES - (64 << 10)) / (8 * width.max(1));
        if input.rows > max_rows {
            return Err(Error::invalid(
                format!("inputs[{in_name}]"),
                format!(
                    "{} rows would need an answer above the {} MiB message limit; send at most \
                     {max_rows} rows per request",
                    input.rows,
                    crate::transport::MAX_MESSAGE_BYTES >> 20
                ),
            ));
        }
        let rows = input.rows;
        let data = input.data;
        let mapped = compute::try_run("transform", move || {
            let model = model_from_proto(&fitted)?;
            let transformer = model.transformer();
            let out = if inverse {
                transformer.inverse_chunk(&data)
            } else {
                transformer.transfer_chunk(&data)
            };
            out.map_err(Error::from)
        })
        .await?;
        let mut out = Outputs::new(input.raw);
        out.push(out_name, &[rows, width], &mapped, &out_columns);
        Ok(response(req, ALIGNMENT_VERSION, out))
    }

    async fn repository_index(
        &self,
        tenant: &Tenant,
        req: oip::RepositoryIndexRequest,
    ) -> Result<oip::RepositoryIndexResponse, Error> {
        if !req.repository_name.is_empty() && req.repository_name != tenant.as_str() {
            return Err(Error::not_found("repository", req.repository_name));
        }
        let models = self.store.model_index(tenant).await?;
        let mut name_counts: HashMap<&str, usize> = HashMap::new();
        for m in &models {
            *name_counts.entry(m.name.as_str()).or_default() += 1;
        }
        // A model is listed under its name when that name calls it (unique, and not an id).
        let listed_name = |m: &crate::store::ModelIndexEntry| {
            let callable = !m.name.is_empty()
                && name_counts.get(m.name.as_str()) == Some(&1)
                && crate::ids::ModelId::parse(&m.name, "name").is_err()
                && crate::ids::AlignmentId::parse(&m.name, "name").is_err();
            if callable {
                m.name.clone()
            } else {
                m.id.to_string()
            }
        };
        let ready = |name: String, version: u64| oip::repository_index_response::ModelIndex {
            name,
            version: version.to_string(),
            state: "READY".into(),
            reason: String::new(),
        };
        let mut index: Vec<_> = models
            .iter()
            .map(|m| ready(listed_name(m), m.version))
            .collect();
        for (id, _) in self.store.alignment_index(tenant).await? {
            index.push(ready(id.to_string(), ALIGNMENT_VERSION));
        }
        Ok(oip::RepositoryIndexResponse { models: index })
    }
}

fn response(req: oip::ModelInferRequest, version: u64, out: Outputs) -> oip::ModelInferResponse {
    oip::ModelInferResponse {
        model_name: req.model_name,
        model_version: version.to_string(),
        id: req.id,
        parameters: HashMap::new(),
        outputs: out.tensors,
        raw_output_contents: out.raw_contents,
    }
}

#[tonic::async_trait]
impl oip::grpc_inference_service_server::GrpcInferenceService for InferenceService {
    async fn server_live(
        &self,
        _request: Request<oip::ServerLiveRequest>,
    ) -> Result<Response<oip::ServerLiveResponse>, Status> {
        Ok(Response::new(oip::ServerLiveResponse { live: true }))
    }

    async fn server_ready(
        &self,
        _request: Request<oip::ServerReadyRequest>,
    ) -> Result<Response<oip::ServerReadyResponse>, Status> {
        Ok(Response::new(oip::ServerReadyResponse {
            ready: self.is_ready(),
        }))
    }

    async fn model_ready(
        &self,
        request: Request<oip::ModelReadyRequest>,
    ) -> Result<Response<oip::ModelReadyResponse>, Status> {
        let caller = caller_of(&request)?;
        let ready = self
            .model_is_ready(&caller.tenant, request.into_inner())
            .await?;
        Ok(Response::new(oip::ModelReadyResponse { ready }))
    }

    async fn server_metadata(
        &self,
        request: Request<oip::ServerMetadataRequest>,
    ) -> Result<Response<oip::ServerMetadataResponse>, Status> {
        caller_of(&request)?;
        Ok(Response::new(Self::server_metadata_response()))
    }

    async fn model_metadata(
        &self,
        request: Request<oip::ModelMetadataRequest>,
    ) -> Result<Response<oip::ModelMetadataResponse>, Status> {
        let caller = caller_of(&request)?;
        Ok(Response::new(
            self.metadata(&caller.tenant, request.into_inner()).await?,
        ))
    }

    async fn model_infer(
        &self,
        request: Request<oip::ModelInferRequest>,
    ) -> Result<Response<oip::ModelInferResponse>, Status> {
        let caller = caller_of(&request)?;
        Ok(Response::new(
            self.infer(&caller.tenant, request.into_inner()).await?,
        ))
    }

    async fn repository_index(
        &self,
        request: Request<oip::RepositoryIndexRequest>,
    ) -> Result<Response<oip::RepositoryIndexResponse>, Status> {
        let caller = caller_of(&request)?;
        Ok(Response::new(
            self.repository_index(&caller.tenant, request.into_inner())
                .await?,
        ))
    }
}
