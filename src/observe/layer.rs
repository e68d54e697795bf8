//! One log line and one metric sample per gRPC request, as a tower layer around tonic's
//! router.
//!
//! A request ends when its response body does, so the body is wrapped: the status code is
//! the `grpc-status` header of a trailers-only response (how tonic answers errors and unknown
//! methods) or the `grpc-status` trailer at the end of the body (every other response,
//! streams included), and the latency runs until that end. The request is recorded before
//! its last frame is handed to the connection, so a client that has seen the end of a call
//! finds it counted. A response dropped before its end (the client cancelled or went away,
//! or the server closed the connection) is recorded as `CANCELLED`; a response that ends
//! without any status as `UNKNOWN`; a body that fails as `INTERNAL`.
//!
//! The line is logged at info with the fields `method` (the request path,
//! `/mantra.v1.DatasetService/Upload`), `code` (`OK`, `NOT_FOUND`, …) and `latency_ms`,
//! except health checks, which are logged at debug: probes call them every few seconds and
//! would drown the rest.

use super::metrics::Metrics;
use crate::service::status::code_name;
use http::HeaderMap;
use http_body::{Body, Frame, SizeHint};
use pin_project_lite::pin_project;
use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll, ready};
use std::time::Instant;
use tonic::Code;
use tower_layer::Layer;
use tower_service::Service;

/// The path prefix of the health service, whose calls are logged at debug.
const HEALTH_PREFIX: &str = "/grpc.health.v1.Health/";

/// Wraps a service so that each request is logged and counted in `metrics` when it ends.
#[derive(Clone)]
pub struct RpcLayer {
    metrics: Metrics,
}

impl RpcLayer {
    pub fn new(metrics: Metrics) -> Self {
        RpcLayer { metrics }
    }
}

impl<S> Layer<S> for RpcLayer {
    type Service = RpcService<S>;

    fn layer(&self, inner: S) -> RpcService<S> {
        RpcService {
            inner,
            metrics: self.metrics.clone(),
        }
    }
}

/// The service made by [`RpcLayer`].
#[derive(Clone)]
pub struct RpcService<S> {
    inner: S,
    metrics: Metrics,
}

impl<S, ReqBody, ResBody> Service<http::Request<ReqBody>> for RpcService<S>
where
    S: Service<http::Request<ReqBody>, Response = http::Response<ResBody>>,
    ResBody: Body,
{
    type Response = http::Response<ObservedBody<ResBody>>;
    type Error = S::Error;
    type Future = ResponseFuture<S::Future>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<ReqBody>) -> Self::Future {
        let call = Call {
            metrics: self.metrics.clone(),
            path: request.uri().path().to_owned(),
            started: Instant::now(),
        };
        ResponseFuture {
            inner: self.inner.call(request),
            call: Some(call),
        }
    }
}

/// A request in flight: recorded exactly once, by [`Call::end`].
struct Call {
    metrics: Metrics,
    path: String,
    started: Instant,
}

impl Call {
    fn end(self, code: Code) {
        let elapsed = self.started.elapsed();
        self.metrics.record_rpc(&self.path, code, elapsed);
        // Microsecond resolution: enough, and short in the log.
        let latency_ms = (elapsed.as_secs_f64() * 1e6).round() / 1e3;
        let code = code_name(code);
        if self.path.starts_with(HEALTH_PREFIX) {
            tracing::debug!(method = %self.path, code = %code, latency_ms, "rpc");
        } else {
            tracing::info!(method = %self.path, code = %code, latency_ms, "rpc");
        }
    }
}

/// Ends `call`, if it has not ended yet, with `code`.
fn end(call: &mut Option<Call>, code: Code) {
    if let Some(call) = call.take() {
        call.end(code);
    }
}

/// The `grpc-status` in a header or trailer map, if any.
fn grpc_status(headers: &HeaderMap) -> Option<Code> {
    headers
        .get("grpc-status")
        .map(|v| Code::from_bytes(v.as_bytes()))
}

pin_project! {
    /// The response future of [`RpcService`]: wraps the body of the response.
    pub struct ResponseFuture<F> {
        #[pin]
        inner: F,
        call: Option<Call>,
    }

    impl<F> PinnedDrop for ResponseFuture<F> {
        fn drop(this: Pin<&mut Self>) {
            // Dropped before the service answered: the connection went away.
            end(this.project().call, Code::Cancelled);
        }
    }
}

impl<F, B, E> Future for ResponseFuture<F>
where
    F: Future<Output = Result<http::Response<B>, E>>,
    B: Body,
{
    type Output = Result<http::Response<ObservedBody<B>>, E>;

    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        let this = self.project();
        let result = ready!(this.inner.poll(cx));
        let mut call = this.call.take();
        Poll::Ready(match result {
            Ok(response) => {
                let header_code = grpc_status(response.headers());
                let (parts, body) = response.into_parts();
                if body.is_end_stream() {
                    // Trailers-only: the headers were the whole response.
                    end(&mut call, header_code.unwrap_or(Code::Unknown));
                }
                Ok(http::Response::from_parts(
                    parts,
                    ObservedBody {
                        inner: body,
                        call,
                        header_code,
                    },
                ))
            }
            Err(e) => {
                end(&mut call, Code::Unknown);
                Err(e)
            }
        })
    }
}

pin_project! {
    /// A response body that records its request when it ends.
    pub struct ObservedBody<B> {
        #[pin]
        inner: B,
        call: Option<Call>,
        // The status of a trailers-only response.
        header_code: Option<Code>,
    }

    impl<B> PinnedDrop for ObservedBody<B> {
        fn drop(this: Pin<&mut Self>) {
            end(this.project().call, Code::Cancelled);
        }
    }
}

impl<B: Body> Body for ObservedBody<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let mut this = self.project();
        let polled = ready!(this.inner.as_mut().poll_frame(cx));
        match &polled {
            Some(Ok(frame)) => {
                if let Some(trailers) = frame.trailers_ref() {
                    end(this.call, grpc_status(trailers).unwrap_or(Code::Unknown));
                } else if this.inner.is_end_stream() {
                    // The last data frame, and no trailers will follow.
                    end(this.call, this.header_code.unwrap_or(Code::Unknown));
                }
            }
            // The stream is reset; the client sees an internal error.
            Some(Err(_)) => end(this.call, Code::Internal),
            None => end(this.call, this.header_code.unwrap_or(Code::Unknown)),
        }
        Poll::Ready(polled)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}
