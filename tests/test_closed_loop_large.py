"""The closed loop above 12 agents: rings, structured plans, local gains, per-slot counting."""

from __future__ import annotations

import numpy as np
import pytest

from rfswarm.closed_loop import ClosedLoopConfig, simulate, swarm_controls
from rfswarm.localized import block_graph

N = 30
CFG = ClosedLoopConfig(n_agents=N, duration=900.0, death_times=(200.0,), birth_times=(450.0,))


@pytest.fixture(scope="module")
def runs():
    return {c: simulate(CFG, control=c, seed=0) for c in ("localized", "decentralized")}


def _plan_at(res, k):
    return [p for p in res.plans if p.start <= k][-1]


@pytest.mark.parametrize("control", ["localized", "decentralized"])
def test_one_plan_per_event_and_the_formation_holds(runs, control):
    res = runs[control]
    d = next(e["step"] for e in res.events if e["event"] == "death")
    b = next(e["step"] for e in res.events if e["event"] == "birth")
    # the initial plan, one re-plan for the failure, one for the newcomer — no count flicker
    assert [p.n_slots for p in res.plans] == [N, N - 1, N]
    assert d < res.plans[1].start <= d + CFG.confirm_steps + 2
    assert b < res.plans[2].start <= b + CFG.confirm_steps + 3
    # rings: the desired points of a plan are ring_points for its count
    assert res.plans[0].desired_positions.shape == (res.plans[0].horizon + 1, N, 3)
    # the survivors re-form before the newcomer, everyone at the end (5 cm = σ/10)
    assert res.ospa_formation[b - 1] < 0.1
    assert res.ospa_formation[-1] < 0.05 < res.ospa_formation[0]


@pytest.mark.parametrize("control", ["localized", "decentralized"])
def test_agents_read_only_their_in_neighbours(runs, control):
    res = runs[control]
    for p in res.plans:
        e = block_graph(p.F, 3, 6)
        if control == "decentralized":
            assert len(e) == 0 and (p.pattern == np.eye(p.n_slots, dtype=bool)).all()
        else:
            assert 0 < len(e) < p.n_slots * (p.n_slots - 1)
    for k, used in enumerate(res.used_slots):
        plan = _plan_at(res, k)
        rows = {tuple(np.flatnonzero(plan.pattern[s])) for s in range(plan.n_slots)}
        for u in used.values():
            if u:  # ([]: a newcomer before its plan)
                assert tuple(u) in rows
                assert len(u) == 1 or control == "localized"


def test_swarm_controls_equal_the_per_agent_law():
    res = simulate(
        ClosedLoopConfig(n_agents=16, duration=120.0, death_times=(), birth_times=()),
        control="localized",
        seed=1,
    )
    plan = res.plans[0]
    rng = np.random.default_rng(2)
    step = 3
    xbar = plan.X[step].reshape(-1, 6)
    est = {j: xbar[j] + rng.normal(0, 0.01, 6) for j in range(plan.n_slots) if j % 3}
    own = {s: xbar[s] + rng.normal(0, 0.01, 6) for s in range(plan.n_slots)}
    u = swarm_controls(plan, step, own, est)
    F = plan.F.toarray()
    for s in range(plan.n_slots):
        x = xbar.copy()
        for j in range(plan.n_slots):
            if j in est:
                x[j] = est[j]
        x[s] = own[s]
        want = plan.U[step].reshape(-1, 3)[s] - F[3 * s : 3 * s + 3] @ (x - xbar).reshape(-1)
        np.testing.assert_allclose(u[s], want, rtol=1e-12, atol=1e-15)


def test_centralized_above_200_agents_is_refused_before_the_run():
    from rfswarm.cli import main

    with pytest.raises(SystemExit) as info:
        main(["closed-loop", "--agents", "201", "--control", "centralized", "--no-plots"])
    assert info.value.code == 2
