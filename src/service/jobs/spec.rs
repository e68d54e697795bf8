//! The job kinds: naming, validating at submit and running on a worker.
//!
//! A job's spec is the request of the matching synchronous RPC, and both go through the same
//! `prepare_*` (validation, id and column resolution) and `run_*` (the work) of the
//! alignment and model services, so a job's result is what the RPC returns. Validation at
//! submit prepares and drops; the worker prepares again (the data may have changed since).

use super::JobHub;
use crate::error::Error;
use crate::proto::{self, job_spec::Kind};
use crate::service::convert::sweep_json;
use crate::sim::client::{Client, ExperimentError};
use crate::sim::experiments::{self, Experiment, ExperimentConfig};
use crate::tenant::Caller;
use crate::work::Work;
use tonic::Status;

/// The stable names of the job kinds, as `Job.kind` and job files spell them.
pub const KIND_NAMES: [&str; 5] = [
    "fit_alignment",
    "sweep",
    "transform",
    "train_model",
    "experiment",
];

/// The experiments a job can run, by the names `mantra sim experiment` takes.
pub use crate::sim::experiments::EXPERIMENT_NAMES;

/// The kind's name, or INVALID_ARGUMENT `kind` when the spec has none.
pub fn kind_name(spec: &proto::JobSpec) -> Result<&'static str, Error> {
    Ok(match &spec.kind {
        Some(Kind::FitAlignment(_)) => KIND_NAMES[0],
        Some(Kind::Sweep(_)) => KIND_NAMES[1],
        Some(Kind::Transform(_)) => KIND_NAMES[2],
        Some(Kind::TrainModel(_)) => KIND_NAMES[3],
        Some(Kind::Experiment(_)) => KIND_NAMES[4],
        None => {
            return Err(Error::invalid(
                "kind",
                format!("missing: give one of {}", KIND_NAMES.join(", ")),
            ));
        }
    })
}

/// What a finished job wrote.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JobOutput {
    pub result_id: Option<String>,
    pub result_json: Option<String>,
}

fn experiment_of(job: &proto::ExperimentJob) -> Result<(Experiment, ExperimentConfig), Error> {
    experiments::by_name(&job.experiment, job.quick).ok_or_else(|| {
        Error::invalid(
            "experiment",
            format!(
                "unknown experiment '{}'; choose {}",
                job.experiment,
                EXPERIMENT_NAMES.join(", ")
            ),
        )
    })
}

fn check_transform(req: &proto::TransformRequest) -> Result<(), Error> {
    if req.store_as.is_empty() {
        return Err(Error::invalid(
            "store_as",
            "a transform job stores its output: give the name of the new data set",
        ));
    }
    Ok(())
}

/// Checks a spec as its RPC would before doing any work (parameters, ids, columns); its
/// kind's name.
pub async fn validate(
    hub: &JobHub,
    caller: &Caller,
    spec: &proto::JobSpec,
) -> Result<&'static str, Error> {
    let kind = kind_name(spec)?;
    match spec.kind.clone() {
        Some(Kind::FitAlignment(req)) => {
            hub.alignments.prepare_fit(caller, req).await?;
        }
        Some(Kind::Sweep(req)) => {
            hub.alignments.prepare_sweep(caller, req).await?;
        }
        Some(Kind::Transform(req)) => {
            check_transform(&req)?;
            hub.alignments.prepare_transform(caller, req).await?;
        }
        Some(Kind::TrainModel(req)) => {
            hub.models.prepare_train(caller, req).await?;
        }
        Some(Kind::Experiment(job)) => {
            experiment_of(&job)?;
        }
        None => unreachable!("kind_name refused a spec without a kind"),
    }
    Ok(kind)
}

/// The field of `spec` that holds `id` (for naming an unknown id found at submit).
pub fn field_holding(spec: &proto::JobSpec, id: &str) -> String {
    let candidates: Vec<(String, &str)> = match &spec.kind {
        Some(Kind::FitAlignment(r)) => vec![
            ("source_dataset_id".into(), r.source_dataset_id.as_str()),
            ("target_dataset_id".into(), r.target_dataset_id.as_str()),
        ],
        Some(Kind::Sweep(r)) => vec![
            ("source_dataset_id".into(), r.source_dataset_id.as_str()),
            ("target_dataset_id".into(), r.target_dataset_id.as_str()),
        ],
        Some(Kind::Transform(r)) => {
            let mut c = vec![("alignment_id".into(), r.alignment_id.as_str())];
            if let Some(proto::transform_request::Input::DatasetId(d)) = &r.input {
                c.push(("dataset_id".into(), d.as_str()));
            }
            c
        }
        Some(Kind::TrainModel(r)) => r
            .dataset_ids
            .iter()
            .enumerate()
            .map(|(i, d)| (format!("dataset_ids[{i}]"), d.as_str()))
            .collect(),
        _ => Vec::new(),
    };
    candidates
        .into_iter()
        .find(|(_, v)| *v == id)
        .map(|(f, _)| f)
        .unwrap_or_else(|| "id".into())
}

/// Runs a spec for `caller` (the job's tenant), reporting to `work`. A cancelled run ends
/// with code CANCELLED.
pub async fn execute(
    hub: &JobHub,
    caller: &Caller,
    spec: proto::JobSpec,
    work: Work,
) -> Result<JobOutput, Status> {
    match spec.kind {
        Some(Kind::FitAlignment(req)) => {
            work.report(0.0, "resolving the data sets");
            let prepared = hub.alignments.prepare_fit(caller, req).await?;
            let fitted = hub.alignments.run_fit(prepared, work).await?;
            Ok(JobOutput {
                result_id: Some(fitted.id),
                result_json: None,
            })
        }
        Some(Kind::Sweep(req)) => {
            work.report(0.0, "resolving the data sets");
            let prepared = hub.alignments.prepare_sweep(caller, req).await?;
            let response = hub.alignments.run_sweep(prepared, work).await?;
            Ok(JobOutput {
                result_id: None,
                result_json: Some(sweep_json(&response).to_string()),
            })
        }
        Some(Kind::Transform(req)) => {
            check_transform(&req)?;
            transform(hub, caller, req, work).await
        }
        Some(Kind::TrainModel(req)) => {
            work.report(0.0, "resolving the data sets");
            let prepared = hub.models.prepare_train(caller, req).await?;
            let info = hub.models.run_train(prepared, work).await?;
            Ok(JobOutput {
                result_id: Some(info.id),
                result_json: None,
            })
        }
        Some(Kind::Experiment(job)) => experiment(hub, caller, &job, work).await,
        None => Err(Error::invalid("kind", "missing").into()),
    }
}

/// A stored transform: the same stream the RPC sends, drained here (only its last message,
/// with the stored data set, is kept). Dropping the stream on cancel stops the transfer at
/// its next chunk, and the unfinished upload is removed.
async fn transform(
    hub: &JobHub,
    caller: &Caller,
    req: proto::TransformRequest,
    work: Work,
) -> Result<JobOutput, Status> {
    let prepared = hub.alignments.prepare_transform(caller, req).await?;
    let total = prepared.input_rows();
    let mut rx = hub.alignments.start_transform(prepared).await?;
    let mut rows = 0u64;
    let mut stored = None;
    while let Some(message) = rx.recv().await {
        let message = message?;
        rows += message.rows;
        if let Some(info) = message.stored {
            stored = Some(info);
        }
        if work.is_cancelled() {
            return Err(Error::Cancelled.into());
        }
        if let Some(total) = total.filter(|t| *t > 0) {
            work.report(
                rows as f64 / total as f64,
                format!("transferred {rows} of {total} rows"),
            );
        }
    }
    let stored = stored.ok_or_else(|| {
        Status::internal("the transform ended without reporting its stored data set")
    })?;
    Ok(JobOutput {
        result_id: Some(stored.id),
        result_json: None,
    })
}

/// One experiment through this server's own gRPC endpoint, as `mantra sim experiment` runs
/// it; the result is its summary (what `--json` prints, without the files).
async fn experiment(
    hub: &JobHub,
    caller: &Caller,
    job: &proto::ExperimentJob,
    work: Work,
) -> Result<JobOutput, Status> {
    let (which, cfg) = experiment_of(job)?;
    // As the job's tenant, whatever the public listener's address, TLS and tokens.
    let client = Client::new(hub.connector.connect(&caller.tenant).await?);
    let input = experiments::run_with(&client, &cfg, &[which], work)
        .await
        .map_err(|e| match e {
            ExperimentError::Status(s) => s,
            ExperimentError::Invalid(m) => Status::internal(m),
            ExperimentError::Cancelled => Error::Cancelled.into(),
        })?;
    let summary = serde_json::to_value(&input.summary)
        .map_err(|e| Status::internal(format!("the summary does not serialize: {e}")))?;
    Ok(JobOutput {
        result_id: None,
        result_json: Some(summary.to_string()),
    })
}
