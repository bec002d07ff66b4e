//! RFS cost between Gaussian-mixture intensities (paper eq. `overalleqn`), with the gradient and
//! Hessian w.r.t. the stacked means of `f`.
//!
//! ```text
//! D(f, g) = Σ_ij w_fi w_fj N(m_fi; m_fj, P_fi+P_fj) + Σ_ij w_gi w_gj N(m_gi; m_gj, P_gi+P_gj)
//!         − 2 Σ_ij w_fi w_gj N(m_fi; m_gj, P_fi+P_gj) − α Σ_ij w_fi w_gj ln N(m_fi; m_gj, P_fi+P_gj)
//! ```
//!
//! α = 0 is the plain L2² distance `∫(f − g)²`. Also the Cauchy–Schwarz divergence
//! `−ln(⟨f,g⟩ / sqrt(⟨f,f⟩⟨g,g⟩))`, computed in log space so that far-apart mixtures do not
//! underflow.
//!
//! Every covariance sum `P_a + P_b` is factored once ([`RfsCost::new`]); when all covariances of
//! `f` are equal and all of `g` are equal (the paper's case) two factorizations serve every pair.
//! The prepared [`RfsCost`] is then evaluated for any means of `f` without further factorizations
//! or allocation (what iLQR does at every step and line-search trial).

use alloc::vec;
use alloc::vec::Vec;
use core::mem::MaybeUninit;

use crate::error::{Error, Result, all_finite, check_finite, invalid, shape_err};
use crate::linalg::small::{
    SPD_LANES, cholesky, dot, dsz, matvec, scratch, spd_cholesky_lanes, spd_inverse,
    spd_inverse_lanes,
};
use crate::math::{LN_2PI, exp, exp_in_place, ln};
use crate::mixture::GaussianMixture;
use crate::simd::{has_avx2_fma, madd};

/// How many derivatives to compute.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Derivatives {
    /// value only
    Value = 0,
    /// value and gradient
    Gradient = 1,
    /// value, gradient and Hessian
    Hessian = 2,
}

impl Derivatives {
    /// From 0, 1 or 2.
    pub fn from_order(k: i64) -> Result<Self> {
        match k {
            0 => Ok(Self::Value),
            1 => Ok(Self::Gradient),
            2 => Ok(Self::Hessian),
            _ => Err(invalid("derivatives", "must be 0, 1 or 2")),
        }
    }
}

/// Value and (optionally) derivatives w.r.t. the stacked means of `f`
/// (`grad` has J·d entries, `hess` is J·d × J·d row-major; empty when not requested).
#[derive(Debug, Clone, PartialEq)]
pub struct CostValue {
    /// cost value
    pub value: f64,
    /// gradient (empty unless requested)
    pub grad: Vec<f64>,
    /// Hessian, row-major (empty unless requested)
    pub hess: Vec<f64>,
}

mod api;
mod block_hessian;
mod cs;
mod factors;
mod lanes;
mod local;
pub(crate) mod quad;
mod rfs_cost;
mod row;
mod row_lanes;
mod row_shared;
mod self_inner;

pub use api::*;
pub use block_hessian::*;
pub use factors::*;
use lanes::*;
pub use local::*;
pub use rfs_cost::*;
pub use self_inner::*;

#[cfg(test)]
mod local_tests;
#[cfg(test)]
mod tests;
