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
