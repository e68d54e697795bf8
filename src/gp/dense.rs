//! Dense kernels of the sparse GP's O(B²) step: the Cholesky factor L of K_BB stored by
//! columns ([`Lower`]), the whitened covariance Σ̃ stored as the rows of its lower triangle
//! ([`Square`]), and the triangular solves, products and updates an update or a prediction
//! runs on them.
//!
//! Layout: a forward substitution with L runs down its columns (axpy form: each column is
//! one contiguous stream), a back substitution with Lᵀ takes dot products along them, and the
//! Givens rotations of a deletion combine two adjacent columns, so every pass over L reads
//! contiguous memory. Σ̃ is symmetric and only its lower triangle is authoritative: its
//! product with a vector and its rank-one updates sweep rows.
//!
//! The kernels are blocked (four columns of L, four rows of Σ̃ per pass) so that each entry
//! is loaded once per solve and the right-hand side is reused from registers, written over
//! fixed-size chunks so that LLVM vectorizes them, and `#[inline(always)]` so that they are
//! compiled into the AVX2 function of `sogp::with_simd`; the kernels with dot products
//! (which LLVM does not vectorize along memory on its own) are written over the 4-lane
//! [`Simd`] of [`crate::gp::lanes`]. No kernel uses fused multiply-adds and every summation
//! order is fixed by the code, so the results are the same bit for bit with or without AVX2.

use crate::gp::lanes::{Simd, simd_kernel};

/// Lower-triangular n × n matrix stored by columns with spare stride: column c, rows c..n,
/// is `data[c·stride + c .. c·stride + n]`. Slots above the diagonal are scratch (a deletion
/// keeps its superdiagonal there while it re-triangularizes).
#[derive(Debug, Clone, Default)]
pub(crate) struct Lower {
    data: Vec<f64>,
    stride: usize,
    n: usize,
}

impl Lower {
    /// Order n.
    #[inline(always)]
    pub(crate) fn n(&self) -> usize {
        self.n
    }

    /// Column c from the diagonal down (rows c..n).
    #[inline(always)]
    pub(crate) fn col(&self, c: usize) -> &[f64] {
        let s = self.stride;
        &self.data[c * s + c..c * s + self.n]
    }

    /// Two adjacent full columns (rows 0..n), mutable.
    #[inline(always)]
    fn col_pair_mut(&mut self, c: usize) -> (&mut [f64], &mut [f64]) {
        let (s, n) = (self.stride, self.n);
        let (a, b) = self.data[c * s..(c + 1) * s + n].split_at_mut(s);
        (&mut a[..n], &mut b[..n])
    }

    /// L_rc for r ≥ c.
    #[inline(always)]
    pub(crate) fn at(&self, r: usize, c: usize) -> f64 {
        debug_assert!(r >= c && r < self.n);
        self.data[c * self.stride + r]
    }

    /// Sets L_rc for r ≥ c.
    #[inline(always)]
    pub(crate) fn set(&mut self, r: usize, c: usize, v: f64) {
        debug_assert!(r >= c && r < self.n);
        self.data[c * self.stride + r] = v;
    }

    /// L_cc.
    #[inline(always)]
    pub(crate) fn diag(&self, c: usize) -> f64 {
        self.data[c * self.stride + c]
    }

    /// Appends a zero row and column (grows the stride, at most to `capacity + 1`, when full).
    pub(crate) fn grow(&mut self, capacity: usize) {
        let n = self.n + 1;
        if n > self.stride {
            let new_stride = grown_stride(self.stride, capacity, n);
            let mut data = vec![0.0; new_stride * new_stride];
            for c in 0..self.n {
                data[c * new_stride + c..c * new_stride + self.n]
                    .copy_from_slice(&self.data[c * self.stride + c..c * self.stride + self.n]);
            }
            self.data = data;
            self.stride = new_stride;
        }
        self.n = n;
        let last = n - 1;
        for c in 0..n {
            self.data[c * self.stride + last] = 0.0;
        }
    }

    /// Row-major dense copy with zeros above the diagonal.
    pub(crate) fn to_row_major(&self) -> Vec<f64> {
        let n = self.n;
        let mut out = vec![0.0; n * n];
        for c in 0..n {
            for (r, v) in (c..n).zip(self.col(c)) {
                out[r * n + c] = *v;
            }
        }
        out
    }

    /// From a row-major dense n × n matrix (the lower triangle is read).
    pub(crate) fn from_row_major(data: &[f64], n: usize) -> Self {
        let mut l = Self {
            data: vec![0.0; n * n],
            stride: n,
            n,
        };
        for c in 0..n {
            for r in c..n {
                l.data[c * n + r] = data[r * n + c];
            }
        }
        l
    }

    /// Removes row and column `idx` (the factor of K_BB without BV `idx`) by the Givens
    /// re-triangularization of a deletion: the row of BV `idx` is moved to the end, the rows
    /// below it move up one place, rotations G_p of columns (p, p + 1), p = idx..n − 1, zero
    /// the superdiagonal this leaves, and the last row and column are dropped.
    ///
    /// Writes the deleted BV's row as rotated, [l_r, l_ii] (n entries, the factor's last row
    /// before the drop), to `last_row` and the rotations (c_p, s_p) to `rot[idx..n − 1]`
    /// ((1, 0) where there was nothing to zero): the whitened coordinates follow them by
    /// u ← G_pᵀu on (p, p + 1) in the same order.
    #[inline(always)]
    pub(crate) fn delete_row(&mut self, idx: usize, last_row: &mut [f64], rot: &mut [(f64, f64)]) {
        let n = self.n;
        let s = self.stride;
        last_row[..n].iter_mut().for_each(|x| *x = 0.0);
        for c in 0..=idx {
            last_row[c] = self.data[c * s + idx];
        }
        // Rows idx + 1..n move up one place in every column (column c > idx then starts at
        // row c − 1: its entry there is the superdiagonal the rotations remove).
        for c in 0..n {
            let from = c.max(idx + 1);
            self.data
                .copy_within(c * s + from..c * s + n, c * s + from - 1);
        }
        for p in idx..n - 1 {
            // Position p holds the old row p + 1: zero its entry (p, p + 1).
            let (cp, cq) = self.col_pair_mut(p);
            let (a, b) = (cp[p], cq[p]);
            let rr = a.hypot(b);
            if rr == 0.0 || b == 0.0 {
                rot[p] = (1.0, 0.0);
                continue;
            }
            let (c, sn) = (a / rr, b / rr);
            rot[p] = (c, sn);
            cp[p] = rr;
            cq[p] = 0.0;
            rotate_pair(&mut cp[p + 1..n - 1], &mut cq[p + 1..n - 1], c, sn);
            let (x, y) = (last_row[p], last_row[p + 1]);
            last_row[p] = c * x + sn * y;
            last_row[p + 1] = c * y - sn * x;
        }
        self.n = n - 1;
    }
}

/// The next stride of a growing matrix of order `n`: doubled, at least 16, at most
/// `capacity + 1` (but ≥ n).
fn grown_stride(stride: usize, capacity: usize, n: usize) -> usize {
    (stride * 2).max(16).min(capacity.saturating_add(1)).max(n)
}

/// (x, y) ← (c x + s y, c y − s x) entry by entry.
#[inline(always)]
pub(crate) fn rotate_pair(x: &mut [f64], y: &mut [f64], c: f64, s: f64) {
    for (a, b) in x.iter_mut().zip(y.iter_mut()) {
        let (p, q) = (*a, *b);
        *a = c * p + s * q;
        *b = c * q - s * p;
    }
}

/// A symmetric matrix with spare stride so that adding a BV does not reallocate every time.
/// Only the lower triangle (j ≤ i) is authoritative and updated, which halves the memory
/// traffic of every O(B²) step and makes the matrix symmetric by construction; the upper
/// triangle is a stale scratch area.
#[derive(Debug, Clone, Default)]
pub(crate) struct Square {
    pub(crate) data: Vec<f64>,
    pub(crate) stride: usize,
    pub(crate) n: usize,
}

impl Square {
    /// Row `i`, entries 0..n (entries past i are scratch).
    #[inline(always)]
    pub(crate) fn row_mut(&mut self, i: usize) -> &mut [f64] {
        let (s, n) = (self.stride, self.n);
        &mut self.data[i * s..i * s + n]
    }
    /// Entry (i, j) of the symmetric matrix (read from the lower triangle).
    #[inline(always)]
    pub(crate) fn at(&self, i: usize, j: usize) -> f64 {
        let (a, b) = if i >= j { (i, j) } else { (j, i) };
        self.data[a * self.stride + b]
    }
    /// Row `i` of the lower triangle, entries 0..=i.
    #[inline(always)]
    pub(crate) fn lower(&self, i: usize) -> &[f64] {
        &self.data[i * self.stride..i * self.stride + i + 1]
    }
    /// Row `i` of the lower triangle, entries 0..=i, mutable.
    #[inline(always)]
    pub(crate) fn lower_mut(&mut self, i: usize) -> &mut [f64] {
        &mut self.data[i * self.stride..i * self.stride + i + 1]
    }
    /// Appends a zero row and column.
    pub(crate) fn grow(&mut self, capacity: usize) {
        let n = self.n + 1;
        if n > self.stride {
            let new_stride = grown_stride(self.stride, capacity, n);
            let mut data = vec![0.0; new_stride * new_stride];
            for i in 0..self.n {
                data[i * new_stride..i * new_stride + i + 1]
                    .copy_from_slice(&self.data[i * self.stride..i * self.stride + i + 1]);
            }
            self.data = data;
            self.stride = new_stride;
        }
        self.n = n;
        let last = n - 1;
        self.data[last * self.stride..last * self.stride + n]
            .iter_mut()
            .for_each(|x| *x = 0.0);
    }
    /// Adds `scale · v vᵀ` to the lower triangle of the leading `v.len()` block.
    #[inline(always)]
    pub(crate) fn rank1(&mut self, scale: f64, v: &[f64]) {
        let s = self.stride;
        for (i, vi) in v.iter().enumerate() {
            let f = scale * vi;
            let row = &mut self.data[i * s..i * s + i + 1];
            for (x, vj) in row.iter_mut().zip(v) {
                *x += f * vj;
            }
        }
    }
    /// max |A_ij − A_ji| of the matrix as read through [`Square::at`]: 0 by construction.
    pub(crate) fn logical_asymmetry(&self) -> f64 {
        let mut m: f64 = 0.0;
        for i in 0..self.n {
            for j in 0..i {
                m = m.max((self.at(i, j) - self.at(j, i)).abs());
            }
        }
        m
    }
    /// max |A_ij − A_ji| of the stored entries (meaningful on a mirrored or loaded matrix).
    pub(crate) fn raw_asymmetry(&self) -> f64 {
        let s = self.stride;
        let mut m: f64 = 0.0;
        for i in 0..self.n {
            for j in 0..i {
                m = m.max((self.data[i * s + j] - self.data[j * s + i]).abs());
            }
        }
        m
    }
    pub(crate) fn to_dense(&self) -> Vec<f64> {
        let n = self.n;
        (0..n * n).map(|t| self.at(t / n, t % n)).collect()
    }
    pub(crate) fn from_dense(data: &[f64], n: usize) -> Self {
        Self {
            data: data.to_vec(),
            stride: n,
            n,
        }
    }
    /// A ← G_pᵀ A G_p for p = idx..n − 1 in turn, G_p the rotation (c_p, s_p) = `rot[p]` of
    /// coordinates (p, p + 1) (skipped where it is (1, 0)): the whitened covariance follows
    /// the rotations of a deletion ([`Lower::delete_row`]).
    ///
    /// The rotations go in blocks of eight. Within a block each rotation updates, in order,
    /// rows p and p + 1 left of p (contiguous), the column pair (p, p + 1) of the block's own
    /// rows and the 2 × 2 diagonal block; the rows below the block then take the block's
    /// rotations of their column pairs in one pass along each row (instead of one strided
    /// pass down the matrix per rotation). Every entry sees the same operations in the same
    /// order as with one rotation at a time.
    #[inline(always)]
    pub(crate) fn rotate_sequence(&mut self, idx: usize, rot: &[(f64, f64)]) {
        const BLOCK: usize = 8;
        let (n, ss) = (self.n, self.stride);
        let sd = &mut self.data;
        let mut p0 = idx;
        while p0 + 1 < n {
            let p1 = (p0 + BLOCK).min(n - 1);
            for p in p0..p1 {
                let (c, sn) = rot[p];
                if c == 1.0 && sn == 0.0 {
                    continue;
                }
                {
                    let (lo, hi) = sd.split_at_mut((p + 1) * ss);
                    rotate_pair(&mut lo[p * ss..p * ss + p], &mut hi[..p], c, sn);
                }
                for row in p + 2..=p1.min(n - 1) {
                    let (x, y) = (sd[row * ss + p], sd[row * ss + p + 1]);
                    sd[row * ss + p] = c * x + sn * y;
                    sd[row * ss + p + 1] = c * y - sn * x;
                }
                let (aa, bb, dd) = (
                    sd[p * ss + p],
                    sd[(p + 1) * ss + p],
                    sd[(p + 1) * ss + p + 1],
                );
                let (c2, s2, cs) = (c * c, sn * sn, c * sn);
                sd[p * ss + p] = c2 * aa + 2.0 * cs * bb + s2 * dd;
                sd[(p + 1) * ss + p + 1] = s2 * aa - 2.0 * cs * bb + c2 * dd;
                sd[(p + 1) * ss + p] = cs * (dd - aa) + (c2 - s2) * bb;
            }
            let rots = &rot[p0..p1];
            for row in p1 + 1..n {
                let seg = &mut sd[row * ss + p0..row * ss + p1 + 1];
                let mut carry = seg[0];
                for (t, &(c, sn)) in rots.iter().enumerate() {
                    let y = seg[t + 1];
                    if c == 1.0 && sn == 0.0 {
                        seg[t] = carry;
                        carry = y;
                    } else {
                        seg[t] = c * carry + sn * y;
                        carry = c * y - sn * carry;
                    }
                }
                seg[p1 - p0] = carry;
            }
            p0 = p1;
        }
    }
}

/// x[start..n] ← L[start.., start..]⁻¹ x[start..n] (forward substitution on the trailing
/// block; entries before `start` are not read). Four columns per pass: the 4 × 4 diagonal
/// block is solved, then the rows below it take the four columns' contributions in one axpy
/// sweep.
#[inline(always)]
pub(crate) fn forward_solve_from(l: &Lower, x: &mut [f64], start: usize) {
    forward_solve_range(l, &mut x[..l.n], start);
}

/// Forward substitution with the block of rows and columns start..x.len() of L.
#[inline(always)]
fn forward_solve_range(l: &Lower, x: &mut [f64], start: usize) {
    let n = x.len();
    debug_assert!(n <= l.n);
    let mut c0 = start;
    while c0 < n {
        let c1 = (c0 + 4).min(n);
        for c in c0..c1 {
            let col = l.col(c);
            let xc = x[c] / col[0];
            x[c] = xc;
            for r in c + 1..c1 {
                x[r] -= col[r - c] * xc;
            }
        }
        if c1 - c0 == 4 {
            let (a, b, c, d) = (
                &l.col(c0)[4..],
                &l.col(c0 + 1)[3..],
                &l.col(c0 + 2)[2..],
                &l.col(c0 + 3)[1..],
            );
            let w = [x[c0], x[c0 + 1], x[c0 + 2], x[c0 + 3]];
            axpy4_sub(&mut x[c1..n], [a, b, c, d], w);
        } else {
            for c in c0..c1 {
                let xc = x[c];
                let col = &l.col(c)[c1 - c..];
                for (xr, lr) in x[c1..n].iter_mut().zip(col) {
                    *xr -= lr * xc;
                }
            }
        }
        c0 = c1;
    }
}

/// x ← L⁻¹x.
#[inline(always)]
pub(crate) fn forward_solve(l: &Lower, x: &mut [f64]) {
    forward_solve_from(l, x, 0);
}

/// x −= Σ_q w_q a_q entry by entry.
#[inline(always)]
fn axpy4_sub(x: &mut [f64], a: [&[f64]; 4], w: [f64; 4]) {
    let n = x.len();
    let mut cx = x.chunks_exact_mut(4);
    let (mut c0, mut c1, mut c2, mut c3) = (
        a[0][..n].chunks_exact(4),
        a[1][..n].chunks_exact(4),
        a[2][..n].chunks_exact(4),
        a[3][..n].chunks_exact(4),
    );
    for ((((xs, a0), a1), a2), a3) in (&mut cx)
        .zip(&mut c0)
        .zip(&mut c1)
        .zip(&mut c2)
        .zip(&mut c3)
    {
        for k in 0..4 {
            xs[k] -= (a0[k] * w[0] + a1[k] * w[1]) + (a2[k] * w[2] + a3[k] * w[3]);
        }
    }
    let t = n - n % 4;
    for j in t..n {
        x[j] -= (a[0][j] * w[0] + a[1][j] * w[1]) + (a[2][j] * w[2] + a[3][j] * w[3]);
    }
}

/// a·b summed from the far end (two 4-lane accumulators), the near remainder last: in a
/// back substitution the near entries are the ones solved last, so only the end of the
/// dependency chain waits for them.
#[inline(always)]
fn dot_rev<S: Simd>(s: S, a: &[f64], b: &[f64]) -> f64 {
    let m = a.len().min(b.len());
    let (a, b) = (&a[..m], &b[..m]);
    let (mut p, mut q) = (s.zero(), s.zero());
    let (mut ca, mut cb) = (a.rchunks_exact(8), b.rchunks_exact(8));
    for (x, y) in (&mut ca).zip(&mut cb) {
        p = s.madd(p, s.load(&x[4..]), s.load(&y[4..]));
        q = s.madd(q, s.load(x), s.load(y));
    }
    let mut sum = s.hsum(s.add(p, q));
    for (x, y) in ca.remainder().iter().zip(cb.remainder()).rev() {
        sum += x * y;
    }
    sum
}

/// The four dot products a_q·x (q = 0..3, each a_q at least as long as x), from the far end.
#[inline(always)]
fn dot4_rev<S: Simd>(s: S, a: [&[f64]; 4], x: &[f64]) -> [f64; 4] {
    let m = x.len();
    let a = [&a[0][..m], &a[1][..m], &a[2][..m], &a[3][..m]];
    let mut acc = [s.zero(); 4];
    let mut cx = x.rchunks_exact(4);
    let (mut c0, mut c1, mut c2, mut c3) = (
        a[0].rchunks_exact(4),
        a[1].rchunks_exact(4),
        a[2].rchunks_exact(4),
        a[3].rchunks_exact(4),
    );
    for ((((xs, a0), a1), a2), a3) in (&mut cx)
        .zip(&mut c0)
        .zip(&mut c1)
        .zip(&mut c2)
        .zip(&mut c3)
    {
        let xv = s.load(xs);
        acc[0] = s.madd(acc[0], s.load(a0), xv);
        acc[1] = s.madd(acc[1], s.load(a1), xv);
        acc[2] = s.madd(acc[2], s.load(a2), xv);
        acc[3] = s.madd(acc[3], s.load(a3), xv);
    }
    let t = m % 4;
    let mut d = [0.0; 4];
    for q in 0..4 {
        let mut sum = s.hsum(acc[q]);
        for j in (0..t).rev() {
            sum += a[q][j] * x[j];
        }
        d[q] = sum;
    }
    d
}

simd_kernel! {
    /// x ← L⁻ᵀx (back substitution: dot products down the columns). Four columns per pass
    /// from the bottom: their dot products with the solved part below share each load of x,
    /// then the 4 × 4 diagonal block is solved.
    pub(crate) fn backward_solve(l: &Lower, x: &mut [f64]) = backward_solve_g;
}

#[inline(always)]
fn backward_solve_g<S: Simd>(s: S, l: &Lower, x: &mut [f64]) {
    let n = l.n;
    let x = &mut x[..n];
    let mut c1 = n;
    while c1 > 0 {
        let c0 = c1.saturating_sub(4);
        let mut acc = [0.0; 4];
        if c1 - c0 == 4 {
            acc = dot4_rev(
                s,
                [
                    &l.col(c0)[4..],
                    &l.col(c0 + 1)[3..],
                    &l.col(c0 + 2)[2..],
                    &l.col(c0 + 3)[1..],
                ],
                &x[c1..],
            );
        } else {
            for c in c0..c1 {
                acc[c - c0] = dot_rev(s, &l.col(c)[c1 - c..], &x[c1..]);
            }
        }
        for c in (c0..c1).rev() {
            let col = l.col(c);
            let mut sum = acc[c - c0];
            for r in c + 1..c1 {
                sum += col[r - c] * x[r];
            }
            x[c] = (x[c] - sum) / col[0];
        }
        c1 = c0;
    }
}

simd_kernel! {
    /// X ← L⁻ᵀX for four right-hand sides stored interleaved, x[4r + k] = X_rk
    /// (`x.len()` ≥ 4 n): the four lanes hold the four right-hand sides, so one pass over L
    /// serves all of them with no horizontal sums. Four columns per pass from the bottom, the
    /// rows below them from the far end (two at a time, eight accumulators), then the 4 × 4
    /// diagonal block with one 4-lane division per column.
    pub(crate) fn backward_solve_x4(l: &Lower, x: &mut [f64]) = backward_solve_x4_g;
}

#[inline(always)]
fn backward_solve_x4_g<S: Simd>(s: S, l: &Lower, x: &mut [f64]) {
    let n = l.n;
    let x = &mut x[..4 * n];
    let mut c1 = n;
    while c1 > 0 {
        let c0 = c1.saturating_sub(4);
        let p = c1 - c0;
        let m = n - c1;
        let mut acc = [s.zero(); 4];
        let xs = &x[4 * c1..];
        if p == 4 {
            let k = [
                &l.col(c0)[4..][..m],
                &l.col(c0 + 1)[3..][..m],
                &l.col(c0 + 2)[2..][..m],
                &l.col(c0 + 3)[1..][..m],
            ];
            let mut acc2 = [s.zero(); 4];
            let mut cx = xs.rchunks_exact(8);
            let (mut i0, mut i1, mut i2, mut i3) = (
                k[0].rchunks_exact(2),
                k[1].rchunks_exact(2),
                k[2].rchunks_exact(2),
                k[3].rchunks_exact(2),
            );
            for ((((y, e0), e1), e2), e3) in (&mut cx)
                .zip(&mut i0)
                .zip(&mut i1)
                .zip(&mut i2)
                .zip(&mut i3)
            {
                let (y0, y1) = (s.load(y), s.load(&y[4..]));
                let e = [e0, e1, e2, e3];
                for q in 0..4 {
                    acc[q] = s.madd(acc[q], s.splat(e[q][0]), y0);
                    acc2[q] = s.madd(acc2[q], s.splat(e[q][1]), y1);
                }
            }
            for q in 0..4 {
                acc[q] = s.add(acc[q], acc2[q]);
            }
            if m % 2 == 1 {
                let y0 = s.load(xs);
                for q in 0..4 {
                    acc[q] = s.madd(acc[q], s.splat(k[q][0]), y0);
                }
            }
        } else {
            for (q, a) in acc.iter_mut().enumerate().take(p) {
                let col = &l.col(c0 + q)[p - q..][..m];
                for (e, y) in col.iter().zip(xs.chunks_exact(4)).rev() {
                    *a = s.madd(*a, s.splat(*e), s.load(y));
                }
            }
        }
        for c in (c0..c1).rev() {
            let col = l.col(c);
            let mut sum = acc[c - c0];
            for r in c + 1..c1 {
                sum = s.madd(sum, s.splat(col[r - c]), s.load(&x[4 * r..]));
            }
            let xc = s.load(&x[4 * c..]);
            s.store(s.div(s.sub(xc, sum), s.splat(col[0])), &mut x[4 * c..]);
        }
        c1 = c0;
    }
}

simd_kernel! {
    /// out = A v for the symmetric `a`, reading only its lower triangle. Four rows per pass:
    /// the rows' dot products with v and their transposed contributions (axpys into `out`)
    /// share each load of v and `out`.
    pub(crate) fn mat_vec(a: &Square, v: &[f64], out: &mut [f64]) = mat_vec_g;
}

#[inline(always)]
fn mat_vec_g<S: Simd>(s: S, a: &Square, v: &[f64], out: &mut [f64]) {
    mat_vec_leading(s, a, a.n, v, out);
}

/// out = A_k v over the leading k × k block (k ≤ n), reading only the lower triangle.
#[inline(always)]
fn mat_vec_leading<S: Simd>(s: S, a: &Square, n: usize, v: &[f64], out: &mut [f64]) {
    debug_assert!(n <= a.n);
    let (v, out) = (&v[..n], &mut out[..n]);
    out.iter_mut().for_each(|o| *o = 0.0);
    let mut i0 = 0;
    while i0 + 4 <= n {
        let r = [
            &a.lower(i0)[..i0],
            &a.lower(i0 + 1)[..i0],
            &a.lower(i0 + 2)[..i0],
            &a.lower(i0 + 3)[..i0],
        ];
        let w = [v[i0], v[i0 + 1], v[i0 + 2], v[i0 + 3]];
        let ws = [s.splat(w[0]), s.splat(w[1]), s.splat(w[2]), s.splat(w[3])];
        let mut acc = [s.zero(); 4];
        let (mut c0, mut c1, mut c2, mut c3) = (
            r[0].chunks_exact(4),
            r[1].chunks_exact(4),
            r[2].chunks_exact(4),
            r[3].chunks_exact(4),
        );
        let mut cv = v[..i0].chunks_exact(4);
        let mut co = out[..i0].chunks_exact_mut(4);
        for (((((a0, a1), a2), a3), x), o) in (&mut c0)
            .zip(&mut c1)
            .zip(&mut c2)
            .zip(&mut c3)
            .zip(&mut cv)
            .zip(&mut co)
        {
            let xv = s.load(x);
            let rv = [s.load(a0), s.load(a1), s.load(a2), s.load(a3)];
            for q in 0..4 {
                acc[q] = s.madd(acc[q], rv[q], xv);
            }
            let t01 = s.add(s.mul(rv[0], ws[0]), s.mul(rv[1], ws[1]));
            let t23 = s.add(s.mul(rv[2], ws[2]), s.mul(rv[3], ws[3]));
            let ov = s.load(o);
            s.store(s.add(ov, s.add(t01, t23)), o);
        }
        let mut d = [
            s.hsum(acc[0]),
            s.hsum(acc[1]),
            s.hsum(acc[2]),
            s.hsum(acc[3]),
        ];
        for j in i0 - i0 % 4..i0 {
            for q in 0..4 {
                d[q] += r[q][j] * v[j];
            }
            out[j] += (r[0][j] * w[0] + r[1][j] * w[1]) + (r[2][j] * w[2] + r[3][j] * w[3]);
        }
        // The 4 × 4 diagonal block.
        for q in 0..4 {
            let row = a.lower(i0 + q);
            for p in 0..q {
                let x = row[i0 + p];
                d[q] += x * w[p];
                d[p] += x * w[q];
            }
            d[q] += row[i0 + q] * w[q];
        }
        for q in 0..4 {
            out[i0 + q] += d[q];
        }
        i0 += 4;
    }
    for i in i0..n {
        let row = a.lower(i);
        let vi = v[i];
        let (off, diag) = row.split_at(i);
        let mut acc = dot_rev(s, off, &v[..i]) + diag[0] * vi;
        for (o, x) in out[..i].iter_mut().zip(off) {
            *o += x * vi;
        }
        acc += out[i];
        out[i] = acc;
    }
}

simd_kernel! {
    /// Σ_r x_r (A_rr x_r + 2 A[r, i..r]·x[i..r]) over rows r = i..n of the lower triangle of
    /// the symmetric `a`: the quadratic form xᵀAx of a vector x that is zero before index i.
    pub(crate) fn quad_form_from(a: &Square, x: &[f64], i: usize) -> f64 = quad_form_from_g;
}

#[inline(always)]
fn quad_form_from_g<S: Simd>(s: S, a: &Square, x: &[f64], i: usize) -> f64 {
    let n = a.n;
    let mut p = 0.0;
    let mut r = i;
    while r + 4 <= n {
        let rows = [
            &a.lower(r)[i..r],
            &a.lower(r + 1)[i..r],
            &a.lower(r + 2)[i..r],
            &a.lower(r + 3)[i..r],
        ];
        let mut d = dot4_rev(s, rows, &x[i..r]);
        // The 4 × 4 diagonal block.
        for q in 0..4 {
            let row = a.lower(r + q);
            for t in 0..q {
                d[q] += row[r + t] * x[r + t];
            }
        }
        for q in 0..4 {
            let xr = x[r + q];
            p += xr * (a.lower(r + q)[r + q] * xr + 2.0 * d[q]);
        }
        r += 4;
    }
    for r in r..n {
        let row = a.lower(r);
        let xr = x[r];
        p += xr * (row[r] * xr + 2.0 * dot_rev(s, &row[i..r], &x[i..r]));
    }
    p
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::lanes::Portable;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A well-conditioned factor (unit-ish diagonal, small off-diagonal) and a symmetric Σ̃.
    fn random_pair(n: usize, seed: u64) -> (Lower, Square) {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        let (mut l, mut a) = (Lower::default(), Square::default());
        for i in 0..n {
            l.grow(n);
            a.grow(n);
            for c in 0..i {
                l.set(i, c, r.random_range(-0.5..0.5) / (n as f64).sqrt());
                a.lower_mut(i)[c] = r.random_range(-0.5..0.5) / (n as f64).sqrt();
            }
            l.set(i, i, r.random_range(0.5..1.5));
            a.lower_mut(i)[i] = r.random_range(1.0..2.0);
        }
        (l, a)
    }

    fn vector(n: usize, seed: u64) -> Vec<f64> {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| r.random_range(-1.0..1.0)).collect()
    }

    fn assert_near(a: &[f64], b: &[f64], tol: f64, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                (x - y).abs() <= tol * (1.0 + y.abs()),
                "{what}[{i}]: {x} vs {y}"
            );
        }
    }

    const SIZES: [usize; 10] = [1, 2, 3, 4, 5, 7, 8, 13, 37, 66];

    /// Every kernel written over `Simd` gives the same bits through the AVX2 lanes (when the
    /// CPU has them) as through the portable ones, and matches a naive loop to rounding.
    #[test]
    fn the_simd_kernels_agree_bit_for_bit_across_lanes_and_with_naive_loops() {
        #[cfg(target_arch = "x86_64")]
        let avx2 = crate::gp::lanes::Avx2::detect();
        for (t, n) in SIZES.into_iter().enumerate() {
            let (l, a) = random_pair(n, 10 + t as u64);
            let lf = l.to_row_major();
            let v = vector(n, 100 + t as u64);
            // Back substitution, one right-hand side.
            let mut want = v.clone();
            for i in (0..n).rev() {
                let s: f64 = (i + 1..n).map(|j| lf[j * n + i] * want[j]).sum();
                want[i] = (want[i] - s) / lf[i * n + i];
            }
            let mut got = v.clone();
            backward_solve_g(Portable, &l, &mut got);
            assert_near(&got, &want, 1e-12, "backward_solve");
            let mut dispatched = v.clone();
            backward_solve(&l, &mut dispatched);
            assert_eq!(dispatched, got, "backward_solve, n {n}");
            // Four interleaved right-hand sides: lane k is v scaled by k + 1.
            let mut x4: Vec<f64> = (0..4 * n).map(|q| v[q / 4] * (q % 4 + 1) as f64).collect();
            let mut p4 = x4.clone();
            backward_solve_x4_g(Portable, &l, &mut p4);
            backward_solve_x4(&l, &mut x4);
            assert_eq!(x4, p4, "backward_solve_x4, n {n}");
            for k in 0..4 {
                let lane: Vec<f64> = (0..n).map(|i| p4[4 * i + k]).collect();
                let scaled: Vec<f64> = want.iter().map(|w| w * (k + 1) as f64).collect();
                assert_near(&lane, &scaled, 1e-12, "backward_solve_x4");
            }
            // Forward substitution from every start.
            for start in [0, n / 2, n - 1] {
                let mut want = v.clone();
                for i in start..n {
                    let s: f64 = (start..i).map(|j| lf[i * n + j] * want[j]).sum();
                    want[i] = (want[i] - s) / lf[i * n + i];
                }
                let mut got = v.clone();
                forward_solve_from(&l, &mut got, start);
                assert_near(&got[start..], &want[start..], 1e-12, "forward_solve_from");
            }
            // Symmetric products and the quadratic form.
            let want: Vec<f64> = (0..n)
                .map(|i| (0..n).map(|j| a.at(i, j) * v[j]).sum())
                .collect();
            let mut got = vec![0.0; n];
            mat_vec_g(Portable, &a, &v, &mut got);
            assert_near(&got, &want, 1e-12, "mat_vec");
            let mut dispatched = vec![0.0; n];
            mat_vec(&a, &v, &mut dispatched);
            assert_eq!(dispatched, got, "mat_vec, n {n}");
            for i in [0, n / 3, n - 1] {
                let x: Vec<f64> = (0..n).map(|j| if j < i { 0.0 } else { v[j] }).collect();
                let want: f64 = (0..n)
                    .map(|p| (0..n).map(|q| x[p] * a.at(p, q) * x[q]).sum::<f64>())
                    .sum();
                let got = quad_form_from_g(Portable, &a, &x, i);
                assert_near(&[got], &[want], 1e-12, "quad_form_from");
                assert_eq!(quad_form_from(&a, &x, i), got, "quad_form_from, n {n}");
            }
            #[cfg(target_arch = "x86_64")]
            if let Some(s) = avx2 {
                // The AVX2 instantiations called directly (outside an AVX2 function).
                let mut p = v.clone();
                backward_solve_g(s, &l, &mut p);
                let mut q = v.clone();
                backward_solve_g(Portable, &l, &mut q);
                assert_eq!(p, q, "backward_solve_g, n {n}");
                let (mut p, mut q) = (vec![0.0; n], vec![0.0; n]);
                mat_vec_g(s, &a, &v, &mut p);
                mat_vec_g(Portable, &a, &v, &mut q);
                assert_eq!(p, q, "mat_vec_g, n {n}");
            }
        }
    }

    /// Deleting row and column idx of a factor of K gives a factor of K without them, and
    /// the deleted BV's rotated row completes it: [L_r 0; l_rᵀ l_ii] is a factor of K with
    /// BV idx moved last.
    #[test]
    fn deleting_a_row_of_the_factor_gives_a_factor_of_the_reduced_matrix() {
        for (t, n) in [2usize, 3, 9, 20, 41].into_iter().enumerate() {
            let (l, _) = random_pair(n, 50 + t as u64);
            let lf = l.to_row_major();
            let k: Vec<f64> = (0..n * n)
                .map(|q| {
                    let (i, j) = (q / n, q % n);
                    (0..n).map(|c| lf[i * n + c] * lf[j * n + c]).sum()
                })
                .collect();
            for idx in [0, n / 2, n - 1] {
                let mut d = l.clone();
                let mut last = vec![0.0; n];
                let mut rot = vec![(1.0, 0.0); n];
                d.delete_row(idx, &mut last, &mut rot);
                assert_eq!(d.n(), n - 1);
                let df = d.to_row_major();
                let keep: Vec<usize> = (0..n).filter(|&j| j != idx).collect();
                let scale = k.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
                for (a, &i) in keep.iter().enumerate() {
                    for (b, &j) in keep.iter().enumerate() {
                        let llt: f64 = (0..n - 1)
                            .map(|c| df[a * (n - 1) + c] * df[b * (n - 1) + c])
                            .sum();
                        assert!(
                            (llt - k[i * n + j]).abs() <= 1e-13 * scale,
                            "n {n} idx {idx}"
                        );
                    }
                    let cross: f64 = (0..n - 1).map(|c| df[a * (n - 1) + c] * last[c]).sum();
                    assert!((cross - k[i * n + idx]).abs() <= 1e-13 * scale);
                }
                let own: f64 = last.iter().map(|v| v * v).sum();
                assert!((own - k[idx * n + idx]).abs() <= 1e-13 * scale);
                assert!((0..n - 1).all(|c| d.diag(c) > 0.0));
            }
        }
    }

    /// The blocked application of a rotation sequence to Σ̃ does the same operations, in the
    /// same order, as applying the rotations one at a time.
    #[test]
    fn the_blocked_rotation_sequence_equals_one_rotation_at_a_time() {
        for (t, n) in [2usize, 5, 9, 17, 40].into_iter().enumerate() {
            let (_, a) = random_pair(n, 70 + t as u64);
            let mut r = ChaCha8Rng::seed_from_u64(80 + t as u64);
            let rot: Vec<(f64, f64)> = (0..n)
                .map(|p| {
                    if p % 7 == 3 {
                        (1.0, 0.0)
                    } else {
                        let th: f64 = r.random_range(-3.0..3.0);
                        (th.cos(), th.sin())
                    }
                })
                .collect();
            for idx in [0, 1, n / 2, n - 1] {
                let mut blocked = a.clone();
                blocked.rotate_sequence(idx, &rot[..n - 1]);
                let mut single = a.clone();
                let ss = single.stride;
                let sd = &mut single.data;
                for p in idx..n - 1 {
                    let (c, sn) = rot[p];
                    if c == 1.0 && sn == 0.0 {
                        continue;
                    }
                    for j in 0..p {
                        let (x, y) = (sd[p * ss + j], sd[(p + 1) * ss + j]);
                        sd[p * ss + j] = c * x + sn * y;
                        sd[(p + 1) * ss + j] = c * y - sn * x;
                    }
                    for row in p + 2..n {
                        let (x, y) = (sd[row * ss + p], sd[row * ss + p + 1]);
                        sd[row * ss + p] = c * x + sn * y;
                        sd[row * ss + p + 1] = c * y - sn * x;
                    }
                    let (aa, bb, dd) = (
                        sd[p * ss + p],
                        sd[(p + 1) * ss + p],
                        sd[(p + 1) * ss + p + 1],
                    );
                    let (c2, s2, cs) = (c * c, sn * sn, c * sn);
                    sd[p * ss + p] = c2 * aa + 2.0 * cs * bb + s2 * dd;
                    sd[(p + 1) * ss + p + 1] = s2 * aa - 2.0 * cs * bb + c2 * dd;
                    sd[(p + 1) * ss + p] = cs * (dd - aa) + (c2 - s2) * bb;
                }
                for i in 0..n {
                    assert_eq!(blocked.lower(i), single.lower(i), "n {n} idx {idx} row {i}");
                }
            }
        }
    }
}
