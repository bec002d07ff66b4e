//! The GM-PHD update: missed-detection and detection terms, optionally pruned as they are formed.

use super::*;

/// Options of one update.
#[derive(Debug, Clone, Copy, Default)]
pub struct UpdateOptions {
    /// χ² gate probability (None: no gating)
    pub gate_probability: Option<f64>,
    /// drop components with weight ≤ this while updating (fused pruning); None keeps all
    pub prune_threshold: Option<f64>,
}

/// The result of an update.
#[derive(Debug, Clone)]
pub struct Updated {
    /// the posterior intensity
    pub intensity: GaussianMixture,
    /// weight dropped by fused pruning (0 without it)
    pub pruned_weight: f64,
}

/// The GM-PHD update of the predicted intensity with the measurements `z` (M·dz, row-major).
pub fn update(
    pred: &GaussianMixture,
    model: &PhdModel,
    z: &[f64],
    clutter: Clutter<'_>,
    opts: UpdateOptions,
) -> Result<Updated> {
    let gamma = match opts.gate_probability {
        None => f64::INFINITY,
        Some(pg) => chi2_quantile(pg, model.dim_z)?,
    };
    let mut work = UpdateWork::default();
    let pruned_weight = update_terms(
        pred,
        model,
        z,
        clutter,
        opts.prune_threshold,
        gamma,
        &mut work,
    )?;
    let mut intensity = GaussianMixture::empty(model.dim_x);
    materialize(pred, &work, &mut intensity);
    Ok(Updated {
        intensity,
        pruned_weight,
    })
}

/// Scratch of one update, kept between a filter's scans.
#[derive(Debug, Clone, Default)]
pub(super) struct UpdateWork {
    pub(super) prep: Prepared,
    pub(super) pairs: PairSet,
    pub(super) src: Vec<(u32, u32)>,
    pub(super) w: Vec<f64>,
    pub(super) mean: Vec<f64>,
    pub(super) cid: Vec<u32>,
}

/// The update's components into `work`: weights `w`, means `mean` and covariance ids `cid`
/// (i: predicted component i's covariance, for its missed-detection term; J + i: its updated
/// covariance, for its detection terms) — without copying a covariance. Returns the pruned weight.
pub(super) fn update_terms(
    pred: &GaussianMixture,
    model: &PhdModel,
    z: &[f64],
    clutter: Clutter<'_>,
    prune_threshold: Option<f64>,
    gamma: f64,
    work: &mut UpdateWork,
) -> Result<f64> {
    check_update(pred, model, z, clutter, prune_threshold, gamma)?;
    gather_pairs(pred, model, z, clutter, prune_threshold, gamma, true, work)?;
    assemble_terms(pred, model, z, 1.0, prune_threshold, work)
}

/// The arguments of an update checked: shapes, finite values, κ ≥ 0, the prune threshold and
/// (without a gate) the memory of the J·M detection terms.
pub(super) fn check_update(
    pred: &GaussianMixture,
    model: &PhdModel,
    z: &[f64],
    clutter: Clutter<'_>,
    prune_threshold: Option<f64>,
    gamma: f64,
) -> Result<()> {
    let (dx, dz) = (model.dim_x, model.dim_z);
    if pred.dim() != dx {
        return Err(shape_err(
            "intensity",
            format!("a mixture of dimension {dx}"),
            format!("dimension {}", pred.dim()),
        ));
    }
    if !z.len().is_multiple_of(dz) {
        return Err(shape_err(
            "Z",
            format!("(M, {dz})"),
            format!("{} values", z.len()),
        ));
    }
    check_finite("Z", z)?;
    let m = z.len() / dz;
    if !gamma.is_finite() {
        // without a gate every (component, measurement) pair is a term: its weight, mean and
        // pair record (a gated update keeps only the pairs inside the gates)
        use crate::budget::{check_f64s, count};
        let what = "Z (the ungated update's J·M detection terms; a gate_probability bounds them)";
        check_f64s(count(&[pred.n_components(), m, dx + 4], what)?, what)?;
    }
    match clutter {
        Clutter::Constant(k) => {
            if !(k.is_finite() && k >= 0.0) {
                return Err(invalid(
                    "clutter_intensity",
                    format!("must be finite and >= 0, got {k}"),
                ));
            }
        }
        Clutter::PerMeasurement(k) => {
            if k.len() != m {
                return Err(shape_err(
                    "clutter",
                    format!("({m},)"),
                    format!("({},)", k.len()),
                ));
            }
            if let Some(i) = k.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
                return Err(invalid(
                    "clutter",
                    format!("must be finite and >= 0 (clutter[{i}] = {})", k[i]),
                ));
            }
        }
    }
    if let Some(t) = prune_threshold {
        if !(t.is_finite() && t >= 0.0) {
            return Err(invalid(
                "prune_threshold",
                format!("must be finite and >= 0, got {t}"),
            ));
        }
    }
    Ok(())
}

/// The update records of `pred` and its component–measurement pairs inside the gate into
/// `work.pairs`: with `normalize`, the PHD's weights (fused pruning at `prune_threshold`);
/// without, each pair's log numerator `ln(p_d w_i N(z_l; η_i, S_i))` and nothing pruned.
#[allow(clippy::too_many_arguments)]
pub(super) fn gather_pairs(
    pred: &GaussianMixture,
    model: &PhdModel,
    z: &[f64],
    clutter: Clutter<'_>,
    prune_threshold: Option<f64>,
    gamma: f64,
    normalize: bool,
    work: &mut UpdateWork,
) -> Result<()> {
    let dz = model.dim_z;
    let m = z.len() / dz;
    let j = pred.n_components();
    let UpdateWork { prep, pairs, .. } = work;
    prepare(pred, model, gamma, prep)?;
    let use_tree = gamma.is_finite() && j * m >= TREE_GATE_MIN_PAIRS;
    let kappa = move |l: usize| match clutter {
        Clutter::Constant(k) => k,
        Clutter::PerMeasurement(k) => k[l],
    };
    let pr = prune_threshold;
    match dz {
        1 => pairs.gather::<1>(prep, z, gamma, &kappa, pr, use_tree, normalize),
        2 => pairs.gather::<2>(prep, z, gamma, &kappa, pr, use_tree, normalize),
        3 => pairs.gather::<3>(prep, z, gamma, &kappa, pr, use_tree, normalize),
        _ => pairs.gather::<0>(prep, z, gamma, &kappa, pr, use_tree, normalize),
    }
    Ok(())
}

/// The update's components from the weighted pairs of [`gather_pairs`] into `work`: the
/// missed-detection terms (weight `(1 − p_d)·missed_scale·w_i`, pruned at `prune_threshold`),
/// then each measurement's detection terms with their Kalman-updated means. Returns the pruned
/// weight (the pairs' and the missed terms').
pub(super) fn assemble_terms(
    pred: &GaussianMixture,
    model: &PhdModel,
    z: &[f64],
    missed_scale: f64,
    prune_threshold: Option<f64>,
    work: &mut UpdateWork,
) -> Result<f64> {
    let (dx, dz) = (model.dim_x, model.dim_z);
    let j = pred.n_components();
    let UpdateWork {
        prep,
        pairs,
        src,
        w,
        mean,
        cid,
    } = work;
    let mut pruned_weight = 0.0;
    // missed detections
    let q = (1.0 - model.p_detection) * missed_scale;
    let (pw, pm) = (pred.weights(), pred.means());
    w.clear();
    mean.clear();
    cid.clear();
    for i in 0..j {
        let wi = q * pw[i];
        if let Some(t) = prune_threshold {
            if wi <= t {
                pruned_weight += wi;
                continue;
            }
        }
        w.push(wi);
        mean.extend_from_slice(&pm[i * dx..(i + 1) * dx]);
        cid.push(i as u32);
    }
    for d in &pairs.dropped {
        pruned_weight += d;
    }
    let n_missed = w.len();
    // detection terms, in (measurement, component) order
    src.clear();
    for l in 0..pairs.n_measurements() {
        for &(i, wi) in pairs.of(l) {
            w.push(wi);
            src.push((l as u32, i));
            cid.push((j + i as usize) as u32);
        }
    }
    mean.resize(w.len() * dx, 0.0);
    let (src, prep) = (&*src, &*prep);
    let fill = |first: usize, mc: &mut [f64]| -> Result<()> {
        for (k, mo) in mc.chunks_mut(dx).enumerate() {
            let (l, i) = src[first + k];
            let (l, i) = (l as usize, i as usize);
            let zl = &z[l * dz..(l + 1) * dz];
            let eta = prep.eta(i);
            let g = prep.gain(i);
            for a in 0..dx {
                let mut s = pm[i * dx + a];
                for b in 0..dz {
                    s += g[a * dz + b] * (zl[b] - eta[b]);
                }
                mo[a] = s;
            }
        }
        Ok(())
    };
    for_chunks1(&mut mean[n_missed * dx..], dx, src.len() * dx * dz, fill)?;
    Ok(pruned_weight)
}

/// The updated intensity of [`update_terms`] as a mixture in `out` (storage reused): the
/// covariances copied from their ids.
pub(super) fn materialize(pred: &GaussianMixture, work: &UpdateWork, out: &mut GaussianMixture) {
    let dx = pred.dim();
    let dd = dx * dx;
    let j = pred.n_components();
    let pp = pred.covs();
    let (dim, w, m, p) = out.parts_mut();
    *dim = dx;
    w.clear();
    w.extend_from_slice(&work.w);
    m.clear();
    m.extend_from_slice(&work.mean);
    p.clear();
    for &c in &work.cid {
        let c = c as usize;
        p.extend_from_slice(if c < j {
            &pp[c * dd..(c + 1) * dd]
        } else {
            work.prep.post(c - j)
        });
    }
}
