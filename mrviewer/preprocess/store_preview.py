"""The first picture of a large multiscale store, from the store's own coarse level (issue 23, point 4).

Owns :class:`StorePreview` and how it is chosen (:func:`preview_level`) and made (:func:`store_preview`).

An OME-Zarr image already holds a resolution pyramid: the store that ``mrviewer convert`` writes has at level
``k`` the mean of level 0's ``2^k``-cubes, rounded as the block pyramid rounds (:mod:`mrviewer.convert`), so a
16^3 block's level ``k`` (:mod:`.blocking`) is, inside the volume, exactly the store's level ``k`` over the
block's region. The preview reads that level whole (``2048^3`` int16 at level 3: 32 MiB, against 16 GiB of
level 0) and the coarser ones (an eighth each), cuts them into the blocks' samples, and computes the block
meta-data (minimum, maximum, mean, binary histogram, thesis section 3.2) from level ``k``'s, as
:func:`.blocking.process_blocks` does from level 0 (coarser levels the store lacks: from level ``k``'s).
Every block then stands at level ``k``, none lower than the store holds, visible by what level ``k`` shows
under the TF. The viewer draws it at once and builds the volume's own pyramid, the LOD
statistics and the final LOD in the background (:class:`mrviewer.preprocess.lod_state.LodState`).

What is approximate until then: a block's range and histogram are those of its level-``k`` means (a thin bright
structure averaged below the TF's threshold leaves its block invisible, as level ``k`` would draw it anyway);
blocks on the volume's far edges average the voxels present where the block pyramid pads with the minimum.

Chosen where it pays: a volume read lazily from a store whose levels are the convert layout (voxel size ``2^k``
level 0's, first centre at ``(2^k - 1) / 2``, ``ceil(n / 2^k)`` voxels) with its value range in the metadata,
and whose every block does not fit the budget at level 0: the finest level whose blocks do, down to blocks of
2^3 samples (level ``log2(block_size) - 1``).
"""
from __future__ import annotations

from dataclasses import dataclass
import math
import time

import numpy as np

from .blocking import (BlockPyramid, block_grid, block_outputs, level_dtype, pad_value_for, process_blocks,
                       region_blocks)
from .pipeline import bytes_per_voxel

__all__ = ["StorePreview", "preview_level", "store_preview"]


@dataclass(frozen=True)
class StorePreview:
    """The blocks at one level from the store: ``pyramid`` holds that level and the coarser ones (no finer)."""

    level: int
    pyramid: BlockPyramid
    #: seconds to read the level and cut it into blocks
    seconds: float = 0.0


def _store_info(volume):
    info = getattr(volume.voxels, "store_info", None)
    if info is None or volume.in_memory or info.value_range is None:
        return None
    return info


def _is_mean_level(info, k: int) -> bool:
    f = 2.0 ** k
    return info.level_factors[k] == (f, f, f) and info.level_offsets[k] == ((f - 1) / 2,) * 3


def preview_level(volume, budget_mb: float, block_size: int = 16) -> int | None:
    """The store level of the first picture, or None where the volume's own LOD is as quick (see the module doc)."""
    info = _store_info(volume)
    if info is None:
        return None
    grid = block_grid(volume.voxels.shape, block_size)
    n_blocks, bpv = math.prod(grid), bytes_per_voxel(volume.voxels.dtype)
    budget = float(budget_mb) * 2 ** 20
    if n_blocks * block_size ** 3 * bpv <= budget:
        return None                                   # every block fits at level 0: the volume's own LOD
    for k in range(1, min(int(math.log2(block_size)) - 1, len(info.level_paths) - 1) + 1):   # blocks of >= 2^3
        if not _is_mean_level(info, k):
            return None
        if n_blocks * (block_size >> k) ** 3 * bpv <= budget:
            return k
    return None


def store_preview(volume, level: int, block_size: int = 16) -> StorePreview:
    """Read the store's ``level`` and make the blocks' pyramid from it (levels ``level`` .. ``log2(block_size)``)."""
    from ..reading.zarr_store import read_level
    t0 = time.perf_counter()
    info = _store_info(volume)
    if info is None:
        raise ValueError("a store preview needs a volume read lazily from a multiscale store with its value range")
    shape = tuple(int(n) for n in volume.voxels.shape)
    coarse = read_level(info, level)
    want = tuple(-(-n // 2 ** level) for n in shape)
    if coarse.shape != want:
        raise ValueError(f"{info.path}: level {level} has shape {coarse.shape}, not {want} (ceil(n / 2^{level}))")
    vmin, vmax = (float(x) for x in info.value_range)
    s, bs = block_size >> level, block_size
    dtype = np.dtype(volume.voxels.dtype)
    pad = pad_value_for(dtype, vmin)
    blocks = region_blocks(coarse.astype(dtype, copy=False), s, pad)
    grid = block_grid(shape, bs)
    if blocks.shape[0] != math.prod(grid):
        raise ValueError(f"{info.path}: level {level} gives {blocks.shape[0]} blocks, not {math.prod(grid)}")
    out = block_outputs(blocks.shape[0], dtype, s)
    process_blocks(blocks, vmin, vmax, int(math.log2(s)) + 1, out)
    ldt = level_dtype(dtype)
    levels = {level: blocks.astype(ldt, copy=False)}
    for j, derived in out["levels"].items():          # the coarser levels: the store's own (exact means) where held
        k = level + j
        held = k < len(info.level_paths) and _is_mean_level(info, k)
        finer = read_level(info, k) if held else None
        ok = finer is not None and finer.shape == tuple(-(-n // 2 ** k) for n in shape)
        levels[k] = region_blocks(finer.astype(ldt, copy=False), bs >> k, pad) if ok else derived
    pyr = BlockPyramid(block_size=bs, grid=grid, shape=shape, dtype=ldt, pad_value=float(pad),
                       value_range=(vmin, vmax), levels=levels, bmin=out["bmin"], bmax=out["bmax"],
                       bmean=out["bmean"], hist=out["hist"])
    return StorePreview(level=level, pyramid=pyr, seconds=time.perf_counter() - t0)
