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
//! Structure: the swarm dynamics are `I_N ⊗ A`, so `Aᵀ V A`, `Bᵀ V A`, `Bᵀ V B` cost O(N²) (two
//! right and three left products with the small per-agent matrices, see `BlockWork`) instead of
//! dense 6N×6N products. The cost Hessian is dense (the f–f coupling), and so are V_xx and the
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

/// Block products with the per-agent matrices: for V (n×n, n = N·nx, column-major with column
/// stride n, symmetric) compute `Aᵀ V A` (n×n), `Bᵀ V A` (m×n) and `Bᵀ V B` (m×m) with
/// A = I_N ⊗ A₁, B = I_N ⊗ B₁: O(N²) work instead of dense O(N³) products.
///
/// Right products `X (I_N ⊗ M₁)` are column operations (each output column a combination of nx
/// contiguous input columns); left products `(I_N ⊗ M₁ᵀ) X` are a small matrix–vector product on
/// each nx-row slice of each column. Two right and three left products per step, straight loops
/// over contiguous memory (5N thin faer products cost more in call overhead than in flops at
/// N = 12; one reshaped faer product per side needed two transposes).
struct BlockWork {
    /// V A (n×n)
    va: Vec<f64>,
    /// V B (n×m)
    vb: Vec<f64>,
    ava: Vec<f64>,
    bva: Vec<f64>,
    bvb: Vec<f64>,
}

impl BlockWork {
    fn new(n: usize, m: usize) -> Self {
        Self {
            va: vec![0.0; n * n],
            vb: vec![0.0; n * m],
            ava: vec![0.0; n * n],
            bva: vec![0.0; m * n],
            bvb: vec![0.0; m * m],
        }
    }
}

/// `out = X (I_N ⊗ M₁)` for column-major X (`rows` × N·r1) and row-major M₁ (r1 × r2): output
/// column (s, k) is Σ_l M₁[l, k] X[:, (s, l)]. Eight rows at a time, every input column of the
/// strip loaded once into registers and all r2 outputs formed from them.
#[inline(always)]
fn right_kron<const F: bool>(
    m1: &[f64],
    r1: usize,
    r2: usize,
    x: &[f64],
    rows: usize,
    out: &mut [f64],
) {
    match (r1, r2) {
        (6, 6) => right_kron_c::<6, 6, F>(m1, x, rows, out),
        (6, 3) => right_kron_c::<6, 3, F>(m1, x, rows, out),
        _ => {
            let strips = x.len() / (rows * r1);
            for s in 0..strips {
                let xs = &x[s * r1 * rows..(s + 1) * r1 * rows];
                for k in 0..r2 {
                    let o = &mut out[(s * r2 + k) * rows..(s * r2 + k + 1) * rows];
                    o.fill(0.0);
                    for l in 0..r1 {
                        let coef = m1[l * r2 + k];
                        for (ov, &xv) in o.iter_mut().zip(&xs[l * rows..(l + 1) * rows]) {
                            *ov += coef * xv;
                        }
                    }
                }
            }
        }
    }
}

#[inline(always)]
fn right_kron_c<const R1: usize, const R2: usize, const F: bool>(
    m1: &[f64],
    x: &[f64],
    rows: usize,
    out: &mut [f64],
) {
    const RB: usize = 8;
    let mut m = [[0.0_f64; R2]; R1];
    for (l, row) in m.iter_mut().enumerate() {
        row.copy_from_slice(&m1[l * R2..(l + 1) * R2]);
    }
    let strips = x.len() / (rows * R1);
    for s in 0..strips {
        let xs = &x[s * R1 * rows..(s + 1) * R1 * rows];
        let os = &mut out[s * R2 * rows..(s + 1) * R2 * rows];
        let mut i0 = 0;
        // full blocks of RB rows (fixed-size moves), then the remaining rows one by one
        while i0 + RB <= rows {
            let mut xin = [[0.0_f64; RB]; R1];
            for l in 0..R1 {
                // (a constant length: an inline move, not a memmove call)
                xin[l].copy_from_slice(&xs[l * rows + i0..l * rows + i0 + RB]);
            }
            for k in 0..R2 {
                let mut acc = [0.0_f64; RB];
                for l in 0..R1 {
                    let c = m[l][k];
                    for t in 0..RB {
                        acc[t] = madd::<F>(c, xin[l][t], acc[t]);
                    }
                }
                os[k * rows + i0..k * rows + i0 + RB].copy_from_slice(&acc);
            }
            i0 += RB;
        }
        for i in i0..rows {
            for k in 0..R2 {
                let mut acc = 0.0;
                for l in 0..R1 {
                    acc = madd::<F>(m[l][k], xs[l * rows + i], acc);
                }
                os[k * rows + i] = acc;
            }
        }
    }
}

/// `out = (I_N ⊗ M₁ᵀ) X` for column-major X (N·r1 rows, any number of columns) and row-major
/// M₁ (r1 × r2): out has N·r2 rows. Every r1-row slice x of every column gives the r2-row slice
/// `M₁ᵀ x = Σ_l x_l M₁[l, :]`: broadcasts times rows of M₁, in registers.
#[inline(always)]
fn left_kron_t<const R1: usize, const R2: usize, const F: bool>(
    m1: &[f64],
    x: &[f64],
    out: &mut [f64],
) {
    let mut m = [[0.0_f64; R2]; R1];
    for (l, row) in m.iter_mut().enumerate() {
        row.copy_from_slice(&m1[l * R2..(l + 1) * R2]);
    }
    for (xs, os) in x.chunks_exact(R1).zip(out.chunks_exact_mut(R2)) {
        let mut acc = [0.0_f64; R2];
        for l in 0..R1 {
            let xl = xs[l];
            for k in 0..R2 {
                acc[k] = madd::<F>(xl, m[l][k], acc[k]);
            }
        }
        os.copy_from_slice(&acc);
    }
}

/// [`left_kron_t`] for any sizes (the const-size kernel for the CW case, nx = 6 and nu = 3).
#[inline(always)]
fn left_kron_t_dyn<const F: bool>(m1: &[f64], r1: usize, r2: usize, x: &[f64], out: &mut [f64]) {
    match (r1, r2) {
        (6, 6) => left_kron_t::<6, 6, F>(m1, x, out),
        (6, 3) => left_kron_t::<6, 3, F>(m1, x, out),
        _ => {
            for (xs, os) in x.chunks_exact(r1).zip(out.chunks_exact_mut(r2)) {
                for (k, o) in os.iter_mut().enumerate() {
                    let mut acc = 0.0;
                    for l in 0..r1 {
                        acc += m1[l * r2 + k] * xs[l];
                    }
                    *o = acc;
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

/// The block products, in the 256-bit (AVX2) build where the CPU has it (the loops are the same;
/// at N = 12 they were a sixth of an iteration in the baseline SSE2 build).
fn block_products(p: &RfsControlProblem, v: &[f64], w: &mut BlockWork) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if crate::math::cpu_has_avx2() {
        // SAFETY: the CPU reported AVX2 and FMA, the one requirement of a
        // `#[target_feature(enable = "avx2,fma")]` function.
        #[allow(unsafe_code)]
        unsafe {
            block_products_avx2(p, v, w)
        };
        return;
    }
    block_products_body::<false>(p, v, w);
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2,fma")]
fn block_products_avx2(p: &RfsControlProblem, v: &[f64], w: &mut BlockWork) {
    block_products_body::<true>(p, v, w);
}

/// `F`: fused multiply-adds (the AVX2 build; see [`crate::math::madd`]).
#[inline(always)]
fn block_products_body<const F: bool>(p: &RfsControlProblem, v: &[f64], w: &mut BlockWork) {
    let (nx, nu, na) = (p.nx, p.nu, p.n_agents);
    let n = na * nx;
    // V A, V B (right products); Aᵀ (V A), Bᵀ (V A), Bᵀ (V B) (left products)
    right_kron::<F>(&p.a, nx, nx, v, n, &mut w.va);
    right_kron::<F>(&p.b, nx, nu, v, n, &mut w.vb);
    left_kron_t_dyn::<F>(&p.a, nx, nx, &w.va, &mut w.ava);
    left_kron_t_dyn::<F>(&p.b, nx, nu, &w.va, &mut w.bva);
    left_kron_t_dyn::<F>(&p.b, nx, nu, &w.vb, &mut w.bvb);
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
    /// V_xx, n×n column-major with column stride n
    vv: Vec<f64>,
    /// the stage cost Hessian (row-major; symmetric, so also read as column-major)
    hess: Vec<f64>,
    lx: Vec<f64>,
    /// Q_xx, n×n column-major
    qxx: Vec<f64>,
    blocks: BlockWork,
    qx: Vec<f64>,
    qu: Vec<f64>,
    quu: Mat<f64>,
    quu_reg: Mat<f64>,
    qu_m: Mat<f64>,
    w: Mat<f64>,
    wu: Mat<f64>,
    kff: Mat<f64>,
    kfb: Mat<f64>,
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
            blocks: BlockWork::new(n, m),
            qx: vec![0.0; n],
            qu: vec![0.0; m],
            quu: Mat::zeros(m, m),
            quu_reg: Mat::zeros(m, m),
            qu_m: Mat::zeros(m, 1),
            w: Mat::zeros(m, n),
            wu: Mat::zeros(m, 1),
            kff: Mat::zeros(m, 1),
            kfb: Mat::zeros(m, n),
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
        blocks,
        qx,
        qu,
        quu,
        quu_reg,
        qu_m,
        w,
        wu,
        kff,
        kfb,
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
    // sign · K_k into its row-major slot of the flat gain buffer, eight rows at a time: eight
    // sequential write streams over the slot, which was last written a whole pass ago and is out
    // of cache (column by column, every write was a cache miss: 9 % of an iteration at N = 50);
    // the reads are 64-byte pieces of K's contiguous columns
    let store = |gains: &mut [f64], k: usize, kfb: &Mat<f64>, sign: f64| {
        let g = &mut gains[k * m * n..(k + 1) * m * n];
        const RB: usize = 8;
        for (ib, rows) in g.chunks_mut(RB * n).enumerate() {
            let i0 = ib * RB;
            let nr = rows.len() / n;
            for c in 0..n {
                let col = &kfb.col_as_slice(c)[i0..i0 + nr];
                for (r, &v) in col.iter().enumerate() {
                    rows[r * n + c] = sign * v;
                }
            }
        }
    };
    let (mut dv1, mut dv2) = (0.0, 0.0);
    for k in (0..t).rev() {
        let xk = &x[k * n..(k + 1) * n];
        let uk = &u[k * m..(k + 1) * m];
        p.costs[k].eval_with(cost, xk, Derivatives::Hessian, lx, hess)?;
        block_products(p, vv, blocks);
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
        }
        // Q_xx = l_xx + Aᵀ V A (both symmetric; column-major, contiguous)
        for ((q, h), a) in qxx.iter_mut().zip(hess.iter()).zip(blocks.ava.iter()) {
            *q = h + a;
        }
        // Q_uu = sym(Bᵀ V B) + 2 R on the agent blocks
        let bvb = MatRef::from_column_major_slice(&blocks.bvb, m, m);
        for j in 0..m {
            for i in 0..m {
                quu[(i, j)] = 0.5 * (bvb[(i, j)] + bvb[(j, i)]);
            }
        }
        for i in 0..p.n_agents {
            for r in 0..nu {
                for c in 0..nu {
                    quu[(i * nu + r, i * nu + c)] += 2.0 * p.r[r * nu + c];
                }
            }
        }
        let qux = MatRef::from_column_major_slice(&blocks.bva, m, n);
        // μ is relative to the mean |diagonal| of Q_uu (at least 2R's), so the schedule of Tassa et
        // al. (μ₀ = 1, factor 1.6) works whatever the units of the problem
        let diag_scale = (0..m).map(|i| quu[(i, i)].abs()).sum::<f64>() / m as f64;
        let reg = mu * diag_scale.max(p.r_scale);
        quu_reg.copy_from(&*quu);
        for i in 0..m {
            quu_reg[(i, i)] += reg;
            qu_m[(i, 0)] = qu[i];
        }
        match u_max {
            None => {
                // Cholesky form, for any μ: with Q̃_uu = Q_uu + μI = L Lᵀ, W = L⁻¹ Q_ux and
                // w = L⁻¹ Q_u the step is K = −L⁻ᵀ W, k = −L⁻ᵀ w, and Tassa's update
                // V_xx = Q_xx + KᵀQ_uuK + KᵀQ_ux + Q_uxᵀK collapses (Q_uu = Q̃_uu − μI) to
                // V_xx = Q_xx − WᵀW − μKᵀK; likewise V_x = Q_x − Wᵀw − μKᵀk and
                // ΔV = (−wᵀw, ½(wᵀw − μkᵀk)). One factorization, two triangular solves and two
                // symmetric (lower-triangle) products instead of a solve and three dense products.
                // Here kfb and kff hold −K and −k (L⁻ᵀW, L⁻ᵀw): the signs cancel in the products.
                // Sequential: faer's rayon backend made N = 50 and 100 slower on two threads
                // (0.77 → 1.09 s and 4.31 → 4.82 s per iteration, measured).
                // factored in place (the lower triangle becomes L; the triangular solves read
                // only that), with the scratch allocated once per solve
                let factored = faer::linalg::cholesky::llt::factor::cholesky_in_place(
                    quu_reg.as_mut(),
                    Default::default(),
                    Par::Seq,
                    faer::dyn_stack::MemStack::new(chol),
                    Default::default(),
                );
                if factored.is_err() {
                    return Ok(None); // not positive definite: the caller raises μ
                }
                let l = quu_reg.as_ref();
                w.copy_from(qux);
                solve_lower_triangular_in_place(l, w.as_mut(), Par::Seq);
                wu.copy_from(&*qu_m);
                solve_lower_triangular_in_place(l, wu.as_mut(), Par::Seq);
                kfb.copy_from(&*w);
                solve_upper_triangular_in_place(l.transpose(), kfb.as_mut(), Par::Seq);
                kff.copy_from(&*wu);
                solve_upper_triangular_in_place(l.transpose(), kff.as_mut(), Par::Seq);
                vv.copy_from_slice(qxx);
                let mut vxx = MatMut::from_column_major_slice_mut(&mut vv[..], n, n);
                tri_matmul(
                    vxx.as_mut(),
                    BlockStructure::TriangularLower,
                    Accum::Add,
                    w.transpose(),
                    BlockStructure::Rectangular,
                    w.as_ref(),
                    BlockStructure::Rectangular,
                    -1.0,
                    Par::Seq,
                );
                if reg != 0.0 {
                    tri_matmul(
                        vxx.as_mut(),
                        BlockStructure::TriangularLower,
                        Accum::Add,
                        kfb.transpose(),
                        BlockStructure::Rectangular,
                        kfb.as_ref(),
                        BlockStructure::Rectangular,
                        -reg,
                        Par::Seq,
                    );
                }
                // Q_xx is symmetric: the lower triangle now holds V_xx; mirror it
                mirror_lower(vv, n);
                let (mut ww, mut kk) = (0.0, 0.0);
                for i in 0..m {
                    ww += wu[(i, 0)] * wu[(i, 0)];
                    kk += kff[(i, 0)] * kff[(i, 0)];
                }
                // V_x = Q_x − Wᵀw − μ Kᵀk (columns of W and K are contiguous)
                for i in 0..n {
                    let (wc, kc) = (w.col_as_slice(i), kfb.col_as_slice(i));
                    let (mut wtw, mut ktk) = (0.0, 0.0);
                    for r in 0..m {
                        wtw += wc[r] * wu[(r, 0)];
                        ktk += kc[r] * kff[(r, 0)];
                    }
                    vx[i] = qx[i] - wtw - reg * ktk;
                }
                for i in 0..m {
                    ff[k * m + i] = -kff[(i, 0)];
                }
                dv1 += -ww;
                dv2 += 0.5 * (ww - reg * kk);
                store(gains, k, kfb, -1.0);
            }
            Some(umax) => {
                // box-constrained step: −u_max − ū ≤ δu ≤ u_max − ū, warm-started from the last k
                let lo: Vec<f64> = uk.iter().map(|v| -umax - v).collect();
                let hi: Vec<f64> = uk.iter().map(|v| umax - v).collect();
                let x0 = vec![0.0; m];
                let Some(qp) = box_qp(quu_reg, qu, &lo, &hi, &x0) else {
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
                    let quxf = Mat::from_fn(nf, n, |a, c| qux[(free[a], c)]);
                    let kf = -llt.solve(&quxf);
                    for (a, &i) in free.iter().enumerate() {
                        for c in 0..n {
                            kfbm[(i, c)] = kf[(a, c)];
                        }
                    }
                }
                // V_x = Q_x + Kᵀ Q_uu k + Kᵀ Q_u + Q_uxᵀ k ;
                // V_xx = Q_xx + Kᵀ Q_uu K + Kᵀ Q_ux + Q_uxᵀ K
                let quu_k = &*quu * &kffm;
                let vx_new = Mat::from_fn(n, 1, |i, _| qx[i])
                    + kfbm.transpose() * &quu_k
                    + kfbm.transpose() * &*qu_m
                    + qux.transpose() * &kffm;
                // A = Q_xx + Kᵀ Q_uu K, T2 = Kᵀ Q_ux; V_xx = sym(A) + T2 + T2ᵀ
                let mut kt_quu = Mat::<f64>::zeros(n, m);
                matmul(
                    kt_quu.as_mut(),
                    Accum::Replace,
                    kfbm.transpose(),
                    quu.as_ref(),
                    1.0,
                    Par::Seq,
                );
                vv.copy_from_slice(qxx);
                matmul(
                    MatMut::from_column_major_slice_mut(&mut vv[..], n, n),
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
                    qux,
                    1.0,
                    Par::Seq,
                );
                for j in 0..n {
                    for i in 0..=j {
                        let v = 0.5 * (vv[j * n + i] + vv[i * n + j]) + t2[(i, j)] + t2[(j, i)];
                        vv[j * n + i] = v;
                        vv[i * n + j] = v;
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
                store(gains, k, &kfbm, 1.0);
            }
        }
    }
    Ok(Some(Backward { dv1, dv2 }))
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
                    let g = &ws.gains[(k * m + i) * n..(k * m + i + 1) * n];
                    for c in 0..n {
                        acc += g[c] * dx[c];
                    }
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
    fn block_products_equal_dense_products() {
        // the const-size kernels (nx = 6, nu = 3; 13 agents, so n = 78 is not a multiple of the
        // eight-row blocks) and the general ones (nx = 2, nu = 1; nx = 4, nu = 2) against
        // Aᵀ V A, Bᵀ V A, Bᵀ V B formed with the dense I_N ⊗ A₁, I_N ⊗ B₁
        for (na, nx, nu) in [(13, 6, 3), (5, 2, 1), (3, 4, 2)] {
            let p = random_problem(na, nx, nu, (na * 100 + nx) as u64);
            let (n, m) = (na * nx, na * nu);
            let vd = Mat::from_fn(n, n, |i, j| {
                ((i * 7 + j * 3) % 11) as f64 + ((i + j) % 5) as f64
            });
            let v = Mat::from_fn(n, n, |i, j| vd[(i, j)] + vd[(j, i)]);
            let mut vbuf = vec![0.0; n * n];
            for j in 0..n {
                for i in 0..n {
                    vbuf[j * n + i] = v[(i, j)];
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
            let ava = big_a.transpose() * &v * &big_a;
            let bva = big_b.transpose() * &v * &big_a;
            let bvb = big_b.transpose() * &v * &big_b;
            let mut w = BlockWork::new(n, m);
            block_products(&p, &vbuf, &mut w);
            let check = |got: &[f64], want: &Mat<f64>, what: &str| {
                let scale = (0..want.ncols())
                    .flat_map(|j| (0..want.nrows()).map(move |i| (i, j)))
                    .fold(0.0_f64, |a, (i, j)| a.max(want[(i, j)].abs()));
                for j in 0..want.ncols() {
                    for i in 0..want.nrows() {
                        let e = (got[j * want.nrows() + i] - want[(i, j)]).abs();
                        assert!(e <= 1e-12 * scale, "{what} ({i},{j}) na={na} nx={nx}: {e}");
                    }
                }
            };
            check(&w.ava, &ava, "AᵀVA");
            check(&w.bva, &bva, "BᵀVA");
            check(&w.bvb, &bvb, "BᵀVB");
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
