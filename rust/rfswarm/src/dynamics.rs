//! Clohessy–Wiltshire (Hill) relative dynamics about a chief on a circular orbit.
//!
//! State `[x, y, z, ẋ, ẏ, ż]` in the LVLH frame (x radial, y along-track, z cross-track),
//! control `[a_x, a_y, a_z]` (m/s²):
//!
//! ```text
//! ẍ = 3n²x + 2nẏ + a_x,   ÿ = −2nẋ + a_y,   z̈ = −n²z + a_z.
//! ```
//!
//! Matrices are returned row-major as fixed-size arrays.

use crate::error::{Error, Result, check_finite, invalid, shape_err};
use crate::math::{sin_cos, sqrt};

/// Standard gravitational parameter of the Earth (m³/s²).
pub const MU_EARTH: f64 = 3.986_004_418e14;

/// Row-major 6×6 matrix.
pub type Mat6 = [[f64; 6]; 6];
/// Row-major 6×3 matrix.
pub type Mat63 = [[f64; 3]; 6];

/// Mean motion `n = sqrt(μ / a³)` of a circular orbit of radius `a` (m).
pub fn mean_motion(a: f64, mu: f64) -> Result<f64> {
    if !a.is_finite() {
        return Err(Error::NonFinite { arg: "a".into() });
    }
    if !mu.is_finite() {
        return Err(Error::NonFinite { arg: "mu".into() });
    }
    if a <= 0.0 {
        return Err(invalid("a", "orbit radius must be > 0"));
    }
    if mu <= 0.0 {
        return Err(invalid("mu", "gravitational parameter must be > 0"));
    }
    let n = sqrt(mu / (a * a * a));
    if !n.is_finite() {
        return Err(invalid(
            "a",
            "orbit radius too small: the mean motion overflows f64",
        ));
    }
    Ok(n)
}

/// `(a, b)` when every entry is finite, else an error naming `args`: finite inputs whose result
/// overflows.
fn finite_out(a: Mat6, b: Mat63, args: &str, reason: &str) -> Result<(Mat6, Mat63)> {
    let finite = a
        .iter()
        .flatten()
        .chain(b.iter().flatten())
        .all(|v| v.is_finite());
    if finite {
        Ok((a, b))
    } else {
        Err(invalid(args, reason))
    }
}

fn check_n(n: f64) -> Result<()> {
    if !n.is_finite() {
        return Err(Error::NonFinite { arg: "n".into() });
    }
    if n < 0.0 {
        return Err(invalid("n", "mean motion must be >= 0"));
    }
    Ok(())
}

/// Continuous-time CW matrices `(A_c, B_c)` exactly as in the paper.
pub fn cw_continuous(n: f64) -> Result<(Mat6, Mat63)> {
    check_n(n)?;
    let mut a = [[0.0; 6]; 6];
    a[0][3] = 1.0;
    a[1][4] = 1.0;
    a[2][5] = 1.0;
    a[3][0] = 3.0 * n * n;
    a[3][4] = 2.0 * n;
    a[4][3] = -2.0 * n;
    a[5][2] = -n * n;
    let mut b = [[0.0; 3]; 6];
    b[3][0] = 1.0;
    b[4][1] = 1.0;
    b[5][2] = 1.0;
    finite_out(a, b, "n", "n² overflows f64")
}

/// `(1 − cos θ)/θ²`, accurate for every θ (1/2 at θ = 0).
fn one_minus_cos_over_sq(theta: f64) -> f64 {
    let h = 0.5 * theta;
    if h.abs() < 1e-8 {
        return 0.5 - theta * theta / 24.0;
    }
    let (sh, _) = sin_cos(h);
    let r = sh / h;
    0.5 * r * r
}

/// `(θ − sin θ)/θ³`, accurate for every θ (1/6 at θ = 0).
fn theta_minus_sin_over_cube(theta: f64) -> f64 {
    let t2 = theta * theta;
    if theta.abs() < 0.25 {
        // Taylor series: Σ (−1)^k θ^{2k} / (2k+3)!, truncated where the next term < 1e-17
        let mut term = 1.0 / 6.0;
        let mut sum = term;
        let mut k = 1.0_f64;
        for _ in 0..10 {
            term *= -t2 / ((2.0 * k + 2.0) * (2.0 * k + 3.0));
            sum += term;
            k += 1.0;
        }
        sum
    } else {
        let (s, _) = sin_cos(theta);
        (theta - s) / (t2 * theta)
    }
}

/// `sin θ / θ` (1 at θ = 0).
fn sinc(theta: f64) -> f64 {
    if theta.abs() < 1e-8 {
        1.0 - theta * theta / 6.0
    } else {
        sin_cos(theta).0 / theta
    }
}

/// Exact zero-order-hold discretization `(A, B)` of the CW equations over `dt` seconds:
/// `A = e^{A_c dt}` (the closed-form CW state-transition matrix) and `B = ∫₀^dt e^{A_c τ} dτ B_c`.
///
/// Written with cancellation-free forms of `1 − cos nt` and `nt − sin nt`, so it stays accurate
/// for `n dt → 0` (and `n = 0` gives the double integrator).
pub fn cw_discrete(n: f64, dt: f64) -> Result<(Mat6, Mat63)> {
    check_n(n)?;
    if !dt.is_finite() {
        return Err(Error::NonFinite { arg: "dt".into() });
    }
    if dt <= 0.0 {
        return Err(invalid("dt", "time step must be > 0"));
    }
    let t = dt;
    let th = n * t;
    let (s, c) = sin_cos(th);
    let c1 = one_minus_cos_over_sq(th); // (1−c)/θ²
    let c2 = theta_minus_sin_over_cube(th); // (θ−s)/θ³
    let sn = t * sinc(th); // s/n
    let omc_n = n * t * t * c1; // (1−c)/n
    let omc_n2 = t * t * c1; // (1−c)/n²
    let tms_n2 = n * t * t * t * c2; // (θ−s)/n²
    let tmt = t - 4.0 * n * n * t * t * t * c2; // (4s − 3θ)/n = 4s/n − 3t

    let mut a = [[0.0; 6]; 6];
    // position rows
    a[0][0] = 4.0 - 3.0 * c;
    a[0][3] = sn;
    a[0][4] = 2.0 * omc_n;
    a[1][0] = -6.0 * th * th * th * c2; // 6(s − θ)
    a[1][1] = 1.0;
    a[1][3] = -2.0 * omc_n;
    a[1][4] = tmt;
    a[2][2] = c;
    a[2][5] = sn;
    // velocity rows
    a[3][0] = 3.0 * n * s;
    a[3][3] = c;
    a[3][4] = 2.0 * s;
    a[4][0] = -6.0 * n * th * th * c1; // −6n(1−c)
    a[4][3] = -2.0 * s;
    a[4][4] = 4.0 * c - 3.0;
    a[5][2] = -n * s;
    a[5][5] = c;

    let mut b = [[0.0; 3]; 6];
    // ∫ Φ_rv
    b[0][0] = omc_n2;
    b[0][1] = 2.0 * tms_n2;
    b[1][0] = -2.0 * tms_n2;
    b[1][1] = 4.0 * omc_n2 - 1.5 * t * t;
    b[2][2] = omc_n2;
    // ∫ Φ_vv
    b[3][0] = sn;
    b[3][1] = 2.0 * omc_n;
    b[4][0] = -2.0 * omc_n;
    b[4][1] = tmt;
    b[5][2] = sn;
    finite_out(
        a,
        b,
        "n, dt",
        "the transition matrix overflows f64 (n or dt too large)",
    )
}

/// One step of N identical, decoupled agents: `x_i⁺ = A x_i + B u_i` for every agent, `a`
/// (nx×nx) and `b` (nx×nu) row-major, `x` (N·nx) and `u` (N·nu) stacked agent-major. Each entry
/// is the sum `Σ_c A_rc x_c + Σ_c B_rc u_c` in column order. Returns the N·nx next states.
pub fn propagate_agents(
    a: &[f64],
    b: &[f64],
    x: &[f64],
    u: &[f64],
) -> Result<alloc::vec::Vec<f64>> {
    let nx = sqrt(a.len() as f64) as usize;
    if nx == 0 || nx * nx != a.len() {
        return Err(shape_err(
            "A",
            "(nx, nx)",
            alloc::format!("{} values", a.len()),
        ));
    }
    if b.is_empty() || !b.len().is_multiple_of(nx) {
        return Err(shape_err(
            "B",
            alloc::format!("({nx}, nu)"),
            alloc::format!("{} values", b.len()),
        ));
    }
    let nu = b.len() / nx;
    if x.is_empty() || !x.len().is_multiple_of(nx) {
        return Err(shape_err(
            "x",
            alloc::format!("N·{nx} values"),
            alloc::format!("{} values", x.len()),
        ));
    }
    let n = x.len() / nx;
    if u.len() != n * nu {
        return Err(shape_err(
            "u",
            alloc::format!("({},) for {n} agents", n * nu),
            alloc::format!("({},)", u.len()),
        ));
    }
    check_finite("A", a)?;
    check_finite("B", b)?;
    check_finite("x", x)?;
    check_finite("u", u)?;
    let mut out = alloc::vec![0.0; n * nx];
    for i in 0..n {
        let (xi, ui) = (&x[i * nx..(i + 1) * nx], &u[i * nu..(i + 1) * nu]);
        for r in 0..nx {
            let mut v = 0.0;
            for c in 0..nx {
                v += a[r * nx + c] * xi[c];
            }
            for c in 0..nu {
                v += b[r * nu + c] * ui[c];
            }
            out[i * nx + r] = v;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finite_input_that_overflows_is_an_error() {
        assert!(matches!(
            cw_discrete(1e-3, 1e300),
            Err(Error::InvalidValue { .. })
        ));
        assert!(matches!(
            cw_discrete(1e300, 10.0),
            Err(Error::InvalidValue { .. })
        ));
        assert!(matches!(
            cw_continuous(1e200),
            Err(Error::InvalidValue { .. })
        ));
        assert!(matches!(
            mean_motion(1e-300, MU_EARTH),
            Err(Error::InvalidValue { .. })
        ));
        // large but representable: finite
        let (a, _) = cw_discrete(1e-3, 1e6).unwrap();
        assert!(a.iter().flatten().all(|v| v.is_finite()));
    }

    #[test]
    fn propagate_agents_is_the_block_diagonal_product() {
        let (a, b) = cw_discrete(0.00113, 10.0).unwrap();
        let (af, bf): (alloc::vec::Vec<f64>, alloc::vec::Vec<f64>) = (
            a.iter().flatten().copied().collect(),
            b.iter().flatten().copied().collect(),
        );
        let mut rng = crate::testing::Lcg(4);
        let n = 5;
        let x = rng.vec(6 * n, -3.0, 3.0);
        let u = rng.vec(3 * n, -1e-3, 1e-3);
        let got = propagate_agents(&af, &bf, &x, &u).unwrap();
        for i in 0..n {
            for r in 0..6 {
                let want: f64 = (0..6).map(|c| a[r][c] * x[6 * i + c]).sum::<f64>()
                    + (0..3).map(|c| b[r][c] * u[3 * i + c]).sum::<f64>();
                assert!((got[6 * i + r] - want).abs() <= 1e-14 * (1.0 + want.abs()));
            }
        }
        assert!(propagate_agents(&af, &bf, &x[1..], &u).is_err());
        assert!(propagate_agents(&af, &bf, &x, &u[1..]).is_err());
        assert!(propagate_agents(&af[1..], &bf, &x, &u).is_err());
        let mut bad = u.clone();
        bad[0] = f64::INFINITY;
        assert!(propagate_agents(&af, &bf, &x, &bad).is_err());
    }

    fn expm_taylor(m: &[[f64; 9]; 9]) -> [[f64; 9]; 9] {
        // scaling and squaring with a long Taylor series: adequate as a test oracle
        let mut norm = 0.0_f64;
        for r in m {
            norm = norm.max(r.iter().map(|v| v.abs()).sum());
        }
        let mut sq = 0;
        let mut scale = 1.0;
        while norm * scale > 0.1 {
            scale *= 0.5;
            sq += 1;
        }
        let mut a = [[0.0; 9]; 9];
        for i in 0..9 {
            for j in 0..9 {
                a[i][j] = m[i][j] * scale;
            }
        }
        let mut res = [[0.0; 9]; 9];
        let mut term = [[0.0; 9]; 9];
        for i in 0..9 {
            res[i][i] = 1.0;
            term[i][i] = 1.0;
        }
        for k in 1..30 {
            let mut nt = [[0.0; 9]; 9];
            for i in 0..9 {
                for j in 0..9 {
                    let mut acc = 0.0;
                    for l in 0..9 {
                        acc += term[i][l] * a[l][j];
                    }
                    nt[i][j] = acc / k as f64;
                }
            }
            term = nt;
            for i in 0..9 {
                for j in 0..9 {
                    res[i][j] += term[i][j];
                }
            }
        }
        for _ in 0..sq {
            let mut nr = [[0.0; 9]; 9];
            for i in 0..9 {
                for j in 0..9 {
                    let mut acc = 0.0;
                    for l in 0..9 {
                        acc += res[i][l] * res[l][j];
                    }
                    nr[i][j] = acc;
                }
            }
            res = nr;
        }
        res
    }

    #[test]
    fn discrete_matches_augmented_exponential() {
        for &(n, dt) in &[
            (0.00113, 10.0),
            (0.001, 600.0),
            (1e-4, 0.1),
            (0.0, 5.0),
            (2e-3, 300.0),
        ] {
            let (ac, bc) = cw_continuous(n).unwrap();
            let mut m = [[0.0; 9]; 9];
            for i in 0..6 {
                for j in 0..6 {
                    m[i][j] = ac[i][j] * dt;
                }
                for j in 0..3 {
                    m[i][6 + j] = bc[i][j] * dt;
                }
            }
            let e = expm_taylor(&m);
            let (a, b) = cw_discrete(n, dt).unwrap();
            for i in 0..6 {
                for j in 0..6 {
                    assert!((a[i][j] - e[i][j]).abs() <= 1e-10 * (1.0 + e[i][j].abs()));
                }
                for j in 0..3 {
                    assert!((b[i][j] - e[i][6 + j]).abs() <= 1e-10 * (1.0 + e[i][6 + j].abs()));
                }
            }
        }
    }

    #[test]
    fn bad_inputs_are_errors() {
        assert!(cw_discrete(f64::NAN, 1.0).is_err());
        assert!(cw_discrete(0.001, 0.0).is_err());
        assert!(cw_discrete(-1.0, 1.0).is_err());
        assert!(mean_motion(-1.0, MU_EARTH).is_err());
        let n = mean_motion(6_778_137.0, MU_EARTH).unwrap();
        assert!((n - 0.0011315).abs() < 1e-6);
    }

    #[test]
    fn series_branches_agree() {
        for &th in &[0.2499_f64, 0.25, 0.2501, 1e-3, 1e-6] {
            let direct = (th - th.sin()) / (th * th * th);
            let s = theta_minus_sin_over_cube(th);
            if th > 0.1 {
                assert!((direct - s).abs() < 1e-13);
            }
            assert!((s - 1.0 / 6.0).abs() < th * th);
        }
    }
}
