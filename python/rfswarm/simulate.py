"""The one simulator every flown trajectory goes through.

Identical, decoupled agents stepped by the core (``x_i⁺ = A x_i + B u_i``,
:func:`rfswarm._core.propagate_agents`), a control law called once per step, and process noise
added after each step. :func:`rfswarm.simulate_policy` (the iLQR policy), the decentralized closed
loops of :func:`rfswarm.decentralize` (each agent's row block of a sparse gain, executed by the
core's per-agent law :func:`agent_controls`) and the observer-in-the-loop simulation of
:mod:`rfswarm.closed_loop` (which steps its own, changing population with :func:`step_agents`)
share it.
"""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from . import _core
from ._validate import as_f64


def step_agents(A, B, x, u) -> np.ndarray:
    """One step of identical, decoupled agents: the stacked ``x`` (N·nx) and ``u`` (N·nu) to the
    stacked next states ``x_i⁺ = A x_i + B u_i`` (N·nx)."""
    return _core.propagate_agents(
        as_f64(A, "A", 2), as_f64(B, "B", 2), as_f64(x, "x").reshape(-1), as_f64(u, "u").reshape(-1)
    )


def agent_controls(
    F: np.ndarray, x: np.ndarray, xbar: np.ndarray, ubar: np.ndarray, nu: int, nx: int
) -> np.ndarray:
    """Per-agent execution of the gain ``F`` (its row blocks for k agents, k·nu × N·nx): each
    agent computes ``u_i = ū_i − Σ_{j∈in(i)} F_ij (x_j − x̄_j)`` from its in-neighbours' states only
    (the non-zero blocks of its rows), by the on-board controller's kernel in the core."""
    return _core.agent_controls(
        as_f64(F, "F", 2),
        as_f64(x, "x").reshape(-1),
        as_f64(xbar, "xbar").reshape(-1),
        as_f64(ubar, "ubar").reshape(-1),
        int(nu),
        int(nx),
    )


def fly(
    A,
    B,
    x0,
    steps: int,
    control: Callable[[int, np.ndarray], np.ndarray],
    noise: Optional[np.ndarray] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Fly ``steps`` steps from the stacked state ``x0`` (N·nx): ``u_k = control(k, x_k)``
    (N·nu), ``x_{k+1} = (I ⊗ A) x_k + (I ⊗ B) u_k + noise[k]`` (``noise``: None or
    steps × N·nx). Returns states (steps+1 × N·nx) and controls (steps × N·nu)."""
    A = as_f64(A, "A", 2)
    B = as_f64(B, "B", 2)
    x = as_f64(x0, "x0").reshape(-1)
    nx, nu = A.shape[0], B.shape[1]
    if x.shape[0] % nx:
        raise ValueError(f"x0: expected N·{nx} values, got {x.shape[0]}")
    n_agents = x.shape[0] // nx
    if noise is not None:
        noise = as_f64(noise, "noise", 2)
        if noise.shape != (steps, n_agents * nx):
            raise ValueError(f"noise: expected shape ({steps}, {n_agents * nx}), got {noise.shape}")
    X = np.zeros((steps + 1, n_agents * nx))
    U = np.zeros((steps, n_agents * nu))
    X[0] = x
    for k in range(steps):
        U[k] = control(k, X[k])
        X[k + 1] = step_agents(A, B, X[k], U[k])
        if noise is not None:
            X[k + 1] += noise[k]
    return X, U
