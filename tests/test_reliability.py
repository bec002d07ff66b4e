"""Risky calls, each in a child interpreter under a 4 GiB address-space limit.

Every case runs in a fresh ``python -c`` with ``RLIMIT_AS`` set, so that a call that aborts the
process (an infallible allocation of 115 GB), panics or hangs fails its own test instead of killing
pytest. A case passes when the call raises the expected exception whose message names the argument,
or returns a result the case checks. The child prints one JSON line: the exception's type and
message, or the checked result.

Categories: oversized requests (refused with MemoryError before anything is allocated), singular
and nearly singular equations (complex eigenvalue pairs included), finite input whose results
overflow, agent packages mutated field by field with a repaired CRC, and Ctrl-C on long calls.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import struct
import subprocess
import sys
import textwrap
import time
import zlib

import numpy as np
import pytest

import rfswarm

LIMIT = 4 << 30

PRELUDE = """
import json, sys
import numpy as np
import rfswarm

def mix(n, d=6, equal=False, seed=0):
    rng = np.random.default_rng(seed)
    m = rng.uniform(-50, 50, (n, d))
    if equal:
        c = np.broadcast_to(np.eye(d), (n, d, d))
    else:
        c = np.eye(d) * rng.uniform(0.5, 2.0, (n, 1, 1))
    return rfswarm.GaussianMixture(np.ones(n), m, c)

def report(fn):
    try:
        out = fn()
    except BaseException as e:  # PanicException is a BaseException: report it, the test fails
        print(json.dumps({"type": type(e).__name__, "msg": str(e)}))
    else:
        print(json.dumps({"type": None, "value": out}))
"""


def _limit():
    resource.setrlimit(resource.RLIMIT_AS, (LIMIT, LIMIT))


def _limit_interruptible():
    """``_limit``, and SIGINT back to its default: a suite started in the background of a
    non-interactive shell inherits SIGINT ignored, and Python then installs no KeyboardInterrupt
    handler in the child."""
    _limit()
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _env():
    return dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")


def isolated(body: str, timeout: float = 180.0) -> dict:
    """Run ``report(lambda: <body>)`` in a child under the address-space limit; its JSON line."""
    prog = PRELUDE + "\n" + textwrap.dedent(body)
    r = subprocess.run(
        [sys.executable, "-c", prog],
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=_limit,
        env=_env(),
    )
    assert r.returncode == 0, f"the child died (status {r.returncode}):\n{r.stderr[-3000:]}"
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"no report from the child:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    return json.loads(lines[-1])


def expect_error(out: dict, kind: str, *names: str):
    assert out["type"] == kind, out
    for n in names:
        assert n in out["msg"], out


# -- oversized requests: refused before allocating ------------------------------------------------

OVERSIZED = {
    "rfs_cost Hessian of 20000 components (115 GB)": (
        "report(lambda: rfswarm.rfs_cost(mix(20000), mix(20000, seed=1), 0.5, 2))",
        "Hessian",
    ),
    "ospa of 30000 points (7 GB of assignment costs)": (
        "x = np.zeros((30000, 3))\nreport(lambda: rfswarm.ospa(x, x + 1.0, c=1.0))",
        "x, y",
    ),
    "continuous Lyapunov, n = 9000": (
        "a = -np.eye(9000)\nreport(lambda: rfswarm.solve_continuous_lyapunov(a, np.eye(9000)))",
        "workspace",
    ),
    "discrete Lyapunov, n = 9000": (
        "a = 0.5 * np.eye(9000)\nreport(lambda: rfswarm.solve_discrete_lyapunov(a, np.eye(9000)))",
        "workspace",
    ),
    "Sylvester, n = 9000": (
        "a = np.eye(9000)\nreport(lambda: rfswarm.solve_sylvester(a, a, np.eye(9000)))",
        "workspace",
    ),
    "dlqr, n = 6000": (
        "a = 0.5 * np.eye(6000)\n"
        "report(lambda: rfswarm.dlqr(a, a[:, :10], np.eye(6000), np.eye(10)))",
        "A",
    ),
    "sparse_lqr, n = 6000": (
        "a = 0.5 * np.eye(6000)\n"
        "report(lambda: rfswarm.sparse_lqr(a, a[:, :10], np.eye(6000), np.eye(10), [1.0]))",
        "A",
    ),
    "ungated GM-PHD update of 30000 components by 30000 measurements": (
        """
        F = np.eye(6)
        H = np.eye(3, 6)
        birth = rfswarm.GaussianMixture(np.array([0.01]), np.zeros((1, 6)), np.eye(6)[None])
        model = rfswarm.PhdModel(F, 1e-3 * np.eye(6), H, np.eye(3), p_survival=0.99,
                                 p_detection=0.9, clutter_intensity=1e-6, birth=birth)
        z = np.zeros((30000, 3))
        report(lambda: rfswarm.phd.update(mix(30000), model, z))
        """,
        "Z",
    ),
    "iLQR of 1000 agents over 100 steps (14 GB of gains)": (
        """
        A, B = rfswarm.cw_discrete(1e-3, 10.0)
        f = mix(1000, equal=True)
        prob = rfswarm.RfsControlProblem(A=A, B=B, R=np.eye(3), initial=f, desired=[f] * 101)
        report(lambda: rfswarm.rfs_ilqr(prob, method="dense", max_iter=1))
        """,
        "iLQR",
    ),
}


@pytest.mark.parametrize("case", sorted(OVERSIZED))
def test_oversized_requests_raise_memory_error(case):
    body, name = OVERSIZED[case]
    expect_error(isolated(body), "MemoryError", name)


def test_extract_caps_the_copies_of_one_component():
    out = isolated(
        """
        m = rfswarm.GaussianMixture(np.array([1e10, 2.0]), np.array([[0.0], [1.0]]),
                                    np.ones((2, 1, 1)))
        report(lambda: rfswarm.phd.extract(m).tolist())
        """
    )
    assert out["type"] is None, out
    x = np.asarray(out["value"])
    assert x.shape == (1026, 1) and (x[:1024] == 0.0).all() and (x[1024:] == 1.0).all()


# -- singular and nearly singular equations ------------------------------------------------------

ROT = "np.array([[0.6, -0.8], [0.8, 0.6]])"  # eigenvalues e^{±iθ}: λᵢλⱼ = 1 for the pair
OSC = "np.array([[0.0, 1.0], [-1.0, 0.0]])"  # eigenvalues ±i: λᵢ + λⱼ = 0 for the pair

SINGULAR = {
    "discrete Lyapunov, complex pair on the unit circle": (
        f"report(lambda: rfswarm.solve_discrete_lyapunov({ROT}, np.eye(2)).tolist())"
    ),
    "discrete Lyapunov, real eigenvalue 1": (
        "report(lambda: rfswarm.solve_discrete_lyapunov(np.diag([1.0, 0.5]), np.eye(2)).tolist())"
    ),
    "continuous Lyapunov, pair on the imaginary axis": (
        f"report(lambda: rfswarm.solve_continuous_lyapunov({OSC}, np.eye(2)).tolist())"
    ),
    "continuous Lyapunov, eigenvalues 1 and -1": (
        "report(lambda: rfswarm.solve_continuous_lyapunov(np.diag([1.0, -1.0]), np.eye(2))"
        ".tolist())"
    ),
    "Sylvester, λ(A) + λ(B) = 0 for complex pairs": (
        f"report(lambda: rfswarm.solve_sylvester({OSC}, {OSC}, np.eye(2)).tolist())"
    ),
    "Sylvester, λ(A) = −λ(B) real": (
        "report(lambda: rfswarm.solve_sylvester(np.diag([2.0, 1.0]), np.diag([-2.0, 5.0]), "
        "np.eye(2)).tolist())"
    ),
}


@pytest.mark.parametrize("case", sorted(SINGULAR))
def test_singular_equations_are_refused(case):
    out = isolated(SINGULAR[case])
    assert out["type"] == "ValueError", out
    assert "singular" in out["msg"], out


@pytest.mark.parametrize("eps", [1e-9, 1e-6])
def test_nearly_singular_equations_are_refused_or_solved_to_their_residual(eps):
    # a rotation just inside the unit circle: the operator's smallest singular value is ~eps
    out = isolated(
        f"""
        c, s = np.cos(0.9), np.sin(0.9)
        a = (1 - {eps}) * np.array([[c, -s], [s, c]])
        q = np.eye(2)
        def solve():
            x = rfswarm.solve_discrete_lyapunov(a, q)
            res = np.linalg.norm(a @ x @ a.T - x + q) / (np.linalg.norm(x) + 1)
            return [x.tolist(), float(res)]
        report(solve)
        """
    )
    if out["type"] is not None:
        assert out["type"] == "ValueError" and "singular" in out["msg"], out
    else:
        x, res = out["value"]
        assert np.isfinite(x).all() and res < 1e-8, out


# -- finite input whose result overflows ---------------------------------------------------------

OVERFLOW = {
    "rfs_cost with means of 1e155": (
        "f = mix(5)\nbig = rfswarm.GaussianMixture(f.weights, f.means * 1e155, f.covs)\n"
        "report(lambda: rfswarm.rfs_cost(big, mix(4, seed=2), 0.5, 2)[0])",
        "f, g",
    ),
    "rfs_cost with weights of 1e300": (
        "f = mix(5)\nheavy = rfswarm.GaussianMixture(f.weights * 1e300, f.means, f.covs)\n"
        "report(lambda: rfswarm.rfs_cost(heavy, mix(4, seed=2), 0.5, 2)[0])",
        "f, g",
    ),
    "cw_discrete with dt = 1e300": (
        "report(lambda: rfswarm.cw_discrete(1e-3, 1e300)[0].tolist())",
        "dt",
    ),
    "cw_discrete with n = 1e300": (
        "report(lambda: rfswarm.cw_discrete(1e300, 10.0)[0].tolist())",
        "n",
    ),
    "mean_motion of a 1e-300 m orbit": ("report(lambda: rfswarm.mean_motion(1e-300))", "a"),
    "uniform_clutter over a 1e-400 m² region": (
        "report(lambda: rfswarm.uniform_clutter(1.0, [0.0, 0.0], [1e-200, 1e-200]))",
        "low, high",
    ),
}


@pytest.mark.parametrize("case", sorted(OVERFLOW))
def test_overflow_is_a_value_error_naming_the_argument(case):
    body, name = OVERFLOW[case]
    expect_error(isolated(body), "ValueError", name)


# -- agent packages mutated field by field, CRC repaired ----------------------------------------

T_STEPS, N_SLOTS = 4, 2


def _package() -> bytes:
    """A valid two-slot package written by the core."""
    dx = 6
    obs = {
        "F": np.eye(dx),
        "Q": 1e-4 * np.eye(dx),
        "H": np.eye(3, dx),
        "R": np.eye(3),
        "p_survival": 0.99,
        "p_detection": 0.9,
        "clutter_intensity": 1e-6,
        "birth_weights": np.array([0.01, 0.02]),
        "birth_means": np.zeros((2, dx)),
        "birth_covs": np.stack([np.eye(dx), 2 * np.eye(dx)]),
        "prune_threshold": 1e-5,
        "merge_threshold": 4.0,
        "max_components": 50,
        "max_measurements": 20,
        "gate_probability": 0.999,
    }
    return rfswarm._core.write_agent_package(
        0,
        N_SLOTS,
        10.0,
        None,
        [0, 1],
        np.zeros((2, 3, 6)),
        np.zeros((T_STEPS, 3)),
        np.zeros((T_STEPS, 2, 6)),
        np.zeros((T_STEPS + 1, N_SLOTS, 3)),
        obs,
    )


def _offsets() -> dict:
    """Byte offsets of the fields of :func:`_package` (the layout of ``docs/flight.md``)."""
    o = {}
    at = 16
    for name, size in [
        ("slot", 4),
        ("n_slots", 4),
        ("n_in", 4),
        ("steps", 4),
        ("dt", 8),
        ("u_max", 12),
        ("neighbours", 4 * 2),
        ("gains", 8 * 2 * 18),
        ("u_nominal", 8 * T_STEPS * 3),
        ("x_nominal", 8 * T_STEPS * 2 * 6),
        ("formation", 4 + 8 * (T_STEPS + 1) * N_SLOTS * 3),
        ("dims", 8),
        ("observer.F", 8 * 36),
        ("observer.Q", 8 * 36),
        ("observer.H", 8 * 18),
        ("observer.R", 8 * 9),
        ("observer.p_survival", 8),
        ("observer.p_detection", 8),
        ("observer.clutter_intensity", 8),
        ("observer.birth", 4),
        ("observer.birth_weights", 8 * 2),
        ("observer.birth_means", 8 * 12),
        ("observer.birth_covs", 8 * 72),
        ("observer.prune_threshold", 8),
        ("observer.merge_threshold", 8),
        ("observer.max_components", 4),
        ("observer.max_measurements", 4),
        ("observer.gate_probability", 8),
    ]:
        o[name] = at
        at += size
    return o


def _mutated(data: bytes, field: str, index: int, fmt: str, value) -> bytes:
    """``data`` with entry ``index`` of ``field`` (packed as ``fmt``) set to ``value``, CRC repaired."""
    b = bytearray(data)
    at = _offsets()[field] + index * struct.calcsize(fmt)
    struct.pack_into("<" + fmt, b, at, value)
    struct.pack_into("<I", b, len(b) - 4, zlib.crc32(bytes(b[:-4])))
    return bytes(b)


MUTATIONS = [
    ("observer.R", 0, "d", -1.0),  # R = diag(−1, 1, 1): not SPD
    ("observer.Q", 0, "d", -1.0),  # Q[0, 0] < 0: not PSD
    ("observer.birth_covs", 1, "d", 0.5),  # an asymmetric birth covariance
    ("observer.p_detection", 0, "d", 1.5),
    ("observer.clutter_intensity", 0, "d", -1.0),
    ("observer.max_components", 0, "I", 0),
    ("observer.max_measurements", 0, "I", 0),
    ("observer.gate_probability", 0, "d", 2.0),
    ("observer.birth_weights", 0, "d", -0.1),
    ("dt", 0, "d", -10.0),
    ("gains", 3, "d", float("nan")),
    ("neighbours", 1, "I", 7),
    ("slot", 0, "I", 5),
    ("steps", 0, "I", 10**6),
]


def test_the_unmutated_package_reads_back():
    data = _package()
    d = rfswarm.read_agent_package(data)
    assert d["n_slots"] == N_SLOTS and d["observer"]["birth_covs"].shape == (2, 6, 6)
    # the offsets are right: rewriting a field with its own value keeps the bytes
    assert _mutated(data, "observer.R", 0, "d", 1.0) == data
    assert _mutated(data, "observer.max_components", 0, "I", 50) == data


@pytest.mark.parametrize("field, index, fmt, value", MUTATIONS)
def test_mutated_packages_are_refused_naming_the_field(field, index, fmt, value):
    bad = _mutated(_package(), field, index, fmt, value)
    for reader in (rfswarm.read_agent_package, rfswarm.AgentController, rfswarm.OnboardObserver):
        with pytest.raises(ValueError) as e:
            reader(bad)
        msg = str(e.value)
        # the field (the size fields are named where the sizes stop fitting), no doubled prefix
        want = {"steps": "size"}.get(field, field)
        assert want in msg, msg
        assert "package: package" not in msg


def test_the_core_writer_refuses_what_its_reader_would():
    data = rfswarm.read_agent_package(_package())
    o = data["observer"]
    o["max_measurements"] = 0
    with pytest.raises(ValueError, match="observer.max_measurements"):
        rfswarm._core.write_agent_package(
            0,
            N_SLOTS,
            10.0,
            None,
            data["neighbours"],
            data["gains"],
            data["u_nominal"],
            data["x_nominal"],
            data["formation"],
            o,
        )


# -- Ctrl-C on long calls ------------------------------------------------------------------------

LONG_CALLS = {
    # about 10⁹ Gaussian pairs with unequal covariances: minutes of work
    "rfs_cost": "f = mix(40000)\nprint('started', flush=True)\n"
    "report(lambda: rfswarm.rfs_cost(f, f, 0.5, 1)[0])",
    # 12000 rows of augmenting paths: minutes of work
    "linear_sum_assignment": "rng = np.random.default_rng(0)\nc = rng.random((12000, 12000))\n"
    "print('started', flush=True)\n"
    "report(lambda: rfswarm.linear_sum_assignment(c).tolist()[:3])",
}


@pytest.mark.parametrize("case", sorted(LONG_CALLS))
def test_ctrl_c_stops_a_long_call(case):
    prog = PRELUDE + "\n" + LONG_CALLS[case]
    p = subprocess.Popen(
        [sys.executable, "-c", prog],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_limit_interruptible,
        env=_env(),
    )
    try:
        assert p.stdout.readline().strip() == "started"
        time.sleep(1.5)  # well inside the call
        sent = time.monotonic()
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
        stopped = time.monotonic() - sent
    finally:
        if p.poll() is None:
            p.kill()
    rep = json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])
    assert rep["type"] == "KeyboardInterrupt", (rep, err[-2000:])
    assert stopped < 3.0, f"took {stopped:.1f} s to stop"
