//! Job files for `mantra job submit`: TOML (an array of tables `[[jobs]]`) or JSON
//! (`{"jobs": [{…}, …]}`). Each job has a `kind` and the fields of the matching command's flags,
//! spelled with underscores:
//!
//! | kind | fields (required in bold) | as |
//! |---|---|---|
//! | `fit_alignment` | **source**, **target**, **method**, latent_dim, source_columns, target_columns, sign_policy, target_outputs, search_rows, search_seed, pairs, ridge, bounds, bounds_from_target, bounds_from_robot, l1, clusters, max_clusters, min_cluster_rows, lpa_seed, holdout_fraction, skip_holdout | `mantra align fit` |
//! | `sweep` | **source**, **target**, method, max_dim, source_columns, target_columns, ridge, holdout_fraction, latent_dim, clusters, max_clusters, min_cluster_rows, lpa_seed (the last five: method lpa) | `mantra align sweep` |
//! | `transform` | **alignment**, **dataset**, **store_as**, inverse | `mantra align transform` |
//! | `train_model` | **datasets** (or dataset), inputs, outputs, model_kind, capacity, tolerance, hyper, max_rows, hyper_rows, seed, name, dataset_noise, filter_sigma, transfer_guard (folds), max_iterations | `mantra model train` |
//! | `experiment` | **experiment**, quick | `mantra sim experiment` |
//!
//! Lists (columns, data sets, pairs, bounds) are arrays or comma-separated strings.
//! `latent_dim` is a positive integer or `"auto"`; `hyper` is `"auto"`, a path to a JSON file
//! (relative to the job file) or an inline table with `length_scales`, `signal_variance` and
//! `noise_variance`; `dataset_noise` lists the noise of each data set after the first, as
//! `"fit"`, `"shared"` or a number (an array, or one comma-separated string). Unknown fields
//! are errors, so a misspelt field never passes silently.
//! Every error names the job by its index, as `jobs[2].latent_dim: …`.

use super::alignments::{parse_bound_spec, parse_pair, search_options};
use super::models::{parse_dataset_noise, read_hyper};
use crate::align::{Method, SignPolicy};
use crate::gp::ModelKind;
use crate::proto::{self, job_spec::Kind};
use crate::service::jobs::spec::{EXPERIMENT_NAMES, KIND_NAMES};
use serde::Deserialize;
use serde_json::Value;
use std::path::Path;
use std::str::FromStr;

/// A list given as an array of strings or as one comma-separated string.
#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum List {
    Many(Vec<String>),
    Joined(String),
}

impl List {
    fn into_vec(self) -> Vec<String> {
        match self {
            List::Many(v) => v,
            List::Joined(s) => s
                .split(',')
                .map(|p| p.trim().to_string())
                .filter(|p| !p.is_empty())
                .collect(),
        }
    }
}

/// A noise setting: a number (a given variance) or "fit" / "shared".
#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum NoiseItem {
    Number(f64),
    Text(String),
}

/// `dataset_noise`: an array of settings, or one comma-separated string.
#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum NoiseList {
    Many(Vec<NoiseItem>),
    Joined(String),
}

impl NoiseList {
    fn into_vec(self) -> Vec<String> {
        match self {
            NoiseList::Many(v) => v
                .into_iter()
                .map(|i| match i {
                    NoiseItem::Number(x) => x.to_string(),
                    NoiseItem::Text(t) => t,
                })
                .collect(),
            NoiseList::Joined(s) => List::Joined(s).into_vec(),
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum LatentDim {
    Number(i64),
    Text(String),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FitJob {
    source: String,
    target: String,
    method: String,
    latent_dim: Option<LatentDim>,
    source_columns: Option<List>,
    target_columns: Option<List>,
    sign_policy: Option<String>,
    target_outputs: Option<List>,
    search_rows: Option<u32>,
    search_seed: Option<u64>,
    pairs: Option<List>,
    ridge: Option<f64>,
    bounds: Option<List>,
    bounds_from_target: Option<f64>,
    bounds_from_robot: Option<String>,
    l1: Option<f64>,
    /// LPA: a count or "auto".
    clusters: Option<LatentDim>,
    max_clusters: Option<u32>,
    min_cluster_rows: Option<u32>,
    lpa_seed: Option<u64>,
    holdout_fraction: Option<f64>,
    skip_holdout: Option<bool>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepJob {
    source: String,
    target: String,
    method: Option<String>,
    max_dim: Option<u32>,
    source_columns: Option<List>,
    target_columns: Option<List>,
    ridge: Option<f64>,
    holdout_fraction: Option<f64>,
    /// LPA sweeps: the J of a sweep over K, the K of a sweep over J (or "auto": over K).
    latent_dim: Option<u32>,
    clusters: Option<LatentDim>,
    max_clusters: Option<u32>,
    min_cluster_rows: Option<u32>,
    lpa_seed: Option<u64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TransformJob {
    #[serde(alias = "alignment_id", alias = "id")]
    alignment: String,
    dataset: String,
    store_as: String,
    inverse: Option<bool>,
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum Hyper {
    Text(String),
    Given {
        length_scales: Vec<f64>,
        signal_variance: f64,
        noise_variance: f64,
    },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrainJob {
    datasets: Option<List>,
    dataset: Option<List>,
    inputs: Option<List>,
    outputs: Option<List>,
    model_kind: Option<String>,
    capacity: Option<u32>,
    tolerance: Option<f64>,
    hyper: Option<Hyper>,
    max_rows: Option<u32>,
    hyper_rows: Option<u32>,
    seed: Option<u64>,
    name: Option<String>,
    dataset_noise: Option<NoiseList>,
    filter_sigma: Option<f64>,
    transfer_guard: Option<u32>,
    max_iterations: Option<u32>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ExperimentJob {
    experiment: String,
    quick: Option<bool>,
}

fn selection(list: Option<List>) -> Option<proto::ColumnSelection> {
    super::client::selection(list.map(List::into_vec))
}

fn named<T: FromStr>(field: &str, raw: &str, choices: &str) -> Result<T, String> {
    T::from_str(raw).map_err(|_| format!("{field}: unknown value '{raw}'; choose {choices}"))
}

fn fit_spec(job: FitJob) -> Result<proto::FitAlignmentRequest, String> {
    let method: Method = named(
        "method",
        &job.method,
        "direct, rough, bounded, sparse, rough-bounded or lpa",
    )?;
    let lpa = lpa_options(
        method,
        job.clusters.as_ref(),
        job.max_clusters,
        job.min_cluster_rows,
        job.lpa_seed,
        job.holdout_fraction,
        job.skip_holdout.unwrap_or(false),
    )?;
    let latent_dim = match job.latent_dim {
        None => 0,
        Some(LatentDim::Text(t)) if t == "auto" => 0,
        Some(LatentDim::Number(n)) if n >= 1 && n <= i64::from(u32::MAX) => n as u32,
        Some(other) => {
            return Err(format!(
                "latent_dim: expected a positive integer or \"auto\", got {other:?}"
            ));
        }
    };
    // Unnamed: the server's default (pairs with pairs, else search).
    let sign_policy = match &job.sign_policy {
        Some(raw) => {
            let p: SignPolicy = named("sign_policy", raw, "search, pairs, skewness or positive")?;
            proto::SignPolicy::from(p)
        }
        None => proto::SignPolicy::Unspecified,
    };
    let pairs = job
        .pairs
        .map(List::into_vec)
        .unwrap_or_default()
        .iter()
        .map(|p| {
            parse_pair(p).ok_or_else(|| format!("pairs: expected SOURCE_ROW:TARGET_ROW, got '{p}'"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let bounds = job
        .bounds
        .map(List::into_vec)
        .unwrap_or_default()
        .iter()
        .map(|b| {
            parse_bound_spec(b)
                .ok_or_else(|| format!("bounds: expected NAME=LO:HI (e.g. q1=-2.6:2.6), got '{b}'"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(proto::FitAlignmentRequest {
        source_dataset_id: job.source,
        target_dataset_id: job.target,
        source_columns: selection(job.source_columns),
        target_columns: selection(job.target_columns),
        method: proto::AlignmentMethod::from(method) as i32,
        latent_dim,
        ridge: job.ridge.unwrap_or(0.0),
        sign_policy: sign_policy as i32,
        pairs,
        bounds,
        bounds_from_target_margin: job.bounds_from_target,
        bounds_from_robot: job.bounds_from_robot.unwrap_or_default(),
        l1: job.l1.unwrap_or(0.0),
        target_outputs: selection(job.target_outputs),
        sign_search: search_options(job.search_rows, job.search_seed),
        lpa,
    })
}

fn sweep_spec(job: SweepJob) -> Result<proto::SweepRequest, String> {
    let method = match &job.method {
        Some(m) => named("method", m, "direct or lpa")?,
        None => Method::Direct,
    };
    if !matches!(method, Method::Direct | Method::Lpa) {
        return Err("method: a sweep needs paired rows; use direct or lpa".into());
    }
    let lpa = if method == Method::Lpa {
        lpa_options(
            method,
            job.clusters.as_ref(),
            job.max_clusters,
            job.min_cluster_rows,
            job.lpa_seed,
            job.holdout_fraction,
            false,
        )?
    } else {
        None
    };
    Ok(proto::SweepRequest {
        source_dataset_id: job.source,
        target_dataset_id: job.target,
        source_columns: selection(job.source_columns),
        target_columns: selection(job.target_columns),
        method: proto::AlignmentMethod::from(method) as i32,
        max_dim: job.max_dim.unwrap_or(0),
        ridge: job.ridge.unwrap_or(0.0),
        holdout_fraction: if lpa.is_some() {
            0.0
        } else {
            job.holdout_fraction.unwrap_or(0.0)
        },
        latent_dim: job.latent_dim.unwrap_or(0),
        lpa,
    })
}

/// The LPA options of a job's fields, as `mantra align fit|sweep` makes them from its flags
/// (`clusters`: a count or "auto").
#[allow(clippy::too_many_arguments)]
fn lpa_options(
    method: Method,
    clusters: Option<&LatentDim>,
    max_clusters: Option<u32>,
    min_cluster_rows: Option<u32>,
    lpa_seed: Option<u64>,
    holdout_fraction: Option<f64>,
    skip_holdout: bool,
) -> Result<Option<proto::LpaOptions>, String> {
    let clusters = match clusters {
        None => None,
        Some(LatentDim::Text(t)) if t == "auto" => Some("auto".to_string()),
        Some(LatentDim::Number(n)) if *n >= 1 && *n <= i64::from(u32::MAX) => Some(n.to_string()),
        Some(other) => {
            return Err(format!(
                "clusters: expected a positive integer or \"auto\", got {other:?}"
            ));
        }
    };
    let args = super::LpaArgs {
        clusters,
        max_clusters,
        min_cluster_rows,
        lpa_seed,
        holdout_fraction,
        skip_holdout,
    };
    super::alignments::lpa_options(method, &args).map_err(|e| e.to_string())
}

fn train_spec(job: TrainJob, base: &Path) -> Result<proto::TrainModelRequest, String> {
    let datasets = match (job.datasets, job.dataset) {
        (Some(_), Some(_)) => return Err("datasets: give datasets or dataset, not both".into()),
        (Some(d), None) | (None, Some(d)) => d.into_vec(),
        (None, None) => return Err("datasets: missing (the data set ids to train on)".into()),
    };
    let kind: ModelKind = match &job.model_kind {
        Some(raw) => named("model_kind", raw, "sogp, exact or sgpr")?,
        None => ModelKind::Sogp,
    };
    if job.hyper_rows == Some(0) {
        return Err("hyper_rows: must be at least 1".into());
    }
    let hyperparameters = match job.hyper {
        None => None,
        Some(Hyper::Text(t)) if t == "auto" => None,
        Some(Hyper::Text(path)) => {
            let path = base.join(path);
            read_hyper(&path.to_string_lossy()).map_err(|e| format!("hyper: {}", e.message))?
        }
        Some(Hyper::Given {
            length_scales,
            signal_variance,
            noise_variance,
        }) => Some(proto::Hyperparameters {
            length_scales,
            signal_variance,
            noise_variance,
        }),
    };
    Ok(proto::TrainModelRequest {
        dataset_ids: datasets,
        inputs: selection(job.inputs),
        outputs: selection(job.outputs),
        kind: proto::ModelKind::from(kind) as i32,
        capacity: job.capacity,
        tolerance: job.tolerance,
        hyperparameters,
        hyper_fit: Some(proto::HyperFitOptions {
            seed: job.seed.unwrap_or(0),
            max_rows: job.hyper_rows.unwrap_or(0),
            ..Default::default()
        }),
        name: job.name.unwrap_or_default(),
        max_rows: job.max_rows,
        dataset_noise: parse_dataset_noise(
            &job.dataset_noise
                .map(NoiseList::into_vec)
                .unwrap_or_default(),
        )
        .map_err(|e| format!("dataset_noise: {e}"))?,
        filter_sigma: job.filter_sigma,
        transfer_guard: job
            .transfer_guard
            .map(|folds| proto::TransferGuard { folds }),
        max_iterations: job.max_iterations,
    })
}

fn experiment_spec(job: ExperimentJob) -> Result<proto::ExperimentJob, String> {
    if !EXPERIMENT_NAMES.contains(&job.experiment.as_str()) {
        return Err(format!(
            "experiment: unknown experiment '{}'; choose {}",
            job.experiment,
            EXPERIMENT_NAMES.join(", ")
        ));
    }
    Ok(proto::ExperimentJob {
        experiment: job.experiment,
        quick: job.quick.unwrap_or(false),
    })
}

/// Deserializes a job's fields; a missing or unknown field is named first (`target: missing`),
/// other errors start with ": " (no field to name).
fn fields<T: serde::de::DeserializeOwned>(value: Value) -> Result<T, String> {
    serde_json::from_value(value).map_err(|e| {
        let m = e.to_string();
        let quoted = |rest: &str| {
            rest.split_once('`')
                .map(|(n, tail)| (n.to_string(), tail.to_string()))
        };
        if let Some((name, _)) = m.strip_prefix("missing field `").and_then(quoted) {
            format!("{name}: missing")
        } else if let Some((name, tail)) = m.strip_prefix("unknown field `").and_then(quoted) {
            format!("{name}: unknown field{tail}")
        } else {
            format!(": {m}")
        }
    })
}

/// One job's table.
fn job_spec(mut value: Value, base: &Path) -> Result<proto::JobSpec, String> {
    let Some(table) = value.as_object_mut() else {
        return Err("expected a table of fields".into());
    };
    let kind = match table.remove("kind") {
        Some(Value::String(k)) => k,
        Some(other) => return Err(format!("kind: expected a string, got {other}")),
        None => return Err(format!("kind: missing; choose {}", KIND_NAMES.join(", "))),
    };
    let kind = match kind.as_str() {
        "fit_alignment" => Kind::FitAlignment(fit_spec(fields(value)?)?),
        "sweep" => Kind::Sweep(sweep_spec(fields(value)?)?),
        "transform" => {
            let t: TransformJob = fields(value)?;
            Kind::Transform(proto::TransformRequest {
                alignment_id: t.alignment,
                input: Some(proto::transform_request::Input::DatasetId(t.dataset)),
                inverse: t.inverse.unwrap_or(false),
                store_as: t.store_as,
            })
        }
        "train_model" => Kind::TrainModel(train_spec(fields(value)?, base)?),
        "experiment" => Kind::Experiment(experiment_spec(fields(value)?)?),
        other => {
            return Err(format!(
                "kind: unknown kind '{other}'; choose {}",
                KIND_NAMES.join(", ")
            ));
        }
    };
    Ok(proto::JobSpec { kind: Some(kind) })
}

/// Parses a job file's text; `name` (the file name) picks TOML (`.toml`) or JSON (`.json`),
/// and relative paths in it are taken from `base`.
pub fn parse(text: &str, name: &str, base: &Path) -> Result<Vec<proto::JobSpec>, String> {
    let document: Value = if name.ends_with(".toml") {
        toml::from_str(text).map_err(|e| format!("{name} is not valid TOML: {e}"))?
    } else if name.ends_with(".json") {
        serde_json::from_str(text).map_err(|e| format!("{name} is not valid JSON: {e}"))?
    } else {
        return Err(format!(
            "{name}: a job file is .toml ([[jobs]] tables) or .json ({{\"jobs\": [...]}})"
        ));
    };
    let Some(jobs) = document.get("jobs").and_then(Value::as_array) else {
        return Err(format!(
            "{name}: no jobs: expected [[jobs]] tables (TOML) or a \"jobs\" array (JSON)"
        ));
    };
    if let Some(extra) = document
        .as_object()
        .and_then(|o| o.keys().find(|k| *k != "jobs"))
    {
        return Err(format!(
            "{name}: unknown top-level key '{extra}' (only \"jobs\")"
        ));
    }
    if jobs.is_empty() {
        return Err(format!("{name}: the jobs list is empty"));
    }
    jobs.iter()
        .enumerate()
        .map(|(i, job)| {
            job_spec(job.clone(), base).map_err(|e| {
                if e.starts_with(':') {
                    format!("jobs[{i}]{e}")
                } else {
                    format!("jobs[{i}].{e}")
                }
            })
        })
        .collect()
}

/// Reads and parses a job file.
pub fn read(path: &Path) -> Result<Vec<proto::JobSpec>, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let name = path.to_string_lossy();
    let base = path.parent().unwrap_or(Path::new("."));
    parse(&text, &name, base)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toml_jobs(text: &str) -> Result<Vec<proto::JobSpec>, String> {
        parse(text, "jobs.toml", Path::new("."))
    }

    #[test]
    fn a_toml_file_of_every_kind_becomes_the_requests_the_commands_send() {
        let specs = toml_jobs(
            r#"
[[jobs]]
kind = "sweep"
source = "ds_a"
target = "ds_b"
max_dim = 28

[[jobs]]
kind = "fit_alignment"
source = "ds_a"
target = "ds_b"
method = "rough"
latent_dim = 7
source_columns = "q,dq"
target_columns = ["q"]
bounds = ["q1=-1:1"]
pairs = "0:0, 5:6"

[[jobs]]
kind = "fit_alignment"
source = "ds_a"
target = "ds_b"
method = "rough"
target_outputs = "x, y, z"
search_rows = 300
search_seed = 4

[[jobs]]
kind = "transform"
alignment = "al_x"
dataset = "ds_a"
store_as = "moved"

[[jobs]]
kind = "train_model"
datasets = ["ds_a", "ds_b"]
model_kind = "exact"
hyper_rows = 300
hyper = { length_scales = [1.0, 2.0], signal_variance = 1.0, noise_variance = 0.01 }
dataset_noise = [0.5]
filter_sigma = 3.0

[[jobs]]
kind = "experiment"
experiment = "figure-transfer"
quick = true
"#,
        )
        .unwrap();
        assert_eq!(specs.len(), 6);
        let Some(Kind::Sweep(s)) = &specs[0].kind else {
            panic!("{:?}", specs[0])
        };
        assert_eq!((s.max_dim, s.source_dataset_id.as_str()), (28, "ds_a"));
        let Some(Kind::FitAlignment(f)) = &specs[1].kind else {
            panic!()
        };
        assert_eq!(f.latent_dim, 7);
        assert_eq!(f.method, proto::AlignmentMethod::Rough as i32);
        assert_eq!(f.source_columns.as_ref().unwrap().entries, ["q", "dq"]);
        assert_eq!(f.bounds[0].column, "q1");
        assert_eq!((f.pairs[1].source_row, f.pairs[1].target_row), (5, 6));
        // No sign policy named: the server's default (pairs here, search below).
        assert_eq!(f.sign_policy, proto::SignPolicy::Unspecified as i32);
        assert!(f.sign_search.is_none() && f.target_outputs.is_none());
        let Some(Kind::FitAlignment(f)) = &specs[2].kind else {
            panic!()
        };
        assert_eq!(f.target_outputs.as_ref().unwrap().entries, ["x", "y", "z"]);
        let options = f.sign_search.unwrap();
        assert_eq!((options.max_rows, options.seed), (300, 4));
        let Some(Kind::Transform(t)) = &specs[3].kind else {
            panic!()
        };
        assert_eq!(t.store_as, "moved");
        let Some(Kind::TrainModel(m)) = &specs[4].kind else {
            panic!()
        };
        assert_eq!(m.kind, proto::ModelKind::Exact as i32);
        assert_eq!(m.hyper_fit.as_ref().unwrap().max_rows, 300);
        assert_eq!(
            m.hyperparameters.as_ref().unwrap().length_scales,
            [1.0, 2.0]
        );
        // The second data set's noise given; the first's entry left to the kernel.
        assert_eq!(m.dataset_noise.len(), 2);
        assert_eq!(
            m.dataset_noise[0].mode,
            proto::NoiseMode::Unspecified as i32
        );
        assert_eq!(
            (m.dataset_noise[1].mode, m.dataset_noise[1].value),
            (proto::NoiseMode::Given as i32, Some(0.5))
        );
        assert_eq!(m.filter_sigma, Some(3.0));
        let Some(Kind::Experiment(e)) = &specs[5].kind else {
            panic!()
        };
        assert!(e.quick);
    }

    #[test]
    fn json_files_work_the_same() {
        let text = r#"{"jobs": [{"kind": "sweep", "source": "ds_a", "target": "ds_b"}]}"#;
        let specs = parse(text, "j.json", Path::new(".")).unwrap();
        assert!(matches!(specs[0].kind, Some(Kind::Sweep(_))));
    }

    #[test]
    fn bad_files_name_the_job_and_the_field() {
        let err = |t: &str| toml_jobs(t).unwrap_err();
        let e = err("[[jobs]]\nkind = \"sweep\"\nsource = \"a\"\n");
        assert_eq!(e, "jobs[0].target: missing");
        let e = err(
            "[[jobs]]\nkind = \"sweep\"\nsource = \"a\"\ntarget = \"b\"\n[[jobs]]\nkind = \"sweep\"\nsource = \"a\"\ntarget = \"b\"\nmax_dimm = 3\n",
        );
        assert!(e.starts_with("jobs[1].max_dimm: unknown field"), "{e}");
        let e = err("[[jobs]]\nkind = \"sweep\"\nsource = 3\ntarget = \"b\"\n");
        assert!(e.starts_with("jobs[0]: invalid type"), "{e}");
        let e = err(
            "[[jobs]]\nkind = \"fit_alignment\"\nsource = \"a\"\ntarget = \"b\"\nmethod = \"direct\"\nlatent_dim = 0\n",
        );
        assert!(e.starts_with("jobs[0].latent_dim:"), "{e}");
        let e = err(
            "[[jobs]]\nkind = \"fit_alignment\"\nsource = \"a\"\ntarget = \"b\"\nmethod = \"sideways\"\n",
        );
        assert!(
            e.starts_with("jobs[0].method:") && e.contains("sideways"),
            "{e}"
        );
        let e = err("[[jobs]]\nkind = \"bake\"\n");
        assert!(e.starts_with("jobs[0].kind:") && e.contains("sweep"), "{e}");
        let e = err("[[jobs]]\nsource = \"a\"\n");
        assert!(e.starts_with("jobs[0].kind: missing"), "{e}");
        let e = err("[[jobs]]\nkind = \"experiment\"\nexperiment = \"IV-D\"\n");
        assert!(e.starts_with("jobs[0].experiment:"), "{e}");
        let e = err("[[jobs]]\nkind = \"train_model\"\n");
        assert!(e.starts_with("jobs[0].datasets:"), "{e}");
        assert!(err("jobs = []").contains("empty"));
        assert!(err("[[job]]\nkind = \"sweep\"\n").contains("no jobs"));
        assert!(err("not toml [").contains("not valid TOML"));
        assert!(
            parse("{}", "jobs.yaml", Path::new("."))
                .unwrap_err()
                .contains(".toml")
        );
    }
}
