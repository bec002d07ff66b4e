"""NumPy/SciPy reference of sparse LQR by ADMM, written for clarity (the test oracle).

This is ``docs/sparse_lqr.md`` transcribed step for step: the same defaults, the same stopping
rules and the same order of operations as the Rust core (``rust/rfswarm/src/sparse_lqr/``), so
that the two can be compared gain by gain along a γ path. Read the doc beside this file's
comments; every constant below is named after the doc.

Notation: ``A`` (n×n), ``B`` (n×m), ``Q`` (n×n PSD), ``R`` (m×m SPD), ``B2`` (n×p, default I_n),
``u = −F x``, ``F`` (m×n), closed loop ``Acl = A − B F``.

Lyapunov equations are solved with SciPy, whose conventions are
``solve_discrete_lyapunov(a, q)``: ``a x aᵀ − x + q = 0`` and
``solve_continuous_lyapunov(a, q)``: ``a x + x aᵀ = q``.

Points where the doc leaves a choice, and what this reference does (the Rust core does the same):

- The ADMM state carried from one γ to the next is the ADMM state ``(F, G, Λ, W)``, not the
  polished gain.
- ``iterations`` is the number of ADMM iterations at this γ; polishing steps are reported
  separately as ``polish_iterations``.
- ``converged`` means: ADMM stopped on its criterion within ``max_iter`` and the reported gain is
  stabilizing; ``polish_converged`` says whether polishing met its optimality criterion.
- With ``polish=False`` the reported gain is the stabilizing starting point of polishing (``G``, or
  the structured projection of ``F`` when ``G`` does not stabilize), unpolished.
- Polishing also stops (not converged) when the Anderson–Moore direction is not a descent
  direction (``⟨Π_S ∇J, D⟩ ≥ 0``).
- Conjugate gradients start from the current gain restricted to the pattern.
- ``nnz`` is the size of the pattern S (the free entries of the structured gain).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from .lyapunov import dlqr_ref, lqr_ref

# constants of docs/sparse_lqr.md
INNER_MAX_ITER = 10  # Anderson–Moore iterations of one F-step
INNER_RTOL = 1e-2  # inexact F-step: stops when ||∇φ|| <= INNER_RTOL * ||∇φ at the F-step's start||
INNER_TOL = 1e-10  # ... or when ||∇φ|| <= INNER_TOL * max(1, ||F||)
ARMIJO_SIGMA = 1e-4
ARMIJO_MAX_HALVINGS = 40
STEP_TOL = 1e-14  # F-step stops when ||s D|| <= STEP_TOL * max(1, ||F||)
CG_RTOL = 1e-12  # polishing: CG relative residual
POLISH_TOL = 1e-6  # polishing: ||Π_S ∇J(F)|| / max(1, ||Π_S ∇J(F_start)||) <= POLISH_TOL
POLISH_MAX_ITER = 50
DECREMENT_RTOL = 1e-14  # F-step and polishing stop when the step's predicted decrease -<∇, D> <= this * objective

TIMES = ("discrete", "continuous")
PENALTIES = ("weighted_l1", "l1", "cardinality")


# ----------------------------------------------------------------------------------------------
# closed loop, Gramians, J and ∇J
# ----------------------------------------------------------------------------------------------


def stability_margin(A, B, F, time):
    """Discrete ``1 − ρ(A − BF)``; continuous ``−max Re λ(A − BF)``. Positive = stabilizing."""
    eig = np.linalg.eigvals(A - B @ F)
    if time == "discrete":
        return float(1.0 - np.max(np.abs(eig)))
    return float(-np.max(eig.real))


def is_stabilizing(A, B, F, time):
    return stability_margin(A, B, F, time) > 0.0


def gramians(A, B, Q, R, F, B2, time):
    """``(P, L)`` at a stabilizing ``F`` (one closed loop ``Acl`` serves both equations).

    discrete:   Aclᵀ P Acl − P + Q + FᵀRF = 0,   Acl L Aclᵀ − L + B2 B2ᵀ = 0
    continuous: Aclᵀ P + P Acl + Q + FᵀRF = 0,   Acl L + L Aclᵀ + B2 B2ᵀ = 0
    """
    Acl = A - B @ F
    QF = Q + F.T @ R @ F
    BB = B2 @ B2.T
    if time == "discrete":
        P = sla.solve_discrete_lyapunov(Acl.T, QF)
        L = sla.solve_discrete_lyapunov(Acl, BB)
    else:
        P = sla.solve_continuous_lyapunov(Acl.T, -QF)
        L = sla.solve_continuous_lyapunov(Acl, -BB)
    return 0.5 * (P + P.T), 0.5 * (L + L.T)


def cost_from_P(P, B2):
    """``J = trace(B2ᵀ P B2)``."""
    return float(np.trace(B2.T @ P @ B2))


def cost(A, B, Q, R, F, B2, time):
    """``J(F)``, and ``+inf`` when ``F`` is not stabilizing."""
    if not is_stabilizing(A, B, F, time):
        return np.inf
    P, _ = gramians(A, B, Q, R, F, B2, time)
    return cost_from_P(P, B2)


def stationarity_terms(A, B, R, P, L, time):
    """``(M, C)`` with ``∇J(F) = 2 (M F L − C)``:
    discrete ``M = R + BᵀPB``, ``C = BᵀPAL``; continuous ``M = R``, ``C = BᵀPL``."""
    if time == "discrete":
        M = R + B.T @ P @ B
        C = B.T @ P @ A @ L
    else:
        M = R
        C = B.T @ P @ L
    return 0.5 * (M + M.T), C


def gradient(A, B, R, F, P, L, time):
    """discrete ``∇J = 2((R + BᵀPB)F − BᵀPA)L``; continuous ``∇J = 2(RF − BᵀP)L``."""
    if time == "discrete":
        return 2.0 * ((R + B.T @ P @ B) @ F - B.T @ P @ A) @ L
    return 2.0 * (R @ F - B.T @ P) @ L


def lqr_cost_ref(A, B, Q, R, F, B2=None, time="discrete"):
    """``(J(F), ∇J(F))``; raises ValueError when ``F`` is not stabilizing."""
    A, B, Q, R, F = (np.asarray(x, dtype=np.float64) for x in (A, B, Q, R, F))
    B2 = np.eye(A.shape[0]) if B2 is None else np.asarray(B2, dtype=np.float64)
    _check_time(time)
    if not is_stabilizing(A, B, F, time):
        raise ValueError("F: the closed loop A - B F is not stable (F is not stabilizing)")
    P, L = gramians(A, B, Q, R, F, B2, time)
    return cost_from_P(P, B2), gradient(A, B, R, F, P, L, time)


def centralized_gain(A, B, Q, R, time):
    """The LQR gain ``F_c`` (``dlqr`` / ``lqr``), ``u = −F_c x``."""
    K, _ = dlqr_ref(A, B, Q, R) if time == "discrete" else lqr_ref(A, B, Q, R)
    return K


# ----------------------------------------------------------------------------------------------
# F-step: Anderson–Moore with Armijo backtracking on φ(F) = J(F) + ρ/2 ||F − U||²
# ----------------------------------------------------------------------------------------------


def anderson_moore_direction(M, L, Crhs, rho):
    """Solve ``2 M X L + ρ X = Crhs`` by ``M = V diag(μ) Vᵀ``, ``L = W diag(λ) Wᵀ``:
    ``X = V [ (Vᵀ Crhs W)_ij / (2 μ_i λ_j + ρ) ] Wᵀ``."""
    mu, V = np.linalg.eigh(M)
    lam, W = np.linalg.eigh(L)
    return V @ ((V.T @ Crhs @ W) / (2.0 * np.outer(mu, lam) + rho)) @ W.T


def f_step(A, B, Q, R, B2, time, F, U, rho):
    """``argmin_F J(F) + ρ/2 ||F − U||²_F`` from the stabilizing ``F``. Returns ``(F, info)``."""

    def phi(Fx):
        J = cost(A, B, Q, R, Fx, B2, time)
        return J + 0.5 * rho * float(np.sum((Fx - U) ** 2))

    info = {"iterations": 0, "stop": "max_iter"}
    g0 = None
    for it in range(1, INNER_MAX_ITER + 1):
        P, L = gramians(A, B, Q, R, F, B2, time)
        grad = gradient(A, B, R, F, P, L, time) + rho * (F - U)
        gnorm = float(np.linalg.norm(grad))
        if g0 is None:
            g0 = gnorm
        # inexact F-step (ADMM permits it): a fixed relative reduction of ||∇φ||, or a floor
        if gnorm <= INNER_RTOL * g0 or gnorm <= INNER_TOL * max(1.0, np.linalg.norm(F)):
            info["stop"] = "gradient"
            break
        M, C = stationarity_terms(A, B, R, P, L, time)
        Fbar = anderson_moore_direction(M, L, 2.0 * C + rho * U, rho)
        D = Fbar - F
        phi0 = cost_from_P(P, B2) + 0.5 * rho * float(np.sum((F - U) ** 2))
        slope = float(np.sum(grad * D))
        if -slope <= DECREMENT_RTOL * phi0:
            info["stop"] = "decrement"
            break
        s = 1.0
        accepted = None
        for _ in range(ARMIJO_MAX_HALVINGS):
            F_try = F + s * D
            if is_stabilizing(A, B, F_try, time) and phi(F_try) <= phi0 + ARMIJO_SIGMA * s * slope:
                accepted = F_try
                break
            s *= 0.5
        info["iterations"] = it
        if accepted is None:
            info["stop"] = "line_search"
            break
        F = accepted
        if np.linalg.norm(s * D) <= STEP_TOL * max(1.0, np.linalg.norm(F)):
            info["stop"] = "step"
            break
    return F, info


# ----------------------------------------------------------------------------------------------
# G-step (proximal operators), weights
# ----------------------------------------------------------------------------------------------


def _blocks(shape, block):
    """Iterate over the slices of the ``r×c`` blocks of a matrix of ``shape``."""
    r, c = block
    for i in range(0, shape[0], r):
        for j in range(0, shape[1], c):
            yield (slice(i, i + r), slice(j, j + c))


def weights(F, penalty, block, reweight_eps):
    """``W = 1/(|F| + ε_w)`` (entry-wise, or per block ``1/(||F_b||_F + ε_w)``); ``W = 1`` for l1."""
    if penalty != "weighted_l1":
        return np.ones_like(F)
    if block is None:
        return 1.0 / (np.abs(F) + reweight_eps)
    W = np.empty_like(F)
    for b in _blocks(F.shape, block):
        W[b] = 1.0 / (np.linalg.norm(F[b]) + reweight_eps)
    return W


def g_step(V, gamma, rho, W, penalty, block):
    """The proximal step: soft thresholding (l1, weighted_l1) or truncation (cardinality)."""
    if block is None:
        if penalty == "cardinality":
            return np.where(np.abs(V) > np.sqrt(2.0 * gamma / rho), V, 0.0)
        return np.sign(V) * np.maximum(np.abs(V) - (gamma / rho) * W, 0.0)
    G = np.zeros_like(V)
    for b in _blocks(V.shape, block):
        nv = np.linalg.norm(V[b])
        if penalty == "cardinality":
            if nv > np.sqrt(2.0 * gamma / rho):
                G[b] = V[b]
        else:
            # W is constant on a block; take its value at the block's corner
            wb = W[b][0, 0]
            if nv > 0.0:
                G[b] = max(0.0, 1.0 - (gamma / rho) * wb / nv) * V[b]
    return G


# ----------------------------------------------------------------------------------------------
# polishing: min J(F) over F supported on S, Anderson–Moore restricted to S with CG
# ----------------------------------------------------------------------------------------------


def pattern_cg(M, L, Crhs, S, X0):
    """Solve ``Π_S(M X L) = Π_S(Crhs)`` for ``X`` supported on ``S`` by conjugate gradients
    (matrix-free, relative residual CG_RTOL, at most |S| iterations), from ``Π_S(X0)``."""
    Sf = S.astype(float)

    def op(X):
        return Sf * (M @ X @ L)

    b = Sf * Crhs
    x = Sf * X0
    r = b - op(x)
    p = r.copy()
    rr = float(np.sum(r * r))
    bnorm = float(np.linalg.norm(b))
    for _ in range(int(S.sum())):
        if np.sqrt(rr) <= CG_RTOL * bnorm:
            break
        Ap = op(p)
        alpha = rr / float(np.sum(p * Ap))
        x = x + alpha * p
        r = r - alpha * Ap
        rr_new = float(np.sum(r * r))
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def polish_on_pattern(A, B, Q, R, B2, time, F, S):
    """Structured optimal gain on the pattern ``S`` from the stabilizing ``F`` (supported on S).

    Returns ``(F, info)`` with ``info = {"iterations", "converged", "polish_gradient"}``."""
    Sf = S.astype(float)
    F = Sf * F
    g0 = None
    it = 0
    converged = False
    while True:
        P, L = gramians(A, B, Q, R, F, B2, time)
        g = Sf * gradient(A, B, R, F, P, L, time)
        gnorm = float(np.linalg.norm(g))
        if g0 is None:
            g0 = gnorm
        if gnorm / max(1.0, g0) <= POLISH_TOL:
            converged = True
            break
        if it >= POLISH_MAX_ITER:
            break
        M, C = stationarity_terms(A, B, R, P, L, time)
        Fbar = pattern_cg(M, L, C, S, F)
        D = Fbar - F
        J0 = cost_from_P(P, B2)
        slope = float(np.sum(g * D))
        if slope >= 0.0:
            break
        if -slope <= DECREMENT_RTOL * J0:
            converged = True  # optimal on the pattern to working precision
            break
        s = 1.0
        accepted = None
        for _ in range(ARMIJO_MAX_HALVINGS):
            F_try = F + s * D
            if is_stabilizing(A, B, F_try, time):
                if cost(A, B, Q, R, F_try, B2, time) <= J0 + ARMIJO_SIGMA * s * slope:
                    accepted = F_try
                    break
            s *= 0.5
        if accepted is None:
            break
        F = accepted
        it += 1
    return F, {"iterations": it, "converged": converged, "polish_gradient": gnorm}


# ----------------------------------------------------------------------------------------------
# the γ path
# ----------------------------------------------------------------------------------------------


def _check_time(time):
    if time not in TIMES:
        raise ValueError(f"time: expected one of {TIMES}, got {time!r}")


def sparse_lqr_ref(
    A,
    B,
    Q,
    R,
    gammas,
    *,
    B2=None,
    time="discrete",
    penalty="weighted_l1",
    rho=100.0,
    eps=1e-4,
    max_iter=100,
    F0=None,
    polish=True,
    block=None,
    reweight_eps=1e-3,
):
    """Sparse LQR gains along the γ path (docs/sparse_lqr.md).

    Returns ``{"F_c", "J_c", "gains": [ {gamma, F, nnz, J, loss, iterations, converged,
    stability_margin, polish_gradient, polish_iterations, polish_converged, admm_converged,
    pattern} ]}`` (``pattern`` is the boolean support of the ADMM iterate G)."""
    A, B, Q, R = (np.asarray(x, dtype=np.float64) for x in (A, B, Q, R))
    n, m = B.shape
    B2 = np.eye(n) if B2 is None else np.asarray(B2, dtype=np.float64)
    _check_time(time)
    if penalty not in PENALTIES:
        raise ValueError(f"penalty: expected one of {PENALTIES}, got {penalty!r}")
    if block is not None:
        r, c = block
        if r <= 0 or c <= 0 or m % r or n % c:
            raise ValueError(f"block: {block} does not tile F of shape {(m, n)}")
    gammas = [float(g) for g in gammas]
    if any(not np.isfinite(g) or g < 0 for g in gammas):
        raise ValueError("gammas: expected finite non-negative values")

    F_c = centralized_gain(A, B, Q, R, time)
    J_c = cost(A, B, Q, R, F_c, B2, time)

    F = F_c.copy() if F0 is None else np.array(F0, dtype=np.float64)
    if F.shape != (m, n):
        raise ValueError(f"F0: expected shape {(m, n)}, got {F.shape}")
    if not is_stabilizing(A, B, F, time):
        raise ValueError("F0: not stabilizing")
    G = F.copy()
    Lam = np.zeros_like(F)
    W = weights(F, penalty, block, reweight_eps)

    gains = []
    for gamma in gammas:
        admm_converged = False
        k = 0
        for k in range(1, max_iter + 1):  # noqa: B007 - k is read after the loop (iterations run)
            U = G - Lam / rho  # 1. F-step
            F, _ = f_step(A, B, Q, R, B2, time, F, U, rho)
            V = F + Lam / rho  # 2. G-step
            G_old = G
            G = g_step(V, gamma, rho, W, penalty, block)
            Lam = Lam + rho * (F - G)  # 3. dual
            if penalty == "weighted_l1":  # 4. reweighting
                W = weights(F, penalty, block, reweight_eps)
            if np.linalg.norm(F - G) < eps and np.linalg.norm(G - G_old) < eps:  # 5. stop
                admm_converged = True
                break

        S = G != 0.0
        if block is not None:  # whole blocks in which G is non-zero
            br, bc = block
            m_, n_ = G.shape
            nz = np.linalg.norm(G.reshape(m_ // br, br, n_ // bc, bc), axis=(1, 3)) != 0.0
            S = np.kron(nz, np.ones((br, bc), dtype=bool))
        entry = {
            "gamma": gamma,
            "pattern": S,
            "iterations": k,
            "admm_converged": admm_converged,
            "polish_iterations": 0,
            "polish_converged": False,
            "polish_gradient": float("nan"),
        }
        if is_stabilizing(A, B, G, time):
            start = G
        elif is_stabilizing(A, B, S * F, time):
            start = S * F  # structured projection of the current F onto S
        else:
            start = None

        if start is None:
            # nothing stabilizing on this pattern: report G, never silently
            entry.update(F=G.copy(), J=np.inf, loss=np.inf)
        elif polish:
            Fp, info = polish_on_pattern(A, B, Q, R, B2, time, start, S)
            entry.update(
                F=Fp,
                J=cost(A, B, Q, R, Fp, B2, time),
                polish_iterations=info["iterations"],
                polish_converged=info["converged"],
                polish_gradient=info["polish_gradient"],
            )
        else:
            P, L = gramians(A, B, Q, R, start, B2, time)
            entry.update(
                F=start.copy(),
                J=cost_from_P(P, B2),
                polish_gradient=float(np.linalg.norm(S * gradient(A, B, R, start, P, L, time))),
            )
        if np.isfinite(entry["J"]):
            entry["loss"] = (entry["J"] - J_c) / J_c
        entry["nnz"] = int(S.sum())
        entry["stability_margin"] = stability_margin(A, B, entry["F"], time)
        entry["converged"] = admm_converged and entry["stability_margin"] > 0.0
        gains.append(entry)

    return {"F_c": F_c, "J_c": J_c, "gains": gains}
