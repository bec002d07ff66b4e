//! # rfswarm — random-finite-set estimation and control of swarms
//!
//! The core crate: Clohessy–Wiltshire dynamics, Gaussian-mixture intensities, the RFS cost
//! (L2² + α·quadratic, and Cauchy–Schwarz) with gradients and Hessians. No Python here; this is
//! what flight software embeds. With the default `std` feature off the crate is `#![no_std]`
//! with `alloc`.
//!
//! Conventions: agent state `[x, y, z, ẋ, ẏ, ż]` (LVLH, SI units), swarm vectors stacked
//! agent-major, matrices row-major flat slices unless a type says otherwise.
#![cfg_attr(not(feature = "std"), no_std)]
#![warn(missing_docs)]
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

extern crate alloc;

pub mod distance;
pub mod dynamics;
pub mod error;
pub mod ilqr;
pub mod lyapunov;
pub(crate) mod math;
pub mod mixture;
pub(crate) mod small;
pub mod sparse_lqr;

pub use distance::{
    CostValue, Derivatives, RfsCost, SelfInner, cs_divergence, l2_distance, rfs_cost, self_inner,
};
pub use dynamics::{MU_EARTH, cw_continuous, cw_discrete, mean_motion};
pub use error::{Error, Result};
pub use mixture::GaussianMixture;
