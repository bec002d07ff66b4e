"""Every binding of the native module, fed arbitrary arguments, raises only a clear exception.

Allowed: ValueError (with its subclass ``rfswarm.NotStabilizingError``), TypeError, OverflowError
(pyo3's conversion of an int outside a Rust integer's range) and ``rfswarm.ConvergenceError``.
Anything else — pyo3's ``PanicException`` (a ``BaseException``), a ``SystemError``, a crash of the
interpreter — fails the test.

Arguments are drawn per parameter: junk (arrays of any small shape and dtype with NaN, ±inf and
extreme values, scalars, None, text, bytes) or, often, something valid-looking for that parameter
(a valid mixture for ``weights, means, covs``, a valid model for ``model``, small square matrices for
the solvers), so that the calls get past the first check and into the kernels. Integers stay small:
an iteration cap of 2⁶⁰ is a request, not an error, and would only make the test slow.

The list of bindings is compared with ``dir(rfswarm._core)``: a new binding cannot go unfuzzed.
"""

from __future__ import annotations

import inspect

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import rfswarm
from rfswarm import _core
from strategies import call_allowing

ALLOWED = (ValueError, TypeError, OverflowError, rfswarm.ConvergenceError)

# not callables that take input: exception types and the version string
NOT_BINDINGS = {"ConvergenceError", "NotStabilizingError", "__version__"}

FUNCTIONS = sorted(
    n
    for n in dir(_core)
    if not n.startswith("__") and n not in NOT_BINDINGS and not inspect.isclass(getattr(_core, n))
)
CLASSES = sorted(
    n for n in dir(_core) if inspect.isclass(getattr(_core, n)) and n not in NOT_BINDINGS
)

_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
_shapes = hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4)
junk_arrays = st.one_of(
    hnp.arrays(np.float64, _shapes, elements=_float),
    hnp.arrays(np.float64, _shapes, elements=st.sampled_from([0.0, 1.0, -1.0, 0.5, 1e-300, 1e300])),
    hnp.arrays(np.int64, _shapes, elements=st.integers(-5, 5)),
    hnp.arrays(np.bool_, _shapes),
    hnp.arrays(np.float32, _shapes),
)
junk_scalars = st.one_of(
    _float,
    st.integers(-3, 40),
    st.booleans(),
    st.none(),
    st.text(max_size=3),
    st.binary(max_size=16),
    st.sampled_from(["discrete", "continuous", "l1", "weighted_l1", "cardinality"]),
)
junk = st.one_of(junk_arrays, junk_scalars)


def spd(rng, d):
    g = rng.standard_normal((d, d))
    return g @ g.T + 0.1 * np.eye(d)


@st.composite
def mixtures(draw, d=None):
    """(weights, means, covs) of a valid mixture (possibly empty) of dimension d (1..3)."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    d = d or draw(st.integers(1, 3))
    j = draw(st.integers(0, 3))
    covs = np.array([spd(rng, d) for _ in range(j)]).reshape(j, d, d)
    return rng.uniform(0.1, 2.0, j), rng.standard_normal((j, d)), covs


@st.composite
def squares(draw, n):
    """An n×n matrix: identity-like, random, SPD or negative definite (stable or not)."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    return draw(
        st.sampled_from(
            [np.eye(n), 0.5 * np.eye(n), rng.standard_normal((n, n)), spd(rng, n), -spd(rng, n)]
        )
    )


def model_core(d=2):
    F = np.eye(d)
    return _core.PhdModelCore(
        F,
        0.1 * np.eye(d),
        np.eye(d),
        np.eye(d),
        0.99,
        0.9,
        np.ones(1),
        np.zeros((1, d)),
        np.eye(d)[None],
        [],
    )


# parameter name -> (mixture family, part): the three parts of one family come from one mixture
MIX_NAMES = {
    **{n: ("", i) for i, n in enumerate(("weights", "means", "covs"))},
    **{n: ("birth", i) for i, n in enumerate(("birth_weights", "birth_means", "birth_covs"))},
    **{f + p: (f, i) for f in "fg" for i, p in enumerate("wmc")},
    **{p + "0": ("0", i) for i, p in enumerate("wmc")},
    **{"d" + p: ("d", i) for i, p in enumerate("wmc")},
}
MATRIX_NAMES = {"a", "b", "q", "r", "f", "h", "b2", "f0", "cost"}
POINT_NAMES = {"x", "y", "points", "z", "offsets", "u", "u0", "low", "high"}
OPTIONAL_NAMES = {
    "g_self",
    "b2",
    "f0",
    "block",
    "u0",
    "u_max",
    "gate_probability",
    "prune_threshold",
    "clutter",
    "offsets",
    "initial",
    "initial_cardinality",
}


# parameter name -> (BSR family, part): data (nnzb, d, d), indices, indptr of one block matrix
BSR_NAMES = {f"{f}_{p}": (f, i) for f in "hqf" for i, p in enumerate(("data", "indices", "indptr"))}


@st.composite
def bsr_triplets(draw, d, symmetric):
    """A block-sparse matrix of d×d blocks as a SciPy BSR triplet (sometimes with a broken part)."""
    import scipy.sparse as sp

    n = draw(st.integers(1, 4))
    m = draw(hnp.arrays(np.float64, (n * d, n * d), elements=st.floats(-2, 2)))
    m = m * (
        draw(hnp.arrays(np.bool_, (n, n))).repeat(d, 0).repeat(d, 1) | np.eye(n * d, dtype=bool)
    )
    if symmetric:
        m = m + m.T + 4 * n * d * np.eye(n * d)
    b = sp.bsr_array(m, blocksize=(d, d))
    b.sort_indices()
    return (b.data, b.indices.astype(np.int64), b.indptr.astype(np.int64))


def plausible(draw, name, d, fam):
    """A value of the right kind for parameter ``name`` (d: this call's dimension)."""
    if name in OPTIONAL_NAMES and draw(st.integers(0, 3)) == 0:
        return None
    if name in BSR_NAMES:
        family, part = BSR_NAMES[name]
        if family not in fam:
            fam[family] = draw(bsr_triplets(d, symmetric=family != "f"))
        return fam[family][part]
    if name in MIX_NAMES:
        family, part = MIX_NAMES[name]
        if family not in fam:
            fam[family] = draw(mixtures(d=d))
        return fam[family][part]
    if name == "model":
        return model_core(d)
    if name in ("fmix", "gmix"):
        # a prepared mixture, of this call's dimension or (sometimes) another
        return _core.MixtureCore(*draw(mixtures(d=draw(st.sampled_from([d, d, d, 1 + d % 3])))))
    if name in MATRIX_NAMES:
        return draw(squares(d))
    if name in POINT_NAMES:
        return draw(hnp.arrays(np.float64, (draw(st.integers(0, 3)), d), elements=st.floats(-3, 3)))
    if name == "spawn":
        return draw(st.sampled_from([[], [(0.1, np.eye(d), np.zeros(d), np.eye(d))], [(1, 2)]]))
    if name == "gammas":
        return draw(hnp.arrays(np.float64, draw(st.integers(0, 3)), elements=st.floats(0, 1)))
    if name in ("time", "penalty"):
        return draw(
            st.sampled_from(["discrete", "continuous", "l1", "weighted_l1", "cardinality", "x"])
        )
    if name in ("data",):
        return draw(st.binary(max_size=64))
    if name in ("propagate", "polish", "reduce", "sparse"):
        return draw(st.booleans())
    if name == "assign":
        return draw(st.lists(st.integers(-1, 4), max_size=4))
    if name == "progress":
        return draw(st.sampled_from([None, lambda line: None, 3]))
    if name == "max_cg":
        return draw(st.integers(-1, 12))
    if name in ("initial",):
        return draw(st.one_of(st.none(), mixtures(d=d)))
    if name == "block":
        return draw(st.sampled_from([(3, 6), (1, 2), (0, 1), (d, d)]))
    if name in ("hops", "distance", "n_agents"):
        return draw(st.integers(-1, 4))
    if name == "max_steps":
        return draw(st.integers(-1, 300))
    if name in ("cardinality", "initial_cardinality", "pmf"):
        # a distribution (sometimes not summing to 1, or of another length than the filter's)
        n = draw(st.integers(1, 6))
        p = draw(hnp.arrays(np.float64, n, elements=st.floats(0, 1)))
        return p / p.sum() if p.sum() > 0 and draw(st.integers(0, 3)) else p
    if name == "max_cardinality":
        return draw(st.integers(-1, 8))
    if name in ("max_iter", "max_components", "derivatives", "dof"):
        return draw(st.integers(-1, 12))
    if name in OPTIONAL_NAMES and draw(st.booleans()):
        return None
    # the remaining scalars: probabilities, thresholds, weights, tolerances, rates, orbit radii
    return draw(st.one_of(st.floats(-1, 2), st.floats(0, 1e7)))


@st.composite
def arguments(draw, fun):
    """Positional arguments for ``fun``: every parameter plausible except zero to two junk ones
    (the usual way to reach a check deep inside a call), sometimes one argument too many or few."""
    try:
        params = [p.name for p in inspect.signature(fun).parameters.values()]
    except (TypeError, ValueError):  # pragma: no cover - every binding has a text signature
        params = []
    if params and draw(st.integers(0, 9)) == 0:
        params = params[:-1] if draw(st.booleans()) else params + ["extra"]
    bad = set(draw(st.lists(st.integers(0, max(len(params) - 1, 0)), max_size=2)))
    d = draw(st.integers(1, 3))
    fam = {}
    return [
        draw(junk) if k in bad else plausible(draw, name, d, fam) for k, name in enumerate(params)
    ]


def call(fun, args):
    call_allowing(ALLOWED, fun, *args)


def test_every_binding_is_fuzzed():
    """The functions and classes below are what the module exports; if this fails, a binding was
    added or removed: fuzz it here (and in the method table) before anything else."""
    assert FUNCTIONS == sorted(
        [
            "agent_controls",
            "agent_controls_sparse",
            "assignment_warm_start",
            "block_diagonal_margin",
            "block_psd",
            "chi2_quantile",
            "cphd_predict",
            "cphd_update",
            "cs_divergence",
            "cw_continuous",
            "cw_discrete",
            "dlqr",
            "greedy_assignment",
            "linear_sum_assignment",
            "local_gains",
            "lqr",
            "lqr_cost",
            "lqr_cost_probing",
            "mean_motion",
            "mixture_evaluate",
            "mixture_propagate",
            "mixture_self_inner",
            "mixture_validate",
            "ospa",
            "package_crc32",
            "phd_cap",
            "phd_extract",
            "phd_merge",
            "phd_predict",
            "phd_prune",
            "phd_update",
            "propagate_agents",
            "read_agent_package",
            "rfs_cost",
            "rfs_cost_local",
            "rfs_cost_mix",
            "solve_continuous_lyapunov",
            "solve_discrete_lyapunov",
            "solve_sylvester",
            "sparse_lqr",
            "threads",
            "uniform_clutter",
            "write_agent_package",
        ]
    )
    assert CLASSES == [
        "AgentControllerCore",
        "FixedPhdCore",
        "GmCphdFilterCore",
        "GmPhdFilterCore",
        "MixtureCore",
        "PhdModelCore",
        "RfsControlProblemCore",
        "StructuredProblemCore",
    ]
    public = {n for n in dir(_core.GmPhdFilterCore) if not n.startswith("_")}
    assert public == set(FILTER_METHODS) | FILTER_PROPERTIES
    public = {n for n in dir(_core.GmCphdFilterCore) if not n.startswith("_")}
    assert public == set(CPHD_METHODS) | CPHD_PROPERTIES


@settings(
    max_examples=1500,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(st.sampled_from(FUNCTIONS), st.data())
def test_fuzz_every_function(name, data):
    fun = getattr(_core, name)
    call(fun, data.draw(arguments(fun), label="args"))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(CLASSES), st.data())
def test_fuzz_every_constructor(name, data):
    cls = getattr(_core, name)
    call(cls, data.draw(arguments(cls), label="args"))


PROBLEM_METHODS = ["solve", "cost"]


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(PROBLEM_METHODS), st.data())
def test_fuzz_control_problem_methods(method, data):
    """A valid 3-agent, 4-step control problem, then one method with arbitrary arguments; the
    problem stays usable (a valid solve afterwards converges to a finite cost)."""
    prob = rfswarm.scenarios.star_formation(3, duration=40.0)._core()
    fun = getattr(prob, method)
    call(fun, data.draw(arguments(fun), label="args"))
    out = prob.solve(None, 5)
    assert np.isfinite(out["cost_history"]).all()
    public = {n for n in dir(_core.RfsControlProblemCore) if not n.startswith("_")}
    assert public == set(PROBLEM_METHODS) | {"horizon", "n_agents"}


STRUCTURED_METHODS = ["solve", "cost", "hessian_vector"]


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(STRUCTURED_METHODS), st.data())
def test_fuzz_structured_problem_methods(method, data):
    """The same for the structured (large-swarm) problem: a valid 3-agent, 4-step problem, one
    method with arbitrary arguments, then a valid solve."""
    prob = rfswarm.scenarios.star_formation(3, duration=40.0)._structured_core(1e-9)
    fun = getattr(prob, method)
    call(fun, data.draw(arguments(fun), label="args"))
    out = prob.solve(None, 5)
    assert np.isfinite(out["cost_history"]).all()
    public = {n for n in dir(_core.StructuredProblemCore) if not n.startswith("_")}
    assert public == set(STRUCTURED_METHODS)


FILTER_METHODS = [
    "predict",
    "update",
    "step",
    "set_intensity",
    "reduce",
    "intensity",
    "means",
    "extract",
]
FILTER_PROPERTIES = {"cardinality", "pruned_weight", "n_components"}


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(FILTER_METHODS), st.data())
def test_fuzz_filter_methods(method, data):
    """A valid 2-D filter, then one method with arbitrary arguments; whatever it raised, the filter
    is still usable (a valid step afterwards works and its intensity is a valid mixture)."""
    w, m, c = data.draw(mixtures(d=2), label="initial")
    f = _core.GmPhdFilterCore(
        model_core(2), 1e-5, 4.0, 50, data.draw(st.sampled_from([None, 0.99])), (w, m, c)
    )
    fun = getattr(f, method)
    call(fun, data.draw(arguments(fun), label="args"))
    f.step(np.array([[0.1, 0.2]]), 1e-3)
    w2, m2, c2 = f.intensity()
    rfswarm.GaussianMixture(w2, m2, c2)  # validates: finite, SPD


CPHD_METHODS = [
    *FILTER_METHODS,
    "add_births",
    "cardinality_distribution",
    "set_cardinality_distribution",
]
CPHD_PROPERTIES = FILTER_PROPERTIES | {"cardinality_map", "max_cardinality"}


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(CPHD_METHODS), st.data())
def test_fuzz_cphd_filter_methods(method, data):
    """The same for the CPHD filter: one method with arbitrary arguments, then a valid step; the
    intensity is a valid mixture and the cardinality a distribution."""
    w, m, c = data.draw(mixtures(d=2), label="initial")
    f = _core.GmCphdFilterCore(
        model_core(2), 2.0, 8, 1e-5, 4.0, 50, data.draw(st.sampled_from([None, 0.99])), (w, m, c)
    )
    fun = getattr(f, method)
    call(fun, data.draw(arguments(fun), label="args"))
    f.step(np.array([[0.1, 0.2]]), 1e-3)
    w2, m2, c2 = f.intensity()
    rfswarm.GaussianMixture(w2, m2, c2)  # validates: finite, SPD
    p = f.cardinality_distribution()
    assert p.shape == (9,) and np.all(p >= 0) and abs(p.sum() - 1) < 1e-12
