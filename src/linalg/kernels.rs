//! The two small dense kernels under the one-pass alignment fits: the lower triangle of a Gram
//! matrix `YᵀY` ([`gram_lower_add`]) and a centred affine row-block product `b + (X − c) W`
//! ([`rows_times_set`]), for
//! cache-resident blocks of a few hundred rows with tens of columns.
//!
//! # Why not faer here
//!
//! faer's products are built for large operands; on a 512 × 60 block its triangular product
//! ran at about half the rate of its own full product over long operands, so the moments pass
//! was bound by dispatch and packing, not by arithmetic. These kernels work straight on the
//! row-major block with no packing: a register tile of 6 × 8 accumulators (12 AVX2 registers,
//! enough independent fused multiply-adds to hide their latency), fed by 2 vector loads and 6
//! broadcasts per step.
//!
//! # Layout contract
//!
//! Row-major operands with explicit strides, **padded** so that the tiles never read past a
//! row: a Gram block of `d` columns needs a row stride of at least [`gram_stride`]`(d)`, and
//! the matrix `W` of a row product a stride of at least `round_up(d_out, 8)`. Padding values
//! must be finite (callers use zeros); they only reach entries outside the result.
//!
//! # Instruction sets
//!
//! On a CPU with AVX-512F (checked at run time; `MANTRA_NO_AVX512` set in the environment
//! turns it off, see [`avx512_enabled`]) both kernels run 512-bit tiles: the row product
//! 12 rows × 16 columns, the Gram 6 × 16, so each broadcast feeds twice the multiply-adds.
//! They add the same products in the same order with the same fused multiply-adds as the
//! AVX2 tiles, so their results are the same bit for bit (over the Gram's lower triangle),
//! which tests check. Measured side by side with `align_bench` on 2026-12-24 (AMD EPYC,
//! Zen 5, 2 cores), seven alternating pairs of runs: the transfer of 200k × 32 → 28 rows took
//! 6.0–8.9 ms (median 7.9) against 7.0–14.7 ms (median 12.6) with `MANTRA_NO_AVX512=1`.
//!
//! Without AVX2 and FMA (checked at run time) the same loops run in plain Rust: same results
//! up to the order of the additions.

/// Rows of a Gram tile.
const TILE_ROWS: usize = 6;
/// Columns of a tile: two AVX2 vectors of four f64.
const TILE_COLS: usize = 8;

fn round_up(x: usize, m: usize) -> usize {
    x.div_ceil(m) * m
}

/// The smallest row stride of a `d`-column Gram block (and the column count of its
/// accumulator): every tile of [`gram_lower_add`] then stays inside a row.
pub fn gram_stride(d: usize) -> usize {
    round_up(d, TILE_ROWS).max(round_up(d, TILE_COLS))
}

/// The smallest row stride of the matrix `W` (`d_in × d_out`) of [`rows_times_set`], and the
/// smallest length of its padded bias.
pub fn rows_times_w_stride(d_out: usize) -> usize {
    round_up(d_out, TILE_COLS)
}

/// `acc[a, b] += Σ_k y[k, a] · y[k, b]` for every `0 ≤ b ≤ a < d` (the lower triangle), over the
/// `n` rows of `y` (row stride `stride ≥ gram_stride(d)`). `acc` is row-major with
/// `gram_stride(d)` rows and columns; entries above the diagonal or past `d` may also change
/// and mean nothing.
///
/// `ahead` names memory the caller reads next (the raw rows of its next block): its cache
/// lines are prefetched a share at a time while the kernel computes, so that block's reads
/// from memory overlap this block's arithmetic instead of following it.
pub fn gram_lower_add(
    y: &[f64],
    n: usize,
    stride: usize,
    d: usize,
    acc: &mut [f64],
    ahead: &[&[f64]],
) {
    let s = gram_stride(d);
    assert!(stride >= s, "row stride {stride} below {s}");
    assert!(y.len() >= n * stride, "block shorter than n rows");
    assert!(acc.len() >= s * s, "accumulator too small");
    if n == 0 || d == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if avx512_enabled() {
        // SAFETY: AVX-512F is present (checked by `avx512_enabled`), and the asserts above give
        // every read `y[k * stride + c]` with `k < n`, `c < s ≤ stride` and every access
        // `acc[a * s + b]` with `a, b < s` inside the slices (lanes at `s` or past are masked).
        unsafe { avx512::gram_lower_add(y, n, stride, d, acc, ahead) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: AVX2 and FMA are present (checked above), and the asserts above give every
        // read `y[k * stride + c]` with `k < n`, `c < s ≤ stride` and every access
        // `acc[a * s + b]` with `a, b < s` inside the slices.
        unsafe { avx2::gram_lower_add(y, n, stride, d, acc, ahead) };
        return;
    }
    gram_lower_add_portable(y, n, stride, d, acc);
}

/// The portable loops of [`gram_lower_add`] (also its reference in tests).
pub fn gram_lower_add_portable(y: &[f64], n: usize, stride: usize, d: usize, acc: &mut [f64]) {
    let s = gram_stride(d);
    for row in y[..n * stride].chunks_exact(stride) {
        for a in 0..d {
            let ya = row[a];
            for (o, yb) in acc[a * s..a * s + a + 1].iter_mut().zip(&row[..=a]) {
                *o += ya * yb;
            }
        }
    }
}

/// `out[k, j] = bias[j] + Σ_i (y[k, i] − centre[i]) · w[i, j]` for `k < n`, `j < d_out`: `y` is
/// `n × d_in` (row stride `y_stride ≥ d_in`), `centre` has at least `d_in` entries, `w` is
/// `d_in × d_out` (row stride
/// `w_stride ≥ round_up(d_out, 8)`, padding finite), `bias` has at least `round_up(d_out, 8)`
/// entries (padding finite), `out` is `n × d_out` with row stride `out_stride ≥ d_out` (only
/// its first `d_out` columns are written, each once: the output is never read). `ahead` is
/// prefetched while the kernel runs, as in [`gram_lower_add`].
///
/// The centre is subtracted in registers as each value is broadcast, so a large common offset of
/// the rows never enters the product and no centred copy of the block is written: `y − c` is
/// rounded exactly as a separate centring pass would round it, so the result is the same.
#[allow(clippy::too_many_arguments)]
pub fn rows_times_set(
    y: &[f64],
    n: usize,
    y_stride: usize,
    d_in: usize,
    centre: &[f64],
    w: &[f64],
    w_stride: usize,
    bias: &[f64],
    d_out: usize,
    out: &mut [f64],
    out_stride: usize,
    ahead: &[&[f64]],
) {
    assert!(
        y_stride >= d_in && out_stride >= d_out,
        "strides below widths"
    );
    assert!(
        w_stride >= rows_times_w_stride(d_out),
        "W stride below round_up(d_out, 8)"
    );
    assert!(w.len() >= d_in * w_stride, "W shorter than d_in rows");
    assert!(centre.len() >= d_in, "centre shorter than d_in");
    assert!(
        bias.len() >= rows_times_w_stride(d_out),
        "bias shorter than round_up(d_out, 8)"
    );
    if n == 0 || d_out == 0 {
        return;
    }
    assert!(
        y.len() >= (n - 1) * y_stride + d_in,
        "block shorter than n rows"
    );
    assert!(
        out.len() >= (n - 1) * out_stride + d_out,
        "output shorter than n rows"
    );
    #[cfg(target_arch = "x86_64")]
    if avx512_enabled() {
        // SAFETY: AVX-512F is present (checked by `avx512_enabled`). Reads of `y` are at
        // `k * y_stride + i` with `k < n`, `i < d_in`; reads of `w` at `i * w_stride + c` and
        // of `bias` at `c` with `c < d_out` (the lanes past `d_out` are masked off, so they
        // are never read), of `centre` at `i`; writes of `out` (masked the same way) at
        // `k * out_stride + j` with `j < d_out`. The asserts above put all of them inside the
        // slices.
        unsafe {
            avx512::rows_times_set(
                y, n, y_stride, d_in, centre, w, w_stride, bias, d_out, out, out_stride, ahead,
            )
        };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: AVX2 and FMA are present (checked above). Reads of `y` are at
        // `k * y_stride + i` with `k < n`, `i < d_in`; reads of `w` at `i * w_stride + c` with
        // `c < round_up(d_out, 8) ≤ w_stride`, of `centre` at `i` and of `bias` at `c`; writes
        // of `out` at
        // `k * out_stride + j` with `j < d_out` (a partial last tile goes through a local
        // array). The asserts above put all of them inside the slices.
        unsafe {
            avx2::rows_times_set(
                y, n, y_stride, d_in, centre, w, w_stride, bias, d_out, out, out_stride, ahead,
            )
        };
        return;
    }
    rows_times_set_portable(
        y, n, y_stride, d_in, centre, w, w_stride, bias, d_out, out, out_stride,
    );
}

/// The portable loops of [`rows_times_set`] (also its reference in tests).
#[allow(clippy::too_many_arguments)]
pub fn rows_times_set_portable(
    y: &[f64],
    n: usize,
    y_stride: usize,
    d_in: usize,
    centre: &[f64],
    w: &[f64],
    w_stride: usize,
    bias: &[f64],
    d_out: usize,
    out: &mut [f64],
    out_stride: usize,
) {
    for k in 0..n {
        let yr = &y[k * y_stride..k * y_stride + d_in];
        let orow = &mut out[k * out_stride..k * out_stride + d_out];
        orow.copy_from_slice(&bias[..d_out]);
        for (i, (yi, ci)) in yr.iter().zip(centre).enumerate() {
            let yc = yi - ci;
            for (o, wv) in orow.iter_mut().zip(&w[i * w_stride..i * w_stride + d_out]) {
                *o += yc * wv;
            }
        }
    }
}

/// Whether the alignment passes run their AVX-512 builds ([`rows_times_set`],
/// [`gram_lower_add`], and the moments pass's block centring and skewness power sums): the
/// CPU has AVX-512F and the environment variable `MANTRA_NO_AVX512` is unset (set, it selects
/// the AVX2 builds instead, for a side-by-side measurement or a CPU that slows its clock for
/// 512-bit work). Read once. Each AVX-512 build gives the AVX2 build's results bit for bit.
#[cfg(target_arch = "x86_64")]
pub fn avx512_enabled() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::env::var_os("MANTRA_NO_AVX512").is_none()
    })
}

/// Without x86-64 there is no AVX-512 kernel.
#[cfg(not(target_arch = "x86_64"))]
pub fn avx512_enabled() -> bool {
    false
}

/// Rows of a Gram sub-block. Both Gram kernels sum each entry over one sub-block at a time
/// (in row order, from zero) and then add it to the accumulator, which is what makes their
/// results agree bit for bit; a sub-block also stays in L1 across the tiles that read it.
const GRAM_SUB_ROWS: usize = 48;

/// The loop skeletons and the prefetch schedule shared by the AVX2 and AVX-512 kernels.
#[cfg(target_arch = "x86_64")]
mod schedule {
    use super::{GRAM_SUB_ROWS, TILE_ROWS};
    use std::arch::x86_64::{_MM_HINT_T1, _mm_prefetch};

    /// Tiles of `cols` columns a Gram kernel visits over `n` rows of `d` columns: per
    /// sub-block, for rows a0..a0 + 6, every column block starting below min(d, a0 + 6). The
    /// prefetches of `ahead` are spread evenly over all visits, a few lines each, so the memory
    /// system is never handed more than it can keep in flight.
    pub(super) fn gram_tile_visits(n: usize, d: usize, cols: usize) -> usize {
        let per_block: usize = (0..d)
            .step_by(TILE_ROWS)
            .map(|a0| (0..d.min(a0 + TILE_ROWS)).step_by(cols).count())
            .sum();
        n.div_ceil(GRAM_SUB_ROWS) * per_block
    }

    /// Prefetches share `part` of `parts` of the cache lines of `ahead` (taken as one run).
    pub(super) fn prefetch_share(ahead: &[&[f64]], part: usize, parts: usize) {
        const LINE: usize = 8; // f64 per 64-byte cache line
        let total: usize = ahead.iter().map(|a| a.len().div_ceil(LINE)).sum();
        let (from, to) = (part * total / parts, (part + 1) * total / parts);
        let mut base = 0;
        for a in ahead {
            let lines = a.len().div_ceil(LINE);
            for line in from.max(base)..to.min(base + lines) {
                let p = a[(line - base) * LINE..].as_ptr();
                // SAFETY: a prefetch is a hint that never faults, and `p` points into `a`.
                unsafe { _mm_prefetch::<_MM_HINT_T1>(p.cast()) };
            }
            base += lines;
        }
    }

    /// The row loop of a row product: `tile(k0, true)` for each tile of `rows` rows starting
    /// at k0 (after prefetching that tile's share of `ahead`), then `tile(k0, false)` for each
    /// single row left over.
    #[inline(always)]
    pub(super) fn row_tiles(
        n: usize,
        rows: usize,
        ahead: &[&[f64]],
        mut tile: impl FnMut(usize, bool),
    ) {
        let parts = n / rows;
        let mut k0 = 0;
        while k0 + rows <= n {
            prefetch_share(ahead, k0 / rows, parts);
            tile(k0, true);
            k0 += rows;
        }
        while k0 < n {
            tile(k0, false);
            k0 += 1;
        }
    }
}

/// The AVX-512 affine row product: a register tile of 12 rows × 16 columns (24 of the 32
/// vector registers), fed by 2 vector loads of `W` and 12 broadcasts per step, twice the
/// multiply-adds per broadcast of the AVX2 tile. Columns past `d_out` are masked, so `W`,
/// the bias and the output are never touched there.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::schedule::{gram_tile_visits, prefetch_share, row_tiles};
    use std::arch::x86_64::*;

    /// Rows of a row-product tile.
    const ROWS: usize = 12;
    /// f64 lanes of one vector.
    const LANES: usize = 8;

    /// See [`super::gram_lower_add`]; the caller has checked the feature and the bounds.
    /// The tiles are 6 rows × 16 columns, so each broadcast feeds two multiply-adds. Every
    /// entry of the lower triangle is summed as the AVX2 kernel sums it (per sub-block of 48
    /// rows, in row order, then added to `acc`), so the two agree bit for bit there; the
    /// wider tiles also fill more entries above the diagonal, which mean nothing.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn gram_lower_add(
        y: &[f64],
        n: usize,
        stride: usize,
        d: usize,
        acc: &mut [f64],
        ahead: &[&[f64]],
    ) {
        use super::{GRAM_SUB_ROWS, TILE_ROWS, gram_stride};
        const COLS: usize = 2 * LANES;
        let s = gram_stride(d);
        let yp = y.as_ptr();
        let ap = acc.as_mut_ptr();
        let visits = gram_tile_visits(n, d, COLS);
        let mut visit = 0;
        let mut k0 = 0;
        while k0 < n {
            let kn = GRAM_SUB_ROWS.min(n - k0);
            let mut a0 = 0;
            while a0 < d {
                let mut b0 = 0;
                while b0 < d && b0 < a0 + TILE_ROWS {
                    prefetch_share(ahead, visit, visits);
                    visit += 1;
                    let mask = [lanes_below(b0, s), lanes_below(b0 + LANES, s)];
                    // SAFETY (all pointer arithmetic below): k < n and a0 + r < s, and the
                    // lanes read from `y` and read or written in `acc` are masked to columns
                    // < s, which the caller's asserts bound inside them. The second half's
                    // pointer may point past them (wrapping_add) only when all its lanes are
                    // masked off, and masked-off lanes are never accessed.
                    unsafe {
                        let mut c = [[_mm512_setzero_pd(); 2]; TILE_ROWS];
                        for k in k0..k0 + kn {
                            let row = yp.add(k * stride);
                            let v0 = _mm512_maskz_loadu_pd(mask[0], row.wrapping_add(b0));
                            let v1 = _mm512_maskz_loadu_pd(mask[1], row.wrapping_add(b0 + LANES));
                            for (r, cr) in c.iter_mut().enumerate() {
                                let sa = _mm512_set1_pd(*row.add(a0 + r));
                                cr[0] = _mm512_fmadd_pd(sa, v0, cr[0]);
                                cr[1] = _mm512_fmadd_pd(sa, v1, cr[1]);
                            }
                        }
                        for (r, cr) in c.iter().enumerate() {
                            for h in 0..2 {
                                let dst = ap.wrapping_add((a0 + r) * s + b0 + h * LANES);
                                let sum = _mm512_add_pd(_mm512_maskz_loadu_pd(mask[h], dst), cr[h]);
                                _mm512_mask_storeu_pd(dst, mask[h], sum);
                            }
                        }
                    }
                    b0 += COLS;
                }
                a0 += TILE_ROWS;
            }
            k0 += kn;
        }
    }

    /// See [`super::rows_times_set`]; the caller has checked the feature and the bounds.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn rows_times_set(
        y: &[f64],
        n: usize,
        y_stride: usize,
        d_in: usize,
        centre: &[f64],
        w: &[f64],
        w_stride: usize,
        bias: &[f64],
        d_out: usize,
        out: &mut [f64],
        out_stride: usize,
        ahead: &[&[f64]],
    ) {
        row_tiles(n, ROWS, ahead, |k0, full| {
            // SAFETY: as for `tiles`; `row_tiles` gives k0 + ROWS ≤ n for a full tile and
            // k0 + 1 ≤ n for a single row.
            unsafe {
                if full {
                    tiles::<ROWS>(
                        k0, y, y_stride, d_in, centre, w, w_stride, bias, d_out, out, out_stride,
                    )
                } else {
                    tiles::<1>(
                        k0, y, y_stride, d_in, centre, w, w_stride, bias, d_out, out, out_stride,
                    )
                }
            }
        });
    }

    /// The mask of the lanes `j0..j0 + 8` that fall below `d_out`.
    #[inline(always)]
    fn lanes_below(j0: usize, d_out: usize) -> __mmask8 {
        let live = d_out.saturating_sub(j0).min(LANES);
        ((1u32 << live) - 1) as __mmask8
    }

    /// Rows `k0..k0 + R` of the output: column blocks of 16 while more than 8 columns are
    /// left, then one of 8.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    unsafe fn tiles<const R: usize>(
        k0: usize,
        y: &[f64],
        y_stride: usize,
        d_in: usize,
        centre: &[f64],
        w: &[f64],
        w_stride: usize,
        bias: &[f64],
        d_out: usize,
        out: &mut [f64],
        out_stride: usize,
    ) {
        let mut j0 = 0;
        while j0 < d_out {
            // SAFETY: forwarded from the caller; j0 < d_out.
            unsafe {
                if d_out - j0 > LANES {
                    tile::<R, 2>(
                        k0, j0, y, y_stride, d_in, centre, w, w_stride, bias, d_out, out,
                        out_stride,
                    );
                } else {
                    tile::<R, 1>(
                        k0, j0, y, y_stride, d_in, centre, w, w_stride, bias, d_out, out,
                        out_stride,
                    );
                }
            }
            j0 += 2 * LANES;
        }
    }

    /// Rows `k0..k0 + R`, columns `j0..j0 + 8 H` (masked at `d_out`).
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn tile<const R: usize, const H: usize>(
        k0: usize,
        j0: usize,
        y: &[f64],
        y_stride: usize,
        d_in: usize,
        centre: &[f64],
        w: &[f64],
        w_stride: usize,
        bias: &[f64],
        d_out: usize,
        out: &mut [f64],
        out_stride: usize,
    ) {
        let (yp, cp, wp, op) = (y.as_ptr(), centre.as_ptr(), w.as_ptr(), out.as_mut_ptr());
        let mut mask = [0 as __mmask8; H];
        for (h, m) in mask.iter_mut().enumerate() {
            *m = lanes_below(j0 + h * LANES, d_out);
        }
        // SAFETY: rows k0..k0+R < n, i < d_in ≤ centre.len(); every access of `w`, `bias` and
        // `out` is masked to columns < d_out, which the caller's asserts put inside them.
        unsafe {
            let mut b = [_mm512_setzero_pd(); H];
            for h in 0..H {
                b[h] = _mm512_maskz_loadu_pd(mask[h], bias.as_ptr().add(j0 + h * LANES));
            }
            let mut c = [b; R];
            for i in 0..d_in {
                let wr = wp.add(i * w_stride + j0);
                let mut v = [_mm512_setzero_pd(); H];
                for h in 0..H {
                    v[h] = _mm512_maskz_loadu_pd(mask[h], wr.add(h * LANES));
                }
                let ci = _mm512_set1_pd(*cp.add(i));
                for (r, cr) in c.iter_mut().enumerate() {
                    let yv = _mm512_set1_pd(*yp.add((k0 + r) * y_stride + i));
                    let sy = _mm512_sub_pd(yv, ci);
                    for h in 0..H {
                        cr[h] = _mm512_fmadd_pd(sy, v[h], cr[h]);
                    }
                }
            }
            for (r, cr) in c.iter().enumerate() {
                let dst = op.add((k0 + r) * out_stride + j0);
                for h in 0..H {
                    _mm512_mask_storeu_pd(dst.add(h * LANES), mask[h], cr[h]);
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::schedule::{gram_tile_visits, prefetch_share, row_tiles};
    use super::{GRAM_SUB_ROWS, TILE_COLS, TILE_ROWS, gram_stride};
    use std::arch::x86_64::*;

    /// See [`super::gram_lower_add`]; the caller has checked the features and the bounds.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn gram_lower_add(
        y: &[f64],
        n: usize,
        stride: usize,
        d: usize,
        acc: &mut [f64],
        ahead: &[&[f64]],
    ) {
        let s = gram_stride(d);
        let yp = y.as_ptr();
        let ap = acc.as_mut_ptr();
        // Tiles touching the lower triangle: for rows a0..a0+6, every b0 ≤ a0 + 5.
        let visits = gram_tile_visits(n, d, TILE_COLS);
        let mut visit = 0;
        let mut k0 = 0;
        while k0 < n {
            let kn = GRAM_SUB_ROWS.min(n - k0);
            let mut a0 = 0;
            while a0 < d {
                let mut b0 = 0;
                while b0 < d && b0 < a0 + TILE_ROWS {
                    prefetch_share(ahead, visit, visits);
                    visit += 1;
                    // SAFETY (all pointer arithmetic below): k < n, a0 + r < s, b0 + 8 ≤ s,
                    // which the caller's asserts bound inside `y` and `acc`.
                    unsafe {
                        let mut c = [[_mm256_setzero_pd(); 2]; TILE_ROWS];
                        for k in k0..k0 + kn {
                            let row = yp.add(k * stride);
                            let v0 = _mm256_loadu_pd(row.add(b0));
                            let v1 = _mm256_loadu_pd(row.add(b0 + 4));
                            for (r, cr) in c.iter_mut().enumerate() {
                                let sa = _mm256_broadcast_sd(&*row.add(a0 + r));
                                cr[0] = _mm256_fmadd_pd(sa, v0, cr[0]);
                                cr[1] = _mm256_fmadd_pd(sa, v1, cr[1]);
                            }
                        }
                        for (r, cr) in c.iter().enumerate() {
                            let dst = ap.add((a0 + r) * s + b0);
                            _mm256_storeu_pd(dst, _mm256_add_pd(_mm256_loadu_pd(dst), cr[0]));
                            let dst = dst.add(4);
                            _mm256_storeu_pd(dst, _mm256_add_pd(_mm256_loadu_pd(dst), cr[1]));
                        }
                    }
                    b0 += TILE_COLS;
                }
                a0 += TILE_ROWS;
            }
            k0 += kn;
        }
    }

    /// See [`super::rows_times_set`]; the caller has checked the features and the bounds.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn rows_times_set(
        y: &[f64],
        n: usize,
        y_stride: usize,
        d_in: usize,
        centre: &[f64],
        w: &[f64],
        w_stride: usize,
        bias: &[f64],
        d_out: usize,
        out: &mut [f64],
        out_stride: usize,
        ahead: &[&[f64]],
    ) {
        row_tiles(n, TILE_ROWS, ahead, |k0, full| {
            // SAFETY: as for `tile`; `row_tiles` gives k0 + 6 ≤ n for a full tile and
            // k0 + 1 ≤ n for a single row.
            unsafe {
                if full {
                    tile::<TILE_ROWS>(
                        k0, y, y_stride, d_in, centre, w, w_stride, bias, d_out, out, out_stride,
                    )
                } else {
                    tile::<1>(
                        k0, y, y_stride, d_in, centre, w, w_stride, bias, d_out, out, out_stride,
                    )
                }
            }
        });
    }

    /// Rows `k0..k0 + R` of the output, every column block.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile<const R: usize>(
        k0: usize,
        y: &[f64],
        y_stride: usize,
        d_in: usize,
        centre: &[f64],
        w: &[f64],
        w_stride: usize,
        bias: &[f64],
        d_out: usize,
        out: &mut [f64],
        out_stride: usize,
    ) {
        let (yp, cp, wp, op) = (y.as_ptr(), centre.as_ptr(), w.as_ptr(), out.as_mut_ptr());
        let mut j0 = 0;
        while j0 < d_out {
            // SAFETY: rows k0..k0+R < n, i < d_in ≤ centre.len(), j0 + 8 ≤ w_stride; output writes below
            // stay at columns < d_out of rows < n.
            unsafe {
                let b0 = _mm256_loadu_pd(bias.as_ptr().add(j0));
                let b1 = _mm256_loadu_pd(bias.as_ptr().add(j0 + 4));
                let mut c = [[b0, b1]; R];
                for i in 0..d_in {
                    let wr = wp.add(i * w_stride + j0);
                    let v0 = _mm256_loadu_pd(wr);
                    let v1 = _mm256_loadu_pd(wr.add(4));
                    let ci = _mm256_broadcast_sd(&*cp.add(i));
                    for (r, cr) in c.iter_mut().enumerate() {
                        let yv = _mm256_broadcast_sd(&*yp.add((k0 + r) * y_stride + i));
                        let sy = _mm256_sub_pd(yv, ci);
                        cr[0] = _mm256_fmadd_pd(sy, v0, cr[0]);
                        cr[1] = _mm256_fmadd_pd(sy, v1, cr[1]);
                    }
                }
                if j0 + TILE_COLS <= d_out {
                    for (r, cr) in c.iter().enumerate() {
                        let dst = op.add((k0 + r) * out_stride + j0);
                        _mm256_storeu_pd(dst, cr[0]);
                        _mm256_storeu_pd(dst.add(4), cr[1]);
                    }
                } else {
                    let mut tmp = [0.0f64; TILE_COLS];
                    for (r, cr) in c.iter().enumerate() {
                        _mm256_storeu_pd(tmp.as_mut_ptr(), cr[0]);
                        _mm256_storeu_pd(tmp.as_mut_ptr().add(4), cr[1]);
                        let row = (k0 + r) * out_stride;
                        for (jj, t) in tmp.iter().enumerate().take(d_out - j0) {
                            *op.add(row + j0 + jj) = *t;
                        }
                    }
                }
            }
            j0 += TILE_COLS;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random(n: usize, seed: u64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// The dispatched Gram kernel equals the plain triple loop, for awkward shapes.
    #[test]
    fn gram_matches_the_plain_sum() {
        for (n, d) in [
            (1, 1),
            (5, 3),
            (48, 8),
            (49, 9),
            (100, 28),
            (513, 32),
            (97, 60),
            (7, 61),
        ] {
            let s = gram_stride(d);
            let mut y = vec![0.0; n * s];
            let vals = random(n * d, (n * 100 + d) as u64);
            for k in 0..n {
                y[k * s..k * s + d].copy_from_slice(&vals[k * d..(k + 1) * d]);
            }
            let mut acc = vec![0.5; s * s];
            gram_lower_add(&y, n, s, d, &mut acc, &[&vals]);
            for a in 0..d {
                for b in 0..=a {
                    let want: f64 = 0.5
                        + (0..n)
                            .map(|k| vals[k * d + a] * vals[k * d + b])
                            .sum::<f64>();
                    let got = acc[a * s + b];
                    assert!(
                        (got - want).abs() <= 1e-12 * (1.0 + want.abs()),
                        "n {n} d {d} ({a},{b}): {got} vs {want}"
                    );
                }
            }
            let mut portable = vec![0.5; s * s];
            gram_lower_add_portable(&y, n, s, d, &mut portable);
            for a in 0..d {
                for b in 0..=a {
                    assert!((portable[a * s + b] - acc[a * s + b]).abs() <= 1e-12 * n as f64);
                }
            }
        }
    }

    /// The dispatched affine row product equals the plain loops, overwrites what was in the
    /// output and leaves its padding alone.
    #[test]
    fn rows_times_matches_the_plain_product() {
        for (n, din, dout) in [
            (1, 1, 1),
            (6, 3, 8),
            (7, 32, 28),
            (13, 28, 32),
            (256, 32, 18),
            (5, 18, 9),
        ] {
            let (ys, ws, os) = (din + 2, rows_times_w_stride(dout), dout + 3);
            let y = random(n * ys, 7 + n as u64);
            let mut w = vec![0.0; din * ws];
            let wv = random(din * dout, 11 + din as u64);
            for i in 0..din {
                w[i * ws..i * ws + dout].copy_from_slice(&wv[i * dout..(i + 1) * dout]);
            }
            let mut bias = random(ws, 3);
            bias[dout..].fill(0.0);
            // A large common offset with unit spread: the centre must come off before the product.
            let centre: Vec<f64> = random(din, 5).iter().map(|v| 1e8 + v).collect();
            let y: Vec<f64> = y
                .iter()
                .enumerate()
                .map(|(k, v)| match centre.get(k % ys) {
                    Some(c) => v + c,
                    None => *v, // row padding, never read
                })
                .collect();
            let mut out = vec![-2.0; n * os];
            rows_times_set(
                &y,
                n,
                ys,
                din,
                &centre,
                &w,
                ws,
                &bias,
                dout,
                &mut out,
                os,
                &[&y],
            );
            let mut portable = vec![-2.0; n * os];
            rows_times_set_portable(
                &y,
                n,
                ys,
                din,
                &centre,
                &w,
                ws,
                &bias,
                dout,
                &mut portable,
                os,
            );
            for k in 0..n {
                for j in 0..os {
                    let got = out[k * os + j];
                    if j >= dout {
                        assert_eq!(got, -2.0, "padding touched at ({k},{j})");
                        assert_eq!(portable[k * os + j], -2.0, "portable padding touched");
                        continue;
                    }
                    let want = bias[j]
                        + (0..din)
                            .map(|i| (y[k * ys + i] - centre[i]) * wv[i * dout + j])
                            .sum::<f64>();
                    assert!(
                        (got - want).abs() <= 1e-12 * (1.0 + want.abs()),
                        "({k},{j}) {got} vs {want}"
                    );
                    let p = portable[k * os + j];
                    assert!(
                        (p - want).abs() <= 1e-12 * (1.0 + want.abs()),
                        "portable ({k},{j}) {p} vs {want}"
                    );
                }
            }
        }
    }

    /// The AVX-512 and AVX2 row products give the same bits (same fused multiply-adds in the
    /// same order) for every column count up to three 16-column blocks, partial row tiles and
    /// strided rows, and neither touches the output's padding. Skipped on a CPU without both.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx512_and_avx2_row_products_agree_bit_for_bit() {
        if !(std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma"))
        {
            eprintln!("skipped: this CPU lacks AVX-512F or AVX2 + FMA");
            return;
        }
        for dout in 1..=40 {
            for (n, din) in [(1, 3), (11, 32), (12, 28), (25, 7), (37, 18)] {
                let (ys, ws, os) = (din + 1, rows_times_w_stride(dout), dout + 2);
                let y = random(n * ys, (7 * dout + n) as u64);
                let w = random(din * ws, 11 + din as u64);
                let bias = random(ws, 3);
                let centre = random(din, 5);
                let run = |avx512: bool| {
                    let mut out = vec![-2.0; n * os];
                    // SAFETY: both features are present (checked above) and the operands have
                    // the shapes `rows_times_set` asserts.
                    unsafe {
                        if avx512 {
                            avx512::rows_times_set(
                                &y,
                                n,
                                ys,
                                din,
                                &centre,
                                &w,
                                ws,
                                &bias,
                                dout,
                                &mut out,
                                os,
                                &[],
                            )
                        } else {
                            avx2::rows_times_set(
                                &y,
                                n,
                                ys,
                                din,
                                &centre,
                                &w,
                                ws,
                                &bias,
                                dout,
                                &mut out,
                                os,
                                &[],
                            )
                        }
                    };
                    out
                };
                let (wide, narrow) = (run(true), run(false));
                for k in 0..n {
                    for j in 0..os {
                        let (a, b) = (wide[k * os + j], narrow[k * os + j]);
                        if j >= dout {
                            assert_eq!(a, -2.0, "padding touched at ({k},{j}), d_out {dout}");
                        }
                        assert_eq!(
                            a.to_bits(),
                            b.to_bits(),
                            "({k},{j}) d_out {dout}: {a} vs {b}"
                        );
                    }
                }
            }
        }
    }

    /// The AVX-512 and AVX2 Gram kernels give the same bits over the lower triangle, for
    /// every column count up to 61, with row strides past the minimum and row counts that end
    /// inside a 48-row sub-block. Skipped on a CPU without both.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx512_and_avx2_gram_kernels_agree_bit_for_bit() {
        if !(std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma"))
        {
            eprintln!("skipped: this CPU lacks AVX-512F or AVX2 + FMA");
            return;
        }
        for d in 1..=61 {
            for (n, pad) in [(1, 0), (47, 3), (97, 1)] {
                let (s, stride) = (gram_stride(d), gram_stride(d) + pad);
                let y = random(n * stride, (13 * d + n) as u64);
                let start = random(s * s, 17);
                let (mut wide, mut narrow) = (start.clone(), start);
                // SAFETY: both features are present (checked above) and the operands have the
                // shapes `gram_lower_add` asserts.
                unsafe {
                    avx512::gram_lower_add(&y, n, stride, d, &mut wide, &[&y]);
                    avx2::gram_lower_add(&y, n, stride, d, &mut narrow, &[&y]);
                }
                for a in 0..d {
                    for b in 0..=a {
                        let (p, q) = (wide[a * s + b], narrow[a * s + b]);
                        assert_eq!(
                            p.to_bits(),
                            q.to_bits(),
                            "({a},{b}) d {d} n {n}: {p} vs {q}"
                        );
                    }
                }
            }
        }
    }
}
