//! The Open Inference Protocol (`inference.GRPCInferenceService`, KServe v2) against a real
//! server: every RPC; GP inference equal to `ModelService.Predict` and alignment inference
//! equal to `AlignmentService.Transform`, in raw and typed tensors, FP64 and FP32; versions
//! that follow a Learn stream; names; the errors; tenants, tokens and read-only tokens; and
//! models stored before names were indexed.

mod common;

use common::{TestApp, spawn_app, spawn_app_with_config, transform_rows, upload};
use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
use mantra::auth::{new_token, token_file_entry};
use mantra::codec::{decode_f64s, encode_f64s};
use mantra::proto::inference::grpc_inference_service_client::GrpcInferenceServiceClient;
use mantra::proto::inference::infer_parameter::ParameterChoice;
use mantra::proto::inference::model_infer_request::{InferInputTensor, InferRequestedOutputTensor};
use mantra::proto::inference::{self as oip, InferParameter, InferTensorContents};
use mantra::proto::{self, model_service_client::ModelServiceClient};
use mantra::tenant::Tenant;
use mantra::transport::{ClientChannel, Credentials, with_credentials};
use std::collections::HashMap;
use tonic::Code;
use tonic::transport::Channel;

const INPUTS: [&str; 3] = ["q1", "q2", "q3"];
const OUTPUTS: [&str; 2] = ["x", "y"];

/// A smooth 3 → 2 map to learn.
fn arm(q: &[f64]) -> [f64; 2] {
    let r = 0.5 + 0.4 * q[1].cos() + 0.3 * (q[1] + q[2]).cos();
    [q[0].cos() * r, q[0].sin() * r]
}

fn samples(rows: usize, seed: u64) -> Vec<f64> {
    let mut rng = common::SplitMix(seed);
    (0..rows * 3)
        .map(|_| (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * 3.0 - 1.5)
        .collect()
}

async fn upload_arm(app: &TestApp, rows: usize) -> String {
    upload_arm_with(&mut app.datasets().await, rows, 7).await
}

/// `rows` seeded rows of q1..q3 and the arm's x, y, uploaded as one data set.
async fn upload_arm_with<T: common::GrpcTransport>(
    datasets: &mut proto::dataset_service_client::DatasetServiceClient<T>,
    rows: usize,
    seed: u64,
) -> String {
    let q = samples(rows, seed);
    let mut values = Vec::new();
    for row in q.chunks_exact(3) {
        values.extend_from_slice(row);
        values.extend(arm(row));
    }
    let names: Vec<&str> = INPUTS.iter().chain(&OUTPUTS).copied().collect();
    upload(datasets, "arm", &names, &values, 64 << 10)
        .await
        .unwrap()
        .id
}

fn train(dataset: &str, kind: proto::ModelKind, name: &str) -> proto::TrainModelRequest {
    proto::TrainModelRequest {
        dataset_ids: vec![dataset.into()],
        kind: kind as i32,
        name: name.into(),
        hyperparameters: Some(proto::Hyperparameters {
            length_scales: vec![1.0, 1.2, 1.5],
            signal_variance: 1.0,
            noise_variance: 1e-4,
        }),
        inputs: Some(proto::ColumnSelection {
            entries: INPUTS.map(String::from).to_vec(),
            ..Default::default()
        }),
        outputs: Some(proto::ColumnSelection {
            entries: OUTPUTS.map(String::from).to_vec(),
            ..Default::default()
        }),
        ..Default::default()
    }
}

async fn train_on(
    models: &mut ModelServiceClient<Channel>,
    dataset: &str,
    kind: proto::ModelKind,
    name: &str,
) -> proto::ModelInfo {
    models
        .train(train(dataset, kind, name))
        .await
        .unwrap()
        .into_inner()
}

fn matrix(rows: usize, cols: usize, data: &[f64]) -> proto::Matrix {
    proto::Matrix {
        rows: rows as u32,
        cols: cols as u32,
        data: encode_f64s(data),
    }
}

async fn oip_client(app: &TestApp) -> GrpcInferenceServiceClient<Channel> {
    GrpcInferenceServiceClient::new(app.channel().await)
}

fn input(
    name: &str,
    datatype: &str,
    shape: &[i64],
    contents: Option<InferTensorContents>,
) -> InferInputTensor {
    InferInputTensor {
        name: name.into(),
        datatype: datatype.into(),
        shape: shape.to_vec(),
        parameters: HashMap::new(),
        contents,
    }
}

/// A request with one FP64 input as raw little-endian bytes.
fn raw_request(
    model: &str,
    name: &str,
    rows: usize,
    cols: usize,
    data: &[f64],
) -> oip::ModelInferRequest {
    oip::ModelInferRequest {
        model_name: model.into(),
        id: "req-1".into(),
        inputs: vec![input(name, "FP64", &[rows as i64, cols as i64], None)],
        raw_input_contents: vec![data.iter().flat_map(|v| v.to_le_bytes()).collect()],
        ..Default::default()
    }
}

/// The same request with the values as typed `fp64_contents`.
fn typed_request(
    model: &str,
    name: &str,
    rows: usize,
    cols: usize,
    data: &[f64],
) -> oip::ModelInferRequest {
    oip::ModelInferRequest {
        model_name: model.into(),
        inputs: vec![input(
            name,
            "FP64",
            &[rows as i64, cols as i64],
            Some(InferTensorContents {
                fp64_contents: data.to_vec(),
                ..Default::default()
            }),
        )],
        ..Default::default()
    }
}

fn ask(names: &[&str]) -> Vec<InferRequestedOutputTensor> {
    names
        .iter()
        .map(|n| InferRequestedOutputTensor {
            name: (*n).into(),
            parameters: HashMap::new(),
        })
        .collect()
}

/// Every output of a reply by name: (shape, values), from raw or typed contents.
fn outputs(r: &oip::ModelInferResponse) -> HashMap<String, (Vec<i64>, Vec<f64>)> {
    r.outputs
        .iter()
        .enumerate()
        .map(|(i, t)| {
            assert_eq!(t.datatype, "FP64");
            let values = match &t.contents {
                Some(c) => {
                    assert!(r.raw_output_contents.is_empty());
                    c.fp64_contents.clone()
                }
                None => decode_f64s(&r.raw_output_contents[i]).unwrap(),
            };
            (t.name.clone(), (t.shape.clone(), values))
        })
        .collect()
}

fn metadata_of(name: impl Into<String>) -> oip::ModelMetadataRequest {
    oip::ModelMetadataRequest {
        name: name.into(),
        version: String::new(),
    }
}

fn ready_of(name: impl Into<String>, version: impl Into<String>) -> oip::ModelReadyRequest {
    oip::ModelReadyRequest {
        name: name.into(),
        version: version.into(),
    }
}

/// ServerLive and ServerReady both answer true.
async fn assert_live_and_ready<T: common::GrpcTransport>(oip: &mut GrpcInferenceServiceClient<T>) {
    let live = oip.server_live(oip::ServerLiveRequest {}).await.unwrap();
    let ready = oip.server_ready(oip::ServerReadyRequest {}).await.unwrap();
    assert!(live.into_inner().live && ready.into_inner().ready);
}

fn bool_param(v: bool) -> InferParameter {
    InferParameter {
        parameter_choice: Some(ParameterChoice::BoolParam(v)),
    }
}

fn string_of(p: Option<&InferParameter>) -> String {
    match p.and_then(|p| p.parameter_choice.as_ref()) {
        Some(ParameterChoice::StringParam(s)) => s.clone(),
        other => panic!("expected a string parameter, got {other:?}"),
    }
}

async fn predict<T: common::GrpcTransport>(
    models: &mut ModelServiceClient<T>,
    id: &str,
    x: &[f64],
    jacobian: bool,
    noise: bool,
) -> proto::PredictResponse {
    models
        .predict(proto::PredictRequest {
            model_id: id.into(),
            inputs: Some(matrix(x.len() / 3, 3, x)),
            jacobian,
            include_noise: noise,
        })
        .await
        .unwrap()
        .into_inner()
}

fn values(m: &Option<proto::Matrix>) -> Vec<f64> {
    decode_f64s(&m.as_ref().unwrap().data).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gp_models_answer_over_the_protocol_exactly_what_predict_answers() {
    let app = spawn_app().await;
    let ds = upload_arm(&app, 150).await;
    let mut models = app.models().await;
    let exact = train_on(&mut models, &ds, proto::ModelKind::Exact, "arm-exact").await;
    let sparse = train_on(&mut models, &ds, proto::ModelKind::Sogp, "arm-sparse").await;
    let mut oip = oip_client(&app).await;

    // The server.
    assert_live_and_ready(&mut oip).await;
    let meta = oip
        .server_metadata(oip::ServerMetadataRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(meta.name, "mantra");
    assert_eq!(meta.version, env!("CARGO_PKG_VERSION"));
    assert_eq!(meta.extensions, vec!["model_repository".to_string()]);

    // The repository lists both models under their names, at version 0, ready.
    let index = oip
        .repository_index(oip::RepositoryIndexRequest::default())
        .await
        .unwrap()
        .into_inner()
        .models;
    let listed: Vec<(&str, &str, &str)> = index
        .iter()
        .map(|m| (m.name.as_str(), m.version.as_str(), m.state.as_str()))
        .collect();
    assert_eq!(
        listed,
        vec![("arm-exact", "0", "READY"), ("arm-sparse", "0", "READY")]
    );

    // Metadata: tensors, shapes, columns and the model's own names.
    let md = oip
        .model_metadata(metadata_of("arm-exact"))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (md.platform.as_str(), md.versions.clone()),
        ("mantra_gp_exact", vec!["0".to_string()])
    );
    assert_eq!(md.inputs.len(), 1);
    assert_eq!(
        (md.inputs[0].name.as_str(), md.inputs[0].datatype.as_str()),
        ("q", "FP64")
    );
    assert_eq!(md.inputs[0].shape, vec![-1, 3]);
    assert_eq!(
        string_of(md.inputs[0].parameters.get("columns")),
        "q1,q2,q3"
    );
    let shapes: Vec<(&str, Vec<i64>)> = md
        .outputs
        .iter()
        .map(|t| (t.name.as_str(), t.shape.clone()))
        .collect();
    assert_eq!(
        shapes,
        vec![
            ("mean", vec![-1, 2]),
            ("variance", vec![-1, 2]),
            ("jacobian", vec![-1, 2, 3])
        ]
    );
    assert_eq!(string_of(md.outputs[0].parameters.get("columns")), "x,y");
    assert_eq!(string_of(md.parameters.get("id")), exact.id);
    assert!(
        oip.model_ready(ready_of(exact.id.clone(), "0"))
            .await
            .unwrap()
            .into_inner()
            .ready
    );

    let q = samples(5, 99);
    for (info, by) in [
        (&exact, exact.id.clone()),
        (&exact, "arm-exact".to_string()),
        (&sparse, "arm-sparse".to_string()),
    ] {
        let reference = predict(&mut models, &info.id, &q, true, false).await;
        // Raw FP64: all three outputs by default, bit for bit what Predict gives.
        let reply = oip
            .model_infer(raw_request(&by, "q", 5, 3, &q))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            (
                reply.model_name.as_str(),
                reply.model_version.as_str(),
                reply.id.as_str()
            ),
            (by.as_str(), "0", "req-1")
        );
        let out = outputs(&reply);
        assert_eq!(out["mean"], (vec![5, 2], values(&reference.mean)));
        assert_eq!(out["variance"], (vec![5, 2], values(&reference.variance)));
        assert_eq!(
            out["jacobian"],
            (vec![5, 2, 3], values(&reference.jacobian))
        );
        assert_eq!(
            reply
                .outputs
                .iter()
                .map(|t| t.name.as_str())
                .collect::<Vec<_>>(),
            ["mean", "variance", "jacobian"]
        );
        // Typed FP64, a subset in the order asked, and the noise variance.
        let mut req = typed_request(&by, "q", 5, 3, &q);
        req.outputs = ask(&["variance", "mean"]);
        req.parameters
            .insert("include_noise".into(), bool_param(true));
        let reply = oip.model_infer(req).await.unwrap().into_inner();
        assert!(reply.raw_output_contents.is_empty(), "typed in, typed out");
        let noisy = predict(&mut models, &info.id, &q, false, true).await;
        let out = outputs(&reply);
        assert_eq!(
            reply
                .outputs
                .iter()
                .map(|t| t.name.as_str())
                .collect::<Vec<_>>(),
            ["variance", "mean"]
        );
        assert_eq!(out["variance"].1, values(&noisy.variance));
        assert_eq!(out["mean"].1, values(&noisy.mean));
        // FP32, raw and typed: widened, so equal to Predict on the f32-rounded rows.
        let q32: Vec<f32> = q.iter().map(|&v| v as f32).collect();
        let widened: Vec<f64> = q32.iter().map(|&v| f64::from(v)).collect();
        let reference32 = predict(&mut models, &info.id, &widened, false, false).await;
        let raw32 = oip::ModelInferRequest {
            model_name: by.clone(),
            inputs: vec![input("q", "FP32", &[5, 3], None)],
            outputs: ask(&["mean"]),
            raw_input_contents: vec![q32.iter().flat_map(|v| v.to_le_bytes()).collect()],
            ..Default::default()
        };
        let out = outputs(&oip.model_infer(raw32).await.unwrap().into_inner());
        assert_eq!(out["mean"].1, values(&reference32.mean));
        let typed32 = oip::ModelInferRequest {
            model_name: by.clone(),
            inputs: vec![input(
                "q",
                "FP32",
                &[5, 3],
                Some(InferTensorContents {
                    fp32_contents: q32.clone(),
                    ..Default::default()
                }),
            )],
            outputs: ask(&["mean"]),
            ..Default::default()
        };
        let out = outputs(&oip.model_infer(typed32).await.unwrap().into_inner());
        assert_eq!(out["mean"].1, values(&reference32.mean));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learn_stream_advances_the_served_version_and_old_versions_are_refused() {
    let app = spawn_app().await;
    let ds = upload_arm(&app, 60).await;
    let mut models = app.models().await;
    let info = train_on(&mut models, &ds, proto::ModelKind::Sogp, "online").await;
    let q = samples(4, 3);
    let learn: Vec<proto::LearnRequest> = q
        .chunks_exact(3)
        .enumerate()
        .map(|(i, row)| proto::LearnRequest {
            model_id: if i == 0 {
                info.id.clone()
            } else {
                String::new()
            },
            inputs: Some(matrix(1, 3, row)),
            outputs: Some(matrix(1, 2, &arm(row))),
            persist_every: 1,
            ..Default::default()
        })
        .collect();
    let mut stream = models
        .learn(tokio_stream::iter(learn))
        .await
        .unwrap()
        .into_inner();
    while stream.message().await.unwrap().is_some() {}
    let version = models
        .get(proto::GetModelRequest {
            id: info.id.clone(),
        })
        .await
        .unwrap()
        .into_inner()
        .version;
    assert_eq!(version, 4);
    let mut oip = oip_client(&app).await;
    let reply = oip
        .model_infer(raw_request("online", "q", 4, 3, &q))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reply.model_version, "4");
    let predicted = predict(&mut models, &info.id, &q, false, false).await;
    assert_eq!(outputs(&reply)["mean"].1, values(&predicted.mean));
    let index = oip
        .repository_index(oip::RepositoryIndexRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(index.models[0].version, "4");
    // The version learned past, and one not yet reached, are NOT_FOUND and say why; they
    // are not ready (as Triton answers, not an error, so a probe can poll).
    for old in ["0", "5"] {
        let mut req = raw_request("online", "q", 4, 3, &q);
        req.model_version = old.into();
        let e = oip.model_infer(req).await.unwrap_err();
        assert_eq!(e.code(), Code::NotFound, "{e:?}");
        assert!(e.message().contains("the current version is 4"), "{e:?}");
        let ready = oip.model_ready(ready_of("online", old)).await.unwrap();
        assert!(!ready.into_inner().ready, "version {old}");
    }
    assert!(
        oip.model_ready(ready_of("online", "4"))
            .await
            .unwrap()
            .into_inner()
            .ready
    );
    let mut req = raw_request("online", "q", 4, 3, &q);
    req.model_version = "4".into();
    oip.model_infer(req).await.unwrap();
}

fn latent_pair() -> (Vec<f64>, Vec<f64>) {
    LatentLinear::new(LatentLinearSpec {
        rows: 300,
        source_cols: 5,
        target_cols: 4,
        latent_dim: 3,
        noise_sd: 0.05,
        offset: 1.0,
        seed: 11,
    })
    .generate()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn alignments_transfer_over_the_protocol_exactly_what_transform_gives_both_ways() {
    let app = spawn_app().await;
    let (s, t) = latent_pair();
    let mut datasets = app.datasets().await;
    let src = upload(
        &mut datasets,
        "s",
        &["s1", "s2", "s3", "s4", "s5"],
        &s,
        64 << 10,
    )
    .await
    .unwrap()
    .id;
    let tgt = upload(&mut datasets, "t", &["t1", "t2", "t3", "t4"], &t, 64 << 10)
        .await
        .unwrap()
        .id;
    let mut alignments = app.alignments().await;
    let fitted = alignments
        .fit(proto::FitAlignmentRequest {
            source_dataset_id: src,
            target_dataset_id: tgt,
            method: proto::AlignmentMethod::Direct as i32,
            latent_dim: 3,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let mut oip = oip_client(&app).await;
    let md = oip
        .model_metadata(metadata_of(fitted.id.clone()))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (md.platform.as_str(), md.versions.clone()),
        ("mantra_alignment_direct", vec!["1".to_string()])
    );
    assert_eq!(
        (md.inputs[0].name.as_str(), md.inputs[0].shape.clone()),
        ("source", vec![-1, 5])
    );
    assert_eq!(
        string_of(md.inputs[0].parameters.get("columns")),
        "s1,s2,s3,s4,s5"
    );
    assert_eq!(
        (md.outputs[0].name.as_str(), md.outputs[0].shape.clone()),
        ("target", vec![-1, 4])
    );
    assert_eq!(
        string_of(md.outputs[0].parameters.get("columns")),
        "t1,t2,t3,t4"
    );
    let index = oip
        .repository_index(oip::RepositoryIndexRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(index.models.len(), 1);
    assert_eq!(
        (
            index.models[0].name.as_str(),
            index.models[0].version.as_str()
        ),
        (fitted.id.as_str(), "1")
    );

    let rows = &s[..7 * 5];
    let (_, reference, _) = transform_rows(
        &mut alignments,
        proto::TransformRequest {
            alignment_id: fitted.id.clone(),
            input: Some(proto::transform_request::Input::Rows(matrix(7, 5, rows))),
            ..Default::default()
        },
    )
    .await
    .unwrap();
    let reply = oip
        .model_infer(raw_request(&fitted.id, "source", 7, 5, rows))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reply.model_version, "1");
    assert_eq!(outputs(&reply)["target"], (vec![7, 4], reference));
    let typed = oip
        .model_infer(typed_request(&fitted.id, "source", 7, 5, rows))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(outputs(&typed)["target"], outputs(&reply)["target"]);

    // Inverse: target rows in as `target`, source rows out as `source`.
    let back = &t[..6 * 4];
    let (_, reference, _) = transform_rows(
        &mut alignments,
        proto::TransformRequest {
            alignment_id: fitted.id.clone(),
            input: Some(proto::transform_request::Input::Rows(matrix(6, 4, back))),
            inverse: true,
            ..Default::default()
        },
    )
    .await
    .unwrap();
    let mut req = raw_request(&fitted.id, "target", 6, 4, back);
    req.parameters.insert("inverse".into(), bool_param(true));
    let reply = oip.model_infer(req).await.unwrap().into_inner();
    assert_eq!(outputs(&reply)["source"], (vec![6, 5], reference));
    // Forward naming on an inverse request is refused, naming the tensor.
    let mut req = raw_request(&fitted.id, "source", 6, 4, back);
    req.parameters.insert("inverse".into(), bool_param(true));
    let e = oip.model_infer(req).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("inputs[source].name"), "{e:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_get_the_protocols_statuses_naming_the_tensor_or_field() {
    let app = spawn_app().await;
    let ds = upload_arm(&app, 40).await;
    let mut models = app.models().await;
    let one = train_on(&mut models, &ds, proto::ModelKind::Sogp, "twin").await;
    models
        .train(train(&ds, proto::ModelKind::Sogp, "twin"))
        .await
        .unwrap();
    models
        .train(train(&ds, proto::ModelKind::Sogp, "solo"))
        .await
        .unwrap();
    let mut oip = oip_client(&app).await;
    let q = samples(2, 1);
    let expect = |r: Result<tonic::Response<oip::ModelInferResponse>, tonic::Status>,
                  code: Code,
                  start: &str| {
        let e = r.unwrap_err();
        assert_eq!(e.code(), code, "{start}: {e:?}");
        assert!(
            e.message().starts_with(start) || e.message().contains(start),
            "{start}: {e:?}"
        );
    };
    // Unknown models, of any kind.
    expect(
        oip.model_infer(raw_request("nobody", "q", 2, 3, &q)).await,
        Code::NotFound,
        "model nobody not found",
    );
    expect(
        oip.model_infer(raw_request("gp_0000000000000000000000000f", "q", 2, 3, &q))
            .await,
        Code::NotFound,
        "model gp_",
    );
    expect(
        oip.model_infer(raw_request(
            "al_0000000000000000000000000f",
            "source",
            2,
            3,
            &q,
        ))
        .await,
        Code::NotFound,
        "alignment al_",
    );
    expect(
        oip.model_infer(raw_request("", "q", 2, 3, &q)).await,
        Code::InvalidArgument,
        "model_name: missing",
    );
    // A shared name lists the models and asks for an id; the index lists them by id.
    expect(
        oip.model_infer(raw_request("twin", "q", 2, 3, &q)).await,
        Code::InvalidArgument,
        "names 2 models",
    );
    let index = oip
        .repository_index(oip::RepositoryIndexRequest::default())
        .await
        .unwrap()
        .into_inner();
    let names: Vec<&str> = index.models.iter().map(|m| m.name.as_str()).collect();
    assert_eq!(names[0], one.id);
    assert!(
        names[1].starts_with("gp_") && names[2] == "solo",
        "{names:?}"
    );
    // Tensors: name, dtype, shape, sizes, values, outputs, parameters.
    expect(
        oip.model_infer(raw_request("solo", "x", 2, 3, &q)).await,
        Code::InvalidArgument,
        "inputs[x].name",
    );
    let mut r = raw_request("solo", "q", 2, 3, &q);
    r.inputs[0].datatype = "INT64".into();
    expect(
        oip.model_infer(r).await,
        Code::InvalidArgument,
        "inputs[q].datatype",
    );
    expect(
        oip.model_infer(raw_request("solo", "q", 3, 2, &q)).await,
        Code::InvalidArgument,
        "inputs[q].shape",
    );
    let mut r = raw_request("solo", "q", 2, 3, &q);
    r.raw_input_contents[0].pop();
    expect(
        oip.model_infer(r).await,
        Code::InvalidArgument,
        "inputs[q].raw_input_contents",
    );
    let mut nan = q.clone();
    nan[4] = f64::NAN;
    expect(
        oip.model_infer(typed_request("solo", "q", 2, 3, &nan))
            .await,
        Code::InvalidArgument,
        "inputs[q].data: row 1, column 1",
    );
    let mut r = raw_request("solo", "q", 2, 3, &q);
    r.outputs = ask(&["torque"]);
    expect(
        oip.model_infer(r).await,
        Code::InvalidArgument,
        "outputs[torque]",
    );
    let mut r = raw_request("solo", "q", 2, 3, &q);
    r.parameters.insert(
        "include_noise".into(),
        InferParameter {
            parameter_choice: Some(ParameterChoice::Int64Param(1)),
        },
    );
    expect(
        oip.model_infer(r).await,
        Code::InvalidArgument,
        "parameters[include_noise]",
    );
    let mut r = raw_request("solo", "q", 2, 3, &q);
    r.model_version = "latest".into();
    expect(
        oip.model_infer(r).await,
        Code::InvalidArgument,
        "model_version",
    );
    // Metadata and readiness of unknown models; another repository.
    let e = oip.model_metadata(metadata_of("nobody")).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let unknown = oip.model_ready(ready_of("nobody", "")).await.unwrap();
    assert!(!unknown.into_inner().ready);
    let e = oip.model_ready(ready_of("twin", "")).await.unwrap_err();
    assert_eq!(
        e.code(),
        Code::InvalidArgument,
        "an ambiguous name is still refused"
    );
    let long = "n".repeat(257);
    let e = oip
        .model_infer(raw_request(&long, "q", 2, 3, &q))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("model_name: 257 bytes"), "{e:?}");
    let e = oip
        .repository_index(oip::RepositoryIndexRequest {
            repository_name: "elsewhere".into(),
            ready: false,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    oip.repository_index(oip::RepositoryIndexRequest {
        repository_name: "default".into(),
        ready: true,
    })
    .await
    .unwrap();
}

/// Tokens of team A (a writer and a reader) and of team B.
struct Tokens {
    writer: String,
    reader: String,
    other: String,
}

/// A server with a token file for [`Tokens`], serving the REST binding too when `rest`.
async fn token_server(rest: bool) -> (TestApp, Tokens) {
    let tokens = Tokens {
        writer: new_token(),
        reader: new_token(),
        other: new_token(),
    };
    let file = tempfile::NamedTempFile::new().unwrap();
    let team = |t: &str| Tenant::parse(t, "t").unwrap();
    std::fs::write(
        file.path(),
        format!(
            "{}{}{}",
            token_file_entry(&tokens.writer, &team("team-a"), false),
            token_file_entry(&tokens.reader, &team("team-a"), true),
            token_file_entry(&tokens.other, &team("team-b"), false),
        ),
    )
    .unwrap();
    let path = file.into_temp_path().keep().unwrap();
    let app = spawn_app_with_config(|c| {
        c.auth_tokens = Some(path);
        if rest {
            c.http_addr = Some("127.0.0.1:0".into());
        }
    })
    .await;
    (app, tokens)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tenants_see_only_their_models_tokens_are_required_and_read_only_tokens_infer() {
    let (
        app,
        Tokens {
            writer,
            reader,
            other,
        },
    ) = token_server(false).await;
    let as_caller = |token: Option<&str>| {
        let credentials = match token {
            Some(t) => Credentials::bearer(t).unwrap(),
            None => Credentials::none(),
        };
        let app = &app;
        async move { with_credentials(app.channel().await, credentials) }
    };
    let channel_a: ClientChannel = as_caller(Some(&writer)).await;
    let ds = upload_arm_with(
        &mut proto::dataset_service_client::DatasetServiceClient::new(channel_a.clone()),
        30,
        5,
    )
    .await;
    let info = ModelServiceClient::new(channel_a.clone())
        .train(train(&ds, proto::ModelKind::Sogp, "team-arm"))
        .await
        .unwrap()
        .into_inner();
    let q = samples(1, 2);

    // No token: only the probes answer.
    let mut anonymous = GrpcInferenceServiceClient::new(as_caller(None).await);
    assert_live_and_ready(&mut anonymous).await;
    let e = anonymous
        .model_infer(raw_request("team-arm", "q", 1, 3, &q))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    let e = anonymous
        .server_metadata(oip::ServerMetadataRequest {})
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    let e = anonymous
        .repository_index(oip::RepositoryIndexRequest::default())
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);

    // A read-only token of the same tenant lists, describes and infers.
    let mut read_only = GrpcInferenceServiceClient::new(as_caller(Some(&reader)).await);
    let index = read_only
        .repository_index(oip::RepositoryIndexRequest {
            repository_name: "team-a".into(),
            ready: false,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(index.models.len(), 1);
    assert_eq!(index.models[0].name, "team-arm");
    for name in ["team-arm", info.id.as_str()] {
        read_only
            .model_infer(raw_request(name, "q", 1, 3, &q))
            .await
            .unwrap();
        read_only.model_metadata(metadata_of(name)).await.unwrap();
    }

    // An alignment of team A's.
    let alignment = proto::alignment_service_client::AlignmentServiceClient::new(channel_a.clone())
        .fit(proto::FitAlignmentRequest {
            source_dataset_id: ds.clone(),
            target_dataset_id: ds.clone(),
            source_columns: Some(proto::ColumnSelection {
                entries: INPUTS.map(String::from).to_vec(),
                ..Default::default()
            }),
            target_columns: Some(proto::ColumnSelection {
                entries: OUTPUTS.map(String::from).to_vec(),
                ..Default::default()
            }),
            method: proto::AlignmentMethod::Direct as i32,
            latent_dim: 2,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    read_only
        .model_infer(raw_request(&alignment.id, "source", 1, 3, &q))
        .await
        .unwrap();

    // Another tenant sees nothing: not by name, not by id, not in its index.
    let mut b = GrpcInferenceServiceClient::new(as_caller(Some(&other)).await);
    let e = b
        .model_infer(raw_request(&alignment.id, "source", 1, 3, &q))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e:?}");
    let e = b
        .model_metadata(metadata_of(alignment.id.clone()))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e:?}");
    assert!(
        !b.model_ready(ready_of(alignment.id.clone(), ""))
            .await
            .unwrap()
            .into_inner()
            .ready
    );
    for name in ["team-arm", info.id.as_str()] {
        let e = b
            .model_infer(raw_request(name, "q", 1, 3, &q))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::NotFound, "{name}: {e:?}");
        let e = b.model_metadata(metadata_of(name)).await.unwrap_err();
        assert_eq!(e.code(), Code::NotFound, "{name}: {e:?}");
        let ready = b.model_ready(ready_of(name, "")).await.unwrap();
        assert!(!ready.into_inner().ready, "{name}");
    }
    assert!(
        b.repository_index(oip::RepositoryIndexRequest::default())
            .await
            .unwrap()
            .into_inner()
            .models
            .is_empty()
    );
    let e = b
        .repository_index(oip::RepositoryIndexRequest {
            repository_name: "team-a".into(),
            ready: false,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    // Names are per tenant: team B's own "team-arm" is its own, and A's stays A's.
    let channel_b: ClientChannel = as_caller(Some(&other)).await;
    let ds_b = upload_arm_with(
        &mut proto::dataset_service_client::DatasetServiceClient::new(channel_b.clone()),
        30,
        6,
    )
    .await;
    let info_b = ModelServiceClient::new(channel_b)
        .train(train(&ds_b, proto::ModelKind::Sogp, "team-arm"))
        .await
        .unwrap()
        .into_inner();
    for (client, id) in [(&mut b, &info_b.id), (&mut read_only, &info.id)] {
        let md = client
            .model_metadata(metadata_of("team-arm"))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(&string_of(md.parameters.get("id")), id);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn models_stored_without_a_name_in_the_index_are_found_by_name_at_once_and_after_a_restart() {
    let app = spawn_app().await;
    let ds = upload_arm(&app, 30).await;
    let info = app
        .models()
        .await
        .train(train(&ds, proto::ModelKind::Sogp, "legacy"))
        .await
        .unwrap()
        .into_inner();
    // As a database migrated from before 0010 holds it: the name column empty.
    sqlx::any::install_default_drivers();
    let pool = sqlx::AnyPool::connect(&app.db_url).await.unwrap();
    sqlx::query("UPDATE models SET name = NULL")
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;
    // A name that finds nothing fills in the tenant's missing names first (a replica on an
    // older binary stores models so), so the call finds the model at once.
    let mut oip = oip_client(&app).await;
    let q = samples(1, 4);
    let reply = oip
        .model_infer(raw_request("legacy", "q", 1, 3, &q))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reply.model_name, "legacy");
    oip.model_infer(raw_request(&info.id, "q", 1, 3, &q))
        .await
        .unwrap();
    // And a start fills in every tenant's.
    let pool = sqlx::AnyPool::connect(&app.db_url).await.unwrap();
    sqlx::query("UPDATE models SET name = NULL")
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;
    let app = app.restart().await;
    let pool = sqlx::AnyPool::connect(&app.db_url).await.unwrap();
    let unnamed: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM models WHERE name IS NULL")
        .fetch_one(&pool)
        .await
        .unwrap();
    pool.close().await;
    assert_eq!(unnamed, 0);
    let mut oip = oip_client(&app).await;
    let reply = oip
        .model_infer(raw_request("legacy", "q", 1, 3, &q))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reply.model_name, "legacy");
}

/// One HTTP/1.1 request over a fresh connection: the status and the JSON body.
async fn http(
    addr: std::net::SocketAddr,
    method: &str,
    path: &str,
    token: Option<&str>,
    body: Option<&str>,
) -> (u16, serde_json::Value) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut stream = tokio::net::TcpStream::connect(addr).await.unwrap();
    let mut request = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
    if let Some(t) = token {
        request.push_str(&format!("Authorization: Bearer {t}\r\n"));
    }
    let body = body.unwrap_or("");
    request.push_str(&format!(
        "Content-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    ));
    stream.write_all(request.as_bytes()).await.unwrap();
    let mut response = String::new();
    stream.read_to_string(&mut response).await.unwrap();
    let (head, body) = response.split_once("\r\n\r\n").expect("a full response");
    let status = head
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .expect("a status line");
    assert!(
        head.to_ascii_lowercase()
            .contains("content-type: application/json"),
        "{head}"
    );
    (status, serde_json::from_str(body).expect("a JSON body"))
}

fn numbers(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_rest_binding_serves_the_same_models_behind_the_same_tokens() {
    let (
        app,
        Tokens {
            writer,
            reader,
            other,
        },
    ) = token_server(true).await;
    let rest = app.http_addr.expect("the REST binding is served");
    let channel = with_credentials(app.channel().await, Credentials::bearer(&writer).unwrap());
    let ds = upload_arm_with(
        &mut proto::dataset_service_client::DatasetServiceClient::new(channel.clone()),
        40,
        8,
    )
    .await;
    let mut models = ModelServiceClient::new(channel);
    let info = models
        .train(train(&ds, proto::ModelKind::Sogp, "rest-arm"))
        .await
        .unwrap()
        .into_inner();

    // Probes are open; everything else needs a token of the tenant.
    assert_eq!(
        http(rest, "GET", "/v2/health/live", None, None).await,
        (200, serde_json::json!({"live": true}))
    );
    assert_eq!(
        http(rest, "GET", "/v2/health/ready", None, None).await,
        (200, serde_json::json!({"ready": true}))
    );
    let (status, body) = http(rest, "GET", "/v2", None, None).await;
    assert_eq!(status, 401, "{body}");
    assert!(body["error"].as_str().unwrap().contains("Bearer"), "{body}");
    let (status, body) = http(rest, "GET", "/v2", Some(&reader), None).await;
    assert_eq!(
        (status, body["name"].as_str()),
        (200, Some("mantra")),
        "{body}"
    );

    // Metadata, readiness and the index, by a read-only token.
    let (status, md) = http(rest, "GET", "/v2/models/rest-arm", Some(&reader), None).await;
    assert_eq!(status, 200, "{md}");
    assert_eq!(md["inputs"][0]["shape"], serde_json::json!([-1, 3]));
    assert_eq!(md["inputs"][0]["parameters"]["columns"], "q1,q2,q3");
    assert_eq!(md["outputs"][2]["shape"], serde_json::json!([-1, 2, 3]));
    let path = format!("/v2/models/{}/versions/0/ready", info.id);
    assert_eq!(
        http(rest, "GET", &path, Some(&reader), None).await,
        (200, serde_json::json!({"name": info.id, "ready": true}))
    );
    assert_eq!(
        http(rest, "GET", "/v2/models/nobody/ready", Some(&reader), None).await,
        (503, serde_json::json!({"name": "nobody", "ready": false}))
    );
    let (status, index) = http(
        rest,
        "POST",
        "/v2/repository/index",
        Some(&reader),
        Some("{}"),
    )
    .await;
    assert_eq!(status, 200);
    assert_eq!(index[0]["name"], "rest-arm");

    // Infer with nested data: the numbers Predict gives, exactly (JSON round-trips f64).
    let query = samples(2, 9);
    let reference = predict(&mut models, &info.id, &query, true, false).await;
    let body = serde_json::json!({
        "id": "r1",
        "inputs": [{"name": "q", "datatype": "FP64", "shape": [2, 3],
                    "data": [&query[..3], &query[3..]]}],
    })
    .to_string();
    let (status, reply) = http(
        rest,
        "POST",
        "/v2/models/rest-arm/infer",
        Some(&reader),
        Some(&body),
    )
    .await;
    assert_eq!(status, 200, "{reply}");
    assert_eq!(
        (reply["id"].as_str(), reply["model_version"].as_str()),
        (Some("r1"), Some("0"))
    );
    let outputs = reply["outputs"].as_array().unwrap();
    assert_eq!(outputs[0]["name"], "mean");
    assert_eq!(outputs[0]["shape"], serde_json::json!([2, 2]));
    assert_eq!(numbers(&outputs[0]["data"]), values(&reference.mean));
    assert_eq!(numbers(&outputs[1]["data"]), values(&reference.variance));
    assert_eq!(numbers(&outputs[2]["data"]), values(&reference.jacobian));
    let body = serde_json::json!({
        "inputs": [{"name": "q", "datatype": "FP64", "shape": [2, 3], "data": query}],
        "outputs": [{"name": "variance"}],
        "parameters": {"include_noise": true},
    })
    .to_string();
    let path = format!("/v2/models/{}/versions/0/infer", info.id);
    let (status, reply) = http(rest, "POST", &path, Some(&writer), Some(&body)).await;
    assert_eq!(status, 200, "{reply}");
    let noisy = predict(&mut models, &info.id, &query, false, true).await;
    assert_eq!(reply["outputs"].as_array().unwrap().len(), 1);
    assert_eq!(
        numbers(&reply["outputs"][0]["data"]),
        values(&noisy.variance)
    );

    // Errors: status and the field named, as over gRPC.
    let one = r#"{"inputs":[{"name":"q","datatype":"FP64","shape":[1,3],"data":[1,2,3]}]}"#;
    for (path, token, body, status, says) in [
        (
            "/v2/models/nobody/infer",
            Some(&reader),
            one,
            404,
            "model nobody not found",
        ),
        (
            "/v2/models/rest-arm/infer",
            Some(&other),
            one,
            404,
            "model rest-arm not found",
        ),
        ("/v2/models/rest-arm/infer", None, one, 401, "Bearer"),
        (
            "/v2/models/rest-arm/infer",
            Some(&reader),
            "{",
            400,
            "body: not JSON",
        ),
        (
            "/v2/models/rest-arm/infer",
            Some(&reader),
            r#"{"inputs":[{"name":"q","datatype":"FP64","shape":[1,2],"data":[1,2]}]}"#,
            400,
            "inputs[q].shape",
        ),
        (
            "/v2/models/rest-arm/versions/3/infer",
            Some(&reader),
            one,
            404,
            "the current version is 0",
        ),
        ("/v2/nothing", Some(&reader), "{}", 404, "/v2"),
    ] {
        let (got, reply) = http(rest, "POST", path, token.map(|t| t.as_str()), Some(body)).await;
        assert_eq!(got, status, "{path}: {reply}");
        let message = reply["error"].as_str().unwrap_or_default();
        assert!(message.contains(says), "{path}: {reply}");
    }
    // A caller without a token is refused on the headers alone, before any body is read.
    {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let mut s = tokio::net::TcpStream::connect(rest).await.unwrap();
        s.write_all(
            b"POST /v2/models/rest-arm/infer HTTP/1.1\r\nHost: m\r\n\
              Content-Type: application/json\r\nContent-Length: 50000000\r\n\r\n",
        )
        .await
        .unwrap();
        let mut head = vec![0; 4096];
        let n = tokio::time::timeout(std::time::Duration::from_secs(30), s.read(&mut head))
            .await
            .expect("answered without waiting for the 50 MB body")
            .unwrap();
        let head = String::from_utf8_lossy(&head[..n]);
        assert!(head.starts_with("HTTP/1.1 401"), "{head}");
    }
    // REST calls count in the metrics under the gRPC method they mirror.
    let (_, text) = {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let mut s = tokio::net::TcpStream::connect(app.metrics_addr)
            .await
            .unwrap();
        s.write_all(b"GET /metrics HTTP/1.1\r\nHost: m\r\nConnection: close\r\n\r\n")
            .await
            .unwrap();
        let mut r = String::new();
        s.read_to_string(&mut r).await.unwrap();
        let (h, b) = r.split_once("\r\n\r\n").unwrap();
        (h.to_string(), b.to_string())
    };
    assert!(
        text.contains(
            "mantra_rpc_requests_total{code=\"OK\",method=\"/inference.GRPCInferenceService/ModelInfer\"} 2"
        ),
        "{text}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn past_the_in_flight_limit_calls_are_refused_but_the_probes_answer_on_both_bindings() {
    let app = spawn_app_with_config(|c| {
        c.max_concurrent_requests = 1;
        c.http_addr = Some("127.0.0.1:0".into());
    })
    .await;
    let rest = app.http_addr.expect("the REST binding is served");
    // An upload left open holds the one place. The probes below take it for a moment too,
    // so an upload that arrives during one is refused: then it is opened again.
    let channel = app.channel().await;
    let open_upload = || {
        let mut datasets =
            mantra::proto::dataset_service_client::DatasetServiceClient::new(channel.clone());
        let (release, released) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(async move {
            let (tx, rx) = tokio::sync::mpsc::channel(1);
            tx.send(common::header("held", &["a"])).await.unwrap();
            let upload = datasets.upload(tokio_stream::wrappers::ReceiverStream::new(rx));
            tokio::pin!(upload);
            tokio::select! {
                reply = &mut upload => reply.map(|_| ()),
                _ = released => {
                    // Ending the stream ends the upload; its answer frees the place.
                    drop(tx);
                    upload.await.map(|_| ())
                }
            }
        });
        (task, release)
    };
    let (mut held, mut release) = open_upload();
    let mut oip = oip_client(&app).await;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    loop {
        if held.is_finished() {
            (held, release) = open_upload();
        }
        match oip.server_metadata(oip::ServerMetadataRequest {}).await {
            Err(e) if e.code() == Code::ResourceExhausted => break,
            _ => {
                assert!(
                    std::time::Instant::now() < deadline,
                    "the upload never held the place"
                );
                tokio::time::sleep(std::time::Duration::from_millis(20)).await;
            }
        }
    }
    assert_live_and_ready(&mut oip).await;
    let e = oip
        .model_infer(raw_request("any", "q", 1, 3, &[0.0; 3]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);
    assert_eq!(
        http(rest, "GET", "/v2/health/live", None, None).await.0,
        200
    );
    assert_eq!(
        http(rest, "GET", "/v2/health/ready", None, None).await.0,
        200
    );
    let (status, body) = http(rest, "GET", "/v2", None, None).await;
    assert_eq!(status, 429, "{body}");
    assert!(body["error"].as_str().unwrap().contains("busy"), "{body}");
    let _ = release.send(());
    let _ = held.await;
    oip.server_metadata(oip::ServerMetadataRequest {})
        .await
        .unwrap();
}
