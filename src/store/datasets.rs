//! Data sets: metadata rows plus chunks of whole rows. An upload is written as a 'pending'
//! data set, chunk by chunk, and published by one `BEGIN IMMEDIATE` transaction that checks
//! the chunks and flips the state (`BEGIN IMMEDIATE` on SQLite); until then no query can see it, and a failed, cancelled
//! or crashed upload is deleted (at once, or at the next start).

use super::{Backend, Store, db_error, now_rfc3339};
use crate::dataset::{ColumnSpec, DatasetHeader};
use crate::error::{Error, Result};
use crate::ids::DatasetId;
use crate::tenant::Tenant;
use sqlx::Connection;
use sqlx::Row;
use sqlx::any::AnyRow;

/// Metadata of a stored data set.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetRecord {
    pub id: DatasetId,
    pub name: String,
    pub robot: String,
    pub sample_rate_hz: f64,
    pub rows: u64,
    pub columns: Vec<ColumnSpec>,
    pub sha256: String,
    pub created_at: String,
}

impl DatasetRecord {
    pub fn cols(&self) -> usize {
        self.columns.len()
    }

    pub fn byte_size(&self) -> u64 {
        self.rows * self.cols() as u64 * 8
    }
}

/// An upload in progress: invisible until [`Store::publish_upload`].
#[derive(Debug, Clone)]
pub struct PendingUpload {
    pub id: DatasetId,
    pub header: DatasetHeader,
    pub created_at: String,
}

/// A stored chunk's place in the matrix.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkRef {
    pub chunk: i64,
    pub row_start: u64,
    pub rows: u64,
}

/// A query over published data sets, as a `&'static str` (sqlx accepts only static SQL).
macro_rules! select_ready {
    ($tail:literal) => {
        concat!(
            "SELECT seq, id, name, robot, sample_rate_hz, rows, columns_json, sha256, created_at ",
            "FROM datasets WHERE state = 'ready' ",
            $tail
        )
    };
}

fn record_from_row(row: &AnyRow) -> Result<DatasetRecord> {
    let columns_json: String = row.try_get("columns_json").map_err(db_error("columns"))?;
    let columns: Vec<ColumnSpec> = serde_json::from_str(&columns_json)
        .map_err(|e| Error::Internal(format!("corrupt column metadata: {e}")))?;
    let id: String = row.try_get("id").map_err(db_error("id"))?;
    Ok(DatasetRecord {
        id: DatasetId::parse(&id, "id").map_err(|e| Error::Internal(e.to_string()))?,
        name: row.try_get("name").map_err(db_error("name"))?,
        robot: row.try_get("robot").map_err(db_error("robot"))?,
        sample_rate_hz: row.try_get("sample_rate_hz").map_err(db_error("rate"))?,
        rows: row.try_get::<i64, _>("rows").map_err(db_error("rows"))? as u64,
        columns,
        sha256: row.try_get("sha256").map_err(db_error("sha256"))?,
        created_at: row.try_get("created_at").map_err(db_error("created_at"))?,
    })
}

impl Store {
    /// Registers a new, invisible data set of `tenant`, owned by this store's replica (if
    /// that replica's heartbeat stops, another one deletes the upload).
    pub async fn begin_upload(
        &self,
        tenant: &Tenant,
        header: DatasetHeader,
    ) -> Result<PendingUpload> {
        let id = DatasetId::generate();
        let created_at = now_rfc3339();
        let columns_json = serde_json::to_string(&header.columns)
            .map_err(|e| Error::Internal(format!("cannot encode columns: {e}")))?;
        sqlx::query(
            "INSERT INTO datasets (id, tenant, state, name, robot, sample_rate_hz, rows, cols, columns_json, byte_size, sha256, created_at, owner) \
             VALUES ($1, $2, 'pending', $3, $4, $5, 0, $6, $7, 0, '', $8, $9)",
        )
        .bind(id.as_str())
        .bind(tenant.as_str())
        .bind(&header.name)
        .bind(&header.robot)
        .bind(header.sample_rate_hz)
        .bind(header.columns.len() as i64)
        .bind(columns_json)
        .bind(&created_at)
        .bind(self.replica_id())
        .execute(&self.pool)
        .await
        .map_err(db_error("begin upload"))?;
        Ok(PendingUpload {
            id,
            header,
            created_at,
        })
    }

    /// Stores one chunk of whole rows of a pending upload.
    pub async fn append_chunk(
        &self,
        id: &DatasetId,
        chunk: i64,
        row_start: u64,
        rows: u64,
        bytes: &[u8],
    ) -> Result<()> {
        sqlx::query(
            "INSERT INTO dataset_chunks (dataset_id, chunk, row_start, row_count, data) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(id.as_str())
        .bind(chunk)
        .bind(row_start as i64)
        .bind(rows as i64)
        .bind(bytes)
        .execute(&self.pool)
        .await
        .map_err(db_error("store chunk"))?;
        if let Some(syncer) = &self.write_behind {
            syncer.wrote(bytes.len());
        }
        Ok(())
    }

    /// Publishes a pending upload after checking that its chunks hold exactly `rows` rows.
    ///
    /// The publish is durable before it returns, and with it every chunk of the upload: on
    /// PostgreSQL every commit is; on SQLite (`synchronous = NORMAL`, so an ordinary commit
    /// survives a crash of the process but not of the machine) this one commit runs with
    /// `synchronous = FULL`, which syncs the write-ahead log, and the chunks were appended to
    /// that same log (or already checkpointed into the synced database file) before it. One
    /// sync per upload on the request's path, not one per chunk (a SQLite file's log is also
    /// synced in the background as chunks arrive, `write_behind`, so that one finds little
    /// left to write).
    pub async fn publish_upload(
        &self,
        upload: &PendingUpload,
        rows: u64,
        sha256: &str,
    ) -> Result<DatasetRecord> {
        match self.backend {
            Backend::Postgres => {
                let mut tx = self.begin_write().await?;
                mark_published(&mut tx, upload, rows, sha256).await?;
                tx.commit().await.map_err(db_error("commit publish"))?;
            }
            Backend::Sqlite => {
                let mut conn = FullSyncConnection(Some(
                    self.pool
                        .acquire()
                        .await
                        .map_err(db_error("begin a write transaction"))?,
                ));
                let c = conn.get();
                sqlx::query("PRAGMA synchronous = FULL")
                    .execute(&mut **c)
                    .await
                    .map_err(db_error("publish"))?;
                let mut tx = (**c)
                    .begin_with("BEGIN IMMEDIATE")
                    .await
                    .map_err(db_error("begin a write transaction"))?;
                mark_published(&mut tx, upload, rows, sha256).await?;
                tx.commit().await.map_err(db_error("commit publish"))?;
                conn.restore().await;
            }
        }
        Ok(DatasetRecord {
            id: upload.id.clone(),
            name: upload.header.name.clone(),
            robot: upload.header.robot.clone(),
            sample_rate_hz: upload.header.sample_rate_hz,
            rows,
            columns: upload.header.columns.clone(),
            sha256: sha256.to_owned(),
            created_at: upload.created_at.clone(),
        })
    }

    /// Deletes a pending upload and its chunks.
    pub async fn abort_upload(&self, id: &DatasetId) -> Result<()> {
        sqlx::query("DELETE FROM datasets WHERE id = $1 AND state = 'pending'")
            .bind(id.as_str())
            .execute(&self.pool)
            .await
            .map_err(db_error("abort upload"))?;
        Ok(())
    }

    /// Deletes every pending upload (and its chunks): for a server starting on its own
    /// SQLite file, when none can be in progress. Returns how many were removed.
    pub async fn remove_pending_uploads(&self) -> Result<u64> {
        let done = sqlx::query("DELETE FROM datasets WHERE state = 'pending'")
            .execute(&self.pool)
            .await
            .map_err(db_error("remove pending uploads"))?;
        Ok(done.rows_affected())
    }

    /// Metadata of a published data set of `tenant` (another tenant's is not found).
    pub async fn dataset(&self, tenant: &Tenant, id: &DatasetId) -> Result<DatasetRecord> {
        let row = sqlx::query(select_ready!("AND id = $1 AND tenant = $2"))
            .bind(id.as_str())
            .bind(tenant.as_str())
            .fetch_optional(&self.pool)
            .await
            .map_err(db_error("get data set"))?
            .ok_or_else(|| Error::not_found("data set", id.as_str()))?;
        record_from_row(&row)
    }

    /// A page of `tenant`'s published data sets, oldest first, after the position `after`
    /// (0 = start). Returns the records and the position of the last one if more may follow.
    pub async fn list_datasets(
        &self,
        tenant: &Tenant,
        after: i64,
        limit: u32,
    ) -> Result<(Vec<DatasetRecord>, Option<i64>)> {
        let rows = sqlx::query(select_ready!(
            "AND tenant = $1 AND seq > $2 ORDER BY seq LIMIT $3"
        ))
        .bind(tenant.as_str())
        .bind(after)
        .bind(i64::from(limit) + 1)
        .fetch_all(&self.pool)
        .await
        .map_err(db_error("list data sets"))?;
        let more = rows.len() > limit as usize;
        let mut records = Vec::with_capacity(rows.len().min(limit as usize));
        let mut last = after;
        for row in rows.iter().take(limit as usize) {
            last = row.try_get("seq").map_err(db_error("seq"))?;
            records.push(record_from_row(row)?);
        }
        Ok((records, more.then_some(last)))
    }

    /// Where each chunk of a data set sits, in row order. By id alone: call it only for a
    /// data set the caller's tenant was checked to own ([`Store::dataset`]).
    pub async fn dataset_chunks(&self, id: &DatasetId) -> Result<Vec<ChunkRef>> {
        let rows = sqlx::query(
            "SELECT chunk, row_start, row_count FROM dataset_chunks WHERE dataset_id = $1 ORDER BY chunk",
        )
        .bind(id.as_str())
        .fetch_all(&self.pool)
        .await
        .map_err(db_error("list chunks"))?;
        rows.iter()
            .map(|r| {
                Ok(ChunkRef {
                    chunk: r.try_get("chunk").map_err(db_error("chunk"))?,
                    row_start: r
                        .try_get::<i64, _>("row_start")
                        .map_err(db_error("row_start"))? as u64,
                    rows: r
                        .try_get::<i64, _>("row_count")
                        .map_err(db_error("row_count"))? as u64,
                })
            })
            .collect()
    }

    /// The bytes of one chunk; `Aborted` if the data set was deleted meanwhile.
    ///
    /// From a SQLite file the chunk is read with SQLite's blob I/O on the blocking pool
    /// (`blob.rs`: two fewer copies of every byte than a query through sqlx).
    pub async fn chunk_bytes(&self, id: &DatasetId, chunk: i64) -> Result<Vec<u8>> {
        let bytes = match &self.blobs {
            Some(blobs) => blobs.read(id.as_str(), chunk).await?,
            None => self.chunk_by_query(id, chunk).await?,
        };
        bytes.ok_or_else(|| Error::Aborted(format!("data set {id} was deleted during the read")))
    }

    /// [`Store::chunk_bytes`] through sqlx (`None`: no such chunk): PostgreSQL, an
    /// in-memory SQLite, and the reference the blob reads are tested against.
    ///
    /// The blob is moved out of the row rather than decoded: sqlx's `Any` row holds it as an
    /// `Arc<Vec<u8>>`, and decoding a `Vec<u8>` would copy all 4 MiB once more.
    pub(super) async fn chunk_by_query(
        &self,
        id: &DatasetId,
        chunk: i64,
    ) -> Result<Option<Vec<u8>>> {
        let row =
            sqlx::query("SELECT data FROM dataset_chunks WHERE dataset_id = $1 AND chunk = $2")
                .bind(id.as_str())
                .bind(chunk)
                .fetch_optional(&self.pool)
                .await
                .map_err(db_error("read chunk"))?;
        row.map(take_blob)
            .transpose()
            .map_err(db_error("read chunk"))
    }

    /// Deletes a published data set of `tenant` and its chunks.
    pub async fn delete_dataset(&self, tenant: &Tenant, id: &DatasetId) -> Result<()> {
        let done =
            sqlx::query("DELETE FROM datasets WHERE id = $1 AND tenant = $2 AND state = 'ready'")
                .bind(id.as_str())
                .bind(tenant.as_str())
                .execute(&self.pool)
                .await
                .map_err(db_error("delete data set"))?;
        if done.rows_affected() == 0 {
            return Err(Error::not_found("data set", id.as_str()));
        }
        Ok(())
    }

    /// Counts stored chunks of any state; for tests that check nothing was left behind.
    pub async fn count_all_chunks(&self) -> Result<i64> {
        sqlx::query_scalar("SELECT COUNT(*) FROM dataset_chunks")
            .fetch_one(&self.pool)
            .await
            .map_err(db_error("count chunks"))
    }
}

/// The first column of `row`, a blob, moved out of the row. The `Any` driver keeps a blob as
/// an `Arc<Vec<u8>>` in the row's public (if hidden) `values`; the row owns the only
/// reference, so unwrapping it moves the bytes. A shared `Arc` (not expected) is cloned.
fn take_blob(mut row: AnyRow) -> std::result::Result<Vec<u8>, sqlx::Error> {
    use sqlx_core::any::AnyValueKind;
    if row.values.is_empty() {
        return Err(sqlx::Error::ColumnIndexOutOfBounds { index: 0, len: 0 });
    }
    match row.values.swap_remove(0).kind {
        AnyValueKind::Blob(blob) => Ok(std::sync::Arc::unwrap_or_clone(blob)),
        other => Err(sqlx::Error::ColumnDecode {
            index: "0".into(),
            source: format!("expected a blob, got {other:?}").into(),
        }),
    }
}

/// A pooled SQLite connection set to `synchronous = FULL` for one commit. Every way out
/// sets NORMAL again before the pool gets it back: [`FullSyncConnection::restore`] on
/// success; on an error, or when the request is cancelled mid-publish, the drop hands the
/// connection to a task that does it (after the rolled-back transaction). Closing it instead
/// would lose a `sqlite::memory:` database, whose one connection is the database.
struct FullSyncConnection(Option<sqlx::pool::PoolConnection<sqlx::Any>>);

impl FullSyncConnection {
    fn get(&mut self) -> &mut sqlx::pool::PoolConnection<sqlx::Any> {
        self.0.as_mut().expect("held until restored or dropped")
    }

    async fn restore(mut self) {
        if let Some(conn) = self.0.take() {
            set_normal_sync(conn).await;
        }
    }
}

impl Drop for FullSyncConnection {
    fn drop(&mut self) {
        let Some(conn) = self.0.take() else {
            return;
        };
        match tokio::runtime::Handle::try_current() {
            Ok(runtime) => {
                runtime.spawn(set_normal_sync(conn));
            }
            // No runtime to finish on: the connection goes back syncing every commit, which
            // costs speed only.
            Err(_) => {
                tracing::warn!("a SQLite connection went back to the pool at synchronous = FULL")
            }
        }
    }
}

/// `PRAGMA synchronous = NORMAL` on `conn`, which then goes back to the pool. A failure
/// leaves it at FULL: slower commits, never weaker ones.
async fn set_normal_sync(mut conn: sqlx::pool::PoolConnection<sqlx::Any>) {
    if let Err(e) = sqlx::query("PRAGMA synchronous = NORMAL")
        .execute(&mut *conn)
        .await
    {
        tracing::warn!(error = %e, "could not set a SQLite connection back to synchronous = NORMAL");
    }
}

/// Marks a pending upload ready inside `tx`, after checking that its chunks hold exactly
/// `rows` rows.
async fn mark_published(
    tx: &mut sqlx::Transaction<'_, sqlx::Any>,
    upload: &PendingUpload,
    rows: u64,
    sha256: &str,
) -> Result<()> {
    let stored: i64 = sqlx::query_scalar(
            "SELECT CAST(COALESCE(SUM(row_count), 0) AS BIGINT) FROM dataset_chunks WHERE dataset_id = $1",
        )
        .bind(upload.id.as_str())
        .fetch_one(&mut **tx)
        .await
        .map_err(db_error("count chunks"))?;
    if stored as u64 != rows {
        return Err(Error::Internal(format!(
            "upload {}: {stored} rows stored but {rows} received",
            upload.id
        )));
    }
    let byte_size = rows * upload.header.columns.len() as u64 * 8;
    let updated = sqlx::query(
            "UPDATE datasets SET state = 'ready', rows = $1, byte_size = $2, sha256 = $3 WHERE id = $4 AND state = 'pending'",
        )
        .bind(rows as i64)
        .bind(byte_size as i64)
        .bind(sha256)
        .bind(upload.id.as_str())
        .execute(&mut **tx)
        .await
        .map_err(db_error("publish"))?;
    if updated.rows_affected() != 1 {
        return Err(Error::Internal(format!(
            "upload {} vanished before it was published",
            upload.id
        )));
    }
    Ok(())
}
