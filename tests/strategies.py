"""Hypothesis strategies and comparison helpers shared by the test modules."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

DIMS = (1, 2, 3, 6)
MAX_COMPONENTS = 8

_unit = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


def finite_floats(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def spd_matrices(draw, d, shift=None, scale=None):
    """A well-conditioned SPD matrix  scale * (A A^T + c I),  A in [-1, 1]^{d x d}, c in [0.1, 2],
    scale in [0.05, 2]; exactly symmetric (symmetrized after the product)."""
    A = draw(hnp.arrays(np.float64, (d, d), elements=_unit))
    c = draw(finite_floats(0.1, 2.0)) if shift is None else shift
    s = draw(finite_floats(0.05, 2.0)) if scale is None else scale
    P = s * (A @ A.T + c * np.eye(d))
    return 0.5 * (P + P.T)


@st.composite
def mixture_arrays(draw, d, n=None, min_n=1, max_n=MAX_COMPONENTS, shared_cov=None):
    """(weights (J,), means (J, d), covs (J, d, d)) with J in [min_n, max_n] (or exactly n),
    weights in [0.1, 3], means in [-3, 3], covariances from :func:`spd_matrices`.

    ``shared_cov``: None draws one covariance per component; an array uses it for every
    component (the equal-covariance case)."""
    J = draw(st.integers(min_n, max_n)) if n is None else n
    w = draw(hnp.arrays(np.float64, (J,), elements=finite_floats(0.1, 3.0)))
    m = draw(hnp.arrays(np.float64, (J, d), elements=finite_floats(-3.0, 3.0)))
    if shared_cov is not None:
        P = np.broadcast_to(shared_cov, (J, d, d)).copy()
    else:
        P = np.stack([draw(spd_matrices(d)) for _ in range(J)]) if J else np.zeros((0, d, d))
    return w, m, P


@st.composite
def mixture_pairs(draw, dims=DIMS, equal_covs=None, min_n=1, max_n=MAX_COMPONENTS):
    """Two mixtures (f, g) of one dimension d drawn from ``dims``, each as (w, m, P).

    ``equal_covs``: None -> general covariances; "same" -> every component of f and g has one
    covariance; "per_mixture" -> f's components share one covariance, g's another."""
    d = draw(st.sampled_from(dims))
    if equal_covs is None:
        f = draw(mixture_arrays(d, min_n=min_n, max_n=max_n))
        g = draw(mixture_arrays(d, min_n=min_n, max_n=max_n))
    elif equal_covs == "same":
        P = draw(spd_matrices(d))
        f = draw(mixture_arrays(d, min_n=min_n, max_n=max_n, shared_cov=P))
        g = draw(mixture_arrays(d, min_n=min_n, max_n=max_n, shared_cov=P))
    elif equal_covs == "per_mixture":
        f = draw(mixture_arrays(d, min_n=min_n, max_n=max_n, shared_cov=draw(spd_matrices(d))))
        g = draw(mixture_arrays(d, min_n=min_n, max_n=max_n, shared_cov=draw(spd_matrices(d))))
    else:  # pragma: no cover - programming error in a test
        raise ValueError(equal_covs)
    return f, g


alphas = st.one_of(st.just(0.0), finite_floats(0.0, 5.0))


# ----------------------------------------------------------------------------------------------
# comparisons
# ----------------------------------------------------------------------------------------------


def rel_err(a, b):
    """||a - b|| / ||b|| (Frobenius), with 0 for two zero arrays and inf for b = 0, a != 0."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    num = float(np.linalg.norm(a - b))
    den = float(np.linalg.norm(b))
    if num == 0.0:
        return 0.0
    return num / den if den > 0 else float("inf")


def assert_close(actual, expected, rtol=1e-9, atol=0.0, what="value"):
    """Norm-relative comparison: ||actual - expected|| <= rtol * ||expected|| + atol.

    ``atol`` is the absolute floor; callers scale it to the magnitude of the terms the quantity
    is computed from (a difference of terms cannot be more accurate than the terms)."""
    actual = np.asarray(actual, dtype=float)
    expected = np.asarray(expected, dtype=float)
    assert actual.shape == expected.shape, f"{what}: shape {actual.shape} != {expected.shape}"
    assert np.all(np.isfinite(actual)), f"{what}: non-finite entries in {actual}"
    err = float(np.linalg.norm(actual - expected))
    bound = rtol * float(np.linalg.norm(expected)) + atol
    assert err <= bound, (
        f"{what}: ||actual - expected|| = {err:.3e} > {bound:.3e} "
        f"(rtol {rtol:g}, atol {atol:.3e}, ||expected|| = {np.linalg.norm(expected):.3e})"
    )


def call_allowing(allowed, fun, *args, **kwargs):
    """Call ``fun``: an exception of the types ``allowed`` is a clean refusal of bad input; any
    other exception (a Rust panic is a BaseException) fails the test, naming the call."""
    try:
        fun(*args, **kwargs)
    except allowed:
        pass
    except BaseException as e:  # noqa: BLE001 - PanicException derives from BaseException
        if isinstance(e, KeyboardInterrupt):
            raise
        name = getattr(fun, "__qualname__", repr(fun))
        pytest.fail(
            f"{name} raised {type(e).__module__}.{type(e).__name__}: {e!r}\n"
            f"args = {args!r}, kwargs = {kwargs!r}"
        )


def min_std(*covs):
    """Smallest standard deviation over a set of covariance stacks (for finite-difference steps)."""
    lo = np.inf
    for P in covs:
        P = np.asarray(P)
        if P.shape[0]:
            lo = min(lo, float(np.min(np.linalg.eigvalsh(P))))
    return float(np.sqrt(lo))
