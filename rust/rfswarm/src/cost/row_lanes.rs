//! The cost row for general covariances with pairs factored in SPD lanes.

use super::*;

impl RfsCost {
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
    /// instead ([`quad`]: four pairs per `__m256d`, `LDLᵀ`), about twice as fast; the two
    /// agree to rounding.
    #[inline]
    pub(super) fn row_lanes<const D: usize>(
        &self,
        ld: &LaneData,
        i: usize,
        fm: &[f64],
        fm_t: &[f64],
        grad_i: Option<&mut [f64]>,
        hrow: Option<&mut [MaybeUninit<f64>]>,
    ) -> core::result::Result<f64, usize> {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if has_avx2_fma() {
            // SAFETY: `has_avx2_fma()` reported AVX2 and FMA on this CPU, the one requirement
            // of a `#[target_feature(enable = "avx2,fma")]` function.
            #[allow(unsafe_code)]
            return unsafe { self.row_lanes_avx2::<D>(ld, i, fm, fm_t, grad_i, hrow) };
        }
        self.row_lanes_body::<D, false>(ld, i, fm, fm_t, grad_i, hrow)
    }

    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn row_lanes_avx2<const D: usize>(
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
        let args = quad::RowArgs {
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
            (Some(g), Some(h)) => quad::row::<D, true, true>(&args, g, h),
            (Some(g), None) => quad::row::<D, true, false>(&args, g, &mut []),
            (None, None) => quad::row::<D, false, false>(&args, &mut [], &mut []),
            // (the kernel asks for a Hessian only with the gradient; this one is discarded)
            (None, Some(h)) => {
                let mut g = [0.0_f64; 6];
                quad::row::<D, true, true>(&args, &mut g[..D], h)
            }
        }
    }

    #[inline(always)]
    pub(super) fn row_lanes_body<const D: usize, const F: bool>(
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
}
