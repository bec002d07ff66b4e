"""The proximal Newton γ path (``sparse_lqr(method="newton")``, the default) against the ADMM path
(``method="admm"``, itself checked against the NumPy reference in ``test_sparse_lqr.py``), and
the optimality conditions of the ℓ1 problem at every gain it returns, recomputed here in NumPy.

Both methods solve the same problem, so where both reach its optimality conditions they must find
the same sparsity pattern up to a few entries (the reweighted ℓ1 is not convex: near an entry that
is about to be thresholded two iterations may settle on either side) and, on the same pattern,
the same polished J. ADMM's default stopping test (``‖F − G‖, ‖G − G_old‖ < eps``) can stop
well before that — at a relative subgradient residual of 10⁻³–10⁻² on some of these problems,
with a different pattern — so ADMM runs here with a tight ``eps`` and the comparison uses the
γ values where its reported ``optimality`` is below ``OPT``.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rfswarm
from reference.sparse_lqr import lqr_cost_ref
from test_sparse_lqr import (
    NO_SHRINK,
    TIMES,
    cw_swarm_problem,
    lqr_gain_ref,
    margin_of,
    mass_spring,
    problems,
    relative_gammas,
)

J_RTOL = 1e-6  # polished J on equal patterns (both polish to the rounding floor of ∇J on S)
FEW = 3  # entries by which two converged patterns may differ
OPT = 1e-4  # the relative subgradient residual at which a gain counts as optimal (Newton's tol)
ADMM_TIGHT = dict(method="admm", eps=1e-8, max_iter=2000)


def subgradient_residual(F, grad, gamma, W):
    """The relative subgradient residual of min J + γ Σ W|F| at F (entries), as documented on
    ``SparseGain.optimality`` (without the J_c/‖F_c‖ floor, added by the caller)."""
    on = F != 0
    r = np.where(on, grad + gamma * W * np.sign(F), np.maximum(np.abs(grad) - gamma * W, 0.0))
    scale = np.linalg.norm(grad) + gamma * np.linalg.norm(W[on])
    return float(np.linalg.norm(r)), float(scale)


def compare_paths(newton, admm, desc):
    """Converged γ of both: nnz within FEW, and J within J_RTOL where the patterns are equal.
    Returns the number of γ compared and the number with equal patterns."""
    compared = equal = 0
    for gn, ga in zip(newton, admm):
        where = f"{desc} γ={gn.gamma:.4g}"
        assert gn.gamma == ga.gamma
        # both at the optimality conditions (ADMM's own eps test on F − G may still be unmet)
        if not (gn.converged and gn.polish_converged and ga.polish_converged):
            continue
        if not (gn.optimality <= OPT and ga.optimality <= OPT and np.isfinite(ga.J)):
            continue
        compared += 1
        assert abs(gn.nnz - ga.nnz) <= FEW, f"{where}: nnz Newton {gn.nnz} vs ADMM {ga.nnz}"
        if np.array_equal(np.asarray(gn.F) != 0, np.asarray(ga.F) != 0):
            equal += 1
            assert abs(gn.J - ga.J) <= J_RTOL * ga.J, f"{where}: J {gn.J!r} vs {ga.J!r}"
    return compared, equal


@pytest.mark.parametrize("time", TIMES)
@settings(max_examples=6, phases=NO_SHRINK, deadline=None)
@given(data=st.data())
def test_newton_path_equals_admm_path(time, data):
    A, B, Q, R, B2, desc = data.draw(problems(time))
    gammas = relative_gammas(A, B, Q, R, B2, time, [0.0, 0.01, 0.1, 1.0])
    newton = rfswarm.sparse_lqr(A, B, Q, R, gammas, B2=B2, time=time)
    admm = rfswarm.sparse_lqr(A, B, Q, R, gammas, B2=B2, time=time, **ADMM_TIGHT)
    assert newton.method == "newton" and admm.method == "admm"
    compared, equal = compare_paths(newton, admm, desc)
    assert compared >= 1 and equal >= 1, f"{desc}: {compared} γ compared, {equal} equal"  # γ = 0
    for g in newton:
        if np.isfinite(g.J):
            assert margin_of(A, B, np.asarray(g.F), time) > 0, f"{desc} γ={g.gamma:.3g}"


@pytest.mark.parametrize("time", TIMES)
@settings(max_examples=10, phases=NO_SHRINK, deadline=None)
@given(data=st.data())
def test_newton_gains_satisfy_the_l1_optimality_conditions(time, data):
    """Unpolished (``polish=False``: the returned gain is the ℓ1 iterate itself), plain and
    weighted ℓ1: the subgradient residual recomputed from F, with ∇J from the reference's
    Gramians, equals the reported ``optimality`` and is below ``tol`` on every converged γ whose
    loss J can resolve."""
    A, B, Q, R, B2, desc = data.draw(problems(time))
    penalty = data.draw(st.sampled_from(["l1", "weighted_l1"]))
    reps = 1e-3
    F_c = lqr_gain_ref(A, B, Q, R, time)
    J_c, _ = lqr_cost_ref(A, B, Q, R, F_c, B2=B2, time=time)
    unit = 1e-8 * J_c / np.linalg.norm(F_c)
    scale = J_c / (np.abs(F_c).sum() if penalty == "l1" else F_c.size)
    gammas = scale * np.array([0.01, 0.1, 1.0])
    # 1e-6 is at the rounding floor of ∇J on some drawn problems (there the γ ends when the
    # predicted decrease is below the objective's rounding, as documented); 1e-5 is above it
    tol = 1e-5
    path = rfswarm.sparse_lqr(
        A, B, Q, R, gammas, B2=B2, time=time, penalty=penalty, polish=False, tol=tol,
        reweight_eps=reps,
    )  # fmt: skip
    checked = 0
    for g in path:
        F = np.asarray(g.F)
        J, grad = lqr_cost_ref(A, B, Q, R, F, B2=B2, time=time)
        W = 1.0 / (np.abs(F) + reps) if penalty == "weighted_l1" else np.ones_like(F)
        res, sc = subgradient_residual(F, grad, g.gamma, W)
        mine = res / (sc + unit)
        where = f"{desc} {penalty} γ={g.gamma:.3g}"
        assert abs(mine - g.optimality) <= 1e-6 * max(mine, 1e-8) + 1e-12, (
            f"{where}: optimality {g.optimality:.3e}, recomputed {mine:.3e}"
        )
        if g.converged and g.loss > 1e-9:
            # (below a loss of 1e-9 J cannot resolve the penalty's share: the step may stop at
            # the objective's rounding with a larger relative residual)
            checked += 1
            assert mine <= tol, f"{where}: residual {mine:.3e} > tol"
            assert margin_of(A, B, F, time) > 0, where
            assert abs(g.J - J) <= 1e-8 * J, f"{where}: J {g.J} vs {J}"
    assert checked >= 1, f"{desc}: no converged γ"


def test_mass_spring_paths_agree():
    """Lin et al.'s mass–spring chain (N = 10, continuous, weighted ℓ1): the same path by both
    methods, and the fully decentralized end (each mass its own position and velocity)."""
    A, B = mass_spring(10)
    Q, R = np.eye(20), 10 * np.eye(10)
    gammas = np.logspace(-4, -1, 7)
    newton = rfswarm.sparse_lqr(A, B, Q, R, gammas, B2=B, time="continuous")
    admm = rfswarm.sparse_lqr(A, B, Q, R, gammas, B2=B, time="continuous", **ADMM_TIGHT)
    assert all(g.converged for g in newton), [(g.gamma, g.iterations) for g in newton]
    compared, equal = compare_paths(newton, admm, "mass-spring N=10")
    assert compared >= 3 and equal >= 3, (compared, equal)
    assert newton.gains[-1].nnz <= 20


def test_cw_swarm_paths_agree():
    """A 4-agent CW swarm (24 states, complete-graph coupling; the benchmark's problem at a size
    where ADMM with a tight eps takes seconds, not minutes): the same patterns and polished J
    where both are optimal, every Newton gain converged and optimal — also at the largest γ,
    where ADMM stalls at a relative residual near 0.3."""
    A, B, Q, R = cw_swarm_problem(4)
    B2 = np.eye(A.shape[0])
    gammas = relative_gammas(A, B, Q, R, B2, "discrete", np.logspace(-7, -2, 8))
    newton = rfswarm.sparse_lqr(A, B, Q, R, gammas)
    admm = rfswarm.sparse_lqr(A, B, Q, R, gammas, **ADMM_TIGHT)
    assert all(g.converged for g in newton), [(g.gamma, g.iterations) for g in newton]
    # optimal to OPT, except where the penalty's share is below the rounding of J (a loss below
    # 1e-9 at the smallest γ): the step stops there at the objective's rounding
    assert all(g.optimality <= OPT for g in newton if g.loss > 1e-9), [
        (g.gamma, g.loss, g.optimality) for g in newton
    ]
    compared, equal = compare_paths(newton, admm, "CW 4 agents")
    assert compared >= 2 and equal >= 2, (compared, equal)
    assert newton.gains[-1].nnz <= np.count_nonzero(newton.F_c) / 4


@pytest.mark.parametrize("time", TIMES)
def test_block_sparsity_by_newton(time):
    """Block ℓ1 (``block=(r, c)``): whole blocks vanish, the patterns match ADMM's."""
    from test_sparse_lqr import random_problem

    A, B, Q, R, B2 = random_problem(20261212, 6, 4, time, b2=True)
    F_c = lqr_gain_ref(A, B, Q, R, time)
    J_c, _ = lqr_cost_ref(A, B, Q, R, F_c, B2=B2, time=time)
    gammas = J_c / 6 * np.array([0.01, 0.3, 3.0])
    kw = dict(B2=B2, time=time, block=(2, 3))
    newton = rfswarm.sparse_lqr(A, B, Q, R, gammas, **kw)
    admm = rfswarm.sparse_lqr(A, B, Q, R, gammas, **ADMM_TIGHT, **kw)
    for g in newton:
        F = np.asarray(g.F)
        for i in range(0, 4, 2):
            for j in range(0, 6, 3):
                blk = F[i : i + 2, j : j + 3]
                assert np.all(blk != 0) or np.all(blk == 0), f"γ={g.gamma:.3g}: {blk}"
    compared, equal = compare_paths(newton, admm, f"{time} block (2, 3)")
    assert compared >= 1 and equal >= 1
    assert newton.gains[-1].nnz_blocks < 4


def test_paper_star_path_by_both_methods():
    """The paper's 12-agent star, the reproduction's γ path (``decentralize(method="admm")``) by
    both solvers from one iLQR solution. ADMM's default stopping test ends most γ of this path
    at relative subgradient residuals of 10⁻³–0.9, so its patterns are not the optimality
    conditions' and the paths are compared where that is meaningful: at every γ the Newton gain
    is at least as close to optimal as ADMM's (and within ``tol`` wherever its loss is above J's
    rounding), both paths sparsify monotonically from the same centralized gain to the same fully
    decentralized one (72 entries: each agent's own position and velocity per axis, J within
    1e-6), and every Newton gain is stabilizing — also at the largest γ, where ADMM stops at its
    iteration cap with 36 entries that do not stabilize."""
    from rfswarm import decentralize, rfs_ilqr
    from rfswarm.scenarios import star_formation

    problem = star_formation()
    sol = rfs_ilqr(problem)
    paths = {
        pm: decentralize(
            problem, method="admm", path_method=pm, ilqr_solution=sol, simulate=False
        ).path
        for pm in ("newton", "admm")
    }
    newton, admm = paths["newton"], paths["admm"]
    assert newton.method == "newton" and admm.method == "admm"
    np.testing.assert_array_equal(newton.F_c, admm.F_c)
    for gn, ga in zip(newton, admm):
        where = f"γ={gn.gamma:.3g}"
        assert gn.stability_margin > 0 and gn.converged, where
        assert gn.optimality <= ga.optimality * (1 + 1e-6) or gn.optimality <= OPT, (
            f"{where}: Newton {gn.optimality:.2e}, ADMM {ga.optimality:.2e}"
        )
        if gn.loss > 1e-9:
            assert gn.optimality <= OPT, f"{where}: {gn.optimality:.2e}"
    for p in (newton, admm):
        nnz = [g.nnz for g in p if g.stability_margin > 0]
        assert all(a >= b for a, b in zip(nnz, nnz[1:])), f"{p.method}: {nnz}"
    dn = next(g for g in newton if g.nnz == 72)
    da = next(g for g in admm if g.nnz == 72)
    np.testing.assert_array_equal(np.asarray(dn.F) != 0, np.asarray(da.F) != 0)
    assert abs(dn.J - da.J) <= J_RTOL * da.J, (dn.J, da.J)
    assert newton.gains[-1].nnz == 72 and newton.gains[-1].stability_margin > 0
