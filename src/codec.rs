//! The one matrix codec: row-major little-endian IEEE-754 f64 bytes, the wire and storage
//! format of every matrix (numpy: `a.astype('<f8').tobytes()` / `np.frombuffer(b, '<f8')`).
//!
//! [`RowAssembler`] turns a stream of arbitrarily cut byte chunks into blocks of whole rows
//! of a bounded size, checking every value on the way, so a data set of any length is
//! validated and stored in one pass with bounded memory.

use crate::error::{Error, Result};
use bytes::Bytes;

/// Bytes of one f64.
pub const F64_BYTES: usize = 8;

/// Encodes values as little-endian f64 bytes: one memory copy on a little-endian target
/// (on 3.67 MB the per-value loop took 0.74 ms and the copy 0.145 ms, 2026-12-24), value by
/// value elsewhere. A stream that can give its vectors away uses [`F64Buffers`] instead.
pub fn encode_f64s(values: &[f64]) -> Vec<u8> {
    if cfg!(target_endian = "little") {
        return native_bytes(values).to_vec();
    }
    let mut out = Vec::with_capacity(values.len() * F64_BYTES);
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// The memory of `values` as bytes (their little-endian encoding on a little-endian target).
fn native_bytes(values: &[f64]) -> &[u8] {
    // SAFETY: an f64 is 8 initialized bytes with no padding, any `u8` alignment is met, and
    // the slice covers exactly the values' memory, borrowed for as long as `values` is.
    unsafe {
        std::slice::from_raw_parts(values.as_ptr().cast::<u8>(), std::mem::size_of_val(values))
    }
}

/// Output vectors of a stream, handed out as message bytes without a copy and recycled.
///
/// [`F64Buffers::bytes`] turns a vector of values into `Bytes` of their little-endian
/// encoding: on a little-endian target the vector's own memory (no copy), elsewhere an
/// [`encode_f64s`] copy. When the last slice of those `Bytes` is dropped (the message was
/// encoded onto the wire and any stored copy written), the vector returns to the pool, and
/// [`F64Buffers::take`] hands it out again with its length and capacity, so a stream of
/// equal chunks writes into memory that is already faulted in instead of zeroing fresh pages.
/// At most [`F64Buffers::KEEP`] vectors wait in the pool; the pool may be dropped while
/// `Bytes` of it are still alive (their vectors are then freed).
#[derive(Debug, Default)]
pub struct F64Buffers {
    free: std::sync::Arc<std::sync::Mutex<Vec<Vec<f64>>>>,
}

/// A vector lent out as `Bytes` by [`F64Buffers::bytes`].
struct LentValues {
    values: Vec<f64>,
    home: std::sync::Weak<std::sync::Mutex<Vec<Vec<f64>>>>,
}

impl AsRef<[u8]> for LentValues {
    /// The vector is neither moved nor changed while it is lent (it goes back in `drop`).
    fn as_ref(&self) -> &[u8] {
        native_bytes(&self.values)
    }
}

impl Drop for LentValues {
    fn drop(&mut self) {
        if let Some(home) = self.home.upgrade() {
            let mut free = home.lock().unwrap_or_else(|p| p.into_inner());
            if free.len() < F64Buffers::KEEP {
                free.push(std::mem::take(&mut self.values));
            }
        }
    }
}

impl F64Buffers {
    /// Vectors kept for reuse (a stream has a chunk being computed, one or two waiting in
    /// its channel and one being written out).
    pub const KEEP: usize = 4;

    /// A returned vector (with whatever length and values it had), or a new empty one.
    pub fn take(&self) -> Vec<f64> {
        self.free
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .pop()
            .unwrap_or_default()
    }

    /// The little-endian encoding of `values` as `Bytes`, sharing the vector's memory on a
    /// little-endian target; the vector comes back to the pool when the `Bytes` are dropped.
    pub fn bytes(&self, values: Vec<f64>) -> Bytes {
        if cfg!(target_endian = "little") {
            Bytes::from_owner(LentValues {
                values,
                home: std::sync::Arc::downgrade(&self.free),
            })
        } else {
            Bytes::from(encode_f64s(&values))
        }
    }
}

/// Decodes little-endian f64 bytes; the length must be a multiple of 8.
pub fn decode_f64s(bytes: &[u8]) -> Result<Vec<f64>> {
    if !bytes.len().is_multiple_of(F64_BYTES) {
        return Err(Error::invalid(
            "data",
            format!("byte length {} is not a multiple of 8", bytes.len()),
        ));
    }
    Ok(bytes
        .chunks_exact(F64_BYTES)
        .map(|b| f64::from_le_bytes(b.try_into().expect("chunks_exact yields 8 bytes")))
        .collect())
}

/// The bytes as little-endian f64 values without a copy: `Some` when the target is
/// little-endian, the length is a multiple of 8 and the address is 8-aligned (as a `Vec<u8>`
/// of this size from the system allocator is); otherwise `None`, and [`decode_f64s`] copies.
pub fn f64s_view(bytes: &[u8]) -> Option<&[f64]> {
    if !cfg!(target_endian = "little") || !bytes.len().is_multiple_of(F64_BYTES) {
        return None;
    }
    // SAFETY: every bit pattern of 8 bytes is a valid f64, and `align_to` only puts in the
    // middle part what is correctly aligned.
    let (head, values, tail) = unsafe { bytes.align_to::<f64>() };
    (head.is_empty() && tail.is_empty()).then_some(values)
}

/// Finds the first value that is NaN or ±Inf in a block of whole rows starting at
/// `first_row`, as `(row, col, value)`.
pub fn first_non_finite(block: &[u8], cols: usize, first_row: u64) -> Option<(u64, usize, f64)> {
    block
        .chunks_exact(F64_BYTES)
        .enumerate()
        .find_map(|(i, b)| {
            let v = f64::from_le_bytes(b.try_into().expect("chunks_exact yields 8 bytes"));
            (!v.is_finite()).then(|| (first_row + (i / cols) as u64, i % cols, v))
        })
}

/// A block of whole rows produced by [`RowAssembler`].
#[derive(Debug, PartialEq)]
pub struct RowBlock {
    /// Index of the block's first row in the whole matrix.
    pub row_start: u64,
    pub rows: u64,
    pub bytes: Bytes,
}

/// A first staged piece at least this large reserves the whole block up front.
const STAGE_RESERVE_MIN: usize = 64 << 10;

/// Re-cuts a byte stream into blocks of whole rows of at most `block_bytes` (but at least
/// one row).
#[derive(Debug)]
pub struct RowAssembler {
    row_bytes: usize,
    block_bytes: usize,
    pending: Vec<u8>,
    rows_emitted: u64,
    total_bytes: u64,
}

impl RowAssembler {
    /// `cols` must be at least 1.
    pub fn new(cols: usize, target_block_bytes: usize) -> Self {
        let row_bytes = cols.max(1) * F64_BYTES;
        let rows_per_block = (target_block_bytes / row_bytes).max(1);
        RowAssembler {
            row_bytes,
            block_bytes: rows_per_block * row_bytes,
            pending: Vec::new(),
            rows_emitted: 0,
            total_bytes: 0,
        }
    }

    /// Bytes pushed so far.
    pub fn total_bytes(&self) -> u64 {
        self.total_bytes
    }

    /// Appends bytes and returns every full block now available. A block that lies whole in
    /// `data` (nothing staged before it) is a slice of `data`, not a copy.
    pub fn push(&mut self, mut data: Bytes) -> Vec<RowBlock> {
        self.total_bytes += data.len() as u64;
        let mut blocks = Vec::new();
        while !data.is_empty() {
            let room = self.block_bytes - self.pending.len();
            let take = room.min(data.len());
            let piece = data.split_to(take);
            if self.pending.is_empty() && take == self.block_bytes {
                blocks.push(self.block(piece));
            } else {
                if self.pending.is_empty() && take >= STAGE_RESERVE_MIN {
                    // A large first piece: the block will likely fill, so reserve it whole
                    // rather than grow (each doubling copies what is staged).
                    self.pending.reserve_exact(self.block_bytes);
                }
                self.pending.extend_from_slice(&piece);
                if self.pending.len() == self.block_bytes {
                    let full = std::mem::take(&mut self.pending);
                    blocks.push(self.block(full.into()));
                }
            }
        }
        blocks
    }

    /// Ends the stream: returns the last (short) block, or an error if the bytes do not
    /// form whole rows.
    pub fn finish(mut self) -> Result<(Option<RowBlock>, u64)> {
        if !self.total_bytes.is_multiple_of(self.row_bytes as u64) {
            return Err(Error::invalid(
                "data",
                format!(
                    "byte length {} is not a multiple of 8·cols = {}",
                    self.total_bytes, self.row_bytes
                ),
            ));
        }
        let last = if self.pending.is_empty() {
            None
        } else {
            let rest = std::mem::take(&mut self.pending);
            Some(self.block(rest.into()))
        };
        Ok((last, self.rows_emitted))
    }

    fn block(&mut self, bytes: Bytes) -> RowBlock {
        let rows = (bytes.len() / self.row_bytes) as u64;
        let block = RowBlock {
            row_start: self.rows_emitted,
            rows,
            bytes,
        };
        self.rows_emitted += rows;
        block
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encoding_round_trips_every_bit_pattern_class() {
        let values = [0.0, -0.0, f64::MIN_POSITIVE, 5e-324, -1.5e308, 1.0 / 3.0];
        let decoded = decode_f64s(&encode_f64s(&values)).unwrap();
        for (a, b) in values.iter().zip(&decoded) {
            assert_eq!(a.to_bits(), b.to_bits());
        }
    }

    /// The copy path gives exactly each value's little-endian bytes in order, a NaN's
    /// payload and the sign of zero included.
    #[test]
    fn encoding_is_each_values_little_endian_bytes_in_order() {
        let values = [
            1.0,
            -0.0,
            f64::from_bits(0x7ff8_0000_dead_beef),
            f64::NEG_INFINITY,
            2.5e-310,
        ];
        let expected: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(encode_f64s(&values), expected);
        assert_eq!(&encode_f64s(&[1.0])[..], &[0, 0, 0, 0, 0, 0, 0xf0, 0x3f]);
        assert!(encode_f64s(&[]).is_empty());
    }

    /// Lent bytes are exactly the encoding, slices of them keep the vector lent, and it
    /// comes back (same memory, same values) only when the last slice is dropped.
    #[test]
    fn lent_buffers_are_the_encoding_and_come_back_after_the_last_slice() {
        let pool = F64Buffers::default();
        assert!(
            pool.take().is_empty(),
            "an empty pool hands out a new vector"
        );
        let values = vec![
            1.0,
            -0.0,
            f64::from_bits(0x7ff8_0000_dead_beef),
            2.5e-310,
            -7.25,
        ];
        let expected = encode_f64s(&values);
        let ptr = values.as_ptr();
        let bytes = pool.bytes(values);
        assert_eq!(&bytes[..], &expected[..]);
        let tail = bytes.slice(16..);
        assert_eq!(&tail[..], &expected[16..]);
        drop(bytes);
        assert!(pool.take().is_empty(), "a slice still holds the vector");
        drop(tail);
        let back = pool.take();
        assert_eq!(encode_f64s(&back), expected);
        if cfg!(target_endian = "little") {
            assert_eq!(back.as_ptr(), ptr, "the same memory, not a copy");
        }
        assert!(pool.take().is_empty());
    }

    /// The pool keeps at most `KEEP` vectors, and bytes outliving their pool stay valid.
    #[test]
    fn the_pool_keeps_a_few_vectors_and_may_go_before_its_bytes() {
        let pool = F64Buffers::default();
        let lent: Vec<Bytes> = (0..F64Buffers::KEEP + 3)
            .map(|i| pool.bytes(vec![i as f64; 3]))
            .collect();
        drop(lent);
        let kept = std::iter::from_fn(|| Some(pool.take()))
            .take_while(|v| !v.is_empty())
            .count();
        assert_eq!(kept, F64Buffers::KEEP);
        let late = pool.bytes(vec![3.5; 2]);
        drop(pool);
        assert_eq!(&late[..], &encode_f64s(&[3.5, 3.5])[..]);
        drop(late);
    }

    #[test]
    fn assembler_cuts_arbitrary_chunks_into_whole_row_blocks() {
        let cols = 3;
        let values: Vec<f64> = (0..100).map(f64::from).collect::<Vec<_>>()[..99].to_vec();
        let bytes = encode_f64s(&values);
        let mut asm = RowAssembler::new(cols, 5 * cols * F64_BYTES);
        let mut blocks = Vec::new();
        for piece in bytes.chunks(17) {
            blocks.extend(asm.push(Bytes::copy_from_slice(piece)));
        }
        let (last, rows) = asm.finish().unwrap();
        blocks.extend(last);
        assert_eq!(rows, 33);
        let mut expected_start = 0;
        let mut joined = Vec::new();
        for b in &blocks {
            assert_eq!(b.row_start, expected_start);
            assert!(b.rows <= 5);
            expected_start += b.rows;
            joined.extend_from_slice(&b.bytes);
        }
        assert_eq!(joined, bytes);
    }

    /// Whole blocks of a message are slices of it (no copy); what straddles messages is staged.
    #[test]
    fn blocks_lying_whole_in_a_message_share_its_memory() {
        let cols = 4;
        let block = 3 * cols * F64_BYTES;
        let values: Vec<f64> = (0..4 * 3 * cols).map(|v| v as f64).collect();
        let bytes = Bytes::from(encode_f64s(&values));
        let mut asm = RowAssembler::new(cols, block);
        // 2.5 blocks, then the other 1.5.
        let first = bytes.slice(..block * 5 / 2);
        let out = asm.push(first.clone());
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].bytes.as_ptr(), first.as_ptr());
        assert_eq!(out[1].bytes.as_ptr(), first[block..].as_ptr());
        let second = bytes.slice(block * 5 / 2..);
        let out2 = asm.push(second.clone());
        assert_eq!(out2.len(), 2);
        // The straddling block was staged (its own memory); the last lies whole in `second`.
        assert_ne!(out2[0].bytes.as_ptr(), second.as_ptr());
        assert_eq!(out2[1].bytes.as_ptr(), second[block / 2..].as_ptr());
        let (last, rows) = asm.finish().unwrap();
        assert!(last.is_none());
        assert_eq!(rows, 12);
        let joined: Vec<u8> = out
            .iter()
            .chain(&out2)
            .flat_map(|b| b.bytes.iter().copied())
            .collect();
        assert_eq!(joined, bytes);
        assert_eq!(
            out.iter()
                .chain(&out2)
                .map(|b| b.row_start)
                .collect::<Vec<_>>(),
            [0, 3, 6, 9]
        );
    }

    #[test]
    fn assembler_rejects_a_partial_row_naming_the_row_width() {
        let mut asm = RowAssembler::new(2, 1024);
        asm.push(Bytes::from_static(&[0u8; 24]));
        let err = asm.finish().unwrap_err();
        assert_eq!(
            err.to_string(),
            "data: byte length 24 is not a multiple of 8·cols = 16"
        );
    }

    #[test]
    fn non_finite_values_are_located_by_row_and_column() {
        let bytes = encode_f64s(&[1.0, 2.0, 3.0, f64::NEG_INFINITY]);
        assert_eq!(
            first_non_finite(&bytes, 2, 10),
            Some((11, 1, f64::NEG_INFINITY))
        );
        assert_eq!(first_non_finite(&bytes[..16], 2, 0), None);
    }
}
