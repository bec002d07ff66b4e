"""Scenario and problem constructors check their own arguments up front: a bad value is a
ValueError (TypeError for a wrong type) whose message starts with the argument's name, raised
before anything is built or solved."""

from __future__ import annotations

import math
import re
from dataclasses import replace

import numpy as np
import pytest

import rfswarm
import rfswarm.pipeline
from rfswarm import _validate
from rfswarm.closed_loop import (
    ClosedLoopConfig,
    initial_solution,
    plan_problem,
    simulate,
    simulate_cases,
)
from rfswarm.control import RfsControlProblem, rfs_ilqr
from rfswarm.pipeline import block_pattern, decentralize, default_gammas
from rfswarm.scenarios import rotating_formation, star_formation, star_points

NAN, INF = math.nan, math.inf


def raises_naming(exc, name, fun, *args, **kwargs):
    """``fun(*args, **kwargs)`` raises ``exc`` with a message that starts with ``name``."""
    with pytest.raises(exc, match=rf"^{re.escape(name)}\b"):
        fun(*args, **kwargs)


# star_formation ------------------------------------------------------------------------------

STAR_BAD = [
    ("alpha", NAN),
    ("alpha", -1.0),
    ("control_weight", -1.0),
    ("control_weight", 0.0),
    ("control_weight", INF),
    ("duration", NAN),
    ("duration", -10.0),
    ("duration", 4.0),  # less than half a step of dt = 10 s: no horizon
    ("dt", 0.0),
    ("dt", INF),
    ("duration", 1e300),  # too many steps
    ("sigma_pos", 0.0),
    ("sigma_pos", -0.5),
    ("sigma_pos", 1e-200),  # its square underflows to 0
    ("sigma_vel", NAN),
    ("n", NAN),
    ("n", -1e-3),
    ("spread", -1.0),
    ("outer_radius", NAN),
    ("inner_radius", -1.0),
    ("terminal_weight", -1.0),
    ("n_agents", 0),
    ("n_agents", 2.7),
    ("n_agents", 3.0),
    ("seed", -1),
    ("seed", 1.5),
    ("covariance", "smeared"),
    ("process_noise", -np.eye(6)),
    ("process_noise", np.eye(3)),
    ("process_noise", np.full((6, 6), NAN)),
]


@pytest.mark.parametrize("name, value", STAR_BAD, ids=[f"{n}={v!r}"[:40] for n, v in STAR_BAD])
def test_star_formation_rejects(name, value):
    raises_naming(ValueError, name, star_formation, **{"duration": 30.0, name: value})


@pytest.mark.parametrize("name, value", STAR_BAD, ids=[f"{n}={v!r}"[:40] for n, v in STAR_BAD])
def test_star_formation_rejects_with_default_duration(name, value):
    """The same with the other arguments at their defaults (a 240-step horizon)."""
    raises_naming(ValueError, name, star_formation, **{name: value})


@pytest.mark.parametrize(
    "name, value", [("n_agents", "3"), ("n_agents", True), ("alpha", "one"), ("seed", None)]
)
def test_star_formation_rejects_types(name, value):
    raises_naming(TypeError, name, star_formation, **{name: value})


def test_star_formation_accepts_numpy_numbers():
    p = star_formation(n_agents=np.int64(3), seed=np.int32(2), duration=np.float64(30.0))
    assert p.n_agents == 3 and p.horizon == 3
    assert type(p.meta["seed"]) is int and type(p.dt) is float


def test_star_points_and_rotating_formation():
    raises_naming(ValueError, "n_points", star_points, 2.7)
    raises_naming(ValueError, "n_points", star_points, 0)
    raises_naming(ValueError, "outer_radius", star_points, 4, outer_radius=-1.0)
    raises_naming(ValueError, "inner_radius", star_points, 4, inner_radius=NAN)
    pts = star_points(4)
    raises_naming(ValueError, "points_xy", rotating_formation, np.zeros((4, 3)), 1e-3, 0.0)
    raises_naming(ValueError, "points_xy", rotating_formation, np.full((4, 2), NAN), 1e-3, 0.0)
    raises_naming(ValueError, "rate", rotating_formation, pts, NAN, 0.0)
    raises_naming(ValueError, "t", rotating_formation, pts, 1e-3, INF)


# RfsControlProblem ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small():
    return star_formation(n_agents=2, duration=30.0)


def _fields(p):
    return dict(
        A=p.A, B=p.B, R=p.R, initial=p.initial, desired=p.desired, alpha=p.alpha, Q=p.Q, dt=p.dt
    )


PROBLEM_BAD = [
    ("alpha", NAN),
    ("alpha", -1.0),
    ("terminal_weight", INF),
    ("terminal_weight", -1.0),
    ("l2_weight", -1.0),
    ("l2_weight", NAN),
    ("dt", 0.0),
    ("dt", NAN),
    ("n", NAN),
    ("n", -1.0),
    ("R", -np.eye(3)),
    ("R", np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])),
    ("R", np.eye(2)),
    ("R", np.diag([1.0, NAN, 1.0])),
    ("Q", -np.eye(6)),
    ("Q", np.eye(5)),
    ("A", np.zeros((6, 5))),
    ("A", np.full((6, 6), NAN)),
    ("B", np.zeros((5, 3))),
    ("B", np.full((6, 3), INF)),
    ("covariance", "smeared"),
]


@pytest.mark.parametrize("name, value", PROBLEM_BAD, ids=[n for n, _ in PROBLEM_BAD])
def test_problem_rejects(small, name, value):
    kw = _fields(small) | {name: value}
    raises_naming(ValueError, name, RfsControlProblem, **kw)


def test_problem_rejects_meta_type(small):
    raises_naming(TypeError, "meta", RfsControlProblem, **_fields(small), meta=[1])


@pytest.mark.parametrize(
    "name, value", [("tol_cost", NAN), ("tol_grad", -1.0), ("mu0", NAN), ("mu0", -1.0)]
)
def test_rfs_ilqr_rejects_before_the_warm_start(small, monkeypatch, name, value):
    def no_work(*args, **kwargs):
        raise AssertionError("work started before the arguments were checked")

    monkeypatch.setattr(rfswarm.control, "assignment_warm_start", no_work)
    raises_naming(ValueError, name, rfs_ilqr, small, **{name: value})


# decentralize and friends --------------------------------------------------------------------

DEC_BAD = [
    ("gammas", []),
    ("gammas", [0.0, NAN]),
    ("gammas", [-1.0]),
    ("gammas", [[0.0, 1.0]]),
    ("rho", 0.0),
    ("rho", NAN),
    ("max_iter", 0),
    ("max_iter", 2.7),
    ("ilqr_max_iter", 0),
    ("ilqr_max_iter", 2**63),
    ("seed", -1),
    ("block", (3,)),
    ("block", (0, 6)),
    ("block", (3, 6.5)),
    ("block", 3),
    ("process_noise", -np.eye(6)),
    ("process_noise", np.zeros((6, 6))),  # Cholesky-factored: must be definite
    ("process_noise", np.eye(3)),
    ("penalty", "l3"),
    ("design_point", "middle"),
]


@pytest.fixture
def no_solve(monkeypatch):
    """Make any iLQR solve in the pipeline fail the test: the checks come first."""

    def no_work(*args, **kwargs):
        raise AssertionError("iLQR started before the arguments were checked")

    monkeypatch.setattr(rfswarm.pipeline, "rfs_ilqr", no_work)


@pytest.mark.parametrize("name, value", DEC_BAD, ids=[f"{n}={v!r}"[:40] for n, v in DEC_BAD])
def test_decentralize_rejects_up_front(small, no_solve, name, value):
    raises_naming(ValueError, name, decentralize, small, **{name: value})


def test_decentralize_rejects_types(small, no_solve):
    raises_naming(TypeError, "problem", decentralize, "star")
    raises_naming(TypeError, "progress", decentralize, small, progress="log")
    raises_naming(TypeError, "ilqr_solution", decentralize, small, ilqr_solution=object())


def test_decentralize_rejects_a_solution_of_another_problem(small):
    other = star_formation(n_agents=3, duration=30.0)
    sol = rfs_ilqr(other, max_iter=2)
    raises_naming(ValueError, "ilqr_solution", decentralize, small, ilqr_solution=sol)


def test_named_cases_default_gammas_and_block_pattern(small):
    sol = decentralize(small, gammas=[0.0], simulate=False, ilqr_max_iter=5)
    raises_naming(ValueError, "target_ratio", sol.named_cases, 1.5)
    raises_naming(ValueError, "target_ratio", sol.named_cases, NAN)
    raises_naming(ValueError, "J_c", default_gammas, NAN, 10)
    raises_naming(ValueError, "nnz_c", default_gammas, 1.0, -1)
    raises_naming(ValueError, "n", default_gammas, 1.0, 10, 0)
    raises_naming(ValueError, "nu", block_pattern, np.zeros((6, 12)), 0, 6)
    raises_naming(ValueError, "F", block_pattern, np.zeros((6, 11)), 3, 6)


# ClosedLoopConfig and the closed loop --------------------------------------------------------

CONFIG_BAD = [
    ("n_agents", 0),
    ("n_agents", 2.7),
    ("dt", 0.0),
    ("dt", NAN),
    ("duration", NAN),
    ("duration", 4.0),
    ("duration", 1e300),  # too many steps
    ("mean_motion", -1e-3),
    ("death_times", (NAN,)),
    ("death_times", (2.0,)),  # rounds to step 0: before the first step
    ("birth_times", (-100.0,)),
    ("birth_times", ((1.0, 2.0),)),
    ("death_rate", -1.0),
    ("birth_rate", INF),
    ("deploy_point", (0.0, 0.0)),
    ("deploy_point", (0.0, NAN, 0.0)),
    ("deploy_sigma", -1.0),
    ("spread", NAN),
    ("p_detection", 1.5),
    ("p_detection", -0.1),
    ("p_detection", NAN),
    ("clutter_rate", -1.0),
    ("clutter_box", (20.0, 20.0, 0.0, 0.05, 0.05, 0.05)),
    ("clutter_box", (20.0, 20.0, 20.0)),
    ("sigma_position", 0.0),
    ("sigma_velocity", NAN),
    ("process_noise_position", -1.0),
    ("process_noise_velocity", INF),
    ("p_survival", 2.0),
    ("adaptive_birth_weight", -1.0),
    ("initial_sigma_position", 0.0),
    ("initial_sigma_velocity", -1.0),
    ("birth_weight", NAN),
    ("maneuver_sigma", -1.0),
    ("prune_threshold", NAN),
    ("merge_threshold", NAN),
    ("merge_threshold", -1.0),
    ("max_components", 0),
    ("max_components", 2.7),
    ("gate_probability", 1.0),
    ("gate_probability", 0.0),
    ("replan_horizon", 1.0),
    ("replan_horizon", -5.0),
    ("confirm_steps", 0),
    ("association_gate", 0.0),
    ("sigma_pos_component", 0.0),
    ("sigma_vel_component", -1.0),
    ("control_weight", 0.0),
    ("alpha", NAN),
    ("outer_radius", -1.0),
    ("inner_radius", NAN),
    ("gamma_localized_rel", -1.0),
    ("gamma_decentralized_rel", NAN),
    ("ilqr_max_iter", 0),
]


@pytest.mark.parametrize("name, value", CONFIG_BAD, ids=[f"{n}={v!r}"[:40] for n, v in CONFIG_BAD])
def test_closed_loop_config_rejects(name, value):
    raises_naming(ValueError, name, ClosedLoopConfig, **{name: value})
    raises_naming(ValueError, name, replace, ClosedLoopConfig(), **{name: value})


@pytest.mark.parametrize(
    "name, value",
    [("n_agents", "12"), ("measure_velocity", "yes"), ("death_times", ("soon",)), ("dt", None)],
)
def test_closed_loop_config_rejects_types(name, value):
    raises_naming(TypeError, name, ClosedLoopConfig, **{name: value})


def test_closed_loop_config_normalizes():
    cfg = ClosedLoopConfig(
        n_agents=np.int64(4),
        death_times=[300],
        birth_times=np.array([600.0]),
        deploy_point=np.zeros(3),
        merge_threshold=INF,
        gate_probability=None,
    )
    assert type(cfg.n_agents) is int and cfg.n_agents == 4
    assert cfg.death_times == (300.0,) and cfg.birth_times == (600.0,)
    assert cfg.deploy_point == (0.0, 0.0, 0.0)
    # an event time after the end of the run is allowed (the default events in a shorter run)
    assert ClosedLoopConfig(duration=600.0).death_times == (800.0,)


def test_simulate_checks_a_config_changed_in_place():
    cfg = ClosedLoopConfig(n_agents=3, duration=100.0, death_times=(), birth_times=())
    cfg.p_detection = 2.0
    raises_naming(ValueError, "p_detection", simulate, cfg)
    raises_naming(ValueError, "p_detection", initial_solution, cfg)


def test_simulate_and_friends_reject():
    cfg = ClosedLoopConfig(n_agents=3, duration=100.0, death_times=(), birth_times=())
    raises_naming(ValueError, "control", simulate, cfg, control="lqr")
    raises_naming(ValueError, "seed", simulate, cfg, seed=-1)
    raises_naming(ValueError, "seed", simulate, cfg, seed=1.5)
    raises_naming(ValueError, "seed", initial_solution, cfg, seed=-2)
    raises_naming(TypeError, "config", simulate, {"n_agents": 3})
    raises_naming(TypeError, "initial_solution", simulate, cfg, initial_solution="sol")
    raises_naming(TypeError, "progress", simulate, cfg, progress=1)
    raises_naming(ValueError, "controls", simulate_cases, cfg, controls=["lqr"])
    raises_naming(TypeError, "controls", simulate_cases, cfg, controls="centralized")
    x0 = np.zeros((3, 6))
    raises_naming(ValueError, "start", plan_problem, cfg, -1, x0)
    raises_naming(ValueError, "start", plan_problem, cfg, cfg.steps, x0)
    raises_naming(ValueError, "initial_states", plan_problem, cfg, 0, np.zeros((3, 3)))
    raises_naming(ValueError, "initial_states", plan_problem, cfg, 0, np.full((3, 6), NAN))


# the helpers ---------------------------------------------------------------------------------


def test_validate_helpers():
    assert _validate.integer(np.int16(5), "k", ge=1) == 5
    assert type(_validate.integer(np.uint8(5), "k")) is int
    raises_naming(ValueError, "k", _validate.integer, 5.0, "k")
    raises_naming(TypeError, "k", _validate.integer, np.bool_(True), "k")
    raises_naming(ValueError, "k", _validate.integer, 0, "k", ge=1)
    assert _validate.finite(np.float32(0.5), "p", ge=0, le=1) == 0.5
    assert _validate.finite(INF, "t", ge=0, allow_inf=True) == INF
    raises_naming(ValueError, "t", _validate.finite, NAN, "t", allow_inf=True)
    with pytest.raises(ValueError, match=r"^alpha: must be finite and >= 0, got nan$"):
        _validate.finite(NAN, "alpha", ge=0)
    with pytest.raises(ValueError, match=r"^p: must be finite and in \[0, 1\], got 1.5$"):
        _validate.finite(1.5, "p", ge=0, le=1)
    with pytest.raises(ValueError, match=r"^g: entry 1 must be finite and >= 0, got -2.0$"):
        _validate.finite_array([1.0, -2.0], "g", 1, ge=0)
    raises_naming(ValueError, "c", _validate.choice, "x", "c", ("a", "b"))
    assert _validate.symmetric_matrix(np.zeros((2, 2)), "Q", 2, definite=False).shape == (2, 2)
    raises_naming(
        ValueError, "R", _validate.symmetric_matrix, np.zeros((2, 2)), "R", 2, definite=True
    )
