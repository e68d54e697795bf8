//! Store-backed [`RowSource`] and [`PairedSource`] adapters for the alignment core.
//!
//! They run on the compute pool. Each pass starts a reader task on the runtime that fetches the
//! stored chunks in order, [`READ_AHEAD`] at a time, into a bounded channel; the compute thread
//! takes them from it, so reading chunk `i + 1` from SQLite overlaps the core's work on chunk
//! `i`, and a pass holds at most a few stored chunks per side. When every column is selected a
//! chunk's bytes are used as f64 values in place ([`f64s_view`]); otherwise only the selected
//! columns are copied out. A storage failure cannot travel through the core's error type, so it
//! is kept in the adapter and [`StoredRows::core_result`] reports it instead of the core's
//! stand-in. If the core stops early, dropping the channel ends the reader.

use crate::align::data::{ChunkFn, PairChunkFn};
use crate::align::{AlignError, PairedSource, RowSource, Side};
use crate::codec::{decode_f64s, f64s_view};
use crate::error::Error;
use crate::ids::DatasetId;
use crate::store::{ChunkRef, DatasetRecord, Store};
use futures_util::StreamExt;
use std::sync::Mutex;
use tokio::runtime::Handle;
use tokio::sync::mpsc;

/// Stored chunks read at the same time by one pass (and waiting in its channel).
pub const READ_AHEAD: usize = 2;

/// The selected columns of one stored data set.
pub struct StoredRows {
    store: Store,
    handle: Handle,
    id: DatasetId,
    chunks: Vec<ChunkRef>,
    total_cols: usize,
    select: Vec<usize>,
    rows: u64,
    side: Side,
    failure: Mutex<Option<Error>>,
}

/// The selected values of one stored chunk: its bytes in place, or the copied columns.
enum Chunk {
    InPlace(Vec<u8>),
    Selected(Vec<f64>),
}

impl Chunk {
    fn values(&self) -> &[f64] {
        match self {
            Chunk::InPlace(bytes) => f64s_view(bytes).expect("checked when the chunk was made"),
            Chunk::Selected(values) => values,
        }
    }
}

/// One pass's chunks, in order, from the reader task.
struct ChunkStream<'a> {
    rows: &'a StoredRows,
    rx: mpsc::Receiver<Result<Vec<u8>, Error>>,
}

impl ChunkStream<'_> {
    /// The next chunk, `None` after the last.
    fn next(&mut self) -> Result<Option<Chunk>, AlignError> {
        match self.rx.blocking_recv() {
            None => Ok(None),
            Some(read) => read
                .and_then(|bytes| self.rows.select(bytes))
                .map(Some)
                .map_err(|e| self.rows.fail(e)),
        }
    }
}

impl StoredRows {
    /// Lists the chunks (async); reading happens later, on the compute pool.
    pub async fn open(
        store: &Store,
        record: &DatasetRecord,
        select: Vec<usize>,
        side: Side,
    ) -> Result<Self, Error> {
        Ok(StoredRows {
            chunks: store.dataset_chunks(&record.id).await?,
            store: store.clone(),
            handle: Handle::current(),
            id: record.id.clone(),
            total_cols: record.cols(),
            select,
            rows: record.rows,
            side,
            failure: Mutex::new(None),
        })
    }

    /// Starts the reader task of one pass.
    fn stream(&self) -> ChunkStream<'_> {
        let (tx, rx) = mpsc::channel(READ_AHEAD);
        let (store, id) = (self.store.clone(), self.id.clone());
        let chunks: Vec<i64> = self.chunks.iter().map(|c| c.chunk).collect();
        self.handle.spawn(async move {
            let mut reads = futures_util::stream::iter(chunks)
                .map(|chunk| {
                    let (store, id) = (store.clone(), id.clone());
                    async move { store.chunk_bytes(&id, chunk).await }
                })
                .buffered(READ_AHEAD);
            while let Some(read) = reads.next().await {
                let failed = read.is_err();
                if tx.send(read).await.is_err() || failed {
                    return;
                }
            }
        });
        ChunkStream { rows: self, rx }
    }

    /// The selected columns of a stored chunk's bytes.
    fn select(&self, bytes: Vec<u8>) -> Result<Chunk, Error> {
        let identity = self.select.len() == self.total_cols
            && self.select.iter().enumerate().all(|(i, &c)| i == c);
        if identity && f64s_view(&bytes).is_some() {
            return Ok(Chunk::InPlace(bytes));
        }
        let values = decode_f64s(&bytes)?;
        if identity {
            return Ok(Chunk::Selected(values));
        }
        let mut out = Vec::with_capacity(values.len() / self.total_cols * self.select.len());
        for row in values.chunks_exact(self.total_cols) {
            out.extend(self.select.iter().map(|&c| row[c]));
        }
        Ok(Chunk::Selected(out))
    }

    /// Keeps a storage failure for [`Self::core_result`]; the core sees a stand-in.
    fn fail(&self, e: Error) -> AlignError {
        *self.failure.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
        AlignError::BadChunk {
            side: self.side,
            reason: "storage read failed".into(),
        }
    }

    /// The core's result, unless a storage read failed underneath it.
    pub fn core_result<T>(
        result: Result<T, AlignError>,
        sources: &[&StoredRows],
    ) -> Result<T, Error> {
        for s in sources {
            if let Some(e) = s.failure.lock().unwrap_or_else(|p| p.into_inner()).take() {
                return Err(e);
            }
        }
        result.map_err(Error::from)
    }
}

impl RowSource for StoredRows {
    fn cols(&self) -> usize {
        self.select.len()
    }
    fn rows_hint(&self) -> Option<u64> {
        Some(self.rows)
    }
    fn for_each_chunk(&self, f: &mut ChunkFn<'_>) -> Result<(), AlignError> {
        let mut chunks = self.stream();
        while let Some(chunk) = chunks.next()? {
            f(chunk.values())?;
        }
        Ok(())
    }
}

/// Walks one side's chunks, handing out up to `m` rows at a time.
struct Cursor<'a> {
    chunks: ChunkStream<'a>,
    cols: usize,
    buf: Option<Chunk>,
    off: usize,
}

impl<'a> Cursor<'a> {
    fn new(rows: &'a StoredRows) -> Self {
        Cursor {
            chunks: rows.stream(),
            cols: rows.select.len(),
            buf: None,
            off: 0,
        }
    }

    /// Rows left in the buffer, refilling it from the next non-empty chunk; 0 at the end.
    fn available(&mut self) -> Result<usize, AlignError> {
        let cols = self.cols;
        let len = |b: &Option<Chunk>| b.as_ref().map_or(0, |c| c.values().len());
        while self.off * cols >= len(&self.buf) {
            match self.chunks.next()? {
                None => return Ok(0),
                Some(chunk) => {
                    self.buf = Some(chunk);
                    self.off = 0;
                }
            }
        }
        Ok(len(&self.buf) / cols - self.off)
    }

    fn take(&mut self, m: usize) -> &[f64] {
        let start = self.off * self.cols;
        self.off += m;
        let values = self.buf.as_ref().map_or(&[][..], Chunk::values);
        &values[start..self.off * self.cols]
    }
}

/// Two stored data sets whose rows pair by index (their chunk boundaries need not agree).
pub struct StoredPair {
    pub source: StoredRows,
    pub target: StoredRows,
}

impl PairedSource for StoredPair {
    fn cols(&self) -> (usize, usize) {
        (self.source.cols(), self.target.cols())
    }
    fn rows_hint(&self) -> Option<u64> {
        Some(self.source.rows)
    }
    fn for_each_pair_chunk(&self, f: &mut PairChunkFn<'_>) -> Result<(), AlignError> {
        if self.source.rows != self.target.rows {
            return Err(AlignError::UnequalRowCounts {
                source: self.source.rows,
                target: self.target.rows,
            });
        }
        let mut s = Cursor::new(&self.source);
        let mut t = Cursor::new(&self.target);
        loop {
            let m = s.available()?.min(t.available()?);
            if m == 0 {
                return Ok(());
            }
            let a = s.take(m);
            let b = t.take(m);
            f(a, b)?;
        }
    }
}
