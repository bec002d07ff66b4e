//! The GM-PHD filter (Vo & Ma 2006), the swarm observer, and its cardinalized form (GM-CPHD,
//! Vo, Vo & Cantoni 2007).
//!
//! Semantics, component order and tie rules are specified in `docs/phd.md`; this module follows it
//! to the letter so that results can be compared component by component with a reference.
//!
//! Speed by design:
//! - per component and scan, once: `η = H m`, `S = H P Hᵀ + R` and its Cholesky factor, the gain
//!   `K = P Hᵀ S⁻¹` and the updated covariance (Joseph form) — none depends on z;
//! - the component × measurement loop is allocation-free and specialized for dz = 1, 2, 3;
//!   parallel over measurements (or over components for tree-gated scans) with a deterministic
//!   result (every sum runs in component order on one thread);
//! - with gating, a k-d tree over the measurements finds each component's candidates;
//! - pruning can be fused into the update so that components below the threshold are never
//!   materialized (the result equals update-then-prune exactly);
//! - merging uses a k-d tree over the means with per-component reach (exactly the plain greedy
//!   algorithm's result, without its O(J²) scan).

use alloc::vec::Vec;
use alloc::{format, string::String};

use crate::error::{Error, Result, check_finite, check_len, invalid, shape_err};
use crate::kdtree::KdTree;
use crate::linalg::small::{cholesky, dsz, lower_inverse};
use crate::math::{LN_2PI, exp, floor, ln, sqrt};
use crate::mixture::{GaussianMixture, check_spd, check_symmetric};
use crate::par::{CHUNK, PHD_MIN_WORK, for_chunks1, for_chunks2, par_map, par_map_mut};
use crate::stats::chi2_quantile;

/// Below this many component–measurement pairs, gating scans all pairs (the tree costs more).
const TREE_GATE_MIN_PAIRS: usize = 4096;
/// Below this many components, merging scans all pairs.
const TREE_MERGE_MIN: usize = 64;
mod cardinality;
mod cphd;
mod filter;
mod gate;
mod merge;
mod model;
mod predict;
mod records;
mod reduce;
mod update;
mod xf;

pub use cardinality::map_cardinality;
pub(crate) use cardinality::*;
pub use cphd::*;
pub use filter::*;
pub(crate) use gate::*;
pub use merge::*;
pub use model::*;
pub use predict::*;
pub(crate) use records::*;
pub use reduce::*;
pub use update::*;

#[cfg(test)]
mod tests;
