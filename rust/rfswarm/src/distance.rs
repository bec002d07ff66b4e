//! RFS cost between Gaussian-mixture intensities (paper eq. `overalleqn`), with the gradient and
//! Hessian w.r.t. the stacked means of `f`.
//!
//! ```text
//! D(f, g) = Σ_ij w_fi w_fj N(m_fi; m_fj, P_fi+P_fj) + Σ_ij w_gi w_gj N(m_gi; m_gj, P_gi+P_gj)
//!         − 2 Σ_ij w_fi w_gj N(m_fi; m_gj, P_fi+P_gj) − α Σ_ij w_fi w_gj ln N(m_fi; m_gj, P_fi+P_gj)
//! ```
//!
//! α = 0 is the plain L2² distance `∫(f − g)²`. Also the Cauchy–Schwarz divergence
//! `−ln(⟨f,g⟩ / sqrt(⟨f,f⟩⟨g,g⟩))`, computed in log space so that far-apart mixtures do not
//! underflow.
//!
//! Every covariance sum `P_a + P_b` is factored once ([`RfsCost::new`]); when all covariances of
//! `f` are equal and all of `g` are equal (the paper's case) two factorizations serve every pair.
//! The prepared [`RfsCost`] is then evaluated for any means of `f` without further factorizations
//! or allocation (what iLQR does at every step and line-search trial).

use alloc::vec;
use alloc::vec::Vec;
use core::mem::MaybeUninit;

use crate::error::{Error, Result, check_finite, invalid, shape_err};
use crate::math::{LN_2PI, cpu_has_avx2, exp, exp_in_place, ln, madd};
use crate::mixture::GaussianMixture;
use crate::small::{
    SPD_LANES, cholesky, dot, dsz, matvec, scratch, spd_cholesky_lanes, spd_inverse,
    spd_inverse_lanes,
};

/// How many derivatives to compute.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Derivatives {
    /// value only
    Value = 0,
    /// value and gradient
    Gradient = 1,
    /// value, gradient and Hessian
    Hessian = 2,
}

impl Derivatives {
    /// From 0, 1 or 2.
    pub fn from_order(k: i64) -> Result<Self> {
        match k {
            0 => Ok(Self::Value),
            1 => Ok(Self::Gradient),
            2 => Ok(Self::Hessian),
            _ => Err(invalid("derivatives", "must be 0, 1 or 2")),
        }
    }
}

/// Value and (optionally) derivatives w.r.t. the stacked means of `f`
/// (`grad` has J·d entries, `hess` is J·d × J·d row-major; empty when not requested).
#[derive(Debug, Clone, PartialEq)]
pub struct CostValue {
    /// cost value
    pub value: f64,
    /// gradient (empty unless requested)
    pub grad: Vec<f64>,
    /// Hessian, row-major (empty unless requested)
    pub hess: Vec<f64>,
}

/// Factored covariance sums of one family of pairs: one shared factor, one per pair, or none
/// stored (`deferred`: each evaluation factors the sums of a row as it reaches it, see
/// [`RfsCost::unfactored`]).
#[derive(Debug, Clone)]
struct PairFactors {
    shared: bool,
    deferred: bool,
    /// S⁻¹ per pair (d·d each)
    inv: Vec<f64>,
    /// −½(d ln 2π + ln det S) per pair
    lognorm: Vec<f64>,
}

impl PairFactors {
    #[inline(always)]
    fn get(&self, p: usize, dd: usize) -> (&[f64], f64) {
        let p = if self.shared { 0 } else { p };
        (&self.inv[p * dd..(p + 1) * dd], self.lognorm[p])
    }
}

/// Mean of the points (n·d values, row-major) per coordinate; zeros for no points.
fn centroid(points: &[f64], d: usize) -> Vec<f64> {
    let mut c = vec![0.0; d];
    let n = points.len().checked_div(d).unwrap_or(0);
    if n == 0 {
        return c;
    }
    for p in points.chunks_exact(d) {
        for k in 0..d {
            c[k] += p[k];
        }
    }
    for v in c.iter_mut() {
        *v /= n as f64;
    }
    c
}

/// Where the kernel writes the Hessian: a caller's (J·d)² slice, or a vector whose spare capacity
/// it fills (nothing is zeroed first: the rows write every entry, see [`hess_storage`]).
enum HessOut<'a> {
    Slice(&'a mut [f64]),
    Append(&'a mut Vec<f64>),
}

/// The first `len` entries of the Hessian's storage as write-only memory: the caller's slice, or
/// the spare capacity of the appended vector (emptied first). The kernels write every entry of
/// the block rows they are given and read none, so no zeroing pass is needed; `hess_written`
/// then marks an appended vector's entries as initialized.
fn hess_storage<'b>(hess: &'b mut HessOut<'_>, len: usize) -> &'b mut [MaybeUninit<f64>] {
    match hess {
        HessOut::Slice(h) => {
            let h = &mut h[..len];
            // SAFETY: `MaybeUninit<f64>` has the size, alignment and validity of `f64` for
            // initialized values, and the kernels store only initialized `f64`s through the view
            // (never `MaybeUninit::uninit()`), so the slice stays initialized.
            #[allow(unsafe_code)]
            unsafe {
                core::slice::from_raw_parts_mut(h.as_mut_ptr().cast::<MaybeUninit<f64>>(), len)
            }
        }
        HessOut::Append(v) => {
            v.clear();
            v.reserve_exact(len);
            &mut v.spare_capacity_mut()[..len]
        }
    }
}

/// After the rows have written all `len` entries of [`hess_storage`]: an appended vector's
/// length becomes `len`.
fn hess_written(hess: &mut HessOut<'_>, len: usize) {
    if let HessOut::Append(v) = hess {
        // SAFETY: `hess_storage` reserved `len` entries, and the kernel has written every one of
        // them (each row writes its whole d × J·d strip: its off-diagonal blocks pair by pair,
        // or zeros when λ = 0, and then its diagonal block; the test
        // `every_hessian_entry_is_written` checks this against a NaN-filled buffer).
        #[allow(unsafe_code)]
        unsafe {
            v.set_len(len);
        }
    }
}

/// Per-row work space of the shared-factor kernel: the exponent (then the coefficient) of every
/// pair of a row, a second row-length buffer (the f–g gradient weights), and the row's rank-one
/// sums.
#[derive(Debug, Clone, Default)]
struct Scratch {
    e: Vec<f64>,
    rank1: Vec<f64>,
}

impl Scratch {
    /// (per rayon worker, in the parallel build only)
    #[cfg(feature = "parallel")]
    fn new(pairs: usize, d: usize) -> Self {
        let mut s = Self::default();
        s.fit(pairs, d);
        s
    }

    /// Lengths for rows of `pairs` pairs in dimension `d` (the row code writes before it reads).
    fn fit(&mut self, pairs: usize, d: usize) {
        self.e.resize(2 * pairs, 0.0);
        self.rank1.resize(d * d, 0.0);
    }
}

/// One row's factored covariance sums when a family is deferred: the f–f sums `P_i + P_j` from
/// column `ff_start` on, then the f–g sums `P_i + Q_j` (inverse d² values and log-normalizer each).
#[derive(Debug, Clone, Default)]
struct RowFactors {
    ff_inv: Vec<f64>,
    ff_ln: Vec<f64>,
    ff_start: usize,
    fg_inv: Vec<f64>,
    fg_ln: Vec<f64>,
}

/// Reusable buffers of [`RfsCost`] evaluations: one per caller (a solver keeps one for all its
/// stages and line-search trials), passed to [`RfsCost::eval_with`], so that repeated evaluations
/// allocate nothing. In the iLQR loop at N = 12 the per-call buffers had cost a fifth of an
/// iteration in the allocator.
#[derive(Debug, Clone, Default)]
pub struct CostWork {
    rows: Vec<f64>,
    ys: Vec<f64>,
    sc: Scratch,
    rf: RowFactors,
    /// the means of f in the lane layout ([`LaneData`]), per evaluation
    fm_t: Vec<f64>,
}

/// `(d(d+1)/2, w)`: the number of products z_r z_k (r ≤ k) and the width of a `g_rec` record
/// (those, z, and 1, rounded up to a multiple of 4 so that records stay 32-byte multiples).
#[inline(always)]
const fn rec_width(d: usize) -> (usize, usize) {
    let tri = d * (d + 1) / 2;
    (tri, (tri + d + 1).div_ceil(4) * 4)
}

// Sums over a row of pairs in eight interleaved lanes (then the lanes in a fixed order): the
// lanes are independent, so the compiler keeps them in vector registers, and the result is the
// same on every build (no reassociation is left to the compiler).
const LANES: usize = 8;

#[inline(always)]
fn fold_lanes(acc: [f64; LANES], tail: f64) -> f64 {
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// Σ x_j.
#[inline(always)]
fn lane_sum(x: &[f64]) -> f64 {
    let mut acc = [0.0_f64; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for l in 0..LANES {
            acc[l] += c[l];
        }
    }
    fold_lanes(acc, it.remainder().iter().sum())
}

/// Σ a_j b_j (equal lengths).
#[inline(always)]
fn lane_dot(a: &[f64], b: &[f64]) -> f64 {
    let b = &b[..a.len()];
    let mut acc = [0.0_f64; LANES];
    let (mut ia, mut ib) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    for (ca, cb) in (&mut ia).zip(&mut ib) {
        for l in 0..LANES {
            acc[l] += ca[l] * cb[l];
        }
    }
    let tail = ia
        .remainder()
        .iter()
        .zip(ib.remainder())
        .map(|(x, y)| x * y)
        .sum();
    fold_lanes(acc, tail)
}

/// Σ c_j (y0 − y_j) (equal lengths).
#[inline(always)]
fn lane_dot_diff(c: &[f64], y0: f64, y: &[f64]) -> f64 {
    let y = &y[..c.len()];
    let mut acc = [0.0_f64; LANES];
    let (mut ic, mut iy) = (c.chunks_exact(LANES), y.chunks_exact(LANES));
    for (cc, cy) in (&mut ic).zip(&mut iy) {
        for l in 0..LANES {
            acc[l] += cc[l] * (y0 - cy[l]);
        }
    }
    let tail = ic
        .remainder()
        .iter()
        .zip(iy.remainder())
        .map(|(a, b)| a * (y0 - b))
        .sum();
    fold_lanes(acc, tail)
}

fn factor_sum(
    pa: &[f64],
    pb: &[f64],
    d: usize,
    work: &mut [f64],
    out_inv: &mut Vec<f64>,
    out_ln: &mut Vec<f64>,
) -> Result<()> {
    let start = out_inv.len();
    out_inv.extend(pa.iter().zip(pb).map(|(a, b)| a + b));
    let logdet =
        spd_inverse::<0>(&mut out_inv[start..], d, work).ok_or(Error::NotPositiveDefinite {
            arg: "covs (sum of a covariance pair)".into(),
            index: 0,
        })?;
    out_ln.push(-0.5 * (d as f64 * LN_2PI + logdet));
    Ok(())
}

/// Factor `a_i + b_j` for the pairs of each row `i` (`cols(i)` gives the j range of row i) into
/// contiguous storage, rows in order; rows run in parallel with the `parallel` feature.
fn factor_rows(
    covs_a: &[f64],
    covs_b: &[f64],
    d: usize,
    n_rows: usize,
    cols: impl Fn(usize) -> core::ops::Range<usize> + Sync,
) -> Result<(Vec<f64>, Vec<f64>)> {
    let dd = d * d;
    let total: usize = (0..n_rows).map(|i| cols(i).len()).sum();
    let mut inv = vec![0.0; total * dd];
    let mut lognorm = vec![0.0; total];
    // split the outputs into per-row segments
    let mut segs: Vec<(usize, &mut [f64], &mut [f64])> = Vec::with_capacity(n_rows);
    {
        let (mut ri, mut rl) = (&mut inv[..], &mut lognorm[..]);
        for i in 0..n_rows {
            let len = cols(i).len();
            let (a, b) = core::mem::take(&mut ri).split_at_mut(len * dd);
            let (c, e) = core::mem::take(&mut rl).split_at_mut(len);
            segs.push((i, a, c));
            ri = b;
            rl = e;
        }
    }
    let wide = cpu_has_avx2();
    let row = |(i, seg_inv, seg_ln): &mut (usize, &mut [f64], &mut [f64])| -> Result<()> {
        let pa = &covs_a[*i * dd..(*i + 1) * dd];
        factor_pairs(pa, covs_b, cols(*i), d, seg_inv, seg_ln, wide).map_err(|j| {
            Error::NotPositiveDefinite {
                arg: "covs (sum of a covariance pair)".into(),
                index: j,
            }
        })
    };
    #[cfg(feature = "parallel")]
    {
        // (a 6×6 factorization and inverse is ~150 ns: split only ≳ 1 ms of them)
        if total >= 8192 && rayon::current_num_threads() > 1 {
            use rayon::prelude::*;
            segs.par_iter_mut().map(row).collect::<Result<Vec<()>>>()?;
            drop(segs);
            return Ok((inv, lognorm));
        }
    }
    for sgm in segs.iter_mut() {
        row(sgm)?;
    }
    drop(segs);
    Ok((inv, lognorm))
}

/// Factor the sums `pa + P_b,j` for j in `js` (inverse into `out_inv`, d² values each, and the
/// Gaussian log-normalizer into `out_ln`); `Err(j)` for the first sum that is not positive
/// definite. For d ≤ 6 the sums go eight at a time through [`spd_inverse_lanes`] (the same results
/// to rounding as one at a time, faster); `wide` runs the AVX2 build of the same code
/// (the caller has checked the CPU).
fn factor_pairs(
    pa: &[f64],
    covs_b: &[f64],
    js: core::ops::Range<usize>,
    d: usize,
    out_inv: &mut [f64],
    out_ln: &mut [f64],
    wide: bool,
) -> core::result::Result<(), usize> {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if wide {
        // SAFETY: `wide` is only true when `cpu_has_avx2()` reported AVX2 and FMA on this CPU,
        // the one requirement of a `#[target_feature(enable = "avx2,fma")]` function.
        #[allow(unsafe_code)]
        return unsafe { factor_pairs_avx2(pa, covs_b, js, d, out_inv, out_ln) };
    }
    let _ = wide;
    factor_pairs_body::<false>(pa, covs_b, js, d, out_inv, out_ln)
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2,fma")]
fn factor_pairs_avx2(
    pa: &[f64],
    covs_b: &[f64],
    js: core::ops::Range<usize>,
    d: usize,
    out_inv: &mut [f64],
    out_ln: &mut [f64],
) -> core::result::Result<(), usize> {
    factor_pairs_body::<true>(pa, covs_b, js, d, out_inv, out_ln)
}

#[inline(always)]
fn factor_pairs_body<const F: bool>(
    pa: &[f64],
    covs_b: &[f64],
    js: core::ops::Range<usize>,
    d: usize,
    out_inv: &mut [f64],
    out_ln: &mut [f64],
) -> core::result::Result<(), usize> {
    let dd = d * d;
    let norm = |logdet: f64| -0.5 * (d as f64 * LN_2PI + logdet);
    let mut work = [0.0_f64; 64];
    let mut work_v = Vec::new();
    let work = scratch(&mut work, &mut work_v, dd);
    // one at a time: the remainder, d > 6, and any group the lanes refused
    let mut one = |k: usize,
                   j: usize,
                   out_inv: &mut [f64],
                   out_ln: &mut [f64]|
     -> core::result::Result<(), usize> {
        let pb = &covs_b[j * dd..(j + 1) * dd];
        let out = &mut out_inv[k * dd..(k + 1) * dd];
        for t in 0..dd {
            out[t] = pa[t] + pb[t];
        }
        let logdet = match d {
            1 => spd_inverse::<1>(out, d, work),
            2 => spd_inverse::<2>(out, d, work),
            3 => spd_inverse::<3>(out, d, work),
            4 => spd_inverse::<4>(out, d, work),
            5 => spd_inverse::<5>(out, d, work),
            6 => spd_inverse::<6>(out, d, work),
            _ => spd_inverse::<0>(out, d, work),
        }
        .ok_or(j)?;
        out_ln[k] = norm(logdet);
        Ok(())
    };
    let len = js.len();
    let mut k = 0;
    if d <= 6 {
        let mut lanes = [[0.0_f64; SPD_LANES]; 36];
        let mut ld = [0.0_f64; SPD_LANES];
        while k + SPD_LANES <= len {
            for l in 0..SPD_LANES {
                let j = js.start + k + l;
                let pb = &covs_b[j * dd..(j + 1) * dd];
                for t in 0..dd {
                    lanes[t][l] = pa[t] + pb[t];
                }
            }
            let ok = match d {
                1 => spd_inverse_lanes::<1, F>(&mut lanes, &mut ld),
                2 => spd_inverse_lanes::<2, F>(&mut lanes, &mut ld),
                3 => spd_inverse_lanes::<3, F>(&mut lanes, &mut ld),
                4 => spd_inverse_lanes::<4, F>(&mut lanes, &mut ld),
                5 => spd_inverse_lanes::<5, F>(&mut lanes, &mut ld),
                _ => spd_inverse_lanes::<6, F>(&mut lanes, &mut ld),
            };
            if ok {
                for l in 0..SPD_LANES {
                    let out = &mut out_inv[(k + l) * dd..(k + l + 1) * dd];
                    for t in 0..dd {
                        out[t] = lanes[t][l];
                    }
                    out_ln[k + l] = norm(ld[l]);
                }
            } else {
                for l in 0..SPD_LANES {
                    one(k + l, js.start + k + l, out_inv, out_ln)?;
                }
            }
            k += SPD_LANES;
        }
    }
    while k < len {
        one(k, js.start + k, out_inv, out_ln)?;
        k += 1;
    }
    Ok(())
}

/// Lanes of the general-covariance row kernel ([`RfsCost::row_lanes`]): those of
/// [`spd_inverse_lanes`].
const PL: usize = SPD_LANES;

/// Index of entry (r, c), r ≤ c, in the upper triangle (row by row) of a d×d matrix.
#[inline(always)]
const fn ut(r: usize, c: usize, d: usize) -> usize {
    r * (2 * d + 1 - r) / 2 + c - r
}

/// An unfactored cost's data in lane layout, for [`RfsCost::row_lanes`]: component j's value t
/// at `t·Jp + j`, with J padded up to `Jp`, a multiple of eight, so that eight consecutive
/// components are one contiguous load per value. Padding components repeat component 0 (so their
/// covariance sums are as well conditioned as real ones) and have weight zero (so they add
/// nothing).
#[derive(Debug, Clone)]
struct LaneData {
    jfp: usize,
    jgp: usize,
    /// covariances of f (d² values each)
    fc_t: Vec<f64>,
    /// covariances of g
    gc_t: Vec<f64>,
    /// means of g
    gm_t: Vec<f64>,
    /// weights, padded with zeros
    fwp: Vec<f64>,
    gwp: Vec<f64>,
    /// f (without means) and g in blocks of four for the AVX2 register kernel
    /// ([`crate::quad::quad_layout`])
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    fq: Vec<f64>,
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    gq: Vec<f64>,
}

/// `n` records of `w` values transposed into the lane layout with `np` columns.
fn lane_layout(x: &[f64], w: usize, n: usize, np: usize) -> Vec<f64> {
    let mut out = vec![0.0; w * np];
    if n > 0 {
        for t in 0..w {
            for j in 0..np {
                let src = if j < n { j } else { 0 };
                out[t * np + j] = x[src * w + t];
            }
        }
    }
    out
}

impl LaneData {
    fn new(f: &GaussianMixture, g: &GaussianMixture) -> Self {
        let d = f.dim();
        let (jf, jg) = (f.n_components(), g.n_components());
        let (jfp, jgp) = (jf.div_ceil(PL) * PL, jg.div_ceil(PL) * PL);
        let pad = |w: &[f64], np: usize| {
            let mut v = w.to_vec();
            v.resize(np, 0.0);
            v
        };
        Self {
            jfp,
            jgp,
            fc_t: lane_layout(f.covs(), d * d, jf, jfp),
            gc_t: lane_layout(g.covs(), d * d, jg, jgp),
            gm_t: lane_layout(g.means(), d, jg, jgp),
            fwp: pad(f.weights(), jfp),
            gwp: pad(g.weights(), jgp),
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            fq: crate::quad::quad_layout(d, f.weights(), f.means(), f.covs(), jfp, false),
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            gq: crate::quad::quad_layout(d, g.weights(), g.means(), g.covs(), jgp, true),
        }
    }

    /// The means of f (J·d values) into `out` in lane layout, followed (in x86-64 builds) by the
    /// same in blocks of four ([`crate::quad::means_quads`]) from `d·Jp` on.
    fn means_into(&self, fm: &[f64], d: usize, out: &mut Vec<f64>) {
        let jf = fm.len() / d.max(1);
        out.clear();
        out.resize(d * self.jfp, 0.0);
        if jf > 0 {
            for k in 0..d {
                let row = &mut out[k * self.jfp..(k + 1) * self.jfp];
                for (j, o) in row.iter_mut().enumerate() {
                    *o = fm[if j < jf { j } else { 0 } * d + k];
                }
            }
        }
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        {
            out.resize(2 * d * self.jfp, 0.0);
            crate::quad::means_quads(fm, d, self.jfp, &mut out[d * self.jfp..]);
        }
    }
}

/// The lower triangles of the sums `pa + P_j` for the eight columns j0..j0+8 of a lane layout
/// `ct` with `jp` columns (what the lane factorizations read), into `out[t][l]`. Constant trip
/// counts, so that the loops unroll (see [`spd_inverse_lanes`]).
#[inline(always)]
fn lane_sums<const D: usize>(
    pa: &[f64; 36],
    ct: &[f64],
    jp: usize,
    j0: usize,
    out: &mut [[f64; PL]; 36],
) {
    for r in 0..D {
        for c in 0..D {
            if c <= r {
                let t = r * D + c;
                let src = &ct[t * jp + j0..t * jp + j0 + PL];
                for l in 0..PL {
                    out[t][l] = pa[t] + src[l];
                }
            }
        }
    }
}

/// Gaussian log-normalizers `−½(d ln 2π + ln det)` from the log-determinants `ld`.
#[inline(always)]
fn lane_lognorm<const D: usize>(ld: &[f64; PL], lnn: &mut [f64; PL]) {
    for l in 0..PL {
        lnn[l] = -0.5 * (D as f64 * LN_2PI + ld[l]);
    }
}

/// `lnv = lnn − ½q` (the log of `N(m_i; m_j, S)` from the quadratic form q) and `e = exp(lnv)`.
#[inline(always)]
fn lane_density<const F: bool>(
    lnn: &[f64; PL],
    q: &[f64; PL],
    lnv: &mut [f64; PL],
    e: &mut [f64; PL],
) {
    for l in 0..PL {
        lnv[l] = lnn[l] - 0.5 * q[l];
    }
    *e = *lnv;
    exp_in_place::<F>(e);
}

/// The sums `pa + P_j` for the eight columns j0..j0+8 of a lane layout `ct` with `jp` columns:
/// inverses into `inv` (entry t of column j0 + l at `inv[t][l]`) and Gaussian log-normalizers
/// `−½(d ln 2π + ln det)` into `lnn`. When the lanes refuse a group (see [`spd_inverse_lanes`])
/// it is redone one sum at a time; `Err(j)` for a sum that is not positive definite, column j <
/// `valid` (a failing padding column gets a zero inverse and normalizer 0; its weight is zero).
#[inline(always)]
fn factor_lanes<const D: usize, const F: bool>(
    pa: &[f64; 36],
    ct: &[f64],
    jp: usize,
    j0: usize,
    valid: usize,
    inv: &mut [[f64; PL]; 36],
    lnn: &mut [f64; PL],
) -> core::result::Result<(), usize> {
    lane_sums::<D>(pa, ct, jp, j0, inv);
    let mut ld = [0.0_f64; PL];
    if !spd_inverse_lanes::<D, F>(inv, &mut ld) {
        let mut w = [0.0_f64; 36];
        lanes_one_at_a_time::<D>(
            pa,
            ct,
            (jp, j0, valid),
            &mut ld,
            |m| spd_inverse::<D>(m, D, &mut w),
            |l, m| {
                for t in 0..D * D {
                    inv[t][l] = m.map_or(0.0, |m| m[t]);
                }
            },
        )?;
    }
    lane_lognorm::<D>(&ld, lnn);
    Ok(())
}

/// The fallback of [`factor_lanes`] and [`cholesky_lanes`] when the lanes refuse a group: each
/// sum `pa + P_j` of the group rebuilt and factored alone by `factor` (in place; its log-
/// determinant, or `None` when it is not positive definite), then `store(l, Some(m))`; `Err(j)`
/// for a failing column j < `valid`, and a failing padding column gets `store(l, None)` and the
/// normalizer 0 (its weight is zero). `cols` = `(jp, j0, valid)` as in [`factor_lanes`].
#[inline(always)]
fn lanes_one_at_a_time<const D: usize>(
    pa: &[f64; 36],
    ct: &[f64],
    (jp, j0, valid): (usize, usize, usize),
    ld: &mut [f64; PL],
    mut factor: impl FnMut(&mut [f64]) -> Option<f64>,
    mut store: impl FnMut(usize, Option<&[f64]>),
) -> core::result::Result<(), usize> {
    for l in 0..PL {
        let j = j0 + l;
        let mut m = [0.0_f64; 36];
        for t in 0..D * D {
            m[t] = pa[t] + ct[t * jp + j];
        }
        match factor(&mut m[..D * D]) {
            Some(v) => {
                store(l, Some(&m[..D * D]));
                ld[l] = v;
            }
            None if j < valid => return Err(j),
            None => {
                store(l, None);
                ld[l] = -(D as f64) * LN_2PI;
            }
        }
    }
    Ok(())
}

/// [`factor_lanes`] without the inverses, for an evaluation without the Hessian (which needs
/// only triangular solves, [`pair_lanes_chol`]): the lower triangle of `fac` holds the Cholesky
/// factors L and `rdiag` the reciprocals `1/l_jj`; `lnn` and `Err(j)` as there.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn cholesky_lanes<const D: usize, const F: bool>(
    pa: &[f64; 36],
    ct: &[f64],
    jp: usize,
    j0: usize,
    valid: usize,
    fac: &mut [[f64; PL]; 36],
    rdiag: &mut [[f64; PL]; 6],
    lnn: &mut [f64; PL],
) -> core::result::Result<(), usize> {
    lane_sums::<D>(pa, ct, jp, j0, fac);
    let mut ld = [0.0_f64; PL];
    if !spd_cholesky_lanes::<D, F>(fac, &mut ld, rdiag) {
        lanes_one_at_a_time::<D>(
            pa,
            ct,
            (jp, j0, valid),
            &mut ld,
            |m| cholesky::<D>(m, D),
            |l, m| match m {
                Some(m) => {
                    for t in 0..D * D {
                        fac[t][l] = m[t];
                    }
                    for k in 0..D {
                        rdiag[k][l] = 1.0 / m[k * D + k];
                    }
                }
                // a padding column: the identity (its weight is zero)
                None => {
                    for t in 0..D * D {
                        fac[t][l] = if t % (D + 1) == 0 { 1.0 } else { 0.0 };
                    }
                    for k in 0..D {
                        rdiag[k][l] = 1.0;
                    }
                }
            },
        )?;
    }
    lane_lognorm::<D>(&ld, lnn);
    Ok(())
}

/// [`pair_lanes`] from Cholesky factors ([`cholesky_lanes`]): `y = L⁻¹(m_i − m_j)` by forward
/// substitution, `q = yᵀy`, and, when `want_s`, `s = L⁻ᵀy` by back substitution.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn pair_lanes_chol<const D: usize, const F: bool>(
    mi: &[f64; 6],
    mt: &[f64],
    jp: usize,
    j0: usize,
    fac: &[[f64; PL]; 36],
    rdiag: &[[f64; PL]; 6],
    lnn: &[f64; PL],
    want_s: bool,
    s: &mut [[f64; PL]; 6],
    lnv: &mut [f64; PL],
    e: &mut [f64; PL],
) {
    let mut y = [[0.0_f64; PL]; 6];
    let mut q = [0.0_f64; PL];
    for r in 0..D {
        let src = &mt[r * jp + j0..r * jp + j0 + PL];
        let mut v = [0.0_f64; PL];
        for l in 0..PL {
            v[l] = mi[r] - src[l];
        }
        for k in 0..D {
            if k < r {
                for l in 0..PL {
                    v[l] = madd::<F>(-fac[r * D + k][l], y[k][l], v[l]);
                }
            }
        }
        for l in 0..PL {
            y[r][l] = v[l] * rdiag[r][l];
            q[l] += y[r][l] * y[r][l];
        }
    }
    if want_s {
        for rr in 0..D {
            let r = D - 1 - rr;
            let mut v = y[r];
            for k in 0..D {
                if k > r {
                    for l in 0..PL {
                        v[l] = madd::<F>(-fac[k * D + r][l], s[k][l], v[l]);
                    }
                }
            }
            for l in 0..PL {
                s[r][l] = v[l] * rdiag[r][l];
            }
        }
    }
    lane_density::<F>(lnn, &q, lnv, e);
}

/// For the eight columns j0..j0+8 of the lane-layout means `mt` (`jp` columns), with their
/// factored sums `inv`, `lnn`: `s = S⁻¹(m_i − m_j)`, `lnv = lnn − ½ sᵀ(m_i − m_j)` (the log of
/// `N(m_i; m_j, S)`) and `e = exp(lnv)`, lane-interleaved.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn pair_lanes<const D: usize, const F: bool>(
    mi: &[f64; 6],
    mt: &[f64],
    jp: usize,
    j0: usize,
    inv: &[[f64; PL]; 36],
    lnn: &[f64; PL],
    s: &mut [[f64; PL]; 6],
    lnv: &mut [f64; PL],
    e: &mut [f64; PL],
) {
    let mut diff = [[0.0_f64; PL]; 6];
    for k in 0..D {
        let src = &mt[k * jp + j0..k * jp + j0 + PL];
        for l in 0..PL {
            diff[k][l] = mi[k] - src[l];
        }
    }
    let mut q = [0.0_f64; PL];
    for r in 0..D {
        let mut v = [0.0_f64; PL];
        for c in 0..D {
            for l in 0..PL {
                v[l] = madd::<F>(inv[r * D + c][l], diff[c][l], v[l]);
            }
        }
        for l in 0..PL {
            q[l] = madd::<F>(v[l], diff[r][l], q[l]);
        }
        s[r] = v;
    }
    lane_density::<F>(lnn, &q, lnv, e);
}

/// Row R of the lane-interleaved d×d blocks `m` (entry (r, c) of lane l at `m[r·D + c][l]`) into
/// the Hessian rows `h` (`n` columns): lane l's row R at `h[R·n + col + l·D..][..D]` (nothing for
/// R ≥ D). A transpose by constant-index copies. (The eleventh session's AVX2 build did it by
/// register shuffles; on AVX2 CPUs the register kernel, `crate::quad`, now writes the Hessian, and
/// this row is the portable build only.)
#[inline(always)]
fn store_block_row<const D: usize, const R: usize>(
    m: &[[f64; PL]; 36],
    h: &mut [MaybeUninit<f64>],
    n: usize,
    col: usize,
) {
    if R >= D {
        return;
    }
    let out = &mut h[R * n + col..R * n + col + PL * D];
    for l in 0..PL {
        for cc in 0..D {
            out[l * D + cc] = MaybeUninit::new(m[R * D + cc][l]);
        }
    }
}

/// Below this much work (pair evaluations, ×4 with the Hessian) a call stays on one thread: a
/// parallel region pays ~100 µs to wake rayon's workers on a 2-vCPU VM, so only calls of roughly a
/// millisecond or more are split (N = 100 with the Hessian is; N = 50, or any value-only call at
/// N ≤ 100, is not).
#[cfg(feature = "parallel")]
const PARALLEL_MIN_PAIRS: usize = 1 << 15;

/// Index of the pair (i, j), i ≤ j, in the row-major upper triangle (with diagonal) of J×J.
#[inline(always)]
fn tri(i: usize, j: usize, n: usize) -> usize {
    // row i starts after Σ_{k<i} (n − k) = i·n − i(i−1)/2 entries
    let skipped = if i == 0 { 0 } else { i * (i - 1) / 2 };
    i * n - skipped + (j - i)
}

/// `⟨g, g⟩ = Σ_ij w_i w_j N(m_i; m_j, P_i + P_j)` and its logarithm (computed in log space).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SelfInner {
    /// ⟨g, g⟩
    pub value: f64,
    /// ln ⟨g, g⟩ (−∞ for an empty or zero-weight mixture)
    pub log: f64,
}

/// The self inner product `⟨g, g⟩` of a mixture (the f-independent term of the L2² distance).
pub fn self_inner(g: &GaussianMixture) -> Result<SelfInner> {
    let d = g.dim();
    let jg = g.n_components();
    let g_eq = g.has_equal_covariances();
    let mut work = vec![0.0; d * d];
    let mut terms = Vec::with_capacity(jg * (jg + 1) / 2);
    let mut inv = Vec::new();
    let mut lnn = Vec::new();
    let mut diff = vec![0.0; d];
    let mut s = vec![0.0; d];
    let lnw: Vec<f64> = g.weights().iter().map(|&w| ln(w)).collect();
    for i in 0..jg {
        for j in i..jg {
            if !g_eq || inv.is_empty() {
                inv.clear();
                lnn.clear();
                factor_sum(g.cov(i), g.cov(j), d, &mut work, &mut inv, &mut lnn)?;
            }
            for k in 0..d {
                diff[k] = g.mean(i)[k] - g.mean(j)[k];
            }
            matvec::<0>(&inv, &diff, &mut s, d);
            let q = dot::<0>(&s, &diff, d);
            let lw = lnw[i] + lnw[j] + lnn[0] - 0.5 * q;
            terms.push(if i == j {
                lw
            } else {
                lw + core::f64::consts::LN_2
            });
        }
    }
    // one vectorized exponential per pair for both the value and its logarithm:
    // Σ eᵗ = eᵐ Σ eᵗ⁻ᵐ with m the largest term (a problem builds this for each of its T + 1 stages)
    let m = terms.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b));
    if m == f64::NEG_INFINITY {
        return Ok(SelfInner {
            value: 0.0,
            log: f64::NEG_INFINITY,
        });
    }
    for t in terms.iter_mut() {
        *t -= m;
    }
    exp_in_place::<false>(&mut terms);
    let sum: f64 = terms.iter().sum();
    Ok(SelfInner {
        value: exp(m) * sum,
        log: m + ln(sum),
    })
}

/// The RFS cost with factored covariance sums, ready to evaluate for any means of `f`.
#[derive(Debug, Clone)]
pub struct RfsCost {
    dim: usize,
    alpha: f64,
    /// weight λ of the L2² part (1 in the paper; 0 leaves the pure quadratic tracking cost)
    l2: f64,
    fw: Vec<f64>,
    gw: Vec<f64>,
    gm: Vec<f64>,
    /// `c_g`, the centroid of g's means (d values) when the f–g factor is shared (else empty)
    g_center: Vec<f64>,
    /// with `z_j = S_fg⁻¹ (m_gj − c_g)` (centred on `c_g`, so that differences of these products
    /// lose precision relative to |m − c|, not to |m|): the z_j transposed (coordinate k of
    /// component j at `k·J_g + j`), then `m_gj − c_g` the same way, so that the row loops run over
    /// j contiguously (empty unless shared)
    g_t: Vec<f64>,
    /// per component of g, the record `[z_r z_k (r ≤ k, row by row) | z | 1 | 0…]`,
    /// [`rec_width`] values: one weighted pass over them gives every sum the diagonal Hessian
    /// block needs (empty unless shared)
    g_rec: Vec<f64>,
    ff: PairFactors,
    /// the covariances of f and of g, kept only for a deferred family (else empty)
    fc: Vec<f64>,
    gc: Vec<f64>,
    /// the same data in the lane layout of [`RfsCost::row_lanes`] (d ≤ 6, unfactored costs)
    lanes: Option<LaneData>,
    /// `N(0; 0, S_ff)` when the f–f factor is shared: every row's own term, exponentiated once
    ff_norm0: f64,
    fg: PairFactors,
    /// Σ_ij w_gi w_gj N(m_gi; m_gj, P_gi+P_gj): independent of f
    gg_value: f64,
    /// ln of `gg_value`, computed in log space
    gg_log: f64,
}

fn log_sum_exp(xs: &[f64]) -> f64 {
    let m = xs.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b));
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + ln(xs.iter().map(|x| exp(x - m)).sum::<f64>())
}

impl RfsCost {
    /// Prepare the cost between `f` (its weights and covariances; the means are supplied at
    /// evaluation) and the fixed `g`, with quadratic weight `alpha ≥ 0`.
    pub fn new(f: &GaussianMixture, g: &GaussianMixture, alpha: f64) -> Result<Self> {
        Self::with_self_inner(f, g, alpha, None)
    }

    /// As [`RfsCost::new`], reusing a precomputed `⟨g, g⟩` (from [`self_inner`] of the same `g`):
    /// the desired formation is usually fixed while `f` changes, so callers cache it.
    pub fn with_self_inner(
        f: &GaussianMixture,
        g: &GaussianMixture,
        alpha: f64,
        gg: Option<SelfInner>,
    ) -> Result<Self> {
        Self::build(f, g, alpha, gg, false)
    }

    /// As [`RfsCost::with_self_inner`] for a single evaluation: the covariance sums of a family
    /// whose covariances differ are not factored and stored here (J(J+1)/2 + J·J_g sums of d²
    /// values: 4.3 MB at J = 100, d = 6, 430 MB at J = 1000) but by each evaluation, row by row,
    /// into O((J + J_g) d²) of scratch. A sum that is not positive definite is then reported by
    /// the evaluation. With derivatives each f–f sum is factored by both of its rows; for
    /// repeated evaluations (a solver's stages, line searches) [`RfsCost::with_self_inner`]
    /// factors once. Equal covariances (one shared factor) are prepared the same way by both.
    pub fn unfactored(
        f: &GaussianMixture,
        g: &GaussianMixture,
        alpha: f64,
        gg: Option<SelfInner>,
    ) -> Result<Self> {
        Self::build(f, g, alpha, gg, true)
    }

    fn build(
        f: &GaussianMixture,
        g: &GaussianMixture,
        alpha: f64,
        gg: Option<SelfInner>,
        defer: bool,
    ) -> Result<Self> {
        if !alpha.is_finite() {
            return Err(Error::NonFinite {
                arg: "alpha".into(),
            });
        }
        if alpha < 0.0 {
            return Err(invalid("alpha", "must be >= 0"));
        }
        let d = f.dim();
        if g.dim() != d {
            return Err(shape_err(
                "g",
                alloc::format!("a mixture of dimension {d} (that of f)"),
                alloc::format!("dimension {}", g.dim()),
            ));
        }
        let (jf, jg) = (f.n_components(), g.n_components());
        let dd = d * d;
        let mut work = vec![0.0; dd];
        let f_eq = f.has_equal_covariances();
        let g_eq = g.has_equal_covariances();

        let mut ff = PairFactors {
            shared: f_eq,
            deferred: defer && !f_eq,
            inv: Vec::new(),
            lognorm: Vec::new(),
        };
        if jf > 0 && !ff.deferred {
            if f_eq {
                factor_sum(
                    f.cov(0),
                    f.cov(0),
                    d,
                    &mut work,
                    &mut ff.inv,
                    &mut ff.lognorm,
                )?;
            } else {
                let (inv, ln) = factor_rows(f.covs(), f.covs(), d, jf, |i| i..jf)?;
                ff.inv = inv;
                ff.lognorm = ln;
            }
        }
        let shared_fg = f_eq && g_eq;
        let mut fg = PairFactors {
            shared: shared_fg,
            deferred: defer && !shared_fg,
            inv: Vec::new(),
            lognorm: Vec::new(),
        };
        if jf > 0 && jg > 0 && !fg.deferred {
            if shared_fg {
                factor_sum(
                    f.cov(0),
                    g.cov(0),
                    d,
                    &mut work,
                    &mut fg.inv,
                    &mut fg.lognorm,
                )?;
            } else {
                let (inv, ln) = factor_rows(f.covs(), g.covs(), d, jf, |_| 0..jg)?;
                fg.inv = inv;
                fg.lognorm = ln;
            }
        }
        let SelfInner {
            value: gg_value,
            log: gg_log,
        } = match gg {
            Some(v) => v,
            None => self_inner(g)?,
        };
        // shared f–g factor: c_g and S_fg⁻¹ (m_gj − c_g), once (see the fields)
        let (g_center, gm_s) = if shared_fg && jf > 0 && jg > 0 {
            let inv = &fg.inv[..dd];
            let c = centroid(g.means(), d);
            let mut out = vec![0.0; jg * d];
            let mut dm = vec![0.0; d];
            for j in 0..jg {
                for k in 0..d {
                    dm[k] = g.mean(j)[k] - c[k];
                }
                matvec::<0>(inv, &dm, &mut out[j * d..(j + 1) * d], d);
            }
            (c, out)
        } else {
            (Vec::new(), Vec::new())
        };
        // the same products and the centred means of g, coordinate-major (see `g_t`), and the
        // per-component records of `g_rec`
        let (tri_d, w) = rec_width(d);
        let shared_g = !gm_s.is_empty();
        let mut g_t = vec![0.0; if shared_g { 2 * d * jg } else { 0 }];
        let mut g_rec = vec![0.0; if shared_g { w * jg } else { 0 }];
        if shared_g {
            let (yt, mt) = g_t.split_at_mut(jg * d);
            for j in 0..jg {
                let z = &gm_s[j * d..j * d + d];
                for k in 0..d {
                    yt[k * jg + j] = z[k];
                    mt[k * jg + j] = g.mean(j)[k] - g_center[k];
                }
                let rec = &mut g_rec[j * w..(j + 1) * w];
                let mut p = 0;
                for r in 0..d {
                    for k in r..d {
                        rec[p] = z[r] * z[k];
                        p += 1;
                    }
                }
                rec[tri_d..tri_d + d].copy_from_slice(z);
                rec[tri_d + d] = 1.0;
            }
        }
        let lanes = if (ff.deferred || fg.deferred) && (1..=6).contains(&d) {
            Some(LaneData::new(f, g))
        } else {
            None
        };
        Ok(Self {
            dim: d,
            alpha,
            l2: 1.0,
            lanes,
            fw: f.weights().to_vec(),
            gw: g.weights().to_vec(),
            fc: if ff.deferred || fg.deferred {
                f.covs().to_vec()
            } else {
                Vec::new()
            },
            gc: if fg.deferred {
                g.covs().to_vec()
            } else {
                Vec::new()
            },
            gm: g.means().to_vec(),
            g_center,
            g_t,
            g_rec,
            ff_norm0: if ff.shared && !ff.lognorm.is_empty() {
                exp(ff.lognorm[0])
            } else {
                0.0
            },
            ff,
            fg,
            gg_value,
            gg_log,
        })
    }

    /// State dimension d.
    pub fn dim(&self) -> usize {
        self.dim
    }
    /// Number of components of `f` (J); gradients have J·d entries.
    pub fn n_f(&self) -> usize {
        self.fw.len()
    }
    /// The quadratic weight α.
    pub fn alpha(&self) -> f64 {
        self.alpha
    }

    /// Weight λ of the L2² part: `D = λ L2² + α·quadratic` (λ = 1 is the paper's cost; λ = 0 leaves
    /// the quadratic term alone, an LQ tracking cost). Finite and ≥ 0.
    pub fn with_l2_weight(mut self, l2_weight: f64) -> Result<Self> {
        if !l2_weight.is_finite() || l2_weight < 0.0 {
            return Err(invalid("l2_weight", "must be finite and >= 0"));
        }
        self.l2 = l2_weight;
        Ok(self)
    }

    /// Weight λ of the L2² part.
    pub fn l2_weight(&self) -> f64 {
        self.l2
    }

    fn check_means(&self, f_means: &[f64]) -> Result<usize> {
        let n = self.fw.len() * self.dim;
        if f_means.len() != n {
            return Err(shape_err(
                "f.means",
                alloc::format!("({}, {})", self.fw.len(), self.dim),
                alloc::format!("{} values", f_means.len()),
            ));
        }
        check_finite("f.means", f_means)?;
        Ok(n)
    }

    /// Evaluate at `f_means` (J·d). `grad` (J·d) and `hess` ((J·d)², row-major) are written when
    /// `deriv` asks for them and must then have those lengths; they may be empty otherwise.
    pub fn eval_into(
        &self,
        f_means: &[f64],
        deriv: Derivatives,
        grad: &mut [f64],
        hess: &mut [f64],
    ) -> Result<f64> {
        self.eval_with(&mut CostWork::default(), f_means, deriv, grad, hess)
    }

    /// [`RfsCost::eval_into`] with the caller's buffers: nothing is allocated once `work` has
    /// served an evaluation of this size (one thread; the parallel rows take one scratch each).
    pub fn eval_with(
        &self,
        work: &mut CostWork,
        f_means: &[f64],
        deriv: Derivatives,
        grad: &mut [f64],
        hess: &mut [f64],
    ) -> Result<f64> {
        let n = self.check_means(f_means)?;
        if deriv >= Derivatives::Gradient && grad.len() != n {
            return Err(shape_err(
                "grad",
                alloc::format!("{n} values"),
                alloc::format!("{}", grad.len()),
            ));
        }
        if deriv >= Derivatives::Hessian && hess.len() != n * n {
            return Err(shape_err(
                "hess",
                alloc::format!("{} values", n * n),
                alloc::format!("{}", hess.len()),
            ));
        }
        self.dispatch(work, f_means, deriv, grad, HessOut::Slice(hess))
    }

    fn dispatch(
        &self,
        work: &mut CostWork,
        f_means: &[f64],
        deriv: Derivatives,
        grad: &mut [f64],
        hess: HessOut<'_>,
    ) -> Result<f64> {
        let r = match self.dim {
            1 => self.kernel::<1>(work, f_means, deriv, grad, hess),
            2 => self.kernel::<2>(work, f_means, deriv, grad, hess),
            3 => self.kernel::<3>(work, f_means, deriv, grad, hess),
            4 => self.kernel::<4>(work, f_means, deriv, grad, hess),
            5 => self.kernel::<5>(work, f_means, deriv, grad, hess),
            6 => self.kernel::<6>(work, f_means, deriv, grad, hess),
            _ => self.kernel::<0>(work, f_means, deriv, grad, hess),
        };
        // only a deferred family's sums are factored here (see `RfsCost::unfactored`)
        r.map_err(|j| Error::NotPositiveDefinite {
            arg: "covs (sum of a covariance pair)".into(),
            index: j,
        })
    }

    /// Evaluate at `f_means`, allocating the outputs.
    ///
    /// The Hessian is built without first zeroing its (J·d)² entries: the kernel writes every
    /// entry once, straight into the vector's capacity (at J = 100, d = 6 a zeroing pass was 15 %
    /// of the call, and writing block rows into a small strip and appending it, 24 %).
    pub fn eval(&self, f_means: &[f64], deriv: Derivatives) -> Result<CostValue> {
        let n = self.check_means(f_means)?;
        let mut grad = if deriv >= Derivatives::Gradient {
            vec![0.0; n]
        } else {
            Vec::new()
        };
        let mut hess = Vec::new();
        let mut work = CostWork::default();
        let value = if deriv >= Derivatives::Hessian {
            hess.reserve_exact(n * n);
            self.dispatch(
                &mut work,
                f_means,
                deriv,
                &mut grad,
                HessOut::Append(&mut hess),
            )?
        } else {
            self.dispatch(
                &mut work,
                f_means,
                deriv,
                &mut grad,
                HessOut::Slice(&mut []),
            )?
        };
        Ok(CostValue { value, grad, hess })
    }

    /// Evaluate with the work split by block rows of the Hessian: row i owns `grad[i]`, the
    /// Hessian rows of component i and its diagonal block, so rows are independent (and run in
    /// parallel with the `parallel` feature, deterministically: row values are summed in order).
    /// Each f–f pair is evaluated by both of its rows, which costs a few more flops but writes the
    /// Hessian strictly row by row — cheaper than scattering the transposed block.
    fn kernel<const D: usize>(
        &self,
        work: &mut CostWork,
        fm: &[f64],
        deriv: Derivatives,
        grad: &mut [f64],
        hess: HessOut<'_>,
    ) -> core::result::Result<f64, usize> {
        let d = dsz::<D>(self.dim);
        let jf = self.fw.len();
        let n = jf * d;
        let want_g = deriv >= Derivatives::Gradient;
        let want_h = deriv >= Derivatives::Hessian;
        let grad = &mut grad[..if want_g { n } else { 0 }];
        let CostWork {
            rows,
            ys: ys_buf,
            sc,
            rf,
            fm_t,
        } = work;
        if let Some(ld) = self.lanes.as_ref() {
            ld.means_into(fm, d, fm_t);
        }
        let fm_t: &[f64] = fm_t;
        rows.resize(jf, 0.0);
        let rows = &mut rows[..jf];
        let wide = cpu_has_avx2();
        // shared factors: y = S_ff⁻¹ (m_i − c_f) and S_fg⁻¹ (m_i − c_g) once per evaluation, so
        // that a pair's s = S⁻¹(m_i − m_j) is a difference instead of a matrix–vector product. The
        // centroids c_f (of f's means) and c_g (of g's) keep that difference accurate relative to
        // the spread of the means rather than to their distance from the origin.
        // Then y_ff and m − c_f transposed (coordinate k of component j at k·J + j): the row
        // loops run over j contiguously and vectorize across pairs.
        let ys: &[f64] = if self.is_shared() {
            ys_buf.resize(4 * n, 0.0);
            let ys = &mut ys_buf[..4 * n];
            let (yff, rest) = ys.split_at_mut(n);
            let (yfg, rest) = rest.split_at_mut(n);
            let (yt, mt) = rest.split_at_mut(n);
            if jf > 0 {
                let mut dm = [0.0_f64; 16];
                let mut dm_v = Vec::new();
                let dm = scratch(&mut dm, &mut dm_v, d);
                let cf = centroid(fm, d);
                let inv_ff = self.ff.get(0, d * d).0;
                for i in 0..jf {
                    for k in 0..d {
                        dm[k] = fm[i * d + k] - cf[k];
                        mt[k * jf + i] = dm[k];
                    }
                    matvec::<D>(inv_ff, dm, &mut yff[i * d..i * d + d], d);
                    for k in 0..d {
                        yt[k * jf + i] = yff[i * d + k];
                    }
                }
                if !self.gw.is_empty() {
                    let inv_fg = self.fg.get(0, d * d).0;
                    for i in 0..jf {
                        for k in 0..d {
                            dm[k] = fm[i * d + k] - self.g_center[k];
                        }
                        matvec::<D>(inv_fg, dm, &mut yfg[i * d..i * d + d], d);
                    }
                }
            }
            ys
        } else {
            &[]
        };
        let mut hess = hess;
        #[cfg(feature = "parallel")]
        {
            let work = jf * (jf + self.gw.len()) * if want_h { 4 } else { 1 };
            // every path goes parallel above the threshold, an appended Hessian too: the rows
            // write their strips straight into the vector's capacity, so nothing needs zeroing
            // first (with a zero-filled matrix the equal-covariance N = 100 call had been slower
            // on two threads, 0.53 against 0.42 ms; now 0.61–0.63 against 0.68–1.05 ms, and
            // 5.2–6.1 against 8.9–10.4 ms at N = 300). The general path is compute-bound and
            // gains more (N = 300: 17 ms against 29).
            if work >= PARALLEL_MIN_PAIRS && rayon::current_num_threads() > 1 {
                use rayon::prelude::*;
                let hbuf = hess_storage(&mut hess, if want_h { n * n } else { 0 });
                if self.is_shared() {
                    let init = || Scratch::new(jf.max(self.gw.len()), d);
                    if want_h {
                        rows.par_iter_mut()
                            .zip(grad.par_chunks_mut(d))
                            .zip(hbuf.par_chunks_mut(d * n))
                            .enumerate()
                            .for_each_init(init, |sc, (i, ((v, g), h))| {
                                *v = self.row_shared::<D>(i, fm, ys, Some(g), Some(h), sc, wide)
                            });
                    } else if want_g {
                        rows.par_iter_mut()
                            .zip(grad.par_chunks_mut(d))
                            .enumerate()
                            .for_each_init(init, |sc, (i, (v, g))| {
                                *v = self.row_shared::<D>(i, fm, ys, Some(g), None, sc, wide)
                            });
                    } else {
                        rows.par_iter_mut()
                            .enumerate()
                            .for_each_init(init, |sc, (i, v)| {
                                *v = self.row_shared::<D>(i, fm, ys, None, None, sc, wide)
                            });
                    }
                } else if want_h {
                    rows.par_iter_mut()
                        .zip(grad.par_chunks_mut(d))
                        .zip(hbuf.par_chunks_mut(d * n))
                        .enumerate()
                        .try_for_each_init(RowFactors::default, |rf, (i, ((v, g), h))| {
                            *v = self.row::<D>(i, fm, fm_t, Some(g), Some(h), rf)?;
                            Ok::<(), usize>(())
                        })?;
                } else if want_g {
                    rows.par_iter_mut()
                        .zip(grad.par_chunks_mut(d))
                        .enumerate()
                        .try_for_each_init(RowFactors::default, |rf, (i, (v, g))| {
                            *v = self.row::<D>(i, fm, fm_t, Some(g), None, rf)?;
                            Ok::<(), usize>(())
                        })?;
                } else {
                    rows.par_iter_mut().enumerate().try_for_each_init(
                        RowFactors::default,
                        |rf, (i, v)| {
                            *v = self.row::<D>(i, fm, fm_t, None, None, rf)?;
                            Ok::<(), usize>(())
                        },
                    )?;
                }
                hess_written(&mut hess, if want_h { n * n } else { 0 });
                return Ok(self.l2 * self.gg_value + rows.iter().sum::<f64>());
            }
        }
        let mut scratch = if self.is_shared() {
            sc.fit(jf.max(self.gw.len()), d);
            Some(sc)
        } else {
            None
        };
        let hbuf = hess_storage(&mut hess, if want_h { n * n } else { 0 });
        for i in 0..jf {
            let g = if want_g {
                Some(&mut grad[i * d..(i + 1) * d])
            } else {
                None
            };
            let h = if want_h {
                Some(&mut hbuf[i * d * n..(i + 1) * d * n])
            } else {
                None
            };
            rows[i] = match scratch.as_mut() {
                Some(sc) => self.row_shared::<D>(i, fm, ys, g, h, sc, wide),
                // (on an error the appended vector keeps length 0: `hess_written` is not reached)
                None => self.row::<D>(i, fm, fm_t, g, h, rf)?,
            };
        }
        hess_written(&mut hess, if want_h { n * n } else { 0 });
        Ok(self.l2 * self.gg_value + rows.iter().sum::<f64>())
    }

    /// Both pair families share one factor (all covariances of `f` equal, all of `g` equal: the
    /// paper's case).
    #[inline]
    fn is_shared(&self) -> bool {
        self.ff.shared && self.fg.shared
    }

    /// Row i when both families share their factor: the same sums as [`RfsCost::row`], in two
    /// passes per family — first every pair's `s = S⁻¹(m_i − m_j)` and exponent, then one
    /// vectorized exponential over the row, then the accumulation. The off-diagonal Hessian block
    /// `c (S⁻¹ − s sᵀ)` is written straight from the shared `S⁻¹`.
    ///
    /// `wide`: run the 256-bit (AVX2 and FMA) build of the same code; the caller has checked the
    /// CPU ([`cpu_has_avx2`]). The arithmetic is the same operation by operation except that the
    /// AVX2 build fuses the multiply-adds written as [`madd`], so the builds agree to rounding.
    #[inline]
    fn row_shared<const D: usize>(
        &self,
        i: usize,
        fm: &[f64],
        ys: &[f64],
        grad_i: Option<&mut [f64]>,
        hrow: Option<&mut [MaybeUninit<f64>]>,
        sc: &mut Scratch,
        wide: bool,
    ) -> f64 {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if wide {
            // SAFETY: `wide` is only true when `cpu_has_avx2()` reported AVX2 and FMA on this
            // CPU, the one requirement of a `#[target_feature(enable = "avx2,fma")]` function.
            #[allow(unsafe_code)]
            return unsafe { self.row_shared_avx2::<D>(i, fm, ys, grad_i, hrow, sc) };
        }
        let _ = wide;
        self.row_shared_body::<D, false>(i, fm, ys, grad_i, hrow, sc)
    }

    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[target_feature(enable = "avx2,fma")]
    fn row_shared_avx2<const D: usize>(
        &self,
        i: usize,
        fm: &[f64],
        ys: &[f64],
        grad_i: Option<&mut [f64]>,
        hrow: Option<&mut [MaybeUninit<f64>]>,
        sc: &mut Scratch,
    ) -> f64 {
        self.row_shared_body::<D, true>(i, fm, ys, grad_i, hrow, sc)
    }

    #[inline(always)]
    fn row_shared_body<const D: usize, const F: bool>(
        &self,
        i: usize,
        fm: &[f64],
        ys: &[f64],
        grad_i: Option<&mut [f64]>,
        hrow: Option<&mut [MaybeUninit<f64>]>,
        sc: &mut Scratch,
    ) -> f64 {
        let d = dsz::<D>(self.dim);
        let dd = d * d;
        let jf = self.fw.len();
        let jg = self.gw.len();
        let n = jf * d;
        let want_g = grad_i.is_some();
        let want_h = hrow.is_some();
        let mut hrow = hrow;
        let wi = self.fw[i];
        let lam = self.l2;
        // ys (see `kernel`): S_ff⁻¹(m − c_f) and S_fg⁻¹(m − c_g) by component, then the first
        // transposed (coordinate-major), then m − c_f transposed
        let (y_ff, rest) = ys.split_at(n);
        let (y_fg, rest) = rest.split_at(n);
        let (yt_ff, mt_ff) = rest.split_at(n);
        let mut gacc = [0.0_f64; 16];
        let mut gacc_v = Vec::new();
        let gacc = scratch(&mut gacc, &mut gacc_v, d);
        // Σ c s sᵀ of both families (full rows) and Σ c of each, for the diagonal block
        let rank1 = &mut sc.rank1[..dd];
        rank1.fill(0.0);
        let (inv_ff, ln_ff) = self.ff.get(0, dd);
        let mut value = lam * wi * wi * self.ff_norm0;
        let mut c_ff = 0.0;

        // ---- f–f pairs (i, j), j ≠ i (absent when λ = 0) ----
        if lam == 0.0 {
            if let Some(h) = hrow.as_deref_mut() {
                h[..d * n].fill(MaybeUninit::new(0.0));
            }
        } else {
            // value only: each pair once (j > i); with derivatives row i needs every j ≠ i
            let j0 = if want_g || want_h { 0 } else { i + 1 };
            let yi = &y_ff[i * d..i * d + d];
            let eb = &mut sc.e[j0..jf];
            // exponents over the row, coordinate by coordinate: contiguous in j, so vectorized
            // across pairs: q_j = Σ_k (y_ik − y_jk)(m_ik − m_jk) with m centred on c_f
            eb.fill(0.0);
            for k in 0..d {
                let (yk, mk) = (yi[k], mt_ff[k * jf + i]);
                let yt = &yt_ff[k * jf + j0..k * jf + jf];
                let mt = &mt_ff[k * jf + j0..k * jf + jf];
                for ((e, &y), &m) in eb.iter_mut().zip(yt).zip(mt) {
                    *e = madd::<F>(yk - y, mk - m, *e);
                }
            }
            for e in eb.iter_mut() {
                *e = ln_ff - 0.5 * *e;
            }
            if j0 <= i {
                eb[i - j0] = f64::NEG_INFINITY;
            }
            exp_in_place::<F>(eb);
            let cw = lam * 2.0 * wi;
            for (e, &w) in eb.iter_mut().zip(&self.fw[j0..jf]) {
                *e *= cw * w;
            }
            value += lane_sum(&eb[(i + 1).max(j0) - j0..]);
            let eb = &sc.e[..jf];
            if want_g {
                // Σ_j c_j s_j, s_j = y_i − y_j, by coordinate (c_i = 0)
                for k in 0..d {
                    gacc[k] -= lane_dot_diff(eb, yi[k], &yt_ff[k * jf..k * jf + jf]);
                }
            }
            if let Some(h) = hrow.as_deref_mut() {
                // Hessian row by row: row r of every block (i, j) is c (S⁻¹_r − s_r s), so row r of
                // the strip is one contiguous stream over j, and Σ_j c s_r s (row r of the
                // rank-one sum) accumulates in registers. Pair j = i has c = 0 and s = 0: its
                // block comes out 0 and is overwritten with the diagonal block below.
                c_ff = lane_sum(eb);
                for r in 0..d {
                    let inv_r = &inv_ff[r * d..r * d + d];
                    let mut acc = [0.0_f64; 16];
                    let mut acc_v = Vec::new();
                    let acc = scratch(&mut acc, &mut acc_v, d);
                    let hr = &mut h[r * n..r * n + n];
                    for ((out, yj), &c) in hr
                        .chunks_exact_mut(d)
                        .zip(y_ff.chunks_exact(d))
                        .zip(eb.iter())
                    {
                        let (out, yj) = (&mut out[..d], &yj[..d]);
                        let cs = c * (yi[r] - yj[r]);
                        for k in 0..d {
                            let t = cs * (yi[k] - yj[k]);
                            out[k] = MaybeUninit::new(madd::<F>(c, inv_r[k], -t));
                            acc[k] += t;
                        }
                    }
                    rank1[r * d..r * d + d].copy_from_slice(acc);
                }
            }
        }

        // ---- f–g cross term and the quadratic (log) term: block diagonal ----
        let alpha = self.alpha;
        // (an empty g has no f–g factor)
        let (inv_fg, ln_fg) = if jg > 0 {
            self.fg.get(0, dd)
        } else {
            (inv_ff, 0.0)
        };
        let mut a2_fg = 0.0;
        if jg > 0 {
            let yi = &y_fg[i * d..i * d + d];
            let (yt_g, mt_g) = self.g_t.split_at(jg * d);
            let eb = &mut sc.e[..jg];
            eb.fill(0.0);
            for k in 0..d {
                let (yk, mk) = (yi[k], fm[i * d + k] - self.g_center[k]);
                let yt = &yt_g[k * jg..k * jg + jg];
                let mt = &mt_g[k * jg..k * jg + jg];
                for ((e, &y), &m) in eb.iter_mut().zip(yt).zip(mt) {
                    *e = madd::<F>(yk - y, mk - m, *e);
                }
            }
            // the quadratic (log) term needs no exponential: Σ_j w_j ln N_j before the exp
            let aw = alpha * wi;
            for e in eb.iter_mut() {
                *e = ln_fg - 0.5 * *e;
            }
            value -= aw * lane_dot(eb, &self.gw);
            exp_in_place::<F>(eb);
            // eb_j ← nv_j = λ w_i w_j N_j, then a2_j = 2 nv_j + α w_i w_j (the weight of s_j in
            // the gradient) into the second half of the scratch
            let lw = lam * wi;
            for (e, &w) in eb.iter_mut().zip(&self.gw) {
                *e *= lw * w;
            }
            value -= 2.0 * lane_sum(eb);
            let (eb, a2b) = sc.e.split_at_mut(jg);
            let a2b = &mut a2b[..jg];
            for ((a2, &nv), &w) in a2b.iter_mut().zip(eb.iter()).zip(&self.gw) {
                *a2 = 2.0 * nv + aw * w;
            }
            if want_g {
                for k in 0..d {
                    gacc[k] += lane_dot_diff(a2b, yi[k], &yt_g[k * jg..k * jg + jg]);
                }
            }
            if want_h {
                a2_fg = lane_sum(a2b);
                // Σ_j a1_j s_j s_jᵀ with a1 = −2 nv and s_j = y_i − z_j (z_j = S_fg⁻¹(m_gj − c_g)),
                // expanded as A y_i y_iᵀ − y_i bᵀ − b y_iᵀ + M with A = Σ a1, b = Σ a1 z_j and
                // M = Σ a1 z_j z_jᵀ: d + d(d+1)/2 + 1 dot products over j on the coordinate-major
                // products of the constructor, instead of a d×d update per pair. The centring on
                // c_g bounds the cancellation to ε·|z|² relative to the a1 sums (the test
                // `shared_path_is_accurate_far_from_the_origin` holds it to 1e-12).
                // One pass over j accumulates all of them at once from the constructor's
                // per-component records [z_r z_k (r ≤ k) | z | 1] (`g_rec`): a w-wide
                // multiply-add per pair, in registers, with no horizontal sums.
                let (tri_d, w) = rec_width(d);
                let mut acc_a = [0.0_f64; 160];
                let mut acc_v = Vec::new();
                let acc = scratch(&mut acc_a, &mut acc_v, w);
                for (rec, &nv) in self.g_rec.chunks_exact(w).zip(eb.iter()) {
                    let rec = &rec[..w];
                    for q in 0..w {
                        acc[q] += nv * rec[q];
                    }
                }
                // A = −2 Σ nv, b = −2 Σ nv z, M = −2 Σ nv z zᵀ
                let a = -2.0 * acc[tri_d + d];
                let b = &acc[tri_d..tri_d + d];
                let mut p = 0;
                for r in 0..d {
                    for k in r..d {
                        let m = -2.0 * acc[p];
                        p += 1;
                        rank1[r * d + k] +=
                            (a * yi[r] * yi[k] + 2.0 * (yi[r] * b[k] + b[r] * yi[k])) + m;
                    }
                }
            }
        }
        if let Some(g) = grad_i {
            g.copy_from_slice(gacc);
        }
        if let Some(h) = hrow {
            // diagonal block: the mirrored rank-one sums − (Σ c_ff) S_ff⁻¹ + (Σ a2) S_fg⁻¹
            for r in 0..d {
                let out = &mut h[r * n + i * d..r * n + i * d + d];
                for cc in 0..d {
                    let v = if cc >= r {
                        rank1[r * d + cc]
                    } else {
                        rank1[cc * d + r]
                    };
                    out[cc] = MaybeUninit::new(
                        v - c_ff * inv_ff[r * d + cc] + a2_fg * inv_fg[r * d + cc],
                    );
                }
            }
        }
        value
    }

    /// Row i of the evaluation: returns its share of the value (the f–f diagonal term, the f–f
    /// pairs (i, j > i) and the f–g pairs of component i), and writes `grad_i` (d) and the d Hessian
    /// rows of component i (`hrow`, d × J·d) when given.
    ///
    /// A deferred family's sums for this row are factored first into `rf` (`Err(j)`: the sum with
    /// column j is not positive definite).
    #[inline]
    fn row<const D: usize>(
        &self,
        i: usize,
        fm: &[f64],
        fm_t: &[f64],
        grad_i: Option<&mut [f64]>,
        hrow: Option<&mut [MaybeUninit<f64>]>,
        rf: &mut RowFactors,
    ) -> core::result::Result<f64, usize> {
        if D != 0 {
            if let Some(ld) = self.lanes.as_ref() {
                return self.row_lanes::<D>(ld, i, fm, fm_t, grad_i, hrow);
            }
        }
        let d = dsz::<D>(self.dim);
        let dd = d * d;
        let jf = self.fw.len();
        let jg = self.gw.len();
        let n = jf * d;
        let mut buf = [0.0_f64; 32];
        let mut buf_v = vec![0.0; if d > 16 { 2 * d } else { 0 }];
        let (diff, s): (&mut [f64], &mut [f64]) = if d > 16 {
            buf_v.split_at_mut(d)
        } else {
            let (a, b) = buf.split_at_mut(16);
            (&mut a[..d], &mut b[..d])
        };
        let mut gacc = [0.0_f64; 16];
        let mut gacc_v = Vec::new();
        let gacc = scratch(&mut gacc, &mut gacc_v, d);
        let want_g = grad_i.is_some();
        // per-row accumulators on the stack for d ≤ 8 (no allocation in the hot loop)
        let mut diag_a = [0.0_f64; 64];
        let mut rank1_a = [0.0_f64; 64];
        let big = dd > 64;
        let mut diag_v = vec![0.0; if big && hrow.is_some() { dd } else { 0 }];
        let mut rank1_v = vec![0.0; if big && hrow.is_some() { dd } else { 0 }];
        let diag: &mut [f64] = if big {
            &mut diag_v[..]
        } else {
            &mut diag_a[..dd]
        };
        let rank1: &mut [f64] = if big {
            &mut rank1_v[..]
        } else {
            &mut rank1_a[..dd]
        };
        let mut hrow = hrow;
        // Σ of the S⁻¹ coefficients, applied once per row when the factor is shared
        let mut c_ff = 0.0;
        let mut a2_fg = 0.0;

        let wi = self.fw[i];
        let mi = &fm[i * d..i * d + d];
        let lam = self.l2;
        // value only: each pair once (j > i); with derivatives row i needs every j ≠ i
        let ff_start = if want_g || hrow.is_some() { 0 } else { i + 1 };
        let ff_end = if lam == 0.0 { 0 } else { jf };
        if self.ff.deferred || self.fg.deferred {
            let wide = cpu_has_avx2();
            let pi = &self.fc[i * dd..(i + 1) * dd];
            if self.ff.deferred {
                // from column i at the latest: the row's own term needs P_i + P_i
                let j0 = ff_start.min(i);
                let cnt = jf - j0;
                rf.ff_inv.resize(cnt * dd, 0.0);
                rf.ff_ln.resize(cnt, 0.0);
                rf.ff_start = j0;
                factor_pairs(
                    pi,
                    &self.fc,
                    j0..jf,
                    d,
                    &mut rf.ff_inv[..cnt * dd],
                    &mut rf.ff_ln[..cnt],
                    wide,
                )?;
            }
            if self.fg.deferred && jg > 0 {
                rf.fg_inv.resize(jg * dd, 0.0);
                rf.fg_ln.resize(jg, 0.0);
                factor_pairs(
                    pi,
                    &self.gc,
                    0..jg,
                    d,
                    &mut rf.fg_inv[..jg * dd],
                    &mut rf.fg_ln[..jg],
                    wide,
                )?;
            }
        }
        let rf: &RowFactors = rf;
        // the factored sum P_i + P_j (stored, or this row's) and that of P_i + Q_j
        let ff_get = |j: usize| -> (&[f64], f64) {
            if self.ff.deferred {
                let k = j - rf.ff_start;
                (&rf.ff_inv[k * dd..(k + 1) * dd], rf.ff_ln[k])
            } else {
                self.ff
                    .get(if i <= j { tri(i, j, jf) } else { tri(j, i, jf) }, dd)
            }
        };
        let fg_get = |j: usize| -> (&[f64], f64) {
            if self.fg.deferred {
                (&rf.fg_inv[j * dd..(j + 1) * dd], rf.fg_ln[j])
            } else {
                self.fg.get(i * jg + j, dd)
            }
        };
        let (_, ln_ii) = ff_get(i);
        let mut value = lam * wi * wi * exp(ln_ii);
        // ---- f–f pairs (i, j), j ≠ i (absent when λ = 0) ----
        if lam == 0.0 {
            if let Some(h) = hrow.as_deref_mut() {
                h[..d * n].fill(MaybeUninit::new(0.0));
            }
        }
        for j in ff_start..ff_end {
            if j == i {
                continue;
            }
            let mj = &fm[j * d..j * d + d];
            let (inv, lnn) = ff_get(j);
            for k in 0..d {
                diff[k] = mi[k] - mj[k];
            }
            matvec::<D>(inv, diff, s, d);
            let q = dot::<D>(s, diff, d);
            let c = lam * 2.0 * wi * self.fw[j] * exp(lnn - 0.5 * q);
            if j > i {
                value += c;
            }
            if want_g {
                for k in 0..d {
                    gacc[k] -= c * s[k];
                }
            }
            if let Some(h) = hrow.as_deref_mut() {
                // M = c (s sᵀ − S⁻¹) adds to the diagonal block, −M is block (i, j). With a shared
                // S⁻¹ the diagonal gets Σ c s sᵀ here and −(Σ c) S⁻¹ once at the end.
                if self.ff.shared {
                    c_ff += c;
                    for r in 0..d {
                        let cs = c * s[r];
                        let out = &mut h[r * n + j * d..r * n + j * d + d];
                        for cc in 0..d {
                            out[cc] = MaybeUninit::new(c * inv[r * d + cc] - cs * s[cc]);
                        }
                        // upper triangle of the rank-one update; mirrored once at the end
                        for cc in r..d {
                            rank1[r * d + cc] += cs * s[cc];
                        }
                    }
                } else {
                    for r in 0..d {
                        let cs = c * s[r];
                        let out = &mut h[r * n + j * d..r * n + j * d + d];
                        for cc in 0..d {
                            let m = cs * s[cc] - c * inv[r * d + cc];
                            diag[r * d + cc] += m;
                            out[cc] = MaybeUninit::new(-m);
                        }
                    }
                }
            }
        }
        // ---- f–g cross term and the quadratic (log) term: block diagonal ----
        let alpha = self.alpha;
        for j in 0..jg {
            let gj = &self.gm[j * d..j * d + d];
            let (inv, lnn) = fg_get(j);
            for k in 0..d {
                diff[k] = mi[k] - gj[k];
            }
            matvec::<D>(inv, diff, s, d);
            let q = dot::<D>(s, diff, d);
            let ww = wi * self.gw[j];
            let lnv = lnn - 0.5 * q;
            let nv = lam * ww * exp(lnv);
            value += -2.0 * nv - alpha * ww * lnv;
            let a2 = 2.0 * nv + alpha * ww;
            if want_g {
                for k in 0..d {
                    gacc[k] += a2 * s[k];
                }
            }
            if hrow.is_some() {
                let a1 = -2.0 * nv;
                if self.fg.shared {
                    a2_fg += a2;
                    for r in 0..d {
                        let a1s = a1 * s[r];
                        for cc in r..d {
                            rank1[r * d + cc] += a1s * s[cc];
                        }
                    }
                } else {
                    for r in 0..d {
                        let a1s = a1 * s[r];
                        for cc in 0..d {
                            diag[r * d + cc] += a1s * s[cc] + a2 * inv[r * d + cc];
                        }
                    }
                }
            }
        }
        if let Some(g) = grad_i {
            g.copy_from_slice(gacc);
        }
        if hrow.is_some() {
            // the shared paths accumulated the upper triangle of their rank-one terms
            for r in 0..d {
                for cc in r..d {
                    let v = rank1[r * d + cc];
                    diag[r * d + cc] += v;
                    if cc != r {
                        diag[cc * d + r] += v;
                    }
                }
            }
            if self.ff.shared && c_ff != 0.0 {
                let (inv, _) = self.ff.get(0, dd);
                for t in 0..dd {
                    diag[t] -= c_ff * inv[t];
                }
            }
            if self.fg.shared && a2_fg != 0.0 {
                let (inv, _) = self.fg.get(0, dd);
                for t in 0..dd {
                    diag[t] += a2_fg * inv[t];
                }
            }
        }
        if let Some(h) = hrow {
            for r in 0..d {
                let out = &mut h[r * n + i * d..r * n + i * d + d];
                for (o, &v) in out.iter_mut().zip(&diag[r * d..r * d + d]) {
                    *o = MaybeUninit::new(v);
                }
            }
        }
        Ok(value)
    }

    /// [`RfsCost::row`] for an unfactored cost with d = D ≤ 6: each family's covariance sums are
    /// factored eight columns at a time and every per-pair quantity — the sum, its inverse and
    /// normalizer, `s = S⁻¹(m_i − m_j)`, the exponential, the Hessian block and the row's
    /// accumulations — stays lane-interleaved ([`LaneData`]), so that one vector operation serves
    /// eight pairs from the sum to the Hessian write. The scalar row moved every factor out of the
    /// lanes and then did its per-pair products one pair at a time.
    ///
    /// Without the Hessian no inverse is formed: the sums are only factored ([`cholesky_lanes`])
    /// and `sᵀ(m_i − m_j)`, `s` come from triangular solves ([`pair_lanes_chol`]), about half the
    /// flops per pair.
    ///
    /// The row's sums are kept in eight lanes and folded in a fixed order, so the result does not
    /// depend on the thread count. Padding columns (past J, see [`LaneData`]) have weight zero.
    ///
    /// This is the portable build. On a CPU with AVX2 and FMA the row runs the register kernel
    /// instead ([`crate::quad`]: four pairs per `__m256d`, `LDLᵀ`), about twice as fast; the two
    /// agree to rounding.
    #[inline]
    fn row_lanes<const D: usize>(
        &self,
        ld: &LaneData,
        i: usize,
        fm: &[f64],
        fm_t: &[f64],
        grad_i: Option<&mut [f64]>,
        hrow: Option<&mut [MaybeUninit<f64>]>,
    ) -> core::result::Result<f64, usize> {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if cpu_has_avx2() {
            // SAFETY: `cpu_has_avx2()` reported AVX2 and FMA on this CPU, the one requirement
            // of a `#[target_feature(enable = "avx2,fma")]` function.
            #[allow(unsafe_code)]
            return unsafe { self.row_lanes_avx2::<D>(ld, i, fm, fm_t, grad_i, hrow) };
        }
        self.row_lanes_body::<D, false>(ld, i, fm, fm_t, grad_i, hrow)
    }

    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[target_feature(enable = "avx2,fma")]
    fn row_lanes_avx2<const D: usize>(
        &self,
        ld: &LaneData,
        i: usize,
        fm: &[f64],
        fm_t: &[f64],
        grad_i: Option<&mut [f64]>,
        hrow: Option<&mut [MaybeUninit<f64>]>,
    ) -> core::result::Result<f64, usize> {
        let mut mi = [0.0_f64; 6];
        mi[..D].copy_from_slice(&fm[i * D..i * D + D]);
        let mut pi = [0.0_f64; 36];
        for t in 0..D * D {
            pi[t] = ld.fc_t[t * ld.jfp + i];
        }
        let args = crate::quad::RowArgs {
            i,
            wi: self.fw[i],
            lam: self.l2,
            alpha: self.alpha,
            mi,
            pi,
            jf: self.fw.len(),
            fq: &ld.fq,
            fmq: &fm_t[D * ld.jfp..],
            jg: self.gw.len(),
            gq: &ld.gq,
        };
        match (grad_i, hrow) {
            (Some(g), Some(h)) => crate::quad::row_hessian::<D>(&args, g, h),
            (Some(g), None) => crate::quad::row_value::<D, true>(&args, g),
            (None, None) => crate::quad::row_value::<D, false>(&args, &mut []),
            // (the kernel asks for a Hessian only with the gradient; this one is discarded)
            (None, Some(h)) => {
                let mut g = [0.0_f64; 6];
                crate::quad::row_hessian::<D>(&args, &mut g[..D], h)
            }
        }
    }

    #[inline(always)]
    fn row_lanes_body<const D: usize, const F: bool>(
        &self,
        ld: &LaneData,
        i: usize,
        fm: &[f64],
        fm_t: &[f64],
        grad_i: Option<&mut [f64]>,
        hrow: Option<&mut [MaybeUninit<f64>]>,
    ) -> core::result::Result<f64, usize> {
        let dd = D * D;
        let jf = self.fw.len();
        let jg = self.gw.len();
        let n = jf * D;
        let (jfp, jgp) = (ld.jfp, ld.jgp);
        let want_g = grad_i.is_some();
        let mut hrow = hrow;
        let want_h = hrow.is_some();
        let wi = self.fw[i];
        let lam = self.l2;
        let alpha = self.alpha;
        let mut mi = [0.0_f64; 6];
        mi[..D].copy_from_slice(&fm[i * D..i * D + D]);
        let mut pi = [0.0_f64; 36];
        for t in 0..dd {
            pi[t] = ld.fc_t[t * jfp + i];
        }
        let mut val = [0.0_f64; PL];
        let mut gacc = [[0.0_f64; PL]; 6];
        // the diagonal block's upper triangle ([`ut`])
        let mut diag = [[0.0_f64; PL]; 21];
        let mut inv = [[0.0_f64; PL]; 36];
        let mut rdiag = [[0.0_f64; PL]; 6];
        let mut lnn = [0.0_f64; PL];
        let mut s = [[0.0_f64; PL]; 6];
        let mut lnv = [0.0_f64; PL];
        let mut e = [0.0_f64; PL];
        // ---- f–f pairs (absent when λ = 0) ----
        if lam == 0.0 {
            if let Some(h) = hrow.as_deref_mut() {
                h[..D * n].fill(MaybeUninit::new(0.0));
            }
        } else if jf > 0 {
            if self.ff.shared {
                let (sinv, sl) = self.ff.get(0, dd);
                for t in 0..dd {
                    inv[t] = [sinv[t]; PL];
                }
                lnn = [sl; PL];
            }
            // value only: each pair once (j > i) and the row's own term; with derivatives row i
            // needs every j
            let mut j0 = if want_g || want_h { 0 } else { i / PL * PL };
            while j0 < jf {
                if self.ff.shared {
                    pair_lanes::<D, F>(&mi, fm_t, jfp, j0, &inv, &lnn, &mut s, &mut lnv, &mut e);
                } else if want_h {
                    factor_lanes::<D, F>(&pi, &ld.fc_t, jfp, j0, jf, &mut inv, &mut lnn)?;
                    pair_lanes::<D, F>(&mi, fm_t, jfp, j0, &inv, &lnn, &mut s, &mut lnv, &mut e);
                } else {
                    // (`inv` holds the Cholesky factors here)
                    cholesky_lanes::<D, F>(
                        &pi, &ld.fc_t, jfp, j0, jf, &mut inv, &mut rdiag, &mut lnn,
                    )?;
                    pair_lanes_chol::<D, F>(
                        &mi, fm_t, jfp, j0, &inv, &rdiag, &lnn, want_g, &mut s, &mut lnv, &mut e,
                    );
                }
                let mut c = [0.0_f64; PL];
                for l in 0..PL {
                    let j = j0 + l;
                    let base = lam * 2.0 * wi * ld.fwp[j] * e[l];
                    // j = i: the row's own term λ w_i² N(0; 0, 2P_i), no derivative
                    val[l] += if j > i {
                        base
                    } else if j == i {
                        lam * wi * wi * e[l]
                    } else {
                        0.0
                    };
                    c[l] = if j == i { 0.0 } else { base };
                }
                if want_g {
                    for k in 0..D {
                        for l in 0..PL {
                            gacc[k][l] -= c[l] * s[k][l];
                        }
                    }
                }
                if let Some(h) = hrow.as_deref_mut() {
                    // M = c (s sᵀ − S⁻¹) adds to the diagonal block, −M is block (i, j) (both
                    // triangles of −M kept, so that the rows below are plain copies)
                    let mut m = [[0.0_f64; PL]; 36];
                    for r in 0..D {
                        let mut cs = [0.0_f64; PL];
                        for l in 0..PL {
                            cs[l] = c[l] * s[r][l];
                        }
                        for cc in 0..D {
                            if cc >= r {
                                let u = ut(r, cc, D);
                                for l in 0..PL {
                                    let v =
                                        madd::<F>(cs[l], s[cc][l], -(c[l] * inv[r * D + cc][l]));
                                    m[r * D + cc][l] = -v;
                                    diag[u][l] += v;
                                }
                                m[cc * D + r] = m[r * D + cc];
                            }
                        }
                    }
                    // block (i, j) of column j's lane; the block (i, i) written here is zero and
                    // is overwritten by the diagonal block at the end. A full group's blocks are
                    // D·8 contiguous values per Hessian row.
                    if j0 + PL <= jf {
                        store_block_row::<D, 0>(&m, h, n, j0 * D);
                        store_block_row::<D, 1>(&m, h, n, j0 * D);
                        store_block_row::<D, 2>(&m, h, n, j0 * D);
                        store_block_row::<D, 3>(&m, h, n, j0 * D);
                        store_block_row::<D, 4>(&m, h, n, j0 * D);
                        store_block_row::<D, 5>(&m, h, n, j0 * D);
                    } else {
                        for l in 0..jf - j0 {
                            let j = j0 + l;
                            for r in 0..D {
                                let out = &mut h[r * n + j * D..r * n + j * D + D];
                                for cc in 0..D {
                                    out[cc] = MaybeUninit::new(m[r * D + cc][l]);
                                }
                            }
                        }
                    }
                }
                j0 += PL;
            }
        }
        // ---- f–g cross term and the quadratic (log) term: block diagonal ----
        let mut j0 = 0;
        while j0 < jg {
            if want_h {
                factor_lanes::<D, F>(&pi, &ld.gc_t, jgp, j0, jg, &mut inv, &mut lnn)?;
                pair_lanes::<D, F>(&mi, &ld.gm_t, jgp, j0, &inv, &lnn, &mut s, &mut lnv, &mut e);
            } else {
                cholesky_lanes::<D, F>(&pi, &ld.gc_t, jgp, j0, jg, &mut inv, &mut rdiag, &mut lnn)?;
                pair_lanes_chol::<D, F>(
                    &mi, &ld.gm_t, jgp, j0, &inv, &rdiag, &lnn, want_g, &mut s, &mut lnv, &mut e,
                );
            }
            let mut a1 = [0.0_f64; PL];
            let mut a2 = [0.0_f64; PL];
            for l in 0..PL {
                let ww = wi * ld.gwp[j0 + l];
                let nv = lam * ww * e[l];
                val[l] += -2.0 * nv - alpha * ww * lnv[l];
                a2[l] = 2.0 * nv + alpha * ww;
                a1[l] = -2.0 * nv;
            }
            if want_g {
                for k in 0..D {
                    for l in 0..PL {
                        gacc[k][l] += a2[l] * s[k][l];
                    }
                }
            }
            if want_h {
                for r in 0..D {
                    let mut a1s = [0.0_f64; PL];
                    for l in 0..PL {
                        a1s[l] = a1[l] * s[r][l];
                    }
                    for cc in 0..D {
                        if cc >= r {
                            let u = ut(r, cc, D);
                            for l in 0..PL {
                                diag[u][l] +=
                                    madd::<F>(a1s[l], s[cc][l], a2[l] * inv[r * D + cc][l]);
                            }
                        }
                    }
                }
            }
            j0 += PL;
        }
        if let Some(g) = grad_i {
            for k in 0..D {
                g[k] = fold_lanes(gacc[k], 0.0);
            }
        }
        if let Some(h) = hrow {
            for r in 0..D {
                let out = &mut h[r * n + i * D..r * n + i * D + D];
                for cc in 0..D {
                    let u = if r <= cc { ut(r, cc, D) } else { ut(cc, r, D) };
                    out[cc] = MaybeUninit::new(fold_lanes(diag[u], 0.0));
                }
            }
        }
        Ok(fold_lanes(val, 0.0))
    }

    /// This cost with its deferred families factored and stored (as [`RfsCost::with_self_inner`]
    /// would have).
    fn factored(&self) -> Result<Self> {
        let (d, jf, jg) = (self.dim, self.fw.len(), self.gw.len());
        let mut c = self.clone();
        c.lanes = None;
        if c.ff.deferred {
            let (inv, lognorm) = factor_rows(&self.fc, &self.fc, d, jf, |i| i..jf)?;
            c.ff = PairFactors {
                shared: false,
                deferred: false,
                inv,
                lognorm,
            };
        }
        if c.fg.deferred {
            let (inv, lognorm) = if jf > 0 && jg > 0 {
                factor_rows(&self.fc, &self.gc, d, jf, |_| 0..jg)?
            } else {
                (Vec::new(), Vec::new())
            };
            c.fg = PairFactors {
                shared: false,
                deferred: false,
                inv,
                lognorm,
            };
        }
        Ok(c)
    }

    /// Cauchy–Schwarz divergence `−ln⟨f,g⟩ + ½ ln⟨f,f⟩ + ½ ln⟨g,g⟩` at `f_means`, in log space.
    pub fn cs_divergence(&self, f_means: &[f64], deriv: Derivatives) -> Result<CostValue> {
        if self.ff.deferred || self.fg.deferred {
            return self.factored()?.cs_divergence(f_means, deriv);
        }
        let n = self.check_means(f_means)?;
        let d = self.dim;
        let dd = d * d;
        let (jf, jg) = (self.fw.len(), self.gw.len());
        // log terms of <f,g> (J·K) and of <f,f> (upper triangle with diagonal)
        let mut la = Vec::with_capacity(jf * jg);
        let mut lb = Vec::with_capacity(jf * (jf + 1) / 2);
        let mut diff = vec![0.0; d];
        let mut s = vec![0.0; d];
        let pair = |inv: &[f64], a: &[f64], b: &[f64], diff: &mut [f64], s: &mut [f64]| -> f64 {
            for k in 0..d {
                diff[k] = a[k] - b[k];
            }
            matvec::<0>(inv, diff, s, d);
            dot::<0>(s, diff, d)
        };
        for i in 0..jf {
            let mi = &f_means[i * d..(i + 1) * d];
            for j in 0..jg {
                let (inv, lnn) = self.fg.get(i * jg + j, dd);
                let q = pair(inv, mi, &self.gm[j * d..(j + 1) * d], &mut diff, &mut s);
                la.push(ln(self.fw[i]) + ln(self.gw[j]) + lnn - 0.5 * q);
            }
            for j in i..jf {
                let (inv, lnn) = self.ff.get(tri(i, j, jf), dd);
                let q = pair(inv, mi, &f_means[j * d..(j + 1) * d], &mut diff, &mut s);
                lb.push(ln(self.fw[i]) + ln(self.fw[j]) + lnn - 0.5 * q);
            }
        }
        let ln_a = log_sum_exp(&la);
        // ordered pairs: off-diagonal terms count twice
        let mut lb2 = lb.clone();
        {
            let mut p = 0;
            for i in 0..jf {
                for j in i..jf {
                    if j != i {
                        lb2[p] += core::f64::consts::LN_2;
                    }
                    p += 1;
                }
            }
        }
        let ln_b = log_sum_exp(&lb2);
        if ln_a == f64::NEG_INFINITY
            || ln_b == f64::NEG_INFINITY
            || self.gg_log == f64::NEG_INFINITY
        {
            return Err(invalid(
                "f",
                "Cauchy–Schwarz divergence needs mixtures with positive total weight",
            ));
        }
        let value = -ln_a + 0.5 * ln_b + 0.5 * self.gg_log;
        let mut grad = Vec::new();
        let mut hess = Vec::new();
        if deriv >= Derivatives::Gradient {
            // ga = ∇ ln a, gb = ∇ ln b; Ha = ∇²a / a, Hb = ∇²b / b
            let mut ga = vec![0.0; n];
            let mut gb = vec![0.0; n];
            let want_h = deriv >= Derivatives::Hessian;
            let mut h = if want_h { vec![0.0; n * n] } else { Vec::new() };
            for i in 0..jf {
                let mi = &f_means[i * d..(i + 1) * d];
                for j in 0..jg {
                    let (inv, _) = self.fg.get(i * jg + j, dd);
                    pair(inv, mi, &self.gm[j * d..(j + 1) * d], &mut diff, &mut s);
                    let r = exp(la[i * jg + j] - ln_a);
                    for k in 0..d {
                        ga[i * d + k] -= r * s[k];
                    }
                    if want_h && r != 0.0 {
                        // −Ha contribution on block ii
                        for rr in 0..d {
                            for cc in 0..d {
                                h[(i * d + rr) * n + i * d + cc] -=
                                    r * (s[rr] * s[cc] - inv[rr * d + cc]);
                            }
                        }
                    }
                }
            }
            let mut p = 0;
            for i in 0..jf {
                let mi = &f_means[i * d..(i + 1) * d];
                for j in i..jf {
                    if j == i {
                        p += 1;
                        continue;
                    }
                    let (inv, _) = self.ff.get(tri(i, j, jf), dd);
                    pair(inv, mi, &f_means[j * d..(j + 1) * d], &mut diff, &mut s);
                    let rho = 2.0 * exp(lb[p] - ln_b);
                    p += 1;
                    for k in 0..d {
                        gb[i * d + k] -= rho * s[k];
                        gb[j * d + k] += rho * s[k];
                    }
                    if want_h && rho != 0.0 {
                        // +½ Hb
                        for rr in 0..d {
                            for cc in 0..d {
                                let m = 0.5 * rho * (s[rr] * s[cc] - inv[rr * d + cc]);
                                h[(i * d + rr) * n + i * d + cc] += m;
                                h[(j * d + rr) * n + j * d + cc] += m;
                                h[(i * d + rr) * n + j * d + cc] -= m;
                                h[(j * d + rr) * n + i * d + cc] -= m;
                            }
                        }
                    }
                }
            }
            grad = (0..n).map(|k| -ga[k] + 0.5 * gb[k]).collect();
            if want_h {
                for r in 0..n {
                    for c in 0..n {
                        h[r * n + c] += ga[r] * ga[c] - 0.5 * gb[r] * gb[c];
                    }
                }
                hess = h;
            }
        }
        Ok(CostValue { value, grad, hess })
    }
}

/// The RFS cost `D(f, g)` (L2² + α·quadratic) and its derivatives w.r.t. the means of `f`.
pub fn rfs_cost(
    f: &GaussianMixture,
    g: &GaussianMixture,
    alpha: f64,
    deriv: Derivatives,
) -> Result<CostValue> {
    RfsCost::unfactored(f, g, alpha, None)?.eval(f.means(), deriv)
}

/// The L2² distance `∫ (f − g)²` (the RFS cost with α = 0).
pub fn l2_distance(
    f: &GaussianMixture,
    g: &GaussianMixture,
    deriv: Derivatives,
) -> Result<CostValue> {
    rfs_cost(f, g, 0.0, deriv)
}

/// The Cauchy–Schwarz divergence and its derivatives w.r.t. the means of `f`.
pub fn cs_divergence(
    f: &GaussianMixture,
    g: &GaussianMixture,
    deriv: Derivatives,
) -> Result<CostValue> {
    RfsCost::new(f, g, 0.0)?.cs_divergence(f.means(), deriv)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::Lcg;

    fn random_mixture(rng: &mut Lcg, j: usize, d: usize, equal: bool) -> GaussianMixture {
        let w: Vec<f64> = (0..j).map(|_| 0.2 + rng.next()).collect();
        let m: Vec<f64> = (0..j * d).map(|_| 2.0 * rng.next() - 1.0).collect();
        let mut covs = Vec::new();
        let mut base = Vec::new();
        for c in 0..j {
            if c == 0 || !equal {
                let a: Vec<f64> = (0..d * d).map(|_| rng.next() - 0.5).collect();
                base = (0..d * d)
                    .map(|k| {
                        let (r, cc) = (k / d, k % d);
                        let mut v: f64 = (0..d).map(|l| a[r * d + l] * a[cc * d + l]).sum();
                        if r == cc {
                            v += 0.3;
                        }
                        v
                    })
                    .collect();
            }
            covs.extend_from_slice(&base);
        }
        GaussianMixture::new(d, w, m, covs).unwrap()
    }

    fn check_fd(f: &GaussianMixture, g: &GaussianMixture, cs: bool) {
        let cost = RfsCost::new(f, g, 0.7).unwrap();
        let eval = |m: &[f64], k| {
            if cs {
                cost.cs_divergence(m, k).unwrap()
            } else {
                cost.eval(m, k).unwrap()
            }
        };
        let m0 = f.means().to_vec();
        let full = eval(&m0, Derivatives::Hessian);
        let n = m0.len();
        let h = 1e-5;
        for k in 0..n {
            let mut mp = m0.clone();
            let mut mm = m0.clone();
            mp[k] += h;
            mm[k] -= h;
            let vp = eval(&mp, Derivatives::Gradient);
            let vm = eval(&mm, Derivatives::Gradient);
            let fd = (vp.value - vm.value) / (2.0 * h);
            assert!(
                (fd - full.grad[k]).abs() < 1e-6 * (1.0 + full.grad[k].abs()),
                "grad {k}: {fd} vs {}",
                full.grad[k]
            );
            for c in 0..n {
                let fdh = (vp.grad[c] - vm.grad[c]) / (2.0 * h);
                let an = full.hess[c * n + k];
                assert!(
                    (fdh - an).abs() < 1e-5 * (1.0 + an.abs()),
                    "hess {c},{k}: {fdh} vs {an}"
                );
                assert!(
                    (full.hess[c * n + k] - full.hess[k * n + c]).abs() < 1e-12 * (1.0 + an.abs())
                );
            }
        }
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let mut rng = Lcg(7);
        for &(jf, jg, d, eq) in &[
            (3, 2, 2, false),
            (4, 4, 6, true),
            (1, 3, 1, false),
            (3, 3, 7, false),
            (2, 5, 3, true),
        ] {
            let f = random_mixture(&mut rng, jf, d, eq);
            let g = random_mixture(&mut rng, jg, d, eq);
            check_fd(&f, &g, false);
            check_fd(&f, &g, true);
        }
    }

    #[test]
    fn distance_to_itself_is_zero() {
        let mut rng = Lcg(3);
        for &eq in &[false, true] {
            let f = random_mixture(&mut rng, 5, 3, eq);
            let v = l2_distance(&f, &f, Derivatives::Gradient).unwrap();
            assert!(v.value.abs() < 1e-12);
            assert!(v.grad.iter().all(|g| g.abs() < 1e-12));
            let c = cs_divergence(&f, &f, Derivatives::Value).unwrap();
            assert!(c.value.abs() < 1e-12);
        }
    }

    #[test]
    fn empty_mixtures_on_both_paths() {
        // an empty f or g, with equal (shared-factor path) and general covariances
        let mut rng = Lcg(5);
        for &eq in &[false, true] {
            let f = random_mixture(&mut rng, 4, 6, eq);
            let empty = GaussianMixture::new(6, vec![], vec![], vec![]).unwrap();
            let want = self_inner(&f).unwrap().value;
            // D(f, ∅) = ⟨f, f⟩ (the quadratic term has no pairs)
            let v = rfs_cost(&f, &empty, 0.5, Derivatives::Hessian).unwrap();
            assert!(
                (v.value - want).abs() <= 1e-12 * want,
                "{} vs {want}",
                v.value
            );
            assert_eq!(v.grad.len(), 24);
            assert_eq!(v.hess.len(), 24 * 24);
            let v = rfs_cost(&empty, &f, 0.5, Derivatives::Hessian).unwrap();
            assert!((v.value - want).abs() <= 1e-12 * want);
            assert!(v.grad.is_empty() && v.hess.is_empty());
        }
    }

    /// The cost by the shared-factor path, and the same numbers forced through the general path
    /// (one copy of the shared factor per pair).
    fn shared_and_general(f: &GaussianMixture, g: &GaussianMixture) -> (CostValue, CostValue) {
        let fast = rfs_cost(f, g, 0.3, Derivatives::Hessian).unwrap();
        let mut c = RfsCost::new(f, g, 0.3).unwrap();
        assert!(c.is_shared());
        let dd = f.dim() * f.dim();
        let (jf, jg) = (f.n_components(), g.n_components());
        let (ffi, ffl) = (c.ff.inv[..dd].to_vec(), c.ff.lognorm[0]);
        let (fgi, fgl) = (c.fg.inv[..dd].to_vec(), c.fg.lognorm[0]);
        c.ff = PairFactors {
            shared: false,
            deferred: false,
            inv: ffi.repeat(jf * (jf + 1) / 2),
            lognorm: vec![ffl; jf * (jf + 1) / 2],
        };
        c.fg = PairFactors {
            shared: false,
            deferred: false,
            inv: fgi.repeat(jf * jg),
            lognorm: vec![fgl; jf * jg],
        };
        let slow = c.eval(f.means(), Derivatives::Hessian).unwrap();
        (fast, slow)
    }

    /// ‖a − b‖ / ‖b‖ (2-norms).
    /// The same length and the same bits, entry by entry.
    fn same_bits(a: &[f64], b: &[f64]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    fn norm_rel(a: &[f64], b: &[f64]) -> f64 {
        let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>();
        let den: f64 = b.iter().map(|y| y * y).sum::<f64>();
        num.sqrt() / den.sqrt().max(1e-300)
    }

    #[test]
    fn equal_covariance_fast_path_matches_general() {
        let mut rng = Lcg(11);
        let f = random_mixture(&mut rng, 6, 6, true);
        let g = random_mixture(&mut rng, 4, 6, true);
        // the shared path factors S⁻¹ out of the sums: same value up to summation order
        let (fast, slow) = shared_and_general(&f, &g);
        assert!((fast.value - slow.value).abs() <= 1e-13 * slow.value.abs());
        assert!(norm_rel(&fast.grad, &slow.grad) <= 1e-13);
        assert!(norm_rel(&fast.hess, &slow.hess) <= 1e-13);
    }

    #[test]
    fn shared_path_is_accurate_far_from_the_origin() {
        // means 2²⁰ m from the origin on a 1/64 m grid: every difference m_i − m_j is exact, so the
        // general path (one S⁻¹ per pair, applied to the difference) is accurate to rounding; the
        // shared path forms S⁻¹(m − c) per component and must match it just as closely (without the
        // centroid its s = S⁻¹m_i − S⁻¹m_j would carry errors of ~ε·2²⁰ relative to the spread)
        let mut rng = Lcg(23);
        let grid = |v: f64| (v * 64.0).round() / 64.0 + 1_048_576.0;
        let shift = |m: &GaussianMixture| {
            let means: Vec<f64> = m.means().iter().map(|v| grid(*v)).collect();
            GaussianMixture::new(6, m.weights().to_vec(), means, m.covs().to_vec()).unwrap()
        };
        let f = shift(&random_mixture(&mut rng, 6, 6, true));
        let g = shift(&random_mixture(&mut rng, 4, 6, true));
        let (fast, slow) = shared_and_general(&f, &g);
        assert!((fast.value - slow.value).abs() <= 1e-13 * slow.value.abs());
        let (rg, rh) = (
            norm_rel(&fast.grad, &slow.grad),
            norm_rel(&fast.hess, &slow.hess),
        );
        assert!(rg <= 1e-12, "{rg}");
        assert!(rh <= 1e-12, "{rh}");
    }

    #[test]
    fn pair_factorizations_in_groups_and_one_at_a_time_agree() {
        // 19 sums: two groups of eight through the lanes and a remainder of three one at a time;
        // each result must not depend on where its pair falls, and a sum that is not positive
        // definite inside a group is reported with its own index
        let mut rng = Lcg(41);
        for d in [1, 3, 6] {
            let f = random_mixture(&mut rng, 1, d, false);
            let g = random_mixture(&mut rng, 19, d, false);
            let dd = d * d;
            let (mut inv, mut ln) = (vec![0.0; 19 * dd], vec![0.0; 19]);
            factor_pairs(
                f.cov(0),
                g.covs(),
                0..19,
                d,
                &mut inv,
                &mut ln,
                cpu_has_avx2(),
            )
            .unwrap();
            for j in 0..19 {
                let (mut one, mut l1) = (vec![0.0; dd], vec![0.0; 1]);
                // a range of one pair never reaches the lanes
                factor_pairs(f.cov(0), g.covs(), j..j + 1, d, &mut one, &mut l1, false).unwrap();
                assert!(
                    (ln[j] - l1[0]).abs() <= 1e-12 * l1[0].abs().max(1.0),
                    "d={d} j={j}"
                );
                let scale = one.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
                for t in 0..dd {
                    assert!(
                        (inv[j * dd + t] - one[t]).abs() <= 1e-12 * scale,
                        "d={d} j={j}"
                    );
                }
            }
            // pair 5 (inside the first group) made indefinite: P_f + P_g5 = −I
            let mut covs = g.covs().to_vec();
            for t in 0..dd {
                covs[5 * dd + t] = -f.cov(0)[t] - if t % (d + 1) == 0 { 1.0 } else { 0.0 };
            }
            for wide in [false, cpu_has_avx2()] {
                let r = factor_pairs(f.cov(0), &covs, 0..19, d, &mut inv, &mut ln, wide);
                assert_eq!(r, Err(5), "d={d}");
            }
        }
    }

    #[test]
    fn deferred_factors_match_stored_ones() {
        // `unfactored` factors each row's sums inside the evaluation; `with_self_inner` stores
        // them. Same sums, grouped into lanes differently: equal to rounding. Both families
        // general, and each one alone (the other shared); every derivative order; appended and
        // caller-buffer Hessians; the Cauchy–Schwarz divergence (which factors a deferred cost)
        let mut rng = Lcg(77);
        for (f_eq, g_eq, jf, jg) in [
            (false, false, 11, 9),
            (true, false, 10, 7),
            (false, true, 13, 3),
            (false, false, 1, 0),
        ] {
            // every d the lane rows serve (d ≤ 6: on an AVX2 CPU the Hessian comes from the
            // register kernel, `crate::quad`), and the quadratic term alone (λ = 0)
            for (d, l2) in [
                (1, 1.0),
                (2, 1.0),
                (3, 1.0),
                (4, 0.0),
                (5, 1.0),
                (6, 1.0),
                (6, 0.0),
            ] {
                let f = random_mixture(&mut rng, jf, d, f_eq);
                let g = random_mixture(&mut rng, jg, d, g_eq);
                let stored = RfsCost::new(&f, &g, 0.6)
                    .unwrap()
                    .with_l2_weight(l2)
                    .unwrap();
                let lazy = RfsCost::unfactored(&f, &g, 0.6, None)
                    .unwrap()
                    .with_l2_weight(l2)
                    .unwrap();
                // (one component, or none, counts as equal covariances)
                let (fe, ge) = (f.has_equal_covariances(), g.has_equal_covariances());
                assert!(fe == f_eq || jf == 1);
                assert_eq!(lazy.ff.deferred, !fe);
                assert_eq!(lazy.fg.deferred, !(fe && ge));
                assert!(lazy.ff.inv.is_empty() || fe);
                for deriv in [
                    Derivatives::Value,
                    Derivatives::Gradient,
                    Derivatives::Hessian,
                ] {
                    let a = stored.eval(f.means(), deriv).unwrap();
                    let b = lazy.eval(f.means(), deriv).unwrap();
                    assert!((a.value - b.value).abs() <= 1e-13 * a.value.abs().max(1e-300));
                    assert!(norm_rel(&b.grad, &a.grad) <= 1e-13);
                    assert!(norm_rel(&b.hess, &a.hess) <= 1e-13);
                    assert_eq!((a.grad.len(), a.hess.len()), (b.grad.len(), b.hess.len()));
                }
                let n = jf * d;
                let (mut grad, mut hess) = (vec![f64::NAN; n], vec![f64::NAN; n * n]);
                let v = lazy
                    .eval_into(f.means(), Derivatives::Hessian, &mut grad, &mut hess)
                    .unwrap();
                let a = lazy.eval(f.means(), Derivatives::Hessian).unwrap();
                assert_eq!(v.to_bits(), a.value.to_bits());
                assert!(same_bits(&hess, &a.hess));
                let cs_a = stored.cs_divergence(f.means(), Derivatives::Hessian);
                let cs_b = lazy.cs_divergence(f.means(), Derivatives::Hessian);
                if jg == 0 {
                    assert!(cs_a.is_err() && cs_b.is_err());
                } else {
                    let (cs_a, cs_b) = (cs_a.unwrap(), cs_b.unwrap());
                    assert_eq!(cs_a.value.to_bits(), cs_b.value.to_bits());
                    assert_eq!(cs_a.hess, cs_b.hess);
                }
            }
        }
    }

    #[cfg(feature = "parallel")]
    #[test]
    fn unfactored_hessian_is_the_same_on_one_thread_and_two() {
        // the unfactored rows (on an AVX2 CPU the register kernel) above the parallel threshold,
        // J_f not a multiple of the lane group, with and without g and the L2² part: the same
        // bits on a one-thread and a two-thread pool, and equal to the stored factors to rounding
        let pool = |t| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .unwrap()
        };
        let (one, two) = (pool(1), pool(2));
        let mut rng = Lcg(91);
        for (d, jf, jg, l2) in [
            (6, 93, 50, 1.0),
            (6, 130, 0, 1.0),
            (3, 101, 70, 1.0),
            (6, 90, 60, 0.0),
        ] {
            let f = random_mixture(&mut rng, jf, d, false);
            let g = random_mixture(&mut rng, jg, d, false);
            assert!(jf * (jf + jg) * 4 >= PARALLEL_MIN_PAIRS);
            let lazy = RfsCost::unfactored(&f, &g, 0.6, None)
                .unwrap()
                .with_l2_weight(l2)
                .unwrap();
            let a = one.install(|| lazy.eval(f.means(), Derivatives::Hessian).unwrap());
            let b = two.install(|| lazy.eval(f.means(), Derivatives::Hessian).unwrap());
            let at = format!("d={d} jf={jf} jg={jg} l2={l2}");
            assert_eq!(a.value.to_bits(), b.value.to_bits(), "{at}");
            assert!(same_bits(&a.grad, &b.grad), "{at}");
            assert!(same_bits(&a.hess, &b.hess), "{at}");
            let stored = RfsCost::new(&f, &g, 0.6)
                .unwrap()
                .with_l2_weight(l2)
                .unwrap();
            let c = one.install(|| stored.eval(f.means(), Derivatives::Hessian).unwrap());
            assert!((a.value - c.value).abs() <= 1e-13 * c.value.abs(), "{at}");
            assert!(norm_rel(&a.grad, &c.grad) <= 1e-13, "{at}");
            assert!(norm_rel(&a.hess, &c.hess) <= 1e-13, "{at}");
        }
    }

    #[test]
    fn lane_groups_refused_for_their_determinant_fall_back_one_at_a_time() {
        // covariances ~1e51 (so Π l_jj ~ 1e153 leaves the lanes' range, [`spd_inverse_lanes`]):
        // every group of the lane row and of the stored factors is redone one sum at a time,
        // with and without inverses; both must still agree (and give finite values)
        let mut rng = Lcg(19);
        let d = 6;
        let scale = |m: GaussianMixture| {
            let means: Vec<f64> = m.means().iter().map(|x| x * 3e25).collect();
            let covs: Vec<f64> = m.covs().iter().map(|x| x * 1e51).collect();
            GaussianMixture::new(d, m.weights().to_vec(), means, covs).unwrap()
        };
        let f = scale(random_mixture(&mut rng, 11, d, false));
        let g = scale(random_mixture(&mut rng, 9, d, false));
        let stored = RfsCost::new(&f, &g, 0.6).unwrap();
        let lazy = RfsCost::unfactored(&f, &g, 0.6, None).unwrap();
        for deriv in [
            Derivatives::Value,
            Derivatives::Gradient,
            Derivatives::Hessian,
        ] {
            let a = stored.eval(f.means(), deriv).unwrap();
            let b = lazy.eval(f.means(), deriv).unwrap();
            assert!(a.value.is_finite() && a.value != 0.0);
            assert!(
                (a.value - b.value).abs() <= 1e-12 * a.value.abs(),
                "{deriv:?}"
            );
            assert!(norm_rel(&b.grad, &a.grad) <= 1e-12, "{deriv:?}");
            assert!(norm_rel(&b.hess, &a.hess) <= 1e-12, "{deriv:?}");
        }
    }

    #[test]
    fn a_deferred_sum_that_is_not_positive_definite_is_reported() {
        // every input covariance is validated SPD, so a failing sum cannot be built through the
        // API; corrupt the kept copy of P_3 instead. Every order and both Hessian outputs report
        // the pair (an appended Hessian is never given a length over unwritten entries)
        let mut rng = Lcg(5);
        let (d, jf, jg) = (3, 8, 4);
        let f = random_mixture(&mut rng, jf, d, false);
        let g = random_mixture(&mut rng, jg, d, false);
        let mut c = RfsCost::unfactored(&f, &g, 0.5, None).unwrap();
        let jfp = c.lanes.as_ref().unwrap().jfp;
        for t in 0..d * d {
            let v = -5.0 * f64::from(u8::from(t % (d + 1) == 0));
            c.fc[3 * d * d + t] = v;
            c.lanes.as_mut().unwrap().fc_t[t * jfp + 3] = v;
        }
        for deriv in [
            Derivatives::Value,
            Derivatives::Gradient,
            Derivatives::Hessian,
        ] {
            match c.eval(f.means(), deriv) {
                Err(Error::NotPositiveDefinite { arg, .. }) => assert!(arg.contains("pair")),
                other => panic!("{deriv:?}: expected NotPositiveDefinite, got {other:?}"),
            }
        }
        let n = jf * d;
        let (mut grad, mut hess) = (vec![0.0; n], vec![0.0; n * n]);
        assert!(
            c.eval_into(f.means(), Derivatives::Hessian, &mut grad, &mut hess)
                .is_err()
        );
        assert!(c.cs_divergence(f.means(), Derivatives::Value).is_err());
    }

    #[test]
    fn every_hessian_entry_is_written() {
        // `eval` appends block rows without zeroing and `eval_into` may get a reused buffer: a
        // NaN-filled buffer must come back NaN-free and equal, bit for bit, to the appended one,
        // on every path (shared, stored, unfactored lanes), with and without the L2² part, with
        // and without g, d = 1..7 (7: the generic kernel), J below and across a lane group
        let mut rng = Lcg(31);
        for d in [1, 2, 3, 6, 7] {
            for equal in [true, false] {
                for (jf, jg, lam) in [(5, 3, 1.0), (5, 3, 0.0), (5, 0, 1.0), (11, 9, 1.0)] {
                    let f = random_mixture(&mut rng, jf, d, equal);
                    let g = random_mixture(&mut rng, jg, d, equal);
                    for lazy in [false, true] {
                        let c = if lazy {
                            RfsCost::unfactored(&f, &g, 0.4, None)
                        } else {
                            RfsCost::new(&f, &g, 0.4)
                        }
                        .unwrap()
                        .with_l2_weight(lam)
                        .unwrap();
                        let appended = c.eval(f.means(), Derivatives::Hessian).unwrap();
                        let n = jf * d;
                        let (mut grad, mut hess) = (vec![f64::NAN; n], vec![f64::NAN; n * n]);
                        let v = c
                            .eval_into(f.means(), Derivatives::Hessian, &mut grad, &mut hess)
                            .unwrap();
                        let at = format!("d={d} equal={equal} jf={jf} jg={jg} lazy={lazy}");
                        assert!(hess.iter().all(|x| !x.is_nan()), "{at}");
                        assert_eq!(v.to_bits(), appended.value.to_bits());
                        assert_eq!(hess.len(), appended.hess.len());
                        for (a, b) in hess.iter().zip(&appended.hess) {
                            assert_eq!(a.to_bits(), b.to_bits(), "{at}");
                        }
                        assert_eq!(grad, appended.grad);
                    }
                }
            }
        }
    }

    #[test]
    fn bad_inputs() {
        let mut rng = Lcg(5);
        let f = random_mixture(&mut rng, 2, 2, false);
        let g = random_mixture(&mut rng, 2, 3, false);
        assert!(rfs_cost(&f, &g, 0.0, Derivatives::Value).is_err());
        assert!(rfs_cost(&f, &f, -1.0, Derivatives::Value).is_err());
        assert!(rfs_cost(&f, &f, f64::NAN, Derivatives::Value).is_err());
        let c = RfsCost::new(&f, &f, 0.0).unwrap();
        assert!(c.eval(&[0.0; 3], Derivatives::Value).is_err());
        assert!(c.eval(&[f64::NAN; 4], Derivatives::Value).is_err());
        let empty = GaussianMixture::new(2, vec![], vec![], vec![]).unwrap();
        assert!(cs_divergence(&empty, &f, Derivatives::Value).is_err());
        let v = rfs_cost(&empty, &f, 1.0, Derivatives::Hessian).unwrap();
        assert!(v.grad.is_empty() && v.hess.is_empty() && v.value > 0.0);
    }
}
