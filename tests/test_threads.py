"""The core's parallel kernels give the same bits on one thread and on two.

Each case runs in a fresh interpreter with ``RAYON_NUM_THREADS`` set (rayon reads it once, when
its pool starts), at sizes above the kernels' parallel thresholds: the RFS cost with its Hessian at
N = 120 (with equal covariances, the rows writing straight into the returned Hessian in parallel,
and with general ones, each row factoring its own covariance sums), two iLQR
iterations at N = 64 (the row-parallel kernel on the equal-covariance path, into the stages' own
Hessian buffers) and one GM-PHD scan over 40 000 components (parallel prediction,
per-component preparation, k-d-tree gating and the merge's factorizations; the per-measurement
finalization and the materialization of the updated components stay below their thresholds here).
"""

import os
import subprocess
import sys

import numpy as np

SCRIPT = r"""
import sys
import numpy as np
import rfswarm

out = {"threads": np.array(rfswarm.threads())}
rng = np.random.default_rng(7)
d, n = 6, 120
for general in (False, True):
    def covs():
        if not general:
            return np.broadcast_to(0.5 * np.eye(d), (n, d, d)).copy()
        A = rng.uniform(-0.5, 0.5, (n, d, d))
        return A @ A.transpose(0, 2, 1) + 0.3 * np.eye(d)
    f = rfswarm.GaussianMixture(rng.uniform(0.5, 1.5, n), rng.uniform(-3, 3, (n, d)), covs())
    g = rfswarm.GaussianMixture(np.ones(n), rng.uniform(-3, 3, (n, d)), covs())
    v, gr, H = rfswarm.rfs_cost(f, g, 0.5, 2)
    out[f"cost{int(general)}"] = np.concatenate([[v], gr, H.ravel()])

# iLQR stages evaluate the cost into their own Hessian buffer (the row-parallel kernel on the
# shared, equal-covariance path, into a caller's buffer rather than a returned one)
p = rfswarm.scenarios.star_formation(n_agents=64, seed=3, duration=30.0)
sol = rfswarm.rfs_ilqr(p, method="dense", warm_start="zero", max_iter=2)
out["ilqr"] = np.concatenate([sol.X.ravel(), sol.U.ravel(), sol.K.ravel(), sol.k.ravel()])

# the structured solver: stages, sweeps and the preconditioner run in parallel, reductions in order
p = rfswarm.scenarios.ring_formation(200, seed=3, duration=300.0)
sol = rfswarm.rfs_ilqr(p, method="sparse", max_iter=3)
out["ilqr_sparse"] = np.concatenate([sol.X.ravel(), sol.U.ravel(), sol.cost_history])

# one GM-PHD scan at swarm scale
J = 40000
F = np.eye(6); F[:3, 3:] = np.eye(3)
H = np.hstack([np.eye(3), np.zeros((3, 3))])
birth = rfswarm.GaussianMixture(np.full(5, 0.01), rng.uniform(-1000, 1000, (5, 6)),
                                np.broadcast_to(np.eye(6) * 100.0, (5, 6, 6)).copy())
model = rfswarm.PhdModel(F, 0.1 * np.eye(6), H, np.eye(3), p_survival=0.99, p_detection=0.98,
                         clutter_intensity=1e-8, birth=birth)
x = np.hstack([rng.uniform(-1000, 1000, (J, 3)), rng.normal(size=(J, 3))])
init = rfswarm.GaussianMixture(np.ones(J), x, np.broadcast_to(np.eye(6) * 4.0, (J, 6, 6)).copy())
filt = rfswarm.GmPhdFilter(model, max_components=2 * J, initial=init, gate_probability=0.9999)
Z = x[:, :3] + x[:, 3:] + rng.normal(size=(J, 3))
filt.step(Z)
mix = filt.intensity
out["phd_w"], out["phd_m"], out["phd_P"] = mix.weights, mix.means, mix.covs
np.savez(sys.argv[1], **out)
"""


def _run(threads, path):
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS="1")
    subprocess.run([sys.executable, "-c", SCRIPT, str(path)], env=env, check=True, timeout=600)
    return np.load(path)


def test_one_and_two_threads_agree_bitwise(tmp_path):
    one = _run(1, tmp_path / "one.npz")
    two = _run(2, tmp_path / "two.npz")
    assert int(one["threads"]) == 1
    # the extension is built with the core's rayon kernels; 2 threads were really in use
    assert int(two["threads"]) == 2
    assert set(one.files) == set(two.files)
    for k in one.files:
        if k == "threads":
            continue
        assert one[k].shape == two[k].shape, k
        assert np.array_equal(one[k], two[k]), f"{k}: max diff {np.max(np.abs(one[k] - two[k]))}"
    assert one["phd_w"].size > 1000  # the scan kept a swarm-sized mixture
