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

use crate::cost::{CostWork, Derivatives, RfsCost, SelfInner, self_inner};
use crate::error::{Error, Result, check_finite, check_len, invalid, shape_err};
use crate::mixture::GaussianMixture;
use crate::simd::madd;

mod backward;
mod box_qp;
mod newton;
mod problem;
mod solve;
mod stage;

use backward::*;
use box_qp::*;
pub use newton::*;
pub use problem::*;
pub use solve::*;
use stage::*;

#[cfg(test)]
mod newton_tests;
#[cfg(test)]
mod tests;
