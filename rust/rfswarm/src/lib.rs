//! # rfswarm — random-finite-set estimation and control of swarms
//!
//! The core crate: Clohessy–Wiltshire dynamics, Gaussian-mixture intensities, the RFS cost
//! (L2² + α·quadratic, and Cauchy–Schwarz) with gradients and Hessians. No Python here; this is
//! what flight software embeds. With the default `std` feature off the crate is `#![no_std]`
//! with `alloc`.
//!
//! Conventions: agent state `[x, y, z, ẋ, ẏ, ż]` (LVLH, SI units), swarm vectors stacked
//! agent-major, matrices row-major flat slices unless a type says otherwise (faer `Mat` for the
//! swarm-size solvers).
//!
//! ```
//! use rfswarm::{Derivatives, GaussianMixture, RfsCost, cw_discrete, mean_motion, MU_EARTH};
//!
//! # fn main() -> Result<(), rfswarm::Error> {
//! // CW dynamics of a chief at 405 km altitude, 10 s steps
//! let n = mean_motion(6_778_137.0, MU_EARTH)?;
//! let (a, _b) = cw_discrete(n, 10.0)?;
//! assert!((a[0][0] - (4.0 - 3.0 * (n * 10.0).cos())).abs() < 1e-15);
//!
//! // two agents and a two-point desired formation, unit weights, covariance 0.25 I
//! let cov: Vec<f64> = (0..36).map(|k| if k % 7 == 0 { 0.25 } else { 0.0 }).collect();
//! let covs2 = [cov.clone(), cov].concat();
//! let f = GaussianMixture::new(6, vec![1.0; 2], vec![0.0; 12], covs2.clone())?;
//! let mut goal = vec![0.0; 12];
//! goal[0] = 2.0; // first desired point 2 m radial
//! goal[6 + 1] = -2.0; // second 2 m behind along-track
//! let g = GaussianMixture::new(6, vec![1.0; 2], goal, covs2)?;
//!
//! // prepare once (covariance sums factored), evaluate for any means of f without allocating
//! let cost = RfsCost::new(&f, &g, 1.0)?;
//! let mut grad = vec![0.0; 12];
//! let mut hess = vec![0.0; 144];
//! let d = cost.eval_into(f.means(), Derivatives::Hessian, &mut grad, &mut hess)?;
//! assert!(d.is_finite() && grad.iter().any(|v| *v != 0.0));
//! # Ok(())
//! # }
//! ```
#![cfg_attr(not(feature = "std"), no_std)]
#![warn(missing_docs)]
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

extern crate alloc;

pub mod budget;
pub mod cost;
pub mod dynamics;
pub mod error;
pub mod ilqr;
pub mod kdtree;
pub mod linalg;
pub mod local_lqr;
pub(crate) mod math;
pub mod mixture;
pub mod onboard;
pub mod ospa;
pub mod par;
pub mod phd;
pub(crate) mod simd;
pub mod sparse_lqr;
pub mod stats;
#[doc(hidden)]
pub mod testing;

/// The RFS cost module under its former name: [`cost`].
pub use cost as distance;
/// The solvers under the module name of their SciPy counterparts: [`linalg`].
pub use linalg as lyapunov;

pub use cost::{
    CostValue, CostWork, Derivatives, RfsCost, SelfInner, cs_divergence, l2_distance, rfs_cost,
    self_inner,
};
pub use dynamics::{MU_EARTH, cw_continuous, cw_discrete, mean_motion, propagate_agents};
pub use error::{Error, Result};
pub use mixture::GaussianMixture;
pub use ospa::{Ospa, linear_sum_assignment, ospa};
pub use phd::{
    Clutter, CphdUpdated, GmCphdFilter, GmPhdFilter, PhdModel, SpawnTerm, UpdateOptions, Updated,
};

/// Threads the core's parallel kernels may use: rayon's pool size (`RAYON_NUM_THREADS`, else the
/// number of CPUs) with the `parallel` feature, 1 without it. Every kernel returns the same bits
/// whatever this is (work is split by rows or chunks and reduced in order).
pub fn threads() -> usize {
    #[cfg(feature = "parallel")]
    {
        rayon::current_num_threads()
    }
    #[cfg(not(feature = "parallel"))]
    {
        1
    }
}
