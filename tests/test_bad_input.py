"""Bad input to every public function raises ValueError / TypeError naming the argument; arbitrary
arrays never get anything else out of the extension (a Rust panic surfaces in Python as
``pyo3_runtime.PanicException``, a BaseException: it is a bug)."""

from __future__ import annotations

import functools
import re

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import rfswarm
from strategies import call_allowing

D = 3
J = 2


def valid_arrays(j=J, d=D):
    w = np.linspace(0.5, 1.5, j)
    m = np.arange(j * d, dtype=float).reshape(j, d) / 3.0
    P = np.stack([np.eye(d) * (1.0 + 0.1 * k) for k in range(j)]) if j else np.zeros((0, d, d))
    return w, m, P


def valid_mixture(j=J, d=D):
    return rfswarm.GaussianMixture(*valid_arrays(j, d))


def names_arg(msg, name):
    """``name`` occurs in ``msg`` as a word. Single-letter names must be marked as a name (followed
    by ':', '=', ')', ',' or a quote, or quoted), so that e.g. 'expected a number' does not count."""
    if len(name) > 1:
        return re.search(rf"(?<![A-Za-z0-9_]){re.escape(name)}(?![A-Za-z0-9_])", msg) is not None
    return re.search(rf"(^|[^A-Za-z0-9_]){name}\s*[:=),'\"`]|['\"`]{name}['\"`]", msg) is not None


def raises_naming(exc, names, fun, *args, **kwargs):
    """Assert fun(*args, **kwargs) raises ``exc`` with a message naming one of ``names``."""
    names = (names,) if isinstance(names, str) else names
    with pytest.raises(exc) as info:
        fun(*args, **kwargs)
    msg = str(info.value)
    assert any(names_arg(msg, n) for n in names), f"message {msg!r} names none of {names}"


# ----------------------------------------------------------------------------------------------
# GaussianMixture construction
# ----------------------------------------------------------------------------------------------

GM = rfswarm.GaussianMixture


def _with(i, value):
    arrs = list(valid_arrays())
    arrs[i] = value
    return arrs


@pytest.mark.parametrize(
    "arrs, names",
    [
        (_with(0, np.ones(J + 1)), ("weights", "means")),
        (_with(1, np.zeros((J + 1, D))), ("weights", "means")),
        (_with(1, np.zeros(J)), "means"),
        (_with(1, np.zeros((J, D, 1))), "means"),
        (_with(0, np.ones((J, 1))), "weights"),
        (_with(2, np.stack([np.eye(D + 1)] * J)), "covs"),
        (_with(2, np.stack([np.eye(D)] * (J + 1))), ("covs", "weights")),
        (_with(2, np.ones((J, D, D + 1))), "covs"),
        (_with(2, np.eye(D)), "covs"),
        (_with(2, np.ones((J, D))), "covs"),
    ],
)
def test_mixture_shapes(arrs, names):
    raises_naming(ValueError, names, GM, *arrs)


@pytest.mark.parametrize("which, name", [(0, "weights"), (1, "means"), (2, "covs")])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_mixture_non_finite(which, name, bad):
    arrs = [a.copy() for a in valid_arrays()]
    arrs[which].reshape(-1)[-1] = bad
    if which == 2:  # keep the matrix symmetric: only the non-finite value is wrong
        arrs[2][-1] = np.eye(D)
        arrs[2][-1, 0, 0] = bad
    raises_naming(ValueError, name, GM, *arrs)


def test_mixture_negative_weight():
    w, m, P = valid_arrays()
    w[0] = -1e-12
    raises_naming(ValueError, "weights", GM, w, m, P)


@pytest.mark.parametrize(
    "cov",
    [
        np.array([[1.0, 0.5, 0.0], [0.4, 1.0, 0.0], [0.0, 0.0, 1.0]]),  # not symmetric
        np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),  # indefinite
        np.diag([1.0, 1.0, 0.0]),  # singular (semidefinite)
        -np.eye(3),  # negative definite
        np.zeros((3, 3)),
    ],
    ids=["nonsymmetric", "indefinite", "singular", "negative", "zero"],
)
def test_mixture_bad_covariance(cov):
    w, m, P = valid_arrays()
    P[1] = cov
    raises_naming(ValueError, "covs", GM, w, m, P)


def test_mixture_nonsymmetric_beyond_tolerance_small():
    """Asymmetry of 1e-6 relative is far beyond the ~1e-10 tolerance."""
    w, m, P = valid_arrays()
    P[0, 0, 1] += 1e-6
    raises_naming(ValueError, "covs", GM, w, m, P)


@pytest.mark.parametrize("which, name", [(0, "weights"), (1, "means"), (2, "covs")])
def test_mixture_wrong_types(which, name):
    arrs = list(valid_arrays())
    arrs[which] = np.array(["a"] * arrs[which].size).reshape(arrs[which].shape)
    raises_naming(TypeError, name, GM, *arrs)
    arrs[which] = valid_arrays()[which] + 0j  # complex
    raises_naming(TypeError, name, GM, *arrs)


# ----------------------------------------------------------------------------------------------
# evaluate, propagate, marginal
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "points",
    [
        np.zeros((4, D + 1)),
        np.zeros(D),
        np.zeros((2, 2, D)),
        np.full((2, D), np.nan),
        np.array([[0.0, np.inf, 0.0]]),
    ],
    ids=["dim", "1d", "3d", "nan", "inf"],
)
def test_evaluate_bad_points(points):
    raises_naming(ValueError, "points", valid_mixture().evaluate, points)


def test_evaluate_wrong_type():
    raises_naming(TypeError, "points", valid_mixture().evaluate, np.array([["x"] * D]))


eye = np.eye(D)
Bok = np.ones((D, 2))


@pytest.mark.parametrize(
    "kwargs, names",
    [
        (dict(A=np.eye(D + 1)), "A"),
        (dict(A=np.ones((D, D + 1))), "A"),
        (dict(A=np.ones(D)), "A"),
        (dict(A=np.where(eye > 0, np.nan, 0.0)), "A"),
        (dict(A=np.where(eye > 0, np.inf, 0.0)), "A"),
        (dict(A=eye, B=np.ones((D + 1, 2)), u=np.ones(2)), "B"),
        (dict(A=eye, B=np.full((D, 2), np.nan), u=np.ones(2)), "B"),
        (dict(A=eye, B=Bok, u=np.ones(3)), "u"),
        (dict(A=eye, B=Bok, u=np.ones((J + 1, 2))), "u"),
        (dict(A=eye, B=Bok, u=np.ones((J, 3))), "u"),
        (dict(A=eye, B=Bok, u=np.ones((J, 2, 1))), "u"),
        (dict(A=eye, B=Bok, u=np.array([np.nan, 0.0])), "u"),
        (dict(A=eye, u=np.ones(2)), ("u", "B")),  # u without B
        (dict(A=eye, Q=np.eye(D + 1)), "Q"),
        (dict(A=eye, Q=np.ones(D)), "Q"),
        (dict(A=eye, Q=np.where(eye > 0, np.nan, 0.0)), "Q"),
        (dict(A=eye, Q=np.triu(np.ones((D, D)))), "Q"),  # not symmetric
        (dict(A=eye, Q=-np.eye(D)), "Q"),  # not positive semidefinite
    ],
)
def test_propagate_bad(kwargs, names):
    raises_naming(ValueError, names, valid_mixture().propagate, **kwargs)


@pytest.mark.parametrize(
    "dims",
    [[D], [-1], [0, 0], [], [[0, 1]], [2**63]],
    ids=["high", "neg", "dup", "empty", "2d", "huge"],
)
def test_marginal_bad(dims):
    raises_naming(ValueError, "dims", valid_mixture().marginal, dims)


@pytest.mark.parametrize(
    "dims", [[0.5], np.array([1.7]), ["0"]], ids=["float", "float-array", "str"]
)
def test_marginal_non_integer_dims(dims):
    """Non-integer indices must be refused, not truncated to an integer."""
    with pytest.raises((TypeError, ValueError)) as info:
        valid_mixture().marginal(dims)
    assert names_arg(str(info.value), "dims"), str(info.value)


# ----------------------------------------------------------------------------------------------
# costs
# ----------------------------------------------------------------------------------------------

COSTS = [
    ("rfs_cost", lambda f, g, **kw: rfswarm.rfs_cost(f, g, kw.pop("alpha", 0.5), **kw)),
    ("l2_distance", lambda f, g, **kw: rfswarm.l2_distance(f, g, **kw)),
    ("cs_divergence", lambda f, g, **kw: rfswarm.cs_divergence(f, g, **kw)),
]


@pytest.mark.parametrize("name, fun", COSTS, ids=[c[0] for c in COSTS])
def test_cost_dim_mismatch(name, fun):
    f = valid_mixture(d=2)
    g = valid_mixture(d=3)
    with pytest.raises(ValueError) as info:
        fun(f, g)
    msg = str(info.value)
    assert names_arg(msg, "f") or names_arg(msg, "g") or "dim" in msg, msg


@pytest.mark.parametrize("name, fun", COSTS, ids=[c[0] for c in COSTS])
@pytest.mark.parametrize("derivatives", [3, -1, 100])
def test_cost_bad_derivatives_value(name, fun, derivatives):
    raises_naming(
        ValueError, "derivatives", fun, valid_mixture(), valid_mixture(), derivatives=derivatives
    )


@pytest.mark.parametrize("name, fun", COSTS, ids=[c[0] for c in COSTS])
@pytest.mark.parametrize("derivatives", [1.5, "2", None])
def test_cost_bad_derivatives_type(name, fun, derivatives):
    with pytest.raises((TypeError, ValueError)) as info:
        fun(valid_mixture(), valid_mixture(), derivatives=derivatives)
    assert names_arg(str(info.value), "derivatives"), str(info.value)


@pytest.mark.parametrize("name, fun", COSTS, ids=[c[0] for c in COSTS])
@pytest.mark.parametrize("which", ["f", "g"])
def test_cost_not_a_mixture(name, fun, which):
    args = {"f": valid_mixture(), "g": valid_mixture()}
    args[which] = valid_arrays()[1]
    raises_naming(TypeError, which, fun, args["f"], args["g"])


@pytest.mark.parametrize("alpha", [-1.0, -1e-300, np.nan, np.inf, -np.inf])
def test_rfs_cost_bad_alpha(alpha):
    raises_naming(ValueError, "alpha", rfswarm.rfs_cost, valid_mixture(), valid_mixture(), alpha)


def test_rfs_cost_alpha_wrong_type():
    raises_naming(TypeError, "alpha", rfswarm.rfs_cost, valid_mixture(), valid_mixture(), "1")


# ----------------------------------------------------------------------------------------------
# dynamics
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [-1e-3, -1e-300, np.nan, np.inf, -np.inf])
def test_cw_bad_n(n):
    raises_naming(ValueError, "n", rfswarm.cw_continuous, n)
    raises_naming(ValueError, "n", rfswarm.cw_discrete, n, 10.0)


@pytest.mark.parametrize("dt", [0.0, -0.0, -1.0, np.nan, np.inf, -np.inf])
def test_cw_bad_dt(dt):
    raises_naming(ValueError, "dt", rfswarm.cw_discrete, 1e-3, dt)


def test_cw_wrong_types():
    raises_naming(TypeError, "n", rfswarm.cw_continuous, "0.001")
    raises_naming(TypeError, "dt", rfswarm.cw_discrete, 1e-3, "10")


@pytest.mark.parametrize("a", [0.0, -1.0, np.nan, np.inf])
def test_mean_motion_bad_a(a):
    raises_naming(ValueError, "a", rfswarm.mean_motion, a)


@pytest.mark.parametrize("mu", [0.0, -1.0, np.nan, np.inf])
def test_mean_motion_bad_mu(mu):
    raises_naming(ValueError, "mu", rfswarm.mean_motion, 7e6, mu=mu)


# ----------------------------------------------------------------------------------------------
# fuzz: arbitrary arrays into every public entry point
# ----------------------------------------------------------------------------------------------

_shapes = hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=4)
_float_elems = st.floats(allow_nan=True, allow_infinity=True, width=64)
fuzz_arrays = st.one_of(
    hnp.arrays(np.float64, _shapes, elements=_float_elems),
    hnp.arrays(np.float64, _shapes, elements=st.sampled_from([0.0, 1.0, -1.0, 1e-300, 1e300])),
    hnp.arrays(np.int64, _shapes),
    hnp.arrays(np.bool_, _shapes),
    hnp.arrays(np.float32, _shapes),
)
fuzz_scalars = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(2**70), 2**70),
    st.booleans(),
    st.none(),
    st.text(max_size=3),
)
fuzz_values = st.one_of(fuzz_arrays, fuzz_scalars)


@st.composite
def maybe_valid_mixtures(draw):
    """A valid mixture of random size (dimension 1..4, possibly empty) or arbitrary junk."""
    if draw(st.booleans()):
        d = draw(st.integers(1, 4))
        j = draw(st.integers(0, 3))
        return valid_mixture(j, d)
    return draw(fuzz_values)


call_allowing_only_value_type_errors = functools.partial(call_allowing, (ValueError, TypeError))


@given(fuzz_values, fuzz_values, fuzz_values, st.sampled_from(["all", 0, 1, 2]))
def test_fuzz_mixture_construction(w, m, P, keep_valid):
    arrs = list(valid_arrays())
    args = (
        [w, m, P]
        if keep_valid == "all"
        else [
            w if keep_valid == 0 else arrs[0],
            m if keep_valid == 1 else arrs[1],
            P if keep_valid == 2 else arrs[2],
        ]
    )
    call_allowing_only_value_type_errors(GM, *args)


@st.composite
def small_mixtures(draw):
    d = draw(st.integers(1, 4))
    j = draw(st.integers(0, 3))
    return valid_mixture(j, d)


@given(small_mixtures(), fuzz_values)
def test_fuzz_evaluate(g, points):
    call_allowing_only_value_type_errors(g.evaluate, points)


@given(
    small_mixtures(),
    fuzz_values,
    st.none() | fuzz_values,
    st.none() | fuzz_values,
    st.none() | fuzz_values,
)
def test_fuzz_propagate(g, A, B, u, Q):
    call_allowing_only_value_type_errors(g.propagate, A, B, u, Q)


@given(small_mixtures(), st.integers(0, 4), st.data())
def test_fuzz_propagate_one_bad_argument(g, which, data):
    """Only one argument is junk, the others are valid: reaches deeper validation."""
    d = g.dim
    args = [np.eye(d), np.ones((d, 2)), np.ones(2), np.eye(d)]
    if which < 4:
        args[which] = data.draw(fuzz_values)
    call_allowing_only_value_type_errors(g.propagate, *args)


@given(small_mixtures(), fuzz_values)
def test_fuzz_marginal(g, dims):
    call_allowing_only_value_type_errors(g.marginal, dims)


@given(maybe_valid_mixtures(), maybe_valid_mixtures(), fuzz_values, fuzz_values)
def test_fuzz_costs(f, g, alpha, derivatives):
    call_allowing_only_value_type_errors(rfswarm.rfs_cost, f, g, alpha, derivatives)
    call_allowing_only_value_type_errors(rfswarm.rfs_cost, f, g, alpha)
    call_allowing_only_value_type_errors(rfswarm.l2_distance, f, g, derivatives)
    call_allowing_only_value_type_errors(rfswarm.cs_divergence, f, g, derivatives)


@given(small_mixtures(), st.data())
def test_fuzz_costs_valid_mixtures_bad_scalars(f, data):
    g = valid_mixture(data.draw(st.integers(0, 3)), f.dim)
    alpha = data.draw(fuzz_values)
    derivatives = data.draw(st.one_of(fuzz_values, st.integers(-3, 5)))
    call_allowing_only_value_type_errors(rfswarm.rfs_cost, f, g, alpha, derivatives)
    call_allowing_only_value_type_errors(rfswarm.l2_distance, f, g, derivatives)
    call_allowing_only_value_type_errors(rfswarm.cs_divergence, f, g, derivatives)


@given(fuzz_values, fuzz_values)
def test_fuzz_dynamics(x, y):
    call_allowing_only_value_type_errors(rfswarm.mean_motion, x)
    call_allowing_only_value_type_errors(rfswarm.mean_motion, x, y)
    call_allowing_only_value_type_errors(rfswarm.cw_continuous, x)
    call_allowing_only_value_type_errors(rfswarm.cw_discrete, x, y)


@given(
    st.sampled_from(
        [
            "mixture_validate",
            "mixture_evaluate",
            "mixture_propagate",
            "rfs_cost",
            "cs_divergence",
            "cw_discrete",
            "cw_continuous",
            "mean_motion",
        ]
    ),
    st.lists(fuzz_values, min_size=0, max_size=8),
)
def test_fuzz_native_module(name, args):
    """The extension module itself (what the Python layer calls) must not panic either."""
    fun = getattr(rfswarm._core, name)
    call_allowing_only_value_type_errors(fun, *args)
