//! The Open Inference Protocol's HTTP/REST binding (`/v2/...`, JSON), on `--http-addr`: the
//! same [`InferenceService`] as the gRPC binding, behind the same token file (the
//! `authorization: Bearer` header), the same in-flight limit, and counted in the same metrics
//! under the gRPC method each route mirrors.
//!
//! | verb | path | gRPC |
//! |---|---|---|
//! | GET | `/v2/health/live` | ServerLive (open) |
//! | GET | `/v2/health/ready` | ServerReady (open; 503 while shutting down) |
//! | GET | `/v2` | ServerMetadata |
//! | GET | `/v2/models/{name}[/versions/{version}]` | ModelMetadata |
//! | GET | `/v2/models/{name}[/versions/{version}]/ready` | ModelReady |
//! | POST | `/v2/models/{name}[/versions/{version}]/infer` | ModelInfer |
//! | POST | `/v2/repository/index` | RepositoryIndex |
//!
//! Tensor `data` is a JSON array of numbers, flat or nested in row-major order; outputs are
//! flat. Errors are `{"error": "..."}` with 400 (bad request), 401, 403, 404, 429 (busy),
//! 500 or 503. Triton's binary-tensor extension is not served: send JSON data (tritonclient's
//! HTTP client with `binary_data=False`).

use super::InferenceService;
use crate::auth::{Authenticator, Refusal};
use crate::error::Error;
use crate::limits::InFlightLayer;
use crate::observe::metrics::Metrics;
use crate::proto::inference::{self as oip, InferParameter, InferTensorContents};
use crate::tenant::Caller;
use axum::Extension;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use oip::infer_parameter::ParameterChoice;
use oip::model_infer_request::{InferInputTensor, InferRequestedOutputTensor};
use serde_json::{Map, Value, json};
use std::collections::HashMap;
use std::time::Instant;
use tonic::Code;

/// What the REST routes share.
#[derive(Clone)]
pub struct Rest {
    pub service: InferenceService,
    pub auth: Authenticator,
    pub limit: InFlightLayer,
    pub metrics: Metrics,
}

const GRPC: &str = "/inference.GRPCInferenceService/";

/// The router of every `/v2` route; bodies up to `max_body_bytes`. [`guard`] runs first, on
/// the headers alone, so a caller without a valid token (or past the in-flight limit) is
/// refused before any body is read.
pub fn router(rest: Rest, max_body_bytes: usize) -> axum::Router {
    use axum::routing::{get, post};
    axum::Router::new()
        .route("/v2/health/live", get(live))
        .route("/v2/health/ready", get(ready))
        .route("/v2", get(server_metadata))
        .route("/v2/models/{name}", get(model_metadata))
        .route(
            "/v2/models/{name}/versions/{version}",
            get(model_metadata_at),
        )
        .route("/v2/models/{name}/ready", get(model_ready))
        .route(
            "/v2/models/{name}/versions/{version}/ready",
            get(model_ready_at),
        )
        .route("/v2/models/{name}/infer", post(infer))
        .route("/v2/models/{name}/versions/{version}/infer", post(infer_at))
        .route("/v2/repository/index", post(repository_index))
        .fallback(|| async {
            failure(
                StatusCode::NOT_FOUND,
                "no such route; the Open Inference Protocol's routes start with /v2",
            )
        })
        .layer(axum::middleware::from_fn_with_state(rest.clone(), guard))
        .layer(axum::extract::DefaultBodyLimit::max(max_body_bytes))
        .with_state(rest)
}

fn failure(status: StatusCode, message: impl Into<String>) -> Response {
    let body = json!({ "error": message.into() }).to_string();
    (status, [(header::CONTENT_TYPE, "application/json")], body).into_response()
}

fn json_response(status: StatusCode, value: &Value) -> Response {
    (
        status,
        [(header::CONTENT_TYPE, "application/json")],
        value.to_string(),
    )
        .into_response()
}

/// A handler's answer: the JSON, or the error with its status; the gRPC code rides along in
/// the response's extensions for [`guard`] to count.
fn respond(result: Result<Value, Error>) -> Response {
    let (code, mut response) = match result {
        Ok(value) => (Code::Ok, json_response(StatusCode::OK, &value)),
        Err(e) => {
            let status = tonic::Status::from(e);
            (
                status.code(),
                failure(http_status(status.code()), status.message()),
            )
        }
    };
    response.extensions_mut().insert(code);
    response
}

/// The HTTP status of a gRPC code (the protocol's REST binding uses 400 for bad requests).
fn http_status(code: Code) -> StatusCode {
    match code {
        Code::Ok => StatusCode::OK,
        Code::NotFound => StatusCode::NOT_FOUND,
        Code::Unauthenticated => StatusCode::UNAUTHORIZED,
        Code::PermissionDenied => StatusCode::FORBIDDEN,
        Code::ResourceExhausted => StatusCode::TOO_MANY_REQUESTS,
        Code::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
        Code::Unimplemented => StatusCode::NOT_IMPLEMENTED,
        Code::Internal | Code::Unknown | Code::DataLoss => StatusCode::INTERNAL_SERVER_ERROR,
        _ => StatusCode::BAD_REQUEST,
    }
}

/// The gRPC method a REST route mirrors (what it is authorized, limited and counted as).
fn grpc_method_of(path: &str) -> Option<&'static str> {
    let rest = path.strip_prefix("/v2")?;
    Some(match rest {
        "" | "/" => "ServerMetadata",
        "/health/live" => "ServerLive",
        "/health/ready" => "ServerReady",
        "/repository/index" => "RepositoryIndex",
        r if r.starts_with("/models/") && r.ends_with("/infer") => "ModelInfer",
        r if r.starts_with("/models/") && r.ends_with("/ready") => "ModelReady",
        r if r.starts_with("/models/") => "ModelMetadata",
        _ => return None,
    })
}

/// Runs before every route, on the headers: authorizes the call as the gRPC method it
/// mirrors (the caller goes into the request's extensions), holds a place among the calls in
/// flight (the probes excepted, as over gRPC), and counts and logs it under that method.
async fn guard(
    State(rest): State<Rest>,
    mut request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let Some(method) = grpc_method_of(request.uri().path()) else {
        return next.run(request).await;
    };
    let path = format!("{GRPC}{method}");
    let started = Instant::now();
    let (code, response) = match rest.auth.authorize(&path, request.headers()) {
        Err(Refusal::Unauthenticated(m)) => {
            (Code::Unauthenticated, failure(StatusCode::UNAUTHORIZED, m))
        }
        Err(Refusal::PermissionDenied(m)) => {
            (Code::PermissionDenied, failure(StatusCode::FORBIDDEN, m))
        }
        Ok(caller) => {
            let probe = matches!(method, "ServerLive" | "ServerReady");
            let permit = if probe {
                None
            } else {
                rest.limit.try_acquire()
            };
            if !probe && permit.is_none() {
                (
                    Code::ResourceExhausted,
                    failure(StatusCode::TOO_MANY_REQUESTS, rest.limit.busy_message()),
                )
            } else {
                if let Some(caller) = caller {
                    request.extensions_mut().insert(caller);
                }
                let response = next.run(request).await;
                drop(permit);
                let code = response.extensions().get::<Code>().copied().unwrap_or(
                    if response.status().is_success() {
                        Code::Ok
                    } else {
                        Code::InvalidArgument
                    },
                );
                (code, response)
            }
        }
    };
    let elapsed = started.elapsed();
    rest.metrics.record_rpc(&path, code, elapsed);
    let latency_ms = (elapsed.as_secs_f64() * 1e6).round() / 1e3;
    tracing::info!(
        method = %path,
        binding = "rest",
        code = %crate::service::status::code_name(code),
        latency_ms,
        "rpc"
    );
    response
}

/// The caller [`guard`] found (every route but the open probes has one).
type CallerOf = Extension<Caller>;

async fn live() -> Response {
    respond(Ok(json!({ "live": true })))
}

async fn ready(State(rest): State<Rest>) -> Response {
    let ready = rest.service.is_ready();
    let mut response = respond(Ok(json!({ "ready": ready })));
    if !ready {
        *response.status_mut() = StatusCode::SERVICE_UNAVAILABLE;
    }
    response
}

async fn server_metadata(_caller: CallerOf) -> Response {
    let m = InferenceService::server_metadata_response();
    respond(Ok(
        json!({ "name": m.name, "version": m.version, "extensions": m.extensions }),
    ))
}

async fn model_metadata(
    State(rest): State<Rest>,
    Extension(caller): CallerOf,
    Path(name): Path<String>,
) -> Response {
    respond(metadata(&rest, &caller, name, String::new()).await)
}

async fn model_metadata_at(
    State(rest): State<Rest>,
    Extension(caller): CallerOf,
    Path((name, version)): Path<(String, String)>,
) -> Response {
    respond(metadata(&rest, &caller, name, version).await)
}

fn tensor_json(t: &oip::model_metadata_response::TensorMetadata) -> Value {
    json!({
        "name": t.name,
        "datatype": t.datatype,
        "shape": t.shape,
        "parameters": parameters_json(&t.parameters),
    })
}

async fn metadata(
    rest: &Rest,
    caller: &Caller,
    name: String,
    version: String,
) -> Result<Value, Error> {
    let m = rest
        .service
        .metadata(&caller.tenant, oip::ModelMetadataRequest { name, version })
        .await?;
    Ok(json!({
        "name": m.name,
        "versions": m.versions,
        "platform": m.platform,
        "inputs": m.inputs.iter().map(tensor_json).collect::<Vec<_>>(),
        "outputs": m.outputs.iter().map(tensor_json).collect::<Vec<_>>(),
        "parameters": parameters_json(&m.parameters),
    }))
}

async fn model_ready(
    State(rest): State<Rest>,
    Extension(caller): CallerOf,
    Path(name): Path<String>,
) -> Response {
    readiness(&rest, &caller, name, String::new()).await
}

async fn model_ready_at(
    State(rest): State<Rest>,
    Extension(caller): CallerOf,
    Path((name, version)): Path<(String, String)>,
) -> Response {
    readiness(&rest, &caller, name, version).await
}

/// 200 when the model is ready, 503 (with `"ready": false`) when it is not: unknown, not at
/// that version, or the server shutting down (tritonclient reads any status but 200 as not
/// ready).
async fn readiness(rest: &Rest, caller: &Caller, name: String, version: String) -> Response {
    let request = oip::ModelReadyRequest {
        name: name.clone(),
        version,
    };
    match rest.service.model_is_ready(&caller.tenant, request).await {
        Ok(ready) => {
            let mut response = respond(Ok(json!({ "name": name, "ready": ready })));
            if !ready {
                *response.status_mut() = StatusCode::SERVICE_UNAVAILABLE;
            }
            response
        }
        Err(e) => respond(Err(e)),
    }
}

async fn infer(
    State(rest): State<Rest>,
    Extension(caller): CallerOf,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    respond(inference(&rest, &caller, name, String::new(), &headers, body).await)
}

async fn infer_at(
    State(rest): State<Rest>,
    Extension(caller): CallerOf,
    Path((name, version)): Path<(String, String)>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    respond(inference(&rest, &caller, name, version, &headers, body).await)
}

/// Parses off the async workers (a body may be 64 MiB of JSON), infers, and renders the
/// reply there too.
async fn inference(
    rest: &Rest,
    caller: &Caller,
    name: String,
    version: String,
    headers: &HeaderMap,
    body: axum::body::Bytes,
) -> Result<Value, Error> {
    if headers.contains_key("inference-header-content-length") {
        return Err(Error::invalid(
            "Inference-Header-Content-Length",
            "binary tensor data (Triton's binary extension) is not served; send the tensors as \
             JSON (tritonclient: binary_data=False)",
        ));
    }
    let request =
        tokio::task::spawn_blocking(move || infer_request_from_json(&body, name, version))
            .await
            .map_err(|e| Error::Internal(format!("the JSON parse task failed: {e}")))??;
    let reply = rest.service.infer(&caller.tenant, request).await?;
    tokio::task::spawn_blocking(move || infer_response_json(&reply))
        .await
        .map_err(|e| Error::Internal(format!("the JSON render task failed: {e}")))
}

async fn repository_index(
    State(rest): State<Rest>,
    Extension(caller): CallerOf,
    body: axum::body::Bytes,
) -> Response {
    respond(index(&rest, &caller, &body).await)
}

async fn index(rest: &Rest, caller: &Caller, body: &[u8]) -> Result<Value, Error> {
    let ready = if body.iter().all(u8::is_ascii_whitespace) {
        false
    } else {
        let v: Value = serde_json::from_slice(body)
            .map_err(|e| Error::invalid("body", format!("not JSON: {e}")))?;
        match v.get("ready") {
            None => false,
            Some(Value::Bool(b)) => *b,
            Some(other) => {
                return Err(Error::invalid(
                    "ready",
                    format!("must be a bool, got {other}"),
                ));
            }
        }
    };
    let index = rest
        .service
        .repository_index(
            &caller.tenant,
            oip::RepositoryIndexRequest {
                repository_name: String::new(),
                ready,
            },
        )
        .await?;
    Ok(Value::Array(
        index
            .models
            .iter()
            .map(|m| json!({ "name": m.name, "version": m.version, "state": m.state, "reason": m.reason }))
            .collect(),
    ))
}

fn parameters_json(p: &HashMap<String, InferParameter>) -> Value {
    // serde_json's Map keeps its keys sorted, so the output is the same whatever the order.
    let mut map = Map::new();
    for (k, param) in p {
        let v = match &param.parameter_choice {
            Some(ParameterChoice::BoolParam(b)) => json!(b),
            Some(ParameterChoice::Int64Param(i)) => json!(i),
            Some(ParameterChoice::StringParam(s)) => json!(s),
            Some(ParameterChoice::DoubleParam(d)) => json!(d),
            Some(ParameterChoice::Uint64Param(u)) => json!(u),
            None => Value::Null,
        };
        map.insert(k.clone(), v);
    }
    Value::Object(map)
}

fn parameters_from_json(
    v: Option<&Value>,
    field: &str,
) -> Result<HashMap<String, InferParameter>, Error> {
    let Some(v) = v else {
        return Ok(HashMap::new());
    };
    let Value::Object(map) = v else {
        return Err(Error::invalid(field, "must be an object"));
    };
    map.iter()
        .map(|(k, v)| {
            let choice = match v {
                Value::Bool(b) => ParameterChoice::BoolParam(*b),
                Value::String(s) => ParameterChoice::StringParam(s.clone()),
                Value::Number(n) => match (n.as_i64(), n.as_u64(), n.as_f64()) {
                    (Some(i), _, _) => ParameterChoice::Int64Param(i),
                    (None, Some(u), _) => ParameterChoice::Uint64Param(u),
                    (_, _, Some(d)) => ParameterChoice::DoubleParam(d),
                    _ => return Err(Error::invalid(format!("{field}[{k}]"), "not a number")),
                },
                other => {
                    return Err(Error::invalid(
                        format!("{field}[{k}]"),
                        format!("must be a bool, number or string, got {other}"),
                    ));
                }
            };
            Ok((
                k.clone(),
                InferParameter {
                    parameter_choice: Some(choice),
                },
            ))
        })
        .collect()
}

/// Flattens nested arrays of numbers (row-major) into `out`.
fn flatten(v: &Value, out: &mut Vec<f64>, field: &str) -> Result<(), Error> {
    match v {
        Value::Array(items) => {
            for item in items {
                flatten(item, out, field)?;
            }
            Ok(())
        }
        Value::Number(n) => {
            out.push(
                n.as_f64()
                    .ok_or_else(|| Error::invalid(field, format!("{n} is not a number")))?,
            );
            Ok(())
        }
        other => Err(Error::invalid(
            field,
            format!("holds {other}; the data of an FP64 or FP32 tensor are numbers"),
        )),
    }
}

/// A REST inference request as the gRPC message (typed contents).
fn infer_request_from_json(
    body: &[u8],
    model_name: String,
    model_version: String,
) -> Result<oip::ModelInferRequest, Error> {
    let v: Value = serde_json::from_slice(body)
        .map_err(|e| Error::invalid("body", format!("not JSON: {e}")))?;
    let Value::Object(obj) = &v else {
        return Err(Error::invalid("body", "must be a JSON object"));
    };
    let id = match obj.get("id") {
        None => String::new(),
        Some(Value::String(s)) => s.clone(),
        Some(other) => {
            return Err(Error::invalid(
                "id",
                format!("must be a string, got {other}"),
            ));
        }
    };
    let inputs = match obj.get("inputs") {
        Some(Value::Array(a)) => a,
        _ => return Err(Error::invalid("inputs", "must be an array of tensors")),
    };
    let mut tensors = Vec::with_capacity(inputs.len());
    for (i, t) in inputs.iter().enumerate() {
        let name = t
            .get("name")
            .and_then(Value::as_str)
            .unwrap_or_default()
            .to_owned();
        let field = |what: &str| {
            format!(
                "inputs[{}].{what}",
                if name.is_empty() {
                    i.to_string()
                } else {
                    name.clone()
                }
            )
        };
        let datatype = t
            .get("datatype")
            .and_then(Value::as_str)
            .ok_or_else(|| Error::invalid(field("datatype"), "missing (a string such as FP64)"))?
            .to_owned();
        let shape = match t.get("shape") {
            Some(Value::Array(dims)) => dims
                .iter()
                .map(|d| {
                    d.as_i64().ok_or_else(|| {
                        Error::invalid(field("shape"), format!("{d} is not a whole number"))
                    })
                })
                .collect::<Result<Vec<i64>, Error>>()?,
            _ => {
                return Err(Error::invalid(
                    field("shape"),
                    "missing (an array of whole numbers)",
                ));
            }
        };
        let mut values = Vec::new();
        flatten(
            t.get("data")
                .ok_or_else(|| Error::invalid(field("data"), "missing"))?,
            &mut values,
            &field("data"),
        )?;
        let contents = if datatype == super::tensor::FP32 {
            InferTensorContents {
                // JSON numbers of an FP32 tensor are read as f32, as the client meant them.
                fp32_contents: values.iter().map(|&v| v as f32).collect(),
                ..Default::default()
            }
        } else {
            InferTensorContents {
                fp64_contents: values,
                ..Default::default()
            }
        };
        let parameters = parameters_from_json(t.get("parameters"), &field("parameters"))?;
        tensors.push(InferInputTensor {
            name,
            datatype,
            shape,
            parameters,
            contents: Some(contents),
        });
    }
    let outputs = match obj.get("outputs") {
        None => Vec::new(),
        Some(Value::Array(a)) => a
            .iter()
            .map(|o| {
                let name = o.get("name").and_then(Value::as_str).ok_or_else(|| {
                    Error::invalid("outputs", "each requested output needs a name")
                })?;
                Ok(InferRequestedOutputTensor {
                    name: name.to_owned(),
                    parameters: HashMap::new(),
                })
            })
            .collect::<Result<_, Error>>()?,
        Some(_) => return Err(Error::invalid("outputs", "must be an array")),
    };
    Ok(oip::ModelInferRequest {
        model_name,
        model_version,
        id,
        parameters: parameters_from_json(obj.get("parameters"), "parameters")?,
        inputs: tensors,
        outputs,
        raw_input_contents: Vec::new(),
    })
}

fn infer_response_json(r: &oip::ModelInferResponse) -> Value {
    let outputs: Vec<Value> = r
        .outputs
        .iter()
        .map(|t| {
            let data = t
                .contents
                .as_ref()
                .map(|c| c.fp64_contents.clone())
                .unwrap_or_default();
            json!({
                "name": t.name,
                "datatype": t.datatype,
                "shape": t.shape,
                "parameters": parameters_json(&t.parameters),
                "data": data,
            })
        })
        .collect();
    json!({
        "model_name": r.model_name,
        "model_version": r.model_version,
        "id": r.id,
        "outputs": outputs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_json_request_becomes_the_typed_grpc_request_with_nested_data_flattened() {
        let body = br#"{"id":"7","parameters":{"include_noise":true,"n":3,"x":0.5,"s":"a"},
            "inputs":[{"name":"q","datatype":"FP64","shape":[2,2],"data":[[1,2],[3.5,-4e-3]]}],
            "outputs":[{"name":"mean"}]}"#;
        let r = infer_request_from_json(body, "arm".into(), "3".into()).unwrap();
        assert_eq!(
            (
                r.model_name.as_str(),
                r.model_version.as_str(),
                r.id.as_str()
            ),
            ("arm", "3", "7")
        );
        let t = &r.inputs[0];
        assert_eq!(
            (t.name.as_str(), t.datatype.as_str(), t.shape.clone()),
            ("q", "FP64", vec![2, 2])
        );
        assert_eq!(
            t.contents.as_ref().unwrap().fp64_contents,
            vec![1.0, 2.0, 3.5, -4e-3]
        );
        assert_eq!(r.outputs[0].name, "mean");
        let p = |k: &str| r.parameters[k].parameter_choice.clone().unwrap();
        assert_eq!(p("include_noise"), ParameterChoice::BoolParam(true));
        assert_eq!(p("n"), ParameterChoice::Int64Param(3));
        assert_eq!(p("x"), ParameterChoice::DoubleParam(0.5));
        assert_eq!(p("s"), ParameterChoice::StringParam("a".into()));
        let f32_body = br#"{"inputs":[{"name":"q","datatype":"FP32","shape":[1,1],"data":[0.1]}]}"#;
        let r = infer_request_from_json(f32_body, "arm".into(), String::new()).unwrap();
        assert_eq!(
            r.inputs[0].contents.as_ref().unwrap().fp32_contents,
            vec![0.1f32]
        );
    }

    #[test]
    fn bad_json_requests_name_the_field() {
        for (body, field) in [
            (&b"not json"[..], "body"),
            (br#"[1]"#, "body"),
            (br#"{"inputs":3}"#, "inputs"),
            (
                br#"{"inputs":[{"name":"q","shape":[1,1],"data":[1]}]}"#,
                "inputs[q].datatype",
            ),
            (
                br#"{"inputs":[{"name":"q","datatype":"FP64","data":[1]}]}"#,
                "inputs[q].shape",
            ),
            (
                br#"{"inputs":[{"name":"q","datatype":"FP64","shape":[1.5],"data":[1]}]}"#,
                "inputs[q].shape",
            ),
            (
                br#"{"inputs":[{"name":"q","datatype":"FP64","shape":[1,1]}]}"#,
                "inputs[q].data",
            ),
            (
                br#"{"inputs":[{"name":"q","datatype":"FP64","shape":[1,1],"data":["a"]}]}"#,
                "inputs[q].data",
            ),
            (br#"{"inputs":[],"outputs":[{}]}"#, "outputs"),
            (br#"{"inputs":[],"parameters":[]}"#, "parameters"),
            (br#"{"inputs":[],"id":4}"#, "id"),
        ] {
            match infer_request_from_json(body, "m".into(), String::new()) {
                Err(Error::InvalidArgument { field: f, .. }) => {
                    assert_eq!(f, field, "{}", String::from_utf8_lossy(body))
                }
                other => panic!("{}: {other:?}", String::from_utf8_lossy(body)),
            }
        }
    }

    #[test]
    fn every_route_is_authorized_and_counted_as_the_grpc_method_it_mirrors() {
        for (path, method) in [
            ("/v2", Some("ServerMetadata")),
            ("/v2/health/live", Some("ServerLive")),
            ("/v2/health/ready", Some("ServerReady")),
            ("/v2/repository/index", Some("RepositoryIndex")),
            ("/v2/models/arm", Some("ModelMetadata")),
            ("/v2/models/arm/versions/3", Some("ModelMetadata")),
            ("/v2/models/arm/ready", Some("ModelReady")),
            ("/v2/models/arm/versions/3/ready", Some("ModelReady")),
            ("/v2/models/arm/infer", Some("ModelInfer")),
            ("/v2/models/arm/versions/3/infer", Some("ModelInfer")),
            ("/v2/other", None),
            ("/metrics", None),
        ] {
            assert_eq!(grpc_method_of(path), method, "{path}");
        }
    }

    #[test]
    fn grpc_codes_map_to_the_rest_bindings_statuses() {
        assert_eq!(http_status(Code::InvalidArgument), StatusCode::BAD_REQUEST);
        assert_eq!(
            http_status(Code::FailedPrecondition),
            StatusCode::BAD_REQUEST
        );
        assert_eq!(http_status(Code::NotFound), StatusCode::NOT_FOUND);
        assert_eq!(http_status(Code::Unauthenticated), StatusCode::UNAUTHORIZED);
        assert_eq!(http_status(Code::PermissionDenied), StatusCode::FORBIDDEN);
        assert_eq!(
            http_status(Code::ResourceExhausted),
            StatusCode::TOO_MANY_REQUESTS
        );
        assert_eq!(
            http_status(Code::Internal),
            StatusCode::INTERNAL_SERVER_ERROR
        );
    }
}
