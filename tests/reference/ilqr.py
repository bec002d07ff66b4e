"""NumPy reference of iLQR for RFS control, and an exact LQ-tracking solver: the test oracle.

Written for clarity, with dense swarm matrices (``kron(I_N, A)`` etc.); nothing here is shared with
the code under test (``rust/rfswarm/src/ilqr/``). The problem, in the notation of the Rust core:

* N components, per-agent dynamics ``m⁺ = A m + B u`` (state nx, control nu), stacked agent-major:
  swarm dynamics ``x⁺ = A_s x + B_s u`` with ``A_s = I_N ⊗ A``, ``B_s = I_N ⊗ B``;
* ``J(U) = Σ_{k=0}^{T−1} [u_kᵀ (I_N ⊗ R) u_k + D_k(x_k)] + w_T D_T(x_T)``;
* ``D_k(x) = λ L2²(f_k(x), g_k) − α Σ_ij w_i v_j ln N(m_i; n_j, P_i,k + S_j)``: the RFS cost of the
  mixture ``f_k`` with the swarm's weights, means ``x`` and covariances ``P_k`` (the initial
  covariances when fixed, or ``P_{k+1} = A P_k Aᵀ + Q`` when propagated) against the desired
  mixture ``g_k = (v, n, S)``;
* policy ``u = ū_k + k_k + K_k (x − x̄_k)`` (the paper's sign).

The iLQR is the algorithm of ``rust/rfswarm/src/ilqr/`` step for step (so that the two agree iterate by iterate):

backward pass (``mu`` given)
    ``V_x = w_T ∇D_T``, ``V_xx = w_T ∇²D_T``; for k = T−1 … 0:
    ``Q_x = ∇D_k + A_sᵀ V_x``, ``Q_u = 2 R_s u_k + B_sᵀ V_x``, ``Q_xx = ∇²D_k + A_sᵀ V_xx A_s``,
    ``Q_uu = sym(B_sᵀ V_xx B_s + 2 R_s)``, ``Q_ux = B_sᵀ V_xx A_s``;
    ``Q̃_uu = Q_uu + μ·max(mean|diag Q_uu|, 2 trace(R)/nu)·I`` must have a Cholesky factor (else the
    pass fails and μ is raised); ``k = −Q̃_uu⁻¹ Q_u``, ``K = −Q̃_uu⁻¹ Q_ux``;
    ``V_x = Q_x + KᵀQ_uu k + KᵀQ_u + Q_uxᵀk``, ``V_xx = sym(Q_xx + KᵀQ_uu K + KᵀQ_ux + Q_uxᵀK)``;
    expected-reduction terms ``ΔV₁ += kᵀQ_u``, ``ΔV₂ += ½ kᵀ Q_uu k``.
μ schedule (Tassa et al.)
    raise: ``δ ← max(δ·φ, φ)``, ``μ ← max(μ·δ, μ_min)``; lower: ``δ ← min(δ/φ, 1/φ)``, ``μ ← μ·δ``,
    set to 0 when below ``μ_min``. φ = 1.6, μ_min = 1e-6, μ_max = 1e10 (above it: stop).
iteration
    backward pass (raising μ until it succeeds); if ``‖k‖_∞ ≤ tol_grad·(‖ū‖_∞ + 1e-12)`` and this is
    not the first iteration: converged. Otherwise a forward pass for each ε of
    ``10^linspace(0, −3, 11)``: ``u_k = ū_k + ε k_k + K_k (x_k − x̄_k)``; the expected reduction is
    ``−ε (ΔV₁ + ε ΔV₂)``; accept the first ε whose finite cost gives a ratio actual/expected
    ``> 1e-4`` (when the expected reduction is not positive, the ratio is +1 if the cost fell, else
    −1); on acceptance lower μ and stop (converged) when the relative cost reduction
    ``(J − J_new)/|J|`` is below ``tol_cost``; when no ε is accepted raise μ (stop above μ_max).
end
    one more backward pass at the final trajectory with μ = 0 gives the returned gains; if Q_uu is not
    positive definite there, the μ of the last successful pass at that same trajectory if there was one,
    else the first of μ, 10 μ, 100 μ, … (μ clamped to [μ_min, μ_max]) that makes it so (gains always
    belong to the returned nominal trajectory).
"""

from __future__ import annotations

import numpy as np

from .rfs_cost import gauss, log_gauss, rfs_cost_terms_ref

__all__ = [
    "RefProblem",
    "ref_problem",
    "rollout_ref",
    "total_cost_ref",
    "cost_gradient_ref",
    "backward_ref",
    "ilqr_ref",
    "step_sizes_ref",
    "lq_tracking_ref",
]


def _rfs_cost_loops(fw, fm, fP, gw, gm, gP, alpha, l2_weight):
    """λ (<f,f> + <g,g> − 2<f,g>) − α log-cross, with gradient and Hessian (loop reference)."""
    t = rfs_cost_terms_ref(fw, fm, fP, gw, gm, gP)
    out = []
    for i in range(3):
        out.append(l2_weight * (t["ff"][i] + t["gg"][i] - 2.0 * t["fg"][i]) - alpha * t["log"][i])
    return out[0], out[1], out[2]


def _rfs_value_loops(fw, fm, fP, gw, gm, gP, alpha, l2_weight):
    """The value alone (what the line search needs), with the same pair sums written out."""
    J, K = fm.shape[0], gm.shape[0]
    ff = sum(fw[i] * fw[j] * gauss(fm[i], fm[j], fP[i] + fP[j]) for i in range(J) for j in range(J))
    gg = sum(gw[i] * gw[j] * gauss(gm[i], gm[j], gP[i] + gP[j]) for i in range(K) for j in range(K))
    fg = sum(fw[i] * gw[j] * gauss(fm[i], gm[j], fP[i] + gP[j]) for i in range(J) for j in range(K))
    lg = sum(
        fw[i] * gw[j] * log_gauss(fm[i], gm[j], fP[i] + gP[j]) for i in range(J) for j in range(K)
    )
    return l2_weight * (ff + gg - 2.0 * fg) - alpha * lg


class RefProblem:
    """The RFS control problem as plain arrays (see the module docstring).

    ``cost_fn(fw, fm, fP, gw, gm, gP, alpha, l2_weight) -> (value, grad, hess)`` and
    ``value_fn(...) -> value`` default to the loop reference of :mod:`reference.rfs_cost`; the
    benchmarks pass a vectorized one.
    """

    def __init__(
        self,
        A,
        B,
        R,
        w0,
        m0,
        P0,
        desired,
        alpha,
        l2_weight=1.0,
        terminal_weight=1.0,
        Q=None,
        propagate=False,
        cost_fn=None,
        value_fn=None,
    ):
        self.A = np.array(A, dtype=float)
        self.B = np.array(B, dtype=float)
        self.R = np.array(R, dtype=float)
        self.w0 = np.array(w0, dtype=float)
        self.m0 = np.array(m0, dtype=float)
        self.P0 = np.array(P0, dtype=float)
        self.desired = [tuple(np.array(a, dtype=float) for a in g) for g in desired]
        self.alpha = float(alpha)
        self.l2_weight = float(l2_weight)
        self.terminal_weight = float(terminal_weight)
        self.nx, self.nu = self.B.shape
        self.N = self.m0.shape[0]
        self.T = len(self.desired) - 1
        Q = np.zeros((self.nx, self.nx)) if Q is None else np.array(Q, dtype=float)
        # covariance sequence P_0 .. P_T (independent of the controls)
        self.P = [self.P0]
        for _ in range(self.T):
            prev = self.P[-1]
            self.P.append(
                np.array([self.A @ p @ self.A.T + Q for p in prev]) if propagate else prev
            )
        eye = np.eye(self.N)
        self.As = np.kron(eye, self.A)
        self.Bs = np.kron(eye, self.B)
        self.Rs = np.kron(eye, self.R)
        self.cost_fn = cost_fn or _rfs_cost_loops
        self.value_fn = value_fn or _rfs_value_loops

    @property
    def n(self):
        return self.N * self.nx

    @property
    def m(self):
        return self.N * self.nu

    def _weight(self, k):
        return self.terminal_weight if k == self.T else 1.0

    def stage(self, k, x):
        """Weighted D_k (w_T D_T at k = T) at stacked means x: (value, grad, hess)."""
        gw, gm, gP = self.desired[k]
        v, g, H = self.cost_fn(
            self.w0, x.reshape(self.N, self.nx), self.P[k], gw, gm, gP, self.alpha, self.l2_weight
        )
        c = self._weight(k)
        return c * v, c * np.asarray(g), c * np.asarray(H)

    def stage_value(self, k, x):
        gw, gm, gP = self.desired[k]
        return self._weight(k) * self.value_fn(
            self.w0, x.reshape(self.N, self.nx), self.P[k], gw, gm, gP, self.alpha, self.l2_weight
        )


def ref_problem(problem, cost_fn=None, value_fn=None) -> RefProblem:
    """A :class:`RefProblem` with the data of an ``rfswarm.RfsControlProblem`` (attributes only)."""
    i = problem.initial
    des = [(g.weights, g.means, g.covs) for g in problem.desired]
    return RefProblem(
        problem.A,
        problem.B,
        problem.R,
        i.weights,
        i.means,
        i.covs,
        des,
        problem.alpha,
        problem.l2_weight,
        problem.terminal_weight,
        problem.Q,
        problem.covariance == "propagate",
        cost_fn=cost_fn,
        value_fn=value_fn,
    )


def rollout_ref(p: RefProblem, U):
    """States X (T+1, n) of the controls U (T, m) from the initial means."""
    X = np.zeros((p.T + 1, p.n))
    X[0] = p.m0.reshape(-1)
    for k in range(p.T):
        X[k + 1] = p.As @ X[k] + p.Bs @ U[k]
    return X


def total_cost_ref(p: RefProblem, X, U) -> float:
    J = 0.0
    for k in range(p.T):
        J += float(U[k] @ p.Rs @ U[k]) + p.stage_value(k, X[k])
    return J + p.stage_value(p.T, X[p.T])


def cost_gradient_ref(p: RefProblem, U):
    """(J, X, ∇_U J) by the adjoint recursion λ_T = w_T ∇D_T, λ_k = ∇D_k + A_sᵀ λ_{k+1},
    ∂J/∂u_k = 2 R_s u_k + B_sᵀ λ_{k+1}."""
    X = rollout_ref(p, U)
    lam = p.stage(p.T, X[p.T])[1]
    G = np.zeros_like(U, dtype=float)
    for k in range(p.T - 1, -1, -1):
        G[k] = 2.0 * p.Rs @ U[k] + p.Bs.T @ lam
        lam = p.stage(k, X[k])[1] + p.As.T @ lam
    return total_cost_ref(p, X, U), X, G


def _sym(M):
    return 0.5 * (M + M.T)


def backward_ref(p: RefProblem, X, U, mu):
    """One backward pass; ``None`` when a regularized Q_uu is not positive definite."""
    _, Vx, Vxx = p.stage(p.T, X[p.T])
    K = np.zeros((p.T, p.m, p.n))
    kff = np.zeros((p.T, p.m))
    dv1 = dv2 = 0.0
    r_scale = 2.0 * np.trace(p.R) / p.nu
    As, Bs, Rs = p.As, p.Bs, p.Rs
    for k in range(p.T - 1, -1, -1):
        _, lx, lxx = p.stage(k, X[k])
        Qx = lx + As.T @ Vx
        Qu = 2.0 * Rs @ U[k] + Bs.T @ Vx
        Qxx = lxx + As.T @ Vxx @ As
        Quu = _sym(Bs.T @ Vxx @ Bs + 2.0 * Rs)
        Qux = Bs.T @ Vxx @ As
        reg = mu * max(np.mean(np.abs(np.diag(Quu))), r_scale)
        try:
            L = np.linalg.cholesky(Quu + reg * np.eye(p.m))
        except np.linalg.LinAlgError:
            return None

        def solve(rhs, L=L):
            return np.linalg.solve(L.T, np.linalg.solve(L, rhs))

        kk = -solve(Qu)
        KK = -solve(Qux)
        Vx = Qx + KK.T @ Quu @ kk + KK.T @ Qu + Qux.T @ kk
        Vxx = _sym(Qxx + KK.T @ Quu @ KK + KK.T @ Qux + Qux.T @ KK)
        dv1 += float(kk @ Qu)
        dv2 += 0.5 * float(kk @ Quu @ kk)
        K[k] = KK
        kff[k] = kk
    return {"K": K, "k": kff, "dv1": dv1, "dv2": dv2}


def step_sizes_ref():
    return 10.0 ** np.linspace(0.0, -3.0, 11)


def ilqr_ref(
    p: RefProblem,
    U0=None,
    *,
    max_iter=100,
    tol_cost=1e-7,
    tol_grad=1e-6,
    mu0=0.0,
    mu_min=1e-6,
    mu_max=1e10,
    mu_factor=1.6,
    accept_ratio=1e-4,
):
    """iLQR from ``U0`` (default zeros); returns a dict with the keys of ``rfswarm.IlqrSolution``
    (``X``, ``U``, ``K``, ``k``, ``cost_history``, ``iterations``, ``converged``, ``mu``)."""
    U = np.zeros((p.T, p.m)) if U0 is None else np.array(U0, dtype=float)
    X = rollout_ref(p, U)
    J = total_cost_ref(p, X, U)
    history = [J]
    mu, dmu = float(mu0), 1.0
    converged = False
    iterations = 0
    mu_ok = None  # μ of the last successful backward pass at the current nominal

    def raise_mu(mu, dmu):
        dmu = max(dmu * mu_factor, mu_factor)
        return max(mu * dmu, mu_min), dmu

    while iterations < max_iter:
        iterations += 1
        stop = False
        while True:
            bw = backward_ref(p, X, U, mu)
            if bw is not None:
                mu_ok = mu
                break
            mu, dmu = raise_mu(mu, dmu)
            if mu > mu_max:
                stop = True
                break
        if stop:
            break
        if np.max(np.abs(bw["k"])) <= tol_grad * (np.max(np.abs(U)) + 1e-12) and iterations > 1:
            converged = True
            break
        accepted = False
        for eps in step_sizes_ref():
            Xn = np.zeros_like(X)
            Un = np.zeros_like(U)
            Xn[0] = X[0]
            for k in range(p.T):
                Un[k] = U[k] + eps * bw["k"][k] + bw["K"][k] @ (Xn[k] - X[k])
                Xn[k + 1] = p.As @ Xn[k] + p.Bs @ Un[k]
            Jn = total_cost_ref(p, Xn, Un)
            expected = -eps * (bw["dv1"] + eps * bw["dv2"])
            if expected > 0:
                ratio = (J - Jn) / expected
            else:
                ratio = 1.0 if Jn < J else -1.0
            if np.isfinite(Jn) and ratio > accept_ratio:
                rel = (J - Jn) / max(abs(J), np.finfo(float).tiny)
                X, U, J = Xn, Un, Jn
                mu_ok = None
                history.append(J)
                accepted = True
                dmu = min(dmu / mu_factor, 1.0 / mu_factor)
                mu *= dmu
                if mu < mu_min:
                    mu = 0.0
                if rel < tol_cost:
                    converged = True
                    stop = True
                break
        if stop:
            break
        if not accepted:
            mu, dmu = raise_mu(mu, dmu)
            if mu > mu_max:
                break
    mu_final = 0.0
    while (bw := backward_ref(p, X, U, mu_final)) is None:
        if mu_final == 0.0:
            mu_final = mu_ok if mu_ok else min(max(mu, mu_min), mu_max)
        else:
            mu_final = 10.0 * mu_final
        if mu_final > mu_max:
            raise RuntimeError("iLQR reference: Q_uu not positive definite")
    return {
        "X": X,
        "U": U,
        "K": bw["K"],
        "k": bw["k"],
        "cost_history": np.array(history),
        "iterations": iterations,
        "converged": converged,
        "mu": mu,
    }


# ----------------------------------------------------------------------------------------------
# Exact LQ tracking (l2_weight = 0)
# ----------------------------------------------------------------------------------------------


def quadratic_stage_ref(p: RefProblem, k):
    """For λ = 0, D_k(x) = ½ xᵀ H x + gᵀ x + c exactly, with (per agent i, desired j, S_ij = P_i + S_j)
    ``H_ii = α Σ_j w_i v_j S_ij⁻¹``, ``g_i = −α Σ_j w_i v_j S_ij⁻¹ n_j``,
    ``c = α Σ_ij w_i v_j (½ n_jᵀ S_ij⁻¹ n_j + ½ ln det(2π S_ij))`` (weighted by w_T at k = T).
    Written from the Gaussian log-density directly (not from the RFS-cost reference)."""
    gw, gm, gP = p.desired[k]
    nx = p.nx
    H = np.zeros((p.n, p.n))
    g = np.zeros(p.n)
    c = 0.0
    for i in range(p.N):
        bi = slice(i * nx, (i + 1) * nx)
        for j in range(gm.shape[0]):
            S = p.P[k][i] + gP[j]
            Sinv = np.linalg.inv(S)
            a = p.alpha * p.w0[i] * gw[j]
            H[bi, bi] += a * Sinv
            g[bi] += -a * Sinv @ gm[j]
            c += a * (0.5 * gm[j] @ Sinv @ gm[j] + 0.5 * np.linalg.slogdet(2 * np.pi * S)[1])
    w = p._weight(k)
    return w * H, w * g, w * c


def lq_tracking_ref(p: RefProblem):
    """The exact optimum of the LQ tracking problem ``min Σ_k [u_kᵀ R_s u_k + ½ x_kᵀH_k x_k + g_kᵀx_k + c_k]
    + ½ x_TᵀH_T x_T + g_Tᵀ x_T + c_T`` (requires λ = 0).

    Backward Riccati with affine terms, ``V_k(x) = ½ xᵀ P_k x + p_kᵀ x + const``:
    ``P_T = H_T``, ``p_T = g_T``; ``M = 2 R_s + B_sᵀ P B_s``, ``K_k = −M⁻¹ B_sᵀ P A_s``,
    ``d_k = −M⁻¹ B_sᵀ p``; ``P_k = H_k + A_sᵀ P A_s + A_sᵀ P B_s K_k``, ``p_k = g_k + A_sᵀ p + A_sᵀ P B_s d_k``.
    The optimal law is ``u_k = K_k x_k + d_k`` (so ``K_k`` is also the iLQR gain at the optimum and
    ``d_k = ū_k − K_k x̄_k``).

    Returns a dict with ``K`` (T, m, n), ``d`` (T, m), ``X`` (T+1, n), ``U`` (T, m), ``J`` (the
    optimal cost, constants included), and the quadratic data ``H``, ``g``, ``c`` (lists over k).
    """
    if p.l2_weight != 0.0:
        raise ValueError("lq_tracking_ref: needs l2_weight = 0 (the cost is then quadratic)")
    As, Bs, Rs = p.As, p.Bs, p.Rs
    quad = [quadratic_stage_ref(p, k) for k in range(p.T + 1)]
    P, pv = quad[p.T][0].copy(), quad[p.T][1].copy()
    K = np.zeros((p.T, p.m, p.n))
    d = np.zeros((p.T, p.m))
    for k in range(p.T - 1, -1, -1):
        H, g, _ = quad[k]
        M = 2.0 * Rs + Bs.T @ P @ Bs
        K[k] = -np.linalg.solve(M, Bs.T @ P @ As)
        d[k] = -np.linalg.solve(M, Bs.T @ pv)
        P_new = H + As.T @ P @ As + As.T @ P @ Bs @ K[k]
        pv = g + As.T @ pv + As.T @ P @ Bs @ d[k]
        P = _sym(P_new)
    X = np.zeros((p.T + 1, p.n))
    U = np.zeros((p.T, p.m))
    X[0] = p.m0.reshape(-1)
    for k in range(p.T):
        U[k] = K[k] @ X[k] + d[k]
        X[k + 1] = As @ X[k] + Bs @ U[k]
    J = 0.0
    for k in range(p.T + 1):
        H, g, c = quad[k]
        J += 0.5 * X[k] @ H @ X[k] + g @ X[k] + c
        if k < p.T:
            J += U[k] @ Rs @ U[k]
    return {
        "K": K,
        "d": d,
        "X": X,
        "U": U,
        "J": float(J),
        "H": [q[0] for q in quad],
        "g": [q[1] for q in quad],
        "c": [q[2] for q in quad],
    }
