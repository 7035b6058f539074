"""The thesis's level-of-detail selection under a texture budget (Towfeek 2007, section 3.3).

Owns the thesis's significance and its greedy fit (:func:`select_lod`); no state.

Given a transfer function (TF), every block is either *invisible* (no value in its
[min, max] has opacity > 0: it takes no texture memory) or gets a level ``l`` in
``0 .. log2(block_size)`` (``(block_size >> l)^3`` samples).

Significance of a block (Towfeek 2007, after Ljung et al.): the number of bins its
binary histogram shares with the TF's non-zero-opacity bins. Blocks start at level 0;
while the packed blocks exceed the budget, the least significant blocks are lowered one
level, least significant first, round after round, until they fit. So more shared bins
mean higher resolution, and a budget larger than needed keeps every visible block at
level 0. A budget too small even for every block at 1^3 keeps them all at 1^3 and warns.
"""
from __future__ import annotations

import numpy as np

from ..atlas_format import atlas_dims
from ..blocking import N_BINS, BlockPyramid
from ..row_reads import read_rows, row_entries, row_ranges
from .report import INVISIBLE, LodReport, budget_texels, level_voxels


def block_significance(pyramid: BlockPyramid, tf) -> np.ndarray:
    """Shared bins between each block's binary histogram and the TF's opaque bins, (n_blocks,) int.

    The histograms (numpy, or an array on disk read by slicing) are read in ranges of blocks of at
    most :data:`mrviewer.preprocess.row_reads.MAX_READ_ENTRIES` bytes.
    """
    vmin, vmax = pyramid.value_range
    tf_bits = np.packbits(tf.opaque_bins(vmin, vmax, N_BINS))
    popcount = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).sum(axis=1)
    hist = pyramid.hist
    out = np.empty(hist.shape[0], dtype=popcount.dtype)
    for r0, r1 in row_ranges(hist.shape[0], row_entries(hist)):
        out[r0:r1] = popcount[np.bitwise_and(read_rows(hist, r0, r1), tf_bits[None, :])].sum(axis=1)
    return out


def block_visibility(pyramid: BlockPyramid, tf) -> np.ndarray:
    """True for blocks with some value in [min, max] of opacity > 0."""
    return np.asarray(tf.visible(pyramid.bmin, pyramid.bmax), dtype=bool)


def fit_levels(levels: np.ndarray, order: np.ndarray, budget_voxels: int, block_size: int,
               max_level: int) -> np.ndarray:
    """Lower blocks one level at a time, in ``order`` (least significant first), until they fit.

    Vectorized per round: the cumulative saving of lowering the candidates in order tells how
    many must go down this round; at most ``max_level`` rounds.
    """
    levels = levels.copy()
    for _ in range(max_level):
        total = int(level_voxels(levels, block_size).sum())
        if total <= budget_voxels:
            break
        cand = order[(levels[order] >= 0) & (levels[order] < max_level)]
        if cand.size == 0:
            break
        lv = levels[cand]
        saving = (block_size >> lv).astype(np.int64) ** 3 - (block_size >> (lv + 1)).astype(np.int64) ** 3
        k = int(np.searchsorted(np.cumsum(saving), total - budget_voxels)) + 1
        levels[cand[:k]] += 1
    return levels


def select_lod(pyramid: BlockPyramid, tf, budget_mb: float = 32.0, *, bytes_per_voxel: int = 2,
               max_texture: int = 2048, force_level: int | None = None,
               region=None) -> tuple[np.ndarray, LodReport]:
    """Choose a level per block (``INVISIBLE`` = -1) so the packed atlas fits ``budget_mb``.

    Parameters
    ----------
    pyramid : BlockPyramid
    tf : TransferFunction
    budget_mb : float
        Texture budget in MiB of atlas voxel data (default 32: a 256^3 16-bit texture).
    bytes_per_voxel : int
        Atlas texel size (2 for 16-bit, 1 for 8-bit data).
    max_texture : int
        GL_MAX_3D_TEXTURE_SIZE; the atlas must fit it on every axis.
    force_level : int, optional
        Put every visible block at this level, ignoring the budget (tests, the eq. 4.6 check).
    region : ndarray (n_blocks,) of bool, optional
        Blocks outside it are invisible (the crop box's, :func:`mrviewer.crop.block_mask`).
    """
    bs = pyramid.block_size
    max_level = pyramid.n_levels - 1
    visible = block_visibility(pyramid, tf)
    if region is not None:
        visible = visible & np.asarray(region, dtype=bool).ravel()
    levels = np.where(visible, 0, INVISIBLE).astype(np.int8)
    warnings: list[str] = []
    budget_mb = float(budget_mb)
    budget_voxels, capped = budget_texels(budget_mb, bytes_per_voxel, bs, max_texture)
    warnings += capped

    if force_level is not None:
        if not 0 <= force_level <= max_level:
            raise ValueError(f"force_level must be in 0..{max_level}")
        levels[visible] = force_level
    else:
        sig = block_significance(pyramid, tf)
        vis_ids = np.flatnonzero(visible)
        order = vis_ids[np.argsort(sig[vis_ids], kind="stable")]
        base = np.where(visible, 0, INVISIBLE).astype(np.int8)

        def atlas_voxels(lv):
            return int(np.prod(atlas_dims(int(level_voxels(lv, bs).sum()), bs, max_texture)))

        target = budget_voxels
        for _ in range(8):
            levels_try = fit_levels(base, order, target, bs, max_level)
            packed = int(level_voxels(levels_try, bs).sum())
            shape = atlas_dims(packed, bs, max_texture)
            atlas_vox = int(np.prod(shape))
            levels = levels_try
            if atlas_vox <= budget_voxels or packed <= int(visible.sum()):
                break
            target -= atlas_vox - budget_voxels  # the atlas's rounding overshot: aim lower
        if atlas_voxels(levels) > budget_voxels:
            # Still over: either the budget is below the atlas's minimum even with every visible
            # block at 1^3 (keep them all at 1^3 and warn), or the atlas's rounding kept
            # overshooting: bisect the largest target whose atlas fits.
            lowest = np.where(visible, max_level, INVISIBLE).astype(np.int8)
            if atlas_voxels(lowest) > budget_voxels:
                levels = lowest
                warnings.append(
                    f"budget {budget_mb:g} MB is too small even with every visible block at 1^3 "
                    f"({atlas_voxels(lowest) * bytes_per_voxel / 2**20:.3f} MB needed: "
                    f"{int(visible.sum())} blocks in an atlas of {bs}^3-texel slots): "
                    "rendering at the lowest level, over budget")
            else:
                lo, hi, levels = 0, budget_voxels, lowest  # fit(0) = lowest fits, fit(budget) did not
                while hi - lo > 1:
                    mid = (lo + hi) // 2
                    levels_try = fit_levels(base, order, mid, bs, max_level)
                    if atlas_voxels(levels_try) <= budget_voxels:
                        lo, levels = mid, levels_try
                    else:
                        hi = mid

    packed = int(level_voxels(levels, bs).sum())
    shape = atlas_dims(packed, bs, max_texture)
    counts = [int(np.count_nonzero(levels == l)) for l in range(max_level + 1)]
    report = LodReport(block_size=bs, counts=counts, invisible=int(np.count_nonzero(levels < 0)),
                       n_blocks=pyramid.n_blocks, full_voxels=int(np.prod(pyramid.shape)),
                       packed_voxels=packed, atlas_shape=shape, bytes_per_voxel=bytes_per_voxel,
                       budget_mb=budget_mb, warnings=warnings)
    return levels, report
