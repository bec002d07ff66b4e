//! The γ path shared by both methods: checks, the warm start, the pattern, polishing, the results.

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

/// The weights of the penalty at `x`: `1/(|x_b| + ε_w)` for the weighted ℓ1, else ones.
pub(super) fn penalty_weights(
    x: &Mat<f64>,
    br: usize,
    bc: usize,
    opt: &SparseLqrOptions,
) -> Mat<f64> {
    match opt.penalty {
        Penalty::WeightedL1 => {
            let nrm = block_norms(x, br, bc);
            Mat::from_fn(nrm.nrows(), nrm.ncols(), |i, j| {
                1.0 / (nrm[(i, j)] + opt.reweight_eps)
            })
        }
        _ => Mat::from_fn(x.nrows() / br, x.ncols() / bc, |_, _| 1.0),
    }
}

/// The relative subgradient residual of `min J(F) + γ Σ_b W_b ‖F_b‖` at `f` with gradient `grad`
/// (see [`SparseGain::optimality`]); `unit` is the scale's floor, `10⁻⁸ J_c/‖F_c‖_F`.
pub(super) fn optimality(
    f: &Mat<f64>,
    grad: &Mat<f64>,
    gamma: f64,
    w: &Mat<f64>,
    (br, bc): (usize, usize),
    unit: f64,
) -> f64 {
    let fnorm = block_norms(f, br, bc);
    let gnorm = block_norms(grad, br, bc);
    let (mut res, mut g2, mut w2) = (0.0, 0.0, 0.0);
    for bj in 0..fnorm.ncols() {
        for bi in 0..fnorm.nrows() {
            let (nf, ng, wb) = (fnorm[(bi, bj)], gnorm[(bi, bj)], w[(bi, bj)]);
            g2 += ng * ng;
            if nf > 0.0 {
                w2 += wb * wb;
                let c = gamma * wb / nf;
                for j in 0..bc {
                    for i in 0..br {
                        let (r, s) = (bi * br + i, bj * bc + j);
                        let v = grad[(r, s)] + c * f[(r, s)];
                        res += v * v;
                    }
                }
            } else {
                let v = (ng - gamma * wb).max(0.0);
                res += v * v;
            }
        }
    }
    let scale = crate::math::sqrt(g2) + gamma * crate::math::sqrt(w2) + unit;
    crate::math::sqrt(res) / scale.max(f64::MIN_POSITIVE)
}

/// The floor of the optimality measure's scale, relative to the gradient's natural unit
/// `J_c/‖F_c‖_F`: it keeps the measure defined at γ = 0 (where `∇J` and the penalty term both
/// vanish at the optimum), and is far enough below the unit that at a tiny γ > 0 the penalty's
/// term, not the floor, sets the scale (a floor of one unit declared `F_c` optimal at γ where
/// zeroing its smallest entries is optimal).
const OPTIMALITY_FLOOR: f64 = 1e-8;

/// What a method hands back for one γ.
pub(super) struct GammaResult {
    /// the sparse gain whose pattern is kept (ADMM's G, Newton's iterate)
    pub(super) g: Mat<f64>,
    /// iterations used
    pub(super) iterations: usize,
    /// the method's own convergence test passed
    pub(super) converged: bool,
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
    if !(opt.tol.is_finite() && opt.tol > 0.0) {
        return Err(invalid("tol", "must be finite and > 0"));
    }
    if !(opt.reweight_eps.is_finite() && opt.reweight_eps > 0.0) {
        return Err(invalid("reweight_eps", "must be finite and > 0"));
    }
    if opt.max_iter == 0 {
        return Err(invalid("max_iter", "must be >= 1"));
    }
    if opt.method == Method::Newton && opt.penalty == Penalty::Cardinality {
        return Err(invalid(
            "penalty",
            "the cardinality penalty is not convex on any orthant and has no proximal Newton \
             model: use method \"admm\" for it",
        ));
    }
    if let Some(g) = gammas.iter().find(|g| !(g.is_finite() && **g >= 0.0)) {
        return Err(invalid(
            "gammas",
            alloc::format!("every γ must be finite and >= 0 (got {g})"),
        ));
    }
    let (m, n) = (prob.m(), prob.n());
    let blocks = blocks_of(m, n, opt.block)?;
    let f_c = prob.optimal_gain()?;
    let j_c = prob.cost(f_c.as_ref())?.ok_or(Error::NotStabilizing {
        arg: "F_c".into(),
        margin: f64::NAN,
    })?;
    let unit = OPTIMALITY_FLOOR * j_c / f_c.fro().max(f64::MIN_POSITIVE);
    let f = match f0 {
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
    let mut gains = Vec::with_capacity(gammas.len());
    match opt.method {
        Method::Admm => {
            let mut st = AdmmState::new(prob, f, blocks, opt)?;
            for &gamma in gammas {
                let res = st.gamma(prob, gamma, blocks, opt)?;
                gains.push(finish(
                    prob,
                    gamma,
                    res,
                    Some(&st.f),
                    blocks,
                    opt,
                    j_c,
                    unit,
                )?);
            }
        }
        Method::Newton => {
            let mut st = NewtonState::new(prob, f)?;
            for &gamma in gammas {
                let res = st.gamma(prob, gamma, blocks, opt, unit)?;
                gains.push(finish(prob, gamma, res, None, blocks, opt, j_c, unit)?);
            }
        }
    }
    Ok(SparseLqrPath {
        f_c,
        j_c,
        gains,
        method: opt.method,
    })
}

/// The entry of one γ: the pattern of `res.g` (whole blocks with block sparsity: the structured
/// problem is then over which agents talk to which), a stabilizing start on it (`res.g`, else the
/// dense iterate `f` projected), polishing, the measures.
#[allow(clippy::too_many_arguments)]
fn finish(
    prob: &LqrProblem,
    gamma: f64,
    res: GammaResult,
    f: Option<&Mat<f64>>,
    (br, bc): (usize, usize),
    opt: &SparseLqrOptions,
    j_c: f64,
    unit: f64,
) -> Result<SparseGain> {
    let g = res.g;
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
    let at_g = prob.cost_grad_if_stabilizing(g.as_ref())?;
    let optimality_g = match (&at_g, opt.penalty) {
        (Some((_, grad, _, _)), Penalty::WeightedL1 | Penalty::L1) => {
            let w = penalty_weights(&g, br, bc, opt);
            optimality(&g, grad, gamma, &w, (br, bc), unit)
        }
        _ => f64::NAN,
    };
    let start = match at_g {
        Some(cg) => Some((g.clone(), cg)),
        None => match f {
            Some(f) => {
                let pf = project(f, &s);
                prob.cost_grad_if_stabilizing(pf.as_ref())?
                    .map(|cg| (pf, cg))
            }
            None => None,
        },
    };
    Ok(match start {
        None => SparseGain {
            gamma,
            f: g.clone(),
            nnz,
            nnz_blocks,
            j: f64::INFINITY,
            loss: f64::INFINITY,
            iterations: res.iterations,
            converged: false,
            optimality: optimality_g,
            stability_margin: prob.stability_margin(g.as_ref())?,
            polish_gradient: f64::NAN,
            polish_iterations: 0,
            polish_converged: false,
        },
        Some((st, cg)) => {
            let (fp, jp, pg, pit, pconv) = if opt.polish {
                polish(prob, &st, cg, &s, opt.polish_max_iter)?
            } else {
                let pg = project(&cg.1, &s).fro();
                (st, cg.0, pg, 0, false)
            };
            let margin = prob.stability_margin(fp.as_ref())?;
            SparseGain {
                gamma,
                f: fp,
                nnz,
                nnz_blocks,
                j: jp,
                loss: (jp - j_c) / j_c,
                iterations: res.iterations,
                converged: res.converged && margin > 0.0,
                optimality: optimality_g,
                stability_margin: margin,
                polish_gradient: pg,
                polish_iterations: pit,
                polish_converged: pconv,
            }
        }
    })
}
