//! The one error type of the core.
//!
//! Every input a caller controls is checked and reported through [`Error`]; the core never
//! panics on such input. Bindings map each variant to an exception in one place.

use alloc::string::String;
use core::fmt;

/// Errors returned by the core.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// An argument has the wrong shape or length.
    Shape {
        /// argument name as the caller knows it
        arg: String,
        /// what was expected
        expected: String,
        /// what was given
        got: String,
    },
    /// An argument holds NaN or an infinity.
    NonFinite {
        /// argument name
        arg: String,
    },
    /// A value outside its allowed range (negative weight, dt ≤ 0, probability outside [0, 1], ...).
    InvalidValue {
        /// argument name
        arg: String,
        /// what is wrong
        reason: String,
    },
    /// A matrix that must be symmetric is not.
    NotSymmetric {
        /// argument name
        arg: String,
        /// index of the offending matrix in a stack (0 for a single matrix)
        index: usize,
    },
    /// A matrix that must be symmetric positive definite is not.
    NotPositiveDefinite {
        /// argument name
        arg: String,
        /// index of the offending matrix in a stack (0 for a single matrix)
        index: usize,
    },
    /// A gain does not stabilize the closed loop.
    NotStabilizing {
        /// argument name
        arg: String,
        /// spectral radius (discrete) or spectral abscissa (continuous) found
        margin: f64,
    },
    /// An iterative method hit its iteration cap or stalled.
    NoConvergence {
        /// which method
        method: String,
        /// iterations performed
        iterations: usize,
        /// final residual or step measure
        residual: f64,
    },
    /// The problem is numerically singular (e.g. a Lyapunov operator with λ_i λ_j = 1).
    Singular {
        /// what was singular
        what: String,
    },
    /// The memory an operation needs cannot be had (see [`crate::budget`]).
    OutOfMemory {
        /// what needed it (the buffer, named after the argument that sizes it)
        what: String,
        /// bytes requested (`usize::MAX`: the size overflows)
        bytes: usize,
    },
    /// The caller's interrupt check stopped the computation (see [`crate::budget::checkpoint`]).
    Interrupted,
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Shape { arg, expected, got } => {
                write!(f, "{arg}: expected shape {expected}, got {got}")
            }
            Error::NonFinite { arg } => write!(f, "{arg}: contains NaN or infinity"),
            Error::InvalidValue { arg, reason } => write!(f, "{arg}: {reason}"),
            Error::NotSymmetric { arg, index } => {
                write!(f, "{arg}: matrix {index} is not symmetric")
            }
            Error::NotPositiveDefinite { arg, index } => {
                write!(
                    f,
                    "{arg}: matrix {index} is not symmetric positive definite"
                )
            }
            Error::NotStabilizing { arg, margin } => write!(
                f,
                "{arg}: closed loop is not stable (spectral radius (discrete) or abscissa (continuous) {margin:.6e})"
            ),
            Error::NoConvergence {
                method,
                iterations,
                residual,
            } => write!(
                f,
                "{method}: no convergence after {iterations} iterations (residual {residual:.3e})"
            ),
            Error::Singular { what } => write!(f, "singular problem: {what}"),
            Error::OutOfMemory { what, bytes } if *bytes == usize::MAX => {
                write!(f, "{what}: the size overflows the address space")
            }
            Error::OutOfMemory { what, bytes } => write!(
                f,
                "{what}: needs {:.3} GB, which cannot be allocated",
                *bytes as f64 / 1e9
            ),
            Error::Interrupted => write!(f, "interrupted"),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for Error {}

/// Result alias of the core.
pub type Result<T> = core::result::Result<T, Error>;

pub(crate) fn shape_err(arg: &str, expected: impl Into<String>, got: impl Into<String>) -> Error {
    Error::Shape {
        arg: arg.into(),
        expected: expected.into(),
        got: got.into(),
    }
}

pub(crate) fn invalid(arg: &str, reason: impl Into<String>) -> Error {
    Error::InvalidValue {
        arg: arg.into(),
        reason: reason.into(),
    }
}

/// Whether every value of `x` is finite, in one vectorized pass (`0·v` is ±0 for a finite `v`
/// and NaN otherwise; eight independent sums).
pub(crate) fn all_finite(x: &[f64]) -> bool {
    let mut acc = [0.0_f64; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for k in 0..8 {
            acc[k] += c[k] * 0.0;
        }
    }
    let rest = chunks.remainder().iter().fold(0.0, |a, &v| a + v * 0.0);
    (acc.iter().sum::<f64>() + rest) == 0.0
}

/// Check that every value of `x` is finite.
pub(crate) fn check_finite(arg: &str, x: &[f64]) -> Result<()> {
    if x.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(Error::NonFinite { arg: arg.into() })
    }
}

/// Check a flat slice has exactly `len` entries.
pub(crate) fn check_len(arg: &str, x: &[f64], len: usize, shape: impl Into<String>) -> Result<()> {
    if x.len() == len {
        Ok(())
    } else {
        Err(shape_err(arg, shape, alloc::format!("{} values", x.len())))
    }
}

/// Check that every value of `x` is finite (for bindings and other callers).
pub fn check_finite_pub(arg: &str, x: &[f64]) -> Result<()> {
    check_finite(arg, x)
}
