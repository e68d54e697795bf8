//! `mantra job …`: submit job files, list, show, watch and cancel jobs.

use super::client::{CliError, collect_pages, connect};
use super::{ClientOpts, JobAction, jobfile};
use crate::proto::{self, job_service_client::JobServiceClient};
use crate::server::MAX_MESSAGE_BYTES;
use crate::service::jobs::{state_from_proto, state_to_proto};
use crate::store::JobState;
use crate::transport::ClientChannel;
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde_json::{Value, json};
use std::collections::HashMap;
use std::io::IsTerminal;

async fn client(opts: &ClientOpts) -> Result<JobServiceClient<ClientChannel>, CliError> {
    Ok(JobServiceClient::new(connect(opts).await?)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

/// The state's lower-case name, as `--state` and the JSON output spell it.
pub fn state_name(raw: i32) -> &'static str {
    state_from_proto(raw)
        .ok()
        .flatten()
        .map_or("unspecified", JobState::as_str)
}

fn is_terminal_state(raw: i32) -> bool {
    state_from_proto(raw)
        .ok()
        .flatten()
        .is_some_and(JobState::is_terminal)
}

fn state_from_name(raw: &str) -> Result<proto::JobState, CliError> {
    JobState::parse(raw).map(state_to_proto).ok_or_else(|| {
        CliError::local(format!(
            "--state: unknown state '{raw}'; choose queued, running, finished, failed or \
             cancelled"
        ))
    })
}

fn none_if_empty(s: &str) -> Value {
    if s.is_empty() { Value::Null } else { json!(s) }
}

/// What `show` prints: the result JSON parsed back into the object.
fn job_json(j: &proto::Job) -> Value {
    let result = if j.result_json.is_empty() {
        Value::Null
    } else {
        serde_json::from_str(&j.result_json).unwrap_or_else(|_| json!(j.result_json))
    };
    json!({
        "id": j.id,
        "kind": j.kind,
        "state": state_name(j.state),
        "progress": j.progress,
        "message": j.message,
        "attempts": j.attempts,
        "max_attempts": j.max_attempts,
        "result_id": none_if_empty(&j.result_id),
        "result": result,
        "error": none_if_empty(&j.error),
        "error_code": none_if_empty(&j.error_code),
        "created_at": j.created_at,
        "started_at": none_if_empty(&j.started_at),
        "finished_at": none_if_empty(&j.finished_at),
    })
}

/// One line of `list`, `submit` and `watch`.
fn job_line(j: &proto::Job) -> Value {
    json!({
        "id": j.id,
        "kind": j.kind,
        "state": state_name(j.state),
        "progress": j.progress,
        "attempts": j.attempts,
        "result_id": none_if_empty(&j.result_id),
        "error": none_if_empty(&j.error),
    })
}

fn print_table(jobs: &[proto::Job]) {
    println!(
        "{:<30}  {:<13}  {:<9}  {:>5}  result",
        "id", "kind", "state", "done"
    );
    for j in jobs {
        let result = if !j.error.is_empty() {
            format!("{}: {}", j.error_code, j.error)
        } else if !j.result_id.is_empty() {
            j.result_id.clone()
        } else if let Ok(v) = serde_json::from_str::<Value>(&j.result_json) {
            match v.get("suggested_latent_dim") {
                Some(jv) => format!("suggested J = {jv} (points: mantra job show {})", j.id),
                None => format!("summary: mantra job show {}", j.id),
            }
        } else {
            String::new()
        };
        println!(
            "{:<30}  {:<13}  {:<9}  {:>4.0}%  {result}",
            j.id,
            j.kind,
            state_name(j.state),
            100.0 * j.progress
        );
    }
}

pub async fn run(opts: &ClientOpts, action: JobAction) -> Result<(), CliError> {
    match action {
        JobAction::Submit { file, watch } => {
            let jobs = jobfile::read(&file).map_err(CliError::local)?;
            let submitted = client(opts)
                .await?
                .submit(proto::SubmitJobsRequest { jobs })
                .await?
                .into_inner()
                .jobs;
            if watch {
                let ids = submitted.iter().map(|j| j.id.clone()).collect();
                return watch_jobs(opts, ids).await;
            }
            if opts.json {
                let lines: Vec<Value> = submitted
                    .iter()
                    .map(|j| json!({ "id": j.id, "kind": j.kind, "state": state_name(j.state) }))
                    .collect();
                println!("{}", json!({ "jobs": lines }));
            } else {
                print_table(&submitted);
            }
            Ok(())
        }
        JobAction::List { state } => {
            let state = state.as_deref().map(state_from_name).transpose()?;
            let c = client(opts).await?;
            let all = collect_pages(|page_token| {
                let mut c = c.clone();
                async move {
                    let page = c
                        .list(proto::ListJobsRequest {
                            state: state.map_or(0, |s| s as i32),
                            page_size: 1000,
                            page_token,
                        })
                        .await?
                        .into_inner();
                    Ok((page.jobs, page.next_page_token))
                }
            })
            .await?;
            if opts.json {
                let lines: Vec<Value> = all.iter().map(job_line).collect();
                println!("{}", json!({ "jobs": lines }));
            } else {
                print_table(&all);
            }
            Ok(())
        }
        JobAction::Show { id } => {
            let job = client(opts)
                .await?
                .get(proto::GetJobRequest { id })
                .await?
                .into_inner();
            let v = job_json(&job);
            if opts.json {
                println!("{v}");
            } else {
                println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
            }
            Ok(())
        }
        JobAction::Watch { ids } => watch_jobs(opts, ids).await,
        JobAction::Cancel { id } => {
            let job = client(opts)
                .await?
                .cancel(proto::CancelJobRequest { id })
                .await?
                .into_inner();
            if opts.json {
                println!("{}", job_line(&job));
            } else if job.cancel_requested && job.state == proto::JobState::Running as i32 {
                println!("{}: cancelling (it stops at its next check)", job.id);
            } else {
                println!("{}: {}", job.id, state_name(job.state));
            }
            Ok(())
        }
    }
}

/// Follows the jobs to their end: progress bars on stderr (one for all and one per running
/// job) on a terminal, a line per event otherwise; then the final states on stdout. Fails
/// (exit status 1) when any job did not finish.
async fn watch_jobs(opts: &ClientOpts, ids: Vec<String>) -> Result<(), CliError> {
    let mut stream = client(opts)
        .await?
        .watch(proto::WatchJobsRequest { ids: ids.clone() })
        .await?
        .into_inner();
    let tty = std::io::stderr().is_terminal();
    let bars = MultiProgress::with_draw_target(if tty {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    });
    let overall = bars.add(ProgressBar::new(ids.len() as u64));
    overall.set_style(
        ProgressStyle::with_template("{prefix:>8} [{bar:30}] {pos}/{len} jobs ended {elapsed}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    overall.set_prefix("all");
    overall.enable_steady_tick(std::time::Duration::from_millis(250));
    let job_style = ProgressStyle::with_template("{prefix:>8} [{bar:30}] {percent:>3}% {wide_msg}")
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    let mut running: HashMap<String, ProgressBar> = HashMap::new();
    let mut last: HashMap<String, proto::Job> = HashMap::new();
    let mut quarters: HashMap<String, i64> = HashMap::new();
    while let Some(event) = stream.message().await? {
        let Some(job) = event.job else { continue };
        let kind = proto::JobEventType::try_from(event.r#type).unwrap_or_default();
        let short = job.id.chars().rev().take(6).collect::<String>();
        let short: String = short.chars().rev().collect();
        // Without a terminal: a line per state change and per quarter of progress.
        let quarter = (job.progress * 4.0).floor() as i64;
        let new_quarter = kind == proto::JobEventType::Progress
            && quarter > *quarters.get(&job.id).unwrap_or(&0)
            && quarter < 4;
        if new_quarter {
            quarters.insert(job.id.clone(), quarter);
            if !tty {
                eprintln!(
                    "{} {} {:.0}% {}",
                    job.id,
                    job.kind,
                    100.0 * job.progress,
                    job.message
                );
            }
        }
        if !tty && kind != proto::JobEventType::Progress {
            eprintln!(
                "{} {} {}{}",
                job.id,
                job.kind,
                state_name(job.state),
                if job.error.is_empty() {
                    String::new()
                } else {
                    format!(": {}", job.error)
                }
            );
        }
        if job.state == proto::JobState::Running as i32 {
            let bar = running.entry(job.id.clone()).or_insert_with(|| {
                let b = bars.insert_before(&overall, ProgressBar::new(1000));
                b.set_style(job_style.clone());
                b.set_prefix(short.clone());
                b
            });
            bar.set_position((job.progress.clamp(0.0, 1.0) * 1000.0) as u64);
            bar.set_message(format!("{} {}", job.kind, job.message));
        } else if let Some(bar) = running.remove(&job.id) {
            bar.finish_and_clear();
        }
        let ended = is_terminal_state(job.state);
        let was_ended = last
            .get(&job.id)
            .is_some_and(|j| is_terminal_state(j.state));
        if ended && !was_ended {
            overall.inc(1);
        }
        last.insert(job.id.clone(), job);
    }
    overall.finish_and_clear();
    let finals: Vec<proto::Job> = ids.iter().filter_map(|id| last.remove(id)).collect();
    if opts.json {
        let lines: Vec<Value> = finals.iter().map(job_line).collect();
        println!("{}", json!({ "jobs": lines }));
    } else {
        print_table(&finals);
    }
    let unfinished = finals
        .iter()
        .filter(|j| j.state != proto::JobState::Finished as i32)
        .count();
    if finals.len() < ids.len() {
        return Err(CliError::local(
            "the watch ended before every job had ended; run `mantra job watch` again",
        ));
    }
    if unfinished > 0 {
        return Err(CliError::local(format!(
            "{unfinished} of {} jobs did not finish",
            finals.len()
        )));
    }
    Ok(())
}
