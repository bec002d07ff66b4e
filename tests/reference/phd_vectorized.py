"""Fast vectorized NumPy/SciPy GM-PHD filter (Vo & Ma 2006): the baseline the benchmark compares the
Rust filter against.

Same semantics as ``docs/phd.md`` and :mod:`reference.phd` (the clear, loop-based oracle it is
tested against), component order included, organised for speed:

* predict: one batched product per term (births; spawns; survivors) over all components;
* update: η, S, its inverse Cholesky factor (structure-of-arrays: one NumPy operation per scalar
  step of the small factorization, over all components), K and P⁺ once per component; the
  Mahalanobis distances of every (component, measurement) pair at once (``einsum`` on the inverse
  Cholesky factors), in chunks of measurements to bound memory; with gating, candidate pairs come
  from a KD-tree over the measurements (``scipy.spatial.cKDTree``, radius ``sqrt(γ·trace S_j)``
  ≥ the gate ellipsoid's half-axis) and are then tested exactly; normalizers by ``np.bincount``;
* reduce: the prune mask is applied before the updated means are formed (with ``reduce=True``
  only surviving pairs are materialised), merge candidates come from all pairs of means within
  ``sqrt(U·max_i trace P_i)`` (``cKDTree.query_pairs``), tested exactly with the candidate's own
  covariance (inverse Cholesky factors again), and the greedy loop is a pass over the weight order
  with adjacency lists; the merged moments are segment sums (``np.add.reduceat``) over the
  clusters.

Every pre-filter is a superset bound (λ_max ≤ trace for a PSD matrix, and
``dᵀP⁻¹d ≥ |d|²/λ_max(P)``) followed by the exact test, so the result is that of the dense
computation (``gating="dense"`` runs the dense one, for the tests).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import chi2

__all__ = ["VectorizedGmPhd", "extract", "reduce_mixture", "merge", "cap"]

_LOG2PI = math.log(2.0 * math.pi)
_PAIR_CHUNK = 1 << 20  # pairs per dense block


def _mixture_arrays(mix, d):
    if mix is None:
        return np.zeros(0), np.zeros((0, d)), np.zeros((0, d, d))
    if hasattr(mix, "weights"):
        w, m, P = mix.weights, mix.means, mix.covs
    else:
        w, m, P = mix
    w = np.array(w, dtype=np.float64).reshape(-1)
    m = np.array(m, dtype=np.float64).reshape(w.shape[0], d)
    P = np.array(P, dtype=np.float64).reshape(w.shape[0], d, d)
    return w, m, P


def _sym(A):
    return 0.5 * (A + np.swapaxes(A, -1, -2))


def _chol_inv(A):
    """Inverse Cholesky factors of a stack of SPD matrices A (J, d, d): lower-triangular ``Li``
    with ``Li A Liᵀ = I`` (so ``xᵀA⁻¹x = |Li x|²`` and ``A⁻¹ = LiᵀLi``), and ``ln det A`` (J,).

    Structure-of-arrays: each scalar step of the d x d factorization and triangular inversion is one
    NumPy operation over all J matrices (several times faster than ``np.linalg.inv`` on a stack of
    small matrices, which calls LAPACK once per matrix); LAPACK for stacks of fewer than 25·d."""
    J, d, _ = A.shape
    if J < 25 * d:  # small stacks: LAPACK per matrix is faster than O(d³) NumPy calls
        L = np.linalg.cholesky(A)
        return np.tril(np.linalg.inv(L)), 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)
    a = np.ascontiguousarray(np.moveaxis(A, 0, -1))  # (d, d, J)
    L = np.zeros_like(a)
    for j in range(d):
        s = a[j, j] - (L[j, :j] ** 2).sum(axis=0) if j else a[j, j].copy()
        if np.any(~(s > 0)):
            raise np.linalg.LinAlgError("matrix is not positive definite")
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, d):
            t = a[i, j] - (L[i, :j] * L[j, :j]).sum(axis=0) if j else a[i, j]
            L[i, j] = t / L[j, j]
    Li = np.zeros_like(a)
    for i in range(d):
        Li[i, i] = 1.0 / L[i, i]
        for j in range(i):
            Li[i, j] = -(L[i, j:i] * Li[j:i, j]).sum(axis=0) * Li[i, i]
    logdet = 2.0 * np.log(np.stack([L[i, i] for i in range(d)])).sum(axis=0) if d else np.zeros(J)
    return np.ascontiguousarray(np.moveaxis(Li, -1, 0)), logdet


def _sandwich(A, P):
    """A P_j Aᵀ for a stack P (J, n, n): two BLAS products on the stacked rows."""
    J, n, _ = P.shape
    if J == 0:
        return np.zeros((0, A.shape[0], A.shape[0]))
    PAt = (P.reshape(J * n, n) @ A.T).reshape(J, n, A.shape[0])  # P_j Aᵀ
    return np.matmul(A, PAt)  # A (P_j Aᵀ)


def merge(w, m, P, U):
    """Vo & Ma Table II merging, greedy as in docs/phd.md. Returns (w, m, P) in merge order."""
    J, d = m.shape
    if J == 0:
        return w.copy(), m.copy(), P.copy()
    if J == 1:
        return w.copy(), m.copy(), P.copy()
    Li, _ = _chol_inv(P)
    bound = math.sqrt(U * float(np.trace(P, axis1=1, axis2=2).max())) * (1.0 + 1e-9) + 1e-300
    pairs = cKDTree(m).query_pairs(bound, output_type="ndarray")
    # directed edges center -> candidate: candidate i mergeable around center j iff
    # (m_i - m_j)ᵀ P_i⁻¹ (m_i - m_j) <= U; test both directions of each unordered pair.
    if pairs.size:
        a, b = pairs[:, 0], pairs[:, 1]
        D = m[a] - m[b]
        ya = np.einsum("nij,nj->ni", Li[a], D)
        yb = np.einsum("nij,nj->ni", Li[b], D)
        da = np.einsum("ni,ni->n", ya, ya)  # a as candidate (its P_a)
        db = np.einsum("ni,ni->n", yb, yb)  # b as candidate (its P_b)
        centers = np.concatenate([b[da <= U], a[db <= U]])
        cands = np.concatenate([a[da <= U], b[db <= U]])
        o = np.argsort(centers, kind="stable")
        centers, cands = centers[o], cands[o]
        starts = np.searchsorted(centers, np.arange(J + 1))
    else:
        cands = np.zeros(0, dtype=np.intp)
        starts = np.zeros(J + 1, dtype=np.intp)
    order = np.argsort(-w, kind="stable")  # heaviest first, ties: lowest index
    removed = np.zeros(J, dtype=bool)
    cand_list = cands.tolist()
    start_list = starts.tolist()
    rem = removed  # alias for speed
    clusters = []
    for j in order.tolist():
        if rem[j]:
            continue
        s, e = start_list[j], start_list[j + 1]
        if s == e:
            members = [j]
        else:
            members = [j] + [i for i in cand_list[s:e] if not rem[i]]
            members.sort()
        rem[members] = True
        clusters.append(members)
    sizes = np.fromiter((len(c) for c in clusters), dtype=np.intp, count=len(clusters))
    idx = np.fromiter((i for c in clusters for i in c), dtype=np.intp, count=int(sizes.sum()))
    seg = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    wi = w[idx]
    wt = np.add.reduceat(wi, seg)
    mt = np.add.reduceat(wi[:, None] * m[idx], seg, axis=0)
    ok = wt > 0
    head = idx[seg]
    mt = np.where(ok[:, None], mt / np.where(ok, wt, 1.0)[:, None], m[head])
    e = np.repeat(mt, sizes, axis=0) - m[idx]
    Pt = np.add.reduceat(wi[:, None, None] * (P[idx] + e[:, :, None] * e[:, None, :]), seg, axis=0)
    Pt = np.where(ok[:, None, None], Pt / np.where(ok, wt, 1.0)[:, None, None], P[head])
    return wt, mt, Pt


def cap(w, m, P, max_components):
    """The J_max heaviest, sorted by weight descending (stable), when there are more.
    Returns ((w, m, P), the weight of the components dropped)."""
    if w.shape[0] <= max_components:
        return (w, m, P), 0.0
    o = np.argsort(-w, kind="stable")
    return (w[o[:max_components]], m[o[:max_components]], P[o[:max_components]]), float(
        w[o[max_components:]].sum()
    )


def reduce_mixture(w, m, P, T, U, J_max):
    """prune (keep w > T), merge, cap. Returns ((w, m, P), pruned weight, capped weight)."""
    keep = w > T
    dropped = float(w[~keep].sum())
    w, m, P = merge(w[keep], m[keep], P[keep], U)
    out, capped = cap(w, m, P, J_max)
    return out, dropped, capped


def extract(w, m):
    """floor(w + 0.5) copies of the mean of every component with w > 0.5, in order."""
    sel = w > 0.5
    return np.repeat(m[sel], np.floor(w[sel] + 0.5).astype(np.intp), axis=0)


class VectorizedGmPhd:
    """GM-PHD filter with the interface of ``rfswarm.GmPhdFilter`` (``predict``, ``update``,
    ``reduce``, ``step``, ``extract``, ``cardinality``), on NumPy arrays. The weight dropped by the
    last reduction is split into ``pruned_weight`` (prune) and ``capped_weight`` (cap);
    ``dropped_weight`` is their sum.

    ``birth``/``initial``: a GaussianMixture or a tuple ``(w, m, P)``; ``spawn``: a sequence of
    ``(w_β, F_β, d_β, Q_β)``; ``clutter_intensity``: κ or a callable ``Z (M, dz) -> (M,)``.
    ``gating``: ``"kdtree"`` (default) or ``"dense"`` candidate search when ``gate_probability``
    is set (same result).
    """

    def __init__(
        self,
        F,
        Q,
        H,
        R,
        *,
        p_survival,
        p_detection,
        clutter_intensity,
        birth=None,
        spawn=None,
        prune_threshold=1e-5,
        merge_threshold=4.0,
        max_components=100,
        initial=None,
        gate_probability=None,
        gating="kdtree",
    ):
        self.F = np.array(F, dtype=np.float64)
        self.Q = np.array(Q, dtype=np.float64)
        self.H = np.array(H, dtype=np.float64)
        self.R = np.array(R, dtype=np.float64)
        self.dx = self.F.shape[0]
        self.dz = self.H.shape[0]
        self.p_s = float(p_survival)
        self.p_d = float(p_detection)
        self.clutter = clutter_intensity
        self.birth = _mixture_arrays(birth, self.dx)
        self.spawn = [
            (float(wb), np.array(Fb, float), np.array(db, float).reshape(-1), np.array(Qb, float))
            for (wb, Fb, db, Qb) in (spawn or ())
        ]
        self.T = float(prune_threshold)
        self.U = float(merge_threshold)
        self.J_max = int(max_components)
        self.gamma = (
            None if gate_probability is None else float(chi2.ppf(gate_probability, self.dz))
        )
        if gating not in ("kdtree", "dense"):
            raise ValueError("gating: 'kdtree' or 'dense'")
        self.gating = gating
        self.w, self.m, self.P = _mixture_arrays(initial, self.dx)
        self.pruned_weight = 0.0  # weight dropped by the last prune (docs/phd.md)
        self.capped_weight = 0.0  # weight dropped by the last cap

    # the fields of a rfswarm.targets.TargetScenario that are arguments of the same name here
    SCENARIO_ARGS = ("p_survival", "p_detection", "clutter_intensity", "birth", "spawn", "initial")

    @classmethod
    def from_scenario(cls, sc, **options):
        """The filter of a ``rfswarm.targets.TargetScenario``: its model, birth and spawn terms,
        started from its initial intensity; ``options``: the thresholds, gate and gating."""
        return cls(
            sc.F, sc.Q, sc.H, sc.R, **{k: getattr(sc, k) for k in cls.SCENARIO_ARGS}, **options
        )

    # -- intensity -------------------------------------------------------------------------------
    @property
    def intensity(self):
        return self.w, self.m, self.P

    @property
    def cardinality(self) -> float:
        return float(self.w.sum())

    def extract(self):
        return extract(self.w, self.m)

    # -- predict ---------------------------------------------------------------------------------
    def predict(self):
        w, m, P = self.w, self.m, self.P
        ws, ms, Ps = [self.birth[0]], [self.birth[1]], [self.birth[2]]
        for wb, Fb, db, Qb in self.spawn:
            ws.append(wb * w)
            ms.append(m @ Fb.T + db)
            Ps.append(_sandwich(Fb, P) + Qb)
        ws.append(self.p_s * w)
        ms.append(m @ self.F.T)
        Ps.append(_sandwich(self.F, P) + self.Q)
        self.w = np.concatenate(ws)
        self.m = np.concatenate(ms, axis=0)
        self.P = np.concatenate(Ps, axis=0)
        return self

    # -- update ----------------------------------------------------------------------------------
    def _kappa(self, clutter, Z):
        c = self.clutter if clutter is None else clutter
        M = Z.shape[0]
        if callable(c):
            k = np.asarray(c(Z), dtype=np.float64).reshape(-1)
        else:
            k = np.asarray(c, dtype=np.float64)
            k = np.full(M, float(k)) if k.ndim == 0 else k.reshape(-1)
        if k.shape != (M,):
            raise ValueError(f"clutter: expected {M} values, got shape {k.shape}")
        return k

    def _pairs(self, Z, eta, Linv):
        """Existing pairs (j, l) sorted by (l, j) and their Mahalanobis distances."""
        J, M = eta.shape[0], Z.shape[0]
        if J == 0 or M == 0:
            e = np.zeros(0, dtype=np.intp)
            return e, e, np.zeros(0)
        if self.gamma is not None and self.gating == "kdtree":
            # Euclidean pre-gate: the ellipsoid {d² <= γ} lies in the ball of radius sqrt(γ λ_max(S))
            radius = np.sqrt(self.gamma * self._trS) * (1.0 + 1e-9)
            hits = cKDTree(Z).query_ball_point(eta, radius, return_sorted=False)
            counts = np.fromiter((len(h) for h in hits), dtype=np.intp, count=J)
            jj = np.repeat(np.arange(J), counts)
            ll = np.fromiter((i for h in hits for i in h), dtype=np.intp, count=int(counts.sum()))
            nu = Z[ll] - eta[jj]
            y = np.einsum("nab,nb->na", Linv[jj], nu)
            d2 = np.einsum("na,na->n", y, y)
            ok = d2 <= self.gamma
            jj, ll, d2 = jj[ok], ll[ok], d2[ok]
            o = np.lexsort((jj, ll))
            return jj[o], ll[o], d2[o]
        # dense: all pairs, measurement-major, in chunks of measurements
        js, ls, ds = [], [], []
        step = max(1, _PAIR_CHUNK // max(J, 1))
        for l0 in range(0, M, step):
            Zc = Z[l0 : l0 + step]
            nu = Zc[:, None, :] - eta[None, :, :]  # (Mc, J, dz)
            y = np.einsum("jab,ljb->lja", Linv, nu)
            d2 = np.einsum("lja,lja->lj", y, y)
            if self.gamma is None:
                ll, jj = np.divmod(np.arange(d2.size), J)
                ds.append(d2.reshape(-1))
            else:
                ll, jj = np.nonzero(d2 <= self.gamma)
                ds.append(d2[ll, jj])
            js.append(jj)
            ls.append(ll + l0)
        return np.concatenate(js), np.concatenate(ls), np.concatenate(ds)

    def update(self, Z, *, reduce=True, clutter=None):
        H, R = self.H, self.R
        Z = np.asarray(Z, dtype=np.float64).reshape(-1, self.dz)
        w, m, P = self.w, self.m, self.P
        J = w.shape[0]
        pd = self.p_d
        kappa = self._kappa(clutter, Z)
        # per component, independent of z
        eta = m @ H.T
        PHt = (P.reshape(J * self.dx, self.dx) @ H.T).reshape(J, self.dx, self.dz)
        S = _sym(np.matmul(H, PHt) + R)
        Linv, logdet = _chol_inv(S)
        Sinv = np.matmul(np.swapaxes(Linv, 1, 2), Linv)
        K = np.matmul(PHt, Sinv)  # P Hᵀ S⁻¹
        Pplus = _sym(P - np.matmul(np.matmul(K, S), np.swapaxes(K, 1, 2)))
        self._trS = np.trace(S, axis1=1, axis2=2)
        jj, ll, d2 = self._pairs(Z, eta, Linv)
        t = pd * w[jj] * np.exp(-0.5 * d2 - 0.5 * (self.dz * _LOG2PI + logdet[jj]))
        denom = kappa + np.bincount(ll, weights=t, minlength=Z.shape[0])
        safe = denom > 0
        wdet = np.where(safe[ll], t / np.where(safe, denom, 1.0)[ll], 0.0)
        wmiss = (1.0 - pd) * w
        if reduce:
            km, kd = wmiss > self.T, wdet > self.T
            dropped = float(wmiss[~km].sum() + wdet[~kd].sum())
            jk, lk = jj[kd], ll[kd]
            mdet = m[jk] + np.einsum("nab,nb->na", K[jk], Z[lk] - eta[jk])
            w2 = np.concatenate([wmiss[km], wdet[kd]])
            m2 = np.concatenate([m[km], mdet], axis=0)
            P2 = np.concatenate([P[km], Pplus[jk]], axis=0)
            w2, m2, P2 = merge(w2, m2, P2, self.U)
            (self.w, self.m, self.P), self.capped_weight = cap(w2, m2, P2, self.J_max)
            self.pruned_weight = dropped
        else:
            mdet = m[jj] + np.einsum("nab,nb->na", K[jj], Z[ll] - eta[jj])
            self.w = np.concatenate([wmiss, wdet])
            self.m = np.concatenate([m, mdet], axis=0)
            self.P = np.concatenate([P, Pplus[jj]], axis=0)
        return self

    def reduce(self):
        (self.w, self.m, self.P), self.pruned_weight, self.capped_weight = reduce_mixture(
            self.w, self.m, self.P, self.T, self.U, self.J_max
        )
        return self

    @property
    def dropped_weight(self) -> float:
        """Weight dropped by the last reduction: pruned + capped (never redistributed)."""
        return self.pruned_weight + self.capped_weight

    def step(self, Z):
        self.predict()
        return self.update(Z)
