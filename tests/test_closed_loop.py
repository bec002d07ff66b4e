"""Closed loop (``rfswarm.closed_loop``): sensor → GM-PHD observer → RFS planner → agents, with a
failure and a newcomer; the Monte Carlo over seeds (process pool and Dask) and ``rfswarm closed-loop``.

Scenarios are short (6 agents, 1200 s, a failure at 300 s and a newcomer at 600 s) so that the whole
file runs in about a minute and a half on two cores; thresholds are stated with their physical reason next to them.
Seeds 0 and 1 where a test runs a scenario once per seed; the two last tests run 10 seeds of the
default sensor (p_d = 0.98) because what they guard against happened in ~25 % of the runs.
"""

from __future__ import annotations

import json
import shlex
import sys
from dataclasses import replace

import numpy as np
import pytest

from rfswarm.closed_loop import (
    CONTROLS,
    ClosedLoopConfig,
    agent_control,
    initial_solution,
    make_plan,
    simulate,
    simulate_cases,
)

SEEDS = (0, 1)
N = 6
# a failure at 300 s and a newcomer at 600 s in a 20-minute run
SHORT = ClosedLoopConfig(n_agents=N, duration=1200.0, death_times=(300.0,), birth_times=(600.0,))
# the same with every agent detected at every scan (clutter, sensor and process noise unchanged):
# isolates the failure/newcomer logic from missed detections (the default sensor: the last tests)
EVENTS = replace(SHORT, p_detection=1.0)
# perfect sensing: every agent detected, no clutter, (almost) noiseless measurements, no process noise
IDEAL = replace(
    SHORT,
    p_detection=1.0,
    clutter_rate=0.0,
    sigma_position=1e-9,
    sigma_velocity=1e-9,
    process_noise_position=0.0,
    process_noise_velocity=0.0,
)


def _event(res, kind):
    (e,) = [e for e in res.events if e["event"] == kind]
    return e


def _plan_at(res, k):
    """The plan flown at step k (a re-plan at step k is used from step k on)."""
    return [p for p in res.plans if p.start <= k][-1]


@pytest.fixture(scope="module")
def event_runs():
    """{seed: {control: ClosedLoopResult}} of the failure/newcomer scenario with p_d = 1."""
    return {s: simulate_cases(EVENTS, seed=s) for s in SEEDS}


# (a) ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("control", ["centralized", "localized"])
def test_ideal_sensing_equals_perfect_information(seed, control):
    """With p_d = 1, no clutter, 1 nm / 1 nm/s measurement noise and no process noise the observer
    returns the true states (to ~1e-9), so the closed loop flown on estimates is the closed loop
    flown on the true states (``perfect_information=True``) — through the failure, the newcomer and
    both re-plans. Centralized and localized read other agents' estimates, so this checks the
    observer (prediction with the known commanded input, update, extraction) and the slot
    association; the decentralized case reads none (see test_decentralized_*)."""
    a = simulate(IDEAL, control=control, seed=seed)
    b = simulate(IDEAL, control=control, seed=seed, perfect_information=True)
    T = len(a.t) - 1
    # the cardinality is estimated exactly: N̂ equals the true count at every scan
    assert np.array_equal(a.n_extracted, a.cardinality_true)
    assert np.array_equal(a.n_extracted, b.n_extracted)
    assert np.allclose(a.cardinality_estimated, b.cardinality_estimated, rtol=0, atol=1e-9)
    # Σw = N up to the birth intensity's leak (at most its weight 0.02 per scan)
    assert np.abs(a.cardinality_estimated - a.cardinality_true).max() < IDEAL.birth_weight
    assert a.events == b.events
    # the same plans: the initial one, one after the failure, one after the newcomer, each within
    # the confirmation window
    assert [(p.start, p.n_slots) for p in a.plans] == [(p.start, p.n_slots) for p in b.plans]
    assert [p.n_slots for p in a.plans] == [N, N - 1, N]
    for p, kind in zip(a.plans[1:], ("death", "birth")):
        assert 0 <= p.start - _event(a, kind)["step"] <= IDEAL.confirm_steps
    assert a.ospa_estimate.max() < 1e-7  # 1e-9 sensing → nm-level estimates
    # controls and true states agree: the only differences left are the iLQR convergence tolerance
    # of the re-plans (their initial states differ by the 1e-9 sensing error), far below any
    # physical scale (|u| ~ 4e-3 m/s², formation ~5 m, final formation error ~1 mm)
    umax = max(np.linalg.norm(u) for step in b.controls for u in step.values())
    for k in range(T):
        assert a.controls[k].keys() == b.controls[k].keys()
        assert a.used_slots[k] == b.used_slots[k]
        for i in a.controls[k]:
            assert np.linalg.norm(a.controls[k][i] - b.controls[k][i]) <= 1e-5 * umax
    for k in range(T + 1):
        assert a.positions[k].keys() == b.positions[k].keys()
        for i in a.positions[k]:
            assert np.linalg.norm(a.positions[k][i] - b.positions[k][i]) <= 1e-5  # 10 µm
    assert a.delta_v.keys() == b.delta_v.keys()
    assert all(
        abs(a.delta_v[i] - b.delta_v[i]) <= 1e-5 * max(b.delta_v[i], 1e-3) for i in a.delta_v
    )


# (b) ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("control", CONTROLS)
def test_death_count_drops_and_survivors_reform(event_runs, seed, control):
    res = event_runs[seed][control]
    cfg = res.config
    d = _event(res, "death")["step"]
    b = _event(res, "birth")["step"]
    # before the failure the observer tracks every agent
    assert np.all(res.n_extracted[:d] == N)
    # the failed agent's weight falls to (1 − p_d)·w < 0.5 at the first scan without its return:
    # N̂ and Σw drop at once (allow 2 scans)
    k_drop = d + int(np.argmax(res.n_extracted[d:] == N - 1))
    assert res.n_extracted[k_drop] == N - 1 and k_drop - d <= 2
    assert res.cardinality_estimated[d - 1] - res.cardinality_estimated[k_drop] > 0.5
    assert np.all(res.n_extracted[k_drop:b] == N - 1)
    # re-plan for N − 1 agents once the drop is confirmed (confirm_steps scans)
    replans = [p for p in res.plans if d <= p.start < b]
    assert len(replans) == 1 and replans[0].n_slots == N - 1
    assert replans[0].start - d <= cfg.confirm_steps + 2
    # the new desired formation has N − 1 points; right after the failure the N − 1 survivors are
    # compared with N desired points (cardinality penalty c·(1/N)^(1/2) of OSPA with c = 10 m)
    assert res.ospa_formation[d] > 10.0 * (1 / N) ** 0.5 - 1e-6
    assert _plan_at(res, b - 1).desired_positions.shape[1] == N - 1
    # the survivors re-form before the newcomer arrives (≈ 230 s after the re-plan): every one at
    # its own point of the (N − 1)-star to well under the components' σ (0.5 m) and the star's
    # point spacing (≥ 2 m), i.e. far below the ~3 m of the deployment
    assert res.ospa_formation[b - 1] < 0.1
    assert res.ospa_formation[b - 1] < 0.05 * res.ospa_formation[0]


# (c) ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("control", CONTROLS)
def test_newcomer_joins_formation(event_runs, seed, control):
    res = event_runs[seed][control]
    cfg = res.config
    e = _event(res, "birth")
    b, new = e["step"], e["agent"]
    T = len(res.t) - 1
    # detected at the deployment point through the observer's birth intensity
    k_up = b + int(np.argmax(res.n_extracted[b:] == N))
    assert k_up - b <= 2 and np.all(res.n_extracted[k_up:] == N)
    replans = [p for p in res.plans if p.start >= b]
    assert len(replans) == 1 and replans[0].n_slots == N
    k_plan = replans[0].start
    assert k_plan - b <= cfg.confirm_steps + 2
    # uncontrolled (drifting, reading nothing) until the re-plan gives it a slot, then controlled
    for k in range(b, T):
        u, used = res.controls[k][new], res.used_slots[k][new]
        if k < k_plan:
            assert np.array_equal(u, np.zeros(3)) and used == []
        else:
            assert np.linalg.norm(u) > 0 and len(used) >= 1
    # it must cross from the deployment point to a star point and stop there: a rest-to-rest move of
    # d metres in T seconds costs Δv ≥ 2d/T for a double integrator; ask for half of that
    x_birth = res.positions[b][new][:3]
    d0 = np.linalg.norm(replans[0].desired_positions[0] - x_birth, axis=1).min()
    assert d0 > 1.0
    assert res.delta_v[new] > d0 / ((T - k_plan) * cfg.dt)
    # it ends at a point of the N-star, and so does everyone else (final OSPA over N agents);
    # 5 cm = σ/10 of the formation components
    x_end = res.positions[T][new][:3]
    dmin = np.linalg.norm(_plan_at(res, T).desired_positions[T - k_plan] - x_end, axis=1).min()
    assert dmin < 0.05
    assert res.ospa_formation[T] < 0.05
    assert res.ospa_formation[T] < 0.05 * res.ospa_formation[0]


# (d) ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("control", CONTROLS)
def test_used_slots_are_the_plan_pattern(event_runs, seed, control):
    """At every step each controlled agent read exactly the in-neighbours of its slot (a row of
    the plan's block pattern, which contains the slot itself) — all slots for centralized, only its
    own for decentralized, where no two agents share a slot."""
    res = event_runs[seed][control]
    for k, used in enumerate(res.used_slots):
        plan = _plan_at(res, k)
        rows = {tuple(np.flatnonzero(plan.pattern[s])) for s in range(plan.n_slots)}
        assert all(plan.pattern[s, s] for s in range(plan.n_slots))
        controlled = [u for u in used.values() if u]  # [] = a newcomer before the re-plan
        assert len(controlled) == min(len(used), plan.n_slots)
        for u in controlled:
            assert tuple(u) in rows, (k, u)
            if control == "centralized":
                assert u == list(range(plan.n_slots))
            if control == "decentralized":
                assert len(u) == 1
        if control == "decentralized":
            assert len({u[0] for u in controlled}) == len(controlled)
    for p in res.plans:
        off = p.pattern & ~np.eye(p.n_slots, dtype=bool)
        if control == "decentralized":  # block diagonal: F's off-diagonal 3×6 blocks are exactly 0
            assert not off.any()
            for i in range(p.n_slots):
                for j in range(p.n_slots):
                    if i != j:
                        assert not p.F[3 * i : 3 * i + 3, 6 * j : 6 * j + 6].any()
        elif control == "localized":  # some links, not all
            assert off.any() and not p.pattern.all()
        else:
            assert p.pattern.all()


@pytest.mark.parametrize("seed", SEEDS)
def test_decentralized_reads_no_estimate(seed):
    """With the default sensor (missed detections, clutter, noise) the decentralized closed loop is
    bit for bit the one flown with the true states: no agent uses any estimate of another agent."""
    a = simulate(SHORT, control="decentralized", seed=seed)
    b = simulate(SHORT, control="decentralized", seed=seed, perfect_information=True)
    assert all(np.array_equal(p.pattern, np.eye(p.n_slots, dtype=bool)) for p in a.plans)
    assert np.array_equal(a.ospa_formation, b.ospa_formation)
    for ca, cb in zip(a.controls, b.controls):
        assert ca.keys() == cb.keys() and all(np.array_equal(ca[i], cb[i]) for i in ca)


class _Spy(dict):
    """A slot-state dict that records which keys are read."""

    def __init__(self, *a):
        super().__init__(*a)
        self.read = set()

    def get(self, k, default=None):
        self.read.add(k)
        return super().get(k, default)

    def __getitem__(self, k):
        self.read.add(k)
        return super().__getitem__(k)


@pytest.fixture(scope="module")
def plans():
    """The k = 0 plans of the three controls on seed 0 (12 agents, the default star)."""
    cfg = ClosedLoopConfig(duration=600.0)
    from rfswarm.closed_loop import deployment

    x0 = deployment(cfg, np.random.default_rng(0))
    sol = initial_solution(cfg, 0)
    return {c: make_plan(cfg, c, 0, x0, "initial", solution=sol) for c in CONTROLS}


@pytest.mark.parametrize("control", CONTROLS)
def test_agent_control_uses_only_in_neighbours(plans, control):
    plan = plans[control]
    n = plan.n_slots
    rng = np.random.default_rng(7)
    off = plan.pattern & ~np.eye(n, dtype=bool)
    if control == "localized":
        # an agent with off-diagonal in-neighbours that does not read every agent
        partial = off.any(axis=1) & ~plan.pattern.all(axis=1)
        assert partial.any(), plan.pattern.sum(axis=1)
        s = int(np.argmax(np.where(partial, off.sum(axis=1), -1)))
    else:
        s = 3
    k = 5
    xbar = plan.X[k].reshape(n, 6)
    own = xbar[s] + rng.normal(scale=[0.1] * 3 + [1e-3] * 3)
    states = {j: xbar[j] + rng.normal(scale=[0.1] * 3 + [1e-3] * 3) for j in range(n)}
    spy = _Spy(states)
    u, nb = agent_control(plan, s, k, own, spy)
    assert nb == list(np.flatnonzero(plan.pattern[s]))
    assert spy.read <= set(nb) - {s}  # never reads a non-neighbour, nor its own slot's estimate
    # non-neighbours' states changed arbitrarily (and its own slot's estimate): the same control
    wild = {
        j: (rng.normal(size=6) * 1e3 if (j not in nb or j == s) else states[j]) for j in range(n)
    }
    u2, _ = agent_control(plan, s, k, own, wild)
    assert np.array_equal(u, u2)
    # a missing non-neighbour changes nothing either
    u3, _ = agent_control(plan, s, k, own, {j: states[j] for j in nb if j != s})
    assert np.array_equal(u, u3)
    # an in-neighbour's (or, decentralized, its own) state moved by δ: the control moves by −F_sj δ
    j = s if control == "decentralized" else next(j for j in nb if j != s)
    delta = np.array([0.2, -0.1, 0.05, 1e-3, 0.0, -2e-3])
    if j == s:
        u4, _ = agent_control(plan, s, k, own + delta, states)
    else:
        u4, _ = agent_control(plan, s, k, own, {**states, j: states[j] + delta})
    Fsj = plan.F[3 * s : 3 * s + 3, 6 * j : 6 * j + 6]
    assert np.linalg.norm(Fsj @ delta) > 0
    assert not np.array_equal(u, u4)
    assert np.allclose(u4, u - Fsj @ delta, rtol=1e-12, atol=1e-18)
    # the control is the plan's swarm law restricted to row block s
    x = np.concatenate([own if i == s else states[i] for i in range(n)])
    u_swarm = plan.U[k].reshape(n, 3)[s] - plan.F[3 * s : 3 * s + 3] @ (x - plan.X[k])
    assert np.allclose(u, u_swarm, rtol=1e-10, atol=1e-16)


# (e) ------------------------------------------------------------------------------------------

MC_CFG = ClosedLoopConfig(n_agents=4, duration=400.0, death_times=(150.0,), birth_times=(250.0,))


@pytest.fixture(scope="module")
def mc_reference():
    """The individual runs of the two seeds, in this process."""
    return {s: {c: r.summary() for c, r in simulate_cases(MC_CFG, seed=s).items()} for s in SEEDS}


def _check_aggregate(mc, ref):
    from rfswarm.montecarlo import METRICS

    assert mc.seeds == list(SEEDS) and mc.controls == list(CONTROLS)

    def close(a, b):
        return np.allclose(a, b, rtol=1e-9, atol=1e-12)

    for c in CONTROLS:
        for m in METRICS:
            x = np.array([ref[s][c][m] for s in SEEDS])
            st = mc.metrics[c][m]
            assert close(st["mean"], x.mean()) and close(st["std"], x.std(ddof=1)), (c, m)
            assert (
                close(st["median"], np.median(x))
                and close(st["min"], x.min())
                and close(st["max"], x.max())
            )
            assert close(st["p05"], np.percentile(x, 5)) and close(st["p95"], np.percentile(x, 95))
        of = np.array([ref[s][c]["ospa_formation"] for s in SEEDS])
        ce = np.array(
            [
                np.subtract(ref[s][c]["cardinality_estimated"], ref[s][c]["cardinality_true"])
                for s in SEEDS
            ]
        )
        ser = mc.series[c]
        assert close(ser["t"], ref[SEEDS[0]][c]["t"])
        assert close(ser["ospa_formation_mean"], of.mean(0)) and close(
            ser["ospa_formation_std"], of.std(0, ddof=1)
        )
        assert close(ser["cardinality_error_mean"], ce.mean(0)) and close(
            ser["cardinality_error_std"], ce.std(0, ddof=1)
        )
        for rec, s in zip(mc.runs, SEEDS):
            r = rec["controls"][c]
            assert rec["seed"] == s
            assert close(r["delta_v_total"], ref[s][c]["delta_v_total"])
            assert r["delta_v"].keys() == ref[s][c]["delta_v"].keys()
            assert r["events"] == ref[s][c]["events"]
            assert "ospa_formation" not in r  # per-step lists are aggregated, not kept per run
    json.dumps(mc.to_dict())  # JSON-serializable


def test_monte_carlo_process_pool(mc_reference):
    from rfswarm.montecarlo import monte_carlo

    lines = []
    mc = monte_carlo(MC_CFG, seeds=SEEDS, workers=2, progress=lines.append)
    assert mc.backend == "processes"
    _check_aggregate(mc, mc_reference)
    done = [s for s in lines if s.startswith("run ")]
    assert (
        len(done) == len(SEEDS)
        and "ETA" in done[-1]
        and f"run {len(SEEDS)}/{len(SEEDS)}" in done[-1]
    )


def test_monte_carlo_dask_local_cluster(mc_reference):
    """Needs ``dask[distributed]`` (a test dependency): fails, does not skip, without it."""
    from rfswarm.montecarlo import monte_carlo

    mc = monte_carlo(MC_CFG, seeds=SEEDS, workers=2, scheduler="local", progress=False)
    assert mc.backend == "dask-local"
    _check_aggregate(mc, mc_reference)


def test_monte_carlo_without_dask_names_scheduler(monkeypatch):
    from rfswarm.montecarlo import monte_carlo

    monkeypatch.setitem(sys.modules, "dask", None)
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    with pytest.raises(ImportError, match="scheduler"):
        monte_carlo(MC_CFG, seeds=[0], scheduler="tcp://127.0.0.1:8786", progress=False)


def test_monte_carlo_rejects_bad_arguments():
    from rfswarm.montecarlo import monte_carlo

    with pytest.raises(ValueError, match="controls"):
        monte_carlo(MC_CFG, seeds=[0], controls=["lqr"], progress=False)
    with pytest.raises(ValueError, match="seeds"):
        monte_carlo(MC_CFG, seeds=[0, 0], progress=False)
    with pytest.raises(ValueError, match="seeds"):
        monte_carlo(MC_CFG, seeds=[], progress=False)
    # a run that fails in a worker fails the Monte Carlo (the pool is torn down, nothing hangs)
    with pytest.raises(ValueError, match="n_agents"):
        monte_carlo(replace(MC_CFG, n_agents=0), seeds=[0, 1, 2], workers=2, progress=False)


# (f) ------------------------------------------------------------------------------------------

TOP_KEYS = {
    "t",
    "cardinality_true",
    "cardinality_estimated",
    "ospa_formation",
    "ospa_estimate",
    "delta_v",
    "primary_control",
    "controls",
    "config",
}


def closed_loop_cli(out, options):
    """``rfswarm closed-loop --out OUT OPTIONS`` (``options``: a command-line string): the exit
    status."""
    from rfswarm.cli import main

    return main(["closed-loop", "--out", str(out), *shlex.split(options)])


def test_cli_closed_loop_single_run_with_figures(tmp_path, capsys):
    out = tmp_path / "cl"
    options = "--duration 300 --agents 4 --death-times 100 --birth-times 200"
    assert closed_loop_cli(out, options) == 0
    s = json.loads((out / "summary.json").read_text())
    assert TOP_KEYS <= s.keys() and "monte_carlo" not in s
    assert s["primary_control"] == "decentralized" and set(s["controls"]) == set(CONTROLS)
    n = len(s["t"])
    assert n == 31 and all(
        len(s[k]) == n
        for k in ("cardinality_true", "cardinality_estimated", "ospa_formation", "ospa_estimate")
    )
    assert (
        s["cardinality_true"][0] == 4
        and s["cardinality_true"][-1] == 4
        and min(s["cardinality_true"]) == 3
    )
    assert set(s["delta_v"]) == {"0", "1", "2", "3", "4"}
    assert s["ospa_formation"] == s["controls"]["decentralized"]["ospa_formation"]
    assert s["config"]["death_times"] == [100.0] and s["config"]["n_agents"] == 4
    for f in (
        "ospa",
        "cardinality",
        "delta_v",
        "trajectory_centralized",
        "trajectory_localized",
        "trajectory_decentralized",
    ):
        assert (out / f"{f}.png").stat().st_size > 1000
    table = capsys.readouterr().out
    assert all(c in table for c in CONTROLS) and "final OSPA" in table


def test_cli_closed_loop_monte_carlo(tmp_path, capsys):
    out = tmp_path / "mc"
    options = (
        "--duration 200 --agents 4 --control localized --death-times --birth-times 120"
        " --clutter-rate 1 --p-detection 0.99 --runs 2 --workers 0 --seed 3"
    )
    assert closed_loop_cli(out, options) == 0
    s = json.loads((out / "summary.json").read_text())
    assert TOP_KEYS | {"monte_carlo"} <= s.keys()
    assert s["primary_control"] == "localized" and list(s["controls"]) == ["localized"]
    assert s["config"]["death_times"] == [] and s["config"]["birth_times"] == [120.0]
    assert s["config"]["clutter_rate"] == 1.0 and s["config"]["p_detection"] == 0.99
    mc = s["monte_carlo"]
    assert mc["seeds"] == [3, 4] and mc["controls"] == ["localized"] and mc["runs_count"] == 2
    assert {
        "ospa_formation_final",
        "ospa_formation_mean",
        "ospa_estimate_mean",
        "delta_v_total",
        "delta_v_mean",
    } <= mc["metrics"]["localized"].keys()
    # the seed of the single run is the first Monte Carlo run
    assert (
        mc["runs"][0]["controls"]["localized"]["delta_v_total"]
        == s["controls"]["localized"]["delta_v_total"]
    )
    for f in ("mc_ospa", "mc_box", "ospa", "cardinality", "delta_v", "trajectory_localized"):
        assert (out / f"{f}.png").stat().st_size > 1000
    assert "Monte Carlo, 2 runs" in capsys.readouterr().out


# the default sensor (p_d = 0.98): missed detections lose no agent and delay no newcomer ----------


def test_observer_keeps_every_deployed_agent():
    """Every deployed agent stays tracked (12 agents, default sensor, 10 seeds). The failure this
    guards against: with the formation cost's component covariance (σ = 0.5 m) as the observer's
    prior at k = 0, an agent missed at the first scan keeps weight 0.02 with that covariance, is
    merged into a neighbour ≲ 1 m away, and its later returns are taken for clutter (births only at
    the deployment point), so it is lost for the whole run — in about one 12-agent run in four, so
    ten seeds catch it with probability ≈ 0.94."""
    cfg = ClosedLoopConfig(duration=100.0, death_times=(), birth_times=())
    lost = [
        s
        for s in range(10)
        if np.median(simulate(cfg, control="centralized", seed=s).n_extracted[3:]) < 12
    ]
    assert lost == []


def test_newcomer_confirmed_despite_missed_detections():
    """A newcomer gets a plan within confirm_steps + 2 scans (6 agents, default sensor, 10 seeds).
    A trigger that needs confirm_steps *consecutive* scans with N̂ ≠ the plan's count fails this:
    any missed detection of another agent makes N̂ equal the plan's count and restarts the count
    (P(8 clean scans) = 0.98^(8·7) ≈ 0.32 for 7 agents), so newcomers would wait minutes or the
    whole run."""
    cfg = ClosedLoopConfig(n_agents=N, duration=400.0, death_times=(), birth_times=(100.0,))
    late = []
    for s in range(10):
        r = simulate(cfg, control="centralized", seed=s)
        if not [
            p for p in r.plans if p.n_slots == N + 1 and 10 <= p.start <= 10 + cfg.confirm_steps + 2
        ]:
            late.append(s)
    assert late == []
