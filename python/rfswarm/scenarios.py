"""Scenarios: the paper's rotating star formation about a chief on a circular LEO orbit, and its
many-agent generalization, a rotating formation of concentric rings."""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from . import _validate as _v
from .control import RfsControlProblem
from .dynamics import cw_discrete
from .mixture import GaussianMixture
from .targets import (  # noqa: F401  (multi-target scenarios for the GM-PHD observer)
    TargetBirth,
    TargetScenario,
    TargetSpawn,
    constant_velocity_3d,
    simulate_targets,
    vo_ma_linear_2d,
    vo_ma_model,
)

#: mean motion of the paper's chief (rad/s), a circular orbit of about 405 km altitude
PAPER_MEAN_MOTION = 0.00113


def star_points(n_points: int, outer_radius: float = 5.0, inner_radius: float = 2.0) -> np.ndarray:
    """``n_points`` vertices of a star in the x–y plane, alternating between the outer and inner
    radius (an even count gives an (n/2)-pointed star), shape (n_points, 2)."""
    n_points = _v.integer(n_points, "n_points", ge=1)
    outer_radius = _v.finite(outer_radius, "outer_radius", ge=0)
    inner_radius = _v.finite(inner_radius, "inner_radius", ge=0)
    ang = 2 * np.pi * np.arange(n_points) / n_points
    rad = (
        np.where(np.arange(n_points) % 2 == 0, outer_radius, inner_radius)
        if n_points > 2
        else np.full(n_points, outer_radius)
    )
    return np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])


def rotating_formation(points_xy: np.ndarray, rate: float, t: float) -> np.ndarray:
    """States (J, 6) of points rotating rigidly about the cross-track (z) axis at ``rate`` (rad/s):
    positions ``Rot(rate·t) p`` in the x–y plane and velocities ``rate ẑ × r``."""
    points_xy = _v.finite_array(points_xy, "points_xy", 2)
    if points_xy.shape[1] != 2:
        raise ValueError(f"points_xy: expected shape (J, 2), got {points_xy.shape}")
    rate = _v.finite(rate, "rate")
    t = _v.finite(t, "t")
    c, s = np.cos(rate * t), np.sin(rate * t)
    x = c * points_xy[:, 0] - s * points_xy[:, 1]
    y = s * points_xy[:, 0] + c * points_xy[:, 1]
    out = np.zeros((points_xy.shape[0], 6))
    out[:, 0], out[:, 1] = x, y
    out[:, 3], out[:, 4] = -rate * y, rate * x
    return out


def _horizon(duration: float, dt: float) -> int:
    """The number of steps T = round(duration/dt) ≥ 1 (both already checked finite and > 0)."""
    steps = duration / dt
    if not steps < 2**53:
        raise ValueError(f"duration: {duration:g} s is too many steps of dt = {dt:g} s")
    T = round(steps)
    if T < 1:
        raise ValueError(
            f"duration: must be more than half a step (dt = {dt:g} s) so that the horizon has a"
            f" step, got {duration:g}"
        )
    return T


def _state_cov(sigma_pos: float, sigma_vel: float) -> np.ndarray:
    """``diag(σ_p², σ_p², σ_p², σ_v², σ_v², σ_v²)``, once both variances are finite and > 0."""
    for name, sigma in (("sigma_pos", sigma_pos), ("sigma_vel", sigma_vel)):
        if not (0 < sigma * sigma < math.inf):
            raise ValueError(
                f"{name}: its square, a variance, must be finite and > 0, got {sigma!r}"
            )
    return np.diag([sigma_pos**2] * 3 + [sigma_vel**2] * 3)


def star_formation(
    n_agents: int = 12,
    seed: int = 0,
    *,
    n: float = PAPER_MEAN_MOTION,
    dt: float = 10.0,
    duration: float = 2400.0,
    outer_radius: float = 5.0,
    inner_radius: float = 2.0,
    spread: float = 1.0,
    sigma_pos: float = 0.5,
    sigma_vel: float = 0.005,
    control_weight: float = 1e9,
    alpha: float = 1.0,
    terminal_weight: float = 1.0,
    covariance: str = "fixed",
    process_noise: Optional[np.ndarray] = None,
) -> RfsControlProblem:
    """The paper's case: ``n_agents`` components birthed at t = 0 with positions uniform in
    ``[−spread, spread]³`` m (zero velocity) about a chief on a circular orbit of mean motion ``n``;
    desired formation a star of ``n_agents`` points (``outer_radius``/``inner_radius`` m, about 10 m
    across) in the x–y plane rotating about the cross-track axis at the orbital rate; held for
    ``duration`` s with steps of ``dt`` s.

    Defaults that the paper leaves unstated (documented in the README): every component (swarm and
    desired) has weight 1 and covariance ``diag(σ_p², σ_p², σ_p², σ_v², σ_v², σ_v²)`` with
    ``σ_p = 0.25 m``, ``σ_v = 0.0025 m/s``; control weight ``R = control_weight · I₃`` (the L2² term of
    such narrow Gaussians is of order 10⁶, while accelerations are of order 10⁻⁵ m/s², hence the large
    value); α = 1; covariances held fixed (``covariance="propagate"`` gives the open-loop prediction
    ``P⁺ = A P Aᵀ + Q``, which under CW dynamics smears the along-track uncertainty by ~14σ_x in
    40 minutes).

    Every argument is checked before anything is built (ValueError or TypeError naming it):
    ``n_agents`` an integer ≥ 1, ``seed`` an integer ≥ 0, ``dt``, ``sigma_pos``, ``sigma_vel`` and
    ``control_weight`` finite and > 0, ``duration`` finite and more than half a step (T =
    round(duration/dt) ≥ 1), ``n``, ``outer_radius``, ``inner_radius``, ``spread``, ``alpha`` and
    ``terminal_weight`` finite and ≥ 0, ``process_noise`` a symmetric positive semidefinite 6×6.
    """
    n_agents = _v.integer(n_agents, "n_agents", ge=1)
    seed = _v.integer(seed, "seed", ge=0)
    n = _v.finite(n, "n", ge=0)
    dt = _v.finite(dt, "dt", gt=0)
    duration = _v.finite(duration, "duration", gt=0)
    outer_radius = _v.finite(outer_radius, "outer_radius", ge=0)
    inner_radius = _v.finite(inner_radius, "inner_radius", ge=0)
    spread = _v.finite(spread, "spread", ge=0)
    sigma_pos = _v.finite(sigma_pos, "sigma_pos", gt=0)
    sigma_vel = _v.finite(sigma_vel, "sigma_vel", gt=0)
    control_weight = _v.finite(control_weight, "control_weight", gt=0)
    alpha = _v.finite(alpha, "alpha", ge=0)
    terminal_weight = _v.finite(terminal_weight, "terminal_weight", ge=0)
    covariance = _v.choice(covariance, "covariance", ("fixed", "propagate"))
    Q = (
        np.zeros((6, 6))
        if process_noise is None
        else _v.symmetric_matrix(process_noise, "process_noise", 6, definite=False)
    )
    T = _horizon(duration, dt)
    P = _state_cov(sigma_pos, sigma_vel)
    rng = np.random.default_rng(seed)
    A, B = cw_discrete(n, dt)
    m0 = np.zeros((n_agents, 6))
    m0[:, :3] = rng.uniform(-spread, spread, size=(n_agents, 3))
    initial = GaussianMixture(np.ones(n_agents), m0, np.broadcast_to(P, (n_agents, 6, 6)))
    pts = star_points(n_agents, outer_radius, inner_radius)
    covs = np.broadcast_to(P, (n_agents, 6, 6))
    w = np.ones(n_agents)
    desired = [GaussianMixture(w, rotating_formation(pts, n, k * dt), covs) for k in range(T + 1)]
    return RfsControlProblem(
        A=A,
        B=B,
        R=control_weight * np.eye(3),
        initial=initial,
        desired=desired,
        alpha=alpha,
        Q=Q,
        covariance=covariance,
        terminal_weight=terminal_weight,
        dt=dt,
        n=n,
        meta={
            "seed": seed,
            "scenario": "star_formation",
            "sigma_pos": sigma_pos,
            "sigma_vel": sigma_vel,
        },
    )


def _ring_counts(n_points: int) -> list[int]:
    """Points on rings k = 1, 2, …: ``floor(2πk)`` each, the last ring the remainder."""
    counts = []
    k = 1
    while n_points > 0:
        counts.append(min(math.floor(2 * math.pi * k), n_points))
        n_points -= counts[-1]
        k += 1
    return counts


def ring_points(n_points: int, spacing: float = 3.0) -> np.ndarray:
    """``n_points`` points on concentric rings about the origin of the x–y plane, shape
    (n_points, 2): ring k (k = 1, 2, …) of radius ``k · spacing`` holds ``floor(2πk)`` points (6, 12,
    18, 25, …) evenly spaced in angle, so that neighbours on a ring and between rings are about
    ``spacing`` apart (from 7 points on, every point's nearest neighbour is within ``[1, 1.24] ·
    spacing``); the rings are filled inside out and the last holds the remainder, evenly spread
    around its full circle. Ring k is turned from ring k − 1 by ``π / lcm(m_{k−1}, m_k)`` (``m``:
    the rings' counts), half the finest angular step of the pair: the largest possible smallest
    angle between their points, so no point lies on the ray through a point of the adjacent ring."""
    n_points = _v.integer(n_points, "n_points", ge=1)
    spacing = _v.finite(spacing, "spacing", gt=0)
    out = np.empty((n_points, 2))
    start, offset, prev = 0, 0.0, None
    for k, m in enumerate(_ring_counts(n_points), start=1):
        if prev is not None:
            offset += math.pi / math.lcm(prev, m)
        ang = offset + 2 * np.pi * np.arange(m) / m
        out[start : start + m, 0] = k * spacing * np.cos(ang)
        out[start : start + m, 1] = k * spacing * np.sin(ang)
        start, prev = start + m, m
    return out


def _lattice_points(n_points: int, spacing: float) -> np.ndarray:
    """The ``n_points`` nodes nearest the centre (ties in x, y, z lexicographic order) of a cubic
    lattice of ``side = ceil(cbrt(n_points))`` nodes a side and pitch ``spacing``, centred on the
    origin, shape (n_points, 3)."""
    side = max(1, round(n_points ** (1 / 3)))
    while side**3 < n_points:
        side += 1
    while (side - 1) ** 3 >= n_points:
        side -= 1
    twice = 2 * np.indices((side, side, side)).reshape(3, -1).T - (side - 1)  # 2 × node offsets
    order = np.argsort((twice * twice).sum(axis=1), kind="stable")[:n_points]
    return twice[order] * (spacing / 2)


def ring_formation(
    n_agents: int = 1000,
    seed: int = 0,
    *,
    spacing: float = 3.0,
    n: float = PAPER_MEAN_MOTION,
    dt: float = 10.0,
    duration: float = 2400.0,
    deploy_spacing: Optional[float] = None,
    jitter: float = 0.2,
    sigma_pos: float = 0.5,
    sigma_vel: float = 0.005,
    control_weight: float = 1e9,
    alpha: Optional[float] = None,
    terminal_weight: float = 1.0,
    covariance: str = "fixed",
    process_noise: Optional[np.ndarray] = None,
) -> RfsControlProblem:
    """The paper's rotating star generalized to many agents: ``n_agents`` components birthed at
    t = 0 spread out about a chief on a circular orbit of mean motion ``n``; desired formation
    :func:`ring_points` (concentric rings of radius ``k · spacing`` in the x–y plane, neighbours
    about ``spacing`` apart; 18 rings, about 55 m in radius, for 1000 agents at 3 m) rotating about
    the cross-track axis at the orbital rate; held for ``duration`` s with steps of ``dt`` s.

    Deployment: the agents start at rest on a jittered cubic lattice centred on the chief, pitch
    ``deploy_spacing`` (default ``spacing``) and ``ceil(cbrt(n_agents))`` nodes a side, on the
    ``n_agents`` nodes nearest its centre (ties in x, y, z order; the assignment to desired points
    is left to the cost, so no shuffling), each displaced by noise uniform in ``[−jitter, jitter] ·
    deploy_spacing`` per axis drawn from ``np.random.default_rng(seed)``. Neighbours thus stay at
    least ``(1 − 2·jitter) · deploy_spacing`` apart (1.8 m, 3.6 σ_p, with the defaults) instead of
    all starting inside one 2 m box as in :func:`star_formation`, which at this count would
    overlap the agents' Gaussians entirely.

    ``alpha`` defaults to ``12 / n_agents``. The quadratic term ``−α Σ_ij w_i w_gj ln N(m_i; m_gj,
    P_i + P_gj)`` pulls agent i toward the desired centroid ``c`` with gradient ``α W S⁻¹ (m_i −
    c)``, ``W = Σ_j w_gj = n_agents``, ``S = P_i + P_gj``: it grows with the number of desired
    points, while the restoring force of an agent's L2² well about its own desired point is
    bounded. With α = 1 at 1000 agents the pull exceeds the largest such restoring force beyond
    about 27 m from the centroid, well inside the formation, so its outer rings cannot hold;
    α = 12 / n_agents keeps ``α W = 12``, the paper's value at its 12-agent star (α = 1, W = 12).
    An explicit ``alpha`` overrides it.

    The rest is as in :func:`star_formation`: every component (swarm and desired) has weight 1 and
    covariance ``diag(σ_p², σ_p², σ_p², σ_v², σ_v², σ_v²)``, control weight ``R = control_weight ·
    I₃``, CW dynamics :func:`~rfswarm.dynamics.cw_discrete`, ``process_noise``, ``covariance``
    and ``terminal_weight`` passed on. ``meta`` records ``seed``, ``scenario``, ``sigma_pos``,
    ``sigma_vel``, ``spacing``, ``deploy_spacing``, ``jitter`` and ``n_rings``.

    Every argument is checked before anything is built (ValueError or TypeError naming it):
    ``n_agents`` an integer ≥ 1, ``seed`` an integer ≥ 0, ``spacing``, ``deploy_spacing`` (unless
    None), ``dt``, ``sigma_pos``, ``sigma_vel`` and ``control_weight`` finite and > 0, ``duration``
    finite and more than half a step (T = round(duration/dt) ≥ 1), ``jitter`` finite and in
    [0, 0.5), ``n``, ``alpha`` (unless None) and ``terminal_weight`` finite and ≥ 0,
    ``process_noise`` a symmetric positive semidefinite 6×6.
    """
    n_agents = _v.integer(n_agents, "n_agents", ge=1)
    seed = _v.integer(seed, "seed", ge=0)
    spacing = _v.finite(spacing, "spacing", gt=0)
    n = _v.finite(n, "n", ge=0)
    dt = _v.finite(dt, "dt", gt=0)
    duration = _v.finite(duration, "duration", gt=0)
    deploy_spacing = (
        spacing if deploy_spacing is None else _v.finite(deploy_spacing, "deploy_spacing", gt=0)
    )
    jitter = _v.finite(jitter, "jitter", ge=0, lt=0.5)
    sigma_pos = _v.finite(sigma_pos, "sigma_pos", gt=0)
    sigma_vel = _v.finite(sigma_vel, "sigma_vel", gt=0)
    control_weight = _v.finite(control_weight, "control_weight", gt=0)
    alpha = 12.0 / n_agents if alpha is None else _v.finite(alpha, "alpha", ge=0)
    terminal_weight = _v.finite(terminal_weight, "terminal_weight", ge=0)
    covariance = _v.choice(covariance, "covariance", ("fixed", "propagate"))
    Q = (
        np.zeros((6, 6))
        if process_noise is None
        else _v.symmetric_matrix(process_noise, "process_noise", 6, definite=False)
    )
    T = _horizon(duration, dt)
    P = _state_cov(sigma_pos, sigma_vel)
    rng = np.random.default_rng(seed)
    A, B = cw_discrete(n, dt)
    m0 = np.zeros((n_agents, 6))
    m0[:, :3] = _lattice_points(n_agents, deploy_spacing)
    m0[:, :3] += rng.uniform(-jitter, jitter, size=(n_agents, 3)) * deploy_spacing
    covs = np.broadcast_to(P, (n_agents, 6, 6))
    w = np.ones(n_agents)
    initial = GaussianMixture(w, m0, covs)
    pts = ring_points(n_agents, spacing)
    desired = [GaussianMixture(w, rotating_formation(pts, n, k * dt), covs) for k in range(T + 1)]
    return RfsControlProblem(
        A=A,
        B=B,
        R=control_weight * np.eye(3),
        initial=initial,
        desired=desired,
        alpha=alpha,
        Q=Q,
        covariance=covariance,
        terminal_weight=terminal_weight,
        dt=dt,
        n=n,
        meta={
            "seed": seed,
            "scenario": "ring_formation",
            "sigma_pos": sigma_pos,
            "sigma_vel": sigma_vel,
            "spacing": spacing,
            "deploy_spacing": deploy_spacing,
            "jitter": jitter,
            "n_rings": len(_ring_counts(n_agents)),
        },
    )
