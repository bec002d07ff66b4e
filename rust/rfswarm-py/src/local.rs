//! Bindings of the localized LQR design and its certificates at scale: block-sparse matrices
//! cross as SciPy BSR triplets `(data (nnzb, r, c), indices, indptr)`.

use super::*;
use numpy::PyReadonlyArray1;
use rfswarm::local_lqr::{self, BlockRows, SymBlocks};

/// Blocks, block rows, block columns, column indices, row pointers.
type BsrIn = (Vec<f64>, usize, usize, Vec<usize>, Vec<usize>);

type Bsr<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>);

fn index_array(name: &str, a: &PyReadonlyArray1<'_, i64>) -> PyResult<Vec<usize>> {
    a.as_array()
        .iter()
        .map(|&v| {
            usize::try_from(v)
                .map_err(|_| PyValueError::new_err(format!("{name}: negative index {v}")))
        })
        .collect()
}

/// The BSR triplet's blocks `(nnzb, r, c)` and index arrays.
fn bsr_in(
    name: &str,
    data: &PyReadonlyArrayDyn<'_, f64>,
    indices: &PyReadonlyArray1<'_, i64>,
    indptr: &PyReadonlyArray1<'_, i64>,
) -> PyResult<BsrIn> {
    let (v, s) = take(name, data, 3)?;
    Ok((
        v,
        s[1],
        s[2],
        index_array(name, indices)?,
        index_array(name, indptr)?,
    ))
}

fn sym_in(
    name: &str,
    data: &PyReadonlyArrayDyn<'_, f64>,
    indices: &PyReadonlyArray1<'_, i64>,
    indptr: &PyReadonlyArray1<'_, i64>,
) -> PyResult<SymBlocks> {
    let (v, r, c, ix, ip) = bsr_in(name, data, indices, indptr)?;
    if r != c {
        return Err(PyValueError::new_err(format!(
            "{name}: expected square blocks, got {r}×{c}"
        )));
    }
    core(SymBlocks::from_bsr(name, r, &ip, &ix, &v))
}

fn rows_in(
    name: &str,
    data: &PyReadonlyArrayDyn<'_, f64>,
    indices: &PyReadonlyArray1<'_, i64>,
    indptr: &PyReadonlyArray1<'_, i64>,
    m: usize,
) -> PyResult<BlockRows> {
    let (v, r, c, ix, ip) = bsr_in(name, data, indices, indptr)?;
    core(BlockRows::from_bsr(name, r, c, m, ip, ix, v))
}

fn bsr_out<'py>(
    py: Python<'py>,
    (indptr, indices, data): (Vec<usize>, Vec<usize>, Vec<f64>),
    r: usize,
    c: usize,
) -> PyResult<Bsr<'py>> {
    let nb = indices.len();
    Ok((
        to_3d(py, data, nb, r, c)?,
        PyArray1::from_vec(py, indices.into_iter().map(|v| v as i64).collect()).into_any(),
        PyArray1::from_vec(py, indptr.into_iter().map(|v| v as i64).collect()).into_any(),
    ))
}

/// `(gershgorin_lower_bound, min_term_eigenvalue, projected BSR)`: the block Gershgorin bound on
/// λ_min(H), and the per-term PSD projection of H (pair terms of the means' differences).
#[pyfunction]
pub(super) fn block_psd<'py>(
    py: Python<'py>,
    h_data: PyReadonlyArrayDyn<'py, f64>,
    h_indices: PyReadonlyArray1<'py, i64>,
    h_indptr: PyReadonlyArray1<'py, i64>,
) -> PyResult<(f64, f64, Bsr<'py>)> {
    let h = sym_in("H", &h_data, &h_indices, &h_indptr)?;
    let d = h.block_dim();
    let (bound, lmin, out) = run(py, || {
        let bound = h.gershgorin_lower_bound()?;
        let (p, lmin) = local_lqr::psd_by_terms(&h)?;
        Ok((bound, lmin, p.to_bsr()))
    })?;
    Ok((bound, lmin, bsr_out(py, out, d, d)?))
}

/// Localized gains (agent i's row block from the LQR problem of the agents within `hops` edges
/// of Q's graph); `hops = 0`: decentralized. Returns the gain as a BSR triplet of nu×nx blocks,
/// the block rows of the agents `rows` (default: all, in order).
#[pyfunction]
#[pyo3(signature = (a, b, r, q_data, q_indices, q_indptr, hops, rows = None))]
#[allow(clippy::too_many_arguments)]
pub(super) fn local_gains<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: PyReadonlyArrayDyn<'py, f64>,
    r: PyReadonlyArrayDyn<'py, f64>,
    q_data: PyReadonlyArrayDyn<'py, f64>,
    q_indices: PyReadonlyArray1<'py, i64>,
    q_indptr: PyReadonlyArray1<'py, i64>,
    hops: usize,
    rows: Option<PyReadonlyArray1<'py, i64>>,
) -> PyResult<Bsr<'py>> {
    let (am, bm, rm) = (mat_in("A", &a)?, mat_in("B", &b)?, mat_in("R", &r)?);
    let q = sym_in("Q", &q_data, &q_indices, &q_indptr)?;
    let (nu, nx) = (bm.ncols(), am.nrows());
    let rows = match rows {
        Some(r) => index_array("rows", &r)?,
        None => (0..q.n_blocks()).collect(),
    };
    let f = run(py, || {
        local_lqr::local_gains_rows(am.as_ref(), bm.as_ref(), &q, rm.as_ref(), hops, &rows)
    })?;
    let (ip, ix, v) = f.parts();
    bsr_out(py, (ip.to_vec(), ix.to_vec(), v.to_vec()), nu, nx)
}

/// `(J, colours, steps, converged, decay)`: J(F) = trace P of the swarm closed loop by probing.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
pub(super) fn lqr_cost_probing<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: PyReadonlyArrayDyn<'py, f64>,
    r: PyReadonlyArrayDyn<'py, f64>,
    q_data: PyReadonlyArrayDyn<'py, f64>,
    q_indices: PyReadonlyArray1<'py, i64>,
    q_indptr: PyReadonlyArray1<'py, i64>,
    f_data: PyReadonlyArrayDyn<'py, f64>,
    f_indices: PyReadonlyArray1<'py, i64>,
    f_indptr: PyReadonlyArray1<'py, i64>,
    distance: usize,
    tol: f64,
    max_steps: usize,
) -> PyResult<(f64, usize, usize, bool, f64)> {
    let (am, bm, rm) = (mat_in("A", &a)?, mat_in("B", &b)?, mat_in("R", &r)?);
    let q = sym_in("Q", &q_data, &q_indices, &q_indptr)?;
    let f = rows_in("F", &f_data, &f_indices, &f_indptr, q.n_blocks())?;
    let p = run(py, || {
        local_lqr::lqr_cost_probing(
            am.as_ref(),
            bm.as_ref(),
            &q,
            rm.as_ref(),
            &f,
            distance,
            tol,
            max_steps,
        )
    })?;
    Ok((p.j, p.colours, p.steps, p.converged, p.decay))
}

/// `1 − max_i ρ(A − B F_ii)` for a block-diagonal gain, else None.
#[pyfunction]
pub(super) fn block_diagonal_margin<'py>(
    py: Python<'py>,
    a: PyReadonlyArrayDyn<'py, f64>,
    b: PyReadonlyArrayDyn<'py, f64>,
    f_data: PyReadonlyArrayDyn<'py, f64>,
    f_indices: PyReadonlyArray1<'py, i64>,
    f_indptr: PyReadonlyArray1<'py, i64>,
) -> PyResult<Option<f64>> {
    let (am, bm) = (mat_in("A", &a)?, mat_in("B", &b)?);
    let n = f_indptr.len().saturating_sub(1);
    let f = rows_in("F", &f_data, &f_indices, &f_indptr, n)?;
    if f.block_shape() != (bm.ncols(), am.nrows())
        || bm.nrows() != am.nrows()
        || am.ncols() != am.nrows()
    {
        return Err(PyValueError::new_err(format!(
            "F: blocks {:?} do not match A ({}, {}) and B ({}, {})",
            f.block_shape(),
            am.nrows(),
            am.ncols(),
            bm.nrows(),
            bm.ncols()
        )));
    }
    run(py, || {
        local_lqr::block_diagonal_margin(am.as_ref(), bm.as_ref(), &f)
    })
}

/// Per-agent execution of a block-sparse gain (BSR triplet over `n_agents` block columns).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
pub(super) fn agent_controls_sparse<'py>(
    py: Python<'py>,
    f_data: PyReadonlyArrayDyn<'py, f64>,
    f_indices: PyReadonlyArray1<'py, i64>,
    f_indptr: PyReadonlyArray1<'py, i64>,
    n_agents: usize,
    x: PyReadonlyArrayDyn<'py, f64>,
    xbar: PyReadonlyArrayDyn<'py, f64>,
    ubar: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let f = rows_in("F", &f_data, &f_indices, &f_indptr, n_agents)?;
    let (xv, _) = take("x", &x, 1)?;
    let (xb, _) = take("xbar", &xbar, 1)?;
    let (ub, _) = take("ubar", &ubar, 1)?;
    let u = run(py, || local_lqr::agent_controls_sparse(&f, &xv, &xb, &ub))?;
    Ok(PyArray1::from_vec(py, u))
}
