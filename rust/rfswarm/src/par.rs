//! Parallel maps of the core and every parallel threshold, as named constants.
//!
//! A parallel region first has to wake rayon's sleeping workers, about 100 µs on a 2-vCPU VM, so
//! each kernel splits its work only when the region is long enough to repay that: every kernel
//! measures its work in its own unit (flops, pair evaluations, factorizations) against one of the
//! constants below. Work is split by rows, chunks or measurements and reduced in order, so every
//! kernel returns the same bits whatever the number of threads. Without the `parallel` feature no
//! size goes parallel and nothing here touches rayon.

use alloc::vec::Vec;

/// GM-PHD kernels (prediction, gating, normalization), in ≈ flops (≈ 0.7 ns per unit). Regions of a
/// few milliseconds still lost on two threads (a threshold of 256 units made the N = 1000 scan 40 %
/// slower, 2·10⁶ units left the gated N = 5000 scan 10 % slower), so only regions of about 5 ms are
/// split: the ungated scan at N = 1000 then runs 1.65× faster on two threads.
pub const PHD_MIN_WORK: usize = 1 << 23;

/// RFS cost: pair evaluations (×4 with the Hessian). Calls of about a millisecond or more are
/// split: N = 100 with the Hessian is, N = 50 or any value-only call at N ≤ 100 is not.
pub const COST_MIN_PAIRS: usize = 1 << 15;

/// RFS cost preparation: covariance-pair factorizations (a 6×6 factorization and inverse is
/// about 150 ns, so ≳ 1 ms of them).
pub const FACTOR_MIN_PAIRS: usize = 8192;

/// Localized LQR design and probing, in ≈ flops: split only past about 5 ms of work.
pub const LOCAL_MIN_WORK: usize = 1 << 23;

/// Threads a parallel region may use (1 without the `parallel` feature).
pub fn threads() -> usize {
    #[cfg(feature = "parallel")]
    {
        rayon::current_num_threads()
    }
    #[cfg(not(feature = "parallel"))]
    {
        1
    }
}

/// Components per parallel task of the chunked GM-PHD kernels.
pub const CHUNK: usize = 64;

/// Whether a region of `work` units, against the threshold `min_work`, runs on several threads:
/// only with the `parallel` feature, more than one thread, and `work ≥ min_work`.
#[inline]
pub fn parallel(work: usize, min_work: usize) -> bool {
    #[cfg(feature = "parallel")]
    {
        work >= min_work && rayon::current_num_threads() > 1
    }
    #[cfg(not(feature = "parallel"))]
    {
        let _ = (work, min_work);
        false
    }
}

/// Map `f` over `0..n`, in parallel (order preserved) when [`parallel`]`(work, min_work)`.
pub fn par_map<T: Send, F: Fn(usize) -> T + Sync + Send>(
    n: usize,
    work: usize,
    min_work: usize,
    f: F,
) -> Vec<T> {
    #[cfg(feature = "parallel")]
    if n > 1 && parallel(work, min_work) {
        use rayon::prelude::*;
        return (0..n).into_par_iter().map(f).collect();
    }
    let _ = (work, min_work);
    (0..n).map(f).collect()
}

/// [`par_map`] over mutable items: `f(index, item)`.
pub fn par_map_mut<I: Send, T: Send, F: Fn(usize, &mut I) -> T + Sync + Send>(
    items: &mut [I],
    work: usize,
    min_work: usize,
    f: F,
) -> Vec<T> {
    #[cfg(feature = "parallel")]
    if items.len() > 1 && parallel(work, min_work) {
        use rayon::prelude::*;
        return items
            .par_iter_mut()
            .enumerate()
            .map(|(l, x)| f(l, x))
            .collect();
    }
    let _ = (work, min_work);
    items.iter_mut().enumerate().map(|(l, x)| f(l, x)).collect()
}

/// Run `f(first_item, a_chunk, b_chunk)` over chunks of [`CHUNK`] items of two per-item arrays
/// (`la`, `lb` values per item), in parallel when [`parallel`]`(work, PHD_MIN_WORK)`; stops at the
/// first error (the lowest chunk's, sequentially).
pub fn for_chunks2<E: Send, F>(
    a: &mut [f64],
    la: usize,
    b: &mut [f64],
    lb: usize,
    work: usize,
    f: F,
) -> Result<(), E>
where
    F: Fn(usize, &mut [f64], &mut [f64]) -> Result<(), E> + Sync + Send,
{
    let (ca, cb) = (CHUNK * la.max(1), CHUNK * lb.max(1));
    #[cfg(feature = "parallel")]
    if parallel(work, PHD_MIN_WORK) {
        use rayon::prelude::*;
        return a
            .par_chunks_mut(ca)
            .zip(b.par_chunks_mut(cb))
            .enumerate()
            .try_for_each(|(c, (x, y))| f(c * CHUNK, x, y));
    }
    let _ = work;
    for (c, (x, y)) in a.chunks_mut(ca).zip(b.chunks_mut(cb)).enumerate() {
        f(c * CHUNK, x, y)?;
    }
    Ok(())
}

/// [`for_chunks2`] over one per-item array.
pub fn for_chunks1<E: Send, F>(a: &mut [f64], la: usize, work: usize, f: F) -> Result<(), E>
where
    F: Fn(usize, &mut [f64]) -> Result<(), E> + Sync + Send,
{
    let ca = CHUNK * la.max(1);
    #[cfg(feature = "parallel")]
    if parallel(work, PHD_MIN_WORK) {
        use rayon::prelude::*;
        return a
            .par_chunks_mut(ca)
            .enumerate()
            .try_for_each(|(c, x)| f(c * CHUNK, x));
    }
    let _ = work;
    for (c, x) in a.chunks_mut(ca).enumerate() {
        f(c * CHUNK, x)?;
    }
    Ok(())
}
