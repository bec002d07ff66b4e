"""Run every Python benchmark in benches/ and write the results to docs/benchmarks.md.

    python benches/run_all.py [--quick] [--out PATH] [--only NAME ...] [--keep DIR]

Each benchmark runs in its own child process (the same Python interpreter) whose environment pins
BLAS, OpenMP and MKL — and the core's rayon pool — to one thread before NumPy is imported, so every
side of every comparison is single-threaded; the exceptions are ``large`` and ``decentralize``,
whose cases run the core on every core of the machine (BLAS still on one thread; their sections
say how many). The children write JSON (or CSV) results; this script collects them into one
Markdown page: a table per area with rfswarm against NumPy, SciPy and Stone Soup, the machine (CPU
model, cores, Python, NumPy, SciPy and Stone Soup versions) and the command.

Benchmarks (NAME for ``--only``):

* ``rfs_cost``: ``bench_rfs_cost.py``, the RFS cost against the vectorized NumPy implementation;
* ``solvers``: ``bench_solvers.py``, Lyapunov, Sylvester and Riccati solvers against SciPy, the
  sparse-LQR γ paths by ADMM against the NumPy reference and by proximal Newton beside them;
* ``mass_spring``: ``mass_spring.py``, Lin et al.'s mass–spring γ path (rfswarm alone);
* ``ilqr``: ``bench_ilqr.py``, iLQR against the NumPy reference iLQR, and the core alone at
  larger N;
* ``phd``: ``bench_phd.py``, the GM-PHD filter against the vectorized NumPy filter and Stone Soup;
* ``large``: ``bench_large.py``, the structured (sparse) iLQR on ``ring_formation`` at N = 100 to
  3000 (T = 240) and the dense iLQR beside it at N = 24 and 48: build, warm-start and solve times,
  iterations, peak memory, OSPA to the formation, the fitted growth of the time per iteration, and
  the figure ``docs/figures/large_swarm_scaling.png`` (written by a full run only);
* ``decentralize``: ``bench_decentralize.py``, ``rfswarm.decentralize`` by the localized design
  (``method="local"``, hops 0, 1, 2) at N = 12 (the paper's star) to 1000 (``ring_formation``)
  and by the sparse-LQR γ path at N = 12 and 48 (dense: its cost grows as N³, so not run above
  48 agents by default): iLQR and decentralization times, peak memory, nnz per agent, loss, stability
  margin and formation error of every gain, the 12-agent comparison of the two methods and the
  figure ``docs/figures/decentralize_scaling.png`` (written by a full run only).

``--quick`` runs small sizes with few repeats (a smoke test of the whole chain, about two minutes);
its page is marked as such and goes to ``out/benchmarks-quick.md`` unless ``--out`` says otherwise.
A full run takes about 15 minutes on an idle 2-core machine (most of it in the NumPy references of
the sparse-LQR paths and of iLQR at N = 50), plus the large-swarm cases (N = 1000 is meant to take
under 5 minutes, N = 3000 longer) and the decentralization cases (N = 1000 end to end is meant to
take under 10 minutes); run it on an otherwise idle machine.
The exit status is 1 when any benchmark failed (its section then says so and names its log).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BENCHES = ROOT / "benches"

# set in every child's environment, so they hold before NumPy (or rfswarm) is imported there
THREAD_VARS = {
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "RAYON_NUM_THREADS": "1",
}

# name -> (script, full-run arguments, quick-run arguments); "{json}" and "{dir}" are filled in
PLAN = {
    "rfs_cost": (
        "bench_rfs_cost.py",
        ["--json", "{json}"],
        ["--json", "{json}", "--sizes", "12", "--repeat", "1"],
    ),
    "solvers": (
        "bench_solvers.py",
        ["--json", "{json}"],
        ["--json", "{json}", "--sizes", "12", "--repeat", "1", "--path-gammas", "2"],
    ),
    "mass_spring": (
        "mass_spring.py",
        ["--out", "{dir}/mass_spring", "--no-plot"],
        ["--out", "{dir}/mass_spring", "--no-plot", "--N", "10", "--num-gammas", "5"],
    ),
    "ilqr": (
        "bench_ilqr.py",
        ["--json", "{json}"],
        [
            "--json",
            "{json}",
            "--iters",
            "1",
            "--sizes-rust",
            "12",
            "--repeat",
            "1",
            "--skip-ref-50",
        ],
    ),
    "phd": (
        "bench_phd.py",
        ["--out", "{json}"],
        ["--out", "{json}", "--sizes", "10", "100", "--scans", "10", "--repeat", "1"],
    ),
    "large": (
        "bench_large.py",
        ["--json", "{json}"],
        [
            "--json",
            "{json}",
            "--sizes",
            "48",
            "100",
            "--dense-sizes",
            "24",
            "--fit-min-n",
            "48",
            "--plot",
            "{dir}/large_swarm_scaling.png",
        ],
    ),
    # full run: the figure goes to its default, docs/figures/decentralize_scaling.png (as "large")
    "decentralize": (
        "bench_decentralize.py",
        ["--json", "{json}"],
        [
            "--json",
            "{json}",
            "--sizes",
            "12",
            "48",
            "--plot",
            "{dir}/decentralize_scaling.png",
        ],
    ),
}

# the benchmarks whose cases run the core on every core (they drop RAYON_NUM_THREADS themselves)
ALL_CORES = ("large", "decentralize")

VERSIONS = """
import json, platform
out = {"python": platform.python_version(), "implementation": platform.python_implementation()}
for mod in ("numpy", "scipy", "stonesoup", "rfswarm"):
    try:
        out[mod] = __import__(mod).__version__
    except Exception as exc:  # reported, not fatal
        out[mod] = f"unavailable ({type(exc).__name__})"
try:
    import rfswarm
    out["rayon_threads"] = rfswarm.threads()
except Exception:
    pass
try:
    import numpy
    cfg = numpy.show_config(mode="dicts")
    blas = cfg.get("Build Dependencies", {}).get("blas", {})
    out["blas"] = " ".join(str(blas.get(k, "")) for k in ("name", "version")).strip()
except Exception:
    pass
print(json.dumps(out))
"""


# ------------------------------------------------------------------------------------------------
# running
# ------------------------------------------------------------------------------------------------


def child_env() -> dict:
    env = dict(os.environ)
    env.update(THREAD_VARS)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def run_bench(name: str, quick: bool, work: Path) -> dict:
    """Run one benchmark script; returns its command, wall time, exit status, log and outputs."""
    script, full, quick_args = PLAN[name]
    json_path = work / f"{name}.json"
    args = [a.format(json=json_path, dir=work) for a in (quick_args if quick else full)]
    cmd = [sys.executable, str(BENCHES / script), *args]
    log = work / f"{name}.log"
    print(
        f"[run_all] {name}: {' '.join(shlex.quote(c) for c in cmd[1:])}",
        file=sys.stderr,
        flush=True,
    )
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.run(
            cmd,
            cwd=ROOT,
            env=child_env(),
            stdout=fh,
            stderr=subprocess.STDOUT,
            check=False,
        )
    wall = time.perf_counter() - t0
    status = "ok" if proc.returncode == 0 else f"failed (exit status {proc.returncode})"
    print(f"[run_all] {name}: {status} in {wall:.0f} s", file=sys.stderr, flush=True)
    shown = [f"benches/{script}", *(a.replace(str(work), "DIR") for a in args)]
    return dict(
        name=name,
        command="python " + " ".join(shlex.quote(c) for c in shown),
        wall_s=wall,
        returncode=proc.returncode,
        log=log,
        json=json_path,
        work=work,
    )


def versions() -> dict:
    out = subprocess.run(
        [sys.executable, "-c", VERSIONS],
        cwd=ROOT,
        env=child_env(),
        capture_output=True,
        text=True,
        check=False,
    )
    try:
        return json.loads(out.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        return {"python": platform.python_version()}


def cpu_info() -> dict:
    """CPU model, family/model, vector extensions and core counts from /proc/cpuinfo (Linux)."""
    info = {"model": platform.processor() or platform.machine(), "logical": os.cpu_count()}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return info
    first = text.split("\n\n", 1)[0]
    fields = {}
    for line in first.splitlines():
        if ":" in line:
            k, v = line.split(":", 1)
            fields[k.strip()] = v.strip()
    info["model"] = fields.get("model name", info["model"])
    if "cpu family" in fields:
        info["family_model"] = f"family {fields['cpu family']}, model {fields.get('model', '?')}"
    flags = set(fields.get("flags", "").split())
    info["simd"] = [f for f in ("avx2", "fma", "avx512f") if f in flags]
    info["hypervisor"] = "hypervisor" in flags
    blocks = [dict(_kv(ln) for ln in b.splitlines() if ":" in ln) for b in text.split("\n\n")]
    cores = {(blk.get("physical id"), blk.get("core id")) for blk in blocks if blk}
    info["physical"] = len(cores) if cores and None not in {c[1] for c in cores} else None
    try:
        mem = Path("/proc/meminfo").read_text().splitlines()[0].split()
        info["memory_gb"] = int(mem[1]) / 2**20
    except (OSError, IndexError, ValueError):
        pass
    return info


def _kv(line: str) -> tuple:
    k, v = line.split(":", 1)
    return k.strip(), v.strip()


# ------------------------------------------------------------------------------------------------
# formatting
# ------------------------------------------------------------------------------------------------


def g(x, spec: str = ".3g") -> str:
    if x is None:
        return "—"
    try:
        return format(x, spec)
    except (TypeError, ValueError):
        return str(x)


def ratio(x) -> str:
    if x is None:
        return "—"
    return f"{x:.0f}×" if x >= 100 else f"{x:.1f}×"


def table(header: list, rows: list, align: list) -> list:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join(align) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def load_json(run: dict):
    with open(run["json"]) as fh:
        return json.load(fh)


def section_rfs_cost(run: dict) -> list:
    data = load_json(run)
    rows = []
    for r in data["results"]:
        rows.append(
            [
                str(r["N"]),
                r["covariances"],
                "value" if r["derivatives"] == 0 else "value + ∇ + ∇²",
                g(r["rust_ms"], ".4g"),
                g(r["numpy_ms"], ".4g"),
                ratio(r["ratio"]),
            ]
        )
    meta = data.get("meta", {})
    return [
        "6-D mixtures, f and g with N components each, α = 0.5; the baseline is the vectorized",
        "NumPy implementation `tests/reference/rfs_cost_vectorized.py`. Value, gradient and",
        "Hessian agree to 10⁻⁸ (norm-relative) before timing; each time is the best of",
        f"{meta.get('repeat', '?')} runs of an",
        "auto-ranged loop (≥ 0.2 s per run), in ms per call.",
        "",
        *table(
            ["N", "covariances", "output", "rfswarm ms", "NumPy ms", "NumPy / rfswarm"],
            rows,
            ["---:", ":---", ":---", "---:", "---:", "---:"],
        ),
    ]


def section_solvers(run: dict) -> list:
    data = load_json(run)
    out = []
    if data.get("solvers"):
        names = {
            "dlqr": "`dlqr` (SciPy `solve_discrete_are`)",
            "lqr": "`lqr` (SciPy `solve_continuous_are`)",
            "solve_sylvester, mixed spectra": "`solve_sylvester`, mixed spectra (real Schur)",
            "solve_continuous_lyapunov, mixed spectra": (
                "`solve_continuous_lyapunov`, mixed spectra (real Schur)"
            ),
        }
        rows = [
            [
                names.get(r["solver"], f"`{r['solver']}`"),
                str(r["n"]),
                g(r["rust_s"] * 1e3, ".4g"),
                g(r["scipy_s"] * 1e3, ".4g"),
                ratio(r["ratio"]),
                f"{r['residual_rust']:.1e} / {r['residual_scipy']:.1e}",
            ]
            for r in data["solvers"]
        ]
        out += [
            "Random well-conditioned problems (spectral radius 0.9, abscissa −0.5, mildly",
            "unstable open loops for the Riccati equations; *mixed spectra*: Gaussian matrices with",
            "eigenvalues on both sides of the imaginary axis, solved by Bartels–Stewart on the",
            "real Schur form). Both backward errors ≤ 10⁻¹⁰ and the",
            "solutions (the gains, for",
            "Riccati) agreeing to 10⁻⁶ before timing; best of the repeats, ms per call.",
            "",
            *table(
                [
                    "solver",
                    "n",
                    "rfswarm ms",
                    "SciPy ms",
                    "SciPy / rfswarm",
                    "backward error rfswarm / SciPy",
                ],
                rows,
                [":---", "---:", "---:", "---:", "---:", "---:"],
            ),
        ]
    if data.get("paths"):
        rows, methods = [], []
        for r in data["paths"]:
            agree = r.get("agree")
            if "reference_s" in r:
                rows.append(
                    [
                        r["problem"],
                        str(r["n_gammas"]),
                        g(r["rust_s"], ".3g"),
                        g(r.get("reference_s"), ".3g"),
                        ratio(r.get("ratio")),
                        "—"
                        if agree is None
                        else (f"yes, {r['compared_gammas']} γ" if agree else "NO"),
                    ]
                )
            if "newton_s" in r:
                a, n = r["admm"], r["newton"]
                diff = max(abs(x - y) for x, y in zip(a["nnz"], n["nnz"]))
                methods.append(
                    [
                        r["problem"],
                        str(r["n_gammas"]),
                        g(r["rust_s"], ".3g"),
                        f"{a['steps']} / {a['converged']}",
                        g(a["optimality_max"], ".1e"),
                        g(r["newton_s"], ".3g"),
                        f"{n['steps']} / {n['converged']}",
                        g(n["optimality_max"], ".1e"),
                        ratio(r["speedup"]),
                        f"{a['nnz'][-1]} / {n['nnz'][-1]}",
                        str(diff),
                    ]
                )
        out += [
            "",
            "**Sparse-LQR γ paths, ADMM** (discrete time, weighted ℓ1, warm-started, every gain",
            "polished), against the NumPy/SciPy reference of the same algorithm",
            "(`tests/reference/sparse_lqr.py`); the same",
            "pattern and J to 10⁻⁶ on every γ where both converged:",
            "",
            *table(
                [
                    "problem",
                    "γ values",
                    "rfswarm s",
                    "NumPy reference s",
                    "reference / rfswarm",
                    "agree",
                ],
                rows,
                [":---", "---:", "---:", "---:", "---:", ":---"],
            ),
            "",
            "**Sparse-LQR γ paths, ADMM against proximal Newton** (`sparse_lqr(method=...)`, the",
            "same γ, one run; steps: ADMM iterations or Newton steps summed over the path, and the",
            "γ values whose method converged; optimality: the largest relative subgradient",
            "residual of the unpolished gains; last nnz: at the largest γ; the largest difference",
            "of nnz at one γ):",
            "",
            *table(
                [
                    "problem",
                    "γ values",
                    "ADMM s",
                    "steps / conv.",
                    "optimality",
                    "Newton s",
                    "steps / conv.",
                    "optimality",
                    "ADMM / Newton",
                    "last nnz A / N",
                    "max Δnnz",
                ],
                methods,
                [":---"] + ["---:"] * 10,
            ),
        ]
    return out


def section_mass_spring(run: dict) -> list:
    log = run["log"].read_text()
    m = re.search(r"mass.spring N = (\d+): (\d+) states.*?(\d+) γ values in ([\d.]+) s", log)
    csv_path = run["work"] / "mass_spring.csv"
    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    last = rows[-1]
    n, states, n_g, secs = m.groups() if m else ("?", "?", str(len(rows)), "?")
    return [
        f"Lin, Fardad & Jovanović's mass–spring system, N = {n} masses ({states} states),",
        "continuous time,",
        "weighted ℓ1, proximal Newton (the default method), ≤ 100 steps per γ, rfswarm alone",
        "(both methods side by side on the discretized system: the solvers section):",
        "",
        *table(
            ["γ values", "rfswarm s", "largest γ", "nnz(F) / nnz(F_c)", "loss (J − J_c)/J_c"],
            [
                [
                    n_g,
                    secs,
                    g(float(last["gamma"]), ".3g"),
                    f"{float(last['card_percent']):.2f} %",
                    f"{float(last['loss_percent']):.2f} %",
                ]
            ],
            ["---:", "---:", "---:", "---:", "---:"],
        ),
    ]


def section_ilqr(run: dict) -> list:
    data = load_json(run)
    side = [
        [
            str(r["N"]),
            str(r["T"]),
            str(r["iterations"]),
            g(r["rust_s_per_iter"], ".4g"),
            g(r["numpy_s_per_iter"], ".4g"),
            ratio(r["ratio"]),
            f"{r['max_rel_err']:.0e}",
        ]
        for r in data["side_by_side"]
    ]
    alone = [
        [
            str(r["N"]),
            str(r["iterations"]),
            g(r["rust_s_per_iter"], ".4g"),
            g(r["peak_rss_mb"], ".0f"),
            g(r["gains_mb"], ".0f"),
        ]
        for r in data["rust_alone"]
    ]
    out = [
        "The paper's rotating star (`rfswarm.scenarios.star_formation`, dt = 10 s, T = 240).",
        "Both sides run the same iterations from the same warm start (tolerances zero) and agree",
        "on controls and gains before timing; the NumPy reference (`tests/reference/ilqr.py`)",
        "uses dense swarm matrices and the vectorized NumPy RFS cost. Seconds per iteration",
        "(Rust best of the repeats, NumPy one run):",
        "",
        *table(
            [
                "agents",
                "T",
                "iterations",
                "rfswarm s/iter",
                "NumPy s/iter",
                "NumPy / rfswarm",
                "max rel. diff",
            ],
            side,
            ["---:", "---:", "---:", "---:", "---:", "---:", "---:"],
        ),
    ]
    if alone:
        out += [
            "",
            "The core alone, each size in a fresh process (peak resident memory of the whole",
            "process; the",
            "gains are T·(3N)·(6N)·8 bytes):",
            "",
            *table(
                ["agents", "iterations", "s/iter", "peak RSS MB", "gains MB"],
                alone,
                ["---:", "---:", "---:", "---:", "---:"],
            ),
        ]
    return out


def section_phd(run: dict) -> list:
    data = load_json(run)
    rows = []
    for r in data["results"]:
        rf, nu, ss = r.get("rfswarm"), r.get("numpy"), r.get("stonesoup")
        ss_t = "—"
        ss_o = "—"
        if ss:
            fewer = ss["scans"] < r["scans"]
            ss_t = g(ss["ms_per_scan"], ".4g") + (f" ({ss['scans']} scans)" if fewer else "")
            ss_o = g(ss["mean_ospa"], ".3f")
            if ss["scans"] < r["scans"] and rf and "mean_ospa_first_stonesoup_scans" in rf:
                ss_o += f" (rfswarm, same scans: {rf['mean_ospa_first_stonesoup_scans']:.3f})"
        rows.append(
            [
                str(r["N"]),
                g(rf and rf["ms_per_scan"], ".4g"),
                g(nu and nu["ms_per_scan"], ".4g"),
                ss_t,
                ratio(r.get("numpy_over_rfswarm")),
                ratio(r.get("stonesoup_over_rfswarm")),
                f"{g(rf and rf['mean_ospa'], '.3f')} / {g(nu and nu['mean_ospa'], '.3f')} / {ss_o}",
            ]
        )
    meta = data.get("meta", {})
    scans = data["results"][0]["scans"] if data["results"] else "?"
    agree = max((r.get("agreement_max_rel", 0.0) for r in data["results"]), default=float("nan"))
    return [
        "`rfswarm.targets.constant_velocity_3d(N)`: 6-state constant velocity, 3-D position",
        f"measurements, p_d = 0.98, p_s = 0.99, 10 clutter points per scan, {scans} scans; for",
        "every filter the same χ² gate",
        f"P_G = {meta.get('gate_probability', 0.9999)}, T = {meta.get('prune_threshold', 1e-5):g}, "
        f"U = {meta.get('merge_threshold', 4.0):g}, J_max = 2N + 100. Baselines: the",
        "vectorized NumPy filter `tests/reference/phd_vectorized.py` (cKDTree candidate search)",
        f"and Stone Soup {meta.get('stonesoup') or '(not installed)'} with k-d-tree gating.",
        "rfswarm and NumPy agree on every scan",
        f"to {agree:.0e} before timing. Median ms per scan (after the first 3), best of "
        f"{meta.get('repeat', '?')} runs of a fresh filter; OSPA c = 10 m, p = 2, on positions.",
        "",
        *table(
            [
                "targets",
                "rfswarm ms",
                "NumPy ms",
                "Stone Soup ms",
                "NumPy / rfswarm",
                "Stone Soup / rfswarm",
                "OSPA rfswarm / NumPy / Stone Soup",
            ],
            rows,
            ["---:", "---:", "---:", "---:", "---:", "---:", ":---"],
        ),
    ]


def section_large(run: dict) -> list:
    data = load_json(run)
    meta, rows = data.get("meta", {}), data["results"]
    done = [r for r in rows if "error" not in r]
    threads = sorted({r["threads"] for r in done})
    threads_s = "/".join(map(str, threads)) or "?"
    table_rows = []
    for r in rows:
        if "error" in r:
            table_rows.append([str(r["N"]), r["method"], "—", f"failed ({r['error']})", *["—"] * 9])
            continue
        table_rows.append(
            [
                str(r["N"]),
                r["method"],
                str(r["threads"]),
                g(r["build_s"]),
                g(r["warm_start_s"]),
                g(r["solve_s"]),
                g(r["total_s"]),
                str(r["iterations"]),
                "—" if r.get("cg_iterations") is None else str(r["cg_iterations"]),
                g(r.get("s_per_iter"), ".3g"),
                g(r["peak_rss_mb"], ".0f"),
                g(r["ospa_cm"], ".3g"),
                "yes" if r["converged"] else "**no**",
            ]
        )
    tol = g(meta.get("tol", 1e-9), "g").replace("e-0", "e-")
    pool = "`--threads`" if meta.get("threads_option") else "every core of the machine"
    out = [
        "`rfswarm.scenarios.ring_formation(N)` (concentric rings 3 m apart, dt = 10 s, 40 min:",
        f"T = {meta.get('T', 240)}), solved by `rfs_ilqr(method='sparse', tol={tol})`",
        "(trust-region Newton–CG on the controls) and, where it is feasible, by the dense iLQR",
        "(O(N³) per step), both from the assignment warm start with the default stopping rules,",
        "each case in a fresh process. Unlike the rest of this page the core's rayon pool runs on",
        f"**{threads_s} threads** ({pool}; BLAS on one). Build = the scenario",
        "and the core's prepared problem; total = build + warm start + solve; s/iteration =",
        "solve / iterations; peak MB = the peak resident set size of the case's process (`ru_maxrss`);",
        f"OSPA (c = {meta.get('ospa_c', 1.0):g} m, p = {meta.get('ospa_p', 2)}) between the",
        "agents' final positions and the desired ones at the last step.",
        "",
        *table(
            [
                "N",
                "method",
                "threads",
                "build s",
                "warm start s",
                "solve s",
                "total s",
                "iterations",
                "CG",
                "s/iteration",
                "peak MB",
                "OSPA cm",
                "converged",
            ],
            table_rows,
            ["---:", ":---", "---:", *["---:"] * 9, ":---"],
        ),
    ]
    if data.get("ratios"):
        out += [
            "",
            "Dense over sparse at the same N (the final costs agree to the relative difference",
            "shown):",
            "",
            *table(
                ["N", "solve", "s/iteration", "total", "peak memory", "final cost rel. diff"],
                [
                    [
                        str(r["N"]),
                        ratio(r["solve"]),
                        ratio(r["s_per_iter"]),
                        ratio(r["total"]),
                        ratio(r["peak_rss"]),
                        f"{r['cost_rel_diff']:.1e}",
                    ]
                    for r in data["ratios"]
                ],
                ["---:", "---:", "---:", "---:", "---:", "---:"],
            ),
        ]
    fit = data.get("fit", {})
    out.append("")
    if fit.get("s_per_iter"):
        sizes = ", ".join(map(str, fit["s_per_iter"]["sizes"]))
        line = (
            f"The sparse time per iteration grows as **N^{fit['exponent']:.2f}** (least squares on"
            f" log–log over N = {sizes})"
        )
        if fit.get("total_s"):
            line += f", the total time as N^{fit['total_exponent']:.2f}"
        out.append(line + ".")
    else:
        out.append(
            "No exponent was fitted (fewer than two sparse sizes with N ≥ "
            f"{meta.get('fit_min_n', 100)})."
        )
    plot = meta.get("plot")
    if plot:
        try:
            rel = Path(plot).relative_to(ROOT / "docs")
            out.append(f"Log–log plot: [`docs/{rel}`]({rel}).")
        except ValueError:
            out.append(
                "The log–log plot went to the run's directory (`--keep DIR` keeps it) as "
                f"`{Path(plot).name}`."
            )
    targets = data.get("targets", {})
    out += [
        "",
        f"Targets: at N = {targets.get('N', 1000)}, T = 240, converged with OSPA < "
        f"{targets.get('ospa_cm', 5.0):g} cm in under {targets.get('total_s', 300.0) / 60:g} min "
        f"(total) and {targets.get('peak_mb', 4096.0) / 1024:g} GB (peak); at N = "
        f"{targets.get('small_N', 100)} under {targets.get('small_total_s', 10.0):g} s (total);",
        f"the time per iteration growing no faster than about N^{targets.get('exponent', 1.2):g}.",
    ]
    checks = targets.get("checks", [])
    if checks:
        ran, missing = [], []
        for c in checks:
            if c["met"] is None:
                missing.append(c["target"])
                continue
            v = c["value"]
            spec = ".2f" if "N^" in c["target"] else ".4g"
            shown = "" if isinstance(v, bool) else f" ({g(v, spec)})"
            ran.append(f"{c['target']}{shown}: {'met' if c['met'] else '**not met**'}")
        if missing:
            ran.append("not run (no such case): " + ", ".join(missing))
        out.append("In this run: " + "; ".join(ran) + ".")
    return out


def _loss(x) -> str:
    if x is None:
        return "∞"
    return "0" if x == 0 else f"{x:.2e}"


def _loss_error(x) -> str:
    if x is None:
        return "—"
    return "0" if x == 0 else f"{x:.1e}"


def _sizes(ns) -> str:
    return ", ".join(map(str, sorted(ns))) or "none"


def section_decentralize(run: dict) -> list:
    data = load_json(run)
    meta, rows = data.get("meta", {}), data["results"]
    done = [r for r in rows if "error" not in r]
    threads = sorted({r["threads"] for r in done})
    threads_s = "/".join(map(str, threads)) or "?"
    pool = "`--threads`" if meta.get("threads_option") else "every core of the machine"
    admm_sizes = meta.get("admm_sizes", [12, 48])
    hops = meta.get("hops", [2, 1, 0])
    cmax = next((r["centralized_max_states"] for r in done), 1200)

    runs_rows, case_rows = [], []
    for r in rows:
        if "error" in r:
            runs_rows.append([str(r["N"]), r["method"], f"failed ({r['error']})", *["—"] * 8])
            case_rows.append([str(r["N"]), r["method"], f"failed ({r['error']})", *["—"] * 8])
            continue
        t = r["timings"]
        design = t.get("local_design", t.get("sparse_lqr"))
        runs_rows.append(
            [
                str(r["N"]),
                r["method"],
                f"{g(r['ilqr_s'])} ({r['ilqr_method']}, {r['ilqr_iterations']} it."
                + ("" if r["ilqr_converged"] else ", **not converged**")
                + ")",
                g(t.get("quadratize")),
                g(design),
                g(t.get("closed_loop")),
                g(r["decentralize_s"]),
                g(r["end_to_end_s"]),
                g(r["peak_rss_mb"], ".0f"),
                r["reference"],
                str(r["threads"]),
            ]
        )
        for i, c in enumerate(r["cases"]):
            hg = f"hops {c['hops']}" if c["hops"] is not None else f"γ {g(c['gamma'], '.3g')}"
            name = c["name"] if r["method"] == "admm" else " · ".join([c["name"], *c["named"]])
            if r["method"] == "local" and c["name"] == "centralized":
                name, hg = "centralized", "—"
            case_rows.append(
                [
                    str(r["N"]),
                    r["method"],
                    name,
                    hg,
                    g(c["nnz_per_agent"], ".4g"),
                    _loss(c["loss"]),
                    _loss_error(c["loss_error"]),
                    g(c["stability_margin"], ".4g")
                    + ("" if c["stabilizing"] else " **not stabilizing**"),
                    g(c["formation_error_cm"], ".3g"),
                    g(r["decentralize_s"]) if i == 0 else "",
                    g(r["peak_rss_mb"], ".0f") if i == 0 else "",
                ]
            )

    out = [
        "`rfswarm.decentralize(problem, method=..., ilqr_solution=sol, simulate=True)` on the",
        "paper's rotating star (`rfswarm.scenarios.star_formation`, N = 12) and on",
        "`rfswarm.scenarios.ring_formation(N)` above (dt = 10 s, 40 min: T = 240), each",
        "(N, method) in a fresh process: the problem, the iLQR solve (`rfs_ilqr`, method `auto`:",
        "dense up to 24 agents, the structured solver above; `dense` for the ADMM path, which",
        "needs the gains), then the decentralization with the closed loops of every stabilizing",
        "gain flown on the agents. `local` is the localized design (agent i's gain row from the",
        "LQR problem of its neighbours within `hops` edges, hops ∈",
        f"{{{', '.join(map(str, hops))}}}; hops = 0 is the fully decentralized gain), `admm` the",
        "paper's sparse-LQR γ path on the dense quadratized problem (solved by proximal Newton,"
        " `path_method` default; both solvers side by side in the solvers section). "
        + (
            f"The γ path runs at N = {_sizes(admm_sizes)} only (`--admm-sizes` adds sizes):"
            if admm_sizes
            else "The γ path was not run (`--admm-sizes` with no sizes):"
        ),
        "every step solves dense 6N-state Lyapunov equations, so its cost grows as N³, and it is",
        "not run above 48 agents by default. Like the",
        f"large-swarm section, the core's rayon pool runs on **{threads_s} threads** ({pool}; BLAS",
        "on one). Decentralization = `timings['total'] − timings['ilqr']` (quadratization,",
        "design, certificates and closed loops); end to end = building the problem + iLQR +",
        "decentralization; peak MB = the peak resident set size of the case's process",
        "(`ru_maxrss`).",
        "",
        *table(
            [
                "N",
                "method",
                "iLQR s",
                "quadratize s",
                "design s",
                "closed loops s",
                "decentralization s",
                "end to end s",
                "peak MB",
                "reference",
                "threads",
            ],
            runs_rows,
            ["---:", ":---", "---:", *["---:"] * 6, ":---", "---:"],
        ),
        "",
        "Every gain (local: the centralized one where it is computed and each `hops`, with the",
        "names `named_cases()` gives them; ADMM: the named centralized, localized — nnz ratio",
        "nearest 30.2 % — and decentralized gains of the path, the smallest γ with a",
        "block-diagonal gain). Margin = 1 − ρ(A − BF); formation error = OSPA (c = 10 m, p = 2)",
        "of the agents' final positions in the flown closed loop; time and peak memory are the",
        "(N, method) run's, on its first row:",
        "",
        *table(
            [
                "N",
                "method",
                "case",
                "hops/γ",
                "nnz/agent",
                "loss",
                "loss error",
                "margin",
                "formation error cm",
                "time s",
                "peak MB",
            ],
            case_rows,
            ["---:", ":---", ":---", *["---:"] * 8],
        ),
        "",
    ]
    refs = {}
    for r in done:
        refs.setdefault(r["reference"], []).append(r["N"])
    ref_text = "; ".join(
        f"{'the centralized gain' if k == 'centralized' else f'`{k}`'} at N = {_sizes(set(v))}"
        for k, v in sorted(refs.items(), key=lambda kv: min(kv[1]))
    )
    probed = sorted({r["N"] for r in done for c in r["cases"] if c["J_method"] == "probing"})
    line = (
        f"The loss is J/J_ref − 1 with J = trace P of the closed loop on the quadratized problem."
        f" J_ref is the centralized gain's where it is computed — the dense DARE, up to {cmax}"
        f" states, i.e. N ≤ {cmax // 6} — and otherwise the widest localized gain's (hops ="
        f" {max(hops)}); in this run: {ref_text or 'no case'}. J is exact (Lyapunov) up to"
        f" {cmax} states and a probing estimate above"
        + (f" (N = {_sizes(probed)} here)" if probed else "")
        + "; the loss error propagates the estimate's error of the gain and of the reference"
        " (0: exact). A loss of order 10⁻¹⁶ or below zero is rounding."
    )
    mism = [c["execution_mismatch"] for r in done for c in r["cases"]]
    mism = [m for m in mism if m is not None]
    if mism:
        line += (
            " Executed per agent (each reading only its in-neighbours' states), every flown gain"
            f" matches the swarm law to {max(mism):.1e} (largest |u_agent − u_swarm|)."
        )
    out.append(line)

    comp = [c for c in data.get("comparison", []) if c.get("local") and c.get("admm")]
    for c in comp:
        lo, ad = c["local"], c["admm"]
        same = lo["nnz_per_agent"] == ad["nnz_per_agent"]
        out += [
            "",
            f"**{c['N']} agents, local against ADMM at the same block-diagonal pattern** (no",
            "inter-agent link: each agent reads only its own state). The local hops = 0 gain",
            "solves each agent's own 6-state LQR problem (full 3×6 blocks); the ADMM gain is the",
            f"path's smallest block-diagonal γ ({g(ad['gamma'], '.3g')})"
            + (
                "."
                if same
                else f", which also prunes entries inside the blocks ({g(ad['nnz_per_agent'])}"
                f" against {g(lo['nnz_per_agent'])} per agent)."
            )
            + (
                f" Both losses are relative to the centralized gain of the same problem (the two"
                f" quadratizations' J_c agree to {c['J_ref_rel_diff']:.0e}, relative)."
                if c.get("same_reference") and c.get("J_ref_rel_diff") is not None
                else ""
            ),
            "",
            *table(
                [
                    "method",
                    "gain",
                    "nnz/agent",
                    "loss",
                    "margin",
                    "formation error cm",
                    "decentralization s",
                ],
                [
                    [
                        "local",
                        "hops 0",
                        g(lo["nnz_per_agent"], ".4g"),
                        _loss(lo["loss"]),
                        g(lo["stability_margin"], ".4g"),
                        g(lo["formation_error_cm"], ".3g"),
                        g(c["local_s"]),
                    ],
                    [
                        "admm",
                        f"γ {g(ad['gamma'], '.3g')}",
                        g(ad["nnz_per_agent"], ".4g"),
                        _loss(ad["loss"]),
                        g(ad["stability_margin"], ".4g"),
                        g(ad["formation_error_cm"], ".3g"),
                        g(c["admm_s"]),
                    ],
                ],
                [":---", ":---", "---:", "---:", "---:", "---:", "---:"],
            ),
            "",
            f"The local design is {ratio(c['time_ratio'])} faster here"
            + (
                f" and its loss {ratio(ad['loss'] / lo['loss'])} lower"
                if lo["loss"] and ad["loss"] and ad["loss"] > lo["loss"]
                else (
                    f" and its loss {ratio(lo['loss'] / ad['loss'])} higher"
                    if lo["loss"] and ad["loss"]
                    else ""
                )
            )
            + ".",
        ]
    if not comp:
        out += ["", "No N ran both methods (`--admm-sizes`), so there is no local–ADMM comparison."]

    plot = meta.get("plot")
    if plot:
        out.append("")
        try:
            rel = Path(plot).relative_to(ROOT / "docs")
            out.append(f"Time against N and loss against nnz per agent: [`docs/{rel}`]({rel}).")
        except ValueError:
            out.append(
                "The figure (time against N, loss against nnz per agent) went to the run's"
                f" directory (`--keep DIR` keeps it) as `{Path(plot).name}`."
            )
    targets = data.get("targets", {})
    out += [
        "",
        f"Target: N = {targets.get('N', 1000)} end to end (iLQR + decentralization + closed loops;"
        f" here also building the problem) under {targets.get('total_s', 600.0) / 60:g} minutes"
        f" and {targets.get('peak_mb', 8192.0) / 1024:g} GB (peak), every gain stabilizing,"
        f" formation error under {targets.get('formation_cm', 5.0):g} cm (every flown gain).",
    ]
    checks = targets.get("checks", [])
    if checks:
        ran, missing = [], []
        for c in checks:
            if c["met"] is None:
                missing.append(c["target"])
                continue
            v = c["value"]
            shown = "" if v is None or isinstance(v, bool) else f" ({g(v, '.4g')})"
            ran.append(f"{c['target']}{shown}: {'met' if c['met'] else '**not met**'}")
        if missing:
            ran.append("not run (no such case): " + ", ".join(missing))
        out.append("In this run: " + "; ".join(ran) + ".")
    return out


SECTIONS = {
    "rfs_cost": ("RFS cost", section_rfs_cost),
    "solvers": ("Lyapunov, Sylvester and Riccati solvers; sparse-LQR γ paths", section_solvers),
    "mass_spring": ("Sparse LQR: Lin et al.'s mass–spring example", section_mass_spring),
    "ilqr": ("iLQR", section_ilqr),
    "phd": ("GM-PHD filter", section_phd),
    "large": ("Large swarms: structured iLQR", section_large),
    "decentralize": (
        "Decentralization at scale: localized gains and the sparse-LQR γ path",
        section_decentralize,
    ),
}

# how the machine lines and the introduction name the sections of ALL_CORES
ALL_CORE_TITLES = {"large": "large-swarm", "decentralize": "decentralization"}


def machine_lines(cpu: dict, ver: dict, all_cores: tuple = ()) -> list:
    simd = ", ".join(s.upper() for s in cpu.get("simd", [])) or "no AVX2"
    if "avx512f" not in cpu.get("simd", []):
        simd += ", no AVX-512"
    cores = f"{cpu.get('logical')} logical CPUs"
    if cpu.get("physical"):
        cores += f" ({cpu['physical']} cores)"
    lines = [
        f"- CPU: {cpu.get('model')}"
        + (f" ({cpu['family_model']})" if cpu.get("family_model") else "")
        + f"; {simd}; {cores}"
        + ("; virtual machine" if cpu.get("hypervisor") else ""),
    ]
    if cpu.get("memory_gb"):
        lines.append(f"- Memory: {cpu['memory_gb']:.1f} GiB")
    lines.append(f"- OS: {platform.system()} {platform.release()} ({platform.machine()})")
    lines.append(
        f"- Python {ver.get('python')}, NumPy {ver.get('numpy')}"
        + (f" ({ver['blas']})" if ver.get("blas") else "")
        + f", SciPy {ver.get('scipy')}, Stone Soup {ver.get('stonesoup')}"
        + f", rfswarm {ver.get('rfswarm')}"
    )
    pinned = ", ".join(f"`{k}={v}`" for k, v in THREAD_VARS.items())
    pool = f" (rfswarm.threads() = {ver['rayon_threads']})" if "rayon_threads" in ver else ""
    lines.append(
        f"- Threads: {pinned} in every benchmark's environment{pool}"
        + (
            f"; the {' and '.join(ALL_CORE_TITLES[n] for n in all_cores)} cases run the core on "
            f"every core (see {'that section' if len(all_cores) == 1 else 'those sections'})"
            if all_cores
            else ""
        )
    )
    return lines


def render(runs: list, cpu: dict, ver: dict, argv: list, quick: bool, total_s: float) -> str:
    cmd = "python benches/run_all.py" + "".join(" " + shlex.quote(a) for a in argv)
    out = ["# Benchmarks", ""]
    ran = {r["name"] for r in runs}
    all_cores = tuple(n for n in ALL_CORES if n in ran)
    out += [
        f"Generated by `{cmd}` on {datetime.date.today().isoformat()} "
        f"({total_s / 60:.0f} min); regenerate it with the same command rather than editing it.",
        "",
    ]
    if quick:
        out += [
            "**A `--quick` run: small sizes and single repeats, a smoke test of the benchmarks —",
            "not numbers to",
            "quote.**",
            "",
        ]
    out += [
        "rfswarm's Rust core (release build) against NumPy, SciPy and Stone Soup, side by side in",
        "one run of each benchmark; every side single-threaded"
        + (
            f" (but for the {' and '.join(ALL_CORE_TITLES[n] for n in all_cores)} "
            f"section{'' if len(all_cores) == 1 else 's'})"
            if all_cores
            else ""
        )
        + "; results checked to agree before",
        "anything is timed;",
        "ratio = baseline time / rfswarm time in the same run.",
        "",
        "## Machine",
        "",
        *machine_lines(cpu, ver, all_cores),
        "",
    ]
    for run in runs:
        title, fn = SECTIONS[run["name"]]
        out += [f"## {title}", ""]
        if run["returncode"] != 0:
            out += [f"Failed (exit status {run['returncode']}); the log is `{run['log']}`.", ""]
        else:
            try:
                out += fn(run)
            except (OSError, KeyError, ValueError, IndexError, TypeError, AttributeError) as exc:
                out += [
                    f"Results could not be read ({type(exc).__name__}: {exc});",
                    f"the log is `{run['log']}`.",
                ]
            out.append("")
        out += [f"`{run['command']}` ({run['wall_s']:.0f} s)", ""]
    out += [
        "The Rust kernels alone: `cargo bench -p rfswarm` (criterion; `--bench rfs_cost`,",
        "`phd_scan`,",
        "`onboard`).",
    ]
    return "\n".join(reflow(out)) + "\n"


def reflow(lines: list, width: int = 100) -> list:
    """Joins the prose lines of each paragraph and wraps them at ``width`` (tables, headings, list
    items and blank lines are kept as they are)."""
    out, para = [], []

    def flush():
        if para:
            text = " ".join(p.strip() for p in para)
            out.extend(textwrap.wrap(text, width, break_long_words=False, break_on_hyphens=False))
            para.clear()

    for line in lines:
        if not line.strip() or line.startswith(("|", "#", "- ", "`python ")):
            flush()
            out.append(line)
        else:
            para.append(line)
    flush()
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    raw = argparse.RawDescriptionHelpFormatter
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=raw)
    ap.add_argument("--quick", action="store_true", help="small sizes, one repeat: a smoke test")
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help="Markdown file (default docs/benchmarks.md; --quick: out/benchmarks-quick.md)",
    )
    ap.add_argument(
        "--only",
        nargs="+",
        choices=list(PLAN),
        metavar="NAME",
        help=f"a subset of {list(PLAN)}",
    )
    ap.add_argument(
        "--keep",
        type=Path,
        default=None,
        help="keep the benchmarks' JSON and logs in this directory",
    )
    args = ap.parse_args(argv)
    out = args.out or (ROOT / ("out/benchmarks-quick.md" if args.quick else "docs/benchmarks.md"))

    names = args.only or list(PLAN)
    if args.keep:
        work = args.keep.resolve()
        work.mkdir(parents=True, exist_ok=True)
    else:
        work = Path(tempfile.mkdtemp(prefix="rfswarm-bench-"))
    t0 = time.perf_counter()
    ver = versions()
    runs = [run_bench(name, args.quick, work) for name in names]
    total = time.perf_counter() - t0
    page = render(runs, cpu_info(), ver, argv, args.quick, total)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page)
    print(f"[run_all] wrote {out} ({total / 60:.1f} min)", file=sys.stderr)
    failed = [r["name"] for r in runs if r["returncode"] != 0]
    if failed:
        # the logs of a failed run are kept
        print(f"[run_all] failed: {', '.join(failed)} (logs in {work})", file=sys.stderr)
        return 1
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
