//! Persistence with sqlx on SQLite: data sets (chunked), fitted alignments, trained
//! models and batch jobs. Opening a store runs the embedded migrations and turns on WAL and a busy timeout.
//!
//! Opening a store does not touch pending uploads: the server calls
//! [`Store::remove_pending_uploads`] once at start-up, when none of its uploads can be in
//! progress (a second handle, such as a test's, must not).
//!
//! Concurrency rules: single statements are atomic on their own; any transaction that
//! reads and then writes starts with `BEGIN IMMEDIATE`, so it takes the write lock up front
//! instead of failing with "database is locked" when it tries to upgrade a read snapshot.

mod alignments;
mod cursor;
mod datasets;
mod jobs;
mod models;
mod stats;

pub use alignments::AlignmentRecord;
pub use datasets::{ChunkRef, DatasetRecord, PendingUpload};
pub(crate) use jobs::now_ms;
pub use jobs::{
    ATTEMPTS_EXHAUSTED, CancelRequest, ClaimedJob, Heartbeat, JobOutcome, JobRecord, JobState,
    Lease, NewJob, Requeued,
};
pub use models::ModelRecord;

use crate::error::Error;
use crate::tenant::Tenant;
use sqlx::SqlitePool;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// How long a connection waits for another writer before giving up.
const BUSY_TIMEOUT: Duration = Duration::from_secs(60);
/// Pool size: SQLite has one writer at a time; readers run in parallel under WAL.
const MAX_CONNECTIONS: u32 = 8;

/// A handle to the database; cheap to clone.
#[derive(Clone, Debug)]
pub struct Store {
    pool: SqlitePool,
    /// Seals List page tokens (`cursor`).
    page_key: std::sync::Arc<cursor::PageKey>,
}

impl Store {
    /// Opens (creating if missing) the database at `url`, e.g. `sqlite://mantra.db`.
    pub async fn open(url: &str) -> Result<Store, Error> {
        let options = SqliteConnectOptions::from_str(url)
            .map_err(|e| {
                Error::invalid(
                    "db",
                    format!("bad database URL '{}': {e}", crate::server::redact_url(url)),
                )
            })?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(BUSY_TIMEOUT)
            .foreign_keys(true)
            .page_size(65_536);
        let pool = SqlitePoolOptions::new()
            .max_connections(MAX_CONNECTIONS)
            .acquire_timeout(BUSY_TIMEOUT)
            .connect_with(options)
            .await
            .map_err(|e| {
                Error::Internal(format!(
                    "cannot open database '{}': {e}",
                    crate::server::redact_url(url)
                ))
            })?;
        sqlx::migrate!("./migrations")
            .run(&pool)
            .await
            .map_err(|e| Error::Internal(format!("database migration failed: {e}")))?;
        let page_key = std::sync::Arc::new(page_key(&pool).await?);
        Ok(Store { pool, page_key })
    }

    /// The token for the page of `tenant`'s `list` after position `seq`.
    pub fn page_token(&self, tenant: &Tenant, list: &str, seq: i64) -> String {
        self.page_key.seal(tenant.as_str(), list, seq)
    }

    /// The position a page token of `tenant`'s `list` stands for (0 for none).
    pub fn parse_page_token(&self, tenant: &Tenant, list: &str, token: &str) -> Result<i64, Error> {
        self.page_key.open(tenant.as_str(), list, token)
    }

    /// Closes every connection (checkpointing the WAL).
    pub async fn close(&self) {
        self.pool.close().await;
    }
}

/// The database's page-token key, made by the first server to open it.
async fn page_key(pool: &SqlitePool) -> Result<cursor::PageKey, Error> {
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
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("a.db").display());
        let t = Tenant::open();
        let store = Store::open(&url).await.unwrap();
        let token = store.page_token(&t, "datasets", 17);
        store.close().await;
        let again = Store::open(&url).await.unwrap();
        assert_eq!(again.parse_page_token(&t, "datasets", &token).unwrap(), 17);
        let other_url = format!("sqlite://{}", dir.path().join("b.db").display());
        let other = Store::open(&other_url).await.unwrap();
        assert!(other.parse_page_token(&t, "datasets", &token).is_err());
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
