"""iLQR for RFS control: rfswarm's Rust core vs the NumPy reference iLQR (tests/reference/ilqr.py,
dense swarm matrices, with the vectorized NumPy RFS cost of tests/reference/rfs_cost_vectorized.py),
side by side in one run, and the Rust core alone at larger N (time and peak memory).

    python benches/bench_ilqr.py [--json PATH] [--iters 3] [--ref-iters-50 2] [--sizes-rust 12 50 100]
                                 [--repeat 3] [--rust-threads 1] [--skip-ref-50]

Cases (the paper's rotating star, ``rfswarm.scenarios.star_formation``, dt = 10 s, 40 min: T = 240):

* ``star12``: N = 12, Rust vs NumPy, both ``--iters`` iterations;
* ``star50``: N = 50, Rust vs NumPy, both ``--ref-iters-50`` iterations (the dense NumPy backward
  pass costs O(T (6N)³) per iteration);
* ``rust-N`` for N in ``--sizes-rust``: the Rust core alone, each in a fresh subprocess so that its
  peak resident set size (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) is its own; the peak of
  the NumPy-side allocations during the solve (``tracemalloc``: the returned arrays) is reported too.

Fixed iteration budget: both implementations start from the same warm start (rfswarm's assignment
warm start, computed once and not timed) with ``tol_cost = tol_grad = 0`` and ``max_iter = k``, so
both do exactly k iterations (backward pass + line search each), plus the initial rollout and the
final backward pass that returns the gains. Time per iteration = total / k. The two results are
checked to agree (controls and gains, 1e-8 norm-relative) before any timing is reported.

BLAS (and OpenMP/MKL) is pinned to one thread before NumPy is imported, so the NumPy baseline is
single-threaded; ``--rust-threads`` (default 1) sets ``RAYON_NUM_THREADS`` for the core's
row-parallel RFS cost kernel the same way (0: leave rayon's default).
"""

from __future__ import annotations

from _common import argument_parser, argv_option, pin_threads, run_meta

_RT = argv_option("--rust-threads", "1")
pin_threads(None if _RT == "0" else _RT)

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import rfswarm  # noqa: E402
from reference.ilqr import ilqr_ref, ref_problem  # noqa: E402
from reference.rfs_cost_vectorized import l2_vectorized, rfs_cost_vectorized  # noqa: E402
from rfswarm.control import assignment_warm_start  # noqa: E402

T_STEPS = 240
DT = 10.0


def vec_cost(fw, fm, fP, gw, gm, gP, alpha, l2_weight):
    """λ L2² − α log-cross with gradient and Hessian, from the vectorized NumPy RFS cost."""
    out = rfs_cost_vectorized(fw, fm, fP, gw, gm, gP, alpha, 2)
    if l2_weight == 1.0:
        return out
    l2 = l2_vectorized(fw, fm, fP, gw, gm, gP, 2)
    return tuple(o + (l2_weight - 1.0) * t for o, t in zip(out, l2))


def vec_value(fw, fm, fP, gw, gm, gP, alpha, l2_weight):
    v = rfs_cost_vectorized(fw, fm, fP, gw, gm, gP, alpha, 0)
    if l2_weight == 1.0:
        return v
    return v + (l2_weight - 1.0) * l2_vectorized(fw, fm, fP, gw, gm, gP, 0)


def rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), np.finfo(float).tiny))


def make_problem(n):
    return rfswarm.scenarios.star_formation(n_agents=n, dt=DT, duration=T_STEPS * DT)


def rust_solve(p, U0, k):
    return rfswarm.rfs_ilqr(p, U0=U0, method="dense", max_iter=k, tol_cost=0.0, tol_grad=0.0)


def side_by_side(n, k, repeat):
    p = make_problem(n)
    U0 = assignment_warm_start(p)
    rp = ref_problem(p, cost_fn=vec_cost, value_fn=vec_value)

    # agreement first (this NumPy run is also the timed one: it is too slow to repeat)
    t0 = time.perf_counter()
    ref = ilqr_ref(rp, U0, max_iter=k, tol_cost=0.0, tol_grad=0.0)
    t_ref = time.perf_counter() - t0
    sol = rust_solve(p, U0, k)
    if not (sol.iterations == ref["iterations"] == k):
        raise SystemExit(
            f"N={n}: iteration counts differ (rust {sol.iterations}, numpy {ref['iterations']}, budget {k})"
        )
    errs = dict(
        U=rel(sol.U, ref["U"]),
        K=rel(sol.K, ref["K"]),
        cost=abs(sol.cost - ref["cost_history"][-1]) / abs(ref["cost_history"][-1]),
    )
    if max(errs.values()) > 1e-8:
        raise SystemExit(f"N={n}: Rust and NumPy iLQR disagree after {k} iterations: {errs}")

    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        rust_solve(p, U0, k)
        times.append(time.perf_counter() - t0)
    t_rust = min(times)
    return dict(
        case=f"star{n}",
        N=n,
        T=p.horizon,
        iterations=k,
        rust_s_per_iter=t_rust / k,
        numpy_s_per_iter=t_ref / k,
        ratio=t_ref / t_rust,
        rust_total_s=t_rust,
        numpy_total_s=t_ref,
        rust_median_total_s=float(np.median(times)),
        max_rel_err=max(errs.values()),
        errors=errs,
        cost_start=float(sol.cost_history[0]),
        cost_end=float(sol.cost),
    )


def peak_rss_kb():
    """Peak resident set size of this process (kB): ``VmHWM`` of /proc/self/status on Linux (reset by
    exec, unlike ``ru_maxrss``, which a child inherits from its parent's peak), else ``ru_maxrss``."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1])
    except OSError:
        pass
    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def worker(n, k):
    """Rust alone, in this (fresh) process: time and memory."""
    p = make_problem(n)
    U0 = assignment_warm_start(p)
    rss_before_kb = peak_rss_kb()
    tracemalloc.start()
    t0 = time.perf_counter()
    sol = rust_solve(p, U0, k)
    t = time.perf_counter() - t0
    _, py_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_kb = peak_rss_kb()
    m, nx = p.n_agents * p.nu, p.n_agents * p.nx
    return dict(
        case=f"rust-{n}",
        N=n,
        T=p.horizon,
        iterations=int(sol.iterations),
        rust_total_s=t,
        rust_s_per_iter=t / max(sol.iterations, 1),
        peak_rss_mb=rss_kb / 1024.0,
        rss_before_solve_mb=rss_before_kb / 1024.0,
        python_peak_mb=py_peak / 2**20,
        gains_mb=p.horizon * m * nx * 8 / 2**20,
        cost_start=float(sol.cost_history[0]),
        cost_end=float(sol.cost),
    )


def run_worker(n, k, rust_threads):
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--worker",
        str(n),
        "--iters",
        str(k),
        "--rust-threads",
        str(rust_threads),
    ]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def fmt(v, spec=".4g"):
    return "–" if v is None else format(v, spec)


def main(argv=None):
    ap = argument_parser(__doc__)
    ap.add_argument("--json", type=Path, help="write the results to this file")
    ap.add_argument(
        "--iters", type=int, default=3, help="iteration budget (star12 and the Rust-alone runs)"
    )
    ap.add_argument(
        "--ref-iters-50", type=int, default=2, help="iteration budget of the N = 50 comparison"
    )
    ap.add_argument("--sizes-rust", type=int, nargs="+", default=[12, 50, 100])
    ap.add_argument(
        "--repeat", type=int, default=3, help="Rust runs per side-by-side case (best reported)"
    )
    ap.add_argument(
        "--rust-threads", type=int, default=1, help="RAYON_NUM_THREADS (0: rayon's default)"
    )
    ap.add_argument("--skip-ref-50", action="store_true", help="skip the N = 50 NumPy comparison")
    ap.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker is not None:
        print(json.dumps(worker(args.worker, args.iters)))
        return

    alone = []
    for n in args.sizes_rust:
        print(f"Rust alone: N = {n}, {args.iters} iterations (subprocess) ...", file=sys.stderr)
        alone.append(run_worker(n, args.iters, args.rust_threads))
    side = []
    print(f"side by side: N = 12, {args.iters} iterations ...", file=sys.stderr)
    side.append(side_by_side(12, args.iters, args.repeat))
    if not args.skip_ref_50:
        print(
            f"side by side: N = 50, {args.ref_iters_50} iterations (the NumPy side takes a while) ...",
            file=sys.stderr,
        )
        side.append(side_by_side(50, args.ref_iters_50, args.repeat))

    print("| case | N | T | iterations | Rust s/iter | NumPy s/iter | ratio | max rel. diff |")
    print("|:---|---:|---:|---:|---:|---:|---:|---:|")
    for r in side:
        print(
            f"| {r['case']} | {r['N']} | {r['T']} | {r['iterations']} | {r['rust_s_per_iter']:.4g} | "
            f"{r['numpy_s_per_iter']:.4g} | {r['ratio']:.1f} | {r['max_rel_err']:.1e} |"
        )
    print()
    print(
        "| Rust alone | N | T | iterations | s/iter | total s | peak RSS MB | RSS before solve MB | gains MB "
        "| NumPy-side peak MB |"
    )
    print("|:---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in alone:
        print(
            f"| {r['case']} | {r['N']} | {r['T']} | {r['iterations']} | {r['rust_s_per_iter']:.4g} | "
            f"{r['rust_total_s']:.4g} | {r['peak_rss_mb']:.0f} | {r['rss_before_solve_mb']:.0f} | "
            f"{r['gains_mb']:.0f} | "
            f"{r['python_peak_mb']:.1f} |"
        )
    if len(alone) >= 2:
        a, b = alone[0], alone[-1]
        e = np.log(b["rust_s_per_iter"] / a["rust_s_per_iter"]) / np.log(b["N"] / a["N"])
        print(f"\nRust time per iteration grows as N^{e:.2f} from N = {a['N']} to N = {b['N']}.")
    print(
        f"\nratio = NumPy s/iter / Rust s/iter (Rust: best of {args.repeat}; NumPy: one run). Time per "
        f"iteration = total / iterations (includes the initial rollout and the final backward pass). "
        f"BLAS threads = 1, RAYON_NUM_THREADS = {os.environ.get('RAYON_NUM_THREADS', 'default')}, "
        f"numpy {np.__version__}, {platform.processor() or platform.machine()}. Peak RSS (VmHWM) is the "
        f"whole worker process (Python, NumPy, the problem, the warm start, the solve); NumPy-side peak is what "
        f"tracemalloc sees allocated through Python during the solve; gains MB = T·(3N)·(6N)·8 bytes: the core's "
        f"flat buffer becomes the returned array (no copy), and one set is alive at a time during the solve."
    )

    if args.json:
        meta = run_meta(
            repeat=args.repeat, rayon_threads=os.environ.get("RAYON_NUM_THREADS"), T=T_STEPS, dt=DT
        )
        args.json.write_text(
            json.dumps(dict(meta=meta, side_by_side=side, rust_alone=alone), indent=2) + "\n"
        )


if __name__ == "__main__":
    main()
