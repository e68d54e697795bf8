//! `mantra model …`: train, predict, show, list, delete, export.

use super::client::{CliError, collect_pages, connect, report_deleted, selection, write_export};
use super::files::{CsvWriter, ReadOptions, is_stdout, open_matrix, pick_columns};
use super::{ClientOpts, ModelAction};
use crate::codec::{decode_f64s, encode_f64s};
use crate::names::Named;
use crate::proto::{self, model_service_client::ModelServiceClient};
use crate::server::MAX_MESSAGE_BYTES;
use crate::transport::ClientChannel;
use crate::wire::model_kind_from_proto;
use serde_json::{Value, json};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};

/// Rows sent per Predict request at most; fewer for wide models, so that the answer stays
/// within half the message limit.
const PREDICT_BATCH_ROWS: usize = 20_000;

async fn client(opts: &ClientOpts) -> Result<ModelServiceClient<ClientChannel>, CliError> {
    Ok(ModelServiceClient::new(connect(opts).await?)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

fn kind_name(raw: i32) -> &'static str {
    match model_kind_from_proto(raw) {
        Ok(Some(kind)) => kind.name(),
        _ => "unspecified",
    }
}

fn hyper_json(h: Option<&proto::Hyperparameters>) -> Value {
    match h {
        Some(h) => json!({
            "length_scales": h.length_scales,
            "signal_variance": h.signal_variance,
            "noise_variance": h.noise_variance,
        }),
        None => Value::Null,
    }
}

/// The JSON printed by `train` and `show`.
fn info_json(m: &proto::ModelInfo) -> Value {
    let names = |cols: &[proto::Column]| cols.iter().map(|c| c.name.clone()).collect::<Vec<_>>();
    json!({
        "id": m.id,
        "name": m.name,
        "kind": kind_name(m.kind),
        "inputs": names(&m.inputs),
        "outputs": names(&m.outputs),
        "basis_vectors": m.basis_vectors,
        "capacity": (m.capacity > 0).then_some(m.capacity),
        "tolerance": (m.capacity > 0).then_some(m.tolerance),
        "max_rows": (m.max_rows > 0).then_some(m.max_rows),
        "hyperparameters": hyper_json(m.hyperparameters.as_ref()),
        "hyperparameters_fitted": m.hyper_fit.is_some(),
        "hyper_fit_seconds": m.hyper_fit.as_ref().map(|f| f.fit_seconds),
        "hyper_fit": m.hyper_fit.as_ref().map(|f| json!({
            "objective": f.objective,
            "value": f.log_marginal_likelihood,
            "rows_used": f.rows_used,
            "restarts": f.restarts,
            "iterations": f.iterations,
            "stop_reason": f.stop_reason,
            "warnings": f.warnings,
            "seconds": f.fit_seconds,
        })),
        "train_nmse": m.train_nmse,
        "train_seconds": m.train_seconds,
        "samples_seen": m.samples_seen,
        "version": m.version,
        "datasets": m.training.iter().map(|t| t.dataset_id.clone()).collect::<Vec<_>>(),
        "training": m.training.iter().map(|t| json!({
            "dataset_id": t.dataset_id,
            "rows": t.rows,
            "rows_kept": t.rows_kept,
            "rows_filtered": t.rows_filtered,
            "rows_guarded": t.rows_guarded,
            "noise_variance": t.noise_variance,
            "noise_mode": noise_mode_name(t.noise_mode),
            "hyper_fit_rows": t.hyper_fit_rows,
            "train_nmse": t.train_nmse,
        })).collect::<Vec<_>>(),
        "filter_sigma": m.filter_sigma,
        "transfer_guard": m.transfer_guard.as_ref().map(|g| json!({
            "folds": g.folds,
            "own_only_nmse": g.own_only_nmse,
            "with_transfer_nmse": g.with_transfer_nmse,
            "transfer_kept": g.transfer_kept,
        })),
        "created_at": m.created_at,
        "updated_at": m.updated_at,
    })
}

fn print_info(opts: &ClientOpts, m: &proto::ModelInfo) {
    if opts.json {
        println!("{}", info_json(m));
        return;
    }
    let names = |cols: &[proto::Column]| {
        cols.iter()
            .map(|c| c.name.as_str())
            .collect::<Vec<_>>()
            .join(",")
    };
    println!("id:            {}", m.id);
    println!("kind:          {}", kind_name(m.kind));
    println!(
        "columns:       {} -> {}",
        names(&m.inputs),
        names(&m.outputs)
    );
    match proto::ModelKind::try_from(m.kind) {
        Ok(proto::ModelKind::Exact) => {
            println!("rows:          {} (limit {})", m.basis_vectors, m.max_rows)
        }
        Ok(proto::ModelKind::Sgpr) => println!(
            "inducing:      {} inputs (asked {}), learns online as a sparse GP of that budget",
            m.basis_vectors, m.capacity
        ),
        _ => println!(
            "basis vectors: {} of {} (tolerance {:e})",
            m.basis_vectors, m.capacity, m.tolerance
        ),
    }
    if let Some(h) = &m.hyperparameters {
        let how = if m.hyper_fit.is_some() {
            "fitted"
        } else {
            "given"
        };
        println!(
            "kernel ({how}):  length scales {:?}, signal variance {:.4e}, noise variance {:.4e} \
             (standardized units)",
            h.length_scales, h.signal_variance, h.noise_variance
        );
    }
    if let Some(f) = &m.hyper_fit {
        let what = if f.objective == "sgpr_evidence_lower_bound" {
            "evidence lower bound"
        } else {
            "log marginal likelihood"
        };
        println!(
            "fit:           {what} {:.6e} on {} rows, {} iterations (stopped: {}), {:.1} s",
            f.log_marginal_likelihood,
            f.rows_used,
            f.iterations,
            if f.stop_reason.is_empty() {
                "not reported"
            } else {
                f.stop_reason.as_str()
            },
            f.fit_seconds
        );
        for w in &f.warnings {
            eprintln!("warning: {w}");
        }
    }
    if let Some(n) = m.train_nmse {
        println!("train nMSE:    {n:.4e}");
    }
    // Per data set: how its rows were weighed (models trained before per-data-set noise
    // report the mode unspecified and print only their rows).
    let new_layout = m.training.iter().any(|t| t.noise_mode != 0);
    if let Some(k) = m.filter_sigma {
        println!("filter:        residual > {k} predictive standard deviations dropped");
    }
    if let Some(g) = &m.transfer_guard {
        println!(
            "guard:         held-out nMSE of the own rows ({} blocks): {:.4e} alone, {:.4e} with \
             the others; {}",
            g.folds,
            g.own_only_nmse,
            g.with_transfer_nmse,
            if g.transfer_kept {
                "others kept"
            } else {
                "others dropped"
            }
        );
    }
    for (i, t) in m.training.iter().enumerate() {
        let role = if i == 0 { "own" } else { "other" };
        if !new_layout {
            println!("data set:      {} ({role}) {} rows", t.dataset_id, t.rows);
            continue;
        }
        let noise = match t.noise_variance {
            Some(v) => format!("noise {v:.4e} ({})", noise_mode_name(t.noise_mode)),
            None => format!("no noise ({}, no row kept)", noise_mode_name(t.noise_mode)),
        };
        let kept = if t.rows_guarded > 0 && t.rows_filtered > 0 {
            format!(
                "{} rows filtered, the other {} dropped by the guard",
                t.rows_filtered, t.rows_guarded
            )
        } else if t.rows_guarded > 0 {
            format!("all {} rows dropped by the guard", t.rows_guarded)
        } else if t.rows_kept == 0 && t.rows > 0 {
            format!("all {} rows filtered, none kept", t.rows)
        } else if t.rows_filtered > 0 {
            format!(
                "{} of {} rows kept, {} filtered",
                t.rows_kept, t.rows, t.rows_filtered
            )
        } else {
            format!("{} rows kept", t.rows_kept)
        };
        let nmse = t
            .train_nmse
            .map(|n| format!(", train nMSE {n:.3e}"))
            .unwrap_or_default();
        println!(
            "data set:      {} ({role}) {kept}, {noise}{nmse}",
            t.dataset_id
        );
    }
    println!(
        "version:       {} ({} samples seen)",
        m.version, m.samples_seen
    );
}

/// The `dataset_noise` of a request from the settings of the data sets after the first
/// (`fit`/`fitted`, `shared`, or a variance): an unspecified entry for the first data set
/// (its noise is the kernel's), then one per item. No items: no entries (the defaults).
pub(super) fn parse_dataset_noise(items: &[String]) -> Result<Vec<proto::DatasetNoise>, String> {
    if items.is_empty() {
        return Ok(Vec::new());
    }
    let mut out = vec![proto::DatasetNoise::default()];
    for raw in items {
        let item = raw.trim();
        let entry = match item {
            "fit" | "fitted" => proto::DatasetNoise {
                mode: proto::NoiseMode::Fitted as i32,
                value: None,
            },
            "shared" => proto::DatasetNoise {
                mode: proto::NoiseMode::Shared as i32,
                value: None,
            },
            _ => match item.parse::<f64>() {
                Ok(v) => proto::DatasetNoise {
                    mode: proto::NoiseMode::Given as i32,
                    value: Some(v),
                },
                Err(_) => {
                    return Err(format!(
                        "'{item}' is not fit, shared or a noise variance (a number)"
                    ));
                }
            },
        };
        out.push(entry);
    }
    Ok(out)
}

fn noise_mode_name(raw: i32) -> &'static str {
    match proto::NoiseMode::try_from(raw) {
        Ok(proto::NoiseMode::Fitted) => "fitted",
        Ok(proto::NoiseMode::Given) => "given",
        Ok(proto::NoiseMode::Shared) => "shared",
        _ => "unspecified",
    }
}

/// `--hyper auto` (fit) or a JSON file with length_scales, signal_variance, noise_variance
/// (the shape `model show --json` prints under "hyperparameters").
pub(super) fn read_hyper(raw: &str) -> Result<Option<proto::Hyperparameters>, CliError> {
    if raw == "auto" {
        return Ok(None);
    }
    let text = std::fs::read_to_string(raw)
        .map_err(|e| CliError::local(format!("--hyper: cannot read '{raw}': {e}")))?;
    let v: Value = serde_json::from_str(&text)
        .map_err(|e| CliError::local(format!("--hyper: {raw} is not JSON: {e}")))?;
    let v = v.get("hyperparameters").unwrap_or(&v);
    let number = |key: &str| {
        v.get(key)
            .and_then(Value::as_f64)
            .ok_or_else(|| CliError::local(format!("--hyper: {raw} needs a number \"{key}\"")))
    };
    let length_scales = v
        .get("length_scales")
        .and_then(Value::as_array)
        .and_then(|a| a.iter().map(Value::as_f64).collect::<Option<Vec<f64>>>())
        .ok_or_else(|| {
            CliError::local(format!(
                "--hyper: {raw} needs \"length_scales\", an array of numbers"
            ))
        })?;
    Ok(Some(proto::Hyperparameters {
        length_scales,
        signal_variance: number("signal_variance")?,
        noise_variance: number("noise_variance")?,
    }))
}

pub async fn run(opts: &ClientOpts, action: ModelAction) -> Result<(), CliError> {
    match action {
        ModelAction::Train {
            dataset,
            inputs,
            outputs,
            kind,
            capacity,
            max_iterations,
            tolerance,
            hyper,
            max_rows,
            hyper_rows,
            seed,
            name,
            dataset_noise,
            filter_sigma,
            transfer_guard,
        } => {
            let kind = proto::ModelKind::from(kind);
            if hyper_rows == Some(0) {
                return Err(CliError::local("--hyper-rows must be at least 1"));
            }
            let dataset_noise = parse_dataset_noise(&dataset_noise)
                .map_err(|e| CliError::local(format!("--dataset-noise: {e}")))?;
            let request = proto::TrainModelRequest {
                dataset_ids: dataset,
                inputs: selection(inputs),
                outputs: selection(outputs),
                kind: kind as i32,
                capacity,
                tolerance,
                hyperparameters: read_hyper(&hyper)?,
                hyper_fit: Some(proto::HyperFitOptions {
                    seed,
                    max_rows: hyper_rows.unwrap_or(0),
                    ..Default::default()
                }),
                name,
                max_rows,
                dataset_noise,
                filter_sigma,
                transfer_guard: transfer_guard.map(|folds| proto::TransferGuard { folds }),
                max_iterations,
            };
            if std::io::stderr().is_terminal() {
                eprintln!(
                    "training a {} model{}…",
                    kind_name(kind as i32),
                    if request.hyperparameters.is_none() {
                        " (fitting hyperparameters first)"
                    } else {
                        ""
                    }
                );
            }
            let info = client(opts).await?.train(request).await?.into_inner();
            print_info(opts, &info);
            Ok(())
        }
        ModelAction::Predict {
            id,
            input,
            columns,
            jacobian,
            include_noise,
            output,
        } => {
            let read = PredictInput {
                path: input,
                columns,
            };
            predict(opts, id, &read, jacobian, include_noise, &output).await
        }
        ModelAction::Show { id } => {
            let info = client(opts)
                .await?
                .get(proto::GetModelRequest { id })
                .await?
                .into_inner();
            print_info(opts, &info);
            Ok(())
        }
        ModelAction::List => {
            let c = client(opts).await?;
            let all = collect_pages(|page_token| {
                let mut c = c.clone();
                async move {
                    let page = c
                        .list(proto::ListModelsRequest {
                            page_size: 100,
                            page_token,
                        })
                        .await?
                        .into_inner();
                    Ok((page.models, page.next_page_token))
                }
            })
            .await?;
            if opts.json {
                let items: Vec<Value> = all.iter().map(info_json).collect();
                println!("{}", json!({ "models": items }));
            } else if all.is_empty() {
                println!("no models");
            } else {
                for m in &all {
                    println!(
                        "{}  {:<5} {:>5} bv  v{:<6} {}",
                        m.id,
                        kind_name(m.kind),
                        m.basis_vectors,
                        m.version,
                        m.name
                    );
                }
            }
            Ok(())
        }
        ModelAction::Delete { id } => {
            client(opts)
                .await?
                .delete(proto::DeleteModelRequest { id: id.clone() })
                .await?;
            report_deleted(opts, &id);
            Ok(())
        }
        ModelAction::Export { id, output } => {
            let data = client(opts)
                .await?
                .export(proto::ExportModelRequest { id: id.clone() })
                .await?
                .into_inner()
                .data;
            write_export(opts, &id, &data, "mantra.v1.FittedModel", &output)
        }
    }
}

/// The rows `model predict` reads: a CSV or .npy file, and a .npy file's column names.
struct PredictInput {
    path: PathBuf,
    columns: Option<Vec<String>>,
}

/// Reads the model's input columns (by name) from the CSV or .npy file (whose columns are
/// the model's inputs unless `--columns` names them), predicts in batches and writes
/// mean_<out>, var_<out> and, with --jacobian, d<out>_d<in>.
async fn predict(
    opts: &ClientOpts,
    id: String,
    read: &PredictInput,
    jacobian: bool,
    include_noise: bool,
    output: &Path,
) -> Result<(), CliError> {
    let mut c = client(opts).await?;
    let info = c
        .get(proto::GetModelRequest { id: id.clone() })
        .await?
        .into_inner();
    let inputs: Vec<String> = info.inputs.iter().map(|c| c.name.clone()).collect();
    let outputs: Vec<String> = info.outputs.iter().map(|c| c.name.clone()).collect();
    if opts.json && is_stdout(output) {
        return Err(CliError::local(
            "--json prints one JSON object on standard output; give -o a file",
        ));
    }
    let input = read.path.as_path();
    let mut source = open_matrix(
        input,
        ReadOptions {
            columns: read.columns.clone(),
            default_columns: Some(inputs.clone()),
            ..Default::default()
        },
    )?;
    let file_cols = source.column_names().to_vec();
    let pick = pick_columns(input, &file_cols, &inputs, &format!("model {id} takes"))?;
    let mut header: Vec<String> = outputs.iter().map(|o| format!("mean_{o}")).collect();
    header.extend(outputs.iter().map(|o| format!("var_{o}")));
    if jacobian {
        for o in &outputs {
            header.extend(inputs.iter().map(|i| format!("d{o}_d{i}")));
        }
    }
    let mut writer = CsvWriter::create(output, &header)?;
    let (n_in, n_out) = (inputs.len(), outputs.len());
    let per_row = 8 * (2 * n_out + if jacobian { n_out * n_in } else { 0 });
    let batch_rows = PREDICT_BATCH_ROWS.min((MAX_MESSAGE_BYTES / 2 / per_row.max(1)).max(1));
    let mut rows_done = 0u64;
    let mut version = None;
    let mut block = Vec::new();
    loop {
        block.clear();
        let rows = source.read_rows(batch_rows, &mut block)?;
        if rows == 0 {
            break;
        }
        let x: Vec<f64> = block
            .chunks_exact(file_cols.len())
            .flat_map(|row| pick.iter().map(move |&i| row[i]))
            .collect();
        let response = c
            .predict(proto::PredictRequest {
                model_id: id.clone(),
                inputs: Some(proto::Matrix {
                    rows: rows as u32,
                    cols: n_in as u32,
                    data: encode_f64s(&x),
                }),
                jacobian,
                include_noise,
            })
            .await?
            .into_inner();
        // Every batch must come from the same model version (a Learn stream may persist a
        // newer one meanwhile).
        if *version.get_or_insert(response.version) != response.version {
            return Err(CliError::local(format!(
                "model {id} changed from version {} to {} during the prediction; run it again \
                 when no Learn stream is persisting it",
                version.unwrap_or_default(),
                response.version
            )));
        }
        let matrix = |m: Option<proto::Matrix>| -> Result<Vec<f64>, CliError> {
            Ok(decode_f64s(&m.unwrap_or_default().data)?)
        };
        let mean = matrix(response.mean)?;
        let var = matrix(response.variance)?;
        let jac = if jacobian {
            matrix(response.jacobian)?
        } else {
            Vec::new()
        };
        let width = n_out * n_in;
        if mean.len() != rows * n_out
            || var.len() != rows * n_out
            || (jacobian && jac.len() != rows * width)
        {
            return Err(CliError::local(format!(
                "the server answered {} means, {} variances and {} Jacobian entries for \
                 {rows} rows × {n_out} outputs",
                mean.len(),
                var.len(),
                jac.len()
            )));
        }
        let mut out = Vec::with_capacity(rows * header.len());
        for r in 0..rows {
            out.extend_from_slice(&mean[r * n_out..(r + 1) * n_out]);
            out.extend_from_slice(&var[r * n_out..(r + 1) * n_out]);
            if jacobian {
                out.extend_from_slice(&jac[r * width..(r + 1) * width]);
            }
        }
        writer.write_values(&out)?;
        rows_done += rows as u64;
    }
    writer.finish()?;
    if opts.json {
        println!(
            "{}",
            json!({ "rows": rows_done, "version": version, "output": output.display().to_string() })
        );
    } else if is_stdout(output) {
        eprintln!("predicted {rows_done} rows");
    } else {
        println!("predicted {rows_done} rows; wrote {}", output.display());
    }
    Ok(())
}
