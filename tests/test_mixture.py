"""GaussianMixture: construction, attributes, evaluation, propagation, marginals."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import rfswarm
from reference.rfs_cost import mixture_eval_ref
from strategies import DIMS, assert_close, finite_floats, mixture_arrays, spd_matrices

mixtures = st.sampled_from(DIMS).flatmap(lambda d: mixture_arrays(d))


@given(mixtures)
def test_attributes_and_properties(arrs):
    w, m, P = arrs
    g = rfswarm.GaussianMixture(w, m, P)
    for got, want in ((g.weights, w), (g.means, m), (g.covs, P)):
        assert isinstance(got, np.ndarray) and got.dtype == np.float64
        np.testing.assert_array_equal(got, want)
    assert g.n_components == w.shape[0]
    assert g.dim == m.shape[1]
    assert isinstance(g.total_weight, float)
    assert abs(g.total_weight - float(np.sum(w))) <= 1e-15 * float(np.sum(w))


@given(st.sampled_from(DIMS))
def test_empty_mixture(d):
    g = rfswarm.GaussianMixture(np.zeros(0), np.zeros((0, d)), np.zeros((0, d, d)))
    assert g.n_components == 0 and g.dim == d and g.total_weight == 0.0
    assert g.weights.shape == (0,) and g.means.shape == (0, d) and g.covs.shape == (0, d, d)
    X = np.linspace(-1, 1, 3 * d).reshape(3, d)
    np.testing.assert_array_equal(g.evaluate(X), np.zeros(3))
    h = g.propagate(np.eye(d), Q=np.eye(d))
    assert h.n_components == 0 and h.dim == d


def test_zero_weight_allowed():
    g = rfswarm.GaussianMixture(np.array([0.0, 1.0]), np.zeros((2, 2)), np.stack([np.eye(2)] * 2))
    assert g.total_weight == 1.0


@st.composite
def mixture_and_points(draw):
    d = draw(st.sampled_from(DIMS))
    arrs = draw(mixture_arrays(d))
    M = draw(st.integers(0, 10))
    X = draw(hnp.arrays(np.float64, (M, d), elements=finite_floats(-5.0, 5.0)))
    return arrs, X


@given(mixture_and_points())
def test_evaluate_matches_reference(case):
    (w, m, P), X = case
    out = rfswarm.GaussianMixture(w, m, P).evaluate(X)
    assert out.shape == (X.shape[0],) and out.dtype == np.float64
    ref = mixture_eval_ref(w, m, P, X)
    # each point is a sum of positive terms: compare point by point, relative
    # (atol only below the normal range, where subnormals carry fewer digits)
    np.testing.assert_allclose(out, ref, rtol=1e-9, atol=1e-300)


@given(mixtures)
def test_evaluate_at_means_single_component(arrs):
    """A single component at its mean: w / sqrt((2 pi)^d det P)."""
    w, m, P = (a[:1] for a in arrs)
    d = m.shape[1]
    v = rfswarm.GaussianMixture(w, m, P).evaluate(m)[0]
    expected = w[0] / np.sqrt((2 * np.pi) ** d * np.linalg.det(P[0]))
    assert abs(v - expected) <= 1e-12 * expected


def _propagate_ref(w, m, P, A, B=None, u=None, Q=None):
    J, d = m.shape
    m2 = m @ A.T
    if B is not None:
        uu = np.broadcast_to(u, (J, B.shape[1]))
        m2 = m2 + uu @ B.T
    P2 = np.einsum("ab,jbc,dc->jad", A, P, A)
    if Q is not None:
        P2 = P2 + Q
    return m2, P2


@st.composite
def propagate_cases(draw):
    d = draw(st.sampled_from(DIMS))
    w, m, P = draw(mixture_arrays(d))
    J = w.shape[0]
    # A well conditioned and invertible: I + small random perturbation, scaled
    E = draw(hnp.arrays(np.float64, (d, d), elements=finite_floats(-0.3, 0.3)))
    A = draw(finite_floats(0.5, 2.0)) * (np.eye(d) + E / d)
    du = draw(st.integers(1, 3))
    B = draw(st.none() | hnp.arrays(np.float64, (d, du), elements=finite_floats(-2, 2)))
    u = None
    if B is not None:
        shape = draw(st.sampled_from([(J, du), (du,)]))
        u = draw(hnp.arrays(np.float64, shape, elements=finite_floats(-2, 2)))
    Q = draw(st.none() | spd_matrices(d) | st.just(np.zeros((d, d))))
    return (w, m, P), A, B, u, Q


@given(propagate_cases())
def test_propagate_matches_numpy(case):
    (w, m, P), A, B, u, Q = case
    g = rfswarm.GaussianMixture(w, m, P)
    h = g.propagate(A, B=B, u=u, Q=Q)
    assert isinstance(h, rfswarm.GaussianMixture)
    m2, P2 = _propagate_ref(w, m, P, A, B, u, Q)
    np.testing.assert_array_equal(h.weights, w)
    assert_close(h.means, m2, 1e-12, 1e-14 * (np.abs(m).max() + 1), what="means")
    for j in range(w.shape[0]):
        assert_close(h.covs[j], P2[j], 1e-12, 0.0, what=f"covs[{j}]")
        assert_close(h.covs[j], h.covs[j].T, 1e-13, 0.0, what=f"covs[{j}] symmetry")
    # the result is a valid mixture: it must pass the constructor's own validation
    rfswarm.GaussianMixture(h.weights, h.means, h.covs)


@given(propagate_cases())
def test_propagate_positional_and_keyword_agree(case):
    (w, m, P), A, B, u, Q = case
    g = rfswarm.GaussianMixture(w, m, P)
    h1 = g.propagate(A, B, u, Q)
    h2 = g.propagate(A, B=B, u=u, Q=Q)
    np.testing.assert_array_equal(h1.means, h2.means)
    np.testing.assert_array_equal(h1.covs, h2.covs)


@given(mixtures)
def test_propagate_cw_matches_numpy(arrs):
    """The intended use: CW dynamics of 6-D components under per-component thrust."""
    w, m, P = arrs
    if m.shape[1] != 6:
        m = np.resize(m, (m.shape[0], 6))
        P = np.broadcast_to(np.eye(6) * 0.3, (m.shape[0], 6, 6)).copy()
    A, B = rfswarm.cw_discrete(rfswarm.mean_motion(6778137.0), 10.0)
    u = np.linspace(-1e-3, 1e-3, 3 * m.shape[0]).reshape(m.shape[0], 3)
    h = rfswarm.GaussianMixture(w, m, P).propagate(A, B, u, 1e-4 * np.eye(6))
    m2, P2 = _propagate_ref(w, m, P, A, B, u, 1e-4 * np.eye(6))
    assert_close(h.means, m2, 1e-12, 1e-14, what="means")
    assert_close(h.covs, P2, 1e-12, 0.0, what="covs")


@given(mixtures, st.data())
def test_marginal(arrs, data):
    w, m, P = arrs
    d = m.shape[1]
    dims = data.draw(st.lists(st.integers(0, d - 1), min_size=1, max_size=d, unique=True))
    g = rfswarm.GaussianMixture(w, m, P).marginal(dims)
    idx = np.array(dims)
    assert g.dim == len(dims) and g.n_components == w.shape[0]
    np.testing.assert_array_equal(g.weights, w)
    np.testing.assert_array_equal(g.means, m[:, idx])
    np.testing.assert_array_equal(g.covs, P[:, idx[:, None], idx[None, :]])


def test_marginal_integrates_out():
    """The marginal density equals the joint density integrated over the dropped coordinate."""
    from scipy.integrate import quad

    w = np.array([1.0, 0.7])
    m = np.array([[0.0, 1.0], [1.5, -0.5]])
    P = np.array([[[1.0, 0.3], [0.3, 0.5]], [[0.4, -0.1], [-0.1, 0.9]]])
    g = rfswarm.GaussianMixture(w, m, P)
    gx = g.marginal([0])
    for x in (-1.0, 0.2, 2.0):
        val, _ = quad(lambda y, x=x: g.evaluate(np.array([[x, y]]))[0], -30, 30, epsabs=1e-14)
        assert abs(gx.evaluate(np.array([[x]]))[0] - val) <= 1e-10


def test_nearly_symmetric_covariance_accepted():
    """Asymmetry at rounding level (1e-14 relative, as left by A P A^T in floating point) is well
    inside the ~1e-10 symmetry tolerance."""
    P = np.array([[[2.0, 0.3, 0.1], [0.3, 1.0, 0.2], [0.1, 0.2, 1.5]]])
    P[0, 0, 1] *= 1 + 1e-14
    g = rfswarm.GaussianMixture(np.ones(1), np.zeros((1, 3)), P)
    assert g.n_components == 1


def test_numpy_integer_derivatives_accepted():
    g = rfswarm.GaussianMixture(np.ones(1), np.zeros((1, 2)), np.eye(2)[None])
    v, grad = rfswarm.rfs_cost(g, g, 0.5, derivatives=np.int64(1))
    assert grad.shape == (2,)
