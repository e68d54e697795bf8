//! Upload and download throughput of a 256 MB data set through the Rust client, beside raw
//! loopback TCP throughput measured in the same run, and (when `MANTRA_BENCH_PYTHON` names
//! a Python with grpcio and numpy, and `MANTRA_BENCH_STUBS` the generated stubs) through the
//! Python client against the same server.
//!
//! Floors from the same run: raw loopback TCP (best of 3) for downloads, and a durable
//! write of the same bytes to a file in the server's database directory (`write` then
//! `fdatasync`, like `dd … conv=fdatasync`) for uploads, which are acknowledged only once
//! durable (the publish commit syncs SQLite's write-ahead log: `Store::publish_upload`).
//! The Python client's download is measured three times, interleaved: messages received and
//! counted, as the Rust client does; received into one preallocated array; and grpcio's own
//! receive with the messages left as raw bytes (not parsed), the floor any Python client on
//! grpcio sets.
//!
//! `cargo bench --bench dataset_throughput` (see docs/benchmarks.md).

use mantra::codec::encode_f64s;
use mantra::proto::dataset_service_client::DatasetServiceClient;
use mantra::proto::{self, upload_request::Kind};
use mantra::server::{Application, DEFAULT_MAX_DATASET_BYTES, MAX_MESSAGE_BYTES, ServerConfig};
use std::time::Instant;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

const MEGABYTES: usize = 256;
const COLS: usize = 32;
const MESSAGE_BYTES: usize = 4 << 20;
const DOWNLOADS: usize = 3;

fn mb_per_s(bytes: usize, secs: f64) -> f64 {
    bytes as f64 / 1e6 / secs
}

async fn raw_loopback(bytes: usize) -> f64 {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let reader = tokio::spawn(async move {
        let (mut socket, _) = listener.accept().await.unwrap();
        let mut buf = vec![0u8; 1 << 20];
        let mut total = 0;
        while total < bytes {
            let n = socket.read(&mut buf).await.unwrap();
            assert!(n > 0);
            total += n;
        }
    });
    let block = vec![7u8; 1 << 20];
    let start = Instant::now();
    let mut socket = tokio::net::TcpStream::connect(addr).await.unwrap();
    let mut left = bytes;
    while left > 0 {
        let n = left.min(block.len());
        socket.write_all(&block[..n]).await.unwrap();
        left -= n;
    }
    reader.await.unwrap();
    mb_per_s(bytes, start.elapsed().as_secs_f64())
}

/// MB/s of writing `bytes` to a new file at `path` and `fdatasync`ing it, in 4 MiB writes.
fn durable_write(path: &std::path::Path, bytes: &[u8]) -> f64 {
    use std::io::Write;
    let start = Instant::now();
    let mut file = std::fs::File::create(path).unwrap();
    for block in bytes.chunks(MESSAGE_BYTES) {
        file.write_all(block).unwrap();
    }
    file.sync_data().unwrap();
    let rate = mb_per_s(bytes.len(), start.elapsed().as_secs_f64());
    drop(file);
    std::fs::remove_file(path).unwrap();
    rate
}

#[tokio::main]
async fn main() {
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
    let addr = app.local_addr();
    tokio::spawn(app.run_until(std::future::pending()));

    let rows = MEGABYTES * 1_000_000 / (8 * COLS);
    let values: Vec<f64> = (0..rows * COLS).map(|i| (i as f64).sin()).collect();
    let bytes = encode_f64s(&values);
    drop(values);

    let mut raw = 0.0f64;
    for _ in 0..3 {
        raw = raw.max(raw_loopback(bytes.len()).await);
    }
    let disk = durable_write(&dir.path().join("durable.bin"), &bytes);

    let channel = mantra::transport::client_endpoint(&format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut client = DatasetServiceClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let header = proto::UploadRequest {
        kind: Some(Kind::Header(proto::UploadHeader {
            name: "bench".into(),
            robot: String::new(),
            sample_rate_hz: 0.0,
            columns: (0..COLS)
                .map(|i| proto::Column {
                    name: format!("c{i}"),
                    role: 0,
                    joint_index: None,
                })
                .collect(),
        })),
    };
    let mut messages = vec![header];
    messages.extend(bytes.chunks(MESSAGE_BYTES).map(|c| proto::UploadRequest {
        kind: Some(Kind::Data(bytes::Bytes::copy_from_slice(c))),
    }));
    let start = Instant::now();
    let info = client
        .upload(tokio_stream::iter(messages))
        .await
        .unwrap()
        .into_inner();
    let upload = mb_per_s(bytes.len(), start.elapsed().as_secs_f64());

    // Best of DOWNLOADS: the first read may still find the file's pages outside the page cache.
    let mut download = 0.0f64;
    let mut received = 0;
    for _ in 0..DOWNLOADS {
        let start = Instant::now();
        let mut stream = client
            .download(proto::DownloadDatasetRequest {
                id: info.id.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        received = 0;
        while let Some(m) = stream.message().await.unwrap() {
            received += m.data.len();
        }
        download = download.max(mb_per_s(received, start.elapsed().as_secs_f64()));
    }
    assert_eq!(received, bytes.len());

    println!(
        "dataset throughput, {} MB ({rows} × {COLS} f64)",
        bytes.len() / 1_000_000
    );
    println!("  raw loopback TCP      {raw:8.1} MB/s  (1.00)");
    println!("  durable file write    {disk:8.1} MB/s  (write + fdatasync)");
    println!(
        "  rust client upload    {upload:8.1} MB/s  ({:.2} of raw, {:.2} of the durable write)",
        upload / raw,
        upload / disk
    );
    println!(
        "  rust client download  {download:8.1} MB/s  ({:.2} of raw)",
        download / raw
    );

    if let (Ok(python), Ok(stubs)) = (
        std::env::var("MANTRA_BENCH_PYTHON"),
        std::env::var("MANTRA_BENCH_STUBS"),
    ) {
        // Waited for off the runtime: a blocked worker would leave the server one thread.
        let out = tokio::task::spawn_blocking(move || {
            std::process::Command::new(python)
                .arg("benches/throughput.py")
                .args([
                    "--server",
                    &addr.to_string(),
                    "--megabytes",
                    &MEGABYTES.to_string(),
                ])
                .env("PYTHONPATH", stubs)
                .output()
                .expect("runs the Python client")
        })
        .await
        .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        for line in text.lines() {
            if let Some((what, value)) = line.split_once('=') {
                let v: f64 = value.trim().parse().unwrap_or(f64::NAN);
                let (rust, label) = if what == "upload" {
                    (upload, "upload  ")
                } else {
                    (download, "download")
                };
                let note = match what {
                    "download_kept" => ", into one array",
                    "download_raw" => ", grpcio's raw messages, not parsed: the floor",
                    _ => "",
                };
                println!(
                    "  python client {label}{v:8.1} MB/s  ({:.2} of raw, {:.2} of rust{note})",
                    v / raw,
                    v / rust
                );
            }
        }
        if !out.status.success() {
            eprintln!(
                "python client failed: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
    } else {
        println!("  (set MANTRA_BENCH_PYTHON and MANTRA_BENCH_STUBS for the Python client)");
    }
}
