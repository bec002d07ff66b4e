"""Distances between Gaussian-mixture intensities: the RFS cost and its relatives."""

from __future__ import annotations

from typing import Union

import numpy as np

from . import _core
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
) -> CostReturn:
    """The RFS cost ``D(f, g) = λ L2²(f, g) − α Σ_ij w_fi w_gj ln N(m_fi; m_gj, P_fi + P_gj)``.

    ``λ = l2_weight`` is 1 in the paper; 0 leaves the quadratic (LQ tracking) term alone.

    Paper eq. ``overalleqn``. Derivatives are w.r.t. the stacked means of ``f`` (agent-major,
    length ``J·d``). Returns the value (``derivatives=0``), ``(value, grad)`` (1) or
    ``(value, grad, hess)`` (2, the default).
    """
    k = _check(f, g, derivatives)
    a = as_scalar(alpha, "alpha")
    lam = as_scalar(l2_weight, "l2_weight")
    out = _core.rfs_cost_mix(f._handle(), g._handle(), a, k, lam, g.self_inner())
    return _ret(out, k)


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
