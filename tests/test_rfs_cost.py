"""RFS cost, squared L2 distance and Cauchy-Schwarz divergence of rfswarm against the NumPy
reference, finite differences and exact identities."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, note
from hypothesis import strategies as st
from scipy.integrate import quad

import rfswarm
from reference.rfs_cost import (
    cs_divergence_ref,
    cs_divergence_scale,
    inner_ff_ref,
    l2_ref,
    mixture_eval_ref,
    rfs_cost_ref,
    rfs_cost_scale,
)
from reference.rfs_cost_vectorized import rfs_cost_vectorized
from strategies import alphas, assert_close, min_std, mixture_arrays, mixture_pairs

RTOL = 1e-9  # Rust vs reference, norm-relative
FLOOR = 1e-12  # absolute floor, relative to the magnitude of the terms


def gm(arrs):
    return rfswarm.GaussianMixture(*arrs)


def with_means(arrs, means_flat):
    w, m, P = arrs
    return rfswarm.GaussianMixture(w, np.asarray(means_flat, float).reshape(m.shape), P)


def check_against(out, ref, scale, what):
    value, grad, hess = out
    rv, rg, rh = ref
    sv, sg, sh = scale
    assert isinstance(value, float), f"{what}: value is {type(value)}, expected float"
    assert_close(value, rv, RTOL, FLOOR * sv, what=f"{what} value")
    assert_close(grad, rg, RTOL, FLOOR * sg, what=f"{what} grad")
    assert_close(hess, rh, RTOL, FLOOR * sh, what=f"{what} hess")


def fd_gradient(fun, x, h):
    """Fourth-order central differences (5-point stencil) of a scalar or vector function."""
    cols = []
    for k in range(x.size):
        e = np.zeros_like(x)
        e[k] = h
        cols.append(
            (
                -np.asarray(fun(x + 2 * e))
                + 8 * np.asarray(fun(x + e))
                - 8 * np.asarray(fun(x - e))
                + np.asarray(fun(x - 2 * e))
            )
            / (12 * h)
        )
    return np.stack(cols, axis=-1)


def fd_in_means(fun, f, g):
    """Finite differences (:func:`fd_gradient`) of ``fun(x)`` in the stacked means x of f, with the
    step h = 1e-3 σ, σ the smallest standard deviation of f and g: (the differences, σ)."""
    sigma = min_std(f[2], g[2])
    return fd_gradient(fun, f[1].reshape(-1), 1e-3 * sigma), sigma


def cs_scale(f, g):
    """Magnitudes of the terms of CS = -ln a + ln b / 2 + ln c / 2 and of their derivatives."""
    return cs_divergence_scale(*f, *g)


# ----------------------------------------------------------------------------------------------
# the oracle itself: the loop reference vs finite differences, and the vectorized baseline
# ----------------------------------------------------------------------------------------------


@given(mixture_pairs(max_n=4), alphas)
def test_reference_derivatives_match_finite_differences(pair, alpha):
    f, g = pair
    w, m, P = f
    fd_grad, sigma = fd_in_means(
        lambda x: rfs_cost_ref(w, x.reshape(m.shape), P, *g, alpha)[0], f, g
    )
    fd_hess, _ = fd_in_means(lambda x: rfs_cost_ref(w, x.reshape(m.shape), P, *g, alpha)[1], f, g)
    v, gr, H = rfs_cost_ref(*f, *g, alpha)
    sv, _, _ = rfs_cost_scale(*f, *g, alpha)
    assert_close(fd_grad, gr, 1e-7, 1e-10 * sv / sigma, "reference grad vs FD")
    assert_close(
        fd_hess, H, 1e-7, 1e-10 * math.sqrt(m.size) * sv / sigma**2, "reference hess vs FD"
    )


@given(mixture_pairs(), alphas, st.sampled_from([None, "same", "per_mixture"]))
def test_vectorized_matches_reference(pair, alpha, equal):
    f, g = pair
    if equal == "same":
        f = (f[0], f[1], np.broadcast_to(f[2][0], f[2].shape).copy())
        g = (g[0], g[1], np.broadcast_to(f[2][0], g[2].shape).copy())
    elif equal == "per_mixture":
        f = (f[0], f[1], np.broadcast_to(f[2][0], f[2].shape).copy())
        g = (g[0], g[1], np.broadcast_to(g[2][0], g[2].shape).copy())
    ref = rfs_cost_ref(*f, *g, alpha)
    scale = rfs_cost_scale(*f, *g, alpha)
    out = rfs_cost_vectorized(*f, *g, alpha, derivatives=2)
    for k, name in enumerate(("value", "grad", "hess")):
        assert_close(out[k], ref[k], RTOL, FLOOR * scale[k], what=f"vectorized {name}")
    v1, g1 = rfs_cost_vectorized(*f, *g, alpha, derivatives=1)
    v0 = rfs_cost_vectorized(*f, *g, alpha, derivatives=0)
    assert_close(v0, ref[0], RTOL, FLOOR * scale[0], "vectorized value (derivatives=0)")
    assert_close(v1, ref[0], RTOL, FLOOR * scale[0], "vectorized value (derivatives=1)")
    assert_close(g1, ref[1], RTOL, FLOOR * scale[1], "vectorized grad (derivatives=1)")


# ----------------------------------------------------------------------------------------------
# rfswarm vs the reference
# ----------------------------------------------------------------------------------------------


@given(mixture_pairs(), alphas)
def test_rfs_cost_matches_reference(pair, alpha):
    f, g = pair
    out = rfswarm.rfs_cost(gm(f), gm(g), alpha, derivatives=2)
    check_against(out, rfs_cost_ref(*f, *g, alpha), rfs_cost_scale(*f, *g, alpha), "rfs_cost")


@given(mixture_pairs())
def test_l2_distance_matches_reference(pair):
    f, g = pair
    out = rfswarm.l2_distance(gm(f), gm(g), derivatives=2)
    check_against(out, l2_ref(*f, *g), rfs_cost_scale(*f, *g, 0.0), "l2_distance")


@given(mixture_pairs(), alphas)
def test_rfs_cost_alpha_zero_is_l2(pair, alpha):
    f, g = pair
    F, G = gm(f), gm(g)
    v_rfs = rfswarm.rfs_cost(F, G, 0.0, derivatives=0)
    v_l2 = rfswarm.l2_distance(F, G, derivatives=0)
    sv = rfs_cost_scale(*f, *g, 0.0)[0]
    assert abs(v_rfs - v_l2) <= 1e-14 * sv


@given(mixture_pairs())
def test_cs_divergence_matches_reference(pair):
    f, g = pair
    out = rfswarm.cs_divergence(gm(f), gm(g), derivatives=2)
    check_against(out, cs_divergence_ref(*f, *g), cs_scale(f, g), "cs_divergence")


def _exponent_growth(f, g) -> float:
    """1 + the largest ½ r² over the f–f and f–g pairs (r: the Mahalanobis distance under the
    pair's covariance sum): a relative rounding error δ in r²/2 is a relative error δ·r²/2 of
    the Gaussian, so two code paths that round r² differently agree only to about that factor."""
    fm, fP = np.asarray(f[1], float), np.asarray(f[2], float)
    gm_, gP = np.asarray(g[1], float), np.asarray(g[2], float)
    worst = 0.0
    for i in range(fm.shape[0]):
        for m, P in ((fm, fP), (gm_, gP)):
            for j in range(m.shape[0]):
                d = fm[i] - m[j]
                worst = max(worst, 0.5 * float(d @ np.linalg.solve(fP[i] + P[j], d)))
    return 1.0 + worst


@given(mixture_pairs(), alphas)
def test_derivative_levels_consistent(pair, alpha):
    f, g = pair
    F, G = gm(f), gm(g)
    sv, sg, _ = rfs_cost_scale(*f, *g, alpha)
    grow = _exponent_growth(f, g)
    for fun, args, scale_v, scale_g in (
        (rfswarm.rfs_cost, (alpha,), sv, sg),
        (rfswarm.l2_distance, (), rfs_cost_scale(*f, *g, 0.0)[0], rfs_cost_scale(*f, *g, 0.0)[1]),
        (rfswarm.cs_divergence, (), cs_scale(f, g)[0], cs_scale(f, g)[1]),
    ):
        v0 = fun(F, G, *args, derivatives=0)
        v1, g1 = fun(F, G, *args, derivatives=1)
        v2, g2, h2 = fun(F, G, *args, derivatives=2)
        n = f[1].size
        assert isinstance(v0, float) and isinstance(v1, float) and isinstance(v2, float)
        assert g1.shape == (n,) and g2.shape == (n,) and h2.shape == (n, n)
        assert g1.dtype == np.float64 and h2.dtype == np.float64
        assert abs(v0 - v2) <= 1e-13 * scale_v, fun.__name__
        assert abs(v1 - v2) <= 1e-13 * scale_v, fun.__name__
        assert_close(g1, g2, 1e-13 * grow, 1e-13 * scale_g, what=f"{fun.__name__} grad d=1 vs d=2")


def test_default_derivatives():
    f = (np.array([1.0, 0.5]), np.array([[0.0, 0.0], [1.0, -1.0]]), np.stack([np.eye(2)] * 2))
    g = (np.array([1.0]), np.array([[0.5, 0.5]]), np.eye(2)[None] * 0.5)
    F, G = gm(f), gm(g)
    out = rfswarm.rfs_cost(F, G, 0.3)
    assert isinstance(out, tuple) and len(out) == 3
    assert isinstance(rfswarm.l2_distance(F, G), float)
    assert isinstance(rfswarm.cs_divergence(F, G), float)


# ----------------------------------------------------------------------------------------------
# finite differences of rfswarm's own value and gradient
# ----------------------------------------------------------------------------------------------


@given(mixture_pairs(), alphas)
def test_rfs_gradient_matches_finite_differences(pair, alpha):
    f, g = pair
    G = gm(g)
    fd, sigma = fd_in_means(
        lambda x: rfswarm.rfs_cost(with_means(f, x), G, alpha, derivatives=0), f, g
    )
    _, grad = rfswarm.rfs_cost(gm(f), G, alpha, derivatives=1)
    sv = rfs_cost_scale(*f, *g, alpha)[0]
    # 5-point stencil: truncation ~ (h/sigma)^4 |grad|, rounding ~ eps * sv / h
    assert_close(fd, grad, 1e-7, 1e-10 * sv / sigma, what="rfs_cost grad vs FD")


@given(mixture_pairs(), alphas)
def test_rfs_hessian_matches_finite_differences_and_is_symmetric(pair, alpha):
    f, g = pair
    G = gm(g)
    fd, sigma = fd_in_means(
        lambda x: rfswarm.rfs_cost(with_means(f, x), G, alpha, derivatives=1)[1], f, g
    )
    _, _, H = rfswarm.rfs_cost(gm(f), G, alpha, derivatives=2)
    sv = rfs_cost_scale(*f, *g, alpha)[0]
    assert_close(fd, H, 1e-7, 1e-10 * math.sqrt(f[1].size) * sv / sigma**2, what="hess vs FD")
    assert_close(H, H.T, 1e-13, 0.0, what="hess symmetry")


@given(mixture_pairs())
def test_cs_derivatives_match_finite_differences(pair):
    f, g = pair
    G = gm(g)
    sv, _, _ = cs_scale(f, g)
    _, grad, H = rfswarm.cs_divergence(gm(f), G, derivatives=2)
    fdg, sigma = fd_in_means(
        lambda x: rfswarm.cs_divergence(with_means(f, x), G, derivatives=0), f, g
    )
    fdh, _ = fd_in_means(
        lambda x: rfswarm.cs_divergence(with_means(f, x), G, derivatives=1)[1], f, g
    )
    gscale = float(np.linalg.norm(grad)) + 1.0 / sigma
    assert_close(fdg, grad, 1e-7, 1e-10 * (sv + 1.0) / sigma, what="cs grad vs FD")
    assert_close(fdh, H, 1e-7, 1e-10 * math.sqrt(f[1].size) * gscale / sigma, what="cs hess vs FD")
    assert_close(H, H.T, 1e-13, 0.0, what="cs hess symmetry")


# ----------------------------------------------------------------------------------------------
# identities
# ----------------------------------------------------------------------------------------------


@given(mixture_pairs())
def test_l2_of_mixture_with_itself_is_zero(pair):
    f, _ = pair
    F = gm(f)
    value, grad, H = rfswarm.l2_distance(F, F, derivatives=2)
    ff = inner_ff_ref(*f)[0]
    _, sg, sh = rfs_cost_scale(*f, *f, 0.0)
    assert abs(value) <= 1e-12 * ff, (value, ff)
    # f = g is the global minimum (L2^2 >= 0): zero gradient, positive semidefinite Hessian
    assert np.linalg.norm(grad) <= 1e-12 * sg
    assert np.min(np.linalg.eigvalsh(H)) >= -1e-12 * sh


@given(mixture_pairs(dims=(1,)))
def test_l2_1d_equals_quadrature(pair):
    f, g = pair
    value = rfswarm.l2_distance(gm(f), gm(g), derivatives=0)

    def dens(arrs, x):
        w, m, P = arrs
        var = P[:, 0, 0]
        return float(np.sum(w * np.exp(-0.5 * (x - m[:, 0]) ** 2 / var) / np.sqrt(2 * np.pi * var)))

    sd = math.sqrt(max(float(f[2].max()), float(g[2].max())))
    lo, hi = -3.0 - 40.0 * sd, 3.0 + 40.0 * sd
    pts = sorted(set(np.concatenate([f[1][:, 0], g[1][:, 0]]).tolist()))
    integral, abserr = quad(
        lambda x: (dens(f, x) - dens(g, x)) ** 2,
        lo,
        hi,
        points=pts,
        limit=500,
        epsabs=1e-15,
        epsrel=1e-12,
    )
    sv = rfs_cost_scale(*f, *g, 0.0)[0]
    note(f"quad = {integral!r} +- {abserr:.2e}, rfswarm = {value!r}")
    assert abs(value - integral) <= 1e-9 * abs(integral) + 10 * abserr + 1e-12 * sv


@given(mixture_pairs())
def test_cs_of_mixture_with_itself_is_zero(pair):
    f, _ = pair
    F = gm(f)
    value, grad, H = rfswarm.cs_divergence(F, F, derivatives=2)
    sv, sg, sh = cs_scale(f, f)
    assert abs(value) <= 1e-12 * max(sv, 1.0)
    assert np.linalg.norm(grad) <= 1e-12 * sg
    assert np.min(np.linalg.eigvalsh(H)) >= -1e-12 * sh


@given(mixture_pairs(), st.floats(1e-3, 1e3))
def test_cs_invariant_to_scaling_weights_of_f(pair, c):
    f, g = pair
    G = gm(g)
    out = rfswarm.cs_divergence(gm(f), G, derivatives=2)
    out_c = rfswarm.cs_divergence(gm((c * f[0], f[1], f[2])), G, derivatives=2)
    sv, sg, sh = cs_scale(f, g)
    # scaling the weights by c moves ln <f,g> and ln <f,f>/2 each by ln c: allow for that rounding
    sv += 2.0 * abs(math.log(c))
    for k, s in enumerate((sv, sg, sh)):
        assert_close(out_c[k], out[k], 1e-9, 1e-12 * s, what=f"cs scaled weights [{k}]")


@given(mixture_pairs(), alphas, st.lists(st.floats(-5, 5), min_size=6, max_size=6))
def test_translation_invariance(pair, alpha, shift):
    f, g = pair
    t = np.asarray(shift[: f[1].shape[1]])
    out = rfswarm.rfs_cost(gm(f), gm(g), alpha, derivatives=2)
    out_t = rfswarm.rfs_cost(
        gm((f[0], f[1] + t, f[2])), gm((g[0], g[1] + t, g[2])), alpha, derivatives=2
    )
    sv, sg, sh = rfs_cost_scale(*f, *g, alpha)
    sigma = min_std(f[2], g[2])
    # shifting rounds every mean difference by up to delta = 2 eps (|t| + 3) per coordinate; that
    # moves the value by ~ |grad| delta, the gradient by ~ |hess| delta, the Hessian by
    # ~ |hess| delta / sigma (third derivatives), on top of the usual floors
    delta = 2 * np.finfo(float).eps * (np.abs(t).max() + 3.0) * math.sqrt(f[1].size + g[1].size)
    floors = (
        FLOOR * sv + 10 * sg * delta,
        FLOOR * sg + 10 * sh * delta,
        FLOOR * sh + 10 * sh * delta / sigma,
    )
    for k in range(3):
        assert_close(out_t[k], out[k], RTOL, floors[k], what=f"translated [{k}]")


@given(mixture_pairs(), alphas, st.randoms(use_true_random=False))
def test_permutation_equivariance(pair, alpha, rnd):
    f, g = pair
    J, d = f[1].shape
    perm = list(range(J))
    rnd.shuffle(perm)
    perm = np.array(perm)
    fp = (f[0][perm], f[1][perm], f[2][perm])
    v, gr, H = rfswarm.rfs_cost(gm(f), gm(g), alpha, derivatives=2)
    vp, grp, Hp = rfswarm.rfs_cost(gm(fp), gm(g), alpha, derivatives=2)
    idx = (perm[:, None] * d + np.arange(d)).reshape(-1)  # permuted stacked coordinates
    sv, sg, sh = rfs_cost_scale(*f, *g, alpha)
    assert abs(vp - v) <= 1e-12 * sv
    assert_close(grp, gr[idx], 1e-12, 1e-13 * sg, what="permuted grad")
    assert_close(Hp, H[np.ix_(idx, idx)], 1e-12, 1e-13 * sh, what="permuted hess")


# ----------------------------------------------------------------------------------------------
# equal covariances (the paper's case; a fast path in the core)
# ----------------------------------------------------------------------------------------------


def _nudge_last_cov(P):
    """Copy of the covariance stack whose last matrix differs by one ulp on its diagonal: breaks
    exact equality of the covariances (so no equal-covariance shortcut applies) while changing
    the cost by ~1e-16 relative."""
    Q = P.copy()
    k = Q.shape[1] - 1
    Q[-1, k, k] = np.nextafter(Q[-1, k, k], np.inf)
    return Q


@given(mixture_pairs(equal_covs="same"), alphas)
def test_equal_covariances_same_for_f_and_g(pair, alpha):
    _check_equal_cov_case(pair, alpha)


@given(mixture_pairs(equal_covs="per_mixture"), alphas)
def test_equal_covariances_per_mixture(pair, alpha):
    _check_equal_cov_case(pair, alpha)


def _check_equal_cov_case(pair, alpha):
    f, g = pair
    scale = rfs_cost_scale(*f, *g, alpha)
    ref = rfs_cost_ref(*f, *g, alpha)
    fast = rfswarm.rfs_cost(gm(f), gm(g), alpha, derivatives=2)
    check_against(fast, ref, scale, "equal covariances")
    # covariances perturbed by 0: still exactly equal, same result bit for bit
    zero = rfswarm.rfs_cost(
        gm((f[0], f[1], f[2] + 0.0)), gm((g[0], g[1], g[2] + 0.0)), alpha, derivatives=2
    )
    for k in range(3):
        np.testing.assert_array_equal(zero[k], fast[k])
    # one ulp off: the general path must agree with the fast path
    for f2, g2 in (
        ((f[0], f[1], _nudge_last_cov(f[2])), g),
        (f, (g[0], g[1], _nudge_last_cov(g[2]))),
    ):
        gen = rfswarm.rfs_cost(gm(f2), gm(g2), alpha, derivatives=2)
        for k in range(3):
            assert_close(gen[k], fast[k], RTOL, FLOOR * scale[k], what=f"general vs fast [{k}]")
    # CS and L2 on the same equal-covariance mixtures
    check_against(
        rfswarm.cs_divergence(gm(f), gm(g), derivatives=2),
        cs_divergence_ref(*f, *g),
        cs_scale(f, g),
        "cs equal covariances",
    )


@given(mixture_pairs(), alphas)
def test_equal_covariances_but_one(pair, alpha):
    """All covariances equal except the last of f: an exact-equality shortcut that only looks at
    some components would be caught here."""
    f, g = pair
    P = np.broadcast_to(g[2][0], f[2].shape).copy()
    P[-1] = f[2][-1]
    f = (f[0], f[1], P)
    g = (g[0], g[1], np.broadcast_to(g[2][0], g[2].shape).copy())
    out = rfswarm.rfs_cost(gm(f), gm(g), alpha, derivatives=2)
    check_against(out, rfs_cost_ref(*f, *g, alpha), rfs_cost_scale(*f, *g, alpha), "all but one")


# ----------------------------------------------------------------------------------------------
# empty mixtures
# ----------------------------------------------------------------------------------------------


@given(st.sampled_from([1, 2, 3, 6]).flatmap(lambda d: mixture_arrays(d)), alphas)
def test_empty_f(g, alpha):
    d = g[1].shape[1]
    F = rfswarm.GaussianMixture(np.zeros(0), np.zeros((0, d)), np.zeros((0, d, d)))
    value, grad, H = rfswarm.rfs_cost(F, gm(g), alpha, derivatives=2)
    gg = inner_ff_ref(*g)[0]
    assert grad.shape == (0,) and H.shape == (0, 0)
    assert abs(value - gg) <= 1e-12 * gg
    assert abs(rfswarm.l2_distance(F, gm(g)) - gg) <= 1e-12 * gg


@given(st.sampled_from([1, 2, 3, 6]).flatmap(lambda d: mixture_arrays(d)), alphas)
def test_empty_g(f, alpha):
    d = f[1].shape[1]
    G = rfswarm.GaussianMixture(np.zeros(0), np.zeros((0, d)), np.zeros((0, d, d)))
    out = rfswarm.rfs_cost(gm(f), G, alpha, derivatives=2)
    check_against(
        out,
        inner_ff_ref(*f),
        rfs_cost_scale(*f, *[np.zeros((0,) + s) for s in ((), (d,), (d, d))], alpha),
        "empty g",
    )


def test_both_empty():
    E = rfswarm.GaussianMixture(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    value, grad, H = rfswarm.rfs_cost(E, E, 1.0, derivatives=2)
    assert value == 0.0 and grad.shape == (0,) and H.shape == (0, 0)


# ----------------------------------------------------------------------------------------------
# a fixed, hand-checkable case
# ----------------------------------------------------------------------------------------------


def test_two_unit_gaussians_1d_closed_form():
    """f = N(m, 1), g = N(mu, 1) in 1-D at m = 0: <f,f> = <g,g> = 1/sqrt(4 pi),
    <f,g> = N(0; mu, 2) = exp(-mu^2/4)/sqrt(4 pi), so L2^2 = 2 (1 - exp(-mu^2/4))/sqrt(4 pi) and
    dL2^2/dm = -2 d<f,g>/dm = -2 <f,g> (mu - m)/2."""
    mu = 1.3
    f = (np.array([1.0]), np.array([[0.0]]), np.array([[[1.0]]]))
    g = (np.array([1.0]), np.array([[mu]]), np.array([[[1.0]]]))
    value, grad, _ = rfswarm.l2_distance(gm(f), gm(g), derivatives=2)
    expected = 2.0 * (1.0 - math.exp(-mu * mu / 4.0)) / math.sqrt(4.0 * math.pi)
    assert abs(value - expected) <= 1e-14
    # <f,g> = N(0; mu, 2) = exp(-mu^2/4)/sqrt(4 pi); d/dm <f,g> = <f,g> * (mu - m)/2 at m = 0
    fg = math.exp(-mu * mu / 4.0) / math.sqrt(4.0 * math.pi)
    assert abs(grad[0] - (-2.0 * fg * mu / 2.0)) <= 1e-14
    assert mixture_eval_ref(*f, np.array([[0.0]]))[0] == pytest.approx(1 / math.sqrt(2 * math.pi))


def test_prepared_mixture_is_built_once_and_matches_the_array_binding():
    """``rfs_cost`` goes through the core's validated copy of each mixture (built on first use and
    kept): the same bits as the binding that takes the arrays and validates them at every call."""
    from rfswarm import _core

    rng = np.random.default_rng(3)
    for covs_equal in (True, False):
        j, d = 7, 6
        if covs_equal:
            covs = np.broadcast_to(0.4 * np.eye(d), (j, d, d))
        else:
            a = rng.uniform(-0.5, 0.5, (j, d, d))
            covs = a @ a.transpose(0, 2, 1) + 0.3 * np.eye(d)
        f = rfswarm.GaussianMixture(rng.uniform(0.5, 1.5, j), rng.uniform(-2, 2, (j, d)), covs)
        g = rfswarm.GaussianMixture(np.ones(j), rng.uniform(-2, 2, (j, d)), covs)
        v, gr, h = rfswarm.rfs_cost(f, g, 0.3)
        handle = f._handle()
        assert f._handle() is handle and (handle.n_components, handle.dim) == (j, d)
        v2, gr2, h2 = _core.rfs_cost(
            f.weights, f.means, f.covs, g.weights, g.means, g.covs, 0.3, 2, 1.0, g.self_inner()
        )
        assert v == v2
        np.testing.assert_array_equal(gr, gr2)
        np.testing.assert_array_equal(h, h2)
    with pytest.raises(ValueError, match="gmix"):
        _core.rfs_cost_mix(
            f._handle(), _core.MixtureCore(np.ones(1), np.zeros((1, 2)), np.eye(2)[None]), 0.3
        )


def test_a_mixture_used_by_a_cost_still_pickles_and_copies():
    """The core's validated copy is not picklable; a mixture that holds one must still pickle (Monte
    Carlo workers receive mixtures) and copy, and come back read-only and usable."""
    import copy
    import pickle

    rng = np.random.default_rng(4)
    f = rfswarm.GaussianMixture(
        np.ones(3), rng.standard_normal((3, 2)), np.broadcast_to(np.eye(2), (3, 2, 2))
    )
    g = rfswarm.GaussianMixture(
        np.ones(2), rng.standard_normal((2, 2)), np.broadcast_to(2 * np.eye(2), (2, 2, 2))
    )
    v = rfswarm.rfs_cost(f, g, 0.2, 0)
    for h in (pickle.loads(pickle.dumps(f)), copy.deepcopy(f), copy.copy(f)):
        assert not h.means.flags.writeable and not h.covs.flags.writeable
        np.testing.assert_array_equal(h.means, f.means)
        assert rfswarm.rfs_cost(h, pickle.loads(pickle.dumps(g)), 0.2, 0) == v
