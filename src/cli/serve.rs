//! `mantra serve` and `mantra token`: the server's options, where they come from, and the
//! tokens of its token file.
//!
//! Every option has a flag and a `MANTRA_*` environment variable, and may be set in a TOML
//! file given by `--config` (env `MANTRA_CONFIG`), under the option's name with underscores
//! (`max_dataset_bytes = 1073741824`). A flag wins over the environment, which wins over the
//! file, which wins over the default. The file is applied by turning each of its settings
//! that neither a flag nor the environment gave into a flag and parsing again, so a value in
//! the file is checked exactly as the flag would be.

use super::client::CliError;
use super::{Cli, Command};
use crate::auth::{new_token, token_digest_hex, token_file_entry};
use crate::observe::logging::LogFormat;
use crate::server::{
    Application, DEFAULT_MAX_DATASET_BYTES, MAX_MESSAGE_BYTES, ServerConfig, TlsFiles,
    shutdown_signal,
};
use crate::service::{DEFAULT_MAX_QUEUED_JOBS, JobConfig};
use crate::tenant::Tenant;
use clap::parser::ValueSource;
use clap::{Args, CommandFactory, FromArgMatches, Subcommand};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::time::Duration;

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// A TOML file of settings, named like these options with underscores
    /// (max_dataset_bytes = 1073741824). Flags and MANTRA_* variables win over it.
    #[arg(long, env = "MANTRA_CONFIG")]
    pub config: Option<PathBuf>,
    /// Address to listen on; port 0 picks a free port.
    #[arg(long, env = "MANTRA_ADDR", default_value = "127.0.0.1:50051")]
    pub addr: String,
    /// Database URL; the file is created if missing.
    #[arg(long, env = "MANTRA_DB", default_value = "sqlite://mantra.db")]
    pub db: String,
    /// Largest accepted data set, in bytes (default 2 GiB).
    #[arg(long, env = "MANTRA_MAX_DATASET_BYTES", default_value_t = DEFAULT_MAX_DATASET_BYTES)]
    pub max_dataset_bytes: u64,
    /// Largest gRPC message either way, in bytes (1 MiB to 1 GiB; default 64 MiB). Data
    /// moves in chunks well below it; it bounds one Predict or Transform batch.
    #[arg(long, env = "MANTRA_MAX_MESSAGE_BYTES", default_value_t = MAX_MESSAGE_BYTES)]
    pub max_message_bytes: usize,
    /// Concurrent RPCs one connection may have open (HTTP/2 streams); a client waits for a
    /// free one.
    #[arg(long, env = "MANTRA_MAX_STREAMS_PER_CONNECTION", default_value_t = crate::server::DEFAULT_MAX_STREAMS_PER_CONNECTION)]
    pub max_streams_per_connection: u32,
    /// RPCs in flight on the whole server; past it calls are refused at once with
    /// RESOURCE_EXHAUSTED (health checks never are).
    #[arg(long, env = "MANTRA_MAX_CONCURRENT_REQUESTS", default_value_t = crate::limits::DEFAULT_MAX_CONCURRENT_REQUESTS)]
    pub max_concurrent_requests: usize,
    /// Seconds one RPC's handler may run (unary calls and uploads; 0 for no limit). Longer
    /// work belongs in a job. A client's own deadline applies too.
    #[arg(long, env = "MANTRA_REQUEST_TIMEOUT", default_value_t = crate::server::DEFAULT_REQUEST_TIMEOUT.as_secs_f64())]
    pub request_timeout: f64,
    /// Seconds requests in flight may take to finish after SIGTERM or Ctrl-C.
    #[arg(long, env = "MANTRA_SHUTDOWN_GRACE", default_value_t = crate::server::DEFAULT_SHUTDOWN_GRACE.as_secs_f64())]
    pub shutdown_grace: f64,
    /// Batch jobs run at once: the most running jobs (default: the number of cores).
    #[arg(long, env = "MANTRA_JOB_WORKERS")]
    pub job_workers: Option<usize>,
    /// Attempts a job gets when servers die under it before it fails (default 3).
    #[arg(long, env = "MANTRA_JOB_ATTEMPTS", default_value_t = 3)]
    pub job_attempts: u32,
    /// Seconds a running job's lease holds without a heartbeat (one a second): how soon a
    /// job whose server died goes back to the queue, on any server of the database.
    #[arg(long, env = "MANTRA_JOB_LEASE", default_value_t = 15.0)]
    pub job_lease: f64,
    /// Most jobs waiting in the queue; a Submit past it is RESOURCE_EXHAUSTED.
    #[arg(long, env = "MANTRA_MAX_QUEUED_JOBS", default_value_t = DEFAULT_MAX_QUEUED_JOBS)]
    pub max_queued_jobs: u64,
    /// Token file (TOML [[token]] entries of sha256, tenant, read_only; see `mantra token
    /// new`). Without it the server is open: every caller is tenant "default", with write
    /// access.
    #[arg(long, env = "MANTRA_AUTH_TOKENS")]
    pub auth_tokens: Option<PathBuf>,
    /// PEM certificate chain to serve TLS with (needs --tls-key).
    #[arg(long, env = "MANTRA_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, env = "MANTRA_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Log format: text (colour only on a terminal) or json (one object per line).
    #[arg(long, env = "MANTRA_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
    /// Serve Prometheus metrics on GET /metrics at HOST:PORT (default: off; port 0 picks a
    /// free port).
    #[arg(long, env = "MANTRA_METRICS_ADDR")]
    pub metrics_addr: Option<String>,
    /// Serve the Open Inference Protocol's REST binding (KServe v2, /v2/...) at HOST:PORT,
    /// plaintext HTTP/1.1, behind the same tokens as gRPC (default: off; the gRPC binding is
    /// always on the main port).
    #[arg(long, env = "MANTRA_HTTP_ADDR")]
    pub http_addr: Option<String>,
}

/// Parses the command line, with `serve`'s --config file applied under its flags and
/// environment. Exits with clap's message on a bad command line, as `Cli::parse` does.
pub fn parse() -> Cli {
    parse_from(std::env::args_os().collect()).unwrap_or_else(|e| e.exit())
}

/// [`parse`] over given arguments (the program name first).
pub fn parse_from(args: Vec<OsString>) -> Result<Cli, clap::Error> {
    let matches = Cli::command().try_get_matches_from(&args)?;
    let cli = Cli::from_arg_matches(&matches)?;
    let Command::Serve(serve) = &cli.command else {
        return Ok(cli);
    };
    let Some(path) = serve.config.clone() else {
        return Ok(cli);
    };
    let sub = matches
        .subcommand_matches("serve")
        .expect("the serve command was parsed");
    let extra = config_file_flags(&path, sub)
        .map_err(|message| Cli::command().error(clap::error::ErrorKind::InvalidValue, message))?;
    let mut all = args;
    all.extend(extra);
    let matches = Cli::command().try_get_matches_from(all)?;
    Cli::from_arg_matches(&matches)
}

/// The flags that carry the settings of the file at `path` which neither a flag nor the
/// environment gave.
fn config_file_flags(path: &Path, given: &clap::ArgMatches) -> Result<Vec<OsString>, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("--config: cannot read {}: {e}", path.display()))?;
    let table: toml::Table = toml::from_str(&text)
        .map_err(|e| format!("--config {}: {}", path.display(), e.message()))?;
    let command = Cli::command();
    let serve = command
        .find_subcommand("serve")
        .expect("serve is a subcommand");
    let mut flags = Vec::new();
    for (key, value) in &table {
        let Some(arg) = serve
            .get_arguments()
            .find(|a| a.get_id().as_str() == key && key != "config")
        else {
            let known: Vec<&str> = serve
                .get_arguments()
                .map(|a| a.get_id().as_str())
                .filter(|id| !matches!(*id, "config" | "help" | "version"))
                .collect();
            return Err(format!(
                "--config {}: unknown setting '{key}'; the settings are {}",
                path.display(),
                known.join(", ")
            ));
        };
        if matches!(
            given.value_source(key),
            Some(ValueSource::CommandLine | ValueSource::EnvVariable)
        ) {
            continue;
        }
        let long = arg.get_long().expect("every serve option has a long flag");
        let text = match value {
            toml::Value::String(s) => s.clone(),
            toml::Value::Integer(i) => i.to_string(),
            toml::Value::Float(f) => f.to_string(),
            toml::Value::Boolean(b) => b.to_string(),
            other => {
                return Err(format!(
                    "--config {}: {key} must be a string, number or boolean, got {}",
                    path.display(),
                    other.type_str()
                ));
            }
        };
        flags.push(OsString::from(format!("--{long}={text}")));
    }
    Ok(flags)
}

fn seconds(value: f64, flag: &str, zero_is_none: bool) -> Result<Option<Duration>, CliError> {
    if !(value.is_finite() && (0.0..=1e7).contains(&value)) {
        return Err(CliError::local(format!(
            "--{flag}: must be between 0 and 1e7 seconds, got {value}"
        )));
    }
    if value == 0.0 && zero_is_none {
        return Ok(None);
    }
    Ok(Some(Duration::from_secs_f64(value)))
}

fn job_config(args: &ServeArgs) -> Result<JobConfig, CliError> {
    let mut config = JobConfig::default();
    if let Some(w) = args.job_workers {
        if w == 0 || w > 256 {
            return Err(CliError::local(format!(
                "--job-workers: must be in 1..=256, got {w}"
            )));
        }
        config.workers = w;
    }
    let attempts = args.job_attempts;
    if attempts == 0 || attempts > 100 {
        return Err(CliError::local(format!(
            "--job-attempts: must be in 1..=100, got {attempts}"
        )));
    }
    config.max_attempts = attempts;
    let lease = args.job_lease;
    if !(lease.is_finite() && (3.0..=3600.0).contains(&lease)) {
        return Err(CliError::local(format!(
            "--job-lease: must be in 3..=3600 seconds (a job renews it every {} s), got {lease}",
            config.heartbeat.as_secs_f64()
        )));
    }
    config.lease = Duration::from_secs_f64(lease);
    if args.max_queued_jobs == 0 {
        return Err(CliError::local("--max-queued-jobs: must be > 0"));
    }
    config.max_queued = args.max_queued_jobs;
    Ok(config)
}

/// The server configuration the options describe.
pub fn server_config(args: &ServeArgs) -> Result<ServerConfig, CliError> {
    Ok(ServerConfig {
        addr: args.addr.clone(),
        db_url: args.db.clone(),
        max_dataset_bytes: args.max_dataset_bytes,
        max_message_bytes: args.max_message_bytes,
        max_streams_per_connection: args.max_streams_per_connection,
        max_concurrent_requests: args.max_concurrent_requests,
        request_timeout: seconds(args.request_timeout, "request-timeout", true)?,
        shutdown_grace: seconds(args.shutdown_grace, "shutdown-grace", false)?.unwrap_or_default(),
        jobs: job_config(args)?,
        auth_tokens: args.auth_tokens.clone(),
        tls: match (&args.tls_cert, &args.tls_key) {
            (Some(cert), Some(key)) => Some(TlsFiles {
                cert: cert.clone(),
                key: key.clone(),
            }),
            _ => None,
        },
        metrics_addr: args.metrics_addr.clone(),
        http_addr: args.http_addr.clone(),
    })
}

/// `mantra serve`.
pub async fn serve(args: ServeArgs) -> Result<(), CliError> {
    let config = server_config(&args)?;
    if let Some(file) = &args.config {
        tracing::info!(file = %file.display(), "settings read from the config file");
    }
    config.log_effective();
    if config.auth_tokens.is_none() {
        tracing::warn!(
            "no --auth-tokens file: the server is open, and every caller is tenant 'default' \
             with write access"
        );
    } else if config.tls.is_none() && !is_loopback(&config.addr) {
        tracing::warn!(
            addr = %config.addr,
            "bearer tokens without TLS on a non-loopback address travel in clear; give \
             --tls-cert and --tls-key, or terminate TLS in front of the server"
        );
    }
    if let (Some(_), Some(http)) = (&config.auth_tokens, &config.http_addr)
        && !is_loopback(http)
    {
        tracing::warn!(
            http_addr = %http,
            "the inference REST binding is plaintext HTTP: bearer tokens sent to it travel in \
             clear; keep it on loopback or behind a TLS-terminating proxy"
        );
    }
    // Installed before anything else, so a signal during start-up stops the server cleanly.
    let signal = shutdown_signal();
    let app = Application::build(config).await?;
    println!("mantra listening on {}", app.local_addr());
    if let Some(addr) = app.metrics_addr() {
        println!("mantra metrics on http://{addr}/metrics");
    }
    if let Some(addr) = app.http_addr() {
        println!("mantra inference REST on http://{addr}/v2");
    }
    app.run_until(signal).await?;
    Ok(())
}

/// Whether `HOST:PORT` is a loopback address (`127.0.0.1`, `[::1]`, `localhost`).
fn is_loopback(addr: &str) -> bool {
    let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h);
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host.eq_ignore_ascii_case("localhost")
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

#[derive(Debug, Args)]
pub struct TokenCommand {
    #[command(subcommand)]
    pub action: TokenAction,
}

#[derive(Debug, Subcommand)]
pub enum TokenAction {
    /// Print a fresh random token and the [[token]] entry to add to the token file. The
    /// file holds only the token's SHA-256; keep the token itself where the client runs
    /// (MANTRA_TOKEN or --token).
    New {
        /// The tenant the token acts for (A-Z a-z 0-9 . _ -, at most 64).
        #[arg(long)]
        tenant: String,
        /// The token may only read: every write is PERMISSION_DENIED.
        #[arg(long)]
        read_only: bool,
        /// Print one JSON object: token, tenant, read_only, sha256, entry.
        #[arg(long)]
        json: bool,
    },
}

/// `mantra token`.
pub fn token(cmd: TokenCommand) -> Result<(), CliError> {
    match cmd.action {
        TokenAction::New {
            tenant,
            read_only,
            json,
        } => {
            let tenant =
                Tenant::parse(&tenant, "--tenant").map_err(|e| CliError::local(e.to_string()))?;
            let token = new_token();
            let entry = token_file_entry(&token, &tenant, read_only);
            if json {
                println!(
                    "{}",
                    serde_json::json!({
                        "token": token,
                        "tenant": tenant.as_str(),
                        "read_only": read_only,
                        "sha256": token_digest_hex(&token),
                        "entry": entry,
                    })
                );
            } else {
                println!("token: {token}");
                println!();
                println!("# Add to the token file (--auth-tokens); it holds only the digest:");
                print!("{entry}");
            }
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(list: &[&str]) -> Vec<OsString> {
        list.iter().map(OsString::from).collect()
    }

    fn serve_args(cli: Cli) -> ServeArgs {
        match cli.command {
            Command::Serve(a) => *a,
            other => panic!("not serve: {other:?}"),
        }
    }

    #[test]
    fn the_config_file_fills_what_flags_leave_out() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mantra.toml");
        std::fs::write(
            &path,
            "addr = \"0.0.0.0:6000\"\nmax_dataset_bytes = 1000\nshutdown_grace = 2.5\njob_workers = 3\n",
        )
        .unwrap();
        let p = path.to_str().unwrap();
        let a = serve_args(
            parse_from(args(&[
                "mantra",
                "serve",
                "--config",
                p,
                "--max-dataset-bytes",
                "7",
            ]))
            .unwrap(),
        );
        assert_eq!(a.addr, "0.0.0.0:6000");
        assert_eq!(a.max_dataset_bytes, 7, "the flag wins over the file");
        assert_eq!(a.shutdown_grace, 2.5);
        assert_eq!(a.job_workers, Some(3));
        assert_eq!(a.db, "sqlite://mantra.db", "the default stays");
    }

    #[test]
    fn bad_config_files_name_the_setting() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.toml");
        let p = path.to_str().unwrap();
        for (text, expected) in [
            ("no_such = 1\n", "unknown setting 'no_such'"),
            ("max_dataset_bytes = \"lots\"\n", "max-dataset-bytes"),
            ("addr = [1]\n", "addr must be a string"),
            ("addr = \n", "bad.toml"),
        ] {
            std::fs::write(&path, text).unwrap();
            let e = parse_from(args(&["mantra", "serve", "--config", p])).unwrap_err();
            assert!(e.to_string().contains(expected), "{text:?}: {e}");
        }
        let e = parse_from(args(&["mantra", "serve", "--config", "/no/such.toml"])).unwrap_err();
        assert!(e.to_string().contains("cannot read /no/such.toml"), "{e}");
    }

    #[test]
    fn loopback_addresses_are_recognised() {
        assert!(is_loopback("127.0.0.1:50051"));
        assert!(is_loopback("[::1]:50051"));
        assert!(is_loopback("localhost:1"));
        assert!(!is_loopback("0.0.0.0:50051"));
        assert!(!is_loopback("10.1.2.3:50051"));
    }

    #[test]
    fn tls_needs_both_files_and_limits_are_checked() {
        assert!(parse_from(args(&["mantra", "serve", "--tls-cert", "c.pem"])).is_err());
        let a =
            serve_args(parse_from(args(&["mantra", "serve", "--request-timeout", "0"])).unwrap());
        assert_eq!(server_config(&a).unwrap().request_timeout, None);
        let a = serve_args(parse_from(args(&["mantra", "serve", "--shutdown-grace=-1"])).unwrap());
        let e = server_config(&a).unwrap_err();
        assert!(e.message.contains("--shutdown-grace"), "{e}");
    }
}
