//! Bindings of sparse LQR: the LQR cost and the ADMM gamma path.

use super::*;

pub(super) fn parse_time(t: &str) -> PyResult<Time> {
    match t {
        "discrete" => Ok(Time::Discrete),
        "continuous" => Ok(Time::Continuous),
        _ => Err(PyValueError::new_err(format!(
            "time: must be \"discrete\" or \"continuous\", got {t:?}"
        ))),
    }
}

pub(super) fn problem(
    a: &PyReadonlyArrayDyn<'_, f64>,
    b: &PyReadonlyArrayDyn<'_, f64>,
    q: &PyReadonlyArrayDyn<'_, f64>,
    r: &PyReadonlyArrayDyn<'_, f64>,
    b2: &Option<PyReadonlyArrayDyn<'_, f64>>,
    time: &str,
) -> PyResult<LqrProblem> {
    let t = parse_time(time)?;
    let (a, b, q, r) = (
        mat_in("A", a)?,
        mat_in("B", b)?,
        mat_in("Q", q)?,
        mat_in("R", r)?,
    );
    let b2 = match b2 {
        Some(x) => Some(mat_in("B2", x)?),
        None => None,
    };
    core(LqrProblem::new(
        a.as_ref(),
        b.as_ref(),
        q.as_ref(),
        r.as_ref(),
        b2.as_ref().map(|m| m.as_ref()),
        t,
    ))
}

/// LQR performance index J(F) = trace(B2^T P B2) and its gradient; raises NotStabilizingError.
#[pyfunction]
#[pyo3(signature = (a, b, q, r, f, b2 = None, time = "discrete"))]
pub(super) fn lqr_cost<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
    r: PyReadonlyArrayDyn<'py, f64>,
    f: PyReadonlyArrayDyn<'py, f64>,
    b2: Option<PyReadonlyArrayDyn<'py, f64>>,
    time: &str,
) -> PyResult<(f64, Bound<'py, PyAny>)> {
    let prob = problem(&a, &b, &q, &r, &b2, time)?;
    let f = mat_in("F", &f)?;
    if f.nrows() != prob.m() || f.ncols() != prob.n() {
        return Err(PyValueError::new_err(format!(
            "F: expected shape ({}, {}), got ({}, {})",
            prob.m(),
            prob.n(),
            f.nrows(),
            f.ncols()
        )));
    }
    let (j, g, _, _) = run(py, || {
        prob.cost_grad(f.as_ref()).map_err(|e| match e {
            Error::NotStabilizing { margin, .. } => Error::NotStabilizing {
                arg: "F".into(),
                margin,
            },
            e => e,
        })
    })?;
    Ok((j, mat_out(py, &g)?))
}

/// Sparse LQR gamma path by proximal Newton or ADMM; returns (F_c, J_c, list of dicts).
#[pyfunction]
#[pyo3(signature = (a, b, q, r, gammas, b2 = None, time = "discrete", penalty = "weighted_l1", rho = 100.0, eps = 1e-4, max_iter = 100, f0 = None, polish = true, block = None, reweight_eps = 1e-3, method = "newton", tol = 1e-4))]
pub(super) fn sparse_lqr<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
    r: PyReadonlyArrayDyn<'py, f64>,
    gammas: PyReadonlyArrayDyn<'py, f64>,
    b2: Option<PyReadonlyArrayDyn<'py, f64>>,
    time: &str,
    penalty: &str,
    rho: f64,
    eps: f64,
    max_iter: usize,
    f0: Option<PyReadonlyArrayDyn<'py, f64>>,
    polish: bool,
    block: Option<(usize, usize)>,
    reweight_eps: f64,
    method: &str,
    tol: f64,
) -> PyResult<(Bound<'py, PyAny>, f64, Vec<Bound<'py, pyo3::types::PyDict>>)> {
    let method = match method {
        "newton" => Method::Newton,
        "admm" => Method::Admm,
        _ => {
            return Err(PyValueError::new_err(format!(
                "method: must be \"newton\" or \"admm\", got {method:?}"
            )));
        }
    };
    let prob = problem(&a, &b, &q, &r, &b2, time)?;
    let (gv, _) = take("gammas", &gammas, 1)?;
    let pen = match penalty {
        "weighted_l1" => Penalty::WeightedL1,
        "l1" => Penalty::L1,
        "cardinality" => Penalty::Cardinality,
        _ => {
            return Err(PyValueError::new_err(format!(
                "penalty: must be \"weighted_l1\", \"l1\" or \"cardinality\", got {penalty:?}"
            )));
        }
    };
    let f0 = match &f0 {
        Some(x) => Some(mat_in("F0", x)?),
        None => None,
    };
    let opt = SparseLqrOptions {
        time: prob_time(time)?,
        penalty: pen,
        rho,
        eps,
        max_iter,
        polish,
        block,
        reweight_eps,
        method,
        tol,
        ..SparseLqrOptions::default()
    };
    let path = run(py, || {
        rfswarm::sparse_lqr::sparse_lqr(&prob, &gv, f0.as_ref().map(|m| m.as_ref()), &opt)
    })?;
    let mut gains = Vec::with_capacity(path.gains.len());
    for g in &path.gains {
        let d = pyo3::types::PyDict::new(py);
        d.set_item("gamma", g.gamma)?;
        d.set_item("F", mat_out(py, &g.f)?)?;
        d.set_item("nnz", g.nnz)?;
        d.set_item("nnz_blocks", g.nnz_blocks)?;
        d.set_item("J", g.j)?;
        d.set_item("loss", g.loss)?;
        d.set_item("iterations", g.iterations)?;
        d.set_item("converged", g.converged)?;
        d.set_item("optimality", g.optimality)?;
        d.set_item("stability_margin", g.stability_margin)?;
        d.set_item("polish_gradient", g.polish_gradient)?;
        d.set_item("polish_iterations", g.polish_iterations)?;
        d.set_item("polish_converged", g.polish_converged)?;
        gains.push(d);
    }
    Ok((mat_out(py, &path.f_c)?, path.j_c, gains))
}

pub(super) fn prob_time(t: &str) -> PyResult<Time> {
    parse_time(t)
}
