//! Cholesky factor and inverse of a symmetric positive definite matrix on two cores, for the
//! exact GP's O(n³) steps (issue 30: a hyperparameter fit on 2 000 rows spent most of its
//! time in one factorization and one inverse per L-BFGS step, on one core of two).
//!
//! Both split the matrix in 2 × 2 blocks at h = ⌊n/2⌋ and run their block products as two
//! halves at once through [`pool::join`] (the process's compute threads, so no thread beyond
//! them multiplies a matrix; see [`crate::linalg::pool`]). The blocks and split points depend
//! only on n, so the result never depends on which thread ran which half, nor on how many
//! compute threads there are (with one, `join` runs both halves on the caller). Below
//! [`PARALLEL_MIN`] rows they are faer's sequential routines, unchanged.
//!
//! **Cholesky**, A = [A₁₁ ·; A₂₁ A₂₂] = L Lᵀ with L = [L₁₁ 0; L₂₁ L₂₂]:
//! L₁₁ = chol(A₁₁), L₂₁ = A₂₁ L₁₁⁻ᵀ (rows independent: two halves), S = A₂₂ − L₂₁ L₂₁ᵀ (lower
//! triangle, split by rows at (n−h)/√2 so that both halves do the same work), L₂₂ = chol(S);
//! the two diagonal factorizations recurse.
//!
//! **Inverse**, K⁻¹ = L⁻ᵀ L⁻¹ with L⁻¹ = [P 0; C Q], P = L₁₁⁻¹, Q = L₂₂⁻¹, C = −Q L₂₁ P:
//! K⁻¹ = [PᵀP + CᵀC ·; QᵀC QᵀQ]. P and Q at once, then L₂₁P and Q(L₂₁P) in two halves each,
//! then the (1,1) block on one thread and the (2,1) and (2,2) blocks on the other (2h³/3
//! multiply-adds each). Only the lower triangle of K⁻¹ is formed.

use faer::linalg::matmul::triangular::{BlockStructure, matmul};
use faer::linalg::triangular_inverse::invert_lower_triangular;
use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
use faer::{Accum, Mat, MatMut, MatRef, Par, Side};

use crate::linalg::pool;

/// Orders below which the sequential routines run (the halves' products are then too small
/// for the hand-off to pay).
pub(crate) const PARALLEL_MIN: usize = 512;

use BlockStructure::{Rectangular, TriangularLower, TriangularUpper};

/// dst ← (`accum`: dst +) α · lhs · rhs over the given structures, on the calling thread.
#[allow(clippy::too_many_arguments)]
fn mul(
    dst: MatMut<'_, f64>,
    dst_structure: BlockStructure,
    accum: Accum,
    lhs: MatRef<'_, f64>,
    lhs_structure: BlockStructure,
    rhs: MatRef<'_, f64>,
    rhs_structure: BlockStructure,
    alpha: f64,
) {
    matmul(
        dst,
        dst_structure,
        accum,
        lhs,
        lhs_structure,
        rhs,
        rhs_structure,
        alpha,
        Par::Seq,
    );
}

/// Whether an order-n matrix takes the blocked path (module docs).
pub(crate) fn parallel(n: usize) -> bool {
    n >= PARALLEL_MIN
}

/// The column that splits the lower triangle of an order-n matrix into two halves of equal
/// work when column j costs O(n − j): the first n(1 − 1/√2) columns hold half the entries.
pub(crate) fn lower_columns_half(n: usize) -> usize {
    ((n as f64) * (1.0 - std::f64::consts::FRAC_1_SQRT_2)) as usize
}

/// The row that splits the lower triangle of an order-n matrix into two halves of equal work
/// when row i costs O(i): the first n/√2 rows hold half the entries.
fn lower_rows_half(n: usize) -> usize {
    ((n as f64) * std::f64::consts::FRAC_1_SQRT_2) as usize
}

/// M⁻¹ of a lower-triangular `m` (lower triangle; zeros above).
fn invert_lower(m: MatRef<'_, f64>) -> Mat<f64> {
    let mut inv = Mat::<f64>::zeros(m.nrows(), m.ncols());
    invert_lower_triangular(inv.as_mut(), m, Par::Seq);
    inv
}

/// The lower triangle of dst ← (`accum`: dst +) MᵀM for a lower-triangular `m`.
fn lower_gram_of_lower(dst: MatMut<'_, f64>, accum: Accum, m: MatRef<'_, f64>) {
    mul(
        dst,
        TriangularLower,
        accum,
        m.transpose(),
        TriangularUpper,
        m,
        TriangularLower,
        1.0,
    );
}

/// The lower Cholesky factor L of `a` (L Lᵀ = a; only the lower triangle of `a` is read,
/// and L's upper triangle is zero), or `None` where `a` is not numerically positive definite
/// (a non-positive or NaN pivot).
pub(crate) fn cholesky_lower(a: MatRef<'_, f64>) -> Option<Mat<f64>> {
    let n = a.nrows();
    if !parallel(n) {
        let f = a.llt(Side::Lower).ok()?;
        let mut l = Mat::<f64>::zeros(n, n);
        l.as_mut().copy_from_triangular_lower(f.L());
        return Some(l);
    }
    let h = n / 2;
    let r = n - h;
    let l11 = cholesky_lower(a.submatrix(0, 0, h, h))?;
    // L₂₁ᵀ = L₁₁⁻¹ A₂₁ᵀ: its columns (L₂₁'s rows) are independent solves.
    let mut l21t = a.submatrix(h, 0, r, h).transpose().to_owned();
    {
        let (left, right) = l21t.as_mut().split_at_col_mut(r / 2);
        let l11 = l11.as_ref();
        pool::join(
            || solve_lower_triangular_in_place(l11, left, Par::Seq),
            || solve_lower_triangular_in_place(l11, right, Par::Seq),
        );
    }
    // S = A₂₂ − L₂₁ L₂₁ᵀ, lower triangle; rows [0, t) on one thread, [t, r) on the other.
    let mut s = Mat::<f64>::zeros(r, r);
    s.as_mut()
        .copy_from_triangular_lower(a.submatrix(h, h, r, r));
    {
        let t = lower_rows_half(r);
        let l21 = l21t.transpose();
        let (top, bottom) = l21.split_at_row(t);
        let (s_top, _, s_bottom_left, s_bottom_right) = s.as_mut().split_at_mut(t, t);
        pool::join(
            || {
                mul(
                    s_top,
                    TriangularLower,
                    Accum::Add,
                    top,
                    Rectangular,
                    top.transpose(),
                    Rectangular,
                    -1.0,
                )
            },
            move || {
                mul(
                    s_bottom_left,
                    Rectangular,
                    Accum::Add,
                    bottom,
                    Rectangular,
                    top.transpose(),
                    Rectangular,
                    -1.0,
                );
                mul(
                    s_bottom_right,
                    TriangularLower,
                    Accum::Add,
                    bottom,
                    Rectangular,
                    bottom.transpose(),
                    Rectangular,
                    -1.0,
                );
            },
        );
    }
    let l22 = cholesky_lower(s.as_ref())?;
    let mut l = Mat::<f64>::zeros(n, n);
    l.as_mut()
        .submatrix_mut(0, 0, h, h)
        .copy_from_triangular_lower(l11.as_ref());
    l.as_mut()
        .submatrix_mut(h, 0, r, h)
        .copy_from(l21t.transpose());
    l.as_mut()
        .submatrix_mut(h, h, r, r)
        .copy_from_triangular_lower(l22.as_ref());
    Some(l)
}

/// The lower triangle of (L Lᵀ)⁻¹ for a lower-triangular `l` with a positive diagonal (the
/// upper triangle of the result is zero). What faer's `Llt::inverse` computes, on two cores
/// from [`PARALLEL_MIN`] rows (module docs).
pub(crate) fn spd_inverse_lower(l: MatRef<'_, f64>) -> Mat<f64> {
    let n = l.nrows();
    if !parallel(n) {
        // faer's own sequence (llt::inverse): L⁻¹, then the lower triangle of L⁻ᵀL⁻¹.
        let mut out = Mat::<f64>::zeros(n, n);
        lower_gram_of_lower(out.as_mut(), Accum::Replace, invert_lower(l).as_ref());
        return out;
    }
    let h = n / 2;
    let r = n - h;
    let l11 = l.submatrix(0, 0, h, h);
    let l21 = l.submatrix(h, 0, r, h);
    let l22 = l.submatrix(h, h, r, r);
    let (p, q) = pool::join(|| invert_lower(l11), || invert_lower(l22));
    // T = L₂₁ P (rows in two halves), C = −Q T (columns in two halves).
    let mut tm = Mat::<f64>::zeros(r, h);
    {
        let (top, bottom) = tm.as_mut().split_at_row_mut(r / 2);
        let (l21_top, l21_bottom) = l21.split_at_row(r / 2);
        let p = p.as_ref();
        let times_p = |dst: MatMut<'_, f64>, lhs: MatRef<'_, f64>| {
            mul(
                dst,
                Rectangular,
                Accum::Replace,
                lhs,
                Rectangular,
                p,
                TriangularLower,
                1.0,
            )
        };
        pool::join(|| times_p(top, l21_top), || times_p(bottom, l21_bottom));
    }
    let mut c = Mat::<f64>::zeros(r, h);
    {
        let (left, right) = c.as_mut().split_at_col_mut(h / 2);
        let (t_left, t_right) = tm.as_ref().split_at_col(h / 2);
        let q = q.as_ref();
        let minus_q_times = |dst: MatMut<'_, f64>, rhs: MatRef<'_, f64>| {
            mul(
                dst,
                Rectangular,
                Accum::Replace,
                q,
                TriangularLower,
                rhs,
                Rectangular,
                -1.0,
            )
        };
        pool::join(
            || minus_q_times(left, t_left),
            || minus_q_times(right, t_right),
        );
    }
    let mut out = Mat::<f64>::zeros(n, n);
    {
        let (x11, _, x21, x22) = out.as_mut().split_at_mut(h, h);
        let (p, q, c) = (p.as_ref(), q.as_ref(), c.as_ref());
        pool::join(
            || {
                // PᵀP + CᵀC, lower triangle.
                let mut x11 = x11;
                lower_gram_of_lower(x11.as_mut(), Accum::Replace, p);
                let ct = c.transpose();
                mul(
                    x11,
                    TriangularLower,
                    Accum::Add,
                    ct,
                    Rectangular,
                    c,
                    Rectangular,
                    1.0,
                );
            },
            move || {
                // QᵀC, and QᵀQ's lower triangle.
                let qt = q.transpose();
                mul(
                    x21,
                    Rectangular,
                    Accum::Replace,
                    qt,
                    TriangularUpper,
                    c,
                    Rectangular,
                    1.0,
                );
                lower_gram_of_lower(x22, Accum::Replace, q);
            },
        );
    }
    out
}

/// X = (L Lᵀ)⁻¹ B for a lower-triangular `l`: a forward and a back substitution (sequential:
/// O(n² m) for the m columns of B).
pub(crate) fn cholesky_solve(l: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    let mut x = b.to_owned();
    solve_lower_triangular_in_place(l, x.as_mut(), Par::Seq);
    faer::linalg::triangular_solve::solve_upper_triangular_in_place(
        l.transpose(),
        x.as_mut(),
        Par::Seq,
    );
    x
}
