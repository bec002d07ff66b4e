//! Unit tests of the structured solver: its cost, gradient and Hessian–vector products against
//! the dense problem and finite differences, and its solution against the dense iLQR.

use super::*;
use crate::testing::Lcg;

/// A swarm of `na` 2-state agents (double integrators) and `nd` moving desired components.
fn inputs(
    na: usize,
    nd: usize,
    seed: u64,
) -> (
    Vec<f64>,
    Vec<f64>,
    Vec<f64>,
    GaussianMixture,
    Vec<GaussianMixture>,
) {
    let mut rng = Lcg(seed);
    let a = vec![1.0, 1.0, 0.0, 1.0];
    let b = vec![0.5, 1.0];
    let cov = [0.3, 0.05, 0.05, 0.2];
    let m: Vec<f64> = (0..na * 2).map(|_| rng.uniform(-2.0, 2.0)).collect();
    let f = GaussianMixture::new(2, vec![1.0; na], m, cov.repeat(na)).unwrap();
    let g0: Vec<f64> = (0..nd * 2).map(|_| rng.uniform(-2.0, 2.0)).collect();
    let desired = (0..9)
        .map(|k| {
            let m: Vec<f64> = g0
                .chunks(2)
                .flat_map(|p| [p[0] + 0.05 * k as f64, 0.05])
                .collect();
            GaussianMixture::new(2, vec![1.0; nd], m, cov.repeat(nd)).unwrap()
        })
        .collect();
    (a, b, vec![2.0], f, desired)
}

#[test]
fn cost_gradient_and_hessian_products_agree_with_the_dense_problem() {
    let (a, b, r, f, des) = inputs(4, 3, 1);
    let dense = RfsControlProblem::new(&a, &b, &r, &[], &f, &des, 0.4, 1.0, 2.0, false).unwrap();
    let sp = StructuredProblem::new(&a, &b, &r, &[], &f, &des, 0.4, 1.0, 2.0, false, 0.0).unwrap();
    let mut rng = Lcg(9);
    let u: Vec<f64> = (0..8 * 4).map(|_| 0.1 * rng.normal()).collect();
    let (_, j) = dense.rollout(&u).unwrap();
    assert!((sp.cost(&u).unwrap() - j).abs() <= 1e-12 * j.abs());
    let g = sp.gradient(&u).unwrap();
    let gd = dense.control_gradient(&u).unwrap();
    for (x, y) in g.iter().zip(&gd) {
        assert!((x - y).abs() <= 1e-10 * gd.iter().fold(0.0_f64, |m, v| m.max(v.abs())));
    }
    let v: Vec<f64> = (0..u.len()).map(|_| rng.normal()).collect();
    let hv = sp.hessian_vector(&u, &v).unwrap();
    let h = 1e-5;
    let up: Vec<f64> = u.iter().zip(&v).map(|(x, y)| x + h * y).collect();
    let um: Vec<f64> = u.iter().zip(&v).map(|(x, y)| x - h * y).collect();
    let (gp, gm) = (sp.gradient(&up).unwrap(), sp.gradient(&um).unwrap());
    let scale = hv.iter().fold(0.0_f64, |m, x| m.max(x.abs()));
    for k in 0..u.len() {
        let fd = (gp[k] - gm[k]) / (2.0 * h);
        assert!((hv[k] - fd).abs() <= 1e-5 * scale, "{k}: {} vs {fd}", hv[k]);
    }
}

#[test]
fn lq_problem_is_solved_exactly() {
    // l2_weight = 0: the cost is quadratic, the block-diagonal preconditioner is its exact
    // inverse, and the solver lands on the dense iLQR's (exact LQ) solution
    let (a, b, r, f, des) = inputs(5, 2, 2);
    let dense = RfsControlProblem::new(&a, &b, &r, &[], &f, &des, 0.8, 0.0, 1.0, false).unwrap();
    let sp = StructuredProblem::new(&a, &b, &r, &[], &f, &des, 0.8, 0.0, 1.0, false, 1e-9).unwrap();
    let d = solve(&dense, &[], &IlqrOptions::default()).unwrap();
    let s = solve_newton(&sp, &[], &NewtonOptions::default(), None).unwrap();
    assert!(s.converged);
    let jd = *d.cost_history.last().unwrap();
    let js = *s.cost_history.last().unwrap();
    assert!((jd - js).abs() <= 1e-10 * jd.abs());
    for (x, y) in s.u.iter().zip(&d.u) {
        assert!((x - y).abs() <= 1e-7 * d.u.iter().fold(0.0_f64, |m, v| m.max(v.abs())));
    }
}

#[test]
fn rfs_problem_reaches_a_stationary_point_and_reports_progress() {
    let (a, b, r, f, des) = inputs(6, 6, 3);
    let sp = StructuredProblem::new(&a, &b, &r, &[], &f, &des, 0.5, 1.0, 1.0, false, 1e-9).unwrap();
    let mut lines = 0;
    let mut last = f64::INFINITY;
    let mut cb = |p: &NewtonProgress| -> Result<()> {
        lines += 1;
        assert!(p.cost <= last);
        last = p.cost;
        Ok(())
    };
    let opt = NewtonOptions {
        tol_cost: 1e-13,
        tol_grad: 1e-12,
        ..Default::default()
    };
    let s = solve_newton(&sp, &[], &opt, Some(&mut cb)).unwrap();
    assert!(s.converged);
    assert_eq!(lines, s.iterations);
    assert!(
        s.grad_norm <= 1e-6 * s.grad_norm0,
        "{} vs {}",
        s.grad_norm,
        s.grad_norm0
    );
    let h = &s.cost_history;
    assert!(h.windows(2).all(|w| w[1] <= w[0]));
}

#[test]
fn thrust_limits_hold() {
    let (a, b, r, f, des) = inputs(4, 4, 4);
    let sp = StructuredProblem::new(&a, &b, &r, &[], &f, &des, 0.5, 1.0, 1.0, false, 1e-9).unwrap();
    let free = solve_newton(&sp, &[], &NewtonOptions::default(), None).unwrap();
    let umax = 0.5 * free.u.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    let opt = NewtonOptions {
        u_max: Some(umax),
        ..Default::default()
    };
    let s = solve_newton(&sp, &[], &opt, None).unwrap();
    assert!(s.u.iter().all(|v| v.abs() <= umax));
    assert!(s.u.iter().any(|v| v.abs() >= umax * (1.0 - 1e-12)));
    assert!(s.cost_history.last().unwrap() >= free.cost_history.last().unwrap());
}

#[test]
fn bad_options_and_controls_are_refused() {
    let (a, b, r, f, des) = inputs(2, 2, 5);
    let sp = StructuredProblem::new(&a, &b, &r, &[], &f, &des, 0.5, 1.0, 1.0, false, 1e-9).unwrap();
    let bad = [
        NewtonOptions {
            max_cg: 0,
            ..Default::default()
        },
        NewtonOptions {
            u_max: Some(-1.0),
            ..Default::default()
        },
        NewtonOptions {
            forcing: 1.0,
            ..Default::default()
        },
        NewtonOptions {
            tol_cost: f64::NAN,
            ..Default::default()
        },
    ];
    for opt in bad {
        assert!(solve_newton(&sp, &[], &opt, None).is_err());
    }
    let opt = NewtonOptions::default();
    assert!(solve_newton(&sp, &[0.0; 3], &opt, None).is_err());
    assert!(solve_newton(&sp, &[f64::NAN; 16], &opt, None).is_err());
    let mut stop = |_: &NewtonProgress| -> Result<()> { Err(Error::Interrupted) };
    assert!(matches!(
        solve_newton(&sp, &[], &opt, Some(&mut stop)),
        Err(Error::Interrupted)
    ));
}
