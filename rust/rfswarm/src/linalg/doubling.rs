//! Cayley transform and Smith doubling: the discrete Lyapunov iteration.

use super::*;

/// Solutions of [`smith`]: the `a`-equations and the transposed ones.
pub(super) type SmithOut = (Vec<Mat<f64>>, Vec<Mat<f64>>);

/// When [`smith`] gives up: after `max_steps` squarings, when a squared iterate's Frobenius
/// norm exceeds `max_norm` (or is not finite), or when the rounding-error bound of the sum,
/// `ε Σ_k ‖a_k‖_F ‖b_k‖_F ‖x_k‖_F` (the products' forward-error bound, accumulated over the
/// steps), exceeds `max_error · ‖x‖_F` for some equation.
#[derive(Clone, Copy)]
pub(super) struct SmithLimits {
    pub(super) max_steps: usize,
    pub(super) max_norm: f64,
    pub(super) max_error: f64,
    /// every right-hand side is symmetric and `b = aᵀ`: each increment `a_k x a_kᵀ` is formed
    /// as its lower triangle only (the iterates stay symmetric; see [`add_lower_mirrored`])
    pub(super) symmetric: bool,
}

/// The discrete Lyapunov solver's limits: growth to 1e100 shows `ρ(a) ≥ 1`; the solver checks
/// its residual itself.
/// Squarings of the plain doubling: 2⁵⁰ terms of the series. An equation whose series needs more
/// has `λ_i λ_j` within about 10⁻¹³ of 1 (the tail `ρ²^(2^k)` is still above 10⁻¹⁷), singular to
/// working precision: the doubling declines it, and the separation check refuses it, instead of
/// returning a sum that grew to about 1/ε.
const SMITH_MAX_STEPS: usize = 50;

pub(super) const SMITH_PLAIN: SmithLimits = SmithLimits {
    max_steps: SMITH_MAX_STEPS,
    max_norm: 1e100,
    max_error: f64::INFINITY,
    symmetric: false,
};

/// [`SMITH_PLAIN`] for symmetric right-hand sides (the closed-loop Gramians).
pub(super) const SMITH_SYMMETRIC: SmithLimits = SmithLimits {
    symmetric: true,
    ..SMITH_PLAIN
};

/// `x ← x + inc` for symmetric `x` where only the lower triangle of `inc` is valid: the lower
/// triangle is updated and copied onto the upper one (the next product needs all of `x`).
/// Returns `(‖inc‖_F, ‖x‖_F)` of the symmetric matrices, from the same pass.
pub(super) fn add_lower_mirrored(x: &mut Mat<f64>, inc: &mut Mat<f64>) -> (f64, f64) {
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
pub(super) fn smith(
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
        crate::budget::checkpoint()?;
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
        // ‖a_k‖_F < 1 implies ρ(a) < 1. (A prediction from the decay of the increments would
        // stop early on a weakly excited slow or unstable mode; a unit test has that case.)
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
pub(super) struct Cayley {
    pub(super) p: f64,
    pub(super) ma: Mat<f64>,
    pub(super) ca: Mat<f64>,
    /// `(M_b, c_b)` for Sylvester; `None` when `b = aᵀ`.
    pub(super) b: Option<(Mat<f64>, Mat<f64>)>,
    pub(super) lim: SmithLimits,
}

/// Squarings after which [`Cayley`] gives up (a decay time of 2³² steps: `ρ(c) > 1 − 10⁻⁸`).
pub(super) const CAYLEY_MAX_STEPS: usize = 32;

/// The relative rounding-error bound of the doubling's sum above which [`Cayley`] gives up (a
/// bound, not an estimate: on the benchmark's 600-state equations, replayed in NumPy, it is
/// 1.4·10⁻¹⁴ for Lyapunov and 4.8·10⁻¹⁴ for Sylvester, where the backward errors are 2·10⁻¹⁷ and
/// 3·10⁻¹⁷).
pub(super) const CAYLEY_MAX_ERROR: f64 = 1e-11;

impl Cayley {
    /// The transform for `a x + x b = q` (`b = None`: `b = aᵀ`); `left_only` accepts only
    /// spectra in the open left half-plane (closed-loop Gramians).
    pub(super) fn new(
        a: MatRef<'_, f64>,
        b: Option<MatRef<'_, f64>>,
        left_only: bool,
    ) -> Option<Self> {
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
    pub(super) fn solve(
        &self,
        qs: &[MatRef<'_, f64>],
        ps: &[MatRef<'_, f64>],
    ) -> Result<Option<SmithOut>> {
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
    pub(super) fn solve_one(&self, q: MatRef<'_, f64>) -> Result<Mat<f64>> {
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
pub(super) fn cayley_lyapunov(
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
