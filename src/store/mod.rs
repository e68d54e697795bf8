//! Persistence with sqlx on SQLite (the embedded default) or PostgreSQL (several replicas
//! sharing one database): data sets (chunked), fitted alignments, trained models, batch jobs,
//! Learn leases and the replicas themselves. The URL's scheme picks the backend; opening a
//! store runs that backend's embedded migrations (`migrations/sqlite`, `migrations/postgres`).
//!
//! One API over both: the store talks through sqlx's `Any` driver, the SQL is portable
//! (`$n` parameters, `UPDATE … RETURNING`, `ON CONFLICT`), and [`Backend`] says where the two
//! differ: how a write transaction starts, how a job is claimed, and who recovers what.
//!
//! Concurrency rules: single statements are atomic on their own. On SQLite a transaction
//! that reads and then writes starts with `BEGIN IMMEDIATE`, so it takes the write lock up
//! front instead of failing with "database is locked" when it upgrades a read snapshot. On
//! PostgreSQL (read committed) every state change is an `UPDATE … WHERE <expected state>`,
//! which re-checks its condition on the latest row version, and the few read-then-write
//! transactions take an advisory lock.
//!
//! A SQLite file belongs to one server: at start it takes back everything an earlier process
//! left (uploads in progress, running jobs, Learn leases). On PostgreSQL nothing is taken at
//! start; each thing is recovered when its own lease or its replica's heartbeat expires.

mod alignments;
#[cfg(test)]
mod backend_tests;
mod blob;
mod clock;
mod cursor;
mod datasets;
mod jobs;
mod leases;
mod models;
mod replicas;
mod stats;
#[doc(hidden)]
pub mod test_pg;
#[cfg(test)]
pub(crate) mod testing;
mod write_behind;

pub use alignments::AlignmentRecord;
pub use datasets::{ChunkRef, DatasetRecord, PendingUpload};
pub use jobs::now_ms;
pub use jobs::{
    ATTEMPTS_EXHAUSTED, CancelRequest, ClaimedJob, Heartbeat, JobOutcome, JobRecord, JobState,
    Lease, NewJob, Requeued,
};
pub use models::{ModelIndexEntry, ModelRecord};

use crate::error::Error;
use crate::tenant::Tenant;
use sqlx::any::{AnyConnectOptions, AnyPoolOptions};
use sqlx::postgres::PgConnectOptions;
use sqlx::sqlite::SqliteConnectOptions;
use sqlx::{Any, AnyPool, ConnectOptions, Executor, Transaction};
use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// How long a connection waits for another writer (SQLite) or for a free connection.
const BUSY_TIMEOUT: Duration = Duration::from_secs(60);
/// Pool size per server: SQLite has one writer at a time and readers run in parallel under
/// WAL; on PostgreSQL each replica holds at most this many of the server's connections.
const MAX_CONNECTIONS: u32 = 8;

/// Which database a store runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// `sqlite://FILE`: embedded, one server per file.
    Sqlite,
    /// `postgres://…` or `postgresql://…`: shared by any number of replicas.
    Postgres,
}

impl Backend {
    /// The backend a database URL names; INVALID_ARGUMENT `db` for any other scheme.
    pub fn of_url(url: &str) -> Result<Backend, Error> {
        let scheme = url.split(':').next().unwrap_or_default();
        match scheme.to_ascii_lowercase().as_str() {
            "sqlite" => Ok(Backend::Sqlite),
            "postgres" | "postgresql" => Ok(Backend::Postgres),
            _ => Err(Error::invalid(
                "db",
                format!(
                    "'{}' is neither a sqlite:// nor a postgres:// URL",
                    crate::server::redact_url(url)
                ),
            )),
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Backend::Sqlite => "sqlite",
            Backend::Postgres => "postgres",
        }
    }
}

/// A handle to the database; cheap to clone.
#[derive(Clone, Debug)]
pub struct Store {
    pool: AnyPool,
    backend: Backend,
    /// Seals List page tokens (`cursor`).
    page_key: std::sync::Arc<cursor::PageKey>,
    /// Names this handle's server in leases, uploads and the `replicas` table.
    replica: std::sync::Arc<str>,
    /// The database's clock, which every lease is measured in.
    clock: std::sync::Arc<clock::DbClock>,
    /// Chunk reads by SQLite's blob I/O (a SQLite file); `None` reads them through sqlx.
    blobs: Option<std::sync::Arc<blob::BlobReaders>>,
    /// Early write-back of appended chunks (a SQLite file; `write_behind`).
    write_behind: Option<std::sync::Arc<write_behind::WriteBehind>>,
}

impl Store {
    /// Opens the database at `url` (`sqlite://mantra.db`, created if missing, or
    /// `postgres://user:password@host/db`) and runs its migrations.
    pub async fn open(url: &str) -> Result<Store, Error> {
        let backend = Backend::of_url(url)?;
        sqlx::any::install_default_drivers();
        let bad_url = |e: sqlx::Error| {
            Error::invalid(
                "db",
                format!("bad database URL '{}': {e}", crate::server::redact_url(url)),
            )
        };
        let cannot_open = |e: sqlx::Error| {
            Error::Internal(format!(
                "cannot open database '{}': {e}",
                crate::server::redact_url(url)
            ))
        };
        let pool = match backend {
            Backend::Sqlite => {
                let options = SqliteConnectOptions::from_str(url)
                    .map_err(bad_url)?
                    .create_if_missing(true);
                // Through the `Any` driver the options travel as a URL. An in-memory database
                // keeps its own (the rebuilt one would not parse) and lives in one connection
                // that is never closed, since each connection would have its own.
                let in_memory = url.contains(":memory:");
                let any = if in_memory {
                    AnyConnectOptions::from_str(url)
                } else {
                    AnyConnectOptions::from_url(&options.to_url_lossy())
                }
                .map_err(bad_url)?;
                let pool = AnyPoolOptions::new();
                let pool = if in_memory {
                    pool.max_connections(1)
                        .min_connections(1)
                        .idle_timeout(None)
                        .max_lifetime(None)
                } else {
                    pool.max_connections(MAX_CONNECTIONS)
                };
                pool.acquire_timeout(BUSY_TIMEOUT)
                    .after_connect(|conn, _| {
                        Box::pin(async move {
                            // page_size first: it applies only before the file's first write,
                            // which switching to WAL is.
                            for pragma in SQLITE_PRAGMAS {
                                conn.execute(*pragma).await?;
                            }
                            Ok(())
                        })
                    })
                    .connect_with(any)
                    .await
                    .map_err(cannot_open)?
            }
            Backend::Postgres => {
                let options = PgConnectOptions::from_str(url).map_err(bad_url)?;
                wait_for_postgres(&options, url)
                    .await
                    .map_err(cannot_open)?;
                let any = AnyConnectOptions::from_str(url).map_err(bad_url)?;
                AnyPoolOptions::new()
                    .max_connections(MAX_CONNECTIONS)
                    .acquire_timeout(BUSY_TIMEOUT)
                    .connect_with(any)
                    .await
                    .map_err(cannot_open)?
            }
        };
        let migrator = match backend {
            Backend::Sqlite => sqlx::migrate!("./migrations/sqlite"),
            Backend::Postgres => sqlx::migrate!("./migrations/postgres"),
        };
        migrator
            .run(&pool)
            .await
            .map_err(|e| Error::Internal(format!("database migration failed: {e}")))?;
        let page_key = std::sync::Arc::new(page_key(&pool).await?);
        let replica = format!("srv_{:016x}", rand::random::<u64>()).into();
        let clock = std::sync::Arc::new(clock::DbClock::read(&pool, backend).await?);
        let blobs = blob_readers(backend, url);
        let write_behind = sqlite_file(backend, url).and_then(|path| {
            write_behind::WriteBehind::start(&path)
                .map_err(|e| tracing::warn!(error = %e, "no early write-back of uploads"))
                .ok()
                .map(std::sync::Arc::new)
        });
        Ok(Store {
            pool,
            backend,
            page_key,
            replica,
            clock,
            blobs,
            write_behind,
        })
    }

    /// The database's time now, in Unix milliseconds: what leases and heartbeats are
    /// written and compared in, so replicas whose clocks disagree still agree on expiry.
    pub fn now_ms(&self) -> i64 {
        self.clock.now_ms()
    }

    /// Reads the database's clock again (the replica heartbeat does, every 2 s).
    pub async fn sync_clock(&self) -> Result<(), Error> {
        self.clock.sync(&self.pool, self.backend).await
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// This server's name in leases, uploads and the `replicas` table (`srv_<hex>`, new for
    /// every opened store).
    pub fn replica_id(&self) -> &str {
        &self.replica
    }

    /// Starts a transaction that will write after reading: on SQLite it takes the write
    /// lock at once (`BEGIN IMMEDIATE`); on PostgreSQL it is a plain `BEGIN`.
    async fn begin_write(&self) -> Result<Transaction<'static, Any>, Error> {
        match self.backend {
            Backend::Sqlite => self.pool.begin_with("BEGIN IMMEDIATE").await,
            Backend::Postgres => self.pool.begin().await,
        }
        .map_err(db_error("begin a write transaction"))
    }

    /// The token for the page of `tenant`'s `list` after position `seq`.
    pub fn page_token(&self, tenant: &Tenant, list: &str, seq: i64) -> String {
        self.page_key.seal(tenant.as_str(), list, seq)
    }

    /// The position a page token of `tenant`'s `list` stands for (0 for none).
    pub fn parse_page_token(&self, tenant: &Tenant, list: &str, token: &str) -> Result<i64, Error> {
        self.page_key.open(tenant.as_str(), list, token)
    }

    /// Closes every connection (on SQLite, checkpointing the WAL).
    pub async fn close(&self) {
        if let Some(blobs) = &self.blobs {
            blobs.close_idle();
        }
        self.pool.close().await;
    }

    /// Whether chunks are read with SQLite's blob I/O rather than through sqlx.
    #[cfg(test)]
    pub(crate) fn reads_chunks_as_blobs(&self) -> bool {
        self.blobs.is_some()
    }
}

/// Blob readers for a SQLite file at `url`; `None` (chunks then go through sqlx) for
/// PostgreSQL, an in-memory database, or a file they cannot open, which is logged.
fn blob_readers(backend: Backend, url: &str) -> Option<std::sync::Arc<blob::BlobReaders>> {
    let path = sqlite_file(backend, url)?;
    match blob::BlobReaders::open(&path, MAX_CONNECTIONS as usize) {
        Ok(readers) => Some(std::sync::Arc::new(readers)),
        Err(e) => {
            tracing::warn!(
                db = %crate::server::redact_url(url),
                error = ?e,
                "chunk reads go through sqlx: the file cannot be opened for blob reads"
            );
            None
        }
    }
}

/// The database file of a SQLite `url`; `None` for PostgreSQL and in-memory databases.
pub(crate) fn sqlite_file(backend: Backend, url: &str) -> Option<std::path::PathBuf> {
    if backend != Backend::Sqlite || url.contains(":memory:") || url.contains("mode=memory") {
        return None;
    }
    let options = SqliteConnectOptions::from_str(url).ok()?;
    Some(options.get_filename().to_path_buf())
}

/// How long a replica starting beside its database waits for it to accept connections.
const POSTGRES_PATIENCE: Duration = Duration::from_secs(30);

/// Connects once, retrying while the server cannot be reached (it may be starting) for up
/// to [`POSTGRES_PATIENCE`], with a warning each time; an answer from the server, such as a
/// refused password or a missing database, ends the wait at once with that error.
async fn wait_for_postgres(options: &PgConnectOptions, url: &str) -> Result<(), sqlx::Error> {
    use sqlx::Connection;
    let deadline = std::time::Instant::now() + POSTGRES_PATIENCE;
    loop {
        match sqlx::PgConnection::connect_with(options).await {
            Ok(conn) => {
                let _ = conn.close().await;
                return Ok(());
            }
            Err(e @ (sqlx::Error::Io(_) | sqlx::Error::PoolTimedOut))
                if std::time::Instant::now() < deadline =>
            {
                tracing::warn!(
                    db = %crate::server::redact_url(url),
                    error = %e,
                    "waiting for the database to accept connections"
                );
                tokio::time::sleep(Duration::from_secs(2)).await;
            }
            Err(e) => return Err(e),
        }
    }
}

/// Set on every SQLite connection. WAL lets readers run beside the writer; `synchronous =
/// NORMAL` under WAL keeps every commit durable against a crash of the process (not of the
/// machine's power) at a fraction of FULL's cost. Publishing an upload is the one commit
/// that syncs ([`Store::publish_upload`]), so an acknowledged data set survives either.
const SQLITE_PRAGMAS: &[&str] = &[
    "PRAGMA page_size = 65536",
    "PRAGMA journal_mode = WAL",
    "PRAGMA synchronous = NORMAL",
    "PRAGMA busy_timeout = 60000",
    "PRAGMA foreign_keys = ON",
];

/// The database's page-token key, made by the first server to open it.
async fn page_key(pool: &AnyPool) -> Result<cursor::PageKey, Error> {
    let candidate: [u8; 32] = rand::random();
    sqlx::query(
        "INSERT INTO settings (name, value) VALUES ('page_token_key', $1) \
         ON CONFLICT (name) DO NOTHING",
    )
    .bind(&candidate[..])
    .execute(pool)
    .await
    .map_err(db_error("store the page-token key"))?;
    let stored: Vec<u8> =
        sqlx::query_scalar("SELECT value FROM settings WHERE name = 'page_token_key'")
            .fetch_one(pool)
            .await
            .map_err(db_error("read the page-token key"))?;
    let bytes: [u8; 32] = stored
        .try_into()
        .map_err(|_| Error::Internal("the stored page-token key is not 32 bytes".into()))?;
    Ok(cursor::PageKey::new(bytes))
}

/// Infrastructure failures are internal: client input never causes them.
fn db_error(context: &str) -> impl FnOnce(sqlx::Error) -> Error + '_ {
    move |e| Error::Internal(format!("{context}: {e}"))
}

/// The current UTC time as RFC 3339 with milliseconds, e.g. `2026-12-14T15:04:05.123Z`.
pub(crate) fn now_rfc3339() -> String {
    let now = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or(Duration::ZERO);
    format_rfc3339(now.as_secs() as i64, now.subsec_millis())
}

fn format_rfc3339(unix_secs: i64, millis: u32) -> String {
    let days = unix_secs.div_euclid(86_400);
    let secs = unix_secs.rem_euclid(86_400);
    // Civil-from-days (Howard Hinnant's algorithm), proleptic Gregorian calendar.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{millis:03}Z",
        secs / 3600,
        secs / 60 % 60,
        secs % 60
    )
}

#[cfg(test)]
mod tests {
    use super::Store;
    use crate::tenant::Tenant;

    /// The key is made once and kept in the database: a token outlives a restart (and works
    /// on every server of the database); another database's token does not work.
    #[tokio::test]
    async fn page_tokens_survive_a_reopen_and_belong_to_their_database() {
        let t = Tenant::open();
        for backend in super::testing::stores().await {
            let token = backend.store.page_token(&t, "datasets", 17);
            backend.store.close().await;
            let again = Store::open(&backend.url).await.unwrap();
            assert_eq!(again.parse_page_token(&t, "datasets", &token).unwrap(), 17);
            let other = super::testing::sqlite().await;
            assert!(
                other
                    .store
                    .parse_page_token(&t, "datasets", &token)
                    .is_err()
            );
        }
    }

    #[test]
    fn the_url_scheme_picks_the_backend() {
        use super::Backend;
        assert_eq!(Backend::of_url("sqlite://m.db").unwrap(), Backend::Sqlite);
        assert_eq!(Backend::of_url("sqlite::memory:").unwrap(), Backend::Sqlite);
        assert_eq!(
            Backend::of_url("postgres://u:p@h/db").unwrap(),
            Backend::Postgres
        );
        assert_eq!(
            Backend::of_url("PostgreSQL://h/db").unwrap(),
            Backend::Postgres
        );
        let err = Backend::of_url("mysql://u:secret@h/db")
            .unwrap_err()
            .to_string();
        assert!(err.contains("db") && !err.contains("secret"), "{err}");
        assert!(Backend::of_url("mantra.db").is_err());
    }

    /// A SQLite path keeps naming the same file after its trip through the `Any` driver's
    /// URL, and the file is created; an in-memory database opens too.
    #[tokio::test]
    async fn a_sqlite_file_is_created_where_the_url_says() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}/nested.db", dir.path().display());
        Store::open(&url).await.unwrap().close().await;
        assert!(dir.path().join("nested.db").exists());
        let memory = Store::open("sqlite::memory:").await.unwrap();
        assert_eq!(memory.count_all_chunks().await.unwrap(), 0);
    }

    #[test]
    fn timestamps_are_formatted_as_rfc3339_utc() {
        assert_eq!(super::format_rfc3339(0, 0), "1970-01-01T00:00:00.000Z");
        assert_eq!(
            super::format_rfc3339(1_797_260_645, 7),
            "2026-12-14T15:04:05.007Z"
        );
        assert_eq!(
            super::format_rfc3339(951_782_400, 0),
            "2000-02-29T00:00:00.000Z"
        );
    }
}
