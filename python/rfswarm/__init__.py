"""rfswarm: random-finite-set estimation and decentralized control of large swarms.

A fast Rust core (``rfswarm._core``) with a thin NumPy front. Conventions: agent state
``[x, y, z, ẋ, ẏ, ż]`` in the LVLH frame, SI units; swarm vectors stacked agent-major.
"""

from . import phd, scenarios
from ._core import ConvergenceError, NotStabilizingError, __version__, threads
from .control import IlqrSolution, RfsControlProblem, rfs_ilqr, simulate_policy
from .distance import cs_divergence, l2_distance, rfs_cost
from .dynamics import MU_EARTH, cw_continuous, cw_discrete, mean_motion
from .flight import AgentController, OnboardObserver, export_agent_package, read_agent_package
from .metrics import linear_sum_assignment, ospa
from .mixture import GaussianMixture
from .phd import GmCphdFilter, GmPhdFilter, PhdModel, SpawnTerm, uniform_clutter
from .pipeline import DecentralizedSolution, decentralize
from .solvers import (
    dlqr,
    lqr,
    lqr_cost,
    solve_continuous_lyapunov,
    solve_discrete_lyapunov,
    solve_sylvester,
)
from .sparse import SparseGain, SparseLqrPath, sparse_lqr

__all__ = [
    "threads",
    "ConvergenceError",
    "GaussianMixture",
    "MU_EARTH",
    "NotStabilizingError",
    "__version__",
    "cs_divergence",
    "cw_continuous",
    "cw_discrete",
    "l2_distance",
    "mean_motion",
    "rfs_cost",
    "dlqr",
    "lqr",
    "lqr_cost",
    "solve_continuous_lyapunov",
    "solve_discrete_lyapunov",
    "solve_sylvester",
    "SparseGain",
    "SparseLqrPath",
    "sparse_lqr",
    "IlqrSolution",
    "RfsControlProblem",
    "rfs_ilqr",
    "scenarios",
    "simulate_policy",
    "ospa",
    "linear_sum_assignment",
    "GmCphdFilter",
    "GmPhdFilter",
    "PhdModel",
    "SpawnTerm",
    "uniform_clutter",
    "phd",
    "AgentController",
    "OnboardObserver",
    "export_agent_package",
    "read_agent_package",
    "decentralize",
    "DecentralizedSolution",
]
