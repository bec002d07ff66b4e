"""The GM-PHD filter on Vo & Ma's linear example, and the vectorized NumPy baseline
(tests/reference/phd_vectorized.py) as an exact twin of rfswarm's filter.

1. The vectorized baseline equals the clear loop-based reference (tests/reference/phd.py) — the
   baseline the benchmark times computes the documented filter.
2. rfswarm.GmPhdFilter equals the vectorized baseline scan by scan (weights, means, covariances,
   component order, cardinality, extracted states, dropped weight) to 1e-9, with and without
   gating, with spawns, capping, per-measurement clutter, and the raw update (reduce=False).
3. examples/vo_ma_2d.py (the tutorial that is also a test): on several seeds the cardinality
   estimate follows the truth, the spawned target is picked up within a few scans, and OSPA stays
   low after the first scans. Thresholds and their justification are with the test.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

import rfswarm
from reference import phd as ref
from reference.phd_vectorized import VectorizedGmPhd, _chol_inv, cap, extract, merge
from rfswarm.targets import constant_velocity_3d, vo_ma_linear_2d, vo_ma_model

ROOT = Path(__file__).resolve().parents[1]
TOL = 1e-9


def _close(actual, expected, what):
    actual, expected = np.asarray(actual, float), np.asarray(expected, float)
    assert actual.shape == expected.shape, f"{what}: shape {actual.shape} != {expected.shape}"
    if expected.size:
        scale = max(float(np.abs(expected).max()), 1.0)
        np.testing.assert_allclose(actual, expected, rtol=TOL, atol=TOL * scale, err_msg=what)


def _close_mix(a, b, what):
    for x, y, name in zip(a, b, ("weights", "means", "covs")):
        _close(x, y, f"{what}: {name}")


def _ref_model(sc):
    b = sc.birth
    return dict(
        F=sc.F,
        Q=sc.Q,
        H=sc.H,
        R=sc.R,
        p_survival=sc.p_survival,
        p_detection=sc.p_detection,
        clutter=sc.clutter_intensity,
        birth=(b.weights, b.means, b.covs),
        spawn=sc.spawn,
    )


def _intensity(f):
    intensity = f.intensity
    return intensity.weights, intensity.means, intensity.covs


# ------------------------------------------------------------------------------------------------
# 1. the vectorized baseline against the clear reference
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("gate, gating", [(None, "kdtree"), (0.999, "kdtree"), (0.999, "dense")])
def test_vectorized_equals_clear_reference_vo_ma(gate, gating):
    sc = vo_ma_linear_2d(seed=1)
    scans = sc.measurements[:70]  # includes the spawn at scan 66
    out = ref.filter_run_ref(_ref_model(sc), scans, gate_probability=gate)
    f = VectorizedGmPhd.from_scenario(sc, gate_probability=gate, gating=gating)
    for k, Z in enumerate(scans):
        f.step(Z)
        _close_mix((f.w, f.m, f.P), out[k][0], f"scan {k}")
        assert f.pruned_weight == pytest.approx(out[k][1], rel=1e-9, abs=1e-15)
        _close(f.extract(), ref.extract_ref(*out[k][0]), f"scan {k}: extract")


def test_vectorized_raw_update_equals_clear_reference():
    sc = vo_ma_linear_2d(seed=2)
    m = _ref_model(sc)
    f = VectorizedGmPhd.from_scenario(sc)
    for Z in sc.measurements[:5]:
        f.step(Z)
    cur = (f.w.copy(), f.m.copy(), f.P.copy())
    f.predict()
    pred = ref.predict_ref(*cur, m["F"], m["Q"], m["p_survival"], m["birth"], m["spawn"])
    _close_mix((f.w, f.m, f.P), pred, "predict")
    Z = sc.measurements[5]
    kappa = lambda Z: sc.clutter_intensity * (1.0 + 0.5 * np.sin(Z[:, 0] / 200.0))  # noqa: E731
    f.update(Z, reduce=False, clutter=kappa)
    upd = ref.update_ref(*pred, m["H"], m["R"], m["p_detection"], kappa, Z)
    _close_mix((f.w, f.m, f.P), upd, "raw update")


def test_vectorized_dense_equals_kdtree_on_many_targets():
    sc = constant_velocity_3d(60, n_steps=12, seed=3)
    a = VectorizedGmPhd.from_scenario(
        sc, gate_probability=0.9999, gating="kdtree", max_components=220
    )
    b = VectorizedGmPhd.from_scenario(
        sc, gate_probability=0.9999, gating="dense", max_components=220
    )
    for k, Z in enumerate(sc.measurements):
        a.step(Z)
        b.step(Z)
        _close_mix((a.w, a.m, a.P), (b.w, b.m, b.P), f"scan {k}")


def test_vectorized_merge_cap_extract_equal_reference():
    rng = np.random.default_rng(7)
    for trial in range(25):
        J, d = int(rng.integers(1, 40)), int(rng.integers(1, 5))
        centers = rng.normal(0, 3, (max(1, J // 4), d))
        m = centers[rng.integers(0, centers.shape[0], J)] + rng.normal(0, 0.7, (J, d))
        A = rng.normal(0, 0.6, (J, d, d))
        P = A @ np.swapaxes(A, 1, 2) + 0.2 * np.eye(d)
        w = rng.choice([0.05, 0.3, 0.5, 1.0, 2.5], J) if trial % 2 else rng.uniform(0, 2, J)  # ties
        got = merge(w, m, P, 4.0)
        _close_mix(got, ref.merge_ref(w, m, P, 4.0), f"merge, trial {trial}")
        for jmax in (1, 3, J, J + 2):
            _close_mix(
                cap(w, m, P, jmax)[0], ref.cap_ref(w, m, P, jmax), f"cap {jmax}, trial {trial}"
            )
        _close(extract(w, m), ref.extract_ref(w, m), f"extract, trial {trial}")
    # rounding half up: 2.5 gives 3 copies, 0.5 none, 1.4999 one
    w = np.array([2.5, 0.5, 1.4999, 0.5000001])
    assert extract(w, np.arange(4.0)[:, None]).ravel().tolist() == [0, 0, 0, 2, 3]


@pytest.mark.parametrize("J, d", [(3, 2), (40, 3), (400, 3), (500, 6)])  # LAPACK and SoA paths
def test_vectorized_inverse_cholesky(J, d):
    rng = np.random.default_rng(J + d)
    A = rng.normal(size=(J, d, d))
    S = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(d)
    Li, logdet = _chol_inv(S)
    np.testing.assert_allclose(
        Li @ S @ np.swapaxes(Li, 1, 2), np.broadcast_to(np.eye(d), S.shape), atol=1e-9
    )
    np.testing.assert_array_equal(np.triu(Li, 1), 0.0)
    np.testing.assert_allclose(logdet, np.linalg.slogdet(S)[1], rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------------------------------
# 2. rfswarm's filter against the vectorized baseline
# ------------------------------------------------------------------------------------------------


def _compare_runs(sc, model, n_scans, **kw):
    f = rfswarm.GmPhdFilter(model, initial=sc.initial, **kw)
    g = VectorizedGmPhd.from_scenario(sc, **kw)
    for k in range(n_scans):
        Z = sc.measurements[k]
        f.step(Z)
        g.step(Z)
        _close_mix(_intensity(f), (g.w, g.m, g.P), f"scan {k}")
        assert f.cardinality == pytest.approx(g.cardinality, rel=TOL)
        _close(f.extract(), g.extract(), f"scan {k}: extract")
        assert f.pruned_weight == pytest.approx(g.dropped_weight, rel=1e-9, abs=1e-15), f"scan {k}"
    return f, g


@pytest.mark.parametrize("gate", [None, 0.99])
def test_rfswarm_equals_vectorized_vo_ma(gate):
    sc = vo_ma_linear_2d(seed=4)
    _compare_runs(sc, vo_ma_model(), 75, gate_probability=gate)  # through the spawn at scan 66


def test_rfswarm_equals_vectorized_with_capping():
    sc = vo_ma_linear_2d(seed=5)
    f, g = _compare_runs(sc, vo_ma_model(), 20, max_components=5)
    assert g.capped_weight >= 0.0


@pytest.mark.parametrize("n, scans", [(40, 15), (400, 6)])
def test_rfswarm_equals_vectorized_many_targets_gated(n, scans):
    sc = constant_velocity_3d(n, n_steps=scans, seed=6)
    _compare_runs(sc, sc.phd_model(), scans, gate_probability=0.9999, max_components=2 * n + 100)


def test_rfswarm_raw_update_and_clutter_array_equal_vectorized():
    sc = vo_ma_linear_2d(seed=8)
    f = rfswarm.GmPhdFilter(vo_ma_model())
    g = VectorizedGmPhd.from_scenario(sc)
    for k in range(6):
        f.step(sc.measurements[k])
        g.step(sc.measurements[k])
    f.predict()
    g.predict()
    _close_mix(_intensity(f), (g.w, g.m, g.P), "predict")
    Z = sc.measurements[6]
    kappa = sc.clutter_intensity * (1.0 + 0.5 * np.cos(Z[:, 1] / 150.0))
    f.update(Z, reduce=False, clutter=kappa)
    g.update(Z, reduce=False, clutter=kappa)
    _close_mix(_intensity(f), (g.w, g.m, g.P), "raw update")
    f.reduce()
    g.reduce()
    _close_mix(_intensity(f), (g.w, g.m, g.P), "reduce")
    # an empty scan
    f.step(np.zeros((0, 2)))
    g.step(np.zeros((0, 2)))
    _close_mix(_intensity(f), (g.w, g.m, g.P), "empty scan")


# ------------------------------------------------------------------------------------------------
# 3. the example: the filter on Vo & Ma's scenario
# ------------------------------------------------------------------------------------------------


def _example():
    spec = importlib.util.spec_from_file_location("vo_ma_2d", ROOT / "examples" / "vo_ma_2d.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _tracked(res, k, gate=30.0):
    """Which true targets of scan k are matched (optimal assignment) to an estimate within gate."""
    T = res["scenario"].truth[k][:, :2]
    X = res["estimates"][k][:, :2]
    out = np.zeros(T.shape[0], dtype=bool)
    if X.shape[0]:
        D = np.linalg.norm(T[:, None, :] - X[None, :, :], axis=2)
        r, c = linear_sum_assignment(np.minimum(D, 1e6))
        out[r[D[r, c] <= gate]] = True
    return out


def test_example_writes_figure(tmp_path):
    res = _example().main(["--seed", "0", "--out", str(tmp_path / "vo_ma"), "--quiet"])
    png = Path(res["summary"]["figure"])
    assert png.exists() and png.stat().st_size > 30_000
    assert (png.parent / "vo_ma_2d_summary.json").exists()


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_vo_ma_filter_follows_the_truth(seed):
    """What the GM-PHD filter should achieve on this scenario, after the first 5 scans.

    Error sources the thresholds allow for:

    * a missed detection (2 % per target and scan) drops that target's weight to ≈ 0.02 and the next
      detection restores only ≈ 0.5–0.6 of it (κ is comparable to p_d·0.02·q), so a miss costs one
      or two scans of N̂ = N − 1;
    * clutter near the birth components (weight 0.1, covariance 100 m² + R) and near the spawn
      components of every target (weight 0.05, velocity variance +400) takes mass up to ≈ 0.8
      against κ = 1.25·10⁻⁵ m⁻²; such a false component, with its broad velocity, captures clutter
      again at the next scan with probability ≈ 0.2, so false mass comes in bursts: ≈ 0.25 false
      estimates per scan, and Σw exceeds N by ≈ 0.15 (2 targets) to ≈ 0.2 (3 targets) on average.

    The ranges over 30 seeds are in brackets — every threshold has a margin over them, and each
    fails for a filter that loses a target (≥ 1 per scan in |N̂ − N|, ≈ −0.8 in the Σw bias, ≥ c/3
    in OSPA):

    * mean |N̂ − N| ≤ 0.6 [0.26, 0.42];
    * mean Σw − N, scans 6–65 (2 targets) in [−0.5, 0.5] [−0.03, +0.25]; scans 70–100 (3 targets)
      in [−0.5, 0.8] [−0.09, +0.56] (std 0.14 over seeds);
    * median N̂ = 2 on scans 6–65 [always]; N̂ ≥ 3 on ≥ 60 % of scans 70–100 [71 %, 100 %];
    * OSPA (c = 100 m, p = 1): with the right number, the localization error of 10 m measurement
      noise after CV smoothing, ≈ 5–13 m; one cardinality error costs ≥ c/3 ≈ 33 m. Median ≤ 20 m
      [10.4, 13.8], mean ≤ 30 m [17.6, 22.9];
    * targets 1 and 2 both matched (optimal assignment) to estimates within 30 m (3σ of the
      measurement noise) on ≥ 75 % of scans [79 %, 99 %]; the spawned target on ≥ 85 % of scans
      70–100 [90 %, 100 %];
    * picked up: the first scan at which targets 1 and 3 are both matched, to separate estimates,
      is at most 3 scans after the spawn at scan 66 [0–1 scans].
    """
    res = _example().run(seed)
    n_true, n_hat, card, ospa = res["n_true"], res["n_hat"], res["cardinality"], res["ospa"]
    after = slice(5, None)
    two, three = slice(5, 65), slice(69, None)  # scans 6-65 and 70-100
    assert np.all(n_true[two] == 2) and np.all(n_true[three] == 3)
    assert np.abs(n_hat - n_true)[after].mean() <= 0.6
    assert -0.5 <= card[two].mean() - 2.0 <= 0.5
    assert -0.5 <= card[three].mean() - 3.0 <= 0.8
    assert np.median(n_hat[two]) == 2
    assert (n_hat[three] >= 3).mean() >= 0.6
    assert np.median(ospa[after]) <= 20.0
    assert ospa[after].mean() <= 30.0
    tracked = [_tracked(res, k) for k in range(n_true.size)]
    assert np.mean([t[:2].all() for t in tracked[5:]]) >= 0.75
    assert np.mean([t[2] for t in tracked[69:]]) >= 0.85
    spawn = 65  # step of scan 66
    first = next((k for k in range(spawn, n_true.size) if tracked[k][[0, 2]].all()), None)
    assert first is not None and first <= spawn + 3, f"spawned target picked up at step {first}"
