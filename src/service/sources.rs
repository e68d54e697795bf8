//! Store-backed [`RowSource`] and [`PairedSource`] adapters for the alignment core.
//!
//! They run on the blocking pool: each chunk is fetched with `Handle::block_on` one at a
//! time and only the selected columns are kept, so a pass holds at most one stored chunk per
//! side. A storage failure cannot travel through the core's error type, so it is kept in
//! the adapter and [`StoredRows::core_result`] reports it instead of the core's stand-in.

use crate::align::data::{ChunkFn, PairChunkFn};
use crate::align::{AlignError, PairedSource, RowSource, Side};
use crate::codec::decode_f64s;
use crate::error::Error;
use crate::ids::DatasetId;
use crate::store::{ChunkRef, DatasetRecord, Store};
use std::sync::Mutex;
use tokio::runtime::Handle;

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

impl StoredRows {
    /// Lists the chunks (async); reading happens later, on the blocking pool.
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

    fn read(&self, i: usize) -> Result<Vec<f64>, AlignError> {
        let fetched = self
            .handle
            .block_on(self.store.chunk_bytes(&self.id, self.chunks[i].chunk))
            .and_then(|bytes| decode_f64s(&bytes));
        let values = match fetched {
            Ok(v) => v,
            Err(e) => {
                *self.failure.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
                return Err(AlignError::BadChunk {
                    side: self.side,
                    reason: "storage read failed".into(),
                });
            }
        };
        let identity = self.select.len() == self.total_cols
            && self.select.iter().enumerate().all(|(i, &c)| i == c);
        if identity {
            return Ok(values);
        }
        let mut out = Vec::with_capacity(values.len() / self.total_cols * self.select.len());
        for row in values.chunks_exact(self.total_cols) {
            out.extend(self.select.iter().map(|&c| row[c]));
        }
        Ok(out)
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
        for i in 0..self.chunks.len() {
            f(&self.read(i)?)?;
        }
        Ok(())
    }
}

/// Walks one side's chunks, handing out up to `m` rows at a time.
struct Cursor<'a> {
    rows: &'a StoredRows,
    next: usize,
    buf: Vec<f64>,
    off: usize,
}

impl Cursor<'_> {
    /// Rows left in the buffer, refilling it from the next non-empty chunk; 0 at the end.
    fn available(&mut self) -> Result<usize, AlignError> {
        let cols = self.rows.select.len();
        while self.off * cols >= self.buf.len() {
            if self.next == self.rows.chunks.len() {
                return Ok(0);
            }
            self.buf = self.rows.read(self.next)?;
            self.next += 1;
            self.off = 0;
        }
        Ok(self.buf.len() / cols - self.off)
    }

    fn take(&mut self, m: usize) -> &[f64] {
        let cols = self.rows.select.len();
        let start = self.off * cols;
        self.off += m;
        &self.buf[start..self.off * cols]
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
        let mut s = Cursor {
            rows: &self.source,
            next: 0,
            buf: Vec::new(),
            off: 0,
        };
        let mut t = Cursor {
            rows: &self.target,
            next: 0,
            buf: Vec::new(),
            off: 0,
        };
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
