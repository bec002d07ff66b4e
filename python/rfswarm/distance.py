"""Distances between Gaussian-mixture intensities: the RFS cost and its relatives."""

from __future__ import annotations

from typing import Union

import numpy as np

from . import _core
from . import _validate as _v
from ._validate import as_scalar
from .mixture import GaussianMixture

CostReturn = Union[float, tuple[float, np.ndarray], tuple[float, np.ndarray, np.ndarray]]


def _check(f, g, derivatives) -> int:
    if not isinstance(f, GaussianMixture):
        raise TypeError(f"f: expected a GaussianMixture, got {type(f).__name__}")
    if not isinstance(g, GaussianMixture):
        raise TypeError(f"g: expected a GaussianMixture, got {type(g).__name__}")
    if isinstance(derivatives, bool) or not isinstance(derivatives, (int, np.integer)):
        raise TypeError("derivatives: expected 0, 1 or 2")
    if derivatives not in (0, 1, 2):
        raise ValueError(f"derivatives: must be 0, 1 or 2, got {derivatives}")
    if f.dim != g.dim:
        raise ValueError(f"g: dimension {g.dim} does not match the dimension {f.dim} of f")
    return int(derivatives)


def _ret(out, k: int) -> CostReturn:
    value, grad, hess = out
    if k == 0:
        return value
    if k == 1:
        return value, grad
    return value, grad, hess


def rfs_cost(
    f: GaussianMixture,
    g: GaussianMixture,
    alpha: float,
    derivatives: int = 2,
    *,
    l2_weight: float = 1.0,
    tol: float = 0.0,
    sparse: bool = False,
) -> CostReturn:
    """The RFS cost ``D(f, g) = λ L2²(f, g) − α Σ_ij w_fi w_gj ln N(m_fi; m_gj, P_fi + P_gj)``.

    ``λ = l2_weight`` is 1 in the paper; 0 leaves the quadratic (LQ tracking) term alone.

    Paper eq. ``overalleqn``. Derivatives are w.r.t. the stacked means of ``f`` (agent-major,
    length ``J·d``). Returns the value (``derivatives=0``), ``(value, grad)`` (1) or
    ``(value, grad, hess)`` (2, the default).

    ``tol > 0`` truncates the Gaussian overlaps on the neighbour graph (a k-d tree finds the
    pairs), so that value, gradient and Hessian cost O(J·k) for J components with k neighbours
    each. With ``σ_a = λ w_a² N(0; 0, 2P_a)`` (component a's own term, always kept),
    ``J = J_f + J_g`` and ``ψ(r) = max(1, r²) e^{−r²/2}``, a pair p (an f–f or an f–g pair) of
    peak ``c_p = 2λ w_a w_b N(0; 0, S_p)`` and Mahalanobis distance ``r_p`` under its covariance
    sum ``S_p`` is dropped iff ``c_p ψ(r_p) ≤ tol·θ_p`` with ``θ_p = min(σ_a, σ_b)/J`` (f–f) or
    ``σ_a/J`` (f–g); the g–g pairs of the constant ``⟨g, g⟩`` likewise over J_g. The quadratic
    term is exact (one quadratic per agent). Then, with ``σ^g_b`` the own terms of g:

    - ``|D_tol − D| ≤ tol·(Σ_a σ_a + Σ_b σ^g_b)``,
    - ``‖∇_a D_tol − ∇_a D‖₂ ≤ tol·σ_a / √λ_min(P_a)`` for every component a of f,
    - ``Σ_b ‖H_tol[a, b] − H[a, b]‖₂ ≤ 2·tol·σ_a / λ_min(P_a)`` (spectral norms of d×d blocks).

    ``sparse=True`` returns the Hessian as a ``scipy.sparse.bsr_array`` with d×d blocks (the
    diagonal and both blocks of every kept f–f pair); ``tol=0`` keeps every pair. ``tol=0`` with
    ``sparse=False`` is the dense kernel.
    """
    k = _check(f, g, derivatives)
    a = as_scalar(alpha, "alpha")
    lam = as_scalar(l2_weight, "l2_weight")
    t = _v.finite(tol, "tol", ge=0)
    if not isinstance(sparse, (bool, np.bool_)):
        raise TypeError(f"sparse: expected a bool, got {type(sparse).__name__}")
    if t == 0.0 and not sparse:
        out = _core.rfs_cost_mix(f._handle(), g._handle(), a, k, lam, g.self_inner())
        return _ret(out, k)
    value, grad, dense, bsr = _core.rfs_cost_local(
        f._handle(), g._handle(), a, k, lam, t, bool(sparse)
    )
    hess = dense
    if bsr is not None:
        from scipy.sparse import bsr_array

        n = f.n_components * f.dim
        data, indices, indptr = bsr
        hess = bsr_array((data, indices, indptr), shape=(n, n), blocksize=(f.dim, f.dim))
    return _ret((value, grad, hess), k)


def l2_distance(f: GaussianMixture, g: GaussianMixture, derivatives: int = 0) -> CostReturn:
    """The L2² distance ``∫ (f − g)² dx`` (the RFS cost with α = 0); return convention of :func:`rfs_cost`."""
    k = _check(f, g, derivatives)
    out = _core.rfs_cost_mix(f._handle(), g._handle(), 0.0, k, 1.0, g.self_inner())
    return _ret(out, k)


def cs_divergence(f: GaussianMixture, g: GaussianMixture, derivatives: int = 0) -> CostReturn:
    """Cauchy–Schwarz divergence ``−ln(⟨f,g⟩ / sqrt(⟨f,f⟩⟨g,g⟩))``, computed in log space.

    Zero iff f ∝ g (invariant to scaling either mixture's weights). Return convention of :func:`rfs_cost`.
    """
    k = _check(f, g, derivatives)
    out = _core.cs_divergence(f.weights, f.means, f.covs, g.weights, g.means, g.covs, k)
    return _ret(out, k)
