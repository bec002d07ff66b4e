"""Truncated RFS cost ``rfs_cost(f, g, alpha, derivatives, *, l2_weight, tol, sparse)``: the error
bounds of the truncation, the drop rule itself (against the NumPy reference over the same kept
pairs), the per-agent reduction of the α term, the block-sparse Hessian, the unchanged exact
kernel at ``tol = 0`` and the checks of the new arguments."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse
from hypothesis import assume, event, given, settings
from hypothesis import strategies as st

import rfswarm
from reference.rfs_cost import log_cross_ref, rfs_cost_terms_ref
from reference.rfs_cost_tol import (
    kept_pairs,
    near_threshold,
    pair_table,
    quadratic_term_ref,
    rounding_floors,
    tol_bounds,
    truncated_cost_ref,
)
from rfswarm import _core
from strategies import assert_close, finite_floats, min_std, mixture_pairs

DIMS = (1, 2, 3, 4, 5, 6)
RTOL = 1e-9  # rfswarm vs the reference over the same pairs, norm-relative
BOUND_SLACK = 1e-9  # relative slack on the guaranteed bounds (rounding of the bounds themselves)

SETTINGS = settings(max_examples=40, deadline=None)

# 0 or a normal number: a subnormal weight makes every term subnormal, where the rounding is no
# longer relative
l2_weights = st.one_of(st.just(0.0), st.just(1.0), finite_floats(1e-3, 5.0))
alphas = st.one_of(st.just(0.0), finite_floats(1e-3, 5.0))
tols = st.floats(-12.0, -2.0).map(lambda e: 10.0**e)
cov_modes = st.sampled_from([None, "same", "per_mixture"])


def gm(arrs):
    return rfswarm.GaussianMixture(*arrs)


@st.composite
def spread_pairs(draw, equal_covs=None, max_n=8):
    """Two mixtures (f, g) of one dimension d in 1..6 (:func:`strategies.mixture_pairs`) whose means
    (drawn in [-3, 3]) are scaled by k σ, k in [0, 30] and σ the smallest standard deviation:
    components up to ~90 σ from the origin, so that the truncation drops pairs (and keeps
    others).  ``equal_covs``: as in mixture_pairs, or "any" to draw the case."""
    mode = draw(cov_modes) if equal_covs == "any" else equal_covs
    f, g = draw(mixture_pairs(dims=DIMS, equal_covs=mode, max_n=max_n))
    k = draw(finite_floats(0.0, 30.0))
    s = k * min_std(f[2], g[2])
    return (f[0], f[1] * s, f[2]), (g[0], g[1] * s, g[2])


def count_dropped(f, g, l2_weight, tol):
    """(dropped f-f, dropped f-g, dropped g-g) under the drop rule of the reference."""
    kp = kept_pairs(*f, *g, l2_weight, tol)
    jf, jg = f[0].shape[0], g[0].shape[0]
    return (
        jf * (jf - 1) // 2 - len(kp.ff),
        jf * jg - len(kp.fg),
        jg * (jg - 1) // 2 - len(kp.gg),
    )


def block_row_norms(E, J, d):
    """Σ_b ‖E[a, b]‖₂ over the d x d blocks of each block row a of a (J d, J d) matrix: (J,)."""
    return np.array(
        [
            sum(np.linalg.norm(E[a * d : (a + 1) * d, b * d : (b + 1) * d], 2) for b in range(J))
            for a in range(J)
        ]
    )


def check_vs_ref(out, ref, floors, what, rtol=RTOL):
    """(value, grad, hess) against a reference triple: rtol relative plus the absolute floors of
    :func:`reference.rfs_cost_tol.rounding_floors` (per component; their 2-norm for the arrays)."""
    fv, fg, fh = floors
    atol = (fv, float(np.linalg.norm(fg)), float(np.linalg.norm(fh)))
    for k, name in enumerate(("value", "grad", "hess")[: len(out)]):
        assert_close(out[k], ref[k], rtol, atol[k], what=f"{what} {name}")


# ----------------------------------------------------------------------------------------------
# the oracle: exact at tol = 0, within its own bounds at tol > 0
# ----------------------------------------------------------------------------------------------


@SETTINGS
@given(spread_pairs(equal_covs="any"), alphas, l2_weights)
def test_reference_at_tol_zero_is_the_exact_cost(pair, alpha, lam):
    f, g = pair
    t = rfs_cost_terms_ref(*f, *g)
    exact = [
        lam * (t["ff"][k] + t["gg"][k] - 2.0 * t["fg"][k]) - alpha * t["log"][k] for k in range(3)
    ]
    floors = rounding_floors(*f, *g, alpha, lam)
    check_vs_ref(truncated_cost_ref(*f, *g, alpha, lam, 0.0), exact, floors, "reference tol=0")
    lc = log_cross_ref(*f, *g)
    check_vs_ref(
        quadratic_term_ref(*f, *g, alpha),
        [-alpha * lc[k] for k in range(3)],
        floors,
        "reference quadratic term",
    )
    kp = kept_pairs(*f, *g, lam, 0.0)
    assert count_dropped(f, g, lam, 0.0) == (0, 0, 0), kp


@SETTINGS
@given(spread_pairs(equal_covs="any"), alphas, l2_weights, tols)
def test_reference_truncation_within_bounds(pair, alpha, lam, tol):
    f, g = pair
    exact = truncated_cost_ref(*f, *g, alpha, lam, 0.0)
    trunc = truncated_cost_ref(*f, *g, alpha, lam, tol)
    _check_bounds(f, g, alpha, lam, tol, trunc, exact, "reference")


def _check_bounds(f, g, alpha, lam, tol, trunc, exact, what):
    """(V), (G), (H) of the truncation, with slack for rounding only."""
    jf, d = f[1].shape
    bv, bg, bh = tol_bounds(*f, *g, lam, tol)
    fv, fg, fh = rounding_floors(*f, *g, alpha, lam)
    dv = abs(trunc[0] - exact[0])
    assert dv <= bv * (1 + BOUND_SLACK) + fv, f"{what} (V): {dv:.3e} > {bv:.3e} + {fv:.1e}"
    dg = np.linalg.norm((np.asarray(trunc[1]) - exact[1]).reshape(jf, d), axis=1)
    bad = dg > bg * (1 + BOUND_SLACK) + fg
    assert not bad.any(), f"{what} (G): components {np.flatnonzero(bad)}: {dg[bad]} > {bg[bad]}"
    dh = block_row_norms(np.asarray(trunc[2]) - exact[2], jf, d)
    bad = dh > bh * (1 + BOUND_SLACK) + fh
    assert not bad.any(), f"{what} (H): block rows {np.flatnonzero(bad)}: {dh[bad]} > {bh[bad]}"


# ----------------------------------------------------------------------------------------------
# rfswarm: the bounds, and the drop rule as stated
# ----------------------------------------------------------------------------------------------


@SETTINGS
@given(spread_pairs(equal_covs="any"), alphas, l2_weights, tols)
def test_truncation_within_bounds(pair, alpha, lam, tol):
    f, g = pair
    F, G = gm(f), gm(g)
    exact = rfswarm.rfs_cost(F, G, alpha, 2, l2_weight=lam, tol=0.0)
    trunc = rfswarm.rfs_cost(F, G, alpha, 2, l2_weight=lam, tol=tol)
    event(f"dropped pairs: {'some' if sum(count_dropped(f, g, lam, tol)) else 'none'}")
    assert isinstance(trunc[0], float)
    n = f[1].size
    assert trunc[1].shape == (n,) and trunc[2].shape == (n, n)
    _check_bounds(f, g, alpha, lam, tol, trunc, exact, "rfs_cost")


@SETTINGS
@given(spread_pairs(equal_covs="any"), alphas, l2_weights, tols)
def test_truncation_applies_the_drop_rule(pair, alpha, lam, tol):
    """Not just some truncation within the bounds: exactly the kept pairs of the stated rule (and
    the exact α term), at every derivative level."""
    f, g = pair
    assume(not near_threshold(pair_table(*f, *g, lam), tol))
    dropped = count_dropped(f, g, lam, tol)
    event(f"dropped ff/fg/gg: {tuple(int(x > 0) for x in dropped)}")
    ref = truncated_cost_ref(*f, *g, alpha, lam, tol)
    floors = rounding_floors(*f, *g, alpha, lam)
    F, G = gm(f), gm(g)
    out = rfswarm.rfs_cost(F, G, alpha, 2, l2_weight=lam, tol=tol)
    check_vs_ref(out, ref, floors, f"tol={tol:.2e}, dropped {dropped}")
    v1, g1 = rfswarm.rfs_cost(F, G, alpha, 1, l2_weight=lam, tol=tol)
    check_vs_ref((v1, g1), ref, floors, "derivatives=1")
    v0 = rfswarm.rfs_cost(F, G, alpha, 0, l2_weight=lam, tol=tol)
    assert isinstance(v0, float)
    check_vs_ref((v0,), ref, floors, "derivatives=0")


def _dropping_case():
    """A fixed 2-D case in which tol = 1e-2 drops f-f, f-g and g-g pairs and keeps others, none of
    them near the threshold (c ψ / (tol θ) is at least a factor 1.45 from 1 for every pair)."""
    f = (
        np.array([1.0, 0.8, 1.2, 1.0]),
        np.array([[0.0, 0.0], [1.0, 0.0], [7.0, 0.0], [8.0, 0.0]]),
        np.stack([np.eye(2), 0.8 * np.eye(2), np.diag([1.2, 0.9]), np.eye(2)]),
    )
    g = (
        np.array([1.0, 1.1, 0.9]),
        np.array([[0.5, 0.5], [7.5, 0.0], [3.5, 4.0]]),
        np.stack([np.eye(2)] * 3),
    )
    return f, g, 1e-2


def test_pairs_are_dropped_in_a_fixed_case():
    f, g, tol = _dropping_case()
    alpha, lam = 0.3, 1.0
    pairs = pair_table(*f, *g, lam)
    assert not near_threshold(pairs, tol, rel=0.3)
    kp = kept_pairs(*f, *g, lam, tol)
    # the rule by hand: these pairs have c ψ(r) <= tol θ, all others do not
    assert sorted(kp.ff) == [(0, 1), (1, 2), (2, 3)]
    assert sorted(set((a, b) for a in range(4) for b in range(3)) - set(kp.fg)) == [
        (0, 1),
        (1, 1),
        (3, 0),
    ]
    assert sorted(kp.gg) == [(0, 2), (1, 2)]

    F, G = gm(f), gm(g)
    exact = rfswarm.rfs_cost(F, G, alpha, 2, l2_weight=lam)
    trunc = rfswarm.rfs_cost(F, G, alpha, 2, l2_weight=lam, tol=tol)
    ref = truncated_cost_ref(*f, *g, alpha, lam, tol)
    floors = rounding_floors(*f, *g, alpha, lam)
    check_vs_ref(trunc, ref, floors, "fixed case")
    # the dropped pairs make a difference far above the comparison tolerance ...
    fv, fg, fh = floors
    assert abs(trunc[0] - exact[0]) > 10 * (RTOL * abs(ref[0]) + fv)
    assert np.linalg.norm(trunc[1] - exact[1]) > 10 * (
        RTOL * np.linalg.norm(ref[1]) + np.linalg.norm(fg)
    )
    assert np.linalg.norm(trunc[2] - exact[2]) > 10 * (
        RTOL * np.linalg.norm(ref[2]) + np.linalg.norm(fh)
    )
    # ... the dropped f-f pairs leave exactly zero off-diagonal blocks ...
    for a, b in [(0, 2), (0, 3), (1, 3)]:
        assert not trunc[2][2 * a : 2 * a + 2, 2 * b : 2 * b + 2].any()
        assert not trunc[2][2 * b : 2 * b + 2, 2 * a : 2 * a + 2].any()
    # ... and stay within the bounds
    _check_bounds(f, g, alpha, lam, tol, trunc, exact, "fixed case")
    H = rfswarm.rfs_cost(F, G, alpha, 2, l2_weight=lam, tol=tol, sparse=True)[2]
    assert H.indices.size == 4 + 2 * 3  # of the 16 blocks of a dense 4 x 4 block matrix


# ----------------------------------------------------------------------------------------------
# the α term: one quadratic per agent
# ----------------------------------------------------------------------------------------------


@SETTINGS
@given(
    cov_modes.flatmap(lambda mode: mixture_pairs(dims=DIMS, equal_covs=mode)),
    finite_floats(0.01, 5.0),
    tols,
    st.sampled_from([0.0, 1e3, -1e3]),
)
def test_per_agent_reduction_equals_pairwise_sum(pair, alpha, tol, offset):
    """l2_weight = 0, tol > 0: only the reduced α term remains (every pair has c_p = 0 and is
    dropped); it must equal the pairwise sum, also with every mean shifted 1e3 from the origin,
    where the per-agent quadratic is assembled from large coordinates with O(1) differences."""
    f, g = pair
    f = (f[0], f[1] + offset, f[2])
    g = (g[0], g[1] + offset, g[2])
    ref = quadratic_term_ref(*f, *g, alpha)
    floors = rounding_floors(*f, *g, alpha, 0.0)
    out = rfswarm.rfs_cost(gm(f), gm(g), alpha, 2, l2_weight=0.0, tol=tol)
    check_vs_ref(out, ref, floors, f"alpha term, offset {offset:g}")
    v0 = rfswarm.rfs_cost(gm(f), gm(g), alpha, 0, l2_weight=0.0, tol=tol)
    check_vs_ref((v0,), ref, floors, "alpha term, derivatives=0")


# ----------------------------------------------------------------------------------------------
# the block-sparse Hessian
# ----------------------------------------------------------------------------------------------


def _stored_blocks(H):
    """The (block row, block column) positions stored in a BSR matrix, as a list."""
    return [
        (row, int(col))
        for row in range(H.indptr.size - 1)
        for col in H.indices[H.indptr[row] : H.indptr[row + 1]]
    ]


def _check_bsr(H, jf, d):
    assert isinstance(H, scipy.sparse.bsr_array), type(H)
    assert H.blocksize == (d, d)
    assert H.shape == (jf * d, jf * d)
    assert H.data.shape == (H.indices.size, d, d)


@SETTINGS
@given(spread_pairs(equal_covs="any"), alphas, l2_weights)
def test_sparse_hessian_at_tol_zero_keeps_every_pair(pair, alpha, lam):
    f, g = pair
    jf, d = f[1].shape
    F, G = gm(f), gm(g)
    dense = rfswarm.rfs_cost(F, G, alpha, 2, l2_weight=lam)
    sp = rfswarm.rfs_cost(F, G, alpha, 2, l2_weight=lam, tol=0.0, sparse=True)
    H = sp[2]
    _check_bsr(H, jf, d)
    blocks = _stored_blocks(H)
    # every f–f pair couples two components through the L2² term; without it (λ = 0) only the
    # block-diagonal quadratic term is left
    want = jf * jf if lam > 0 else jf
    assert len(blocks) == want and len(set(blocks)) == want
    floors = rounding_floors(*f, *g, alpha, lam)
    check_vs_ref((sp[0], sp[1], H.toarray()), dense, floors, "sparse tol=0", rtol=1e-10)


@SETTINGS
@given(spread_pairs(equal_covs="any"), alphas, l2_weights, tols)
def test_sparse_hessian_stores_the_kept_pairs(pair, alpha, lam, tol):
    f, g = pair
    assume(not near_threshold(pair_table(*f, *g, lam), tol))
    jf, d = f[1].shape
    F, G = gm(f), gm(g)
    dense = rfswarm.rfs_cost(F, G, alpha, 2, l2_weight=lam, tol=tol, sparse=False)
    sp = rfswarm.rfs_cost(F, G, alpha, 2, l2_weight=lam, tol=tol, sparse=True)
    H = sp[2]
    _check_bsr(H, jf, d)
    kp = kept_pairs(*f, *g, lam, tol)
    expected = {(a, a) for a in range(jf)}
    expected |= {(a, b) for a, b in kp.ff} | {(b, a) for a, b in kp.ff}
    blocks = _stored_blocks(H)
    event(f"stored blocks: {'all' if len(blocks) == jf * jf else 'fewer'}")
    assert len(blocks) == jf + 2 * len(kp.ff), (len(blocks), jf, len(kp.ff))
    assert set(blocks) == expected
    floors = rounding_floors(*f, *g, alpha, lam)
    check_vs_ref((sp[0], sp[1], H.toarray()), dense, floors, "sparse vs dense", rtol=1e-10)


# ----------------------------------------------------------------------------------------------
# tol = 0, sparse = False: the previous kernel, bit for bit
# ----------------------------------------------------------------------------------------------


@SETTINGS
@given(
    cov_modes.flatmap(lambda mode: mixture_pairs(dims=DIMS, equal_covs=mode)),
    alphas,
    l2_weights,
    st.sampled_from([0, 1, 2]),
)
def test_tol_zero_is_the_previous_kernel_bit_for_bit(pair, alpha, lam, k):
    f, g = pair
    F, G = gm(f), gm(g)
    # exactly the call python/rfswarm/distance.py made before tol and sparse existed
    prev = _core.rfs_cost_mix(F._handle(), G._handle(), float(alpha), k, float(lam), G.self_inner())
    for kwargs in ({}, {"tol": 0.0}, {"tol": 0}, {"tol": 0.0, "sparse": False}, {"sparse": False}):
        out = rfswarm.rfs_cost(F, G, alpha, k, l2_weight=lam, **kwargs)
        if k == 0:
            assert isinstance(out, float)
            assert out == prev[0], kwargs
            continue
        assert len(out) == k + 1, kwargs
        assert out[0] == prev[0], kwargs
        for j in range(1, k + 1):
            assert isinstance(out[j], np.ndarray), kwargs
            assert np.array_equal(out[j], prev[j]), (kwargs, j)


# ----------------------------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------------------------


def _small_pair():
    f = rfswarm.GaussianMixture(
        np.ones(2), np.array([[0.0, 0.0], [1.0, 0.5]]), np.stack([np.eye(2)] * 2)
    )
    g = rfswarm.GaussianMixture(np.ones(1), np.array([[0.5, 0.0]]), np.eye(2)[None])
    return f, g


@pytest.mark.parametrize("tol", [-1.0, -1, -1e-300, math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("k", [0, 2])
def test_bad_tol_is_a_value_error(tol, k):
    f, g = _small_pair()
    with pytest.raises(ValueError, match="tol"):
        rfswarm.rfs_cost(f, g, 0.5, k, tol=tol)
    with pytest.raises(ValueError, match="tol"):
        rfswarm.rfs_cost(f, g, 0.5, k, tol=tol, sparse=True)


@pytest.mark.parametrize("sparse", ["yes", None, 1, 0.0])
@pytest.mark.parametrize("tol", [0.0, 1e-6])
def test_non_bool_sparse_is_a_type_error(sparse, tol):
    f, g = _small_pair()
    with pytest.raises(TypeError, match="sparse"):
        rfswarm.rfs_cost(f, g, 0.5, 2, tol=tol, sparse=sparse)
