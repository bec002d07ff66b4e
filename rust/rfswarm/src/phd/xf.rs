//! Extended-range floating point for the CPHD's cardinality sums.
//!
//! The CPHD update multiplies elementary symmetric functions of hundreds of measurement terms
//! (each up to the surveillance volume, 10⁹ and more) with falling factorials of the cardinality
//! and powers of the missed-detection probability: the terms span thousands of decades, far
//! outside f64. An [`Xf`] is `m · 2^e` with an f64 mantissa `m` (`|m|` in [½, 1), or 0) and an
//! i64 exponent: the same 53-bit relative precision as f64 with an exponent that cannot overflow,
//! at a few integer operations per product or sum (no `exp`/`ln` as a log-domain sum would need).

use crate::math::{exp, floor, ln};
use core::f64::consts::LN_2;

/// `m · 2^e` with `m` = 0 or `|m|` in [2⁻⁶⁴, 2⁶⁴]: the mantissa is renormalized (to [½, 1))
/// only when a product or sum leaves that window, a two-comparison test instead of the bit
/// manipulation on every operation. Compare values, not fields (`lt`, `is_zero`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Xf {
    m: f64,
    e: i64,
}

const EXP_MASK: u64 = 0x7ff << 52;
/// 2⁶⁴, to lift a subnormal mantissa into the normal range; the mantissa window's top.
const TWO_64: f64 = 18_446_744_073_709_551_616.0;
const WINDOW_HI: f64 = TWO_64;
const WINDOW_LO: f64 = 1.0 / TWO_64;
/// Exponent gap beyond which the smaller addend is below half an ulp of the larger, whatever
/// their mantissas in the window (2⁶⁴ · 2⁶⁴ · 2⁵⁴ < 2²⁰⁰).
const NEGLIGIBLE_GAP: i64 = 200;

/// 2^k for k in [−1022, 1023] (exact, from the bits).
#[inline(always)]
fn pow2(k: i64) -> f64 {
    debug_assert!((-1022..=1023).contains(&k));
    f64::from_bits(((k + 1023) as u64) << 52)
}

impl Xf {
    pub(crate) const ZERO: Self = Self { m: 0.0, e: 0 };
    pub(crate) const ONE: Self = Self { m: 0.5, e: 1 };

    /// `m · 2^e`, renormalized only outside the mantissa window.
    #[inline(always)]
    fn lazy(m: f64, e: i64) -> Self {
        let a = m.abs();
        if (WINDOW_LO..=WINDOW_HI).contains(&a) {
            Self { m, e }
        } else {
            Self::norm(m, e)
        }
    }

    #[inline(always)]
    fn norm(m: f64, e: i64) -> Self {
        if m == 0.0 || !m.is_finite() {
            return if m == 0.0 { Self::ZERO } else { Self { m, e } };
        }
        let bits = m.to_bits();
        let ex = ((bits >> 52) & 0x7ff) as i64;
        if ex == 0 {
            return Self::norm(m * TWO_64, e - 64);
        }
        Self {
            m: f64::from_bits((bits & !EXP_MASK) | (1022u64 << 52)),
            e: e + ex - 1022,
        }
    }

    /// The value of an f64.
    #[inline]
    pub(crate) fn from_f64(x: f64) -> Self {
        Self::norm(x, 0)
    }

    /// `exp(l)` (`l = −∞`: zero).
    #[inline]
    pub(crate) fn from_ln(l: f64) -> Self {
        if l == f64::NEG_INFINITY {
            return Self::ZERO;
        }
        let k = floor(l / LN_2);
        Self::norm(exp(l - k * LN_2), k as i64)
    }

    /// Natural logarithm (−∞ for zero; NaN for a negative value).
    #[inline]
    pub(crate) fn ln(self) -> f64 {
        if self.m == 0.0 {
            f64::NEG_INFINITY
        } else {
            ln(self.m) + self.e as f64 * LN_2
        }
    }

    /// The nearest f64 (±∞ beyond its range, 0 below it).
    pub(crate) fn to_f64(self) -> f64 {
        let s = Self::norm(self.m, self.e);
        if s.m == 0.0 {
            return 0.0;
        }
        if s.e > 1100 {
            return s.m * f64::INFINITY;
        }
        if s.e < -1100 {
            return s.m * 0.0;
        }
        let h = s.e / 2;
        s.m * pow2(h) * pow2(s.e - h)
    }

    #[inline(always)]
    pub(crate) fn is_zero(self) -> bool {
        self.m == 0.0
    }

    #[inline(always)]
    pub(crate) fn is_negative(self) -> bool {
        self.m < 0.0
    }

    #[inline(always)]
    pub(crate) fn mul(self, o: Self) -> Self {
        Self::lazy(self.m * o.m, self.e + o.e)
    }

    #[inline(always)]
    pub(crate) fn div(self, o: Self) -> Self {
        Self::lazy(self.m / o.m, self.e - o.e)
    }

    #[inline(always)]
    pub(crate) fn add(self, o: Self) -> Self {
        if self.m == 0.0 {
            return o;
        }
        if o.m == 0.0 {
            return self;
        }
        let (hi, lo) = if self.e >= o.e { (self, o) } else { (o, self) };
        let d = hi.e - lo.e;
        if d > NEGLIGIBLE_GAP {
            // lo is below half an ulp of hi
            return hi;
        }
        Self::lazy(hi.m + lo.m * pow2(-d), hi.e)
    }

    #[inline(always)]
    pub(crate) fn sub(self, o: Self) -> Self {
        self.add(Self { m: -o.m, e: o.e })
    }

    /// `self / 2`.
    #[inline(always)]
    pub(crate) fn half(self) -> Self {
        Self {
            m: self.m,
            e: self.e - 1,
        }
    }

    /// `self < o`.
    #[inline(always)]
    pub(crate) fn lt(self, o: Self) -> bool {
        self.sub(o).is_negative()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_arithmetic() {
        for &x in &[1.0, 0.75, 3.5e-310, 1e300, -2.5, 1e-300, 123.456] {
            assert_eq!(Xf::from_f64(x).to_f64(), x);
        }
        let a = Xf::from_ln(2000.0);
        let b = Xf::from_ln(-1500.0);
        assert!((a.mul(b).ln() - 500.0).abs() < 1e-12);
        assert!((a.div(b).ln() - 3500.0).abs() < 1e-12);
        assert!((a.add(a).ln() - (2000.0 + LN_2)).abs() < 1e-12);
        assert_eq!(a.add(b), a);
        assert!(a.sub(a).is_zero());
        assert!(b.lt(a) && !a.lt(b));
        assert!(Xf::from_f64(0.1).add(Xf::from_f64(0.2)).to_f64() == 0.1 + 0.2);
        assert_eq!(Xf::from_f64(3.0).half().to_f64(), 1.5);
        assert_eq!(Xf::ONE.to_f64(), 1.0);
        assert_eq!(Xf::from_ln(f64::NEG_INFINITY), Xf::ZERO);
        assert_eq!(Xf::from_ln(-800.0).to_f64(), 0.0);
        assert_eq!(Xf::from_ln(800.0).to_f64(), f64::INFINITY);
    }
}
