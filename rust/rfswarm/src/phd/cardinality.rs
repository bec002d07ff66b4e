//! The CPHD's cardinality arithmetic on caller-owned buffers ([`CardWork`]): the prediction
//! (binomial survival, Poisson births) and the update's scalars (the elementary symmetric
//! functions, their leave-one-out forms, `Υ0`, `Υ1`). Shared by [`GmCphdFilter`] and the
//! fixed-capacity on-board observer: with the buffers sized once ([`CardWork::with_capacity`])
//! nothing here allocates. Equations and numerics: `docs/phd.md`, "Cardinalized PHD".

use super::xf::Xf;
use super::*;

/// Why the cardinality arithmetic could not proceed (the callers word the error).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum CardFault {
    /// the measurements have zero likelihood under the predicted cardinality
    ZeroLikelihood,
    /// no mass at or below the largest cardinality
    NoMass,
}

/// Buffers of the cardinality arithmetic, kept between scans. `pmf`, `det` and `missed` are the
/// outputs of [`CardWork::update_scalars`].
#[derive(Debug, Clone, Default)]
pub(crate) struct CardWork {
    lf: Vec<f64>,
    xi: Vec<Xf>,
    e: Vec<Xf>,
    y0: Vec<Xf>,
    d: Vec<Xf>,
    ups: Vec<Xf>,
    a: Vec<Xf>,
    b: Vec<Xf>,
    cinv: Vec<Xf>,
    la: Vec<f64>,
    lb: Vec<f64>,
    t: Vec<f64>,
    c: Vec<Xf>,
    ln_c: Vec<f64>,
    ln_e: Vec<f64>,
    f: Vec<Xf>,
    thinned: Vec<f64>,
    pois: Vec<f64>,
    /// per measurement: `ln ξ_l`, `ln(λ/κ_l)`, has detection terms
    pub(crate) ln_xi: Vec<f64>,
    pub(crate) ln_lk: Vec<f64>,
    pub(crate) need: Vec<bool>,
    /// the updated cardinality distribution
    pub(crate) pmf: Vec<f64>,
    /// detection weight of pair (i, l) = exp(ln(p_d w_i g_il) + det[l]) (−∞: weight 0)
    pub(crate) det: Vec<f64>,
    /// missed-detection weight of component i = (1 − p_d) · missed · w_i
    pub(crate) missed: f64,
}

fn fill<T: Copy>(v: &mut Vec<T>, n: usize, x: T) {
    v.clear();
    v.resize(n, x);
}

impl CardWork {
    /// Buffers for cardinalities up to `n_max` and up to `m_max` measurements.
    pub(crate) fn with_capacity(n_max: usize, m_max: usize) -> Self {
        let (n, m) = (n_max + 2, m_max + 2);
        let k = n.max(m);
        Self {
            lf: Vec::with_capacity(k),
            xi: Vec::with_capacity(m),
            e: Vec::with_capacity(m),
            y0: Vec::with_capacity(m),
            d: Vec::with_capacity(m),
            ups: Vec::with_capacity(n),
            a: Vec::with_capacity(n),
            b: Vec::with_capacity(m),
            cinv: Vec::with_capacity(k),
            la: Vec::with_capacity(n),
            lb: Vec::with_capacity(m),
            t: Vec::with_capacity(k),
            c: Vec::with_capacity(m),
            ln_c: Vec::with_capacity(m),
            ln_e: Vec::with_capacity(m),
            f: Vec::with_capacity(m),
            thinned: Vec::with_capacity(n),
            pois: Vec::with_capacity(n),
            ln_xi: Vec::with_capacity(m),
            ln_lk: Vec::with_capacity(m),
            need: Vec::with_capacity(m),
            pmf: Vec::with_capacity(n),
            det: Vec::with_capacity(m),
            missed: 0.0,
        }
    }

    /// `ln k!` for k = 0..=n into `lf`.
    fn ln_factorials(&mut self, n: usize) {
        self.lf.clear();
        let mut acc = 0.0;
        self.lf.push(0.0);
        for k in 1..=n {
            acc += ln(k as f64);
            self.lf.push(acc);
        }
    }

    /// The predicted cardinality into `out` (the length of `pmf`): survivors thinned binomially
    /// with `p_survival`, then Poisson births of mean `birth_mean`, truncated and renormalized.
    pub(crate) fn predict(
        &mut self,
        pmf: &[f64],
        p_survival: f64,
        birth_mean: f64,
        out: &mut Vec<f64>,
    ) -> core::result::Result<(), CardFault> {
        let n = pmf.len().saturating_sub(1);
        let mut thinned = core::mem::take(&mut self.thinned);
        fill(&mut thinned, n + 1, 0.0);
        if p_survival == 1.0 {
            thinned.copy_from_slice(pmf);
        } else if p_survival == 0.0 {
            thinned[0] = pmf.iter().sum();
        } else {
            self.ln_factorials(n);
            let lf = &self.lf;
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
        let r = self.convolve_poisson(&thinned, birth_mean, out);
        self.thinned = thinned;
        r
    }

    /// `pmf ⊛ Poisson(mean)` into `out`, truncated at the same length and renormalized.
    pub(crate) fn convolve_poisson(
        &mut self,
        pmf: &[f64],
        mean: f64,
        out: &mut Vec<f64>,
    ) -> core::result::Result<(), CardFault> {
        let n = pmf.len().saturating_sub(1);
        fill(out, n + 1, 0.0);
        if mean == 0.0 {
            out.copy_from_slice(pmf);
        } else {
            poisson_into(mean, n, &mut self.pois);
            for (k, &pk) in pmf.iter().enumerate() {
                if pk == 0.0 {
                    continue;
                }
                for (i, &b) in self.pois[..=n - k].iter().enumerate() {
                    if b == 0.0 && i as f64 > mean {
                        break;
                    }
                    out[k + i] += pk * b;
                }
            }
        }
        normalize(out)
    }

    /// The update's scalars into `pmf`, `det` and `missed`, from the predicted cardinality
    /// `pmf` (N + 1) and `ln_xi`, `ln_lk`, `need` (set by the caller, one entry per
    /// measurement), `ln λ`, `q = 1 − p_d` and the predicted total weight `w`.
    pub(crate) fn update_scalars(
        &mut self,
        pmf: &[f64],
        ln_lambda: f64,
        q: f64,
        w: f64,
    ) -> core::result::Result<(), CardFault> {
        let m = self.ln_xi.len();
        let n = pmf.len() - 1;
        let Self {
            lf,
            xi,
            e,
            y0,
            d,
            ups,
            a,
            b,
            cinv,
            la,
            lb,
            t,
            c,
            ln_c,
            ln_e,
            f,
            ln_xi,
            ln_lk,
            need,
            pmf: upd,
            det,
            missed,
            ..
        } = self;
        xi.clear();
        xi.extend(ln_xi.iter().map(|&l| Xf::from_ln(l)));
        esf_into(xi, e);
        // C_K(k) = k!·Poisson(k; λ) = e^{−λ} λ^k; the common e^{−λ} cancels and is left out
        let ck = |k: usize| Xf::from_ln(k as f64 * ln_lambda);
        let kmax = m.min(n);
        y0.clear();
        y0.extend((0..=kmax).map(|j| ck(m - j).mul(e[j])));
        // D[k] = Σ_n π(n) n!/(n−k)! q^{n−k} (k = 0..=kmax+1) and Υ0(n)π(n)
        fill(d, kmax + 2, Xf::ZERO);
        fill(ups, n + 1, Xf::ZERO);
        lf.clear();
        let mut acc = 0.0;
        lf.push(0.0);
        for k in 1..=n {
            acc += ln(k as f64);
            lf.push(acc);
        }
        if q > 0.0 {
            // n!/(n−j)! q^{n−j} = (n! qⁿ) · (q^{−j}) · 1/(n−j)!: with A_n = π(n) n! qⁿ,
            // B_j = Y0_j q^{−j} and C_k = 1/k!,
            //   Υ0(n)π(n) = A_n Σ_j B_j C_{n−j},   D(k) = q^{−k} Σ_n A_n C_{n−k},
            // each a sum over one index of terms whose logs are sums of the three logs: those
            // more than TERM_RANGE below the largest of their sum are skipped (relative effect
            // < (N + 1)·e^{−TERM_RANGE}), so the extended-range products run only where they
            // count
            let lq = ln(q);
            a.clear();
            a.extend(
                pmf.iter()
                    .enumerate()
                    .map(|(k, &p)| Xf::from_f64(p).mul(Xf::from_ln(lf[k] + k as f64 * lq))),
            );
            b.clear();
            b.extend((0..=kmax).map(|j| y0[j].mul(Xf::from_ln(-(j as f64) * lq))));
            cinv.clear();
            cinv.extend(lf.iter().map(|&l| Xf::from_ln(-l)));
            la.clear();
            la.extend(a.iter().map(|x| x.ln()));
            lb.clear();
            lb.extend(b.iter().map(|x| x.ln()));
            for nn in 0..=n {
                if a[nn].is_zero() {
                    continue;
                }
                ups[nn] = a[nn].mul(windowed(
                    0..=nn.min(kmax),
                    |j| lb[j] - lf[nn - j],
                    |j| b[j].mul(cinv[nn - j]),
                    t,
                ));
            }
            for k in 0..=(kmax + 1).min(n) {
                d[k] = windowed(k..=n, |i| la[i] - lf[i - k], |i| a[i].mul(cinv[i - k]), t)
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
            return Err(CardFault::ZeroLikelihood);
        }
        let z1 = (0..=kmax.min(n.saturating_sub(1)))
            .filter(|&j| n >= 1 && j < n)
            .fold(Xf::ZERO, |a, j| a.add(y0[j].mul(d[j + 1])));
        upd.clear();
        upd.extend(ups.iter().map(|u| u.div(z0).to_f64()));
        *missed = if w > 0.0 {
            z1.div(z0).to_f64() / w
        } else {
            0.0
        };
        // leave-one-out: e_j(ξ without ξ_l) for the measurements with detection terms
        fill(det, m, f64::NEG_INFINITY);
        if m == 0 || n == 0 || w <= 0.0 {
            return Ok(());
        }
        let jmax = (m - 1).min(n - 1);
        c.clear();
        c.extend((0..=jmax).map(|j| ck(m - 1 - j).mul(d[j + 1])));
        let (ln_z0, ln_w) = (z0.ln(), ln(w));
        fill(f, m, Xf::ZERO);
        // β_l = Σ_j c_j F_j with F = e(ξ∖ξ_l): each term is within a factor 2 of
        // U_j = c_j min(E_j, E_{j+1}/ξ_l) (see `esf_without_range`), so only the degrees whose
        // U_j is within TERM_RANGE of the largest are computed
        ln_c.clear();
        ln_c.extend(c.iter().map(|v| v.ln()));
        ln_e.clear();
        ln_e.extend(e.iter().map(|v| v.ln()));
        for l in 0..m {
            let x = xi[l];
            if !need[l] || x.is_zero() {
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
            esf_without_range(e, x, lo, hi, f);
            let beta = (lo..=hi).fold(Xf::ZERO, |a, j| a.add(c[j].mul(f[j])));
            if !beta.is_zero() {
                det[l] = ln_lk[l] + beta.ln() - ln_z0 - ln_w;
            }
        }
        Ok(())
    }
}

/// The Poisson distribution of `mean` (finite, ≥ 0) at 0..=n into `out` (exact zeros where it
/// underflows); not renormalized.
pub(crate) fn poisson_into(mean: f64, n: usize, out: &mut Vec<f64>) {
    out.clear();
    if mean == 0.0 {
        out.push(1.0);
        out.resize(n + 1, 0.0);
        return;
    }
    let (lm, mut lf) = (ln(mean), 0.0);
    for k in 0..=n {
        if k > 0 {
            lf += ln(k as f64);
        }
        out.push(exp(-mean + k as f64 * lm - lf));
    }
}

/// Renormalize to sum 1 in place.
pub(crate) fn normalize(p: &mut [f64]) -> core::result::Result<(), CardFault> {
    let s: f64 = p.iter().sum();
    if !(s > 0.0 && s.is_finite()) {
        return Err(CardFault::NoMass);
    }
    for v in p.iter_mut() {
        *v /= s;
    }
    Ok(())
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

/// The elementary symmetric functions `e_0..e_M` of `x` (M values ≥ 0) into `e`, by the
/// recursion `e_j ← e_j + x_l e_{j−1}` over l: sums of non-negative terms, no cancellation.
pub(super) fn esf_into(x: &[Xf], e: &mut Vec<Xf>) {
    fill(e, x.len() + 1, Xf::ZERO);
    e[0] = Xf::ONE;
    let mut deg = 0;
    for x in x.iter().filter(|x| !x.is_zero()) {
        deg += 1;
        for j in (1..=deg).rev() {
            e[j] = e[j].add(x.mul(e[j - 1]));
        }
    }
}

/// The elementary symmetric functions of the values of [`esf_into`]'s `e` without one value
/// `x > 0` (`f`, M entries, degrees 0..M−1), in O(M) from `E(t) = (1 + x t) F(t)`: forward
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
        f[m - 1] = e[m].div(x);
        for j in (jstar + 1..m).rev() {
            f[j - 1] = e[j].sub(f[j]).div(x);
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
            let mut e = Vec::new();
            esf_into(&x, &mut e);
            let mut f = vec![Xf::ZERO; m];
            for l in 0..m {
                if x[l].is_zero() {
                    continue;
                }
                esf_without(&e, x[l], &mut f);
                let mut rest = x.clone();
                rest.remove(l);
                let mut direct = Vec::new();
                esf_into(&rest, &mut direct);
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
        let e = super::super::cphd::check_clutter_rate(0.0).unwrap_err();
        assert!(e.to_string().contains("clutter_rate"), "{e}");
        // all the mass above max_cardinality after the births
        let e = predict_cardinality(&[1.0, 0.0], 1.0, 1e4).unwrap_err();
        assert!(e.to_string().contains("max_cardinality"), "{e}");
    }
}
