"""The GM-PHD filter (Vo & Ma 2006): the swarm observer.

All numerical work is in the Rust core; this module validates arguments and wraps results as
:class:`~rfswarm.GaussianMixture`. Exact semantics (component order, tie rules, gating, what
pruning does with the dropped weight): ``docs/phd.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Callable, Union

import numpy as np

from . import _core
from ._validate import as_f64, as_scalar
from .mixture import GaussianMixture

ClutterIntensity = Union[float, Callable[[np.ndarray], np.ndarray]]


@dataclass(frozen=True)
class SpawnTerm:
    """A spawn term: each component j spawns ``weight·w_j N(F m_j + d, F P_j Fᵀ + Q)``."""

    weight: float
    F: np.ndarray
    d: np.ndarray
    Q: np.ndarray


def uniform_clutter(rate: float, low, high) -> float:
    """κ of uniform clutter: ``rate`` expected points per scan over the box ``[low, high]``."""
    return float(
        _core.uniform_clutter(
            as_scalar(rate, "rate"), as_f64(low, "low", 1), as_f64(high, "high", 1)
        )
    )


class PhdModel:
    """Linear-Gaussian GM-PHD model.

    Parameters
    ----------
    F, Q : (dx, dx)
        Motion ``x' = F x + w``, ``w ~ N(0, Q)``; ``Q`` symmetric positive semidefinite.
    H, R : (dz, dx), (dz, dz)
        Measurement ``z = H x + v``, ``v ~ N(0, R)``; ``R`` symmetric positive definite.
    p_survival, p_detection : float in [0, 1]
    clutter_intensity : float or callable
        κ(z): a constant (clutter points per unit measurement volume, see :func:`uniform_clutter`)
        or a callable mapping measurements ``(M, dz)`` to ``(M,)`` non-negative values.
    birth : GaussianMixture
        Birth intensity over the state (may have zero components).
    spawn : sequence of SpawnTerm or (weight, F, d, Q) tuples, optional
    """

    def __init__(
        self,
        F,
        Q,
        H,
        R,
        *,
        p_survival,
        p_detection,
        clutter_intensity: ClutterIntensity,
        birth: GaussianMixture,
        spawn: Sequence | None = None,
    ):
        if not isinstance(birth, GaussianMixture):
            raise TypeError(f"birth: expected a GaussianMixture, got {type(birth).__name__}")
        F = as_f64(F, "F", 2)
        Q = as_f64(Q, "Q", 2)
        H = as_f64(H, "H", 2)
        R = as_f64(R, "R", 2)
        terms = []
        for k, t in enumerate(spawn or ()):
            if isinstance(t, SpawnTerm):
                w, sF, sd, sQ = t.weight, t.F, t.d, t.Q
            else:
                try:
                    w, sF, sd, sQ = t
                except (TypeError, ValueError):
                    raise TypeError(
                        f"spawn[{k}]: expected a SpawnTerm or (weight, F, d, Q)"
                    ) from None
            terms.append(
                (
                    as_scalar(w, f"spawn[{k}].weight"),
                    as_f64(sF, f"spawn[{k}].F", 2),
                    as_f64(sd, f"spawn[{k}].d", 1),
                    as_f64(sQ, f"spawn[{k}].Q", 2),
                )
            )
        if callable(clutter_intensity):
            self._kappa = 0.0
        else:
            kappa = as_scalar(clutter_intensity, "clutter_intensity")
            if not (np.isfinite(kappa) and kappa >= 0):
                raise ValueError(f"clutter_intensity: must be finite and >= 0, got {kappa}")
            self._kappa = kappa
        self.clutter_intensity = clutter_intensity
        self._core = _core.PhdModelCore(
            F,
            Q,
            H,
            R,
            as_scalar(p_survival, "p_survival"),
            as_scalar(p_detection, "p_detection"),
            birth.weights,
            birth.means,
            birth.covs,
            terms,
        )
        self.F, self.Q, self.H, self.R = F, Q, H, R
        self.p_survival = float(p_survival)
        self.p_detection = float(p_detection)
        self.birth = birth
        self.spawn = tuple(SpawnTerm(*t) for t in terms)

    @property
    def dim_x(self) -> int:
        return self._core.dim_x

    @property
    def dim_z(self) -> int:
        return self._core.dim_z

    def _clutter(self, Z: np.ndarray, clutter) -> np.ndarray | None:
        """Per-measurement κ array, or None for the constant."""
        if clutter is not None:
            c = as_f64(clutter, "clutter", 1)
            if c.shape != (Z.shape[0],):
                raise ValueError(f"clutter: expected shape ({Z.shape[0]},), got {c.shape}")
            return c
        if callable(self.clutter_intensity):
            c = np.asarray(self.clutter_intensity(Z), dtype=np.float64)
            if c.shape != (Z.shape[0],):
                raise ValueError(
                    f"clutter_intensity: the callable must return shape ({Z.shape[0]},), got {c.shape}"
                )
            if not np.all(np.isfinite(c)) or np.any(c < 0):
                raise ValueError(
                    "clutter_intensity: the callable returned negative or non-finite values"
                )
            return np.ascontiguousarray(c)
        return None

    def _measurements(self, Z) -> np.ndarray:
        Z = as_f64(Z, "Z")
        if Z.size == 0:
            Z = Z.reshape(0, self.dim_z)
        if Z.ndim == 1 and self.dim_z == 1:
            Z = Z.reshape(-1, 1)
        if Z.ndim != 2 or Z.shape[1] != self.dim_z:
            raise ValueError(f"Z: expected shape (M, {self.dim_z}), got {Z.shape}")
        return Z


def _mix(out) -> GaussianMixture:
    w, m, c = out[:3]
    return GaussianMixture._trusted(w, m, c)


def _check_mixture(mixture, dim: int | None = None, name: str = "mixture") -> GaussianMixture:
    if not isinstance(mixture, GaussianMixture):
        raise TypeError(f"{name}: expected a GaussianMixture, got {type(mixture).__name__}")
    if dim is not None and mixture.dim != dim:
        raise ValueError(f"{name}: expected dimension {dim}, got {mixture.dim}")
    return mixture


def predict(mixture: GaussianMixture, model: PhdModel, *, offsets=None) -> GaussianMixture:
    """GM-PHD prediction: births, then spawns, then survivors (``docs/phd.md``). ``offsets``
    (J, dx): a known input per prior component added to its survivor's mean, ``F m_j + offset_j``
    (e.g. ``B u_j`` for an agent whose command is known)."""
    _check_mixture(mixture, model.dim_x)
    off = None if offsets is None else as_f64(offsets, "offsets", 2)
    return _mix(_core.phd_predict(model._core, mixture.weights, mixture.means, mixture.covs, off))


def update(
    mixture: GaussianMixture,
    model: PhdModel,
    Z,
    *,
    gate_probability: float | None = None,
    clutter=None,
    prune_threshold: float | None = None,
) -> GaussianMixture:
    """GM-PHD update of a predicted intensity with measurements ``Z`` (M, dz), without reduction
    (``prune_threshold`` fuses pruning in: the result equals update then :func:`prune`)."""
    _check_mixture(mixture, model.dim_x)
    Z = model._measurements(Z)
    per = model._clutter(Z, clutter)
    out = _core.phd_update(
        model._core,
        mixture.weights,
        mixture.means,
        mixture.covs,
        Z,
        model._kappa,
        per,
        None if gate_probability is None else as_scalar(gate_probability, "gate_probability"),
        None if prune_threshold is None else as_scalar(prune_threshold, "prune_threshold"),
    )
    return _mix(out)


def prune(mixture: GaussianMixture, threshold: float) -> GaussianMixture:
    """Keep components with ``w > threshold`` (dropped weight is not redistributed)."""
    _check_mixture(mixture)
    return _mix(
        _core.phd_prune(
            mixture.weights, mixture.means, mixture.covs, as_scalar(threshold, "threshold")
        )
    )


def merge(mixture: GaussianMixture, threshold: float) -> GaussianMixture:
    """Greedy merge around the heaviest component, Mahalanobis ``≤ threshold`` in each candidate's
    own covariance, moment-matched with the spread-of-means term (Vo & Ma, Table II)."""
    _check_mixture(mixture)
    return _mix(
        _core.phd_merge(
            mixture.weights, mixture.means, mixture.covs, as_scalar(threshold, "threshold")
        )
    )


def cap(mixture: GaussianMixture, max_components: int) -> GaussianMixture:
    """Keep the ``max_components`` heaviest components (sorted by weight) if there are more."""
    _check_mixture(mixture)
    return _mix(
        _core.phd_cap(
            mixture.weights, mixture.means, mixture.covs, _count(max_components, "max_components")
        )
    )


def reduce(
    mixture: GaussianMixture, prune_threshold: float, merge_threshold: float, max_components: int
) -> GaussianMixture:
    """Prune, merge, cap."""
    return cap(merge(prune(mixture, prune_threshold), merge_threshold), max_components)


def extract(mixture: GaussianMixture) -> np.ndarray:
    """State estimate: ``floor(w + 0.5)`` copies of each mean with ``w > 0.5`` — shape (n, d)."""
    _check_mixture(mixture)
    return _core.phd_extract(mixture.weights, mixture.means, mixture.covs)


def _pmf(cardinality, name: str = "cardinality") -> np.ndarray:
    c = as_f64(cardinality, name, 1)
    if c.shape[0] == 0:
        raise ValueError(f"{name}: expected at least one entry (P(n = 0)), got shape (0,)")
    return c


def cphd_predict(
    mixture: GaussianMixture, cardinality, model: PhdModel, *, offsets=None
) -> tuple[GaussianMixture, np.ndarray]:
    """GM-CPHD prediction (Vo, Vo & Cantoni 2007; ``docs/phd.md``, "Cardinalized PHD").

    Parameters
    ----------
    mixture : GaussianMixture
        The posterior intensity.
    cardinality : (N + 1,) array
        Its cardinality distribution P(n), n = 0..N (non-negative, summing to 1).
    model : PhdModel
    offsets : (J, dx) array, optional
        A known input per component added to its survivor's mean (as :func:`predict`).

    Returns
    -------
    (GaussianMixture, (N + 1,) array)
        The predicted intensity (the PHD's: births, spawns, survivors) and cardinality: the
        survivors thinned binomially with ``p_survival``, then Poisson births of mean the birth
        intensity's weight plus the spawned weight, truncated at N and renormalized.
    """
    _check_mixture(mixture, model.dim_x)
    off = None if offsets is None else as_f64(offsets, "offsets", 2)
    w, m, c, card = _core.cphd_predict(
        model._core, mixture.weights, mixture.means, mixture.covs, _pmf(cardinality), off
    )
    return GaussianMixture._trusted(w, m, c), card


def cphd_update(
    mixture: GaussianMixture,
    cardinality,
    model: PhdModel,
    Z,
    *,
    clutter_rate: float,
    clutter=None,
    gate_probability: float | None = None,
    prune_threshold: float | None = None,
) -> tuple[GaussianMixture, np.ndarray]:
    """GM-CPHD update of a predicted intensity and cardinality with measurements ``Z`` (M, dz).

    Clutter is Poisson with mean ``clutter_rate`` points per scan and intensity κ(z) (the model's
    ``clutter_intensity``, or ``clutter`` per measurement), which must be > 0. Components are
    ordered as the PHD's update (missed detections, then per measurement the components in its
    gate); ``prune_threshold`` fuses pruning in. Returns the updated intensity and cardinality
    distribution (the predicted one's length).
    """
    _check_mixture(mixture, model.dim_x)
    Z = model._measurements(Z)
    per = model._clutter(Z, clutter)
    w, m, c, card, _ = _core.cphd_update(
        model._core,
        mixture.weights,
        mixture.means,
        mixture.covs,
        _pmf(cardinality),
        Z,
        model._kappa,
        as_scalar(clutter_rate, "clutter_rate"),
        per,
        None if gate_probability is None else as_scalar(gate_probability, "gate_probability"),
        None if prune_threshold is None else as_scalar(prune_threshold, "prune_threshold"),
    )
    return GaussianMixture._trusted(w, m, c), card


def _count(v, name: str) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise TypeError(f"{name}: expected an int, got {type(v).__name__}")
    if v < 1:
        raise ValueError(f"{name}: must be >= 1, got {v}")
    if v >= 2**63:
        raise ValueError(f"{name}: must be < 2**63, got {v}")
    return int(v)


class GmPhdFilter:
    """GM-PHD filter over a :class:`PhdModel`.

    ``update(Z)`` applies the update and the reduction (prune with fused update, merge, cap);
    ``update(Z, reduce=False)`` the update alone. ``gate_probability``: a measurement updates a
    component only inside the χ²(dz) ellipsoid of that probability (``None``: no gating).

    Threads: a filter belongs to one thread at a time. Its scans release the GIL, and a call from
    another thread that overlaps a running one on the same filter (a scan, or a read such as
    ``intensity``, ``means`` or ``cardinality``) raises ``RuntimeError`` ("Already borrowed" or
    "Already mutably borrowed") without touching the filter; use one filter per thread, or a
    lock. The model (:class:`PhdModel`) never changes and may be shared; the module's free
    functions are thread-safe (``docs/design.md``, "Python threads").
    """

    def __init__(
        self,
        model: PhdModel,
        *,
        prune_threshold: float = 1e-5,
        merge_threshold: float = 4.0,
        max_components: int = 100,
        initial: GaussianMixture | None = None,
        gate_probability: float | None = None,
    ):
        if not isinstance(model, PhdModel):
            raise TypeError(f"model: expected a PhdModel, got {type(model).__name__}")
        init = None
        if initial is not None:
            _check_mixture(initial, model.dim_x, "initial")
            init = (initial.weights, initial.means, initial.covs)
        self.model = model
        self.prune_threshold = as_scalar(prune_threshold, "prune_threshold")
        self.merge_threshold = as_scalar(merge_threshold, "merge_threshold")
        self.max_components = _count(max_components, "max_components")
        self.gate_probability = (
            None if gate_probability is None else as_scalar(gate_probability, "gate_probability")
        )
        self._core = _core.GmPhdFilterCore(
            model._core,
            self.prune_threshold,
            self.merge_threshold,
            self.max_components,
            self.gate_probability,
            init,
        )
        self._intensity = None

    def predict(self, *, offsets=None) -> None:
        """Prediction step. ``offsets`` (J, dx): known input per current component, added to its
        survivor's predicted mean (see :func:`rfswarm.phd.predict`)."""
        self._core.predict(None if offsets is None else as_f64(offsets, "offsets", 2))
        self._intensity = None

    @property
    def means(self) -> np.ndarray:
        """Component means (J, dx) of the current intensity (cheaper than ``intensity``)."""
        return self._core.means()

    def update(self, Z, *, reduce: bool = True, clutter=None) -> None:
        Z = self.model._measurements(Z)
        per = self.model._clutter(Z, clutter)
        self._core.update(Z, self.model._kappa, per, bool(reduce))
        self._intensity = None

    def step(self, Z, *, clutter=None) -> None:
        """Predict, then update with reduction. Atomic: when it raises (bad ``Z`` or ``clutter``,
        a numerical failure) the intensity is the one before the call."""
        Z = self.model._measurements(Z)
        per = self.model._clutter(Z, clutter)
        self._core.step(Z, self.model._kappa, per)
        self._intensity = None

    def reduce(self) -> None:
        self._core.reduce()
        self._intensity = None

    @property
    def intensity(self) -> GaussianMixture:
        if self._intensity is None:
            self._intensity = _mix(self._core.intensity())
        return self._intensity

    @intensity.setter
    def intensity(self, mixture: GaussianMixture) -> None:
        _check_mixture(mixture, self.model.dim_x, "intensity")
        self._core.set_intensity(mixture.weights, mixture.means, mixture.covs)
        self._intensity = None

    @property
    def cardinality(self) -> float:
        """Expected number of targets, ``Σ w``."""
        return self._core.cardinality

    @property
    def pruned_weight(self) -> float:
        """Weight dropped by the last reduction (pruning and capping), never redistributed."""
        return self._core.pruned_weight

    @property
    def n_components(self) -> int:
        return self._core.n_components

    def extract(self) -> np.ndarray:
        """State estimate (n, dx): ``floor(w + 0.5)`` copies of each mean with ``w > 0.5``."""
        return self._core.extract()


class GmCphdFilter(GmPhdFilter):
    """GM-CPHD filter over a :class:`PhdModel` (Vo, Vo & Cantoni 2007): the GM-PHD intensity
    and, beside it, the full cardinality distribution P(n), n = 0..``max_cardinality``.

    Where the PHD's expected count ``Σ w`` drops by ``(1 − p_d)`` of an agent at every missed
    detection, the CPHD's distribution moves only as far as the evidence for a missing target
    warrants, so its MAP count does not flicker with each missed scan. Equations and numerics:
    ``docs/phd.md``, "Cardinalized PHD".

    Parameters
    ----------
    model : PhdModel
        The same model as the PHD's; its ``clutter_intensity`` κ(z) must be > 0.
    clutter_rate : float
        Mean number of clutter points per scan (Poisson); the clutter's spatial density is
        κ(z)/``clutter_rate``.
    max_cardinality : int
        Largest number of targets represented (the update costs O(``max_cardinality`` · M)).
    prune_threshold, merge_threshold, max_components, gate_probability
        As :class:`GmPhdFilter`; the reduction leaves the cardinality distribution unchanged.
    initial : GaussianMixture, optional
        Initial intensity (None: empty).
    initial_cardinality : array of length ≤ max_cardinality + 1, optional
        Initial P(n) (zero-padded; non-negative, summing to 1). None: Poisson with mean the
        initial intensity's weight, truncated at ``max_cardinality`` and renormalized.

    Raises
    ------
    ValueError
        ``clutter_rate`` not finite and > 0, ``max_cardinality`` < 1 or below the initial
        intensity's weight, a malformed ``initial_cardinality``, and what :class:`GmPhdFilter`
        refuses.

    Examples
    --------
    >>> import numpy as np, rfswarm
    >>> birth = rfswarm.GaussianMixture(np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2, 2)))
    >>> model = rfswarm.PhdModel(np.eye(2), 0.01 * np.eye(2), np.eye(2), 0.1 * np.eye(2),
    ...     p_survival=0.99, p_detection=0.9, clutter_intensity=1e-3, birth=birth)
    >>> x0 = rfswarm.GaussianMixture(np.ones(2), np.array([[0.0, 0.0], [5.0, 5.0]]),
    ...     np.stack([np.eye(2)] * 2))
    >>> f = rfswarm.GmCphdFilter(model, clutter_rate=1.0, max_cardinality=10, initial=x0,
    ...     initial_cardinality=[0.0, 0.0, 1.0])  # two agents, known
    >>> f.step(np.array([[0.1, -0.1]]))  # one of them missed
    >>> f.cardinality_map, round(float(f.cardinality_distribution[2]), 3)
    (2, 0.908)
    >>> g = rfswarm.GmPhdFilter(model, initial=x0)
    >>> g.step(np.array([[0.1, -0.1]]))
    >>> round(g.cardinality, 3)  # the PHD's count loses 0.8 of the missed agent
    1.19
    """

    def __init__(
        self,
        model: PhdModel,
        *,
        clutter_rate: float,
        max_cardinality: int = 100,
        prune_threshold: float = 1e-5,
        merge_threshold: float = 4.0,
        max_components: int = 100,
        initial: GaussianMixture | None = None,
        initial_cardinality=None,
        gate_probability: float | None = None,
    ):
        if not isinstance(model, PhdModel):
            raise TypeError(f"model: expected a PhdModel, got {type(model).__name__}")
        init = None
        if initial is not None:
            _check_mixture(initial, model.dim_x, "initial")
            init = (initial.weights, initial.means, initial.covs)
        self.model = model
        self.clutter_rate = as_scalar(clutter_rate, "clutter_rate")
        self.max_cardinality = _count(max_cardinality, "max_cardinality")
        self.prune_threshold = as_scalar(prune_threshold, "prune_threshold")
        self.merge_threshold = as_scalar(merge_threshold, "merge_threshold")
        self.max_components = _count(max_components, "max_components")
        self.gate_probability = (
            None if gate_probability is None else as_scalar(gate_probability, "gate_probability")
        )
        card = None
        if initial_cardinality is not None:
            c = _pmf(initial_cardinality, "initial_cardinality")
            n = self.max_cardinality + 1
            if c.shape[0] > n:
                raise ValueError(
                    f"initial_cardinality: expected at most max_cardinality + 1 = {n} entries,"
                    f" got {c.shape[0]}"
                )
            card = np.zeros(n)
            card[: c.shape[0]] = c
        self._core = _core.GmCphdFilterCore(
            model._core,
            self.clutter_rate,
            self.max_cardinality,
            self.prune_threshold,
            self.merge_threshold,
            self.max_components,
            self.gate_probability,
            init,
            card,
        )
        self._intensity = None

    @property
    def cardinality_distribution(self) -> np.ndarray:
        """P(n), n = 0..``max_cardinality`` (a copy)."""
        return self._core.cardinality_distribution()

    @cardinality_distribution.setter
    def cardinality_distribution(self, pmf) -> None:
        self._core.set_cardinality_distribution(_pmf(pmf, "cardinality_distribution"))

    @property
    def cardinality(self) -> float:
        """Expected number of targets, ``Σ n P(n)``."""
        return self._core.cardinality

    @property
    def cardinality_map(self) -> int:
        """The most probable number of targets (the smallest n of largest P(n))."""
        return self._core.cardinality_map

    def add_births(self, mixture: GaussianMixture) -> None:
        """Add ``mixture``'s components to the intensity as births (e.g. measurement-driven):
        they are appended, and the cardinality distribution is convolved with a Poisson
        distribution of their total weight (truncated at ``max_cardinality``, renormalized)."""
        _check_mixture(mixture, self.model.dim_x, "births")
        self._core.add_births(mixture.weights, mixture.means, mixture.covs)
        self._intensity = None

    def extract(self) -> np.ndarray:
        """State estimate (n̂, dx): the means of the ``cardinality_map`` heaviest components
        (weight descending, ties: lowest index; fewer if there are fewer components)."""
        return self._core.extract()
