"""The pre-processing pipeline end to end: Volume + TF + budget -> pyramid, LOD, atlas.

Owns :class:`Preprocessed` (pyramid, atlas, LOD report, timings, cache status), the run end to end
(:func:`preprocess`) and the re-pack policy after a change (:func:`update`); the state between changes is
:class:`mrviewer.preprocess.lod_state.LodState`'s.

The lossless case: when every visible block fits the budget (and the 3-D texture limit) at level 0,
nothing is lowered, whatever the strategy, and the LOD statistics are not built (the strategy had
nothing to decide; the report says ``lossless``). Only a volume that does not fit gets them.

Thesis Table 5.1 timings are measured here: ``metadata`` (blocking, pyramid, block
statistics, histograms, or the cache load), ``pack`` (LOD selection and packing).

Cache outcome (:attr:`Preprocessed.cache_status`): ``"hit"`` (loaded), ``"written"`` (built and
stored), ``"off"`` (``use_cache=False`` or a pyramid passed in) or ``"not written: <reason>"``
(built, but storing failed: the pre-processing itself succeeded).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
import sys
import time

import numpy as np

from . import cache as _cache
from .blocking import BlockPyramid, build_pyramid
from .lod import LodReport
from .lod.strategy import select_levels
from .packing import Atlas, pack, repack
from .request import PreprocessRequest


@dataclass
class Preprocessed:
    pyramid: BlockPyramid
    atlas: Atlas
    report: LodReport
    timings: dict = field(default_factory=dict)
    cache_hit: bool = False
    cache_path: str | None = None
    #: "hit", "written", "off" or "not written: <reason>" (see the module docstring).
    cache_status: str = "off"

    @property
    def cache_written(self) -> bool:
        """True when this run stored a new cache entry."""
        return self.cache_status == "written"


def bytes_per_voxel(dtype) -> int:
    """Atlas texel size: 8-bit data keeps 8-bit texels, everything else 16-bit normalized."""
    return 1 if np.dtype(dtype).itemsize == 1 and np.issubdtype(dtype, np.integer) else 2


def load_or_build_pyramid(volume, block_size: int = 16, *, use_cache: bool = True, progress: bool = True,
                          distortion: bool = True):
    """The volume's BlockPyramid from the fingerprint cache, or built (and cached). Returns (pyramid, hit, path)."""
    pyr, status, path = load_or_build_pyramid_status(volume, block_size, use_cache=use_cache, progress=progress,
                                                     distortion=distortion)
    return pyr, status == "hit", path


def add_distortion_stats(volume, pyramid: BlockPyramid) -> BlockPyramid:
    """Build the pyramid's TF-independent distortion statistics
    (:func:`mrviewer.preprocess.lod.statistics.distortion_stats`, trilinear, bins over
    :func:`~mrviewer.preprocess.lod.statistics.default_value_range`) and keep them on it."""
    from .lod.statistics import default_value_range, distortion_stats
    pyramid.distortion_stats = distortion_stats(volume.voxels, pyramid,
                                                value_range=default_value_range(pyramid, volume.modality))
    return pyramid


def load_or_build_pyramid_status(volume, block_size: int = 16, *, use_cache: bool = True, progress: bool = True,
                                 distortion=True):
    """Like :func:`load_or_build_pyramid`, returning (pyramid, cache_status, path); path None unless stored.

    With ``distortion`` (default) the pyramid carries ``distortion_stats``
    (:func:`mrviewer.preprocess.lod.statistics.distortion_stats`, trilinear,
    :data:`~mrviewer.preprocess.lod.statistics.DEFAULT_BINS` bins over
    :func:`~mrviewer.preprocess.lod.statistics.default_value_range`), built with it and stored in
    the same cache entry; a cached entry without them gets them added and is written again
    (status "written"). ``distortion`` may also be a function of the pyramid (its levels, block
    ranges and histograms) that says whether the statistics are needed: the pre-processing asks
    whether the visible blocks fit the budget at level 0 before it pays for them. A volume read
    lazily builds them in its one chunked pass whenever they may be needed.

    A failed write is reported on stderr and in the status, never raised; a bad
    ``$MRVIEWER_CACHE_MAX_GB`` raises InputError before any work.

    A volume of more than :func:`~mrviewer.preprocess.brick_cache.brick_store_bytes` bytes (1 GiB,
    ``$MRVIEWER_BRICK_STORE_BYTES``) goes to a Zarr brick store, its cache entry, instead
    (:func:`mrviewer.preprocess.brick_cache.load_or_build_store`): the pyramid's levels, histograms and
    statistics stay on disk, read lazily.
    """
    from .brick_cache import brick_store_bytes, load_or_build_store
    wants = distortion if callable(distortion) else (lambda _pyramid: bool(distortion))
    maybe = callable(distortion) or bool(distortion)          # what a lazy volume's one pass must build
    if volume.nbytes > brick_store_bytes():
        return load_or_build_store(volume, block_size, use_cache=use_cache, progress=progress, distortion=maybe)
    key = None
    pyr = None
    if use_cache:
        _cache.max_bytes()  # a bad limit fails now, not after the build
        key = _cache.fingerprint(volume.voxels, volume.spacing, volume.affine, block_size)
        pyr = _cache.load(key, shape=volume.voxels.shape, dtype=volume.voxels.dtype, block_size=block_size)
        if pyr is not None and (pyr.distortion_stats is not None or not wants(pyr)):
            return pyr, "hit", str(_cache.entry_path(key))
    if pyr is not None and pyr.distortion_stats is None and not volume.in_memory:
        pyr = None      # a lazy volume's statistics come with its chunked build, not from reading it whole
    if pyr is None and not volume.in_memory:
        # A memory map or a chunked store: per chunk on Dask (preprocess/chunked.py), with the
        # statistics in the same pass; the scheduler from $MRVIEWER_DASK_SCHEDULER (--scheduler).
        from .chunked import build_pyramid_chunked
        pyr = build_pyramid_chunked(volume.voxels, block_size, stats=maybe, modality=volume.modality,
                                    value_range=volume.value_range, progress=progress)
    elif pyr is None:
        from tqdm import tqdm
        nbz = -(-volume.voxels.shape[0] // block_size)
        with tqdm(total=nbz, desc="blocking + pyramid", unit="block row", file=sys.stderr,
                  disable=None if progress else True, leave=False) as bar:
            pyr = build_pyramid(volume.voxels, block_size, progress=bar.update)
    if pyr.distortion_stats is None and wants(pyr):
        add_distortion_stats(volume, pyr)
    if not use_cache:
        return pyr, "off", None
    try:
        return pyr, "written", str(_cache.save(pyr, key))
    except OSError as exc:
        print(f"mrviewer: could not write the cache: {exc}", file=sys.stderr)
        return pyr, f"not written: {exc}", None


def preprocess(volume, tf, budget_mb: float = 32.0, request: PreprocessRequest | None = None, *,
               pyramid: BlockPyramid | None = None, memo: dict | None = None) -> Preprocessed:
    """Run blocking/pyramid (or the cache), LOD selection under ``budget_mb`` and packing.

    ``request`` (:class:`~mrviewer.preprocess.request.PreprocessRequest`) says how: the strategy
    (:mod:`mrviewer.preprocess.lod.strategy`; ``view`` when the request has a view, else ``tf``),
    the view, the blend mode, the crop box's region, the block size, levels that override the LOD
    (``request.levels``: invisible blocks stay invisible, visible ones take the given level; with
    ``pack_invisible`` every block is packed at it), the texture limit and the cache use.
    ``pyramid``: one already built (its cache status "off"). ``memo``: see
    :func:`mrviewer.preprocess.lod.strategy.block_costs`.
    """
    request = (request or PreprocessRequest()).resolved()
    if not request.levels.atlas:
        raise ValueError("the one-level case (full) packs no atlas: see mrviewer.preprocess.lod_state.LodState")
    t0 = time.perf_counter()
    status, path = "off", None
    fits = _Level0Fit(volume, tf, budget_mb, request)
    if pyramid is None:
        # the statistics only where the strategy reads them and the visible blocks do not fit at level 0
        needs = (lambda p: not fits(p)) if request.needs_statistics else False
        pyramid, status, path = load_or_build_pyramid_status(volume, request.block_size, use_cache=request.use_cache,
                                                             progress=request.progress, distortion=needs)
    t1 = time.perf_counter()
    levels_sel, report = _choose(pyramid, volume, tf, budget_mb, request, memo, fits)
    choice = request.levels
    if choice.per_block is not None:
        from .lod import relevel
        levels = choice.per_block
        if np.ndim(levels) == 0:
            levels = np.full(pyramid.n_blocks, int(levels))
        levels_sel, report = relevel(pyramid, levels_sel, levels, report, request.max_texture, choice.pack_invisible)
    atlas = pack(volume.voxels, pyramid, levels_sel, report)
    t2 = time.perf_counter()
    return Preprocessed(pyramid=pyramid, atlas=atlas, report=report, cache_hit=status == "hit", cache_path=path,
                        cache_status=status,
                        timings={"metadata": t1 - t0, "pack": t2 - t1})


class _Level0Fit:
    """Whether every visible block fits the budget (and the texture limit) at level 0, once per pyramid:
    then the LOD has nothing to decide, and no LOD statistics are needed. Calling it gives the
    all-level-0 (levels, report), or None where the budget bites or the levels are given."""

    def __init__(self, volume, tf, budget_mb: float, request: PreprocessRequest):
        self.args = (volume, tf, budget_mb, request)
        self.memo: dict = {}

    def __call__(self, pyramid):
        if id(pyramid) not in self.memo:
            self.memo[id(pyramid)] = (pyramid, self._fit(pyramid))
        return self.memo[id(pyramid)][1]

    def _fit(self, pyramid):
        from .lod.thesis import select_lod
        volume, tf, budget_mb, request = self.args
        if request.levels.chosen:
            return None
        bpv = bytes_per_voxel(volume.voxels.dtype)
        try:
            levels, report = select_lod(pyramid, tf, budget_mb, bytes_per_voxel=bpv, max_texture=request.max_texture,
                                        force_level=0, region=request.region(volume))
        except ValueError:                              # the level-0 atlas exceeds the 3-D texture limit
            return None
        if report.atlas_mb > float(budget_mb):
            return None
        return levels, replace(report, strategy=request.strategy, lossless=True)


def _choose(pyramid, volume, tf, budget_mb: float, request: PreprocessRequest, memo: dict | None, fits=None):
    """The levels and the report: all visible blocks at level 0 where they fit the budget (no LOD
    statistics needed), else the strategy's (its statistics added to the pyramid when it lacks them)."""
    fits = fits or _Level0Fit(volume, tf, budget_mb, request)
    lossless = fits(pyramid)
    if lossless is not None:
        return lossless
    if request.needs_statistics and getattr(pyramid, "distortion_stats", None) is None:
        add_distortion_stats(volume, pyramid)         # a pyramid without them (passed in, or lossless before)
    return _levels(pyramid, volume, tf, budget_mb, request, memo)


def _levels(pyramid, volume, tf, budget_mb: float, request: PreprocessRequest, memo: dict | None):
    """The levels per block and the report: a forced level (the thesis's lowering with every visible
    block at it), else the request's strategy (:func:`mrviewer.preprocess.lod.strategy.select_levels`)."""
    bpv = bytes_per_voxel(volume.voxels.dtype)
    region = request.region(volume)
    if request.levels.force is not None:
        from .lod.thesis import select_lod
        levels, report = select_lod(pyramid, tf, budget_mb, bytes_per_voxel=bpv, max_texture=request.max_texture,
                                    force_level=request.levels.force, region=region)
        return levels, replace(report, strategy=request.strategy)
    return select_levels(pyramid, tf, budget_mb, request, bytes_per_voxel=bpv, memo=memo, region=region)


def update(previous: Preprocessed | None, volume, tf, budget_mb: float, request: PreprocessRequest | None = None,
           memo: dict | None = None):
    """The pre-processing after a TF, budget or view change: the re-pack policy.

    Incremental (:func:`mrviewer.preprocess.packing.repack`: blocks whose level is unchanged stay in place,
    only the changed ones are written) where ``request.incremental`` is asked for, a ``previous`` result
    exists and the strategy chooses the levels (no ``request.levels`` override); otherwise, and
    when the incremental re-pack cannot place the changed blocks, a full :func:`preprocess` that
    reuses the previous pyramid.

    Returns
    -------
    pre : Preprocessed
    written : ndarray or None
        The ids of the blocks an incremental re-pack wrote (only those need uploading); None
        after a full pack (upload everything).
    info : dict
        ``incremental`` (bool), ``written`` (blocks written), ``pack_s`` (LOD + packing seconds).
    """
    request = (request or PreprocessRequest()).resolved()
    t0 = time.perf_counter()
    if request.incremental and previous is not None and not request.levels.chosen:
        levels_sel, report = _choose(previous.pyramid, volume, tf, budget_mb, request, memo)
        res = repack(previous.atlas, volume.voxels, previous.pyramid, levels_sel, report)
        if res is not None:
            atlas, written = res
            dt = time.perf_counter() - t0
            pre = replace(previous, atlas=atlas, report=atlas.report, timings={"metadata": 0.0, "pack": dt})
            return pre, written, {"incremental": True, "written": int(len(written)), "pack_s": dt}
    pre = preprocess(volume, tf, budget_mb, request, pyramid=previous.pyramid if previous is not None else None,
                     memo=memo)
    return pre, None, {"incremental": False, "written": int((pre.atlas.levels >= 0).sum()),
                       "pack_s": time.perf_counter() - t0}
