//! The structured RFS control solver for large swarms: trust-region Newton–CG on the controls.
//!
//! The swarm dynamics are `I_N ⊗ A`, `I_N ⊗ B`, so every trajectory is linear in its agent's own
//! controls and the Newton system of `J(U)` never needs a dense matrix:
//!
//! - **Hessian–vector products** `∇²J·v` by a forward sweep (`δx_{k+1} = A δx_k + B v_k` per
//!   agent), the block-sparse cost Hessians `H_k δx_k` on the neighbour graph
//!   ([`crate::cost::LocalCost`]), and an adjoint sweep (`μ_k = H_k δx_k + Aᵀ μ_{k+1}`,
//!   `(∇²J v)_k = 2R v_k + Bᵀ μ_{k+1}`): O(T·N·k) each. This is the exact Hessian of `J` (the
//!   dynamics are linear, so Gauss–Newton and Newton coincide), the same model iLQR's backward
//!   pass minimizes.
//! - **Preconditioner**: the same problem with each `H_k` replaced by its diagonal blocks,
//!   projected to positive semidefinite, is N independent LQ problems; one Riccati sweep per
//!   agent factors it and two sweeps apply its inverse (an exact solver for the block-diagonal
//!   part, the structured preconditioner of Zafar & Manchester 2023).
//! - **Trust region** (Steihaug–Toint CG in the preconditioner's norm, Conn, Gould & Toint 2000,
//!   alg. 7.5.1): negative curvature of the nonconvex L2² terms ends CG on the trust-region
//!   boundary instead of breaking the step.
//! - **Thrust limits** `|u| ≤ u_max`: variables on a bound whose gradient points outward are
//!   held; CG runs on the free ones and the trial point is projected onto the box.
//!
//! Memory is O(T·N·k): the stage Hessians on the neighbour pattern, per-agent Riccati factors
//! and a few control-sized vectors; no gains are formed.

use super::*;
use crate::cost::{BlockHessian, LocalCost, LocalWork};

/// Options of [`solve_newton`].
#[derive(Debug, Clone, PartialEq)]
pub struct NewtonOptions {
    /// outer (Newton) iteration cap
    pub max_iter: usize,
    /// stop when an accepted step reduces the cost by less than this, relatively
    pub tol_cost: f64,
    /// stop when an interior Newton step's ‖s‖_∞ is below this times ‖U‖_∞ (the iLQR rule)
    pub tol_grad: f64,
    /// CG iterations per Newton step
    pub max_cg: usize,
    /// acceptance threshold on actual / predicted reduction
    pub accept_ratio: f64,
    /// CG stops when the preconditioned residual is below `min(forcing, sqrt(‖g‖/‖g₀‖))` of the
    /// gradient's (Eisenstat–Walker-type forcing: superlinear convergence near the solution)
    pub forcing: f64,
    /// per-axis thrust bound (None: unbounded)
    pub u_max: Option<f64>,
}

impl Default for NewtonOptions {
    fn default() -> Self {
        Self {
            max_iter: 200,
            tol_cost: 1e-7,
            tol_grad: 1e-6,
            max_cg: 200,
            accept_ratio: 1e-4,
            forcing: 0.1,
            u_max: None,
        }
    }
}

/// One line of progress, reported after every outer iteration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NewtonProgress {
    /// outer iteration (1-based)
    pub iteration: usize,
    /// cost after the iteration
    pub cost: f64,
    /// ‖∇J‖₂ at the start of the iteration (free variables under thrust limits)
    pub grad_norm: f64,
    /// CG iterations of this outer iteration
    pub cg_iterations: usize,
    /// trust-region radius after the iteration
    pub radius: f64,
    /// whether the step was accepted
    pub accepted: bool,
}

/// Result of [`solve_newton`].
#[derive(Debug, Clone)]
pub struct NewtonSolution {
    /// nominal stacked means, (T+1) × (N·nx)
    pub x: Vec<f64>,
    /// controls, T × (N·nu)
    pub u: Vec<f64>,
    /// cost after each accepted step (first entry: the initial guess)
    pub cost_history: Vec<f64>,
    /// outer iterations
    pub iterations: usize,
    /// met a convergence criterion
    pub converged: bool,
    /// CG iterations in all
    pub cg_iterations: usize,
    /// ‖∇J‖₂ (free variables) at the returned controls
    pub grad_norm: f64,
    /// ‖∇J‖₂ at the initial guess
    pub grad_norm0: f64,
}

/// The RFS control problem with truncated stage costs (see [`LocalCost`]).
#[derive(Debug, Clone)]
pub struct StructuredProblem {
    nx: usize,
    nu: usize,
    n_agents: usize,
    horizon: usize,
    a: Vec<f64>,
    b: Vec<f64>,
    r: Vec<f64>,
    terminal_weight: f64,
    x0: Vec<f64>,
    stages: Vec<LocalCost>,
}

impl StructuredProblem {
    /// As [`RfsControlProblem::new`], with every stage cost a [`LocalCost`] of tolerance `tol`.
    #[allow(clippy::too_many_arguments)]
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
        tol: f64,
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
        if !q.is_empty() {
            check_len("Q", q, nx * nx, alloc::format!("({nx}, {nx})"))?;
        }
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
        let mut fs = Vec::with_capacity(horizon + 1);
        let mut f = initial.clone();
        for k in 0..=horizon {
            crate::budget::checkpoint()?;
            fs.push(f.clone());
            if k < horizon && propagate_covariance {
                f = f.propagate(a, &[], &[], q)?;
            }
        }
        let stages = crate::par::par_map(
            horizon + 1,
            (horizon + 1) * initial.n_components(),
            4096,
            |k| LocalCost::new(&fs[k], &desired[k], alpha, l2_weight, tol),
        )
        .into_iter()
        .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            nx,
            nu,
            n_agents: initial.n_components(),
            horizon,
            a: a.to_vec(),
            b: b.to_vec(),
            r: r.to_vec(),
            terminal_weight,
            x0: initial.means().to_vec(),
            stages,
        })
    }

    /// Horizon T.
    pub fn horizon(&self) -> usize {
        self.horizon
    }
    /// Number of agents N.
    pub fn n_agents(&self) -> usize {
        self.n_agents
    }
    /// The stage cost at step k (0..=T).
    pub fn stage_cost(&self, k: usize) -> &LocalCost {
        &self.stages[k]
    }

    fn dims(&self) -> (usize, usize, usize) {
        (
            self.n_agents * self.nx,
            self.n_agents * self.nu,
            self.horizon,
        )
    }

    /// Per agent: `x_{k+1} = A x_k + B u_k` from `x0` (None: zero), `u` agent-major
    /// (N × T × nu), `out` agent-major (N × (T+1) × nx).
    fn forward(&self, x0: Option<&[f64]>, u: &[f64], out: &mut [f64]) {
        let (nx, nu, t) = (self.nx, self.nu, self.horizon);
        let work = self.n_agents * t * nx * (nx + nu);
        for_agents(out, (t + 1) * nx, work, |i, xa| {
            let ua = &u[i * t * nu..(i + 1) * t * nu];
            match x0 {
                Some(x) => xa[..nx].copy_from_slice(&x[i * nx..(i + 1) * nx]),
                None => xa[..nx].fill(0.0),
            }
            for k in 0..t {
                let (cur, next) = xa.split_at_mut((k + 1) * nx);
                let xk = &cur[k * nx..];
                for r in 0..nx {
                    let mut acc = 0.0;
                    for c in 0..nx {
                        acc += self.a[r * nx + c] * xk[c];
                    }
                    for c in 0..nu {
                        acc += self.b[r * nu + c] * ua[k * nu + c];
                    }
                    next[r] = acc;
                }
            }
        });
    }

    /// Per agent: `λ_T = y_T`, `out_k = 2R v_k + Bᵀ λ_{k+1}`, `λ_k = y_k + Aᵀ λ_{k+1}`; `y`
    /// agent-major (N × (T+1) × nx), `v` and `out` agent-major (N × T × nu).
    fn adjoint(&self, y: &[f64], v: &[f64], out: &mut [f64]) {
        let (nx, nu, t) = (self.nx, self.nu, self.horizon);
        let work = self.n_agents * t * nx * (nx + nu);
        for_agents(out, t * nu, work, |i, oa| {
            let ya = &y[i * (t + 1) * nx..(i + 1) * (t + 1) * nx];
            let va = &v[i * t * nu..(i + 1) * t * nu];
            let mut lam = [0.0_f64; 32];
            let mut nl = [0.0_f64; 32];
            let mut lam_v = Vec::new();
            let mut nl_v = Vec::new();
            let lam = crate::linalg::small::scratch(&mut lam, &mut lam_v, nx);
            let nl = crate::linalg::small::scratch(&mut nl, &mut nl_v, nx);
            lam.copy_from_slice(&ya[t * nx..(t + 1) * nx]);
            for k in (0..t).rev() {
                for c in 0..nu {
                    let mut acc = 0.0;
                    for rr in 0..nu {
                        acc += 2.0 * self.r[c * nu + rr] * va[k * nu + rr];
                    }
                    for rr in 0..nx {
                        acc += self.b[rr * nu + c] * lam[rr];
                    }
                    oa[k * nu + c] = acc;
                }
                for c in 0..nx {
                    let mut acc = ya[k * nx + c];
                    for rr in 0..nx {
                        acc += self.a[rr * nx + c] * lam[rr];
                    }
                    nl[c] = acc;
                }
                lam.copy_from_slice(nl);
            }
        });
    }

    /// `Σ_i u_iᵀ R u_i` over agent-major controls.
    fn control_cost(&self, u: &[f64]) -> f64 {
        let nu = self.nu;
        u.chunks_exact(nu)
            .map(|ui| {
                let mut s = 0.0;
                for r in 0..nu {
                    for c in 0..nu {
                        s += ui[r] * self.r[r * nu + c] * ui[c];
                    }
                }
                s
            })
            .sum()
    }

    /// The stage costs at the step-major states `xs` ((T+1) × N·nx), with derivatives into `bufs`
    /// when asked (steps 1..=T; step 0 does not depend on the controls). Returns Σ_k w_k D_k.
    fn stage_values(&self, xs: &[f64], bufs: &mut [StageBuf], deriv: Derivatives) -> Result<f64> {
        let (n, _, t) = self.dims();
        let work = (t + 1) * self.n_agents * 64;
        let vals = crate::par::par_map_mut(bufs, work, 4096, |k, buf| -> Result<f64> {
            let d = if k == 0 { Derivatives::Value } else { deriv };
            let StageBuf { grad, hess, work } = buf;
            grad.resize(if d >= Derivatives::Gradient { n } else { 0 }, 0.0);
            let h = if d >= Derivatives::Hessian {
                Some(hess)
            } else {
                None
            };
            self.stages[k].eval_into(&xs[k * n..(k + 1) * n], d, grad, h, work)
        });
        let mut total = 0.0;
        for (k, v) in vals.into_iter().enumerate() {
            let w = if k == t { self.terminal_weight } else { 1.0 };
            total += w * v?;
        }
        Ok(total)
    }

    /// Roll out agent-major controls: the step-major states and the total cost.
    fn rollout(&self, u: &[f64], ws: &mut Newton) -> Result<(Vec<f64>, f64)> {
        let (n, _, t) = self.dims();
        self.forward(Some(&self.x0), u, &mut ws.xa);
        let mut xs = vec![0.0; (t + 1) * n];
        transpose_into(&ws.xa, self.n_agents, t + 1, self.nx, &mut xs);
        let j = self.control_cost(u) + self.stage_values(&xs, &mut ws.bufs, Derivatives::Value)?;
        Ok((xs, j))
    }

    /// Total cost of step-major controls (T × N·nu).
    pub fn cost(&self, u: &[f64]) -> Result<f64> {
        let (_, m, t) = self.dims();
        check_len("U", u, t * m, alloc::format!("({t}, {m})"))?;
        check_finite("U", u)?;
        let mut ws = Newton::new(self);
        let mut ua = vec![0.0; t * m];
        transpose_into(u, t, self.n_agents, self.nu, &mut ua);
        Ok(self.rollout(&ua, &mut ws)?.1)
    }

    /// Gradient of the total cost w.r.t. step-major controls (T × N·nu).
    pub fn gradient(&self, u: &[f64]) -> Result<Vec<f64>> {
        let (_, m, t) = self.dims();
        check_len("U", u, t * m, alloc::format!("({t}, {m})"))?;
        check_finite("U", u)?;
        let mut ws = Newton::new(self);
        let mut ua = vec![0.0; t * m];
        transpose_into(u, t, self.n_agents, self.nu, &mut ua);
        let (xs, _) = self.rollout(&ua, &mut ws)?;
        self.stage_values(&xs, &mut ws.bufs, Derivatives::Gradient)?;
        let mut g = vec![0.0; t * m];
        self.grad_into(&ua, &mut ws, &mut g);
        let mut out = vec![0.0; t * m];
        transpose_into(&g, self.n_agents, t, self.nu, &mut out);
        Ok(out)
    }

    /// Hessian–vector product of the total cost at step-major controls `u` along step-major `v`.
    pub fn hessian_vector(&self, u: &[f64], v: &[f64]) -> Result<Vec<f64>> {
        let (_, m, t) = self.dims();
        check_len("U", u, t * m, alloc::format!("({t}, {m})"))?;
        check_len("v", v, t * m, alloc::format!("({t}, {m})"))?;
        check_finite("U", u)?;
        check_finite("v", v)?;
        let mut ws = Newton::new(self);
        let (mut ua, mut va) = (vec![0.0; t * m], vec![0.0; t * m]);
        transpose_into(u, t, self.n_agents, self.nu, &mut ua);
        transpose_into(v, t, self.n_agents, self.nu, &mut va);
        let (xs, _) = self.rollout(&ua, &mut ws)?;
        self.stage_values(&xs, &mut ws.bufs, Derivatives::Hessian)?;
        let mut hv = vec![0.0; t * m];
        self.hess_vec(&va, &mut ws, &mut hv);
        let mut out = vec![0.0; t * m];
        transpose_into(&hv, self.n_agents, t, self.nu, &mut out);
        Ok(out)
    }

    /// The gradient (agent-major) from the stage gradients in `ws.bufs`.
    fn grad_into(&self, u: &[f64], ws: &mut Newton, out: &mut [f64]) {
        let (n, _, t) = self.dims();
        ws.ys.fill(0.0);
        for k in 1..=t {
            let w = if k == t { self.terminal_weight } else { 1.0 };
            for (o, g) in ws.ys[k * n..(k + 1) * n].iter_mut().zip(&ws.bufs[k].grad) {
                *o = w * g;
            }
        }
        transpose_into(&ws.ys, t + 1, self.n_agents, self.nx, &mut ws.ya);
        self.adjoint(&ws.ya, u, out);
    }

    /// `out = ∇²J v` (agent-major) with the stage Hessians in `ws.bufs`.
    fn hess_vec(&self, v: &[f64], ws: &mut Newton, out: &mut [f64]) {
        let (n, _, t) = self.dims();
        self.forward(None, v, &mut ws.xa);
        transpose_into(&ws.xa, self.n_agents, t + 1, self.nx, &mut ws.xs);
        let (xs, bufs, tw) = (&ws.xs, &ws.bufs, self.terminal_weight);
        let work = t * (n * self.nx + bufs.get(1).map_or(0, |b| b.hess.pairs().len()) * 72);
        for_agents(&mut ws.ys, n, work, |k, yk| {
            yk.fill(0.0);
            if k > 0 {
                let w = if k == t { tw } else { 1.0 };
                bufs[k].hess.apply_add(&xs[k * n..(k + 1) * n], yk, w);
            }
        });
        transpose_into(&ws.ys, t + 1, self.n_agents, self.nx, &mut ws.ya);
        self.adjoint(&ws.ya, v, out);
    }
}

/// One stage's derivative buffers.
#[derive(Debug, Clone, Default)]
struct StageBuf {
    grad: Vec<f64>,
    hess: BlockHessian,
    work: LocalWork,
}

/// The solver's workspace.
struct Newton {
    bufs: Vec<StageBuf>,
    /// agent-major states / sensitivities, N × (T+1) × nx
    xa: Vec<f64>,
    /// step-major sensitivities and stage products, (T+1) × N·nx
    xs: Vec<f64>,
    ys: Vec<f64>,
    /// agent-major stage products
    ya: Vec<f64>,
}

impl Newton {
    fn new(p: &StructuredProblem) -> Self {
        let (n, _, t) = p.dims();
        Self {
            bufs: vec![StageBuf::default(); t + 1],
            xa: vec![0.0; (t + 1) * n],
            xs: vec![0.0; (t + 1) * n],
            ys: vec![0.0; (t + 1) * n],
            ya: vec![0.0; (t + 1) * n],
        }
    }
}

/// `out[j][i][·] = a[i][j][·]` for `a` of `rows × cols` blocks of `w` values.
fn transpose_into(a: &[f64], rows: usize, cols: usize, w: usize, out: &mut [f64]) {
    for i in 0..rows {
        for j in 0..cols {
            out[(j * rows + i) * w..(j * rows + i + 1) * w]
                .copy_from_slice(&a[(i * cols + j) * w..(i * cols + j + 1) * w]);
        }
    }
}

/// `f(i, chunk_i)` over the chunks of `len` values of `buf`, in parallel above a work threshold.
fn for_agents<F: Fn(usize, &mut [f64]) + Sync + Send>(
    buf: &mut [f64],
    len: usize,
    work: usize,
    f: F,
) {
    #[cfg(feature = "parallel")]
    if crate::par::parallel(work, crate::par::PHD_MIN_WORK / 8) {
        use rayon::prelude::*;
        buf.par_chunks_mut(len)
            .enumerate()
            .for_each(|(i, c)| f(i, c));
        return;
    }
    let _ = work;
    for (i, c) in buf.chunks_mut(len).enumerate() {
        f(i, c);
    }
}

/// The block-diagonal preconditioner: per agent and step, the Riccati gain K (nu × nx) and
/// `Quu⁻¹` (nu × nu) of the LQ problem whose state weights are the PSD parts of the diagonal
/// cost-Hessian blocks.
struct Precond {
    /// agent-major: N × T × (nu·nx + nu²)
    fac: Vec<f64>,
}

impl Precond {
    fn build(p: &StructuredProblem, bufs: &[StageBuf]) -> Result<Self> {
        let (nx, nu, t, na) = (p.nx, p.nu, p.horizon, p.n_agents);
        let per = nu * nx + nu * nu;
        let what = "the preconditioner (N·T Riccati factors)";
        let mut fac =
            crate::budget::try_vec(crate::budget::count(&[na, t, per], what)?, 0.0, what)?;
        let work = na * t * nx * nx * nx * 8;
        let bad = core::sync::atomic::AtomicBool::new(false);
        for_agents(&mut fac, t * per, work, |i, fa| {
            let mut v = vec![0.0; nx * nx];
            let mut q = vec![0.0; nx * nx];
            let mut va = vec![0.0; nx * nx];
            let mut quu = vec![0.0; nu * nu];
            let mut qux = vec![0.0; nu * nx];
            let mut winv = vec![0.0; nu * nu];
            let dd = nx * nx;
            // V_T = PSD(w_T H_T[i, i])
            psd_part(
                &bufs[t].hess.diagonal_blocks()[i * dd..(i + 1) * dd],
                p.terminal_weight,
                nx,
                &mut v,
            );
            for k in (0..t).rev() {
                // VA = V A, Quu = 2R + Bᵀ V B, Qux = Bᵀ V A
                for r in 0..nx {
                    for c in 0..nx {
                        let mut acc = 0.0;
                        for l in 0..nx {
                            acc += v[r * nx + l] * p.a[l * nx + c];
                        }
                        va[r * nx + c] = acc;
                    }
                }
                for r in 0..nu {
                    for c in 0..nx {
                        let mut acc = 0.0;
                        for l in 0..nx {
                            acc += p.b[l * nu + r] * va[l * nx + c];
                        }
                        qux[r * nx + c] = acc;
                    }
                    for c in 0..nu {
                        let mut acc = 2.0 * p.r[r * nu + c];
                        for l in 0..nx {
                            let mut vb = 0.0;
                            for m in 0..nx {
                                vb += v[l * nx + m] * p.b[m * nu + c];
                            }
                            acc += p.b[l * nu + r] * vb;
                        }
                        quu[r * nu + c] = acc;
                    }
                }
                for r in 0..nu {
                    for c in 0..r {
                        let s = 0.5 * (quu[r * nu + c] + quu[c * nu + r]);
                        quu[r * nu + c] = s;
                        quu[c * nu + r] = s;
                    }
                }
                let slot = &mut fa[k * per..(k + 1) * per];
                let (kg, qi) = slot.split_at_mut(nu * nx);
                qi.copy_from_slice(&quu);
                if crate::linalg::small::spd_inverse::<0>(qi, nu, &mut winv).is_none() {
                    bad.store(true, core::sync::atomic::Ordering::Relaxed);
                    return;
                }
                // K = −Quu⁻¹ Qux
                for r in 0..nu {
                    for c in 0..nx {
                        let mut acc = 0.0;
                        for l in 0..nu {
                            acc -= qi[r * nu + l] * qux[l * nx + c];
                        }
                        kg[r * nx + c] = acc;
                    }
                }
                if k == 0 {
                    break;
                }
                // V_k = Q_k + Aᵀ V A + Quxᵀ K
                psd_part(
                    &bufs[k].hess.diagonal_blocks()[i * dd..(i + 1) * dd],
                    1.0,
                    nx,
                    &mut q,
                );
                for r in 0..nx {
                    for c in 0..nx {
                        let mut acc = q[r * nx + c];
                        for l in 0..nx {
                            acc += p.a[l * nx + r] * va[l * nx + c];
                        }
                        for l in 0..nu {
                            acc += qux[l * nx + r] * kg[l * nx + c];
                        }
                        v[r * nx + c] = acc;
                    }
                }
                for r in 0..nx {
                    for c in 0..r {
                        let s = 0.5 * (v[r * nx + c] + v[c * nx + r]);
                        v[r * nx + c] = s;
                        v[c * nx + r] = s;
                    }
                }
            }
        });
        if bad.into_inner() {
            return Err(Error::NotPositiveDefinite {
                arg: "the preconditioner's Quu (2R + BᵀVB)".into(),
                index: 0,
            });
        }
        Ok(Self { fac })
    }

    /// `out = M⁻¹ r` (agent-major).
    fn apply(&self, p: &StructuredProblem, r: &[f64], out: &mut [f64]) {
        let (nx, nu, t) = (p.nx, p.nu, p.horizon);
        let per = nu * nx + nu * nu;
        let work = p.n_agents * t * (nx * nx + 2 * nu * nx) * 2;
        for_agents(out, t * nu, work, |i, oa| {
            let fa = &self.fac[i * t * per..(i + 1) * t * per];
            let ra = &r[i * t * nu..(i + 1) * t * nu];
            let mut s = vec![0.0; nx];
            let mut ns = vec![0.0; nx];
            let mut qu = vec![0.0; nu];
            // backward: qu = −r_k + Bᵀ s, kff_k = −Quu⁻¹ qu (kept in `oa`), s ← Aᵀ s + Kᵀ qu
            for k in (0..t).rev() {
                let (kg, qi) = fa[k * per..(k + 1) * per].split_at(nu * nx);
                for c in 0..nu {
                    let mut acc = -ra[k * nu + c];
                    for l in 0..nx {
                        acc += p.b[l * nu + c] * s[l];
                    }
                    qu[c] = acc;
                }
                for c in 0..nu {
                    let mut acc = 0.0;
                    for l in 0..nu {
                        acc -= qi[c * nu + l] * qu[l];
                    }
                    oa[k * nu + c] = acc;
                }
                for c in 0..nx {
                    let mut acc = 0.0;
                    for l in 0..nx {
                        acc += p.a[l * nx + c] * s[l];
                    }
                    for l in 0..nu {
                        acc += kg[l * nx + c] * qu[l];
                    }
                    ns[c] = acc;
                }
                s.copy_from_slice(&ns);
            }
            // forward: v_k = kff_k + K_k δx_k, δx_{k+1} = A δx_k + B v_k
            let mut dx = vec![0.0; nx];
            let mut ndx = vec![0.0; nx];
            for k in 0..t {
                let kg = &fa[k * per..k * per + nu * nx];
                for c in 0..nu {
                    let mut acc = oa[k * nu + c];
                    for l in 0..nx {
                        acc += kg[c * nx + l] * dx[l];
                    }
                    oa[k * nu + c] = acc;
                }
                for rr in 0..nx {
                    let mut acc = 0.0;
                    for l in 0..nx {
                        acc += p.a[rr * nx + l] * dx[l];
                    }
                    for l in 0..nu {
                        acc += p.b[rr * nu + l] * oa[k * nu + l];
                    }
                    ndx[rr] = acc;
                }
                dx.copy_from_slice(&ndx);
            }
        });
    }
}

/// `out = w · PSD(sym(h))`: the symmetric part with negative eigenvalues set to zero (Jacobi
/// eigenvalues when a Cholesky test fails).
fn psd_part(h: &[f64], w: f64, d: usize, out: &mut [f64]) {
    for r in 0..d {
        for c in 0..d {
            out[r * d + c] = 0.5 * w * (h[r * d + c] + h[c * d + r]);
        }
    }
    let tr: f64 = (0..d).map(|i| out[i * d + i].abs()).sum::<f64>();
    let mut test = out.to_vec();
    for i in 0..d {
        test[i * d + i] += 1e-12 * tr + f64::MIN_POSITIVE;
    }
    if crate::linalg::small::cholesky::<0>(&mut test, d).is_some() {
        return;
    }
    let (vals, vecs) = jacobi_eigen(out, d);
    for r in 0..d {
        for c in 0..d {
            let mut acc = 0.0;
            for l in 0..d {
                if vals[l] > 0.0 {
                    acc += vecs[r * d + l] * vals[l] * vecs[c * d + l];
                }
            }
            out[r * d + c] = acc;
        }
    }
}

/// Eigenvalues and eigenvectors (columns) of a small symmetric matrix by cyclic Jacobi rotations.
fn jacobi_eigen(m: &[f64], d: usize) -> (Vec<f64>, Vec<f64>) {
    let mut a = m[..d * d].to_vec();
    let mut v = vec![0.0; d * d];
    for i in 0..d {
        v[i * d + i] = 1.0;
    }
    for _sweep in 0..100 {
        let off: f64 = (0..d)
            .flat_map(|r| (0..d).filter(move |&c| c != r).map(move |c| (r, c)))
            .map(|(r, c)| a[r * d + c] * a[r * d + c])
            .sum();
        let scale: f64 = a.iter().map(|x| x * x).sum();
        if off <= 1e-30 * scale || off == 0.0 {
            break;
        }
        for p in 0..d {
            for q in p + 1..d {
                let apq = a[p * d + q];
                if apq == 0.0 {
                    continue;
                }
                let theta = 0.5 * (a[q * d + q] - a[p * d + p]) / apq;
                let sgn = if theta >= 0.0 { 1.0 } else { -1.0 };
                let t = if theta.abs() > 1e150 {
                    0.5 / theta
                } else {
                    sgn / (theta.abs() + crate::math::sqrt(theta * theta + 1.0))
                };
                let c = 1.0 / crate::math::sqrt(t * t + 1.0);
                let s = t * c;
                for k in 0..d {
                    let (akp, akq) = (a[k * d + p], a[k * d + q]);
                    a[k * d + p] = c * akp - s * akq;
                    a[k * d + q] = s * akp + c * akq;
                }
                for k in 0..d {
                    let (apk, aqk) = (a[p * d + k], a[q * d + k]);
                    a[p * d + k] = c * apk - s * aqk;
                    a[q * d + k] = s * apk + c * aqk;
                }
                for k in 0..d {
                    let (vkp, vkq) = (v[k * d + p], v[k * d + q]);
                    v[k * d + p] = c * vkp - s * vkq;
                    v[k * d + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    ((0..d).map(|i| a[i * d + i]).collect(), v)
}

fn dotv(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn norm_inf(a: &[f64]) -> f64 {
    a.iter().fold(0.0_f64, |m, v| m.max(v.abs()))
}

/// Progress callback of [`solve_newton`] (an error stops the solve with that error).
pub type NewtonCallback<'a> = dyn FnMut(&NewtonProgress) -> Result<()> + 'a;

/// Solve the structured RFS control problem from step-major controls `u0` (T × N·nu; empty:
/// zeros) by trust-region Newton–CG (module documentation).
pub fn solve_newton(
    p: &StructuredProblem,
    u0: &[f64],
    opt: &NewtonOptions,
    progress: Option<&mut NewtonCallback<'_>>,
) -> Result<NewtonSolution> {
    let (n, m, t) = p.dims();
    let _ = n;
    if let Some(umax) = opt.u_max {
        if !umax.is_finite() || umax <= 0.0 {
            return Err(invalid("u_max", "must be finite and > 0"));
        }
    }
    if opt.max_cg == 0 {
        return Err(invalid("max_cg", "must be >= 1"));
    }
    for (name, v) in [("tol_cost", opt.tol_cost), ("tol_grad", opt.tol_grad)] {
        if !v.is_finite() || v < 0.0 {
            return Err(invalid(name, "must be finite and >= 0"));
        }
    }
    if !(opt.forcing.is_finite() && opt.forcing > 0.0 && opt.forcing < 1.0) {
        return Err(invalid("forcing", "must be in (0, 1)"));
    }
    if !(opt.accept_ratio.is_finite() && (0.0..0.25).contains(&opt.accept_ratio)) {
        return Err(invalid("accept_ratio", "must be in [0, 0.25)"));
    }
    if !u0.is_empty() {
        check_len("U0", u0, t * m, alloc::format!("({t}, {m})"))?;
        check_finite("U0", u0)?;
    }
    let mut progress = progress;
    let size = t * m;
    let mut u = vec![0.0; size];
    if !u0.is_empty() {
        transpose_into(u0, t, p.n_agents, p.nu, &mut u);
    }
    let clamp = |v: f64| match opt.u_max {
        Some(b) => v.max(-b).min(b),
        None => v,
    };
    for v in u.iter_mut() {
        *v = clamp(*v);
    }
    let mut ws = Newton::new(p);
    let (mut xs, mut j) = p.rollout(&u, &mut ws)?;
    let mut history = vec![j];
    let mut g = vec![0.0; size];
    let mut free = vec![true; size];
    let mut r = vec![0.0; size];
    let mut v = CgVecs {
        z: vec![0.0; size],
        y: vec![0.0; size],
        p: vec![0.0; size],
        hp: vec![0.0; size],
        hz: vec![0.0; size],
    };
    let mut eps = 0.0;
    let mut s_step = vec![0.0; size];
    // the first step is the full Newton step (as iLQR's first pass with μ = 0) unless it fails
    let mut radius = f64::INFINITY;
    let mut converged = false;
    let mut iterations = 0;
    let mut cg_total = 0;
    let mut grad_norm = 0.0;
    let mut grad_norm0 = f64::NAN;
    let mut gm0 = f64::NAN;
    // derivatives at the current point are fresh after every accepted step
    let mut fresh = false;
    let mut pre = Precond { fac: Vec::new() };
    'outer: while iterations < opt.max_iter {
        crate::budget::checkpoint()?;
        iterations += 1;
        if !fresh {
            p.stage_values(&xs, &mut ws.bufs, Derivatives::Hessian)?;
            p.grad_into(&u, &mut ws, &mut g);
            pre = Precond::build(p, &ws.bufs)?;
            if let Some(b) = opt.u_max {
                // Bertsekas' ε-active set: components within ε of a bound whose gradient points
                // outward are held, ε = min(b/10, ‖u − P(u − M⁻¹g)‖_∞) (a projected step along
                // the block-diagonal Newton direction)
                pre.apply(p, &g, &mut v.y);
                let w = u
                    .iter()
                    .zip(&v.y)
                    .fold(0.0_f64, |a, (&ui, &di)| a.max((ui - clamp(ui - di)).abs()));
                eps = w.min(0.1 * b);
                for ((f, &gi), &ui) in free.iter_mut().zip(&g).zip(&u) {
                    *f = !((ui >= b - eps && gi < 0.0) || (ui <= -b + eps && gi > 0.0));
                }
            }
            for (gi, &f) in g.iter_mut().zip(&free) {
                if !f {
                    *gi = 0.0;
                }
            }
            fresh = true;
        }
        let pre_ref = &pre;
        grad_norm = crate::math::sqrt(dotv(&g, &g));
        if grad_norm0.is_nan() {
            grad_norm0 = grad_norm;
        }
        // ---- the step: Steihaug–Toint CG on the free components; under thrust limits, free
        // components on a bound that the step pushes outward are held and CG is rerun ----
        let mut cg = 0;
        let mut rounds = 0;
        let (boundary, zmz) = loop {
            r.copy_from_slice(&g);
            pre_ref.apply(p, &r, &mut v.y);
            mask(&free, &mut v.y, opt.u_max.is_some());
            let ry = dotv(&r, &v.y);
            if ry.is_nan() || ry <= 0.0 || grad_norm == 0.0 {
                converged = true;
                break 'outer;
            }
            let gmg = crate::math::sqrt(ry);
            if gm0.is_nan() {
                gm0 = gmg;
            }
            let forcing = crate::math::sqrt(gmg / gm0).min(opt.forcing);
            let (c, boundary, zmz) = steihaug(
                p,
                &mut ws,
                pre_ref,
                &mut r,
                &free,
                opt,
                &mut radius,
                gmg,
                ry,
                forcing,
                &mut v,
            )?;
            cg += c;
            let Some(b) = opt.u_max else {
                break (boundary, zmz);
            };
            let mut changed = false;
            if rounds < 3 {
                for ((f, gi), (&ui, &zi)) in
                    free.iter_mut().zip(g.iter_mut()).zip(u.iter().zip(&v.z))
                {
                    if *f && ((ui >= b - eps && zi > 0.0) || (ui <= -b + eps && zi < 0.0)) {
                        *f = false;
                        *gi = 0.0;
                        changed = true;
                    }
                }
            }
            if !changed {
                break (boundary, zmz);
            }
            rounds += 1;
        };
        cg_total += cg;
        // ---- trial points: the step projected onto the box; if that fails to descend, the
        // step cut at the first bound it meets ----
        let gz = dotv(&g, &v.z);
        let zhz = dotv(&v.z, &v.hz);
        let mut clamped = false;
        for ((si, &ui), &zi) in s_step.iter_mut().zip(&u).zip(&v.z) {
            *si = clamp(ui + zi) - ui;
            clamped |= *si != zi;
        }
        let step_norm = crate::math::sqrt(zmz.max(0.0));
        let mut accepted = false;
        let mut ratio = -1.0;
        for attempt in 0..if clamped { 2 } else { 1 } {
            let pred = if attempt == 1 {
                // the largest τ ≤ 1 keeping u + τz in the box
                let b = opt.u_max.unwrap_or(f64::INFINITY);
                let tau = u.iter().zip(&v.z).fold(1.0_f64, |t, (&ui, &zi)| {
                    if zi > 0.0 {
                        t.min((b - ui) / zi)
                    } else if zi < 0.0 {
                        t.min((-b - ui) / zi)
                    } else {
                        t
                    }
                });
                let tau = tau.max(0.0);
                for (si, &zi) in s_step.iter_mut().zip(&v.z) {
                    *si = tau * zi;
                }
                -(tau * gz + 0.5 * tau * tau * zhz)
            } else if clamped {
                p.hess_vec(&s_step, &mut ws, &mut v.hp);
                -(dotv(&g, &s_step) + 0.5 * dotv(&s_step, &v.hp))
            } else {
                -(gz + 0.5 * zhz)
            };
            if pred.is_nan() || pred <= 0.0 {
                continue;
            }
            if pred <= 4.0 * f64::EPSILON * j.abs() {
                // the model's best decrease is below the rounding of the cost: stationary to
                // working precision
                converged = true;
                break;
            }
            let ut: Vec<f64> = u.iter().zip(&s_step).map(|(a, b)| clamp(a + b)).collect();
            let (xt, jt) = p.rollout(&ut, &mut ws)?;
            ratio = (j - jt) / pred;
            if jt.is_finite() && ratio > opt.accept_ratio && jt < j {
                let rel = (j - jt) / j.abs().max(f64::MIN_POSITIVE);
                let small_step =
                    !boundary && norm_inf(&s_step) <= opt.tol_grad * (norm_inf(&u) + 1e-12);
                u = ut;
                xs = xt;
                j = jt;
                history.push(j);
                fresh = false;
                accepted = true;
                if (rel < opt.tol_cost && !boundary) || small_step {
                    converged = true;
                }
                break;
            }
        }
        if accepted {
            if ratio > 0.75 && boundary {
                radius *= 2.0;
            } else if ratio < 0.25 {
                radius = 0.25 * step_norm;
            }
        } else {
            radius = 0.25 * step_norm.min(radius);
        }
        if let Some(cb) = progress.as_deref_mut() {
            cb(&NewtonProgress {
                iteration: iterations,
                cost: j,
                grad_norm,
                cg_iterations: cg,
                radius,
                accepted,
            })?;
        }
        if converged {
            break;
        }
        if radius.is_nan() || radius <= 1e-12 * gm0.max(f64::MIN_POSITIVE) {
            // the model no longer predicts the cost at any step length the radius allows
            break;
        }
    }
    if !fresh {
        p.stage_values(&xs, &mut ws.bufs, Derivatives::Gradient)?;
        p.grad_into(&u, &mut ws, &mut g);
        if let Some(b) = opt.u_max {
            for ((gi, &ui), gv) in free.iter_mut().zip(&u).zip(g.iter_mut()) {
                *gi = !((ui >= b && *gv < 0.0) || (ui <= -b && *gv > 0.0));
                if !*gi {
                    *gv = 0.0;
                }
            }
        }
        grad_norm = crate::math::sqrt(dotv(&g, &g));
    }
    let mut u_out = vec![0.0; size];
    transpose_into(&u, p.n_agents, t, p.nu, &mut u_out);
    Ok(NewtonSolution {
        x: xs,
        u: u_out,
        cost_history: history,
        iterations,
        converged,
        cg_iterations: cg_total,
        grad_norm,
        grad_norm0: if grad_norm0.is_nan() {
            grad_norm
        } else {
            grad_norm0
        },
    })
}

/// The CG vectors: step z, preconditioned residual y, direction p, and H p, H z.
struct CgVecs {
    z: Vec<f64>,
    y: Vec<f64>,
    p: Vec<f64>,
    hp: Vec<f64>,
    hz: Vec<f64>,
}

/// Zero the held components (`free[i]` false) of `x` when there are bounds.
fn mask(free: &[bool], x: &mut [f64], bounded: bool) {
    if bounded {
        for (xi, &f) in x.iter_mut().zip(free) {
            if !f {
                *xi = 0.0;
            }
        }
    }
}

/// Steihaug–Toint CG in the preconditioner's norm on the free components, from z = 0 with the
/// residual `r` (= g) and `v.y` = M⁻¹ r (masked), `ry` = rᵀy: stops on negative curvature or at
/// the radius (on the boundary; with no radius yet, negative curvature sets it to the larger of
/// ‖M⁻¹g‖_M and the step so far), or when the preconditioned residual is below `forcing·gmg`.
/// Leaves z and H z in `v`; returns (CG iterations, on the boundary, ‖z‖²_M).
#[allow(clippy::too_many_arguments)]
fn steihaug(
    p: &StructuredProblem,
    ws: &mut Newton,
    pre: &Precond,
    r: &mut [f64],
    free: &[bool],
    opt: &NewtonOptions,
    radius: &mut f64,
    gmg: f64,
    ry0: f64,
    forcing: f64,
    v: &mut CgVecs,
) -> Result<(usize, bool, f64)> {
    let bounded = opt.u_max.is_some();
    v.z.fill(0.0);
    v.hz.fill(0.0);
    for (pi, yi) in v.p.iter_mut().zip(&v.y) {
        *pi = -yi;
    }
    let mut ry = ry0;
    let (mut zmz, mut zmp, mut pmp) = (0.0, 0.0, ry);
    let mut cg = 0;
    while cg < opt.max_cg {
        crate::budget::checkpoint()?;
        cg += 1;
        p.hess_vec(&v.p, ws, &mut v.hp);
        mask(free, &mut v.hp, bounded);
        let kappa = dotv(&v.p, &v.hp);
        let alpha = ry / kappa;
        let zmz_new = zmz + 2.0 * alpha * zmp + alpha * alpha * pmp;
        if kappa.is_nan() || kappa <= 0.0 || (radius.is_finite() && zmz_new >= *radius * *radius) {
            if !radius.is_finite() {
                *radius = gmg.max(crate::math::sqrt(zmz));
            }
            let tau = to_boundary(zmz, zmp, pmp, *radius);
            axpy(tau, &v.p, &mut v.z);
            axpy(tau, &v.hp, &mut v.hz);
            return Ok((cg, true, *radius * *radius));
        }
        axpy(alpha, &v.p, &mut v.z);
        axpy(alpha, &v.hp, &mut v.hz);
        axpy(alpha, &v.hp, r);
        zmz = zmz_new;
        pre.apply(p, r, &mut v.y);
        mask(free, &mut v.y, bounded);
        let ry_new = dotv(r, &v.y);
        if crate::math::sqrt(ry_new.max(0.0)) <= forcing * gmg {
            break;
        }
        let beta = ry_new / ry;
        ry = ry_new;
        zmp = beta * (zmp + alpha * pmp);
        pmp = ry + beta * beta * pmp;
        for (pi, yi) in v.p.iter_mut().zip(&v.y) {
            *pi = -yi + beta * *pi;
        }
    }
    Ok((cg, false, zmz))
}

/// τ ≥ 0 with `‖z + τ p‖_M = radius` from `zᵀMz`, `zᵀMp`, `pᵀMp`.
fn to_boundary(zmz: f64, zmp: f64, pmp: f64, radius: f64) -> f64 {
    let disc = (zmp * zmp + pmp * (radius * radius - zmz)).max(0.0);
    (-zmp + crate::math::sqrt(disc)) / pmp
}

fn axpy(a: f64, x: &[f64], y: &mut [f64]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += a * xi;
    }
}
