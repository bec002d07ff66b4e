//! Python bindings of the rfswarm core, a file per domain: convert and validate NumPy arrays,
//! release the GIL for heavy calls, map core errors to Python exceptions. No mathematics lives
//! here; the module `rfswarm._core` is declared below from the domains' functions and classes.

use numpy::{IntoPyArray, PyArray1, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyKeyboardInterrupt, PyMemoryError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use faer::Mat;
use rfswarm::sparse_lqr::{LqrProblem, Method, Penalty, SparseLqrOptions, Time};
use rfswarm::{Derivatives, Error, GaussianMixture, RfsCost};

mod convert;
mod cost;
mod dynamics;
mod error;
mod ilqr;
mod large;
mod local;
mod metrics;
mod mixture;
mod onboard;
mod phd;
mod solvers;
mod sparse_lqr;

use convert::*;
use error::*;

/// `rfswarm._core`: what each domain file exports.
#[pymodule]
mod _core {
    use pyo3::prelude::*;

    #[pymodule_export]
    use super::cost::{MixtureCore, cs_divergence, mixture_self_inner, rfs_cost, rfs_cost_mix};
    #[pymodule_export]
    use super::dynamics::{cw_continuous, cw_discrete, mean_motion, propagate_agents};
    #[pymodule_export]
    use super::ilqr::RfsControlProblemCore;
    #[pymodule_export]
    use super::large::{StructuredProblemCore, assignment_warm_start, rfs_cost_local};
    #[pymodule_export]
    use super::local::{
        agent_controls_sparse, block_diagonal_margin, block_psd, local_gains, lqr_cost_probing,
    };
    #[pymodule_export]
    use super::metrics::{chi2_quantile, greedy_assignment, linear_sum_assignment, ospa, threads};
    #[pymodule_export]
    use super::mixture::{mixture_evaluate, mixture_propagate, mixture_validate};
    #[pymodule_export]
    use super::onboard::{
        AgentControllerCore, FixedPhdCore, agent_controls, package_crc32, read_agent_package,
        write_agent_package,
    };
    #[pymodule_export]
    use super::phd::{
        GmCphdFilterCore, GmPhdFilterCore, PhdModelCore, cphd_predict, cphd_update, phd_cap,
        phd_extract, phd_merge, phd_predict, phd_prune, phd_update, uniform_clutter,
    };
    #[pymodule_export]
    use super::solvers::{
        dlqr, lqr, solve_continuous_lyapunov, solve_discrete_lyapunov, solve_sylvester,
    };
    #[pymodule_export]
    use super::sparse_lqr::{lqr_cost, sparse_lqr};

    #[pymodule_init]
    fn init(m: &Bound<'_, PyModule>) -> PyResult<()> {
        m.add("__version__", env!("CARGO_PKG_VERSION"))?;
        m.add(
            "ConvergenceError",
            m.py().get_type::<super::error::ConvergenceError>(),
        )?;
        m.add(
            "NotStabilizingError",
            m.py().get_type::<super::error::NotStabilizingError>(),
        )?;
        Ok(())
    }
}
