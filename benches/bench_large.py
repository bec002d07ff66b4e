"""Large swarms: the structured ("sparse") iLQR solver on ``rfswarm.scenarios.ring_formation`` at
hundreds to thousands of agents, and the dense iLQR beside it where the dense one is feasible.

    python benches/bench_large.py [--json PATH] [--sizes 100 300 1000 3000] [--dense-sizes 24 48]
                                  [--threads N] [--tol 1e-9] [--max-iter 100] [--seed 0]
                                  [--plot docs/figures/large_swarm_scaling.png] [--no-plot]
                                  [--fit-min-n 100] [--verbose]

Cases: ``sparse`` at every N of ``--sizes`` and of ``--dense-sizes``, ``dense`` at every N of
``--dense-sizes`` (its backward pass is O(N³) per step: tens of agents). The scenario is
``ring_formation(N, seed)`` with its defaults: dt = 10 s, 40 min, T = 240 steps. Every case runs in
a fresh child process (this script with ``--case METHOD:N``), so its peak resident set size is its
own: ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` at the end of the case (on Linux that peak is
carried over exec from the parent at the moment of the spawn, which stays small here: this
process imports neither NumPy nor rfswarm before the cases have run; ``VmHWM``, reset by exec, is
recorded beside it).

Per case, timed separately with ``time.perf_counter``: building the problem (the scenario, then the
core's prepared problem, ``problem._structured_core(tol)`` for the sparse method and
``problem._core()`` for the dense one, which ``rfs_ilqr`` then reuses), the assignment warm start
(``rfswarm.control.assignment_warm_start``) and the solve (``rfswarm.rfs_ilqr(method=..., U0=...,
tol=...)`` with its default stopping rules). Recorded: iterations, CG iterations (sparse), time per
iteration (solve time / iterations), total time (build + warm start + solve), peak memory, the
final cost, whether it converged, ‖∇_U J‖ (sparse) and the OSPA distance (c = 1 m, p = 2) between
the agents' final positions and the desired positions at the last step.

Threads: the core's rayon pool (the warm start is parallel over agents, the sparse solver's kernels
over agents and blocks) runs on ``--threads`` threads (default: rayon's default, every core of the
machine — ``RAYON_NUM_THREADS`` is removed from the cases' environment, so the 1 that
``run_all.py`` sets does not reach them); BLAS, OpenMP and MKL stay pinned to one thread. The
threads the core reports (``rfswarm.threads()``) are recorded with every case.

Scaling: a least-squares line through log(time per iteration) against log N over the sparse cases
with N ≥ ``--fit-min-n`` (and one through the total time), drawn on a log-log plot saved to
``--plot``; the fitted exponents are in the JSON. The script prints one line per case (with
``--verbose`` also the solver's progress lines, prefixed with the case) and a Markdown table; the
exit status is 1 when a case failed (the JSON and the plot are still written).
"""

from __future__ import annotations

from _common import (
    argument_parser,
    finite_or_none,
    peak_rss_mb,
    pin_threads,
    run_meta,
    vmhwm_mb,
)

pin_threads(None)  # BLAS on one thread here and in the cases; rayon as the environment says

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_PLOT = ROOT / "docs" / "figures" / "large_swarm_scaling.png"
DEFAULT_SIZES = [100, 300, 1000, 3000]
DEFAULT_DENSE_SIZES = [24, 48]
OSPA_C = 1.0  # m
OSPA_P = 2

# what the run is checked against (the section of docs/benchmarks.md states them)
TARGET_N = 1000
TARGET_OSPA_CM = 5.0
TARGET_TOTAL_S = 300.0
TARGET_PEAK_MB = 4096.0
SMALL_N = 100
SMALL_TOTAL_S = 10.0
TARGET_EXPONENT = 1.2


# ------------------------------------------------------------------------------------------------
# one case, in the child process
# ------------------------------------------------------------------------------------------------


def run_case(method: str, n: int, *, tol: float, max_iter: int, seed: int, verbose: bool) -> dict:
    import numpy as np

    import rfswarm
    from rfswarm.control import assignment_warm_start

    case = f"{method} N={n}"
    t0 = time.perf_counter()
    problem = rfswarm.scenarios.ring_formation(n, seed)
    t1 = time.perf_counter()
    if method == "sparse":
        problem._structured_core(tol)  # cached: rfs_ilqr reuses it
    else:
        problem._core()
    t2 = time.perf_counter()
    rss_built = peak_rss_mb()
    U0 = assignment_warm_start(problem)
    t3 = time.perf_counter()
    rss_warm = peak_rss_mb()

    def progress(line):
        print(f"[{case}] {line}", file=sys.stderr, flush=True)

    sol = rfswarm.rfs_ilqr(
        problem,
        method=method,
        U0=U0,
        tol=tol,
        max_iter=max_iter,
        progress=progress if verbose else None,
    )
    t4 = time.perf_counter()
    rss = peak_rss_mb()

    N, nx = problem.n_agents, problem.nx
    final = np.asarray(sol.X[-1]).reshape(N, nx)[:, :3]
    desired = np.asarray(problem.desired[-1].means)[:, :3]
    o = rfswarm.ospa(final, desired, c=OSPA_C, p=OSPA_P)
    iters = int(sol.iterations)
    solve_s = t4 - t3
    return dict(
        case=f"{method}-{n}",
        N=N,
        T=problem.horizon,
        method=method,
        threads=rfswarm.threads(),
        scenario_s=t1 - t0,
        core_s=t2 - t1,
        build_s=t2 - t0,
        warm_start_s=t3 - t2,
        solve_s=solve_s,
        total_s=t4 - t0,
        iterations=iters,
        cg_iterations=int(sol.cg_iterations) if method == "sparse" else None,
        s_per_iter=solve_s / iters if iters else None,
        peak_rss_mb=rss,
        peak_rss_built_mb=rss_built,
        peak_rss_warm_start_mb=rss_warm,
        vmhwm_mb=vmhwm_mb(),
        initial_cost=float(sol.cost_history[0]),
        final_cost=float(sol.cost),
        converged=bool(sol.converged),
        grad_norm=finite_or_none(sol.grad_norm),
        ospa_m=float(o["ospa"]),
        ospa_cm=100.0 * float(o["ospa"]),
    )


# ------------------------------------------------------------------------------------------------
# the parent: cases in children, fit, plot, checks
# ------------------------------------------------------------------------------------------------


def case_env(threads) -> dict:
    env = dict(os.environ)  # BLAS pinned to 1 by pin_threads above
    env["PYTHONUNBUFFERED"] = "1"
    if threads:
        env["RAYON_NUM_THREADS"] = str(threads)
    else:
        env.pop("RAYON_NUM_THREADS", None)
    return env


def spawn_case(method: str, n: int, args) -> dict:
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--case",
        f"{method}:{n}",
        "--tol",
        repr(args.tol),
        "--max-iter",
        str(args.max_iter),
        "--seed",
        str(args.seed),
    ]
    if args.verbose:
        cmd.append("--verbose")
    if args.verbose:
        print(f"[large] {method} N={n}: running ...", file=sys.stderr, flush=True)
    parent_rss = peak_rss_mb()
    t0 = time.perf_counter()
    # stderr passes through (the solver's progress lines, a traceback); stdout is the JSON
    proc = subprocess.run(
        cmd,
        cwd=ROOT,
        env=case_env(args.threads),
        stdout=subprocess.PIPE,
        text=True,
        check=False,
    )
    wall = time.perf_counter() - t0
    row = None
    if proc.returncode == 0:
        try:
            row = json.loads(proc.stdout.strip().splitlines()[-1])
        except (IndexError, json.JSONDecodeError):
            row = None
    if row is None:
        row = dict(
            case=f"{method}-{n}",
            N=n,
            method=method,
            error=f"exit status {proc.returncode}" if proc.returncode else "no JSON on stdout",
        )
        print(f"[large] {method} N={n}: FAILED ({row['error']})", file=sys.stderr, flush=True)
    else:
        print(
            f"[large] {method} N={n}: build {row['build_s']:.2f} s, warm start "
            f"{row['warm_start_s']:.2f} s, solve {row['solve_s']:.2f} s, {row['iterations']} "
            f"iterations" + (f" ({row['cg_iterations']} CG)" if row["cg_iterations"] else "") + ", "
            f"peak {row['peak_rss_mb']:.0f} MB, OSPA {row['ospa_cm']:.3g} cm, "
            f"{'converged' if row['converged'] else 'NOT converged'} ({row['threads']} threads)",
            file=sys.stderr,
            flush=True,
        )
    row["wall_s"] = wall
    row["parent_rss_mb"] = parent_rss
    return row


def ok(row) -> bool:
    return "error" not in row


def loglog_fit(rows, key):
    """Least-squares slope and intercept of log(row[key]) against log N (None below 2 sizes)."""
    pts = [(math.log(r["N"]), math.log(r[key])) for r in rows if r.get(key)]
    if len({x for x, _ in pts}) < 2:
        return None
    mx = sum(x for x, _ in pts) / len(pts)
    my = sum(y for _, y in pts) / len(pts)
    sxx = sum((x - mx) ** 2 for x, _ in pts)
    slope = sum((x - mx) * (y - my) for x, y in pts) / sxx
    return dict(exponent=slope, log_intercept=my - slope * mx, sizes=sorted(r["N"] for r in rows))


def ratios(rows) -> list:
    """Dense over sparse at every N where both ran."""
    by = {(r["method"], r["N"]): r for r in rows if ok(r)}
    out = []
    for (m, n), d in sorted(by.items(), key=lambda kv: kv[0][1]):
        s = by.get(("sparse", n))
        if m != "dense" or s is None:
            continue

        def q(key, d=d, s=s):
            a, b = d.get(key), s.get(key)
            return a / b if a and b else None

        out.append(
            dict(
                N=n,
                solve=q("solve_s"),
                s_per_iter=q("s_per_iter"),
                total=q("total_s"),
                peak_rss=q("peak_rss_mb"),
                cost_rel_diff=abs(s["final_cost"] - d["final_cost"]) / abs(d["final_cost"]),
                ospa_cm_dense=d["ospa_cm"],
                ospa_cm_sparse=s["ospa_cm"],
            )
        )
    return out


def checks(rows, fit) -> list:
    """The targets, each with its measured value and whether it is met (both None: not run)."""
    by = {(r["method"], r["N"]): r for r in rows if ok(r)}
    big, small = by.get(("sparse", TARGET_N)), by.get(("sparse", SMALL_N))

    def item(target, case, key, met):
        if case is None or case.get(key) is None:
            return dict(target=target, value=None, met=None)
        return dict(target=target, value=case[key], met=bool(met(case[key])))

    e = fit["exponent"] if fit else None
    return [
        item(f"N = {TARGET_N}: converged", big, "converged", bool),
        item(
            f"N = {TARGET_N}: OSPA < {TARGET_OSPA_CM:g} cm",
            big,
            "ospa_cm",
            lambda v: v < TARGET_OSPA_CM,
        ),
        item(
            f"N = {TARGET_N}: total < {TARGET_TOTAL_S / 60:g} min",
            big,
            "total_s",
            lambda v: v < TARGET_TOTAL_S,
        ),
        item(
            f"N = {TARGET_N}: peak < {TARGET_PEAK_MB / 1024:g} GB",
            big,
            "peak_rss_mb",
            lambda v: v < TARGET_PEAK_MB,
        ),
        item(
            f"N = {SMALL_N}: total < {SMALL_TOTAL_S:g} s",
            small,
            "total_s",
            lambda v: v < SMALL_TOTAL_S,
        ),
        dict(
            target=f"time/iteration ∝ N^e, e ≤ about {TARGET_EXPONENT:g}",
            value=e,
            met=None if e is None else bool(e <= TARGET_EXPONENT),
        ),
    ]


def plot(rows, fit_iter, fit_total, path: Path, threads, fit_min_n):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sparse = sorted((r for r in rows if ok(r) and r["method"] == "sparse"), key=lambda r: r["N"])
    dense = sorted((r for r in rows if ok(r) and r["method"] == "dense"), key=lambda r: r["N"])
    fig, ax = plt.subplots(figsize=(7, 5))

    def series(rs, key, fit, label, color, marker, fill=True):
        pts = [(r["N"], r[key]) for r in rs if r.get(key)]
        if not pts:
            return
        ns, ts = zip(*pts)
        if fit is not None:
            label = f"{label} ∝ N^{fit['exponent']:.2f}"
        ax.loglog(
            ns,
            ts,
            marker,
            color=color,
            mfc=color if fill else "none",
            ls="none",
            label=label,
        )
        if fit is not None:
            lo, hi = min(fit["sizes"]), max(fit["sizes"])
            xs = [lo * (hi / lo) ** (i / 20) for i in range(21)]
            ys = [math.exp(fit["log_intercept"]) * x ** fit["exponent"] for x in xs]
            ax.loglog(xs, ys, "-", color=color, lw=1)

    series(sparse, "s_per_iter", fit_iter, "time/iteration", "C0", "o")
    series(sparse, "total_s", fit_total, "total time", "C1", "s")
    series(dense, "s_per_iter", None, "dense: time/iteration", "C0", "o", fill=False)
    series(dense, "total_s", None, "dense: total time", "C1", "s", fill=False)
    sizes = sorted({r["N"] for r in sparse + dense})
    ax.set_xticks(sizes, [str(n) for n in sizes])
    ax.set_xticks([], minor=True)
    ax.set_xlabel("agents N")
    ax.set_ylabel("time (s)")
    ax.set_title(
        f"ring_formation, T = 240: sparse iLQR, {threads} threads\n"
        f"(fits over the sparse cases with N ≥ {fit_min_n}; hollow: dense iLQR)",
        fontsize=10,
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def fmt(v, spec=".3g"):
    return "—" if v is None else format(v, spec)


def print_table(rows):
    print(
        "| N | method | threads | build s | warm start s | solve s | total s | iterations | CG "
        "| s/iteration | peak MB | OSPA cm | converged | ‖∇J‖ |"
    )
    print("|---:|:---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|:---|---:|")
    for r in rows:
        if not ok(r):
            print(f"| {r['N']} | {r['method']} | failed: {r['error']} |" + " |" * 11)
            continue
        print(
            f"| {r['N']} | {r['method']} | {r['threads']} | {r['build_s']:.3g} | "
            f"{r['warm_start_s']:.3g} | {r['solve_s']:.3g} | {r['total_s']:.3g} | "
            f"{r['iterations']} | {fmt(r['cg_iterations'], 'd')} | {fmt(r['s_per_iter'])} | "
            f"{r['peak_rss_mb']:.0f} | {r['ospa_cm']:.3g} | {'yes' if r['converged'] else 'no'} | "
            f"{fmt(r['grad_norm'], '.2e')} |"
        )


def main(argv=None) -> int:
    ap = argument_parser(__doc__)
    ap.add_argument("--json", type=Path, help="write the results to this file")
    ap.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=DEFAULT_SIZES,
        help=f"agents of the sparse cases (default {' '.join(map(str, DEFAULT_SIZES))})",
    )
    ap.add_argument(
        "--dense-sizes",
        type=int,
        nargs="*",
        default=DEFAULT_DENSE_SIZES,
        help="agents of the dense cases, each with a sparse one beside it (default "
        f"{' '.join(map(str, DEFAULT_DENSE_SIZES))}; none: no dense cases)",
    )
    ap.add_argument(
        "--threads",
        type=int,
        default=0,
        help="RAYON_NUM_THREADS of the cases (default 0: unset, rayon's default, every core)",
    )
    ap.add_argument("--tol", type=float, default=1e-9, help="the sparse method's truncation")
    ap.add_argument("--max-iter", type=int, default=100, help="rfs_ilqr's max_iter")
    ap.add_argument("--seed", type=int, default=0, help="ring_formation's seed")
    ap.add_argument("--plot", type=Path, default=DEFAULT_PLOT, help="the scaling figure (PNG)")
    ap.add_argument("--no-plot", action="store_true")
    ap.add_argument(
        "--fit-min-n",
        type=int,
        default=100,
        help="fit the exponents over the sparse cases with N >= this (default 100)",
    )
    ap.add_argument("--verbose", action="store_true", help="forward the solver's progress lines")
    ap.add_argument("--case", help=argparse.SUPPRESS)  # METHOD:N, in a child process
    args = ap.parse_args(argv)

    if args.case:
        method, n = args.case.split(":")
        if method not in ("sparse", "dense"):
            ap.error(f"--case: unknown method {method!r}")
        row = run_case(
            method,
            int(n),
            tol=args.tol,
            max_iter=args.max_iter,
            seed=args.seed,
            verbose=args.verbose,
        )
        print(json.dumps(row))
        return 0

    if args.threads < 0:
        ap.error("--threads: must be >= 0")
    dense_sizes = sorted(set(args.dense_sizes))
    plan = [("sparse", n) for n in sorted(set(args.sizes) | set(dense_sizes))]
    plan += [("dense", n) for n in dense_sizes]
    plan.sort(key=lambda c: (c[1], c[0] != "sparse"))
    t0 = time.perf_counter()
    rows = [spawn_case(m, n, args) for m, n in plan]
    wall = time.perf_counter() - t0

    sparse_fit = [r for r in rows if ok(r) and r["method"] == "sparse" and r["N"] >= args.fit_min_n]
    fit_iter = loglog_fit(sparse_fit, "s_per_iter")
    fit_total = loglog_fit(sparse_fit, "total_s")
    threads = sorted({r["threads"] for r in rows if ok(r)})
    threads_s = "/".join(map(str, threads)) or "?"

    print_table(rows)
    for name, fit in (("time per iteration", fit_iter), ("total time", fit_total)):
        if fit:
            print(
                f"\nsparse {name} ∝ N^{fit['exponent']:.2f} (least squares over N = "
                f"{', '.join(map(str, fit['sizes']))})"
            )
    rat = ratios(rows)
    for r in rat:
        print(
            f"\nN = {r['N']}: dense / sparse solve time {fmt(r['solve'])}, per iteration "
            f"{fmt(r['s_per_iter'])}, total {fmt(r['total'])}, peak memory {fmt(r['peak_rss'])}; "
            f"final costs differ by {r['cost_rel_diff']:.1e} (relative)"
        )
    chk = checks(rows, fit_iter)
    print()
    for c in chk:
        state = {True: "met", False: "NOT met", None: "not run"}[c["met"]]
        v = c["value"]
        shown = "" if v is None or isinstance(v, bool) else f" ({v:.3g})"
        print(f"target {c['target']}{shown}: {state}")
    print(
        f"\n{threads_s} rayon threads in the cases, BLAS 1; T = 240; truncation tol {args.tol:g}; "
        f"OSPA c = {OSPA_C:g} m, p = {OSPA_P} on the final positions; peak MB = ru_maxrss of "
        f"the case's process; {wall:.0f} s in all."
    )

    plot_path = None
    if not args.no_plot and any(ok(r) for r in rows):
        plot_path = args.plot.resolve()
        plot(rows, fit_iter, fit_total, plot_path, threads_s, args.fit_min_n)
        print(f"figure: {plot_path}", file=sys.stderr)

    if args.json:
        meta = run_meta(
            repeat=1,
            rayon_threads=threads[0] if len(threads) == 1 else threads,
            scenario="ring_formation",
            T=240,
            dt=10.0,
            seed=args.seed,
            tol=args.tol,
            max_iter=args.max_iter,
            threads_option=args.threads,
            ospa_c=OSPA_C,
            ospa_p=OSPA_P,
            fit_min_n=args.fit_min_n,
            plot=None if plot_path is None else str(plot_path),
            cpu_count=os.cpu_count(),
            wall_s=wall,
        )
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                dict(
                    meta=meta,
                    results=rows,
                    fit=dict(
                        s_per_iter=fit_iter,
                        total_s=fit_total,
                        exponent=fit_iter and fit_iter["exponent"],
                        total_exponent=fit_total and fit_total["exponent"],
                    ),
                    ratios=rat,
                    targets=dict(
                        N=TARGET_N,
                        ospa_cm=TARGET_OSPA_CM,
                        total_s=TARGET_TOTAL_S,
                        peak_mb=TARGET_PEAK_MB,
                        small_N=SMALL_N,
                        small_total_s=SMALL_TOTAL_S,
                        exponent=TARGET_EXPONENT,
                        checks=chk,
                    ),
                ),
                indent=2,
            )
            + "\n"
        )
    return 1 if any(not ok(r) for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
