"""Empty-space skipping: which invisible blocks a ray may jump over whole.

Owns the skip-whole rule and its flag (:func:`skippable_blocks`, :data:`INDEX_SKIP_WHOLE`); no state.

Every sampling mode skips the *interior* of an invisible block (the block shrunk by half a
voxel): no sample there can have a non-zero opacity. Its half-voxel face shell is another
matter: there ``full`` interpolates the neighbours' voxels and II blends the neighbours' NB
samples or means (thesis eq. 3.4-3.6), so a sample in the shell can take values that the
block itself does not hold. Between two invisible blocks of means -1000 and +1000 HU, say,
the shell passes through 0 HU, which a TF may make opaque.

A block is *skippable whole* when it and its 26 neighbours are invisible and the TF has zero
opacity over the hull [min, max] of the 27 blocks' value ranges: every value a sample in the
block can take, in any mode, is a convex combination of voxels (``full``), of block means or
pyramid averages (II, NB) of those blocks, so it lies in that hull. NB is stricter still: its
sample in an invisible block is the block's mean, so for NB every invisible block is
skippable whole (``glsl/sampling_nb.glsl``).

The flag rides in bit 15 of the index entry's fourth word (:data:`INDEX_SKIP_WHOLE`).
"""
from __future__ import annotations

import numpy as np

#: Bit of the index entry's fourth word set for blocks skippable whole (see the module doc).
INDEX_SKIP_WHOLE = 0x8000


def neighbourhood_reduce(grid: np.ndarray, op) -> np.ndarray:
    """``op`` (np.minimum, np.maximum, np.logical_or, ...) over each cell's 3x3x3 neighbourhood.

    Separable: a 3-wide running reduction along each axis with edge replication (a block at
    the volume's edge has no neighbour beyond it; the edge copy changes no min, max or or).
    """
    m = np.asarray(grid)
    for axis in range(m.ndim):
        pad = [(0, 0)] * m.ndim
        pad[axis] = (1, 1)
        p = np.pad(m, pad, mode="edge")
        n = m.shape[axis]
        sl = lambda a, b: tuple(slice(a, b) if k == axis else slice(None) for k in range(m.ndim))  # noqa: E731
        m = op(op(p[sl(0, n)], p[sl(1, n + 1)]), p[sl(2, n + 2)])
    return m


def skippable_blocks(invisible: np.ndarray, bmin: np.ndarray, bmax: np.ndarray, tf) -> np.ndarray:
    """Blocks a ray may skip whole, shell included, in every sampling mode; bool, shape of ``invisible``.

    Parameters
    ----------
    invisible : ndarray of bool (nbz, nby, nbx)
        Blocks invisible under ``tf`` (their own [min, max] has zero opacity).
    bmin, bmax : ndarray (nbz, nby, nbx)
        Each block's value range, in the volume's unit.
    tf : TransferFunction
        ``tf.visible(lo, hi)`` says whether some value in [lo, hi] has opacity > 0.
    """
    invisible = np.asarray(invisible, dtype=bool)
    lo = neighbourhood_reduce(np.asarray(bmin, dtype=np.float64).reshape(invisible.shape), np.minimum)
    hi = neighbourhood_reduce(np.asarray(bmax, dtype=np.float64).reshape(invisible.shape), np.maximum)
    any_visible = neighbourhood_reduce(~invisible, np.logical_or)
    return invisible & ~any_visible & ~np.asarray(tf.visible(lo, hi), dtype=bool)
