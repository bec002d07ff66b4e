"""What the benchmark scripts share: pinning the threads of BLAS and rayon, the import path of the
NumPy references (tests/reference), the command-line parser and the metadata of a run.

Import it before NumPy and rfswarm: the thread variables must be set before they are loaded, so
nothing here imports NumPy at module level.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import resource
import sys
from pathlib import Path

BLAS_THREAD_VARS = (
    "OPENBLAS_NUM_THREADS",
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
)

# tests/ on sys.path: the benchmarks time the references in tests/reference against the core
TESTS = str(Path(__file__).resolve().parent.parent / "tests")
if TESTS not in sys.path:
    sys.path.insert(0, TESTS)


def argv_option(flag, default, argv=None):
    """The value of ``flag`` on the command line (``flag V`` or ``flag=V``), else ``default``: for
    the options that must act before NumPy and rfswarm are imported, that is before argparse."""
    argv = sys.argv[1:] if argv is None else argv
    for i, a in enumerate(argv):
        if a == flag and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith(flag + "="):
            return a.split("=", 1)[1]
    return default


def pin_threads(rayon="1"):
    """BLAS (OpenBLAS, OpenMP, MKL, vecLib) on one thread, rayon on ``rayon`` threads (``None``:
    ``RAYON_NUM_THREADS`` is left as it is). Call before NumPy and rfswarm are imported."""
    for var in BLAS_THREAD_VARS:
        os.environ[var] = "1"
    if rayon is not None:
        os.environ["RAYON_NUM_THREADS"] = str(rayon)


def argument_parser(doc):
    """The parser of a benchmark script, its module docstring ``doc`` as the --help text."""
    return argparse.ArgumentParser(
        description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )


def add_rayon_threads(ap, help):
    """``--rayon-threads N`` (default 1), which :func:`argv_option` reads before the import; here
    for --help and so that argparse accepts it."""
    ap.add_argument("--rayon-threads", type=int, default=1, help=help)


def run_meta(*, repeat, rayon_threads, **fields):
    """The metadata of a run: versions and machine, the script's ``fields``, the repetitions, the
    thread counts (BLAS always 1) and rfswarm's version, in that order."""
    import numpy as np  # late: the threads are pinned before NumPy is loaded

    import rfswarm

    return dict(
        numpy=np.__version__,
        python=platform.python_version(),
        machine=platform.machine(),
        **fields,
        repeat=repeat,
        blas_threads=1,
        rayon_threads=rayon_threads,
        rfswarm=getattr(rfswarm, "__version__", None),
    )


def peak_rss_mb() -> float:
    """``ru_maxrss`` of this process in MiB (kB on Linux, bytes on macOS)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 2**20 if sys.platform == "darwin" else r / 1024.0


def vmhwm_mb():
    """``VmHWM`` of /proc/self/status in MiB (Linux; None elsewhere)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def finite_or_none(x):
    """``float(x)`` if finite, else None (JSON-safe); None stays None."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None
