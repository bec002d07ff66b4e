"""iLQR for RFS control (``rfswarm.rfs_ilqr``, ``RfsControlProblem.cost``) against the NumPy
references of ``tests/reference/ilqr.py``:

* l2_weight = 0: the cost is exactly quadratic in the means, and iLQR must land on the exact
  finite-horizon LQ-tracking optimum (backward Riccati with affine terms);
* the full RFS cost: monotone cost history, vanishing adjoint gradient at convergence, adjoint
  gradient = finite differences = NumPy adjoint, and the same iterates, controls and gains as the
  step-for-step NumPy iLQR from the same start;
* the paper's 12-agent star converges into formation, and the policy replays the nominal;
* α = 0 (pure L2²) stalls from far away; α > 0 gets there;
* bad input raises ValueError naming the argument.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

import rfswarm
from reference.ilqr import cost_gradient_ref, ilqr_ref, lq_tracking_ref, ref_problem
from rfswarm import GaussianMixture, RfsControlProblem, cw_discrete, scenarios
from rfswarm.control import assignment_warm_start

N_MEAN_MOTION = scenarios.PAPER_MEAN_MOTION


def rel(a, b):
    """Norm-relative difference ‖a − b‖ / ‖b‖."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _spd(rng, d, lo, hi):
    """A random SPD d×d matrix with eigenvalues in [lo, hi]."""
    Qm, _ = np.linalg.qr(rng.standard_normal((d, d)))
    return (Qm * rng.uniform(lo, hi, d)) @ Qm.T


def random_problem(
    seed,
    N=2,
    J=3,
    T=12,
    *,
    alpha=1.0,
    l2_weight=1.0,
    covariance="fixed",
    terminal_weight=2.0,
    dt=10.0,
):
    """A small RFS control problem with unequal weights, non-diagonal covariances (different per
    component), J ≠ N desired components moving slowly, and a non-diagonal R."""
    rng = np.random.default_rng(seed)
    A, B = cw_discrete(N_MEAN_MOTION, dt)

    def covs(n):
        out = np.zeros((n, 6, 6))
        for i in range(n):
            out[i, :3, :3] = _spd(rng, 3, 0.5**2, 1.5**2)
            out[i, 3:, 3:] = _spd(rng, 3, 0.005**2, 0.02**2)
        return out

    m0 = np.zeros((N, 6))
    m0[:, :3] = rng.uniform(-1.5, 1.5, (N, 3))
    m0[:, 3:] = rng.uniform(-1e-3, 1e-3, (N, 3))
    initial = GaussianMixture(rng.uniform(0.5, 1.5, N), m0, covs(N))
    gw, gP = rng.uniform(0.5, 1.5, J), covs(J)
    g0 = np.zeros((J, 6))
    g0[:, :3] = rng.uniform(-3.0, 3.0, (J, 3))
    vel = rng.uniform(-2e-3, 2e-3, (J, 3))
    desired = []
    for k in range(T + 1):
        gm = g0.copy()
        gm[:, :3] += vel * k * dt
        gm[:, 3:] = vel
        desired.append(GaussianMixture(gw, gm, gP))
    R = 1e9 * _spd(rng, 3, 0.5, 2.0)
    Q = np.diag([1e-3] * 3 + [1e-8] * 3) if covariance == "propagate" else None
    return RfsControlProblem(
        A,
        B,
        R,
        initial,
        desired,
        alpha=alpha,
        Q=Q,
        covariance=covariance,
        terminal_weight=terminal_weight,
        dt=dt,
        l2_weight=l2_weight,
    )


def star(n_agents, duration, dt=10.0, **kw):
    return scenarios.star_formation(n_agents=n_agents, duration=duration, dt=dt, **kw)


def lq_variant(problem):
    """The same problem with l2_weight = 0 (exactly quadratic cost)."""
    p = problem.with_initial(problem.initial)
    p.l2_weight = 0.0
    return p


LQ_CASES = {
    "star3_fixed": lambda: lq_variant(star(3, 200)),
    "star2_propagate": lambda: lq_variant(
        star(2, 150, covariance="propagate", process_noise=np.diag([1e-3] * 3 + [1e-8] * 3))
    ),
    "random_N3_J2": lambda: random_problem(3, N=3, J=2, T=15, l2_weight=0.0, alpha=0.7),
    "random_N2_J4_propagate": lambda: random_problem(
        4, N=2, J=4, T=10, l2_weight=0.0, alpha=2.0, covariance="propagate", terminal_weight=4.0
    ),
}


def _feedforward_abs(sol):
    """``d_k = ū_k + k_k − K_k x̄_k``: the affine term of the policy written as u = K_k x + d_k."""
    return sol.U + sol.k - np.einsum("kij,kj->ki", sol.K, sol.X[:-1])


# ----------------------------------------------------------------------------------------------
# l2_weight = 0: the exact LQ tracking optimum
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", sorted(LQ_CASES))
def test_lq_tracking_exact_newton_step(case):
    """Without regularization (μ₀ = 0) the first iLQR step on a quadratic cost is the exact
    Newton step: one accepted step reaches the LQ optimum, the second backward pass has a zero
    feedforward and stops. U, X, K and the affine term equal the Riccati reference."""
    p = LQ_CASES[case]()
    ref = lq_tracking_ref(ref_problem(p))
    sol = rfswarm.rfs_ilqr(p, warm_start="zero", mu0=0.0)
    assert sol.converged
    assert sol.iterations <= 2
    assert rel(sol.U, ref["U"]) <= 1e-8
    assert rel(sol.X, ref["X"]) <= 1e-8
    assert rel(sol.K, ref["K"]) <= 1e-8
    # d_k can cancel to ~0 (symmetric targets pull every agent to their centroid): measure it
    # against the terms it is made of
    scale = np.linalg.norm(ref["U"]) + np.linalg.norm(
        np.einsum("kij,kj->ki", ref["K"], ref["X"][:-1])
    )
    assert np.linalg.norm(_feedforward_abs(sol) - ref["d"]) <= 1e-8 * scale
    assert abs(sol.cost - ref["J"]) <= 1e-10 * abs(ref["J"])
    # the reported cost is the cost of the reported controls
    J, X, _ = p.cost(sol.U)
    assert abs(J - sol.cost) <= 1e-12 * abs(J)
    assert rel(X, sol.X) <= 1e-14


@pytest.mark.parametrize("case", sorted(LQ_CASES))
def test_lq_tracking_reference_is_stationary(case):
    """The oracle itself: the adjoint gradient of the Rust cost vanishes at the Riccati optimum
    (relative to the gradient at U = 0) and the Rust cost equals the reference's optimal cost."""
    p = LQ_CASES[case]()
    ref = lq_tracking_ref(ref_problem(p))
    J, X, G = p.cost(ref["U"])
    _, _, G0 = p.cost(np.zeros_like(ref["U"]))
    assert rel(X, ref["X"]) <= 1e-14
    assert abs(J - ref["J"]) <= 1e-10 * abs(ref["J"])
    assert np.linalg.norm(G) <= 1e-9 * np.linalg.norm(G0)


@pytest.mark.parametrize("case", sorted(LQ_CASES))
def test_lq_tracking_default_settings_converge_in_few_iterations(case):
    """With the default settings (μ₀ = 1) iLQR from zero controls converges in at most 3
    iterations to the LQ optimum: controls and states to 1e-8."""
    p = LQ_CASES[case]()
    ref = lq_tracking_ref(ref_problem(p))
    sol = rfswarm.rfs_ilqr(p, warm_start="zero")
    assert sol.converged
    assert sol.iterations <= 3, f"{sol.iterations} iterations, cost history {sol.cost_history}"
    assert rel(sol.U, ref["U"]) <= 1e-8
    assert rel(sol.X, ref["X"]) <= 1e-8


@pytest.mark.parametrize("case", sorted(LQ_CASES))
def test_lq_tracking_default_settings_gains(case):
    """For a quadratic cost the Riccati gains do not depend on the trajectory, so whatever the
    final iterate, the returned gains of a converged solve are the LQ gains (to 1e-8)."""
    p = LQ_CASES[case]()
    ref = lq_tracking_ref(ref_problem(p))
    sol = rfswarm.rfs_ilqr(p, warm_start="zero")
    assert sol.converged
    assert rel(sol.K, ref["K"]) <= 1e-8, f"final mu = {sol.mu}"


# ----------------------------------------------------------------------------------------------
# The full RFS cost
# ----------------------------------------------------------------------------------------------

FULL_CASES = {
    "star2_T20": lambda: star(2, 200),
    "star3_T30": lambda: star(3, 300),
    "star3_T15_propagate": lambda: star(
        3, 150, covariance="propagate", process_noise=np.diag([1e-3] * 3 + [1e-8] * 3)
    ),
    "random_N2_J3_T12": lambda: random_problem(7, N=2, J=3, T=12),
    "random_N3_J3_T10_propagate": lambda: random_problem(
        8, N=3, J=3, T=10, covariance="propagate", alpha=0.5
    ),
}


@pytest.mark.parametrize("warm_start", ["zero", "assignment"])
@pytest.mark.parametrize("case", sorted(FULL_CASES))
def test_cost_history_nonincreasing_and_consistent(case, warm_start):
    p = FULL_CASES[case]()
    # From a zero warm start the 3-agent star first crawls along the flat L2² landscape and needs
    # ~100 iterations (97 or 106, depending on the last bits of the exponentials), right at the
    # default cap; this test is about monotone decrease and consistency, so it allows 300.
    sol = rfswarm.rfs_ilqr(p, warm_start=warm_start, max_iter=300)
    h = np.asarray(sol.cost_history)
    assert sol.converged, (sol.iterations, h[-5:])
    assert h.ndim == 1 and 1 <= len(h) <= sol.iterations + 1
    assert np.all(np.isfinite(h))
    assert np.all(np.diff(h) <= 0.0), h
    # the last entry is the cost of the returned controls, whose rollout is the returned X
    J, X, _ = p.cost(sol.U)
    assert abs(J - h[-1]) <= 1e-12 * abs(J)
    assert rel(X, sol.X) <= 1e-14
    T, N = p.horizon, p.n_agents
    assert sol.X.shape == (T + 1, N * 6) and sol.U.shape == (T, N * 3)
    assert sol.K.shape == (T, N * 3, N * 6) and sol.k.shape == (T, N * 3)


@pytest.mark.parametrize("case", sorted(FULL_CASES))
def test_gradient_vanishes_at_convergence(case):
    """Solved to tight tolerances, the adjoint gradient at the solution is negligible next to the
    gradient at U = 0."""
    p = FULL_CASES[case]()
    sol = rfswarm.rfs_ilqr(p, tol_cost=1e-13, tol_grad=1e-10)
    assert sol.converged
    _, _, G = p.cost(sol.U)
    _, _, G0 = p.cost(np.zeros_like(sol.U))
    assert np.linalg.norm(G) <= 1e-6 * np.linalg.norm(G0)


@pytest.mark.parametrize("case", sorted(FULL_CASES))
def test_cost_gradient_matches_numpy_adjoint_and_finite_differences(case):
    p = FULL_CASES[case]()
    rp = ref_problem(p)
    rng = np.random.default_rng(11)
    shape = (p.horizon, p.n_agents * p.nu)
    Us = [np.zeros(shape), 3e-4 * rng.standard_normal(shape)]
    for U in Us:
        J, X, G = p.cost(U)
        Jr, Xr, Gr = cost_gradient_ref(rp, U)
        assert abs(J - Jr) <= 1e-12 * abs(Jr)
        assert rel(X, Xr) <= 1e-14
        assert rel(G, Gr) <= 1e-10
        # central differences along random unit directions; h balances truncation (h²) and
        # rounding (ε J / h) for controls of size 1e-4..1e-3
        h = 1e-7
        for _ in range(3):
            d = rng.standard_normal(shape)
            d /= np.linalg.norm(d)
            fd = (p.cost(U + h * d)[0] - p.cost(U - h * d)[0]) / (2 * h)
            assert abs(fd - np.sum(G * d)) <= 1e-6 * np.linalg.norm(G)


REF_CASES = {
    # (problem, U0 builder)
    "star2_T20_zero": (lambda: star(2, 200), "zero"),
    "star3_T30_assignment": (lambda: star(3, 300), "assignment"),
    "star3_T15_propagate_assignment": (FULL_CASES["star3_T15_propagate"], "assignment"),
    "random_N2_J3_T12_zero": (FULL_CASES["random_N2_J3_T12"], "zero"),
}


def _u0(p, how):
    return np.zeros((p.horizon, p.n_agents * p.nu)) if how == "zero" else assignment_warm_start(p)


@pytest.mark.parametrize("case", sorted(REF_CASES))
def test_matches_numpy_reference_ilqr(case):
    """Same algorithm, same start, same options: same iterations, cost history, controls, gains."""
    make, how = REF_CASES[case]
    p = make()
    U0 = _u0(p, how)
    sol = rfswarm.rfs_ilqr(p, U0=U0)
    ref = ilqr_ref(ref_problem(p), U0)
    assert sol.converged and ref["converged"]
    assert sol.iterations == ref["iterations"]
    assert len(sol.cost_history) == len(ref["cost_history"])
    assert np.max(np.abs(sol.cost_history - ref["cost_history"])) <= 1e-6 * abs(
        ref["cost_history"][-1]
    )
    assert rel(sol.U, ref["U"]) <= 1e-6
    assert rel(sol.X, ref["X"]) <= 1e-6
    assert rel(sol.K, ref["K"]) <= 1e-6
    assert sol.mu == pytest.approx(ref["mu"], rel=1e-12, abs=0.0)


@pytest.mark.parametrize("max_iter", [1, 2, 4])
def test_matches_numpy_reference_iterate_by_iterate(max_iter):
    """Stopped after 1, 2, 4 iterations, far from convergence (every line-search and μ decision
    matters), the Rust and NumPy iterates agree to rounding."""
    p = star(2, 200)
    U0 = np.zeros((p.horizon, p.n_agents * p.nu))
    sol = rfswarm.rfs_ilqr(p, U0=U0, max_iter=max_iter)
    ref = ilqr_ref(ref_problem(p), U0, max_iter=max_iter)
    assert sol.iterations == ref["iterations"] == max_iter
    assert not sol.converged and not ref["converged"]
    assert len(sol.cost_history) == len(ref["cost_history"]) == max_iter + 1
    assert np.max(np.abs(sol.cost_history - ref["cost_history"])) <= 1e-10 * abs(
        ref["cost_history"][0]
    )
    assert rel(sol.U, ref["U"]) <= 1e-9
    assert rel(sol.K, ref["K"]) <= 1e-9
    assert rel(sol.k, ref["k"]) <= 1e-9
    assert sol.mu == pytest.approx(ref["mu"], rel=1e-12, abs=0.0)


# ----------------------------------------------------------------------------------------------
# The paper's 12-agent star
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def star12():
    p = scenarios.star_formation()
    return p, rfswarm.rfs_ilqr(p)


def test_star12_converges_into_formation(star12):
    p, sol = star12
    assert p.n_agents == 12 and p.horizon == 240
    assert sol.converged
    assert np.all(np.diff(sol.cost_history) <= 0.0)
    N = p.n_agents
    pos = sol.X[-1].reshape(N, 6)[:, :3]
    des = p.desired[-1].means[:, :3]
    assert rfswarm.ospa(pos, des, c=10, p=2)["ospa"] < 0.2
    # it starts out of formation (the test would be vacuous otherwise)
    assert (
        rfswarm.ospa(sol.X[0].reshape(N, 6)[:, :3], p.desired[0].means[:, :3], c=10, p=2)["ospa"]
        > 1.0
    )
    _, _, G = p.cost(sol.U)
    _, _, G0 = p.cost(np.zeros_like(sol.U))
    assert np.linalg.norm(G) <= 1e-3 * np.linalg.norm(G0)


def test_star12_simulate_policy_reproduces_nominal(star12):
    p, sol = star12
    X, U = rfswarm.simulate_policy(p, sol)
    assert X.shape == sol.X.shape and U.shape == sol.U.shape
    assert np.max(np.abs(X - sol.X)) <= 1e-9 * np.max(np.abs(sol.X))
    assert np.max(np.abs(U - sol.U)) <= 1e-9 * np.max(np.abs(sol.U))
    # and the feedback acts: from a perturbed start the closed loop differs from the nominal but
    # still ends in formation
    N = p.n_agents
    x0 = sol.X[0] + np.tile([0.05, -0.05, 0.05, 0.0, 0.0, 0.0], N)
    Xp, _ = rfswarm.simulate_policy(p, sol, x0)
    assert np.max(np.abs(Xp[-1] - sol.X[-1])) < 0.05
    assert (
        rfswarm.ospa(Xp[-1].reshape(N, 6)[:, :3], p.desired[-1].means[:, :3], c=10, p=2)["ospa"]
        < 0.2
    )


# ----------------------------------------------------------------------------------------------
# α = 0 stalls, α > 0 gets there
# ----------------------------------------------------------------------------------------------


def far_target_problem(alpha, distance=20.0, sigma=1.0, T=60, dt=10.0):
    """One agent at rest ``distance`` m along-track of a 1-component target at the chief (an
    equilibrium of CW dynamics: without control it stays put), σ = ``sigma`` m."""
    A, B = cw_discrete(N_MEAN_MOTION, dt)
    P = np.diag([sigma**2] * 3 + [0.01**2] * 3)
    m0 = np.array([[0.0, distance, 0.0, 0.0, 0.0, 0.0]])
    initial = GaussianMixture(np.ones(1), m0, P[None])
    desired = [GaussianMixture(np.ones(1), np.zeros((1, 6)), P[None])] * (T + 1)
    return RfsControlProblem(A, B, 1e9 * np.eye(3), initial, desired, alpha=alpha, dt=dt)


def test_pure_l2_stalls_far_from_target_and_quadratic_term_fixes_it():
    p0, p1 = far_target_problem(0.0), far_target_problem(1.0)
    s0 = rfswarm.rfs_ilqr(p0, warm_start="zero")
    s1 = rfswarm.rfs_ilqr(p1, warm_start="zero")
    d0 = np.linalg.norm(s0.X[:, :3], axis=1)
    d1 = np.linalg.norm(s1.X[:, :3], axis=1)
    # α = 0: the L2² gradient of Gaussians 20σ apart underflows; nothing moves
    h0 = s0.cost_history
    assert abs(h0[-1] - h0[0]) <= 1e-9 * abs(h0[0])
    assert d0.min() > 19.9
    # ... and the gradient at rest is negligible next to the α = 1 one
    _, _, g0 = p0.cost(np.zeros((p0.horizon, 3)))
    _, _, g1 = p1.cost(np.zeros((p1.horizon, 3)))
    assert np.linalg.norm(g0) <= 1e-12 * np.linalg.norm(g1)
    # α = 1: the quadratic term pulls the agent onto the target
    assert s1.converged
    assert s1.cost_history[-1] < 0.9 * s1.cost_history[0]
    assert d1[-1] < 0.1


# ----------------------------------------------------------------------------------------------
# Bad input
# ----------------------------------------------------------------------------------------------


def names_arg(msg, name):
    """``name`` occurs in ``msg`` as a word (case-insensitive: ``U0`` / ``u0``)."""
    return (
        re.search(rf"(?<![A-Za-z0-9_]){re.escape(name)}(?![A-Za-z0-9_])", msg, re.IGNORECASE)
        is not None
    )


def raises_naming(name, fun, *args, **kwargs):
    with pytest.raises(ValueError) as info:
        fun(*args, **kwargs)
    assert names_arg(str(info.value), name), f"message {str(info.value)!r} does not name {name!r}"


@pytest.fixture
def small():
    return star(2, 50)


@pytest.mark.parametrize("warm_start", ["zero", "assignment"])
@pytest.mark.parametrize("bad", ["negative_diagonal", "indefinite", "nonsymmetric", "zero", "nan"])
def test_non_spd_R(small, bad, warm_start):
    R = small.R.copy()
    if bad == "negative_diagonal":
        R[0, 0] = -R[0, 0]
    elif bad == "indefinite":
        R[0, 1] = R[1, 0] = 2.0 * R[0, 0]
    elif bad == "nonsymmetric":
        R[0, 1] = 0.5 * R[0, 0]
    elif bad == "zero":
        R[:] = 0.0
    else:
        R[1, 1] = np.nan

    def run():
        p = RfsControlProblem(small.A, small.B, R, small.initial, small.desired)
        return rfswarm.rfs_ilqr(p, warm_start=warm_start)

    raises_naming("R", run)


def test_non_spd_R_in_cost(small):
    R = small.R.copy()
    R[0, 0] = -1.0

    def run():
        p = RfsControlProblem(small.A, small.B, R, small.initial, small.desired)
        return p.cost(np.zeros((small.horizon, 6)))

    raises_naming("R", run)


@pytest.mark.parametrize("shape", [(4, 6), (6, 6), (5, 5), (5, 7), (30,), (5, 6, 1), (0, 6)])
def test_U0_wrong_shape(small, shape):
    assert small.horizon == 5
    raises_naming("U0", rfswarm.rfs_ilqr, small, U0=np.zeros(shape))


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_U0_not_finite(small, value):
    U0 = np.zeros((5, 6))
    U0[2, 3] = value
    raises_naming("U0", rfswarm.rfs_ilqr, small, U0=U0)


@pytest.mark.parametrize("bad", [0, -3, 2**70])
def test_bad_max_iter(small, bad):
    """Out of range (2**70 is beyond a Rust integer): a ValueError naming it, not pyo3's OverflowError."""
    raises_naming("max_iter", rfswarm.rfs_ilqr, small, max_iter=bad)


@pytest.mark.parametrize("bad", [(4, 6), (5, 5)])
def test_cost_U_wrong_shape(small, bad):
    raises_naming("U", small.cost, np.zeros(bad))


def test_cost_U_not_finite(small):
    U = np.zeros((5, 6))
    U[0, 0] = np.nan
    raises_naming("U", small.cost, U)


def _cut(g, d):
    return GaussianMixture(g.weights, g.means[:, :d], g.covs[:, :d, :d])


@pytest.mark.parametrize("warm_start", ["zero", "assignment"])
@pytest.mark.parametrize("which", ["all", "one"])
def test_desired_wrong_dimension(small, which, warm_start):
    """Desired mixtures of dimension 3 for a 6-state swarm: all of them, or one of them."""
    des = (
        [_cut(g, 3) for g in small.desired]
        if which == "all"
        else [(_cut(g, 3) if k == 2 else g) for k, g in enumerate(small.desired)]
    )

    def run():
        p = RfsControlProblem(small.A, small.B, small.R, small.initial, des)
        return rfswarm.rfs_ilqr(p, warm_start=warm_start)

    raises_naming("desired", run)


def test_desired_wrong_dimension_in_cost(small):
    des = [_cut(g, 3) for g in small.desired]

    def run():
        p = RfsControlProblem(small.A, small.B, small.R, small.initial, des)
        return p.cost(np.zeros((small.horizon, 6)))

    raises_naming("desired", run)
