"""Python threads (``docs/design.md``, "Python threads"): a filter shared between threads refuses an
overlapping call with pyo3's RuntimeError and is left as the calls that ran leave it; the free
functions give the same results from several threads at once as one after another."""

from __future__ import annotations

import threading

import numpy as np

import rfswarm

BORROW_MESSAGES = ("Already borrowed", "Already mutably borrowed")


def _filter(J=4000, seed=7):
    rng = np.random.default_rng(seed)
    F = np.eye(6)
    F[:3, 3:] = np.eye(3)
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    birth = rfswarm.GaussianMixture(
        np.full(2, 0.01), rng.uniform(-100, 100, (2, 6)), np.broadcast_to(np.eye(6), (2, 6, 6))
    )
    model = rfswarm.PhdModel(
        F,
        0.1 * np.eye(6),
        H,
        np.eye(3),
        p_survival=0.99,
        p_detection=0.98,
        clutter_intensity=1e-6,
        birth=birth,
    )
    x = np.hstack([rng.uniform(-1000, 1000, (J, 3)), rng.normal(size=(J, 3))])
    init = rfswarm.GaussianMixture(np.ones(J), x, np.broadcast_to(np.eye(6) * 4.0, (J, 6, 6)))
    Z = x[:, :3] + x[:, 3:] + rng.normal(size=(J, 3))
    make = lambda: rfswarm.GmPhdFilter(  # noqa: E731
        model, max_components=2 * J, initial=init, gate_probability=0.9999
    )
    return make, Z


def test_shared_filter_refuses_overlapping_calls_safely():
    make, Z = _filter()
    shared = make()
    done, errors = [], []

    def scans():
        for _ in range(3):
            try:
                shared.step(Z)
                done.append(1)
            except RuntimeError as e:
                errors.append(str(e))

    def reads():
        for _ in range(300):
            try:
                shared.cardinality  # noqa: B018
                shared.means  # noqa: B018
            except RuntimeError as e:
                errors.append(str(e))

    threads = [threading.Thread(target=f) for f in (scans, scans, reads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    # every refusal is pyo3's borrow error, nothing else
    assert all(e in BORROW_MESSAGES for e in errors), set(errors)
    # the filter is exactly the one the scans that ran leave: as many scans, one after another
    ref = make()
    for _ in done:
        ref.step(Z)
    a, b = shared.intensity, ref.intensity
    assert len(done) >= 1
    assert np.array_equal(a.weights, b.weights)
    assert np.array_equal(a.means, b.means) and np.array_equal(a.covs, b.covs)


def test_free_functions_from_several_threads():
    rng = np.random.default_rng(3)
    n, d = 60, 6
    f = rfswarm.GaussianMixture(
        rng.uniform(0.5, 1.5, n), rng.uniform(-3, 3, (n, d)), np.broadcast_to(np.eye(d), (n, d, d))
    )
    g = rfswarm.GaussianMixture(
        np.ones(n), rng.uniform(-3, 3, (n, d)), np.broadcast_to(np.eye(d), (n, d, d))
    )
    want = rfswarm.rfs_cost(f, g, 0.5, 2)
    got = [None] * 4

    def run(i):
        got[i] = rfswarm.rfs_cost(f, g, 0.5, 2)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for v, gr, H in got:
        assert v == want[0]
        assert np.array_equal(gr, want[1]) and np.array_equal(H, want[2])
