"""Dask for the parts that split into independent tasks: the Monte Carlo runs
(:func:`rfswarm.monte_carlo`) and the per-agent local designs of :func:`rfswarm.decentralize`
(``method="local"``).

``scheduler="local"`` starts a ``dask.distributed.LocalCluster`` of single-threaded worker
processes on this machine; any other string is the address of a running scheduler
(``Client(address)``). On a real cluster start the scheduler and, on each node, workers with one
thread each and the thread variables of :data:`THREAD_ENV` set, e.g.::

    dask scheduler                                   # prints tcp://HOST:8786
    RAYON_NUM_THREADS=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \\
        dask worker tcp://HOST:8786 --nthreads 1 --nworkers auto

with the same rfswarm installed on every node (``pip install "rfswarm[distributed]"``), and pass
``--scheduler tcp://HOST:8786``. Results do not depend on where a task ran: every task is a pure
function of its inputs, and the core's kernels give the same bits on any number of threads.
"""

from __future__ import annotations

import contextlib
import os
from typing import Optional

#: environment of the worker processes (one thread per process)
THREAD_ENV = {
    v: "1"
    for v in (
        "OMP_NUM_THREADS",
        "OPENBLAS_NUM_THREADS",
        "MKL_NUM_THREADS",
        "VECLIB_MAXIMUM_THREADS",
        "NUMEXPR_NUM_THREADS",
        "RAYON_NUM_THREADS",
    )
}


@contextlib.contextmanager
def thread_env():
    """Set :data:`THREAD_ENV` in ``os.environ`` (inherited by processes started inside), restore after."""
    old = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update(THREAD_ENV)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def check_scheduler(scheduler) -> str:
    """``scheduler``: ``"local"`` or a non-empty address string (ValueError otherwise)."""
    if not isinstance(scheduler, str) or not scheduler:
        raise ValueError(
            f"scheduler: expected 'local' or a Dask scheduler address, got {scheduler!r}"
        )
    return scheduler


@contextlib.contextmanager
def dask_client(scheduler: str, workers: Optional[int] = None):
    """A ``dask.distributed.Client`` for ``scheduler`` and a phrase saying where it runs;
    ``workers``: the number of ``LocalCluster`` workers (default: the machine's cores)."""
    scheduler = check_scheduler(scheduler)
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            f"scheduler={scheduler!r} needs Dask: pip install 'rfswarm[distributed]' ({e})"
        ) from e
    with contextlib.ExitStack() as stack:
        if scheduler == "local":
            n = workers or os.cpu_count() or 1
            with thread_env():  # the worker processes inherit one thread each
                cluster = stack.enter_context(
                    LocalCluster(
                        n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0"
                    )
                )
            client = stack.enter_context(Client(cluster))
            yield client, f"a Dask LocalCluster of {n} workers"
        else:
            client = stack.enter_context(Client(scheduler))
            yield client, f"the Dask scheduler {scheduler}"
