//! Job throughput against the synchronous RPC, side by side in one run: N small direct fits
//! (default 1000; 500 × 6 → 5 paired rows, J = 2) as synchronous `Fit` calls, sequentially
//! and from as many concurrent clients as there are job workers, then as N jobs in one
//! `Submit`, watched until the last one ends. The server runs in-process on 127.0.0.1:0 over a
//! temporary SQLite file with the default worker count (the number of cores).
//!
//! `cargo bench --bench jobs_throughput` (see docs/benchmarks.md); `JOBS_BENCH_N` sets N and
//! `JOBS_BENCH_WORKERS` the worker count.
//! Prints one JSON object.

use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
use mantra::codec::encode_f64s;
use mantra::proto::{self, job_spec::Kind};
use mantra::server::{Application, DEFAULT_MAX_DATASET_BYTES, MAX_MESSAGE_BYTES, ServerConfig};
use mantra::service::JobConfig;
use std::time::Instant;

async fn upload(
    client: &mut proto::dataset_service_client::DatasetServiceClient<tonic::transport::Channel>,
    name: &str,
    cols: usize,
    prefix: &str,
    values: &[f64],
) -> String {
    let header = proto::UploadRequest {
        kind: Some(proto::upload_request::Kind::Header(proto::UploadHeader {
            name: name.into(),
            robot: String::new(),
            sample_rate_hz: 0.0,
            columns: (1..=cols)
                .map(|i| proto::Column {
                    name: format!("{prefix}{i}"),
                    ..Default::default()
                })
                .collect(),
        })),
    };
    let data = proto::UploadRequest {
        kind: Some(proto::upload_request::Kind::Data(
            encode_f64s(values).into(),
        )),
    };
    client
        .upload(tokio_stream::iter([header, data]))
        .await
        .unwrap()
        .into_inner()
        .id
}

#[tokio::main]
async fn main() {
    let n: usize = std::env::var("JOBS_BENCH_N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1000);
    let dir = tempfile::tempdir().unwrap();
    let mut jobs_config = JobConfig::default();
    if let Some(w) = std::env::var("JOBS_BENCH_WORKERS")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        jobs_config.workers = w;
    }
    let workers = jobs_config.workers;
    let app = Application::build(ServerConfig {
        addr: "127.0.0.1:0".into(),
        db_url: format!("sqlite://{}", dir.path().join("bench.db").display()),
        max_dataset_bytes: DEFAULT_MAX_DATASET_BYTES,
        jobs: jobs_config,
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
    let mut datasets = proto::dataset_service_client::DatasetServiceClient::new(channel.clone());
    let g = LatentLinear::new(LatentLinearSpec {
        rows: 500,
        source_cols: 6,
        target_cols: 5,
        latent_dim: 3,
        noise_sd: 0.1,
        offset: 0.0,
        seed: 1,
    });
    let (s, t) = g.generate();
    let sid = upload(&mut datasets, "s", 6, "s", &s).await;
    let tid = upload(&mut datasets, "t", 5, "t", &t).await;
    let request = proto::FitAlignmentRequest {
        source_dataset_id: sid,
        target_dataset_id: tid,
        method: proto::AlignmentMethod::Direct as i32,
        latent_dim: 2,
        ..Default::default()
    };
    let alignments = proto::alignment_service_client::AlignmentServiceClient::new(channel.clone())
        .max_decoding_message_size(MAX_MESSAGE_BYTES);

    // Synchronous, one at a time.
    let started = Instant::now();
    for _ in 0..n {
        alignments.clone().fit(request.clone()).await.unwrap();
    }
    let sequential_s = started.elapsed().as_secs_f64();

    // Synchronous, `workers` clients at once.
    let started = Instant::now();
    let mut tasks = Vec::new();
    for w in 0..workers {
        let mut c = alignments.clone();
        let r = request.clone();
        let count = n / workers + usize::from(w < n % workers);
        tasks.push(tokio::spawn(async move {
            for _ in 0..count {
                c.fit(r.clone()).await.unwrap();
            }
        }));
    }
    for t in tasks {
        t.await.unwrap();
    }
    let concurrent_s = started.elapsed().as_secs_f64();

    // As jobs: one Submit, then Watch to the end.
    let mut jobs = proto::job_service_client::JobServiceClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let specs: Vec<proto::JobSpec> = (0..n)
        .map(|_| proto::JobSpec {
            kind: Some(Kind::FitAlignment(request.clone())),
        })
        .collect();
    let started = Instant::now();
    let submitted = jobs
        .submit(proto::SubmitJobsRequest { jobs: specs })
        .await
        .unwrap()
        .into_inner()
        .jobs;
    let submit_s = started.elapsed().as_secs_f64();
    let ids: Vec<String> = submitted.into_iter().map(|j| j.id).collect();
    let mut stream = jobs
        .watch(proto::WatchJobsRequest { ids: ids.clone() })
        .await
        .unwrap()
        .into_inner();
    let mut finished = 0;
    while let Some(e) = stream.message().await.unwrap() {
        if e.r#type == proto::JobEventType::Finished as i32 {
            finished += 1;
        } else if e.r#type == proto::JobEventType::Failed as i32 {
            panic!("a job failed: {:?}", e.job);
        }
    }
    let jobs_s = started.elapsed().as_secs_f64();
    assert_eq!(finished, n);

    let per = |s: f64| s / n as f64 * 1e3;
    let report = serde_json::json!({
        "jobs": n,
        "workers": workers,
        "fit": "500 x 6 -> 5 paired rows, direct, J = 2",
        "sync_sequential_s": sequential_s,
        "sync_sequential_ms_per_fit": per(sequential_s),
        "sync_concurrent_s": concurrent_s,
        "sync_concurrent_fits_per_s": n as f64 / concurrent_s,
        "jobs_submit_s": submit_s,
        "jobs_total_s": jobs_s,
        "jobs_per_s": n as f64 / jobs_s,
        "queue_overhead_ms_per_job": per(jobs_s) - per(concurrent_s),
        "jobs_over_sync_concurrent": jobs_s / concurrent_s,
    });
    println!("{}", serde_json::to_string_pretty(&report).unwrap());
}
