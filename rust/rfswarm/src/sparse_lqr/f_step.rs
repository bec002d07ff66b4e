//! The ADMM F-step by Anderson-Moore: the stationarity condition solved in the eigenbases of M and L.

use super::*;

pub(super) fn inner(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    let mut s = 0.0;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            s += a[(i, j)] * b[(i, j)];
        }
    }
    s
}

pub(super) const ARMIJO_SIGMA: f64 = 1e-4;
/// Relative reduction of ‖∇φ‖ that ends an F-step.
pub(super) const F_STEP_RTOL: f64 = 1e-2;
/// Relative first-order optimality that ends polishing.
pub(super) const POLISH_RTOL: f64 = 1e-6;
pub(super) const ARMIJO_MAX_HALVINGS: usize = 40;
/// An Anderson–Moore step whose predicted decrease `−⟨∇, D⟩` is at most this fraction of the
/// objective ends the F-step or the polishing: about 45 units in the last place, below what the
/// computed objective resolves, so the Armijo test could only be passed by rounding (after ~30
/// halvings, each a pair of Lyapunov solves) and the iterate is optimal to working precision.
pub(super) const DECREMENT_RTOL: f64 = 1e-14;

/// Solve `2 M X L + ρ X = C` (M and L symmetric positive definite, ρ > 0): see [`AmFactor`].
pub(super) fn am_solve(m: &Mat<f64>, l: &Mat<f64>, rhs: &Mat<f64>, rho: f64) -> Result<Mat<f64>> {
    AmFactor::new(m, l)?.solve(rhs, rho)
}

/// The factorization behind `2 M X L + ρ X = C` for any ρ > 0 and right-hand side: the closed
/// form of `docs/sparse_lqr.md` with M's eigendecomposition `M = V diag(μ) Vᵀ` and, on L's side,
/// only its tridiagonal form `L = Q T Qᵀ` (Householder, as the first phase of a symmetric
/// eigensolver). With `Y = Vᵀ X Q` the equation splits into one SPD tridiagonal system per row,
/// `(2 μ_i T + ρ I) y_iᵀ = (Vᵀ C Q)_iᵀ`, solved by `LDLᵀ` (stable without pivoting for SPD
/// tridiagonal matrices), and `X = V Y Qᵀ`. The same solution as with both eigendecompositions
/// (`F̄ = V [(Vᵀ C W)_ij / (2 μ_i λ_j + ρ)] Wᵀ`) without L's QR iteration and eigenvectors, which
/// were about 300 of the 500 µs of a 36 × 72 solve (faer 0.24, this machine). Factored once, it
/// serves every ρ: the proximal Newton method's inner ADMM solves with it many times per step.
pub(super) struct AmFactor {
    v: Mat<f64>,
    mu: alloc::vec::Vec<f64>,
    /// T on the diagonal and subdiagonal, Q̂'s reflectors below (Q = diag(1, Q̂))
    t: Mat<f64>,
    hh: Mat<f64>,
    d: alloc::vec::Vec<f64>,
    e: alloc::vec::Vec<f64>,
}

impl AmFactor {
    pub(super) fn new(m: &Mat<f64>, l: &Mat<f64>) -> Result<Self> {
        use faer::Par;
        use faer::dyn_stack::{MemBuffer, MemStack};
        use faer::linalg::evd::tridiag;
        let em = m
            .self_adjoint_eigen(Side::Lower)
            .map_err(|_| Error::NoConvergence {
                method: "eigendecomposition of R + BᵀPB".into(),
                iterations: 0,
                residual: f64::NAN,
            })?;
        let v = em.U().to_owned();
        let mu = (0..m.nrows()).map(|i| em.S().column_vector()[i]).collect();
        let n = l.nrows();
        let mut t = l.to_owned();
        let mut d = alloc::vec![0.0; n];
        let mut e = alloc::vec![0.0; n];
        let bs = if n > 1 {
            faer::linalg::qr::no_pivoting::factor::recommended_block_size::<f64>(n, n)
        } else {
            1
        };
        let mut hh = Mat::<f64>::zeros(bs, n.saturating_sub(1));
        if n > 1 {
            let mut buf = MemBuffer::new(tridiag::tridiag_in_place_scratch::<f64>(
                n,
                Par::Seq,
                Default::default(),
            ));
            tridiag::tridiag_in_place(
                t.as_mut(),
                hh.as_mut(),
                Par::Seq,
                MemStack::new(&mut buf),
                Default::default(),
            );
        }
        for k in 0..n {
            d[k] = t[(k, k)];
            if k + 1 < n {
                e[k] = t[(k + 1, k)];
            }
        }
        Ok(Self { v, mu, t, hh, d, e })
    }

    /// `X` with `2 M X L + ρ X = rhs`.
    pub(super) fn solve(&self, rhs: &Mat<f64>, rho: f64) -> Result<Mat<f64>> {
        use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
        use faer::linalg::householder;
        use faer::{Conj, Par};
        let singular = || Error::Singular {
            what: "Anderson–Moore step (R + BᵀPB or L not positive definite)".into(),
        };
        let (p, n) = (rhs.nrows(), rhs.ncols());
        let mut y = self.v.transpose() * rhs;
        let mu = faer::ColRef::from_slice(&self.mu);
        if n > 1 {
            let bs = self.hh.nrows();
            let mut buf = MemBuffer::new(StackReq::any_of(&[
                householder::apply_block_householder_sequence_on_the_right_in_place_scratch::<f64>(
                    n - 1,
                    bs,
                    p,
                ),
                householder::apply_block_householder_sequence_transpose_on_the_right_in_place_scratch::<
                    f64,
                >(n - 1, bs, p),
            ]));
            let basis = self.t.as_ref().submatrix(1, 0, n - 1, n - 1);
            householder::apply_block_householder_sequence_on_the_right_in_place_with_conj(
                basis,
                self.hh.as_ref(),
                Conj::No,
                y.as_mut().subcols_mut(1, n - 1),
                Par::Seq,
                MemStack::new(&mut buf),
            );
            solve_shifted_tridiagonal(&mut y, mu, &self.d, &self.e, rho).ok_or_else(singular)?;
            householder::apply_block_householder_sequence_transpose_on_the_right_in_place_with_conj(
                basis,
                self.hh.as_ref(),
                Conj::No,
                y.as_mut().subcols_mut(1, n - 1),
                Par::Seq,
                MemStack::new(&mut buf),
            );
        } else if n == 1 {
            solve_shifted_tridiagonal(&mut y, mu, &self.d, &self.e, rho).ok_or_else(singular)?;
        }
        Ok(&self.v * y)
    }

    /// `tr(M)/m`: the mean eigenvalue of M.
    pub(super) fn mean_mu(&self) -> f64 {
        self.mu.iter().sum::<f64>() / self.mu.len().max(1) as f64
    }
}

/// Row by row, `y_i ← y_i (2 μ_i T + ρ I)⁻¹` for the symmetric tridiagonal `T` (diagonal `d`,
/// subdiagonal `e`), by `LDLᵀ`, all rows at once (the inner loops run down contiguous columns).
/// `None` when a pivot is not positive and finite (the matrix is not positive definite).
pub(super) fn solve_shifted_tridiagonal(
    y: &mut Mat<f64>,
    mu: faer::ColRef<'_, f64>,
    d: &[f64],
    e: &[f64],
    rho: f64,
) -> Option<()> {
    let (p, n) = (y.nrows(), y.ncols());
    let two_mu: Vec<f64> = (0..p).map(|i| 2.0 * mu[i]).collect();
    // inv[(i, k)] = 1 / D_k of row i's factorization (forward elimination in place in y)
    let mut inv = Mat::<f64>::zeros(p, n);
    let mut prev_inv = alloc::vec![0.0; p];
    for k in 0..n {
        let (head, tail) = y.as_mut().split_at_col_mut(k);
        let yk = tail.col_mut(0).try_as_col_major_mut()?.as_slice_mut();
        let ik = inv.col_mut(k).try_as_col_major_mut()?.as_slice_mut();
        if k == 0 {
            for i in 0..p {
                let piv = two_mu[i] * d[0] + rho;
                if !(piv > 0.0 && piv.is_finite()) {
                    return None;
                }
                ik[i] = 1.0 / piv;
            }
        } else {
            let yp = head.as_ref().col(k - 1).try_as_col_major()?.as_slice();
            for i in 0..p {
                let b = two_mu[i] * e[k - 1];
                let l = b * prev_inv[i];
                let piv = two_mu[i] * d[k] + rho - l * b;
                if !(piv > 0.0 && piv.is_finite()) {
                    return None;
                }
                ik[i] = 1.0 / piv;
                yk[i] -= l * yp[i];
            }
        }
        prev_inv.copy_from_slice(ik);
    }
    for k in (0..n).rev() {
        let (head, tail) = y.as_mut().split_at_col_mut(k + 1);
        let yk = head.col_mut(k).try_as_col_major_mut()?.as_slice_mut();
        let ik = inv.col(k).try_as_col_major()?.as_slice();
        if k + 1 < n {
            let yn = tail.as_ref().col(0).try_as_col_major()?.as_slice();
            for i in 0..p {
                yk[i] = (yk[i] - two_mu[i] * e[k] * yn[i]) * ik[i];
            }
        } else {
            for i in 0..p {
                yk[i] *= ik[i];
            }
        }
    }
    Some(())
}

/// F-step: minimize φ(F) = J(F) + ρ/2 ‖F − U‖² from a stabilizing F (Anderson–Moore + Armijo).
/// `cg0` is `(J, ∇J, P, L)` at `f0`; the result comes with its own, so that the next F-step (the
/// next ADMM iteration starts where this one ended) solves nothing before its first step.
pub(super) fn f_step(
    prob: &LqrProblem,
    f0: &Mat<f64>,
    cg0: CostGrad,
    u: &Mat<f64>,
    rho: f64,
    max_iter: usize,
) -> Result<(Mat<f64>, CostGrad)> {
    let mut f = f0.clone();
    let (mut j, mut gj, mut p, mut l) = cg0;
    let mut g0 = None;
    for _ in 0..max_iter {
        let diff = &f - u;
        let phi = j + 0.5 * rho * inner(&diff, &diff);
        let grad = &gj + &diff * rho;
        let gn = grad.fro();
        let g0v = *g0.get_or_insert(gn);
        // inexact F-step (as ADMM permits): a fixed relative reduction of ‖∇φ‖, or an absolute floor
        if gn <= F_STEP_RTOL * g0v || gn <= 1e-10 * f.fro().max(1.0) {
            break;
        }
        let (mm, c) = prob.am_terms(&p, &l);
        let rhs = &c * 2.0 + u * rho;
        let fbar = am_solve(&mm, &l, &rhs, rho)?;
        let d = &fbar - &f;
        let slope = inner(&grad, &d);
        if -slope <= DECREMENT_RTOL * phi {
            break;
        }
        let mut s = 1.0;
        let mut accepted = None;
        for _ in 0..ARMIJO_MAX_HALVINGS {
            let ft = &f + &d * s;
            if let Some(cg) = prob.cost_grad_if_stabilizing(ft.as_ref())? {
                let dt = &ft - u;
                let phit = cg.0 + 0.5 * rho * inner(&dt, &dt);
                if phit <= phi + ARMIJO_SIGMA * s * slope {
                    accepted = Some((ft, cg));
                    break;
                }
            }
            s *= 0.5;
        }
        let Some((ft, cg)) = accepted else { break };
        let step = (&ft - &f).fro();
        f = ft;
        (j, gj, p, l) = cg;
        if step <= 1e-14 * f.fro().max(1.0) {
            break;
        }
    }
    Ok((f, (j, gj, p, l)))
}
