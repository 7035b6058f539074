"""The TF-independent pre-processing of a volume per chunk on a Dask array (out of core).

Owns the per-chunk build (:func:`build_pyramid_chunked`) and the in-memory collector of its results
(:class:`ChunkCollector`); the Dask plumbing is :mod:`.dask_runner`'s.

:func:`build_pyramid_chunked` gives the same :class:`~mrviewer.preprocess.blocking.BlockPyramid`
as :func:`~mrviewer.preprocess.blocking.build_pyramid` followed by
:func:`~mrviewer.preprocess.pipeline.add_distortion_stats`, bit for bit, for a volume that does not
fit in memory: a ``numpy.memmap``, a ``zarr.Array`` or any [z, y, x] array-like.

1. The source becomes a ``dask.array`` with block-aligned chunks of ``chunk_blocks`` blocks per axis
   (:func:`mrviewer.preprocess.dask_runner.as_dask`; the source's own chunks may be small and unaligned).
2. One pass over the chunks gives the volume's range: its minimum is the pad value of edge blocks
   (:func:`~mrviewer.preprocess.blocking.pad_value_for`), min and max bound the histograms' bins.
3. One task per chunk (:func:`process_chunk`) cuts the chunk into its blocks
   (:func:`~mrviewer.preprocess.blocking.region_blocks`, padded as ``build_pyramid`` pads) and runs the
   in-memory per-block pieces on them: :func:`~mrviewer.preprocess.blocking.process_blocks` (levels
   1..L, bmin, bmax, bmean, bit-packed binary histograms) and
   :func:`~mrviewer.preprocess.lod.statistics.block_stats_rows` (joint and cell histograms). A block's
   results depend on its own samples only, so no chunking can change them.
4. A :class:`ChunkResult` holds its blocks' ids (ascending; a box of the block grid) and their results
   in that order. :class:`ChunkCollector` copies the dense arrays into preallocated outputs by block
   box and appends the sparse statistics in block order, one band of chunks (those sharing a z index:
   a contiguous range of block ids) as soon as the band is complete; a chunk's statistics wait until
   then and are dropped once appended, so every entry is held once (plus the band being appended).
   :class:`mrviewer.preprocess.brick_store.BrickCollector` (``collector=``) writes them into a Zarr brick
   store on disk instead, band by band, for results larger than memory.

Schedulers and progress: :mod:`mrviewer.preprocess.dask_runner`. By default each row of chunks along x (up to
:data:`ROW_TASK_BYTES`) is read and computed as one task on a local thread pool without Dask's graph
(:func:`~mrviewer.preprocess.dask_runner.run_boxes`; 1024^3 OME-Zarr on 2 cores: 31.5 -> 20.4 s with the statistics,
17.0 -> 7.6 s without, against Dask's graph; reading a row of chunks in one call, 23.6 -> 19.9 s and 9.1 -> 7.5 s;
computing it as one task, the statistics in memory 15.0 -> 13.4 s, the pyramid 8.1-10.0 -> 7.0 s); the "sync"
scheduler, a Dask array source and dask.distributed run the same per-chunk function through Dask's graph, a task
per chunk.

Memory: a few chunks per worker (a 64^3 int16 chunk is 512 KiB, its statistics' temporaries a few
tens of MB: :data:`STATS_BLOCKS`), plus the outputs, plus one band's statistics while it is appended
and up to a quarter of the statistics as the appended arrays' spare capacity.
"""
from __future__ import annotations

from dataclasses import dataclass
import itertools
import threading

import numpy as np

from .blocking import (BlockPyramid, block_grid, block_outputs, check_block_size, level_dtype, pad_value_for,
                       process_blocks, region_blocks)
from .lod.statistics import (DEFAULT_BINS, DistortionStats, block_stats_rows, cell_level_for, count_dtype,
                             stats_bins, window_range)
from .dask_runner import SCHEDULER_ENV, as_dask, chunk_boxes, chunk_tasks, dask_scheduler, run_boxes, run_chunks

__all__ = ["build_pyramid_chunked", "process_chunk", "ChunkSpec", "ChunkResult", "ChunkCollector", "SCHEDULER_ENV",
           "append_band", "block_rows", "TASK_EDGE"]

#: Default task edge in voxels (a multiple of the block size). 128^3 tasks read a store of 64^3 chunks faster
#: (512^3 phantom from OME-Zarr, threaded, 2-core VM, warm: 64^3 tasks 2.95 s, 128^3 2.04 s; dask's read alone
#: 1.23 s against 0.52 s), but a band of pending statistics is then twice as wide: the out-of-core preprocess of
#: a 512^3 array peaked at 317-324 MB instead of under 306 (tests/test_out_of_core.py), and at 2048^3 a band is
#: 1/16 of the statistics instead of 1/32. The memory bound wins; ``chunk_blocks`` chooses otherwise.
TASK_EDGE = 64
#: Most bytes of level-0 data in one local task (:func:`build_pyramid_chunked` without Dask's graph): the chunks of a
#: row along x, up to this, are one task and one result, so that the Python around each kernel call, and the
#: collector's work per result (~0.45 ms), is paid per row rather than per chunk.
ROW_TASK_BYTES = 16 << 20
#: Blocks per statistics call inside a task (any grouping gives the same rows). On the 256^3 CT phantom (sync
#: scheduler, tracemalloc peak incl. 23 MiB of outputs, VM) 16 blocks: 2.28 s, 33 MiB; 64: 2.02 s, 46 MiB; threaded
#: on the 512^3 phantom from OME-Zarr, 16: 12.6 s, 64: 9.7 s (fewer, larger numpy calls hold the GIL less). With a
#: row of chunks a task (the compiled kernels), the 1024^3 store's statistics build in memory: 64: 14.1-15.5 s,
#: 512: 12.4 s (2-core VM).
STATS_BLOCKS = 512


@dataclass(frozen=True)
class ChunkSpec:
    """What every chunk task needs: the volume's geometry, its range and the statistics' parameters."""

    block_size: int
    grid: tuple[int, int, int]
    shape: tuple[int, int, int]
    chunk_blocks: int
    vmin: float
    vmax: float
    pad_value: float
    #: (k, bins' vmin, bins' vmax, reconstruction), or None without statistics.
    stats: tuple | None = None

    @property
    def n_levels(self) -> int:
        return int(np.log2(self.block_size)) + 1

    @property
    def cells_per_block(self) -> int:
        return (self.block_size >> cell_level_for(self.block_size)) ** 3


@dataclass
class ChunkResult:
    """The results of one chunk's blocks, in the order of ``ids`` (ascending global block ids).

    The blocks are the box ``origin`` (bz, by, bx) + ``blocks_shape`` of the block grid, so ``ids`` are
    ``blocks_shape[0] * blocks_shape[1]`` runs of ``blocks_shape[2]`` consecutive ids.
    ``levels``, ``bmin``, ``bmax``, ``bmean``, ``hist``: as :class:`BlockPyramid`'s rows ``ids``.
    Statistics (None without): ``row_nnz`` (n * n_levels,) the joint-histogram entries of each
    (block, level) row ``ids[i] * n_levels + l``, followed in ``pair``/``count`` row by row;
    ``cell_nnz`` (n * cells_per_block,) and ``cell_bin``/``cell_count`` likewise for the cells.
    """

    index: tuple[int, int, int]
    origin: tuple[int, int, int]
    blocks_shape: tuple[int, int, int]
    ids: np.ndarray
    levels: dict
    bmin: np.ndarray
    bmax: np.ndarray
    bmean: np.ndarray
    hist: np.ndarray
    row_nnz: np.ndarray | None = None
    pair: np.ndarray | None = None
    count: np.ndarray | None = None
    cell_nnz: np.ndarray | None = None
    cell_bin: np.ndarray | None = None
    cell_count: np.ndarray | None = None


def chunk_block_ids(index, region_shape, spec: ChunkSpec) -> np.ndarray:
    """Global ids (ascending) of the blocks of chunk ``index`` (chunk grid z, y, x) of shape ``region_shape``."""
    cg = block_grid(region_shape, spec.block_size)
    o = [int(i) * spec.chunk_blocks for i in index]
    nbz, nby, nbx = spec.grid
    b = (((o[0] + np.arange(cg[0]))[:, None, None] * nby + (o[1] + np.arange(cg[1]))[None, :, None]) * nbx
         + (o[2] + np.arange(cg[2]))[None, None, :])
    return b.ravel().astype(np.int64)


def block_rows(ids: np.ndarray, per_block: int) -> np.ndarray:
    """The rows ``id * per_block + r`` (r < per_block) of blocks ``ids``, ascending with ``ids``."""
    return (ids[:, None] * per_block + np.arange(per_block)).ravel()


def _row_counts(entry_rows: np.ndarray, ids: np.ndarray, per_block: int) -> np.ndarray:
    """Entries per row of blocks ``ids``, from the sorted rows of the entries."""
    rows = block_rows(ids, per_block)        # every entry's row is one of these (both ascending): search the few
    return (np.searchsorted(entry_rows, rows, "right") - np.searchsorted(entry_rows, rows, "left")).astype(np.int32)


def process_chunk(region, index, spec: ChunkSpec) -> ChunkResult:
    """The pyramid, block meta-data and (with ``spec.stats``) LOD statistics of one block-aligned chunk."""
    region = np.asarray(region)
    bs, nl = spec.block_size, spec.n_levels
    ids = chunk_block_ids(index, region.shape, spec)
    blocks = region_blocks(region, bs, spec.pad_value)
    out = block_outputs(ids.size, region.dtype, bs)
    process_blocks(blocks, spec.vmin, spec.vmax, nl, out)
    res = ChunkResult(index=tuple(int(i) for i in index), origin=tuple(int(i) * spec.chunk_blocks for i in index),
                      blocks_shape=block_grid(region.shape, bs), ids=ids, levels=out["levels"], bmin=out["bmin"],
                      bmax=out["bmax"], bmean=out["bmean"], hist=out["hist"])
    if spec.stats is None:
        return res
    k, lo, hi, reconstruction = spec.stats
    parts = []
    for c0 in range(0, ids.size, STATS_BLOCKS):
        c1 = min(c0 + STATS_BLOCKS, ids.size)
        levels = {level: a[c0:c1] for level, a in out["levels"].items()}
        parts.append(block_stats_rows(blocks[c0:c1].reshape(c1 - c0, -1), levels, ids[c0:c1], spec.shape, bs,
                                      lo, hi, k, reconstruction))
    cat = [np.concatenate([p[i] for p in parts]) for i in range(6)]
    res.row_nnz = _row_counts(cat[0], ids, nl)
    res.pair, res.count = cat[1], cat[2].astype(count_dtype(bs))
    res.cell_nnz = _row_counts(cat[3], ids, spec.cells_per_block)
    res.cell_bin, res.cell_count = cat[4], cat[5].astype(np.uint16)
    return res


def chunk_range(region) -> tuple[float, float]:
    """(min, max) of one chunk, as the volume's dtype gives them."""
    region = np.asarray(region)
    return region.min(), region.max()


class _Growable:
    """A 1-D array appended to in place (``ndarray.resize``: realloc, no second copy held)."""

    def __init__(self, dtype):
        self.buf = np.zeros(0, dtype)
        self.n = 0

    def reserve(self, m: int) -> np.ndarray:
        """The next ``m`` elements (a view; valid until the next call); they count as filled."""
        need = self.n + m
        if need > self.buf.size:
            self.buf.resize(max(need, self.buf.size + self.buf.size // 4), refcheck=False)
        view = self.buf[self.n:need]
        self.n = need
        return view

    def take(self) -> np.ndarray:
        self.buf.resize(self.n, refcheck=False)
        return self.buf


def append_band(target: list, nnz: np.ndarray, r0: int, parts: list) -> None:
    """Append the entries of the band's rows ``r0 .. r0 + nnz.size`` (per-row counts ``nnz``) in row order.

    ``parts``: (rows of the part's blocks, their counts, [arrays, one per ``target`` _Growable]).
    """
    start = np.zeros(nnz.size, np.int64)
    np.cumsum(nnz[:-1], out=start[1:])
    views = [g.reserve(int(nnz.sum())) for g in target]
    for rows, counts, arrays in parts:
        own = np.zeros(counts.size, np.int64)
        np.cumsum(counts[:-1], out=own[1:])
        dest = np.repeat(start[rows - r0] - own, counts) + np.arange(int(counts.sum()))
        for v, a in zip(views, arrays):
            v[dest] = a


class ChunkCollector:
    """Stores each :class:`ChunkResult` into the whole volume's outputs in memory (thread-safe ``add``).

    The dense outputs are copied by block box as each chunk comes (:meth:`_store_dense`), the sparse
    statistics appended one band of chunks at a time in band order (:meth:`_flush`); :meth:`result`
    gives the :class:`BlockPyramid`. :class:`mrviewer.preprocess.brick_store.BrickCollector` overrides
    :meth:`_allocate`, :meth:`_store_dense`, :meth:`_flush` and :meth:`result` to stream into a Zarr
    brick store instead; the band bookkeeping here is shared.
    """

    def __init__(self, spec: ChunkSpec, dtype, chunk_grid: tuple[int, int, int]):
        self.spec, self.dtype, self.chunk_grid = spec, np.dtype(dtype), chunk_grid
        self.n_blocks = nb = int(np.prod(spec.grid))
        self.lock = threading.Lock()
        self.done = 0
        self.pending: dict[int, list] = {}
        self.next_band = 0
        if spec.stats is not None:
            nl, nc = spec.n_levels, spec.cells_per_block
            self.row_nnz = np.zeros(nb * nl + 1, np.int64)      # shifted by one: cumsum -> indptr
            self.cell_nnz = np.zeros(nb * nc + 1, np.int64)
        self._allocate()

    def _allocate(self) -> None:
        """The outputs: every block's dense arrays, growable sparse statistics."""
        self.out = block_outputs(self.n_blocks, self.dtype, self.spec.block_size)
        if self.spec.stats is not None:
            self.pairs = [_Growable(np.uint16), _Growable(count_dtype(self.spec.block_size))]
            self.cells = [_Growable(np.uint8), _Growable(np.uint16)]

    def add(self, res: ChunkResult) -> None:
        with self.lock:
            self._store_dense(res)
            self.done += 1
            ids = res.ids
            if self.spec.stats is None:
                part = (ids,)
            else:
                self.row_nnz[1 + block_rows(ids, self.spec.n_levels)] = res.row_nnz
                self.cell_nnz[1 + block_rows(ids, self.spec.cells_per_block)] = res.cell_nnz
                part = (ids, (res.row_nnz, (res.pair, res.count)), (res.cell_nnz, (res.cell_bin, res.cell_count)))
            self.pending.setdefault(res.index[0], []).append(part)
            band = self.chunk_grid[1] * self.chunk_grid[2]
            while len(self.pending.get(self.next_band, ())) == band:
                self._flush(self.pending.pop(self.next_band))
                self.next_band += 1

    @staticmethod
    def dense_parts(res: ChunkResult) -> list:
        """(output name, level or None, the chunk's array) of every dense per-block output."""
        return [(n, None, getattr(res, n)) for n in ("bmin", "bmax", "bmean", "hist")] + \
            [("levels", lv, a) for lv, a in res.levels.items()]

    def _store_dense(self, res: ChunkResult) -> None:
        box = tuple(slice(o, o + n) for o, n in zip(res.origin, res.blocks_shape))
        for name, lv, a in self.dense_parts(res):
            target = self.out[name] if lv is None else self.out[name][lv]
            self._grid(target)[box] = a.reshape(res.blocks_shape + a.shape[1:])   # a strided box copy

    def _grid(self, a: np.ndarray) -> np.ndarray:
        """A per-block output (n_blocks, ...) as a view (nbz, nby, nbx, ...)."""
        return a.reshape(tuple(self.spec.grid) + a.shape[1:])

    def band_range(self, band: int) -> tuple[int, int]:
        """The block ids [b0, b1) of chunk band ``band`` (the chunks of z index ``band``)."""
        nbz, nby, nbx = self.spec.grid
        cb = self.spec.chunk_blocks
        return band * cb * nby * nbx, min((band + 1) * cb, nbz) * nby * nbx

    def _flush(self, parts: list) -> None:
        """Append one complete band of chunks (a contiguous range of block ids) to the sparse outputs."""
        if self.spec.stats is None:
            return
        b0, b1 = self.band_range(self.next_band)
        for target, per, nnz, i in ((self.pairs, self.spec.n_levels, self.row_nnz, 1),
                                    (self.cells, self.spec.cells_per_block, self.cell_nnz, 2)):
            append_band(target, nnz[1 + b0 * per:1 + b1 * per], b0 * per,
                        [(block_rows(p[0], per),) + p[i] for p in parts])

    def _check_complete(self) -> None:
        if self.next_band != self.chunk_grid[0] or self.pending:
            raise RuntimeError(f"{self.chunk_grid[0] - self.next_band} chunk bands missing")

    def _stats_fields(self) -> dict:
        """The :class:`DistortionStats` fields other than the sparse arrays and bmin/bmax."""
        spec = self.spec
        k, lo, hi, reconstruction = spec.stats
        return dict(n_bins=k, value_range=(lo, hi), data_range=(spec.vmin, spec.vmax),
                    integer=bool(np.issubdtype(self.dtype, np.integer)), reconstruction=reconstruction,
                    block_size=spec.block_size, n_blocks=self.n_blocks, n_levels=spec.n_levels,
                    cell_level=cell_level_for(spec.block_size))

    def stats(self, integer: bool | None = None) -> DistortionStats:
        """The assembled :class:`DistortionStats` (every band appended)."""
        self._check_complete()
        fields = self._stats_fields()
        if integer is not None:
            fields["integer"] = bool(integer)
        indptr, cell_indptr = np.cumsum(self.row_nnz), np.cumsum(self.cell_nnz)
        pair, count = (g.take() for g in self.pairs)
        cell_bin, cell_count = (g.take() for g in self.cells)
        return DistortionStats(**fields, indptr=indptr, pair=pair, count=count, bmin=self.out["bmin"],
                               bmax=self.out["bmax"], cell_indptr=cell_indptr, cell_bin=cell_bin,
                               cell_count=cell_count)

    def pyramid_fields(self) -> dict:
        """The :class:`BlockPyramid` fields other than the per-block arrays."""
        spec = self.spec
        return dict(block_size=spec.block_size, grid=spec.grid, shape=spec.shape, dtype=level_dtype(self.dtype),
                    pad_value=float(spec.pad_value), value_range=(spec.vmin, spec.vmax))

    def result(self) -> BlockPyramid:
        """The whole volume's :class:`BlockPyramid` (with ``distortion_stats`` when built), in memory."""
        self._check_complete()
        out = self.out
        pyr = BlockPyramid(**self.pyramid_fields(), levels=out["levels"], bmin=out["bmin"], bmax=out["bmax"],
                           bmean=out["bmean"], hist=out["hist"])
        if self.spec.stats is not None:
            pyr.distortion_stats = self.stats()
        return pyr


def build_pyramid_chunked(voxels, block_size: int = 16, *, stats: bool = True, scheduler=None, progress: bool = True,
                          modality: str = "OT", value_range=None, chunk_blocks: int | None = None, collector=None):
    """:func:`~mrviewer.preprocess.blocking.build_pyramid` (+ the LOD statistics) per chunk on a Dask array.

    Parameters
    ----------
    voxels : array-like [z, y, x]
        numpy array, ``numpy.memmap``, ``zarr.Array``, dask array, or anything ``dask.array.from_array`` reads.
    block_size : int
        Block edge in voxels (power of two, default 16).
    stats : bool
        Also build ``distortion_stats`` as :func:`~mrviewer.preprocess.pipeline.add_distortion_stats`
        does (:data:`~mrviewer.preprocess.lod.statistics.DEFAULT_BINS` bins over
        :func:`~mrviewer.preprocess.lod.statistics.window_range` of ``modality``, trilinear reconstruction).
    scheduler : None, str or dask.distributed.Client
        See :func:`mrviewer.preprocess.dask_runner.dask_scheduler` (default ``$MRVIEWER_DASK_SCHEDULER``,
        else the threaded scheduler).
    progress : bool
        tqdm bars on stderr (off when stderr is not a terminal).
    value_range : (min, max), optional
        The volume's exact minimum and maximum when known (e.g. ``Volume.value_range``): saves the
        range pass. A wrong range gives a wrong pyramid.
    chunk_blocks : int, optional
        Chunk edge in blocks (default :data:`TASK_EDGE` voxels: 4 blocks of 16).
    collector : callable, optional
        ``collector(spec, dtype, chunk_grid)`` -> the object that stores the chunks' results (``add``) and
        gives the return value (``result()``); default :class:`ChunkCollector` (in memory). E.g.
        ``functools.partial(mrviewer.preprocess.brick_store.BrickCollector, folder, key)`` streams them
        into a Zarr brick store.

    Returns
    -------
    BlockPyramid
        Equal array by array (values and dtypes) to ``build_pyramid(np.asarray(voxels), block_size)``
        with ``add_distortion_stats``, whatever the source's chunking (or what ``collector``'s ``result``
        gives).
    """
    bs = check_block_size(block_size)
    if len(getattr(voxels, "shape", ())) != 3:
        raise ValueError("voxels must be a 3-D array [z, y, x]")
    cb = max(1, TASK_EDGE // bs) if chunk_blocks is None else int(chunk_blocks)
    if cb < 1:
        raise ValueError(f"chunk_blocks must be >= 1, got {chunk_blocks}")
    shape = tuple(int(n) for n in voxels.shape)
    dtype = np.dtype(voxels.dtype)
    grid = block_grid(shape, bs)
    edge = cb * bs
    chunk_grid = tuple(-(-n // edge) for n in shape)
    index = list(itertools.product(*(range(n) for n in chunk_grid)))
    with dask_scheduler(scheduler) as (client, local):
        if client is None and local == "threads" and not _is_dask(voxels):
            # no Dask graph: each row of chunks (up to ROW_TASK_BYTES) read and computed on a thread as one task
            # (dask_runner.run_boxes); a task's index is its first chunk's
            m = max(1, min(chunk_grid[2], ROW_TASK_BYTES // (edge ** 3 * dtype.itemsize)))
            boxes = chunk_boxes(shape, (edge, edge, edge * m))
            chunk_grid = (chunk_grid[0], chunk_grid[1], -(-chunk_grid[2] // m))
            index = [(z, y, x * m) for z, y, x in itertools.product(*(range(n) for n in chunk_grid))]

            def run(fn, consume, desc, *extra):          # fn(region, index, *extra) per chunk
                run_boxes(voxels, boxes, lambda region, i: fn(region, i, *extra), index, consume, desc, progress)
        else:
            regions = as_dask(voxels, edge).to_delayed().ravel().tolist()

            def run(fn, consume, desc, *extra):
                run_chunks(chunk_tasks(fn, regions, index, *extra), consume, client, local, desc, progress)
        if value_range is None:
            ranges = []
            run(_chunk_range, ranges.append, "value range")
            vmin, vmax = float(min(r[0] for r in ranges)), float(max(r[1] for r in ranges))
        else:
            vmin, vmax = float(value_range[0]), float(value_range[1])
        st = None
        if stats:
            k, (lo, hi), _ = stats_bins(DEFAULT_BINS, "trilinear", (vmin, vmax), window_range((vmin, vmax), modality))
            st = (k, lo, hi, "trilinear")
        spec = ChunkSpec(block_size=bs, grid=grid, shape=shape, chunk_blocks=cb, vmin=vmin, vmax=vmax,
                         pad_value=pad_value_for(dtype, vmin), stats=st)
        sink = (ChunkCollector if collector is None else collector)(spec, dtype, chunk_grid)
        run(process_chunk, sink.add, "blocks + statistics" if stats else "blocks", spec)
    return sink.result()


def _is_dask(voxels) -> bool:
    import dask.array as da
    return isinstance(voxels, da.Array)


def _chunk_range(region, index):
    return chunk_range(region)

