"""NumPy/SciPy references for the Lyapunov, Sylvester and Riccati solvers (test oracles).

Conventions are SciPy's (and rfswarm's, ARCHITECTURE §3):

- ``dlyap_ref(a, q)``      solves ``a x aᵀ − x + q = 0``
- ``lyap_ref(a, q)``       solves ``a x + x aᵀ = q``
- ``sylvester_ref(a, b, q)`` solves ``a x + x b = q``
- ``dlqr_ref(A, B, Q, R)`` -> ``(K, P)`` with ``u = −K x``, ``K = (R + BᵀPB)⁻¹ BᵀPA``
- ``lqr_ref(A, B, Q, R)``  -> ``(K, P)`` with ``u = −K x``, ``K = R⁻¹ BᵀP``

The Lyapunov/Sylvester references are written in the Kronecker (vectorized) form, which is the
definition of the equation and has nothing in common with the Bartels–Stewart or bilinear
algorithms used by SciPy or by the Rust core, so it is an independent check. It costs O(n⁶) and is
limited to n ≤ 30 (a 900×900 dense solve). With row-major ``vec`` (NumPy's ``ravel``),
``vec(a x b) = (a ⊗ bᵀ) vec(x)``.

The Riccati references call ``scipy.linalg.solve_discrete_are`` / ``solve_continuous_are`` and form
the gain from the formula above.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

KRON_MAX_N = 30


def _square(x, name):
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] != x.shape[1]:
        raise ValueError(f"{name}: expected a square 2-D array, got shape {x.shape}")
    return x


def _lyapunov_args(a, q, name):
    """(a, q, n): a and q as float64 n×n arrays, n within the Kronecker form's limit."""
    a = _square(a, "a")
    q = _square(q, "q")
    n = a.shape[0]
    if q.shape != (n, n):
        raise ValueError(f"q: expected shape {(n, n)}, got {q.shape}")
    if n > KRON_MAX_N:
        raise ValueError(f"{name}: Kronecker form limited to n <= {KRON_MAX_N}, got {n}")
    return a, q, n


def _solve_vec(op, q):
    """The x of q's shape with ``op vec x = vec q`` (row-major vec)."""
    return np.linalg.solve(op, q.ravel()).reshape(q.shape)


def dlyap_ref(a, q):
    """Solve ``a x aᵀ − x + q = 0`` by the Kronecker form ``(I − a ⊗ a) vec x = vec q``."""
    a, q, n = _lyapunov_args(a, q, "dlyap_ref")
    op = np.eye(n * n) - np.kron(a, a)
    return _solve_vec(op, q)


def lyap_ref(a, q):
    """Solve ``a x + x aᵀ = q`` by the Kronecker form ``(a ⊗ I + I ⊗ a) vec x = vec q``."""
    a, q, n = _lyapunov_args(a, q, "lyap_ref")
    eye = np.eye(n)
    op = np.kron(a, eye) + np.kron(eye, a)
    return _solve_vec(op, q)


def sylvester_ref(a, b, q):
    """Solve ``a x + x b = q`` by the Kronecker form ``(a ⊗ I_m + I_n ⊗ bᵀ) vec x = vec q``."""
    a = _square(a, "a")
    b = _square(b, "b")
    q = np.asarray(q, dtype=np.float64)
    n, m = a.shape[0], b.shape[0]
    if q.shape != (n, m):
        raise ValueError(f"q: expected shape {(n, m)}, got {q.shape}")
    if n * m > KRON_MAX_N * KRON_MAX_N:
        raise ValueError(f"sylvester_ref: Kronecker form limited to n*m <= {KRON_MAX_N**2}")
    op = np.kron(a, np.eye(m)) + np.kron(np.eye(n), b.T)
    return _solve_vec(op, q)


def _float64(*arrays):
    return [np.asarray(x, dtype=np.float64) for x in arrays]


def dlqr_ref(A, B, Q, R):
    """Discrete LQR: ``P = dare(A, B, Q, R)``, ``K = (R + BᵀPB)⁻¹ BᵀPA`` (``u = −K x``)."""
    A, B, Q, R = _float64(A, B, Q, R)
    P = sla.solve_discrete_are(A, B, Q, R)
    P = 0.5 * (P + P.T)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return K, P


def lqr_ref(A, B, Q, R):
    """Continuous LQR: ``P = care(A, B, Q, R)``, ``K = R⁻¹ BᵀP`` (``u = −K x``)."""
    A, B, Q, R = _float64(A, B, Q, R)
    P = sla.solve_continuous_are(A, B, Q, R)
    P = 0.5 * (P + P.T)
    K = np.linalg.solve(R, B.T @ P)
    return K, P


# ----------------------------------------------------------------------------------------------
# backward errors (residuals scaled by the sizes of the terms the residual is a difference of)
# ----------------------------------------------------------------------------------------------


def _n(x):
    return float(np.linalg.norm(x, 2)) if np.size(x) else 0.0


def dlyap_residual(a, q, x):
    """``‖a x aᵀ − x + q‖ / (‖a‖²‖x‖ + ‖x‖ + ‖q‖)`` (2-norms)."""
    r = a @ x @ a.T - x + q
    return _n(r) / max(_n(a) ** 2 * _n(x) + _n(x) + _n(q), np.finfo(float).tiny)


def lyap_residual(a, q, x):
    """``‖a x + x aᵀ − q‖ / (2‖a‖‖x‖ + ‖q‖)``."""
    r = a @ x + x @ a.T - q
    return _n(r) / max(2 * _n(a) * _n(x) + _n(q), np.finfo(float).tiny)


def sylvester_residual(a, b, q, x):
    """``‖a x + x b − q‖ / ((‖a‖ + ‖b‖)‖x‖ + ‖q‖)``."""
    r = a @ x + x @ b - q
    return _n(r) / max((_n(a) + _n(b)) * _n(x) + _n(q), np.finfo(float).tiny)


def dare_residual(A, B, Q, R, P):
    """Residual of ``AᵀPA − P − AᵀPB (R + BᵀPB)⁻¹ BᵀPA + Q = 0``, relative to its terms."""
    G = R + B.T @ P @ B
    T = A.T @ P @ B
    corr = T @ np.linalg.solve(G, T.T)
    r = A.T @ P @ A - P - corr + Q
    scale = _n(A) ** 2 * _n(P) + _n(P) + _n(corr) + _n(Q)
    return _n(r) / max(scale, np.finfo(float).tiny)


def care_residual(A, B, Q, R, P):
    """Residual of ``AᵀP + PA − PB R⁻¹ BᵀP + Q = 0``, relative to its terms."""
    corr = P @ B @ np.linalg.solve(R, B.T @ P)
    r = A.T @ P + P @ A - corr + Q
    scale = 2 * _n(A) * _n(P) + _n(corr) + _n(Q)
    return _n(r) / max(scale, np.finfo(float).tiny)
