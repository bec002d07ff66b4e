"""Multi-target scenarios for the GM-PHD filter: seeded truth with births, deaths and spawns, and
measurement sets with missed detections and Poisson clutter uniform in a box.

Steps are numbered ``k = 0, …, n_steps − 1`` (step 0 is the first scan, "scan 1" in Vo & Ma).
Between steps every live target moves by ``x' = F x + w``, ``w ~ N(0, Q_truth)`` (``Q_truth``
defaults to the model's ``Q``; a singular PSD ``Q`` — the textbook constant-velocity model — is
sampled through its eigen-decomposition). At step k:

1. each target alive at k − 1 either dies (its explicit ``death`` step is k, or, without one, with
   probability ``1 − p_survival``) or moves;
2. the configured births of step k appear at their given state;
3. the configured spawns of step k appear at their parent's state at step k plus ``offset``
   (a spawn whose parent is not alive at k is skipped and listed in ``meta["skipped_spawns"]``);
4. optionally, a Poisson number (mean ``Σ w``) of random births drawn from ``random_births``;
5. every live target is detected with probability ``p_detection``: ``z = H x + v``,
   ``v ~ N(0, R)``; ``Poisson(clutter_rate)`` clutter points are drawn uniformly in the box
   ``[clutter_low, clutter_high]``; detections and clutter are shuffled together.

Identities: the configured births get ids ``0 … B−1`` (list order), the configured spawns
``B … B+S−1`` (list order), random births the following ids in order of appearance. Everything is
drawn from one ``numpy.random.Generator`` seeded by ``seed``, so a scenario is a pure function of
its arguments.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from .mixture import GaussianMixture

__all__ = [
    "TargetBirth",
    "TargetSpawn",
    "TargetScenario",
    "simulate_targets",
    "cv_model",
    "vo_ma_linear_2d",
    "vo_ma_model",
    "constant_velocity_3d",
]


@dataclass(frozen=True)
class TargetBirth:
    """A target that appears at ``step`` with state ``state`` (dx,).

    ``death``: the first step at which it is gone (present on ``[step, death)``); ``None`` lets it
    die at random, surviving each step with the scenario's ``p_survival``."""

    step: int
    state: Any
    death: Optional[int] = None


@dataclass(frozen=True)
class TargetSpawn:
    """A target spawned at ``step`` from target ``parent`` (an id): its state is the parent's state
    at ``step`` plus ``offset`` (dx,). ``death`` as in :class:`TargetBirth`."""

    step: int
    parent: int
    offset: Any
    death: Optional[int] = None


@dataclass
class TargetScenario:
    """A simulated multi-target scenario and the model it was drawn from.

    Attributes
    ----------
    truth : list of (n_k, dx) arrays — the states of the targets alive at step k, sorted by id.
    truth_ids : list of (n_k,) int arrays — their identities.
    measurements : list of (M_k, dz) arrays — detections and clutter, shuffled together.
    origins : list of (M_k,) int arrays — the target id of each measurement, −1 for clutter.
    n_clutter : (n_steps,) int array — the number of clutter points of each scan.
    F, Q, H, R, p_survival, p_detection, clutter_rate, clutter_low, clutter_high : the model.
    Q_truth : the process noise the truth was propagated with (``Q`` unless stated otherwise).
    birth : GaussianMixture — the filter's birth intensity for this scenario (may be empty).
    spawn : list of ``(w_β, F_β, d_β, Q_β)`` — the filter's spawn terms (may be empty).
    initial : GaussianMixture or None — the filter's initial intensity, if the scenario has one.
    """

    truth: list
    truth_ids: list
    measurements: list
    origins: list
    n_clutter: np.ndarray
    F: np.ndarray
    Q: np.ndarray
    H: np.ndarray
    R: np.ndarray
    p_survival: float
    p_detection: float
    clutter_rate: float
    clutter_low: np.ndarray
    clutter_high: np.ndarray
    Q_truth: np.ndarray
    birth: GaussianMixture
    spawn: list = field(default_factory=list)
    initial: Optional[GaussianMixture] = None
    dt: float = 1.0
    seed: Optional[int] = None
    name: str = "targets"
    meta: dict = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return len(self.truth)

    @property
    def dx(self) -> int:
        return int(self.F.shape[0])

    @property
    def dz(self) -> int:
        return int(self.H.shape[0])

    @property
    def cardinality(self) -> np.ndarray:
        """The true number of targets at every step, (n_steps,)."""
        return np.array([x.shape[0] for x in self.truth], dtype=np.int64)

    @property
    def clutter_volume(self) -> float:
        return float(np.prod(self.clutter_high - self.clutter_low))

    @property
    def clutter_intensity(self) -> float:
        """κ = clutter_rate / volume of the clutter box (points per unit measurement volume)."""
        return float(self.clutter_rate / self.clutter_volume)

    def n_detections(self) -> np.ndarray:
        """The number of target-originated measurements of every scan, (n_steps,)."""
        return np.array([int((o >= 0).sum()) for o in self.origins], dtype=np.int64)

    def phd_model(self):
        """The ``rfswarm.PhdModel`` of this scenario (its F, Q, H, R, p_s, p_d, uniform clutter
        intensity, birth and spawn terms)."""
        import rfswarm  # late: the filter module may be imported after this one

        return rfswarm.PhdModel(
            self.F,
            self.Q,
            self.H,
            self.R,
            p_survival=self.p_survival,
            p_detection=self.p_detection,
            clutter_intensity=self.clutter_intensity,
            birth=self.birth,
            spawn=list(self.spawn) if self.spawn else None,
        )


# ------------------------------------------------------------------------------------------------
# validation helpers
# ------------------------------------------------------------------------------------------------


def _mat(x, name, shape=None) -> np.ndarray:
    a = np.array(x, dtype=np.float64, copy=True)
    if a.ndim != 2 or (shape is not None and a.shape != shape):
        want = f"{shape}" if shape is not None else "a 2-D array"
        raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    return a


def _prob(p, name) -> float:
    v = float(p)
    if not 0.0 <= v <= 1.0:
        raise ValueError(f"{name}: expected a probability in [0, 1], got {p!r}")
    return v


def _noise_factor(Q: np.ndarray, name: str) -> np.ndarray:
    """G with G Gᵀ = Q for a symmetric PSD Q (eigen-decomposition; singular Q allowed)."""
    if not np.allclose(
        Q, Q.T, rtol=1e-12, atol=1e-12 * max(1.0, float(np.abs(Q).max(initial=0.0)))
    ):
        raise ValueError(f"{name}: must be symmetric")
    lam, V = np.linalg.eigh(0.5 * (Q + Q.T))
    scale = max(1.0, float(np.abs(lam).max(initial=0.0)))
    if lam.size and lam.min() < -1e-10 * scale:
        raise ValueError(
            f"{name}: must be positive semidefinite (smallest eigenvalue {lam.min():.3g})"
        )
    return V * np.sqrt(np.clip(lam, 0.0, None))


def _state(x, dx, name) -> np.ndarray:
    a = np.array(x, dtype=np.float64).reshape(-1)
    if a.shape != (dx,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected a finite state of length {dx}, got shape {np.shape(x)}")
    return a


# ------------------------------------------------------------------------------------------------
# the simulator
# ------------------------------------------------------------------------------------------------


def simulate_targets(
    F,
    Q,
    H,
    R,
    *,
    n_steps: int,
    p_survival: float = 1.0,
    p_detection: float = 1.0,
    clutter_rate: float = 0.0,
    clutter_low=None,
    clutter_high=None,
    births: Sequence[TargetBirth] = (),
    spawns: Sequence[TargetSpawn] = (),
    random_births: Optional[GaussianMixture] = None,
    Q_truth=None,
    birth_model: Optional[GaussianMixture] = None,
    spawn_model: Optional[Sequence] = None,
    initial: Optional[GaussianMixture] = None,
    dt: float = 1.0,
    seed: Optional[int] = 0,
    name: str = "targets",
) -> TargetScenario:
    """Simulate truth and measurements (see the module docstring for the exact sequence).

    Parameters
    ----------
    F (dx, dx), Q (dx, dx) PSD, H (dz, dx), R (dz, dz) SPD : the linear-Gaussian model.
    n_steps : number of scans.
    p_survival : per-step survival probability of targets without an explicit ``death``.
    p_detection : detection probability.
    clutter_rate, clutter_low (dz,), clutter_high (dz,) : Poisson clutter, uniform in the box.
    births, spawns : the configured :class:`TargetBirth` / :class:`TargetSpawn` events.
    random_births : optional birth intensity: Poisson(Σw) births per step, each from a component
        chosen with probability ∝ w, state ~ N(m, P).
    Q_truth : process noise of the truth (default ``Q``; zeros for noiseless straight lines).
    birth_model, spawn_model, initial : what the filter should be given, stored in the scenario
        (``birth_model`` defaults to ``random_births``, else to an empty mixture).
    seed : seed of the ``numpy.random.Generator``.
    """
    F = _mat(F, "F")
    dx = F.shape[0]
    if F.shape != (dx, dx):
        raise ValueError(f"F: expected a square matrix, got {F.shape}")
    Q = _mat(Q, "Q", (dx, dx))
    H = _mat(H, "H")
    dz = H.shape[0]
    if H.shape != (dz, dx):
        raise ValueError(f"H: expected shape (dz, {dx}), got {H.shape}")
    R = _mat(R, "R", (dz, dz))
    Qt = Q if Q_truth is None else _mat(Q_truth, "Q_truth", (dx, dx))
    G_truth = _noise_factor(Qt, "Q_truth" if Q_truth is not None else "Q")
    _noise_factor(Q, "Q")
    if not np.allclose(R, R.T, rtol=1e-12, atol=0.0):
        raise ValueError("R: must be symmetric")
    try:
        L_R = np.linalg.cholesky(0.5 * (R + R.T))
    except np.linalg.LinAlgError:
        raise ValueError("R: must be positive definite") from None
    n_steps = int(n_steps)
    if n_steps < 0:
        raise ValueError("n_steps: must be >= 0")
    p_s = _prob(p_survival, "p_survival")
    p_d = _prob(p_detection, "p_detection")
    rate = float(clutter_rate)
    if not (np.isfinite(rate) and rate >= 0):
        raise ValueError(f"clutter_rate: expected a finite rate >= 0, got {clutter_rate!r}")
    if clutter_low is None or clutter_high is None:
        if rate > 0:
            raise ValueError("clutter_low, clutter_high: required when clutter_rate > 0")
        low = np.zeros(dz)
        high = np.ones(dz)
    else:
        low = np.array(clutter_low, dtype=np.float64).reshape(-1)
        high = np.array(clutter_high, dtype=np.float64).reshape(-1)
        if low.shape != (dz,) or high.shape != (dz,):
            raise ValueError(f"clutter_low, clutter_high: expected length {dz}")
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
            raise ValueError("clutter_high: must exceed clutter_low in every coordinate")

    births = list(births)
    spawns = list(spawns)
    n_cfg = len(births) + len(spawns)
    birth_states = [_state(b.state, dx, f"births[{i}].state") for i, b in enumerate(births)]
    spawn_offsets = [_state(s.offset, dx, f"spawns[{i}].offset") for i, s in enumerate(spawns)]
    for i, s in enumerate(spawns):
        if not 0 <= int(s.parent) < n_cfg:
            raise ValueError(f"spawns[{i}].parent: no configured target with id {s.parent}")
    if random_births is not None:
        rb_w = np.asarray(random_births.weights, dtype=float)
        rb_m = np.asarray(random_births.means, dtype=float)
        rb_P = np.asarray(random_births.covs, dtype=float)
        if rb_m.shape[1:] != (dx,):
            raise ValueError(f"random_births: expected state dimension {dx}")
        rb_total = float(rb_w.sum())
        rb_G = [_noise_factor(P, "random_births.covs") for P in rb_P]
    deaths: dict[int, Optional[int]] = {}
    for i, b in enumerate(births):
        deaths[i] = None if b.death is None else int(b.death)
    for i, s in enumerate(spawns):
        deaths[len(births) + i] = None if s.death is None else int(s.death)

    rng = np.random.default_rng(seed)
    alive_ids = np.zeros(0, dtype=np.int64)
    alive_x = np.zeros((0, dx))
    next_id = n_cfg
    truth, truth_ids, meas, origins = [], [], [], []
    n_clutter = np.zeros(n_steps, dtype=np.int64)
    skipped = []
    births_at: dict[int, list[int]] = {}
    for i, b in enumerate(births):
        births_at.setdefault(int(b.step), []).append(i)
    spawns_at: dict[int, list[int]] = {}
    for i, s in enumerate(spawns):
        spawns_at.setdefault(int(s.step), []).append(i)

    for k in range(n_steps):
        # 1. deaths and motion of the targets alive at k - 1
        if alive_ids.size:
            keep = np.empty(alive_ids.size, dtype=bool)
            u = rng.random(alive_ids.size)
            for a, tid in enumerate(alive_ids):
                d = deaths.get(int(tid))
                keep[a] = (k < d) if d is not None else (u[a] < p_s)
            alive_ids, alive_x = alive_ids[keep], alive_x[keep]
            noise = rng.standard_normal((alive_ids.size, dx)) @ G_truth.T
            alive_x = alive_x @ F.T + noise
        new_ids, new_x = [], []
        # 2. configured births
        for i in births_at.get(k, []):
            d = deaths[i]
            if d is not None and d <= k:
                continue
            new_ids.append(i)
            new_x.append(birth_states[i])
        # 3. configured spawns (parent's state at this step + offset)
        for i in spawns_at.get(k, []):
            tid = len(births) + i
            parent = int(spawns[i].parent)
            where = np.flatnonzero(alive_ids == parent)
            if where.size:
                px = alive_x[where[0]]
            else:
                pn = [j for j, t in enumerate(new_ids) if t == parent]
                if not pn:
                    skipped.append(i)
                    continue
                px = new_x[pn[0]]
            d = deaths[tid]
            if d is not None and d <= k:
                continue
            new_ids.append(tid)
            new_x.append(px + spawn_offsets[i])
        # 4. random births
        if random_births is not None and rb_total > 0:
            nb = int(rng.poisson(rb_total))
            if nb:
                comp = rng.choice(rb_w.size, size=nb, p=rb_w / rb_total)
                for c in comp:
                    x = rb_m[c] + rb_G[c] @ rng.standard_normal(dx)
                    new_ids.append(next_id)
                    deaths[next_id] = None
                    next_id += 1
                    new_x.append(x)
        if new_ids:
            alive_ids = np.concatenate([alive_ids, np.array(new_ids, dtype=np.int64)])
            alive_x = np.vstack([alive_x, np.array(new_x)])
            order = np.argsort(alive_ids, kind="stable")
            alive_ids, alive_x = alive_ids[order], alive_x[order]
        truth.append(alive_x.copy())
        truth_ids.append(alive_ids.copy())
        # 5. measurements
        det = rng.random(alive_ids.size) < p_d
        zd = alive_x[det] @ H.T + rng.standard_normal((int(det.sum()), dz)) @ L_R.T
        nc = int(rng.poisson(rate)) if rate > 0 else 0
        zc = low + (high - low) * rng.random((nc, dz))
        z = np.vstack([zd, zc]) if nc else zd
        o = np.concatenate([alive_ids[det], np.full(nc, -1, dtype=np.int64)])
        perm = rng.permutation(z.shape[0])
        meas.append(np.ascontiguousarray(z[perm]).reshape(-1, dz))
        origins.append(o[perm])
        n_clutter[k] = nc

    if birth_model is None:
        birth_model = (
            random_births
            if random_births is not None
            else GaussianMixture(np.zeros(0), np.zeros((0, dx)), np.zeros((0, dx, dx)))
        )
    return TargetScenario(
        truth=truth,
        truth_ids=truth_ids,
        measurements=meas,
        origins=origins,
        n_clutter=n_clutter,
        F=F,
        Q=Q,
        H=H,
        R=R,
        p_survival=p_s,
        p_detection=p_d,
        clutter_rate=rate,
        clutter_low=low,
        clutter_high=high,
        Q_truth=Qt,
        birth=birth_model,
        spawn=[tuple(t) for t in spawn_model] if spawn_model else [],
        initial=initial,
        dt=float(dt),
        seed=seed,
        name=name,
        meta={"skipped_spawns": skipped},
    )


# ------------------------------------------------------------------------------------------------
# ready-made scenarios
# ------------------------------------------------------------------------------------------------


def cv_model(dim: int, dt: float, sigma_a: float):
    """Constant-velocity model in ``dim`` dimensions, state ``[positions, velocities]``:
    ``F = [[I, Δ I], [0, I]]`` and the piecewise-constant-acceleration noise
    ``Q = σ_a² [[Δ⁴/4 I, Δ³/2 I], [Δ³/2 I, Δ² I]]`` (singular: rank ``dim``)."""
    eye = np.eye(dim)
    Z = np.zeros((dim, dim))
    F = np.block([[eye, dt * eye], [Z, eye]])
    Q = sigma_a**2 * np.block([[dt**4 / 4 * eye, dt**3 / 2 * eye], [dt**3 / 2 * eye, dt**2 * eye]])
    H = np.hstack([eye, Z])
    return F, Q, H


# Vo & Ma 2006, Section V-A (linear Gaussian example)
_VM_DT = 1.0
_VM_SIGMA_V = 5.0
_VM_SIGMA_R = 10.0
_VM_PS, _VM_PD = 0.99, 0.98
_VM_CLUTTER = 50.0
_VM_LOW, _VM_HIGH = np.array([-1000.0, -1000.0]), np.array([1000.0, 1000.0])
_VM_STEPS = 100
#: the truth of :func:`vo_ma_linear_2d` (states [x, y, ẋ, ẏ] in m and m/s at their first scan)
VO_MA_TARGET_1 = (
    260.0,
    240.0,
    2.5,
    -11.5,
)  # born at scan 1 (step 0), near the birth mean (250, 250)
VO_MA_TARGET_2 = (-240.0, -255.0, 11.0, 3.0)  # born at scan 1 (step 0), near (−250, −250)
VO_MA_SPAWN_STEP = 65  # target 3 spawned from target 1 at scan 66
VO_MA_SPAWN_OFFSET = (0.0, 0.0, -12.0, 8.0)  # its velocity: target 1's + (−12, 8) m/s


def _vo_ma_parts():
    F, Q, H = cv_model(2, _VM_DT, _VM_SIGMA_V)
    R = _VM_SIGMA_R**2 * np.eye(2)
    Pb = np.diag([100.0, 100.0, 25.0, 25.0])
    birth = GaussianMixture(
        np.array([0.1, 0.1]),
        np.array([[250.0, 250.0, 0.0, 0.0], [-250.0, -250.0, 0.0, 0.0]]),
        np.stack([Pb, Pb]),
    )
    spawn = [(0.05, np.eye(4), np.zeros(4), np.diag([100.0, 100.0, 400.0, 400.0]))]
    return F, Q, H, R, birth, spawn


def vo_ma_linear_2d(
    seed: int = 0, *, n_steps: int = _VM_STEPS, truth_noise: bool = False
) -> TargetScenario:
    """The linear example of Vo & Ma (2006), Section V-A.

    Model: 2-D constant velocity, Δ = 1 s, σ_v = 5 m/s², ``H = [I₂ 0]``, ``R = 10² I₂`` m²,
    p_s = 0.99, p_d = 0.98, 50 clutter points per scan uniform on [−1000, 1000]² m (κ = 1.25·10⁻⁵ m⁻²),
    100 scans; birth intensity ``0.1 N(·; [250, 250, 0, 0], P_γ) + 0.1 N(·; [−250, −250, 0, 0], P_γ)``,
    ``P_γ = diag(100, 100, 25, 25)``; spawn term ``w_β = 0.05``, ``F_β = I``, ``d_β = 0``,
    ``Q_β = diag(100, 100, 400, 400)``.

    Truth (the paper gives it only as a figure; these are ours): target 1 at (260, 240) m with
    velocity (2.5, −11.5) m/s and target 2 at (−240, −255) m with velocity (11, 3) m/s, both from
    scan 1 to the end; target 3 spawned from target 1 at scan 66 (step 65) at target 1's position
    with velocity target 1's + (−12, 8) m/s, i.e. (−9.5, −3.5) m/s. The tracks of 1 and 2 cross in
    space (at about (325, −93) m, 22 scans apart); all three stay inside the region. As in Vo's
    reference code, the truth moves without process noise (``truth_noise=True`` propagates it with
    the model's Q, under which it wanders out of the region within the 100 scans).
    """
    F, Q, H, R, birth, spawn = _vo_ma_parts()
    end = int(n_steps)
    return simulate_targets(
        F,
        Q,
        H,
        R,
        n_steps=n_steps,
        p_survival=_VM_PS,
        p_detection=_VM_PD,
        clutter_rate=_VM_CLUTTER,
        clutter_low=_VM_LOW,
        clutter_high=_VM_HIGH,
        births=[
            TargetBirth(0, VO_MA_TARGET_1, death=end),
            TargetBirth(0, VO_MA_TARGET_2, death=end),
        ],
        spawns=[TargetSpawn(VO_MA_SPAWN_STEP, 0, VO_MA_SPAWN_OFFSET, death=end)]
        if n_steps > VO_MA_SPAWN_STEP
        else [],
        Q_truth=None if truth_noise else np.zeros((4, 4)),
        birth_model=birth,
        spawn_model=spawn,
        dt=_VM_DT,
        seed=seed,
        name="vo_ma_linear_2d",
    )


def vo_ma_model():
    """The ``rfswarm.PhdModel`` of Vo & Ma's linear example (see :func:`vo_ma_linear_2d`)."""
    import rfswarm

    F, Q, H, R, birth, spawn = _vo_ma_parts()
    kappa = _VM_CLUTTER / float(np.prod(_VM_HIGH - _VM_LOW))
    return rfswarm.PhdModel(
        F,
        Q,
        H,
        R,
        p_survival=_VM_PS,
        p_detection=_VM_PD,
        clutter_intensity=kappa,
        birth=birth,
        spawn=spawn,
    )


def constant_velocity_3d(
    n_targets: int,
    *,
    n_steps: int = 50,
    p_d: float = 0.98,
    p_s: float = 0.99,
    clutter_rate: float = 10.0,
    seed: int = 0,
    dt: float = 1.0,
    sigma_a: float = 0.5,
    sigma_r: float = 2.0,
    half_width: float = 1000.0,
    speed: float = 5.0,
) -> TargetScenario:
    """``n_targets`` targets under a 3-D constant-velocity model (state ``[x, y, z, ẋ, ẏ, ż]``,
    position measurements), all present from step 0 — the benchmark scenario.

    Truth: initial positions uniform in ``[−half_width, half_width]³`` (default ±1000 m: ~200 m
    between neighbours at 1000 targets, against gates of ~5–25 m, so the targets are mostly
    separable), velocities ``N(0, speed²)`` per axis (5 m/s), process noise σ_a = 0.5 m/s²; targets
    die at random (p_s per step) and none are born. Measurements: ``R = σ_r² I₃`` (σ_r = 2 m),
    p_d, ``clutter_rate`` points per scan uniform in ``[−2·half_width, 2·half_width]³``.

    Filter model (documented choice): no birth intensity (nothing is born), and an initial intensity
    ``initial`` with one weight-1 component per target at its true initial position, zero velocity,
    covariance ``diag(σ_r², σ_r², σ_r², speed², speed², speed²)`` — the targets are known to exist
    at the start, their velocities only statistically.
    """
    n_targets = int(n_targets)
    if n_targets < 0:
        raise ValueError("n_targets: must be >= 0")
    rng = np.random.default_rng(
        [seed, 7]
    )  # initial states: a stream independent of the simulator's
    F, Q, H = cv_model(3, dt, sigma_a)
    R = sigma_r**2 * np.eye(3)
    x0 = np.hstack(
        [
            rng.uniform(-half_width, half_width, (n_targets, 3)),
            rng.normal(0.0, speed, (n_targets, 3)),
        ]
    )
    P0 = np.diag([sigma_r**2] * 3 + [speed**2] * 3)
    m0 = np.hstack([x0[:, :3], np.zeros((n_targets, 3))])
    initial = GaussianMixture(np.ones(n_targets), m0, np.broadcast_to(P0, (n_targets, 6, 6)))
    low, high = np.full(3, -2.0 * half_width), np.full(3, 2.0 * half_width)
    return simulate_targets(
        F,
        Q,
        H,
        R,
        n_steps=n_steps,
        p_survival=p_s,
        p_detection=p_d,
        clutter_rate=clutter_rate,
        clutter_low=low,
        clutter_high=high,
        births=[TargetBirth(0, x) for x in x0],
        initial=initial,
        dt=dt,
        seed=seed,
        name=f"constant_velocity_3d(N={n_targets})",
    )
