//! Replicas on PostgreSQL against one server on SQLite, side by side in one run.
//!
//! 1. Job throughput: N small direct fits (default 2000; 300 × 6 → 5 paired rows, J = 3) as
//!    jobs, submitted through the first server (at most 1000 per Submit) and timed from the
//!    first Submit until the database counts all N finished (polled every 10 ms), for
//!    (a) one server on a temporary SQLite file, (b) one replica on PostgreSQL and (c) three
//!    replicas on one PostgreSQL database, with (d), a control, one replica on PostgreSQL
//!    with as many workers as the three have together. Every server is the real binary (`mantra serve`,
//!    W job workers each, default 2). From the database's attempt audit: how many jobs each
//!    replica ran, when each first claimed, the mean attempt and the mean idle gap between
//!    a worker's attempts; from /proc: the machine's CPU and I/O wait while it ran, and the
//!    CPU seconds of the servers, of PostgreSQL and of this process; on PostgreSQL, the
//!    transactions the servers committed per job.
//! 2. Claim latency, in-process against the store: M queued jobs (default 3000), then C
//!    claimers (1, and 6 like three replicas of two workers) each claiming and at once
//!    finishing until the queue is empty; p50, p99 and max of the claim (and the finish), on
//!    SQLite and on PostgreSQL, a fresh database per measurement.
//!
//! `MANTRA_TEST_PG=$(bash .ci/postgres) cargo bench --bench replica_throughput` (see
//! docs/benchmarks.md); without `MANTRA_TEST_PG` only the SQLite parts run.
//! `REPLICA_BENCH_N` sets N, `REPLICA_BENCH_WORKERS` W and `REPLICA_BENCH_CLAIMS` M. A table
//! goes to stderr, one JSON object to stdout.

use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
use mantra::codec::encode_f64s;
use mantra::ids::JobId;
use mantra::proto::{self, job_spec::Kind};
use mantra::server::MAX_MESSAGE_BYTES;
use mantra::store::{JobOutcome, JobState, Lease, NewJob, Store, test_pg};
use mantra::tenant::Tenant;
use serde_json::{Value, json};
use std::collections::{BTreeMap, HashMap};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use tonic::transport::Channel;

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .filter(|&v| v > 0)
        .unwrap_or(default)
}

fn unix_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// A command's trimmed stdout, or `None` if it cannot run.
fn command_output(cmd: &str, args: &[&str]) -> Option<String> {
    let out = Command::new(cmd).args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

// ---- CPU accounting from /proc -------------------------------------------------------------

/// The machine's CPU ticks so far: (busy, I/O wait, total).
fn machine_ticks() -> (u64, u64, u64) {
    let text = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let f: Vec<u64> = text
        .lines()
        .next()
        .unwrap_or_default()
        .split_whitespace()
        .skip(1)
        .filter_map(|v| v.parse().ok())
        .collect();
    let at = |i: usize| f.get(i).copied().unwrap_or(0);
    // user nice system idle iowait irq softirq steal
    let busy = at(0) + at(1) + at(2) + at(5) + at(6) + at(7);
    (busy, at(4), busy + at(3) + at(4))
}

/// User + system CPU ticks of one process (`self` or a pid).
fn process_ticks(pid: &str) -> u64 {
    let Ok(text) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return 0;
    };
    // The fields after the command name's closing parenthesis start at field 3 (state);
    // utime and stime are fields 14 and 15.
    let rest = text.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let at = |i: usize| f.get(i).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
    at(11) + at(12)
}

/// CPU ticks of every process named `postgres`, by pid.
fn postgres_ticks() -> HashMap<String, u64> {
    let mut out = HashMap::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return out;
    };
    for entry in dir.flatten() {
        let pid = entry.file_name().to_string_lossy().to_string();
        if !pid.bytes().all(|b| b.is_ascii_digit()) {
            continue;
        }
        if std::fs::read_to_string(format!("/proc/{pid}/comm"))
            .is_ok_and(|c| c.trim() == "postgres")
        {
            let t = process_ticks(&pid);
            out.insert(pid, t);
        }
    }
    out
}

struct CpuMark {
    machine: (u64, u64, u64),
    servers: Vec<u64>,
    postgres: HashMap<String, u64>,
    bench: u64,
}

fn cpu_mark(servers: &[Replica]) -> CpuMark {
    CpuMark {
        machine: machine_ticks(),
        servers: servers
            .iter()
            .map(|r| process_ticks(&r.child.id().to_string()))
            .collect(),
        postgres: postgres_ticks(),
        bench: process_ticks("self"),
    }
}

/// What ran on the CPUs between two marks.
fn cpu_between(a: &CpuMark, b: &CpuMark, tick_hz: f64) -> Value {
    let total = (b.machine.2 - a.machine.2).max(1) as f64;
    let servers: Vec<f64> = a
        .servers
        .iter()
        .zip(&b.servers)
        .map(|(x, y)| y.saturating_sub(*x) as f64 / tick_hz)
        .collect();
    // Processes that exited between the marks are missed (the pools keep theirs open).
    let postgres: u64 = b
        .postgres
        .iter()
        .map(|(pid, t)| t.saturating_sub(a.postgres.get(pid).copied().unwrap_or(0)))
        .sum();
    json!({
        "machine_busy_fraction": (b.machine.0 - a.machine.0) as f64 / total,
        "machine_iowait_fraction": (b.machine.1 - a.machine.1) as f64 / total,
        "servers_cpu_s": servers,
        "postgres_cpu_s": postgres as f64 / tick_hz,
        "bench_cpu_s": b.bench.saturating_sub(a.bench) as f64 / tick_hz,
    })
}

// ---- servers -------------------------------------------------------------------------------

/// One `mantra serve` process.
struct Replica {
    child: Child,
    url: String,
    /// Its `srv_<hex>` name, as its workers' leases show it.
    id: String,
}

/// Starts the real binary on `db_url`, logging to `dir/<name>.log`, and waits until it
/// listens.
fn start(db_url: &str, dir: &Path, name: &str, workers: usize) -> Replica {
    let log = dir.join(format!("{name}.log"));
    let mut child = Command::new(env!("CARGO_BIN_EXE_mantra"))
        .args(["serve", "--addr", "127.0.0.1:0", "--db", db_url])
        .args(["--job-workers", &workers.to_string()])
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("mantra serve starts");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    let addr = line
        .trim()
        .strip_prefix("mantra listening on ")
        .unwrap_or_else(|| panic!("{name}: unexpected first line {line:?}; log: {text}"))
        .to_string();
    // The start-up line names the replica ("database open … replica=srv_…").
    let id = text
        .split("srv_")
        .nth(1)
        .map(|rest| format!("srv_{}", &rest[..16]))
        .unwrap_or_else(|| panic!("{name} did not log its replica id: {text}"));
    Replica {
        child,
        url: format!("http://{addr}"),
        id,
    }
}

/// SIGTERM, then SIGKILL if it has not exited within 10 s.
fn stop(r: &mut Replica) {
    let _ = Command::new("kill")
        .args(["-TERM", &r.child.id().to_string()])
        .status();
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        if let Ok(Some(_)) = r.child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = r.child.kill();
    let _ = r.child.wait();
}

async fn connect(url: &str) -> Channel {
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

async fn upload(channel: Channel, name: &str, prefix: &str, cols: usize, values: &[f64]) -> String {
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
    proto::dataset_service_client::DatasetServiceClient::new(channel)
        .upload(tokio_stream::iter([header, data]))
        .await
        .unwrap()
        .into_inner()
        .id
}

fn small_fit(sid: &str, tid: &str) -> proto::JobSpec {
    proto::JobSpec {
        kind: Some(Kind::FitAlignment(proto::FitAlignmentRequest {
            source_dataset_id: sid.into(),
            target_dataset_id: tid.into(),
            method: proto::AlignmentMethod::Direct as i32,
            latent_dim: 3,
            ..Default::default()
        })),
    }
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Nearest-rank percentile of sorted values.
fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = ((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

/// Runs N jobs through `replicas` servers on `db_url`; returns the row for the report.
async fn throughput(
    setup: &str,
    db_url: &str,
    replicas: usize,
    workers: usize,
    n: usize,
    tick_hz: f64,
) -> Value {
    let dir = tempfile::tempdir().unwrap();
    let mut servers: Vec<Replica> = (0..replicas)
        .map(|i| start(db_url, dir.path(), &format!("replica{i}"), workers))
        .collect();
    let channel = connect(&servers[0].url).await;
    let (s, t) = LatentLinear::new(LatentLinearSpec {
        rows: 300,
        source_cols: 6,
        target_cols: 5,
        latent_dim: 3,
        noise_sd: 0.1,
        offset: 1.0,
        seed: 5,
    })
    .generate();
    let sid = upload(channel.clone(), "s", "s", 6, &s).await;
    let tid = upload(channel.clone(), "t", "t", 5, &t).await;
    let store = Store::open(db_url).await.unwrap();
    let mut jobs = proto::job_service_client::JobServiceClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);

    let commits_before = pg_commits(db_url).await;
    let before = cpu_mark(&servers);
    let started_ms = unix_ms();
    let started = Instant::now();
    let mut left = n;
    while left > 0 {
        let batch = left.min(1000);
        let specs = (0..batch).map(|_| small_fit(&sid, &tid)).collect();
        let done = jobs
            .submit(proto::SubmitJobsRequest { jobs: specs })
            .await
            .unwrap()
            .into_inner()
            .jobs
            .len();
        assert_eq!(done, batch);
        left -= batch;
    }
    let submit_s = started.elapsed().as_secs_f64();
    let deadline = started + Duration::from_secs(600);
    let mut polls = 0u64;
    // Transactions of this process on the database (not the servers').
    let mut own = 0u64;
    while store.count_jobs_in_state(JobState::Finished).await.unwrap() < n as u64 {
        polls += 1;
        own += 1;
        if polls.is_multiple_of(100) || Instant::now() > deadline {
            own += 1;
            let failed = store.count_jobs_in_state(JobState::Failed).await.unwrap();
            assert_eq!(
                failed,
                0,
                "{setup}: jobs failed; logs in {}",
                dir.path().display()
            );
            assert!(
                Instant::now() < deadline,
                "{setup}: the jobs did not finish within 10 minutes"
            );
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let total_s = started.elapsed().as_secs_f64();
    own += 1;
    let after = cpu_mark(&servers);

    // The audit: who ran what, and when.
    let attempts = store.job_attempts().await.unwrap();
    store.close().await;
    own += 1;
    for r in &mut servers {
        stop(r);
    }
    // Backends report their counts as they exit; give the statistics a moment.
    let commits = match commits_before {
        Some(b) => {
            tokio::time::sleep(Duration::from_millis(1500)).await;
            pg_commits(db_url)
                .await
                .map(|a| (a - b - 1 - own as i64) as f64 / n as f64)
        }
        None => None,
    };
    let finished: Vec<_> = attempts
        .iter()
        .filter(|a| a.5.as_deref() == Some("finished"))
        .collect();
    assert_eq!(finished.len(), n, "{setup}: one finished attempt per job");
    let mut per_replica = Vec::new();
    for (i, r) in servers.iter().enumerate() {
        let mine: Vec<_> = finished
            .iter()
            .filter(|a| a.2.split('/').next() == Some(r.id.as_str()))
            .collect();
        let first = mine.iter().map(|a| a.3).min();
        let last = mine.iter().filter_map(|a| a.4).max();
        per_replica.push(json!({
            "replica": i,
            "id": r.id,
            "jobs": mine.len(),
            "first_claim_ms": first.map(|t| t - started_ms),
            "last_end_ms": last.map(|t| t - started_ms),
        }));
    }
    let attempt_ms: Vec<f64> = finished
        .iter()
        .filter_map(|a| a.4.map(|e| (e - a.3) as f64))
        .collect();
    // Per worker, the idle time between one attempt's end and its next one's start.
    let mut by_worker: BTreeMap<&str, Vec<(i64, i64)>> = BTreeMap::new();
    for a in &finished {
        if let Some(e) = a.4 {
            by_worker.entry(a.2.as_str()).or_default().push((a.3, e));
        }
    }
    let mut gaps = Vec::new();
    for list in by_worker.values_mut() {
        list.sort_unstable();
        gaps.extend(list.windows(2).map(|w| (w[1].0 - w[0].1) as f64));
    }
    let last_end_ms = finished
        .iter()
        .filter_map(|a| a.4)
        .max()
        .unwrap_or(started_ms);

    json!({
        "setup": setup,
        "backend": if db_url.starts_with("sqlite") { "sqlite" } else { "postgres" },
        "replicas": replicas,
        "workers_total": replicas * workers,
        "submit_s": submit_s,
        "total_s": total_s,
        "jobs_per_s": n as f64 / total_s,
        "ms_per_job": total_s * 1e3 / n as f64,
        "last_job_ended_s": (last_end_ms - started_ms) as f64 / 1e3,
        "mean_attempt_ms": mean(&attempt_ms),
        "mean_gap_between_attempts_ms": mean(&gaps),
        "postgres_commits_per_job": commits,
        "per_replica": per_replica,
        "cpu": cpu_between(&before, &after, tick_hz),
    })
}

/// M queued jobs, then `claimers` tasks claiming and finishing until all are done.
async fn claim_latency(backend: &str, db_url: &str, m: usize, claimers: usize) -> Value {
    let store = Store::open(db_url).await.unwrap();
    let tenant = Tenant::open();
    let new: Vec<NewJob> = (0..m)
        .map(|_| NewJob {
            id: JobId::generate(),
            kind: "fit_alignment".into(),
            spec: vec![0u8; 64],
            max_attempts: 3,
        })
        .collect();
    const NOW: &str = "2026-01-01T00:00:00.000Z";
    store
        .insert_jobs(&tenant, &new, NOW, u64::MAX)
        .await
        .unwrap();
    let claimed = Arc::new(AtomicUsize::new(0));
    let started = Instant::now();
    let tasks: Vec<_> = (0..claimers)
        .map(|c| {
            let store = store.clone();
            let claimed = claimed.clone();
            tokio::spawn(async move {
                let owner = format!("srv_bench/{c}");
                let (mut claim_us, mut finish_us, mut empty) = (Vec::new(), Vec::new(), 0usize);
                while claimed.load(Ordering::SeqCst) < m {
                    let t = Instant::now();
                    let job = store
                        .claim_job(&owner, unix_ms(), 60_000, NOW)
                        .await
                        .unwrap();
                    let took = t.elapsed().as_secs_f64() * 1e6;
                    let Some(job) = job else {
                        // Either another claimer took the last job and has not counted it
                        // yet, or the queued rows left were all locked by other claimers
                        // (PostgreSQL's SKIP LOCKED): an empty claim with jobs still queued.
                        if store.count_jobs_in_state(JobState::Queued).await.unwrap() > 0 {
                            empty += 1;
                        }
                        tokio::time::sleep(Duration::from_millis(1)).await;
                        continue;
                    };
                    claimed.fetch_add(1, Ordering::SeqCst);
                    claim_us.push(took);
                    let t = Instant::now();
                    let lease = Lease {
                        job_id: &job.id,
                        owner: &owner,
                        attempt: job.attempt,
                    };
                    let outcome = JobOutcome::Finished {
                        result_id: None,
                        result_json: None,
                    };
                    assert!(
                        store
                            .finish_job(lease, &outcome, unix_ms(), NOW)
                            .await
                            .unwrap()
                    );
                    finish_us.push(t.elapsed().as_secs_f64() * 1e6);
                }
                (claim_us, finish_us, empty)
            })
        })
        .collect();
    let (mut claims, mut finishes, mut empty) = (Vec::new(), Vec::new(), 0);
    for t in tasks {
        let (c, f, e) = t.await.unwrap();
        claims.extend(c);
        finishes.extend(f);
        empty += e;
    }
    let total_s = started.elapsed().as_secs_f64();
    assert_eq!(claims.len(), m, "{backend}: every job claimed once");
    assert_eq!(
        store.count_jobs_in_state(JobState::Finished).await.unwrap(),
        m as u64
    );
    store.close().await;
    claims.sort_by(f64::total_cmp);
    finishes.sort_by(f64::total_cmp);
    json!({
        "backend": backend,
        "claimers": claimers,
        "jobs": m,
        "total_s": total_s,
        "claims_per_s": m as f64 / total_s,
        "claim_p50_us": percentile(&claims, 0.50),
        "claim_p99_us": percentile(&claims, 0.99),
        "claim_max_us": claims.last().copied().unwrap_or(0.0),
        "finish_p50_us": percentile(&finishes, 0.50),
        "finish_p99_us": percentile(&finishes, 0.99),
        "empty_claims_while_queued": empty,
    })
}

/// Transactions committed so far in the PostgreSQL database at `url` (`None` for SQLite).
async fn pg_commits(url: &str) -> Option<i64> {
    use sqlx::Connection;
    if !url.starts_with("postgres") {
        return None;
    }
    let mut conn = sqlx::PgConnection::connect(url).await.ok()?;
    let n: Option<i64> = sqlx::query_scalar(
        "SELECT xact_commit FROM pg_stat_database WHERE datname = current_database()",
    )
    .fetch_one(&mut conn)
    .await
    .ok();
    let _ = conn.close().await;
    n
}

/// The PostgreSQL server's version and the settings that decide what a commit costs.
async fn postgres_settings(url: &str) -> Value {
    use sqlx::Connection;
    let Ok(mut conn) = sqlx::PgConnection::connect(url).await else {
        return Value::Null;
    };
    let mut out = serde_json::Map::new();
    for name in [
        "server_version",
        "synchronous_commit",
        "fsync",
        "wal_sync_method",
    ] {
        let v: Option<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SHOW {name}")))
            .fetch_one(&mut conn)
            .await
            .ok();
        out.insert(name.into(), v.map_or(Value::Null, Value::String));
    }
    let _ = conn.close().await;
    Value::Object(out)
}

#[tokio::main]
async fn main() {
    let n = env_usize("REPLICA_BENCH_N", 2000);
    let workers = env_usize("REPLICA_BENCH_WORKERS", 2);
    let m = env_usize("REPLICA_BENCH_CLAIMS", 3000);
    let tick_hz: f64 = command_output("getconf", &["CLK_TCK"])
        .and_then(|v| v.parse().ok())
        .unwrap_or(100.0);
    let date = command_output("date", &["-u", "+%Y-%m-%dT%H:%M:%SZ"]).unwrap_or_default();
    let nproc = command_output("nproc", &[])
        .and_then(|v| v.parse::<usize>().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(0, |n| n.get()));
    let load_start = loadavg();
    let dir = tempfile::tempdir().unwrap();
    let sqlite_url = |name: &str| format!("sqlite://{}", dir.path().join(name).display());

    let postgres = match std::env::var(test_pg::TEST_PG_VAR) {
        Ok(base) => postgres_settings(&base).await,
        Err(_) => Value::Null,
    };
    eprintln!(
        "replica_throughput  {date}  nproc {nproc}  load average {load_start}  tokio threads {}",
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    if postgres.is_object() {
        eprintln!(
            "PostgreSQL {}  synchronous_commit {}  fsync {}  wal_sync_method {}",
            postgres["server_version"].as_str().unwrap_or("?"),
            postgres["synchronous_commit"].as_str().unwrap_or("?"),
            postgres["fsync"].as_str().unwrap_or("?"),
            postgres["wal_sync_method"].as_str().unwrap_or("?"),
        );
    }

    // 1. Job throughput.
    let mut rows = vec![
        throughput(
            "sqlite, 1 server",
            &sqlite_url("jobs.db"),
            1,
            workers,
            n,
            tick_hz,
        )
        .await,
    ];
    if let Some(url) = test_pg::fresh_database("replica_bench_1").await {
        rows.push(throughput("postgres, 1 replica", &url, 1, workers, n, tick_hz).await);
    }
    if let Some(url) = test_pg::fresh_database("replica_bench_3").await {
        rows.push(throughput("postgres, 3 replicas", &url, 3, workers, n, tick_hz).await);
    }
    // A control: as many workers as the three replicas have, in one process.
    if let Some(url) = test_pg::fresh_database("replica_bench_1x3w").await {
        let setup = format!("postgres, 1 x {} wkrs", 3 * workers);
        rows.push(throughput(&setup, &url, 1, 3 * workers, n, tick_hz).await);
    }

    // 2. Claim latency.
    let mut claims = Vec::new();
    for claimers in [1, 6] {
        let url = sqlite_url(&format!("claims{claimers}.db"));
        claims.push(claim_latency("sqlite", &url, m, claimers).await);
        if let Some(url) = test_pg::fresh_database(&format!("replica_bench_claims{claimers}")).await
        {
            claims.push(claim_latency("postgres", &url, m, claimers).await);
        }
    }
    let load_end = loadavg();

    // The table.
    eprintln!(
        "\njob throughput: {n} direct fits (300 x 6 -> 5 paired rows, J = 3), {workers} workers \
         per server, all submitted through the first"
    );
    eprintln!(
        "{:<22} {:>7} {:>8} {:>8} {:>8} {:>8} {:>10} {:>7} {:>6} {:>7} {:>22} {:>6} {:>6}",
        "setup",
        "workers",
        "submit s",
        "total s",
        "jobs/s",
        "ms/job",
        "attempt ms",
        "gap ms",
        "busy",
        "iowait",
        "cpu s: servers",
        "pg",
        "bench"
    );
    for r in &rows {
        let cpu = &r["cpu"];
        let servers: Vec<String> = cpu["servers_cpu_s"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| format!("{:.2}", v.as_f64().unwrap()))
            .collect();
        eprintln!(
            "{:<22} {:>7} {:>8.3} {:>8.3} {:>8.1} {:>8.3} {:>10.2} {:>7.2} {:>5.0}% {:>6.0}% {:>22} {:>6.2} {:>6.2}",
            r["setup"].as_str().unwrap(),
            r["workers_total"].as_u64().unwrap(),
            r["submit_s"].as_f64().unwrap(),
            r["total_s"].as_f64().unwrap(),
            r["jobs_per_s"].as_f64().unwrap(),
            r["ms_per_job"].as_f64().unwrap(),
            r["mean_attempt_ms"].as_f64().unwrap(),
            r["mean_gap_between_attempts_ms"].as_f64().unwrap(),
            cpu["machine_busy_fraction"].as_f64().unwrap() * 100.0,
            cpu["machine_iowait_fraction"].as_f64().unwrap() * 100.0,
            servers.join(" "),
            cpu["postgres_cpu_s"].as_f64().unwrap(),
            cpu["bench_cpu_s"].as_f64().unwrap(),
        );
        if let Some(c) = r["postgres_commits_per_job"].as_f64() {
            eprintln!("    PostgreSQL transactions per job (read-only ones too): {c:.2}");
        }
        for p in r["per_replica"].as_array().unwrap() {
            eprintln!(
                "    replica {} ({}): {:>5} jobs, first claim at +{} ms, last end at +{} ms",
                p["replica"].as_u64().unwrap(),
                p["id"].as_str().unwrap(),
                p["jobs"].as_u64().unwrap(),
                p["first_claim_ms"].as_i64().unwrap_or(-1),
                p["last_end_ms"].as_i64().unwrap_or(-1),
            );
        }
    }
    eprintln!("\nclaim latency: {m} queued jobs, each claim followed at once by its finish_job");
    eprintln!(
        "{:<9} {:>8} {:>9} {:>9} {:>9} {:>9} {:>14} {:>14} {:>12}",
        "backend",
        "claimers",
        "claims/s",
        "p50 us",
        "p99 us",
        "max us",
        "finish p50 us",
        "finish p99 us",
        "empty, queued"
    );
    for c in &claims {
        eprintln!(
            "{:<9} {:>8} {:>9.1} {:>9.0} {:>9.0} {:>9.0} {:>14.0} {:>14.0} {:>12}",
            c["backend"].as_str().unwrap(),
            c["claimers"].as_u64().unwrap(),
            c["claims_per_s"].as_f64().unwrap(),
            c["claim_p50_us"].as_f64().unwrap(),
            c["claim_p99_us"].as_f64().unwrap(),
            c["claim_max_us"].as_f64().unwrap(),
            c["finish_p50_us"].as_f64().unwrap(),
            c["finish_p99_us"].as_f64().unwrap(),
            c["empty_claims_while_queued"].as_u64().unwrap(),
        );
    }
    eprintln!("\nload average: start {load_start}, end {load_end}");

    let report = json!({
        "date": date,
        "nproc": nproc,
        "loadavg_start": load_start,
        "loadavg_end": load_end,
        "postgres": postgres,
        "jobs": n,
        "workers_per_server": workers,
        "fit": "300 x 6 -> 5 paired rows, direct, J = 3",
        "throughput": rows,
        "claims": claims,
    });
    println!("{}", serde_json::to_string_pretty(&report).unwrap());
}
