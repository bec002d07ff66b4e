"""Decentralized RFS control end to end: iLQR → quadratize → sparse gains → closed loop.

The centralized RFS gain of iLQR is dense because the L2² term couples every pair of components.
Quadratizing the RFS cost at a design point gives an LQR problem ``Q = ½ ∇²D`` (projected to PSD),
``R̄ = I_N ⊗ R`` on the swarm dynamics ``I_N ⊗ A, I_N ⊗ B``. Two methods turn it into localized
and decentralized gains: the paper's discrete sparse-LQR γ path (``method="admm"``: dense, up to a
few dozen agents) and localized LQR designs, one small problem per agent over its neighbourhood
(``method="local"``, :mod:`rfswarm.localized`: block-sparse throughout, thousands of agents). Each
gain is flown on the true agents as ``u_i = ū_i,k − Σ_{j ∈ in(i)} F_ij (x_j − x̄_j,k)``: agent i
reads only its in-neighbours' states (the non-zero blocks of its row of F) plus the shared nominal
schedule (x̄, ū) of the formation.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from . import _validate as _v
from .control import AUTO_DENSE_MAX_AGENTS, IlqrSolution, RfsControlProblem, rfs_ilqr
from .distance import rfs_cost
from .localized import (
    PsdWeight,
    agent_controls_sparse,
    block_graph,
    local_gain,
    lqr_cost_sparse,
    psd_weight,
    stability_margin_sparse,
)
from .metrics import ospa
from .simulate import agent_controls
from .simulate import fly as fly_agents
from .solvers import dlqr, lqr_cost
from .sparse import SparseLqrPath, sparse_lqr

DESIGN_POINTS = ("formation", "initial")
METHODS = ("auto", "admm", "local")
# "auto" runs the paper's sparse-LQR γ path up to this many agents (the paper's star) and the
# localized design above: every step of the path solves dense 6N-state Lyapunov equations, so its
# cost grows as N³ (docs/benchmarks.md: the decentralization section times it at 12 and 48 agents)
AUTO_ADMM_MAX_AGENTS = 12


def nearest_psd(H: np.ndarray) -> tuple[np.ndarray, float, bool]:
    """Nearest (Frobenius) PSD matrix by clipping eigenvalues at 0; returns (H⁺, λ_min, projected)."""
    Hs = 0.5 * (H + H.T)
    w, V = np.linalg.eigh(Hs)
    lmin = float(w.min())
    if lmin >= 0:
        return Hs, lmin, False
    return (V * np.maximum(w, 0.0)) @ V.T, lmin, True


def block_pattern(F: np.ndarray, nu: int, nx: int) -> np.ndarray:
    """Boolean (N, N) matrix: block (i, j) of F (nu×nx) is non-zero — an edge j → i."""
    nu = _v.integer(nu, "nu", ge=1)
    nx = _v.integer(nx, "nx", ge=1)
    F = _v.as_f64(F, "F", 2)
    N = F.shape[0] // nu
    if F.shape != (N * nu, N * nx):
        raise ValueError(f"F: expected shape (N·nu, N·nx) with nu = {nu}, nx = {nx}, got {F.shape}")
    return np.abs(F.reshape(N, nu, N, nx)).sum(axis=(1, 3)) > 0


@dataclass
class ClosedLoop:
    """A flown closed loop: states X (T+1 × N·nx), controls U (T × N·nu) and metrics."""

    X: np.ndarray
    U: np.ndarray
    cost: float
    formation_error: float
    delta_v: np.ndarray
    max_execution_mismatch: float


def fly(
    problem: RfsControlProblem, sol: IlqrSolution, F: np.ndarray, x0: np.ndarray, noise: np.ndarray
) -> ClosedLoop:
    """Fly the gain F about the nominal (x̄, ū) from the true initial state x0 with the given
    per-step process noise (T × N·nx), executing per agent and checking it equals the swarm law."""
    N, nx, nu, T = problem.n_agents, problem.nx, problem.nu, problem.horizon
    mism = [0.0]
    sparse = not isinstance(F, np.ndarray)
    # the realized cost: the truncated RFS cost at the structured solver's sizes (relative error
    # ≤ 1e-9 by its bound), the exact one below
    cost_tol = 1e-9 if N > AUTO_DENSE_MAX_AGENTS else 0.0

    def control(k: int, x: np.ndarray) -> np.ndarray:
        if sparse:
            u = agent_controls_sparse(F, x, sol.X[k], sol.U[k], nu, nx)
        else:
            u = agent_controls(F, x, sol.X[k], sol.U[k], nu, nx)
        swarm = sol.U[k] - F @ (x - sol.X[k])
        mism[0] = max(mism[0], float(np.abs(u - swarm).max()))
        return u

    X, U = fly_agents(problem.A, problem.B, x0, T, control, noise)
    mism = mism[0]
    cost = 0.0
    R = problem.R
    for k in range(T + 1):
        f = problem._mixture_at(
            k, X[k]
        )  # the intensity's covariances at step k ("fixed" or propagated)
        d = rfs_cost(
            f, problem.desired[k], problem.alpha, 0, l2_weight=problem.l2_weight, tol=cost_tol
        )
        cost += problem.terminal_weight * d if k == T else d
        if k < T:
            us = U[k].reshape(N, nu)
            cost += float(np.einsum("ni,ij,nj->", us, R, us))
    pos = X[T].reshape(N, nx)[:, :3]
    des = problem.desired[T].means[:, :3]
    ferr = ospa(pos, des, c=10.0, p=2.0)["ospa"]
    dv = np.linalg.norm(U.reshape(T, N, nu), axis=2).sum(axis=0) * problem.dt
    return ClosedLoop(X, U, cost, ferr, dv, mism)


@dataclass
class DecentralizedCase:
    """Metrics of one gain (keys of ``summary.json``).

    ``F`` is a dense array on the ADMM path and a ``scipy.sparse.bsr_array`` of ``nu × nx``
    blocks from the localized design. ``gamma`` is the path's γ (NaN for a localized gain),
    ``hops`` the localized design's neighbourhood (None on the ADMM path and for the centralized
    gain), ``J_error`` an estimate of the absolute error of ``J`` (0 where J is exact) and
    ``J_method`` how J was computed (``"lyapunov"`` or ``"probing"``)."""

    gamma: float
    F: object
    nnz: int
    nnz_ratio: float
    loss: float
    J: float
    block_diagonal: bool
    links: int
    stability_margin: float
    converged: bool
    realized_cost: float = float("nan")
    realized_cost_ratio: float = float("nan")
    formation_error: float = float("nan")
    delta_v: list = field(default_factory=list)
    delta_v_total: float = float("nan")
    execution_mismatch: float = float("nan")
    closed_loop: Optional[ClosedLoop] = None
    hops: Optional[int] = None
    J_error: float = 0.0
    J_method: str = "lyapunov"
    nnz_per_agent: float = float("nan")

    def as_dict(self) -> dict:
        """The metrics by name (``hops`` only for localized gains)."""
        d = {
            "gamma": self.gamma,
            "nnz": self.nnz,
            "nnz_ratio": self.nnz_ratio,
            "nnz_per_agent": self.nnz_per_agent,
            "loss": self.loss,
            "J": self.J,
            "J_error": self.J_error,
            "J_method": self.J_method,
            "block_diagonal": self.block_diagonal,
            "links": self.links,
            "stability_margin": self.stability_margin,
            "converged": self.converged,
            "realized_cost": self.realized_cost,
            "realized_cost_ratio": self.realized_cost_ratio,
            "formation_error": self.formation_error,
            "delta_v": list(map(float, self.delta_v)),
            "delta_v_total": self.delta_v_total,
            "execution_mismatch": self.execution_mismatch,
        }
        if self.hops is not None:
            d["hops"] = self.hops
        return d


@dataclass
class DecentralizedSolution:
    """Result of :func:`decentralize`.

    ``method`` is ``"admm"`` (the γ path ``path``, dense ``Q``, ``R``, ``K_c``) or ``"local"``
    (``path`` None; ``Q`` and ``R`` block-sparse; ``K_c`` the iLQR gain at the design step where
    the dense iLQR ran, else None). ``reference`` names the gain the losses are relative to:
    ``"centralized"`` (the dense LQR gain of the quadratized problem) or, where that was too large
    to compute, ``"hops=H"`` (the localized gain of the widest neighbourhood). ``J_ref`` is its
    cost."""

    problem: RfsControlProblem
    ilqr: IlqrSolution
    design_point: str
    design_step: int
    hessian_min_eigenvalue: float
    hessian_projected: bool
    Q: object
    R: object
    K_c: Optional[np.ndarray]
    dlqr_gain_mismatch: float
    path: Optional[SparseLqrPath]
    cases: list
    timings: dict
    method: str = "admm"
    reference: str = "centralized"
    J_ref: float = float("nan")
    weight: Optional[PsdWeight] = None

    def named_cases(self, target_ratio: float = 0.302) -> dict:
        """The paper's three cases among the stabilizing gains: centralized (γ = 0; None if not
        computed), localized (ADMM: nnz ratio nearest 30.2 %; local: the widest neighbourhood,
        or the nnz ratio nearest ``target_ratio`` when the centralized gain is there),
        decentralized (the smallest γ with a block-diagonal gain, or ``hops = 0``; None if there
        is no stabilizing block-diagonal gain)."""
        target_ratio = _v.finite(target_ratio, "target_ratio", ge=0, le=1)
        cen = self.cases[0] if self.cases and self.cases[0].hops is None else None
        rest = [c for c in self.cases if c is not cen and c.stability_margin > 0]
        bd = [c for c in rest if c.block_diagonal]
        if self.method == "admm":
            loc = min(rest, key=lambda c: abs(c.nnz_ratio - target_ratio)) if rest else cen
            dec = min(bd, key=lambda c: c.gamma) if bd else None
        else:
            wide = [c for c in rest if not c.block_diagonal] or rest
            if cen is not None and wide:
                loc = min(wide, key=lambda c: abs(c.nnz_ratio - target_ratio))
            else:
                loc = max(wide, key=lambda c: c.hops) if wide else None
            dec = min(bd, key=lambda c: c.hops) if bd else None
        return {"centralized": cen, "localized": loc, "decentralized": dec}


def default_gammas(J_c: float, nnz_c: int, n: int = 27) -> np.ndarray:
    """γ on a log scale relative to the problem: ``J_c / nnz(F_c) · 10^[−12, 1]`` (γ·nnz is then a
    fraction of J_c; losses from 10⁻¹⁶ to a few 10⁻² sit in this range), with γ = 0 first."""
    J_c = _v.finite(J_c, "J_c", ge=0)
    nnz_c = _v.integer(nnz_c, "nnz_c", ge=0)
    n = _v.integer(n, "n", ge=1)
    scale = J_c / max(nnz_c, 1)
    return np.concatenate([[0.0], scale * np.logspace(-12, 1, n)])


def _hops_list(hops) -> tuple:
    if hops is None:
        hops = (1, 2)
    if isinstance(hops, (int, np.integer)) and not isinstance(hops, bool):
        hops = (hops,)
    if isinstance(hops, (str, bytes)) or not hasattr(hops, "__iter__"):
        raise ValueError(f"hops: expected an integer ≥ 0 or a sequence of them, got {hops!r}")
    out = {_v.integer(h, "hops", ge=0, le=2**32) for h in hops} | {0}
    return tuple(sorted(out, reverse=True))


def decentralize(
    problem: RfsControlProblem,
    gammas: Optional[Sequence[float]] = None,
    *,
    method: str = "auto",
    hops=None,
    path_method: str = "newton",
    design_point: str = "formation",
    ilqr_solution: Optional[IlqrSolution] = None,
    penalty: str = "weighted_l1",
    rho: float = 10.0,
    max_iter: int = 100,
    ilqr_max_iter: int = 100,
    block: Optional[tuple] = None,
    seed: int = 0,
    initial_error: bool = True,
    process_noise: Optional[np.ndarray] = None,
    simulate: bool = True,
    hessian_tol: float = 1e-9,
    centralized_max_states: int = 1200,
    scheduler: Optional[str] = None,
    workers: Optional[int] = None,
    progress: Optional[Callable[[str], None]] = None,
) -> DecentralizedSolution:
    """Decentralize the RFS controller of ``problem`` (see the module docstring).

    ``method``: ``"admm"`` — the paper's sparse-LQR γ path (ADMM) on the dense quadratized
    problem; ``"local"`` — localized gains, agent i's row block from the LQR problem of its
    neighbourhood within ``hops`` edges of the block-sparse Hessian's graph (``hops``: an integer
    or a sequence, default ``(1, 2)``; ``0``, the fully decentralized gain, is always added), no
    dense matrix formed (:mod:`rfswarm.localized`); ``"auto"`` (default) — ``"admm"`` up to
    ``AUTO_ADMM_MAX_AGENTS`` (12) agents, ``"local"`` above.

    ``path_method`` is the solver of that γ path (:func:`rfswarm.sparse_lqr`'s ``method``):
    ``"newton"`` (default, proximal Newton) or ``"admm"`` (Lin et al.'s ADMM, the paper's).
    ``max_iter`` caps the iterations per γ (ADMM iterations or Newton steps), ``ilqr_max_iter``
    the iLQR iterations (when no ``ilqr_solution`` is given; the 12-agent star converges in about
    10). ``rho`` is relative: the ADMM penalty is ``rho · J_c / ‖F_c‖²_F``; γ values (default
    :func:`default_gammas`) are absolute. ``gammas``, ``penalty``, ``rho``, ``max_iter``,
    ``path_method`` and ``block`` belong to the γ path.
    ``design_point``: ``"formation"`` (default: the nominal swarm at mid-horizon, in
    formation — where the RFS gain is applied to hold the formation and the inter-agent coupling is
    weak) or ``"initial"`` (the birth configuration, agents intermixed: strong coupling). The closed
    loops start from a true initial state drawn (seeded) from the initial intensity
    (``initial_error``) and see the same seeded process noise (default ``diag(1e-4² m², 1e-6² (m/s)²)``
    per step), so every gain faces the same disturbances.

    The local path quadratizes with ``rfs_cost(..., tol=hessian_tol, sparse=True)`` and makes the
    Hessian PSD on its pattern (:func:`rfswarm.localized.psd_weight`); the ADMM path uses the
    exact dense Hessian and its nearest-PSD projection. The local path also computes the
    centralized gain (dense DARE) when the swarm has at most ``centralized_max_states`` states,
    and otherwise measures losses against its widest neighbourhood (``reference``). With
    ``scheduler`` (``"local"`` or a Dask scheduler address, :mod:`rfswarm.distributed`) its
    per-agent designs run on Dask workers (``workers``: the LocalCluster's size); the gains are
    the same.

    Every argument is checked before the iLQR solve (ValueError or TypeError naming it): ``gammas``
    a non-empty 1-D sequence of finite values ≥ 0, ``rho`` finite and > 0, ``max_iter`` and
    ``ilqr_max_iter`` integers ≥ 1, ``seed`` an integer ≥ 0, ``block`` a pair of integers ≥ 1,
    ``process_noise`` a symmetric positive definite (nx, nx) matrix, ``ilqr_solution`` an
    :class:`~rfswarm.IlqrSolution` of ``problem``'s shapes, ``hops`` integers ≥ 0, ``method`` one
    of ``METHODS``.
    """
    if not isinstance(problem, RfsControlProblem):
        raise TypeError(f"problem: expected an RfsControlProblem, got {type(problem).__name__}")
    method = _v.choice(method, "method", METHODS)
    if method == "auto":
        method = "admm" if problem.n_agents <= AUTO_ADMM_MAX_AGENTS else "local"
    design_point = _v.choice(design_point, "design_point", DESIGN_POINTS)
    penalty = _v.choice(penalty, "penalty", ("weighted_l1", "l1", "cardinality"))
    path_method = _v.choice(path_method, "path_method", ("newton", "admm"))
    if penalty == "cardinality" and path_method == "newton":
        raise ValueError(
            'penalty: "cardinality" has no proximal Newton model; use path_method="admm"'
        )
    rho = _v.finite(rho, "rho", gt=0)
    max_iter = _v.integer(max_iter, "max_iter", ge=1, le=2**63 - 1)
    ilqr_max_iter = _v.integer(ilqr_max_iter, "ilqr_max_iter", ge=1, le=2**63 - 1)
    seed = _v.integer(seed, "seed", ge=0)
    hessian_tol = _v.finite(hessian_tol, "hessian_tol", ge=0, lt=1)
    centralized_max_states = _v.integer(centralized_max_states, "centralized_max_states", ge=0)
    hops = _hops_list(hops)
    if scheduler is not None:
        from .distributed import check_scheduler

        check_scheduler(scheduler)
        if method != "local":
            raise ValueError("scheduler: distributes the local method's designs (method='local')")
    if workers is not None:
        workers = _v.integer(workers, "workers", ge=1)
    if progress is not None and not callable(progress):
        raise TypeError(f"progress: expected a callable or None, got {type(progress).__name__}")
    N, nx, nu, T = problem.n_agents, problem.nx, problem.nu, problem.horizon
    if block is not None:
        if isinstance(block, (str, bytes)) or not hasattr(block, "__len__") or len(block) != 2:
            raise ValueError(f"block: expected (rows, cols) of positive integers, got {block!r}")
        block = (_v.integer(block[0], "block[0]", ge=1), _v.integer(block[1], "block[1]", ge=1))
    if gammas is not None:
        if method == "local":
            raise ValueError("gammas: the γ path belongs to method='admm', not 'local'")
        gammas = _v.finite_array(gammas, "gammas", 1, ge=0)
        if gammas.size == 0:
            raise ValueError("gammas: need at least one value of γ")
    if process_noise is not None:
        process_noise = _v.symmetric_matrix(process_noise, "process_noise", nx, definite=True)
    if ilqr_solution is not None:
        if not isinstance(ilqr_solution, IlqrSolution):
            raise TypeError(
                f"ilqr_solution: expected an IlqrSolution, got {type(ilqr_solution).__name__}"
            )
        want = {"X": (T + 1, N * nx), "U": (T, N * nu)}
        if method == "admm":
            want["K"] = (T, N * nu, N * nx)
        for k, shape in want.items():
            got = np.shape(getattr(ilqr_solution, k))
            if got != shape:
                raise ValueError(
                    f"ilqr_solution: {k} has shape {got}, the problem needs {shape}"
                    f" ({N} agents, {T} steps)"
                    + (" (the ADMM path needs the dense iLQR's gains)" if k == "K" else "")
                )
    say = progress or (lambda s: None)
    timings = {}
    t0 = time.perf_counter()
    if ilqr_solution is None:
        say(f"iLQR: {N} agents, {T} steps ...")
        sol = rfs_ilqr(
            problem, method="dense" if method == "admm" else "auto", max_iter=ilqr_max_iter
        )
        say(f"iLQR: {sol.iterations} iterations, converged={sol.converged}, cost {sol.cost:.6g}")
    else:
        sol = ilqr_solution
    timings["ilqr"] = time.perf_counter() - t0
    # formation: mid-horizon, where the swarm is in formation and T/2 steps remain, so that the
    # iLQR gain there approximates the stationary gain it is checked against; initial: k = 0
    k_d = T // 2 if design_point == "formation" else 0
    f = problem._mixture_at(k_d, sol.X[k_d])
    if method == "admm":
        out = _admm(
            problem, sol, f, k_d, gammas, (penalty, path_method), rho, max_iter, block, say,
            timings, t0,
        )  # fmt: skip
    else:
        out = _local(
            problem, sol, f, k_d, hops, hessian_tol, centralized_max_states, say, timings, t0,
            (scheduler, workers),
        )  # fmt: skip
    cases = out.cases
    # closed loops with common random numbers
    t2 = time.perf_counter()
    if simulate:
        rng = np.random.default_rng(seed)
        x0 = problem.initial.means.reshape(-1).copy()
        if initial_error:
            L0 = np.linalg.cholesky(problem.initial.covs[0])
            x0 = x0 + (rng.standard_normal((N, nx)) @ L0.T).reshape(-1) * 0.1
        Wn = np.diag([1e-4**2] * 3 + [1e-6**2] * 3) if process_noise is None else process_noise
        Lw = np.linalg.cholesky(Wn)
        noise = (rng.standard_normal((T, N, nx)) @ Lw.T).reshape(T, N * nx)
        for i, c in enumerate(cases):
            what = f"γ = {c.gamma:.3g}" if c.hops is None else f"hops = {c.hops}"
            say(f"closed loop {i + 1}/{len(cases)}: {what}, nnz = {c.nnz}")
            if not c.stability_margin > 0:
                continue
            cl = fly(problem, sol, c.F, x0, noise)
            c.closed_loop = cl
            c.realized_cost = cl.cost
            c.formation_error = cl.formation_error
            c.delta_v = cl.delta_v.tolist()
            c.delta_v_total = float(cl.delta_v.sum())
            c.execution_mismatch = cl.max_execution_mismatch
        base = min((c.realized_cost for c in cases if np.isfinite(c.realized_cost)), default=np.nan)
        base = cases[0].realized_cost if np.isfinite(cases[0].realized_cost) else base
        for c in cases:
            c.realized_cost_ratio = c.realized_cost / base if np.isfinite(base) else float("nan")
    timings["closed_loop"] = time.perf_counter() - t2
    timings["total"] = time.perf_counter() - t0
    out.timings = timings
    out.design_point = design_point
    return out


def _admm(problem, sol, f, k_d, gammas, penalty, rho, max_iter, block, say, timings, t0):
    penalty, path_method = penalty
    """The paper's path: dense quadratization, dlqr, the ADMM γ path."""
    N, nx, nu = problem.n_agents, problem.nx, problem.nu
    _, _, H = rfs_cost(f, problem.desired[k_d], problem.alpha, 2, l2_weight=problem.l2_weight)
    Hp, lmin, projected = nearest_psd(H)
    A_s = np.kron(np.eye(N), problem.A)
    B_s = np.kron(np.eye(N), problem.B)
    Qd = 0.5 * Hp + 1e-12 * np.trace(Hp) / Hp.shape[0] * np.eye(Hp.shape[0])
    Rd = np.kron(np.eye(N), problem.R)
    F_c, _ = dlqr(A_s, B_s, Qd, Rd)
    K_c = -sol.K[k_d]
    mismatch = float(np.linalg.norm(K_c - F_c) / np.linalg.norm(F_c))
    timings["quadratize"] = time.perf_counter() - t0 - timings["ilqr"]
    # γ path (discrete), tolerances relative to the gain's scale
    nnz_c = int(np.count_nonzero(F_c))
    J_c = lqr_cost(A_s, B_s, Qd, Rd, F_c)  # trace(P(F_c)), B2 = I
    if gammas is None:
        gammas = default_gammas(J_c, nnz_c)
    gammas = np.sort(gammas)
    fscale = float(np.abs(F_c).max())
    say(
        f"sparse LQR ({path_method}): {len(gammas)} values of γ on a {A_s.shape[0]}-state"
        " problem ..."
    )
    t1 = time.perf_counter()
    # ADMM in the problem's own units: ρ relative to J_c/‖F_c‖² (Lin et al.'s ρ = 100 on problems with
    # J ~ 10²–10³ and gains of order 1 is ρ ≈ 1–10 · J_c/‖F_c‖²), tolerances relative to |F_c|
    rho_eff = rho * J_c / float(np.linalg.norm(F_c)) ** 2
    path = sparse_lqr(
        A_s,
        B_s,
        Qd,
        Rd,
        gammas,
        time="discrete",
        penalty=penalty,
        rho=rho_eff,
        eps=1e-4 * fscale,
        max_iter=max_iter,
        F0=F_c,
        block=block,
        reweight_eps=1e-3 * fscale,
        method=path_method,
    )
    timings["sparse_lqr"] = time.perf_counter() - t1
    nnz_c = int(np.count_nonzero(path.F_c))
    cases = []
    for g in path:
        pat = block_pattern(g.F, nu, nx)
        off = pat & ~np.eye(N, dtype=bool)
        cases.append(
            DecentralizedCase(
                gamma=g.gamma,
                F=g.F,
                nnz=g.nnz,
                nnz_ratio=g.nnz / nnz_c,
                loss=g.loss,
                J=g.J,
                block_diagonal=bool(not off.any()),
                links=int(off.sum()),
                stability_margin=g.stability_margin,
                converged=g.converged,
                nnz_per_agent=g.nnz / N,
            )
        )
    return DecentralizedSolution(
        problem, sol, "formation" if k_d else "initial", k_d, lmin, projected, Qd, Rd, K_c,
        mismatch, path, cases, timings, "admm", "centralized", float(path.J_c), None,
    )  # fmt: skip


def _local(problem, sol, f, k_d, hops, hessian_tol, centralized_max_states, say, timings, t0, dist):
    """Localized design on the block-sparse quadratization (:mod:`rfswarm.localized`)."""
    import scipy.sparse as sp

    N, nx, nu = problem.n_agents, problem.nx, problem.nu
    A, B, R = problem.A, problem.B, problem.R
    _, _, Hs = rfs_cost(
        f, problem.desired[k_d], problem.alpha, 2, l2_weight=problem.l2_weight,
        tol=hessian_tol, sparse=True,
    )  # fmt: skip
    w = psd_weight(Hs, nx)
    n = N * nx
    shift = 1e-12 * float(w.H.diagonal().sum()) / n  # the ADMM path's regularization
    Q = sp.bsr_array(0.5 * w.H + shift * sp.identity(n, format="csr"), blocksize=(nx, nx))
    Rs = sp.kron(sp.identity(N), R, format="bsr")
    say(
        f"quadratized: {Q.nnz // (nx * nx)} blocks of {nx}×{nx} ({(Q.nnz // nx**2 - N) / N:.1f}"
        f" neighbours per agent), λ_min(H) = {w.min_eigenvalue:.4g} ({w.min_eigenvalue_method})"
        + (", projected per term" if w.projected else "")
    )
    timings["quadratize"] = time.perf_counter() - t0 - timings["ilqr"]
    cases = []
    K_c, mismatch = None, float("nan")
    if sol.K is not None:
        K_c = -sol.K[k_d]
    t1 = time.perf_counter()
    if n <= centralized_max_states:
        A_s, B_s = np.kron(np.eye(N), A), np.kron(np.eye(N), B)
        F_c, _ = dlqr(A_s, B_s, Q.toarray(), Rs.toarray())
        if K_c is not None:
            mismatch = float(np.linalg.norm(K_c - F_c) / np.linalg.norm(F_c))
        J_c = lqr_cost_sparse(A, B, R, Q, F_c, exact_max_states=n)
        cases.append(
            DecentralizedCase(
                gamma=0.0, F=F_c, nnz=int(np.count_nonzero(F_c)), nnz_ratio=1.0, loss=0.0,
                J=J_c.J, block_diagonal=False, links=N * (N - 1),
                stability_margin=stability_margin_sparse(A, B, F_c, dense_max_states=n),
                converged=True, nnz_per_agent=np.count_nonzero(F_c) / N,
            )
        )  # fmt: skip
        say(f"centralized: dense DARE on {n} states, J = {J_c.J:.6g}")
    nnz_c = cases[0].nnz if cases else N * nu * N * nx
    with contextlib.ExitStack() as stack:
        client = None
        if dist[0] is not None:
            from .distributed import dask_client

            client, where = stack.enter_context(dask_client(*dist))
            say(f"local designs on {where}")
        _local_cases(problem, Q, hops, client, centralized_max_states, nnz_c, cases, say)
    timings["local_design"] = time.perf_counter() - t1
    if cases[0].hops is None:
        ref, J_ref = "centralized", cases[0].J
    else:
        widest = max(cases, key=lambda c: c.hops)
        ref, J_ref = f"hops={widest.hops}", widest.J
    for c in cases:
        c.loss = c.J / J_ref - 1.0 if np.isfinite(c.J) else float("inf")
    return DecentralizedSolution(
        problem, sol, "formation" if k_d else "initial", k_d, w.min_eigenvalue, w.projected, Q,
        Rs, K_c, mismatch, None, cases, timings, "local", ref, float(J_ref), w,
    )  # fmt: skip


def _local_cases(problem, Q, hops, client, centralized_max_states, nnz_c, cases, say):
    """Append one case per neighbourhood size: the gain and its certificates."""
    N, nx, nu = problem.n_agents, problem.nx, problem.nu
    A, B, R = problem.A, problem.B, problem.R
    for h in hops:
        th = time.perf_counter()
        F = local_gain(A, B, R, Q, h, client=client)
        td = time.perf_counter() - th
        cost = lqr_cost_sparse(A, B, R, Q, F, exact_max_states=centralized_max_states)
        margin = stability_margin_sparse(A, B, F, dense_max_states=centralized_max_states)
        nnz = int(F.count_nonzero())
        links = len(block_graph(F, nu, nx))
        cases.append(
            DecentralizedCase(
                gamma=float("nan"), F=F, nnz=nnz, nnz_ratio=nnz / nnz_c, loss=float("nan"),
                J=cost.J, block_diagonal=links == 0, links=links, stability_margin=margin,
                converged=cost.converged, hops=h, J_error=cost.error, J_method=cost.method,
                nnz_per_agent=nnz / N,
            )
        )  # fmt: skip
        say(
            f"hops = {h}: {nnz / N:.0f} gain entries per agent, margin {margin:.4g},"
            f" J = {cost.J:.10g} ± {cost.error:.2g} ({cost.method}), design {td:.1f} s,"
            f" certificates {time.perf_counter() - th - td:.1f} s"
        )
