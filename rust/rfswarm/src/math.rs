//! Scalar functions that work with and without `std`.
use crate::simd::madd;

#[cfg(feature = "std")]
#[inline(always)]
pub(crate) fn exp(x: f64) -> f64 {
    x.exp()
}
#[cfg(not(feature = "std"))]
#[inline(always)]
pub(crate) fn exp(x: f64) -> f64 {
    libm::exp(x)
}
#[cfg(feature = "std")]
#[inline(always)]
pub(crate) fn ln(x: f64) -> f64 {
    x.ln()
}
#[cfg(not(feature = "std"))]
#[inline(always)]
pub(crate) fn ln(x: f64) -> f64 {
    libm::log(x)
}
#[cfg(feature = "std")]
#[inline(always)]
pub(crate) fn sqrt(x: f64) -> f64 {
    x.sqrt()
}
#[cfg(not(feature = "std"))]
#[inline(always)]
pub(crate) fn sqrt(x: f64) -> f64 {
    libm::sqrt(x)
}
#[cfg(feature = "std")]
#[inline(always)]
pub(crate) fn sin_cos(x: f64) -> (f64, f64) {
    x.sin_cos()
}
#[cfg(not(feature = "std"))]
#[inline(always)]
pub(crate) fn sin_cos(x: f64) -> (f64, f64) {
    (libm::sin(x), libm::cos(x))
}

/// ln(2π)
pub(crate) const LN_2PI: f64 = 1.837_877_066_409_345_5;

#[cfg(feature = "std")]
#[inline(always)]
pub(crate) fn powf(x: f64, y: f64) -> f64 {
    x.powf(y)
}
#[cfg(not(feature = "std"))]
#[inline(always)]
pub(crate) fn powf(x: f64, y: f64) -> f64 {
    libm::pow(x, y)
}
#[cfg(feature = "std")]
#[inline(always)]
pub(crate) fn floor(x: f64) -> f64 {
    x.floor()
}
#[cfg(not(feature = "std"))]
#[inline(always)]
pub(crate) fn floor(x: f64) -> f64 {
    libm::floor(x)
}

/// `exp` of every entry of `xs`, in place, written so that the compiler vectorizes it (no calls,
/// no branches: Cody–Waite reduction `x = n ln 2 + r`, |r| ≤ ln 2 / 2, a degree-13 Taylor
/// polynomial for `e^r` (truncation < 5·10⁻¹⁸), and `2ⁿ` built from its bits).
///
/// Within 2 ulp of the correctly rounded `exp` for `x ∈ [−708, 709.7]`; `+∞` above 709.7 (where
/// `exp` is still finite up to 709.78, ≥ 1.65·10³⁰⁸) and `0` below −708 (where `exp` is below
/// 3.3·10⁻³⁰⁸, normal down to −708.4 and subnormal beyond); NaN stays NaN. The RFS cost's exponents
/// are log-densities far inside this range, and what falls outside changes sums by < 3.3·10⁻³⁰⁸.
/// The RFS cost evaluates one exponential per Gaussian pair, and a libm call per pair was a third
/// of its time.
#[inline(always)]
pub(crate) fn exp_in_place<const F: bool>(xs: &mut [f64]) {
    for x in xs.iter_mut() {
        *x = exp_branchless::<F>(*x);
    }
}

/// Natural logarithm of each element, branch-free so that a loop over it vectorizes, for
/// positive normal finite `x` (what callers pass: products of Cholesky pivots kept inside
/// [1e-150, 1e150]); anything else gives an unspecified finite or NaN value. Within a few ulp
/// of libm's `ln`: `x = 2ᵉ m` with `m ∈ [√½, √2)`, `ln m = 2 atanh(s)` with
/// `s = (m − 1)/(m + 1)`, `|s| ≤ 0.1716`, summed to s²³.
#[inline(always)]
pub(crate) fn ln_in_place<const F: bool>(xs: &mut [f64]) {
    for x in xs.iter_mut() {
        *x = ln_branchless::<F>(*x);
    }
}

#[inline(always)]
fn ln_branchless<const F: bool>(x: f64) -> f64 {
    const LN2: f64 = core::f64::consts::LN_2;
    let bits = x.to_bits();
    // exponent and mantissa m ∈ [1, 2)
    let e = ((bits >> 52) & 0x7ff) as i64 - 1023;
    let m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
    // fold m into [√½, √2)
    let big = m > core::f64::consts::SQRT_2;
    let m = if big { 0.5 * m } else { m };
    let e = (e + i64::from(big)) as f64;
    let s = (m - 1.0) / (m + 1.0);
    let z = s * s;
    // 2 atanh s = 2 s Σ z^k / (2k + 1), k = 0..11
    let mut p = 1.0 / 23.0;
    p = madd::<F>(p, z, 1.0 / 21.0);
    p = madd::<F>(p, z, 1.0 / 19.0);
    p = madd::<F>(p, z, 1.0 / 17.0);
    p = madd::<F>(p, z, 1.0 / 15.0);
    p = madd::<F>(p, z, 1.0 / 13.0);
    p = madd::<F>(p, z, 1.0 / 11.0);
    p = madd::<F>(p, z, 1.0 / 9.0);
    p = madd::<F>(p, z, 1.0 / 7.0);
    p = madd::<F>(p, z, 1.0 / 5.0);
    p = madd::<F>(p, z, 1.0 / 3.0);
    p = madd::<F>(p, z, 1.0);
    e * LN2 + 2.0 * s * p
}

#[inline(always)]
fn exp_branchless<const F: bool>(x: f64) -> f64 {
    const LOG2E: f64 = core::f64::consts::LOG2_E;
    // ln 2 split so that n·LN2_HI is exact for |n| < 2²⁰ (fdlibm's constants)
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
    // 1.5·2⁵²: adding it rounds to an integer held in the low mantissa bits
    const SHIFTER: f64 = 6_755_399_441_055_744.0;
    const LO: f64 = -708.0;
    const HI: f64 = 709.7;
    let xc = x.clamp(LO, HI);
    let t = xc * LOG2E + SHIFTER;
    let nf = t - SHIFTER;
    let r = (xc - nf * LN2_HI) - nf * LN2_LO;
    // e^r = Σ_{k ≤ 13} r^k / k!  (Horner)
    let mut p = 1.0 / 6_227_020_800.0;
    p = madd::<F>(p, r, 1.0 / 479_001_600.0);
    p = madd::<F>(p, r, 1.0 / 39_916_800.0);
    p = madd::<F>(p, r, 1.0 / 3_628_800.0);
    p = madd::<F>(p, r, 1.0 / 362_880.0);
    p = madd::<F>(p, r, 1.0 / 40_320.0);
    p = madd::<F>(p, r, 1.0 / 5_040.0);
    p = madd::<F>(p, r, 1.0 / 720.0);
    p = madd::<F>(p, r, 1.0 / 120.0);
    p = madd::<F>(p, r, 1.0 / 24.0);
    p = madd::<F>(p, r, 1.0 / 6.0);
    p = madd::<F>(p, r, 0.5);
    p = madd::<F>(p, r, 1.0);
    p = madd::<F>(p, r, 1.0);
    // n = round(x / ln 2) ∈ [−1021, 1024]; 2^(n−1) is a normal number over that whole range
    let n = (t.to_bits() as i64).wrapping_sub(SHIFTER.to_bits() as i64);
    let scale = f64::from_bits(((n + 1022) as u64) << 52);
    let y = (2.0 * p) * scale;
    let y = if x > HI { f64::INFINITY } else { y };
    let y = if x < LO { 0.0 } else { y };
    if x.is_nan() { x } else { y }
}

#[cfg(all(test, feature = "std"))]
mod tests {
    use super::{exp_in_place, ln_in_place};

    // both builds: products and sums (portable) and fused multiply-adds (AVX2 kernels)
    #[test]
    fn vector_ln_matches_libm() {
        ln_matches_libm::<false>();
        ln_matches_libm::<true>();
    }

    #[test]
    fn vector_exp_matches_libm() {
        exp_matches_libm::<false>();
        exp_matches_libm::<true>();
    }

    fn ln_matches_libm<const F: bool>() {
        // a geometric sweep over [1e-150, 1e150] plus values around 1 and the fold at √2
        let mut xs: Vec<f64> = (0..200_001)
            .map(|k| 10f64.powf(-150.0 + 300.0 * k as f64 / 200_000.0))
            .collect();
        let r2 = core::f64::consts::SQRT_2;
        xs.extend([
            1.0,
            1.0 + 1e-15,
            1.0 - 1e-15,
            r2,
            r2 * (1.0 + 1e-15),
            0.5 * r2,
            2.0,
            0.5,
        ]);
        let mut got = xs.clone();
        ln_in_place::<F>(&mut got);
        for (x, g) in xs.iter().zip(&got) {
            let w = x.ln();
            let err = (g - w).abs();
            // absolute near ln x = 0, else relative (a few ulp of the larger of |ln x| and 1)
            assert!(
                err <= 4.5e-16 * w.abs().max(1.0),
                "F = {F}: ln({x}) = {g}, libm {w}, err {err:e}"
            );
        }
    }

    fn exp_matches_libm<const F: bool>() {
        // a dense sweep of the whole finite range plus the edges
        let mut xs: Vec<f64> = (0..200_001)
            .map(|k| -708.0 + 1417.7 * k as f64 / 200_000.0)
            .collect();
        xs.extend([
            0.0,
            -0.0,
            1e-300,
            -1e-300,
            0.5 * core::f64::consts::LN_2,
            -0.5 * core::f64::consts::LN_2,
        ]);
        let want: Vec<f64> = xs.iter().map(|x| x.exp()).collect();
        let mut got = xs.clone();
        exp_in_place::<F>(&mut got);
        for ((x, g), w) in xs.iter().zip(&got).zip(&want) {
            let rel = ((g - w) / w).abs();
            assert!(
                rel <= 4.5e-16,
                "F = {F}: exp({x}) = {g}, libm {w}, rel {rel:e}"
            );
        }
        let mut edge = [
            -708.5,
            -1e4,
            709.8,
            1e4,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NAN,
        ];
        exp_in_place::<F>(&mut edge);
        assert_eq!(
            &edge[..6],
            &[0.0, 0.0, f64::INFINITY, f64::INFINITY, 0.0, f64::INFINITY]
        );
        assert!(edge[6].is_nan());
    }
}
