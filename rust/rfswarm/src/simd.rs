//! CPU-feature detection and dispatch, written once for every kernel with a 256-bit build.
//!
//! A kernel is written once, generic over `const F: bool` (fused multiply-adds through [`madd`]
//! when `F`), and [`dispatch!`](crate::simd::dispatch) runs it either in a build compiled for AVX2
//! and FMA (`F = true`) or in the portable build (`F = false`). The AVX2 build is reached through
//! [`with_avx2_fma`], a `#[target_feature]` function into which the kernel (`#[inline(always)]`)
//! is inlined, so the whole kernel is compiled for the wider registers. Without `std` or off
//! x86-64 there is no runtime detection and the portable build runs. The two builds agree to
//! rounding (the fused multiply-adds), not bitwise; each build is deterministic.
//!
//! Two hot kernels, the equal-covariance RFS-cost row and the four-lane GM-PHD record builder,
//! keep a `#[target_feature]` entry of their own beside the portable call (`row_shared_avx2`,
//! `prepare4_avx2`) instead of `dispatch!`: through the closure the row measured 30 % slower
//! (the kernel is optimized before it is inlined into the wide entry), while the entry has the
//! kernel inlined into an AVX2 function from the start. Both use [`has_avx2_fma`] and [`madd`]
//! from here.

/// Whether the running CPU has AVX2 and FMA (checked once, then cached by `std`). Every x86-64 CPU
/// with AVX2 so far has FMA too; both are checked.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[inline]
pub(crate) fn has_avx2_fma() -> bool {
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
}

/// No runtime dispatch without `std` or off x86-64: the portable build of every kernel runs.
#[cfg(not(all(feature = "std", target_arch = "x86_64")))]
#[inline]
pub(crate) fn has_avx2_fma() -> bool {
    false
}

/// `a·b + c`: one fused multiply-add (one rounding) when `F`, which only the AVX2 builds of a
/// kernel pass (there `mul_add` is one instruction); otherwise a product and a sum. The portable
/// builds keep `F = false`: without the FMA unit `mul_add` is a libm call.
#[inline(always)]
pub(crate) fn madd<const F: bool>(a: f64, b: f64, c: f64) -> f64 {
    #[cfg(feature = "std")]
    if F {
        return a.mul_add(b, c);
    }
    a * b + c
}

/// Runs `f` in a build compiled for AVX2 and FMA. Only [`dispatch!`](crate::simd::dispatch)
/// calls it, after [`has_avx2_fma`] reported both features.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) fn with_avx2_fma<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// `dispatch!(wide, |F| kernel::<F>(...))`: evaluates the expression with the constant `F = true`
/// in the AVX2 + FMA build when `wide` is true and the CPU has both features, else with
/// `F = false` in the portable build. `dispatch!(wide, kernel(...))` does the same for a kernel
/// without fused multiply-adds (only the vector width differs between its builds).
macro_rules! dispatch {
    ($wide:expr, |$f:ident| $body:expr) => {{
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        let out = if $wide && $crate::simd::has_avx2_fma() {
            // SAFETY: the CPU reported AVX2 and FMA, the one requirement of `with_avx2_fma`.
            #[allow(unsafe_code)]
            unsafe {
                $crate::simd::with_avx2_fma(|| {
                    const $f: bool = true;
                    $body
                })
            }
        } else {
            const $f: bool = false;
            $body
        };
        #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
        let out = {
            let _ = $wide;
            const $f: bool = false;
            $body
        };
        out
    }};
    ($wide:expr, $body:expr) => {
        $crate::simd::dispatch!($wide, |_F| $body)
    };
}
pub(crate) use dispatch;
