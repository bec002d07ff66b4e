//! Core errors to Python exceptions, in one place: ValueError, ConvergenceError, NotStabilizingError.

use super::*;

create_exception!(
    _core,
    ConvergenceError,
    PyRuntimeError,
    "An iterative method did not converge within its iteration cap."
);
create_exception!(
    _core,
    NotStabilizingError,
    PyValueError,
    "A feedback gain does not stabilize the closed loop."
);

/// The one place where core errors become Python exceptions (orphan rule: a newtype).
pub(super) struct CoreError(Error);

impl From<CoreError> for PyErr {
    fn from(e: CoreError) -> PyErr {
        let msg = e.0.to_string();
        match e.0 {
            Error::NoConvergence { .. } => ConvergenceError::new_err(msg),
            Error::NotStabilizing { .. } => NotStabilizingError::new_err(msg),
            Error::Shape { .. }
            | Error::NonFinite { .. }
            | Error::InvalidValue { .. }
            | Error::NotSymmetric { .. }
            | Error::NotPositiveDefinite { .. }
            | Error::Singular { .. } => PyValueError::new_err(msg),
        }
    }
}

pub(super) fn core<T>(r: rfswarm::Result<T>) -> PyResult<T> {
    r.map_err(|e| CoreError(e).into())
}
