"""Fast vectorized NumPy implementation of the RFS cost (value, gradient, Hessian w.r.t. the means
of f): the baseline the benchmarks compare the Rust core against.

Same mathematics as :mod:`reference.rfs_cost` (the clear, loop-based oracle it is tested against),
organised for speed:

* every pair is evaluated at once.  The per-pair d x d algebra (Cholesky, triangular inverse,
  S^{-1} delta) is written out entry by entry in a structure-of-arrays layout ``(d, d, pairs)``:
  each of the O(d^3) scalar steps is one NumPy operation over all pairs.  For d = 6 this is
  several times faster than ``np.linalg.inv`` / ``np.linalg.cholesky`` on a ``(pairs, d, d)``
  stack, which call LAPACK once per 6 x 6 matrix;
* the f-f term is symmetric in (i, j): only the pairs i < j are factorized and evaluated;
* when all covariances of f are equal (and, for the cross term, all of g equal too) one
  factorization serves every pair and the contractions are BLAS matrix products;
* the Hessian is assembled with one scatter of the off-diagonal blocks and ``np.bincount`` /
  axis sums for the diagonal blocks.

``derivatives`` = 0 computes only what the value needs (forward substitution), 1 adds the
back substitution for s = S^{-1} delta, 2 forms S^{-1} for the Hessian.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["rfs_cost_vectorized", "l2_vectorized"]

_LOG2PI = math.log(2.0 * math.pi)


# ----------------------------------------------------------------------------------------------
# Batched small-matrix algebra in structure-of-arrays layout: S has shape (d, d, B)
# ----------------------------------------------------------------------------------------------


def _cholesky_soa(S):
    """Lower Cholesky factor of every S[:, :, b]: returns (L as nested lists of (B,) arrays,
    reciprocal diagonal list, logdet (B,))."""
    d = S.shape[0]
    L = [[None] * d for _ in range(d)]
    rdiag = [None] * d
    logdet = 0.0
    for j in range(d):
        acc = S[j, j] - L[j][0] * L[j][0] if j > 0 else S[j, j]
        for k in range(1, j):
            acc -= L[j][k] * L[j][k]
        ljj = np.sqrt(acc)
        L[j][j] = ljj
        rdiag[j] = 1.0 / ljj
        logdet = logdet + np.log(ljj)
        for i in range(j + 1, d):
            acc = S[i, j] - L[i][0] * L[j][0] if j > 0 else S[i, j].copy()
            for k in range(1, j):
                acc -= L[i][k] * L[j][k]
            acc *= rdiag[j]
            L[i][j] = acc
    return L, rdiag, 2.0 * logdet


def _forward_soa(L, rdiag, delta):
    """z = L^{-1} delta for delta (d, B); returns list of (B,) arrays."""
    d = len(rdiag)
    z = [None] * d
    for i in range(d):
        acc = delta[i] - L[i][0] * z[0] if i > 0 else delta[i].copy()
        for k in range(1, i):
            acc -= L[i][k] * z[k]
        acc *= rdiag[i]
        z[i] = acc
    return z


def _backward_soa(L, rdiag, z):
    """s = L^{-T} z; returns (d, B) array."""
    d = len(rdiag)
    s = [None] * d
    for i in range(d - 1, -1, -1):
        acc = z[i].copy() if i == d - 1 else z[i] - L[i + 1][i] * s[i + 1]
        for k in range(i + 2, d):
            acc -= L[k][i] * s[k]
        acc *= rdiag[i]
        s[i] = acc
    return np.stack(s)


def _inverse_soa(L, rdiag):
    """S^{-1} = L^{-T} L^{-1} as a (d, d, B) array."""
    d = len(rdiag)
    X = [[None] * d for _ in range(d)]  # X = L^{-1}, lower triangular
    for i in range(d):
        X[i][i] = rdiag[i]
        for j in range(i):
            acc = L[i][j] * X[j][j]
            for k in range(j + 1, i):
                acc = acc + L[i][k] * X[k][j]
            X[i][j] = -acc * rdiag[i]
    B = rdiag[0].shape[0]
    out = np.empty((d, d, B))
    for a in range(d):
        for b in range(a + 1):
            acc = X[a][a] * X[a][b]
            for k in range(a + 1, d):
                acc = acc + X[k][a] * X[k][b]
            out[a, b] = acc
            if a != b:
                out[b, a] = acc
    return out


def _pairs_general(S, delta, derivatives):
    """Per-pair quantities for covariances S (d, d, B), differences delta (d, B):
    (logN (B,), s (d, B) or None, Sinv (d, d, B) or None)."""
    d = delta.shape[0]
    L, rdiag, logdet = _cholesky_soa(S)
    z = _forward_soa(L, rdiag, delta)
    quad = z[0] * z[0]
    for k in range(1, d):
        quad += z[k] * z[k]
    logN = -0.5 * quad - 0.5 * logdet - 0.5 * d * _LOG2PI
    s = _backward_soa(L, rdiag, z) if derivatives >= 1 else None
    Sinv = _inverse_soa(L, rdiag) if derivatives >= 2 else None
    return logN, s, Sinv


def _pairs_shared(S, delta, derivatives):
    """Same as :func:`_pairs_general` for one covariance S (d, d) shared by all pairs."""
    d = delta.shape[0]
    C = np.linalg.cholesky(S)
    logdet = 2.0 * float(np.log(np.diagonal(C)).sum())
    Sinv = np.linalg.inv(S)
    Sinv = 0.5 * (Sinv + Sinv.T)
    s = Sinv @ delta
    quad = np.einsum("ab,ab->b", delta, s)
    logN = -0.5 * quad - 0.5 * logdet - 0.5 * d * _LOG2PI
    return logN, (s if derivatives >= 1 else None), (Sinv if derivatives >= 2 else None)


def _all_equal(P):
    return P.shape[0] <= 1 or bool(np.all(P == P[:1]))


# ----------------------------------------------------------------------------------------------
# The cost
# ----------------------------------------------------------------------------------------------


def rfs_cost_vectorized(fw, fm, fP, gw, gm, gP, alpha, derivatives=2):
    """D = <f,f> + <g,g> - 2 <f,g> - alpha sum_ij fw_i gw_j ln N(fm_i; gm_j, fP_i + gP_j).

    Returns value (derivatives=0), (value, grad) (1) or (value, grad, hess) (2); grad has length
    J*d and hess shape (J*d, J*d), agent-major."""
    if derivatives not in (0, 1, 2):
        raise ValueError("derivatives must be 0, 1 or 2")
    fw = np.asarray(fw, dtype=float)
    fm = np.asarray(fm, dtype=float)
    fP = np.asarray(fP, dtype=float)
    gw = np.asarray(gw, dtype=float)
    gm = np.asarray(gm, dtype=float)
    gP = np.asarray(gP, dtype=float)
    J, d = fm.shape
    K = gm.shape[0]
    f_eq = _all_equal(fP)
    g_eq = _all_equal(gP)
    fmT = np.ascontiguousarray(fm.T)  # (d, J)
    fPT = np.ascontiguousarray(fP.transpose(1, 2, 0))  # (d, d, J)

    value = _gg_value(gw, gm, gP, g_eq)
    grad = np.zeros((J, d)) if derivatives >= 1 else None
    HD = np.zeros((d, d, J)) if derivatives >= 2 else None  # diagonal blocks, (a, b, i)
    H4 = None

    # ---- f-f term: constant diagonal i == j plus the pairs i < j, each counted twice ----------
    if J > 0:
        if f_eq:
            ldet = 2.0 * float(np.log(np.diagonal(np.linalg.cholesky(2.0 * fP[0]))).sum())
            value += float(fw @ fw) * math.exp(-0.5 * ldet - 0.5 * d * _LOG2PI)
        else:
            _, _, ld = _cholesky_soa(2.0 * fPT)
            value += float(np.sum(fw * fw * np.exp(-0.5 * ld - 0.5 * d * _LOG2PI)))
    if J > 1:
        iu, ju = np.triu_indices(J, 1)
        delta = fmT[:, iu] - fmT[:, ju]  # (d, P)
        if f_eq:
            logN, s, Sinv = _pairs_shared(2.0 * fP[0], delta, derivatives)
        else:
            S = fPT[:, :, iu] + fPT[:, :, ju]  # (d, d, P), contiguous
            logN, s, Sinv = _pairs_general(S, delta, derivatives)
        WN = fw[iu] * fw[ju] * np.exp(logN)
        value += 2.0 * float(WN.sum())
        if derivatives >= 1:
            # term (i, j): d/dm_i = -WN s, d/dm_j = +WN s; term (j, i) gives the same again
            t = 2.0 * WN * s  # (d, P)
            for a in range(d):
                grad[:, a] += np.bincount(ju, t[a], J) - np.bincount(iu, t[a], J)
        if derivatives >= 2:
            # second = WN (s s^T - S^{-1}); blocks ii, jj get +2 second, blocks ij, ji get -2 second
            if Sinv.ndim == 2:
                M = s[:, None, :] * s[None, :, :] - Sinv[:, :, None]
            else:
                M = s[:, None, :] * s[None, :, :] - Sinv
            M *= 2.0 * WN
            Mp = M.transpose(2, 0, 1)  # (P, d, d)
            H4 = np.zeros((J, J, d, d))
            H4[iu, ju] = -Mp
            H4[ju, iu] = -Mp
            Md = M.reshape(d * d, -1)
            for r in range(d * d):
                HD.reshape(d * d, J)[r] += np.bincount(iu, Md[r], J) + np.bincount(ju, Md[r], J)

    # ---- cross terms: -2 <f,g> - alpha sum W ln N ------------------------------------------------
    if J > 0 and K > 0:
        # pair p = i*K + k, structure-of-arrays layout
        delta = (fmT[:, :, None] - gm.T[:, None, :]).reshape(d, J * K)
        if f_eq and g_eq:
            logN, s, Sinv = _pairs_shared(fP[0] + gP[0], delta, derivatives)
        else:
            gPT = np.ascontiguousarray(gP.transpose(1, 2, 0))
            S = (fPT[:, :, :, None] + gPT[:, :, None, :]).reshape(d, d, J * K)
            logN, s, Sinv = _pairs_general(S, delta, derivatives)
        W = (fw[:, None] * gw[None, :]).reshape(-1)
        N = np.exp(logN)
        value += -2.0 * float(W @ N) - alpha * float(W @ logN)
        if derivatives >= 1:
            # d/dm_i [-2 W N - alpha W lnN] = W (2 N + alpha) s
            c1 = W * (2.0 * N + alpha)
            grad += (c1 * s).reshape(d, J, K).sum(axis=2).T
        if derivatives >= 2:
            # d2/dm_i2 = -2 W N s s^T + W (2 N + alpha) S^{-1}
            sk = s.reshape(d, J, K)
            a2 = (-2.0 * W * N).reshape(J, K)
            HD += np.einsum("jk,ajk,bjk->abj", a2, sk, sk, optimize=True)
            if Sinv.ndim == 2:
                HD += Sinv[:, :, None] * c1.reshape(J, K).sum(axis=1)
            else:
                HD += np.einsum("abjk,jk->abj", Sinv.reshape(d, d, J, K), c1.reshape(J, K))

    if derivatives == 0:
        return value
    g = grad.reshape(J * d)
    if derivatives == 1:
        return value, g
    if H4 is None:
        H4 = np.zeros((J, J, d, d))
    idx = np.arange(J)
    H4[idx, idx] += HD.transpose(2, 0, 1)
    H = H4.transpose(0, 2, 1, 3).reshape(J * d, J * d)
    return value, g, H


def _gg_value(gw, gm, gP, g_eq):
    """<g, g> (a constant of the optimisation), vectorized the same way."""
    K, d = gm.shape
    if K == 0:
        return 0.0
    if g_eq:
        logN, _, _ = _pairs_shared(2.0 * gP[0], np.zeros((d, 1)), 0)
        total = float(gw @ gw) * math.exp(logN[0])
    else:
        gPT = np.ascontiguousarray(gP.transpose(1, 2, 0))
        _, _, ld = _cholesky_soa(2.0 * gPT)
        total = float(np.sum(gw * gw * np.exp(-0.5 * ld - 0.5 * d * _LOG2PI)))
    if K > 1:
        iu, ju = np.triu_indices(K, 1)
        gmT = np.ascontiguousarray(gm.T)
        delta = gmT[:, iu] - gmT[:, ju]
        if g_eq:
            logN, _, _ = _pairs_shared(2.0 * gP[0], delta, 0)
        else:
            logN, _, _ = _pairs_general(gPT[:, :, iu] + gPT[:, :, ju], delta, 0)
        total += 2.0 * float((gw[iu] * gw[ju]) @ np.exp(logN))
    return total


def l2_vectorized(fw, fm, fP, gw, gm, gP, derivatives=2):
    """Squared L2 distance: :func:`rfs_cost_vectorized` with alpha = 0."""
    return rfs_cost_vectorized(fw, fm, fP, gw, gm, gP, 0.0, derivatives)
