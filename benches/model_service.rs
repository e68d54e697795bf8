//! ModelService over loopback: training time, batch predict throughput, and the round trip of
//! a `Learn` stream driven in lockstep the way a 500 Hz control loop drives it (send one
//! sample plus one query, wait for the answer, repeat), on 4-joint WAM forward kinematics
//! recorded by the simulator. The server runs in-process on 127.0.0.1:0.
//!
//! `cargo bench --bench model_service` (see docs/benchmarks.md). Environment:
//! `MODEL_BENCH_CAPACITY` (default 200), `MODEL_BENCH_STEPS` (lockstep round trips, default
//! 5000), and `MANTRA_BENCH_PYTHON` with `MANTRA_BENCH_STUBS` to run the same loop from
//! Python grpcio (`benches/learn_loop.py`).

use mantra::codec::{decode_f64s, encode_f64s};
use mantra::proto::{self, model_service_client::ModelServiceClient};
use mantra::robot::{self, JointSines, JointSinesParams, RecordConfig, Task};
use mantra::server::{Application, DEFAULT_MAX_DATASET_BYTES, MAX_MESSAGE_BYTES, ServerConfig};
use std::time::{Duration, Instant};

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// `seconds` of seeded random joint motion of the WAM's first 4 joints: (q rows, x rows).
fn wam4(seconds: f64, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let q_full = robot::wam_start_posture();
    let chain = robot::wam().subset(4, &q_full).unwrap();
    let q0 = q_full[..4].to_vec();
    let task = Task::JointSines(
        JointSines::seeded(
            &chain,
            &q0,
            // Wide motion (up to 1.5 rad per joint), so the budget of basis vectors fills.
            &JointSinesParams {
                seed,
                max_excursion: 1.5,
                ..JointSinesParams::default()
            },
        )
        .unwrap(),
    );
    let mut config = RecordConfig::new(seconds, robot::WAM_CONTROL_HZ, q0);
    config.seed = seed;
    let rec = robot::record(&chain, &task, &config, |_| {}).unwrap();
    let qi: Vec<usize> = (1..=4)
        .map(|j| rec.column_index(&format!("q{j}")).unwrap())
        .collect();
    let xi: Vec<usize> = ["x", "y", "z"]
        .iter()
        .map(|c| rec.column_index(c).unwrap())
        .collect();
    let (mut q, mut x) = (Vec::new(), Vec::new());
    for r in 0..rec.rows {
        let row = rec.row(r).unwrap();
        q.extend(qi.iter().map(|&i| row[i]));
        x.extend(xi.iter().map(|&i| row[i]));
    }
    (q, x)
}

fn matrix(rows: usize, cols: usize, data: &[f64]) -> proto::Matrix {
    proto::Matrix {
        rows: rows as u32,
        cols: cols as u32,
        data: encode_f64s(data),
    }
}

fn percentile(sorted: &[Duration], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i].as_secs_f64() * 1e6
}

#[tokio::main]
async fn main() {
    let capacity = env_usize("MODEL_BENCH_CAPACITY", 200) as u32;
    let steps = env_usize("MODEL_BENCH_STEPS", 5000);
    let dir = tempfile::tempdir().unwrap();
    let app = Application::build(ServerConfig {
        addr: "127.0.0.1:0".into(),
        db_url: format!("sqlite://{}", dir.path().join("bench.db").display()),
        max_dataset_bytes: DEFAULT_MAX_DATASET_BYTES,
        jobs: mantra::service::JobConfig::default(),
        ..ServerConfig::default()
    })
    .await
    .unwrap();
    let addr = app.local_addr().to_string();
    let url = format!("http://{addr}");
    tokio::spawn(app.run_until(std::future::pending()));
    let channel = mantra::transport::client_endpoint(&url)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut datasets =
        mantra::proto::dataset_service_client::DatasetServiceClient::new(channel.clone())
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let mut models = ModelServiceClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);

    // 20 s of training data (10 000 rows) and, from another seed, the online samples.
    let (q, x) = wam4(20.0, 1);
    // Enough for the 10 000-row predict batch and the lockstep loop.
    let (q_online, x_online) = wam4((steps.max(10_000) + 1) as f64 / 500.0 + 1.0, 2);
    let mut values = Vec::new();
    for (qr, xr) in q.chunks_exact(4).zip(x.chunks_exact(3)) {
        values.extend_from_slice(qr);
        values.extend_from_slice(xr);
    }
    let header = proto::UploadRequest {
        kind: Some(proto::upload_request::Kind::Header(proto::UploadHeader {
            name: "wam4".into(),
            robot: "wam".into(),
            sample_rate_hz: 500.0,
            columns: ["q1", "q2", "q3", "q4", "x", "y", "z"]
                .iter()
                .map(|n| proto::Column {
                    name: (*n).into(),
                    ..Default::default()
                })
                .collect(),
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

    let started = Instant::now();
    let info = models
        .train(proto::TrainModelRequest {
            dataset_ids: vec![ds],
            kind: proto::ModelKind::Sogp as i32,
            capacity: Some(capacity),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let train_s = started.elapsed().as_secs_f64();
    let fit_s = info.hyper_fit.as_ref().map_or(0.0, |f| f.fit_seconds);
    println!(
        "train sogp capacity {capacity} on 10000 rows: {train_s:.2} s through the service \
         (hyperparameter fit {fit_s:.2} s), {} basis vectors, train nMSE {:.3e}",
        info.basis_vectors,
        info.train_nmse.unwrap_or(f64::NAN)
    );

    // Batch predict throughput (mean and variance).
    let batch = 10_000;
    let xq = &q_online[..batch * 4];
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let t = Instant::now();
        let r = models
            .predict(proto::PredictRequest {
                model_id: info.id.clone(),
                inputs: Some(matrix(batch, 4, xq)),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        best = best.min(t.elapsed().as_secs_f64());
        assert_eq!(decode_f64s(&r.mean.unwrap().data).unwrap().len(), batch * 3);
    }
    println!(
        "predict {batch} rows (mean + variance) through the service: best of 3 {:.1} ms, \
         {:.0} rows/s",
        best * 1e3,
        batch as f64 / best
    );

    // Lockstep Learn loop: one sample and one query per message.
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let message = |i: usize, first: bool| proto::LearnRequest {
        model_id: if first {
            info.id.clone()
        } else {
            String::new()
        },
        inputs: Some(matrix(1, 4, &q_online[i * 4..(i + 1) * 4])),
        outputs: Some(matrix(1, 3, &x_online[i * 3..(i + 1) * 3])),
        query: Some(matrix(1, 4, &q_online[(i + 1) * 4..(i + 2) * 4])),
        persist_every: 1000,
        ..Default::default()
    };
    tx.send(message(0, true)).await.unwrap();
    let mut stream = models
        .learn(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    stream.message().await.unwrap().unwrap();
    let warmup = 200.min(steps / 10);
    let mut times = Vec::with_capacity(steps);
    for i in 1..steps {
        let t = Instant::now();
        tx.send(message(i, false)).await.unwrap();
        let r = stream.message().await.unwrap().unwrap();
        if i >= warmup {
            times.push(t.elapsed());
        }
        assert_eq!(r.version, i as u64 + 1);
    }
    drop(tx);
    while stream.message().await.unwrap().is_some() {}
    times.sort();
    println!(
        "Learn round trip (1 sample + 1 query, lockstep, {} steps after {warmup} warm-up, \
         persisting every 1000): p50 {:.0} µs, p99 {:.0} µs, p99.9 {:.0} µs, max {:.0} µs",
        times.len(),
        percentile(&times, 0.5),
        percentile(&times, 0.99),
        percentile(&times, 0.999),
        percentile(&times, 1.0)
    );

    if let (Ok(python), Ok(stubs)) = (
        std::env::var("MANTRA_BENCH_PYTHON"),
        std::env::var("MANTRA_BENCH_STUBS"),
    ) {
        let out = std::process::Command::new(python)
            .arg("benches/learn_loop.py")
            .args(["--server", &addr, "--model", &info.id])
            .args(["--steps", &steps.to_string()])
            .env("PYTHONPATH", stubs)
            .output()
            .expect("runs the Python client");
        let text = String::from_utf8_lossy(&out.stdout);
        let figures: Vec<String> = text
            .lines()
            .filter_map(|l| l.split_once('='))
            .map(|(k, v)| format!("{k} {v} µs"))
            .collect();
        println!(
            "Learn round trip from Python grpcio (same loop): {}",
            figures.join(", ")
        );
        if !out.status.success() {
            eprintln!(
                "python client failed: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
    } else {
        println!("(set MANTRA_BENCH_PYTHON and MANTRA_BENCH_STUBS for the Python client)");
    }
}
