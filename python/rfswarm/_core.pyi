# Type stubs of the native module rfswarm._core (pyo3). Keep in sync with rust/rfswarm-py/src/lib.rs:
# tests/test_stubs.py compares the names and signatures with the compiled module. Every attribute
# of the classes is a read-only #[getter], hence a property here.

from typing import Callable

import numpy as np
import numpy.typing as npt

__version__: str

class ConvergenceError(RuntimeError): ...
class NotStabilizingError(ValueError): ...

_F = npt.NDArray[np.float64]

def mean_motion(a: float, mu: float = ...) -> float: ...
def cw_continuous(n: float) -> tuple[_F, _F]: ...
def cw_discrete(n: float, dt: float) -> tuple[_F, _F]: ...
def mixture_validate(weights: _F, means: _F, covs: _F) -> None: ...
def mixture_propagate(
    weights: _F,
    means: _F,
    covs: _F,
    a: _F,
    b: _F | None = None,
    u: _F | None = None,
    q: _F | None = None,
) -> tuple[_F, _F]: ...
def mixture_evaluate(weights: _F, means: _F, covs: _F, points: _F) -> _F: ...
def rfs_cost(
    fw: _F,
    fm: _F,
    fc: _F,
    gw: _F,
    gm: _F,
    gc: _F,
    alpha: float,
    derivatives: int = 2,
    l2_weight: float = 1.0,
    g_self: tuple[float, float] | None = None,
) -> tuple[float, _F | None, _F | None]: ...

class MixtureCore:
    def __init__(self, weights: _F, means: _F, covs: _F) -> None: ...
    @property
    def n_components(self) -> int: ...
    @property
    def dim(self) -> int: ...

def rfs_cost_mix(
    fmix: MixtureCore,
    gmix: MixtureCore,
    alpha: float,
    derivatives: int = 2,
    l2_weight: float = 1.0,
    g_self: tuple[float, float] | None = None,
) -> tuple[float, _F | None, _F | None]: ...
def mixture_self_inner(weights: _F, means: _F, covs: _F) -> tuple[float, float]: ...
def cs_divergence(
    fw: _F, fm: _F, fc: _F, gw: _F, gm: _F, gc: _F, derivatives: int = 0
) -> tuple[float, _F | None, _F | None]: ...
def solve_continuous_lyapunov(a: _F, q: _F) -> _F: ...
def solve_discrete_lyapunov(a: _F, q: _F) -> _F: ...
def solve_sylvester(a: _F, b: _F, q: _F) -> _F: ...
def dlqr(a: _F, b: _F, q: _F, r: _F) -> tuple[_F, _F]: ...
def lqr(a: _F, b: _F, q: _F, r: _F) -> tuple[_F, _F]: ...
def lqr_cost(
    a: _F, b: _F, q: _F, r: _F, f: _F, b2: _F | None = None, time: str = "discrete"
) -> tuple[float, _F]: ...
def sparse_lqr(
    a: _F,
    b: _F,
    q: _F,
    r: _F,
    gammas: _F,
    b2: _F | None = None,
    time: str = "discrete",
    penalty: str = "weighted_l1",
    rho: float = 100.0,
    eps: float = 1e-4,
    max_iter: int = 100,
    f0: _F | None = None,
    polish: bool = True,
    block: tuple[int, int] | None = None,
    reweight_eps: float = 1e-3,
    method: str = "newton",
    tol: float = 1e-4,
) -> tuple[_F, float, list[dict]]: ...

class RfsControlProblemCore:
    def __init__(
        self,
        a: _F,
        b: _F,
        r: _F,
        q: _F,
        w0: _F,
        m0: _F,
        c0: _F,
        dw: _F,
        dm: _F,
        dc: _F,
        alpha: float,
        l2_weight: float,
        terminal_weight: float,
        propagate: bool,
    ) -> None: ...
    @property
    def horizon(self) -> int: ...
    @property
    def n_agents(self) -> int: ...
    def solve(
        self,
        u0: _F | None = None,
        max_iter: int = 100,
        tol_cost: float = 1e-7,
        tol_grad: float = 1e-6,
        mu0: float = 0.0,
        u_max: float | None = None,
    ) -> dict: ...
    def cost(self, u: _F) -> tuple[float, _F, _F]: ...

def rfs_cost_local(
    fmix: MixtureCore,
    gmix: MixtureCore,
    alpha: float,
    derivatives: int = 2,
    l2_weight: float = 1.0,
    tol: float = 0.0,
    sparse: bool = False,
) -> tuple[float, _F | None, _F | None, tuple[_F, _F, _F] | None]: ...

_I = npt.NDArray[np.int64]
_Bsr = tuple[_F, _I, _I]

# localized LQR (BSR triplets: data (nnzb, r, c), indices, indptr)
def block_psd(h_data: _F, h_indices: _I, h_indptr: _I) -> tuple[float, float, _Bsr]: ...
def local_gains(
    a: _F,
    b: _F,
    r: _F,
    q_data: _F,
    q_indices: _I,
    q_indptr: _I,
    hops: int,
    rows: _I | None = None,
) -> _Bsr: ...
def lqr_cost_probing(
    a: _F,
    b: _F,
    r: _F,
    q_data: _F,
    q_indices: _I,
    q_indptr: _I,
    f_data: _F,
    f_indices: _I,
    f_indptr: _I,
    distance: int,
    tol: float,
    max_steps: int,
) -> tuple[float, int, int, bool, float]: ...
def block_diagonal_margin(
    a: _F, b: _F, f_data: _F, f_indices: _I, f_indptr: _I
) -> float | None: ...
def agent_controls_sparse(
    f_data: _F, f_indices: _I, f_indptr: _I, n_agents: int, x: _F, xbar: _F, ubar: _F
) -> _F: ...

class StructuredProblemCore:
    def __init__(
        self,
        a: _F,
        b: _F,
        r: _F,
        q: _F,
        w0: _F,
        m0: _F,
        c0: _F,
        dw: _F,
        dm: _F,
        dc: _F,
        alpha: float,
        l2_weight: float,
        terminal_weight: float,
        propagate: bool,
        tol: float,
    ) -> None: ...
    def solve(
        self,
        u0: _F | None = None,
        max_iter: int = 200,
        tol_cost: float = 1e-7,
        tol_grad: float = 1e-6,
        max_cg: int = 200,
        u_max: float | None = None,
        progress: Callable[[str], object] | None = None,
    ) -> dict: ...
    def cost(self, u: _F) -> tuple[float, _F]: ...
    def hessian_vector(self, u: _F, v: _F) -> _F: ...

def assignment_warm_start(
    a: _F,
    b: _F,
    r: _F,
    q: _F,
    w0: _F,
    m0: _F,
    c0: _F,
    dw: _F,
    dm: _F,
    dc: _F,
    alpha: float,
    l2_weight: float,
    terminal_weight: float,
    propagate: bool,
    assign: list[int],
    max_iter: int = 200,
    u_max: float | None = None,
) -> _F: ...
def propagate_agents(a: _F, b: _F, x: _F, u: _F) -> _F: ...
def agent_controls(f: _F, x: _F, xbar: _F, ubar: _F, nu: int, nx: int) -> _F: ...
def write_agent_package(
    slot: int,
    n_slots: int,
    dt: float,
    u_max: float | None,
    neighbours: list[int],
    gains: _F,
    u_nominal: _F,
    x_nominal: _F,
    formation: _F,
    observer: dict,
) -> bytes: ...

class PhdModelCore:
    @property
    def dim_x(self) -> int: ...
    @property
    def dim_z(self) -> int: ...
    def __init__(
        self,
        f: _F,
        q: _F,
        h: _F,
        r: _F,
        p_survival: float,
        p_detection: float,
        birth_weights: _F,
        birth_means: _F,
        birth_covs: _F,
        spawn: list[tuple[float, _F, _F, _F]],
    ) -> None: ...

def phd_predict(
    model: PhdModelCore, weights: _F, means: _F, covs: _F, offsets: _F | None = None
) -> tuple[_F, _F, _F]: ...
def phd_update(
    model: PhdModelCore,
    weights: _F,
    means: _F,
    covs: _F,
    z: _F,
    kappa: float,
    clutter: _F | None = None,
    gate_probability: float | None = None,
    prune_threshold: float | None = None,
) -> tuple[_F, _F, _F, float]: ...
def phd_prune(weights: _F, means: _F, covs: _F, threshold: float) -> tuple[_F, _F, _F, float]: ...
def phd_merge(weights: _F, means: _F, covs: _F, threshold: float) -> tuple[_F, _F, _F]: ...
def phd_cap(weights: _F, means: _F, covs: _F, max_components: int) -> tuple[_F, _F, _F, float]: ...
def phd_extract(weights: _F, means: _F, covs: _F) -> _F: ...

class GmPhdFilterCore:
    @property
    def cardinality(self) -> float: ...
    @property
    def pruned_weight(self) -> float: ...
    @property
    def n_components(self) -> int: ...
    def __init__(
        self,
        model: PhdModelCore,
        prune_threshold: float,
        merge_threshold: float,
        max_components: int,
        gate_probability: float | None = None,
        initial: tuple[_F, _F, _F] | None = None,
    ) -> None: ...
    def predict(self, offsets: _F | None = None) -> None: ...
    def means(self) -> _F: ...
    def update(
        self, z: _F, kappa: float, clutter: _F | None = None, reduce: bool = True
    ) -> None: ...
    def step(self, z: _F, kappa: float, clutter: _F | None = None) -> None: ...
    def reduce(self) -> None: ...
    def intensity(self) -> tuple[_F, _F, _F]: ...
    def set_intensity(self, weights: _F, means: _F, covs: _F) -> None: ...
    def extract(self) -> _F: ...

def cphd_predict(
    model: PhdModelCore,
    weights: _F,
    means: _F,
    covs: _F,
    cardinality: _F,
    offsets: _F | None = None,
) -> tuple[_F, _F, _F, _F]: ...
def cphd_update(
    model: PhdModelCore,
    weights: _F,
    means: _F,
    covs: _F,
    cardinality: _F,
    z: _F,
    kappa: float,
    clutter_rate: float,
    clutter: _F | None = None,
    gate_probability: float | None = None,
    prune_threshold: float | None = None,
) -> tuple[_F, _F, _F, _F, float]: ...

class GmCphdFilterCore:
    @property
    def cardinality(self) -> float: ...
    @property
    def cardinality_map(self) -> int: ...
    @property
    def max_cardinality(self) -> int: ...
    @property
    def pruned_weight(self) -> float: ...
    @property
    def n_components(self) -> int: ...
    def __init__(
        self,
        model: PhdModelCore,
        clutter_rate: float,
        max_cardinality: int,
        prune_threshold: float,
        merge_threshold: float,
        max_components: int,
        gate_probability: float | None = None,
        initial: tuple[_F, _F, _F] | None = None,
        initial_cardinality: _F | None = None,
    ) -> None: ...
    def predict(self, offsets: _F | None = None) -> None: ...
    def means(self) -> _F: ...
    def update(
        self, z: _F, kappa: float, clutter: _F | None = None, reduce: bool = True
    ) -> None: ...
    def step(self, z: _F, kappa: float, clutter: _F | None = None) -> None: ...
    def reduce(self) -> None: ...
    def add_births(self, weights: _F, means: _F, covs: _F) -> None: ...
    def intensity(self) -> tuple[_F, _F, _F]: ...
    def set_intensity(self, weights: _F, means: _F, covs: _F) -> None: ...
    def cardinality_distribution(self) -> _F: ...
    def set_cardinality_distribution(self, pmf: _F) -> None: ...
    def extract(self) -> _F: ...

def uniform_clutter(rate: float, low: _F, high: _F) -> float: ...
def threads() -> int: ...
def chi2_quantile(p: float, dof: int) -> float: ...
def ospa(x: _F, y: _F, c: float, p: float) -> tuple[float, float, float]: ...
def greedy_assignment(cost: _F) -> npt.NDArray[np.int64]: ...
def linear_sum_assignment(cost: _F) -> list[int]: ...
def read_agent_package(data: bytes) -> dict: ...
def package_crc32(data: bytes) -> int: ...

class AgentControllerCore:
    @property
    def slot(self) -> int: ...
    @property
    def neighbours(self) -> list[int]: ...
    @property
    def horizon(self) -> int: ...
    def __init__(self, data: bytes) -> None: ...
    def control(self, k: int, own: _F, states: _F, available: list[bool]) -> _F: ...

class FixedPhdCore:
    @property
    def cardinality(self) -> float: ...
    @property
    def cardinality_map(self) -> int: ...
    @property
    def work_capacity(self) -> int: ...
    def __init__(self, data: bytes) -> None: ...
    def set_intensity(self, weights: _F, means: _F, covs: _F) -> None: ...
    def set_cardinality(self, pmf: _F) -> None: ...
    def cardinality_distribution(self) -> _F | None: ...
    def step(self, z: _F, predict: bool = True) -> dict: ...
    def intensity(self) -> tuple[_F, _F, _F]: ...
    def extract(self) -> _F: ...
