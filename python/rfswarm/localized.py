"""Localized and decentralized gains at scale, and their certificates, without dense matrices.

The swarm LQR problem of :func:`rfswarm.decentralize` has identical, decoupled agents
(``I ⊗ A``, ``I ⊗ B``, ``I ⊗ R``) coupled only through the state weight ``Q = ½ ∇²D``, the RFS
cost's Hessian at the design point, which is block-sparse on the neighbour graph of the Gaussian
overlaps (``rfs_cost(..., tol=, sparse=True)``). Here:

- :func:`psd_weight`: Q made PSD on that pattern (kept as it is when the block Gershgorin bound
  or the smallest eigenvalue says it is PSD, otherwise projected term by term);
- :func:`local_gain`: agent i's row block from the LQR problem of the agents within ``hops`` edges
  of i (``hops = 0``: its own 6-state problem, a fully decentralized gain), all agents in parallel
  in the core;
- :func:`lqr_cost_sparse`, :func:`stability_margin_sparse`: ``J(F) = trace P`` and ``1 − ρ(A − BF)``
  by methods that scale (probing; a block-diagonal gain's exact margin; ARPACK);
- :func:`agent_controls_sparse`: each agent's control from its in-neighbours' states, in the core.

Gains are ``scipy.sparse.bsr_array`` of ``nu × nx`` blocks (``F[i, j]`` the block agent i
applies to agent j's state error); see ``docs/large_swarms.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _core
from . import _validate as _v


def _sp():
    import scipy.sparse as sp

    return sp


def _bsr_parts(M, name: str, blocksize: tuple, shape=None):
    """``(data, indices, indptr)`` of a BSR matrix with the given block size, columns sorted;
    ``shape``: the expected shape (an entry None: any multiple of the block size)."""
    sp = _sp()
    if not sp.issparse(M):
        M = _v.as_f64(M, name, 2)
    r, c = M.shape
    want = [dim if s is None else s for dim, s in zip((r, c), shape or (None, None))]
    if (r, c) != tuple(want) or r % blocksize[0] or c % blocksize[1] or r == 0:
        w = " × ".join("·" if s is None else str(s) for s in (shape or (None, None)))
        raise ValueError(
            f"{name}: expected a matrix of {blocksize[0]}×{blocksize[1]} blocks"
            + (f" of shape ({w})" if shape else "")
            + f", got shape {M.shape}"
        )
    M = sp.bsr_array(M, blocksize=blocksize)
    M.sort_indices()
    return (
        np.ascontiguousarray(M.data, dtype=float),
        np.ascontiguousarray(M.indices, dtype=np.int64),
        np.ascontiguousarray(M.indptr, dtype=np.int64),
    )


def _square(M):
    n = np.shape(M)[0] if len(np.shape(M)) == 2 else -1
    return (n, n)


def _bsr(parts, shape):
    data, indices, indptr = parts
    return _sp().bsr_array((data, indices, indptr), shape=shape)


@dataclass(frozen=True)
class PsdWeight:
    """The state weight's PSD form: ``H`` (BSR, the Hessian or its per-term projection),
    ``min_eigenvalue`` (λ_min of the given Hessian: exact when ``min_eigenvalue_method`` is
    ``"dense"`` or ``"arpack"``, a lower bound when ``"gershgorin"``), ``projected`` and
    ``min_term_eigenvalue`` (the smallest eigenvalue over the Hessian's pair and single terms)."""

    H: object
    min_eigenvalue: float
    min_eigenvalue_method: str
    projected: bool
    min_term_eigenvalue: float


def psd_weight(H, nx: int, *, dense_max_states: int = 1200) -> PsdWeight:
    """Make the block-sparse RFS cost Hessian ``H`` (nx×nx blocks) PSD without leaving its pattern.

    If H is PSD it is returned unchanged: certified by the block Gershgorin bound
    ``min_a λ_min(H_aa) − Σ_b ‖H_ab‖_F ≥ 0`` (O(N·k)), or by its smallest eigenvalue (dense for
    ``n ≤ dense_max_states`` states, ARPACK otherwise). If not, each of its terms is projected on
    its own — the pair terms ``[[C, −C], [−C, C]]`` of the overlaps (``C = −H_ab``) and the single
    terms ``S_a = H_aa + Σ_b H_ab`` — so the sum is PSD with the same pattern (the per-element
    projection of projected Newton methods); the dense nearest-PSD projection would fill the
    matrix in.
    """
    nx = _v.integer(nx, "nx", ge=1)
    data, indices, indptr = _bsr_parts(H, "H", (nx, nx), _square(H))
    n = (len(indptr) - 1) * nx
    bound, lmin_terms, proj = _core.block_psd(data, indices, indptr)
    Hb = _bsr((data, indices, indptr), (n, n))
    if bound >= 0:
        return PsdWeight(Hb, float(bound), "gershgorin", False, float(lmin_terms))
    if n <= dense_max_states:
        lmin, how = float(np.linalg.eigvalsh(Hb.toarray())[0]), "dense"
    else:
        from scipy.sparse.linalg import ArpackNoConvergence, eigsh

        try:
            lmin = float(eigsh(Hb, k=1, which="SA", tol=1e-8, maxiter=20 * n)[0][0])
            how = "arpack"
        except ArpackNoConvergence:
            lmin, how = float(bound), "gershgorin"
    if lmin >= 0:
        return PsdWeight(Hb, lmin, how, False, float(lmin_terms))
    return PsdWeight(_bsr(proj, (n, n)), lmin, how, True, float(lmin_terms))


def local_gain(A, B, R, Q, hops: int, *, scheduler=None, workers=None, client=None):
    """Localized LQR gain (BSR, ``nu × nx`` blocks) of identical agents ``(A, B)`` with control
    weight ``R`` each under the block-sparse PSD swarm weight ``Q`` (``nx × nx`` blocks).

    Agent i's row block is the row block of the discrete LQR gain of the agents within ``hops``
    edges of i in Q's graph, the agents outside held at their nominal (the principal submatrix of
    Q: their couplings to the inside stay on the inside's diagonal). ``hops = 0`` solves each
    agent's own problem (block diagonal: fully decentralized); ``hops`` at least the graph's
    diameter gives the centralized gain. One ``m·nx``-state DARE per agent, all in parallel in
    the core; with ``scheduler`` (``"local"`` or a Dask scheduler address,
    :mod:`rfswarm.distributed`; ``workers``: the LocalCluster's size) or an open
    ``dask.distributed.Client`` as ``client``, the agents are split into contiguous chunks
    designed on the Dask workers, with the same result.
    """
    A = _v.as_f64(A, "A", 2)
    B = _v.as_f64(B, "B", 2)
    R = _v.as_f64(R, "R", 2)
    hops = _v.integer(hops, "hops", ge=0, le=2**32)
    nx, nu = A.shape[0], B.shape[1]
    data, indices, indptr = _bsr_parts(Q, "Q", (nx, nx), _square(Q))
    n_agents = len(indptr) - 1
    shape = (n_agents * nu, n_agents * nx)
    if client is None and scheduler is None:
        return _bsr(_core.local_gains(A, B, R, data, indices, indptr, hops), shape)
    args = (A, B, R, data, indices, indptr)
    if client is not None:
        return _bsr(_design_on(client, args, hops, n_agents), shape)
    from .distributed import check_scheduler, dask_client

    check_scheduler(scheduler)
    if workers is not None:
        workers = _v.integer(workers, "workers", ge=1)
    with dask_client(scheduler, workers) as (c, _):
        return _bsr(_design_on(c, args, hops, n_agents), shape)


def _design_on(client, args, hops, n_agents):
    n_threads = max(sum(client.nthreads().values()), 1)
    chunks = np.array_split(np.arange(n_agents), min(4 * n_threads, n_agents))
    # scattered once, fetched by each worker on its first task (broadcast=True replicates them
    # eagerly, and that replication can lose keys on a busy LocalCluster: the tasks then fail
    # with "lost dependencies")
    shared = client.scatter(list(args))
    futs = [
        client.submit(design_rows, *shared, hops, c.astype(np.int64), pure=False) for c in chunks
    ]
    return _stack_rows(client.gather(futs))


def design_rows(A, B, R, data, indices, indptr, hops, rows):
    """One task of a distributed design (top level, so that Dask workers can import it): the
    BSR rows of the agents ``rows``."""
    return _core.local_gains(A, B, R, data, indices, indptr, hops, rows)


def _stack_rows(parts):
    """Concatenate BSR row blocks ``(data, indices, indptr)`` given in row order."""
    data = np.concatenate([p[0] for p in parts])
    indices = np.concatenate([p[1] for p in parts])
    offsets = np.cumsum([0] + [p[2][-1] for p in parts[:-1]])
    indptr = np.concatenate([[0]] + [p[2][1:] + o for p, o in zip(parts, offsets)])
    return data, indices, indptr.astype(np.int64)


@dataclass(frozen=True)
class SparseCost:
    """``J(F) = trace P`` (∞ if F does not stabilize), with ``error`` (an estimate of its absolute
    error: 0 for ``"lyapunov"``, ``|J_d − J_{d/2}|`` for ``"probing"`` at distance d), ``method``,
    and for probing the colours, steps and whether every probe's series converged."""

    J: float
    error: float
    method: str
    colours: int = 0
    steps: int = 0
    converged: bool = True


def _swarm(A, B, n):
    sp = _sp()
    eye = sp.identity(n, format="csr")
    return sp.kron(eye, sp.csr_array(A), format="csr"), sp.kron(eye, sp.csr_array(B), format="csr")


def lqr_cost_sparse(
    A,
    B,
    R,
    Q,
    F,
    *,
    exact_max_states: int = 1200,
    distance: int = 2,
    tol: float = 1e-13,
    max_steps: int = 100_000,
) -> SparseCost:
    """``J(F) = trace P``, ``P = Σ_k (A_clᵀ)^k (Q + Fᵀ R̄ F) A_cl^k``, of the swarm closed loop
    ``A_cl = I ⊗ A − (I ⊗ B) F`` (the discrete ``lqr_cost`` with ``B2 = I``).

    Up to ``exact_max_states`` states it solves the dense Lyapunov equation. Above, it probes
    (Tang & Saad): agents within ``distance`` edges of each other in the information graph get
    different colours, and each colour and state component contributes ``zᵀ P z`` for the sum of
    that colour's unit vectors, simulated through the sparse closed loop until the tail of its
    series is below ``tol`` of its sum. The estimate is trace P plus P's entries between agents more
    than ``distance`` edges apart, which decay geometrically with the distance in spatially
    decaying closed loops; ``error`` is ``|J_d − J_{⌊d/2⌋}|``, which overestimates that. A
    block-diagonal gain keeps P on Q's pattern, so distance 1 is exact for it (``error`` 0). Work
    O(colours · nx · steps · nnz); all probes in parallel in the core.
    """
    A = _v.as_f64(A, "A", 2)
    B = _v.as_f64(B, "B", 2)
    R = _v.as_f64(R, "R", 2)
    exact_max_states = _v.integer(exact_max_states, "exact_max_states", ge=0)
    distance = _v.integer(distance, "distance", ge=1, le=2**32)
    tol = _v.finite(tol, "tol", gt=0, lt=1)
    max_steps = _v.integer(max_steps, "max_steps", ge=1, le=2**63 - 1)
    nx, nu = A.shape[0], B.shape[1]
    qd, qi, qp = _bsr_parts(Q, "Q", (nx, nx), _square(Q))
    n = len(qp) - 1
    fd, fi, fp = _bsr_parts(F, "F", (nu, nx), (n * nu, n * nx))
    if n * nx <= exact_max_states:
        from .solvers import lqr_cost

        sp = _sp()
        Fm = _bsr((fd, fi, fp), (n * nu, n * nx)).toarray()
        As, Bs = (m.toarray() for m in _swarm(A, B, n))
        Rs = sp.kron(sp.identity(n), R).toarray()
        try:
            J = lqr_cost(As, Bs, _bsr((qd, qi, qp), (n * nx, n * nx)).toarray(), Rs, Fm)
        except _core.NotStabilizingError:
            J = float("inf")
        return SparseCost(float(J), 0.0, "lyapunov")

    def probe(d):
        return _core.lqr_cost_probing(A, B, R, qd, qi, qp, fd, fi, fp, d, tol, max_steps)

    if _core.block_diagonal_margin(A, B, fd, fi, fp) is not None:
        # a block-diagonal closed loop keeps P on Q's pattern: distance 1 is exact
        J, colours, steps, conv, _ = probe(1)
        err = 0.0 if np.isfinite(J) else float("inf")
        return SparseCost(float(J), err, "probing", colours, steps, bool(conv))
    J, colours, steps, conv, _ = probe(distance)
    if not np.isfinite(J):
        return SparseCost(float("inf"), float("inf"), "probing", colours, steps, False)
    J2 = probe(max(distance // 2, 1))[0] if distance > 1 else J
    return SparseCost(float(J), float(abs(J - J2)), "probing", colours, steps, bool(conv))


def stability_margin_sparse(A, B, F, *, dense_max_states: int = 1200) -> float:
    """Discrete stability margin ``1 − ρ(I ⊗ A − (I ⊗ B) F)`` of a block-sparse gain.

    Exact for a block-diagonal gain (the largest of the N agents' own 6×6 spectral radii) and,
    up to ``dense_max_states`` states, from the dense eigenvalues; otherwise from the largest-
    magnitude eigenvalues of the sparse closed loop by ARPACK (implicitly restarted Arnoldi), no
    dense matrix formed. NaN if ARPACK does not converge.
    """
    A = _v.as_f64(A, "A", 2)
    B = _v.as_f64(B, "B", 2)
    dense_max_states = _v.integer(dense_max_states, "dense_max_states", ge=0)
    nx, nu = A.shape[0], B.shape[1]
    r = np.shape(F)[0] if len(np.shape(F)) == 2 else 0
    fd, fi, fp = _bsr_parts(F, "F", (nu, nx), (r, r // nu * nx))
    m = _core.block_diagonal_margin(A, B, fd, fi, fp)
    if m is not None:
        return float(m)
    n = len(fp) - 1
    Fm = _bsr((fd, fi, fp), (n * nu, n * nx))
    As, Bs = _swarm(A, B, n)
    Acl = (As - Bs @ Fm.tocsr()).tocsr()
    if n * nx <= dense_max_states:
        return float(1.0 - np.abs(np.linalg.eigvals(Acl.toarray())).max())
    from scipy.sparse.linalg import ArpackNoConvergence, eigs

    try:
        w = eigs(Acl, k=6, which="LM", tol=1e-10, maxiter=50 * n, return_eigenvectors=False)
    except ArpackNoConvergence:
        return float("nan")
    return float(1.0 - np.abs(w).max())


def agent_controls_sparse(F, x, xbar, ubar, nu: int, nx: int) -> np.ndarray:
    """Per-agent execution of a block-sparse gain: ``u_i = ū_i − Σ_{j ∈ in(i)} F_ij (x_j − x̄_j)``,
    agent i reading only the states of the agents its stored blocks name (the on-board
    controller's kernel, all agents in parallel in the core)."""
    nu = _v.integer(nu, "nu", ge=1)
    nx = _v.integer(nx, "nx", ge=1)
    x = _v.as_f64(x, "x").reshape(-1)
    fd, fi, fp = _bsr_parts(F, "F", (nu, nx), (None, x.shape[0]))
    return _core.agent_controls_sparse(
        fd,
        fi,
        fp,
        x.shape[0] // nx,
        x,
        _v.as_f64(xbar, "xbar").reshape(-1),
        _v.as_f64(ubar, "ubar").reshape(-1),
    )


def block_graph(F, nu: int, nx: int) -> np.ndarray:
    """The information graph of a block-sparse gain as an (E, 2) array of edges ``(i, j)``: agent
    i reads agent j's state (a stored, non-zero block ``F_ij``, ``i ≠ j``)."""
    fd, fi, fp = _bsr_parts(F, "F", (nu, nx))
    rows = np.repeat(np.arange(len(fp) - 1), np.diff(fp))
    nz = np.abs(fd).reshape(len(fi), -1).max(axis=1) > 0
    keep = nz & (rows != fi)
    return np.stack([rows[keep], fi[keep]], axis=1)
