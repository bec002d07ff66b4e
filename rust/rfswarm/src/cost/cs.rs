//! The Cauchy-Schwarz divergence and the factored form of a cost.

use super::*;

impl RfsCost {
    /// This cost with its deferred families factored and stored (as [`RfsCost::with_self_inner`]
    /// would have).
    pub(super) fn factored(&self) -> Result<Self> {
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
