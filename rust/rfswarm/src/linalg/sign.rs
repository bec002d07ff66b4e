//! The matrix sign function iteration (scaled Newton) behind the continuous Lyapunov and Sylvester solvers.

use super::*;

pub(super) fn sym(a: &Mat<f64>) -> Mat<f64> {
    let n = a.nrows();
    Mat::from_fn(n, n, |i, j| 0.5 * (a[(i, j)] + a[(j, i)]))
}

pub(super) fn ident(n: usize) -> Mat<f64> {
    Mat::identity(n, n)
}

pub(super) fn rel_change(new: &Mat<f64>, old: &Mat<f64>) -> f64 {
    (new - old).fro() / new.fro().max(f64::MIN_POSITIVE)
}

/// Scaling and stopping rule shared by the Newton iterations for the matrix sign function:
/// norm scaling until the relative change drops below 1e-2 (then unscaled, quadratic Newton), one
/// more step after it drops below 1e-11, at most [`MAX_ITER`] steps. The Lyapunov and Gramian
/// iterations, the Gramian pair and `lqr`'s Hamiltonian iteration also stop early by
/// [`SignSchedule::quadratic_stop`].
pub(super) struct SignSchedule {
    pub(super) scaling: bool,
    pub(super) done: bool,
    pub(super) prev: f64,
}

impl SignSchedule {
    pub(super) fn new() -> Self {
        Self {
            scaling: true,
            done: false,
            prev: f64::INFINITY,
        }
    }

    /// The scaling factor `sqrt(num/den)` (norms of the inverse over the iterate), or 1.
    pub(super) fn factor(&self, num: f64, den: f64) -> f64 {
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
    pub(super) fn quadratic_stop(&self, ch: f64, ch_rhs: f64, ratio: f64) -> bool {
        let eta = 20.0 * f64::EPSILON;
        !self.scaling && ch * ch * ratio <= eta && ch_rhs * ch_rhs * ratio * ratio <= eta
    }

    /// After step `it` with relative change `ch`: `Ok(true)` when the iteration should stop.
    pub(super) fn advance(&mut self, ch: f64, it: usize, method: &str) -> Result<bool> {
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
pub(super) enum Half {
    Left,
    Right,
}

pub(super) fn sign_limit(ak: &Mat<f64>) -> Option<Half> {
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
pub(super) fn sign_sylvester_multi(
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
/// locals and an AVX2 build where the CPU has it: accumulators captured by a closure compile to
/// scalar code with the sums in memory, which takes 18 % of a 72×72 Lyapunov solve (perf).
pub(super) fn average_in_place(x: &mut Mat<f64>, y: MatRef<'_, f64>, c: f64) -> (f64, f64) {
    let wide = crate::simd::has_avx2_fma();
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

pub(super) fn average_slice(x: &mut [f64], y: &[f64], c: f64, wide: bool) -> (f64, f64) {
    crate::simd::dispatch!(wide, average_slice_body(x, y, c))
}

#[inline(always)]
pub(super) fn average_slice_body(x: &mut [f64], y: &[f64], c: f64) -> (f64, f64) {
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
pub(super) fn carried_norm(x: &Mat<f64>, (d, s): (f64, f64)) -> (f64, f64) {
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
pub(super) fn congruence_step(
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
pub(super) fn sign_core(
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
        crate::budget::checkpoint()?;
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
