"""The structured RFS control solver (``rfs_ilqr(method="sparse")``) against the dense iLQR:

* with ``tol = 0`` the structured problem's cost and adjoint gradient equal the dense core's, and
  its Hessian–vector products equal finite differences of that gradient;
* the solver converges to the dense iLQR's cost (1e-6 relative) at N = 12 and N = 48, with a
  monotone cost history and a vanishing gradient;
* thrust limits hold and match the dense bounded solve; LQ problems (l2_weight = 0) are solved
  to the exact LQ optimum;
* progress lines arrive; bad input raises errors naming the argument.
"""

from __future__ import annotations

import numpy as np
import pytest

import rfswarm
from rfswarm import scenarios
from test_ilqr import FULL_CASES, LQ_CASES, random_problem, rel, star


def _rel_cost(a, b):
    return abs(a - b) / abs(b)


@pytest.mark.parametrize("case", ["random_N3_J2", "random_N2_J4_propagate", "star3_fixed"])
def test_lq_cases_reach_the_lq_optimum(case):
    """An exactly quadratic cost: the structured solver lands on the dense solver's optimum (the
    dense iLQR solves an LQ problem exactly in one Newton step)."""
    p = LQ_CASES[case]()
    dense = rfswarm.rfs_ilqr(p, method="dense", warm_start="zero", tol_cost=1e-14, tol_grad=1e-12)
    sparse = rfswarm.rfs_ilqr(
        p, method="sparse", warm_start="zero", tol=0.0, tol_cost=1e-14, tol_grad=1e-12
    )
    assert sparse.method == "sparse" and sparse.K is None and sparse.k is None
    assert _rel_cost(sparse.cost, dense.cost) <= 1e-10
    assert rel(sparse.U, dense.U) <= 1e-6


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cost_and_gradient_equal_the_dense_core(seed):
    """tol = 0 keeps every pair: the structured problem is the same function of the controls."""
    p = random_problem(seed, N=4, J=3, T=8)
    rng = np.random.default_rng(seed)
    U = rng.normal(0, 3e-5, (p.horizon, p.n_agents * p.nu))
    J_dense, _, G_dense = p.cost(U)
    J_s, G_s = p._structured_core(0.0).cost(U)
    assert _rel_cost(J_s, J_dense) <= 1e-11
    assert rel(G_s, G_dense) <= 1e-9


@pytest.mark.parametrize("seed", [0, 1])
def test_hessian_vector_matches_finite_differences(seed):
    p = random_problem(seed, N=3, J=2, T=6, covariance="propagate")
    rng = np.random.default_rng(10 + seed)
    U = rng.normal(0, 3e-5, (p.horizon, p.n_agents * p.nu))
    v = rng.normal(0, 1.0, U.shape)
    core = p._structured_core(0.0)
    hv = core.hessian_vector(U, v)
    h = 1e-7 * np.abs(U).max() / np.abs(v).max()
    fd = (core.cost(U + h * v)[1] - core.cost(U - h * v)[1]) / (2 * h)
    assert rel(hv, fd) <= 1e-5


@pytest.fixture(scope="module")
def star12_both():
    p = star(12, 2400)
    return p, rfswarm.rfs_ilqr(p, method="dense"), rfswarm.rfs_ilqr(p, method="sparse")


def test_star12_same_converged_cost_as_dense(star12_both):
    p, dense, sparse = star12_both
    assert dense.converged and sparse.converged
    assert _rel_cost(sparse.cost, dense.cost) <= 1e-6
    # the same local minimum: the final positions agree to well below the formation's spacing
    d = np.abs(sparse.X[-1] - dense.X[-1]).reshape(-1, 6)[:, :3].max()
    assert d < 1e-2


def test_star12_monotone_and_stationary(star12_both):
    p, _, sparse = star12_both
    h = sparse.cost_history
    assert np.all(np.diff(h) <= 1e-12 * np.abs(h[:-1]))
    _, _, G = p.cost(sparse.U)
    _, _, G0 = p.cost(np.zeros_like(sparse.U))
    assert np.linalg.norm(G) <= 1e-4 * np.linalg.norm(G0)
    assert sparse.grad_norm <= 1e-4 * np.linalg.norm(G0)


def test_ring48_same_converged_cost_as_dense():
    """N = 48 on the ring formation over 20 minutes (the dense iLQR's cost grows as N³ per step)."""
    p = scenarios.ring_formation(48, duration=1200.0)
    dense = rfswarm.rfs_ilqr(p, method="dense")
    sparse = rfswarm.rfs_ilqr(p, method="sparse")
    assert dense.converged and sparse.converged
    assert _rel_cost(sparse.cost, dense.cost) <= 1e-6


def test_bounded_controls_respect_u_max_and_match_dense():
    p = star(6, 1200)
    dense0 = rfswarm.rfs_ilqr(p, method="dense")
    umax = 0.6 * np.abs(dense0.U).max()
    dense = rfswarm.rfs_ilqr(p, method="dense", u_max=umax)
    sparse = rfswarm.rfs_ilqr(p, method="sparse", u_max=umax)
    assert np.abs(sparse.U).max() <= umax * (1 + 1e-12)
    assert (np.abs(sparse.U) >= umax * (1 - 1e-9)).any()
    assert _rel_cost(sparse.cost, dense.cost) <= 1e-5


def test_progress_lines():
    p = random_problem(0, N=3, J=3, T=10)
    lines = []
    sol = rfswarm.rfs_ilqr(p, method="sparse", progress=lines.append)
    assert sol.iterations >= 1
    assert any("iLQR (sparse) iteration 1:" in s for s in lines)
    assert all("cost" in s and "|grad|" in s and " s" in s for s in lines)


def test_auto_picks_by_size():
    small = random_problem(0, N=3, J=3, T=5)
    assert rfswarm.rfs_ilqr(small, max_iter=2).method == "dense"
    big = scenarios.ring_formation(rfswarm.control.AUTO_DENSE_MAX_AGENTS + 1, duration=50.0)
    assert rfswarm.rfs_ilqr(big, max_iter=2).method == "sparse"


def test_policy_without_gains_is_refused():
    p = random_problem(0, N=2, J=2, T=5)
    sol = rfswarm.rfs_ilqr(p, method="sparse", max_iter=3)
    with pytest.raises(ValueError, match="policy: this solution has no feedback gains"):
        sol.policy(0, p.initial.means.reshape(-1))


@pytest.mark.parametrize(
    "kw, exc, match",
    [
        ({"method": "newton"}, ValueError, "method"),
        ({"method": "sparse", "tol": -1.0}, ValueError, "tol"),
        ({"method": "sparse", "tol": float("nan")}, ValueError, "tol"),
        ({"method": "sparse", "max_cg": 0}, ValueError, "max_cg"),
        ({"method": "sparse", "progress": 3}, TypeError, "progress"),
        ({"method": "sparse", "u_max": -1.0}, ValueError, "u_max"),
        ({"method": "sparse", "U0": np.zeros((2, 2))}, ValueError, "U0"),
        ({"method": "sparse", "U0": np.full((5, 6), np.nan)}, ValueError, "U0"),
    ],
)
def test_bad_input(kw, exc, match):
    p = random_problem(0, N=2, J=2, T=5)
    with pytest.raises(exc, match=match):
        rfswarm.rfs_ilqr(p, **kw)


def test_progress_exception_propagates():
    p = random_problem(0, N=2, J=2, T=5)

    def boom(line):
        raise RuntimeError("stop here")

    with pytest.raises(RuntimeError, match="stop here"):
        rfswarm.rfs_ilqr(p, method="sparse", progress=boom)


@pytest.mark.parametrize("case", sorted(FULL_CASES))
def test_full_cases_converge_to_a_stationary_point(case):
    """The random problems with unequal covariances (per-pair factorizations in the truncated
    cost): a monotone cost history and a vanishing gradient. These problems are nonconvex and
    the two methods take different paths (a trust region against iLQR's regularized steps and
    line search), so they may stop in different local minima: only stationarity is checked."""
    p = FULL_CASES[case]()
    sparse = rfswarm.rfs_ilqr(p, method="sparse", tol_cost=1e-12, tol_grad=1e-10)
    assert sparse.converged
    h = sparse.cost_history
    assert np.all(np.diff(h) <= 1e-12 * np.abs(h[:-1]))
    _, _, G = p.cost(sparse.U)
    _, _, G0 = p.cost(np.zeros_like(sparse.U))
    assert np.linalg.norm(G) <= 1e-6 * np.linalg.norm(G0)


def _greedy_scan(cost):
    """The one-at-a-time greedy: scan the entries by increasing cost."""
    nr, nc = cost.shape
    out = -np.ones(nr, dtype=int)
    used_r, used_c = set(), set()
    for flat in np.argsort(cost, axis=None, kind="stable"):
        i, j = divmod(int(flat), nc)
        if i in used_r or j in used_c:
            continue
        out[i] = j
        used_r.add(i)
        used_c.add(j)
    return out


@pytest.mark.parametrize("shape", [(1, 1), (5, 5), (7, 3), (3, 7), (40, 40), (200, 150)])
def test_greedy_assignment_equals_the_sorted_scan(shape):
    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    cost = rng.random(shape)
    assert np.array_equal(rfswarm.control.greedy_assignment(cost), _greedy_scan(cost))
