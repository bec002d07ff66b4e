"""Monte Carlo of the closed loop over seeds: one task per seed runs
:func:`rfswarm.closed_loop.simulate_observers` (every control with every observer asked for, the
k = 0 iLQR shared, common random numbers across controls and observers), in parallel on the local
machine (a process pool) or on a Dask cluster, and aggregates the metrics per observer and control.

Local runs use a ``spawn`` process pool whose workers start with one BLAS/OpenMP/rayon thread each
(``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS``, ``RAYON_NUM_THREADS`` … = 1 in the
environment the workers inherit, i.e. set before they import NumPy or ``rfswarm``), so that
``workers`` processes use ``workers`` cores. ``scheduler="local"`` starts a
``dask.distributed.LocalCluster`` (one single-threaded worker process per core, same environment);
any other string is the address of a running scheduler (``Client(address)``); start its workers with
the same variables set (e.g. ``RAYON_NUM_THREADS=1 OMP_NUM_THREADS=1 dask worker ADDRESS --nthreads 1``)
and with ``rfswarm`` installed.

Statistics over runs: mean, sample standard deviation (``ddof = 1``; 0 for a single run), median,
5th and 95th percentiles (NumPy's linear interpolation) of the scalar metrics, the 95th percentile of
the estimate's OSPA over every scan of every run, and the per-step mean and standard deviation of the
time series (plus the per-step median and 5th/95th percentiles of the formation and estimate OSPA).
Runs are aggregated in the order of ``seeds`` whatever the order in which they finish, so the result
does not depend on the backend or the number of workers.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Callable, Optional, Union

import numpy as np

from .closed_loop import CONTROLS, OBSERVERS, ClosedLoopConfig
from .distributed import THREAD_ENV, dask_client  # noqa: F401 (THREAD_ENV: re-exported)
from .distributed import thread_env as _thread_env

#: scalar metrics of :meth:`ClosedLoopResult.summary` aggregated over runs
METRICS = (
    "ospa_formation_final",
    "ospa_formation_mean",
    "ospa_estimate_mean",
    "delta_v_total",
    "delta_v_mean",
    "ospa_estimate_p95",
    "count_error_mean",
    "replans",
)
#: per-step series aggregated over runs (``cardinality_error`` = estimated − true cardinality,
#: the observer's mean count; ``count_error`` = |extracted count − true cardinality|, |N̂ − N|)
SERIES = ("ospa_formation", "ospa_estimate", "cardinality_error", "count_error")
#: per-step lists dropped from the per-run records kept in the result (unless ``keep_series``)
_SERIES_KEYS = (
    "t",
    "cardinality_true",
    "cardinality_estimated",
    "n_extracted",
    "ospa_formation",
    "ospa_estimate",
)


def run_seed(
    config: ClosedLoopConfig,
    seed: int,
    controls: Sequence[str],
    observers: Optional[Sequence[str]] = None,
) -> dict:
    """The task of one seed (top level, so that spawned processes and Dask workers can import it):
    ``{"seed", "wall_time_s", "summaries": {observer: {control: ClosedLoopResult.summary()}}}``
    (``observers``: default the config's)."""
    from .closed_loop import simulate_observers

    t0 = time.perf_counter()
    res = simulate_observers(
        config,
        seed=int(seed),
        controls=tuple(controls),
        observers=(config.observer,) if observers is None else tuple(observers),
    )
    return {
        "seed": int(seed),
        "wall_time_s": time.perf_counter() - t0,
        "summaries": {o: {c: r.summary() for c, r in rc.items()} for o, rc in res.items()},
    }


def _stats(x) -> dict:
    a = np.asarray(x, dtype=float)
    return {
        "mean": float(a.mean()),
        "std": float(a.std(ddof=1)) if a.size > 1 else 0.0,
        "median": float(np.median(a)),
        "p05": float(np.percentile(a, 5)),
        "p95": float(np.percentile(a, 95)),
        "min": float(a.min()),
        "max": float(a.max()),
    }


def _series(summary: dict, name: str) -> np.ndarray:
    if name == "cardinality_error":
        return np.asarray(summary["cardinality_estimated"], float) - np.asarray(
            summary["cardinality_true"], float
        )
    if name == "count_error":
        return np.abs(
            np.asarray(summary["n_extracted"], float)
            - np.asarray(summary["cardinality_true"], float)
        )
    return np.asarray(summary[name], float)


def _final_count(summary: dict, last: int = 10) -> int:
    """The most frequent extracted count over the last ``last`` scans (ties to the larger)."""
    w = [int(round(x)) for x in summary["n_extracted"][-last:]]
    return max(set(w), key=lambda c: (w.count(c), c))


def aggregate(runs: Sequence[dict], controls: Sequence[str]) -> tuple[dict, dict]:
    """Per-control statistics of :data:`METRICS` and per-step mean/std of :data:`SERIES` over
    ``runs`` (records ``{"seed", "wall_time_s", "summaries": {control: summary}}`` of one observer,
    with the full summaries). Returns ``(metrics, series)``."""
    metrics, series = {}, {}
    for c in controls:
        sums = [r["summaries"][c] for r in runs]
        m = {k: _stats([s[k] for s in sums]) for k in METRICS}
        m["plans"] = _stats([len(s["plans"]) for s in sums])
        # the distribution of the estimate's error over every scan of every run
        m["ospa_estimate_p95_all_scans"] = float(
            np.percentile(np.concatenate([_series(s, "ospa_estimate") for s in sums]), 95)
        )
        # the observer ends with the right number of agents: the most frequent N̂ over the last 10
        # scans (a single scan misses an agent with probability 1 − p_d^N) equals the true count
        m["final_count_correct_fraction"] = float(
            np.mean([_final_count(s) == s["cardinality_true"][-1] for s in sums])
        )
        metrics[c] = m
        ser = {"t": list(map(float, sums[0]["t"]))}
        for k in SERIES:
            S = np.array([_series(s, k) for s in sums])
            ser[f"{k}_mean"] = S.mean(axis=0).tolist()
            ser[f"{k}_std"] = (
                S.std(axis=0, ddof=1) if S.shape[0] > 1 else np.zeros(S.shape[1])
            ).tolist()
            if k in ("ospa_formation", "ospa_estimate"):
                # skewed (a scan or run with a missing agent sits at c·(1/N)^(1/2))
                for q, name in ((50, "median"), (5, "p05"), (95, "p95")):
                    ser[f"{k}_{name}"] = np.percentile(S, q, axis=0).tolist()
        series[c] = ser
    return metrics, series


def _record(run: dict, keep_series: bool) -> dict:
    """The per-run record kept in the result: every summary field but the per-step lists, plus
    the final true and extracted counts."""
    out = {"seed": run["seed"], "wall_time_s": run["wall_time_s"], "controls": {}}
    for c, s in run["summaries"].items():
        r = dict(s) if keep_series else {k: v for k, v in s.items() if k not in _SERIES_KEYS}
        r["cardinality_true_final"] = s["cardinality_true"][-1]
        r["n_extracted_final"] = s["n_extracted"][-1]
        r["n_extracted_final_mode"] = _final_count(s)
        r["cardinality_estimated_final"] = s["cardinality_estimated"][-1]
        out["controls"][c] = r
    return out


@dataclass
class MonteCarloResult:
    """Aggregate of a Monte Carlo (see :func:`monte_carlo`); :meth:`to_dict` is JSON-serializable."""

    config: dict
    seeds: list
    controls: list
    metrics: dict  # control -> metric -> {mean, std, median, p05, p95, min, max}
    series: dict  # control -> {t, <series>_mean, <series>_std}
    runs: list  # per-run records in the order of seeds
    backend: str
    workers: Optional[int]
    wall_time_s: float
    events: list = field(
        default_factory=list
    )  # events of the first run (scheduled ones are common)
    observer: str = "phd"

    def to_dict(self) -> dict:
        return {
            "config": self.config,
            "observer": self.observer,
            "seeds": self.seeds,
            "controls": self.controls,
            "runs_count": len(self.runs),
            "backend": self.backend,
            "workers": self.workers,
            "wall_time_s": self.wall_time_s,
            "metrics": self.metrics,
            "series": self.series,
            "runs": self.runs,
        }

    def table(self) -> str:
        """A short text table: mean ± std (median) per control."""
        head = f"{'control':<14}" + "".join(f"{k:>28}" for k in METRICS)
        lines = [head]
        for c in self.controls:
            m = self.metrics[c]
            lines.append(
                f"{c:<14}"
                + "".join(
                    f"{m[k]['mean']:>12.4g} ± {m[k]['std']:<8.3g}({m[k]['median']:.3g})".rjust(28)
                    for k in METRICS
                )
            )
        return "\n".join(lines)


def markdown_table(mc: dict, digits: int = 3) -> str:
    """The Markdown table of docs/closed_loop.md from ``MonteCarloResult.to_dict()`` (or the
    ``monte_carlo`` entry of ``rfswarm closed-loop``'s summary.json): per control, mean ± std,
    median and the 5–95 % range of each metric."""
    names = {
        "ospa_formation_final": "final OSPA to formation (m)",
        "ospa_formation_mean": "mean OSPA to formation (m)",
        "ospa_estimate_mean": "mean OSPA estimate–truth (m)",
        "delta_v_total": "total Δv (m/s)",
    }

    def g(x):
        return f"{x:.{digits}g}"

    lines = [
        "| metric | " + " | ".join(mc["controls"]) + " |",
        "|---|" + "---:|" * len(mc["controls"]),
    ]
    for k, lab in names.items():
        cells = []
        for c in mc["controls"]:
            m = mc["metrics"][c][k]
            cells.append(
                f"{g(m['mean'])} ± {g(m['std'])}<br>median {g(m['median'])}<br>[{g(m['p05'])}, {g(m['p95'])}]"
            )
        lines.append(f"| {lab} | " + " | ".join(cells) + " |")
    lines.append(
        "| runs ending with the right N̂ | "
        + " | ".join(
            f"{mc['metrics'][c]['final_count_correct_fraction']:.0%}" for c in mc["controls"]
        )
        + " |"
    )
    return "\n".join(lines)


def _monte_carlos(items) -> list:
    """The Monte Carlo dicts in ``items``: ``MonteCarloResult.to_dict()`` or results themselves,
    or summary.json dicts of ``rfswarm closed-loop`` (every observer's Monte Carlo)."""
    out = []
    for it in items:
        d = it.to_dict() if isinstance(it, MonteCarloResult) else it
        if "by_observer" in d:
            out += [d["by_observer"][o]["monte_carlo"] for o in d["observers"]]
        elif "monte_carlo" in d:
            out.append(d["monte_carlo"])
        else:
            out.append(d)
    return out


def observer_table(items, digits: int = 3) -> str:
    """The Markdown table of the observers' comparison in docs/closed_loop.md: a row per
    (p_D, observer, control) of the Monte Carlos in ``items`` (summary.json dicts of ``rfswarm
    closed-loop``, ``MonteCarloResult`` objects or their ``to_dict()``), in order: mean ± std over
    runs of the mean |N − N̂| over scans (N̂: the extracted count) and of the mean estimate OSPA,
    the 95th percentile of the estimate OSPA over every scan of every run, re-plans per run and
    the final OSPA to the formation (mean ± std, and median)."""

    def g(x):
        return f"{x:.{digits}g}"

    def ms(m):
        return f"{g(m['mean'])} ± {g(m['std'])}"

    lines = [
        "| p_D | observer | control | runs | mean \\|N − N̂\\| | mean OSPA estimate–truth (m) |"
        " 95th pct. OSPA estimate–truth, all scans (m) | re-plans per run |"
        " final OSPA to formation (m) |",
        "|---:|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for mc in _monte_carlos(items):
        obs = mc.get("observer", mc["config"].get("observer", "phd"))
        for c in mc["controls"]:
            m = mc["metrics"][c]
            fo = m["ospa_formation_final"]
            lines.append(
                f"| {mc['config']['p_detection']:g} | {obs} | {c} | {mc['runs_count']} "
                f"| {ms(m['count_error_mean'])} | {ms(m['ospa_estimate_mean'])} "
                f"| {g(m['ospa_estimate_p95_all_scans'])} | {ms(m['replans'])} "
                f"| {ms(fo)} (median {g(fo['median'])}) |"
            )
    return "\n".join(lines)


def _printer(progress) -> Callable[[str], None]:
    if callable(progress):
        return progress
    if progress:
        t0 = time.perf_counter()
        return lambda s: print(
            f"[{time.perf_counter() - t0:7.1f}s] {s}", file=sys.stderr, flush=True
        )
    return lambda s: None


def _fmt_s(s: float) -> str:
    s = max(0.0, s)
    return f"{int(s // 60)} min {int(s % 60):02d} s" if s >= 60 else f"{s:.0f} s"


def monte_carlo(
    config: Optional[ClosedLoopConfig] = None,
    seeds: Iterable[int] = range(100),
    controls: Sequence[str] = CONTROLS,
    *,
    workers: Optional[int] = None,
    scheduler: Optional[str] = None,
    progress: Union[bool, Callable[[str], None]] = True,
    keep_series: bool = False,
) -> MonteCarloResult:
    """Run every control of ``controls`` with the observer of ``config`` for every seed (the k = 0
    iLQR shared by the controls, as :func:`rfswarm.closed_loop.simulate_cases`) and aggregate per
    control.

    ``workers``: local processes (default ``os.cpu_count()``; ``0`` runs in this process, serially);
    with Dask, the number of ``LocalCluster`` workers. ``scheduler``: ``None`` (local process pool),
    ``"local"`` (a ``dask.distributed.LocalCluster``) or a Dask scheduler address. ``progress``:
    ``True`` prints a line per finished run to stderr (count, seed, run wall time, ETA), a callable
    receives the lines, ``False`` is silent. ``keep_series``: keep the per-step lists in the per-run
    records (the aggregated series are always kept)."""
    cfg = config or ClosedLoopConfig()
    if not isinstance(cfg, ClosedLoopConfig):
        raise TypeError(f"config: expected a ClosedLoopConfig, got {type(cfg).__name__}")
    (res,) = compare_observers(
        cfg,
        seeds,
        controls,
        observers=(cfg.observer,),
        workers=workers,
        scheduler=scheduler,
        progress=progress,
        keep_series=keep_series,
    ).values()
    return res


def compare_observers(
    config: Optional[ClosedLoopConfig] = None,
    seeds: Iterable[int] = range(100),
    controls: Sequence[str] = CONTROLS,
    observers: Sequence[str] = OBSERVERS,
    *,
    workers: Optional[int] = None,
    scheduler: Optional[str] = None,
    progress: Union[bool, Callable[[str], None]] = True,
    keep_series: bool = False,
) -> dict:
    """:func:`monte_carlo` with every observer of ``observers`` on the same seeds: one task per
    seed flies every control with every observer (:func:`rfswarm.closed_loop.simulate_observers`:
    common random numbers, the k = 0 iLQR shared). Returns ``{observer: MonteCarloResult}``, each
    aggregated as :func:`monte_carlo` would (its ``config`` with ``observer`` set; the wall times
    of the runs and of the Monte Carlo are those of the shared tasks)."""
    from dataclasses import replace

    cfg = config or ClosedLoopConfig()
    if not isinstance(cfg, ClosedLoopConfig):
        raise TypeError(f"config: expected a ClosedLoopConfig, got {type(cfg).__name__}")
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds: at least one seed is needed")
    if len(set(seeds)) != len(seeds):
        raise ValueError("seeds: must be distinct")
    controls = tuple(controls)
    bad = [c for c in controls if c not in CONTROLS]
    if bad or not controls:
        raise ValueError(f"controls: each must be one of {CONTROLS}, got {list(controls)!r}")
    if isinstance(observers, str):
        raise TypeError(f"observers: expected a sequence of names, got the str {observers!r}")
    observers = tuple(observers)
    bad = [o for o in observers if o not in OBSERVERS]
    if bad or not observers or len(set(observers)) != len(observers):
        raise ValueError(
            f"observers: distinct names, each one of {OBSERVERS}, got {list(observers)!r}"
        )
    cfgs = {o: replace(cfg, observer=o) for o in observers}  # checked (the CPHD's clutter rate)
    if workers is not None and workers < 0:
        raise ValueError(f"workers: must be >= 0, got {workers}")
    say = _printer(progress)
    t0 = time.perf_counter()
    done: dict[int, dict] = {}

    def finished(run: dict) -> None:
        done[run["seed"]] = run
        n = len(done)
        el = time.perf_counter() - t0
        eta = el / n * (len(seeds) - n)
        say(
            f"run {n}/{len(seeds)} (seed {run['seed']}): {run['wall_time_s']:.1f} s, "
            f"elapsed {_fmt_s(el)}, ETA {_fmt_s(eta)}"
        )

    what = f"{len(seeds)} runs × {len(controls)} controls" + (
        f" × {len(observers)} observers" if len(observers) > 1 else ""
    )
    task = (cfg, controls, observers)
    if scheduler is None:
        nw = (os.cpu_count() or 1) if workers is None else workers
        backend = "serial" if nw == 0 else "processes"
        say(f"Monte Carlo: {what}, {'in this process' if nw == 0 else f'{nw} worker processes'}")
        if nw == 0:
            for s in seeds:
                finished(run_seed(cfg, s, controls, observers))
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with _thread_env():
                ex = ProcessPoolExecutor(max_workers=nw, mp_context=mp.get_context("spawn"))
            try:
                with _thread_env():  # workers are started by submit
                    futs = [ex.submit(run_seed, cfg, s, controls, observers) for s in seeds]
                for f in as_completed(futs):
                    finished(f.result())
            except BaseException:  # interrupted or a run failed: stop the other runs now
                _abort_pool(ex)
                raise
            ex.shutdown()
    else:
        nw = workers
        backend = "dask-local" if scheduler == "local" else f"dask {scheduler}"
        _run_dask(task, seeds, what, scheduler, workers, say, finished)
    wall = time.perf_counter() - t0
    out = {}
    for o in observers:
        runs = [
            {"seed": done[s]["seed"], "wall_time_s": done[s]["wall_time_s"],
             "summaries": done[s]["summaries"][o]}
            for s in seeds
        ]  # fmt: skip
        metrics, series = aggregate(runs, controls)
        out[o] = MonteCarloResult(
            config=cfgs[o].to_dict(),
            seeds=seeds,
            controls=list(controls),
            metrics=metrics,
            series=series,
            runs=[_record(r, keep_series) for r in runs],
            backend=backend,
            workers=nw,
            wall_time_s=wall,
            events=runs[0]["summaries"][controls[0]]["events"],
            observer=o,
        )
    say(f"Monte Carlo done: {len(seeds)} runs in {_fmt_s(wall)}")
    return out


def _abort_pool(ex) -> None:
    """Cancel the queued runs and terminate the running workers (a run takes seconds to minutes;
    waiting for them would make an interrupt or a failed run hang)."""
    procs = list((getattr(ex, "_processes", None) or {}).values())  # before shutdown clears it
    ex.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()


def _run_dask(task, seeds, what, scheduler, workers, say, finished) -> None:
    cfg, controls, observers = task
    with dask_client(scheduler, workers) as (client, where):
        from dask.distributed import as_completed

        say(f"Monte Carlo: {what} on {where}")
        futs = [client.submit(run_seed, cfg, s, controls, observers, pure=False) for s in seeds]
        try:
            for f in as_completed(futs):
                finished(f.result())
        except BaseException:
            client.cancel(futs)
            raise
