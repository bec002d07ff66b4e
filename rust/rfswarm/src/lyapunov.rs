//! Lyapunov, Sylvester and Riccati solvers (SciPy's conventions and names).
//!
//! ```text
//! solve_continuous_lyapunov(a, q):  a x + x aᵀ = q
//! solve_discrete_lyapunov(a, q):    a x aᵀ − x + q = 0
//! solve_sylvester(a, b, q):         a x + x b = q
//! dlqr(A, B, Q, R) -> (K, P):       P = AᵀPA − AᵀPB (R + BᵀPB)⁻¹ BᵀPA + Q,  K = (R + BᵀPB)⁻¹BᵀPA
//! lqr(A, B, Q, R)  -> (K, P):       AᵀP + PA − PBR⁻¹BᵀP + Q = 0,           K = R⁻¹BᵀP
//! ```
//!
//! Algorithms (chosen because faer, which gives us fast blocked LU and matrix products, has no
//! public real Schur form — see `docs/solvers.md`):
//! * continuous Lyapunov and Sylvester: the Cayley transform `c = (a − pI)⁻¹(a + pI)` to a Stein
//!   equation, solved by squared Smith doubling (three products per step; `Cayley`), with the
//!   Newton iteration for the matrix sign function of the block-triangular `[[a, −q], [0, −b]]`
//!   (Roberts 1980, norm scaling) as the fallback when the doubling declines (a very non-normal
//!   `a`). Both need the spectra of `a` and `b` both in the open left, or both in the open right
//!   half-plane — the case of every Gramian of a stabilized loop.
//! * discrete Lyapunov: squared Smith doubling `X ← X + A_k X A_kᵀ, A_k ← A_k²` for `ρ(a) < 1`;
//!   otherwise the bilinear (Cayley) transform to a continuous equation and the sign function.
//! * every other uniquely solvable equation (mixed spectra, eigenvalues on both sides of the unit
//!   circle, scales the one-parameter scaling cannot serve): Bartels–Stewart on a complex Schur form
//!   (`crate::schur`), slower but general — the domain is SciPy's. Singular and nearly singular
//!   equations are refused (`Singular`) by a backward-error test after refinement.
//! * `dlqr`: the structure-preserving doubling algorithm (SDA, Chu, Fan & Lin 2005), quadratically
//!   convergent and free of any initial stabilizing gain.
//! * `lqr`: the sign function of the Hamiltonian (Roberts; Byers), then Newton–Kleinman steps that
//!   polish the solution to the accuracy of the Lyapunov solver.
//! * Gramian pairs: the two Lyapunov equations of a closed loop (`P` with `Aclᵀ`, `L` with `Acl`)
//!   share one iteration (one inverse, or one squaring, per step), see [`gramians_continuous`] and
//!   [`gramians_discrete`].

use alloc::vec::Vec;
use faer::linalg::solvers::DenseSolveCore;
use faer::prelude::*;
use faer::{Mat, MatRef};

use crate::error::{Error, Result, invalid, shape_err};

/// Frobenius norm by a plain sum of squares. faer's `norm_l2` is overflow-safe but recurses over
/// column pairs with a SIMD dispatch per call: on the 72×72 Gramians of the sparse-LQR path it
/// took two thirds of the whole path (measured). The plain sum falls back to it only when the
/// squares over- or underflow.
pub(crate) trait Fro {
    fn fro(&self) -> f64;
}

impl Fro for MatRef<'_, f64> {
    fn fro(&self) -> f64 {
        // eight independent accumulators over contiguous columns (one running sum is bound by
        // the latency of the addition)
        let mut acc = [0.0_f64; 8];
        let mut s = 0.0;
        for j in 0..self.ncols() {
            let col = self.col(j);
            match col.try_as_col_major() {
                Some(c) => {
                    let sl = c.as_slice();
                    let mut chunks = sl.chunks_exact(8);
                    for ch in &mut chunks {
                        for k in 0..8 {
                            acc[k] += ch[k] * ch[k];
                        }
                    }
                    for v in chunks.remainder() {
                        s += v * v;
                    }
                }
                None => {
                    for v in col.iter() {
                        s += v * v;
                    }
                }
            }
        }
        s += acc.iter().sum::<f64>();
        if s.is_finite() && s > 1e-280 {
            crate::math::sqrt(s)
        } else if s.is_nan() {
            f64::NAN
        } else {
            self.norm_l2()
        }
    }
}

impl Fro for Mat<f64> {
    fn fro(&self) -> f64 {
        self.as_ref().fro()
    }
}

/// Iteration cap of the sign-function and doubling iterations.
pub const MAX_ITER: usize = 100;

fn check_square(arg: &str, a: MatRef<'_, f64>) -> Result<usize> {
    if a.nrows() != a.ncols() {
        return Err(shape_err(
            arg,
            "a square matrix",
            alloc::format!("({}, {})", a.nrows(), a.ncols()),
        ));
    }
    check_finite_mat(arg, a)?;
    Ok(a.nrows())
}

pub(crate) fn check_finite_mat(arg: &str, a: MatRef<'_, f64>) -> Result<()> {
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            if !a[(i, j)].is_finite() {
                return Err(Error::NonFinite { arg: arg.into() });
            }
        }
    }
    Ok(())
}

fn check_shape(arg: &str, a: MatRef<'_, f64>, r: usize, c: usize) -> Result<()> {
    if a.nrows() != r || a.ncols() != c {
        return Err(shape_err(
            arg,
            alloc::format!("({r}, {c})"),
            alloc::format!("({}, {})", a.nrows(), a.ncols()),
        ));
    }
    check_finite_mat(arg, a)
}

/// Inverse by Gauss–Jordan elimination with partial pivoting ([`gauss_jordan_inverse`], faer's
/// LU inverse above n = 160); refuses a numerically singular matrix.
pub(crate) fn inverse(a: MatRef<'_, f64>, what: &str) -> Result<Mat<f64>> {
    Ok(inverse_norms(a, a.fro(), what)?.0)
}

/// [`inverse`] given `‖a‖_F`; also returns `‖a⁻¹‖_F`. (The norm is finite exactly when every
/// entry is: [`Fro`] rescales instead of overflowing.)
fn inverse_norms(a: MatRef<'_, f64>, norm_a: f64, what: &str) -> Result<(Mat<f64>, f64)> {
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
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if crate::math::cpu_has_avx2() {
        // SAFETY: `cpu_has_avx2()` reported AVX2 on this CPU, the one requirement of a
        // `#[target_feature(enable = "avx2")]` function.
        #[allow(unsafe_code)]
        return unsafe { gauss_jordan_inverse_avx2(a) };
    }
    gauss_jordan_inverse_body(a)
}

/// [`gauss_jordan_inverse`] with the vector loops of its panels built for AVX2 (the same
/// operations, no FMA contraction).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
fn gauss_jordan_inverse_avx2(a: MatRef<'_, f64>) -> Option<Mat<f64>> {
    gauss_jordan_inverse_body(a)
}

#[inline(always)]
fn gauss_jordan_inverse_body(a: MatRef<'_, f64>) -> Option<Mat<f64>> {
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
const GJ_BLOCK: usize = 8;

/// Above this order the inverse is faer's (LU, then the triangular inverses): on the
/// benchmark's matrices (row exchanges at most steps) blocked Gauss–Jordan took 0.68, 0.87 and
/// 0.92 of faer's time at n = 72, 100 and 150, and 1.03 and 1.08 at n = 200 and 300.
const GJ_MAX_N: usize = 160;

/// One sequential Gauss–Jordan step on one column: exchange rows `k` and `p`, replace row `k` by
/// `r = c_k / pivot` and subtract `r · f` (`f`: the step's pivot column, zero at `k`).
#[inline(always)]
fn gj_step(c: &mut [f64], f: &[f64], k: usize, p: usize, ip: f64) {
    c.swap(k, p);
    let r = c[k] * ip;
    for (x, &fi) in c.iter_mut().zip(f) {
        *x -= r * fi;
    }
    c[k] = r;
}

fn sym(a: &Mat<f64>) -> Mat<f64> {
    let n = a.nrows();
    Mat::from_fn(n, n, |i, j| 0.5 * (a[(i, j)] + a[(j, i)]))
}

fn ident(n: usize) -> Mat<f64> {
    Mat::identity(n, n)
}

fn rel_change(new: &Mat<f64>, old: &Mat<f64>) -> f64 {
    (new - old).fro() / new.fro().max(f64::MIN_POSITIVE)
}

/// Scaling and stopping rule shared by the Newton iterations for the matrix sign function:
/// norm scaling until the relative change drops below 1e-2 (then unscaled, quadratic Newton), one
/// more step after it drops below 1e-11, at most [`MAX_ITER`] steps. The Lyapunov and Gramian
/// iterations, the Gramian pair and `lqr`'s Hamiltonian iteration also stop early by
/// [`SignSchedule::quadratic_stop`].
struct SignSchedule {
    scaling: bool,
    done: bool,
    prev: f64,
}

impl SignSchedule {
    fn new() -> Self {
        Self {
            scaling: true,
            done: false,
            prev: f64::INFINITY,
        }
    }

    /// The scaling factor `sqrt(num/den)` (norms of the inverse over the iterate), or 1.
    fn factor(&self, num: f64, den: f64) -> f64 {
        if self.scaling {
            crate::math::sqrt(num / den)
        } else {
            1.0
        }
    }

    /// Higham's stopping test for the quadratically convergent (unscaled) Newton sign iteration
    /// (*Functions of Matrices*, 2008, §5.8): after an unscaled step `X_{k+1} = ½(X_k + X_k⁻¹)`,
    /// `‖X_{k+1} − S‖ ≲ ½ ‖X_k⁻¹‖ ‖X_{k+1} − X_k‖²`, so the iterate just computed is already at
    /// the limit when `ch² · ‖X_{k+1}‖ ‖X_k⁻¹‖ ≤ η` with `ch` the relative change. Higham
    /// suggests η = n·u; we take η = 20ε (a predicted relative error of 2·10⁻¹⁵) because the
    /// Lyapunov solvers refine — a whole second solve — when the backward error exceeds 10⁻¹⁴,
    /// and with η = n·ε a 100-state benchmark equation stopped one step early enough to need
    /// it (measured: twice the time).
    ///
    /// `ch` is the change of the matrix block, `ratio` = `‖X_{k+1}‖_F ‖X_k⁻¹‖_F` (≥ n). For the
    /// block-triangular iterations `[[A, C], [0, B]]` the inverse's off-diagonal block is
    /// `−A⁻¹ C B⁻¹`, so the right-hand-side block's error carries about `ratio²` instead of
    /// `ratio`: `ch_rhs` (its relative change, 0 for `lqr`, whose iterate is one matrix) is held to
    /// `ch_rhs² · ratio² ≤ η`. Not every caller checks a residual afterwards (the Gramian pair
    /// and `solve_continuous_lyapunov_stable` do not), so the test must be conservative on its own.
    /// This stops up to two steps (inverses) before the rule of [`SignSchedule::advance`], which
    /// waits for a change below 1e-11 and then takes one more step: the 72-state Lyapunov
    /// equation of the benchmark converges in 7 inverses instead of 9.
    fn quadratic_stop(&self, ch: f64, ch_rhs: f64, ratio: f64) -> bool {
        let eta = 20.0 * f64::EPSILON;
        !self.scaling && ch * ch * ratio <= eta && ch_rhs * ch_rhs * ratio * ratio <= eta
    }

    /// After step `it` with relative change `ch`: `Ok(true)` when the iteration should stop.
    fn advance(&mut self, ch: f64, it: usize, method: &str) -> Result<bool> {
        if self.done {
            return Ok(true);
        }
        if ch < 1e-2 {
            self.scaling = false;
        }
        // converged, or stagnating at rounding level (ill-conditioned iterates): one more step
        if ch < 1e-11 || (ch < 1e-8 && ch >= self.prev) {
            self.done = true;
        }
        self.prev = ch;
        if it + 1 == MAX_ITER {
            return Err(Error::NoConvergence {
                method: method.into(),
                iterations: MAX_ITER,
                residual: ch,
            });
        }
        Ok(false)
    }
}

/// Which half-plane the spectra lie in, as found by the sign iteration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Half {
    Left,
    Right,
}

fn sign_limit(ak: &Mat<f64>) -> Option<Half> {
    let n = ak.nrows();
    let i = ident(n);
    let tol = 1e-6 * crate::math::sqrt(n as f64);
    if (ak + &i).fro() <= tol {
        Some(Half::Left)
    } else if (ak - &i).fro() <= tol {
        Some(Half::Right)
    } else {
        None
    }
}

/// Sign-function solver of `a x + x b = q`. When `b_is_at`, `b = aᵀ` and one inverse per step
/// serves both. `qs` are several right-hand sides solved together (they share the iterates).
fn sign_sylvester_multi(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    b_is_at: bool,
    qs: &[MatRef<'_, f64>],
    method: &str,
) -> Result<Vec<Mat<f64>>> {
    let (xs, half) = sign_core(a, b, b_is_at, qs, method)?;
    match half {
        Some(_) => Ok(xs),
        None => Err(invalid(
            "a",
            "the sign-function solver needs the spectra of a and b (b = aᵀ for Lyapunov) both in the \
             open left or both in the open right half-plane (e.g. a stable a); this input has mixed spectra",
        )),
    }
}

/// `x ← (c·x + y/c)/2` in place, column by column; returns `(‖x_new − x_old‖_F², ‖x_new‖_F²)`
/// (the relative change of the sign iteration without a temporary). Four-lane accumulators in
/// locals and an AVX2 build where the CPU has it: the first version, with its accumulators
/// captured by a closure, compiled to scalar code with the sums in memory, and took 18 % of a
/// 72×72 Lyapunov solve (perf).
fn average_in_place(x: &mut Mat<f64>, y: MatRef<'_, f64>, c: f64) -> (f64, f64) {
    let wide = crate::math::cpu_has_avx2();
    let (mut dd, mut nn) = (0.0, 0.0);
    for j in 0..x.ncols() {
        let xc = x.col_as_slice_mut(j);
        let yc = y.col(j);
        let (d, s) = match yc.try_as_col_major() {
            Some(yc) => average_slice(xc, yc.as_slice(), c, wide),
            None => {
                let (h, hi) = (0.5 * c, 0.5 / c);
                let (mut d, mut s) = (0.0, 0.0);
                for (k, xv) in xc.iter_mut().enumerate() {
                    let v = h * *xv + hi * yc[k];
                    let e = v - *xv;
                    d += e * e;
                    s += v * v;
                    *xv = v;
                }
                (d, s)
            }
        };
        dd += d;
        nn += s;
    }
    (dd, nn)
}

fn average_slice(x: &mut [f64], y: &[f64], c: f64, wide: bool) -> (f64, f64) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if wide {
        // SAFETY: `wide` is only true when `cpu_has_avx2()` reported AVX2 on this CPU, the one
        // requirement of a `#[target_feature(enable = "avx2")]` function.
        #[allow(unsafe_code)]
        return unsafe { average_slice_avx2(x, y, c) };
    }
    let _ = wide;
    average_slice_body(x, y, c)
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
fn average_slice_avx2(x: &mut [f64], y: &[f64], c: f64) -> (f64, f64) {
    average_slice_body(x, y, c)
}

#[inline(always)]
fn average_slice_body(x: &mut [f64], y: &[f64], c: f64) -> (f64, f64) {
    let (h, hi) = (0.5 * c, 0.5 / c);
    let (mut dd, mut nn) = ([0.0_f64; 4], [0.0_f64; 4]);
    let mut xs = x.chunks_exact_mut(4);
    let mut ys = y.chunks_exact(4);
    for (xq, yq) in (&mut xs).zip(&mut ys) {
        for k in 0..4 {
            let v = h * xq[k] + hi * yq[k];
            let e = v - xq[k];
            dd[k] += e * e;
            nn[k] += v * v;
            xq[k] = v;
        }
    }
    let (mut d, mut s) = (0.0, 0.0);
    for (xv, &yv) in xs.into_remainder().iter_mut().zip(ys.remainder()) {
        let v = h * *xv + hi * yv;
        let e = v - *xv;
        d += e * e;
        s += v * v;
        *xv = v;
    }
    (
        d + (dd[0] + dd[1]) + (dd[2] + dd[3]),
        s + (nn[0] + nn[1]) + (nn[2] + nn[3]),
    )
}

/// `(‖x‖_F, relative change)` from the sums of squares of [`average_in_place`]. Plain sums
/// overflow beyond entries of ~1e154 and lose precision below ~1e-154; there the norm is
/// recomputed overflow-safe ([`Fro`]) and the change, which the in-place update cannot recover,
/// is reported as unknown (infinite: the iteration goes on; once its iterates approach the sign
/// matrix, of norm ≥ 1, the sums are exact again).
fn carried_norm(x: &Mat<f64>, (d, s): (f64, f64)) -> (f64, f64) {
    if s.is_finite() && d.is_finite() && s > 1e-280 {
        let nx = crate::math::sqrt(s);
        (nx, crate::math::sqrt(d) / nx)
    } else {
        (x.fro(), f64::INFINITY)
    }
}

/// `c ← (s·c + (1/s)·l c r)/2` in place, `t` and `y` scratch of c's shape (two products, no
/// other temporary): the right-hand-side update of the sign iteration. Returns
/// `(‖c_new‖_F, relative change)` (see [`carried_norm`]), for the stopping test.
fn congruence_step(
    c: &mut Mat<f64>,
    l: MatRef<'_, f64>,
    r: MatRef<'_, f64>,
    s: f64,
    (t, y): (&mut Mat<f64>, &mut Mat<f64>),
) -> (f64, f64) {
    use faer::linalg::matmul::matmul;
    use faer::{Accum, Par};
    matmul(t.as_mut(), Accum::Replace, l, c.as_ref(), 1.0, Par::Seq);
    matmul(y.as_mut(), Accum::Replace, t.as_ref(), r, 1.0, Par::Seq);
    let sums = average_in_place(c, y.as_ref(), s);
    carried_norm(c, sums)
}

/// The sign iteration; returns the solutions and the common half-plane of the spectra (None if mixed).
///
/// All updates run in place on preallocated iterates (one inverse per step is the only
/// allocation; with `b = aᵀ` the transposed inverse is a view, not a copy): at n = 72 the
/// temporaries of the operator form had cost a third of the solve (1.11 → 0.77 ms, 7 steps).
fn sign_core(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    b_is_at: bool,
    qs: &[MatRef<'_, f64>],
    method: &str,
) -> Result<(Vec<Mat<f64>>, Option<Half>)> {
    let mut ak = a.to_owned();
    let mut bk = if b_is_at {
        Mat::zeros(0, 0)
    } else {
        b.to_owned()
    };
    let mut cs: Vec<Mat<f64>> = qs.iter().map(|q| -q.to_owned()).collect();
    let (n, m) = (a.nrows(), b.nrows());
    let (mut t, mut y) = (Mat::<f64>::zeros(n, m), Mat::<f64>::zeros(n, m));
    let mut sched = SignSchedule::new();
    let (mut na, mut nb) = (ak.fro(), if b_is_at { 0.0 } else { bk.fro() });
    for it in 0..MAX_ITER {
        let (ai, nai) = inverse_norms(
            ak.as_ref(),
            na,
            "a (matrix sign iteration): eigenvalue on or near the imaginary axis",
        )?;
        let (bi_own, nbi) = if b_is_at {
            (None, nai)
        } else {
            let (m, nm) = inverse_norms(
                bk.as_ref(),
                nb,
                "b (matrix sign iteration): eigenvalue on or near the imaginary axis",
            )?;
            (Some(m), nm)
        };
        let bi = match &bi_own {
            Some(m) => m.as_ref(),
            None => ai.transpose(),
        };
        let num = nai + nbi;
        let den = na + if b_is_at { na } else { nb };
        let c = sched.factor(num, den);
        let mut ch_rhs = 0.0_f64;
        for ck in cs.iter_mut() {
            ch_rhs = ch_rhs.max(congruence_step(ck, ai.as_ref(), bi, c, (&mut t, &mut y)).1);
        }
        let sums = average_in_place(&mut ak, ai.as_ref(), c);
        let mut ch;
        (na, ch) = carried_norm(&ak, sums);
        let mut ratio = na * nai;
        if !b_is_at {
            // (with b = aᵀ, bₖ = aₖᵀ throughout and is never formed)
            let sums = average_in_place(&mut bk, bi, c);
            let chb;
            (nb, chb) = carried_norm(&bk, sums);
            ch = ch.max(chb);
            ratio = ratio.max(nb * nbi);
        }
        if sched.quadratic_stop(ch, ch_rhs, ratio) || sched.advance(ch, it, method)? {
            break;
        }
    }
    let ha = sign_limit(&ak);
    let hb = if b_is_at { ha } else { sign_limit(&bk) };
    let (s, half) = match (ha, hb) {
        (Some(Half::Left), Some(Half::Left)) => (0.5, Some(Half::Left)),
        (Some(Half::Right), Some(Half::Right)) => (-0.5, Some(Half::Right)),
        _ => (0.0, None),
    };
    Ok((cs.into_iter().map(|c| c * s).collect(), half))
}

/// Solve `a x + x b = q` (SciPy's `solve_sylvester`).
pub fn solve_sylvester(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
) -> Result<Mat<f64>> {
    let n = check_square("a", a)?;
    let m = check_square("b", b)?;
    check_shape("q", q, n, m)?;
    if n == 0 || m == 0 {
        return Ok(Mat::zeros(n, m));
    }
    let (na, nb) = (a.fro(), b.fro());
    let residual = |x: &Mat<f64>| {
        let res = q.to_owned() - (a * x + x * b);
        (res, (na + nb) * x.fro() + q.fro())
    };
    if let Some(cay) = Cayley::new(a, Some(b), false) {
        if let Ok(x) = refined(|r| cay.solve_one(r), residual, q, "Cayley") {
            return Ok(x);
        }
    }
    // refined and checked like every other path: until the tenth session the sign iteration's
    // answer was returned as it came, and on a very non-normal pair (cond(a) ≈ 4·10¹⁰) that was
    // a backward error of 5.7·10⁻⁶ where SciPy reaches 5.5·10⁻¹⁷
    let by_sign = refined(
        |r| {
            let mut out = sign_sylvester_multi(a, b, false, &[r], "solve_sylvester")?;
            Ok(out.remove(0))
        },
        residual,
        q,
        "sign function",
    );
    match by_sign {
        Ok(x) => Ok(x),
        // mixed spectra, an eigenvalue near the imaginary axis, scales too far apart, or a
        // backward error the sign iteration cannot bring below 1e-12
        Err(_) => {
            let bs = crate::schur::SylvesterSchur::new(a, b)?;
            refined(
                |r| bs.solve(r),
                residual,
                q,
                "a x + x b = q is nearly singular (a and −b have nearly common eigenvalues)",
            )
        }
    }
}

/// Iterative refinement of the solution of a linear matrix equation — up to two correction
/// steps while the backward error `‖residual‖ / scale` exceeds 1e-14 — and a refusal
/// (`Singular`, with `what`) when the equation is too ill-conditioned to meet 1e-12.
fn refined(
    solve: impl Fn(MatRef<'_, f64>) -> Result<Mat<f64>>,
    residual: impl Fn(&Mat<f64>) -> (Mat<f64>, f64),
    q: MatRef<'_, f64>,
    what: &str,
) -> Result<Mat<f64>> {
    let mut x = solve(q)?;
    let mut berr = f64::NAN;
    for step in 0..3 {
        let (res, scale) = residual(&x);
        berr = res.fro() / scale.max(f64::MIN_POSITIVE);
        if berr <= 1e-14 || step == 2 {
            break;
        }
        x += solve(res.as_ref())?;
    }
    if berr.is_nan() || berr > 1e-12 {
        return Err(Error::Singular {
            what: alloc::format!("{what}: backward error {berr:.1e} after refinement"),
        });
    }
    Ok(x)
}

/// Solve `a x + x aᵀ = q` (SciPy's `solve_continuous_lyapunov`).
pub fn solve_continuous_lyapunov(a: MatRef<'_, f64>, q: MatRef<'_, f64>) -> Result<Mat<f64>> {
    let n = check_square("a", a)?;
    check_shape("q", q, n, n)?;
    if n == 0 {
        return Ok(Mat::zeros(0, 0));
    }
    let na = a.fro();
    let residual = |x: &Mat<f64>| {
        let res = q.to_owned() - (a * x + x * a.transpose());
        (res, 2.0 * na * x.fro() + q.fro())
    };
    let symmetric = is_symmetric(q);
    if let Some(cay) = Cayley::new(a, None, false) {
        if let Ok(x) = refined(|r| cay.solve_one(r), residual, q, "Cayley") {
            return Ok(if symmetric { sym(&x) } else { x });
        }
    }
    let by_sign = refined(
        |r| {
            let mut out =
                sign_sylvester_multi(a, a.transpose(), true, &[r], "solve_continuous_lyapunov")?;
            Ok(out.remove(0))
        },
        residual,
        q,
        "a x + x aᵀ = q is nearly singular (eigenvalues of a near the imaginary axis)",
    );
    let x = match by_sign {
        Ok(x) => x,
        // mixed spectrum (or one the sign iteration cannot resolve): Bartels–Stewart
        Err(_) => {
            let bs = crate::schur::LyapunovSchur::new(a, false)?;
            refined(
                |r| bs.solve(r),
                residual,
                q,
                "a x + x aᵀ = q is nearly singular (two eigenvalues of a nearly sum to zero)",
            )?
        }
    };
    Ok(if symmetric { sym(&x) } else { x })
}

fn is_symmetric(q: MatRef<'_, f64>) -> bool {
    let n = q.nrows();
    let s = q.norm_max();
    (0..n).all(|j| (0..j).all(|i| (q[(i, j)] - q[(j, i)]).abs() <= 1e-14 * s))
}

/// Solutions of [`smith`]: the `a`-equations and the transposed ones.
type SmithOut = (Vec<Mat<f64>>, Vec<Mat<f64>>);

/// When [`smith`] gives up: after `max_steps` squarings, when a squared iterate's Frobenius
/// norm exceeds `max_norm` (or is not finite), or when the rounding-error bound of the sum,
/// `ε Σ_k ‖a_k‖_F ‖b_k‖_F ‖x_k‖_F` (the products' forward-error bound, accumulated over the
/// steps), exceeds `max_error · ‖x‖_F` for some equation.
#[derive(Clone, Copy)]
struct SmithLimits {
    max_steps: usize,
    max_norm: f64,
    max_error: f64,
    /// every right-hand side is symmetric and `b = aᵀ`: each increment `a_k x a_kᵀ` is formed
    /// as its lower triangle only (the iterates stay symmetric; see [`add_lower_mirrored`])
    symmetric: bool,
}

/// The discrete Lyapunov solver's limits: growth to 1e100 shows `ρ(a) ≥ 1`; the solver checks
/// its residual itself.
const SMITH_PLAIN: SmithLimits = SmithLimits {
    max_steps: MAX_ITER,
    max_norm: 1e100,
    max_error: f64::INFINITY,
    symmetric: false,
};

/// [`SMITH_PLAIN`] for symmetric right-hand sides (the closed-loop Gramians).
const SMITH_SYMMETRIC: SmithLimits = SmithLimits {
    symmetric: true,
    ..SMITH_PLAIN
};

/// `x ← x + inc` for symmetric `x` where only the lower triangle of `inc` is valid: the lower
/// triangle is updated and copied onto the upper one (the next product needs all of `x`).
/// Returns `(‖inc‖_F, ‖x‖_F)` of the symmetric matrices, from the same pass.
fn add_lower_mirrored(x: &mut Mat<f64>, inc: &mut Mat<f64>) -> (f64, f64) {
    let n = x.nrows();
    let (mut di, mut dx, mut si, mut sx) = (0.0, 0.0, 0.0, 0.0);
    for j in 0..n {
        let ic = inc.col_as_slice(j);
        let xc = x.col_as_slice_mut(j);
        let v = ic[j];
        let y = xc[j] + v;
        xc[j] = y;
        di += v * v;
        dx += y * y;
        for (xv, &v) in xc[j + 1..].iter_mut().zip(&ic[j + 1..]) {
            let y = *xv + v;
            *xv = y;
            si += v * v;
            sx += y * y;
        }
    }
    for j in 0..n {
        for i in j + 1..n {
            x[(j, i)] = x[(i, j)];
        }
    }
    let (ni2, nx2) = (di + 2.0 * si, dx + 2.0 * sx);
    // (an exact zero takes the fallback too: underflowed squares also sum to zero)
    let ok = |s: f64| s.is_finite() && s > 1e-280;
    if ok(ni2) && ok(nx2) {
        (crate::math::sqrt(ni2), crate::math::sqrt(nx2))
    } else {
        // over- or underflow in the sums of squares: the overflow-safe norms of the full matrices
        for j in 0..n {
            for i in j + 1..n {
                inc[(j, i)] = inc[(i, j)];
            }
        }
        (inc.fro(), x.fro())
    }
}

/// Smith doubling for `a x b − x + q_i = 0` (`b = aᵀ` when `b` is `None`; several right-hand
/// sides), and, for `b = aᵀ` only, the transposed equations `aᵀ y a − y + p_i = 0` sharing the
/// squarings. Returns `None` when the iteration shows `ρ(a)ρ(b) ≥ 1` or reaches `lim`.
fn smith(
    a: MatRef<'_, f64>,
    b: Option<MatRef<'_, f64>>,
    qs: &[MatRef<'_, f64>],
    ps: &[MatRef<'_, f64>],
    lim: SmithLimits,
) -> Result<Option<SmithOut>> {
    use faer::linalg::matmul::matmul;
    use faer::{Accum, Par};
    let (n, m) = (a.nrows(), b.map_or(a.nrows(), |b| b.nrows()));
    let mut ak = a.to_owned();
    let mut bk = b.map(|b| b.to_owned());
    let mut xs: Vec<Mat<f64>> = qs.iter().map(|q| q.to_owned()).collect();
    let mut ys: Vec<Mat<f64>> = ps.iter().map(|p| p.to_owned()).collect();
    // scratch, allocated once: a product, the increment, the next squares
    let (mut t, mut inc) = (Mat::zeros(n, m), Mat::zeros(n, m));
    let (mut sq, mut sqb) = (Mat::zeros(n, n), Mat::zeros(m, m));
    // x ← x + inc with inc = l x r; returns (‖inc‖_F, ‖x_new‖_F)
    let symmetric = lim.symmetric && b.is_none();
    let mut step = |x: &mut Mat<f64>, l: MatRef<'_, f64>, r: MatRef<'_, f64>| -> (f64, f64) {
        matmul(t.as_mut(), Accum::Replace, l, x.as_ref(), 1.0, Par::Seq);
        if symmetric {
            // l x lᵀ is symmetric: its lower triangle only. faer's triangular product takes
            // about two thirds of the full product's time at n = 72 and 100 (11 against 16 µs at
            // n = 72, this machine), but the copy onto the upper triangle takes most of that
            // back: the CW γ path ran 2–3 % faster (medians of four alternating runs)
            use faer::linalg::matmul::triangular::{BlockStructure, matmul as tri_matmul};
            tri_matmul(
                inc.as_mut(),
                BlockStructure::TriangularLower,
                Accum::Replace,
                t.as_ref(),
                BlockStructure::Rectangular,
                r,
                BlockStructure::Rectangular,
                1.0,
                Par::Seq,
            );
            return add_lower_mirrored(x, &mut inc);
        }
        matmul(inc.as_mut(), Accum::Replace, t.as_ref(), r, 1.0, Par::Seq);
        let ni = inc.fro();
        for j in 0..x.ncols() {
            for (xv, &iv) in x.col_as_slice_mut(j).iter_mut().zip(inc.col_as_slice(j)) {
                *xv += iv;
            }
        }
        (ni, x.fro())
    };
    // the norms of the iterates, carried from step to step
    let mut nxs: Vec<f64> = xs.iter().chain(ys.iter()).map(|x| x.fro()).collect();
    // the rounding-error bounds of the sums, over ε
    let mut errs: Vec<f64> = alloc::vec![0.0; nxs.len()];
    let mut na = ak.fro();
    let mut nb = bk.as_ref().map_or(na, |bk| bk.fro());
    for _ in 0..lim.max_steps {
        let mut small = true;
        let mut finite = true;
        let nq = xs.len();
        for (k, x) in xs.iter_mut().chain(ys.iter_mut()).enumerate() {
            let (ni, nx) = match (&bk, k < nq) {
                (Some(bk), _) => step(x, ak.as_ref(), bk.as_ref()),
                (None, true) => step(x, ak.as_ref(), ak.transpose()),
                (None, false) => step(x, ak.transpose(), ak.as_ref()),
            };
            small &= ni <= 1e-17 * nxs[k].max(f64::MIN_POSITIVE);
            finite &= nx.is_finite();
            errs[k] += na * nb * nxs[k];
            nxs[k] = nx;
        }
        if !finite {
            return Ok(None);
        }
        // After this step x = Σ_{j<2^{k+1}} aʲ q bʲ, and what is left of the series is
        // a_{k+1} x∞ b_{k+1} with a_{k+1} = a_k², of norm ≤ ‖a_k‖_F² ‖b_k‖_F² ‖x∞‖_F: when that
        // is below the tolerance the next step need not be computed (one step of three or five
        // products less). The bound is rigorous whatever the right-hand side excites, and
        // ‖a_k‖_F < 1 implies ρ(a) < 1. (A prediction from the decay of the increments, tried
        // first, stopped early on a weakly excited slow or unstable mode: review of session 8.)
        let tail_negligible = na * na * nb * nb <= 1e-17;
        if small || tail_negligible || na == 0.0 || nb == 0.0 {
            let accurate = errs.iter().zip(&nxs).all(|(&e, &nx)| {
                lim.max_error == f64::INFINITY || f64::EPSILON * e <= lim.max_error * nx
            });
            return Ok(accurate.then_some((xs, ys)));
        }
        if !(na <= lim.max_norm && nb <= lim.max_norm) {
            return Ok(None);
        }
        matmul(
            sq.as_mut(),
            Accum::Replace,
            ak.as_ref(),
            ak.as_ref(),
            1.0,
            Par::Seq,
        );
        core::mem::swap(&mut ak, &mut sq);
        if let Some(bk) = bk.as_mut() {
            matmul(
                sqb.as_mut(),
                Accum::Replace,
                bk.as_ref(),
                bk.as_ref(),
                1.0,
                Par::Seq,
            );
            core::mem::swap(bk, &mut sqb);
        }
        na = ak.fro();
        nb = bk.as_ref().map_or(na, |bk| bk.fro());
    }
    Ok(None)
}

/// The continuous equations `a x + x b = q` (`b = aᵀ` for Lyapunov) mapped by the Cayley
/// transform to Stein equations and solved by Smith doubling: with `M_a = (a − pI)⁻¹`,
/// `c_a = (a − pI)⁻¹(a + pI) = I + 2p M_a` (and the same for `b`),
///
/// ```text
/// (a + pI) x (b + pI) − (a − pI) x (b − pI) = 2p (a x + x b)
///   ⇒   c_a x c_b − x + q_d = 0,   q_d = −2p M_a q M_b,
/// ```
///
/// and `λ ↦ (λ + p)/(λ − p)` maps the open left half-plane into the unit disk for `p > 0` (the
/// right one for `p < 0`), so `x = Σ_j c_aʲ q_d c_bʲ` converges when both spectra lie in the half-
/// plane the sign of `p` was chosen for. Each doubling step costs three products (four for
/// Sylvester) where a sign-function step costs an inverse and two products: at n = 72 the
/// benchmark equation takes 7–8 doubling steps against the sign iteration's 7 Newton steps, in
/// about a third of the time (`docs/solvers.md`).
///
/// `|p|` is the geometric mean of the eigenvalue moduli, `|det a|^{1/n}` from an LU's diagonal
/// (`sqrt(λ_min λ_max)` for a spectrum spread evenly on a log scale, the classical single ADI
/// shift); the half-plane is guessed from the trace. Singular values (a norm and a smallest-
/// singular-value estimate) were measured as an alternative: one step fewer on the benchmark's
/// normal-looking matrices, but on non-normal ones `σ_min ≪ |λ|_min` gave `p ≈ 10⁻⁶` and a
/// nearly singular `a − pI`.
///
/// The transform declines (`None`), and the callers fall back to the sign function, when the
/// trace is zero, `a − pI` is numerically singular, the doubling has not converged after
/// [`CAYLEY_MAX_STEPS`] squarings, or the sum's rounding-error bound exceeds
/// [`CAYLEY_MAX_ERROR`] of the solution: a very non-normal `a` gives a `c` whose powers
/// are far larger than the sum they add up to, and the doubling would lose the digits the
/// sign function keeps.
struct Cayley {
    p: f64,
    ma: Mat<f64>,
    ca: Mat<f64>,
    /// `(M_b, c_b)` for Sylvester; `None` when `b = aᵀ`.
    b: Option<(Mat<f64>, Mat<f64>)>,
    lim: SmithLimits,
}

/// Squarings after which [`Cayley`] gives up (a decay time of 2³² steps: `ρ(c) > 1 − 10⁻⁸`).
const CAYLEY_MAX_STEPS: usize = 32;

/// The relative rounding-error bound of the doubling's sum above which [`Cayley`] gives up (a
/// bound, not an estimate: on the benchmark's 600-state equations, replayed in NumPy, it is
/// 1.4·10⁻¹⁴ for Lyapunov and 4.8·10⁻¹⁴ for Sylvester, where the backward errors are 2·10⁻¹⁷ and
/// 3·10⁻¹⁷).
const CAYLEY_MAX_ERROR: f64 = 1e-11;

impl Cayley {
    /// The transform for `a x + x b = q` (`b = None`: `b = aᵀ`); `left_only` accepts only
    /// spectra in the open left half-plane (closed-loop Gramians).
    fn new(a: MatRef<'_, f64>, b: Option<MatRef<'_, f64>>, left_only: bool) -> Option<Self> {
        let trace = |m: MatRef<'_, f64>| (0..m.nrows()).map(|i| m[(i, i)]).sum::<f64>();
        let tr = trace(a) + b.map_or(0.0, trace);
        if !tr.is_finite() || tr == 0.0 || (left_only && tr > 0.0) {
            return None;
        }
        // the geometric mean of |λ| over both spectra
        let mut log_sum = 0.0;
        let mut count = 0usize;
        for m in core::iter::once(a).chain(b) {
            let lu = m.partial_piv_lu();
            let u = lu.U();
            for i in 0..m.nrows() {
                let d = u[(i, i)].abs();
                if !(d > 0.0 && d.is_finite()) {
                    return None;
                }
                log_sum += crate::math::ln(d);
            }
            count += m.nrows();
        }
        let mag = crate::math::exp(log_sum / count as f64);
        let p = if tr < 0.0 { mag } else { -mag };
        if !(p.is_finite() && p != 0.0) {
            return None;
        }
        let transform = |m: MatRef<'_, f64>| -> Option<(Mat<f64>, Mat<f64>)> {
            let n = m.nrows();
            let shifted = Mat::from_fn(n, n, |i, j| m[(i, j)] - if i == j { p } else { 0.0 });
            let (mi, _) = inverse_norms(shifted.as_ref(), shifted.fro(), "a − pI").ok()?;
            let c = Mat::from_fn(n, n, |i, j| {
                2.0 * p * mi[(i, j)] + if i == j { 1.0 } else { 0.0 }
            });
            Some((mi, c))
        };
        let (ma, ca) = transform(a)?;
        let b = match b {
            Some(b) => Some(transform(b)?),
            None => None,
        };
        Some(Self {
            p,
            ma,
            ca,
            b,
            lim: SmithLimits {
                max_steps: CAYLEY_MAX_STEPS,
                max_norm: 1e100,
                max_error: CAYLEY_MAX_ERROR,
                symmetric: false,
            },
        })
    }

    /// Solves `a x + x b = q_i` for every `q_i` and (only for `b = aᵀ`) `aᵀ y + y a = p_i`;
    /// `None` when the doubling gives up (see [`Cayley`]).
    fn solve(&self, qs: &[MatRef<'_, f64>], ps: &[MatRef<'_, f64>]) -> Result<Option<SmithOut>> {
        let s = -2.0 * self.p;
        let (mb, cb) = match &self.b {
            Some((mb, cb)) => (mb.as_ref(), Some(cb.as_ref())),
            None => (self.ma.transpose(), None),
        };
        // Lyapunov with symmetric right-hand sides: symmetric Stein equations, whose doubling
        // forms each increment as its lower triangle
        let symmetric = self.b.is_none() && qs.iter().chain(ps).all(|q| is_symmetric(*q));
        let fix = |m: Mat<f64>| if symmetric { sym(&m) } else { m };
        let qd: Vec<Mat<f64>> = qs.iter().map(|q| fix((&self.ma * q * mb) * s)).collect();
        let pd: Vec<Mat<f64>> = ps
            .iter()
            .map(|p| fix((self.ma.transpose() * p * &self.ma) * s))
            .collect();
        let qr: Vec<MatRef<'_, f64>> = qd.iter().map(|m| m.as_ref()).collect();
        let pr: Vec<MatRef<'_, f64>> = pd.iter().map(|m| m.as_ref()).collect();
        let lim = SmithLimits {
            symmetric,
            ..self.lim
        };
        smith(self.ca.as_ref(), cb, &qr, &pr, lim)
    }

    /// One equation, for [`refined`]: a `Singular` error when the doubling gives up.
    fn solve_one(&self, q: MatRef<'_, f64>) -> Result<Mat<f64>> {
        match self.solve(&[q], &[])? {
            Some((mut xs, _)) => Ok(xs.remove(0)),
            None => Err(Error::Singular {
                what: "Cayley transform: the doubling did not converge".into(),
            }),
        }
    }
}

/// `a x aᵀ − x + q = 0` for `ρ(a) ≥ 1` through the bilinear transform `c = (a − I)(a + I)⁻¹`:
/// `c x + x cᵀ = −2 (a+I)⁻¹ q (a+I)⁻ᵀ`, by the sign function (all `|λ| > 1` makes `c`
/// anti-stable), refined on the original equation.
fn cayley_lyapunov(
    a: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    residual: impl Fn(&Mat<f64>) -> (Mat<f64>, f64),
) -> Result<Mat<f64>> {
    let i = ident(a.nrows());
    let api = inverse(
        (a.to_owned() + &i).as_ref(),
        "a + I (a has an eigenvalue at −1)",
    )?;
    let c = (a.to_owned() - &i) * &api;
    refined(
        |q| {
            let rhs = (&api * q * api.transpose()) * -2.0;
            let mut out = sign_sylvester_multi(
                c.as_ref(),
                c.transpose(),
                true,
                &[rhs.as_ref()],
                "solve_discrete_lyapunov",
            )?;
            Ok(out.remove(0))
        },
        residual,
        q,
        "a x aᵀ − x + q = 0 is nearly singular (eigenvalue products of a near 1)",
    )
}

/// Solve `a x aᵀ − x + q = 0` (SciPy's `solve_discrete_lyapunov`).
pub fn solve_discrete_lyapunov(a: MatRef<'_, f64>, q: MatRef<'_, f64>) -> Result<Mat<f64>> {
    let n = check_square("a", a)?;
    check_shape("q", q, n, n)?;
    if n == 0 {
        return Ok(Mat::zeros(0, 0));
    }
    let symmetric = is_symmetric(q);
    // a symmetric q: symmetric iterates, each increment as its lower triangle
    let (qs, lim) = if symmetric {
        (sym(&q.to_owned()), SMITH_SYMMETRIC)
    } else {
        (q.to_owned(), SMITH_PLAIN)
    };
    if let Some((mut xs, _)) = smith(a, None, &[qs.as_ref()], &[], lim)? {
        let mut x = xs.remove(0);
        // one step of iterative refinement when the backward error is above a few ulps
        let res = &a.to_owned() * &x * a.transpose() - &x + q;
        let scale = a.fro() * a.fro() * x.fro() + q.fro();
        if res.fro() > 1e-14 * scale {
            if let Some((mut ds, _)) = smith(a, None, &[res.as_ref()], &[], SMITH_PLAIN)? {
                x += ds.remove(0);
            }
        }
        return Ok(if symmetric { sym(&x) } else { x });
    }
    let na = a.fro();
    let residual = |x: &Mat<f64>| {
        let res = a * x * a.transpose() - x + q;
        (res, na * na * x.fro() + q.fro())
    };
    let x = match cayley_lyapunov(a, q, residual) {
        Ok(x) => x,
        // eigenvalues on both sides of the unit circle (or near −1): Bartels–Stewart
        Err(_) => {
            let bs = crate::schur::LyapunovSchur::new(a, true)?;
            refined(
                |r| bs.solve(r),
                residual,
                q,
                "a x aᵀ − x + q = 0 is nearly singular (two eigenvalues of a have product near 1)",
            )?
        }
    };
    Ok(if symmetric { sym(&x) } else { x })
}

/// Both Gramians of a continuous closed loop in one sign iteration:
/// `aclᵀ P + P acl + qp = 0` and `acl L + L aclᵀ + ql = 0`. Errors unless `acl` is Hurwitz.
pub fn gramians_continuous(
    acl: MatRef<'_, f64>,
    qp: MatRef<'_, f64>,
    ql: MatRef<'_, f64>,
) -> Result<(Mat<f64>, Mat<f64>)> {
    // L: acl L + L aclᵀ = −ql.  P: aclᵀ P + P acl = −qp.
    // First the Cayley transform and doubling (three products per step), sharing the squarings.
    if let Some(cay) = Cayley::new(acl, None, true) {
        let (mql, mqp) = (-ql.to_owned(), -qp.to_owned());
        if let Some((mut ls, mut ps)) = cay.solve(&[mql.as_ref()], &[mqp.as_ref()])? {
            return Ok((sym(&ps.remove(0)), sym(&ls.remove(0))));
        }
    }
    // The sign iteration on acl: C_{k+1} = ½(c C + c⁻¹ A⁻¹ C A⁻ᵀ) solves acl X + X aclᵀ = rhs
    // (C₀ = −rhs); for P, aclᵀ X + X acl = rhs, the same iteration with A⁻ᵀ C A⁻¹ — one inverse
    // per step serves both (in place, as in `sign_core`).
    let mut ak = acl.to_owned();
    let mut cl = ql.to_owned();
    let mut cp = qp.to_owned();
    let n = acl.nrows();
    let (mut t, mut y) = (Mat::<f64>::zeros(n, n), Mat::<f64>::zeros(n, n));
    let mut sched = SignSchedule::new();
    let mut na = ak.fro();
    for it in 0..MAX_ITER {
        let (ai, nai) = inverse_norms(
            ak.as_ref(),
            na,
            "closed loop (not stable: eigenvalue on or near the imaginary axis)",
        )?;
        let c = sched.factor(nai, na);
        let (_, chl) = congruence_step(&mut cl, ai.as_ref(), ai.transpose(), c, (&mut t, &mut y));
        let (_, chp) = congruence_step(&mut cp, ai.transpose(), ai.as_ref(), c, (&mut t, &mut y));
        let sums = average_in_place(&mut ak, ai.as_ref(), c);
        let ch;
        (na, ch) = carried_norm(&ak, sums);
        if sched.quadratic_stop(ch, chl.max(chp), na * nai)
            || sched.advance(ch, it, "gramians_continuous")?
        {
            break;
        }
    }
    if sign_limit(&ak) != Some(Half::Left) {
        return Err(Error::NotStabilizing {
            arg: "F".into(),
            margin: spectral_abscissa(acl).unwrap_or(f64::NAN),
        });
    }
    Ok((sym(&(cp * 0.5)), sym(&(cl * 0.5))))
}

/// Both Gramians of a discrete closed loop with one squaring per doubling step:
/// `aclᵀ P acl − P + qp = 0` and `acl L aclᵀ − L + ql = 0`. Errors unless `ρ(acl) < 1`.
pub fn gramians_discrete(
    acl: MatRef<'_, f64>,
    qp: MatRef<'_, f64>,
    ql: MatRef<'_, f64>,
) -> Result<(Mat<f64>, Mat<f64>)> {
    // symmetric right-hand sides (their symmetric parts), so the iterates are symmetric throughout
    let (qp, ql) = (sym(&qp.to_owned()), sym(&ql.to_owned()));
    match smith(acl, None, &[ql.as_ref()], &[qp.as_ref()], SMITH_SYMMETRIC)? {
        Some((mut ls, mut ps)) => Ok((ps.remove(0), ls.remove(0))),
        None => Err(Error::NotStabilizing {
            arg: "F".into(),
            margin: spectral_radius(acl).unwrap_or(f64::NAN),
        }),
    }
}

/// `acl L aclᵀ − L + q = 0` for a closed loop that must be Schur stable (`NotStabilizing` otherwise).
pub fn solve_discrete_lyapunov_stable(
    acl: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
) -> Result<Mat<f64>> {
    let q = sym(&q.to_owned());
    match smith(acl, None, &[q.as_ref()], &[], SMITH_SYMMETRIC)? {
        Some((mut xs, _)) => Ok(xs.remove(0)),
        None => Err(Error::NotStabilizing {
            arg: "F".into(),
            margin: f64::NAN,
        }),
    }
}

/// `acl L + L aclᵀ + q = 0` for a closed loop that must be Hurwitz (`NotStabilizing` otherwise).
pub fn solve_continuous_lyapunov_stable(
    acl: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
) -> Result<Mat<f64>> {
    let mq = -q.to_owned();
    if let Some(cay) = Cayley::new(acl, None, true) {
        if let Some((mut xs, _)) = cay.solve(&[mq.as_ref()], &[])? {
            return Ok(sym(&xs.remove(0)));
        }
    }
    match sign_core(acl, acl.transpose(), true, &[mq.as_ref()], "lyapunov") {
        // only the open left half-plane (a Hurwitz closed loop) is accepted here
        Ok((mut xs, Some(Half::Left))) => Ok(sym(&xs.remove(0))),
        Ok(_) | Err(Error::Singular { .. }) => Err(Error::NotStabilizing {
            arg: "F".into(),
            margin: f64::NAN,
        }),
        Err(e) => Err(e),
    }
}

/// Spectral radius max |λ(a)|.
pub fn spectral_radius(a: MatRef<'_, f64>) -> Result<f64> {
    if check_finite_mat("a", a).is_err() {
        return Ok(f64::NAN);
    }
    let ev = a.eigenvalues().map_err(|_| Error::NoConvergence {
        method: "eigenvalues".into(),
        iterations: 0,
        residual: f64::NAN,
    })?;
    Ok(ev
        .iter()
        .map(|z| crate::math::sqrt(z.re * z.re + z.im * z.im))
        .fold(0.0, f64::max))
}

/// Spectral abscissa max Re λ(a).
pub fn spectral_abscissa(a: MatRef<'_, f64>) -> Result<f64> {
    if check_finite_mat("a", a).is_err() {
        return Ok(f64::NAN);
    }
    let ev = a.eigenvalues().map_err(|_| Error::NoConvergence {
        method: "eigenvalues".into(),
        iterations: 0,
        residual: f64::NAN,
    })?;
    Ok(ev.iter().map(|z| z.re).fold(f64::NEG_INFINITY, f64::max))
}

/// Shapes and finiteness of LQR data `A` (n×n), `B` (n×m), `Q` (n×n), `R` (m×m); returns `(n, m)`.
pub(crate) fn check_lqr_shapes(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    r: MatRef<'_, f64>,
) -> Result<(usize, usize)> {
    let n = check_square("A", a)?;
    if b.nrows() != n {
        return Err(shape_err(
            "B",
            alloc::format!("({n}, m)"),
            alloc::format!("({}, {})", b.nrows(), b.ncols()),
        ));
    }
    check_finite_mat("B", b)?;
    let m = b.ncols();
    check_shape("Q", q, n, n)?;
    check_shape("R", r, m, m)?;
    Ok((n, m))
}

fn check_lqr_data(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    r: MatRef<'_, f64>,
) -> Result<(usize, usize)> {
    let (n, m) = check_lqr_shapes(a, b, q, r)?;
    if !is_symmetric(q) {
        return Err(Error::NotSymmetric {
            arg: "Q".into(),
            index: 0,
        });
    }
    if !is_symmetric(r) {
        return Err(Error::NotSymmetric {
            arg: "R".into(),
            index: 0,
        });
    }
    if r.llt(faer::Side::Lower).is_err() {
        return Err(Error::NotPositiveDefinite {
            arg: "R".into(),
            index: 0,
        });
    }
    let ev = q
        .self_adjoint_eigenvalues(faer::Side::Lower)
        .map_err(|_| invalid("Q", "eigenvalues did not converge"))?;
    let scale = ev.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    if ev
        .iter()
        .any(|v| *v < -1e-10 * scale.max(f64::MIN_POSITIVE))
    {
        return Err(invalid("Q", "must be symmetric positive semidefinite"));
    }
    Ok((n, m))
}

/// The DARE gain of `P`: `K = (R + BᵀPB)⁻¹ BᵀPA`.
fn dare_gain(a: MatRef<'_, f64>, b: MatRef<'_, f64>, r: MatRef<'_, f64>, p: &Mat<f64>) -> Mat<f64> {
    let btp = b.transpose() * p;
    (r.to_owned() + &btp * b).partial_piv_lu().solve(&btp * a)
}

/// The DARE residual `Res(P) = AᵀPA − P − AᵀPB K + Q` at P with its gain K, and its Frobenius
/// norm relative to the terms (`‖A‖²‖P‖ + ‖P‖ + ‖AᵀPBK‖ + ‖Q‖`).
fn dare_residual(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    p: &Mat<f64>,
    k: &Mat<f64>,
) -> (Mat<f64>, f64) {
    let pa = p * a;
    // AᵀPB = (PA)ᵀB for symmetric P
    let corr = pa.transpose() * b * k;
    let res = sym(&(a.transpose() * &pa - p - &corr + q));
    let an = a.fro();
    let scale = an * an * p.fro() + p.fro() + corr.fro() + q.fro();
    let rel = res.fro() / scale.max(f64::MIN_POSITIVE);
    (res, rel)
}

/// Discrete-time LQR: `(K, P)` with `u = −K x`, by the structure-preserving doubling algorithm.
pub fn dlqr(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    r: MatRef<'_, f64>,
) -> Result<(Mat<f64>, Mat<f64>)> {
    let (n, _m) = check_lqr_data(a, b, q, r)?;
    let rinv = inverse(r, "R")?;
    let mut ak = a.to_owned();
    let mut gk = sym(&(b * &rinv * b.transpose()));
    let mut hk = q.to_owned();
    let i = ident(n);
    let mut conv = false;
    let mut last = f64::INFINITY;
    for _ in 0..MAX_ITER {
        let w = &i + &gk * &hk;
        let lu = w.partial_piv_lu();
        let y1 = lu.solve(&ak); // W⁻¹ A
        let y2 = lu.solve(&gk); // W⁻¹ G
        let an = &ak * &y1;
        let gn = sym(&(&gk + &ak * &y2 * ak.transpose()));
        let hn = sym(&(&hk + ak.transpose() * &hk * &y1));
        last = rel_change(&hn, &hk);
        let finite = hn.fro().is_finite() && gn.fro().is_finite();
        ak = an;
        gk = gn;
        hk = hn;
        if !finite {
            break;
        }
        if last <= 1e-15 || ak.fro() <= 1e-30 {
            conv = true;
            break;
        }
    }
    if !conv {
        return Err(Error::NoConvergence {
            method: "dlqr (doubling): (A, B) not stabilizable or (A, Q) not detectable?".into(),
            iterations: MAX_ITER,
            residual: last,
        });
    }
    // Newton (Hewer) polishing in defect-correction form: with K the gain of P and
    // A_cl = A − BK, the correction E solves A_clᵀ E A_cl − E + Res(P) = 0, the DARE's
    // linearization at P. Keep the iterate with the smallest residual: near the rounding floor
    // Newton's iterates wander, and on ill-conditioned problems (‖P‖ ~ 10¹¹) Hewer's form,
    // P⁺ = dlyap(A_clᵀ, Q + KᵀRK), jumped between residuals 10⁻¹⁰ and 10⁻⁶ (a hypothesis draw;
    // `tests/test_solvers.py`), where the small correction E is computed accurately.
    let mut p = hk;
    let mut k = dare_gain(a, b, r, &p);
    let (mut res, mut rn) = dare_residual(a, b, q, &p, &k);
    let mut best = (p.clone(), rn);
    for _ in 0..8 {
        // (no absolute threshold: the Frobenius-norm scale is loose, ~n‖A‖₂² for ‖A‖_F², and
        // a residual 1e-15 relative to it was 5e-15–5e-14 relative to 2-norms at n = 72–300;
        // Newton runs until it stops halving the residual)
        if rn.is_nan() || rn == 0.0 {
            break;
        }
        let acl = a.to_owned() - b * &k;
        let Some((mut es, _)) = smith(acl.transpose(), None, &[res.as_ref()], &[], SMITH_PLAIN)?
        else {
            break;
        };
        let pn = sym(&(&p + es.remove(0)));
        let kn = dare_gain(a, b, r, &pn);
        let (resn, rnn) = dare_residual(a, b, q, &pn, &kn);
        if !rnn.is_finite() {
            break;
        }
        // quadratic convergence halves the residual at least, until rounding stops it
        let stalled = rnn > 0.5 * best.1;
        if rnn < best.1 {
            best = (pn.clone(), rnn);
        }
        (p, k, res, rn) = (pn, kn, resn, rnn);
        if stalled {
            break;
        }
    }
    let p = best.0;
    let k = dare_gain(a, b, r, &p);
    let rho = spectral_radius((a.to_owned() - b * &k).as_ref())?;
    if rho.is_nan() || rho >= 1.0 {
        return Err(Error::NotStabilizing {
            arg: "dlqr solution (is (A, B) stabilizable and (A, Q) detectable?)".into(),
            margin: rho,
        });
    }
    Ok((k, p))
}

/// Continuous-time LQR: `(K, P)` with `u = −K x`, by the Hamiltonian sign function and
/// Newton–Kleinman refinement.
pub fn lqr(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    r: MatRef<'_, f64>,
) -> Result<(Mat<f64>, Mat<f64>)> {
    let (n, _m) = check_lqr_data(a, b, q, r)?;
    let rinv = inverse(r, "R")?;
    let g = sym(&(b * &rinv * b.transpose()));
    // Hamiltonian H = [[A, −G], [−Q, −Aᵀ]]
    let mut h = Mat::<f64>::zeros(2 * n, 2 * n);
    for j in 0..n {
        for i in 0..n {
            h[(i, j)] = a[(i, j)];
            h[(i, n + j)] = -g[(i, j)];
            h[(n + i, j)] = -q[(i, j)];
            h[(n + i, n + j)] = -a[(j, i)];
        }
    }
    let mut sched = SignSchedule::new();
    for it in 0..MAX_ITER {
        let hi = inverse(
            h.as_ref(),
            "Hamiltonian (eigenvalues on the imaginary axis: (A, B) not stabilizable or (A, Q) not detectable)",
        )?;
        let nhi = hi.fro();
        let c = sched.factor(nhi, h.fro());
        let hn = (&h * c + &hi * (1.0 / c)) * 0.5;
        let ch = rel_change(&hn, &h);
        h = hn;
        if sched.quadratic_stop(ch, 0.0, h.fro() * nhi)
            || sched.advance(ch, it, "lqr (Hamiltonian sign function)")?
        {
            break;
        }
    }
    // [W12; W22 + I] X = −[W11 + I; W21]
    let mut lhs = Mat::<f64>::zeros(2 * n, n);
    let mut rhs = Mat::<f64>::zeros(2 * n, n);
    for j in 0..n {
        for i in 0..n {
            lhs[(i, j)] = h[(i, n + j)];
            lhs[(n + i, j)] = h[(n + i, n + j)] + if i == j { 1.0 } else { 0.0 };
            rhs[(i, j)] = -(h[(i, j)] + if i == j { 1.0 } else { 0.0 });
            rhs[(n + i, j)] = -h[(n + i, j)];
        }
    }
    let mut p = sym(&lhs.qr().solve_lstsq(&rhs));
    // Newton–Kleinman polishing: (A − G P)ᵀ P⁺ + P⁺ (A − G P) + Q + P G P = 0; keep the iterate
    // with the smallest CARE residual (Newton stagnates at rounding level)
    let care_res = |p: &Mat<f64>| (a.transpose() * p + p * a - p * &g * p + q).fro();
    let mut best = care_res(&p);
    let mut worse = 0;
    for _ in 0..20 {
        // Newton step in defect-correction form: (A − GP)ᵀ Δ + Δ (A − GP) = −Res(P)
        let acl = a.to_owned() - &g * &p;
        let res = a.transpose() * &p + &p * a - &p * &g * &p + q;
        let mres = -res;
        let by_cayley =
            Cayley::new(acl.transpose(), None, false).map(|cay| cay.solve(&[mres.as_ref()], &[]));
        let delta = match by_cayley {
            Some(Ok(Some((mut ds, _)))) => ds.remove(0),
            _ => match sign_sylvester_multi(
                acl.transpose(),
                acl.as_ref(),
                true,
                &[mres.as_ref()],
                "lqr",
            ) {
                Ok(mut ds) => ds.remove(0),
                Err(_) => break,
            },
        };
        let pn = sym(&(&p + delta));
        let r = care_res(&pn);
        if r < best {
            best = r;
            p = pn;
            worse = 0;
        } else {
            worse += 1;
            if worse >= 2 {
                break;
            }
        }
        if best <= 1e-15 * p.fro() {
            break;
        }
    }
    if !p.fro().is_finite() {
        return Err(Error::NotStabilizing {
            arg: "lqr: no stabilizing solution ((A, B) not stabilizable or (A, Q) not detectable)"
                .into(),
            margin: f64::NAN,
        });
    }
    let k = &rinv * b.transpose() * &p;
    let abscissa = spectral_abscissa((a.to_owned() - b * &k).as_ref())?;
    if abscissa.is_nan() || abscissa >= 0.0 {
        return Err(Error::NotStabilizing {
            arg: "lqr solution (is (A, B) stabilizable and (A, Q) detectable?)".into(),
            margin: abscissa,
        });
    }
    Ok((k, p))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn test_matrix(n: usize, seed: u64, shift: f64) -> Mat<f64> {
        let mut s = seed;
        Mat::from_fn(n, n, |i, j| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let v = ((s >> 11) as f64) / ((1u64 << 53) as f64) - 0.5;
            v + if i == j { shift } else { 0.0 }
        })
    }

    #[test]
    fn gauss_jordan_inverse_matches_lu_and_pivots() {
        for &n in &[0usize, 1, 2, 3, 7, 16, 33, 72] {
            let a = test_matrix(n, 11 + n as u64, 0.0);
            let gj = gauss_jordan_inverse(a.as_ref()).unwrap();
            let id = Mat::<f64>::identity(n, n);
            if n > 0 {
                let lu = a.partial_piv_lu().inverse();
                let rel = (&gj - &lu).fro() / lu.fro();
                assert!(rel <= 1e-10, "n={n}: GJ vs LU inverse {rel:.1e}");
                for (name, r) in [("a·x", &a * &gj - &id), ("x·a", &gj * &a - &id)] {
                    let res = r.fro() / (a.fro() * gj.fro());
                    assert!(res <= 1e-14, "n={n}: {name} − I relative {res:.1e}");
                }
            }
        }
        // zero diagonal: needs the row exchanges (a permutation matrix and its transpose)
        let p = Mat::<f64>::from_fn(4, 4, |i, j| if j == (i + 1) % 4 { 2.0 } else { 0.0 });
        let pi = gauss_jordan_inverse(p.as_ref()).unwrap();
        assert!((&pi - p.transpose() * 0.25).norm_max() == 0.0);
        // exactly singular (two equal rows), and NaN: refused, not inverted
        let mut s = test_matrix(5, 3, 0.0);
        for j in 0..5 {
            s[(4, j)] = s[(1, j)];
        }
        let z = Mat::<f64>::zeros(3, 3);
        assert!(gauss_jordan_inverse(z.as_ref()).is_none());
        let mut nan = test_matrix(3, 4, 0.0);
        nan[(0, 0)] = f64::NAN;
        assert!(gauss_jordan_inverse(nan.as_ref()).is_none());
        // the nearly singular two-equal-rows matrix is refused by `inverse`'s norm test
        assert!(matches!(
            inverse(s.as_ref(), "s"),
            Err(Error::Singular { .. })
        ));
    }

    /// The Gramians from the lower-triangle increments equal the full-product doubling, are
    /// exactly symmetric and solve their equations, at ordinary scales and where the sums of
    /// squares of the norms under- or overflow (the fallback to the overflow-safe norms).
    #[test]
    fn symmetric_gramians_equal_the_full_products() {
        for &(n, scale) in &[
            (1usize, 1.0),
            (2, 1.0),
            (5, 1.0),
            (17, 1.0),
            (40, 1.0),
            (72, 1.0),
            (9, 1e-200),
            (9, 1e160),
        ] {
            // a non-normal stable closed loop: random, scaled to spectral norm bound 0.9
            let a0 = test_matrix(n, 5 + n as u64, 0.0);
            let a = &a0 * (0.9 / a0.fro().max(1e-300));
            let g = test_matrix(n, 77 + n as u64, 0.0);
            let qp = (&g * g.transpose() + Mat::<f64>::identity(n, n)) * scale;
            let h = test_matrix(n, 91 + n as u64, 0.0);
            let ql = (&h * h.transpose()) * scale;
            let (p, l) = gramians_discrete(a.as_ref(), qp.as_ref(), ql.as_ref()).unwrap();
            let (ls, ps) = smith(
                a.as_ref(),
                None,
                &[ql.as_ref()],
                &[qp.as_ref()],
                SMITH_PLAIN,
            )
            .unwrap()
            .unwrap();
            for (name, x, full, q, left) in
                [("P", &p, &ps[0], &qp, false), ("L", &l, &ls[0], &ql, true)]
            {
                let diff = (x - sym(full)).fro();
                assert!(
                    diff <= 1e-13 * x.fro(),
                    "n={n} scale={scale:e} {name}: {diff:e}"
                );
                assert!(
                    (x - x.transpose()).fro() == 0.0,
                    "n={n} {name} not symmetric"
                );
                let res = if left {
                    &a * x * a.transpose() - x + q
                } else {
                    a.transpose() * x * &a - x + q
                };
                assert!(
                    res.fro() <= 1e-14 * (x.fro() + q.fro()),
                    "n={n} scale={scale:e} {name}: residual {:e}",
                    res.fro()
                );
            }
        }
    }

    #[test]
    fn smith_does_not_stop_early_on_a_weakly_excited_slow_or_unstable_mode() {
        // a = diag(0.5, λ), q = diag(1, ε): the fast mode's increments vanish long before the
        // slow one's, which the right-hand side barely excites (review of session 8)
        let diag = |x: f64, y: f64| {
            Mat::from_fn(2, 2, |i, j| {
                if i != j {
                    0.0
                } else if i == 0 {
                    x
                } else {
                    y
                }
            })
        };
        let (lam, eps) = (0.999, 1e-10);
        let (a, q) = (diag(0.5, lam), diag(1.0, eps));
        let exact = [1.0 / (1.0 - 0.25), eps / (1.0 - lam * lam)];
        let x = solve_discrete_lyapunov_stable(a.as_ref(), q.as_ref()).unwrap();
        let (p, l) = gramians_discrete(a.as_ref(), q.as_ref(), q.as_ref()).unwrap();
        for (name, m) in [("stable", &x), ("P", &p), ("L", &l)] {
            for (i, e) in exact.iter().enumerate() {
                let rel = (m[(i, i)] - e).abs() / e;
                assert!(rel <= 1e-12, "{name}: x[{i}{i}] relative error {rel:.1e}");
            }
        }
        // an unstable mode: the stable-loop solvers must refuse, the general one must solve
        let (a, q) = (diag(0.5, 1.1), diag(1.0, 5e-13));
        assert!(matches!(
            solve_discrete_lyapunov_stable(a.as_ref(), q.as_ref()),
            Err(Error::NotStabilizing { .. })
        ));
        assert!(gramians_discrete(a.as_ref(), q.as_ref(), q.as_ref()).is_err());
        let x = solve_discrete_lyapunov(a.as_ref(), q.as_ref()).unwrap();
        let res = (&a * &x * a.transpose() - &x + &q).fro();
        assert!(
            res <= 1e-14 * (a.fro().powi(2) * x.fro() + q.fro()),
            "res {res:.1e}"
        );
    }

    #[test]
    fn continuous_lyapunov_residual() {
        for &n in &[1usize, 3, 10, 40] {
            let a = test_matrix(n, 1 + n as u64, -(n as f64).sqrt());
            let q = test_matrix(n, 99, 0.0);
            let x = solve_continuous_lyapunov(a.as_ref(), q.as_ref()).unwrap();
            let res = (&a * &x + &x * a.transpose() - &q).fro();
            assert!(
                res <= 1e-12 * (2.0 * a.fro() * x.fro() + q.fro()),
                "n={n} res={res}"
            );
        }
    }

    /// Backward error of `a x + x b = q`.
    fn sylvester_berr(a: &Mat<f64>, b: &Mat<f64>, q: &Mat<f64>, x: &Mat<f64>) -> f64 {
        (a * x + x * b - q).fro() / ((a.fro() + b.fro()) * x.fro() + q.fro())
    }

    #[test]
    fn cayley_doubling_solves_stable_and_antistable_lyapunov_and_sylvester() {
        let n = 24;
        for sign in [1.0, -1.0] {
            // stable (sign 1) and anti-stable (sign −1): the shift's sign follows the trace
            let a = test_matrix(n, 3, -(n as f64).sqrt()) * sign;
            let b = test_matrix(n + 5, 8, -(n as f64).sqrt()) * sign;
            let q = test_matrix(n, 21, 0.0);
            let qs = test_matrix(n, 22, 0.0);
            let qs = &qs * qs.transpose();
            let cay = Cayley::new(a.as_ref(), None, false).unwrap();
            assert_eq!(cay.p > 0.0, sign > 0.0);
            let x = cay.solve_one(q.as_ref()).unwrap();
            let at = a.transpose().to_owned();
            assert!(
                sylvester_berr(&a, &at, &q, &x) <= 1e-15,
                "Lyapunov, sign {sign}"
            );
            let q2 = test_matrix(n, 23, 0.0);
            let qb = Mat::from_fn(n, n + 5, |i, j| q2[(i, j % n)]);
            let cay = Cayley::new(a.as_ref(), Some(b.as_ref()), false).unwrap();
            let x = cay.solve_one(qb.as_ref()).unwrap();
            assert!(
                sylvester_berr(&a, &b, &qb, &x) <= 1e-15,
                "Sylvester, sign {sign}"
            );
            // only the left half-plane is accepted for closed loops
            assert_eq!(Cayley::new(a.as_ref(), None, true).is_some(), sign > 0.0);
            // the transposed equations share the squarings: aᵀ y + y a = qs
            let cay = Cayley::new(a.as_ref(), None, false).unwrap();
            let (_, mut ys) = cay.solve(&[q.as_ref()], &[qs.as_ref()]).unwrap().unwrap();
            let y = ys.remove(0);
            assert!(
                sylvester_berr(&at, &a, &qs, &y) <= 1e-15,
                "transposed, sign {sign}"
            );
        }
        // the closed-loop Gramians by the transform equal the two Lyapunov solves
        let acl = test_matrix(n, 5, -(n as f64).sqrt());
        let g = test_matrix(n, 6, 0.0);
        let (qp, ql) = (&g * g.transpose(), g.transpose() * &g);
        let (p, l) = gramians_continuous(acl.as_ref(), qp.as_ref(), ql.as_ref()).unwrap();
        let pe = solve_continuous_lyapunov(acl.transpose(), (-&qp).as_ref()).unwrap();
        let le = solve_continuous_lyapunov(acl.as_ref(), (-&ql).as_ref()).unwrap();
        assert!((&p - &pe).fro() <= 1e-13 * pe.fro());
        assert!((&l - &le).fro() <= 1e-13 * le.fro());
    }

    #[test]
    fn cayley_doubling_declines_on_transient_growth_and_the_sign_function_answers() {
        // a = −I + 30·(superdiagonal): every eigenvalue −1, so p = 1 and c = N(N − 2I)⁻¹ with N
        // the scaled shift: nilpotent, but its powers grow like 15ᵏ before they vanish, and the
        // doubling's terms would dwarf the sum
        let n = 12;
        let a = Mat::from_fn(n, n, |i, j| {
            if i == j {
                -1.0
            } else if j == i + 1 {
                30.0
            } else {
                0.0
            }
        });
        let q = Mat::<f64>::identity(n, n);
        let cay = Cayley::new(a.as_ref(), None, false).unwrap();
        assert!((cay.p - 1.0).abs() <= 1e-12);
        assert!(cay.solve(&[q.as_ref()], &[]).unwrap().is_none());
        let x = solve_continuous_lyapunov(a.as_ref(), q.as_ref()).unwrap();
        let at = a.transpose().to_owned();
        assert!(sylvester_berr(&a, &at, &q, &x) <= 1e-14);
    }

    #[test]
    fn discrete_lyapunov_residual_both_paths() {
        for &(n, scale) in &[(5usize, 0.3), (20, 0.9), (8, -1.0)] {
            let mut a = test_matrix(n, 7 + n as u64, 0.0);
            if scale > 0.0 {
                let rho = spectral_radius(a.as_ref()).unwrap();
                a *= scale / rho;
            } else {
                // every eigenvalue outside the unit circle: the bilinear-transform path
                a = a * 0.2 + Mat::<f64>::identity(n, n) * 2.0;
            }
            let q = test_matrix(n, 5, 0.0);
            let q = &q * q.transpose();
            let x = solve_discrete_lyapunov(a.as_ref(), q.as_ref()).unwrap();
            let res = (&a * &x * a.transpose() - &x + &q).fro();
            assert!(
                res <= 1e-11 * (a.fro().powi(2) * x.fro() + q.fro()),
                "n={n} res={res}"
            );
        }
    }

    #[test]
    fn riccati_residuals() {
        let n = 6;
        let a = test_matrix(n, 3, 0.2);
        let b = Mat::from_fn(n, 2, |i, j| if i % 2 == j { 1.0 } else { 0.1 });
        let q = Mat::<f64>::identity(n, n);
        let r = Mat::<f64>::identity(2, 2) * 0.5;
        let (k, p) = dlqr(a.as_ref(), b.as_ref(), q.as_ref(), r.as_ref()).unwrap();
        let btp = b.transpose() * &p;
        let res = a.transpose() * &p * &a - &p - a.transpose() * &p * &b * &k + &q;
        assert!(res.fro() <= 1e-10 * p.fro(), "dare {}", res.fro());
        let _ = btp;
        let (k, p) = lqr(a.as_ref(), b.as_ref(), q.as_ref(), r.as_ref()).unwrap();
        let res = a.transpose() * &p + &p * &a - &p * &b * &k + &q;
        assert!(res.fro() <= 1e-10 * p.fro(), "care {}", res.fro());
    }

    #[test]
    fn mixed_spectrum_is_solved() {
        let a = Mat::from_fn(2, 2, |i, j| {
            if i == j {
                if i == 0 { -1.0 } else { 1.0 }
            } else {
                0.0
            }
        });
        let q = Mat::<f64>::from_fn(2, 2, |i, j| 1.0 + (i + 2 * j) as f64);
        // λ = ±1: λ_0 + λ_1 = 0, the operator is singular (refused, not solved)
        assert!(matches!(
            solve_continuous_lyapunov(a.as_ref(), q.as_ref()),
            Err(Error::Singular { .. })
        ));
        // a mixed spectrum without a zero sum: λ = −1, 3
        let a = Mat::from_fn(2, 2, |i, j| [[-1.0, 2.0], [0.0, 3.0]][i][j]);
        let q = Mat::<f64>::from_fn(2, 2, |i, j| 1.0 + (i + 2 * j) as f64);
        let x = solve_continuous_lyapunov(a.as_ref(), q.as_ref()).unwrap();
        assert!((&a * &x + &x * a.transpose() - &q).norm_max() <= 1e-14);
    }
}
