//! Bindings of OSPA, linear assignment, the chi-square quantile and the thread count.

use super::*;

/// Threads the core's parallel kernels may use (rayon's pool size; results do not depend on it).
#[pyfunction]
pub(super) fn threads() -> usize {
    rfswarm::threads()
}

/// χ² quantile (gate threshold) for `dof` degrees of freedom.
#[pyfunction]
pub(super) fn chi2_quantile(p: f64, dof: usize) -> PyResult<f64> {
    core(rfswarm::stats::chi2_quantile(p, dof))
}

/// OSPA: returns (ospa, localization, cardinality).
#[pyfunction]
pub(super) fn ospa(
    py: Python<'_>,
    x: PyReadonlyArrayDyn<'_, f64>,
    y: PyReadonlyArrayDyn<'_, f64>,
    c: f64,
    p: f64,
) -> PyResult<(f64, f64, f64)> {
    let (xv, xs) = take("X", &x, 2)?;
    let (yv, ys) = take("Y", &y, 2)?;
    let d = xs[1].max(ys[1]);
    if xs[0] > 0 && ys[0] > 0 && xs[1] != ys[1] {
        return Err(PyValueError::new_err(format!(
            "Y: dimension {} does not match X's {}",
            ys[1], xs[1]
        )));
    }
    let r = run(py, || rfswarm::ospa(&xv, &yv, d.max(1), c, p))?;
    Ok((r.ospa, r.localization, r.cardinality))
}

/// Greedy assignment by increasing cost: the column of each row, −1 for none.
#[pyfunction]
pub(super) fn greedy_assignment<'py>(
    py: Python<'py>,
    cost: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let (v, s) = take("cost", &cost, 2)?;
    let out = run(py, || rfswarm::ospa::greedy_assignment(&v, s[0], s[1]))?;
    let out: Vec<i64> = out
        .into_iter()
        .map(|j| j.map_or(-1, |j| j as i64))
        .collect();
    Ok(PyArray1::from_vec(py, out).into_any())
}

/// Minimum-cost assignment of a (rows <= cols) cost matrix: column of each row.
#[pyfunction]
pub(super) fn linear_sum_assignment(
    py: Python<'_>,
    cost: PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<Vec<usize>> {
    let (v, s) = take("cost", &cost, 2)?;
    run(py, || rfswarm::linear_sum_assignment(&v, s[0], s[1]))
}
