"""NumPy reference of the GM-CPHD filter (Vo, Vo & Cantoni 2007): the test oracle.

Vo, B.-T., Vo, B.-N. and Cantoni, A., "Analytic implementations of the cardinalized probability
hypothesis density filter", IEEE Trans. Signal Processing 55(7), 2007: the Gaussian
mixture CPHD recursion, with constant p_S, p_D and Poisson clutter of mean lambda.  Component
order as in the PHD reference (``reference/phd.py``), so that the Rust filter can be compared with
it entry by entry.  Written for clarity, not speed: plain loops, every formula as in the paper.
Nothing here may be reused by the code under test.

Conventions
-----------
A mixture is ``(w, m, P)`` as in ``reference/phd.py``.  A cardinality distribution ``pi`` is an
array of length N + 1 (N the largest modelled number of targets), ``pi[n] = P(n targets)``.
0^0 = 1 throughout (Python's ``0.0 ** 0 == 1.0``).

Predict: the intensity is the GM-PHD prediction (``predict_ref``: births, spawns, survivors); the
cardinality is thinned binomially by p_S and convolved with a Poisson of mean
mu_b = sum(birth weights) + sum_beta w_beta sum_j w_j, truncated at N and renormalized.

Update, with g_il = N(z_l; H m_i, S_i) (0 outside the gate), W = sum_i w_i, q = 1 - p_D,
xi_l = (lambda / kappa_l) sum_i p_D (w_i / W) g_il, C_K(m) = e^-lambda lambda^m,
P^n_j = n! / (n - j)!, e_j the elementary symmetric functions:

    Y0(n)   = sum_{j=0}^{min(M, n)}       C_K(M - j)     P^n_j     q^(n-j)   e_j(xi)
    Y1(n)   = sum_{j=0}^{min(M, n-1)}     C_K(M - j)     P^n_{j+1} q^(n-j-1) e_j(xi)     / W
    Y1_l(n) = sum_{j=0}^{min(M-1, n-1)}   C_K(M - 1 - j) P^n_{j+1} q^(n-j-1) e_j(xi^-l)  / W

    pi_upd(n) = Y0(n) pi(n) / <Y0, pi>
    missed (each i):            w_i q <Y1, pi> / <Y0, pi>,                        m_i, P_i
    detected (each l, each i in the gate of l):
                                w_i p_D g_il (lambda / kappa_l) <Y1_l, pi> / <Y0, pi>,
                                the Kalman update of component i with z_l.

Output order: the J missed-detection terms, then for each measurement l, for each component i
inside the gate (ascending i) -- the PHD reference's order.  W = 0: every weight 0.

The scalar part (xi, the ESFs, the Y's, pi_upd, the weight factors) runs either in float64 (plain
formulas: fine for the small problems of the hypothesis tests) or, with ``precision=digits``, in
mpmath at that many significant digits (for hundreds of measurements, where lambda^M and e_j(xi)
overflow float64 by hundreds of orders of magnitude).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from reference.phd import (
    _kappa_values,
    _log_gauss,
    _mixture,
    _stack,
    _sym,
    empty,
    gate_threshold,
    predict_ref,
    prune_ref,
)

__all__ = [
    "poisson_pmf",
    "truncated_poisson",
    "birth_mass",
    "predict_cardinality_ref",
    "cphd_predict_ref",
    "esf",
    "esf_leave_one_out",
    "cphd_update_ref",
    "cphd_bruteforce_ref",
    "add_births_ref",
    "cphd_extract_ref",
    "cardinality_map_ref",
    "initial_cardinality_ref",
]


# ----------------------------------------------------------------------------------------------
# Poisson and cardinality helpers
# ----------------------------------------------------------------------------------------------


def poisson_pmf(k, mu):
    """Pois(k; mu) = e^-mu mu^k / k!, with 0^0 = 1 (Pois(0; 0) = 1)."""
    return math.exp(-mu) * mu**k / math.factorial(k)


def truncated_poisson(mu, N):
    """Pois(.; mu) on 0..N, renormalized to sum 1 (mass above N dropped)."""
    p = np.array([poisson_pmf(n, float(mu)) for n in range(N + 1)])
    return p / p.sum()


def initial_cardinality_ref(initial_weights, N):
    """The filter's default prior cardinality: Poisson of mean sum(initial weights) truncated at N
    and renormalized; delta_0 when there is no initial intensity (``initial_weights`` None)."""
    if initial_weights is None:
        p = np.zeros(N + 1)
        p[0] = 1.0
        return p
    return truncated_poisson(float(np.sum(initial_weights)), N)


def birth_mass(w, birth, spawn=()):
    """mu_b = sum of the birth weights + sum_beta w_beta * sum_j w_j.

    The spawned targets are treated, for the cardinality, as Poisson births whose mean is the total
    spawned weight: an approximation (in Vo, Vo & Cantoni's CPHD, spawning has no closed form; the
    exact spawned cardinality depends on which targets survive)."""
    mu = 0.0
    for b in np.asarray(birth[0], dtype=float).reshape(-1):
        mu += float(b)
    W = 0.0
    for wj in np.asarray(w, dtype=float).reshape(-1):
        W += float(wj)
    for term in spawn or ():
        mu += float(term[0]) * W
    return mu


def predict_cardinality_ref(pi, p_survival, mu_b):
    """pi_pred(n) = sum_{k=0}^{n} Pois(n - k; mu_b) sum_{l=k}^{N} C(l, k) p_S^k (1 - p_S)^(l-k) pi(l),
    n = 0..N, renormalized (mass above N dropped)."""
    pi = np.asarray(pi, dtype=float).reshape(-1)
    N = pi.shape[0] - 1
    ps = float(p_survival)
    # survivors: binomial thinning
    surv = np.zeros(N + 1)
    for k in range(N + 1):
        s = 0.0
        for j in range(k, N + 1):
            s += math.comb(j, k) * ps**k * (1.0 - ps) ** (j - k) * pi[j]
        surv[k] = s
    # births: Poisson convolution, truncated
    out = np.zeros(N + 1)
    for n in range(N + 1):
        s = 0.0
        for k in range(n + 1):
            s += poisson_pmf(n - k, mu_b) * surv[k]
        out[n] = s
    return out / out.sum()


def cphd_predict_ref(w, m, P, pi, F, Q, p_survival, birth, spawn=()):
    """The CPHD prediction: (the GM-PHD predicted mixture, the predicted cardinality)."""
    mix = predict_ref(w, m, P, F, Q, p_survival, birth, spawn)
    mu_b = birth_mass(w, birth, spawn)
    return mix, predict_cardinality_ref(pi, p_survival, mu_b)


def add_births_ref(w, m, P, pi, bw, bm, bP):
    """Append the birth mixture after the existing components and convolve pi with
    Pois(.; sum bw), truncated at N and renormalized."""
    w, m, P = _mixture(w, m, P)
    bw, bm, bP = _mixture(bw, bm, bP)
    pi = np.asarray(pi, dtype=float).reshape(-1)
    N = pi.shape[0] - 1
    mu = 0.0
    for b in bw:
        mu += float(b)
    out = np.zeros(N + 1)
    for n in range(N + 1):
        for k in range(n + 1):
            out[n] += poisson_pmf(n - k, mu) * pi[k]
    d = m.shape[1]
    mix = (
        np.concatenate([w, bw]),
        np.concatenate([m, bm]).reshape(-1, d),
        np.concatenate([P, bP]).reshape(-1, d, d),
    )
    return mix, out / out.sum()


def cardinality_map_ref(pi):
    """argmax_n pi(n), ties: the smallest n."""
    pi = np.asarray(pi, dtype=float).reshape(-1)
    best = 0
    for n in range(1, pi.shape[0]):
        if pi[n] > pi[best]:
            best = n
    return best


def cphd_extract_ref(w, m, pi):
    """The means of the n_hat = argmax pi heaviest components, weight descending (ties: lowest
    index); fewer when there are fewer components.  Shape (min(n_hat, J), d)."""
    w = np.asarray(w, dtype=float).reshape(-1)
    m = np.asarray(m, dtype=float)
    n_hat = cardinality_map_ref(pi)
    order = sorted(range(w.shape[0]), key=lambda i: -w[i])  # stable: lowest index first on ties
    rows = [m[i].copy() for i in order[:n_hat]]
    if not rows:
        return np.zeros((0, m.shape[1]))
    return np.array(rows)


# ----------------------------------------------------------------------------------------------
# Elementary symmetric functions
# ----------------------------------------------------------------------------------------------


def esf(xs, degree=None, one=1.0):
    """[e_0(xs), ..., e_D(xs)], D = degree (default len(xs)): the coefficients of
    prod_k (1 + x_k t), multiplied out one factor at a time (e_j = 0 for j > len(xs))."""
    D = len(xs) if degree is None else degree
    e = [one] + [one * 0] * D
    for x in xs:
        for j in range(D, 0, -1):
            e[j] = e[j] + x * e[j - 1]
    return e


def esf_leave_one_out(xs, degree, one=1.0):
    """For each l, [e_0(xs^-l), ..., e_D(xs^-l)] with xs^-l = xs without x_l: the coefficients of
    prod_{k != l} (1 + x_k t) = (prod_{k < l}) * (prod_{k > l}), a product of a prefix and a suffix
    polynomial, truncated at degree D.  Only sums of products of the x's: no subtraction (dividing
    prod_k (1 + x_k t) by (1 + x_l t) would cancel catastrophically)."""
    M = len(xs)
    zero = one * 0
    prefix = [[one] + [zero] * degree]
    for k in range(M):
        prefix.append(_times_linear(prefix[-1], xs[k]))
    suffix = [None] * (M + 1)
    suffix[M] = [one] + [zero] * degree
    for k in range(M - 1, -1, -1):
        suffix[k] = _times_linear(suffix[k + 1], xs[k])
    out = []
    for iz in range(M):
        a, b = prefix[iz], suffix[iz + 1]
        c = [zero] * (degree + 1)
        for i in range(degree + 1):
            for j in range(degree + 1 - i):
                c[i + j] = c[i + j] + a[i] * b[j]
        out.append(c)
    return out


def _times_linear(poly, x):
    """poly(t) * (1 + x t), truncated at poly's degree."""
    out = list(poly)
    for j in range(len(poly) - 1, 0, -1):
        out[j] = poly[j] + x * poly[j - 1]
    return out


# ----------------------------------------------------------------------------------------------
# Update
# ----------------------------------------------------------------------------------------------


class _Float:
    """float64 arithmetic for the scalar part."""

    one = 1.0

    @staticmethod
    def num(x):
        return float(x)

    exp = staticmethod(math.exp)

    @staticmethod
    def to_float(x):
        return float(x)


class _Mp:
    """mpmath arithmetic (the working precision is set by the caller with ``mp.workdps``)."""

    def __init__(self):
        import mpmath

        self.mp = mpmath.mp
        self.one = mpmath.mpf(1)
        self.num = mpmath.mpf
        self.exp = mpmath.exp

    def to_float(self, x):
        return float(x)


def _gauss_terms_float(Z, H, R, m, P, gamma):
    """g[i][l] = N(z_l; H m_i, S_i) (float64, 0 outside the gate) and the gate's pair list."""
    J, M = m.shape[0], Z.shape[0]
    g = [[0.0] * M for _ in range(J)]
    inside = [[False] * M for _ in range(J)]
    for i in range(J):
        Si = _sym(H @ P[i] @ H.T + R)
        eta = H @ m[i]
        for iz in range(M):
            r = Z[iz] - eta
            if gamma is not None and float(r @ np.linalg.solve(Si, r)) > gamma:
                continue
            inside[i][iz] = True
            g[i][iz] = math.exp(_log_gauss(Z[iz], eta, Si))
    return g, inside


def _gauss_terms_mp(Z, H, R, m, P, gamma, ar):
    """The same in mpmath: S_i, its inverse, determinant, the Mahalanobis forms and the densities
    from the float64 inputs (which are exact binary numbers), at the working precision."""
    mp = ar.mp
    J, M = m.shape[0], Z.shape[0]
    dz = H.shape[0]
    Hm = mp.matrix(H.tolist())
    Rm = mp.matrix(R.tolist())
    g = [[ar.num(0)] * M for _ in range(J)]
    inside = [[False] * M for _ in range(J)]
    log2pi = mp.log(2 * mp.pi)
    Zm = [[ar.num(v) for v in Z[iz]] for iz in range(M)]
    for i in range(J):
        Pi = mp.matrix(P[i].tolist())
        Si = Hm * Pi * Hm.T + Rm
        Sinv = Si**-1
        logdet = mp.log(mp.det(Si))
        eta = Hm * mp.matrix([[ar.num(v)] for v in m[i]])
        c = -(logdet + dz * log2pi) / 2
        for iz in range(M):
            r = [Zm[iz][a] - eta[a] for a in range(dz)]
            d2 = ar.num(0)
            for a in range(dz):
                for b in range(dz):
                    d2 += r[a] * Sinv[a, b] * r[b]
            if gamma is not None and d2 > gamma:
                continue
            inside[i][iz] = True
            g[i][iz] = ar.exp(c - d2 / 2)
    return g, inside


def cphd_scalars(g, w, p_detection, kappa, clutter_rate, pi, ar=_Float):
    """The scalar part of the CPHD update, in the arithmetic ``ar`` (float64 or mpmath).

    ``g[i][l]``: the (gated) Gaussian densities; ``w``: the predicted weights; ``kappa``: kappa(z_l);
    ``pi``: the predicted cardinality (length N + 1).
    Returns ``(pi_upd, missed_factor, det_factor)``, with missed weight i = w_i q missed_factor and
    detection weight (i, l) = w_i p_D g_il (lambda / kappa_l) det_factor[l], all in ``ar``:
    missed_factor = <Y1, pi> / <Y0, pi>, det_factor[l] = <Y1_l, pi> / <Y0, pi> (0 when W = 0)."""
    J = len(w)
    M = len(kappa)
    N = len(pi) - 1
    one = ar.one
    zero = one * 0
    pd = ar.num(p_detection)
    q = one - pd
    lam = ar.num(clutter_rate)
    wv = [ar.num(x) for x in w]
    piv = [ar.num(x) for x in pi]
    kap = [ar.num(x) for x in kappa]
    W = zero
    for x in wv:
        W += x
    # xi_l = (lambda / kappa_l) sum_i p_D (w_i / W) g_il
    xi = []
    for iz in range(M):
        s = zero
        if W > 0:
            for i in range(J):
                s += pd * (wv[i] / W) * g[i][iz]
        xi.append(lam / kap[iz] * s)

    def CK(k):  # C_K(k) = k! Pois(k; lambda) = e^-lambda lambda^k
        return ar.exp(-lam) * lam**k

    def perm(n, j):  # P^n_j = n! / (n - j)!, 0 for j > n
        return math.perm(n, j) if j <= n else 0

    D = min(M, N)
    e = esf(xi, D, one)
    Y0 = []
    for n in range(N + 1):
        s = zero
        for j in range(min(M, n) + 1):
            s += CK(M - j) * perm(n, j) * q ** (n - j) * e[j]
        Y0.append(s)
    norm = zero
    for n in range(N + 1):
        norm += Y0[n] * piv[n]
    if not norm > 0:
        raise ValueError("<Y0, pi> = 0: the measurements have zero likelihood under the prior")
    pi_upd = [Y0[n] * piv[n] / norm for n in range(N + 1)]
    if not W > 0:
        return pi_upd, zero, [zero] * M

    # <Y1, pi>
    Y1pi = zero
    for n in range(N + 1):
        s = zero
        for j in range(min(M, n - 1) + 1):
            s += CK(M - j) * perm(n, j + 1) * q ** (n - j - 1) * e[j]
        Y1pi += s / W * piv[n]
    # <Y1_l, pi> = sum_n pi(n) sum_j C_K(M-1-j) P^n_{j+1} q^(n-j-1) e_j(xi^-l) / W
    #            = sum_j c_j e_j(xi^-l),  c_j = C_K(M-1-j) sum_n P^n_{j+1} q^(n-j-1) pi(n) / W
    # (the two sums swapped: j <= min(M-1, n-1) <=> n >= j + 1, j <= M - 1)
    Dl = min(M - 1, N - 1)
    c = []
    for j in range(Dl + 1):
        s = zero
        for n in range(j + 1, N + 1):
            s += perm(n, j + 1) * q ** (n - j - 1) * piv[n]
        c.append(CK(M - 1 - j) * s / W)
    det = []
    if M:
        loo = esf_leave_one_out(xi, max(Dl, 0), one)
        for iz in range(M):
            s = zero
            for j in range(Dl + 1):
                s += c[j] * loo[iz][j]
            det.append(s / norm)
    return pi_upd, Y1pi / norm, det


def cphd_update_ref(
    w,
    m,
    P,
    pi,
    H,
    R,
    p_detection,
    clutter,
    clutter_rate,
    Z,
    gate_probability=None,
    prune_threshold=None,
    precision=None,
):
    """The GM-CPHD update (Vo, Vo & Cantoni 2007, with constant p_D): (mixture, pi_upd).

    ``clutter``: kappa as a constant, a callable ``Z (M, dz) -> (M,)`` or an (M,) array, > 0;
    ``clutter_rate``: lambda > 0, the Poisson mean of the clutter count (clutter spatial density
    kappa / lambda).  ``gate_probability``: as in the PHD reference (a pair (i, l) exists iff
    d^2 <= chi2.ppf(P_G, dz); outside, g_il = 0 and no detection component).  ``prune_threshold``:
    keep only components with w > T (the PHD's fused pruning).  ``precision``: None (float64) or a
    number of decimal digits for the scalar part in mpmath (the densities g_il computed in mpmath
    too: far measurements have g far below float64's range).

    Per component once: eta_i = H m_i, S_i = H P_i H^T + R, K_i = P_i H^T S_i^-1,
    P_i^+ = P_i - K_i S_i K_i^T, symmetrized (as the PHD reference)."""
    w, m, P = _mixture(w, m, P)
    pi = np.asarray(pi, dtype=float).reshape(-1)
    H = np.asarray(H, dtype=float)
    R = np.asarray(R, dtype=float)
    Z = np.asarray(Z, dtype=float).reshape(-1, H.shape[0])
    J, d = m.shape
    M, dz = Z.shape
    kappa = _kappa_values(clutter, Z)
    if not np.all(kappa > 0):
        raise ValueError("clutter: the CPHD needs kappa > 0")
    if not clutter_rate > 0:
        raise ValueError("clutter_rate: must be > 0")
    gamma = None if gate_probability is None else gate_threshold(gate_probability, dz)

    if precision is None:
        ar = _Float
        g, inside = _gauss_terms_float(Z, H, R, m, P, gamma)
        pi_upd, missed, det = cphd_scalars(g, w, p_detection, kappa, clutter_rate, pi, ar)
    else:
        ar = _Mp()
        with ar.mp.workdps(precision):
            g, inside = _gauss_terms_mp(Z, H, R, m, P, gamma, ar)
            pi_upd, missed, det = cphd_scalars(g, w, p_detection, kappa, clutter_rate, pi, ar)
            # the weights at full precision, rounded once
            q_mp = 1 - ar.num(p_detection)
            wts_missed = [ar.to_float(ar.num(w[i]) * q_mp * missed) for i in range(J)]
            wts_det = {
                (i, iz): ar.to_float(
                    ar.num(w[i])
                    * ar.num(p_detection)
                    * g[i][iz]
                    * (ar.num(clutter_rate) / ar.num(kappa[iz]))
                    * det[iz]
                )
                for iz in range(M)
                for i in range(J)
                if inside[i][iz]
            }
            pi_upd = [ar.to_float(x) for x in pi_upd]

    # per-component quantities, independent of z
    eta, S, K, Pplus = [], [], [], []
    for i in range(J):
        Si = _sym(H @ P[i] @ H.T + R)
        Ki = np.linalg.solve(Si, H @ P[i]).T
        eta.append(H @ m[i])
        S.append(Si)
        K.append(Ki)
        Pplus.append(_sym(P[i] - Ki @ Si @ Ki.T))

    pd = float(p_detection)
    q = 1.0 - pd
    lam = float(clutter_rate)
    ws, ms, Ps = [], [], []
    # 1. missed detections
    for i in range(J):
        if precision is None:
            ws.append(w[i] * q * missed)
        else:
            ws.append(wts_missed[i])
        ms.append(m[i].copy())
        Ps.append(P[i].copy())
    # 2. detections, measurement-major, gated pairs only
    for iz in range(M):
        for i in range(J):
            if not inside[i][iz]:
                continue
            if precision is None:
                ws.append(w[i] * pd * g[i][iz] * (lam / kappa[iz]) * det[iz])
            else:
                ws.append(wts_det[(i, iz)])
            ms.append(m[i] + K[i] @ (Z[iz] - eta[i]))
            Ps.append(Pplus[i].copy())
    mix = _stack(ws, ms, Ps, d)
    if prune_threshold is not None:
        mix, _ = prune_ref(*mix, prune_threshold)
    return mix, np.array([float(x) for x in pi_upd])


# ----------------------------------------------------------------------------------------------
# An independent oracle: the exact Bayes update of an i.i.d. cluster process, by enumeration
# ----------------------------------------------------------------------------------------------


def cphd_bruteforce_ref(w, m, P, pi, H, R, p_detection, clutter, clutter_rate, Z):
    """The exact Bayes posterior of an i.i.d. cluster process, by enumerating every association.

    Prior: n ~ pi, targets x_1..x_n i.i.d. with density s = v / W, v = sum_i w_i N(m_i, P_i).
    Each target is detected with probability p_D and then produces one measurement with likelihood
    N(z; H x, R); clutter is Poisson with mean lambda and spatial density kappa / lambda, so that
    the set likelihood given the targets is

        f(Z | x_1..x_n) = e^-lambda sum_theta prod_{l clutter} kappa_l
                          prod_{i detected} p_D N(z_theta(i); H x_i, R) prod_{i missed} (1 - p_D),

    theta ranging over the injective partial maps from the n (labelled) targets to the M
    measurements.  Integrating each x_i against s: G_l = int N(z_l; H x, R) s(x) dx =
    sum_i (w_i / W) N(z_l; H m_i, S_i).  Given (n, theta), a detected target's posterior is
    s(x) N(z_l; H x, R) / G_l = sum_i (w_i / W) g_il / G_l N(x; Kalman update), a missed one's is s.

    Returns (pi_post, weights): the posterior cardinality and the weights of the posterior
    intensity's components in the CPHD order (missed for each i; then for each l, each i):
    missed i: (w_i / W) E[# missed | Z]; detected (i, l): (w_i / W) g_il / G_l P(z_l from a target | Z).
    Small sizes only ((M + 1)^n associations for each n).  Densities by scipy, independently of
    the reference's own Gaussian."""
    from scipy.stats import multivariate_normal

    w, m, P = _mixture(w, m, P)
    pi = np.asarray(pi, dtype=float).reshape(-1)
    H = np.asarray(H, dtype=float)
    R = np.asarray(R, dtype=float)
    Z = np.asarray(Z, dtype=float).reshape(-1, H.shape[0])
    J = w.shape[0]
    M = Z.shape[0]
    N = pi.shape[0] - 1
    pd = float(p_detection)
    lam = float(clutter_rate)
    kappa = _kappa_values(clutter, Z)
    W = float(np.sum(w))
    gil = np.zeros((J, M))
    for i in range(J):
        S = H @ P[i] @ H.T + R
        for iz in range(M):
            gil[i, iz] = multivariate_normal(mean=H @ m[i], cov=S).pdf(Z[iz])
    G = [sum(w[i] / W * gil[i, iz] for i in range(J)) for iz in range(M)]

    post_n = np.zeros(N + 1)
    e_missed = 0.0  # sum of P(n, theta) * (# missed)
    p_det = np.zeros(M)  # sum of P(n, theta) over theta using z_l
    for n in range(N + 1):
        # theta: for each target, -1 (missed) or the index of its measurement
        for theta in itertools.product(range(-1, M), repeat=n):
            used = [t for t in theta if t >= 0]
            if len(used) != len(set(used)):
                continue  # not injective
            weight = pi[n] * math.exp(-lam)
            for iz in range(M):
                if iz not in used:
                    weight *= kappa[iz]
            for t in theta:
                weight *= pd * G[t] if t >= 0 else (1.0 - pd)
            post_n[n] += weight
            e_missed += weight * (n - len(used))
            for t in used:
                p_det[t] += weight
    total = post_n.sum()
    weights = []
    for i in range(J):
        weights.append(w[i] / W * e_missed / total)
    for iz in range(M):
        for i in range(J):
            weights.append(w[i] / W * gil[i, iz] / G[iz] * p_det[iz] / total if G[iz] > 0 else 0.0)
    return post_n / total, np.array(weights)


def cphd_filter_run_ref(
    model,
    scans,
    clutter_rate,
    N,
    initial=None,
    initial_cardinality=None,
    prune_threshold=1e-5,
    merge_threshold=4.0,
    max_components=100,
    gate_probability=None,
):
    """The GmCphdFilter loop: for each scan Z, predict, update (fused prune), merge, cap.

    ``model``: dict with keys F, Q, H, R, p_survival, p_detection, clutter, birth, spawn.
    Returns a list of (mixture after the scan, cardinality after the scan)."""
    from reference.phd import cap_ref, merge_ref

    d = np.asarray(model["F"]).shape[0]
    cur = empty(d) if initial is None else tuple(np.asarray(a, float) for a in initial)
    if initial_cardinality is None:
        pi = initial_cardinality_ref(None if initial is None else cur[0], N)
    else:
        pi = np.zeros(N + 1)
        pi[: len(initial_cardinality)] = initial_cardinality
        pi = pi / pi.sum()
    out = []
    for Z in scans:
        pred, pi = cphd_predict_ref(
            *cur,
            pi,
            model["F"],
            model["Q"],
            model["p_survival"],
            model["birth"],
            model.get("spawn") or (),
        )
        upd, pi = cphd_update_ref(
            *pred,
            pi,
            model["H"],
            model["R"],
            model["p_detection"],
            model["clutter"],
            clutter_rate,
            Z,
            gate_probability=gate_probability,
            prune_threshold=prune_threshold,
        )
        cur = cap_ref(*merge_ref(*upd, merge_threshold), max_components)
        out.append((cur, pi))
    return out
