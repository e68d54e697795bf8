//! Observability: how the server logs ([`logging`]), one log line and two metric samples per
//! request ([`layer`]), and the Prometheus metrics with their `/metrics` endpoint
//! ([`metrics`]).

pub mod layer;
pub mod logging;
pub mod metrics;
