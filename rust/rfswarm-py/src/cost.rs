//! Bindings of the RFS cost and the Cauchy-Schwarz divergence, and the prepared mixture class.

use super::*;

/// A cost value with its gradient and Hessian when asked for.
type CostTuple<'py> = (f64, Option<Bound<'py, PyAny>>, Option<Bound<'py, PyAny>>);

pub(super) fn cost_out<'py>(
    py: Python<'py>,
    v: rfswarm::CostValue,
    n: usize,
    k: Derivatives,
) -> PyResult<CostTuple<'py>> {
    let g = if k >= Derivatives::Gradient {
        Some(PyArray1::from_vec(py, v.grad).into_any())
    } else {
        None
    };
    let h = if k >= Derivatives::Hessian {
        Some(to_2d(py, v.hess, n, n)?)
    } else {
        None
    };
    Ok((v.value, g, h))
}

/// RFS cost L2^2 + alpha * quadratic between f and g; returns (value, grad|None, hess|None).
#[pyfunction]
#[pyo3(signature = (fw, fm, fc, gw, gm, gc, alpha, derivatives = 2, l2_weight = 1.0, g_self = None))]
pub(super) fn rfs_cost<'py>(
    py: Python<'py>,
    fw: PyReadonlyArrayDyn<'py, f64>,
    fm: PyReadonlyArrayDyn<'py, f64>,
    fc: PyReadonlyArrayDyn<'py, f64>,
    gw: PyReadonlyArrayDyn<'py, f64>,
    gm: PyReadonlyArrayDyn<'py, f64>,
    gc: PyReadonlyArrayDyn<'py, f64>,
    alpha: f64,
    derivatives: i64,
    l2_weight: f64,
    g_self: Option<(f64, f64)>,
) -> PyResult<CostTuple<'py>> {
    let k = core(Derivatives::from_order(derivatives))?;
    let f = mixture("f", &fw, &fm, &fc)?;
    let g = mixture("g", &gw, &gm, &gc)?;
    one_shot_cost(py, &f, &g, alpha, k, l2_weight, g_self)
}

/// One evaluation of the RFS cost between validated mixtures (the body of both `rfs_cost`
/// bindings), without the GIL.
pub(super) fn one_shot_cost<'py>(
    py: Python<'py>,
    f: &GaussianMixture,
    g: &GaussianMixture,
    alpha: f64,
    k: Derivatives,
    l2_weight: f64,
    g_self: Option<(f64, f64)>,
) -> PyResult<CostTuple<'py>> {
    let n = f.n_components() * f.dim();
    let gs = g_self.map(|(value, log)| rfswarm::SelfInner { value, log });
    let v = run(py, || {
        RfsCost::unfactored(f, g, alpha, gs)?
            .with_l2_weight(l2_weight)?
            .eval(f.means(), k)
    })?;
    cost_out(py, v, n, k)
}

/// A validated Gaussian mixture held by the core: `rfswarm.GaussianMixture` builds one the first
/// time a cost needs it, so a mixture used by many evaluations is checked (shapes, finiteness,
/// symmetric positive definite covariances) and copied once, not at every call.
#[pyclass(module = "rfswarm._core", frozen)]
pub(super) struct MixtureCore {
    pub(super) inner: GaussianMixture,
}

#[pymethods]
impl MixtureCore {
    #[new]
    pub(super) fn new(
        weights: PyReadonlyArrayDyn<'_, f64>,
        means: PyReadonlyArrayDyn<'_, f64>,
        covs: PyReadonlyArrayDyn<'_, f64>,
    ) -> PyResult<Self> {
        Ok(Self {
            inner: mixture("", &weights, &means, &covs)?,
        })
    }

    /// Number of components J.
    #[getter]
    pub(super) fn n_components(&self) -> usize {
        self.inner.n_components()
    }

    /// State dimension d.
    #[getter]
    pub(super) fn dim(&self) -> usize {
        self.inner.dim()
    }
}

/// `rfs_cost` on two prepared mixtures (see `MixtureCore`); returns (value, grad|None, hess|None).
#[pyfunction]
#[pyo3(signature = (fmix, gmix, alpha, derivatives = 2, l2_weight = 1.0, g_self = None))]
pub(super) fn rfs_cost_mix<'py>(
    py: Python<'py>,
    fmix: &Bound<'py, MixtureCore>,
    gmix: &Bound<'py, MixtureCore>,
    alpha: f64,
    derivatives: i64,
    l2_weight: f64,
    g_self: Option<(f64, f64)>,
) -> PyResult<CostTuple<'py>> {
    let k = core(Derivatives::from_order(derivatives))?;
    let (f, g) = (&fmix.get().inner, &gmix.get().inner);
    if f.dim() != g.dim() {
        return Err(PyValueError::new_err(format!(
            "gmix: dimension {} does not match the dimension {} of fmix",
            g.dim(),
            f.dim()
        )));
    }
    one_shot_cost(py, f, g, alpha, k, l2_weight, g_self)
}

/// The self inner product <g, g> of a mixture and its logarithm (cached by the Python layer).
#[pyfunction]
pub(super) fn mixture_self_inner(
    py: Python<'_>,
    weights: PyReadonlyArrayDyn<'_, f64>,
    means: PyReadonlyArrayDyn<'_, f64>,
    covs: PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<(f64, f64)> {
    let g = mixture("", &weights, &means, &covs)?;
    let si = run(py, || rfswarm::self_inner(&g))?;
    Ok((si.value, si.log))
}

/// Cauchy–Schwarz divergence between f and g; returns (value, grad|None, hess|None).
#[pyfunction]
#[pyo3(signature = (fw, fm, fc, gw, gm, gc, derivatives = 0))]
pub(super) fn cs_divergence<'py>(
    py: Python<'py>,
    fw: PyReadonlyArrayDyn<'py, f64>,
    fm: PyReadonlyArrayDyn<'py, f64>,
    fc: PyReadonlyArrayDyn<'py, f64>,
    gw: PyReadonlyArrayDyn<'py, f64>,
    gm: PyReadonlyArrayDyn<'py, f64>,
    gc: PyReadonlyArrayDyn<'py, f64>,
    derivatives: i64,
) -> PyResult<CostTuple<'py>> {
    let k = core(Derivatives::from_order(derivatives))?;
    let f = mixture("f", &fw, &fm, &fc)?;
    let g = mixture("g", &gw, &gm, &gc)?;
    let n = f.n_components() * f.dim();
    let v = run(py, || {
        let c = RfsCost::new(&f, &g, 0.0)?;
        c.cs_divergence(f.means(), k)
    })?;
    cost_out(py, v, n, k)
}
