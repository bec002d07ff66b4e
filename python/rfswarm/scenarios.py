"""Scenarios: the paper's rotating star formation about a chief on a circular LEO orbit."""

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
    steps = duration / dt
    if not steps < 2**53:
        raise ValueError(f"duration: {duration:g} s is too many steps of dt = {dt:g} s")
    T = round(steps)
    if T < 1:
        raise ValueError(
            f"duration: must be more than half a step (dt = {dt:g} s) so that the horizon has a"
            f" step, got {duration:g}"
        )
    for name, sigma in (("sigma_pos", sigma_pos), ("sigma_vel", sigma_vel)):
        if not (0 < sigma * sigma < math.inf):
            raise ValueError(
                f"{name}: its square, a variance, must be finite and > 0, got {sigma!r}"
            )
    rng = np.random.default_rng(seed)
    A, B = cw_discrete(n, dt)
    P = np.diag([sigma_pos**2] * 3 + [sigma_vel**2] * 3)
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
