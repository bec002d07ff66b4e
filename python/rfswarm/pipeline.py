"""Decentralized RFS control end to end: iLQR → quadratize → sparse LQR γ path → closed loop.

The centralized RFS gain of iLQR is dense because the L2² term couples every pair of components.
Quadratizing the RFS cost at a design point gives an LQR problem ``Q = ½ ∇²D`` (projected to PSD),
``R̄ = I_N ⊗ R`` on the swarm dynamics ``I_N ⊗ A, I_N ⊗ B``; the discrete sparse-LQR γ path then
turns its optimum into localized and decentralized gains. Each gain is flown on the true agents as
``u_i = ū_i,k − Σ_{j ∈ in(i)} F_ij (x_j − x̄_j,k)``: agent i reads only its in-neighbours' states
(the non-zero blocks of its row of F) plus the shared nominal schedule (x̄, ū) of the formation.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from . import _validate as _v
from .control import IlqrSolution, RfsControlProblem, rfs_ilqr
from .distance import rfs_cost
from .metrics import ospa
from .simulate import agent_controls
from .simulate import fly as fly_agents
from .solvers import dlqr, lqr_cost
from .sparse import SparseLqrPath, sparse_lqr

DESIGN_POINTS = ("formation", "initial")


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

    def control(k: int, x: np.ndarray) -> np.ndarray:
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
        d = rfs_cost(f, problem.desired[k], problem.alpha, 0, l2_weight=problem.l2_weight)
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
    """Metrics of one gain of the path (keys of ``summary.json``)."""

    gamma: float
    F: np.ndarray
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

    def as_dict(self) -> dict:
        return {
            "gamma": self.gamma,
            "nnz": self.nnz,
            "nnz_ratio": self.nnz_ratio,
            "loss": self.loss,
            "J": self.J,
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


@dataclass
class DecentralizedSolution:
    """Result of :func:`decentralize`."""

    problem: RfsControlProblem
    ilqr: IlqrSolution
    design_point: str
    design_step: int
    hessian_min_eigenvalue: float
    hessian_projected: bool
    Q: np.ndarray
    R: np.ndarray
    K_c: np.ndarray
    dlqr_gain_mismatch: float
    path: SparseLqrPath
    cases: list
    timings: dict

    def named_cases(self, target_ratio: float = 0.302) -> dict:
        """The paper's three cases among the stabilizing gains: centralized (γ = 0), localized (nnz
        ratio nearest 30.2 %), decentralized (smallest γ with a block-diagonal gain; None if the path
        has no stabilizing block-diagonal gain)."""
        target_ratio = _v.finite(target_ratio, "target_ratio", ge=0, le=1)
        cen = self.cases[0]
        rest = [c for c in self.cases[1:] if c.stability_margin > 0]  # only gains that can fly
        loc = min(rest, key=lambda c: abs(c.nnz_ratio - target_ratio)) if rest else cen
        bd = [c for c in rest if c.block_diagonal and c.stability_margin > 0]
        dec = min(bd, key=lambda c: c.gamma) if bd else None
        return {"centralized": cen, "localized": loc, "decentralized": dec}


def default_gammas(J_c: float, nnz_c: int, n: int = 27) -> np.ndarray:
    """γ on a log scale relative to the problem: ``J_c / nnz(F_c) · 10^[−12, 1]`` (γ·nnz is then a
    fraction of J_c; losses from 10⁻¹⁶ to a few 10⁻² sit in this range), with γ = 0 first."""
    J_c = _v.finite(J_c, "J_c", ge=0)
    nnz_c = _v.integer(nnz_c, "nnz_c", ge=0)
    n = _v.integer(n, "n", ge=1)
    scale = J_c / max(nnz_c, 1)
    return np.concatenate([[0.0], scale * np.logspace(-12, 1, n)])


def decentralize(
    problem: RfsControlProblem,
    gammas: Optional[Sequence[float]] = None,
    *,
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
    progress: Optional[Callable[[str], None]] = None,
) -> DecentralizedSolution:
    """Decentralize the RFS controller of ``problem`` (see the module docstring).

    ``max_iter`` caps the ADMM iterations per γ, ``ilqr_max_iter`` the iLQR iterations (when no
    ``ilqr_solution`` is given; larger swarms need more than the 12-agent case's ~65).
    ``rho`` is relative: the ADMM penalty is ``rho · J_c / ‖F_c‖²_F``; γ values (default
    :func:`default_gammas`) are absolute.
    ``design_point``: ``"formation"`` (default: the nominal swarm at mid-horizon, in
    formation — where the RFS gain is applied to hold the formation and the inter-agent coupling is
    weak) or ``"initial"`` (the birth configuration, agents intermixed: strong coupling). The closed
    loops start from a true initial state drawn (seeded) from the initial intensity
    (``initial_error``) and see the same seeded process noise (default ``diag(1e-4² m², 1e-6² (m/s)²)``
    per step), so every gain faces the same disturbances.

    Every argument is checked before the iLQR solve (ValueError or TypeError naming it): ``gammas``
    a non-empty 1-D sequence of finite values ≥ 0, ``rho`` finite and > 0, ``max_iter`` and
    ``ilqr_max_iter`` integers ≥ 1, ``seed`` an integer ≥ 0, ``block`` a pair of integers ≥ 1,
    ``process_noise`` a symmetric positive definite (nx, nx) matrix, ``ilqr_solution`` an
    :class:`~rfswarm.IlqrSolution` of ``problem``'s shapes.
    """
    if not isinstance(problem, RfsControlProblem):
        raise TypeError(f"problem: expected an RfsControlProblem, got {type(problem).__name__}")
    design_point = _v.choice(design_point, "design_point", DESIGN_POINTS)
    penalty = _v.choice(penalty, "penalty", ("weighted_l1", "l1", "cardinality"))
    rho = _v.finite(rho, "rho", gt=0)
    max_iter = _v.integer(max_iter, "max_iter", ge=1, le=2**63 - 1)
    ilqr_max_iter = _v.integer(ilqr_max_iter, "ilqr_max_iter", ge=1, le=2**63 - 1)
    seed = _v.integer(seed, "seed", ge=0)
    if progress is not None and not callable(progress):
        raise TypeError(f"progress: expected a callable or None, got {type(progress).__name__}")
    N, nx, nu, T = problem.n_agents, problem.nx, problem.nu, problem.horizon
    if block is not None:
        if isinstance(block, (str, bytes)) or not hasattr(block, "__len__") or len(block) != 2:
            raise ValueError(f"block: expected (rows, cols) of positive integers, got {block!r}")
        block = (_v.integer(block[0], "block[0]", ge=1), _v.integer(block[1], "block[1]", ge=1))
    if gammas is not None:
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
        want = {"X": (T + 1, N * nx), "U": (T, N * nu), "K": (T, N * nu, N * nx)}
        for k, shape in want.items():
            got = np.shape(getattr(ilqr_solution, k))
            if got != shape:
                raise ValueError(
                    f"ilqr_solution: {k} has shape {got}, the problem needs {shape}"
                    f" ({N} agents, {T} steps)"
                )
    say = progress or (lambda s: None)
    timings = {}
    t0 = time.perf_counter()
    if ilqr_solution is None:
        say(f"iLQR: {N} agents, {T} steps ...")
        sol = rfs_ilqr(problem, method="dense", max_iter=ilqr_max_iter)
        say(f"iLQR: {sol.iterations} iterations, converged={sol.converged}, cost {sol.cost:.6g}")
    else:
        sol = ilqr_solution
    timings["ilqr"] = time.perf_counter() - t0
    # quadratize the RFS cost at the design point
    # formation: mid-horizon, where the swarm is in formation and T/2 steps remain, so that the
    # iLQR gain there approximates the stationary gain it is checked against; initial: k = 0
    k_d = T // 2 if design_point == "formation" else 0
    f = problem._mixture_at(k_d, sol.X[k_d])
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
    say(f"sparse LQR: {len(gammas)} values of γ on a {A_s.shape[0]}-state problem ...")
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
    )
    timings["sparse_lqr"] = time.perf_counter() - t1
    nnz_c = int(np.count_nonzero(path.F_c))
    cases = []
    for g in path:
        pat = block_pattern(g.F, nu, nx)
        cases.append(
            DecentralizedCase(
                gamma=g.gamma,
                F=g.F,
                nnz=g.nnz,
                nnz_ratio=g.nnz / nnz_c,
                loss=g.loss,
                J=g.J,
                block_diagonal=bool(not (pat & ~np.eye(N, dtype=bool)).any()),
                links=int((pat & ~np.eye(N, dtype=bool)).sum()),
                stability_margin=g.stability_margin,
                converged=g.converged,
            )
        )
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
            say(f"closed loop {i + 1}/{len(cases)}: γ = {c.gamma:.3g}, nnz = {c.nnz}")
            if c.stability_margin <= 0:
                continue
            cl = fly(problem, sol, c.F, x0, noise)
            c.closed_loop = cl
            c.realized_cost = cl.cost
            c.formation_error = cl.formation_error
            c.delta_v = cl.delta_v.tolist()
            c.delta_v_total = float(cl.delta_v.sum())
            c.execution_mismatch = cl.max_execution_mismatch
        base = cases[0].realized_cost
        for c in cases:
            c.realized_cost_ratio = c.realized_cost / base if np.isfinite(base) else float("nan")
    timings["closed_loop"] = time.perf_counter() - t2
    timings["total"] = time.perf_counter() - t0
    return DecentralizedSolution(
        problem,
        sol,
        design_point,
        k_d,
        lmin,
        projected,
        Qd,
        Rd,
        K_c,
        mismatch,
        path,
        cases,
        timings,
    )
