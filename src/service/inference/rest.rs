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

/// The router of every `/v2` route; bodies up to `max_body_bytes`.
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
        .layer(axum::extract::DefaultBodyLimit::max(max_body_bytes))
        .with_state(rest)
}

fn failure(status: StatusCode, message: impl Into<String>) -> Response {
    let body = json!({ "error": message.into() }).to_string();
    (status, [(header::CONTENT_TYPE, "application/json")], body).into_response()
}

fn ok(value: Value) -> Response {
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, "application/json")],
        value.to_string(),
    )
        .into_response()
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

/// Runs one call as the gRPC method `method` would run: authorized by the token file, within
/// the in-flight limit, timed and counted under that method, and logged.
async fn call<F, Fut>(rest: &Rest, method: &str, headers: &HeaderMap, handler: F) -> Response
where
    F: FnOnce(Option<crate::tenant::Caller>) -> Fut,
    Fut: std::future::Future<Output = Result<Value, Error>>,
{
    let path = format!("{GRPC}{method}");
    let started = Instant::now();
    let (code, response) = match rest.auth.authorize(&path, headers) {
        Err(Refusal::Unauthenticated(m)) => (Code::Unauthenticated, Err(m)),
        Err(Refusal::PermissionDenied(m)) => (Code::PermissionDenied, Err(m)),
        // The probes are never refused for load, like gRPC health checks.
        Ok(caller) if matches!(method, "ServerLive" | "ServerReady") => {
            match handler(caller).await {
                Ok(value) => (Code::Ok, Ok(value)),
                Err(e) => (Code::Internal, Err(e.to_string())),
            }
        }
        Ok(caller) => match rest.limit.try_acquire() {
            None => (Code::ResourceExhausted, Err(rest.limit.busy_message())),
            Some(_permit) => match handler(caller).await {
                Ok(value) => (Code::Ok, Ok(value)),
                Err(e) => {
                    let status = tonic::Status::from(e);
                    (status.code(), Err(status.message().to_owned()))
                }
            },
        },
    };
    let elapsed = started.elapsed();
    rest.metrics.record_rpc(&path, code, elapsed);
    let latency_ms = (elapsed.as_secs_f64() * 1e6).round() / 1e3;
    tracing::info!(method = %path, binding = "rest", code = %crate::service::status::code_name(code), latency_ms, "rpc");
    match response {
        Ok(value) => ok(value),
        Err(message) => failure(http_status(code), message),
    }
}

fn tenant_of(caller: Option<crate::tenant::Caller>) -> Result<crate::tenant::Tenant, Error> {
    caller
        .map(|c| c.tenant)
        .ok_or_else(|| Error::Internal("no caller for a tenant's route".into()))
}

async fn live(State(rest): State<Rest>, headers: HeaderMap) -> Response {
    call(&rest, "ServerLive", &headers, |_| async {
        Ok(json!({ "live": true }))
    })
    .await
}

async fn ready(State(rest): State<Rest>, headers: HeaderMap) -> Response {
    let is_ready = rest.service.is_ready();
    let response = call(&rest, "ServerReady", &headers, |_| async move {
        Ok(json!({ "ready": is_ready }))
    })
    .await;
    if is_ready {
        response
    } else {
        let mut r = response;
        *r.status_mut() = StatusCode::SERVICE_UNAVAILABLE;
        r
    }
}

async fn server_metadata(State(rest): State<Rest>, headers: HeaderMap) -> Response {
    call(&rest, "ServerMetadata", &headers, |_| async {
        let m = InferenceService::server_metadata_response();
        Ok(json!({ "name": m.name, "version": m.version, "extensions": m.extensions }))
    })
    .await
}

async fn model_metadata(
    State(rest): State<Rest>,
    Path(name): Path<String>,
    headers: HeaderMap,
) -> Response {
    metadata(rest, name, String::new(), headers).await
}

async fn model_metadata_at(
    State(rest): State<Rest>,
    Path((name, version)): Path<(String, String)>,
    headers: HeaderMap,
) -> Response {
    metadata(rest, name, version, headers).await
}

fn tensor_json(t: &oip::model_metadata_response::TensorMetadata) -> Value {
    json!({
        "name": t.name,
        "datatype": t.datatype,
        "shape": t.shape,
        "parameters": parameters_json(&t.parameters),
    })
}

async fn metadata(rest: Rest, name: String, version: String, headers: HeaderMap) -> Response {
    let service = rest.service.clone();
    call(&rest, "ModelMetadata", &headers, |caller| async move {
        let tenant = tenant_of(caller)?;
        let m = service
            .metadata(&tenant, oip::ModelMetadataRequest { name, version })
            .await?;
        Ok(json!({
            "name": m.name,
            "versions": m.versions,
            "platform": m.platform,
            "inputs": m.inputs.iter().map(tensor_json).collect::<Vec<_>>(),
            "outputs": m.outputs.iter().map(tensor_json).collect::<Vec<_>>(),
            "parameters": parameters_json(&m.parameters),
        }))
    })
    .await
}

async fn model_ready(
    State(rest): State<Rest>,
    Path(name): Path<String>,
    headers: HeaderMap,
) -> Response {
    readiness(rest, name, String::new(), headers).await
}

async fn model_ready_at(
    State(rest): State<Rest>,
    Path((name, version)): Path<(String, String)>,
    headers: HeaderMap,
) -> Response {
    readiness(rest, name, version, headers).await
}

async fn readiness(rest: Rest, name: String, version: String, headers: HeaderMap) -> Response {
    let service = rest.service.clone();
    call(&rest, "ModelReady", &headers, |caller| async move {
        let tenant = tenant_of(caller)?;
        let ready = service
            .model_is_ready(
                &tenant,
                oip::ModelReadyRequest {
                    name: name.clone(),
                    version,
                },
            )
            .await?;
        Ok(json!({ "name": name, "ready": ready }))
    })
    .await
}

async fn infer(
    State(rest): State<Rest>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    inference(rest, name, String::new(), headers, body).await
}

async fn infer_at(
    State(rest): State<Rest>,
    Path((name, version)): Path<(String, String)>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    inference(rest, name, version, headers, body).await
}

async fn inference(
    rest: Rest,
    name: String,
    version: String,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    let service = rest.service.clone();
    let binary = headers.contains_key("inference-header-content-length");
    call(&rest, "ModelInfer", &headers, |caller| async move {
        let tenant = tenant_of(caller)?;
        if binary {
            return Err(Error::invalid(
                "Inference-Header-Content-Length",
                "binary tensor data (Triton's binary extension) is not served; send the tensors \
                 as JSON (tritonclient: binary_data=False)",
            ));
        }
        let request = infer_request_from_json(&body, name, version)?;
        let reply = service.infer(&tenant, request).await?;
        Ok(infer_response_json(&reply))
    })
    .await
}

async fn repository_index(
    State(rest): State<Rest>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    let service = rest.service.clone();
    call(&rest, "RepositoryIndex", &headers, |caller| async move {
        let tenant = tenant_of(caller)?;
        let ready = if body.iter().all(u8::is_ascii_whitespace) {
            false
        } else {
            let v: Value = serde_json::from_slice(&body)
                .map_err(|e| Error::invalid("body", format!("not JSON: {e}")))?;
            match v.get("ready") {
                None => false,
                Some(Value::Bool(b)) => *b,
                Some(other) => {
                    return Err(Error::invalid("ready", format!("must be a bool, got {other}")));
                }
            }
        };
        let index = service
            .repository_index(
                &tenant,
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
                .map(|m| {
                    json!({ "name": m.name, "version": m.version, "state": m.state, "reason": m.reason })
                })
                .collect(),
        ))
    })
    .await
}

fn parameters_json(p: &HashMap<String, InferParameter>) -> Value {
    let mut map = Map::new();
    let mut keys: Vec<&String> = p.keys().collect();
    keys.sort();
    for k in keys {
        let v = match &p[k].parameter_choice {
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
