//! Pruning, capping, reduction and extraction of a GM-PHD intensity.

use super::*;

/// Keep the components with `w > threshold`; returns the mixture and the dropped weight
/// (not redistributed).
pub fn prune(mix: &GaussianMixture, threshold: f64) -> Result<(GaussianMixture, f64)> {
    if !(threshold.is_finite() && threshold >= 0.0) {
        return Err(invalid(
            "prune_threshold",
            format!("must be finite and >= 0, got {threshold}"),
        ));
    }
    let keep: Vec<usize> = (0..mix.n_components())
        .filter(|&i| mix.weights()[i] > threshold)
        .collect();
    let dropped: f64 = (0..mix.n_components())
        .filter(|&i| mix.weights()[i] <= threshold)
        .map(|i| mix.weights()[i])
        .sum();
    Ok((select(mix, &keep), dropped))
}

pub(super) fn select(mix: &GaussianMixture, idx: &[usize]) -> GaussianMixture {
    let d = mix.dim();
    let dd = d * d;
    let mut w = Vec::with_capacity(idx.len());
    let mut m = Vec::with_capacity(idx.len() * d);
    let mut p = Vec::with_capacity(idx.len() * dd);
    for &i in idx {
        w.push(mix.weights()[i]);
        m.extend_from_slice(mix.mean(i));
        p.extend_from_slice(mix.cov(i));
    }
    GaussianMixture::from_parts_unchecked(d, w, m, p)
}

/// Keep the `max_components` heaviest components (sorted by weight, descending, stable), or the
/// mixture unchanged if it has no more; returns the dropped weight.
pub fn cap(mix: &GaussianMixture, max_components: usize) -> (GaussianMixture, f64) {
    if mix.n_components() <= max_components {
        return (mix.clone(), 0.0);
    }
    let mut out = GaussianMixture::empty(mix.dim());
    let dropped = cap_into(mix, max_components, &mut Vec::new(), &mut out);
    (out, dropped)
}

/// [`cap`] of a mixture with more than `max_components` components into `out` (storage reused);
/// `order` is scratch. Returns the dropped weight.
pub(super) fn cap_into(
    mix: &GaussianMixture,
    max_components: usize,
    order: &mut Vec<usize>,
    out: &mut GaussianMixture,
) -> f64 {
    let n = mix.n_components();
    let wts = mix.weights();
    heaviest_first(wts, &mut Vec::new(), order);
    let dropped = order[max_components.min(n)..].iter().map(|&i| wts[i]).sum();
    let d = mix.dim();
    let (dim, w, m, p) = out.parts_mut();
    *dim = d;
    w.clear();
    m.clear();
    p.clear();
    for &i in &order[..max_components.min(n)] {
        w.push(wts[i]);
        m.extend_from_slice(mix.mean(i));
        p.extend_from_slice(mix.cov(i));
    }
    dropped
}

/// Prune, merge, cap; returns the mixture and the weight dropped by pruning and capping.
pub fn reduce(
    mix: &GaussianMixture,
    prune_threshold: f64,
    merge_threshold: f64,
    max_components: usize,
) -> Result<(GaussianMixture, f64)> {
    let (p, d1) = prune(mix, prune_threshold)?;
    let m = merge(&p, merge_threshold)?;
    let (c, d2) = cap(&m, max_components);
    Ok((c, d1 + d2))
}

/// The most copies of one component's mean that [`extract`] reports. A component carries the
/// expected number of targets near its mean; a weight in the thousands is a diffuse or
/// mis-specified intensity rather than that many co-located targets, and repeating its mean
/// 10¹⁰ times would only exhaust memory.
pub const EXTRACT_MAX_COPIES: usize = 1024;

/// Multi-target state estimate: `floor(w + 0.5)` copies (at most [`EXTRACT_MAX_COPIES`]) of the
/// mean of each component with `w > 0.5`, in component order (n·d values).
pub fn extract(mix: &GaussianMixture) -> Vec<f64> {
    let mut out = Vec::new();
    for i in 0..mix.n_components() {
        let w = mix.weights()[i];
        if w > 0.5 {
            let copies = (floor(w + 0.5) as usize).min(EXTRACT_MAX_COPIES);
            for _ in 0..copies {
                out.extend_from_slice(mix.mean(i));
            }
        }
    }
    out
}
