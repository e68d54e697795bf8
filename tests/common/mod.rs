//! The one test helper: a real server on 127.0.0.1:0 over a temporary SQLite file, and
//! typed clients for it.
#![allow(dead_code)]

use mantra::proto::alignment_service_client::AlignmentServiceClient;
use mantra::proto::dataset_service_client::DatasetServiceClient;
use mantra::proto::job_service_client::JobServiceClient;
use mantra::proto::model_service_client::ModelServiceClient;
use mantra::proto::{self, upload_request::Kind};
use mantra::server::{Application, DEFAULT_MAX_DATASET_BYTES, MAX_MESSAGE_BYTES, ServerConfig};
use mantra::service::JobConfig;
use mantra::store::Store;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;
use tempfile::TempDir;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tonic::transport::Channel;

pub struct TestApp {
    pub addr: SocketAddr,
    /// Prometheus metrics (`GET /metrics`); every test server serves them.
    pub metrics_addr: SocketAddr,
    /// The inference protocol's REST binding, when the configuration asks for it.
    pub http_addr: Option<SocketAddr>,
    pub url: String,
    pub db_url: String,
    dir: TempDir,
    config: ServerConfig,
    shutdown: Option<oneshot::Sender<()>>,
    server: Option<JoinHandle<()>>,
}

pub async fn spawn_app() -> TestApp {
    spawn_app_with_limit(DEFAULT_MAX_DATASET_BYTES).await
}

pub async fn spawn_app_with_limit(max_dataset_bytes: u64) -> TestApp {
    spawn_app_with_config(|c| c.max_dataset_bytes = max_dataset_bytes).await
}

/// A server on a fresh database, configured by `configure` (which must leave `addr` and
/// `db_url` alone).
pub async fn spawn_app_with_config(configure: impl FnOnce(&mut ServerConfig)) -> TestApp {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut config = ServerConfig::default();
    configure(&mut config);
    start(dir, config).await
}

/// A server whose job system is configured by `jobs`.
pub async fn spawn_app_with_jobs(jobs: JobConfig) -> TestApp {
    spawn_app_with_config(|c| c.jobs = jobs).await
}

/// The backend the in-process test servers use: SQLite, or with
/// `MANTRA_TEST_BACKEND=postgres` (and `MANTRA_TEST_PG`) a new PostgreSQL database per
/// server, so the same integration cases run on both (`.ci/run` runs them twice).
async fn fresh_db_url(dir: &TempDir) -> String {
    match std::env::var("MANTRA_TEST_BACKEND").as_deref() {
        Ok("postgres") => mantra::store::test_pg::fresh_database("integration test")
            .await
            .expect("MANTRA_TEST_BACKEND=postgres needs MANTRA_TEST_PG"),
        Ok("sqlite") | Err(_) => format!("sqlite://{}", dir.path().join("mantra.db").display()),
        Ok(other) => panic!("MANTRA_TEST_BACKEND must be sqlite or postgres, not {other}"),
    }
}

/// Whether the test servers run on PostgreSQL (some cases are about SQLite's start-up).
pub fn on_postgres() -> bool {
    std::env::var("MANTRA_TEST_BACKEND").as_deref() == Ok("postgres")
}

async fn start(dir: TempDir, mut config: ServerConfig) -> TestApp {
    // A restart keeps its database.
    let db_url = if config.db_url.starts_with("postgres") {
        config.db_url.clone()
    } else {
        fresh_db_url(&dir).await
    };
    config.addr = "127.0.0.1:0".into();
    config.db_url = db_url.clone();
    // Every test server serves metrics too, so starting and stopping them is exercised.
    if config.metrics_addr.is_none() {
        config.metrics_addr = Some("127.0.0.1:0".into());
    }
    let app = Application::build(config.clone())
        .await
        .expect("server builds");
    let addr = app.local_addr();
    let metrics_addr = app.metrics_addr().expect("metrics are served");
    let http_addr = app.http_addr();
    let (tx, rx) = oneshot::channel::<()>();
    let server = tokio::spawn(async move {
        app.run_until(async {
            let _ = rx.await;
        })
        .await
        .expect("server runs");
    });
    TestApp {
        addr,
        metrics_addr,
        http_addr,
        url: format!("http://{addr}"),
        db_url,
        dir,
        config,
        shutdown: Some(tx),
        server: Some(server),
    }
}

impl TestApp {
    pub async fn channel(&self) -> Channel {
        mantra::transport::client_endpoint(&self.url)
            .unwrap()
            .connect()
            .await
            .expect("connects")
    }

    /// A channel with (empty) credentials, as the simulator client takes.
    pub async fn client_channel(&self) -> mantra::transport::ClientChannel {
        mantra::transport::with_credentials(
            self.channel().await,
            mantra::transport::Credentials::none(),
        )
    }

    pub async fn datasets(&self) -> DatasetServiceClient<Channel> {
        DatasetServiceClient::new(self.channel().await)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }

    pub async fn alignments(&self) -> AlignmentServiceClient<Channel> {
        AlignmentServiceClient::new(self.channel().await)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }

    pub async fn models(&self) -> ModelServiceClient<Channel> {
        ModelServiceClient::new(self.channel().await)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }

    pub fn dir(&self) -> PathBuf {
        self.dir.path().to_owned()
    }

    /// Stops the server gracefully and waits for it.
    pub async fn stop(self) -> (TempDir, u64) {
        let (dir, config) = self.stop_keeping_config().await;
        (dir, config.max_dataset_bytes)
    }

    async fn stop_keeping_config(mut self) -> (TempDir, ServerConfig) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let Some(server) = self.server.take() {
            server.await.expect("server task");
        }
        let dir = std::mem::replace(&mut self.dir, tempfile::tempdir().unwrap());
        (dir, self.config.clone())
    }

    /// Stops the server and starts a new one on the same database.
    pub async fn restart(self) -> TestApp {
        let (dir, config) = self.stop_keeping_config().await;
        start(dir, config).await
    }

    pub async fn jobs(&self) -> JobServiceClient<Channel> {
        JobServiceClient::new(self.channel().await)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }

    /// A second handle on the database, to look beneath the API.
    pub async fn store(&self) -> Store {
        Store::open(&self.db_url).await.expect("store opens")
    }

    /// Waits (up to 10 s) until no chunk of any data set, pending or not, is stored.
    pub async fn assert_no_chunks_remain(&self) {
        let store = self.store().await;
        for _ in 0..200 {
            if store.count_all_chunks().await.unwrap() == 0 {
                return;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("{} chunks remain", store.count_all_chunks().await.unwrap());
    }
}

impl Drop for TestApp {
    fn drop(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
    }
}

/// Column headers named with the convention (roles unspecified, inferred by the server).
pub fn header(name: &str, columns: &[&str]) -> proto::UploadRequest {
    proto::UploadRequest {
        kind: Some(Kind::Header(proto::UploadHeader {
            name: name.into(),
            robot: "wam".into(),
            sample_rate_hz: 500.0,
            columns: columns
                .iter()
                .map(|c| proto::Column {
                    name: (*c).into(),
                    role: 0,
                    joint_index: None,
                })
                .collect(),
        })),
    }
}

pub fn data(bytes: Vec<u8>) -> proto::UploadRequest {
    proto::UploadRequest {
        kind: Some(Kind::Data(bytes.into())),
    }
}

/// What a generated client runs over: a plain `Channel`, or one with credentials
/// (`mantra::transport::ClientChannel`).
pub trait GrpcTransport:
    tonic::client::GrpcService<
        tonic::body::Body,
        Error: Into<tonic::codegen::StdError>,
        ResponseBody: tonic::codegen::Body<
            Data = tonic::codegen::Bytes,
            Error: Into<tonic::codegen::StdError> + Send,
        > + Send
                          + 'static,
    >
{
}

impl<T> GrpcTransport for T where
    T: tonic::client::GrpcService<
            tonic::body::Body,
            Error: Into<tonic::codegen::StdError>,
            ResponseBody: tonic::codegen::Body<
                Data = tonic::codegen::Bytes,
                Error: Into<tonic::codegen::StdError> + Send,
            > + Send
                              + 'static,
        >
{
}

/// An alignment as `Get` returns it and as `Export`'s bytes decode.
pub async fn get_and_export(
    client: &mut AlignmentServiceClient<Channel>,
    id: &str,
) -> (proto::FittedAlignment, proto::FittedAlignment) {
    use prost::Message;
    let got = client
        .get(proto::GetAlignmentRequest { id: id.into() })
        .await
        .unwrap()
        .into_inner();
    let bytes = client
        .export(proto::ExportAlignmentRequest { id: id.into() })
        .await
        .unwrap()
        .into_inner()
        .data;
    (got, proto::FittedAlignment::decode(&bytes[..]).unwrap())
}

/// Uploads `values` (row-major) under `columns`, in messages of `chunk_bytes`.
pub async fn upload<T: GrpcTransport>(
    client: &mut DatasetServiceClient<T>,
    name: &str,
    columns: &[&str],
    values: &[f64],
    chunk_bytes: usize,
) -> Result<proto::DatasetInfo, tonic::Status> {
    let bytes = mantra::codec::encode_f64s(values);
    let mut messages = vec![header(name, columns)];
    messages.extend(bytes.chunks(chunk_bytes.max(1)).map(|c| data(c.to_vec())));
    client
        .upload(tokio_stream::iter(messages))
        .await
        .map(|r| r.into_inner())
}

/// Downloads a data set's bytes.
pub async fn download<T: GrpcTransport>(
    client: &mut DatasetServiceClient<T>,
    id: &str,
) -> Result<(proto::DatasetInfo, Vec<u8>), tonic::Status> {
    let mut stream = client
        .download(proto::DownloadDatasetRequest { id: id.into() })
        .await?
        .into_inner();
    let mut info = None;
    let mut bytes = Vec::new();
    while let Some(m) = stream.message().await? {
        if info.is_none() {
            info = m.info;
        }
        bytes.extend_from_slice(&m.data);
    }
    Ok((info.expect("first message carries the metadata"), bytes))
}

/// A small seeded generator (SplitMix64) so tests need no RNG crate.
pub struct SplitMix(pub u64);

impl SplitMix {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// A finite f64 from uniformly random bits: covers subnormals and extreme exponents.
    pub fn finite_bits(&mut self) -> f64 {
        loop {
            let v = f64::from_bits(self.next_u64());
            if v.is_finite() {
                return v;
            }
        }
    }
}

/// Runs the `mantra` binary with `args` (off the runtime) and returns its output.
pub async fn mantra(args: Vec<String>) -> std::process::Output {
    tokio::task::spawn_blocking(move || {
        std::process::Command::new(env!("CARGO_BIN_EXE_mantra"))
            .args(&args)
            .env_remove("MANTRA_SERVER")
            .output()
            .expect("runs mantra")
    })
    .await
    .unwrap()
}

/// `rest` followed by `--server URL`.
pub fn cli_args(server: &str, rest: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = rest.iter().map(|s| s.to_string()).collect();
    v.extend(["--server".to_string(), server.to_string()]);
    v
}

/// Parses stdout, which `--json` makes exactly one JSON object; fails with stderr otherwise.
pub fn json_of(out: &std::process::Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout.clone()).unwrap();
    assert_eq!(text.trim().lines().count(), 1, "one line of JSON: {text}");
    serde_json::from_str(text.trim()).expect("valid JSON")
}

/// A CSV file's header and rows of numbers.
pub fn read_csv(path: &std::path::Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(path).expect("reads the CSV");
    let mut lines = text.lines();
    let header = lines
        .next()
        .expect("a header")
        .split(',')
        .map(String::from)
        .collect();
    let rows = lines
        .map(|l| l.split(',').map(|v| v.parse().expect("a number")).collect())
        .collect();
    (header, rows)
}

/// Writes `rows` under `names` as CSV (shortest round-trip representation).
pub fn write_csv(path: &std::path::Path, names: &[&str], rows: &[Vec<f64>]) {
    let mut buf = ryu::Buffer::new();
    let mut text = names.join(",") + "\n";
    for row in rows {
        let cells: Vec<String> = row.iter().map(|v| buf.format(*v).to_string()).collect();
        text += &(cells.join(",") + "\n");
    }
    std::fs::write(path, &text).unwrap();
}

/// The `mantra serve` binary on port 0 over the SQLite file `db`, with its stderr in `log`
/// and `extra` flags; returns the child and its URL (read from the "mantra listening on"
/// line, so the server is bound when this returns).
pub fn serve_binary(
    db: &std::path::Path,
    log: &std::path::Path,
    extra: &[&str],
) -> (std::process::Child, String) {
    serve_binary_on(&format!("sqlite://{}", db.display()), log, extra)
}

/// The real binary serving the database at `db_url` on a free loopback port, logging to
/// `log`; returns the process and its URL once it listens.
pub fn serve_binary_on(
    db_url: &str,
    log: &std::path::Path,
    extra: &[&str],
) -> (std::process::Child, String) {
    use std::io::{BufRead, BufReader};
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_mantra"))
        .args(["serve", "--addr", "127.0.0.1:0", "--db", db_url])
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .expect("mantra serve starts");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .trim()
        .strip_prefix("mantra listening on ")
        .unwrap_or_else(|| {
            panic!(
                "unexpected first line {line:?}; log: {}",
                std::fs::read_to_string(log).unwrap_or_default()
            )
        })
        .to_string();
    (child, format!("http://{addr}"))
}

/// A channel to `url`, retrying for up to 5 s.
pub async fn connect_url(url: &str) -> Channel {
    for _ in 0..100 {
        if let Ok(c) = mantra::transport::client_endpoint(url)
            .unwrap()
            .connect()
            .await
        {
            return c;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("cannot connect to {url}");
}

/// Sends SIGTERM to a child process.
pub fn sigterm(child: &std::process::Child) {
    let status = std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .expect("kill runs");
    assert!(status.success(), "kill -TERM failed");
}

/// Waits up to `limit` for a child to exit.
pub fn wait_exit(child: &mut std::process::Child, limit: Duration) -> std::process::ExitStatus {
    let deadline = std::time::Instant::now() + limit;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("the server did not exit within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A training job on `dataset` (inputs s1–s3, output s4, 40 basis vectors) whose
/// hyperparameter fit takes as long as `hyper_fit` makes it.
pub fn train_job(dataset: &str, hyper_fit: proto::HyperFitOptions) -> proto::JobSpec {
    proto::JobSpec {
        kind: Some(proto::job_spec::Kind::TrainModel(
            proto::TrainModelRequest {
                dataset_ids: vec![dataset.into()],
                inputs: Some(proto::ColumnSelection {
                    entries: vec!["s1".into(), "s2".into(), "s3".into()],
                    ..Default::default()
                }),
                outputs: Some(proto::ColumnSelection {
                    entries: vec!["s4".into()],
                    ..Default::default()
                }),
                capacity: Some(40),
                hyper_fit: Some(hyper_fit),
                ..Default::default()
            },
        )),
    }
}

/// Runs a transform and gathers `(columns, row-major values, stored data set)`.
pub async fn transform_rows(
    client: &mut AlignmentServiceClient<Channel>,
    request: proto::TransformRequest,
) -> Result<(Vec<proto::Column>, Vec<f64>, Option<proto::DatasetInfo>), tonic::Status> {
    let mut stream = client.transform(request).await?.into_inner();
    let (mut columns, mut values, mut stored) = (None, Vec::new(), None);
    while let Some(m) = stream.message().await? {
        if columns.is_none() {
            columns = Some(m.columns);
        }
        values.extend(mantra::codec::decode_f64s(&m.data).unwrap());
        if m.stored.is_some() {
            stored = m.stored;
        }
    }
    Ok((columns.expect("at least one message"), values, stored))
}

/// The largest absolute difference of two equally long slices.
pub fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Submits one job, watches it until it ends, and returns its final state.
pub async fn run_job(app: &TestApp, kind: proto::job_spec::Kind) -> proto::Job {
    let mut jobs = app.jobs().await;
    let job = jobs
        .submit(proto::SubmitJobsRequest {
            jobs: vec![proto::JobSpec { kind: Some(kind) }],
        })
        .await
        .unwrap()
        .into_inner()
        .jobs
        .remove(0);
    let mut stream = jobs
        .watch(proto::WatchJobsRequest {
            ids: vec![job.id.clone()],
        })
        .await
        .unwrap()
        .into_inner();
    while stream.message().await.unwrap().is_some() {}
    jobs.get(proto::GetJobRequest { id: job.id })
        .await
        .unwrap()
        .into_inner()
}
