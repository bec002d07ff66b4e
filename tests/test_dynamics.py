"""Clohessy-Wiltshire model: continuous matrices, exact zero-order-hold discretization, mean motion."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

import rfswarm
from reference.rfs_cost import cw_continuous_ref, cw_discrete_expm_ref
from strategies import assert_close

MU = 3.986004418e14
ns = st.floats(1e-4, 2e-3)
dts = st.floats(0.1, 600.0)


def test_mean_motion_leo():
    a = 6778137.0
    n = rfswarm.mean_motion(a)
    assert isinstance(n, float)
    assert abs(n - math.sqrt(MU / a**3)) <= 4 * np.finfo(float).eps * n
    assert abs(rfswarm.mean_motion(a, mu=1.0) - math.sqrt(1.0 / a**3)) <= 4e-16 * math.sqrt(
        1 / a**3
    )


def test_mean_motion_default_mu_is_earth():
    assert rfswarm.MU_EARTH == MU


@given(ns)
def test_cw_continuous_equals_paper(n):
    A, B = rfswarm.cw_continuous(n)
    Ar, Br = cw_continuous_ref(n)
    assert A.shape == (6, 6) and B.shape == (6, 3)
    assert A.dtype == np.float64 and B.dtype == np.float64
    # structure (zeros, ones, the 2n entries) exactly
    mask = np.ones((6, 6), bool)
    mask[3, 0] = mask[5, 2] = False
    np.testing.assert_array_equal(A[mask], Ar[mask])
    np.testing.assert_array_equal(B, Br)
    # 3 n^2 and -n^2: equal up to the rounding of the evaluation order ((3n)n vs 3(nn)), 1 ulp
    np.testing.assert_allclose(A[3, 0], 3 * n * n, rtol=2.3e-16, atol=0)
    np.testing.assert_allclose(A[5, 2], -n * n, rtol=2.3e-16, atol=0)


def test_cw_continuous_zero_n_is_double_integrator():
    A, B = rfswarm.cw_continuous(0.0)
    expected = np.zeros((6, 6))
    expected[:3, 3:] = np.eye(3)
    np.testing.assert_array_equal(A, expected)


@given(ns, dts)
def test_cw_discrete_matches_expm(n, dt):
    A, B = rfswarm.cw_discrete(n, dt)
    Ar, Br = cw_discrete_expm_ref(n, dt)
    assert A.shape == (6, 6) and B.shape == (6, 3)
    assert_close(A, Ar, 1e-12, 0.0, what="A")
    assert_close(B, Br, 1e-12, 0.0, what="B")


@given(st.one_of(st.just(0.0), st.floats(1e-12, 1e-4)), dts)
def test_cw_discrete_small_n_matches_expm(n, dt):
    """Small n * dt (down to the double integrator n = 0): a closed form with (1 - cos(n dt))/n^2
    and similar terms loses digits to cancellation here."""
    A, B = rfswarm.cw_discrete(n, dt)
    Ar, Br = cw_discrete_expm_ref(n, dt)
    assert_close(A, Ar, 1e-12, 0.0, what="A")
    assert_close(B, Br, 1e-12, 0.0, what="B")


@given(dts)
def test_cw_discrete_zero_n_is_double_integrator(dt):
    A, B = rfswarm.cw_discrete(0.0, dt)
    I3 = np.eye(3)
    Ae = np.block([[I3, dt * I3], [0 * I3, I3]])
    Be = np.vstack([0.5 * dt * dt * I3, dt * I3])
    assert_close(A, Ae, 1e-15, 0.0, what="A")
    assert_close(B, Be, 1e-15, 0.0, what="B")


@given(ns, dts)
def test_cw_discrete_semigroup(n, dt):
    """Independent of any reference: A(2dt) = A(dt)^2 and B(2dt) = A(dt) B(dt) + B(dt)."""
    A1, B1 = rfswarm.cw_discrete(n, dt)
    A2, B2 = rfswarm.cw_discrete(n, 2 * dt)
    assert_close(A2, A1 @ A1, 1e-12, 0.0, what="A semigroup")
    assert_close(B2, A1 @ B1 + B1, 1e-12, 0.0, what="B semigroup")


@given(ns, st.floats(0.1, 60.0))
def test_cw_discrete_consistent_with_continuous(n, dt):
    """A = exp(A_c dt) commutes with A_c and dA/dt = A_c A (central difference in dt)."""
    Ac, Bc = rfswarm.cw_continuous(n)
    A, B = rfswarm.cw_discrete(n, dt)
    assert_close(Ac @ A, A @ Ac, 1e-12, 1e-18, what="A_c A = A A_c")
    h = 1e-3 * dt
    Ap, Bp = rfswarm.cw_discrete(n, dt + h)
    Am, Bm = rfswarm.cw_discrete(n, dt - h)
    assert_close((Ap - Am) / (2 * h), Ac @ A, 1e-7, 0.0, what="dA/dt")
    assert_close((Bp - Bm) / (2 * h), A @ Bc, 1e-7, 0.0, what="dB/dt")
