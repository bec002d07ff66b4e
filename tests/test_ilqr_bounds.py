"""Thrust-limited iLQR: the box-QP backward pass (projected Newton) and its KKT conditions."""

import numpy as np
import pytest

import rfswarm
from rfswarm import scenarios


def _small(n_agents=2, duration=300.0):
    return scenarios.star_formation(n_agents=n_agents, duration=duration, dt=10.0, seed=3)


def test_bound_is_respected_and_formation_reached():
    p = scenarios.star_formation()
    s = rfswarm.rfs_ilqr(p, u_max=3e-4)
    assert s.converged
    assert np.abs(s.U).max() <= 3e-4 * (1 + 1e-12)
    X = s.X[-1].reshape(p.n_agents, 6)[:, :3]
    assert rfswarm.ospa(X, p.desired_means(p.horizon)[:, :3], c=10.0, p=2.0)["ospa"] < 0.2


def test_bound_that_never_binds_gives_the_unbounded_solution():
    p = _small()
    free = rfswarm.rfs_ilqr(p)
    loose = rfswarm.rfs_ilqr(p, u_max=10 * np.abs(free.U).max())
    # same iterates; the box QP refines its Newton step iteratively, so equal to rounding level
    assert loose.iterations == free.iterations
    assert np.linalg.norm(loose.U - free.U) <= 1e-10 * np.linalg.norm(free.U)
    assert np.linalg.norm(loose.K - free.K) <= 1e-10 * np.linalg.norm(free.K)


def test_kkt_conditions_of_the_bounded_problem():
    p = _small()
    free = rfswarm.rfs_ilqr(p)
    umax = 0.4 * np.abs(free.U).max()
    s = rfswarm.rfs_ilqr(p, u_max=umax, tol_cost=1e-12, tol_grad=1e-10, max_iter=300)
    J, _, G = p.cost(s.U)
    _, _, G0 = p.cost(np.zeros_like(s.U))
    scale = np.abs(G0).max()
    at_hi = s.U >= umax * (1 - 1e-9)
    at_lo = s.U <= -umax * (1 - 1e-9)
    inside = ~(at_hi | at_lo)
    assert at_hi.any() or at_lo.any(), "the bound should bind in this test"
    # stationarity on the free components, sign conditions (multipliers >= 0) on the active ones
    assert np.abs(G[inside]).max() <= 1e-4 * scale
    assert (G[at_hi] <= 1e-4 * scale).all()
    assert (G[at_lo] >= -1e-4 * scale).all()
    # and the bounded optimum costs more than the unbounded one
    assert J >= free.cost_history[-1] * (1 - 1e-12)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_bound_is_refused(bad):
    with pytest.raises(ValueError, match="u_max"):
        rfswarm.rfs_ilqr(_small(), u_max=bad)
