//! HTTP/2 and gRPC settings shared by the server and every Rust client.
//!
//! Matrices stream in messages of a few MiB. With HTTP/2's default 64 KiB flow-control
//! window every 64 KiB would wait for a window update, so both sides open larger windows.
//!
//! Also the client side of access: [`Credentials`] on every request, TLS trust, and the
//! in-process listener experiment jobs reach their own server through.

use crate::tenant::Tenant;
use std::fmt;
use std::io;
use tokio::io::DuplexStream;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Status;
use tonic::metadata::{AsciiMetadataKey, AsciiMetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

/// The gRPC message-size limit on both sides. Matrices are streamed in chunks well below it.
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;
/// HTTP/2 flow-control window of one stream.
pub const STREAM_WINDOW_BYTES: u32 = 8 << 20;
/// HTTP/2 flow-control window of one connection (shared by its streams).
pub const CONNECTION_WINDOW_BYTES: u32 = 32 << 20;
/// The largest HTTP/2 frame either side accepts (SETTINGS_MAX_FRAME_SIZE). The default,
/// 16 KiB, cuts a 4 MiB data message into 256 frames, each its own write and wake-up; the
/// protocol allows up to 16 MiB − 1.
pub const MAX_FRAME_BYTES: u32 = 1 << 20;

/// A client endpoint for `url` with the windows above and TCP_NODELAY.
pub fn client_endpoint(url: &str) -> Result<Endpoint, tonic::transport::Error> {
    Ok(Endpoint::from_shared(url.to_owned())?
        .tcp_nodelay(true)
        .initial_stream_window_size(STREAM_WINDOW_BYTES)
        .initial_connection_window_size(CONNECTION_WINDOW_BYTES)
        .max_frame_size(MAX_FRAME_BYTES))
}

/// A client channel that adds the caller's credentials to every request: what every Rust
/// client of mantra (the CLI, the simulator, experiment jobs) talks through.
pub type ClientChannel = InterceptedService<Channel, Credentials>;

/// Metadata sent with every request: `authorization: Bearer <token>` for a server with a
/// token file, or the tenant header of the in-process listener (experiment jobs); nothing
/// for an open server.
#[derive(Clone, Default)]
pub struct Credentials {
    metadata: Vec<(AsciiMetadataKey, AsciiMetadataValue)>,
}

impl fmt::Debug for Credentials {
    /// Never prints a token.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let keys: Vec<&str> = self.metadata.iter().map(|(k, _)| k.as_str()).collect();
        f.debug_struct("Credentials").field("keys", &keys).finish()
    }
}

impl Credentials {
    /// No credentials (an open server).
    pub fn none() -> Self {
        Credentials::default()
    }

    /// A bearer token; an empty token means none.
    pub fn bearer(token: &str) -> Result<Self, String> {
        let token = token.trim();
        if token.is_empty() {
            return Ok(Credentials::none());
        }
        let value = AsciiMetadataValue::try_from(format!("Bearer {token}"))
            .map_err(|_| "the token must be visible ASCII".to_owned())?;
        Ok(Credentials {
            metadata: vec![(AsciiMetadataKey::from_static("authorization"), value)],
        })
    }

    /// The tenant header of the in-process listener ([`crate::auth::Authenticator::InProcess`]).
    pub fn in_process(tenant: &Tenant) -> Self {
        let value = AsciiMetadataValue::try_from(tenant.as_str())
            .expect("tenant names are ASCII letters, digits, '.', '_' and '-'");
        Credentials {
            metadata: vec![(
                AsciiMetadataKey::from_static(crate::auth::IN_PROCESS_TENANT_HEADER),
                value,
            )],
        }
    }
}

impl Interceptor for Credentials {
    fn call(&mut self, mut request: tonic::Request<()>) -> Result<tonic::Request<()>, Status> {
        for (key, value) in &self.metadata {
            request.metadata_mut().insert(key.clone(), value.clone());
        }
        Ok(request)
    }
}

/// `channel` with `credentials` on every request.
pub fn with_credentials(channel: Channel, credentials: Credentials) -> ClientChannel {
    InterceptedService::new(channel, credentials)
}

/// TLS for a client: trust the PEM certificates of `ca` (the server's own self-signed
/// certificate, or the CA that signed it), else the web's public roots.
pub fn client_tls(ca_pem: Option<&[u8]>) -> ClientTlsConfig {
    let config = ClientTlsConfig::new();
    match ca_pem {
        Some(pem) => config.ca_certificate(Certificate::from_pem(pem)),
        None => config.with_webpki_roots(),
    }
}

/// Connections waiting to be served by the in-process listener.
const IN_PROCESS_BACKLOG: usize = 64;
/// The in-process pipe's buffer each way.
const IN_PROCESS_PIPE_BYTES: usize = 1 << 20;

/// Opens connections to this process's in-process listener: an HTTP/2 connection over an
/// in-memory pipe, with no socket, so only code in this process can reach it. Experiment
/// jobs use it to run as clients of their own server whatever its address, TLS and tokens.
#[derive(Clone, Debug)]
pub struct InProcessConnector {
    pipes: mpsc::Sender<DuplexStream>,
}

/// The server's side: a stream of accepted pipes for `serve_with_incoming`.
pub type InProcessIncoming = futures_util::stream::Map<
    ReceiverStream<DuplexStream>,
    fn(DuplexStream) -> io::Result<DuplexStream>,
>;

/// A connector and the incoming stream it feeds.
pub fn in_process_listener() -> (InProcessConnector, InProcessIncoming) {
    let (tx, rx) = mpsc::channel(IN_PROCESS_BACKLOG);
    let accept: fn(DuplexStream) -> io::Result<DuplexStream> = Ok;
    (
        InProcessConnector { pipes: tx },
        futures_util::StreamExt::map(ReceiverStream::new(rx), accept),
    )
}

impl InProcessConnector {
    /// A channel to the in-process listener, acting for `tenant`.
    pub async fn connect(&self, tenant: &Tenant) -> Result<ClientChannel, Status> {
        let pipes = self.pipes.clone();
        let endpoint = client_endpoint("http://in-process.mantra.invalid")
            .map_err(|e| Status::internal(format!("in-process endpoint: {e}")))?;
        let channel = endpoint
            .connect_with_connector(tower::service_fn(move |_: http::Uri| {
                let pipes = pipes.clone();
                async move {
                    let (client, server) = tokio::io::duplex(IN_PROCESS_PIPE_BYTES);
                    pipes.send(server).await.map_err(|_| {
                        io::Error::new(io::ErrorKind::BrokenPipe, "the server is shutting down")
                    })?;
                    Ok::<_, io::Error>(hyper_util::rt::TokioIo::new(client))
                }
            }))
            .await
            .map_err(|e| {
                Status::unavailable(format!("cannot reach this server in-process: {e}"))
            })?;
        Ok(with_credentials(channel, Credentials::in_process(tenant)))
    }
}
