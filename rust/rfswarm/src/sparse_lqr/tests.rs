//! Unit tests of sparse LQR: gradients against finite differences, the centralized limit, the path.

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

/// A random stabilizable discrete problem (n states, m inputs): ρ(A) ≈ 1.05, Q, R SPD.
fn random_problem(rng: &mut Lcg, n: usize, m: usize) -> LqrProblem {
    let mut a = Mat::from_fn(n, n, |_, _| rng.next() - 0.5);
    let rho = spectral_radius(a.as_ref()).unwrap();
    a *= 1.05 / rho;
    let b = Mat::from_fn(n, m, |_, _| rng.next() - 0.5);
    let q = spd(rng, n, 1.0);
    let r = spd(rng, m, 1.0);
    LqrProblem::new(
        a.as_ref(),
        b.as_ref(),
        q.as_ref(),
        r.as_ref(),
        None,
        Time::Discrete,
    )
    .unwrap()
}

/// Proximal Newton: γ = 0 is the LQR gain; every converged gain is stabilizing and, where its
/// loss is above J's rounding, meets the optimality tolerance (plain ℓ1, unpolished: the returned
/// gain is the ℓ1 iterate).
#[test]
fn newton_path_is_optimal_and_stabilizing() {
    let mut rng = Lcg(11);
    for &(n, m) in &[(4usize, 2usize), (7, 3), (9, 1)] {
        let prob = random_problem(&mut rng, n, m);
        let f_c = prob.optimal_gain().unwrap();
        let j_c = prob.cost(f_c.as_ref()).unwrap().unwrap();
        let g1 = j_c / f_c.norm_l1();
        let opt = SparseLqrOptions {
            method: Method::Newton,
            penalty: Penalty::L1,
            polish: false,
            tol: 1e-5,
            ..SparseLqrOptions::default()
        };
        let path = sparse_lqr(&prob, &[0.0, 0.01 * g1, 0.1 * g1, g1], None, &opt).unwrap();
        assert_eq!(path.method, Method::Newton);
        let g0 = &path.gains[0];
        assert!(
            (&g0.f - &f_c).norm_max() <= 1e-9 * f_c.norm_max(),
            "n={n}: γ = 0"
        );
        let mut converged = 0;
        for g in &path.gains {
            if g.converged {
                converged += 1;
                assert!(g.stability_margin > 0.0, "n={n} γ={}", g.gamma);
                if g.loss > 1e-9 {
                    assert!(
                        g.optimality <= 1e-5,
                        "n={n} γ={}: {}",
                        g.gamma,
                        g.optimality
                    );
                }
            }
        }
        assert!(converged >= 3, "n={n}: {converged} converged");
        assert!(
            path.gains[3].nnz < n * m,
            "n={n}: the path does not sparsify"
        );
    }
}

#[test]
fn newton_refuses_the_cardinality_penalty() {
    let mut rng = Lcg(3);
    let prob = random_problem(&mut rng, 4, 2);
    let opt = SparseLqrOptions {
        penalty: Penalty::Cardinality,
        ..SparseLqrOptions::default()
    };
    assert!(matches!(
        sparse_lqr(&prob, &[0.1], None, &opt),
        Err(Error::InvalidValue { .. })
    ));
    let admm = SparseLqrOptions {
        method: Method::Admm,
        ..opt
    };
    assert!(sparse_lqr(&prob, &[0.1], None, &admm).is_ok());
}

/// The factorization behind the Anderson–Moore solve serves any ρ with one factoring.
#[test]
fn am_factor_serves_every_rho() {
    let mut rng = Lcg(5);
    let m = spd(&mut rng, 3, 2.0);
    let l = spd(&mut rng, 8, 0.5);
    let c = Mat::from_fn(3, 8, |_, _| rng.next() - 0.5);
    let fac = AmFactor::new(&m, &l).unwrap();
    for &rho in &[1e-3, 1.0, 1e3] {
        let x = fac.solve(&c, rho).unwrap();
        let res = &m * &x * &l * 2.0 + &x * rho - &c;
        assert!(
            res.norm_max() <= 1e-12 * (1.0 + rho),
            "ρ = {rho}: {}",
            res.norm_max()
        );
    }
}
