//! SPD lanes: eight covariance pairs factored and evaluated at a time, for d <= 6.

use super::*;

/// Lanes of the general-covariance row kernel ([`RfsCost::row_lanes`]): those of
/// [`spd_inverse_lanes`].
pub(super) const PL: usize = SPD_LANES;

/// Index of entry (r, c), r ≤ c, in the upper triangle (row by row) of a d×d matrix.
#[inline(always)]
pub(super) const fn ut(r: usize, c: usize, d: usize) -> usize {
    r * (2 * d + 1 - r) / 2 + c - r
}

/// An unfactored cost's data in lane layout, for [`RfsCost::row_lanes`]: component j's value t
/// at `t·Jp + j`, with J padded up to `Jp`, a multiple of eight, so that eight consecutive
/// components are one contiguous load per value. Padding components repeat component 0 (so their
/// covariance sums are as well conditioned as real ones) and have weight zero (so they add
/// nothing).
#[derive(Debug, Clone)]
pub(super) struct LaneData {
    pub(super) jfp: usize,
    pub(super) jgp: usize,
    /// covariances of f (d² values each)
    pub(super) fc_t: Vec<f64>,
    /// covariances of g
    pub(super) gc_t: Vec<f64>,
    /// means of g
    pub(super) gm_t: Vec<f64>,
    /// weights, padded with zeros
    pub(super) fwp: Vec<f64>,
    pub(super) gwp: Vec<f64>,
    /// f (without means) and g in blocks of four for the AVX2 register kernel
    /// ([`quad::quad_layout`])
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    pub(super) fq: Vec<f64>,
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    pub(super) gq: Vec<f64>,
}

/// `n` records of `w` values transposed into the lane layout with `np` columns.
pub(super) fn lane_layout(x: &[f64], w: usize, n: usize, np: usize) -> Vec<f64> {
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
    pub(super) fn new(f: &GaussianMixture, g: &GaussianMixture) -> Self {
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
            fq: quad::quad_layout(d, f.weights(), f.means(), f.covs(), jfp, false),
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            gq: quad::quad_layout(d, g.weights(), g.means(), g.covs(), jgp, true),
        }
    }

    /// The means of f (J·d values) into `out` in lane layout, followed (in x86-64 builds) by the
    /// same in blocks of four ([`quad::means_quads`]) from `d·Jp` on.
    pub(super) fn means_into(&self, fm: &[f64], d: usize, out: &mut Vec<f64>) {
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
            quad::means_quads(fm, d, self.jfp, &mut out[d * self.jfp..]);
        }
    }
}

/// The lower triangles of the sums `pa + P_j` for the eight columns j0..j0+8 of a lane layout
/// `ct` with `jp` columns (what the lane factorizations read), into `out[t][l]`. Constant trip
/// counts, so that the loops unroll (see [`spd_inverse_lanes`]).
#[inline(always)]
pub(super) fn lane_sums<const D: usize>(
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
pub(super) fn lane_lognorm<const D: usize>(ld: &[f64; PL], lnn: &mut [f64; PL]) {
    for l in 0..PL {
        lnn[l] = -0.5 * (D as f64 * LN_2PI + ld[l]);
    }
}

/// `lnv = lnn − ½q` (the log of `N(m_i; m_j, S)` from the quadratic form q) and `e = exp(lnv)`.
#[inline(always)]
pub(super) fn lane_density<const F: bool>(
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
pub(super) fn factor_lanes<const D: usize, const F: bool>(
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
pub(super) fn lanes_one_at_a_time<const D: usize>(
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
pub(super) fn cholesky_lanes<const D: usize, const F: bool>(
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
pub(super) fn pair_lanes_chol<const D: usize, const F: bool>(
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
pub(super) fn pair_lanes<const D: usize, const F: bool>(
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
/// R ≥ D). A transpose by constant-index copies. On AVX2 CPUs the register kernel, `quad`,
/// writes the Hessian; this row serves the portable build.
#[inline(always)]
pub(super) fn store_block_row<const D: usize, const R: usize>(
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
