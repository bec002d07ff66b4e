//! Sparse LQR by ADMM (Lin, Fardad & Jovanović 2013), continuous and discrete time.
//!
//! The algorithm, step by step, is in `docs/sparse_lqr.md`; the NumPy reference in
//! `tests/reference/sparse_lqr.py` follows the same steps. Feedback is `u = −F x`.

use alloc::vec::Vec;
use faer::{Mat, MatRef, Side};

use crate::error::{Error, Result, invalid, shape_err};
use crate::linalg::Fro;
use crate::linalg::{
    check_finite_mat, check_lqr_shapes, dlqr, gramians_continuous, gramians_discrete, lqr,
    spectral_abscissa, spectral_radius,
};

mod admm;
mod f_step;
mod options;
mod polish;
mod problem;

pub use admm::*;
use f_step::*;
pub use options::*;
use polish::*;
pub use problem::*;

#[cfg(test)]
mod tests;
