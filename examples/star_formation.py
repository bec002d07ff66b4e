"""RFS control of the paper's rotating star by iLQR, with trajectory snapshots.

    python examples/star_formation.py [--agents 12] [--out out/star_formation.png] [--u-max 3e-4]

Builds ``rfswarm.scenarios.star_formation`` (12 agents birthed in [−1, 1]³ m about the chief, a 12-point
star rotating at the orbital rate, 40 min), solves the centralized RFS problem (L2² + α·quadratic) with
iLQR in the Rust core, flies the time-varying policy on the agents, and saves snapshots at 0, 15, 30
and 40 min with the intensity contours and the desired points. Prints the final formation error (OSPA).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import rfswarm
from rfswarm import plots, scenarios


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=12)
    ap.add_argument("--duration", type=float, default=2400.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--u-max", type=float, default=None, help="per-axis thrust bound (m/s²)")
    ap.add_argument("--out", default="out/star_formation.png")
    args = ap.parse_args(argv)

    problem = scenarios.star_formation(n_agents=args.agents, duration=args.duration, seed=args.seed)
    t0 = time.perf_counter()
    sol = rfswarm.rfs_ilqr(problem, u_max=args.u_max)
    elapsed = time.perf_counter() - t0
    X, U = rfswarm.simulate_policy(problem, sol)
    N = problem.n_agents
    final = X[-1].reshape(N, problem.nx)[:, :3]
    err = rfswarm.ospa(final, problem.desired_means(problem.horizon)[:, :3], c=10.0, p=2.0)["ospa"]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    minutes = [m for m in (0, 15, 30, 40) if m * 60 <= args.duration]
    plots.trajectory_snapshots(
        problem, X, out, title=f"RFS control by iLQR, {N} agents", minutes=minutes
    )
    print(
        f"iLQR: {sol.iterations} iterations, converged={sol.converged}, {elapsed:.1f} s; "
        f"cost {sol.cost_history[0]:.4g} -> {sol.cost:.4g}; final OSPA to the formation {err:.4f} m; "
        f"max |u| {abs(U).max():.3e} m/s²; figure {out}"
    )
    return {
        "converged": sol.converged,
        "ospa": err,
        "figure": str(out),
        "max_u": float(abs(U).max()),
    }


if __name__ == "__main__":
    main()
