//! The cost row for general covariances, pair by pair.

use super::*;

impl RfsCost {
    /// Row i of the evaluation: returns its share of the value (the f–f diagonal term, the f–f
    /// pairs (i, j > i) and the f–g pairs of component i), and writes `grad_i` (d) and the d Hessian
    /// rows of component i (`hrow`, d × J·d) when given.
    ///
    /// A deferred family's sums for this row are factored first into `rf` (`Err(j)`: the sum with
    /// column j is not positive definite).
    #[inline]
    pub(super) fn row<const D: usize>(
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
            let wide = has_avx2_fma();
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
}
