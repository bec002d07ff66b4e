//! The iLQR backward pass with its work buffers: regularized, Cholesky-checked Q_uu, gains K_k and k_k.

use super::*;

/// Buffers of the backward pass, allocated once per solve (the gains and feedforward of the
/// latest pass live here; at most one set is alive).
pub(super) struct Workspace {
    /// T × m × n, row-major (see [`IlqrSolution::gains`])
    pub(super) gains: Vec<f64>,
    /// T × m
    pub(super) ff: Vec<f64>,
    pub(super) vx: Vec<f64>,
    /// V_xx of the step after the current one, n×n column-major with column stride n; only its
    /// lower triangle is kept (see [`stage_blocks`])
    pub(super) vv: Vec<f64>,
    /// the stage cost Hessian (row-major; symmetric, so also read as column-major)
    pub(super) hess: Vec<f64>,
    pub(super) lx: Vec<f64>,
    /// Q_xx, n×n column-major (lower triangle), then V_xx of the current step in place (the two
    /// buffers `vv` and `qxx` swap roles after every step)
    pub(super) qxx: Vec<f64>,
    pub(super) qx: Vec<f64>,
    pub(super) qu: Vec<f64>,
    /// Q_ux (m×n, row-major), then Z = Q_ux − μK in place
    pub(super) qux: Vec<f64>,
    /// Q_uu (m×m, column-major, lower triangle), then its Cholesky factor in place
    pub(super) quu: Vec<f64>,
    /// the feedforward k of the current step
    pub(super) kvec: Vec<f64>,
    /// [`stage_blocks`]' scratch
    pub(super) blk: Vec<f64>,
    /// the stage costs' buffers (backward passes and line-search trials)
    pub(super) cost: CostWork,
    /// scratch of the in-place Cholesky factorization of Q̃_uu
    pub(super) chol: faer::dyn_stack::MemBuffer,
}

impl Workspace {
    pub(super) fn new(p: &RfsControlProblem) -> Self {
        let (n, m, t) = (p.n_agents * p.nx, p.n_agents * p.nu, p.horizon);
        Self {
            gains: vec![0.0; t * m * n],
            ff: vec![0.0; t * m],
            vx: vec![0.0; n],
            vv: vec![0.0; n * n],
            hess: vec![0.0; n * n],
            lx: vec![0.0; n],
            qxx: vec![0.0; n * n],
            qx: vec![0.0; n],
            qu: vec![0.0; m],
            qux: vec![0.0; m * n],
            quu: vec![0.0; m * m],
            kvec: vec![0.0; m],
            blk: vec![0.0; (2 * p.nx * p.nx + p.nx * p.nu).max(n * (p.nx + p.nu))],
            cost: CostWork::default(),
            chol: faer::dyn_stack::MemBuffer::new(
                faer::linalg::cholesky::llt::factor::cholesky_in_place_scratch::<f64>(
                    m,
                    faer::Par::Seq,
                    Default::default(),
                ),
            ),
        }
    }
}

/// Expected reduction terms `(ΔV₁, ΔV₂)` of a backward pass.
pub(super) struct Backward {
    pub(super) dv1: f64,
    pub(super) dv2: f64,
}

/// One backward pass at the nominal (x, u) with regularization μ: writes the gains and
/// feedforward of every step into `ws`; `None` when Q_uu (+μ) is not positive definite at some
/// step (the caller raises μ; `ws` then holds a partial pass, which nothing reads).
pub(super) fn backward(
    p: &RfsControlProblem,
    x: &[f64],
    u: &[f64],
    mu: f64,
    u_max: Option<f64>,
    ws: &mut Workspace,
) -> Result<Option<Backward>> {
    use faer::linalg::matmul::matmul;
    use faer::linalg::matmul::triangular::{BlockStructure, matmul as tri_matmul};
    use faer::linalg::triangular_solve::{
        solve_lower_triangular_in_place, solve_upper_triangular_in_place,
    };
    use faer::{Accum, MatMut, MatRef, Par};
    let (n, m, t, nu) = (p.n_agents * p.nx, p.n_agents * p.nu, p.horizon, p.nu);
    let Workspace {
        gains,
        ff,
        vx,
        vv,
        hess,
        lx,
        qxx,
        qx,
        qu,
        qux,
        quu,
        kvec,
        blk,
        cost,
        chol,
    } = ws;
    p.costs[t].eval_with(cost, &x[t * n..(t + 1) * n], Derivatives::Hessian, vx, hess)?;
    let wt = p.terminal_weight;
    for v in vx.iter_mut() {
        *v *= wt;
    }
    // V_xx: the Hessian is symmetric, so its row-major buffer is also its column-major one
    for (o, h) in vv.iter_mut().zip(hess.iter()) {
        *o = wt * h;
    }
    let (mut dv1, mut dv2) = (0.0, 0.0);
    for k in (0..t).rev() {
        crate::budget::checkpoint()?;
        let xk = &x[k * n..(k + 1) * n];
        let uk = &u[k * m..(k + 1) * m];
        p.costs[k].eval_with(cost, xk, Derivatives::Hessian, lx, hess)?;
        // Q_xx = l_xx + Aᵀ V A, Q_ux = Bᵀ V A, Q_uu = Bᵀ V B (+ 2R below), lower blocks of V
        stage_blocks(p, vv, hess, qxx, qux, quu, blk);
        // Q_x = l_x + Aᵀ V_x, Q_u = 2 R u + Bᵀ V_x (block diagonal A, B)
        qx.copy_from_slice(lx);
        for i in 0..p.n_agents {
            for c in 0..p.nx {
                let mut acc = 0.0;
                for r in 0..p.nx {
                    acc += p.a[r * p.nx + c] * vx[i * p.nx + r];
                }
                qx[i * p.nx + c] += acc;
            }
            for c in 0..nu {
                let mut acc = 0.0;
                for r in 0..p.nx {
                    acc += p.b[r * nu + c] * vx[i * p.nx + r];
                }
                for r in 0..nu {
                    acc += 2.0 * p.r[c * nu + r] * uk[i * nu + r];
                }
                qu[i * nu + c] = acc;
            }
            // + 2R on the agent's diagonal block (its lower triangle is what is read)
            for c in 0..nu {
                for r in c..nu {
                    quu[(i * nu + c) * m + i * nu + r] += 2.0 * p.r[r * nu + c];
                }
            }
        }
        // μ is relative to the mean |diagonal| of Q_uu (at least 2R's), so the schedule of Tassa et
        // al. (μ₀ = 1, factor 1.6) works whatever the units of the problem
        let diag_scale = (0..m).map(|i| quu[i * m + i].abs()).sum::<f64>() / m as f64;
        let reg = mu * diag_scale.max(p.r_scale);
        let slot = &mut gains[k * m * n..(k + 1) * m * n];
        match u_max {
            None => {
                // With Q̃_uu = Q_uu + μI = L Lᵀ the step is K = −Q̃_uu⁻¹ Q_ux, k = −Q̃_uu⁻¹ Q_u
                // (two triangular solves each), and since Q_uu K + Q_ux = −μK, Tassa's update
                // V_xx = Q_xx + KᵀQ_uuK + KᵀQ_ux + Q_uxᵀK collapses to V_xx = Q_xx + Zᵀ K with
                // Z = Q_ux − μK: one product (its lower triangle), for any μ. Likewise
                // V_x = Q_x + Zᵀ k, and ΔV = (kᵀQ_u, ½ kᵀQ_uu k) = (kᵀQ_u, ½(−kᵀQ_u − μ kᵀk)).
                // K is solved for in place in its row-major slot of the gain buffer.
                // Sequential: faer's rayon backend made N = 50 and 100 slower on two threads
                // (0.77 → 1.09 s and 4.31 → 4.82 s per iteration, measured).
                for i in 0..m {
                    quu[i * m + i] += reg;
                }
                let factored = faer::linalg::cholesky::llt::factor::cholesky_in_place(
                    MatMut::from_column_major_slice_mut(&mut quu[..], m, m),
                    Default::default(),
                    Par::Seq,
                    faer::dyn_stack::MemStack::new(chol),
                    Default::default(),
                );
                if factored.is_err() {
                    return Ok(None); // not positive definite: the caller raises μ
                }
                let l = MatRef::from_column_major_slice(&quu[..], m, m);
                for (g, q) in slot.iter_mut().zip(qux.iter()) {
                    *g = -q;
                }
                let mut kfb = MatMut::from_row_major_slice_mut(&mut slot[..], m, n);
                solve_lower_triangular_in_place(l, kfb.as_mut(), Par::Seq);
                solve_upper_triangular_in_place(l.transpose(), kfb.as_mut(), Par::Seq);
                for (o, q) in kvec.iter_mut().zip(qu.iter()) {
                    *o = -q;
                }
                let mut kff = MatMut::from_column_major_slice_mut(&mut kvec[..], m, 1);
                solve_lower_triangular_in_place(l, kff.as_mut(), Par::Seq);
                solve_upper_triangular_in_place(l.transpose(), kff.as_mut(), Par::Seq);
                if reg != 0.0 {
                    for (z, g) in qux.iter_mut().zip(slot.iter()) {
                        *z -= reg * g;
                    }
                }
                tri_matmul(
                    MatMut::from_column_major_slice_mut(&mut qxx[..], n, n),
                    BlockStructure::TriangularLower,
                    Accum::Add,
                    MatRef::from_row_major_slice(&qux[..], m, n).transpose(),
                    BlockStructure::Rectangular,
                    MatRef::from_row_major_slice(&slot[..], m, n),
                    BlockStructure::Rectangular,
                    1.0,
                    Par::Seq,
                );
                vx.copy_from_slice(qx);
                for (zr, &kr) in qux.chunks_exact(n).zip(kvec.iter()) {
                    for (o, z) in vx.iter_mut().zip(zr) {
                        *o += kr * z;
                    }
                }
                let (mut kq, mut kk) = (0.0, 0.0);
                for (kv, q) in kvec.iter().zip(qu.iter()) {
                    kq += kv * q;
                    kk += kv * kv;
                }
                ff[k * m..(k + 1) * m].copy_from_slice(kvec);
                dv1 += kq;
                dv2 += 0.5 * (-kq - reg * kk);
            }
            Some(umax) => {
                // the full symmetric Q_uu, Q̃_uu and Q_xx from their lower triangles
                let quu_full = Mat::from_fn(m, m, |i, j| {
                    if i >= j {
                        quu[j * m + i]
                    } else {
                        quu[i * m + j]
                    }
                });
                let quu_reg = Mat::from_fn(m, m, |i, j| {
                    quu_full[(i, j)] + if i == j { reg } else { 0.0 }
                });
                mirror_lower(qxx, n);
                let qux_m = MatRef::from_row_major_slice(&qux[..], m, n);
                // box-constrained step: −u_max − ū ≤ δu ≤ u_max − ū, warm-started from the last k
                let lo: Vec<f64> = uk.iter().map(|v| -umax - v).collect();
                let hi: Vec<f64> = uk.iter().map(|v| umax - v).collect();
                let x0 = vec![0.0; m];
                let Some(qp) = box_qp(&quu_reg, qu, &lo, &hi, &x0) else {
                    return Ok(None);
                };
                let kffm = Mat::from_fn(m, 1, |i, _| qp.x[i]);
                // feedback only on the free subspace: K_f = −H_ff⁻¹ Q_ux,f, clamped rows zero
                let free: Vec<usize> = (0..m).filter(|i| !qp.clamped[*i]).collect();
                let mut kfbm = Mat::<f64>::zeros(m, n);
                if !free.is_empty() {
                    let nf = free.len();
                    let hff = Mat::from_fn(nf, nf, |a, b| quu_reg[(free[a], free[b])]);
                    let Ok(llt) = hff.llt(Side::Lower) else {
                        return Ok(None);
                    };
                    let quxf = Mat::from_fn(nf, n, |a, c| qux_m[(free[a], c)]);
                    let kf = -llt.solve(&quxf);
                    for (a, &i) in free.iter().enumerate() {
                        for c in 0..n {
                            kfbm[(i, c)] = kf[(a, c)];
                        }
                    }
                }
                // V_x = Q_x + Kᵀ Q_uu k + Kᵀ Q_u + Q_uxᵀ k ;
                // V_xx = Q_xx + Kᵀ Q_uu K + Kᵀ Q_ux + Q_uxᵀ K
                let qu_m = Mat::from_fn(m, 1, |i, _| qu[i]);
                let quu_k = &quu_full * &kffm;
                let vx_new = Mat::from_fn(n, 1, |i, _| qx[i])
                    + kfbm.transpose() * &quu_k
                    + kfbm.transpose() * &qu_m
                    + qux_m.transpose() * &kffm;
                // A = Q_xx + Kᵀ Q_uu K, T2 = Kᵀ Q_ux; V_xx = sym(A) + T2 + T2ᵀ
                let mut kt_quu = Mat::<f64>::zeros(n, m);
                matmul(
                    kt_quu.as_mut(),
                    Accum::Replace,
                    kfbm.transpose(),
                    quu_full.as_ref(),
                    1.0,
                    Par::Seq,
                );
                matmul(
                    MatMut::from_column_major_slice_mut(&mut qxx[..], n, n),
                    Accum::Add,
                    kt_quu.as_ref(),
                    kfbm.as_ref(),
                    1.0,
                    Par::Seq,
                );
                let mut t2 = Mat::<f64>::zeros(n, n);
                matmul(
                    t2.as_mut(),
                    Accum::Replace,
                    kfbm.transpose(),
                    qux_m,
                    1.0,
                    Par::Seq,
                );
                for j in 0..n {
                    for i in 0..=j {
                        let v = 0.5 * (qxx[j * n + i] + qxx[i * n + j]) + t2[(i, j)] + t2[(j, i)];
                        qxx[j * n + i] = v;
                        qxx[i * n + j] = v;
                    }
                }
                for i in 0..n {
                    vx[i] = vx_new[(i, 0)];
                }
                for i in 0..m {
                    ff[k * m + i] = kffm[(i, 0)];
                }
                let mut a1 = 0.0;
                for i in 0..m {
                    a1 += kffm[(i, 0)] * qu[i];
                }
                dv1 += a1;
                dv2 += 0.5 * (kffm.transpose() * &quu_k)[(0, 0)];
                // K into its row-major slot
                for i in 0..m {
                    for c in 0..n {
                        slot[i * n + c] = kfbm[(i, c)];
                    }
                }
            }
        }
        // qxx now holds V_xx of this step: it is the next step's `vv`
        core::mem::swap(vv, qxx);
    }
    Ok(Some(Backward { dv1, dv2 }))
}
