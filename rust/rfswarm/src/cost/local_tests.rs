//! Unit tests of the truncated RFS cost: agreement with the exact kernel, the bounds of the
//! truncation rule, the cutoff radius and the block Hessian's forms.

use super::tests::random_mixture;
use super::*;
use crate::testing::Lcg;

fn spread(m: &GaussianMixture, scale: f64) -> GaussianMixture {
    let means: Vec<f64> = m.means().iter().map(|v| v * scale).collect();
    GaussianMixture::new(m.dim(), m.weights().to_vec(), means, m.covs().to_vec()).unwrap()
}

fn eval_local(c: &LocalCost, f: &GaussianMixture) -> (f64, Vec<f64>, BlockHessian) {
    let mut grad = vec![0.0; f.means().len()];
    let mut h = BlockHessian::default();
    let v = c
        .eval_into(
            f.means(),
            Derivatives::Hessian,
            &mut grad,
            Some(&mut h),
            &mut LocalWork::default(),
        )
        .unwrap();
    (v, grad, h)
}

fn rel(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
    let den: f64 = b.iter().map(|y| y * y).sum();
    (num / den).sqrt()
}

#[test]
fn tol_zero_equals_the_exact_kernel() {
    let mut rng = Lcg(11);
    for (d, equal) in [(2, true), (3, false), (6, true), (6, false)] {
        let f = random_mixture(&mut rng, 5, d, equal);
        let g = random_mixture(&mut rng, 4, d, equal);
        let exact = RfsCost::new(&f, &g, 0.7)
            .unwrap()
            .eval(f.means(), Derivatives::Hessian)
            .unwrap();
        let (v, grad, h) = eval_local(&LocalCost::new(&f, &g, 0.7, 1.0, 0.0).unwrap(), &f);
        assert!((v - exact.value).abs() <= 1e-11 * exact.value.abs().max(1.0));
        assert!(rel(&grad, &exact.grad) <= 1e-10);
        assert!(rel(&h.to_dense().unwrap(), &exact.hess) <= 1e-10);
    }
}

#[test]
fn truncation_stays_within_the_value_bound_and_drops_pairs() {
    let mut rng = Lcg(5);
    for equal in [true, false] {
        let f = spread(&random_mixture(&mut rng, 30, 3, equal), 12.0);
        let g = spread(&random_mixture(&mut rng, 20, 3, equal), 12.0);
        let (v0, g0, h0) = eval_local(&LocalCost::new(&f, &g, 0.3, 1.0, 0.0).unwrap(), &f);
        for tol in [1e-12, 1e-6, 1e-2] {
            let (v, grad, h) = eval_local(&LocalCost::new(&f, &g, 0.3, 1.0, tol).unwrap(), &f);
            // Σ σ_a + Σ σ^g_b (λ = 1)
            let own = |m: &GaussianMixture| -> f64 {
                (0..m.n_components())
                    .map(|a| {
                        let mut s: Vec<f64> = m.cov(a).iter().map(|x| 2.0 * x).collect();
                        let mut w = vec![0.0; 9];
                        let ld = crate::linalg::small::spd_inverse::<0>(&mut s, 3, &mut w).unwrap();
                        m.weights()[a] * m.weights()[a] * exp(-0.5 * (3.0 * LN_2PI + ld))
                    })
                    .sum()
            };
            let bound = tol * (own(&f) + own(&g));
            assert!((v - v0).abs() <= bound * (1.0 + 1e-9) + 1e-12 * v0.abs());
            assert!(rel(&grad, &g0) < 1.0);
            if tol >= 1e-6 {
                assert!(h.pairs().len() < h0.pairs().len(), "nothing was dropped");
            }
        }
    }
}

#[test]
fn cutoff_radius_bounds_psi() {
    for t in [0.9, 0.5, 0.1, 1e-3, 1e-9, 1e-15, 1e-300] {
        let u = psi_cutoff(t);
        for k in 0..200 {
            let r2 = u * (1.0 + k as f64 * 0.05);
            assert!(
                r2.max(1.0) * exp(-0.5 * r2) <= t * (1.0 + 1e-12),
                "t {t}, r² {r2}"
            );
        }
        if t < 0.7 {
            // and not much larger than needed
            let r2 = u * (1.0 - 1e-6);
            assert!(r2.max(1.0) * exp(-0.5 * r2) > t * 0.999, "t {t}");
        }
    }
}

#[test]
fn block_hessian_forms_agree() {
    let mut rng = Lcg(3);
    let f = spread(&random_mixture(&mut rng, 12, 2, true), 4.0);
    let g = random_mixture(&mut rng, 5, 2, true);
    let (_, _, h) = eval_local(&LocalCost::new(&f, &g, 0.5, 1.0, 1e-6).unwrap(), &f);
    let dense = h.to_dense().unwrap();
    let n = 24;
    let x: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
    let mut y = vec![0.0; n];
    h.apply_add(&x, &mut y, 2.0);
    for r in 0..n {
        let want: f64 = 2.0 * (0..n).map(|c| dense[r * n + c] * x[c]).sum::<f64>();
        assert!((y[r] - want).abs() <= 1e-10 * want.abs().max(1.0));
    }
    let (indptr, indices, data) = h.to_bsr();
    assert_eq!(indptr.len(), 13);
    assert_eq!(indices.len(), h.n_stored_blocks());
    let mut rebuilt = vec![0.0; n * n];
    for a in 0..12 {
        for (e, &b) in indices[indptr[a]..indptr[a + 1]].iter().enumerate() {
            let blk = &data[(indptr[a] + e) * 4..(indptr[a] + e + 1) * 4];
            for r in 0..2 {
                for c in 0..2 {
                    rebuilt[(a * 2 + r) * n + b * 2 + c] = blk[r * 2 + c];
                }
            }
        }
    }
    assert_eq!(rebuilt, dense);
}

#[test]
fn bad_arguments_are_refused() {
    let mut rng = Lcg(1);
    let f = random_mixture(&mut rng, 3, 2, true);
    let g = random_mixture(&mut rng, 3, 3, true);
    assert!(LocalCost::new(&f, &g, 1.0, 1.0, 0.0).is_err());
    let g = random_mixture(&mut rng, 3, 2, true);
    for (a, l, t) in [(-1.0, 1.0, 0.0), (1.0, f64::NAN, 0.0), (1.0, 1.0, -1e-3)] {
        assert!(LocalCost::new(&f, &g, a, l, t).is_err());
    }
    let c = LocalCost::new(&f, &g, 1.0, 1.0, 1e-9).unwrap();
    let mut w = LocalWork::default();
    assert!(
        c.eval_into(&[0.0; 5], Derivatives::Value, &mut [], None, &mut w)
            .is_err()
    );
    assert!(
        c.eval_into(&[f64::NAN; 6], Derivatives::Value, &mut [], None, &mut w)
            .is_err()
    );
}

#[test]
fn empty_mixtures_are_costs_not_panics() {
    for (jf, jg) in [(0, 0), (0, 2), (2, 0)] {
        for d in [1, 2] {
            let mk = |j: usize| {
                let mut c = vec![0.0; j * d * d];
                for k in 0..j {
                    for i in 0..d {
                        c[k * d * d + i * d + i] = 1.0;
                    }
                }
                GaussianMixture::new(d, vec![1.0; j], vec![0.0; j * d], c).unwrap()
            };
            let (f, g) = (mk(jf), mk(jg));
            for tol in [0.0, 1e-9, 1.0] {
                let c = LocalCost::new(&f, &g, 0.5, 1.0, tol).unwrap();
                let mut grad = vec![0.0; jf * d];
                let mut h = BlockHessian::default();
                let v = c
                    .eval_into(
                        f.means(),
                        Derivatives::Hessian,
                        &mut grad,
                        Some(&mut h),
                        &mut Default::default(),
                    )
                    .unwrap();
                assert!(v.is_finite());
            }
        }
    }
}
