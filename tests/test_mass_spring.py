"""The mass–spring example of Lin, Fardad & Jovanović (IEEE TAC 2013, Sec. VI-A) at N = 10.

N unit masses on a line connected by unit springs, position and velocity of every mass as state:
``A = [[0, I], [−T, 0]]`` with ``T = tridiag(−1, 2, −1)``, ``B1 = B2 = [0; I]``, ``Q = I``,
``R = 10 I``, continuous time, weighted ℓ1, ρ = 100. Lin et al. report that as γ grows the
position and velocity blocks ``F = [F_p, F_v]`` of the optimal sparse gain become banded with a
shrinking band and finally diagonal — each mass then uses only its own position and velocity,
a fully decentralized (block-diagonal in mass order) controller — at a performance loss of a few
percent. This test checks exactly that story on the rfswarm path.
"""

from __future__ import annotations

import numpy as np
import pytest

import rfswarm

N = 10
GAMMAS = np.logspace(-4, -1, 7)


def mass_spring(N):
    T = 2 * np.eye(N) - np.eye(N, k=1) - np.eye(N, k=-1)
    A = np.block([[np.zeros((N, N)), np.eye(N)], [-T, np.zeros((N, N))]])
    B = np.vstack([np.zeros((N, N)), np.eye(N)])
    return A, B


def bandwidth(M):
    """max |i − j| over the non-zero entries (−1 for a zero matrix)."""
    i, j = np.nonzero(M)
    return int(np.max(np.abs(i - j))) if i.size else -1


@pytest.fixture(scope="module")
def path():
    A, B = mass_spring(N)
    return rfswarm.sparse_lqr(A, B, np.eye(2 * N), 10 * np.eye(N), GAMMAS, B2=B, time="continuous")


def test_centralized_gain_is_dense(path):
    assert np.count_nonzero(path.F_c) == 2 * N * N


def test_sparsity_and_loss_grow_with_gamma(path):
    nnz = np.array([g.nnz for g in path])
    loss = np.array([g.loss for g in path])
    assert np.all(np.diff(nnz) <= 0), f"nnz along γ: {nnz}"
    assert np.all(np.diff(loss) >= -1e-12), f"loss along γ: {loss}"
    # smallest γ: already sparser than F_c for a negligible loss
    assert nnz[0] < 2 * N * N and loss[0] < 1e-4, (nnz[0], loss[0])
    # largest γ: at most position + velocity of each mass, a loss of a few percent
    assert nnz[-1] <= 2 * N and 0 < loss[-1] < 0.10, (nnz[-1], loss[-1])


def test_gain_becomes_banded_then_diagonal(path):
    bands = []
    for g in path:
        F = np.asarray(g.F)
        Fp, Fv = F[:, :N], F[:, N:]
        bands.append((bandwidth(Fp), bandwidth(Fv)))
    bp, bv = (np.array(b) for b in zip(*bands))
    assert np.all(np.diff(bp) <= 0) and np.all(np.diff(bv) <= 0), f"bandwidths along γ: {bands}"
    # banded but not yet diagonal at intermediate γ: a genuinely localized stage exists
    assert any(0 < p < N - 1 and 0 < v < N - 1 for p, v in bands), f"no banded stage: {bands}"
    # diagonal (≤ 0: an all-zero block also counts) at the largest γ
    assert bp[-1] <= 0 and bv[-1] <= 0, f"not diagonal at γ = {GAMMAS[-1]}: {bands[-1]}"


def test_largest_gamma_is_block_diagonal_in_mass_order(path):
    """Reorder the state mass by mass, [p_1, v_1, p_2, v_2, ...]: F is then block-diagonal with
    1×2 blocks — mass i feeds back only its own position and velocity."""
    F = np.asarray(path.gains[-1].F)
    perm = np.ravel(np.column_stack([np.arange(N), N + np.arange(N)]))
    Fm = F[:, perm]
    for i in range(N):
        off = np.delete(Fm[i], [2 * i, 2 * i + 1])
        assert np.all(off == 0), f"mass {i} uses other masses' states: {Fm[i]}"
    assert path.gains[-1].stability_margin > 0


def test_all_gains_stabilizing_and_polished(path):
    A, B = mass_spring(N)
    for g in path:
        eig = np.linalg.eigvals(A - B @ np.asarray(g.F))
        assert np.max(eig.real) < 0, f"γ = {g.gamma}: not stabilizing"
        assert np.isfinite(g.J) and g.J >= path.J_c * (1 - 1e-12)
        # the structured optimum: first-order optimal on its pattern
        assert g.polish_gradient <= 1e-6 * path.J_c, (
            f"γ = {g.gamma}: polish gradient {g.polish_gradient}"
        )
