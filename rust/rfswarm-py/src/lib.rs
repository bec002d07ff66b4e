//! Python bindings of the rfswarm core: convert, validate shapes, release the GIL, map errors.
//! No mathematics lives here.

use numpy::{IntoPyArray, PyArray1, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use faer::Mat;
use rfswarm::sparse_lqr::{LqrProblem, Penalty, SparseLqrOptions, Time};
use rfswarm::{Derivatives, Error, GaussianMixture, RfsCost};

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
struct CoreError(Error);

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

fn core<T>(r: rfswarm::Result<T>) -> PyResult<T> {
    r.map_err(|e| CoreError(e).into())
}

fn shape_str(s: &[usize]) -> String {
    let parts: Vec<String> = s.iter().map(|v| v.to_string()).collect();
    if parts.len() == 1 {
        format!("({},)", parts[0])
    } else {
        format!("({})", parts.join(", "))
    }
}

/// Copy a float64 array of the given number of dimensions into a Vec, returning its shape.
fn take(
    name: &str,
    a: &PyReadonlyArrayDyn<'_, f64>,
    ndim: usize,
) -> PyResult<(Vec<f64>, Vec<usize>)> {
    let shape = a.shape().to_vec();
    if shape.len() != ndim {
        return Err(PyValueError::new_err(format!(
            "{name}: expected a {ndim}-D array, got shape {}",
            shape_str(&shape)
        )));
    }
    let v = match a.as_slice() {
        Ok(s) => s.to_vec(),
        Err(_) => a.as_array().iter().copied().collect(),
    };
    Ok((v, shape))
}

fn mixture(
    name: &str,
    w: &PyReadonlyArrayDyn<'_, f64>,
    m: &PyReadonlyArrayDyn<'_, f64>,
    c: &PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<GaussianMixture> {
    let pre = |a: &str| {
        if name.is_empty() {
            a.to_string()
        } else {
            format!("{name}.{a}")
        }
    };
    let (wv, ws) = take(&pre("weights"), w, 1)?;
    let (mv, ms) = take(&pre("means"), m, 2)?;
    let (cv, cs) = take(&pre("covs"), c, 3)?;
    let (j, d) = (ws[0], ms[1]);
    if ms[0] != j {
        return Err(PyValueError::new_err(format!(
            "{}: expected shape ({j}, d) to match {} of shape ({j},), got {}",
            pre("means"),
            pre("weights"),
            shape_str(&ms)
        )));
    }
    if cs != [j, d, d] {
        return Err(PyValueError::new_err(format!(
            "{}: expected shape ({j}, {d}, {d}), got {}",
            pre("covs"),
            shape_str(&cs)
        )));
    }
    core(GaussianMixture::new_named(name, d, wv, mv, cv))
}

fn mat(
    name: &str,
    a: &PyReadonlyArrayDyn<'_, f64>,
    rows: Option<usize>,
    cols: Option<usize>,
) -> PyResult<(Vec<f64>, usize, usize)> {
    let (v, s) = take(name, a, 2)?;
    if rows.is_some_and(|r| r != s[0]) || cols.is_some_and(|c| c != s[1]) {
        let r = rows.map_or("r".to_string(), |v| v.to_string());
        let c = cols.map_or("c".to_string(), |v| v.to_string());
        return Err(PyValueError::new_err(format!(
            "{name}: expected shape ({r}, {c}), got {}",
            shape_str(&s)
        )));
    }
    Ok((v, s[0], s[1]))
}

fn to_2d<'py>(py: Python<'py>, v: Vec<f64>, r: usize, c: usize) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, v).reshape([r, c])?.into_any())
}

fn to_3d<'py>(
    py: Python<'py>,
    v: Vec<f64>,
    a: usize,
    b: usize,
    c: usize,
) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, v).reshape([a, b, c])?.into_any())
}

/// Mean motion n = sqrt(mu / a^3) of a circular orbit of radius a (m).
#[pyfunction]
#[pyo3(signature = (a, mu = rfswarm::MU_EARTH))]
fn mean_motion(a: f64, mu: f64) -> PyResult<f64> {
    core(rfswarm::mean_motion(a, mu))
}

fn cw_pair<'py>(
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
fn cw_continuous<'py>(py: Python<'py>, n: f64) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let (a, b) = core(rfswarm::cw_continuous(n))?;
    cw_pair(py, a, b)
}

/// Exact zero-order-hold discretization (A, B) of the CW equations.
#[pyfunction]
fn cw_discrete<'py>(
    py: Python<'py>,
    n: f64,
    dt: f64,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let (a, b) = core(rfswarm::cw_discrete(n, dt))?;
    cw_pair(py, a, b)
}

/// Validate a mixture (weights (J,), means (J, d), covs (J, d, d)); raises ValueError.
#[pyfunction]
fn mixture_validate(
    weights: PyReadonlyArrayDyn<'_, f64>,
    means: PyReadonlyArrayDyn<'_, f64>,
    covs: PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<()> {
    mixture("", &weights, &means, &covs).map(|_| ())
}

/// Propagate a mixture: m' = A m + B u, P' = A P A^T + Q. Returns (means, covs).
#[pyfunction]
#[pyo3(signature = (weights, means, covs, a, b = None, u = None, q = None))]
fn mixture_propagate<'py>(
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
fn mixture_evaluate<'py>(
    py: Python<'py>,
    weights: PyReadonlyArrayDyn<'py, f64>,
    means: PyReadonlyArrayDyn<'py, f64>,
    covs: PyReadonlyArrayDyn<'py, f64>,
    points: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let mix = mixture("", &weights, &means, &covs)?;
    let (pv, _, _) = mat("points", &points, None, Some(mix.dim()))?;
    let out = py.detach(|| mix.evaluate(&pv));
    Ok(core(out)?.into_pyarray(py))
}

type CostTuple<'py> = (f64, Option<Bound<'py, PyAny>>, Option<Bound<'py, PyAny>>);

fn cost_out<'py>(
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
fn rfs_cost<'py>(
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
fn one_shot_cost<'py>(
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
    let v = py.detach(|| {
        RfsCost::unfactored(f, g, alpha, gs)?
            .with_l2_weight(l2_weight)?
            .eval(f.means(), k)
    });
    cost_out(py, core(v)?, n, k)
}

/// A validated Gaussian mixture held by the core: `rfswarm.GaussianMixture` builds one the first
/// time a cost needs it, so a mixture used by many evaluations is checked (shapes, finiteness,
/// symmetric positive definite covariances) and copied once, not at every call.
#[pyclass(module = "rfswarm._core", frozen)]
struct MixtureCore {
    inner: GaussianMixture,
}

#[pymethods]
impl MixtureCore {
    #[new]
    fn new(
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
    fn n_components(&self) -> usize {
        self.inner.n_components()
    }

    /// State dimension d.
    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim()
    }
}

/// `rfs_cost` on two prepared mixtures (see `MixtureCore`); returns (value, grad|None, hess|None).
#[pyfunction]
#[pyo3(signature = (fmix, gmix, alpha, derivatives = 2, l2_weight = 1.0, g_self = None))]
fn rfs_cost_mix<'py>(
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
fn mixture_self_inner(
    py: Python<'_>,
    weights: PyReadonlyArrayDyn<'_, f64>,
    means: PyReadonlyArrayDyn<'_, f64>,
    covs: PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<(f64, f64)> {
    let g = mixture("", &weights, &means, &covs)?;
    let si = core(py.detach(|| rfswarm::self_inner(&g)))?;
    Ok((si.value, si.log))
}

/// Cauchy–Schwarz divergence between f and g; returns (value, grad|None, hess|None).
#[pyfunction]
#[pyo3(signature = (fw, fm, fc, gw, gm, gc, derivatives = 0))]
fn cs_divergence<'py>(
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
    let v = py.detach(|| -> rfswarm::Result<_> {
        let c = RfsCost::new(&f, &g, 0.0)?;
        c.cs_divergence(f.means(), k)
    });
    cost_out(py, core(v)?, n, k)
}

// ---------------------------------------------------------------- dense matrices (faer)

fn mat_in(name: &str, a: &PyReadonlyArrayDyn<'_, f64>) -> PyResult<Mat<f64>> {
    let (v, s) = take(name, a, 2)?;
    let (r, c) = (s[0], s[1]);
    Ok(Mat::from_fn(r, c, |i, j| v[i * c + j]))
}

fn mat_out<'py>(py: Python<'py>, m: &Mat<f64>) -> PyResult<Bound<'py, PyAny>> {
    let (r, c) = (m.nrows(), m.ncols());
    let mut v = Vec::with_capacity(r * c);
    for i in 0..r {
        for j in 0..c {
            v.push(m[(i, j)]);
        }
    }
    to_2d(py, v, r, c)
}

/// Solve a x + x a^T = q.
#[pyfunction]
fn solve_continuous_lyapunov<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let (a, q) = (mat_in("a", &a)?, mat_in("q", &q)?);
    let x = py.detach(|| rfswarm::lyapunov::solve_continuous_lyapunov(a.as_ref(), q.as_ref()));
    mat_out(py, &core(x)?)
}

/// Solve a x a^T - x + q = 0.
#[pyfunction]
fn solve_discrete_lyapunov<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let (a, q) = (mat_in("a", &a)?, mat_in("q", &q)?);
    let x = py.detach(|| rfswarm::lyapunov::solve_discrete_lyapunov(a.as_ref(), q.as_ref()));
    mat_out(py, &core(x)?)
}

/// Solve a x + x b = q.
#[pyfunction]
fn solve_sylvester<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let (a, b, q) = (mat_in("a", &a)?, mat_in("b", &b)?, mat_in("q", &q)?);
    let x = py.detach(|| rfswarm::lyapunov::solve_sylvester(a.as_ref(), b.as_ref(), q.as_ref()));
    mat_out(py, &core(x)?)
}

type Pair<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>);

/// Discrete-time LQR (K, P), u = -K x.
#[pyfunction]
fn dlqr<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
    r: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Pair<'py>> {
    let (a, b, q, r) = (
        mat_in("A", &a)?,
        mat_in("B", &b)?,
        mat_in("Q", &q)?,
        mat_in("R", &r)?,
    );
    let out = py.detach(|| rfswarm::lyapunov::dlqr(a.as_ref(), b.as_ref(), q.as_ref(), r.as_ref()));
    let (k, p) = core(out)?;
    Ok((mat_out(py, &k)?, mat_out(py, &p)?))
}

/// Continuous-time LQR (K, P), u = -K x.
#[pyfunction]
fn lqr<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
    r: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Pair<'py>> {
    let (a, b, q, r) = (
        mat_in("A", &a)?,
        mat_in("B", &b)?,
        mat_in("Q", &q)?,
        mat_in("R", &r)?,
    );
    let out = py.detach(|| rfswarm::lyapunov::lqr(a.as_ref(), b.as_ref(), q.as_ref(), r.as_ref()));
    let (k, p) = core(out)?;
    Ok((mat_out(py, &k)?, mat_out(py, &p)?))
}

fn parse_time(t: &str) -> PyResult<Time> {
    match t {
        "discrete" => Ok(Time::Discrete),
        "continuous" => Ok(Time::Continuous),
        _ => Err(PyValueError::new_err(format!(
            "time: must be \"discrete\" or \"continuous\", got {t:?}"
        ))),
    }
}

fn problem(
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
fn lqr_cost<'py>(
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
    let out = py.detach(|| prob.cost_grad(f.as_ref()));
    let (j, g, _, _) = core(out.map_err(|e| match e {
        Error::NotStabilizing { margin, .. } => Error::NotStabilizing {
            arg: "F".into(),
            margin,
        },
        e => e,
    }))?;
    Ok((j, mat_out(py, &g)?))
}

/// Sparse LQR gamma path by ADMM; returns (F_c, J_c, list of dicts).
#[pyfunction]
#[pyo3(signature = (a, b, q, r, gammas, b2 = None, time = "discrete", penalty = "weighted_l1", rho = 100.0, eps = 1e-4, max_iter = 100, f0 = None, polish = true, block = None, reweight_eps = 1e-3))]
fn sparse_lqr<'py>(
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
) -> PyResult<(Bound<'py, PyAny>, f64, Vec<Bound<'py, pyo3::types::PyDict>>)> {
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
        ..SparseLqrOptions::default()
    };
    let out = py.detach(|| {
        rfswarm::sparse_lqr::sparse_lqr(&prob, &gv, f0.as_ref().map(|m| m.as_ref()), &opt)
    });
    let path = core(out)?;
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
        d.set_item("stability_margin", g.stability_margin)?;
        d.set_item("polish_gradient", g.polish_gradient)?;
        d.set_item("polish_iterations", g.polish_iterations)?;
        d.set_item("polish_converged", g.polish_converged)?;
        gains.push(d);
    }
    Ok((mat_out(py, &path.f_c)?, path.j_c, gains))
}

fn prob_time(t: &str) -> PyResult<Time> {
    parse_time(t)
}

// ---------------------------------------------------------------- iLQR

fn ilqr_problem(
    a: &PyReadonlyArrayDyn<'_, f64>,
    b: &PyReadonlyArrayDyn<'_, f64>,
    r: &PyReadonlyArrayDyn<'_, f64>,
    q: &PyReadonlyArrayDyn<'_, f64>,
    w0: &PyReadonlyArrayDyn<'_, f64>,
    m0: &PyReadonlyArrayDyn<'_, f64>,
    c0: &PyReadonlyArrayDyn<'_, f64>,
    dw: &PyReadonlyArrayDyn<'_, f64>,
    dm: &PyReadonlyArrayDyn<'_, f64>,
    dc: &PyReadonlyArrayDyn<'_, f64>,
    alpha: f64,
    l2_weight: f64,
    terminal_weight: f64,
    propagate: bool,
) -> PyResult<rfswarm::ilqr::RfsControlProblem> {
    let init = mixture("initial", w0, m0, c0)?;
    let d = init.dim();
    let (av, _, _) = mat("A", a, Some(d), Some(d))?;
    let (bv, _, nu) = mat("B", b, Some(d), None)?;
    let (rv, _, _) = mat("R", r, Some(nu), Some(nu))?;
    let (qv, _, _) = mat("Q", q, Some(d), Some(d))?;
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
        let g = core(GaussianMixture::new_named(
            "desired",
            d,
            wv[k * jg..(k + 1) * jg].to_vec(),
            mv[k * jg * d..(k + 1) * jg * d].to_vec(),
            cv[k * jg * d * d..(k + 1) * jg * d * d].to_vec(),
        ))?;
        desired.push(g);
    }
    core(rfswarm::ilqr::RfsControlProblem::new(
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
    ))
}

/// iLQR for the RFS control problem; returns a dict with X, U, K, k, cost_history, iterations, converged, mu.
#[pyfunction]
#[pyo3(signature = (a, b, r, q, w0, m0, c0, dw, dm, dc, alpha, l2_weight, terminal_weight, propagate, u0 = None, max_iter = 100, tol_cost = 1e-7, tol_grad = 1e-6, mu0 = 0.0, u_max = None))]
fn rfs_ilqr<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: PyReadonlyArrayDyn<'py, f64>,
    r: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
    w0: PyReadonlyArrayDyn<'py, f64>,
    m0: PyReadonlyArrayDyn<'py, f64>,
    c0: PyReadonlyArrayDyn<'py, f64>,
    dw: PyReadonlyArrayDyn<'py, f64>,
    dm: PyReadonlyArrayDyn<'py, f64>,
    dc: PyReadonlyArrayDyn<'py, f64>,
    alpha: f64,
    l2_weight: f64,
    terminal_weight: f64,
    propagate: bool,
    u0: Option<PyReadonlyArrayDyn<'py, f64>>,
    max_iter: usize,
    tol_cost: f64,
    tol_grad: f64,
    mu0: f64,
    u_max: Option<f64>,
) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
    let prob = ilqr_problem(
        &a,
        &b,
        &r,
        &q,
        &w0,
        &m0,
        &c0,
        &dw,
        &dm,
        &dc,
        alpha,
        l2_weight,
        terminal_weight,
        propagate,
    )?;
    let (t, n, m) = (
        prob.horizon(),
        prob.n_agents() * prob.nx(),
        prob.n_agents() * prob.nu(),
    );
    let u0v = match &u0 {
        Some(u) => {
            let (v, s) = take("u0", u, 2)?;
            if s != [t, m] {
                return Err(PyValueError::new_err(format!(
                    "u0: expected shape ({t}, {m}), got {}",
                    shape_str(&s)
                )));
            }
            core(rfswarm::error::check_finite_pub("u0", &v))?;
            v
        }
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
    let sol = core(py.detach(|| rfswarm::ilqr::solve(&prob, &u0v, &opt)))?;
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

/// Total cost of a control sequence and its gradient w.r.t. the controls (adjoint method).
#[pyfunction]
fn rfs_control_cost<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: PyReadonlyArrayDyn<'py, f64>,
    r: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
    w0: PyReadonlyArrayDyn<'py, f64>,
    m0: PyReadonlyArrayDyn<'py, f64>,
    c0: PyReadonlyArrayDyn<'py, f64>,
    dw: PyReadonlyArrayDyn<'py, f64>,
    dm: PyReadonlyArrayDyn<'py, f64>,
    dc: PyReadonlyArrayDyn<'py, f64>,
    alpha: f64,
    l2_weight: f64,
    terminal_weight: f64,
    propagate: bool,
    u: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<(f64, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let prob = ilqr_problem(
        &a,
        &b,
        &r,
        &q,
        &w0,
        &m0,
        &c0,
        &dw,
        &dm,
        &dc,
        alpha,
        l2_weight,
        terminal_weight,
        propagate,
    )?;
    let (t, n, m) = (
        prob.horizon(),
        prob.n_agents() * prob.nx(),
        prob.n_agents() * prob.nu(),
    );
    let (uv, s) = take("U", &u, 2)?;
    if s != [t, m] {
        return Err(PyValueError::new_err(format!(
            "U: expected shape ({t}, {m}), got {}",
            shape_str(&s)
        )));
    }
    let (x, j) = core(prob.rollout(&uv))?;
    let g = core(prob.control_gradient(&uv))?;
    Ok((j, to_2d(py, x, t + 1, n)?, to_2d(py, g, t, m)?))
}

// ---------------------------------------------------------------------------------------------
// GM-PHD filter and OSPA

fn mixture_out<'py>(
    py: Python<'py>,
    mix: &GaussianMixture,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let (j, d) = (mix.n_components(), mix.dim());
    Ok((
        PyArray1::from_vec(py, mix.weights().to_vec()).into_any(),
        to_2d(py, mix.means().to_vec(), j, d)?,
        to_3d(py, mix.covs().to_vec(), j, d, d)?,
    ))
}

type MixOut<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>);
/// A mixture and a dropped weight.
type MixDropped<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>, f64);
/// A spawn term as passed from Python: (weight, F, d, Q).
type SpawnIn<'a> = (
    f64,
    PyReadonlyArrayDyn<'a, f64>,
    PyReadonlyArrayDyn<'a, f64>,
    PyReadonlyArrayDyn<'a, f64>,
);

/// A validated linear-Gaussian GM-PHD model (built by `rfswarm.PhdModel`).
#[pyclass(module = "rfswarm._core", frozen)]
struct PhdModelCore {
    inner: rfswarm::PhdModel,
}

#[pymethods]
impl PhdModelCore {
    #[new]
    #[pyo3(signature = (f, q, h, r, p_survival, p_detection, birth_weights, birth_means, birth_covs, spawn))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        f: PyReadonlyArrayDyn<'_, f64>,
        q: PyReadonlyArrayDyn<'_, f64>,
        h: PyReadonlyArrayDyn<'_, f64>,
        r: PyReadonlyArrayDyn<'_, f64>,
        p_survival: f64,
        p_detection: f64,
        birth_weights: PyReadonlyArrayDyn<'_, f64>,
        birth_means: PyReadonlyArrayDyn<'_, f64>,
        birth_covs: PyReadonlyArrayDyn<'_, f64>,
        spawn: Vec<SpawnIn<'_>>,
    ) -> PyResult<Self> {
        let (fv, dx, _) = mat("F", &f, None, None)?;
        if f.shape()[1] != dx {
            return Err(PyValueError::new_err(format!(
                "F: expected a square matrix, got shape {}",
                shape_str(f.shape())
            )));
        }
        let (qv, _, _) = mat("Q", &q, Some(dx), Some(dx))?;
        let (hv, dz, _) = mat("H", &h, None, Some(dx))?;
        let (rv, _, _) = mat("R", &r, Some(dz), Some(dz))?;
        let birth = mixture("birth", &birth_weights, &birth_means, &birth_covs)?;
        let mut terms = Vec::with_capacity(spawn.len());
        for (k, (w, sf, sd, sq)) in spawn.iter().enumerate() {
            let (fv, _, _) = mat(&format!("spawn[{k}].F"), sf, Some(dx), Some(dx))?;
            let (dv, ds) = take(&format!("spawn[{k}].d"), sd, 1)?;
            if ds[0] != dx {
                return Err(PyValueError::new_err(format!(
                    "spawn[{k}].d: expected shape ({dx},), got {}",
                    shape_str(&ds)
                )));
            }
            let (qv, _, _) = mat(&format!("spawn[{k}].Q"), sq, Some(dx), Some(dx))?;
            terms.push(rfswarm::SpawnTerm {
                weight: *w,
                f: fv,
                d: dv,
                q: qv,
            });
        }
        let inner = core(rfswarm::PhdModel::new(
            dx,
            dz,
            fv,
            qv,
            hv,
            rv,
            p_survival,
            p_detection,
            birth,
            terms,
        ))?;
        Ok(Self { inner })
    }

    #[getter]
    fn dim_x(&self) -> usize {
        self.inner.dim_x()
    }

    #[getter]
    fn dim_z(&self) -> usize {
        self.inner.dim_z()
    }
}

fn measurements(z: &PyReadonlyArrayDyn<'_, f64>, dz: usize) -> PyResult<Vec<f64>> {
    let sh = z.shape().to_vec();
    if sh.len() != 2 || sh[1] != dz {
        return Err(PyValueError::new_err(format!(
            "Z: expected shape (M, {dz}), got {}",
            shape_str(&sh)
        )));
    }
    let (v, _) = take("Z", z, 2)?;
    Ok(v)
}

fn clutter_of<'a>(kappa: f64, per: &'a Option<Vec<f64>>) -> rfswarm::Clutter<'a> {
    match per {
        Some(v) => rfswarm::Clutter::PerMeasurement(v),
        None => rfswarm::Clutter::Constant(kappa),
    }
}

fn vec1(name: &str, a: &Option<PyReadonlyArrayDyn<'_, f64>>) -> PyResult<Option<Vec<f64>>> {
    match a {
        Some(a) => Ok(Some(take(name, a, 1)?.0)),
        None => Ok(None),
    }
}

/// GM-PHD prediction of the mixture (weights, means, covs) under `model`; `offsets` (J, dx) is a
/// known input added to the survivors' means.
#[pyfunction]
#[pyo3(signature = (model, weights, means, covs, offsets = None))]
fn phd_predict<'py>(
    py: Python<'py>,
    model: &PhdModelCore,
    weights: PyReadonlyArrayDyn<'py, f64>,
    means: PyReadonlyArrayDyn<'py, f64>,
    covs: PyReadonlyArrayDyn<'py, f64>,
    offsets: Option<PyReadonlyArrayDyn<'py, f64>>,
) -> PyResult<MixOut<'py>> {
    let mix = mixture("intensity", &weights, &means, &covs)?;
    let off = match &offsets {
        Some(o) => {
            let (v, sh) = take("offsets", o, 2)?;
            if sh != [mix.n_components(), mix.dim()] {
                return Err(PyValueError::new_err(format!(
                    "offsets: expected shape ({}, {}), got {}",
                    mix.n_components(),
                    mix.dim(),
                    shape_str(&sh)
                )));
            }
            Some(v)
        }
        None => None,
    };
    let out =
        core(py.detach(|| rfswarm::phd::predict_with_input(&mix, &model.inner, off.as_deref())))?;
    mixture_out(py, &out)
}

/// GM-PHD update; returns (weights, means, covs, pruned_weight).
#[pyfunction]
#[pyo3(signature = (model, weights, means, covs, z, kappa, clutter = None, gate_probability = None, prune_threshold = None))]
#[allow(clippy::too_many_arguments)]
fn phd_update<'py>(
    py: Python<'py>,
    model: &PhdModelCore,
    weights: PyReadonlyArrayDyn<'py, f64>,
    means: PyReadonlyArrayDyn<'py, f64>,
    covs: PyReadonlyArrayDyn<'py, f64>,
    z: PyReadonlyArrayDyn<'py, f64>,
    kappa: f64,
    clutter: Option<PyReadonlyArrayDyn<'py, f64>>,
    gate_probability: Option<f64>,
    prune_threshold: Option<f64>,
) -> PyResult<MixDropped<'py>> {
    let mix = mixture("intensity", &weights, &means, &covs)?;
    let zv = measurements(&z, model.inner.dim_z())?;
    let per = vec1("clutter", &clutter)?;
    let opts = rfswarm::UpdateOptions {
        gate_probability,
        prune_threshold,
    };
    let up =
        core(py.detach(|| {
            rfswarm::phd::update(&mix, &model.inner, &zv, clutter_of(kappa, &per), opts)
        }))?;
    let (w, m, c) = mixture_out(py, &up.intensity)?;
    Ok((w, m, c, up.pruned_weight))
}

/// Prune (w > threshold kept); returns (weights, means, covs, dropped weight).
#[pyfunction]
fn phd_prune<'py>(
    py: Python<'py>,
    weights: PyReadonlyArrayDyn<'py, f64>,
    means: PyReadonlyArrayDyn<'py, f64>,
    covs: PyReadonlyArrayDyn<'py, f64>,
    threshold: f64,
) -> PyResult<MixDropped<'py>> {
    let mix = mixture("mixture", &weights, &means, &covs)?;
    let (out, dropped) = core(rfswarm::phd::prune(&mix, threshold))?;
    let (w, m, c) = mixture_out(py, &out)?;
    Ok((w, m, c, dropped))
}

/// Greedy merge (Vo & Ma) with threshold U.
#[pyfunction]
fn phd_merge<'py>(
    py: Python<'py>,
    weights: PyReadonlyArrayDyn<'py, f64>,
    means: PyReadonlyArrayDyn<'py, f64>,
    covs: PyReadonlyArrayDyn<'py, f64>,
    threshold: f64,
) -> PyResult<MixOut<'py>> {
    let mix = mixture("mixture", &weights, &means, &covs)?;
    let out = core(py.detach(|| rfswarm::phd::merge(&mix, threshold)))?;
    mixture_out(py, &out)
}

/// Cap at max_components; returns (weights, means, covs, dropped weight).
#[pyfunction]
fn phd_cap<'py>(
    py: Python<'py>,
    weights: PyReadonlyArrayDyn<'py, f64>,
    means: PyReadonlyArrayDyn<'py, f64>,
    covs: PyReadonlyArrayDyn<'py, f64>,
    max_components: usize,
) -> PyResult<MixDropped<'py>> {
    let mix = mixture("mixture", &weights, &means, &covs)?;
    let (out, dropped) = rfswarm::phd::cap(&mix, max_components);
    let (w, m, c) = mixture_out(py, &out)?;
    Ok((w, m, c, dropped))
}

/// State extraction: (n, d) array.
#[pyfunction]
fn phd_extract<'py>(
    py: Python<'py>,
    weights: PyReadonlyArrayDyn<'py, f64>,
    means: PyReadonlyArrayDyn<'py, f64>,
    covs: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let mix = mixture("mixture", &weights, &means, &covs)?;
    let d = mix.dim();
    let x = rfswarm::phd::extract(&mix);
    let n = x.len() / d;
    to_2d(py, x, n, d)
}

/// The GM-PHD filter state (built by `rfswarm.GmPhdFilter`).
#[pyclass(module = "rfswarm._core")]
struct GmPhdFilterCore {
    inner: rfswarm::GmPhdFilter,
}

#[pymethods]
impl GmPhdFilterCore {
    #[new]
    #[pyo3(signature = (model, prune_threshold, merge_threshold, max_components, gate_probability = None, initial = None))]
    fn new(
        model: &PhdModelCore,
        prune_threshold: f64,
        merge_threshold: f64,
        max_components: usize,
        gate_probability: Option<f64>,
        initial: Option<(
            PyReadonlyArrayDyn<'_, f64>,
            PyReadonlyArrayDyn<'_, f64>,
            PyReadonlyArrayDyn<'_, f64>,
        )>,
    ) -> PyResult<Self> {
        let init = match &initial {
            Some((w, m, c)) => Some(mixture("initial", w, m, c)?),
            None => None,
        };
        let inner = core(rfswarm::GmPhdFilter::new(
            model.inner.clone(),
            prune_threshold,
            merge_threshold,
            max_components,
            gate_probability,
            init,
        ))?;
        Ok(Self { inner })
    }

    #[pyo3(signature = (offsets = None))]
    fn predict(
        &mut self,
        py: Python<'_>,
        offsets: Option<PyReadonlyArrayDyn<'_, f64>>,
    ) -> PyResult<()> {
        let f = &mut self.inner;
        match offsets {
            None => core(py.detach(|| f.predict())),
            Some(o) => {
                let (j, d) = (f.intensity().n_components(), f.intensity().dim());
                let (v, sh) = take("offsets", &o, 2)?;
                if sh != [j, d] {
                    return Err(PyValueError::new_err(format!(
                        "offsets: expected shape ({j}, {d}) (one row per component), got {}",
                        shape_str(&sh)
                    )));
                }
                core(py.detach(|| f.predict_with_input(&v)))
            }
        }
    }

    fn means<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let m = self.inner.intensity();
        to_2d(py, m.means().to_vec(), m.n_components(), m.dim())
    }

    #[pyo3(signature = (z, kappa, clutter = None, reduce = true))]
    fn update(
        &mut self,
        py: Python<'_>,
        z: PyReadonlyArrayDyn<'_, f64>,
        kappa: f64,
        clutter: Option<PyReadonlyArrayDyn<'_, f64>>,
        reduce: bool,
    ) -> PyResult<()> {
        let zv = measurements(&z, self.inner.model().dim_z())?;
        let per = vec1("clutter", &clutter)?;
        let f = &mut self.inner;
        core(py.detach(|| f.update(&zv, clutter_of(kappa, &per), reduce)))
    }

    #[pyo3(signature = (z, kappa, clutter = None))]
    fn step(
        &mut self,
        py: Python<'_>,
        z: PyReadonlyArrayDyn<'_, f64>,
        kappa: f64,
        clutter: Option<PyReadonlyArrayDyn<'_, f64>>,
    ) -> PyResult<()> {
        let zv = measurements(&z, self.inner.model().dim_z())?;
        let per = vec1("clutter", &clutter)?;
        let f = &mut self.inner;
        core(py.detach(|| f.step(&zv, clutter_of(kappa, &per))))
    }

    fn reduce(&mut self, py: Python<'_>) -> PyResult<()> {
        let f = &mut self.inner;
        core(py.detach(|| f.reduce()))
    }

    fn intensity<'py>(&self, py: Python<'py>) -> PyResult<MixOut<'py>> {
        mixture_out(py, self.inner.intensity())
    }

    fn set_intensity(
        &mut self,
        weights: PyReadonlyArrayDyn<'_, f64>,
        means: PyReadonlyArrayDyn<'_, f64>,
        covs: PyReadonlyArrayDyn<'_, f64>,
    ) -> PyResult<()> {
        let mix = mixture("intensity", &weights, &means, &covs)?;
        core(self.inner.set_intensity(mix))
    }

    #[getter]
    fn cardinality(&self) -> f64 {
        self.inner.cardinality()
    }

    #[getter]
    fn pruned_weight(&self) -> f64 {
        self.inner.pruned_weight()
    }

    #[getter]
    fn n_components(&self) -> usize {
        self.inner.intensity().n_components()
    }

    fn extract<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let d = self.inner.model().dim_x();
        let x = self.inner.extract();
        let n = x.len() / d;
        to_2d(py, x, n, d)
    }
}

/// Uniform clutter intensity rate / volume of the box [low, high].
#[pyfunction]
fn uniform_clutter(
    rate: f64,
    low: PyReadonlyArrayDyn<'_, f64>,
    high: PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<f64> {
    let (lo, _) = take("low", &low, 1)?;
    let (hi, _) = take("high", &high, 1)?;
    core(rfswarm::phd::uniform_clutter(rate, &lo, &hi))
}

/// Threads the core's parallel kernels may use (rayon's pool size; results do not depend on it).
#[pyfunction]
fn threads() -> usize {
    rfswarm::threads()
}

/// χ² quantile (gate threshold) for `dof` degrees of freedom.
#[pyfunction]
fn chi2_quantile(p: f64, dof: usize) -> PyResult<f64> {
    core(rfswarm::stats::chi2_quantile(p, dof))
}

/// OSPA: returns (ospa, localization, cardinality).
#[pyfunction]
fn ospa(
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
    let r = core(py.detach(|| rfswarm::ospa(&xv, &yv, d.max(1), c, p)))?;
    Ok((r.ospa, r.localization, r.cardinality))
}

/// Minimum-cost assignment of a (rows <= cols) cost matrix: column of each row.
#[pyfunction]
fn linear_sum_assignment(
    py: Python<'_>,
    cost: PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<Vec<usize>> {
    let (v, s) = take("cost", &cost, 2)?;
    core(py.detach(|| rfswarm::linear_sum_assignment(&v, s[0], s[1])))
}

// ---------------------------------------------------------------------------------------------
// On-board (flight-software) path

fn fault(f: rfswarm::onboard::Fault) -> PyErr {
    PyValueError::new_err(format!("{f} (fault code {})", f.code()))
}

fn package_bytes(b: &[u8]) -> PyResult<rfswarm::onboard::AgentPackage> {
    rfswarm::onboard::read_package(b)
        .map_err(|f| PyValueError::new_err(format!("package: {f} (fault code {})", f.code())))
}

/// Parse and validate an agent package; returns a dict of its fields.
#[pyfunction]
fn read_agent_package<'py>(
    py: Python<'py>,
    data: &[u8],
) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
    use pyo3::types::PyDict;
    let p = package_bytes(data)?;
    let d = PyDict::new(py);
    let t = p.horizon();
    let n_in = p.neighbours.len();
    d.set_item("slot", p.slot)?;
    d.set_item("n_slots", p.n_slots)?;
    d.set_item("dt", p.dt)?;
    d.set_item("u_max", p.u_max)?;
    d.set_item("neighbours", p.neighbours.clone())?;
    d.set_item("gains", to_3d(py, p.gains.clone(), n_in, 3, 6)?)?;
    d.set_item("u_nominal", to_2d(py, p.u_nominal.clone(), t, 3)?)?;
    d.set_item("x_nominal", to_3d(py, p.x_nominal.clone(), t, n_in, 6)?)?;
    d.set_item(
        "formation",
        to_3d(py, p.formation.clone(), t + 1, p.n_slots, 3)?,
    )?;
    let o = &p.observer;
    let obs = PyDict::new(py);
    obs.set_item("F", to_2d(py, o.f.clone(), o.dim_x, o.dim_x)?)?;
    obs.set_item("Q", to_2d(py, o.q.clone(), o.dim_x, o.dim_x)?)?;
    obs.set_item("H", to_2d(py, o.h.clone(), o.dim_z, o.dim_x)?)?;
    obs.set_item("R", to_2d(py, o.r.clone(), o.dim_z, o.dim_z)?)?;
    obs.set_item("p_survival", o.p_survival)?;
    obs.set_item("p_detection", o.p_detection)?;
    obs.set_item("clutter_intensity", o.clutter_intensity)?;
    let nb = o.birth_weights.len();
    obs.set_item(
        "birth_weights",
        PyArray1::from_vec(py, o.birth_weights.clone()),
    )?;
    obs.set_item(
        "birth_means",
        to_2d(py, o.birth_means.clone(), nb, o.dim_x)?,
    )?;
    obs.set_item(
        "birth_covs",
        to_3d(py, o.birth_covs.clone(), nb, o.dim_x, o.dim_x)?,
    )?;
    obs.set_item("prune_threshold", o.prune_threshold)?;
    obs.set_item("merge_threshold", o.merge_threshold)?;
    obs.set_item("max_components", o.max_components)?;
    obs.set_item("max_measurements", o.max_measurements)?;
    obs.set_item("gate_probability", o.gate_probability)?;
    d.set_item("observer", obs)?;
    Ok(d)
}

/// The on-board controller of one agent, loaded from a package.
#[pyclass(module = "rfswarm._core", frozen)]
struct AgentControllerCore {
    inner: rfswarm::onboard::AgentController,
}

#[pymethods]
impl AgentControllerCore {
    #[new]
    fn new(data: &[u8]) -> PyResult<Self> {
        let p = package_bytes(data)?;
        Ok(Self {
            inner: rfswarm::onboard::AgentController::new(&p),
        })
    }

    #[getter]
    fn slot(&self) -> usize {
        self.inner.slot()
    }

    #[getter]
    fn neighbours(&self) -> Vec<usize> {
        self.inner.neighbours().to_vec()
    }

    #[getter]
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }

    /// u (3,) at step k from the own state (6,), in-neighbour states (n_in, 6), availability (n_in,).
    fn control<'py>(
        &self,
        py: Python<'py>,
        k: usize,
        own: PyReadonlyArrayDyn<'py, f64>,
        states: PyReadonlyArrayDyn<'py, f64>,
        available: Vec<bool>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (ov, os) = take("own", &own, 1)?;
        if os != [6] {
            return Err(PyValueError::new_err(format!(
                "own: expected shape (6,), got {}",
                shape_str(&os)
            )));
        }
        let n_in = self.inner.neighbours().len();
        let (sv, ss) = take("states", &states, 2)?;
        if ss != [n_in, 6] {
            return Err(PyValueError::new_err(format!(
                "states: expected shape ({n_in}, 6), got {}",
                shape_str(&ss)
            )));
        }
        if available.len() != n_in {
            return Err(PyValueError::new_err(format!(
                "available: expected {n_in} values, got {}",
                available.len()
            )));
        }
        let own6: [f64; 6] = core::array::from_fn(|i| ov[i]);
        let rows: Vec<[f64; 6]> = (0..n_in)
            .map(|i| core::array::from_fn(|c| sv[i * 6 + c]))
            .collect();
        let u = self
            .inner
            .control(k, &own6, &rows, &available)
            .map_err(fault)?;
        Ok(PyArray1::from_vec(py, u.to_vec()).into_any())
    }
}

/// The fixed-capacity on-board GM-PHD observer, from a package.
#[pyclass(module = "rfswarm._core")]
struct FixedPhdCore {
    inner: rfswarm::onboard::FixedPhd,
}

#[pymethods]
impl FixedPhdCore {
    #[new]
    fn new(data: &[u8]) -> PyResult<Self> {
        let p = package_bytes(data)?;
        Ok(Self {
            inner: core(rfswarm::onboard::FixedPhd::from_params(&p.observer))?,
        })
    }

    fn set_intensity(
        &mut self,
        weights: PyReadonlyArrayDyn<'_, f64>,
        means: PyReadonlyArrayDyn<'_, f64>,
        covs: PyReadonlyArrayDyn<'_, f64>,
    ) -> PyResult<()> {
        let mix = mixture("intensity", &weights, &means, &covs)?;
        self.inner
            .set_intensity(mix.weights(), mix.means(), mix.covs())
            .map_err(fault)
    }

    /// One scan (predict, update, reduce); returns the scan report as a dict.
    #[pyo3(signature = (z, predict = true))]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        z: PyReadonlyArrayDyn<'py, f64>,
        predict: bool,
    ) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        let zv = measurements(&z, self.inner.dim_z())?;
        let rep = if predict {
            self.inner.step(&zv)
        } else {
            self.inner.update(&zv)
        }
        .map_err(fault)?;
        let d = pyo3::types::PyDict::new(py);
        d.set_item("measurements_used", rep.measurements_used)?;
        d.set_item("measurements_dropped", rep.measurements_dropped)?;
        d.set_item("components", rep.components)?;
        d.set_item("capacity_dropped", rep.capacity_dropped)?;
        d.set_item("capacity_dropped_weight", rep.capacity_dropped_weight)?;
        d.set_item("pruned_weight", rep.pruned_weight)?;
        Ok(d)
    }

    fn intensity<'py>(&self, py: Python<'py>) -> PyResult<MixOut<'py>> {
        let (n, d) = (self.inner.n_components(), self.inner.dim_x());
        Ok((
            PyArray1::from_vec(py, self.inner.weights().to_vec()).into_any(),
            to_2d(py, self.inner.means().to_vec(), n, d)?,
            to_3d(py, self.inner.covs().to_vec(), n, d, d)?,
        ))
    }

    #[getter]
    fn cardinality(&self) -> f64 {
        self.inner.cardinality()
    }

    #[getter]
    fn work_capacity(&self) -> usize {
        self.inner.work_capacity()
    }

    fn extract<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let d = self.inner.dim_x();
        let cap = self
            .inner
            .weights()
            .iter()
            .map(|w| (w + 0.5).floor().max(0.0) as usize)
            .sum::<usize>();
        let mut out = vec![0.0; cap.max(1) * d];
        let n = self.inner.extract_into(&mut out).map_err(fault)?;
        out.truncate(n * d);
        to_2d(py, out, n, d)
    }
}

/// CRC-32 (IEEE) as used by the package format.
#[pyfunction]
fn package_crc32(data: &[u8]) -> u32 {
    rfswarm::onboard::crc32(data)
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("ConvergenceError", m.py().get_type::<ConvergenceError>())?;
    m.add(
        "NotStabilizingError",
        m.py().get_type::<NotStabilizingError>(),
    )?;
    m.add_function(wrap_pyfunction!(threads, m)?)?;
    m.add_function(wrap_pyfunction!(mean_motion, m)?)?;
    m.add_function(wrap_pyfunction!(cw_continuous, m)?)?;
    m.add_function(wrap_pyfunction!(cw_discrete, m)?)?;
    m.add_function(wrap_pyfunction!(mixture_validate, m)?)?;
    m.add_function(wrap_pyfunction!(mixture_propagate, m)?)?;
    m.add_function(wrap_pyfunction!(mixture_evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(rfs_cost, m)?)?;
    m.add_function(wrap_pyfunction!(rfs_cost_mix, m)?)?;
    m.add_class::<MixtureCore>()?;
    m.add_function(wrap_pyfunction!(cs_divergence, m)?)?;
    m.add_function(wrap_pyfunction!(mixture_self_inner, m)?)?;
    m.add_function(wrap_pyfunction!(solve_continuous_lyapunov, m)?)?;
    m.add_function(wrap_pyfunction!(solve_discrete_lyapunov, m)?)?;
    m.add_function(wrap_pyfunction!(solve_sylvester, m)?)?;
    m.add_function(wrap_pyfunction!(dlqr, m)?)?;
    m.add_function(wrap_pyfunction!(lqr, m)?)?;
    m.add_function(wrap_pyfunction!(lqr_cost, m)?)?;
    m.add_function(wrap_pyfunction!(sparse_lqr, m)?)?;
    m.add_function(wrap_pyfunction!(rfs_ilqr, m)?)?;
    m.add_function(wrap_pyfunction!(rfs_control_cost, m)?)?;
    m.add_class::<PhdModelCore>()?;
    m.add_class::<GmPhdFilterCore>()?;
    m.add_function(wrap_pyfunction!(phd_predict, m)?)?;
    m.add_function(wrap_pyfunction!(phd_update, m)?)?;
    m.add_function(wrap_pyfunction!(phd_prune, m)?)?;
    m.add_function(wrap_pyfunction!(phd_merge, m)?)?;
    m.add_function(wrap_pyfunction!(phd_cap, m)?)?;
    m.add_function(wrap_pyfunction!(phd_extract, m)?)?;
    m.add_function(wrap_pyfunction!(uniform_clutter, m)?)?;
    m.add_function(wrap_pyfunction!(chi2_quantile, m)?)?;
    m.add_function(wrap_pyfunction!(ospa, m)?)?;
    m.add_function(wrap_pyfunction!(linear_sum_assignment, m)?)?;
    m.add_function(wrap_pyfunction!(read_agent_package, m)?)?;
    m.add_function(wrap_pyfunction!(package_crc32, m)?)?;
    m.add_class::<AgentControllerCore>()?;
    m.add_class::<FixedPhdCore>()?;
    Ok(())
}
