//! The RFS cost object: preparation, evaluation entry points and the row-parallel driver.

use super::*;

/// The RFS cost with factored covariance sums, ready to evaluate for any means of `f`.
#[derive(Debug, Clone)]
pub struct RfsCost {
    pub(super) dim: usize,
    pub(super) alpha: f64,
    /// weight λ of the L2² part (1 in the paper; 0 leaves the pure quadratic tracking cost)
    pub(super) l2: f64,
    pub(super) fw: Vec<f64>,
    pub(super) gw: Vec<f64>,
    pub(super) gm: Vec<f64>,
    /// `c_g`, the centroid of g's means (d values) when the f–g factor is shared (else empty)
    pub(super) g_center: Vec<f64>,
    /// with `z_j = S_fg⁻¹ (m_gj − c_g)` (centred on `c_g`, so that differences of these products
    /// lose precision relative to |m − c|, not to |m|): the z_j transposed (coordinate k of
    /// component j at `k·J_g + j`), then `m_gj − c_g` the same way, so that the row loops run over
    /// j contiguously (empty unless shared)
    pub(super) g_t: Vec<f64>,
    /// per component of g, the record `[z_r z_k (r ≤ k, row by row) | z | 1 | 0…]`,
    /// [`rec_width`] values: one weighted pass over them gives every sum the diagonal Hessian
    /// block needs (empty unless shared)
    pub(super) g_rec: Vec<f64>,
    pub(super) ff: PairFactors,
    /// the covariances of f and of g, kept only for a deferred family (else empty)
    pub(super) fc: Vec<f64>,
    pub(super) gc: Vec<f64>,
    /// the same data in the lane layout of [`RfsCost::row_lanes`] (d ≤ 6, unfactored costs)
    pub(super) lanes: Option<LaneData>,
    /// `N(0; 0, S_ff)` when the f–f factor is shared: every row's own term, exponentiated once
    pub(super) ff_norm0: f64,
    pub(super) fg: PairFactors,
    /// Σ_ij w_gi w_gj N(m_gi; m_gj, P_gi+P_gj): independent of f
    pub(super) gg_value: f64,
    /// ln of `gg_value`, computed in log space
    pub(super) gg_log: f64,
}

pub(super) fn log_sum_exp(xs: &[f64]) -> f64 {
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

    pub(super) fn build(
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
        {
            // the stored pair factors (J_f(J_f+1)/2 f–f and J_f·J_g f–g sums, each d² + 1 values)
            use crate::budget::{check_f64s, count, total};
            let what = "covs (the stored covariance-pair factors; RfsCost::unfactored keeps none)";
            let ff = if defer || f_eq {
                0
            } else {
                count(&[jf, jf.saturating_add(1) / 2 + 1, dd + 1], what)?
            };
            let fg = if defer || (f_eq && g_eq) {
                0
            } else {
                count(&[jf, jg, dd + 1], what)?
            };
            check_f64s(total(&[ff, fg], what)?, what)?;
        }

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

    pub(super) fn check_means(&self, f_means: &[f64]) -> Result<usize> {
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

    pub(super) fn dispatch(
        &self,
        work: &mut CostWork,
        f_means: &[f64],
        deriv: Derivatives,
        grad: &mut [f64],
        hess: HessOut<'_>,
    ) -> Result<f64> {
        match self.dim {
            1 => self.kernel::<1>(work, f_means, deriv, grad, hess),
            2 => self.kernel::<2>(work, f_means, deriv, grad, hess),
            3 => self.kernel::<3>(work, f_means, deriv, grad, hess),
            4 => self.kernel::<4>(work, f_means, deriv, grad, hess),
            5 => self.kernel::<5>(work, f_means, deriv, grad, hess),
            6 => self.kernel::<6>(work, f_means, deriv, grad, hess),
            _ => self.kernel::<0>(work, f_means, deriv, grad, hess),
        }
    }

    /// Evaluate at `f_means`, allocating the outputs.
    ///
    /// The Hessian is built without first zeroing its (J·d)² entries: the kernel writes every
    /// entry once, straight into the vector's capacity (at J = 100, d = 6 a zeroing pass was 15 %
    /// of the call, and writing block rows into a small strip and appending it, 24 %).
    pub fn eval(&self, f_means: &[f64], deriv: Derivatives) -> Result<CostValue> {
        let n = self.check_means(f_means)?;
        if deriv >= Derivatives::Hessian {
            let nn = crate::budget::count(&[n, n], "Hessian")?;
            crate::budget::check_f64s(nn, "Hessian (of the RFS cost, (J·d)² values)")?;
        }
        let mut grad = if deriv >= Derivatives::Gradient {
            vec![0.0; n]
        } else {
            Vec::new()
        };
        let mut hess = Vec::new();
        let mut work = CostWork {
            check: true,
            ..CostWork::default()
        };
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
        // finite data whose magnitudes overflow f64 (weights near 1e300, means near 1e155) would
        // otherwise come out as NaN or infinity
        if work.overflow || !value.is_finite() {
            return Err(invalid(
                "f, g",
                "the cost or its derivatives overflow f64 (weights, means or covariances too \
                 extreme in magnitude; rescale the problem)",
            ));
        }
        Ok(CostValue { value, grad, hess })
    }

    /// Evaluate with the work split by block rows of the Hessian: row i owns `grad[i]`, the
    /// Hessian rows of component i and its diagonal block, so rows are independent (and run in
    /// parallel with the `parallel` feature, deterministically: row values are summed in order).
    /// Each f–f pair is evaluated by both of its rows, which costs a few more flops but writes the
    /// Hessian strictly row by row — cheaper than scattering the transposed block.
    pub(super) fn kernel<const D: usize>(
        &self,
        work: &mut CostWork,
        fm: &[f64],
        deriv: Derivatives,
        grad: &mut [f64],
        hess: HessOut<'_>,
    ) -> Result<f64> {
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
            check,
            overflow,
        } = work;
        let bad = core::sync::atomic::AtomicBool::new(false);
        let flag = check.then_some(&bad);
        if let Some(ld) = self.lanes.as_ref() {
            ld.means_into(fm, d, fm_t);
        }
        let fm_t: &[f64] = fm_t;
        rows.resize(jf, 0.0);
        let rows = &mut rows[..jf];
        let wide = has_avx2_fma();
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
        let hbuf = hess_storage(&mut hess, if want_h { n * n } else { 0 });
        // rows in blocks, with a checkpoint (interruption) between blocks; within a block in
        // parallel above the threshold (every path, an appended Hessian too: the rows write their
        // strips straight into the vector's capacity, so nothing needs zeroing first)
        let unit = (jf + self.gw.len()) * if want_h { 4 } else { 1 };
        #[cfg(feature = "parallel")]
        let par = crate::par::parallel(jf * unit, crate::par::COST_MIN_PAIRS);
        #[cfg(not(feature = "parallel"))]
        let par = false;
        let mut scratch = if self.is_shared() && !par {
            sc.fit(jf.max(self.gw.len()), d);
            Some(sc)
        } else {
            None
        };
        let not_pd = |j: usize| Error::NotPositiveDefinite {
            arg: "covs (sum of a covariance pair)".into(),
            index: j,
        };
        crate::budget::blocks(jf, unit, |rr: core::ops::Range<usize>| -> Result<()> {
            let (i0, i1) = (rr.start, rr.end);
            let rows = &mut rows[i0..i1];
            let grad = if want_g {
                &mut grad[i0 * d..i1 * d]
            } else {
                &mut grad[..0]
            };
            let hbuf = if want_h {
                &mut hbuf[i0 * d * n..i1 * d * n]
            } else {
                &mut hbuf[..0]
            };
            if par {
                #[cfg(feature = "parallel")]
                self.rows_parallel::<D>(
                    i0, fm, fm_t, ys, rows, grad, hbuf, want_g, want_h, wide, flag,
                )
                .map_err(not_pd)?;
                return Ok(());
            }
            for (k, v) in rows.iter_mut().enumerate() {
                let i = i0 + k;
                let g = if want_g {
                    Some(&mut grad[k * d..(k + 1) * d])
                } else {
                    None
                };
                let h = if want_h {
                    Some(&mut hbuf[k * d * n..(k + 1) * d * n])
                } else {
                    None
                };
                *v = match scratch.as_mut() {
                    Some(sc) => self.row_shared::<D>(i, fm, ys, g, h, sc, wide),
                    // (on an error the appended vector keeps length 0: `hess_written` is not
                    // reached)
                    None => self.row::<D>(i, fm, fm_t, g, h, rf).map_err(not_pd)?,
                };
                if let Some(b) = flag {
                    let g = if want_g {
                        &grad[k * d..(k + 1) * d]
                    } else {
                        &[][..]
                    };
                    let h = if want_h {
                        &hbuf[k * d * n..(k + 1) * d * n]
                    } else {
                        &[][..]
                    };
                    if !row_finite(*v, g, h) {
                        b.store(true, core::sync::atomic::Ordering::Relaxed);
                    }
                }
            }
            Ok(())
        })?;
        hess_written(&mut hess, if want_h { n * n } else { 0 });
        *overflow = bad.into_inner();
        Ok(self.l2 * self.gg_value + rows.iter().sum::<f64>())
    }

    /// Rows `i0..i0 + rows.len()` of [`RfsCost::kernel`] in parallel (`grad`, `hbuf`: those rows'
    /// parts, empty when not wanted); `Err(j)`: a deferred sum with column j is not positive
    /// definite. Rows are independent and their values are summed in order by the caller, so the
    /// result does not depend on the thread count.
    #[cfg(feature = "parallel")]
    #[allow(clippy::too_many_arguments)]
    fn rows_parallel<const D: usize>(
        &self,
        i0: usize,
        fm: &[f64],
        fm_t: &[f64],
        ys: &[f64],
        rows: &mut [f64],
        grad: &mut [f64],
        hbuf: &mut [MaybeUninit<f64>],
        want_g: bool,
        want_h: bool,
        wide: bool,
        flag: Option<&core::sync::atomic::AtomicBool>,
    ) -> core::result::Result<(), usize> {
        use rayon::prelude::*;
        let mark = |v: f64, g: &[f64], h: &[MaybeUninit<f64>]| {
            if let Some(b) = flag {
                if !row_finite(v, g, h) {
                    b.store(true, core::sync::atomic::Ordering::Relaxed);
                }
            }
        };
        let d = dsz::<D>(self.dim);
        let jf = self.fw.len();
        let n = jf * d;
        if self.is_shared() {
            let init = || Scratch::new(jf.max(self.gw.len()), d);
            if want_h {
                rows.par_iter_mut()
                    .zip(grad.par_chunks_mut(d))
                    .zip(hbuf.par_chunks_mut(d * n))
                    .enumerate()
                    .for_each_init(init, |sc, (k, ((v, g), h))| {
                        *v = self.row_shared::<D>(
                            i0 + k,
                            fm,
                            ys,
                            Some(&mut *g),
                            Some(&mut *h),
                            sc,
                            wide,
                        );
                        mark(*v, g, h);
                    });
            } else if want_g {
                rows.par_iter_mut()
                    .zip(grad.par_chunks_mut(d))
                    .enumerate()
                    .for_each_init(init, |sc, (k, (v, g))| {
                        *v = self.row_shared::<D>(i0 + k, fm, ys, Some(&mut *g), None, sc, wide);
                        mark(*v, g, &[]);
                    });
            } else {
                rows.par_iter_mut()
                    .enumerate()
                    .for_each_init(init, |sc, (k, v)| {
                        *v = self.row_shared::<D>(i0 + k, fm, ys, None, None, sc, wide);
                        mark(*v, &[], &[]);
                    });
            }
        } else if want_h {
            rows.par_iter_mut()
                .zip(grad.par_chunks_mut(d))
                .zip(hbuf.par_chunks_mut(d * n))
                .enumerate()
                .try_for_each_init(RowFactors::default, |rf, (k, ((v, g), h))| {
                    *v = self.row::<D>(i0 + k, fm, fm_t, Some(&mut *g), Some(&mut *h), rf)?;
                    mark(*v, g, h);
                    Ok::<(), usize>(())
                })?;
        } else if want_g {
            rows.par_iter_mut()
                .zip(grad.par_chunks_mut(d))
                .enumerate()
                .try_for_each_init(RowFactors::default, |rf, (k, (v, g))| {
                    *v = self.row::<D>(i0 + k, fm, fm_t, Some(&mut *g), None, rf)?;
                    mark(*v, g, &[]);
                    Ok::<(), usize>(())
                })?;
        } else {
            rows.par_iter_mut().enumerate().try_for_each_init(
                RowFactors::default,
                |rf, (k, v)| {
                    *v = self.row::<D>(i0 + k, fm, fm_t, None, None, rf)?;
                    mark(*v, &[], &[]);
                    Ok::<(), usize>(())
                },
            )?;
        }
        Ok(())
    }
}
