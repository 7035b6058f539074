"""Compiled (numba) kernel of the per-block pyramid and meta-data: :func:`~.blocking.process_blocks`, bit for bit.

Owns the compiled work of :func:`mrviewer.preprocess.blocking.process_blocks` (thesis section 3.2: every block's
resolution pyramid by 2x2x2 averaging, its minimum, maximum and mean, and its binary histogram). The numpy code
of :mod:`.blocking` is the reference: this kernel repeats its definitions, operation for operation, and the
tests compare every array (``tests/test_pyramid_kernels.py``).

One pass per block instead of numpy's dozen over the whole chunk:

* min and max in the volume's dtype;
* the histogram bin of every sample, :func:`~.blocking.block_bins`' exact integer mapping
  ``(v - vmin) * N_BINS // (vmax - vmin)`` for integers of <= 16 bits (or the bins numpy gives, passed in, for
  other dtypes), one bit per bin present, packed as ``numpy.packbits`` packs ("big": bin 0 is the most
  significant bit of byte 0);
* level ``l`` from level ``l - 1``'s exact sums in the reference's accumulator dtype (int32 for <= 16-bit
  integers, int64 for wider ones, float64 for floats), the 2x2x2 sums in the reference's order (pairs along z,
  then y, then x: the same float64 roundings), the mean ``sum / 8^l`` in float64, ``numpy.rint`` for integers,
  stored in the level's dtype; the block mean the top level's sum over ``8^(levels - 1)``, as float32.

``cache=True`` and ``nogil=True``: it runs on the callers' threads (:func:`~.blocking.build_pyramid`'s pool,
the chunk threads of :func:`mrviewer.preprocess.dask_runner.run_boxes` or Dask's workers in :mod:`.chunked`); a
kernel is compiled once per (volume dtype, accumulator) on first use and then loaded from the disk cache
(:mod:`.kernels`).
"""
from __future__ import annotations

from . import kernels  # noqa: F401  (first: it sets NUMBA_CACHE_DIR before numba is imported)

import functools  # noqa: E402

from numba import njit  # noqa: E402
import numpy as np  # noqa: E402

kernels.numba_available()                 # numba's cache folder, should numba have been imported before

__all__ = ["pyramid_blocks"]


@njit(cache=True, nogil=True)
def _halve(src, dst):
    """``dst`` (s, s, s) = the 2x2x2 sums of ``src`` (2s, 2s, 2s): z pairs, then y pairs, then x pairs."""
    s = dst.shape[0]
    for z in range(s):
        for y in range(s):
            for x in range(s):
                z2, y2, x2 = 2 * z, 2 * y, 2 * x
                a = src[z2, y2, x2] + src[z2 + 1, y2, x2]
                b = src[z2, y2 + 1, x2] + src[z2 + 1, y2 + 1, x2]
                c = src[z2, y2, x2 + 1] + src[z2 + 1, y2, x2 + 1]
                d = src[z2, y2 + 1, x2 + 1] + src[z2 + 1, y2 + 1, x2 + 1]
                dst[z, y, x] = (a + b) + (c + d)


@njit(cache=True, nogil=True)
def _kernel(blocks, lo, lut, given_bins, levels, integer, acc0, meta):
    """Every block of ``blocks`` (n, bs, bs, bs) into the outputs (see :func:`pyramid_blocks`); ``meta`` is
    (bmin, bmax, bmean, hist)."""
    bmin, bmax, bmean, hist = meta
    n, bs = blocks.shape[0], blocks.shape[1]
    nl = len(levels) + 1
    nbins = hist.shape[1] * 8
    present = np.zeros(nbins, np.uint8)
    sums = [np.zeros((bs >> l, bs >> l, bs >> l), acc0.dtype) for l in range(nl)]
    fused = given_bins.shape[0] == 0
    nvox = bs * bs * bs
    for b in range(n):
        blk = blocks[b]
        flat = blk.reshape(nvox)
        mn = flat[0]
        mx = flat[0]
        for i in range(nvox):
            mn = min(mn, flat[i])
            mx = max(mx, flat[i])
        bmin[b] = mn
        bmax[b] = mx
        present[:] = 0
        if fused:
            for i in range(nvox):
                present[lut[np.int64(flat[i]) - lo]] = 1
        else:
            for i in range(nvox):
                present[given_bins[b, i]] = 1
        for j in range(nbins // 8):
            byte = 0
            for i in range(8):
                byte |= present[8 * j + i] << (7 - i)
            hist[b, j] = byte
        s0 = sums[0]
        for z in range(bs):
            for y in range(bs):
                for x in range(bs):
                    s0[z, y, x] = blk[z, y, x]
        for l in range(1, nl):
            _halve(sums[l - 1], sums[l])
            out = levels[l - 1][b]
            src = sums[l]
            div = float(8 ** l)
            s = bs >> l
            for z in range(s):
                for y in range(s):
                    for x in range(s):
                        m = src[z, y, x] / div
                        out[z, y, x] = np.rint(m) if integer else m
        bmean[b] = np.float32(sums[nl - 1][0, 0, 0] / float(8 ** (nl - 1)))


@functools.lru_cache(maxsize=8)
def _bin_table(lo: int, rng: int, nbins: int) -> np.ndarray:
    """The fused integer mapping ``min((v - lo) * nbins // rng, nbins - 1)`` of every ``v - lo`` in 0..rng."""
    return np.minimum(np.arange(rng + 1, dtype=np.int64) * nbins // rng, nbins - 1).astype(np.int16)


def pyramid_blocks(blocks: np.ndarray, vmin: float, vmax: float, nbins: int, accum: np.dtype, out: dict,
                   start: int, bins: np.ndarray | None) -> None:
    """:func:`~.blocking.process_blocks`' outputs of ``blocks`` (n, bs, bs, bs) into ``out`` rows ``start..start+n``.

    ``accum`` is the reference's accumulator dtype; ``bins`` (n, bs^3) the numpy bins where the fused integer
    mapping does not apply (None: integers of <= 16 bits with ``vmax > vmin``, binned through a table of that
    mapping over the volume's range).
    """
    n, bs = blocks.shape[0], blocks.shape[1]
    n_levels = int(np.log2(bs)) + 1
    sl = slice(start, start + n)
    levels = tuple(out["levels"][l][sl] for l in range(1, n_levels))
    integer = bool(np.issubdtype(blocks.dtype, np.integer))
    if bins is None:
        lo = int(vmin)
        lut, given = _bin_table(lo, int(vmax) - lo, int(nbins)), np.zeros((0, 1), np.int32)
    else:
        lo, lut, given = 0, np.zeros(1, np.int16), np.ascontiguousarray(bins, np.int32)
    meta = (out["bmin"][sl], out["bmax"][sl], out["bmean"][sl], out["hist"][sl])
    _kernel(np.ascontiguousarray(blocks), lo, lut, given, levels, integer, np.zeros(1, accum), meta)
