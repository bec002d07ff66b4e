"""Sparse LQR by ADMM (``rfswarm.sparse_lqr``) and the LQR cost (``rfswarm.lqr_cost``) against the
NumPy reference ``tests/reference/sparse_lqr.py``, which transcribes ``docs/sparse_lqr.md`` step
for step; plus properties that hold whatever the implementation: γ = 0 is the LQR optimum, the
gradient is the derivative of J, reported stability is real stability, non-stabilizing starts
are refused, and discrete-time results converge to continuous-time ones as dt → 0.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

import rfswarm
from reference.lyapunov import dlqr_ref, lqr_ref
from reference.sparse_lqr import lqr_cost_ref, sparse_lqr_ref

EPS = np.finfo(float).eps
J_RTOL = 1e-6  # J of a gain vs the reference's (the polished J is flat: ~ε·cond in practice)
TIMES = ("discrete", "continuous")
METHODS = ("newton", "admm")

seeds = st.integers(0, 2**32 - 1)
# Shrinking would rerun the (slow) NumPy reference hundreds of times; every failure message names
# the problem's seed and sizes instead, which reproduce it exactly.
NO_SHRINK = (Phase.explicit, Phase.reuse, Phase.generate)


def for_both_times_with_draws(**hypothesis_settings):
    """A test ``(time, data)`` for each of TIMES, with hypothesis's ``data`` to draw problems from,
    under ``hypothesis_settings``."""

    def decorate(test):
        test = given(data=st.data())(test)
        test = settings(**hypothesis_settings)(test)
        return pytest.mark.parametrize("time", TIMES)(test)

    return decorate


# ----------------------------------------------------------------------------------------------
# problems
# ----------------------------------------------------------------------------------------------


def random_problem(seed, n, m, time, b2=False):
    """A (discrete: spectral radius in [0.5, 1.1]; continuous: spectral abscissa in [−1, 0.5]),
    B n×m, Q = G Gᵀ/n + 0.1 I, R = H Hᵀ/m + 0.5 I, B2 = I (None) or a random n×p."""
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((n, n))
    ev = np.linalg.eigvals(M)
    if time == "discrete":
        A = rng.uniform(0.5, 1.1) * M / np.max(np.abs(ev))
    else:
        A = M - (np.max(ev.real) - rng.uniform(-1.0, 0.5)) * np.eye(n)
    B = rng.standard_normal((n, m))
    G = rng.standard_normal((n, n))
    Q = G @ G.T / n + 0.1 * np.eye(n)
    H = rng.standard_normal((m, m))
    R = H @ H.T / m + 0.5 * np.eye(m)
    B2 = rng.standard_normal((n, int(rng.integers(1, n + 1)))) if b2 else None
    return A, B, Q, R, B2


@st.composite
def problems(draw, time, n=(4, 10), m=(1, 4)):
    n_ = draw(st.integers(*n))
    m_ = draw(st.integers(*m))
    seed = draw(seeds)
    b2 = draw(st.booleans())
    return random_problem(seed, n_, m_, time, b2) + (
        f"{time} n={n_} m={m_} seed={seed} B2={'random' if b2 else 'I'}",
    )


def mass_spring(N):
    """Lin et al.'s mass–spring chain: A = [[0, I], [−T, 0]], T tridiagonal (2, −1), B = [0; I]."""
    T = 2 * np.eye(N) - np.eye(N, k=1) - np.eye(N, k=-1)
    A = np.block([[np.zeros((N, N)), np.eye(N)], [-T, np.zeros((N, N))]])
    B = np.vstack([np.zeros((N, N)), np.eye(N)])
    return A, B


def zoh(A, B, dt):
    """Exact zero-order-hold discretization by the exponential of the augmented matrix."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = sla.expm(M * dt)
    return E[:n, :n], E[:n, n:]


def lqr_gain_ref(A, B, Q, R, time):
    return (dlqr_ref if time == "discrete" else lqr_ref)(A, B, Q, R)[0]


def margin_of(A, B, F, time):
    eig = np.linalg.eigvals(A - B @ F)
    return float(1 - np.max(np.abs(eig))) if time == "discrete" else float(-np.max(eig.real))


def relative_gammas(A, B, Q, R, B2, time, factors):
    """γ values scaled to the problem: factors × J_c / (m n) (weighted ℓ1 costs ≈ 1 per entry)."""
    F_c = lqr_gain_ref(A, B, Q, R, time)
    J_c, _ = lqr_cost_ref(A, B, Q, R, F_c, B2=B2, time=time)
    m, n = F_c.shape
    return J_c / (m * n) * np.asarray(factors, dtype=float)


# ----------------------------------------------------------------------------------------------
# comparison with the reference
# ----------------------------------------------------------------------------------------------


def assert_path_matches(path, ref, time, A, B, desc, polish=True):
    """Gain by gain: what both implementations must agree on, and when.

    - every gain: the reported stability margin is that of the eigenvalues of A − BF, and a gain
      that does not stabilize has J = +inf (as in the reference), never a finite value or NaN;
    - where the reference's ADMM converged: rfswarm converged too, with the same sparsity pattern,
      and (where the reference's polishing converged, or without polishing) the same J to 1e-6;
    - where the reference's ADMM stopped at ``max_iter`` the iterate is a snapshot of a run that
      has not settled, and only the first point is checked.

    Returns the number of gains compared."""
    assert len(path) == len(ref["gains"]), (
        f"{desc}: {len(path)} gains, reference {len(ref['gains'])}"
    )
    np.testing.assert_allclose(
        path.F_c,
        ref["F_c"],
        rtol=1e-8,
        atol=1e-10 * np.abs(ref["F_c"]).max(),
        err_msg=f"{desc}: F_c",
    )
    assert abs(path.J_c - ref["J_c"]) <= 1e-9 * ref["J_c"], (
        f"{desc}: J_c {path.J_c} vs {ref['J_c']}"
    )
    compared = 0
    for k, (g, h) in enumerate(zip(path, ref["gains"])):
        where = f"{desc}, γ[{k}] = {h['gamma']:.4g}"
        assert g.gamma == h["gamma"], where
        F = np.asarray(g.F)
        assert F.shape == h["F"].shape, f"{where}: F shape {F.shape}"
        mine = margin_of(A, B, F, time)
        assert abs(g.stability_margin - mine) <= 1e-8 * max(1.0, abs(mine)), (
            f"{where}: stability_margin {g.stability_margin} vs eigenvalues {mine}"
        )
        if mine > 0:
            assert np.isfinite(g.J) and g.J >= path.J_c * (1 - 1e-9), (
                f"{where}: stabilizing gain with J = {g.J!r}"
            )
            assert abs(g.loss - (g.J - path.J_c) / path.J_c) <= 1e-12 * max(1.0, abs(g.loss)), (
                f"{where}: loss"
            )
        else:
            assert g.J == np.inf and not g.converged, (
                f"{where}: non-stabilizing gain (margin {mine:.3g}) reported with J = {g.J!r}, "
                f"converged = {g.converged}"
            )
        if not h["admm_converged"]:
            continue
        compared += 1
        assert g.converged, (
            f"{where}: the reference converged in {h['iterations']} ADMM iterations, rfswarm did not in {g.iterations}"
        )
        pat, pat_ref = F != 0, h["F"] != 0
        assert np.array_equal(pat, pat_ref), (
            f"{where}: pattern differs at {np.argwhere(pat != pat_ref).tolist()} "
            f"(|F| there: {np.abs(F[pat != pat_ref]).tolist()}, reference {np.abs(h['F'][pat != pat_ref]).tolist()})"
        )
        assert g.nnz == h["nnz"] == int(pat.sum()), f"{where}: nnz {g.nnz} vs {h['nnz']}"
        if h["polish_converged"] or not polish:
            if np.isfinite(h["J"]):
                assert abs(g.J - h["J"]) <= J_RTOL * h["J"], f"{where}: J {g.J!r} vs {h['J']!r}"
            else:
                assert g.J == np.inf, (
                    f"{where}: J {g.J!r} where the reference has none (not stabilizing)"
                )
    return compared


@for_both_times_with_draws(max_examples=8, phases=NO_SHRINK)
def test_path_matches_reference(time, data):
    """Default options; continuous-time ADMM converges more slowly on these problems, so it gets
    more iterations (the comparison needs converged runs)."""
    A, B, Q, R, B2, desc = data.draw(problems(time))
    gammas = relative_gammas(A, B, Q, R, B2, time, [0.0, 0.01, 0.1, 1.0])
    kw = dict(max_iter=1000) if time == "continuous" else {}
    path = rfswarm.sparse_lqr(A, B, Q, R, gammas, B2=B2, time=time, method="admm", **kw)
    ref = sparse_lqr_ref(A, B, Q, R, gammas, B2=B2, time=time, **kw)
    assert assert_path_matches(path, ref, time, A, B, desc) >= 1  # γ = 0 always converges


OPTION_CASES = [
    dict(penalty="l1"),
    dict(penalty="cardinality"),
    dict(polish=False),
    dict(rho=30.0, eps=3e-5),
    dict(reweight_eps=1e-2),
    dict(block=(1, 2)),
    dict(block=(2, 2), penalty="cardinality"),
    dict(block=(2, 3), penalty="l1"),
]


def option_gammas(A, B, Q, R, B2, time, opts, factors):
    """γ on the scale where the penalty competes with J_c: weighted ℓ1 and cardinality cost ≈ 1
    per non-zero block (entry), plain ℓ1 costs the blocks' norms: γ ∝ J_c / g(F_c)."""
    F_c = lqr_gain_ref(A, B, Q, R, time)
    J_c, _ = lqr_cost_ref(A, B, Q, R, F_c, B2=B2, time=time)
    r, c = opts.get("block", (1, 1))
    norms = [
        np.linalg.norm(F_c[i : i + r, j : j + c])
        for i in range(0, F_c.shape[0], r)
        for j in range(0, F_c.shape[1], c)
    ]
    g_c = np.sum(norms) if opts.get("penalty") == "l1" else len(norms)
    return J_c / g_c * np.asarray(factors, dtype=float)


@pytest.mark.parametrize("time", TIMES)
@pytest.mark.parametrize(
    "opts", OPTION_CASES, ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items())
)
def test_options_match_reference(time, opts):
    """Every option of the API, on one fixed problem (n = 6, m = 4: tiled by every block size).
    ADMM gets up to 1000 iterations so that the runs converge and can be compared."""
    A, B, Q, R, B2 = random_problem(20261212, 6, 4, time, b2=True)
    gammas = option_gammas(A, B, Q, R, B2, time, opts, [0.01, 0.3, 3.0])
    kw = dict(max_iter=1000, **opts)
    path = rfswarm.sparse_lqr(A, B, Q, R, gammas, B2=B2, time=time, method="admm", **kw)
    ref = sparse_lqr_ref(A, B, Q, R, gammas, B2=B2, time=time, **kw)
    compared = assert_path_matches(
        path, ref, time, A, B, f"{time} {opts}", polish=opts.get("polish", True)
    )
    assert compared >= 1, f"{time} {opts}: no converged gain to compare"
    assert path.gains[-1].nnz < np.count_nonzero(path.F_c), (
        f"{time} {opts}: the path does not sparsify"
    )
    if "block" in opts:
        r, c = opts["block"]
        for g in path:
            F = np.asarray(g.F)
            for i in range(0, F.shape[0], r):
                for j in range(0, F.shape[1], c):
                    blk = F[i : i + r, j : j + c]
                    assert np.all(blk != 0) or np.all(blk == 0), (
                        f"block ({i},{j}) partly zero: {blk}"
                    )


@pytest.mark.parametrize("time", TIMES)
def test_user_F0_matches_reference(time):
    """A stabilizing F0 other than F_c: the LQR gain of a different Q."""
    A, B, Q, R, B2 = random_problem(77, 7, 3, time)
    F0 = lqr_gain_ref(A, B, 3.0 * Q + np.eye(7), R, time)
    gammas = relative_gammas(A, B, Q, R, B2, time, [0.0, 0.01, 0.1])
    # J_c ≈ 3 here: ρ = 1 (not 100) lets ADMM at γ = 0 travel from F0 to F_c in < 1000 iterations
    path = rfswarm.sparse_lqr(
        A, B, Q, R, gammas, time=time, F0=F0, max_iter=1000, rho=1.0, method="admm"
    )
    ref = sparse_lqr_ref(A, B, Q, R, gammas, time=time, F0=F0, max_iter=1000, rho=1.0)
    assert assert_path_matches(path, ref, time, A, B, f"{time} F0") >= 1
    # γ = 0 from F0 ≠ F_c: ADMM and polishing (on the full pattern) reach the LQR optimum
    g = path.gains[0]
    assert np.linalg.norm(F0 - path.F_c) > 0.01 * np.linalg.norm(path.F_c)
    assert np.linalg.norm(g.F - path.F_c) <= 1e-6 * np.linalg.norm(path.F_c), (
        f"γ = 0 from F0: ‖F − F_c‖ = {np.linalg.norm(g.F - path.F_c):.2e}"
    )


# ----------------------------------------------------------------------------------------------
# γ = 0 is the LQR optimum
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
@for_both_times_with_draws(max_examples=15)
def test_gamma_zero_is_lqr(method, time, data):
    A, B, Q, R, B2, desc = data.draw(problems(time))
    K = lqr_gain_ref(A, B, Q, R, time)
    path = rfswarm.sparse_lqr(A, B, Q, R, [0.0], B2=B2, time=time, method=method)
    g = path.gains[0]
    np.testing.assert_allclose(
        path.F_c, K, rtol=0, atol=1e-6 * np.abs(K).max(), err_msg=f"{desc}: F_c"
    )
    np.testing.assert_allclose(
        g.F, K, rtol=0, atol=1e-6 * np.abs(K).max(), err_msg=f"{desc}: F at γ = 0"
    )
    assert abs(g.loss) <= 1e-9, f"{desc}: loss at γ = 0 is {g.loss}"
    assert g.stability_margin > 0 and g.converged, desc
    assert g.nnz == int(np.count_nonzero(K)), desc


# ----------------------------------------------------------------------------------------------
# lqr_cost: value vs reference, gradient vs finite differences
# ----------------------------------------------------------------------------------------------


def lyapunov_condition(Acl, time):
    """2-norm condition number of the Lyapunov operator X ↦ Aᵀ X + X A (continuous) or
    Aᵀ X A − X (discrete), from its n² × n² Kronecker matrix (the test problems have n ≤ 10)."""
    n = Acl.shape[0]
    eye = np.eye(n)
    K = (
        np.kron(eye, Acl.T) + np.kron(Acl.T, eye)
        if time == "continuous"
        else np.kron(Acl.T, Acl.T) - np.eye(n * n)
    )
    return float(np.linalg.cond(K))


def stabilizing_perturbation(A, B, F_c, time, rng):
    """F_c + δ, δ random, shrunk until the closed loop is still stable (so ∇J ≠ 0)."""
    D = rng.standard_normal(F_c.shape)
    scale = 0.3 * np.linalg.norm(F_c) / np.linalg.norm(D) if np.linalg.norm(F_c) > 0 else 0.3
    for _ in range(30):
        F = F_c + scale * D
        if margin_of(A, B, F, time) > 0.05 * max(margin_of(A, B, F_c, time), 1e-3):
            return F
        scale *= 0.5
    return F_c


@for_both_times_with_draws(max_examples=25)
def test_lqr_cost_value_and_gradient(time, data):
    A, B, Q, R, B2, desc = data.draw(problems(time, n=(1, 10), m=(1, 4)))
    rng = np.random.default_rng(data.draw(seeds))
    F = stabilizing_perturbation(A, B, lqr_gain_ref(A, B, Q, R, time), time, rng)
    J = rfswarm.lqr_cost(A, B, Q, R, F, B2=B2, time=time)
    J2, grad = rfswarm.lqr_cost(A, B, Q, R, F, B2=B2, time=time, gradient=True)
    J_ref, grad_ref = lqr_cost_ref(A, B, Q, R, F, B2=B2, time=time)
    assert isinstance(J, float) and J == J2, desc
    # Two backward-stable solvers agree only to about ε·κ, κ the condition number of the closed
    # loop's Lyapunov operator; random gains sometimes give κ ~ 10¹² (continuous n = 9, m = 1,
    # seed 3 with rng seed 0: κ = 5·10¹², and SciPy's own J is 7·10⁻⁷ from the 40-digit value), where
    # a fixed 1e-10 would demand more than double precision holds. 1e-10 stays the bound whenever
    # ε·κ is below it.
    kappa = lyapunov_condition(A - B @ F, time)
    rtol = 1e-10 + 10 * EPS * kappa
    assert abs(J - J_ref) <= rtol * J_ref, f"{desc}: J {J} vs {J_ref} (κ = {kappa:.1e})"
    gn = np.linalg.norm(grad_ref)
    assert (
        np.linalg.norm(grad - grad_ref) <= (1e-8 + 10 * EPS * kappa) * gn + rtol * 1e-2 * J_ref
    ), f"{desc}: ∇J vs reference (κ = {kappa:.1e})"

    # central differences, entry by entry: error ≲ h² J''' + ε J / h (per evaluation, amplified by
    # the conditioning of the Lyapunov solves); h = 1e-6 max(1, |F|_max) balances the two.
    h = 1e-6 * max(1.0, float(np.abs(F).max()))
    fd = np.zeros_like(F)
    for idx in np.ndindex(F.shape):
        E = np.zeros_like(F)
        E[idx] = h
        fd[idx] = (
            rfswarm.lqr_cost(A, B, Q, R, F + E, B2=B2, time=time)
            - rfswarm.lqr_cost(A, B, Q, R, F - E, B2=B2, time=time)
        ) / (2 * h)
    atol = 1e3 * EPS * J / h * np.sqrt(F.size)
    err = np.linalg.norm(fd - grad)
    assert err <= 1e-5 * np.linalg.norm(grad) + atol, (
        f"{desc}: ‖FD − ∇J‖ = {err:.3e}, ‖∇J‖ = {np.linalg.norm(grad):.3e}"
    )


@pytest.mark.parametrize("time", TIMES)
def test_lqr_cost_gradient_vanishes_at_lqr_gain(time):
    A, B, Q, R, B2 = random_problem(5, 8, 3, time, b2=True)
    K = lqr_gain_ref(A, B, Q, R, time)
    J, grad = rfswarm.lqr_cost(A, B, Q, R, K, B2=B2, time=time, gradient=True)
    # J(K) = trace(B2ᵀ P_riccati B2): the LQR gain is optimal for every B2
    P = (sla.solve_discrete_are if time == "discrete" else sla.solve_continuous_are)(A, B, Q, R)
    assert abs(J - np.trace(B2.T @ P @ B2)) <= 1e-9 * J
    assert np.linalg.norm(grad) <= 1e-7 * J, f"‖∇J(K)‖ = {np.linalg.norm(grad):.3e}"


# ----------------------------------------------------------------------------------------------
# along the path: J non-decreasing, nnz non-increasing; reported stability is real
# ----------------------------------------------------------------------------------------------

PATH_PROBLEMS = [
    ("mass-spring N=5", "continuous"),
    ("mass-spring N=5 dt=0.1", "discrete"),
    ("random 1", "discrete"),
    ("random 2", "discrete"),
    ("random 1", "continuous"),
    ("random 2", "continuous"),
]


def path_problem(name, time):
    if name.startswith("mass-spring"):
        A, B = mass_spring(5)
        Q, R, B2 = np.eye(10), 10 * np.eye(5), B
        if time == "discrete":
            dt = 0.1
            A, B = zoh(A, B, dt)
            Q, R, B2 = Q * dt, R * dt, B2 * np.sqrt(dt)
        return A, B, Q, R, B2
    seed = {"random 1": 101, "random 2": 202}[name]
    return random_problem(seed, 8, 3, time)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name, time", PATH_PROBLEMS)
def test_path_monotone_and_stabilizing(name, time, method):
    A, B, Q, R, B2 = path_problem(name, time)
    gammas = relative_gammas(A, B, Q, R, B2, time, np.logspace(-3, 0, 8))
    path = rfswarm.sparse_lqr(A, B, Q, R, gammas, B2=B2, time=time, method=method)
    nnz = [g.nnz for g in path]
    J = [g.J for g in path]
    assert all(a >= b for a, b in zip(nnz, nnz[1:])), f"{name}: nnz along the path {nnz}"
    assert all(b >= a * (1 - 1e-12) for a, b in zip(J, J[1:])), f"{name}: J along the path {J}"
    assert nnz[0] > nnz[-1], f"{name}: the path does not sparsify: {nnz}"
    for g in path:
        if g.converged:
            F = np.asarray(g.F)
            mine = margin_of(A, B, F, time)
            assert g.stability_margin > 0, (
                f"{name} γ={g.gamma:.3g}: converged but margin {g.stability_margin}"
            )
            assert mine > 0, f"{name} γ={g.gamma:.3g}: converged but A − BF has margin {mine}"
            assert abs(g.stability_margin - mine) <= 1e-8 * max(1.0, abs(mine)), (
                f"{name} γ={g.gamma:.3g}"
            )
            assert np.isfinite(g.J) and g.J >= path.J_c * (1 - 1e-9), (
                f"{name} γ={g.gamma:.3g}: J {g.J} < J_c"
            )


def cw_swarm_problem(agents):
    """The benchmark's CW swarm: identical decoupled agents, a complete-graph Laplacian coupling."""
    A1, B1 = rfswarm.cw_discrete(0.00113, 10.0)
    A, B = np.kron(np.eye(agents), A1), np.kron(np.eye(agents), B1)
    lap = agents * np.eye(agents) - np.ones((agents, agents))
    return A, B, np.kron(lap, np.eye(6)) + 1e-2 * np.eye(6 * agents), np.eye(3 * agents)


def test_polishing_ends_at_working_precision():
    """On the 12-agent CW swarm the polished gains reach the rounding floor of ∇J on the pattern
    (a relative first-order measure near 1e-5, above the 1e-6 tolerance). Each must still end as
    converged well before the 50-step cap, and be optimal on its pattern to working precision,
    checked with the reference's own Gramians and Anderson–Moore direction: the full step's
    predicted decrease −⟨Π_S ∇J, D⟩ is negligible against J. (Without a stopping test on that
    decrement, the first gain, at γ = 1e-7 J_c/(m n), would take all 50 steps, each a line search
    of about 30 halvings accepted by rounding, and report polish_converged = False.)"""
    from reference.sparse_lqr import gradient, gramians, pattern_cg, stationarity_terms

    A, B, Q, R = cw_swarm_problem(12)
    B2 = np.eye(A.shape[0])
    gammas = relative_gammas(A, B, Q, R, B2, "discrete", [1e-7, 1e-3])
    path = rfswarm.sparse_lqr(A, B, Q, R, gammas)
    for g in path:
        assert g.polish_converged and g.polish_iterations < 10, (
            f"γ={g.gamma:.3g}: polish_converged {g.polish_converged} after {g.polish_iterations} steps"
        )
        F = np.asarray(g.F)
        S = F != 0
        P, L = gramians(A, B, Q, R, F, B2, "discrete")
        grad = S * gradient(A, B, R, F, P, L, "discrete")
        M, C = stationarity_terms(A, B, R, P, L, "discrete")
        D = pattern_cg(M, L, C, S, F) - F
        decrease = -float(np.sum(grad * D))
        assert decrease <= 1e-12 * g.J, (
            f"γ={g.gamma:.3g}: a full step would still gain {decrease:.3g} of J = {g.J:.6g}"
        )


@pytest.mark.parametrize("method", METHODS)
@for_both_times_with_draws(max_examples=15)
def test_converged_gains_are_stabilizing(method, time, data):
    A, B, Q, R, B2, desc = data.draw(problems(time))
    gammas = relative_gammas(A, B, Q, R, B2, time, [0.03, 0.3, 3.0])
    path = rfswarm.sparse_lqr(A, B, Q, R, gammas, B2=B2, time=time, max_iter=30, method=method)
    for g in path:
        mine = margin_of(A, B, np.asarray(g.F), time)
        assert abs(g.stability_margin - mine) <= 1e-8 * max(1.0, abs(mine)), (
            f"{desc} γ={g.gamma:.3g}"
        )
        if g.converged:
            assert mine > 0 and g.stability_margin > 0, (
                f"{desc} γ={g.gamma:.3g}: converged, margin {mine}"
            )
        if not mine > 0:  # never silently: no finite cost for a non-stabilizing gain
            assert not g.converged and not np.isfinite(g.J), f"{desc} γ={g.gamma:.3g}"


# ----------------------------------------------------------------------------------------------
# non-stabilizing inputs
# ----------------------------------------------------------------------------------------------


def test_error_classes():
    assert issubclass(rfswarm.NotStabilizingError, ValueError)
    assert issubclass(rfswarm.ConvergenceError, RuntimeError)


@pytest.mark.parametrize("time", TIMES)
def test_non_stabilizing_F0_is_refused(time):
    rng = np.random.default_rng(0)
    n, m = 5, 2
    M = rng.standard_normal((n, n))
    if time == "discrete":
        A = 1.2 * M / np.max(np.abs(np.linalg.eigvals(M)))
    else:
        A = M - (np.max(np.linalg.eigvals(M).real) - 0.3) * np.eye(n)
    B, Q, R = rng.standard_normal((n, m)), np.eye(n), np.eye(m)
    F0 = np.zeros((m, n))  # open loop: unstable
    with pytest.raises(rfswarm.NotStabilizingError, match="F0"):
        rfswarm.sparse_lqr(A, B, Q, R, [0.1], time=time, F0=F0)
    with pytest.raises(rfswarm.NotStabilizingError):
        rfswarm.lqr_cost(A, B, Q, R, F0, time=time)
    # just outside the stability boundary: F_c pushed until A − BF loses stability
    K = lqr_gain_ref(A, B, Q, R, time)
    t = 1.0
    while margin_of(A, B, t * K, time) > 0:
        t *= 0.9
    with pytest.raises(rfswarm.NotStabilizingError):
        rfswarm.sparse_lqr(A, B, Q, R, [0.1], time=time, F0=t * K)
    with pytest.raises(rfswarm.NotStabilizingError):
        rfswarm.lqr_cost(A, B, Q, R, t * K, time=time, gradient=True)


@pytest.mark.parametrize(
    "time, a",
    [("discrete", a) for a in (1.01, 1.5, 2.0, -2.0, 3.0, 10.0)]
    + [("continuous", a) for a in (1e-3, 0.5, 2.0)],
)
def test_lqr_cost_refuses_unstable_scalar_loop(time, a):
    """x⁺ = a x (or ẋ = a x) with F = 0: J is infinite, the call must raise, not return inf/NaN."""
    one = np.ones((1, 1))
    for gradient in (False, True):
        with pytest.raises(rfswarm.NotStabilizingError):
            rfswarm.lqr_cost(a * one, one, one, one, 0 * one, time=time, gradient=gradient)


def test_bad_sparse_lqr_arguments():
    A, B, Q, R, _ = random_problem(1, 4, 2, "discrete")
    with pytest.raises(ValueError, match="gammas"):
        rfswarm.sparse_lqr(A, B, Q, R, [0.1, -1.0])
    with pytest.raises(ValueError, match="gammas"):
        rfswarm.sparse_lqr(A, B, Q, R, [np.nan])
    with pytest.raises(ValueError, match="time"):
        rfswarm.sparse_lqr(A, B, Q, R, [0.1], time="hybrid")
    with pytest.raises(ValueError, match="penalty"):
        rfswarm.sparse_lqr(A, B, Q, R, [0.1], penalty="l0")
    with pytest.raises(ValueError, match="block"):
        rfswarm.sparse_lqr(A, B, Q, R, [0.1], block=(3, 4))  # does not tile 2×4
    with pytest.raises(ValueError, match="F0"):
        rfswarm.sparse_lqr(A, B, Q, R, [0.1], F0=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="rho"):
        rfswarm.sparse_lqr(A, B, Q, R, [0.1], rho=0.0)
    with pytest.raises(ValueError, match="B2"):
        rfswarm.sparse_lqr(A, B, Q, R, [0.1], B2=np.ones((3, 2)))
    with pytest.raises(ValueError, match="method"):
        rfswarm.sparse_lqr(A, B, Q, R, [0.1], method="lbfgs")
    with pytest.raises(ValueError, match="cardinality"):
        rfswarm.sparse_lqr(A, B, Q, R, [0.1], penalty="cardinality")  # Newton: ADMM only
    for bad in (0.0, -1e-3, np.nan, np.inf):
        with pytest.raises(ValueError, match="tol"):
            rfswarm.sparse_lqr(A, B, Q, R, [0.1], tol=bad)
    for bad in (
        0,
        2**70,
    ):  # beyond a Rust integer: a ValueError naming it, not pyo3's OverflowError
        with pytest.raises(ValueError, match="max_iter"):
            rfswarm.sparse_lqr(A, B, Q, R, [0.1], max_iter=bad)
    with pytest.raises(ValueError, match=r"(^|\W)F\W"):
        rfswarm.lqr_cost(A, B, Q, R, np.zeros((2, 3)))


# ----------------------------------------------------------------------------------------------
# discrete → continuous as dt → 0
# ----------------------------------------------------------------------------------------------

DTS = (0.03, 0.01, 0.003, 0.001)


def test_newton_discrete_converges_to_continuous():
    """The same limit by proximal Newton. The weighted ℓ1 is not convex, and at dt = 0.03–0.003
    the discrete path settles on a fixed point a few entries away from the continuous one (both
    optimal to 1e-7, also with tol = 1e-8); at dt = 0.001 the patterns agree and the gains and
    J differ by O(dt)."""
    A, B = mass_spring(5)
    Q, R, B2 = np.eye(10), 10 * np.eye(5), B
    gammas = np.array([1e-3, 1e-2, 1e-1])
    cont = rfswarm.sparse_lqr(A, B, Q, R, gammas, B2=B2, time="continuous")
    dt = 0.001
    Ad, Bd = zoh(A, B, dt)
    disc = rfswarm.sparse_lqr(Ad, Bd, Q * dt, R * dt, gammas * dt, B2=B2 * np.sqrt(dt))
    for k, (gd, gc) in enumerate(zip(disc, cont)):
        Fd, Fc = np.asarray(gd.F), np.asarray(gc.F)
        assert gd.converged and gc.converged, k
        assert np.array_equal(Fd != 0, Fc != 0), f"γ={gammas[k]}: pattern differs"
        assert np.linalg.norm(Fd - Fc) <= 10 * dt * np.linalg.norm(Fc), f"γ={gammas[k]}"
        assert abs(gd.J / dt - gc.J) <= 10 * dt * gc.J, f"γ={gammas[k]}: J {gd.J / dt} vs {gc.J}"


def test_discrete_converges_to_continuous():
    """ZOH discretization of (A_c, B_c) with Q_d = Q dt, R_d = R dt, B2_d = B2 √dt makes J_d ≈ dt J_c
    (so γ_d = γ dt, and ρ_d = ρ dt keeps ADMM's balance of J and the augmented term). Then the
    discrete LQR gain → the continuous one, J_d/dt → J_c, and at each γ the sparse gains have the
    continuous pattern for small dt with an error that is first order in dt: each step of ≈3.3× in
    dt must shrink the error by at least half that factor. (ADMM, whose path warm-starts through
    the same fixed points in both forms; for the proximal Newton path see the test below.)"""
    A, B = mass_spring(5)
    Q, R, B2 = np.eye(10), 10 * np.eye(5), B
    gammas = np.array([1e-3, 1e-2, 1e-1])
    K_c, _ = rfswarm.lqr(A, B, Q, R)
    cont = rfswarm.sparse_lqr(A, B, Q, R, gammas, B2=B2, time="continuous", method="admm")
    k_err, j_err, f_err = [], [], {k: [] for k in range(len(gammas))}
    for dt in DTS:
        Ad, Bd = zoh(A, B, dt)
        K_d, _ = rfswarm.dlqr(Ad, Bd, Q * dt, R * dt)
        k_err.append(np.linalg.norm(K_d - K_c) / np.linalg.norm(K_c))
        disc = rfswarm.sparse_lqr(
            Ad,
            Bd,
            Q * dt,
            R * dt,
            gammas * dt,
            B2=B2 * np.sqrt(dt),
            time="discrete",
            rho=100.0 * dt,
            method="admm",
        )
        j_err.append(abs(disc.J_c / dt - cont.J_c) / cont.J_c)
        for k, (gd, gc) in enumerate(zip(disc, cont)):
            Fd, Fc = np.asarray(gd.F), np.asarray(gc.F)
            if dt <= 0.01:
                assert np.array_equal(Fd != 0, Fc != 0), (
                    f"dt={dt} γ={gammas[k]}: pattern differs from continuous time"
                )
            f_err[k].append(np.linalg.norm(Fd - Fc) / np.linalg.norm(Fc))
    ratios = [a / b for a, b in zip(DTS, DTS[1:])]

    def first_order(errs, what):
        for (e0, e1), r in zip(zip(errs, errs[1:]), ratios):
            assert e1 * r / 2 <= e0, f"{what}: errors {errs} over dt {DTS} are not first order"

    first_order(k_err, "LQR gain")
    first_order(j_err, "J_c")
    assert k_err[-1] < 2e-3 and j_err[-1] < 2e-3, (k_err, j_err)
    for k in f_err:
        # the patterns agree from dt = 0.01 on; compare the gains on those steps
        first_order(f_err[k][1:], f"sparse gain at γ = {gammas[k]}")
        assert f_err[k][-1] < 1e-2, (
            f"γ = {gammas[k]}: relative gain error {f_err[k][-1]} at dt = {DTS[-1]}"
        )
