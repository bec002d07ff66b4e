"""Figures of the reproduction (matplotlib, imported lazily)."""

from __future__ import annotations


import numpy as np

from .mixture import GaussianMixture


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def trajectory_snapshots(problem, X, path, title="", minutes=(0, 15, 30, 40)):
    """Snapshots of the swarm intensity (x–y marginal contours), agents and desired points."""
    plt = _plt()
    N, nx = problem.n_agents, problem.nx
    fig, axes = plt.subplots(1, len(minutes), figsize=(4 * len(minutes), 4), sharex=True, sharey=True)
    lim = 1.3 * max(np.abs(problem.desired[0].means[:, :2]).max(), 1.0)
    gx, gy = np.meshgrid(np.linspace(-lim, lim, 120), np.linspace(-lim, lim, 120))
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    for ax, mnt in zip(axes, minutes):
        k = min(int(round(mnt * 60 / problem.dt)), problem.horizon)
        f = GaussianMixture(problem.initial.weights, X[k].reshape(N, nx), problem.initial.covs).marginal([0, 1])
        ax.contour(gx, gy, f.evaluate(pts).reshape(gx.shape), levels=6, linewidths=0.7)
        xs = X[k].reshape(N, nx)
        ax.plot(xs[:, 0], xs[:, 1], ".", color="C0", ms=5)
        d = problem.desired[k].means
        ax.plot(d[:, 0], d[:, 1], "kx", ms=7)
        ax.set_title(f"time = {mnt} min")
        ax.set_xlabel("x (m)")
        ax.set_aspect("equal")
    axes[0].set_ylabel("y (m)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def spy(F, path, title=""):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.4))
    ax.spy(F, markersize=1.5)
    ax.set_title(f"{title} nz = {int(np.count_nonzero(F))}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def information_graph(positions_xy, pattern, path, title=""):
    """Agents at their positions; an arrow j → i for each non-zero block (i, j), i ≠ j."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    N = pattern.shape[0]
    for i in range(N):
        for j in range(N):
            if i != j and pattern[i, j]:
                ax.plot([positions_xy[j, 0], positions_xy[i, 0]], [positions_xy[j, 1], positions_xy[i, 1]],
                        "-", color="0.6", lw=0.6)
    ax.plot(positions_xy[:, 0], positions_xy[:, 1], "o", color="C3")
    ax.set_title(f"{title} ({int((pattern & ~np.eye(N, dtype=bool)).sum())} links)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def nnz_loss(ratios, losses, path, named=None):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.6))
    r = np.asarray(ratios) * 100
    l = np.maximum(np.asarray(losses) * 100, 1e-14)
    ax.semilogy(r, l, "o-", ms=3)
    for name, (rr, ll) in (named or {}).items():
        ax.semilogy([rr * 100], [max(ll * 100, 1e-14)], "s", label=name)
    ax.set_xlabel("nnz(F) / nnz(F_c)  (%)")
    ax.set_ylabel("(J − J_c) / J_c  (%)")
    ax.grid(True, which="both", alpha=0.3)
    if named:
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
