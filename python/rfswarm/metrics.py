"""Set metrics: OSPA (Schuhmacher, Vo & Vo 2008) with its localization and cardinality parts,
and the optimal assignment it rests on (both in the Rust core)."""

from __future__ import annotations

import numpy as np

from . import _core
from ._validate import as_f64, as_scalar


def _points(X, name: str, other_dim: int | None = None) -> np.ndarray:
    X = as_f64(X, name)
    if X.size == 0:
        return np.zeros((0, other_dim or 1))
    if X.ndim == 1:
        X = X.reshape(1, -1)
    if X.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D array (n, d), got shape {X.shape}")
    return np.ascontiguousarray(X)


def ospa(X, Y, c: float = 10.0, p: float = 2.0) -> dict:
    """OSPA distance of order ``p`` and cutoff ``c`` between point sets X (m, d) and Y (n, d).

    Exact: the optimal assignment is computed on ``min(d, c)^p`` (not on d, which is wrong for
    p ≠ 1). Returns ``{"ospa", "localization", "cardinality"}`` with
    ``ospa^p = localization^p + cardinality^p``. Empty sets are allowed (both empty: 0; one
    empty: c). A 1-D array is one point.
    """
    Xa = as_f64(X, "X")
    Ya = as_f64(Y, "Y")
    dx = Xa.shape[-1] if Xa.size and Xa.ndim else None
    dy = Ya.shape[-1] if Ya.size and Ya.ndim else None
    Xp = _points(Xa, "X", dy)
    Yp = _points(Ya, "Y", dx)
    o, loc, card = _core.ospa(Xp, Yp, as_scalar(c, "c"), as_scalar(p, "p"))
    return {"ospa": o, "localization": loc, "cardinality": card}


def linear_sum_assignment(cost) -> np.ndarray:
    """Minimum-cost assignment of a (rows, cols) cost matrix: returns ``col`` with row i assigned to
    column ``col[i]`` (rows ≤ cols; transpose otherwise). Shortest augmenting paths, O(rows²·cols)."""
    C = as_f64(cost, "cost", 2)
    if C.shape[0] > C.shape[1]:
        raise ValueError(f"cost: needs rows <= cols, got shape {C.shape} (transpose it)")
    return np.asarray(_core.linear_sum_assignment(C), dtype=np.intp)
