"""Packing: the chosen blocks, at their levels, into one 3-D atlas texture plus an index.

Owns :class:`Atlas` (the atlas texels, the index and the block means, on the CPU) and the packing
(:func:`pack`, incremental :func:`repack`); the format it writes is :mod:`.atlas_format`'s.

Adaptive texture maps (Kraus & Ertl 2002), as in Towfeek (2007) section 3.4. The atlas
is a grid of *slots* of ``block_size^3`` texels. Blocks are placed largest first, one after
the other; a block of edge ``s`` takes the next free cell of a slot subdivided into
``(block_size / s)^3`` cells in Morton (z-order) order. Because the sizes are powers of two
and go largest first, every cell boundary falls on a multiple of the current block's size:
the packing wastes nothing but the unused tail of the last slot and of the atlas grid.
Fully vectorized: offsets by cumulative sum, positions by Morton decoding.

The index has one entry per block: atlas origin (x, y, z) in texels and a fourth word whose
low byte is the level (``INDEX_INVISIBLE`` for invisible blocks) and whose bits 8-14 hold the
*reach*: the coarsest level among the visible blocks of the 3x3x3 neighbourhood. Interblock
interpolation needs it to know where a sample is far enough from every neighbour's sample
boundary for the one-fetch fast path to be exact. (Bit 15 is set in the index texels the LOD state
makes, :class:`mrviewer.preprocess.lod_state.LodState`, for blocks that empty-space skipping may jump
over whole: :mod:`mrviewer.preprocess.skipping`.) :attr:`Atlas.means` holds the block means (used for
invisible blocks).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .atlas_format import INDEX_INVISIBLE, atlas_dims, index_levels, index_reach  # noqa: F401 (re-exported)
from .blocking import BlockPyramid, block_coords, gather_level0
from .lod.report import LodReport
from .row_reads import take_rows
from .skipping import neighbourhood_reduce


def neighbourhood_max_level(levels_grid: np.ndarray) -> np.ndarray:
    """Max of the visible levels over each block's 3x3x3 neighbourhood (invisible counts as 0)."""
    return neighbourhood_reduce(np.where(levels_grid >= 0, levels_grid, 0).astype(np.int16), np.maximum)


@dataclass
class Atlas:
    """Packed multi-resolution texture data.

    Attributes
    ----------
    data : ndarray (Z, Y, X)
        Atlas texels, in the pyramid's dtype (16-bit normalized when uploaded).
    index : ndarray (nbz, nby, nbx, 4) uint16
        Per block: atlas origin x, y, z (texels) and level | reach << 8 (level INDEX_INVISIBLE
        if invisible; see :func:`index_levels`, :func:`index_reach`).
    means : ndarray (nbz, nby, nbx) float32
        Block means, in the volume's unit.
    levels : ndarray (n_blocks,) int8
        Level per block, -1 for invisible.
    """

    data: np.ndarray
    index: np.ndarray
    means: np.ndarray
    levels: np.ndarray
    block_size: int
    grid: tuple[int, int, int]
    report: LodReport

    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        z, y, x = self.data.shape
        return x, y, z


def _morton_decode(code: np.ndarray, bits: int) -> np.ndarray:
    """Morton code -> (k, 3) cell coordinates (x, y, z), ``bits`` bits per axis."""
    out = np.zeros((code.size, 3), dtype=np.int64)
    for b in range(bits):
        for axis in range(3):
            out[:, axis] |= ((code >> (3 * b + axis)) & 1) << b
    return out


def block_placement(levels: np.ndarray, block_size: int, atlas_shape: tuple[int, int, int]):
    """Atlas origins (n_blocks, 3) (x, y, z) of every visible block; -1 rows for invisible ones."""
    bs = block_size
    lv = np.asarray(levels)
    vis = np.flatnonzero(lv >= 0)
    order = vis[np.argsort(lv[vis], kind="stable")]       # largest (level 0) first
    edge = (bs >> lv[order].astype(np.int64))
    size = edge ** 3
    offset = np.concatenate([[0], np.cumsum(size)[:-1]]).astype(np.int64)
    slot = offset // bs ** 3
    gx, gy = atlas_shape[0] // bs, atlas_shape[1] // bs
    slot_xyz = np.stack([slot % gx, (slot // gx) % gy, slot // (gx * gy)], axis=1)
    cell = (offset % bs ** 3) // size
    origin = np.full((lv.size, 3), -1, dtype=np.int64)
    pos = slot_xyz * bs
    for level in np.unique(lv[order]):
        sel = lv[order] == level
        bits = int(level)  # (bs / edge) = 2^level cells per axis
        pos[sel] += _morton_decode(cell[sel], bits) * (bs >> int(level))
    origin[order] = pos
    return origin


#: Blocks gathered per write into the atlas (bounded temporaries: 2048 level-0 16^3 blocks = 16 MiB of int16).
CHUNK_BLOCKS = 2048


def block_samples(voxels, pyramid: BlockPyramid, level: int, ids: np.ndarray) -> np.ndarray:
    """The samples (k, s, s, s) of blocks ``ids`` at ``level``: level 0 gathered from the
    volume (:func:`~mrviewer.preprocess.blocking.gather_level0`), the others from the pyramid's level
    arrays, numpy or on disk (:func:`~mrviewer.preprocess.row_reads.take_rows`: bounded reads)."""
    if level == 0:
        return gather_level0(voxels, ids, pyramid.block_size, pyramid.pad_value)
    return take_rows(pyramid.levels[int(level)], ids)


#: Edge, in blocks, of the bricks whose blocks a store read takes together (:func:`brick_order`): a multiple of the
#: boxes :func:`~mrviewer.preprocess.blocking.gather_from_store` and the store preview read by.
BRICK_BLOCKS = 8


def brick_order(ids: np.ndarray, grid, edge: int = BRICK_BLOCKS) -> np.ndarray:
    """``ids`` ordered brick by brick (bricks of ``edge``^3 blocks in C order, ids ascending within each): the
    windows of a gather from a chunked store then read each of its boxes once, not once per window that cuts it."""
    c = block_coords(ids, grid)[:, ::-1] // int(edge)                # (bz, by, bx) of each block's brick
    return ids[np.lexsort((ids, c[:, 2], c[:, 1], c[:, 0]))]


def pack(voxels: np.ndarray, pyramid: BlockPyramid, levels: np.ndarray, report: LodReport,
         *, chunk_blocks: int = CHUNK_BLOCKS) -> Atlas:
    """Build the atlas and index for the chosen ``levels`` (see :func:`mrviewer.preprocess.lod.select_lod`).

    The blocks are gathered ``chunk_blocks`` at a time (:func:`block_samples`), so besides the atlas
    the memory is one chunk's samples, whether the pyramid's levels are numpy or on disk.
    """
    bs = pyramid.block_size
    shape_xyz = report.atlas_shape
    data = np.full(shape_xyz[::-1], pyramid.pad_value, dtype=pyramid.dtype)
    origin = block_placement(levels, bs, shape_xyz)
    lv = np.asarray(levels)
    for level in range(pyramid.n_levels):
        ids = np.flatnonzero(lv == level)
        if ids.size == 0:
            continue
        if not isinstance(voxels if level == 0 else pyramid.levels[level], np.ndarray):
            ids = brick_order(ids, pyramid.grid)                     # read from a store: each box once
        s = bs >> level
        Z, Y, X = data.shape
        a6 = data.reshape(Z // s, s, Y // s, s, X // s, s)
        for c0 in range(0, ids.size, chunk_blocks):
            chunk = ids[c0:c0 + chunk_blocks]
            o = origin[chunk] // s
            a6[o[:, 2], :, o[:, 1], :, o[:, 0], :] = block_samples(voxels, pyramid, level, chunk)
    nbz, nby, nbx = pyramid.grid
    return Atlas(data=data, index=build_index(lv, origin, pyramid.grid),
                 means=pyramid.bmean.reshape(nbz, nby, nbx).copy(), levels=lv.astype(np.int8),
                 block_size=bs, grid=pyramid.grid, report=report)


def build_index(levels: np.ndarray, origin: np.ndarray, grid) -> np.ndarray:
    """The index (nbz, nby, nbx, 4) uint16 from levels (-1 invisible) and atlas origins (n, 3)."""
    nbz, nby, nbx = grid
    lv = np.asarray(levels).astype(np.int64)
    index = np.zeros((lv.size, 4), dtype=np.uint16)
    vis = lv >= 0
    index[vis, :3] = origin[vis]
    reach = neighbourhood_max_level(lv.reshape(nbz, nby, nbx)).ravel().astype(np.int64)
    index[:, 3] = np.where(vis, lv, INDEX_INVISIBLE) | (reach << 8)
    return index.reshape(nbz, nby, nbx, 4)


def first_free(occupied: np.ndarray, n: int) -> np.ndarray | None:
    """The first ``n`` free cells of a 3-D occupancy grid in C order, (n, 3) z, y, x; None if fewer.

    ``np.argwhere(~occupied)[:n]``, but reading only as many z-slabs as it takes (slabs that
    double in size): a re-pack that moves a few blocks finds their cells near the start of a
    grid of millions of texels.
    """
    if n <= 0:
        return np.zeros((0, 3), dtype=np.int64)
    nz = occupied.shape[0]
    plane = max(1, occupied.shape[1] * occupied.shape[2])
    z0, step, found = 0, max(1, -(-4 * n // plane)), []
    have = 0
    while z0 < nz and have < n:
        z1 = min(nz, z0 + step)
        idx = np.flatnonzero(~occupied[z0:z1].ravel())[:n - have]
        if idx.size:
            zyx = np.stack(np.unravel_index(idx, (z1 - z0,) + occupied.shape[1:]), axis=1)
            zyx[:, 0] += z0
            found.append(zyx)
            have += idx.size
        z0, step = z1, step * 2
    if have < n:
        return None
    return np.concatenate(found).astype(np.int64)


def repack(previous: Atlas, voxels: np.ndarray, pyramid: BlockPyramid, levels: np.ndarray,
           report: LodReport, *, chunk_blocks: int = CHUNK_BLOCKS) -> tuple[Atlas, np.ndarray] | None:
    """Incremental packing after a TF or budget change (the thesis's future work, section 6).

    Blocks whose level is unchanged keep their place and texels in ``previous``; only blocks
    whose visibility or level changed are written, into free cells of the previous atlas
    (cells of blocks that became invisible or changed level are free again; free space is
    found at the granularity of the smallest block, so freed small cells merge). The atlas
    keeps its shape, which must fit the budget of ``report``.

    Returns ``(atlas, written)``: the new Atlas, whose ``data`` is ``previous.data`` updated in
    place (``previous`` is consumed), and the ids of the blocks written (what a texture
    manager must upload). Returns None when the grid differs, the previous atlas exceeds the
    budget, or its free cells cannot hold the changed blocks: then :func:`pack` from scratch.
    Sampling reads only inside a block's own cell, so stale texels in free cells are harmless.
    The written blocks are gathered ``chunk_blocks`` at a time, as in :func:`pack`.
    """
    bs = pyramid.block_size
    lv = np.asarray(levels).astype(np.int64)
    old = np.asarray(previous.levels).astype(np.int64)
    if tuple(previous.grid) != tuple(pyramid.grid) or old.shape != lv.shape or previous.block_size != bs:
        return None
    X, Y, Z = previous.shape_xyz
    budget_voxels = report.budget_mb * 2 ** 20 / report.bytes_per_voxel
    if X * Y * Z > budget_voxels or any(d > m for d, m in zip((X, Y, Z), (2 ** 31,) * 3)):
        return None
    flat = previous.index.reshape(-1, 4)
    present = np.unique(lv[lv >= 0])
    g = bs >> int(present.max()) if present.size else bs        # occupancy cell edge (texels)

    def place(keep):
        """Origins (n, 3) with the kept blocks in place and the others in free cells, or None.

        Occupancy is kept at every cell size from ``g`` to ``bs`` at once (``occ[s]``: is any
        texel of each ``s``-cell taken), and every placed block marks its cell in each of them:
        the free cells of a size are then read off directly, without reducing the finest grid."""
        need = np.flatnonzero((lv >= 0) & ~keep)
        origin = np.full((lv.size, 3), -1, dtype=np.int64)
        origin[keep] = flat[keep, :3].astype(np.int64)
        sizes = [bs >> l for l in range(int(np.log2(bs // g)) + 1)]       # bs, bs/2, ..., g
        occ = {c: np.zeros((Z // c, Y // c, X // c), dtype=bool) for c in sizes}

        def mark(o, s):
            """Mark blocks of edge ``s`` at texel origins ``o`` (n, 3: x, y, z) in every grid."""
            for c in sizes:
                if c >= s:                                     # the coarser cell holding the block
                    q = o // c
                    occ[c][q[:, 2], q[:, 1], q[:, 0]] = True
                else:                                          # all the finer cells it covers
                    f, a = s // c, occ[c]
                    v6 = a.reshape(a.shape[0] // f, f, a.shape[1] // f, f, a.shape[2] // f, f)
                    q = o // s
                    v6[q[:, 2], :, q[:, 1], :, q[:, 0], :] = True

        for level in np.unique(lv[keep]):
            ids = np.flatnonzero(keep & (lv == level))
            mark(origin[ids], bs >> int(level))
        for level in np.unique(lv[need]):                  # largest blocks first
            ids = need[lv[need] == level]
            s = bs >> int(level)
            free = first_free(occ[s], ids.size)            # (k, 3) cell z, y, x
            if free is None:
                return None
            origin[ids] = free[:, ::-1] * s
            mark(origin[ids], s)
        return origin, need

    unchanged = (lv == old) & (lv >= 0)
    # First keep every unchanged block; when freed cells are too fragmented for the blocks that
    # grew, keep only the unchanged full-resolution blocks (whole slots, the costly ones to
    # gather) and re-place the small ones, which then pack as tightly as a full pack.
    placed = place(unchanged) or place(unchanged & (lv == 0))
    if placed is None:
        return None
    origin, need = placed
    data = previous.data
    for level in np.unique(lv[need]):
        ids = need[lv[need] == level]
        s = bs >> int(level)
        a6 = data.reshape(Z // s, s, Y // s, s, X // s, s)
        for c0 in range(0, ids.size, chunk_blocks):       # bounded reads, as in pack
            chunk = ids[c0:c0 + chunk_blocks]
            o = origin[chunk] // s
            a6[o[:, 2], :, o[:, 1], :, o[:, 0], :] = block_samples(voxels, pyramid, int(level), chunk)
    if (X, Y, Z) != tuple(report.atlas_shape):
        from dataclasses import replace
        report = replace(report, atlas_shape=(X, Y, Z))
    nbz, nby, nbx = pyramid.grid
    atlas = Atlas(data=data, index=build_index(lv, origin, pyramid.grid),
                  means=pyramid.bmean.reshape(nbz, nby, nbx).copy(), levels=lv.astype(np.int8),
                  block_size=bs, grid=pyramid.grid, report=report)
    return atlas, need
