//! The affine row map of the transfer and of the latent projections, in one pass.
//!
//! # Math
//!
//! For row-major rows `x` (`m × D_in`), `out = (x − c) W + b` (`m × D_out`) with a centre `c`,
//! a `D_in × D_out` matrix `W` and an offset `b`. Standardization and de-standardization fold
//! into `W`: the transfer `μ_t + σ_t ∘ (M (x − μ_s) / σ_s)` is `c = μ_s`,
//! `W = diag(1/σ_s) Mᵀ diag(σ_t)`, `b = μ_t`. The centre is subtracted before the product, so
//! a large common offset of the rows (1e8 with unit spread) never enters it.
//!
//! # How it runs
//!
//! Blocks of [`BLOCK_ROWS`] rows: the affine row-product kernel
//! ([`super::kernels::rows_times_set`]) subtracts `c` in registers and writes `b + (x − c) W`
//! into the output rows, each once; no centred copy is written. A large chunk is split
//! in two halves at a fixed row and mapped at the same time on the caller and a
//! [`crate::linalg::pool`] thread. Nothing is allocated per row.

use faer::Mat;

use super::kernels::{rows_times_set, rows_times_w_stride};

use super::moments::ChunkError;

/// Rows per block (256 rows of 32 values are 64 KiB, cache-resident with their output).
const BLOCK_ROWS: usize = 256;

/// Below `rows · D_in · D_out` multiply-adds of this size a chunk is mapped on one thread.
const PARALLEL_MIN_WORK: usize = 1 << 20;

/// Whether any value is NaN or ±∞: its exponent bits are all ones. Integer masks, so the
/// reduction vectorizes (a floating-point fold would run one dependent add per value).
#[inline(always)]
fn any_non_finite(values: &[f64]) -> bool {
    const EXPONENT: u64 = 0x7ff0_0000_0000_0000;
    values.iter().fold(0u64, |acc, v| {
        acc | u64::from(v.to_bits() & EXPONENT == EXPONENT)
    }) != 0
}

/// `out = (x − c) W + b` (module docs).
#[derive(Debug, Clone)]
pub struct CentredMap {
    centre: Vec<f64>,
    w: Mat<f64>,
    /// `W` row-major at the padded stride of [`rows_times_set`] (padding 0).
    w_rows: Vec<f64>,
    w_stride: usize,
    /// The offset `b`, padded with zeros to `w_stride`.
    bias: Vec<f64>,
}

impl CentredMap {
    /// `centre` has `w.nrows()` entries and `offset` has `w.ncols()`.
    pub fn new(centre: Vec<f64>, w: Mat<f64>, offset: Vec<f64>) -> Self {
        assert_eq!(centre.len(), w.nrows(), "centre length");
        assert_eq!(offset.len(), w.ncols(), "offset length");
        let w_stride = rows_times_w_stride(w.ncols());
        let mut w_rows = vec![0.0; w.nrows() * w_stride];
        for i in 0..w.nrows() {
            for j in 0..w.ncols() {
                w_rows[i * w_stride + j] = w[(i, j)];
            }
        }
        let mut bias = offset;
        bias.resize(w_stride, 0.0);
        Self {
            centre,
            w,
            w_rows,
            w_stride,
            bias,
        }
    }

    /// Input columns `D_in`.
    pub fn cols_in(&self) -> usize {
        self.w.nrows()
    }

    /// Output columns `D_out`.
    pub fn cols_out(&self) -> usize {
        self.w.ncols()
    }

    /// Whether `rows` rows are worth splitting across two threads.
    pub fn worth_splitting(&self, rows: usize) -> bool {
        rows >= 2 * BLOCK_ROWS && rows * self.w.nrows() * self.w.ncols() >= PARALLEL_MIN_WORK
    }

    /// Maps the whole rows of `x` (its length a multiple of `D_in`) into a new `m × D_out`
    /// row-major vector, on two threads when large. `NonFinite` if any value of `x` is not
    /// finite.
    pub fn apply(&self, x: &[f64]) -> Result<Vec<f64>, ChunkError> {
        let mut out = Vec::new();
        self.apply_to(x, &mut out)?;
        Ok(out)
    }

    /// [`Self::apply`] into `out`, resized to `m × D_out`. Streaming callers pass the same
    /// vector for every chunk, so its memory is faulted in and zeroed once, not per chunk.
    pub fn apply_to(&self, x: &[f64], out: &mut Vec<f64>) -> Result<(), ChunkError> {
        let (din, dout) = (self.cols_in(), self.cols_out());
        let m = x.len() / din.max(1);
        out.resize(m * dout, 0.0);
        out.truncate(m * dout);
        if self.worth_splitting(m) {
            let half = m / 2;
            let (xa, xb) = x.split_at(half * din);
            let (oa, ob) = out.split_at_mut(half * dout);
            let (ra, rb) =
                super::pool::join(|| self.apply_into(xa, oa), || self.apply_into(xb, ob));
            ra.and(rb)
        } else {
            self.apply_into(x, out)
        }
    }

    /// Maps the rows of `x` into `out` (`m × D_out`) on the calling thread. The centring loops
    /// are compiled twice: with AVX2 where the processor has it (checked at run time), else
    /// for the baseline.
    pub fn apply_into(&self, x: &[f64], out: &mut [f64]) -> Result<(), ChunkError> {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present (checked above); the function has no other requirement.
            return unsafe { self.apply_into_avx2(x, out) };
        }
        self.apply_into_body(x, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn apply_into_avx2(&self, x: &[f64], out: &mut [f64]) -> Result<(), ChunkError> {
        self.apply_into_body(x, out)
    }

    #[inline(always)]
    fn apply_into_body(&self, x: &[f64], out: &mut [f64]) -> Result<(), ChunkError> {
        let (din, dout) = (self.cols_in(), self.cols_out());
        let m = x.len() / din.max(1);
        assert_eq!(out.len(), m * dout, "output length");
        for start in (0..m).step_by(BLOCK_ROWS) {
            let nb = BLOCK_ROWS.min(m - start);
            let xb = &x[start * din..(start + nb) * din];
            let ob = &mut out[start * dout..(start + nb) * dout];
            rows_times_set(
                xb,
                nb,
                din,
                din,
                &self.centre,
                &self.w_rows,
                self.w_stride,
                &self.bias,
                dout,
                ob,
                dout,
                &[&x[((start + nb) * din).min(x.len())..((start + 2 * nb) * din).min(x.len())]],
            );
            // A non-finite input value makes every output of its row non-finite (NaN times
            // anything is NaN, ±∞ times a weight is ±∞ or NaN); so can an overflow of finite
            // values, which is not an error: then the block itself is checked. Both reads are
            // of cache-resident blocks.
            if (dout == 0 || any_non_finite(ob)) && xb.iter().any(|v| !v.is_finite()) {
                return Err(ChunkError::NonFinite);
            }
        }
        Ok(())
    }
}
