//! The GM-PHD filter (Vo & Ma 2006): the swarm observer.
//!
//! Semantics, component order and tie rules are specified in `docs/phd.md`; this module follows it
//! to the letter so that results can be compared component by component with a reference.
//!
//! Speed by design:
//! - per component and scan, once: `η = H m`, `S = H P Hᵀ + R` and its Cholesky factor, the gain
//!   `K = P Hᵀ S⁻¹` and the updated covariance (Joseph form) — none depends on z;
//! - the component × measurement loop is allocation-free and specialized for dz = 1, 2, 3;
//!   parallel over measurements (or over components for tree-gated scans) with a deterministic
//!   result (every sum runs in component order on one thread);
//! - with gating, a k-d tree over the measurements finds each component's candidates;
//! - pruning can be fused into the update so that components below the threshold are never
//!   materialized (the result equals update-then-prune exactly);
//! - merging uses a k-d tree over the means with per-component reach (exactly the plain greedy
//!   algorithm's result, without its O(J²) scan).

use alloc::vec;
use alloc::vec::Vec;
use alloc::{format, string::String};

use crate::error::{Error, Result, check_finite, check_len, invalid, shape_err};
use crate::kdtree::KdTree;
use crate::math::{LN_2PI, exp, floor, ln, sqrt};
use crate::mixture::{GaussianMixture, check_spd, check_symmetric};
use crate::small::{cholesky, dsz};
use crate::stats::chi2_quantile;

/// Below this many component–measurement pairs, gating scans all pairs (the tree costs more).
const TREE_GATE_MIN_PAIRS: usize = 4096;
/// Below this many components, merging scans all pairs.
const TREE_MERGE_MIN: usize = 64;
/// Below this much work (components or pairs), stay on one thread.
#[cfg(feature = "parallel")]
const PAR_MIN: usize = 256;

/// Map `f` over `0..n`, in parallel (order preserved) when the `parallel` feature is on and the
/// work is large.
fn par_map<T: Send, F: Fn(usize) -> T + Sync + Send>(n: usize, work: usize, f: F) -> Vec<T> {
    #[cfg(feature = "parallel")]
    {
        if work >= PAR_MIN && n > 1 && rayon::current_num_threads() > 1 {
            use rayon::prelude::*;
            return (0..n).into_par_iter().map(f).collect();
        }
    }
    let _ = work;
    (0..n).map(f).collect()
}

/// A spawn term of the GM-PHD model: each prior component j spawns
/// `w_β·w_j N(x; F_β m_j + d_β, F_β P_j F_βᵀ + Q_β)`.
#[derive(Debug, Clone, PartialEq)]
pub struct SpawnTerm {
    /// spawn weight `w_β ≥ 0`
    pub weight: f64,
    /// `F_β` (dx×dx, row-major)
    pub f: Vec<f64>,
    /// offset `d_β` (dx)
    pub d: Vec<f64>,
    /// `Q_β` (dx×dx, symmetric positive semidefinite)
    pub q: Vec<f64>,
}

/// The linear-Gaussian GM-PHD model.
#[derive(Debug, Clone, PartialEq)]
pub struct PhdModel {
    dim_x: usize,
    dim_z: usize,
    f: Vec<f64>,
    q: Vec<f64>,
    h: Vec<f64>,
    r: Vec<f64>,
    p_survival: f64,
    p_detection: f64,
    birth: GaussianMixture,
    spawn: Vec<SpawnTerm>,
}

/// Check that `m` (d×d) is symmetric positive semidefinite (eigenvalues ≥ −1e-12·scale).
fn check_psd(arg: &str, index: usize, m: &[f64], d: usize) -> Result<()> {
    check_symmetric(arg, index, m, d)?;
    let a = nalgebra::DMatrix::from_row_slice(d, d, m);
    let sym = (&a + a.transpose()) * 0.5;
    let scale = sym.amax();
    let eig = nalgebra::SymmetricEigen::new(sym);
    if eig.eigenvalues.iter().all(|l| *l >= -1e-12 * scale) {
        Ok(())
    } else {
        Err(invalid(
            arg,
            format!(
                "must be symmetric positive semidefinite (matrix {index} has eigenvalue {:.3e})",
                eig.eigenvalues.min()
            ),
        ))
    }
}

fn check_prob(arg: &str, p: f64) -> Result<()> {
    if p.is_finite() && (0.0..=1.0).contains(&p) {
        Ok(())
    } else {
        Err(invalid(
            arg,
            format!("must be a probability in [0, 1], got {p}"),
        ))
    }
}

impl PhdModel {
    /// Build and validate. Matrices row-major: `f`, `q` dx×dx, `h` dz×dx, `r` dz×dz.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        dim_x: usize,
        dim_z: usize,
        f: Vec<f64>,
        q: Vec<f64>,
        h: Vec<f64>,
        r: Vec<f64>,
        p_survival: f64,
        p_detection: f64,
        birth: GaussianMixture,
        spawn: Vec<SpawnTerm>,
    ) -> Result<Self> {
        if dim_x == 0 {
            return Err(invalid("F", "state dimension must be >= 1"));
        }
        if dim_z == 0 {
            return Err(invalid("H", "measurement dimension must be >= 1"));
        }
        let (dx, dz) = (dim_x, dim_z);
        check_len("F", &f, dx * dx, format!("({dx}, {dx})"))?;
        check_len("Q", &q, dx * dx, format!("({dx}, {dx})"))?;
        check_len("H", &h, dz * dx, format!("({dz}, {dx})"))?;
        check_len("R", &r, dz * dz, format!("({dz}, {dz})"))?;
        for (name, v) in [("F", &f), ("Q", &q), ("H", &h), ("R", &r)] {
            check_finite(name, v)?;
        }
        check_psd("Q", 0, &q, dx)?;
        check_spd("R", 0, &r, dz)?;
        check_prob("p_survival", p_survival)?;
        check_prob("p_detection", p_detection)?;
        if birth.dim() != dx {
            return Err(shape_err(
                "birth",
                format!("a mixture of dimension {dx}"),
                format!("dimension {}", birth.dim()),
            ));
        }
        for (b, s) in spawn.iter().enumerate() {
            let arg = |a: &str| -> String { format!("spawn[{b}].{a}") };
            if !(s.weight.is_finite() && s.weight >= 0.0) {
                return Err(invalid(
                    &arg("weight"),
                    format!("must be finite and >= 0, got {}", s.weight),
                ));
            }
            check_len(&arg("F"), &s.f, dx * dx, format!("({dx}, {dx})"))?;
            check_len(&arg("d"), &s.d, dx, format!("({dx},)"))?;
            check_len(&arg("Q"), &s.q, dx * dx, format!("({dx}, {dx})"))?;
            check_finite(&arg("F"), &s.f)?;
            check_finite(&arg("d"), &s.d)?;
            check_finite(&arg("Q"), &s.q)?;
            check_psd(&arg("Q"), 0, &s.q, dx)?;
        }
        Ok(Self {
            dim_x,
            dim_z,
            f,
            q,
            h,
            r,
            p_survival,
            p_detection,
            birth,
            spawn,
        })
    }

    /// State dimension.
    pub fn dim_x(&self) -> usize {
        self.dim_x
    }
    /// Measurement dimension.
    pub fn dim_z(&self) -> usize {
        self.dim_z
    }
    /// Survival probability.
    pub fn p_survival(&self) -> f64 {
        self.p_survival
    }
    /// Detection probability.
    pub fn p_detection(&self) -> f64 {
        self.p_detection
    }
    /// Birth intensity.
    pub fn birth(&self) -> &GaussianMixture {
        &self.birth
    }
}

/// Clutter intensity κ(z) of a scan.
#[derive(Debug, Clone, Copy)]
pub enum Clutter<'a> {
    /// the same κ ≥ 0 for every measurement (e.g. `rate / volume` for uniform clutter in a box)
    Constant(f64),
    /// κ(z_l) per measurement, M values ≥ 0
    PerMeasurement(&'a [f64]),
}

impl Clutter<'_> {
    /// Uniform clutter of `rate` points per scan over the box `[low, high]`: κ = rate / volume.
    pub fn uniform(rate: f64, low: &[f64], high: &[f64]) -> Result<Clutter<'static>> {
        Ok(Clutter::Constant(uniform_clutter(rate, low, high)?))
    }
}

/// κ of uniform clutter with `rate` expected points per scan over the box `[low, high]`.
pub fn uniform_clutter(rate: f64, low: &[f64], high: &[f64]) -> Result<f64> {
    if !(rate.is_finite() && rate >= 0.0) {
        return Err(invalid(
            "rate",
            format!("must be finite and >= 0, got {rate}"),
        ));
    }
    if low.len() != high.len() || low.is_empty() {
        return Err(shape_err(
            "high",
            format!("({},) like low", low.len()),
            format!("({},)", high.len()),
        ));
    }
    check_finite("low", low)?;
    check_finite("high", high)?;
    let mut vol = 1.0;
    for (a, b) in low.iter().zip(high) {
        if b.partial_cmp(a) != Some(core::cmp::Ordering::Greater) {
            return Err(invalid("high", "must exceed low in every coordinate"));
        }
        vol *= b - a;
    }
    Ok(rate / vol)
}

/// `out = A X Aᵀ + (Q + Qᵀ)/2` (all d×d row-major), exactly symmetric (the upper triangle is
/// computed and mirrored); `tmp` d×d scratch.
fn congruence(a: &[f64], x: &[f64], q: &[f64], out: &mut [f64], tmp: &mut [f64], d: usize) {
    for r in 0..d {
        for c in 0..d {
            let mut s = 0.0;
            for k in 0..d {
                s += a[r * d + k] * x[k * d + c];
            }
            tmp[r * d + c] = s;
        }
    }
    for r in 0..d {
        for c in r..d {
            let mut s = 0.0;
            for k in 0..d {
                s += tmp[r * d + k] * a[c * d + k];
            }
            let v = s + 0.5 * (q[r * d + c] + q[c * d + r]);
            out[r * d + c] = v;
            out[c * d + r] = v;
        }
    }
}

/// The GM-PHD prediction (births, spawns, survivors — in that order).
pub fn predict(prior: &GaussianMixture, model: &PhdModel) -> Result<GaussianMixture> {
    let dx = model.dim_x;
    if prior.dim() != dx {
        return Err(shape_err(
            "intensity",
            format!("a mixture of dimension {dx}"),
            format!("dimension {}", prior.dim()),
        ));
    }
    let j = prior.n_components();
    let nb = model.birth.n_components();
    let ns = model.spawn.len() * j;
    let total = nb + ns + j;
    let dd = dx * dx;
    let mut w = Vec::with_capacity(total);
    let mut m = Vec::with_capacity(total * dx);
    let mut p = Vec::with_capacity(total * dd);
    w.extend_from_slice(model.birth.weights());
    m.extend_from_slice(model.birth.means());
    p.extend_from_slice(model.birth.covs());
    let mut affine = |fm: &[f64], off: Option<&[f64]>, q: &[f64], scale: f64| {
        let (pw, pm, pp) = (prior.weights(), prior.means(), prior.covs());
        let rows = par_map(j, j * dd, |i| {
            let mut mean = vec![0.0; dx];
            for r in 0..dx {
                let mut s = off.map_or(0.0, |o| o[r]);
                for c in 0..dx {
                    s += fm[r * dx + c] * pm[i * dx + c];
                }
                mean[r] = s;
            }
            let mut cov = vec![0.0; dd];
            let mut tmp = vec![0.0; dd];
            congruence(fm, &pp[i * dd..(i + 1) * dd], q, &mut cov, &mut tmp, dx);
            (scale * pw[i], mean, cov)
        });
        for (wi, mi, ci) in rows {
            w.push(wi);
            m.extend_from_slice(&mi);
            p.extend_from_slice(&ci);
        }
    };
    for s in &model.spawn {
        affine(&s.f, Some(&s.d), &s.q, s.weight);
    }
    affine(&model.f, None, &model.q, model.p_survival);
    Ok(GaussianMixture::from_parts_unchecked(dx, w, m, p))
}

/// Per-component quantities of an update that do not depend on z.
struct Prepared {
    dz: usize,
    /// η_j = H m_j (J·dz)
    eta: Vec<f64>,
    /// lower Cholesky factor of S_j (J·dz², row-major, strict upper zero)
    chol: Vec<f64>,
    /// K_j (J·dx·dz)
    gain: Vec<f64>,
    /// P_j⁺ (J·dx²)
    post: Vec<f64>,
    /// ln(p_d w_j) − ½ ln det S_j − ½ dz ln 2π (−∞ when p_d w_j = 0)
    lognorm: Vec<f64>,
    /// Euclidean bound of the gate ellipsoid: sqrt(γ λ̄(S_j))
    reach: Vec<f64>,
}

fn prepare(pred: &GaussianMixture, model: &PhdModel, gamma: f64) -> Result<Prepared> {
    let (dx, dz) = (model.dim_x, model.dim_z);
    let j = pred.n_components();
    let (h, r) = (&model.h, &model.r);
    let (pw, pm, pp) = (pred.weights(), pred.means(), pred.covs());
    let pd = model.p_detection;
    let rows = par_map(j, j * dx * dx * dx, |i| -> Result<_> {
        let m = &pm[i * dx..(i + 1) * dx];
        let p = &pp[i * dx * dx..(i + 1) * dx * dx];
        let mut eta = vec![0.0; dz];
        for a in 0..dz {
            eta[a] = (0..dx).map(|c| h[a * dx + c] * m[c]).sum();
        }
        // PHt = P Hᵀ (dx×dz)
        let mut pht = vec![0.0; dx * dz];
        for a in 0..dx {
            for b in 0..dz {
                pht[a * dz + b] = (0..dx).map(|c| p[a * dx + c] * h[b * dx + c]).sum();
            }
        }
        // S = H PHt + R, symmetrized
        let mut s = vec![0.0; dz * dz];
        for a in 0..dz {
            for b in a..dz {
                let mut v: f64 = (0..dx).map(|c| h[a * dx + c] * pht[c * dz + b]).sum();
                v += 0.5 * (r[a * dz + b] + r[b * dz + a]);
                s[a * dz + b] = v;
                s[b * dz + a] = v;
            }
        }
        let mut lam = 0.0_f64; // λ_max bound: min(trace, max absolute row sum)
        let mut tr = 0.0;
        for a in 0..dz {
            tr += s[a * dz + a];
            lam = lam.max((0..dz).map(|b| s[a * dz + b].abs()).sum());
        }
        let lam = lam.min(tr);
        let logdet = cholesky::<0>(&mut s, dz).ok_or_else(|| Error::NotPositiveDefinite {
            arg: "innovation covariance H P Hᵀ + R of component".into(),
            index: i,
        })?;
        // K = PHt S⁻¹: each row k of K solves S kᵀ = PHt_rowᵀ
        let mut gain = vec![0.0; dx * dz];
        for a in 0..dx {
            let row = &mut gain[a * dz..(a + 1) * dz];
            row.copy_from_slice(&pht[a * dz..(a + 1) * dz]);
            for t in 0..dz {
                let mut v = row[t];
                for u in 0..t {
                    v -= s[t * dz + u] * row[u];
                }
                row[t] = v / s[t * dz + t];
            }
            for t in (0..dz).rev() {
                let mut v = row[t];
                for u in (t + 1)..dz {
                    v -= s[u * dz + t] * row[u];
                }
                row[t] = v / s[t * dz + t];
            }
        }
        // Joseph form P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ
        let mut a_m = vec![0.0; dx * dx];
        for a in 0..dx {
            for c in 0..dx {
                let kh: f64 = (0..dz).map(|b| gain[a * dz + b] * h[b * dx + c]).sum();
                a_m[a * dx + c] = if a == c { 1.0 - kh } else { -kh };
            }
        }
        let mut krk = vec![0.0; dx * dx];
        for a in 0..dx {
            for c in a..dx {
                let mut v = 0.0;
                for b in 0..dz {
                    for e in 0..dz {
                        v += gain[a * dz + b] * r[b * dz + e] * gain[c * dz + e];
                    }
                }
                krk[a * dx + c] = v;
                krk[c * dx + a] = v;
            }
        }
        let mut post = vec![0.0; dx * dx];
        let mut tmp = vec![0.0; dx * dx];
        congruence(&a_m, p, &krk, &mut post, &mut tmp, dx);
        let wpd = pd * pw[i];
        let lognorm = if wpd > 0.0 {
            ln(wpd) - 0.5 * logdet - 0.5 * dz as f64 * LN_2PI
        } else {
            f64::NEG_INFINITY
        };
        let reach = if gamma.is_finite() {
            sqrt(gamma * lam)
        } else {
            f64::INFINITY
        };
        Ok((eta, s, gain, post, lognorm, reach))
    });
    let mut out = Prepared {
        dz,
        eta: Vec::with_capacity(j * dz),
        chol: Vec::with_capacity(j * dz * dz),
        gain: Vec::with_capacity(j * dx * dz),
        post: Vec::with_capacity(j * dx * dx),
        lognorm: Vec::with_capacity(j),
        reach: Vec::with_capacity(j),
    };
    for row in rows {
        let (eta, s, gain, post, lognorm, reach) = row?;
        out.eta.extend_from_slice(&eta);
        out.chol.extend_from_slice(&s);
        out.gain.extend_from_slice(&gain);
        out.post.extend_from_slice(&post);
        out.lognorm.push(lognorm);
        out.reach.push(reach);
    }
    Ok(out)
}

/// Squared Mahalanobis distance `(z − η)ᵀ S⁻¹ (z − η)` with `S = L Lᵀ`.
#[inline(always)]
fn mahal2<const DZ: usize>(z: &[f64], eta: &[f64], l: &[f64], dz: usize) -> f64 {
    let dz = dsz::<DZ>(dz);
    let mut y = [0.0_f64; 8];
    if dz <= 8 {
        let mut acc = 0.0;
        for t in 0..dz {
            let mut v = z[t] - eta[t];
            for u in 0..t {
                v -= l[t * dz + u] * y[u];
            }
            let yt = v / l[t * dz + t];
            y[t] = yt;
            acc += yt * yt;
        }
        acc
    } else {
        let mut yv = vec![0.0; dz];
        let mut acc = 0.0;
        for t in 0..dz {
            let mut v = z[t] - eta[t];
            for u in 0..t {
                v -= l[t * dz + u] * yv[u];
            }
            let yt = v / l[t * dz + t];
            yv[t] = yt;
            acc += yt * yt;
        }
        acc
    }
}

/// Pairs (component j, log numerator) of one measurement, j ascending.
type Pairs = Vec<(usize, f64)>;

fn pairs_plain<const DZ: usize>(prep: &Prepared, z: &[f64], gamma: f64) -> Vec<Pairs> {
    let dz = dsz::<DZ>(prep.dz);
    let j = prep.lognorm.len();
    let m = z.len() / dz;
    par_map(m, m * j, |l| {
        let zl = &z[l * dz..(l + 1) * dz];
        let mut out = Vec::with_capacity(if gamma.is_finite() { 8 } else { j });
        for i in 0..j {
            let d2 = mahal2::<DZ>(
                zl,
                &prep.eta[i * dz..(i + 1) * dz],
                &prep.chol[i * dz * dz..(i + 1) * dz * dz],
                dz,
            );
            if d2 <= gamma {
                out.push((i, prep.lognorm[i] - 0.5 * d2));
            }
        }
        out
    })
}

fn pairs_tree<const DZ: usize>(prep: &Prepared, z: &[f64], gamma: f64) -> Vec<Pairs> {
    let dz = dsz::<DZ>(prep.dz);
    let j = prep.lognorm.len();
    let m = z.len() / dz;
    let tree = KdTree::new(z, dz, &[]);
    // per component (parallel, in order): its measurements inside the gate
    let per_comp: Vec<Vec<(usize, f64)>> = par_map(j, j * 16, |i| {
        let eta = &prep.eta[i * dz..(i + 1) * dz];
        let l_i = &prep.chol[i * dz * dz..(i + 1) * dz * dz];
        let mut cand = Vec::new();
        let mut stack = Vec::new();
        tree.within(eta, prep.reach[i], &mut cand, &mut stack);
        cand.sort_unstable();
        cand.into_iter()
            .filter_map(|l| {
                let d2 = mahal2::<DZ>(&z[l * dz..(l + 1) * dz], eta, l_i, dz);
                (d2 <= gamma).then(|| (l, prep.lognorm[i] - 0.5 * d2))
            })
            .collect()
    });
    // regroup by measurement, components ascending (stable counting sort)
    let mut out: Vec<Pairs> = vec![Vec::new(); m];
    for (i, list) in per_comp.into_iter().enumerate() {
        for (l, lw) in list {
            out[l].push((i, lw));
        }
    }
    out
}

/// Normalize one measurement's pairs in place (log numerators → weights); drop those `≤ prune`
/// (when given) and return the dropped weight.
fn normalize(pairs: &mut Pairs, kappa: f64, prune: Option<f64>) -> f64 {
    let mut mx = if kappa > 0.0 {
        ln(kappa)
    } else {
        f64::NEG_INFINITY
    };
    for &(_, lw) in pairs.iter() {
        mx = mx.max(lw);
    }
    if mx == f64::NEG_INFINITY {
        // κ = 0 and every numerator 0: nothing explains z; the detection terms get weight 0
        for p in pairs.iter_mut() {
            p.1 = 0.0;
        }
    } else {
        let mut sum = if kappa > 0.0 {
            exp(ln(kappa) - mx)
        } else {
            0.0
        };
        for &(_, lw) in pairs.iter() {
            sum += exp(lw - mx);
        }
        let logden = mx + ln(sum);
        for p in pairs.iter_mut() {
            p.1 = exp(p.1 - logden);
        }
    }
    let mut dropped = 0.0;
    if let Some(t) = prune {
        pairs.retain(|&(_, w)| {
            let keep = w > t;
            if !keep {
                dropped += w;
            }
            keep
        });
    }
    dropped
}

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
    if let Some(t) = opts.prune_threshold {
        if !(t.is_finite() && t >= 0.0) {
            return Err(invalid(
                "prune_threshold",
                format!("must be finite and >= 0, got {t}"),
            ));
        }
    }
    let gamma = match opts.gate_probability {
        None => f64::INFINITY,
        Some(pg) => chi2_quantile(pg, dz)?,
    };
    let j = pred.n_components();
    let prep = prepare(pred, model, gamma)?;
    let use_tree = gamma.is_finite() && j * m >= TREE_GATE_MIN_PAIRS;
    let mut pairs = match (dz, use_tree) {
        (1, false) => pairs_plain::<1>(&prep, z, gamma),
        (2, false) => pairs_plain::<2>(&prep, z, gamma),
        (3, false) => pairs_plain::<3>(&prep, z, gamma),
        (_, false) => pairs_plain::<0>(&prep, z, gamma),
        (1, true) => pairs_tree::<1>(&prep, z, gamma),
        (2, true) => pairs_tree::<2>(&prep, z, gamma),
        (3, true) => pairs_tree::<3>(&prep, z, gamma),
        (_, true) => pairs_tree::<0>(&prep, z, gamma),
    };
    let kappa = |l: usize| match clutter {
        Clutter::Constant(k) => k,
        Clutter::PerMeasurement(k) => k[l],
    };
    let dropped_per_z: Vec<f64> = {
        #[cfg(feature = "parallel")]
        {
            if j * m >= PAR_MIN && rayon::current_num_threads() > 1 {
                use rayon::prelude::*;
                pairs
                    .par_iter_mut()
                    .enumerate()
                    .map(|(l, p)| normalize(p, kappa(l), opts.prune_threshold))
                    .collect()
            } else {
                pairs
                    .iter_mut()
                    .enumerate()
                    .map(|(l, p)| normalize(p, kappa(l), opts.prune_threshold))
                    .collect()
            }
        }
        #[cfg(not(feature = "parallel"))]
        {
            pairs
                .iter_mut()
                .enumerate()
                .map(|(l, p)| normalize(p, kappa(l), opts.prune_threshold))
                .collect()
        }
    };
    let mut pruned_weight = 0.0;
    // missed detections
    let q = 1.0 - model.p_detection;
    let (pw, pm, pp) = (pred.weights(), pred.means(), pred.covs());
    let dd = dx * dx;
    let keep_missed: Vec<usize> = (0..j)
        .filter(|&i| {
            let w = q * pw[i];
            match opts.prune_threshold {
                Some(t) if w <= t => {
                    pruned_weight += w;
                    false
                }
                _ => true,
            }
        })
        .collect();
    for d in &dropped_per_z {
        pruned_weight += d;
    }
    let n_out = keep_missed.len() + pairs.iter().map(|p| p.len()).sum::<usize>();
    let mut w = Vec::with_capacity(n_out);
    let mut mean = Vec::with_capacity(n_out * dx);
    let mut cov = Vec::with_capacity(n_out * dd);
    for &i in &keep_missed {
        w.push(q * pw[i]);
        mean.extend_from_slice(&pm[i * dx..(i + 1) * dx]);
        cov.extend_from_slice(&pp[i * dd..(i + 1) * dd]);
    }
    let mut nu = vec![0.0; dz];
    for (l, list) in pairs.iter().enumerate() {
        let zl = &z[l * dz..(l + 1) * dz];
        for &(i, wi) in list {
            w.push(wi);
            for a in 0..dz {
                nu[a] = zl[a] - prep.eta[i * dz + a];
            }
            let g = &prep.gain[i * dx * dz..(i + 1) * dx * dz];
            for a in 0..dx {
                let mut s = pm[i * dx + a];
                for b in 0..dz {
                    s += g[a * dz + b] * nu[b];
                }
                mean.push(s);
            }
            cov.extend_from_slice(&prep.post[i * dd..(i + 1) * dd]);
        }
    }
    Ok(Updated {
        intensity: GaussianMixture::from_parts_unchecked(dx, w, mean, cov),
        pruned_weight,
    })
}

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

fn select(mix: &GaussianMixture, idx: &[usize]) -> GaussianMixture {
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

/// Greedy merging (Vo & Ma, Table II) with threshold `U` on `(m_i − m_j)ᵀ P_i⁻¹ (m_i − m_j)`.
pub fn merge(mix: &GaussianMixture, threshold: f64) -> Result<GaussianMixture> {
    if threshold.is_nan() || threshold < 0.0 {
        return Err(invalid(
            "merge_threshold",
            format!("must be >= 0, got {threshold}"),
        ));
    }
    let d = mix.dim();
    let dd = d * d;
    let n = mix.n_components();
    if n == 0 {
        return Ok(mix.clone());
    }
    // one Cholesky factor per component
    let facs = par_map(n, n * dd * d, |i| -> Result<(Vec<f64>, f64)> {
        let p = mix.cov(i);
        let mut lam = 0.0_f64;
        let mut tr = 0.0;
        for a in 0..d {
            tr += p[a * d + a];
            lam = lam.max((0..d).map(|b| p[a * d + b].abs()).sum());
        }
        let mut l = p.to_vec();
        cholesky::<0>(&mut l, d).ok_or_else(|| Error::NotPositiveDefinite {
            arg: "intensity.covs".into(),
            index: i,
        })?;
        Ok((l, lam.min(tr)))
    });
    let mut chol = Vec::with_capacity(n * dd);
    let mut reach = Vec::with_capacity(n);
    for f in facs {
        let (l, lam) = f?;
        chol.extend_from_slice(&l);
        reach.push(if threshold.is_finite() {
            sqrt(threshold * lam)
        } else {
            f64::INFINITY
        });
    }
    let wts = mix.weights();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| wts[b].total_cmp(&wts[a])); // stable: ties keep index order
    let mut removed = vec![false; n];
    let use_tree = n >= TREE_MERGE_MIN && threshold.is_finite();
    let mut tree = if use_tree {
        Some(KdTree::new(mix.means(), d, &reach))
    } else {
        None
    };
    let mut cand = Vec::new();
    let mut stack = Vec::new();
    let mut group: Vec<usize> = Vec::new();
    let mut w_out = Vec::new();
    let mut m_out = Vec::new();
    let mut p_out = Vec::new();
    let mut diff = vec![0.0; d];
    let mut y = vec![0.0; d];
    for &jh in &order {
        if removed[jh] {
            continue;
        }
        let mj = mix.mean(jh);
        cand.clear();
        match &tree {
            Some(t) => t.reaching(mj, &mut cand, &mut stack),
            None => cand.extend((0..n).filter(|&i| !removed[i])),
        }
        group.clear();
        for &i in &cand {
            let mi = mix.mean(i);
            for a in 0..d {
                diff[a] = mi[a] - mj[a];
            }
            // ‖L_i⁻¹ (m_i − m_j)‖²
            let l = &chol[i * dd..(i + 1) * dd];
            let mut acc = 0.0;
            for t in 0..d {
                let mut v = diff[t];
                for u in 0..t {
                    v -= l[t * d + u] * y[u];
                }
                y[t] = v / l[t * d + t];
                acc += y[t] * y[t];
            }
            if acc <= threshold || i == jh {
                group.push(i);
            }
        }
        group.sort_unstable();
        let wsum: f64 = group.iter().map(|&i| wts[i]).sum();
        // all-zero weights: an unweighted average (the weighted one is 0/0)
        let coef = |i: usize| {
            if wsum > 0.0 {
                wts[i] / wsum
            } else {
                1.0 / group.len() as f64
            }
        };
        let mut mbar = vec![0.0; d];
        for &i in &group {
            let c = coef(i);
            for a in 0..d {
                mbar[a] += c * mix.mean(i)[a];
            }
        }
        let mut pbar = vec![0.0; dd];
        for &i in &group {
            let c = coef(i);
            let (mi, pi) = (mix.mean(i), mix.cov(i));
            for a in 0..d {
                let ea = mbar[a] - mi[a];
                for b in 0..d {
                    pbar[a * d + b] += c * (pi[a * d + b] + ea * (mbar[b] - mi[b]));
                }
            }
        }
        for a in 0..d {
            for b in (a + 1)..d {
                let v = 0.5 * (pbar[a * d + b] + pbar[b * d + a]);
                pbar[a * d + b] = v;
                pbar[b * d + a] = v;
            }
        }
        for &i in &group {
            removed[i] = true;
            if let Some(t) = tree.as_mut() {
                t.remove(i);
            }
        }
        w_out.push(wsum);
        m_out.extend_from_slice(&mbar);
        p_out.extend_from_slice(&pbar);
    }
    Ok(GaussianMixture::from_parts_unchecked(
        d, w_out, m_out, p_out,
    ))
}

/// Keep the `max_components` heaviest components (sorted by weight, descending, stable), or the
/// mixture unchanged if it has no more; returns the dropped weight.
pub fn cap(mix: &GaussianMixture, max_components: usize) -> (GaussianMixture, f64) {
    let n = mix.n_components();
    if n <= max_components {
        return (mix.clone(), 0.0);
    }
    let wts = mix.weights();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| wts[b].total_cmp(&wts[a]));
    let dropped = order[max_components..].iter().map(|&i| wts[i]).sum();
    (select(mix, &order[..max_components]), dropped)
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

/// Multi-target state estimate: `floor(w + 0.5)` copies of the mean of each component with
/// `w > 0.5`, in component order (n·d values).
pub fn extract(mix: &GaussianMixture) -> Vec<f64> {
    let mut out = Vec::new();
    for i in 0..mix.n_components() {
        let w = mix.weights()[i];
        if w > 0.5 {
            let copies = floor(w + 0.5) as usize;
            for _ in 0..copies {
                out.extend_from_slice(mix.mean(i));
            }
        }
    }
    out
}

/// A GM-PHD filter: model, reduction parameters and the current intensity.
#[derive(Debug, Clone)]
pub struct GmPhdFilter {
    model: PhdModel,
    prune_threshold: f64,
    merge_threshold: f64,
    max_components: usize,
    gate_probability: Option<f64>,
    intensity: GaussianMixture,
    pruned_weight: f64,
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
        if let Some(p) = gate_probability {
            chi2_quantile(p, model.dim_z)?;
        }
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
            intensity,
            pruned_weight: 0.0,
        })
    }

    /// The model.
    pub fn model(&self) -> &PhdModel {
        &self.model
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
        self.intensity = predict(&self.intensity, &self.model)?;
        Ok(())
    }
    /// Update with `z` (M·dz); with `reduce`, prune (fused), merge and cap.
    pub fn update(&mut self, z: &[f64], clutter: Clutter<'_>, reduce: bool) -> Result<()> {
        let opts = UpdateOptions {
            gate_probability: self.gate_probability,
            prune_threshold: reduce.then_some(self.prune_threshold),
        };
        let up = update(&self.intensity, &self.model, z, clutter, opts)?;
        if reduce {
            let merged = merge(&up.intensity, self.merge_threshold)?;
            let (capped, dropped) = cap(&merged, self.max_components);
            self.intensity = capped;
            self.pruned_weight = up.pruned_weight + dropped;
        } else {
            self.intensity = up.intensity;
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
    /// Predict then update (with reduction).
    pub fn step(&mut self, z: &[f64], clutter: Clutter<'_>) -> Result<()> {
        self.predict()?;
        self.update(z, clutter, true)
    }
    /// State estimate (see [`extract`]).
    pub fn extract(&self) -> Vec<f64> {
        extract(&self.intensity)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn eye(d: usize, s: f64) -> Vec<f64> {
        (0..d * d)
            .map(|k| if k % (d + 1) == 0 { s } else { 0.0 })
            .collect()
    }

    fn cv_model(clutter_birth: bool) -> PhdModel {
        // 1-D constant velocity, position measured
        let f = vec![1.0, 1.0, 0.0, 1.0];
        let q = vec![0.25, 0.5, 0.5, 1.0]; // singular PSD
        let birth = if clutter_birth {
            GaussianMixture::new(2, vec![0.1], vec![0.0, 0.0], eye(2, 100.0)).unwrap()
        } else {
            GaussianMixture::new(2, vec![], vec![], vec![]).unwrap()
        };
        PhdModel::new(
            2,
            1,
            f,
            q,
            vec![1.0, 0.0],
            vec![1.0],
            0.99,
            0.9,
            birth,
            vec![],
        )
        .unwrap()
    }

    #[test]
    fn single_target_single_measurement_closed_form() {
        let model = cv_model(false);
        let prior = GaussianMixture::new(2, vec![1.0], vec![0.0, 1.0], eye(2, 1.0)).unwrap();
        let pred = predict(&prior, &model).unwrap();
        assert_eq!(pred.n_components(), 1);
        assert!((pred.weights()[0] - 0.99).abs() < 1e-15);
        assert_eq!(pred.mean(0), &[1.0, 1.0]);
        // P = F I Fᵀ + Q = [[2,1],[1,1]] + Q
        assert_eq!(pred.cov(0), &[2.25, 1.5, 1.5, 2.0]);
        let kappa = 0.01;
        let up = update(
            &pred,
            &model,
            &[1.5],
            Clutter::Constant(kappa),
            UpdateOptions::default(),
        )
        .unwrap()
        .intensity;
        assert_eq!(up.n_components(), 2);
        let s: f64 = 2.25 + 1.0;
        let qz = (-0.5 * 0.25 / s).exp() / (2.0 * core::f64::consts::PI * s).sqrt();
        let num = 0.9 * 0.99 * qz;
        assert!((up.weights()[0] - 0.1 * 0.99).abs() < 1e-15);
        assert!((up.weights()[1] - num / (kappa + num)).abs() < 1e-14);
        let k0 = 2.25 / s;
        assert!((up.mean(1)[0] - (1.0 + k0 * 0.5)).abs() < 1e-14);
        assert!((up.cov(1)[0] - (2.25 - k0 * 2.25)).abs() < 1e-13);
    }

    #[test]
    fn gating_tree_equals_plain() {
        // many components on a line and many measurements: tree path vs a wide-gate plain path
        let model = cv_model(true);
        let n = 120;
        let w = vec![0.7; n];
        let means: Vec<f64> = (0..n).flat_map(|i| [i as f64 * 3.0, 0.0]).collect();
        let covs: Vec<f64> = (0..n).flat_map(|_| eye(2, 1.0)).collect();
        let pred = GaussianMixture::new(2, w, means, covs).unwrap();
        let z: Vec<f64> = (0..80).map(|l| l as f64 * 4.4 + 0.3).collect();
        let opts = UpdateOptions {
            gate_probability: Some(0.999),
            prune_threshold: None,
        };
        let tree = update(&pred, &model, &z, Clutter::Constant(1e-3), opts).unwrap();
        assert!(n * 80 >= TREE_GATE_MIN_PAIRS);
        // plain path, forced: call the plain pair builder directly
        let gamma = chi2_quantile(0.999, 1).unwrap();
        let prep = prepare(&pred, &model, gamma).unwrap();
        let a = pairs_plain::<1>(&prep, &z, gamma);
        let b = pairs_tree::<1>(&prep, &z, gamma);
        assert_eq!(a, b);
        assert!(tree.intensity.n_components() > n);
    }

    #[test]
    fn merge_tree_equals_plain() {
        let d = 2;
        let n = 300;
        let mut s = 11u64;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64) / ((1u64 << 53) as f64)
        };
        let w: Vec<f64> = (0..n).map(|_| rnd()).collect();
        let means: Vec<f64> = (0..n * d).map(|_| rnd() * 40.0).collect();
        let covs: Vec<f64> = (0..n)
            .flat_map(|_| {
                let a = 0.2 + rnd() * 3.0;
                let b = 0.2 + rnd() * 3.0;
                let c = (rnd() - 0.5) * (a * b).sqrt();
                [a, c, c, b]
            })
            .collect();
        let mix = GaussianMixture::new(d, w, means, covs).unwrap();
        let fast = merge(&mix, 4.0).unwrap();
        // plain: threshold given as finite but n forced below the tree size by merging in pieces
        // is not equivalent; instead compare with an explicit O(n²) implementation
        let plain = merge_plain(&mix, 4.0);
        assert_eq!(fast, plain);
        assert!(fast.n_components() < n);
    }

    fn merge_plain(mix: &GaussianMixture, u: f64) -> GaussianMixture {
        let d = mix.dim();
        let n = mix.n_components();
        let wts = mix.weights();
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| wts[b].total_cmp(&wts[a]));
        let mut removed = vec![false; n];
        let (mut wo, mut mo, mut po) = (vec![], vec![], vec![]);
        for &j in &order {
            if removed[j] {
                continue;
            }
            let group: Vec<usize> = (0..n)
                .filter(|&i| !removed[i])
                .filter(|&i| {
                    let pi = nalgebra::DMatrix::from_row_slice(d, d, mix.cov(i));
                    let e = nalgebra::DVector::from_iterator(
                        d,
                        (0..d).map(|a| mix.mean(i)[a] - mix.mean(j)[a]),
                    );
                    let l = pi.cholesky().unwrap();
                    let y = l.l().solve_lower_triangular(&e).unwrap();
                    y.norm_squared() <= u || i == j
                })
                .collect();
            let sub = select(mix, &group);
            // the fast path's arithmetic on the group (same order) via a single-group merge
            let one = merge(&sub, f64::INFINITY).unwrap();
            for &i in &group {
                removed[i] = true;
            }
            wo.push(one.weights()[0]);
            mo.extend_from_slice(one.mean(0));
            po.extend_from_slice(one.cov(0));
        }
        GaussianMixture::from_parts_unchecked(d, wo, mo, po)
    }

    #[test]
    fn extract_rounds_half_up() {
        let mix = GaussianMixture::new(
            1,
            vec![0.5, 0.51, 1.5, 2.49],
            vec![0.0, 1.0, 2.0, 3.0],
            vec![1.0; 4],
        )
        .unwrap();
        assert_eq!(extract(&mix), vec![1.0, 2.0, 2.0, 3.0, 3.0]);
    }

    #[test]
    fn bad_input_is_an_error() {
        let model = cv_model(true);
        let pred = predict(
            &GaussianMixture::new(2, vec![], vec![], vec![]).unwrap(),
            &model,
        )
        .unwrap();
        assert!(
            update(
                &pred,
                &model,
                &[f64::NAN],
                Clutter::Constant(1.0),
                UpdateOptions::default()
            )
            .is_err()
        );
        assert!(
            update(
                &pred,
                &model,
                &[1.0],
                Clutter::Constant(-1.0),
                UpdateOptions::default()
            )
            .is_err()
        );
        assert!(
            update(
                &pred,
                &model,
                &[1.0],
                Clutter::PerMeasurement(&[]),
                UpdateOptions::default()
            )
            .is_err()
        );
        let e = PhdModel::new(
            2,
            1,
            vec![1.0; 4],
            vec![1.0, 0.0, 0.0, -1.0],
            vec![1.0, 0.0],
            vec![1.0],
            0.9,
            0.9,
            pred.clone(),
            vec![],
        );
        assert!(matches!(e, Err(Error::InvalidValue { .. })));
        let e = PhdModel::new(
            2,
            1,
            vec![1.0; 4],
            eye(2, 1.0),
            vec![1.0, 0.0],
            vec![1.0],
            0.9,
            1.5,
            pred,
            vec![],
        );
        assert!(e.is_err());
        // empty scan and empty intensity work
        let empty = GaussianMixture::new(2, vec![], vec![], vec![]).unwrap();
        let up = update(
            &empty,
            &model,
            &[],
            Clutter::Constant(1.0),
            UpdateOptions::default(),
        )
        .unwrap();
        assert_eq!(up.intensity.n_components(), 0);
    }
}
