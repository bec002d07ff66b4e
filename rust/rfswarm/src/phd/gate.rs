//! The component-measurement pairs of a scan: gating by full scan or k-d tree, and each measurement's normalization.

use super::*;

/// Squared Mahalanobis distance `‖L⁻¹ (z − η)‖²` (`linv` = L⁻¹, lower, row-major).
#[inline(always)]
pub(crate) fn mahal2<const DZ: usize>(z: &[f64], eta: &[f64], linv: &[f64], dz: usize) -> f64 {
    let dz = dsz::<DZ>(dz);
    let (z, eta, linv) = (&z[..dz], &eta[..dz], &linv[..dz * dz]);
    let mut acc = 0.0;
    for t in 0..dz {
        let mut y = 0.0;
        for u in 0..=t {
            y += linv[t * dz + u] * (z[u] - eta[u]);
        }
        acc += y * y;
    }
    acc
}

/// One measurement's normalization: from the log numerators `lw` of its pairs and κ, the log
/// denominator `ln(κ + Σ exp lw)` and the total detection weight `Σ w` of the measurement.
#[inline]
pub(crate) fn log_denominator(
    kappa: f64,
    mx_in: f64,
    sum_terms: impl Fn(f64) -> f64,
) -> (f64, f64) {
    let lk = if kappa > 0.0 {
        ln(kappa)
    } else {
        f64::NEG_INFINITY
    };
    let mx = mx_in.max(lk);
    if mx == f64::NEG_INFINITY {
        // κ = 0 and every numerator 0: nothing explains z; its detection terms get weight 0
        return (f64::INFINITY, 0.0);
    }
    let s = sum_terms(mx);
    let k = if kappa > 0.0 { exp(lk - mx) } else { 0.0 };
    let total = s + k;
    (mx + ln(total), s / total)
}

/// Turn one measurement's log numerators into weights in place; with `prune`, keep only
/// `w > prune`, moved (in order) to the front. Returns the number kept and the dropped weight.
pub(super) fn finalize(pairs: &mut [(u32, f64)], kappa: f64, prune: Option<f64>) -> (usize, f64) {
    let mx = pairs.iter().fold(f64::NEG_INFINITY, |a, p| a.max(p.1));
    let (logden, total) = log_denominator(kappa, mx, |mx| {
        pairs
            .iter()
            .map(|p| if p.1 > mx - 746.0 { exp(p.1 - mx) } else { 0.0 })
            .sum()
    });
    match prune {
        None => {
            for p in pairs.iter_mut() {
                p.1 = if logden.is_finite() {
                    exp(p.1 - logden)
                } else {
                    0.0
                };
            }
            (pairs.len(), 0.0)
        }
        Some(t) => {
            // w > t  ⇔ (up to rounding) lw − logden > ln t: skip the exp for clear rejects
            let cut = if t > 0.0 {
                ln(t) - 1e-9
            } else {
                f64::NEG_INFINITY
            };
            let mut kept = 0.0;
            let mut n = 0;
            for r in 0..pairs.len() {
                let (i, lw) = pairs[r];
                if !logden.is_finite() || lw - logden <= cut {
                    continue;
                }
                let w = exp(lw - logden);
                if w > t {
                    kept += w;
                    pairs[n] = (i, w);
                    n += 1;
                }
            }
            // dropped mass = this measurement's detection mass minus what was kept (exactly 0 when
            // nothing was dropped, not a rounding residue)
            let dropped = if n == pairs.len() {
                0.0
            } else {
                (total - kept).max(0.0)
            };
            (n, dropped)
        }
    }
}

/// `fin(l, pairs)`: measurement l's log numerators into weights in place, survivors first;
/// returns how many survive and the dropped weight.
pub(super) type PairFinalizer<'a> = dyn Fn(usize, &mut [(u32, f64)]) -> (usize, f64) + Sync + 'a;

/// The detection pairs of one update grouped by measurement: measurement l's pairs are
/// `pairs[start[l]..start[l + 1]]` as (component, weight), components ascending, and `dropped[l]`
/// is its pruned weight. The other fields are
/// scratch kept between scans.
#[derive(Debug, Clone, Default)]
pub(super) struct PairSet {
    pub(super) start: Vec<usize>,
    pub(super) pairs: Vec<(u32, f64)>,
    pub(super) dropped: Vec<f64>,
    /// (measurement, component, log numerator) in component order (tree gating)
    pub(super) flat: Vec<(u32, u32, f64)>,
    pub(super) cursor: Vec<usize>,
    pub(super) cand: Vec<usize>,
    pub(super) stack: Vec<usize>,
    pub(super) tree: KdTree,
}

impl PairSet {
    /// All pairs inside the gate, grouped by measurement with each measurement's components
    /// ascending. `by_tree`: found per component by a k-d tree over the measurements, then
    /// grouped with a stable counting sort; otherwise measurement by measurement, every component
    /// tested. Both give the same pairs.
    pub(super) fn gather<const DZ: usize>(
        &mut self,
        prep: &Prepared,
        z: &[f64],
        gamma: f64,
        kappa: &(dyn Fn(usize) -> f64 + Sync),
        prune: Option<f64>,
        by_tree: bool,
        normalize: bool,
    ) {
        let dz = dsz::<DZ>(prep.dz);
        let j = prep.n();
        let m = z.len() / dz;
        if by_tree {
            self.tree.rebuild(z, dz, &[]);
            let tree = &self.tree;
            // one component's measurements inside its gate (a query costs about a microsecond:
            // ~10³ work units)
            let gate = |i: usize,
                        cand: &mut Vec<usize>,
                        stack: &mut Vec<usize>,
                        out: &mut Vec<(u32, u32, f64)>| {
                let rec = prep.hot(i);
                let (eta, linv) = (&rec[..dz], &rec[dz..dz + dz * dz]);
                cand.clear();
                tree.within(eta, prep.reach(i), cand, stack);
                for &l in cand.iter() {
                    let d2 = mahal2::<DZ>(&z[l * dz..(l + 1) * dz], eta, linv, dz);
                    if d2 <= gamma {
                        out.push((l as u32, i as u32, prep.lognorm(i) - 0.5 * d2));
                    }
                }
            };
            self.flat.clear();
            if crate::par::parallel(j * 1024, PHD_MIN_WORK) {
                // in parallel (when enabled), chunks of components, concatenated in order
                let per: Vec<Vec<(u32, u32, f64)>> =
                    par_map(j.div_ceil(CHUNK), j * 1024, PHD_MIN_WORK, |c| {
                        let (mut cand, mut stack, mut out) = (Vec::new(), Vec::new(), Vec::new());
                        for i in c * CHUNK..((c + 1) * CHUNK).min(j) {
                            gate(i, &mut cand, &mut stack, &mut out);
                        }
                        out
                    });
                for list in per {
                    self.flat.extend_from_slice(&list);
                }
            } else {
                for i in 0..j {
                    gate(i, &mut self.cand, &mut self.stack, &mut self.flat);
                }
            }
            // counting sort by measurement (stable: components ascending within each)
            self.start.clear();
            self.start.resize(m + 1, 0);
            for &(l, _, _) in &self.flat {
                self.start[l as usize + 1] += 1;
            }
            for l in 0..m {
                self.start[l + 1] += self.start[l];
            }
            self.cursor.clear();
            self.cursor.extend_from_slice(&self.start[..m]);
            // every slot is written below
            self.pairs.resize(self.flat.len(), (0, 0.0));
            for &(l, i, lw) in &self.flat {
                let c = &mut self.cursor[l as usize];
                self.pairs[*c] = (i, lw);
                *c += 1;
            }
            if normalize {
                self.finalize(kappa, prune);
            } else {
                self.dropped.clear();
                self.dropped.resize(m, 0.0);
            }
        } else {
            let hl = Prepared::hot_len(dz);
            // one measurement's pairs appended to `out` and finalized there while they are in cache
            // (without a gate there are J·M of them, far more than are kept)
            let scan = |l: usize, out: &mut Vec<(u32, f64)>| -> f64 {
                let s = out.len();
                let zl = &z[l * dz..(l + 1) * dz];
                for (i, rec) in prep.hot.chunks_exact(hl).enumerate() {
                    let d2 = mahal2::<DZ>(zl, &rec[..dz], &rec[dz..dz + dz * dz], dz);
                    if d2 <= gamma {
                        out.push((i as u32, rec[dz + dz * dz] - 0.5 * d2));
                    }
                }
                if !normalize {
                    return 0.0;
                }
                let (kept, dropped) = finalize(&mut out[s..], kappa(l), prune);
                out.truncate(s + kept);
                dropped
            };
            self.start.clear();
            self.start.push(0);
            self.pairs.clear();
            self.dropped.clear();
            if crate::par::parallel(m * j * 16, PHD_MIN_WORK) {
                // in parallel (when enabled) over measurements, concatenated in order
                let per: Vec<(Vec<(u32, f64)>, f64)> = par_map(m, m * j * 16, PHD_MIN_WORK, |l| {
                    let mut out = Vec::new();
                    let d = scan(l, &mut out);
                    (out, d)
                });
                for (list, d) in per {
                    self.pairs.extend_from_slice(&list);
                    self.start.push(self.pairs.len());
                    self.dropped.push(d);
                }
            } else {
                for l in 0..m {
                    let d = scan(l, &mut self.pairs);
                    self.start.push(self.pairs.len());
                    self.dropped.push(d);
                }
            }
        }
    }

    /// Normalize every measurement's pairs (and prune them, fused) and compact the survivors.
    pub(super) fn finalize(&mut self, kappa: &(dyn Fn(usize) -> f64 + Sync), prune: Option<f64>) {
        self.finalize_with(&|l, p| finalize(p, kappa(l), prune));
    }

    /// Turn every measurement's log numerators into weights by `fin(l, pairs)` (which keeps its
    /// survivors at the front and returns how many, and the dropped weight) and compact them.
    pub(super) fn finalize_with(&mut self, fin: &PairFinalizer<'_>) {
        let m = self.start.len() - 1;
        self.dropped.clear();
        self.dropped.resize(m, 0.0);
        let mut kept = core::mem::take(&mut self.cursor);
        kept.clear();
        kept.resize(m, 0);
        let mut slices: Vec<&mut [(u32, f64)]> = Vec::new();
        if crate::par::parallel(m * 64, PHD_MIN_WORK) {
            let mut rest = &mut self.pairs[..];
            for l in 0..m {
                let (a, b) = rest.split_at_mut(self.start[l + 1] - self.start[l]);
                slices.push(a);
                rest = b;
            }
        }
        if !slices.is_empty() {
            // in parallel (when enabled) over measurements
            let out = par_map_mut(&mut slices, m * 64, PHD_MIN_WORK, |l, p| fin(l, p));
            for (l, (k, d)) in out.into_iter().enumerate() {
                (kept[l], self.dropped[l]) = (k, d);
            }
        } else {
            for l in 0..m {
                let (s, e) = (self.start[l], self.start[l + 1]);
                (kept[l], self.dropped[l]) = fin(l, &mut self.pairs[s..e]);
            }
        }
        // compact: measurement l's kept pairs move down to follow measurement l − 1's
        let mut at = 0;
        for l in 0..m {
            let s = self.start[l];
            self.pairs.copy_within(s..s + kept[l], at);
            self.start[l] = at;
            at += kept[l];
        }
        self.start[m] = at;
        self.pairs.truncate(at);
        self.cursor = kept;
    }

    pub(super) fn n_measurements(&self) -> usize {
        self.start.len() - 1
    }

    pub(super) fn of(&self, l: usize) -> &[(u32, f64)] {
        &self.pairs[self.start[l]..self.start[l + 1]]
    }
}
