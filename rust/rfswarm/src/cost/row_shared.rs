//! The cost row for equal covariances: one factorization serves every pair.

use super::*;

impl RfsCost {
    /// Both pair families share one factor (all covariances of `f` equal, all of `g` equal: the
    /// paper's case).
    #[inline]
    pub(super) fn is_shared(&self) -> bool {
        self.ff.shared && self.fg.shared
    }

    /// Row i when both families share their factor: the same sums as [`RfsCost::row`], in two
    /// passes per family — first every pair's `s = S⁻¹(m_i − m_j)` and exponent, then one
    /// vectorized exponential over the row, then the accumulation. The off-diagonal Hessian block
    /// `c (S⁻¹ − s sᵀ)` is written straight from the shared `S⁻¹`.
    ///
    /// `wide`: run the 256-bit (AVX2 and FMA) build of the same code; where the CPU has it
    /// ([`crate::simd::has_avx2_fma`]). The arithmetic is the same operation by operation except that the
    /// AVX2 build fuses the multiply-adds written as [`madd`], so the builds agree to rounding.
    #[inline]
    pub(super) fn row_shared<const D: usize>(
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
        if wide && crate::simd::has_avx2_fma() {
            // SAFETY: the CPU reported AVX2 and FMA, the one requirement of the target features
            #[allow(unsafe_code)]
            return unsafe { self.row_shared_avx2::<D>(i, fm, ys, grad_i, hrow, sc) };
        }
        let _ = wide;
        self.row_shared_body::<D, false>(i, fm, ys, grad_i, hrow, sc)
    }

    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn row_shared_avx2<const D: usize>(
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
    pub(super) fn row_shared_body<const D: usize, const F: bool>(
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
}
