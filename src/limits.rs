//! The server-wide limit on RPCs in flight: past it a call is refused at once with
//! RESOURCE_EXHAUSTED instead of waiting in a queue that could grow without bound (compute
//! work queues for the bounded compute pool). Health checks (`Health/Check`) and the
//! inference protocol's `ServerLive` and `ServerReady` are never refused, so an overloaded
//! server still says it is alive; health `Watch` streams count.
//!
//! A call holds its place until its handler returns: for unary calls and uploads that is the
//! whole call; a streaming response (Download, Transform, Watch, Learn) holds it while the
//! handler sets the stream up, and each such stream is itself bounded by its channel.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use tokio::sync::Semaphore;

/// Probes that are never refused for load, so an overloaded server still says it is alive:
/// gRPC health checks and the inference protocol's liveness and readiness.
const EXEMPT_PATHS: &[&str] = &[
    "/grpc.health.v1.Health/Check",
    "/inference.GRPCInferenceService/ServerLive",
    "/inference.GRPCInferenceService/ServerReady",
];

/// RPCs in flight allowed at once, unless configured.
pub const DEFAULT_MAX_CONCURRENT_REQUESTS: usize = 256;

/// The tower layer; see the module docs.
#[derive(Debug, Clone)]
pub struct InFlightLayer {
    permits: Arc<Semaphore>,
    limit: usize,
}

impl InFlightLayer {
    pub fn new(limit: usize) -> Self {
        InFlightLayer {
            permits: Arc::new(Semaphore::new(limit)),
            limit,
        }
    }
}

impl InFlightLayer {
    /// A place among the calls in flight, held until dropped; `None` when all are taken. For
    /// calls that do not pass through the tower stack (the inference protocol's REST binding),
    /// so they share the gRPC calls' limit.
    pub fn try_acquire(&self) -> Option<tokio::sync::OwnedSemaphorePermit> {
        self.permits.clone().try_acquire_owned().ok()
    }

    /// Why a call was refused when no place was free.
    pub fn busy_message(&self) -> String {
        busy_message(self.limit)
    }
}

fn busy_message(limit: usize) -> String {
    format!(
        "the server is busy: {limit} calls are in flight, its limit (--max-concurrent-requests); \
         retry with backoff"
    )
}

impl<S> tower::Layer<S> for InFlightLayer {
    type Service = InFlight<S>;

    fn layer(&self, inner: S) -> Self::Service {
        InFlight {
            inner,
            permits: self.permits.clone(),
            limit: self.limit,
        }
    }
}

/// See [`InFlightLayer`].
#[derive(Debug, Clone)]
pub struct InFlight<S> {
    inner: S,
    permits: Arc<Semaphore>,
    limit: usize,
}

type BoxFuture<T> = Pin<Box<dyn Future<Output = T> + Send + 'static>>;

impl<S, B> tower::Service<http::Request<B>> for InFlight<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>
        + Clone
        + Send
        + 'static,
    S::Future: Send + 'static,
    B: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = BoxFuture<Result<S::Response, S::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        if EXEMPT_PATHS.contains(&request.uri().path()) {
            return Box::pin(inner.call(request));
        }
        match self.permits.clone().try_acquire_owned() {
            Ok(permit) => Box::pin(async move {
                let response = inner.call(request).await;
                drop(permit);
                response
            }),
            Err(_) => {
                let status = tonic::Status::resource_exhausted(busy_message(self.limit));
                Box::pin(async move { Ok(status.into_http()) })
            }
        }
    }
}
