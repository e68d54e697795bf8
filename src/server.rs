//! Start-up: open the store, bind the port, assemble the gRPC services, serve until a
//! shutdown signal. Binding happens in [`Application::build`], so tests can ask for port 0
//! and read the real address back before serving.

use crate::error::Error;
use crate::observe::layer::RpcLayer;
use crate::observe::metrics::{Metrics, MetricsListener};
use crate::proto::alignment_service_server::AlignmentServiceServer;
use crate::proto::dataset_service_server::DatasetServiceServer;
use crate::proto::job_service_server::JobServiceServer;
use crate::proto::model_service_server::ModelServiceServer;
use crate::service::{
    AlignmentService, DatasetService, JobConfig, JobHub, JobService, ModelService,
};
use crate::store::Store;
use std::future::Future;
use std::net::SocketAddr;
use tonic::transport::Server;
use tonic::transport::server::TcpIncoming;
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

pub use crate::transport::MAX_MESSAGE_BYTES;
use crate::transport::{CONNECTION_WINDOW_BYTES, STREAM_WINDOW_BYTES};
/// Default limit on the size of one data set.
pub const DEFAULT_MAX_DATASET_BYTES: u64 = 2 << 30;

/// After a shutdown signal, how long requests in flight (and open watch streams) may take
/// before the server closes anyway.
const DRAIN_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(15);

/// Service names reported by the health service, besides the overall "" entry.
const SERVICE_NAMES: &[&str] = &[
    "mantra.v1.DatasetService",
    "mantra.v1.AlignmentService",
    "mantra.v1.ModelService",
    "mantra.v1.JobService",
];

/// How the server is configured.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// `HOST:PORT`; port 0 picks a free port.
    pub addr: String,
    /// e.g. `sqlite://mantra.db`.
    pub db_url: String,
    pub max_dataset_bytes: u64,
    /// Batch jobs: workers, attempts, lease.
    pub jobs: JobConfig,
    /// `HOST:PORT` for Prometheus metrics on `GET /metrics`; `None` serves none.
    pub metrics_addr: Option<String>,
}

/// A bound, ready-to-run server.
pub struct Application {
    incoming: TcpIncoming,
    local_addr: SocketAddr,
    store: Store,
    max_dataset_bytes: u64,
    jobs: JobConfig,
    metrics_listener: Option<MetricsListener>,
}

impl Application {
    /// Opens the database (running migrations) and binds the listening socket.
    pub async fn build(config: ServerConfig) -> Result<Self, Error> {
        let store = Store::open(&config.db_url).await?;
        let removed = store.remove_pending_uploads().await?;
        if removed > 0 {
            tracing::info!(removed, "removed uploads left incomplete by an earlier run");
        }
        // This server owns its SQLite file: every job still marked running was running in an
        // earlier process that is gone. Back on the queue with the attempt counted (or failed
        // past the attempt limit, or cancelled if Cancel had been called).
        let moved = store
            .requeue_expired_jobs(i64::MAX, &crate::store::now_rfc3339())
            .await?;
        moved.log("jobs that were running when the last server stopped were recovered");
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
        Ok(Application {
            incoming,
            local_addr,
            store,
            max_dataset_bytes: config.max_dataset_bytes,
            jobs: config.jobs,
            metrics_listener,
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// The bound metrics address, when metrics are served.
    pub fn metrics_addr(&self) -> Option<SocketAddr> {
        self.metrics_listener.as_ref().map(|l| l.local_addr())
    }

    /// Serves until `shutdown` resolves; then health turns NOT_SERVING, new connections are
    /// refused, and requests in flight finish.
    pub async fn run_until(self, shutdown: impl Future<Output = ()> + Send) -> Result<(), Error> {
        let metrics = Metrics::new()?;
        let (reporter, health_service) = tonic_health::server::health_reporter();
        set_health(&reporter, ServingStatus::Serving).await;

        let reflection_v1 = reflection_builder()
            .build_v1()
            .map_err(|e| Error::Internal(format!("reflection: {e}")))?;
        let reflection_v1alpha = reflection_builder()
            .build_v1alpha()
            .map_err(|e| Error::Internal(format!("reflection: {e}")))?;
        let datasets = DatasetServiceServer::new(DatasetService::new(
            self.store.clone(),
            self.max_dataset_bytes,
        ))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let alignment_service = AlignmentService::new(self.store.clone(), self.max_dataset_bytes);
        let alignments = AlignmentServiceServer::new(alignment_service.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let (models_down, models_down_rx) = tokio::sync::watch::channel(false);
        let model_service = ModelService::new(self.store.clone(), models_down_rx);
        let models = ModelServiceServer::new(model_service.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        // Jobs run through the same services as the RPCs (one Learn-lease set, one cache).
        let hub = JobHub::new(
            self.store.clone(),
            alignment_service,
            model_service,
            self.jobs.clone(),
            self_url(self.local_addr),
        );
        let _ = hub.metrics.set(metrics.clone());
        let (jobs_down, jobs_down_rx) = tokio::sync::watch::channel(false);
        let job_tasks = crate::service::jobs::runner::spawn(hub.clone(), jobs_down_rx);
        let jobs = JobServiceServer::new(JobService::new(hub))
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);

        let metrics_server = self
            .metrics_listener
            .map(|l| l.serve(metrics.clone(), self.store.clone()));
        tracing::info!(addr = %self.local_addr, "mantra serving");
        let draining = tokio::sync::Notify::new();
        let signal = async {
            shutdown.await;
            tracing::info!("shutting down: health NOT_SERVING, draining requests");
            set_health(&reporter, ServingStatus::NotServing).await;
            // Open Learn streams persist their models and end; running jobs go back on the
            // queue (uncounted) for the next start.
            let _ = models_down.send(true);
            let _ = jobs_down.send(true);
            draining.notify_one();
        };
        let serve = Server::builder()
            // Find dead peers of long streams (a Learn stream holds its model).
            .http2_keepalive_interval(Some(std::time::Duration::from_secs(30)))
            .http2_keepalive_timeout(Some(std::time::Duration::from_secs(20)))
            .initial_stream_window_size(STREAM_WINDOW_BYTES)
            .initial_connection_window_size(CONNECTION_WINDOW_BYTES)
            .layer(RpcLayer::new(metrics))
            .add_service(health_service)
            .add_service(reflection_v1)
            .add_service(reflection_v1alpha)
            .add_service(datasets)
            .add_service(alignments)
            .add_service(models)
            .add_service(jobs)
            .serve_with_incoming_shutdown(self.incoming, signal);
        let served = tokio::select! {
            served = serve => served,
            () = async {
                draining.notified().await;
                tokio::time::sleep(DRAIN_TIMEOUT).await;
            } => {
                tracing::warn!(timeout = ?DRAIN_TIMEOUT, "requests still open after the drain timeout; closing");
                Ok(())
            }
        };
        // The workers have returned their jobs (or their leases will expire).
        let _ = jobs_down.send(true);
        for task in job_tasks {
            let _ = tokio::time::timeout(DRAIN_TIMEOUT, task).await;
        }
        if let Some(m) = metrics_server {
            m.stop().await;
        }
        self.store.close().await;
        served.map_err(|e| Error::Internal(format!("server failed: {e}")))
    }
}

/// The URL a job uses to reach this server (experiment jobs run as its client): the bound
/// address, with an unspecified IP replaced by loopback.
fn self_url(addr: SocketAddr) -> String {
    let ip = match addr.ip() {
        std::net::IpAddr::V4(ip) if ip.is_unspecified() => std::net::Ipv4Addr::LOCALHOST.into(),
        std::net::IpAddr::V6(ip) if ip.is_unspecified() => std::net::Ipv6Addr::LOCALHOST.into(),
        ip => ip,
    };
    format!("http://{}", SocketAddr::new(ip, addr.port()))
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

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::warn!(error = %e, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::warn!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {},
        () = terminate => {},
    }
}
