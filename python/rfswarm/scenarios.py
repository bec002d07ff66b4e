"""Scenarios: the paper's rotating star formation about a chief on a circular LEO orbit."""

from __future__ import annotations

from typing import Optional

import numpy as np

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
    if n_points < 1:
        raise ValueError("n_points: must be >= 1")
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
    """
    if n_agents < 1:
        raise ValueError("n_agents: must be >= 1")
    if dt <= 0 or duration <= 0:
        raise ValueError("dt, duration: must be > 0")
    rng = np.random.default_rng(seed)
    A, B = cw_discrete(n, dt)
    T = int(round(duration / dt))
    if T < 1:
        raise ValueError("duration: must be at least one step dt")
    P = np.diag([sigma_pos**2] * 3 + [sigma_vel**2] * 3)
    m0 = np.zeros((n_agents, 6))
    m0[:, :3] = rng.uniform(-spread, spread, size=(n_agents, 3))
    initial = GaussianMixture(np.ones(n_agents), m0, np.broadcast_to(P, (n_agents, 6, 6)))
    pts = star_points(n_agents, outer_radius, inner_radius)
    covs = np.broadcast_to(P, (n_agents, 6, 6))
    w = np.ones(n_agents)
    desired = [GaussianMixture(w, rotating_formation(pts, n, k * dt), covs) for k in range(T + 1)]
    Q = np.zeros((6, 6)) if process_noise is None else np.asarray(process_noise, dtype=float)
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
