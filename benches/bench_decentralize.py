"""Decentralization at scale: ``rfswarm.decentralize`` by the localized design (``method="local"``)
from the paper's 12 agents to a thousand, and by the paper's sparse-LQR γ path (``method="admm"``,
solved by its default ``path_method``, proximal Newton) where it is affordable, side by side in one
run.

    python benches/bench_decentralize.py [--json PATH] [--sizes 12 48 100 300 1000]
                                         [--admm-sizes 12 48] [--hops 1 2] [--threads N] [--seed 0]
                                         [--plot docs/figures/decentralize_scaling.png] [--no-plot]
                                         [--verbose]

Cases: ``local`` at every N of ``--sizes`` and of ``--admm-sizes``, ``admm`` at every N of
``--admm-sizes`` (default 12 and 48: each step of the path solves dense 6N-state Lyapunov
equations, so its cost grows as N³ and larger N are left to the option). The
scenario is ``rfswarm.scenarios.star_formation(n_agents=N, seed)`` (the paper's rotating star) for
N ≤ 12 and ``rfswarm.scenarios.ring_formation(N, seed)`` above, both with dt = 10 s, 40 min,
T = 240 steps. Every case runs in a fresh child process (this script with ``--case METHOD:N``),
so its peak resident set size (``resource.getrusage(RUSAGE_SELF).ru_maxrss`` at the end of the
case; ``VmHWM`` beside it) is its own; this process imports neither NumPy nor rfswarm before the
cases have run.

Per case, timed separately with ``time.perf_counter``: building the problem (the scenario), the
iLQR solve (``rfswarm.rfs_ilqr(problem)`` — method ``"auto"``: dense up to 24 agents, the
structured solver above — and ``method="dense"`` for the ADMM path, which needs the dense gains)
and ``rfswarm.decentralize(problem, method=..., hops=..., ilqr_solution=sol, simulate=True)``,
whose own ``timings`` (quadratize, local_design or sparse_lqr, closed_loop, total) are recorded;
the decentralization time is ``total − ilqr`` of those timings (the iLQR solution is given, so its
``ilqr`` entry is ~0) and the end-to-end time is build + iLQR + decentralization (the closed loops
included). Recorded per gain — every gain of the local design (the centralized one where it is
computed, then each ``hops``; 0 is always included) and the named centralized, localized and
decentralized gains of the ADMM path (the whole path in ``path``): hops or γ, nnz per agent, nnz
ratio, loss ``J/J_ref − 1`` and its error, ``J``, ``J_error``, ``J_method``, the stability margin
``1 − ρ(A − BF)``, the formation error (the library's OSPA, c = 10 m, p = 2, of the final positions
of the flown closed loop) and the execution mismatch (per-agent against swarm law), and the
reference of the losses (``"centralized"`` or ``"hops=H"``).

Threads: the core's rayon pool runs on ``--threads`` threads (default: rayon's default, every core
of the machine — ``RAYON_NUM_THREADS`` is removed from the cases' environment, so the 1 that
``run_all.py`` sets does not reach them); BLAS, OpenMP and MKL stay pinned to one thread. The
threads the core reports (``rfswarm.threads()``) are recorded with every case.

The script prints one line per case (with ``--verbose`` also the library's progress lines) and a
Markdown table, writes the JSON (``meta``, ``results``, ``targets``) and the figure (time against N
and loss against nnz per agent); the exit status is 1 when a case failed.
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
DEFAULT_PLOT = ROOT / "docs" / "figures" / "decentralize_scaling.png"
DEFAULT_SIZES = [12, 48, 100, 300, 1000]
DEFAULT_ADMM_SIZES = [12, 48]
DEFAULT_HOPS = [1, 2]
STAR_MAX_N = 12  # star_formation up to here (the paper's case), ring_formation above
LOSS_FLOOR = 1e-16  # the figure's log axis

# what the run is checked against (the section of docs/benchmarks.md states them)
TARGET_N = 1000
TARGET_TOTAL_S = 600.0
TARGET_PEAK_MB = 8192.0
TARGET_FORMATION_CM = 5.0


# ------------------------------------------------------------------------------------------------
# one case, in the child process
# ------------------------------------------------------------------------------------------------


def scenario(n: int, seed: int):
    import rfswarm

    if n <= STAR_MAX_N:
        return "star_formation", rfswarm.scenarios.star_formation(n_agents=n, seed=seed)
    return "ring_formation", rfswarm.scenarios.ring_formation(n, seed=seed)


def case_record(c, name: str, named: list, ref_error, J_ref: float) -> dict:
    """One gain's metrics; ``ref_error`` is J_error of the reference gain, None for the reference
    itself (whose loss is 0 by definition)."""
    loss = finite_or_none(c.loss)
    J = finite_or_none(c.J)
    err = finite_or_none(c.J_error)
    loss_err = None
    if ref_error is None:
        loss_err = 0.0
    elif J is not None and err is not None and J_ref and math.isfinite(J_ref):
        # loss = J/J_ref − 1: first-order propagation of both errors
        loss_err = (err + (J / J_ref) * ref_error) / abs(J_ref)
    fe = finite_or_none(c.formation_error)
    margin = finite_or_none(c.stability_margin)
    return dict(
        name=name,
        named=named,
        hops=c.hops,
        gamma=finite_or_none(c.gamma),
        nnz=int(c.nnz),
        nnz_per_agent=finite_or_none(c.nnz_per_agent),
        nnz_ratio=finite_or_none(c.nnz_ratio),
        loss=loss,
        loss_error=loss_err,
        J=J,
        J_error=err,
        J_method=c.J_method,
        stability_margin=margin,
        stabilizing=bool(margin is not None and margin > 0),
        block_diagonal=bool(c.block_diagonal),
        links=int(c.links),
        converged=bool(c.converged),
        formation_error_m=fe,
        formation_error_cm=None if fe is None else 100.0 * fe,
        execution_mismatch=finite_or_none(c.execution_mismatch),
    )


def run_case(method: str, n: int, *, hops: list, seed: int, verbose: bool) -> dict:
    import inspect

    import rfswarm

    tag = f"{method} N={n}"

    def progress(line):
        print(f"[{tag}] {line}", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    name, problem = scenario(n, seed)
    t1 = time.perf_counter()
    sol = rfswarm.rfs_ilqr(problem, method="dense" if method == "admm" else "auto")
    t2 = time.perf_counter()
    rss_ilqr = peak_rss_mb()
    dec = rfswarm.decentralize(
        problem,
        method=method,
        hops=tuple(hops),
        ilqr_solution=sol,
        simulate=True,
        progress=progress if verbose else None,
    )
    t3 = time.perf_counter()
    rss = peak_rss_mb()

    timings = {k: float(v) for k, v in dec.timings.items()}
    dec_s = timings["total"] - timings.get("ilqr", 0.0)
    named = dec.named_cases()
    names_of = {}
    for key, c in named.items():
        if c is not None:
            names_of.setdefault(id(c), []).append(key)

    J_ref = float(dec.J_ref)
    if dec.reference == "centralized":
        ref_case = dec.cases[0]
    else:
        h = int(dec.reference.split("=", 1)[1])
        ref_case = next(c for c in dec.cases if c.hops == h)
    ref_error = finite_or_none(ref_case.J_error) or 0.0

    def record(c, name):
        err = None if c is ref_case else ref_error
        return case_record(c, name, names_of.get(id(c), []), err, J_ref)

    if method == "local":
        cases = [
            record(c, "centralized" if c.hops is None else f"hops={c.hops}") for c in dec.cases
        ]
        path = None
    else:
        cases, seen = [], set()
        for key in ("centralized", "localized", "decentralized"):
            c = named[key]
            if c is None or id(c) in seen:
                continue
            seen.add(id(c))
            cases.append(record(c, key))
        path = [
            dict(
                gamma=finite_or_none(c.gamma),
                nnz_per_agent=finite_or_none(c.nnz_per_agent),
                loss=finite_or_none(c.loss),
                stability_margin=finite_or_none(c.stability_margin),
                block_diagonal=bool(c.block_diagonal),
                converged=bool(c.converged),
            )
            for c in dec.cases
        ]

    cmax = inspect.signature(rfswarm.decentralize).parameters["centralized_max_states"].default
    return dict(
        case=f"{method}-{n}",
        N=problem.n_agents,
        T=problem.horizon,
        states=problem.n_agents * problem.nx,
        scenario=name,
        method=dec.method,
        threads=rfswarm.threads(),
        hops=sorted({c.hops for c in dec.cases if c.hops is not None}, reverse=True),
        build_s=t1 - t0,
        ilqr_s=t2 - t1,
        ilqr_method=sol.method,
        ilqr_iterations=int(sol.iterations),
        ilqr_converged=bool(sol.converged),
        ilqr_cost=float(sol.cost),
        decentralize_s=dec_s,
        decentralize_wall_s=t3 - t2,
        timings=timings,
        end_to_end_s=(t1 - t0) + (t2 - t1) + dec_s,
        peak_rss_mb=rss,
        peak_rss_ilqr_mb=rss_ilqr,
        vmhwm_mb=vmhwm_mb(),
        reference=dec.reference,
        J_ref=finite_or_none(J_ref),
        centralized_max_states=cmax,
        design_step=int(dec.design_step),
        hessian_min_eigenvalue=finite_or_none(dec.hessian_min_eigenvalue),
        hessian_projected=bool(dec.hessian_projected),
        dlqr_gain_mismatch=finite_or_none(dec.dlqr_gain_mismatch),
        cases=cases,
        path=path,
    )


# ------------------------------------------------------------------------------------------------
# the parent: cases in children, plot, checks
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
        "--seed",
        str(args.seed),
        "--hops",
        *map(str, args.hops),
    ]
    if args.verbose:
        cmd.append("--verbose")
        print(f"[decentralize] {method} N={n}: running ...", file=sys.stderr, flush=True)
    parent_rss = peak_rss_mb()
    t0 = time.perf_counter()
    # stderr passes through (the progress lines, a traceback); stdout is the JSON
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
        print(
            f"[decentralize] {method} N={n}: FAILED ({row['error']})", file=sys.stderr, flush=True
        )
    else:
        unstable = sum(not c["stabilizing"] for c in row["cases"])
        print(
            f"[decentralize] {method} N={n}: iLQR {row['ilqr_s']:.2f} s "
            f"({row['ilqr_method']}, {row['ilqr_iterations']} iterations), decentralization "
            f"{row['decentralize_s']:.2f} s, end to end {row['end_to_end_s']:.2f} s, peak "
            f"{row['peak_rss_mb']:.0f} MB, {len(row['cases'])} gains"
            + (f" ({unstable} NOT stabilizing)" if unstable else "")
            + f", reference {row['reference']} ({row['threads']} threads)",
            file=sys.stderr,
            flush=True,
        )
    row["wall_s"] = wall
    row["parent_rss_mb"] = parent_rss
    return row


def ok(row) -> bool:
    return "error" not in row


def comparison(rows) -> list:
    """Local against ADMM at every N where both ran: their decentralized (block-diagonal) gains
    and their decentralization times."""
    by = {(r["method"], r["N"]): r for r in rows if ok(r)}
    out = []
    for (m, n), a in sorted(by.items(), key=lambda kv: kv[0][1]):
        loc = by.get(("local", n))
        if m != "admm" or loc is None:
            continue

        def dec(r):
            return next((c for c in r["cases"] if "decentralized" in c["named"]), None)

        out.append(
            dict(
                N=n,
                local=dec(loc),
                admm=dec(a),
                local_s=loc["decentralize_s"],
                admm_s=a["decentralize_s"],
                time_ratio=a["decentralize_s"] / loc["decentralize_s"]
                if loc["decentralize_s"]
                else None,
                same_reference=loc["reference"] == a["reference"] == "centralized",
                J_ref_rel_diff=abs(loc["J_ref"] - a["J_ref"]) / abs(a["J_ref"])
                if loc.get("J_ref") and a.get("J_ref")
                else None,
            )
        )
    return out


def checks(rows) -> list:
    """The targets, each with its measured value and whether it is met (both None: not run)."""
    big = next((r for r in rows if ok(r) and r["method"] == "local" and r["N"] == TARGET_N), None)

    def item(target, value, met):
        if big is None or value is None:
            return dict(target=target, value=None, met=None)
        return dict(target=target, value=value, met=bool(met(value)))

    ferr = None
    if big is not None:
        # a gain that is not stabilizing is not flown (formation error None): the stabilizing
        # check above counts it, this one the flown gains
        fe = [c["formation_error_cm"] for c in big["cases"] if c["formation_error_cm"] is not None]
        ferr = max(fe) if fe else None
    return [
        item(
            f"N = {TARGET_N}: end to end < {TARGET_TOTAL_S / 60:g} min",
            big and big["end_to_end_s"],
            lambda v: v < TARGET_TOTAL_S,
        ),
        item(
            f"N = {TARGET_N}: peak < {TARGET_PEAK_MB / 1024:g} GB",
            big and big["peak_rss_mb"],
            lambda v: v < TARGET_PEAK_MB,
        ),
        item(
            f"N = {TARGET_N}: every gain stabilizing",
            big and all(c["stabilizing"] for c in big["cases"]),
            bool,
        ),
        dict(
            target=f"N = {TARGET_N}: formation error < {TARGET_FORMATION_CM:g} cm "
            "(every flown gain)",
            value=ferr,
            met=None if big is None else (ferr is not None and ferr < TARGET_FORMATION_CM),
        ),
    ]


def plot(rows, path: Path, threads):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = sorted((r for r in rows if ok(r)), key=lambda r: (r["method"], r["N"]))
    fig, (ax_t, ax_l) = plt.subplots(1, 2, figsize=(12, 5))
    colors = {"local": "C0", "admm": "C3"}
    for m in ("local", "admm"):
        rs = [r for r in done if r["method"] == m]
        if not rs:
            continue
        ns = [r["N"] for r in rs]
        c = colors[m]
        ax_t.loglog(
            ns, [r["decentralize_s"] for r in rs], "o-", color=c, label=f"{m}: decentralization"
        )
        ax_t.loglog(
            ns,
            [r["end_to_end_s"] for r in rs],
            "s--",
            color=c,
            mfc="none",
            label=f"{m}: end to end (build + iLQR + decentralization)",
        )
    sizes = sorted({r["N"] for r in done})
    if sizes:
        ax_t.set_xticks(sizes, [str(n) for n in sizes])
        ax_t.set_xticks([], minor=True)
    ax_t.set_xlabel("agents N")
    ax_t.set_ylabel("time (s)")
    ax_t.set_title(f"decentralize(simulate=True), {threads} threads", fontsize=10)
    ax_t.grid(True, which="both", alpha=0.3)
    ax_t.legend(fontsize=8, loc="lower right")

    def clip(v):
        return max(v, LOSS_FLOOR)

    for i, n in enumerate(sizes):
        c = f"C{i % 10}"
        loc = next((r for r in done if r["method"] == "local" and r["N"] == n), None)
        if loc is not None:
            pts = [
                (k["nnz_per_agent"], clip(k["loss"]))
                for k in loc["cases"]
                if k["loss"] is not None and k["stabilizing"]
            ]
            if pts:
                pts.sort()
                ax_l.loglog(*zip(*pts), "o-", color=c, label=f"N = {n}: local (hops, centralized)")
        adm = next((r for r in done if r["method"] == "admm" and r["N"] == n), None)
        if adm is not None and adm.get("path"):
            pts = [
                (k["nnz_per_agent"], clip(k["loss"]))
                for k in adm["path"]
                if k["loss"] is not None and k["stability_margin"] and k["stability_margin"] > 0
            ]
            if pts:
                pts.sort()
                ax_l.loglog(
                    *zip(*pts),
                    "x:",
                    color=c,
                    ms=5,
                    label=f"N = {n}: sparse-LQR γ path",
                )
    ax_l.set_xlabel("nnz of the gain per agent")
    ax_l.set_ylabel(f"loss (J − J_ref)/J_ref, clipped at {LOSS_FLOOR:g}")
    ax_l.set_title(
        "loss against sparsity (stabilizing gains; J_ref: centralized where computed,\n"
        "else the widest localized gain)",
        fontsize=10,
    )
    ax_l.grid(True, which="both", alpha=0.3)
    ax_l.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def fmt(v, spec=".3g"):
    return "—" if v is None else format(v, spec)


def print_table(rows):
    print(
        "| N | method | case | hops/γ | nnz/agent | loss | loss error | margin | formation cm "
        "| J method | reference | decentralization s | peak MB |"
    )
    print("|---:|:---|:---|---:|---:|---:|---:|---:|---:|:---|:---|---:|---:|")
    for r in rows:
        if not ok(r):
            print(f"| {r['N']} | {r['method']} | failed: {r['error']} |" + " |" * 10)
            continue
        for i, c in enumerate(r["cases"]):
            hg = f"hops {c['hops']}" if c["hops"] is not None else f"γ {fmt(c['gamma'], '.3g')}"
            print(
                f"| {r['N']} | {r['method']} | {c['name']} | {hg} | {fmt(c['nnz_per_agent'])} | "
                f"{fmt(c['loss'], '.2e')} | {fmt(c['loss_error'], '.1e')} | "
                f"{fmt(c['stability_margin'], '.4g')} | {fmt(c['formation_error_cm'])} | "
                f"{c['J_method']} | {r['reference']} | "
                + (f"{r['decentralize_s']:.3g} | {r['peak_rss_mb']:.0f} |" if i == 0 else " | |")
            )


def main(argv=None) -> int:
    ap = argument_parser(__doc__)
    ap.add_argument("--json", type=Path, help="write the results to this file")
    ap.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=DEFAULT_SIZES,
        help=f"agents of the local cases (default {' '.join(map(str, DEFAULT_SIZES))})",
    )
    ap.add_argument(
        "--admm-sizes",
        type=int,
        nargs="*",
        default=DEFAULT_ADMM_SIZES,
        help="agents of the ADMM cases, each with a local one beside it (default "
        f"{' '.join(map(str, DEFAULT_ADMM_SIZES))}; none: no ADMM cases; the path's cost grows "
        "as N³)",
    )
    ap.add_argument(
        "--hops",
        type=int,
        nargs="+",
        default=DEFAULT_HOPS,
        help="the local design's neighbourhoods (default 1 2; 0 is always added)",
    )
    ap.add_argument(
        "--threads",
        type=int,
        default=0,
        help="RAYON_NUM_THREADS of the cases (default 0: unset, rayon's default, every core)",
    )
    ap.add_argument("--seed", type=int, default=0, help="the scenarios' seed")
    ap.add_argument("--plot", type=Path, default=DEFAULT_PLOT, help="the figure (PNG)")
    ap.add_argument("--no-plot", action="store_true")
    ap.add_argument("--verbose", action="store_true", help="forward the library's progress lines")
    ap.add_argument("--case", help=argparse.SUPPRESS)  # METHOD:N, in a child process
    args = ap.parse_args(argv)

    if any(h < 0 for h in args.hops):
        ap.error("--hops: must be >= 0")
    if args.case:
        method, n = args.case.split(":")
        if method not in ("local", "admm"):
            ap.error(f"--case: unknown method {method!r}")
        row = run_case(method, int(n), hops=args.hops, seed=args.seed, verbose=args.verbose)
        print(json.dumps(row))
        return 0

    if args.threads < 0:
        ap.error("--threads: must be >= 0")
    if any(n < 1 for n in [*args.sizes, *args.admm_sizes]):
        ap.error("--sizes, --admm-sizes: must be >= 1")
    admm_sizes = sorted(set(args.admm_sizes))
    plan = [("local", n) for n in sorted(set(args.sizes) | set(admm_sizes))]
    plan += [("admm", n) for n in admm_sizes]
    plan.sort(key=lambda c: (c[1], c[0] != "local"))
    t0 = time.perf_counter()
    rows = [spawn_case(m, n, args) for m, n in plan]
    wall = time.perf_counter() - t0

    threads = sorted({r["threads"] for r in rows if ok(r)})
    threads_s = "/".join(map(str, threads)) or "?"

    print_table(rows)
    comp = comparison(rows)
    for c in comp:
        lo, ad = c["local"], c["admm"]
        if lo and ad:
            print(
                f"\nN = {c['N']}, block-diagonal gains: local (hops 0) {fmt(lo['nnz_per_agent'])} "
                f"nnz/agent, loss {fmt(lo['loss'], '.2e')}; ADMM (γ {fmt(ad['gamma'])}) "
                f"{fmt(ad['nnz_per_agent'])} nnz/agent, loss {fmt(ad['loss'], '.2e')}; "
                f"decentralization {c['local_s']:.3g} s against {c['admm_s']:.3g} s"
            )
    chk = checks(rows)
    print()
    for c in chk:
        state = {True: "met", False: "NOT met", None: "not run"}[c["met"]]
        v = c["value"]
        shown = "" if v is None or isinstance(v, bool) else f" ({v:.3g})"
        print(f"target {c['target']}{shown}: {state}")
    print(
        f"\n{threads_s} rayon threads in the cases, BLAS 1; T = 240; peak MB = ru_maxrss of the "
        f"case's process; {wall:.0f} s in all."
    )

    plot_path = None
    if not args.no_plot and any(ok(r) for r in rows):
        plot_path = args.plot.resolve()
        plot(rows, plot_path, threads_s)
        print(f"figure: {plot_path}", file=sys.stderr)

    if args.json:
        meta = run_meta(
            repeat=1,
            rayon_threads=threads[0] if len(threads) == 1 else threads,
            scenario=f"star_formation (N <= {STAR_MAX_N}), ring_formation (N > {STAR_MAX_N})",
            T=240,
            dt=10.0,
            seed=args.seed,
            sizes=sorted(set(args.sizes)),
            admm_sizes=admm_sizes,
            hops=sorted(set(args.hops) | {0}, reverse=True),
            threads_option=args.threads,
            formation_error="OSPA c = 10 m, p = 2, final positions of the flown closed loop",
            loss_floor=LOSS_FLOOR,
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
                    comparison=comp,
                    targets=dict(
                        N=TARGET_N,
                        total_s=TARGET_TOTAL_S,
                        peak_mb=TARGET_PEAK_MB,
                        formation_cm=TARGET_FORMATION_CM,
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
