"""GM-PHD filter (Vo & Ma 2006): rfswarm's Rust core vs the vectorized NumPy baseline
(tests/reference/phd_vectorized.py) vs Stone Soup's GM-PHD, side by side in one run.

    python benches/bench_phd.py [--sizes 10 100 1000] [--scans 50] [--quick] [--repeat 3]
                                [--stonesoup-scans-large 10] [--skip-stonesoup] [--out PATH]

Scenario: ``rfswarm.targets.constant_velocity_3d(N)`` — N targets under a 3-D constant-velocity
model, position measurements (σ = 2 m), p_d = 0.98, p_s = 0.99, 10 clutter points per scan uniform
in [−2000, 2000]³ m, 50 scans; every filter starts from the same initial intensity (one component
per target at its true initial position, zero velocity) with no birth intensity (nothing is born).

Filters, all with prune threshold T = 1e-5, merge threshold U = 4, at most J_max = 2N + 100
components, and the same ellipsoidal gate: pairs with squared Mahalanobis distance
(z − Hm)ᵀS⁻¹(z − Hm) ≤ γ = χ²₃ quantile of P_G = 0.9999:

* rfswarm: ``GmPhdFilter(model, gate_probability=P_G)`` (its KD-tree gating);
* NumPy: ``VectorizedGmPhd`` (batched linear algebra; cKDTree candidate search then the exact gate);
* Stone Soup 1.9, the tutorial's GM-PHD with KD-tree gating: ``GaussianMixtureKDTreeHypothesiser``
  (a detection KD-tree queried at radius ``max(diag S)·sqrt(γ·3/σ_r²)`` per component, which is
  never smaller than the gate's half-axis, so no pair inside the gate is lost) over a
  ``DistanceHypothesiser`` with ``SquaredMahalanobis`` and ``missed_distance = γ`` (the exact gate),
  ``PHDUpdater`` (κ = clutter rate / volume), ``GaussianMixtureReducer`` with its KD-tree merge
  pre-gate set each scan to ``sqrt(U·max_i tr P_i)`` (never smaller than the merge ellipsoid).
  Stone Soup's own reduction semantics differ from Vo & Ma's (it renormalizes pruned weight, merges
  pairwise against the running merged component, and caps merged weights at 1), so its intensity
  differs slightly; OSPA shows the effect.

Reported per filter: time per scan (the filter step: predict + update + reduce; median over scans
after the first 3, best of ``--repeat`` runs of a fresh filter, the same for every filter), and
mean OSPA (c = 10 m, p = 2, on positions) of the extracted states (``floor(w + 0.5)`` copies of
every mean with w > 0.5, for everyone) against the truth. Stone Soup runs only the first
``--stonesoup-scans-large`` scans at N ≥ 1000 (about 1.5 s per scan there); the table then also
gives rfswarm's OSPA over those same scans. rfswarm and NumPy must agree
(weights, means, covariances to 1e-9 relative) on every scan of a pre-run before anything is timed.

BLAS/OpenMP and rayon are pinned to one thread before NumPy is imported: every filter is
single-threaded. The JSON (``--out``, default /tmp/rfswarm_bench_phd.json) holds the per-scan times.
"""

from __future__ import annotations

from _common import add_rayon_threads, argument_parser, argv_option, pin_threads

# rfswarm's own threads (rayon) may be raised with --rayon-threads N; the Python baselines stay on one
# BLAS thread (parsed here because the variable must be set before rfswarm is imported)
pin_threads(argv_option("--rayon-threads", "1"))

import datetime  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import linear_sum_assignment  # noqa: E402
from scipy.stats import chi2  # noqa: E402

import rfswarm  # noqa: E402
from reference.phd_vectorized import VectorizedGmPhd  # noqa: E402
from rfswarm.targets import constant_velocity_3d  # noqa: E402

# False for a build of rfswarm without the GM-PHD filter: NumPy and Stone Soup then run alone
HAVE_RFSWARM = hasattr(rfswarm, "GmPhdFilter")
GATE_P = 0.9999
PRUNE_T = 1e-5
MERGE_U = 4.0
OSPA_C = 10.0
OSPA_P = 2.0
WARMUP = 3


def j_max(n):
    return 2 * n + 100


def ospa_positions(X, Y, c=OSPA_C, p=OSPA_P):
    """OSPA on the first three coordinates (positions), by scipy's linear_sum_assignment on the
    cut-off costs min(d, c)^p (checked against ``rfswarm.ospa`` in ``check_ospa``)."""
    X = np.asarray(X, float)[:, :3]
    Y = np.asarray(Y, float)[:, :3]
    m, n = X.shape[0], Y.shape[0]
    if m == 0 and n == 0:
        return 0.0
    if m == 0 or n == 0:
        return float(c)
    if m > n:
        X, Y, m, n = Y, X, n, m
    D = np.minimum(np.linalg.norm(X[:, None, :] - Y[None, :, :], axis=2), c) ** p
    r, col = linear_sum_assignment(D)
    return float(((D[r, col].sum() + c**p * (n - m)) / n) ** (1.0 / p))


def check_ospa(rng):
    for m, n in ((3, 5), (6, 4), (0, 3), (5, 5)):
        X, Y = rng.normal(0, 6, (m, 3)), rng.normal(0, 6, (n, 3))
        a = ospa_positions(X, Y)
        b = rfswarm.ospa(X, Y, c=OSPA_C, p=OSPA_P)["ospa"]
        if abs(a - b) > 1e-9 * max(1.0, b):
            raise SystemExit(f"OSPA helper disagrees with rfswarm.ospa: {a} vs {b} (m={m}, n={n})")


# ------------------------------------------------------------------------------------------------
# the three filters, each as (step(k) -> None, extract() -> (n, 6))
# ------------------------------------------------------------------------------------------------


def make_rfswarm(sc):
    f = rfswarm.GmPhdFilter(
        sc.phd_model(),
        prune_threshold=PRUNE_T,
        merge_threshold=MERGE_U,
        max_components=j_max(sc.truth[0].shape[0]),
        initial=sc.initial,
        gate_probability=GATE_P,
    )
    Zs = sc.measurements
    return (lambda k: f.step(Zs[k])), f.extract, f


def make_numpy(sc):
    f = VectorizedGmPhd.from_scenario(
        sc,
        prune_threshold=PRUNE_T,
        merge_threshold=MERGE_U,
        max_components=j_max(sc.truth[0].shape[0]),
        gate_probability=GATE_P,
    )
    Zs = sc.measurements
    return (lambda k: f.step(Zs[k])), f.extract, f


def make_stonesoup(sc, n_scans):
    from stonesoup.hypothesiser.distance import DistanceHypothesiser
    from stonesoup.hypothesiser.gaussianmixture import GaussianMixtureKDTreeHypothesiser
    from stonesoup.measures import SquaredMahalanobis
    from stonesoup.mixturereducer.gaussianmixture import GaussianMixtureReducer
    from stonesoup.models.measurement.linear import LinearGaussian
    from stonesoup.models.transition.linear import LinearGaussianTimeInvariantTransitionModel
    from stonesoup.predictor.kalman import KalmanPredictor
    from stonesoup.types.detection import Detection
    from stonesoup.types.state import TaggedWeightedGaussianState
    from stonesoup.updater.kalman import KalmanUpdater
    from stonesoup.updater.pointprocess import PHDUpdater

    dz = sc.dz
    gamma = float(chi2.ppf(GATE_P, dz))
    transition = LinearGaussianTimeInvariantTransitionModel(
        transition_matrix=sc.F, covariance_matrix=sc.Q
    )
    measurement = LinearGaussian(ndim_state=sc.dx, mapping=tuple(range(dz)), noise_covar=sc.R)
    predictor = KalmanPredictor(transition)
    kalman = KalmanUpdater(measurement)
    base = DistanceHypothesiser(predictor, kalman, SquaredMahalanobis(), missed_distance=gamma)
    # per component, KD-tree radius = max(diag S)·mult >= sqrt(γ·dz·max(diag S)) >= sqrt(γ·λ_max(S))
    # whenever max(diag S) >= min(diag R), which always holds since S = H P Hᵀ + R
    mult = float(np.sqrt(gamma * dz / np.min(np.diag(sc.R))))
    hypothesiser = GaussianMixtureKDTreeHypothesiser(
        base,
        predictor=predictor,
        updater=kalman,
        order_by_detection=True,
        max_distance_covariance_multiplier=mult,
    )
    updater = PHDUpdater(
        kalman,
        clutter_spatial_density=sc.clutter_intensity,
        prob_detection=sc.p_detection,
        prob_survival=sc.p_survival,
    )
    reducer = GaussianMixtureReducer(
        prune_threshold=PRUNE_T,
        merge_threshold=MERGE_U,
        max_number_components=j_max(sc.truth[0].shape[0]),
    )
    t0 = datetime.datetime(2026, 1, 1)
    stamps = [t0 + datetime.timedelta(seconds=sc.dt * (k + 1)) for k in range(n_scans)]
    # input conversion (not timed): Stone Soup detections
    detections = [
        set(
            Detection(z.reshape(-1, 1), timestamp=stamps[k], measurement_model=measurement)
            for z in sc.measurements[k]
        )
        for k in range(n_scans)
    ]
    init = sc.initial
    state = {
        "mix": [
            TaggedWeightedGaussianState(
                m.reshape(-1, 1), P, weight=float(w), tag=f"t{i}", timestamp=t0
            )
            for i, (w, m, P) in enumerate(zip(init.weights, init.means, init.covs))
        ]
    }

    def step(k):
        hyps = hypothesiser.hypothesise(state["mix"], detections[k], stamps[k])
        updated = updater.update(hyps)
        if len(updated) > 0:
            tr = max(float(np.trace(np.asarray(c.covar))) for c in updated)
            reducer.kdtree_max_distance = float(np.sqrt(MERGE_U * tr) * (1.0 + 1e-9))
        state["mix"] = list(reducer.reduce(list(updated)))

    def extract():
        rows = []
        for c in state["mix"]:
            w = float(c.weight)
            if w > 0.5:
                rows.extend([np.asarray(c.state_vector, float).ravel()] * int(np.floor(w + 0.5)))
        return np.array(rows).reshape(-1, sc.dx)

    return step, extract, state


def run(step, extract, sc, n_scans):
    times, ospas, card = [], [], []
    gc.collect()
    for k in range(n_scans):
        t = time.perf_counter()
        step(k)
        times.append(time.perf_counter() - t)
        X = extract()
        ospas.append(ospa_positions(X, sc.truth[k]))
        card.append(int(X.shape[0]))
    return times, ospas, card


def agreement(sc, n_scans):
    """rfswarm vs NumPy on every scan: max relative deviation of weights, means, covariances."""
    sr, _, fr = make_rfswarm(sc)
    sn, _, fn = make_numpy(sc)
    worst = 0.0
    for k in range(n_scans):
        sr(k)
        sn(k)
        intensity = fr.intensity
        a = (np.asarray(intensity.weights), np.asarray(intensity.means), np.asarray(intensity.covs))
        b = (fn.w, fn.m, fn.P)
        if a[0].shape != b[0].shape:
            raise SystemExit(
                f"N={sc.truth[0].shape[0]} scan {k}: rfswarm has {a[0].shape[0]} components, NumPy {b[0].shape[0]}"
            )
        for x, y in zip(a, b):
            if y.size:
                worst = max(
                    worst, float(np.max(np.abs(x - y)) / max(float(np.max(np.abs(y))), 1e-300))
                )
        if worst > 1e-9:
            raise SystemExit(
                f"N={sc.truth[0].shape[0]} scan {k}: rfswarm and NumPy disagree "
                f"(max deviation relative to the largest entry: {worst:.3g})"
            )
    return worst


def med(times):
    t = times[WARMUP:] if len(times) > WARMUP + 1 else times[1:] if len(times) > 1 else times
    return statistics.median(t)


def best_run(make, sc, n_scans, repeat):
    """Run a fresh filter ``repeat`` times; the run with the lowest median time per scan (every run
    computes the same estimates: the filters are deterministic)."""
    best = None
    for _ in range(repeat):
        step, extract, _ = make(sc)
        t, o, c = run(step, extract, sc, n_scans)
        if best is None or med(t) < med(best[0]):
            best = (t, o, c)
    return best


def main(argv=None):
    ap = argument_parser(__doc__)
    ap.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=None,
        help="numbers of targets (default 10 100 1000)",
    )
    ap.add_argument("--scans", type=int, default=None, help="scans per run (default 50)")
    ap.add_argument(
        "--stonesoup-scans-large",
        type=int,
        default=10,
        help="Stone Soup's number of scans at N >= 1000 (default 10)",
    )
    ap.add_argument("--quick", action="store_true", help="sizes 10 100, 20 scans")
    ap.add_argument("--skip-stonesoup", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--repeat",
        type=int,
        default=3,
        help="runs per filter, the best (lowest median ms/scan) reported (default 3, for every filter)",
    )
    add_rayon_threads(
        ap, "rfswarm's worker threads (default 1; the baselines always use one BLAS thread)"
    )
    ap.add_argument("--out", type=Path, default=Path("/tmp/rfswarm_bench_phd.json"))
    args = ap.parse_args(argv)
    sizes = args.sizes or ([10, 100] if args.quick else [10, 100, 1000])
    n_scans = args.scans or (20 if args.quick else 50)

    check_ospa(np.random.default_rng(1))
    try:
        import stonesoup

        ss_version = stonesoup.__version__
    except ImportError:
        ss_version = None
    rows = []
    for n in sizes:
        sc = constant_velocity_3d(n, n_steps=n_scans, seed=args.seed)
        worst = agreement(sc, n_scans) if HAVE_RFSWARM else float("nan")
        row = dict(
            N=n,
            scans=n_scans,
            agreement_max_rel=worst,
            true_cardinality_mean=float(sc.cardinality.mean()),
        )
        for name, make in ((("rfswarm", make_rfswarm),) if HAVE_RFSWARM else ()) + (
            ("numpy", make_numpy),
        ):
            t, o, c = best_run(make, sc, n_scans, args.repeat)
            row[name] = dict(
                ms_per_scan=med(t) * 1e3,
                mean_ospa=float(np.mean(o)),
                times_s=t,
                ospa=o,
                n_extracted=c,
                mean_abs_card_err=float(np.mean(np.abs(np.array(c) - sc.cardinality))),
            )
            print(
                f"  N={n:5d} {name:9s}: {row[name]['ms_per_scan']:9.3f} ms/scan, mean OSPA "
                f"{row[name]['mean_ospa']:.3f}",
                file=sys.stderr,
                flush=True,
            )
        if not args.skip_stonesoup and ss_version is not None:
            k_ss = n_scans if n < 1000 else min(n_scans, args.stonesoup_scans_large)
            t, o, c = best_run(lambda sc_, k=k_ss: make_stonesoup(sc_, k), sc, k_ss, args.repeat)
            row["stonesoup"] = dict(
                ms_per_scan=med(t) * 1e3,
                mean_ospa=float(np.mean(o)),
                scans=k_ss,
                times_s=t,
                ospa=o,
                n_extracted=c,
                mean_abs_card_err=float(np.mean(np.abs(np.array(c) - sc.cardinality[:k_ss]))),
            )
            if "rfswarm" in row:
                row["rfswarm"]["mean_ospa_first_stonesoup_scans"] = float(
                    np.mean(row["rfswarm"]["ospa"][:k_ss])
                )
                row["stonesoup_over_rfswarm"] = (
                    row["stonesoup"]["ms_per_scan"] / row["rfswarm"]["ms_per_scan"]
                )
            print(
                f"  N={n:5d} stonesoup: {row['stonesoup']['ms_per_scan']:9.3f} ms/scan, mean OSPA "
                f"{row['stonesoup']['mean_ospa']:.3f} ({k_ss} scans)",
                file=sys.stderr,
                flush=True,
            )
        if "rfswarm" in row:
            row["numpy_over_rfswarm"] = row["numpy"]["ms_per_scan"] / row["rfswarm"]["ms_per_scan"]
        rows.append(row)

    def cell(r, name, key, fmt):
        return format(r[name][key], fmt) if name in r else "—"

    print(
        "| N | rfswarm ms/scan | NumPy ms/scan | Stone Soup ms/scan (scans) | NumPy/rfswarm | "
        "StoneSoup/rfswarm | OSPA rfswarm | OSPA NumPy | OSPA Stone Soup (rfswarm, same scans) |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        ss = r.get("stonesoup")
        ss_t = f"{ss['ms_per_scan']:.4g} ({ss['scans']})" if ss else "—"
        ss_ratio = f"{r['stonesoup_over_rfswarm']:.0f}×" if "stonesoup_over_rfswarm" in r else "—"
        np_ratio = f"{r['numpy_over_rfswarm']:.1f}×" if "numpy_over_rfswarm" in r else "—"
        ss_o = "—"
        if ss:
            ss_o = f"{ss['mean_ospa']:.3f}"
            if ss["scans"] < r["scans"] and "rfswarm" in r:
                ss_o += f" ({r['rfswarm']['mean_ospa_first_stonesoup_scans']:.3f})"
        print(
            f"| {r['N']} | {cell(r, 'rfswarm', 'ms_per_scan', '.4g')} | {cell(r, 'numpy', 'ms_per_scan', '.4g')} | "
            f"{ss_t} | {np_ratio} | {ss_ratio} | {cell(r, 'rfswarm', 'mean_ospa', '.3f')} | "
            f"{cell(r, 'numpy', 'mean_ospa', '.3f')} | {ss_o} |"
        )
    agree = max((r["agreement_max_rel"] for r in rows), default=float("nan"))
    print(
        f"\n{n_scans} scans per run (Stone Soup: the first {args.stonesoup_scans_large} at N >= 1000); "
        f"time = median over scans after the first {WARMUP}, best of {args.repeat} runs; "
        f"OSPA c = {OSPA_C:g} m, p = {OSPA_P:g}, positions; "
        f"gate P_G = {GATE_P} (γ = {chi2.ppf(GATE_P, 3):.3f}) for all three; T = {PRUNE_T:g}, U = {MERGE_U:g}, "
        f"J_max = 2N + 100; rfswarm = NumPy to within {agree:.1e} relative on every scan; "
        f"BLAS threads = 1, rayon threads = {os.environ['RAYON_NUM_THREADS']}; "
        f"numpy {np.__version__}, Stone Soup {ss_version}, "
        f"{platform.processor() or platform.machine()}"
        + (
            ""
            if HAVE_RFSWARM
            else "\nrfswarm.GmPhdFilter is not available in this build: rfswarm not run"
        )
    )

    meta = dict(
        numpy=np.__version__,
        python=platform.python_version(),
        machine=platform.machine(),
        stonesoup=ss_version,
        rfswarm=getattr(rfswarm, "__version__", None),
        gate_probability=GATE_P,
        prune_threshold=PRUNE_T,
        merge_threshold=MERGE_U,
        max_components="2N+100",
        ospa=dict(c=OSPA_C, p=OSPA_P, on="positions"),
        warmup_scans=WARMUP,
        repeat=args.repeat,
        blas_threads=1,
        rayon_threads=1,
        seed=args.seed,
        scenario="rfswarm.targets.constant_velocity_3d",
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(dict(meta=meta, results=rows), indent=1) + "\n")
    print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
