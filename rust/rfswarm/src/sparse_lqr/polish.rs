//! Polishing: the structured optimal gain over a fixed sparsity pattern, by conjugate gradients.

use super::*;

/// Pattern mask (true = free entry) of G.
pub(super) fn pattern(g: &Mat<f64>) -> Vec<bool> {
    let (m, n) = (g.nrows(), g.ncols());
    let mut s = Vec::with_capacity(m * n);
    for j in 0..n {
        for i in 0..m {
            s.push(g[(i, j)] != 0.0);
        }
    }
    s
}

/// Pattern (column-major, like [`pattern`]) of the whole `br × bc` blocks in which `g` is non-zero.
pub(super) fn block_pattern_full(g: &Mat<f64>, br: usize, bc: usize) -> Vec<bool> {
    let (m, n) = (g.nrows(), g.ncols());
    let bn = block_norms(g, br, bc);
    let mut s = Vec::with_capacity(m * n);
    for j in 0..n {
        for i in 0..m {
            s.push(bn[(i / br, j / bc)] != 0.0);
        }
    }
    s
}

pub(super) fn project(x: &Mat<f64>, s: &[bool]) -> Mat<f64> {
    let m = x.nrows();
    Mat::from_fn(x.nrows(), x.ncols(), |i, j| {
        if s[j * m + i] { x[(i, j)] } else { 0.0 }
    })
}

/// CG on the pattern: Π_S(M X L) = Π_S(C), X supported on S, from x0.
pub(super) fn pattern_cg(
    mm: &Mat<f64>,
    l: &Mat<f64>,
    c: &Mat<f64>,
    s: &[bool],
    x0: &Mat<f64>,
) -> Mat<f64> {
    let nfree = s.iter().filter(|v| **v).count();
    let op = |x: &Mat<f64>| project(&(mm * x * l), s);
    let mut x = project(x0, s);
    let b = project(c, s);
    let mut r = &b - op(&x);
    let mut p = r.clone();
    let mut rr = inner(&r, &r);
    let bnorm = crate::math::sqrt(inner(&b, &b)).max(f64::MIN_POSITIVE);
    for _ in 0..(nfree + 10) {
        if crate::math::sqrt(rr) <= 1e-12 * bnorm {
            break;
        }
        let ap = op(&p);
        let pap = inner(&p, &ap);
        if pap <= 0.0 {
            break;
        }
        let alpha = rr / pap;
        x += &p * alpha;
        r -= &ap * alpha;
        let rr_new = inner(&r, &r);
        p = &r + &p * (rr_new / rr);
        rr = rr_new;
    }
    x
}

/// Structured optimal gain on the pattern `s` from a stabilizing `f0` supported on it, with
/// `cg0 = (J, ∇J, P, L)` at `f0`. Returns (F, J, ‖Π_S∇J‖, steps, converged).
pub(super) fn polish(
    prob: &LqrProblem,
    f0: &Mat<f64>,
    cg0: CostGrad,
    s: &[bool],
    max_iter: usize,
) -> Result<(Mat<f64>, f64, f64, usize, bool)> {
    let mut f = f0.clone();
    let (mut j, mut gj, mut p, mut l) = cg0;
    let g0 = project(&gj, s).fro().max(1.0);
    let mut pg = project(&gj, s).fro();
    for it in 0..max_iter {
        crate::budget::checkpoint()?;
        if pg <= POLISH_RTOL * g0 {
            return Ok((f, j, pg, it, true));
        }
        let (mm, c) = prob.am_terms(&p, &l);
        let fbar = pattern_cg(&mm, &l, &c, s, &f);
        let d = &fbar - &f;
        let slope = inner(&project(&gj, s), &d);
        if slope >= 0.0 {
            return Ok((f, j, pg, it, false));
        }
        if -slope <= DECREMENT_RTOL * j {
            // optimal on the pattern to working precision: ‖Π_S ∇J‖ is at its rounding floor
            return Ok((f, j, pg, it, true));
        }
        let mut sstep = 1.0;
        let mut accepted = None;
        for _ in 0..ARMIJO_MAX_HALVINGS {
            let ft = &f + &d * sstep;
            if let Some(cg) = prob.cost_grad_if_stabilizing(ft.as_ref())? {
                if cg.0 <= j + ARMIJO_SIGMA * sstep * slope {
                    accepted = Some((ft, cg));
                    break;
                }
            }
            sstep *= 0.5;
        }
        let Some((ft, cg)) = accepted else {
            return Ok((f, j, pg, it, false));
        };
        f = ft;
        (j, gj, p, l) = cg;
        pg = project(&gj, s).fro();
    }
    Ok((f, j, pg, max_iter, pg <= POLISH_RTOL * g0))
}
