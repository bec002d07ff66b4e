"""The linear example of Vo & Ma (2006) with rfswarm's GM-PHD filter.

    python examples/vo_ma_2d.py [--seed 0] [--out out/vo_ma] [--quiet]

Scenario ``rfswarm.targets.vo_ma_linear_2d`` (2-D constant velocity, σ_v = 5 m/s², R = 10² I m²,
p_s = 0.99, p_d = 0.98, 50 clutter points per scan on [−1000, 1000]² m, 100 scans; two targets from
scan 1 near the birth means (±250, ±250) m, a third spawned from the first at scan 66). The filter
runs with the paper's birth and spawn intensities, T = 10⁻⁵, U = 4, J_max = 100, no gating.

Prints, per scan, the true number of targets, the number of extracted states, the expected number
Σw and the OSPA distance (c = 100 m, p = 1, on positions, as in Vo & Ma's follow-up evaluations),
and saves ``vo_ma_2d.png`` in ``--out`` (cardinality against the truth, OSPA over time, and the x and
y coordinates over time with measurements, truth and estimates, as in the paper's figures).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import rfswarm
from rfswarm.targets import vo_ma_linear_2d, vo_ma_model

OSPA_C = 100.0
OSPA_P = 1.0


def run(seed: int = 0):
    """Run the filter on the scenario of ``seed``; returns the per-scan results (a dict of arrays)."""
    sc = vo_ma_linear_2d(seed)
    f = rfswarm.GmPhdFilter(
        vo_ma_model(), prune_threshold=1e-5, merge_threshold=4.0, max_components=100
    )
    n_true, n_hat, card, ospa, loc, crd, estimates = [], [], [], [], [], [], []
    for k, Z in enumerate(sc.measurements):
        f.step(Z)
        X = f.extract()
        d = rfswarm.ospa(X[:, :2], sc.truth[k][:, :2], c=OSPA_C, p=OSPA_P)
        n_true.append(sc.truth[k].shape[0])
        n_hat.append(X.shape[0])
        card.append(f.cardinality)
        ospa.append(d["ospa"])
        loc.append(d["localization"])
        crd.append(d["cardinality"])
        estimates.append(X)
    return dict(
        scenario=sc,
        n_true=np.array(n_true),
        n_hat=np.array(n_hat),
        cardinality=np.array(card),
        ospa=np.array(ospa),
        ospa_localization=np.array(loc),
        ospa_cardinality=np.array(crd),
        estimates=estimates,
    )


def figure(res, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc = res["scenario"]
    k = np.arange(1, sc.n_steps + 1)
    fig, ax = plt.subplots(2, 2, figsize=(12, 8), sharex=True)
    a = ax[0, 0]
    a.step(k, res["n_true"], where="mid", color="k", lw=1.5, label="truth")
    a.plot(k, res["n_hat"], "r.", ms=5, label="extracted states")
    a.plot(k, res["cardinality"], color="C0", lw=0.8, label="Σw (expected number)")
    a.set_ylabel("number of targets")
    a.set_title("cardinality")
    a.legend(loc="upper left", fontsize=8)
    a = ax[0, 1]
    a.plot(k, res["ospa"], color="k", lw=1.0, label="OSPA")
    a.plot(k, res["ospa_localization"], color="C0", lw=0.8, label="localization")
    a.plot(k, res["ospa_cardinality"], color="C3", lw=0.8, label="cardinality")
    a.set_ylabel(f"OSPA (m), c = {OSPA_C:g}, p = {OSPA_P:g}")
    a.set_title("OSPA")
    a.legend(loc="upper right", fontsize=8)
    for col, name in ((0, "x"), (1, "y")):
        a = ax[1, col]
        for kk, Z in enumerate(sc.measurements):
            a.plot(np.full(Z.shape[0], kk + 1), Z[:, col], ".", color="0.75", ms=2, zorder=1)
        ids = sorted({int(i) for ids in sc.truth_ids for i in ids})
        for tid in ids:
            ks = [kk for kk in range(sc.n_steps) if tid in sc.truth_ids[kk]]
            xs = [sc.truth[kk][list(sc.truth_ids[kk]).index(tid), col] for kk in ks]
            a.plot(np.array(ks) + 1, xs, "k-", lw=1.2, zorder=2)
        for kk, X in enumerate(res["estimates"]):
            a.plot(np.full(X.shape[0], kk + 1), X[:, col], "rx", ms=4, zorder=3)
        a.set_ylim(-1000, 1000)
        a.set_xlabel("time step")
        a.set_ylabel(f"{name} coordinate (m)")
        a.set_title(f"{name}: measurements (grey), truth (black), estimates (red)")
    fig.suptitle(f"GM-PHD filter, Vo & Ma linear example (seed {sc.seed})")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/vo_ma", help="output directory (or a .png path)")
    ap.add_argument("--quiet", action="store_true", help="no per-scan table")
    ap.add_argument("--no-figure", action="store_true")
    args = ap.parse_args(argv)

    res = run(args.seed)
    if not args.quiet:
        print(" scan  true  extracted   Σw      OSPA (m)")
        for k in range(res["n_true"].size):
            print(
                f" {k + 1:4d}  {res['n_true'][k]:4d}  {res['n_hat'][k]:9d}  {res['cardinality'][k]:6.2f}  "
                f"{res['ospa'][k]:8.2f}"
            )
    after = slice(5, None)
    err = np.abs(res["n_hat"] - res["n_true"])
    summary = dict(
        seed=args.seed,
        mean_abs_cardinality_error=float(err[after].mean()),
        mean_ospa=float(res["ospa"][after].mean()),
        mean_expected_number_error=float((res["cardinality"] - res["n_true"])[after].mean()),
    )
    print(
        f"scans 6-100: mean |N̂ − N| = {summary['mean_abs_cardinality_error']:.3f}, mean OSPA = "
        f"{summary['mean_ospa']:.2f} m (c = {OSPA_C:g}, p = {OSPA_P:g}), mean Σw − N = "
        f"{summary['mean_expected_number_error']:+.3f}"
    )
    if not args.no_figure:
        out = Path(args.out)
        png = out if out.suffix == ".png" else out / "vo_ma_2d.png"
        figure(res, png)
        (png.parent / "vo_ma_2d_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        print(f"figure {png}")
        summary["figure"] = str(png)
    res["summary"] = summary
    return res


if __name__ == "__main__":
    main()
