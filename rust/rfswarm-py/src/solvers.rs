//! Bindings of the Lyapunov, Sylvester and Riccati solvers.

use super::*;

/// A Lyapunov binding: `a`, `q` (n, n) in, the core solver without the GIL, `x` out.
fn lyapunov<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
    solve: fn(faer::MatRef<'_, f64>, faer::MatRef<'_, f64>) -> rfswarm::Result<Mat<f64>>,
) -> PyResult<Bound<'py, PyAny>> {
    let (a, q) = (mat_in("a", &a)?, mat_in("q", &q)?);
    let x = run(py, || solve(a.as_ref(), q.as_ref()))?;
    mat_out(py, &x)
}

/// Solve a x + x a^T = q.
#[pyfunction]
pub(super) fn solve_continuous_lyapunov<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyAny>> {
    lyapunov(py, a, q, rfswarm::lyapunov::solve_continuous_lyapunov)
}

/// Solve a x a^T - x + q = 0.
#[pyfunction]
pub(super) fn solve_discrete_lyapunov<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyAny>> {
    lyapunov(py, a, q, rfswarm::lyapunov::solve_discrete_lyapunov)
}

/// Solve a x + x b = q.
#[pyfunction]
pub(super) fn solve_sylvester<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let (a, b, q) = (mat_in("a", &a)?, mat_in("b", &b)?, mat_in("q", &q)?);
    let x = run(py, || {
        rfswarm::lyapunov::solve_sylvester(a.as_ref(), b.as_ref(), q.as_ref())
    })?;
    mat_out(py, &x)
}

pub(super) type Pair<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>);

/// A core Riccati solver: `(A, B, Q, R)` to `(K, P)`.
type RiccatiSolver = for<'a> fn(
    faer::MatRef<'a, f64>,
    faer::MatRef<'a, f64>,
    faer::MatRef<'a, f64>,
    faer::MatRef<'a, f64>,
) -> rfswarm::Result<(Mat<f64>, Mat<f64>)>;

/// Four float64 arrays, as a Riccati binding takes them.
type Arrays4<'py> = (
    PyReadonlyArrayDyn<'py, f64>,
    PyReadonlyArrayDyn<'py, f64>,
    PyReadonlyArrayDyn<'py, f64>,
    PyReadonlyArrayDyn<'py, f64>,
);

/// A Riccati binding: `A`, `B`, `Q`, `R` in, the core solver without the GIL, `(K, P)` out.
fn riccati<'py>(
    py: Python<'py>,
    (a, b, q, r): Arrays4<'py>,
    solve: RiccatiSolver,
) -> PyResult<Pair<'py>> {
    let (a, b, q, r) = (
        mat_in("A", &a)?,
        mat_in("B", &b)?,
        mat_in("Q", &q)?,
        mat_in("R", &r)?,
    );
    let (k, p) = run(py, || solve(a.as_ref(), b.as_ref(), q.as_ref(), r.as_ref()))?;
    Ok((mat_out(py, &k)?, mat_out(py, &p)?))
}

/// Discrete-time LQR (K, P), u = -K x.
#[pyfunction]
pub(super) fn dlqr<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
    r: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Pair<'py>> {
    riccati(py, (a, b, q, r), rfswarm::lyapunov::dlqr)
}

/// Continuous-time LQR (K, P), u = -K x.
#[pyfunction]
pub(super) fn lqr<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: PyReadonlyArrayDyn<'py, f64>,
    q: PyReadonlyArrayDyn<'py, f64>,
    r: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Pair<'py>> {
    riccati(py, (a, b, q, r), rfswarm::lyapunov::lqr)
}
