//! Bindings of the GM-PHD model, its free functions and the filter class.

use super::*;

/// A validated linear-Gaussian GM-PHD model (built by `rfswarm.PhdModel`).
#[pyclass(module = "rfswarm._core", frozen)]
pub(super) struct PhdModelCore {
    pub(super) inner: rfswarm::PhdModel,
}

#[pymethods]
impl PhdModelCore {
    #[new]
    #[pyo3(signature = (f, q, h, r, p_survival, p_detection, birth_weights, birth_means, birth_covs, spawn))]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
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
    pub(super) fn dim_x(&self) -> usize {
        self.inner.dim_x()
    }

    #[getter]
    pub(super) fn dim_z(&self) -> usize {
        self.inner.dim_z()
    }
}

/// GM-PHD prediction of the mixture (weights, means, covs) under `model`; `offsets` (J, dx) is a
/// known input added to the survivors' means.
#[pyfunction]
#[pyo3(signature = (model, weights, means, covs, offsets = None))]
pub(super) fn phd_predict<'py>(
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
    let out = run(py, || {
        rfswarm::phd::predict_with_input(&mix, &model.inner, off.as_deref())
    })?;
    mixture_out(py, &out)
}

/// GM-PHD update; returns (weights, means, covs, pruned_weight).
#[pyfunction]
#[pyo3(signature = (model, weights, means, covs, z, kappa, clutter = None, gate_probability = None, prune_threshold = None))]
#[allow(clippy::too_many_arguments)]
pub(super) fn phd_update<'py>(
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
    let up = run(py, || {
        rfswarm::phd::update(&mix, &model.inner, &zv, clutter_of(kappa, &per), opts)
    })?;
    let (w, m, c) = mixture_out(py, &up.intensity)?;
    Ok((w, m, c, up.pruned_weight))
}

/// Prune (w > threshold kept); returns (weights, means, covs, dropped weight).
#[pyfunction]
pub(super) fn phd_prune<'py>(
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
pub(super) fn phd_merge<'py>(
    py: Python<'py>,
    weights: PyReadonlyArrayDyn<'py, f64>,
    means: PyReadonlyArrayDyn<'py, f64>,
    covs: PyReadonlyArrayDyn<'py, f64>,
    threshold: f64,
) -> PyResult<MixOut<'py>> {
    let mix = mixture("mixture", &weights, &means, &covs)?;
    let out = run(py, || rfswarm::phd::merge(&mix, threshold))?;
    mixture_out(py, &out)
}

/// Cap at max_components; returns (weights, means, covs, dropped weight).
#[pyfunction]
pub(super) fn phd_cap<'py>(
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
pub(super) fn phd_extract<'py>(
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
pub(super) struct GmPhdFilterCore {
    pub(super) inner: rfswarm::GmPhdFilter,
}

#[pymethods]
impl GmPhdFilterCore {
    #[new]
    #[pyo3(signature = (model, prune_threshold, merge_threshold, max_components, gate_probability = None, initial = None))]
    pub(super) fn new(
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
    pub(super) fn predict(
        &mut self,
        py: Python<'_>,
        offsets: Option<PyReadonlyArrayDyn<'_, f64>>,
    ) -> PyResult<()> {
        let f = &mut self.inner;
        match offsets {
            None => run(py, || f.predict()),
            Some(o) => {
                let (j, d) = (f.intensity().n_components(), f.intensity().dim());
                let (v, sh) = take("offsets", &o, 2)?;
                if sh != [j, d] {
                    return Err(PyValueError::new_err(format!(
                        "offsets: expected shape ({j}, {d}) (one row per component), got {}",
                        shape_str(&sh)
                    )));
                }
                run(py, || f.predict_with_input(&v))
            }
        }
    }

    pub(super) fn means<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let m = self.inner.intensity();
        to_2d(py, m.means().to_vec(), m.n_components(), m.dim())
    }

    #[pyo3(signature = (z, kappa, clutter = None, reduce = true))]
    pub(super) fn update(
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
        run(py, || f.update(&zv, clutter_of(kappa, &per), reduce))
    }

    #[pyo3(signature = (z, kappa, clutter = None))]
    pub(super) fn step(
        &mut self,
        py: Python<'_>,
        z: PyReadonlyArrayDyn<'_, f64>,
        kappa: f64,
        clutter: Option<PyReadonlyArrayDyn<'_, f64>>,
    ) -> PyResult<()> {
        let zv = measurements(&z, self.inner.model().dim_z())?;
        let per = vec1("clutter", &clutter)?;
        let f = &mut self.inner;
        run(py, || f.step(&zv, clutter_of(kappa, &per)))
    }

    pub(super) fn reduce(&mut self, py: Python<'_>) -> PyResult<()> {
        let f = &mut self.inner;
        run(py, || f.reduce())
    }

    pub(super) fn intensity<'py>(&self, py: Python<'py>) -> PyResult<MixOut<'py>> {
        mixture_out(py, self.inner.intensity())
    }

    pub(super) fn set_intensity(
        &mut self,
        weights: PyReadonlyArrayDyn<'_, f64>,
        means: PyReadonlyArrayDyn<'_, f64>,
        covs: PyReadonlyArrayDyn<'_, f64>,
    ) -> PyResult<()> {
        let mix = mixture("intensity", &weights, &means, &covs)?;
        core(self.inner.set_intensity(mix))
    }

    #[getter]
    pub(super) fn cardinality(&self) -> f64 {
        self.inner.cardinality()
    }

    #[getter]
    pub(super) fn pruned_weight(&self) -> f64 {
        self.inner.pruned_weight()
    }

    #[getter]
    pub(super) fn n_components(&self) -> usize {
        self.inner.intensity().n_components()
    }

    pub(super) fn extract<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let d = self.inner.model().dim_x();
        let x = self.inner.extract();
        let n = x.len() / d;
        to_2d(py, x, n, d)
    }
}

/// Uniform clutter intensity rate / volume of the box [low, high].
#[pyfunction]
pub(super) fn uniform_clutter(
    rate: f64,
    low: PyReadonlyArrayDyn<'_, f64>,
    high: PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<f64> {
    let (lo, _) = take("low", &low, 1)?;
    let (hi, _) = take("high", &high, 1)?;
    core(rfswarm::phd::uniform_clutter(rate, &lo, &hi))
}

/// (weights, means, covs, cardinality).
type MixCard<'py> = (
    Bound<'py, PyAny>,
    Bound<'py, PyAny>,
    Bound<'py, PyAny>,
    Bound<'py, PyAny>,
);
/// (weights, means, covs, cardinality, pruned weight).
type MixCardDropped<'py> = (
    Bound<'py, PyAny>,
    Bound<'py, PyAny>,
    Bound<'py, PyAny>,
    Bound<'py, PyAny>,
    f64,
);

/// A cardinality distribution as a 1-D array.
fn pmf_out<'py>(py: Python<'py>, p: &[f64]) -> Bound<'py, PyAny> {
    PyArray1::from_vec(py, p.to_vec()).into_any()
}

/// GM-CPHD prediction of the mixture and its cardinality distribution; returns
/// (weights, means, covs, cardinality).
#[pyfunction]
#[pyo3(signature = (model, weights, means, covs, cardinality, offsets = None))]
pub(super) fn cphd_predict<'py>(
    py: Python<'py>,
    model: &PhdModelCore,
    weights: PyReadonlyArrayDyn<'py, f64>,
    means: PyReadonlyArrayDyn<'py, f64>,
    covs: PyReadonlyArrayDyn<'py, f64>,
    cardinality: PyReadonlyArrayDyn<'py, f64>,
    offsets: Option<PyReadonlyArrayDyn<'py, f64>>,
) -> PyResult<MixCard<'py>> {
    let mix = mixture("intensity", &weights, &means, &covs)?;
    let (pmf, _) = take("cardinality", &cardinality, 1)?;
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
    let (out, card) = run(py, || {
        rfswarm::phd::cphd_predict(&mix, &pmf, &model.inner, off.as_deref())
    })?;
    let (w, m, c) = mixture_out(py, &out)?;
    Ok((w, m, c, pmf_out(py, &card)))
}

/// GM-CPHD update; returns (weights, means, covs, cardinality, pruned_weight).
#[pyfunction]
#[pyo3(signature = (model, weights, means, covs, cardinality, z, kappa, clutter_rate, clutter = None, gate_probability = None, prune_threshold = None))]
#[allow(clippy::too_many_arguments)]
pub(super) fn cphd_update<'py>(
    py: Python<'py>,
    model: &PhdModelCore,
    weights: PyReadonlyArrayDyn<'py, f64>,
    means: PyReadonlyArrayDyn<'py, f64>,
    covs: PyReadonlyArrayDyn<'py, f64>,
    cardinality: PyReadonlyArrayDyn<'py, f64>,
    z: PyReadonlyArrayDyn<'py, f64>,
    kappa: f64,
    clutter_rate: f64,
    clutter: Option<PyReadonlyArrayDyn<'py, f64>>,
    gate_probability: Option<f64>,
    prune_threshold: Option<f64>,
) -> PyResult<MixCardDropped<'py>> {
    let mix = mixture("intensity", &weights, &means, &covs)?;
    let (pmf, _) = take("cardinality", &cardinality, 1)?;
    let zv = measurements(&z, model.inner.dim_z())?;
    let per = vec1("clutter", &clutter)?;
    let opts = rfswarm::UpdateOptions {
        gate_probability,
        prune_threshold,
    };
    let up = run(py, || {
        rfswarm::phd::cphd_update(
            &mix,
            &pmf,
            &model.inner,
            &zv,
            clutter_of(kappa, &per),
            clutter_rate,
            opts,
        )
    })?;
    let (w, m, c) = mixture_out(py, &up.intensity)?;
    Ok((w, m, c, pmf_out(py, &up.cardinality), up.pruned_weight))
}

/// The GM-CPHD filter state (built by `rfswarm.GmCphdFilter`).
#[pyclass(module = "rfswarm._core")]
pub(super) struct GmCphdFilterCore {
    pub(super) inner: rfswarm::GmCphdFilter,
}

#[pymethods]
impl GmCphdFilterCore {
    #[new]
    #[pyo3(signature = (model, clutter_rate, max_cardinality, prune_threshold, merge_threshold, max_components, gate_probability = None, initial = None, initial_cardinality = None))]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
        model: &PhdModelCore,
        clutter_rate: f64,
        max_cardinality: usize,
        prune_threshold: f64,
        merge_threshold: f64,
        max_components: usize,
        gate_probability: Option<f64>,
        initial: Option<(
            PyReadonlyArrayDyn<'_, f64>,
            PyReadonlyArrayDyn<'_, f64>,
            PyReadonlyArrayDyn<'_, f64>,
        )>,
        initial_cardinality: Option<PyReadonlyArrayDyn<'_, f64>>,
    ) -> PyResult<Self> {
        let init = match &initial {
            Some((w, m, c)) => Some(mixture("initial", w, m, c)?),
            None => None,
        };
        let card = vec1("initial_cardinality", &initial_cardinality)?;
        let inner = core(rfswarm::GmCphdFilter::new(
            model.inner.clone(),
            clutter_rate,
            max_cardinality,
            prune_threshold,
            merge_threshold,
            max_components,
            gate_probability,
            init,
            card,
        ))?;
        Ok(Self { inner })
    }

    #[pyo3(signature = (offsets = None))]
    pub(super) fn predict(
        &mut self,
        py: Python<'_>,
        offsets: Option<PyReadonlyArrayDyn<'_, f64>>,
    ) -> PyResult<()> {
        let f = &mut self.inner;
        match offsets {
            None => run(py, || f.predict()),
            Some(o) => {
                let (j, d) = (f.intensity().n_components(), f.intensity().dim());
                let (v, sh) = take("offsets", &o, 2)?;
                if sh != [j, d] {
                    return Err(PyValueError::new_err(format!(
                        "offsets: expected shape ({j}, {d}) (one row per component), got {}",
                        shape_str(&sh)
                    )));
                }
                run(py, || f.predict_with_input(&v))
            }
        }
    }

    pub(super) fn means<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let m = self.inner.intensity();
        to_2d(py, m.means().to_vec(), m.n_components(), m.dim())
    }

    #[pyo3(signature = (z, kappa, clutter = None, reduce = true))]
    pub(super) fn update(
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
        run(py, || f.update(&zv, clutter_of(kappa, &per), reduce))
    }

    #[pyo3(signature = (z, kappa, clutter = None))]
    pub(super) fn step(
        &mut self,
        py: Python<'_>,
        z: PyReadonlyArrayDyn<'_, f64>,
        kappa: f64,
        clutter: Option<PyReadonlyArrayDyn<'_, f64>>,
    ) -> PyResult<()> {
        let zv = measurements(&z, self.inner.model().dim_z())?;
        let per = vec1("clutter", &clutter)?;
        let f = &mut self.inner;
        run(py, || f.step(&zv, clutter_of(kappa, &per)))
    }

    pub(super) fn reduce(&mut self, py: Python<'_>) -> PyResult<()> {
        let f = &mut self.inner;
        run(py, || f.reduce())
    }

    pub(super) fn add_births(
        &mut self,
        weights: PyReadonlyArrayDyn<'_, f64>,
        means: PyReadonlyArrayDyn<'_, f64>,
        covs: PyReadonlyArrayDyn<'_, f64>,
    ) -> PyResult<()> {
        let mix = mixture("births", &weights, &means, &covs)?;
        core(self.inner.add_births(&mix))
    }

    pub(super) fn intensity<'py>(&self, py: Python<'py>) -> PyResult<MixOut<'py>> {
        mixture_out(py, self.inner.intensity())
    }

    pub(super) fn set_intensity(
        &mut self,
        weights: PyReadonlyArrayDyn<'_, f64>,
        means: PyReadonlyArrayDyn<'_, f64>,
        covs: PyReadonlyArrayDyn<'_, f64>,
    ) -> PyResult<()> {
        let mix = mixture("intensity", &weights, &means, &covs)?;
        core(self.inner.set_intensity(mix))
    }

    pub(super) fn cardinality_distribution<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        pmf_out(py, self.inner.cardinality_distribution())
    }

    pub(super) fn set_cardinality_distribution(
        &mut self,
        pmf: PyReadonlyArrayDyn<'_, f64>,
    ) -> PyResult<()> {
        let (v, _) = take("cardinality_distribution", &pmf, 1)?;
        core(self.inner.set_cardinality_distribution(&v))
    }

    #[getter]
    pub(super) fn cardinality(&self) -> f64 {
        self.inner.cardinality()
    }

    #[getter]
    pub(super) fn cardinality_map(&self) -> usize {
        self.inner.cardinality_map()
    }

    #[getter]
    pub(super) fn max_cardinality(&self) -> usize {
        self.inner.max_cardinality()
    }

    #[getter]
    pub(super) fn pruned_weight(&self) -> f64 {
        self.inner.pruned_weight()
    }

    #[getter]
    pub(super) fn n_components(&self) -> usize {
        self.inner.intensity().n_components()
    }

    pub(super) fn extract<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let d = self.inner.model().dim_x();
        let x = self.inner.extract();
        let n = x.len() / d;
        to_2d(py, x, n, d)
    }
}
