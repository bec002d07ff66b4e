"""Lyapunov, Sylvester and Riccati solvers (SciPy's conventions and names) and LQR gains."""

from __future__ import annotations

import numpy as np

from . import _core
from ._validate import as_f64


def solve_continuous_lyapunov(a, q) -> np.ndarray:
    """Solve ``a x + x aᵀ = q`` (as ``scipy.linalg.solve_continuous_lyapunov``).

    Matrix sign-function iteration when the spectrum of ``a`` lies in one open half-plane, else
    Bartels–Stewart on a complex Schur form; ValueError when two eigenvalues (nearly) sum to zero.
    """
    return _core.solve_continuous_lyapunov(as_f64(a, "a", 2), as_f64(q, "q", 2))


def solve_discrete_lyapunov(a, q) -> np.ndarray:
    """Solve ``a x aᵀ − x + q = 0`` (as ``scipy.linalg.solve_discrete_lyapunov``).

    Squared Smith doubling for ρ(a) < 1, a bilinear transform for all |λ| > 1, else Bartels–Stewart;
    ValueError when two eigenvalues have product (nearly) one.
    """
    return _core.solve_discrete_lyapunov(as_f64(a, "a", 2), as_f64(q, "q", 2))


def solve_sylvester(a, b, q) -> np.ndarray:
    """Solve ``a x + x b = q`` (as ``scipy.linalg.solve_sylvester``).

    Matrix sign function when the spectra of ``a`` and ``b`` lie in one open half-plane, else
    Bartels–Stewart on complex Schur forms; ValueError when ``a`` and ``−b`` (nearly) share an
    eigenvalue.
    """
    return _core.solve_sylvester(as_f64(a, "a", 2), as_f64(b, "b", 2), as_f64(q, "q", 2))


def dlqr(A, B, Q, R) -> tuple[np.ndarray, np.ndarray]:
    """Discrete-time LQR: ``(K, P)`` with ``u = −K x`` and P the stabilizing DARE solution."""
    return _core.dlqr(as_f64(A, "A", 2), as_f64(B, "B", 2), as_f64(Q, "Q", 2), as_f64(R, "R", 2))


def lqr(A, B, Q, R) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time LQR: ``(K, P)`` with ``u = −K x`` and P the stabilizing CARE solution."""
    return _core.lqr(as_f64(A, "A", 2), as_f64(B, "B", 2), as_f64(Q, "Q", 2), as_f64(R, "R", 2))


def _time(time: str) -> str:
    if time not in ("discrete", "continuous"):
        raise ValueError(f'time: must be "discrete" or "continuous", got {time!r}')
    return time


def lqr_cost(A, B, Q, R, F, *, B2=None, time: str = "discrete", gradient: bool = False):
    """LQR performance index ``J(F) = trace(B2ᵀ P(F) B2)`` of ``u = −F x`` (and ``∇J`` if ``gradient``).

    Raises :class:`rfswarm.NotStabilizingError` when F does not stabilize ``A − BF``.
    """
    b2 = None if B2 is None else as_f64(B2, "B2", 2)
    j, g = _core.lqr_cost(
        as_f64(A, "A", 2),
        as_f64(B, "B", 2),
        as_f64(Q, "Q", 2),
        as_f64(R, "R", 2),
        as_f64(F, "F", 2),
        b2,
        _time(time),
    )
    return (j, g) if gradient else j
