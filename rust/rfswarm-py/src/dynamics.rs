//! Bindings of the Clohessy-Wiltshire dynamics.

use super::*;

/// Mean motion n = sqrt(mu / a^3) of a circular orbit of radius a (m).
#[pyfunction]
#[pyo3(signature = (a, mu = rfswarm::MU_EARTH))]
pub(super) fn mean_motion(a: f64, mu: f64) -> PyResult<f64> {
    core(rfswarm::mean_motion(a, mu))
}

pub(super) fn cw_pair<'py>(
    py: Python<'py>,
    a: [[f64; 6]; 6],
    b: [[f64; 3]; 6],
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let av: Vec<f64> = a.iter().flatten().copied().collect();
    let bv: Vec<f64> = b.iter().flatten().copied().collect();
    Ok((to_2d(py, av, 6, 6)?, to_2d(py, bv, 6, 3)?))
}

/// Continuous-time Clohessy–Wiltshire matrices (A_c, B_c).
#[pyfunction]
pub(super) fn cw_continuous<'py>(
    py: Python<'py>,
    n: f64,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let (a, b) = core(rfswarm::cw_continuous(n))?;
    cw_pair(py, a, b)
}

/// Exact zero-order-hold discretization (A, B) of the CW equations.
#[pyfunction]
pub(super) fn cw_discrete<'py>(
    py: Python<'py>,
    n: f64,
    dt: f64,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let (a, b) = core(rfswarm::cw_discrete(n, dt))?;
    cw_pair(py, a, b)
}

/// One step of N identical, decoupled agents: `x_i⁺ = A x_i + B u_i` (stacked `x` (N·nx),
/// `u` (N·nu)); returns the N·nx next states.
#[pyfunction]
pub(super) fn propagate_agents<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: PyReadonlyArrayDyn<'py, f64>,
    x: PyReadonlyArrayDyn<'py, f64>,
    u: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let (av, nx, _) = mat("A", &a, None, None)?;
    let (bv, _, _) = mat("B", &b, Some(nx), None)?;
    let (xv, _) = take("x", &x, 1)?;
    let (uv, _) = take("u", &u, 1)?;
    let out = core(rfswarm::propagate_agents(&av, &bv, &xv, &uv))?;
    Ok(PyArray1::from_vec(py, out))
}
