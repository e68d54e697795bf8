//! Writing an uploaded data set: the bytes are re-cut into whole-row blocks, every value is
//! checked, the SHA-256 is accumulated, and each block is stored as a chunk of a pending
//! data set, which is published only when the stream ends cleanly. Dropping an unfinished
//! [`UploadWriter`] (a failed or cancelled stream) deletes what was stored.
//!
//! Storing runs on its own task behind a short queue, so checking and hashing one block
//! overlaps with writing the previous one to SQLite.

use crate::codec::{RowAssembler, RowBlock, first_non_finite};
use crate::dataset::DatasetHeader;
use crate::error::{Error, Result};
use crate::store::{DatasetRecord, PendingUpload, Store};
use crate::tenant::Tenant;
use bytes::Bytes;
use sha2::{Digest, Sha256};
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

/// Target size of one stored chunk (whole rows; at least one row).
pub const STORE_CHUNK_BYTES: usize = 4 << 20;

/// Blocks checked but not yet stored.
const STORE_QUEUE: usize = 2;

/// An upload in progress.
pub struct UploadWriter {
    store: Store,
    pending: Option<PendingUpload>,
    assembler: RowAssembler,
    hasher: Sha256,
    max_bytes: u64,
    /// Feeds the storing task; `None` once closed.
    blocks: Option<mpsc::Sender<RowBlock>>,
    storing: Option<JoinHandle<Result<()>>>,
}

/// Stores blocks in order as chunks 0, 1, 2, … of data set `id`.
async fn store_blocks(
    store: Store,
    id: crate::ids::DatasetId,
    mut blocks: mpsc::Receiver<RowBlock>,
) -> Result<()> {
    let mut chunk = 0;
    while let Some(block) = blocks.recv().await {
        store
            .append_chunk(&id, chunk, block.row_start, block.rows, &block.bytes)
            .await?;
        chunk += 1;
    }
    Ok(())
}

impl UploadWriter {
    /// Registers a pending data set for `header`.
    pub async fn begin(
        store: Store,
        tenant: &Tenant,
        header: DatasetHeader,
        max_bytes: u64,
    ) -> Result<Self> {
        let cols = header.columns.len();
        let pending = store.begin_upload(tenant, header).await?;
        let (tx, rx) = mpsc::channel(STORE_QUEUE);
        let storing = tokio::spawn(store_blocks(store.clone(), pending.id.clone(), rx));
        Ok(UploadWriter {
            store,
            pending: Some(pending),
            assembler: RowAssembler::new(cols, STORE_CHUNK_BYTES),
            hasher: Sha256::new(),
            max_bytes,
            blocks: Some(tx),
            storing: Some(storing),
        })
    }

    /// Adds the next bytes of the row-major matrix. A message that holds a whole block is
    /// stored as a slice of it, without a copy.
    pub async fn write(&mut self, bytes: Bytes) -> Result<()> {
        let total = self.assembler.total_bytes() + bytes.len() as u64;
        if total > self.max_bytes {
            return Err(Error::ResourceExhausted(format!(
                "data: the data set exceeds the server's limit of {} bytes",
                self.max_bytes
            )));
        }
        for block in self.assembler.push(bytes) {
            self.store_block(block).await?;
        }
        Ok(())
    }

    /// Ends the stream and publishes the data set.
    pub async fn finish(mut self) -> Result<DatasetRecord> {
        let assembler = std::mem::replace(&mut self.assembler, RowAssembler::new(1, 8));
        let (last, rows) = assembler.finish()?;
        if let Some(block) = last {
            self.store_block(block).await?;
        }
        if rows == 0 {
            return Err(Error::invalid("data", "zero rows; send at least one row"));
        }
        self.blocks = None;
        self.wait_for_storing().await?;
        let sha256 = hex(&std::mem::take(&mut self.hasher).finalize());
        let pending = self.pending.as_ref().expect("pending until finished");
        let record = self.store.publish_upload(pending, rows, &sha256).await?;
        self.pending = None;
        Ok(record)
    }

    async fn store_block(&mut self, block: RowBlock) -> Result<()> {
        let pending = self.pending.as_ref().expect("pending until finished");
        let columns = &pending.header.columns;
        if let Some((row, col, value)) =
            first_non_finite(&block.bytes, columns.len(), block.row_start)
        {
            return Err(Error::invalid(
                "data",
                format!(
                    "row {row}, column {col} ('{}') is {value}; only finite values are allowed",
                    columns[col].name
                ),
            ));
        }
        self.hasher.update(&block.bytes);
        let sent = match &self.blocks {
            Some(tx) => tx.send(block).await.is_ok(),
            None => false,
        };
        if !sent {
            // The storing task stopped early: report why.
            self.blocks = None;
            self.wait_for_storing().await?;
            return Err(Error::Internal("the storing task ended early".into()));
        }
        Ok(())
    }

    async fn wait_for_storing(&mut self) -> Result<()> {
        match self.storing.take() {
            Some(task) => task
                .await
                .map_err(|e| Error::Internal(format!("the storing task failed: {e}")))?,
            None => Ok(()),
        }
    }
}

impl Drop for UploadWriter {
    fn drop(&mut self) {
        let Some(pending) = self.pending.take() else {
            return;
        };
        let store = self.store.clone();
        self.blocks = None; // lets the storing task finish
        let storing = self.storing.take();
        match tokio::runtime::Handle::try_current() {
            Ok(handle) => {
                handle.spawn(async move {
                    if let Some(task) = storing {
                        let _ = task.await; // no chunk may land after the delete
                    }
                    if let Err(e) = store.abort_upload(&pending.id).await {
                        tracing::warn!(id = %pending.id, error = %e, "could not remove an aborted upload; it is removed at the next start");
                    }
                });
            }
            Err(_) => {
                tracing::warn!(id = %pending.id, "aborted upload left pending; it is removed at the next start")
            }
        }
    }
}

/// Lowercase hex of a digest.
pub fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write;
    bytes
        .iter()
        .fold(String::with_capacity(bytes.len() * 2), |mut s, b| {
            let _ = write!(s, "{b:02x}");
            s
        })
}
