//! The design: a PSD state weight on the neighbour graph, neighbourhoods, and one local LQR per
//! agent.

use super::*;

/// The PSD part `V max(Λ, 0) Vᵀ` of a symmetric block, and its smallest eigenvalue.
fn psd_part(m: &[f64], d: usize) -> Result<(Vec<f64>, f64)> {
    let (w, v) = sym_eig(m, d)?;
    let mut out = vec![0.0; d * d];
    for k in 0..d {
        let l = w[k].max(0.0);
        if l == 0.0 {
            continue;
        }
        for i in 0..d {
            for j in 0..d {
                out[i * d + j] += l * v[i * d + k] * v[j * d + k];
            }
        }
    }
    Ok((out, w[0]))
}

/// Per-term PSD projection of a block Hessian with the RFS cost's pair structure.
///
/// The Hessian of a sum of pair terms `φ_ab(m_a − m_b)` and single terms `ψ_a(m_a)` is
/// `Σ_ab [[C, −C], [−C, C]]_ab + Σ_a S_a` with `C_ab = −H[a, b]` and
/// `S_a = H[a, a] + Σ_b H[a, b]`. Each term is projected on its own (`C⁺`, `S⁺`: eigenvalues
/// clipped at 0), so the sum is PSD, keeps the sparsity pattern, and equals H when every term
/// is PSD already — the per-element projection of projected Newton methods, O(n·k·d³) instead of
/// the dense eigendecomposition's O((n·d)³). Returns the projected matrix and the smallest
/// eigenvalue over all terms (≥ 0: nothing was changed). Pair blocks must be symmetric (they are
/// for the RFS cost: an overlap depends on the difference of the means only).
pub fn psd_by_terms(h: &SymBlocks) -> Result<(SymBlocks, f64)> {
    let (n, d, dd) = (h.n, h.d, h.d * h.d);
    let scale = h
        .diag
        .iter()
        .chain(&h.upper)
        .fold(0.0f64, |m, v| m.max(v.abs()));
    for (p, &[a, b]) in h.pairs.iter().enumerate() {
        let u = &h.upper[p * dd..(p + 1) * dd];
        for r in 0..d {
            for c in 0..r {
                if (u[r * d + c] - u[c * d + r]).abs() > 1e-10 * scale {
                    return Err(invalid(
                        "H",
                        format!(
                            "the block ({a}, {b}) is not symmetric: the per-term projection \
                             needs pair terms of the means' differences (the RFS cost's \
                             structure)"
                        ),
                    ));
                }
            }
        }
    }
    let mut out = SymBlocks {
        n,
        d,
        diag: vec![0.0; n * dd],
        pairs: h.pairs.clone(),
        upper: vec![0.0; h.upper.len()],
    };
    // S_a = H_aa + Σ_b H_ab
    let mut single = h.diag.clone();
    for (p, &[a, b]) in h.pairs.iter().enumerate() {
        let u = &h.upper[p * dd..(p + 1) * dd];
        for k in 0..dd {
            single[a as usize * dd + k] += u[k];
            single[b as usize * dd + k] += u[k];
        }
    }
    let mut lmin = f64::INFINITY;
    let proj_pairs = crate::par::par_map(
        h.pairs.len(),
        h.pairs.len() * 400,
        crate::par::LOCAL_MIN_WORK,
        |p| {
            let c: Vec<f64> = h.upper[p * dd..(p + 1) * dd].iter().map(|v| -v).collect();
            psd_part(&c, d)
        },
    );
    for (p, r) in proj_pairs.into_iter().enumerate() {
        let (cp, l) = r?;
        lmin = lmin.min(l);
        let [a, b] = h.pairs[p];
        for k in 0..dd {
            out.diag[a as usize * dd + k] += cp[k];
            out.diag[b as usize * dd + k] += cp[k];
            out.upper[p * dd + k] = -cp[k];
        }
    }
    for a in 0..n {
        let (sp, l) = psd_part(&single[a * dd..(a + 1) * dd], d)?;
        lmin = lmin.min(l);
        for k in 0..dd {
            out.diag[a * dd + k] += sp[k];
        }
    }
    Ok((out, lmin))
}

/// The nodes within `hops` edges of node `i` (itself included), sorted.
fn neighbourhood(adj: &[Vec<(u32, u32)>], i: usize, hops: usize) -> Vec<u32> {
    let mut set = vec![i as u32];
    let mut frontier = vec![i as u32];
    for _ in 0..hops {
        let mut next = Vec::new();
        for &a in &frontier {
            for &(b, _) in &adj[a as usize] {
                next.push(b);
            }
        }
        next.sort_unstable();
        next.dedup();
        next.retain(|x| set.binary_search(x).is_err());
        if next.is_empty() {
            break;
        }
        set.extend_from_slice(&next);
        set.sort_unstable();
        frontier = next;
    }
    set
}

/// The neighbourhood of every node within `hops` edges of `adj` (itself included), sorted.
pub fn neighbourhoods(adj: &[Vec<(u32, u32)>], hops: usize) -> Vec<Vec<u32>> {
    let n = adj.len();
    let mut mark = vec![usize::MAX; n];
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let mut set = vec![i as u32];
        mark[i] = i;
        let mut frontier = vec![i as u32];
        for _ in 0..hops {
            let mut next = Vec::new();
            for &a in &frontier {
                for &(b, _) in &adj[a as usize] {
                    if mark[b as usize] != i {
                        mark[b as usize] = i;
                        next.push(b);
                    }
                }
            }
            if next.is_empty() {
                break;
            }
            set.extend_from_slice(&next);
            frontier = next;
        }
        set.sort_unstable();
        out.push(set);
    }
    out
}

/// Localized LQR gains of identical, decoupled agents `x_i⁺ = A x_i + B u_i` under the swarm
/// cost `Σ_k xᵀ Q x + Σ_i u_iᵀ R u_i` with a block-sparse PSD `Q` (nx×nx blocks): agent i's row
/// block of the gain is the row block of the discrete LQR gain of the agents within `hops` edges
/// of i in Q's graph, every agent outside held at its nominal (its couplings to the inside stay
/// in the diagonal blocks: the principal submatrix of Q). `hops = 0`: each agent's own 6-state
/// problem (a block-diagonal, fully decentralized gain). All agents in parallel; each local
/// problem is an `m·nx`-state DARE for a neighbourhood of m agents.
pub fn local_gains(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: &SymBlocks,
    r: MatRef<'_, f64>,
    hops: usize,
) -> Result<BlockRows> {
    let all: Vec<usize> = (0..q.n).collect();
    local_gains_rows(a, b, q, r, hops, &all)
}

/// [`local_gains`] for the agents `rows` only (distinct, each `< N`): a [`BlockRows`] of
/// `rows.len()` block rows over all N block columns, row k being agent `rows[k]`'s — the unit of
/// work a distributed design sends to a worker.
pub fn local_gains_rows(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: &SymBlocks,
    r: MatRef<'_, f64>,
    hops: usize,
    rows: &[usize],
) -> Result<BlockRows> {
    let (nx, nu) = (a.nrows(), b.ncols());
    if a.ncols() != nx || b.nrows() != nx || r.nrows() != nu || r.ncols() != nu {
        return Err(shape_err(
            "A, B, R",
            "A (nx, nx), B (nx, nu), R (nu, nu)",
            format!(
                "A ({}, {}), B ({}, {}), R ({}, {})",
                a.nrows(),
                a.ncols(),
                b.nrows(),
                b.ncols(),
                r.nrows(),
                r.ncols()
            ),
        ));
    }
    if q.d != nx {
        return Err(shape_err(
            "Q",
            format!("blocks of {nx}×{nx} (the agents' state size)"),
            format!("blocks of {}×{}", q.d, q.d),
        ));
    }
    crate::linalg::check_finite_mat("A", a)?;
    crate::linalg::check_finite_mat("B", b)?;
    crate::linalg::check_finite_mat("R", r)?;
    let n = q.n;
    if let Some(&bad) = rows.iter().find(|&&i| i >= n) {
        return Err(invalid(
            "rows",
            format!("agent {bad} out of range (N = {n})"),
        ));
    }
    let mut seen = vec![false; n];
    for &i in rows {
        if core::mem::replace(&mut seen[i], true) {
            return Err(invalid("rows", format!("agent {i} appears twice")));
        }
    }
    let adj = q.adjacency();
    let hoods: Vec<Vec<u32>> = if rows.len() == n {
        let all = neighbourhoods(&adj, hops);
        rows.iter().map(|&i| all[i].clone()).collect()
    } else {
        rows.iter().map(|&i| neighbourhood(&adj, i, hops)).collect()
    };
    // memory: the gain's blocks, and per task the local matrices
    let total_blocks: usize = hoods.iter().map(|h| h.len()).sum();
    let what = "the localized gain's blocks";
    crate::budget::check_alloc(
        crate::budget::bytes_of::<f64>(
            crate::budget::count(&[total_blocks, nu * nx], what)?,
            what,
        )?,
        what,
    )?;
    let biggest = hoods.iter().map(|h| h.len()).max().unwrap_or(1) * nx;
    let what = "the largest neighbourhood's LQR problem";
    crate::budget::check_alloc(
        crate::budget::bytes_of::<f64>(crate::budget::count(&[biggest, biggest, 16], what)?, what)?,
        what,
    )?;
    let work: usize = hoods.iter().map(|h| (h.len() * nx).pow(3) * 40).sum();
    let out = crate::par::par_map(
        rows.len(),
        work,
        crate::par::LOCAL_MIN_WORK,
        |kk| -> Result<Vec<f64>> {
            let (i, hood) = (rows[kk], &hoods[kk]);
            let m = hood.len();
            let mut ql = Vec::new();
            q.principal(hood, &adj, &mut ql);
            let (ns, nc) = (m * nx, m * nu);
            let al = Mat::<f64>::from_fn(ns, ns, |r_, c| {
                if r_ / nx == c / nx {
                    a[(r_ % nx, c % nx)]
                } else {
                    0.0
                }
            });
            let bl = Mat::<f64>::from_fn(ns, nc, |r_, c| {
                if r_ / nx == c / nu {
                    b[(r_ % nx, c % nu)]
                } else {
                    0.0
                }
            });
            let rl = Mat::<f64>::from_fn(nc, nc, |r_, c| {
                if r_ / nu == c / nu {
                    r[(r_ % nu, c % nu)]
                } else {
                    0.0
                }
            });
            let qm = Mat::<f64>::from_fn(ns, ns, |r_, c| 0.5 * (ql[r_ * ns + c] + ql[c * ns + r_]));
            let (k, _) = crate::linalg::dlqr(al.as_ref(), bl.as_ref(), qm.as_ref(), rl.as_ref())
                .map_err(|e| match e {
                    Error::NotStabilizing { margin, .. } => Error::NotStabilizing {
                        arg: format!(
                            "the local LQR problem of agent {i} ({m} agents within {hops} hops)"
                        ),
                        margin,
                    },
                    Error::NoConvergence {
                        iterations,
                        residual,
                        ..
                    } => Error::NoConvergence {
                        method: format!(
                            "dlqr of agent {i}'s local problem ({m} agents within {hops} hops)"
                        ),
                        iterations,
                        residual,
                    },
                    other => other,
                })?;
            let ii = hood
                .binary_search(&(i as u32))
                .map_err(|_| invalid("Q", "neighbourhood without its agent"))?;
            let mut blocks = Vec::with_capacity(m * nu * nx);
            for jj in 0..m {
                for rr in 0..nu {
                    for cc in 0..nx {
                        blocks.push(k[(ii * nu + rr, jj * nx + cc)]);
                    }
                }
            }
            Ok(blocks)
        },
    );
    let mut indptr = Vec::with_capacity(rows.len() + 1);
    indptr.push(0);
    let mut indices = Vec::with_capacity(total_blocks);
    let mut data = Vec::with_capacity(total_blocks * nu * nx);
    for (kk, row) in out.into_iter().enumerate() {
        data.extend_from_slice(&row?);
        indices.extend(hoods[kk].iter().map(|&j| j as usize));
        indptr.push(indices.len());
    }
    Ok(BlockRows {
        nu,
        nx,
        m: n,
        indptr,
        indices,
        data,
    })
}
