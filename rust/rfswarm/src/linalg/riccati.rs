//! Algebraic Riccati equations: continuous (lqr) and discrete (dlqr) LQR gains.

use super::*;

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

pub(super) fn check_lqr_data(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    r: MatRef<'_, f64>,
) -> Result<(usize, usize)> {
    let (n, m) = check_lqr_shapes(a, b, q, r)?;
    // the 2n×2n Hamiltonian (or symplectic pencil) and its iterates
    check_workspace("A", 24, n)?;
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
pub(super) fn dare_gain(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    r: MatRef<'_, f64>,
    p: &Mat<f64>,
) -> Mat<f64> {
    let btp = b.transpose() * p;
    (r.to_owned() + &btp * b).partial_piv_lu().solve(&btp * a)
}

/// The DARE residual `Res(P) = AᵀPA − P − AᵀPB K + Q` at P with its gain K, and its Frobenius
/// norm relative to the terms (`‖A‖²‖P‖ + ‖P‖ + ‖AᵀPBK‖ + ‖Q‖`).
pub(super) fn dare_residual(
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
        crate::budget::checkpoint()?;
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
        crate::budget::checkpoint()?;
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
