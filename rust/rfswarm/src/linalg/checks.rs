//! Argument checks and the Frobenius norm shared by the swarm-size solvers.

use super::*;

/// Refuse a solve whose workspace — about `mats` n×n real matrices (a complex one counts twice)
/// — cannot be allocated (see [`crate::budget`]): faer's constructors abort on a failed allocation.
pub(crate) fn check_workspace(arg: &str, mats: usize, n: usize) -> Result<()> {
    let what = alloc::format!("{arg} (solver workspace of about {mats} {n}×{n} matrices)");
    crate::budget::check_f64s(crate::budget::count(&[mats, n, n], &what)?, &what)
}

/// Frobenius norm by a plain sum of squares. faer's `norm_l2` is overflow-safe but recurses over
/// column pairs with a SIMD dispatch per call: on the 72×72 Gramians of the sparse-LQR path it
/// took two thirds of the whole path (measured). The plain sum falls back to it only when the
/// squares over- or underflow.
pub(crate) trait Fro {
    fn fro(&self) -> f64;
}

impl Fro for MatRef<'_, f64> {
    fn fro(&self) -> f64 {
        // eight independent accumulators over contiguous columns (one running sum is bound by
        // the latency of the addition)
        let mut acc = [0.0_f64; 8];
        let mut s = 0.0;
        for j in 0..self.ncols() {
            let col = self.col(j);
            match col.try_as_col_major() {
                Some(c) => {
                    let sl = c.as_slice();
                    let mut chunks = sl.chunks_exact(8);
                    for ch in &mut chunks {
                        for k in 0..8 {
                            acc[k] += ch[k] * ch[k];
                        }
                    }
                    for v in chunks.remainder() {
                        s += v * v;
                    }
                }
                None => {
                    for v in col.iter() {
                        s += v * v;
                    }
                }
            }
        }
        s += acc.iter().sum::<f64>();
        if s.is_finite() && s > 1e-280 {
            crate::math::sqrt(s)
        } else if s.is_nan() {
            f64::NAN
        } else {
            self.norm_l2()
        }
    }
}

impl Fro for Mat<f64> {
    fn fro(&self) -> f64 {
        self.as_ref().fro()
    }
}

/// Iteration cap of the sign-function and doubling iterations.
pub const MAX_ITER: usize = 100;

pub(super) fn check_square(arg: &str, a: MatRef<'_, f64>) -> Result<usize> {
    if a.nrows() != a.ncols() {
        return Err(shape_err(
            arg,
            "a square matrix",
            alloc::format!("({}, {})", a.nrows(), a.ncols()),
        ));
    }
    check_finite_mat(arg, a)?;
    Ok(a.nrows())
}

pub(crate) fn check_finite_mat(arg: &str, a: MatRef<'_, f64>) -> Result<()> {
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            if !a[(i, j)].is_finite() {
                return Err(Error::NonFinite { arg: arg.into() });
            }
        }
    }
    Ok(())
}

pub(super) fn check_shape(arg: &str, a: MatRef<'_, f64>, r: usize, c: usize) -> Result<()> {
    if a.nrows() != r || a.ncols() != c {
        return Err(shape_err(
            arg,
            alloc::format!("({r}, {c})"),
            alloc::format!("({}, {})", a.nrows(), a.ncols()),
        ));
    }
    check_finite_mat(arg, a)
}
