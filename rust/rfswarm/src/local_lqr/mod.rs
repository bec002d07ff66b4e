//! Localized and decentralized LQR gains for large swarms, and their certificates at scale.
//!
//! The swarm is N identical, decoupled agents `x_i⁺ = A x_i + B u_i` coupled only through a
//! block-sparse state weight Q (the RFS cost's Hessian at a design point, on the neighbour graph
//! of its Gaussian overlaps). The centralized gain's row blocks decay with graph distance (Motee &
//! Jadbabaie 2008), so each agent's row block is computed from the LQR problem of its
//! neighbourhood alone (Borrelli & Keviczky 2008): N independent small DAREs, in parallel, O(N)
//! in all for a bounded neighbourhood, instead of sparse-LQR's dense 6N-state Lyapunov equations
//! per iteration. The certificates never form a dense 6N×6N matrix: the margin of a block-diagonal
//! gain from its N diagonal blocks, the cost J(F) by probing ([`lqr_cost_probing`]).
//!
//! - [`SymBlocks`], [`BlockRows`]: symmetric block-sparse weights and block-sparse gains (BSR);
//! - [`psd_by_terms`]: the per-term PSD projection of the RFS cost Hessian;
//! - [`local_gains`]: the localized (`hops ≥ 1`) and decentralized (`hops = 0`) gains;
//! - [`lqr_cost_probing`], [`block_diagonal_margin`], [`closed_loop_apply`]: certificates;
//! - [`agent_controls_sparse`]: each agent's control from its in-neighbours' states.

use alloc::format;
use alloc::vec;
use alloc::vec::Vec;

use faer::{Mat, MatRef};

use crate::cost::BlockHessian;
use crate::error::{Error, Result, check_finite, invalid, shape_err};

mod blocks;
mod certify;
mod design;
#[cfg(test)]
mod tests;

use blocks::sym_eig;
pub use blocks::{BlockRows, SymBlocks};
pub use certify::{
    ProbedCost, agent_controls_sparse, block_diagonal_margin, closed_loop_apply,
    distance_colouring, lqr_cost_probing,
};
pub use design::{local_gains, local_gains_rows, neighbourhoods, psd_by_terms};
