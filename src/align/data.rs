//! Chunked data sources: how the core reads rows without holding all of them.
//!
//! Fits make one or two passes over the data; each pass calls back with row-major chunks, so
//! the core never holds more than one chunk plus `O(D²)` state (no `N × N` or `N × J` buffers).
//! The service layer implements these traits over its chunked storage; [`SliceSource`] and
//! [`PairedSlices`] cover in-memory data, [`FnSource`] regenerates chunks on demand.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::error::{AlignError, Result, Side};

/// Callback receiving one row-major chunk.
pub type ChunkFn<'a> = dyn FnMut(&[f64]) -> Result<()> + 'a;
/// Callback receiving paired `(source, target)` chunks of equal row counts.
pub type PairChunkFn<'a> = dyn FnMut(&[f64], &[f64]) -> Result<()> + 'a;

/// Rows of one data set, read in row-major chunks; may be read several times.
pub trait RowSource {
    /// Number of columns.
    fn cols(&self) -> usize;
    /// Number of rows if known without a pass.
    fn rows_hint(&self) -> Option<u64> {
        None
    }
    /// Calls `f` with consecutive chunks (each `k × cols` values, `k ≥ 0`) in row order.
    fn for_each_chunk(&self, f: &mut ChunkFn<'_>) -> Result<()>;
}

/// Paired rows of two data sets (row `i` of the source matches row `i` of the target).
pub trait PairedSource {
    /// `(source columns, target columns)`.
    fn cols(&self) -> (usize, usize);
    /// Number of pairs if known without a pass.
    fn rows_hint(&self) -> Option<u64> {
        None
    }
    /// Calls `f(source_chunk, target_chunk)` with chunks of equal row counts, in row order.
    fn for_each_pair_chunk(&self, f: &mut PairChunkFn<'_>) -> Result<()>;
}

/// An in-memory row-major matrix read in chunks of `chunk_rows` rows.
#[derive(Debug, Clone, Copy)]
pub struct SliceSource<'a> {
    pub data: &'a [f64],
    pub cols: usize,
    pub chunk_rows: usize,
}

impl<'a> SliceSource<'a> {
    /// Default chunk of 4096 rows.
    pub fn new(data: &'a [f64], cols: usize) -> Self {
        Self {
            data,
            cols,
            chunk_rows: 16384,
        }
    }
}

impl RowSource for SliceSource<'_> {
    fn cols(&self) -> usize {
        self.cols
    }
    fn rows_hint(&self) -> Option<u64> {
        self.data.len().checked_div(self.cols).map(|r| r as u64)
    }
    fn for_each_chunk(&self, f: &mut ChunkFn<'_>) -> Result<()> {
        if self.cols == 0 || !self.data.len().is_multiple_of(self.cols) {
            return Err(AlignError::BadChunk {
                side: Side::Source,
                reason: format!(
                    "length {} is not a multiple of {} columns",
                    self.data.len(),
                    self.cols
                ),
            });
        }
        for c in self.data.chunks(self.chunk_rows.max(1) * self.cols) {
            f(c)?;
        }
        Ok(())
    }
}

/// Two in-memory matrices with the same row count, read in aligned chunks.
#[derive(Debug, Clone, Copy)]
pub struct PairedSlices<'a> {
    pub source: SliceSource<'a>,
    pub target: SliceSource<'a>,
}

impl<'a> PairedSlices<'a> {
    pub fn new(
        source: &'a [f64],
        source_cols: usize,
        target: &'a [f64],
        target_cols: usize,
    ) -> Self {
        Self {
            source: SliceSource::new(source, source_cols),
            target: SliceSource::new(target, target_cols),
        }
    }
}

impl PairedSource for PairedSlices<'_> {
    fn cols(&self) -> (usize, usize) {
        (self.source.cols, self.target.cols)
    }
    fn rows_hint(&self) -> Option<u64> {
        self.source.rows_hint()
    }
    fn for_each_pair_chunk(&self, f: &mut PairChunkFn<'_>) -> Result<()> {
        let ns = self.source.rows_hint().unwrap_or(0);
        let nt = self.target.rows_hint().unwrap_or(0);
        if ns != nt {
            return Err(AlignError::UnequalRowCounts {
                source: ns,
                target: nt,
            });
        }
        let r = self.source.chunk_rows.max(1);
        let (cs, ct) = (self.source.cols, self.target.cols);
        for (a, b) in self
            .source
            .data
            .chunks(r * cs)
            .zip(self.target.data.chunks(r * ct))
        {
            f(a, b)?;
        }
        Ok(())
    }
}

/// A source that regenerates its chunks on each pass from a closure returning an iterator
/// (e.g. reading from storage, or a seeded generator). Nothing is cached between passes.
pub struct FnSource<F> {
    pub cols: usize,
    pub make: F,
}

impl<F, I> RowSource for FnSource<F>
where
    F: Fn() -> I,
    I: Iterator<Item = Vec<f64>>,
{
    fn cols(&self) -> usize {
        self.cols
    }
    fn for_each_chunk(&self, f: &mut ChunkFn<'_>) -> Result<()> {
        for c in (self.make)() {
            f(&c)?;
        }
        Ok(())
    }
}

/// Paired counterpart of [`FnSource`]: the closure yields `(source_chunk, target_chunk)`.
pub struct FnPairedSource<F> {
    pub cols: (usize, usize),
    pub make: F,
}

impl<F, I> PairedSource for FnPairedSource<F>
where
    F: Fn() -> I,
    I: Iterator<Item = (Vec<f64>, Vec<f64>)>,
{
    fn cols(&self) -> (usize, usize) {
        self.cols
    }
    fn for_each_pair_chunk(&self, f: &mut PairChunkFn<'_>) -> Result<()> {
        for (a, b) in (self.make)() {
            f(&a, &b)?;
        }
        Ok(())
    }
}

/// Source rows of a paired source, as a [`RowSource`] (reads the pairs, ignores the target).
pub struct SourceHalf<'a, P: ?Sized>(pub &'a P);
/// Target rows of a paired source, as a [`RowSource`].
pub struct TargetHalf<'a, P: ?Sized>(pub &'a P);

impl<P: PairedSource + ?Sized> RowSource for SourceHalf<'_, P> {
    fn cols(&self) -> usize {
        self.0.cols().0
    }
    fn rows_hint(&self) -> Option<u64> {
        self.0.rows_hint()
    }
    fn for_each_chunk(&self, f: &mut ChunkFn<'_>) -> Result<()> {
        self.0.for_each_pair_chunk(&mut |a, _| f(a))
    }
}

impl<P: PairedSource + ?Sized> RowSource for TargetHalf<'_, P> {
    fn cols(&self) -> usize {
        self.0.cols().1
    }
    fn rows_hint(&self) -> Option<u64> {
        self.0.rows_hint()
    }
    fn for_each_chunk(&self, f: &mut ChunkFn<'_>) -> Result<()> {
        self.0.for_each_pair_chunk(&mut |_, b| f(b))
    }
}

/// The number of pairs of `data`: its row hint, else one counting pass.
pub(crate) fn count_pairs(data: &dyn PairedSource) -> Result<u64> {
    if let Some(n) = data.rows_hint() {
        return Ok(n);
    }
    let ds = data.cols().0;
    let mut n = 0u64;
    data.for_each_pair_chunk(&mut |a, _| {
        n += (a.len() / ds.max(1)) as u64;
        Ok(())
    })?;
    Ok(n)
}

/// A seeded uniform subsample of at most `cap` rows, fed row by row in one pass (Algorithm R
/// with a ChaCha8 stream): row `i ≥ cap` replaces slot `u ~ U{0..=i}` if `u < cap`.
/// Row-major in [`Reservoir::data`].
pub(crate) struct Reservoir {
    cap: usize,
    cols: usize,
    seen: u64,
    pub(crate) data: Vec<f64>,
    rng: ChaCha8Rng,
}

impl Reservoir {
    pub(crate) fn new(cap: usize, cols: usize, seed: u64, stream: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        Reservoir {
            cap,
            cols,
            seen: 0,
            data: Vec::with_capacity(cap.min(1 << 16) * cols),
            rng,
        }
    }

    /// Rows kept.
    pub(crate) fn rows(&self) -> usize {
        self.data.len() / self.cols.max(1)
    }

    /// Rows offered so far.
    pub(crate) fn seen(&self) -> u64 {
        self.seen
    }

    /// Offers every whole row of `chunk` (`cols` columns each).
    pub(crate) fn push(&mut self, chunk: &[f64]) {
        let cols = self.cols;
        for row in chunk.chunks_exact(cols) {
            if (self.seen as usize) < self.cap {
                self.data.extend_from_slice(row);
            } else {
                let u = self.rng.random_range(0..=self.seen) as usize;
                if u < self.cap {
                    self.data[u * cols..(u + 1) * cols].copy_from_slice(row);
                }
            }
            self.seen += 1;
        }
    }
}
