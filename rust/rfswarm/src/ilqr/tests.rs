//! Unit tests of iLQR: derivatives against finite differences, descent and convergence.

use super::*;
use crate::testing::Lcg;

/// One agent (nx = 2, nu = 1), three steps, a fixed desired point: a problem small enough to
/// check the option validation and the final-gain rule directly.
fn tiny() -> RfsControlProblem {
    let a = [1.0, 1.0, 0.0, 1.0];
    let b = [0.5, 1.0];
    let f = GaussianMixture::new(2, vec![1.0], vec![0.3, 0.0], vec![0.2, 0.0, 0.0, 0.2]).unwrap();
    let g = GaussianMixture::new(2, vec![1.0], vec![0.0, 0.0], vec![0.2, 0.0, 0.0, 0.2]).unwrap();
    problem(&a, &b, &[1.0], &[0.0; 4], &f, &vec![g; 4])
}

/// The problem of dynamics (a, b), weights (r, q), initial f and desired formations, at
/// α = 1, unit L2 and terminal weights, the covariances not propagated.
fn problem(
    a: &[f64],
    b: &[f64],
    r: &[f64],
    q: &[f64],
    f: &GaussianMixture,
    desired: &[GaussianMixture],
) -> RfsControlProblem {
    RfsControlProblem::new(a, b, r, q, f, desired, 1.0, 1.0, 1.0, false).unwrap()
}

/// A problem of `na` agents with random per-agent (nx × nu) dynamics (only A₁, B₁ and the sizes
/// matter to the block products).
fn random_problem(na: usize, nx: usize, nu: usize, seed: u64) -> RfsControlProblem {
    let mut st = Lcg(seed);
    let mut rnd = move || st.next() - 0.5;
    let a: Vec<f64> = (0..nx * nx).map(|_| rnd()).collect();
    let b: Vec<f64> = (0..nx * nu).map(|_| rnd()).collect();
    let mut r = vec![0.0; nu * nu];
    for i in 0..nu {
        r[i * nu + i] = 1.0;
    }
    let mut cov = vec![0.0; nx * nx];
    for i in 0..nx {
        cov[i * nx + i] = 0.3;
    }
    let means: Vec<f64> = (0..na * nx).map(|_| rnd()).collect();
    let f = GaussianMixture::new(nx, vec![1.0; na], means.clone(), cov.repeat(na)).unwrap();
    problem(&a, &b, &r, &vec![0.0; nx * nx], &f, &vec![f.clone(); 2])
}

#[test]
fn stage_blocks_equal_dense_products() {
    // the const-size kernel (nx = 6, nu = 3; 13 agents) and the general one (nx = 2, nu = 1;
    // nx = 4, nu = 2) against H + Aᵀ V A, Bᵀ V A, Bᵀ V B formed with the dense I_N ⊗ A₁,
    // I_N ⊗ B₁. V's strict upper triangle is NaN: only the lower one may be read.
    for (na, nx, nu) in [(13, 6, 3), (5, 2, 1), (3, 4, 2), (1, 6, 3)] {
        let p = random_problem(na, nx, nu, (na * 100 + nx) as u64);
        let (n, m) = (na * nx, na * nu);
        let vd = Mat::from_fn(n, n, |i, j| {
            ((i * 7 + j * 3) % 11) as f64 + ((i + j) % 5) as f64
        });
        let v = Mat::from_fn(n, n, |i, j| vd[(i, j)] + vd[(j, i)]);
        let hm = Mat::from_fn(n, n, |i, j| ((i * j) % 7) as f64 - 3.0 + (i + j) as f64);
        let mut vbuf = vec![0.0; n * n];
        let mut hbuf = vec![0.0; n * n];
        for j in 0..n {
            for i in 0..n {
                vbuf[j * n + i] = if i >= j { v[(i, j)] } else { f64::NAN };
                hbuf[j * n + i] = hm[(i, j)];
            }
        }
        let big_a = Mat::from_fn(n, n, |i, j| {
            if i / nx == j / nx {
                p.a[(i % nx) * nx + j % nx]
            } else {
                0.0
            }
        });
        let big_b = Mat::from_fn(n, m, |i, j| {
            if i / nx == j / nu {
                p.b[(i % nx) * nu + j % nu]
            } else {
                0.0
            }
        });
        let qxx_want = &hm + big_a.transpose() * &v * &big_a;
        let qux_want = big_b.transpose() * &v * &big_a;
        let quu_want = big_b.transpose() * &v * &big_b;
        let (mut qxx, mut qux, mut quu) = (vec![0.0; n * n], vec![0.0; m * n], vec![0.0; m * m]);
        let mut scratch = vec![0.0; n * (nx + nu) + 2 * nx * nx];
        stage_blocks(
            &p,
            &mut vbuf,
            &hbuf,
            &mut qxx,
            &mut qux,
            &mut quu,
            &mut scratch,
        );
        // `lower`: only the blocks I ≥ J (the diagonal ones whole) are compared
        let check = |got: &dyn Fn(usize, usize) -> f64,
                     want: &Mat<f64>,
                     bs: (usize, usize),
                     lower: bool,
                     what: &str| {
            let scale = (0..want.ncols())
                .flat_map(|j| (0..want.nrows()).map(move |i| (i, j)))
                .fold(0.0_f64, |a, (i, j)| a.max(want[(i, j)].abs()));
            for j in 0..want.ncols() {
                for i in 0..want.nrows() {
                    if lower && i / bs.0 < j / bs.1 {
                        continue;
                    }
                    let e = (got(i, j) - want[(i, j)]).abs();
                    assert!(e <= 1e-12 * scale, "{what} ({i},{j}) na={na} nx={nx}: {e}");
                }
            }
        };
        check(
            &|i, j| qxx[j * n + i],
            &qxx_want,
            (nx, nx),
            true,
            "H + AᵀVA",
        );
        check(&|i, j| qux[i * n + j], &qux_want, (nu, nx), false, "BᵀVA");
        check(&|i, j| quu[j * m + i], &quu_want, (nu, nu), true, "BᵀVB");
    }
}

#[test]
fn mu_schedule_options_are_validated() {
    let p = tiny();
    let bad = [
        (
            "mu_min",
            IlqrOptions {
                mu_min: 0.0,
                ..Default::default()
            },
        ),
        (
            "mu_max",
            IlqrOptions {
                mu_max: f64::INFINITY,
                ..Default::default()
            },
        ),
        (
            "mu_factor",
            IlqrOptions {
                mu_factor: 1.0,
                ..Default::default()
            },
        ),
        (
            "mu0",
            IlqrOptions {
                mu0: -1.0,
                ..Default::default()
            },
        ),
        (
            "mu0",
            IlqrOptions {
                mu0: 1e11,
                ..Default::default()
            },
        ),
    ];
    for (arg, opt) in bad {
        let e = solve(&p, &[], &opt).unwrap_err();
        assert!(alloc::format!("{e}").contains(arg), "{arg}: {e}");
    }
    let sol = solve(&p, &[], &IlqrOptions::default()).unwrap();
    assert!(sol.converged);
    assert_eq!(sol.gains.len(), 3 * 2);
}
