//! Streaming first and second moments (and third moments of latent projections).
//!
//! # Math
//!
//! For a chunk `B` of `n_B` rows, the chunk mean `m_B` and the centred co-moment
//! `M_B = Σ_{x∈B} (x − m_B)(x − m_B)ᵀ` are computed by two passes over the chunk (the chunk is
//! in memory), so a large common offset never enters a product. Two partial results are merged
//! with the pairwise update of Chan, Golub and LeVeque (1979):
//!
//! ```text
//! n = n_A + n_B,   δ = m_B − m_A,
//! m = m_A + δ n_B / n,
//! M = M_A + M_B + δ δᵀ n_A n_B / n.
//! ```
//!
//! All rows are first shifted by a reference row `K` (the first row seen): `x − K` is computed
//! exactly-ish for clustered data, so a large offset (e.g. 1e8 with unit spread) costs no digits
//! even with one-row chunks; the mean is reported as `K + m`.
//!
//! The covariance is `M / n` (population, ddof = 0; [`Moments::sample_covariance`] gives
//! `M / (n − 1)`). State is `O(D²)` whatever the number of rows. The cross-covariance of two
//! paired data sets is the off-diagonal block of the moments of their column concatenation:
//! [`Moments::push_pair_chunk`] reads both sides in place, so there is a single moments routine
//! for single and paired data.
//!
//! # How it runs
//!
//! The chunk is read from memory once, in blocks of 512 rows: the block mean, then the centred
//! block written to a buffer that stays in cache (this is where the two sides of a paired chunk
//! are put side by side), then a rank-k update of only the lower triangle of `M` (faer's
//! triangular matmul: half the flops of `YᵀY`), mirrored once per chunk. The chunk mean of
//! the math above is the block mean here, a finer centring. A large chunk is split in two
//! halves at a fixed row, accumulated at the same time on the caller and a
//! [`crate::linalg::pool`] thread ([`crate::linalg::pool::join`]) and merged in order, so the
//! result does not depend on which thread ran what.

use faer::Mat;

use super::kernels::{gram_lower_add, gram_stride};
use super::rowmap::CentredMap;

/// Error for malformed chunks.
#[derive(Debug, Clone, PartialEq)]
pub enum ChunkError {
    /// The chunk length is not a multiple of the column count.
    Ragged { len: usize, cols: usize },
    /// The two halves of a paired chunk have different row counts.
    UnequalPairRows { left: usize, right: usize },
    /// A value is NaN or infinite.
    NonFinite,
}

/// Streaming mean and centred co-moment of `D`-dimensional rows.
#[derive(Debug, Clone)]
pub struct Moments {
    dim: usize,
    n: u64,
    /// Reference shift `K` (first row seen); `mean` is relative to it.
    shift: Vec<f64>,
    mean: Vec<f64>,
    /// Centred co-moment `Σ (x − m)(x − m)ᵀ`, `D × D`.
    comoment: Mat<f64>,
}

impl Moments {
    /// Empty accumulator for rows of `dim` columns.
    pub fn new(dim: usize) -> Self {
        Self {
            dim,
            n: 0,
            shift: vec![0.0; dim],
            mean: vec![0.0; dim],
            comoment: Mat::zeros(dim, dim),
        }
    }

    /// Number of columns.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of rows seen.
    pub fn count(&self) -> u64 {
        self.n
    }

    /// Column means.
    pub fn mean(&self) -> Vec<f64> {
        self.shift
            .iter()
            .zip(&self.mean)
            .map(|(k, m)| k + m)
            .collect()
    }

    /// Centred co-moment `Σ (x − m)(x − m)ᵀ`.
    pub fn comoment(&self) -> &Mat<f64> {
        &self.comoment
    }

    /// Population covariance `M / n` (zero matrix if `n = 0`).
    pub fn covariance(&self) -> Mat<f64> {
        let n = self.n.max(1) as f64;
        Mat::from_fn(self.dim, self.dim, |i, j| self.comoment[(i, j)] / n)
    }

    /// Sample covariance `M / (n − 1)` (zero matrix if `n < 2`).
    pub fn sample_covariance(&self) -> Mat<f64> {
        let n = (self.n.max(2) - 1) as f64;
        Mat::from_fn(self.dim, self.dim, |i, j| self.comoment[(i, j)] / n)
    }

    /// Population standard deviations `sqrt(M_jj / n)`.
    pub fn std(&self) -> Vec<f64> {
        let n = self.n.max(1) as f64;
        (0..self.dim)
            .map(|j| (self.comoment[(j, j)].max(0.0) / n).sqrt())
            .collect()
    }

    /// The first column whose mean or co-moment entries are no longer finite, if any. Finite
    /// rows can only get here by overflow: values of magnitude `~1e154` and above square past
    /// `f64::MAX`, so the variance of such a column cannot be represented. Callers report the
    /// column as bad data instead of letting the infinities turn into NaN correlations.
    pub fn overflowed_column(&self) -> Option<usize> {
        (0..self.dim).find(|&j| {
            !(self.shift[j] + self.mean[j]).is_finite()
                || (0..self.dim).any(|k| !self.comoment[(j, k)].is_finite())
        })
    }

    /// Adds a row-major chunk of `chunk.len() / dim` rows.
    pub fn push_chunk(&mut self, chunk: &[f64]) -> Result<(), ChunkError> {
        let d = self.dim;
        if d == 0 || !chunk.len().is_multiple_of(d) {
            return Err(ChunkError::Ragged {
                len: chunk.len(),
                cols: d,
            });
        }
        self.push_rows(Rows {
            left: chunk,
            left_cols: d,
            right: &[],
            right_cols: 0,
            n: chunk.len() / d,
        })
    }

    /// Adds a chunk of paired rows: row `i` of the pair is `left[i] ++ right[i]`, with
    /// `left_cols` columns on the left (the accumulator has `left_cols + right_cols` columns).
    /// The two sides are read in place; only a cache-sized block of centred rows is ever
    /// written (module docs).
    pub fn push_pair_chunk(
        &mut self,
        left: &[f64],
        left_cols: usize,
        right: &[f64],
    ) -> Result<(), ChunkError> {
        let d = self.dim;
        let right_cols = d.saturating_sub(left_cols);
        if left_cols == 0 || right_cols == 0 || !left.len().is_multiple_of(left_cols) {
            return Err(ChunkError::Ragged {
                len: left.len(),
                cols: left_cols,
            });
        }
        if !right.len().is_multiple_of(right_cols) {
            return Err(ChunkError::Ragged {
                len: right.len(),
                cols: right_cols,
            });
        }
        let (ml, mr) = (left.len() / left_cols, right.len() / right_cols);
        if ml != mr {
            return Err(ChunkError::UnequalPairRows {
                left: ml,
                right: mr,
            });
        }
        self.push_rows(Rows {
            left,
            left_cols,
            right,
            right_cols,
            n: ml,
        })
    }

    /// Accumulates `rows` into a partial result (split across two threads when large) and
    /// merges it; on error nothing is changed.
    fn push_rows(&mut self, rows: Rows<'_>) -> Result<(), ChunkError> {
        if rows.n == 0 {
            return Ok(());
        }
        let shift = if self.n == 0 {
            rows.row(0)
        } else {
            self.shift.clone()
        };
        let d = self.dim;
        if rows.n >= 2 * BLOCK_ROWS && rows.n * d * d >= PARALLEL_MIN_WORK {
            let (a, b) = rows.split(rows.n / 2);
            let (pa, pb) = crate::linalg::pool::join(
                || Part::accumulate(a, &shift),
                || Part::accumulate(b, &shift),
            );
            let (pa, pb) = (pa?, pb?);
            self.shift = shift;
            self.merge_parts(pa.n, &pa.mean, &pa.lower);
            self.merge_parts(pb.n, &pb.mean, &pb.lower);
        } else {
            let p = Part::accumulate(rows, &shift)?;
            self.shift = shift;
            self.merge_parts(p.n, &p.mean, &p.lower);
        }
        mirror_lower(&mut self.comoment);
        Ok(())
    }

    /// Merges another accumulator of the same dimension (Chan et al. update).
    pub fn merge(&mut self, other: &Moments) {
        assert_eq!(self.dim, other.dim, "moments of different dimension");
        if self.n == 0 {
            self.shift.copy_from_slice(&other.shift);
        }
        // Express the other's mean relative to this shift.
        let mean_b: Vec<f64> = (0..self.dim)
            .map(|j| (other.shift[j] - self.shift[j]) + other.mean[j])
            .collect();
        self.merge_parts(other.n, &mean_b, &other.comoment);
        mirror_lower(&mut self.comoment);
    }

    /// Chan et al. update of the **lower triangle** of the co-moment with a part of `n_b` rows,
    /// mean `mean_b` (relative to this shift) and co-moment `m_b` (its lower triangle is read).
    /// Callers restore the upper triangle with [`mirror_lower`].
    fn merge_parts(&mut self, n_b: u64, mean_b: &[f64], m_b: &Mat<f64>) {
        if n_b == 0 {
            return;
        }
        if self.n == 0 {
            self.n = n_b;
            self.mean.copy_from_slice(mean_b);
            self.comoment = m_b.clone();
            return;
        }
        let delta: Vec<f64> = mean_b.iter().zip(&self.mean).map(|(b, a)| b - a).collect();
        let w = chan_weight(self.n, n_b);
        for j in 0..self.dim {
            for i in j..self.dim {
                self.comoment[(i, j)] += m_b[(i, j)] + delta[i] * delta[j] * w;
            }
        }
        let share = n_b as f64 / (self.n + n_b) as f64;
        for (m, d) in self.mean.iter_mut().zip(&delta) {
            *m += d * share;
        }
        self.n += n_b;
    }

    /// Sub-block `rows × cols` of the population covariance.
    pub fn covariance_block(
        &self,
        rows: std::ops::Range<usize>,
        cols: std::ops::Range<usize>,
    ) -> Mat<f64> {
        let n = self.n.max(1) as f64;
        Mat::from_fn(rows.len(), cols.len(), |i, j| {
            self.comoment[(rows.start + i, cols.start + j)] / n
        })
    }

    /// Moments restricted to a contiguous column range (e.g. one side of a paired accumulator).
    pub fn sub(&self, cols: std::ops::Range<usize>) -> Moments {
        Moments {
            dim: cols.len(),
            n: self.n,
            shift: self.shift[cols.clone()].to_vec(),
            mean: self.mean[cols.clone()].to_vec(),
            comoment: Mat::from_fn(cols.len(), cols.len(), |i, j| {
                self.comoment[(cols.start + i, cols.start + j)]
            }),
        }
    }
}

/// Rows per block of the accumulation: a block of centred rows (`BLOCK_ROWS × D` values, 240 KiB
/// at `D = 60`) stays in the L2 cache between the centring and the rank-k update.
const BLOCK_ROWS: usize = 512;

/// Below `rows · D²` multiply-adds of this size a chunk is accumulated on one thread: the
/// hand-off to a second thread costs a few microseconds.
const PARALLEL_MIN_WORK: usize = 1 << 20;

/// `n_a n_b / (n_a + n_b)`, the weight of `δ δᵀ` in the Chan update.
fn chan_weight(n_a: u64, n_b: u64) -> f64 {
    let (na, nb) = (n_a as f64, n_b as f64);
    na * nb / (na + nb)
}

/// Copies the lower triangle of a square matrix onto its upper triangle.
fn mirror_lower(m: &mut Mat<f64>) {
    for j in 0..m.ncols() {
        for i in j + 1..m.nrows() {
            m[(j, i)] = m[(i, j)];
        }
    }
}

/// `n` row-major rows, each `left[i] ++ right[i]` (`right` empty for a single data set).
#[derive(Clone, Copy)]
struct Rows<'a> {
    left: &'a [f64],
    left_cols: usize,
    right: &'a [f64],
    right_cols: usize,
    n: usize,
}

impl<'a> Rows<'a> {
    fn row(&self, i: usize) -> Vec<f64> {
        let (lc, rc) = (self.left_cols, self.right_cols);
        let mut r = self.left[i * lc..(i + 1) * lc].to_vec();
        r.extend_from_slice(&self.right[i * rc..(i + 1) * rc]);
        r
    }

    /// Rows `start..start + n`.
    fn range(&self, start: usize, n: usize) -> Rows<'a> {
        let (lc, rc) = (self.left_cols, self.right_cols);
        Rows {
            left: &self.left[start * lc..(start + n) * lc],
            right: &self.right[start * rc..(start + n) * rc],
            n,
            ..*self
        }
    }

    fn split(&self, at: usize) -> (Rows<'a>, Rows<'a>) {
        (self.range(0, at), self.range(at, self.n - at))
    }
}

/// Moments of some rows relative to a given shift `K`; only the lower triangle of `lower` is
/// meaningful.
struct Part {
    n: u64,
    mean: Vec<f64>,
    lower: Mat<f64>,
}

impl Part {
    /// One read of `rows` from memory, block by block ([`BLOCK_ROWS`]):
    ///
    /// 1. the block mean `m_B` of `x − K` (a non-finite `x` makes its column sum non-finite,
    ///    so the block's values are checked only then);
    /// 2. the centred block `Y = (x − K) − m_B`, written into a cache-resident buffer, with its
    ///    column means `c` (the rounding left in `m_B`);
    /// 3. the rank-k update of the lower triangle, `M += Yᵀ Y − n_B c cᵀ` (exactly the co-moment
    ///    of `Y − c`, without a third pass), then the Chan update with mean `m_B + c`.
    fn accumulate(rows: Rows<'_>, shift: &[f64]) -> Result<Part, ChunkError> {
        let (lc, rc) = (rows.left_cols, rows.right_cols);
        let d = lc + rc;
        let mut part = Part {
            n: 0,
            mean: vec![0.0; d],
            lower: Mat::zeros(d, d),
        };
        // Centred rows at the padded stride of the Gram kernel (padding stays 0), and the sum
        // of every block's `YᵀY`, added to the co-moment once at the end.
        let stride = gram_stride(d);
        let mut buf = vec![0.0; BLOCK_ROWS.min(rows.n) * stride];
        let mut gram = vec![0.0; stride * stride];
        let (mut mean_b, mut corr) = (vec![0.0; d], vec![0.0; d]);
        for start in (0..rows.n).step_by(BLOCK_ROWS) {
            let nb = BLOCK_ROWS.min(rows.n - start);
            let block = rows.range(start, nb);
            let y = &mut buf[..nb * stride];
            centre_block(block, shift, &mut mean_b, &mut corr, y, stride)?;
            let next = rows.range(start + nb, BLOCK_ROWS.min(rows.n - start - nb));
            gram_lower_add(y, nb, stride, d, &mut gram, &[next.left, next.right]);
            let (na, nbu) = (part.n, nb as u64);
            let w = if na == 0 { 0.0 } else { chan_weight(na, nbu) };
            let share = nb as f64 / (na + nbu) as f64;
            for j in 0..d {
                let dj = (mean_b[j] + corr[j]) - part.mean[j];
                for i in j..d {
                    let di = (mean_b[i] + corr[i]) - part.mean[i];
                    part.lower[(i, j)] += di * dj * w - nb as f64 * corr[i] * corr[j];
                }
            }
            for ((m, b), c) in part.mean.iter_mut().zip(&mean_b).zip(&corr) {
                *m += ((b + c) - *m) * share;
            }
            part.n += nbu;
        }
        for j in 0..d {
            for i in j..d {
                part.lower[(i, j)] += gram[i * stride + j];
            }
        }
        Ok(part)
    }
}

/// Steps 1 and 2 of [`Part::accumulate`] for one block: the block mean `m_B` of `x − K` into
/// `mean_b`, the centred rows `Y = (x − K) − m_B` into `y` (row stride `stride`, columns past
/// `D` untouched), and the column means of `Y` into `corr`. Compiled twice: with AVX2 where
/// the processor has it (checked at run time), else for the baseline.
fn centre_block(
    block: Rows<'_>,
    shift: &[f64],
    mean_b: &mut [f64],
    corr: &mut [f64],
    y: &mut [f64],
    stride: usize,
) -> Result<(), ChunkError> {
    #[cfg(target_arch = "x86_64")]
    if crate::linalg::kernels::avx512_enabled() {
        // SAFETY: AVX-512F is present (checked by `avx512_enabled`); the function has no other
        // requirement.
        return unsafe { centre_block_avx512(block, shift, mean_b, corr, y, stride) };
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is present (checked above); the function has no other requirement.
        return unsafe { centre_block_avx2(block, shift, mean_b, corr, y, stride) };
    }
    centre_block_body(block, shift, mean_b, corr, y, stride)
}

/// [`centre_block_body`] with 8-lane vectors. The loops are lane-wise over columns (every
/// column's sums run over the rows in order), so the result is the same bit for bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn centre_block_avx512(
    block: Rows<'_>,
    shift: &[f64],
    mean_b: &mut [f64],
    corr: &mut [f64],
    y: &mut [f64],
    stride: usize,
) -> Result<(), ChunkError> {
    centre_block_body(block, shift, mean_b, corr, y, stride)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn centre_block_avx2(
    block: Rows<'_>,
    shift: &[f64],
    mean_b: &mut [f64],
    corr: &mut [f64],
    y: &mut [f64],
    stride: usize,
) -> Result<(), ChunkError> {
    centre_block_body(block, shift, mean_b, corr, y, stride)
}

#[inline(always)]
fn centre_block_body(
    block: Rows<'_>,
    shift: &[f64],
    mean_b: &mut [f64],
    corr: &mut [f64],
    y: &mut [f64],
    stride: usize,
) -> Result<(), ChunkError> {
    let (lc, rc, nb) = (block.left_cols, block.right_cols, block.n);
    let d = lc + rc;
    let (left, right) = (block.left, block.right);
    mean_b.fill(0.0);
    for i in 0..nb {
        for ((acc, x), k) in mean_b[..lc]
            .iter_mut()
            .zip(&left[i * lc..(i + 1) * lc])
            .zip(&shift[..lc])
        {
            *acc += x - k;
        }
        for ((acc, x), k) in mean_b[lc..]
            .iter_mut()
            .zip(&right[i * rc..(i + 1) * rc])
            .zip(&shift[lc..])
        {
            *acc += x - k;
        }
    }
    // A non-finite value (or the shift of one) makes its column sum non-finite; so can
    // an overflow of finite values, which is not an error here (`overflowed_column`).
    if mean_b.iter().any(|v| !v.is_finite()) && left.iter().chain(right).any(|x| !x.is_finite()) {
        return Err(ChunkError::NonFinite);
    }
    let inv = 1.0 / nb as f64;
    mean_b.iter_mut().for_each(|v| *v *= inv);
    corr.fill(0.0);
    for (i, yr) in y.chunks_exact_mut(stride).enumerate() {
        let (yl, yrt) = yr[..d].split_at_mut(lc);
        for (((out, x), k), m) in yl
            .iter_mut()
            .zip(&left[i * lc..(i + 1) * lc])
            .zip(&shift[..lc])
            .zip(&mean_b[..lc])
        {
            *out = (x - k) - m;
        }
        for (((out, x), k), m) in yrt
            .iter_mut()
            .zip(&right[i * rc..(i + 1) * rc])
            .zip(&shift[lc..])
            .zip(&mean_b[lc..])
        {
            *out = (x - k) - m;
        }
        for (c, v) in corr.iter_mut().zip(&yr[..d]) {
            *c += v;
        }
    }
    corr.iter_mut().for_each(|v| *v *= inv);
    Ok(())
}

/// Streaming skewness of latent projections `s = Vᵀ z`, `z = (d − μ) / σ`.
///
/// Accumulates the power sums `Σ s`, `Σ s²`, `Σ s³` per latent coordinate. Because `μ` comes from
/// a stable first pass, `s` is already centred to rounding, so power sums are well conditioned.
/// `skew_i = m3_i / m2_i^{3/2}` with central moments
/// `m2 = E s² − (E s)²`, `m3 = E s³ − 3 E s E s² + 2 (E s)³`.
#[derive(Debug, Clone)]
pub struct ProjectedSkewness {
    /// `s = (d − μ) W`, `W = diag(1/σ) V` (`D × J`).
    project: CentredMap,
    n: u64,
    s1: Vec<f64>,
    s2: Vec<f64>,
    s3: Vec<f64>,
}

/// Power sums `Σ s`, `Σ s²`, `Σ s³` per column of some projected rows.
type PowerSums = (Vec<f64>, Vec<f64>, Vec<f64>);

impl ProjectedSkewness {
    /// `basis` is `D × J` (columns are the latent directions).
    pub fn new(mean: &[f64], scale: &[f64], basis: Mat<f64>) -> Self {
        let j = basis.ncols();
        let w = Mat::from_fn(basis.nrows(), j, |r, c| basis[(r, c)] / scale[r]);
        Self {
            project: CentredMap::new(mean.to_vec(), w, vec![0.0; j]),
            n: 0,
            s1: vec![0.0; j],
            s2: vec![0.0; j],
            s3: vec![0.0; j],
        }
    }

    /// Adds a row-major chunk with `D` columns (one read; two threads for a large chunk).
    pub fn push_chunk(&mut self, chunk: &[f64]) -> Result<(), ChunkError> {
        let d = self.project.cols_in();
        if d == 0 || !chunk.len().is_multiple_of(d) {
            return Err(ChunkError::Ragged {
                len: chunk.len(),
                cols: d,
            });
        }
        let m = chunk.len() / d;
        let parts = if self.project.worth_splitting(m) {
            let (a, b) = chunk.split_at(m / 2 * d);
            let (pa, pb) = crate::linalg::pool::join(|| self.power_sums(a), || self.power_sums(b));
            vec![pa?, pb?]
        } else {
            vec![self.power_sums(chunk)?]
        };
        for (p1, p2, p3) in parts {
            for k in 0..p1.len() {
                self.s1[k] += p1[k];
                self.s2[k] += p2[k];
                self.s3[k] += p3[k];
            }
        }
        self.n += m as u64;
        Ok(())
    }

    fn power_sums(&self, rows: &[f64]) -> Result<PowerSums, ChunkError> {
        #[cfg(target_arch = "x86_64")]
        if crate::linalg::kernels::avx512_enabled() {
            // SAFETY: AVX-512F is present (checked by `avx512_enabled`); the function has no
            // other requirement.
            return unsafe { self.power_sums_avx512(rows) };
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present (checked above); the function has no other requirement.
            return unsafe { self.power_sums_avx2(rows) };
        }
        self.power_sums_body(rows)
    }

    /// The power sums with 8-lane vectors: lane-wise over the latent columns, so the same
    /// bits.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn power_sums_avx512(&self, rows: &[f64]) -> Result<PowerSums, ChunkError> {
        self.power_sums_body(rows)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn power_sums_avx2(&self, rows: &[f64]) -> Result<PowerSums, ChunkError> {
        self.power_sums_body(rows)
    }

    #[inline(always)]
    fn power_sums_body(&self, rows: &[f64]) -> Result<PowerSums, ChunkError> {
        let (d, j) = (self.project.cols_in(), self.project.cols_out());
        // Projected a cache-sized block at a time, so `s` never leaves the L1/L2 cache.
        const ROWS: usize = 256;
        let mut s = vec![0.0; ROWS.min(rows.len() / d.max(1)) * j];
        let (mut p1, mut p2, mut p3) = (vec![0.0; j], vec![0.0; j], vec![0.0; j]);
        for block in rows.chunks(ROWS * d) {
            let s = &mut s[..block.len() / d * j];
            self.project.apply_into(block, s)?;
            for row in s.chunks_exact(j) {
                for (((v, a1), a2), a3) in row.iter().zip(&mut p1).zip(&mut p2).zip(&mut p3) {
                    *a1 += v;
                    *a2 += v * v;
                    *a3 += v * v * v;
                }
            }
        }
        Ok((p1, p2, p3))
    }

    /// Skewness per latent coordinate (0 where the variance is 0).
    pub fn skewness(&self) -> Vec<f64> {
        let n = self.n.max(1) as f64;
        (0..self.s1.len())
            .map(|k| {
                let (e1, e2, e3) = (self.s1[k] / n, self.s2[k] / n, self.s3[k] / n);
                let m2 = e2 - e1 * e1;
                let m3 = e3 - 3.0 * e1 * e2 + 2.0 * e1 * e1 * e1;
                if m2 > 0.0 { m3 / m2.powf(1.5) } else { 0.0 }
            })
            .collect()
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random(n: usize, seed: u64, offset: f64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| offset + rng.random_range(-1.0..1.0))
            .collect()
    }

    /// The centring of a block and the skewness power sums give the same bits compiled for
    /// AVX-512 as for AVX2, at column counts around the vector widths and with a large
    /// common offset. Skipped on a CPU without both.
    #[test]
    fn the_avx512_builds_of_the_centring_and_the_power_sums_agree_with_avx2_bit_for_bit() {
        if !(std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx2"))
        {
            eprintln!("skipped: this CPU lacks AVX-512F or AVX2");
            return;
        }
        for (lc, rc, n) in [(1, 0, 3), (7, 9, 50), (32, 28, 512), (17, 0, 301)] {
            let d = lc + rc;
            let left = random(n * lc, 1 + lc as u64, 1e8);
            let right = random(n * rc, 2 + rc as u64, -3.0);
            let rows = Rows {
                left: &left,
                left_cols: lc,
                right: &right,
                right_cols: rc,
                n,
            };
            let shift = rows.row(0);
            let stride = gram_stride(d);
            let run = |wide: bool| {
                let (mut mean_b, mut corr) = (vec![0.0; d], vec![0.0; d]);
                let mut y = vec![0.0; n * stride];
                // SAFETY: both features are present (checked above).
                unsafe {
                    if wide {
                        centre_block_avx512(rows, &shift, &mut mean_b, &mut corr, &mut y, stride)
                    } else {
                        centre_block_avx2(rows, &shift, &mut mean_b, &mut corr, &mut y, stride)
                    }
                }
                .unwrap();
                [mean_b, corr, y].map(|v| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>())
            };
            assert_eq!(run(true), run(false), "centring, {lc} + {rc} columns");
        }
        for (d, j) in [(5, 3), (32, 18), (28, 9)] {
            let n = 700;
            let data = random(n * d, 9 + d as u64, 50.0);
            let mean = vec![50.0; d];
            let scale = random(d, 4, 2.0);
            let basis = Mat::from_fn(d, j, |r, c| ((r * 7 + c * 3) as f64).sin());
            let acc = ProjectedSkewness::new(&mean, &scale, basis);
            let bits = |p: PowerSums| {
                [p.0, p.1, p.2].map(|v| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>())
            };
            // SAFETY: both features are present (checked above).
            let (wide, narrow) = unsafe {
                (
                    acc.power_sums_avx512(&data).unwrap(),
                    acc.power_sums_avx2(&data).unwrap(),
                )
            };
            assert_eq!(bits(wide), bits(narrow), "power sums, {d} → {j}");
        }
    }
}
