"""Set metrics: OSPA (Schuhmacher, Vo & Vo 2008) with its localization and cardinality parts."""

from __future__ import annotations

import numpy as np


def _hungarian(cost: np.ndarray) -> np.ndarray:
    """Minimum-cost assignment of a square matrix (Kuhn–Munkres, O(n³)); returns col of each row."""
    n = cost.shape[0]
    INF = float("inf")
    u = np.zeros(n + 1)
    v = np.zeros(n + 1)
    p = np.zeros(n + 1, dtype=int)
    way = np.zeros(n + 1, dtype=int)
    for i in range(1, n + 1):
        p[0] = i
        j0 = 0
        minv = np.full(n + 1, INF)
        used = np.zeros(n + 1, dtype=bool)
        while True:
            used[j0] = True
            i0 = p[j0]
            delta = INF
            j1 = 0
            for j in range(1, n + 1):
                if not used[j]:
                    cur = cost[i0 - 1, j - 1] - u[i0] - v[j]
                    if cur < minv[j]:
                        minv[j] = cur
                        way[j] = j0
                    if minv[j] < delta:
                        delta = minv[j]
                        j1 = j
            for j in range(n + 1):
                if used[j]:
                    u[p[j]] += delta
                    v[j] -= delta
                else:
                    minv[j] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while True:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
            if j0 == 0:
                break
    col = np.zeros(n, dtype=int)
    for j in range(1, n + 1):
        if p[j] > 0:
            col[p[j] - 1] = j - 1
    return col


def ospa(X, Y, c: float = 10.0, p: float = 2.0) -> dict:
    """OSPA distance of order ``p`` and cutoff ``c`` between point sets X (m, d) and Y (n, d).

    Exact: the optimal assignment is computed on ``min(d, c)^p`` (not on d, which is wrong for
    p ≠ 1). Returns ``{"ospa", "localization", "cardinality"}`` with
    ``ospa^p = localization^p + cardinality^p``.
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    Y = np.atleast_2d(np.asarray(Y, dtype=float))
    if X.size == 0:
        X = X.reshape(0, Y.shape[1] if Y.size else 1)
    if Y.size == 0:
        Y = Y.reshape(0, X.shape[1])
    if not (np.isfinite(c) and c > 0):
        raise ValueError("c: must be finite and > 0")
    if not (np.isfinite(p) and p >= 1):
        raise ValueError("p: must be >= 1")
    m, n = X.shape[0], Y.shape[0]
    if m == 0 and n == 0:
        return {"ospa": 0.0, "localization": 0.0, "cardinality": 0.0}
    if m == 0 or n == 0:
        return {"ospa": float(c), "localization": 0.0, "cardinality": float(c)}
    if X.shape[1] != Y.shape[1]:
        raise ValueError(f"Y: dimension {Y.shape[1]} does not match X's {X.shape[1]}")
    if m > n:
        X, Y, m, n = Y, X, n, m
    D = np.minimum(np.linalg.norm(X[:, None, :] - Y[None, :, :], axis=2), c) ** p
    square = np.full((n, n), 0.0)
    square[:m, :] = D
    col = _hungarian(square)
    loc = D[np.arange(m), col[:m]].sum()
    card = c**p * (n - m)
    return {
        "ospa": float(((loc + card) / n) ** (1 / p)),
        "localization": float((loc / n) ** (1 / p)),
        "cardinality": float((card / n) ** (1 / p)),
    }
