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
//! [`Moments::push_pair_chunk`] concatenates one chunk at a time (a chunk-sized copy), so there is
//! a single moments routine for single and paired data.

use faer::Mat;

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
        let m = chunk.len() / d;
        if m == 0 {
            return Ok(());
        }
        if chunk.iter().any(|x| !x.is_finite()) {
            return Err(ChunkError::NonFinite);
        }
        if self.n == 0 {
            self.shift.copy_from_slice(&chunk[..d]);
        }
        let shift = &self.shift;
        let mut mean_b = vec![0.0; d];
        for row in chunk.chunks_exact(d) {
            for ((acc, x), k) in mean_b.iter_mut().zip(row).zip(shift) {
                *acc += x - k;
            }
        }
        for v in &mut mean_b {
            *v /= m as f64;
        }
        let xc = Mat::from_fn(m, d, |i, j| (chunk[i * d + j] - shift[j]) - mean_b[j]);
        // Second pass on the centred chunk removes the first-order rounding of the chunk mean.
        let mut corr = vec![0.0; d];
        for j in 0..d {
            let mut s = 0.0;
            for i in 0..m {
                s += xc[(i, j)];
            }
            corr[j] = s / m as f64;
        }
        let xc = Mat::from_fn(m, d, |i, j| xc[(i, j)] - corr[j]);
        for j in 0..d {
            mean_b[j] += corr[j];
        }
        let m_b = xc.transpose() * &xc;
        self.merge_parts(m as u64, &mean_b, &m_b);
        Ok(())
    }

    /// Adds a chunk of paired rows: row `i` of the pair is `left[i] ++ right[i]`, with
    /// `left_cols` columns on the left (the accumulator has `left_cols + right_cols` columns).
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
        let mut joint = Vec::with_capacity(ml * d);
        for (l, r) in left
            .chunks_exact(left_cols)
            .zip(right.chunks_exact(right_cols))
        {
            joint.extend_from_slice(l);
            joint.extend_from_slice(r);
        }
        self.push_chunk(&joint)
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
    }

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
        let (na, nb) = (self.n as f64, n_b as f64);
        let n = na + nb;
        let delta: Vec<f64> = mean_b.iter().zip(&self.mean).map(|(b, a)| b - a).collect();
        let w = na * nb / n;
        for i in 0..self.dim {
            for j in 0..self.dim {
                self.comoment[(i, j)] += m_b[(i, j)] + delta[i] * delta[j] * w;
            }
        }
        for (m, d) in self.mean.iter_mut().zip(&delta) {
            *m += d * nb / n;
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

/// Streaming skewness of latent projections `s = Vᵀ z`, `z = (d − μ) / σ`.
///
/// Accumulates the power sums `Σ s`, `Σ s²`, `Σ s³` per latent coordinate. Because `μ` comes from
/// a stable first pass, `s` is already centred to rounding, so power sums are well conditioned.
/// `skew_i = m3_i / m2_i^{3/2}` with central moments
/// `m2 = E s² − (E s)²`, `m3 = E s³ − 3 E s E s² + 2 (E s)³`.
#[derive(Debug, Clone)]
pub struct ProjectedSkewness {
    mean: Vec<f64>,
    scale: Vec<f64>,
    basis: Mat<f64>,
    n: u64,
    s1: Vec<f64>,
    s2: Vec<f64>,
    s3: Vec<f64>,
}

impl ProjectedSkewness {
    /// `basis` is `D × J` (columns are the latent directions).
    pub fn new(mean: &[f64], scale: &[f64], basis: Mat<f64>) -> Self {
        let j = basis.ncols();
        Self {
            mean: mean.to_vec(),
            scale: scale.to_vec(),
            basis,
            n: 0,
            s1: vec![0.0; j],
            s2: vec![0.0; j],
            s3: vec![0.0; j],
        }
    }

    /// Adds a row-major chunk with `D` columns.
    pub fn push_chunk(&mut self, chunk: &[f64]) -> Result<(), ChunkError> {
        let d = self.mean.len();
        if d == 0 || !chunk.len().is_multiple_of(d) {
            return Err(ChunkError::Ragged {
                len: chunk.len(),
                cols: d,
            });
        }
        let m = chunk.len() / d;
        let z = Mat::from_fn(m, d, |i, j| {
            (chunk[i * d + j] - self.mean[j]) / self.scale[j]
        });
        let s = &z * &self.basis;
        for i in 0..m {
            for k in 0..self.basis.ncols() {
                let v = s[(i, k)];
                self.s1[k] += v;
                self.s2[k] += v * v;
                self.s3[k] += v * v * v;
            }
        }
        self.n += m as u64;
        Ok(())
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
