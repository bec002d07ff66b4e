"""Command line: ``rfswarm reproduce`` — the paper's three cases, table, summary.json and figures;
``rfswarm closed-loop`` — the closed loop with failures, newcomers and clutter (one run, or a Monte
Carlo over seeds), table, summary.json and figures."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

PAPER = {
    "localized": {"nnz_ratio": 0.302, "loss": 6e-10},
    "decentralized": {"nnz_ratio": 0.028, "loss": 0.004},
}


def _reproduce(args) -> int:
    from . import plots
    from .pipeline import block_pattern, decentralize
    from .scenarios import star_formation

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def log(s):
        print(f"[{time.perf_counter() - t0:7.1f}s] {s}", flush=True)

    problem = star_formation(
        n_agents=args.agents, seed=args.seed, dt=args.dt, duration=args.duration
    )
    log(f"star formation: {problem.n_agents} agents, dt = {problem.dt} s, {problem.horizon} steps")
    sol = decentralize(
        problem,
        design_point=args.design_point,
        seed=args.seed,
        progress=log,
        ilqr_max_iter=args.ilqr_max_iter,
    )
    named = sol.named_cases()
    rows = []
    summary = {
        "cases": {},
        "path": [c.as_dict() for c in sol.cases],
        "settings": {
            "agents": problem.n_agents,
            "seed": args.seed,
            "dt": problem.dt,
            "duration": args.duration,
            "design_point": sol.design_point,
            "alpha": problem.alpha,
            "R": problem.R.tolist(),
            "covariance": problem.covariance,
            "sigma": problem.meta,
        },
        "ilqr": {
            "iterations": sol.ilqr.iterations,
            "converged": sol.ilqr.converged,
            "cost": sol.ilqr.cost,
        },
        "quadratization": {
            "hessian_min_eigenvalue": sol.hessian_min_eigenvalue,
            "hessian_projected": sol.hessian_projected,
            "dlqr_vs_ilqr_gain_rel_diff": sol.dlqr_gain_mismatch,
        },
        "J_c": sol.path.J_c,
        "timings_s": sol.timings,
    }
    for name, c in named.items():
        if c is None:
            summary["cases"][name] = None
            rows.append((name, None))
            continue
        summary["cases"][name] = c.as_dict()
        rows.append((name, c))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    print()
    print(
        f"{'case':<14}{'gamma':>11}{'nnz':>7}{'nnz ratio':>11}{'loss':>11}{'links':>7}{'margin':>9}"
        f"{'form.err m':>12}{'dv m/s':>9}   paper (nnz, loss)"
    )
    for name, c in rows:
        p = PAPER.get(name)
        ref = f"{p['nnz_ratio']:.1%}, {p['loss']:.1e}" if p else "100%, 0"
        if c is None:
            print(f"{name:<14}{'(none found on this γ path)':>60}   {ref}")
            continue
        print(
            f"{name:<14}{c.gamma:>11.3g}{c.nnz:>7d}{c.nnz_ratio:>11.1%}{c.loss:>11.2e}{c.links:>7d}"
            f"{c.stability_margin:>9.4f}{c.formation_error:>12.3f}{c.delta_v_total:>9.4f}   {ref}"
        )
    if not args.no_plots:
        log("figures ...")
        N, nx, nu = problem.n_agents, problem.nx, problem.nu
        for name, c in named.items():
            if c is None or c.closed_loop is None:
                continue
            plots.trajectory_snapshots(
                problem, c.closed_loop.X, out / f"trajectory_{name}.png", title=name
            )
            plots.spy(c.F, out / f"spy_{name}.png", title=name)
            pos = c.closed_loop.X[-1].reshape(N, nx)[:, :2]
            plots.information_graph(
                pos, block_pattern(c.F, nu, nx), out / f"graph_{name}.png", title=name
            )
        plots.nnz_loss(
            [c.nnz_ratio for c in sol.cases[1:]],
            [c.loss for c in sol.cases[1:]],
            out / "nnz_loss.png",
            {
                k: (v.nnz_ratio, v.loss)
                for k, v in named.items()
                if v is not None and k != "centralized"
            },
        )
    log(f"done: {out / 'summary.json'}")
    return 0


def _times(values):
    """``--death-times 800 1600`` or ``--death-times 800,1600``; no value: no scheduled event."""
    out = []
    for v in values:
        out += [float(x) for x in str(v).replace(",", " ").split()]
    return tuple(out)


def _closed_loop(args) -> int:
    from dataclasses import replace

    import numpy as np

    from . import plots
    from .closed_loop import CONTROLS, ClosedLoopConfig, initial_solution, simulate

    if args.runs < 1:
        print("rfswarm closed-loop: --runs must be >= 1", file=sys.stderr)
        return 2
    over = {
        k: v
        for k, v in {
            "n_agents": args.agents,
            "dt": args.dt,
            "duration": args.duration,
            "death_rate": args.death_rate,
            "birth_rate": args.birth_rate,
            "clutter_rate": args.clutter_rate,
            "p_detection": args.p_detection,
            "death_times": None if args.death_times is None else _times(args.death_times),
            "birth_times": None if args.birth_times is None else _times(args.birth_times),
        }.items()
        if v is not None
    }
    cfg = replace(ClosedLoopConfig(), **over)
    controls = CONTROLS if args.control == "all" else (args.control,)
    primary = "decentralized" if args.control == "all" else args.control
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def log(s):
        print(f"[{time.perf_counter() - t0:7.1f}s] {s}", flush=True)

    log(
        f"closed loop: {cfg.n_agents} agents, dt = {cfg.dt} s, {cfg.steps} steps, deaths at {list(cfg.death_times)} s"
        f" (+ rate {cfg.death_rate}/s), births at {list(cfg.birth_times)} s (+ rate {cfg.birth_rate}/s), "
        f"p_d = {cfg.p_detection}, clutter {cfg.clutter_rate}/scan, seed {args.seed}"
    )
    sol0 = initial_solution(cfg, args.seed)
    log(f"k = 0 plan: iLQR {sol0.iterations} iterations (shared by the controls)")
    results = {}
    for c in controls:
        results[c] = simulate(
            cfg,
            control=c,
            seed=args.seed,
            initial_solution=sol0,
            progress=lambda s, c=c: log(f"{c}: {s}"),
        )
        log(f"{c}: done in {results[c].wall_time:.1f} s")
    sums = {c: r.summary() for c, r in results.items()}
    p = sums[primary]
    summary = {
        "primary_control": primary,
        "seed": args.seed,
        "t": p["t"],
        "cardinality_true": p["cardinality_true"],
        "cardinality_estimated": p["cardinality_estimated"],
        "n_extracted": p["n_extracted"],
        "ospa_formation": p["ospa_formation"],
        "ospa_estimate": p["ospa_estimate"],
        "delta_v": p["delta_v"],
        "events": p["events"],
        "controls": sums,
        "config": cfg.to_dict(),
    }
    mc = None
    if args.runs > 1:
        import signal

        from .montecarlo import monte_carlo

        def _term(signum, frame):  # `kill` of this process: stop the worker processes too
            raise SystemExit(128 + signum)

        try:
            old_term = signal.signal(signal.SIGTERM, _term)
        except ValueError:  # not the main thread
            old_term = None
        try:
            mc = monte_carlo(
                cfg,
                seeds=range(args.seed, args.seed + args.runs),
                controls=controls,
                workers=args.workers,
                scheduler=args.scheduler,
                progress=log,
            )
        finally:
            if old_term is not None:
                signal.signal(signal.SIGTERM, old_term)
        summary["monte_carlo"] = mc.to_dict()
    summary["wall_time_s"] = time.perf_counter() - t0
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    print()
    print(
        f"seed {args.seed}: "
        + (
            ", ".join(f"{e['event']} of agent {e['agent']} at {e['t']:.0f} s" for e in p["events"])
            or "no events"
        )
    )
    print(
        f"{'control':<14}{'final OSPA m':>13}{'mean OSPA m':>13}{'est. OSPA m':>13}{'total dv m/s':>14}{'plans':>7}"
    )
    for c, s in sums.items():
        print(
            f"{c:<14}{s['ospa_formation_final']:>13.4f}{s['ospa_formation_mean']:>13.4f}"
            f"{s['ospa_estimate_mean']:>13.4f}{s['delta_v_total']:>14.4f}{len(s['plans']):>7d}"
        )
    if mc is not None:
        print()
        print(
            f"Monte Carlo, {args.runs} runs (seeds {args.seed}..{args.seed + args.runs - 1}): mean ± std (median)"
        )
        print(
            f"{'control':<14}{'final OSPA m':>26}{'mean OSPA m':>26}{'est. OSPA m':>26}{'total dv m/s':>26}"
        )
        for c in controls:
            m = mc.metrics[c]
            cells = "".join(
                f"{m[k]['mean']:.4g} ± {m[k]['std']:.2g} ({m[k]['median']:.4g})".rjust(26)
                for k in (
                    "ospa_formation_final",
                    "ospa_formation_mean",
                    "ospa_estimate_mean",
                    "delta_v_total",
                )
            )
            print(f"{c:<14}{cells}")
    if not args.no_plots:
        log("figures ...")
        t = np.asarray(p["t"])
        plots.closed_loop_ospa(
            t,
            {c: s["ospa_formation"] for c, s in sums.items()},
            {c: s["ospa_estimate"] for c, s in sums.items()},
            out / "ospa.png",
            p["events"],
        )
        plots.closed_loop_cardinality(
            t,
            p["cardinality_true"],
            {c: s["cardinality_estimated"] for c, s in sums.items()},
            out / "cardinality.png",
            p["events"],
            n_extracted=p["n_extracted"],
        )
        for c, r in results.items():
            plots.closed_loop_snapshots(
                r, out / f"trajectory_{c}.png", title=f"{c}, seed {args.seed}"
            )
        plots.delta_v_per_agent(
            {c: s["delta_v"] for c, s in sums.items()}, out / "delta_v.png", p["events"]
        )
        if mc is not None:
            plots.mc_ospa_band(mc.series, out / "mc_ospa.png", p["events"], n_runs=len(mc.runs))
            plots.mc_boxplots(mc.runs, mc.controls, out / "mc_box.png")
    log(f"done: {out / 'summary.json'}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="rfswarm", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser(
        "reproduce",
        help="the paper's 12-agent rotating star: centralized, localized, decentralized",
    )
    r.add_argument(
        "--out", default="out/reproduce", help="output directory (default out/reproduce)"
    )
    r.add_argument("--agents", type=int, default=12)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--dt", type=float, default=10.0, help="step (s)")
    r.add_argument("--duration", type=float, default=2400.0, help="horizon (s), default 40 min")
    r.add_argument("--design-point", default="formation", choices=["formation", "initial"])
    r.add_argument(
        "--ilqr-max-iter",
        type=int,
        default=100,
        help="iLQR iteration cap (default 100; larger swarms converge more slowly)",
    )
    r.add_argument("--no-plots", action="store_true")
    c = sub.add_parser(
        "closed-loop",
        help="sensor → GM-PHD observer → RFS planner → agents, with failures, newcomers "
        "and clutter; --runs N for a Monte Carlo over seeds",
    )
    c.add_argument(
        "--out", default="out/closed-loop", help="output directory (default out/closed-loop)"
    )
    c.add_argument("--agents", type=int, default=None, help="initial number of agents (default 12)")
    c.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the single run; the Monte Carlo uses seed..seed+runs-1",
    )
    c.add_argument("--dt", type=float, default=None, help="step (s), default 10")
    c.add_argument(
        "--duration", type=float, default=None, help="length of the run (s), default 2400"
    )
    c.add_argument(
        "--control", default="all", choices=["all", "centralized", "localized", "decentralized"]
    )
    c.add_argument(
        "--death-times",
        nargs="*",
        default=None,
        metavar="T",
        help="scheduled failures (s), e.g. 800 or 800,1600; no value: none (default 800)",
    )
    c.add_argument(
        "--birth-times",
        nargs="*",
        default=None,
        metavar="T",
        help="scheduled newcomers (s); no value: none (default 1400)",
    )
    c.add_argument(
        "--death-rate",
        type=float,
        default=None,
        help="Poisson failure rate of the swarm (1/s), default 0",
    )
    c.add_argument(
        "--birth-rate", type=float, default=None, help="Poisson newcomer rate (1/s), default 0"
    )
    c.add_argument(
        "--clutter-rate", type=float, default=None, help="clutter returns per scan (default 2)"
    )
    c.add_argument(
        "--p-detection", type=float, default=None, help="detection probability (default 0.98)"
    )
    c.add_argument("--runs", type=int, default=1, help="Monte Carlo runs (default 1: a single run)")
    c.add_argument(
        "--workers",
        type=int,
        default=None,
        help="Monte Carlo processes (default: the number of cores; 0: serial in this process)",
    )
    c.add_argument(
        "--scheduler",
        default=None,
        help="run the Monte Carlo on Dask: 'local' (a LocalCluster) or a scheduler address",
    )
    c.add_argument("--no-plots", action="store_true")
    args = ap.parse_args(argv)
    if args.cmd == "reproduce":
        return _reproduce(args)
    if args.cmd == "closed-loop":
        return _closed_loop(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
