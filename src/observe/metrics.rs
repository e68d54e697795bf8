//! Prometheus metrics and the `GET /metrics` endpoint.
//!
//! | metric | type | labels | recorded |
//! |---|---|---|---|
//! | `mantra_rpc_requests_total` | counter | `method`, `code` | when an RPC's response ends ([`super::layer`]) |
//! | `mantra_rpc_duration_seconds` | histogram | `method` | same; a stream counts until its end |
//! | `mantra_job_duration_seconds` | histogram | `kind`, `outcome` | when a worker stores a job's outcome (`finished`, `failed`, `cancelled`), timed from the start of that attempt |
//! | `mantra_jobs_queued` | gauge | | at scrape time, from the store |
//! | `mantra_dataset_bytes_stored` | gauge | | at scrape time, from the store: bytes of published data sets |
//!
//! The two gauges are read from the database on every scrape rather than tracked in memory,
//! so they are right when several servers share one database (each reports the shared
//! totals). The `method` label takes only the methods this server serves, read from the
//! descriptor sets it serves by reflection; any other path counts as [`UNKNOWN_METHOD`], so
//! a client cannot grow the label set. Each [`Metrics`] owns its registry (not the
//! process-global one), so several servers in one process keep separate counts.

use crate::error::Error;
use crate::service::status::code_name;
use crate::store::{JobState, Store};
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use prometheus::core::Collector;
use prometheus::{
    Encoder, HistogramOpts, HistogramVec, IntCounterVec, IntGauge, Opts, Registry, TextEncoder,
};
use prost::Message;
use std::collections::HashSet;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

/// The `method` label of a request whose path is not a method this server serves.
pub const UNKNOWN_METHOD: &str = "unknown";

/// How long a stopping endpoint waits for scrapes in flight.
const STOP_TIMEOUT: Duration = Duration::from_secs(5);

/// The descriptor sets of every service the server registers: its own, health, and both
/// reflection versions.
const SERVED_DESCRIPTOR_SETS: &[&[u8]] = &[
    crate::proto::FILE_DESCRIPTOR_SET,
    tonic_health::pb::FILE_DESCRIPTOR_SET,
    tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET,
    tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET,
];

/// One server's metrics; cheap to clone (every part is shared).
#[derive(Clone)]
pub struct Metrics {
    registry: Registry,
    rpc_requests: IntCounterVec,
    rpc_duration: HistogramVec,
    job_duration: HistogramVec,
    jobs_queued: IntGauge,
    dataset_bytes: IntGauge,
    /// `/package.Service/Method` of every served method.
    methods: Arc<HashSet<String>>,
}

impl Metrics {
    /// A registry holding every metric at zero.
    pub fn new() -> Result<Metrics, Error> {
        let registry = Registry::new();
        // 1 ms to about 4 min: unary calls, uploads and downloads of large data sets.
        let rpc_buckets = prometheus::exponential_buckets(0.001, 4.0, 10).map_err(internal)?;
        // 10 ms to about 45 min: from a quick fit to a long hyperparameter search.
        let job_buckets = prometheus::exponential_buckets(0.01, 4.0, 11).map_err(internal)?;
        let rpc_requests = IntCounterVec::new(
            Opts::new(
                "mantra_rpc_requests_total",
                "gRPC requests by method and status code.",
            ),
            &["method", "code"],
        )
        .map_err(internal)?;
        let rpc_duration = HistogramVec::new(
            HistogramOpts::new(
                "mantra_rpc_duration_seconds",
                "gRPC request latency, until the response ends (a stream counts until its end).",
            )
            .buckets(rpc_buckets),
            &["method"],
        )
        .map_err(internal)?;
        let job_duration = HistogramVec::new(
            HistogramOpts::new(
                "mantra_job_duration_seconds",
                "Batch job attempts that stored an outcome, by kind and outcome, from the start of the attempt.",
            )
            .buckets(job_buckets),
            &["kind", "outcome"],
        )
        .map_err(internal)?;
        let jobs_queued = IntGauge::new(
            "mantra_jobs_queued",
            "Jobs waiting for a worker (all servers on the database).",
        )
        .map_err(internal)?;
        let dataset_bytes = IntGauge::new(
            "mantra_dataset_bytes_stored",
            "Bytes of the published data sets (all servers on the database).",
        )
        .map_err(internal)?;
        let collectors: [Box<dyn Collector>; 5] = [
            Box::new(rpc_requests.clone()),
            Box::new(rpc_duration.clone()),
            Box::new(job_duration.clone()),
            Box::new(jobs_queued.clone()),
            Box::new(dataset_bytes.clone()),
        ];
        for c in collectors {
            registry.register(c).map_err(internal)?;
        }
        Ok(Metrics {
            registry,
            rpc_requests,
            rpc_duration,
            job_duration,
            jobs_queued,
            dataset_bytes,
            methods: Arc::new(method_paths(SERVED_DESCRIPTOR_SETS)?),
        })
    }

    /// The `method` label for a request path: the path if it names a served method, else
    /// [`UNKNOWN_METHOD`].
    pub fn method_label<'a>(&self, path: &'a str) -> &'a str {
        if self.methods.contains(path) {
            path
        } else {
            UNKNOWN_METHOD
        }
    }

    /// Counts one ended RPC and its latency.
    pub fn record_rpc(&self, path: &str, code: tonic::Code, elapsed: Duration) {
        let method = self.method_label(path);
        self.rpc_requests
            .with_label_values(&[method, code_name(code)])
            .inc();
        self.rpc_duration
            .with_label_values(&[method])
            .observe(elapsed.as_secs_f64());
    }

    /// Times one job attempt whose outcome was stored. `kind` is a validated job kind and
    /// `outcome` one of the final states, so both label sets are small and fixed.
    pub fn record_job(&self, kind: &str, outcome: &str, elapsed: Duration) {
        self.job_duration
            .with_label_values(&[kind, outcome])
            .observe(elapsed.as_secs_f64());
    }

    /// The exposition text with the gauges read from `store` now, and its content type.
    pub async fn render(&self, store: &Store) -> Result<(String, String), Error> {
        self.jobs_queued
            .set(store.count_jobs_in_state(JobState::Queued).await? as i64);
        self.dataset_bytes.set(store.dataset_bytes_stored().await?);
        let encoder = TextEncoder::new();
        let text = encoder
            .encode_to_string(&self.registry.gather())
            .map_err(internal)?;
        Ok((encoder.format_type().to_string(), text))
    }
}

fn internal(e: prometheus::Error) -> Error {
    Error::Internal(format!("metrics: {e}"))
}

/// `/package.Service/Method` for every method of every service in the encoded descriptor
/// sets: the paths gRPC requests use.
fn method_paths(encoded_sets: &[&[u8]]) -> Result<HashSet<String>, Error> {
    let mut paths = HashSet::new();
    for encoded in encoded_sets {
        let set = prost_types::FileDescriptorSet::decode(*encoded).map_err(|e| {
            Error::Internal(format!("a served descriptor set does not decode: {e}"))
        })?;
        for file in &set.file {
            let prefix = match file.package() {
                "" => String::new(),
                package => format!("{package}."),
            };
            for service in &file.service {
                for method in &service.method {
                    paths.insert(format!("/{prefix}{}/{}", service.name(), method.name()));
                }
            }
        }
    }
    Ok(paths)
}

/// The bound metrics port, from [`Application::build`](crate::server::Application::build).
pub struct MetricsListener {
    listener: TcpListener,
    local_addr: SocketAddr,
}

impl MetricsListener {
    /// Binds `addr` (`HOST:PORT`; port 0 picks a free port).
    pub async fn bind(addr: &str) -> Result<MetricsListener, Error> {
        let cannot = |e: std::io::Error| {
            Error::invalid("metrics_addr", format!("cannot listen on {addr}: {e}"))
        };
        let listener = TcpListener::bind(addr).await.map_err(cannot)?;
        let local_addr = listener.local_addr().map_err(cannot)?;
        Ok(MetricsListener {
            listener,
            local_addr,
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// Serves `GET /metrics` (every other path is 404) until [`MetricsServer::stop`].
    pub fn serve(self, metrics: Metrics, store: Store) -> MetricsServer {
        let router = axum::Router::new()
            .route("/metrics", axum::routing::get(scrape))
            .with_state(Scrape { metrics, store });
        let (stop, stopped) = oneshot::channel::<()>();
        tracing::info!(addr = %self.local_addr, "metrics serving on /metrics");
        let task = tokio::spawn(async move {
            let served = axum::serve(self.listener, router)
                .with_graceful_shutdown(async {
                    let _ = stopped.await;
                })
                .await;
            if let Err(e) = served {
                tracing::warn!(error = %e, "the metrics endpoint failed");
            }
        });
        MetricsServer { stop, task }
    }
}

/// The running metrics endpoint.
pub struct MetricsServer {
    stop: oneshot::Sender<()>,
    task: JoinHandle<()>,
}

impl MetricsServer {
    /// Stops accepting scrapes, lets those in flight finish (a few seconds at most) and
    /// returns.
    pub async fn stop(self) {
        let _ = self.stop.send(());
        let abort = self.task.abort_handle();
        if tokio::time::timeout(STOP_TIMEOUT, self.task).await.is_err() {
            abort.abort();
        }
    }
}

#[derive(Clone)]
struct Scrape {
    metrics: Metrics,
    store: Store,
}

async fn scrape(State(s): State<Scrape>) -> Response {
    match s.metrics.render(&s.store).await {
        Ok((content_type, text)) => ([(header::CONTENT_TYPE, content_type)], text).into_response(),
        Err(e) => {
            // A failed scrape, not stale gauges: Prometheus records it as one.
            tracing::warn!(error = %e, "metrics scrape failed");
            (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn served_methods_keep_their_path_and_any_other_path_is_unknown() {
        let m = Metrics::new().unwrap();
        for path in [
            "/mantra.v1.DatasetService/Upload",
            "/mantra.v1.JobService/Watch",
            "/grpc.health.v1.Health/Check",
            "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
            "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
        ] {
            assert_eq!(m.method_label(path), path);
        }
        for path in [
            "/mantra.v1.DatasetService/Nope",
            "/mantra.v1.DatasetService",
            "/",
            "",
            "/mantra.v1.DatasetService/Upload/extra",
        ] {
            assert_eq!(m.method_label(path), UNKNOWN_METHOD, "{path}");
        }
    }

    #[test]
    fn an_rpc_is_counted_under_its_method_and_code_name() {
        let m = Metrics::new().unwrap();
        m.record_rpc(
            "/mantra.v1.DatasetService/Get",
            tonic::Code::NotFound,
            Duration::from_millis(3),
        );
        m.record_rpc("/x.Y/Z", tonic::Code::Unimplemented, Duration::ZERO);
        let text = TextEncoder::new()
            .encode_to_string(&m.registry.gather())
            .unwrap();
        assert!(text.contains(
            "mantra_rpc_requests_total{code=\"NOT_FOUND\",method=\"/mantra.v1.DatasetService/Get\"} 1\n"
        ), "{text}");
        assert!(
            text.contains(
                "mantra_rpc_requests_total{code=\"UNIMPLEMENTED\",method=\"unknown\"} 1\n"
            )
        );
        assert!(text.contains(
            "mantra_rpc_duration_seconds_count{method=\"/mantra.v1.DatasetService/Get\"} 1\n"
        ));
        assert!(!text.contains("x.Y"));
    }
}
