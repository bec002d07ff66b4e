"""Clohessy–Wiltshire relative dynamics (LVLH frame: x radial, y along-track, z cross-track)."""

from __future__ import annotations

import numpy as np

from . import _core
from ._validate import as_scalar

MU_EARTH = 3.986004418e14
"""Standard gravitational parameter of the Earth (m³/s²)."""


def mean_motion(a: float, mu: float = MU_EARTH) -> float:
    """Mean motion ``n = sqrt(mu / a³)`` (rad/s) of a circular orbit of radius ``a`` (m)."""
    return _core.mean_motion(as_scalar(a, "a"), as_scalar(mu, "mu"))


def cw_continuous(n: float) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time CW matrices ``(A_c, B_c)``, (6, 6) and (6, 3), as in the paper."""
    return _core.cw_continuous(as_scalar(n, "n"))


def cw_discrete(n: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretization ``(A, B)`` of the CW equations over ``dt`` seconds.

    ``A = exp(A_c dt)`` in closed form and ``B = ∫₀^dt exp(A_c τ) dτ B_c``, written without
    cancellation so that small ``n·dt`` stays accurate (``n = 0`` is the double integrator).
    """
    return _core.cw_discrete(as_scalar(n, "n"), as_scalar(dt, "dt"))
