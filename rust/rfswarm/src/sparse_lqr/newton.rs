//! Proximal Newton for the γ path (after Wytock & Kolter, arXiv 1312.4892): a quadratic model of J
//! with the ℓ1 (or block ℓ1) penalty, minimized exactly enough, then a line search on the true
//! objective that keeps the gain stabilizing.
//!
//! The model's Hessian is `H[D] = 2 M D L` (`M = R + BᵀPB` discrete, `R` continuous, `L` the
//! closed-loop Gramian): the Gauss–Newton part of J's Hessian, the operator of the Anderson–Moore
//! step. It is positive definite everywhere (J is not convex, and its full Hessian is indefinite
//! away from the optimum), equals the full Hessian at the centralized optimum, and is a Kronecker
//! product: the model is minimized by ADMM whose every X-update is one solve with a factorization
//! of M and L made once per model ([`AmFactor`]) — no Lyapunov solve inside. One outer step costs
//! one Gramian pair (P and L share one doubling sequence), plus one per rejected trial of the
//! line search. Coordinate descent on the model (Wytock & Kolter's inner solver) needs O(|active|²)
//! per sweep and, on the CW swarm's ill-conditioned L, many sweeps: about 100× slower here.

use super::*;

/// Sufficient decrease of the line search, as a fraction of the model's predicted decrease.
const NEWTON_SIGMA: f64 = 1e-4;
/// ADMM iterations on one quadratic model, at most.
const INNER_MAX_ITER: usize = 2000;
/// The inner solve's relative tolerance, as a fraction of the outer relative subgradient residual.
const INNER_RTOL: f64 = 0.1;

/// The proximal Newton iterate carried from one γ to the next.
pub(super) struct NewtonState {
    f: Mat<f64>,
    /// (J, ∇J, P, L) at f
    cg: CostGrad,
    /// the inner ADMM's dual Λ and penalty ρ where the last model's solve ended (the next
    /// model is close to it: a warm start)
    lam: Mat<f64>,
    rho: f64,
}

/// `Σ_b w_b ‖x_b‖`.
pub(super) fn weighted_norm(x: &Mat<f64>, w: &Mat<f64>, br: usize, bc: usize) -> f64 {
    let nrm = block_norms(x, br, bc);
    let mut s = 0.0;
    for j in 0..nrm.ncols() {
        for i in 0..nrm.nrows() {
            s += w[(i, j)] * nrm[(i, j)];
        }
    }
    s
}

impl NewtonState {
    pub(super) fn new(prob: &LqrProblem, f: Mat<f64>) -> Result<Self> {
        let cg = prob.cost_grad(f.as_ref())?;
        let lam = Mat::zeros(f.nrows(), f.ncols());
        Ok(Self {
            f,
            cg,
            lam,
            rho: f64::NAN,
        })
    }

    /// Proximal Newton steps at one γ, from where the previous γ ended, until the relative
    /// subgradient residual is below `opt.tol` (or the predicted decrease is at rounding level).
    pub(super) fn gamma(
        &mut self,
        prob: &LqrProblem,
        gamma: f64,
        (br, bc): (usize, usize),
        opt: &SparseLqrOptions,
        unit: f64,
    ) -> Result<GammaResult> {
        let mut converged = false;
        let mut iters = 0;
        for k in 0..opt.max_iter {
            crate::budget::checkpoint()?;
            // the weights of the reweighted ℓ1 follow the iterate, as in ADMM's G-step
            let w = penalty_weights(&self.f, br, bc, opt);
            let (j, grad, p, l) = &self.cg;
            let optv = optimality(&self.f, grad, gamma, &w, (br, bc), unit);
            if optv <= opt.tol {
                converged = true;
                break;
            }
            iters = k + 1;
            let mm = prob.model_metric(p);
            let fac = AmFactor::new(&mm, l)?;
            // an inexact model solve early, a tighter one as the iterate approaches optimality
            let (d, _inner) = model_direction(
                &fac,
                &mm,
                l,
                grad,
                &self.f,
                gamma,
                &w,
                (br, bc),
                (INNER_RTOL * optv, unit),
                &mut self.lam,
                &mut self.rho,
            )?;
            let h0 = weighted_norm(&self.f, &w, br, bc);
            let obj = j + gamma * h0;
            let fd = &self.f + &d;
            let delta = inner(grad, &d) + gamma * (weighted_norm(&fd, &w, br, bc) - h0);
            if delta >= -DECREMENT_RTOL * obj.abs() {
                // the model predicts no decrease the objective can resolve: optimal to rounding.
                // Its minimizer is then as good as F to rounding, and sparser where the penalty's
                // share is below J's rounding (a tiny γ): it is the iterate kept, when it
                // stabilizes and the objective agrees.
                if d.fro() > 0.0 {
                    if let Some(cg) = prob.cost_grad_if_stabilizing(fd.as_ref())? {
                        let objt = cg.0 + gamma * weighted_norm(&fd, &w, br, bc);
                        if objt <= obj + DECREMENT_RTOL * obj.abs() {
                            self.f = fd;
                            self.cg = cg;
                        }
                    }
                }
                converged = true;
                break;
            }
            let mut s = 1.0;
            let mut accepted = None;
            for _ in 0..ARMIJO_MAX_HALVINGS {
                let ft = if s == 1.0 {
                    fd.clone()
                } else {
                    &self.f + &d * s
                };
                if let Some(cg) = prob.cost_grad_if_stabilizing(ft.as_ref())? {
                    let objt = cg.0 + gamma * weighted_norm(&ft, &w, br, bc);
                    if objt <= obj + NEWTON_SIGMA * s * delta {
                        accepted = Some((ft, cg));
                        break;
                    }
                }
                s *= 0.5;
            }
            let Some((ft, cg)) = accepted else { break };
            self.f = ft;
            self.cg = cg;
        }
        Ok(GammaResult {
            g: self.f.clone(),
            iterations: iters,
            converged,
        })
    }
}

/// The group soft threshold of `v` at `γ w_b / ρ` per block.
fn shrink(v: &Mat<f64>, gamma: f64, w: &Mat<f64>, rho: f64, (br, bc): (usize, usize)) -> Mat<f64> {
    let vn = block_norms(v, br, bc);
    Mat::from_fn(v.nrows(), v.ncols(), |i, j| {
        let (bi, bj) = (i / br, j / bc);
        let (nv, a) = (vn[(bi, bj)], gamma / rho * w[(bi, bj)]);
        if nv > a {
            v[(i, j)] * (1.0 - a / nv)
        } else {
            0.0
        }
    })
}

/// The proximal Newton direction `D = Z − F`: `Z` minimizes the model
/// `⟨∇J − 2 M F L, X⟩ + ⟨X, M X L⟩ + γ Σ_b w_b ‖X_b‖` (J's quadratic model about F, in X = F + D),
/// by ADMM on the split X = Z: the X-update `2 M X L + ρ X = ρ Z − Λ − C̃` by the factorization
/// of M and L made once per model ([`AmFactor`]), the Z-update a soft threshold, the dual
/// `Λ += ρ (X − Z)`; ρ starts at `2 tr(M)/m · tr(L)/n` and is balanced between the primal and
/// dual residuals (Boyd et al. 2011, §3.4.1). Stops when Z satisfies the model's optimality
/// conditions to the relative subgradient residual `rtol` (the measure of [`optimality`], with
/// the model's gradient `C̃ + 2 M Z L`: an inexact proximal Newton step with forcing term
/// `rtol`), or after [`INNER_MAX_ITER`] iterations (the line search then judges the direction).
/// Returns the direction and the iterations.
#[allow(clippy::too_many_arguments)]
fn model_direction(
    fac: &AmFactor,
    mm: &Mat<f64>,
    l: &Mat<f64>,
    grad: &Mat<f64>,
    f: &Mat<f64>,
    gamma: f64,
    w: &Mat<f64>,
    blocks: (usize, usize),
    (rtol, unit): (f64, f64),
    lam: &mut Mat<f64>,
    rho_io: &mut f64,
) -> Result<(Mat<f64>, usize)> {
    let n = l.nrows();
    let ctil = grad - (mm * f * l) * 2.0;
    let mean_l = (0..n).map(|k| l[(k, k)]).sum::<f64>() / n.max(1) as f64;
    let mut rho = if rho_io.is_finite() && *rho_io > 0.0 {
        *rho_io
    } else {
        (2.0 * fac.mean_mu() * mean_l).max(f64::MIN_POSITIVE)
    };
    let mut z = f.clone();
    let mut iters = 0;
    for it in 0..INNER_MAX_ITER {
        iters = it + 1;
        let rhs = &z * rho - &*lam - &ctil;
        let x = fac.solve(&rhs, rho)?;
        let v = &x + &*lam * (1.0 / rho);
        let z_new = shrink(&v, gamma, w, rho, blocks);
        *lam += (&x - &z_new) * rho;
        let r = (&x - &z_new).fro();
        let s = rho * (&z_new - &z).fro();
        z = z_new;
        let model_grad = &ctil + (mm * &z * l) * 2.0;
        if optimality(&z, &model_grad, gamma, w, blocks, unit) <= rtol {
            break;
        }
        if it % 5 == 4 {
            if r * rho > 10.0 * s {
                rho *= 2.0;
            } else if s > 10.0 * r * rho {
                rho *= 0.5;
            }
        }
    }
    *rho_io = rho;
    Ok((&z - f, iters))
}
