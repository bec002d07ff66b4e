//! Resource policy of the entry points: memory checked before it is used, long calls stoppable.
//!
//! **Memory.** An entry point whose buffers grow with its input computes their size first and
//! calls [`check_alloc`]: sizes whose byte count overflows, or that the allocator cannot provide
//! now, are refused with [`Error::OutOfMemory`] instead of reaching an infallible allocation (which
//! aborts the process). Above [`PROBE_MIN`] the check is one probe allocation of the total,
//! released at once; only its first page is touched, so it costs microseconds whatever the size.
//! It does not reserve the memory: a process that loses memory to another between the probe and
//! the work can still fail, but a request that could never fit (a 115 GB Hessian, an
//! address-space limit) is refused.
//!
//! **Interruption.** A caller (the Python bindings: Ctrl-C) installs a check on its own thread with
//! [`with_interrupt_check`]; long computations call [`checkpoint`] between chunks of work on that
//! thread (never inside a parallel section), which runs the check at most every
//! [`CHECK_INTERVAL_MS`] milliseconds and returns [`Error::Interrupted`] when it asks to stop.
//! Without `std` (flight software) there is no hook and [`checkpoint`] always succeeds.

use crate::error::{Error, Result};

/// The bytes of `count` values of `T` as one `what` allocation, or [`Error::OutOfMemory`] when
/// the product overflows.
pub fn bytes_of<T>(count: usize, what: &str) -> Result<usize> {
    count
        .checked_mul(core::mem::size_of::<T>())
        .ok_or_else(|| oom(what, usize::MAX))
}

/// The product of `dims` (the element count of an array of that shape), or
/// [`Error::OutOfMemory`] naming `what` when it overflows.
pub fn count(dims: &[usize], what: &str) -> Result<usize> {
    dims.iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| oom(what, usize::MAX))
}

/// The sum of byte counts, or [`Error::OutOfMemory`] naming `what` when it overflows.
pub fn total(bytes: &[usize], what: &str) -> Result<usize> {
    bytes
        .iter()
        .try_fold(0usize, |acc, &b| acc.checked_add(b))
        .ok_or_else(|| oom(what, usize::MAX))
}

/// Requests up to this many bytes are not probed: a probe's allocation and release changes where
/// the allocator places the request that follows it (fresh pages instead of reused ones, which
/// made a 26 MB RFS-cost Hessian measurably slower), and a request this small is not the one
/// that exhausts memory.
pub const PROBE_MIN: usize = 64 << 20;

/// Refuse `what` unless `bytes` can be allocated now (see the module docs).
pub fn check_alloc(bytes: usize, what: &str) -> Result<()> {
    if bytes <= PROBE_MIN {
        return Ok(());
    }
    let layout = core::alloc::Layout::from_size_align(bytes, 64).map_err(|_| oom(what, bytes))?;
    // SAFETY: `layout` has a non-zero size; one byte of the block is written (so that the
    // optimizer cannot remove the allocation as unused) and the block is released at once.
    #[allow(unsafe_code)]
    unsafe {
        let p = alloc::alloc::alloc(layout);
        if p.is_null() {
            return Err(oom(what, bytes));
        }
        core::ptr::write_volatile(core::hint::black_box(p), 0);
        alloc::alloc::dealloc(p, layout);
    }
    Ok(())
}

/// [`check_alloc`] for `count` f64 values.
pub fn check_f64s(count: usize, what: &str) -> Result<()> {
    check_alloc(bytes_of::<f64>(count, what)?, what)
}

/// A vector of `len` copies of `value`, allocated fallibly ([`Error::OutOfMemory`] naming `what`).
pub fn try_vec<T: Clone>(len: usize, value: T, what: &str) -> Result<alloc::vec::Vec<T>> {
    let mut v = alloc::vec::Vec::new();
    v.try_reserve_exact(len)
        .map_err(|_| oom(what, len.saturating_mul(core::mem::size_of::<T>())))?;
    v.resize(len, value);
    Ok(v)
}

fn oom(what: &str, bytes: usize) -> Error {
    Error::OutOfMemory {
        what: what.into(),
        bytes,
    }
}

/// Work units (about one Gaussian pair each) per interruptible block of a long loop: tens of
/// milliseconds on one core, so that a stop request is seen within well under a second while the
/// per-block overhead (a checkpoint, a parallel fork) stays negligible.
pub const BLOCK_WORK: usize = 1 << 20;

/// Run `f` on consecutive ranges covering `0..n`, each of about [`BLOCK_WORK`] work units (`unit`
/// units per item, at least one item per range), in order, with a [`checkpoint`] before each.
pub fn blocks<E: From<Error>>(
    n: usize,
    unit: usize,
    mut f: impl FnMut(core::ops::Range<usize>) -> core::result::Result<(), E>,
) -> core::result::Result<(), E> {
    let per = (BLOCK_WORK / unit.max(1)).max(1);
    let mut i0 = 0;
    while i0 < n {
        checkpoint()?;
        let i1 = (i0 + per).min(n);
        f(i0..i1)?;
        i0 = i1;
    }
    Ok(())
}

/// The shortest time between two runs of the interrupt check (ms).
pub const CHECK_INTERVAL_MS: u64 = 50;

#[cfg(feature = "std")]
mod hook {
    use std::cell::{Cell, RefCell};
    use std::time::{Duration, Instant};

    type Check = dyn FnMut() -> bool;

    std::thread_local! {
        pub(super) static CHECK: RefCell<Option<Box<Check>>> = const { RefCell::new(None) };
        pub(super) static LAST: Cell<Option<Instant>> = const { Cell::new(None) };
    }

    pub(super) fn due() -> bool {
        let now = Instant::now();
        LAST.with(|l| match l.get() {
            Some(t) if now.duration_since(t) < Duration::from_millis(super::CHECK_INTERVAL_MS) => {
                false
            }
            _ => {
                l.set(Some(now));
                true
            }
        })
    }
}

/// Run `f` with `check` installed as this thread's interrupt check (restoring the previous one
/// after): [`checkpoint`] calls it, and a `true` stops the computation with
/// [`Error::Interrupted`].
#[cfg(feature = "std")]
pub fn with_interrupt_check<R>(check: impl FnMut() -> bool + 'static, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<Box<dyn FnMut() -> bool>>);
    impl Drop for Restore {
        fn drop(&mut self) {
            let prev = self.0.take();
            hook::CHECK.with(|c| *c.borrow_mut() = prev);
        }
    }
    let prev = hook::CHECK.with(|c| c.borrow_mut().replace(Box::new(check)));
    let _restore = Restore(prev);
    hook::LAST.with(|l| l.set(None));
    f()
}

/// Between two chunks of a long computation: [`Error::Interrupted`] when this thread's interrupt
/// check (see [`with_interrupt_check`]) asks to stop. Cheap when called often: the check runs at
/// most every [`CHECK_INTERVAL_MS`] ms.
#[inline]
pub fn checkpoint() -> Result<()> {
    #[cfg(feature = "std")]
    {
        let stop = hook::CHECK.with(|c| match c.try_borrow_mut() {
            Ok(mut c) => match c.as_mut() {
                Some(check) => hook::due() && check(),
                None => false,
            },
            // (a check that itself reached a checkpoint)
            Err(_) => false,
        });
        if stop {
            return Err(Error::Interrupted);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn impossible_sizes_are_refused() {
        assert!(matches!(
            count(&[usize::MAX, 2], "x"),
            Err(Error::OutOfMemory { .. })
        ));
        assert!(matches!(
            bytes_of::<f64>(usize::MAX / 4, "x"),
            Err(Error::OutOfMemory { .. })
        ));
        // more than any address space
        assert!(matches!(
            check_alloc(usize::MAX / 2, "hess"),
            Err(Error::OutOfMemory { .. })
        ));
        // past any address space the allocator can map (2⁵⁰ bytes)
        assert!(check_alloc(1 << 50, "huge").is_err());
        assert!(check_alloc(PROBE_MIN + 1, "probed").is_ok());
        assert!(try_vec(usize::MAX / 16, 0.0_f64, "v").is_err());
        assert_eq!(try_vec(3, 1.5_f64, "v").unwrap(), alloc::vec![1.5; 3]);
    }

    #[cfg(feature = "std")]
    #[test]
    fn checkpoint_stops_when_the_check_says_so() {
        assert!(checkpoint().is_ok());
        let r = with_interrupt_check(|| true, checkpoint);
        assert_eq!(r, Err(Error::Interrupted));
        // rate-limited: a second call within the interval does not run the check again
        let calls = std::rc::Rc::new(core::cell::Cell::new(0));
        let c2 = calls.clone();
        let r = with_interrupt_check(
            move || {
                c2.set(c2.get() + 1);
                false
            },
            || (checkpoint(), checkpoint()),
        );
        assert_eq!(r, (Ok(()), Ok(())));
        assert_eq!(calls.get(), 1);
        // the hook is removed afterwards
        assert!(checkpoint().is_ok());
    }
}
