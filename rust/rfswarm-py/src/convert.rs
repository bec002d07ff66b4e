//! NumPy arrays in and out: shape checks, copies into the core's flat layouts, faer matrices, mixtures.

use super::*;

pub(super) fn shape_str(s: &[usize]) -> String {
    let parts: Vec<String> = s.iter().map(|v| v.to_string()).collect();
    if parts.len() == 1 {
        format!("({},)", parts[0])
    } else {
        format!("({})", parts.join(", "))
    }
}

/// Copy a float64 array of the given number of dimensions into a Vec, returning its shape.
pub(super) fn take(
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
    // the copy is allocated fallibly: an input the process can hold once may not fit twice
    let mut v = Vec::new();
    v.try_reserve_exact(a.len()).map_err(|_| {
        PyMemoryError::new_err(format!(
            "{name}: no memory for a copy of the input ({:.3} GB)",
            (a.len() * 8) as f64 / 1e9
        ))
    })?;
    match a.as_slice() {
        Ok(s) => v.extend_from_slice(s),
        Err(_) => v.extend(a.as_array().iter().copied()),
    };
    Ok((v, shape))
}

pub(super) fn mixture(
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

pub(super) fn mat(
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

pub(super) fn to_2d<'py>(
    py: Python<'py>,
    v: Vec<f64>,
    r: usize,
    c: usize,
) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, v).reshape([r, c])?.into_any())
}

pub(super) fn to_3d<'py>(
    py: Python<'py>,
    v: Vec<f64>,
    a: usize,
    b: usize,
    c: usize,
) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, v).reshape([a, b, c])?.into_any())
}

pub(super) fn mat_in(name: &str, a: &PyReadonlyArrayDyn<'_, f64>) -> PyResult<Mat<f64>> {
    let (v, s) = take(name, a, 2)?;
    let (r, c) = (s[0], s[1]);
    // faer's constructor aborts on a failed allocation: its size is checked first
    core(rfswarm::budget::check_f64s(v.len(), name))?;
    Ok(Mat::from_fn(r, c, |i, j| v[i * c + j]))
}

pub(super) fn mat_out<'py>(py: Python<'py>, m: &Mat<f64>) -> PyResult<Bound<'py, PyAny>> {
    let (r, c) = (m.nrows(), m.ncols());
    let mut v = Vec::new();
    v.try_reserve_exact(r * c)
        .map_err(|_| PyMemoryError::new_err("no memory for the result array"))?;
    for i in 0..r {
        for j in 0..c {
            v.push(m[(i, j)]);
        }
    }
    to_2d(py, v, r, c)
}

pub(super) fn mixture_out<'py>(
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

pub(super) type MixOut<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>);
/// A mixture and a dropped weight.
pub(super) type MixDropped<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>, f64);
/// A spawn term as passed from Python: (weight, F, d, Q).
pub(super) type SpawnIn<'a> = (
    f64,
    PyReadonlyArrayDyn<'a, f64>,
    PyReadonlyArrayDyn<'a, f64>,
    PyReadonlyArrayDyn<'a, f64>,
);

pub(super) fn measurements(z: &PyReadonlyArrayDyn<'_, f64>, dz: usize) -> PyResult<Vec<f64>> {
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

pub(super) fn clutter_of<'a>(kappa: f64, per: &'a Option<Vec<f64>>) -> rfswarm::Clutter<'a> {
    match per {
        Some(v) => rfswarm::Clutter::PerMeasurement(v),
        None => rfswarm::Clutter::Constant(kappa),
    }
}

pub(super) fn vec1(
    name: &str,
    a: &Option<PyReadonlyArrayDyn<'_, f64>>,
) -> PyResult<Option<Vec<f64>>> {
    match a {
        Some(a) => Ok(Some(take(name, a, 1)?.0)),
        None => Ok(None),
    }
}
