//! Bearer tokens: the token file, fresh tokens, and the tower layer that names the caller
//! of every request.
//!
//! The token file lists tokens by their SHA-256 digest, never in clear:
//!
//! ```toml
//! [[token]]
//! sha256 = "<64 hex digits of sha256(token)>"
//! tenant = "team-a"
//! read_only = false
//! ```
//!
//! A client sends `authorization: Bearer <token>`. The layer hashes the token and compares
//! the digest with every listed one in constant time (no early exit, so the time taken says
//! nothing about which digest, or how much of one, matched). Health, reflection and the
//! inference protocol's ServerLive and ServerReady stay open. Without a token file every
//! caller is the open [`Caller`].
//!
//! Read-only tokens are refused, with PERMISSION_DENIED, on every method that writes; the
//! table [`METHOD_ACCESS`] says which those are (a test checks it covers every method of
//! `proto/`). `Transform` reads unless it is asked to store its output, which its handler
//! checks.

use crate::error::{Error, Result};
use crate::tenant::{Caller, Tenant};
use serde::Deserialize;
use sha2::{Digest, Sha256};
use std::future::Future;
use std::path::Path;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use subtle::ConstantTimeEq;

/// Does a method only read, or may it write?
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    Read,
    Write,
}

/// Every `mantra.v1` and `inference` method and whether it writes.
pub const METHOD_ACCESS: &[(&str, Access)] = &[
    ("/mantra.v1.DatasetService/Upload", Access::Write),
    ("/mantra.v1.DatasetService/Get", Access::Read),
    ("/mantra.v1.DatasetService/List", Access::Read),
    ("/mantra.v1.DatasetService/Download", Access::Read),
    ("/mantra.v1.DatasetService/Delete", Access::Write),
    ("/mantra.v1.DatasetService/Resample", Access::Write),
    ("/mantra.v1.DatasetService/ResampleCommon", Access::Write),
    ("/mantra.v1.DatasetService/Derive", Access::Write),
    ("/mantra.v1.DatasetService/Slice", Access::Write),
    ("/mantra.v1.AlignmentService/Fit", Access::Write),
    ("/mantra.v1.AlignmentService/Get", Access::Read),
    ("/mantra.v1.AlignmentService/List", Access::Read),
    ("/mantra.v1.AlignmentService/Delete", Access::Write),
    ("/mantra.v1.AlignmentService/Export", Access::Read),
    // Writes only with `store_as`; the handler checks that.
    ("/mantra.v1.AlignmentService/Transform", Access::Read),
    ("/mantra.v1.AlignmentService/Sweep", Access::Read),
    ("/mantra.v1.ModelService/Train", Access::Write),
    ("/mantra.v1.ModelService/Predict", Access::Read),
    ("/mantra.v1.ModelService/Learn", Access::Write),
    ("/mantra.v1.ModelService/Get", Access::Read),
    ("/mantra.v1.ModelService/List", Access::Read),
    ("/mantra.v1.ModelService/Delete", Access::Write),
    ("/mantra.v1.ModelService/Export", Access::Read),
    ("/mantra.v1.JobService/Submit", Access::Write),
    ("/mantra.v1.JobService/Get", Access::Read),
    ("/mantra.v1.JobService/List", Access::Read),
    ("/mantra.v1.JobService/Watch", Access::Read),
    ("/mantra.v1.JobService/Cancel", Access::Write),
    // The Open Inference Protocol only reads (ServerLive and ServerReady are open).
    ("/inference.GRPCInferenceService/ServerLive", Access::Read),
    ("/inference.GRPCInferenceService/ServerReady", Access::Read),
    ("/inference.GRPCInferenceService/ModelReady", Access::Read),
    (
        "/inference.GRPCInferenceService/ServerMetadata",
        Access::Read,
    ),
    (
        "/inference.GRPCInferenceService/ModelMetadata",
        Access::Read,
    ),
    ("/inference.GRPCInferenceService/ModelInfer", Access::Read),
    (
        "/inference.GRPCInferenceService/RepositoryIndex",
        Access::Read,
    ),
];

/// Services anyone may call without a token: health, reflection, and the inference
/// protocol's liveness and readiness probes (which say nothing about any tenant's data).
const OPEN_PREFIXES: &[&str] = &[
    "/grpc.health.v1.Health/",
    "/grpc.reflection.",
    "/inference.GRPCInferenceService/ServerLive",
    "/inference.GRPCInferenceService/ServerReady",
];

/// The access a method path needs; unknown paths count as writes (they end UNIMPLEMENTED).
pub fn access_of(path: &str) -> Access {
    METHOD_ACCESS
        .iter()
        .find(|(p, _)| *p == path)
        .map_or(Access::Write, |(_, a)| *a)
}

/// SHA-256 of a token, as 64 lower-case hex digits (what the token file holds).
pub fn token_digest_hex(token: &str) -> String {
    Sha256::digest(token.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// A fresh random token: `mt_` and 64 hex digits (256 bits from the OS generator).
pub fn new_token() -> String {
    let bytes: [u8; 32] = rand::random();
    let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    format!("mt_{hex}")
}

/// The lines of a token file for `token`.
pub fn token_file_entry(token: &str, tenant: &Tenant, read_only: bool) -> String {
    format!(
        "[[token]]\nsha256 = \"{}\"\ntenant = \"{tenant}\"\nread_only = {read_only}\n",
        token_digest_hex(token)
    )
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TokenFileToml {
    #[serde(default)]
    token: Vec<TokenEntryToml>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TokenEntryToml {
    sha256: String,
    tenant: String,
    #[serde(default)]
    read_only: bool,
}

#[derive(Debug, Clone)]
struct TokenEntry {
    digest: [u8; 32],
    caller: Caller,
}

/// The tokens a server accepts.
#[derive(Debug, Clone)]
pub struct TokenTable {
    entries: Vec<TokenEntry>,
}

impl TokenTable {
    /// Reads and checks a token file; errors name the file and the entry.
    pub fn load(path: &Path) -> Result<TokenTable> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            Error::invalid(
                "auth_tokens",
                format!("cannot read {}: {e}", path.display()),
            )
        })?;
        TokenTable::parse(&text)
            .map_err(|e| Error::invalid("auth_tokens", format!("{}: {e}", path.display())))
    }

    /// Parses the TOML of a token file.
    pub fn parse(text: &str) -> Result<TokenTable, String> {
        let file: TokenFileToml = toml::from_str(text).map_err(|e| e.message().to_owned())?;
        if file.token.is_empty() {
            return Err("lists no [[token]] entries; nobody could call the server".into());
        }
        let mut entries: Vec<TokenEntry> = Vec::with_capacity(file.token.len());
        for (i, raw) in file.token.iter().enumerate() {
            let digest = parse_digest(&raw.sha256)
                .ok_or_else(|| format!("token[{i}].sha256: expected 64 hex digits"))?;
            let tenant = Tenant::parse(&raw.tenant, &format!("token[{i}].tenant"))
                .map_err(|e| e.to_string())?;
            if entries.iter().any(|e| e.digest == digest) {
                return Err(format!("token[{i}].sha256: listed twice"));
            }
            entries.push(TokenEntry {
                digest,
                caller: Caller {
                    tenant,
                    read_only: raw.read_only,
                },
            });
        }
        Ok(TokenTable { entries })
    }

    /// How many tokens, and how many tenants, the table holds (for the start-up log).
    pub fn summary(&self) -> (usize, usize) {
        let mut tenants: Vec<&str> = self
            .entries
            .iter()
            .map(|e| e.caller.tenant.as_str())
            .collect();
        tenants.sort_unstable();
        tenants.dedup();
        (self.entries.len(), tenants.len())
    }

    /// The caller a token belongs to. Every digest is compared, in constant time each.
    pub fn caller_of(&self, token: &str) -> Option<Caller> {
        let digest: [u8; 32] = Sha256::digest(token.as_bytes()).into();
        let mut found = None;
        for entry in &self.entries {
            if bool::from(entry.digest.ct_eq(&digest)) {
                found = Some(&entry.caller);
            }
        }
        found.cloned()
    }
}

fn parse_digest(hex: &str) -> Option<[u8; 32]> {
    let hex = hex.trim();
    if hex.len() != 64 || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, byte) in out.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(out)
}

/// How a server decides who calls.
#[derive(Debug, Clone)]
pub enum Authenticator {
    /// No token file: everyone is the open caller.
    Open,
    /// Bearer tokens from a token file.
    Tokens(Arc<TokenTable>),
    /// The in-process listener jobs use to reach their own server (no socket): the caller
    /// is named by the `mantra-tenant` header the job's client sets.
    InProcess,
}

/// The header naming the tenant on the in-process listener.
pub const IN_PROCESS_TENANT_HEADER: &str = "mantra-tenant";

/// Why a request was refused before it reached its handler.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refusal {
    Unauthenticated(String),
    PermissionDenied(String),
}

impl Authenticator {
    /// The caller of a request to `path` with these headers, or why it is refused. `None`
    /// for the open services (health, reflection).
    pub fn authorize(
        &self,
        path: &str,
        headers: &http::HeaderMap,
    ) -> Result<Option<Caller>, Refusal> {
        if OPEN_PREFIXES.iter().any(|p| path.starts_with(p)) {
            return Ok(None);
        }
        let caller = match self {
            Authenticator::Open => Caller::open(),
            Authenticator::InProcess => {
                let raw = headers
                    .get(IN_PROCESS_TENANT_HEADER)
                    .and_then(|v| v.to_str().ok())
                    .unwrap_or("");
                let tenant = Tenant::parse(raw, IN_PROCESS_TENANT_HEADER)
                    .map_err(|e| Refusal::Unauthenticated(e.to_string()))?;
                Caller {
                    tenant,
                    read_only: false,
                }
            }
            Authenticator::Tokens(table) => {
                let token = bearer_token(headers)?;
                table.caller_of(token).ok_or_else(|| {
                    Refusal::Unauthenticated(
                        "the bearer token is not valid on this server".to_owned(),
                    )
                })?
            }
        };
        if caller.read_only && access_of(path) == Access::Write {
            return Err(Refusal::PermissionDenied(format!(
                "{path} writes, and the token of tenant '{}' is read-only",
                caller.tenant
            )));
        }
        Ok(Some(caller))
    }
}

fn bearer_token(headers: &http::HeaderMap) -> Result<&str, Refusal> {
    if headers.get_all(http::header::AUTHORIZATION).iter().count() > 1 {
        return Err(Refusal::Unauthenticated(
            "send one authorization header, not several".to_owned(),
        ));
    }
    let value = headers.get(http::header::AUTHORIZATION).ok_or_else(|| {
        Refusal::Unauthenticated(
            "missing authorization metadata; send 'authorization: Bearer <token>' \
             (the CLI's --token or MANTRA_TOKEN)"
                .to_owned(),
        )
    })?;
    let value = value.to_str().map_err(|_| {
        Refusal::Unauthenticated("the authorization metadata is not visible ASCII".to_owned())
    })?;
    let (scheme, token) = value.trim().split_once(' ').ok_or_else(|| {
        Refusal::Unauthenticated("authorization must be 'Bearer <token>'".to_owned())
    })?;
    if !scheme.eq_ignore_ascii_case("bearer") || token.trim().is_empty() {
        return Err(Refusal::Unauthenticated(
            "authorization must be 'Bearer <token>'".to_owned(),
        ));
    }
    Ok(token.trim())
}

/// The tower layer that authorizes every request and puts its [`Caller`] into the
/// request's extensions, where handlers find it.
#[derive(Debug, Clone)]
pub struct AuthLayer {
    auth: Authenticator,
}

impl AuthLayer {
    pub fn new(auth: Authenticator) -> Self {
        AuthLayer { auth }
    }
}

impl<S> tower::Layer<S> for AuthLayer {
    type Service = AuthService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        AuthService {
            inner,
            auth: self.auth.clone(),
        }
    }
}

/// See [`AuthLayer`].
#[derive(Debug, Clone)]
pub struct AuthService<S> {
    inner: S,
    auth: Authenticator,
}

type BoxFuture<T> = Pin<Box<dyn Future<Output = T> + Send + 'static>>;

impl<S, B> tower::Service<http::Request<B>> for AuthService<S>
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
    type Future = BoxFuture<std::result::Result<S::Response, S::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<std::result::Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: http::Request<B>) -> Self::Future {
        match self.auth.authorize(request.uri().path(), request.headers()) {
            Ok(caller) => {
                if let Some(caller) = caller {
                    request.extensions_mut().insert(caller);
                }
                // The service that was polled ready serves this call; a fresh clone waits for
                // the next one (tower's rule for services moved into a future).
                let clone = self.inner.clone();
                let mut inner = std::mem::replace(&mut self.inner, clone);
                Box::pin(inner.call(request))
            }
            Err(refusal) => {
                let status = match refusal {
                    Refusal::Unauthenticated(m) => tonic::Status::unauthenticated(m),
                    Refusal::PermissionDenied(m) => tonic::Status::permission_denied(m),
                };
                Box::pin(async move { Ok(status.into_http()) })
            }
        }
    }
}

/// The caller a handler serves: the one [`AuthLayer`] put into the request.
pub fn caller_of<T>(request: &tonic::Request<T>) -> std::result::Result<Caller, tonic::Status> {
    request
        .extensions()
        .get::<Caller>()
        .cloned()
        .ok_or_else(|| {
            tonic::Status::internal("the request has no caller: the auth layer is not installed")
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(auth: Option<&str>) -> http::HeaderMap {
        let mut h = http::HeaderMap::new();
        if let Some(a) = auth {
            h.insert(http::header::AUTHORIZATION, a.parse().unwrap());
        }
        h
    }

    fn table() -> (TokenTable, String, String) {
        let writer = new_token();
        let reader = new_token();
        let text = format!(
            "{}\n{}",
            token_file_entry(&writer, &Tenant::parse("team-a", "t").unwrap(), false),
            token_file_entry(&reader, &Tenant::parse("team-b", "t").unwrap(), true)
        );
        (TokenTable::parse(&text).unwrap(), writer, reader)
    }

    #[test]
    fn the_digest_is_sha256_in_hex() {
        // sha256("abc") from FIPS 180-2, appendix B.1.
        assert_eq!(
            token_digest_hex("abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        let t = new_token();
        assert_eq!(t.len(), 67);
        assert_ne!(t, new_token());
    }

    #[test]
    fn tokens_name_their_tenant_and_access() {
        let (table, writer, reader) = table();
        let a = table.caller_of(&writer).unwrap();
        assert_eq!((a.tenant.as_str(), a.read_only), ("team-a", false));
        let b = table.caller_of(&reader).unwrap();
        assert_eq!((b.tenant.as_str(), b.read_only), ("team-b", true));
        assert!(table.caller_of("mt_wrong").is_none());
        assert!(table.caller_of(&token_digest_hex(&writer)).is_none());
        assert_eq!(table.summary(), (2, 2));
    }

    #[test]
    fn bad_token_files_say_what_is_wrong() {
        let cases = [
            ("", "no [[token]]"),
            (
                "[[token]]\nsha256 = \"ab\"\ntenant = \"a\"\n",
                "token[0].sha256",
            ),
            (
                "[[token]]\nsha256 = \"{d}\"\ntenant = \"a b\"\n",
                "token[0].tenant",
            ),
            (
                "[[token]]\nsha256 = \"{d}\"\ntenant = \"a\"\n[[token]]\nsha256 = \"{d}\"\ntenant = \"b\"\n",
                "token[1].sha256: listed twice",
            ),
            (
                "[[token]]\nsha256 = \"{d}\"\ntenant = \"a\"\ntoken = \"clear\"\n",
                "unknown field",
            ),
        ];
        let d = token_digest_hex("x");
        for (text, expected) in cases {
            let e = TokenTable::parse(&text.replace("{d}", &d)).unwrap_err();
            assert!(e.contains(expected), "{text:?}: {e}");
        }
    }

    #[test]
    fn requests_are_authorized_by_token_and_method() {
        let (table, writer, reader) = table();
        let auth = Authenticator::Tokens(Arc::new(table));
        let upload = "/mantra.v1.DatasetService/Upload";
        let get = "/mantra.v1.DatasetService/Get";
        assert!(matches!(
            auth.authorize(get, &headers(None)),
            Err(Refusal::Unauthenticated(m)) if m.contains("Bearer")
        ));
        assert!(matches!(
            auth.authorize(get, &headers(Some("Bearer mt_nope"))),
            Err(Refusal::Unauthenticated(_))
        ));
        assert!(matches!(
            auth.authorize(get, &headers(Some(&format!("Basic {writer}")))),
            Err(Refusal::Unauthenticated(_))
        ));
        let ok = auth
            .authorize(upload, &headers(Some(&format!("Bearer {writer}"))))
            .unwrap()
            .unwrap();
        assert_eq!(ok.tenant.as_str(), "team-a");
        assert!(
            auth.authorize(get, &headers(Some(&format!("bearer  {reader}"))))
                .unwrap()
                .is_some()
        );
        assert!(matches!(
            auth.authorize(upload, &headers(Some(&format!("Bearer {reader}")))),
            Err(Refusal::PermissionDenied(m)) if m.contains("team-b") && m.contains("Upload")
        ));
        // Health and reflection need no token.
        assert_eq!(
            auth.authorize("/grpc.health.v1.Health/Check", &headers(None)),
            Ok(None)
        );
        assert_eq!(
            Authenticator::Open
                .authorize(upload, &headers(None))
                .unwrap()
                .unwrap(),
            Caller::open()
        );
    }

    #[test]
    fn the_in_process_listener_takes_the_tenant_header() {
        let mut h = headers(None);
        h.insert(IN_PROCESS_TENANT_HEADER, "team-a".parse().unwrap());
        let c = Authenticator::InProcess
            .authorize("/mantra.v1.ModelService/Train", &h)
            .unwrap()
            .unwrap();
        assert_eq!(c.tenant.as_str(), "team-a");
        assert!(matches!(
            Authenticator::InProcess.authorize("/mantra.v1.ModelService/Train", &headers(None)),
            Err(Refusal::Unauthenticated(_))
        ));
    }

    /// Every method of `proto/` is classified, so a new RPC cannot slip past read-only tokens
    /// by being left out of the table.
    #[test]
    fn every_method_has_an_access_rule() {
        use prost::Message;
        let set = prost_types::FileDescriptorSet::decode(crate::proto::FILE_DESCRIPTOR_SET)
            .expect("descriptor set");
        let mut paths = Vec::new();
        for file in &set.file {
            for service in &file.service {
                for method in &service.method {
                    paths.push(format!(
                        "/{}.{}/{}",
                        file.package(),
                        service.name(),
                        method.name()
                    ));
                }
            }
        }
        assert_eq!(paths.len(), METHOD_ACCESS.len(), "{paths:?}");
        for p in &paths {
            assert!(
                METHOD_ACCESS.iter().any(|(m, _)| m == p),
                "{p} has no access rule"
            );
        }
    }
}
