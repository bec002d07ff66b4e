//! Bindings of the large-swarm path: the truncated RFS cost with its block-sparse Hessian, and
//! the structured RFS control solver.

use super::*;
use rfswarm::cost::LocalCost;
use rfswarm::ilqr::{NewtonOptions, NewtonProgress, StructuredProblem};

/// The Hessian as SciPy's BSR triplet `(data (nnzb, d, d), indices, indptr)`.
type Bsr<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>);

/// The truncated RFS cost on prepared mixtures: `(value, grad|None, hess|None, bsr|None)` with
/// the Hessian dense (`sparse=False`) or as a BSR triplet (`sparse=True`).
#[pyfunction]
#[pyo3(signature = (fmix, gmix, alpha, derivatives = 2, l2_weight = 1.0, tol = 0.0, sparse = false))]
#[allow(clippy::type_complexity)]
pub(super) fn rfs_cost_local<'py>(
    py: Python<'py>,
    fmix: &Bound<'py, cost::MixtureCore>,
    gmix: &Bound<'py, cost::MixtureCore>,
    alpha: f64,
    derivatives: i64,
    l2_weight: f64,
    tol: f64,
    sparse: bool,
) -> PyResult<(
    f64,
    Option<Bound<'py, PyAny>>,
    Option<Bound<'py, PyAny>>,
    Option<Bsr<'py>>,
)> {
    let k = core(Derivatives::from_order(derivatives))?;
    let (f, g) = (&fmix.get().inner, &gmix.get().inner);
    if f.dim() != g.dim() {
        return Err(PyValueError::new_err(format!(
            "g: dimension {} does not match the dimension {} of f",
            g.dim(),
            f.dim()
        )));
    }
    let (d, n) = (f.dim(), f.n_components() * f.dim());
    let want_h = k >= Derivatives::Hessian;
    let (value, grad, dense, bsr) = run(py, || {
        let c = LocalCost::new(f, g, alpha, l2_weight, tol)?;
        let mut grad = vec![0.0; if k >= Derivatives::Gradient { n } else { 0 }];
        let mut h = rfswarm::cost::BlockHessian::default();
        let v = c.eval_into(
            f.means(),
            k,
            &mut grad,
            Some(&mut h),
            &mut Default::default(),
        )?;
        if !v.is_finite() || !grad.iter().all(|x| x.is_finite()) {
            return Err(Error::InvalidValue {
                arg: "f, g".into(),
                reason: "the cost or its derivatives overflow f64 (weights, means or covariances \
                         too extreme in magnitude; rescale the problem)"
                    .into(),
            });
        }
        let (dense, bsr) = match (want_h, sparse) {
            (false, _) => (None, None),
            (true, false) => (Some(h.to_dense()?), None),
            (true, true) => (None, Some(h.to_bsr())),
        };
        Ok((v, grad, dense, bsr))
    })?;
    let grad = (k >= Derivatives::Gradient).then(|| PyArray1::from_vec(py, grad).into_any());
    let dense = match dense {
        Some(h) => Some(to_2d(py, h, n, n)?),
        None => None,
    };
    let bsr = match bsr {
        Some((indptr, indices, data)) => {
            let nb = indices.len();
            Some((
                to_3d(py, data, nb, d, d)?,
                PyArray1::from_vec(py, indices.into_iter().map(|v| v as i64).collect()).into_any(),
                PyArray1::from_vec(py, indptr.into_iter().map(|v| v as i64).collect()).into_any(),
            ))
        }
        None => None,
    };
    Ok((value, grad, dense, bsr))
}

/// The RFS control problem with truncated stage costs, for the structured (large-swarm) solver.
#[pyclass(module = "rfswarm._core", frozen)]
pub(super) struct StructuredProblemCore {
    inner: StructuredProblem,
    nx: usize,
    nu: usize,
}

impl StructuredProblemCore {
    fn controls(&self, name: &str, u: &PyReadonlyArrayDyn<'_, f64>) -> PyResult<Vec<f64>> {
        let (t, m) = (self.inner.horizon(), self.inner.n_agents() * self.nu);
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

    fn options(
        max_iter: usize,
        tol_cost: f64,
        tol_grad: f64,
        max_cg: usize,
        u_max: Option<f64>,
    ) -> NewtonOptions {
        NewtonOptions {
            max_iter,
            tol_cost,
            tol_grad,
            max_cg,
            u_max,
            ..Default::default()
        }
    }

    fn run_solve<'py>(
        &self,
        py: Python<'py>,
        problem: &StructuredProblem,
        u0: Vec<f64>,
        opt: NewtonOptions,
        progress: Option<Py<PyAny>>,
        label: &str,
    ) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        let (t, n, m) = (
            problem.horizon(),
            problem.n_agents() * self.nx,
            problem.n_agents() * self.nu,
        );
        let label = label.to_string();
        let sol = run(py, || {
            let start = std::time::Instant::now();
            let mut cb = |p: &NewtonProgress| -> rfswarm::Result<()> {
                match &progress {
                    Some(f) => call_progress(
                        f,
                        format!(
                            "{label} iteration {}: cost {:.6e}, |grad| {:.3e}, {} CG, radius {:.2e}{}, {:.1} s",
                            p.iteration,
                            p.cost,
                            p.grad_norm,
                            p.cg_iterations,
                            p.radius,
                            if p.accepted { "" } else { " (step rejected)" },
                            start.elapsed().as_secs_f64()
                        ),
                    ),
                    None => Ok(()),
                }
            };
            rfswarm::ilqr::solve_newton(problem, &u0, &opt, Some(&mut cb))
        })?;
        let d = pyo3::types::PyDict::new(py);
        d.set_item("X", to_2d(py, sol.x, t + 1, n)?)?;
        d.set_item("U", to_2d(py, sol.u, t, m)?)?;
        d.set_item("cost_history", PyArray1::from_vec(py, sol.cost_history))?;
        d.set_item("iterations", sol.iterations)?;
        d.set_item("converged", sol.converged)?;
        d.set_item("cg_iterations", sol.cg_iterations)?;
        d.set_item("grad_norm", sol.grad_norm)?;
        d.set_item("grad_norm0", sol.grad_norm0)?;
        Ok(d)
    }
}

#[pymethods]
impl StructuredProblemCore {
    /// As `RfsControlProblemCore`, with the truncation tolerance `tol` of every stage cost.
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
        tol: f64,
    ) -> PyResult<Self> {
        let init = mixture("initial", &w0, &m0, &c0)?;
        let d = init.dim();
        let (av, _, _) = mat("A", &a, Some(d), Some(d))?;
        let (bv, _, nu) = mat("B", &b, Some(d), None)?;
        let (rv, _, _) = mat("R", &r, Some(nu), Some(nu))?;
        let (qv, _, _) = mat("Q", &q, Some(d), Some(d))?;
        let desired = ilqr::desired_mixtures(&dw, &dm, &dc, d)?;
        let inner = run(py, || {
            StructuredProblem::new(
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
                tol,
            )
        })?;
        Ok(Self { inner, nx: d, nu })
    }

    /// Trust-region Newton–CG from `u0` (T, N·nu; zeros if None); returns a dict with X, U,
    /// cost_history, iterations, converged, cg_iterations, grad_norm, grad_norm0. `progress`
    /// (a callable of one string) receives a line per iteration.
    #[pyo3(signature = (u0 = None, max_iter = 200, tol_cost = 1e-7, tol_grad = 1e-6, max_cg = 200, u_max = None, progress = None))]
    #[allow(clippy::too_many_arguments)]
    fn solve<'py>(
        &self,
        py: Python<'py>,
        u0: Option<PyReadonlyArrayDyn<'py, f64>>,
        max_iter: usize,
        tol_cost: f64,
        tol_grad: f64,
        max_cg: usize,
        u_max: Option<f64>,
        progress: Option<Py<PyAny>>,
    ) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        let u0v = match &u0 {
            Some(u) => self.controls("U0", u)?,
            None => Vec::new(),
        };
        let opt = Self::options(max_iter, tol_cost, tol_grad, max_cg, u_max);
        self.run_solve(py, &self.inner, u0v, opt, progress, "iLQR (sparse)")
    }

    /// Total cost and its gradient w.r.t. the controls `u` (T, N·nu): (J, dJ/dU).
    fn cost<'py>(
        &self,
        py: Python<'py>,
        u: PyReadonlyArrayDyn<'py, f64>,
    ) -> PyResult<(f64, Bound<'py, PyAny>)> {
        let (t, m) = (self.inner.horizon(), self.inner.n_agents() * self.nu);
        let uv = self.controls("U", &u)?;
        let (j, g) = run(py, || {
            Ok((self.inner.cost(&uv)?, self.inner.gradient(&uv)?))
        })?;
        Ok((j, to_2d(py, g, t, m)?))
    }

    /// The Hessian of the total cost at `u` applied to `v` (both (T, N·nu)).
    fn hessian_vector<'py>(
        &self,
        py: Python<'py>,
        u: PyReadonlyArrayDyn<'py, f64>,
        v: PyReadonlyArrayDyn<'py, f64>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (t, m) = (self.inner.horizon(), self.inner.n_agents() * self.nu);
        let uv = self.controls("U", &u)?;
        let vv = self.controls("v", &v)?;
        let hv = run(py, || self.inner.hessian_vector(&uv, &vv))?;
        to_2d(py, hv, t, m)
    }
}

/// The assignment warm start (`rfswarm.control.assignment_warm_start`): every agent's
/// single-component problem against its assigned desired component (−1: none) by iLQR, in
/// parallel; returns the stacked controls (T, N·nu).
#[pyfunction]
#[pyo3(signature = (a, b, r, q, w0, m0, c0, dw, dm, dc, alpha, l2_weight, terminal_weight, propagate, assign, max_iter = 200, u_max = None))]
#[allow(clippy::too_many_arguments)]
pub(super) fn assignment_warm_start<'py>(
    py: Python<'py>,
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
    assign: Vec<i64>,
    max_iter: usize,
    u_max: Option<f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let init = mixture("initial", &w0, &m0, &c0)?;
    let d = init.dim();
    let (av, _, _) = mat("A", &a, Some(d), Some(d))?;
    let (bv, _, nu) = mat("B", &b, Some(d), None)?;
    let (rv, _, _) = mat("R", &r, Some(nu), Some(nu))?;
    let (qv, _, _) = mat("Q", &q, Some(d), Some(d))?;
    let desired = ilqr::desired_mixtures(&dw, &dm, &dc, d)?;
    let asg: Vec<usize> = assign
        .iter()
        .map(|&j| if j < 0 { usize::MAX } else { j as usize })
        .collect();
    let opt = rfswarm::ilqr::IlqrOptions {
        max_iter,
        u_max,
        ..Default::default()
    };
    let (t, na) = (desired.len().saturating_sub(1), init.n_components());
    let u = run(py, || {
        rfswarm::ilqr::assignment_warm_start(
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
            &asg,
            &opt,
        )
    })?;
    to_2d(py, u, t, na * nu)
}
