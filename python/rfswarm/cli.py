"""Command line: ``rfswarm reproduce`` — the paper's three cases, table, summary.json and figures."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


PAPER = {"localized": {"nnz_ratio": 0.302, "loss": 6e-10}, "decentralized": {"nnz_ratio": 0.028, "loss": 0.004}}


def _reproduce(args) -> int:
    from . import plots
    from .pipeline import block_pattern, decentralize
    from .scenarios import star_formation

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    log = lambda s: print(f"[{time.perf_counter() - t0:7.1f}s] {s}", flush=True)
    problem = star_formation(n_agents=args.agents, seed=args.seed, dt=args.dt, duration=args.duration)
    log(f"star formation: {problem.n_agents} agents, dt = {problem.dt} s, {problem.horizon} steps")
    sol = decentralize(problem, design_point=args.design_point, seed=args.seed, progress=log)
    named = sol.named_cases()
    rows = []
    summary = {"cases": {}, "path": [c.as_dict() for c in sol.cases], "settings": {
        "agents": problem.n_agents, "seed": args.seed, "dt": problem.dt, "duration": args.duration,
        "design_point": sol.design_point, "alpha": problem.alpha, "R": problem.R.tolist(),
        "covariance": problem.covariance, "sigma": problem.meta}, "ilqr": {
        "iterations": sol.ilqr.iterations, "converged": sol.ilqr.converged, "cost": sol.ilqr.cost},
        "quadratization": {"hessian_min_eigenvalue": sol.hessian_min_eigenvalue,
                           "hessian_projected": sol.hessian_projected,
                           "dlqr_vs_ilqr_gain_rel_diff": sol.dlqr_gain_mismatch},
        "J_c": sol.path.J_c, "timings_s": sol.timings}
    for name, c in named.items():
        if c is None:
            summary["cases"][name] = None
            rows.append((name, None))
            continue
        summary["cases"][name] = c.as_dict()
        rows.append((name, c))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    print()
    print(f"{'case':<14}{'gamma':>11}{'nnz':>7}{'nnz ratio':>11}{'loss':>11}{'links':>7}{'margin':>9}"
          f"{'form.err m':>12}{'dv m/s':>9}   paper (nnz, loss)")
    for name, c in rows:
        p = PAPER.get(name)
        ref = f"{p['nnz_ratio']:.1%}, {p['loss']:.1e}" if p else "100%, 0"
        if c is None:
            print(f"{name:<14}{'(none found on this γ path)':>60}   {ref}")
            continue
        print(f"{name:<14}{c.gamma:>11.3g}{c.nnz:>7d}{c.nnz_ratio:>11.1%}{c.loss:>11.2e}{c.links:>7d}"
              f"{c.stability_margin:>9.4f}{c.formation_error:>12.3f}{c.delta_v_total:>9.4f}   {ref}")
    if not args.no_plots:
        log("figures ...")
        N, nx, nu = problem.n_agents, problem.nx, problem.nu
        for name, c in named.items():
            if c is None or c.closed_loop is None:
                continue
            plots.trajectory_snapshots(problem, c.closed_loop.X, out / f"trajectory_{name}.png", title=name)
            plots.spy(c.F, out / f"spy_{name}.png", title=name)
            pos = c.closed_loop.X[-1].reshape(N, nx)[:, :2]
            plots.information_graph(pos, block_pattern(c.F, nu, nx), out / f"graph_{name}.png", title=name)
        plots.nnz_loss([c.nnz_ratio for c in sol.cases[1:]], [c.loss for c in sol.cases[1:]], out / "nnz_loss.png",
                       {k: (v.nnz_ratio, v.loss) for k, v in named.items() if v is not None and k != "centralized"})
    log(f"done: {out / 'summary.json'}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="rfswarm", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("reproduce", help="the paper's 12-agent rotating star: centralized, localized, decentralized")
    r.add_argument("--out", default="out/reproduce", help="output directory (default out/reproduce)")
    r.add_argument("--agents", type=int, default=12)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--dt", type=float, default=10.0, help="step (s)")
    r.add_argument("--duration", type=float, default=2400.0, help="horizon (s), default 40 min")
    r.add_argument("--design-point", default="formation", choices=["formation", "initial"])
    r.add_argument("--no-plots", action="store_true")
    args = ap.parse_args(argv)
    if args.cmd == "reproduce":
        return _reproduce(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
