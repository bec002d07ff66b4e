//! ADMM on J(F) + gamma g(G) along a warm-started gamma path (Lin, Fardad and Jovanovic).

use super::*;

pub(super) fn blocks_of(
    m: usize,
    n: usize,
    block: Option<(usize, usize)>,
) -> Result<(usize, usize)> {
    match block {
        None => Ok((1, 1)),
        Some((br, bc)) => {
            if br == 0 || bc == 0 || !m.is_multiple_of(br) || !n.is_multiple_of(bc) {
                return Err(invalid(
                    "block",
                    alloc::format!(
                        "block size ({br}, {bc}) must tile the gain of shape ({m}, {n})"
                    ),
                ));
            }
            Ok((br, bc))
        }
    }
}

/// Element or block magnitudes |X_b| (Frobenius norm per block), block-major (bi, bj).
pub(super) fn block_norms(x: &Mat<f64>, br: usize, bc: usize) -> Mat<f64> {
    let (mb, nb) = (x.nrows() / br, x.ncols() / bc);
    Mat::from_fn(mb, nb, |bi, bj| {
        let mut s = 0.0;
        for j in 0..bc {
            for i in 0..br {
                let v = x[(bi * br + i, bj * bc + j)];
                s += v * v;
            }
        }
        crate::math::sqrt(s)
    })
}

/// The sparsity-promoting γ path. `gammas` must be non-negative and finite; they are processed in
/// the given order with warm starts (sort them increasing for the intended homotopy).
pub fn sparse_lqr(
    prob: &LqrProblem,
    gammas: &[f64],
    f0: Option<MatRef<'_, f64>>,
    opt: &SparseLqrOptions,
) -> Result<SparseLqrPath> {
    if !(opt.rho.is_finite() && opt.rho > 0.0) {
        return Err(invalid("rho", "must be finite and > 0"));
    }
    if !(opt.eps.is_finite() && opt.eps > 0.0) {
        return Err(invalid("eps", "must be finite and > 0"));
    }
    if !(opt.reweight_eps.is_finite() && opt.reweight_eps > 0.0) {
        return Err(invalid("reweight_eps", "must be finite and > 0"));
    }
    if opt.max_iter == 0 {
        return Err(invalid("max_iter", "must be >= 1"));
    }
    if let Some(g) = gammas.iter().find(|g| !(g.is_finite() && **g >= 0.0)) {
        return Err(invalid(
            "gammas",
            alloc::format!("every γ must be finite and >= 0 (got {g})"),
        ));
    }
    let (m, n) = (prob.m(), prob.n());
    let (br, bc) = blocks_of(m, n, opt.block)?;
    let f_c = prob.optimal_gain()?;
    let j_c = prob.cost(f_c.as_ref())?.ok_or(Error::NotStabilizing {
        arg: "F_c".into(),
        margin: f64::NAN,
    })?;
    let mut f = match f0 {
        Some(f0) => {
            prob.check_f(f0, "F0")?;
            let margin = prob.stability_margin(f0)?;
            if margin.is_nan() || margin <= 0.0 || prob.cost(f0)?.is_none() {
                // report the spectral radius (discrete) or abscissa (continuous), not the margin
                let measure = match prob.time {
                    Time::Discrete => 1.0 - margin,
                    Time::Continuous => -margin,
                };
                return Err(Error::NotStabilizing {
                    arg: "F0".into(),
                    margin: measure,
                });
            }
            f0.to_owned()
        }
        None => f_c.clone(),
    };
    let mut g = f.clone();
    let mut lam = Mat::<f64>::zeros(m, n);
    let reweight = |x: &Mat<f64>| -> Mat<f64> {
        let nrm = block_norms(x, br, bc);
        Mat::from_fn(nrm.nrows(), nrm.ncols(), |i, j| {
            1.0 / (nrm[(i, j)] + opt.reweight_eps)
        })
    };
    let mut w = match opt.penalty {
        Penalty::WeightedL1 => reweight(&f),
        _ => Mat::from_fn(m / br, n / bc, |_, _| 1.0),
    };
    let rho = opt.rho;
    let mut gains = Vec::with_capacity(gammas.len());
    // (J, ∇J, P, L) at f, carried from one F-step to the next
    let mut cg = prob.cost_grad(f.as_ref())?;
    for &gamma in gammas {
        let mut converged = false;
        let mut iters = 0;
        for k in 0..opt.max_iter {
            crate::budget::checkpoint()?;
            iters = k + 1;
            // F-step
            let u = &g - &lam * (1.0 / rho);
            (f, cg) = f_step(prob, &f, cg, &u, rho, opt.inner_max_iter)?;
            // G-step
            let v = &f + &lam * (1.0 / rho);
            let g_old = g.clone();
            let vn = block_norms(&v, br, bc);
            let thr = crate::math::sqrt(2.0 * gamma / rho);
            g = Mat::from_fn(m, n, |i, j| {
                let (bi, bj) = (i / br, j / bc);
                let nv = vn[(bi, bj)];
                let scale = match opt.penalty {
                    Penalty::Cardinality => {
                        if nv > thr {
                            1.0
                        } else {
                            0.0
                        }
                    }
                    _ => {
                        let a = gamma / rho * w[(bi, bj)];
                        if nv > a { 1.0 - a / nv } else { 0.0 }
                    }
                };
                if scale == 0.0 { 0.0 } else { v[(i, j)] * scale }
            });
            // dual update
            lam += (&f - &g) * rho;
            if opt.penalty == Penalty::WeightedL1 {
                w = reweight(&f);
            }
            let r1 = (&f - &g).fro();
            let r2 = (&g - &g_old).fro();
            if r1 < opt.eps && r2 < opt.eps {
                converged = true;
                break;
            }
        }
        // the sparsity pattern: the non-zero entries of G, or with block sparsity the whole blocks in
        // which G is non-zero (the structured problem is then over which agents talk to which)
        let s = if opt.block.is_some() {
            block_pattern_full(&g, br, bc)
        } else {
            pattern(&g)
        };
        let nnz = s.iter().filter(|v| **v).count();
        let nnz_blocks = {
            let bn = block_norms(&g, br, bc);
            let mut c = 0;
            for j in 0..bn.ncols() {
                for i in 0..bn.nrows() {
                    if bn[(i, j)] != 0.0 {
                        c += 1;
                    }
                }
            }
            c
        };
        // a stabilizing starting point on the pattern
        let start = if prob.cost(g.as_ref())?.is_some() {
            Some(g.clone())
        } else {
            let pf = project(&f, &s);
            if prob.cost(pf.as_ref())?.is_some() {
                Some(pf)
            } else {
                None
            }
        };
        let entry = match start {
            None => SparseGain {
                gamma,
                f: g.clone(),
                nnz,
                nnz_blocks,
                j: f64::INFINITY,
                loss: f64::INFINITY,
                iterations: iters,
                converged: false,
                stability_margin: prob.stability_margin(g.as_ref())?,
                polish_gradient: f64::NAN,
                polish_iterations: 0,
                polish_converged: false,
            },
            Some(st) => {
                let (fp, jp, pg, pit, pconv) = if opt.polish {
                    polish(prob, &st, &s, opt.polish_max_iter)?
                } else {
                    let (j, gj, _, _) = prob.cost_grad(st.as_ref())?;
                    let pg = project(&gj, &s).fro();
                    (st, j, pg, 0, false)
                };
                let margin = prob.stability_margin(fp.as_ref())?;
                SparseGain {
                    gamma,
                    f: fp,
                    nnz,
                    nnz_blocks,
                    j: jp,
                    loss: (jp - j_c) / j_c,
                    iterations: iters,
                    converged: converged && margin > 0.0,
                    stability_margin: margin,
                    polish_gradient: pg,
                    polish_iterations: pit,
                    polish_converged: pconv,
                }
            }
        };
        gains.push(entry);
    }
    Ok(SparseLqrPath { f_c, j_c, gains })
}
