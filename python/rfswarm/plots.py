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
    """Snapshots of the swarm intensity (x–y marginal contours), agents (dots) and desired points
    (crosses); marker sizes shrink with the number of agents so that 1000 stay legible."""
    plt = _plt()
    N, nx = problem.n_agents, problem.nx
    fig, axes = plt.subplots(
        1, len(minutes), figsize=(4 * len(minutes), 4.3), sharex=True, sharey=True
    )
    ext = max(
        np.abs(problem.desired[0].means[:, :2]).max(), np.abs(X[0].reshape(N, nx)[:, :2]).max()
    )
    lim = 1.15 * max(ext, 1.0)
    grid = 120 if N <= 100 else 240
    gx, gy = np.meshgrid(np.linspace(-lim, lim, grid), np.linspace(-lim, lim, grid))
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    ms_agent, ms_goal = (5, 7) if N <= 50 else (1.2, 2.5)
    for ax, mnt in zip(axes, minutes):
        k = min(int(round(mnt * 60 / problem.dt)), problem.horizon)
        f = GaussianMixture(
            problem.initial.weights, X[k].reshape(N, nx), problem.covariances_at(k)
        ).marginal([0, 1])
        ax.contour(gx, gy, f.evaluate(pts).reshape(gx.shape), levels=6, linewidths=0.6)
        xs = X[k].reshape(N, nx)
        d = problem.desired[k].means
        ax.plot(d[:, 0], d[:, 1], "x", color="k", ms=ms_goal, mew=0.8, label="desired")
        ax.plot(xs[:, 0], xs[:, 1], ".", color="C3", ms=ms_agent, label="agents")
        ax.set_title(f"time = {mnt} min")
        ax.set_xlabel("x (m)")
        ax.set_aspect("equal")
    axes[0].set_ylabel("y (m)")
    axes[0].plot([], [], "-", color="C0", lw=0.8, label="intensity (contours)")
    axes[0].legend(loc="upper left", fontsize=7, framealpha=0.8)
    fig.suptitle(f"{title} ({N} agents)")
    fig.tight_layout()
    fig.savefig(path, dpi=110 if N <= 100 else 160)
    plt.close(fig)


def spy_sampled(F, nu, nx, path, title="", agents=40, start=0):
    """The gain's pattern on a window of ``agents`` consecutive agents (rows and columns of agents
    ``start .. start+agents−1``), with the agent block grid: legible at any swarm size."""
    plt = _plt()
    import scipy.sparse as sp

    F = sp.csr_array(F)
    n = F.shape[0] // nu
    a = min(agents, n)
    s0 = min(start, n - a)
    blk = F[s0 * nu : (s0 + a) * nu, s0 * nx : (s0 + a) * nx]
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    ax.spy(blk, markersize=1.0)
    for k in range(1, a):
        ax.axhline(k * nu - 0.5, color="0.85", lw=0.3)
        ax.axvline(k * nx - 0.5, color="0.85", lw=0.3)
    ax.set_xlabel(f"state of agent j (agents {s0}–{s0 + a - 1}, {nx} columns each)")
    ax.set_ylabel(f"control of agent i ({nu} rows each)")
    ax.set_title(f"{title}: agents {s0}–{s0 + a - 1} of {n}; nz in all = {int(F.count_nonzero())}")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _edges(F, nu, nx):
    from .localized import block_graph

    return block_graph(F, nu, nx)


def information_graph_sparse(positions_xy, F, nu, nx, path, title=""):
    """Agents at their positions and one segment per directed link j → i (agent i reads agent
    j's state), drawn at once (a LineCollection) so that thousands of links stay fast."""
    plt = _plt()
    from matplotlib.collections import LineCollection

    e = _edges(F, nu, nx)
    fig, ax = plt.subplots(figsize=(6, 6))
    segs = np.stack([positions_xy[e[:, 1]], positions_xy[e[:, 0]]], axis=1) if len(e) else []
    ax.add_collection(LineCollection(segs, colors="0.55", linewidths=0.3, label="link j → i"))
    n = len(positions_xy)
    ax.plot(positions_xy[:, 0], positions_xy[:, 1], "o", color="C3", ms=1.5 if n > 100 else 4)
    ax.set_title(f"{title} ({len(e)} directed links, {n} agents)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.autoscale_view()
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def degree_histogram(F, nu, nx, path, title=""):
    """How many other agents each agent reads (in-degree of the information graph)."""
    plt = _plt()
    e = _edges(F, nu, nx)
    n = F.shape[0] // nu
    deg = np.bincount(e[:, 0], minlength=n) if len(e) else np.zeros(n, dtype=int)
    fig, ax = plt.subplots(figsize=(5, 3.4))
    ax.hist(deg, bins=np.arange(deg.max() + 2) - 0.5, color="C0", edgecolor="white")
    ax.set_xlabel("agents read by one agent (in-degree)")
    ax.set_ylabel("agents")
    ax.set_title(f"{title}: mean {deg.mean():.1f}, max {deg.max()}")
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
                ax.plot(
                    [positions_xy[j, 0], positions_xy[i, 0]],
                    [positions_xy[j, 1], positions_xy[i, 1]],
                    "-",
                    color="0.6",
                    lw=0.6,
                )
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
    loss = np.maximum(np.asarray(losses) * 100, 1e-14)
    ax.semilogy(r, loss, "o-", ms=3)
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


# --- closed loop (``rfswarm closed-loop``) -------------------------------------------------------

_EVENT_STYLE = {"death": ("C3", "agent fails"), "birth": ("C2", "agent joins")}


def _events(ax, events):
    """Vertical dashed lines at the deaths (red) and births (green); one legend entry per kind."""
    seen = set()
    for e in events or []:
        color, label = _EVENT_STYLE.get(e["event"], ("0.5", e["event"]))
        ax.axvline(
            e["t"],
            color=color,
            ls="--",
            lw=0.9,
            alpha=0.8,
            label=None if e["event"] in seen else label,
        )
        seen.add(e["event"])


def closed_loop_ospa(t, ospa_formation, ospa_estimate, path, events=(), floor=1e-4):
    """OSPA (p = 2) of the true agents to the desired formation (top, c = 10 m) and of the observer's
    estimate to the true agents (bottom, c = 5 m) against time, one line per control
    (``{control: series}``), with the events."""
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for ax, data, lab in (
        (axes[0], ospa_formation, "OSPA to formation (m)"),
        (axes[1], ospa_estimate, "OSPA estimate vs truth (m)"),
    ):
        for i, (name, y) in enumerate(data.items()):
            ax.semilogy(
                t,
                np.maximum(np.asarray(y, float), floor),
                lw=1.2,
                ls=["-", "--", ":"][i % 3],
                label=name,
            )
        _events(ax, events)
        ax.set_ylabel(lab)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def closed_loop_cardinality(
    t, cardinality_true, cardinality_estimated, path, events=(), n_extracted=None
):
    """True number of agents, the observer's expected number Σw (``{control: series}``) and,
    optionally, the number of extracted states (the planner's N̂) against time."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    ax.step(t, cardinality_true, where="post", color="k", lw=2, label="true")
    for i, (name, y) in enumerate(cardinality_estimated.items()):
        ax.plot(t, y, lw=1, ls=["-", "--", ":"][i % 3], label=f"estimated Σw ({name})")
    if n_extracted is not None:
        ax.step(t, n_extracted, where="post", color="C4", lw=0.8, alpha=0.8, label="extracted (N̂)")
    _events(ax, events)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("number of agents")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _snapshot_steps(result):
    T = len(result.t) - 1
    deaths = [e["step"] for e in result.events if e["event"] == "death"]
    births = [e["step"] for e in result.events if e["event"] == "birth"]
    ks = [
        0,
        max(deaths[0] - 1, 0) if deaths else T // 3,
        (births[-1] + T) // 2 if births else 2 * T // 3,
        T,
    ]
    return sorted(set(min(max(k, 0), T) for k in ks))


def closed_loop_snapshots(result, path, steps=None, title=""):
    """x–y positions of the true agents (dots; newcomers as stars), the observer's extracted states
    (circles) and the desired formation of the plan in force (crosses) at a few steps (default: the
    start, just before the first failure, halfway from the last newcomer to the end, the end)."""
    plt = _plt()
    steps = _snapshot_steps(result) if steps is None else list(steps)
    born = {e["agent"] for e in result.events if e["event"] == "birth"}
    dying = {e["agent"] for e in result.events if e["event"] == "death"}
    fig, axes = plt.subplots(
        1, len(steps), figsize=(3.6 * len(steps), 4.2), sharex=True, sharey=True, squeeze=False
    )
    axes = axes[0]
    cfg = result.config
    lim = 1.25 * max(
        cfg.outer_radius, abs(cfg.deploy_point[1]) if len(cfg.deploy_point) > 1 else 0, 1.0
    )
    for ax, k in zip(axes, steps):
        plan = [p for p in result.plans if p.start <= k][-1]
        d = plan.desired_positions[min(k - plan.start, plan.horizon)]
        ax.plot(d[:, 0], d[:, 1], "kx", ms=7, label="desired")
        E = result.estimates[k]
        if E.shape[0]:
            ax.plot(E[:, 0], E[:, 1], "o", mfc="none", mec="C1", ms=8, label="estimated")
        pos = result.positions[k]
        for a, x in pos.items():
            mk, col = ("*", "C2") if a in born else (".", "C3" if a in dying else "C0")
            ax.plot(x[0], x[1], mk, color=col, ms=11 if mk == "*" else 8)
        ax.set_title(f"t = {result.t[k]:.0f} s: {len(pos)} agents, N̂ = {E.shape[0]}", fontsize=9)
        ax.set_xlabel("x radial (m)")
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.locator_params(nbins=5)
        ax.set_aspect("equal")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("y along-track (m)")
    axes[0].legend(fontsize=7, loc="upper left")
    fig.suptitle(
        f"{title}  (dots: agents; red: fails later; green stars: newcomers)".strip(), fontsize=10
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def delta_v_per_agent(delta_v, path, events=()):
    """Grouped bars of the Δv (m/s) of each agent, one bar per control (``{control: {id: dv}}``);
    agents that fail are marked †, newcomers +. Above 50 agents: a histogram per control."""
    plt = _plt()
    ids = sorted({int(a) for dv in delta_v.values() for a in dv})
    died = {int(e["agent"]) for e in events or [] if e["event"] == "death"}
    born = {int(e["agent"]) for e in events or [] if e["event"] == "birth"}
    names = list(delta_v)
    if len(ids) > 50:  # one bar per agent is unreadable: the distribution over agents instead
        fig, ax = plt.subplots(figsize=(6.5, 3.6))
        for name in names:
            v = np.array([float(x) for x in delta_v[name].values()])
            ax.hist(v, bins=40, histtype="step", lw=1.2, label=f"{name} (mean {v.mean():.3g})")
        ax.set_xlabel("Δv per agent (m/s)")
        ax.set_ylabel("agents")
        ax.set_title(f"{len(ids)} agents ({len(died)} fail, {len(born)} join)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return
    w = 0.8 / max(len(names), 1)
    fig, ax = plt.subplots(figsize=(max(6, 0.55 * len(ids) + 2), 3.6))
    x = np.arange(len(ids))
    for i, name in enumerate(names):
        dv = {int(a): float(v) for a, v in delta_v[name].items()}
        ax.bar(x + (i - (len(names) - 1) / 2) * w, [dv.get(a, 0.0) for a in ids], w, label=name)
    ax.set_xticks(x, [f"{a}{'†' if a in died else ''}{'+' if a in born else ''}" for a in ids])
    ax.set_xlabel("agent († fails, + joins)")
    ax.set_ylabel("Δv (m/s)")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def mc_ospa_band(series, path, events=(), n_runs=None, floor=1e-4):
    """Monte Carlo, per control (``{control: MonteCarloResult.series[control]}``): mean ± one standard
    deviation over runs of the formation OSPA (top, linear), its median with the 5–95 % band (middle,
    log scale, clipped at ``floor``; drawn when the series has percentiles) and the mean ± std of the
    cardinality error Σw − N (bottom)."""
    plt = _plt()
    pct = all("ospa_formation_median" in s for s in series.values())
    fig, axes = plt.subplots(3 if pct else 2, 1, figsize=(8, 8.4 if pct else 6), sharex=True)
    for i, (name, s) in enumerate(series.items()):
        t = np.asarray(s["t"])
        col = f"C{i}"
        for ax, key in ((axes[0], "ospa_formation"), (axes[-1], "cardinality_error")):
            m, sd = np.asarray(s[f"{key}_mean"]), np.asarray(s[f"{key}_std"])
            ax.plot(t, m, lw=1.2, color=col, ls=["-", "--", ":"][i % 3], label=name)
            ax.fill_between(t, m - sd, m + sd, color=col, alpha=0.12, lw=0)
        if pct:
            med = np.maximum(np.asarray(s["ospa_formation_median"]), floor)
            axes[1].semilogy(t, med, lw=1.2, color=col, ls=["-", "--", ":"][i % 3], label=name)
            axes[1].fill_between(
                t,
                np.maximum(s["ospa_formation_p05"], floor),
                np.maximum(s["ospa_formation_p95"], floor),
                color=col,
                alpha=0.12,
                lw=0,
            )
    for ax in axes:
        _events(ax, events)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("OSPA to formation (m)\nmean ± std")
    if pct:
        axes[1].set_ylabel("OSPA to formation (m)\nmedian, 5–95 %")
    axes[-1].set_ylabel("Σw − true count\nmean ± std")
    axes[-1].set_xlabel("time (s)")
    axes[0].legend(fontsize=8)
    axes[0].set_title(f"{n_runs} runs" if n_runs else "", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def mc_boxplots(runs, controls, path):
    """Monte Carlo: box plots over runs of the total Δv and of the final formation OSPA (log
    scale) per control; ``runs``: the per-run records of :class:`rfswarm.montecarlo.MonteCarloResult`."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    dv = [[r["controls"][c]["delta_v_total"] for r in runs] for c in controls]
    fo = [[max(r["controls"][c]["ospa_formation_final"], 1e-6) for r in runs] for c in controls]
    axes[0].boxplot(dv)
    axes[0].set_ylabel("total Δv (m/s)")
    axes[1].boxplot(fo)
    axes[1].set_yscale("log")
    axes[1].set_ylabel("final OSPA to formation (m)")
    for ax in axes:
        ax.set_xticks(range(1, len(controls) + 1), list(controls))
        ax.grid(True, axis="y", which="both", alpha=0.3)
    fig.suptitle(f"{len(runs)} runs", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def observer_comparison(series, path, events=(), n_runs=None, title=""):
    """The observers side by side (``{observer: series}``, one control): the OSPA (c = 5 m) of the
    estimate to the true agents against time (top; with a Monte Carlo's series the mean over runs
    and the band between the per-step 5th and 95th percentiles) and the mean |N − N̂| of the
    extracted count (bottom). A series is :attr:`rfswarm.montecarlo.MonteCarloResult.series` of a
    control, or one run's ``{"t", "ospa_estimate_mean", "count_error_mean"}``."""
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i, (name, s) in enumerate(series.items()):
        t = np.asarray(s["t"])
        col, ls = f"C{i}", ["-", "--", ":"][i % 3]
        axes[0].plot(t, s["ospa_estimate_mean"], lw=1.2, color=col, ls=ls, label=name)
        if "ospa_estimate_p95" in s:
            axes[0].fill_between(
                t, s["ospa_estimate_p05"], s["ospa_estimate_p95"], color=col, alpha=0.15, lw=0
            )
        axes[1].plot(t, s["count_error_mean"], lw=1.2, color=col, ls=ls, label=name)
    for ax in axes:
        _events(ax, events)
        ax.grid(True, alpha=0.3)
    band = any("ospa_estimate_p95" in s for s in series.values())
    axes[0].set_ylabel(
        "OSPA estimate vs truth (m)\n" + ("mean, 5–95 % band" if band else "one run")
    )
    axes[1].set_ylabel("|N − N̂|" + (", mean over runs" if n_runs else ""))
    axes[1].set_xlabel("time (s)")
    axes[0].legend(fontsize=8)
    head = f"{n_runs} runs" if n_runs else ""
    axes[0].set_title(", ".join(x for x in (title, head) if x), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
