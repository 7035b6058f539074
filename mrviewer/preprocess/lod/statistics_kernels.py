"""Compiled (numba) kernels of the LOD statistics: the numpy reference's rows, bit for bit.

Owns the compiled work of :func:`mrviewer.preprocess.lod.statistics.block_stats_rows` and
:func:`~mrviewer.preprocess.lod.statistics.distortion_stats` (per block and level the joint histogram of
(level-0 bin, level-l bin), per cell the level-0 bins' histogram), and the numba cache folder. The numpy code
in :mod:`.statistics` is the reference: the kernels repeat its definitions and the tests compare every array.

Two kernels, both ``cache=True`` and ``nogil=True``:

* :func:`bin_values` -- :func:`~mrviewer.preprocess.lod.statistics.value_bins` of a flat array as uint8: a
  table look-up for integers of <= 16 bits (the table is ``value_bins`` of every value of the dtype), its
  exact integer division for wider integers, its float64 formula otherwise. Compiled once per dtype (~1 s).
* :func:`stats_rows` -- the rest, from the bins (uint8) and the level samples (float32), one signature
  whatever the volume's dtype (compiled once, ~8 s on the 2-core VM). Per block: its cells' histograms (a
  count per voxel at ``cell * 256 + bin``); per level the reconstruction (the reference's separable two-tap
  float32 passes, the same operations in the same order: every product and sum rounded to float32, no
  fused multiply-add), the bins and the folded codes ``min * k + max`` (a vectorized loop), each code
  counted in a dense k^2 table, which is read in code order (the rows' order: no sort): densely over the
  block's bin range where that is narrow, else through a k^2-bit map of the codes seen. Voxels on the
  diagonal are counted in 8 sink entries (dropped) so that runs of them do not wait on one counter. Levels
  whose samples repeat over whole cells are counted from the cells' histograms; a uniform block whose level
  cannot leave its bin has no pairs and is skipped (a bound of the reconstruction's rounding,
  :func:`_level_range`).

Threads: the serial kernels run on the callers' threads -- :func:`distortion_stats`' thread pool, Dask's
workers in :mod:`mrviewer.preprocess.chunked` -- so no numba threading layer is involved (GNU OpenMP's is not
fork-safe, the workqueue's not thread-safe). ``parallel=True`` drivers (prange over groups of blocks,
``impl="numba-prange"``) are kept for comparison (benchmarks/kernel_bench.py): the same speed on 2 cores and
on 16 for a 512^3 volume; on 16 cores faster for small ones (the Python threads' per-call work holds the
GIL: 256^3 phantom 811 against 550 M voxels/s), at the price of a second compilation (~10 s) and a lock
that keeps their launches one at a time.

Outputs: the serial driver writes into arrays with room for an eighth of the most entries and grows them
(resuming the kernel) when a block may not fit; the prange driver into per-group regions of the most
entries (``np.empty``: only the pages written are committed), moved together at the end.

Values are finite (the readers refuse NaN and infinities); the kernels follow the reference for those only
as far as the float formula's clipping does.

The numba cache folder: :mod:`mrviewer.preprocess.kernels` (imported first).
"""
from __future__ import annotations

import threading

from .. import kernels  # noqa: F401  (first: it sets NUMBA_CACHE_DIR before numba is imported)

from llvmlite import ir  # noqa: E402
import numba  # noqa: E402
from numba import njit, prange, types  # noqa: E402
from numba.extending import intrinsic  # noqa: E402
import numpy as np  # noqa: E402

kernels.numba_available()                 # numba's cache folder, should numba have been imported before

__all__ = ["BIN_LUT", "BIN_DIV", "BIN_FLOAT", "BIN_ZERO", "bin_values", "stats_rows", "max_blocks", "num_threads",
           "set_num_threads", "PARALLEL_LOCK"]

#: Binning modes of :func:`bin_values`.
BIN_LUT, BIN_DIV, BIN_FLOAT, BIN_ZERO = 0, 1, 2, 3
#: Held around every parallel (prange) launch (numba's workqueue layer refuses concurrent ones).
PARALLEL_LOCK = threading.Lock()
#: Most entries of one kernel call's worst-case output regions (virtual memory; the pages written count).
_MAX_SLAB = 1 << 26


def num_threads() -> int:
    """Numba's threads for the prange drivers (this thread's setting)."""
    return numba.get_num_threads()


def set_num_threads(n: int) -> None:
    numba.set_num_threads(int(n))


# ------------------------------------------------------------------------------------------------
# value bins
# ------------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _fbin(v, vmin, scale, kmax):
    """The reference's float path: floor((float64(v) - vmin) * scale) clipped to [0, kmax]."""
    x = (np.float64(v) - vmin) * scale
    x = max(x, 0.0)
    x = min(x, kmax)
    return np.int32(x)


@njit(cache=True, nogil=True)
def _bin_range(values, out, i0, i1, ip, fp, lut):
    """Bins of ``values[i0:i1]`` into ``out[i0:i1]`` (slices: see the note on indices below)."""
    v, o = values[i0:i1], out[i0:i1]
    mode = ip[0]
    if mode == 0:                                        # BIN_LUT
        off = ip[1]
        for i in range(v.size):
            o[i] = lut[np.uint64(np.int64(v[i]) - off)]
    elif mode == 1:                                      # BIN_DIV: (v - lo) * k // rng, clipped
        lo, rng, k = ip[2], ip[3], ip[4]
        for i in range(v.size):
            x = (np.int64(v[i]) - lo) * k // rng
            o[i] = 0 if x < 0 else (k - 1 if x > k - 1 else x)
    elif mode == 2:                                      # BIN_FLOAT
        vmin, scale, kmax = fp[0], fp[1], fp[2]
        for i in range(v.size):
            o[i] = _fbin(v[i], vmin, scale, kmax)
    else:
        for i in range(v.size):
            o[i] = 0


@njit(cache=True, nogil=True)
def _bin_serial(values, out, ip, fp, lut):
    _bin_range(values, out, 0, values.size, ip, fp, lut)


@njit(cache=True, nogil=True, parallel=True)
def _bin_parallel(values, out, ip, fp, lut):
    n = values.size
    step = 1 << 16
    for c in prange((n + step - 1) // step):
        _bin_range(values, out, c * step, min(n, (c + 1) * step), ip, fp, lut)


def bin_values(values: np.ndarray, params, parallel: bool = False) -> np.ndarray:
    """uint8 bins of ``values`` (any shape, C order); ``params`` = (ip, fp, lut) of
    :func:`mrviewer.preprocess.lod.statistics.kernel_bin_params`."""
    flat = np.ascontiguousarray(values).reshape(-1)
    out = np.empty(flat.size, np.uint8)
    ip, fp, lut = params
    if parallel:
        with PARALLEL_LOCK:
            _bin_parallel(flat, out, ip, fp, lut)
    else:
        _bin_serial(flat, out, ip, fp, lut)
    return out.reshape(np.shape(values))


# ------------------------------------------------------------------------------------------------
# the statistics of a group of blocks
# ------------------------------------------------------------------------------------------------
# ip: [bs, nl, cell level, k, trilinear, pad bin]; fp: [vmin, scale, k - 1] of the float bins.
# geom (n, 9): origin in ``b0`` (z, y, x), voxels there (z, y, x; the rest is padding, bin ip[5]),
# voxels inside the volume (z, y, x; the pairs count only those).
# lev (float32) / lbin (uint8): every level's samples of the n blocks, level l at loff[l] + b * s^3.
#
# The hot loops index slices (views) with their own loop counters, or unsigned values: numba wraps a
# negative index, and an index it cannot prove >= 0 (an offset read from an array) costs a select per
# access and the loop's vectorization (3x measured on the bins' loop).


@njit(cache=True, nogil=True)
def _load_block(b0, g, bs, padbin, bb):
    """The block's level-0 bins into ``bb`` (bs^3, z, y, x), padding beyond the data; returns their (min, max)."""
    oz, oy, ox, sz, sy, sx = g[0], g[1], g[2], g[3], g[4], g[5]
    for z in range(bs):
        for y in range(bs):
            dst = bb[(z * bs + y) * bs:(z * bs + y + 1) * bs]
            if z < sz and y < sy:
                src = b0[oz + z, oy + y, ox:ox + sx]
                for x in range(sx):
                    dst[x] = src[x]
                for x in range(sx, bs):
                    dst[x] = padbin
            else:
                for x in range(bs):
                    dst[x] = padbin
    lo, hi = bb[0], bb[0]
    for i in range(bb.size):
        lo = min(lo, bb[i])
        hi = max(hi, bb[i])
    return lo, hi


@njit(cache=True, nogil=True)
def _cell_table(bs, cl):
    """``256 *`` the cell of each voxel of a block (bs^3, z, y, x; cells of 2^cl voxels a side, z, y, x)."""
    e = bs >> cl
    t = np.empty(bs * bs * bs, np.uint32)
    for z in range(bs):
        for y in range(bs):
            for x in range(bs):
                t[(z * bs + y) * bs + x] = (((z >> cl) * e + (y >> cl)) * e + (x >> cl)) * 256
    return t


@njit(cache=True, nogil=True)
def _cells(bb, cells, rows, chist, out, pos, r0):
    """Bin histograms of the block's cells: entries appended at ``pos``, the cells' entry counts at rows
    ``r0 ..`` of ``cell_nnz``; returns the next ``pos``.

    ``cells`` = (:func:`_cell_table`, number of cells); every voxel counted in ``chist`` (cells * 256, zero)
    at ``cell * 256 + bin``, then each cell's bins ``rows`` = (lo, hi) (the block's range) read and reset.
    A uniform block (lo == hi) has one entry per cell.
    """
    cbin, ccnt, cell_nnz = out[3], out[4], out[5]
    table, nc = cells
    lo, hi = rows
    if lo == hi:
        for c in range(nc):
            cbin[pos] = lo
            ccnt[pos] = bb.size // nc
            cell_nnz[r0 + c] = 1
            pos += 1
        return pos
    for i in range(bb.size):
        chist[table[i] + np.uint32(bb[i])] += 1
    for c in range(nc):
        h = chist[c * 256 + lo:c * 256 + hi + 1]
        c0 = pos
        for i in range(h.size):
            if h[i]:
                cbin[pos] = lo + i
                ccnt[pos] = h[i]
                pos += 1
                h[i] = 0
        cell_nnz[r0 + c] = pos - c0
    return pos


@njit(cache=True, nogil=True)
def _passes_xy(lev, start, l, taps, bs, t1, t2):
    """The x then y passes of the reconstruction of one block's level-l samples: t2 (s, bs, bs) float32."""
    s = bs >> l
    i0, i1, w0, w1 = taps[0][l], taps[1][l], taps[2][l], taps[3][l]
    a = lev[start:start + s * s * s]
    for m in range(s * s):                                # x: (s, s, s) -> (s, s, bs)
        src = a[m * s:(m + 1) * s]
        dst = t1[m * bs:(m + 1) * bs]
        for x in range(bs):
            dst[x] = src[i0[x]] * w0[x] + src[i1[x]] * w1[x]
    for mz in range(s):                                   # y: (s, s, bs) -> (s, bs, bs)
        for y in range(bs):
            r0 = t1[(mz * s + i0[y]) * bs:(mz * s + i0[y] + 1) * bs]
            r1 = t1[(mz * s + i1[y]) * bs:(mz * s + i1[y] + 1) * bs]
            wy0, wy1 = w0[y], w1[y]
            dst = t2[(mz * bs + y) * bs:(mz * bs + y + 1) * bs]
            for x in range(bs):
                dst[x] = r0[x] * wy0 + r1[x] * wy1


@njit(cache=True, nogil=True)
def _codes_trilinear(bb, t2, taps, l, g, bs, k, fp, code):
    """The z pass of level l (trilinear, s > 1), its bins and the folded codes ``min * k + max`` with the
    level-0 bins, for the voxels of the block's inside rows (all x); a voxel on the diagonal gets one of
    the :func:`_sink` codes instead."""
    i0, i1, w0, w1 = taps[0][l], taps[1][l], taps[2][l], taps[3][l]
    vmin, scale, kmax = fp[0], fp[1], fp[2]
    k32, sink = np.int32(k), _sink(k)
    n = g[7] * bs
    for z in range(g[6]):
        ra = t2[i0[z] * bs * bs:i0[z] * bs * bs + n]
        rc = t2[i1[z] * bs * bs:i1[z] * bs * bs + n]
        wz0, wz1 = w0[z], w1[z]
        p = bb[z * bs * bs:z * bs * bs + n]
        out = code[z * bs * bs:z * bs * bs + n]
        for j in range(n):
            q = _fbin(ra[j] * wz0 + rc[j] * wz1, vmin, scale, kmax)
            c = min(p[j], q) * k32 + max(p[j], q)
            e = sink + np.int32(j & 7) * 64
            out[j] = np.uint32(e + (c - e) * np.int32(p[j] != q))      # a select, vectorized


@njit(cache=True, nogil=True)
def _codes_nearest(bb, lbin, start, l, g, bs, k, code):
    """As :func:`_codes_trilinear`, level l's samples repeated (nearest, or one sample)."""
    s = bs >> l
    k32, sink = np.int32(k), _sink(k)
    a = lbin[start:start + s * s * s]
    for z in range(g[6]):
        for y in range(g[7]):
            src = a[((z >> l) * s + (y >> l)) * s:((z >> l) * s + (y >> l) + 1) * s]
            p = bb[(z * bs + y) * bs:(z * bs + y + 1) * bs]
            out = code[(z * bs + y) * bs:(z * bs + y + 1) * bs]
            for x in range(bs):
                q = np.int32(src[x >> l])
                c = min(p[x], q) * k32 + max(p[x], q)
                e = sink + np.int32(x & 7) * 64
                out[x] = np.uint32(e + (c - e) * np.int32(p[x] != q))


@njit(cache=True, nogil=True)
def _sink(k):
    """The first of the 8 codes that count the diagonal's voxels (dropped): beyond the pair codes, 64 apart
    (one bitmap word each), so that runs of diagonal voxels do not wait on one counter."""
    return np.int32((k * k + 127) // 64 * 64)


@njit(cache=True, nogil=True)
def _level_range(lev, lbin, start, l, tri, bs, fp):
    """Bounds (lo, hi) of the bins that level l's reconstruction gives the block's voxels.

    Repeated samples: their bins' range. Trilinear: every reconstructed value lies within [lo - e, hi + e]
    of the samples' range, e <= 6.1 u max(|lo|, |hi|) + 2^-146 (three passes, each two products and a sum
    rounded to float32, u = 2^-24), and the float bins are monotone: the bins of both ends widened by
    2^-20 max(|lo|, |hi|) + 2^-140 bound them.
    """
    s = bs >> l
    if not tri or s == 1:
        a = lbin[start:start + s * s * s]
        blo, bhi = a[0], a[0]
        for i in range(a.size):
            blo = min(blo, a[i])
            bhi = max(bhi, a[i])
        return np.int32(blo), np.int32(bhi)
    a = lev[start:start + s * s * s]
    lo, hi = a[0], a[0]
    for i in range(a.size):
        lo = min(lo, a[i])
        hi = max(hi, a[i])
    m = max(abs(np.float64(lo)), abs(np.float64(hi))) * 2.0 ** -20 + 2.0 ** -140
    return _fbin(np.float64(lo) - m, fp[0], fp[1], fp[2]), _fbin(np.float64(hi) + m, fp[0], fp[1], fp[2])


@njit(cache=True, nogil=True)
def _count(code, g, bs, hist, seen, mark):
    """Count the codes of the block's inside voxels (the diagonal's in the sinks: reset by :func:`_emit`),
    each code's bit set in the bitmap ``seen`` if ``mark``."""
    one, six, low = np.uint64(1), np.uint64(6), np.uint64(63)
    full = g[6] == bs and g[7] == bs and g[8] == bs
    for z in range(1 if full else g[6]):
        for y in range(1 if full else g[7]):
            row = code if full else code[(z * bs + y) * bs:(z * bs + y) * bs + g[8]]
            if not mark:
                for x in range(row.size):
                    hist[row[x]] += 1
                continue
            for x in range(row.size):
                c = np.uint64(row[x])
                hist[c] += 1
                seen[c >> six] |= one << (c & low)


@njit(cache=True, nogil=True)
def _count_cells(out, cells, cl, l, lbin, start, k, hist, seen):
    """:func:`_count` of a level whose samples repeat over whole cells (l >= cl, nearest or one sample), for
    a block inside the volume: from its cells' histograms (``cells`` = (first entry, first cell row,
    cells per axis)), a count per (cell, bin) instead of per voxel."""
    cbin, ccnt, cell_nnz = out[3], out[4], out[5]
    pos, r0, e = cells
    sh = l - cl
    s = e >> sh
    one, low = np.uint64(1), np.uint64(63)
    for cz in range(e):
        for cy in range(e):
            for cx in range(e):
                q = np.int32(lbin[start + ((cz >> sh) * s + (cy >> sh)) * s + (cx >> sh)])
                for t in range(cell_nnz[r0 + (cz * e + cy) * e + cx]):
                    p = np.int32(cbin[pos])
                    if p != q:
                        c = np.uint64(min(p, q) * k + max(p, q))
                        hist[c] += ccnt[pos]
                        seen[c >> np.uint64(6)] |= one << (c & low)
                    pos += 1


@intrinsic
def _cttz(typingctx, x):
    """Trailing zero bits of an integer (LLVM's cttz)."""
    if not isinstance(x, types.Integer):
        return None

    def codegen(context, builder, sig, args):
        return builder.cttz(args[0], ir.Constant(ir.IntType(1), 0))
    return x(x), codegen


#: Bin ranges R below this are read densely by :func:`_emit` (R (R - 1) / 2 counts, no bitmap); wider ones
#: through the bitmap (one more read-modify-write per voxel, a word per 64 codes). On the 2-core VM, 256^3 CT
#: phantom (bin ranges ~10-40): 141 ms with 48 against 155 ms with the bitmap alone; the sample CT the same.
DENSE_ROWS = 48


@njit(cache=True, nogil=True)
def _emit(hist, seen, mark, k, rows, pair, cnt, pos):
    """The counted codes ``i * k + j`` with i < j (``rows`` = (lo, hi) bound i and j), in code order,
    appended at ``pos`` and reset with their counts; the sinks reset. Returns the next ``pos``.

    ``mark``: the set bits of the bitmap ``seen`` (a word read per 64 codes, a trailing-zero count per
    entry); else every count of rows lo .. hi.
    """
    lo, hi = rows
    one = np.uint64(1)
    sink = _sink(k)
    for u in range(8):
        hist[sink + u * 64] = 0
        seen[(sink >> 6) + u] = 0
    n = 0
    pv, cv = pair[pos:], cnt[pos:]                        # views: indices from 0 (no negative-index check)
    if not mark:
        for i in range(lo, hi):
            row = hist[i * k + i + 1:i * k + hi + 1]
            for j in range(row.size):
                if row[j]:
                    pv[n] = i * k + i + 1 + j
                    cv[n] = row[j]
                    n += 1
                    row[j] = 0
        return pos + n
    words = seen[(lo * (k + 1)) >> 6:((hi * (k + 1)) >> 6) + 1]
    base = np.uint64(((lo * (k + 1)) >> 6) * 64)
    for w in range(words.size):
        bits = words[w]
        if bits:
            words[w] = 0
            while bits:
                c = base + np.uint64(w * 64) + _cttz(bits)
                pv[n] = c
                cv[n] = hist[c]
                hist[c] = 0
                n += 1
                bits &= bits - one
    return pos + n


@njit(cache=True, nogil=True)
def _group(g0, g1, data, ip, fp, out, pstart, cstart):
    """Blocks g0 .. g1: pairs appended from ``pstart``, cells from ``cstart``; returns (pairs, cells) written
    and the next block: the first one that might not fit the outputs' room (g1 when all did)."""
    b0, geom, lev, lbin, loff, taps = data
    pair, cnt, row_nnz = out[0], out[1], out[2]
    bs, nl, cl, k, tri, padbin = ip[0], ip[1], ip[2], ip[3], ip[4] != 0, ip[5]
    nvox = bs * bs * bs
    e3 = (bs >> cl) ** 3
    bb = np.empty(nvox, np.int32)
    code = np.empty(nvox, np.uint32)
    hist = np.zeros(_sink(k) + 8 * 64, np.int32)
    seen = np.zeros((_sink(k) >> 6) + 8, np.uint64)
    chist = np.zeros(e3 * 256, np.int32)
    table = _cell_table(bs, cl)
    t1 = np.empty(max(1, (bs // 2) ** 2 * bs), np.float32)
    t2 = np.empty(max(1, (bs // 2) * bs * bs), np.float32)
    pp, cp = pstart, cstart
    for b in range(g0, g1):
        if pp + (nl - 1) * nvox > pair.size or cp + nvox > out[3].size:
            return pp - pstart, cp - cstart, b
        g = geom[b]
        bmin, bmax = _load_block(b0, g, bs, padbin, bb)
        cells = (cp, b * e3, bs >> cl)
        cp = _cells(bb, (table, e3), (bmin, bmax), chist, out, cp, b * e3)
        inside = g[6] == bs and g[7] == bs and g[8] == bs
        for l in range(1, nl):
            s = bs >> l
            start = loff[l] + b * s * s * s
            lo, hi = _level_range(lev, lbin, start, l, tri, bs, fp)
            if lo == hi == bmin == bmax:
                continue                                  # every pair on the diagonal: row_nnz stays 0
            rows = (min(lo, bmin), max(hi, bmax))
            mark = rows[1] - rows[0] >= DENSE_ROWS
            if tri and s > 1:
                _passes_xy(lev, start, l, taps, bs, t1, t2)
                _codes_trilinear(bb, t2, taps, l, g, bs, k, fp, code)
                _count(code, g, bs, hist, seen, mark)
            elif l >= cl and inside:
                _count_cells(out, cells, cl, l, lbin, start, k, hist, seen)
                mark = True
            else:
                _codes_nearest(bb, lbin, start, l, g, bs, k, code)
                _count(code, g, bs, hist, seen, mark)
            p0 = pp
            pp = _emit(hist, seen, mark, k, rows, pair, cnt, pp)
            row_nnz[b * nl + l] = pp - p0
    return pp - pstart, cp - cstart, g1


@njit(cache=True, nogil=True)
def _compact(src, dst, starts, sizes, offsets, g):
    a = src[starts[g]:starts[g] + sizes[g]]
    d = dst[offsets[g]:offsets[g] + sizes[g]]
    for i in range(a.size):
        d[i] = a[i]


def _outputs(n, ip, share: int = 1):
    """Uninitialised outputs of :func:`_group` for ``n`` blocks: room for ``1 / share`` of the most entries."""
    bs, nl, cl = ip[0], ip[1], ip[2]
    nvox = bs ** 3
    e3 = (bs >> cl) ** 3
    count = np.uint16 if nvox < 1 << 16 else np.uint32       # statistics.count_dtype
    pairs, cells = max((nl - 1) * nvox, n * (nl - 1) * nvox // share), max(nvox, n * nvox // share)
    return (np.empty(pairs, np.uint16), np.empty(pairs, count), np.zeros(n * nl, np.int64),
            np.empty(cells, np.uint8), np.empty(cells, np.uint16), np.zeros(n * e3, np.int64))


def _grown(a, used: int, need: int):
    """``a`` with room for ``need`` entries (its first ``used`` kept): itself, or a copy twice as large."""
    if need <= a.size:
        return a
    b = np.empty(max(need, 2 * a.size), a.dtype)
    b[:used] = a[:used]
    return b


def _trimmed(a, used: int):
    """The first ``used`` entries of ``a``: a view, or a copy where most of ``a`` is spare room."""
    return a[:used] if 2 * used >= a.size else a[:used].copy()


@njit(cache=True, nogil=True)
def _run_serial(data, ip, fp, out, start):
    """:func:`_group` of blocks ``start[0] ..`` from entries ``start[1]`` (pairs) and ``start[2]`` (cells) on."""
    return _group(start[0], data[1].shape[0], data, ip, fp, out, start[1], start[2])


@njit(cache=True, nogil=True, parallel=True)
def _run_parallel(data, ip, fp, out, groups):
    """prange over the groups (block ranges ``groups[g] .. groups[g + 1]``); then each group's pairs and
    cells are moved down to close the gaps."""
    bs, nl = ip[0], ip[1]
    nvox = bs * bs * bs
    ng = groups.size - 1
    npairs = np.zeros(ng, np.int64)
    ncells = np.zeros(ng, np.int64)
    pstart = groups * ((nl - 1) * nvox)
    cstart = groups * nvox
    # a parfor takes arrays, not tuples of them: unpacked here, packed again inside
    b0, geom, lev, lbin, loff, taps = data
    i0, i1, w0, w1 = taps
    pair, cnt, row_nnz, cbin, ccnt, cell_nnz = out
    for g in prange(ng):
        npairs[g], ncells[g], _ = _group(groups[g], groups[g + 1], (b0, geom, lev, lbin, loff, (i0, i1, w0, w1)),
                                         ip, fp, (pair, cnt, row_nnz, cbin, ccnt, cell_nnz), pstart[g], cstart[g])
    poff = np.zeros(ng + 1, np.int64)
    coff = np.zeros(ng + 1, np.int64)
    poff[1:] = np.cumsum(npairs)
    coff[1:] = np.cumsum(ncells)
    rpair = np.empty(poff[ng], np.uint16)
    rcnt = np.empty_like(cnt[:poff[ng]])
    rcbin = np.empty(coff[ng], np.uint8)
    rccnt = np.empty(coff[ng], np.uint16)
    for g in prange(ng):
        _compact(pair, rpair, pstart, npairs, poff, g)
        _compact(cnt, rcnt, pstart, npairs, poff, g)
        _compact(cbin, rcbin, cstart, ncells, coff, g)
        _compact(ccnt, rccnt, cstart, ncells, coff, g)
    return rpair, rcnt, row_nnz, rcbin, rccnt, cell_nnz


def stats_rows(data, ip, fp, parallel: bool = False):
    """The statistics of the blocks ``data`` describes (see the comment above :func:`_load_block`).

    Returns ``(pair uint16, count (count_dtype), row_nnz (n * nl) int64, cell_bin uint8, cell_count uint16,
    cell_nnz (n * e^3) int64)``: entries in block, level (cell), pair-code (bin) order; the per-row
    entry counts (level-0 rows 0).
    """
    n = data[1].shape[0]
    ip = np.asarray(ip, np.int64)
    fp = np.asarray(fp, np.float64)
    if parallel and n > 0:
        ng = min(n, 8 * num_threads())
        groups = np.linspace(0, n, ng + 1).astype(np.int64)
        with PARALLEL_LOCK:
            return _run_parallel(data, ip, fp, _outputs(n, ip), groups)
    # serial: room for an eighth of the most entries, grown (and the kernel resumed) when a block may not fit
    out = list(_outputs(n, ip, share=8))
    worst_pairs, worst_cells = (int(ip[1]) - 1) * int(ip[0]) ** 3, int(ip[0]) ** 3
    b = pp = cp = 0
    while True:
        dp, dc, b = _run_serial(data, ip, fp, tuple(out), (b, pp, cp))
        pp, cp = pp + dp, cp + dc
        if b >= n:
            break
        out[0], out[1] = _grown(out[0], pp, pp + worst_pairs), _grown(out[1], pp, pp + worst_pairs)
        out[3], out[4] = _grown(out[3], cp, cp + worst_cells), _grown(out[4], cp, cp + worst_cells)
    return (_trimmed(out[0], pp), _trimmed(out[1], pp), out[2], _trimmed(out[3], cp), _trimmed(out[4], cp), out[5])


def max_blocks(block_size: int, n_levels: int) -> int:
    """Most blocks of one :func:`stats_rows` call (its worst-case output regions within :data:`_MAX_SLAB`)."""
    return max(1, _MAX_SLAB // ((n_levels - 1) * block_size ** 3))
