//! Bindings of RFS control by iLQR.

use super::*;

/// The RFS control problem, validated and prepared once in the core (`rfswarm.RfsControlProblem`
/// builds it the first time it is solved or evaluated).
#[pyclass(module = "rfswarm._core", frozen)]
pub(super) struct RfsControlProblemCore {
    inner: rfswarm::ilqr::RfsControlProblem,
}

impl RfsControlProblemCore {
    /// Sizes (T, N·nx, N·nu).
    fn sizes(&self) -> (usize, usize, usize) {
        let p = &self.inner;
        (p.horizon(), p.n_agents() * p.nx(), p.n_agents() * p.nu())
    }

    /// A control sequence (T, N·nu) named `name`, checked for shape and finiteness.
    fn controls(&self, name: &str, u: &PyReadonlyArrayDyn<'_, f64>) -> PyResult<Vec<f64>> {
        let (t, _, m) = self.sizes();
        let (v, s) = take(name, u, 2)?;
        if s != [t, m] {
            return Err(PyValueError::new_err(format!(
                "{name}: expected shape ({t}, {m}), got {}",
                shape_str(&s)
            )));
        }
        core(rfswarm::error::check_finite_pub(name, &v))?;
        Ok(v)
    }
}

/// The desired mixtures at k = 0..T from their stacked weights (T+1, J), means (T+1, J, d) and
/// covariances (T+1, J, d, d).
pub(super) fn desired_mixtures(
    dw: &PyReadonlyArrayDyn<'_, f64>,
    dm: &PyReadonlyArrayDyn<'_, f64>,
    dc: &PyReadonlyArrayDyn<'_, f64>,
    d: usize,
) -> PyResult<Vec<GaussianMixture>> {
    let (wv, ws) = take("desired.weights", dw, 2)?;
    let (mv, ms) = take("desired.means", dm, 3)?;
    let (cv, cs) = take("desired.covs", dc, 4)?;
    let (t1, jg) = (ws[0], ws[1]);
    if ms != [t1, jg, d] || cs != [t1, jg, d, d] {
        return Err(PyValueError::new_err(format!(
            "desired: expected weights (T+1, J), means (T+1, J, {d}), covs (T+1, J, {d}, {d}); got {}, {}, {}",
            shape_str(&ws),
            shape_str(&ms),
            shape_str(&cs)
        )));
    }
    let mut desired = Vec::with_capacity(t1);
    for k in 0..t1 {
        desired.push(core(GaussianMixture::new_named(
            "desired",
            d,
            wv[k * jg..(k + 1) * jg].to_vec(),
            mv[k * jg * d..(k + 1) * jg * d].to_vec(),
            cv[k * jg * d * d..(k + 1) * jg * d * d].to_vec(),
        ))?);
    }
    Ok(desired)
}

#[pymethods]
impl RfsControlProblemCore {
    /// Per-agent `a` (nx, nx), `b` (nx, nu), `r` (nu, nu), `q` (nx, nx); the initial mixture
    /// (`w0`, `m0`, `c0`); the desired mixtures at k = 0..T stacked (`dw` (T+1, J), `dm`
    /// (T+1, J, nx), `dc` (T+1, J, nx, nx)); the cost weights; whether covariances propagate.
    #[new]
    fn new(
        py: Python<'_>,
        a: PyReadonlyArrayDyn<'_, f64>,
        b: PyReadonlyArrayDyn<'_, f64>,
        r: PyReadonlyArrayDyn<'_, f64>,
        q: PyReadonlyArrayDyn<'_, f64>,
        w0: PyReadonlyArrayDyn<'_, f64>,
        m0: PyReadonlyArrayDyn<'_, f64>,
        c0: PyReadonlyArrayDyn<'_, f64>,
        dw: PyReadonlyArrayDyn<'_, f64>,
        dm: PyReadonlyArrayDyn<'_, f64>,
        dc: PyReadonlyArrayDyn<'_, f64>,
        alpha: f64,
        l2_weight: f64,
        terminal_weight: f64,
        propagate: bool,
    ) -> PyResult<Self> {
        let init = mixture("initial", &w0, &m0, &c0)?;
        let d = init.dim();
        let (av, _, _) = mat("A", &a, Some(d), Some(d))?;
        let (bv, _, nu) = mat("B", &b, Some(d), None)?;
        let (rv, _, _) = mat("R", &r, Some(nu), Some(nu))?;
        let (qv, _, _) = mat("Q", &q, Some(d), Some(d))?;
        let desired = desired_mixtures(&dw, &dm, &dc, d)?;
        let inner = run(py, || {
            rfswarm::ilqr::RfsControlProblem::new(
                &av,
                &bv,
                &rv,
                &qv,
                &init,
                &desired,
                alpha,
                l2_weight,
                terminal_weight,
                propagate,
            )
        })?;
        Ok(Self { inner })
    }

    /// Horizon T.
    #[getter]
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }

    /// Number of agents N.
    #[getter]
    fn n_agents(&self) -> usize {
        self.inner.n_agents()
    }

    /// iLQR from `u0` (T, N·nu; zero controls if None); returns a dict with X, U, K, k,
    /// cost_history, iterations, converged, mu.
    #[pyo3(signature = (u0 = None, max_iter = 100, tol_cost = 1e-7, tol_grad = 1e-6, mu0 = 0.0, u_max = None))]
    fn solve<'py>(
        &self,
        py: Python<'py>,
        u0: Option<PyReadonlyArrayDyn<'py, f64>>,
        max_iter: usize,
        tol_cost: f64,
        tol_grad: f64,
        mu0: f64,
        u_max: Option<f64>,
    ) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        let (t, n, m) = self.sizes();
        let u0v = match &u0 {
            Some(u) => self.controls("u0", u)?,
            None => Vec::new(),
        };
        if !(tol_cost.is_finite() && tol_cost >= 0.0 && tol_grad.is_finite() && tol_grad >= 0.0) {
            return Err(PyValueError::new_err(
                "tol_cost, tol_grad: must be finite and >= 0",
            ));
        }
        if !(mu0.is_finite() && mu0 >= 0.0) {
            return Err(PyValueError::new_err("mu0: must be finite and >= 0"));
        }
        let opt = rfswarm::ilqr::IlqrOptions {
            max_iter,
            tol_cost,
            tol_grad,
            mu0,
            u_max,
            ..Default::default()
        };
        let sol = run(py, || rfswarm::ilqr::solve(&self.inner, &u0v, &opt))?;
        let d = pyo3::types::PyDict::new(py);
        d.set_item("X", to_2d(py, sol.x, t + 1, n)?)?;
        d.set_item("U", to_2d(py, sol.u, t, m)?)?;
        // the core's flat row-major buffer becomes the array (no copy)
        d.set_item("K", to_3d(py, sol.gains, t, m, n)?)?;
        d.set_item("k", to_2d(py, sol.feedforward, t, m)?)?;
        d.set_item("cost_history", PyArray1::from_vec(py, sol.cost_history))?;
        d.set_item("iterations", sol.iterations)?;
        d.set_item("converged", sol.converged)?;
        d.set_item("mu", sol.mu)?;
        Ok(d)
    }

    /// Total cost of the control sequence `u` (T, N·nu), the rolled-out stacked means and the
    /// gradient w.r.t. the controls (adjoint method): (J, X, dJ/dU).
    fn cost<'py>(
        &self,
        py: Python<'py>,
        u: PyReadonlyArrayDyn<'py, f64>,
    ) -> PyResult<(f64, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        let (t, n, m) = self.sizes();
        let uv = self.controls("U", &u)?;
        let ((x, j), g) = run(py, || {
            Ok((self.inner.rollout(&uv)?, self.inner.control_gradient(&uv)?))
        })?;
        Ok((j, to_2d(py, x, t + 1, n)?, to_2d(py, g, t, m)?))
    }
}
