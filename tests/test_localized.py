"""Localized and decentralized gains at scale (rfswarm.localized, decentralize(method="local")).

Oracles: the dense DARE (rfswarm.dlqr and SciPy's solve_discrete_are) on the whole swarm, SciPy's
discrete Lyapunov solver for J(F), NumPy's dense eigenvalues for the stability margin, the swarm law
``ū − F (x − x̄)`` for the per-agent execution, and the paper's ADMM path at 12 agents.
"""

import numpy as np
import pytest
import scipy.linalg as sl
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import rfswarm
from rfswarm import localized as L
from rfswarm import scenarios

A, B = rfswarm.cw_discrete(1.1e-3, 10.0)
R = 1e3 * np.eye(3)


def spd(rng, d, s, shift):
    m = rng.uniform(-1, 1, (d, d))
    return s * m @ m.T + shift * np.eye(d)


def chain_weight(rng, n, reach, indefinite=False):
    """A swarm weight from pair terms [[C, −C], [−C, C]] of agents up to `reach` apart on a chain
    and single terms S_a: block-sparse, PSD unless `indefinite`."""
    H = np.zeros((6 * n, 6 * n))
    for a in range(n):
        H[6 * a : 6 * a + 6, 6 * a : 6 * a + 6] += spd(rng, 6, 1.0, 0.5)
        for b in range(a + 1, min(a + 1 + reach, n)):
            C = spd(rng, 6, 0.3, -0.4 if indefinite else 0.0)
            ia, ib = slice(6 * a, 6 * a + 6), slice(6 * b, 6 * b + 6)
            H[ia, ia] += C
            H[ib, ib] += C
            H[ia, ib] -= C
            H[ib, ia] -= C
    return H


def swarm(n):
    return np.kron(np.eye(n), A), np.kron(np.eye(n), B), np.kron(np.eye(n), R)


def exact_cost(Q, F, n):
    As, Bs, Rs = swarm(n)
    Acl = As - Bs @ F
    P = sl.solve_discrete_lyapunov(Acl.T, Q + F.T @ Rs @ F)
    return float(np.trace(P))


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(2, 7), reach=st.integers(1, 3), seed=st.integers(0, 2**31))
def test_local_gain_spans_decentralized_to_centralized(n, reach, seed):
    rng = np.random.default_rng(seed)
    Q = chain_weight(rng, n, reach)
    As, Bs, Rs = swarm(n)
    X = sl.solve_discrete_are(As, Bs, Q, Rs)
    F_c = np.linalg.solve(Rs + Bs.T @ X @ Bs, Bs.T @ X @ As)
    # hops reaching every agent: the centralized gain
    F_all = L.local_gain(A, B, R, sp.bsr_array(Q, blocksize=(6, 6)), n)
    assert isinstance(F_all, sp.bsr_array)
    np.testing.assert_allclose(F_all.toarray(), F_c, rtol=1e-8, atol=1e-9 * np.abs(F_c).max())
    # hops = 0: block diagonal, each block the agent's own 6-state DARE
    F0 = L.local_gain(A, B, R, sp.bsr_array(Q, blocksize=(6, 6)), 0)
    assert len(L.block_graph(F0, 3, 6)) == 0
    for i in range(n):
        Qi = Q[6 * i : 6 * i + 6, 6 * i : 6 * i + 6]
        Xi = sl.solve_discrete_are(A, B, Qi, R)
        Fi = np.linalg.solve(R + B.T @ Xi @ B, B.T @ Xi @ A)
        np.testing.assert_allclose(
            F0.toarray()[3 * i : 3 * i + 3, 6 * i : 6 * i + 6],
            Fi,
            rtol=1e-8,
            atol=1e-9 * np.abs(Fi).max(),  # entries far below the block's scale: its rounding
        )
    # every localized gain in between reads only its hops-neighbourhood
    F1 = L.local_gain(A, B, R, Q, 1)
    edges = L.block_graph(F1, 3, 6)
    assert all(0 < abs(i - j) <= reach for i, j in edges)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(3, 9), seed=st.integers(0, 2**31))
def test_probing_equals_the_lyapunov_cost(n, seed):
    rng = np.random.default_rng(seed)
    Q = chain_weight(rng, n, 1)
    F = L.local_gain(A, B, R, Q, 1)
    exact = exact_cost(Q, F.toarray(), n)
    # one colour per agent: exact but for the series' truncation
    whole = L.lqr_cost_sparse(A, B, R, Q, F, exact_max_states=0, distance=n)
    assert whole.method == "probing" and whole.converged and whole.colours == n
    assert abs(whole.J - exact) <= 1e-10 * exact
    # fewer colours: the estimate and its stated error cover the exact value
    c = L.lqr_cost_sparse(A, B, R, Q, F, exact_max_states=0, distance=2)
    assert abs(c.J - exact) <= max(c.error, 1e-10 * exact)
    assert abs(c.J - exact) <= 1e-3 * exact
    # the Lyapunov form below the threshold
    lyap = L.lqr_cost_sparse(A, B, R, Q, F)
    assert lyap.method == "lyapunov" and lyap.error == 0.0
    assert abs(lyap.J - exact) <= 1e-9 * exact


def test_probing_is_exact_for_a_block_diagonal_gain():
    # a block-diagonal closed loop keeps P on Q's pattern: distance 1 separates every coupled pair
    rng = np.random.default_rng(1)
    n = 10
    Q = chain_weight(rng, n, 2)
    F = L.local_gain(A, B, R, Q, 0)
    c = L.lqr_cost_sparse(A, B, R, Q, F, exact_max_states=0, distance=1)
    exact = exact_cost(Q, F.toarray(), n)
    assert abs(c.J - exact) <= 1e-10 * exact


def test_an_unstable_gain_has_infinite_cost_and_negative_margin():
    rng = np.random.default_rng(2)
    Q = chain_weight(rng, 5, 1)
    F = L.local_gain(A, B, R, Q, 1)
    bad = sp.bsr_array(-40.0 * F.toarray(), blocksize=(3, 6))
    c = L.lqr_cost_sparse(A, B, R, Q, bad, exact_max_states=0)
    assert c.J == np.inf and not c.converged
    assert L.lqr_cost_sparse(A, B, R, Q, bad).J == np.inf
    assert L.stability_margin_sparse(A, B, bad, dense_max_states=0) < 0
    assert L.stability_margin_sparse(A, B, bad) < 0


def test_psd_weight_projects_per_term_only_when_needed():
    rng = np.random.default_rng(3)
    H = chain_weight(rng, 8, 2, indefinite=True)
    assert np.linalg.eigvalsh(H)[0] < 0
    w = L.psd_weight(sp.bsr_array(H, blocksize=(6, 6)), 6)
    assert w.projected and w.min_eigenvalue_method == "dense"
    np.testing.assert_allclose(w.min_eigenvalue, np.linalg.eigvalsh(H)[0], rtol=1e-10)
    Hp = w.H.toarray()
    assert np.linalg.eigvalsh(Hp)[0] >= -1e-12 * np.abs(Hp).max()
    assert ((np.abs(Hp) > 0) <= (np.abs(H) > 0)).all()  # no fill-in
    # the same arithmetic through ARPACK
    wa = L.psd_weight(sp.bsr_array(H, blocksize=(6, 6)), 6, dense_max_states=0)
    assert wa.min_eigenvalue_method == "arpack" and wa.projected
    np.testing.assert_allclose(wa.min_eigenvalue, w.min_eigenvalue, rtol=1e-6)
    # a PSD weight is kept as it is
    Hpsd = chain_weight(rng, 8, 2)
    k = L.psd_weight(Hpsd, 6)
    assert not k.projected
    np.testing.assert_array_equal(k.H.toarray(), Hpsd)


def test_sparse_margin_equals_the_dense_one():
    p = scenarios.ring_formation(48, seed=0, duration=600.0)
    sol = rfswarm.rfs_ilqr(p, method="sparse")
    k = p.horizon // 2
    f = p._mixture_at(k, sol.X[k])
    _, _, H = rfswarm.rfs_cost(f, p.desired[k], p.alpha, 2, tol=1e-9, sparse=True)
    Q = 0.5 * L.psd_weight(H, 6).H
    As, Bs = np.kron(np.eye(48), p.A), np.kron(np.eye(48), p.B)
    for hops in (0, 1, 2):
        F = L.local_gain(p.A, p.B, p.R, Q, hops)
        dense = 1 - np.abs(np.linalg.eigvals(As - Bs @ F.toarray())).max()
        arpack = L.stability_margin_sparse(p.A, p.B, F, dense_max_states=0)
        assert abs(arpack - dense) < 1e-9, (hops, arpack, dense)
        assert dense > 0


def test_sparse_execution_equals_the_swarm_law():
    rng = np.random.default_rng(4)
    n = 9
    F = L.local_gain(A, B, R, chain_weight(rng, n, 2), 1)
    x, xb = rng.normal(size=6 * n), rng.normal(size=6 * n)
    ub = rng.normal(size=3 * n)
    u = L.agent_controls_sparse(F, x, xb, ub, 3, 6)
    np.testing.assert_allclose(u, ub - F @ (x - xb), rtol=1e-13, atol=1e-13)
    # an agent whose in-neighbourhood excludes j does not read x_j
    x2 = x.copy()
    x2[6 * 8 : 6 * 9] = np.nan
    u2 = L.agent_controls_sparse(F, x2, xb, ub, 3, 6)
    readers = {int(i) for i, j in L.block_graph(F, 3, 6) if j == 8} | {8}
    for i in range(n):
        assert np.isfinite(u2[3 * i : 3 * i + 3]).all() == (i not in readers)


def test_bad_input_is_named():
    rng = np.random.default_rng(5)
    Q = chain_weight(rng, 4, 1)
    with pytest.raises(ValueError, match="hops"):
        L.local_gain(A, B, R, Q, -1)
    asym = Q.copy()
    asym[0, 7] += 1.0
    with pytest.raises(ValueError, match="Q"):
        L.local_gain(A, B, R, asym, 1)
    with pytest.raises(ValueError, match="Q"):
        L.local_gain(A, B, R, np.where(np.eye(24) > 0, np.nan, Q), 1)
    with pytest.raises(ValueError, match="R"):
        L.local_gain(A, B, np.eye(2), Q, 1)
    F = L.local_gain(A, B, R, Q, 1)
    with pytest.raises(ValueError, match="distance"):
        L.lqr_cost_sparse(A, B, R, Q, F, distance=0)
    with pytest.raises(ValueError, match="tol"):
        L.lqr_cost_sparse(A, B, R, Q, F, tol=0.0)
    with pytest.raises(ValueError, match="F"):
        L.lqr_cost_sparse(A, B, R, Q, F.toarray()[:, :18], exact_max_states=0)
    p = scenarios.star_formation(n_agents=4, seed=0, duration=300.0)
    with pytest.raises(ValueError, match="method"):
        rfswarm.decentralize(p, method="slqr")
    with pytest.raises(ValueError, match="hops"):
        rfswarm.decentralize(p, method="local", hops=(1, -2))
    with pytest.raises(ValueError, match="gammas"):
        rfswarm.decentralize(p, [0.0, 1.0], method="local")
    with pytest.raises(ValueError, match="hessian_tol"):
        rfswarm.decentralize(p, method="local", hessian_tol=-1.0)


@pytest.fixture(scope="module")
def star12():
    p = scenarios.star_formation(n_agents=12, seed=0)
    sol = rfswarm.rfs_ilqr(p, method="dense")
    admm = rfswarm.decentralize(p, method="admm", ilqr_solution=sol)
    local = rfswarm.decentralize(p, method="local", ilqr_solution=sol, hops=(1, 2))
    return p, admm, local


def test_local_at_12_agents_against_the_admm_path(star12):
    p, admm, local = star12
    assert local.method == "local" and local.reference == "centralized"
    # the same centralized gain: the exact Hessian is PSD at the formation, so neither
    # quadratization projects (the local one truncates overlaps below 1e-9 relative)
    assert not admm.hessian_projected and not local.hessian_projected
    assert abs(local.cases[0].J / admm.cases[0].J - 1) < 1e-6
    for c in local.cases:
        assert c.stability_margin > 0 and np.isfinite(c.J)
        assert c.execution_mismatch < 1e-12
    dec_l = local.named_cases()["decentralized"]
    dec_a = admm.named_cases()["decentralized"]
    assert dec_l.hops == 0 and dec_l.block_diagonal and dec_a.block_diagonal
    # the localized design fills each agent's own 3×6 block (216 entries), the ADMM path's
    # block-diagonal gain is sparser inside its blocks (72 entries here); the local one, each agent
    # solving its own problem, loses less (2e-5 against 1e-4 at this seed: docs/large_swarms.md)
    assert dec_l.nnz == 12 * 18 and dec_a.nnz <= dec_l.nnz
    assert dec_l.loss <= dec_a.loss
    assert dec_l.loss < 1e-3
    # both flown gains hold the formation
    assert dec_l.formation_error < 0.05 and dec_a.formation_error < 0.05


def test_local_at_48_agents():
    p = scenarios.ring_formation(48, seed=0)
    sol = rfswarm.decentralize(p, hops=(1, 2))  # auto: local above 12 agents
    assert sol.method == "local" and sol.path is None
    cen, loc, dec = (sol.named_cases()[k] for k in ("centralized", "localized", "decentralized"))
    assert cen is not None and cen.hops is None and sol.reference == "centralized"
    assert loc.hops == 2 and dec.hops == 0 and dec.block_diagonal
    for c in sol.cases:
        assert c.stability_margin > 0
        assert c.loss >= -1e-9  # the centralized gain is optimal for the quadratized problem
        assert c.formation_error < 0.05
        assert c.execution_mismatch < 1e-12
    # the localized gains read only agents within `hops` edges of the Hessian's graph
    H = sol.Q
    G = (np.abs(H.toarray()).reshape(48, 6, 48, 6).sum(axis=(1, 3)) > 0).astype(int)
    reach2 = np.linalg.matrix_power(G, 2) > 0
    for i, j in L.block_graph(loc.F, 3, 6):
        assert reach2[i, j]
    assert loc.nnz < cen.nnz and dec.nnz == 48 * 18


def test_reproduce_above_12_agents_runs_the_ring_with_local_gains(tmp_path):
    from rfswarm.cli import main

    out = tmp_path / "r"
    args = ["reproduce", "--out", str(out), "--agents", "16", "--duration", "300", "--no-plots"]
    assert main([*args, "--hops", "1"]) == 0
    import json

    s = json.loads((out / "summary.json").read_text())
    assert s["n_agents"] == 16 and s["settings"]["scenario"] == "ring"
    assert s["settings"]["method"] == "local" and s["loss_reference"] == "centralized"
    assert s["cases"]["decentralized"]["hops"] == 0
    assert s["cases"]["decentralized"]["block_diagonal"]
    assert [c.get("hops") for c in s["path"]] == [None, 1, 0]
    for name in ("centralized", "localized", "decentralized"):
        assert s["cases"][name]["stability_margin"] > 0


def test_large_swarm_figures(tmp_path):
    from rfswarm import plots

    rng = np.random.default_rng(6)
    n = 60
    F = L.local_gain(A, B, R, chain_weight(rng, n, 2), 1)
    pos = rng.normal(size=(n, 2))
    plots.spy_sampled(F, 3, 6, tmp_path / "spy.png", title="t", agents=20)
    plots.information_graph_sparse(pos, F, 3, 6, tmp_path / "g.png", title="t")
    plots.degree_histogram(F, 3, 6, tmp_path / "d.png", title="t")
    for f in ("spy.png", "g.png", "d.png"):
        assert (tmp_path / f).stat().st_size > 1000
    # every agent of the chain reads its two neighbours on each side (fewer at the ends)
    deg = np.bincount(L.block_graph(F, 3, 6)[:, 0], minlength=n)
    assert deg.max() == 4 and deg.min() == 2


def test_dask_designs_equal_the_local_ones():
    """Needs ``dask[distributed]`` (a test dependency): fails, does not skip, without it."""
    from rfswarm.distributed import dask_client

    rng = np.random.default_rng(7)
    Q = chain_weight(rng, 30, 2)
    with dask_client("local", 2) as (client, where):
        assert "LocalCluster of 2 workers" in where
        for hops in (0, 1, 2):
            here = L.local_gain(A, B, R, Q, hops)
            there = L.local_gain(A, B, R, Q, hops, client=client)
            np.testing.assert_array_equal(there.indptr, here.indptr)
            np.testing.assert_array_equal(there.indices, here.indices)
            np.testing.assert_array_equal(there.data, here.data)
    p = scenarios.ring_formation(16, seed=1, duration=300.0)
    sol = rfswarm.rfs_ilqr(p)
    a = rfswarm.decentralize(p, method="local", ilqr_solution=sol, hops=1, simulate=False)
    b = rfswarm.decentralize(
        p, method="local", ilqr_solution=sol, hops=1, simulate=False, scheduler="local", workers=2
    )
    for ca, cb in zip(a.cases, b.cases):
        assert ca.J == cb.J and ca.stability_margin == cb.stability_margin
        Fa = ca.F.toarray() if hasattr(ca.F, "toarray") else ca.F
        Fb = cb.F.toarray() if hasattr(cb.F, "toarray") else cb.F
        np.testing.assert_array_equal(Fa, Fb)
    with pytest.raises(ValueError, match="scheduler"):
        rfswarm.decentralize(p, method="admm", ilqr_solution=sol, scheduler="local")
    with pytest.raises(ValueError, match="scheduler"):
        rfswarm.decentralize(p, method="local", ilqr_solution=sol, scheduler="")
