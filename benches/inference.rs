//! The Open Inference Protocol's `ModelInfer` against mantra's own `ModelService.Predict`, over
//! loopback to an in-process server on SQLite: one-row latency (p50, p99) and a 10 000-row
//! batch, on the same sparse GP, measured side by side (the calls alternate, so drift in the
//! machine's load falls on both alike).
//!
//! `cargo bench --bench inference` (see docs/benchmarks.md). Environment:
//! `INFERENCE_BENCH_CALLS` (one-row calls of each kind, default 5000).

use mantra::codec::encode_f64s;
use mantra::proto::inference::grpc_inference_service_client::GrpcInferenceServiceClient;
use mantra::proto::inference::model_infer_request::{InferInputTensor, InferRequestedOutputTensor};
use mantra::proto::inference::{ModelInferRequest, ModelInferResponse};
use mantra::proto::{self, model_service_client::ModelServiceClient};
use mantra::server::{Application, MAX_MESSAGE_BYTES, ServerConfig};
use std::collections::HashMap;
use std::time::{Duration, Instant};
use tonic::transport::Channel;

const D: usize = 4;
const P: usize = 3;

/// A smooth 4 → 3 map (a 4-joint arm's end effector).
fn arm(q: &[f64]) -> [f64; 3] {
    let (a, b) = (q[1], q[1] + q[2]);
    let c = b + q[3];
    let reach = 0.5 * a.cos() + 0.4 * b.cos() + 0.2 * c.cos();
    [
        q[0].cos() * reach,
        q[0].sin() * reach,
        0.5 * a.sin() + 0.4 * b.sin() + 0.2 * c.sin(),
    ]
}

/// `rows` seeded rows in [-1.2, 1.2]⁴ (splitmix64).
fn samples(rows: usize, seed: u64) -> Vec<f64> {
    let mut s = seed;
    (0..rows * D)
        .map(|_| {
            s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 53) as f64 * 2.4 - 1.2
        })
        .collect()
}

fn matrix(rows: usize, cols: usize, data: &[f64]) -> proto::Matrix {
    proto::Matrix {
        rows: rows as u32,
        cols: cols as u32,
        data: encode_f64s(data),
    }
}

fn infer_request(model: &str, q: &[f64], outputs: &[&str]) -> ModelInferRequest {
    ModelInferRequest {
        model_name: model.into(),
        inputs: vec![InferInputTensor {
            name: "q".into(),
            datatype: "FP64".into(),
            shape: vec![(q.len() / D) as i64, D as i64],
            parameters: HashMap::new(),
            contents: None,
        }],
        outputs: outputs
            .iter()
            .map(|n| InferRequestedOutputTensor {
                name: (*n).into(),
                parameters: HashMap::new(),
            })
            .collect(),
        raw_input_contents: vec![q.iter().flat_map(|v| v.to_le_bytes()).collect()],
        ..Default::default()
    }
}

fn percentile(sorted: &[Duration], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i].as_secs_f64() * 1e6
}

/// One kind of call, timed.
struct Timings {
    label: &'static str,
    samples: Vec<Duration>,
}

impl Timings {
    fn new(label: &'static str) -> Self {
        Timings {
            label,
            samples: Vec::new(),
        }
    }

    fn p50_p99(&mut self) -> (f64, f64) {
        self.samples.sort();
        (
            percentile(&self.samples, 0.5),
            percentile(&self.samples, 0.99),
        )
    }
}

async fn predict(
    models: &mut ModelServiceClient<Channel>,
    id: &str,
    q: &[f64],
    jacobian: bool,
) -> proto::PredictResponse {
    models
        .predict(proto::PredictRequest {
            model_id: id.into(),
            inputs: Some(matrix(q.len() / D, D, q)),
            jacobian,
            include_noise: false,
        })
        .await
        .unwrap()
        .into_inner()
}

async fn infer(
    oip: &mut GrpcInferenceServiceClient<Channel>,
    request: ModelInferRequest,
) -> ModelInferResponse {
    oip.model_infer(request).await.unwrap().into_inner()
}

#[tokio::main]
async fn main() {
    let calls: usize = std::env::var("INFERENCE_BENCH_CALLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5000);
    let dir = tempfile::tempdir().unwrap();
    let app = Application::build(ServerConfig {
        addr: "127.0.0.1:0".into(),
        db_url: format!("sqlite://{}", dir.path().join("bench.db").display()),
        ..ServerConfig::default()
    })
    .await
    .unwrap();
    let url = format!("http://{}", app.local_addr());
    tokio::spawn(app.run_until(std::future::pending()));
    let channel = mantra::transport::client_endpoint(&url)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut datasets = proto::dataset_service_client::DatasetServiceClient::new(channel.clone())
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let mut models = ModelServiceClient::new(channel.clone())
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let mut oip = GrpcInferenceServiceClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);

    let q = samples(4000, 1);
    let mut values = Vec::new();
    for row in q.chunks_exact(D) {
        values.extend_from_slice(row);
        values.extend(arm(row));
    }
    let names = ["q1", "q2", "q3", "q4", "x", "y", "z"];
    let header = proto::UploadRequest {
        kind: Some(proto::upload_request::Kind::Header(proto::UploadHeader {
            name: "arm4".into(),
            columns: names
                .iter()
                .map(|n| proto::Column {
                    name: (*n).into(),
                    ..Default::default()
                })
                .collect(),
            ..Default::default()
        })),
    };
    let data = proto::UploadRequest {
        kind: Some(proto::upload_request::Kind::Data(
            encode_f64s(&values).into(),
        )),
    };
    let ds = datasets
        .upload(tokio_stream::iter([header, data]))
        .await
        .unwrap()
        .into_inner()
        .id;
    let info = models
        .train(proto::TrainModelRequest {
            dataset_ids: vec![ds],
            kind: proto::ModelKind::Sogp as i32,
            capacity: Some(200),
            name: "arm4".into(),
            hyperparameters: Some(proto::Hyperparameters {
                length_scales: vec![1.0; D],
                signal_variance: 0.5,
                noise_variance: 1e-4,
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    println!(
        "sparse GP: {} basis vectors, {D} inputs, {P} outputs; {calls} one-row calls of each \
         kind, alternating",
        info.basis_vectors
    );

    // One row, mean and variance: Predict, ModelInfer by id, ModelInfer by name; then with
    // the Jacobian (Predict jacobian=true against ModelInfer's default, all three outputs).
    let queries = samples(calls + 100, 2);
    let mut timings = [
        Timings::new("Predict (mean, variance)"),
        Timings::new("ModelInfer by id (mean, variance)"),
        Timings::new("ModelInfer by name (mean, variance)"),
        Timings::new("Predict (mean, variance, jacobian)"),
        Timings::new("ModelInfer by id (all outputs)"),
    ];
    let mean_var = ["mean", "variance"];
    for i in 0..calls + 100 {
        let row = &queries[i * D..(i + 1) * D];
        let warm = i < 100;
        let mut time = |k: usize, t: Instant| {
            if !warm {
                timings[k].samples.push(t.elapsed());
            }
        };
        let t = Instant::now();
        predict(&mut models, &info.id, row, false).await;
        time(0, t);
        let t = Instant::now();
        infer(&mut oip, infer_request(&info.id, row, &mean_var)).await;
        time(1, t);
        let t = Instant::now();
        infer(&mut oip, infer_request("arm4", row, &mean_var)).await;
        time(2, t);
        let t = Instant::now();
        predict(&mut models, &info.id, row, true).await;
        time(3, t);
        let t = Instant::now();
        infer(&mut oip, infer_request(&info.id, row, &[])).await;
        time(4, t);
    }
    let stats: Vec<(f64, f64)> = timings.iter_mut().map(|t| t.p50_p99()).collect();
    println!("\n| one row | p50 µs | p99 µs | p99 / Predict's |");
    println!("|---|---:|---:|---:|");
    for (k, t) in timings.iter().enumerate() {
        let base = if k < 3 { stats[0].1 } else { stats[3].1 };
        println!(
            "| {} | {:.0} | {:.0} | {:.2} |",
            t.label,
            stats[k].0,
            stats[k].1,
            stats[k].1 / base
        );
    }

    // A 10 000-row batch, best of 5 each, alternating.
    let batch = 10_000;
    let xq = samples(batch, 3);
    let (mut best_predict, mut best_infer) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..5 {
        let t = Instant::now();
        let r = predict(&mut models, &info.id, &xq, false).await;
        best_predict = best_predict.min(t.elapsed().as_secs_f64());
        assert_eq!(r.mean.unwrap().data.len(), batch * P * 8);
        let t = Instant::now();
        let r = infer(&mut oip, infer_request(&info.id, &xq, &mean_var)).await;
        best_infer = best_infer.min(t.elapsed().as_secs_f64());
        assert_eq!(r.raw_output_contents[0].len(), batch * P * 8);
    }
    println!("\n| {batch} rows (mean, variance) | best of 5, ms | rows/s | / Predict's |");
    println!("|---|---:|---:|---:|");
    for (label, s) in [("Predict", best_predict), ("ModelInfer", best_infer)] {
        println!(
            "| {label} | {:.1} | {:.0} | {:.2} |",
            s * 1e3,
            batch as f64 / s,
            s / best_predict
        );
    }
}
