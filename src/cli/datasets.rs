//! `mantra dataset …`: upload, list, show, download, delete, resample, resample-common, derive.

use super::client::{CliError, collect_pages, dataset_client, report_deleted};
use super::files::{CsvWriter, ReadOptions, RowSource, open_matrix};
use super::progress::Progress;
use super::{ClientOpts, DatasetAction, RateOf};
use crate::codec::{decode_f64s, encode_f64s};
use crate::dataset::Role;
use crate::ingest::STORE_CHUNK_BYTES;
use crate::proto::{self, upload_request::Kind};
use crate::wire::role_to_proto;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

pub async fn run(opts: &ClientOpts, action: DatasetAction) -> Result<(), CliError> {
    match action {
        DatasetAction::Upload {
            file,
            name,
            robot,
            sample_rate,
            columns,
            roles,
            roles_file,
            delimiter,
        } => {
            let mut given = roles;
            if let Some(path) = roles_file {
                given.extend(read_roles_file(&path)?);
            }
            let roles = parse_roles(&given)?;
            let options = ReadOptions {
                columns,
                delimiter,
                ..Default::default()
            };
            upload(opts, file, name, robot, sample_rate, options, roles).await
        }
        DatasetAction::List { page_size } => list(opts, page_size).await,
        DatasetAction::Show { id } => {
            let mut client = dataset_client(opts).await?;
            let info = client
                .get(proto::GetDatasetRequest { id })
                .await?
                .into_inner();
            print_info(opts, &info);
            Ok(())
        }
        DatasetAction::Download { id, output } => download(opts, id, &output).await,
        DatasetAction::Resample {
            id,
            rate,
            like,
            name,
        } => {
            use proto::resample_dataset_request::Grid;
            let grid = match (rate, like) {
                (Some(r), _) => Grid::RateHz(r),
                (None, Some(l)) => Grid::LikeDatasetId(l),
                (None, None) => return Err(CliError::local("give --rate or --like")),
            };
            let mut client = dataset_client(opts).await?;
            let reply = client
                .resample(proto::ResampleDatasetRequest {
                    id,
                    grid: Some(grid),
                    name,
                })
                .await?
                .into_inner();
            print_resampled(opts, &reply)
        }
        DatasetAction::ResampleCommon {
            first,
            second,
            rate,
            rate_of,
            names,
        } => resample_common(opts, first, second, rate, rate_of, names).await,
        DatasetAction::Derive {
            id,
            store_as,
            columns,
            smoothing,
            keep_positions,
            only_derived,
        } => {
            let mut client = dataset_client(opts).await?;
            let columns = match columns {
                None => Vec::new(),
                Some(names) => expand_role_aliases(&mut client, &id, names).await?,
            };
            use crate::linalg::Smoothing;
            use proto::SmoothingMethod as M;
            let (method, noise_std, smoothing_lambda) = match smoothing.0 {
                None => (M::None, 0.0, 0.0),
                Some(Smoothing::Gcv) => (M::Gcv, 0.0, 0.0),
                Some(Smoothing::NoiseStd(s)) => (M::Noise, s, 0.0),
                Some(Smoothing::Lambda(l)) => (M::Lambda, 0.0, l),
            };
            let reply = client
                .derive(proto::DeriveRequest {
                    id,
                    columns,
                    method: method as i32,
                    noise_std,
                    smoothing_lambda,
                    keep_recorded_positions: keep_positions,
                    drop_other_columns: only_derived,
                    name: store_as,
                })
                .await?
                .into_inner();
            print_derived(opts, &reply, &smoothing)
        }
        DatasetAction::Import(args) => super::bag::run(opts, args).await,
        DatasetAction::Slice(args) => super::slice::run(opts, args).await,
        DatasetAction::Delete { id } => {
            let mut client = dataset_client(opts).await?;
            client
                .delete(proto::DeleteDatasetRequest { id: id.clone() })
                .await?;
            report_deleted(opts, &id);
            Ok(())
        }
    }
}

/// The JSON form of a data set's metadata, shared by every command that prints one.
pub fn info_json(info: &proto::DatasetInfo) -> Value {
    let columns: Vec<Value> = info
        .columns
        .iter()
        .map(|c| {
            let role = crate::wire::role_from_proto(c.role, "role")
                .ok()
                .flatten()
                .unwrap_or(Role::Other);
            let mut col = json!({ "name": c.name, "role": role.as_str() });
            if let Some(j) = c.joint_index {
                col["joint_index"] = json!(j);
            }
            col
        })
        .collect();
    json!({
        "id": info.id,
        "name": info.name,
        "robot": info.robot,
        "sample_rate_hz": info.sample_rate_hz,
        "rows": info.rows,
        "cols": info.cols,
        "byte_size": info.byte_size,
        "sha256": info.sha256,
        "created_at": info.created_at,
        "columns": columns,
        "warnings": info.warnings,
    })
}

/// Roles set by the user: column name → role and optional joint number.
pub type RoleOverrides = Vec<(String, Role, Option<u32>)>;

/// Parses `NAME=ROLE[:JOINT]` entries (`--roles`, `--roles-file`).
fn parse_roles(entries: &[String]) -> Result<RoleOverrides, CliError> {
    let mut out: RoleOverrides = Vec::new();
    for entry in entries.iter().map(|e| e.trim()).filter(|e| !e.is_empty()) {
        let bad = |why: &str| CliError::local(format!("--roles '{entry}': {why}"));
        let (name, spec) = entry
            .rsplit_once('=')
            .ok_or_else(|| bad("write NAME=ROLE or NAME=ROLE:JOINT"))?;
        let (role_text, joint) = match spec.split_once(':') {
            Some((r, j)) => {
                let joint: u32 = j
                    .trim()
                    .parse()
                    .ok()
                    .filter(|&j| j >= 1)
                    .ok_or_else(|| bad("the joint number must be an integer ≥ 1"))?;
                (r, Some(joint))
            }
            None => (spec, None),
        };
        let role_text = role_text.trim();
        let role = match role_text {
            "t" => Some(Role::Time),
            other => Role::parse_alias(other),
        }
        .ok_or_else(|| {
            bad(&format!(
                "unknown role '{role_text}'; choose time, q, dq, ddq, tau, ee, other or one of {}",
                Role::ALL.map(Role::as_str).join(", ")
            ))
        })?;
        if joint.is_some() && !role.is_joint() {
            return Err(bad("only joint roles take a joint number"));
        }
        let name = name.trim().to_owned();
        if out.iter().any(|(n, ..)| *n == name) {
            return Err(bad("the column is given twice"));
        }
        out.push((name, role, joint));
    }
    Ok(out)
}

/// The entries of a roles file: `NAME=ROLE[:JOINT]` per line or comma-separated, `#` comments.
fn read_roles_file(path: &Path) -> Result<Vec<String>, CliError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| CliError::local(format!("cannot read {}: {e}", path.display())))?;
    Ok(text
        .lines()
        .map(|l| l.split('#').next().unwrap_or(""))
        .flat_map(|l| l.split(','))
        .map(|e| e.trim().to_owned())
        .filter(|e| !e.is_empty())
        .collect())
}

/// The columns of each role, one line per role present, in the order of `Role::ALL`. A joint
/// column whose number is not the one its name ends in shows it: `q0→1`.
fn role_lines(info: &proto::DatasetInfo) -> Vec<String> {
    let mut lines = Vec::new();
    for role in Role::ALL {
        let names: Vec<String> = info
            .columns
            .iter()
            .filter(|c| {
                crate::wire::role_from_proto(c.role, "role")
                    .ok()
                    .flatten()
                    .unwrap_or(Role::Other)
                    == role
            })
            .map(|c| match c.joint_index {
                Some(j) if !c.name.ends_with(&j.to_string()) => format!("{}→{j}", c.name),
                _ => c.name.clone(),
            })
            .collect();
        if !names.is_empty() {
            lines.push(format!(
                "{} ({}): {}",
                role.as_str(),
                names.len(),
                names.join(", ")
            ));
        }
    }
    lines
}

/// The human form of a data set's metadata (or its JSON with `--json`), with every column's
/// role, and the upload's warnings on stderr.
pub fn print_info(opts: &ClientOpts, info: &proto::DatasetInfo) {
    if opts.json {
        println!("{}", info_json(info));
    } else {
        println!("id:          {}", info.id);
        println!("name:        {}", info.name);
        println!("robot:       {}", info.robot);
        println!("sample rate: {} Hz", info.sample_rate_hz);
        println!("shape:       {} × {}", info.rows, info.cols);
        println!(
            "size:        {} bytes, sha256 {}",
            info.byte_size, info.sha256
        );
        println!("created:     {}", info.created_at);
        for (i, line) in role_lines(info).iter().enumerate() {
            let label = if i == 0 { "columns:" } else { "" };
            println!("{label:<12} {line}");
        }
    }
    for w in &info.warnings {
        eprintln!("warning: {w}");
    }
}

fn missing(what: &str) -> CliError {
    CliError::local(format!("the server's reply has no {what}"))
}

fn lost_json(loss: Option<&proto::ResampleLoss>) -> Value {
    let l = loss.copied().unwrap_or_default();
    json!({ "before": l.rows_before, "after": l.rows_after })
}

/// "lost 0 rows before and 1 after" style text, empty when nothing was lost.
fn lost_text(loss: Option<&proto::ResampleLoss>) -> Option<String> {
    let l = loss.copied().unwrap_or_default();
    (l.rows_before + l.rows_after > 0).then(|| {
        format!(
            "{} input row(s) before the grid's first time and {} after its last were not kept",
            l.rows_before, l.rows_after
        )
    })
}

fn print_resampled(opts: &ClientOpts, reply: &proto::ResampleResponse) -> Result<(), CliError> {
    let info = reply.dataset.as_ref().ok_or_else(|| missing("data set"))?;
    if opts.json {
        let mut v = info_json(info);
        v["lost"] = lost_json(reply.loss.as_ref());
        v["clipped"] = json!(reply.clipped_grid_points);
        println!("{v}");
    } else {
        print_info(opts, info);
        if let Some(text) = lost_text(reply.loss.as_ref()) {
            println!("lost:        {text}");
        }
        if reply.clipped_grid_points > 0 {
            println!(
                "clipped:     {} grid time(s) outside the data's time range",
                reply.clipped_grid_points
            );
        }
    }
    Ok(())
}

/// Replaces each entry of `names` that is a role alias (`q`, `dq`, `ddq`, `tau`, `ee` or a
/// full role name) and not itself a column name by the data set's columns of that role.
async fn expand_role_aliases(
    client: &mut crate::proto::dataset_service_client::DatasetServiceClient<
        crate::transport::ClientChannel,
    >,
    id: &str,
    names: Vec<String>,
) -> Result<Vec<String>, CliError> {
    if names.iter().all(|n| Role::parse_alias(n).is_none()) {
        return Ok(names);
    }
    let info = client
        .get(proto::GetDatasetRequest { id: id.to_owned() })
        .await?
        .into_inner();
    let role_of = |c: &proto::Column| crate::wire::role_from_proto(c.role, "role");
    let mut out = Vec::new();
    for name in names {
        match Role::parse_alias(&name) {
            Some(role) if !info.columns.iter().any(|c| c.name == name) => {
                let matching: Vec<String> = info
                    .columns
                    .iter()
                    .filter(|c| matches!(role_of(c), Ok(Some(r)) if r == role))
                    .map(|c| c.name.clone())
                    .collect();
                if matching.is_empty() {
                    return Err(CliError::local(format!(
                        "--columns {name}: data set {id} has no column of role {}",
                        role.as_str()
                    )));
                }
                out.extend(matching);
            }
            _ => out.push(name),
        }
    }
    Ok(out)
}

/// Each derived column's smoothing, as `--json` prints it.
pub fn derived_json(reply: &proto::DeriveResponse) -> Value {
    reply
        .columns
        .iter()
        .map(|c| {
            json!({
                "column": c.column,
                "velocity_column": c.velocity_column,
                "acceleration_column": c.acceleration_column,
                "lambda": c.smoothing_lambda,
                "gcv_score": c.gcv_score,
                "degrees_of_freedom": c.degrees_of_freedom,
                "residual_std": c.residual_std,
                "rms_residual": c.rms_residual,
                "at_search_bound": c.at_search_bound,
            })
        })
        .collect()
}

fn print_derived(
    opts: &ClientOpts,
    reply: &proto::DeriveResponse,
    smoothing: &super::SmoothingArg,
) -> Result<(), CliError> {
    let info = reply.dataset.as_ref().ok_or_else(|| missing("data set"))?;
    if opts.json {
        let mut v = info_json(info);
        v["smoothing"] = json!(smoothing.to_string());
        v["derived"] = derived_json(reply);
        println!("{v}");
    } else {
        print_info(opts, info);
        println!("smoothing:   {smoothing}");
        for c in &reply.columns {
            let extra = match (c.gcv_score, c.residual_std) {
                (Some(g), Some(r)) => format!(
                    ", λ {:.4e}, GCV {g:.4e}, {:.1} degrees of freedom, residual std {r:.3e}{}",
                    c.smoothing_lambda,
                    c.degrees_of_freedom,
                    if c.at_search_bound {
                        " (at the end of the search range)"
                    } else {
                        ""
                    }
                ),
                _ => String::new(),
            };
            println!(
                "  {} -> {}, {}{extra}",
                c.column, c.velocity_column, c.acceleration_column
            );
        }
    }
    Ok(())
}

async fn resample_common(
    opts: &ClientOpts,
    first_dataset_id: String,
    second_dataset_id: String,
    rate: Option<f64>,
    rate_of: Option<RateOf>,
    names: Option<Vec<String>>,
) -> Result<(), CliError> {
    let (first_name, second_name) = match names.as_deref() {
        None => (String::new(), String::new()),
        Some([a, b]) => (a.clone(), b.clone()),
        Some(other) => {
            return Err(CliError::local(format!(
                "--names takes two names, FIRST,SECOND; got {}",
                other.len()
            )));
        }
    };
    let rate_of = match rate_of {
        None => "",
        Some(RateOf::First) => "first",
        Some(RateOf::Second) => "second",
    };
    let mut client = dataset_client(opts).await?;
    let reply = client
        .resample_common(proto::ResampleCommonRequest {
            first_dataset_id,
            second_dataset_id,
            rate_hz: rate.unwrap_or(0.0),
            rate_of: rate_of.into(),
            first_name,
            second_name,
        })
        .await?
        .into_inner();
    let first = reply
        .first
        .as_ref()
        .ok_or_else(|| missing("first data set"))?;
    let second = reply
        .second
        .as_ref()
        .ok_or_else(|| missing("second data set"))?;
    if opts.json {
        println!(
            "{}",
            json!({
                "first": info_json(first),
                "second": info_json(second),
                "start_s": reply.start_s,
                "end_s": reply.end_s,
                "rate_hz": reply.rate_hz,
                "rows": first.rows,
                "first_lost": lost_json(reply.first_loss.as_ref()),
                "second_lost": lost_json(reply.second_loss.as_ref()),
            })
        );
    } else {
        println!(
            "grid:   {} rows at {} Hz on [{}, {}] s",
            first.rows, reply.rate_hz, reply.start_s, reply.end_s
        );
        for (label, info, loss) in [
            ("first: ", first, reply.first_loss.as_ref()),
            ("second:", second, reply.second_loss.as_ref()),
        ] {
            println!(
                "{label} {} ({}) {} × {}",
                info.id, info.name, info.rows, info.cols
            );
            if let Some(text) = lost_text(loss) {
                println!("        {text}");
            }
        }
    }
    Ok(())
}

async fn upload(
    opts: &ClientOpts,
    file: PathBuf,
    name: String,
    robot: String,
    sample_rate_hz: f64,
    options: ReadOptions,
    roles: RoleOverrides,
) -> Result<(), CliError> {
    let source = open_matrix(&file, options)?;
    for (name, ..) in &roles {
        if !source.column_names().contains(name) {
            return Err(CliError::local(format!(
                "--roles names '{name}', which is not a column of {} (its columns: {})",
                file.display(),
                source.column_names().join(", ")
            )));
        }
    }
    let file_bytes = std::fs::metadata(&file).map(|m| m.len()).unwrap_or(0);
    let info = upload_source_with_roles(
        opts,
        source,
        UploadMeta {
            name,
            robot,
            sample_rate_hz,
            roles,
        },
        file_bytes,
    )
    .await?;
    print_info(opts, &info);
    Ok(())
}

/// What an upload names besides its rows.
pub struct UploadMeta {
    pub name: String,
    pub robot: String,
    pub sample_rate_hz: f64,
    /// Roles set explicitly; the server infers the others from the names.
    pub roles: RoleOverrides,
}

/// Uploads every row of `source` as a new data set; `total_bytes` sizes the progress display
/// (in the units of [`RowSource::position`]).
pub async fn upload_source(
    opts: &ClientOpts,
    source: Box<dyn RowSource>,
    name: String,
    robot: String,
    sample_rate_hz: f64,
    total_bytes: u64,
) -> Result<proto::DatasetInfo, CliError> {
    let meta = UploadMeta {
        name,
        robot,
        sample_rate_hz,
        roles: Vec::new(),
    };
    upload_source_with_roles(opts, source, meta, total_bytes).await
}

/// [`upload_source`] with roles set explicitly. The reply's `warnings` are the source's (a
/// dropped index column) and then the server's (what it guessed about the roles).
pub async fn upload_source_with_roles(
    opts: &ClientOpts,
    source: Box<dyn RowSource>,
    meta: UploadMeta,
    total_bytes: u64,
) -> Result<proto::DatasetInfo, CliError> {
    let columns = source
        .column_names()
        .iter()
        .map(|n| match meta.roles.iter().find(|(name, ..)| name == n) {
            Some(&(_, role, joint_index)) => proto::Column {
                name: n.clone(),
                role: role_to_proto(role) as i32,
                joint_index,
            },
            // Unset: the server infers it, for the whole header at once.
            None => proto::Column {
                name: n.clone(),
                ..Default::default()
            },
        })
        .collect();
    let header = proto::UploadHeader {
        name: meta.name,
        robot: meta.robot,
        sample_rate_hz: meta.sample_rate_hz,
        columns,
    };
    let source_warnings = source.warnings();
    let mut client = dataset_client(opts).await?;
    let (tx, rx) = mpsc::channel(4);
    let producer = tokio::task::spawn_blocking(move || send_rows(source, header, tx, total_bytes));
    let (response, produced) = tokio::join!(client.upload(ReceiverStream::new(rx)), producer);
    produced.map_err(|e| CliError::local(format!("reader thread failed: {e}")))??;
    let mut info = response?.into_inner();
    info.warnings.splice(0..0, source_warnings);
    Ok(info)
}

/// Reads the file in blocks under the message limit and sends them. On a read error it
/// sends an empty message, which makes the server abandon the upload, so a bad file never
/// leaves a truncated data set behind.
fn send_rows(
    mut source: Box<dyn RowSource>,
    header: proto::UploadHeader,
    tx: mpsc::Sender<proto::UploadRequest>,
    file_bytes: u64,
) -> Result<(), CliError> {
    let send = |kind| tx.blocking_send(proto::UploadRequest { kind });
    if send(Some(Kind::Header(header))).is_err() {
        return Ok(()); // the server already answered; its status is reported
    }
    let cols = source.column_names().len();
    let rows_per_block = (STORE_CHUNK_BYTES / (8 * cols)).max(1);
    let mut progress = Progress::new("upload", file_bytes);
    let mut values = Vec::with_capacity(rows_per_block * cols);
    loop {
        values.clear();
        match source.read_rows(rows_per_block, &mut values) {
            Ok(0) => break,
            Ok(_) => {
                if send(Some(Kind::Data(encode_f64s(&values).into()))).is_err() {
                    return Ok(());
                }
                progress.update(source.position());
            }
            Err(e) => {
                let _ = send(None);
                return Err(e);
            }
        }
    }
    progress.finish(source.position());
    Ok(())
}

async fn list(opts: &ClientOpts, page_size: u32) -> Result<(), CliError> {
    let client = dataset_client(opts).await?;
    let all = collect_pages(|page_token| {
        let mut client = client.clone();
        async move {
            let page = client
                .list(proto::ListDatasetsRequest {
                    page_size,
                    page_token,
                })
                .await?
                .into_inner();
            Ok((page.datasets, page.next_page_token))
        }
    })
    .await?;
    if opts.json {
        let datasets: Vec<Value> = all.iter().map(info_json).collect();
        println!("{}", json!({ "datasets": datasets }));
    } else if all.is_empty() {
        println!("no data sets");
    } else {
        println!(
            "{:<32} {:>10} {:>5}  {:<12} name",
            "id", "rows", "cols", "robot"
        );
        for d in &all {
            println!(
                "{:<32} {:>10} {:>5}  {:<12} {}",
                d.id, d.rows, d.cols, d.robot, d.name
            );
        }
    }
    Ok(())
}

async fn download(opts: &ClientOpts, id: String, output: &Path) -> Result<(), CliError> {
    let mut client = dataset_client(opts).await?;
    let mut stream = client
        .download(proto::DownloadDatasetRequest { id })
        .await?
        .into_inner();
    let first = stream
        .message()
        .await?
        .ok_or_else(|| CliError::local("the server sent an empty download"))?;
    let info = first
        .info
        .clone()
        .ok_or_else(|| CliError::local("the server's first download message has no metadata"))?;
    let names: Vec<String> = info.columns.iter().map(|c| c.name.clone()).collect();
    let mut writer = CsvWriter::create(output, &names)?;
    let mut progress = Progress::new("download", info.byte_size);
    let mut received = 0u64;
    let mut message = Some(first);
    while let Some(m) = message {
        let values = decode_f64s(&m.data)?;
        writer.write_values(&values)?;
        received += m.data.len() as u64;
        progress.update(received);
        message = stream.message().await?;
    }
    writer.finish()?;
    progress.finish(received);
    if received != info.byte_size {
        return Err(CliError::local(format!(
            "download ended after {received} of {} bytes",
            info.byte_size
        )));
    }
    if opts.json {
        let mut v = info_json(&info);
        v["output"] = json!(output.display().to_string());
        println!("{v}");
    } else {
        println!(
            "wrote {} rows × {} columns to {}",
            info.rows,
            info.cols,
            output.display()
        );
    }
    Ok(())
}
