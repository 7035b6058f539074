"""TF-space distortion of every block at every level: the table D[b, l] (Ljung et al. 2004).

Owns D[b, l] per TF (:func:`distortion_table`, :func:`exact_distortion`); the TF-independent statistics it
reads are :mod:`.statistics`'. No state.

Definition (DESIGN.md, "Beyond the thesis"; Ljung, Lundstrom, Ynnerman 2004, "Transfer function
based adaptive decompression for volume rendering of large medical data sets", section 3)::

    D[b, l] = sum over the level-0 voxels v of block b  || q(v_0) - q(v_l) ||^2        (1)

with ``q(v) = (r a, g a, b a, a)`` the TF's premultiplied RGBA at value ``v``, ``v_0`` the voxel's
own value and ``v_l`` the value level ``l`` reconstructs there. ``D[b, 0] = 0``. Only voxels
inside the volume count (the padding of edge blocks is never rendered).

Opacity scale: ``a`` is the TF's alpha **per unit distance** (``tf.unit_distance_mm``, the
plain LUT alpha of :meth:`TransferFunction.lut`) unless ``step_mm`` is given, in which case it
is corrected to one ray step by thesis eq. 3.1, ``a = 1 - (1 - alpha)^(step_mm / unit)``. The
exact and the fast path use the same :func:`premultiplied_rgba`.

Reconstructions (what ``v_l`` is):

* ``"nearest"``: each level-l sample repeated over its (2^l)^3 level-0 voxels;
* ``"trilinear"``: trilinear interpolation between the block's level-l samples at the level-0
  voxel centres, clamped at the block's sample boundary (what NB, and II inside a block, do
  within one level; DESIGN.md, NB/II): sample coordinate ``u = (k + 0.5) / 2^l - 0.5`` clamped
  to ``[0, s - 1]`` along each axis, ``s = block_size >> l``.

Two ways to get D:

* :func:`exact_distortion` -- eq. (1) by brute force over the voxels (the reference).
* :func:`mrviewer.preprocess.lod.statistics.distortion_stats` once per volume (TF-independent, cached
  with the pyramid), then :func:`distortion_table` per TF. The values are quantised into ``K`` equal bins over the
  volume's value range; per block and level the statistics hold the sparse joint histogram
  ``H[b, l, i, j]`` = number of voxels with ``bin(v_0) = i`` and ``bin(v_l) = j``, folded to
  ``i < j`` (the cost is symmetric) with the diagonal dropped (it costs 0)::

      D~[b, l] = sum_{i<j} H[b, l, i, j] * M[i, j],   M[i, j] = || qbar_i - qbar_j ||^2      (2)

  ``qbar_i`` the mean of ``q`` over bin ``i`` (over its integers for integer data). One gather
  and one segmented sum over the stored pairs: tens of milliseconds for a 512 x 512 x 160 CT.

Binning error. Let ``eps = max_i sup_{x in bin i} || q(x) - qbar_i ||`` (:func:`binning_error`).
Per voxel ``| ||qbar_i - qbar_j|| - ||q(v_0) - q(v_l)|| | <= 2 eps``, hence with ``N`` voxels in
the block and ``d`` the exact per-voxel cost, by Cauchy-Schwarz::

    | D~[b, l] - D[b, l] | <= 4 eps sqrt(N D[b, l]) + 4 eps^2 N                                (3)

Blocks that are invisible under the TF (no value of [min, max] has opacity > 0) have D = 0
exactly in both paths: every q there is 0.
"""
from __future__ import annotations

import numpy as np

from ..blocking import BlockPyramid, gather_level0
from ..row_reads import csr_row_sums, take_rows
from ...transfer import correct_opacity
from .statistics import (DistortionStats, bin_average, bin_edges, check_reconstruction, inside_mask, integer_values,
                         reconstruct_level, value_bins)

__all__ = ["premultiplied_rgba", "exact_distortion", "distortion_table", "binning_error", "bin_means"]


# ------------------------------------------------------------------------------------------------
# q(v): premultiplied RGBA
# ------------------------------------------------------------------------------------------------
def _has_jumps(tf) -> bool:
    return bool(np.any(np.diff(tf.color[:, 0]) == 0) or np.any(np.diff(tf.opacity[:, 0]) == 0))


def premultiplied_rgba(tf, values, step_mm: float | None = None) -> np.ndarray:
    """q(v) = (r a, g a, b a, a) of eq. (1), float64, shape ``values.shape + (4,)``.

    ``a`` is the TF's alpha per ``tf.unit_distance_mm`` (``step_mm`` None) or, with ``step_mm``,
    its eq. 3.1 correction to one step. Piecewise-linear TFs without repeated control values are
    evaluated by ``np.interp`` (the same function as :meth:`TransferFunction.evaluate`, clamped at
    the ends); TFs with jumps by ``evaluate`` itself (its right-continuous semantics).
    """
    x = np.asarray(values, dtype=np.float64)
    out = np.empty(x.shape + (4,), dtype=np.float64)
    if _has_jumps(tf):
        rgba = tf.evaluate(x)
        out[..., :3] = rgba[..., :3]
        a = tf.opacity_at(x)
    else:
        for c in range(3):
            out[..., c] = np.interp(x, tf.color[:, 0], tf.color[:, c + 1])
        a = np.interp(x, tf.opacity[:, 0], tf.opacity[:, 1])
    if step_mm is not None:
        a = correct_opacity(a, step_mm, tf.unit_distance_mm)
    out[..., :3] *= a[..., None]
    out[..., 3] = a
    return out


# ------------------------------------------------------------------------------------------------
# exact reference
# ------------------------------------------------------------------------------------------------
def exact_distortion(voxels: np.ndarray, pyramid: BlockPyramid, tf, reconstruction: str = "nearest", *,
                     step_mm: float | None = None, skip_invisible: bool = True,
                     chunk_blocks: int = 128) -> np.ndarray:
    """D[b, l] of eq. (1) by brute force over every level-0 voxel (the reference).

    Parameters
    ----------
    voxels : ndarray (nz, ny, nx)
        The volume the pyramid was built from.
    pyramid : BlockPyramid
    tf : TransferFunction
    reconstruction : {"nearest", "trilinear"}
        How level l reconstructs a voxel's value (module docstring).
    step_mm : float, optional
        Opacity corrected to this step (eq. 3.1); default the TF's alpha per unit distance.
    skip_invisible : bool
        Skip blocks invisible under the TF (their D is 0 exactly); False computes them too.
    chunk_blocks : int
        Blocks per vectorized chunk (memory ~ chunk * bs^3 * 64 bytes).

    Returns
    -------
    ndarray (n_blocks, n_levels) float64, ``D[:, 0] = 0``.
    """
    check_reconstruction(reconstruction)
    bs, nl = pyramid.block_size, pyramid.n_levels
    D = np.zeros((pyramid.n_blocks, nl), dtype=np.float64)
    ids = np.flatnonzero(tf.visible(pyramid.bmin, pyramid.bmax)) if skip_invisible else np.arange(pyramid.n_blocks)
    integer = np.issubdtype(voxels.dtype, np.integer)
    vmin, vmax = pyramid.value_range
    lut = None
    if integer and vmax - vmin < 1 << 22:               # q at every integer value: exact, a gather
        lut = premultiplied_rgba(tf, np.arange(int(vmin), int(vmax) + 1), step_mm)

    def q(values):
        if lut is not None and np.issubdtype(values.dtype, np.integer):
            return lut[values.astype(np.int64) - int(vmin)]
        return premultiplied_rgba(tf, values, step_mm)

    for c0 in range(0, ids.size, chunk_blocks):
        cid = ids[c0:c0 + chunk_blocks]
        v0 = gather_level0(voxels, cid, bs, pyramid.pad_value)
        inside = inside_mask(cid, voxels.shape, bs)
        q0 = q(v0)
        for level in range(1, nl):
            vl = reconstruct_level(take_rows(pyramid.levels[level], cid), bs, level, reconstruction)
            d = ((q0 - q(vl)) ** 2).sum(axis=-1)
            if inside is not None:
                d *= inside
            D[cid, level] = d.reshape(cid.size, -1).sum(axis=1)
    return D


# ------------------------------------------------------------------------------------------------
# the fast table from the statistics
# ------------------------------------------------------------------------------------------------


def bin_means(stats: DistortionStats, tf, step_mm: float | None = None, samples: int = 32) -> np.ndarray:
    """qbar_i of eq. (2): the mean premultiplied RGBA over each value bin, (n_bins, 4) float64
    (:func:`bin_average` of :func:`premultiplied_rgba`)."""
    return bin_average(stats, lambda x: premultiplied_rgba(tf, x, step_mm), samples)


def binning_error(stats: DistortionStats, tf, step_mm: float | None = None, samples: int = 257) -> float:
    """eps of bound (3): the largest distance from q(x) to its bin's mean qbar, x anywhere in the bin.

    Sampled at ``samples`` points per bin including both edges (and every integer of an integer
    volume's bins), which for a piecewise-linear TF is the supremum up to the sampling step.
    """
    e = bin_edges(stats)
    qbar = bin_means(stats, tf, step_mm)
    t = np.linspace(0.0, 1.0, samples)
    x = e[:-1, None] + t[None, :] * (e[1:] - e[:-1])[:, None]
    eps = float(np.sqrt(((premultiplied_rgba(tf, x, step_mm) - qbar[:, None, :]) ** 2).sum(-1)).max())
    vmin, vmax = stats.value_range
    v = integer_values(stats)
    if v is not None and vmax > vmin:
        d = premultiplied_rgba(tf, v, step_mm) - qbar[value_bins(v, vmin, vmax, stats.n_bins)]
        eps = max(eps, float(np.sqrt((d ** 2).sum(-1)).max()))
    return eps


def distortion_table(stats: DistortionStats, tf, step_mm: float | None = None, *,
                     max_entries: int | None = None) -> np.ndarray:
    """D~[b, l] of eq. (2) for ``tf`` from precomputed statistics, (n_blocks, n_levels) float64.

    ``M[i, j] = ||qbar_i - qbar_j||^2`` (:func:`bin_means`), gathered at the stored pairs, times
    their counts, summed per (block, level) row; blocks invisible under ``tf`` get 0 (exact).
    The error against :func:`exact_distortion` of the same reconstruction obeys bound (3).

    The entries (``stats.pair``, ``stats.count``: numpy, or arrays on disk read by slicing) are
    read in ranges of rows of at most ``max_entries`` entries (default
    :data:`mrviewer.preprocess.row_reads.MAX_READ_ENTRIES`; :func:`~mrviewer.preprocess.row_reads.csr_row_sums`):
    the same table bit for bit, with temporaries of ~20 bytes per entry of one range.
    """
    qbar = bin_means(stats, tf, step_mm)
    M = ((qbar[:, None, :] - qbar[None, :, :]) ** 2).sum(axis=-1).ravel()

    def weights(e0, e1):
        w = M[np.asarray(stats.pair[e0:e1])]
        w *= np.asarray(stats.count[e0:e1])
        return w

    D = csr_row_sums(stats.indptr, weights, max_entries).reshape(stats.n_blocks, stats.n_levels)
    D[~np.asarray(tf.visible(stats.bmin, stats.bmax), dtype=bool)] = 0.0
    return D


