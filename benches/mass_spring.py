"""Lin, Fardad & Jovanović's mass–spring example (IEEE TAC 2013, Sec. VI-A) with rfswarm.sparse_lqr.

    python benches/mass_spring.py [--out out/mass_spring] [--N 50] [--num-gammas 50] [--method newton]

N unit masses connected by unit springs, continuous time: ``A = [[0, I], [−T, 0]]`` with ``T``
tridiagonal (2 on the diagonal, −1 off it), ``B1 = B2 = [0; I]``, ``Q = I``, ``R = 10 I``; weighted
ℓ1 by ``--method`` (proximal Newton by default, or ADMM with ρ = 100), at most 100 iterations
per γ, γ log-spaced from 1e-4 to 1e-1, every gain polished on its pattern. Prints the table and
saves ``<out>.png`` — sparsity ``nnz(F)/nnz(F_c)`` and performance loss ``(J − J_c)/J_c`` in
percent against γ, their trade-off, and the sparsity patterns of three gains, as in Lin et al.'s
figures — and ``<out>.csv``.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import rfswarm  # noqa: E402


def mass_spring(N):
    T = 2 * np.eye(N) - np.eye(N, k=1) - np.eye(N, k=-1)
    A = np.block([[np.zeros((N, N)), np.eye(N)], [-T, np.zeros((N, N))]])
    B = np.vstack([np.zeros((N, N)), np.eye(N)])
    return A, B, np.eye(2 * N), 10 * np.eye(N)


def plot(path, N, out_png):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gam = np.array([g.gamma for g in path])
    card = 100 * np.array([g.nnz for g in path]) / np.count_nonzero(path.F_c)
    loss = 100 * np.array([g.loss for g in path])
    fig = plt.figure(figsize=(13, 7.5))
    gs = fig.add_gridspec(2, 3, height_ratios=[1, 1.1])
    ax = fig.add_subplot(gs[0, 0])
    ax.semilogx(gam, card, "o-", ms=3)
    ax.set(xlabel="γ", ylabel="card(F) / card(F_c)  (%)", title="sparsity")
    ax.grid(True, which="both", alpha=0.3)
    ax = fig.add_subplot(gs[0, 1])
    ax.semilogx(gam, loss, "o-", ms=3, color="C3")
    ax.set(xlabel="γ", ylabel="(J − J_c) / J_c  (%)", title="performance loss")
    ax.grid(True, which="both", alpha=0.3)
    ax = fig.add_subplot(gs[0, 2])
    ax.plot(card, loss, "o-", ms=3, color="C2")
    ax.set(xlabel="card(F) / card(F_c)  (%)", ylabel="(J − J_c) / J_c  (%)", title="trade-off")
    ax.invert_xaxis()
    ax.grid(True, alpha=0.3)
    picks = sorted({0, len(path) // 2, len(path) - 1})
    for k, i in enumerate(picks):
        g = path.gains[i]
        ax = fig.add_subplot(gs[1, k])
        ax.spy(np.asarray(g.F), markersize=2)
        ax.axvline(N - 0.5, color="0.6", lw=0.8)
        ax.set_title(f"γ = {g.gamma:.2e}: nnz {g.nnz}, loss {100 * g.loss:.2f}%", fontsize=9)
        ax.set_xlabel("[positions | velocities]")
    fig.suptitle(
        f"Mass–spring system, N = {N}: sparsity-promoting LQR (weighted ℓ1, {path.method})"
    )
    fig.tight_layout()
    fig.savefig(out_png, dpi=130)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--out", type=Path, default=Path("out/mass_spring"), help="output path without suffix"
    )
    ap.add_argument("--N", type=int, default=50, help="number of masses")
    ap.add_argument("--num-gammas", type=int, default=50)
    ap.add_argument("--gamma-min", type=float, default=1e-4)
    ap.add_argument("--gamma-max", type=float, default=1e-1)
    ap.add_argument("--no-plot", action="store_true")
    ap.add_argument("--method", choices=["newton", "admm"], default="newton")
    args = ap.parse_args(argv)

    A, B, Q, R = mass_spring(args.N)
    gammas = np.logspace(np.log10(args.gamma_min), np.log10(args.gamma_max), args.num_gammas)
    t0 = time.perf_counter()
    path = rfswarm.sparse_lqr(
        A, B, Q, R, gammas, B2=B, time="continuous", penalty="weighted_l1", rho=100.0,
        max_iter=100, method=args.method,
    )  # fmt: skip
    elapsed = time.perf_counter() - t0

    nnz_c = np.count_nonzero(path.F_c)
    print(
        f"mass–spring N = {args.N}: {2 * args.N} states, J_c = {path.J_c:.6g}, nnz(F_c) = {nnz_c}; "
        f"{len(gammas)} γ values in {elapsed:.1f} s ({args.method})"
    )
    header = [
        "gamma",
        "nnz",
        "card_percent",
        "J",
        "loss_percent",
        "iterations",
        "converged",
        "stability_margin",
        "polish_gradient",
    ]
    print(
        f"{'γ':>10s} {'nnz':>6s} {'card %':>7s} {'J':>12s} {'loss %':>8s} {'iter':>5s} {'conv':>5s} "
        f"{'margin':>9s} {'‖Π∇J‖':>9s}"
    )
    rows = []
    for g in path:
        row = [
            g.gamma,
            g.nnz,
            100 * g.nnz / nnz_c,
            g.J,
            100 * g.loss,
            g.iterations,
            g.converged,
            g.stability_margin,
            g.polish_gradient,
        ]
        rows.append(row)
        print(
            f"{g.gamma:10.3e} {g.nnz:6d} {row[2]:7.2f} {g.J:12.6f} {row[4]:8.3f} {g.iterations:5d} "
            f"{str(g.converged):>5s} {g.stability_margin:9.2e} {g.polish_gradient:9.1e}"
        )

    args.out.parent.mkdir(parents=True, exist_ok=True)
    csv_path = args.out.with_suffix(".csv")
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    print(f"wrote {csv_path}")
    if not args.no_plot:
        png = args.out.with_suffix(".png")
        plot(path, args.N, png)
        print(f"wrote {png}")


if __name__ == "__main__":
    main()
