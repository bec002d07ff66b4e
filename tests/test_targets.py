"""The multi-target simulator (rfswarm.targets): determinism, shapes, and the statistics of what it
draws (Poisson clutter, detection rate, noise, deaths, births, spawns).

Statistical checks use many draws and a tolerance of 5 standard errors of the estimator, so they
are sound for any seed (a false alarm has probability < 1e-6 per check), not tuned to one.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

import rfswarm
from rfswarm.mixture import GaussianMixture
from rfswarm.targets import (
    TargetBirth,
    TargetScenario,
    TargetSpawn,
    constant_velocity_3d,
    cv_model,
    simulate_targets,
    vo_ma_linear_2d,
)

Z5 = 5.0  # standard errors


def _cv2(sigma_a=1.0):
    F, Q, H = cv_model(2, 1.0, sigma_a)
    return F, Q, H, 4.0 * np.eye(2)


def _static_births(n, rng, step=0, death=None):
    return [
        TargetBirth(step, np.r_[rng.uniform(-500, 500, 2), rng.normal(0, 3, 2)], death)
        for _ in range(n)
    ]


def _same(a: TargetScenario, b: TargetScenario):
    assert a.n_steps == b.n_steps
    for k in range(a.n_steps):
        np.testing.assert_array_equal(a.truth[k], b.truth[k])
        np.testing.assert_array_equal(a.truth_ids[k], b.truth_ids[k])
        np.testing.assert_array_equal(a.measurements[k], b.measurements[k])
        np.testing.assert_array_equal(a.origins[k], b.origins[k])
    np.testing.assert_array_equal(a.n_clutter, b.n_clutter)


# ------------------------------------------------------------------------------------------------
# determinism and shapes
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make",
    [
        lambda s: vo_ma_linear_2d(seed=s),
        lambda s: constant_velocity_3d(20, n_steps=15, seed=s),
    ],
)
def test_seeded_and_deterministic(make):
    a, b, c = make(3), make(3), make(4)
    _same(a, b)
    assert any(
        x.shape != y.shape or not np.array_equal(x, y)
        for x, y in zip(a.measurements, c.measurements)
    )


def test_shapes_and_bookkeeping():
    sc = constant_velocity_3d(25, n_steps=12, seed=1)
    assert sc.dx == 6 and sc.dz == 3 and sc.n_steps == 12
    assert len(sc.truth) == len(sc.truth_ids) == len(sc.measurements) == len(sc.origins) == 12
    assert sc.n_clutter.shape == (12,)
    for k in range(12):
        n = sc.truth[k].shape[0]
        assert sc.truth[k].shape == (n, 6) and sc.truth_ids[k].shape == (n,)
        assert sc.truth_ids[k].dtype.kind == "i"
        assert np.all(np.diff(sc.truth_ids[k]) > 0)  # sorted by id, unique
        M = sc.measurements[k].shape[0]
        assert sc.measurements[k].shape == (M, 3) and sc.origins[k].shape == (M,)
        assert int((sc.origins[k] == -1).sum()) == sc.n_clutter[k]
        det = sc.origins[k][sc.origins[k] >= 0]
        assert len(set(det.tolist())) == det.size  # at most one detection per target
        assert set(det.tolist()) <= set(sc.truth_ids[k].tolist())
    assert sc.cardinality.tolist() == [x.shape[0] for x in sc.truth]
    assert np.all(np.diff(sc.cardinality) <= 0)  # nothing is born, targets only die
    assert sc.clutter_intensity == pytest.approx(10.0 / 4000.0**3)
    # the filter's initial intensity: one weight-1 component per target at its true position
    assert isinstance(sc.initial, GaussianMixture) and sc.initial.n_components == 25
    np.testing.assert_array_equal(sc.initial.weights, np.ones(25))
    np.testing.assert_array_equal(sc.initial.means[:, :3], sc.truth[0][:, :3])
    np.testing.assert_array_equal(sc.initial.means[:, 3:], 0.0)
    assert sc.birth.n_components == 0


def test_measurements_are_shuffled():
    """Detections and clutter are interleaved (not detections first)."""
    sc = constant_velocity_3d(50, n_steps=10, clutter_rate=50, seed=2)
    first_is_clutter = [o[0] == -1 for o in sc.origins if o.size]
    assert 0 < sum(first_is_clutter) < len(first_is_clutter)


# ------------------------------------------------------------------------------------------------
# clutter, detection, noise
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("rate", [3.0, 50.0])
def test_clutter_is_poisson_uniform_in_the_box(rate):
    F, Q, H, R = _cv2()
    n = 4000
    low, high = np.array([-100.0, 20.0]), np.array([300.0, 60.0])
    sc = simulate_targets(
        F, Q, H, R, n_steps=n, clutter_rate=rate, clutter_low=low, clutter_high=high, seed=11
    )
    c = sc.n_clutter.astype(float)
    # mean: standard error sqrt(λ/n); variance: Var(s²) ≈ (λ + 2λ²)/n for a Poisson sample
    assert abs(c.mean() - rate) < Z5 * np.sqrt(rate / n)
    assert abs(c.var(ddof=1) - rate) < Z5 * np.sqrt((rate + 2 * rate**2) / n)
    # counts: chi-square goodness of fit of the Poisson pmf (bins with expected count >= 20)
    ks = np.arange(int(rate + 10 * np.sqrt(rate)) + 2)
    expected = n * stats.poisson.pmf(ks, rate)
    keep = expected >= 20
    obs = np.array([(c == k).sum() for k in ks[keep]], dtype=float)
    exp = expected[keep]
    rest_obs, rest_exp = n - obs.sum(), n - exp.sum()
    chi2 = ((obs - exp) ** 2 / exp).sum() + (
        (rest_obs - rest_exp) ** 2 / rest_exp if rest_exp > 20 else 0.0
    )
    assert stats.chi2.sf(chi2, keep.sum()) > 1e-6
    # positions: inside the box, uniform per coordinate (Kolmogorov–Smirnov)
    Z = np.vstack(sc.measurements)
    assert Z.shape[0] == int(c.sum())
    assert np.all(Z >= low) and np.all(Z <= high)
    for d in range(2):
        u = (Z[:, d] - low[d]) / (high[d] - low[d])
        assert stats.kstest(u, "uniform").pvalue > 1e-6


def test_no_clutter_means_no_clutter():
    F, Q, H, R = _cv2()
    sc = simulate_targets(F, Q, H, R, n_steps=5, births=[TargetBirth(0, [0, 0, 1, 1])], seed=0)
    assert sc.n_clutter.sum() == 0
    assert all(m.shape == (1, 2) for m in sc.measurements)  # p_d = 1 by default


@pytest.mark.parametrize("p_d", [0.5, 0.98])
def test_detection_rate_and_measurement_noise(p_d):
    rng = np.random.default_rng(5)
    F, Q, H, R = _cv2()
    R = np.array([[9.0, 2.0], [2.0, 4.0]])
    sc = simulate_targets(
        F, Q, H, R, n_steps=40, p_detection=p_d, births=_static_births(200, rng), seed=6
    )
    n_targets = sc.cardinality.sum()
    n_det = sc.n_detections().sum()
    assert abs(n_det / n_targets - p_d) < Z5 * np.sqrt(p_d * (1 - p_d) / n_targets)
    # residuals z − H x of the detections ~ N(0, R)
    res = []
    for k in range(sc.n_steps):
        pos = {int(t): x for t, x in zip(sc.truth_ids[k], sc.truth[k])}
        for z, o in zip(sc.measurements[k], sc.origins[k]):
            res.append(z - H @ pos[int(o)])
    res = np.array(res)
    n = res.shape[0]
    assert np.all(np.abs(res.mean(0)) < Z5 * np.sqrt(np.diag(R) / n))
    C = np.cov(res.T)
    # Var of a sample covariance entry: (R_ij² + R_ii R_jj) / n
    se = np.sqrt((R**2 + np.outer(np.diag(R), np.diag(R))) / n)
    assert np.all(np.abs(C - R) < Z5 * se)


def test_process_noise_singular_q():
    """x' = F x + w with the rank-2 CV noise: the increments have covariance Q and lie in its range
    (for the piecewise-constant-acceleration model, Δ position = Δ/2 · Δ velocity exactly)."""
    rng = np.random.default_rng(8)
    sigma_a = 2.0
    F, Q, H, R = _cv2(sigma_a)
    assert np.linalg.matrix_rank(Q) == 2
    sc = simulate_targets(F, Q, H, R, n_steps=30, births=_static_births(300, rng), seed=9)
    w = np.vstack([sc.truth[k + 1] - sc.truth[k] @ F.T for k in range(sc.n_steps - 1)])
    np.testing.assert_allclose(w[:, :2], 0.5 * w[:, 2:], atol=1e-9)
    n = w.shape[0]
    C = np.cov(w.T)
    se = np.sqrt((Q**2 + np.outer(np.diag(Q), np.diag(Q))) / n)
    assert np.all(np.abs(C - Q) < Z5 * se + 1e-12)


def test_q_truth_zero_is_noiseless():
    F, Q, H, R = _cv2()
    x0 = np.array([1.0, 2.0, 3.0, -4.0])
    sc = simulate_targets(
        F, Q, H, R, n_steps=10, births=[TargetBirth(0, x0)], Q_truth=np.zeros((4, 4)), seed=0
    )
    for k in range(10):
        np.testing.assert_allclose(
            sc.truth[k][0], np.linalg.matrix_power(F, k) @ x0, rtol=1e-14, atol=1e-12
        )


# ------------------------------------------------------------------------------------------------
# births, deaths, spawns
# ------------------------------------------------------------------------------------------------


def test_configured_births_deaths_spawns():
    F, Q, H, R = _cv2()
    births = [
        TargetBirth(0, [0, 0, 1, 0], death=7),  # id 0: steps 0..6
        TargetBirth(3, [50, 0, 0, 1], death=12),  # id 1: steps 3..11
        TargetBirth(5, [0, 80, 0, 0]),  # id 2: random death, p_s = 1: to the end
    ]
    spawns = [
        TargetSpawn(4, parent=0, offset=[0, 0, 0, 5], death=9),  # id 3: steps 4..8, from 0
        TargetSpawn(10, parent=3, offset=[1, 1, 0, 0]),  # id 4: parent 3 is dead at 10: skipped
        TargetSpawn(6, parent=2, offset=[0, 0, -3, 0]),  # id 5: from 2, to the end
    ]
    sc = simulate_targets(
        F, Q, H, R, n_steps=15, p_survival=1.0, births=births, spawns=spawns, seed=3
    )
    alive = {t: [k for k in range(15) if t in sc.truth_ids[k]] for t in range(6)}
    assert alive[0] == list(range(0, 7))
    assert alive[1] == list(range(3, 12))
    assert alive[2] == list(range(5, 15))
    assert alive[3] == list(range(4, 9))
    assert alive[4] == []
    assert alive[5] == list(range(6, 15))
    assert sc.meta["skipped_spawns"] == [1]

    def state(t, k):
        return sc.truth[k][list(sc.truth_ids[k]).index(t)]

    np.testing.assert_array_equal(state(0, 0), [0, 0, 1, 0])
    np.testing.assert_array_equal(state(1, 3), [50, 0, 0, 1])
    np.testing.assert_allclose(state(3, 4), state(0, 4) + [0, 0, 0, 5])
    np.testing.assert_allclose(state(5, 6), state(2, 6) + [0, 0, -3, 0])


def test_random_deaths_follow_p_survival():
    F, Q, H, R = _cv2()
    rng = np.random.default_rng(0)
    n0, p_s = 3000, 0.9
    sc = simulate_targets(
        F, Q, H, R, n_steps=6, p_survival=p_s, births=_static_births(n0, rng), seed=1
    )
    card = sc.cardinality
    assert card[0] == n0
    for k in (1, 5):
        p = p_s**k
        assert abs(card[k] / n0 - p) < Z5 * np.sqrt(p * (1 - p) / n0)
    # each step removes a Binomial(n_{k-1}, 1 - p_s) of the survivors, and ids never come back
    for k in range(1, 6):
        assert set(sc.truth_ids[k].tolist()) <= set(sc.truth_ids[k - 1].tolist())
    assert sc.n_steps == 6


def test_random_births_are_poisson_from_the_intensity():
    F, Q, H, R = _cv2()
    P = np.diag([4.0, 4.0, 1.0, 1.0])
    rb = GaussianMixture([0.3, 0.9], [[100, 0, 0, 0], [-100, 0, 0, 0]], np.stack([P, P]))
    n = 3000
    sc = simulate_targets(F, Q, H, R, n_steps=n, p_survival=0.0, random_births=rb, seed=4)
    # p_s = 0: every target lives one step, so the cardinality of each step is its birth count
    c = sc.cardinality.astype(float)
    assert abs(c.mean() - 1.2) < Z5 * np.sqrt(1.2 / n)
    assert abs(c.var(ddof=1) - 1.2) < Z5 * np.sqrt((1.2 + 2 * 1.2**2) / n)
    X = np.vstack(sc.truth)
    near = X[:, 0] > 0
    frac = near.mean()
    assert abs(frac - 0.25) < Z5 * np.sqrt(0.25 * 0.75 / X.shape[0])
    assert abs(X[near, 0].mean() - 100) < Z5 * 2 / np.sqrt(near.sum())
    assert sc.birth is rb  # the matching filter birth model by default
    ids = np.concatenate(sc.truth_ids)
    assert len(set(ids.tolist())) == ids.size  # fresh ids


# ------------------------------------------------------------------------------------------------
# the ready-made scenarios
# ------------------------------------------------------------------------------------------------


def test_vo_ma_scenario():
    sc = vo_ma_linear_2d(seed=0)
    assert sc.n_steps == 100 and sc.dx == 4 and sc.dz == 2
    assert sc.cardinality[:65].tolist() == [2] * 65 and sc.cardinality[65:].tolist() == [3] * 35
    # target 3 is spawned from target 1 at scan 66 (step 65) at its position
    t1 = sc.truth[65][list(sc.truth_ids[65]).index(0)]
    t3 = sc.truth[65][list(sc.truth_ids[65]).index(2)]
    np.testing.assert_allclose(t3[:2], t1[:2])
    np.testing.assert_allclose(t3[2:], t1[2:] + [-12.0, 8.0])
    # born near the birth means, inside the surveillance region throughout
    np.testing.assert_allclose(sc.truth[0][:, :2], [[260, 240], [-240, -255]])
    assert np.abs(np.vstack(sc.truth)[:, :2]).max() < 950
    assert sc.clutter_intensity == pytest.approx(50 / 4e6)
    assert (sc.p_survival, sc.p_detection) == (0.99, 0.98)
    np.testing.assert_allclose(sc.R, 100 * np.eye(2))
    np.testing.assert_allclose(sc.Q[:2, :2], 25 * 0.25 * np.eye(2))
    np.testing.assert_allclose(sc.Q[:2, 2:], 25 * 0.5 * np.eye(2))
    np.testing.assert_allclose(sc.Q[2:, 2:], 25 * np.eye(2))
    np.testing.assert_allclose(sc.birth.weights, [0.1, 0.1])
    assert len(sc.spawn) == 1 and sc.spawn[0][0] == 0.05
    # the mean clutter count over the 100 scans is 50 (5 standard errors)
    assert abs(sc.n_clutter.mean() - 50) < Z5 * np.sqrt(50 / 100)


def test_constant_velocity_3d_scale():
    sc = constant_velocity_3d(1000, n_steps=3, seed=0)
    X0 = sc.truth[0][:, :3]
    assert np.abs(X0).max() <= 1000
    # mostly separable: the median nearest-neighbour distance is far beyond a gate (~25 m)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(X0).query(X0, k=2)
    assert np.median(d[:, 1]) > 80


def test_bad_input():
    F, Q, H, R = _cv2()
    with pytest.raises(ValueError, match="R"):
        simulate_targets(F, Q, H, np.diag([1.0, -1.0]), n_steps=2)
    with pytest.raises(ValueError, match="Q"):
        simulate_targets(F, -Q, H, R, n_steps=2)
    with pytest.raises(ValueError, match="H"):
        simulate_targets(F, Q, np.eye(3), R, n_steps=2)
    with pytest.raises(ValueError, match="p_detection"):
        simulate_targets(F, Q, H, R, n_steps=2, p_detection=1.5)
    with pytest.raises(ValueError, match="clutter"):
        simulate_targets(F, Q, H, R, n_steps=2, clutter_rate=5.0)
    with pytest.raises(ValueError, match="clutter_high"):
        simulate_targets(
            F, Q, H, R, n_steps=2, clutter_rate=5.0, clutter_low=[0, 0], clutter_high=[1, 0]
        )
    with pytest.raises(ValueError, match="parent"):
        simulate_targets(F, Q, H, R, n_steps=2, spawns=[TargetSpawn(1, 3, np.zeros(4))])
    with pytest.raises(ValueError, match="state"):
        simulate_targets(F, Q, H, R, n_steps=2, births=[TargetBirth(0, [1.0, 2.0])])


def test_phd_model_of_a_scenario():
    sc = vo_ma_linear_2d(seed=0)
    model = sc.phd_model()
    assert isinstance(model, rfswarm.PhdModel)
    np.testing.assert_array_equal(model.F, sc.F)
    assert model.p_detection == 0.98 and model.p_survival == 0.99
    assert model.clutter_intensity == pytest.approx(sc.clutter_intensity)
