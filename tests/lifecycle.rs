//! The real binary's life: SIGTERM during uploads (the one that finishes within the grace
//! period is stored, the one that does not leaves nothing, and the server exits 0), SIGTERM
//! during a job (it goes back on the queue uncounted), and TLS with a self-signed
//! certificate made here, from the Rust client and the CLI.

mod common;

use common::{connect_url, serve_binary, sigterm, wait_exit};
use mantra::proto;
use mantra::proto::dataset_service_client::DatasetServiceClient;
use mantra::proto::job_service_client::JobServiceClient;
use mantra::store::Store;
use mantra::tenant::Tenant;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

const COLS: [&str; 3] = ["a", "b", "c"];
/// The columns `common::train_job` trains on (s1–s3 → s4).
const TRAIN_COLS: [&str; 4] = ["s1", "s2", "s3", "s4"];

/// An upload whose messages the test feeds one by one.
struct OpenUpload {
    tx: mpsc::Sender<proto::UploadRequest>,
    reply: tokio::task::JoinHandle<Result<proto::DatasetInfo, tonic::Status>>,
}

async fn open_upload(channel: tonic::transport::Channel, name: &str) -> OpenUpload {
    let (tx, rx) = mpsc::channel(4);
    tx.send(common::header(name, &COLS)).await.unwrap();
    let reply = tokio::spawn(async move {
        DatasetServiceClient::new(channel)
            .upload(ReceiverStream::new(rx))
            .await
            .map(|r| r.into_inner())
    });
    OpenUpload { tx, reply }
}

fn rows(n: usize, seed: f64) -> Vec<u8> {
    let values: Vec<f64> = (0..n * COLS.len()).map(|i| seed + i as f64).collect();
    mantra::codec::encode_f64s(&values)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_during_uploads_stores_the_finished_one_leaves_no_partial_one_and_exits_0() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("mantra.db");
    let log = dir.path().join("serve.log");
    let (mut child, url) = serve_binary(&db, &log, &["--shutdown-grace", "1.5"]);
    let channel = connect_url(&url).await;

    // Health is watched from before the signal.
    let mut health = HealthClient::new(channel.clone());
    let mut statuses = health
        .watch(HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    let first = statuses.message().await.unwrap().unwrap();
    assert_eq!(first.status, ServingStatus::Serving as i32);

    let finishing = open_upload(channel.clone(), "finishes-in-grace").await;
    let stalled = open_upload(channel.clone(), "stalls").await;
    finishing
        .tx
        .send(common::data(rows(1000, 0.0)))
        .await
        .unwrap();
    stalled
        .tx
        .send(common::data(rows(1000, 7.0)))
        .await
        .unwrap();
    // Both uploads are under way on the server before the signal.
    tokio::time::sleep(Duration::from_millis(300)).await;
    sigterm(&child);

    let serving = tokio::time::timeout(Duration::from_secs(5), statuses.message())
        .await
        .expect("health changes")
        .unwrap()
        .unwrap();
    assert_eq!(serving.status, ServingStatus::NotServing as i32);
    // A new connection is refused while the server drains.
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert!(
        mantra::transport::client_endpoint(&url)
            .unwrap()
            .connect()
            .await
            .is_err(),
        "the listener is closed after the signal"
    );

    // The one in flight finishes within the grace period and is stored...
    finishing
        .tx
        .send(common::data(rows(500, 1.0)))
        .await
        .unwrap();
    drop(finishing.tx);
    let stored = finishing
        .reply
        .await
        .unwrap()
        .expect("in-flight upload finishes");
    assert_eq!(stored.rows, 1500);
    // ...the one that never ends is cut at the end of the grace period.
    let started = Instant::now();
    let status = wait_exit(&mut child, Duration::from_secs(20));
    assert!(
        status.success(),
        "exit status {status:?}; log: {}",
        read(&log)
    );
    assert!(started.elapsed() < Duration::from_secs(10));
    let cut = stalled.reply.await.unwrap();
    assert!(cut.is_err(), "the stalled upload cannot succeed: {cut:?}");

    // Only the finished data set is visible, in full.
    let store = Store::open(&format!("sqlite://{}", db.display()))
        .await
        .unwrap();
    let (listed, _) = store.list_datasets(&Tenant::open(), 0, 10).await.unwrap();
    assert_eq!(listed.len(), 1, "{listed:?}");
    assert_eq!(listed[0].name, "finishes-in-grace");
    assert_eq!(listed[0].rows, 1500);
    store.close().await;
    // The next start removes whatever the cut upload had written.
    let (mut again, _) = serve_binary(&db, &dir.path().join("serve2.log"), &[]);
    sigterm(&again);
    assert!(wait_exit(&mut again, Duration::from_secs(20)).success());
    let store = Store::open(&format!("sqlite://{}", db.display()))
        .await
        .unwrap();
    let chunks = store.dataset_chunks(&listed[0].id).await.unwrap().len() as i64;
    assert_eq!(store.count_all_chunks().await.unwrap(), chunks);
    store.close().await;
    let text = read(&log);
    assert!(text.contains("shutting down"), "{text}");
}

fn read(path: &std::path::Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

/// Polls job `id` until it runs (for up to a minute) and returns it.
async fn until_running(
    jobs: &mut JobServiceClient<tonic::transport::Channel>,
    id: &str,
) -> proto::Job {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let job = jobs
            .get(proto::GetJobRequest { id: id.into() })
            .await
            .unwrap()
            .into_inner();
        if job.state == proto::JobState::Running as i32 {
            return job;
        }
        assert!(Instant::now() < deadline, "job {id} did not start: {job:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_during_a_job_puts_it_back_on_the_queue_uncounted() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("mantra.db");
    let (mut child, url) = serve_binary(
        &db,
        &dir.path().join("serve.log"),
        &["--job-workers", "1", "--shutdown-grace", "5"],
    );
    let channel = connect_url(&url).await;
    let mut rng = common::SplitMix(4);
    let values: Vec<f64> = (0..3000 * TRAIN_COLS.len())
        .map(|_| (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
        .collect();
    let mut datasets = DatasetServiceClient::new(channel.clone());
    let id = common::upload(&mut datasets, "d", &TRAIN_COLS, &values, 1 << 16)
        .await
        .unwrap()
        .id;
    let mut jobs = JobServiceClient::new(channel);
    let job_id = jobs
        .submit(proto::SubmitJobsRequest {
            jobs: vec![common::train_job(
                &id,
                proto::HyperFitOptions {
                    max_rows: 1500,
                    restarts: 50,
                    seed: 3,
                },
            )],
        })
        .await
        .unwrap()
        .into_inner()
        .jobs[0]
        .id
        .clone();
    until_running(&mut jobs, &job_id).await;
    sigterm(&child);
    let status = wait_exit(&mut child, Duration::from_secs(20));
    assert!(status.success(), "{status:?}");

    let url_db = format!("sqlite://{}", db.display());
    let store = Store::open(&url_db).await.unwrap();
    let parsed = mantra::ids::JobId::parse(&job_id, "id").unwrap();
    let job = store.job(&Tenant::open(), &parsed).await.unwrap();
    assert_eq!(job.state, mantra::store::JobState::Queued, "{job:?}");
    assert_eq!(
        job.attempts, 0,
        "a graceful stop does not count the attempt"
    );
    store.close().await;

    // The next server runs it again, as its first counted attempt.
    let (mut second, url) = serve_binary(&db, &dir.path().join("serve2.log"), &[]);
    let mut jobs = JobServiceClient::new(connect_url(&url).await);
    let job = until_running(&mut jobs, &job_id).await;
    assert_eq!(job.attempts, 1);
    jobs.cancel(proto::CancelJobRequest { id: job_id })
        .await
        .unwrap();
    sigterm(&second);
    assert!(wait_exit(&mut second, Duration::from_secs(20)).success());
}

/// A self-signed certificate for 127.0.0.1 and localhost, as PEM (certificate, key).
fn self_signed() -> (String, String) {
    let certified =
        rcgen::generate_simple_self_signed(vec!["127.0.0.1".into(), "localhost".into()]).unwrap();
    (certified.cert.pem(), certified.signing_key.serialize_pem())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_round_trip_with_a_self_signed_certificate() {
    let dir = tempfile::tempdir().unwrap();
    let (cert, key) = self_signed();
    let cert_path = dir.path().join("cert.pem");
    let key_path = dir.path().join("key.pem");
    std::fs::write(&cert_path, &cert).unwrap();
    std::fs::write(&key_path, &key).unwrap();
    let db = dir.path().join("mantra.db");
    let (mut child, url) = serve_binary(
        &db,
        &dir.path().join("serve.log"),
        &[
            "--tls-cert",
            cert_path.to_str().unwrap(),
            "--tls-key",
            key_path.to_str().unwrap(),
        ],
    );
    let https = url.replace("http://", "https://");

    // The Rust client trusting the certificate: an upload and a bit-exact download.
    let channel = mantra::transport::client_endpoint(&https)
        .unwrap()
        .tls_config(mantra::transport::client_tls(Some(cert.as_bytes())))
        .unwrap()
        .connect()
        .await
        .expect("TLS connects");
    let mut datasets = DatasetServiceClient::new(channel);
    let values: Vec<f64> = (0..300).map(|i| i as f64 * 0.25 - 7.0).collect();
    let info = common::upload(&mut datasets, "over-tls", &COLS, &values, 512)
        .await
        .unwrap();
    let (_, bytes) = common::download(&mut datasets, &info.id).await.unwrap();
    assert_eq!(bytes, mantra::codec::encode_f64s(&values));

    // Plaintext to a TLS port fails; TLS without trusting the certificate fails.
    let plain = mantra::transport::client_endpoint(&url)
        .unwrap()
        .connect()
        .await;
    if let Ok(c) = plain {
        let e = DatasetServiceClient::new(c)
            .list(proto::ListDatasetsRequest::default())
            .await
            .unwrap_err();
        assert_ne!(e.code(), tonic::Code::Ok);
    }
    let untrusted = mantra::transport::client_endpoint(&https)
        .unwrap()
        .tls_config(mantra::transport::client_tls(None))
        .unwrap()
        .connect()
        .await;
    assert!(untrusted.is_err(), "an unknown issuer is refused");

    // The CLI, as a user types it.
    let cli = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_mantra"))
            .args(args)
            .output()
            .unwrap()
    };
    let out = cli(&[
        "health",
        "--server",
        &https,
        "--ca",
        cert_path.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("SERVING"));
    let out = cli(&[
        "dataset",
        "--json",
        "list",
        "--server",
        &https,
        "--ca",
        cert_path.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("over-tls"));
    let out = cli(&["health", "--server", &https]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("UNAVAILABLE") && err.contains("cannot connect"),
        "{err}"
    );
    let out = cli(&[
        "health",
        "--server",
        &url,
        "--ca",
        cert_path.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("needs an https://"));

    sigterm(&child);
    assert!(wait_exit(&mut child, Duration::from_secs(20)).success());
}
