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

References
----------
.. [1] P. Ljung, C. Lundstrom, A. Ynnerman, "Transfer function based adaptive decompression for
       volume rendering of large medical data sets", IEEE VolVis 2004.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
import os

import numpy as np

from ..blocking import BlockPyramid, block_coords, block_grid, gather_level0
from ..row_reads import csr_row_sums

__all__ = ["DistortionStats", "RECONSTRUCTIONS", "DEFAULT_BINS", "MAX_BINS", "CELL_LEVEL", "CT_WINDOW",
           "distortion_stats", "default_value_range", "count_dtype", "cell_level_for", "upsample_matrix",
           "bin_average", "cell_mean", "reconstruct_level", "block_stats_rows", "stats_bins", "window_range",
           "value_bins", "bin_edges", "integer_values", "inside_mask", "check_reconstruction"]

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


def upsample_matrix(block_size: int, level: int) -> np.ndarray:
    """Weights (block_size, s) of the clamped linear interpolation along one axis, s = block_size >> level.

    Row k: level-0 voxel centre k + 0.5 in the level-l sample coordinate ``u = (k + 0.5)/2^l - 0.5``,
    clamped to [0, s - 1] (the block's sample boundary, NB's clamp); rows sum to 1.
    """
    s = block_size >> level
    f = 1 << level
    u = np.clip((np.arange(block_size) + 0.5) / f - 0.5, 0.0, s - 1)
    i0 = np.floor(u).astype(np.int64)
    i1 = np.minimum(i0 + 1, s - 1)
    t = u - i0
    w = np.zeros((block_size, s), dtype=np.float64)
    np.add.at(w, (np.arange(block_size), i0), 1.0 - t)
    np.add.at(w, (np.arange(block_size), i1), t)
    return w


def reconstruct_level(samples: np.ndarray, block_size: int, level: int, reconstruction: str) -> np.ndarray:
    """Level-l samples (k, s, s, s) -> values at the level-0 voxels (k, bs, bs, bs)."""
    k, s = samples.shape[0], samples.shape[1]
    f = block_size // s
    if reconstruction == "nearest" or s == 1:
        rep = np.broadcast_to(samples[:, :, None, :, None, :, None], (k, s, f, s, f, s, f))
        return rep.reshape(k, block_size, block_size, block_size)
    w = upsample_matrix(block_size, level).astype(np.float32)
    a = samples.astype(np.float32)
    a = a @ w.T                                        # x: (k, s, s, bs)
    a = np.matmul(w, a)                                # y: (k, s, bs, bs)
    a = np.matmul(w, a.reshape(k, s, block_size * block_size))   # z: (k, bs, bs*bs)
    return a.reshape(k, block_size, block_size, block_size)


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
    return block_stats_rows(v0, levels, ids, voxels.shape, bs, vmin, vmax, k, reconstruction)


def block_stats_rows(v0: np.ndarray, levels: dict, ids: np.ndarray, shape, block_size: int,
                     vmin: float, vmax: float, k: int, reconstruction: str):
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

    Returns
    -------
    row, pair, count : ndarray
        Joint histogram entries: row ``b * n_levels + l``, folded pair code ``i * k + j``, voxel count.
    cell_row, cell_bin, cell_count : ndarray
        Cell histogram entries (:func:`_cell_rows`).

    Each block's entries depend on that block's samples only, so any grouping of blocks gives the
    same rows.
    """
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
                     workers: int | None = None) -> DistortionStats:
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
        Threads over chunks of blocks (numpy releases the GIL); default the CPU count (max 8).

    Notes
    -----
    Vectorized per chunk of blocks: one reconstruction per level (matrix products), one sort of
    the (block, level, pair) keys of the off-diagonal voxels, whose runs are the counts. No loop over
    blocks or voxels.
    """
    if tuple(voxels.shape) != tuple(pyramid.shape):
        raise ValueError(f"voxels {voxels.shape} are not the pyramid's volume {pyramid.shape}")
    k, (vmin, vmax), data_range = stats_bins(n_bins, reconstruction, pyramid.value_range, value_range)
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
    rows = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, np.int64)
    pair = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0, np.uint16)
    count = (np.concatenate([p[2] for p in parts]) if parts else np.zeros(0, np.int64)).astype(count_dtype(bs))
    indptr = np.zeros(nb * nl + 1, np.int64)
    np.cumsum(np.bincount(rows, minlength=nb * nl), out=indptr[1:])
    cl = cell_level_for(bs)
    n_cells = nb * (bs >> cl) ** 3
    crow = np.concatenate([p[3] for p in parts]) if parts else np.zeros(0, np.int64)
    cell_indptr = np.zeros(n_cells + 1, np.int64)
    np.cumsum(np.bincount(crow, minlength=n_cells), out=cell_indptr[1:])
    cell_bin = np.concatenate([p[4] for p in parts]) if parts else np.zeros(0, np.uint8)
    cell_count = (np.concatenate([p[5] for p in parts]) if parts else np.zeros(0, np.int64)).astype(np.uint16)
    return DistortionStats(n_bins=k, value_range=(vmin, vmax), data_range=data_range,
                           integer=bool(np.issubdtype(voxels.dtype, np.integer)),
                           reconstruction=reconstruction, block_size=bs, n_blocks=nb, n_levels=nl,
                           indptr=indptr, pair=pair, count=count, bmin=pyramid.bmin, bmax=pyramid.bmax,
                           cell_level=cl, cell_indptr=cell_indptr, cell_bin=cell_bin, cell_count=cell_count)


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
