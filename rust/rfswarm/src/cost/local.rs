//! The RFS cost for large swarms: Gaussian overlaps truncated on the neighbour graph, the
//! quadratic term reduced to one quadratic per agent, and a block-sparse Hessian.
//!
//! **Truncation rule.** With `σ_a = λ w_a² N(0; 0, 2P_a)` (component a's own f–f term, always
//! kept), `J = J_f + J_g` and `ψ(r) = max(1, r²) e^{−r²/2}`, a pair p (an unordered f–f pair or an
//! f–g pair) with peak `c_p = 2λ w_a w_b N(0; 0, S_p)` and Mahalanobis distance `r_p` under its
//! covariance sum `S_p` is dropped iff `c_p ψ(r_p) ≤ tol·θ_p`, `θ_p = min(σ_a, σ_b)/J` (f–f) or
//! `σ_a/J` (f–g). A dropped pair's value is at most `c_p e^{−r²/2}`, its gradient w.r.t. `m_a` at
//! most `c_p r e^{−r²/2}/√λ_min(S_p)` and its Hessian block `c_p max(1, r²) e^{−r²/2}/λ_min(S_p)`
//! (spectral norms, `S_p ⪰ P_a`), and each row has fewer than J pairs, so
//!
//! ```text
//! |D_tol − D| ≤ tol (Σ_a σ_a + Σ_b σ^g_b)
//! ‖∇_a D_tol − ∇_a D‖₂ ≤ tol σ_a / √λ_min(P_a)
//! Σ_b ‖H_tol[a, b] − H[a, b]‖₂ ≤ 2 tol σ_a / λ_min(P_a)
//! ```
//!
//! (`σ^g_b` the same for g, whose constant ⟨g, g⟩ is truncated by the same rule over J_g). The
//! neighbour search is a k-d tree ball query with a Euclidean radius that provably contains every
//! kept pair: `r > ρ ⇒ dropped` where `ψ(ρ) = tol / K`, K bounding `c_p/θ_p` over all pairs, and
//! `|Δ| ≥ r·√λ_max(S_p)`; the candidates it returns are then tested by the rule itself.
//!
//! **Quadratic term.** `−α Σ_j w_a w_j ln N(m_a; m_gj, S_aj)` is, for each agent, the quadratic
//! `α w_a (½ yᵀΛy − yᵀη + κ)` in `y = m_a − c` (c the weighted centroid of g, `Λ = Σ_j w_j S_aj⁻¹`,
//! `η = Σ_j w_j S_aj⁻¹ b_j`, `κ = ½ Σ_j w_j (b_jᵀ S_aj⁻¹ b_j + ln det 2πS_aj)`, `b_j = m_gj − c`),
//! computed exactly at preparation: one quadratic for the whole swarm when f's covariances are
//! equal, with a block-diagonal Hessian.

use super::*;
use crate::kdtree::KdTree;

/// `ψ(r) = max(1, r²) e^{−r²/2}` of a squared distance.
#[inline]
fn psi(r2: f64) -> f64 {
    r2.max(1.0) * exp(-0.5 * r2)
}

/// The squared radius u ≥ 0 such that `ψ(r) ≤ t` whenever `r² ≥ u` (ψ rises on [1, √2] and
/// falls beyond, with maximum 2/e there).
pub(crate) fn psi_cutoff(t: f64) -> f64 {
    if t >= 1.0 {
        return 0.0;
    }
    let l = -2.0 * ln(t);
    if t >= 2.0 / core::f64::consts::E {
        return l;
    }
    // the larger root of u e^{−u/2} = t: u = 2 ln u − 2 ln t, a contraction on [2, ∞) whose
    // iterates from −2 ln t rise to the root
    let mut u = l.max(2.0);
    for _ in 0..200 {
        let next = l + 2.0 * ln(u);
        if (next - u).abs() <= 1e-13 * next {
            u = next;
            break;
        }
        u = next;
    }
    u * (1.0 + 1e-9)
}

/// An upper bound on the largest eigenvalue of a symmetric d×d matrix (Gershgorin).
fn lambda_max_bound(m: &[f64], d: usize) -> f64 {
    (0..d)
        .map(|r| (0..d).map(|c| m[r * d + c].abs()).sum::<f64>())
        .fold(0.0, f64::max)
}

/// `S⁻¹` and `ln N(0; 0, S)` of `S = p + q` (d×d).
fn factor(p: &[f64], q: &[f64], d: usize, inv: &mut [f64], work: &mut [f64]) -> Result<f64> {
    for k in 0..d * d {
        inv[k] = p[k] + q[k];
    }
    let logdet = spd_inverse::<0>(inv, d, work).ok_or(Error::NotPositiveDefinite {
        arg: "covs (sum of a covariance pair)".into(),
        index: 0,
    })?;
    Ok(-0.5 * (d as f64 * LN_2PI + logdet))
}

/// The truncated RFS cost between `f` (weights and covariances; means supplied at evaluation)
/// and a fixed `g`, prepared once (see the module documentation for the rule and its bounds).
#[derive(Debug, Clone)]
pub struct LocalCost {
    d: usize,
    alpha: f64,
    l2: f64,
    tol: f64,
    fw: Vec<f64>,
    fc: Vec<f64>,
    gw: Vec<f64>,
    gm: Vec<f64>,
    gc: Vec<f64>,
    /// σ_a = λ w_a² N(0; 0, 2P_a)
    sigma: Vec<f64>,
    /// the shared f–f factor (S⁻¹, ln N(0; 0, S)) when f's covariances are equal
    ff: Option<(Vec<f64>, f64)>,
    /// f–g factors per g component (J_g·d², J_g) when f's covariances are equal (else empty)
    fg_inv: Vec<f64>,
    fg_ln: Vec<f64>,
    /// the quadratic term: centre, Λ, η, κ — once (equal f covariances) or per f component
    q_center: Vec<f64>,
    q_lam: Vec<f64>,
    q_eta: Vec<f64>,
    q_const: Vec<f64>,
    g_tree: KdTree,
    /// Euclidean search radii of the f–f and f–g pairs (∞ when nothing is truncated)
    r_ff: f64,
    r_fg: f64,
    /// λ⟨g, g⟩ (truncated by the same rule when tol > 0)
    gg: f64,
}

/// Reusable buffers of [`LocalCost::eval_into`].
#[derive(Debug, Clone, Default)]
pub struct LocalWork {
    tree: KdTree,
    cand: Vec<usize>,
    stack: Vec<usize>,
    inv: Vec<f64>,
    fac: Vec<f64>,
    s: Vec<f64>,
    blk: Vec<f64>,
}

impl LocalCost {
    /// Prepare `D(f, g) = λ L2²(f, g) + α·quadratic` with relative truncation `tol ≥ 0`
    /// (0 keeps every pair).
    pub fn new(
        f: &GaussianMixture,
        g: &GaussianMixture,
        alpha: f64,
        l2_weight: f64,
        tol: f64,
    ) -> Result<Self> {
        Self::build(f, g, alpha, l2_weight, tol)
    }

    fn build(
        f: &GaussianMixture,
        g: &GaussianMixture,
        alpha: f64,
        l2_weight: f64,
        tol: f64,
    ) -> Result<Self> {
        if !alpha.is_finite() || alpha < 0.0 {
            return Err(invalid("alpha", "must be finite and >= 0"));
        }
        if !l2_weight.is_finite() || l2_weight < 0.0 {
            return Err(invalid("l2_weight", "must be finite and >= 0"));
        }
        if !tol.is_finite() || tol < 0.0 {
            return Err(invalid("tol", "must be finite and >= 0"));
        }
        let d = f.dim();
        if g.dim() != d {
            return Err(shape_err(
                "g",
                alloc::format!("a mixture of dimension {d} (that of f)"),
                alloc::format!("dimension {}", g.dim()),
            ));
        }
        if f.n_components() > u32::MAX as usize - 1 || g.n_components() > u32::MAX as usize - 1 {
            return Err(invalid("f, g", "more than 2³² − 2 components"));
        }
        let (jf, jg, dd) = (f.n_components(), g.n_components(), d * d);
        let lam = l2_weight;
        let mut work = vec![0.0; dd];
        let mut inv = vec![0.0; dd];
        let f_eq = f.has_equal_covariances();
        let g_eq = g.has_equal_covariances();
        // own terms σ_a (one factorization when f's covariances are equal)
        let mut sigma = vec![0.0; jf];
        let mut ff = None;
        for a in 0..jf {
            let ln0 = if f_eq && a > 0 {
                ff.as_ref().map_or(0.0, |v: &(Vec<f64>, f64)| v.1)
            } else {
                let ln0 = factor(f.cov(a), f.cov(a), d, &mut inv, &mut work)?;
                if f_eq {
                    ff = Some((inv.clone(), ln0));
                }
                ln0
            };
            sigma[a] = lam * f.weights()[a] * f.weights()[a] * exp(ln0);
        }
        // f–g factors per g component when f's covariances are equal
        let (mut fg_inv, mut fg_ln) = (Vec::new(), Vec::new());
        if f_eq && jf > 0 {
            crate::budget::check_f64s(
                crate::budget::count(&[jg, dd + 1], "covs (f–g factors)")?,
                "covs (f–g factors)",
            )?;
            fg_inv.reserve(jg * dd);
            for j in 0..jg {
                if g_eq && j > 0 {
                    fg_inv.extend_from_within(..dd);
                    fg_ln.push(fg_ln[0]);
                } else {
                    fg_ln.push(factor(f.cov(0), g.cov(j), d, &mut inv, &mut work)?);
                    fg_inv.extend_from_slice(&inv);
                }
            }
        }
        // the quadratic term per agent
        let gw = g.weights();
        let (mut q_center, mut q_lam, mut q_eta, mut q_const) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut add_quad =
            |targets: core::ops::Range<usize>, a: usize, centre: &[f64]| -> Result<()> {
                let mut lmat = vec![0.0; dd];
                let mut eta = vec![0.0; d];
                let mut kappa = 0.0;
                let mut bj = vec![0.0; d];
                let mut sb = vec![0.0; d];
                for j in targets {
                    let (sinv, ln0): (&[f64], f64) = if f_eq {
                        (&fg_inv[j * dd..(j + 1) * dd], fg_ln[j])
                    } else {
                        let ln0 = factor(f.cov(a), g.cov(j), d, &mut inv, &mut work)?;
                        (&inv[..], ln0)
                    };
                    let w = gw[j];
                    for k in 0..d {
                        bj[k] = g.mean(j)[k] - centre[k];
                    }
                    matvec::<0>(sinv, &bj, &mut sb, d);
                    for k in 0..dd {
                        lmat[k] += w * sinv[k];
                    }
                    for k in 0..d {
                        eta[k] += w * sb[k];
                    }
                    // −ln N(0; 0, S) = ½ ln det 2πS
                    kappa += 0.5 * w * (dot::<0>(&bj, &sb, d) - 2.0 * ln0);
                }
                q_center.extend_from_slice(centre);
                q_lam.extend_from_slice(&lmat);
                q_eta.extend_from_slice(&eta);
                q_const.push(kappa);
                Ok(())
            };
        let wsum: f64 = gw.iter().sum();
        let mut c = vec![0.0; d];
        if wsum > 0.0 {
            for j in 0..jg {
                for k in 0..d {
                    c[k] += gw[j] * g.mean(j)[k];
                }
            }
            for v in c.iter_mut() {
                *v /= wsum;
            }
        }
        if f_eq {
            if jf > 0 {
                add_quad(0..jg, 0, &c)?;
            }
        } else {
            for a in 0..jf {
                add_quad(0..jg, a, &c)?;
            }
        }
        // ⟨g, g⟩
        let mut sigma_g = vec![0.0; jg];
        let mut gfac_inv = Vec::new();
        let mut gfac_ln = 0.0;
        for b in 0..jg {
            let ln0 = if g_eq && b > 0 {
                gfac_ln
            } else {
                let ln0 = factor(g.cov(b), g.cov(b), d, &mut inv, &mut work)?;
                if g_eq {
                    gfac_inv = inv.clone();
                    gfac_ln = ln0;
                }
                ln0
            };
            sigma_g[b] = gw[b] * gw[b] * exp(ln0);
        }
        let g_tree = KdTree::new(g.means(), d, &[]);
        let j_all = (jf + jg) as f64;
        let pos_min = |w: &[f64]| {
            w.iter()
                .filter(|&&v| v > 0.0)
                .fold(f64::INFINITY, |a, &b| a.min(b))
        };
        let wmax = |w: &[f64]| w.iter().fold(0.0_f64, |a, &b| a.max(b));
        let lmax_f = (0..jf)
            .map(|a| lambda_max_bound(f.cov(a), d))
            .fold(0.0, f64::max);
        let lmax_g = (0..jg)
            .map(|b| lambda_max_bound(g.cov(b), d))
            .fold(0.0, f64::max);
        let half_d = libm::pow(2.0, 0.5 * d as f64);
        let (mut r_ff, mut r_fg) = (f64::INFINITY, f64::INFINITY);
        let gg;
        if tol > 0.0 {
            // f–f: c/θ ≤ 2J·w_max/w_min (× 2^{d/2} unless the covariances are equal)
            let ratio = wmax(f.weights()) / pos_min(f.weights());
            let k_ff = 2.0 * j_all * ratio * if f_eq { 1.0 } else { half_d };
            // (an empty f has "equal covariances" and no covariance to read)
            let lmax = if f_eq && jf > 0 {
                lambda_max_bound(
                    &{
                        let mut s = f.cov(0).to_vec();
                        s.iter_mut().for_each(|v| *v *= 2.0);
                        s
                    },
                    d,
                )
            } else {
                2.0 * lmax_f
            };
            r_ff = if ratio.is_finite() {
                crate::math::sqrt(psi_cutoff(tol / k_ff) * lmax)
            } else {
                0.0
            };
            // f–g: c/θ = 2J (w_gb / w_a) N(0;0,S_ab)/N(0;0,2P_a)
            let wf_min = pos_min(f.weights());
            let k_fg = if f_eq && jf > 0 {
                let ln_ff = ff.as_ref().map_or(0.0, |v| v.1);
                (0..jg)
                    .map(|j| 2.0 * j_all * gw[j] * exp(fg_ln[j] - ln_ff) / wf_min)
                    .fold(0.0, f64::max)
            } else {
                2.0 * j_all * half_d * wmax(gw) / wf_min
            };
            let lmax_fg = if f_eq && jf > 0 {
                (0..jg)
                    .map(|j| {
                        let s: Vec<f64> =
                            f.cov(0).iter().zip(g.cov(j)).map(|(a, b)| a + b).collect();
                        lambda_max_bound(&s, d)
                    })
                    .fold(0.0, f64::max)
            } else {
                lmax_f + lmax_g
            };
            r_fg = if k_fg.is_finite() && k_fg > 0.0 {
                crate::math::sqrt(psi_cutoff(tol / k_fg) * lmax_fg)
            } else {
                0.0
            };
            gg = lam * truncated_self_inner(g, &sigma_g, tol, g_eq, &gfac_inv, gfac_ln, &g_tree)?;
        } else {
            gg = lam * self_inner(g)?.value;
        }
        Ok(Self {
            d,
            alpha,
            l2: lam,
            tol,
            fw: f.weights().to_vec(),
            fc: if f_eq { Vec::new() } else { f.covs().to_vec() },
            gw: gw.to_vec(),
            gm: g.means().to_vec(),
            gc: if f_eq { Vec::new() } else { g.covs().to_vec() },
            sigma,
            ff,
            fg_inv,
            fg_ln,
            q_center,
            q_lam,
            q_eta,
            q_const,
            g_tree,
            r_ff,
            r_fg,
            gg,
        })
    }

    /// State dimension d.
    pub fn dim(&self) -> usize {
        self.d
    }
    /// Number of components of f (J_f).
    pub fn n_f(&self) -> usize {
        self.fw.len()
    }
    /// The truncation tolerance.
    pub fn tol(&self) -> f64 {
        self.tol
    }
    /// The Euclidean search radii (f–f, f–g) of the neighbour queries (∞: every pair).
    pub fn search_radii(&self) -> (f64, f64) {
        (self.r_ff, self.r_fg)
    }

    /// Evaluate at `f_means` (J_f·d): returns the value; writes the gradient into `grad` (J_f·d)
    /// when `deriv ≥ Gradient` and the block Hessian into `hess` when `deriv = Hessian`.
    pub fn eval_into(
        &self,
        f_means: &[f64],
        deriv: Derivatives,
        grad: &mut [f64],
        hess: Option<&mut BlockHessian>,
        work: &mut LocalWork,
    ) -> Result<f64> {
        let (d, dd, jf, jg) = (self.d, self.d * self.d, self.fw.len(), self.gw.len());
        let n = jf * d;
        if f_means.len() != n {
            return Err(shape_err(
                "f.means",
                alloc::format!("({jf}, {d})"),
                alloc::format!("{} values", f_means.len()),
            ));
        }
        check_finite("f.means", f_means)?;
        let want_g = deriv >= Derivatives::Gradient;
        let mut hess = if deriv >= Derivatives::Hessian {
            hess
        } else {
            None
        };
        if want_g && grad.len() != n {
            return Err(shape_err(
                "grad",
                alloc::format!("{n} values"),
                alloc::format!("{}", grad.len()),
            ));
        }
        if want_g {
            grad.fill(0.0);
        }
        if let Some(h) = hess.as_deref_mut() {
            h.reset(jf, d);
        }
        work.inv.resize(dd, 0.0);
        work.fac.resize(dd, 0.0);
        work.s.resize(2 * d, 0.0);
        work.blk.resize(dd, 0.0);
        let LocalWork {
            tree,
            cand,
            stack,
            inv,
            fac,
            s,
            blk,
        } = work;
        let (s, y) = s.split_at_mut(d);
        let lam = self.l2;
        let j_all = (jf + jg) as f64;
        let mut value = self.gg;
        // own terms and the quadratic term, per agent
        for a in 0..jf {
            value += self.sigma[a];
            if self.alpha == 0.0 {
                continue;
            }
            let q = if self.q_const.len() == 1 { 0 } else { a };
            let c = &self.q_center[q * d..(q + 1) * d];
            let lm = &self.q_lam[q * dd..(q + 1) * dd];
            let eta = &self.q_eta[q * d..(q + 1) * d];
            let ma = &f_means[a * d..(a + 1) * d];
            for k in 0..d {
                y[k] = ma[k] - c[k];
            }
            matvec::<0>(lm, y, s, d);
            let aw = self.alpha * self.fw[a];
            value += aw * (0.5 * dot::<0>(y, s, d) - dot::<0>(y, eta, d) + self.q_const[q]);
            if want_g {
                for k in 0..d {
                    grad[a * d + k] += aw * (s[k] - eta[k]);
                }
            }
            if let Some(h) = hess.as_deref_mut() {
                for k in 0..dd {
                    h.diag[a * dd + k] += aw * lm[k];
                }
            }
        }
        if lam == 0.0 {
            return Ok(value);
        }
        let truncate = self.tol > 0.0;
        // f–f pairs
        if jf > 1 {
            if truncate {
                tree.rebuild(f_means, d, &[]);
            }
            for a in 0..jf {
                if a % 256 == 0 {
                    crate::budget::checkpoint()?;
                }
                cand.clear();
                if truncate {
                    tree.within(&f_means[a * d..(a + 1) * d], self.r_ff, cand, stack);
                    cand.retain(|&b| b > a);
                    cand.sort_unstable();
                } else {
                    cand.extend(a + 1..jf);
                }
                for &b in cand.iter() {
                    let (sinv, ln0): (&[f64], f64) = match &self.ff {
                        Some((v, l)) => (v, *l),
                        None => {
                            let l = factor(
                                &self.fc[a * dd..(a + 1) * dd],
                                &self.fc[b * dd..(b + 1) * dd],
                                d,
                                inv,
                                fac,
                            )?;
                            (&inv[..], l)
                        }
                    };
                    for k in 0..d {
                        y[k] = f_means[a * d + k] - f_means[b * d + k];
                    }
                    matvec::<0>(sinv, y, s, d);
                    let r2 = dot::<0>(y, s, d);
                    let c = 2.0 * lam * self.fw[a] * self.fw[b] * exp(ln0);
                    if truncate
                        && c * psi(r2) <= self.tol * self.sigma[a].min(self.sigma[b]) / j_all
                    {
                        continue;
                    }
                    let v = c * exp(-0.5 * r2);
                    value += v;
                    if want_g {
                        for k in 0..d {
                            grad[a * d + k] -= v * s[k];
                            grad[b * d + k] += v * s[k];
                        }
                    }
                    if let Some(h) = hess.as_deref_mut() {
                        for r in 0..d {
                            for k in 0..d {
                                blk[r * d + k] = v * (s[r] * s[k] - sinv[r * d + k]);
                            }
                        }
                        for k in 0..dd {
                            h.diag[a * dd + k] += blk[k];
                            h.diag[b * dd + k] += blk[k];
                        }
                        // (fallible growth: the pair count is known only as the pairs are found)
                        let bytes = (h.blocks.len() + dd) * 8;
                        let oom = |_| Error::OutOfMemory {
                            what: "the block Hessian's pair blocks (the kept f–f pairs)".into(),
                            bytes,
                        };
                        h.blocks.try_reserve(dd).map_err(oom)?;
                        h.pairs.try_reserve(1).map_err(oom)?;
                        h.pairs.push([a as u32, b as u32]);
                        h.blocks.extend(blk.iter().map(|v| -v));
                    }
                }
            }
        }
        // f–g pairs
        for a in 0..jf {
            if a % 256 == 0 {
                crate::budget::checkpoint()?;
            }
            cand.clear();
            if truncate {
                self.g_tree
                    .within(&f_means[a * d..(a + 1) * d], self.r_fg, cand, stack);
                cand.sort_unstable();
            } else {
                cand.extend(0..jg);
            }
            for &j in cand.iter() {
                let (sinv, ln0): (&[f64], f64) = if self.fc.is_empty() {
                    (&self.fg_inv[j * dd..(j + 1) * dd], self.fg_ln[j])
                } else {
                    let l = factor(
                        &self.fc[a * dd..(a + 1) * dd],
                        &self.gc[j * dd..(j + 1) * dd],
                        d,
                        inv,
                        fac,
                    )?;
                    (&inv[..], l)
                };
                for k in 0..d {
                    y[k] = f_means[a * d + k] - self.gm[j * d + k];
                }
                matvec::<0>(sinv, y, s, d);
                let r2 = dot::<0>(y, s, d);
                let c = 2.0 * lam * self.fw[a] * self.gw[j] * exp(ln0);
                if truncate && c * psi(r2) <= self.tol * self.sigma[a] / j_all {
                    continue;
                }
                let v = c * exp(-0.5 * r2);
                value -= v;
                if want_g {
                    for k in 0..d {
                        grad[a * d + k] += v * s[k];
                    }
                }
                if let Some(h) = hess.as_deref_mut() {
                    for r in 0..d {
                        for k in 0..d {
                            h.diag[a * dd + r * d + k] -= v * (s[r] * s[k] - sinv[r * d + k]);
                        }
                    }
                }
            }
        }
        Ok(value)
    }
}

/// `⟨g, g⟩` with the g–g pairs truncated by the rule of the module documentation (over J_g).
fn truncated_self_inner(
    g: &GaussianMixture,
    sigma_g: &[f64],
    tol: f64,
    g_eq: bool,
    g_inv: &[f64],
    g_ln: f64,
    tree: &KdTree,
) -> Result<f64> {
    let (d, jg) = (g.dim(), g.n_components());
    let dd = d * d;
    let w = g.weights();
    let jn = jg as f64;
    let pos_min = w
        .iter()
        .filter(|&&v| v > 0.0)
        .fold(f64::INFINITY, |a, &b| a.min(b));
    let wmax = w.iter().fold(0.0_f64, |a, &b| a.max(b));
    let ratio = wmax / pos_min;
    let mut total: f64 = sigma_g.iter().sum();
    if jg < 2 || !ratio.is_finite() {
        return Ok(total);
    }
    let k = 2.0
        * jn
        * ratio
        * if g_eq {
            1.0
        } else {
            libm::pow(2.0, 0.5 * d as f64)
        };
    let lmax = if g_eq {
        2.0 * lambda_max_bound(g.cov(0), d)
    } else {
        2.0 * (0..jg)
            .map(|b| lambda_max_bound(g.cov(b), d))
            .fold(0.0, f64::max)
    };
    let radius = crate::math::sqrt(psi_cutoff(tol / k) * lmax);
    let (mut cand, mut stack) = (Vec::new(), Vec::new());
    let (mut inv, mut work) = (vec![0.0; dd], vec![0.0; dd]);
    let (mut y, mut s) = (vec![0.0; d], vec![0.0; d]);
    for a in 0..jg {
        if a % 256 == 0 {
            crate::budget::checkpoint()?;
        }
        cand.clear();
        tree.within(g.mean(a), radius, &mut cand, &mut stack);
        cand.retain(|&b| b > a);
        cand.sort_unstable();
        for &b in &cand {
            let ln0 = if g_eq {
                inv.copy_from_slice(g_inv);
                g_ln
            } else {
                factor(g.cov(a), g.cov(b), d, &mut inv, &mut work)?
            };
            for kk in 0..d {
                y[kk] = g.mean(a)[kk] - g.mean(b)[kk];
            }
            matvec::<0>(&inv, &y, &mut s, d);
            let r2 = dot::<0>(&y, &s, d);
            let c = 2.0 * w[a] * w[b] * exp(ln0);
            if c * psi(r2) <= tol * sigma_g[a].min(sigma_g[b]) / jn {
                continue;
            }
            total += c * exp(-0.5 * r2);
        }
    }
    Ok(total)
}
