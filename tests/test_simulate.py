"""The shared simulator and the core's per-agent kernels against NumPy.

``propagate_agents`` is ``(I_N ⊗ A) x + (I_N ⊗ B) u``; ``agent_controls`` is the swarm law
``ū − F (x − x̄)`` (the per-agent reading is tested in test_pipeline.py); :func:`rfswarm.simulate.fly`
is the loop of both with additive noise. Also: the iLQR problem is prepared in the core once and
rebuilt when an attribute it depends on is replaced, and it pickles without its derived data.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import rfswarm
from rfswarm import scenarios
from rfswarm.simulate import agent_controls, fly, step_agents

_val = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)


@st.composite
def swarms(draw):
    """(A (nx, nx), B (nx, nu), x (N·nx), u (N·nu)) of random sizes."""
    nx, nu, n = draw(st.integers(1, 6)), draw(st.integers(1, 3)), draw(st.integers(1, 7))
    a = draw(hnp.arrays(np.float64, (nx, nx), elements=_val))
    b = draw(hnp.arrays(np.float64, (nx, nu), elements=_val))
    x = draw(hnp.arrays(np.float64, (n * nx,), elements=_val))
    u = draw(hnp.arrays(np.float64, (n * nu,), elements=_val))
    return a, b, x, u


@settings(max_examples=200, deadline=None)
@given(swarms())
def test_step_agents_is_the_block_diagonal_product(s):
    a, b, x, u = s
    n = x.size // a.shape[0]
    want = np.kron(np.eye(n), a) @ x + np.kron(np.eye(n), b) @ u
    got = step_agents(a, b, x, u)
    scale = (
        np.abs(a).sum(axis=1).max() * np.abs(x).max()
        + np.abs(b).sum(axis=1).max() * np.abs(u).max()
    )
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13 * (scale + 1.0))


@settings(max_examples=200, deadline=None)
@given(swarms(), st.data())
def test_agent_controls_is_the_swarm_law(s, data):
    a, b, x, _ = s
    nx, nu = b.shape
    n = x.size // nx
    f = data.draw(hnp.arrays(np.float64, (n * nu, n * nx), elements=_val))
    # zero blocks: edges absent from the information graph
    mask = data.draw(hnp.arrays(np.bool_, (n, n)))
    f = f * np.kron(mask, np.ones((nu, nx)))
    xbar = data.draw(hnp.arrays(np.float64, (n * nx,), elements=_val))
    ubar = data.draw(hnp.arrays(np.float64, (n * nu,), elements=_val))
    got = agent_controls(f, x, xbar, ubar, nu, nx)
    want = ubar - f @ (x - xbar)
    scale = np.abs(f).sum(axis=1).max() * np.abs(x - xbar).max() + np.abs(ubar).max()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13 * (scale + 1.0))


def test_kernels_refuse_bad_shapes_and_values():
    a, b = rfswarm.cw_discrete(0.00113, 10.0)
    x, u = np.zeros(12), np.zeros(6)
    with pytest.raises(ValueError, match="u"):
        step_agents(a, b, x, u[:-1])
    with pytest.raises(ValueError, match="x"):
        step_agents(a, b, x[:-1], u)
    with pytest.raises(ValueError, match="u"):
        step_agents(a, b, x, np.full(6, np.nan))
    f = np.zeros((6, 12))
    with pytest.raises(ValueError, match="F"):
        agent_controls(f[:, :-1], x, x, u, 3, 6)
    with pytest.raises(ValueError, match="xbar"):
        agent_controls(f, x, x[:-1], u, 3, 6)
    with pytest.raises(ValueError, match="F"):
        agent_controls(np.full((6, 12), np.inf), x, x, u, 3, 6)


def test_fly_adds_the_noise_after_each_step():
    a, b = rfswarm.cw_discrete(0.00113, 10.0)
    rng = np.random.default_rng(3)
    x0 = rng.standard_normal(18)
    noise = 1e-3 * rng.standard_normal((5, 18))
    k_gain = 1e-4 * rng.standard_normal((9, 18))
    X, U = fly(a, b, x0, 5, lambda k, x: -k_gain @ x, noise)
    x = x0.copy()
    for k in range(5):
        u = -k_gain @ x
        np.testing.assert_allclose(U[k], u, rtol=1e-13, atol=1e-18)
        x = np.kron(np.eye(3), a) @ x + np.kron(np.eye(3), b) @ u + noise[k]
        np.testing.assert_allclose(X[k + 1], x, rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="noise"):
        fly(a, b, x0, 5, lambda k, x: np.zeros(9), noise[:4])


def test_the_core_problem_is_prepared_once_and_follows_the_attributes():
    p = scenarios.star_formation(3, duration=60.0)
    core = p._core()
    assert p._core() is core  # prepared once
    U = np.full((p.horizon, 9), 1e-5)
    j0, _, _ = p.cost(U)
    p.alpha = 2.0 * p.alpha  # an attribute it depends on, replaced: rebuilt
    assert p._core() is not core
    j1, _, _ = p.cost(U)
    assert j1 != j0
    # a dynamics or weight matrix changed in place is a change too (the control cost is ∝ R)
    core = p._core()
    p.R *= 2.0
    assert p._core() is not core
    j2, _, _ = p.cost(U)
    assert j2 != j1
    p.R /= 2.0
    assert p.cost(U)[0] == j1
    # pickles (for Dask and multiprocessing) without the core object, and rebuilds it
    q = pickle.loads(pickle.dumps(p))
    assert "core" not in q._cache
    assert q.cost(U)[0] == j1
