"""Sparse LQR (Lin, Fardad & Jovanović 2013): from a centralized gain to localized and
decentralized ones, along a γ path, by proximal Newton (default) or by the paper's ADMM. Both
algorithms are documented step by step in ``docs/sparse_lqr.md``."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from . import _core
from ._validate import as_f64, as_scalar


@dataclass(frozen=True)
class SparseGain:
    """One point of the γ path (feedback ``u = −F x``).

    ``iterations`` counts ADMM iterations or proximal Newton steps; ``converged`` says the method
    met its tolerance and the gain is stabilizing. ``optimality`` is the relative subgradient
    residual of the ℓ1 problem at the unpolished sparse gain G (ADMM's sparse iterate, Newton's
    iterate): ``‖r‖_F / (‖∇J‖_F + γ‖W_S‖_F + 10⁻⁸ J_c/‖F_c‖_F)`` with, per entry (or block) b,
    ``r_b = ∇J_b + γ W_b G_b/‖G_b‖`` where ``G_b ≠ 0`` and ``max(‖∇J_b‖ − γ W_b, 0)`` where it is
    zero; W = 1/(|G| + reweight_eps) for the weighted ℓ1, ones for ℓ1, NaN for the cardinality
    penalty or a G that does not stabilize. ``F``, ``J`` and ``loss`` are those of the polished
    gain (the structured optimum on G's pattern) when ``polish``."""

    gamma: float
    F: np.ndarray
    nnz: int
    nnz_blocks: int
    J: float
    loss: float
    iterations: int
    converged: bool
    optimality: float
    stability_margin: float
    polish_gradient: float
    polish_iterations: int
    polish_converged: bool

    @property
    def stabilizing(self) -> bool:
        """True when ``A − BF`` is stable (positive margin)."""
        return bool(self.stability_margin > 0)


@dataclass(frozen=True)
class SparseLqrPath:
    """The γ path: the centralized optimum ``F_c``, ``J_c`` and one :class:`SparseGain` per γ."""

    F_c: np.ndarray
    J_c: float
    gains: list = field(default_factory=list)
    time: str = "discrete"
    method: str = "newton"

    def __len__(self) -> int:
        return len(self.gains)

    def __iter__(self) -> Iterator[SparseGain]:
        return iter(self.gains)

    def __getitem__(self, i) -> SparseGain:
        return self.gains[i]

    @property
    def gammas(self) -> np.ndarray:
        return np.array([g.gamma for g in self.gains])

    @property
    def nnz(self) -> np.ndarray:
        return np.array([g.nnz for g in self.gains])

    @property
    def loss(self) -> np.ndarray:
        return np.array([g.loss for g in self.gains])


def sparse_lqr(
    A,
    B,
    Q,
    R,
    gammas,
    *,
    B2=None,
    time: str = "discrete",
    penalty: str = "weighted_l1",
    rho: float = 100.0,
    eps: float = 1e-4,
    max_iter: int = 100,
    F0=None,
    polish: bool = True,
    block: Optional[tuple[int, int]] = None,
    reweight_eps: float = 1e-3,
    method: str = "newton",
    tol: float = 1e-4,
) -> SparseLqrPath:
    """Sparsity-promoting LQR path ``min J(F) + γ g(F)``, warm-started along ``gammas``.

    ``J(F) = trace(B2ᵀ P(F) B2)`` for ``u = −F x``. ``time`` is ``"discrete"`` (``x⁺ = Ax + Bu``,
    the form the paper applies to RFS gains) or ``"continuous"``. ``penalty`` is
    ``"weighted_l1"`` (reweighted, ``W = 1/(|F| + reweight_eps)`` from the current iterate,
    default), ``"l1"`` or ``"cardinality"`` (ADMM only). ``block=(r, c)`` makes the sparsity act
    on r×c blocks (``(3, 6)``: which agents talk to which). ``F0`` (default: the LQR gain) must be
    stabilizing (:class:`rfswarm.NotStabilizingError` otherwise). Each gain is polished on its
    pattern when ``polish``. γ values are processed in the given order (sort them increasing).

    ``method="newton"`` (default): proximal Newton — per step one Gramian pair, a quadratic model
    with the Gauss–Newton Hessian ``D ↦ 2 M D L`` minimized with the penalty by an inner ADMM
    that needs no Lyapunov solve, and a line search that keeps F stabilizing; a γ ends when the
    relative subgradient residual (:attr:`SparseGain.optimality`) is below ``tol``, or after
    ``max_iter`` steps. ``method="admm"``: the paper's ADMM with Anderson–Moore F-steps; ``rho``
    is its penalty parameter, ``eps`` its tolerance on ``‖F − G‖_F`` and ``‖G − G_old‖_F``,
    ``max_iter`` its iterations per γ. ``reweight_eps`` is the ε of the weighted ℓ1 in both.
    """
    g = np.atleast_1d(as_f64(gammas, "gammas"))
    if g.ndim != 1:
        raise ValueError(f"gammas: expected a 1-D sequence, got shape {g.shape}")
    if penalty not in ("weighted_l1", "l1", "cardinality"):
        raise ValueError(f'penalty: must be "weighted_l1", "l1" or "cardinality", got {penalty!r}')
    if method not in ("newton", "admm"):
        raise ValueError(f'method: must be "newton" or "admm", got {method!r}')
    if method == "newton" and penalty == "cardinality":
        raise ValueError(
            'penalty: "cardinality" has no proximal Newton model (it is not convex on any '
            'orthant); use method="admm"'
        )
    if time not in ("discrete", "continuous"):
        raise ValueError(f'time: must be "discrete" or "continuous", got {time!r}')
    if (
        isinstance(max_iter, bool)
        or not isinstance(max_iter, (int, np.integer))
        or not 1 <= max_iter < 2**63
    ):
        raise ValueError(f"max_iter: must be a positive integer below 2**63, got {max_iter!r}")
    if block is not None:
        if len(block) != 2 or any(
            isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1 for v in block
        ):
            raise ValueError(f"block: expected (rows, cols) of positive integers, got {block!r}")
        block = (int(block[0]), int(block[1]))
    F_c, J_c, raw = _core.sparse_lqr(
        as_f64(A, "A", 2),
        as_f64(B, "B", 2),
        as_f64(Q, "Q", 2),
        as_f64(R, "R", 2),
        np.ascontiguousarray(g),
        None if B2 is None else as_f64(B2, "B2", 2),
        time,
        penalty,
        as_scalar(rho, "rho"),
        as_scalar(eps, "eps"),
        int(max_iter),
        None if F0 is None else as_f64(F0, "F0", 2),
        bool(polish),
        block,
        as_scalar(reweight_eps, "reweight_eps"),
        method,
        as_scalar(tol, "tol"),
    )
    return SparseLqrPath(
        F_c=F_c, J_c=J_c, gains=[SparseGain(**d) for d in raw], time=time, method=method
    )
