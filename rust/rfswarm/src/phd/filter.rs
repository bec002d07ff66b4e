//! The recursive GM-PHD filter: predict, update, reduce and extract on owned work buffers.

use super::*;

/// A GM-PHD filter: model, reduction parameters and the current intensity.
#[derive(Debug, Clone)]
pub struct GmPhdFilter {
    pub(super) model: PhdModel,
    pub(super) prune_threshold: f64,
    pub(super) merge_threshold: f64,
    pub(super) max_components: usize,
    pub(super) gate_probability: Option<f64>,
    pub(super) gamma: f64,
    pub(super) intensity: GaussianMixture,
    pub(super) pruned_weight: f64,
    pub(super) work: ScanWork,
}

/// The buffers of a filter's scans, kept between scans so that a scan in steady state allocates
/// (almost) nothing: without them the scan at N = 1000 spent about a quarter of its time in the
/// allocator and in page faults on freshly mapped memory. Two spare mixtures circulate with the
/// intensity (each kernel writes into a spare, which is then swapped in), so a failed step leaves
/// the intensity as it was.
#[derive(Debug, Clone)]
pub(super) struct ScanWork {
    pub(super) a: GaussianMixture,
    pub(super) b: GaussianMixture,
    pub(super) update: UpdateWork,
    pub(super) merge: MergeWork,
}

impl GmPhdFilter {
    /// A filter starting from `initial` (None: the empty intensity).
    pub fn new(
        model: PhdModel,
        prune_threshold: f64,
        merge_threshold: f64,
        max_components: usize,
        gate_probability: Option<f64>,
        initial: Option<GaussianMixture>,
    ) -> Result<Self> {
        if !(prune_threshold.is_finite() && prune_threshold >= 0.0) {
            return Err(invalid(
                "prune_threshold",
                format!("must be finite and >= 0, got {prune_threshold}"),
            ));
        }
        if merge_threshold.is_nan() || merge_threshold < 0.0 {
            return Err(invalid(
                "merge_threshold",
                format!("must be >= 0, got {merge_threshold}"),
            ));
        }
        if max_components == 0 {
            return Err(invalid("max_components", "must be >= 1"));
        }
        let gamma = match gate_probability {
            Some(p) => chi2_quantile(p, model.dim_z)?,
            None => f64::INFINITY,
        };
        let dx = model.dim_x;
        let intensity = match initial {
            Some(m) => {
                if m.dim() != dx {
                    return Err(shape_err(
                        "initial",
                        format!("a mixture of dimension {dx}"),
                        format!("dimension {}", m.dim()),
                    ));
                }
                m
            }
            None => GaussianMixture::from_parts_unchecked(dx, Vec::new(), Vec::new(), Vec::new()),
        };
        Ok(Self {
            model,
            prune_threshold,
            merge_threshold,
            max_components,
            gate_probability,
            gamma,
            intensity,
            pruned_weight: 0.0,
            work: ScanWork {
                a: GaussianMixture::empty(dx),
                b: GaussianMixture::empty(dx),
                update: UpdateWork::default(),
                merge: MergeWork::default(),
            },
        })
    }

    /// The model.
    pub fn model(&self) -> &PhdModel {
        &self.model
    }
    /// The χ² gate probability (None: no gating).
    pub fn gate_probability(&self) -> Option<f64> {
        self.gate_probability
    }
    /// The current intensity.
    pub fn intensity(&self) -> &GaussianMixture {
        &self.intensity
    }
    /// Replace the intensity (dimension checked).
    pub fn set_intensity(&mut self, mix: GaussianMixture) -> Result<()> {
        if mix.dim() != self.model.dim_x {
            return Err(shape_err(
                "intensity",
                format!("a mixture of dimension {}", self.model.dim_x),
                format!("dimension {}", mix.dim()),
            ));
        }
        self.intensity = mix;
        Ok(())
    }
    /// Expected number of targets `Σ w`.
    pub fn cardinality(&self) -> f64 {
        self.intensity.total_weight()
    }
    /// Weight dropped by the last reduction (pruning and capping; never redistributed).
    pub fn pruned_weight(&self) -> f64 {
        self.pruned_weight
    }
    /// Prediction step.
    pub fn predict(&mut self) -> Result<()> {
        predict_into(&self.intensity, &self.model, None, &mut self.work.a)?;
        core::mem::swap(&mut self.intensity, &mut self.work.a);
        Ok(())
    }
    /// Prediction step with a known input per component (see [`predict_with_input`]).
    pub fn predict_with_input(&mut self, offsets: &[f64]) -> Result<()> {
        predict_into(
            &self.intensity,
            &self.model,
            Some(offsets),
            &mut self.work.a,
        )?;
        core::mem::swap(&mut self.intensity, &mut self.work.a);
        Ok(())
    }
    /// Update with `z` (M·dz); with `reduce`, prune (fused), merge and cap.
    pub fn update(&mut self, z: &[f64], clutter: Clutter<'_>, reduce: bool) -> Result<()> {
        let pruned = update_terms(
            &self.intensity,
            &self.model,
            z,
            clutter,
            reduce.then_some(self.prune_threshold),
            self.gamma,
            &mut self.work.update,
        )?;
        self.finish_update(reduce, pruned)
    }
    /// The update's terms in `work.update` into the intensity: with `reduce`, merged straight
    /// from the terms and capped (`pruned`: the weight the fused pruning dropped); without, as
    /// they are. Fails only before the intensity is written.
    pub(super) fn finish_update(&mut self, reduce: bool, pruned: f64) -> Result<()> {
        let w = &mut self.work;
        if reduce {
            // merge straight from the update's terms: no covariance copied
            let (pred, up) = (&self.intensity, &w.update);
            let (j, dd) = (pred.n_components(), pred.dim() * pred.dim());
            let pp = pred.covs();
            let view = MergeView {
                d: pred.dim(),
                w: &up.w,
                m: &up.mean,
                cid: Some(&up.cid),
                n_cov: 2 * j,
                cov: |c: usize| {
                    if c < j {
                        &pp[c * dd..(c + 1) * dd]
                    } else {
                        up.prep.post(c - j)
                    }
                },
            };
            merge_view(&view, self.merge_threshold, &mut w.merge, &mut w.b)?;
            let dropped = if w.b.n_components() > self.max_components {
                cap_into(
                    &w.b,
                    self.max_components,
                    &mut w.merge.order,
                    &mut self.intensity,
                )
            } else {
                core::mem::swap(&mut self.intensity, &mut w.b);
                0.0
            };
            self.pruned_weight = pruned + dropped;
        } else {
            materialize(&self.intensity, &w.update, &mut w.a);
            core::mem::swap(&mut self.intensity, &mut w.a);
        }
        Ok(())
    }
    /// Prune, merge and cap the current intensity.
    pub fn reduce(&mut self) -> Result<()> {
        let (m, dropped) = reduce(
            &self.intensity,
            self.prune_threshold,
            self.merge_threshold,
            self.max_components,
        )?;
        self.intensity = m;
        self.pruned_weight = dropped;
        Ok(())
    }
    /// Predict then update (with reduction). Atomic: a step that fails (bad measurements,
    /// clutter of the wrong length, a numerical failure) leaves the intensity as it was.
    pub fn step(&mut self, z: &[f64], clutter: Clutter<'_>) -> Result<()> {
        predict_into(&self.intensity, &self.model, None, &mut self.work.a)?;
        // the prior waits in `work.a`: an update with reduction writes only `work.b`, the
        // update and merge scratch and, after its last fallible call, the intensity
        core::mem::swap(&mut self.intensity, &mut self.work.a);
        let r = self.update(z, clutter, true);
        if r.is_err() {
            core::mem::swap(&mut self.intensity, &mut self.work.a);
        }
        r
    }
    /// State estimate (see [`extract`]).
    pub fn extract(&self) -> Vec<f64> {
        extract(&self.intensity)
    }
}
