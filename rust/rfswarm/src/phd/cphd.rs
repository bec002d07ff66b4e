//! The GM-CPHD filter (Vo, Vo & Cantoni, "Analytic implementations of the cardinalized
//! probability hypothesis density filter", IEEE TSP 55(7), 2007): the GM-PHD intensity with the
//! full cardinality distribution beside it, so that one missed detection moves the count's
//! distribution a little instead of removing (1 − p_d) of an agent's weight.
//!
//! The intensity's prediction, gating, update records, Kalman updates, pruning, merging and
//! capping are the PHD's (the same kernels); what differs is the weights of the update's terms,
//! which come from the cardinality distribution through elementary symmetric functions of the
//! measurements' detection terms. Equations, component order and the numerical scheme:
//! `docs/phd.md`, "Cardinalized PHD".

use super::*;

/// Largest `max_cardinality` accepted (the distribution is dense: its buffers take about
/// 100 bytes per cardinality and the update costs O(max_cardinality · M) operations).
pub const MAX_CARDINALITY_LIMIT: usize = 1 << 20;

/// The error of a [`CardFault`] for a distribution of largest cardinality `n_max`.
pub(super) fn card_error(f: CardFault, n_max: usize) -> Error {
    match f {
        CardFault::NoMass => invalid(
            "max_cardinality",
            format!("the cardinality has no mass at or below max_cardinality = {n_max} (raise it)"),
        ),
        CardFault::ZeroLikelihood => invalid(
            "Z",
            "has zero likelihood under the predicted cardinality (p_detection = 1 with more \
             targets than measurements, or max_cardinality too small)",
        ),
    }
}

fn check_mean(mean: f64) -> Result<()> {
    if !(mean.is_finite() && mean >= 0.0) {
        return Err(invalid(
            "mean",
            format!("must be finite and >= 0, got {mean}"),
        ));
    }
    Ok(())
}

/// The Poisson distribution of `mean` at 0..=n_max (exact zeros where it underflows); not
/// renormalized.
pub fn poisson_pmf(mean: f64, n_max: usize) -> Result<Vec<f64>> {
    check_mean(mean)?;
    let mut p = Vec::new();
    poisson_into(mean, n_max, &mut p);
    Ok(p)
}

/// Check a cardinality distribution (length ≥ 1, finite, ≥ 0, summing to 1 within 1e-9) and
/// return it renormalized.
pub fn check_cardinality(arg: &str, pmf: &[f64]) -> Result<Vec<f64>> {
    if pmf.is_empty() {
        return Err(invalid(arg, "must have at least one entry (P(n = 0))"));
    }
    if let Some(i) = pmf.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
        return Err(invalid(
            arg,
            format!("must be finite and >= 0 ({arg}[{i}] = {})", pmf[i]),
        ));
    }
    let s: f64 = pmf.iter().sum();
    // (s is finite: every entry is)
    if (s - 1.0).abs() > 1e-9 {
        return Err(invalid(arg, format!("must sum to 1, sums to {s}")));
    }
    Ok(pmf.iter().map(|v| v / s).collect())
}

/// `pmf ⊛ Poisson(mean)`, truncated at the same length and renormalized.
pub fn convolve_poisson(pmf: &[f64], mean: f64) -> Result<Vec<f64>> {
    check_mean(mean)?;
    let mut out = Vec::new();
    CardWork::default()
        .convolve_poisson(pmf, mean, &mut out)
        .map_err(|f| card_error(f, pmf.len().saturating_sub(1)))?;
    Ok(out)
}

/// The CPHD's predicted cardinality: survivors thinned binomially with `p_survival`, then
/// Poisson births of mean `birth_mean` (truncated at the same length, renormalized).
pub fn predict_cardinality(pmf: &[f64], p_survival: f64, birth_mean: f64) -> Result<Vec<f64>> {
    check_prob("p_survival", p_survival)?;
    check_mean(birth_mean)?;
    let mut out = Vec::new();
    CardWork::default()
        .predict(pmf, p_survival, birth_mean, &mut out)
        .map_err(|f| card_error(f, pmf.len().saturating_sub(1)))?;
    Ok(out)
}

/// The mean of the Poisson births of a prediction from an intensity of total weight `w_prior`:
/// the birth intensity's weight plus the spawned weight (spawned targets are counted as Poisson
/// births of their mean: the CPHD has no exact spawning model).
pub(crate) fn birth_mean(model: &PhdModel, w_prior: f64) -> f64 {
    model.birth.total_weight() + model.spawn.iter().map(|s| s.weight).sum::<f64>() * w_prior
}

/// The CPHD prediction: the PHD's intensity prediction and [`predict_cardinality`].
pub fn cphd_predict(
    prior: &GaussianMixture,
    pmf: &[f64],
    model: &PhdModel,
    offsets: Option<&[f64]>,
) -> Result<(GaussianMixture, Vec<f64>)> {
    let pmf = check_cardinality("cardinality", pmf)?;
    let card = predict_cardinality(
        &pmf,
        model.p_survival,
        birth_mean(model, prior.total_weight()),
    )?;
    Ok((predict_with_input(prior, model, offsets)?, card))
}

/// One measurement's log numerators into CPHD weights `exp(lw + off)` in place; with `prune`,
/// only `w > prune` kept, moved (in order) to the front. Returns the number kept and the
/// dropped weight.
fn finalize_offset(pairs: &mut [(u32, f64)], off: f64, prune: Option<f64>) -> (usize, f64) {
    let mut n = 0;
    let mut dropped = 0.0;
    for r in 0..pairs.len() {
        let (i, lw) = pairs[r];
        let w = if off == f64::NEG_INFINITY {
            0.0
        } else {
            exp(lw + off)
        };
        if prune.is_none_or(|t| w > t) {
            pairs[n] = (i, w);
            n += 1;
        } else {
            dropped += w;
        }
    }
    (n, dropped)
}

pub(super) fn check_clutter_rate(clutter_rate: f64) -> Result<()> {
    if !(clutter_rate.is_finite() && clutter_rate > 0.0) {
        return Err(invalid(
            "clutter_rate",
            format!("must be finite and > 0, got {clutter_rate}"),
        ));
    }
    Ok(())
}

/// The CPHD update's terms into `work` (as [`update_terms`]) and the updated cardinality into
/// `pmf_out`; returns the pruned weight. `pmf` must be a checked distribution.
#[allow(clippy::too_many_arguments)]
pub(super) fn cphd_update_terms(
    pred: &GaussianMixture,
    pmf: &[f64],
    model: &PhdModel,
    z: &[f64],
    clutter: Clutter<'_>,
    clutter_rate: f64,
    prune_threshold: Option<f64>,
    gamma: f64,
    work: &mut UpdateWork,
    card: &mut CardWork,
) -> Result<f64> {
    check_update(pred, model, z, clutter, prune_threshold, gamma)?;
    check_clutter_rate(clutter_rate)?;
    let m = z.len() / model.dim_z;
    let kappa = |l: usize| match clutter {
        Clutter::Constant(k) => k,
        Clutter::PerMeasurement(k) => k[l],
    };
    match clutter {
        Clutter::Constant(k) if k <= 0.0 => {
            return Err(invalid(
                "clutter_intensity",
                format!("must be > 0 for the CPHD (its update divides by κ), got {k}"),
            ));
        }
        Clutter::PerMeasurement(k) => {
            if let Some(i) = k.iter().position(|v| *v <= 0.0) {
                return Err(invalid(
                    "clutter",
                    format!("must be > 0 for the CPHD (clutter[{i}] = {})", k[i]),
                ));
            }
        }
        _ => {}
    }
    gather_pairs(pred, model, z, clutter, None, gamma, false, work)?;
    let w = pred.total_weight();
    let ln_lambda = ln(clutter_rate);
    let ln_w = ln(w);
    card.ln_xi.clear();
    card.ln_lk.clear();
    card.need.clear();
    for l in 0..m {
        let lk = ln_lambda - ln(kappa(l));
        let p = work.pairs.of(l);
        let mx = p.iter().fold(f64::NEG_INFINITY, |a, t| a.max(t.1));
        let lse = if mx == f64::NEG_INFINITY {
            f64::NEG_INFINITY
        } else {
            mx + ln(p.iter().map(|t| exp(t.1 - mx)).sum::<f64>())
        };
        card.ln_lk.push(lk);
        card.ln_xi.push(if w > 0.0 && lse > f64::NEG_INFINITY {
            lk - ln_w + lse
        } else {
            f64::NEG_INFINITY
        });
        card.need.push(!p.is_empty());
    }
    let q = 1.0 - model.p_detection;
    card.update_scalars(pmf, ln_lambda, q, w)
        .map_err(|f| card_error(f, pmf.len() - 1))?;
    let det = &card.det;
    work.pairs
        .finalize_with(&|l, p| finalize_offset(p, det[l], prune_threshold));
    assemble_terms(pred, model, z, card.missed, prune_threshold, work)
}

/// The result of a CPHD update.
#[derive(Debug, Clone)]
pub struct CphdUpdated {
    /// the posterior intensity
    pub intensity: GaussianMixture,
    /// the posterior cardinality distribution (the predicted one's length)
    pub cardinality: Vec<f64>,
    /// weight dropped by fused pruning (0 without it)
    pub pruned_weight: f64,
}

/// The GM-CPHD update of the predicted intensity and cardinality with the measurements `z`
/// (M·dz), Poisson clutter of mean `clutter_rate` and intensity κ (`clutter`, > 0).
pub fn cphd_update(
    pred: &GaussianMixture,
    pmf: &[f64],
    model: &PhdModel,
    z: &[f64],
    clutter: Clutter<'_>,
    clutter_rate: f64,
    opts: UpdateOptions,
) -> Result<CphdUpdated> {
    let pmf = check_cardinality("cardinality", pmf)?;
    let gamma = match opts.gate_probability {
        None => f64::INFINITY,
        Some(pg) => chi2_quantile(pg, model.dim_z)?,
    };
    let mut work = UpdateWork::default();
    let mut card = CardWork::default();
    let pruned_weight = cphd_update_terms(
        pred,
        &pmf,
        model,
        z,
        clutter,
        clutter_rate,
        opts.prune_threshold,
        gamma,
        &mut work,
        &mut card,
    )?;
    let mut intensity = GaussianMixture::empty(model.dim_x);
    materialize(pred, &work, &mut intensity);
    Ok(CphdUpdated {
        intensity,
        cardinality: card.pmf,
        pruned_weight,
    })
}

/// The means of the `n` heaviest components (weight descending, ties: lowest index; all of
/// them if there are fewer), row-major.
pub fn extract_heaviest(mix: &GaussianMixture, n: usize) -> Vec<f64> {
    let mut order = Vec::new();
    heaviest_first(mix.weights(), &mut Vec::new(), &mut order);
    let mut out = Vec::with_capacity(n.min(order.len()) * mix.dim());
    for &i in order.iter().take(n) {
        out.extend_from_slice(mix.mean(i));
    }
    out
}

/// A GM-CPHD filter: a GM-PHD filter's intensity, model and reduction, with the cardinality
/// distribution on 0..=max_cardinality beside it.
#[derive(Debug, Clone)]
pub struct GmCphdFilter {
    phd: GmPhdFilter,
    clutter_rate: f64,
    cardinality: Vec<f64>,
    /// the predicted cardinality of a step, kept for its atomicity
    spare: Vec<f64>,
    card: CardWork,
}

impl GmCphdFilter {
    /// A filter starting from `initial` (None: empty) with cardinality `initial_cardinality`
    /// (length `max_cardinality + 1`; None: Poisson of the initial total weight, truncated and
    /// renormalized).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        model: PhdModel,
        clutter_rate: f64,
        max_cardinality: usize,
        prune_threshold: f64,
        merge_threshold: f64,
        max_components: usize,
        gate_probability: Option<f64>,
        initial: Option<GaussianMixture>,
        initial_cardinality: Option<Vec<f64>>,
    ) -> Result<Self> {
        check_clutter_rate(clutter_rate)?;
        if max_cardinality == 0 || max_cardinality > MAX_CARDINALITY_LIMIT {
            return Err(invalid(
                "max_cardinality",
                format!("must be in [1, {MAX_CARDINALITY_LIMIT}], got {max_cardinality}"),
            ));
        }
        let phd = GmPhdFilter::new(
            model,
            prune_threshold,
            merge_threshold,
            max_components,
            gate_probability,
            initial,
        )?;
        let w0 = phd.cardinality();
        if w0 > max_cardinality as f64 {
            return Err(invalid(
                "max_cardinality",
                format!(
                    "{max_cardinality} is below the initial intensity's total weight {w0} \
                     (the expected number of targets)"
                ),
            ));
        }
        let cardinality = match initial_cardinality {
            Some(p) => {
                if p.len() != max_cardinality + 1 {
                    return Err(shape_err(
                        "initial_cardinality",
                        format!("({},) (max_cardinality + 1)", max_cardinality + 1),
                        format!("({},)", p.len()),
                    ));
                }
                check_cardinality("initial_cardinality", &p)?
            }
            None => {
                let mut p = poisson_pmf(w0, max_cardinality)?;
                normalize(&mut p).map_err(|f| card_error(f, max_cardinality))?;
                p
            }
        };
        // the buffers grow with the first scans (the on-board observer sizes them up front)
        Ok(Self {
            phd,
            clutter_rate,
            cardinality,
            spare: Vec::new(),
            card: CardWork::default(),
        })
    }

    /// The model.
    pub fn model(&self) -> &PhdModel {
        self.phd.model()
    }
    /// Mean number of clutter points per scan.
    pub fn clutter_rate(&self) -> f64 {
        self.clutter_rate
    }
    /// The largest cardinality represented.
    pub fn max_cardinality(&self) -> usize {
        self.cardinality.len() - 1
    }
    /// The current intensity.
    pub fn intensity(&self) -> &GaussianMixture {
        self.phd.intensity()
    }
    /// Replace the intensity (dimension checked); the cardinality distribution is kept.
    pub fn set_intensity(&mut self, mix: GaussianMixture) -> Result<()> {
        self.phd.set_intensity(mix)
    }
    /// The cardinality distribution P(n), n = 0..=max_cardinality.
    pub fn cardinality_distribution(&self) -> &[f64] {
        &self.cardinality
    }
    /// Replace the cardinality distribution (length max_cardinality + 1, checked, renormalized).
    pub fn set_cardinality_distribution(&mut self, pmf: &[f64]) -> Result<()> {
        if pmf.len() != self.cardinality.len() {
            return Err(shape_err(
                "cardinality_distribution",
                format!("({},)", self.cardinality.len()),
                format!("({},)", pmf.len()),
            ));
        }
        self.cardinality = check_cardinality("cardinality_distribution", pmf)?;
        Ok(())
    }
    /// The expected number of targets, `Σ n P(n)`.
    pub fn cardinality(&self) -> f64 {
        self.cardinality
            .iter()
            .enumerate()
            .map(|(n, p)| n as f64 * p)
            .sum()
    }
    /// The MAP number of targets.
    pub fn cardinality_map(&self) -> usize {
        map_cardinality(&self.cardinality)
    }
    /// Weight dropped by the last reduction (pruning and capping; never redistributed).
    pub fn pruned_weight(&self) -> f64 {
        self.phd.pruned_weight()
    }

    /// The predicted cardinality into `spare`.
    fn predict_cardinality_spare(&mut self) -> Result<()> {
        let mu = birth_mean(&self.phd.model, self.phd.cardinality());
        let n = self.cardinality.len() - 1;
        self.card
            .predict(
                &self.cardinality,
                self.phd.model.p_survival,
                mu,
                &mut self.spare,
            )
            .map_err(|f| card_error(f, n))
    }

    /// Prediction step (intensity and cardinality).
    pub fn predict(&mut self) -> Result<()> {
        self.predict_cardinality_spare()?;
        self.phd.predict()?;
        core::mem::swap(&mut self.cardinality, &mut self.spare);
        Ok(())
    }
    /// Prediction step with a known input per component (see [`predict_with_input`]).
    pub fn predict_with_input(&mut self, offsets: &[f64]) -> Result<()> {
        self.predict_cardinality_spare()?;
        self.phd.predict_with_input(offsets)?;
        core::mem::swap(&mut self.cardinality, &mut self.spare);
        Ok(())
    }
    /// Update with `z` (M·dz); with `reduce`, prune (fused), merge and cap (the PHD's
    /// reduction; the cardinality distribution is not changed by it). A failed update leaves
    /// the filter as it was.
    pub fn update(&mut self, z: &[f64], clutter: Clutter<'_>, reduce: bool) -> Result<()> {
        let p = &mut self.phd;
        let pruned = cphd_update_terms(
            &p.intensity,
            &self.cardinality,
            &p.model,
            z,
            clutter,
            self.clutter_rate,
            reduce.then_some(p.prune_threshold),
            p.gamma,
            &mut p.work.update,
            &mut self.card,
        )?;
        p.finish_update(reduce, pruned)?;
        core::mem::swap(&mut self.cardinality, &mut self.card.pmf);
        Ok(())
    }
    /// Prune, merge and cap the current intensity.
    pub fn reduce(&mut self) -> Result<()> {
        self.phd.reduce()
    }
    /// Predict then update (with reduction). Atomic: a step that fails leaves the intensity and
    /// the cardinality as they were.
    pub fn step(&mut self, z: &[f64], clutter: Clutter<'_>) -> Result<()> {
        self.predict_cardinality_spare()?;
        let p = &mut self.phd;
        predict_into(&p.intensity, &p.model, None, &mut p.work.a)?;
        core::mem::swap(&mut p.intensity, &mut p.work.a);
        // the prior's cardinality waits in `spare` while the update reads the predicted one
        core::mem::swap(&mut self.cardinality, &mut self.spare);
        let r = self.update(z, clutter, true);
        if r.is_err() {
            core::mem::swap(&mut self.phd.intensity, &mut self.phd.work.a);
            core::mem::swap(&mut self.cardinality, &mut self.spare);
        }
        r
    }
    /// Append `births` to the intensity and convolve the cardinality with a Poisson
    /// distribution of their total weight (measurement-driven births).
    pub fn add_births(&mut self, births: &GaussianMixture) -> Result<()> {
        let dx = self.phd.model.dim_x;
        if births.dim() != dx {
            return Err(shape_err(
                "births",
                format!("a mixture of dimension {dx}"),
                format!("dimension {}", births.dim()),
            ));
        }
        let mut card = Vec::with_capacity(self.cardinality.len());
        self.card
            .convolve_poisson(&self.cardinality, births.total_weight(), &mut card)
            .map_err(|f| card_error(f, self.cardinality.len() - 1))?;
        let cur = self.phd.intensity();
        let mut w = cur.weights().to_vec();
        let mut m = cur.means().to_vec();
        let mut c = cur.covs().to_vec();
        w.extend_from_slice(births.weights());
        m.extend_from_slice(births.means());
        c.extend_from_slice(births.covs());
        self.phd
            .set_intensity(GaussianMixture::from_parts_unchecked(dx, w, m, c))?;
        self.cardinality = card;
        Ok(())
    }
    /// State estimate: the means of the [`cardinality_map`](Self::cardinality_map) heaviest
    /// components (see [`extract_heaviest`]).
    pub fn extract(&self) -> Vec<f64> {
        extract_heaviest(self.phd.intensity(), self.cardinality_map())
    }
}
