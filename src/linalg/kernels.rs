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

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{TILE_COLS, TILE_ROWS, gram_stride};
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
        // Sub-blocks of rows that stay in L1 across the tiles that read them.
        const SUB: usize = 48;
        // Tiles touching the lower triangle: for rows a0..a0+6, every b0 ≤ a0 + 5. The
        // prefetches of `ahead` are spread evenly over all tile visits, a few lines each, so
        // the memory system is never handed more than it can keep in flight.
        let tiles: usize = (0..d)
            .step_by(TILE_ROWS)
            .map(|a0| (0..d.min(a0 + TILE_ROWS)).step_by(TILE_COLS).count())
            .sum();
        let visits = n.div_ceil(SUB) * tiles;
        let mut visit = 0;
        let mut k0 = 0;
        while k0 < n {
            let kn = SUB.min(n - k0);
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

    /// Prefetches share `part` of `parts` of the cache lines of `ahead` (taken as one run).
    fn prefetch_share(ahead: &[&[f64]], part: usize, parts: usize) {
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
        let parts = n / TILE_ROWS;
        let mut k0 = 0;
        while k0 + TILE_ROWS <= n {
            prefetch_share(ahead, k0 / TILE_ROWS, parts);
            // SAFETY: as for `tile`; k0 + 6 ≤ n.
            unsafe {
                tile::<TILE_ROWS>(
                    k0, y, y_stride, d_in, centre, w, w_stride, bias, d_out, out, out_stride,
                )
            };
            k0 += TILE_ROWS;
        }
        while k0 < n {
            // SAFETY: as for `tile`; k0 + 1 ≤ n.
            unsafe {
                tile::<1>(
                    k0, y, y_stride, d_in, centre, w, w_stride, bias, d_out, out, out_stride,
                )
            };
            k0 += 1;
        }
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
}
