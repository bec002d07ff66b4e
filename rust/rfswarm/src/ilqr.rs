//! iLQR (Tassa, Erez & Todorov 2012/2014) for RFS control: the component means of the swarm
//! intensity follow identical, decoupled linear dynamics `m_{k+1} = A m_k + B u_k` per agent and the
//! controls minimize
//!
//! ```text
//! J(U) = Σ_{k=0}^{T−1} [ u_kᵀ (I_N ⊗ R) u_k + D(ν_k, ν_des,k) ] + w_T D(ν_T, ν_des,T)
//! ```
//!
//! with `D` the RFS cost (L2² + α·quadratic) of [`crate::distance`]. The covariances
//! `P_{k+1} = A P_k Aᵀ + Q` do not depend on the controls and are computed once.
//!
//! Structure: the swarm dynamics are `I_N ⊗ A`, so `Aᵀ V A`, `Bᵀ V A`, `Bᵀ V B` cost O(N²) (small
//! products on the agent blocks of V's lower half, see `stage_blocks`) instead of dense 6N×6N
//! products. The cost Hessian is dense (the f–f coupling), and so are V_xx and the
//! gains: the Riccati step on them is the real cost of a backward pass at N ≥ 50.
//!
//! Policy convention (the paper's): `u = ū_k + k_k + K_k (x − x̄_k)`.

use alloc::vec;
use alloc::vec::Vec;
use faer::linalg::solvers::Solve;
use faer::{Mat, Side};

use crate::distance::{CostWork, Derivatives, RfsCost, SelfInner, self_inner};
use crate::error::{Error, Result, check_finite, check_len, invalid, shape_err};
use crate::math::madd;
use crate::mixture::GaussianMixture;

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
    nx: usize,
    nu: usize,
    n_agents: usize,
    horizon: usize,
    a: Vec<f64>,
    b: Vec<f64>,
    r: Vec<f64>,
    alpha: f64,
    terminal_weight: f64,
    x0: Vec<f64>,
    costs: Vec<RfsCost>,
    /// 2·trace(R)/nu: the unit of the regularization μ
    r_scale: f64,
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

    fn step_into(&self, x: &[f64], u: &[f64], out: &mut [f64]) {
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

    fn control_cost(&self, u: &[f64]) -> f64 {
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

/// The stage's products with the per-agent matrices, from the lower agent blocks of V: for V
/// (n×n, n = N·nx, column-major with column stride n, symmetric, of which only the agent blocks
/// (I, J) with I ≥ J are read, and of the diagonal blocks only their lower triangles) and the
/// stage cost Hessian H (n×n, column-major; its lower blocks are read), with A = I_N ⊗ A₁ and
/// B = I_N ⊗ B₁:
///
/// - `qxx` (n×n, column-major) gets `H + Aᵀ V A` on the blocks I ≥ J (the diagonal blocks whole);
/// - `qux` (m×n, **row-major**) gets `Bᵀ V A`, every block;
/// - `quu` (m×m, column-major) gets `Bᵀ V B` on the blocks I ≥ J.
///
/// One pass over the lower half of V: block (I, J) gives `(A₁ᵀ V_IJ A₁)`, `(B₁ᵀ V_IJ A₁)`,
/// `(B₁ᵀ V_IJ B₁)` and, for I ≠ J, the mirrored block of `Bᵀ V A`,
/// `B₁ᵀ V_JI A₁ = (A₁ᵀ V_IJ B₁)ᵀ`. O(N²) small products instead of dense 6N×6N ones, and
/// nothing needs V's upper triangle: the Riccati update writes only the lower one, so nothing
/// mirrors it either. `v` is `&mut` for one reason: the strip kernel fills each diagonal
/// agent block's upper triangle from its lower one (so its strips are whole columns); nothing
/// else in V changes, and the Riccati update never reads those entries.
fn stage_blocks(
    p: &RfsControlProblem,
    v: &mut [f64],
    h: &[f64],
    qxx: &mut [f64],
    qux: &mut [f64],
    quu: &mut [f64],
    scratch: &mut [f64],
) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if crate::math::cpu_has_avx2() {
        // SAFETY: the CPU reported AVX2 and FMA, the one requirement of a
        // `#[target_feature(enable = "avx2,fma")]` function.
        #[allow(unsafe_code)]
        unsafe {
            stage_blocks_avx2(p, v, h, qxx, qux, quu, scratch)
        };
        return;
    }
    stage_blocks_sized::<false>(p, v, h, qxx, qux, quu, scratch);
}

/// [`stage_blocks`] in the 256-bit build with fused multiply-adds.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2,fma")]
fn stage_blocks_avx2(
    p: &RfsControlProblem,
    v: &mut [f64],
    h: &[f64],
    qxx: &mut [f64],
    qux: &mut [f64],
    quu: &mut [f64],
    scratch: &mut [f64],
) {
    stage_blocks_sized::<true>(p, v, h, qxx, qux, quu, scratch);
}

/// The Clohessy–Wiltshire sizes (nx = 6, nu = 3) by the strip kernel [`stage_blocks_c`], other
/// sizes by the plain block loop [`stage_blocks_body`].
#[inline(always)]
fn stage_blocks_sized<const F: bool>(
    p: &RfsControlProblem,
    v: &mut [f64],
    h: &[f64],
    qxx: &mut [f64],
    qux: &mut [f64],
    quu: &mut [f64],
    scratch: &mut [f64],
) {
    let (a1, b1, na) = (&p.a[..], &p.b[..], p.n_agents);
    if (p.nx, p.nu) == (6, 3) {
        stage_blocks_c::<6, 3, F>(na, a1, b1, v, h, qxx, qux, quu, scratch);
    } else {
        stage_blocks_body::<F>(p.nx, p.nu, na, a1, b1, v, h, qxx, qux, quu, scratch);
    }
}

/// [`stage_blocks`] with constant sizes, one block column J of V at a time: the strip of its
/// lower part (rows from 6J on, nx columns; its diagonal block first symmetrized in place) times
/// A₁ and B₁, eight contiguous rows at a time with every input column of the eight in registers
/// (`scratch`: n·(nx + nu) values), then the left products `A₁ᵀ x`, `B₁ᵀ x` on each block's
/// nx-row slices of those columns. Every loop has constant bounds, so the products unroll into
/// vector code (the plain block loop of [`stage_blocks_body`] stayed scalar, with its
/// per-block scratch on the stack: 0.9 ms a step at N = 50).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn stage_blocks_c<const NX: usize, const NU: usize, const F: bool>(
    na: usize,
    a1: &[f64],
    b1: &[f64],
    v: &mut [f64],
    h: &[f64],
    qxx: &mut [f64],
    qux: &mut [f64],
    quu: &mut [f64],
    scratch: &mut [f64],
) {
    const RB: usize = 8;
    let (n, m) = (na * NX, na * NU);
    let mut am = [[0.0_f64; NX]; NX];
    let mut bm = [[0.0_f64; NU]; NX];
    for l in 0..NX {
        am[l].copy_from_slice(&a1[l * NX..(l + 1) * NX]);
        bm[l].copy_from_slice(&b1[l * NU..(l + 1) * NU]);
    }
    let (sa, rest) = scratch.split_at_mut(n * NX);
    let sb = &mut rest[..n * NU];
    for jb in 0..na {
        let (c0, cu0) = (jb * NX, jb * NU);
        for c in 0..NX {
            for r in 0..c {
                v[(c0 + c) * n + c0 + r] = v[(c0 + r) * n + c0 + c];
            }
        }
        // the strip's rows c0..n times A₁ (into sa) and B₁ (into sb), column stride n
        let mut i0 = c0;
        while i0 + RB <= n {
            let mut xin = [[0.0_f64; RB]; NX];
            for l in 0..NX {
                xin[l].copy_from_slice(&v[(c0 + l) * n + i0..(c0 + l) * n + i0 + RB]);
            }
            for k in 0..NX {
                let mut acc = [0.0_f64; RB];
                for l in 0..NX {
                    for t in 0..RB {
                        acc[t] = madd::<F>(am[l][k], xin[l][t], acc[t]);
                    }
                }
                sa[k * n + i0..k * n + i0 + RB].copy_from_slice(&acc);
            }
            for k in 0..NU {
                let mut acc = [0.0_f64; RB];
                for l in 0..NX {
                    for t in 0..RB {
                        acc[t] = madd::<F>(bm[l][k], xin[l][t], acc[t]);
                    }
                }
                sb[k * n + i0..k * n + i0 + RB].copy_from_slice(&acc);
            }
            i0 += RB;
        }
        for i in i0..n {
            let mut x = [0.0_f64; NX];
            for l in 0..NX {
                x[l] = v[(c0 + l) * n + i];
            }
            for k in 0..NX {
                let mut acc = 0.0;
                for l in 0..NX {
                    acc = madd::<F>(am[l][k], x[l], acc);
                }
                sa[k * n + i] = acc;
            }
            for k in 0..NU {
                let mut acc = 0.0;
                for l in 0..NX {
                    acc = madd::<F>(bm[l][k], x[l], acc);
                }
                sb[k * n + i] = acc;
            }
        }
        // the left products on each block I ≥ J
        for ib in jb..na {
            let (r0, ru0) = (ib * NX, ib * NU);
            for k in 0..NX {
                let mut x = [0.0_f64; NX];
                x.copy_from_slice(&sa[k * n + r0..k * n + r0 + NX]);
                // Q_xx(I, J) column k = H + A₁ᵀ x
                let base = (c0 + k) * n + r0;
                let mut acc = [0.0_f64; NX];
                acc.copy_from_slice(&h[base..base + NX]);
                for l in 0..NX {
                    for r in 0..NX {
                        acc[r] = madd::<F>(x[l], am[l][r], acc[r]);
                    }
                }
                qxx[base..base + NX].copy_from_slice(&acc);
                // Q_ux(I, J) column k = B₁ᵀ x (row-major: stride n)
                let mut au = [0.0_f64; NU];
                for l in 0..NX {
                    for s in 0..NU {
                        au[s] = madd::<F>(x[l], bm[l][s], au[s]);
                    }
                }
                for s in 0..NU {
                    qux[(ru0 + s) * n + c0 + k] = au[s];
                }
            }
            for s in 0..NU {
                let mut y = [0.0_f64; NX];
                y.copy_from_slice(&sb[s * n + r0..s * n + r0 + NX]);
                // Q_uu(I, J) column s = B₁ᵀ y
                let mut au = [0.0_f64; NU];
                for l in 0..NX {
                    for t in 0..NU {
                        au[t] = madd::<F>(y[l], bm[l][t], au[t]);
                    }
                }
                quu[(cu0 + s) * m + ru0..(cu0 + s) * m + ru0 + NU].copy_from_slice(&au);
                if ib != jb {
                    // Q_ux(J, I) row s = (A₁ᵀ y)ᵀ
                    let mut ax = [0.0_f64; NX];
                    for l in 0..NX {
                        for k in 0..NX {
                            ax[k] = madd::<F>(y[l], am[l][k], ax[k]);
                        }
                    }
                    qux[(cu0 + s) * n + r0..(cu0 + s) * n + r0 + NX].copy_from_slice(&ax);
                }
            }
        }
    }
}

/// `F`: fused multiply-adds (the AVX2 build; see [`crate::math::madd`]). `a1` (nx×nx) and `b1`
/// (nx×nu) row-major.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn stage_blocks_body<const F: bool>(
    nx: usize,
    nu: usize,
    na: usize,
    a1: &[f64],
    b1: &[f64],
    v: &[f64],
    h: &[f64],
    qxx: &mut [f64],
    qux: &mut [f64],
    quu: &mut [f64],
    scratch: &mut [f64],
) {
    let (n, m) = (na * nx, na * nu);
    let (vb, rest) = scratch.split_at_mut(nx * nx);
    let (pa, rest) = rest.split_at_mut(nx * nx);
    let pb = &mut rest[..nx * nu];
    for jb in 0..na {
        let (c0, cu0) = (jb * nx, jb * nu);
        for ib in jb..na {
            let (r0, ru0) = (ib * nx, ib * nu);
            // V_IJ row-major in vb (a diagonal block from its lower triangle)
            for c in 0..nx {
                let col = &v[(c0 + c) * n + r0..(c0 + c) * n + r0 + nx];
                for (r, &x) in col.iter().enumerate() {
                    vb[r * nx + c] = x;
                }
            }
            if ib == jb {
                for r in 0..nx {
                    for c in r + 1..nx {
                        vb[r * nx + c] = vb[c * nx + r];
                    }
                }
            }
            // pa = V_IJ A₁, pb = V_IJ B₁
            for r in 0..nx {
                for k in 0..nx {
                    let mut acc = 0.0;
                    for l in 0..nx {
                        acc = madd::<F>(vb[r * nx + l], a1[l * nx + k], acc);
                    }
                    pa[r * nx + k] = acc;
                }
                for k in 0..nu {
                    let mut acc = 0.0;
                    for l in 0..nx {
                        acc = madd::<F>(vb[r * nx + l], b1[l * nu + k], acc);
                    }
                    pb[r * nu + k] = acc;
                }
            }
            // Q_xx(I, J) = H_IJ + A₁ᵀ pa
            for k in 0..nx {
                let base = (c0 + k) * n + r0;
                for r in 0..nx {
                    let mut acc = h[base + r];
                    for l in 0..nx {
                        acc = madd::<F>(a1[l * nx + r], pa[l * nx + k], acc);
                    }
                    qxx[base + r] = acc;
                }
            }
            // Q_ux(I, J) = B₁ᵀ pa (row-major)
            for s in 0..nu {
                let base = (ru0 + s) * n + c0;
                for k in 0..nx {
                    let mut acc = 0.0;
                    for l in 0..nx {
                        acc = madd::<F>(b1[l * nu + s], pa[l * nx + k], acc);
                    }
                    qux[base + k] = acc;
                }
            }
            // Q_uu(I, J) = B₁ᵀ pb
            for t in 0..nu {
                let base = (cu0 + t) * m + ru0;
                for s in 0..nu {
                    let mut acc = 0.0;
                    for l in 0..nx {
                        acc = madd::<F>(b1[l * nu + s], pb[l * nu + t], acc);
                    }
                    quu[base + s] = acc;
                }
            }
            if ib != jb {
                // Q_ux(J, I) = B₁ᵀ V_JI A₁ = (A₁ᵀ pb)ᵀ
                for s in 0..nu {
                    let base = (cu0 + s) * n + r0;
                    for k in 0..nx {
                        let mut acc = 0.0;
                        for l in 0..nx {
                            acc = madd::<F>(a1[l * nx + k], pb[l * nu + s], acc);
                        }
                        qux[base + k] = acc;
                    }
                }
            }
        }
    }
}

/// Copy the strict lower triangle of the column-major n×n `v` onto its upper triangle, in 8×8
/// tiles (a tile's source and destination stay in cache while it is moved).
fn mirror_lower(v: &mut [f64], n: usize) {
    const TB: usize = 8;
    for j0 in (0..n).step_by(TB) {
        let j1 = (j0 + TB).min(n);
        for i0 in (0..=j0).step_by(TB) {
            let i1 = (i0 + TB).min(n);
            for j in j0..j1 {
                for i in i0..i1.min(j) {
                    v[j * n + i] = v[i * n + j];
                }
            }
        }
    }
}

/// Result of [`box_qp`]: the minimizer and which components are clamped.
struct BoxQp {
    x: Vec<f64>,
    clamped: Vec<bool>,
}

/// `min ½ xᵀ H x + qᵀ x` s.t. `lo ≤ x ≤ hi` by projected Newton (Tassa, Mansard & Todorov 2014):
/// Newton steps on the free set with an Armijo search along the projection arc. `None` when the
/// free block of H is not positive definite (the caller raises the regularization).
fn box_qp(h: &Mat<f64>, q: &[f64], lo: &[f64], hi: &[f64], x0: &[f64]) -> Option<BoxQp> {
    let m = q.len();
    let clamp = |v: f64, i: usize| v.max(lo[i]).min(hi[i]);
    let mut x: Vec<f64> = (0..m).map(|i| clamp(x0[i], i)).collect();
    let value = |x: &[f64]| -> f64 {
        let mut v = 0.0;
        for i in 0..m {
            let mut hx = 0.0;
            for j in 0..m {
                hx += h[(i, j)] * x[j];
            }
            v += x[i] * (0.5 * hx + q[i]);
        }
        v
    };
    let mut clamped = vec![false; m];
    let mut fval = value(&x);
    for _ in 0..BOX_QP_MAX_ITER {
        let grad: Vec<f64> = (0..m)
            .map(|i| q[i] + (0..m).map(|j| h[(i, j)] * x[j]).sum::<f64>())
            .collect();
        for i in 0..m {
            clamped[i] = (x[i] <= lo[i] && grad[i] > 0.0) || (x[i] >= hi[i] && grad[i] < 0.0);
        }
        let free: Vec<usize> = (0..m).filter(|i| !clamped[*i]).collect();
        if free.is_empty() {
            break;
        }
        let gnorm = libm::sqrt(free.iter().map(|&i| grad[i] * grad[i]).sum::<f64>());
        if gnorm < 1e-10 * (1.0 + q.iter().map(|v| v.abs()).fold(0.0, f64::max)) {
            break;
        }
        // Newton direction on the free set: H_ff dx_f = −grad_f
        let nf = free.len();
        let hff = Mat::from_fn(nf, nf, |a, b| h[(free[a], free[b])]);
        let llt = hff.llt(Side::Lower).ok()?;
        let gf = Mat::from_fn(nf, 1, |a, _| -grad[free[a]]);
        let dxf = llt.solve(&gf);
        let mut dx = vec![0.0; m];
        for (a, &i) in free.iter().enumerate() {
            dx[i] = dxf[(a, 0)];
        }
        let slope: f64 = (0..m).map(|i| grad[i] * dx[i]).sum();
        if slope >= 0.0 {
            break;
        }
        let mut step = 1.0;
        let mut accepted = false;
        for _ in 0..60 {
            let xt: Vec<f64> = (0..m).map(|i| clamp(x[i] + step * dx[i], i)).collect();
            let ft = value(&xt);
            if ft - fval <= 0.1 * step * slope {
                let change: f64 = (0..m).map(|i| (xt[i] - x[i]).abs()).fold(0.0, f64::max);
                x = xt;
                fval = ft;
                accepted = true;
                if change <= 1e-14 * (1.0 + x.iter().map(|v| v.abs()).fold(0.0, f64::max)) {
                    step = 0.0;
                }
                break;
            }
            step *= 0.6;
        }
        if !accepted || step == 0.0 {
            break;
        }
    }
    // final active set at the solution
    let grad: Vec<f64> = (0..m)
        .map(|i| q[i] + (0..m).map(|j| h[(i, j)] * x[j]).sum::<f64>())
        .collect();
    for i in 0..m {
        clamped[i] = (x[i] <= lo[i] && grad[i] > 0.0) || (x[i] >= hi[i] && grad[i] < 0.0);
    }
    Some(BoxQp { x, clamped })
}

const BOX_QP_MAX_ITER: usize = 100;

/// Buffers of the backward pass, allocated once per solve (the gains and feedforward of the
/// latest pass live here; at most one set is alive).
struct Workspace {
    /// T × m × n, row-major (see [`IlqrSolution::gains`])
    gains: Vec<f64>,
    /// T × m
    ff: Vec<f64>,
    vx: Vec<f64>,
    /// V_xx of the step after the current one, n×n column-major with column stride n; only its
    /// lower triangle is kept (see [`stage_blocks`])
    vv: Vec<f64>,
    /// the stage cost Hessian (row-major; symmetric, so also read as column-major)
    hess: Vec<f64>,
    lx: Vec<f64>,
    /// Q_xx, n×n column-major (lower triangle), then V_xx of the current step in place (the two
    /// buffers `vv` and `qxx` swap roles after every step)
    qxx: Vec<f64>,
    qx: Vec<f64>,
    qu: Vec<f64>,
    /// Q_ux (m×n, row-major), then Z = Q_ux − μK in place
    qux: Vec<f64>,
    /// Q_uu (m×m, column-major, lower triangle), then its Cholesky factor in place
    quu: Vec<f64>,
    /// the feedforward k of the current step
    kvec: Vec<f64>,
    /// [`stage_blocks`]' scratch
    blk: Vec<f64>,
    /// the stage costs' buffers (backward passes and line-search trials)
    cost: CostWork,
    /// scratch of the in-place Cholesky factorization of Q̃_uu
    chol: faer::dyn_stack::MemBuffer,
}

impl Workspace {
    fn new(p: &RfsControlProblem) -> Self {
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
struct Backward {
    dv1: f64,
    dv2: f64,
}

/// One backward pass at the nominal (x, u) with regularization μ: writes the gains and
/// feedforward of every step into `ws`; `None` when Q_uu (+μ) is not positive definite at some
/// step (the caller raises μ; `ws` then holds a partial pass, which nothing reads).
fn backward(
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

/// `Σ a_i b_i` with eight independent partial sums (the forward pass's gain rows: one sum
/// would be a chain of dependent additions, four cycles each).
#[inline]
fn dot8(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0_f64; 8];
    let (ac, bc) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (x, y) in ac.zip(bc) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in ar.iter().zip(br) {
        s += x * y;
    }
    s
}

/// Line-search step sizes 10^linspace(0, −3, 11).
fn step_sizes() -> [f64; 11] {
    let mut s = [0.0; 11];
    for (i, v) in s.iter_mut().enumerate() {
        *v = libm::pow(10.0, -3.0 * i as f64 / 10.0);
    }
    s
}

/// Solve the RFS control problem by iLQR from the control guess `u0` (T × N·nu; empty: zeros).
pub fn solve(p: &RfsControlProblem, u0: &[f64], opt: &IlqrOptions) -> Result<IlqrSolution> {
    let (n, m, t) = (p.n_agents * p.nx, p.n_agents * p.nu, p.horizon);
    if let Some(umax) = opt.u_max {
        if !umax.is_finite() || umax <= 0.0 {
            return Err(invalid("u_max", "must be finite and > 0"));
        }
    }
    // the μ schedule must be able to rise (a zero floor or factor ≤ 1 would loop forever)
    if !(opt.mu_min.is_finite() && opt.mu_min > 0.0) {
        return Err(invalid("mu_min", "must be finite and > 0"));
    }
    if !(opt.mu_max.is_finite() && opt.mu_max >= opt.mu_min) {
        return Err(invalid("mu_max", "must be finite and >= mu_min"));
    }
    if !(opt.mu_factor.is_finite() && opt.mu_factor > 1.0) {
        return Err(invalid("mu_factor", "must be finite and > 1"));
    }
    if !(opt.mu0.is_finite() && opt.mu0 >= 0.0 && opt.mu0 <= opt.mu_max) {
        return Err(invalid("mu0", "must be finite, >= 0 and <= mu_max"));
    }
    if !u0.is_empty() && u0.len() != t * m {
        return Err(shape_err(
            "U0",
            alloc::format!("({t}, {m})"),
            alloc::format!("{} values", u0.len()),
        ));
    }
    let mut u = if u0.is_empty() {
        vec![0.0; t * m]
    } else {
        u0.to_vec()
    };
    if let Some(umax) = opt.u_max {
        // start inside the box
        for v in u.iter_mut() {
            *v = v.max(-umax).min(umax);
        }
    }
    let (mut x, mut j) = p.rollout(&u)?;
    let mut history = vec![j];
    let mut mu = opt.mu0;
    let mut dmu = 1.0;
    let mut converged = false;
    let mut iterations = 0;
    let mut xn = vec![0.0; (t + 1) * n];
    let mut un = vec![0.0; t * m];
    let mut dx = vec![0.0; n];
    let mut ws = Workspace::new(p);
    // μ of the last successful backward pass at the current nominal (None once a step moved it)
    let mut mu_ok: Option<f64> = None;
    'outer: while iterations < opt.max_iter {
        iterations += 1;
        // backward pass, raising μ until Q_uu is positive definite
        let bw = loop {
            match backward(p, &x, &u, mu, opt.u_max, &mut ws)? {
                Some(b) => {
                    mu_ok = Some(mu);
                    break b;
                }
                None => {
                    dmu = (dmu * opt.mu_factor).max(opt.mu_factor);
                    mu = (mu * dmu).max(opt.mu_min);
                    if mu > opt.mu_max {
                        break 'outer;
                    }
                }
            }
        };
        // feedforward small relative to the controls: converged
        let kmax = ws.ff.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
        let umax = u.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
        if kmax <= opt.tol_grad * (umax + 1e-12) && iterations > 1 {
            converged = true;
            break;
        }
        // forward pass with line search
        let mut accepted = false;
        for alpha in step_sizes() {
            xn[..n].copy_from_slice(&x[..n]);
            for k in 0..t {
                for c in 0..n {
                    dx[c] = xn[k * n + c] - x[k * n + c];
                }
                for i in 0..m {
                    let mut acc = u[k * m + i] + alpha * ws.ff[k * m + i];
                    acc += dot8(&ws.gains[(k * m + i) * n..(k * m + i + 1) * n], &dx);
                    un[k * m + i] = match opt.u_max {
                        Some(umax) => acc.max(-umax).min(umax),
                        None => acc,
                    };
                }
                let (cur, next) = xn.split_at_mut((k + 1) * n);
                p.step_into(&cur[k * n..], &un[k * m..(k + 1) * m], &mut next[..n]);
            }
            let jn = p.total_cost_with(&xn, &un, &mut ws.cost)?;
            let expected = -alpha * (bw.dv1 + alpha * bw.dv2);
            let ratio = if expected > 0.0 {
                (j - jn) / expected
            } else {
                if jn < j { 1.0 } else { -1.0 }
            };
            if jn.is_finite() && ratio > opt.accept_ratio {
                let rel = (j - jn) / j.abs().max(f64::MIN_POSITIVE);
                core::mem::swap(&mut x, &mut xn);
                core::mem::swap(&mut u, &mut un);
                mu_ok = None;
                j = jn;
                history.push(j);
                accepted = true;
                // decrease μ
                dmu = (dmu / opt.mu_factor).min(1.0 / opt.mu_factor);
                mu *= dmu;
                if mu < opt.mu_min {
                    mu = 0.0;
                }
                if rel < opt.tol_cost {
                    converged = true;
                    break 'outer;
                }
                break;
            }
        }
        if !accepted {
            dmu = (dmu * opt.mu_factor).max(opt.mu_factor);
            mu = (mu * dmu).max(opt.mu_min);
            if mu > opt.mu_max {
                break;
            }
        }
        // (the next backward pass overwrites this one's gains in `ws`: one set of T gains is alive)
    }
    // gains of the final nominal trajectory without leftover regularization (μ = 0); if Q_uu is
    // not positive definite there, the μ of the last successful pass at this same trajectory if
    // there was one, else the first of μ, 10 μ, 100 μ, … (μ clamped to [μ_min, μ_max]) that is
    let mut mu_final = 0.0;
    let mut tries = 0;
    loop {
        if backward(p, &x, &u, mu_final, opt.u_max, &mut ws)?.is_some() {
            break;
        }
        tries += 1;
        mu_final = if mu_final == 0.0 {
            match mu_ok {
                Some(v) if v > 0.0 => v,
                _ => mu.max(opt.mu_min).min(opt.mu_max),
            }
        } else {
            mu_final * 10.0
        };
        if mu_final > opt.mu_max || tries > 64 {
            return Err(Error::NoConvergence {
                method: "iLQR backward pass (Q_uu not positive definite)".into(),
                iterations,
                residual: mu_final,
            });
        }
    }
    Ok(IlqrSolution {
        x,
        u,
        gains: ws.gains,
        feedforward: ws.ff,
        cost_history: history,
        iterations,
        converged,
        mu,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One agent (nx = 2, nu = 1), three steps, a fixed desired point: a problem small enough to
    /// check the option validation and the final-gain rule directly.
    fn tiny() -> RfsControlProblem {
        let a = [1.0, 1.0, 0.0, 1.0];
        let b = [0.5, 1.0];
        let f =
            GaussianMixture::new(2, vec![1.0], vec![0.3, 0.0], vec![0.2, 0.0, 0.0, 0.2]).unwrap();
        let g =
            GaussianMixture::new(2, vec![1.0], vec![0.0, 0.0], vec![0.2, 0.0, 0.0, 0.2]).unwrap();
        let desired = vec![g; 4];
        RfsControlProblem::new(
            &a,
            &b,
            &[1.0],
            &[0.0; 4],
            &f,
            &desired,
            1.0,
            1.0,
            1.0,
            false,
        )
        .unwrap()
    }

    /// A problem of `na` agents with random per-agent (nx × nu) dynamics (only A₁, B₁ and the sizes
    /// matter to the block products).
    fn random_problem(na: usize, nx: usize, nu: usize, seed: u64) -> RfsControlProblem {
        let mut st = seed;
        let mut rnd = move || {
            st = st
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((st >> 11) as f64) / ((1u64 << 53) as f64) - 0.5
        };
        let a: Vec<f64> = (0..nx * nx).map(|_| rnd()).collect();
        let b: Vec<f64> = (0..nx * nu).map(|_| rnd()).collect();
        let mut r = vec![0.0; nu * nu];
        for i in 0..nu {
            r[i * nu + i] = 1.0;
        }
        let mut cov = vec![0.0; nx * nx];
        for i in 0..nx {
            cov[i * nx + i] = 0.3;
        }
        let means: Vec<f64> = (0..na * nx).map(|_| rnd()).collect();
        let f = GaussianMixture::new(nx, vec![1.0; na], means.clone(), cov.repeat(na)).unwrap();
        let desired = vec![f.clone(); 2];
        RfsControlProblem::new(
            &a,
            &b,
            &r,
            &vec![0.0; nx * nx],
            &f,
            &desired,
            1.0,
            1.0,
            1.0,
            false,
        )
        .unwrap()
    }

    #[test]
    fn stage_blocks_equal_dense_products() {
        // the const-size kernel (nx = 6, nu = 3; 13 agents) and the general one (nx = 2, nu = 1;
        // nx = 4, nu = 2) against H + Aᵀ V A, Bᵀ V A, Bᵀ V B formed with the dense I_N ⊗ A₁,
        // I_N ⊗ B₁. V's strict upper triangle is NaN: only the lower one may be read.
        for (na, nx, nu) in [(13, 6, 3), (5, 2, 1), (3, 4, 2), (1, 6, 3)] {
            let p = random_problem(na, nx, nu, (na * 100 + nx) as u64);
            let (n, m) = (na * nx, na * nu);
            let vd = Mat::from_fn(n, n, |i, j| {
                ((i * 7 + j * 3) % 11) as f64 + ((i + j) % 5) as f64
            });
            let v = Mat::from_fn(n, n, |i, j| vd[(i, j)] + vd[(j, i)]);
            let hm = Mat::from_fn(n, n, |i, j| ((i * j) % 7) as f64 - 3.0 + (i + j) as f64);
            let mut vbuf = vec![0.0; n * n];
            let mut hbuf = vec![0.0; n * n];
            for j in 0..n {
                for i in 0..n {
                    vbuf[j * n + i] = if i >= j { v[(i, j)] } else { f64::NAN };
                    hbuf[j * n + i] = hm[(i, j)];
                }
            }
            let big_a = Mat::from_fn(n, n, |i, j| {
                if i / nx == j / nx {
                    p.a[(i % nx) * nx + j % nx]
                } else {
                    0.0
                }
            });
            let big_b = Mat::from_fn(n, m, |i, j| {
                if i / nx == j / nu {
                    p.b[(i % nx) * nu + j % nu]
                } else {
                    0.0
                }
            });
            let qxx_want = &hm + big_a.transpose() * &v * &big_a;
            let qux_want = big_b.transpose() * &v * &big_a;
            let quu_want = big_b.transpose() * &v * &big_b;
            let (mut qxx, mut qux, mut quu) =
                (vec![0.0; n * n], vec![0.0; m * n], vec![0.0; m * m]);
            let mut scratch = vec![0.0; n * (nx + nu) + 2 * nx * nx];
            stage_blocks(
                &p,
                &mut vbuf,
                &hbuf,
                &mut qxx,
                &mut qux,
                &mut quu,
                &mut scratch,
            );
            // `lower`: only the blocks I ≥ J (the diagonal ones whole) are compared
            let check = |got: &dyn Fn(usize, usize) -> f64,
                         want: &Mat<f64>,
                         bs: (usize, usize),
                         lower: bool,
                         what: &str| {
                let scale = (0..want.ncols())
                    .flat_map(|j| (0..want.nrows()).map(move |i| (i, j)))
                    .fold(0.0_f64, |a, (i, j)| a.max(want[(i, j)].abs()));
                for j in 0..want.ncols() {
                    for i in 0..want.nrows() {
                        if lower && i / bs.0 < j / bs.1 {
                            continue;
                        }
                        let e = (got(i, j) - want[(i, j)]).abs();
                        assert!(e <= 1e-12 * scale, "{what} ({i},{j}) na={na} nx={nx}: {e}");
                    }
                }
            };
            check(
                &|i, j| qxx[j * n + i],
                &qxx_want,
                (nx, nx),
                true,
                "H + AᵀVA",
            );
            check(&|i, j| qux[i * n + j], &qux_want, (nu, nx), false, "BᵀVA");
            check(&|i, j| quu[j * m + i], &quu_want, (nu, nu), true, "BᵀVB");
        }
    }

    #[test]
    fn mu_schedule_options_are_validated() {
        let p = tiny();
        let bad = [
            (
                "mu_min",
                IlqrOptions {
                    mu_min: 0.0,
                    ..Default::default()
                },
            ),
            (
                "mu_max",
                IlqrOptions {
                    mu_max: f64::INFINITY,
                    ..Default::default()
                },
            ),
            (
                "mu_factor",
                IlqrOptions {
                    mu_factor: 1.0,
                    ..Default::default()
                },
            ),
            (
                "mu0",
                IlqrOptions {
                    mu0: -1.0,
                    ..Default::default()
                },
            ),
            (
                "mu0",
                IlqrOptions {
                    mu0: 1e11,
                    ..Default::default()
                },
            ),
        ];
        for (arg, opt) in bad {
            let e = solve(&p, &[], &opt).unwrap_err();
            assert!(alloc::format!("{e}").contains(arg), "{arg}: {e}");
        }
        let sol = solve(&p, &[], &IlqrOptions::default()).unwrap();
        assert!(sol.converged);
        assert_eq!(sol.gains.len(), 3 * 2);
    }
}
