//! Special functions the filters need: the regularized lower incomplete gamma function and the χ²
//! quantile (for ellipsoidal gating). Accurate to ~1e-14 relative for the small degrees of freedom
//! of measurement spaces; checked against SciPy in the Python tests.

use crate::error::{Result, invalid};
use crate::math::{exp, ln};

/// ln Γ(a) for a = k/2, k ≥ 1 (exact recurrence from Γ(1) = 1, Γ(1/2) = √π).
fn ln_gamma_half(k: usize) -> f64 {
    // Γ(k/2): start at 1 (k even) or 1/2 (k odd) and apply Γ(a+1) = a Γ(a)
    let (mut a, mut lg) = if k.is_multiple_of(2) {
        (1.0, 0.0)
    } else {
        (0.5, 0.572_364_942_924_700_1) // ln √π
    };
    let target = k as f64 / 2.0;
    while a < target - 0.25 {
        lg += ln(a);
        a += 1.0;
    }
    lg
}

/// Regularized lower incomplete gamma P(k/2, x) for integer k ≥ 1 and x ≥ 0.
fn gamma_p_half(k: usize, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if !x.is_finite() {
        return 1.0;
    }
    let a = k as f64 / 2.0;
    let lg = ln_gamma_half(k);
    let front = exp(a * ln(x) - x - lg);
    if x < a + 1.0 {
        // series: P = x^a e^-x / Γ(a+1) Σ x^n / ((a+1)...(a+n))
        let mut term = 1.0 / a;
        let mut sum = term;
        let mut ap = a;
        for _ in 0..1000 {
            ap += 1.0;
            term *= x / ap;
            sum += term;
            if term.abs() < sum.abs() * 1e-17 {
                break;
            }
        }
        (sum * front).min(1.0)
    } else {
        // continued fraction for Q (modified Lentz)
        let tiny = 1e-300;
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..1000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let del = d * c;
            h *= del;
            if (del - 1.0).abs() < 1e-17 {
                break;
            }
        }
        (1.0 - front * h).max(0.0)
    }
}

/// χ² cumulative distribution function with `dof` degrees of freedom.
pub fn chi2_cdf(x: f64, dof: usize) -> f64 {
    gamma_p_half(dof, 0.5 * x)
}

/// χ² quantile: the `x` with `chi2_cdf(x, dof) = p`, for `p ∈ (0, 1]` (`p = 1` gives +∞).
pub fn chi2_quantile(p: f64, dof: usize) -> Result<f64> {
    if dof == 0 {
        return Err(invalid("dof", "degrees of freedom must be >= 1"));
    }
    if !(p > 0.0 && p <= 1.0) {
        return Err(invalid(
            "gate_probability",
            alloc::format!("must be in (0, 1], got {p}"),
        ));
    }
    if p == 1.0 {
        return Ok(f64::INFINITY);
    }
    let mut lo = 0.0;
    let mut hi = (dof as f64).max(1.0);
    while chi2_cdf(hi, dof) < p {
        lo = hi;
        hi *= 2.0;
        if hi > 1e300 {
            return Ok(f64::INFINITY);
        }
    }
    // bisection to full precision (the CDF is monotone; ~60 steps)
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if chi2_cdf(mid, dof) < p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Ok(0.5 * (lo + hi))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closed_forms() {
        // dof 2: F(x) = 1 - e^{-x/2}
        for &x in &[0.01, 0.5, 1.0, 3.0, 10.0, 40.0] {
            let want = 1.0 - (-x / 2.0_f64).exp();
            assert!((chi2_cdf(x, 2) - want).abs() < 1e-14, "x = {x}");
        }
        // dof 4: F(x) = 1 - e^{-x/2}(1 + x/2)
        for &x in &[0.01, 0.5, 1.0, 3.0, 10.0, 40.0] {
            let want = 1.0 - (-x / 2.0_f64).exp() * (1.0 + x / 2.0);
            assert!((chi2_cdf(x, 4) - want).abs() < 1e-14, "x = {x}");
        }
        // known quantiles (SciPy chi2.ppf)
        assert!((chi2_quantile(0.99, 2).unwrap() - 9.210_340_371_976_182).abs() < 1e-10);
        assert!((chi2_quantile(0.999, 3).unwrap() - 16.266_236_196_238_13).abs() < 1e-9);
        assert!((chi2_quantile(0.5, 1).unwrap() - 0.454_936_423_119_572_6).abs() < 1e-11);
        assert!(chi2_quantile(1.0, 3).unwrap().is_infinite());
        assert!(chi2_quantile(0.0, 3).is_err());
        assert!(chi2_quantile(f64::NAN, 3).is_err());
    }
}
