//! Dense inverse: blocked Gauss-Jordan with partial pivoting, LU above its size limit.

use super::*;

/// Inverse by Gauss–Jordan elimination with partial pivoting ([`gauss_jordan_inverse`], faer's
/// LU inverse above n = 160); refuses a numerically singular matrix.
pub(crate) fn inverse(a: MatRef<'_, f64>, what: &str) -> Result<Mat<f64>> {
    Ok(inverse_norms(a, a.fro(), what)?.0)
}

/// [`inverse`] given `‖a‖_F`; also returns `‖a⁻¹‖_F`. (The norm is finite exactly when every
/// entry is: [`Fro`] rescales instead of overflowing.)
pub(super) fn inverse_norms(
    a: MatRef<'_, f64>,
    norm_a: f64,
    what: &str,
) -> Result<(Mat<f64>, f64)> {
    let n = a.nrows();
    let inv = gauss_jordan_inverse(a).ok_or_else(|| Error::Singular { what: what.into() })?;
    let norm_i = inv.fro();
    if !norm_i.is_finite() || norm_a * norm_i > 1e15 * (n as f64) {
        return Err(Error::Singular { what: what.into() });
    }
    Ok((inv, norm_i))
}

/// The inverse by Gauss–Jordan elimination with partial (row) pivoting, blocked so that almost
/// all of its work is one matrix product per block; `None` when a pivot is exactly zero or NaN
/// (the caller's norm test refuses nearly singular matrices). Orders above [`GJ_MAX_N`] use
/// faer's LU inverse.
///
/// Every sign-iteration step is one inverse, and faer's `partial_piv_lu().inverse()` (an LU, two
/// triangular inverses and their product: 2n³ flops in four recursive passes) took 290–390 µs at
/// n = 72 on this project's benchmark machine, eleven to fourteen times one 72×72 product
/// (measured, `docs/solvers.md`). Gauss–Jordan does the same 2n³ flops as one rank-1 update of
/// the whole matrix per pivot. Taken [`GJ_BLOCK`] pivots at a time, those updates become one
/// rank-b product per block, which faer's matrix product runs at its full speed:
///
/// 1. *panel*: the block's pivot columns, each after the block's earlier steps (left-looking, on
///    copies: `f_t`, with rows `k_t` and `p_t` exchanged and the pivot entry zeroed, and `1/pivot`);
/// 2. every column takes the block's row exchanges at once — a later exchange `(k_s, p_s)` never
///    touches an earlier pivot row `k_t`, so the steps commute with the exchanges once their
///    pivot columns are exchanged too (`ft_t`);
/// 3. the multipliers `R` (n × b: column j's `r_t`, row k_t of the column after the earlier steps,
///    over the pivot) by a unit triangular recurrence over the block, vectorized over columns;
/// 4. `M −= ft · Rᵀ`, one product; then the pivot rows, `M[k_s, j] = R[j, s] − Σ_{t>s} ft_t[k_s] R[j, t]`;
/// 5. a pivot column `k_u` of the block becomes column `k_u` of the running inverse at step `u`
///    whatever it held before that step (`ip_u (e_{k_u} − f_u)`, `f_u` from the panel: the column
///    after the block's earlier steps), and takes the block's later steps one by one.
///
/// With partial pivoting the computed inverse has the same left-residual bound as LU-based
/// inversion (Higham, *Accuracy and Stability of Numerical Algorithms*, 2nd ed., §14.4); the
/// solvers check their own residuals regardless.
pub(crate) fn gauss_jordan_inverse(a: MatRef<'_, f64>) -> Option<Mat<f64>> {
    if a.nrows() > GJ_MAX_N {
        return Some(a.partial_piv_lu().inverse());
    }
    // the panels' vector loops in the AVX2 build where the CPU has it (no FMA contraction)
    crate::simd::dispatch!(true, gauss_jordan_inverse_body(a))
}

#[inline(always)]
pub(super) fn gauss_jordan_inverse_body(a: MatRef<'_, f64>) -> Option<Mat<f64>> {
    use faer::linalg::matmul::matmul;
    use faer::{Accum, Par};
    let n = a.nrows();
    let mut m = a.to_owned();
    let mut perm = alloc::vec![0usize; n];
    let bmax = GJ_BLOCK.min(n);
    let (mut f, mut ft, mut rt) = (
        Mat::<f64>::zeros(n, bmax),
        Mat::<f64>::zeros(n, bmax),
        Mat::<f64>::zeros(n, bmax),
    );
    let mut col = alloc::vec![0.0_f64; n];
    let mut row = alloc::vec![0.0_f64; n];
    let mut ip = [0.0_f64; GJ_BLOCK];
    let mut k0 = 0;
    while k0 < n {
        let b = GJ_BLOCK.min(n - k0);
        // 1. panel
        for t in 0..b {
            let k = k0 + t;
            col.copy_from_slice(m.col_as_slice(k));
            for s in 0..t {
                gj_step(&mut col, f.col_as_slice(s), k0 + s, perm[k0 + s], ip[s]);
            }
            let (mut p, mut best) = (k, col[k].abs());
            for (i, v) in col.iter().enumerate().skip(k + 1) {
                if v.abs() > best {
                    best = v.abs();
                    p = i;
                }
            }
            if best == 0.0 || best.is_nan() {
                return None;
            }
            perm[k] = p;
            col.swap(k, p);
            ip[t] = 1.0 / col[k];
            col[k] = 0.0;
            f.col_as_slice_mut(t).copy_from_slice(&col);
        }
        // 2. the pivot columns after all of the block's exchanges; every column's exchanges, and
        // its pivot rows gathered into R (row j of R is column j's)
        for t in 0..b {
            let dst = ft.col_as_slice_mut(t);
            dst.copy_from_slice(f.col_as_slice(t));
            for s in t + 1..b {
                dst.swap(k0 + s, perm[k0 + s]);
            }
        }
        for j in 0..n {
            let c = m.col_as_slice_mut(j);
            for t in 0..b {
                c.swap(k0 + t, perm[k0 + t]);
                rt[(j, t)] = c[k0 + t];
            }
        }
        // 3. the multipliers: R[:, t] = ip_t (R[:, t] − Σ_{s<t} ft_s[k_t] R[:, s])
        for t in 0..b {
            row.copy_from_slice(rt.col_as_slice(t));
            for s in 0..t {
                let l = ft[(k0 + t, s)];
                if l != 0.0 {
                    for (x, &y) in row.iter_mut().zip(rt.col_as_slice(s)) {
                        *x -= l * y;
                    }
                }
            }
            for (x, &y) in rt.col_as_slice_mut(t).iter_mut().zip(&row) {
                *x = y * ip[t];
            }
        }
        // 4. the rank-b update, then the pivot rows
        matmul(
            m.as_mut(),
            Accum::Add,
            ft.as_ref().subcols(0, b),
            rt.as_ref().subcols(0, b).transpose(),
            -1.0,
            Par::Seq,
        );
        for s in 0..b {
            row.copy_from_slice(rt.col_as_slice(s));
            for t in s + 1..b {
                let u = ft[(k0 + s, t)];
                if u != 0.0 {
                    for (x, &y) in row.iter_mut().zip(rt.col_as_slice(t)) {
                        *x -= u * y;
                    }
                }
            }
            for (j, &v) in row.iter().enumerate() {
                m[(k0 + s, j)] = v;
            }
        }
        // 5. the block's own columns
        for u in 0..b {
            let k = k0 + u;
            let c = m.col_as_slice_mut(k);
            for (x, &fi) in c.iter_mut().zip(f.col_as_slice(u)) {
                *x = -(ip[u] * fi);
            }
            c[k] = ip[u];
            for t in u + 1..b {
                gj_step(c, f.col_as_slice(t), k0 + t, perm[k0 + t], ip[t]);
            }
        }
        k0 += b;
    }
    // the row exchanges of the elimination are column exchanges of the inverse, in reverse order
    for k in (0..n).rev() {
        let p = perm[k];
        if p != k {
            let (lo, hi) = (k.min(p), k.max(p));
            let (left, right) = m.as_mut().split_at_col_mut(hi);
            let (cl, ch) = (left.col_mut(lo), right.col_mut(0));
            for (x, y) in cl.iter_mut().zip(ch.iter_mut()) {
                core::mem::swap(x, y);
            }
        }
    }
    Some(m)
}

/// Pivots per block of [`gauss_jordan_inverse`].
pub(super) const GJ_BLOCK: usize = 8;

/// Above this order the inverse is faer's (LU, then the triangular inverses): on the
/// benchmark's matrices (row exchanges at most steps) blocked Gauss–Jordan took 0.68, 0.87 and
/// 0.92 of faer's time at n = 72, 100 and 150, and 1.03 and 1.08 at n = 200 and 300.
pub(super) const GJ_MAX_N: usize = 160;

/// One sequential Gauss–Jordan step on one column: exchange rows `k` and `p`, replace row `k` by
/// `r = c_k / pivot` and subtract `r · f` (`f`: the step's pivot column, zero at `k`).
#[inline(always)]
pub(super) fn gj_step(c: &mut [f64], f: &[f64], k: usize, p: usize, ip: f64) {
    c.swap(k, p);
    let r = c[k] * ip;
    for (x, &fi) in c.iter_mut().zip(f) {
        *x -= r * fi;
    }
    c[k] = r;
}
