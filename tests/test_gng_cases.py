"""Shared shapes, configs and clouds of the GNG tests (no tests here; equal Configs share jit
caches).
"""

import numpy as np

from deformjax import gng
from deformjax.gng import shapes

N, M, D = 256, 32, 3
N_PADDED = 320
QE = 0.01

BCGNG_BATCH = gng.Config.thesis("bcgng", capacity=M, qe_max=QE, growth="batch")
BCGNG_THESIS = gng.Config.thesis("bcgng", capacity=M, qe_max=QE, lam=50)
CGNG_BATCH = gng.Config.thesis("cgng", capacity=M, qe_max=QE, growth="batch", lam=50)
GNG_THESIS = gng.Config.thesis("gng", capacity=M, qe_max=QE, lam=50)


def box_cloud(seed=0, n=N):
    """The small sponge's visible surface (top + four sides of 0.07 x 0.07 x 0.04 m), n points."""
    return shapes.box_surface(n, seed=seed), np.ones(n, bool)


def pad_with_junk(points, mask, n_total, seed):
    """Insert masked junk rows (NaN, inf, huge values) at random places, keeping the valid order."""
    rng = np.random.default_rng(seed)
    n = len(points)
    junk = rng.choice([np.nan, np.inf, 1e6, -3.0], size=(n_total - n, points.shape[1]))
    keep_at = np.sort(rng.choice(n_total, n, replace=False))
    out = np.empty((n_total, points.shape[1]), np.float32)
    out_mask = np.zeros(n_total, bool)
    rest = np.setdiff1d(np.arange(n_total), keep_at)
    out[keep_at], out_mask[keep_at] = points, mask
    out[rest] = junk
    return out, out_mask
