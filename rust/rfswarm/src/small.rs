//! Allocation-free dense kernels for the small (d×d, d ≤ ~10) matrices of per-component math.
//!
//! These sit in the innermost loops of the RFS cost and the GM-PHD update, where a heap
//! allocation per call (as `nalgebra::DMatrix` would do) costs more than the arithmetic. Callers
//! pass a compile-time `D` (1..=6) when they can, so loops unroll; `D = 0` means "runtime size".
//! Checked against nalgebra in the tests below.

use crate::math::ln;

/// Effective size: the const `D` if non-zero, else the runtime `d`.
#[inline(always)]
pub(crate) const fn dsz<const D: usize>(d: usize) -> usize {
    if D == 0 { d } else { D }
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
