"""GM-PHD filter (predict, update, gating, prune, merge, cap, extract, GmPhdFilter) and OSPA of
rfswarm against the NumPy reference in ``tests/reference/phd.py``, which follows docs/phd.md to
the letter (component order included), plus bad input.

Comparisons are component by component, in order: the documented output order is part of the
contract."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import assume, given, note
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.optimize import linear_sum_assignment

import rfswarm
from reference.phd import (
    cap_ref,
    empty,
    extract_ref,
    filter_run_ref,
    gate_threshold,
    mahalanobis2,
    merge_ref,
    ospa_bruteforce,
    predict_ref,
    prune_ref,
    reduce_ref,
    update_ref,
)
from rfswarm import phd as phdf
from strategies import assert_close, finite_floats, spd_matrices

RTOL = 1e-9
PHD_DIMS = (1, 2, 4, 6)

_unit = finite_floats(-1.0, 1.0)


# ----------------------------------------------------------------------------------------------
# strategies
# ----------------------------------------------------------------------------------------------


@st.composite
def psd_matrices(draw, d):
    """A symmetric PSD matrix s B B^T with B (d, r), r in 0..d: often singular (the textbook
    piecewise-constant-acceleration Q is rank deficient); exactly symmetric."""
    r = draw(st.integers(0, d))
    # factor entries are 0 or at least 1e-6 in magnitude: a tiny entry (hypothesis likes 1e-200)
    # underflows in B Bᵀ and makes the "PSD" matrix genuinely indefinite (e.g. b₂² → 0 but b₁b₂ ≠ 0)
    B = draw(
        hnp.arrays(np.float64, (d, r), elements=_unit.map(lambda x: x if abs(x) >= 1e-6 else 0.0))
    )
    s = draw(finite_floats(0.01, 1.0))
    Q = s * (B @ B.T)
    return 0.5 * (Q + Q.T)


@st.composite
def transition_matrices(draw, d):
    """F = I + 0.4 A / sqrt(d), A in [-1, 1]^{d x d}: well conditioned, moderate growth."""
    A = draw(hnp.arrays(np.float64, (d, d), elements=_unit))
    return np.eye(d) + 0.4 * A / math.sqrt(d)


@st.composite
def mixtures(draw, d, min_n=0, max_n=6, wlo=0.05, whi=2.0):
    J = draw(st.integers(min_n, max_n))
    w = draw(hnp.arrays(np.float64, (J,), elements=finite_floats(wlo, whi)))
    m = draw(hnp.arrays(np.float64, (J, d), elements=finite_floats(-3.0, 3.0)))
    P = np.stack([draw(spd_matrices(d)) for _ in range(J)]) if J else np.zeros((0, d, d))
    return w, m, P


probabilities = st.one_of(st.just(0.0), st.just(1.0), finite_floats(0.0, 1.0))


class Clutter:
    """A positive clutter intensity kappa(z) = k0 (1 + 0.5 tanh(a . z)) (a callable Z -> (M,))."""

    def __init__(self, k0, a):
        self.k0 = float(k0)
        self.a = np.asarray(a, dtype=float)

    def __call__(self, Z):
        Z = np.asarray(Z, dtype=float)
        return self.k0 * (1.0 + 0.5 * np.tanh(Z @ self.a))

    def __repr__(self):
        return f"Clutter({self.k0!r}, {self.a.tolist()!r})"


@st.composite
def measurement_sets(draw, H, pred, max_m=6):
    """M in 0..max_m measurements: each either near a predicted measurement H m_j (so that the
    weights are not all negligible) or uniform in [-3, 3]^dz."""
    dz = H.shape[0]
    w, m, P = pred
    M = draw(st.integers(0, max_m))
    Z = np.zeros((M, dz))
    for i in range(M):
        u = draw(hnp.arrays(np.float64, (dz,), elements=finite_floats(-1.5, 1.5)))
        if w.shape[0] and draw(st.booleans()):
            j = draw(st.integers(0, w.shape[0] - 1))
            Z[i] = H @ m[j] + u
        else:
            Z[i] = 2.0 * u
    return Z


@st.composite
def phd_problems(draw, max_prior=6, max_birth=3, max_spawn=2, max_m=6):
    """A random small GM-PHD problem: model arrays, prior mixture, measurements, as a dict."""
    dx = draw(st.sampled_from(PHD_DIMS))
    dz = draw(st.integers(1, dx))
    F = draw(transition_matrices(dx))
    Q = draw(psd_matrices(dx))
    H = draw(hnp.arrays(np.float64, (dz, dx), elements=_unit))
    R = draw(spd_matrices(dz))
    p_s = draw(probabilities)
    p_d = draw(probabilities)
    k0 = draw(finite_floats(1e-3, 1.0))
    kappa = (
        Clutter(k0, draw(hnp.arrays(np.float64, (dz,), elements=_unit)))
        if draw(st.booleans())
        else k0
    )
    birth = draw(mixtures(dx, 0, max_birth))
    spawn = []
    for _ in range(draw(st.integers(0, max_spawn))):
        spawn.append(
            (
                draw(finite_floats(0.01, 0.5)),
                draw(transition_matrices(dx)),
                draw(hnp.arrays(np.float64, (dx,), elements=_unit)),
                draw(psd_matrices(dx)),
            )
        )
    prior = draw(mixtures(dx, 0, max_prior))
    pred = predict_ref(*prior, F, Q, p_s, birth, spawn)
    Z = draw(measurement_sets(H, pred, max_m))
    return dict(
        dx=dx,
        dz=dz,
        F=F,
        Q=Q,
        H=H,
        R=R,
        p_survival=p_s,
        p_detection=p_d,
        clutter=kappa,
        birth=birth,
        spawn=spawn,
        prior=prior,
        Z=Z,
    )


def make_model(pb, spawn_as_tuples=False):
    spawn = None
    if pb["spawn"]:
        spawn = [tuple(t) if spawn_as_tuples else rfswarm.SpawnTerm(*t) for t in pb["spawn"]]
    return rfswarm.PhdModel(
        pb["F"],
        pb["Q"],
        pb["H"],
        pb["R"],
        p_survival=pb["p_survival"],
        p_detection=pb["p_detection"],
        clutter_intensity=pb["clutter"],
        birth=gm(pb["birth"]),
        spawn=spawn,
    )


def gm(arrs):
    return rfswarm.GaussianMixture(*arrs)


def update_only_model(H, R, p_detection, clutter=0.0):
    """F = I, Q = 0, p_survival = 1 and no birth: a model for tests of the update alone."""
    dx = H.shape[1]
    return rfswarm.PhdModel(
        np.eye(dx),
        np.zeros((dx, dx)),
        H,
        R,
        p_survival=1.0,
        p_detection=p_detection,
        clutter_intensity=clutter,
        birth=gm(empty(dx)),
    )


def arrays(mix):
    assert isinstance(mix, rfswarm.GaussianMixture), f"expected a GaussianMixture, got {type(mix)}"
    return mix.weights, mix.means, mix.covs


def assert_mixture_equal(got, ref, what="mixture", rtol=RTOL):
    """Same number of components, same order; weights element-wise relative (absolute floor at the
    edge of the subnormal range), means and covariances norm-relative per component, with a floor
    1e-12 of the scale of the inputs they are computed from (P+ = P - K S K^T can cancel)."""
    gw, gmn, gP = arrays(got) if isinstance(got, rfswarm.GaussianMixture) else got
    rw, rm, rP = ref
    assert gw.shape == rw.shape, f"{what}: {gw.shape[0]} components, expected {rw.shape[0]}"
    assert gmn.shape == rm.shape and gP.shape == rP.shape, f"{what}: shapes {gmn.shape} {gP.shape}"
    assert np.all(np.isfinite(gw)) and np.all(np.isfinite(gmn)) and np.all(np.isfinite(gP)), what
    werr = np.abs(gw - rw)
    bad = np.nonzero(werr > rtol * np.abs(rw) + 1e-290)[0]
    assert bad.size == 0, (
        f"{what}: weights differ at {bad.tolist()}: got {gw[bad]}, expected {rw[bad]}"
    )
    mscale = max(1.0, float(np.max(np.abs(rm)))) if rm.size else 1.0
    pscale = float(np.max(np.abs(rP))) if rP.size else 1.0
    for i in range(rw.shape[0]):
        assert_close(gmn[i], rm[i], rtol, 1e-12 * mscale, what=f"{what}: mean {i}")
        assert_close(gP[i], rP[i], rtol, 1e-12 * pscale, what=f"{what}: cov {i}")


def kappa_values(clutter, Z):
    return np.asarray(clutter(Z), float) if callable(clutter) else np.full(Z.shape[0], clutter)


def starts_with_name(msg, names):
    names = (names,) if isinstance(names, str) else names
    return any(re.match(rf"{re.escape(n)}(?![A-Za-z0-9_])", msg) for n in names)


def raises_naming(exc, names, fun, *args, **kwargs):
    """fun(*args, **kwargs) raises ``exc`` whose message starts with one of ``names``."""
    with pytest.raises(exc) as info:
        fun(*args, **kwargs)
    msg = str(info.value)
    assert starts_with_name(msg, names), f"message {msg!r} does not start with any of {names}"


# ----------------------------------------------------------------------------------------------
# the oracle itself: hand-checked numbers (so that the reference can fail too)
# ----------------------------------------------------------------------------------------------


def test_reference_update_by_hand():
    """1-D, one component N(0, 1) w = 0.5, H = 1, R = 1, p_d = 0.9, kappa = 0.1, z = 1:
    S = 2, K = 1/2, P+ = 1 - 1/2 = 1/2, q = N(1; 0, 2), w = 0.45 q / (0.1 + 0.45 q)."""
    q = math.exp(-0.25) / math.sqrt(4 * math.pi)
    w, m, P = update_ref([0.5], [[0.0]], [[[1.0]]], [[1.0]], [[1.0]], 0.9, 0.1, [[1.0]])
    np.testing.assert_allclose(w, [0.05, 0.45 * q / (0.1 + 0.45 * q)], rtol=1e-14)
    np.testing.assert_allclose(m[:, 0], [0.0, 0.5], rtol=1e-14)
    np.testing.assert_allclose(P[:, 0, 0], [1.0, 0.5], rtol=1e-14)


def test_reference_reduce_by_hand():
    w = np.array([0.3, 1e-6, 0.6, 0.3, 0.2])
    m = np.array([[0.0], [0.0], [1.0], [5.0], [5.5]])
    P = np.ones((5, 1, 1))
    (rw, rm, rP), dropped = reduce_ref(w, m, P, 1e-5, 4.0, 10)
    # prune drops 1e-6; merge around 0.6 at 1 takes 0.3 at 0 (d^2 = 1), then 0.3 at 5 takes 0.2 at 5.5
    assert dropped == 1e-6
    np.testing.assert_allclose(rw, [0.9, 0.5])
    np.testing.assert_allclose(rm[:, 0], [2.0 / 3.0, 5.2])
    np.testing.assert_allclose(
        rP[:, 0, 0],
        [
            1 + (0.3 * (2 / 3) ** 2 + 0.6 * (1 / 3) ** 2) / 0.9,
            1 + (0.3 * 0.2**2 + 0.2 * 0.3**2) / 0.5,
        ],
    )
    np.testing.assert_array_equal(
        extract_ref([0.5, 0.51, 1.5, 2.5, 2.49], np.arange(5.0)[:, None])[:, 0],
        [1, 2, 2, 3, 3, 3, 4, 4],
    )


# ----------------------------------------------------------------------------------------------
# predict and update
# ----------------------------------------------------------------------------------------------


@given(phd_problems())
def test_predict_matches_reference(pb):
    model = make_model(pb)
    out = phdf.predict(gm(pb["prior"]), model)
    ref = predict_ref(*pb["prior"], pb["F"], pb["Q"], pb["p_survival"], pb["birth"], pb["spawn"])
    assert_mixture_equal(out, ref, "predict")


@given(phd_problems(max_spawn=2))
def test_spawn_terms_as_tuples_are_the_same(pb):
    assume(pb["spawn"])
    a = phdf.predict(gm(pb["prior"]), make_model(pb))
    b = phdf.predict(gm(pb["prior"]), make_model(pb, spawn_as_tuples=True))
    assert_mixture_equal(b, arrays(a), "predict with tuple spawn terms", rtol=0.0)


@given(phd_problems())
def test_update_matches_reference(pb):
    model = make_model(pb)
    pred = predict_ref(*pb["prior"], pb["F"], pb["Q"], pb["p_survival"], pb["birth"], pb["spawn"])
    out = phdf.update(gm(pred), model, pb["Z"])
    ref = update_ref(*pred, pb["H"], pb["R"], pb["p_detection"], pb["clutter"], pb["Z"])
    J, M = pred[0].shape[0], pb["Z"].shape[0]
    assert len(ref[0]) == J * (M + 1)
    assert_mixture_equal(out, ref, "update")


@given(phd_problems(), st.data())
def test_update_with_clutter_override_matches_reference(pb, data):
    model = make_model(pb)
    pred = predict_ref(*pb["prior"], pb["F"], pb["Q"], pb["p_survival"], pb["birth"], pb["spawn"])
    M = pb["Z"].shape[0]
    kap = data.draw(
        hnp.arrays(np.float64, (M,), elements=finite_floats(1e-4, 2.0)), label="clutter"
    )
    out = phdf.update(gm(pred), model, pb["Z"], clutter=kap)
    ref = update_ref(*pred, pb["H"], pb["R"], pb["p_detection"], kap, pb["Z"])
    assert_mixture_equal(out, ref, "update with clutter override")


@given(phd_problems(), finite_floats(0.5, 0.995))
def test_gated_update_matches_reference(pb, gate):
    model = make_model(pb)
    pred = predict_ref(*pb["prior"], pb["F"], pb["Q"], pb["p_survival"], pb["birth"], pb["spawn"])
    H, R, Z = pb["H"], pb["R"], pb["Z"]
    gamma = gate_threshold(gate, H.shape[0])
    d2 = [
        mahalanobis2(z, H @ pred[1][j], H @ pred[2][j] @ H.T + R)
        for z in Z
        for j in range(pred[0].shape[0])
    ]
    # no pair within rounding of the gate boundary (the decision would be a coin toss)
    assume(all(abs(v - gamma) > 1e-7 * gamma for v in d2))
    note(f"gamma={gamma}, d2={d2}")
    out = phdf.update(gm(pred), model, Z, gate_probability=gate)
    ref = update_ref(*pred, H, R, pb["p_detection"], pb["clutter"], Z, gate_probability=gate)
    assert_mixture_equal(out, ref, "gated update")


def test_gating_drops_far_pairs_and_renormalizes_over_the_rest():
    """Two components at 0 and 10 (1-D, P = 1, R = 1, S = 2), z = 0.5: with P_G = 0.99
    (gamma = 6.63) the far pair (d^2 = 45.1) is dropped and the normalizer has the near term only."""
    model = update_only_model(np.eye(1), np.eye(1), p_detection=0.9)
    pred = gm((np.array([1.0, 1.0]), np.array([[0.0], [10.0]]), np.ones((2, 1, 1))))
    out = phdf.update(pred, model, np.array([[0.5]]), gate_probability=0.99)
    assert out.weights.shape == (3,)  # 2 missed + 1 gated pair
    np.testing.assert_allclose(out.weights, [0.1, 0.1, 1.0], rtol=1e-14)
    np.testing.assert_allclose(out.means[:, 0], [0.0, 10.0, 0.25], rtol=1e-14)
    ungated = phdf.update(pred, model, np.array([[0.5]]))
    assert ungated.weights.shape == (4,) and 0 < ungated.weights[3] < 1e-9


def test_far_measurement_with_zero_clutter_is_normalized_in_log_space():
    """kappa = 0 and a measurement so far that every q underflows in floating point: the weights are
    the exact values of the formula, w_j q_j / sum_l w_l q_l (here 1/3, 2/3 since the components
    coincide), accurate to |ln q| eps relative -- not 0/0 and not an arbitrary 0 (docs/phd.md)."""
    model = update_only_model(np.eye(2), 0.01 * np.eye(2), p_detection=0.5)
    pred = gm((np.array([1.0, 2.0]), np.zeros((2, 2)), np.stack([0.01 * np.eye(2)] * 2)))
    z_far = np.array([1e4, -1e4])
    out = phdf.update(pred, model, np.array([z_far, [0.0, 0.0]]))
    assert np.all(np.isfinite(out.weights))
    np.testing.assert_array_equal(out.weights[:2], [0.5, 1.0])
    # |ln q| ~ d^2 / 2 with d^2 = |z|^2 / 0.02: the log-space rounding bound
    lnq = float(z_far @ z_far) / 0.02 / 2
    np.testing.assert_allclose(out.weights[2:4], [1 / 3, 2 / 3], rtol=4 * lnq * np.finfo(float).eps)
    # the second measurement, with kappa = 0, takes all the detected mass: weights 1/3, 2/3
    np.testing.assert_allclose(out.weights[4:], [1 / 3, 2 / 3], rtol=1e-14)


def test_zero_denominator_gives_zero_weights_not_nan():
    """kappa = 0 and p_d w = 0 for every component: the denominator is truly 0 -> weight 0."""
    model = update_only_model(np.eye(2), 0.01 * np.eye(2), p_detection=0.5)
    pred = gm((np.array([0.0, 0.0]), np.zeros((2, 2)), np.stack([0.01 * np.eye(2)] * 2)))
    out = phdf.update(pred, model, np.array([[0.0, 0.0]]))
    assert np.all(np.isfinite(out.weights))
    np.testing.assert_array_equal(out.weights, [0.0, 0.0, 0.0, 0.0])


@given(phd_problems(max_m=0))
def test_empty_scan_leaves_only_missed_detections(pb):
    model = make_model(pb)
    pred = predict_ref(*pb["prior"], pb["F"], pb["Q"], pb["p_survival"], pb["birth"], pb["spawn"])
    out = phdf.update(gm(pred), model, np.zeros((0, pb["dz"])))
    assert_mixture_equal(out, ((1 - pb["p_detection"]) * pred[0], pred[1], pred[2]), "empty scan")


@given(phd_problems(max_prior=0, max_birth=0))
def test_zero_components_work(pb):
    model = make_model(pb)
    pred = phdf.predict(gm(empty(pb["dx"])), model)
    assert pred.n_components == 0 and pred.dim == pb["dx"]
    out = phdf.update(pred, model, pb["Z"])
    assert out.n_components == 0 and out.dim == pb["dx"]
    assert phdf.extract(out).shape == (0, pb["dx"])
    f = rfswarm.GmPhdFilter(model)
    f.step(pb["Z"])
    assert f.intensity.n_components == 0 and f.cardinality == 0.0
    assert f.extract().shape == (0, pb["dx"])


def test_uniform_clutter():
    assert rfswarm.uniform_clutter(10.0, [0.0, -1.0], [4.0, 1.5]) == pytest.approx(1.0, rel=1e-15)
    assert rfswarm.uniform_clutter(3.0, np.array([-2.0]), np.array([4.0])) == pytest.approx(
        0.5, rel=1e-15
    )


# ----------------------------------------------------------------------------------------------
# reduction
# ----------------------------------------------------------------------------------------------


@st.composite
def clustered_mixtures(draw, max_clusters=3, max_per=4):
    """Components in clusters: each cluster a centre, members at centre + offsets of ~1 std, so
    that with U in [1, 9] some merges happen and some do not.  Weights from a small grid half the
    time (exact ties exercise the tie rules)."""
    d = draw(st.sampled_from(PHD_DIMS))
    ws, ms, Ps = [], [], []
    for _ in range(draw(st.integers(1, max_clusters))):
        c = draw(hnp.arrays(np.float64, (d,), elements=finite_floats(-10.0, 10.0)))
        for _ in range(draw(st.integers(1, max_per))):
            P = draw(spd_matrices(d))
            off = draw(hnp.arrays(np.float64, (d,), elements=finite_floats(-1.5, 1.5)))
            L = np.linalg.cholesky(P)
            ms.append(c + L @ off)
            Ps.append(P)
            if draw(st.booleans()):
                ws.append(draw(st.sampled_from([0.1, 0.25, 0.5, 1.0])))
            else:
                ws.append(draw(finite_floats(1e-3, 2.0)))
    return np.array(ws), np.array(ms), np.array(Ps)


def _merge_boundary_free(w, m, P, U):
    for i in range(w.shape[0]):
        for j in range(w.shape[0]):
            v = mahalanobis2(m[i], m[j], P[i])
            if abs(v - U) <= 1e-7 * U:
                return False
    return True


@given(clustered_mixtures(), finite_floats(1.0, 9.0))
def test_merge_matches_reference(arrs, U):
    assume(_merge_boundary_free(*arrs, U))
    out = phdf.merge(gm(arrs), U)
    ref = merge_ref(*arrs, U)
    note(f"{arrs[0].shape[0]} -> {ref[0].shape[0]} components")
    assert_mixture_equal(out, ref, "merge")
    assert abs(out.total_weight - float(np.sum(arrs[0]))) <= 1e-12 * float(np.sum(arrs[0]))


def test_merge_happens_and_ties_take_the_lowest_index():
    """Equal weights 0.5 at 0 and at 1.5 (1-D, P = 1, U = 4): the lowest index is the centre.
    Then 0.5 at 3.2 is 3.2 from 0 (not merged) although only 1.7 from 1.5."""
    w = np.array([0.5, 0.5, 0.5])
    m = np.array([[0.0], [1.5], [3.2]])
    P = np.ones((3, 1, 1))
    out = phdf.merge(gm((w, m, P)), 4.0)
    np.testing.assert_allclose(out.weights, [1.0, 0.5], rtol=1e-15)
    np.testing.assert_allclose(out.means[:, 0], [0.75, 3.2], rtol=1e-15)
    np.testing.assert_allclose(out.covs[:, 0, 0], [1 + 0.75**2, 1.0], rtol=1e-14)
    # reversed order: the centre is now the component at 3.2 (index 0), which takes 1.5
    out = phdf.merge(gm((w, m[::-1].copy(), P)), 4.0)
    np.testing.assert_allclose(out.means[:, 0], [2.35, 0.0], rtol=1e-15)


def test_merge_uses_the_candidates_covariance():
    """Centre j: w = 1 at 0 with P_j = 100; candidate i: w = 0.5 at 3 with P_i = 1.
    (m_i - m_j)^2 / P_i = 9 > U = 4: not merged (with P_j it would be 0.09: merged)."""
    out = phdf.merge(
        gm((np.array([1.0, 0.5]), np.array([[0.0], [3.0]]), np.array([[[100.0]], [[1.0]]]))), 4.0
    )
    assert out.n_components == 2
    out = phdf.merge(
        gm((np.array([1.0, 0.5]), np.array([[0.0], [3.0]]), np.array([[[1.0]], [[100.0]]]))), 4.0
    )
    assert out.n_components == 1


@given(clustered_mixtures(), st.sampled_from([1e-3, 0.1, 0.25, 0.5, 1.0]))
def test_prune_matches_reference(arrs, T):
    out = phdf.prune(gm(arrs), T)
    (ref, dropped) = prune_ref(*arrs, T)
    assert_mixture_equal(out, ref, "prune", rtol=0.0)  # prune copies components: exact


@given(clustered_mixtures(), st.integers(1, 14))
def test_cap_matches_reference(arrs, jmax):
    out = phdf.cap(gm(arrs), jmax)
    assert_mixture_equal(out, cap_ref(*arrs, jmax), "cap", rtol=0.0)


@given(
    clustered_mixtures(),
    st.sampled_from([1e-3, 0.1, 0.3]),
    finite_floats(1.0, 9.0),
    st.integers(1, 14),
)
def test_reduce_matches_reference(arrs, T, U, jmax):
    assume(_merge_boundary_free(*arrs, U))
    out = phdf.reduce(gm(arrs), T, U, jmax)
    ref, _ = reduce_ref(*arrs, T, U, jmax)
    assert_mixture_equal(out, ref, "reduce")


weights_for_extract = st.one_of(
    st.sampled_from([0.0, 0.3, 0.5, 0.5000001, 0.9, 1.0, 1.4999999, 1.5, 2.5, 3.5, 4.49]),
    finite_floats(0.0, 5.0),
)


@given(
    st.sampled_from(PHD_DIMS).flatmap(
        lambda d: st.tuples(st.lists(weights_for_extract, max_size=8), st.just(d))
    )
)
def test_extract_matches_reference(case):
    wl, d = case
    J = len(wl)
    w = np.array(wl, dtype=float)
    m = np.arange(J * d, dtype=float).reshape(J, d) - 3.0
    P = np.broadcast_to(np.eye(d), (J, d, d)).copy()
    out = phdf.extract(gm((w, m, P)))
    ref = extract_ref(w, m)
    assert isinstance(out, np.ndarray) and out.dtype == np.float64
    assert out.shape == ref.shape, f"extract: {out.shape} vs {ref.shape} for weights {wl}"
    np.testing.assert_array_equal(out, ref)


def test_extract_rounds_half_up():
    w = np.array([0.5, 1.5, 2.5])
    out = phdf.extract(gm((w, np.array([[0.0], [1.0], [2.0]]), np.ones((3, 1, 1)))))
    np.testing.assert_array_equal(out[:, 0], [1.0, 1.0, 2.0, 2.0, 2.0])


# ----------------------------------------------------------------------------------------------
# the filter object
# ----------------------------------------------------------------------------------------------


@st.composite
def filter_runs(draw):
    pb = draw(phd_problems(max_prior=3, max_birth=3, max_spawn=1, max_m=5))
    # the prior becomes the initial intensity (or None); further scans near births / uniform
    scans = [pb["Z"]]
    for _ in range(draw(st.integers(1, 4))):
        scans.append(draw(measurement_sets(pb["H"], pb["birth"], 5)))
    T = draw(st.sampled_from([1e-5, 1e-3, 1e-2]))
    U = draw(finite_floats(0.5, 9.0))
    jmax = draw(st.integers(1, 5))  # small enough that capping happens
    gate = draw(st.one_of(st.none(), finite_floats(0.5, 0.999)))
    use_initial = draw(st.booleans())
    return pb, scans, T, U, jmax, gate, use_initial


@given(filter_runs())
def test_filter_run_matches_reference_loop(run):
    pb, scans, T, U, jmax, gate, use_initial = run
    model = make_model(pb)
    initial = pb["prior"] if use_initial else None
    f = rfswarm.GmPhdFilter(
        model,
        prune_threshold=T,
        merge_threshold=U,
        max_components=jmax,
        initial=None if initial is None else gm(initial),
        gate_probability=gate,
    )
    ref = filter_run_ref(pb, scans, initial, T, U, jmax, gate)  # pb has the model's keys
    for k, (Z, (rmix, dropped, before)) in enumerate(zip(scans, ref)):
        f.step(Z)
        assert_mixture_equal(f.intensity, rmix, f"scan {k}")
        card = f.cardinality
        assert isinstance(card, float)
        assert abs(card - float(np.sum(rmix[0]))) <= 1e-12 * max(1.0, card)
        assert abs(card - f.intensity.total_weight) <= 1e-14 * max(1.0, card)
        # weight lost in the reduction: prune's dropped mass (+ cap's, when cap drops some)
        lost = before - float(np.sum(rmix[0]))
        assert abs(f.pruned_weight - lost) <= 1e-9 * max(before, 1e-300) + 1e-300, (
            f"scan {k}: pruned_weight {f.pruned_weight} vs weight dropped {lost} (prune alone {dropped})"
        )
        np.testing.assert_allclose(f.extract(), extract_ref(*rmix), rtol=1e-9, atol=1e-12)


@given(phd_problems(max_m=5), st.sampled_from([1e-5, 1e-2]), finite_floats(0.5, 9.0))
def test_pruned_weight_is_the_mass_prune_dropped(pb, T, U):
    """max_components large (cap inactive): pruned_weight is exactly Σ of the pruned weights."""
    model = make_model(pb)
    f = rfswarm.GmPhdFilter(
        model, prune_threshold=T, merge_threshold=U, max_components=10_000, initial=gm(pb["prior"])
    )
    f.predict()
    f.update(pb["Z"], reduce=False)
    raw = arrays(f.intensity)
    pred = predict_ref(*pb["prior"], pb["F"], pb["Q"], pb["p_survival"], pb["birth"], pb["spawn"])
    assert_mixture_equal(
        raw,
        update_ref(*pred, pb["H"], pb["R"], pb["p_detection"], pb["clutter"], pb["Z"]),
        "update(reduce=False)",
    )
    f.reduce()
    (ref, dropped) = reduce_ref(*raw, T, U, 10_000)
    assume(_merge_boundary_free(*prune_ref(*raw, T)[0], U))
    assert_mixture_equal(f.intensity, ref, "reduce()")
    before = float(np.sum(raw[0]))
    assert abs(f.pruned_weight - dropped) <= 1e-12 * dropped + 1e-15 * before, (
        f.pruned_weight,
        dropped,
    )


def test_filter_tracks_two_targets():
    """A 2-D constant-velocity scene, two targets, no clutter: after a few scans the filter's
    cardinality is ~2 and extract finds both targets."""
    dt = 1.0
    F = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1]], dtype=float)
    G = np.array([[dt**2 / 2, 0], [dt, 0], [0, dt**2 / 2], [0, dt]])
    Q = 0.01 * G @ G.T  # singular (rank 2): must be accepted
    H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    R = 0.01 * np.eye(2)
    birth = gm(
        (
            np.array([0.1, 0.1]),
            np.array([[0.0, 0, 0, 0], [10.0, 0, 10.0, 0]]),
            np.stack([np.diag([4.0, 1.0, 4.0, 1.0])] * 2),
        )
    )
    model = rfswarm.PhdModel(
        F,
        Q,
        H,
        R,
        p_survival=0.99,
        p_detection=0.98,
        clutter_intensity=rfswarm.uniform_clutter(1.0, [-50, -50], [50, 50]),
        birth=birth,
    )
    f = rfswarm.GmPhdFilter(model)
    x = np.array([[0.0, 1.0, 0.0, 0.5], [10.0, -0.5, 10.0, 0.0]])
    for _ in range(8):
        x = x @ F.T
        f.step(x @ H.T)
    assert abs(f.cardinality - 2.0) < 0.1
    est = f.extract()
    assert est.shape == (2, 4)
    res = rfswarm.ospa(est[:, [0, 2]], x[:, [0, 2]], c=10.0, p=2.0)
    assert res["ospa"] < 0.2


# ----------------------------------------------------------------------------------------------
# OSPA
# ----------------------------------------------------------------------------------------------


@st.composite
def point_set_pairs(draw, max_m, max_n, dims=(1, 2, 3)):
    d = draw(st.sampled_from(dims))
    m = draw(st.integers(0, max_m))
    n = draw(st.integers(0, max_n))
    X = draw(hnp.arrays(np.float64, (m, d), elements=finite_floats(-5.0, 5.0)))
    Y = draw(hnp.arrays(np.float64, (n, d), elements=finite_floats(-5.0, 5.0)))
    return X, Y


cutoffs = finite_floats(0.5, 20.0)
orders = finite_floats(1.0, 3.0)


def _check_ospa(got, want, p):
    assert set(got) >= {"ospa", "localization", "cardinality"}
    for k in ("ospa", "localization", "cardinality"):
        assert isinstance(got[k], float)
        assert abs(got[k] - want[k]) <= 1e-9 * max(want[k], 1e-12), f"{k}: {got[k]} vs {want[k]}"
    # decomposition ospa^p = loc^p + card^p
    lhs = got["ospa"] ** p
    rhs = got["localization"] ** p + got["cardinality"] ** p
    assert abs(lhs - rhs) <= 1e-12 * max(lhs, 1e-300) + 1e-300, (lhs, rhs)


@given(point_set_pairs(6, 6), cutoffs, orders)
def test_ospa_matches_bruteforce(sets, c, p):
    X, Y = sets
    if X.shape[0] == 0 and Y.shape[0] == 0:
        X = X.reshape(0, 2)
        Y = Y.reshape(0, 2)
    _check_ospa(rfswarm.ospa(X, Y, c=c, p=p), ospa_bruteforce(X, Y, c, p), p)


def _ospa_lsa(X, Y, c, p):
    m, n = X.shape[0], Y.shape[0]
    if m > n:
        X, Y, m, n = Y, X, n, m
    if n == 0:
        return {"ospa": 0.0, "localization": 0.0, "cardinality": 0.0}
    loc = 0.0
    if m:
        D = np.minimum(np.linalg.norm(X[:, None, :] - Y[None, :, :], axis=2), c) ** p
        r, k = linear_sum_assignment(D)
        loc = float(D[r, k].sum())
    card = c**p * (n - m)
    return {
        "ospa": ((loc + card) / n) ** (1 / p),
        "localization": (loc / n) ** (1 / p),
        "cardinality": (card / n) ** (1 / p),
    }


@given(point_set_pairs(40, 55), cutoffs, orders)
def test_ospa_matches_linear_sum_assignment(sets, c, p):
    X, Y = sets
    assume(X.shape[0] + Y.shape[0] > 0)
    _check_ospa(rfswarm.ospa(X, Y, c=c, p=p), _ospa_lsa(X, Y, c, p), p)
    _check_ospa(rfswarm.ospa(Y, X, c=c, p=p), _ospa_lsa(X, Y, c, p), p)


def test_ospa_assignment_is_on_the_cut_off_distance():
    """X = {0, 4}, Y = {3.9, 100}, c = 5, p = 1.  On d the best assignment is 0->3.9, 4->100
    (3.9 + 96 = 99.9 < 100 + 0.1); on min(d, c) it is 0->100, 4->3.9 (5 + 0.1 = 5.1 < 3.9 + 5):
    ospa = 5.1 / 2, not 8.9 / 2 (what cutting off after a d-optimal assignment gives)."""
    res = rfswarm.ospa(np.array([[0.0], [4.0]]), np.array([[3.9], [100.0]]), c=5.0, p=1.0)
    assert res["ospa"] == pytest.approx(5.1 / 2.0, rel=1e-13)
    assert res["localization"] == pytest.approx(5.1 / 2.0, rel=1e-13)
    assert res["cardinality"] == 0.0
    # one set empty: ospa = c, all cardinality
    res = rfswarm.ospa(np.zeros((0, 2)), np.ones((3, 2)), c=7.0, p=2.0)
    assert res == {"ospa": 7.0, "localization": 0.0, "cardinality": 7.0}


# ----------------------------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------------------------


def _valid(dx=2, dz=1):
    F = np.eye(dx)
    Q = 0.1 * np.eye(dx)
    H = np.zeros((dz, dx))
    H[0, 0] = 1.0
    R = 0.5 * np.eye(dz)
    birth = gm((np.array([0.1]), np.zeros((1, dx)), np.eye(dx)[None]))
    return dict(
        F=F, Q=Q, H=H, R=R, p_survival=0.9, p_detection=0.8, clutter_intensity=0.1, birth=birth
    )


def _model(**over):
    kw = _valid()
    kw.update(over)
    return rfswarm.PhdModel(kw.pop("F"), kw.pop("Q"), kw.pop("H"), kw.pop("R"), **kw)


def _prior(dx=2):
    return gm(
        (np.array([1.0, 0.5]), np.array([[0.0] * dx, [1.0] * dx]), np.stack([np.eye(dx)] * 2))
    )


@pytest.mark.parametrize(
    "name, value",
    [
        ("p_detection", -0.1),
        ("p_detection", 1.0000001),
        ("p_detection", float("nan")),
        ("p_survival", -1e-9),
        ("p_survival", 2.0),
        ("p_survival", float("inf")),
    ],
)
def test_bad_probabilities(name, value):
    raises_naming(ValueError, name, _model, **{name: value})


@pytest.mark.parametrize(
    "R",
    [
        np.array([[0.0]]),
        np.array([[-1.0]]),
        np.array([[float("nan")]]),
    ],
)
def test_non_spd_R_1d(R):
    raises_naming(ValueError, "R", _model, R=R)


def test_non_spd_R():
    kw = _valid(dx=2, dz=2)
    H = np.eye(2)
    for R in (
        np.array([[1.0, 2.0], [2.0, 1.0]]),  # indefinite
        np.array([[1.0, 1.0], [1.0, 1.0]]),  # singular PSD: not SPD
        np.array([[1.0, 0.5], [0.0, 1.0]]),
    ):  # not symmetric
        raises_naming(
            ValueError,
            "R",
            rfswarm.PhdModel,
            kw["F"],
            kw["Q"],
            H,
            R,
            p_survival=0.9,
            p_detection=0.8,
            clutter_intensity=0.1,
            birth=kw["birth"],
        )


@pytest.mark.parametrize(
    "Q",
    [
        np.array([[1.0, 0.0], [0.0, -0.1]]),  # not PSD
        np.array([[1.0, 2.0], [2.0, 1.0]]),  # indefinite
        np.array([[1.0, 0.3], [0.0, 1.0]]),  # not symmetric
        np.array([[1.0, np.nan], [np.nan, 1.0]]),
    ],
)
def test_bad_Q(Q):
    raises_naming(ValueError, "Q", _model, Q=Q)


def test_singular_psd_Q_accepted():
    G = np.array([[0.5], [1.0]])
    m = _model(Q=G @ G.T)
    out = phdf.predict(_prior(), m)
    assert out.n_components == 3


@pytest.mark.parametrize(
    "F, names",
    [
        (np.ones((2, 3)), ("F",)),
        (np.eye(2)[None], ("F",)),
        (np.array([[np.inf, 0], [0, 1]]), ("F",)),
        # a square F of the wrong size: F, or the argument it disagrees with, may be blamed
        (np.eye(3), ("F", "Q", "H", "birth")),
    ],
)
def test_bad_F(F, names):
    raises_naming(ValueError, names, _model, F=F)


@pytest.mark.parametrize(
    "H", [np.ones((1, 3)), np.ones(2), np.ones((2, 2)), np.array([[np.nan, 0.0]])]
)
def test_bad_H(H):
    # (2, 2) H with a (1, 1) R: either argument may be blamed for the mismatch
    raises_naming(ValueError, ("H", "R"), _model, H=H)


def test_bad_birth_dimension():
    raises_naming(
        ValueError, "birth", _model, birth=gm((np.array([0.1]), np.zeros((1, 3)), np.eye(3)[None]))
    )


def test_bad_clutter_constant():
    raises_naming(ValueError, "clutter_intensity", _model, clutter_intensity=-1.0)
    raises_naming(ValueError, "clutter_intensity", _model, clutter_intensity=float("nan"))


@pytest.mark.parametrize(
    "Z",
    [
        np.zeros((2, 2)),  # wrong measurement dimension (dz = 1)
        np.array([[np.nan]]),
        np.array([[np.inf]]),
        np.array([[0.0], [-np.inf]]),
        np.zeros((1, 1, 1)),
    ],
)
def test_bad_Z(Z):
    m = _model()
    raises_naming(ValueError, "Z", phdf.update, _prior(), m, Z)
    f = rfswarm.GmPhdFilter(m, initial=_prior())
    f.predict()
    raises_naming(ValueError, "Z", f.update, Z)
    before = f.intensity
    raises_naming(ValueError, "Z", f.step, Z)
    assert_unchanged(f, before)


def assert_unchanged(f, before):
    """A failed call left the filter's intensity exactly as it was (no half-done predict)."""
    after = f.intensity
    for name in ("weights", "means", "covs"):
        np.testing.assert_array_equal(getattr(after, name), getattr(before, name), err_msg=name)


def test_bad_mixture_dimension_for_model():
    raises_naming(
        ValueError, ("mixture", "initial", "intensity"), phdf.predict, _prior(dx=3), _model()
    )
    raises_naming(ValueError, "initial", rfswarm.GmPhdFilter, _model(), initial=_prior(dx=3))


@pytest.mark.parametrize(
    "ret",
    [
        lambda Z: np.ones(Z.shape[0] + 1),  # wrong length
        lambda Z: np.ones((Z.shape[0], 2)),  # wrong shape
        lambda Z: -np.ones(Z.shape[0]),  # negative
        lambda Z: np.full(Z.shape[0], np.nan),
    ],
)
def test_bad_clutter_callable(ret):
    m = _model(clutter_intensity=ret)
    Z = np.array([[0.1], [0.2], [0.3]])
    raises_naming(ValueError, ("clutter_intensity", "clutter"), phdf.update, _prior(), m, Z)
    f = rfswarm.GmPhdFilter(m, initial=_prior())
    before = f.intensity
    raises_naming(ValueError, ("clutter_intensity", "clutter"), f.step, Z)
    assert_unchanged(f, before)


def test_bad_clutter_override():
    m = _model()
    Z = np.array([[0.1], [0.2]])
    for bad in (np.ones(3), -np.ones(2), np.array([1.0, np.nan])):
        raises_naming(ValueError, "clutter", phdf.update, _prior(), m, Z, clutter=bad)


@pytest.mark.parametrize("gate", [-0.5, 1.5, float("nan")])
def test_bad_gate_probability(gate):
    raises_naming(
        ValueError,
        "gate_probability",
        phdf.update,
        _prior(),
        _model(),
        np.array([[0.1]]),
        gate_probability=gate,
    )


@pytest.mark.parametrize("bad", [0, -1, 2**70])
def test_bad_max_components(bad):
    """Out of range (2**70 is beyond a Rust integer): a ValueError naming it, not pyo3's OverflowError."""
    raises_naming(ValueError, "max_components", rfswarm.GmPhdFilter, _model(), max_components=bad)
    raises_naming(ValueError, "max_components", phdf.cap, _prior(), bad)


def test_empty_Z_and_zero_component_scan_work():
    m = _model(birth=gm(empty(2)))
    f = rfswarm.GmPhdFilter(m)
    f.step(np.zeros((0, 1)))  # empty scan, empty intensity
    assert f.intensity.n_components == 0 and f.cardinality == 0.0 and f.pruned_weight == 0.0
    f = rfswarm.GmPhdFilter(m, initial=_prior())
    f.step(np.zeros((0, 1)))
    # survivors 0.9 (1, 0.5), missed 0.2 of that; then merged (d^2 = 2 / 1.1 <= 4): one component
    assert f.intensity.n_components == 1
    assert f.cardinality == pytest.approx(0.9 * 0.2 * 1.5, rel=1e-14)
    np.testing.assert_allclose(f.intensity.means[0], [1 / 3, 1 / 3], rtol=1e-14)


# ----------------------------------------------------------------------------------------------
# large cases: the k-d-tree gating (>= 4096 pairs), tree merging (>= 64 components) and the
# parallel paths of the core must give the plain algorithm's result (seeded NumPy draws: drawing
# hundreds of covariances through hypothesis would be slow)
# ----------------------------------------------------------------------------------------------


def _rng_spd(rng, d, lo=0.05, hi=1.0):
    A = rng.uniform(-1.0, 1.0, (d, d))
    P = rng.uniform(lo, hi) * (A @ A.T + rng.uniform(0.1, 2.0) * np.eye(d))
    return 0.5 * (P + P.T)


def _all_d2(m, P, Z=None, H=None, R=None):
    """Every Mahalanobis distance: merge pairs (m_i - m_j)^T P_i^-1 (m_i - m_j) when Z is None,
    else gate pairs (z_l - H m_j)^T S_j^-1 (z_l - H m_j)."""
    if Z is None:
        Pi = np.linalg.inv(P)
        D = m[:, None, :] - m[None, :, :]  # D[i, j] = m_i - m_j
        return np.einsum("ijk,ikl,ijl->ij", D, Pi, D)
    eta = m @ H.T
    Si = np.linalg.inv(np.einsum("ab,jbc,dc->jad", H, P, H) + R)
    D = Z[None, :, :] - eta[:, None, :]
    return np.einsum("jlk,jkn,jln->jl", D, Si, D)


@pytest.mark.parametrize("seed", range(6))
def test_large_update_matches_reference(seed):
    rng = np.random.default_rng(1000 + seed)
    dx, dz = [(2, 1), (4, 2), (6, 3), (4, 4), (6, 2), (2, 2)][seed]
    J, M = int(rng.integers(64, 80)), int(rng.integers(64, 80))  # J * M >= 4096: tree gating
    w = rng.uniform(0.01, 1.5, J)
    m = rng.uniform(-20.0, 20.0, (J, dx))
    P = np.stack([_rng_spd(rng, dx) for _ in range(J)])
    H = rng.uniform(-1.0, 1.0, (dz, dx))
    R = _rng_spd(rng, dz, 0.05, 0.5)
    near = rng.integers(0, J, M)
    Z = m[near] @ H.T + rng.normal(0.0, 1.0, (M, dz))
    Z[M // 2 :] = rng.uniform(-25.0, 25.0, (M - M // 2, dz))  # half of them clutter-like
    p_d = float(rng.uniform(0.5, 0.99))
    clutter = Clutter(1e-3, rng.uniform(-1, 1, dz)) if seed % 2 else 1e-3
    gate = float(rng.uniform(0.9, 0.999))
    gamma = gate_threshold(gate, dz)
    d2 = _all_d2(m, P, Z, H, R)
    assert np.all(np.abs(d2 - gamma) > 1e-7 * gamma), "seed with a pair on the gate boundary"
    assert 0 < np.sum(d2 <= gamma) < J * M  # the gate matters
    model = update_only_model(H, R, p_d, clutter)
    pred = (w, m, P)
    for g in (gate, None):
        out = phdf.update(gm(pred), model, Z, gate_probability=g)
        ref = update_ref(*pred, H, R, p_d, clutter, Z, gate_probability=g)
        assert_mixture_equal(out, ref, f"large update (dx={dx}, dz={dz}, gate={g})")


@pytest.mark.parametrize("seed", range(5))
def test_large_merge_matches_reference(seed):
    rng = np.random.default_rng(2000 + seed)
    d = [1, 2, 4, 6, 3][seed]
    ws, ms, Ps = [], [], []
    n_target = int(rng.integers(64, 220))  # >= 64: the tree merge
    while len(ws) < n_target:
        c = rng.uniform(-40.0, 40.0, d)
        for _ in range(int(rng.integers(1, 7))):
            Pk = _rng_spd(rng, d, 0.05, 1.0)
            ms.append(c + np.linalg.cholesky(Pk) @ rng.uniform(-1.5, 1.5, d))
            Ps.append(Pk)
            ws.append(
                float(rng.choice([0.1, 0.25, 0.5]))
                if rng.random() < 0.3
                else float(rng.uniform(1e-3, 2.0))
            )
    w, m, P = np.array(ws), np.array(ms), np.array(Ps)
    U = float(rng.uniform(1.0, 9.0))
    d2 = _all_d2(m, P)
    assert np.all(np.abs(d2 - U) > 1e-7 * U), "seed with a pair on the merge boundary"
    out = phdf.merge(gm((w, m, P)), U)
    ref = merge_ref(w, m, P, U)
    assert ref[0].shape[0] < w.shape[0] * 0.9  # merges happen
    assert_mixture_equal(out, ref, f"large merge (n={w.shape[0]}, d={d})")
    out = phdf.reduce(gm((w, m, P)), 0.05, U, 40)
    assert_mixture_equal(out, reduce_ref(w, m, P, 0.05, U, 40)[0], "large reduce")


@pytest.mark.parametrize("seed", range(2))
def test_large_filter_run_matches_reference_loop(seed):
    """50 targets (2-D constant velocity), clutter, births at the targets' starts, gating: the
    scans have > 4096 component-measurement pairs and > 64 components to merge."""
    rng = np.random.default_rng(3000 + seed)
    dt = 1.0
    F = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1]], dtype=float)
    G = np.array([[dt**2 / 2, 0], [dt, 0], [0, dt**2 / 2], [0, dt]])
    Q = 0.05 * G @ G.T
    H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    R = 0.25 * np.eye(2)
    n = 50
    x = np.column_stack(
        [rng.uniform(-80, 80, n), rng.normal(0, 1, n), rng.uniform(-80, 80, n), rng.normal(0, 1, n)]
    )
    birth = (
        np.full(n, 0.05),
        x * np.array([1, 0, 1, 0]),
        np.stack([np.diag([4.0, 2.0, 4.0, 2.0])] * n),
    )
    low, high = np.array([-120.0, -120.0]), np.array([120.0, 120.0])
    kappa = rfswarm.uniform_clutter(40.0, low, high)
    mdict = dict(
        F=F, Q=Q, H=H, R=R, p_survival=0.98, p_detection=0.9, clutter=kappa, birth=birth, spawn=()
    )
    scans = []
    for _ in range(4):
        x = x @ F.T
        det = rng.random(n) < 0.9
        Zt = x[det] @ H.T + rng.normal(0, 0.5, (int(det.sum()), 2))
        Zc = rng.uniform(low, high, (int(rng.poisson(40)), 2))
        scans.append(rng.permutation(np.vstack([Zt, Zc])))
    model = rfswarm.PhdModel(
        F, Q, H, R, p_survival=0.98, p_detection=0.9, clutter_intensity=kappa, birth=gm(birth)
    )
    f = rfswarm.GmPhdFilter(
        model, prune_threshold=1e-5, merge_threshold=4.0, max_components=150, gate_probability=0.999
    )
    ref = filter_run_ref(mdict, scans, None, 1e-5, 4.0, 150, 0.999)
    for k, (Z, (rmix, _dropped, before)) in enumerate(zip(scans, ref)):
        f.step(Z)
        assert_mixture_equal(f.intensity, rmix, f"large run, scan {k}")
        assert abs(f.pruned_weight - (before - float(np.sum(rmix[0])))) <= 1e-9 * before
    assert abs(f.cardinality - n) < 10


@given(phd_problems(), st.sampled_from([1e-5, 1e-3, 0.05]))
def test_fused_prune_in_update_equals_update_then_prune(pb, T):
    model = make_model(pb)
    pred = predict_ref(*pb["prior"], pb["F"], pb["Q"], pb["p_survival"], pb["birth"], pb["spawn"])
    fused = phdf.update(gm(pred), model, pb["Z"], prune_threshold=T)
    ref, _ = prune_ref(
        *update_ref(*pred, pb["H"], pb["R"], pb["p_detection"], pb["clutter"], pb["Z"]), T
    )
    assert_mixture_equal(fused, ref, "update(prune_threshold=T)")
