"""rfswarm.scenarios.ring_formation: the rotating star generalized to many agents (concentric rings
about the chief, agents released from a jittered cubic lattice) and its helper ring_points."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

import rfswarm
from rfswarm import scenarios
from rfswarm.scenarios import PAPER_MEAN_MOTION, ring_formation, ring_points

NAN, INF = math.nan, math.inf


def raises_naming(exc, name, fun, *args, **kwargs):
    """``fun(*args, **kwargs)`` raises ``exc`` with a message that starts with ``name``."""
    with pytest.raises(exc, match=rf"^{re.escape(name)}\b"):
        fun(*args, **kwargs)


def pairwise(x: np.ndarray) -> np.ndarray:
    """Distances between the rows of ``x``, the diagonal set to +∞."""
    d = np.sqrt(((x[:, None, :] - x[None, :, :]) ** 2).sum(axis=-1))
    np.fill_diagonal(d, np.inf)
    return d


@pytest.fixture(scope="module")
def big():
    """The default scenario (1000 agents), with a short horizon: built, never solved."""
    return ring_formation(duration=60.0)


# ring_points ---------------------------------------------------------------------------------


@pytest.mark.parametrize("n_points", [7, 8, 19, 50, 137, 1000])
@pytest.mark.parametrize("spacing", [3.0, 0.7])
def test_ring_points_nearest_neighbour_about_spacing(n_points, spacing):
    pts = ring_points(n_points, spacing)
    assert pts.shape == (n_points, 2)
    assert np.isfinite(pts).all()
    nearest = pairwise(pts).min(axis=1)
    assert nearest.min() >= 0.7 * spacing
    assert nearest.max() <= 1.3 * spacing


def test_ring_points_layout():
    """Ring k has radius k·spacing and floor(2πk) points, evenly spaced; the last ring holds the
    remainder, spread around its full circle; rings fill inside out."""
    spacing = 2.5
    n_points = 6 + 12 + 18 + 25 + 5
    pts = ring_points(n_points, spacing)
    radius = np.hypot(pts[:, 0], pts[:, 1])
    ring = np.round(radius / spacing).astype(int)
    np.testing.assert_allclose(radius, ring * spacing, rtol=0, atol=1e-12)
    assert (np.diff(ring) >= 0).all()
    counts = np.bincount(ring)[1:]
    assert counts.tolist() == [6, 12, 18, 25, 5]
    for k, m in enumerate(counts, start=1):
        ang = np.sort(np.arctan2(pts[ring == k, 1], pts[ring == k, 0]))
        gaps = np.diff(np.append(ang, ang[0] + 2 * np.pi))
        np.testing.assert_allclose(gaps, 2 * np.pi / m, rtol=0, atol=1e-12)
    # the centroid is the chief: every ring (also the last, partial one) is evenly spread
    np.testing.assert_allclose(pts.mean(axis=0), 0.0, atol=1e-12)


def test_ring_points_adjacent_rings_do_not_line_up():
    pts = ring_points(400)
    ring = np.round(np.hypot(pts[:, 0], pts[:, 1]) / 3.0).astype(int)
    ang = np.arctan2(pts[:, 1], pts[:, 0])
    for k in range(1, ring.max()):
        d = ang[ring == k][:, None] - ang[ring == k + 1][None, :]
        gap = np.abs((d + np.pi) % (2 * np.pi) - np.pi).min()
        m, m_next = (ring == k).sum(), (ring == k + 1).sum()
        np.testing.assert_allclose(gap, np.pi / math.lcm(m, m_next), rtol=1e-6)
        assert gap > 1e-6


def test_ring_points_small_counts_and_rejects():
    np.testing.assert_allclose(ring_points(1, 2.0), [[2.0, 0.0]], atol=1e-15)
    assert ring_points(6).shape == (6, 2)
    raises_naming(ValueError, "n_points", ring_points, 0)
    raises_naming(ValueError, "n_points", ring_points, 3.0)
    raises_naming(TypeError, "n_points", ring_points, "3")
    raises_naming(ValueError, "spacing", ring_points, 5, 0.0)
    raises_naming(ValueError, "spacing", ring_points, 5, NAN)
    raises_naming(TypeError, "spacing", ring_points, 5, "wide")


# the desired formation -----------------------------------------------------------------------


def test_desired_is_ring_points_rotating_at_the_orbital_rate():
    n, dt = 0.0011, 10.0
    p = ring_formation(50, spacing=2.0, n=n, dt=dt, duration=300.0)
    assert p.horizon == 30
    m0 = p.desired_means(0)
    np.testing.assert_allclose(m0[:, :2], ring_points(50, 2.0), rtol=0, atol=1e-12)
    for k in (0, 1, 7, 30):
        m = p.desired_means(k)
        th = n * k * dt
        rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        np.testing.assert_allclose(m[:, :2], m0[:, :2] @ rot.T, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(m[:, 2], 0.0)
        np.testing.assert_array_equal(m[:, 5], 0.0)
        # velocity n ẑ × r = (−n y, n x, 0)
        np.testing.assert_allclose(m[:, 3], -n * m[:, 1], rtol=0, atol=1e-15)
        np.testing.assert_allclose(m[:, 4], n * m[:, 0], rtol=0, atol=1e-15)
    assert not np.allclose(p.desired_means(30)[:, :2], m0[:, :2], atol=1e-3)


def test_default_problem_shapes_and_weights(big):
    p = big
    assert p.n_agents == 1000 and p.nx == 6 and p.nu == 3
    assert p.horizon == 6 and len(p.desired) == 7
    assert p.dt == 10.0 and p.n == PAPER_MEAN_MOTION
    P = np.diag([0.5**2] * 3 + [0.005**2] * 3)
    for g in (p.initial, *p.desired):
        assert g.n_components == 1000
        np.testing.assert_array_equal(g.weights, 1.0)
        np.testing.assert_array_equal(g.covs, np.broadcast_to(P, (1000, 6, 6)))
    np.testing.assert_array_equal(p.R, 1e9 * np.eye(3))
    A, B = rfswarm.cw_discrete(PAPER_MEAN_MOTION, 10.0)
    np.testing.assert_array_equal(p.A, A)
    np.testing.assert_array_equal(p.B, B)
    np.testing.assert_array_equal(p.Q, np.zeros((6, 6)))
    assert p.covariance == "fixed" and p.terminal_weight == 1.0
    assert p.alpha == pytest.approx(12 / 1000, rel=1e-15)
    # 6 + 12 + … + 106 = 952 points on 17 full rings, the remaining 48 on the 18th
    assert p.meta == {
        "seed": 0,
        "scenario": "ring_formation",
        "sigma_pos": 0.5,
        "sigma_vel": 0.005,
        "spacing": 3.0,
        "deploy_spacing": 3.0,
        "jitter": 0.2,
        "n_rings": 18,
    }
    radius = np.hypot(*p.desired_means(0)[:, :2].T)
    assert radius.max() == pytest.approx(18 * 3.0)


def test_default_horizon():
    p = ring_formation(7)
    assert p.horizon == 240


def test_alpha_default_and_override():
    for n_agents in (1, 12, 90):
        assert ring_formation(n_agents, duration=30.0).alpha == pytest.approx(12 / n_agents)
    assert ring_formation(90, duration=30.0, alpha=0.5).alpha == 0.5
    assert ring_formation(90, duration=30.0, alpha=0).alpha == 0.0


def test_other_arguments_passed_on():
    Q = 1e-6 * np.eye(6)
    p = ring_formation(
        20,
        duration=50.0,
        dt=5.0,
        n=0.001,
        spacing=4.0,
        deploy_spacing=2.0,
        jitter=0.1,
        sigma_pos=0.3,
        sigma_vel=0.002,
        control_weight=1e7,
        terminal_weight=3.0,
        covariance="propagate",
        process_noise=Q,
    )
    assert p.horizon == 10 and p.dt == 5.0 and p.n == 0.001
    np.testing.assert_array_equal(p.A, rfswarm.cw_discrete(0.001, 5.0)[0])
    np.testing.assert_array_equal(p.R, 1e7 * np.eye(3))
    np.testing.assert_array_equal(p.Q, Q)
    assert p.covariance == "propagate" and p.terminal_weight == 3.0
    np.testing.assert_array_equal(p.initial.covs[0], np.diag([0.09] * 3 + [4e-6] * 3))
    np.testing.assert_array_equal(p.desired[3].covs[19], np.diag([0.09] * 3 + [4e-6] * 3))
    np.testing.assert_allclose(p.desired_means(0)[:, :2], ring_points(20, 4.0), atol=1e-12)
    assert p.meta["spacing"] == 4.0 and p.meta["deploy_spacing"] == 2.0
    assert p.meta["jitter"] == 0.1 and p.meta["n_rings"] == 3


# deployment ----------------------------------------------------------------------------------


def _check_deployment(p, deploy_spacing, jitter):
    m = p.initial.means
    n_agents = m.shape[0]
    side = math.ceil(round(n_agents ** (1 / 3), 9))
    np.testing.assert_array_equal(m[:, 3:], 0.0)  # at rest
    if n_agents > 1:
        assert pairwise(m[:, :3]).min() >= (1 - 2 * jitter) * deploy_spacing - 1e-12
    half = ((side - 1) / 2 + jitter) * deploy_spacing
    assert (np.abs(m[:, :3]) <= half + 1e-12).all()
    # each agent is within jitter·deploy_spacing (per axis) of its own lattice node
    nodes = m[:, :3] / deploy_spacing + (side - 1) / 2
    off = nodes - np.round(nodes)
    assert (np.abs(off) <= jitter + 1e-9).all()
    idx = np.round(nodes).astype(int)
    assert ((idx >= 0) & (idx < side)).all()
    assert len(np.unique(idx, axis=0)) == n_agents


def test_deployment_default(big):
    _check_deployment(big, 3.0, 0.2)
    m = big.initial.means[:, :3]
    assert pairwise(m).min() >= 1.8 - 1e-12
    # spread out, not inside one 2 m box; and jittered, not on the bare lattice
    assert np.ptp(m, axis=0).min() > 20.0
    off = m / 3.0 - np.round(m / 3.0 + 4.5) + 4.5
    assert np.abs(off).max() > 0.15


@pytest.mark.parametrize(
    "n_agents, deploy_spacing, jitter",
    [
        (2, 1.0, 0.49),
        (8, 3.0, 0.2),
        (9, 2.0, 0.0),
        (27, 0.5, 0.3),
        (64, 4.0, 0.45),
        (100, 1.5, 0.2),
    ],
)
def test_deployment_lattice(n_agents, deploy_spacing, jitter):
    p = ring_formation(
        n_agents, seed=5, duration=20.0, deploy_spacing=deploy_spacing, jitter=jitter
    )
    _check_deployment(p, deploy_spacing, jitter)


def test_deployment_without_jitter_is_the_lattice_about_the_chief():
    p = ring_formation(27, duration=20.0, deploy_spacing=2.0, jitter=0.0)
    m = p.initial.means[:, :3]
    np.testing.assert_array_equal(m.mean(axis=0), 0.0)  # the full 3×3×3 cube, centred
    np.testing.assert_array_equal(np.sort(np.unique(m)), [-2.0, 0.0, 2.0])
    assert np.abs(m[0]).max() == 0.0  # nearest the centre first


def test_deploy_spacing_defaults_to_spacing():
    a = ring_formation(30, duration=20.0, spacing=2.0)
    b = ring_formation(30, duration=20.0, spacing=2.0, deploy_spacing=2.0)
    np.testing.assert_array_equal(a.initial.means, b.initial.means)
    c = ring_formation(30, duration=20.0, spacing=2.0, deploy_spacing=5.0)
    assert np.ptp(c.initial.means[:, 0]) > 2 * np.ptp(a.initial.means[:, 0])
    assert c.meta["deploy_spacing"] == 5.0 and a.meta["deploy_spacing"] == 2.0


def test_deterministic_by_seed():
    a = ring_formation(40, seed=3, duration=20.0)
    b = ring_formation(40, seed=3, duration=20.0)
    c = ring_formation(40, seed=4, duration=20.0)
    np.testing.assert_array_equal(a.initial.means, b.initial.means)
    assert not np.array_equal(a.initial.means, c.initial.means)
    # the seed moves the agents only, not the formation
    for k in range(a.horizon + 1):
        np.testing.assert_array_equal(a.desired_means(k), c.desired_means(k))
    assert a.meta["seed"] == 3 and c.meta["seed"] == 4


def test_single_agent():
    p = ring_formation(1, duration=30.0)
    assert p.n_agents == 1 and p.horizon == 3 and p.alpha == 12.0
    assert p.meta["n_rings"] == 1
    assert (np.abs(p.initial.means[0, :3]) <= 0.2 * 3.0).all()
    np.testing.assert_allclose(p.desired_means(0)[0, :2], [3.0, 0.0], atol=1e-15)


def test_accepts_numpy_numbers():
    p = ring_formation(
        np.int64(5), seed=np.int32(2), duration=np.float64(30.0), alpha=np.float32(1)
    )
    assert p.n_agents == 5 and p.horizon == 3 and p.alpha == 1.0
    assert type(p.meta["seed"]) is int and type(p.meta["spacing"]) is float


def test_reachable_from_the_package():
    assert rfswarm.scenarios.ring_formation is ring_formation
    assert scenarios.ring_points is ring_points


# argument checks -----------------------------------------------------------------------------

RING_BAD = [
    ("n_agents", 0),
    ("n_agents", 2.7),
    ("n_agents", 3.0),
    ("seed", -1),
    ("seed", 1.5),
    ("spacing", 0.0),
    ("spacing", -3.0),
    ("spacing", NAN),
    ("spacing", INF),
    ("deploy_spacing", 0.0),
    ("deploy_spacing", -1.0),
    ("deploy_spacing", INF),
    ("jitter", -0.1),
    ("jitter", 0.5),
    ("jitter", NAN),
    ("jitter", INF),
    ("alpha", NAN),
    ("alpha", -1.0),
    ("alpha", INF),
    ("control_weight", 0.0),
    ("control_weight", INF),
    ("dt", 0.0),
    ("dt", NAN),
    ("duration", -10.0),
    ("duration", 4.0),  # less than half a step of dt = 10 s: no horizon
    ("duration", 1e300),  # too many steps
    ("sigma_pos", 0.0),
    ("sigma_pos", 1e-200),  # its square underflows to 0
    ("sigma_vel", NAN),
    ("n", NAN),
    ("n", -1e-3),
    ("terminal_weight", -1.0),
    ("covariance", "smeared"),
    ("process_noise", -np.eye(6)),
    ("process_noise", np.eye(3)),
]


@pytest.mark.parametrize("name, value", RING_BAD, ids=[f"{n}={v!r}"[:40] for n, v in RING_BAD])
def test_ring_formation_rejects(name, value):
    raises_naming(ValueError, name, ring_formation, **{"n_agents": 10, name: value})


@pytest.mark.parametrize(
    "name, value",
    [
        ("n_agents", "3"),
        ("n_agents", True),
        ("seed", None),
        ("spacing", "3"),
        ("deploy_spacing", "3"),
        ("jitter", None),
        ("alpha", "one"),
        ("sigma_pos", [0.5]),
    ],
)
def test_ring_formation_rejects_types(name, value):
    raises_naming(TypeError, name, ring_formation, **{"n_agents": 10, name: value})
