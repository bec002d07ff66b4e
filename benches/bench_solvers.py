"""Lyapunov, Sylvester, Riccati solvers and the sparse-LQR γ path: rfswarm's Rust core vs SciPy and
the NumPy reference (tests/reference/sparse_lqr.py), side by side in one run.

    python benches/bench_solvers.py [--json PATH] [--sizes 72 300 600] [--repeat 3]
                                    [--path-gammas 20] [--skip-path] [--skip-reference]

BLAS (and rayon) are pinned to one thread before NumPy is imported, so both sides are
single-threaded. Every pair is checked to agree before it is timed:

- solvers: both backward errors ≤ 1e-10 and ``‖X_rust − X_scipy‖ / ‖X_scipy‖ ≤ 1e-6`` (the test
  problems are well conditioned: spectral radius 0.9, abscissa −0.5; the "mixed spectra" cases,
  Gaussian matrices with eigenvalues on both sides of the imaginary axis, take the Bartels–Stewart
  path on the real Schur form);
- γ paths: per γ where both converged, the same sparsity pattern and J to 1e-6 relative.

A disagreement stops the run with exit status 1 (``--no-check`` times anyway). Each timing is the
best of ``--repeat`` runs (each run at least 0.2 s, or one call if a call is slower).

γ paths:
(a) a 12-agent CW swarm: ``A = I_12 ⊗ A_cw``, ``B = I_12 ⊗ B_cw`` from ``cw_discrete(0.00113, 10)``
    (72 states, 36 inputs), ``Q = L_K12 ⊗ I_6 + 1e-2 I`` (Laplacian of the complete graph: dense
    coupling), ``R = I``; γ = J_c/(m n) · logspace(−7, −2);
(b) Lin et al.'s mass–spring chain, N = 50 (100 states), ZOH-discretized with dt = 0.1,
    ``Q_d = Q dt``, ``R_d = R dt``, ``B2_d = B2 √dt``, ρ_d = 100 dt, γ_d = dt · logspace(−4, −1).
"""

from __future__ import annotations

from _common import argument_parser, pin_threads

pin_threads()

import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
import scipy.linalg as sla  # noqa: E402

import rfswarm  # noqa: E402
from reference.lyapunov import (  # noqa: E402
    care_residual,
    dare_residual,
    dlyap_residual,
    lyap_residual,
    sylvester_residual,
)
from reference.sparse_lqr import sparse_lqr_ref  # noqa: E402

RESIDUAL_TOL = 1e-10
AGREE_TOL = 1e-6


# ----------------------------------------------------------------------------------------------
# timing
# ----------------------------------------------------------------------------------------------


def timed(fun, repeat):
    """(best, median) seconds per call over ``repeat`` runs of ≥ 0.2 s (or of one call)."""
    t0 = time.perf_counter()
    fun()
    one = time.perf_counter() - t0
    number = max(1, int(0.2 / one)) if one < 0.2 else 1
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fun()
        runs.append((time.perf_counter() - t0) / number)
    return min(runs), statistics.median(runs)


def rel(a, b):
    return float(
        np.linalg.norm(np.asarray(a) - np.asarray(b)) / max(np.linalg.norm(b), np.finfo(float).tiny)
    )


# ----------------------------------------------------------------------------------------------
# solver problems
# ----------------------------------------------------------------------------------------------


def solver_problems(n, seed=0):
    rng = np.random.default_rng(seed + n)
    M = rng.standard_normal((n, n))
    ev = np.linalg.eigvals(M)
    a_d = 0.9 * M / np.max(np.abs(ev))
    a_c = M - (np.max(ev.real) + 0.5) * np.eye(n)
    M2 = rng.standard_normal((n, n))
    b_c = M2 - (np.max(np.linalg.eigvals(M2).real) + 0.5) * np.eye(n)
    G = rng.standard_normal((n, n))
    q = G @ G.T / n + np.eye(n)
    q_syl = rng.standard_normal((n, n))
    m = max(1, n // 2)
    A_r = 1.05 * M / np.max(np.abs(ev))  # mildly unstable open loop
    A_rc = M - (np.max(ev.real) - 0.2) * np.eye(n)
    B = rng.standard_normal((n, m))
    R = np.eye(m)
    # mixed spectra (eigenvalues on both sides of the imaginary axis): the Bartels–Stewart path
    a_m = M / np.sqrt(n)
    b_m = M2 / np.sqrt(n) + 0.1 * np.eye(n)
    return dict(
        a_d=a_d, a_c=a_c, b_c=b_c, q=q, q_syl=q_syl, A_r=A_r, A_rc=A_rc, B=B, R=R, a_m=a_m, b_m=b_m
    )


def scipy_dlqr(A, B, Q, R):
    P = sla.solve_discrete_are(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A), P


def scipy_lqr(A, B, Q, R):
    P = sla.solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P), P


def solver_cases(p):
    """(name, rust call, scipy call, residual of a solution, what to compare)."""
    a_d, a_c, b_c, q, qs = p["a_d"], p["a_c"], p["b_c"], p["q"], p["q_syl"]
    A_r, A_rc, B, R = p["A_r"], p["A_rc"], p["B"], p["R"]
    a_m, b_m = p["a_m"], p["b_m"]
    return [
        (
            "solve_discrete_lyapunov",
            lambda: rfswarm.solve_discrete_lyapunov(a_d, q),
            lambda: sla.solve_discrete_lyapunov(a_d, q),
            lambda x: dlyap_residual(a_d, q, x),
        ),
        (
            "solve_continuous_lyapunov",
            lambda: rfswarm.solve_continuous_lyapunov(a_c, q),
            lambda: sla.solve_continuous_lyapunov(a_c, q),
            lambda x: lyap_residual(a_c, q, x),
        ),
        (
            "solve_sylvester",
            lambda: rfswarm.solve_sylvester(a_c, b_c, qs),
            lambda: sla.solve_sylvester(a_c, b_c, qs),
            lambda x: sylvester_residual(a_c, b_c, qs, x),
        ),
        (
            "solve_sylvester, mixed spectra",
            lambda: rfswarm.solve_sylvester(a_m, b_m, qs),
            lambda: sla.solve_sylvester(a_m, b_m, qs),
            lambda x: sylvester_residual(a_m, b_m, qs, x),
        ),
        (
            "solve_continuous_lyapunov, mixed spectra",
            lambda: rfswarm.solve_continuous_lyapunov(a_m, q),
            lambda: sla.solve_continuous_lyapunov(a_m, q),
            lambda x: lyap_residual(a_m, q, x),
        ),
        (
            "dlqr",
            lambda: rfswarm.dlqr(A_r, B, q, R),
            lambda: scipy_dlqr(A_r, B, q, R),
            lambda kp: dare_residual(A_r, B, q, R, kp[1]),
        ),
        (
            "lqr",
            lambda: rfswarm.lqr(A_rc, B, q, R),
            lambda: scipy_lqr(A_rc, B, q, R),
            lambda kp: care_residual(A_rc, B, q, R, kp[1]),
        ),
    ]


def bench_solvers(sizes, repeat, check):
    rows = []
    for n in sizes:
        p = solver_problems(n)
        for name, rust, ref, residual in solver_cases(p):
            xr, xs = rust(), ref()
            res_r, res_s = residual(xr), residual(xs)
            # compare the gain for Riccati solvers (what users apply), the solution otherwise
            diff = rel(xr[0], xs[0]) if isinstance(xr, tuple) else rel(xr, xs)
            ok = res_r <= RESIDUAL_TOL and res_s <= RESIDUAL_TOL and diff <= AGREE_TOL
            row = dict(
                solver=name, n=n, residual_rust=res_r, residual_scipy=res_s, rel_diff=diff, agree=ok
            )
            if not ok:
                print(
                    f"DISAGREE {name} n={n}: residuals {res_r:.2e} / {res_s:.2e}, rel. difference {diff:.2e}",
                    flush=True,
                )
                if check:
                    raise SystemExit(1)
            tr, tr_med = timed(rust, repeat)
            ts, ts_med = timed(ref, repeat)
            row.update(
                rust_s=tr, rust_median_s=tr_med, scipy_s=ts, scipy_median_s=ts_med, ratio=ts / tr
            )
            rows.append(row)
            print(
                f"{name:26s} n={n:4d}  rust {tr * 1e3:10.2f} ms  scipy {ts * 1e3:10.2f} ms  "
                f"scipy/rust {ts / tr:6.2f}   residual {res_r:.1e} / {res_s:.1e}  diff {diff:.1e}",
                flush=True,
            )
    return rows


# ----------------------------------------------------------------------------------------------
# γ paths
# ----------------------------------------------------------------------------------------------


def cw_swarm(agents=12):
    A_cw, B_cw = rfswarm.cw_discrete(0.00113, 10.0)
    A = np.kron(np.eye(agents), A_cw)
    B = np.kron(np.eye(agents), B_cw)
    L = agents * np.eye(agents) - np.ones((agents, agents))  # Laplacian of the complete graph
    Q = np.kron(L, np.eye(6)) + 1e-2 * np.eye(6 * agents)
    R = np.eye(3 * agents)
    return A, B, Q, R


def mass_spring_discrete(N=50, dt=0.1):
    T = 2 * np.eye(N) - np.eye(N, k=1) - np.eye(N, k=-1)
    A = np.block([[np.zeros((N, N)), np.eye(N)], [-T, np.zeros((N, N))]])
    B = np.vstack([np.zeros((N, N)), np.eye(N)])
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = sla.expm(M * dt)
    return E[:n, :n], E[:n, n:], np.eye(n) * dt, 10 * np.eye(N) * dt, B * np.sqrt(dt)


def path_problems(n_gammas):
    A, B, Q, R = cw_swarm()
    J_c = rfswarm.lqr_cost(A, B, Q, R, rfswarm.dlqr(A, B, Q, R)[0])
    m, n = B.shape[1], B.shape[0]
    yield (
        "CW swarm, 12 agents (72 states)",
        (A, B, Q, R),
        dict(),
        J_c / (m * n) * np.logspace(-7, -2, n_gammas),
    )
    dt = 0.1
    A, B, Q, R, B2 = mass_spring_discrete(50, dt)
    yield (
        "mass-spring N=50, dt=0.1 (100 states)",
        (A, B, Q, R),
        dict(B2=B2, rho=100.0 * dt),
        dt * np.logspace(-4, -1, n_gammas),
    )


def compare_paths(path, ref):
    """Number of γ compared (both converged) and the first disagreement, if any."""
    compared = 0
    for g, h in zip(path, ref["gains"]):
        if not (g.converged and h["converged"]):
            continue
        compared += 1
        if not np.array_equal(np.asarray(g.F) != 0, h["F"] != 0):
            return compared, f"γ={g.gamma:.3e}: patterns differ (nnz {g.nnz} vs {h['nnz']})"
        if abs(g.J - h["J"]) > AGREE_TOL * h["J"]:
            return compared, f"γ={g.gamma:.3e}: J {g.J!r} vs {h['J']!r}"
    return compared, None


def path_summary(path):
    return dict(
        nnz=[g.nnz for g in path],
        loss=[g.loss for g in path],
        steps=int(sum(g.iterations for g in path)),
        converged=int(sum(g.converged for g in path)),
        optimality_max=float(np.nanmax([g.optimality for g in path])),
    )


def paper_path():
    """The paper's 12-agent star: the sparse-LQR path of ``rfswarm reproduce`` by both methods
    (``decentralize(method="admm", path_method=...)`` from one iLQR solution, the path's own
    timer), with the nnz of both paths."""
    from rfswarm import decentralize, rfs_ilqr
    from rfswarm.scenarios import star_formation

    problem = star_formation()
    sol = rfs_ilqr(problem)
    out = {}
    for pm in ("admm", "newton"):
        d = decentralize(problem, method="admm", path_method=pm, ilqr_solution=sol, simulate=False)
        out[pm] = (d.timings["sparse_lqr"], d.path)
    return out


def bench_paths(n_gammas, skip_reference, check):
    """Every path by ADMM (against the NumPy reference of the same algorithm) and by proximal
    Newton, side by side."""
    rows = []
    for name, args, kw, gammas in path_problems(n_gammas):
        t0 = time.perf_counter()
        path = rfswarm.sparse_lqr(*args, gammas, method="admm", **kw)
        tr = time.perf_counter() - t0
        nkw = {k: v for k, v in kw.items() if k != "rho"}
        t0 = time.perf_counter()
        newton = rfswarm.sparse_lqr(*args, gammas, method="newton", **nkw)
        tn = time.perf_counter() - t0
        nnz_c = np.count_nonzero(path.F_c)
        print(
            f"\n{name}: {len(gammas)} γ values, ADMM {tr:.2f} s, Newton {tn:.2f} s"
            f" ({tr / tn:.1f}×); nnz(F_c) = {nnz_c} of {path.F_c.size}",
            flush=True,
        )
        print(
            f"  {'γ':>10s} {'ADMM nnz':>8s} {'loss %':>9s} {'it':>4s} {'conv':>5s} {'optim.':>8s}"
            f" {'Newton nnz':>10s} {'loss %':>9s} {'steps':>5s} {'conv':>5s} {'optim.':>8s}"
        )
        for g, h in zip(path, newton):
            print(
                f"  {g.gamma:10.3e} {g.nnz:8d} {100 * g.loss:9.4f} {g.iterations:4d}"
                f" {str(g.converged):>5s} {g.optimality:8.1e} {h.nnz:10d} {100 * h.loss:9.4f}"
                f" {h.iterations:5d} {str(h.converged):>5s} {h.optimality:8.1e}"
            )
        row = dict(
            problem=name,
            n_gammas=len(gammas),
            rust_s=tr,
            newton_s=tn,
            speedup=tr / tn,
            admm=path_summary(path),
            newton=path_summary(newton),
            nnz=[g.nnz for g in path],
            loss=[g.loss for g in path],
        )
        if not skip_reference:
            t0 = time.perf_counter()
            ref = sparse_lqr_ref(*args, gammas, **kw)
            tp = time.perf_counter() - t0
            compared, problem = compare_paths(path, ref)
            row.update(
                reference_s=tp, ratio=tp / tr, compared_gammas=compared, agree=problem is None
            )
            print(
                f"  numpy reference {tp:.2f} s   reference/rust {tp / tr:.1f}   agreement on {compared} converged γ: "
                f"{'yes' if problem is None else 'NO, ' + problem}",
                flush=True,
            )
            if problem is not None and check:
                raise SystemExit(1)
        rows.append(row)
    paper = paper_path()
    (ta, pa), (tn, pn) = paper["admm"], paper["newton"]
    print(
        f"\npaper's 12-agent star (the reproduction's path, {len(pa)} γ): ADMM {ta:.2f} s,"
        f" Newton {tn:.2f} s ({ta / tn:.1f}×)\n  ADMM nnz   {[g.nnz for g in pa]}"
        f"\n  Newton nnz {[g.nnz for g in pn]}",
        flush=True,
    )
    rows.append(
        dict(
            problem="paper's 12-agent star (72 states), the reproduction's path",
            n_gammas=len(pa),
            rust_s=ta,
            newton_s=tn,
            speedup=ta / tn,
            admm=path_summary(pa),
            newton=path_summary(pn),
            nnz=[g.nnz for g in pa],
            loss=[g.loss for g in pa],
        )
    )
    return rows


def main(argv=None):
    ap = argument_parser(__doc__)
    ap.add_argument("--json", type=Path, help="write the results to this file")
    ap.add_argument("--sizes", type=int, nargs="+", default=[72, 300, 600])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--path-gammas", type=int, default=20)
    ap.add_argument("--skip-solvers", action="store_true")
    ap.add_argument("--skip-path", action="store_true")
    ap.add_argument("--skip-reference", action="store_true", help="γ paths: time rfswarm only")
    ap.add_argument(
        "--no-check", dest="check", action="store_false", help="time even if results disagree"
    )
    args = ap.parse_args(argv)

    print(
        f"rfswarm {rfswarm.__version__}, numpy {np.__version__}, scipy {scipy.__version__}, "
        f"python {platform.python_version()}, {platform.machine()}; BLAS and rayon pinned to 1 thread\n",
        flush=True,
    )
    out = dict(
        machine=platform.machine(),
        python=platform.python_version(),
        numpy=np.__version__,
        scipy=scipy.__version__,
        rfswarm=rfswarm.__version__,
        solvers=[] if args.skip_solvers else bench_solvers(args.sizes, args.repeat, args.check),
        paths=[]
        if args.skip_path
        else bench_paths(args.path_gammas, args.skip_reference, args.check),
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
