//! Bartels–Stewart on the real Schur form: `a = U T Uᵀ` with `U` orthogonal and `T`
//! quasi-upper-triangular (1×1 blocks for real eigenvalues, 2×2 blocks for complex pairs), and the
//! transformed equations solved block by block in real arithmetic, as LAPACK's `dtrsyl`.
//!
//! This is the solvers' path for the spectra the Cayley/doubling and sign iterations decline
//! (mixed half-planes, eigenvalues near the imaginary axis, scales too far apart): the Sylvester
//! equation and the continuous Lyapunov equation. Against Bartels–Stewart on a complex triangular
//! form ([`super::schur`]) it skips the conversion to complex (one rotation per pair) and does the
//! O(n³) back substitution in real arithmetic, a quarter of the flops; the Schur form itself is
//! nalgebra's (Francis double-shift QR, unblocked), the dominant cost at large n. The discrete
//! Lyapunov equation keeps the complex form (its block recursion couples both sides of `Y`).

use alloc::format;
use alloc::vec::Vec;
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par, c64};

use crate::error::{Error, Result};
#[cfg(test)]
use alloc::vec;

/// `a = U T Uᵀ`, `T` quasi-upper-triangular with the diagonal blocks `blocks` (start, size).
pub(crate) struct RealSchur {
    u: Mat<f64>,
    t: Mat<f64>,
    blocks: Vec<(usize, usize)>,
}

impl RealSchur {
    pub(crate) fn new(a: MatRef<'_, f64>, arg: &str) -> Result<Self> {
        let n = a.nrows();
        let max_niter = 100 * n.max(10);
        let m = nalgebra::DMatrix::from_fn(n, n, |i, j| a[(i, j)]);
        let schur =
            nalgebra::linalg::Schur::try_new(m, f64::EPSILON, max_niter).ok_or_else(|| {
                Error::NoConvergence {
                    method: format!("real Schur form of {arg} (Francis QR)"),
                    iterations: max_niter,
                    residual: f64::NAN,
                }
            })?;
        let (q, tq) = schur.unpack();
        let u = Mat::from_fn(n, n, |i, j| q[(i, j)]);
        let t = Mat::from_fn(n, n, |i, j| if i <= j + 1 { tq[(i, j)] } else { 0.0 });
        let mut blocks = Vec::with_capacity(n);
        let mut k = 0;
        while k < n {
            if k + 1 < n && t[(k + 1, k)] != 0.0 {
                if k + 2 < n && t[(k + 2, k + 1)] != 0.0 {
                    return Err(Error::NoConvergence {
                        method: format!("real Schur form of {arg} (not quasi-triangular)"),
                        iterations: max_niter,
                        residual: t[(k + 2, k + 1)].abs(),
                    });
                }
                blocks.push((k, 2));
                k += 2;
            } else {
                blocks.push((k, 1));
                k += 1;
            }
        }
        Ok(Self { u, t, blocks })
    }

    /// `U`, `T` and the diagonal blocks.
    pub(crate) fn parts(&self) -> (&Mat<f64>, &Mat<f64>, &[(usize, usize)]) {
        (&self.u, &self.t, &self.blocks)
    }

    /// The eigenvalues of `a`, from the diagonal blocks.
    pub(crate) fn eigenvalues(&self) -> Vec<c64> {
        let t = &self.t;
        let mut out = Vec::with_capacity(t.nrows());
        for &(k, s) in &self.blocks {
            if s == 1 {
                out.push(c64::new(t[(k, k)], 0.0));
                continue;
            }
            let (p, b, c, d) = (t[(k, k)], t[(k, k + 1)], t[(k + 1, k)], t[(k + 1, k + 1)]);
            let (mu, h) = (0.5 * (p + d), 0.5 * (p - d));
            let sc = p.abs().max(b.abs()).max(c.abs()).max(d.abs());
            let disc = (h / sc) * (h / sc) + (b / sc) * (c / sc);
            if disc >= 0.0 {
                let r = sc * crate::math::sqrt(disc);
                out.push(c64::new(mu + r, 0.0));
                out.push(c64::new(mu - r, 0.0));
            } else {
                let im = sc * crate::math::sqrt(-disc);
                out.push(c64::new(mu, im));
                out.push(c64::new(mu, -im));
            }
        }
        out
    }

    /// Largest |entry| of `T` (a scale for the singularity test).
    fn scale(&self) -> f64 {
        self.t.as_ref().norm_max()
    }
}

fn mul(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(a.nrows(), b.ncols());
    matmul(out.as_mut(), Accum::Replace, a, b, 1.0, Par::Seq);
    out
}

/// Solve the s×p system `t1 X + X t2 = r` (s, p ≤ 2; `t1`, `t2` row-major s×s, p×p) in place
/// in `r` (column-major s×p) by Gaussian elimination with complete pivoting on its Kronecker
/// form. `Singular` when a pivot is at rounding level of `scale`.
fn small_sylvester(
    t1: &[f64],
    s: usize,
    t2: &[f64],
    p: usize,
    r: &mut [f64],
    scale: f64,
) -> Result<()> {
    let nk = s * p;
    let mut k = [[0.0f64; 4]; 4];
    for j in 0..p {
        for i in 0..s {
            let row = i + s * j;
            for rr in 0..s {
                k[row][rr + s * j] += t1[i * s + rr];
            }
            for c in 0..p {
                k[row][i + s * c] += t2[c * p + j];
            }
        }
    }
    let mut perm = [0usize, 1, 2, 3];
    let tol = 8.0 * f64::EPSILON * scale.max(f64::MIN_POSITIVE);
    for col in 0..nk {
        // complete pivoting over the remaining block
        let (mut bi, mut bj, mut bv) = (col, col, 0.0f64);
        for i in col..nk {
            for j in col..nk {
                if k[i][j].abs() > bv {
                    (bi, bj, bv) = (i, j, k[i][j].abs());
                }
            }
        }
        if bv <= tol {
            return Err(Error::Singular {
                what: "a x + x b = q: a and −b share an eigenvalue (no unique solution)".into(),
            });
        }
        k.swap(col, bi);
        r.swap(col, bi);
        for row in k.iter_mut().take(nk) {
            row.swap(col, bj);
        }
        perm.swap(col, bj);
        for i in col + 1..nk {
            let f = k[i][col] / k[col][col];
            if f != 0.0 {
                for j in col..nk {
                    k[i][j] -= f * k[col][j];
                }
                r[i] -= f * r[col];
            }
        }
    }
    let mut x = [0.0f64; 4];
    for i in (0..nk).rev() {
        let mut v = r[i];
        for j in i + 1..nk {
            v -= k[i][j] * x[j];
        }
        x[i] = v / k[i][i];
    }
    for i in 0..nk {
        r[perm[i]] = x[i];
    }
    Ok(())
}

/// The diagonal block `(k, s)` of `t` as row-major s×s (transposed with `tr`).
fn block(t: &Mat<f64>, k: usize, s: usize, tr: bool) -> [f64; 4] {
    let mut b = [0.0; 4];
    for i in 0..s {
        for j in 0..s {
            b[i * s + j] = if tr {
                t[(k + j, k + i)]
            } else {
                t[(k + i, k + j)]
            };
        }
    }
    b
}

/// Solve `Ta Y + Y Tb' = C` for quasi-upper-triangular `Ta` and `Tb' = Tb` (`tb_transposed`
/// false, columns from the first block) or `Tb' = Tbᵀ` (true, columns from the last block), in
/// place in `c`.
fn quasi_triangular_sylvester(
    sa: &RealSchur,
    sb: &RealSchur,
    tb_transposed: bool,
    c: &mut Mat<f64>,
) -> Result<()> {
    let (ta, tb) = (&sa.t, &sb.t);
    let n = ta.nrows();
    let scale = sa.scale() + sb.scale();
    // Taᵀ's columns are Ta's rows, contiguous
    let ta_t = ta.transpose().to_owned();
    let mut r = [0.0f64; 4];
    let order: Vec<(usize, usize)> = if tb_transposed {
        sb.blocks.iter().rev().copied().collect()
    } else {
        sb.blocks.clone()
    };
    for &(l0, p) in &order {
        // C[:, l] −= Y[:, j] Tb'[j, l] over the columns j solved before (they hold Y already)
        let done = if tb_transposed { l0 + p..n } else { 0..l0 };
        for cc in 0..p {
            let l = l0 + cc;
            let mut cl = c.col_as_slice(l).to_vec();
            for j in done.clone() {
                let w = if tb_transposed {
                    tb[(l, j)]
                } else {
                    tb[(j, l)]
                };
                if w != 0.0 {
                    for (ci, yi) in cl.iter_mut().zip(c.col_as_slice(j)) {
                        *ci -= w * yi;
                    }
                }
            }
            c.col_as_slice_mut(l).copy_from_slice(&cl);
        }
        let t2 = block(tb, l0, p, tb_transposed);
        for &(k0, s) in sa.blocks.iter().rev() {
            // R_k = C[k, l] − Ta[k, k+s..] Y[k+s.., l]
            for cc in 0..p {
                let col = c.col_as_slice(l0 + cc);
                for i in 0..s {
                    let row = &ta_t.col_as_slice(k0 + i)[k0 + s..];
                    let y = &col[k0 + s..];
                    let dot: f64 = row.iter().zip(y).map(|(a, b)| a * b).sum();
                    r[i + s * cc] = col[k0 + i] - dot;
                }
            }
            let t1 = block(ta, k0, s, false);
            small_sylvester(&t1, s, &t2, p, &mut r[..s * p], scale)?;
            for cc in 0..p {
                let col = c.col_as_slice_mut(l0 + cc);
                for i in 0..s {
                    col[k0 + i] = r[i + s * cc];
                }
            }
        }
    }
    Ok(())
}

/// `a x + x b = q` for any `a`, `b` with `λ_i(a) + λ_j(b) ≠ 0`: both real Schur forms once,
/// then any number of right-hand sides.
pub(crate) struct RealSylvester {
    sa: RealSchur,
    sb: RealSchur,
}

impl RealSylvester {
    pub(crate) fn new(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Result<Self> {
        Ok(Self {
            sa: RealSchur::new(a, "a")?,
            sb: RealSchur::new(b, "b")?,
        })
    }

    /// The eigenvalues of `a` and of `b`.
    pub(crate) fn eigenvalues(&self) -> (Vec<c64>, Vec<c64>) {
        (self.sa.eigenvalues(), self.sb.eigenvalues())
    }

    pub(crate) fn solve(&self, q: MatRef<'_, f64>) -> Result<Mat<f64>> {
        let mut y = mul(mul(self.sa.u.transpose(), q).as_ref(), self.sb.u.as_ref());
        quasi_triangular_sylvester(&self.sa, &self.sb, false, &mut y)?;
        Ok(mul(
            mul(self.sa.u.as_ref(), y.as_ref()).as_ref(),
            self.sb.u.transpose(),
        ))
    }
}

/// `a x + x aᵀ = q` for any `a` with `λ_i + λ_j ≠ 0`: with `a = U T Uᵀ`, `x = U Y Uᵀ`,
/// `T Y + Y Tᵀ = Uᵀ q U`.
pub(crate) struct RealLyapunov {
    s: RealSchur,
}

impl RealLyapunov {
    pub(crate) fn new(a: MatRef<'_, f64>) -> Result<Self> {
        Ok(Self {
            s: RealSchur::new(a, "a")?,
        })
    }

    /// The eigenvalues of `a`.
    pub(crate) fn eigenvalues(&self) -> Vec<c64> {
        self.s.eigenvalues()
    }

    pub(crate) fn solve(&self, q: MatRef<'_, f64>) -> Result<Mat<f64>> {
        let u = &self.s.u;
        let mut y = mul(mul(u.transpose(), q).as_ref(), u.as_ref());
        quasi_triangular_sylvester(&self.s, &self.s, true, &mut y).map_err(|_| {
            Error::Singular {
                what: "a x + x aᵀ = q: two eigenvalues of a sum to zero (no unique solution)"
                    .into(),
            }
        })?;
        Ok(mul(mul(u.as_ref(), y.as_ref()).as_ref(), u.transpose()))
    }
}

/// `‖U T Uᵀ − a‖_max`, `‖UᵀU − I‖_max` and the largest entry below the block diagonal.
#[cfg(test)]
pub(crate) fn real_schur_residuals(a: MatRef<'_, f64>) -> (f64, f64, f64) {
    let s = RealSchur::new(a, "a").unwrap();
    let n = a.nrows();
    let back = mul(mul(s.u.as_ref(), s.t.as_ref()).as_ref(), s.u.transpose());
    let rec = (back - a.to_owned()).norm_max();
    let orth = (mul(s.u.transpose(), s.u.as_ref()) - Mat::<f64>::identity(n, n)).norm_max();
    let mut low = 0.0f64;
    let mut in_block = vec![false; n];
    for &(k, sz) in &s.blocks {
        if sz == 2 {
            in_block[k + 1] = true;
        }
    }
    for j in 0..n {
        for i in j + 1..n {
            if !(i == j + 1 && in_block[i]) {
                low = low.max(s.t[(i, j)].abs());
            }
        }
    }
    (rec, orth, low)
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
    fn real_schur_reconstructs_is_orthogonal_and_quasi_triangular() {
        for &n in &[1usize, 2, 3, 7, 20, 41] {
            let a = lcg_matrix(n, n, 17 + n as u64);
            let (rec, orth, low) = real_schur_residuals(a.as_ref());
            assert!(
                rec <= 1e-13 && orth <= 1e-13 && low == 0.0,
                "n={n}: {rec} {orth} {low}"
            );
            let s = RealSchur::new(a.as_ref(), "a").unwrap();
            let ev = s.eigenvalues();
            assert_eq!(ev.len(), n);
            // trace = Σ λ
            let tr: f64 = (0..n).map(|i| a[(i, i)]).sum();
            let se: f64 = ev.iter().map(|z| z.re).sum();
            assert!((tr - se).abs() <= 1e-12 * (1.0 + tr.abs()), "{tr} {se}");
        }
    }

    #[test]
    fn mixed_spectra_match_the_complex_path() {
        for (n, m, seed) in [(6usize, 4usize, 3u64), (9, 9, 4), (1, 5, 5), (13, 2, 6)] {
            let mut a = lcg_matrix(n, n, seed);
            for i in 0..n {
                a[(i, i)] += if i % 2 == 0 { 2.0 } else { -2.0 };
            }
            let b = lcg_matrix(m, m, seed + 10) + Mat::<f64>::identity(m, m) * 0.3;
            let q = lcg_matrix(n, m, seed + 20);
            let x = RealSylvester::new(a.as_ref(), b.as_ref())
                .unwrap()
                .solve(q.as_ref())
                .unwrap();
            let res = (&a * &x + &x * &b - &q).norm_max();
            assert!(res <= 1e-12, "sylvester residual {res}");
            let xc = super::super::schur::SylvesterSchur::new(a.as_ref(), b.as_ref())
                .unwrap()
                .solve(q.as_ref())
                .unwrap();
            assert!((&x - &xc).norm_max() <= 1e-11 * (1.0 + xc.norm_max()));
            let qs = lcg_matrix(n, n, seed + 30);
            let xl = RealLyapunov::new(a.as_ref())
                .unwrap()
                .solve(qs.as_ref())
                .unwrap();
            let res = (&a * &xl + &xl * a.transpose() - &qs).norm_max();
            assert!(res <= 1e-12, "lyapunov residual {res}");
        }
    }

    #[test]
    fn common_eigenvalue_is_singular() {
        let a = Mat::from_fn(2, 2, |i, j| if i == j { [1.0, 2.0][i] } else { 0.0 });
        let b = Mat::from_fn(1, 1, |_, _| -2.0);
        let q = Mat::from_fn(2, 1, |_, _| 1.0);
        let r = RealSylvester::new(a.as_ref(), b.as_ref())
            .unwrap()
            .solve(q.as_ref());
        assert!(matches!(r, Err(Error::Singular { .. })), "{r:?}");
        // a rotation pair on the imaginary axis: λ = ±i, λ_i + λ_j = 0
        let rot = Mat::from_fn(2, 2, |i, j| [[0.0, 1.0], [-1.0, 0.0]][i][j]);
        let q = Mat::<f64>::identity(2, 2);
        let r = RealLyapunov::new(rot.as_ref()).unwrap().solve(q.as_ref());
        assert!(matches!(r, Err(Error::Singular { .. })), "{r:?}");
    }
}
