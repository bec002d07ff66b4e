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
use crate::small::{cholesky, dsz, lower_inverse};
use crate::stats::chi2_quantile;

/// Below this many component–measurement pairs, gating scans all pairs (the tree costs more).
const TREE_GATE_MIN_PAIRS: usize = 4096;
/// Below this many components, merging scans all pairs.
const TREE_MERGE_MIN: usize = 64;
/// Below this much work (≈ flops; each site estimates its own), stay on one thread. A parallel
/// region first has to wake rayon's sleeping workers, which costs ~100 µs on a 2-vCPU VM, and on that
/// machine regions of a few milliseconds still lost (measured: with a threshold of 256 units the scan
/// at N = 1000 ran 40 % slower on two threads than on one; with 2·10⁶ units the gated scan at
/// N = 5000 still ran ~10 % slower), so only regions of ≈ 8·10⁶ units (≈ 5 ms at the measured
/// ~0.7 ns per unit) are split — e.g. the ungated scan at N = 1000, 1.65× faster on two threads.
#[cfg(feature = "parallel")]
const PAR_MIN: usize = 1 << 23;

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
    pub(crate) dim_x: usize,
    pub(crate) dim_z: usize,
    pub(crate) f: Vec<f64>,
    pub(crate) q: Vec<f64>,
    pub(crate) h: Vec<f64>,
    pub(crate) r: Vec<f64>,
    pub(crate) p_survival: f64,
    pub(crate) p_detection: f64,
    pub(crate) birth: GaussianMixture,
    pub(crate) spawn: Vec<SpawnTerm>,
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

/// Components per parallel task.
const CHUNK: usize = 64;

/// Run `f(first_component, a_chunk, b_chunk)` over chunks of [`CHUNK`] components of two
/// per-component arrays (`la`, `lb` values per component), in parallel when the work is large.
fn for_chunks2<F>(
    a: &mut [f64],
    la: usize,
    b: &mut [f64],
    lb: usize,
    work: usize,
    f: F,
) -> Result<()>
where
    F: Fn(usize, &mut [f64], &mut [f64]) -> Result<()> + Sync + Send,
{
    let (ca, cb) = (CHUNK * la.max(1), CHUNK * lb.max(1));
    #[cfg(feature = "parallel")]
    {
        if work >= PAR_MIN && rayon::current_num_threads() > 1 {
            use rayon::prelude::*;
            return a
                .par_chunks_mut(ca)
                .zip(b.par_chunks_mut(cb))
                .enumerate()
                .try_for_each(|(c, (x, y))| f(c * CHUNK, x, y));
        }
    }
    let _ = work;
    for (c, (x, y)) in a.chunks_mut(ca).zip(b.chunks_mut(cb)).enumerate() {
        f(c * CHUNK, x, y)?;
    }
    Ok(())
}

/// `out = A X Aᵀ + (Q + Qᵀ)/2` (all d×d row-major), exactly symmetric (the upper triangle is
/// computed and mirrored); `tmp` d×d scratch.
#[inline(always)]
pub(crate) fn congruence<const D: usize>(
    a: &[f64],
    x: &[f64],
    q: &[f64],
    out: &mut [f64],
    tmp: &mut [f64],
    d: usize,
) {
    let d = dsz::<D>(d);
    let (a, x, q) = (&a[..d * d], &x[..d * d], &q[..d * d]);
    let (out, tmp) = (&mut out[..d * d], &mut tmp[..d * d]);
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

/// Affine image of every prior component into `means`/`covs` (J·dx, J·dx²).
fn affine_all<const D: usize>(
    prior: &GaussianMixture,
    fm: &[f64],
    off: Option<&[f64]>,
    q: &[f64],
    means: &mut [f64],
    covs: &mut [f64],
) -> Result<()> {
    let dx = dsz::<D>(prior.dim());
    let dd = dx * dx;
    let (pm, pp) = (prior.means(), prior.covs());
    for_chunks2(
        means,
        dx,
        covs,
        dd,
        prior.n_components() * dd * dx,
        |first, mc, cc| {
            let mut tmp = vec![0.0; dd];
            for (k, (mo, co)) in mc.chunks_mut(dx).zip(cc.chunks_mut(dd)).enumerate() {
                let i = first + k;
                let mi = &pm[i * dx..(i + 1) * dx];
                for r in 0..dx {
                    let mut s = off.map_or(0.0, |o| o[r]);
                    for c in 0..dx {
                        s += fm[r * dx + c] * mi[c];
                    }
                    mo[r] = s;
                }
                congruence::<D>(fm, &pp[i * dd..(i + 1) * dd], q, co, &mut tmp, dx);
            }
            Ok(())
        },
    )
}

/// The GM-PHD prediction (births, spawns, survivors — in that order).
pub fn predict(prior: &GaussianMixture, model: &PhdModel) -> Result<GaussianMixture> {
    predict_with_input(prior, model, None)
}

/// The GM-PHD prediction with a known input per prior component: `offsets` (J·dx) is added to
/// the survivors' predicted means, `m_j' = F m_j + offset_j` (e.g. `B u_j` for a controlled agent
/// whose command is known). Births and spawns are unaffected.
pub fn predict_with_input(
    prior: &GaussianMixture,
    model: &PhdModel,
    offsets: Option<&[f64]>,
) -> Result<GaussianMixture> {
    let dx = model.dim_x;
    if prior.dim() != dx {
        return Err(shape_err(
            "intensity",
            format!("a mixture of dimension {dx}"),
            format!("dimension {}", prior.dim()),
        ));
    }
    let j = prior.n_components();
    if let Some(o) = offsets {
        check_len("offsets", o, j * dx, format!("({j}, {dx})"))?;
        check_finite("offsets", o)?;
    }
    let nb = model.birth.n_components();
    let dd = dx * dx;
    let blocks = model.spawn.len() + 1;
    let total = nb + blocks * j;
    let mut w = Vec::with_capacity(total);
    let mut m = vec![0.0; total * dx];
    let mut p = vec![0.0; total * dd];
    w.extend_from_slice(model.birth.weights());
    m[..nb * dx].copy_from_slice(model.birth.means());
    p[..nb * dd].copy_from_slice(model.birth.covs());
    let terms = model
        .spawn
        .iter()
        .map(|s| (&s.f[..], Some(&s.d[..]), &s.q[..], s.weight))
        .chain(core::iter::once((
            &model.f[..],
            None,
            &model.q[..],
            model.p_survival,
        )));
    for (b, (fm, off, q, scale)) in terms.enumerate() {
        let o = nb + b * j;
        let (mb, pb) = (&mut m[o * dx..(o + j) * dx], &mut p[o * dd..(o + j) * dd]);
        match dx {
            2 => affine_all::<2>(prior, fm, off, q, mb, pb)?,
            4 => affine_all::<4>(prior, fm, off, q, mb, pb)?,
            6 => affine_all::<6>(prior, fm, off, q, mb, pb)?,
            _ => affine_all::<0>(prior, fm, off, q, mb, pb)?,
        }
        w.extend(prior.weights().iter().map(|wi| scale * wi));
    }
    if let Some(o) = offsets {
        let surv = &mut m[(nb + model.spawn.len() * j) * dx..];
        for (a, b) in surv.iter_mut().zip(o) {
            *a += b;
        }
    }
    Ok(GaussianMixture::from_parts_unchecked(dx, w, m, p))
}

/// Per-component quantities of an update that do not depend on z, in two arrays:
/// `hot` (read in the component × measurement loop): `η = H m` (dz), `L⁻¹` with `S = L Lᵀ`
/// (dz², lower, row-major), `ln(p_d w) − ½ ln det S − ½ dz ln 2π` (−∞ when `p_d w = 0`) and the
/// Euclidean bound `sqrt(γ λ̄(S))` of the gate ellipsoid; `cold`: `K` (dx·dz) and `P⁺` (dx²).
struct Prepared {
    dz: usize,
    dx: usize,
    hot: Vec<f64>,
    cold: Vec<f64>,
}

impl Prepared {
    #[inline(always)]
    fn hot_len(dz: usize) -> usize {
        dz + dz * dz + 2
    }
    #[inline(always)]
    fn cold_len(dx: usize, dz: usize) -> usize {
        dx * dz + dx * dx
    }
    #[inline(always)]
    fn n(&self) -> usize {
        self.hot.len() / Self::hot_len(self.dz)
    }
    #[inline(always)]
    fn hot(&self, i: usize) -> &[f64] {
        let l = Self::hot_len(self.dz);
        &self.hot[i * l..(i + 1) * l]
    }
    #[inline(always)]
    fn eta(&self, i: usize) -> &[f64] {
        &self.hot(i)[..self.dz]
    }
    #[inline(always)]
    fn lognorm(&self, i: usize) -> f64 {
        self.hot(i)[self.dz + self.dz * self.dz]
    }
    #[inline(always)]
    fn reach(&self, i: usize) -> f64 {
        self.hot(i)[self.dz + self.dz * self.dz + 1]
    }
    #[inline(always)]
    fn gain(&self, i: usize) -> &[f64] {
        let l = Self::cold_len(self.dx, self.dz);
        &self.cold[i * l..i * l + self.dx * self.dz]
    }
    #[inline(always)]
    fn post(&self, i: usize) -> &[f64] {
        let l = Self::cold_len(self.dx, self.dz);
        &self.cold[i * l + self.dx * self.dz..(i + 1) * l]
    }
}

/// Fill one component's hot and cold records. `sc` is scratch of at least 4·dx² + 3·dx·dz + 2·dz²
/// values. Returns false if `S` is not positive definite.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) fn prepare_one<const DX: usize, const DZ: usize>(
    h: &[f64],
    r: &[f64],
    m: &[f64],
    p: &[f64],
    wpd: f64,
    gamma: f64,
    hot: &mut [f64],
    cold: &mut [f64],
    sc: &mut [f64],
    dx: usize,
    dz: usize,
) -> bool {
    let (dx, dz) = (dsz::<DX>(dx), dsz::<DZ>(dz));
    let (h, r, m, p) = (&h[..dz * dx], &r[..dz * dz], &m[..dx], &p[..dx * dx]);
    let (pht, rest) = sc.split_at_mut(dx * dz);
    let (s, rest) = rest.split_at_mut(dz * dz);
    let (a_m, rest) = rest.split_at_mut(dx * dx);
    let (krk, rest) = rest.split_at_mut(dx * dx);
    let (tmp, _) = rest.split_at_mut(dx * dx);
    let (eta, rest) = hot.split_at_mut(dz);
    let (linv, tail) = rest.split_at_mut(dz * dz);
    for a in 0..dz {
        let mut v = 0.0;
        for c in 0..dx {
            v += h[a * dx + c] * m[c];
        }
        eta[a] = v;
    }
    for a in 0..dx {
        for b in 0..dz {
            let mut v = 0.0;
            for c in 0..dx {
                v += p[a * dx + c] * h[b * dx + c];
            }
            pht[a * dz + b] = v;
        }
    }
    for a in 0..dz {
        for b in a..dz {
            let mut v = 0.0;
            for c in 0..dx {
                v += h[a * dx + c] * pht[c * dz + b];
            }
            v += 0.5 * (r[a * dz + b] + r[b * dz + a]);
            s[a * dz + b] = v;
            s[b * dz + a] = v;
        }
    }
    let mut lam = 0.0_f64; // λ_max bound: min(trace, max absolute row sum)
    let mut tr = 0.0;
    for a in 0..dz {
        tr += s[a * dz + a];
        let mut rs = 0.0;
        for b in 0..dz {
            rs += s[a * dz + b].abs();
        }
        lam = lam.max(rs);
    }
    let lam = lam.min(tr);
    let Some(logdet) = cholesky::<DZ>(s, dz) else {
        return false;
    };
    lower_inverse::<DZ>(s, dz, linv);
    tail[0] = if wpd > 0.0 {
        ln(wpd) - 0.5 * logdet - 0.5 * dz as f64 * LN_2PI
    } else {
        f64::NEG_INFINITY
    };
    tail[1] = if gamma.is_finite() {
        sqrt(gamma * lam)
    } else {
        f64::INFINITY
    };
    // K = PHt S⁻¹ = PHt L⁻ᵀ L⁻¹
    let (gain, post) = cold.split_at_mut(dx * dz);
    for a in 0..dx {
        let row = &pht[a * dz..(a + 1) * dz];
        for b in 0..dz {
            // (S⁻¹)_{cb} = Σ_t Linv[t,c] Linv[t,b], t ≥ max(c, b)
            let mut v = 0.0;
            for c in 0..dz {
                let mut sinv = 0.0;
                for t in c.max(b)..dz {
                    sinv += linv[t * dz + c] * linv[t * dz + b];
                }
                v += row[c] * sinv;
            }
            gain[a * dz + b] = v;
        }
    }
    // Joseph form P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ
    for a in 0..dx {
        for c in 0..dx {
            let mut kh = 0.0;
            for b in 0..dz {
                kh += gain[a * dz + b] * h[b * dx + c];
            }
            a_m[a * dx + c] = if a == c { 1.0 - kh } else { -kh };
        }
    }
    for a in 0..dx {
        for c in a..dx {
            let mut v = 0.0;
            for b in 0..dz {
                let mut rk = 0.0;
                for e in 0..dz {
                    rk += r[b * dz + e] * gain[c * dz + e];
                }
                v += gain[a * dz + b] * rk;
            }
            krk[a * dx + c] = v;
            krk[c * dx + a] = v;
        }
    }
    congruence::<DX>(a_m, p, krk, post, tmp, dx);
    true
}

fn prepare_dims<const DX: usize, const DZ: usize>(
    pred: &GaussianMixture,
    model: &PhdModel,
    gamma: f64,
) -> Result<Prepared> {
    let (dx, dz) = (model.dim_x, model.dim_z);
    let j = pred.n_components();
    let (hl, cl) = (Prepared::hot_len(dz), Prepared::cold_len(dx, dz));
    let mut hot = vec![0.0; j * hl];
    let mut cold = vec![0.0; j * cl];
    let (pw, pm, pp) = (pred.weights(), pred.means(), pred.covs());
    let pd = model.p_detection;
    let (h, r) = (&model.h[..], &model.r[..]);
    for_chunks2(
        &mut hot,
        hl,
        &mut cold,
        cl,
        j * dx * dx * dx,
        |first, hc, cc| {
            let mut sc = vec![0.0; 4 * dx * dx + 3 * dx * dz + 2 * dz * dz];
            for (k, (ho, co)) in hc.chunks_mut(hl).zip(cc.chunks_mut(cl)).enumerate() {
                let i = first + k;
                let ok = prepare_one::<DX, DZ>(
                    h,
                    r,
                    &pm[i * dx..(i + 1) * dx],
                    &pp[i * dx * dx..(i + 1) * dx * dx],
                    pd * pw[i],
                    gamma,
                    ho,
                    co,
                    &mut sc,
                    dx,
                    dz,
                );
                if !ok {
                    return Err(Error::NotPositiveDefinite {
                        arg: "innovation covariance H P Hᵀ + R of component".into(),
                        index: i,
                    });
                }
            }
            Ok(())
        },
    )?;
    Ok(Prepared { dz, dx, hot, cold })
}

fn prepare(pred: &GaussianMixture, model: &PhdModel, gamma: f64) -> Result<Prepared> {
    match (model.dim_x, model.dim_z) {
        (6, 3) => prepare_dims::<6, 3>(pred, model, gamma),
        (4, 2) => prepare_dims::<4, 2>(pred, model, gamma),
        (2, 1) => prepare_dims::<2, 1>(pred, model, gamma),
        (6, _) => prepare_dims::<6, 0>(pred, model, gamma),
        _ => prepare_dims::<0, 0>(pred, model, gamma),
    }
}

/// Moment-matched merge of the components `group` (ascending indices) of a mixture stored flat
/// (`w`, `m` (·d), `p` (·d²)): writes the mean and covariance (with the spread-of-means term,
/// exactly symmetric) and returns the total weight. All-zero weights give the unweighted average.
pub(crate) fn merge_group(
    d: usize,
    group: &[usize],
    w: &[f64],
    m: &[f64],
    p: &[f64],
    mbar: &mut [f64],
    pbar: &mut [f64],
) -> f64 {
    let dd = d * d;
    let wsum: f64 = group.iter().map(|&i| w[i]).sum();
    let coef = |i: usize| {
        if wsum > 0.0 {
            w[i] / wsum
        } else {
            1.0 / group.len() as f64
        }
    };
    mbar[..d].fill(0.0);
    for &i in group {
        let c = coef(i);
        for a in 0..d {
            mbar[a] += c * m[i * d + a];
        }
    }
    pbar[..dd].fill(0.0);
    for &i in group {
        let c = coef(i);
        let (mi, pi) = (&m[i * d..(i + 1) * d], &p[i * dd..(i + 1) * dd]);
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
    wsum
}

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

/// Pairs (component j, log numerator, later weight) of one measurement, j ascending.
type Pairs = Vec<(u32, f64)>;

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

/// Turn log numerators into weights in place; with `prune`, keep only `w > prune` and return the
/// dropped weight.
fn finalize(pairs: &mut Pairs, kappa: f64, prune: Option<f64>) -> f64 {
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
            0.0
        }
        Some(t) => {
            // w > t  ⇔ (up to rounding) lw − logden > ln t: skip the exp for clear rejects
            let cut = if t > 0.0 {
                ln(t) - 1e-9
            } else {
                f64::NEG_INFINITY
            };
            let mut kept = 0.0;
            let before = pairs.len();
            pairs.retain_mut(|p| {
                if !logden.is_finite() || p.1 - logden <= cut {
                    return false;
                }
                let w = exp(p.1 - logden);
                p.1 = w;
                if w > t {
                    kept += w;
                    true
                } else {
                    false
                }
            });
            // dropped mass = this measurement's detection mass minus what was kept (exactly 0 when
            // nothing was dropped, not a rounding residue)
            if pairs.len() == before {
                0.0
            } else {
                (total - kept).max(0.0)
            }
        }
    }
}

fn pairs_plain<const DZ: usize>(
    prep: &Prepared,
    z: &[f64],
    gamma: f64,
    kappa: &(dyn Fn(usize) -> f64 + Sync),
    prune: Option<f64>,
) -> Vec<(Pairs, f64)> {
    let dz = dsz::<DZ>(prep.dz);
    let j = prep.n();
    let m = z.len() / dz;
    let hl = Prepared::hot_len(dz);
    par_map(m, m * j * 16, |l| {
        let zl = &z[l * dz..(l + 1) * dz];
        let mut out: Pairs = Vec::with_capacity(if gamma.is_finite() || prune.is_some() {
            8
        } else {
            j
        });
        for (i, rec) in prep.hot.chunks_exact(hl).enumerate() {
            let d2 = mahal2::<DZ>(zl, &rec[..dz], &rec[dz..dz + dz * dz], dz);
            if d2 <= gamma {
                out.push((i as u32, rec[dz + dz * dz] - 0.5 * d2));
            }
        }
        let dropped = finalize(&mut out, kappa(l), prune);
        (out, dropped)
    })
}

fn pairs_tree<const DZ: usize>(
    prep: &Prepared,
    z: &[f64],
    gamma: f64,
    kappa: &(dyn Fn(usize) -> f64 + Sync),
    prune: Option<f64>,
) -> Vec<(Pairs, f64)> {
    let dz = dsz::<DZ>(prep.dz);
    let j = prep.n();
    let m = z.len() / dz;
    let tree = KdTree::new(z, dz, &[]);
    // per component (parallel, in order): its measurements inside the gate
    // (a gate query costs about a microsecond: ~10³ units)
    let per_comp: Vec<Vec<(u32, f64)>> = par_map(j, j * 1024, |i| {
        let rec = prep.hot(i);
        let (eta, linv) = (&rec[..dz], &rec[dz..dz + dz * dz]);
        let mut cand = Vec::new();
        let mut stack = Vec::new();
        tree.within(eta, prep.reach(i), &mut cand, &mut stack);
        cand.sort_unstable();
        cand.into_iter()
            .filter_map(|l| {
                let d2 = mahal2::<DZ>(&z[l * dz..(l + 1) * dz], eta, linv, dz);
                (d2 <= gamma).then(|| (l as u32, prep.lognorm(i) - 0.5 * d2))
            })
            .collect()
    });
    // regroup by measurement, components ascending (stable counting sort)
    let mut out: Vec<Pairs> = vec![Vec::new(); m];
    for (i, list) in per_comp.into_iter().enumerate() {
        for (l, lw) in list {
            out[l as usize].push((i as u32, lw));
        }
    }
    #[cfg(feature = "parallel")]
    {
        if m * 64 >= PAR_MIN && rayon::current_num_threads() > 1 {
            use rayon::prelude::*;
            return out
                .into_par_iter()
                .enumerate()
                .map(|(l, mut p)| {
                    let d = finalize(&mut p, kappa(l), prune);
                    (p, d)
                })
                .collect();
        }
    }
    out.into_iter()
        .enumerate()
        .map(|(l, mut p)| {
            let d = finalize(&mut p, kappa(l), prune);
            (p, d)
        })
        .collect()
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
    let gamma = match opts.gate_probability {
        None => f64::INFINITY,
        Some(pg) => chi2_quantile(pg, model.dim_z)?,
    };
    update_gamma(pred, model, z, clutter, opts.prune_threshold, gamma)
}

/// [`update`] with the gate given as the χ² threshold `gamma` (∞: no gating), so that a filter
/// computes the quantile once, not every scan.
fn update_gamma(
    pred: &GaussianMixture,
    model: &PhdModel,
    z: &[f64],
    clutter: Clutter<'_>,
    prune_threshold: Option<f64>,
    gamma: f64,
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
    if let Some(t) = prune_threshold {
        if !(t.is_finite() && t >= 0.0) {
            return Err(invalid(
                "prune_threshold",
                format!("must be finite and >= 0, got {t}"),
            ));
        }
    }
    let j = pred.n_components();
    let prep = prepare(pred, model, gamma)?;
    let use_tree = gamma.is_finite() && j * m >= TREE_GATE_MIN_PAIRS;
    let kappa = move |l: usize| match clutter {
        Clutter::Constant(k) => k,
        Clutter::PerMeasurement(k) => k[l],
    };
    let pairs = match (dz, use_tree) {
        (1, false) => pairs_plain::<1>(&prep, z, gamma, &kappa, prune_threshold),
        (2, false) => pairs_plain::<2>(&prep, z, gamma, &kappa, prune_threshold),
        (3, false) => pairs_plain::<3>(&prep, z, gamma, &kappa, prune_threshold),
        (_, false) => pairs_plain::<0>(&prep, z, gamma, &kappa, prune_threshold),
        (1, true) => pairs_tree::<1>(&prep, z, gamma, &kappa, prune_threshold),
        (2, true) => pairs_tree::<2>(&prep, z, gamma, &kappa, prune_threshold),
        (3, true) => pairs_tree::<3>(&prep, z, gamma, &kappa, prune_threshold),
        (_, true) => pairs_tree::<0>(&prep, z, gamma, &kappa, prune_threshold),
    };
    let mut pruned_weight = 0.0;
    // missed detections
    let q = 1.0 - model.p_detection;
    let (pw, pm, pp) = (pred.weights(), pred.means(), pred.covs());
    let dd = dx * dx;
    let keep_missed: Vec<usize> = (0..j)
        .filter(|&i| {
            let w = q * pw[i];
            match prune_threshold {
                Some(t) if w <= t => {
                    pruned_weight += w;
                    false
                }
                _ => true,
            }
        })
        .collect();
    for (_, d) in &pairs {
        pruned_weight += d;
    }
    let n_missed = keep_missed.len();
    let n_out = n_missed + pairs.iter().map(|p| p.0.len()).sum::<usize>();
    let mut w = Vec::with_capacity(n_out);
    let mut mean = vec![0.0; n_out * dx];
    let mut cov = vec![0.0; n_out * dd];
    for (k, &i) in keep_missed.iter().enumerate() {
        w.push(q * pw[i]);
        mean[k * dx..(k + 1) * dx].copy_from_slice(&pm[i * dx..(i + 1) * dx]);
        cov[k * dd..(k + 1) * dd].copy_from_slice(&pp[i * dd..(i + 1) * dd]);
    }
    // detection terms, in (measurement, component) order
    let mut src: Vec<(u32, u32)> = Vec::with_capacity(n_out - n_missed);
    for (l, (list, _)) in pairs.iter().enumerate() {
        for &(i, wi) in list {
            w.push(wi);
            src.push((l as u32, i));
        }
    }
    let fill = |first: usize, mc: &mut [f64], cc: &mut [f64]| -> Result<()> {
        for (k, (mo, co)) in mc.chunks_mut(dx).zip(cc.chunks_mut(dd)).enumerate() {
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
            co.copy_from_slice(prep.post(i));
        }
        Ok(())
    };
    for_chunks2(
        &mut mean[n_missed * dx..],
        dx,
        &mut cov[n_missed * dd..],
        dd,
        src.len() * dd,
        fill,
    )?;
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
    // one Cholesky factor (stored as L⁻¹) per component, and its reach bound; chunked, in place
    let mut linv = vec![0.0; n * dd];
    let mut lam = vec![0.0; n];
    for_chunks2(&mut linv, dd, &mut lam, 1, n * dd * d, |first, lc, wc| {
        let mut l = vec![0.0; dd];
        for (k, (li, lm)) in lc.chunks_mut(dd).zip(wc.iter_mut()).enumerate() {
            let i = first + k;
            let p = mix.cov(i);
            let mut bound = 0.0_f64;
            let mut tr = 0.0;
            for a in 0..d {
                tr += p[a * d + a];
                bound = bound.max((0..d).map(|b| p[a * d + b].abs()).sum());
            }
            l.copy_from_slice(p);
            // const-size kernels for the usual state dimensions
            let ok = match d {
                6 => cholesky::<6>(&mut l, d).map(|_| lower_inverse::<6>(&l, d, li)),
                4 => cholesky::<4>(&mut l, d).map(|_| lower_inverse::<4>(&l, d, li)),
                2 => cholesky::<2>(&mut l, d).map(|_| lower_inverse::<2>(&l, d, li)),
                _ => cholesky::<0>(&mut l, d).map(|_| lower_inverse::<0>(&l, d, li)),
            };
            ok.ok_or_else(|| Error::NotPositiveDefinite {
                arg: "intensity.covs".into(),
                index: i,
            })?;
            *lm = bound.min(tr);
        }
        Ok(())
    })?;
    let reach: Vec<f64> = lam
        .iter()
        .map(|&l| {
            if threshold.is_finite() {
                sqrt(threshold * l)
            } else {
                f64::INFINITY
            }
        })
        .collect();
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
    let mut mbar = vec![0.0; d];
    let mut pbar = vec![0.0; dd];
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
            let acc = match d {
                6 => mahal2::<6>(mix.mean(i), mj, &linv[i * dd..(i + 1) * dd], d),
                4 => mahal2::<4>(mix.mean(i), mj, &linv[i * dd..(i + 1) * dd], d),
                2 => mahal2::<2>(mix.mean(i), mj, &linv[i * dd..(i + 1) * dd], d),
                _ => mahal2::<0>(mix.mean(i), mj, &linv[i * dd..(i + 1) * dd], d),
            };
            if acc <= threshold || i == jh {
                group.push(i);
            }
        }
        group.sort_unstable();
        let wsum = merge_group(
            d,
            &group,
            wts,
            mix.means(),
            mix.covs(),
            &mut mbar,
            &mut pbar,
        );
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
    gamma: f64,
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
        self.intensity = predict(&self.intensity, &self.model)?;
        Ok(())
    }
    /// Prediction step with a known input per component (see [`predict_with_input`]).
    pub fn predict_with_input(&mut self, offsets: &[f64]) -> Result<()> {
        self.intensity = predict_with_input(&self.intensity, &self.model, Some(offsets))?;
        Ok(())
    }
    /// Update with `z` (M·dz); with `reduce`, prune (fused), merge and cap.
    pub fn update(&mut self, z: &[f64], clutter: Clutter<'_>, reduce: bool) -> Result<()> {
        let up = update_gamma(
            &self.intensity,
            &self.model,
            z,
            clutter,
            reduce.then_some(self.prune_threshold),
            self.gamma,
        )?;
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
        let kappa = |_: usize| 1e-3;
        for pr in [None, Some(1e-5)] {
            let a = pairs_plain::<1>(&prep, &z, gamma, &kappa, pr);
            let b = pairs_tree::<1>(&prep, &z, gamma, &kappa, pr);
            assert_eq!(a, b);
        }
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
