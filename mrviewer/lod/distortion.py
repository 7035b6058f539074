"""TF-space distortion of every block at every level: the table D[b, l] (Ljung et al. 2004).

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
* :func:`distortion_stats` once per volume (TF-independent, cached with the pyramid), then
  :func:`distortion_table` per TF. The values are quantised into ``K`` equal bins over the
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

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
import os

import numpy as np

from ..blocking import BlockPyramid, block_coords, block_grid, gather_level0
from ..transfer import correct_opacity

__all__ = ["DistortionStats", "RECONSTRUCTIONS", "DEFAULT_BINS", "premultiplied_rgba", "exact_distortion",
           "distortion_stats", "distortion_table", "binning_error", "bin_means", "upsample_matrix",
           "default_value_range", "count_dtype", "CT_WINDOW"]

#: The value reconstructions v_l a table can be computed for.
RECONSTRUCTIONS = ("nearest", "trilinear")
#: Default number of value bins K of the statistics (bin width 16 HU over the 12-bit CT window).
DEFAULT_BINS = 256
#: Most bins: pair codes i*K + j must fit uint16.
MAX_BINS = 256
#: Blocks per inner chunk while building the statistics (bounded temporaries, ~ 10 MB).
_CHUNK_BLOCKS = 64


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
# reconstruction of level l at the level-0 voxels
# ------------------------------------------------------------------------------------------------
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


def _reconstruct(samples: np.ndarray, block_size: int, level: int, reconstruction: str) -> np.ndarray:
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


def _check_reconstruction(reconstruction: str) -> str:
    if reconstruction not in RECONSTRUCTIONS:
        raise ValueError(f"reconstruction must be one of {RECONSTRUCTIONS}, got {reconstruction!r}")
    return reconstruction


def _inside_mask(block_ids: np.ndarray, shape, block_size: int) -> np.ndarray | None:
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
    _check_reconstruction(reconstruction)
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
        inside = _inside_mask(cid, voxels.shape, bs)
        q0 = q(v0)
        for level in range(1, nl):
            vl = _reconstruct(pyramid.levels[level][cid], bs, level, reconstruction)
            d = ((q0 - q(vl)) ** 2).sum(axis=-1)
            if inside is not None:
                d *= inside
            D[cid, level] = d.reshape(cid.size, -1).sum(axis=1)
    return D


# ------------------------------------------------------------------------------------------------
# statistics (TF-independent) and the fast table
# ------------------------------------------------------------------------------------------------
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

    @property
    def nnz(self) -> int:
        return int(self.pair.size)

    @property
    def nbytes(self) -> int:
        """Bytes of the stored arrays (indptr, pair, count)."""
        return int(self.indptr.nbytes + self.pair.nbytes + self.count.nbytes)

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays the cache stores, by entry name."""
        return {"dist_indptr": self.indptr, "dist_pair": self.pair, "dist_count": self.count}


def count_dtype(block_size: int) -> np.dtype:
    """Dtype of the pair counts: uint16 while a block's voxels (<= bs^3) fit it."""
    return np.dtype(np.uint16 if block_size ** 3 < 1 << 16 else np.uint32)


def _bins(values: np.ndarray, vmin: float, vmax: float, k: int) -> np.ndarray:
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
        x = np.floor((values.astype(np.float64) - vmin) * (k / (vmax - vmin)))
    return np.clip(x, 0, k - 1).astype(np.int32)


def _stats_rows(voxels, pyramid, ids, vmin, vmax, k, reconstruction):
    """Sparse folded joint histograms of blocks ``ids`` (consecutive): (row, pair, count) arrays."""
    bs, nl = pyramid.block_size, pyramid.n_levels
    n = ids.size
    nvox = bs ** 3
    v0 = gather_level0(voxels, ids, bs, pyramid.pad_value).reshape(n, nvox)
    b0 = _bins(v0, vmin, vmax, k)
    inside = _inside_mask(ids, voxels.shape, bs)
    drop = None if inside is None else ~inside.reshape(n, nvox)
    # Joint bins of all levels >= 1; cells laid out block-major, then level, then (i, j) within
    # the block's own bin range [lo, hi] (R^2 cells): one bincount, rows come out sorted.
    nlv = nl - 1
    lo = np.empty((n, nlv), np.int64)
    hi = np.empty((n, nlv), np.int64)
    lv_bins = np.empty((nlv, n, nvox), np.int32)
    for level in range(1, nl):
        vl = _reconstruct(pyramid.levels[level][ids], bs, level, reconstruction).reshape(n, nvox)
        bl = _bins(vl, vmin, vmax, k)
        lv_bins[level - 1] = bl
        lo[:, level - 1] = np.minimum(b0.min(axis=1), bl.min(axis=1))
        hi[:, level - 1] = np.maximum(b0.max(axis=1), bl.max(axis=1))
    R = hi - lo + 1
    base = np.zeros(n * nlv + 1, np.int64)
    np.cumsum((R * R).ravel(), out=base[1:])
    total = int(base[-1])
    base2 = base[:-1].reshape(n, nlv)
    codes = np.empty((nlv, n, nvox), np.int64)
    for li in range(nlv):
        bl = lv_bins[li]
        i = np.minimum(b0, bl)           # fold (i, j) and (j, i): the cost is symmetric
        j = np.maximum(b0, bl)
        c = base2[:, li, None] + (i - lo[:, li, None]) * R[:, li, None] + (j - lo[:, li, None])
        keep = i != j                    # the diagonal costs 0 under any TF
        if drop is not None:
            keep &= ~drop
        codes[li] = np.where(keep, c, total)
    counts = np.bincount(codes.transpose(1, 0, 2).ravel(), minlength=total + 1)[:total]
    cell = np.flatnonzero(counts)
    seg = np.searchsorted(base, cell, side="right") - 1            # index into (block, level - 1)
    local = cell - base[seg]
    r = R.ravel()[seg]
    i = local // r + lo.ravel()[seg]
    j = local % r + lo.ravel()[seg]
    blk, lvl = np.divmod(seg, nlv)
    row = ids[blk].astype(np.int64) * nl + lvl + 1
    return row, (i * k + j).astype(np.uint16), counts[cell]


def distortion_stats(voxels: np.ndarray, pyramid: BlockPyramid, n_bins: int = DEFAULT_BINS,
                     reconstruction: str = "trilinear", *, value_range=None,
                     workers: int | None = None) -> DistortionStats:
    """The TF-independent statistics of eq. (2): per block and level the folded joint histogram.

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
    Vectorized per chunk of blocks: one reconstruction per level (matrix products), one
    ``bincount`` over the blocks' own bin ranges, one ``flatnonzero``. No loop over blocks or voxels.
    """
    _check_reconstruction(reconstruction)
    k = int(n_bins)
    if not 2 <= k <= MAX_BINS:
        raise ValueError(f"n_bins must be in 2..{MAX_BINS}, got {n_bins}")
    if tuple(voxels.shape) != tuple(pyramid.shape):
        raise ValueError(f"voxels {voxels.shape} are not the pyramid's volume {pyramid.shape}")
    data_range = tuple(float(v) for v in pyramid.value_range)
    vmin, vmax = data_range if value_range is None else (float(value_range[0]), float(value_range[1]))
    if not (data_range[0] <= vmin <= vmax <= data_range[1]):
        raise ValueError(f"value_range {value_range} must lie within the volume's range {data_range}")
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
    return DistortionStats(n_bins=k, value_range=(vmin, vmax), data_range=data_range, integer=bool(np.issubdtype(voxels.dtype, np.integer)),
                           reconstruction=reconstruction, block_size=bs, n_blocks=nb, n_levels=nl,
                           indptr=indptr, pair=pair, count=count, bmin=pyramid.bmin, bmax=pyramid.bmax)


def _bin_edges(stats: DistortionStats) -> np.ndarray:
    """Bin edges over ``value_range``, the end bins extended to the data range (what they hold)."""
    vmin, vmax = stats.value_range
    e = vmin + np.arange(stats.n_bins + 1) * ((vmax - vmin) / stats.n_bins)
    e[0], e[-1] = min(vmin, stats.data_range[0]), max(vmax, stats.data_range[1])
    return e


def _integer_values(stats: DistortionStats):
    """Every integer of an integer volume's range (None for float data or a huge range)."""
    lo, hi = stats.data_range
    if stats.integer and float(lo).is_integer() and hi - lo < 1 << 22:
        return np.arange(int(lo), int(hi) + 1)
    return None


def bin_means(stats: DistortionStats, tf, step_mm: float | None = None, samples: int = 32) -> np.ndarray:
    """qbar_i of eq. (2): the mean premultiplied RGBA over each value bin, (n_bins, 4) float64.

    Integer volumes: the mean over the integers the bin holds (under the exact integer mapping, the
    end bins holding everything beyond ``value_range``); otherwise over ``samples`` equally spaced points (sub-interval midpoints) of the bin.
    """
    vmin, vmax = stats.value_range
    k = stats.n_bins
    if vmax <= vmin:
        return np.repeat(premultiplied_rgba(tf, np.array([vmin]), step_mm), k, axis=0)
    v = _integer_values(stats)
    if v is not None:
        b = _bins(v, vmin, vmax, k)
        q = premultiplied_rgba(tf, v, step_mm)
        n = np.bincount(b, minlength=k).astype(np.float64)
        s = np.stack([np.bincount(b, weights=q[:, c], minlength=k) for c in range(4)], axis=1)
        mid = premultiplied_rgba(tf, 0.5 * (_bin_edges(stats)[:-1] + _bin_edges(stats)[1:]), step_mm)
        return np.where(n[:, None] > 0, s / np.maximum(n, 1)[:, None], mid)   # empty bins: never used
    e = _bin_edges(stats)
    t = (np.arange(samples) + 0.5) / samples
    x = e[:-1, None] + t[None, :] * (e[1:] - e[:-1])[:, None]
    return premultiplied_rgba(tf, x, step_mm).mean(axis=1)


def binning_error(stats: DistortionStats, tf, step_mm: float | None = None, samples: int = 257) -> float:
    """eps of bound (3): the largest distance from q(x) to its bin's mean qbar, x anywhere in the bin.

    Sampled at ``samples`` points per bin including both edges (and every integer of an integer
    volume's bins), which for a piecewise-linear TF is the supremum up to the sampling step.
    """
    e = _bin_edges(stats)
    qbar = bin_means(stats, tf, step_mm)
    t = np.linspace(0.0, 1.0, samples)
    x = e[:-1, None] + t[None, :] * (e[1:] - e[:-1])[:, None]
    eps = float(np.sqrt(((premultiplied_rgba(tf, x, step_mm) - qbar[:, None, :]) ** 2).sum(-1)).max())
    vmin, vmax = stats.value_range
    v = _integer_values(stats)
    if v is not None and vmax > vmin:
        d = premultiplied_rgba(tf, v, step_mm) - qbar[_bins(v, vmin, vmax, stats.n_bins)]
        eps = max(eps, float(np.sqrt((d ** 2).sum(-1)).max()))
    return eps


def distortion_table(stats: DistortionStats, tf, step_mm: float | None = None) -> np.ndarray:
    """D~[b, l] of eq. (2) for ``tf`` from precomputed statistics, (n_blocks, n_levels) float64.

    ``M[i, j] = ||qbar_i - qbar_j||^2`` (:func:`bin_means`), gathered at the stored pairs, times
    their counts, summed per (block, level) row; blocks invisible under ``tf`` get 0 (exact).
    The error against :func:`exact_distortion` of the same reconstruction obeys bound (3).
    """
    qbar = bin_means(stats, tf, step_mm)
    M = ((qbar[:, None, :] - qbar[None, :, :]) ** 2).sum(axis=-1).ravel()
    rows = stats.n_blocks * stats.n_levels
    out = np.zeros(rows, dtype=np.float64)
    if stats.nnz:
        w = M[stats.pair]
        w *= stats.count
        ip = stats.indptr
        nonempty = np.flatnonzero(ip[1:] > ip[:-1])
        out[nonempty] = np.add.reduceat(w, ip[nonempty])
    D = out.reshape(stats.n_blocks, stats.n_levels)
    D[~np.asarray(tf.visible(stats.bmin, stats.bmax), dtype=bool)] = 0.0
    return D


#: The 12-bit CT window in HU: the bins' range for CT (outside-FOV fill and metal fall in the end bins).
CT_WINDOW = (-1024.0, 3071.0)


def default_value_range(pyramid: BlockPyramid, modality: str = "OT") -> tuple[float, float]:
    """The range the statistics' bins divide: :data:`CT_WINDOW` within the volume's range for CT, else the range.

    A head CT's -3024 HU outside-FOV fill and 15720 HU metal would otherwise stretch 256 bins to
    73 HU each; within the window they are 16 HU (measured: Spearman of fast vs exact D 0.98 -> 0.998).
    """
    vmin, vmax = (float(v) for v in pyramid.value_range)
    if str(modality).upper() == "CT":
        lo, hi = max(vmin, CT_WINDOW[0]), min(vmax, CT_WINDOW[1])
        if lo < hi:
            return lo, hi
    return vmin, vmax
