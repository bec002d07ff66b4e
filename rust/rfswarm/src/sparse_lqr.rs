//! Sparse LQR by ADMM (Lin, Fardad & Jovanović 2013), continuous and discrete time.
//!
//! The algorithm, step by step, is in `docs/sparse_lqr.md`; the NumPy reference in
//! `tests/reference/sparse_lqr.py` follows the same steps. Feedback is `u = −F x`.

use alloc::vec::Vec;
use faer::{Mat, MatRef, Side};

use crate::error::{Error, Result, invalid, shape_err};
use crate::lyapunov::Fro;
use crate::lyapunov::{
    check_finite_mat, check_lqr_shapes, dlqr, gramians_continuous, gramians_discrete, lqr,
    spectral_abscissa, spectral_radius,
};

/// Time domain of the LQR problem.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Time {
    /// `x⁺ = A x + B u`
    Discrete,
    /// `ẋ = A x + B u`
    Continuous,
}

/// Sparsity-promoting penalty `g(G)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Penalty {
    /// weighted ℓ1 with reweighting `W = 1/(|F| + ε_w)`
    WeightedL1,
    /// plain ℓ1
    L1,
    /// cardinality (number of non-zeros), by truncation
    Cardinality,
}

/// Options of [`sparse_lqr`]; defaults are those of Lin et al. and `docs/sparse_lqr.md`.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseLqrOptions {
    /// time domain (informational: the algorithm follows the [`LqrProblem`]'s own time domain)
    pub time: Time,
    /// penalty
    pub penalty: Penalty,
    /// ADMM penalty parameter ρ
    pub rho: f64,
    /// ADMM tolerance on ‖F − G‖_F and ‖G − G_old‖_F
    pub eps: f64,
    /// ADMM iterations per γ
    pub max_iter: usize,
    /// polish each gain on its sparsity pattern
    pub polish: bool,
    /// block sparsity: `(rows, cols)` of the blocks (e.g. `(3, 6)` per agent)
    pub block: Option<(usize, usize)>,
    /// ε_w of the reweighting
    pub reweight_eps: f64,
    /// Anderson–Moore iterations per F-step
    pub inner_max_iter: usize,
    /// polishing steps
    pub polish_max_iter: usize,
}

impl Default for SparseLqrOptions {
    fn default() -> Self {
        Self {
            time: Time::Discrete,
            penalty: Penalty::WeightedL1,
            rho: 100.0,
            eps: 1e-4,
            max_iter: 100,
            polish: true,
            block: None,
            reweight_eps: 1e-3,
            inner_max_iter: 10,
            polish_max_iter: 50,
        }
    }
}

/// One point of the γ path.
#[derive(Debug, Clone)]
pub struct SparseGain {
    /// sparsity weight γ
    pub gamma: f64,
    /// the gain (polished when requested), m×n
    pub f: Mat<f64>,
    /// size of the sparsity pattern: the free entries of the structured gain (the non-zeros of the
    /// ADMM iterate G, or the entries of its non-zero blocks with block sparsity)
    pub nnz: usize,
    /// number of non-zero blocks (when block sparsity is used; else equals nnz)
    pub nnz_blocks: usize,
    /// performance index J(F)
    pub j: f64,
    /// (J − J_c)/J_c
    pub loss: f64,
    /// ADMM iterations used
    pub iterations: usize,
    /// ADMM converged and the gain is stabilizing
    pub converged: bool,
    /// 1 − ρ(A − BF) (discrete) or −max Re λ(A − BF) (continuous); > 0 means stable
    pub stability_margin: f64,
    /// ‖Π_S ∇J(F)‖_F after polishing (first-order optimality on the pattern)
    pub polish_gradient: f64,
    /// polishing steps used
    pub polish_iterations: usize,
    /// polishing met its tolerance
    pub polish_converged: bool,
}

/// The γ path of [`sparse_lqr`].
#[derive(Debug, Clone)]
pub struct SparseLqrPath {
    /// centralized optimum (LQR gain)
    pub f_c: Mat<f64>,
    /// J(F_c)
    pub j_c: f64,
    /// one entry per γ, in the order given
    pub gains: Vec<SparseGain>,
}

/// `(J, ∇J, P, L)` at a gain.
pub type CostGrad = (f64, Mat<f64>, Mat<f64>, Mat<f64>);

/// A linear-quadratic problem `J(F) = trace(B2ᵀ P(F) B2)` for the feedback `u = −F x`.
#[derive(Debug, Clone)]
pub struct LqrProblem {
    a: Mat<f64>,
    b: Mat<f64>,
    q: Mat<f64>,
    r: Mat<f64>,
    /// `B2 B2ᵀ` (B2 itself is needed only through it)
    b2b2t: Mat<f64>,
    time: Time,
}

impl LqrProblem {
    /// Validate and build. `b2 = None` means `I_n`.
    pub fn new(
        a: MatRef<'_, f64>,
        b: MatRef<'_, f64>,
        q: MatRef<'_, f64>,
        r: MatRef<'_, f64>,
        b2: Option<MatRef<'_, f64>>,
        time: Time,
    ) -> Result<Self> {
        let (n, _m) = check_lqr_shapes(a, b, q, r)?;
        if r.llt(Side::Lower).is_err() {
            return Err(Error::NotPositiveDefinite {
                arg: "R".into(),
                index: 0,
            });
        }
        let b2 = match b2 {
            Some(b2) => {
                if b2.nrows() != n {
                    return Err(shape_err(
                        "B2",
                        alloc::format!("({n}, p)"),
                        alloc::format!("({}, {})", b2.nrows(), b2.ncols()),
                    ));
                }
                check_finite_mat("B2", b2)?;
                b2.to_owned()
            }
            None => Mat::identity(n, n),
        };
        let b2b2t = &b2 * b2.transpose();
        Ok(Self {
            a: a.to_owned(),
            b: b.to_owned(),
            q: q.to_owned(),
            r: r.to_owned(),
            b2b2t,
            time,
        })
    }

    /// State dimension n.
    pub fn n(&self) -> usize {
        self.a.nrows()
    }
    /// Input dimension m.
    pub fn m(&self) -> usize {
        self.b.ncols()
    }

    fn check_f(&self, f: MatRef<'_, f64>, arg: &str) -> Result<()> {
        if f.nrows() != self.m() || f.ncols() != self.n() {
            return Err(shape_err(
                arg,
                alloc::format!("({}, {})", self.m(), self.n()),
                alloc::format!("({}, {})", f.nrows(), f.ncols()),
            ));
        }
        check_finite_mat(arg, f)
    }

    fn closed_loop(&self, f: MatRef<'_, f64>) -> Mat<f64> {
        &self.a - &self.b * f
    }

    /// Stability margin of `A − BF`: `1 − ρ` (discrete) or `−max Re λ` (continuous).
    pub fn stability_margin(&self, f: MatRef<'_, f64>) -> Result<f64> {
        let acl = self.closed_loop(f);
        Ok(match self.time {
            Time::Discrete => 1.0 - spectral_radius(acl.as_ref())?,
            Time::Continuous => -spectral_abscissa(acl.as_ref())?,
        })
    }

    /// Gramians `(P, L)` at F; `Err(NotStabilizing)` if F does not stabilize.
    pub fn gramians(&self, f: MatRef<'_, f64>) -> Result<(Mat<f64>, Mat<f64>)> {
        let acl = self.closed_loop(f);
        let qp = &self.q + f.transpose() * &self.r * f;
        match self.time {
            Time::Discrete => gramians_discrete(acl.as_ref(), qp.as_ref(), self.b2b2t.as_ref()),
            Time::Continuous => gramians_continuous(acl.as_ref(), qp.as_ref(), self.b2b2t.as_ref()),
        }
    }

    /// J(F) = trace(B2ᵀ P B2) = trace((Q + FᵀRF) L); `None` when F is not stabilizing.
    pub fn cost(&self, f: MatRef<'_, f64>) -> Result<Option<f64>> {
        // J = trace((Q + FᵀRF) L): one Lyapunov equation (L), not both Gramians
        let acl = self.closed_loop(f);
        let qp = &self.q + f.transpose() * &self.r * f;
        let l = match self.time {
            Time::Discrete => {
                crate::lyapunov::solve_discrete_lyapunov_stable(acl.as_ref(), self.b2b2t.as_ref())
            }
            Time::Continuous => {
                crate::lyapunov::solve_continuous_lyapunov_stable(acl.as_ref(), self.b2b2t.as_ref())
            }
        };
        match l {
            Ok(l) => Ok(Some(inner(&qp, &l))),
            Err(Error::NotStabilizing { .. }) | Err(Error::Singular { .. }) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// [`LqrProblem::cost_grad`], or `None` when F is not stabilizing: the line searches' trial.
    /// A trial costs both Gramians (one shared squaring sequence: 5 products per doubling step
    /// against 3 for `L` alone), and an accepted one — the usual case for the Newton-like
    /// Anderson–Moore step — is then not solved again for its gradient (8 products per step).
    pub fn cost_grad_if_stabilizing(&self, f: MatRef<'_, f64>) -> Result<Option<CostGrad>> {
        match self.cost_grad(f) {
            Ok(cg) => Ok(Some(cg)),
            Err(Error::NotStabilizing { .. }) | Err(Error::Singular { .. }) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// `(J, ∇J, P, L)` at a stabilizing F.
    pub fn cost_grad(&self, f: MatRef<'_, f64>) -> Result<CostGrad> {
        let (p, l) = self.gramians(f)?;
        // trace(B2ᵀ P B2) = ⟨P, B2 B2ᵀ⟩: O(n²), not two products (B2 = I by default)
        let j = inner(&p, &self.b2b2t);
        let g = match self.time {
            Time::Discrete => {
                let btp = self.b.transpose() * &p;
                ((&self.r + &btp * &self.b) * f - &btp * &self.a) * &l * 2.0
            }
            Time::Continuous => (&self.r * f - self.b.transpose() * &p) * &l * 2.0,
        };
        Ok((j, g, p, l))
    }

    /// The centralized optimum (LQR gain).
    pub fn optimal_gain(&self) -> Result<Mat<f64>> {
        let (k, _) = match self.time {
            Time::Discrete => dlqr(
                self.a.as_ref(),
                self.b.as_ref(),
                self.q.as_ref(),
                self.r.as_ref(),
            )?,
            Time::Continuous => lqr(
                self.a.as_ref(),
                self.b.as_ref(),
                self.q.as_ref(),
                self.r.as_ref(),
            )?,
        };
        Ok(k)
    }

    /// `M` and `C` of the Anderson–Moore stationarity condition `M F̄ L = C` (with P, L fixed).
    fn am_terms(&self, p: &Mat<f64>, l: &Mat<f64>) -> (Mat<f64>, Mat<f64>) {
        match self.time {
            Time::Discrete => {
                let btp = self.b.transpose() * p;
                (&self.r + &btp * &self.b, &btp * &self.a * l)
            }
            Time::Continuous => (self.r.clone(), self.b.transpose() * p * l),
        }
    }
}

fn inner(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    let mut s = 0.0;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            s += a[(i, j)] * b[(i, j)];
        }
    }
    s
}

const ARMIJO_SIGMA: f64 = 1e-4;
/// Relative reduction of ‖∇φ‖ that ends an F-step.
const F_STEP_RTOL: f64 = 1e-2;
/// Relative first-order optimality that ends polishing.
const POLISH_RTOL: f64 = 1e-6;
const ARMIJO_MAX_HALVINGS: usize = 40;
/// An Anderson–Moore step whose predicted decrease `−⟨∇, D⟩` is at most this fraction of the
/// objective ends the F-step or the polishing: about 45 units in the last place, below what the
/// computed objective resolves, so the Armijo test could only be passed by rounding (after ~30
/// halvings, each a pair of Lyapunov solves) and the iterate is optimal to working precision.
const DECREMENT_RTOL: f64 = 1e-14;

/// Solve `2 M X L + ρ X = C` (M and L symmetric positive definite, ρ > 0): the closed form of
/// `docs/sparse_lqr.md` with M's eigendecomposition `M = V diag(μ) Vᵀ` and, on L's side, only its
/// tridiagonal form `L = Q T Qᵀ` (Householder, as the first phase of a symmetric eigensolver).
/// With `Y = Vᵀ X Q` the equation splits into one SPD tridiagonal system per row,
/// `(2 μ_i T + ρ I) y_iᵀ = (Vᵀ C Q)_iᵀ`, solved by `LDLᵀ` (stable without pivoting for SPD
/// tridiagonal matrices), and `X = V Y Qᵀ`. The same solution as with both eigendecompositions
/// (`F̄ = V [(Vᵀ C W)_ij / (2 μ_i λ_j + ρ)] Wᵀ`) without L's QR iteration and eigenvectors, which
/// were about 300 of the 500 µs of a 36 × 72 solve (faer 0.24, this machine).
fn am_solve(m: &Mat<f64>, l: &Mat<f64>, rhs: &Mat<f64>, rho: f64) -> Result<Mat<f64>> {
    use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
    use faer::linalg::evd::tridiag;
    use faer::linalg::householder;
    use faer::{Conj, Par};
    let singular = || Error::Singular {
        what: "Anderson–Moore step (R + BᵀPB or L not positive definite)".into(),
    };
    let em = m
        .self_adjoint_eigen(Side::Lower)
        .map_err(|_| Error::NoConvergence {
            method: "eigendecomposition of R + BᵀPB".into(),
            iterations: 0,
            residual: f64::NAN,
        })?;
    let v = em.U();
    let mu = em.S().column_vector();
    let (p, n) = (rhs.nrows(), rhs.ncols());
    let mut y = v.transpose() * rhs;
    // L = Q T Qᵀ, Q = diag(1, Q̂): T on the diagonal and subdiagonal of `t`, Q̂'s reflectors below
    let mut t = l.to_owned();
    let mut d = alloc::vec![0.0; n];
    let mut e = alloc::vec![0.0; n];
    if n > 1 {
        let bs = faer::linalg::qr::no_pivoting::factor::recommended_block_size::<f64>(n, n);
        let mut hh = Mat::<f64>::zeros(bs, n - 1);
        let mut buf = MemBuffer::new(StackReq::any_of(&[
            tridiag::tridiag_in_place_scratch::<f64>(n, Par::Seq, Default::default()),
            householder::apply_block_householder_sequence_on_the_right_in_place_scratch::<f64>(
                n - 1,
                bs,
                p,
            ),
            householder::apply_block_householder_sequence_transpose_on_the_right_in_place_scratch::<
                f64,
            >(n - 1, bs, p),
        ]));
        tridiag::tridiag_in_place(
            t.as_mut(),
            hh.as_mut(),
            Par::Seq,
            MemStack::new(&mut buf),
            Default::default(),
        );
        for k in 0..n {
            d[k] = t[(k, k)];
            if k + 1 < n {
                e[k] = t[(k + 1, k)];
            }
        }
        let basis = t.as_ref().submatrix(1, 0, n - 1, n - 1);
        householder::apply_block_householder_sequence_on_the_right_in_place_with_conj(
            basis,
            hh.as_ref(),
            Conj::No,
            y.as_mut().subcols_mut(1, n - 1),
            Par::Seq,
            MemStack::new(&mut buf),
        );
        solve_shifted_tridiagonal(&mut y, mu, &d, &e, rho).ok_or_else(singular)?;
        householder::apply_block_householder_sequence_transpose_on_the_right_in_place_with_conj(
            basis,
            hh.as_ref(),
            Conj::No,
            y.as_mut().subcols_mut(1, n - 1),
            Par::Seq,
            MemStack::new(&mut buf),
        );
    } else if n == 1 {
        d[0] = t[(0, 0)];
        solve_shifted_tridiagonal(&mut y, mu, &d, &e, rho).ok_or_else(singular)?;
    }
    Ok(v * y)
}

/// Row by row, `y_i ← y_i (2 μ_i T + ρ I)⁻¹` for the symmetric tridiagonal `T` (diagonal `d`,
/// subdiagonal `e`), by `LDLᵀ`, all rows at once (the inner loops run down contiguous columns).
/// `None` when a pivot is not positive and finite (the matrix is not positive definite).
fn solve_shifted_tridiagonal(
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
fn f_step(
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

/// Pattern mask (true = free entry) of G.
fn pattern(g: &Mat<f64>) -> Vec<bool> {
    let (m, n) = (g.nrows(), g.ncols());
    let mut s = Vec::with_capacity(m * n);
    for j in 0..n {
        for i in 0..m {
            s.push(g[(i, j)] != 0.0);
        }
    }
    s
}

/// Pattern (column-major, like [`pattern`]) of the whole `br × bc` blocks in which `g` is non-zero.
fn block_pattern_full(g: &Mat<f64>, br: usize, bc: usize) -> Vec<bool> {
    let (m, n) = (g.nrows(), g.ncols());
    let bn = block_norms(g, br, bc);
    let mut s = Vec::with_capacity(m * n);
    for j in 0..n {
        for i in 0..m {
            s.push(bn[(i / br, j / bc)] != 0.0);
        }
    }
    s
}

fn project(x: &Mat<f64>, s: &[bool]) -> Mat<f64> {
    let m = x.nrows();
    Mat::from_fn(x.nrows(), x.ncols(), |i, j| {
        if s[j * m + i] { x[(i, j)] } else { 0.0 }
    })
}

/// CG on the pattern: Π_S(M X L) = Π_S(C), X supported on S, from x0.
fn pattern_cg(mm: &Mat<f64>, l: &Mat<f64>, c: &Mat<f64>, s: &[bool], x0: &Mat<f64>) -> Mat<f64> {
    let nfree = s.iter().filter(|v| **v).count();
    let op = |x: &Mat<f64>| project(&(mm * x * l), s);
    let mut x = project(x0, s);
    let b = project(c, s);
    let mut r = &b - op(&x);
    let mut p = r.clone();
    let mut rr = inner(&r, &r);
    let bnorm = crate::math::sqrt(inner(&b, &b)).max(f64::MIN_POSITIVE);
    for _ in 0..(nfree + 10) {
        if crate::math::sqrt(rr) <= 1e-12 * bnorm {
            break;
        }
        let ap = op(&p);
        let pap = inner(&p, &ap);
        if pap <= 0.0 {
            break;
        }
        let alpha = rr / pap;
        x += &p * alpha;
        r -= &ap * alpha;
        let rr_new = inner(&r, &r);
        p = &r + &p * (rr_new / rr);
        rr = rr_new;
    }
    x
}

/// Structured optimal gain on the pattern `s` from a stabilizing `f0` supported on it.
/// Returns (F, J, ‖Π_S∇J‖, steps, converged).
fn polish(
    prob: &LqrProblem,
    f0: &Mat<f64>,
    s: &[bool],
    max_iter: usize,
) -> Result<(Mat<f64>, f64, f64, usize, bool)> {
    let mut f = project(f0, s);
    let (mut j, mut gj, mut p, mut l) = prob.cost_grad(f.as_ref())?;
    let g0 = project(&gj, s).fro().max(1.0);
    let mut pg = project(&gj, s).fro();
    for it in 0..max_iter {
        if pg <= POLISH_RTOL * g0 {
            return Ok((f, j, pg, it, true));
        }
        let (mm, c) = prob.am_terms(&p, &l);
        let fbar = pattern_cg(&mm, &l, &c, s, &f);
        let d = &fbar - &f;
        let slope = inner(&project(&gj, s), &d);
        if slope >= 0.0 {
            return Ok((f, j, pg, it, false));
        }
        if -slope <= DECREMENT_RTOL * j {
            // optimal on the pattern to working precision: ‖Π_S ∇J‖ is at its rounding floor
            return Ok((f, j, pg, it, true));
        }
        let mut sstep = 1.0;
        let mut accepted = None;
        for _ in 0..ARMIJO_MAX_HALVINGS {
            let ft = &f + &d * sstep;
            if let Some(cg) = prob.cost_grad_if_stabilizing(ft.as_ref())? {
                if cg.0 <= j + ARMIJO_SIGMA * sstep * slope {
                    accepted = Some((ft, cg));
                    break;
                }
            }
            sstep *= 0.5;
        }
        let Some((ft, cg)) = accepted else {
            return Ok((f, j, pg, it, false));
        };
        f = ft;
        (j, gj, p, l) = cg;
        pg = project(&gj, s).fro();
    }
    Ok((f, j, pg, max_iter, pg <= POLISH_RTOL * g0))
}

fn blocks_of(m: usize, n: usize, block: Option<(usize, usize)>) -> Result<(usize, usize)> {
    match block {
        None => Ok((1, 1)),
        Some((br, bc)) => {
            if br == 0 || bc == 0 || !m.is_multiple_of(br) || !n.is_multiple_of(bc) {
                return Err(invalid(
                    "block",
                    alloc::format!(
                        "block size ({br}, {bc}) must tile the gain of shape ({m}, {n})"
                    ),
                ));
            }
            Ok((br, bc))
        }
    }
}

/// Element or block magnitudes |X_b| (Frobenius norm per block), block-major (bi, bj).
fn block_norms(x: &Mat<f64>, br: usize, bc: usize) -> Mat<f64> {
    let (mb, nb) = (x.nrows() / br, x.ncols() / bc);
    Mat::from_fn(mb, nb, |bi, bj| {
        let mut s = 0.0;
        for j in 0..bc {
            for i in 0..br {
                let v = x[(bi * br + i, bj * bc + j)];
                s += v * v;
            }
        }
        crate::math::sqrt(s)
    })
}

/// The sparsity-promoting γ path. `gammas` must be non-negative and finite; they are processed in
/// the given order with warm starts (sort them increasing for the intended homotopy).
pub fn sparse_lqr(
    prob: &LqrProblem,
    gammas: &[f64],
    f0: Option<MatRef<'_, f64>>,
    opt: &SparseLqrOptions,
) -> Result<SparseLqrPath> {
    if !(opt.rho.is_finite() && opt.rho > 0.0) {
        return Err(invalid("rho", "must be finite and > 0"));
    }
    if !(opt.eps.is_finite() && opt.eps > 0.0) {
        return Err(invalid("eps", "must be finite and > 0"));
    }
    if !(opt.reweight_eps.is_finite() && opt.reweight_eps > 0.0) {
        return Err(invalid("reweight_eps", "must be finite and > 0"));
    }
    if opt.max_iter == 0 {
        return Err(invalid("max_iter", "must be >= 1"));
    }
    if let Some(g) = gammas.iter().find(|g| !(g.is_finite() && **g >= 0.0)) {
        return Err(invalid(
            "gammas",
            alloc::format!("every γ must be finite and >= 0 (got {g})"),
        ));
    }
    let (m, n) = (prob.m(), prob.n());
    let (br, bc) = blocks_of(m, n, opt.block)?;
    let f_c = prob.optimal_gain()?;
    let j_c = prob.cost(f_c.as_ref())?.ok_or(Error::NotStabilizing {
        arg: "F_c".into(),
        margin: f64::NAN,
    })?;
    let mut f = match f0 {
        Some(f0) => {
            prob.check_f(f0, "F0")?;
            let margin = prob.stability_margin(f0)?;
            if margin.is_nan() || margin <= 0.0 || prob.cost(f0)?.is_none() {
                // report the spectral radius (discrete) or abscissa (continuous), not the margin
                let measure = match prob.time {
                    Time::Discrete => 1.0 - margin,
                    Time::Continuous => -margin,
                };
                return Err(Error::NotStabilizing {
                    arg: "F0".into(),
                    margin: measure,
                });
            }
            f0.to_owned()
        }
        None => f_c.clone(),
    };
    let mut g = f.clone();
    let mut lam = Mat::<f64>::zeros(m, n);
    let reweight = |x: &Mat<f64>| -> Mat<f64> {
        let nrm = block_norms(x, br, bc);
        Mat::from_fn(nrm.nrows(), nrm.ncols(), |i, j| {
            1.0 / (nrm[(i, j)] + opt.reweight_eps)
        })
    };
    let mut w = match opt.penalty {
        Penalty::WeightedL1 => reweight(&f),
        _ => Mat::from_fn(m / br, n / bc, |_, _| 1.0),
    };
    let rho = opt.rho;
    let mut gains = Vec::with_capacity(gammas.len());
    // (J, ∇J, P, L) at f, carried from one F-step to the next
    let mut cg = prob.cost_grad(f.as_ref())?;
    for &gamma in gammas {
        let mut converged = false;
        let mut iters = 0;
        for k in 0..opt.max_iter {
            iters = k + 1;
            // F-step
            let u = &g - &lam * (1.0 / rho);
            (f, cg) = f_step(prob, &f, cg, &u, rho, opt.inner_max_iter)?;
            // G-step
            let v = &f + &lam * (1.0 / rho);
            let g_old = g.clone();
            let vn = block_norms(&v, br, bc);
            let thr = crate::math::sqrt(2.0 * gamma / rho);
            g = Mat::from_fn(m, n, |i, j| {
                let (bi, bj) = (i / br, j / bc);
                let nv = vn[(bi, bj)];
                let scale = match opt.penalty {
                    Penalty::Cardinality => {
                        if nv > thr {
                            1.0
                        } else {
                            0.0
                        }
                    }
                    _ => {
                        let a = gamma / rho * w[(bi, bj)];
                        if nv > a { 1.0 - a / nv } else { 0.0 }
                    }
                };
                if scale == 0.0 { 0.0 } else { v[(i, j)] * scale }
            });
            // dual update
            lam += (&f - &g) * rho;
            if opt.penalty == Penalty::WeightedL1 {
                w = reweight(&f);
            }
            let r1 = (&f - &g).fro();
            let r2 = (&g - &g_old).fro();
            if r1 < opt.eps && r2 < opt.eps {
                converged = true;
                break;
            }
        }
        // the sparsity pattern: the non-zero entries of G, or with block sparsity the whole blocks in
        // which G is non-zero (the structured problem is then over which agents talk to which)
        let s = if opt.block.is_some() {
            block_pattern_full(&g, br, bc)
        } else {
            pattern(&g)
        };
        let nnz = s.iter().filter(|v| **v).count();
        let nnz_blocks = {
            let bn = block_norms(&g, br, bc);
            let mut c = 0;
            for j in 0..bn.ncols() {
                for i in 0..bn.nrows() {
                    if bn[(i, j)] != 0.0 {
                        c += 1;
                    }
                }
            }
            c
        };
        // a stabilizing starting point on the pattern
        let start = if prob.cost(g.as_ref())?.is_some() {
            Some(g.clone())
        } else {
            let pf = project(&f, &s);
            if prob.cost(pf.as_ref())?.is_some() {
                Some(pf)
            } else {
                None
            }
        };
        let entry = match start {
            None => SparseGain {
                gamma,
                f: g.clone(),
                nnz,
                nnz_blocks,
                j: f64::INFINITY,
                loss: f64::INFINITY,
                iterations: iters,
                converged: false,
                stability_margin: prob.stability_margin(g.as_ref())?,
                polish_gradient: f64::NAN,
                polish_iterations: 0,
                polish_converged: false,
            },
            Some(st) => {
                let (fp, jp, pg, pit, pconv) = if opt.polish {
                    polish(prob, &st, &s, opt.polish_max_iter)?
                } else {
                    let (j, gj, _, _) = prob.cost_grad(st.as_ref())?;
                    let pg = project(&gj, &s).fro();
                    (st, j, pg, 0, false)
                };
                let margin = prob.stability_margin(fp.as_ref())?;
                SparseGain {
                    gamma,
                    f: fp,
                    nnz,
                    nnz_blocks,
                    j: jp,
                    loss: (jp - j_c) / j_c,
                    iterations: iters,
                    converged: converged && margin > 0.0,
                    stability_margin: margin,
                    polish_gradient: pg,
                    polish_iterations: pit,
                    polish_converged: pconv,
                }
            }
        };
        gains.push(entry);
    }
    Ok(SparseLqrPath { f_c, j_c, gains })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::Lcg;
    use faer::linalg::solvers::Solve;

    fn spd(rng: &mut Lcg, n: usize, scale: f64) -> Mat<f64> {
        let x = Mat::from_fn(n, n, |_, _| rng.next() - 0.5);
        (&x * x.transpose() + Mat::<f64>::identity(n, n) * 0.1) * scale
    }

    /// `am_solve` against the dense Kronecker system `(L ⊗ 2M + ρ I) vec X = vec C`.
    #[test]
    fn am_solve_equals_kronecker_solve() {
        let mut rng = Lcg(7);
        for &(p, n, scale_m, scale_l, rho) in &[
            (1, 1, 1.0, 1.0, 1.0),
            (1, 5, 3.0, 0.5, 100.0),
            (4, 1, 1.0, 2.0, 0.1),
            (3, 7, 1e3, 10.0, 100.0),
            (6, 12, 1e5, 1e2, 1.0),
            (5, 40, 1.0, 1e-3, 1e-2),
        ] {
            let m = spd(&mut rng, p, scale_m);
            let l = spd(&mut rng, n, scale_l);
            let c = Mat::from_fn(p, n, |_, _| rng.next() - 0.5);
            let x = am_solve(&m, &l, &c, rho).unwrap();
            let big = Mat::from_fn(p * n, p * n, |r, s| {
                let (i, j, k, q) = (r % p, r / p, s % p, s / p);
                2.0 * l[(j, q)] * m[(i, k)] + if r == s { rho } else { 0.0 }
            });
            let vc = Mat::from_fn(p * n, 1, |r, _| c[(r % p, r / p)]);
            let vx = big.partial_piv_lu().solve(&vc);
            let mut err = 0.0_f64;
            let mut nrm = 0.0_f64;
            for j in 0..n {
                for i in 0..p {
                    err = err.max((x[(i, j)] - vx[(j * p + i, 0)]).abs());
                    nrm = nrm.max(vx[(j * p + i, 0)].abs());
                }
            }
            assert!(
                err <= 1e-10 * nrm,
                "p={p} n={n}: max error {err:e} of {nrm:e}"
            );
            // and its residual, relative to the terms of the equation
            let res = &m * &x * &l * 2.0 + &x * rho - &c;
            let scale = (&m * &x * &l * 2.0).norm_max() + rho * x.norm_max() + c.norm_max();
            assert!(
                res.norm_max() <= 1e-13 * scale,
                "p={p} n={n}: residual {:e}",
                res.norm_max()
            );
        }
    }

    #[test]
    fn am_solve_refuses_an_indefinite_l() {
        let m = Mat::<f64>::identity(2, 2);
        let l = Mat::from_fn(3, 3, |i, j| if i == j { [1.0, -5.0, 1.0][i] } else { 0.0 });
        let c = Mat::from_fn(2, 3, |_, _| 1.0);
        assert!(matches!(
            am_solve(&m, &l, &c, 1.0),
            Err(Error::Singular { .. })
        ));
    }
}
