//! Allocation-free dense kernels for the small (d×d, d ≤ ~10) matrices of per-component math.
//!
//! These sit in the innermost loops of the RFS cost and the GM-PHD update, where a heap
//! allocation per call (as `nalgebra::DMatrix` would do) costs more than the arithmetic. Callers
//! pass a compile-time `D` (1..=6) when they can, so loops unroll; `D = 0` means "runtime size".
//! Checked against nalgebra in the tests below.

use alloc::vec::Vec;

use crate::math::ln;
use crate::simd::madd;

/// Effective size: the const `D` if non-zero, else the runtime `d`.
#[inline(always)]
pub(crate) const fn dsz<const D: usize>(d: usize) -> usize {
    if D == 0 { d } else { D }
}

/// `n` zeroed scratch values: the front of `stack` when they fit (no allocation), else `heap`
/// resized to `n`. The caller declares both, so the slice lives as long as they do.
#[inline(always)]
pub(crate) fn scratch<'a>(stack: &'a mut [f64], heap: &'a mut Vec<f64>, n: usize) -> &'a mut [f64] {
    if n <= stack.len() {
        &mut stack[..n]
    } else {
        heap.clear();
        heap.resize(n, 0.0);
        &mut heap[..]
    }
}

/// In-place Cholesky `S = L Lᵀ` of a row-major d×d matrix (lower triangle used and overwritten
/// with L; the strict upper triangle is zeroed). Returns `ln det S`, or `None` if S is not
/// (numerically) positive definite.
#[inline]
pub(crate) fn cholesky<const D: usize>(s: &mut [f64], d: usize) -> Option<f64> {
    let d = dsz::<D>(d);
    let s = &mut s[..d * d];
    // ln det S = 2 ln Π l_jj: one logarithm per factorization (a logarithm per diagonal entry
    // was the largest single cost of factoring many small covariance sums); the running product
    // is folded into `logsum` before it could over- or underflow.
    let mut logsum = 0.0;
    let mut prod = 1.0;
    for j in 0..d {
        let mut diag = s[j * d + j];
        for k in 0..j {
            diag -= s[j * d + k] * s[j * d + k];
        }
        if diag.is_nan() || diag <= 0.0 || !diag.is_finite() {
            return None;
        }
        let ljj = crate::math::sqrt(diag);
        s[j * d + j] = ljj;
        prod *= ljj;
        if !(1e-150..=1e150).contains(&prod) {
            logsum += ln(prod);
            prod = 1.0;
        }
        for i in (j + 1)..d {
            let mut v = s[i * d + j];
            for k in 0..j {
                v -= s[i * d + k] * s[j * d + k];
            }
            s[i * d + j] = v / ljj;
        }
        for i in 0..j {
            s[i * d + j] = 0.0;
        }
    }
    Some(2.0 * (logsum + ln(prod)))
}

/// Inverse of an SPD matrix by Cholesky: on return `s` holds `S⁻¹` (full, symmetric) and the
/// result is `ln det S`. `work` must hold at least d·d values.
#[inline]
pub(crate) fn spd_inverse<const D: usize>(
    s: &mut [f64],
    d: usize,
    work: &mut [f64],
) -> Option<f64> {
    let d = dsz::<D>(d);
    let logdet = cholesky::<D>(s, d)?;
    let w = &mut work[..d * d];
    lower_inverse::<D>(s, d, w);
    // S⁻¹ = L⁻ᵀ L⁻¹
    for r in 0..d {
        for c in r..d {
            let mut v = 0.0;
            for k in c..d {
                v += w[k * d + r] * w[k * d + c];
            }
            s[r * d + c] = v;
            s[c * d + r] = v;
        }
    }
    Some(logdet)
}

/// Lanes of [`spd_inverse_lanes`]: eight matrices at once.
pub(crate) const SPD_LANES: usize = 8;

/// [`spd_inverse`] of `SPD_LANES` d×d matrices at once (d = D ≤ 6), lane-interleaved:
/// `s[t][l]` is entry t (row-major) of matrix l. Each scalar step of the factorization, the
/// triangular inverse and `L⁻ᵀL⁻¹` becomes one operation on eight lanes, which the compiler keeps
/// in vector registers (a single 6×6 factorization is a chain of dependent square roots and
/// divisions; eight independent ones fill the pipeline), and it divides once per diagonal entry
/// (multiplying by 1/l_jj elsewhere), so results agree with `spd_inverse` to rounding, not bitwise. On return `s` holds the inverses and
/// `logdet` the `ln det S`. Returns false when a lane is not (numerically) positive definite or its
/// determinant leaves [1e-300, 1e300]: the caller then redoes the group one matrix at a time with
/// [`spd_inverse`] (which also finds the failing index).
#[inline(always)]
pub(crate) fn spd_inverse_lanes<const D: usize, const F: bool>(
    s: &mut [[f64; SPD_LANES]; 36],
    logdet: &mut [f64; SPD_LANES],
) -> bool {
    let mut rdiag = [[0.0_f64; SPD_LANES]; 6];
    if !spd_cholesky_lanes::<D, F>(s, logdet, &mut rdiag) {
        return false;
    }
    // W = L⁻¹ (lower), column by column
    let mut w = [[0.0_f64; SPD_LANES]; 36];
    lower_inverse_lanes_col::<D, 0, F>(s, &rdiag, &mut w);
    lower_inverse_lanes_col::<D, 1, F>(s, &rdiag, &mut w);
    lower_inverse_lanes_col::<D, 2, F>(s, &rdiag, &mut w);
    lower_inverse_lanes_col::<D, 3, F>(s, &rdiag, &mut w);
    lower_inverse_lanes_col::<D, 4, F>(s, &rdiag, &mut w);
    lower_inverse_lanes_col::<D, 5, F>(s, &rdiag, &mut w);
    // S⁻¹ = Wᵀ W, row by row
    gram_lanes_row::<D, 0, F>(&w, s);
    gram_lanes_row::<D, 1, F>(&w, s);
    gram_lanes_row::<D, 2, F>(&w, s);
    gram_lanes_row::<D, 3, F>(&w, s);
    gram_lanes_row::<D, 4, F>(&w, s);
    gram_lanes_row::<D, 5, F>(&w, s);
    true
}

/// The Cholesky part of [`spd_inverse_lanes`]: on return the lower triangle of `s` holds the
/// factors L (the strict upper triangle is left as it was), `rdiag` the reciprocals `1/l_jj` and
/// `logdet` the `ln det S`; false as there.
#[inline(always)]
pub(crate) fn spd_cholesky_lanes<const D: usize, const F: bool>(
    s: &mut [[f64; SPD_LANES]; 36],
    logdet: &mut [f64; SPD_LANES],
    rdiag: &mut [[f64; SPD_LANES]; 6],
) -> bool {
    let mut prod = [1.0_f64; SPD_LANES];
    // 1 / l_jj, shared by the factorization and the triangular inverse (six divisions per matrix
    // instead of 21: the divisions were the largest cost)
    // Cholesky, lower triangle in place (row-major index r·D + c), one column per call: each
    // call's loops have constant trip counts, so the whole factorization unrolls (with loops
    // over `0..j` the compiler kept them, with their index arithmetic and bounds checks)
    chol_lanes_col::<D, 0, F>(s, rdiag, &mut prod);
    chol_lanes_col::<D, 1, F>(s, rdiag, &mut prod);
    chol_lanes_col::<D, 2, F>(s, rdiag, &mut prod);
    chol_lanes_col::<D, 3, F>(s, rdiag, &mut prod);
    chol_lanes_col::<D, 4, F>(s, rdiag, &mut prod);
    chol_lanes_col::<D, 5, F>(s, rdiag, &mut prod);
    // One test per lane, on the product of the pivots' square roots: a negative or NaN pivot
    // makes its square root, and so the product, NaN; a zero pivot makes it 0 and an infinite one
    // ∞ or NaN (∞·0); each fails the range test, as does a determinant outside [1e-300, 1e300].
    // (A test per pivot, eight scalar comparisons for each of the d columns, had been a tenth of
    // the general-covariance RFS cost.)
    let mut ok = true;
    for l in 0..SPD_LANES {
        ok &= (prod[l] > 1e-150) & (prod[l] < 1e150);
    }
    if !ok {
        return false;
    }
    // (a vectorized logarithm: eight libm calls had been a twentieth of the RFS cost)
    *logdet = prod;
    crate::math::ln_in_place::<F>(logdet);
    for l in 0..SPD_LANES {
        logdet[l] *= 2.0;
    }
    true
}

/// Column J of the lane Cholesky of [`spd_inverse_lanes`] (nothing for J ≥ D), its pivots' square
/// roots multiplied into `prod` (which [`spd_cholesky_lanes`] then tests).
#[inline(always)]
fn chol_lanes_col<const D: usize, const J: usize, const F: bool>(
    s: &mut [[f64; SPD_LANES]; 36],
    rdiag: &mut [[f64; SPD_LANES]; 6],
    prod: &mut [f64; SPD_LANES],
) {
    if J >= D {
        return;
    }
    let mut diag = s[J * D + J];
    for k in 0..J {
        let ljk = s[J * D + k];
        for l in 0..SPD_LANES {
            diag[l] = madd::<F>(-ljk[l], ljk[l], diag[l]);
        }
    }
    for l in 0..SPD_LANES {
        let v = crate::math::sqrt(diag[l]);
        s[J * D + J][l] = v;
        prod[l] *= v;
        rdiag[J][l] = 1.0 / v;
    }
    for i in (J + 1)..D {
        let mut v = s[i * D + J];
        for k in 0..J {
            let (a, b) = (s[i * D + k], s[J * D + k]);
            for l in 0..SPD_LANES {
                v[l] = madd::<F>(-a[l], b[l], v[l]);
            }
        }
        for l in 0..SPD_LANES {
            s[i * D + J][l] = v[l] * rdiag[J][l];
        }
    }
}

/// Column C of `W = L⁻¹` in [`spd_inverse_lanes`] (nothing for C ≥ D). The sums run over
/// `C..r`, written as a constant range with a condition that folds once the loops unroll.
#[inline(always)]
fn lower_inverse_lanes_col<const D: usize, const C: usize, const F: bool>(
    s: &[[f64; SPD_LANES]; 36],
    rdiag: &[[f64; SPD_LANES]; 6],
    w: &mut [[f64; SPD_LANES]; 36],
) {
    if C >= D {
        return;
    }
    w[C * D + C] = rdiag[C];
    for r in (C + 1)..D {
        let mut v = [0.0_f64; SPD_LANES];
        for k in C..D {
            if k < r {
                let (a, b) = (s[r * D + k], w[k * D + C]);
                for l in 0..SPD_LANES {
                    v[l] = madd::<F>(-a[l], b[l], v[l]);
                }
            }
        }
        for l in 0..SPD_LANES {
            w[r * D + C][l] = v[l] * rdiag[r][l];
        }
    }
}

/// Row R of `S⁻¹ = WᵀW` in [`spd_inverse_lanes`] (and its mirror column; nothing for R ≥ D):
/// entry (R, c) is `Σ_{k ≥ c} w_kR w_kc`, summed upwards from k = c.
#[inline(always)]
fn gram_lanes_row<const D: usize, const R: usize, const F: bool>(
    w: &[[f64; SPD_LANES]; 36],
    s: &mut [[f64; SPD_LANES]; 36],
) {
    if R >= D {
        return;
    }
    for c in R..D {
        let mut v = [0.0_f64; SPD_LANES];
        for k in 0..D {
            if k >= c {
                let (a, b) = (w[k * D + R], w[k * D + c]);
                for l in 0..SPD_LANES {
                    v[l] = madd::<F>(a[l], b[l], v[l]);
                }
            }
        }
        s[R * D + c] = v;
        s[c * D + R] = v;
    }
}

/// `inv ← L⁻¹` of a lower-triangular row-major d×d `L` (strict upper triangle of `inv` zeroed), by
/// forward substitution column by column.
#[inline]
pub(crate) fn lower_inverse<const D: usize>(l: &[f64], d: usize, inv: &mut [f64]) {
    let d = dsz::<D>(d);
    let (l, inv) = (&l[..d * d], &mut inv[..d * d]);
    inv.fill(0.0);
    for c in 0..d {
        inv[c * d + c] = 1.0 / l[c * d + c];
        for r in (c + 1)..d {
            let mut v = 0.0;
            for k in c..r {
                v -= l[r * d + k] * inv[k * d + c];
            }
            inv[r * d + c] = v / l[r * d + r];
        }
    }
}

/// `y = M x` for row-major d×d `M`.
#[inline(always)]
pub(crate) fn matvec<const D: usize>(m: &[f64], x: &[f64], y: &mut [f64], d: usize) {
    let d = dsz::<D>(d);
    let m = &m[..d * d];
    let x = &x[..d];
    for (r, yr) in y[..d].iter_mut().enumerate() {
        let row = &m[r * d..r * d + d];
        let mut acc = 0.0;
        for c in 0..d {
            acc += row[c] * x[c];
        }
        *yr = acc;
    }
}

#[inline(always)]
pub(crate) fn dot<const D: usize>(a: &[f64], b: &[f64], d: usize) -> f64 {
    let d = dsz::<D>(d);
    let (a, b) = (&a[..d], &b[..d]);
    let mut acc = 0.0;
    for k in 0..d {
        acc += a[k] * b[k];
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lanes_agree_with_one_at_a_time() {
        use crate::testing::Lcg;
        // F: the fused multiply-adds of the AVX2 build (here through `mul_add`, whatever the CPU)
        fn run<const D: usize, const F: bool>(seed: u64) {
            let mut st = Lcg(seed);
            let mut rnd = || st.next() - 0.5;
            let dd = D * D;
            let mut lanes = [[0.0_f64; SPD_LANES]; 36];
            let mut mats = vec![vec![0.0; dd]; SPD_LANES];
            for m in mats.iter_mut() {
                let a: Vec<f64> = (0..dd).map(|_| rnd()).collect();
                for r in 0..D {
                    for c in 0..D {
                        let v: f64 = (0..D).map(|k| a[r * D + k] * a[c * D + k]).sum();
                        m[r * D + c] = v + if r == c { 0.1 } else { 0.0 };
                    }
                }
            }
            for (l, m) in mats.iter().enumerate() {
                for t in 0..dd {
                    lanes[t][l] = m[t];
                }
            }
            let mut ld = [0.0; SPD_LANES];
            assert!(spd_inverse_lanes::<D, F>(&mut lanes, &mut ld));
            let mut work = vec![0.0; dd];
            for (l, m) in mats.iter_mut().enumerate() {
                let s0 = m.clone();
                let want = spd_inverse::<D>(m, D, &mut work).unwrap();
                assert!(
                    (ld[l] - want).abs() <= 1e-12 * want.abs().max(1.0),
                    "D={D} lane {l}"
                );
                let scale = m.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
                for t in 0..dd {
                    assert!(
                        (lanes[t][l] - m[t]).abs() <= 1e-12 * scale,
                        "D={D} lane {l} t={t}"
                    );
                }
                // and it is an inverse
                for r in 0..D {
                    for c in 0..D {
                        let v: f64 = (0..D).map(|k| s0[r * D + k] * lanes[k * D + c][l]).sum();
                        let e = if r == c { 1.0 } else { 0.0 };
                        assert!((v - e).abs() <= 1e-9, "D={D} lane {l} ({r},{c}) {v}");
                    }
                }
            }
            // one lane not positive definite: the group is refused, whichever pivot fails and
            // however (negative, zero, NaN, infinite; the last pivot of an indefinite matrix
            // with a positive diagonal)
            let last = D - 1;
            let cases: [(usize, usize, f64); 6] = [
                (0, 0, -1.0),
                (last, last, 0.0),
                (last, last, f64::NAN),
                (0, 0, f64::INFINITY),
                (last, last, -1e-3),
                (last, 0, 2.0),
            ];
            for (r, c, v) in cases {
                if D == 1 && v == 2.0 {
                    // (no off-diagonal entry: (last, 0) is the positive pivot itself)
                    continue;
                }
                let mut bad = [[0.0_f64; SPD_LANES]; 36];
                for l in 0..SPD_LANES {
                    for i in 0..D {
                        bad[i * D + i][l] = 1.0;
                    }
                }
                bad[r * D + c][3] = v;
                bad[c * D + r][3] = v;
                assert!(
                    !spd_inverse_lanes::<D, F>(&mut bad, &mut ld),
                    "D={D} ({r},{c}) = {v}"
                );
            }
        }
        run::<1, false>(1);
        run::<2, false>(2);
        run::<3, false>(3);
        run::<4, false>(4);
        run::<5, false>(5);
        run::<6, false>(6);
        run::<1, true>(7);
        run::<2, true>(8);
        run::<6, true>(9);
    }
    use nalgebra::DMatrix;

    #[test]
    fn inverse_matches_nalgebra() {
        for d in 1..=7 {
            let mut a = DMatrix::<f64>::zeros(d, d);
            for r in 0..d {
                for c in 0..d {
                    a[(r, c)] = ((r * 7 + c * 3) % 5) as f64 * 0.3 - 0.4;
                }
            }
            let s = &a * a.transpose() + DMatrix::identity(d, d) * 0.7;
            let mut flat: Vec<f64> = (0..d * d).map(|k| s[(k / d, k % d)]).collect();
            let mut work = vec![0.0; d * d];
            let logdet = spd_inverse::<0>(&mut flat, d, &mut work).unwrap();
            let inv = s.clone().try_inverse().unwrap();
            for k in 0..d * d {
                assert!((flat[k] - inv[(k / d, k % d)]).abs() < 1e-12 * (1.0 + inv.amax()));
            }
            assert!((logdet - s.determinant().ln()).abs() < 1e-12 * (1.0 + logdet.abs()));
        }
    }

    #[test]
    fn log_determinant_at_extreme_scales() {
        // diagonal entries whose product over- or underflows f64 (1e±200 each, d = 6)
        for scale in [1e-200_f64, 1e-60, 1.0, 1e60, 1e200] {
            let d = 6;
            let mut m = vec![0.0; d * d];
            let mut want = 0.0;
            for j in 0..d {
                let v = scale * (1.0 + j as f64);
                m[j * d + j] = v;
                want += v.ln();
            }
            let got = cholesky::<6>(&mut m, d).unwrap();
            assert!(
                (got - want).abs() <= 1e-13 * want.abs().max(1.0),
                "{scale}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn indefinite_is_refused() {
        let mut m = vec![1.0, 2.0, 2.0, 1.0];
        let mut w = vec![0.0; 4];
        assert!(spd_inverse::<2>(&mut m, 2, &mut w).is_none());
    }
}
