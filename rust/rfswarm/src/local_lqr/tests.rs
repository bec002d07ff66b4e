use super::*;
use crate::testing::Lcg;

fn cw() -> (Mat<f64>, Mat<f64>) {
    let (a, b) = crate::dynamics::cw_discrete(1.1e-3, 10.0).unwrap();
    (
        Mat::from_fn(6, 6, |i, j| a[i][j]),
        Mat::from_fn(6, 3, |i, j| b[i][j]),
    )
}

/// A random symmetric d×d block `M Mᵀ · s + shift·I` (PSD for shift ≥ 0).
fn spd(rng: &mut Lcg, d: usize, s: f64, shift: f64) -> Vec<f64> {
    let m = rng.vec(d * d, -1.0, 1.0);
    let mut out = vec![0.0; d * d];
    for i in 0..d {
        for j in 0..d {
            out[i * d + j] = s * (0..d).map(|k| m[i * d + k] * m[j * d + k]).sum::<f64>();
        }
        out[i * d + i] += shift;
    }
    out
}

/// A chain of n agents, each coupled to the next `reach`, from PSD (or, with `indefinite`,
/// partly indefinite) pair terms and PSD single terms.
fn chain(rng: &mut Lcg, n: usize, reach: usize, indefinite: bool) -> SymBlocks {
    let d = 6;
    let dd = d * d;
    let mut h = SymBlocks {
        n,
        d,
        diag: vec![0.0; n * dd],
        pairs: Vec::new(),
        upper: Vec::new(),
    };
    for a in 0..n {
        let s = spd(rng, d, 1.0, 0.5);
        for k in 0..dd {
            h.diag[a * dd + k] += s[k];
        }
        for b in a + 1..(a + 1 + reach).min(n) {
            let c = spd(rng, d, 0.3, if indefinite { -0.4 } else { 0.0 });
            h.pairs.push([a as u32, b as u32]);
            h.upper.extend(c.iter().map(|v| -v));
            for k in 0..dd {
                h.diag[a * dd + k] += c[k];
                h.diag[b * dd + k] += c[k];
            }
        }
    }
    h
}

fn dense(h: &SymBlocks) -> Mat<f64> {
    let nd = h.n * h.d;
    let mut out = Vec::new();
    let rows: Vec<u32> = (0..h.n as u32).collect();
    h.principal(&rows, &h.adjacency(), &mut out);
    Mat::from_fn(nd, nd, |i, j| out[i * nd + j])
}

fn kron_eye(n: usize, m: MatRef<'_, f64>) -> Mat<f64> {
    let (r, c) = (m.nrows(), m.ncols());
    Mat::from_fn(n * r, n * c, |i, j| {
        if i / r == j / c {
            m[(i % r, j % c)]
        } else {
            0.0
        }
    })
}

fn dense_gain(f: &BlockRows) -> Mat<f64> {
    let (nu, nx) = f.block_shape();
    let mut out = Mat::<f64>::zeros(f.n_rows() * nu, f.n_cols() * nx);
    for i in 0..f.n_rows() {
        let (cols, blocks) = f.row(i);
        for (q, &j) in cols.iter().enumerate() {
            for r in 0..nu {
                for c in 0..nx {
                    out[(i * nu + r, j * nx + c)] = blocks[q * nu * nx + r * nx + c];
                }
            }
        }
    }
    out
}

fn rel(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
    (a - b).norm_l2() / b.norm_l2()
}

#[test]
fn bsr_round_trip_and_checks() {
    let mut rng = Lcg(5);
    let h = chain(&mut rng, 7, 2, false);
    let (ip, ix, data) = h.to_bsr();
    let back = SymBlocks::from_bsr("Q", 6, &ip, &ix, &data).unwrap();
    assert_eq!(back, h);
    // the same matrix densely
    let d = dense(&h);
    let nd = 42;
    for a in 0..7 {
        for p in ip[a]..ip[a + 1] {
            let b = ix[p];
            for r in 0..6 {
                for c in 0..6 {
                    assert_eq!(data[p * 36 + r * 6 + c], d[(a * 6 + r, b * 6 + c)]);
                }
            }
        }
    }
    assert_eq!(d.nrows(), nd);
    // not symmetric: perturb one off-diagonal block
    let mut bad = data.clone();
    bad[ip[0] * 36 + 36 + 1] += 1.0;
    assert!(matches!(
        SymBlocks::from_bsr("Q", 6, &ip, &ix, &bad),
        Err(Error::NotSymmetric { .. })
    ));
    // unsorted columns, out of range, NaN, missing diagonal
    let mut unsorted = ix.clone();
    unsorted.swap(0, 1);
    assert!(SymBlocks::from_bsr("Q", 6, &ip, &unsorted, &data).is_err());
    let mut far = ix.clone();
    far[1] = 99;
    assert!(SymBlocks::from_bsr("Q", 6, &ip, &far, &data).is_err());
    let mut nan = data.clone();
    nan[3] = f64::NAN;
    assert!(matches!(
        SymBlocks::from_bsr("Q", 6, &ip, &ix, &nan),
        Err(Error::NonFinite { .. })
    ));
    assert!(SymBlocks::from_bsr("Q", 6, &[0, 1], &[0], &data[..36]).is_ok());
    assert!(SymBlocks::from_bsr("Q", 6, &[0, 1, 2], &[1, 0], &data[..72]).is_err());
}

#[test]
fn apply_and_gershgorin_match_the_dense_matrix() {
    let mut rng = Lcg(8);
    let h = chain(&mut rng, 9, 3, true);
    let d = dense(&h);
    let x = rng.vec(54, -1.0, 1.0);
    let mut y = vec![0.0; 54];
    h.apply(&x, &mut y);
    for i in 0..54 {
        let want: f64 = (0..54).map(|j| d[(i, j)] * x[j]).sum();
        assert!((y[i] - want).abs() <= 1e-12 * (1.0 + want.abs()));
    }
    let lmin = d.self_adjoint_eigenvalues(faer::Side::Lower).unwrap()[0];
    assert!(h.gershgorin_lower_bound().unwrap() <= lmin + 1e-12);
}

#[test]
fn projection_by_terms_is_psd_and_keeps_psd_terms() {
    let mut rng = Lcg(11);
    let psd = chain(&mut rng, 8, 2, false);
    let (same, lmin) = psd_by_terms(&psd).unwrap();
    assert!(lmin >= -1e-12);
    assert!(rel(dense(&same).as_ref(), dense(&psd).as_ref()) < 1e-12);
    let ind = chain(&mut rng, 8, 2, true);
    let (proj, lmin) = psd_by_terms(&ind).unwrap();
    assert!(lmin < 0.0);
    assert_eq!(proj.pairs(), ind.pairs());
    let dp = dense(&proj);
    let w = dp.self_adjoint_eigenvalues(faer::Side::Lower).unwrap();
    assert!(w[0] >= -1e-12 * w[w.len() - 1], "{}", w[0]);
    // a non-symmetric pair block cannot be split into pair terms
    let mut bad = ind.clone();
    bad.upper[1] += 0.5;
    assert!(psd_by_terms(&bad).is_err());
}

#[test]
fn neighbourhoods_and_colouring() {
    let mut rng = Lcg(2);
    let h = chain(&mut rng, 10, 1, false);
    let adj = h.adjacency();
    let hoods = neighbourhoods(&adj, 2);
    assert_eq!(hoods[0], vec![0, 1, 2]);
    assert_eq!(hoods[5], vec![3, 4, 5, 6, 7]);
    assert_eq!(neighbourhoods(&adj, 0)[4], vec![4]);
    let plain: Vec<Vec<u32>> = adj
        .iter()
        .map(|r| r.iter().map(|e| e.0).collect())
        .collect();
    for dist in 1..4 {
        let col = distance_colouring(&plain, dist);
        for i in 0..10 {
            for j in i + 1..10 {
                if j - i <= dist {
                    assert_ne!(col[i], col[j], "distance {dist}: {i}, {j}");
                }
            }
        }
    }
}

#[test]
fn local_gains_cover_the_centralized_and_the_decentralized_gain() {
    let (a, b) = cw();
    let r = Mat::<f64>::from_fn(3, 3, |i, j| if i == j { 1e3 } else { 0.0 });
    let mut rng = Lcg(4);
    let n = 6;
    let q = chain(&mut rng, n, 1, false);
    let (a_s, b_s, r_s) = (
        kron_eye(n, a.as_ref()),
        kron_eye(n, b.as_ref()),
        kron_eye(n, r.as_ref()),
    );
    let (kc, _) =
        crate::linalg::dlqr(a_s.as_ref(), b_s.as_ref(), dense(&q).as_ref(), r_s.as_ref()).unwrap();
    // hops reaching every agent: the centralized gain
    let full = local_gains(a.as_ref(), b.as_ref(), &q, r.as_ref(), n).unwrap();
    assert!(rel(dense_gain(&full).as_ref(), kc.as_ref()) < 1e-9);
    // hops = 0: each agent's own problem
    let dec = local_gains(a.as_ref(), b.as_ref(), &q, r.as_ref(), 0).unwrap();
    assert!(dec.is_block_diagonal());
    for i in 0..n {
        let qi = Mat::from_fn(6, 6, |x, y| q.diag[i * 36 + x * 6 + y]);
        let (ki, _) = crate::linalg::dlqr(a.as_ref(), b.as_ref(), qi.as_ref(), r.as_ref()).unwrap();
        let (_, blk) = dec.row(i);
        let got = Mat::from_fn(3, 6, |x, y| blk[x * 6 + y]);
        assert!(rel(got.as_ref(), ki.as_ref()) < 1e-12);
    }
    // the margin of the block-diagonal gain: the dense closed loop's
    let acl = &a_s - &b_s * dense_gain(&dec);
    let rho = crate::linalg::spectral_radius(acl.as_ref()).unwrap();
    let m = block_diagonal_margin(a.as_ref(), b.as_ref(), &dec)
        .unwrap()
        .unwrap();
    assert!((m - (1.0 - rho)).abs() < 1e-12);
    assert!(
        block_diagonal_margin(a.as_ref(), b.as_ref(), &full)
            .unwrap()
            .is_none()
    );
    // wrong block size
    let r2 = Mat::<f64>::identity(2, 2);
    assert!(local_gains(a.as_ref(), b.as_ref(), &q, r2.as_ref(), 1).is_err());
}

#[test]
fn probing_equals_the_lyapunov_cost() {
    let (a, b) = cw();
    let r = Mat::<f64>::from_fn(3, 3, |i, j| if i == j { 1e3 } else { 0.0 });
    let mut rng = Lcg(9);
    let n = 12;
    let q = chain(&mut rng, n, 1, false);
    let f = local_gains(a.as_ref(), b.as_ref(), &q, r.as_ref(), 1).unwrap();
    let (a_s, b_s, r_s) = (
        kron_eye(n, a.as_ref()),
        kron_eye(n, b.as_ref()),
        kron_eye(n, r.as_ref()),
    );
    let fd = dense_gain(&f);
    let acl = &a_s - &b_s * &fd;
    let m = dense(&q) + fd.transpose() * &r_s * &fd;
    let p = crate::linalg::solve_discrete_lyapunov(acl.transpose(), m.as_ref()).unwrap();
    let exact: f64 = (0..n * 6).map(|i| p[(i, i)]).sum();
    // one colour per agent (distance ≥ diameter): exact up to the series' tolerance
    let all = lqr_cost_probing(
        a.as_ref(),
        b.as_ref(),
        &q,
        r.as_ref(),
        &f,
        n,
        1e-14,
        100_000,
    )
    .unwrap();
    assert_eq!(all.colours, n);
    assert!(all.converged);
    assert!(
        (all.j - exact).abs() <= 1e-10 * exact,
        "{} vs {exact}",
        all.j
    );
    // fewer colours: the error shrinks with the distance
    let e2 = (lqr_cost_probing(
        a.as_ref(),
        b.as_ref(),
        &q,
        r.as_ref(),
        &f,
        2,
        1e-14,
        100_000,
    )
    .unwrap()
    .j - exact)
        .abs();
    let e4 = (lqr_cost_probing(
        a.as_ref(),
        b.as_ref(),
        &q,
        r.as_ref(),
        &f,
        4,
        1e-14,
        100_000,
    )
    .unwrap()
    .j - exact)
        .abs();
    assert!(e4 <= e2 && e2 <= 1e-3 * exact, "{e2} {e4}");
    // an unstable gain diverges
    let mut bad = f.clone();
    for v in &mut bad.data {
        *v *= -50.0;
    }
    let div = lqr_cost_probing(
        a.as_ref(),
        b.as_ref(),
        &q,
        r.as_ref(),
        &bad,
        2,
        1e-12,
        100_000,
    )
    .unwrap();
    assert!(!div.converged && div.j.is_infinite());
    assert!(lqr_cost_probing(a.as_ref(), b.as_ref(), &q, r.as_ref(), &f, 2, 0.0, 10).is_err());
}

#[test]
fn sparse_execution_equals_the_swarm_law() {
    let (a, b) = cw();
    let r = Mat::<f64>::from_fn(3, 3, |i, j| if i == j { 1e3 } else { 0.0 });
    let mut rng = Lcg(3);
    let n = 8;
    let q = chain(&mut rng, n, 2, false);
    let f = local_gains(a.as_ref(), b.as_ref(), &q, r.as_ref(), 1).unwrap();
    let x = rng.vec(n * 6, -1.0, 1.0);
    let xb = rng.vec(n * 6, -1.0, 1.0);
    let ub = rng.vec(n * 3, -1.0, 1.0);
    let u = agent_controls_sparse(&f, &x, &xb, &ub).unwrap();
    let fd = dense_gain(&f);
    for i in 0..n * 3 {
        let want = ub[i] - (0..n * 6).map(|j| fd[(i, j)] * (x[j] - xb[j])).sum::<f64>();
        assert!((u[i] - want).abs() < 1e-12 * (1.0 + want.abs()));
    }
    assert!(agent_controls_sparse(&f, &x[1..], &xb, &ub).is_err());
    let mut ubn = ub.clone();
    ubn[0] = f64::NAN;
    assert!(agent_controls_sparse(&f, &x, &xb, &ubn).is_err());
}

#[test]
fn a_subset_of_rows_equals_those_rows_of_the_whole_design() {
    let (a, b) = cw();
    let r = Mat::<f64>::from_fn(3, 3, |i, j| if i == j { 1e3 } else { 0.0 });
    let mut rng = Lcg(7);
    let q = chain(&mut rng, 9, 2, false);
    for hops in 0..3 {
        let all = local_gains(a.as_ref(), b.as_ref(), &q, r.as_ref(), hops).unwrap();
        let rows = [7usize, 2, 4];
        let part = local_gains_rows(a.as_ref(), b.as_ref(), &q, r.as_ref(), hops, &rows).unwrap();
        assert_eq!(part.n_rows(), 3);
        for (k, &i) in rows.iter().enumerate() {
            assert_eq!(part.row(k), all.row(i));
        }
    }
    assert!(local_gains_rows(a.as_ref(), b.as_ref(), &q, r.as_ref(), 1, &[9]).is_err());
    assert!(local_gains_rows(a.as_ref(), b.as_ref(), &q, r.as_ref(), 1, &[1, 1]).is_err());
}
