//! Sparse LQR (Lin, Fardad & Jovanović 2013), continuous and discrete time: the γ path by proximal
//! Newton with coordinate descent (`newton`, the default) or by ADMM (`admm`, the paper's method).
//!
//! Both algorithms, step by step, are in `docs/sparse_lqr.md`; the NumPy reference in
//! `tests/reference/sparse_lqr.py` follows ADMM's steps. Feedback is `u = −F x`.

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
mod newton;
mod options;
mod path;
mod polish;
mod problem;

use admm::*;
use f_step::*;
use newton::*;
pub use options::*;
pub use path::sparse_lqr;
use path::*;
use polish::*;
pub use problem::*;

#[cfg(test)]
mod tests;
