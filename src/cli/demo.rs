//! `mantra demo` and `mantra sim experiment`: the paper's experiments through a server, with
//! `summary.json`, `report.md` and the plots written to `--out`.
//!
//! `demo` starts its own server on an ephemeral loopback port over a fresh SQLite file in the
//! output directory and talks to it over gRPC, exactly as a remote client would; `sim
//! experiment` runs one experiment against `--server`.

use super::ClientOpts;
use super::client::{CliError, connect};
use crate::server::{Application, ServerConfig};
use crate::sim::client::Client;
use crate::sim::experiments::{self, Experiment, ExperimentConfig};
use crate::sim::report;
use clap::{Args, ValueEnum};
use serde_json::json;
use std::path::{Path, PathBuf};

/// Run the paper's three experiments on an embedded server and write the report.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output directory (created if missing; its mantra.db is replaced).
    #[arg(long, default_value = "mantra-demo")]
    pub out: PathBuf,
    /// A few seconds of data per experiment instead of the paper's minute (for a quick look).
    #[arg(long)]
    pub quick: bool,
    /// Print the summary as one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// The experiments `mantra sim experiment` runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ExperimentName {
    /// III-A: inverse-dynamics data, direct and rough alignment, a sweep over J.
    InverseDynamics,
    /// III-B: a Master figure eight transferred to the WAM and followed.
    FigureTransfer,
    /// III-C: learned-model tracking after 3 s of burn-in, with and without transfer, and the
    /// demo's transfer map.
    TrackingSpeedup,
    /// III-C with the full transfer map: burn-ins of 1, 3, 10 and 30 s, four eights, four
    /// minutes of online learning.
    TransferMap,
    /// Where the linear map breaks down: direct and LPA on the nine arm pairs of growing
    /// difference from the WAM-4 (the demo runs four).
    Breakdown,
}

/// Run one of the paper's experiments against `--server` and write its report.
#[derive(Debug, Args)]
pub struct ExperimentArgs {
    #[arg(value_enum)]
    pub name: ExperimentName,
    /// Output directory for summary.json, report.md and the plots.
    #[arg(long)]
    pub out: PathBuf,
    /// A few seconds of data instead of the paper's minute.
    #[arg(long)]
    pub quick: bool,
}

fn config(quick: bool) -> ExperimentConfig {
    if quick {
        ExperimentConfig::quick()
    } else {
        ExperimentConfig::full()
    }
}

/// Runs `which` through `client` and writes the outputs to `out`; prints the table, or the
/// summary as JSON.
async fn run_and_write(
    client: &Client,
    which: &[Experiment],
    cfg: &ExperimentConfig,
    out: &Path,
    json: bool,
) -> Result<(), CliError> {
    let input = experiments::run(client, cfg, which)
        .await
        .map_err(|e| CliError::local(format!("experiment failed: {e}")))?;
    let written = report::write_outputs(out, &input)
        .map_err(|e| CliError::local(format!("cannot write the report: {e}")))?;
    if json {
        let mut summary = serde_json::to_value(&input.summary)
            .map_err(|e| CliError::local(format!("cannot encode the summary: {e}")))?;
        summary["files"] = json!(
            written
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
        );
        println!("{summary}");
    } else {
        println!("{}", report::summary_table(&input.summary));
        println!("wrote {} files to {}", written.len(), out.display());
    }
    Ok(())
}

/// `mantra demo`.
pub async fn demo(args: DemoArgs) -> Result<(), CliError> {
    std::fs::create_dir_all(&args.out)
        .map_err(|e| CliError::local(format!("cannot create {}: {e}", args.out.display())))?;
    let db = args.out.join("mantra.db");
    for suffix in ["", "-wal", "-shm"] {
        let path = PathBuf::from(format!("{}{suffix}", db.display()));
        if path.exists() {
            std::fs::remove_file(&path)
                .map_err(|e| CliError::local(format!("cannot remove {}: {e}", path.display())))?;
        }
    }
    let app = Application::build(ServerConfig {
        addr: "127.0.0.1:0".into(),
        db_url: format!("sqlite://{}", db.display()),
        ..ServerConfig::default()
    })
    .await?;
    let url = format!("http://{}", app.local_addr());
    eprintln!("mantra demo: server on {url}, data in {}", db.display());
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(app.run_until(async {
        let _ = stopped.await;
    }));
    let opts = ClientOpts {
        server: url,
        token: None,
        ca: None,
        json: args.json,
    };
    let client = Client::new(connect(&opts).await?);
    let all = [
        Experiment::InverseDynamics,
        Experiment::FigureTransfer,
        Experiment::TrackingSpeedup,
        Experiment::Breakdown,
    ];
    let result = run_and_write(&client, &all, &config(args.quick), &args.out, args.json).await;
    let _ = stop.send(());
    match server.await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => eprintln!("warning: the embedded server stopped with: {e}"),
        Err(e) => eprintln!("warning: the embedded server task failed: {e}"),
    }
    result
}

/// `mantra sim experiment NAME`.
pub async fn experiment(opts: &ClientOpts, args: ExperimentArgs) -> Result<(), CliError> {
    let name = args
        .name
        .to_possible_value()
        .map(|v| v.get_name().to_string())
        .unwrap_or_default();
    let (which, cfg) = experiments::by_name(&name, args.quick)
        .ok_or_else(|| CliError::local(format!("unknown experiment '{name}'")))?;
    let client = Client::new(connect(opts).await?);
    run_and_write(&client, &[which], &cfg, &args.out, opts.json).await
}
