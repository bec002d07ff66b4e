//! The box-constrained QP of the control-limited backward pass (projected Newton).

use super::*;

/// Result of [`box_qp`]: the minimizer and which components are clamped.
pub(super) struct BoxQp {
    pub(super) x: Vec<f64>,
    pub(super) clamped: Vec<bool>,
}

/// `min ½ xᵀ H x + qᵀ x` s.t. `lo ≤ x ≤ hi` by projected Newton (Tassa, Mansard & Todorov 2014):
/// Newton steps on the free set with an Armijo search along the projection arc. `None` when the
/// free block of H is not positive definite (the caller raises the regularization).
pub(super) fn box_qp(h: &Mat<f64>, q: &[f64], lo: &[f64], hi: &[f64], x0: &[f64]) -> Option<BoxQp> {
    let m = q.len();
    let clamp = |v: f64, i: usize| v.max(lo[i]).min(hi[i]);
    let mut x: Vec<f64> = (0..m).map(|i| clamp(x0[i], i)).collect();
    let value = |x: &[f64]| -> f64 {
        let mut v = 0.0;
        for i in 0..m {
            let mut hx = 0.0;
            for j in 0..m {
                hx += h[(i, j)] * x[j];
            }
            v += x[i] * (0.5 * hx + q[i]);
        }
        v
    };
    let mut clamped = vec![false; m];
    let mut fval = value(&x);
    for _ in 0..BOX_QP_MAX_ITER {
        let grad: Vec<f64> = (0..m)
            .map(|i| q[i] + (0..m).map(|j| h[(i, j)] * x[j]).sum::<f64>())
            .collect();
        for i in 0..m {
            clamped[i] = (x[i] <= lo[i] && grad[i] > 0.0) || (x[i] >= hi[i] && grad[i] < 0.0);
        }
        let free: Vec<usize> = (0..m).filter(|i| !clamped[*i]).collect();
        if free.is_empty() {
            break;
        }
        let gnorm = libm::sqrt(free.iter().map(|&i| grad[i] * grad[i]).sum::<f64>());
        if gnorm < 1e-10 * (1.0 + q.iter().map(|v| v.abs()).fold(0.0, f64::max)) {
            break;
        }
        // Newton direction on the free set: H_ff dx_f = −grad_f
        let nf = free.len();
        let hff = Mat::from_fn(nf, nf, |a, b| h[(free[a], free[b])]);
        let llt = hff.llt(Side::Lower).ok()?;
        let gf = Mat::from_fn(nf, 1, |a, _| -grad[free[a]]);
        let dxf = llt.solve(&gf);
        let mut dx = vec![0.0; m];
        for (a, &i) in free.iter().enumerate() {
            dx[i] = dxf[(a, 0)];
        }
        let slope: f64 = (0..m).map(|i| grad[i] * dx[i]).sum();
        if slope >= 0.0 {
            break;
        }
        let mut step = 1.0;
        let mut accepted = false;
        for _ in 0..60 {
            let xt: Vec<f64> = (0..m).map(|i| clamp(x[i] + step * dx[i], i)).collect();
            let ft = value(&xt);
            if ft - fval <= 0.1 * step * slope {
                let change: f64 = (0..m).map(|i| (xt[i] - x[i]).abs()).fold(0.0, f64::max);
                x = xt;
                fval = ft;
                accepted = true;
                if change <= 1e-14 * (1.0 + x.iter().map(|v| v.abs()).fold(0.0, f64::max)) {
                    step = 0.0;
                }
                break;
            }
            step *= 0.6;
        }
        if !accepted || step == 0.0 {
            break;
        }
    }
    // final active set at the solution
    let grad: Vec<f64> = (0..m)
        .map(|i| q[i] + (0..m).map(|j| h[(i, j)] * x[j]).sum::<f64>())
        .collect();
    for i in 0..m {
        clamped[i] = (x[i] <= lo[i] && grad[i] > 0.0) || (x[i] >= hi[i] && grad[i] < 0.0);
    }
    Some(BoxQp { x, clamped })
}

pub(super) const BOX_QP_MAX_ITER: usize = 100;
