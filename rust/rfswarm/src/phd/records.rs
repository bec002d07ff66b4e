//! Update records: per component and scan, eta = H m, the factor of S, the gain and the updated covariance, all independent of z.

use super::*;

/// Per-component quantities of an update that do not depend on z, in two arrays:
/// `hot` (read in the component × measurement loop): `η = H m` (dz), `L⁻¹` with `S = L Lᵀ`
/// (dz², lower, row-major), `ln(p_d w) − ½ ln det S − ½ dz ln 2π` (−∞ when `p_d w = 0`) and the
/// Euclidean bound `sqrt(γ λ̄(S))·(1 + 10⁻⁶)` of the gate ellipsoid; `cold`: `K` (dx·dz) and
/// `P⁺` (dx²).
#[derive(Debug, Clone, Default)]
pub(super) struct Prepared {
    pub(super) dz: usize,
    pub(super) dx: usize,
    pub(super) hot: Vec<f64>,
    pub(super) cold: Vec<f64>,
}

/// The gate's Euclidean bound widened against rounding: `λ̄(S)` can equal `λ_max(S)` (a diagonal
/// `S`), and the computed Mahalanobis distance is only within about d·ε·κ(S) of the true one, so a
/// pair the exact gate accepts could otherwise fall a rounding outside the ball. The ball is only
/// a candidate search; the exact test decides.
pub(super) const GATE_WIDEN: f64 = 1.0 + 1e-6;

impl Prepared {
    #[inline(always)]
    pub(super) fn hot_len(dz: usize) -> usize {
        dz + dz * dz + 2
    }
    #[inline(always)]
    pub(super) fn cold_len(dx: usize, dz: usize) -> usize {
        dx * dz + dx * dx
    }
    #[inline(always)]
    pub(super) fn n(&self) -> usize {
        self.hot.len() / Self::hot_len(self.dz)
    }
    #[inline(always)]
    pub(super) fn hot(&self, i: usize) -> &[f64] {
        let l = Self::hot_len(self.dz);
        &self.hot[i * l..(i + 1) * l]
    }
    #[inline(always)]
    pub(super) fn eta(&self, i: usize) -> &[f64] {
        &self.hot(i)[..self.dz]
    }
    #[inline(always)]
    pub(super) fn lognorm(&self, i: usize) -> f64 {
        self.hot(i)[self.dz + self.dz * self.dz]
    }
    #[inline(always)]
    pub(super) fn reach(&self, i: usize) -> f64 {
        self.hot(i)[self.dz + self.dz * self.dz + 1]
    }
    #[inline(always)]
    pub(super) fn gain(&self, i: usize) -> &[f64] {
        let l = Self::cold_len(self.dx, self.dz);
        &self.cold[i * l..i * l + self.dx * self.dz]
    }
    #[inline(always)]
    pub(super) fn post(&self, i: usize) -> &[f64] {
        let l = Self::cold_len(self.dx, self.dz);
        &self.cold[i * l + self.dx * self.dz..(i + 1) * l]
    }
}

/// The observation matrix `H` (dz×dx) as the record builder reads it: the products with `H` that
/// the update records need, each an `#[inline(always)]` method so that the builder is compiled
/// once per structure.
pub(crate) trait Observation: Copy {
    /// `(H m)_a`.
    fn hm(self, m: &[f64], a: usize, dx: usize) -> f64;
    /// `(P Hᵀ)_{ab}`.
    fn pht(self, p: &[f64], a: usize, b: usize, dx: usize, dz: usize) -> f64;
    /// `(H P Hᵀ)_{ab}` from `P` and `pht = P Hᵀ` (dx×dz).
    fn hpht(self, p: &[f64], pht: &[f64], a: usize, b: usize, dx: usize, dz: usize) -> f64;
    /// `(H P)_{bc}`.
    fn hp(self, p: &[f64], b: usize, c: usize, dx: usize) -> f64;
    /// `(X Hᵀ)_{ab}`.
    fn xht(self, x: &[f64], a: usize, b: usize, dx: usize) -> f64;
}

/// A dense `H` (dz×dx, row-major): every product is a sum in index order.
#[derive(Clone, Copy)]
pub(crate) struct DenseH<'a>(pub(crate) &'a [f64]);

/// A selection `H`: row a is the unit row of column `sel[a]` (as for position measurements). Each
/// product of the dense form is then a sum with one term `1·x` and zeros, so reading `0 + x`
/// gives the same bits as [`DenseH`] with the same matrix (a Rust test checks it).
#[derive(Clone, Copy)]
pub(crate) struct SelectionH<'a>(pub(crate) &'a [usize]);

impl Observation for DenseH<'_> {
    #[inline(always)]
    fn hm(self, m: &[f64], a: usize, dx: usize) -> f64 {
        let mut v = 0.0;
        for c in 0..dx {
            v += self.0[a * dx + c] * m[c];
        }
        v
    }
    #[inline(always)]
    fn pht(self, p: &[f64], a: usize, b: usize, dx: usize, _dz: usize) -> f64 {
        let mut v = 0.0;
        for c in 0..dx {
            v += p[a * dx + c] * self.0[b * dx + c];
        }
        v
    }
    #[inline(always)]
    fn hpht(self, _p: &[f64], pht: &[f64], a: usize, b: usize, dx: usize, dz: usize) -> f64 {
        let mut v = 0.0;
        for c in 0..dx {
            v += self.0[a * dx + c] * pht[c * dz + b];
        }
        v
    }
    #[inline(always)]
    fn hp(self, p: &[f64], b: usize, c: usize, dx: usize) -> f64 {
        let mut v = 0.0;
        for k in 0..dx {
            v += self.0[b * dx + k] * p[k * dx + c];
        }
        v
    }
    #[inline(always)]
    fn xht(self, x: &[f64], a: usize, b: usize, dx: usize) -> f64 {
        let mut v = 0.0;
        for k in 0..dx {
            v += x[a * dx + k] * self.0[b * dx + k];
        }
        v
    }
}

impl Observation for SelectionH<'_> {
    #[inline(always)]
    fn hm(self, m: &[f64], a: usize, _dx: usize) -> f64 {
        0.0 + m[self.0[a]]
    }
    #[inline(always)]
    fn pht(self, p: &[f64], a: usize, b: usize, dx: usize, _dz: usize) -> f64 {
        // read as the gain reads it (a ±0 entry gives the same gain either way)
        p[a * dx + self.0[b]]
    }
    #[inline(always)]
    fn hpht(self, p: &[f64], _pht: &[f64], a: usize, b: usize, dx: usize, _dz: usize) -> f64 {
        0.0 + p[self.0[a] * dx + self.0[b]]
    }
    #[inline(always)]
    fn hp(self, p: &[f64], b: usize, c: usize, dx: usize) -> f64 {
        0.0 + p[self.0[b] * dx + c]
    }
    #[inline(always)]
    fn xht(self, x: &[f64], a: usize, b: usize, dx: usize) -> f64 {
        0.0 + x[a * dx + self.0[b]]
    }
}

/// Fill one component's hot and cold records for the observation matrix `h`. `sc` is scratch of
/// at least dx² + 4·dx·dz + dz² values (callers give 4·dx² + 3·dx·dz + 2·dz², which is more).
/// Returns false if `S` is not positive definite.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) fn prepare_one<const DX: usize, const DZ: usize>(
    h: impl Observation,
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
    let (r, m, p) = (&r[..dz * dz], &m[..dx], &p[..dx * dx]);
    let (pht, rest) = sc.split_at_mut(dx * dz);
    let (s, rest) = rest.split_at_mut(dz * dz);
    let (hp, rest) = rest.split_at_mut(dz * dx);
    let (x, rest) = rest.split_at_mut(dx * dx);
    let (xht, rest) = rest.split_at_mut(dx * dz);
    let (rkt, _) = rest.split_at_mut(dz * dx);
    let (eta, rest) = hot.split_at_mut(dz);
    let (linv, tail) = rest.split_at_mut(dz * dz);
    for a in 0..dz {
        eta[a] = h.hm(m, a, dx);
    }
    for a in 0..dx {
        for b in 0..dz {
            pht[a * dz + b] = h.pht(p, a, b, dx, dz);
        }
    }
    for a in 0..dz {
        for b in a..dz {
            let v = h.hpht(p, pht, a, b, dx, dz) + 0.5 * (r[a * dz + b] + r[b * dz + a]);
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
    // K = PHt S⁻¹ = PHt L⁻ᵀ L⁻¹ (S's storage, no longer needed, receives S⁻¹)
    let (gain, post) = cold.split_at_mut(dx * dz);
    gain_of::<DX, DZ>(|a, c| pht[a * dz + c], linv, s, gain, dx, dz);
    // Joseph form P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ, as X = P − K (H P) and
    // P⁺ = X − (X Hᵀ) Kᵀ + K (R Kᵀ), upper triangle mirrored (about 2/3 of the multiply-adds of
    // forming I − K H and two dense congruence products)
    for b in 0..dz {
        for c in 0..dx {
            hp[b * dx + c] = h.hp(p, b, c, dx);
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
            xht[a * dz + b] = h.xht(x, a, b, dx);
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
/// (dz² scratch) receives `S⁻¹ = L⁻ᵀ L⁻¹`, each entry `Σ_{t ≥ max(c, b)} L⁻¹_{tc} L⁻¹_{tb}` once.
#[inline(always)]
pub(super) fn gain_of<const DX: usize, const DZ: usize>(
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

/// Components per [`prepare4_sel`] call.
pub(super) const LANES: usize = 4;

/// What [`prepare4_sel`] reads: the model's selection H and R, four components' means,
/// covariances and weights·p_D, and the gate's γ.
#[derive(Clone, Copy)]
pub(super) struct Quad<'a> {
    pub(super) sel: &'a [usize],
    pub(super) r: &'a [f64],
    pub(super) m: [&'a [f64]; LANES],
    pub(super) p: [&'a [f64]; LANES],
    pub(super) wpd: [f64; LANES],
    pub(super) gamma: f64,
}

/// [`prepare_one`] with a [`SelectionH`] for four components at once, each value a vector of four lanes (one per
/// component), so that the 256-bit build computes the four records in vector registers: the
/// same operations in the same order as [`prepare_one`] (no fused multiply-adds), hence the
/// same bits (a Rust test checks it). `hot`/`cold` hold the four records one after the other.
/// `Err(l)`: lane l's `S` is not positive definite (the lowest lane failing at the earliest
/// Cholesky column, not necessarily the lowest failing lane: [`prepare_dims`] finds that one).
/// `DX`, `DZ` ≥ 1 and at most 6 and 3.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
pub(super) fn prepare4_sel<const DX: usize, const DZ: usize>(
    x: &Quad<'_>,
    hot: &mut [f64],
    cold: &mut [f64],
) -> core::result::Result<(), usize> {
    type V = [f64; LANES];
    const Z: V = [0.0; LANES];
    let Quad {
        sel,
        r,
        m,
        p,
        wpd,
        gamma,
    } = *x;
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
    // the Joseph form, as `prepare_one`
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

/// Four components' records by [`prepare4_sel`], in its 256-bit build when the CPU has AVX2
/// (the same operations: the same bits).
#[inline(always)]
pub(super) fn prepare4<const DX: usize, const DZ: usize>(
    x: &Quad<'_>,
    hot: &mut [f64],
    cold: &mut [f64],
) -> core::result::Result<(), usize> {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if crate::simd::has_avx2_fma() {
        // SAFETY: the CPU reported AVX2 and FMA, the one requirement of the target features
        #[allow(unsafe_code)]
        return unsafe { prepare4_avx2::<DX, DZ>(x, hot, cold) };
    }
    prepare4_sel::<DX, DZ>(x, hot, cold)
}

/// [`prepare4_sel`] compiled for AVX2: a `#[target_feature]` entry into which the kernel is
/// inlined from the start (see [`crate::simd`] for why this kernel does not go through
/// `dispatch!`).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2,fma")]
fn prepare4_avx2<const DX: usize, const DZ: usize>(
    x: &Quad<'_>,
    hot: &mut [f64],
    cold: &mut [f64],
) -> core::result::Result<(), usize> {
    prepare4_sel::<DX, DZ>(x, hot, cold)
}

pub(super) fn prepare_dims<const DX: usize, const DZ: usize>(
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
        let sc = crate::linalg::small::scratch(
            &mut buf,
            &mut heap,
            4 * dx * dx + 3 * dx * dz + 2 * dz * dz,
        );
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
                let quad = Quad {
                    sel,
                    r,
                    m: mq,
                    p: pq,
                    wpd: wq,
                    gamma,
                };
                let four = prepare4::<DX, DZ>(&quad, ho, co);
                if let Err(l) = four {
                    // the lanes stop at the first column where any of them fails, which need
                    // not be the lowest failing component: find that one, one by one
                    let bad = (0..LANES)
                        .find(|&k| {
                            !prepare_one::<DX, DZ>(
                                SelectionH(sel),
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
                Some(sel) => prepare_one::<DX, DZ>(
                    SelectionH(sel),
                    r,
                    mi,
                    pi,
                    pd * pw[i],
                    gamma,
                    ho,
                    co,
                    sc,
                    dx,
                    dz,
                ),
                None => prepare_one::<DX, DZ>(
                    DenseH(h),
                    r,
                    mi,
                    pi,
                    pd * pw[i],
                    gamma,
                    ho,
                    co,
                    sc,
                    dx,
                    dz,
                ),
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

pub(super) fn prepare(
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
