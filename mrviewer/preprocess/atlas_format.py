"""The atlas and index format: the leaf module that packing and LOD selection share.

Owns the index entry's bit layout and the atlas's dimensions; no state.

The atlas is a grid of ``block_size^3``-texel slots (:func:`atlas_dims` chooses its size);
the index has one ``uint16`` RGBA texel per block: the atlas origin (x, y, z) in texels and a
fourth word whose low byte is the level (:data:`INDEX_INVISIBLE` for invisible blocks), whose
bits 8-14 hold the *reach* (the coarsest visible level in the block's 3x3x3 neighbourhood) and
whose bit 15 marks blocks that empty-space skipping may jump over whole
(:mod:`mrviewer.preprocess.skipping`). It imports nothing of mrviewer's.
"""
from __future__ import annotations

import numpy as np

#: Level code (low byte of the index's fourth word) of invisible blocks.
INDEX_INVISIBLE = 0xFF


def index_levels(index: np.ndarray) -> np.ndarray:
    """The level codes (low byte) of index entries; INDEX_INVISIBLE for invisible blocks."""
    return np.asarray(index)[..., 3] & 0xFF


def index_reach(index: np.ndarray) -> np.ndarray:
    """The reach (bits 8-14): coarsest visible level in each block's 3x3x3 neighbourhood.

    Bit 15 is the skip-whole flag of the uploaded index (:mod:`mrviewer.preprocess.skipping`)."""
    return (np.asarray(index)[..., 3] >> 8) & 0x7F


def _cube_root_ceil(n: int) -> int:
    """The least integer c with c^3 >= n (exact for any int)."""
    c = max(1, int(round(n ** (1.0 / 3.0))))
    while c ** 3 < n:
        c += 1
    while c > 1 and (c - 1) ** 3 >= n:
        c -= 1
    return c


def atlas_dims(packed_voxels: int, block_size: int, max_texture: int = 2048) -> tuple[int, int, int]:
    """Atlas size (x, y, z) in texels: a near-smallest, near-cubic grid of slots holding ``packed_voxels``.

    Each axis is a multiple of ``block_size`` and at most ``max_texture``. Among the grids within
    3 % of the smallest one the most cubic is taken (a prime slot count would otherwise give a
    1 x k x n sliver). The x and y sides are searched up to ``2 ceil(cbrt(n)) + 8`` slots (n the slots), not the
    whole texture: the same dimensions as the whole search for every n tested (1..3000 and 900 up to 2 * 10^7,
    at NVIDIA's 16384), and ~40 ms a call less there, where the LOD allocation asks some 25 times.
    """
    bs = block_size
    n = max(1, -(-int(packed_voxels) // bs ** 3))
    m = max_texture // bs
    if n > m ** 3:
        raise ValueError(f"{packed_voxels} voxels do not fit a {max_texture}^3 atlas")
    gx, gy, gz = _grid_slots(n, m, min(m, 2 * _cube_root_ceil(n) + 8))
    return gx * bs, gy * bs, gz * bs


def _grid_slots(n: int, m: int, side: int) -> tuple[int, int, int]:
    """:func:`atlas_dims`' grid in slots for ``n`` slots, at most ``m`` a side, x and y searched up to ``side``."""
    g = np.arange(1, side + 1, dtype=np.int64)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    gz = -(-n // (gx * gy))
    ok = gz <= m
    prod = gx * gy * np.maximum(gz, 1)
    spread = np.maximum(np.maximum(gx, gy), gz) - np.minimum(np.minimum(gx, gy), gz)
    # grids with gz > m excluded; within 3 % of the smallest grid: most cubic, then smallest
    # (a sentinel that cannot overflow: prod < 2^36 and spread < 2^12 for m <= 2^12)
    best = int(prod[ok].min())
    near = ok & (prod <= max(best, int(best * 1.03)))
    key = np.where(near, spread * (2 ** 40) + prod, np.iinfo(np.int64).max)
    i = np.unravel_index(int(np.argmin(key)), key.shape)
    return int(gx[i]), int(gy[i]), int(max(gz[i], 1))
