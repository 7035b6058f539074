"""Ray-start jitter: a deterministic per-pixel offset of the sample lattice.

Owns the Python side of the jitter hash (the GLSL side is ``glsl/jitter.glsl``); a leaf, no state.

Samples on the lattice ``t = t_near + k dt`` of every ray start at the box's entry face; on a
smooth surface the sample depth then varies slowly from pixel to pixel and the step quantizes it
into concentric "wood-grain" rings (Scharsach 2005; Engel et al. 2006, Real-Time Volume Graphics,
section 9.1.2). Offsetting each ray's lattice by ``j dt`` with a per-pixel ``j`` in [0, 1),
``t = t_near + (k + j) dt``, trades the rings for fine noise at the same cost.

``j`` comes from an integer hash of the pixel, the PCG hash of Jarzynski and Olano (2020),
``j = pcg(x + pcg(y)) >> 8`` scaled by ``2^-24``: exact in float32, the same in GLSL
(``glsl/jitter.glsl``) and here (:func:`pixel_jitter`, used by :mod:`mrviewer.reference`), and the
same on every frame and every run, so renders stay reproducible and the pixel tests compare the GL
with the numpy reference ray for ray.

References
----------
Jarzynski, M. and Olano, M. (2020). Hash Functions for GPU Rendering. JCGT 9(3).
Engel, K. et al. (2006). Real-Time Volume Graphics, A K Peters, ch. 9.1 (stochastic jittering).
"""
from __future__ import annotations

import numpy as np

__all__ = ["pcg_hash", "pixel_jitter"]


def pcg_hash(v) -> np.ndarray:
    """PCG hash of uint32 values (wrapping uint32 arithmetic, as GLSL's ``uint``)."""
    with np.errstate(over="ignore"):
        state = np.asarray(v, dtype=np.uint32) * np.uint32(747796405) + np.uint32(2891336453)
        word = ((state >> ((state >> np.uint32(28)) + np.uint32(4))) ^ state) * np.uint32(277803737)
    return (word >> np.uint32(22)) ^ word


def pixel_jitter(width: int, height: int) -> np.ndarray:
    """The lattice offset ``j`` in [0, 1) of every pixel, (H, W) float64, row 0 = the bottom row.

    Pixel ``(x, y)`` (column, row from the bottom: GL's window coordinates) gets
    ``(pcg(x + pcg(y)) >> 8) / 2^24``, as ``ray_jitter`` in ``glsl/jitter.glsl``.
    """
    y, x = np.mgrid[0:int(height), 0:int(width)].astype(np.uint32)
    with np.errstate(over="ignore"):
        h = pcg_hash(x + pcg_hash(y))
    return (h >> np.uint32(8)).astype(np.float64) * (1.0 / 16777216.0)
