//! The Sylvester equation a x + x b = q, with iterative refinement.

use super::*;

/// Solve `a x + x b = q` (SciPy's `solve_sylvester`).
pub fn solve_sylvester(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
) -> Result<Mat<f64>> {
    let n = check_square("a", a)?;
    let m = check_square("b", b)?;
    check_workspace("a, b", 14, n.max(m))?;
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
    const SINGULAR: &str = "a x + x b = q is singular (a and −b share an eigenvalue)";
    // refined and checked like every other path: unrefined, the sign iteration's answer on a
    // very non-normal pair (cond(a) ≈ 4·10¹⁰) has a backward error of 5.7·10⁻⁶ where SciPy
    // reaches 5.5·10⁻¹⁷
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
        // a solution that grew past the data is checked for a singular operator
        Ok(x) => {
            if grown(&x, na + nb, q) {
                let eig_a = RealSchur::new(a, "a")?.eigenvalues();
                let eig_b = RealSchur::new(b, "b")?.eigenvalues();
                check_separation(&eig_a, &eig_b, false, SINGULAR)?;
            }
            Ok(x)
        }
        // mixed spectra, an eigenvalue near the imaginary axis, scales too far apart, or a
        // backward error the sign iteration cannot bring below 1e-12
        Err(_) => {
            let bs = RealSylvester::new(a, b)?;
            let (eig_a, eig_b) = bs.eigenvalues();
            check_separation(&eig_a, &eig_b, false, SINGULAR)?;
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
pub(super) fn refined(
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
