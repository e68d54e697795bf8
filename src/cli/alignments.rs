//! `mantra align …`: fit, sweep, transform, show, list, delete, export.

use super::client::{CliError, collect_pages, connect, report_deleted, selection, write_export};
use super::files::{CsvWriter, ReadOptions, is_stdout, open_matrix, pick_columns};
use super::{AlignAction, ClientOpts};
use crate::align::{Method, SignPolicy};
use crate::codec::decode_f64s;
use crate::names::Named;
use crate::proto::{self, alignment_service_client::AlignmentServiceClient};
use crate::server::MAX_MESSAGE_BYTES;
use crate::transport::ClientChannel;
use crate::wire::{
    method_from_proto, sign_policy_from_proto, sign_search_json, sweep_json, sweep_note,
};
use serde_json::{Value, json};
use std::path::PathBuf;

async fn client(opts: &ClientOpts) -> Result<AlignmentServiceClient<ClientChannel>, CliError> {
    Ok(AlignmentServiceClient::new(connect(opts).await?)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

fn parse_latent_dim(raw: &str) -> Result<u32, CliError> {
    if raw == "auto" {
        return Ok(0);
    }
    match raw.parse::<u32>() {
        Ok(j) if j >= 1 => Ok(j),
        _ => Err(CliError::local(format!(
            "--latent-dim: expected a positive integer or 'auto', got '{raw}'"
        ))),
    }
}

/// One `SOURCE_ROW:TARGET_ROW` pair.
pub(super) fn parse_pair(p: &str) -> Option<proto::RowPair> {
    let (a, b) = p.split_once(':')?;
    Some(proto::RowPair {
        source_row: a.trim().parse().ok()?,
        target_row: b.trim().parse().ok()?,
    })
}

fn parse_pairs(raw: Option<Vec<String>>) -> Result<Vec<proto::RowPair>, CliError> {
    raw.unwrap_or_default()
        .iter()
        .map(|p| {
            parse_pair(p).ok_or_else(|| {
                CliError::local(format!(
                    "--pairs: expected SOURCE_ROW:TARGET_ROW, got '{p}'"
                ))
            })
        })
        .collect()
}

fn method_name(raw: i32) -> &'static str {
    method_from_proto(raw).map_or("unspecified", Named::name)
}

/// A bound `NAME=LO:HI` (the server checks the name, finiteness and `lo < hi`).
pub(super) fn parse_bound_spec(raw: &str) -> Option<proto::ColumnBound> {
    let (name, range) = raw.split_once('=')?;
    let (lo, hi) = range.split_once(':')?;
    let name = name.trim();
    (!name.is_empty()).then_some(())?;
    Some(proto::ColumnBound {
        column: name.to_string(),
        lo: lo.trim().parse().ok()?,
        hi: hi.trim().parse().ok()?,
        origin: String::new(),
    })
}

/// `--bound NAME=LO:HI`.
fn parse_bound(raw: &str) -> Result<proto::ColumnBound, CliError> {
    parse_bound_spec(raw).ok_or_else(|| {
        CliError::local(format!(
            "--bound: expected NAME=LO:HI (for example q1=-2.6:2.6), got '{raw}'"
        ))
    })
}

/// `SignSearchOptions` when either option is given (else the server's defaults).
pub(super) fn search_options(
    rows: Option<u32>,
    seed: Option<u64>,
) -> Option<proto::SignSearchOptions> {
    (rows.is_some() || seed.is_some()).then(|| proto::SignSearchOptions {
        max_rows: rows.unwrap_or(0),
        seed: seed.unwrap_or(0),
    })
}

/// The LPA options of a fit: set for `--method lpa` or when any LPA flag is given (the
/// server refuses them for other methods, naming the field).
pub(super) fn lpa_options(
    method: Method,
    a: &super::LpaArgs,
) -> Result<Option<proto::LpaOptions>, CliError> {
    let any = a.clusters.is_some()
        || a.max_clusters.is_some()
        || a.min_cluster_rows.is_some()
        || a.lpa_seed.is_some()
        || a.holdout_fraction.is_some()
        || a.skip_holdout;
    if method != Method::Lpa && !any {
        return Ok(None);
    }
    let clusters = match a.clusters.as_deref() {
        None | Some("auto") => 0,
        Some(k) => match k.parse::<u32>() {
            Ok(k) if k >= 1 => k,
            _ => {
                return Err(CliError::local(format!(
                    "--clusters: expected a count >= 1 or auto, got '{k}'"
                )));
            }
        },
    };
    Ok(Some(proto::LpaOptions {
        clusters,
        auto_max_clusters: a.max_clusters.unwrap_or(0),
        min_cluster_rows: a.min_cluster_rows.unwrap_or(0),
        seed: a.lpa_seed.unwrap_or(0),
        holdout_fraction: a.holdout_fraction.unwrap_or(0.0),
        skip_holdout: a.skip_holdout,
    }))
}

fn sign_policy_name(raw: i32) -> &'static str {
    sign_policy_from_proto(raw)
        .ok()
        .flatten()
        .map_or("unspecified", SignPolicy::name)
}

/// The JSON printed by `fit` and `show`.
fn fitted_json(f: &proto::FittedAlignment) -> Value {
    let ev = |s: &Option<proto::AlignmentSide>| s.as_ref().map(|s| s.explained_variance);
    let ds = |s: &Option<proto::AlignmentSide>| s.as_ref().map(|s| s.dataset_id.clone());
    json!({
        "id": f.id,
        "method": method_name(f.method),
        "latent_dim": f.latent_dim,
        "train_mse": f.train_mse,
        "explained_variance": { "source": ev(&f.source), "target": ev(&f.target) },
        "sign_policy": (!f.signs.is_empty()).then(|| sign_policy_name(f.sign_policy)),
        "signs": f.signs,
        "sign_search": f.sign_search.as_ref().map(sign_search_json),
        "source": ds(&f.source),
        "target": ds(&f.target),
        "created_at": f.created_at,
        "solver": f.solver.as_ref().map(|r| json!({
            "status": r.status,
            "iterations": r.iterations,
            "objective": r.objective,
            "unconstrained_objective": r.unconstrained_objective,
            "max_violation": r.max_violation,
            "solve_ms": r.solve_ms,
            "constraints": r.constraints,
            "rounds": r.rounds,
            "zeros": r.zeros,
        })),
        "constraints": f.constraints.as_ref().map(|c| json!({
            "bounds": c.bounds.iter().map(|b| json!({
                "column": b.column, "lo": b.lo, "hi": b.hi, "origin": b.origin,
            })).collect::<Vec<_>>(),
            "l1": c.l1,
            "bounds_from_target_margin": c.bounds_from_target_margin,
            "bounds_from_robot": c.bounds_from_robot,
            "guarantee": c.guarantee,
        })),
        "lpa": f.lpa.as_ref().map(|l| json!({
            "clusters": l.clusters,
            "clusters_auto": l.clusters_auto,
            "cluster_rows": l.cluster_rows,
            "cluster_latent_dims": l.locals.iter().map(|m| m.latent_dim).collect::<Vec<_>>(),
            "cluster_ridges": l.locals.iter().map(|m| m.ridge).collect::<Vec<_>>(),
            "min_cluster_rows": l.min_cluster_rows,
            "seed": l.seed,
            "mixture_rows": l.mixture_rows,
            "em_iterations": l.em_iterations,
            "em_converged": l.em_converged,
            "train_mse": l.train_mse,
            "holdout_fraction": l.holdout_fraction,
            "holdout_rows": l.holdout_rows,
            "holdout_mse": l.holdout_mse,
            "holdout_direct_mse": l.holdout_direct_mse,
            "holdout_note": (!l.holdout_note.is_empty()).then_some(&l.holdout_note),
            "candidates": l.candidates.iter().map(|c| json!({
                "clusters": c.clusters,
                "holdout_mse": c.holdout_mse,
                "reason": (!c.reason.is_empty()).then_some(&c.reason),
            })).collect::<Vec<_>>(),
            "rule": (!l.rule.is_empty()).then_some(&l.rule),
            "rule_description": (!l.rule_description.is_empty()).then_some(&l.rule_description),
        })),
    })
}

pub async fn run(opts: &ClientOpts, action: AlignAction) -> Result<(), CliError> {
    match action {
        AlignAction::Fit {
            source,
            target,
            method,
            latent_dim,
            source_columns,
            target_columns,
            sign_policy,
            target_outputs,
            search_rows,
            search_seed,
            pairs,
            ridge,
            bounds,
            bounds_from_target,
            bounds_from_robot,
            l1,
            lpa,
        } => {
            let lpa = lpa_options(method, &lpa)?;
            let method = proto::AlignmentMethod::from(method);
            // Unnamed: the server's default (pairs with --pairs, else search).
            let sign_policy = sign_policy.map_or(proto::SignPolicy::Unspecified, Into::into);
            let request = proto::FitAlignmentRequest {
                source_dataset_id: source,
                target_dataset_id: target,
                source_columns: selection(source_columns),
                target_columns: selection(target_columns),
                method: method as i32,
                latent_dim: parse_latent_dim(&latent_dim)?,
                ridge,
                sign_policy: sign_policy as i32,
                pairs: parse_pairs(pairs)?,
                bounds: bounds
                    .iter()
                    .map(|b| parse_bound(b))
                    .collect::<Result<_, _>>()?,
                bounds_from_target_margin: bounds_from_target,
                bounds_from_robot: bounds_from_robot.unwrap_or_default(),
                l1,
                target_outputs: selection(target_outputs),
                sign_search: search_options(search_rows, search_seed),
                lpa,
            };
            let fitted = client(opts).await?.fit(request).await?.into_inner();
            print_fitted(opts, &fitted);
            Ok(())
        }
        AlignAction::Sweep {
            source,
            target,
            method,
            max_dim,
            latent_dim,
            lpa,
            source_columns,
            target_columns,
        } => {
            if !matches!(method, Method::Direct | Method::Lpa) {
                return Err(CliError::local(
                    "--method: a sweep needs paired rows; use direct or lpa",
                ));
            }
            if lpa.skip_holdout {
                return Err(CliError::local(
                    "--skip-holdout: a sweep is a held-out error",
                ));
            }
            let lpa = lpa_options(method, &lpa)?;
            let response = client(opts)
                .await?
                .sweep(proto::SweepRequest {
                    source_dataset_id: source,
                    target_dataset_id: target,
                    source_columns: selection(source_columns),
                    target_columns: selection(target_columns),
                    method: proto::AlignmentMethod::from(method) as i32,
                    max_dim: max_dim.unwrap_or(0),
                    latent_dim: latent_dim.unwrap_or(0),
                    lpa,
                    ..Default::default()
                })
                .await?
                .into_inner();
            if opts.json {
                println!("{}", sweep_json(&response));
            } else if response.sweep_over.is_empty() {
                println!("{:>4}  held-out mse", "J");
                for p in &response.points {
                    println!("{:>4}  {:.6e}", p.latent_dim, p.mse);
                }
                println!(
                    "suggested J = {} (rule {}: {})",
                    response.suggested_latent_dim, response.rule, response.rule_description
                );
                if let Some(note) = sweep_note(&response) {
                    println!("{note}");
                }
            } else {
                println!(
                    "{:>4} {:>4}  held-out mse (lpa)  held-out mse (direct)",
                    "K", "J"
                );
                for p in &response.points {
                    println!(
                        "{:>4} {:>4}  {:>17.6e}  {:>21.6e}",
                        p.clusters,
                        p.latent_dim,
                        p.mse,
                        p.direct_mse.unwrap_or(f64::NAN)
                    );
                }
                for s in &response.skipped {
                    println!("skipped K = {}: {}", s.clusters, s.reason);
                }
                if response.sweep_over == "clusters" {
                    println!(
                        "suggested K = {} at J = {} (rule {}: {})",
                        response.suggested_clusters,
                        response.suggested_latent_dim,
                        response.rule,
                        response.rule_description
                    );
                } else {
                    println!(
                        "suggested J = {} at K = {} (rule {}: {})",
                        response.suggested_latent_dim,
                        response.suggested_clusters,
                        response.rule,
                        response.rule_description
                    );
                }
            }
            Ok(())
        }
        AlignAction::Transform {
            id,
            dataset,
            input,
            columns,
            output,
            store_as,
            inverse,
        } => {
            let from = match (dataset, input) {
                (Some(d), _) => TransformInput::Dataset(d),
                (None, Some(path)) => TransformInput::File { path, columns },
                (None, None) => return Err(CliError::local("give --dataset or --input")),
            };
            transform(opts, id, from, output, store_as, inverse).await
        }
        AlignAction::Show { id } => {
            let fitted = client(opts)
                .await?
                .get(proto::GetAlignmentRequest { id })
                .await?
                .into_inner();
            print_fitted(opts, &fitted);
            Ok(())
        }
        AlignAction::List => {
            let c = client(opts).await?;
            let all = collect_pages(|page_token| {
                let mut c = c.clone();
                async move {
                    let page = c
                        .list(proto::ListAlignmentsRequest {
                            page_size: 100,
                            page_token,
                        })
                        .await?
                        .into_inner();
                    Ok((page.alignments, page.next_page_token))
                }
            })
            .await?;
            if opts.json {
                let items: Vec<Value> = all
                    .iter()
                    .map(|a| {
                        json!({
                            "id": a.id,
                            "method": method_name(a.method),
                            "latent_dim": a.latent_dim,
                            "source": a.source_dataset_id,
                            "target": a.target_dataset_id,
                            "train_mse": a.train_mse,
                            "created_at": a.created_at,
                        })
                    })
                    .collect();
                println!("{}", json!({ "alignments": items }));
            } else if all.is_empty() {
                println!("no alignments");
            } else {
                for a in &all {
                    println!(
                        "{}  {:<6} J={:<3} {} -> {}",
                        a.id,
                        method_name(a.method),
                        a.latent_dim,
                        a.source_dataset_id,
                        a.target_dataset_id
                    );
                }
            }
            Ok(())
        }
        AlignAction::Delete { id } => {
            client(opts)
                .await?
                .delete(proto::DeleteAlignmentRequest { id: id.clone() })
                .await?;
            report_deleted(opts, &id);
            Ok(())
        }
        AlignAction::Export { id, output } => {
            let data = client(opts)
                .await?
                .export(proto::ExportAlignmentRequest { id: id.clone() })
                .await?
                .into_inner()
                .data;
            write_export(opts, &id, &data, "mantra.v1.FittedAlignment", &output)
        }
    }
}

fn print_fitted(opts: &ClientOpts, f: &proto::FittedAlignment) {
    if opts.json {
        println!("{}", fitted_json(f));
    } else {
        println!("id:         {}", f.id);
        println!("method:     {}", method_name(f.method));
        println!("latent dim: {}", f.latent_dim);
        match f.train_mse {
            Some(m) => println!("train mse:  {m:.6e} (target standardized units)"),
            None => println!("train mse:  n/a (no pairs)"),
        }
        if !f.signs.is_empty() {
            println!(
                "signs:      {:?} ({})",
                f.signs,
                sign_policy_name(f.sign_policy)
            );
        }
        if let Some(r) = &f.sign_search {
            let outputs = if r.target_outputs.is_empty() {
                String::new()
            } else {
                format!(" of {}", r.target_outputs.join(", "))
            };
            println!(
                "search:     {} {}{outputs}, {} patterns on {} source and {} target rows (seed {})",
                r.search, r.criterion, r.patterns_evaluated, r.source_rows, r.target_rows, r.seed
            );
            println!("score:      {:.6e}", r.score);
            println!(
                "runner-up:  {:.6e} with signs {:?}; margin {:.3e} ({:.1} % of the runner-up)",
                r.runner_up_score,
                r.runner_up_signs,
                r.margin,
                100.0 * r.relative_margin
            );
        }
        if let Some(r) = &f.solver {
            println!(
                "solver:     {} in {} iterations, {:.1} ms; objective {:.6e} (unconstrained \
                 {:.6e}); max violation {:.1e}; {} bound rows",
                r.status,
                r.iterations,
                r.solve_ms,
                r.objective,
                r.unconstrained_objective,
                r.max_violation,
                r.constraints
            );
        }
        if let Some(l) = &f.lpa {
            println!(
                "clusters:   K = {}{}; rows {:?}; local J {:?}",
                l.clusters,
                if l.clusters_auto { " (auto)" } else { "" },
                l.cluster_rows,
                l.locals.iter().map(|m| m.latent_dim).collect::<Vec<_>>()
            );
            println!(
                "mixture:    EM {} iterations on {} rows ({}), seed {}",
                l.em_iterations,
                l.mixture_rows,
                if l.em_converged {
                    "converged"
                } else {
                    "iteration cap"
                },
                l.seed
            );
            match (l.holdout_mse, l.holdout_direct_mse) {
                (Some(h), Some(d)) => println!(
                    "held-out:   {h:.6e} lpa, {d:.6e} direct, on the last {} rows ({} %), both \
                     fitted on the rows before",
                    l.holdout_rows,
                    100.0 * l.holdout_fraction.unwrap_or(0.0)
                ),
                _ => println!("held-out:   n/a ({})", l.holdout_note),
            }
            for c in &l.candidates {
                match c.holdout_mse {
                    Some(m) => println!("  K = {:>2}: held-out {m:.6e}", c.clusters),
                    None => println!("  K = {:>2}: skipped, {}", c.clusters, c.reason),
                }
            }
            if !l.rule.is_empty() {
                println!("rule:       {}: {}", l.rule, l.rule_description);
            }
        }
    }
}

/// Where `align transform` takes its rows from.
enum TransformInput {
    /// A stored data set, transformed on the server (streamed back, or stored).
    Dataset(String),
    /// A local file, sent in blocks of inline rows.
    File {
        path: PathBuf,
        columns: Option<Vec<String>>,
    },
}

/// Rows per inline Transform request: well under the message limit for any width.
const TRANSFORM_BATCH_ROWS: usize = 20_000;

async fn transform(
    opts: &ClientOpts,
    id: String,
    from: TransformInput,
    output: Option<PathBuf>,
    store_as: Option<String>,
    inverse: bool,
) -> Result<(), CliError> {
    // The rows are never computed to be thrown away: without -o or --store-as they go to
    // standard output, as CSV.
    let output = match (output, &store_as) {
        (Some(path), _) => Some(path),
        (None, Some(_)) => None,
        (None, None) => Some(PathBuf::from("-")),
    };
    let to_stdout = output.as_deref().is_some_and(is_stdout);
    if opts.json && to_stdout {
        return Err(CliError::local(
            "--json prints one JSON object on standard output; give -o a file or --store-as",
        ));
    }
    let mut c = client(opts).await?;
    let mut writer: Option<CsvWriter> = None;
    let (mut rows, mut cols, mut dataset_id) = (0u64, 0usize, None);
    let mut write_block =
        |m: proto::TransformResponse, writer: &mut Option<CsvWriter>| -> Result<(), CliError> {
            if writer.is_none() && !m.columns.is_empty() {
                cols = m.columns.len();
                if let Some(path) = &output {
                    let names: Vec<String> = m.columns.iter().map(|c| c.name.clone()).collect();
                    *writer = Some(CsvWriter::create(path, &names)?);
                }
            }
            if let Some(w) = writer.as_mut() {
                w.write_values(&decode_f64s(&m.data)?)?;
            }
            rows += m.rows;
            if let Some(info) = m.stored {
                dataset_id = Some(info.id);
            }
            Ok(())
        };
    match from {
        TransformInput::Dataset(dataset) => {
            let mut stream = c
                .transform(proto::TransformRequest {
                    alignment_id: id,
                    input: Some(proto::transform_request::Input::DatasetId(dataset)),
                    inverse,
                    store_as: store_as.unwrap_or_default(),
                })
                .await?
                .into_inner();
            while let Some(m) = stream.message().await? {
                write_block(m, &mut writer)?;
            }
        }
        TransformInput::File { path, columns } => {
            let fitted = c
                .get(proto::GetAlignmentRequest { id: id.clone() })
                .await?
                .into_inner();
            let side = if inverse {
                &fitted.target
            } else {
                &fitted.source
            };
            let wanted: Vec<String> = side
                .as_ref()
                .map(|s| s.columns.iter().map(|c| c.name.clone()).collect())
                .unwrap_or_default();
            let mut source = open_matrix(
                &path,
                ReadOptions {
                    columns,
                    default_columns: Some(wanted.clone()),
                    ..Default::default()
                },
            )?;
            let file_cols = source.column_names().to_vec();
            let pick = pick_columns(&path, &file_cols, &wanted, &format!("alignment {id} maps"))?;
            let other = if inverse {
                &fitted.source
            } else {
                &fitted.target
            };
            let width = pick
                .len()
                .max(other.as_ref().map_or(1, |s| s.columns.len()))
                .max(1);
            let batch = TRANSFORM_BATCH_ROWS.min((MAX_MESSAGE_BYTES / 4 / (8 * width)).max(1));
            let mut block = Vec::new();
            loop {
                block.clear();
                let n = source.read_rows(batch, &mut block)?;
                if n == 0 {
                    break;
                }
                let x: Vec<f64> = block
                    .chunks_exact(file_cols.len())
                    .flat_map(|row| pick.iter().map(move |&i| row[i]))
                    .collect();
                let mut stream = c
                    .transform(proto::TransformRequest {
                        alignment_id: id.clone(),
                        input: Some(proto::transform_request::Input::Rows(proto::Matrix {
                            rows: n as u32,
                            cols: pick.len() as u32,
                            data: crate::codec::encode_f64s(&x),
                        })),
                        inverse,
                        store_as: String::new(),
                    })
                    .await?
                    .into_inner();
                while let Some(m) = stream.message().await? {
                    write_block(m, &mut writer)?;
                }
            }
            if rows == 0 {
                return Err(CliError::local(format!(
                    "{} has no rows to transfer",
                    path.display()
                )));
            }
        }
    }
    if let Some(w) = writer {
        w.finish()?;
    }
    if opts.json {
        println!(
            "{}",
            json!({ "rows": rows, "cols": cols, "dataset_id": dataset_id, "output": output.map(|p| p.display().to_string()) })
        );
    } else {
        // With the rows on standard output, the summary goes to standard error.
        let say = |line: String| {
            if to_stdout {
                eprintln!("{line}");
            } else {
                println!("{line}");
            }
        };
        say(format!("transferred {rows} rows × {cols} columns"));
        if let Some(path) = output.as_ref().filter(|p| !is_stdout(p)) {
            say(format!("wrote {}", path.display()));
        }
        if let Some(id) = &dataset_id {
            say(format!("stored as {id}"));
        }
    }
    Ok(())
}
