"""Stone Soup (dstl/Stone-Soup, a test dependency) as an independent oracle of the GM-PHD update,
and a record of where its mixture reduction departs from Vo & Ma (see docs/phd.md, section
"Stone Soup as an oracle, and where its reduction differs from Vo & Ma").

Stone Soup's GM-PHD is ``PHDUpdater`` over a ``KalmanUpdater`` with a ``LinearGaussian``
measurement model, fed by a ``GaussianMixtureHypothesiser(DistanceHypothesiser(...),
order_by_detection=True)``.  How its numbers map to ours (verified below):

* ``clutter_spatial_density`` is our kappa: detection weights are normalized by
  ``kappa + sum_i p_d w_i q_i(z)``;
* ``prob_survival`` is applied by the *updater* (its predictor leaves weights alone); to update
  our predicted mixture (p_s already in the weights) use ``prob_survival=1`` and an identity
  predictor;
* the updater emits the missed-detection terms ``(1 - p_d) w_j`` (after the detection terms), except
  for components tagged ``"birth"``; a birth component's detection terms get ``p_s`` too (the
  hypothesiser re-tags birth/detection pairs, so the updater's birth exemption never applies);
* weights that come out exactly 0 are replaced by machine epsilon;
* its component order differs (detections in set-iteration order, missed terms last): outputs
  are compared as multisets.
"""

from __future__ import annotations

import datetime
import math

import numpy as np
import pytest
import stonesoup  # noqa: F401  (a test dependency: an ImportError here is a setup error, not a skip)
from hypothesis import assume, given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.optimize import linear_sum_assignment
from stonesoup.hypothesiser.distance import DistanceHypothesiser
from stonesoup.hypothesiser.gaussianmixture import GaussianMixtureHypothesiser
from stonesoup.measures import Mahalanobis
from stonesoup.mixturereducer.gaussianmixture import GaussianMixtureReducer
from stonesoup.models.measurement.linear import LinearGaussian
from stonesoup.models.transition.linear import LinearGaussianTimeInvariantTransitionModel
from stonesoup.predictor.kalman import KalmanPredictor
from stonesoup.types.array import CovarianceMatrix, StateVector
from stonesoup.types.detection import Detection
from stonesoup.types.state import TaggedWeightedGaussianState, WeightedGaussianState
from stonesoup.updater.kalman import KalmanUpdater
from stonesoup.updater.pointprocess import PHDUpdater

import rfswarm
from reference.phd import (
    gate_threshold,
    mahalanobis2,
    merge_ref,
    predict_ref,
    reduce_ref,
    update_ref,
)
from rfswarm import phd as phdf
from strategies import finite_floats, spd_matrices
from test_phd import PHD_DIMS, assert_mixture_equal, mixtures, psd_matrices, transition_matrices

EPS = float(np.finfo(float).eps)
T0 = datetime.datetime(2024, 1, 1)
T1 = T0 + datetime.timedelta(seconds=1)


# ----------------------------------------------------------------------------------------------
# Stone Soup set-up
# ----------------------------------------------------------------------------------------------


def ss_phd_update(
    prior,
    mapping,
    R,
    p_detection,
    kappa,
    Z,
    *,
    F=None,
    Q=None,
    p_survival=1.0,
    birth=None,
    gate_probability=None,
):
    """Stone Soup's GM-PHD update.  ``prior`` (w, m, P) is predicted with the linear model (F, Q)
    (identity and zero when omitted, so that ``prior`` is the predicted mixture itself); ``birth``
    (w, m, P) components are tagged "birth" and predicted along (the Stone Soup tutorial's way).
    Gating: missed_distance = sqrt(gamma) on the Mahalanobis distance of z to the measurement
    prediction.  Returns (w, m, P) in Stone Soup's order."""
    w, m, P = prior
    dx = m.shape[1]
    F = np.eye(dx) if F is None else F
    Q = np.zeros((dx, dx)) if Q is None else Q
    mm = LinearGaussian(ndim_state=dx, mapping=tuple(mapping), noise_covar=CovarianceMatrix(R))
    tm = LinearGaussianTimeInvariantTransitionModel(transition_matrix=F, covariance_matrix=Q)
    kupd = KalmanUpdater(mm)
    if gate_probability is None:
        base = DistanceHypothesiser(KalmanPredictor(tm), kupd, Mahalanobis(), include_all=True)
    else:
        gamma = gate_threshold(gate_probability, len(mapping))
        base = DistanceHypothesiser(
            KalmanPredictor(tm),
            kupd,
            Mahalanobis(),
            missed_distance=math.sqrt(gamma),
            include_all=False,
        )
    hyp = GaussianMixtureHypothesiser(base, order_by_detection=True)
    upd = PHDUpdater(
        kupd, clutter_spatial_density=kappa, prob_detection=p_detection, prob_survival=p_survival
    )
    comps = [
        TaggedWeightedGaussianState(
            StateVector(m[j]), CovarianceMatrix(P[j]), weight=w[j], timestamp=T0, tag=f"c{j}"
        )
        for j in range(w.shape[0])
    ]
    if birth is not None:
        bw, bm, bP = birth
        comps += [
            TaggedWeightedGaussianState(
                StateVector(bm[i]),
                CovarianceMatrix(bP[i]),
                weight=bw[i],
                timestamp=T0,
                tag=TaggedWeightedGaussianState.BIRTH,
            )
            for i in range(bw.shape[0])
        ]
    dets = {Detection(StateVector(z), timestamp=T1, measurement_model=mm) for z in Z}
    out = upd.update(hyp.hypothesise(comps, dets, T1))
    return _ss_arrays(out, dx)


def _ss_arrays(components, dx):
    comps = list(components)
    if not comps:
        return np.zeros(0), np.zeros((0, dx)), np.zeros((0, dx, dx))
    w = np.array([float(c.weight) for c in comps])
    m = np.array([np.asarray(c.state_vector, dtype=float).ravel() for c in comps])
    P = np.array([np.asarray(c.covar, dtype=float) for c in comps])
    return w, m, P


def selection_matrix(mapping, dx):
    H = np.zeros((len(mapping), dx))
    for r, k in enumerate(mapping):
        H[r, k] = 1.0
    return H


def match_as_multisets(got, ref):
    """Reorder ``got`` (w, m, P) to best match ``ref`` component by component (assignment on a
    scale-free cost); the counts must agree."""
    gw, gm_, gP = got
    rw, rm, rP = ref
    assert gw.shape[0] == rw.shape[0], f"{gw.shape[0]} components, expected {rw.shape[0]}"
    n = rw.shape[0]
    if n == 0:
        return got
    C = np.zeros((n, n))
    for i in range(n):
        for k in range(n):
            C[i, k] = (
                abs(gw[i] - rw[k]) / (abs(rw[k]) + 1e-300)
                + np.linalg.norm(gm_[i] - rm[k]) / (np.linalg.norm(rm[k]) + 1.0)
                + np.linalg.norm(gP[i] - rP[k]) / np.linalg.norm(rP[k])
            )
    r, c = linear_sum_assignment(C.T)  # row k of ref -> column c[k] of got
    order = c[np.argsort(r)]
    return gw[order], gm_[order], gP[order]


def ss_weights(w):
    """What Stone Soup reports for weights w: exact zeros become machine epsilon."""
    w = np.array(w, dtype=float)
    w[w == 0.0] = EPS
    return w


# ----------------------------------------------------------------------------------------------
# strategies
# ----------------------------------------------------------------------------------------------


@st.composite
def ss_problems(draw, min_prior=1, max_prior=6, max_m=6):
    """A predicted mixture, a selection measurement model (Stone Soup's LinearGaussian is
    H = rows of I picked by ``mapping``), p_d in (0, 1), kappa > 0, measurements."""
    dx = draw(st.sampled_from(PHD_DIMS))
    dz = draw(st.integers(1, dx))
    mapping = draw(st.permutations(range(dx)))[:dz]
    H = selection_matrix(mapping, dx)
    R = draw(spd_matrices(dz))
    p_d = draw(finite_floats(0.01, 0.99))
    kappa = draw(finite_floats(1e-3, 1.0))
    pred = draw(mixtures(dx, min_prior, max_prior))
    M = draw(st.integers(0, max_m))
    Z = np.zeros((M, dz))
    for i in range(M):
        u = draw(hnp.arrays(np.float64, (dz,), elements=finite_floats(-1.5, 1.5)))
        j = draw(st.integers(0, pred[0].shape[0] - 1)) if pred[0].shape[0] else None
        Z[i] = (H @ pred[1][j] + u) if (j is not None and draw(st.booleans())) else 2.0 * u
    return dict(
        dx=dx, dz=dz, mapping=mapping, H=H, R=R, p_detection=p_d, kappa=kappa, pred=pred, Z=Z
    )


def ours_model(pb, F=None, Q=None, p_survival=1.0, birth=None):
    dx = pb["dx"]
    F = np.eye(dx) if F is None else F
    Q = np.zeros((dx, dx)) if Q is None else Q
    b = birth if birth is not None else (np.zeros(0), np.zeros((0, dx)), np.zeros((0, dx, dx)))
    return rfswarm.PhdModel(
        F,
        Q,
        pb["H"],
        pb["R"],
        p_survival=p_survival,
        p_detection=pb["p_detection"],
        clutter_intensity=pb["kappa"],
        birth=rfswarm.GaussianMixture(*b),
    )


# ----------------------------------------------------------------------------------------------
# the update: Stone Soup = reference = rfswarm
# ----------------------------------------------------------------------------------------------


@given(ss_problems())
def test_stonesoup_update_equals_reference_and_ours(pb):
    ss = ss_phd_update(pb["pred"], pb["mapping"], pb["R"], pb["p_detection"], pb["kappa"], pb["Z"])
    ref = update_ref(*pb["pred"], pb["H"], pb["R"], pb["p_detection"], pb["kappa"], pb["Z"])
    ref_ss = (ss_weights(ref[0]), ref[1], ref[2])
    assert_mixture_equal(match_as_multisets(ss, ref_ss), ref_ss, "Stone Soup vs reference")
    ours = phdf.update(rfswarm.GaussianMixture(*pb["pred"]), ours_model(pb), pb["Z"])
    ours_ss = (ss_weights(ours.weights), ours.means, ours.covs)
    assert_mixture_equal(match_as_multisets(ss, ours_ss), ours_ss, "Stone Soup vs rfswarm")


@given(ss_problems(), finite_floats(0.5, 0.995))
def test_stonesoup_gated_update_equals_ours(pb, gate):
    H, R, Z, pred = pb["H"], pb["R"], pb["Z"], pb["pred"]
    gamma = gate_threshold(gate, pb["dz"])
    d2 = [
        mahalanobis2(z, H @ pred[1][j], H @ pred[2][j] @ H.T + R)
        for z in Z
        for j in range(pred[0].shape[0])
    ]
    assume(all(abs(v - gamma) > 1e-7 * gamma for v in d2))  # Stone Soup gates with <, we with <=
    ss = ss_phd_update(
        pred, pb["mapping"], R, pb["p_detection"], pb["kappa"], Z, gate_probability=gate
    )
    ours = phdf.update(rfswarm.GaussianMixture(*pred), ours_model(pb), Z, gate_probability=gate)
    ref = update_ref(*pred, H, R, pb["p_detection"], pb["kappa"], Z, gate_probability=gate)
    assert_mixture_equal(ours, ref, "gated: rfswarm vs reference")
    ours_ss = (ss_weights(ours.weights), ours.means, ours.covs)
    assert_mixture_equal(match_as_multisets(ss, ours_ss), ours_ss, "gated: Stone Soup vs rfswarm")


@st.composite
def ss_steps(draw):
    pb = draw(ss_problems(min_prior=0, max_prior=4, max_m=5))
    dx = pb["dx"]
    F = draw(transition_matrices(dx))
    Q = draw(psd_matrices(dx))
    p_s = draw(finite_floats(0.05, 1.0))
    birth = draw(mixtures(dx, 1, 1))  # one birth component, as in the Stone Soup tutorial
    return pb, F, Q, p_s, birth


@given(ss_steps())
def test_stonesoup_predict_update_with_one_birth_component(case):
    """A whole scan: prior + one birth component (tagged "birth", predicted along, as in Stone Soup's
    GM-PHD tutorial).  Stone Soup's birth (w_b, m_b, P_b) is our birth (p_s w_b, F m_b, F P_b F^T + Q),
    and Stone Soup emits no missed-detection term for it: Stone Soup = ours minus our component 0
    (births come first in our predict, missed detections first in our update)."""
    pb, F, Q, p_s, birth = case
    prior = pb["pred"]  # here: the prior of the scan
    bw, bm, bP = birth
    our_birth = (p_s * bw, bm @ F.T, np.stack([F @ bP[0] @ F.T + Q]))
    model = ours_model(pb, F=F, Q=Q, p_survival=p_s, birth=our_birth)
    pred = phdf.predict(rfswarm.GaussianMixture(*prior), model)
    ours = phdf.update(pred, model, pb["Z"])
    ref = update_ref(
        *predict_ref(*prior, F, Q, p_s, our_birth),
        pb["H"],
        pb["R"],
        pb["p_detection"],
        pb["kappa"],
        pb["Z"],
    )
    assert_mixture_equal(ours, ref, "rfswarm step vs reference")
    # our component 0 is the birth's missed detection: (1 - p_d) p_s w_b at F m_b
    assert_mixture_equal(
        (ours.weights[:1], ours.means[:1], ours.covs[:1]),
        ((1 - pb["p_detection"]) * our_birth[0], our_birth[1], our_birth[2]),
        "birth missed term",
    )
    ss = ss_phd_update(
        prior,
        pb["mapping"],
        pb["R"],
        pb["p_detection"],
        pb["kappa"],
        pb["Z"],
        F=F,
        Q=Q,
        p_survival=p_s,
        birth=birth,
    )
    expect = (ss_weights(ours.weights[1:]), ours.means[1:], ours.covs[1:])
    assert_mixture_equal(
        match_as_multisets(ss, expect), expect, "Stone Soup vs rfswarm minus birth-missed"
    )


def test_stonesoup_zero_weights_become_epsilon():
    """p_d = 1: our missed-detection weights are exactly 0; Stone Soup reports machine epsilon."""
    pred = (np.array([0.7, 0.2]), np.array([[0.0, 0.0], [3.0, 1.0]]), np.stack([np.eye(2)] * 2))
    Z = np.array([[0.2], [2.5]])
    pb = dict(dx=2, H=selection_matrix((0,), 2), R=np.eye(1), p_detection=1.0, kappa=0.1)
    ours = phdf.update(rfswarm.GaussianMixture(*pred), ours_model(pb), Z)
    np.testing.assert_array_equal(ours.weights[:2], [0.0, 0.0])
    ss = ss_phd_update(pred, (0,), np.eye(1), 1.0, 0.1, Z)
    np.testing.assert_array_equal(np.sort(ss[0])[:2], [EPS, EPS])
    ours_ss = (ss_weights(ours.weights), ours.means, ours.covs)
    assert_mixture_equal(match_as_multisets(ss, ours_ss), ours_ss, "p_d = 1")


# ----------------------------------------------------------------------------------------------
# reduction: ours follows Vo & Ma; Stone Soup's GaussianMixtureReducer does not
# ----------------------------------------------------------------------------------------------


def ss_reduce(w, m, P, prune_threshold, merge_threshold, max_components):
    comps = [
        WeightedGaussianState(StateVector(m[i]), CovarianceMatrix(P[i]), weight=w[i], timestamp=T0)
        for i in range(w.shape[0])
    ]
    red = GaussianMixtureReducer(
        prune_threshold=prune_threshold,
        merge_threshold=merge_threshold,
        max_number_components=max_components,
    )
    return _ss_arrays(red.reduce(comps), m.shape[1])


def _ours_reduce(w, m, P, T, U, jmax):
    out = phdf.reduce(rfswarm.GaussianMixture(w, m, P), T, U, jmax)
    return out.weights, out.means, out.covs


def _one_d(w, m, P=None):
    w = np.asarray(w, dtype=float)
    m = np.asarray(m, dtype=float).reshape(-1, 1)
    P = np.ones((w.shape[0], 1, 1)) if P is None else np.asarray(P, dtype=float).reshape(-1, 1, 1)
    return w, m, P


def _sorted_1d(mix):
    w, m, P = mix
    o = np.argsort(m[:, 0], kind="stable")
    return w[o], m[o, 0], P[o, 0, 0]


def test_reduction_differs_prune_renormalizes_and_keeps_equality():
    """Prune, T = 1e-5, components far apart (no merging), weights (0.6, 1e-6, 1e-5, 0.3).
    Vo & Ma: keep w > T -> (0.6, 0.3), nothing renormalized (dropped 1.1e-5).
    Stone Soup: drops w < T only (keeps the 1e-5 one) and spreads the dropped 1e-6 evenly
    (additively) over the 3 survivors."""
    case = _one_d([0.6, 1e-6, 1e-5, 0.3], [0.0, 100.0, 200.0, 300.0])
    ref, dropped = reduce_ref(*case, 1e-5, 4.0, 100)
    assert dropped == pytest.approx(1.1e-5, rel=1e-12)
    assert_mixture_equal(_ours_reduce(*case, 1e-5, 4.0, 100), ref, "ours: prune")
    np.testing.assert_array_equal(ref[0], [0.6, 0.3])
    sw, sm, sP = _sorted_1d(ss_reduce(*case, 1e-5, 4.0, 100))
    np.testing.assert_allclose(sw, np.array([0.6, 1e-5, 0.3]) + 1e-6 / 3, rtol=1e-12)
    np.testing.assert_array_equal(sm, [0.0, 200.0, 300.0])


def test_reduction_differs_merge_moves_the_centre_and_caps_the_weight():
    """1-D, P = 1, U = 4: A = 0.9 at 0, B = 0.1 at 1.5, C = 0.5 at 2.1.
    Vo & Ma: the heaviest, A, is the fixed centre: B (d^2 = 2.25) joins, C (d^2 = 4.41) does not:
      (1.0 at 0.15, P = 0.9 (1 + 0.15^2) + 0.1 (1 + 1.35^2) = 1.2025) and (0.5 at 2.1, P = 1).
    Stone Soup merges pairwise into a moving centre, candidates in increasing weight: B joins
    (-> 1.0 at 0.15, P 1.2025), then C is tested against 0.15: (2.1 - 0.15)^2 = 3.8025 < 4 and
    joins too; the merged weight 1.5 is clipped to 1:  one component, w = 1,
      m = (1.0 * 0.15 + 0.5 * 2.1) / 1.5 = 0.8,
      P = (1.2025 + 0.5) / 1.5 + (0.15 - 2.1)^2 (1/1.5)(0.5/1.5) = 1.135 + 0.845 = 1.98."""
    case = _one_d([0.9, 0.1, 0.5], [0.0, 1.5, 2.1])
    ref, _ = reduce_ref(*case, 1e-5, 4.0, 100)
    assert_mixture_equal(_ours_reduce(*case, 1e-5, 4.0, 100), ref, "ours: merge")
    np.testing.assert_allclose(ref[0], [1.0, 0.5], rtol=1e-15)
    np.testing.assert_allclose(ref[1][:, 0], [0.15, 2.1], rtol=1e-14)
    np.testing.assert_allclose(ref[2][:, 0, 0], [1.2025, 1.0], rtol=1e-14)
    sw, sm, sP = ss_reduce(*case, 1e-5, 4.0, 100)
    np.testing.assert_allclose(sw, [1.0], rtol=1e-15)
    np.testing.assert_allclose(sm[:, 0], [0.8], rtol=1e-14)
    np.testing.assert_allclose(sP[:, 0, 0], [1.98], rtol=1e-14)


def test_reduction_differs_merge_weight_is_clipped_at_one():
    """Two co-located components 0.8 + 0.7 (two targets' worth): Vo & Ma sums to 1.5 (extract gives
    2 targets, rounding 1.5 up); Stone Soup clips the merged weight to 1."""
    case = _one_d([0.8, 0.7], [0.0, 0.1])
    ref, _ = reduce_ref(*case, 1e-5, 4.0, 100)
    assert_mixture_equal(_ours_reduce(*case, 1e-5, 4.0, 100), ref, "ours: merge sum")
    np.testing.assert_allclose(ref[0], [1.5], rtol=1e-15)
    assert phdf.extract(rfswarm.GaussianMixture(*ref)).shape == (2, 1)
    sw, sm, _ = ss_reduce(*case, 1e-5, 4.0, 100)
    np.testing.assert_array_equal(sw, [1.0])
    np.testing.assert_allclose(
        sm[:, 0], [0.7 * 0.1 / 1.5], rtol=1e-14
    )  # the mean is moment-matched


def test_reduction_differs_ties_and_threshold_equality():
    """Ties: weights 0.5 at 0, 1.5, 3.2 (P = 1, U = 4).  Vo & Ma (lowest index first): centre 0
    takes 1.5 -> (1.0 at 0.75), (0.5 at 3.2).  Stone Soup (sorted stable, pops the last: highest
    index first): centre 3.2 takes 1.5 -> (1.0 at 2.35), (0.5 at 0).
    Equality: 1.0 at 0 and 0.5 at 2 with U = 4 (d^2 = 4 exactly): Vo & Ma merge (<=), Stone Soup
    does not (<)."""
    case = _one_d([0.5, 0.5, 0.5], [0.0, 1.5, 3.2])
    ref = merge_ref(*case, 4.0)
    assert_mixture_equal(_ours_reduce(*case, 1e-5, 4.0, 100), ref, "ours: ties")
    np.testing.assert_allclose(ref[1][:, 0], [0.75, 3.2], rtol=1e-15)
    sw, sm, _ = ss_reduce(*case, 1e-5, 4.0, 100)
    np.testing.assert_allclose(sw, [1.0, 0.5], rtol=1e-15)
    np.testing.assert_allclose(sm[:, 0], [2.35, 0.0], rtol=1e-15, atol=0)

    case = _one_d([1.0, 0.5], [0.0, 2.0])
    ref = merge_ref(*case, 4.0)
    assert_mixture_equal(_ours_reduce(*case, 1e-5, 4.0, 100), ref, "ours: equality")
    assert ref[0].shape == (1,)
    sw, _, _ = ss_reduce(*case, 1e-5, 4.0, 100)
    np.testing.assert_array_equal(np.sort(sw), [0.5, 1.0])


def test_reduction_differs_cap_renormalizes():
    """Cap at 2 of (0.5, 0.9, 0.2, 0.7), far apart.  Vo & Ma / ours: (0.9, 0.7), the rest dropped.
    Stone Soup: (0.9, 0.7) + 0.7 / 2 each = (1.25, 1.05) (the dropped mass spread evenly)."""
    case = _one_d([0.5, 0.9, 0.2, 0.7], [0.0, 100.0, 200.0, 300.0])
    ref, _ = reduce_ref(*case, 1e-5, 4.0, 2)
    assert_mixture_equal(_ours_reduce(*case, 1e-5, 4.0, 2), ref, "ours: cap")
    np.testing.assert_array_equal(ref[0], [0.9, 0.7])
    np.testing.assert_array_equal(ref[1][:, 0], [100.0, 300.0])
    sw, sm, _ = ss_reduce(*case, 1e-5, 4.0, 2)
    np.testing.assert_allclose(sw, [1.25, 1.05], rtol=1e-15)
    np.testing.assert_array_equal(sm[:, 0], [100.0, 300.0])


def test_stonesoup_merge_uses_the_candidates_covariance_like_vo_ma():
    """Where Stone Soup agrees with Table II: the Mahalanobis test uses the candidate's covariance.
    Centre 1.0 at 0 (P = 100), candidate 0.5 at 3 (P = 1): 9 > 4, not merged by either."""
    case = (np.array([1.0, 0.5]), np.array([[0.0], [3.0]]), np.array([[[100.0]], [[1.0]]]))
    ref = merge_ref(*case, 4.0)
    assert ref[0].shape == (2,)
    assert_mixture_equal(_ours_reduce(*case, 1e-9, 4.0, 100), ref, "ours")
    assert ss_reduce(*case, 1e-9, 4.0, 100)[0].shape == (2,)
    # swap the covariances: 0.09 <= 4, merged by both
    case = (case[0], case[1], case[2][::-1].copy())
    assert merge_ref(*case, 4.0)[0].shape == (1,)
    assert ss_reduce(*case, 1e-9, 4.0, 100)[0].shape == (1,)
