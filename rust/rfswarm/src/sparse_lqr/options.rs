//! Sparse-LQR options, penalties and results: the sparse gains of a gamma path.

use super::*;

/// Time domain of the LQR problem.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Time {
    /// `x⁺ = A x + B u`
    Discrete,
    /// `ẋ = A x + B u`
    Continuous,
}

/// Sparsity-promoting penalty `g(G)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Penalty {
    /// weighted ℓ1 with reweighting `W = 1/(|F| + ε_w)`
    WeightedL1,
    /// plain ℓ1
    L1,
    /// cardinality (number of non-zeros), by truncation
    Cardinality,
}

/// The algorithm of a γ path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// proximal Newton with coordinate descent on the quadratic model (`newton.rs`)
    Newton,
    /// ADMM with Anderson–Moore F-steps (Lin, Fardad & Jovanović; `admm.rs`)
    Admm,
}

/// Options of [`sparse_lqr`]; the ADMM defaults are those of Lin et al. and `docs/sparse_lqr.md`.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseLqrOptions {
    /// time domain (informational: the algorithm follows the [`LqrProblem`]'s own time domain)
    pub time: Time,
    /// algorithm
    pub method: Method,
    /// penalty
    pub penalty: Penalty,
    /// ADMM penalty parameter ρ
    pub rho: f64,
    /// ADMM tolerance on ‖F − G‖_F and ‖G − G_old‖_F
    pub eps: f64,
    /// iterations per γ: ADMM iterations, or proximal Newton steps
    pub max_iter: usize,
    /// proximal Newton: the relative subgradient residual (see [`SparseGain::optimality`]) that
    /// ends a γ
    pub tol: f64,
    /// polish each gain on its sparsity pattern
    pub polish: bool,
    /// block sparsity: `(rows, cols)` of the blocks (e.g. `(3, 6)` per agent)
    pub block: Option<(usize, usize)>,
    /// ε_w of the reweighting
    pub reweight_eps: f64,
    /// Anderson–Moore iterations per F-step
    pub inner_max_iter: usize,
    /// polishing steps
    pub polish_max_iter: usize,
}

impl Default for SparseLqrOptions {
    fn default() -> Self {
        Self {
            time: Time::Discrete,
            method: Method::Newton,
            penalty: Penalty::WeightedL1,
            rho: 100.0,
            eps: 1e-4,
            max_iter: 100,
            tol: 1e-4,
            polish: true,
            block: None,
            reweight_eps: 1e-3,
            inner_max_iter: 10,
            polish_max_iter: 50,
        }
    }
}

/// One point of the γ path.
#[derive(Debug, Clone)]
pub struct SparseGain {
    /// sparsity weight γ
    pub gamma: f64,
    /// the gain (polished when requested), m×n
    pub f: Mat<f64>,
    /// size of the sparsity pattern: the free entries of the structured gain (the non-zeros of the
    /// ADMM iterate G, or the entries of its non-zero blocks with block sparsity)
    pub nnz: usize,
    /// number of non-zero blocks (when block sparsity is used; else equals nnz)
    pub nnz_blocks: usize,
    /// performance index J(F)
    pub j: f64,
    /// (J − J_c)/J_c
    pub loss: f64,
    /// iterations used (ADMM iterations or proximal Newton steps)
    pub iterations: usize,
    /// the method converged and the gain is stabilizing
    pub converged: bool,
    /// relative subgradient residual of the ℓ1 problem at the unpolished sparse gain `G` (ADMM's
    /// sparse iterate, Newton's iterate): `‖r‖_F / (‖∇J‖_F + γ‖W_S‖_F + 10⁻⁸ J_c/‖F_c‖_F)` with, per
    /// entry (or block) b, `r_b = ∇J_b + γ W_b G_b/‖G_b‖` where `G_b ≠ 0` and
    /// `max(‖∇J_b‖ − γ W_b, 0)` where it is zero (W from G for the weighted ℓ1; ones for ℓ1). NaN
    /// for the cardinality penalty and for a `G` that does not stabilize.
    pub optimality: f64,
    /// 1 − ρ(A − BF) (discrete) or −max Re λ(A − BF) (continuous); > 0 means stable
    pub stability_margin: f64,
    /// ‖Π_S ∇J(F)‖_F after polishing (first-order optimality on the pattern)
    pub polish_gradient: f64,
    /// polishing steps used
    pub polish_iterations: usize,
    /// polishing met its tolerance
    pub polish_converged: bool,
}

/// The γ path of [`sparse_lqr`].
#[derive(Debug, Clone)]
pub struct SparseLqrPath {
    /// centralized optimum (LQR gain)
    pub f_c: Mat<f64>,
    /// J(F_c)
    pub j_c: f64,
    /// one entry per γ, in the order given
    pub gains: Vec<SparseGain>,
    /// the algorithm that computed the path
    pub method: Method,
}
