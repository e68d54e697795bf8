//! Observability: how the server logs ([`logging`]).

pub mod logging;
