"""Closing the loop (the paper's Fig. "closedloop"): true agents → sensor → GM-PHD observer → RFS
controller → true agents, with agents that fail and agents that join, clutter and missed detections.

One step k of :func:`simulate`:

1. **Sensor.** Every alive agent is detected with probability ``p_detection``; a detection is its
   state (position and, by default, velocity — relative navigation by carrier-phase differential GNSS
   gives both) plus Gaussian noise; Poisson clutter, uniform over a box about the chief, is added.
2. **Observer.** The GM-PHD filter (Rust core; ``observer="cphd"``: the GM-CPHD filter, which
   carries the distribution of the number of agents beside the intensity) updates the swarm
   intensity with the scan. Its prior is the known deployment (to about the sensor's accuracy);
   its motion model is the CW dynamics with the
   true process noise plus a small manoeuvre noise, and the *known input*: agents broadcast their
   commanded thrust, and each component is predicted with ``B u_s`` of its slot (an extracted
   component: the slot its estimate is assigned to; a light one — a missed agent's remnant, a
   newcomer — the nearest slot without an observed agent). Births at the deployment point, and
   measurement-driven births: a measurement no component explains seeds a light component, so a
   lost agent is re-acquired within a scan or two.
3. **Planner** (receding horizon). The estimated number of agents ``N̂`` is the most frequent
   extracted count over the last ``confirm_steps`` scans (a missed detection or a clutter-born
   estimate changes a single scan's count, not the mode). A scan's count is the observer's own
   estimate: for the PHD the extracted states (components with w > 0.5), for the CPHD the MAP
   cardinality, whose extraction is the means of that many heaviest components. Above 12 agents,
   where some agent is missed in nearly every scan, it is counted per slot instead: the plan's agents minus the slots
   without an estimate within ``association_gate`` for ``confirm_steps`` scans in a row, plus the
   estimates no slot explains in every one of those scans. When ``N̂`` differs from the plan's agent
   count, or the plan runs out, the controller re-plans from the ``N̂`` heaviest components of the
   current intensity: a new desired formation — the star re-generated for ``N̂`` points, its
   rotation phase continued — and a warm-started iLQR on ``min(replan_horizon, remaining)`` steps,
   quadratized and decentralized (sparse LQR at the plan's design point, γ relative to
   ``J_c / nnz(F_c)``, see :class:`ClosedLoopConfig`). Each alive agent takes the slot whose
   nominal initial state is nearest its own (optimal assignment); agents not in the plan
   (newcomers) drift uncontrolled until the next plan.
4. **Control.** Agent ``i`` in slot ``s`` applies ``u_i = ū_s,k − Σ_{j ∈ in(s)} F_sj (x_j − x̄_j,k)``
   where ``x_s`` is its own state (agents know their own state) and ``x_j``, ``j ≠ s``, is the observer's
   estimate assigned to slot ``j`` (optimal assignment of the extracted states to the nominal
   ``x̄_k``, gated at ``association_gate`` m); a slot without an estimate contributes ``x̄_j,k`` (no
   correction). For ``control="centralized"`` ``in(s)`` is every slot; for ``"localized"`` and
   ``"decentralized"`` it is the sparsity pattern of the sparse gain — the agent reads nothing else.
   ``perfect_information=True`` replaces the estimates by the true states of the agents in the slots.
5. **Truth.** ``x⁺ = A x + B u + w``; deaths and births (scheduled times and/or Poisson rates).

Every agent running its own observer on the shared scan computes the same intensity as the one
filter run here; the decentralized variant differs in what each agent *uses* (its in-neighbours).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Callable, Optional

import numpy as np

from . import _validate as _v
from .control import IlqrSolution, RfsControlProblem, rfs_ilqr
from .dynamics import cw_discrete
from .metrics import linear_sum_assignment, ospa
from .mixture import GaussianMixture
from .phd import GmPhdFilter, PhdModel
from .scenarios import (
    PAPER_MEAN_MOTION,
    _lattice_points,
    ring_points,
    rotating_formation,
    star_points,
)
from .simulate import agent_controls, step_agents

CONTROLS = ("centralized", "localized", "decentralized")
OBSERVERS = ("phd", "cphd")
FORMATIONS = ("auto", "star", "ring")
# above this many agents "auto" flies rings (the star of the paper up to it), plans with the
# structured iLQR and designs the gains by the local method (pipeline.AUTO_ADMM_MAX_AGENTS)
LARGE = 12


@dataclass
class ClosedLoopConfig:
    """Settings of a closed-loop run (defaults: the paper's 12-agent star with one failure at
    800 s, one newcomer at 1400 s, clutter and missed detections).

    Relative γ of the sparse gains: ``γ = gamma_rel · J_c / nnz(F_c)`` of each plan's quadratized
    LQR problem. The defaults are where :func:`rfswarm.pipeline.decentralize` finds the paper's
    localized (≈30 % of the entries) and first block-diagonal gain on the 12-agent star
    (``rfswarm reproduce``); carried over to every re-plan so that a plan costs two sparse-LQR solves,
    not a γ path.

    Above 12 agents (``formation="auto"``) the formation is :func:`rfswarm.scenarios.ring_points`
    (concentric rings ``spacing`` m apart, rotating like the star), the agents deploy at rest on
    a jittered cubic lattice of pitch ``spacing`` about ``deploy_point`` (as
    :func:`rfswarm.scenarios.ring_formation`; ``spread`` is the star's cube), the cost's α is
    ``alpha · 12 / N`` (the same ``α·W`` as the 12-agent star), the plans use the structured iLQR
    and the gains come from the local design (:func:`rfswarm.decentralize` with
    ``method="local"``): ``"localized"`` reads the agents within ``localized_hops`` edges of the
    Hessian's graph, ``"decentralized"`` its own state only, ``"centralized"`` is the dense DARE
    gain (up to 200 agents). The observer keeps at most ``max(max_components, 4·N)`` components.

    ``observer``: ``"phd"`` (:class:`rfswarm.GmPhdFilter`) or ``"cphd"``
    (:class:`rfswarm.GmCphdFilter`: Poisson clutter of mean ``clutter_rate`` per scan, so
    ``clutter_rate`` must be > 0; its cardinality distribution runs to :attr:`cardinality_cap`);
    the other settings of the observer are the same for both.

    Construction checks every field (ValueError or TypeError naming it; :func:`simulate` checks
    again, so a field changed in place is caught before a run): counts (``n_agents``,
    ``max_components``, ``confirm_steps``, ``ilqr_max_iter``) integers ≥ 1; ``dt``, ``duration``,
    ``replan_horizon``, standard deviations of the sensor, of the observer's prior and of the
    cost's components, ``association_gate`` and ``control_weight`` finite and > 0 (``duration``
    and ``replan_horizon`` at least one step once rounded to steps of ``dt``); the mean motion,
    rates, weights, spreads, noise levels, radii, thresholds, α and relative γ finite and ≥ 0
    (``merge_threshold`` may be ∞);
    ``p_detection`` and ``p_survival`` in [0, 1]; ``gate_probability`` None or in (0, 1);
    ``observer`` one of :data:`OBSERVERS` (``"cphd"`` with ``clutter_rate`` > 0);
    ``deploy_point`` three finite values, ``clutter_box`` six finite values > 0; every scheduled
    event time finite and at a step ``round(t/dt) ≥ 1``. An event time after ``duration`` falls
    outside the run and does not happen (so that the default events can stand in a shorter run;
    ``rfswarm closed-loop`` refuses such times when they are given). Sequences are stored as
    tuples of floats.
    """

    n_agents: int = 12
    dt: float = 10.0
    duration: float = 2400.0
    mean_motion: float = PAPER_MEAN_MOTION
    # events: scheduled times (s) and Poisson rates (per second, whole swarm)
    death_times: tuple = (800.0,)
    birth_times: tuple = (1400.0,)
    death_rate: float = 0.0
    birth_rate: float = 0.0
    deploy_point: tuple = (0.0, -8.0, 0.0)
    deploy_sigma: float = 0.5
    spread: float = 1.0
    # sensor
    p_detection: float = 0.98
    clutter_rate: float = 2.0
    clutter_box: tuple = (20.0, 20.0, 20.0, 0.05, 0.05, 0.05)
    measure_velocity: bool = True
    sigma_position: float = 0.05
    sigma_velocity: float = 5e-4
    # truth process noise (per step standard deviations)
    process_noise_position: float = 1e-4
    process_noise_velocity: float = 1e-6
    # observer
    p_survival: float = 0.999
    adaptive_birth_weight: float = 0.01
    initial_sigma_position: float = 0.1
    initial_sigma_velocity: float = 1e-3
    birth_weight: float = 0.02
    maneuver_sigma: float = 2e-5
    prune_threshold: float = 1e-5
    merge_threshold: float = 4.0
    max_components: int = 200
    gate_probability: Optional[float] = 0.99999
    observer: str = "phd"
    # planner / controller
    replan_horizon: float = 2400.0
    confirm_steps: int = 8
    association_gate: float = 3.0
    sigma_pos_component: float = 0.5
    sigma_vel_component: float = 0.005
    control_weight: float = 1e9
    alpha: float = 1.0
    outer_radius: float = 5.0
    inner_radius: float = 2.0
    gamma_localized_rel: float = 10**-8.5
    gamma_decentralized_rel: float = 10**-1.5
    ilqr_max_iter: int = 100
    # large swarms (see above)
    formation: str = "auto"
    spacing: float = 3.0
    localized_hops: int = 1

    def __post_init__(self):
        for k, v in self._checked().items():
            setattr(self, k, v)

    def _checked(self) -> dict:
        """The fields, checked and normalized (Python ints, floats, tuples of floats)."""
        f = _v.finite
        out: dict = {}
        for k in ("n_agents", "max_components", "confirm_steps", "ilqr_max_iter"):
            out[k] = _v.integer(getattr(self, k), k, ge=1, le=2**63 - 1)
        out["localized_hops"] = _v.integer(self.localized_hops, "localized_hops", ge=1, le=2**32)
        out["formation"] = _v.choice(self.formation, "formation", FORMATIONS)
        out["observer"] = _v.choice(self.observer, "observer", OBSERVERS)
        positive = (
            "dt",
            "duration",
            "replan_horizon",
            "sigma_position",
            "sigma_velocity",
            "initial_sigma_position",
            "initial_sigma_velocity",
            "association_gate",
            "sigma_pos_component",
            "sigma_vel_component",
            "control_weight",
            "spacing",
        )
        nonnegative = (
            "mean_motion",
            "death_rate",
            "birth_rate",
            "deploy_sigma",
            "spread",
            "clutter_rate",
            "process_noise_position",
            "process_noise_velocity",
            "adaptive_birth_weight",
            "birth_weight",
            "maneuver_sigma",
            "prune_threshold",
            "alpha",
            "outer_radius",
            "inner_radius",
            "gamma_localized_rel",
            "gamma_decentralized_rel",
        )
        for k in positive:
            out[k] = f(getattr(self, k), k, gt=0)
        for k in nonnegative:
            out[k] = f(getattr(self, k), k, ge=0)
        out["merge_threshold"] = f(self.merge_threshold, "merge_threshold", ge=0, allow_inf=True)
        if out["observer"] == "cphd" and not out["clutter_rate"] > 0:
            raise ValueError(
                "clutter_rate: the CPHD observer needs clutter_rate > 0 (Poisson clutter of that"
                f" mean per scan), got {out['clutter_rate']:g}"
            )
        for k in ("p_detection", "p_survival"):
            out[k] = f(getattr(self, k), k, ge=0, le=1)
        g = self.gate_probability
        out["gate_probability"] = None if g is None else f(g, "gate_probability", gt=0, lt=1)
        if not isinstance(self.measure_velocity, (bool, np.bool_)):
            raise TypeError(
                f"measure_velocity: expected a bool, got {type(self.measure_velocity).__name__}"
            )
        out["measure_velocity"] = bool(self.measure_velocity)
        for k, n, lo in (("deploy_point", 3, None), ("clutter_box", 6, 0.0)):
            a = _v.finite_array(getattr(self, k), k, 1, gt=lo)
            if a.shape != (n,):
                raise ValueError(f"{k}: expected {n} values, got shape {a.shape}")
            out[k] = tuple(float(x) for x in a)
        dt = out["dt"]
        for k in ("duration", "replan_horizon"):
            steps = out[k] / dt
            if not steps < 2**53:
                raise ValueError(f"{k}: {out[k]:g} s is too many steps of dt = {dt:g} s")
            if not steps > 0.5:  # round(steps) = 0
                raise ValueError(
                    f"{k}: must be more than half a step (dt = {dt:g} s), got {out[k]:g} s"
                )
        for k in ("death_times", "birth_times"):
            times = _v.finite_array(getattr(self, k), k, 1)
            for t in times:
                if not t / dt > 0.5:  # round(t / dt) = 0: no step
                    raise ValueError(
                        f"{k}: {t:g} s is before the first step; events happen at steps k >= 1"
                        f" of dt = {dt:g} s (t > {dt / 2:g} s)"
                    )
            out[k] = tuple(float(t) for t in times)
        return out

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.dt))

    def rings(self, n: Optional[int] = None) -> bool:
        """Whether ``n`` agents (default ``n_agents``) fly rings (see above)."""
        n = self.n_agents if n is None else n
        return self.formation == "ring" or (self.formation == "auto" and n > LARGE)

    @property
    def component_cap(self) -> int:
        """The observer's component cap: ``max(max_components, 4·n_agents)``."""
        return max(self.max_components, 4 * self.n_agents)

    @property
    def cardinality_cap(self) -> int:
        """The CPHD's largest modelled number of agents:
        ``2·n_agents + 10 + len(birth_times) + ceil(2·birth_rate·duration)`` — the swarm can grow
        by its newcomers (scheduled, and twice the expected Poisson ones), and ``n_agents + 10``
        beyond that leaves the distribution's tail, clutter-born hypotheses included, far from
        the truncation."""
        grow = len(self.birth_times) + int(np.ceil(2.0 * self.birth_rate * self.duration))
        return 2 * self.n_agents + 10 + grow

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Plan:
    """One plan: start step, nominal (X̄, Ū) over its horizon, the gain flown (dense, or a
    ``scipy.sparse.bsr_array`` from the local design), its in-neighbour pattern."""

    start: int
    n_slots: int
    X: np.ndarray
    U: np.ndarray
    F: object
    pattern: np.ndarray
    desired_positions: np.ndarray  # (T+1, n, 3)
    gamma: float
    nnz_ratio: float
    reason: str
    solve_time: float

    @property
    def horizon(self) -> int:
        return self.U.shape[0]

    def readers_of(self, slot: int) -> list:
        """The slots whose information the agent in ``slot`` uses (its in-neighbours)."""
        cache = self.__dict__.setdefault("_readers", {})
        if slot not in cache:
            cache[slot] = [int(j) for j in np.flatnonzero(self.pattern[slot])]
        return cache[slot]

    def diagonal_blocks(self) -> np.ndarray:
        """``F_ss`` of every slot, (n_slots, 3, 6) (a sparse or dense gain)."""
        if "_diag" not in self.__dict__:
            n = self.n_slots
            if isinstance(self.F, np.ndarray):
                F = self.F.reshape(n, 3, n, 6)
                self.__dict__["_diag"] = F[np.arange(n), :, np.arange(n), :]
            else:
                import scipy.sparse as sp

                b = sp.bsr_array(self.F, blocksize=(3, 6))
                b.sort_indices()
                d = np.zeros((n, 3, 6))
                rows = np.repeat(np.arange(n), np.diff(b.indptr))
                on = rows == b.indices
                d[rows[on]] = b.data[on]
                self.__dict__["_diag"] = d
        return self.__dict__["_diag"]


@dataclass
class ClosedLoopResult:
    """Time series and per-agent metrics of one run (see :meth:`summary`)."""

    control: str
    seed: int
    t: np.ndarray
    cardinality_true: np.ndarray
    cardinality_estimated: np.ndarray
    n_extracted: np.ndarray
    ospa_formation: np.ndarray
    ospa_estimate: np.ndarray
    delta_v: dict  # agent id -> m/s
    positions: list  # per step: dict id -> (6,) true state
    estimates: list  # per step: (n, 6) extracted
    controls: list  # per step: dict id -> (3,) control applied
    used_slots: list  # per step: dict id -> sorted slots whose information agent id used
    plans: list
    events: list
    config: ClosedLoopConfig
    wall_time: float

    def summary(self) -> dict:
        dv = np.array(list(self.delta_v.values())) if self.delta_v else np.zeros(0)
        k_end = len(self.t) - 1
        return {
            "control": self.control,
            "observer": self.config.observer,
            "seed": self.seed,
            "t": self.t.tolist(),
            "cardinality_true": self.cardinality_true.tolist(),
            "cardinality_estimated": self.cardinality_estimated.tolist(),
            "n_extracted": self.n_extracted.tolist(),
            "ospa_formation": self.ospa_formation.tolist(),
            "ospa_estimate": self.ospa_estimate.tolist(),
            "delta_v": {str(k): float(v) for k, v in self.delta_v.items()},
            "delta_v_total": float(dv.sum()),
            "delta_v_mean": float(dv.mean()) if dv.size else 0.0,
            "ospa_formation_final": float(self.ospa_formation[k_end]),
            "ospa_formation_mean": float(np.mean(self.ospa_formation)),
            "ospa_estimate_mean": float(np.mean(self.ospa_estimate)),
            "ospa_estimate_p95": float(np.percentile(self.ospa_estimate, 95)),
            "count_error_mean": float(np.mean(np.abs(self.n_extracted - self.cardinality_true))),
            "replans": len(self.plans) - 1,
            "events": self.events,
            "plans": [
                {
                    "start_step": p.start,
                    "t": p.start * self.config.dt,
                    "agents": p.n_slots,
                    "horizon_steps": p.horizon,
                    "gamma": p.gamma,
                    "nnz_ratio": p.nnz_ratio,
                    "reason": p.reason,
                    "solve_time_s": p.solve_time,
                }
                for p in self.plans
            ],
            "wall_time_s": self.wall_time,
        }


def _observer_model(cfg: ClosedLoopConfig, A: np.ndarray, B: np.ndarray) -> PhdModel:
    q = np.diag([cfg.process_noise_position**2] * 3 + [cfg.process_noise_velocity**2] * 3)
    Qf = q + (cfg.maneuver_sigma**2) * (B @ B.T) + 1e-12 * np.eye(6)
    if cfg.measure_velocity:
        H = np.eye(6)
        R = np.diag([cfg.sigma_position**2] * 3 + [cfg.sigma_velocity**2] * 3)
    else:
        H = np.hstack([np.eye(3), np.zeros((3, 3))])
        R = np.diag([cfg.sigma_position**2] * 3)
    dz = H.shape[0]
    box = np.asarray(cfg.clutter_box[:dz], dtype=float)
    vol = float(np.prod(2 * box))
    kappa = cfg.clutter_rate / vol
    bm = np.zeros((1, 6))
    bm[0, :3] = cfg.deploy_point
    bP = np.diag([max(cfg.deploy_sigma, 0.1) ** 2 * 4] * 3 + [0.01**2] * 3)[None]
    birth = GaussianMixture(np.array([cfg.birth_weight]), bm, bP)
    return PhdModel(
        A,
        Qf,
        H,
        R,
        p_survival=cfg.p_survival,
        p_detection=cfg.p_detection,
        clutter_intensity=kappa,
        birth=birth,
    )


def _observer(cfg: ClosedLoopConfig, model: PhdModel, initial: GaussianMixture):
    """The observer of ``cfg.observer`` with the prior ``initial``. The CPHD's prior
    cardinality is the deployment's: exactly ``n_agents`` (the default when none is given, a
    Poisson law of mean Σw, would make the first scans' MAP count a guess)."""
    kw = dict(
        prune_threshold=cfg.prune_threshold,
        merge_threshold=cfg.merge_threshold,
        max_components=cfg.component_cap,
        gate_probability=cfg.gate_probability,
        initial=initial,
    )
    if cfg.observer == "phd":
        return GmPhdFilter(model, **kw)
    from .phd import GmCphdFilter

    rho0 = np.zeros(cfg.cardinality_cap + 1)
    rho0[cfg.n_agents] = 1.0
    return GmCphdFilter(
        model,
        clutter_rate=cfg.clutter_rate,
        max_cardinality=cfg.cardinality_cap,
        initial_cardinality=rho0,
        **kw,
    )


def _desired(cfg: ClosedLoopConfig, n_slots: int, k0: int, T: int) -> tuple[list, np.ndarray]:
    if cfg.rings(n_slots):
        pts = ring_points(n_slots, cfg.spacing)
    else:
        pts = star_points(n_slots, cfg.outer_radius, cfg.inner_radius)
    P = np.diag([cfg.sigma_pos_component**2] * 3 + [cfg.sigma_vel_component**2] * 3)
    covs = np.broadcast_to(P, (n_slots, 6, 6))
    states = [rotating_formation(pts, cfg.mean_motion, (k0 + i) * cfg.dt) for i in range(T + 1)]
    return [GaussianMixture(np.ones(n_slots), s, covs) for s in states], np.array(
        [s[:, :3] for s in states]
    )


def plan_problem(
    cfg: ClosedLoopConfig, start: int, initial_states: np.ndarray
) -> tuple[RfsControlProblem, np.ndarray]:
    """The RFS control problem of a plan from ``initial_states`` (n, 6) at step ``start`` over
    ``min(replan_horizon, remaining)`` steps, and the desired positions (T+1, n, 3)."""
    start = _v.integer(start, "start", ge=0, le=cfg.steps - 1)
    initial_states = _v.finite_array(initial_states, "initial_states", 2)
    if initial_states.shape[0] < 1 or initial_states.shape[1] != 6:
        raise ValueError(
            f"initial_states: expected shape (n, 6), n >= 1, got {initial_states.shape}"
        )
    A, B = cw_discrete(cfg.mean_motion, cfg.dt)
    n = initial_states.shape[0]
    T = min(int(round(cfg.replan_horizon / cfg.dt)), cfg.steps - start)
    P = np.diag([cfg.sigma_pos_component**2] * 3 + [cfg.sigma_vel_component**2] * 3)
    init = GaussianMixture(np.ones(n), initial_states, np.broadcast_to(P, (n, 6, 6)))
    desired, dpos = _desired(cfg, n, start, T)
    problem = RfsControlProblem(
        A=A,
        B=B,
        R=cfg.control_weight * np.eye(3),
        initial=init,
        desired=desired,
        alpha=cfg.alpha * LARGE / n if cfg.rings(n) else cfg.alpha,
        Q=np.zeros((6, 6)),
        covariance="fixed",
        dt=cfg.dt,
        n=cfg.mean_motion,
    )
    return problem, dpos


def make_plan(
    cfg: ClosedLoopConfig,
    control: str,
    start: int,
    initial_states: np.ndarray,
    reason: str,
    solution: Optional[IlqrSolution] = None,
) -> Plan:
    """Plan from ``initial_states`` (n, 6) at step ``start``: iLQR (warm-started by assignment) on
    the desired formation for n agents, then the gain of ``control`` at the plan's design point.
    ``solution``: a precomputed iLQR solution of the same problem (shared between controls)."""
    from .localized import block_graph
    from .pipeline import block_pattern, decentralize

    t0 = time.perf_counter()
    problem, dpos = plan_problem(cfg, start, initial_states)
    large = problem.n_agents > LARGE
    sol = (
        solution
        if solution is not None
        else rfs_ilqr(problem, method="auto" if large else "dense", max_iter=cfg.ilqr_max_iter)
    )
    if large:
        F, gamma, ratio = _decentralize_local(problem, sol, cfg, control, decentralize)
        pat = np.zeros((problem.n_agents, problem.n_agents), dtype=bool)
        e = block_graph(F, 3, 6)
        pat[e[:, 0], e[:, 1]] = True
        pat[np.arange(problem.n_agents), np.arange(problem.n_agents)] = True
    else:
        F, gamma, ratio = _decentralize_rel(problem, sol, cfg, control, decentralize)
        pat = block_pattern(F, 3, 6)
    return Plan(
        start,
        initial_states.shape[0],
        sol.X,
        sol.U,
        F,
        pat,
        dpos,
        gamma,
        ratio,
        reason,
        time.perf_counter() - t0,
    )


def agent_control(
    plan: Plan, slot: int, step: int, own_state: np.ndarray, slot_states: dict
) -> tuple[np.ndarray, list]:
    """Control of the agent in ``slot`` at plan step ``step``:
    ``ū_s − Σ_{j ∈ in(s)} F_sj (x_j − x̄_j)`` with ``x_s = own_state`` and ``x_j = slot_states[j]``
    (``x̄_j`` when absent). Reads ``slot_states`` only at the in-neighbours of ``slot``; returns the
    control and the slots read."""
    xbar = plan.X[step].reshape(-1, 6)
    nb = [int(j) for j in np.flatnonzero(plan.pattern[slot])]
    x = xbar.copy()
    for j in nb:
        x[j] = own_state if j == slot else slot_states.get(j, xbar[j])
    u = agent_controls(
        plan.F[slot * 3 : (slot + 1) * 3], x, xbar, plan.U[step].reshape(-1, 3)[slot], 3, 6
    )
    return u, nb


def _gain_text(plan: Plan) -> str:
    return f"γ = {plan.gamma:.3g}" if np.isfinite(plan.gamma) else "local design"


def _slot_count(
    plan: Plan, step: int, est: np.ndarray, cfg: ClosedLoopConfig, missing
) -> np.ndarray:
    """The planner's evidence at scale, one scan: updates ``missing`` (per slot, the scans in a row
    without an extracted estimate within ``association_gate`` of its nominal) and returns the
    positions of the extracted estimates assigned to no slot (k, 3). Counting extracted estimates alone cannot
    see one failure among hundreds of agents: with p_D = 0.98 about 2 % of them are missed in every
    scan, but the same slot is missed ``confirm_steps`` = 8 times in a row with probability 0.02⁸."""
    xbar = plan.X[min(step, plan.horizon)].reshape(-1, 6)
    a = _assign(est[:, :3], xbar[:, :3], cfg.association_gate)
    seen = np.zeros(plan.n_slots, dtype=bool)
    if a:
        seen[np.fromiter(a.values(), dtype=int, count=len(a))] = True
    missing[seen] = 0
    missing[~seen] += 1
    free = np.ones(est.shape[0], dtype=bool)
    if a:
        free[np.fromiter(a.keys(), dtype=int, count=len(a))] = False
    return est[free, :3]


def _slot_states(plan, step, est, cfg, missing, orphans, n_hat) -> np.ndarray:
    """The start states of a re-plan at scale: each slot that has not vanished contributes its
    assigned estimate or, when missed in this scan, its nominal state (its agent follows it to
    centimetres); then the estimates no slot explains, those seen at about the same place (1 m)
    in the most scans of the window first (newcomers persist, clutter-born estimates do not), up
    to ``n_hat`` states in all. Planning from the heaviest components instead can put a slot on a
    clutter-born or vanished agent's component while a missed agent is left out, and the agent
    given that slot is then metres from its nominal."""
    xbar = plan.X[min(step, plan.horizon)].reshape(-1, 6)
    a = _assign(est[:, :3], xbar[:, :3], cfg.association_gate)
    states = xbar.copy()
    for e, s_ in a.items():
        states[s_] = est[e]
    states = states[missing < cfg.confirm_steps]
    lone = np.array(
        [e for e in range(est.shape[0]) if e not in a], dtype=int
    )  # this scan's orphans
    if lone.size and n_hat > states.shape[0]:
        score = [
            sum(
                bool(o.shape[0]) and np.linalg.norm(o - est[e, :3], axis=1).min() < 1.0
                for o in orphans
            )
            for e in lone
        ]
        take = lone[np.argsort(-np.asarray(score), kind="stable")[: n_hat - states.shape[0]]]
        states = np.vstack([states, est[take]])
    return states


def swarm_controls(plan: Plan, step: int, own_states: dict, slot_states: dict) -> np.ndarray:
    """Every slot's control at plan step ``step`` at once, by the same law as
    :func:`agent_control`: slot s uses its own state ``own_states[s]`` (x̄_s when absent) and
    ``slot_states[j]`` for its in-neighbours j (x̄_j when absent), reading nothing else (the sparse
    gain's stored blocks, executed per agent in the core). Returns (n_slots, 3)."""
    from .localized import agent_controls_sparse

    xbar = plan.X[step].reshape(-1, 6)
    n = xbar.shape[0]
    x = xbar.copy()
    if slot_states:
        idx = np.fromiter(slot_states.keys(), dtype=int, count=len(slot_states))
        x[idx] = np.array([slot_states[j] for j in idx])
    u = agent_controls_sparse(plan.F, x.reshape(-1), xbar.reshape(-1), plan.U[step], 3, 6)
    u = u.reshape(n, 3)
    # each agent's own block on its own state, not on the estimate of it
    own = x.copy()
    if own_states:
        idx = np.fromiter(own_states.keys(), dtype=int, count=len(own_states))
        own[idx] = np.array([own_states[s] for s in idx])
    u -= np.einsum("nij,nj->ni", plan.diagonal_blocks(), own - x)
    return u


def _decentralize_local(problem, sol, cfg, control, decentralize):
    """(F, γ = NaN, nnz ratio) of the requested control by the local design (large swarms)."""
    if control == "centralized":
        dec = decentralize(problem, method="local", hops=0, ilqr_solution=sol, simulate=False)
        c = dec.named_cases()["centralized"]
        if c is None:
            raise ValueError(
                f"control: 'centralized' needs the dense DARE, which is not computed above 200"
                f" agents ({problem.n_agents} here); fly 'localized' or 'decentralized'"
            )
        return c.F, 0.0, 1.0
    hops = cfg.localized_hops if control == "localized" else 0
    dec = decentralize(
        problem, method="local", hops=hops, ilqr_solution=sol, simulate=False,
        centralized_max_states=0,
    )  # fmt: skip
    c = next(c for c in dec.cases if c.hops == hops)
    if not c.stability_margin > 0:
        c = min((d for d in dec.cases if d.stability_margin > 0), key=lambda d: d.nnz)
    return c.F, float("nan"), c.nnz_ratio


def _decentralize_rel(problem, sol, cfg, control, decentralize):
    """(F, γ, nnz ratio) of the requested control at relative γ; falls back to the sparsest
    stabilizing gain found if the requested one does not stabilize."""
    first = decentralize(problem, gammas=[0.0], ilqr_solution=sol, simulate=False)
    c0 = first.cases[0]
    if control == "centralized":
        return c0.F, 0.0, 1.0
    scale = first.path.J_c / max(int(np.count_nonzero(first.path.F_c)), 1)
    rels = [cfg.gamma_localized_rel]
    if control == "decentralized":
        rels.append(cfg.gamma_decentralized_rel)
    dec = decentralize(
        problem, gammas=[0.0] + [r * scale for r in rels], ilqr_solution=sol, simulate=False
    )
    want = dec.cases[-1]
    if want.stability_margin > 0:
        return want.F, want.gamma, want.nnz_ratio
    ok = [c for c in dec.cases if c.stability_margin > 0]
    best = min(ok, key=lambda c: c.nnz)
    return best.F, best.gamma, best.nnz_ratio


def _assign(rows: np.ndarray, cols: np.ndarray, gate: float) -> dict:
    """Optimal assignment of points ``rows`` (a, 3) to ``cols`` (b, 3) on min(d, gate); pairs at
    distance ≥ gate are dropped. Returns {row: col}."""
    if rows.shape[0] == 0 or cols.shape[0] == 0:
        return {}
    D = np.linalg.norm(rows[:, None, :] - cols[None, :, :], axis=2)
    C = np.minimum(D, gate)
    if C.shape[0] <= C.shape[1]:
        col = linear_sum_assignment(C)
        pairs = {i: int(col[i]) for i in range(C.shape[0])}
    else:
        row = linear_sum_assignment(C.T)
        pairs = {int(row[j]): j for j in range(C.shape[1])}
    return {i: j for i, j in pairs.items() if D[i, j] < gate}


def _adaptive_birth(filt, Z: np.ndarray, cfg: ClosedLoopConfig) -> None:
    """Measurement-driven birth (after Ristic, Clark, Vo & Vo 2012): a measurement that no
    component of weight > 0.2 explains (position within 5 σ_p and velocity within 5 σ_v of the
    sensor) seeds a light component at the measured state, so that an agent the observer lost —
    or one that joins away from the deployment point — is re-acquired within a scan or two. A
    clutter measurement's seed is missed at the next scan and pruned. The observer keeps its
    component cap: when the seeds would exceed it, the heaviest components of the intensity and
    the seeds together are kept. The CPHD takes the seeds by ``add_births``, so that its
    cardinality distribution carries them (convolved with a Poisson law of their total weight);
    setting its intensity would leave the distribution unaware of them."""
    mix = filt.intensity
    heavy = mix.weights > 0.2
    M = mix.means[heavy]
    dp = (
        np.linalg.norm(Z[:, None, :3] - M[None, :, :3], axis=2)
        if M.shape[0]
        else np.full((Z.shape[0], 1), np.inf)
    )
    dv = (
        np.linalg.norm(Z[:, None, 3:6] - M[None, :, 3:6], axis=2)
        if M.shape[0]
        else np.full((Z.shape[0], 1), np.inf)
    )
    explained = ((dp < 5 * cfg.sigma_position) & (dv < 5 * cfg.sigma_velocity)).any(axis=1)
    new = Z[~explained]
    if new.shape[0] == 0:
        return
    P = np.diag([(2 * cfg.sigma_position) ** 2] * 3 + [(2 * cfg.sigma_velocity) ** 2] * 3)
    n_old = mix.weights.shape[0]
    w = np.concatenate([mix.weights, np.full(new.shape[0], cfg.adaptive_birth_weight)])
    m = np.vstack([mix.means, new])
    c = np.concatenate([mix.covs, np.broadcast_to(P, (new.shape[0], 6, 6))])
    keep = np.arange(w.shape[0])
    if w.shape[0] > cfg.component_cap:  # keep the observer's cap
        keep = np.sort(np.argsort(-w, kind="stable")[: cfg.component_cap])
    if cfg.observer == "phd":
        filt.intensity = GaussianMixture(w[keep], m[keep], c[keep])
        return
    old, born = keep[keep < n_old], keep[keep >= n_old]
    if old.shape[0] < n_old:  # setting the intensity keeps the cardinality distribution
        filt.intensity = GaussianMixture(w[old], m[old], c[old])
    if born.shape[0]:
        filt.add_births(GaussianMixture(w[born], m[born], c[born]))


def deployment(cfg: ClosedLoopConfig, rng: np.random.Generator) -> np.ndarray:
    """Initial states (n, 6), at rest: positions uniform in ``[−spread, spread]³`` m (the paper's
    birth) or, for rings, a jittered cubic lattice of pitch ``spacing`` (as
    :func:`rfswarm.scenarios.ring_formation`, jitter ±0.2 · spacing)."""
    x0 = np.zeros((cfg.n_agents, 6))
    if cfg.rings():
        x0[:, :3] = _lattice_points(cfg.n_agents, cfg.spacing)
        x0[:, :3] += rng.uniform(-0.2, 0.2, size=(cfg.n_agents, 3)) * cfg.spacing
    else:
        x0[:, :3] = rng.uniform(-cfg.spread, cfg.spread, size=(cfg.n_agents, 3))
    return x0


def _config(config: Optional[ClosedLoopConfig]) -> ClosedLoopConfig:
    """``config`` (default: the defaults), checked again: a field may have been changed in place."""
    if config is None:
        return ClosedLoopConfig()
    if not isinstance(config, ClosedLoopConfig):
        raise TypeError(f"config: expected a ClosedLoopConfig, got {type(config).__name__}")
    config._checked()
    return config


def initial_solution(config: Optional[ClosedLoopConfig] = None, seed: int = 0) -> IlqrSolution:
    """The iLQR solution of the k = 0 plan of ``seed`` (the same for every control)."""
    cfg = _config(config)
    seed = _v.integer(seed, "seed", ge=0)
    x0 = deployment(cfg, np.random.default_rng(seed))
    problem, _ = plan_problem(cfg, 0, x0)
    method = "auto" if cfg.n_agents > LARGE else "dense"
    return rfs_ilqr(problem, method=method, max_iter=cfg.ilqr_max_iter)


def simulate(
    config: Optional[ClosedLoopConfig] = None,
    *,
    control: str = "decentralized",
    seed: int = 0,
    perfect_information: bool = False,
    initial_solution: Optional[IlqrSolution] = None,
    progress: Optional[Callable[[str], None]] = None,
) -> ClosedLoopResult:
    """Run one closed loop (see the module docstring). ``initial_solution``: the iLQR solution of
    the k = 0 plan (:func:`initial_solution`), shared by controls run on the same seed."""
    cfg = _config(config)
    control = _v.choice(control, "control", CONTROLS)
    seed = _v.integer(seed, "seed", ge=0)
    if initial_solution is not None and not isinstance(initial_solution, IlqrSolution):
        raise TypeError(
            f"initial_solution: expected an IlqrSolution, got {type(initial_solution).__name__}"
        )
    if progress is not None and not callable(progress):
        raise TypeError(f"progress: expected a callable or None, got {type(progress).__name__}")
    say = progress or (lambda s: None)
    wall0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    A, B = cw_discrete(cfg.mean_motion, cfg.dt)
    T = cfg.steps
    model = _observer_model(cfg, A, B)
    H, R = model.H, model.R
    dz = H.shape[0]
    Lr = np.linalg.cholesky(R)
    Lw = np.diag([cfg.process_noise_position] * 3 + [cfg.process_noise_velocity] * 3)
    box = np.asarray(cfg.clutter_box[:dz], dtype=float)
    # deployment: the known initial intensity (as in the paper: agents birthed at t = 0)
    x0 = deployment(cfg, rng)
    # the observer's prior: the deployment is known to the ground to about the sensor's accuracy
    # (not the RFS cost's component covariance, which is a shape parameter of the formation cost and,
    # at σ_p = 0.5 m, wider than the spacing of agents birthed in a 2 m cube — the first update would
    # merge neighbours)
    P0 = np.diag([cfg.initial_sigma_position**2] * 3 + [cfg.initial_sigma_velocity**2] * 3)
    truth = {i: x0[i].copy() for i in range(cfg.n_agents)}
    next_id = cfg.n_agents
    filt = _observer(
        cfg,
        model,
        GaussianMixture(np.ones(cfg.n_agents), x0, np.broadcast_to(P0, (cfg.n_agents, 6, 6))),
    )
    plan = make_plan(cfg, control, 0, x0, "initial", solution=initial_solution)
    say(
        f"plan at t = 0: {plan.n_slots} agents, {plan.horizon} steps, {_gain_text(plan)} ({plan.solve_time:.1f} s)"
    )
    plans = [plan]
    slot_of = {
        int(a): int(s)
        for a, s in _assign(x0[:, :3], plan.X[0].reshape(-1, 6)[:, :3], np.inf).items()
    }
    death_steps = sorted(int(round(t / cfg.dt)) for t in cfg.death_times)
    birth_steps = sorted(int(round(t / cfg.dt)) for t in cfg.birth_times)
    events = []
    series = {
        k: np.zeros(T + 1) for k in ("card_true", "card_est", "n_ext", "ospa_form", "ospa_est")
    }
    delta_v = {i: 0.0 for i in truth}
    positions, estimates, controls, used = [], [], [], []
    counts: list = []
    missing = np.zeros(plan.n_slots, dtype=int)  # scans in a row without an estimate, per slot
    orphans: list = []  # per scan, the positions of the estimates no slot explains
    offsets = None
    for k in range(T + 1):
        # 1. sensor
        ids = sorted(truth)
        X = np.array([truth[i] for i in ids]).reshape(-1, 6)
        det = rng.random(len(ids)) < cfg.p_detection
        Zd = X[det] @ H.T + rng.standard_normal((int(det.sum()), dz)) @ Lr.T
        nc = rng.poisson(cfg.clutter_rate)
        Zc = rng.uniform(-box, box, size=(nc, dz))
        Z = np.vstack([Zd, Zc])
        Z = Z[rng.permutation(Z.shape[0])]
        # 2. observer (k = 0: the deployment intensity is the prior; update only)
        if k > 0:
            filt.predict(offsets=offsets)
        filt.update(Z)
        if cfg.adaptive_birth_weight > 0 and Z.shape[0] and cfg.measure_velocity:
            _adaptive_birth(filt, Z, cfg)
        # the observer's estimate: PHD, the components with w > 0.5; CPHD, the means of its MAP
        # cardinality's heaviest components (so the count below is that cardinality)
        est = filt.extract()
        series["card_true"][k] = len(ids)
        series["card_est"][k] = filt.cardinality
        series["n_ext"][k] = est.shape[0]
        series["ospa_est"][k] = ospa(est[:, :3], X[:, :3], c=5.0, p=2.0)["ospa"]
        kk = k - plan.start
        series["ospa_form"][k] = ospa(
            X[:, :3], plan.desired_positions[min(kk, plan.horizon)], c=10.0, p=2.0
        )["ospa"]
        positions.append({i: truth[i].copy() for i in ids})
        estimates.append(est.copy())
        if k == T:
            break
        # 3. planner
        # N̂: the most frequent extracted count over the last confirm_steps scans (a missed
        # detection removes one agent from a single scan's extraction, a clutter-born estimate adds
        # one; neither lasts), ties to the larger count
        if plan.n_slots > LARGE:
            orphans.append(_slot_count(plan, kk, est, cfg, missing))
            counts.append(len(orphans[-1]))
        else:
            counts.append(est.shape[0])
        window = counts[-cfg.confirm_steps :]
        if plan.n_slots > LARGE:
            # vanished slots (no estimate within the gate for confirm_steps scans) and estimates
            # that no slot explains in every scan of the window (a clutter-born one lasts a scan)
            gone = int((missing >= cfg.confirm_steps).sum())
            n_hat = plan.n_slots - gone + min(window)
        else:
            n_hat = max(set(window), key=lambda c: (window.count(c), c))
        reason = None
        if len(window) >= cfg.confirm_steps and n_hat != plan.n_slots and n_hat > 0:
            reason = f"estimated agents {plan.n_slots} -> {n_hat}"
        elif kk >= plan.horizon:
            reason = "horizon"
        if reason is not None:
            # plan from the N̂ heaviest components of the current intensity (an agent missed in this
            # very scan keeps a light component that extraction would skip)
            w_now, m_now = filt.intensity.weights, filt.intensity.means
            top = np.argsort(-w_now, kind="stable")[:n_hat]
            start_states = m_now[np.sort(top)] if reason != "horizon" else est
            if plan.n_slots > LARGE:
                start_states = _slot_states(plan, kk, est, cfg, missing, orphans, n_hat)
            plan = make_plan(cfg, control, k, start_states, reason)
            plans.append(plan)
            counts, orphans = [], []
            missing = np.zeros(plan.n_slots, dtype=int)
            kk = 0
            # each alive agent takes the slot nearest its own state
            own = np.array([truth[i][:3] for i in ids]).reshape(-1, 3)
            a = _assign(own, plan.X[0].reshape(-1, 6)[:, :3], np.inf)
            slot_of = {ids[r]: int(c) for r, c in a.items()}
            say(
                f"re-plan at t = {k * cfg.dt:.0f} s ({reason}): {plan.n_slots} agents, {plan.horizon} steps, "
                f"{_gain_text(plan)} ({plan.solve_time:.1f} s)"
            )
        # 4. control
        xbar = plan.X[kk].reshape(-1, 6)
        ubar = plan.U[kk].reshape(-1, 3)
        ae = _assign(est[:, :3], xbar[:, :3], cfg.association_gate)
        if perfect_information:
            slot_state = {s: truth[a] for a, s in slot_of.items()}
        else:
            slot_state = {s: est[e] for e, s in ae.items()}
        u_all, used_k = {}, {}
        if plan.n_slots > LARGE:
            u_slots = swarm_controls(
                plan, kk, {s: truth[a] for a, s in slot_of.items()}, slot_state
            )
        for a in ids:
            s = slot_of.get(a)
            if s is None:  # not in the plan (a newcomer): uncontrolled until the next plan
                u_all[a], used_k[a] = np.zeros(3), []
                continue
            if plan.n_slots > LARGE:
                u_all[a], used_k[a] = u_slots[s], plan.readers_of(s)
            else:
                u_all[a], used_k[a] = agent_control(plan, s, kk, truth[a], slot_state)
        # the observer's known input: agents broadcast their commanded thrust. Each component takes
        # B u_s of the slot s that the one-to-one estimate assignment above gave its nearest extracted
        # estimate (an extracted component is its own nearest, at distance 0); a component with no
        # assigned estimate within the gate takes the slot whose nominal position is nearest.
        # (Nearest-nominal alone confuses agents that are closer to each other than to their
        # nominals — e.g. at birth in a 2 m cube — and a wrong command loses the track.)
        cm = filt.means
        offsets = np.zeros_like(cm)
        if cm.shape[0] and xbar.shape[0]:
            u_slot = ubar.copy()
            for a, s_ in slot_of.items():
                if a in u_all:
                    u_slot[s_] = u_all[a]
            comp_slot = np.full(cm.shape[0], -1)
            for e, s_ in ae.items():  # extracted components: exactly their estimate's slot
                hit = np.flatnonzero(np.all(cm == est[e], axis=1))
                comp_slot[hit] = s_
            rest = np.flatnonzero(comp_slot < 0)
            if rest.size:
                # the others (a missed agent's light remnant, a newborn): the nearest slot without
                # an observed agent this scan, else the nearest slot
                free = np.array(sorted(set(range(xbar.shape[0])) - set(ae.values())), dtype=int)
                for pool in (free, np.arange(xbar.shape[0])):
                    if rest.size == 0 or pool.size == 0:
                        continue
                    Dn = np.linalg.norm(cm[rest, None, :3] - xbar[pool][None, :, :3], axis=2)
                    nn = np.argmin(Dn, axis=1)
                    ok = Dn[np.arange(rest.size), nn] < cfg.association_gate
                    comp_slot[rest[ok]] = pool[nn[ok]]
                    rest = rest[~ok]
            has = comp_slot >= 0
            offsets[has] = u_slot[comp_slot[has]] @ B.T
        controls.append({a: u_all[a].copy() for a in ids})
        used.append(used_k)
        # 5. truth
        stepped = (
            step_agents(
                A,
                B,
                np.concatenate([truth[a] for a in ids]),
                np.concatenate([u_all[a] for a in ids]),
            ).reshape(-1, 6)
            if ids
            else np.zeros((0, 6))
        )
        for r, a in enumerate(ids):
            truth[a] = stepped[r] + Lw @ rng.standard_normal(6)
            delta_v[a] += float(np.linalg.norm(u_all[a])) * cfg.dt
        n_death = death_steps.count(k + 1) + rng.poisson(cfg.death_rate * cfg.dt)
        for _ in range(min(n_death, len(truth))):
            victim = int(rng.choice(sorted(truth)))
            del truth[victim]
            slot_of.pop(victim, None)
            events.append({"t": (k + 1) * cfg.dt, "step": k + 1, "event": "death", "agent": victim})
            say(f"t = {(k + 1) * cfg.dt:.0f} s: agent {victim} fails")
        n_birth = birth_steps.count(k + 1) + rng.poisson(cfg.birth_rate * cfg.dt)
        for _ in range(n_birth):
            xb = np.zeros(6)
            xb[:3] = np.asarray(cfg.deploy_point) + cfg.deploy_sigma * rng.standard_normal(3)
            truth[next_id] = xb
            delta_v[next_id] = 0.0
            events.append(
                {"t": (k + 1) * cfg.dt, "step": k + 1, "event": "birth", "agent": next_id}
            )
            say(f"t = {(k + 1) * cfg.dt:.0f} s: agent {next_id} joins")
            next_id += 1
    t = np.arange(T + 1) * cfg.dt
    return ClosedLoopResult(
        control,
        seed,
        t,
        series["card_true"],
        series["card_est"],
        series["n_ext"],
        series["ospa_form"],
        series["ospa_est"],
        delta_v,
        positions,
        estimates,
        controls,
        used,
        plans,
        events,
        cfg,
        time.perf_counter() - wall0,
    )


def simulate_cases(
    config: Optional[ClosedLoopConfig] = None,
    *,
    seed: int = 0,
    controls: Sequence[str] = CONTROLS,
    progress=None,
) -> dict:
    """The three controls on the same seed (common random numbers: same deployment, noise, clutter
    and events as long as the runs see the same draws; the k = 0 plan's iLQR is shared)."""
    if isinstance(controls, str):
        raise TypeError(f"controls: expected a sequence of control names, got the str {controls!r}")
    controls = tuple(controls)
    for c in controls:
        _v.choice(c, "controls", CONTROLS)
    sol0 = initial_solution(config, seed)
    return {
        c: simulate(config, control=c, seed=seed, initial_solution=sol0, progress=progress)
        for c in controls
    }


def simulate_observers(
    config: Optional[ClosedLoopConfig] = None,
    *,
    seed: int = 0,
    controls: Sequence[str] = CONTROLS,
    observers: Sequence[str] = OBSERVERS,
    progress=None,
) -> dict:
    """Every control with every observer on the same seed: ``{observer: {control: result}}``
    (``config`` with its ``observer`` field replaced). The runs draw the same random numbers —
    deployment, detections, noise, clutter and events depend on the seed and the true agents
    alive, not on the observer or the control — and share the k = 0 plan's iLQR."""
    from dataclasses import replace

    cfg = _config(config)
    for name, names, options in (
        ("controls", controls, CONTROLS),
        ("observers", observers, OBSERVERS),
    ):
        if isinstance(names, str):
            raise TypeError(f"{name}: expected a sequence of names, got the str {names!r}")
        if not tuple(names):
            raise ValueError(f"{name}: at least one is needed")
        for x in names:
            _v.choice(x, name, options)
    cfgs = {o: replace(cfg, observer=o) for o in observers}  # checks each (the CPHD's clutter)
    sol0 = initial_solution(cfg, seed)
    return {
        o: {
            c: simulate(c_, control=c, seed=seed, initial_solution=sol0, progress=progress)
            for c in controls
        }
        for o, c_ in cfgs.items()
    }
