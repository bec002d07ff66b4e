//! Bindings of the flight profile: agent packages, the on-board controller and observer.

use super::*;

pub(super) fn fault(f: rfswarm::onboard::Fault) -> PyErr {
    PyValueError::new_err(format!("{f} (fault code {})", f.code()))
}

pub(super) fn package_bytes(b: &[u8]) -> PyResult<rfswarm::onboard::AgentPackage> {
    rfswarm::onboard::check_package(b).map_err(|e| PyValueError::new_err(e.to_string()))
}

/// Parse and validate an agent package; returns a dict of its fields.
#[pyfunction]
pub(super) fn read_agent_package<'py>(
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
    obs.set_item("clutter_rate", o.cphd.map(|c| c.clutter_rate))?;
    obs.set_item("max_cardinality", o.cphd.map(|c| c.max_cardinality))?;
    d.set_item("observer", obs)?;
    Ok(d)
}

/// A float64 array of `ndim` dimensions from the `observer` dict's key `key`.
fn obs_array(
    o: &Bound<'_, pyo3::types::PyDict>,
    key: &str,
    ndim: usize,
) -> PyResult<(Vec<f64>, Vec<usize>)> {
    let v = o
        .get_item(key)?
        .ok_or_else(|| PyValueError::new_err(format!("observer: missing key {key:?}")))?;
    let a: PyReadonlyArrayDyn<'_, f64> = v.extract().map_err(|_| {
        PyValueError::new_err(format!("observer[{key:?}]: expected a float64 array"))
    })?;
    take(&format!("observer[{key:?}]"), &a, ndim)
}

/// A scalar from the `observer` dict's key `key` (`f64`, `usize` or `Option<f64>`).
macro_rules! obs_value {
    ($o:expr, $key:literal) => {
        $o.get_item($key)?
            .ok_or_else(|| PyValueError::new_err(concat!("observer: missing key \"", $key, "\"")))?
            .extract()
            .map_err(|_| PyValueError::new_err(concat!("observer[\"", $key, "\"]: wrong type")))?
    };
}

/// Write an agent package (the format of `docs/flight.md`) from its fields, the same fields and
/// shapes `read_agent_package` returns; the bytes are read back and validated by the core reader
/// (ValueError naming the fault) before they are returned.
#[pyfunction]
#[pyo3(signature = (slot, n_slots, dt, u_max, neighbours, gains, u_nominal, x_nominal, formation, observer))]
pub(super) fn write_agent_package<'py>(
    py: Python<'py>,
    slot: usize,
    n_slots: usize,
    dt: f64,
    u_max: Option<f64>,
    neighbours: Vec<usize>,
    gains: PyReadonlyArrayDyn<'py, f64>,
    u_nominal: PyReadonlyArrayDyn<'py, f64>,
    x_nominal: PyReadonlyArrayDyn<'py, f64>,
    formation: PyReadonlyArrayDyn<'py, f64>,
    observer: Bound<'py, pyo3::types::PyDict>,
) -> PyResult<Bound<'py, pyo3::types::PyBytes>> {
    let o = &observer;
    let (f, fs) = obs_array(o, "F", 2)?;
    let (h, hs) = obs_array(o, "H", 2)?;
    let (dim_x, dim_z) = (fs[0], hs[0]);
    let params = rfswarm::onboard::ObserverParams {
        dim_x,
        dim_z,
        f,
        q: obs_array(o, "Q", 2)?.0,
        h,
        r: obs_array(o, "R", 2)?.0,
        p_survival: obs_value!(o, "p_survival"),
        p_detection: obs_value!(o, "p_detection"),
        clutter_intensity: obs_value!(o, "clutter_intensity"),
        birth_weights: obs_array(o, "birth_weights", 1)?.0,
        birth_means: obs_array(o, "birth_means", 2)?.0,
        birth_covs: obs_array(o, "birth_covs", 3)?.0,
        prune_threshold: obs_value!(o, "prune_threshold"),
        merge_threshold: obs_value!(o, "merge_threshold"),
        max_components: obs_value!(o, "max_components"),
        max_measurements: obs_value!(o, "max_measurements"),
        gate_probability: obs_value!(o, "gate_probability"),
        cphd: {
            // optional keys: both present and not None for the cardinalized observer
            let get = |k: &str| -> PyResult<Option<Bound<'py, PyAny>>> {
                Ok(o.get_item(k)?.filter(|v| !v.is_none()))
            };
            match (get("clutter_rate")?, get("max_cardinality")?) {
                (None, None) => None,
                (Some(r), Some(n)) => Some(rfswarm::onboard::CphdParams {
                    clutter_rate: r.extract().map_err(|_| {
                        PyValueError::new_err("observer[\"clutter_rate\"]: wrong type")
                    })?,
                    max_cardinality: n.extract().map_err(|_| {
                        PyValueError::new_err("observer[\"max_cardinality\"]: wrong type")
                    })?,
                }),
                _ => {
                    return Err(PyValueError::new_err(
                        "observer: clutter_rate and max_cardinality go together (the \
                         cardinalized observer) or are both absent",
                    ));
                }
            }
        },
    };
    let pkg = rfswarm::onboard::AgentPackage {
        slot,
        n_slots,
        dt,
        u_max,
        neighbours,
        gains: take("gains", &gains, 3)?.0,
        u_nominal: take("u_nominal", &u_nominal, 2)?.0,
        x_nominal: take("x_nominal", &x_nominal, 3)?.0,
        formation: take("formation", &formation, 3)?.0,
        observer: params,
    };
    let bytes = rfswarm::onboard::write_package(&pkg);
    package_bytes(&bytes)?;
    Ok(pyo3::types::PyBytes::new(py, &bytes))
}

/// Per-agent execution of a swarm gain (the on-board law without clamp): for each agent whose
/// row blocks `f` holds (k·nu rows, N·nx columns), `u_i = ū_i − Σ_{j ∈ in(i)} F_ij (x_j − x̄_j)`,
/// reading only in-neighbours' states. Returns the k·nu controls.
#[pyfunction]
pub(super) fn agent_controls<'py>(
    py: Python<'py>,
    f: PyReadonlyArrayDyn<'py, f64>,
    x: PyReadonlyArrayDyn<'py, f64>,
    xbar: PyReadonlyArrayDyn<'py, f64>,
    ubar: PyReadonlyArrayDyn<'py, f64>,
    nu: usize,
    nx: usize,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let (fv, _, _) = mat("F", &f, None, None)?;
    let (xv, _) = take("x", &x, 1)?;
    let (xb, _) = take("xbar", &xbar, 1)?;
    let (ub, _) = take("ubar", &ubar, 1)?;
    let u = core(rfswarm::onboard::agent_controls(&fv, nu, nx, &xv, &xb, &ub))?;
    Ok(PyArray1::from_vec(py, u))
}

/// The on-board controller of one agent, loaded from a package.
#[pyclass(module = "rfswarm._core", frozen)]
pub(super) struct AgentControllerCore {
    pub(super) inner: rfswarm::onboard::AgentController,
}

#[pymethods]
impl AgentControllerCore {
    #[new]
    pub(super) fn new(data: &[u8]) -> PyResult<Self> {
        let p = package_bytes(data)?;
        Ok(Self {
            inner: rfswarm::onboard::AgentController::new(&p),
        })
    }

    #[getter]
    pub(super) fn slot(&self) -> usize {
        self.inner.slot()
    }

    #[getter]
    pub(super) fn neighbours(&self) -> Vec<usize> {
        self.inner.neighbours().to_vec()
    }

    #[getter]
    pub(super) fn horizon(&self) -> usize {
        self.inner.horizon()
    }

    /// u (3,) at step k from the own state (6,), in-neighbour states (n_in, 6), availability (n_in,).
    pub(super) fn control<'py>(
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
pub(super) struct FixedPhdCore {
    pub(super) inner: rfswarm::onboard::FixedPhd,
}

#[pymethods]
impl FixedPhdCore {
    #[new]
    pub(super) fn new(data: &[u8]) -> PyResult<Self> {
        let p = package_bytes(data)?;
        Ok(Self {
            inner: core(rfswarm::onboard::FixedPhd::from_params(&p.observer))?,
        })
    }

    pub(super) fn set_intensity(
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
    pub(super) fn step<'py>(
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
        d.set_item("cardinality", self.inner.cardinality())?;
        d.set_item("cardinality_map", self.inner.cardinality_map())?;
        Ok(d)
    }

    pub(super) fn intensity<'py>(&self, py: Python<'py>) -> PyResult<MixOut<'py>> {
        let (n, d) = (self.inner.n_components(), self.inner.dim_x());
        Ok((
            PyArray1::from_vec(py, self.inner.weights().to_vec()).into_any(),
            to_2d(py, self.inner.means().to_vec(), n, d)?,
            to_3d(py, self.inner.covs().to_vec(), n, d, d)?,
        ))
    }

    #[getter]
    pub(super) fn cardinality(&self) -> f64 {
        self.inner.cardinality()
    }

    #[getter]
    pub(super) fn cardinality_map(&self) -> usize {
        self.inner.cardinality_map()
    }

    pub(super) fn cardinality_distribution<'py>(
        &self,
        py: Python<'py>,
    ) -> Option<Bound<'py, PyAny>> {
        self.inner
            .cardinality_distribution()
            .map(|p| PyArray1::from_vec(py, p.to_vec()).into_any())
    }

    pub(super) fn set_cardinality(&mut self, pmf: PyReadonlyArrayDyn<'_, f64>) -> PyResult<()> {
        let (v, _) = take("cardinality", &pmf, 1)?;
        self.inner.set_cardinality(&v).map_err(fault)
    }

    #[getter]
    pub(super) fn work_capacity(&self) -> usize {
        self.inner.work_capacity()
    }

    pub(super) fn extract<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let d = self.inner.dim_x();
        let cap = if self.inner.is_cardinalized() {
            self.inner.n_components()
        } else {
            self.inner
                .weights()
                .iter()
                .map(|w| (w + 0.5).floor().max(0.0) as usize)
                .sum::<usize>()
        };
        let mut out = vec![0.0; cap.max(1) * d];
        let n = self.inner.extract_into(&mut out).map_err(fault)?;
        out.truncate(n * d);
        to_2d(py, out, n, d)
    }
}

/// CRC-32 (IEEE) as used by the package format.
#[pyfunction]
pub(super) fn package_crc32(data: &[u8]) -> u32 {
    rfswarm::onboard::crc32(data)
}
