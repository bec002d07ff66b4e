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

/// [`PAR_MIN`] where the `parallel` feature is on; with it off, no size goes parallel.
#[cfg(feature = "parallel")]
const PAR_MIN_ALL: usize = PAR_MIN;
#[cfg(not(feature = "parallel"))]
const PAR_MIN_ALL: usize = usize::MAX;

/// [`par_map`] over mutable items: `f(index, item)`, in parallel (order preserved) when enabled
/// and the work is large.
fn par_map_mut<I: Send, T: Send, F: Fn(usize, &mut I) -> T + Sync + Send>(
    items: &mut [I],
    work: usize,
    f: F,
) -> Vec<T> {
    #[cfg(feature = "parallel")]
    {
        if work >= PAR_MIN && items.len() > 1 && rayon::current_num_threads() > 1 {
            use rayon::prelude::*;
            return items
                .par_iter_mut()
                .enumerate()
                .map(|(l, x)| f(l, x))
                .collect();
        }
    }
    let _ = work;
    items.iter_mut().enumerate().map(|(l, x)| f(l, x)).collect()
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
    /// `Some(sel)` when `H` is a selection (row a is the unit row of column `sel[a]`)
    pub(crate) h_sel: Option<Vec<usize>>,
}

/// The columns `sel` of a selection matrix `h` (dz×dx: every row a single 1 and zeros), or None.
fn selection_of(h: &[f64], dz: usize, dx: usize) -> Option<Vec<usize>> {
    (0..dz)
        .map(|a| {
            let row = &h[a * dx..(a + 1) * dx];
            let mut nz = (0..dx).filter(|&c| row[c] != 0.0);
            match (nz.next(), nz.next()) {
                (Some(c), None) if row[c] == 1.0 => Some(c),
                _ => None,
            }
        })
        .collect()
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
        mut spawn: Vec<SpawnTerm>,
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
        // a −0.0 offset would start a predicted mean's sum that skips F's zeros with a sign the
        // dense sum (which adds their `0·m` terms) can lose: +0.0 is the same offset
        for s in spawn.iter_mut() {
            for v in s.d.iter_mut() {
                *v += 0.0;
            }
        }
        let h_sel = selection_of(&h, dz, dx);
        Ok(Self {
            dim_x,
            dim_z,
            f,
            q,
            h,
            h_sel,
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

/// [`for_chunks2`] over one per-component array.
fn for_chunks1<F>(a: &mut [f64], la: usize, work: usize, f: F) -> Result<()>
where
    F: Fn(usize, &mut [f64]) -> Result<()> + Sync + Send,
{
    let ca = CHUNK * la.max(1);
    #[cfg(feature = "parallel")]
    {
        if work >= PAR_MIN && rayon::current_num_threads() > 1 {
            use rayon::prelude::*;
            return a
                .par_chunks_mut(ca)
                .enumerate()
                .try_for_each(|(c, x)| f(c * CHUNK, x));
        }
    }
    let _ = work;
    for (c, x) in a.chunks_mut(ca).enumerate() {
        f(c * CHUNK, x)?;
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

/// The non-zero entries of a dx×dx row-major matrix, row by row: `(col, value)` in increasing
/// column order, row r's at `entries[start[r]..start[r + 1]]`.
struct RowNonzeros {
    start: Vec<usize>,
    entries: Vec<(usize, f64)>,
}

impl RowNonzeros {
    fn of(a: &[f64], d: usize) -> Self {
        let mut start = Vec::with_capacity(d + 1);
        let mut entries = Vec::new();
        start.push(0);
        for r in 0..d {
            entries.extend(
                (0..d)
                    .filter(|&c| a[r * d + c] != 0.0)
                    .map(|c| (c, a[r * d + c])),
            );
            start.push(entries.len());
        }
        Self { start, entries }
    }
    #[inline(always)]
    fn row(&self, r: usize) -> &[(usize, f64)] {
        &self.entries[self.start[r]..self.start[r + 1]]
    }
}

/// [`congruence`] skipping the zero entries of `a` (`nz`, its non-zeros): the same sums of the
/// same products in the same order, less the terms `0·x` (which add ±0 and change nothing for
/// finite `x`), so the result has the same bits. A constant-velocity `F` has 9 non-zeros of 36:
/// about a quarter of the multiply-adds.
#[inline(always)]
fn congruence_sparse<const D: usize>(
    nz: &RowNonzeros,
    x: &[f64],
    q: &[f64],
    out: &mut [f64],
    tmp: &mut [f64],
    d: usize,
) {
    let d = dsz::<D>(d);
    let (x, q) = (&x[..d * d], &q[..d * d]);
    let (out, tmp) = (&mut out[..d * d], &mut tmp[..d * d]);
    for r in 0..d {
        let row = &mut tmp[r * d..(r + 1) * d];
        row.fill(0.0);
        for &(k, v) in nz.row(r) {
            let xk = &x[k * d..(k + 1) * d];
            for c in 0..d {
                row[c] += v * xk[c];
            }
        }
    }
    for r in 0..d {
        for c in r..d {
            let mut s = 0.0;
            for &(k, v) in nz.row(c) {
                s += tmp[r * d + k] * v;
            }
            let v = s + 0.5 * (q[r * d + c] + q[c * d + r]);
            out[r * d + c] = v;
            out[c * d + r] = v;
        }
    }
}

/// Affine image of every prior component into `means`/`covs` (J·dx, J·dx²), with the zero
/// entries of `fm` skipped (the same bits as the dense products, see [`congruence_sparse`]).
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
    let nz = RowNonzeros::of(fm, dx);
    let nz = &nz;
    for_chunks2(
        means,
        dx,
        covs,
        dd,
        prior.n_components() * dd * dx,
        |first, mc, cc| {
            let (mut buf, mut heap) = ([0.0; 64], Vec::new());
            let tmp = crate::small::scratch(&mut buf, &mut heap, dd);
            for (k, (mo, co)) in mc.chunks_mut(dx).zip(cc.chunks_mut(dd)).enumerate() {
                let i = first + k;
                let mi = &pm[i * dx..(i + 1) * dx];
                for r in 0..dx {
                    let mut s = off.map_or(0.0, |o| o[r]);
                    for &(c, v) in nz.row(r) {
                        s += v * mi[c];
                    }
                    mo[r] = s;
                }
                congruence_sparse::<D>(nz, &pp[i * dd..(i + 1) * dd], q, co, tmp, dx);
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
    let mut out = GaussianMixture::empty(model.dim_x);
    predict_into(prior, model, offsets, &mut out)?;
    Ok(out)
}

/// [`predict_with_input`] into `out` (its storage reused).
fn predict_into(
    prior: &GaussianMixture,
    model: &PhdModel,
    offsets: Option<&[f64]>,
    out: &mut GaussianMixture,
) -> Result<()> {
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
    let (dim, w, m, p) = out.parts_mut();
    *dim = dx;
    w.clear();
    w.extend_from_slice(model.birth.weights());
    // every entry is written below: resizing keeps old values instead of zero-filling
    m.resize(total * dx, 0.0);
    p.resize(total * dd, 0.0);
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
    Ok(())
}

/// Per-component quantities of an update that do not depend on z, in two arrays:
/// `hot` (read in the component × measurement loop): `η = H m` (dz), `L⁻¹` with `S = L Lᵀ`
/// (dz², lower, row-major), `ln(p_d w) − ½ ln det S − ½ dz ln 2π` (−∞ when `p_d w = 0`) and the
/// Euclidean bound `sqrt(γ λ̄(S))·(1 + 10⁻⁶)` of the gate ellipsoid; `cold`: `K` (dx·dz) and
/// `P⁺` (dx²).
#[derive(Debug, Clone, Default)]
struct Prepared {
    dz: usize,
    dx: usize,
    hot: Vec<f64>,
    cold: Vec<f64>,
}

/// The gate's Euclidean bound widened against rounding: `λ̄(S)` can equal `λ_max(S)` (a diagonal
/// `S`), and the computed Mahalanobis distance is only within about d·ε·κ(S) of the true one, so a
/// pair the exact gate accepts could otherwise fall a rounding outside the ball. The ball is only
/// a candidate search; the exact test decides.
const GATE_WIDEN: f64 = 1.0 + 1e-6;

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

/// Fill one component's hot and cold records. `sc` is scratch of at least dx² + 4·dx·dz + dz²
/// values (callers give 4·dx² + 3·dx·dz + 2·dz², which is more). Returns false if `S` is not
/// positive definite.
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
    let (hp, rest) = rest.split_at_mut(dz * dx);
    let (x, rest) = rest.split_at_mut(dx * dx);
    let (xht, rest) = rest.split_at_mut(dx * dz);
    let (rkt, _) = rest.split_at_mut(dz * dx);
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
        sqrt(gamma * lam) * GATE_WIDEN
    } else {
        f64::INFINITY
    };
    // K = PHt S⁻¹ = PHt L⁻ᵀ L⁻¹
    let (gain, post) = cold.split_at_mut(dx * dz);
    gain_of::<DX, DZ>(|a, c| pht[a * dz + c], linv, s, gain, dx, dz);
    // Joseph form P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ, as X = P − K (H P) and
    // P⁺ = X − (X Hᵀ) Kᵀ + K (R Kᵀ), upper triangle mirrored (about 2/3 of the multiply-adds of
    // forming I − K H and two dense congruence products)
    for b in 0..dz {
        for c in 0..dx {
            let mut v = 0.0;
            for k in 0..dx {
                v += h[b * dx + k] * p[k * dx + c];
            }
            hp[b * dx + c] = v;
        }
    }
    for a in 0..dx {
        for c in 0..dx {
            let mut v = p[a * dx + c];
            for b in 0..dz {
                v -= gain[a * dz + b] * hp[b * dx + c];
            }
            x[a * dx + c] = v;
        }
    }
    for a in 0..dx {
        for b in 0..dz {
            let mut v = 0.0;
            for k in 0..dx {
                v += x[a * dx + k] * h[b * dx + k];
            }
            xht[a * dz + b] = v;
        }
    }
    for b in 0..dz {
        for c in 0..dx {
            let mut v = 0.0;
            for e in 0..dz {
                v += r[b * dz + e] * gain[c * dz + e];
            }
            rkt[b * dx + c] = v;
        }
    }
    for a in 0..dx {
        for c in a..dx {
            let mut v = x[a * dx + c];
            for b in 0..dz {
                v += gain[a * dz + b] * rkt[b * dx + c] - xht[a * dz + b] * gain[c * dz + b];
            }
            post[a * dx + c] = v;
            post[c * dx + a] = v;
        }
    }
    true
}

/// The gain `K = (P Hᵀ) S⁻¹` (dx×dz) from `pht(a, c) = (P Hᵀ)_{ac}` and `linv = L⁻¹`; `sinv`
/// (dz² scratch) receives `S⁻¹ = L⁻ᵀ L⁻¹`, each entry `Σ_{t ≥ max(c, b)} L⁻¹_{tc} L⁻¹_{tb}` once
/// (until session 16 it was recomputed for every row of `K`, with the same bits).
#[inline(always)]
fn gain_of<const DX: usize, const DZ: usize>(
    pht: impl Fn(usize, usize) -> f64,
    linv: &[f64],
    sinv: &mut [f64],
    gain: &mut [f64],
    dx: usize,
    dz: usize,
) {
    let (dx, dz) = (dsz::<DX>(dx), dsz::<DZ>(dz));
    let (linv, sinv, gain) = (&linv[..dz * dz], &mut sinv[..dz * dz], &mut gain[..dx * dz]);
    for c in 0..dz {
        for b in 0..dz {
            let mut v = 0.0;
            for t in c.max(b)..dz {
                v += linv[t * dz + c] * linv[t * dz + b];
            }
            sinv[c * dz + b] = v;
        }
    }
    for a in 0..dx {
        for b in 0..dz {
            let mut v = 0.0;
            for c in 0..dz {
                v += pht(a, c) * sinv[c * dz + b];
            }
            gain[a * dz + b] = v;
        }
    }
}

/// [`prepare_one`] for a selection `H` (row a of `H` is the unit row of column `sel[a]`, as for
/// position measurements): `H m`, `P Hᵀ`, `H P Hᵀ`, `H P` and `X Hᵀ` are entries of `m`, `P` and
/// `X`, read instead of multiplied. Each of those products is a sum with one term `1·x` and
/// zeros, so the records have the same bits as [`prepare_one`]'s (a Rust test checks it).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn prepare_one_sel<const DX: usize, const DZ: usize>(
    sel: &[usize],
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
    let (sel, r, m, p) = (&sel[..dz], &r[..dz * dz], &m[..dx], &p[..dx * dx]);
    let (s, rest) = sc.split_at_mut(dz * dz);
    let (sinv, rest) = rest.split_at_mut(dz * dz);
    let (hp, rest) = rest.split_at_mut(dz * dx);
    let (x, rest) = rest.split_at_mut(dx * dx);
    let (xht, rest) = rest.split_at_mut(dx * dz);
    let (rkt, _) = rest.split_at_mut(dz * dx);
    let (eta, rest) = hot.split_at_mut(dz);
    let (linv, tail) = rest.split_at_mut(dz * dz);
    for a in 0..dz {
        eta[a] = 0.0 + m[sel[a]];
    }
    for a in 0..dz {
        for b in a..dz {
            // 0 + p, as the dense sum gives (0 + … + 1·p + 0·… ), then R
            let v = (0.0 + p[sel[a] * dx + sel[b]]) + 0.5 * (r[a * dz + b] + r[b * dz + a]);
            s[a * dz + b] = v;
            s[b * dz + a] = v;
        }
    }
    let mut lam = 0.0_f64;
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
        sqrt(gamma * lam) * GATE_WIDEN
    } else {
        f64::INFINITY
    };
    let (gain, post) = cold.split_at_mut(dx * dz);
    gain_of::<DX, DZ>(|a, c| p[a * dx + sel[c]], linv, sinv, gain, dx, dz);
    // H P: rows sel[b] of P, copied so that the products below are plain loops
    for b in 0..dz {
        for c in 0..dx {
            hp[b * dx + c] = 0.0 + p[sel[b] * dx + c];
        }
    }
    // X = P − K (H P)
    for a in 0..dx {
        for c in 0..dx {
            let mut v = p[a * dx + c];
            for b in 0..dz {
                v -= gain[a * dz + b] * hp[b * dx + c];
            }
            x[a * dx + c] = v;
        }
    }
    for a in 0..dx {
        for b in 0..dz {
            xht[a * dz + b] = 0.0 + x[a * dx + sel[b]];
        }
    }
    for b in 0..dz {
        for c in 0..dx {
            let mut v = 0.0;
            for e in 0..dz {
                v += r[b * dz + e] * gain[c * dz + e];
            }
            rkt[b * dx + c] = v;
        }
    }
    // P⁺ = X − (X Hᵀ) Kᵀ + K (R Kᵀ)
    for a in 0..dx {
        for c in a..dx {
            let mut v = x[a * dx + c];
            for b in 0..dz {
                v += gain[a * dz + b] * rkt[b * dx + c] - xht[a * dz + b] * gain[c * dz + b];
            }
            post[a * dx + c] = v;
            post[c * dx + a] = v;
        }
    }
    true
}

/// Components per [`prepare4_sel`] call.
const LANES: usize = 4;

/// [`prepare_one_sel`] for four components at once, each value a vector of four lanes (one per
/// component), so that the 256-bit build computes the four records in vector registers: the
/// same operations in the same order as [`prepare_one_sel`] (no fused multiply-adds), hence the
/// same bits (a Rust test checks it). `hot`/`cold` hold the four records one after the other.
/// `Err(l)`: lane l's `S` is not positive definite (the lowest lane failing at the earliest
/// Cholesky column, not necessarily the lowest failing lane: [`prepare_dims`] finds that one).
/// `DX`, `DZ` ≥ 1 and at most 6 and 3.
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
#[inline(always)]
fn prepare4_sel<const DX: usize, const DZ: usize>(
    sel: &[usize],
    r: &[f64],
    m: [&[f64]; LANES],
    p: [&[f64]; LANES],
    wpd: [f64; LANES],
    gamma: f64,
    hot: &mut [f64],
    cold: &mut [f64],
) -> core::result::Result<(), usize> {
    type V = [f64; LANES];
    const Z: V = [0.0; LANES];
    let (dx, dz) = (DX, DZ);
    let sel = &sel[..dz];
    let mut pl = [Z; 36];
    for l in 0..LANES {
        let pi = &p[l][..dx * dx];
        for e in 0..dx * dx {
            pl[e][l] = pi[e];
        }
    }
    let mut eta = [Z; 3];
    for a in 0..dz {
        for l in 0..LANES {
            eta[a][l] = 0.0 + m[l][sel[a]];
        }
    }
    let mut sm = [Z; 9];
    for a in 0..dz {
        for b in a..dz {
            let rr = 0.5 * (r[a * dz + b] + r[b * dz + a]);
            let pe = pl[sel[a] * dx + sel[b]];
            let mut v = Z;
            for l in 0..LANES {
                v[l] = (0.0 + pe[l]) + rr;
            }
            sm[a * dz + b] = v;
            sm[b * dz + a] = v;
        }
    }
    let (mut lam, mut tr) = (Z, Z);
    for a in 0..dz {
        let mut rs = Z;
        for b in 0..dz {
            for l in 0..LANES {
                rs[l] += sm[a * dz + b][l].abs();
            }
        }
        for l in 0..LANES {
            tr[l] += sm[a * dz + a][l];
            lam[l] = lam[l].max(rs[l]);
        }
    }
    for l in 0..LANES {
        lam[l] = lam[l].min(tr[l]);
    }
    // Cholesky, as `small::cholesky`
    let (mut logsum, mut prod) = (Z, [1.0; LANES]);
    for j in 0..dz {
        let mut diag = sm[j * dz + j];
        for k in 0..j {
            let s = sm[j * dz + k];
            for l in 0..LANES {
                diag[l] -= s[l] * s[l];
            }
        }
        if let Some(l) =
            (0..LANES).find(|&l| diag[l].is_nan() || diag[l] <= 0.0 || !diag[l].is_finite())
        {
            return Err(l);
        }
        let mut ljj = Z;
        for l in 0..LANES {
            ljj[l] = sqrt(diag[l]);
            prod[l] *= ljj[l];
        }
        sm[j * dz + j] = ljj;
        for l in 0..LANES {
            if !(1e-150..=1e150).contains(&prod[l]) {
                logsum[l] += ln(prod[l]);
                prod[l] = 1.0;
            }
        }
        for i in (j + 1)..dz {
            let mut v = sm[i * dz + j];
            for k in 0..j {
                let (a, b) = (sm[i * dz + k], sm[j * dz + k]);
                for l in 0..LANES {
                    v[l] -= a[l] * b[l];
                }
            }
            for l in 0..LANES {
                v[l] /= ljj[l];
            }
            sm[i * dz + j] = v;
        }
    }
    // L⁻¹, as `small::lower_inverse`
    let mut linv = [Z; 9];
    for c in 0..dz {
        let mut d = Z;
        for l in 0..LANES {
            d[l] = 1.0 / sm[c * dz + c][l];
        }
        linv[c * dz + c] = d;
        for rr in (c + 1)..dz {
            let mut v = Z;
            for k in c..rr {
                let (a, b) = (sm[rr * dz + k], linv[k * dz + c]);
                for l in 0..LANES {
                    v[l] -= a[l] * b[l];
                }
            }
            for l in 0..LANES {
                v[l] /= sm[rr * dz + rr][l];
            }
            linv[rr * dz + c] = v;
        }
    }
    // S⁻¹ and K, as `gain_of`
    let mut sinv = [Z; 9];
    for c in 0..dz {
        for b in 0..dz {
            let mut v = Z;
            for t in c.max(b)..dz {
                let (x, y) = (linv[t * dz + c], linv[t * dz + b]);
                for l in 0..LANES {
                    v[l] += x[l] * y[l];
                }
            }
            sinv[c * dz + b] = v;
        }
    }
    let mut gain = [Z; 18];
    for a in 0..dx {
        for b in 0..dz {
            let mut v = Z;
            for c in 0..dz {
                let (x, y) = (pl[a * dx + sel[c]], sinv[c * dz + b]);
                for l in 0..LANES {
                    v[l] += x[l] * y[l];
                }
            }
            gain[a * dz + b] = v;
        }
    }
    // the Joseph form, as `prepare_one_sel`
    let mut x = [Z; 36];
    for a in 0..dx {
        for c in 0..dx {
            let mut v = pl[a * dx + c];
            for b in 0..dz {
                let (g, h) = (gain[a * dz + b], pl[sel[b] * dx + c]);
                for l in 0..LANES {
                    v[l] -= g[l] * (0.0 + h[l]);
                }
            }
            x[a * dx + c] = v;
        }
    }
    let mut rkt = [Z; 18];
    for b in 0..dz {
        for c in 0..dx {
            let mut v = Z;
            for e in 0..dz {
                let (rv, g) = (r[b * dz + e], gain[c * dz + e]);
                for l in 0..LANES {
                    v[l] += rv * g[l];
                }
            }
            rkt[b * dx + c] = v;
        }
    }
    let (hl, cl) = (Prepared::hot_len(dz), Prepared::cold_len(dx, dz));
    for a in 0..dx {
        for c in a..dx {
            let mut v = x[a * dx + c];
            for b in 0..dz {
                let (g1, k1) = (gain[a * dz + b], rkt[b * dx + c]);
                let (xh, g2) = (x[a * dx + sel[b]], gain[c * dz + b]);
                for l in 0..LANES {
                    v[l] += g1[l] * k1[l] - (0.0 + xh[l]) * g2[l];
                }
            }
            for l in 0..LANES {
                let post = &mut cold[l * cl + dx * dz..(l + 1) * cl];
                post[a * dx + c] = v[l];
                post[c * dx + a] = v[l];
            }
        }
    }
    for l in 0..LANES {
        let ho = &mut hot[l * hl..(l + 1) * hl];
        for a in 0..dz {
            ho[a] = eta[a][l];
        }
        for e in 0..dz * dz {
            ho[dz + e] = linv[e][l];
        }
        let logdet = 2.0 * (logsum[l] + ln(prod[l]));
        ho[dz + dz * dz] = if wpd[l] > 0.0 {
            ln(wpd[l]) - 0.5 * logdet - 0.5 * dz as f64 * LN_2PI
        } else {
            f64::NEG_INFINITY
        };
        ho[dz + dz * dz + 1] = if gamma.is_finite() {
            sqrt(gamma * lam[l]) * GATE_WIDEN
        } else {
            f64::INFINITY
        };
        let co = &mut cold[l * cl..l * cl + dx * dz];
        for e in 0..dx * dz {
            co[e] = gain[e][l];
        }
    }
    Ok(())
}

/// [`prepare4_sel`] in the 256-bit build (the same operations: the same bits).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
fn prepare4_sel_avx2<const DX: usize, const DZ: usize>(
    sel: &[usize],
    r: &[f64],
    m: [&[f64]; LANES],
    p: [&[f64]; LANES],
    wpd: [f64; LANES],
    gamma: f64,
    hot: &mut [f64],
    cold: &mut [f64],
) -> core::result::Result<(), usize> {
    prepare4_sel::<DX, DZ>(sel, r, m, p, wpd, gamma, hot, cold)
}

/// Four components' records by [`prepare4_sel`], in its 256-bit build when the CPU has AVX2.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn prepare4<const DX: usize, const DZ: usize>(
    sel: &[usize],
    r: &[f64],
    m: [&[f64]; LANES],
    p: [&[f64]; LANES],
    wpd: [f64; LANES],
    gamma: f64,
    hot: &mut [f64],
    cold: &mut [f64],
) -> core::result::Result<(), usize> {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if crate::math::cpu_has_avx2() {
        // SAFETY: the CPU reported AVX2, the one requirement of a
        // `#[target_feature(enable = "avx2")]` function.
        #[allow(unsafe_code)]
        return unsafe { prepare4_sel_avx2::<DX, DZ>(sel, r, m, p, wpd, gamma, hot, cold) };
    }
    prepare4_sel::<DX, DZ>(sel, r, m, p, wpd, gamma, hot, cold)
}

fn prepare_dims<const DX: usize, const DZ: usize>(
    pred: &GaussianMixture,
    model: &PhdModel,
    gamma: f64,
    prep: &mut Prepared,
) -> Result<()> {
    let (dx, dz) = (model.dim_x, model.dim_z);
    let j = pred.n_components();
    let (hl, cl) = (Prepared::hot_len(dz), Prepared::cold_len(dx, dz));
    prep.dx = dx;
    prep.dz = dz;
    let (hot, cold) = (&mut prep.hot, &mut prep.cold);
    // every record is written below (no zero fill first)
    hot.resize(j * hl, 0.0);
    cold.resize(j * cl, 0.0);
    let (pw, pm, pp) = (pred.weights(), pred.means(), pred.covs());
    let pd = model.p_detection;
    let (h, r) = (&model.h[..], &model.r[..]);
    let sel = model.h_sel.as_deref();
    for_chunks2(hot, hl, cold, cl, j * dx * dx * dx, |first, hc, cc| {
        let (mut buf, mut heap) = ([0.0; 256], Vec::new());
        let sc =
            crate::small::scratch(&mut buf, &mut heap, 4 * dx * dx + 3 * dx * dz + 2 * dz * dz);
        let n = hc.len() / hl;
        // four at a time in vector lanes for the usual sizes (a selection H, dx ≤ 6, dz ≤ 3),
        // the rest one by one: the same bits either way
        let quads = match sel {
            Some(_) if DX > 0 && DZ > 0 && DX <= 6 && DZ <= 3 => n / LANES,
            _ => 0,
        };
        if let Some(sel) = sel {
            for qd in 0..quads {
                let i0 = first + qd * LANES;
                let mq: [&[f64]; LANES] =
                    core::array::from_fn(|l| &pm[(i0 + l) * dx..(i0 + l + 1) * dx]);
                let pq: [&[f64]; LANES] =
                    core::array::from_fn(|l| &pp[(i0 + l) * dx * dx..(i0 + l + 1) * dx * dx]);
                let wq: [f64; LANES] = core::array::from_fn(|l| pd * pw[i0 + l]);
                let (ho, co) = (
                    &mut hc[qd * LANES * hl..(qd + 1) * LANES * hl],
                    &mut cc[qd * LANES * cl..(qd + 1) * LANES * cl],
                );
                if let Err(l) = prepare4::<DX, DZ>(sel, r, mq, pq, wq, gamma, ho, co) {
                    // the lanes stop at the first column where any of them fails, which need
                    // not be the lowest failing component: find that one, one by one
                    let bad = (0..LANES)
                        .find(|&k| {
                            !prepare_one_sel::<DX, DZ>(
                                sel,
                                r,
                                mq[k],
                                pq[k],
                                wq[k],
                                gamma,
                                &mut ho[k * hl..(k + 1) * hl],
                                &mut co[k * cl..(k + 1) * cl],
                                sc,
                                dx,
                                dz,
                            )
                        })
                        .unwrap_or(l);
                    return Err(Error::NotPositiveDefinite {
                        arg: "innovation covariance H P Hᵀ + R of component".into(),
                        index: i0 + bad,
                    });
                }
            }
        }
        let skip = quads * LANES;
        for (k, (ho, co)) in hc
            .chunks_mut(hl)
            .zip(cc.chunks_mut(cl))
            .enumerate()
            .skip(skip)
        {
            let i = first + k;
            let (mi, pi) = (
                &pm[i * dx..(i + 1) * dx],
                &pp[i * dx * dx..(i + 1) * dx * dx],
            );
            let ok = match sel {
                Some(sel) => {
                    prepare_one_sel::<DX, DZ>(sel, r, mi, pi, pd * pw[i], gamma, ho, co, sc, dx, dz)
                }
                None => prepare_one::<DX, DZ>(h, r, mi, pi, pd * pw[i], gamma, ho, co, sc, dx, dz),
            };
            if !ok {
                return Err(Error::NotPositiveDefinite {
                    arg: "innovation covariance H P Hᵀ + R of component".into(),
                    index: i,
                });
            }
        }
        Ok(())
    })
}

fn prepare(
    pred: &GaussianMixture,
    model: &PhdModel,
    gamma: f64,
    prep: &mut Prepared,
) -> Result<()> {
    match (model.dim_x, model.dim_z) {
        (6, 3) => prepare_dims::<6, 3>(pred, model, gamma, prep),
        (4, 2) => prepare_dims::<4, 2>(pred, model, gamma, prep),
        (2, 1) => prepare_dims::<2, 1>(pred, model, gamma, prep),
        (6, _) => prepare_dims::<6, 0>(pred, model, gamma, prep),
        _ => prepare_dims::<0, 0>(pred, model, gamma, prep),
    }
}

/// Moment-matched merge of the components `group` (ascending indices) of a mixture stored flat
/// (`w`, `m` (·d); component i's covariance `cov(i)`, d²): writes the mean and covariance (with the spread-of-means term,
/// exactly symmetric) and returns the total weight. All-zero weights give the unweighted average.
/// `D` = d, or 0 (read `d`).
#[inline(always)]
pub(crate) fn merge_group<'a, const D: usize>(
    d: usize,
    group: &[usize],
    w: &[f64],
    m: &[f64],
    cov: impl Fn(usize) -> &'a [f64],
    mbar: &mut [f64],
    pbar: &mut [f64],
) -> f64 {
    let d = dsz::<D>(d);
    let dd = d * d;
    let (mbar, pbar) = (&mut mbar[..d], &mut pbar[..dd]);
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
        let (mi, pi) = (&m[i * d..(i + 1) * d], &cov(i)[..dd]);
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
fn finalize(pairs: &mut [(u32, f64)], kappa: f64, prune: Option<f64>) -> (usize, f64) {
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

/// The detection pairs of one update grouped by measurement: measurement l's pairs are
/// `pairs[start[l]..start[l + 1]]` as (component, weight), components ascending, and `dropped[l]`
/// is its pruned weight. The other fields are
/// scratch kept between scans.
#[derive(Debug, Clone, Default)]
struct PairSet {
    start: Vec<usize>,
    pairs: Vec<(u32, f64)>,
    dropped: Vec<f64>,
    /// (measurement, component, log numerator) in component order (tree gating)
    flat: Vec<(u32, u32, f64)>,
    cursor: Vec<usize>,
    cand: Vec<usize>,
    stack: Vec<usize>,
    tree: KdTree,
}

impl PairSet {
    /// All pairs inside the gate, measurement by measurement (every component tested).
    fn gather_plain<const DZ: usize>(
        &mut self,
        prep: &Prepared,
        z: &[f64],
        gamma: f64,
        kappa: &(dyn Fn(usize) -> f64 + Sync),
        prune: Option<f64>,
    ) {
        let dz = dsz::<DZ>(prep.dz);
        let j = prep.n();
        let m = z.len() / dz;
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
            let (kept, dropped) = finalize(&mut out[s..], kappa(l), prune);
            out.truncate(s + kept);
            dropped
        };
        self.start.clear();
        self.start.push(0);
        self.pairs.clear();
        self.dropped.clear();
        if m * j * 16 >= PAR_MIN_ALL {
            // in parallel (when enabled) over measurements, concatenated in order
            let per: Vec<(Vec<(u32, f64)>, f64)> = par_map(m, m * j * 16, |l| {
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

    /// The same pairs, found per component by a k-d tree over the measurements, then grouped by
    /// measurement with a stable counting sort (so each measurement's components stay ascending).
    fn gather_tree<const DZ: usize>(
        &mut self,
        prep: &Prepared,
        z: &[f64],
        gamma: f64,
        kappa: &(dyn Fn(usize) -> f64 + Sync),
        prune: Option<f64>,
    ) {
        let dz = dsz::<DZ>(prep.dz);
        let j = prep.n();
        let m = z.len() / dz;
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
        if j * 1024 >= PAR_MIN_ALL {
            // in parallel (when enabled), chunks of components, concatenated in order
            let per: Vec<Vec<(u32, u32, f64)>> = par_map(j.div_ceil(CHUNK), j * 1024, |c| {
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
        self.finalize(kappa, prune);
    }

    /// Normalize every measurement's pairs (and prune them, fused) and compact the survivors.
    fn finalize(&mut self, kappa: &(dyn Fn(usize) -> f64 + Sync), prune: Option<f64>) {
        let m = self.start.len() - 1;
        self.dropped.clear();
        self.dropped.resize(m, 0.0);
        let mut kept = core::mem::take(&mut self.cursor);
        kept.clear();
        kept.resize(m, 0);
        let mut slices: Vec<&mut [(u32, f64)]> = Vec::new();
        if m * 64 >= PAR_MIN_ALL {
            let mut rest = &mut self.pairs[..];
            for l in 0..m {
                let (a, b) = rest.split_at_mut(self.start[l + 1] - self.start[l]);
                slices.push(a);
                rest = b;
            }
        }
        if !slices.is_empty() {
            // in parallel (when enabled) over measurements
            let out = par_map_mut(&mut slices, m * 64, |l, p| finalize(p, kappa(l), prune));
            for (l, (k, d)) in out.into_iter().enumerate() {
                (kept[l], self.dropped[l]) = (k, d);
            }
        } else {
            for l in 0..m {
                let (s, e) = (self.start[l], self.start[l + 1]);
                (kept[l], self.dropped[l]) = finalize(&mut self.pairs[s..e], kappa(l), prune);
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

    fn n_measurements(&self) -> usize {
        self.start.len() - 1
    }

    fn of(&self, l: usize) -> &[(u32, f64)] {
        &self.pairs[self.start[l]..self.start[l + 1]]
    }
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

/// Scratch of one update, kept between a filter's scans.
#[derive(Debug, Clone, Default)]
struct UpdateWork {
    prep: Prepared,
    pairs: PairSet,
    src: Vec<(u32, u32)>,
    w: Vec<f64>,
    mean: Vec<f64>,
    cid: Vec<u32>,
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
    let mut intensity = GaussianMixture::empty(model.dim_x);
    let pruned_weight = update_into(
        pred,
        model,
        z,
        clutter,
        prune_threshold,
        gamma,
        &mut UpdateWork::default(),
        &mut intensity,
    )?;
    Ok(Updated {
        intensity,
        pruned_weight,
    })
}

/// [`update_gamma`] into `out` (storage reused) with scratch `work`; returns the pruned weight.
#[allow(clippy::too_many_arguments)]
fn update_into(
    pred: &GaussianMixture,
    model: &PhdModel,
    z: &[f64],
    clutter: Clutter<'_>,
    prune_threshold: Option<f64>,
    gamma: f64,
    work: &mut UpdateWork,
    out: &mut GaussianMixture,
) -> Result<f64> {
    let pruned = update_terms(pred, model, z, clutter, prune_threshold, gamma, work)?;
    materialize(pred, work, out);
    Ok(pruned)
}

/// The update's components into `work`: weights `w`, means `mean` and covariance ids `cid`
/// (i: predicted component i's covariance, for its missed-detection term; J + i: its updated
/// covariance, for its detection terms) — without copying a covariance. Returns the pruned weight.
fn update_terms(
    pred: &GaussianMixture,
    model: &PhdModel,
    z: &[f64],
    clutter: Clutter<'_>,
    prune_threshold: Option<f64>,
    gamma: f64,
    work: &mut UpdateWork,
) -> Result<f64> {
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
    let UpdateWork {
        prep,
        pairs,
        src,
        w,
        mean,
        cid,
    } = work;
    prepare(pred, model, gamma, prep)?;
    let use_tree = gamma.is_finite() && j * m >= TREE_GATE_MIN_PAIRS;
    let kappa = move |l: usize| match clutter {
        Clutter::Constant(k) => k,
        Clutter::PerMeasurement(k) => k[l],
    };
    let pr = prune_threshold;
    match (dz, use_tree) {
        (1, false) => pairs.gather_plain::<1>(prep, z, gamma, &kappa, pr),
        (2, false) => pairs.gather_plain::<2>(prep, z, gamma, &kappa, pr),
        (3, false) => pairs.gather_plain::<3>(prep, z, gamma, &kappa, pr),
        (_, false) => pairs.gather_plain::<0>(prep, z, gamma, &kappa, pr),
        (1, true) => pairs.gather_tree::<1>(prep, z, gamma, &kappa, pr),
        (2, true) => pairs.gather_tree::<2>(prep, z, gamma, &kappa, pr),
        (3, true) => pairs.gather_tree::<3>(prep, z, gamma, &kappa, pr),
        (_, true) => pairs.gather_tree::<0>(prep, z, gamma, &kappa, pr),
    }
    let mut pruned_weight = 0.0;
    // missed detections
    let q = 1.0 - model.p_detection;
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
fn materialize(pred: &GaussianMixture, work: &UpdateWork, out: &mut GaussianMixture) {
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
    let mut out = GaussianMixture::empty(mix.dim());
    merge_into(mix, threshold, &mut MergeWork::default(), &mut out)?;
    Ok(out)
}

/// Scratch of one merge, kept between a filter's scans.
#[derive(Debug, Clone, Default)]
struct MergeWork {
    linv: Vec<f64>,
    factored: Vec<bool>,
    reach: Vec<f64>,
    reach_c: Vec<f64>,
    order: Vec<usize>,
    keys: Vec<(u64, u32)>,
    removed: Vec<bool>,
    tree: KdTree,
    cand: Vec<usize>,
    stack: Vec<usize>,
    group: Vec<usize>,
    mbar: Vec<f64>,
    pbar: Vec<f64>,
    /// the means on the tree's coordinates
    proj: Vec<f64>,
}

/// `order` = the indices of `w` by weight descending, ties in index order (what a stable sort by
/// descending weight gives), sorted as integer keys: the weights' total-order bits, complemented,
/// beside the index (a comparison of two integers instead of two indirect float comparisons).
fn heaviest_first(w: &[f64], keys: &mut Vec<(u64, u32)>, order: &mut Vec<usize>) {
    keys.clear();
    keys.extend(w.iter().enumerate().map(|(i, &x)| {
        // f64::total_cmp's order as an unsigned integer order
        let b = x.to_bits();
        let t = if b >> 63 == 1 { !b } else { b | (1 << 63) };
        (!t, i as u32)
    }));
    keys.sort_unstable();
    order.clear();
    order.extend(keys.iter().map(|&(_, i)| i as usize));
}

/// [`merge`] into `out` (storage reused) with scratch `work`.
fn merge_into(
    mix: &GaussianMixture,
    threshold: f64,
    work: &mut MergeWork,
    out: &mut GaussianMixture,
) -> Result<()> {
    let dd = mix.dim() * mix.dim();
    let covs = mix.covs();
    let view = MergeView {
        d: mix.dim(),
        w: mix.weights(),
        m: mix.means(),
        cid: None,
        n_cov: mix.n_components(),
        cov: |c: usize| &covs[c * dd..(c + 1) * dd],
    };
    merge_view(&view, threshold, work, out)
}

/// The components to merge: weights `w`, means `m` (n·d) and covariances given by id — component
/// k has covariance `cov(cid[k])` (`cid` None: `cov(k)`), so components that share one (an updated
/// intensity's detection terms of one predicted component) are not copied and are factored once.
struct MergeView<'a, C: Fn(usize) -> &'a [f64]> {
    d: usize,
    w: &'a [f64],
    m: &'a [f64],
    cid: Option<&'a [u32]>,
    n_cov: usize,
    cov: C,
}

impl<'a, C: Fn(usize) -> &'a [f64]> MergeView<'a, C> {
    #[inline(always)]
    fn id(&self, k: usize) -> usize {
        self.cid.map_or(k, |c| c[k] as usize)
    }
}

/// Greedy merging of a [`MergeView`] into `out`. Each covariance's factor `L⁻¹` is computed the
/// first time a candidate needs it (the heaviest component of a group needs none), so a component
/// that is never tested against a heavier one is never factored.
fn merge_view<'a, C: Fn(usize) -> &'a [f64]>(
    v: &MergeView<'a, C>,
    threshold: f64,
    work: &mut MergeWork,
    out: &mut GaussianMixture,
) -> Result<()> {
    match v.d {
        6 => merge_view_d::<6, C>(v, threshold, work, out),
        4 => merge_view_d::<4, C>(v, threshold, work, out),
        2 => merge_view_d::<2, C>(v, threshold, work, out),
        _ => merge_view_d::<0, C>(v, threshold, work, out),
    }
}

/// [`merge_view`] for `D` = d (or 0: any d).
fn merge_view_d<'a, const D: usize, C: Fn(usize) -> &'a [f64]>(
    v: &MergeView<'a, C>,
    threshold: f64,
    work: &mut MergeWork,
    out: &mut GaussianMixture,
) -> Result<()> {
    if threshold.is_nan() || threshold < 0.0 {
        return Err(invalid(
            "merge_threshold",
            format!("must be >= 0, got {threshold}"),
        ));
    }
    let d = dsz::<D>(v.d);
    let dd = d * d;
    let n = v.w.len();
    let MergeWork {
        linv,
        factored,
        reach,
        reach_c,
        order,
        keys,
        removed,
        tree,
        cand,
        stack,
        group,
        mbar,
        pbar,
        proj,
    } = work;
    let use_tree = n >= TREE_MERGE_MIN && threshold.is_finite();
    // The tree indexes the means on at most three coordinates `sub`, those over which they are
    // the most spread (for a constant-velocity state, the positions). A candidate i in the
    // group of the heaviest j has (m_i − m_j)ᵀ P_i⁻¹ (m_i − m_j) ≤ U, so its marginal distance on
    // `sub` is ≤ U too and its offset there is at most `sqrt(U λ_max(P_i[sub, sub]))`, bounded by
    // the reach `sqrt(U · min(tr, max row sum))` of that block, widened by 10⁻⁶ against rounding:
    // a superset of the group, which the exact test filters (session 16; the six-coordinate tree
    // over all of the state cost about twice as much to build and to query). The widening covers
    // the exact test's own rounding, a relative error of about d·ε·κ(P_i) in the computed
    // distance, for κ(P_i) up to about 10⁹: a candidate the computed test accepts is then not
    // cut by the tree.
    let k_tree = d.min(3);
    let mut sub = [0usize; 3];
    if use_tree {
        let mut spread = [(0.0_f64, 0usize); 64];
        let spread = &mut spread[..d.min(64)];
        for (a, sa) in spread.iter_mut().enumerate() {
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for i in 0..n {
                let x = v.m[i * d + a];
                lo = lo.min(x);
                hi = hi.max(x);
            }
            *sa = (hi - lo, a);
        }
        // widest first, ties by coordinate
        spread.sort_unstable_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
        for (t, s) in sub.iter_mut().zip(spread.iter()).take(k_tree) {
            *t = s.1;
        }
        sub[..k_tree].sort_unstable();
    }
    let sub = &sub[..k_tree];
    // the reach of every covariance, then of every component (for the tree only)
    reach_c.clear();
    reach.clear();
    if use_tree {
        reach_c.extend((0..v.n_cov).map(|c| {
            let p = &(v.cov)(c)[..dd];
            let mut bound = 0.0_f64;
            let mut tr = 0.0;
            for &a in sub {
                tr += p[a * d + a];
                bound = bound.max(sub.iter().map(|&b| p[a * d + b].abs()).sum());
            }
            sqrt(threshold * bound.min(tr)) * (1.0 + 1e-6)
        }));
        reach.extend((0..n).map(|k| reach_c[v.id(k)]));
    }
    // read only once written (`factored`): no zero fill
    linv.resize(v.n_cov * dd, 0.0);
    factored.clear();
    factored.resize(v.n_cov, false);
    // heaviest first; ties in index order (the stable order, by an explicit tie-break)
    heaviest_first(v.w, keys, order);
    removed.clear();
    removed.resize(n, false);
    if use_tree {
        proj.clear();
        for i in 0..n {
            proj.extend(sub.iter().map(|&a| v.m[i * d + a]));
        }
        tree.rebuild(proj, k_tree, reach);
    }
    mbar.clear();
    mbar.resize(d, 0.0);
    pbar.clear();
    pbar.resize(dd, 0.0);
    let (dim, w_out, m_out, p_out) = out.parts_mut();
    *dim = d;
    w_out.clear();
    m_out.clear();
    p_out.clear();
    let mut lbuf = [0.0; 64];
    let mut lheap = Vec::new();
    let l = crate::small::scratch(&mut lbuf, &mut lheap, dd);
    for &jh in order.iter() {
        if removed[jh] {
            continue;
        }
        let mj = &v.m[jh * d..(jh + 1) * d];
        cand.clear();
        if use_tree {
            tree.reaching(&proj[jh * k_tree..(jh + 1) * k_tree], cand, stack);
        } else {
            cand.extend((0..n).filter(|&i| !removed[i]));
        }
        group.clear();
        for &i in cand.iter() {
            if i == jh {
                group.push(i);
                continue;
            }
            let c = v.id(i);
            let li = &mut linv[c * dd..(c + 1) * dd];
            if !factored[c] {
                l.copy_from_slice(&(v.cov)(c)[..dd]);
                let ok = cholesky::<D>(l, d).map(|_| lower_inverse::<D>(l, d, li));
                ok.ok_or_else(|| Error::NotPositiveDefinite {
                    arg: "intensity.covs".into(),
                    index: i,
                })?;
                factored[c] = true;
            }
            let mi = &v.m[i * d..(i + 1) * d];
            let acc = mahal2::<D>(mi, mj, li, d);
            if acc <= threshold {
                group.push(i);
            }
        }
        group.sort_unstable();
        let wsum = merge_group::<D>(d, group, v.w, v.m, |k| (v.cov)(v.id(k)), mbar, pbar);
        for &i in group.iter() {
            removed[i] = true;
            if use_tree {
                tree.remove(i);
            }
        }
        w_out.push(wsum);
        m_out.extend_from_slice(mbar);
        p_out.extend_from_slice(pbar);
    }
    Ok(())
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
fn cap_into(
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
    work: ScanWork,
}

/// The buffers of a filter's scans, kept between scans so that a scan in steady state allocates
/// (almost) nothing: without them the scan at N = 1000 spent about a quarter of its time in the
/// allocator and in page faults on freshly mapped memory. Two spare mixtures circulate with the
/// intensity (each kernel writes into a spare, which is then swapped in), so a failed step leaves
/// the intensity as it was.
#[derive(Debug, Clone)]
struct ScanWork {
    a: GaussianMixture,
    b: GaussianMixture,
    update: UpdateWork,
    merge: MergeWork,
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
        let w = &mut self.work;
        let pruned = update_terms(
            &self.intensity,
            &self.model,
            z,
            clutter,
            reduce.then_some(self.prune_threshold),
            self.gamma,
            &mut w.update,
        )?;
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
        let mut prep = Prepared::default();
        prepare(&pred, &model, gamma, &mut prep).unwrap();
        let kappa = |_: usize| 1e-3;
        // one pair set reused across calls, as a filter does (stale scratch must not leak)
        let mut b = PairSet::default();
        for pr in [None, Some(1e-5), None] {
            let mut a = PairSet::default();
            a.gather_plain::<1>(&prep, &z, gamma, &kappa, pr);
            b.gather_tree::<1>(&prep, &z, gamma, &kappa, pr);
            assert_eq!(
                (&a.start, &a.pairs, &a.dropped),
                (&b.start, &b.pairs, &b.dropped)
            );
            assert!(a.pairs.len() > n / 2);
        }
        assert!(tree.intensity.n_components() > n);
    }

    #[test]
    fn filter_scan_equals_the_free_functions() {
        // the filter's fused update → merge (covariances by id, factors on demand) and its
        // reused buffers give exactly update, merge and cap done one after the other
        let model = cv_model(true);
        let n = 150;
        let w: Vec<f64> = (0..n)
            .map(|i| 0.3 + 0.5 * ((i * 7 % 11) as f64 / 11.0))
            .collect();
        let means: Vec<f64> = (0..n)
            .flat_map(|i| [(i / 2) as f64 * 2.5 + 0.1 * (i % 2) as f64, 0.2])
            .collect();
        let covs: Vec<f64> = (0..n).flat_map(|i| eye(2, 0.5 + (i % 3) as f64)).collect();
        let prior = GaussianMixture::new(2, w, means, covs).unwrap();
        let mut filt = GmPhdFilter::new(model.clone(), 1e-5, 4.0, 60, Some(0.999), None).unwrap();
        for scan in 0..3 {
            let z: Vec<f64> = (0..90)
                .map(|l| l as f64 * 2.1 + 0.3 * scan as f64)
                .collect();
            filt.set_intensity(prior.clone()).unwrap();
            filt.update(&z, Clutter::Constant(1e-3), true).unwrap();
            let opts = UpdateOptions {
                gate_probability: Some(0.999),
                prune_threshold: Some(1e-5),
            };
            let up = update(&prior, &model, &z, Clutter::Constant(1e-3), opts).unwrap();
            let merged = merge(&up.intensity, 4.0).unwrap();
            assert!(merged.n_components() < up.intensity.n_components());
            let (capped, dropped) = cap(&merged, 60);
            assert!(dropped > 0.0);
            assert_eq!(filt.intensity(), &capped);
            assert_eq!(filt.pruned_weight(), up.pruned_weight + dropped);
            // without reduction: the materialized update
            filt.set_intensity(prior.clone()).unwrap();
            filt.update(&z, Clutter::Constant(1e-3), false).unwrap();
            let plain = update(
                &prior,
                &model,
                &z,
                Clutter::Constant(1e-3),
                UpdateOptions {
                    gate_probability: Some(0.999),
                    prune_threshold: None,
                },
            )
            .unwrap();
            assert_eq!(filt.intensity(), &plain.intensity);
        }
    }

    #[test]
    fn a_failed_step_leaves_the_intensity_as_it_was() {
        let model = cv_model(true);
        let prior = GaussianMixture::new(
            2,
            vec![0.7, 1.2],
            vec![0.0, 0.1, 3.0, -0.2],
            [eye(2, 1.0), eye(2, 2.0)].concat(),
        )
        .unwrap();
        let mut filt = GmPhdFilter::new(model, 1e-5, 4.0, 60, None, Some(prior.clone())).unwrap();
        // a NaN measurement, then clutter of the wrong length
        assert!(
            filt.step(&[1.0, f64::NAN], Clutter::Constant(1e-3))
                .is_err()
        );
        assert_eq!(filt.intensity(), &prior);
        assert!(
            filt.step(&[1.0, 2.0], Clutter::PerMeasurement(&[1e-3]))
                .is_err()
        );
        assert_eq!(filt.intensity(), &prior);
        // and a good step afterwards is the step from that prior
        filt.step(&[1.0, 2.0], Clutter::Constant(1e-3)).unwrap();
        let mut fresh = GmPhdFilter::new(cv_model(true), 1e-5, 4.0, 60, None, Some(prior)).unwrap();
        fresh.step(&[1.0, 2.0], Clutter::Constant(1e-3)).unwrap();
        assert_eq!(filt.intensity(), fresh.intensity());
    }

    #[test]
    fn heaviest_first_is_the_stable_descending_sort() {
        let w = [
            0.5,
            2.0,
            0.0,
            0.5,
            1e-300,
            2.0,
            -0.0,
            7.0,
            0.5,
            f64::MIN_POSITIVE,
            1e300,
        ];
        let mut want: Vec<usize> = (0..w.len()).collect();
        want.sort_by(|&a, &b| w[b].total_cmp(&w[a]));
        let (mut keys, mut order) = (Vec::new(), Vec::new());
        heaviest_first(&w, &mut keys, &mut order);
        assert_eq!(order, want);
        assert_eq!(&order[..3], &[10, 7, 1]);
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

    /// Components in clusters (so that groups form) with SPD covariances `S (L Lᵀ + 0.2 I) S`; the
    /// coordinates `wide` spread 20× wider than the others (the tree's subspace), and `S` is
    /// `scale[0]` along them and `scale[1]` along the others, so that a tree on the wrong
    /// coordinates (covariances narrower along the wide ones) or with the reach of the wrong block
    /// (wider) misses candidates.
    fn clustered_mixture(
        d: usize,
        n: usize,
        seed: u64,
        wide: &[usize],
        scale: [f64; 2],
    ) -> GaussianMixture {
        let mut s = seed;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64) / ((1u64 << 53) as f64)
        };
        let centres: Vec<f64> = (0..40 * d)
            .map(|k| (rnd() - 0.5) * if wide.contains(&(k % d)) { 200.0 } else { 10.0 })
            .collect();
        let w: Vec<f64> = (0..n).map(|_| rnd()).collect();
        let mut means = Vec::new();
        let mut covs = Vec::new();
        for _ in 0..n {
            let c = ((rnd() * 40.0) as usize).min(39);
            means.extend((0..d).map(|a| centres[c * d + a] + (rnd() - 0.5) * 1.5));
            let l: Vec<f64> = (0..d * d)
                .map(|k| if k % d <= k / d { rnd() - 0.3 } else { 0.0 })
                .collect();
            let sc = |a: usize| {
                if wide.contains(&a) {
                    scale[0]
                } else {
                    scale[1]
                }
            };
            for a in 0..d {
                for b in 0..d {
                    let v: f64 = (0..d).map(|t| l[a * d + t] * l[b * d + t]).sum();
                    covs.push(sc(a) * sc(b) * (v + if a == b { 0.2 } else { 0.0 }));
                }
            }
        }
        GaussianMixture::new(d, w, means, covs).unwrap()
    }

    #[test]
    fn merge_tree_on_a_subspace_equals_plain() {
        // d > 3: the tree indexes three of the coordinates; d = 3: all of them. The wide
        // coordinates first, then interleaved (a constant-velocity state stored as
        // (v_x, x, v_y, y, v_z, z)), then in no pattern
        let (narrow, wide_cov, iso) = ([0.6, 1.6], [1.6, 0.6], [1.0, 1.0]);
        let cases: [(usize, u64, &[usize], [f64; 2]); 9] = [
            (3, 5, &[0, 1, 2], iso),
            (4, 6, &[0, 1, 2], iso),
            (6, 7, &[0, 1, 2], iso),
            (6, 8, &[0, 1, 2], narrow),
            (6, 10, &[1, 3, 5], narrow),
            (6, 13, &[1, 3, 5], wide_cov),
            (6, 12, &[0, 4, 5], narrow),
            (4, 11, &[0, 2, 3], narrow),
            (4, 14, &[0, 2, 3], wide_cov),
        ];
        for (d, seed, wide, scale) in cases {
            let mix = clustered_mixture(d, 400, seed, wide, scale);
            let fast = merge(&mix, 4.0).unwrap();
            assert_eq!(fast, merge_plain(&mix, 4.0), "d = {d}, wide {wide:?}");
            assert!(
                fast.n_components() < 300,
                "d = {d}: {} of 400, too few merges to test",
                fast.n_components()
            );
        }
    }

    #[test]
    fn sparse_and_selection_kernels_have_the_dense_bits() {
        // congruence with F's zeros skipped, and the update records of a selection H read
        // instead of multiplied, against the dense kernels: equal bit for bit
        let (dx, dz) = (6usize, 3usize);
        let mix = clustered_mixture(dx, 50, 9, &[0, 1, 2], [1.0, 1.0]);
        let mut f = eye(dx, 1.0);
        for a in 0..3 {
            f[a * dx + a + 3] = 0.7;
        }
        f[5 * dx + 1] = -0.3;
        let nz = RowNonzeros::of(&f, dx);
        let q = mix.cov(3).to_vec();
        let mut h = vec![0.0; dz * dx];
        let sel = [4usize, 0, 2];
        for (a, &c) in sel.iter().enumerate() {
            h[a * dx + c] = 1.0;
        }
        assert_eq!(selection_of(&h, dz, dx), Some(sel.to_vec()));
        let mut h2 = h.clone();
        h2[1] = 2.0;
        assert_eq!(selection_of(&h2, dz, dx), None);
        let r = vec![4.0, 0.5, 0.1, 0.5, 3.0, 0.2, 0.1, 0.2, 5.0];
        for i in 0..mix.n_components() {
            let (m, p) = (mix.mean(i), mix.cov(i));
            let (mut dense, mut sparse, mut tmp) = (vec![0.0; 36], vec![0.0; 36], vec![0.0; 36]);
            congruence::<6>(&f, p, &q, &mut dense, &mut tmp, dx);
            congruence_sparse::<6>(&nz, p, &q, &mut sparse, &mut tmp, dx);
            assert_eq!(bits(&dense), bits(&sparse), "congruence, component {i}");
            congruence_sparse::<0>(&nz, p, &q, &mut sparse, &mut tmp, dx);
            assert_eq!(
                bits(&dense),
                bits(&sparse),
                "congruence (any d), component {i}"
            );
            let hl = Prepared::hot_len(dz);
            let cl = Prepared::cold_len(dx, dz);
            let mut sc = vec![0.0; 4 * dx * dx + 3 * dx * dz + 2 * dz * dz];
            let (mut hot_a, mut cold_a) = (vec![0.0; hl], vec![0.0; cl]);
            let (mut hot_b, mut cold_b) = (vec![0.0; hl], vec![0.0; cl]);
            let wpd = 0.3 + i as f64 * 0.01;
            assert!(prepare_one::<6, 3>(
                &h,
                &r,
                m,
                p,
                wpd,
                11.3,
                &mut hot_a,
                &mut cold_a,
                &mut sc,
                dx,
                dz
            ));
            assert!(prepare_one_sel::<6, 3>(
                &sel,
                &r,
                m,
                p,
                wpd,
                11.3,
                &mut hot_b,
                &mut cold_b,
                &mut sc,
                dx,
                dz
            ));
            assert_eq!(bits(&hot_a), bits(&hot_b), "hot record, component {i}");
            assert_eq!(bits(&cold_a), bits(&cold_b), "cold record, component {i}");
        }
        // four at a time in vector lanes (the AVX2 build where the CPU has it), against the
        // one-by-one records; then a lane whose S is not positive definite is reported
        let (hl, cl) = (Prepared::hot_len(dz), Prepared::cold_len(dx, dz));
        let mut sc = vec![0.0; 4 * dx * dx + 3 * dx * dz + 2 * dz * dz];
        for i0 in (0..mix.n_components() - 3).step_by(3) {
            let m4: [&[f64]; LANES] = core::array::from_fn(|l| mix.mean(i0 + l));
            let p4: [&[f64]; LANES] = core::array::from_fn(|l| mix.cov(i0 + l));
            let w4: [f64; LANES] = core::array::from_fn(|l| [0.7, 0.0, 1e-300, 3.0][l]);
            let (mut hot4, mut cold4) = (vec![0.0; LANES * hl], vec![0.0; LANES * cl]);
            prepare4::<6, 3>(&sel, &r, m4, p4, w4, 11.3, &mut hot4, &mut cold4).unwrap();
            for l in 0..LANES {
                let (mut hot1, mut cold1) = (vec![0.0; hl], vec![0.0; cl]);
                assert!(prepare_one_sel::<6, 3>(
                    &sel, &r, m4[l], p4[l], w4[l], 11.3, &mut hot1, &mut cold1, &mut sc, dx, dz
                ));
                assert_eq!(
                    bits(&hot4[l * hl..(l + 1) * hl]),
                    bits(&hot1),
                    "lane {l} of {i0}"
                );
                assert_eq!(
                    bits(&cold4[l * cl..(l + 1) * cl]),
                    bits(&cold1),
                    "lane {l} of {i0}"
                );
            }
        }
        let mut bad = mix.cov(2).to_vec();
        for a in 0..dx {
            for b in 0..dx {
                bad[a * dx + b] = if a == b && a == sel[1] { -9.0 } else { 0.0 };
            }
        }
        let m4: [&[f64]; LANES] = core::array::from_fn(|l| mix.mean(l));
        let p4: [&[f64]; LANES] = [mix.cov(0), mix.cov(1), &bad, &bad];
        let (mut hot4, mut cold4) = (vec![0.0; LANES * hl], vec![0.0; LANES * cl]);
        let got = prepare4::<6, 3>(&sel, &r, m4, p4, [1.0; LANES], 11.3, &mut hot4, &mut cold4);
        assert_eq!(got, Err(2));
    }

    /// The bit patterns of `v`, for the bitwise comparisons of the specialized kernels.
    fn bits(v: &[f64]) -> Vec<u64> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// A model with a selection `H` (rows `sel`) and the spawn terms `spawn`, and the dense model
    /// with the same `H` whose selection is forgotten (the one-by-one dense update records).
    fn selection_models(
        dx: usize,
        dz: usize,
        sel: &[usize],
        spawn: Vec<SpawnTerm>,
    ) -> (PhdModel, PhdModel) {
        let mut f = eye(dx, 1.0);
        for a in 0..dx / 2 {
            f[a * dx + a + dx / 2] = 0.7;
        }
        let mut h = vec![0.0; dz * dx];
        for (a, &c) in sel.iter().enumerate() {
            h[a * dx + c] = 1.0;
        }
        let mut r = eye(dz, 3.0);
        for a in 0..dz {
            for b in 0..dz {
                if a != b {
                    r[a * dz + b] = 0.4;
                }
            }
        }
        let birth = GaussianMixture::new(dx, vec![], vec![], vec![]).unwrap();
        let m = PhdModel::new(dx, dz, f, eye(dx, 0.1), h, r, 0.99, 0.9, birth, spawn).unwrap();
        assert_eq!(m.h_sel.as_deref(), Some(sel));
        let mut dense = m.clone();
        dense.h_sel = None;
        (m, dense)
    }

    #[test]
    fn lanes_and_whole_update_records_have_the_one_by_one_bits() {
        // every size with a lane build, and every remainder of four (13 components)
        for (dx, dz, sel) in [
            (6usize, 3usize, &[4usize, 0, 2][..]),
            (4, 2, &[3, 1][..]),
            (2, 1, &[1][..]),
        ] {
            let mix = clustered_mixture(dx, 13, 20 + dx as u64, &[0], [1.0, 1.0]);
            let (model, dense) = selection_models(dx, dz, sel, vec![]);
            for gamma in [11.3, f64::INFINITY] {
                let (mut a, mut b) = (Prepared::default(), Prepared::default());
                prepare(&mix, &model, gamma, &mut a).unwrap();
                prepare(&mix, &dense, gamma, &mut b).unwrap();
                assert_eq!(bits(&a.hot), bits(&b.hot), "hot, ({dx}, {dz}), γ = {gamma}");
                assert_eq!(
                    bits(&a.cold),
                    bits(&b.cold),
                    "cold, ({dx}, {dz}), γ = {gamma}"
                );
            }
            // the portable lanes against the dispatched ones (the AVX2 build where the CPU
            // has it)
            let (hl, cl) = (Prepared::hot_len(dz), Prepared::cold_len(dx, dz));
            let m4: [&[f64]; LANES] = core::array::from_fn(|l| mix.mean(l + 1));
            let p4: [&[f64]; LANES] = core::array::from_fn(|l| mix.cov(l + 1));
            let w4 = [0.7, 0.0, 1e-300, 3.0];
            let (mut h1, mut c1) = (vec![0.0; LANES * hl], vec![0.0; LANES * cl]);
            let (mut h2, mut c2) = (vec![0.0; LANES * hl], vec![0.0; LANES * cl]);
            let r = &model.r;
            let run = |h: &mut [f64], c: &mut [f64], portable: bool| match (dx, dz, portable) {
                (6, 3, true) => prepare4_sel::<6, 3>(sel, r, m4, p4, w4, 11.3, h, c),
                (6, 3, false) => prepare4::<6, 3>(sel, r, m4, p4, w4, 11.3, h, c),
                (4, 2, true) => prepare4_sel::<4, 2>(sel, r, m4, p4, w4, 11.3, h, c),
                (4, 2, false) => prepare4::<4, 2>(sel, r, m4, p4, w4, 11.3, h, c),
                (2, 1, true) => prepare4_sel::<2, 1>(sel, r, m4, p4, w4, 11.3, h, c),
                _ => prepare4::<2, 1>(sel, r, m4, p4, w4, 11.3, h, c),
            };
            run(&mut h1, &mut c1, true).unwrap();
            run(&mut h2, &mut c2, false).unwrap();
            assert_eq!(bits(&h1), bits(&h2), "portable lanes, ({dx}, {dz})");
            assert_eq!(bits(&c1), bits(&c2), "portable lanes, ({dx}, {dz})");
        }
    }

    #[test]
    fn the_lowest_failing_component_is_reported_with_lanes_or_without() {
        // components 2 and 3 have S not positive definite, 3 at the first Cholesky column and 2
        // only at the third: the lanes stop at column 0 with lane 3, the filter reports 2
        let (dx, dz, sel) = (6usize, 3usize, [4usize, 0, 2]);
        let (model, dense) = selection_models(dx, dz, &sel, vec![]);
        let good = clustered_mixture(dx, 8, 31, &[0], [1.0, 1.0]);
        let mut covs = good.covs().to_vec();
        for (k, bad_row) in [(2usize, sel[2]), (3, sel[0])] {
            let c = &mut covs[k * dx * dx..(k + 1) * dx * dx];
            c.fill(0.0);
            for a in 0..dx {
                c[a * dx + a] = if a == bad_row { -9.0 } else { 1.0 };
            }
        }
        let mix = GaussianMixture::from_parts_unchecked(
            dx,
            good.weights().to_vec(),
            good.means().to_vec(),
            covs,
        );
        for m in [&model, &dense] {
            match prepare(&mix, m, 11.3, &mut Prepared::default()) {
                Err(Error::NotPositiveDefinite { index, .. }) => assert_eq!(index, 2),
                other => panic!("expected component 2 not positive definite, got {other:?}"),
            }
        }
    }

    #[test]
    fn predicted_means_and_covariances_have_the_dense_bits() {
        // the prediction skips F's zeros; against the dense sums in column order, with a spawn
        // term whose offset has a −0.0 (the model stores +0.0) and negative and zero means
        let dx = 6;
        let mut fs = eye(dx, 0.9);
        fs[5] = -0.2;
        let spawn = SpawnTerm {
            weight: 0.05,
            f: fs.clone(),
            d: vec![-0.0, 1.5, -0.0, 0.0, -2.0, -0.0],
            q: eye(dx, 0.3),
        };
        let (model, _) = selection_models(dx, 3, &[0, 1, 2], vec![spawn.clone()]);
        let base = clustered_mixture(dx, 9, 41, &[0], [1.0, 1.0]);
        let mut means = base.means().to_vec();
        // signed zeros: a skipped `0·1.0` is +0.0 where the kept `0.9·(−0.0)` is −0.0
        means[..dx].copy_from_slice(&[-0.0, 1.0, -0.0, 0.5, -0.0, -0.0]);
        for v in &mut means[dx..2 * dx] {
            *v = -v.abs();
        }
        let prior =
            GaussianMixture::new(dx, base.weights().to_vec(), means, base.covs().to_vec()).unwrap();
        let pred = predict(&prior, &model).unwrap();
        let j = prior.n_components();
        let zero_d: Vec<f64> = spawn.d.iter().map(|v| v + 0.0).collect();
        for (b, (fm, off, q)) in [
            (&fs[..], Some(&zero_d[..]), &spawn.q[..]),
            (&model.f[..], None, &model.q[..]),
        ]
        .into_iter()
        .enumerate()
        {
            for i in 0..j {
                let mi = prior.mean(i);
                let want: Vec<f64> = (0..dx)
                    .map(|r| {
                        let mut s = off.map_or(0.0, |o| o[r]);
                        for c in 0..dx {
                            s += fm[r * dx + c] * mi[c];
                        }
                        s
                    })
                    .collect();
                let k = b * j + i;
                assert_eq!(
                    bits(pred.mean(k)),
                    bits(&want),
                    "mean, term {b}, component {i}"
                );
                let (mut p, mut tmp) = (vec![0.0; dx * dx], vec![0.0; dx * dx]);
                congruence::<6>(fm, prior.cov(i), q, &mut p, &mut tmp, dx);
                assert_eq!(bits(pred.cov(k)), bits(&p), "cov, term {b}, component {i}");
            }
        }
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
