"""NumPy reference for the truncated RFS cost ``rfs_cost(..., tol > 0)``: the drop rule, the error
bounds it guarantees, the cost over the kept pairs only and the exact log-cross (quadratic) term.

Written for clarity, not speed: plain loops over component pairs.  Nothing here may be reused by
the code under test.  Conventions as in :mod:`reference.rfs_cost`: a mixture is ``(w, m, P)``
with shapes (J,), (J, d), (J, d, d); derivatives are w.r.t. the stacked means of ``f``
(agent-major, entry ``i * d + k``).

The cost, with ``λ = l2_weight``::

    D = λ [<f,f> + <g,g> - 2 <f,g>] - α Σ_ij fw_i gw_j ln N(fm_i; gm_j, fP_i + gP_j)

Pairs.  ``λ <f,f>`` is the sum of the diagonal terms ``σ_a = λ fw_a² N(0; 0, 2 fP_a)`` (constants,
always kept) and of one term ``+c_p exp(-r_p²/2)`` per unordered pair (a, b), a < b; likewise
``λ <g,g>`` with ``σ^g_b``.  ``-2 λ <f,g>`` is one term ``-c_p exp(-r_p²/2)`` per pair (a, b) of an
f and a g component.  Here ``c_p = 2 λ w_a w_b N(0; 0, S_p)``, ``S_p`` the sum of the pair's two
covariances and ``r_p² = Δᵀ S_p⁻¹ Δ``, ``Δ`` the difference of its means.

Drop rule (``tol > 0``; ``tol = 0`` keeps every pair): with ``J = J_f + J_g`` and
``ψ(r) = max(1, r²) exp(-r²/2)`` a pair is dropped iff ``c_p ψ(r_p) <= tol θ_p``, where
``θ_p = min(σ_a, σ_b) / J`` (f-f), ``σ_a / J`` (f-g, a the f component) and
``min(σ^g_a, σ^g_b) / J_g`` (g-g).  The α term is never truncated.

Why the bounds of :func:`tol_bounds` hold.  A pair term ``T = ±c exp(-r²/2)`` has, w.r.t. either
of its f means, ``|dT| = c e ‖S⁻¹Δ‖ <= c e r / sqrt(λ_min(S))`` and second-derivative blocks of
norm ``c e ‖s sᵀ - S⁻¹‖ <= c e max(r², 1) / λ_min(S)`` (e = exp(-r²/2), s = S⁻¹Δ), and
``λ_min(S) >= λ_min(P_a)``.  So a dropped pair changes the value by at most ``c ψ <= tol θ``, the
gradient of component a by at most ``tol θ / sqrt(λ_min(P_a))`` and the block row a of the
Hessian by at most ``2 tol θ / λ_min(P_a)`` (an f-f pair touches blocks [a, a] and [a, b]).
Component a is in at most ``J_f - 1 + J_g < J`` pairs, each with ``θ <= σ_a / J``: hence (G) and
(H); summing ``θ`` over all pairs gives less than ``Σ σ_a + Σ σ^g_b``: (V).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = [
    "psi",
    "sigma_terms",
    "PairInfo",
    "pair_table",
    "is_dropped",
    "near_threshold",
    "KeptPairs",
    "kept_pairs",
    "tol_bounds",
    "truncated_cost_ref",
    "quadratic_term_ref",
    "term_magnitudes",
    "rounding_floors",
]

_LOG2PI = math.log(2.0 * math.pi)


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------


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


def _log_peak(S):
    """ln N(0; 0, S) = -(d ln 2π + ln det S) / 2."""
    sign, logdet = np.linalg.slogdet(S)
    if sign <= 0:
        raise ValueError("S is not positive definite")
    return -0.5 * (S.shape[0] * _LOG2PI + logdet)


def _peak(S):
    """N(0; 0, S): the peak of a Gaussian density with covariance S."""
    return math.exp(_log_peak(S))


def psi(r):
    """ψ(r) = max(1, r²) exp(-r²/2): bounds exp(-r²/2) times 1, r and r² at once."""
    r2 = float(r) * float(r)
    return max(1.0, r2) * math.exp(-0.5 * r2)


def sigma_terms(f_w, f_P, l2_weight):
    """σ_a = λ w_a² N(0; 0, 2 P_a) for every component a: its own (diagonal) term of λ <f, f>."""
    w = np.asarray(f_w, dtype=float)
    P = np.asarray(f_P, dtype=float)
    return np.array([l2_weight * w[a] ** 2 * _peak(2.0 * P[a]) for a in range(w.shape[0])])


def _lambda_min(P):
    return float(np.linalg.eigvalsh(P)[0])


# ----------------------------------------------------------------------------------------------
# the pairs and the drop rule
# ----------------------------------------------------------------------------------------------


class PairInfo(NamedTuple):
    """One pair of the L2 part: ``kind`` in {"ff", "fg", "gg"}, its components (a, b) (for "fg"
    a indexes f and b indexes g), the peak ``c``, the Mahalanobis distance ``r``, the weight
    ``theta`` of the drop threshold, and the pair term ``term`` = c exp(-r²/2) (the contribution
    to the value is +term for "ff" and "gg", -term for "fg")."""

    kind: str
    a: int
    b: int
    c: float
    r: float
    theta: float
    term: float


def _pair(kind, a, b, wa, ma, Pa, wb, mb, Pb, l2_weight, theta):
    S = Pa + Pb
    delta = ma - mb
    r = math.sqrt(max(float(delta @ np.linalg.solve(S, delta)), 0.0))
    c = 2.0 * l2_weight * wa * wb * _peak(S)
    return PairInfo(kind, a, b, c, r, theta, c * math.exp(-0.5 * r * r))


def pair_table(fw, fm, fP, gw, gm, gP, l2_weight):
    """Every pair of the L2 part of the cost (f-f with a < b, f-g, g-g with a < b), as
    :class:`PairInfo` records, with the thresholds' θ_p of the drop rule."""
    fw, fm, fP = _as_mixture(fw, fm, fP)
    gw, gm, gP = _as_mixture(gw, gm, gP)
    Jf, Jg = fw.shape[0], gw.shape[0]
    J = Jf + Jg
    sf = sigma_terms(fw, fP, l2_weight)
    sg = sigma_terms(gw, gP, l2_weight)
    out = []
    for a in range(Jf):
        for b in range(a + 1, Jf):
            theta = min(sf[a], sf[b]) / J
            out.append(
                _pair("ff", a, b, fw[a], fm[a], fP[a], fw[b], fm[b], fP[b], l2_weight, theta)
            )
    for a in range(Jf):
        for b in range(Jg):
            theta = sf[a] / J
            out.append(
                _pair("fg", a, b, fw[a], fm[a], fP[a], gw[b], gm[b], gP[b], l2_weight, theta)
            )
    for a in range(Jg):
        for b in range(a + 1, Jg):
            theta = min(sg[a], sg[b]) / Jg
            out.append(
                _pair("gg", a, b, gw[a], gm[a], gP[a], gw[b], gm[b], gP[b], l2_weight, theta)
            )
    return out


def is_dropped(p: PairInfo, tol):
    """The drop rule: tol > 0 and c_p ψ(r_p) <= tol θ_p (tol = 0 keeps every pair)."""
    return tol > 0 and p.c * psi(p.r) <= tol * p.theta


def near_threshold(pairs, tol, rel=1e-6):
    """True if some pair has c_p ψ(r_p) within ``rel`` (relative) of a positive tol θ_p: a pair whose
    fate may legitimately be decided either way by rounding."""
    for p in pairs:
        thr = tol * p.theta
        if thr > 0 and abs(p.c * psi(p.r) - thr) <= rel * thr:
            return True
    return False


class KeptPairs(NamedTuple):
    """The pairs the drop rule keeps: lists of (a, b), a < b for "ff" and "gg"."""

    ff: list
    fg: list
    gg: list


def kept_pairs(fw, fm, fP, gw, gm, gP, l2_weight, tol):
    """Apply the drop rule to every pair: the kept f-f pairs (a < b), f-g pairs (a of f, b of g)
    and g-g pairs (a < b)."""
    kept = KeptPairs([], [], [])
    for p in pair_table(fw, fm, fP, gw, gm, gP, l2_weight):
        if not is_dropped(p, tol):
            getattr(kept, p.kind).append((p.a, p.b))
    return kept


# ----------------------------------------------------------------------------------------------
# the bounds
# ----------------------------------------------------------------------------------------------


def tol_bounds(fw, fm, fP, gw, gm, gP, l2_weight, tol):
    """The guaranteed error bounds of the truncated cost against the exact one:

    * value: ``tol (Σ_a σ_a + Σ_b σ^g_b)`` (a scalar);
    * gradient, per f component a: ``tol σ_a / sqrt(λ_min(P_a))`` (array (J_f,)), a bound on the
      2-norm of the d entries of component a;
    * Hessian, per f component a: ``2 tol σ_a / λ_min(P_a)`` (array (J_f,)), a bound on
      ``Σ_b ‖H_tol[a, b] - H[a, b]‖₂`` over the d x d blocks of block row a.

    The means do not enter (the arguments are taken for a uniform signature)."""
    fw, fm, fP = _as_mixture(fw, fm, fP)
    gw, gm, gP = _as_mixture(gw, gm, gP)
    sf = sigma_terms(fw, fP, l2_weight)
    sg = sigma_terms(gw, gP, l2_weight)
    lmin = np.array([_lambda_min(fP[a]) for a in range(fw.shape[0])])
    bv = tol * (float(np.sum(sf)) + float(np.sum(sg)))
    bg = tol * sf / np.sqrt(lmin)
    bh = 2.0 * tol * sf / lmin
    return bv, bg, bh


# ----------------------------------------------------------------------------------------------
# the quadratic (log-cross) term, pairwise
# ----------------------------------------------------------------------------------------------


def quadratic_term_ref(fw, fm, fP, gw, gm, gP, alpha):
    """-α Σ_ij fw_i gw_j ln N(fm_i; gm_j, S_ij), S_ij = fP_i + gP_j, pair by pair, with its
    derivatives w.r.t. fm:

        ln N = -Δᵀ S⁻¹ Δ / 2 - (d ln 2π + ln det S) / 2,   Δ = fm_i - gm_j
        d/dfm_i   = α c S⁻¹ Δ,    d²/dfm_i² = α c S⁻¹,     c = fw_i gw_j

    (block diagonal: the term is one quadratic in each mean of f)."""
    fw, fm, fP = _as_mixture(fw, fm, fP)
    gw, gm, gP = _as_mixture(gw, gm, gP)
    J, d = fm.shape
    value = 0.0
    grad = np.zeros(J * d)
    hess = np.zeros((J * d, J * d))
    for i in range(J):
        bi = slice(i * d, (i + 1) * d)
        for j in range(gw.shape[0]):
            c = fw[i] * gw[j]
            S = fP[i] + gP[j]
            Sinv = np.linalg.inv(S)
            delta = fm[i] - gm[j]
            s = np.linalg.solve(S, delta)
            log_n = -0.5 * float(delta @ s) + _log_peak(S)
            value += -alpha * c * log_n
            grad[bi] += alpha * c * s
            hess[bi, bi] += alpha * c * Sinv
    return value, grad, hess


# ----------------------------------------------------------------------------------------------
# the truncated cost
# ----------------------------------------------------------------------------------------------


def truncated_cost_ref(fw, fm, fP, gw, gm, gP, alpha, l2_weight, tol):
    """The cost over the kept pairs only (:func:`kept_pairs`), plus every diagonal term σ_a, σ^g_b
    and the exact α term (:func:`quadratic_term_ref`): (value, grad (J_f d,), dense hess).

    Pair terms, with T = c exp(-r²/2), s = S⁻¹Δ and M = s sᵀ - S⁻¹:

    * f-f (a, b), Δ = fm_a - fm_b, value +T:  d/dfm_a = -T s, d/dfm_b = +T s,
      H[a, a] = H[b, b] = T M,  H[a, b] = H[b, a] = -T M;
    * f-g (a, b), Δ = fm_a - gm_b, value -T:  d/dfm_a = +T s,  H[a, a] = -T M;
    * g-g: value +T only (constant in the means of f).

    ``tol = 0`` keeps every pair: the exact cost of :func:`reference.rfs_cost.rfs_cost_ref`
    (with λ = l2_weight)."""
    fw, fm, fP = _as_mixture(fw, fm, fP)
    gw, gm, gP = _as_mixture(gw, gm, gP)
    J, d = fm.shape
    kept = kept_pairs(fw, fm, fP, gw, gm, gP, l2_weight, tol)
    value, grad, hess = quadratic_term_ref(fw, fm, fP, gw, gm, gP, alpha)
    value += float(np.sum(sigma_terms(fw, fP, l2_weight)))
    value += float(np.sum(sigma_terms(gw, gP, l2_weight)))

    def term(wa, ma, Pa, wb, mb, Pb):
        S = Pa + Pb
        delta = ma - mb
        s = np.linalg.solve(S, delta)
        T = 2.0 * l2_weight * wa * wb * _peak(S) * math.exp(-0.5 * float(delta @ s))
        return T, s, np.outer(s, s) - np.linalg.inv(S)

    for a, b in kept.ff:
        T, s, M = term(fw[a], fm[a], fP[a], fw[b], fm[b], fP[b])
        ba, bb = slice(a * d, (a + 1) * d), slice(b * d, (b + 1) * d)
        value += T
        grad[ba] += -T * s
        grad[bb] += T * s
        hess[ba, ba] += T * M
        hess[bb, bb] += T * M
        hess[ba, bb] += -T * M
        hess[bb, ba] += -T * M
    for a, b in kept.fg:
        T, s, M = term(fw[a], fm[a], fP[a], gw[b], gm[b], gP[b])
        ba = slice(a * d, (a + 1) * d)
        value += -T
        grad[ba] += T * s
        hess[ba, ba] += -T * M
    for a, b in kept.gg:
        T, _, _ = term(gw[a], gm[a], gP[a], gw[b], gm[b], gP[b])
        value += T
    return value, grad, hess


# ----------------------------------------------------------------------------------------------
# tolerance floors
# ----------------------------------------------------------------------------------------------


def term_magnitudes(fw, fm, fP, gw, gm, gP, alpha, l2_weight):
    """Magnitudes of what the cost is computed from (for absolute rounding floors), over every
    pair (kept or not):

    * ``sv``: Σ σ_a + Σ σ^g_b + Σ_pairs T_p + Σ_ij |α c| (r²/2 + |ln N(0; 0, S)|);
    * ``sg`` (J_f,): per f component, Σ over its pairs of T ‖s‖ plus Σ_j |α c| ‖s‖;
    * ``sh`` (J_f,): per f component, Σ over its pairs of k T (‖s‖² + ‖S⁻¹‖) (k = 2 for f-f, which
      touch two blocks of the row, 1 for f-g) plus Σ_j |α c| ‖S⁻¹‖;
    * ``sh_total``: Σ_a sh_a."""
    fw, fm, fP = _as_mixture(fw, fm, fP)
    gw, gm, gP = _as_mixture(gw, gm, gP)
    Jf, Jg = fw.shape[0], gw.shape[0]
    sv = float(np.sum(sigma_terms(fw, fP, l2_weight)) + np.sum(sigma_terms(gw, gP, l2_weight)))
    sg = np.zeros(Jf)
    sh = np.zeros(Jf)

    def parts(ma, Pa, mb, Pb):
        S = Pa + Pb
        Sinv = np.linalg.inv(S)
        s = Sinv @ (ma - mb)
        return float(np.linalg.norm(s)), float(np.linalg.norm(Sinv, 2)), S, float((ma - mb) @ s)

    for p in pair_table(fw, fm, fP, gw, gm, gP, l2_weight):
        T = abs(p.term)
        sv += T
        if p.kind == "gg":
            continue
        if p.kind == "ff":
            ns, ni, _, _ = parts(fm[p.a], fP[p.a], fm[p.b], fP[p.b])
            for a in (p.a, p.b):
                sg[a] += T * ns
                sh[a] += 2.0 * T * (ns * ns + ni)
        else:
            ns, ni, _, _ = parts(fm[p.a], fP[p.a], gm[p.b], gP[p.b])
            sg[p.a] += T * ns
            sh[p.a] += T * (ns * ns + ni)
    for i in range(Jf):
        for j in range(Jg):
            c = abs(alpha * fw[i] * gw[j])
            ns, ni, S, r2 = parts(fm[i], fP[i], gm[j], gP[j])
            sv += c * (0.5 * r2 + abs(_log_peak(S)))
            sg[i] += c * ns
            sh[i] += c * ni
    return sv, sg, sh


def rounding_floors(fw, fm, fP, gw, gm, gP, alpha, l2_weight, rel=1e-12):
    """Absolute floors for comparing two computations of the cost that may round differently:
    (value floor, per-component gradient floors (J_f,), per-component Hessian floors (J_f,)).

    ``rel`` times the magnitudes of :func:`term_magnitudes`, plus the effect of the rounding of
    the means themselves, ``δ = 2 eps max(1, max |m|)`` per coordinate, through the first
    derivatives (on the value) and the second derivatives (on the gradient): a mean difference
    formed at a different point (e.g. about a per-agent centre) is only known to δ."""
    sv, sg, sh = term_magnitudes(fw, fm, fP, gw, gm, gP, alpha, l2_weight)
    fm = np.asarray(fm, float)
    gm = np.asarray(gm, float)
    big = max([1.0] + [float(np.abs(x).max()) for x in (fm, gm) if x.size])
    d = fm.shape[1]
    delta = 2.0 * np.finfo(float).eps * big * math.sqrt(d)
    fv = rel * sv + 10.0 * delta * float(np.sum(sg))
    fg = rel * sg + 10.0 * delta * sh
    fh = rel * sh
    return fv, fg, fh
