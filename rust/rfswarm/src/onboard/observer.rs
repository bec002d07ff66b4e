//! A fixed-capacity GM-PHD observer: the filter of [`crate::phd`] on storage preallocated at
//! construction.
//!
//! Capacities: `J_max` posterior components (the cap), `M_max` measurements per scan, and a work
//! set of `W` updated components before merging (default the exact worst case
//! `J_pred·(1 + M_max)` with `J_pred = n_birth + (n_spawn + 1)·J_max`, so it never overflows).
//!
//! A scan computes exactly what [`crate::phd::GmPhdFilter::step`] computes (same kernels, same
//! order of operations) as long as no capacity is exceeded. Degradation, documented and counted in
//! the [`ScanReport`], never an allocation or a panic:
//! - more than `M_max` measurements: the first `M_max` are used, the rest dropped and counted;
//! - more than `W` updated components above the prune threshold: a new component replaces the
//!   lightest one held if it is heavier (else it is dropped); the dropped components and their
//!   weight are counted (the result then differs from the unbounded filter, by those components);
//! - more than `J_max` after merging: the usual cap (the heaviest `J_max` kept).
//!
//! Errors (non-finite measurements, a covariance that became indefinite) leave the intensity as it
//! was before the scan.
//!
//! [`FixedPhd::with_cardinality`] makes it the cardinalized filter (GM-CPHD, as
//! [`crate::phd::GmCphdFilter`]): the cardinality distribution on 0..=`max_cardinality` and the
//! buffers of its arithmetic are sized at construction too, so a CPHD scan allocates nothing
//! either; its cost adds O(max_cardinality · M_max) and O(M_max²) extended-range operations.

use alloc::vec;
use alloc::vec::Vec;

use super::{Fault, ObserverParams};
use crate::linalg::small::{cholesky, lower_inverse};
use crate::math::{LN_2PI, exp, floor, ln};
use crate::mixture::GaussianMixture;
use crate::phd::{
    CardWork, DenseH, PhdModel, birth_mean, congruence, log_denominator, mahal2, map_cardinality,
    merge_group, normalize, poisson_into, prepare_one,
};
use crate::stats::chi2_quantile;

/// What one scan did.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ScanReport {
    /// measurements used
    pub measurements_used: usize,
    /// measurements beyond `M_max`, ignored
    pub measurements_dropped: usize,
    /// posterior components after the scan
    pub components: usize,
    /// updated components dropped because the work set was full
    pub capacity_dropped: usize,
    /// their total weight
    pub capacity_dropped_weight: f64,
    /// weight dropped by pruning and capping (not redistributed)
    pub pruned_weight: f64,
}

const NONE: u32 = u32::MAX;

/// The fixed-capacity observer.
#[derive(Debug, Clone)]
pub struct FixedPhd {
    model: PhdModel,
    prune: f64,
    merge_u: f64,
    jmax: usize,
    mmax: usize,
    gamma: f64,
    kappa: f64,
    dx: usize,
    dz: usize,
    jpred_cap: usize,
    wcap: usize,
    // posterior
    n: usize,
    w: Vec<f64>,
    m: Vec<f64>,
    p: Vec<f64>,
    // predicted
    pw: Vec<f64>,
    pm: Vec<f64>,
    pp: Vec<f64>,
    // per predicted component, z-independent
    hot: Vec<f64>,
    cold: Vec<f64>,
    lw: Vec<f64>,
    ingate: Vec<bool>,
    // work set
    ww: Vec<f64>,
    wsrc: Vec<(u32, u32)>,
    wm: Vec<f64>,
    wp: Vec<f64>,
    // merge
    linv: Vec<f64>,
    reach2: Vec<f64>,
    order: Vec<usize>,
    removed: Vec<bool>,
    group: Vec<usize>,
    mw: Vec<f64>,
    mm: Vec<f64>,
    mp: Vec<f64>,
    // scratch
    sc: Vec<f64>,
    tmp: Vec<f64>,
    // the cardinalized filter's state (None: the PHD)
    card: Option<FixedCard>,
}

/// The cardinality distribution of a cardinalized [`FixedPhd`] and its buffers.
#[derive(Debug, Clone)]
struct FixedCard {
    clutter_rate: f64,
    pmf: Vec<f64>,
    pred: Vec<f64>,
    work: CardWork,
}

impl FixedPhd {
    /// Build with the default (never-overflowing) work capacity.
    pub fn new(
        model: PhdModel,
        prune_threshold: f64,
        merge_threshold: f64,
        max_components: usize,
        max_measurements: usize,
        gate_probability: Option<f64>,
        clutter_intensity: f64,
    ) -> Result<Self, crate::Error> {
        let jpred = model.birth.n_components() + (model.spawn.len() + 1) * max_components;
        let wcap = jpred.saturating_mul(1 + max_measurements);
        Self::with_work_capacity(
            model,
            prune_threshold,
            merge_threshold,
            max_components,
            max_measurements,
            gate_probability,
            clutter_intensity,
            wcap,
        )
    }

    /// Build with an explicit work-set capacity `W` (see the module docs).
    #[allow(clippy::too_many_arguments)]
    pub fn with_work_capacity(
        model: PhdModel,
        prune_threshold: f64,
        merge_threshold: f64,
        max_components: usize,
        max_measurements: usize,
        gate_probability: Option<f64>,
        clutter_intensity: f64,
        work_capacity: usize,
    ) -> Result<Self, crate::Error> {
        use crate::error::invalid;
        if !(prune_threshold.is_finite() && prune_threshold >= 0.0) {
            return Err(invalid("prune_threshold", "must be finite and >= 0"));
        }
        if merge_threshold.is_nan() || merge_threshold < 0.0 {
            return Err(invalid("merge_threshold", "must be >= 0"));
        }
        if max_components == 0 || work_capacity == 0 {
            return Err(invalid("max_components", "capacities must be >= 1"));
        }
        if !(clutter_intensity.is_finite() && clutter_intensity >= 0.0) {
            return Err(invalid("clutter_intensity", "must be finite and >= 0"));
        }
        let gamma = match gate_probability {
            Some(pg) => chi2_quantile(pg, model.dim_z)?,
            None => f64::INFINITY,
        };
        let (dx, dz) = (model.dim_x, model.dim_z);
        let dd = dx * dx;
        let jpred = model.birth.n_components() + (model.spawn.len() + 1) * max_components;
        let (hl, cl) = (dz + dz * dz + 2, dx * dz + dx * dx);
        let wcap = work_capacity;
        Ok(Self {
            prune: prune_threshold,
            merge_u: merge_threshold,
            jmax: max_components,
            mmax: max_measurements,
            gamma,
            kappa: clutter_intensity,
            dx,
            dz,
            jpred_cap: jpred,
            wcap,
            n: 0,
            w: vec![0.0; max_components],
            m: vec![0.0; max_components * dx],
            p: vec![0.0; max_components * dd],
            pw: vec![0.0; jpred],
            pm: vec![0.0; jpred * dx],
            pp: vec![0.0; jpred * dd],
            hot: vec![0.0; jpred * hl],
            cold: vec![0.0; jpred * cl],
            lw: vec![0.0; jpred],
            ingate: vec![false; jpred],
            ww: vec![0.0; wcap],
            wsrc: vec![(0, 0); wcap],
            wm: vec![0.0; wcap * dx],
            wp: vec![0.0; wcap * dd],
            linv: vec![0.0; wcap * dd],
            reach2: vec![0.0; wcap],
            order: vec![0; wcap],
            removed: vec![false; wcap],
            group: vec![0; wcap],
            mw: vec![0.0; wcap],
            mm: vec![0.0; wcap * dx],
            mp: vec![0.0; wcap * dd],
            sc: vec![0.0; 4 * dd + 3 * dx * dz + 2 * dz * dz + dd],
            tmp: vec![0.0; dd],
            card: None,
            model,
        })
    }

    /// The cardinalized filter (GM-CPHD): Poisson clutter of mean `clutter_rate` per scan (the
    /// clutter intensity κ must be > 0), the cardinality distribution on 0..=`max_cardinality`,
    /// starting from the intensity's Poisson distribution (see [`FixedPhd::set_intensity`]).
    pub fn with_cardinality(
        mut self,
        clutter_rate: f64,
        max_cardinality: usize,
    ) -> Result<Self, crate::Error> {
        use crate::error::invalid;
        if !(clutter_rate.is_finite() && clutter_rate > 0.0) {
            return Err(invalid("clutter_rate", "must be finite and > 0"));
        }
        if max_cardinality == 0 || max_cardinality > crate::phd::MAX_CARDINALITY_LIMIT {
            return Err(invalid(
                "max_cardinality",
                "must be >= 1 and at most MAX_CARDINALITY_LIMIT",
            ));
        }
        if self.kappa <= 0.0 {
            return Err(invalid(
                "clutter_intensity",
                "must be > 0 for the cardinalized observer",
            ));
        }
        let mut pmf = vec![0.0; max_cardinality + 1];
        pmf[0] = 1.0;
        self.card = Some(FixedCard {
            clutter_rate,
            pmf,
            pred: Vec::with_capacity(max_cardinality + 1),
            work: CardWork::with_capacity(max_cardinality, self.mmax),
        });
        let n = self.n;
        if n > 0 {
            let w = self.w[..n].to_vec();
            let (m, p) = (
                self.m[..n * self.dx].to_vec(),
                self.p[..n * self.dx * self.dx].to_vec(),
            );
            self.set_intensity(&w, &m, &p)
                .map_err(|_| invalid("max_cardinality", "below the intensity's weight"))?;
        }
        Ok(self)
    }

    /// Whether this is the cardinalized filter.
    pub fn is_cardinalized(&self) -> bool {
        self.card.is_some()
    }
    /// The cardinality distribution P(n), n = 0..=max_cardinality (None: the PHD).
    pub fn cardinality_distribution(&self) -> Option<&[f64]> {
        self.card.as_ref().map(|c| &c.pmf[..])
    }
    /// The MAP number of targets (the PHD: `floor(Σ w + 0.5)`).
    pub fn cardinality_map(&self) -> usize {
        match &self.card {
            Some(c) => map_cardinality(&c.pmf),
            None => floor(self.weights().iter().sum::<f64>() + 0.5) as usize,
        }
    }
    /// Mean number of clutter points per scan of the cardinalized filter.
    pub fn clutter_rate(&self) -> Option<f64> {
        self.card.as_ref().map(|c| c.clutter_rate)
    }
    /// Set the cardinality distribution of the cardinalized filter (length max_cardinality + 1,
    /// finite, ≥ 0, summing to 1 within 1e-9; renormalized). No allocation.
    pub fn set_cardinality(&mut self, pmf: &[f64]) -> Result<(), Fault> {
        let c = self.card.as_mut().ok_or(Fault::Shape)?;
        if pmf.len() != c.pmf.len() {
            return Err(Fault::Shape);
        }
        if pmf.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return Err(Fault::NonFinite);
        }
        let s: f64 = pmf.iter().sum();
        if (s - 1.0).abs() > 1e-9 {
            return Err(Fault::Cardinality);
        }
        c.pmf.copy_from_slice(pmf);
        normalize(&mut c.pmf).map_err(|_| Fault::Cardinality)
    }

    /// Build from a package's observer parameters (validated through [`PhdModel::new`]; the
    /// cardinalized filter when they carry [`super::CphdParams`]).
    pub fn from_params(o: &ObserverParams) -> Result<Self, crate::Error> {
        let f = Self::new(
            o.phd_model()?,
            o.prune_threshold,
            o.merge_threshold,
            o.max_components,
            o.max_measurements,
            o.gate_probability,
            o.clutter_intensity,
        )?;
        match o.cphd {
            Some(c) => f.with_cardinality(c.clutter_rate, c.max_cardinality),
            None => Ok(f),
        }
    }

    /// State dimension.
    pub fn dim_x(&self) -> usize {
        self.dx
    }
    /// Measurement dimension.
    pub fn dim_z(&self) -> usize {
        self.dz
    }
    /// Posterior capacity J_max.
    pub fn max_components(&self) -> usize {
        self.jmax
    }
    /// Measurements per scan M_max.
    pub fn max_measurements(&self) -> usize {
        self.mmax
    }
    /// Work-set capacity W.
    pub fn work_capacity(&self) -> usize {
        self.wcap
    }
    /// Number of posterior components.
    pub fn n_components(&self) -> usize {
        self.n
    }
    /// Posterior weights (n).
    pub fn weights(&self) -> &[f64] {
        &self.w[..self.n]
    }
    /// Posterior means (n·dx).
    pub fn means(&self) -> &[f64] {
        &self.m[..self.n * self.dx]
    }
    /// Posterior covariances (n·dx²).
    pub fn covs(&self) -> &[f64] {
        &self.p[..self.n * self.dx * self.dx]
    }
    /// Expected number of targets: Σ w (the cardinalized filter: the distribution's mean).
    pub fn cardinality(&self) -> f64 {
        match &self.card {
            Some(c) => c.pmf.iter().enumerate().map(|(n, p)| n as f64 * p).sum(),
            None => self.weights().iter().sum(),
        }
    }

    /// Set the intensity (at most `J_max` components; values checked finite, weights ≥ 0,
    /// covariances positive definite). No allocation.
    pub fn set_intensity(&mut self, w: &[f64], m: &[f64], p: &[f64]) -> Result<(), Fault> {
        let (dx, dd) = (self.dx, self.dx * self.dx);
        let n = w.len();
        if n > self.jmax || m.len() != n * dx || p.len() != n * dd {
            return Err(Fault::Shape);
        }
        if w.iter().chain(m).chain(p).any(|v| !v.is_finite()) || w.iter().any(|v| *v < 0.0) {
            return Err(Fault::NonFinite);
        }
        for i in 0..n {
            self.tmp.copy_from_slice(&p[i * dd..(i + 1) * dd]);
            if cholesky::<0>(&mut self.tmp, dx).is_none() {
                return Err(Fault::NotPositiveDefinite);
            }
        }
        if let Some(c) = self.card.as_mut() {
            // the cardinalized filter: Poisson of the intensity's weight, truncated
            let total: f64 = w.iter().sum();
            let nmax = c.pmf.len() - 1;
            if total > nmax as f64 {
                return Err(Fault::Cardinality);
            }
            poisson_into(total, nmax, &mut c.pred);
            normalize(&mut c.pred).map_err(|_| Fault::Cardinality)?;
            c.pmf.copy_from_slice(&c.pred);
        }
        self.w[..n].copy_from_slice(w);
        self.m[..n * dx].copy_from_slice(m);
        self.p[..n * dd].copy_from_slice(p);
        self.n = n;
        Ok(())
    }

    /// One scan: predict, update with `z` (M·dz values), prune (fused), merge, cap.
    pub fn step(&mut self, z: &[f64]) -> Result<ScanReport, Fault> {
        self.scan(z, true)
    }

    /// One update without the prediction (e.g. the first scan on a known initial intensity).
    pub fn update(&mut self, z: &[f64]) -> Result<ScanReport, Fault> {
        self.scan(z, false)
    }

    fn scan(&mut self, z: &[f64], do_predict: bool) -> Result<ScanReport, Fault> {
        // the cardinalized state is moved out for the scan (no allocation) and back after it
        let mut card = self.card.take();
        let r = self.scan_with(z, do_predict, card.as_mut());
        self.card = card;
        r
    }

    /// Gate measurement `zl` against the `np` predicted components: `lw[j]` (log numerator) and
    /// `ingate[j]`; returns the largest log numerator and the number in the gate.
    fn gate(&mut self, zl: &[f64], np: usize) -> (f64, usize) {
        let dz = self.dz;
        let hl = dz + dz * dz + 2;
        let mut mx = f64::NEG_INFINITY;
        let mut n_in = 0usize;
        for j in 0..np {
            let rec = &self.hot[j * hl..(j + 1) * hl];
            let (eta, li) = (&rec[..dz], &rec[dz..dz + dz * dz]);
            let d2 = match dz {
                3 => mahal2::<3>(zl, eta, li, dz),
                2 => mahal2::<2>(zl, eta, li, dz),
                6 => mahal2::<6>(zl, eta, li, dz),
                _ => mahal2::<0>(zl, eta, li, dz),
            };
            let inside = d2 <= self.gamma;
            self.ingate[j] = inside;
            if inside {
                let v = rec[dz + dz * dz] - 0.5 * d2;
                self.lw[j] = v;
                mx = mx.max(v);
                n_in += 1;
            }
        }
        (mx, n_in)
    }

    fn scan_with(
        &mut self,
        z: &[f64],
        do_predict: bool,
        mut card: Option<&mut FixedCard>,
    ) -> Result<ScanReport, Fault> {
        let (dx, dz) = (self.dx, self.dz);
        let dd = dx * dx;
        if !z.len().is_multiple_of(dz) {
            return Err(Fault::Shape);
        }
        if z.iter().any(|v| !v.is_finite()) {
            return Err(Fault::NonFinite);
        }
        let m_all = z.len() / dz;
        let m_used = m_all.min(self.mmax);
        let mut rep = ScanReport {
            measurements_used: m_used,
            measurements_dropped: m_all - m_used,
            ..ScanReport::default()
        };
        // 1. predict into the predicted buffers (births, spawns, survivors)
        let np = if do_predict {
            self.predict_into()
        } else {
            let n = self.n;
            self.pw[..n].copy_from_slice(&self.w[..n]);
            self.pm[..n * dx].copy_from_slice(&self.m[..n * dx]);
            self.pp[..n * dd].copy_from_slice(&self.p[..n * dd]);
            n
        };
        if let Some(c) = card.as_deref_mut() {
            if do_predict {
                let w_post: f64 = self.w[..self.n].iter().sum();
                let mu = birth_mean(&self.model, w_post);
                c.work
                    .predict(&c.pmf, self.model.p_survival, mu, &mut c.pred)
                    .map_err(|_| Fault::Cardinality)?;
            } else {
                c.pred.clear();
                c.pred.extend_from_slice(&c.pmf);
            }
        }
        // 2. per predicted component, once
        let (hl, cl) = (dz + dz * dz + 2, dx * dz + dx * dx);
        let pd = self.model.p_detection;
        for j in 0..np {
            let prep = match (dx, dz) {
                (6, 3) => prepare_one::<6, 3>,
                (6, 6) => prepare_one::<6, 6>,
                (4, 2) => prepare_one::<4, 2>,
                _ => prepare_one::<0, 0>,
            };
            let ok = prep(
                DenseH(&self.model.h),
                &self.model.r,
                &self.pm[j * dx..(j + 1) * dx],
                &self.pp[j * dd..(j + 1) * dd],
                pd * self.pw[j],
                self.gamma,
                &mut self.hot[j * hl..(j + 1) * hl],
                &mut self.cold[j * cl..(j + 1) * cl],
                &mut self.sc,
                dx,
                dz,
            );
            if !ok {
                return Err(Fault::NotPositiveDefinite);
            }
        }
        // 3. work set: missed detections, then detections per measurement
        let mut nw = 0usize;
        let t = self.prune;
        let q = 1.0 - pd;
        let mut pruned = 0.0;
        let cut = if t > 0.0 {
            ln(t) - 1e-9
        } else {
            f64::NEG_INFINITY
        };
        // the cardinalized filter: the update's scalars from a first pass over the measurements
        let mut missed_scale = 1.0;
        if let Some(c) = card.as_deref_mut() {
            let w_pred: f64 = self.pw[..np].iter().sum();
            let ln_lambda = ln(c.clutter_rate);
            let lk = ln_lambda - ln(self.kappa);
            let ln_w = ln(w_pred);
            c.work.ln_xi.clear();
            c.work.ln_lk.clear();
            c.work.need.clear();
            for l in 0..m_used {
                let (mx, n_in) = self.gate(&z[l * dz..(l + 1) * dz], np);
                let mut lse = f64::NEG_INFINITY;
                if mx > f64::NEG_INFINITY {
                    let s: f64 = (0..np)
                        .filter(|&j| self.ingate[j])
                        .map(|j| exp(self.lw[j] - mx))
                        .sum();
                    lse = mx + ln(s);
                }
                c.work.ln_lk.push(lk);
                c.work
                    .ln_xi
                    .push(if w_pred > 0.0 && lse > f64::NEG_INFINITY {
                        lk - ln_w + lse
                    } else {
                        f64::NEG_INFINITY
                    });
                c.work.need.push(n_in > 0);
            }
            c.work
                .update_scalars(&c.pred, ln_lambda, q, w_pred)
                .map_err(|_| Fault::Cardinality)?;
            missed_scale = c.work.missed;
        }
        let qs = q * missed_scale;
        for j in 0..np {
            let wj = qs * self.pw[j];
            if wj <= t {
                pruned += wj;
            } else {
                self.push(&mut nw, wj, (NONE, j as u32), &mut rep);
            }
        }
        for l in 0..m_used {
            let (mx, n_in) = self.gate(&z[l * dz..(l + 1) * dz], np);
            if let Some(c) = card.as_deref() {
                // CPHD weights: exp(ln(p_d w_j g_jl) + det_l)
                let off = c.work.det[l];
                for j in 0..np {
                    if !self.ingate[j] {
                        continue;
                    }
                    let w = if off == f64::NEG_INFINITY {
                        0.0
                    } else {
                        exp(self.lw[j] + off)
                    };
                    if w > t {
                        self.push(&mut nw, w, (l as u32, j as u32), &mut rep);
                    } else {
                        pruned += w;
                    }
                }
                continue;
            }
            let (lw, ingate) = (&self.lw[..np], &self.ingate[..np]);
            let (logden, total) = log_denominator(self.kappa, mx, |mx| {
                lw.iter()
                    .zip(ingate)
                    .filter(|(_, g)| **g)
                    .map(|(v, _)| if *v > mx - 746.0 { exp(v - mx) } else { 0.0 })
                    .sum()
            });
            let mut kept = 0.0;
            let mut n_kept = 0usize;
            for j in 0..np {
                if !self.ingate[j] {
                    continue;
                }
                let v = self.lw[j];
                if !logden.is_finite() || v - logden <= cut {
                    continue;
                }
                let w = exp(v - logden);
                if w > t {
                    kept += w;
                    n_kept += 1;
                    self.push(&mut nw, w, (l as u32, j as u32), &mut rep);
                }
            }
            if n_kept != n_in {
                pruned += (total - kept).max(0.0);
            }
        }
        // materialize the work set
        for k in 0..nw {
            let (l, j) = self.wsrc[k];
            let j = j as usize;
            let mo = &mut self.wm[k * dx..(k + 1) * dx];
            if l == NONE {
                mo.copy_from_slice(&self.pm[j * dx..(j + 1) * dx]);
                self.wp[k * dd..(k + 1) * dd].copy_from_slice(&self.pp[j * dd..(j + 1) * dd]);
            } else {
                let zl = &z[l as usize * dz..(l as usize + 1) * dz];
                let rec = &self.hot[j * hl..(j + 1) * hl];
                let g = &self.cold[j * cl..j * cl + dx * dz];
                for a in 0..dx {
                    let mut s = self.pm[j * dx + a];
                    for b in 0..dz {
                        s += g[a * dz + b] * (zl[b] - rec[b]);
                    }
                    mo[a] = s;
                }
                self.wp[k * dd..(k + 1) * dd]
                    .copy_from_slice(&self.cold[j * cl + dx * dz..(j + 1) * cl]);
            }
        }
        // 4. merge the work set
        let nm = self.merge_work(nw)?;
        // 5. cap and commit
        let keep = nm.min(self.jmax);
        if nm > self.jmax {
            let mw = &self.mw;
            let order = &mut self.order[..nm];
            for (i, o) in order.iter_mut().enumerate() {
                *o = i;
            }
            order.sort_unstable_by(|&a, &b| mw[b].total_cmp(&mw[a]).then(a.cmp(&b)));
            let dropped: f64 = order[keep..].iter().map(|&i| mw[i]).sum();
            pruned += dropped;
            for (k, &i) in self.order[..keep].iter().enumerate() {
                self.w[k] = self.mw[i];
                self.m[k * dx..(k + 1) * dx].copy_from_slice(&self.mm[i * dx..(i + 1) * dx]);
                self.p[k * dd..(k + 1) * dd].copy_from_slice(&self.mp[i * dd..(i + 1) * dd]);
            }
        } else {
            self.w[..nm].copy_from_slice(&self.mw[..nm]);
            self.m[..nm * dx].copy_from_slice(&self.mm[..nm * dx]);
            self.p[..nm * dd].copy_from_slice(&self.mp[..nm * dd]);
        }
        self.n = keep;
        if let Some(c) = card {
            c.pmf.copy_from_slice(&c.work.pmf);
        }
        rep.components = keep;
        rep.pruned_weight = pruned;
        Ok(rep)
    }

    /// Append to the work set, or replace its lightest member when full.
    fn push(&mut self, nw: &mut usize, w: f64, src: (u32, u32), rep: &mut ScanReport) {
        if *nw < self.wcap {
            self.ww[*nw] = w;
            self.wsrc[*nw] = src;
            *nw += 1;
            return;
        }
        let mut lightest = 0;
        for k in 1..self.wcap {
            if self.ww[k] < self.ww[lightest] {
                lightest = k;
            }
        }
        rep.capacity_dropped += 1;
        if w > self.ww[lightest] {
            rep.capacity_dropped_weight += self.ww[lightest];
            self.ww[lightest] = w;
            self.wsrc[lightest] = src;
        } else {
            rep.capacity_dropped_weight += w;
        }
    }

    fn predict_into(&mut self) -> usize {
        let (dx, dd) = (self.dx, self.dx * self.dx);
        let n = self.n;
        let model = &self.model;
        let nb = model.birth.n_components();
        self.pw[..nb].copy_from_slice(model.birth.weights());
        self.pm[..nb * dx].copy_from_slice(model.birth.means());
        self.pp[..nb * dd].copy_from_slice(model.birth.covs());
        let mut o = nb;
        let blocks = model.spawn.len() + 1;
        for b in 0..blocks {
            let (fm, off, q, scale) = if b < model.spawn.len() {
                let s = &model.spawn[b];
                (&s.f[..], Some(&s.d[..]), &s.q[..], s.weight)
            } else {
                (&model.f[..], None, &model.q[..], model.p_survival)
            };
            for i in 0..n {
                let mi = &self.m[i * dx..(i + 1) * dx];
                let mo = &mut self.pm[(o + i) * dx..(o + i + 1) * dx];
                for r in 0..dx {
                    let mut s = off.map_or(0.0, |v| v[r]);
                    for c in 0..dx {
                        s += fm[r * dx + c] * mi[c];
                    }
                    mo[r] = s;
                }
                congruence::<0>(
                    fm,
                    &self.p[i * dd..(i + 1) * dd],
                    q,
                    &mut self.pp[(o + i) * dd..(o + i + 1) * dd],
                    &mut self.tmp,
                    dx,
                );
                self.pw[o + i] = scale * self.w[i];
            }
            o += n;
        }
        o
    }

    /// Greedy merge of the work set (Vo & Ma, as [`crate::phd::merge`]) into the merged buffers.
    fn merge_work(&mut self, nw: usize) -> Result<usize, Fault> {
        let (d, dd) = (self.dx, self.dx * self.dx);
        for i in 0..nw {
            let p = &self.wp[i * dd..(i + 1) * dd];
            // Euclidean pre-check: (m_i − m_j)ᵀ P_i⁻¹ (m_i − m_j) ≤ U implies
            // ‖m_i − m_j‖² ≤ U λ_max(P_i) ≤ U min(trace, max row sum) — exact results, fewer solves
            let (mut tr, mut rs) = (0.0_f64, 0.0_f64);
            for a in 0..d {
                tr += p[a * d + a];
                rs = rs.max((0..d).map(|b| p[a * d + b].abs()).sum());
            }
            self.reach2[i] = self.merge_u * tr.min(rs);
            self.tmp.copy_from_slice(p);
            if cholesky::<0>(&mut self.tmp, d).is_none() {
                return Err(Fault::NotPositiveDefinite);
            }
            lower_inverse::<0>(&self.tmp, d, &mut self.linv[i * dd..(i + 1) * dd]);
        }
        let ww = &self.ww;
        let order = &mut self.order[..nw];
        for (i, o) in order.iter_mut().enumerate() {
            *o = i;
        }
        order.sort_unstable_by(|&a, &b| ww[b].total_cmp(&ww[a]).then(a.cmp(&b)));
        self.removed[..nw].fill(false);
        let mut nm = 0;
        for oi in 0..nw {
            let jh = self.order[oi];
            if self.removed[jh] {
                continue;
            }
            let mut ng = 0;
            for i in 0..nw {
                if self.removed[i] {
                    continue;
                }
                let (mi, mj) = (&self.wm[i * d..(i + 1) * d], &self.wm[jh * d..(jh + 1) * d]);
                let e2: f64 = mi.iter().zip(mj).map(|(a, b)| (a - b) * (a - b)).sum();
                if e2 > self.reach2[i] && i != jh {
                    continue;
                }
                let linv = &self.linv[i * dd..(i + 1) * dd];
                let acc = match d {
                    6 => mahal2::<6>(mi, mj, linv, d),
                    4 => mahal2::<4>(mi, mj, linv, d),
                    2 => mahal2::<2>(mi, mj, linv, d),
                    _ => mahal2::<0>(mi, mj, linv, d),
                };
                if acc <= self.merge_u || i == jh {
                    self.group[ng] = i;
                    ng += 1;
                }
            }
            let wsum = merge_group::<0>(
                d,
                &self.group[..ng],
                &self.ww,
                &self.wm,
                |i| &self.wp[i * dd..(i + 1) * dd],
                &mut self.mm[nm * d..(nm + 1) * d],
                &mut self.mp[nm * dd..(nm + 1) * dd],
            );
            for &i in &self.group[..ng] {
                self.removed[i] = true;
            }
            self.mw[nm] = wsum;
            nm += 1;
        }
        Ok(nm)
    }

    /// Multi-target estimate (`floor(w + 0.5)` copies of each mean with `w > 0.5`) into `out`;
    /// returns the number of states written, or [`Fault::Shape`] if `out` is too small.
    ///
    /// The cardinalized filter: the means of the [`FixedPhd::cardinality_map`] heaviest
    /// components (weight descending, ties: lowest index), as [`crate::phd::GmCphdFilter`].
    pub fn extract_into(&self, out: &mut [f64]) -> Result<usize, Fault> {
        let dx = self.dx;
        if let Some(c) = &self.card {
            let k = map_cardinality(&c.pmf).min(self.n);
            if k * dx > out.len() {
                return Err(Fault::Shape);
            }
            // selection without scratch: the next heaviest below the previous (weight, index)
            let mut prev: Option<(f64, usize)> = None;
            for r in 0..k {
                let mut best: Option<(f64, usize)> = None;
                for i in 0..self.n {
                    let wi = self.w[i];
                    let after_prev = match prev {
                        None => true,
                        Some((pw, pi)) => wi < pw || (wi == pw && i > pi),
                    };
                    let better = match best {
                        None => true,
                        Some((bw, _)) => wi > bw,
                    };
                    if after_prev && better {
                        best = Some((wi, i));
                    }
                }
                let (_, i) = best.ok_or(Fault::Shape)?;
                out[r * dx..(r + 1) * dx].copy_from_slice(&self.m[i * dx..(i + 1) * dx]);
                prev = best;
            }
            return Ok(k);
        }
        let mut k = 0;
        for i in 0..self.n {
            let w = self.w[i];
            if w > 0.5 {
                let copies = floor(w + 0.5) as usize;
                for _ in 0..copies {
                    if (k + 1) * dx > out.len() {
                        return Err(Fault::Shape);
                    }
                    out[k * dx..(k + 1) * dx].copy_from_slice(&self.m[i * dx..(i + 1) * dx]);
                    k += 1;
                }
            }
        }
        Ok(k)
    }

    /// Intensity `ν(x) = Σ w_i N(x; m_i, P_i)` at `x` (dx values). No allocation.
    pub fn evaluate(&mut self, x: &[f64]) -> Result<f64, Fault> {
        let (dx, dd) = (self.dx, self.dx * self.dx);
        if x.len() != dx {
            return Err(Fault::Shape);
        }
        if x.iter().any(|v| !v.is_finite()) {
            return Err(Fault::NonFinite);
        }
        let mut total = 0.0;
        for i in 0..self.n {
            self.tmp.copy_from_slice(&self.p[i * dd..(i + 1) * dd]);
            let logdet = cholesky::<0>(&mut self.tmp, dx).ok_or(Fault::NotPositiveDefinite)?;
            // y = L⁻¹ (x − m) by forward substitution, ‖y‖² accumulated
            let y = &mut self.sc[..dx];
            let mut acc = 0.0;
            for t in 0..dx {
                let mut v = x[t] - self.m[i * dx + t];
                for u in 0..t {
                    v -= self.tmp[t * dx + u] * y[u];
                }
                y[t] = v / self.tmp[t * dx + t];
                acc += y[t] * y[t];
            }
            let w = self.w[i];
            if w > 0.0 {
                total += exp(ln(w) - 0.5 * (dx as f64 * LN_2PI + logdet) - 0.5 * acc);
            }
        }
        Ok(total)
    }

    /// Capacity of the predicted set `J_pred` (for sizing buffers).
    pub fn predicted_capacity(&self) -> usize {
        self.jpred_cap
    }
}

impl ObserverParams {
    /// The GM-PHD model these parameters describe (motion, observation, survival, detection, one
    /// birth mixture, no spawning), validated through [`PhdModel::new`].
    pub fn phd_model(&self) -> Result<PhdModel, crate::Error> {
        let birth = GaussianMixture::new(
            self.dim_x,
            self.birth_weights.clone(),
            self.birth_means.clone(),
            self.birth_covs.clone(),
        )?;
        PhdModel::new(
            self.dim_x,
            self.dim_z,
            self.f.clone(),
            self.q.clone(),
            self.h.clone(),
            self.r.clone(),
            self.p_survival,
            self.p_detection,
            birth,
            Vec::new(),
        )
    }
}
