"""The flight-software profile from Python: write agent packages, and run the on-board code.

:func:`export_agent_package` writes what the ground computes and one agent flies — its row of the
sparse gain (in-neighbour blocks only), its nominal control schedule, its in-neighbours' nominal
states, the desired formation and the observer's GM-PHD parameters — in the versioned, CRC-32
checked little-endian format of ``docs/flight.md``, written and read by the Rust core only
(``rfswarm::onboard::{write_package, read_package}``): the C interface (``rust/rfswarm-ffi``) and
:class:`AgentController` / :class:`OnboardObserver` here read the same bytes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Union

import numpy as np

from . import _core
from ._validate import finite, integer
from .mixture import GaussianMixture
from .phd import PhdModel


def _plan_arrays(solution, case: str):
    """(X̄ (T+1, N·6), Ū (T, N·3), F (N·3, N·6), formation positions (T+1, N, 3), dt, n) of a
    decentralized solution (:func:`rfswarm.decentralize`) or a closed-loop plan."""
    if hasattr(solution, "ilqr") and hasattr(solution, "named_cases"):
        named = solution.named_cases()
        if case not in named:
            raise ValueError(f"case: must be one of {tuple(named)}, got {case!r}")
        c = named[case]
        if c is None:
            raise ValueError(
                f"case: the solution has no {case!r} gain (none stabilizing on its γ path)"
            )
        prob = solution.problem
        form = np.array([g.means[:, :3] for g in prob.desired])
        return solution.ilqr.X, solution.ilqr.U, c.F, form, prob.dt, prob.n, prob
    if hasattr(solution, "F") and hasattr(solution, "desired_positions"):
        return solution.X, solution.U, solution.F, solution.desired_positions, None, None, None
    raise TypeError(
        "solution: expected a DecentralizedSolution (rfswarm.decentralize) or a closed-loop Plan"
    )


def export_agent_package(
    solution,
    slot: int,
    *,
    case: str = "decentralized",
    observer: Optional[PhdModel] = None,
    prune_threshold: float = 1e-5,
    merge_threshold: float = 4.0,
    max_components: int = 100,
    max_measurements: int = 50,
    gate_probability: Optional[float] = 0.99999,
    clutter_rate: Optional[float] = None,
    max_cardinality: Optional[int] = None,
    u_max: Optional[float] = None,
    dt: Optional[float] = None,
    path: Union[str, Path, None] = None,
) -> bytes:
    """The agent package of ``slot`` (bytes; also written to ``path`` if given).

    ``solution``: a :class:`~rfswarm.pipeline.DecentralizedSolution` (``case`` picks its
    centralized / localized / decentralized gain) or a closed-loop ``Plan``. ``observer``: the
    on-board GM-PHD model (constant clutter intensity, no spawn terms); default the closed-loop
    observer of :class:`~rfswarm.closed_loop.ClosedLoopConfig` on the solution's CW dynamics.
    ``u_max``: per-axis thrust bound (m/s²) the controller clamps to (None: no clamp).
    ``clutter_rate`` (mean clutter points per scan) with ``max_cardinality``: the on-board
    observer is the cardinalized filter (GM-CPHD, as :class:`~rfswarm.GmCphdFilter`; package
    format version 2); both None (default): the GM-PHD.
    """
    X, U, F, form, sdt, n_mean, prob = _plan_arrays(solution, case)
    X, U, F = (np.asarray(a, dtype=float) for a in (X, U, F))
    T = U.shape[0]
    N = F.shape[0] // 3
    if F.shape != (3 * N, 6 * N) or X.shape != (T + 1, 6 * N) or U.shape != (T, 3 * N):
        raise ValueError(f"solution: inconsistent shapes X {X.shape}, U {U.shape}, F {F.shape}")
    if isinstance(slot, bool) or not isinstance(slot, (int, np.integer)) or not 0 <= slot < N:
        raise ValueError(f"slot: must be an integer in [0, {N}), got {slot!r}")
    slot = int(slot)
    step = dt if dt is not None else sdt
    if step is None:
        raise ValueError("dt: required for a plan without a problem (the step length, s)")
    if observer is None:
        from .closed_loop import ClosedLoopConfig, _observer_model
        from .dynamics import cw_discrete

        cfg = ClosedLoopConfig()
        A, B = cw_discrete(n_mean if n_mean is not None else cfg.mean_motion, step)
        observer = _observer_model(cfg, A, B)
    if not isinstance(observer, PhdModel):
        raise TypeError(f"observer: expected a PhdModel, got {type(observer).__name__}")
    if callable(observer.clutter_intensity):
        raise ValueError(
            "observer: the on-board observer takes a constant clutter intensity, not a callable"
        )
    if observer.spawn:
        raise ValueError("observer: spawn terms are not part of the on-board observer")
    if u_max is not None and not (np.isfinite(u_max) and u_max > 0):
        raise ValueError(f"u_max: must be finite and > 0, got {u_max}")
    blocks = np.abs(F[3 * slot : 3 * slot + 3].reshape(3, N, 6)).sum(axis=(0, 2)) > 0
    blocks[slot] = True
    nb = np.flatnonzero(blocks)
    gains = np.stack([F[3 * slot : 3 * slot + 3, 6 * j : 6 * j + 6] for j in nb])
    u_nom = U[:, 3 * slot : 3 * slot + 3]
    x_nom = np.stack([X[:T, 6 * j : 6 * j + 6] for j in nb], axis=1)  # (T, n_in, 6)
    form = np.asarray(form, dtype=float)[:, :, :3]
    if form.shape != (T + 1, N, 3):
        raise ValueError(f"solution: formation of shape {form.shape}, expected {(T + 1, N, 3)}")
    b = observer.birth
    obs = {
        "F": observer.F,
        "Q": observer.Q,
        "H": observer.H,
        "R": observer.R,
        "p_survival": float(observer.p_survival),
        "p_detection": float(observer.p_detection),
        "clutter_intensity": float(observer._kappa),
        "birth_weights": b.weights,
        "birth_means": b.means,
        "birth_covs": b.covs,
        "prune_threshold": float(prune_threshold),
        "merge_threshold": float(merge_threshold),
        "max_components": integer(max_components, "max_components", ge=1, le=65536),
        "max_measurements": integer(max_measurements, "max_measurements", ge=1, le=65536),
        "gate_probability": None if gate_probability is None else float(gate_probability),
    }
    if (clutter_rate is None) != (max_cardinality is None):
        raise ValueError(
            "clutter_rate, max_cardinality: give both (the cardinalized observer) or neither"
        )
    if clutter_rate is not None:
        obs["clutter_rate"] = finite(clutter_rate, "clutter_rate", gt=0)
        obs["max_cardinality"] = integer(max_cardinality, "max_cardinality", ge=1, le=65536)
        if not obs["clutter_intensity"] > 0:
            raise ValueError(
                "observer: the cardinalized observer needs a clutter intensity > 0, got"
                f" {obs['clutter_intensity']}"
            )
    # the core writes the format (and reads it back: SPD, ranges, finiteness, ...)
    data = _core.write_agent_package(
        slot,
        N,
        float(step),
        None if u_max is None else float(u_max),
        [int(j) for j in nb],
        np.ascontiguousarray(gains),
        np.ascontiguousarray(u_nom),
        np.ascontiguousarray(x_nom),
        np.ascontiguousarray(form),
        obs,
    )
    if path is not None:
        Path(path).write_bytes(data)
    return data


def read_agent_package(data: bytes) -> dict:
    """Parse and validate a package with the Rust reader (ValueError naming the fault otherwise)."""
    if isinstance(data, (str, Path)):
        data = Path(data).read_bytes()
    return _core.read_agent_package(bytes(data))


class AgentController:
    """The on-board controller of one agent (Rust ``rfswarm::onboard::AgentController``):
    ``control(k, own, states, available)`` → u (3,), with ``states`` (n_in, 6) in the order of
    ``neighbours`` (the own slot's row is ignored) and ``available`` (n_in,) booleans.

    Threads: nothing in the controller changes after construction, so one controller may be
    called from several threads at once (``docs/design.md``, "Python threads")."""

    def __init__(self, data: bytes):
        self._core = _core.AgentControllerCore(bytes(data))

    @property
    def slot(self) -> int:
        return self._core.slot

    @property
    def neighbours(self) -> list:
        return self._core.neighbours

    @property
    def horizon(self) -> int:
        return self._core.horizon

    def control(self, k: int, own, states, available=None) -> np.ndarray:
        st = np.ascontiguousarray(states, dtype=np.float64)
        av = [True] * len(self.neighbours) if available is None else [bool(a) for a in available]
        return self._core.control(int(k), np.ascontiguousarray(own, dtype=np.float64), st, av)


class OnboardObserver:
    """The fixed-capacity on-board observer of a package (Rust ``FixedPhd``): the GM-PHD, or
    the cardinalized GM-CPHD when the package carries ``clutter_rate`` and ``max_cardinality``
    (then ``cardinality`` is the distribution's mean, ``cardinality_map`` its mode and
    ``extract`` the MAP estimate).

    Threads: an observer belongs to one thread at a time, like :class:`~rfswarm.GmPhdFilter`: a
    call from another thread that overlaps a running one on the same observer raises
    ``RuntimeError`` ("Already borrowed" or "Already mutably borrowed") without touching it; use
    one observer per thread, or a lock (``docs/design.md``, "Python threads")."""

    def __init__(self, data: bytes, initial: Optional[GaussianMixture] = None):
        self._core = _core.FixedPhdCore(bytes(data))
        if initial is not None:
            self._core.set_intensity(initial.weights, initial.means, initial.covs)

    def step(self, Z, *, predict: bool = True) -> dict:
        return self._core.step(np.ascontiguousarray(Z, dtype=np.float64), predict)

    @property
    def intensity(self) -> GaussianMixture:
        return GaussianMixture._trusted(*self._core.intensity())

    @property
    def cardinality(self) -> float:
        return self._core.cardinality

    @property
    def cardinality_map(self) -> int:
        """The MAP number of agents (the PHD: ``floor(Σ w + 0.5)``)."""
        return self._core.cardinality_map

    @property
    def cardinality_distribution(self) -> Optional[np.ndarray]:
        """The cardinalized observer's P(n), n = 0..max_cardinality (None for the PHD)."""
        return self._core.cardinality_distribution()

    @cardinality_distribution.setter
    def cardinality_distribution(self, pmf) -> None:
        self._core.set_cardinality(np.ascontiguousarray(pmf, dtype=np.float64))

    def extract(self) -> np.ndarray:
        return self._core.extract()
