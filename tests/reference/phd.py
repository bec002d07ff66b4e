"""NumPy/SciPy reference of the GM-PHD filter (Vo & Ma 2006) and of OSPA: the test oracle.

Follows ``docs/phd.md`` to the letter, component order included, so that the Rust filter can be
compared with it entry by entry.  Written for clarity, not speed: plain loops, one component at a
time, every formula as in the paper.  Nothing here may be reused by the code under test.

Conventions
-----------
A mixture is ``(w, m, P)`` with ``w`` shape (J,), ``m`` shape (J, d), ``P`` shape (J, d, d);
J = 0 is allowed.  A spawn term is ``(w_beta, F_beta, d_beta, Q_beta)``.

Predict, output order: births; spawns (for each term beta, for each prior j); survivors.
Update, output order: missed detections (for each j); then for each measurement l, for each j.
Reduce: prune (keep w > T), merge (heaviest first, ties: lowest index; Mahalanobis with the
candidate's own covariance P_i, <= U), cap (J_max heaviest, sorted by weight descending, stable).
Extract: floor(w + 0.5) copies of the mean of every component with w > 0.5.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.stats import chi2

__all__ = [
    "empty",
    "predict_ref",
    "update_ref",
    "prune_ref",
    "merge_ref",
    "cap_ref",
    "reduce_ref",
    "extract_ref",
    "filter_run_ref",
    "gate_threshold",
    "mahalanobis2",
    "ospa_bruteforce",
]


def empty(d):
    """The empty mixture of dimension d."""
    return np.zeros(0), np.zeros((0, d)), np.zeros((0, d, d))


def _stack(ws, ms, Ps, d):
    if not ws:
        return empty(d)
    return np.array(ws, dtype=float), np.array(ms, dtype=float), np.array(Ps, dtype=float)


def _mixture(w, m, P):
    w = np.asarray(w, dtype=float).reshape(-1)
    m = np.asarray(m, dtype=float)
    P = np.asarray(P, dtype=float)
    J = w.shape[0]
    if m.ndim != 2 or m.shape[0] != J or P.shape != (J, m.shape[1], m.shape[1]):
        raise ValueError("mixture arrays must have shapes (J,), (J, d), (J, d, d)")
    return w, m, P


def _sym(A):
    return 0.5 * (A + A.T)


# ----------------------------------------------------------------------------------------------
# Predict
# ----------------------------------------------------------------------------------------------


def predict_ref(w, m, P, F, Q, p_survival, birth, spawn=()):
    """The predicted intensity (Vo & Ma eqs. 20-23).

    Parameters
    ----------
    w, m, P : the posterior mixture of the previous scan.
    F, Q : motion model, x' = F x + w, w ~ N(0, Q).
    p_survival : float.
    birth : (bw, bm, bP), a mixture (possibly empty).
    spawn : sequence of (w_beta, F_beta, d_beta, Q_beta).

    Output order: births; for each spawn term beta, for each j: (w_beta w_j, F_beta m_j + d_beta,
    F_beta P_j F_beta^T + Q_beta); for each j: (p_s w_j, F m_j, F P_j F^T + Q).
    """
    w, m, P = _mixture(w, m, P)
    F = np.asarray(F, dtype=float)
    Q = np.asarray(Q, dtype=float)
    d = F.shape[0]
    bw, bm, bP = _mixture(*birth)
    ws, ms, Ps = [], [], []
    # 1. births
    for i in range(bw.shape[0]):
        ws.append(bw[i])
        ms.append(bm[i].copy())
        Ps.append(bP[i].copy())
    # 2. spawns
    for wb, Fb, db, Qb in spawn or ():
        Fb = np.asarray(Fb, dtype=float)
        db = np.asarray(db, dtype=float).reshape(-1)
        Qb = np.asarray(Qb, dtype=float)
        for j in range(w.shape[0]):
            ws.append(float(wb) * w[j])
            ms.append(Fb @ m[j] + db)
            Ps.append(Fb @ P[j] @ Fb.T + Qb)
    # 3. survivors
    for j in range(w.shape[0]):
        ws.append(float(p_survival) * w[j])
        ms.append(F @ m[j])
        Ps.append(F @ P[j] @ F.T + Q)
    return _stack(ws, ms, Ps, d)


# ----------------------------------------------------------------------------------------------
# Update
# ----------------------------------------------------------------------------------------------


def gate_threshold(gate_probability, dz):
    """gamma: the chi-square(dz) quantile of the gate probability."""
    return float(chi2.ppf(gate_probability, dz))


def _log_gauss(z, eta, S):
    """ln N(z; eta, S)."""
    dz = z.shape[0]
    r = z - eta
    sign, logdet = np.linalg.slogdet(S)
    if sign <= 0:
        raise ValueError("S is not positive definite")
    return (
        -0.5 * float(r @ np.linalg.solve(S, r)) - 0.5 * logdet - 0.5 * dz * math.log(2.0 * math.pi)
    )


def _kappa_values(clutter, Z):
    """kappa(z_l) for every measurement: a scalar, a callable Z -> (M,), or an (M,) array."""
    M = Z.shape[0]
    if callable(clutter):
        k = np.asarray(clutter(Z), dtype=float).reshape(-1)
    else:
        k = np.asarray(clutter, dtype=float)
        k = np.full(M, float(k)) if k.ndim == 0 else k.reshape(-1)
    if k.shape != (M,):
        raise ValueError(f"clutter: expected {M} values, got shape {k.shape}")
    return k


def update_ref(w, m, P, H, R, p_detection, clutter, Z, gate_probability=None):
    """The raw GM-PHD update (Vo & Ma eqs. 24-28), no reduction.

    ``clutter``: kappa as a constant, a callable ``Z (M, dz) -> (M,)`` or an (M,) array.
    ``gate_probability``: None (no gating) or P_G; a pair (j, l) exists only when
    (z_l - eta_j)^T S_j^{-1} (z_l - eta_j) <= chi2.ppf(P_G, dz).

    Per component once: eta_j = H m_j, S_j = H P_j H^T + R, K_j = P_j H^T S_j^{-1},
    P_j^+ = P_j - K_j S_j K_j^T, symmetrized.  Output order: the J missed-detection terms
    ((1 - p_d) w_j, m_j, P_j); then for each measurement l, for each j with an existing pair:
    (p_d w_j q_j(z_l) / (kappa(z_l) + p_d sum_{i in pairs of l} w_i q_i(z_l)),
     m_j + K_j (z_l - eta_j), P_j^+).  A zero denominator gives weight 0.
    """
    w, m, P = _mixture(w, m, P)
    H = np.asarray(H, dtype=float)
    R = np.asarray(R, dtype=float)
    Z = np.asarray(Z, dtype=float).reshape(-1, H.shape[0])
    J, d = m.shape
    M, dz = Z.shape
    pd = float(p_detection)
    kappa = _kappa_values(clutter, Z)
    gamma = None if gate_probability is None else gate_threshold(gate_probability, dz)

    # per-component quantities, independent of z
    eta, S, K, Pplus = [], [], [], []
    for j in range(J):
        Sj = H @ P[j] @ H.T + R
        Sj = _sym(Sj)
        Kj = np.linalg.solve(Sj, H @ P[j]).T  # P H^T S^{-1}  (S and P symmetric)
        eta.append(H @ m[j])
        S.append(Sj)
        K.append(Kj)
        Pplus.append(_sym(P[j] - Kj @ Sj @ Kj.T))

    ws, ms, Ps = [], [], []
    # 1. missed detections
    for j in range(J):
        ws.append((1.0 - pd) * w[j])
        ms.append(m[j].copy())
        Ps.append(P[j].copy())
    # 2. detections, measurement-major
    for iz in range(M):
        z = Z[iz]
        pairs = []  # (j, p_d w_j q_j(z))
        for j in range(J):
            r = z - eta[j]
            if gamma is not None and float(r @ np.linalg.solve(S[j], r)) > gamma:
                continue
            q = math.exp(_log_gauss(z, eta[j], S[j]))
            pairs.append((j, pd * w[j] * q))
        denom = kappa[iz] + sum(t for _, t in pairs)
        for j, t in pairs:
            ws.append(t / denom if denom > 0 else 0.0)
            ms.append(m[j] + K[j] @ (z - eta[j]))
            Ps.append(Pplus[j].copy())
    return _stack(ws, ms, Ps, d)


def mahalanobis2(z, eta, S):
    """(z - eta)^T S^{-1} (z - eta)."""
    r = np.asarray(z, float) - np.asarray(eta, float)
    return float(r @ np.linalg.solve(S, r))


# ----------------------------------------------------------------------------------------------
# Reduce
# ----------------------------------------------------------------------------------------------


def prune_ref(w, m, P, threshold):
    """Keep the components with w > T, in order.  Returns ((w, m, P), dropped weight).
    The kept weights are not renormalized."""
    w, m, P = _mixture(w, m, P)
    keep = [i for i in range(w.shape[0]) if w[i] > threshold]
    dropped = float(sum(w[i] for i in range(w.shape[0]) if not w[i] > threshold))
    return (w[keep].copy(), m[keep].copy(), P[keep].copy()), dropped


def merge_ref(w, m, P, threshold):
    """Vo & Ma Table II merging.

    Repeat while components remain: j = the heaviest remaining (ties: lowest index);
    L = {i remaining : (m_i - m_j)^T P_i^{-1} (m_i - m_j) <= U}; the merged component is
    w~ = sum_L w_i, m~ = sum_L w_i m_i / w~, P~ = sum_L w_i (P_i + (m~ - m_i)(m~ - m_i)^T) / w~,
    sums in increasing index order.  Output in merge order."""
    w, m, P = _mixture(w, m, P)
    J, d = m.shape
    remaining = list(range(J))
    ws, ms, Ps = [], [], []
    while remaining:
        j = remaining[0]
        for i in remaining[1:]:
            if w[i] > w[j]:  # strict: the lowest index wins ties
                j = i
        L = [i for i in remaining if mahalanobis2(m[i], m[j], P[i]) <= threshold]
        wt = 0.0
        for i in L:
            wt += w[i]
        mt = np.zeros(d)
        for i in L:
            mt += w[i] * m[i]
        mt = mt / wt if wt > 0 else m[j].copy()
        Pt = np.zeros((d, d))
        for i in L:
            e = mt - m[i]
            Pt += w[i] * (P[i] + np.outer(e, e))
        Pt = Pt / wt if wt > 0 else P[j].copy()
        ws.append(wt)
        ms.append(mt)
        Ps.append(Pt)
        remaining = [i for i in remaining if i not in L]
    return _stack(ws, ms, Ps, d)


def cap_ref(w, m, P, max_components):
    """If more than J_max components: the J_max heaviest, sorted by weight descending (stable for
    ties); otherwise unchanged.  No renormalization."""
    w, m, P = _mixture(w, m, P)
    if w.shape[0] <= max_components:
        return w.copy(), m.copy(), P.copy()
    order = sorted(range(w.shape[0]), key=lambda i: -w[i])[:max_components]  # sorted() is stable
    return w[order].copy(), m[order].copy(), P[order].copy()


def reduce_ref(w, m, P, prune_threshold, merge_threshold, max_components):
    """prune, then merge, then cap.  Returns ((w, m, P), weight dropped by prune)."""
    (w, m, P), dropped = prune_ref(w, m, P, prune_threshold)
    w, m, P = merge_ref(w, m, P, merge_threshold)
    w, m, P = cap_ref(w, m, P, max_components)
    return (w, m, P), dropped


def extract_ref(w, m, P=None):
    """For each component in order with w > 0.5: floor(w + 0.5) copies of its mean -> (n, d)."""
    w = np.asarray(w, dtype=float).reshape(-1)
    m = np.asarray(m, dtype=float)
    rows = []
    for i in range(w.shape[0]):
        if w[i] > 0.5:
            for _ in range(int(math.floor(w[i] + 0.5))):
                rows.append(m[i].copy())
    if not rows:
        return np.zeros((0, m.shape[1]))
    return np.array(rows)


# ----------------------------------------------------------------------------------------------
# A whole filter run
# ----------------------------------------------------------------------------------------------


def filter_run_ref(
    model,
    scans,
    initial=None,
    prune_threshold=1e-5,
    merge_threshold=4.0,
    max_components=100,
    gate_probability=None,
):
    """The GmPhdFilter loop: for each scan Z, predict, update, reduce.

    ``model``: dict with keys F, Q, H, R, p_survival, p_detection, clutter, birth, spawn.
    Returns a list of (mixture after the scan, weight dropped by that scan's reduction,
    total weight before the reduction)."""
    d = np.asarray(model["F"]).shape[0]
    cur = empty(d) if initial is None else tuple(np.asarray(a, float) for a in initial)
    out = []
    for Z in scans:
        pred = predict_ref(
            *cur,
            model["F"],
            model["Q"],
            model["p_survival"],
            model["birth"],
            model.get("spawn") or (),
        )
        upd = update_ref(
            *pred,
            model["H"],
            model["R"],
            model["p_detection"],
            model["clutter"],
            Z,
            gate_probability=gate_probability,
        )
        cur, dropped = reduce_ref(*upd, prune_threshold, merge_threshold, max_components)
        out.append((cur, dropped, float(np.sum(upd[0]))))
    return out


# ----------------------------------------------------------------------------------------------
# OSPA, by brute force
# ----------------------------------------------------------------------------------------------


def ospa_bruteforce(X, Y, c, p):
    """OSPA (Schuhmacher, Vo & Vo 2008) by enumerating every injective assignment of the smaller
    set into the larger one (sets up to ~7 points).

    d^(c)(x, y) = min(c, ||x - y||);  with m = |X| <= n = |Y| (swap otherwise):
    ospa = ((min_pi sum_i d^(c)(x_i, y_pi(i))^p + c^p (n - m)) / n)^(1/p),
    localization = (min_pi sum / n)^(1/p), cardinality = (c^p (n - m) / n)^(1/p).
    Both empty: all 0.  Returns {"ospa", "localization", "cardinality"}."""
    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float)
    m, n = X.shape[0], Y.shape[0]
    if m > n:
        X, Y, m, n = Y, X, n, m
    if n == 0:
        return {"ospa": 0.0, "localization": 0.0, "cardinality": 0.0}
    best = math.inf
    for perm in itertools.permutations(range(n), m):
        s = 0.0
        for i in range(m):
            s += min(c, float(np.linalg.norm(X[i] - Y[perm[i]]))) ** p
        best = min(best, s)
    card = c**p * (n - m)
    return {
        "ospa": ((best + card) / n) ** (1.0 / p),
        "localization": (best / n) ** (1.0 / p),
        "cardinality": (card / n) ** (1.0 / p),
    }
