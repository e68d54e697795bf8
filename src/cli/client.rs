//! Connecting to a server, and reporting failures the same way for every command.

use super::ClientOpts;
use crate::error::Error;
use crate::proto;
use crate::proto::dataset_service_client::DatasetServiceClient;
use crate::server::MAX_MESSAGE_BYTES;
use crate::service::status::code_of;
use crate::transport::ClientChannel;
use crate::transport::{Credentials, client_endpoint, client_tls, with_credentials};
use std::fmt;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

/// A failed command: the gRPC code (when there is one) and the message.
#[derive(Debug)]
pub struct CliError {
    pub code: Option<Code>,
    pub message: String,
}

impl CliError {
    pub fn local(message: impl Into<String>) -> Self {
        CliError {
            code: None,
            message: message.into(),
        }
    }
}

impl fmt::Display for CliError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.code {
            Some(code) => write!(f, "{}: {}", code_name(code), self.message),
            None => f.write_str(&self.message),
        }
    }
}

impl From<tonic::Status> for CliError {
    fn from(status: tonic::Status) -> Self {
        CliError {
            code: Some(status.code()),
            message: status.message().to_owned(),
        }
    }
}

impl From<Error> for CliError {
    fn from(error: Error) -> Self {
        CliError {
            code: Some(code_of(&error)),
            message: error.to_string(),
        }
    }
}

pub use crate::service::status::code_name;

/// Follows `next_page_token` until the last page and returns every item. `fetch` gets the
/// page token and returns the page's items and the next token (empty at the end).
pub async fn collect_pages<T, F, Fut>(mut fetch: F) -> Result<Vec<T>, CliError>
where
    F: FnMut(String) -> Fut,
    Fut: std::future::Future<Output = Result<(Vec<T>, String), tonic::Status>>,
{
    let mut all = Vec::new();
    let mut token = String::new();
    loop {
        let (items, next) = fetch(token).await?;
        all.extend(items);
        if next.is_empty() {
            return Ok(all);
        }
        token = next;
    }
}

/// Opens a channel to `--server`.
/// Opens a channel to `--server`, over TLS for an `https://` URL (trusting `--ca`), with the
/// `--token` on every request.
pub async fn connect(opts: &ClientOpts) -> Result<ClientChannel, CliError> {
    let mut endpoint = client_endpoint(&opts.server)
        .map_err(|e| CliError::local(format!("--server: '{}' is not a URL: {e}", opts.server)))?;
    let https = opts.server.starts_with("https://");
    match (&opts.ca, https) {
        (Some(ca), false) => {
            return Err(CliError::local(format!(
                "--ca {}: needs an https:// --server, got {}",
                ca.display(),
                opts.server
            )));
        }
        (ca, true) => {
            let pem = match ca {
                Some(path) => Some(std::fs::read(path).map_err(|e| {
                    CliError::local(format!("--ca: cannot read {}: {e}", path.display()))
                })?),
                None => None,
            };
            endpoint = endpoint
                .tls_config(client_tls(pem.as_deref()))
                .map_err(|e| CliError::local(format!("--ca: {e}")))?;
        }
        (None, false) => {}
    }
    let credentials = Credentials::bearer(opts.token.as_deref().unwrap_or(""))
        .map_err(|e| CliError::local(format!("--token: {e}")))?;
    let channel = endpoint.connect().await.map_err(|e| CliError {
        code: Some(Code::Unavailable),
        message: format!("cannot connect to {}: {}", opts.server, error_chain(&e)),
    })?;
    Ok(with_credentials(channel, credentials))
}

/// An error with its causes, e.g. "transport error: invalid peer certificate: UnknownIssuer".
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(cause) = source {
        let line = cause.to_string();
        if !text.contains(&line) {
            text.push_str(": ");
            text.push_str(&line);
        }
        source = cause.source();
    }
    text
}

/// A data-set client with the message limits set explicitly.
pub async fn dataset_client(
    opts: &ClientOpts,
) -> Result<DatasetServiceClient<ClientChannel>, CliError> {
    Ok(DatasetServiceClient::new(connect(opts).await?)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

/// `mantra health`: exit 0 when the server reports SERVING.
pub async fn health(opts: &ClientOpts) -> Result<(), CliError> {
    let mut client = HealthClient::new(connect(opts).await?);
    let response = client
        .check(HealthCheckRequest {
            service: String::new(),
        })
        .await?
        .into_inner();
    let status = ServingStatus::try_from(response.status).unwrap_or(ServingStatus::Unknown);
    let name = status.as_str_name();
    if opts.json {
        println!(
            "{}",
            serde_json::json!({ "status": name, "server": opts.server })
        );
    } else {
        println!("{}: {name}", opts.server);
    }
    if status == ServingStatus::Serving {
        Ok(())
    } else {
        Err(CliError {
            code: Some(Code::Unavailable),
            message: format!("server reports {name}"),
        })
    }
}

/// A role given on the command line: its full name (`joint_position`, `joint_torque`, …) or
/// the short form of its column prefix (`q`, `dq`, `ddq`, `tau`).
/// A comma-separated column list (`--inputs`, `--source-columns`, …), sent as it is: the
/// server reads each entry as a column name or a role (`q`, `dq`, `ddq`, `tau`, `ee`, or a full
/// role name) and keeps the order, so `q,x,y,z` and `tau,ee` both work.
pub fn selection(list: Option<Vec<String>>) -> Option<proto::ColumnSelection> {
    Some(proto::ColumnSelection {
        entries: list?,
        ..Default::default()
    })
}

/// What `delete` prints.
pub fn report_deleted(opts: &ClientOpts, id: &str) {
    if opts.json {
        println!("{}", serde_json::json!({ "id": id, "deleted": true }));
    } else {
        println!("deleted {id}");
    }
}

/// Writes an exported message to `output` and reports it; `message` names its type.
pub fn write_export(
    opts: &ClientOpts,
    id: &str,
    data: &[u8],
    message: &str,
    output: &std::path::Path,
) -> Result<(), CliError> {
    std::fs::write(output, data)
        .map_err(|e| CliError::local(format!("cannot write {}: {e}", output.display())))?;
    if opts.json {
        println!(
            "{}",
            serde_json::json!({ "id": id, "bytes": data.len(), "output": output.display().to_string() })
        );
    } else {
        println!(
            "wrote {} bytes ({message}) to {}",
            data.len(),
            output.display()
        );
    }
    Ok(())
}
