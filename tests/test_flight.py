"""The flight-software profile: agent packages, the on-board controller and observer, the C interface.

The on-board controller must give the Python simulation's decentralized controls (to 1e-12) for the
same states; the fixed-capacity observer must equal the general GM-PHD filter below capacity; the C
example, linked against ``rust/rfswarm-ffi``, must print the same numbers.
"""

from __future__ import annotations

import shutil
import subprocess
import types
from pathlib import Path

import numpy as np
import pytest

import rfswarm
from rfswarm import scenarios
from rfswarm.closed_loop import agent_control
from rfswarm.pipeline import agent_controls, block_pattern, decentralize

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def solution():
    """A 6-agent star, 10 minutes, with its full γ path (localized and block-diagonal gains)."""
    p = scenarios.star_formation(n_agents=6, duration=600.0, seed=3)
    return decentralize(p, simulate=False)


def _cases(sol):
    named = sol.named_cases()
    out = {k: v for k, v in named.items() if v is not None}
    assert "localized" in out and out["localized"].links > 0, (
        "the path must contain a localized gain"
    )
    return out


def _states(sol, k, rng, scale=0.3):
    N = sol.problem.n_agents
    xbar = sol.ilqr.X[k]
    dev = rng.standard_normal(N * 6) * np.tile([scale] * 3 + [scale * 1e-3] * 3, N)
    return xbar + dev


def test_onboard_controller_equals_the_python_decentralized_execution(solution):
    sol = solution
    N, T = sol.problem.n_agents, sol.problem.horizon
    rng = np.random.default_rng(0)
    checked = 0
    for name, case in _cases(sol).items():
        F = case.F
        for slot in range(N):
            ctl = rfswarm.AgentController(rfswarm.export_agent_package(sol, slot, case=name))
            pat = block_pattern(F, 3, 6)
            assert ctl.neighbours == sorted(set(np.flatnonzero(pat[slot]).tolist()) | {slot})
            for k in (0, T // 2, T - 1):
                x = _states(sol, k, rng)
                want = agent_controls(F, x, sol.ilqr.X[k], sol.ilqr.U[k], 3, 6)[
                    3 * slot : 3 * slot + 3
                ]
                st = np.array([x[6 * j : 6 * j + 6] for j in ctl.neighbours])
                got = ctl.control(k, x[6 * slot : 6 * slot + 6], st)
                scale = np.abs(want).max() + np.abs(sol.ilqr.U[k]).max()
                np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * scale)
                checked += 1
    assert checked >= 2 * N * 3


def test_unavailable_neighbours_follow_the_closed_loop_rule(solution):
    """A neighbour not observed this cycle contributes its nominal (no correction), exactly as
    rfswarm.closed_loop.agent_control does with a missing slot estimate."""
    sol = solution
    case = _cases(sol)["localized"]
    plan = types.SimpleNamespace(
        X=sol.ilqr.X, U=sol.ilqr.U, F=case.F, pattern=block_pattern(case.F, 3, 6)
    )
    pat = plan.pattern
    slot = int(np.argmax(pat.sum(axis=1)))
    ctl = rfswarm.AgentController(rfswarm.export_agent_package(sol, slot, case="localized"))
    rng = np.random.default_rng(1)
    k = 5
    x = _states(sol, k, rng)
    avail = [j == slot or i % 2 == 0 for i, j in enumerate(ctl.neighbours)]
    slot_states = {
        j: x[6 * j : 6 * j + 6] for i, j in enumerate(ctl.neighbours) if avail[i] and j != slot
    }
    want, used = agent_control(plan, slot, k, x[6 * slot : 6 * slot + 6], slot_states)
    got = ctl.control(
        k,
        x[6 * slot : 6 * slot + 6],
        np.array([x[6 * j : 6 * j + 6] for j in ctl.neighbours]),
        avail,
    )
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * (np.abs(want).max() + 1e-30))
    assert used == ctl.neighbours
    # and availability matters when the neighbour deviates from its nominal
    full = ctl.control(
        k, x[6 * slot : 6 * slot + 6], np.array([x[6 * j : 6 * j + 6] for j in ctl.neighbours])
    )
    assert not np.allclose(full, got, rtol=0, atol=0)


def test_package_faults_are_clear_errors(solution):
    data = rfswarm.export_agent_package(solution, 0, case="localized")
    d = rfswarm.read_agent_package(data)
    assert (
        d["slot"] == 0
        and d["n_slots"] == 6
        and d["u_nominal"].shape == (solution.problem.horizon, 3)
    )
    bad = bytearray(data)
    bad[40] ^= 0x10
    with pytest.raises(ValueError, match="checksum"):
        rfswarm.read_agent_package(bytes(bad))
    bad = bytearray(data)
    bad[8] = 9
    with pytest.raises(ValueError, match="version"):
        rfswarm.AgentController(bytes(bad))
    with pytest.raises(ValueError, match="size"):
        rfswarm.read_agent_package(data[:-7])
    with pytest.raises(ValueError, match="magic"):
        rfswarm.read_agent_package(b"NOTAPKG!" + data[8:])
    with pytest.raises(ValueError, match="slot"):
        rfswarm.export_agent_package(solution, 6)
    with pytest.raises(ValueError, match="u_max"):
        rfswarm.export_agent_package(solution, 0, u_max=-1.0)
    with pytest.raises(ValueError, match="max_components"):
        rfswarm.export_agent_package(solution, 0, max_components=2.7)
    with pytest.raises(ValueError, match="max_measurements"):
        rfswarm.export_agent_package(solution, 0, max_measurements=0)
    ctl = rfswarm.AgentController(data)
    n_in = len(ctl.neighbours)
    with pytest.raises(ValueError, match="step"):
        ctl.control(ctl.horizon, np.zeros(6), np.zeros((n_in, 6)))
    with pytest.raises(ValueError, match="NaN"):
        ctl.control(0, np.full(6, np.nan), np.zeros((n_in, 6)))
    with pytest.raises(ValueError, match="states"):
        ctl.control(0, np.zeros(6), np.zeros((n_in + 1, 6)))


def _scans(sol, rng, n_scans=12):
    """Measurements (position and velocity, the closed-loop sensor) of the nominal swarm in
    formation (the last ``n_scans`` steps, where the nominal controls are small) plus clutter."""
    out = []
    k0 = sol.problem.horizon - n_scans
    for k in range(k0, k0 + n_scans):
        X = sol.ilqr.X[k].reshape(-1, 6)
        det = rng.random(X.shape[0]) < 0.95
        Z = X[det] + rng.standard_normal((int(det.sum()), 6)) * np.array([0.05] * 3 + [5e-4] * 3)
        C = rng.uniform(-20, 20, (rng.poisson(2), 6)) * np.array([1, 1, 1, 0.0025, 0.0025, 0.0025])
        out.append(np.vstack([Z, C]))
    return out


def _initial(sol, n_scans):
    X0 = sol.ilqr.X[sol.problem.horizon - n_scans].reshape(-1, 6)
    P = np.diag([0.5**2] * 3 + [0.005**2] * 3)
    return rfswarm.GaussianMixture(np.ones(len(X0)), X0, np.broadcast_to(P, (len(X0), 6, 6)))


def test_onboard_observer_equals_the_general_filter(solution):
    sol = solution
    data = rfswarm.export_agent_package(
        sol, 1, case="localized", max_components=60, max_measurements=20
    )
    pkg = rfswarm.read_agent_package(data)
    o = pkg["observer"]
    model = rfswarm.PhdModel(
        *(o[k] for k in ("F", "Q", "H", "R")),
        p_survival=o["p_survival"],
        p_detection=o["p_detection"],
        clutter_intensity=o["clutter_intensity"],
        birth=rfswarm.GaussianMixture(o["birth_weights"], o["birth_means"], o["birth_covs"]),
    )
    init = _initial(sol, 12)
    onboard = rfswarm.OnboardObserver(data, init)
    general = rfswarm.GmPhdFilter(
        model,
        prune_threshold=o["prune_threshold"],
        merge_threshold=o["merge_threshold"],
        max_components=o["max_components"],
        gate_probability=o["gate_probability"],
        initial=init,
    )
    rng = np.random.default_rng(2)
    for k, Z in enumerate(_scans(sol, rng)):
        rep = onboard.step(Z, predict=k > 0)
        if k == 0:
            general.update(Z)
        else:
            general.step(Z)
        assert rep["capacity_dropped"] == 0 and rep["measurements_dropped"] == 0
        a, b = onboard.intensity, general.intensity
        assert a.n_components == b.n_components
        for x, y in ((a.weights, b.weights), (a.means, b.means), (a.covs, b.covs)):
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12 * np.abs(y).max())
        np.testing.assert_array_equal(onboard.extract(), general.extract())
    assert abs(onboard.cardinality - 6) < 1.0


def test_cardinalized_onboard_observer_equals_the_cphd_filter(solution):
    """A package with clutter_rate and max_cardinality (format version 2) flies the GM-CPHD:
    the on-board observer equals rfswarm.GmCphdFilter scan by scan (intensity, cardinality
    distribution, MAP count and estimate)."""
    sol = solution
    data = rfswarm.export_agent_package(
        sol,
        1,
        case="localized",
        max_components=60,
        max_measurements=20,
        clutter_rate=2.0,
        max_cardinality=30,
    )
    assert data[8] == 2
    pkg = rfswarm.read_agent_package(data)
    o = pkg["observer"]
    assert (o["clutter_rate"], o["max_cardinality"]) == (2.0, 30)
    model = rfswarm.PhdModel(
        *(o[k] for k in ("F", "Q", "H", "R")),
        p_survival=o["p_survival"],
        p_detection=o["p_detection"],
        clutter_intensity=o["clutter_intensity"],
        birth=rfswarm.GaussianMixture(o["birth_weights"], o["birth_means"], o["birth_covs"]),
    )
    init = _initial(sol, 12)
    onboard = rfswarm.OnboardObserver(data, init)
    general = rfswarm.GmCphdFilter(
        model,
        clutter_rate=2.0,
        max_cardinality=30,
        prune_threshold=o["prune_threshold"],
        merge_threshold=o["merge_threshold"],
        max_components=o["max_components"],
        gate_probability=o["gate_probability"],
        initial=init,
    )
    np.testing.assert_allclose(
        onboard.cardinality_distribution, general.cardinality_distribution, rtol=0, atol=1e-15
    )
    rng = np.random.default_rng(2)
    for k, Z in enumerate(_scans(sol, rng)):
        rep = onboard.step(Z, predict=k > 0)
        if k == 0:
            general.update(Z)
        else:
            general.step(Z)
        assert rep["capacity_dropped"] == 0 and rep["measurements_dropped"] == 0
        assert rep["cardinality_map"] == general.cardinality_map == onboard.cardinality_map
        a, b = onboard.intensity, general.intensity
        assert a.n_components == b.n_components
        for x, y in ((a.weights, b.weights), (a.means, b.means), (a.covs, b.covs)):
            np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-10 * np.abs(y).max())
        np.testing.assert_allclose(
            onboard.cardinality_distribution, general.cardinality_distribution, atol=1e-12
        )
        np.testing.assert_array_equal(onboard.extract(), general.extract())
    assert onboard.cardinality_map == 6
    # a PHD package has no distribution; both cardinality fields or neither
    assert (
        rfswarm.OnboardObserver(rfswarm.export_agent_package(sol, 1)).cardinality_distribution
        is None
    )
    with pytest.raises(ValueError, match="clutter_rate, max_cardinality"):
        rfswarm.export_agent_package(sol, 1, clutter_rate=2.0)
    with pytest.raises(ValueError, match="clutter_rate"):
        rfswarm.export_agent_package(sol, 1, clutter_rate=0.0, max_cardinality=5)


@pytest.fixture(scope="module")
def c_example(tmp_path_factory):
    """Build the FFI static library (cargo, dev profile) and link the C example with gcc."""
    cargo, gcc = shutil.which("cargo"), shutil.which("gcc")
    assert cargo and gcc, (
        "the C example needs cargo and gcc on PATH (both are part of the build machine)"
    )
    subprocess.run([cargo, "build", "-q", "-p", "rfswarm-ffi"], cwd=ROOT, check=True)
    lib = ROOT / "target" / "debug" / "librfswarm_ffi.a"
    exe = tmp_path_factory.mktemp("c") / "agent_cycle"
    subprocess.run(
        [
            gcc,
            "-std=c99",
            "-O2",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-I",
            str(ROOT / "rust/rfswarm-ffi/include"),
            str(ROOT / "examples/c/agent_cycle.c"),
            str(lib),
            "-lm",
            "-lpthread",
            "-ldl",
            "-o",
            str(exe),
        ],
        check=True,
    )
    return exe


def test_c_example_prints_the_rust_results(solution, c_example, tmp_path):
    sol = solution
    case = _cases(sol)["localized"]
    pat = block_pattern(case.F, 3, 6)
    slot = int(np.argmax(pat.sum(axis=1)))
    data = rfswarm.export_agent_package(
        sol, slot, case="localized", max_components=60, max_measurements=20
    )
    (tmp_path / "agent.pkg").write_bytes(data)
    ctl = rfswarm.AgentController(data)
    nb = ctl.neighbours
    rng = np.random.default_rng(4)
    lines, want_u = [], []
    T = sol.problem.horizon
    steps = list(range(0, T, 7))
    lines.append(f"CYCLES {len(steps)}")
    for k in steps:
        x = _states(sol, k, rng)
        avail = [j == slot or rng.random() < 0.7 for j in nb]
        st = np.array([x[6 * j : 6 * j + 6] for j in nb])
        want_u.append(ctl.control(k, x[6 * slot : 6 * slot + 6], st, avail))
        vals = [repr(float(v)) for v in x[6 * slot : 6 * slot + 6]] + [
            repr(float(v)) for v in st.ravel()
        ]
        lines.append(" ".join([str(k)] + vals + [str(int(a)) for a in avail]))
    scans = _scans(sol, rng, n_scans=8)
    init = _initial(sol, 8)
    lines.append(f"INIT {init.n_components}")
    for w, m, P in zip(init.weights, init.means, init.covs):
        lines.append(" ".join(repr(float(v)) for v in [w, *m, *P.ravel()]))
    lines.append(f"SCANS {len(scans)}")
    for i, Z in enumerate(scans):
        lines.append(
            " ".join([str(int(i > 0)), str(Z.shape[0]), "6"] + [repr(float(v)) for v in Z.ravel()])
        )
    (tmp_path / "input.txt").write_text("\n".join(lines) + "\n")
    res = subprocess.run(
        [str(c_example), str(tmp_path / "agent.pkg"), str(tmp_path / "input.txt")],
        capture_output=True,
        text=True,
        check=True,
    )
    out = res.stdout.splitlines()
    assert out[0].startswith(f"rfswarm {rfswarm.__version__} slot {slot} neighbours {len(nb)}")
    got_u = [list(map(float, ln.split()[2:])) for ln in out if ln.startswith("u ")]
    assert len(got_u) == len(steps)
    np.testing.assert_allclose(
        np.array(got_u), np.array(want_u), rtol=0, atol=1e-12 * np.abs(np.array(want_u)).max()
    )
    # the observer: the same initial intensity and scans through the Python binding of the same core
    assert f"init {init.n_components} 0" in out
    obs = rfswarm.OnboardObserver(data, init)
    got_scans = [ln.split() for ln in out if ln.startswith("scan ")]
    assert len(got_scans) == len(scans)
    for i, Z in enumerate(scans):
        rep = obs.step(Z, predict=i > 0)
        _, k, comps, card, ne = got_scans[i]
        assert int(comps) == rep["components"]
        assert abs(float(card) - obs.cardinality) <= 1e-12 * max(1.0, obs.cardinality)
        assert int(ne) == obs.extract().shape[0]
    assert abs(obs.cardinality - sol.problem.n_agents) < 1.0  # the observer holds the swarm


def test_committed_header_declares_every_exported_function():
    """rust/rfswarm-ffi/include/rfswarm.h is generated by cbindgen and committed; every exported
    function of the crate must be declared in it (regenerate with cbindgen otherwise)."""
    import re

    src = (ROOT / "rust/rfswarm-ffi/src/lib.rs").read_text()
    header = (ROOT / "rust/rfswarm-ffi/include/rfswarm.h").read_text()
    exported = re.findall(r'pub (?:unsafe )?extern "C" fn (\w+)', src)
    assert len(exported) >= 10
    missing = [f for f in exported if not re.search(rf"\b{f}\(", header)]
    assert not missing, f"regenerate the header with cbindgen: missing {missing}"
