//! Bindings of Gaussian-mixture validation, propagation and evaluation.

use super::*;

/// Validate a mixture (weights (J,), means (J, d), covs (J, d, d)); raises ValueError.
#[pyfunction]
pub(super) fn mixture_validate(
    weights: PyReadonlyArrayDyn<'_, f64>,
    means: PyReadonlyArrayDyn<'_, f64>,
    covs: PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<()> {
    mixture("", &weights, &means, &covs).map(|_| ())
}

/// Propagate a mixture: m' = A m + B u, P' = A P A^T + Q. Returns (means, covs).
#[pyfunction]
#[pyo3(signature = (weights, means, covs, a, b = None, u = None, q = None))]
pub(super) fn mixture_propagate<'py>(
    py: Python<'py>,
    weights: PyReadonlyArrayDyn<'py, f64>,
    means: PyReadonlyArrayDyn<'py, f64>,
    covs: PyReadonlyArrayDyn<'py, f64>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: Option<PyReadonlyArrayDyn<'py, f64>>,
    u: Option<PyReadonlyArrayDyn<'py, f64>>,
    q: Option<PyReadonlyArrayDyn<'py, f64>>,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let mix = mixture("", &weights, &means, &covs)?;
    let d = mix.dim();
    let j = mix.n_components();
    let (av, _, _) = mat("A", &a, Some(d), Some(d))?;
    let (bv, du) = match &b {
        Some(b) => {
            let (v, _, c) = mat("B", b, Some(d), None)?;
            (v, c)
        }
        None => (Vec::new(), 0),
    };
    let uv = match &u {
        Some(u) => {
            let sh = u.shape().to_vec();
            let ok = (sh.len() == 1 && sh[0] == du) || (sh.len() == 2 && sh[0] == j && sh[1] == du);
            if !ok || b.is_none() {
                return Err(PyValueError::new_err(format!(
                    "u: expected shape ({j}, {du}) or ({du},) with B given, got {}",
                    shape_str(&sh)
                )));
            }
            take("u", u, sh.len())?.0
        }
        None => Vec::new(),
    };
    let qv = match &q {
        Some(q) => mat("Q", q, Some(d), Some(d))?.0,
        None => Vec::new(),
    };
    let out = core(mix.propagate(&av, &bv, &uv, &qv))?;
    Ok((
        to_2d(py, out.means().to_vec(), j, d)?,
        to_3d(py, out.covs().to_vec(), j, d, d)?,
    ))
}

/// Evaluate the mixture intensity at points (M, d).
#[pyfunction]
pub(super) fn mixture_evaluate<'py>(
    py: Python<'py>,
    weights: PyReadonlyArrayDyn<'py, f64>,
    means: PyReadonlyArrayDyn<'py, f64>,
    covs: PyReadonlyArrayDyn<'py, f64>,
    points: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let mix = mixture("", &weights, &means, &covs)?;
    let (pv, _, _) = mat("points", &points, None, Some(mix.dim()))?;
    Ok(run(py, || mix.evaluate(&pv))?.into_pyarray(py))
}
