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
under the TF. The viewer draws it at once.

The finer levels stay in the store: :class:`StoreLevelBlocks` gives level ``j < k`` of the blocks (level 0 is
the volume itself) by reading the store's level ``j`` only where blocks are asked for. So the next change can
choose the thesis's LOD under the budget from the preview's meta-data and read only the blocks it keeps,
at the level it keeps them (the visible ones; no invisible block is read): the budget's worth of data instead of
the whole volume. The volume's own pyramid, the LOD statistics and the final LOD come after that, in the
background (:class:`mrviewer.preprocess.lod_state.LodState`).

What is approximate until then: a block's range and histogram are those of its level-``k`` means (a thin bright
structure averaged below the TF's threshold leaves its block invisible, as level ``k`` would draw it anyway);
blocks on the volume's far edges average the voxels present where the block pyramid pads with the minimum.

Chosen where it pays: a volume read lazily from a store whose levels are the convert layout (voxel size ``2^k``
level 0's, first centre at ``(2^k - 1) / 2``, ``ceil(n / 2^k)`` voxels) with its value range in the metadata,
and whose every block does not fit the budget at level 0: the finest level whose blocks do, down to blocks of
2^3 samples (level ``log2(block_size) - 1``).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
import math
import os
import time

import numpy as np

from .blocking import (BlockPyramid, block_grid, block_outputs, gather_from_store, level_dtype, pad_value_for,
                       process_blocks, region_blocks)
from .pipeline import bytes_per_voxel

__all__ = ["StorePreview", "StoreLevelBlocks", "preview_level", "store_preview", "STORE_READ_BLOCKS"]

#: Edge, in blocks, of the boxes a :class:`StoreLevelBlocks` read groups its blocks by (one read per box): a
#: 64^3 chunk of ``mrviewer convert``'s store holds 4^3 blocks at level 0, 8^3 at level 1.
STORE_READ_BLOCKS = 8
#: Fewest blocks per thread of the preview's block meta-data.
PART_BLOCKS = 4096


@dataclass(frozen=True)
class StorePreview:
    """The blocks at one level from the store: ``pyramid`` holds that level and the coarser ones (no finer)."""

    level: int
    pyramid: BlockPyramid
    #: seconds to read the level and cut it into blocks
    seconds: float = 0.0
    #: whether the pyramid has every level (those finer than ``level`` read from the store on demand), so that a
    #: LOD of any levels can be packed from it
    complete: bool = False


class StoreLevelBlocks:
    """Level ``j`` of every block, (n_blocks, s, s, s) with ``s = block_size >> j``, read from the store's level ``j``
    only for the blocks asked for (``get_orthogonal_selection((ids, ...))`` or ``[ids]``, as
    :func:`~mrviewer.preprocess.row_reads.take_rows` reads any per-block array): each box of
    :data:`STORE_READ_BLOCKS`^3 blocks that holds some is read once (:func:`~.blocking.gather_from_store`), beyond
    the level's edge padded with ``pad``."""

    def __init__(self, voxels, block_size: int, n_blocks: int, dtype, pad: float):
        self.voxels, self.pad, self.dtype = voxels, pad, np.dtype(dtype)
        self.shape = (int(n_blocks),) + (int(block_size),) * 3
        self.ndim = 4

    def get_orthogonal_selection(self, selection) -> np.ndarray:
        ids, rest = selection[0], selection[1:]
        if any(r != slice(None) for r in rest):
            raise IndexError("StoreLevelBlocks selects whole blocks only")
        ids = np.arange(self.shape[0])[ids] if isinstance(ids, slice) else np.asarray(ids, np.int64).ravel()
        out = gather_from_store(self.voxels, ids, self.shape[1], self.pad, STORE_READ_BLOCKS)
        return out.astype(self.dtype, copy=False)

    def __getitem__(self, key) -> np.ndarray:
        return self.get_orthogonal_selection(key if isinstance(key, tuple) else (key,))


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


def _process_in_parts(blocks: np.ndarray, vmin: float, vmax: float, n_levels: int, out: dict) -> None:
    """:func:`~.blocking.process_blocks` of ``blocks`` in ranges on threads (the kernel releases the GIL): a 2048^3
    store's first LOD state at 1 GB (level 2, 2 M blocks) in 4.07-4.45 s instead of 5.72-8.09 s, 2-core VM."""
    n = blocks.shape[0]
    parts = max(1, min(os.cpu_count() or 1, n // PART_BLOCKS))
    edges = np.linspace(0, n, parts + 1).astype(np.int64)

    def part(i: int) -> None:
        process_blocks(blocks[edges[i]:edges[i + 1]], vmin, vmax, n_levels, out, int(edges[i]))

    with ThreadPoolExecutor(parts) as pool:
        list(pool.map(part, range(parts)))


def store_preview(volume, level: int, block_size: int = 16) -> StorePreview:
    """Read the store's ``level`` and make the blocks' pyramid from it (levels ``level`` .. ``log2(block_size)``)."""
    from ..reading.zarr_store import open_level, read_level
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
    _process_in_parts(blocks, vmin, vmax, int(math.log2(s)) + 1, out)
    ldt = level_dtype(dtype)
    levels = {level: blocks.astype(ldt, copy=False)}
    for j, derived in out["levels"].items():          # the coarser levels: the store's own (exact means) where held
        k = level + j
        held = k < len(info.level_paths) and _is_mean_level(info, k)
        finer = read_level(info, k) if held else None
        ok = finer is not None and finer.shape == tuple(-(-n // 2 ** k) for n in shape)
        levels[k] = region_blocks(finer.astype(ldt, copy=False), bs >> k, pad) if ok else derived
    for j in [j for j in range(1, level) if _is_mean_level(info, j)]:   # read on demand: the blocks a LOD keeps
        lazy = open_level(info, j)
        if tuple(lazy.shape) == tuple(-(-n // 2 ** j) for n in shape):
            levels[j] = StoreLevelBlocks(lazy, bs >> j, blocks.shape[0], ldt, pad)
    pyr = BlockPyramid(block_size=bs, grid=grid, shape=shape, dtype=ldt, pad_value=float(pad),
                       value_range=(vmin, vmax), levels=levels, bmin=out["bmin"], bmax=out["bmax"],
                       bmean=out["bmean"], hist=out["hist"])
    return StorePreview(level=level, pyramid=pyr, seconds=time.perf_counter() - t0,
                        complete=all(j in levels for j in range(1, int(math.log2(bs)) + 1)))
