"""Flat multi-resolution blocking: 16^3 blocks, a per-block resolution pyramid, block meta-data.

Owns :class:`BlockPyramid` (the TF-independent result: levels >= 1, block min/max/mean, binary histograms
and, once built, the LOD statistics) and the block order and grid every other module uses.

The volume is cut into a flat grid of cubic blocks of ``block_size`` voxels per edge (16 by
default, any power of two >= 2). Every block gets its own resolution pyramid by 2x2x2
averaging, independently of its neighbours (flat blocking, no global octree): level ``l``
holds ``(block_size >> l)^3`` samples, down to a single voxel (level ``log2(block_size)``).
All levels above level 0 add about 14 % to the data.

Meta-data per block (thesis section 3.2): minimum, maximum, mean and a 1024-bin *binary*
histogram (bit ``k`` is set when the block has a value in bin ``k``), bit-packed with
``numpy.packbits`` (bit order "big": bin 0 is the most significant bit of byte 0).

Level 0 is not stored: it is the volume itself, gathered on demand by :func:`gather_level0`
(the packing step needs it only for blocks that get level 0, at most the texture budget).

Block order everywhere is ``b = (bz * nby + by) * nbx + bx``; a level array has shape
``(n_blocks, s, s, s)`` indexed ``[block, z, y, x]``.

Reference: Ljung, Lundstrom, Ynnerman (2004/2006); Towfeek (2007), chapter 3.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
import os

import numpy as np

from ..transfer import bin_index
from .kernels import kernel_impl

#: Number of bins of the binary block histogram (thesis: 1024).
N_BINS = 1024


@dataclass
class BlockPyramid:
    """The TF-independent pre-processing result for one volume.

    Attributes
    ----------
    block_size : int
        Samples per block edge at level 0.
    grid : (nbz, nby, nbx)
        Number of blocks along z, y, x.
    shape : (nz, ny, nx)
        The volume's shape (before padding).
    pad_value : float
        Value of the padding voxels of edge blocks (the volume's minimum: invisible
        under any TF that hides air; not 0, which is water in HU).
    value_range : (vmin, vmax)
        Range of the histogram bins (the volume's value range).
    levels : dict[int, ndarray]
        Level l >= 1 -> array (n_blocks, s, s, s), s = block_size >> l, in ``dtype``
        (integer data: rounded means, exact to +-0.5).
    bmin, bmax : ndarray (n_blocks,)
        Block minimum and maximum (volume dtype).
    bmean : ndarray (n_blocks,) float32
        Block mean over its level-0 samples (padding included, as level ``n_levels-1``).
    hist : ndarray (n_blocks, N_BINS // 8) uint8
        Bit-packed binary histograms.
    distortion_stats : mrviewer.preprocess.lod.statistics.DistortionStats or None
        TF-independent statistics of the distortion table D[b, l] (per block and level the
        joint histogram of level-0 and level-l values), built by
        :func:`mrviewer.preprocess.pipeline.load_or_build_pyramid` and cached with the pyramid; None when
        the pyramid was built by :func:`build_pyramid` alone.
    """

    block_size: int
    grid: tuple[int, int, int]
    shape: tuple[int, int, int]
    dtype: np.dtype
    pad_value: float
    value_range: tuple[float, float]
    levels: dict[int, np.ndarray]
    bmin: np.ndarray
    bmax: np.ndarray
    bmean: np.ndarray
    hist: np.ndarray
    extra: dict = field(default_factory=dict)
    distortion_stats: object = None

    @property
    def n_blocks(self) -> int:
        return int(np.prod(self.grid))

    @property
    def n_levels(self) -> int:
        """Levels 0 .. log2(block_size): 5 for 16^3 blocks (16, 8, 4, 2, 1)."""
        return int(np.log2(self.block_size)) + 1

    def level_edge(self, level: int) -> int:
        return self.block_size >> level

    def histogram_bits(self) -> np.ndarray:
        """Unpacked binary histograms, (n_blocks, N_BINS) bool."""
        return np.unpackbits(self.hist, axis=1).astype(bool)


def block_grid(shape: tuple[int, int, int], block_size: int) -> tuple[int, int, int]:
    """Number of blocks (nbz, nby, nbx) covering ``shape`` (edge blocks padded)."""
    return tuple(-(-int(n) // block_size) for n in shape)


def check_block_size(block_size: int) -> int:
    bs = int(block_size)
    if bs < 2 or bs > 256 or bs & (bs - 1):
        raise ValueError(f"block size {block_size} must be a power of two between 2 and 256")
    return bs


def level_dtype(dtype: np.dtype) -> np.dtype:
    return np.dtype(dtype) if np.issubdtype(dtype, np.integer) else np.dtype(np.float32)


def _accum_dtype(dtype: np.dtype) -> np.dtype:
    return np.dtype(np.int64 if np.dtype(dtype).itemsize >= 4 else np.int32) \
        if np.issubdtype(dtype, np.integer) else np.dtype(np.float64)


def pad_value_for(dtype, vmin: float):
    """The padding value of edge blocks: the volume's minimum ``vmin``, in the volume's dtype for integers."""
    dtype = np.dtype(dtype)
    return dtype.type(vmin) if np.issubdtype(dtype, np.integer) else vmin


def region_blocks(region: np.ndarray, bs: int, pad_value) -> np.ndarray:
    """A region starting at a block corner -> its blocks as one contiguous array (n, bs, bs, bs), padded.

    ``region`` [z, y, x] covers ``block_grid(region.shape, bs)`` blocks; edges that are not a multiple
    of ``bs`` (the volume's far edges) are padded with ``pad_value``. Blocks come in block order
    (z, then y, then x) of the region's own grid.
    """
    gz, gy, gx = block_grid(region.shape, bs)
    full = (gz * bs, gy * bs, gx * bs)
    if region.shape != full:
        padded = np.full(full, pad_value, dtype=region.dtype)
        padded[:region.shape[0], :region.shape[1], :region.shape[2]] = region
        region = padded
    # (gz, bs, gy, bs, gx, bs) -> (gz, gy, gx, bs, bs, bs)
    return np.ascontiguousarray(region.reshape(gz, bs, gy, bs, gx, bs).transpose(0, 2, 4, 1, 3, 5)) \
        .reshape(gz * gy * gx, bs, bs, bs)


def _slab_blocks(voxels: np.ndarray, bz: int, bs: int, grid, pad_value) -> np.ndarray:
    """Blocks of block-row ``bz`` as a contiguous array (nby*nbx, bs, bs, bs), padded."""
    return region_blocks(voxels[bz * bs:(bz + 1) * bs], bs, pad_value)


#: Samples per inner chunk of a block row (128 blocks of 16^3): keeps the int32 temporaries of the
#: histogram and the pyramid cache-sized (2 MiB) instead of four times the slab.
_CHUNK_SAMPLES = 1 << 19


def _block_bins(flat: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """:func:`bin_index` of block samples as int32, with a fused path for <= 16-bit integers.

    ``vmin``/``vmax`` are the volume's own range (every sample, padding included, lies in it),
    so bin_index's exact integer mapping ``(v - vmin) * N_BINS // (vmax - vmin)`` needs no clip;
    ``(vmax - vmin) * N_BINS < 2^31`` for 16-bit data, so int32 is exact. Same result, fewer passes.
    """
    dt = flat.dtype
    if dt.kind in "iu" and dt.itemsize <= 2 and vmax > vmin:
        lo, rng = int(vmin), int(vmax) - int(vmin)
        x = np.subtract(flat, lo, dtype=np.int32)
        x *= N_BINS
        x //= rng
        np.minimum(x, N_BINS - 1, out=x)
        return x
    return bin_index(flat, vmin, vmax, N_BINS).astype(np.int32, copy=False)


def block_outputs(n_blocks: int, dtype, block_size: int) -> dict:
    """Uninitialised per-block outputs of :func:`process_blocks` for ``n_blocks`` blocks of a volume of ``dtype``."""
    n_levels = int(np.log2(block_size)) + 1
    ldt = level_dtype(dtype)
    return {
        "bmin": np.empty(n_blocks, dtype),
        "bmax": np.empty(n_blocks, dtype),
        "bmean": np.empty(n_blocks, np.float32),
        "hist": np.empty((n_blocks, N_BINS // 8), np.uint8),
        "levels": {l: np.empty((n_blocks,) + (block_size >> l,) * 3, ldt) for l in range(1, n_levels)},
    }


def process_blocks(blocks: np.ndarray, vmin: float, vmax: float, n_levels: int, out: dict, start: int = 0,
                   impl: str | None = None):
    """Pyramid levels, min/max/mean and binary histogram of ``blocks`` (n, bs, bs, bs), into ``out``.

    ``out`` (:func:`block_outputs`) receives them at rows ``start .. start + n``; ``vmin``/``vmax``
    are the volume's range (the histogram bins). Each block's result depends on that block only.
    ``impl`` (:func:`~mrviewer.preprocess.kernels.kernel_impl`; default ``$MRVIEWER_KERNELS``, else numba
    where it imports): the compiled kernel of :mod:`.pyramid_kernels` or this function's numpy code, its
    reference (the same arrays, bit for bit).
    """
    nrow, bs = blocks.shape[0], blocks.shape[1]
    b0 = start
    flat = blocks.reshape(nrow, -1)
    if nrow and blocks.dtype.kind in "iuf" and blocks.dtype.isnative and kernel_impl(impl).compiled:
        from .pyramid_kernels import pyramid_blocks      # numba's import (~0.3 s) only where a pyramid is built
        fused = blocks.dtype.kind in "iu" and blocks.dtype.itemsize <= 2 and vmax > vmin
        pyramid_blocks(blocks, vmin, vmax, N_BINS, _accum_dtype(blocks.dtype), out, start,
                       None if fused else _block_bins(flat, vmin, vmax))
        return
    out["bmin"][b0:b0 + nrow] = flat.min(axis=1)
    out["bmax"][b0:b0 + nrow] = flat.max(axis=1)
    adt = _accum_dtype(blocks.dtype)
    integer = np.issubdtype(blocks.dtype, np.integer)
    step = max(1, _CHUNK_SAMPLES // bs ** 3)
    for c0 in range(0, nrow, step):  # a few chunks of many blocks each (vectorized over blocks)
        c1 = min(c0 + step, nrow)
        k = c1 - c0
        # Binary histogram (thesis 3.2): one bit per (block, bin) that occurs.
        bins = _block_bins(flat[c0:c1], vmin, vmax)
        bins += (np.arange(k, dtype=np.int32) * N_BINS)[:, None]
        present = np.zeros(k * N_BINS, dtype=bool)
        present[bins.ravel()] = True
        out["hist"][b0 + c0:b0 + c1] = np.packbits(present.reshape(k, N_BINS), axis=1)

        # Pyramid by 2x2x2 averaging: exact sums, then mean = sum / 8^l (rounded for integers).
        # Pairwise strided adds along z, y, x (several times faster than a multi-axis .sum).
        acc = blocks[c0:c1]
        for level in range(1, n_levels):
            acc = np.add(acc[:, 0::2], acc[:, 1::2], dtype=adt)
            acc = acc[:, :, 0::2] + acc[:, :, 1::2]
            acc = acc[..., 0::2] + acc[..., 1::2]
            mean = acc / float(8 ** level)
            out["levels"][level][b0 + c0:b0 + c1] = np.rint(mean) if integer else mean
        out["bmean"][b0 + c0:b0 + c1] = (acc.reshape(k) / float(8 ** (n_levels - 1))).astype(np.float32)


def _process_slab(voxels, bz, bs, grid, pad_value, value_range, n_levels, out, impl):
    """Pyramid levels, min/max/mean and binary histogram for one block row (in place into ``out``)."""
    nrow = grid[1] * grid[2]
    process_blocks(_slab_blocks(voxels, bz, bs, grid, pad_value), *value_range, n_levels, out, bz * nrow, impl)


def build_pyramid(voxels: np.ndarray, block_size: int = 16, *, workers: int | None = None,
                  progress=None, impl: str | None = None) -> BlockPyramid:
    """Cut ``voxels`` into blocks and compute every block's pyramid and meta-data.

    Parameters
    ----------
    voxels : ndarray (nz, ny, nx)
        The volume in its own unit (HU for CT).
    block_size : int
        Block edge in voxels, a power of two (default 16).
    workers : int, optional
        Threads working on block rows in parallel (numpy releases the GIL); default: CPU count.
    progress : callable, optional
        Called with the number of block rows finished (for a progress bar).
    impl : str, optional
        :func:`process_blocks`' implementation (the compiled kernel by default, the numpy reference).

    Notes
    -----
    Works one block row (``block_size`` slices) at a time, so the temporary memory is a few
    slabs, not a copy of the volume; no float64 copy of the volume is made.
    """
    bs = check_block_size(block_size)
    if voxels.ndim != 3:
        raise ValueError("voxels must be a 3-D array [z, y, x]")
    grid = block_grid(voxels.shape, bs)
    nb = int(np.prod(grid))
    n_levels = int(np.log2(bs)) + 1
    vmin, vmax = float(voxels.min()), float(voxels.max())
    pad_value = pad_value_for(voxels.dtype, vmin)
    ldt = level_dtype(voxels.dtype)
    out = block_outputs(nb, voxels.dtype, bs)
    workers = workers or min(os.cpu_count() or 1, 8)
    impl = kernel_impl(impl)                              # resolved once (a bad choice fails here), not per row

    def run(bz):
        _process_slab(voxels, bz, bs, grid, pad_value, (vmin, vmax), n_levels, out, impl)
        if progress is not None:
            progress(1)

    if workers > 1 and grid[0] > 1:
        with ThreadPoolExecutor(workers) as ex:
            list(ex.map(run, range(grid[0])))
    else:
        for bz in range(grid[0]):
            run(bz)
    return BlockPyramid(block_size=bs, grid=grid, shape=tuple(voxels.shape), dtype=ldt,
                        pad_value=float(pad_value), value_range=(vmin, vmax), levels=out["levels"],
                        bmin=out["bmin"], bmax=out["bmax"], bmean=out["bmean"], hist=out["hist"])


def block_coords(block_ids: np.ndarray, grid) -> np.ndarray:
    """Block ids -> (k, 3) block coordinates (bx, by, bz)."""
    nbz, nby, nbx = grid
    b = np.asarray(block_ids, dtype=np.int64)
    return np.stack([b % nbx, (b // nbx) % nby, b // (nbx * nby)], axis=1)


#: Chunk edge, in blocks, of the reads of :func:`gather_level0` from a chunked store (one read per box holding
#: wanted blocks; the boxes read on threads). 8 against 4: the 1024^3 store's level-0 blocks of a 256 MB thesis LOD
#: (23,733 blocks, 64^3 chunks) gathered in 2.2 s instead of 3.3 s (2-core VM): fewer, larger reads.
GATHER_CHUNK_BLOCKS = 8


def gather_level0(voxels, block_ids: np.ndarray, block_size: int, pad_value) -> np.ndarray:
    """Level-0 samples of the given blocks, (k, bs, bs, bs), padded beyond the volume's edge.

    ``voxels`` is a numpy array or memory map (one fancy-indexed gather), or a chunked store such as a
    ``zarr.Array`` (:func:`gather_from_store`: only the regions holding the blocks are read).
    """
    if not isinstance(voxels, np.ndarray):
        return gather_from_store(voxels, np.asarray(block_ids), block_size, pad_value)
    bs = block_size
    grid = block_grid(voxels.shape, bs)
    c = block_coords(block_ids, grid)
    r = np.arange(bs)
    nz, ny, nx = voxels.shape
    zi = c[:, 2, None] * bs + r
    yi = c[:, 1, None] * bs + r
    xi = c[:, 0, None] * bs + r
    out = voxels[np.minimum(zi, nz - 1)[:, :, None, None],
                 np.minimum(yi, ny - 1)[:, None, :, None],
                 np.minimum(xi, nx - 1)[:, None, None, :]]
    outside = (zi >= nz)[:, :, None, None] | (yi >= ny)[:, None, :, None] | (xi >= nx)[:, None, None, :]
    if outside.any():
        out[np.broadcast_to(outside, out.shape)] = pad_value
    return out


def gather_from_store(voxels, block_ids: np.ndarray, block_size: int, pad_value,
                      box_blocks: int = GATHER_CHUNK_BLOCKS) -> np.ndarray:
    """:func:`gather_level0` from a store read by slicing: the blocks grouped by the box of
    ``box_blocks``^3 blocks they lie in, each box's bounding region of wanted blocks read once
    (one slicing read), the blocks cut from it by one fancy index."""
    bs = block_size
    grid = block_grid(voxels.shape, bs)
    out = np.empty((block_ids.size, bs, bs, bs), dtype=voxels.dtype)
    if block_ids.size == 0:
        return out
    c = block_coords(block_ids, grid)[:, ::-1]                    # (bz, by, bx)
    box = c // int(box_blocks)
    keys = (box[:, 0] * (grid[1] + 1) + box[:, 1]) * (grid[2] + 1) + box[:, 2]
    order = np.argsort(keys, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(keys[order]) != 0])
    shape = np.array(voxels.shape)
    r = np.arange(bs)

    def read_box(s0: int, s1: int) -> None:
        sel = order[s0:s1]
        lo, hi = c[sel].min(axis=0), c[sel].max(axis=0) + 1       # the wanted blocks' bounding box
        v0, v1 = lo * bs, np.minimum(hi * bs, shape)
        region = np.full(tuple((hi - lo) * bs), pad_value, dtype=voxels.dtype)
        part = np.asarray(voxels[v0[0]:v1[0], v0[1]:v1[1], v0[2]:v1[2]])
        region[:part.shape[0], :part.shape[1], :part.shape[2]] = part
        rel = (c[sel] - lo) * bs
        out[sel] = region[(rel[:, 0, None] + r)[:, :, None, None], (rel[:, 1, None] + r)[:, None, :, None],
                          (rel[:, 2, None] + r)[:, None, None, :]]

    spans = list(zip(starts.tolist(), np.r_[starts[1:], order.size].tolist()))
    if len(spans) == 1:
        read_box(*spans[0])
    else:                                  # boxes read at once (each store read waits on decompression and I/O)
        with ThreadPoolExecutor(min(len(spans), os.cpu_count() or 1)) as pool:
            list(pool.map(lambda span: read_box(*span), spans))
    return out


def downsample_volume(voxels: np.ndarray, level: int, block_size: int = 16) -> np.ndarray:
    """The whole volume averaged down ``level`` times (2x2x2 means of level-0 voxels, padded).

    The reference for "II with every block at one common level l equals full on the volume
    averaged down to level l" (thesis eq. 4.6): each output voxel is the mean of a
    (2^l)^3 cell of the padded volume, rounded like the pyramid for integer data.
    """
    f = 1 << level
    grid = block_grid(voxels.shape, block_size)
    pshape = tuple(g * block_size for g in grid)
    pad = np.full(pshape, voxels.min(), dtype=voxels.dtype)
    pad[:voxels.shape[0], :voxels.shape[1], :voxels.shape[2]] = voxels
    acc = pad.astype(_accum_dtype(voxels.dtype))
    m = acc.reshape(pshape[0] // f, f, pshape[1] // f, f, pshape[2] // f, f).sum(axis=(1, 3, 5)) / float(f ** 3)
    if np.issubdtype(voxels.dtype, np.integer):
        return np.rint(m).astype(voxels.dtype)
    return m.astype(np.float32)


def block_min_max(voxels: np.ndarray, block_size: int = 16):
    """Per-block minimum, maximum and mean (padding included) without the pyramid: (bmin, bmax, bmean)."""
    bs = check_block_size(block_size)
    grid = block_grid(voxels.shape, bs)
    pad = voxels.min()
    nrow = grid[1] * grid[2]
    nb = int(np.prod(grid))
    bmin, bmax = np.empty(nb, voxels.dtype), np.empty(nb, voxels.dtype)
    bmean = np.empty(nb, np.float32)
    for bz in range(grid[0]):  # one block row (bs slices) at a time: bounded temporaries
        flat = _slab_blocks(voxels, bz, bs, grid, pad).reshape(nrow, -1)
        sl = slice(bz * nrow, (bz + 1) * nrow)
        bmin[sl], bmax[sl] = flat.min(axis=1), flat.max(axis=1)
        bmean[sl] = flat.mean(axis=1, dtype=np.float64)
    return bmin, bmax, bmean
