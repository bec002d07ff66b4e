"""RFS cost (value; value + gradient + Hessian w.r.t. the means of f): rfswarm's Rust core vs the
vectorized NumPy baseline (tests/reference/rfs_cost_vectorized.py), side by side in one run.

    python benches/bench_rfs_cost.py [--json PATH] [--sizes 12 100 300] [--repeat 7] [--rayon-threads N]

BLAS and rayon are pinned to one thread before NumPy and rfswarm are imported, so both sides are
single-threaded; ``--rayon-threads N`` lets the core's row-parallel kernel use N threads (the
baseline stays on one BLAS thread). Results are checked to agree (value, gradient, Hessian, 1e-8 norm-relative) before
anything is timed. Each timing is the best of ``--repeat`` runs of an auto-ranged loop (at least
0.2 s per run); the median over the runs is reported in the JSON as well.
"""

from __future__ import annotations

from _common import add_rayon_threads, argument_parser, argv_option, pin_threads, run_meta

# parsed here: the variable must be set before rfswarm is imported
pin_threads(argv_option("--rayon-threads", "1"))

import json  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import timeit  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import rfswarm  # noqa: E402
from reference.rfs_cost_vectorized import rfs_cost_vectorized  # noqa: E402

D = 6
ALPHA = 0.5


def make_mixtures(n, general, seed):
    """f (the swarm) and g (the desired formation), both n components in 6-D."""
    rng = np.random.default_rng(seed)

    def covs():
        if not general:
            return np.broadcast_to(0.5 * np.eye(D), (n, D, D)).copy()
        A = rng.uniform(-0.5, 0.5, (n, D, D))
        P = A @ A.transpose(0, 2, 1) + 0.3 * np.eye(D)
        return 0.5 * (P + P.transpose(0, 2, 1))

    f = (rng.uniform(0.5, 1.5, n), rng.uniform(-3, 3, (n, D)), covs())
    g = (np.ones(n), rng.uniform(-3, 3, (n, D)), covs())
    return f, g


def rel(a, b):
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), np.finfo(float).tiny))


def best_and_median(fun, repeat):
    t = timeit.Timer(fun)
    number, _ = t.autorange()
    number = max(1, int(number * 1.0))
    while True:  # at least 0.2 s per run
        elapsed = t.timeit(number)
        if elapsed >= 0.2:
            break
        number *= 2
    runs = [elapsed / number] + [t.timeit(number) / number for _ in range(repeat - 1)]
    return min(runs), statistics.median(runs), number


def main(argv=None):
    ap = argument_parser(__doc__)
    ap.add_argument("--json", type=Path, help="write the results to this file")
    ap.add_argument("--sizes", type=int, nargs="+", default=[12, 100, 300])
    ap.add_argument("--repeat", type=int, default=7)
    add_rayon_threads(
        ap, "threads of the core's kernel (read before import; the baseline stays on one)"
    )
    args = ap.parse_args(argv)

    rows = []
    for n in args.sizes:
        for general in (False, True):
            f, g = make_mixtures(n, general, seed=1000 + n + int(general))
            F, G = rfswarm.GaussianMixture(*f), rfswarm.GaussianMixture(*g)

            # agreement first
            rv, rg, rh = rfswarm.rfs_cost(F, G, ALPHA, derivatives=2)
            nv, ng, nh = rfs_cost_vectorized(*f, *g, ALPHA, derivatives=2)
            errs = (rel(rv, nv), rel(rg, ng), rel(rh, nh))
            r0 = rfswarm.rfs_cost(F, G, ALPHA, derivatives=0)
            n0 = rfs_cost_vectorized(*f, *g, ALPHA, derivatives=0)
            errs += (rel(r0, n0),)
            if max(errs) > 1e-8:
                raise SystemExit(
                    f"N={n} general={general}: Rust and NumPy disagree (value, grad, hess, value@0 rel errors {errs})"
                )

            for der in (0, 2):
                rust = best_and_median(
                    lambda F=F, G=G, der=der: rfswarm.rfs_cost(F, G, ALPHA, derivatives=der),
                    args.repeat,
                )
                nump = best_and_median(
                    lambda f=f, g=g, der=der: rfs_cost_vectorized(*f, *g, ALPHA, derivatives=der),
                    args.repeat,
                )
                rows.append(
                    dict(
                        N=n,
                        covariances="general" if general else "equal",
                        derivatives=der,
                        rust_ms=rust[0] * 1e3,
                        numpy_ms=nump[0] * 1e3,
                        ratio=nump[0] / rust[0],
                        rust_median_ms=rust[1] * 1e3,
                        numpy_median_ms=nump[1] * 1e3,
                        rust_loops=rust[2],
                        numpy_loops=nump[2],
                        max_rel_err=max(errs),
                    )
                )
                r = rows[-1]
                print(
                    f"  N={n:4d} {r['covariances']:8s} derivatives={der}: "
                    f"rust {r['rust_ms']:.4g} ms, numpy {r['numpy_ms']:.4g} ms",
                    file=sys.stderr,
                )

    print("| N | covariances | derivatives | rust_ms | numpy_ms | ratio |")
    print("|---:|:---|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['N']} | {r['covariances']} | {r['derivatives']} | {r['rust_ms']:.4g} | "
            f"{r['numpy_ms']:.4g} | {r['ratio']:.1f} |"
        )
    print(
        f"\nratio = numpy_ms / rust_ms (best of {args.repeat}); d = {D}, alpha = {ALPHA}, "
        f"BLAS threads = 1, rayon threads = {os.environ['RAYON_NUM_THREADS']}, numpy {np.__version__}, "
        f"{platform.processor() or platform.machine()}"
    )

    if args.json:
        meta = run_meta(
            repeat=args.repeat, rayon_threads=int(os.environ["RAYON_NUM_THREADS"]), d=D, alpha=ALPHA
        )
        args.json.write_text(json.dumps(dict(meta=meta, results=rows), indent=2) + "\n")


if __name__ == "__main__":
    main()
