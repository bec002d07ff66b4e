//! Stage blocks of the backward pass: Q_xx, Q_ux, Q_uu from the value function, exploiting identical decoupled agent dynamics.

use super::*;

/// The stage's products with the per-agent matrices, from the lower agent blocks of V: for V
/// (n×n, n = N·nx, column-major with column stride n, symmetric, of which only the agent blocks
/// (I, J) with I ≥ J are read, and of the diagonal blocks only their lower triangles) and the
/// stage cost Hessian H (n×n, column-major; its lower blocks are read), with A = I_N ⊗ A₁ and
/// B = I_N ⊗ B₁:
///
/// - `qxx` (n×n, column-major) gets `H + Aᵀ V A` on the blocks I ≥ J (the diagonal blocks whole);
/// - `qux` (m×n, **row-major**) gets `Bᵀ V A`, every block;
/// - `quu` (m×m, column-major) gets `Bᵀ V B` on the blocks I ≥ J.
///
/// One pass over the lower half of V: block (I, J) gives `(A₁ᵀ V_IJ A₁)`, `(B₁ᵀ V_IJ A₁)`,
/// `(B₁ᵀ V_IJ B₁)` and, for I ≠ J, the mirrored block of `Bᵀ V A`,
/// `B₁ᵀ V_JI A₁ = (A₁ᵀ V_IJ B₁)ᵀ`. O(N²) small products instead of dense 6N×6N ones, and
/// nothing needs V's upper triangle: the Riccati update writes only the lower one, so nothing
/// mirrors it either. `v` is `&mut` for one reason: the strip kernel fills each diagonal
/// agent block's upper triangle from its lower one (so its strips are whole columns); nothing
/// else in V changes, and the Riccati update never reads those entries.
pub(super) fn stage_blocks(
    p: &RfsControlProblem,
    v: &mut [f64],
    h: &[f64],
    qxx: &mut [f64],
    qux: &mut [f64],
    quu: &mut [f64],
    scratch: &mut [f64],
) {
    crate::simd::dispatch!(true, |F| stage_blocks_sized::<F>(
        p, v, h, qxx, qux, quu, scratch
    ));
}

/// The Clohessy–Wiltshire sizes (nx = 6, nu = 3) by the strip kernel [`stage_blocks_c`], other
/// sizes by the plain block loop [`stage_blocks_body`].
#[inline(always)]
pub(super) fn stage_blocks_sized<const F: bool>(
    p: &RfsControlProblem,
    v: &mut [f64],
    h: &[f64],
    qxx: &mut [f64],
    qux: &mut [f64],
    quu: &mut [f64],
    scratch: &mut [f64],
) {
    let (a1, b1, na) = (&p.a[..], &p.b[..], p.n_agents);
    if (p.nx, p.nu) == (6, 3) {
        stage_blocks_c::<6, 3, F>(na, a1, b1, v, h, qxx, qux, quu, scratch);
    } else {
        stage_blocks_body::<F>(p.nx, p.nu, na, a1, b1, v, h, qxx, qux, quu, scratch);
    }
}

/// [`stage_blocks`] with constant sizes, one block column J of V at a time: the strip of its
/// lower part (rows from 6J on, nx columns; its diagonal block first symmetrized in place) times
/// A₁ and B₁, eight contiguous rows at a time with every input column of the eight in registers
/// (`scratch`: n·(nx + nu) values), then the left products `A₁ᵀ x`, `B₁ᵀ x` on each block's
/// nx-row slices of those columns. Every loop has constant bounds, so the products unroll into
/// vector code (the plain block loop of [`stage_blocks_body`] stayed scalar, with its
/// per-block scratch on the stack: 0.9 ms a step at N = 50).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn stage_blocks_c<const NX: usize, const NU: usize, const F: bool>(
    na: usize,
    a1: &[f64],
    b1: &[f64],
    v: &mut [f64],
    h: &[f64],
    qxx: &mut [f64],
    qux: &mut [f64],
    quu: &mut [f64],
    scratch: &mut [f64],
) {
    const RB: usize = 8;
    let (n, m) = (na * NX, na * NU);
    let mut am = [[0.0_f64; NX]; NX];
    let mut bm = [[0.0_f64; NU]; NX];
    for l in 0..NX {
        am[l].copy_from_slice(&a1[l * NX..(l + 1) * NX]);
        bm[l].copy_from_slice(&b1[l * NU..(l + 1) * NU]);
    }
    let (sa, rest) = scratch.split_at_mut(n * NX);
    let sb = &mut rest[..n * NU];
    for jb in 0..na {
        let (c0, cu0) = (jb * NX, jb * NU);
        for c in 0..NX {
            for r in 0..c {
                v[(c0 + c) * n + c0 + r] = v[(c0 + r) * n + c0 + c];
            }
        }
        // the strip's rows c0..n times A₁ (into sa) and B₁ (into sb), column stride n
        let mut i0 = c0;
        while i0 + RB <= n {
            let mut xin = [[0.0_f64; RB]; NX];
            for l in 0..NX {
                xin[l].copy_from_slice(&v[(c0 + l) * n + i0..(c0 + l) * n + i0 + RB]);
            }
            for k in 0..NX {
                let mut acc = [0.0_f64; RB];
                for l in 0..NX {
                    for t in 0..RB {
                        acc[t] = madd::<F>(am[l][k], xin[l][t], acc[t]);
                    }
                }
                sa[k * n + i0..k * n + i0 + RB].copy_from_slice(&acc);
            }
            for k in 0..NU {
                let mut acc = [0.0_f64; RB];
                for l in 0..NX {
                    for t in 0..RB {
                        acc[t] = madd::<F>(bm[l][k], xin[l][t], acc[t]);
                    }
                }
                sb[k * n + i0..k * n + i0 + RB].copy_from_slice(&acc);
            }
            i0 += RB;
        }
        for i in i0..n {
            let mut x = [0.0_f64; NX];
            for l in 0..NX {
                x[l] = v[(c0 + l) * n + i];
            }
            for k in 0..NX {
                let mut acc = 0.0;
                for l in 0..NX {
                    acc = madd::<F>(am[l][k], x[l], acc);
                }
                sa[k * n + i] = acc;
            }
            for k in 0..NU {
                let mut acc = 0.0;
                for l in 0..NX {
                    acc = madd::<F>(bm[l][k], x[l], acc);
                }
                sb[k * n + i] = acc;
            }
        }
        // the left products on each block I ≥ J
        for ib in jb..na {
            let (r0, ru0) = (ib * NX, ib * NU);
            for k in 0..NX {
                let mut x = [0.0_f64; NX];
                x.copy_from_slice(&sa[k * n + r0..k * n + r0 + NX]);
                // Q_xx(I, J) column k = H + A₁ᵀ x
                let base = (c0 + k) * n + r0;
                let mut acc = [0.0_f64; NX];
                acc.copy_from_slice(&h[base..base + NX]);
                for l in 0..NX {
                    for r in 0..NX {
                        acc[r] = madd::<F>(x[l], am[l][r], acc[r]);
                    }
                }
                qxx[base..base + NX].copy_from_slice(&acc);
                // Q_ux(I, J) column k = B₁ᵀ x (row-major: stride n)
                let mut au = [0.0_f64; NU];
                for l in 0..NX {
                    for s in 0..NU {
                        au[s] = madd::<F>(x[l], bm[l][s], au[s]);
                    }
                }
                for s in 0..NU {
                    qux[(ru0 + s) * n + c0 + k] = au[s];
                }
            }
            for s in 0..NU {
                let mut y = [0.0_f64; NX];
                y.copy_from_slice(&sb[s * n + r0..s * n + r0 + NX]);
                // Q_uu(I, J) column s = B₁ᵀ y
                let mut au = [0.0_f64; NU];
                for l in 0..NX {
                    for t in 0..NU {
                        au[t] = madd::<F>(y[l], bm[l][t], au[t]);
                    }
                }
                quu[(cu0 + s) * m + ru0..(cu0 + s) * m + ru0 + NU].copy_from_slice(&au);
                if ib != jb {
                    // Q_ux(J, I) row s = (A₁ᵀ y)ᵀ
                    let mut ax = [0.0_f64; NX];
                    for l in 0..NX {
                        for k in 0..NX {
                            ax[k] = madd::<F>(y[l], am[l][k], ax[k]);
                        }
                    }
                    qux[(cu0 + s) * n + r0..(cu0 + s) * n + r0 + NX].copy_from_slice(&ax);
                }
            }
        }
    }
}

/// `F`: fused multiply-adds (the AVX2 build; see [`crate::simd::madd`]). `a1` (nx×nx) and `b1`
/// (nx×nu) row-major.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn stage_blocks_body<const F: bool>(
    nx: usize,
    nu: usize,
    na: usize,
    a1: &[f64],
    b1: &[f64],
    v: &[f64],
    h: &[f64],
    qxx: &mut [f64],
    qux: &mut [f64],
    quu: &mut [f64],
    scratch: &mut [f64],
) {
    let (n, m) = (na * nx, na * nu);
    let (vb, rest) = scratch.split_at_mut(nx * nx);
    let (pa, rest) = rest.split_at_mut(nx * nx);
    let pb = &mut rest[..nx * nu];
    for jb in 0..na {
        let (c0, cu0) = (jb * nx, jb * nu);
        for ib in jb..na {
            let (r0, ru0) = (ib * nx, ib * nu);
            // V_IJ row-major in vb (a diagonal block from its lower triangle)
            for c in 0..nx {
                let col = &v[(c0 + c) * n + r0..(c0 + c) * n + r0 + nx];
                for (r, &x) in col.iter().enumerate() {
                    vb[r * nx + c] = x;
                }
            }
            if ib == jb {
                for r in 0..nx {
                    for c in r + 1..nx {
                        vb[r * nx + c] = vb[c * nx + r];
                    }
                }
            }
            // pa = V_IJ A₁, pb = V_IJ B₁
            for r in 0..nx {
                for k in 0..nx {
                    pa[r * nx + k] = dot::<F>(&vb[r * nx..], 1, &a1[k..], nx, nx, 0.0);
                }
                for k in 0..nu {
                    pb[r * nu + k] = dot::<F>(&vb[r * nx..], 1, &b1[k..], nu, nx, 0.0);
                }
            }
            // Q_xx(I, J) = H_IJ + A₁ᵀ pa
            for k in 0..nx {
                let base = (c0 + k) * n + r0;
                for r in 0..nx {
                    qxx[base + r] = dot::<F>(&a1[r..], nx, &pa[k..], nx, nx, h[base + r]);
                }
            }
            // Q_ux(I, J) = B₁ᵀ pa (row-major)
            for s in 0..nu {
                let base = (ru0 + s) * n + c0;
                for k in 0..nx {
                    qux[base + k] = dot::<F>(&b1[s..], nu, &pa[k..], nx, nx, 0.0);
                }
            }
            // Q_uu(I, J) = B₁ᵀ pb
            for t in 0..nu {
                let base = (cu0 + t) * m + ru0;
                for s in 0..nu {
                    quu[base + s] = dot::<F>(&b1[s..], nu, &pb[t..], nu, nx, 0.0);
                }
            }
            if ib != jb {
                // Q_ux(J, I) = B₁ᵀ V_JI A₁ = (A₁ᵀ pb)ᵀ
                for s in 0..nu {
                    let base = (cu0 + s) * n + r0;
                    for k in 0..nx {
                        qux[base + k] = dot::<F>(&a1[k..], nx, &pb[s..], nu, nx, 0.0);
                    }
                }
            }
        }
    }
}

/// `init + Σ_{l < len} x[l·sx]·y[l·sy]`, summed in order (fused when `F`).
#[inline(always)]
fn dot<const F: bool>(x: &[f64], sx: usize, y: &[f64], sy: usize, len: usize, init: f64) -> f64 {
    let mut acc = init;
    for l in 0..len {
        acc = madd::<F>(x[l * sx], y[l * sy], acc);
    }
    acc
}

/// Copy the strict lower triangle of the column-major n×n `v` onto its upper triangle, in 8×8
/// tiles (a tile's source and destination stay in cache while it is moved).
pub(super) fn mirror_lower(v: &mut [f64], n: usize) {
    const TB: usize = 8;
    for j0 in (0..n).step_by(TB) {
        let j1 = (j0 + TB).min(n);
        for i0 in (0..=j0).step_by(TB) {
            let i1 = (i0 + TB).min(n);
            for j in j0..j1 {
                for i in i0..i1.min(j) {
                    v[j * n + i] = v[i * n + j];
                }
            }
        }
    }
}
