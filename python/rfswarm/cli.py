"""Command line: ``rfswarm reproduce`` — the paper's three cases, table, summary.json and figures;
``rfswarm closed-loop`` — the closed loop with failures, newcomers and clutter (one run, or a Monte
Carlo over seeds), table, summary.json and figures.

Every flag is checked when the command line is parsed, and combinations of flags before any work
starts; a bad value or combination is a usage error (exit status 2, no traceback), as is a
``ValueError`` the library raises during a run. summary.json is strict JSON: a value that is not
finite is written as ``null`` beside a ``"<key>_note"`` saying what it was (``write_summary``)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

PAPER = {
    "localized": {"nnz_ratio": 0.302, "loss": 6e-10},
    "decentralized": {"nnz_ratio": 0.028, "loss": 0.004},
}

# ----------------------------------------------------------------------------------------------
# flag values (argparse ``type=`` functions: a bad value is a one-line usage error naming the flag)
# ----------------------------------------------------------------------------------------------

_INT_MAX = 2**63 - 1


def _int_type(low: int, name: str):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = None
        if v is None or not low <= v <= _INT_MAX:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}")
        return v

    parse.__name__ = name
    return parse


def _float_type(cond: str, ok, name: str):
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        if not (math.isfinite(v) and ok(v)):
            raise argparse.ArgumentTypeError(
                f"must be a finite number{' ' + cond if cond else ''}, got {text!r}"
            )
        return v

    parse.__name__ = name
    return parse


#: an integer >= 1
positive_int = _int_type(1, "positive_int")
#: an integer >= 0
nonneg_int = _int_type(0, "nonneg_int")
#: a finite number
finite_float = _float_type("", lambda v: True, "finite_float")
#: a finite number > 0
positive_float = _float_type("> 0", lambda v: v > 0, "positive_float")
#: a finite number >= 0
nonneg_float = _float_type(">= 0", lambda v: v >= 0, "nonneg_float")
#: a finite number in [0, 1]
probability = _float_type("in [0, 1]", lambda v: 0 <= v <= 1, "probability")


def time_list(text: str) -> tuple:
    """One value of ``--death-times``/``--birth-times``: ``800`` or ``800,1600`` — times (s), each
    a finite number > 0."""
    out = []
    for part in text.replace(",", " ").split():
        try:
            v = float(part)
        except ValueError:
            v = math.nan
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(
                f"times must be finite numbers > 0 (s), separated by commas or spaces, got {part!r}"
            )
        out.append(v)
    return tuple(out)


def scheduler_address(text: str) -> str:
    """``--scheduler``: ``local`` or a Dask scheduler address (not empty)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("expected 'local' or a Dask scheduler address, got ''")
    return text


# ----------------------------------------------------------------------------------------------
# summary.json: strict JSON
# ----------------------------------------------------------------------------------------------


def _not_finite(x: float) -> str:
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")


def _strict(obj):
    """(copy of ``obj`` with JSON types only and every non-finite float replaced by None, list of
    (index path, value) of the replaced entries of lists that are not attached to a key yet)."""
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            clean, notes = _strict(v)
            out[k] = clean
            if notes:
                out[f"{k}_note"] = _note(notes)
        return out, []
    if isinstance(obj, (list, tuple)) or (hasattr(obj, "tolist") and hasattr(obj, "ndim")):
        items = obj.tolist() if hasattr(obj, "tolist") else list(obj)
        if not isinstance(items, list):  # a 0-d array
            return _strict(items)
        out, notes = [], []
        for i, v in enumerate(items):
            clean, sub = _strict(v)
            out.append(clean)
            notes += [(f"[{i}]{path}", x) for path, x in sub]
        return out, notes
    if obj is None or isinstance(obj, (str, bool)):
        return obj, []
    if hasattr(obj, "item") and not isinstance(obj, (int, float)):  # a NumPy scalar
        return _strict(obj.item())
    if isinstance(obj, int):
        return int(obj), []
    if isinstance(obj, float):
        return (float(obj), []) if math.isfinite(obj) else (None, [("", float(obj))])
    raise TypeError(f"summary: {type(obj).__name__} is not JSON-serializable")


def _note(notes: list, limit: int = 10) -> str:
    if len(notes) == 1 and notes[0][0] == "":
        return f"not finite: {_not_finite(notes[0][1])}"
    shown = ", ".join(f"{path} {_not_finite(x)}" for path, x in notes[:limit])
    more = f" (and {len(notes) - limit} more)" if len(notes) > limit else ""
    return f"not finite (null here): {shown}{more}"


def strict_json(obj):
    """``obj`` with JSON types only (NumPy scalars and arrays converted, tuples as lists) and every
    float that is not finite replaced by ``None``; the key that holds it gets a sibling
    ``"<key>_note"``: ``"not finite: inf"`` for a value, ``"not finite (null here): [3] nan,
    [7] inf"`` for entries of a list (index paths, ``[i][j]`` in nested lists)."""
    if not isinstance(obj, dict):
        raise TypeError(f"summary: expected a dict, got {type(obj).__name__}")
    return _strict(obj)[0]


def write_summary(path, summary: dict) -> None:
    """Write ``summary`` to ``path`` as strict JSON (:func:`strict_json`; no NaN or Infinity)."""
    text = json.dumps(strict_json(summary), indent=2, allow_nan=False)
    Path(path).write_text(text + "\n")


# ----------------------------------------------------------------------------------------------
# the subcommands
# ----------------------------------------------------------------------------------------------


def _out_dir(parser: argparse.ArgumentParser, out: str) -> Path:
    """The output directory, created (a usage error if it cannot be)."""
    p = Path(out)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        parser.error(f"argument --out: cannot create the output directory {out!r}: {e}")
    return p


def _steps_check(parser, duration: float, dt: float) -> None:
    """--duration must hold at least one step of --dt (T = round(duration / dt) >= 1, i.e.
    duration / dt > 1/2) and a number of steps that can be counted."""
    steps = duration / dt
    if not steps > 0.5:
        parser.error(
            f"argument --duration: must be more than half a step (--dt {dt:g} s), got {duration:g}"
        )
    if not steps < 2**53:
        parser.error(f"argument --duration: {duration:g} s is too many steps of --dt {dt:g} s")


def _reproduce(args, parser) -> int:
    from . import plots
    from .pipeline import AUTO_ADMM_MAX_AGENTS, block_pattern, decentralize
    from .scenarios import ring_formation, star_formation

    _steps_check(parser, args.duration, args.dt)
    # the paper's star up to its 12 agents; concentric rotating rings above
    scenario = "star" if args.agents <= AUTO_ADMM_MAX_AGENTS else "ring"
    make = star_formation if scenario == "star" else ring_formation
    try:
        problem = make(n_agents=args.agents, seed=args.seed, dt=args.dt, duration=args.duration)
    except ValueError as e:
        parser.error(str(e))
    if args.scheduler is not None:
        if args.method == "admm" or (args.method == "auto" and scenario == "star"):
            parser.error("argument --scheduler: distributes the local method (--method local)")
        _need_dask(parser)
    out = _out_dir(parser, args.out)
    t0 = time.perf_counter()

    def log(s):
        print(f"[{time.perf_counter() - t0:7.1f}s] {s}", flush=True)

    log(
        f"{scenario} formation: {problem.n_agents} agents, dt = {problem.dt} s,"
        f" {problem.horizon} steps"
    )
    sol = decentralize(
        problem,
        method=args.method,
        hops=args.hops,
        path_method=args.path_method,
        design_point=args.design_point,
        seed=args.seed,
        progress=log,
        ilqr_max_iter=args.ilqr_max_iter,
        scheduler=args.scheduler,
    )
    named = sol.named_cases()
    rows = []
    summary = {
        "n_agents": problem.n_agents,
        "cases": {},
        "path": [c.as_dict() for c in sol.cases],
        "settings": {
            "agents": problem.n_agents,
            "scenario": scenario,
            "method": sol.method,
            "path_method": args.path_method if sol.method == "admm" else None,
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
            "method": sol.ilqr.method,
            "iterations": sol.ilqr.iterations,
            "converged": sol.ilqr.converged,
            "cost": sol.ilqr.cost,
        },
        "quadratization": {
            "hessian_min_eigenvalue": sol.hessian_min_eigenvalue,
            "hessian_projected": sol.hessian_projected,
            "dlqr_vs_ilqr_gain_rel_diff": sol.dlqr_gain_mismatch,
        },
        "J_c": sol.J_ref if sol.reference == "centralized" else math.nan,
        "J_ref": sol.J_ref,
        "loss_reference": sol.reference,
        "timings_s": sol.timings,
    }
    for name, c in named.items():
        if c is None:
            summary["cases"][name] = None
            rows.append((name, None))
            continue
        summary["cases"][name] = c.as_dict()
        rows.append((name, c))
    write_summary(out / "summary.json", summary)
    print()
    if sol.reference != "centralized":
        print(f"losses relative to the localized gain of {sol.reference} (no centralized gain)")
    print(
        f"{'case':<14}{'γ | hops':>11}{'nnz':>9}{'nnz ratio':>11}{'loss':>11}{'links':>8}"
        f"{'margin':>9}{'form.err m':>12}{'dv m/s':>9}   paper (nnz, loss)"
    )
    for name, c in rows:
        p = PAPER.get(name)
        ref = f"{p['nnz_ratio']:.1%}, {p['loss']:.1e}" if p else "100%, 0"
        if c is None:
            why = (
                "(not computed: above the dense DARE's size)"
                if name == "centralized"
                else "(none stabilizing)"
            )
            print(f"{name:<14}{why:>60}   {ref}")
            continue
        key = f"{c.gamma:.3g}" if c.hops is None else f"hops {c.hops}"
        dv = c.delta_v_total / problem.n_agents if problem.n_agents > 12 else c.delta_v_total
        print(
            f"{name:<14}{key:>11}{c.nnz:>9d}{c.nnz_ratio:>11.2%}{c.loss:>11.2e}{c.links:>8d}"
            f"{c.stability_margin:>9.4f}{c.formation_error:>12.4f}{dv:>9.4f}   {ref}"
        )
    if problem.n_agents > 12:
        print("(dv: mean per agent)")
    if not args.no_plots:
        log("figures ...")
        N, nx, nu = problem.n_agents, problem.nx, problem.nu
        for name, c in named.items():
            if c is None or c.closed_loop is None:
                continue
            plots.trajectory_snapshots(
                problem, c.closed_loop.X, out / f"trajectory_{name}.png", title=name
            )
            pos = c.closed_loop.X[-1].reshape(N, nx)[:, :2]
            if N <= 48:
                plots.spy(c.F, out / f"spy_{name}.png", title=name)
                plots.information_graph(
                    pos, block_pattern(_dense(c.F), nu, nx), out / f"graph_{name}.png", title=name
                )
            else:
                plots.spy_sampled(c.F, nu, nx, out / f"spy_{name}.png", title=name)
                plots.information_graph_sparse(
                    pos, c.F, nu, nx, out / f"graph_{name}.png", title=name
                )
                plots.degree_histogram(c.F, nu, nx, out / f"degree_{name}.png", title=name)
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


def _need_dask(parser) -> None:
    """``--scheduler`` needs Dask: a usage error before any work if it cannot be imported."""
    try:
        import dask.distributed  # noqa: F401
    except ImportError as e:
        parser.error(
            f"argument --scheduler: needs Dask, which cannot be imported ({e});"
            " pip install 'rfswarm[distributed]'"
        )


def _dense(F):
    return F.toarray() if hasattr(F, "toarray") else F


def _times(values):
    """``--death-times 800 1600`` or ``--death-times 800,1600`` (parsed by :func:`time_list`); no
    value: no scheduled event."""
    return tuple(t for v in values for t in v)


def _closed_loop(args, parser) -> int:
    from dataclasses import replace

    import numpy as np

    from . import plots
    from .closed_loop import CONTROLS, ClosedLoopConfig, initial_solution, simulate

    defaults = ClosedLoopConfig()
    dt = defaults.dt if args.dt is None else args.dt
    duration = defaults.duration if args.duration is None else args.duration
    _steps_check(parser, duration, dt)
    events = {
        "death_times": None if args.death_times is None else _times(args.death_times),
        "birth_times": None if args.birth_times is None else _times(args.birth_times),
    }
    notes = []
    for key, times in list(events.items()):
        flag = "--" + key.replace("_", "-")
        what = ""
        if times is None:  # the default times: those after the end of a shorter run are dropped
            what = " (default)"
            times = getattr(defaults, key)
            late = [t for t in times if t > duration]
            if late:
                times = events[key] = tuple(t for t in times if t <= duration)
                notes.append(
                    f"{flag} not given: the default {', '.join(f'{t:g}' for t in late)} s is after"
                    f" the end of the run ({duration:g} s), not scheduled"
                )
        for t in times:
            if t > duration:
                parser.error(
                    f"argument {flag}: {t:g} s is after the end of the run"
                    f" (--duration {duration:g} s)"
                )
            if not t / dt > 0.5:  # round(t / dt) = 0: no step
                parser.error(
                    f"argument {flag}: {t:g} s{what} is before the first step"
                    f" (events happen at t > dt/2 = {dt / 2:g} s)"
                )
    if args.runs > 1 and args.scheduler is not None:
        _need_dask(parser)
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
            **events,
        }.items()
        if v is not None
    }
    observers = ("phd", "cphd") if args.observer == "both" else (args.observer,)
    if "cphd" in observers and over.get("clutter_rate", defaults.clutter_rate) == 0:
        parser.error(
            "argument --clutter-rate: the CPHD observer (--observer cphd or both) models Poisson"
            " clutter of that mean per scan and needs it > 0, got 0"
        )
    try:
        cfgs = {o: replace(defaults, observer=o, **over) for o in observers}
    except ValueError as e:
        parser.error(str(e))
    primary_observer = observers[0]
    cfg = cfgs[primary_observer]
    controls = CONTROLS if args.control == "all" else (args.control,)
    # the centralized gain of a large swarm is the dense DARE's, computed up to 200 agents
    no_central = cfg.rings() and cfg.n_agents * 6 > 1200
    if no_central:
        if args.control == "centralized":
            parser.error(
                f"argument --control: the centralized gain of {cfg.n_agents} agents is not"
                " computed (the dense DARE stops at 200 agents); fly localized or decentralized"
            )
        controls = tuple(c for c in controls if c != "centralized")
    primary = "decentralized" if args.control == "all" else args.control
    out = _out_dir(parser, args.out)
    t0 = time.perf_counter()

    def log(s):
        print(f"[{time.perf_counter() - t0:7.1f}s] {s}", flush=True)

    log(
        f"closed loop: {cfg.n_agents} agents, dt = {cfg.dt} s, {cfg.steps} steps, deaths at {list(cfg.death_times)} s"
        f" (+ rate {cfg.death_rate}/s), births at {list(cfg.birth_times)} s (+ rate {cfg.birth_rate}/s), "
        f"p_d = {cfg.p_detection}, clutter {cfg.clutter_rate}/scan, observer {' and '.join(observers)},"
        f" seed {args.seed}"
    )
    for note in notes:
        log(note)
    sol0 = initial_solution(cfg, args.seed)
    log(f"k = 0 plan: iLQR {sol0.iterations} iterations (shared by the controls and observers)")
    results = {o: {} for o in observers}
    for o in observers:
        for c in controls:
            name = c if len(observers) == 1 else f"{c}, {o}"
            results[o][c] = simulate(
                cfgs[o],
                control=c,
                seed=args.seed,
                initial_solution=sol0,
                progress=lambda s, name=name: log(f"{name}: {s}"),
            )
            log(f"{name}: done in {results[o][c].wall_time:.1f} s")
    sums_by = {o: {c: r.summary() for c, r in rs.items()} for o, rs in results.items()}
    sums = sums_by[primary_observer]
    p = sums[primary]
    summary = {
        "primary_control": primary,
        "primary_observer": primary_observer,
        "observers": list(observers),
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
    mcs = None
    if args.runs > 1:
        import signal

        from .montecarlo import compare_observers

        def _term(signum, frame):  # `kill` of this process: stop the worker processes too
            raise SystemExit(128 + signum)

        try:
            old_term = signal.signal(signal.SIGTERM, _term)
        except ValueError:  # not the main thread
            old_term = None
        try:
            mcs = compare_observers(
                cfg,
                seeds=range(args.seed, args.seed + args.runs),
                controls=controls,
                observers=observers,
                workers=args.workers,
                scheduler=args.scheduler,
                progress=log,
            )
        finally:
            if old_term is not None:
                signal.signal(signal.SIGTERM, old_term)
        summary["monte_carlo"] = mcs[primary_observer].to_dict()
    if len(observers) > 1:
        summary["by_observer"] = {
            o: {"controls": sums_by[o]}
            | ({"monte_carlo": mcs[o].to_dict()} if mcs is not None else {})
            for o in observers
        }
    summary["wall_time_s"] = time.perf_counter() - t0
    write_summary(out / "summary.json", summary)
    print()
    print(
        f"seed {args.seed}: "
        + (
            ", ".join(f"{e['event']} of agent {e['agent']} at {e['t']:.0f} s" for e in p["events"])
            or "no events"
        )
    )
    print(
        f"{'control':<14}{'observer':<10}{'final OSPA m':>13}{'mean OSPA m':>13}{'est. OSPA m':>13}"
        f"{'est. p95 m':>12}{'|N-N̂|':>8}{'total dv m/s':>14}{'plans':>7}"
    )
    for o in observers:
        for c, s in sums_by[o].items():
            print(
                f"{c:<14}{o:<10}{s['ospa_formation_final']:>13.4f}{s['ospa_formation_mean']:>13.4f}"
                f"{s['ospa_estimate_mean']:>13.4f}{s['ospa_estimate_p95']:>12.4f}"
                f"{s['count_error_mean']:>8.3f}{s['delta_v_total']:>14.4f}{len(s['plans']):>7d}"
            )
    if mcs is not None:
        print()
        print(
            f"Monte Carlo, {args.runs} runs (seeds {args.seed}..{args.seed + args.runs - 1}): mean ± std (median)"
        )
        print(
            f"{'control':<14}{'observer':<10}{'final OSPA m':>26}{'mean OSPA m':>26}"
            f"{'est. OSPA m':>26}{'total dv m/s':>26}"
        )
        for o in observers:
            for c in controls:
                m = mcs[o].metrics[c]
                cells = "".join(
                    f"{m[k]['mean']:.4g} ± {m[k]['std']:.2g} ({m[k]['median']:.4g})".rjust(26)
                    for k in (
                        "ospa_formation_final",
                        "ospa_formation_mean",
                        "ospa_estimate_mean",
                        "delta_v_total",
                    )
                )
                print(f"{c:<14}{o:<10}{cells}")
        print()
        print(
            f"p_D = {cfg.p_detection:g}: the observers (mean ± std over runs; est. p95: over every"
            " scan of every run)"
        )
        print(
            f"{'control':<14}{'observer':<10}{'|N-N̂| per scan':>20}{'est. OSPA m':>20}"
            f"{'est. p95 m':>12}{'re-plans':>16}{'final OSPA m':>20}"
        )
        for c in controls:
            for o in observers:
                m = mcs[o].metrics[c]
                cells = "".join(
                    f"{m[k]['mean']:.3g} ± {m[k]['std']:.2g}".rjust(w)
                    for k, w in (("count_error_mean", 20), ("ospa_estimate_mean", 20))
                )
                cells += f"{m['ospa_estimate_p95_all_scans']:>12.3g}"
                cells += "".join(
                    f"{m[k]['mean']:.3g} ± {m[k]['std']:.2g}".rjust(w)
                    for k, w in (("replans", 16), ("ospa_formation_final", 20))
                )
                print(f"{c:<14}{o:<10}{cells}")
            if len(observers) > 1:
                a, b = (mcs[o].metrics[c] for o in observers)
                ratio = "".join(
                    f"{b[k]['mean'] / a[k]['mean']:.3g}".rjust(w)
                    if a[k]["mean"] > 0
                    else "-".rjust(w)
                    for k, w in (("count_error_mean", 20), ("ospa_estimate_mean", 20))
                )
                print(f"{c:<14}{'/'.join(observers[::-1]):<10}{ratio}   (ratio of the means)")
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
        for c, r in results[primary_observer].items():
            plots.closed_loop_snapshots(
                r, out / f"trajectory_{c}.png", title=f"{c}, seed {args.seed}"
            )
        plots.delta_v_per_agent(
            {c: s["delta_v"] for c, s in sums.items()}, out / "delta_v.png", p["events"]
        )
        mc = None if mcs is None else mcs[primary_observer]
        if mc is not None:
            plots.mc_ospa_band(mc.series, out / "mc_ospa.png", p["events"], n_runs=len(mc.runs))
            plots.mc_boxplots(mc.runs, mc.controls, out / "mc_box.png")
        if len(observers) > 1:
            if mcs is None:  # the single run
                ser = {
                    o: {
                        "t": sums_by[o][primary]["t"],
                        "ospa_estimate_mean": sums_by[o][primary]["ospa_estimate"],
                        "count_error_mean": np.abs(
                            np.subtract(
                                sums_by[o][primary]["n_extracted"],
                                sums_by[o][primary]["cardinality_true"],
                            )
                        ),
                    }
                    for o in observers
                }
                head = f"seed {args.seed}"
            else:
                ser = {o: mcs[o].series[primary] for o in observers}
                head = ""
            plots.observer_comparison(
                ser,
                out / "observers.png",
                p["events"],
                n_runs=None if mcs is None else args.runs,
                title=f"{primary}, p_D = {cfg.p_detection:g}" + (f", {head}" if head else ""),
            )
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
    r.add_argument("--agents", type=positive_int, default=12, help="number of agents (default 12)")
    r.add_argument("--seed", type=nonneg_int, default=0, help="seed (default 0)")
    r.add_argument("--dt", type=positive_float, default=10.0, help="step (s), default 10")
    r.add_argument(
        "--duration", type=positive_float, default=2400.0, help="horizon (s), default 40 min"
    )
    r.add_argument("--design-point", default="formation", choices=["formation", "initial"])
    r.add_argument(
        "--method",
        default="auto",
        choices=["auto", "admm", "local"],
        help="decentralization: the paper's ADMM γ path, localized per-agent LQR problems, or"
        " auto (ADMM up to 12 agents, local above; default)",
    )
    r.add_argument(
        "--path-method",
        default="newton",
        choices=["newton", "admm"],
        help="solver of the γ path: proximal Newton (default) or the paper's ADMM; both give"
        " the same sparse gains",
    )
    r.add_argument(
        "--hops",
        type=nonneg_int,
        nargs="+",
        default=None,
        help="neighbourhoods of the localized gains, in edges of the Hessian's graph"
        " (default 1 2; 0, the decentralized gain, is always included)",
    )
    r.add_argument(
        "--scheduler",
        type=scheduler_address,
        default=None,
        help="run the localized designs on Dask (needs rfswarm[distributed]): 'local'"
        " (a LocalCluster) or a scheduler address; the gains are the same",
    )
    r.add_argument(
        "--ilqr-max-iter",
        type=positive_int,
        default=100,
        help="iLQR iteration cap (default 100; larger swarms converge more slowly)",
    )
    r.add_argument("--no-plots", action="store_true")
    c = sub.add_parser(
        "closed-loop",
        help="sensor → GM-PHD (or CPHD) observer → RFS planner → agents, with failures,"
        " newcomers and clutter; --runs N for a Monte Carlo over seeds",
    )
    c.add_argument(
        "--out", default="out/closed-loop", help="output directory (default out/closed-loop)"
    )
    c.add_argument(
        "--agents", type=positive_int, default=None, help="initial number of agents (default 12)"
    )
    c.add_argument(
        "--seed",
        type=nonneg_int,
        default=0,
        help="seed of the single run; the Monte Carlo uses seed..seed+runs-1",
    )
    c.add_argument("--dt", type=positive_float, default=None, help="step (s), default 10")
    c.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        help="length of the run (s), default 2400",
    )
    c.add_argument(
        "--control", default="all", choices=["all", "centralized", "localized", "decentralized"]
    )
    c.add_argument(
        "--death-times",
        nargs="*",
        type=time_list,
        default=None,
        metavar="T",
        help="scheduled failures (s), e.g. 800 or 800,1600, within the run; no value: none"
        " (default 800)",
    )
    c.add_argument(
        "--birth-times",
        nargs="*",
        type=time_list,
        default=None,
        metavar="T",
        help="scheduled newcomers (s), within the run; no value: none (default 1400)",
    )
    c.add_argument(
        "--death-rate",
        type=nonneg_float,
        default=None,
        help="Poisson failure rate of the swarm (1/s), default 0",
    )
    c.add_argument(
        "--birth-rate",
        type=nonneg_float,
        default=None,
        help="Poisson newcomer rate (1/s), default 0",
    )
    c.add_argument(
        "--clutter-rate",
        type=nonneg_float,
        default=None,
        help="clutter returns per scan (default 2)",
    )
    c.add_argument(
        "--p-detection",
        type=probability,
        default=None,
        help="detection probability in [0, 1] (default 0.98)",
    )
    c.add_argument(
        "--observer",
        default="phd",
        choices=["phd", "cphd", "both"],
        help="the observer: GM-PHD (default), GM-CPHD, or both side by side on the same seeds",
    )
    c.add_argument(
        "--runs", type=positive_int, default=1, help="Monte Carlo runs (default 1: a single run)"
    )
    c.add_argument(
        "--workers",
        type=nonneg_int,
        default=None,
        help="Monte Carlo processes (default: the number of cores; 0: serial in this process)",
    )
    c.add_argument(
        "--scheduler",
        type=scheduler_address,
        default=None,
        help="run the Monte Carlo on Dask (needs dask[distributed]): 'local' (a LocalCluster)"
        " or a scheduler address",
    )
    c.add_argument("--no-plots", action="store_true")
    args = ap.parse_args(argv)
    run, parser = {"reproduce": (_reproduce, r), "closed-loop": (_closed_loop, c)}[args.cmd]
    try:
        return run(args, parser)
    except ValueError as e:  # a bad combination found by the library during the run
        print(f"{ap.prog}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
