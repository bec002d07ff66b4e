"""NumPy reference for the RFS cost, the Cauchy-Schwarz divergence, mixture evaluation and the
Clohessy-Wiltshire model: the test oracle.

Written for clarity, not speed: plain loops over component pairs, every derivative written out
term by term from the derivatives of one Gaussian density.  Nothing here may be reused by the
code under test.

Conventions
-----------
A mixture is ``(w, m, P)`` with ``w`` shape (J,), ``m`` shape (J, d), ``P`` shape (J, d, d).
Derivatives are taken with respect to the stacked means of ``f``, agent-major: entry
``i * d + k`` is component ``i``, coordinate ``k``.  The covariances do not depend on the means.

Building blocks, with ``delta = a - b`` and ``s = S^{-1} delta``::

    N(a; b, S)           = exp(-delta^T S^{-1} delta / 2) / sqrt((2 pi)^d det S)
    dN/da   = -N s                 d2N/da2    =  N (s s^T - S^{-1})
    dN/db   =  N s                 d2N/db2    =  N (s s^T - S^{-1})
    d2N/da db = -N (s s^T - S^{-1})
    d lnN/da = -s                  d2 lnN/da2 = -S^{-1}
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "gauss",
    "log_gauss",
    "inner_ff_ref",
    "inner_fg_ref",
    "log_cross_ref",
    "rfs_cost_terms_ref",
    "rfs_cost_ref",
    "l2_ref",
    "cs_divergence_ref",
    "cs_divergence_scale",
    "log_inner_ff_ref",
    "log_inner_fg_ref",
    "rfs_cost_scale",
    "mixture_eval_ref",
    "cw_continuous_ref",
    "cw_discrete_expm_ref",
]


# ----------------------------------------------------------------------------------------------
# One Gaussian
# ----------------------------------------------------------------------------------------------


def log_gauss(a, b, S):
    """ln N(a; b, S) for vectors a, b of length d and an SPD matrix S (d, d)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    S = np.asarray(S, dtype=float)
    d = a.shape[0]
    delta = a - b
    s = np.linalg.solve(S, delta)
    sign, logdet = np.linalg.slogdet(S)
    if sign <= 0:
        raise ValueError("S is not positive definite")
    return -0.5 * float(delta @ s) - 0.5 * logdet - 0.5 * d * math.log(2.0 * math.pi)


def gauss(a, b, S):
    """N(a; b, S): the Gaussian density with mean b and covariance S evaluated at a."""
    return math.exp(log_gauss(a, b, S))


def _s_and_inverse(a, b, S):
    """(s, S^{-1}) for one pair: s = S^{-1}(a - b) and the inverse."""
    Sinv = np.linalg.inv(S)
    s = Sinv @ (np.asarray(a, float) - np.asarray(b, float))
    return s, Sinv


def _pair(a, b, S):
    """(N, s, S^{-1}) for one pair: the density, s = S^{-1}(a - b) and the inverse."""
    s, Sinv = _s_and_inverse(a, b, S)
    return gauss(a, b, S), s, Sinv


def _gauss_and_derivatives(a, b, S):
    """(N, dN/da, d2N/da2) = (N, -N s, N (s s^T - S^{-1}))."""
    N, s, Sinv = _pair(a, b, S)
    return N, -N * s, N * (np.outer(s, s) - Sinv)


def _log_gauss_and_derivatives(a, b, S):
    """(ln N, d lnN/da, d2 lnN/da2) = (ln N, -s, -S^{-1})."""
    s, Sinv = _s_and_inverse(a, b, S)
    return log_gauss(a, b, S), -s, -Sinv


def _zero_derivatives(n):
    """A gradient (n,) and a Hessian (n, n) to accumulate into, both zero."""
    return np.zeros(n), np.zeros((n, n))


def _as_mixture(w, m, P):
    w = np.asarray(w, dtype=float)
    m = np.asarray(m, dtype=float)
    P = np.asarray(P, dtype=float)
    if w.ndim != 1 or m.ndim != 2 or P.ndim != 3:
        raise ValueError("mixture arrays must have shapes (J,), (J, d), (J, d, d)")
    J = w.shape[0]
    if m.shape[0] != J or P.shape[0] != J or P.shape[1:] != (m.shape[1], m.shape[1]):
        raise ValueError("inconsistent mixture shapes")
    return w, m, P


# ----------------------------------------------------------------------------------------------
# The three inner products and their derivatives w.r.t. the means of f
# ----------------------------------------------------------------------------------------------


def _add_ff_pair(grad, hess, i, j, d, weight, s, Sinv):
    """Add the derivatives of the term weight * N(fm_i; fm_j, S) / N, i != j, of an <f, f> sum:
    it depends on fm_i (through a) and on fm_j (through b), so
        d/dfm_i  = -weight s           d/dfm_j  = +weight s
        d2/dfm_i2 = d2/dfm_j2 = weight (s s^T - S^{-1})
        d2/dfm_i dfm_j = d2/dfm_j dfm_i = -weight (s s^T - S^{-1})
    with s = S^{-1}(fm_i - fm_j)."""
    bi = slice(i * d, (i + 1) * d)
    bj = slice(j * d, (j + 1) * d)
    # first derivatives
    grad[bi] += -weight * s
    grad[bj] += weight * s
    # second derivatives
    second = weight * (np.outer(s, s) - Sinv)
    hess[bi, bi] += second
    hess[bj, bj] += second
    hess[bi, bj] += -second
    hess[bj, bi] += -second


def inner_ff_ref(fw, fm, fP):
    """<f, f> = sum_ij fw_i fw_j N(fm_i; fm_j, fP_i + fP_j), with gradient and Hessian.

    Term (i, j) with i == j is N(fm_i; fm_i, 2 fP_i): it does not depend on the means.
    Term (i, j) with i != j depends on fm_i (through a) and on fm_j (through b), with weight
    c N, c = fw_i fw_j (see :func:`_add_ff_pair`).  The ordered pair (j, i) is a separate term of
    the double sum and is added by its own loop iteration.
    """
    fw, fm, fP = _as_mixture(fw, fm, fP)
    J, d = fm.shape
    value = 0.0
    grad, hess = _zero_derivatives(J * d)
    for i in range(J):
        for j in range(J):
            c = fw[i] * fw[j]
            S = fP[i] + fP[j]
            if i == j:
                value += c * gauss(fm[i], fm[i], S)
                continue
            N, s, Sinv = _pair(fm[i], fm[j], S)
            value += c * N
            _add_ff_pair(grad, hess, i, j, d, c * N, s, Sinv)
    return value, grad, hess


def _cross_sum(fw, fm, fP, gw, gm, gP, term):
    """sum_ij fw_i gw_j t(fm_i; gm_j, fP_i + gP_j), with derivatives w.r.t. fm, for a function t
    of one pair: ``term(a, b, S)`` returns (t, dt/da, d2t/da2).

    Only a = fm_i moves:  d/dfm_i = c dt/da,  d2/dfm_i2 = c d2t/da2,  c = fw_i gw_j.
    """
    fw, fm, fP = _as_mixture(fw, fm, fP)
    gw, gm, gP = _as_mixture(gw, gm, gP)
    J, d = fm.shape
    K = gm.shape[0]
    value = 0.0
    grad, hess = _zero_derivatives(J * d)
    for i in range(J):
        bi = slice(i * d, (i + 1) * d)
        for j in range(K):
            c = fw[i] * gw[j]
            t, dt, d2t = term(fm[i], gm[j], fP[i] + gP[j])
            value += c * t
            grad[bi] += c * dt
            hess[bi, bi] += c * d2t
    return value, grad, hess


def inner_fg_ref(fw, fm, fP, gw, gm, gP):
    """<f, g> = sum_ij fw_i gw_j N(fm_i; gm_j, fP_i + gP_j), with derivatives w.r.t. fm.

    Only a = fm_i moves:  d/dfm_i = -c N s,  d2/dfm_i2 = c N (s s^T - S^{-1}),  c = fw_i gw_j.
    """
    return _cross_sum(fw, fm, fP, gw, gm, gP, _gauss_and_derivatives)


def inner_gg_ref(gw, gm, gP):
    """<g, g>: a constant (it does not depend on the means of f)."""
    return inner_ff_ref(gw, gm, gP)[0]


def log_cross_ref(fw, fm, fP, gw, gm, gP):
    """sum_ij fw_i gw_j ln N(fm_i; gm_j, fP_i + gP_j), with derivatives w.r.t. fm.

    d/dfm_i = -c s,  d2/dfm_i2 = -c S^{-1},  c = fw_i gw_j.
    """
    return _cross_sum(fw, fm, fP, gw, gm, gP, _log_gauss_and_derivatives)


# ----------------------------------------------------------------------------------------------
# The costs
# ----------------------------------------------------------------------------------------------


def rfs_cost_terms_ref(fw, fm, fP, gw, gm, gP):
    """The four terms of the RFS cost, each as (value, grad, hess):
    ``ff`` = <f,f>, ``gg`` = <g,g> (zero derivatives), ``fg`` = <f,g>, ``log`` = the log cross sum.
    D = ff + gg - 2 fg - alpha log."""
    ff = inner_ff_ref(fw, fm, fP)
    gval = inner_gg_ref(gw, gm, gP)
    n = ff[1].shape[0]
    gg = (gval, np.zeros(n), np.zeros((n, n)))
    fg = inner_fg_ref(fw, fm, fP, gw, gm, gP)
    lg = log_cross_ref(fw, fm, fP, gw, gm, gP)
    return {"ff": ff, "gg": gg, "fg": fg, "log": lg}


def rfs_cost_scale(fw, fm, fP, gw, gm, gP, alpha):
    """Magnitudes (value, ||grad||, ||hess||) of the sum of absolute term contributions.

    Used as the scale of absolute tolerance floors: the cost is a difference of terms and can
    cancel to far below the size of the terms it is computed from."""
    t = rfs_cost_terms_ref(fw, fm, fP, gw, gm, gP)
    coef = {"ff": 1.0, "gg": 1.0, "fg": 2.0, "log": abs(alpha)}
    v = sum(coef[k] * abs(t[k][0]) for k in t)
    g = sum(coef[k] * np.linalg.norm(t[k][1]) for k in t)
    h = sum(coef[k] * np.linalg.norm(t[k][2]) for k in t)
    # A term's Hessian N (s sᵀ − S⁻¹) can cancel exactly (|s|² = 1/σ² in 1-D) while its parts,
    # which the implementation computes and subtracts, do not: the floor must use the parts.
    h = max(h, _hessian_parts_magnitude(fw, fm, fP, gw, gm, gP, alpha))
    # The gradient is evaluated at means known to their rounding, eps·max|m|: it cannot be more
    # accurate than the Hessian's parts times that (a component at 1e-30 m from another's peak has
    # a gradient of 1e-28 that no mean difference of order 1 m carries).
    m_max = max(
        float(np.max(np.abs(np.asarray(fm, float)), initial=0.0)),
        float(np.max(np.abs(np.asarray(gm, float)), initial=0.0)),
    )
    g = max(g, h * np.finfo(float).eps * m_max)
    return v, g, h


def _hessian_parts_magnitude(fw, fm, fP, gw, gm, gP, alpha):
    """Σ over pairs of |weight · N| (‖s sᵀ‖ + ‖S⁻¹‖): the size of what the Hessian is computed from."""
    fw, fm, fP = _as_mixture(fw, fm, fP)
    gw, gm, gP = _as_mixture(gw, gm, gP)
    tot = 0.0
    for i in range(fm.shape[0]):
        for j in range(fm.shape[0]):
            if i != j:
                S = fP[i] + fP[j]
                Si = np.linalg.inv(S)
                sv = Si @ (fm[i] - fm[j])
                tot += (
                    2.0
                    * abs(fw[i] * fw[j])
                    * gauss(fm[i], fm[j], S)
                    * (sv @ sv + np.linalg.norm(Si))
                )
        for j in range(gm.shape[0]):
            S = fP[i] + gP[j]
            Si = np.linalg.inv(S)
            sv = Si @ (fm[i] - gm[j])
            nv = abs(fw[i] * gw[j])
            tot += 2.0 * nv * gauss(fm[i], gm[j], S) * (sv @ sv + np.linalg.norm(Si)) + abs(
                alpha
            ) * nv * np.linalg.norm(Si)
    return tot


def rfs_cost_ref(fw, fm, fP, gw, gm, gP, alpha):
    """D(f, g) = <f,f> + <g,g> - 2 <f,g> - alpha sum_ij fw_i gw_j ln N(fm_i; gm_j, fP_i+gP_j).

    Returns (value, grad (J*d,), hess (J*d, J*d)) w.r.t. the stacked means of f."""
    t = rfs_cost_terms_ref(fw, fm, fP, gw, gm, gP)
    out = []
    for k in range(3):
        out.append(t["ff"][k] + t["gg"][k] - 2.0 * t["fg"][k] - alpha * t["log"][k])
    return out[0], out[1], out[2]


def l2_ref(fw, fm, fP, gw, gm, gP):
    """Squared L2 distance ||f - g||^2 = rfs_cost_ref with alpha = 0."""
    return rfs_cost_ref(fw, fm, fP, gw, gm, gP, 0.0)


def _logsumexp(xs):
    xs = [x for x in xs if x != -math.inf]
    if not xs:
        return -math.inf
    top = max(xs)
    return top + math.log(sum(math.exp(x - top) for x in xs))


def _log_terms(fw, fm, fP, gw, gm, gP):
    """The terms c N = fw_i gw_j N(fm_i; gm_j, fP_i + gP_j) of <f, g> with c != 0, as
    (ln c + ln N, i, j, S), and the log-sum-exp of their logarithms: ln <f, g>."""
    terms = []
    for i in range(fm.shape[0]):
        for j in range(gm.shape[0]):
            if fw[i] == 0 or gw[j] == 0:
                continue
            S = fP[i] + gP[j]
            terms.append((math.log(fw[i] * gw[j]) + log_gauss(fm[i], gm[j], S), i, j, S))
    return terms, _logsumexp([t[0] for t in terms])


def log_inner_ff_ref(fw, fm, fP):
    """(ln b, b'/b, b''/b) for b = <f, f>, computed in the log domain.

    Same terms as :func:`inner_ff_ref`; each term's weight c N is carried as ln c + ln N and
    normalized by b = sum c N through a log-sum-exp, so that b may underflow (components far
    apart relative to their spread) without the ratios b'/b, b''/b losing meaning."""
    fw, fm, fP = _as_mixture(fw, fm, fP)
    J, d = fm.shape
    terms, logb = _log_terms(fw, fm, fP, fw, fm, fP)
    grad, hess = _zero_derivatives(J * d)
    for lw, i, j, S in terms:
        if i == j:
            continue
        r = math.exp(lw - logb)  # c N / b
        s, Sinv = _s_and_inverse(fm[i], fm[j], S)
        _add_ff_pair(grad, hess, i, j, d, r, s, Sinv)
    return logb, grad, hess


def log_inner_fg_ref(fw, fm, fP, gw, gm, gP):
    """(ln a, a'/a, a''/a) for a = <f, g>, in the log domain (see :func:`log_inner_ff_ref`)."""
    fw, fm, fP = _as_mixture(fw, fm, fP)
    gw, gm, gP = _as_mixture(gw, gm, gP)
    J, d = fm.shape
    terms, loga = _log_terms(fw, fm, fP, gw, gm, gP)
    grad, hess = _zero_derivatives(J * d)
    for lw, i, j, S in terms:
        r = math.exp(lw - loga)  # c N / a
        bi = slice(i * d, (i + 1) * d)
        s, Sinv = _s_and_inverse(fm[i], gm[j], S)
        grad[bi] += -r * s
        hess[bi, bi] += r * (np.outer(s, s) - Sinv)
    return loga, grad, hess


def cs_divergence_ref(fw, fm, fP, gw, gm, gP):
    """Cauchy-Schwarz divergence CS = -ln <f,g> + ln <f,f> / 2 + ln <g,g> / 2.

    With a = <f,g>, b = <f,f> (both functions of the means of f) and <g,g> constant:
        grad = -a'/a + b'/(2 b)
        hess = -(a''/a - (a'/a)(a'/a)^T) + (b''/b - (b'/b)(b'/b)^T) / 2
    The logarithms and the ratios a'/a, a''/a, ... are computed in the log domain, so the
    divergence stays finite when <f,g> underflows in floating point."""
    loga, A1, A2 = log_inner_fg_ref(fw, fm, fP, gw, gm, gP)
    logb, B1, B2 = log_inner_ff_ref(fw, fm, fP)
    logc = log_inner_ff_ref(gw, gm, gP)[0]
    value = -loga + 0.5 * logb + 0.5 * logc
    grad = -A1 + 0.5 * B1
    hess = -(A2 - np.outer(A1, A1)) + 0.5 * (B2 - np.outer(B1, B1))
    return value, grad, hess


def cs_divergence_scale(fw, fm, fP, gw, gm, gP):
    """Magnitudes (value, ||grad||, ||hess||) of the terms CS is assembled from (tolerance floors)."""
    loga, A1, A2 = log_inner_fg_ref(fw, fm, fP, gw, gm, gP)
    logb, B1, B2 = log_inner_ff_ref(fw, fm, fP)
    logc = log_inner_ff_ref(gw, gm, gP)[0]
    sv = abs(loga) + 0.5 * abs(logb) + 0.5 * abs(logc)
    sg = np.linalg.norm(A1) + 0.5 * np.linalg.norm(B1)
    sh = (
        np.linalg.norm(A2)
        + np.linalg.norm(A1) ** 2
        + 0.5 * (np.linalg.norm(B2) + np.linalg.norm(B1) ** 2)
    )
    return sv, sg, sh


# ----------------------------------------------------------------------------------------------
# Mixture evaluation
# ----------------------------------------------------------------------------------------------


def mixture_eval_ref(w, m, P, X):
    """Intensity sum_j w_j N(x; m_j, P_j) at every row x of X (M, d) -> (M,)."""
    w, m, P = _as_mixture(w, m, P)
    X = np.asarray(X, dtype=float)
    out = np.zeros(X.shape[0])
    for r in range(X.shape[0]):
        for j in range(w.shape[0]):
            out[r] += w[j] * gauss(X[r], m[j], P[j])
    return out


# ----------------------------------------------------------------------------------------------
# Clohessy-Wiltshire
# ----------------------------------------------------------------------------------------------


def cw_continuous_ref(n):
    """The paper's A_c (6x6), B_c (6x3) for the state [x, y, z, xd, yd, zd]:
    xdd = 3 n^2 x + 2 n yd + ax,  ydd = -2 n xd + ay,  zdd = -n^2 z + az."""
    A = np.zeros((6, 6))
    A[0, 3] = 1.0
    A[1, 4] = 1.0
    A[2, 5] = 1.0
    A[3, 0] = 3.0 * n**2
    A[3, 4] = 2.0 * n
    A[4, 3] = -2.0 * n
    A[5, 2] = -(n**2)
    B = np.zeros((6, 3))
    B[3, 0] = 1.0
    B[4, 1] = 1.0
    B[5, 2] = 1.0
    return A, B


def cw_discrete_expm_ref(n, dt):
    """Exact zero-order-hold discretization: expm([[A_c, B_c], [0, 0]] dt) = [[A, B], [0, I]]."""
    from scipy.linalg import expm

    Ac, Bc = cw_continuous_ref(n)
    M = np.zeros((9, 9))
    M[:6, :6] = Ac
    M[:6, 6:] = Bc
    E = expm(M * dt)
    return E[:6, :6].copy(), E[:6, 6:].copy()
