//! Start-up: open the store, bind the port, assemble the gRPC services, serve until a
//! shutdown signal. Binding happens in [`Application::build`], so tests can ask for port 0
//! and read the real address back before serving.

use crate::auth::{AuthLayer, Authenticator, TokenTable};
use crate::error::Error;
use crate::limits::InFlightLayer;
use crate::observe::layer::RpcLayer;
use crate::observe::metrics::{Metrics, MetricsListener};
use crate::proto::alignment_service_server::AlignmentServiceServer;
use crate::proto::dataset_service_server::DatasetServiceServer;
use crate::proto::inference::grpc_inference_service_server::GrpcInferenceServiceServer;
use crate::proto::job_service_server::JobServiceServer;
use crate::proto::model_service_server::ModelServiceServer;
use crate::service::{
    AlignmentService, DatasetService, InferenceService, JobConfig, JobHub, JobService, ModelService,
};
use crate::store::Store;
use crate::transport::in_process_listener;
use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tonic::transport::server::TcpIncoming;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

pub use crate::transport::MAX_MESSAGE_BYTES;
use crate::transport::{CONNECTION_WINDOW_BYTES, STREAM_WINDOW_BYTES};
/// Default limit on the size of one data set.
pub const DEFAULT_MAX_DATASET_BYTES: u64 = 2 << 30;

/// After a shutdown signal, how long requests in flight (and open watch streams) may take
/// before the server closes anyway, unless configured.
pub const DEFAULT_SHUTDOWN_GRACE: Duration = Duration::from_secs(15);
/// HTTP/2 streams (concurrent RPCs) one connection may have open, unless configured.
pub const DEFAULT_MAX_STREAMS_PER_CONNECTION: u32 = 64;
/// How long one RPC's handler may run (unary, and client streams such as Upload), unless
/// configured. Long work belongs in a job.
pub const DEFAULT_REQUEST_TIMEOUT: Duration = Duration::from_secs(3600);

/// Service names reported by the health service, besides the overall "" entry.
const SERVICE_NAMES: &[&str] = &[
    "mantra.v1.DatasetService",
    "mantra.v1.AlignmentService",
    "mantra.v1.ModelService",
    "mantra.v1.JobService",
    "inference.GRPCInferenceService",
];

/// The certificate chain and private key the server presents (PEM files).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
}

/// How the server is configured.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// `HOST:PORT`; port 0 picks a free port.
    pub addr: String,
    /// e.g. `sqlite://mantra.db`.
    pub db_url: String,
    /// Largest data set, in bytes (uploads, resamples and stored transforms).
    pub max_dataset_bytes: u64,
    /// Largest gRPC message either way, in bytes.
    pub max_message_bytes: usize,
    /// Concurrent RPCs per connection (HTTP/2 streams); more wait on the client's side.
    pub max_streams_per_connection: u32,
    /// RPCs in flight on the whole server; more are refused (RESOURCE_EXHAUSTED).
    pub max_concurrent_requests: usize,
    /// How long a handler may run; `None` for no limit.
    pub request_timeout: Option<Duration>,
    /// How long requests in flight may finish after a shutdown signal.
    pub shutdown_grace: Duration,
    /// Batch jobs: workers (the most running at once), attempts, lease, queue limit.
    pub jobs: JobConfig,
    /// The token file; `None` runs open (every caller is the `default` tenant).
    pub auth_tokens: Option<PathBuf>,
    /// Serve TLS with these files.
    pub tls: Option<TlsFiles>,
    /// `HOST:PORT` for Prometheus metrics on `GET /metrics`; `None` serves none.
    pub metrics_addr: Option<String>,
    /// `HOST:PORT` for the Open Inference Protocol's REST binding (`/v2/...`, plaintext
    /// HTTP/1.1); `None` serves none.
    pub http_addr: Option<String>,
}

impl Default for ServerConfig {
    /// Loopback on a free port, `mantra.db` in the working directory, the default limits,
    /// open, plaintext.
    fn default() -> Self {
        ServerConfig {
            addr: "127.0.0.1:0".into(),
            db_url: "sqlite://mantra.db".into(),
            max_dataset_bytes: DEFAULT_MAX_DATASET_BYTES,
            max_message_bytes: MAX_MESSAGE_BYTES,
            max_streams_per_connection: DEFAULT_MAX_STREAMS_PER_CONNECTION,
            max_concurrent_requests: crate::limits::DEFAULT_MAX_CONCURRENT_REQUESTS,
            request_timeout: Some(DEFAULT_REQUEST_TIMEOUT),
            shutdown_grace: DEFAULT_SHUTDOWN_GRACE,
            jobs: JobConfig::default(),
            auth_tokens: None,
            tls: None,
            metrics_addr: None,
            http_addr: None,
        }
    }
}

impl ServerConfig {
    /// The configuration as one log line's fields, with secrets redacted (a database
    /// password); the token file and the key are named by path, never read out.
    pub fn log_effective(&self) {
        tracing::info!(
            addr = %self.addr,
            db = %redact_url(&self.db_url),
            max_dataset_bytes = self.max_dataset_bytes,
            max_message_bytes = self.max_message_bytes,
            max_streams_per_connection = self.max_streams_per_connection,
            max_concurrent_requests = self.max_concurrent_requests,
            request_timeout_s = self.request_timeout.map_or(0.0, |t| t.as_secs_f64()),
            shutdown_grace_s = self.shutdown_grace.as_secs_f64(),
            job_workers = self.jobs.workers,
            job_attempts = self.jobs.max_attempts,
            job_lease_s = self.jobs.lease.as_secs_f64(),
            max_queued_jobs = self.jobs.max_queued,
            auth_tokens = %self.auth_tokens.as_ref().map_or("none (open)".into(), |p| p.display().to_string()),
            tls_cert = %self.tls.as_ref().map_or("none (plaintext)".into(), |t| t.cert.display().to_string()),
            tls_key = %self.tls.as_ref().map_or("none".into(), |t| t.key.display().to_string()),
            metrics_addr = %self.metrics_addr.as_deref().unwrap_or("none"),
            http_addr = %self.http_addr.as_deref().unwrap_or("none"),
            "effective configuration"
        );
    }
}

/// `scheme://user:password@host/…?password=…` with the passwords replaced by `***`. The
/// user information ends at the last `@` before the query, so a password holding an
/// unencoded `/` is masked too.
pub fn redact_url(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_owned();
    };
    let (path, query) = match rest.split_once('?') {
        Some((p, q)) => (p, Some(q)),
        None => (rest, None),
    };
    let path = match path.rsplit_once('@') {
        Some((userinfo, host)) => match userinfo.split_once(':') {
            Some((user, _)) => format!("{user}:***@{host}"),
            None => format!("{userinfo}@{host}"),
        },
        None => path.to_owned(),
    };
    let query = query.map(|q| {
        q.split('&')
            .map(|pair| match pair.split_once('=') {
                Some((k, _)) if k.eq_ignore_ascii_case("password") => format!("{k}=***"),
                _ => pair.to_owned(),
            })
            .collect::<Vec<_>>()
            .join("&")
    });
    match query {
        Some(q) => format!("{scheme}://{path}?{q}"),
        None => format!("{scheme}://{path}"),
    }
}

/// A bound, ready-to-run server.
pub struct Application {
    incoming: TcpIncoming,
    local_addr: SocketAddr,
    store: Store,
    config: ServerConfig,
    auth: Authenticator,
    /// The public listener's builder, with TLS already set up when configured.
    public: Server,
    metrics_listener: Option<MetricsListener>,
    /// The REST binding's socket, when configured.
    http_listener: Option<(tokio::net::TcpListener, SocketAddr)>,
}

/// A SQLite database's directory must be writable by the server: the file and its WAL and
/// shared-memory files are made there. SQLite says only "unable to open database file" when
/// it is not; this names the directory, its owner and mode (typically a volume mounted for
/// another user than the container's).
fn check_sqlite_dir(db_url: &str) -> Result<(), Error> {
    use std::os::unix::fs::MetadataExt;
    let Some(file) = crate::store::sqlite_file(crate::store::Backend::of_url(db_url)?, db_url)
    else {
        return Ok(());
    };
    let dir = match file.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let probe = dir.join(format!(".mantra-write-check-{}", std::process::id()));
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
    {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            Ok(())
        }
        Err(e) => {
            let owner = std::fs::metadata(&dir)
                .map(|m| format!(" (owned by uid {}, mode {:o})", m.uid(), m.mode() & 0o7777))
                .unwrap_or_default();
            Err(Error::invalid(
                "db",
                format!(
                    "cannot write the database directory {}{owner}: {e}; it must be writable \
                     by the server's user",
                    dir.display()
                ),
            ))
        }
    }
}

impl Application {
    /// Opens the database (running migrations), reads the token file and the TLS files, and
    /// binds the listening socket. Every configuration error names its setting.
    pub async fn build(config: ServerConfig) -> Result<Self, Error> {
        check_limits(&config)?;
        let auth = match &config.auth_tokens {
            Some(path) => {
                let table = TokenTable::load(path)?;
                let (tokens, tenants) = table.summary();
                tracing::info!(tokens, tenants, file = %path.display(), "bearer tokens loaded");
                Authenticator::Tokens(Arc::new(table))
            }
            None => Authenticator::Open,
        };
        let public = match &config.tls {
            Some(files) => load_tls(files)?,
            None => Server::builder(),
        };
        check_sqlite_dir(&config.db_url)?;
        let store = Store::open(&config.db_url).await?;
        let now = crate::store::now_rfc3339();
        store.register_replica(store.now_ms(), &now).await?;
        let (removed, moved) = store
            .recover_at_start(
                store.now_ms(),
                &now,
                crate::replica::REPLICA_TIMEOUT.as_millis() as i64,
            )
            .await?;
        if removed > 0 {
            tracing::info!(
                removed,
                "removed uploads left incomplete by a server that stopped"
            );
        }
        moved.log("jobs left running by a server that stopped were recovered");
        InferenceService::prepare(&store).await?;
        tracing::info!(
            backend = store.backend().as_str(),
            replica = store.replica_id(),
            "database open"
        );
        let listener = tokio::net::TcpListener::bind(&config.addr)
            .await
            .map_err(|e| {
                Error::invalid("addr", format!("cannot listen on {}: {e}", config.addr))
            })?;
        let local_addr = listener
            .local_addr()
            .map_err(|e| Error::Internal(format!("no local address: {e}")))?;
        let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
        let metrics_listener = match &config.metrics_addr {
            Some(addr) => Some(MetricsListener::bind(addr).await?),
            None => None,
        };
        let http_listener = match &config.http_addr {
            Some(addr) => {
                let cannot = |e: std::io::Error| {
                    Error::invalid("http_addr", format!("cannot listen on {addr}: {e}"))
                };
                let listener = tokio::net::TcpListener::bind(addr).await.map_err(cannot)?;
                let bound = listener.local_addr().map_err(cannot)?;
                Some((listener, bound))
            }
            None => None,
        };
        Ok(Application {
            incoming,
            local_addr,
            store,
            config,
            auth,
            public,
            metrics_listener,
            http_listener,
        })
    }

    /// The bound metrics address, when metrics are served.
    pub fn metrics_addr(&self) -> Option<SocketAddr> {
        self.metrics_listener.as_ref().map(|l| l.local_addr())
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// The bound address of the inference protocol's REST binding, when it is served.
    pub fn http_addr(&self) -> Option<SocketAddr> {
        self.http_listener.as_ref().map(|(_, a)| *a)
    }

    /// Serves until `shutdown` resolves; then health turns NOT_SERVING, new connections and
    /// new RPCs are refused, requests in flight get the grace period to finish, running jobs
    /// go back on the queue, and the store is closed.
    pub async fn run_until(self, shutdown: impl Future<Output = ()> + Send) -> Result<(), Error> {
        let Application {
            incoming,
            local_addr,
            store,
            config,
            auth,
            public,
            metrics_listener,
            http_listener,
        } = self;
        let metrics = Metrics::new()?;
        let (reporter, health_service) = tonic_health::server::health_reporter();
        set_health(&reporter, ServingStatus::Serving).await;

        let reflection_v1 = reflection_builder()
            .build_v1()
            .map_err(|e| Error::Internal(format!("reflection: {e}")))?;
        let reflection_v1alpha = reflection_builder()
            .build_v1alpha()
            .map_err(|e| Error::Internal(format!("reflection: {e}")))?;
        let max_message = config.max_message_bytes;
        let datasets =
            DatasetServiceServer::new(DatasetService::new(store.clone(), config.max_dataset_bytes))
                .max_decoding_message_size(max_message)
                .max_encoding_message_size(max_message);
        let alignment_service = AlignmentService::new(store.clone(), config.max_dataset_bytes);
        let alignments = AlignmentServiceServer::new(alignment_service.clone())
            .max_decoding_message_size(max_message)
            .max_encoding_message_size(max_message);
        let (models_down, models_down_rx) = tokio::sync::watch::channel(false);
        let model_service = ModelService::new(store.clone(), models_down_rx.clone());
        let models = ModelServiceServer::new(model_service.clone())
            .max_decoding_message_size(max_message)
            .max_encoding_message_size(max_message);
        // The Open Inference Protocol shares the model service's decoded-model cache.
        let inference_service =
            InferenceService::new(store.clone(), model_service.clone(), models_down_rx.clone());
        let inference = GrpcInferenceServiceServer::new(inference_service.clone())
            .max_decoding_message_size(max_message)
            .max_encoding_message_size(max_message);
        // Experiment jobs run as clients of this server, over an in-process listener (no
        // socket, no TLS, the job's tenant named by a header only this process can send).
        let (connector, in_process_incoming) = in_process_listener();
        // Jobs run through the same services as the RPCs (one Learn-lease set, one cache).
        let hub = JobHub::new(
            store.clone(),
            alignment_service,
            model_service,
            config.jobs.clone(),
            connector,
        );
        let _ = hub.metrics.set(metrics.clone());
        let (jobs_down, jobs_down_rx) = tokio::sync::watch::channel(false);
        // Workers start only once nothing can fail before serving.
        let job_tasks = crate::service::jobs::runner::spawn(hub.clone(), jobs_down_rx);
        let (keeper_down, keeper_down_rx) = tokio::sync::watch::channel(false);
        let keeper = crate::replica::spawn_keeper(store.clone(), keeper_down_rx);
        let jobs = JobServiceServer::new(JobService::new(hub))
            .max_decoding_message_size(max_message)
            .max_encoding_message_size(max_message);

        // One limit on calls in flight, shared by the REST binding.
        let in_flight = InFlightLayer::new(config.max_concurrent_requests);
        let rest = http_listener.map(|(listener, addr)| {
            let router = crate::service::inference::rest::router(
                crate::service::inference::rest::Rest {
                    service: inference_service,
                    auth: auth.clone(),
                    limit: in_flight.clone(),
                    metrics: metrics.clone(),
                },
                max_message,
            );
            let mut down = models_down_rx.clone();
            tracing::info!(%addr, "inference protocol REST binding serving on /v2");
            tokio::spawn(async move {
                let served = axum::serve(listener, router)
                    .with_graceful_shutdown(async move {
                        let _ = down.wait_for(|stopping| *stopping).await;
                    })
                    .await;
                if let Err(e) = served {
                    tracing::warn!(error = %e, "the REST binding failed");
                }
            })
        });
        // Outermost first: every call is counted and logged, refusals included.
        let public = tuned(public, &config)
            .layer(RpcLayer::new(metrics.clone()))
            .layer(AuthLayer::new(auth))
            .layer(in_flight)
            .add_service(health_service)
            .add_service(reflection_v1)
            .add_service(reflection_v1alpha)
            .add_service(datasets.clone())
            .add_service(alignments.clone())
            .add_service(models.clone())
            .add_service(inference)
            .add_service(jobs.clone());
        let (in_process_down, in_process_down_rx) = tokio::sync::oneshot::channel::<()>();
        let in_process = tokio::spawn(
            tuned(Server::builder(), &config)
                .layer(AuthLayer::new(Authenticator::InProcess))
                .add_service(datasets)
                .add_service(alignments)
                .add_service(models)
                .add_service(jobs)
                .serve_with_incoming_shutdown(in_process_incoming, async {
                    let _ = in_process_down_rx.await;
                }),
        );

        let metrics_server = metrics_listener.map(|l| l.serve(metrics, store.clone()));
        tracing::info!(addr = %local_addr, tls = config.tls.is_some(), "mantra serving");
        let draining = tokio::sync::Notify::new();
        let signal = async {
            shutdown.await;
            tracing::info!(
                grace_s = config.shutdown_grace.as_secs_f64(),
                "shutting down: health NOT_SERVING, no new RPCs, draining requests"
            );
            set_health(&reporter, ServingStatus::NotServing).await;
            // Open Learn streams persist their models and end; running jobs go back on the
            // queue (uncounted) for the next start.
            let _ = models_down.send(true);
            let _ = jobs_down.send(true);
            draining.notify_one();
        };
        let serve = public.serve_with_incoming_shutdown(incoming, signal);
        let grace = config.shutdown_grace;
        let served = tokio::select! {
            served = serve => served,
            () = async {
                draining.notified().await;
                tokio::time::sleep(grace).await;
            } => {
                tracing::warn!(grace_s = grace.as_secs_f64(), "requests still open after the grace period; closing");
                Ok(())
            }
        };
        // The workers have returned their jobs (or their leases will expire).
        let _ = jobs_down.send(true);
        for task in job_tasks {
            let _ = tokio::time::timeout(grace, task).await;
        }
        let _ = in_process_down.send(());
        let _ = tokio::time::timeout(grace, in_process).await;
        if let Some(rest) = rest {
            // Its graceful shutdown began with the signal; whatever is still open after the
            // grace period is cut, before the store closes under it.
            let abort = rest.abort_handle();
            if tokio::time::timeout(grace, rest).await.is_err() {
                abort.abort();
            }
        }
        let _ = keeper_down.send(true);
        let _ = keeper.await;
        if let Err(e) = store.unregister_replica().await {
            tracing::warn!(error = %e, "could not remove this replica from the database");
        }
        if let Some(m) = metrics_server {
            m.stop().await;
        }
        store.close().await;
        tracing::info!("mantra stopped");
        served.map_err(|e| Error::Internal(format!("server failed: {e}")))
    }
}

/// The HTTP/2 settings and limits shared by both listeners.
fn tuned<L>(builder: Server<L>, config: &ServerConfig) -> Server<L> {
    let builder = builder
        // Find dead peers of long streams (a Learn stream holds its model).
        .http2_keepalive_interval(Some(Duration::from_secs(30)))
        .http2_keepalive_timeout(Some(Duration::from_secs(20)))
        .initial_stream_window_size(STREAM_WINDOW_BYTES)
        .initial_connection_window_size(CONNECTION_WINDOW_BYTES)
        .max_frame_size(crate::transport::MAX_FRAME_BYTES)
        .max_concurrent_streams(config.max_streams_per_connection);
    match config.request_timeout {
        Some(timeout) => builder.timeout(timeout),
        None => builder,
    }
}

fn check_limits(config: &ServerConfig) -> Result<(), Error> {
    if config.max_message_bytes < 1 << 20 || config.max_message_bytes > 1 << 30 {
        return Err(Error::invalid(
            "max_message_bytes",
            format!(
                "must be in 1 MiB..=1 GiB (matrices stream in messages of up to {} bytes), got {}",
                crate::ingest::STORE_CHUNK_BYTES,
                config.max_message_bytes
            ),
        ));
    }
    if config.max_dataset_bytes == 0 {
        return Err(Error::invalid("max_dataset_bytes", "must be > 0"));
    }
    if config.max_concurrent_requests == 0 || config.max_concurrent_requests > 1_000_000 {
        return Err(Error::invalid(
            "max_concurrent_requests",
            format!(
                "must be in 1..=1000000, got {}",
                config.max_concurrent_requests
            ),
        ));
    }
    if config.max_streams_per_connection == 0 {
        return Err(Error::invalid("max_streams_per_connection", "must be > 0"));
    }
    if config.request_timeout == Some(Duration::ZERO) {
        return Err(Error::invalid(
            "request_timeout",
            "must be > 0 (leave it out for the default)",
        ));
    }
    Ok(())
}

/// A server builder serving TLS with `files`. Building the acceptor parses the certificate
/// and checks the key, so a bad pair fails at start, not at the first handshake.
fn load_tls(files: &TlsFiles) -> Result<Server, Error> {
    let read = |path: &PathBuf, field: &str| {
        std::fs::read(path)
            .map_err(|e| Error::invalid(field, format!("cannot read {}: {e}", path.display())))
    };
    let cert = read(&files.cert, "tls_cert")?;
    let key = read(&files.key, "tls_key")?;
    if !String::from_utf8_lossy(&cert).contains("-----BEGIN CERTIFICATE-----") {
        return Err(Error::invalid(
            "tls_cert",
            format!("{} holds no PEM certificate", files.cert.display()),
        ));
    }
    if !String::from_utf8_lossy(&key).contains("PRIVATE KEY-----") {
        return Err(Error::invalid(
            "tls_key",
            format!("{} holds no PEM private key", files.key.display()),
        ));
    }
    let config = ServerTlsConfig::new().identity(Identity::from_pem(cert, key));
    Server::builder().tls_config(config).map_err(|e| {
        Error::invalid(
            "tls_cert",
            format!("the certificate and key do not load: {e}"),
        )
    })
}

fn reflection_builder() -> tonic_reflection::server::Builder<'static> {
    tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
}

async fn set_health(reporter: &HealthReporter, status: ServingStatus) {
    reporter.set_service_status("", status).await;
    for name in SERVICE_NAMES {
        reporter.set_service_status(*name, status).await;
    }
}

/// Resolves on Ctrl-C or SIGTERM. The handlers are installed when this is called, not when
/// the future is first polled, so a signal that arrives while the server starts up is not
/// lost (nor does it kill the process with the default action). Call it from a runtime.
pub fn shutdown_signal() -> impl Future<Output = ()> + Send + 'static {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        let interrupt = signal(SignalKind::interrupt());
        let terminate = signal(SignalKind::terminate());
        async move {
            let wait = |s: std::io::Result<tokio::signal::unix::Signal>, name: &'static str| async move {
                match s {
                    Ok(mut s) => {
                        s.recv().await;
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, "cannot listen for {name}");
                        std::future::pending::<()>().await;
                    }
                }
            };
            tokio::select! {
                () = wait(interrupt, "Ctrl-C") => {},
                () = wait(terminate, "SIGTERM") => {},
            }
        }
    }
    #[cfg(not(unix))]
    {
        async {
            if let Err(e) = tokio::signal::ctrl_c().await {
                tracing::warn!(error = %e, "cannot listen for Ctrl-C");
                std::future::pending::<()>().await;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::redact_url;

    #[test]
    fn passwords_in_database_urls_are_redacted() {
        for (url, shown) in [
            ("sqlite://mantra.db", "sqlite://mantra.db"),
            ("sqlite:///data/mantra.db", "sqlite:///data/mantra.db"),
            (
                "postgres://u:secret@h:5432/db",
                "postgres://u:***@h:5432/db",
            ),
            ("postgres://u:pa/ss@h/db", "postgres://u:***@h/db"),
            ("postgres://u@h/db", "postgres://u@h/db"),
            (
                "postgres://h/db?user=u&password=secret&sslmode=require",
                "postgres://h/db?user=u&password=***&sslmode=require",
            ),
            ("not a url", "not a url"),
        ] {
            assert_eq!(redact_url(url), shown, "{url}");
        }
    }
}
