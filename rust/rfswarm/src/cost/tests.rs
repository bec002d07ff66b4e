//! Unit tests of the RFS cost: reference sums, finite differences, lanes against pairs, threads.

use super::*;
use crate::testing::Lcg;

pub(super) fn random_mixture(rng: &mut Lcg, j: usize, d: usize, equal: bool) -> GaussianMixture {
    let w: Vec<f64> = (0..j).map(|_| 0.2 + rng.next()).collect();
    let m: Vec<f64> = (0..j * d).map(|_| 2.0 * rng.next() - 1.0).collect();
    let mut covs = Vec::new();
    let mut base = Vec::new();
    for c in 0..j {
        if c == 0 || !equal {
            let a: Vec<f64> = (0..d * d).map(|_| rng.next() - 0.5).collect();
            base = (0..d * d)
                .map(|k| {
                    let (r, cc) = (k / d, k % d);
                    let mut v: f64 = (0..d).map(|l| a[r * d + l] * a[cc * d + l]).sum();
                    if r == cc {
                        v += 0.3;
                    }
                    v
                })
                .collect();
        }
        covs.extend_from_slice(&base);
    }
    GaussianMixture::new(d, w, m, covs).unwrap()
}

fn check_fd(f: &GaussianMixture, g: &GaussianMixture, cs: bool) {
    let cost = RfsCost::new(f, g, 0.7).unwrap();
    let eval = |m: &[f64], k| {
        if cs {
            cost.cs_divergence(m, k).unwrap()
        } else {
            cost.eval(m, k).unwrap()
        }
    };
    let m0 = f.means().to_vec();
    let full = eval(&m0, Derivatives::Hessian);
    let n = m0.len();
    let h = 1e-5;
    for k in 0..n {
        let mut mp = m0.clone();
        let mut mm = m0.clone();
        mp[k] += h;
        mm[k] -= h;
        let vp = eval(&mp, Derivatives::Gradient);
        let vm = eval(&mm, Derivatives::Gradient);
        let fd = (vp.value - vm.value) / (2.0 * h);
        assert!(
            (fd - full.grad[k]).abs() < 1e-6 * (1.0 + full.grad[k].abs()),
            "grad {k}: {fd} vs {}",
            full.grad[k]
        );
        for c in 0..n {
            let fdh = (vp.grad[c] - vm.grad[c]) / (2.0 * h);
            let an = full.hess[c * n + k];
            assert!(
                (fdh - an).abs() < 1e-5 * (1.0 + an.abs()),
                "hess {c},{k}: {fdh} vs {an}"
            );
            assert!((full.hess[c * n + k] - full.hess[k * n + c]).abs() < 1e-12 * (1.0 + an.abs()));
        }
    }
}

#[test]
fn derivatives_match_finite_differences() {
    let mut rng = Lcg(7);
    for &(jf, jg, d, eq) in &[
        (3, 2, 2, false),
        (4, 4, 6, true),
        (1, 3, 1, false),
        (3, 3, 7, false),
        (2, 5, 3, true),
    ] {
        let f = random_mixture(&mut rng, jf, d, eq);
        let g = random_mixture(&mut rng, jg, d, eq);
        check_fd(&f, &g, false);
        check_fd(&f, &g, true);
    }
}

#[test]
fn distance_to_itself_is_zero() {
    let mut rng = Lcg(3);
    for &eq in &[false, true] {
        let f = random_mixture(&mut rng, 5, 3, eq);
        let v = l2_distance(&f, &f, Derivatives::Gradient).unwrap();
        assert!(v.value.abs() < 1e-12);
        assert!(v.grad.iter().all(|g| g.abs() < 1e-12));
        let c = cs_divergence(&f, &f, Derivatives::Value).unwrap();
        assert!(c.value.abs() < 1e-12);
    }
}

#[test]
fn empty_mixtures_on_both_paths() {
    // an empty f or g, with equal (shared-factor path) and general covariances
    let mut rng = Lcg(5);
    for &eq in &[false, true] {
        let f = random_mixture(&mut rng, 4, 6, eq);
        let empty = GaussianMixture::new(6, vec![], vec![], vec![]).unwrap();
        let want = self_inner(&f).unwrap().value;
        // D(f, ∅) = ⟨f, f⟩ (the quadratic term has no pairs)
        let v = rfs_cost(&f, &empty, 0.5, Derivatives::Hessian).unwrap();
        assert!(
            (v.value - want).abs() <= 1e-12 * want,
            "{} vs {want}",
            v.value
        );
        assert_eq!(v.grad.len(), 24);
        assert_eq!(v.hess.len(), 24 * 24);
        let v = rfs_cost(&empty, &f, 0.5, Derivatives::Hessian).unwrap();
        assert!((v.value - want).abs() <= 1e-12 * want);
        assert!(v.grad.is_empty() && v.hess.is_empty());
    }
}

/// The cost by the shared-factor path, and the same numbers forced through the general path
/// (one copy of the shared factor per pair).
fn shared_and_general(f: &GaussianMixture, g: &GaussianMixture) -> (CostValue, CostValue) {
    let fast = rfs_cost(f, g, 0.3, Derivatives::Hessian).unwrap();
    let mut c = RfsCost::new(f, g, 0.3).unwrap();
    assert!(c.is_shared());
    let dd = f.dim() * f.dim();
    let (jf, jg) = (f.n_components(), g.n_components());
    let (ffi, ffl) = (c.ff.inv[..dd].to_vec(), c.ff.lognorm[0]);
    let (fgi, fgl) = (c.fg.inv[..dd].to_vec(), c.fg.lognorm[0]);
    c.ff = PairFactors {
        shared: false,
        deferred: false,
        inv: ffi.repeat(jf * (jf + 1) / 2),
        lognorm: vec![ffl; jf * (jf + 1) / 2],
    };
    c.fg = PairFactors {
        shared: false,
        deferred: false,
        inv: fgi.repeat(jf * jg),
        lognorm: vec![fgl; jf * jg],
    };
    let slow = c.eval(f.means(), Derivatives::Hessian).unwrap();
    (fast, slow)
}

/// ‖a − b‖ / ‖b‖ (2-norms).
/// The same length and the same bits, entry by entry.
fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

fn norm_rel(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>();
    let den: f64 = b.iter().map(|y| y * y).sum::<f64>();
    num.sqrt() / den.sqrt().max(1e-300)
}

#[test]
fn equal_covariance_fast_path_matches_general() {
    let mut rng = Lcg(11);
    let f = random_mixture(&mut rng, 6, 6, true);
    let g = random_mixture(&mut rng, 4, 6, true);
    // the shared path factors S⁻¹ out of the sums: same value up to summation order
    let (fast, slow) = shared_and_general(&f, &g);
    assert!((fast.value - slow.value).abs() <= 1e-13 * slow.value.abs());
    assert!(norm_rel(&fast.grad, &slow.grad) <= 1e-13);
    assert!(norm_rel(&fast.hess, &slow.hess) <= 1e-13);
}

#[test]
fn shared_path_is_accurate_far_from_the_origin() {
    // means 2²⁰ m from the origin on a 1/64 m grid: every difference m_i − m_j is exact, so the
    // general path (one S⁻¹ per pair, applied to the difference) is accurate to rounding; the
    // shared path forms S⁻¹(m − c) per component and must match it just as closely (without the
    // centroid its s = S⁻¹m_i − S⁻¹m_j would carry errors of ~ε·2²⁰ relative to the spread)
    let mut rng = Lcg(23);
    let grid = |v: f64| (v * 64.0).round() / 64.0 + 1_048_576.0;
    let shift = |m: &GaussianMixture| {
        let means: Vec<f64> = m.means().iter().map(|v| grid(*v)).collect();
        GaussianMixture::new(6, m.weights().to_vec(), means, m.covs().to_vec()).unwrap()
    };
    let f = shift(&random_mixture(&mut rng, 6, 6, true));
    let g = shift(&random_mixture(&mut rng, 4, 6, true));
    let (fast, slow) = shared_and_general(&f, &g);
    assert!((fast.value - slow.value).abs() <= 1e-13 * slow.value.abs());
    let (rg, rh) = (
        norm_rel(&fast.grad, &slow.grad),
        norm_rel(&fast.hess, &slow.hess),
    );
    assert!(rg <= 1e-12, "{rg}");
    assert!(rh <= 1e-12, "{rh}");
}

#[test]
fn pair_factorizations_in_groups_and_one_at_a_time_agree() {
    // 19 sums: two groups of eight through the lanes and a remainder of three one at a time;
    // each result must not depend on where its pair falls, and a sum that is not positive
    // definite inside a group is reported with its own index
    let mut rng = Lcg(41);
    for d in [1, 3, 6] {
        let f = random_mixture(&mut rng, 1, d, false);
        let g = random_mixture(&mut rng, 19, d, false);
        let dd = d * d;
        let (mut inv, mut ln) = (vec![0.0; 19 * dd], vec![0.0; 19]);
        factor_pairs(
            f.cov(0),
            g.covs(),
            0..19,
            d,
            &mut inv,
            &mut ln,
            has_avx2_fma(),
        )
        .unwrap();
        for j in 0..19 {
            let (mut one, mut l1) = (vec![0.0; dd], vec![0.0; 1]);
            // a range of one pair never reaches the lanes
            factor_pairs(f.cov(0), g.covs(), j..j + 1, d, &mut one, &mut l1, false).unwrap();
            assert!(
                (ln[j] - l1[0]).abs() <= 1e-12 * l1[0].abs().max(1.0),
                "d={d} j={j}"
            );
            let scale = one.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
            for t in 0..dd {
                assert!(
                    (inv[j * dd + t] - one[t]).abs() <= 1e-12 * scale,
                    "d={d} j={j}"
                );
            }
        }
        // pair 5 (inside the first group) made indefinite: P_f + P_g5 = −I
        let mut covs = g.covs().to_vec();
        for t in 0..dd {
            covs[5 * dd + t] = -f.cov(0)[t] - if t % (d + 1) == 0 { 1.0 } else { 0.0 };
        }
        for wide in [false, has_avx2_fma()] {
            let r = factor_pairs(f.cov(0), &covs, 0..19, d, &mut inv, &mut ln, wide);
            assert_eq!(r, Err(5), "d={d}");
        }
    }
}

#[test]
fn deferred_factors_match_stored_ones() {
    // `unfactored` factors each row's sums inside the evaluation; `with_self_inner` stores
    // them. Same sums, grouped into lanes differently: equal to rounding. Both families
    // general, and each one alone (the other shared); every derivative order; appended and
    // caller-buffer Hessians; the Cauchy–Schwarz divergence (which factors a deferred cost)
    let mut rng = Lcg(77);
    for (f_eq, g_eq, jf, jg) in [
        (false, false, 11, 9),
        (true, false, 10, 7),
        (false, true, 13, 3),
        (false, false, 1, 0),
    ] {
        // every d the lane rows serve (d ≤ 6: on an AVX2 CPU the Hessian comes from the
        // register kernel, `quad`), and the quadratic term alone (λ = 0)
        for (d, l2) in [
            (1, 1.0),
            (2, 1.0),
            (3, 1.0),
            (4, 0.0),
            (5, 1.0),
            (6, 1.0),
            (6, 0.0),
        ] {
            let f = random_mixture(&mut rng, jf, d, f_eq);
            let g = random_mixture(&mut rng, jg, d, g_eq);
            let stored = RfsCost::new(&f, &g, 0.6)
                .unwrap()
                .with_l2_weight(l2)
                .unwrap();
            let lazy = RfsCost::unfactored(&f, &g, 0.6, None)
                .unwrap()
                .with_l2_weight(l2)
                .unwrap();
            // (one component, or none, counts as equal covariances)
            let (fe, ge) = (f.has_equal_covariances(), g.has_equal_covariances());
            assert!(fe == f_eq || jf == 1);
            assert_eq!(lazy.ff.deferred, !fe);
            assert_eq!(lazy.fg.deferred, !(fe && ge));
            assert!(lazy.ff.inv.is_empty() || fe);
            assert_agree(&stored, &lazy, f.means(), 1e-13);
            let n = jf * d;
            let (mut grad, mut hess) = (vec![f64::NAN; n], vec![f64::NAN; n * n]);
            let v = lazy
                .eval_into(f.means(), Derivatives::Hessian, &mut grad, &mut hess)
                .unwrap();
            let a = lazy.eval(f.means(), Derivatives::Hessian).unwrap();
            assert_eq!(v.to_bits(), a.value.to_bits());
            assert!(same_bits(&hess, &a.hess));
            let cs_a = stored.cs_divergence(f.means(), Derivatives::Hessian);
            let cs_b = lazy.cs_divergence(f.means(), Derivatives::Hessian);
            if jg == 0 {
                assert!(cs_a.is_err() && cs_b.is_err());
            } else {
                let (cs_a, cs_b) = (cs_a.unwrap(), cs_b.unwrap());
                assert_eq!(cs_a.value.to_bits(), cs_b.value.to_bits());
                assert_eq!(cs_a.hess, cs_b.hess);
            }
        }
    }
}

#[cfg(feature = "parallel")]
#[test]
fn unfactored_hessian_is_the_same_on_one_thread_and_two() {
    // the unfactored rows (on an AVX2 CPU the register kernel) above the parallel threshold,
    // J_f not a multiple of the lane group, with and without g and the L2² part: the same
    // bits on a one-thread and a two-thread pool, and equal to the stored factors to rounding
    let pool = |t| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .unwrap()
    };
    let (one, two) = (pool(1), pool(2));
    let mut rng = Lcg(91);
    for (d, jf, jg, l2) in [
        (6, 93, 50, 1.0),
        (6, 130, 0, 1.0),
        (3, 101, 70, 1.0),
        (6, 90, 60, 0.0),
    ] {
        let f = random_mixture(&mut rng, jf, d, false);
        let g = random_mixture(&mut rng, jg, d, false);
        assert!(jf * (jf + jg) * 4 >= crate::par::COST_MIN_PAIRS);
        let lazy = RfsCost::unfactored(&f, &g, 0.6, None)
            .unwrap()
            .with_l2_weight(l2)
            .unwrap();
        let a = one.install(|| lazy.eval(f.means(), Derivatives::Hessian).unwrap());
        let b = two.install(|| lazy.eval(f.means(), Derivatives::Hessian).unwrap());
        let at = format!("d={d} jf={jf} jg={jg} l2={l2}");
        assert_eq!(a.value.to_bits(), b.value.to_bits(), "{at}");
        assert!(same_bits(&a.grad, &b.grad), "{at}");
        assert!(same_bits(&a.hess, &b.hess), "{at}");
        let stored = RfsCost::new(&f, &g, 0.6)
            .unwrap()
            .with_l2_weight(l2)
            .unwrap();
        let c = one.install(|| stored.eval(f.means(), Derivatives::Hessian).unwrap());
        assert!((a.value - c.value).abs() <= 1e-13 * c.value.abs(), "{at}");
        assert!(norm_rel(&a.grad, &c.grad) <= 1e-13, "{at}");
        assert!(norm_rel(&a.hess, &c.hess) <= 1e-13, "{at}");
    }
}

#[test]
fn lane_groups_refused_for_their_determinant_fall_back_one_at_a_time() {
    // covariances ~1e51 (so Π l_jj ~ 1e153 leaves the lanes' range, [`spd_inverse_lanes`]):
    // every group of the lane row and of the stored factors is redone one sum at a time,
    // with and without inverses; both must still agree (and give finite values)
    let mut rng = Lcg(19);
    let d = 6;
    let scale = |m: GaussianMixture| {
        let means: Vec<f64> = m.means().iter().map(|x| x * 3e25).collect();
        let covs: Vec<f64> = m.covs().iter().map(|x| x * 1e51).collect();
        GaussianMixture::new(d, m.weights().to_vec(), means, covs).unwrap()
    };
    let f = scale(random_mixture(&mut rng, 11, d, false));
    let g = scale(random_mixture(&mut rng, 9, d, false));
    let stored = RfsCost::new(&f, &g, 0.6).unwrap();
    let lazy = RfsCost::unfactored(&f, &g, 0.6, None).unwrap();
    let value = stored.eval(f.means(), Derivatives::Value).unwrap().value;
    assert!(value.is_finite() && value != 0.0);
    assert_agree(&stored, &lazy, f.means(), 1e-12);
}

/// `a` and `b` give the same value, gradient and Hessian at `means` to relative `tol`, at every
/// derivative order.
fn assert_agree(a: &RfsCost, b: &RfsCost, means: &[f64], tol: f64) {
    for deriv in [
        Derivatives::Value,
        Derivatives::Gradient,
        Derivatives::Hessian,
    ] {
        let (x, y) = (a.eval(means, deriv).unwrap(), b.eval(means, deriv).unwrap());
        let scale = x.value.abs().max(1e-300);
        assert!((x.value - y.value).abs() <= tol * scale, "{deriv:?}");
        assert!(norm_rel(&y.grad, &x.grad) <= tol, "{deriv:?}");
        assert!(norm_rel(&y.hess, &x.hess) <= tol, "{deriv:?}");
        assert_eq!((x.grad.len(), x.hess.len()), (y.grad.len(), y.hess.len()));
    }
}

#[test]
fn a_deferred_sum_that_is_not_positive_definite_is_reported() {
    // every input covariance is validated SPD, so a failing sum cannot be built through the
    // API; corrupt the kept copy of P_3 instead. Every order and both Hessian outputs report
    // the pair (an appended Hessian is never given a length over unwritten entries)
    let mut rng = Lcg(5);
    let (d, jf, jg) = (3, 8, 4);
    let f = random_mixture(&mut rng, jf, d, false);
    let g = random_mixture(&mut rng, jg, d, false);
    let mut c = RfsCost::unfactored(&f, &g, 0.5, None).unwrap();
    let jfp = c.lanes.as_ref().unwrap().jfp;
    for t in 0..d * d {
        let v = -5.0 * f64::from(u8::from(t % (d + 1) == 0));
        c.fc[3 * d * d + t] = v;
        c.lanes.as_mut().unwrap().fc_t[t * jfp + 3] = v;
    }
    for deriv in [
        Derivatives::Value,
        Derivatives::Gradient,
        Derivatives::Hessian,
    ] {
        match c.eval(f.means(), deriv) {
            Err(Error::NotPositiveDefinite { arg, .. }) => assert!(arg.contains("pair")),
            other => panic!("{deriv:?}: expected NotPositiveDefinite, got {other:?}"),
        }
    }
    let n = jf * d;
    let (mut grad, mut hess) = (vec![0.0; n], vec![0.0; n * n]);
    assert!(
        c.eval_into(f.means(), Derivatives::Hessian, &mut grad, &mut hess)
            .is_err()
    );
    assert!(c.cs_divergence(f.means(), Derivatives::Value).is_err());
}

#[test]
fn every_hessian_entry_is_written() {
    // `eval` appends block rows without zeroing and `eval_into` may get a reused buffer: a
    // NaN-filled buffer must come back NaN-free and equal, bit for bit, to the appended one,
    // on every path (shared, stored, unfactored lanes), with and without the L2² part, with
    // and without g, d = 1..7 (7: the generic kernel), J below and across a lane group
    let mut rng = Lcg(31);
    for d in [1, 2, 3, 6, 7] {
        for equal in [true, false] {
            for (jf, jg, lam) in [(5, 3, 1.0), (5, 3, 0.0), (5, 0, 1.0), (11, 9, 1.0)] {
                let f = random_mixture(&mut rng, jf, d, equal);
                let g = random_mixture(&mut rng, jg, d, equal);
                for lazy in [false, true] {
                    let c = if lazy {
                        RfsCost::unfactored(&f, &g, 0.4, None)
                    } else {
                        RfsCost::new(&f, &g, 0.4)
                    }
                    .unwrap()
                    .with_l2_weight(lam)
                    .unwrap();
                    let appended = c.eval(f.means(), Derivatives::Hessian).unwrap();
                    let n = jf * d;
                    let (mut grad, mut hess) = (vec![f64::NAN; n], vec![f64::NAN; n * n]);
                    let v = c
                        .eval_into(f.means(), Derivatives::Hessian, &mut grad, &mut hess)
                        .unwrap();
                    let at = format!("d={d} equal={equal} jf={jf} jg={jg} lazy={lazy}");
                    assert!(hess.iter().all(|x| !x.is_nan()), "{at}");
                    assert_eq!(v.to_bits(), appended.value.to_bits());
                    assert_eq!(hess.len(), appended.hess.len());
                    for (a, b) in hess.iter().zip(&appended.hess) {
                        assert_eq!(a.to_bits(), b.to_bits(), "{at}");
                    }
                    assert_eq!(grad, appended.grad);
                }
            }
        }
    }
}

#[test]
fn bad_inputs() {
    let mut rng = Lcg(5);
    let f = random_mixture(&mut rng, 2, 2, false);
    let g = random_mixture(&mut rng, 2, 3, false);
    assert!(rfs_cost(&f, &g, 0.0, Derivatives::Value).is_err());
    assert!(rfs_cost(&f, &f, -1.0, Derivatives::Value).is_err());
    assert!(rfs_cost(&f, &f, f64::NAN, Derivatives::Value).is_err());
    let c = RfsCost::new(&f, &f, 0.0).unwrap();
    assert!(c.eval(&[0.0; 3], Derivatives::Value).is_err());
    assert!(c.eval(&[f64::NAN; 4], Derivatives::Value).is_err());
    let empty = GaussianMixture::new(2, vec![], vec![], vec![]).unwrap();
    assert!(cs_divergence(&empty, &f, Derivatives::Value).is_err());
    let v = rfs_cost(&empty, &f, 1.0, Derivatives::Hessian).unwrap();
    assert!(v.grad.is_empty() && v.hess.is_empty() && v.value > 0.0);
}

#[test]
fn magnitudes_that_overflow_are_an_error_not_nan() {
    let mut rng = Lcg(23);
    let f = random_mixture(&mut rng, 5, 3, false);
    let g = random_mixture(&mut rng, 4, 3, false);
    let big = GaussianMixture::new(
        3,
        f.weights().to_vec(),
        f.means().iter().map(|m| m * 1e155).collect(),
        f.covs().to_vec(),
    )
    .unwrap();
    let heavy = GaussianMixture::new(
        3,
        f.weights().iter().map(|w| w * 1e300).collect(),
        f.means().to_vec(),
        f.covs().to_vec(),
    )
    .unwrap();
    for deriv in [
        Derivatives::Value,
        Derivatives::Gradient,
        Derivatives::Hessian,
    ] {
        for (a, b) in [(&big, &g), (&heavy, &g)] {
            let r = rfs_cost(a, b, 0.5, deriv);
            assert!(
                matches!(r, Err(Error::InvalidValue { .. })),
                "{deriv:?}: {r:?}"
            );
        }
        // the same problem at ordinary magnitudes is finite
        let v = rfs_cost(&f, &g, 0.5, deriv).unwrap();
        assert!(v.value.is_finite() && v.grad.iter().chain(&v.hess).all(|h| h.is_finite()));
    }
}
