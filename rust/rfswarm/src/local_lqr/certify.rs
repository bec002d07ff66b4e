//! Certificates at scale: the closed loop as an operator, its margin when the gain is block
//! diagonal, and the LQR cost `J(F) = trace P` by probing.

use super::*;

fn check_swarm(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: &SymBlocks,
    r: MatRef<'_, f64>,
    f: &BlockRows,
) -> Result<()> {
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
            format!("blocks of {nx}×{nx}"),
            format!("blocks of {}×{}", q.d, q.d),
        ));
    }
    if f.nu != nu || f.nx != nx || f.n_rows() != q.n || f.m != q.n {
        return Err(shape_err(
            "F",
            format!("{} × {} blocks of {nu}×{nx}", q.n, q.n),
            format!("{} × {} blocks of {}×{}", f.n_rows(), f.m, f.nu, f.nx),
        ));
    }
    crate::linalg::check_finite_mat("A", a)?;
    crate::linalg::check_finite_mat("B", b)?;
    crate::linalg::check_finite_mat("R", r)
}

/// `y = (I ⊗ A) x − (I ⊗ B) F x` (x, y: N·nx; `fx`: N·nu scratch, left holding `F x`).
pub fn closed_loop_apply(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    f: &BlockRows,
    x: &[f64],
    y: &mut [f64],
    fx: &mut [f64],
) {
    let (nx, nu) = (a.nrows(), b.ncols());
    f.apply(x, fx);
    for i in 0..f.n_rows() {
        let (xi, ui) = (&x[i * nx..(i + 1) * nx], &fx[i * nu..(i + 1) * nu]);
        let yi = &mut y[i * nx..(i + 1) * nx];
        for r_ in 0..nx {
            let mut acc = 0.0;
            for c in 0..nx {
                acc += a[(r_, c)] * xi[c];
            }
            for c in 0..nu {
                acc -= b[(r_, c)] * ui[c];
            }
            yi[r_] = acc;
        }
    }
}

/// `1 − max_i ρ(A − B F_ii)`: the exact discrete stability margin of a block-diagonal gain
/// (`None` if `f` has a non-zero block off the diagonal).
pub fn block_diagonal_margin(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    f: &BlockRows,
) -> Result<Option<f64>> {
    if !f.is_block_diagonal() {
        return Ok(None);
    }
    let (nx, nu) = (a.nrows(), b.ncols());
    let mut rho = 0.0f64;
    for i in 0..f.n_rows() {
        let (cols, blocks) = f.row(i);
        let fi = cols
            .iter()
            .position(|&j| j == i)
            .map(|q| &blocks[q * nu * nx..(q + 1) * nu * nx]);
        let acl = Mat::<f64>::from_fn(nx, nx, |r_, c| {
            let mut v = a[(r_, c)];
            if let Some(fi) = fi {
                for k in 0..nu {
                    v -= b[(r_, k)] * fi[k * nx + c];
                }
            }
            v
        });
        let r_ = crate::linalg::spectral_radius(acl.as_ref())?;
        if r_.is_nan() {
            return Ok(Some(f64::NAN));
        }
        rho = rho.max(r_);
    }
    Ok(Some(1.0 - rho))
}

/// A distance-`distance` colouring of the graph `adj`: nodes within `distance` edges of each
/// other get different colours (greedy, in node order). Returns the colour of every node.
pub fn distance_colouring(adj: &[Vec<u32>], distance: usize) -> Vec<u32> {
    let n = adj.len();
    let mut colour = vec![u32::MAX; n];
    let mut seen = vec![usize::MAX; n];
    let mut used: Vec<bool> = Vec::new();
    for i in 0..n {
        used.clear();
        let mut frontier = vec![i as u32];
        seen[i] = i;
        for _ in 0..distance {
            let mut next = Vec::new();
            for &a in &frontier {
                for &b in &adj[a as usize] {
                    if seen[b as usize] != i {
                        seen[b as usize] = i;
                        next.push(b);
                        let c = colour[b as usize];
                        if c != u32::MAX {
                            if used.len() <= c as usize {
                                used.resize(c as usize + 1, false);
                            }
                            used[c as usize] = true;
                        }
                    }
                }
            }
            frontier = next;
        }
        colour[i] = used.iter().position(|u| !u).unwrap_or(used.len()) as u32;
    }
    colour
}

/// `J(F)` estimated by probing, and how it went.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbedCost {
    /// the estimate of `J(F) = trace P`, `P = Σ_k (A_clᵀ)^k (Q + FᵀR̄F) A_cl^k` (∞ when the
    /// closed loop diverged)
    pub j: f64,
    /// colours of the distance colouring (probes = colours · nx)
    pub colours: usize,
    /// the largest number of steps a probe needed
    pub steps: usize,
    /// every probe's series converged to `tol` within `max_steps`
    pub converged: bool,
    /// the slowest observed per-step decay of a probe's state norm (an estimate of ρ(A_cl))
    pub decay: f64,
}

/// `J(F) = trace P` of the swarm closed loop `A_cl = I ⊗ A − (I ⊗ B) F` under the weight
/// `Q + Fᵀ (I ⊗ R) F`, by probing (Tang & Saad's probing for the diagonal of a matrix function):
/// the agents are coloured so that agents within `distance` edges of each other (in the union of
/// Q's and F's graphs) differ, and for each colour c and state component s the probe
/// `z = Σ_{i ∈ c} e_{i,s}` gives `zᵀ P z = Σ_k ‖·‖²_M` of the simulated `A_cl^k z`. Summed over
/// the probes this is `trace P` plus the entries `P_{(i,s),(j,s)}` between agents of one colour,
/// all more than `distance` edges apart, where P has decayed (spatially decaying closed loops:
/// the error shrinks geometrically with `distance`). A probe's series stops when its tail,
/// extrapolated geometrically, is below `tol` of its sum; `max_steps` caps it. O(colours · nx ·
/// steps · nnz) work, all probes in parallel, memory O(N·nx) per probe.
pub fn lqr_cost_probing(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: &SymBlocks,
    r: MatRef<'_, f64>,
    f: &BlockRows,
    distance: usize,
    tol: f64,
    max_steps: usize,
) -> Result<ProbedCost> {
    check_swarm(a, b, q, r, f)?;
    if !(tol.is_finite() && tol > 0.0) {
        return Err(invalid("tol", format!("must be finite and > 0, got {tol}")));
    }
    if max_steps == 0 {
        return Err(invalid("max_steps", "must be ≥ 1"));
    }
    let (n, nx, nu) = (q.n, a.nrows(), b.ncols());
    // the information graph: Q's pairs and F's blocks, both directions
    let mut adj: Vec<Vec<u32>> = vec![Vec::new(); n];
    for &[x, y] in &q.pairs {
        adj[x as usize].push(y);
        adj[y as usize].push(x);
    }
    for i in 0..n {
        let (cols, _) = f.row(i);
        for &j in cols {
            if j != i {
                adj[i].push(j as u32);
                adj[j].push(i as u32);
            }
        }
    }
    for row in &mut adj {
        row.sort_unstable();
        row.dedup();
    }
    let colour = distance_colouring(&adj, distance);
    let colours = colour.iter().map(|&c| c as usize + 1).max().unwrap_or(0);
    let what = "the probes' state vectors";
    crate::budget::check_alloc(
        crate::budget::bytes_of::<f64>(
            crate::budget::count(&[n, nx + nu, 4, crate::par::threads().max(1)], what)?,
            what,
        )?,
        what,
    )?;
    let probes = colours * nx;
    let work = probes * n * (nx * nx + f.data.len() / n.max(1) + q.upper.len() / n.max(1)) * 50;
    let results = crate::par::par_map(probes, work, crate::par::LOCAL_MIN_WORK, |p| {
        let (c, s) = ((p / nx) as u32, p % nx);
        let mut x = vec![0.0; n * nx];
        for i in 0..n {
            if colour[i] == c {
                x[i * nx + s] = 1.0;
            }
        }
        let mut y = vec![0.0; n * nx];
        let mut qx = vec![0.0; n * nx];
        let mut fx = vec![0.0; n * nu];
        let mut sum = 0.0f64;
        let mut prev = f64::NAN;
        let mut decay = 0.0f64;
        let mut prev_norm = f64::NAN;
        for k in 0..max_steps {
            // term x_kᵀ (Q + FᵀR̄F) x_k, and the next state
            q.apply(&x, &mut qx);
            let mut term: f64 = x.iter().zip(&qx).map(|(u, v)| u * v).sum();
            closed_loop_apply(a, b, f, &x, &mut y, &mut fx);
            for i in 0..n {
                let ui = &fx[i * nu..(i + 1) * nu];
                for r_ in 0..nu {
                    let mut acc = 0.0;
                    for c_ in 0..nu {
                        acc += r[(r_, c_)] * ui[c_];
                    }
                    term += ui[r_] * acc;
                }
            }
            sum += term;
            let norm = crate::math::sqrt(x.iter().map(|v| v * v).sum::<f64>());
            if k > 0 && prev_norm > 0.0 {
                decay = if k > 4 {
                    decay.max(norm / prev_norm)
                } else {
                    decay
                };
            }
            prev_norm = norm;
            if !sum.is_finite() || norm > 1e100 {
                return (f64::INFINITY, k + 1, false, decay);
            }
            if k > 0 && prev > 0.0 {
                let ratio = term / prev;
                if ratio < 1.0 && term * ratio / (1.0 - ratio) <= tol * sum {
                    return (sum, k + 1, true, decay);
                }
            }
            if term == 0.0 && k > 0 {
                return (sum, k + 1, true, decay);
            }
            prev = term;
            core::mem::swap(&mut x, &mut y);
        }
        (sum, max_steps, false, decay)
    });
    let mut out = ProbedCost {
        j: 0.0,
        colours,
        steps: 0,
        converged: true,
        decay: 0.0,
    };
    for (j, steps, conv, decay) in results {
        out.j += j;
        out.steps = out.steps.max(steps);
        out.converged &= conv;
        out.decay = out.decay.max(decay);
    }
    Ok(out)
}

/// Per-agent execution of a block-sparse gain: `u_i = ū_i − Σ_{j ∈ in(i)} F_ij (x_j − x̄_j)`, agent
/// i reading only the states of its stored blocks' agents, the same kernel as the on-board
/// controller; all agents in parallel. `x`, `xbar`: N·nx; `ubar`: rows·nu.
pub fn agent_controls_sparse(
    f: &BlockRows,
    x: &[f64],
    xbar: &[f64],
    ubar: &[f64],
) -> Result<Vec<f64>> {
    let (nu, nx, rows) = (f.nu, f.nx, f.n_rows());
    crate::error::check_len("x", x, f.m * nx, format!("({},)", f.m * nx))?;
    crate::error::check_len("xbar", xbar, f.m * nx, format!("({},)", f.m * nx))?;
    crate::error::check_len("ubar", ubar, rows * nu, format!("({},)", rows * nu))?;
    check_finite("ubar", ubar)?;
    let per = crate::par::par_map(rows, f.data.len() * 2, crate::par::LOCAL_MIN_WORK, |i| {
        let mut u = ubar[i * nu..(i + 1) * nu].to_vec();
        let (cols, blocks) = f.row(i);
        for (q, &j) in cols.iter().enumerate() {
            let blk = &blocks[q * nu * nx..(q + 1) * nu * nx];
            if blk.iter().all(|v| *v == 0.0) {
                continue; // not an in-neighbour: its state is not read
            }
            crate::onboard::subtract_block(
                &mut u,
                blk,
                &x[j * nx..(j + 1) * nx],
                &xbar[j * nx..(j + 1) * nx],
                nx,
            );
        }
        u
    });
    Ok(per.concat())
}
