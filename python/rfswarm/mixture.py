"""Gaussian-mixture intensities: the swarm's state and the desired formation."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from . import _core
from ._validate import as_f64


class GaussianMixture:
    """A Gaussian mixture ``ν(x) = Σ_i w_i N(x; m_i, P_i)``.

    Parameters
    ----------
    weights : array (J,)
        Non-negative weights; their sum is the expected number of agents of an intensity.
    means : array (J, d)
    covs : array (J, d, d)
        Symmetric positive definite covariances.

    Validated on construction (ValueError naming ``weights``, ``means`` or ``covs``). The arrays are
    stored as read-only float64 copies. ``J = 0`` is allowed (an empty intensity).
    """

    __slots__ = ("_weights", "_means", "_covs", "_self_inner", "_core")

    def __init__(self, weights, means, covs):
        w = as_f64(weights, "weights", 1)
        m = as_f64(means, "means")
        if m.ndim == 1 and w.shape[0] == 0 and m.shape[0] == 0:
            raise ValueError(
                "means: expected a 2-D array (0, d) for an empty mixture, got shape (0,)"
            )
        if m.ndim != 2:
            raise ValueError(f"means: expected a 2-D array (J, d), got shape {m.shape}")
        c = as_f64(covs, "covs", 3)
        # validated by building the core's copy, which the costs then use as it is
        core = _core.MixtureCore(w, m, c)
        self._weights = _readonly(w)
        self._means = _readonly(m)
        self._covs = _readonly(c)
        self._self_inner = None
        self._core = core

    @classmethod
    def _trusted(cls, w: np.ndarray, m: np.ndarray, c: np.ndarray) -> GaussianMixture:
        obj = cls.__new__(cls)
        obj._weights, obj._means, obj._covs = _readonly(w), _readonly(m), _readonly(c)
        obj._self_inner = None
        obj._core = None
        return obj

    def __getstate__(self):
        # the core's copy is not picklable (and is rebuilt on first use): the arrays and the cached
        # self inner product travel, so mixtures still cross process boundaries (Monte Carlo runs)
        return (self._weights, self._means, self._covs, self._self_inner)

    def __setstate__(self, state) -> None:
        w, m, c, si = state
        self._weights, self._means, self._covs = _readonly(w), _readonly(m), _readonly(c)
        self._self_inner = si
        self._core = None

    def _handle(self) -> _core.MixtureCore:
        """The core's validated copy of this mixture (the arrays are read-only, so it stays valid):
        built by the constructor, which validates through it, or on first use for the mixtures the
        library derives (``propagate``, ``marginal``, filter intensities) and for unpickled ones;
        cost evaluations use it as it is instead of re-checking and re-copying the arrays."""
        if self._core is None:
            self._core = _core.MixtureCore(self._weights, self._means, self._covs)
        return self._core

    def self_inner(self) -> tuple[float, float]:
        """``(⟨g, g⟩, ln⟨g, g⟩)``: the f-independent term of the L2² distance to this mixture.

        Computed once and cached (the arrays are read-only), so a fixed desired formation does not pay
        for its own pairwise term at every cost evaluation."""
        if self._self_inner is None:
            self._self_inner = _core.mixture_self_inner(self._weights, self._means, self._covs)
        return self._self_inner

    @classmethod
    def isotropic(cls, means, sigma: float, weights=None) -> GaussianMixture:
        """Components at ``means`` (J, d), each with covariance ``sigma² I``; weights default to 1."""
        m = as_f64(means, "means", 2)
        j, d = m.shape
        w = np.ones(j) if weights is None else as_f64(weights, "weights", 1)
        covs = np.broadcast_to(float(sigma) ** 2 * np.eye(d), (j, d, d))
        return cls(w, m, covs)

    @property
    def weights(self) -> np.ndarray:
        """Weights, shape (J,)."""
        return self._weights

    @property
    def means(self) -> np.ndarray:
        """Means, shape (J, d)."""
        return self._means

    @property
    def covs(self) -> np.ndarray:
        """Covariances, shape (J, d, d)."""
        return self._covs

    @property
    def n_components(self) -> int:
        """Number of components J."""
        return int(self._weights.shape[0])

    @property
    def dim(self) -> int:
        """State dimension d."""
        return int(self._means.shape[1])

    @property
    def total_weight(self) -> float:
        """Σ w_i: the expected number of agents."""
        return float(self._weights.sum())

    def __len__(self) -> int:
        return self.n_components

    def __repr__(self) -> str:
        return (
            f"GaussianMixture(n_components={self.n_components}, dim={self.dim}, "
            f"total_weight={self.total_weight:.6g})"
        )

    def evaluate(self, points) -> np.ndarray:
        """Intensity at ``points`` (M, d); returns (M,)."""
        p = as_f64(points, "points", 2)
        return _core.mixture_evaluate(self._weights, self._means, self._covs, p)

    def propagate(self, A, B=None, u=None, Q=None) -> GaussianMixture:
        """Linear propagation ``m' = A m + B u``, ``P' = A P Aᵀ + Q``.

        ``u`` is (J, du) per component, or (du,) applied to every component; ``Q`` is the
        (d, d) process noise added to every covariance.
        """
        a = as_f64(A, "A", 2)
        b = None if B is None else as_f64(B, "B", 2)
        uu = None if u is None else as_f64(u, "u")
        q = None if Q is None else as_f64(Q, "Q", 2)
        m, c = _core.mixture_propagate(self._weights, self._means, self._covs, a, b, uu, q)
        return GaussianMixture._trusted(self._weights, m, c)

    def marginal(self, dims: Sequence[int]) -> GaussianMixture:
        """The marginal mixture over the coordinates ``dims`` (e.g. ``[0, 1]`` for x–y positions)."""
        try:
            items = list(dims)
        except TypeError:
            raise TypeError("dims: expected a sequence of integer coordinate indices") from None
        if not items:
            raise ValueError("dims: expected a non-empty sequence of coordinate indices")
        for v in items:
            if np.ndim(v) != 0:
                raise ValueError(f"dims: expected a flat sequence of indices, got an element {v!r}")
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"dims: indices must be integers, got {v!r}")
            if not 0 <= int(v) < self.dim:
                raise ValueError(f"dims: index {v} outside [0, {self.dim})")
        if len(set(int(v) for v in items)) != len(items):
            raise ValueError("dims: indices must be distinct")
        idx = np.array([int(v) for v in items], dtype=np.intp)
        m = np.ascontiguousarray(self._means[:, idx])
        c = np.ascontiguousarray(self._covs[:, idx[:, None], idx[None, :]])
        return GaussianMixture._trusted(self._weights, m, c)

    def with_means(self, means) -> GaussianMixture:
        """The same weights and covariances with new means (J, d)."""
        m = as_f64(means, "means", 2)
        if m.shape != self._means.shape:
            raise ValueError(f"means: expected shape {self._means.shape}, got {m.shape}")
        return GaussianMixture(self._weights, m, self._covs)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64, order="C", copy=True)
    a.setflags(write=False)
    return a
