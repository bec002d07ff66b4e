//! Unit tests of the GM-PHD filter: closed forms, tree versus full scans, lane and selection kernels bit for bit.

use super::*;
use crate::testing::{Lcg, eye};

fn cv_model(clutter_birth: bool) -> PhdModel {
    // 1-D constant velocity, position measured
    let f = vec![1.0, 1.0, 0.0, 1.0];
    let q = vec![0.25, 0.5, 0.5, 1.0]; // singular PSD
    let birth = if clutter_birth {
        GaussianMixture::new(2, vec![0.1], vec![0.0, 0.0], eye(2, 100.0)).unwrap()
    } else {
        GaussianMixture::new(2, vec![], vec![], vec![]).unwrap()
    };
    PhdModel::new(
        2,
        1,
        f,
        q,
        vec![1.0, 0.0],
        vec![1.0],
        0.99,
        0.9,
        birth,
        vec![],
    )
    .unwrap()
}

#[test]
fn single_target_single_measurement_closed_form() {
    let model = cv_model(false);
    let prior = GaussianMixture::new(2, vec![1.0], vec![0.0, 1.0], eye(2, 1.0)).unwrap();
    let pred = predict(&prior, &model).unwrap();
    assert_eq!(pred.n_components(), 1);
    assert!((pred.weights()[0] - 0.99).abs() < 1e-15);
    assert_eq!(pred.mean(0), &[1.0, 1.0]);
    // P = F I Fᵀ + Q = [[2,1],[1,1]] + Q
    assert_eq!(pred.cov(0), &[2.25, 1.5, 1.5, 2.0]);
    let kappa = 0.01;
    let up = update(
        &pred,
        &model,
        &[1.5],
        Clutter::Constant(kappa),
        UpdateOptions::default(),
    )
    .unwrap()
    .intensity;
    assert_eq!(up.n_components(), 2);
    let s: f64 = 2.25 + 1.0;
    let qz = (-0.5 * 0.25 / s).exp() / (2.0 * core::f64::consts::PI * s).sqrt();
    let num = 0.9 * 0.99 * qz;
    assert!((up.weights()[0] - 0.1 * 0.99).abs() < 1e-15);
    assert!((up.weights()[1] - num / (kappa + num)).abs() < 1e-14);
    let k0 = 2.25 / s;
    assert!((up.mean(1)[0] - (1.0 + k0 * 0.5)).abs() < 1e-14);
    assert!((up.cov(1)[0] - (2.25 - k0 * 2.25)).abs() < 1e-13);
}

#[test]
fn gating_tree_equals_plain() {
    // many components on a line and many measurements: tree path vs a wide-gate plain path
    let model = cv_model(true);
    let n = 120;
    let w = vec![0.7; n];
    let means: Vec<f64> = (0..n).flat_map(|i| [i as f64 * 3.0, 0.0]).collect();
    let covs: Vec<f64> = (0..n).flat_map(|_| eye(2, 1.0)).collect();
    let pred = GaussianMixture::new(2, w, means, covs).unwrap();
    let z: Vec<f64> = (0..80).map(|l| l as f64 * 4.4 + 0.3).collect();
    let opts = UpdateOptions {
        gate_probability: Some(0.999),
        prune_threshold: None,
    };
    let tree = update(&pred, &model, &z, Clutter::Constant(1e-3), opts).unwrap();
    assert!(n * 80 >= TREE_GATE_MIN_PAIRS);
    // plain path, forced: call the plain pair builder directly
    let gamma = chi2_quantile(0.999, 1).unwrap();
    let mut prep = Prepared::default();
    prepare(&pred, &model, gamma, &mut prep).unwrap();
    let kappa = |_: usize| 1e-3;
    // one pair set reused across calls, as a filter does (stale scratch must not leak)
    let mut b = PairSet::default();
    for pr in [None, Some(1e-5), None] {
        let mut a = PairSet::default();
        a.gather::<1>(&prep, &z, gamma, &kappa, pr, false, true);
        b.gather::<1>(&prep, &z, gamma, &kappa, pr, true, true);
        assert_eq!(
            (&a.start, &a.pairs, &a.dropped),
            (&b.start, &b.pairs, &b.dropped)
        );
        assert!(a.pairs.len() > n / 2);
    }
    assert!(tree.intensity.n_components() > n);
}

#[test]
fn filter_scan_equals_the_free_functions() {
    // the filter's fused update → merge (covariances by id, factors on demand) and its
    // reused buffers give exactly update, merge and cap done one after the other
    let model = cv_model(true);
    let n = 150;
    let w: Vec<f64> = (0..n)
        .map(|i| 0.3 + 0.5 * ((i * 7 % 11) as f64 / 11.0))
        .collect();
    let means: Vec<f64> = (0..n)
        .flat_map(|i| [(i / 2) as f64 * 2.5 + 0.1 * (i % 2) as f64, 0.2])
        .collect();
    let covs: Vec<f64> = (0..n).flat_map(|i| eye(2, 0.5 + (i % 3) as f64)).collect();
    let prior = GaussianMixture::new(2, w, means, covs).unwrap();
    let mut filt = GmPhdFilter::new(model.clone(), 1e-5, 4.0, 60, Some(0.999), None).unwrap();
    for scan in 0..3 {
        let z: Vec<f64> = (0..90)
            .map(|l| l as f64 * 2.1 + 0.3 * scan as f64)
            .collect();
        filt.set_intensity(prior.clone()).unwrap();
        filt.update(&z, Clutter::Constant(1e-3), true).unwrap();
        let opts = UpdateOptions {
            gate_probability: Some(0.999),
            prune_threshold: Some(1e-5),
        };
        let up = update(&prior, &model, &z, Clutter::Constant(1e-3), opts).unwrap();
        let merged = merge(&up.intensity, 4.0).unwrap();
        assert!(merged.n_components() < up.intensity.n_components());
        let (capped, dropped) = cap(&merged, 60);
        assert!(dropped > 0.0);
        assert_eq!(filt.intensity(), &capped);
        assert_eq!(filt.pruned_weight(), up.pruned_weight + dropped);
        // without reduction: the materialized update
        filt.set_intensity(prior.clone()).unwrap();
        filt.update(&z, Clutter::Constant(1e-3), false).unwrap();
        let plain = update(
            &prior,
            &model,
            &z,
            Clutter::Constant(1e-3),
            UpdateOptions {
                gate_probability: Some(0.999),
                prune_threshold: None,
            },
        )
        .unwrap();
        assert_eq!(filt.intensity(), &plain.intensity);
    }
}

#[test]
fn a_failed_step_leaves_the_intensity_as_it_was() {
    let model = cv_model(true);
    let prior = GaussianMixture::new(
        2,
        vec![0.7, 1.2],
        vec![0.0, 0.1, 3.0, -0.2],
        [eye(2, 1.0), eye(2, 2.0)].concat(),
    )
    .unwrap();
    let mut filt = GmPhdFilter::new(model, 1e-5, 4.0, 60, None, Some(prior.clone())).unwrap();
    // a NaN measurement, then clutter of the wrong length
    assert!(
        filt.step(&[1.0, f64::NAN], Clutter::Constant(1e-3))
            .is_err()
    );
    assert_eq!(filt.intensity(), &prior);
    assert!(
        filt.step(&[1.0, 2.0], Clutter::PerMeasurement(&[1e-3]))
            .is_err()
    );
    assert_eq!(filt.intensity(), &prior);
    // and a good step afterwards is the step from that prior
    filt.step(&[1.0, 2.0], Clutter::Constant(1e-3)).unwrap();
    let mut fresh = GmPhdFilter::new(cv_model(true), 1e-5, 4.0, 60, None, Some(prior)).unwrap();
    fresh.step(&[1.0, 2.0], Clutter::Constant(1e-3)).unwrap();
    assert_eq!(filt.intensity(), fresh.intensity());
}

#[test]
fn heaviest_first_is_the_stable_descending_sort() {
    let w = [
        0.5,
        2.0,
        0.0,
        0.5,
        1e-300,
        2.0,
        -0.0,
        7.0,
        0.5,
        f64::MIN_POSITIVE,
        1e300,
    ];
    let mut want: Vec<usize> = (0..w.len()).collect();
    want.sort_by(|&a, &b| w[b].total_cmp(&w[a]));
    let (mut keys, mut order) = (Vec::new(), Vec::new());
    heaviest_first(&w, &mut keys, &mut order);
    assert_eq!(order, want);
    assert_eq!(&order[..3], &[10, 7, 1]);
}

#[test]
fn merge_tree_equals_plain() {
    let d = 2;
    let n = 300;
    let mut s = Lcg(11);
    let mut rnd = || s.next();
    let w: Vec<f64> = (0..n).map(|_| rnd()).collect();
    let means: Vec<f64> = (0..n * d).map(|_| rnd() * 40.0).collect();
    let covs: Vec<f64> = (0..n)
        .flat_map(|_| {
            let a = 0.2 + rnd() * 3.0;
            let b = 0.2 + rnd() * 3.0;
            let c = (rnd() - 0.5) * (a * b).sqrt();
            [a, c, c, b]
        })
        .collect();
    let mix = GaussianMixture::new(d, w, means, covs).unwrap();
    let fast = merge(&mix, 4.0).unwrap();
    // plain: threshold given as finite but n forced below the tree size by merging in pieces
    // is not equivalent; instead compare with an explicit O(n²) implementation
    let plain = merge_plain(&mix, 4.0);
    assert_eq!(fast, plain);
    assert!(fast.n_components() < n);
}

/// Components in clusters (so that groups form) with SPD covariances `S (L Lᵀ + 0.2 I) S`; the
/// coordinates `wide` spread 20× wider than the others (the tree's subspace), and `S` is
/// `scale[0]` along them and `scale[1]` along the others, so that a tree on the wrong
/// coordinates (covariances narrower along the wide ones) or with the reach of the wrong block
/// (wider) misses candidates.
fn clustered_mixture(
    d: usize,
    n: usize,
    seed: u64,
    wide: &[usize],
    scale: [f64; 2],
) -> GaussianMixture {
    let mut s = Lcg(seed);
    let mut rnd = || s.next();
    let centres: Vec<f64> = (0..40 * d)
        .map(|k| (rnd() - 0.5) * if wide.contains(&(k % d)) { 200.0 } else { 10.0 })
        .collect();
    let w: Vec<f64> = (0..n).map(|_| rnd()).collect();
    let mut means = Vec::new();
    let mut covs = Vec::new();
    for _ in 0..n {
        let c = ((rnd() * 40.0) as usize).min(39);
        means.extend((0..d).map(|a| centres[c * d + a] + (rnd() - 0.5) * 1.5));
        let l: Vec<f64> = (0..d * d)
            .map(|k| if k % d <= k / d { rnd() - 0.3 } else { 0.0 })
            .collect();
        let sc = |a: usize| {
            if wide.contains(&a) {
                scale[0]
            } else {
                scale[1]
            }
        };
        for a in 0..d {
            for b in 0..d {
                let v: f64 = (0..d).map(|t| l[a * d + t] * l[b * d + t]).sum();
                covs.push(sc(a) * sc(b) * (v + if a == b { 0.2 } else { 0.0 }));
            }
        }
    }
    GaussianMixture::new(d, w, means, covs).unwrap()
}

#[test]
fn merge_tree_on_a_subspace_equals_plain() {
    // d > 3: the tree indexes three of the coordinates; d = 3: all of them. The wide
    // coordinates first, then interleaved (a constant-velocity state stored as
    // (v_x, x, v_y, y, v_z, z)), then in no pattern
    let (narrow, wide_cov, iso) = ([0.6, 1.6], [1.6, 0.6], [1.0, 1.0]);
    let cases: [(usize, u64, &[usize], [f64; 2]); 9] = [
        (3, 5, &[0, 1, 2], iso),
        (4, 6, &[0, 1, 2], iso),
        (6, 7, &[0, 1, 2], iso),
        (6, 8, &[0, 1, 2], narrow),
        (6, 10, &[1, 3, 5], narrow),
        (6, 13, &[1, 3, 5], wide_cov),
        (6, 12, &[0, 4, 5], narrow),
        (4, 11, &[0, 2, 3], narrow),
        (4, 14, &[0, 2, 3], wide_cov),
    ];
    for (d, seed, wide, scale) in cases {
        let mix = clustered_mixture(d, 400, seed, wide, scale);
        let fast = merge(&mix, 4.0).unwrap();
        assert_eq!(fast, merge_plain(&mix, 4.0), "d = {d}, wide {wide:?}");
        assert!(
            fast.n_components() < 300,
            "d = {d}: {} of 400, too few merges to test",
            fast.n_components()
        );
    }
}

#[test]
fn sparse_and_selection_kernels_have_the_dense_bits() {
    // congruence with F's zeros skipped, and the update records of a selection H read
    // instead of multiplied, against the dense kernels: equal bit for bit
    let (dx, dz) = (6usize, 3usize);
    let mix = clustered_mixture(dx, 50, 9, &[0, 1, 2], [1.0, 1.0]);
    let mut f = eye(dx, 1.0);
    for a in 0..3 {
        f[a * dx + a + 3] = 0.7;
    }
    f[5 * dx + 1] = -0.3;
    let nz = RowNonzeros::of(&f, dx);
    let q = mix.cov(3).to_vec();
    let mut h = vec![0.0; dz * dx];
    let sel = [4usize, 0, 2];
    for (a, &c) in sel.iter().enumerate() {
        h[a * dx + c] = 1.0;
    }
    assert_eq!(selection_of(&h, dz, dx), Some(sel.to_vec()));
    let mut h2 = h.clone();
    h2[1] = 2.0;
    assert_eq!(selection_of(&h2, dz, dx), None);
    let r = vec![4.0, 0.5, 0.1, 0.5, 3.0, 0.2, 0.1, 0.2, 5.0];
    for i in 0..mix.n_components() {
        let (m, p) = (mix.mean(i), mix.cov(i));
        let (mut dense, mut sparse, mut tmp) = (vec![0.0; 36], vec![0.0; 36], vec![0.0; 36]);
        congruence::<6>(&f, p, &q, &mut dense, &mut tmp, dx);
        congruence_sparse::<6>(&nz, p, &q, &mut sparse, &mut tmp, dx);
        assert_eq!(bits(&dense), bits(&sparse), "congruence, component {i}");
        congruence_sparse::<0>(&nz, p, &q, &mut sparse, &mut tmp, dx);
        assert_eq!(
            bits(&dense),
            bits(&sparse),
            "congruence (any d), component {i}"
        );
        let hl = Prepared::hot_len(dz);
        let cl = Prepared::cold_len(dx, dz);
        let mut sc = vec![0.0; 4 * dx * dx + 3 * dx * dz + 2 * dz * dz];
        let (mut hot_a, mut cold_a) = (vec![0.0; hl], vec![0.0; cl]);
        let (mut hot_b, mut cold_b) = (vec![0.0; hl], vec![0.0; cl]);
        let wpd = 0.3 + i as f64 * 0.01;
        assert!(prepare_one::<6, 3>(
            DenseH(&h),
            &r,
            m,
            p,
            wpd,
            11.3,
            &mut hot_a,
            &mut cold_a,
            &mut sc,
            dx,
            dz
        ));
        assert!(prepare_one::<6, 3>(
            SelectionH(&sel),
            &r,
            m,
            p,
            wpd,
            11.3,
            &mut hot_b,
            &mut cold_b,
            &mut sc,
            dx,
            dz
        ));
        assert_eq!(bits(&hot_a), bits(&hot_b), "hot record, component {i}");
        assert_eq!(bits(&cold_a), bits(&cold_b), "cold record, component {i}");
    }
    // four at a time in vector lanes (the AVX2 build where the CPU has it), against the
    // one-by-one records; then a lane whose S is not positive definite is reported
    let (hl, cl) = (Prepared::hot_len(dz), Prepared::cold_len(dx, dz));
    let mut sc = vec![0.0; 4 * dx * dx + 3 * dx * dz + 2 * dz * dz];
    for i0 in (0..mix.n_components() - 3).step_by(3) {
        let m4: [&[f64]; LANES] = core::array::from_fn(|l| mix.mean(i0 + l));
        let p4: [&[f64]; LANES] = core::array::from_fn(|l| mix.cov(i0 + l));
        let w4: [f64; LANES] = core::array::from_fn(|l| [0.7, 0.0, 1e-300, 3.0][l]);
        let (mut hot4, mut cold4) = (vec![0.0; LANES * hl], vec![0.0; LANES * cl]);
        let quad = Quad {
            sel: &sel,
            r: &r,
            m: m4,
            p: p4,
            wpd: w4,
            gamma: 11.3,
        };
        prepare4::<6, 3>(&quad, &mut hot4, &mut cold4).unwrap();
        for l in 0..LANES {
            let (mut hot1, mut cold1) = (vec![0.0; hl], vec![0.0; cl]);
            assert!(prepare_one::<6, 3>(
                SelectionH(&sel),
                &r,
                m4[l],
                p4[l],
                w4[l],
                11.3,
                &mut hot1,
                &mut cold1,
                &mut sc,
                dx,
                dz
            ));
            assert_eq!(
                bits(&hot4[l * hl..(l + 1) * hl]),
                bits(&hot1),
                "lane {l} of {i0}"
            );
            assert_eq!(
                bits(&cold4[l * cl..(l + 1) * cl]),
                bits(&cold1),
                "lane {l} of {i0}"
            );
        }
    }
    let mut bad = mix.cov(2).to_vec();
    for a in 0..dx {
        for b in 0..dx {
            bad[a * dx + b] = if a == b && a == sel[1] { -9.0 } else { 0.0 };
        }
    }
    let m4: [&[f64]; LANES] = core::array::from_fn(|l| mix.mean(l));
    let p4: [&[f64]; LANES] = [mix.cov(0), mix.cov(1), &bad, &bad];
    let (mut hot4, mut cold4) = (vec![0.0; LANES * hl], vec![0.0; LANES * cl]);
    let quad = Quad {
        sel: &sel,
        r: &r,
        m: m4,
        p: p4,
        wpd: [1.0; LANES],
        gamma: 11.3,
    };
    let got = prepare4::<6, 3>(&quad, &mut hot4, &mut cold4);
    assert_eq!(got, Err(2));
}

/// The bit patterns of `v`, for the bitwise comparisons of the specialized kernels.
fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// A model with a selection `H` (rows `sel`) and the spawn terms `spawn`, and the dense model
/// with the same `H` whose selection is forgotten (the one-by-one dense update records).
fn selection_models(
    dx: usize,
    dz: usize,
    sel: &[usize],
    spawn: Vec<SpawnTerm>,
) -> (PhdModel, PhdModel) {
    let mut f = eye(dx, 1.0);
    for a in 0..dx / 2 {
        f[a * dx + a + dx / 2] = 0.7;
    }
    let mut h = vec![0.0; dz * dx];
    for (a, &c) in sel.iter().enumerate() {
        h[a * dx + c] = 1.0;
    }
    let mut r = eye(dz, 3.0);
    for a in 0..dz {
        for b in 0..dz {
            if a != b {
                r[a * dz + b] = 0.4;
            }
        }
    }
    let birth = GaussianMixture::new(dx, vec![], vec![], vec![]).unwrap();
    let m = PhdModel::new(dx, dz, f, eye(dx, 0.1), h, r, 0.99, 0.9, birth, spawn).unwrap();
    assert_eq!(m.h_sel.as_deref(), Some(sel));
    let mut dense = m.clone();
    dense.h_sel = None;
    (m, dense)
}

#[test]
fn lanes_and_whole_update_records_have_the_one_by_one_bits() {
    // every size with a lane build, and every remainder of four (13 components)
    for (dx, dz, sel) in [
        (6usize, 3usize, &[4usize, 0, 2][..]),
        (4, 2, &[3, 1][..]),
        (2, 1, &[1][..]),
    ] {
        let mix = clustered_mixture(dx, 13, 20 + dx as u64, &[0], [1.0, 1.0]);
        let (model, dense) = selection_models(dx, dz, sel, vec![]);
        for gamma in [11.3, f64::INFINITY] {
            let (mut a, mut b) = (Prepared::default(), Prepared::default());
            prepare(&mix, &model, gamma, &mut a).unwrap();
            prepare(&mix, &dense, gamma, &mut b).unwrap();
            assert_eq!(bits(&a.hot), bits(&b.hot), "hot, ({dx}, {dz}), γ = {gamma}");
            assert_eq!(
                bits(&a.cold),
                bits(&b.cold),
                "cold, ({dx}, {dz}), γ = {gamma}"
            );
        }
        // the portable lanes against the dispatched ones (the AVX2 build where the CPU
        // has it)
        let (hl, cl) = (Prepared::hot_len(dz), Prepared::cold_len(dx, dz));
        let m4: [&[f64]; LANES] = core::array::from_fn(|l| mix.mean(l + 1));
        let p4: [&[f64]; LANES] = core::array::from_fn(|l| mix.cov(l + 1));
        let w4 = [0.7, 0.0, 1e-300, 3.0];
        let (mut h1, mut c1) = (vec![0.0; LANES * hl], vec![0.0; LANES * cl]);
        let (mut h2, mut c2) = (vec![0.0; LANES * hl], vec![0.0; LANES * cl]);
        let q = &Quad {
            sel,
            r: &model.r,
            m: m4,
            p: p4,
            wpd: w4,
            gamma: 11.3,
        };
        let run = |h: &mut [f64], c: &mut [f64], portable: bool| match (dx, dz, portable) {
            (6, 3, true) => prepare4_sel::<6, 3>(q, h, c),
            (6, 3, false) => prepare4::<6, 3>(q, h, c),
            (4, 2, true) => prepare4_sel::<4, 2>(q, h, c),
            (4, 2, false) => prepare4::<4, 2>(q, h, c),
            (2, 1, true) => prepare4_sel::<2, 1>(q, h, c),
            _ => prepare4::<2, 1>(q, h, c),
        };
        run(&mut h1, &mut c1, true).unwrap();
        run(&mut h2, &mut c2, false).unwrap();
        assert_eq!(bits(&h1), bits(&h2), "portable lanes, ({dx}, {dz})");
        assert_eq!(bits(&c1), bits(&c2), "portable lanes, ({dx}, {dz})");
    }
}

#[test]
fn the_lowest_failing_component_is_reported_with_lanes_or_without() {
    // components 2 and 3 have S not positive definite, 3 at the first Cholesky column and 2
    // only at the third: the lanes stop at column 0 with lane 3, the filter reports 2
    let (dx, dz, sel) = (6usize, 3usize, [4usize, 0, 2]);
    let (model, dense) = selection_models(dx, dz, &sel, vec![]);
    let good = clustered_mixture(dx, 8, 31, &[0], [1.0, 1.0]);
    let mut covs = good.covs().to_vec();
    for (k, bad_row) in [(2usize, sel[2]), (3, sel[0])] {
        let c = &mut covs[k * dx * dx..(k + 1) * dx * dx];
        c.fill(0.0);
        for a in 0..dx {
            c[a * dx + a] = if a == bad_row { -9.0 } else { 1.0 };
        }
    }
    let mix = GaussianMixture::from_parts_unchecked(
        dx,
        good.weights().to_vec(),
        good.means().to_vec(),
        covs,
    );
    for m in [&model, &dense] {
        match prepare(&mix, m, 11.3, &mut Prepared::default()) {
            Err(Error::NotPositiveDefinite { index, .. }) => assert_eq!(index, 2),
            other => panic!("expected component 2 not positive definite, got {other:?}"),
        }
    }
}

#[test]
fn predicted_means_and_covariances_have_the_dense_bits() {
    // the prediction skips F's zeros; against the dense sums in column order, with a spawn
    // term whose offset has a −0.0 (the model stores +0.0) and negative and zero means
    let dx = 6;
    let mut fs = eye(dx, 0.9);
    fs[5] = -0.2;
    let spawn = SpawnTerm {
        weight: 0.05,
        f: fs.clone(),
        d: vec![-0.0, 1.5, -0.0, 0.0, -2.0, -0.0],
        q: eye(dx, 0.3),
    };
    let (model, _) = selection_models(dx, 3, &[0, 1, 2], vec![spawn.clone()]);
    let base = clustered_mixture(dx, 9, 41, &[0], [1.0, 1.0]);
    let mut means = base.means().to_vec();
    // signed zeros: a skipped `0·1.0` is +0.0 where the kept `0.9·(−0.0)` is −0.0
    means[..dx].copy_from_slice(&[-0.0, 1.0, -0.0, 0.5, -0.0, -0.0]);
    for v in &mut means[dx..2 * dx] {
        *v = -v.abs();
    }
    let prior =
        GaussianMixture::new(dx, base.weights().to_vec(), means, base.covs().to_vec()).unwrap();
    let pred = predict(&prior, &model).unwrap();
    let j = prior.n_components();
    let zero_d: Vec<f64> = spawn.d.iter().map(|v| v + 0.0).collect();
    for (b, (fm, off, q)) in [
        (&fs[..], Some(&zero_d[..]), &spawn.q[..]),
        (&model.f[..], None, &model.q[..]),
    ]
    .into_iter()
    .enumerate()
    {
        for i in 0..j {
            let mi = prior.mean(i);
            let want: Vec<f64> = (0..dx)
                .map(|r| {
                    let mut s = off.map_or(0.0, |o| o[r]);
                    for c in 0..dx {
                        s += fm[r * dx + c] * mi[c];
                    }
                    s
                })
                .collect();
            let k = b * j + i;
            assert_eq!(
                bits(pred.mean(k)),
                bits(&want),
                "mean, term {b}, component {i}"
            );
            let (mut p, mut tmp) = (vec![0.0; dx * dx], vec![0.0; dx * dx]);
            congruence::<6>(fm, prior.cov(i), q, &mut p, &mut tmp, dx);
            assert_eq!(bits(pred.cov(k)), bits(&p), "cov, term {b}, component {i}");
        }
    }
}

fn merge_plain(mix: &GaussianMixture, u: f64) -> GaussianMixture {
    let d = mix.dim();
    let n = mix.n_components();
    let wts = mix.weights();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| wts[b].total_cmp(&wts[a]));
    let mut removed = vec![false; n];
    let (mut wo, mut mo, mut po) = (vec![], vec![], vec![]);
    for &j in &order {
        if removed[j] {
            continue;
        }
        let group: Vec<usize> = (0..n)
            .filter(|&i| !removed[i])
            .filter(|&i| {
                let pi = nalgebra::DMatrix::from_row_slice(d, d, mix.cov(i));
                let e = nalgebra::DVector::from_iterator(
                    d,
                    (0..d).map(|a| mix.mean(i)[a] - mix.mean(j)[a]),
                );
                let l = pi.cholesky().unwrap();
                let y = l.l().solve_lower_triangular(&e).unwrap();
                y.norm_squared() <= u || i == j
            })
            .collect();
        let sub = select(mix, &group);
        // the fast path's arithmetic on the group (same order) via a single-group merge
        let one = merge(&sub, f64::INFINITY).unwrap();
        for &i in &group {
            removed[i] = true;
        }
        wo.push(one.weights()[0]);
        mo.extend_from_slice(one.mean(0));
        po.extend_from_slice(one.cov(0));
    }
    GaussianMixture::from_parts_unchecked(d, wo, mo, po)
}

#[test]
fn extract_caps_the_copies_and_clutter_density_must_be_finite() {
    let mix = GaussianMixture::new(1, vec![1e10, 2.0], vec![0.0, 1.0], vec![1.0; 2]).unwrap();
    let x = extract(&mix);
    assert_eq!(x.len(), EXTRACT_MAX_COPIES + 2);
    assert_eq!(&x[EXTRACT_MAX_COPIES..], &[1.0, 1.0]);
    assert!(uniform_clutter(1.0, &[0.0, 0.0], &[1e-200, 1e-200]).is_err());
    assert!(uniform_clutter(1.0, &[-1e300, -1e300], &[1e300, 1e300]).is_err());
    assert_eq!(uniform_clutter(2.0, &[0.0, 0.0], &[1.0, 4.0]).unwrap(), 0.5);
}

#[test]
fn extract_rounds_half_up() {
    let mix = GaussianMixture::new(
        1,
        vec![0.5, 0.51, 1.5, 2.49],
        vec![0.0, 1.0, 2.0, 3.0],
        vec![1.0; 4],
    )
    .unwrap();
    assert_eq!(extract(&mix), vec![1.0, 2.0, 2.0, 3.0, 3.0]);
}

#[test]
fn bad_input_is_an_error() {
    let model = cv_model(true);
    let pred = predict(
        &GaussianMixture::new(2, vec![], vec![], vec![]).unwrap(),
        &model,
    )
    .unwrap();
    let opts = UpdateOptions::default();
    for (z, clutter) in [
        (f64::NAN, Clutter::Constant(1.0)),
        (1.0, Clutter::Constant(-1.0)),
        (1.0, Clutter::PerMeasurement(&[])),
    ] {
        assert!(update(&pred, &model, &[z], clutter, opts).is_err());
    }
    let e = PhdModel::new(
        2,
        1,
        vec![1.0; 4],
        vec![1.0, 0.0, 0.0, -1.0],
        vec![1.0, 0.0],
        vec![1.0],
        0.9,
        0.9,
        pred.clone(),
        vec![],
    );
    assert!(matches!(e, Err(Error::InvalidValue { .. })));
    let e = PhdModel::new(
        2,
        1,
        vec![1.0; 4],
        eye(2, 1.0),
        vec![1.0, 0.0],
        vec![1.0],
        0.9,
        1.5,
        pred,
        vec![],
    );
    assert!(e.is_err());
    // empty scan and empty intensity work
    let empty = GaussianMixture::new(2, vec![], vec![], vec![]).unwrap();
    let up = update(
        &empty,
        &model,
        &[],
        Clutter::Constant(1.0),
        UpdateOptions::default(),
    )
    .unwrap();
    assert_eq!(up.intensity.n_components(), 0);
}
