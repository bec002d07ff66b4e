"""End to end: ``rfswarm.decentralize`` (iLQR → quadratize → sparse-LQR γ path → closed loop) on a
small star (4 agents, 60 steps), per-agent execution with in-neighbour information only, and the
``rfswarm reproduce`` command line."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.linalg as sla

import rfswarm
from rfswarm import scenarios
from rfswarm.pipeline import agent_controls, block_pattern

N_AGENTS = 4
NX, NU = 6, 3
# γ relative to the problem's scale J_c / nnz(F_c) (γ·nnz(F) is then a fraction of J_c): from 0
# (centralized) to 1 (the penalty of the full gain equals J_c), far beyond the point where every
# inter-agent entry is dropped
GAMMA_FACTORS = [0.0, 1e-8, 1e-6, 1e-4, 1e-3, 1e-2, 1e-1, 1.0]
BLOCKS = {"elementwise": None, "blocks3x6": (NU, NX)}


@pytest.fixture(scope="module")
def problem():
    return scenarios.star_formation(n_agents=N_AGENTS, duration=600, dt=10)


@pytest.fixture(scope="module")
def centralized(problem):
    """iLQR and the γ = 0 point alone: gives the scale of γ."""
    return rfswarm.decentralize(problem, [0.0], simulate=False)


@pytest.fixture(scope="module", params=sorted(BLOCKS))
def dec(request, problem, centralized):
    """The γ path with element-wise sparsity (the default) and with 3×6 block sparsity (which
    agent reads which)."""
    scale = centralized.path.J_c / centralized.cases[0].nnz
    gammas = [scale * f for f in GAMMA_FACTORS]
    return rfswarm.decentralize(
        problem, gammas, ilqr_solution=centralized.ilqr, block=BLOCKS[request.param]
    )


def swarm_matrices(problem):
    eye = np.eye(problem.n_agents)
    return np.kron(eye, problem.A), np.kron(eye, problem.B)


def rel(a, b):
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(b))


def test_path_shape(dec, problem):
    assert len(dec.cases) == len(GAMMA_FACTORS)
    gam = [c.gamma for c in dec.cases]
    assert gam == sorted(gam) and gam[0] == 0.0
    assert dec.ilqr.converged
    n = problem.n_agents * NX
    assert dec.Q.shape == (n, n) and dec.R.shape == (problem.n_agents * NU,) * 2
    for c in dec.cases:
        assert c.F.shape == (problem.n_agents * NU, n)
        assert c.nnz == np.count_nonzero(c.F)


def test_centralized_gain_is_dlqr_of_quadratized_problem(dec, problem):
    A_s, B_s = swarm_matrices(problem)
    assert np.allclose(dec.R, np.kron(np.eye(problem.n_agents), problem.R), rtol=0, atol=0)
    assert np.array_equal(dec.Q, dec.Q.T)
    assert np.linalg.eigvalsh(dec.Q).min() >= 0.0
    cen = dec.cases[0]
    assert cen.gamma == 0.0
    K, _ = rfswarm.dlqr(A_s, B_s, dec.Q, dec.R)
    assert rel(cen.F, K) <= 1e-10
    assert rel(dec.path.F_c, K) <= 1e-10
    # independent oracle: SciPy's DARE
    P = sla.solve_discrete_are(A_s, B_s, dec.Q, dec.R)
    K_scipy = np.linalg.solve(dec.R + B_s.T @ P @ B_s, B_s.T @ P @ A_s)
    assert rel(cen.F, K_scipy) <= 1e-8
    assert cen.nnz_ratio == 1.0 and not cen.block_diagonal
    assert cen.links == problem.n_agents * (problem.n_agents - 1)


def test_loss_nonnegative_and_nondecreasing_as_nnz_falls(dec):
    stab = [c for c in dec.cases if c.stability_margin > 0]
    assert stab[0] is dec.cases[0] and len(stab) >= 3
    for c in dec.cases:
        assert c.loss >= -1e-9
    for a, b in zip(stab, stab[1:]):  # γ increasing
        assert b.nnz <= a.nnz
        assert b.loss >= a.loss - 1e-9, (a.gamma, a.loss, b.gamma, b.loss)
    for a in stab:
        for b in stab:
            if b.nnz < a.nnz:  # as nnz falls, the loss does not decrease
                assert b.loss >= a.loss - 1e-9, (a.nnz, a.loss, b.nnz, b.loss)
            if np.all((b.F != 0) <= (a.F != 0)):  # nested patterns: polished optimum on a subset
                assert b.loss >= a.loss - 1e-9, (a.gamma, a.loss, b.gamma, b.loss)
    # the path does get sparser
    assert stab[-1].nnz < stab[0].nnz


def test_reported_J_loss_and_margin_are_those_of_the_gain(dec, problem):
    """J(F) = trace P(F), the loss (J − J_c)/J_c and the stability margin 1 − ρ(A − BF),
    recomputed from each reported F."""
    A_s, B_s = swarm_matrices(problem)
    J_c = dec.path.J_c
    for c in dec.cases:
        margin = 1.0 - np.max(np.abs(np.linalg.eigvals(A_s - B_s @ c.F)))
        assert c.stability_margin == pytest.approx(margin, abs=1e-9)
        if margin <= 0:
            continue
        Acl = A_s - B_s @ c.F
        P = sla.solve_discrete_lyapunov(Acl.T, dec.Q + c.F.T @ dec.R @ c.F)
        assert c.J == pytest.approx(np.trace(P), rel=1e-8)
        assert c.loss == pytest.approx((c.J - J_c) / J_c, rel=1e-6, abs=1e-12)


def test_execution_equals_swarm_law_for_every_stabilizing_case(dec):
    for c in dec.cases:
        if c.stability_margin > 0:
            assert c.closed_loop is not None
            assert c.execution_mismatch <= 1e-12
            assert np.isfinite(c.formation_error)
        else:
            assert c.closed_loop is None


def _localized(dec):
    """A stabilizing case whose information graph is neither complete nor empty."""
    full = N_AGENTS * (N_AGENTS - 1)
    cands = [c for c in dec.cases if c.stability_margin > 0 and 0 < c.links < full]
    assert cands, [(c.gamma, c.links) for c in dec.cases]
    return cands[0]


def _random_pattern_gain(rng):
    """A gain with a fixed, irregular block pattern (diagonal blocks present, some edges)."""
    pat = rng.random((N_AGENTS, N_AGENTS)) < 0.4
    np.fill_diagonal(pat, True)
    pat[0, 1], pat[1, 0] = True, False  # at least one edge, and a non-edge
    F = rng.standard_normal((N_AGENTS * NU, N_AGENTS * NX))
    F *= np.kron(pat, np.ones((NU, NX)))
    return F, pat


@pytest.mark.parametrize("source", ["localized_case", "random_pattern"])
def test_agent_controls_use_only_in_neighbours(dec, source):
    rng = np.random.default_rng(5)
    if source == "localized_case":
        F = _localized(dec).F
        pat = block_pattern(F, NU, NX)
    else:
        F, pat = _random_pattern_gain(rng)
        assert np.array_equal(block_pattern(F, NU, NX), pat)
    n, m = N_AGENTS * NX, N_AGENTS * NU
    x, xbar, ubar = rng.standard_normal(n), rng.standard_normal(n), rng.standard_normal(m)
    u = agent_controls(F, x, xbar, ubar, NU, NX)
    # the per-agent law is the swarm law
    assert np.max(np.abs(u - (ubar - F @ (x - xbar)))) <= 1e-14 * (
        np.max(np.abs(ubar)) + np.abs(F).sum()
    )
    assert (~pat).any() and (pat & ~np.eye(N_AGENTS, dtype=bool)).any()
    for j in range(N_AGENTS):
        xp = x.copy()
        xp[j * NX : (j + 1) * NX] += rng.standard_normal(NX)
        up = agent_controls(F, xp, xbar, ubar, NU, NX)
        for i in range(N_AGENTS):
            ui, upi = u[i * NU : (i + 1) * NU], up[i * NU : (i + 1) * NU]
            if pat[i, j]:
                assert not np.array_equal(ui, upi), (i, j)
            else:
                assert np.array_equal(ui, upi), (i, j)  # bitwise
    # the information really is not read: a non-neighbour's state (or nominal) may be NaN — a law
    # that multiplied it by a zero block would produce NaN
    for i in range(N_AGENTS):
        for j in np.flatnonzero(~pat[i]):
            xn = x.copy()
            xn[j * NX : (j + 1) * NX] = np.nan
            assert np.array_equal(
                agent_controls(F, xn, xbar, ubar, NU, NX)[i * NU : (i + 1) * NU],
                u[i * NU : (i + 1) * NU],
            )
            xb = xbar.copy()
            xb[j * NX : (j + 1) * NX] = np.nan
            assert np.array_equal(
                agent_controls(F, x, xb, ubar, NU, NX)[i * NU : (i + 1) * NU],
                u[i * NU : (i + 1) * NU],
            )
    # the nominal of a non-neighbour does not matter either
    for i in range(N_AGENTS):
        for j in np.flatnonzero(~pat[i]):
            xb = xbar.copy()
            xb[j * NX : (j + 1) * NX] += 1.0
            assert np.array_equal(
                agent_controls(F, x, xb, ubar, NU, NX)[i * NU : (i + 1) * NU],
                u[i * NU : (i + 1) * NU],
            )


def test_decentralized_case_is_block_diagonal_and_reaches_formation(dec, problem):
    named = dec.named_cases()
    d = named["decentralized"]
    assert d is not None, [(c.gamma, c.links, c.stability_margin) for c in dec.cases]
    # the smallest γ with a stabilizing block-diagonal gain
    bd = [c for c in dec.cases[1:] if c.block_diagonal and c.stability_margin > 0]
    assert d.gamma == min(c.gamma for c in bd)
    F = d.F.reshape(N_AGENTS, NU, N_AGENTS, NX)
    for i in range(N_AGENTS):
        for j in range(N_AGENTS):
            if i != j:
                assert not F[i, :, j, :].any()
    assert d.links == 0 and d.nnz_ratio < 0.5
    assert d.stability_margin > 0
    assert d.execution_mismatch <= 1e-12
    X = d.closed_loop.X
    pos = X[-1].reshape(N_AGENTS, NX)[:, :3]
    err = rfswarm.ospa(pos, problem.desired[-1].means[:, :3], c=10, p=2)["ospa"]
    assert err == pytest.approx(d.formation_error, rel=1e-12)
    assert err < 0.2
    # it did not start there
    assert (
        rfswarm.ospa(X[0].reshape(N_AGENTS, NX)[:, :3], problem.desired[0].means[:, :3], c=10, p=2)[
            "ospa"
        ]
        > 0.5
    )
    # the localized case of the table sits between the two
    loc = named["localized"]
    assert named["centralized"] is dec.cases[0]
    assert loc.nnz <= dec.cases[0].nnz


# ----------------------------------------------------------------------------------------------
# The command line
# ----------------------------------------------------------------------------------------------

CASE_KEYS = {
    "gamma",
    "nnz",
    "nnz_ratio",
    "loss",
    "block_diagonal",
    "links",
    "formation_error",
    "delta_v",
    "stability_margin",
}


def test_cli_reproduce_small(tmp_path, capsys):
    from rfswarm.cli import main

    out = tmp_path / "run"
    rc = main(["reproduce", "--agents", "4", "--duration", "600", "--out", str(out), "--no-plots"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["cases"]) == {"centralized", "localized", "decentralized"}
    for name in ("centralized", "localized"):
        assert summary["cases"][name] is not None
    for name, c in summary["cases"].items():
        if c is None:
            assert name == "decentralized"
            continue
        assert CASE_KEYS <= set(c), (name, CASE_KEYS - set(c))
        assert len(c["delta_v"]) == 4
        assert c["loss"] >= -1e-9
    cen = summary["cases"]["centralized"]
    assert cen["gamma"] == 0.0 and cen["nnz_ratio"] == 1.0 and not cen["block_diagonal"]
    assert cen["stability_margin"] > 0 and cen["formation_error"] < 0.2
    dec_case = summary["cases"]["decentralized"]
    if dec_case is not None:
        assert (
            dec_case["block_diagonal"]
            and dec_case["links"] == 0
            and dec_case["stability_margin"] > 0
        )
    path = summary["path"]
    assert isinstance(path, list) and len(path) >= 2
    assert path[0]["gamma"] == 0.0
    gam = [c["gamma"] for c in path]
    assert gam == sorted(gam)
    stab = [c for c in path if c["stability_margin"] > 0]
    for c in stab:
        assert c["loss"] >= -1e-9
        assert c["execution_mismatch"] <= 1e-12
    assert not list(out.glob("*.png"))  # --no-plots
    printed = capsys.readouterr().out
    assert "centralized" in printed and "decentralized" in printed


def test_cli_reproduce_ilqr_iteration_cap(tmp_path, capsys):
    """``--ilqr-max-iter`` reaches the iLQR solve (a cap of 1 stops it after one iteration; the
    default run of this case takes more), and a non-positive cap is refused with the argument's name."""
    from rfswarm.cli import main

    out = tmp_path / "run"
    args = ["reproduce", "--agents", "3", "--duration", "300", "--out", str(out), "--no-plots"]
    rc = main([*args, "--ilqr-max-iter", "1"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ilqr"]["iterations"] == 1
    rc = main(args)
    assert rc == 0
    assert json.loads((out / "summary.json").read_text())["ilqr"]["iterations"] > 1
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:  # an argparse usage error naming the flag
        main([*args, "--ilqr-max-iter", "0"])
    assert info.value.code == 2
    assert "argument --ilqr-max-iter" in capsys.readouterr().err
