//! The general-covariance RFS cost row, four pairs per AVX2 register.
//!
//! [`row`] (with or without the gradient and the Hessian) computes the same sums as the lane
//! row of `distance` (`RfsCost::row_lanes`) for one row i of an unfactored cost with d = D ≤ 6,
//! but holds every per-pair quantity of four pairs — the covariance sum, its factor, inverse and
//! normalizer, `s = S⁻¹(m_i − m_j)`, the exponential and the Hessian block — in `__m256d` values,
//! so that the compiler keeps them in registers. The eight-lane kernel keeps them in stack arrays, and its AVX2 build executed about
//! 3 750 instructions (26 KB of code) per eight f–f pairs, half of them loads and stores of
//! those arrays: it ran from the legacy decoders, bound by instruction fetch, not by arithmetic.
//!
//! Two further changes against the lane kernel: the sums are factored as `LDLᵀ` instead of
//! Cholesky (no square root on the chain of dependent operations from pivot to pivot, which had
//! been a fifth of the row: with four pairs per register the row is bound by that latency), and
//! the components come in blocks of four ([`quad_layout`]), one bounds check per block instead of
//! one per load. About 970 instructions (6 KB) per four f–f pairs against 3 750 (26 KB) per eight.
//!
//! Every helper is an `unsafe fn` whose one requirement is that the CPU has AVX2 and FMA; they
//! are inlined into [`row`], which has those target features and which
//! the caller runs only after `has_avx2_fma()`.
//!
//! Lanes are folded in a fixed order, so the result does not depend on the thread count; it
//! agrees with the portable build to rounding (fused multiply-adds, `LDLᵀ`, a different fold).
#![cfg(all(feature = "std", target_arch = "x86_64"))]
#![allow(unsafe_code)]

use core::arch::x86_64::{
    __m256d, _CMP_GT_OQ, _CMP_LT_OQ, _mm_storeu_pd, _mm256_add_pd, _mm256_and_pd,
    _mm256_castpd256_pd128, _mm256_cmp_pd, _mm256_div_pd, _mm256_extractf128_pd, _mm256_fmadd_pd,
    _mm256_fnmadd_pd, _mm256_loadu_pd, _mm256_movemask_pd, _mm256_mul_pd, _mm256_permute2f128_pd,
    _mm256_set1_pd, _mm256_storeu_pd, _mm256_sub_pd, _mm256_unpackhi_pd, _mm256_unpacklo_pd,
};
use core::mem::MaybeUninit;

use crate::linalg::small::spd_inverse;
use crate::math::{LN_2PI, exp_in_place, ln_in_place};

/// Registers per value, and pairs per group (Q = 4H). With H = 2 (eight pairs as two interleaved
/// registers, so that the halves' chains of dependent divisions and polynomial steps overlap)
/// the kernel spilled more and was slower than with H = 1; the code keeps H general.
const H: usize = 1;
const Q: usize = 4 * H;

/// A value of each of the group's Q pairs.
type V = [__m256d; H];

/// Index of entry (r, c), c ≤ r, of a packed lower triangle (also used for symmetric matrices).
#[inline(always)]
const fn lt(r: usize, c: usize) -> usize {
    r * (r + 1) / 2 + c
}

/// Packed index of entry (r, c) of a symmetric matrix, either triangle.
#[inline(always)]
const fn sym(r: usize, c: usize) -> usize {
    if c <= r { lt(r, c) } else { lt(c, r) }
}

macro_rules! lanewise {
    ($(#[$doc:meta])* $name:ident($($a:ident),*) => $op:ident) => {
        $(#[$doc])*
        #[inline(always)]
        unsafe fn $name($($a: V),*) -> V {
            // SAFETY: the caller runs with AVX2 and FMA (see the module doc).
            unsafe { core::array::from_fn(|h| $op($($a[h]),*)) }
        }
    };
}
lanewise!(vadd(a, b) => _mm256_add_pd);
lanewise!(vsub(a, b) => _mm256_sub_pd);
lanewise!(vmul(a, b) => _mm256_mul_pd);
lanewise!(vdiv(a, b) => _mm256_div_pd);
lanewise!(
    /// a·b + c, one rounding
    vfmadd(a, b, c) => _mm256_fmadd_pd
);
lanewise!(
    /// c − a·b, one rounding
    vfnmadd(a, b, c) => _mm256_fnmadd_pd
);

#[inline(always)]
unsafe fn splat(x: f64) -> V {
    // SAFETY: the caller runs with AVX2 and FMA (see the module doc).
    unsafe { [_mm256_set1_pd(x); H] }
}

/// Q values from `x[0..Q]`.
#[inline(always)]
unsafe fn load(x: &[f64]) -> V {
    let x = &x[..Q];
    // SAFETY: AVX2 (the caller's requirement); each load reads four of the Q values of `x`,
    // unaligned.
    unsafe { core::array::from_fn(|h| _mm256_loadu_pd(x.as_ptr().add(4 * h))) }
}

#[inline(always)]
unsafe fn to_array(v: V) -> [f64; Q] {
    let mut a = [0.0_f64; Q];
    for h in 0..H {
        // SAFETY: AVX2 (the caller's requirement); each store writes four of the Q values of
        // `a`, unaligned.
        unsafe { _mm256_storeu_pd(a.as_mut_ptr().add(4 * h), v[h]) };
    }
    a
}

/// The Q lanes summed in a fixed order.
#[inline(always)]
unsafe fn fold(v: V) -> f64 {
    // SAFETY: the caller's requirement.
    let mut a = unsafe { to_array(v) };
    // a pairwise tree: lane k with lane k + w, w = Q/2, Q/4, ..., 1
    let mut w = Q;
    while w > 1 {
        w /= 2;
        for k in 0..w {
            a[k] += a[k + w];
        }
    }
    a[0]
}

/// Entries of the packed lower triangle of a d×d matrix.
#[inline(always)]
pub(crate) const fn tri_len(d: usize) -> usize {
    d * (d + 1) / 2
}

/// Values per block of four components in [`quad_layout`]: the packed covariances, then the
/// means when given, then the weights, four lanes each.
#[inline(always)]
pub(crate) const fn block_len(d: usize, with_means: bool) -> usize {
    (tri_len(d) + if with_means { d } else { 0 } + 1) * Q
}

/// A mixture's components in blocks of four ("quads"), for the row kernels: block q holds
/// components 4q..4q + 4, value t of lane l at `t·4 + l`, t running over the covariance's packed
/// lower triangle (`lt`), then the mean (when `with_means`), then the weight. Components are padded
/// to `jp` (a multiple of four) by repeats of component 0 with weight zero, as in the lane layout.
/// One bounds check per block instead of one per load, and no index arithmetic: constant offsets.
pub(crate) fn quad_layout(
    d: usize,
    weights: &[f64],
    means: &[f64],
    covs: &[f64],
    jp: usize,
    with_means: bool,
) -> alloc::vec::Vec<f64> {
    let j = weights.len();
    let bl = block_len(d, with_means);
    let mut out = alloc::vec![0.0; jp / Q * bl];
    if j == 0 {
        return out;
    }
    for jj in 0..jp {
        let (q, l) = (jj / Q, jj % Q);
        let src = if jj < j { jj } else { 0 };
        let blk = &mut out[q * bl..(q + 1) * bl];
        for r in 0..d {
            for c in 0..=r {
                blk[lt(r, c) * Q + l] = covs[src * d * d + r * d + c];
            }
        }
        let mut t = tri_len(d);
        if with_means {
            for k in 0..d {
                blk[(t + k) * Q + l] = means[src * d + k];
            }
            t += d;
        }
        blk[t * Q + l] = if jj < j { weights[jj] } else { 0.0 };
    }
    out
}

/// The means `fm` (J·d values) of f in blocks of four (value k of lane l of block q at
/// `q·4d + 4k + l`), padded to `jp` by component 0, into `out` (`jp·d` values).
pub(crate) fn means_quads(fm: &[f64], d: usize, jp: usize, out: &mut [f64]) {
    let j = fm.len() / d.max(1);
    let out = &mut out[..jp * d];
    if j == 0 {
        out.fill(0.0);
        return;
    }
    for jj in 0..jp {
        let (q, l) = (jj / Q, jj % Q);
        let src = if jj < j { jj } else { 0 };
        for k in 0..d {
            out[q * Q * d + k * Q + l] = fm[src * d + k];
        }
    }
}

/// One row's data: component i of f against the lane layouts (entry t of component j at
/// `t·Jp + j`, J padded to a multiple of eight) of f and g.
pub(crate) struct RowArgs<'a> {
    pub i: usize,
    pub wi: f64,
    /// the L2 weight λ
    pub lam: f64,
    pub alpha: f64,
    pub mi: [f64; 6],
    /// P_i, row-major
    pub pi: [f64; 36],
    pub jf: usize,
    /// f in [`quad_layout`] without means, and its means ([`means_quads`])
    pub fq: &'a [f64],
    pub fmq: &'a [f64],
    pub jg: usize,
    /// g in [`quad_layout`] with means
    pub gq: &'a [f64],
}

/// The factored sums `P_i + C_j` of a group's Q columns: `S⁻¹` packed (see [`sym`]) and
/// `ln det S`.
struct Factored {
    inv: [V; 21],
    logdet: V,
}

/// A group's sums `S = L D Lᵀ`: the unit lower `L` packed ([`lt`]), `1/d_j`, and `det S`.
struct Ldl {
    l: [V; 21],
    rd: [V; 6],
    det: V,
}

/// [`Ldl`] for a group's block `blk` of [`quad_layout`], `pab` the row's covariance broadcast;
/// `None` as for [`factor`].
///
/// # Safety
/// The CPU has AVX2 and FMA.
#[inline(always)]
unsafe fn ldl<const D: usize>(pab: &[V; 21], blk: &[f64]) -> Option<Ldl> {
    // SAFETY: see the function's requirement (AVX2 and FMA on this CPU).
    unsafe {
        let zero = splat(0.0);
        let one = splat(1.0);
        let mut l = [zero; 21];
        for r in 0..D {
            for c in 0..D {
                if c <= r {
                    let t = lt(r, c);
                    l[t] = vadd(pab[t], load(&blk[t * Q..]));
                }
            }
        }
        // S = L D Lᵀ (L unit lower), column by column, keeping u_rj = l_rj d_j beside l_rj: the
        // chain from one pivot to the next is a division, a product and a multiply-add (with
        // Cholesky's square root and division it had been a fifth of the row). Constant trip
        // counts with conditions, so that everything unrolls and stays in registers.
        let mut rd = [zero; 6];
        let mut prod = one;
        let mut pos = [_mm256_set1_pd(f64::from_bits(u64::MAX)); H];
        // `l` holds u (in place of S), row j of L = u_jk / d_k taken per column: a live set of
        // one triangle (with L and u side by side the kernel had spilled more)
        for j in 0..D {
            let mut lj = [zero; 6];
            for k in 0..D {
                if k < j {
                    lj[k] = vmul(l[lt(j, k)], rd[k]);
                }
            }
            for r in 0..D {
                if r >= j {
                    let mut v = l[lt(r, j)];
                    for k in 0..D {
                        if k < j {
                            v = vfnmadd(l[lt(r, k)], lj[k], v);
                        }
                    }
                    l[lt(r, j)] = v;
                }
            }
            let d = l[lt(j, j)];
            for h in 0..H {
                pos[h] = _mm256_and_pd(pos[h], _mm256_cmp_pd::<_CMP_GT_OQ>(d[h], zero[h]));
            }
            prod = vmul(prod, d);
            rd[j] = vdiv(one, d);
        }
        // u → L
        for k in 0..D {
            l[lt(k, k)] = one;
            for r in 0..D {
                if r > k {
                    l[lt(r, k)] = vmul(l[lt(r, k)], rd[k]);
                }
            }
        }
        // every pivot positive (NaN fails), and one range test per lane on their product, the
        // determinant
        for h in 0..H {
            let ok = _mm256_and_pd(
                pos[h],
                _mm256_and_pd(
                    _mm256_cmp_pd::<_CMP_GT_OQ>(prod[h], _mm256_set1_pd(1e-300)),
                    _mm256_cmp_pd::<_CMP_LT_OQ>(prod[h], _mm256_set1_pd(1e300)),
                ),
            );
            if _mm256_movemask_pd(ok) != 0b1111 {
                return None;
            }
        }
        Some(Ldl { l, rd, det: prod })
    }
}

/// [`Factored`] for a group's block `blk` of [`quad_layout`], `pab` the row's covariance
/// broadcast (packed lower triangle), by `LDLᵀ`: `S⁻¹ = L⁻ᵀ D⁻¹ L⁻¹`, `ln det S = ln Π d_j`. `None`
/// when a lane has a pivot that is not positive (or NaN) or a determinant outside [1e-300,
/// 1e300]: the caller then factors the group one sum at a time with Cholesky
/// ([`factor_one_at_a_time`], which also finds a failing column). (`LDLᵀ` and Cholesky are the
/// same elimination, `l_rj = u_rj / d_j` against `l_rj √d_j`, and agree to rounding.)
///
/// # Safety
/// The CPU has AVX2 and FMA (as for every helper of this module).
#[inline(always)]
unsafe fn factor<const D: usize>(pab: &[V; 21], blk: &[f64]) -> Option<Factored> {
    // SAFETY: see the function's requirement (AVX2 and FMA on this CPU).
    unsafe {
        let zero = splat(0.0);
        let one = splat(1.0);
        let Ldl { l, rd, det: prod } = ldl::<D>(pab, blk)?;
        // W = L⁻¹ (unit lower), column by column
        let mut w = [zero; 21];
        for c in 0..D {
            w[lt(c, c)] = one;
            for r in 0..D {
                if r > c {
                    let mut v = zero;
                    for k in 0..D {
                        if k >= c && k < r {
                            v = vfnmadd(l[lt(r, k)], w[lt(k, c)], v);
                        }
                    }
                    w[lt(r, c)] = v;
                }
            }
        }
        // S⁻¹ = Wᵀ D⁻¹ W: entry (r, c), r ≤ c, is Σ_{k ≥ c} w_kr (w_kc / d_k)
        let mut y = [zero; 21];
        for c in 0..D {
            for k in 0..D {
                if k >= c {
                    y[lt(k, c)] = vmul(w[lt(k, c)], rd[k]);
                }
            }
        }
        let mut inv = [zero; 21];
        for r in 0..D {
            for c in 0..D {
                if c >= r {
                    let mut v = zero;
                    for k in 0..D {
                        if k >= c {
                            v = vfmadd(w[lt(k, r)], y[lt(k, c)], v);
                        }
                    }
                    inv[lt(c, r)] = v;
                }
            }
        }
        let mut ld = to_array(prod);
        ln_in_place::<true>(&mut ld);
        let logdet = load(&ld);
        Some(Factored { inv, logdet })
    }
}

/// [`factor`] one sum at a time (`spd_inverse`), for a group the lanes refused: `Err(j)` for a
/// sum that is not positive definite in a column j < `valid`; a failing padding column gets a
/// zero inverse and the log-determinant that makes its normalizer 1 (its weight is zero).
#[cold]
#[inline(never)]
fn factor_one_at_a_time<const D: usize>(
    pi: &[f64; 36],
    blk: &[f64],
    j0: usize,
    valid: usize,
) -> Result<([[f64; Q]; 21], [f64; Q]), usize> {
    let mut inv = [[0.0_f64; Q]; 21];
    let mut logdet = [0.0_f64; Q];
    let mut work = [0.0_f64; 36];
    for l in 0..Q {
        let j = j0 + l;
        let mut m = [0.0_f64; 36];
        for r in 0..D {
            for c in 0..=r {
                let v = pi[r * D + c] + blk[lt(r, c) * Q + l];
                m[r * D + c] = v;
                m[c * D + r] = v;
            }
        }
        match spd_inverse::<D>(&mut m[..D * D], D, &mut work) {
            Some(v) => {
                logdet[l] = v;
                for r in 0..D {
                    for c in 0..=r {
                        inv[lt(r, c)][l] = m[r * D + c];
                    }
                }
            }
            None if j < valid => return Err(j),
            None => logdet[l] = -(D as f64) * LN_2PI,
        }
    }
    Ok((inv, logdet))
}

/// [`factor`], falling back to [`factor_one_at_a_time`].
#[inline(always)]
unsafe fn factor_or_fallback<const D: usize>(
    pab: &[V; 21],
    pi: &[f64; 36],
    blk: &[f64],
    j0: usize,
    valid: usize,
) -> Result<Factored, usize> {
    // SAFETY: see the function's requirement (AVX2 and FMA on this CPU).
    unsafe {
        if let Some(f) = factor::<D>(pab, blk) {
            return Ok(f);
        }
        let (inv, logdet) = factor_one_at_a_time::<D>(pi, blk, j0, valid)?;
        let mut out = Factored {
            inv: [splat(0.0); 21],
            logdet: load(&logdet),
        };
        for (o, v) in out.inv.iter_mut().zip(&inv) {
            *o = load(v);
        }
        Ok(out)
    }
}

/// For a group's columns with factored sums `fa`: `s = S⁻¹(m_i − m_j)`, `lnv` the log of
/// `N(m_i; m_j, S)` and `e = exp(lnv)`.
#[inline(always)]
unsafe fn pair<const D: usize>(mib: &[V; 6], means: &[f64], fa: &Factored) -> ([V; 6], V, V) {
    // SAFETY: see the function's requirement (AVX2 and FMA on this CPU).
    unsafe {
        let zero = splat(0.0);
        let mut diff = [zero; 6];
        for k in 0..D {
            diff[k] = vsub(mib[k], load(&means[k * Q..]));
        }
        let mut s = [zero; 6];
        let mut q = zero;
        for r in 0..D {
            let mut v = zero;
            for c in 0..D {
                v = vfmadd(fa.inv[sym(r, c)], diff[c], v);
            }
            q = vfmadd(v, diff[r], q);
            s[r] = v;
        }
        // lnv = −½(d ln 2π + ln det S) − ½ q
        let lnk = splat(-0.5 * D as f64 * LN_2PI);
        let half = splat(0.5);
        let lnv = vfnmadd(half, vadd(fa.logdet, q), lnk);
        let mut e = to_array(lnv);
        exp_in_place::<true>(&mut e);
        (s, lnv, load(&e))
    }
}

/// Row R of the group's blocks (entry (r, c) of lane l at `m[sym(r, c)]`, lane l) into `out`:
/// lane l's row at `out[(l − l0)·stride..][..D]` for the lanes l0..lanes (nothing for R ≥ D). A
/// transpose: for d = 6 and a whole group by register shuffles, else value by value.
#[inline(always)]
unsafe fn store_rows<const D: usize, const R: usize>(
    m: &[V; 21],
    out: &mut [MaybeUninit<f64>],
    (l0, lanes): (usize, usize),
    stride: usize,
) {
    if R >= D || l0 >= lanes {
        return;
    }
    let out = &mut out[..(lanes - l0 - 1) * stride + D];
    // SAFETY: AVX2 (the caller's requirement).
    unsafe {
        if D == 6 && l0 == 0 && lanes == Q {
            let dst = out.as_mut_ptr().cast::<f64>();
            for h in 0..H {
                let a = |c: usize| m[sym(R, c)][h];
                let (a0, a1, a2, a3, a4, a5) = (a(0), a(1), a(2), a(3), a(4), a(5));
                let t0 = _mm256_unpacklo_pd(a0, a1);
                let t1 = _mm256_unpackhi_pd(a0, a1);
                let t2 = _mm256_unpacklo_pd(a2, a3);
                let t3 = _mm256_unpackhi_pd(a2, a3);
                let t4 = _mm256_unpacklo_pd(a4, a5);
                let t5 = _mm256_unpackhi_pd(a4, a5);
                // SAFETY: lane l's stores write values l·stride..l·stride + 6 (l < Q) of `out`,
                // which holds (Q − 1)·stride + 6 (`MaybeUninit<f64>` has the layout of f64),
                // unaligned.
                let row = |l: usize| dst.add((4 * h + l) * stride);
                _mm256_storeu_pd(row(0), _mm256_permute2f128_pd::<0x20>(t0, t2));
                _mm256_storeu_pd(row(1), _mm256_permute2f128_pd::<0x20>(t1, t3));
                _mm256_storeu_pd(row(2), _mm256_permute2f128_pd::<0x31>(t0, t2));
                _mm256_storeu_pd(row(3), _mm256_permute2f128_pd::<0x31>(t1, t3));
                _mm_storeu_pd(row(0).add(4), _mm256_castpd256_pd128(t4));
                _mm_storeu_pd(row(1).add(4), _mm256_castpd256_pd128(t5));
                _mm_storeu_pd(row(2).add(4), _mm256_extractf128_pd::<1>(t4));
                _mm_storeu_pd(row(3).add(4), _mm256_extractf128_pd::<1>(t5));
            }
            return;
        }
        for c in 0..D {
            let v = to_array(m[sym(R, c)]);
            for l in l0..lanes {
                out[(l - l0) * stride + c] = MaybeUninit::new(v[l]);
            }
        }
    }
}

/// Rows 0..D of the group's blocks `m` ([`store_rows`]) into `h` (rows of `n` values) from
/// column `col`: lane l's block at `h[r·n + col + (l − l0)·stride..]`.
#[inline(always)]
unsafe fn store_blocks<const D: usize>(
    m: &[V; 21],
    h: &mut [MaybeUninit<f64>],
    n: usize,
    col: usize,
    lanes: (usize, usize),
    stride: usize,
) {
    let len = h.len();
    // SAFETY: the caller's requirement.
    unsafe {
        store_rows::<D, 0>(m, &mut h[col..], lanes, stride);
        store_rows::<D, 1>(m, &mut h[(n + col).min(len)..], lanes, stride);
        store_rows::<D, 2>(m, &mut h[(2 * n + col).min(len)..], lanes, stride);
        store_rows::<D, 3>(m, &mut h[(3 * n + col).min(len)..], lanes, stride);
        store_rows::<D, 4>(m, &mut h[(4 * n + col).min(len)..], lanes, stride);
        store_rows::<D, 5>(m, &mut h[(5 * n + col).min(len)..], lanes, stride);
    }
}

/// The row's covariance (packed lower triangle) and mean, each value broadcast to every lane.
#[inline(always)]
unsafe fn broadcast_row<const D: usize>(a: &RowArgs<'_>) -> ([V; 21], [V; 6]) {
    // SAFETY: the caller's requirement (AVX2 and FMA).
    unsafe {
        let mut pab = [splat(0.0); 21];
        for r in 0..D {
            for c in 0..D {
                if c <= r {
                    pab[lt(r, c)] = splat(a.pi[r * D + c]);
                }
            }
        }
        let mut mib = [splat(0.0); 6];
        for k in 0..D {
            mib[k] = splat(a.mi[k]);
        }
        (pab, mib)
    }
}

/// Lane weights of the f–f group j0.. of row i: `mv` for the value (1 for j > i, ½ at j = i, where
/// the pair term is the row's own term λ w_i² N(0; 0, 2P_i), 0 for j < i: each pair once) and
/// `mc` for the derivatives (1 for every j ≠ i).
#[inline(always)]
unsafe fn ff_masks(j0: usize, i: usize) -> (V, V) {
    // SAFETY: the caller's requirement (AVX2 and FMA).
    unsafe {
        if j0 > i {
            (splat(1.0), splat(1.0))
        } else if j0 + Q <= i {
            (splat(0.0), splat(1.0))
        } else {
            let mut mv = [0.0_f64; Q];
            let mut mc = [1.0_f64; Q];
            for l in 0..Q {
                let j = j0 + l;
                if j > i {
                    mv[l] = 1.0;
                } else if j == i {
                    mv[l] = 0.5;
                    mc[l] = 0.0;
                }
            }
            (load(&mv), load(&mc))
        }
    }
}

/// For a group's columns with factored sums `f` ([`Ldl`]): `s = S⁻¹(m_i − m_j)` (when `GRAD`,
/// else zero), `lnv` the log of `N(m_i; m_j, S)` and `e = exp(lnv)`, by triangular solves:
/// `y = L⁻¹(m_i − m_j)`, `q = Σ y_k² / d_k`, `s = L⁻ᵀ D⁻¹ y`.
#[inline(always)]
unsafe fn pair_ldl<const D: usize, const GRAD: bool>(
    mib: &[V; 6],
    means: &[f64],
    f: &Ldl,
) -> ([V; 6], V, V) {
    // SAFETY: see the function's requirement (AVX2 and FMA on this CPU).
    unsafe {
        let zero = splat(0.0);
        let mut y = [zero; 6];
        let mut z = [zero; 6];
        let mut q = zero;
        for r in 0..D {
            let mut v = vsub(mib[r], load(&means[r * Q..]));
            for k in 0..D {
                if k < r {
                    v = vfnmadd(f.l[lt(r, k)], y[k], v);
                }
            }
            y[r] = v;
            z[r] = vmul(v, f.rd[r]);
            q = vfmadd(v, z[r], q);
        }
        let mut s = [zero; 6];
        if GRAD {
            for rr in 0..D {
                let r = D - 1 - rr;
                let mut v = z[r];
                for k in 0..D {
                    if k > r {
                        v = vfnmadd(f.l[lt(k, r)], s[k], v);
                    }
                }
                s[r] = v;
            }
        }
        let mut ld = to_array(f.det);
        ln_in_place::<true>(&mut ld);
        let lnk = splat(-0.5 * D as f64 * LN_2PI);
        let lnv = vfnmadd(splat(0.5), vadd(load(&ld), q), lnk);
        let mut e = to_array(lnv);
        exp_in_place::<true>(&mut e);
        (s, lnv, load(&e))
    }
}

/// [`pair_ldl`] for the group's block `blk` (means at `means`), or, when the lanes refuse the group,
/// [`pair`] from the one-at-a-time inverses.
#[inline(always)]
unsafe fn pair_solve<const D: usize, const GRAD: bool>(
    pab: &[V; 21],
    mib: &[V; 6],
    (pi, blk, means): (&[f64; 36], &[f64], &[f64]),
    j0: usize,
    valid: usize,
) -> Result<([V; 6], V, V), usize> {
    // SAFETY: see the function's requirement (AVX2 and FMA on this CPU).
    unsafe {
        if let Some(f) = ldl::<D>(pab, blk) {
            return Ok(pair_ldl::<D, GRAD>(mib, means, &f));
        }
        let fa = factor_or_fallback::<D>(pab, pi, blk, j0, valid)?;
        Ok(pair::<D>(mib, means, &fa))
    }
}

/// The pair terms of a group of [`row`]: `s`, the log-density, its exponential, and `S⁻¹` with
/// `HESS` (zeros without: the triangular solves of [`pair_solve`] serve the value and gradient).
///
/// # Safety
/// The CPU has AVX2 and FMA.
#[inline(always)]
#[allow(clippy::type_complexity)]
unsafe fn group<const D: usize, const GRAD: bool, const HESS: bool>(
    pab: &[V; 21],
    mib: &[V; 6],
    a: &RowArgs<'_>,
    blk: &[f64],
    means: &[f64],
    j0: usize,
    valid: usize,
) -> Result<([V; 6], V, V, [V; 21]), usize> {
    // SAFETY: see the function's requirement (AVX2 and FMA on this CPU).
    unsafe {
        if HESS {
            let fa = factor_or_fallback::<D>(pab, &a.pi, blk, j0, valid)?;
            let (s, lnv, e) = pair::<D>(mib, means, &fa);
            Ok((s, lnv, e, fa.inv))
        } else {
            let (s, lnv, e) = pair_solve::<D, GRAD>(pab, mib, (&a.pi, blk, means), j0, valid)?;
            Ok((s, lnv, e, [splat(0.0); 21]))
        }
    }
}

/// Row i of the cost (value returned) and, with `GRAD`, its gradient `grad_i` (D values) and,
/// with `HESS` (which needs `GRAD`), its strip of the Hessian `h` (D rows of J_f·D), for
/// d = D ≤ 6: the same sums as the lane row, see the module doc. The Hessian needs the inverses
/// `S⁻¹` of the covariance sums; without it the sums come from triangular solves instead
/// ([`pair_solve`]: no `L⁻¹`, no `L⁻ᵀ D⁻¹ L⁻¹`), and the value alone takes each f–f pair once
/// (j > i) and the row's own term. `Err(j)` for a covariance sum that is not positive definite
/// (column j of f, then of g).
#[target_feature(enable = "avx2,fma")]
pub(crate) fn row<const D: usize, const GRAD: bool, const HESS: bool>(
    a: &RowArgs<'_>,
    grad_i: &mut [f64],
    h: &mut [MaybeUninit<f64>],
) -> Result<f64, usize> {
    // SAFETY: this function's target features are what every helper requires.
    unsafe {
        let n = a.jf * D;
        let tri = tri_len(D);
        let zero = splat(0.0);
        let (pab, mib) = broadcast_row::<D>(a);
        let mut val = zero;
        let mut gacc = [zero; 6];
        let mut diag = [zero; 21];
        // ---- f–f pairs (absent when λ = 0) ----
        if a.lam == 0.0 {
            if HESS {
                h[..D * n].fill(MaybeUninit::new(0.0));
            }
        } else {
            let cw = a.lam * 2.0 * a.wi;
            let (fb, mb) = (block_len(D, false), Q * D);
            let mut j0 = if GRAD { 0 } else { a.i / Q * Q };
            while j0 < a.jf {
                let q = j0 / Q;
                let blk = &a.fq[q * fb..(q + 1) * fb];
                let (s, _, e, inv) = group::<D, GRAD, HESS>(
                    &pab,
                    &mib,
                    a,
                    blk,
                    &a.fmq[q * mb..(q + 1) * mb],
                    j0,
                    a.jf,
                )?;
                let w = load(&blk[tri * Q..]);
                let base = vmul(vmul(splat(cw), w), e);
                // value: each pair once (j > i) and the row's own term λ w_i² N(0; 0, 2P_i) (half
                // of `base` at j = i); derivatives from every j ≠ i
                let (mv, mc) = ff_masks(j0, a.i);
                val = vfmadd(base, mv, val);
                let c = vmul(base, mc);
                if HESS {
                    // M = c (s sᵀ − S⁻¹) adds to the diagonal block, −M is block (i, j)
                    let mut m = [zero; 21];
                    for r in 0..D {
                        let cs = vmul(c, s[r]);
                        gacc[r] = vsub(gacc[r], cs);
                        for cc in 0..D {
                            if cc <= r {
                                let t = lt(r, cc);
                                // −M, one rounding: exactly the negation of cs·s − c·S⁻¹ rounded
                                m[t] = vfnmadd(cs, s[cc], vmul(c, inv[t]));
                                diag[t] = vsub(diag[t], m[t]);
                            }
                        }
                    }
                    // the block (i, i) written here is zero and is overwritten by the diagonal
                    let lanes = (a.jf - j0).min(Q);
                    store_blocks::<D>(&m, h, n, j0 * D, (0, lanes), D);
                } else if GRAD {
                    for k in 0..D {
                        gacc[k] = vfnmadd(c, s[k], gacc[k]);
                    }
                }
                j0 += Q;
            }
        }
        // ---- f–g cross term and the quadratic (log) term: block diagonal ----
        let gb = block_len(D, true);
        let mut j0 = 0;
        while j0 < a.jg {
            let q = j0 / Q;
            let blk = &a.gq[q * gb..(q + 1) * gb];
            let (s, lnv, e, inv) =
                group::<D, GRAD, HESS>(&pab, &mib, a, blk, &blk[tri * Q..], j0, a.jg)?;
            let w = load(&blk[(tri + D) * Q..]);
            let ww = vmul(splat(a.wi), w);
            let nv = vmul(vmul(splat(a.lam), ww), e);
            let two = splat(2.0);
            let aww = vmul(splat(a.alpha), ww);
            // val += −2 nv − α ww lnv
            val = vfnmadd(two, nv, val);
            val = vfnmadd(aww, lnv, val);
            if GRAD {
                let a2 = vfmadd(two, nv, aww);
                for k in 0..D {
                    gacc[k] = vfmadd(a2, s[k], gacc[k]);
                }
                if HESS {
                    let a1 = vmul(splat(-2.0), nv);
                    for r in 0..D {
                        let a1s = vmul(a1, s[r]);
                        for cc in 0..D {
                            if cc <= r {
                                let t = lt(r, cc);
                                diag[t] = vadd(diag[t], vfmadd(a1s, s[cc], vmul(a2, inv[t])));
                            }
                        }
                    }
                }
            }
            j0 += Q;
        }
        if GRAD {
            for k in 0..D {
                grad_i[k] = fold(gacc[k]);
            }
        }
        if HESS {
            for r in 0..D {
                let out = &mut h[r * n + a.i * D..r * n + a.i * D + D];
                for cc in 0..D {
                    out[cc] = MaybeUninit::new(fold(diag[sym(r, cc)]));
                }
            }
        }
        Ok(fold(val))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::Lcg;

    /// A group of Q lower-packed sums (lane l of entry t at `t·Q + l`) from row-major matrices.
    fn block<const D: usize>(mats: &[[f64; 36]; Q]) -> alloc::vec::Vec<f64> {
        let mut blk = alloc::vec![0.0; block_len(D, false)];
        for (l, m) in mats.iter().enumerate() {
            for r in 0..D {
                for c in 0..=r {
                    blk[lt(r, c) * Q + l] = m[r * D + c];
                }
            }
        }
        blk
    }

    fn spd<const D: usize>(rng: &mut Lcg) -> [f64; 36] {
        let a: alloc::vec::Vec<f64> = (0..D * D).map(|_| rng.next() - 0.5).collect();
        let mut m = [0.0; 36];
        for r in 0..D {
            for c in 0..D {
                let aat: f64 = (0..D).map(|k| a[r * D + k] * a[c * D + k]).sum();
                m[r * D + c] = aat + if r == c { 0.2 } else { 0.0 };
            }
        }
        m
    }

    /// `factor` on `mats` (the row's covariance zero): the inverses and log-determinants, or
    /// `None`.
    fn factored<const D: usize>(mats: &[[f64; 36]; Q]) -> Option<([[f64; Q]; 21], [f64; Q])> {
        let blk = block::<D>(mats);
        // SAFETY: the caller checked `has_avx2_fma()`.
        unsafe {
            let pab = [splat(0.0); 21];
            factor::<D>(&pab, &blk).map(|f| {
                (
                    core::array::from_fn(|t| to_array(f.inv[t])),
                    to_array(f.logdet),
                )
            })
        }
    }

    fn check<const D: usize>(rng: &mut Lcg) {
        let mats: [[f64; 36]; Q] = core::array::from_fn(|_| spd::<D>(rng));
        let (inv, logdet) = factored::<D>(&mats).expect("positive definite lanes");
        for (l, m) in mats.iter().enumerate() {
            let mut s = m[..D * D].to_vec();
            let mut work = [0.0; 36];
            let want_ld = spd_inverse::<D>(&mut s, D, &mut work).expect("SPD");
            assert!((logdet[l] - want_ld).abs() <= 1e-12 * want_ld.abs().max(1.0));
            let scale = s.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
            for r in 0..D {
                for c in 0..D {
                    let got = inv[sym(r, c)][l];
                    assert!(
                        (got - s[r * D + c]).abs() <= 1e-11 * scale,
                        "D = {D}, lane {l}, ({r}, {c}): {got} against {}",
                        s[r * D + c]
                    );
                }
            }
        }
        // each lane in turn made bad: the group is refused
        let mut bad: alloc::vec::Vec<[f64; 36]> = alloc::vec::Vec::new();
        // the identity with entries (k, k) set to v
        let diag = |ks: &[usize], v: f64| {
            let mut m = [0.0; 36];
            for k in 0..D {
                m[k * D + k] = if ks.contains(&k) { v } else { 1.0 };
            }
            m
        };
        for v in [-1.0, 0.0, f64::NAN, f64::INFINITY] {
            bad.push(diag(&[0], v));
            bad.push(diag(&[D - 1], v));
        }
        // determinants out of range
        bad.push(diag(&[0], 1e-301));
        bad.push(diag(&[D - 1], 1e301));
        if D >= 2 {
            // two negative pivots: their product is positive, the pivot test must catch them
            bad.push(diag(&[0, 1], -1.0));
            // an indefinite matrix with a positive diagonal: its second pivot is 1 − 4 < 0
            let mut m = diag(&[], 1.0);
            m[1] = 2.0;
            m[D] = 2.0;
            bad.push(m);
        }
        for b in &bad {
            for l in 0..Q {
                let mut group = mats;
                group[l] = *b;
                assert!(factored::<D>(&group).is_none(), "D = {D}, lane {l}: {b:?}");
            }
        }
    }

    #[test]
    fn ldl_lanes_agree_with_spd_inverse_and_refuse_what_is_not_positive_definite() {
        if !crate::simd::has_avx2_fma() {
            // nothing to run: the kernel is only used on CPUs with AVX2 and FMA
            eprintln!("skipped: this CPU has no AVX2 and FMA, the register kernel's requirement");
            return;
        }
        let mut rng = Lcg(5);
        for _ in 0..20 {
            check::<1>(&mut rng);
            check::<2>(&mut rng);
            check::<3>(&mut rng);
            check::<4>(&mut rng);
            check::<5>(&mut rng);
            check::<6>(&mut rng);
        }
    }
}
