//! Core errors to Python exceptions, in one place: ValueError, MemoryError, KeyboardInterrupt,
//! ConvergenceError, NotStabilizingError; and [`run`], the way every long core call is made.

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
            Error::OutOfMemory { .. } => PyMemoryError::new_err(msg),
            // the exception the signal handler raised (KeyboardInterrupt), else a plain one
            Error::Interrupted => PENDING
                .with(|p| p.borrow_mut().take())
                .unwrap_or_else(|| PyKeyboardInterrupt::new_err(msg)),
        }
    }
}

std::thread_local! {
    /// The exception raised by a signal handler during a [`run`] (taken when it is reported).
    static PENDING: std::cell::RefCell<Option<PyErr>> = const { std::cell::RefCell::new(None) };
}

/// The core's interrupt check (see `rfswarm::budget`): takes the GIL for a moment and runs
/// Python's signal handlers; an exception they raise (Ctrl-C: KeyboardInterrupt) is kept for
/// [`run`] to re-raise and stops the computation.
fn signals_raised() -> bool {
    Python::attach(|py| match py.check_signals() {
        Ok(()) => false,
        Err(e) => {
            PENDING.with(|p| *p.borrow_mut() = Some(e));
            true
        }
    })
}

/// Run a core computation without the GIL, stoppable by Ctrl-C at the core's checkpoints, and
/// map its error to an exception ([`core`]). A panic (a bug: the core reports every input error
/// as an `Error`) becomes a RuntimeError instead of unwinding into Python as `PanicException`, a
/// `BaseException` that `except Exception` misses; a failed allocation inside faer becomes a
/// MemoryError.
pub(super) fn run<T: Send>(
    py: Python<'_>,
    f: impl FnOnce() -> rfswarm::Result<T> + Send,
) -> PyResult<T> {
    PENDING.with(|p| p.borrow_mut().take());
    let out = py.detach(|| {
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            rfswarm::budget::with_interrupt_check(signals_raised, f)
        }))
    });
    match out {
        Ok(r) => core(r),
        Err(payload) => {
            let msg = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "(no message)".into());
            if msg.contains("AllocError") || msg.contains("memory allocation") {
                Err(PyMemoryError::new_err(format!(
                    "out of memory in a matrix operation: {msg}"
                )))
            } else {
                Err(PyRuntimeError::new_err(format!(
                    "internal error in the rfswarm core (please report it): {msg}"
                )))
            }
        }
    }
}

pub(super) fn core<T>(r: rfswarm::Result<T>) -> PyResult<T> {
    r.map_err(|e| CoreError(e).into())
}

/// Call a Python progress callback with one line of text from inside a [`run`]: takes the GIL
/// for the call; an exception it raises is kept for [`run`] to re-raise and stops the
/// computation.
pub(super) fn call_progress(cb: &Py<PyAny>, line: String) -> rfswarm::Result<()> {
    Python::attach(|py| match cb.call1(py, (line,)) {
        Ok(_) => Ok(()),
        Err(e) => {
            PENDING.with(|p| *p.borrow_mut() = Some(e));
            Err(Error::Interrupted)
        }
    })
}
