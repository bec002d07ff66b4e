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

use super::xf::Xf;
use super::*;
use alloc::vec;

/// Largest `max_cardinality` accepted (the distribution is dense: the update costs
/// O(max_cardinality · M) and O(M²) extended-range operations).
pub const MAX_CARDINALITY_LIMIT: usize = 1 << 22;

/// `ln k!` for k = 0..=n.
fn ln_factorials(n: usize) -> Vec<f64> {
    let mut t = Vec::with_capacity(n + 1);
    let mut acc = 0.0;
    t.push(0.0);
    for k in 1..=n {
        acc += ln(k as f64);
        t.push(acc);
    }
    t
}

/// The Poisson distribution of `mean` at 0..=n_max (exact zeros where it underflows); not
/// renormalized.
pub fn poisson_pmf(mean: f64, n_max: usize) -> Result<Vec<f64>> {
    if !(mean.is_finite() && mean >= 0.0) {
        return Err(invalid(
            "mean",
            format!("must be finite and >= 0, got {mean}"),
        ));
    }
    let mut p = Vec::with_capacity(n_max + 1);
    if mean == 0.0 {
        p.push(1.0);
        p.resize(n_max + 1, 0.0);
        return Ok(p);
    }
    let (lm, mut lf) = (ln(mean), 0.0);
    for k in 0..=n_max {
        if k > 0 {
            lf += ln(k as f64);
        }
        p.push(exp(-mean + k as f64 * lm - lf));
    }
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

fn normalized(mut p: Vec<f64>, what: &str) -> Result<Vec<f64>> {
    let s: f64 = p.iter().sum();
    if !(s > 0.0 && s.is_finite()) {
        return Err(invalid(
            "max_cardinality",
            format!(
                "{what} has no mass at or below max_cardinality = {} (raise it)",
                p.len() - 1
            ),
        ));
    }
    for v in &mut p {
        *v /= s;
    }
    Ok(p)
}

/// `pmf ⊛ Poisson(mean)`, truncated at the same length and renormalized.
pub fn convolve_poisson(pmf: &[f64], mean: f64) -> Result<Vec<f64>> {
    let n = pmf.len().saturating_sub(1);
    let pois = poisson_pmf(mean, n)?;
    let mut out = vec![0.0; n + 1];
    for (k, &pk) in pmf.iter().enumerate() {
        if pk == 0.0 {
            continue;
        }
        for (i, &b) in pois[..=n - k].iter().enumerate() {
            if b == 0.0 && i as f64 > mean {
                break;
            }
            out[k + i] += pk * b;
        }
    }
    normalized(out, "the cardinality with the births")
}

/// The CPHD's predicted cardinality: survivors thinned binomially with `p_survival`, then
/// Poisson births of mean `birth_mean` (truncated at the same length, renormalized).
pub fn predict_cardinality(pmf: &[f64], p_survival: f64, birth_mean: f64) -> Result<Vec<f64>> {
    check_prob("p_survival", p_survival)?;
    let n = pmf.len().saturating_sub(1);
    let mut thinned = vec![0.0; n + 1];
    if p_survival == 1.0 {
        thinned.copy_from_slice(pmf);
    } else if p_survival == 0.0 {
        thinned[0] = pmf.iter().sum();
    } else {
        let lf = ln_factorials(n);
        let (lp, lq) = (ln(p_survival), ln(1.0 - p_survival));
        let r = p_survival / (1.0 - p_survival);
        for (l, &pl) in pmf.iter().enumerate() {
            if pl == 0.0 {
                continue;
            }
            // from the mode outwards by the ratios of consecutive binomial terms
            let k0 = (floor((l as f64 + 1.0) * p_survival) as usize).min(l);
            let b0 = exp(lf[l] - lf[k0] - lf[l - k0] + k0 as f64 * lp + (l - k0) as f64 * lq);
            thinned[k0] += pl * b0;
            let mut b = b0;
            for k in k0..l {
                b *= (l - k) as f64 / (k + 1) as f64 * r;
                if b == 0.0 {
                    break;
                }
                thinned[k + 1] += pl * b;
            }
            let mut b = b0;
            for k in (1..=k0).rev() {
                b *= k as f64 / (l - k + 1) as f64 / r;
                if b == 0.0 {
                    break;
                }
                thinned[k - 1] += pl * b;
            }
        }
    }
    if birth_mean == 0.0 {
        return normalized(thinned, "the predicted cardinality");
    }
    convolve_poisson(&thinned, birth_mean)
}

/// The mean of the Poisson births of a prediction from an intensity of total weight `w_prior`:
/// the birth intensity's weight plus the spawned weight (spawned targets are counted as Poisson
/// births of their mean: the CPHD has no exact spawning model).
fn birth_mean(model: &PhdModel, w_prior: f64) -> f64 {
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

/// The scalar part of the update: the updated cardinality, the missed-detection terms' scale
/// and each measurement's log weight offset.
struct Scalars {
    pmf: Vec<f64>,
    /// missed-detection weight of component i = (1 − p_d) · missed · w_i
    missed: f64,
    /// detection weight of pair (i, l) = exp(ln(p_d w_i g_il) + det[l]) (−∞: weight 0)
    det: Vec<f64>,
}

/// [`Scalars`] from the predicted cardinality `pmf` (N + 1), `ln_xi[l] = ln ξ_l` (−∞ for
/// ξ_l = 0), `ln_lk[l] = ln(λ/κ_l)`, `ln λ`, `q = 1 − p_d`, the predicted total weight `w`, and
/// `need[l]` (measurement l has detection terms). See `docs/phd.md` for the equations and the
/// stable leave-one-out elementary symmetric functions.
fn scalars(
    pmf: &[f64],
    ln_xi: &[f64],
    ln_lk: &[f64],
    ln_lambda: f64,
    q: f64,
    w: f64,
    need: &[bool],
) -> Result<Scalars> {
    let m = ln_xi.len();
    let n = pmf.len() - 1;
    let xi: Vec<Xf> = ln_xi.iter().map(|&l| Xf::from_ln(l)).collect();
    let e = esf(&xi);
    // C_K(k) = k!·Poisson(k; λ) = e^{−λ} λ^k; the common e^{−λ} cancels and is left out
    let ck = |k: usize| Xf::from_ln(k as f64 * ln_lambda);
    let kmax = m.min(n);
    let y0: Vec<Xf> = (0..=kmax).map(|j| ck(m - j).mul(e[j])).collect();
    // D[k] = Σ_n π(n) n!/(n−k)! q^{n−k} (k = 0..=kmax+1) and Υ0(n)π(n)
    let mut d = vec![Xf::ZERO; kmax + 2];
    let mut ups = vec![Xf::ZERO; n + 1];
    let lf = ln_factorials(n);
    if q > 0.0 {
        // n!/(n−j)! q^{n−j} = (n! qⁿ) · (q^{−j}) · 1/(n−j)!: with A_n = π(n) n! qⁿ,
        // B_j = Y0_j q^{−j} and C_k = 1/k!,
        //   Υ0(n)π(n) = A_n Σ_j B_j C_{n−j},   D(k) = q^{−k} Σ_n A_n C_{n−k},
        // each a sum over one index of terms whose logs are sums of the three logs: those more
        // than TERM_RANGE below the largest of their sum are skipped (relative effect
        // < (N + 1)·e^{−TERM_RANGE}), so the extended-range products run only where they count
        let lq = ln(q);
        let a: Vec<Xf> = pmf
            .iter()
            .enumerate()
            .map(|(k, &p)| Xf::from_f64(p).mul(Xf::from_ln(lf[k] + k as f64 * lq)))
            .collect();
        let b: Vec<Xf> = (0..=kmax)
            .map(|j| y0[j].mul(Xf::from_ln(-(j as f64) * lq)))
            .collect();
        let c: Vec<Xf> = lf.iter().map(|&l| Xf::from_ln(-l)).collect();
        let la: Vec<f64> = a.iter().map(|x| x.ln()).collect();
        let lb: Vec<f64> = b.iter().map(|x| x.ln()).collect();
        let mut t = Vec::with_capacity(n + 1);
        for nn in 0..=n {
            if a[nn].is_zero() {
                continue;
            }
            ups[nn] = a[nn].mul(windowed(
                0..=nn.min(kmax),
                |j| lb[j] - lf[nn - j],
                |j| b[j].mul(c[nn - j]),
                &mut t,
            ));
        }
        for (k, dk) in d.iter_mut().enumerate().take(kmax.min(n) + 2) {
            if k > n {
                break;
            }
            *dk = windowed(k..=n, |i| la[i] - lf[i - k], |i| a[i].mul(c[i - k]), &mut t)
                .mul(Xf::from_ln(-(k as f64) * lq));
        }
    } else {
        // p_d = 1: only j = n has q^{n−j} ≠ 0
        for (nn, &pn) in pmf.iter().enumerate() {
            if pn == 0.0 || nn > kmax + 1 {
                continue;
            }
            let p = Xf::from_f64(pn);
            let g = Xf::from_ln(lf[nn]);
            d[nn] = p.mul(g);
            if nn <= kmax {
                ups[nn] = y0[nn].mul(g).mul(p);
            }
        }
    }
    let z0 = ups.iter().fold(Xf::ZERO, |a, &u| a.add(u));
    if z0.is_zero() {
        return Err(invalid(
            "Z",
            "has zero likelihood under the predicted cardinality (p_detection = 1 with more \
             targets than measurements, or max_cardinality too small)",
        ));
    }
    let z1 = (0..=kmax.min(n.saturating_sub(1)))
        .filter(|&j| n >= 1 && j < n)
        .fold(Xf::ZERO, |a, j| a.add(y0[j].mul(d[j + 1])));
    let upd: Vec<f64> = ups.iter().map(|u| u.div(z0).to_f64()).collect();
    let missed = if w > 0.0 {
        z1.div(z0).to_f64() / w
    } else {
        0.0
    };
    // leave-one-out: e_j(ξ without ξ_l) for the measurements with detection terms
    let jmax = if m == 0 || n == 0 {
        0
    } else {
        (m - 1).min(n - 1)
    };
    let c: Vec<Xf> = if m == 0 || n == 0 {
        Vec::new()
    } else {
        (0..=jmax).map(|j| ck(m - 1 - j).mul(d[j + 1])).collect()
    };
    let (ln_z0, ln_w) = (z0.ln(), ln(w));
    let mut det = vec![f64::NEG_INFINITY; m];
    let mut f = vec![Xf::ZERO; m.max(1)];
    // β_l = Σ_j c_j F_j with F = e(ξ∖ξ_l): each term is within a factor 2 of
    // U_j = c_j min(E_j, E_{j+1}/ξ_l) (see `esf_without_range`), so only the degrees whose U_j is
    // within TERM_RANGE of the largest are computed
    let ln_c: Vec<f64> = c.iter().map(|v| v.ln()).collect();
    let ln_e: Vec<f64> = e.iter().map(|v| v.ln()).collect();
    for l in 0..m {
        let x = xi[l];
        if !need[l] || x.is_zero() || w <= 0.0 || c.is_empty() {
            continue;
        }
        let lx = x.ln();
        let ln_u = |j: usize| ln_c[j] + ln_e[j].min(ln_e[j + 1] - lx);
        let top = (0..=jmax).fold(f64::NEG_INFINITY, |a, j| a.max(ln_u(j)));
        if top == f64::NEG_INFINITY {
            continue;
        }
        let cut = top - TERM_RANGE;
        let lo = (0..=jmax).find(|&j| ln_u(j) >= cut).unwrap_or(0);
        let hi = (0..=jmax).rev().find(|&j| ln_u(j) >= cut).unwrap_or(jmax);
        esf_without_range(&e, x, lo, hi, &mut f);
        let beta = (lo..=hi).fold(Xf::ZERO, |a, j| a.add(c[j].mul(f[j])));
        if !beta.is_zero() {
            det[l] = ln_lk[l] + beta.ln() - ln_z0 - ln_w;
        }
    }
    Ok(Scalars {
        pmf: upd,
        missed,
        det,
    })
}

/// Logs below the largest term of a sum by more than this are skipped (e^−50 ≈ 2·10⁻²²).
const TERM_RANGE: f64 = 50.0;

/// `Σ_{i ∈ range} value(i)` over the terms whose log (`log(i)`) is within [`TERM_RANGE`] of the
/// largest; `t` is scratch. Only those terms' values are computed.
fn windowed(
    range: core::ops::RangeInclusive<usize>,
    log: impl Fn(usize) -> f64,
    value: impl Fn(usize) -> Xf,
    t: &mut Vec<f64>,
) -> Xf {
    t.clear();
    t.extend(range.clone().map(log));
    let mx = t.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b));
    if mx == f64::NEG_INFINITY {
        return Xf::ZERO;
    }
    let cut = mx - TERM_RANGE;
    let mut acc = Xf::ZERO;
    for (i, &l) in range.zip(t.iter()) {
        if l >= cut {
            acc = acc.add(value(i));
        }
    }
    acc
}

/// The elementary symmetric functions `e_0..e_M` of `x` (M values ≥ 0), by the recursion
/// `e_j ← e_j + x_l e_{j−1}` over l: sums of non-negative terms, no cancellation.
pub(super) fn esf(x: &[Xf]) -> Vec<Xf> {
    let mut e = vec![Xf::ZERO; x.len() + 1];
    e[0] = Xf::ONE;
    let mut deg = 0;
    for x in x.iter().filter(|x| !x.is_zero()) {
        deg += 1;
        for j in (1..=deg).rev() {
            e[j] = e[j].add(x.mul(e[j - 1]));
        }
    }
    e
}

/// The elementary symmetric functions of the values of [`esf`]'s `e` without one value `x > 0`
/// (`f`, M entries, degrees 0..M−1), in O(M) from `E(t) = (1 + x t) F(t)`: forward
/// `F_j = E_j − x F_{j−1}` while that subtraction loses less than half of `E_j`, then backward
/// `F_{j−1} = (E_j − F_j)/x` from `F_{M−1} = E_M/x`. Each direction runs where it is stable:
/// the ratio `F_j/E_j = 1/(1 + x F_{j−1}/F_j)` decreases in j (the `F_j` are log-concave,
/// Newton's inequalities), so the forward error factor `x F_{j−1}/F_j` is below 1 up to the
/// switch and the backward one, its inverse, beyond it. (Forward alone, the textbook
/// deconvolution, amplifies rounding by `x F_{j−1}/F_j` per step and fails for large ξ.)
#[cfg(test)]
pub(super) fn esf_without(e: &[Xf], x: Xf, f: &mut [Xf]) {
    let m = e.len() - 1;
    f[0] = Xf::ONE;
    let mut jstar = m;
    for j in 1..m {
        let t = e[j].sub(x.mul(f[j - 1]));
        if t.lt(e[j].half()) {
            jstar = j;
            break;
        }
        f[j] = t;
    }
    if jstar < m {
        let inv = Xf::ONE.div(x);
        f[m - 1] = e[m].mul(inv);
        for j in (jstar + 1..m).rev() {
            f[j - 1] = e[j].sub(f[j]).mul(inv);
        }
    }
}

/// [`esf_without`] on the degrees `a..=b` (at least; `b < M`) only, at the cost of the steps
/// that reach them: backward from `F_{M−1} = E_M/x` while each step is stable (`F_j ≤ E_j/2`),
/// then, if it stopped above `a`, forward from `F_0 = 1` up to where it stopped (stable there:
/// `F_j/E_j` decreases in j). For a measurement close to a target (ξ large) the backward steps
/// alone reach the degrees near the number of detections, where the cardinality sums have their
/// weight. The bounds `F_j ≤ E_j` and `x F_{j−1} ≤ E_j`, and `F_j ≥ E_j/2` below the switch,
/// `x F_{j−1} ≥ E_j/2` beyond it, put every `F_j` within a factor 2 of `min(E_j, E_{j+1}/x)`,
/// which is how the caller picks `a..=b`.
pub(super) fn esf_without_range(e: &[Xf], x: Xf, a: usize, b: usize, f: &mut [Xf]) {
    let m = e.len() - 1;
    let inv = Xf::ONE.div(x);
    f[m - 1] = e[m].mul(inv);
    let mut lo = m - 1;
    while lo > a {
        if e[lo].half().lt(f[lo]) {
            break;
        }
        f[lo - 1] = e[lo].sub(f[lo]).mul(inv);
        lo -= 1;
    }
    if lo > a {
        f[0] = Xf::ONE;
        for j in 1..=b.min(lo - 1) {
            f[j] = e[j].sub(x.mul(f[j - 1]));
        }
    }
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

fn check_clutter_rate(clutter_rate: f64) -> Result<()> {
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
    pmf_out: &mut Vec<f64>,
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
    let mut ln_xi = Vec::with_capacity(m);
    let mut ln_lk = Vec::with_capacity(m);
    let mut need = Vec::with_capacity(m);
    for l in 0..m {
        let lk = ln_lambda - ln(kappa(l));
        let p = work.pairs.of(l);
        let mx = p.iter().fold(f64::NEG_INFINITY, |a, t| a.max(t.1));
        let lse = if mx == f64::NEG_INFINITY {
            f64::NEG_INFINITY
        } else {
            mx + ln(p.iter().map(|t| exp(t.1 - mx)).sum::<f64>())
        };
        ln_lk.push(lk);
        ln_xi.push(if w > 0.0 && lse > f64::NEG_INFINITY {
            lk - ln_w + lse
        } else {
            f64::NEG_INFINITY
        });
        need.push(!p.is_empty());
    }
    let q = 1.0 - model.p_detection;
    let sc = scalars(pmf, &ln_xi, &ln_lk, ln_lambda, q, w, &need)?;
    let det = &sc.det;
    work.pairs
        .finalize_with(&|l, p| finalize_offset(p, det[l], prune_threshold));
    let pruned = assemble_terms(pred, model, z, sc.missed, prune_threshold, work)?;
    *pmf_out = sc.pmf;
    Ok(pruned)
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
    let mut card = Vec::new();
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
        cardinality: card,
        pruned_weight,
    })
}

/// The MAP cardinality: the first n of largest probability.
pub fn map_cardinality(pmf: &[f64]) -> usize {
    let mut best = 0;
    for (n, &p) in pmf.iter().enumerate() {
        if p > pmf[best] {
            best = n;
        }
    }
    best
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
    spare: Vec<f64>,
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
            None => normalized(poisson_pmf(w0, max_cardinality)?, "the initial cardinality")?,
        };
        Ok(Self {
            phd,
            clutter_rate,
            cardinality,
            spare: Vec::new(),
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

    fn predicted_cardinality(&self) -> Result<Vec<f64>> {
        predict_cardinality(
            &self.cardinality,
            self.phd.model.p_survival,
            birth_mean(&self.phd.model, self.phd.cardinality()),
        )
    }

    /// Prediction step (intensity and cardinality).
    pub fn predict(&mut self) -> Result<()> {
        let card = self.predicted_cardinality()?;
        self.phd.predict()?;
        self.cardinality = card;
        Ok(())
    }
    /// Prediction step with a known input per component (see [`predict_with_input`]).
    pub fn predict_with_input(&mut self, offsets: &[f64]) -> Result<()> {
        let card = self.predicted_cardinality()?;
        self.phd.predict_with_input(offsets)?;
        self.cardinality = card;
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
            &mut self.spare,
        )?;
        p.finish_update(reduce, pruned)?;
        core::mem::swap(&mut self.cardinality, &mut self.spare);
        Ok(())
    }
    /// Prune, merge and cap the current intensity.
    pub fn reduce(&mut self) -> Result<()> {
        self.phd.reduce()
    }
    /// Predict then update (with reduction). Atomic: a step that fails leaves the intensity and
    /// the cardinality as they were.
    pub fn step(&mut self, z: &[f64], clutter: Clutter<'_>) -> Result<()> {
        let card = self.predicted_cardinality()?;
        let p = &mut self.phd;
        predict_into(&p.intensity, &p.model, None, &mut p.work.a)?;
        core::mem::swap(&mut p.intensity, &mut p.work.a);
        let saved = core::mem::replace(&mut self.cardinality, card);
        let r = self.update(z, clutter, true);
        if r.is_err() {
            core::mem::swap(&mut self.phd.intensity, &mut self.phd.work.a);
            self.cardinality = saved;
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
        let card = convolve_poisson(&self.cardinality, births.total_weight())?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::Lcg;

    fn rel(a: Xf, b: Xf) -> f64 {
        if a.is_zero() && b.is_zero() {
            return 0.0;
        }
        (a.ln() - b.ln()).abs()
    }

    #[test]
    fn leave_one_out_matches_recomputation_over_wide_ranges() {
        let mut rng = Lcg(7);
        for trial in 0..40 {
            let m = 1 + trial % 37;
            // log10 of the values from −300 to 300 (measurements far from and close to
            // targets in a huge volume), some exact zeros
            let x: Vec<Xf> = (0..m)
                .map(|_| {
                    if rng.next() < 0.1 {
                        Xf::ZERO
                    } else {
                        Xf::from_ln((600.0 * rng.next() - 300.0) * core::f64::consts::LN_10)
                    }
                })
                .collect();
            let e = esf(&x);
            let mut f = vec![Xf::ZERO; m];
            for l in 0..m {
                if x[l].is_zero() {
                    continue;
                }
                esf_without(&e, x[l], &mut f);
                let mut rest = x.clone();
                rest.remove(l);
                let direct = esf(&rest);
                let (a, b) = ((l * 7) % m, m - 1 - (l * 3) % m);
                let (a, b) = (a.min(b), a.max(b));
                let mut g = vec![Xf::ZERO; m];
                esf_without_range(&e, x[l], a, b, &mut g);
                for j in a..=b {
                    assert!(
                        rel(g[j], direct[j]) < 1e-12 || (direct[j].is_zero() && g[j].is_zero()),
                        "range {a}..={b}, m = {m}, l = {l}, j = {j}"
                    );
                }
                for j in 0..m {
                    // each F_j to a few ulps of the largest term it sums (relative 1e-12)
                    assert!(
                        rel(f[j], direct[j]) < 1e-12 || (direct[j].is_zero() && f[j].is_zero()),
                        "m = {m}, l = {l}, j = {j}: {:?} vs {:?}",
                        f[j].ln(),
                        direct[j].ln()
                    );
                }
            }
        }
    }

    #[test]
    fn predicted_cardinality_is_the_binomial_poisson_convolution() {
        let pmf = [0.1, 0.2, 0.3, 0.25, 0.15, 0.0];
        let (ps, mu) = (0.8, 0.7);
        let got = predict_cardinality(&pmf, ps, mu).unwrap();
        let fact = |n: usize| (1..=n).map(|k| k as f64).product::<f64>();
        let binom = |l: usize, k: usize| fact(l) / (fact(k) * fact(l - k));
        let mut want = [0.0; 6];
        for (n, w) in want.iter_mut().enumerate() {
            for k in 0..=n {
                let pois = (-mu).exp() * mu.powi((n - k) as i32) / fact(n - k);
                let thin: f64 = (k..6)
                    .map(|l| {
                        binom(l, k) * ps.powi(k as i32) * (1.0 - ps).powi((l - k) as i32) * pmf[l]
                    })
                    .sum();
                *w += pois * thin;
            }
        }
        let s: f64 = want.iter().sum();
        for n in 0..6 {
            assert!(
                (got[n] - want[n] / s).abs() < 1e-15,
                "{n}: {} vs {}",
                got[n],
                want[n] / s
            );
        }
    }

    #[test]
    fn refusals_name_the_argument() {
        let e = check_cardinality("initial_cardinality", &[0.5, 0.4]).unwrap_err();
        assert!(e.to_string().contains("initial_cardinality"), "{e}");
        let e = check_cardinality("cardinality", &[0.5, f64::NAN]).unwrap_err();
        assert!(e.to_string().contains("cardinality"), "{e}");
        let e = check_clutter_rate(0.0).unwrap_err();
        assert!(e.to_string().contains("clutter_rate"), "{e}");
        // all the mass above max_cardinality after the births
        let e = predict_cardinality(&[1.0, 0.0], 1.0, 1e4).unwrap_err();
        assert!(e.to_string().contains("max_cardinality"), "{e}");
    }
}
