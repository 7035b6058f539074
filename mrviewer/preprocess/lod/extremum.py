"""LOD costs for the maximum and minimum intensity projections: the loss of a block's extremum.

Owns the MIP / MinIP costs (:func:`extremum_costs`); no state.

A MIP shows, on each ray, the largest value the ray meets; a thin bright vessel decides the
pixels it crosses through its peak value. Averaging a block down the pyramid lowers that peak
(a vessel one voxel wide keeps about an eighth of its contrast per level), which the TF-weighted
distortion of compositing does not see: there the vessel's few voxels are a small share of the
block's error. For MIP (MinIP) the cost of block ``b`` at level ``l`` is therefore the change of
its maximum (minimum) as the window shows it,

    C[b, l] = (g(m_0[b]) - g(m_l[b]))^2,   g(v) = clip((v - lo) / (hi - lo), 0, 1),

``m_l[b]`` the extremum of the block's level-``l`` samples. Every sample the ray caster takes in
a block at level ``l`` (NB, and II's blend of neighbours) is a convex combination of level-``l``
samples, so ``m_l`` is the largest (smallest) value the block can show at that level, and
``C[b, 0] = 0``. The allocation (:func:`mrviewer.preprocess.lod.allocation.allocate`) then keeps
at level 0 the blocks whose peak the window would show dimmed the most.

The costs are view-independent: which block holds a ray's maximum depends on the whole ray,
and the budget goes to every block whose extremum would fade.
"""
from __future__ import annotations

import numpy as np

from ...modes import Blend
from ..row_reads import read_rows, row_entries, row_ranges

__all__ = ["level_extrema", "extremum_costs"]


def level_extrema(pyramid, kind: str) -> np.ndarray:
    """The maximum (``kind="max"``) or minimum (``"min"``) of every block at every level: (n_blocks, n_levels).

    Level 0 is the block's own ``bmax`` / ``bmin``; level ``l >= 1`` the extremum of the pyramid's
    level-``l`` samples (the last level is the block's single mean sample).
    """
    if kind not in ("max", "min"):
        raise ValueError("kind must be 'max' or 'min'")
    reduce = np.max if kind == "max" else np.min
    out = np.empty((pyramid.n_blocks, pyramid.n_levels), dtype=np.float64)
    out[:, 0] = pyramid.bmax if kind == "max" else pyramid.bmin
    for level in range(1, pyramid.n_levels):
        data = pyramid.levels[level]                   # numpy or on disk: read in bounded ranges of blocks
        for r0, r1 in row_ranges(data.shape[0], row_entries(data)):
            out[r0:r1, level] = reduce(read_rows(data, r0, r1).reshape(r1 - r0, -1), axis=1)
    return out


def extremum_costs(pyramid, blend: Blend, window) -> np.ndarray:
    """The cost table C[b, l] (n_blocks, n_levels) of ``blend`` MIP or MinIP under ``window``."""
    blend = Blend.parse(blend)
    if not blend.is_extremum:
        raise ValueError(f"extremum costs are for mip and minip (got {blend!r})")
    m = level_extrema(pyramid, "max" if blend is Blend.MIP else "min")
    g = np.clip((m - window.lo) / window.width, 0.0, 1.0)
    return (g - g[:, :1]) ** 2
