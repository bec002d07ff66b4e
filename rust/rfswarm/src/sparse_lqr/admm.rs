//! ADMM on J(F) + gamma g(G) along a warm-started gamma path (Lin, Fardad and Jovanovic).

use super::*;

/// The ADMM iterates carried from one γ to the next.
pub(super) struct AdmmState {
    /// the dense iterate F (stabilizing throughout)
    pub(super) f: Mat<f64>,
    /// the sparse iterate G
    g: Mat<f64>,
    /// the scaled dual Λ
    lam: Mat<f64>,
    /// penalty weights (block-major)
    w: Mat<f64>,
    /// (J, ∇J, P, L) at f, carried from one F-step to the next
    cg: CostGrad,
}

impl AdmmState {
    pub(super) fn new(
        prob: &LqrProblem,
        f: Mat<f64>,
        (br, bc): (usize, usize),
        opt: &SparseLqrOptions,
    ) -> Result<Self> {
        let cg = prob.cost_grad(f.as_ref())?;
        let w = penalty_weights(&f, br, bc, opt);
        Ok(Self {
            g: f.clone(),
            lam: Mat::zeros(f.nrows(), f.ncols()),
            f,
            w,
            cg,
        })
    }

    /// ADMM iterations at one γ, from where the previous γ ended.
    pub(super) fn gamma(
        &mut self,
        prob: &LqrProblem,
        gamma: f64,
        (br, bc): (usize, usize),
        opt: &SparseLqrOptions,
    ) -> Result<GammaResult> {
        let (m, n) = (prob.m(), prob.n());
        let rho = opt.rho;
        let mut converged = false;
        let mut iters = 0;
        for k in 0..opt.max_iter {
            crate::budget::checkpoint()?;
            iters = k + 1;
            // F-step
            let u = &self.g - &self.lam * (1.0 / rho);
            let cg = core::mem::replace(&mut self.cg, (0.0, Mat::new(), Mat::new(), Mat::new()));
            (self.f, self.cg) = f_step(prob, &self.f, cg, &u, rho, opt.inner_max_iter)?;
            // G-step
            let v = &self.f + &self.lam * (1.0 / rho);
            let g_old = self.g.clone();
            let vn = block_norms(&v, br, bc);
            let thr = crate::math::sqrt(2.0 * gamma / rho);
            let w = &self.w;
            self.g = Mat::from_fn(m, n, |i, j| {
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
            self.lam += (&self.f - &self.g) * rho;
            if opt.penalty == Penalty::WeightedL1 {
                self.w = penalty_weights(&self.f, br, bc, opt);
            }
            let r1 = (&self.f - &self.g).fro();
            let r2 = (&self.g - &g_old).fro();
            if r1 < opt.eps && r2 < opt.eps {
                converged = true;
                break;
            }
        }
        Ok(GammaResult {
            g: self.g.clone(),
            iterations: iters,
            converged,
        })
    }
}
