//! Lyapunov equations, continuous and discrete, the Gramian pairs of a closed loop, spectral radius and abscissa.

use super::*;

/// Solve `a x + x aᵀ = q` (SciPy's `solve_continuous_lyapunov`).
pub fn solve_continuous_lyapunov(a: MatRef<'_, f64>, q: MatRef<'_, f64>) -> Result<Mat<f64>> {
    let n = check_square("a", a)?;
    check_workspace("a", 14, n)?;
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
    const SINGULAR_C: &str = "a x + x aᵀ = q is singular (two eigenvalues of a sum to zero)";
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
    let x = checked_or_schur(
        by_sign,
        a,
        q,
        2.0 * na,
        false,
        residual,
        [
            SINGULAR_C,
            "a x + x aᵀ = q is nearly singular (two eigenvalues of a nearly sum to zero)",
        ],
    )?;
    Ok(if symmetric { sym(&x) } else { x })
}

/// The tail of both Lyapunov solvers once the fast path (`fast`: the sign iteration or the
/// Cayley transform) has run. Spectra near the stability boundary pass the fast path, so a
/// solution that grew past the data (`grown` against `scale`) is checked for a singular operator,
/// which its backward error cannot show. A spectrum the fast path refuses (on both sides of the
/// boundary) goes to Bartels–Stewart, after the same check, refined against `residual`: on the
/// real Schur form for the continuous equation, on the complex one for the discrete equation.
/// `msgs`: the singular and the nearly singular message.
fn checked_or_schur(
    fast: Result<Mat<f64>>,
    a: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    scale: f64,
    discrete: bool,
    residual: impl Fn(&Mat<f64>) -> (Mat<f64>, f64),
    msgs: [&str; 2],
) -> Result<Mat<f64>> {
    match fast {
        Ok(x) => {
            if grown(&x, scale, q) {
                let eig = RealSchur::new(a, "a")?.eigenvalues();
                check_separation(&eig, &eig, discrete, msgs[0])?;
            }
            Ok(x)
        }
        Err(_) if !discrete => {
            let bs = RealLyapunov::new(a)?;
            let eig = bs.eigenvalues();
            check_separation(&eig, &eig, false, msgs[0])?;
            refined(|r| bs.solve(r), residual, q, msgs[1])
        }
        Err(_) => {
            let cs = ComplexSchur::new(a, "a")?;
            let eig = cs.eigenvalues();
            check_separation(&eig, &eig, discrete, msgs[0])?;
            let bs = LyapunovSchur::from_schur(cs, discrete);
            refined(|r| bs.solve(r), residual, q, msgs[1])
        }
    }
}

pub(super) fn is_symmetric(q: MatRef<'_, f64>) -> bool {
    let n = q.nrows();
    let s = q.norm_max();
    (0..n).all(|j| (0..j).all(|i| (q[(i, j)] - q[(j, i)]).abs() <= 1e-14 * s))
}

/// Solve `a x aᵀ − x + q = 0` (SciPy's `solve_discrete_lyapunov`).
pub fn solve_discrete_lyapunov(a: MatRef<'_, f64>, q: MatRef<'_, f64>) -> Result<Mat<f64>> {
    let n = check_square("a", a)?;
    check_workspace("a", 14, n)?;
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
    const SINGULAR_D: &str =
        "a x aᵀ − x + q = 0 is singular (two eigenvalues of a have product one)";
    let na = a.fro();
    let residual = |x: &Mat<f64>| {
        let res = a * x * a.transpose() - x + q;
        (res, na * na * x.fro() + q.fro())
    };
    let x = checked_or_schur(
        cayley_lyapunov(a, q, residual),
        a,
        q,
        na * na + 1.0,
        true,
        residual,
        [
            SINGULAR_D,
            "a x aᵀ − x + q = 0 is nearly singular (two eigenvalues of a have product near 1)",
        ],
    )?;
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
        crate::budget::checkpoint()?;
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
