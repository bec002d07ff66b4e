//! Unit tests of the solvers: residuals, refusals and the Schur fallback.

use super::*;
use crate::testing::Lcg;

fn test_matrix(n: usize, seed: u64, shift: f64) -> Mat<f64> {
    let mut s = Lcg(seed);
    Mat::from_fn(n, n, |i, j| {
        let v = s.next() - 0.5;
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
    // slow one's, which the right-hand side barely excites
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

#[test]
fn singular_equations_with_complex_pairs_are_refused() {
    // rotations: eigenvalues e^{±iθ} (λ₁λ₂ = 1 and, at θ = π/2 rounded, λ₁ + λ₂ ≈ 1.2·10⁻¹⁶)
    let rot = |t: f64| {
        let (s, c) = t.sin_cos();
        Mat::from_fn(2, 2, |i, j| [[c, -s], [s, c]][i][j])
    };
    let q = Mat::<f64>::identity(2, 2);
    for t in [0.3, 0.6435011087932844, core::f64::consts::FRAC_PI_2] {
        let got = solve_discrete_lyapunov(rot(t).as_ref(), q.as_ref());
        assert!(
            matches!(got, Err(Error::Singular { .. })),
            "dlyap θ = {t}: {got:?}"
        );
    }
    let got = solve_continuous_lyapunov(rot(core::f64::consts::FRAC_PI_2).as_ref(), q.as_ref());
    assert!(matches!(got, Err(Error::Singular { .. })), "lyap: {got:?}");
    let r = rot(0.3);
    let got = solve_sylvester(r.as_ref(), (-r.transpose().to_owned()).as_ref(), q.as_ref());
    assert!(
        matches!(got, Err(Error::Singular { .. })),
        "sylvester: {got:?}"
    );
    // a well-separated rotation (|λ| = 0.9 and 1.1) is solved to the residual level
    for s in [0.9, 1.1] {
        let a = rot(0.3) * s;
        let x = solve_discrete_lyapunov(a.as_ref(), q.as_ref()).unwrap();
        let res = (&a * &x * a.transpose() - &x + &q).norm_l2();
        assert!(
            res <= 1e-12 * (1.0 + x.norm_l2()),
            "scale {s}: residual {res}"
        );
    }
}
