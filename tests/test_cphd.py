"""GM-CPHD filter (Vo, Vo & Cantoni 2007) of rfswarm against the NumPy reference in
``tests/reference/cphd.py``, and the reference against an independent oracle: the exact Bayes
posterior of an i.i.d. cluster process by enumeration of every association (the CPHD update is exact
for such a prior).  Then the properties the recursion must have (mean cardinality equals total
weight, independence of the clutter rate at fixed kappa, the PHD when the cardinality is Poisson),
hundreds of measurements against an mpmath evaluation at 50 digits, the filter object, bad input,
and a tracking scenario where the CPHD's count must beat the PHD's.

Comparisons are component by component, in order (missed detections, then measurement-major), and
the cardinality distributions entry by entry: every quantity is a ratio of sums of positive terms,
so relative accuracy is expected of each entry."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from hypothesis import assume, given, note, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import rfswarm
from reference.cphd import (
    add_births_ref,
    birth_mass,
    cardinality_map_ref,
    cphd_bruteforce_ref,
    cphd_extract_ref,
    cphd_filter_run_ref,
    cphd_predict_ref,
    cphd_update_ref,
    esf,
    esf_leave_one_out,
    initial_cardinality_ref,
    predict_cardinality_ref,
    truncated_poisson,
)
from reference.phd import empty, gate_threshold, mahalanobis2, update_ref
from rfswarm import phd as phdf
from strategies import finite_floats, spd_matrices
from test_phd import (
    Clutter,
    arrays,
    assert_mixture_equal,
    gm,
    measurement_sets,
    mixtures,
    psd_matrices,
    raises_naming,
    transition_matrices,
)

RTOL = 1e-9
_unit = finite_floats(-1.0, 1.0)


def assert_card_equal(got, ref, what="cardinality", rtol=RTOL):
    """Same length, float64 ndarray, entry by entry relative (absolute floor at the edge of the
    subnormal range)."""
    assert isinstance(got, np.ndarray) and got.dtype == np.float64, f"{what}: {type(got)}"
    ref = np.asarray(ref, dtype=float)
    assert got.shape == ref.shape, f"{what}: shape {got.shape}, expected {ref.shape}"
    assert np.all(np.isfinite(got)), f"{what}: non-finite entries {got}"
    bad = np.nonzero(np.abs(got - ref) > rtol * np.abs(ref) + 1e-290)[0]
    assert bad.size == 0, (
        f"{what}: entries {bad.tolist()} differ: got {got[bad]}, expected {ref[bad]}"
    )


def mean_of(pi):
    return float(np.dot(np.arange(len(pi)), pi))


# ----------------------------------------------------------------------------------------------
# strategies
# ----------------------------------------------------------------------------------------------


@st.composite
def cardinalities(draw, N):
    """A cardinality distribution on 0..N: arbitrary (with zeros), a truncated Poisson, or a delta."""
    kind = draw(st.sampled_from(["arbitrary", "poisson", "delta"]))
    if kind == "arbitrary":
        v = draw(
            hnp.arrays(
                np.float64, (N + 1,), elements=st.one_of(st.just(0.0), finite_floats(1e-3, 1.0))
            )
        )
        if not v.sum() > 0:
            v[draw(st.integers(0, N))] = 1.0
    elif kind == "poisson":
        v = truncated_poisson(draw(finite_floats(0.0, 1.5 * N)), N)
    else:
        v = np.zeros(N + 1)
        v[draw(st.integers(0, N))] = 1.0
    return v / v.sum()


@st.composite
def cphd_problems(draw, max_prior=5, max_m=6, max_n=10, dims_x=(2, 4), dims_z=(1, 2)):
    """A random small GM-CPHD problem: model arrays, prior mixture and cardinality, clutter rate,
    measurements near the reference's predicted components or uniform."""
    dx = draw(st.sampled_from(dims_x))
    dz = draw(st.sampled_from(dims_z))
    F = draw(transition_matrices(dx))
    Q = draw(psd_matrices(dx))
    H = draw(hnp.arrays(np.float64, (dz, dx), elements=_unit))
    R = draw(spd_matrices(dz))
    p_s = draw(finite_floats(0.5, 1.0))
    p_d = draw(finite_floats(0.5, 0.999))
    lam = draw(finite_floats(0.1, 20.0))
    k0 = draw(finite_floats(1e-3, 1.0))
    kappa = (
        Clutter(k0, draw(hnp.arrays(np.float64, (dz,), elements=_unit)))
        if draw(st.booleans())
        else k0
    )
    birth = draw(mixtures(dx, 0, 2)) if draw(st.booleans()) else empty(dx)
    spawn = []
    if draw(st.booleans()):
        spawn.append(
            (
                draw(finite_floats(0.01, 0.5)),
                draw(transition_matrices(dx)),
                draw(hnp.arrays(np.float64, (dx,), elements=_unit)),
                draw(psd_matrices(dx)),
            )
        )
    prior = draw(mixtures(dx, 0, max_prior))
    N = draw(st.integers(1, max_n))
    pi = draw(cardinalities(N))
    pred, pi_pred = cphd_predict_ref(*prior, pi, F, Q, p_s, birth, spawn)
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
        clutter_rate=lam,
        birth=birth,
        spawn=spawn,
        prior=prior,
        pi=pi,
        N=N,
        pred=pred,
        pi_pred=pi_pred,
        Z=Z,
    )


def make_model(pb):
    return rfswarm.PhdModel(
        pb["F"],
        pb["Q"],
        pb["H"],
        pb["R"],
        p_survival=pb["p_survival"],
        p_detection=pb["p_detection"],
        clutter_intensity=pb["clutter"],
        birth=gm(pb["birth"]),
        spawn=[tuple(t) for t in pb["spawn"]] or None,
    )


def update_only_model(H, R, p_detection, clutter):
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


def ref_update(pb, **kw):
    return cphd_update_ref(
        *pb["pred"],
        pb["pi_pred"],
        pb["H"],
        pb["R"],
        pb["p_detection"],
        kw.pop("clutter", pb["clutter"]),
        kw.pop("clutter_rate", pb["clutter_rate"]),
        pb["Z"],
        **kw,
    )


def gate_boundary_free(pred, H, R, Z, gamma):
    """No pair within rounding of the gate boundary (the decision would be a coin toss)."""
    w, m, P = pred
    for z in Z:
        for j in range(w.shape[0]):
            v = mahalanobis2(z, H @ m[j], H @ P[j] @ H.T + R)
            if abs(v - gamma) <= 1e-7 * gamma:
                return False
    return True


# ----------------------------------------------------------------------------------------------
# the oracle itself: hand-checked numbers, and the exact Bayes posterior by enumeration
# ----------------------------------------------------------------------------------------------


def test_reference_esf_by_hand():
    assert esf([1.0, 2.0, 3.0]) == [1.0, 6.0, 11.0, 6.0]
    assert esf([1.0, 2.0, 3.0], 1) == [1.0, 6.0]
    assert esf([2.0], 3) == [1.0, 2.0, 0.0, 0.0]
    assert esf([]) == [1.0]
    loo = esf_leave_one_out([1.0, 2.0, 3.0], 2)
    assert loo == [[1.0, 5.0, 6.0], [1.0, 4.0, 3.0], [1.0, 3.0, 2.0]]


def test_reference_predict_cardinality_by_hand():
    # two targets for sure, p_s = 1/2, no births: Binomial(2, 1/2)
    np.testing.assert_allclose(predict_cardinality_ref([0, 0, 1.0], 0.5, 0.0), [0.25, 0.5, 0.25])
    # p_s = 1 (0^0 = 1): unchanged; then a Poisson(mu) birth, truncated at N = 2 and renormalized
    mu = 0.7
    pb = [math.exp(-mu), mu * math.exp(-mu), mu**2 / 2 * math.exp(-mu)]
    got = predict_cardinality_ref([0.5, 0.5, 0.0], 1.0, mu)
    want = np.array([0.5 * pb[0], 0.5 * pb[1] + 0.5 * pb[0], 0.5 * pb[2] + 0.5 * pb[1]])
    np.testing.assert_allclose(got, want / want.sum(), rtol=1e-15)
    # mu_b: births plus spawn weight times the prior's total weight
    birth = (np.array([0.1, 0.2]), np.zeros((2, 1)), np.ones((2, 1, 1)))
    spawn = [(0.5, np.eye(1), np.zeros(1), np.eye(1)), (0.25, np.eye(1), np.zeros(1), np.eye(1))]
    assert birth_mass(np.array([1.0, 3.0]), birth, spawn) == pytest.approx(0.3 + 0.75 * 4.0)


@given(
    st.integers(1, 12).flatmap(lambda N: st.tuples(cardinalities(N), st.just(N))),
    finite_floats(0.0, 1.0),
    finite_floats(0.0, 6.0),
)
def test_reference_predict_cardinality_is_the_pgf_composition(case, p_s, mu):
    """pi_pred's generating function is G_pi(1 - p_s + p_s t) exp(mu (t - 1)) (binomial thinning,
    then an independent Poisson), here multiplied out as polynomials and truncated at N."""
    pi, N = case
    P = np.polynomial.polynomial
    thinned = np.zeros(1)
    for n in range(N + 1):
        thinned = P.polyadd(thinned, pi[n] * P.polypow([1.0 - p_s, p_s], n))
    pois = np.array([math.exp(-mu) * mu**k / math.factorial(k) for k in range(N + 1)])
    want = P.polymul(thinned, pois)[: N + 1]
    want = np.concatenate([want, np.zeros(N + 1 - want.shape[0])])
    got = predict_cardinality_ref(pi, p_s, mu)
    np.testing.assert_allclose(got, want / want.sum(), rtol=1e-10, atol=1e-300)


def test_reference_update_by_hand():
    """One target for sure (pi = delta_1), N(0, 1), H = R = 1, one measurement z = 1:
    detected w.p. p_d g / (q kappa + p_d g), g = N(1; 0, 2), whatever lambda is."""
    g = math.exp(-0.25) / math.sqrt(4 * math.pi)
    pd, kap = 0.8, 0.05
    for lam in (0.3, 7.0):
        (w, m, P), pi = cphd_update_ref(
            [1.0], [[0.0]], [[[1.0]]], [0.0, 1.0], [[1.0]], [[1.0]], pd, kap, lam, [[1.0]]
        )
        den = 0.2 * kap + pd * g
        np.testing.assert_allclose(w, [0.2 * kap / den, pd * g / den], rtol=1e-14)
        np.testing.assert_allclose(pi, [0.0, 1.0], rtol=1e-15)
        np.testing.assert_allclose(m[:, 0], [0.0, 0.5], rtol=1e-15)
    # no measurement, pi = (1/2, 1/2): P(n = 1 | nothing seen) = q / (1 + q)
    (w, _, _), pi = cphd_update_ref(
        [1.0], [[0.0]], [[[1.0]]], [0.5, 0.5], [[1.0]], [[1.0]], pd, kap, 1.0, np.zeros((0, 1))
    )
    np.testing.assert_allclose(pi, [1 / 1.2, 0.2 / 1.2], rtol=1e-15)
    np.testing.assert_allclose(w, [0.2 / 1.2], rtol=1e-15)


@st.composite
def tiny_problems(draw):
    """dx = dz in {1, 2}, J in 1..2, N <= 3, M <= 3: small enough to enumerate every association."""
    d = draw(st.sampled_from([1, 2]))
    H = np.eye(d) if draw(st.booleans()) else draw(hnp.arrays(np.float64, (d, d), elements=_unit))
    R = draw(spd_matrices(d))
    w, m, P = draw(mixtures(d, 1, 2, wlo=0.1, whi=2.0))
    N = draw(st.integers(1, 3))
    pi = draw(cardinalities(N))
    Z = draw(measurement_sets(H, (w, m, P), 3))
    p_d = draw(finite_floats(0.05, 0.99))
    lam = draw(finite_floats(0.1, 5.0))
    M = Z.shape[0]
    if draw(st.booleans()):
        kappa = draw(finite_floats(1e-2, 1.0))
    else:
        kappa = draw(hnp.arrays(np.float64, (M,), elements=finite_floats(1e-2, 1.0)))
    return dict(w=w, m=m, P=P, pi=pi, H=H, R=R, p_d=p_d, kappa=kappa, lam=lam, Z=Z)


@settings(max_examples=30)
@given(tiny_problems())
def test_reference_is_the_exact_bayes_posterior(tp):
    """The reference's updated cardinality and weights equal the exact posterior of an i.i.d.
    cluster process (what the CPHD update is exact for), computed by enumeration."""
    args = (
        tp["w"],
        tp["m"],
        tp["P"],
        tp["pi"],
        tp["H"],
        tp["R"],
        tp["p_d"],
        tp["kappa"],
        tp["lam"],
    )
    pi_bf, w_bf = cphd_bruteforce_ref(*args, tp["Z"])
    (w, _, _), pi = cphd_update_ref(*args, tp["Z"])
    note(f"pi {pi} vs {pi_bf}; w {w} vs {w_bf}")
    np.testing.assert_allclose(pi, pi_bf, rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(w, w_bf, rtol=1e-12, atol=1e-300)


@given(cphd_problems())
def test_reference_with_poisson_cardinality_is_the_phd(pb):
    """pi = Pois(W) (truncated far in the tail): the CPHD intensity is the PHD's (Vo & Ma)."""
    w = pb["pred"][0]
    N = int(np.sum(w)) + 80
    (cw, _, _), pi = cphd_update_ref(
        *pb["pred"],
        truncated_poisson(float(np.sum(w)), N),
        pb["H"],
        pb["R"],
        pb["p_detection"],
        pb["clutter"],
        pb["clutter_rate"],
        pb["Z"],
    )
    pw, _, _ = update_ref(*pb["pred"], pb["H"], pb["R"], pb["p_detection"], pb["clutter"], pb["Z"])
    np.testing.assert_allclose(cw, pw, rtol=1e-10, atol=1e-300)
    assert mean_of(pi) == pytest.approx(float(np.sum(pw)), rel=1e-10, abs=1e-300)


@given(cphd_problems())
def test_reference_mean_is_the_total_weight_and_lambda_cancels(pb):
    """sum of the updated weights = E_upd[n] whenever W > 0 (whether or not pi's mean is W); with
    W = 0 every weight is 0.  And lambda cancels: kappa fixed, the result does not depend on it."""
    (w, _, _), pi = ref_update(pb)
    if np.sum(pb["pred"][0]) > 0:
        assert mean_of(pi) == pytest.approx(float(np.sum(w)), rel=1e-11, abs=1e-300)
    else:
        assert np.all(w == 0.0)
    (w2, _, _), pi2 = ref_update(pb, clutter_rate=3.7 * pb["clutter_rate"])
    np.testing.assert_allclose(w2, w, rtol=1e-11, atol=1e-300)
    np.testing.assert_allclose(pi2, pi, rtol=1e-11, atol=1e-300)


def test_reference_high_precision_equals_float64_when_float64_suffices():
    rng = np.random.default_rng(7)
    J, M, N = 4, 5, 8
    w = rng.uniform(0.2, 1.5, J)
    m = rng.uniform(-2, 2, (J, 2))
    P = np.stack([np.eye(2) * rng.uniform(0.2, 1.0) for _ in range(J)])
    H, R = np.eye(2), 0.3 * np.eye(2)
    Z = rng.uniform(-2.5, 2.5, (M, 2))
    pi = rng.dirichlet(np.ones(N + 1))
    a = cphd_update_ref(w, m, P, pi, H, R, 0.8, 0.05, 4.0, Z, gate_probability=0.99)
    b = cphd_update_ref(w, m, P, pi, H, R, 0.8, 0.05, 4.0, Z, gate_probability=0.99, precision=40)
    assert a[0][0].shape == b[0][0].shape and a[0][0].shape[0] > J
    np.testing.assert_allclose(b[0][0], a[0][0], rtol=1e-13)
    np.testing.assert_allclose(b[1], a[1], rtol=1e-13)


def test_reference_extract_and_births_by_hand():
    w = np.array([0.5, 0.9, 0.5, 0.9, 0.1])
    m = np.arange(5.0)[:, None]
    assert cardinality_map_ref([0.0, 0.2, 0.2, 0.3, 0.3]) == 3
    np.testing.assert_array_equal(cphd_extract_ref(w, m, [0, 0, 0, 1.0])[:, 0], [1.0, 3.0, 0.0])
    assert cphd_extract_ref(w, m, [0, 0, 0, 0, 0, 0, 1.0]).shape == (5, 1)
    (bw, _, _), pi = add_births_ref(
        w[:1], m[:1], np.ones((1, 1, 1)), [0.5, 0.5], [0.2, 0.3], [[1.0], [2.0]], np.ones((2, 1, 1))
    )
    np.testing.assert_array_equal(bw, [0.5, 0.2, 0.3])
    e = math.exp(-0.5)
    np.testing.assert_allclose(pi, np.array([0.5 * e, 0.5 * e + 0.5 * 0.5 * e]) / (e * 1.25))
    np.testing.assert_allclose(initial_cardinality_ref(None, 3), [1, 0, 0, 0])
    np.testing.assert_allclose(
        initial_cardinality_ref([1.0, 1.0], 2), np.array([1, 2, 2]) / 5.0, rtol=1e-15
    )


# ----------------------------------------------------------------------------------------------
# Rust against the reference: predict and update
# ----------------------------------------------------------------------------------------------


@given(cphd_problems())
def test_cphd_predict_matches_reference(pb):
    mix, card = phdf.cphd_predict(gm(pb["prior"]), pb["pi"], make_model(pb))
    assert_mixture_equal(mix, pb["pred"], "cphd_predict intensity")
    assert_card_equal(card, pb["pi_pred"], "cphd_predict cardinality")


@given(cphd_problems(), st.data())
def test_cphd_predict_with_offsets_matches_reference(pb, data):
    J = pb["prior"][0].shape[0]
    off = data.draw(hnp.arrays(np.float64, (J, pb["dx"]), elements=_unit), label="offsets")
    mix, card = phdf.cphd_predict(gm(pb["prior"]), pb["pi"], make_model(pb), offsets=off)
    w, m, P = (a.copy() for a in pb["pred"])
    if J:
        m[-J:] += off  # survivors are the last J components
    assert_mixture_equal(mix, (w, m, P), "cphd_predict(offsets=) intensity")
    assert_card_equal(card, pb["pi_pred"], "cphd_predict(offsets=) cardinality")


@given(cphd_problems())
def test_cphd_update_matches_reference(pb):
    mix, card = phdf.cphd_update(
        gm(pb["pred"]), pb["pi_pred"], make_model(pb), pb["Z"], clutter_rate=pb["clutter_rate"]
    )
    ref, ref_pi = ref_update(pb)
    J, M = pb["pred"][0].shape[0], pb["Z"].shape[0]
    assert len(ref[0]) == J * (M + 1)
    assert_mixture_equal(mix, ref, "cphd_update intensity")
    assert_card_equal(card, ref_pi, "cphd_update cardinality")


@given(cphd_problems())
def test_cphd_predict_then_update_matches_reference(pb):
    model = make_model(pb)
    pm, pc = phdf.cphd_predict(gm(pb["prior"]), pb["pi"], model)
    mix, card = phdf.cphd_update(pm, pc, model, pb["Z"], clutter_rate=pb["clutter_rate"])
    ref, ref_pi = ref_update(pb)
    assert_mixture_equal(mix, ref, "cphd_predict + cphd_update intensity")
    assert_card_equal(card, ref_pi, "cphd_predict + cphd_update cardinality")


@given(cphd_problems(), finite_floats(0.5, 0.995))
def test_gated_cphd_update_matches_reference(pb, gate):
    gamma = gate_threshold(gate, pb["dz"])
    assume(gate_boundary_free(pb["pred"], pb["H"], pb["R"], pb["Z"], gamma))
    mix, card = phdf.cphd_update(
        gm(pb["pred"]),
        pb["pi_pred"],
        make_model(pb),
        pb["Z"],
        clutter_rate=pb["clutter_rate"],
        gate_probability=gate,
    )
    ref, ref_pi = ref_update(pb, gate_probability=gate)
    assert_mixture_equal(mix, ref, "gated cphd_update intensity")
    assert_card_equal(card, ref_pi, "gated cphd_update cardinality")


@given(cphd_problems(), st.data())
def test_cphd_update_with_clutter_override_matches_reference(pb, data):
    M = pb["Z"].shape[0]
    kap = data.draw(
        hnp.arrays(np.float64, (M,), elements=finite_floats(1e-4, 2.0)), label="clutter"
    )
    mix, card = phdf.cphd_update(
        gm(pb["pred"]),
        pb["pi_pred"],
        make_model(pb),
        pb["Z"],
        clutter_rate=pb["clutter_rate"],
        clutter=kap,
    )
    ref, ref_pi = ref_update(pb, clutter=kap)
    assert_mixture_equal(mix, ref, "cphd_update(clutter=) intensity")
    assert_card_equal(card, ref_pi, "cphd_update(clutter=) cardinality")


@given(cphd_problems(), st.sampled_from([1e-5, 1e-3, 0.05]))
def test_fused_prune_in_cphd_update_equals_reference(pb, T):
    mix, card = phdf.cphd_update(
        gm(pb["pred"]),
        pb["pi_pred"],
        make_model(pb),
        pb["Z"],
        clutter_rate=pb["clutter_rate"],
        prune_threshold=T,
    )
    ref, ref_pi = ref_update(pb, prune_threshold=T)
    assert_mixture_equal(mix, ref, "cphd_update(prune_threshold=T) intensity")
    assert_card_equal(card, ref_pi, "cphd_update(prune_threshold=T) cardinality")


def test_zero_weight_intensity_gives_zero_weights_not_nan():
    """W = 0: every weight 0 (no 1/W), and pi_upd(n) proportional to q^n pi(n)."""
    model = update_only_model(np.eye(2), 0.1 * np.eye(2), 0.75, 0.01)
    pred = gm((np.zeros(2), np.zeros((2, 2)), np.stack([np.eye(2)] * 2)))
    pi = np.array([0.25, 0.25, 0.5])
    mix, card = phdf.cphd_update(
        pred, pi, model, np.array([[0.0, 0.0], [1.0, 1.0]]), clutter_rate=2.0
    )
    assert mix.n_components == 6
    np.testing.assert_array_equal(mix.weights, np.zeros(6))
    want = pi * 0.25 ** np.arange(3)
    assert_card_equal(card, want / want.sum(), "W = 0 cardinality")


# ----------------------------------------------------------------------------------------------
# properties, on the Rust side
# ----------------------------------------------------------------------------------------------


@given(cphd_problems())
def test_mean_cardinality_is_the_total_weight(pb):
    """sum of the updated weights = E_upd[n] (an identity of the recursion when W > 0)."""
    assume(np.sum(pb["pred"][0]) > 0)
    mix, card = phdf.cphd_update(
        gm(pb["pred"]), pb["pi_pred"], make_model(pb), pb["Z"], clutter_rate=pb["clutter_rate"]
    )
    assert abs(float(np.sum(mix.weights)) - mean_of(card)) <= 1e-10 * max(mean_of(card), 1e-300)
    if pb["Z"].shape[0] == 0:  # only missed detections
        assert mix.n_components == pb["pred"][0].shape[0]


@given(cphd_problems(), finite_floats(0.01, 100.0))
def test_result_does_not_depend_on_the_clutter_rate_at_fixed_kappa(pb, factor):
    model = make_model(pb)
    a = phdf.cphd_update(
        gm(pb["pred"]), pb["pi_pred"], model, pb["Z"], clutter_rate=pb["clutter_rate"]
    )
    b = phdf.cphd_update(
        gm(pb["pred"]), pb["pi_pred"], model, pb["Z"], clutter_rate=factor * pb["clutter_rate"]
    )
    assert_mixture_equal(b[0], arrays(a[0]), "intensity at another clutter rate")
    assert_card_equal(b[1], a[1], "cardinality at another clutter rate")


@given(cphd_problems())
def test_poisson_cardinality_gives_the_phd_update(pb):
    W = float(np.sum(pb["pred"][0]))
    N = int(W) + 80  # the Poisson tail beyond N is below 1e-40
    model = make_model(pb)
    mix, card = phdf.cphd_update(
        gm(pb["pred"]), truncated_poisson(W, N), model, pb["Z"], clutter_rate=pb["clutter_rate"]
    )
    phd = phdf.update(gm(pb["pred"]), model, pb["Z"])
    assert_mixture_equal(mix, arrays(phd), "CPHD with Poisson cardinality vs PHD")
    assert abs(mean_of(card) - phd.total_weight) <= 1e-10 * max(phd.total_weight, 1e-300)


# ----------------------------------------------------------------------------------------------
# hundreds of measurements: lambda^M and e_j(xi) far beyond float64, against mpmath at 50 digits
# ----------------------------------------------------------------------------------------------


LARGE_CASES = [  # (seed, M, dz, gate_probability)
    (0, 300, 3, None),
    (1, 600, 2, None),
    (2, 600, 3, 0.999),
]


@pytest.mark.parametrize("seed, M, dz, gate", LARGE_CASES)
def test_large_measurement_sets_match_high_precision_reference(seed, M, dz, gate):
    """A dozen targets and clutter uniform in a box of volume 1e9, lambda = 50, kappa = 50 / 1e9:
    lambda^M ~ 10^509..10^1019 and xi_l ~ 10^7..10^8 for target measurements, so the plain
    formulas overflow float64 (the reference runs in mpmath at 50 digits)."""
    rng = np.random.default_rng(4000 + seed)
    H = np.hstack([np.eye(dz), np.zeros((dz, dz))])
    R = 4.0 * np.eye(dz)
    side = 1e9 ** (1.0 / dz)
    lam = 50.0
    kappa = lam / 1e9
    J = 12
    w = rng.uniform(0.6, 1.0, J)
    m = np.hstack([rng.uniform(0.1 * side, 0.9 * side, (J, dz)), rng.normal(0, 3.0, (J, dz))])
    P = np.stack([np.diag([25.0] * dz + [4.0] * dz) for _ in range(J)])
    det = [i for i in range(J) if rng.random() < 0.9]
    Zt = np.array(
        [H @ m[i] + rng.multivariate_normal(np.zeros(dz), H @ P[i] @ H.T + R) for i in det]
    )
    Zc = rng.uniform(0.0, side, (M - len(det), dz))
    Z = rng.permutation(np.vstack([Zt, Zc]))
    N = 40
    pi = 0.7 * truncated_poisson(float(np.sum(w)), N) + 0.3 * rng.dirichlet(np.ones(N + 1))
    pi = pi / pi.sum()
    p_d = 0.9
    assert M * math.log(lam) > math.log(sys.float_info.max)  # C_K(M) = e^-lambda lambda^M overflows
    if gate is not None:
        gamma = gate_threshold(gate, dz)
        assert gate_boundary_free((w, m, P), H, R, Z, gamma)
    model = update_only_model(H, R, p_d, kappa)

    mix, card = phdf.cphd_update(
        gm((w, m, P)), pi, model, Z, clutter_rate=lam, gate_probability=gate
    )
    assert np.all(np.isfinite(mix.weights)) and np.all(np.isfinite(card))
    ref, ref_pi = cphd_update_ref(
        w, m, P, pi, H, R, p_d, kappa, lam, Z, gate_probability=gate, precision=50
    )
    if gate is None:
        assert ref[0].shape[0] == J * (M + 1)
    assert_card_equal(card, ref_pi, f"large cardinality (M={M})")
    assert_mixture_equal(mix, ref, f"large intensity (M={M})")
    # the scene is resolved: the MAP count is the number of detected targets or close to it
    assert len(det) - 1 <= cardinality_map_ref(ref_pi) <= J + 2
    assert mean_of(card) == pytest.approx(float(np.sum(mix.weights)), rel=1e-9)


# ----------------------------------------------------------------------------------------------
# the filter object
# ----------------------------------------------------------------------------------------------


@st.composite
def filter_runs(draw):
    pb = draw(cphd_problems(max_prior=3, max_m=5))
    scans = [pb["Z"]]
    for _ in range(draw(st.integers(1, 3))):
        scans.append(draw(measurement_sets(pb["H"], pb["pred"], 5)))
    T = draw(st.sampled_from([1e-5, 1e-3, 1e-2]))
    U = draw(finite_floats(0.5, 9.0))
    jmax = draw(st.integers(1, 6))
    gate = draw(st.one_of(st.none(), finite_floats(0.5, 0.999)))
    use_initial = draw(st.booleans()) and float(np.sum(pb["prior"][0])) <= pb["N"]
    use_card = draw(st.booleans())
    return pb, scans, T, U, jmax, gate, use_initial, use_card


def _make_filter(pb, T, U, jmax, gate, use_initial, use_card):
    return rfswarm.GmCphdFilter(
        make_model(pb),
        clutter_rate=pb["clutter_rate"],
        max_cardinality=pb["N"],
        prune_threshold=T,
        merge_threshold=U,
        max_components=jmax,
        initial=gm(pb["prior"]) if use_initial else None,
        initial_cardinality=pb["pi"] if use_card else None,
        gate_probability=gate,
    )


def _initial_state(pb, use_initial, use_card):
    mix = gm(pb["prior"]) if use_initial else gm(empty(pb["dx"]))
    if use_card:
        card = pb["pi"]
    else:
        card = initial_cardinality_ref(pb["prior"][0] if use_initial else None, pb["N"])
    return mix, card


@given(filter_runs())
def test_filter_step_equals_the_free_functions(run):
    pb, scans, T, U, jmax, gate, use_initial, use_card = run
    model = make_model(pb)
    f = _make_filter(pb, T, U, jmax, gate, use_initial, use_card)
    mix, card = _initial_state(pb, use_initial, use_card)
    assert_card_equal(f.cardinality_distribution, card, "initial cardinality", rtol=1e-12)
    for k, Z in enumerate(scans):
        pm, pc = phdf.cphd_predict(mix, card, model)
        raw, card = phdf.cphd_update(
            pm, pc, model, Z, clutter_rate=pb["clutter_rate"], gate_probability=gate
        )
        upd, card2 = phdf.cphd_update(
            pm,
            pc,
            model,
            Z,
            clutter_rate=pb["clutter_rate"],
            gate_probability=gate,
            prune_threshold=T,
        )
        assert_card_equal(card2, card, "fused prune leaves the cardinality", rtol=1e-12)
        mix = phdf.reduce(upd, T, U, jmax)
        f.step(Z)
        assert_mixture_equal(f.intensity, arrays(mix), f"scan {k}", rtol=1e-12)
        dist = f.cardinality_distribution
        assert_card_equal(dist, card, f"scan {k} cardinality", rtol=1e-12)
        assert isinstance(f.cardinality, float)
        assert f.cardinality == pytest.approx(mean_of(dist), rel=1e-12, abs=1e-300)
        assert f.cardinality_map == cardinality_map_ref(dist)
        assert f.n_components == mix.n_components
        np.testing.assert_array_equal(f.means, f.intensity.means)
        np.testing.assert_array_equal(
            f.extract(), cphd_extract_ref(f.intensity.weights, f.intensity.means, dist)
        )
        lost = float(np.sum(raw.weights)) - mix.total_weight
        assert abs(f.pruned_weight - lost) <= 1e-9 * max(float(np.sum(raw.weights)), 1e-300)


@given(filter_runs())
def test_filter_run_matches_reference_loop(run):
    pb, scans, T, U, jmax, gate, use_initial, use_card = run
    f = _make_filter(pb, T, U, jmax, gate, use_initial, use_card)
    ref = cphd_filter_run_ref(
        pb,
        scans,
        pb["clutter_rate"],
        pb["N"],
        initial=pb["prior"] if use_initial else None,
        initial_cardinality=pb["pi"] if use_card else None,
        prune_threshold=T,
        merge_threshold=U,
        max_components=jmax,
        gate_probability=gate,
    )
    for k, (Z, (rmix, rpi)) in enumerate(zip(scans, ref)):
        f.step(Z)
        assert_mixture_equal(f.intensity, rmix, f"scan {k}")
        assert_card_equal(f.cardinality_distribution, rpi, f"scan {k} cardinality")


@given(cphd_problems(max_m=5), st.sampled_from([1e-5, 1e-2]), finite_floats(0.5, 9.0))
def test_filter_update_without_reduce_then_reduce(pb, T, U):
    model = make_model(pb)
    f = rfswarm.GmCphdFilter(
        model,
        clutter_rate=pb["clutter_rate"],
        max_cardinality=pb["N"],
        prune_threshold=T,
        merge_threshold=U,
        max_components=10_000,
        initial=gm(pb["prior"]) if np.sum(pb["prior"][0]) <= pb["N"] else None,
        initial_cardinality=pb["pi"],
    )
    before = f.intensity
    f.predict()
    pm, pc = phdf.cphd_predict(before, pb["pi"], model)
    assert_mixture_equal(f.intensity, arrays(pm), "filter predict", rtol=1e-12)
    assert_card_equal(f.cardinality_distribution, pc, "filter predict cardinality", rtol=1e-12)
    f.update(pb["Z"], reduce=False)
    raw, card = phdf.cphd_update(pm, pc, model, pb["Z"], clutter_rate=pb["clutter_rate"])
    assert_mixture_equal(f.intensity, arrays(raw), "update(reduce=False)", rtol=1e-12)
    assert_card_equal(f.cardinality_distribution, card, "update(reduce=False) card", rtol=1e-12)
    unreduced = f.cardinality_distribution
    f.reduce()
    assert_mixture_equal(
        f.intensity, arrays(phdf.reduce(raw, T, U, 10_000)), "reduce()", rtol=1e-12
    )
    assert_card_equal(
        f.cardinality_distribution, unreduced, "reduce() leaves the cardinality", rtol=0.0
    )


@given(cphd_problems(), st.data())
def test_filter_predict_with_offsets(pb, data):
    assume(float(np.sum(pb["prior"][0])) <= pb["N"])
    J = pb["prior"][0].shape[0]
    off = data.draw(hnp.arrays(np.float64, (J, pb["dx"]), elements=_unit), label="offsets")
    model = make_model(pb)
    f = rfswarm.GmCphdFilter(
        model,
        clutter_rate=pb["clutter_rate"],
        max_cardinality=pb["N"],
        initial=gm(pb["prior"]),
        initial_cardinality=pb["pi"],
    )
    f.predict(offsets=off)
    pm, pc = phdf.cphd_predict(gm(pb["prior"]), pb["pi"], model, offsets=off)
    assert_mixture_equal(f.intensity, arrays(pm), "predict(offsets=)", rtol=1e-12)
    assert_card_equal(f.cardinality_distribution, pc, "predict(offsets=) cardinality", rtol=1e-12)


def _small_model(clutter=0.05, dx=2):
    return update_only_model(np.eye(dx)[:1], np.eye(1), 0.9, clutter)


def test_initial_cardinality_defaults_and_padding():
    model = _small_model()
    f = rfswarm.GmCphdFilter(model, clutter_rate=1.0, max_cardinality=6)
    assert_card_equal(f.cardinality_distribution, initial_cardinality_ref(None, 6), "delta_0")
    assert f.cardinality == 0.0 and f.cardinality_map == 0
    init = gm((np.array([1.5, 0.7]), np.zeros((2, 2)), np.stack([np.eye(2)] * 2)))
    f = rfswarm.GmCphdFilter(model, clutter_rate=1.0, max_cardinality=6, initial=init)
    assert_card_equal(
        f.cardinality_distribution, truncated_poisson(2.2, 6), "Poisson(2.2)", rtol=1e-13
    )
    f = rfswarm.GmCphdFilter(
        model,
        clutter_rate=1.0,
        max_cardinality=6,
        initial=init,
        initial_cardinality=[0.25, 0.25, 0.5],
    )
    assert_card_equal(f.cardinality_distribution, [0.25, 0.25, 0.5, 0, 0, 0, 0], "padded", rtol=0.0)
    assert f.cardinality == pytest.approx(1.25, rel=1e-15)
    assert f.cardinality_map == 2
    # within 1e-9 of 1 is accepted, and renormalized
    f = rfswarm.GmCphdFilter(
        model, clutter_rate=1.0, max_cardinality=2, initial_cardinality=[0.5, 0.5 + 5e-10]
    )
    assert_card_equal(
        f.cardinality_distribution,
        np.array([0.5, 0.5 + 5e-10, 0]) / (1 + 5e-10),
        "renormalized",
        rtol=1e-15,
    )


def test_extract_takes_the_map_count_of_heaviest_components():
    w = np.array([0.5, 0.9, 0.5, 0.9, 0.1])
    m = np.column_stack([np.arange(5.0), -np.arange(5.0)])
    init = gm((w, m, np.stack([np.eye(2)] * 5)))
    model = _small_model()
    # P(3) = P(4): the MAP is 3 (the smallest n); weights 0.9 tie (index 1 first), 0.5 tie (0 first)
    f = rfswarm.GmCphdFilter(
        model,
        clutter_rate=1.0,
        max_cardinality=4,
        initial=init,
        initial_cardinality=[0.0, 0.2, 0.2, 0.3, 0.3],
    )
    assert f.cardinality_map == 3
    np.testing.assert_array_equal(f.extract(), m[[1, 3, 0]])
    # fewer components than the MAP count: all of them, heaviest first
    f = rfswarm.GmCphdFilter(
        model,
        clutter_rate=1.0,
        max_cardinality=8,
        initial=init,
        initial_cardinality=[0, 0, 0, 0, 0, 0, 0, 0, 1.0],
    )
    np.testing.assert_array_equal(f.extract(), m[[1, 3, 0, 2, 4]])
    f = rfswarm.GmCphdFilter(
        model, clutter_rate=1.0, max_cardinality=4, initial=init, initial_cardinality=[1.0]
    )
    assert f.extract().shape == (0, 2)


@given(cphd_problems(max_m=0), st.data())
def test_add_births_matches_reference(pb, data):
    assume(float(np.sum(pb["prior"][0])) <= pb["N"])
    births = data.draw(mixtures(pb["dx"], 0, 3), label="births")
    f = rfswarm.GmCphdFilter(
        make_model(pb),
        clutter_rate=pb["clutter_rate"],
        max_cardinality=pb["N"],
        initial=gm(pb["prior"]),
        initial_cardinality=pb["pi"],
    )
    f.add_births(gm(births))
    ref, ref_pi = add_births_ref(*pb["prior"], pb["pi"], *births)
    assert_mixture_equal(f.intensity, ref, "add_births intensity", rtol=0.0)
    assert_card_equal(f.cardinality_distribution, ref_pi, "add_births cardinality")


def test_intensity_is_settable():
    model = _small_model()
    f = rfswarm.GmCphdFilter(model, clutter_rate=1.0, max_cardinality=4)
    mix = gm((np.array([0.3, 0.6]), np.array([[1.0, 2.0], [3.0, 4.0]]), np.stack([np.eye(2)] * 2)))
    f.intensity = mix
    assert_mixture_equal(f.intensity, arrays(mix), "set intensity", rtol=0.0)
    assert f.n_components == 2


def _scan_filter():
    model = update_only_model(np.eye(2)[:1], np.eye(1), 0.9, 0.05)
    init = gm((np.array([1.0, 0.8]), np.array([[0.0, 0.0], [3.0, 1.0]]), np.stack([np.eye(2)] * 2)))
    f = rfswarm.GmCphdFilter(model, clutter_rate=2.0, max_cardinality=5, initial=init)
    f.step(np.array([[0.1], [2.5], [7.0]]))
    return f


def _assert_unchanged(f, before, before_card):
    after = f.intensity
    for name in ("weights", "means", "covs"):
        np.testing.assert_array_equal(getattr(after, name), getattr(before, name), err_msg=name)
    np.testing.assert_array_equal(f.cardinality_distribution, before_card)


@pytest.mark.parametrize(
    "Z",
    [
        np.zeros((2, 2)),
        np.array([[np.nan]]),
        np.array([[np.inf]]),
        np.array([[0.0], [-np.inf]]),
        np.zeros((1, 1, 1)),
    ],
)
def test_failed_step_leaves_the_filter_unchanged(Z):
    f = _scan_filter()
    before, before_card = f.intensity, f.cardinality_distribution
    raises_naming(ValueError, "Z", f.step, Z)
    _assert_unchanged(f, before, before_card)
    raises_naming(ValueError, "Z", f.update, Z)
    _assert_unchanged(f, before, before_card)


def test_failed_step_with_bad_clutter_leaves_the_filter_unchanged():
    f = _scan_filter()
    before, before_card = f.intensity, f.cardinality_distribution
    Z = np.array([[0.1], [0.2]])
    for bad in (np.ones(3), np.array([0.1, 0.0]), np.array([0.1, -1.0]), np.array([1.0, np.nan])):
        raises_naming(ValueError, "clutter", f.step, Z, clutter=bad)
        _assert_unchanged(f, before, before_card)


# ----------------------------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------------------------


def _prior():
    return gm((np.array([1.0, 0.5]), np.array([[0.0, 0.0], [1.0, 1.0]]), np.stack([np.eye(2)] * 2)))


CARD = np.array([0.2, 0.3, 0.5])
Z1 = np.array([[0.1], [0.4]])


@pytest.mark.parametrize("rate", [0.0, -1.0, float("nan"), float("inf"), -float("inf")])
def test_bad_clutter_rate(rate):
    model = _small_model()
    raises_naming(ValueError, "clutter_rate", rfswarm.GmCphdFilter, model, clutter_rate=rate)
    raises_naming(
        ValueError, "clutter_rate", phdf.cphd_update, _prior(), CARD, model, Z1, clutter_rate=rate
    )


@pytest.mark.parametrize("bad", [0, -1])
def test_bad_max_cardinality(bad):
    raises_naming(
        ValueError,
        "max_cardinality",
        rfswarm.GmCphdFilter,
        _small_model(),
        clutter_rate=1.0,
        max_cardinality=bad,
    )


def test_max_cardinality_below_the_initial_weight():
    init = gm((np.array([3.0, 2.5]), np.zeros((2, 2)), np.stack([np.eye(2)] * 2)))
    raises_naming(
        ValueError,
        "max_cardinality",
        rfswarm.GmCphdFilter,
        _small_model(),
        clutter_rate=1.0,
        max_cardinality=5,
        initial=init,
    )
    rfswarm.GmCphdFilter(_small_model(), clutter_rate=1.0, max_cardinality=6, initial=init)


@pytest.mark.parametrize(
    "card",
    [
        np.full(5, 0.2),  # length 5 > max_cardinality + 1 = 4
        np.array([0.5, -0.1, 0.6]),
        np.array([0.5, np.nan, 0.5]),
        np.array([0.5, np.inf]),
        np.array([0.5, 0.4]),  # sums to 0.9
        np.array([0.5, 0.5 + 1e-6]),  # beyond 1e-9 of 1
        np.zeros(0),
    ],
)
def test_bad_initial_cardinality(card):
    raises_naming(
        ValueError,
        "initial_cardinality",
        rfswarm.GmCphdFilter,
        _small_model(),
        clutter_rate=1.0,
        max_cardinality=3,
        initial_cardinality=card,
    )


def test_nonpositive_clutter_intensity_is_refused():
    """The CPHD divides by kappa: kappa = 0 (accepted by the PHD) must be refused, naming it."""
    names = ("clutter_intensity", "clutter")
    model = _small_model(clutter=0.0)
    raises_naming(ValueError, names, phdf.cphd_update, _prior(), CARD, model, Z1, clutter_rate=1.0)
    try:
        f = rfswarm.GmCphdFilter(model, clutter_rate=1.0, initial=_prior())
    except ValueError as e:
        assert str(e).startswith(names), str(e)
    else:
        raises_naming(ValueError, names, f.step, Z1)
    # a callable returning a zero
    model = _small_model(clutter=lambda Z: np.where(Z[:, 0] > 0.2, 0.0, 0.1))
    raises_naming(ValueError, names, phdf.cphd_update, _prior(), CARD, model, Z1, clutter_rate=1.0)
    f = rfswarm.GmCphdFilter(model, clutter_rate=1.0, initial=_prior())
    raises_naming(ValueError, names, f.step, Z1)
    # an override with a zero
    raises_naming(
        ValueError,
        "clutter",
        phdf.cphd_update,
        _prior(),
        CARD,
        _small_model(),
        Z1,
        clutter_rate=1.0,
        clutter=np.array([0.1, 0.0]),
    )


@pytest.mark.parametrize(
    "Z",
    [np.zeros((2, 2)), np.array([[np.nan]]), np.array([[np.inf]]), np.zeros((1, 1, 1))],
)
def test_bad_Z(Z):
    raises_naming(
        ValueError, "Z", phdf.cphd_update, _prior(), CARD, _small_model(), Z, clutter_rate=1.0
    )


def test_empty_scan_and_empty_intensity_work():
    f = rfswarm.GmCphdFilter(
        update_only_model(np.eye(2)[:1], np.eye(1), 0.9, 0.05), clutter_rate=1.0, max_cardinality=3
    )
    f.step(np.zeros((0, 1)))
    assert f.n_components == 0 and f.cardinality == 0.0
    np.testing.assert_array_equal(f.cardinality_distribution, [1.0, 0, 0, 0])
    f.step(np.array([[0.3]]))  # a measurement and no component: clutter
    np.testing.assert_array_equal(f.cardinality_distribution, [1.0, 0, 0, 0])
    assert f.extract().shape == (0, 2)


# ----------------------------------------------------------------------------------------------
# a tracking scenario: the CPHD's count does not flicker with missed detections
# ----------------------------------------------------------------------------------------------


def _cv_scenario(seed, p_s=0.999, p_d=0.9, lam=10.0, n=10, scans=30):
    """10 targets (2-D constant velocity) present on every scan, detected with p_d, Poisson(lam)
    clutter uniform in [-150, 150]^2.  The model is the one the simulation follows: the targets'
    initial states known to N(x0, P0) (the initial intensity, weight 1 each), no births, deaths
    rare (p_s).  Returns (PhdModel, the model as a dict for the reference, initial mixture arrays,
    the scans)."""
    rng = np.random.default_rng(seed)
    dt = 1.0
    F = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1]], dtype=float)
    G = np.array([[dt**2 / 2, 0], [dt, 0], [0, dt**2 / 2], [0, dt]])
    Q = 0.05 * G @ G.T
    H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    R = 1.0 * np.eye(2)
    x = np.column_stack(
        [rng.uniform(-60, 60, n), rng.normal(0, 1, n), rng.uniform(-60, 60, n), rng.normal(0, 1, n)]
    )
    low, high = np.array([-150.0, -150.0]), np.array([150.0, 150.0])
    kappa = rfswarm.uniform_clutter(lam, low, high)
    P0 = np.diag([4.0, 1.0, 4.0, 1.0])
    init = (np.ones(n), x + rng.multivariate_normal(np.zeros(4), P0, n), np.stack([P0] * n))
    model = rfswarm.PhdModel(
        F, Q, H, R, p_survival=p_s, p_detection=p_d, clutter_intensity=kappa, birth=gm(empty(4))
    )
    mdict = dict(
        F=F, Q=Q, H=H, R=R, p_survival=p_s, p_detection=p_d, clutter=kappa, birth=empty(4), spawn=()
    )
    Lq = np.linalg.cholesky(Q + 1e-12 * np.eye(4))
    Zs = []
    for _ in range(scans):
        x = x @ F.T + rng.normal(0, 1, (n, 4)) @ Lq.T
        det = rng.random(n) < p_d
        Zt = x[det] @ H.T + rng.normal(0, 1.0, (int(det.sum()), 2))
        Zc = rng.uniform(low, high, (int(rng.poisson(lam)), 2))
        Zs.append(rng.permutation(np.vstack([Zt, Zc])))
    return model, mdict, init, Zs


def _count_errors(seed, reference=False):
    """|N - N_MAP| of the CPHD and |N - round(sum w)| of the PHD on the scans after scan 5."""
    lam, n = 10.0, 10
    model, mdict, init, scans = _cv_scenario(seed, lam=lam, n=n)
    cphd = rfswarm.GmCphdFilter(model, clutter_rate=lam, max_cardinality=40, initial=gm(init))
    phd = rfswarm.GmPhdFilter(model, initial=gm(init))
    ref = cphd_filter_run_ref(mdict, scans, lam, 40, initial=init) if reference else None
    err_c, err_p = [], []
    for k, Z in enumerate(scans):
        cphd.step(Z)
        phd.step(Z)
        if reference:
            assert_mixture_equal(cphd.intensity, ref[k][0], f"scenario scan {k}")
            assert_card_equal(cphd.cardinality_distribution, ref[k][1], f"scenario scan {k} card")
        if k >= 5:
            err_c.append(abs(n - cphd.cardinality_map))
            err_p.append(abs(n - math.floor(phd.cardinality + 0.5)))
            assert cphd.extract().shape == (min(cphd.cardinality_map, cphd.n_components), 4)
    return err_c, err_p


def test_cphd_follows_the_reference_on_a_cv_scenario():
    """The filter follows the reference loop on every scan of a 30-scan tracking run."""
    err_c, err_p = _count_errors(20261222, reference=True)
    assert np.mean(err_c) < np.mean(err_p), (err_c, err_p)


def test_cphd_map_count_is_the_truth_on_most_scans():
    """Over seeds 0..9 (250 scans after scan 5) the CPHD's MAP count is the truth on >= 90 % of
    the scans.

    A limit of the CPHD itself, not of an implementation: with 10 targets and p_d = 0.9, "one
    target missed" and "one target died, the rest detected" have the same likelihood
    (10 p_d^9 q = p_d^9 when 10 q = 1), so a run of scans with one miss each moves the MAP count to
    9 at a rate set by p_s alone (with p_s = 0.99 instead of 0.999 the MAP is wrong on about a third
    of these scans), and a track missed three times in a row keeps too little weight to be
    confirmed again without births; single seeds range from 48 % (12 of 25) to 100 %."""
    errs = [e for seed in range(10) for e in _count_errors(seed)[0]]
    hits = sum(e == 0 for e in errs)
    assert hits >= 0.9 * len(errs), f"CPHD MAP right on {hits}/{len(errs)} scans"


@pytest.mark.parametrize("seed", range(10))
def test_cphd_count_error_is_below_the_phd_on_every_seed(seed):
    err_c, err_p = _count_errors(seed)
    assert np.mean(err_c) < np.mean(err_p), (err_c, err_p)
