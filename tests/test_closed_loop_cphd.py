"""The closed loop with either observer (``ClosedLoopConfig.observer``): the GM-PHD or the GM-CPHD
filter, the measurement-driven births of the CPHD (``add_births``), the observers side by side on
the same seeds (``simulate_observers``, ``compare_observers``, ``rfswarm closed-loop --observer
both``) and the comparison's table.

Scenarios are short (4–6 agents, 200–600 s) so that the file runs in well under a minute on two
cores."""

from __future__ import annotations

import json
import shlex
from dataclasses import replace

import numpy as np
import pytest

from rfswarm.closed_loop import (
    OBSERVERS,
    ClosedLoopConfig,
    _adaptive_birth,
    _observer,
    _observer_model,
    simulate,
    simulate_observers,
)
from rfswarm.dynamics import cw_discrete
from rfswarm.mixture import GaussianMixture

# a failure at 150 s and a newcomer at 250 s in a 400 s run, the default sensor
SHORT = ClosedLoopConfig(n_agents=4, duration=400.0, death_times=(150.0,), birth_times=(250.0,))
RUN_KEYS = {
    "observer",
    "control",
    "count_error_mean",
    "ospa_estimate_mean",
    "ospa_estimate_p95",
    "ospa_formation_final",
    "replans",
    "plans",
    "n_extracted",
    "cardinality_estimated",
}


def strict_loads(text: str):
    def refuse(constant):
        raise ValueError(f"not strict JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


# the configuration ----------------------------------------------------------------------------


def test_observer_field_defaults_validates_and_is_recorded():
    cfg = ClosedLoopConfig()
    assert cfg.observer == "phd" and cfg.to_dict()["observer"] == "phd"
    assert ClosedLoopConfig(observer="cphd").to_dict()["observer"] == "cphd"
    for bad in ("glmb", "PHD", "", 1, None):
        with pytest.raises(ValueError, match="observer"):
            ClosedLoopConfig(observer=bad)
        with pytest.raises(ValueError, match="observer"):
            replace(cfg, observer=bad)
    # the CPHD models Poisson clutter of mean clutter_rate: a rate of 0 is refused, naming it
    with pytest.raises(ValueError, match="clutter_rate"):
        ClosedLoopConfig(observer="cphd", clutter_rate=0.0)
    assert ClosedLoopConfig(observer="phd", clutter_rate=0.0).clutter_rate == 0.0
    # a field changed in place is caught before a run
    c = replace(SHORT)
    c.observer = "glmb"
    with pytest.raises(ValueError, match="observer"):
        simulate(c)


def test_cardinality_cap_leaves_room_for_the_swarm():
    assert ClosedLoopConfig(n_agents=12, birth_times=(1400.0,)).cardinality_cap == 2 * 12 + 10 + 1
    cfg = ClosedLoopConfig(n_agents=5, birth_times=(), birth_rate=1e-3, duration=2400.0)
    assert cfg.cardinality_cap == 2 * 5 + 10 + int(np.ceil(2 * 1e-3 * 2400))


def test_the_observer_is_the_configured_filter():
    import rfswarm

    A, B = cw_discrete(SHORT.mean_motion, SHORT.dt)
    x0 = np.zeros((SHORT.n_agents, 6))
    x0[:, 0] = np.arange(SHORT.n_agents)
    prior = GaussianMixture(np.ones(4), x0, np.broadcast_to(np.eye(6) * 1e-2, (4, 6, 6)))
    model = _observer_model(SHORT, A, B)
    assert type(_observer(SHORT, model, prior)) is rfswarm.GmPhdFilter
    cfg = replace(SHORT, observer="cphd")
    f = _observer(cfg, model, prior)
    assert type(f) is rfswarm.GmCphdFilter
    rho = f.cardinality_distribution
    # the prior cardinality is the deployment's: exactly n_agents, up to the cap
    assert rho.shape == (cfg.cardinality_cap + 1,)
    assert rho[cfg.n_agents] == pytest.approx(1.0) and f.cardinality_map == cfg.n_agents


# measurement-driven births ----------------------------------------------------------------------


def _cphd(cfg, weights, means):
    A, B = cw_discrete(cfg.mean_motion, cfg.dt)
    P = np.diag([0.1**2] * 3 + [1e-3**2] * 3)
    n = len(weights)
    prior = GaussianMixture(np.asarray(weights, float), means, np.broadcast_to(P, (n, 6, 6)))
    return _observer(cfg, _observer_model(cfg, A, B), prior)


def test_adaptive_birth_of_the_cphd_goes_into_its_cardinality():
    """A measurement no heavy component explains seeds a component of weight
    ``adaptive_birth_weight``, and the CPHD's cardinality distribution is the old one convolved
    with Poisson(that weight) (``add_births``), not left unaware of it."""
    cfg = replace(SHORT, observer="cphd")
    means = np.zeros((4, 6))
    means[:, 0] = [0.0, 2.0, 4.0, 6.0]
    f = _cphd(cfg, [1.0] * 4, means)
    rho0 = f.cardinality_distribution.copy()
    Z = np.vstack([means[0], [10.0, 10.0, 10.0, 0.0, 0.0, 0.0]])  # agent 0 and a new return
    _adaptive_birth(f, Z, cfg)
    assert f.n_components == 5
    w = f.intensity.weights
    assert w[-1] == pytest.approx(cfg.adaptive_birth_weight)
    assert np.allclose(f.intensity.means[-1], Z[1])
    lam = cfg.adaptive_birth_weight
    k = np.arange(rho0.shape[0])
    pois = np.exp(-lam) * lam**k / np.cumprod(np.r_[1.0, k[1:]])
    want = np.convolve(rho0, pois)[: rho0.shape[0]]
    assert np.allclose(f.cardinality_distribution, want / want.sum(), rtol=0, atol=1e-12)
    # every return explained: nothing changes
    rho1 = f.cardinality_distribution.copy()
    _adaptive_birth(f, means[:2], cfg)
    assert f.n_components == 5 and np.array_equal(f.cardinality_distribution, rho1)


def test_adaptive_birth_keeps_the_component_cap():
    """At the cap (``max(max_components, 4·n_agents)`` = 4 here) the heaviest of the intensity
    and the seeds together are kept: a seed (0.01) replaces the lightest component (0.001), the
    heavier ones stay, and the cardinality distribution still learns of the seed."""
    cfg = replace(SHORT, n_agents=1, max_components=1, observer="cphd")
    assert cfg.component_cap == 4
    means = np.zeros((4, 6))
    means[:, 0] = [0.0, 3.0, 6.0, 9.0]
    f = _cphd(cfg, [1.0, 1.0, 1.0, 0.001], means)
    rho0 = f.cardinality_distribution.copy()
    far = np.array([[20.0, 20.0, 20.0, 0.0, 0.0, 0.0]])
    _adaptive_birth(f, far, cfg)
    assert f.n_components == 4
    m = f.intensity.means
    assert np.allclose(np.sort(m[:, 0]), [0.0, 3.0, 6.0, 20.0])
    assert not np.array_equal(f.cardinality_distribution, rho0)


# the closed loop with the CPHD ---------------------------------------------------------------


def test_short_closed_loop_with_the_cphd():
    res = simulate(replace(SHORT, observer="cphd"), control="decentralized", seed=0)
    s = res.summary()
    assert RUN_KEYS <= s.keys() and s["observer"] == "cphd"
    json.dumps(s)
    n = len(s["t"])
    assert n == 41 and len(s["n_extracted"]) == n and len(s["ospa_estimate"]) == n
    assert s["replans"] == len(s["plans"]) - 1 >= 0
    err = np.abs(np.subtract(s["n_extracted"], s["cardinality_true"]))
    assert s["count_error_mean"] == pytest.approx(err.mean())
    assert s["ospa_estimate_p95"] == pytest.approx(np.percentile(s["ospa_estimate"], 95))
    # the planner saw the failure and the newcomer: plans for 4, 3 and again 4 agents
    assert [p["agents"] for p in s["plans"]][:1] == [4]
    assert 3 in [p["agents"] for p in s["plans"]]


def test_simulate_observers_draws_the_same_numbers():
    """Common random numbers: with either observer the run has the same deployment, the same
    events and the same k = 0 plan."""
    cfg = replace(SHORT, duration=200.0, death_times=(100.0,), birth_times=())
    res = simulate_observers(cfg, seed=2, controls=("decentralized",))
    assert list(res) == list(OBSERVERS)
    a, b = (res[o]["decentralized"] for o in OBSERVERS)
    assert a.config.observer == "phd" and b.config.observer == "cphd"
    assert a.events == b.events
    assert a.positions[0].keys() == b.positions[0].keys()
    assert all(np.array_equal(a.positions[0][i], b.positions[0][i]) for i in a.positions[0])
    assert np.array_equal(a.plans[0].X, b.plans[0].X)
    assert np.array_equal(a.cardinality_true, b.cardinality_true)
    with pytest.raises(ValueError, match="observers"):
        simulate_observers(cfg, observers=("glmb",))
    with pytest.raises(TypeError, match="observers"):
        simulate_observers(cfg, observers="phd")
    with pytest.raises(ValueError, match="clutter_rate"):
        simulate_observers(replace(cfg, clutter_rate=0.0), observers=OBSERVERS)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cphd_counts_agents_no_worse_than_phd(seed):
    """Missed detections (p_D = 0.9, 6 agents: a scan misses an agent with probability 0.47)
    drop a missed agent's PHD weight to (1 − p_D)·w < 0.5, so the PHD's extracted count is one
    short at each such scan; the CPHD's MAP cardinality carries the number of agents through
    the miss. Paired by seed (the same draws), the CPHD's mean |N − N̂| is not larger."""
    cfg = ClosedLoopConfig(
        n_agents=6, duration=600.0, death_times=(300.0,), birth_times=(), p_detection=0.9
    )
    res = simulate_observers(cfg, seed=seed, controls=("decentralized",))
    phd, cphd = (res[o]["decentralized"].summary()["count_error_mean"] for o in OBSERVERS)
    assert cphd <= phd, (phd, cphd)


# Monte Carlo and the command line ---------------------------------------------------------------


def test_compare_observers_aggregates_each_observer():
    from rfswarm.montecarlo import METRICS, compare_observers, monte_carlo, observer_table

    cfg = replace(SHORT, duration=200.0, death_times=(100.0,), birth_times=())
    mcs = compare_observers(
        cfg, seeds=[0, 1], controls=("decentralized",), workers=0, progress=False
    )
    assert list(mcs) == list(OBSERVERS)
    for o, mc in mcs.items():
        d = mc.to_dict()
        assert d["observer"] == o and d["config"]["observer"] == o and d["runs_count"] == 2
        m = d["metrics"]["decentralized"]
        assert set(METRICS) | {"ospa_estimate_p95_all_scans", "plans"} <= m.keys()
        ser = d["series"]["decentralized"]
        assert {"count_error_mean", "ospa_estimate_p05", "ospa_estimate_p95"} <= ser.keys()
        json.dumps(d)
    # the single-observer Monte Carlo is the same aggregate
    alone = monte_carlo(
        replace(cfg, observer="cphd"), seeds=[0, 1], controls=("decentralized",), workers=0,
        progress=False,
    )  # fmt: skip
    a, b = alone.metrics["decentralized"], mcs["cphd"].metrics["decentralized"]
    for k in METRICS:
        assert a[k]["mean"] == b[k]["mean"], k
    table = observer_table(list(mcs.values()))
    rows = table.splitlines()
    assert len(rows) == 2 + 2 and "| phd |" in rows[2] and "| cphd |" in rows[3]
    with pytest.raises(ValueError, match="observers"):
        compare_observers(cfg, seeds=[0], observers=("phd", "phd"), progress=False)


def closed_loop_cli(out, options):
    from rfswarm.cli import main

    return main(["closed-loop", "--out", str(out), *shlex.split(options)])


def test_cli_observer_both_monte_carlo(tmp_path, capsys):
    from rfswarm.montecarlo import observer_table

    out = tmp_path / "both"
    options = (
        "--duration 200 --agents 4 --control decentralized --death-times 100 --birth-times"
        " --p-detection 0.9 --runs 2 --workers 0 --seed 3 --observer both"
    )
    assert closed_loop_cli(out, options) == 0
    s = strict_loads((out / "summary.json").read_text())
    assert s["observers"] == ["phd", "cphd"] and s["primary_observer"] == "phd"
    assert s["config"]["observer"] == "phd" and s["config"]["p_detection"] == 0.9
    by = s["by_observer"]
    assert set(by) == {"phd", "cphd"}
    # the top level repeats the primary observer
    assert s["controls"] == by["phd"]["controls"] and s["monte_carlo"] == by["phd"]["monte_carlo"]
    for o in ("phd", "cphd"):
        run = by[o]["controls"]["decentralized"]
        assert RUN_KEYS <= run.keys() and run["observer"] == o
        mc = by[o]["monte_carlo"]
        assert mc["observer"] == o and mc["seeds"] == [3, 4] and mc["config"]["observer"] == o
        m = mc["metrics"]["decentralized"]
        for k in ("count_error_mean", "ospa_estimate_mean", "replans", "ospa_formation_final"):
            assert {"mean", "std", "median", "p05", "p95"} <= m[k].keys(), k
        assert m["ospa_estimate_p95_all_scans"] >= 0
        # the single run is the first Monte Carlo run, observer by observer
        assert mc["runs"][0]["controls"]["decentralized"]["delta_v_total"] == run["delta_v_total"]
    # the same draws: the same events under both observers
    assert (
        by["phd"]["controls"]["decentralized"]["events"]
        == (by["cphd"]["controls"]["decentralized"]["events"])
    )
    for f in ("observers", "mc_ospa", "mc_box", "ospa", "cardinality"):
        assert (out / f"{f}.png").stat().st_size > 1000
    printed = capsys.readouterr().out
    assert "cphd" in printed and "|N-N̂|" in printed and "ratio of the means" in printed
    rows = observer_table([s]).splitlines()
    assert len(rows) == 4 and rows[2].startswith("| 0.9 | phd |") and "| cphd |" in rows[3]


def test_cli_observer_single_run(tmp_path):
    out = tmp_path / "one"
    options = "--duration 100 --agents 3 --control centralized --observer cphd --no-plots"
    assert closed_loop_cli(out, options) == 0
    s = strict_loads((out / "summary.json").read_text())
    assert s["observers"] == ["cphd"] and s["primary_observer"] == "cphd"
    assert s["config"]["observer"] == "cphd" and "by_observer" not in s
    assert s["controls"]["centralized"]["observer"] == "cphd"


@pytest.mark.parametrize(
    "flags, flag",
    [
        (["--observer", "glmb"], "--observer"),
        (["--observer", "cphd", "--clutter-rate", "0"], "--clutter-rate"),
        (["--observer", "both", "--clutter-rate", "0"], "--clutter-rate"),
    ],
)
def test_cli_bad_observer_is_a_usage_error(tmp_path, capsys, flags, flag):
    from rfswarm.cli import main

    out = tmp_path / "out"
    with pytest.raises(SystemExit) as info:
        main(["closed-loop", "--out", str(out), "--no-plots", *flags])
    assert info.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "error:" in last and flag in last
    assert not out.exists()
