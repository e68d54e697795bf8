//! HTTP/2 and gRPC settings shared by the server and every Rust client.
//!
//! Matrices stream in messages of a few MiB. With HTTP/2's default 64 KiB flow-control
//! window every 64 KiB would wait for a window update, so both sides open larger windows.

use tonic::transport::Endpoint;

/// The gRPC message-size limit on both sides. Matrices are streamed in chunks well below it.
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;
/// HTTP/2 flow-control window of one stream.
pub const STREAM_WINDOW_BYTES: u32 = 8 << 20;
/// HTTP/2 flow-control window of one connection (shared by its streams).
pub const CONNECTION_WINDOW_BYTES: u32 = 32 << 20;

/// A client endpoint for `url` with the windows above and TCP_NODELAY.
pub fn client_endpoint(url: &str) -> Result<Endpoint, tonic::transport::Error> {
    Ok(Endpoint::from_shared(url.to_owned())?
        .tcp_nodelay(true)
        .initial_stream_window_size(STREAM_WINDOW_BYTES)
        .initial_connection_window_size(CONNECTION_WINDOW_BYTES))
}
