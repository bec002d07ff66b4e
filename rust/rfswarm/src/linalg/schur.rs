//! Bartels–Stewart on a complex triangular Schur form: the solvers' path for the discrete
//! Lyapunov equations the doubling and sign-function iterations cannot take (the Sylvester and
//! continuous Lyapunov equations take the real form, `real_schur.rs`, whose block recursion
//! is simpler for them), and the singularity test's eigenvalues.
//!
//! The fast solvers in [`crate::lyapunov`] need the spectrum of `a` (and `b`) in one open
//! half-plane, or inside (or outside) the unit circle, and one scaling that suits both sides.
//! SciPy's solvers need only a unique solution: `λ_i(a) + λ_j(b) ≠ 0`, `λ_i λ_j ≠ 1`. This module
//! closes that gap. nalgebra's real Schur form `a = U T Uᵀ` (Francis double-shift QR, unblocked:
//! slow at large n, but only the inputs the iterations refuse come here) is made complex upper
//! triangular by one unitary 2×2 rotation per complex-conjugate block (MATLAB's `rsf2csf`), and
//! the transformed equation is solved column by column by triangular back substitution, O(n³).
//!
//! Complex arithmetic here avoids `num_complex`'s division and modulus, which square the entries
//! and overflow beyond 1e154 (the solvers accept any finite input).

use alloc::format;
use alloc::vec;
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par, c64};

use super::real_schur::RealSchur;
use crate::error::{Error, Result};

const ZERO: c64 = c64 { re: 0.0, im: 0.0 };

fn cabs(z: c64) -> f64 {
    let (x, y) = (z.re.abs(), z.im.abs());
    let m = x.max(y);
    if m == 0.0 || !m.is_finite() {
        return m;
    }
    let (x, y) = (x / m, y / m);
    m * crate::math::sqrt(x * x + y * y)
}

/// `p / q` by Smith's algorithm (no squares of the entries).
fn cdiv(p: c64, q: c64) -> c64 {
    if q.re.abs() >= q.im.abs() {
        let r = q.im / q.re;
        let d = q.re + q.im * r;
        c64::new((p.re + p.im * r) / d, (p.im - p.re * r) / d)
    } else {
        let r = q.re / q.im;
        let d = q.re * r + q.im;
        c64::new((p.re * r + p.im) / d, (p.im * r - p.re) / d)
    }
}

/// `a = W T Wᴴ` with `W` unitary and `T` upper triangular.
pub(crate) struct ComplexSchur {
    w: Mat<c64>,
    t: Mat<c64>,
    /// largest modulus on the diagonal of `T` (the spectral radius of `a`)
    rho: f64,
}

impl ComplexSchur {
    /// From the real Schur form ([`RealSchur`]: Francis QR and the quasi-triangular check),
    /// each 2×2 block rotated to upper triangular form.
    pub(crate) fn new(a: MatRef<'_, f64>, arg: &str) -> Result<Self> {
        let n = a.nrows();
        let rs = RealSchur::new(a, arg)?;
        let (u, t, blocks) = rs.parts();
        let mut w = Mat::from_fn(n, n, |i, j| c64::new(u[(i, j)], 0.0));
        let mut tc = Mat::from_fn(n, n, |i, j| c64::new(t[(i, j)], 0.0));
        for &(k, size) in blocks {
            if size == 2 {
                triangularize_block(&mut tc, &mut w, k);
            }
        }
        let rho = (0..n).map(|i| cabs(tc[(i, i)])).fold(0.0, f64::max);
        Ok(Self { w, t: tc, rho })
    }
}

impl ComplexSchur {
    /// The eigenvalues of `a` (the diagonal of `T`).
    pub(crate) fn eigenvalues(&self) -> alloc::vec::Vec<c64> {
        (0..self.t.nrows()).map(|i| self.t[(i, i)]).collect()
    }
}

/// Relative separation below which a Lyapunov or Sylvester operator counts as singular: its
/// smallest eigenvalue (`λ_i + μ_j`, or `λ_i λ_j − 1`) is then at the rounding level of the
/// computed eigenvalues, and any answer is dominated by rounding (entries of order 1/ε).
const SEPARATION_TOL: f64 = 1e-12;

/// `Singular` (with `what`) when the operator of the eigenvalues `la` (of `a`) and `lb` (of the
/// right-hand factor: `b`, or `aᵀ`) is singular to working precision: for the continuous form
/// (`a x + x b`) an eigenvalue sum `λ_i + μ_j` below [`SEPARATION_TOL`] times `max(|λ_i|, |μ_j|)`,
/// for the discrete form (`a x aᵀ − x`) a product `λ_i μ_j` within that of 1. Complex pairs on the
/// unit circle (or the imaginary axis) are caught here; the backward error of a computed answer
/// does not see them (it is small relative to the huge `x`).
pub(crate) fn check_separation(la: &[c64], lb: &[c64], discrete: bool, what: &str) -> Result<()> {
    let mut worst = f64::INFINITY;
    for &l in la {
        for &m in lb {
            let sep = if discrete {
                cabs(l * m - c64::new(1.0, 0.0)) / cabs(l * m).max(1.0)
            } else {
                cabs(l + m) / cabs(l).max(cabs(m)).max(f64::MIN_POSITIVE)
            };
            worst = worst.min(sep);
        }
    }
    if worst <= SEPARATION_TOL {
        return Err(Error::Singular {
            what: format!("{what} (relative eigenvalue separation {worst:.1e})"),
        });
    }
    Ok(())
}

/// Solution growth above which a computed solution is checked for a singular operator: a
/// well-separated equation has `‖x‖ ‖op‖ ≤ cond(op) ‖q‖`, so a solution 10¹⁰ times the data is
/// either badly conditioned or the sum of order 1/ε that a singular operator yields; only then is
/// the Schur form (about 25n³ flops) computed for [`check_separation`].
const GROWTH_CHECK: f64 = 1e10;

/// Whether `x` (with the operator's norm `op_norm`) has grown past [`GROWTH_CHECK`] times `q`.
pub(crate) fn grown(x: &Mat<f64>, op_norm: f64, q: MatRef<'_, f64>) -> bool {
    let nx = x.as_ref().norm_l2();
    !nx.is_finite() || nx * op_norm > GROWTH_CHECK * q.norm_l2()
}

/// Rotate the 2×2 diagonal block at `k` of `t` (a complex-conjugate or real pair) to upper
/// triangular form by a unitary `G` whose first column is an eigenvector: `t ← Gᴴ t G`, `w ← w G`.
fn triangularize_block(t: &mut Mat<c64>, w: &mut Mat<c64>, k: usize) {
    let n = t.nrows();
    let (p, b, c, d) = (
        t[(k, k)].re,
        t[(k, k + 1)].re,
        t[(k + 1, k)].re,
        t[(k + 1, k + 1)].re,
    );
    let (mu, h) = (0.5 * (p + d), 0.5 * (p - d));
    // discriminant h² + bc without overflow: scaled by the block's largest entry
    let s = p.abs().max(b.abs()).max(c.abs()).max(d.abs());
    let (hs, bs, cs) = (h / s, b / s, c / s);
    let disc = hs * hs + bs * cs;
    let lam = if disc >= 0.0 {
        // real pair: the eigenvalue farther from p keeps λ − p free of cancellation
        let r = s * crate::math::sqrt(disc);
        c64::new(mu + if h >= 0.0 { -r } else { r }, 0.0)
    } else {
        c64::new(mu, s * crate::math::sqrt(-disc))
    };
    // (t − λI) v = 0: v = (b, λ − p) or (λ − d, c), whichever is larger
    let v1 = (c64::new(b, 0.0), lam - c64::new(p, 0.0));
    let v2 = (lam - c64::new(d, 0.0), c64::new(c, 0.0));
    let nv1 = cabs(v1.0).max(cabs(v1.1));
    let nv2 = cabs(v2.0).max(cabs(v2.1));
    let (x, y) = if nv1 >= nv2 { v1 } else { v2 };
    let m = nv1.max(nv2);
    let (x, y) = (x / m, y / m);
    let nrm = crate::math::sqrt(x.norm_sqr() + y.norm_sqr());
    let (g0, g1) = (x / nrm, y / nrm);
    // G = [[g0, −conj g1], [g1, conj g0]]
    for j in k..n {
        let (u, v) = (t[(k, j)], t[(k + 1, j)]);
        t[(k, j)] = g0.conj() * u + g1.conj() * v;
        t[(k + 1, j)] = -g1 * u + g0 * v;
    }
    let rot_cols = |m: &mut Mat<c64>, rows: usize| {
        for i in 0..rows {
            let (u, v) = (m[(i, k)], m[(i, k + 1)]);
            m[(i, k)] = u * g0 + v * g1;
            m[(i, k + 1)] = -u * g1.conj() + v * g0.conj();
        }
    };
    rot_cols(t, k + 2);
    rot_cols(w, n);
    t[(k + 1, k)] = ZERO;
}

/// Solve `(α T + β I) y = r` in place, `T` upper triangular (column-oriented back substitution).
/// `Singular` when a pivot vanishes to rounding level.
fn back_sub(
    t: &Mat<c64>,
    rho: f64,
    alpha: c64,
    beta: c64,
    r: &mut [c64],
    what: &str,
) -> Result<()> {
    let tol = 4.0 * f64::EPSILON * (cabs(alpha) * rho + cabs(beta));
    for i in (0..r.len()).rev() {
        let piv = alpha * t[(i, i)] + beta;
        if cabs(piv) <= tol {
            return Err(Error::Singular { what: what.into() });
        }
        let yi = cdiv(r[i], piv);
        r[i] = yi;
        if yi != ZERO {
            let ay = alpha * yi;
            for (l, rl) in r[..i].iter_mut().enumerate() {
                *rl -= t[(l, i)] * ay;
            }
        }
    }
    Ok(())
}

fn complexify(q: MatRef<'_, f64>) -> Mat<c64> {
    Mat::from_fn(q.nrows(), q.ncols(), |i, j| c64::new(q[(i, j)], 0.0))
}

/// `l · m · r` in complex arithmetic.
fn triple(l: MatRef<'_, c64>, m: MatRef<'_, c64>, r: MatRef<'_, c64>) -> Mat<c64> {
    let mut t = Mat::<c64>::zeros(l.nrows(), m.ncols());
    matmul(
        t.as_mut(),
        Accum::Replace,
        l,
        m,
        c64::new(1.0, 0.0),
        Par::Seq,
    );
    let mut out = Mat::<c64>::zeros(l.nrows(), r.ncols());
    matmul(
        out.as_mut(),
        Accum::Replace,
        t.as_ref(),
        r,
        c64::new(1.0, 0.0),
        Par::Seq,
    );
    out
}

fn real_part(x: &Mat<c64>) -> Mat<f64> {
    Mat::from_fn(x.nrows(), x.ncols(), |i, j| x[(i, j)].re)
}

/// `a x + x b = q` for any `a`, `b` with `λ_i(a) + λ_j(b) ≠ 0`: both Schur forms once, then any
/// number of right-hand sides (the refinement steps reuse them). The solvers use the real form
/// ([`super::real_schur::RealSylvester`]); this one is its cross-check in the tests.
#[cfg(test)]
pub(crate) struct SylvesterSchur {
    sa: ComplexSchur,
    sb: ComplexSchur,
}

#[cfg(test)]
impl SylvesterSchur {
    pub(crate) fn new(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Result<Self> {
        Ok(Self {
            sa: ComplexSchur::new(a, "a")?,
            sb: ComplexSchur::new(b, "b")?,
        })
    }

    pub(crate) fn solve(&self, q: MatRef<'_, f64>) -> Result<Mat<f64>> {
        let (sa, sb) = (&self.sa, &self.sb);
        let (n, m) = (sa.t.nrows(), sb.t.nrows());
        // Wₐᴴ q W_b, then Tₐ Y + Y T_b = C column by column
        let mut y = triple(
            sa.w.adjoint().to_owned().as_ref(),
            complexify(q).as_ref(),
            sb.w.as_ref(),
        );
        let rho = sa.rho + sb.rho;
        let mut r = vec![ZERO; n];
        for j in 0..m {
            r.copy_from_slice(y.col_as_slice(j));
            for k in 0..j {
                let s = sb.t[(k, j)];
                if s != ZERO {
                    for (ri, &yk) in r.iter_mut().zip(y.col_as_slice(k)) {
                        *ri -= yk * s;
                    }
                }
            }
            back_sub(
                &sa.t,
                rho,
                c64::new(1.0, 0.0),
                sb.t[(j, j)],
                &mut r,
                "a x + x b = q: a and −b share an eigenvalue (no unique solution)",
            )?;
            y.col_as_slice_mut(j).copy_from_slice(&r);
        }
        Ok(real_part(&triple(
            sa.w.as_ref(),
            y.as_ref(),
            sb.w.adjoint().to_owned().as_ref(),
        )))
    }
}

#[cfg(test)]
fn sylvester(a: MatRef<'_, f64>, b: MatRef<'_, f64>, q: MatRef<'_, f64>) -> Result<Mat<f64>> {
    SylvesterSchur::new(a, b)?.solve(q)
}

/// `a x + x aᵀ = q` (`discrete = false`) or `a x aᵀ − x + q = 0` (`discrete = true`) for any `a`
/// with `λ_i + λ_j ≠ 0`, resp. `λ_i λ_j ≠ 1`. With `a = W T Wᴴ` and `x = W Y Wᵀ` (note `Wᵀ W̄ = I`)
/// the equations become `T Y + Y Tᵀ = C` and `T Y Tᵀ − Y = −C`, `C = Wᴴ q W̄`, solved for the
/// columns of `Y` from the last to the first.
pub(crate) struct LyapunovSchur {
    s: ComplexSchur,
    discrete: bool,
}

impl LyapunovSchur {
    #[cfg(test)]
    pub(crate) fn new(a: MatRef<'_, f64>, discrete: bool) -> Result<Self> {
        Ok(Self::from_schur(ComplexSchur::new(a, "a")?, discrete))
    }

    /// From the Schur form of `a`.
    pub(crate) fn from_schur(s: ComplexSchur, discrete: bool) -> Self {
        Self { s, discrete }
    }

    pub(crate) fn solve(&self, q: MatRef<'_, f64>) -> Result<Mat<f64>> {
        let (w, t) = (&self.s.w, &self.s.t);
        let n = t.nrows();
        let wbar = Mat::from_fn(n, n, |i, j| w[(i, j)].conj());
        let mut y = triple(
            w.adjoint().to_owned().as_ref(),
            complexify(q).as_ref(),
            wbar.as_ref(),
        );
        let mut r = vec![ZERO; n];
        let mut s = vec![ZERO; n];
        let (what_c, what_d) = (
            "a x + x aᵀ = q: two eigenvalues of a sum to zero (no unique solution)",
            "a x aᵀ − x + q = 0: two eigenvalues of a have product one (no unique solution)",
        );
        for j in (0..n).rev() {
            // s = Σ_{k>j} T[j,k] y_k
            s.iter_mut().for_each(|v| *v = ZERO);
            for k in j + 1..n {
                let c = t[(j, k)];
                if c != ZERO {
                    for (si, &yk) in s.iter_mut().zip(y.col_as_slice(k)) {
                        *si += yk * c;
                    }
                }
            }
            let cj = y.col_as_slice(j);
            if self.discrete {
                // (T_jj T − I) y_j = −c_j − T s
                for i in 0..n {
                    let mut ts = ZERO;
                    for l in i..n {
                        ts += t[(i, l)] * s[l];
                    }
                    r[i] = -cj[i] - ts;
                }
                back_sub(
                    t,
                    self.s.rho,
                    t[(j, j)],
                    c64::new(-1.0, 0.0),
                    &mut r,
                    what_d,
                )?;
            } else {
                // (T + T_jj I) y_j = c_j − s
                for i in 0..n {
                    r[i] = cj[i] - s[i];
                }
                back_sub(
                    t,
                    2.0 * self.s.rho,
                    c64::new(1.0, 0.0),
                    t[(j, j)],
                    &mut r,
                    what_c,
                )?;
            }
            y.col_as_slice_mut(j).copy_from_slice(&r);
        }
        let wt = w.transpose();
        Ok(real_part(&triple(w.as_ref(), y.as_ref(), wt)))
    }
}

/// Largest entry of `W T Wᴴ − a` and of the strictly lower part of `T` (for tests).
#[cfg(test)]
fn schur_residual(a: MatRef<'_, f64>) -> f64 {
    let s = ComplexSchur::new(a, "a").unwrap();
    let back = triple(
        s.w.as_ref(),
        s.t.as_ref(),
        s.w.adjoint().to_owned().as_ref(),
    );
    let mut m = 0.0_f64;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            m = m.max(cabs(back[(i, j)] - c64::new(a[(i, j)], 0.0)));
            if i > j {
                m = m.max(cabs(s.t[(i, j)]));
            }
        }
    }
    m
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn lcg_matrix(n: usize, m: usize, seed: u64) -> Mat<f64> {
        let mut s = crate::testing::Lcg(seed);
        Mat::from_fn(n, m, |_, _| s.next() - 0.5)
    }

    #[test]
    fn complex_schur_reconstructs_and_is_triangular() {
        for &n in &[1usize, 2, 3, 7, 20] {
            let a = lcg_matrix(n, n, 11 + n as u64);
            let r = schur_residual(a.as_ref());
            assert!(r <= 1e-13, "n={n} residual {r}");
        }
        // a rotation: one complex-conjugate pair
        let a = Mat::from_fn(2, 2, |i, j| [[0.0, 2.0], [-3.0, 0.5]][i][j]);
        assert!(schur_residual(a.as_ref()) <= 1e-14);
    }

    #[test]
    fn mixed_spectra_are_solved() {
        let n = 6;
        let mut a = lcg_matrix(n, n, 3);
        for i in 0..n {
            a[(i, i)] += if i % 2 == 0 { 2.0 } else { -2.0 };
        }
        let b = lcg_matrix(4, 4, 5) + Mat::<f64>::identity(4, 4) * 0.3;
        let q = lcg_matrix(n, 4, 9);
        let x = sylvester(a.as_ref(), b.as_ref(), q.as_ref()).unwrap();
        let res = (&a * &x + &x * &b - &q).norm_max();
        assert!(res <= 1e-12, "sylvester residual {res}");
        let qs = lcg_matrix(n, n, 13);
        let xc = LyapunovSchur::new(a.as_ref(), false)
            .unwrap()
            .solve(qs.as_ref())
            .unwrap();
        let res = (&a * &xc + &xc * a.transpose() - &qs).norm_max();
        assert!(res <= 1e-12, "lyapunov residual {res}");
        let ad = &a * 0.6;
        let xd = LyapunovSchur::new(ad.as_ref(), true)
            .unwrap()
            .solve(qs.as_ref())
            .unwrap();
        let res = (&ad * &xd * ad.transpose() - &xd + &qs).norm_max();
        assert!(res <= 1e-12, "discrete lyapunov residual {res}");
    }

    #[test]
    fn extreme_scales_do_not_overflow() {
        let a = Mat::<f64>::identity(2, 2) * 1e155;
        let b = Mat::<f64>::identity(2, 2) * 1e-155;
        let q = Mat::from_fn(2, 2, |_, _| 1.0);
        let x = sylvester(a.as_ref(), b.as_ref(), q.as_ref()).unwrap();
        for j in 0..2 {
            for i in 0..2 {
                assert!((x[(i, j)] * 1e155 - 1.0).abs() <= 1e-14, "{}", x[(i, j)]);
            }
        }
    }

    #[test]
    fn common_eigenvalue_is_singular() {
        let a = Mat::from_fn(2, 2, |i, j| if i == j { [1.0, 2.0][i] } else { 0.0 });
        let b = Mat::from_fn(1, 1, |_, _| -2.0);
        let q = Mat::from_fn(2, 1, |_, _| 1.0);
        assert!(matches!(
            sylvester(a.as_ref(), b.as_ref(), q.as_ref()),
            Err(Error::Singular { .. })
        ));
    }
}
