//! Factored covariance pairs of the RFS cost: inverses and log-normalizers, shared scratch and the lane sums.

use super::*;

/// Factored covariance sums of one family of pairs: one shared factor, one per pair, or none
/// stored (`deferred`: each evaluation factors the sums of a row as it reaches it, see
/// [`RfsCost::unfactored`]).
#[derive(Debug, Clone)]
pub(super) struct PairFactors {
    pub(super) shared: bool,
    pub(super) deferred: bool,
    /// S⁻¹ per pair (d·d each)
    pub(super) inv: Vec<f64>,
    /// −½(d ln 2π + ln det S) per pair
    pub(super) lognorm: Vec<f64>,
}

impl PairFactors {
    #[inline(always)]
    pub(super) fn get(&self, p: usize, dd: usize) -> (&[f64], f64) {
        let p = if self.shared { 0 } else { p };
        (&self.inv[p * dd..(p + 1) * dd], self.lognorm[p])
    }
}

/// Mean of the points (n·d values, row-major) per coordinate; zeros for no points.
pub(super) fn centroid(points: &[f64], d: usize) -> Vec<f64> {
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
pub(super) enum HessOut<'a> {
    Slice(&'a mut [f64]),
    Append(&'a mut Vec<f64>),
}

/// The first `len` entries of the Hessian's storage as write-only memory: the caller's slice, or
/// the spare capacity of the appended vector (emptied first). The kernels write every entry of
/// the block rows they are given and read none, so no zeroing pass is needed; `hess_written`
/// then marks an appended vector's entries as initialized.
pub(super) fn hess_storage<'b>(
    hess: &'b mut HessOut<'_>,
    len: usize,
) -> &'b mut [MaybeUninit<f64>] {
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
pub(super) fn hess_written(hess: &mut HessOut<'_>, len: usize) {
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
pub(super) struct Scratch {
    pub(super) e: Vec<f64>,
    pub(super) rank1: Vec<f64>,
}

impl Scratch {
    /// (per rayon worker, in the parallel build only)
    #[cfg(feature = "parallel")]
    pub(super) fn new(pairs: usize, d: usize) -> Self {
        let mut s = Self::default();
        s.fit(pairs, d);
        s
    }

    /// Lengths for rows of `pairs` pairs in dimension `d` (the row code writes before it reads).
    pub(super) fn fit(&mut self, pairs: usize, d: usize) {
        self.e.resize(2 * pairs, 0.0);
        self.rank1.resize(d * d, 0.0);
    }
}

/// One row's factored covariance sums when a family is deferred: the f–f sums `P_i + P_j` from
/// column `ff_start` on, then the f–g sums `P_i + Q_j` (inverse d² values and log-normalizer each).
#[derive(Debug, Clone, Default)]
pub(super) struct RowFactors {
    pub(super) ff_inv: Vec<f64>,
    pub(super) ff_ln: Vec<f64>,
    pub(super) ff_start: usize,
    pub(super) fg_inv: Vec<f64>,
    pub(super) fg_ln: Vec<f64>,
}

/// Reusable buffers of [`RfsCost`] evaluations: one per caller (a solver keeps one for all its
/// stages and line-search trials), passed to [`RfsCost::eval_with`], so that repeated evaluations
/// allocate nothing. In the iLQR loop at N = 12 the per-call buffers had cost a fifth of an
/// iteration in the allocator.
#[derive(Debug, Clone, Default)]
pub struct CostWork {
    pub(super) rows: Vec<f64>,
    pub(super) ys: Vec<f64>,
    pub(super) sc: Scratch,
    pub(super) rf: RowFactors,
    /// the means of f in the lane layout ([`LaneData`]), per evaluation
    pub(super) fm_t: Vec<f64>,
    /// check every row's value, gradient and Hessian strip for NaN and infinity while it is in
    /// cache (set by [`RfsCost::eval`]); `overflow` reports whether one was found
    pub(super) check: bool,
    pub(super) overflow: bool,
}

/// Whether a row's value, gradient and Hessian strip (`h`: written in full by the row) are finite.
#[inline]
pub(super) fn row_finite(v: f64, g: &[f64], h: &[MaybeUninit<f64>]) -> bool {
    // SAFETY: `MaybeUninit<f64>` has the layout of `f64`, and the row kernel has written every
    // entry of its strip before this is called (see `hess_written`).
    #[allow(unsafe_code)]
    let h = unsafe { core::slice::from_raw_parts(h.as_ptr().cast::<f64>(), h.len()) };
    v.is_finite() && all_finite(g) && all_finite(h)
}

/// `(d(d+1)/2, w)`: the number of products z_r z_k (r ≤ k) and the width of a `g_rec` record
/// (those, z, and 1, rounded up to a multiple of 4 so that records stay 32-byte multiples).
#[inline(always)]
pub(super) const fn rec_width(d: usize) -> (usize, usize) {
    let tri = d * (d + 1) / 2;
    (tri, (tri + d + 1).div_ceil(4) * 4)
}

// Sums over a row of pairs in eight interleaved lanes (then the lanes in a fixed order): the
// lanes are independent, so the compiler keeps them in vector registers, and the result is the
// same on every build (no reassociation is left to the compiler).
pub(super) const LANES: usize = 8;

#[inline(always)]
pub(super) fn fold_lanes(acc: [f64; LANES], tail: f64) -> f64 {
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// Σ x_j.
#[inline(always)]
pub(super) fn lane_sum(x: &[f64]) -> f64 {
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
pub(super) fn lane_dot(a: &[f64], b: &[f64]) -> f64 {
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
pub(super) fn lane_dot_diff(c: &[f64], y0: f64, y: &[f64]) -> f64 {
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

pub(super) fn factor_sum(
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
pub(super) fn factor_rows(
    covs_a: &[f64],
    covs_b: &[f64],
    d: usize,
    n_rows: usize,
    cols: impl Fn(usize) -> core::ops::Range<usize> + Sync,
) -> Result<(Vec<f64>, Vec<f64>)> {
    let dd = d * d;
    let total: usize = (0..n_rows).map(|i| cols(i).len()).sum();
    let what = "covs (the stored covariance-pair factors)";
    let mut inv = crate::budget::try_vec(crate::budget::count(&[total, dd], what)?, 0.0, what)?;
    let mut lognorm = crate::budget::try_vec(total, 0.0, what)?;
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
    let wide = has_avx2_fma();
    let row = |(i, seg_inv, seg_ln): &mut (usize, &mut [f64], &mut [f64])| -> Result<()> {
        let pa = &covs_a[*i * dd..(*i + 1) * dd];
        factor_pairs(pa, covs_b, cols(*i), d, seg_inv, seg_ln, wide).map_err(|j| {
            Error::NotPositiveDefinite {
                arg: "covs (sum of a covariance pair)".into(),
                index: j,
            }
        })
    };
    // (a 6×6 factorization and inverse is ~150 ns: split only ≳ 1 ms of them)
    #[cfg(feature = "parallel")]
    let par = crate::par::parallel(total, crate::par::FACTOR_MIN_PAIRS);
    // rows in interruptible blocks (see `crate::budget`), each in parallel when large
    let unit = total / n_rows.max(1) + 1;
    crate::budget::blocks(n_rows, unit, |rr| -> Result<()> {
        let block = &mut segs[rr];
        #[cfg(feature = "parallel")]
        if par {
            use rayon::prelude::*;
            return block.par_iter_mut().try_for_each(row);
        }
        block.iter_mut().try_for_each(row)
    })?;
    drop(segs);
    Ok((inv, lognorm))
}

/// Factor the sums `pa + P_b,j` for j in `js` (inverse into `out_inv`, d² values each, and the
/// Gaussian log-normalizer into `out_ln`); `Err(j)` for the first sum that is not positive
/// definite. For d ≤ 6 the sums go eight at a time through [`spd_inverse_lanes`] (the same results
/// to rounding as one at a time, faster); `wide` runs the AVX2 build of the same code
/// where the CPU has it.
pub(super) fn factor_pairs(
    pa: &[f64],
    covs_b: &[f64],
    js: core::ops::Range<usize>,
    d: usize,
    out_inv: &mut [f64],
    out_ln: &mut [f64],
    wide: bool,
) -> core::result::Result<(), usize> {
    crate::simd::dispatch!(wide, |F| factor_pairs_body::<F>(
        pa, covs_b, js, d, out_inv, out_ln
    ))
}

#[inline(always)]
pub(super) fn factor_pairs_body<const F: bool>(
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
