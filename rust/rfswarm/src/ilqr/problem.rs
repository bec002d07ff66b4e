//! The RFS control problem (CW dynamics of every component mean, the RFS cost, bounds), its options and solution.

use super::*;

/// Options of [`solve`]; defaults follow Tassa et al.
#[derive(Debug, Clone, PartialEq)]
pub struct IlqrOptions {
    /// iteration cap
    pub max_iter: usize,
    /// stop when the relative cost reduction of an accepted step is below this
    pub tol_cost: f64,
    /// stop when ‖k‖_∞ / (‖ū‖_∞ + 1e-12) is below this (feedforward vanishing)
    pub tol_grad: f64,
    /// initial regularization μ (μ·max(mean |diag Q_uu|, 2 mean diag R)·I is added to Q_uu); 0 (plain
    /// Newton steps until one fails) makes an LQ problem converge in one iteration
    pub mu0: f64,
    /// μ below this is set to 0
    pub mu_min: f64,
    /// μ above this ends the solve (no convergence)
    pub mu_max: f64,
    /// μ schedule factor
    pub mu_factor: f64,
    /// line-search acceptance on actual / expected reduction
    pub accept_ratio: f64,
    /// per-axis thrust bound `|u| ≤ u_max` on every control component (None: unbounded)
    pub u_max: Option<f64>,
}

impl Default for IlqrOptions {
    fn default() -> Self {
        Self {
            max_iter: 100,
            tol_cost: 1e-7,
            tol_grad: 1e-6,
            mu0: 0.0,
            mu_min: 1e-6,
            mu_max: 1e10,
            mu_factor: 1.6,
            accept_ratio: 1e-4,
            u_max: None,
        }
    }
}

/// The RFS control problem: N components with identical per-agent dynamics.
#[derive(Debug, Clone)]
pub struct RfsControlProblem {
    pub(super) nx: usize,
    pub(super) nu: usize,
    pub(super) n_agents: usize,
    pub(super) horizon: usize,
    pub(super) a: Vec<f64>,
    pub(super) b: Vec<f64>,
    pub(super) r: Vec<f64>,
    pub(super) alpha: f64,
    pub(super) terminal_weight: f64,
    pub(super) x0: Vec<f64>,
    pub(super) costs: Vec<RfsCost>,
    /// 2·trace(R)/nu: the unit of the regularization μ
    pub(super) r_scale: f64,
}

/// Result of [`solve`].
#[derive(Debug, Clone)]
pub struct IlqrSolution {
    /// nominal stacked means, (T+1) × (N·nx), row-major
    pub x: Vec<f64>,
    /// nominal controls, T × (N·nu)
    pub u: Vec<f64>,
    /// feedback gains K_k, T × (N·nu) × (N·nx), row-major: `gains[(k·m + i)·n + c] = K_k[i, c]`
    /// (m = N·nu, n = N·nx); one flat buffer, so that bindings hand it out without a copy
    pub gains: Vec<f64>,
    /// feedforward k_k of the last backward pass, T × (N·nu)
    pub feedforward: Vec<f64>,
    /// cost after each accepted iteration (first entry: the initial guess)
    pub cost_history: Vec<f64>,
    /// iterations performed
    pub iterations: usize,
    /// met a convergence criterion
    pub converged: bool,
    /// final regularization
    pub mu: f64,
}

impl RfsControlProblem {
    /// Build the problem. `a` (nx×nx), `b` (nx×nu), `r` (nu×nu, SPD) are per agent, row-major;
    /// `initial` is the swarm intensity at k = 0 (its means are the initial states, its
    /// covariances propagate with `P⁺ = A P Aᵀ + q` when `propagate_covariance`, `q` nx×nx PSD or
    /// empty, and stay fixed otherwise); `desired` holds the desired
    /// mixture at k = 0..=T (so T = desired.len() − 1).
    pub fn new(
        a: &[f64],
        b: &[f64],
        r: &[f64],
        q: &[f64],
        initial: &GaussianMixture,
        desired: &[GaussianMixture],
        alpha: f64,
        l2_weight: f64,
        terminal_weight: f64,
        propagate_covariance: bool,
    ) -> Result<Self> {
        let nx = initial.dim();
        check_len("A", a, nx * nx, alloc::format!("({nx}, {nx})"))?;
        check_finite("A", a)?;
        if b.is_empty() || !b.len().is_multiple_of(nx) {
            return Err(shape_err(
                "B",
                alloc::format!("({nx}, nu)"),
                alloc::format!("{} values", b.len()),
            ));
        }
        check_finite("B", b)?;
        let nu = b.len() / nx;
        check_len("R", r, nu * nu, alloc::format!("({nu}, {nu})"))?;
        crate::mixture::check_spd("R", 0, r, nu)?;
        if !terminal_weight.is_finite() || terminal_weight < 0.0 {
            return Err(invalid("terminal_weight", "must be finite and >= 0"));
        }
        if desired.len() < 2 {
            return Err(invalid(
                "desired",
                "need the desired mixture at k = 0..=T with T >= 1",
            ));
        }
        if let Some(k) = desired.iter().position(|g| g.dim() != nx) {
            return Err(shape_err(
                "desired",
                alloc::format!("mixtures of dimension {nx}"),
                alloc::format!("dimension {} at k = {k}", desired[k].dim()),
            ));
        }
        let horizon = desired.len() - 1;
        // covariance sequence, computed once (independent of the controls)
        let mut f = initial.clone();
        let mut costs = Vec::with_capacity(horizon + 1);
        let mut cache: Option<(usize, SelfInner)> = None;
        for (k, g) in desired.iter().enumerate() {
            // the desired mixture is often the same object at every step; reuse ⟨g, g⟩ when equal
            let si = match &cache {
                Some((kk, si)) if desired[*kk] == *g => *si,
                _ => {
                    let si = self_inner(g)?;
                    cache = Some((k, si));
                    si
                }
            };
            costs
                .push(RfsCost::with_self_inner(&f, g, alpha, Some(si))?.with_l2_weight(l2_weight)?);
            if k < horizon && propagate_covariance {
                f = f.propagate(a, &[], &[], q)?;
            }
        }
        Ok(Self {
            nx,
            nu,
            n_agents: initial.n_components(),
            horizon,
            a: a.to_vec(),
            b: b.to_vec(),
            r: r.to_vec(),
            alpha,
            terminal_weight,
            x0: initial.means().to_vec(),
            costs,
            r_scale: 2.0 * (0..nu).map(|i| r[i * nu + i]).sum::<f64>() / nu as f64,
        })
    }

    /// Horizon T.
    pub fn horizon(&self) -> usize {
        self.horizon
    }
    /// Number of agents (components) N.
    pub fn n_agents(&self) -> usize {
        self.n_agents
    }
    /// Per-agent state dimension.
    pub fn nx(&self) -> usize {
        self.nx
    }
    /// Per-agent control dimension.
    pub fn nu(&self) -> usize {
        self.nu
    }
    /// The quadratic weight α.
    pub fn alpha(&self) -> f64 {
        self.alpha
    }
    /// The prepared RFS cost at step k (0..=T).
    pub fn stage_cost(&self, k: usize) -> &RfsCost {
        &self.costs[k]
    }

    pub(super) fn step_into(&self, x: &[f64], u: &[f64], out: &mut [f64]) {
        let (nx, nu) = (self.nx, self.nu);
        for i in 0..self.n_agents {
            let xi = &x[i * nx..(i + 1) * nx];
            let ui = &u[i * nu..(i + 1) * nu];
            for r in 0..nx {
                let mut acc = 0.0;
                for c in 0..nx {
                    acc += self.a[r * nx + c] * xi[c];
                }
                for c in 0..nu {
                    acc += self.b[r * nu + c] * ui[c];
                }
                out[i * nx + r] = acc;
            }
        }
    }

    pub(super) fn control_cost(&self, u: &[f64]) -> f64 {
        let nu = self.nu;
        let mut s = 0.0;
        for i in 0..self.n_agents {
            let ui = &u[i * nu..(i + 1) * nu];
            for r in 0..nu {
                for c in 0..nu {
                    s += ui[r] * self.r[r * nu + c] * ui[c];
                }
            }
        }
        s
    }

    /// Roll out controls `u` (T × N·nu) from x0; returns the states and the total cost.
    pub fn rollout(&self, u: &[f64]) -> Result<(Vec<f64>, f64)> {
        let (n, m, t) = (
            self.n_agents * self.nx,
            self.n_agents * self.nu,
            self.horizon,
        );
        check_len("U", u, t * m, alloc::format!("({t}, {m})"))?;
        check_finite("U", u)?;
        let mut x = vec![0.0; (t + 1) * n];
        x[..n].copy_from_slice(&self.x0);
        for k in 0..t {
            let (cur, next) = x.split_at_mut((k + 1) * n);
            self.step_into(&cur[k * n..], &u[k * m..(k + 1) * m], &mut next[..n]);
        }
        let j = self.total_cost(&x, u)?;
        Ok((x, j))
    }

    /// Total cost of a trajectory.
    pub fn total_cost(&self, x: &[f64], u: &[f64]) -> Result<f64> {
        self.total_cost_with(x, u, &mut CostWork::default())
    }

    /// [`RfsControlProblem::total_cost`] with the caller's cost buffers (allocation-free).
    pub fn total_cost_with(&self, x: &[f64], u: &[f64], work: &mut CostWork) -> Result<f64> {
        let (n, m, t) = (
            self.n_agents * self.nx,
            self.n_agents * self.nu,
            self.horizon,
        );
        let mut j = 0.0;
        for k in 0..t {
            j += self.control_cost(&u[k * m..(k + 1) * m]);
            j += self.costs[k].eval_with(
                work,
                &x[k * n..(k + 1) * n],
                Derivatives::Value,
                &mut [],
                &mut [],
            )?;
        }
        j += self.terminal_weight
            * self.costs[t].eval_with(
                work,
                &x[t * n..(t + 1) * n],
                Derivatives::Value,
                &mut [],
                &mut [],
            )?;
        Ok(j)
    }

    /// Gradient of the total cost w.r.t. the control sequence (adjoint method), T × N·nu.
    pub fn control_gradient(&self, u: &[f64]) -> Result<Vec<f64>> {
        let (x, _) = self.rollout(u)?;
        let (n, m, t, nx, nu) = (
            self.n_agents * self.nx,
            self.n_agents * self.nu,
            self.horizon,
            self.nx,
            self.nu,
        );
        let mut lam = vec![0.0; n];
        let mut g = vec![0.0; n];
        self.costs[t].eval_into(&x[t * n..], Derivatives::Gradient, &mut lam, &mut [])?;
        for v in lam.iter_mut() {
            *v *= self.terminal_weight;
        }
        let mut out = vec![0.0; t * m];
        for k in (0..t).rev() {
            // dJ/du_k = 2 R u_k + Bᵀ λ_{k+1}
            for i in 0..self.n_agents {
                for c in 0..nu {
                    let mut acc = 0.0;
                    for rr in 0..nu {
                        acc += 2.0 * self.r[c * nu + rr] * u[k * m + i * nu + rr];
                    }
                    for rr in 0..nx {
                        acc += self.b[rr * nu + c] * lam[i * nx + rr];
                    }
                    out[k * m + i * nu + c] = acc;
                }
            }
            // λ_k = ∇D_k + Aᵀ λ_{k+1}
            self.costs[k].eval_into(
                &x[k * n..(k + 1) * n],
                Derivatives::Gradient,
                &mut g,
                &mut [],
            )?;
            let mut nl = vec![0.0; n];
            for i in 0..self.n_agents {
                for c in 0..nx {
                    let mut acc = g[i * nx + c];
                    for rr in 0..nx {
                        acc += self.a[rr * nx + c] * lam[i * nx + rr];
                    }
                    nl[i * nx + c] = acc;
                }
            }
            lam = nl;
        }
        Ok(out)
    }
}
