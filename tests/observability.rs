//! Observability through real servers: the Prometheus endpoint scraped over HTTP after real
//! RPCs (counts by method and code, latency histograms, the store-backed gauges, job
//! durations), and the real binary's logs written to a file (no colour codes, one line per
//! request, JSON on request).

mod common;

use common::{spawn_app_with_jobs, upload};
use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
use mantra::proto;
use mantra::server::{Application, ServerConfig};
use mantra::service::JobConfig;
use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tonic::Code;

const COLS: [&str; 6] = ["s1", "s2", "s3", "s4", "s5", "s6"];

/// One HTTP/1.1 GET over a fresh connection: the status code and the body.
async fn http_get(addr: SocketAddr, path: &str) -> (u16, String) {
    let mut stream = tokio::net::TcpStream::connect(addr).await.unwrap();
    let request = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
    stream.write_all(request.as_bytes()).await.unwrap();
    let mut response = String::new();
    stream.read_to_string(&mut response).await.unwrap();
    let (head, body) = response.split_once("\r\n\r\n").expect("a full response");
    let status = head
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .expect("a status line");
    if status == 200 {
        assert!(
            head.to_ascii_lowercase()
                .contains("content-type: text/plain; version=0.0.4"),
            "{head}"
        );
    }
    (status, body.to_string())
}

/// Every sample of a scrape, by `name{labels}` as written.
async fn scrape(addr: SocketAddr) -> HashMap<String, f64> {
    let (status, text) = http_get(addr, "/metrics").await;
    assert_eq!(status, 200, "{text}");
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
        .map(|l| {
            let (key, value) = l.rsplit_once(' ').expect("name and value");
            (key.to_string(), value.parse().expect("a number"))
        })
        .collect()
}

fn value(samples: &HashMap<String, f64>, key: &str) -> f64 {
    samples.get(key).copied().unwrap_or(0.0)
}

fn requests(method: &str, code: &str) -> String {
    format!("mantra_rpc_requests_total{{code=\"{code}\",method=\"{method}\"}}")
}

fn latency_count(method: &str) -> String {
    format!("mantra_rpc_duration_seconds_count{{method=\"{method}\"}}")
}

const GET: &str = "/mantra.v1.DatasetService/Get";
const UPLOAD: &str = "/mantra.v1.DatasetService/Upload";
const HEALTH: &str = "/grpc.health.v1.Health/Check";
const JOB_GET: &str = "/mantra.v1.JobService/Get";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_count_each_rpc_by_method_and_code_and_read_the_gauges_from_the_store() {
    let app = spawn_app_with_jobs(JobConfig {
        workers: 1,
        ..JobConfig::default()
    })
    .await;
    let before = scrape(app.metrics_addr).await;
    assert_eq!(value(&before, "mantra_dataset_bytes_stored"), 0.0);
    assert_eq!(value(&before, "mantra_jobs_queued"), 0.0);

    let rows = 2000;
    let (values, _) = LatentLinear::new(LatentLinearSpec {
        rows,
        source_cols: COLS.len(),
        target_cols: 5,
        latent_dim: 3,
        noise_sd: 0.1,
        offset: 2.0,
        seed: 7,
    })
    .generate();
    let mut datasets = app.datasets().await;
    let ds = upload(&mut datasets, "source", &COLS, &values, 1 << 16)
        .await
        .unwrap();
    let missing = "ds_00000000000000000000000000";
    for _ in 0..2 {
        let e = datasets
            .get(proto::GetDatasetRequest { id: missing.into() })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::NotFound);
    }
    let mut health = tonic_health::pb::health_client::HealthClient::new(app.channel().await);
    health
        .check(tonic_health::pb::HealthCheckRequest::default())
        .await
        .unwrap();
    // A method no service has: answered UNIMPLEMENTED, counted under one fixed label.
    let mut grpc = tonic::client::Grpc::new(app.channel().await);
    grpc.ready().await.unwrap();
    let e = grpc
        .unary::<_, proto::DatasetInfo, _>(
            tonic::Request::new(proto::GetDatasetRequest { id: missing.into() }),
            http::uri::PathAndQuery::from_static("/mantra.v1.NoSuchService/Nothing"),
            tonic_prost::ProstCodec::default(),
        )
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unimplemented);

    let after = scrape(app.metrics_addr).await;
    let moved = |key: &str| value(&after, key) - value(&before, key);
    assert_eq!(moved(&requests(GET, "NOT_FOUND")), 2.0);
    assert_eq!(moved(&requests(GET, "OK")), 0.0);
    assert_eq!(moved(&latency_count(GET)), 2.0);
    assert_eq!(moved(&requests(UPLOAD, "OK")), 1.0);
    assert_eq!(moved(&latency_count(UPLOAD)), 1.0);
    assert_eq!(moved(&requests(HEALTH, "OK")), 1.0);
    assert_eq!(moved(&requests("unknown", "UNIMPLEMENTED")), 1.0);
    assert!(
        after.keys().all(|k| !k.contains("NoSuchService")),
        "a client's path became a label"
    );
    assert!(
        value(
            &after,
            &format!("mantra_rpc_duration_seconds_sum{{method=\"{UPLOAD}\"}}")
        ) > 0.0
    );
    // Stored bytes are rows × columns × 8, as uploaded.
    assert_eq!(ds.rows, rows as u64);
    assert_eq!(
        value(&after, "mantra_dataset_bytes_stored"),
        (values.len() * 8) as f64
    );

    // One worker: a long hyperparameter fit holds it, so the two jobs behind it stay queued.
    let train = |restarts: u32, max_rows: u32| {
        common::train_job(
            &ds.id,
            proto::HyperFitOptions {
                max_rows,
                restarts,
                seed: 1,
            },
        )
    };
    let mut jobs = app.jobs().await;
    let ids: Vec<String> = jobs
        .submit(proto::SubmitJobsRequest {
            jobs: vec![train(50, 1500), train(1, 300), train(1, 300)],
        })
        .await
        .unwrap()
        .into_inner()
        .jobs
        .into_iter()
        .map(|j| j.id)
        .collect();
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let j = jobs
            .get(proto::GetJobRequest { id: ids[0].clone() })
            .await
            .unwrap()
            .into_inner();
        if j.state == proto::JobState::Running as i32 {
            break;
        }
        assert!(Instant::now() < deadline, "the long job never ran: {j:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let queued = scrape(app.metrics_addr).await;
    assert_eq!(value(&queued, "mantra_jobs_queued"), 2.0);
    assert!(value(&queued, &requests(JOB_GET, "OK")) >= 1.0);

    // Cancelled: the queued two at once (no attempt, so no duration), the running one by its
    // worker, which times the attempt. The queued ones first: cancelled after the running one,
    // one of them could start on the freed worker and be timed too.
    for id in ids.iter().rev() {
        jobs.cancel(proto::CancelJobRequest { id: id.clone() })
            .await
            .unwrap();
    }
    let cancelled = "mantra_job_duration_seconds_count{kind=\"train_model\",outcome=\"cancelled\"}";
    let deadline = Instant::now() + Duration::from_secs(30);
    let ended = loop {
        let s = scrape(app.metrics_addr).await;
        if value(&s, cancelled) >= 1.0 {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "the cancelled job was never timed"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(value(&ended, cancelled), 1.0);
    assert_eq!(value(&ended, "mantra_jobs_queued"), 0.0);
    assert!(
        ended
            .keys()
            .all(|k| !k.starts_with("mantra_job_duration_seconds_count") || k == cancelled),
        "only the cancelled attempt was timed"
    );

    // Only /metrics is served.
    for path in ["/nope", "/", "/metrics/x"] {
        assert_eq!(http_get(app.metrics_addr, path).await.0, 404, "{path}");
    }
}

#[tokio::test]
async fn a_metrics_address_that_cannot_be_bound_is_an_error_naming_metrics_addr() {
    let dir = tempfile::tempdir().unwrap();
    let error = Application::build(ServerConfig {
        addr: "127.0.0.1:0".into(),
        db_url: format!("sqlite://{}", dir.path().join("m.db").display()),
        metrics_addr: Some("not an address".into()),
        ..ServerConfig::default()
    })
    .await
    .err()
    .expect("the build fails");
    assert!(error.to_string().contains("metrics_addr"), "{error}");
}

/// The real binary serving on a free port with stderr in `log`, and its URL (from the
/// "mantra listening on" line) and, with `--metrics-addr`, its metrics address.
fn serve(db: &Path, log: &Path, extra: &[&str]) -> (Child, String, Option<SocketAddr>) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_mantra"))
        .args(["serve", "--addr", "127.0.0.1:0", "--db"])
        .arg(format!("sqlite://{}", db.display()))
        .args(extra)
        .env_remove("RUST_LOG")
        .env_remove("MANTRA_LOG_FORMAT")
        .env_remove("MANTRA_METRICS_ADDR")
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .expect("starts mantra serve");
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let first = lines.next().expect("a line").unwrap();
    let addr = first
        .strip_prefix("mantra listening on ")
        .unwrap_or_else(|| panic!("unexpected first line: {first}"));
    let metrics = extra.contains(&"--metrics-addr").then(|| {
        let second = lines.next().expect("a second line").unwrap();
        second
            .strip_prefix("mantra metrics on http://")
            .and_then(|s| s.strip_suffix("/metrics"))
            .unwrap_or_else(|| panic!("unexpected second line: {second}"))
            .parse()
            .unwrap()
    });
    (child, format!("http://{addr}"), metrics)
}

/// `mantra dataset list` against `url`, which must succeed.
async fn list_datasets(url: &str) {
    let out = common::mantra(common::cli_args(url, &["dataset", "list"])).await;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Stops `child` (SIGKILL: every line was written unbuffered before the RPC answered).
fn stop(mut child: Child) {
    child.kill().unwrap();
    child.wait().unwrap();
}

#[tokio::test]
async fn the_binary_logs_to_a_file_without_colour_codes_and_one_line_per_request() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("serve.log");
    let (child, url, _) = serve(&dir.path().join("m.db"), &log, &[]);
    list_datasets(&url).await;
    stop(child);
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(!text.contains('\x1b'), "colour codes in a file:\n{text}");
    assert!(
        text.lines().any(|l| l.contains(" INFO ")
            && l.contains("method=/mantra.v1.DatasetService/List")
            && l.contains("code=OK")
            && l.contains("latency_ms=")),
        "no request line:\n{text}"
    );
}

#[tokio::test]
async fn with_log_format_json_every_line_is_a_json_object_and_metrics_are_served() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("serve.log");
    let (child, url, metrics) = serve(
        &dir.path().join("m.db"),
        &log,
        &["--log-format", "json", "--metrics-addr", "127.0.0.1:0"],
    );
    list_datasets(&url).await;
    let samples = scrape(metrics.expect("the metrics address is printed")).await;
    stop(child);
    assert_eq!(
        value(&samples, &requests("/mantra.v1.DatasetService/List", "OK")),
        1.0
    );
    let text = std::fs::read_to_string(&log).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect();
    assert!(!lines.is_empty());
    for l in &lines {
        assert!(
            l["timestamp"].is_string() && l["level"].is_string() && l["message"].is_string(),
            "{l}"
        );
    }
    let rpc = lines
        .iter()
        .find(|l| l["message"] == "rpc")
        .unwrap_or_else(|| panic!("no request line:\n{text}"));
    assert_eq!(rpc["level"], "INFO");
    assert_eq!(rpc["method"], "/mantra.v1.DatasetService/List");
    assert_eq!(rpc["code"], "OK");
    assert!(
        rpc["latency_ms"].as_f64().is_some_and(|ms| ms >= 0.0),
        "{rpc}"
    );
}

#[tokio::test]
async fn a_stream_the_client_drops_is_counted_as_cancelled_when_it_goes() {
    let app = common::spawn_app().await;
    let watch = "/grpc.health.v1.Health/Watch";
    let mut health = tonic_health::pb::health_client::HealthClient::new(app.channel().await);
    let mut stream = health
        .watch(tonic_health::pb::HealthCheckRequest::default())
        .await
        .unwrap()
        .into_inner();
    stream.message().await.unwrap().expect("the current status");
    // Open: not counted yet.
    let open = scrape(app.metrics_addr).await;
    assert_eq!(value(&open, &latency_count(watch)), 0.0);
    drop(stream);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let s = scrape(app.metrics_addr).await;
        if value(&s, &latency_count(watch)) > 0.0 {
            assert_eq!(value(&s, &requests(watch, "CANCELLED")), 1.0);
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the dropped stream was never counted"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}
