"""The TF-independent statistics of a volume's block pyramid, built once and cached with it.

Owns :class:`DistortionStats` (kept on the pyramid and cached with it), its building per block row and the
bins and reconstructions it is defined by.

Everything the level of detail needs to know about the data before a transfer function is
chosen (DESIGN.md, "Beyond the thesis"); a TF then turns them into the distortion table
(:func:`mrviewer.preprocess.lod.distortion.distortion_table`) and the cells' extinction
(:func:`mrviewer.preprocess.lod.visibility.cell_extinction`) by small products, in milliseconds.

* **Joint value histograms** per block and level (Ljung et al. 2004, section 3): ``H[b, l, i, j]``
  = the number of the block's level-0 voxels with ``bin(v_0) = i`` and ``bin(v_l) = j``, ``v_l``
  the value that level ``l`` reconstructs there (:func:`reconstruct_level`), folded to ``i < j``
  with the diagonal dropped (the distortion's cost is symmetric and 0 on it).
* **Cell histograms**: the level-0 bins in every cell of ``2^c`` voxels on a side (``c`` =
  :data:`CELL_LEVEL`, the pyramid level whose samples the visibility marches). :func:`cell_mean`
  gives the mean of any per-bin quantity over each cell (the visibility uses the voxels'
  transmittance: the extinction of the cell's *mean value*, which the pyramid's level-``c``
  sample gives, lets thin bone vanish into the soft tissue around it).

Values are quantised into ``K`` equal bins over a value range (:func:`default_value_range`: the
12-bit CT window for CT). :func:`bin_average` is the mean of a function over each bin's values.

Reconstructions (what ``v_l`` is):

* ``"nearest"``: each level-l sample repeated over its (2^l)^3 level-0 voxels;
* ``"trilinear"``: trilinear interpolation between the block's level-l samples at the level-0
  voxel centres, clamped at the block's sample boundary (what NB, and II inside a block, do
  within one level; DESIGN.md, NB/II): sample coordinate ``u = (k + 0.5) / 2^l - 0.5`` clamped
  to ``[0, s - 1]`` along each axis, ``s = block_size >> l``.

Implementations (:data:`mrviewer.preprocess.kernels.KERNELS`, :func:`~mrviewer.preprocess.kernels.kernel_impl`):
the compiled kernels of :mod:`.statistics_kernels`
(numba; the default where it imports) and this module's numpy code, the reference they are tested against:
the same arrays bit for bit (exact counts of bins that both compute by the same float operations in the same
order, :func:`reconstruct_level`). ``$MRVIEWER_KERNELS`` or ``impl=`` chooses.

References
----------
.. [1] P. Ljung, C. Lundstrom, A. Ynnerman, "Transfer function based adaptive decompression for
       volume rendering of large medical data sets", IEEE VolVis 2004.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
import functools
import os

import numpy as np

from ..blocking import BlockPyramid, block_coords, block_grid, gather_level0
from ...modes import Kernels
from ..kernels import kernel_impl
from ..row_reads import csr_row_sums

__all__ = ["DistortionStats", "RECONSTRUCTIONS", "DEFAULT_BINS", "MAX_BINS", "CELL_LEVEL", "CT_WINDOW",
           "distortion_stats", "default_value_range", "count_dtype", "cell_level_for", "upsample_matrix",
           "upsample_taps", "bin_average", "cell_mean", "reconstruct_level", "block_stats_rows", "stats_bins",
           "window_range", "value_bins", "bin_edges", "integer_values", "inside_mask", "check_reconstruction",
           "kernel_bin_params"]

#: The value reconstructions v_l the statistics can be built for.
RECONSTRUCTIONS = ("nearest", "trilinear")
#: Default number of value bins K of the statistics (bin width 16 HU over the 12-bit CT window).
DEFAULT_BINS = 256
#: Most bins: pair codes i*K + j must fit uint16.
MAX_BINS = 256
#: Blocks per inner chunk while building the statistics (bounded temporaries, ~ 10 MB).
_CHUNK_BLOCKS = 64
#: Level of the cells whose value histograms the statistics keep (cells of 2^3 = 8 voxels on a side;
#: the visibility's default level, :func:`mrviewer.preprocess.lod.visibility.block_weights`).
CELL_LEVEL = 3


def upsample_taps(block_size: int, level: int):
    """The two taps of the clamped linear interpolation along one axis: (i0, i1, w0, w1), each (block_size,).

    Level-0 voxel k reads samples ``i0[k]`` and ``i1[k]`` of level ``level`` with weights ``w0[k] + w1[k] = 1``
    (float32, exact: multiples of 2^-(level+1)); sample coordinate ``u = (k + 0.5)/2^l - 0.5`` clamped to
    [0, s - 1] (the block's sample boundary, NB's clamp), s = block_size >> level.
    """
    s = block_size >> level
    f = 1 << level
    u = np.clip((np.arange(block_size) + 0.5) / f - 0.5, 0.0, s - 1)
    i0 = np.floor(u).astype(np.int64)
    i1 = np.minimum(i0 + 1, s - 1)
    t = u - i0
    return i0, i1, (1.0 - t).astype(np.float32), t.astype(np.float32)


def upsample_matrix(block_size: int, level: int) -> np.ndarray:
    """Weights (block_size, s) of the clamped linear interpolation along one axis, s = block_size >> level.

    Row k: the taps of :func:`upsample_taps` (level-0 voxel centre k + 0.5 in the level-l sample
    coordinate ``u = (k + 0.5)/2^l - 0.5``, clamped to [0, s - 1]); rows sum to 1.
    """
    i0, i1, w0, w1 = upsample_taps(block_size, level)
    w = np.zeros((block_size, block_size >> level), dtype=np.float64)
    np.add.at(w, (np.arange(block_size), i0), w0.astype(np.float64))
    np.add.at(w, (np.arange(block_size), i1), w1.astype(np.float64))
    return w


def reconstruct_level(samples: np.ndarray, block_size: int, level: int, reconstruction: str) -> np.ndarray:
    """Level-l samples (k, s, s, s) -> values at the level-0 voxels (k, bs, bs, bs).

    Trilinear: separable passes along x, then y, then z, each ``a[i0] * w0 + a[i1] * w1`` in float32
    (:func:`upsample_taps`), every product and sum rounded to float32 on its own. That order is the
    definition the compiled kernel (:mod:`.statistics_kernels`) repeats bit for bit; a BLAS product
    (the matrix form of :func:`upsample_matrix`) rounds differently from one CPU to the next (fused
    multiply-adds, blocking).
    """
    k, s = samples.shape[0], samples.shape[1]
    f = block_size // s
    if reconstruction == "nearest" or s == 1:
        rep = np.broadcast_to(samples[:, :, None, :, None, :, None], (k, s, f, s, f, s, f))
        return rep.reshape(k, block_size, block_size, block_size)
    i0, i1, w0, w1 = upsample_taps(block_size, level)
    a = samples.astype(np.float32)
    a = a[..., i0] * w0 + a[..., i1] * w1                                        # x: (k, s, s, bs)
    a = a[:, :, i0] * w0[:, None] + a[:, :, i1] * w1[:, None]                    # y: (k, s, bs, bs)
    return a[:, i0] * w0[:, None, None] + a[:, i1] * w1[:, None, None]           # z: (k, bs, bs, bs)


def check_reconstruction(reconstruction: str) -> str:
    if reconstruction not in RECONSTRUCTIONS:
        raise ValueError(f"reconstruction must be one of {RECONSTRUCTIONS}, got {reconstruction!r}")
    return reconstruction


def inside_mask(block_ids: np.ndarray, shape, block_size: int) -> np.ndarray | None:
    """(k, bs, bs, bs) bool: level-0 voxels inside the volume; None when all are."""
    bs = block_size
    grid = block_grid(shape, bs)
    c = block_coords(block_ids, grid)
    r = np.arange(bs)
    nz, ny, nx = shape
    iz = (c[:, 2, None] * bs + r) < nz
    iy = (c[:, 1, None] * bs + r) < ny
    ix = (c[:, 0, None] * bs + r) < nx
    if iz.all() and iy.all() and ix.all():
        return None
    return iz[:, :, None, None] & iy[:, None, :, None] & ix[:, None, None, :]


@dataclass
class DistortionStats:
    """Per-block, per-level sparse joint value histograms: the TF-independent part of eq. (2).

    Row ``r = b * n_levels + l`` (block b, level l) holds the pairs ``pair[indptr[r]:indptr[r+1]]``
    (code ``i * n_bins + j`` with ``i < j``, bins of v_0 and v_l folded, the diagonal dropped)
    and their voxel counts ``count[...]`` (CSR layout; level-0 rows are empty).

    Attributes
    ----------
    n_bins : int
        K, equal-width value bins over ``value_range`` (the mapping of
        :func:`mrviewer.transfer.bin_index`).
    value_range : (lo, hi)
        The range the bins divide (default the volume's); values outside fall into the end bins.
    data_range : (vmin, vmax)
        The volume's value range (the pyramid's): the end bins' means cover it.
    integer : bool
        The volume has integer values (bin means ``qbar`` average over the bin's integers).
    reconstruction : str
        "nearest" or "trilinear".
    block_size, n_blocks, n_levels : int
    indptr : ndarray (n_blocks * n_levels + 1,) int64
    pair : ndarray (nnz,) uint16
    count : ndarray (nnz,) uint16 (uint32 for blocks of more than 32^3 voxels)
    bmin, bmax : ndarray (n_blocks,)
        The pyramid's block minimum / maximum (shared, not stored twice): the TF's visibility.
    cell_level : int
        The cells' level ``c``: cells of ``2^c`` voxels on a side, ``(block_size >> c)^3`` per
        block, ordered as the level-c samples of :class:`~mrviewer.preprocess.blocking.BlockPyramid`
        (block-major, then z, y, x within the block).
    cell_indptr : ndarray (n_blocks * cells_per_block + 1,) int64
    cell_bin : ndarray (cell_nnz,) uint8
        The level-0 value bins present in each cell (CSR rows as ``indptr``), padding included
        (as the pyramid's levels average it).
    cell_count : ndarray (cell_nnz,) uint16
        Their voxel counts; each row sums to ``2^(3c)``.
    """

    n_bins: int
    value_range: tuple[float, float]
    data_range: tuple[float, float]
    integer: bool
    reconstruction: str
    block_size: int
    n_blocks: int
    n_levels: int
    indptr: np.ndarray
    pair: np.ndarray
    count: np.ndarray
    bmin: np.ndarray
    bmax: np.ndarray
    cell_level: int
    cell_indptr: np.ndarray
    cell_bin: np.ndarray
    cell_count: np.ndarray

    @property
    def nnz(self) -> int:
        return int(self.pair.size)

    @property
    def cell_nnz(self) -> int:
        return int(self.cell_bin.size)

    @property
    def cell_edge(self) -> int:
        """Cells per block along one axis."""
        return self.block_size >> self.cell_level

    @property
    def nbytes(self) -> int:
        """Bytes of the stored arrays."""
        return int(sum(a.nbytes for a in self.arrays().values()))

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays the cache stores, by entry name."""
        return {"dist_indptr": self.indptr, "dist_pair": self.pair, "dist_count": self.count,
                "cell_indptr": self.cell_indptr, "cell_bin": self.cell_bin, "cell_count": self.cell_count}


def cell_level_for(block_size: int) -> int:
    """:data:`CELL_LEVEL`, or the coarsest level of smaller blocks (one cell per block)."""
    return min(CELL_LEVEL, int(block_size).bit_length() - 1)


def count_dtype(block_size: int) -> np.dtype:
    """Dtype of the pair counts: uint16 while a block's voxels (<= bs^3) fit it."""
    return np.dtype(np.uint16 if block_size ** 3 < 1 << 16 else np.uint32)


def value_bins(values: np.ndarray, vmin: float, vmax: float, k: int) -> np.ndarray:
    """Bin of each value among ``k`` equal bins over [vmin, vmax] (int32), as bin_index maps them.

    Integer values with an integral range: exact ``(v - vmin) * k // (vmax - vmin)``; others in
    float64 ``floor((v - vmin) * k / (vmax - vmin))``; clamped to [0, k - 1].
    """
    if vmax <= vmin:
        return np.zeros(values.shape, np.int32)
    if np.issubdtype(values.dtype, np.integer) and float(vmin).is_integer() and float(vmax).is_integer():
        x = np.subtract(values, int(vmin), dtype=np.int64)
        x *= k
        x //= int(vmax) - int(vmin)
    else:
        x = values.astype(np.float64)
        x -= vmin
        x *= k / (vmax - vmin)
        np.clip(x, 0, k - 1, out=x)       # then truncation is the floor
        return x.astype(np.int32)
    return np.clip(x, 0, k - 1).astype(np.int32)


def _stats_rows(voxels, pyramid, ids, vmin, vmax, k, reconstruction):
    """Sparse folded joint histograms of blocks ``ids`` (consecutive): see :func:`block_stats_rows`."""
    bs = pyramid.block_size
    v0 = gather_level0(voxels, ids, bs, pyramid.pad_value).reshape(ids.size, bs ** 3)
    levels = {level: pyramid.levels[level][ids] for level in range(1, pyramid.n_levels)}
    return block_stats_rows(v0, levels, ids, voxels.shape, bs, vmin, vmax, k, reconstruction, impl="numpy")


def block_stats_rows(v0: np.ndarray, levels: dict, ids: np.ndarray, shape, block_size: int,
                     vmin: float, vmax: float, k: int, reconstruction: str, impl: str | None = None):
    """The statistics' rows of some blocks, from their samples: the per-block-range piece of :func:`distortion_stats`.

    Parameters
    ----------
    v0 : ndarray (n, block_size^3)
        The blocks' level-0 samples (padded with the pyramid's pad value beyond the volume's edge).
    levels : dict[int, ndarray]
        Level l >= 1 -> the blocks' level-l samples (n, s, s, s), as in the pyramid.
    ids : ndarray (n,) int
        The blocks' ids (ascending): the rows come out sorted by block, level, then pair code.
    shape : (nz, ny, nx)
        The volume's shape (voxels outside it are left out of the joint histograms).
    block_size : int
    vmin, vmax : float
        The range the ``k`` bins divide.
    k : int
    reconstruction : str
    impl : {"numba", "numpy", "numba-prange"}, optional
        :func:`kernel_impl` (default: ``$MRVIEWER_KERNELS``, else numba where it imports): the same rows.
        The compiled kernel runs serially here (``nogil``): the callers' threads (Dask's) are the parallelism.

    Returns
    -------
    row, pair, count : ndarray
        Joint histogram entries: row ``b * n_levels + l``, folded pair code ``i * k + j``, voxel count.
    cell_row, cell_bin, cell_count : ndarray
        Cell histogram entries (:func:`_cell_rows`).

    Each block's entries depend on that block's samples only, so any grouping of blocks gives the
    same rows.
    """
    if kernel_impl(impl).compiled:
        return _block_stats_rows_numba(v0, levels, ids, shape, block_size, (vmin, vmax, k), reconstruction)
    bs = block_size
    nl = int(np.log2(bs)) + 1
    n = ids.size
    nvox = bs ** 3
    b0 = value_bins(v0, vmin, vmax, k)
    inside = inside_mask(ids, shape, bs)
    keep_inside = None if inside is None else inside.reshape(n, nvox)
    # One key per (voxel, level >= 1) whose folded pair is off the diagonal: (block, level) major, then
    # the pair code i * k + j (i < j; the cost is symmetric and 0 on the diagonal). Sorted, the keys
    # come out in the rows' order; runs of equal keys are the counts. (A dense bincount over each
    # block's bin range, R^2 cells per level, was slower: 3.8 s against 2.9 s for 128 chunks of 64^3
    # of the 512^3 CT phantom, one thread, VM; heterogeneous blocks have R ~ 100-250.)
    nlv = nl - 1
    key_dtype = np.uint32 if n * nlv * k * k < 1 << 32 else np.uint64
    seg = (np.arange(n, dtype=key_dtype) * key_dtype(nlv))[:, None]
    none = key_dtype(np.iinfo(key_dtype).max)         # the key of a dropped voxel: sorts last
    keys = []
    for level in range(1, nl):
        vl = reconstruct_level(levels[level], bs, level, reconstruction).reshape(n, nvox)
        bl = value_bins(vl, vmin, vmax, k)
        i = np.minimum(b0, bl)
        j = np.maximum(b0, bl)
        keep = i != j
        if keep_inside is not None:
            keep &= keep_inside
        code = (seg + key_dtype(level - 1)) * key_dtype(k * k) + (i * k + j).astype(key_dtype)
        keys.append(np.where(keep, code, none))      # branch-free (a boolean index costs ~4x this)
    keys = np.concatenate(keys, axis=None)
    keys.sort()
    keys = keys[:np.searchsorted(keys, none)]
    first = np.flatnonzero(np.concatenate(([keys.size > 0], keys[1:] != keys[:-1])))
    counts = np.diff(np.append(first, keys.size)).astype(np.int64)
    rowseg, pair = np.divmod(keys[first].astype(np.int64), k * k)
    blk, lvl = np.divmod(rowseg, nlv)
    row = ids[blk].astype(np.int64) * nl + lvl + 1
    return (row, pair.astype(np.uint16), counts) + _cell_rows(b0, ids, bs, k)


def _cell_rows(b0: np.ndarray, ids: np.ndarray, block_size: int, k: int):
    """Histograms of the level-0 bins ``b0`` (n, bs^3) per cell of :func:`cell_level_for`: (row, bin, count)."""
    bs = block_size
    c = cell_level_for(bs)
    e = bs >> c
    r = np.arange(bs) >> c                                           # cell of each voxel along an axis
    local = ((r[:, None, None] * e + r[None, :, None]) * e + r[None, None, :]).ravel()   # (bs^3,) z, y, x
    n = ids.size
    codes = (np.arange(n, dtype=np.int64)[:, None] * e ** 3 + local[None, :]) * k + b0
    if n * e ** 3 * k <= 1 << 22:
        counts = np.bincount(codes.ravel(), minlength=n * e ** 3 * k)
        code = np.flatnonzero(counts)
        cnt = counts[code]
    else:                                                            # big blocks: sort instead of a dense table
        code, cnt = np.unique(codes.ravel(), return_counts=True)
    cell, b = np.divmod(code, k)
    blk, loc = np.divmod(cell, e ** 3)
    return ids[blk].astype(np.int64) * e ** 3 + loc, b.astype(np.uint8), cnt


# ------------------------------------------------------------------------------------------------
# the compiled kernels' side (mrviewer.preprocess.lod.statistics_kernels): their inputs from the reference's
# definitions, and their rows in the reference's layout
# ------------------------------------------------------------------------------------------------


def _kernel_values(values: np.ndarray) -> np.ndarray:
    """Values of a dtype the kernels are compiled for, with the same bins: float16 and bool (value_bins' float
    path) as float32, a non-native byte order as the native one."""
    dt = values.dtype
    if (dt.kind == "f" and dt.itemsize < 4) or dt.kind == "b":
        return values.astype(np.float32)
    if not dt.isnative:
        return values.astype(dt.newbyteorder("="))
    return values


@functools.lru_cache(maxsize=32)
def kernel_bin_params(dtype, vmin: float, vmax: float, k: int):
    """(ip, fp, lut) of :func:`mrviewer.preprocess.lod.statistics_kernels.bin_values`: :func:`value_bins`
    of values of ``dtype`` (the kernels' dtype, :func:`_kernel_values`).

    Integers of <= 16 bits with an integral range: a table of :func:`value_bins` of every value of the
    dtype (exact by construction); wider integers: its integer division; else its float64 formula;
    an empty range: zeros.
    """
    from . import statistics_kernels as kern
    dt = np.dtype(dtype)
    ip = np.zeros(5, np.int64)
    fp = np.array([float(vmin), k / (vmax - vmin) if vmax > vmin else 0.0, float(k - 1)])
    lut = np.zeros(1, np.uint8)
    if vmax <= vmin:
        ip[0] = kern.BIN_ZERO
    elif dt.kind in "iu" and float(vmin).is_integer() and float(vmax).is_integer():
        if dt.itemsize <= 2:
            info = np.iinfo(dt)
            lut = value_bins(np.arange(info.min, info.max + 1).astype(dt), vmin, vmax, k).astype(np.uint8)
            ip[:2] = kern.BIN_LUT, info.min
        else:
            ip[:] = kern.BIN_DIV, 0, int(vmin), int(vmax) - int(vmin), k
    else:
        ip[0] = kern.BIN_FLOAT
    for a in (ip, fp, lut):
        a.flags.writeable = False
    return ip, fp, lut


def _bins(values: np.ndarray, vmin: float, vmax: float, k: int, parallel: bool = False) -> np.ndarray:
    """:func:`value_bins` as uint8, by the compiled kernel."""
    from . import statistics_kernels as kern
    values = _kernel_values(np.asarray(values))
    return kern.bin_values(values, kernel_bin_params(values.dtype, float(vmin), float(vmax), int(k)), parallel)


@functools.lru_cache(maxsize=16)
def _tap_tables(block_size: int):
    """:func:`upsample_taps` of every level, stacked: (i0, i1 (nl, bs) int64, w0, w1 (nl, bs) float32)."""
    nl = int(np.log2(block_size)) + 1
    taps = [upsample_taps(block_size, level) for level in range(nl)]
    return tuple(np.ascontiguousarray(np.stack([t[i] for t in taps])) for i in range(4))


def _kernel_levels(levels: dict, i0: int, i1: int, block_size: int, bins: tuple, trilinear: bool, parallel: bool):
    """The level samples of blocks ``i0 .. i1`` of ``levels`` in the kernel's flat layout: (lev float32, lbin
    uint8, loff): level l's samples of block b at ``loff[l] + b * s^3``; ``lev`` where the trilinear
    reconstruction reads them (s > 1), ``lbin`` (their :func:`value_bins`) where they are repeated."""
    nl = int(np.log2(block_size)) + 1
    n = i1 - i0
    sizes = [0] + [n * (block_size >> level) ** 3 for level in range(1, nl)]
    loff = np.zeros(nl + 1, np.int64)
    np.cumsum(sizes, out=loff[1:])
    loff = loff[:-1]
    lev = np.zeros(int(loff[-1] + sizes[-1]) if trilinear else 1, np.float32)
    lbin = np.zeros(int(loff[-1] + sizes[-1]), np.uint8)
    for level in range(1, nl):
        a = levels[level][i0:i1]
        o, m = int(loff[level]), sizes[level]
        if trilinear and block_size >> level > 1:
            lev[o:o + m] = a.reshape(-1)
        else:
            lbin[o:o + m] = _bins(a, *bins, parallel=parallel).reshape(-1)
    return lev, lbin, loff


def _kernel_params(block_size: int, bins: tuple, reconstruction: str, pad_bin: int = 0):
    """(ip, fp) of :func:`mrviewer.preprocess.lod.statistics_kernels.stats_rows`."""
    vmin, vmax, k = bins
    bs = block_size
    ip = np.array([bs, int(np.log2(bs)) + 1, cell_level_for(bs), k, reconstruction == "trilinear", pad_bin], np.int64)
    fp = np.array([float(vmin), k / (vmax - vmin) if vmax > vmin else 0.0, float(k - 1)])
    return ip, fp


def _inside_extent(coords: np.ndarray, shape, block_size: int) -> np.ndarray:
    """(n, 3) voxels (z, y, x) of each block inside the volume, from block coordinates (n, 3) (bx, by, bz)."""
    dims = np.array(shape, np.int64)
    return np.clip(dims[None, :] - coords[:, ::-1] * block_size, 0, block_size)


def _block_stats_rows_numba(v0, levels, ids, shape, block_size, bins, reconstruction):
    """:func:`block_stats_rows` by the compiled kernel (serial), the same arrays in the same dtypes."""
    from . import statistics_kernels as kern
    bs = block_size
    nl = int(np.log2(bs)) + 1
    n = ids.size
    vmin, vmax, k = bins
    b0 = _bins(v0, vmin, vmax, k).reshape(n * bs, bs, bs)
    geom = np.zeros((n, 9), np.int64)
    geom[:, 0] = np.arange(n) * bs
    geom[:, 3:6] = bs
    geom[:, 6:9] = _inside_extent(block_coords(ids, block_grid(shape, bs)), shape, bs)
    tri = reconstruction == "trilinear"
    lev, lbin, loff = _kernel_levels(levels, 0, n, bs, bins, tri, False)
    ip, fp = _kernel_params(bs, bins, reconstruction)
    pair, cnt, row_nnz, cbin, ccnt, cell_nnz = kern.stats_rows((b0, geom, lev, lbin, loff, _tap_tables(bs)), ip, fp)
    e3 = (bs >> cell_level_for(bs)) ** 3
    ids64 = ids.astype(np.int64)
    row = np.repeat((ids64[:, None] * nl + np.arange(nl)).reshape(-1), row_nnz)
    cell_row = np.repeat((ids64[:, None] * e3 + np.arange(e3)).reshape(-1), cell_nnz)
    return row, pair, cnt.astype(np.int64), cell_row, cbin, ccnt.astype(np.int64)


def _kernel_tasks(grid, most: int, n_tasks: int) -> list:
    """Block ranges (bz, by0, by1) of the kernels' calls: parts of one block row each (contiguous block ids,
    a box of the volume), at most ``most`` blocks, about ``n_tasks`` of them (at least the block rows)."""
    gz, gy, gx = grid
    split = min(gy, max(-(-n_tasks // gz), -(-gy * gx // most)))
    step = -(-gy // split)
    return [(bz, by, min(gy, by + step)) for bz in range(gz) for by in range(0, gy, step)]


def _stats_numba(voxels, pyramid: BlockPyramid, bins: tuple, reconstruction: str, workers: int | None,
                 prange: bool = False):
    """The rows of :func:`distortion_stats` by the compiled kernels: (row_nnz, pair, count, cell_nnz,
    cell_bin, cell_count), per-row entry counts of every block in block order.

    The volume is read in boxes of whole rows of blocks (:func:`_kernel_tasks`; ``voxels[z0:z1, y0:y1]``: a
    view of an array, one read of a store), each binned and handed to the serial kernel, on ``workers``
    threads (the kernels release the GIL). ``prange``: one box after the other, each by the kernels'
    ``parallel=True`` drivers on numba's threads (``workers`` of them).
    """
    from . import statistics_kernels as kern
    bs, nl, grid = pyramid.block_size, pyramid.n_levels, pyramid.grid
    gz, gy, gx = grid
    nz, ny = voxels.shape[:2]
    vmin, vmax, k = bins
    workers = int(workers or os.cpu_count() or 1)
    most = kern.max_blocks(bs, nl)
    tri = reconstruction == "trilinear"
    pad = _kernel_values(np.array([pyramid.pad_value]).astype(voxels.dtype))
    ip, fp = _kernel_params(bs, bins, reconstruction, int(_bins(pad, vmin, vmax, k)[0]))
    taps = _tap_tables(bs)

    def run(task):
        bz, by0, by1 = task
        b0 = _bins(voxels[bz * bs:min(nz, (bz + 1) * bs), by0 * bs:min(ny, by1 * bs)], vmin, vmax, k, prange)
        c0, c1 = (bz * gy + by0) * gx, (bz * gy + by1) * gx
        coords = block_coords(np.arange(c0, c1), grid)
        geom = np.zeros((c1 - c0, 9), np.int64)
        geom[:, 1] = (coords[:, 1] - by0) * bs
        geom[:, 2] = coords[:, 0] * bs
        geom[:, 3:6] = geom[:, 6:9] = _inside_extent(coords, voxels.shape, bs)
        lev, lbin, loff = _kernel_levels(pyramid.levels, c0, c1, bs, bins, tri, prange)
        return kern.stats_rows((b0, geom, lev, lbin, loff, taps), ip, fp, parallel=prange)

    if prange:
        threads = kern.num_threads()
        kern.set_num_threads(min(workers, _numba_max_threads()))
        try:
            parts = [run(t) for t in _kernel_tasks(grid, most, 1)]
        finally:
            kern.set_num_threads(threads)
    else:
        tasks = _kernel_tasks(grid, most, 4 * workers if workers > 1 else 1)
        if workers > 1 and len(tasks) > 1:
            with ThreadPoolExecutor(workers) as ex:
                parts = list(ex.map(run, tasks))
        else:
            parts = [run(t) for t in tasks]
    return tuple(parts[0][i] if len(parts) == 1 else np.concatenate([p[i] for p in parts]) for i in (2, 0, 1, 5, 3, 4))


def _numba_max_threads() -> int:
    """The most threads numba's ``parallel=True`` kernels can use (``NUMBA_NUM_THREADS``, default the CPU count)."""
    import numba
    return int(numba.config.NUMBA_NUM_THREADS)


def stats_bins(n_bins: int, reconstruction: str, data_range, value_range=None):
    """Checked parameters of :func:`distortion_stats`: (k, (vmin, vmax) of the bins, data_range as floats)."""
    check_reconstruction(reconstruction)
    k = int(n_bins)
    if not 2 <= k <= MAX_BINS:
        raise ValueError(f"n_bins must be in 2..{MAX_BINS}, got {n_bins}")
    data_range = tuple(float(v) for v in data_range)
    vmin, vmax = data_range if value_range is None else (float(value_range[0]), float(value_range[1]))
    if not (data_range[0] <= vmin <= vmax <= data_range[1]):
        raise ValueError(f"value_range {value_range} must lie within the volume's range {data_range}")
    return k, (vmin, vmax), data_range


def distortion_stats(voxels: np.ndarray, pyramid: BlockPyramid, n_bins: int = DEFAULT_BINS,
                     reconstruction: str = "trilinear", *, value_range=None,
                     workers: int | None = None, impl: str | None = None) -> DistortionStats:
    """The TF-independent statistics (module docstring): per block and level the folded joint
    histogram (what :func:`mrviewer.preprocess.lod.distortion.distortion_table`, eq. (2) there, multiplies),
    and per cell of level :func:`cell_level_for` the histogram of the level-0 bins.

    Parameters
    ----------
    voxels : ndarray (nz, ny, nx)
        The volume the pyramid was built from.
    pyramid : BlockPyramid
    n_bins : int
        K value bins over the pyramid's value range, 2..256 (default :data:`DEFAULT_BINS`).
    reconstruction : {"trilinear", "nearest"}
        How level l reconstructs a voxel's value (module docstring).
    value_range : (lo, hi), optional
        The range the K bins divide, within the volume's range (default: the volume's range);
        values outside it fall into the end bins (e.g. a CT window, when outliers such as metal
        or the scanner's outside-FOV fill would waste the bins).
    workers : int, optional
        Threads over chunks of blocks (numpy and the kernels release the GIL); default the CPU count (numpy:
        at most 8).
    impl : {"numba", "numpy", "numba-prange"}, optional
        :func:`kernel_impl`: the compiled kernels (:mod:`.statistics_kernels`, the default where numba
        imports), or the numpy reference: the same arrays bit for bit. "numba-prange" runs the kernels'
        ``parallel=True`` drivers on numba's threads instead of serial kernels on Python threads (the
        benchmark's comparison).

    Notes
    -----
    numpy: vectorized per chunk of blocks: one reconstruction per level, one sort of the (block, level,
    pair) keys of the off-diagonal voxels, whose runs are the counts. numba: per block, the pairs counted
    in a dense table. No Python loop over blocks or voxels in either.
    """
    if tuple(voxels.shape) != tuple(pyramid.shape):
        raise ValueError(f"voxels {voxels.shape} are not the pyramid's volume {pyramid.shape}")
    k, (vmin, vmax), data_range = stats_bins(n_bins, reconstruction, pyramid.value_range, value_range)
    nb, nl, bs = pyramid.n_blocks, pyramid.n_levels, pyramid.block_size
    impl = kernel_impl(impl)
    if impl.compiled:
        row_nnz, pair, count, cell_nnz, cell_bin, cell_count = _stats_numba(voxels, pyramid, (vmin, vmax, k),
                                                                            reconstruction, workers,
                                                                            impl is Kernels.NUMBA_PRANGE)
    else:
        row_nnz, pair, count, cell_nnz, cell_bin, cell_count = _stats_numpy(voxels, pyramid, (vmin, vmax, k),
                                                                            reconstruction, workers)
    indptr = np.zeros(nb * nl + 1, np.int64)
    np.cumsum(row_nnz, out=indptr[1:])
    cl = cell_level_for(bs)
    cell_indptr = np.zeros(nb * (bs >> cl) ** 3 + 1, np.int64)
    np.cumsum(cell_nnz, out=cell_indptr[1:])
    return DistortionStats(n_bins=k, value_range=(vmin, vmax), data_range=data_range,
                           integer=bool(np.issubdtype(voxels.dtype, np.integer)),
                           reconstruction=reconstruction, block_size=bs, n_blocks=nb, n_levels=nl,
                           indptr=indptr, pair=pair, count=count.astype(count_dtype(bs), copy=False),
                           bmin=pyramid.bmin, bmax=pyramid.bmax, cell_level=cl, cell_indptr=cell_indptr,
                           cell_bin=cell_bin, cell_count=cell_count.astype(np.uint16, copy=False))


def _stats_numpy(voxels, pyramid: BlockPyramid, bins: tuple, reconstruction: str, workers: int | None):
    """The rows of :func:`distortion_stats` by the numpy reference, threads over chunks of blocks: as
    :func:`_stats_numba`'s."""
    vmin, vmax, k = bins
    nb, nl, bs = pyramid.n_blocks, pyramid.n_levels, pyramid.block_size
    chunks = [np.arange(c0, min(c0 + _CHUNK_BLOCKS, nb)) for c0 in range(0, nb, _CHUNK_BLOCKS)]
    workers = workers or min(os.cpu_count() or 1, 8)

    def run(ids):
        return _stats_rows(voxels, pyramid, ids, vmin, vmax, k, reconstruction)

    if workers > 1 and len(chunks) > 1:
        with ThreadPoolExecutor(workers) as ex:
            parts = list(ex.map(run, chunks))
    else:
        parts = [run(c) for c in chunks]
    empty = (np.zeros(0, np.int64), np.zeros(0, np.uint16), np.zeros(0, np.int64), np.zeros(0, np.int64),
             np.zeros(0, np.uint8), np.zeros(0, np.int64))
    rows, pair, count, crow, cell_bin, cell_count = (np.concatenate([p[i] for p in parts]) if parts else empty[i]
                                                      for i in range(6))
    n_cells = nb * (bs >> cell_level_for(bs)) ** 3
    return (np.bincount(rows, minlength=nb * nl), pair, count, np.bincount(crow, minlength=n_cells),
            cell_bin, cell_count)


def bin_edges(stats: DistortionStats) -> np.ndarray:
    """Bin edges over ``value_range``, the end bins extended to the data range (what they hold)."""
    vmin, vmax = stats.value_range
    e = vmin + np.arange(stats.n_bins + 1) * ((vmax - vmin) / stats.n_bins)
    e[0], e[-1] = min(vmin, stats.data_range[0]), max(vmax, stats.data_range[1])
    return e


def integer_values(stats: DistortionStats):
    """Every integer of an integer volume's range (None for float data or a huge range)."""
    lo, hi = stats.data_range
    if stats.integer and float(lo).is_integer() and hi - lo < 1 << 22:
        return np.arange(int(lo), int(hi) + 1)
    return None


def bin_average(stats: DistortionStats, fn, samples: int = 32) -> np.ndarray:
    """The mean of ``fn`` (values (n,) -> (n, c)) over each value bin, (n_bins, c) float64.

    Integer volumes: the mean over the integers the bin holds (under the exact integer mapping, the
    end bins holding everything beyond ``value_range``); otherwise over ``samples`` equally spaced
    points (sub-interval midpoints) of the bin.
    """
    vmin, vmax = stats.value_range
    k = stats.n_bins
    if vmax <= vmin:
        return np.repeat(fn(np.array([vmin], dtype=np.float64)), k, axis=0)
    v = integer_values(stats)
    if v is not None:
        b = value_bins(v, vmin, vmax, k)
        q = fn(v.astype(np.float64))
        n = np.bincount(b, minlength=k).astype(np.float64)
        s = np.stack([np.bincount(b, weights=q[:, c], minlength=k) for c in range(q.shape[1])], axis=1)
        e = bin_edges(stats)
        mid = fn(0.5 * (e[:-1] + e[1:]))
        return np.where(n[:, None] > 0, s / np.maximum(n, 1)[:, None], mid)   # empty bins: never used
    e = bin_edges(stats)
    t = (np.arange(samples) + 0.5) / samples
    x = e[:-1, None] + t[None, :] * (e[1:] - e[:-1])[:, None]
    return fn(x.ravel()).reshape(k, samples, -1).mean(axis=1)


def cell_mean(stats: DistortionStats, bin_values: np.ndarray, *, max_entries: int | None = None) -> np.ndarray:
    """The mean over each cell's level-0 voxels of a per-bin value, (n_blocks, e, e, e) float64.

    ``bin_values`` (n_bins,): e.g. the bins' mean extinction (:func:`bin_average`). ``e`` is
    :attr:`DistortionStats.cell_edge`; the cells are the level-``cell_level`` samples' footprints.
    One gather and one segmented sum over the stored (cell, bin) pairs, read in ranges of cells of
    at most ``max_entries`` pairs (:func:`mrviewer.preprocess.row_reads.csr_row_sums`: the same
    sums bit for bit whether ``cell_bin`` / ``cell_count`` are numpy or arrays on disk).
    """
    e = stats.cell_edge
    bv = np.asarray(bin_values, dtype=np.float64)

    def weights(e0, e1):
        return bv[np.asarray(stats.cell_bin[e0:e1])] * np.asarray(stats.cell_count[e0:e1])

    out = csr_row_sums(stats.cell_indptr, weights, max_entries)
    out /= float(1 << (3 * stats.cell_level))
    return out.reshape(stats.n_blocks, e, e, e)


#: The 12-bit CT window in HU: the bins' range for CT (outside-FOV fill and metal fall in the end bins).
CT_WINDOW = (-1024.0, 3071.0)


def default_value_range(pyramid: BlockPyramid, modality: str = "OT") -> tuple[float, float]:
    """The range the statistics' bins divide: :data:`CT_WINDOW` within the volume's range for CT, else the range.

    A head CT's -3024 HU outside-FOV fill and 15720 HU metal would otherwise stretch 256 bins to
    73 HU each; within the window they are 16 HU (measured: Spearman of fast vs exact D 0.98 -> 0.998).
    """
    return window_range(pyramid.value_range, modality)


def window_range(data_range, modality: str = "OT") -> tuple[float, float]:
    """:func:`default_value_range` of a volume with value range ``data_range`` (before its pyramid exists)."""
    vmin, vmax = (float(v) for v in data_range)
    if str(modality).upper() == "CT":
        lo, hi = max(vmin, CT_WINDOW[0]), min(vmax, CT_WINDOW[1])
        if lo < hi:
            return lo, hi
    return vmin, vmax
