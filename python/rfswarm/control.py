"""RFS control by iLQR: drive a Gaussian-mixture swarm into a desired (time-varying) formation.

The component means follow identical per-agent linear dynamics ``m⁺ = A m + B u`` (CW), the
controls minimize ``Σ_k u_kᵀ (I ⊗ R) u_k + D(ν_k, ν_des,k) + w_T D(ν_T, ν_des,T)`` with ``D`` the
RFS cost (L2² + α·quadratic). The heavy lifting (backward/forward passes, cost Hessians) is the
Rust core; this module holds the problem description and the policy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from . import _core
from . import _validate as _v
from ._validate import as_f64, as_scalar
from .mixture import GaussianMixture


@dataclass
class RfsControlProblem:
    """An RFS control problem over the horizon ``T = len(desired) − 1`` steps of ``dt`` seconds.

    Attributes
    ----------
    A, B : per-agent discrete dynamics (nx×nx, nx×nu)
    R : per-agent control weight (nu×nu, SPD)
    initial : GaussianMixture — the swarm intensity at k = 0 (one component per agent)
    desired : list of GaussianMixture — the desired intensity at k = 0..T (same number of
        components at every k)
    alpha : weight of the quadratic term of the RFS cost
    Q : process noise of the covariance propagation ``P⁺ = A P Aᵀ + Q`` (used when
        ``covariance == "propagate"``)
    covariance : ``"fixed"`` (the covariances stay at their initial values, as for an observer
        holding a steady-state covariance) or ``"propagate"`` (the paper's open-loop prediction)
    terminal_weight : weight ``w_T`` of the terminal distance
    l2_weight : weight λ of the L2² part of the RFS cost (1 in the paper; 0: pure quadratic tracking)
    dt : step length (s); n : mean motion (rad/s), for reference

    Construction checks every argument (ValueError or TypeError naming it): A square and finite,
    B (nx, nu) finite, R symmetric positive definite, Q symmetric positive semidefinite, the
    mixtures' dimensions and counts, ``alpha``, ``terminal_weight``, ``l2_weight`` and ``n``
    finite and ≥ 0, ``dt`` finite and > 0.
    """

    A: np.ndarray
    B: np.ndarray
    R: np.ndarray
    initial: GaussianMixture
    desired: list
    alpha: float = 1.0
    Q: Optional[np.ndarray] = None
    covariance: str = "fixed"
    terminal_weight: float = 1.0
    dt: float = 10.0
    n: float = 0.0
    meta: dict = field(default_factory=dict)
    l2_weight: float = 1.0
    # derived data, rebuilt on demand: the prepared core problem and the propagated covariances
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        # every argument is checked here, before anything is built (ValueError/TypeError naming it)
        self.A = _v.finite_array(self.A, "A", 2)
        nx = self.A.shape[0]
        if self.A.shape != (nx, nx) or nx < 1:
            raise ValueError(f"A: expected a square (nx, nx) matrix, got shape {self.A.shape}")
        self.B = _v.finite_array(self.B, "B", 2)
        if self.B.shape[0] != nx or self.B.shape[1] < 1:
            raise ValueError(f"B: expected shape ({nx}, nu) with nu >= 1, got {self.B.shape}")
        nu = self.B.shape[1]
        self.R = _v.symmetric_matrix(self.R, "R", nu, definite=True)
        if self.Q is None:
            self.Q = np.zeros((nx, nx))
        self.Q = _v.symmetric_matrix(self.Q, "Q", nx, definite=False)
        if not isinstance(self.initial, GaussianMixture):
            raise TypeError("initial: expected a GaussianMixture")
        if self.initial.n_components < 1:
            raise ValueError("initial: the swarm intensity needs at least one component")
        if self.initial.dim != nx:
            raise ValueError(f"initial: dimension {self.initial.dim} does not match A ({nx}×{nx})")
        self.desired = list(self.desired)
        if len(self.desired) < 2:
            raise ValueError("desired: need the desired mixture at k = 0..T with T >= 1")
        for k, g in enumerate(self.desired):
            if not isinstance(g, GaussianMixture):
                raise TypeError(f"desired: entry {k} is not a GaussianMixture")
            if g.dim != self.initial.dim:
                raise ValueError(
                    f"desired: entry {k} has dimension {g.dim}, the initial intensity {self.initial.dim}"
                )
            if g.n_components != self.desired[0].n_components:
                raise ValueError(
                    f"desired: entry {k} has {g.n_components} components, entry 0 has "
                    f"{self.desired[0].n_components} (the number must not change with k)"
                )
        if self.covariance not in ("fixed", "propagate"):
            raise ValueError(f'covariance: must be "fixed" or "propagate", got {self.covariance!r}')
        self.alpha = _v.finite(self.alpha, "alpha", ge=0)
        self.terminal_weight = _v.finite(self.terminal_weight, "terminal_weight", ge=0)
        self.l2_weight = _v.finite(self.l2_weight, "l2_weight", ge=0)
        self.dt = _v.finite(self.dt, "dt", gt=0)
        self.n = _v.finite(self.n, "n", ge=0)
        if not isinstance(self.meta, dict):
            raise TypeError(f"meta: expected a dict, got {type(self.meta).__name__}")

    def __getstate__(self) -> dict:
        # pickles and copies carry the problem, not its derived data (the core object is not
        # picklable; it is rebuilt on first use)
        state = self.__dict__.copy()
        state["_cache"] = {}
        return state

    @property
    def horizon(self) -> int:
        """Number of steps T."""
        return len(self.desired) - 1

    @property
    def n_agents(self) -> int:
        return self.initial.n_components

    @property
    def nx(self) -> int:
        return self.A.shape[0]

    @property
    def nu(self) -> int:
        return self.B.shape[1]

    @property
    def times(self) -> np.ndarray:
        """Times t_k = k·dt (s), k = 0..T."""
        return np.arange(self.horizon + 1) * self.dt

    def desired_means(self, k: int) -> np.ndarray:
        """The desired component means at step k, shape (J, nx)."""
        return self.desired[k].means

    def with_initial(self, initial: GaussianMixture) -> RfsControlProblem:
        """The same problem from another initial intensity."""
        return RfsControlProblem(
            self.A,
            self.B,
            self.R,
            initial,
            self.desired,
            self.alpha,
            self.Q,
            self.covariance,
            self.terminal_weight,
            self.dt,
            self.n,
            dict(self.meta),
            self.l2_weight,
        )

    def _depends_on(self) -> tuple:
        """What derived data depends on: the dynamics and weights by value (they are small and
        may be changed in place), the mixtures by identity (they are immutable)."""
        return (
            self.A.tobytes(),
            self.B.tobytes(),
            self.R.tobytes(),
            self.Q.tobytes(),
            self.A.shape,
            self.B.shape,
            self.alpha,
            self.l2_weight,
            self.terminal_weight,
            self.covariance,
        )

    def _cached(self, name: str, build):
        """``build()`` cached under ``name`` until an attribute it depends on changes (the
        mixtures are held by the cache, so their identities cannot be reused meanwhile)."""
        key = (self._depends_on(), (self.initial, *self.desired))
        entry = self._cache.get(name)
        stale = (
            entry is None
            or entry[0][0] != key[0]
            or len(entry[0][1]) != len(key[1])
            or any(x is not y for x, y in zip(entry[0][1], key[1]))
        )
        if stale:
            entry = (key, build())
            self._cache[name] = entry
        return entry[1]

    def _core(self):
        """The problem prepared once in the Rust core (validated, every stage cost factored);
        rebuilt when an attribute it depends on changes."""

        def build():
            i = self.initial
            return _core.RfsControlProblemCore(
                self.A,
                self.B,
                self.R,
                self.Q,
                i.weights,
                i.means,
                i.covs,
                np.stack([g.weights for g in self.desired]),
                np.stack([g.means for g in self.desired]),
                np.stack([g.covs for g in self.desired]),
                self.alpha,
                self.l2_weight,
                self.terminal_weight,
                self.covariance == "propagate",
            )

        return self._cached("core", build)

    def _structured_core(self, tol: float):
        """The problem prepared for the structured solver (truncated stage costs of tolerance
        ``tol``), cached per tolerance like :meth:`_core`."""

        def build():
            i = self.initial
            return _core.StructuredProblemCore(
                self.A,
                self.B,
                self.R,
                self.Q,
                i.weights,
                i.means,
                i.covs,
                np.stack([g.weights for g in self.desired]),
                np.stack([g.means for g in self.desired]),
                np.stack([g.covs for g in self.desired]),
                self.alpha,
                self.l2_weight,
                self.terminal_weight,
                self.covariance == "propagate",
                tol,
            )

        return self._cached(f"structured:{tol!r}", build)

    def cost(self, U) -> tuple[float, np.ndarray, np.ndarray]:
        """``(J, X, ∇_U J)`` of the control sequence U (T × N·nu): the total cost, the rolled-out
        stacked means and the gradient w.r.t. the controls (adjoint method)."""
        return self._core().cost(as_f64(U, "U", 2))

    def stage_cost_hessian(self, k: int, X_k) -> tuple[float, np.ndarray, np.ndarray]:
        """RFS cost value, gradient and Hessian at step k for stacked means ``X_k`` (N·nx)."""
        from .distance import rfs_cost

        f = self._mixture_at(k, X_k)
        return rfs_cost(f, self.desired[k], self.alpha, 2, l2_weight=self.l2_weight)

    def covariances_at(self, k: int) -> np.ndarray:
        """Component covariances at step k (J, nx, nx): the initial ones, or propagated
        ``P⁺ = A P Aᵀ + Q`` when ``covariance == "propagate"`` (cached)."""
        if self.covariance != "propagate":
            return self.initial.covs
        cache = self._cached("covariances", lambda: [self.initial.covs])
        while len(cache) <= k:
            prev = GaussianMixture._trusted(self.initial.weights, self.initial.means, cache[-1])
            cache.append(prev.propagate(self.A, Q=self.Q).covs)
        return cache[k]

    def _mixture_at(self, k: int, X_k) -> GaussianMixture:
        x = as_f64(X_k, "X_k").reshape(self.n_agents, self.nx)
        return GaussianMixture(self.initial.weights, x, self.covariances_at(k))


@dataclass(frozen=True)
class IlqrSolution:
    """iLQR result: nominal ``X`` (T+1 × N·nx), ``U`` (T × N·nu), gains ``K`` (T × N·nu × N·nx),
    feedforward ``k`` (T × N·nu), ``cost_history``, ``iterations``, ``converged``.

    Policy (the paper's sign): ``u = ū_k + K_k (x − x̄_k)`` about the nominal; the paper's iteration
    update ``ū_k + k_k + K_k (x − x̄_k)`` is ``policy(k, x, feedforward=True)``.

    ``method`` is the solver that produced it (``"dense"`` or ``"sparse"``). The structured
    (``"sparse"``) solver forms no gains: ``K`` and ``k`` are ``None`` (at N = 1000 the dense gains
    would be 35 GB; flown gains come from :func:`rfswarm.decentralize`), ``mu`` is NaN, and
    ``cg_iterations`` and ``grad_norm`` (‖∇_U J‖₂ at the returned controls, free components under
    thrust limits) report its inner work and stationarity.
    """

    X: np.ndarray
    U: np.ndarray
    K: Optional[np.ndarray]
    k: Optional[np.ndarray]
    cost_history: np.ndarray
    iterations: int
    converged: bool
    mu: float
    method: str = "dense"
    cg_iterations: int = 0
    grad_norm: float = float("nan")

    @property
    def cost(self) -> float:
        return float(self.cost_history[-1])

    def policy(self, step: int, x, *, feedforward: bool = False) -> np.ndarray:
        """The time-varying feedback law at ``step`` for the stacked state ``x``:
        ``ū_k + K_k (x − x̄_k)`` about the converged nominal, which it reproduces exactly when
        ``x = x̄``. ``feedforward=True`` adds ``k_k`` (the paper's update ``ū + k + K(x − x̄)``, i.e.
        one more full iLQR step; ``k ≈ 0`` at convergence). A ``"sparse"`` solution has no gains
        (ValueError)."""
        if self.K is None:
            raise ValueError(
                "policy: this solution has no feedback gains (method='sparse' forms none); solve"
                " with method='dense' or design gains with rfswarm.decentralize"
            )
        u = self.U[step] + self.K[step] @ (np.asarray(x, dtype=float) - self.X[step])
        return u + self.k[step] if feedforward else u


#: ``rfs_ilqr(method="auto")`` uses the dense iLQR up to this many agents and the structured
#: solver above (the dense solver's gains are what the sparse-LQR decentralization needs at the
#: paper's size; its cost grows as N³ per step).
AUTO_DENSE_MAX_AGENTS = 24


def rfs_ilqr(
    problem: RfsControlProblem,
    *,
    method: str = "auto",
    U0=None,
    warm_start: str = "assignment",
    max_iter: int = 100,
    tol_cost: float = 1e-7,
    tol_grad: float = 1e-6,
    mu0: float = 0.0,
    u_max: Optional[float] = None,
    tol: float = 1e-9,
    max_cg: int = 200,
    progress: Optional[Callable[[str], None]] = None,
) -> IlqrSolution:
    """Solve the RFS control problem (Rust core).

    ``method``: ``"dense"`` is iLQR with dense value functions and gains (the paper's method:
    O(N³) per step, for swarms of tens of agents); ``"sparse"`` is the structured solver for large
    swarms — trust-region Newton–CG on the controls with Hessian–vector products by a forward
    sweep, the block-sparse stage-cost Hessians (truncated with ``tol``, see
    :func:`rfswarm.rfs_cost`) and an adjoint sweep, preconditioned by N per-agent Riccati sweeps
    (``docs/large_swarms.md``); ``"auto"`` (default) picks ``"dense"`` up to
    ``AUTO_DENSE_MAX_AGENTS`` agents and ``"sparse"`` above. Both minimize the same cost (up to
    the truncation) and use the same stopping rules ``tol_cost`` (relative reduction of an
    accepted step) and ``tol_grad`` (step small relative to the controls).

    ``U0``: initial controls (T × N·nu). Without it, ``warm_start="assignment"`` (default) starts from
    :func:`assignment_warm_start` — from zero controls the L2² term of far-apart narrow Gaussians has a
    vanishing gradient and the quadratic term pulls every agent to the formation's centroid, so iLQR
    crawls — and ``warm_start="zero"`` starts from zero controls.

    ``u_max``: per-axis thrust bound ``|u| ≤ u_max`` (m/s²) on every control component. Dense: a
    box-constrained QP in the backward pass (projected Newton, Tassa, Mansard & Todorov 2014) with
    feedback on the free subspace, the forward pass clamped to the box. Sparse: components on a bound
    whose gradient points outward are held, CG runs on the others and trial points are projected.

    ``tol``, ``max_cg``: the sparse method's truncation tolerance and CG iterations per Newton step.
    ``progress``: a callable receiving one line per iteration (iteration, cost, gradient norm, CG
    iterations, trust radius, elapsed time) from the sparse method.
    """
    if not isinstance(problem, RfsControlProblem):
        raise TypeError("problem: expected an RfsControlProblem")
    method = _v.choice(method, "method", ("auto", "dense", "sparse"))
    if warm_start not in ("assignment", "zero"):
        raise ValueError(f'warm_start: must be "assignment" or "zero", got {warm_start!r}')
    umax = None if u_max is None else as_scalar(u_max, "u_max")
    if umax is not None and not (np.isfinite(umax) and umax > 0):
        raise ValueError(f"u_max: must be finite and > 0, got {umax}")
    if (
        isinstance(max_iter, bool)
        or not isinstance(max_iter, (int, np.integer))
        or not 1 <= max_iter < 2**63
    ):
        raise ValueError(f"max_iter: must be a positive integer below 2**63, got {max_iter!r}")
    tols = (
        _v.finite(tol_cost, "tol_cost", ge=0),
        _v.finite(tol_grad, "tol_grad", ge=0),
        _v.finite(mu0, "mu0", ge=0),
    )
    trunc = _v.finite(tol, "tol", ge=0)
    max_cg = _v.integer(max_cg, "max_cg", ge=1, le=2**63 - 1)
    if progress is not None and not callable(progress):
        raise TypeError(f"progress: expected a callable or None, got {type(progress).__name__}")
    if method == "auto":
        method = "dense" if problem.n_agents <= AUTO_DENSE_MAX_AGENTS else "sparse"
    U0 = None if U0 is None else as_f64(U0, "U0", 2)
    if method == "sparse":
        core = problem._structured_core(trunc)
        if U0 is None and warm_start == "assignment" and problem.n_agents > 1:
            U0 = assignment_warm_start(problem, u_max=umax)
        out = core.solve(
            U0,
            int(max_iter),
            tols[0],
            tols[1],
            max_cg,
            umax,
            progress,
        )
        return IlqrSolution(
            X=out["X"],
            U=out["U"],
            K=None,
            k=None,
            cost_history=out["cost_history"],
            iterations=out["iterations"],
            converged=out["converged"],
            mu=float("nan"),
            method="sparse",
            cg_iterations=out["cg_iterations"],
            grad_norm=out["grad_norm"],
        )
    if U0 is None and warm_start == "assignment" and problem.n_agents > 1:
        U0 = assignment_warm_start(problem, u_max=umax)
    out = problem._core().solve(U0, int(max_iter), *tols, umax)
    return IlqrSolution(**out)


def simulate_policy(
    problem: RfsControlProblem,
    solution: IlqrSolution,
    x0=None,
    *,
    process_noise=None,
    rng: Optional[np.random.Generator] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Apply ``u = ū_k + K_k (x − x̄_k)`` to the true agents from ``x0`` (default: the
    initial means). ``process_noise`` (nx×nx covariance per agent) adds seeded Gaussian noise.
    Returns states (T+1 × N·nx) and controls (T × N·nu)."""
    from .simulate import fly

    N, nx = problem.n_agents, problem.nx
    x = problem.initial.means.reshape(-1) if x0 is None else as_f64(x0, "x0").reshape(-1)
    if x.shape[0] != N * nx:
        raise ValueError(f"x0: expected {N * nx} values, got {x.shape[0]}")
    T = problem.horizon
    noise = None
    if process_noise is not None:
        L = np.linalg.cholesky(as_f64(process_noise, "process_noise", 2))
        rng = rng if rng is not None else np.random.default_rng(0)
        # one (nx, N) draw per step, in step order
        draws = rng.standard_normal((T, nx, N))
        noise = np.stack([(L @ draws[k]).T.reshape(-1) for k in range(T)])
    return fly(problem.A, problem.B, x, T, solution.policy, noise)


def greedy_assignment(cost: np.ndarray) -> np.ndarray:
    """Assign rows to columns greedily by increasing cost (row i gets column ``out[i]``; rows beyond
    the number of columns get −1; equal costs in row-major order). A warm-start heuristic, not an
    optimal assignment. One sort of the entries in the core: O(N² log N)."""
    c = _v.finite_array(cost, "cost", 2)
    return _core.greedy_assignment(c)


def _assignment(problem: RfsControlProblem) -> np.ndarray:
    """Greedy assignment of agents to desired components at k = 0 by the distance of their
    positions (the first three coordinates; all of them below three)."""
    m0 = problem.initial.means
    g0 = problem.desired[0].means
    p = min(3, problem.nx)
    cost = np.empty((m0.shape[0], g0.shape[0]))
    # in blocks of rows: no N×M×3 temporary at thousands of agents
    for r in range(0, m0.shape[0], 256):
        d = m0[r : r + 256, None, :p] - g0[None, :, :p]
        cost[r : r + 256] = np.linalg.norm(d, axis=2)
    return greedy_assignment(cost)


def assignment_warm_start(
    problem: RfsControlProblem, *, max_iter: int = 200, u_max: Optional[float] = None
) -> np.ndarray:
    """An initial control sequence for :func:`rfs_ilqr`: assign each agent to a desired component
    (greedy on the distance between initial and desired means at k = 0), solve the single-agent RFS
    problem of every agent with its own target (each is well conditioned) by iLQR in the core, in
    parallel over agents, and stack the controls. The RFS cost itself is assignment-free; this only
    picks the basin iLQR starts in. Both methods of :func:`rfs_ilqr` start from it.

    ``max_iter`` caps each single-agent solve. The default lets them converge: for the paper's
    12-agent star about 30–105 iterations each. A cap of 50 stops eight of the twelve
    unconverged at large regularization, and a warm start from unconverged solves (with the swarm
    solve's iteration count and final cost) moves with rounding-level changes of the kernels; from
    converged single-agent solves the swarm iLQR converges in 9 iterations to a 2 % lower cost."""
    i = problem.initial
    return _core.assignment_warm_start(
        problem.A,
        problem.B,
        problem.R,
        problem.Q,
        i.weights,
        i.means,
        i.covs,
        np.stack([g.weights for g in problem.desired]),
        np.stack([g.means for g in problem.desired]),
        np.stack([g.covs for g in problem.desired]),
        problem.alpha,
        problem.l2_weight,
        problem.terminal_weight,
        problem.covariance == "propagate",
        _assignment(problem).tolist(),
        _v.integer(max_iter, "max_iter", ge=1, le=2**63 - 1),
        u_max,
    )
