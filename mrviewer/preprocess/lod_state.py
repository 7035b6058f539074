"""The CPU-side LOD state of one volume, apart from the GL objects that draw it.

:class:`LodState` owns what decides the packed blocks: the volume, the TF, the budget, the
:class:`~mrviewer.preprocess.request.PreprocessRequest` (strategy, view, blend mode, crop box,
block size, levels, limits, cache use), the pyramid and the statistics memo. It chooses the levels
(:func:`mrviewer.preprocess.pipeline.update`) and produces, for each change, a :class:`LodChange`:
the index texels ready to upload (invisible blocks carry their mean in ``.x`` and the skip-whole
flag of :mod:`mrviewer.preprocess.skipping` in bit 15 of ``.w``), the atlas, and which blocks of it
changed. The GL side (:mod:`mrviewer.render.volume_object`) only uploads a change; it never reads
the state's mutable parts, so the state may be computed on another thread than the GL's (the
viewer's background refinement) and the change handed over when it is ready.

``full`` is the one-level case of the same state (``request.levels`` is
:data:`~mrviewer.preprocess.request.ONE_LEVEL`): every visible block at level 0, sampled from the
volume's own texture, so the change has an index but no atlas, and no pyramid or LOD statistics are
built (the block ranges come from :func:`mrviewer.preprocess.blocking.block_min_max`).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
import threading

import numpy as np

from ..crop import CropBox
from ..modes import LodStrategy
from ..projection import Projection, classification
from .atlas_format import INDEX_INVISIBLE
from .blocking import block_grid, block_min_max
from .packing import Atlas
from .pipeline import Preprocessed, preprocess, update
from .request import LevelChoice, PreprocessRequest
from .skipping import INDEX_SKIP_WHOLE, skippable_blocks
from .texels import TexelEncoding

_KEEP = object()


@dataclass(frozen=True)
class LodChange:
    """One state of the packed volume, for the GL side to upload (in the order they were made).

    ``version`` counts the changes of one :class:`LodState` (0 for the first); ``tf``, ``projection``
    and ``crop`` are those it was made for (the TF table, the blend and crop uniforms); ``index`` the
    (nbz, nby, nbx, 4) uint16 index texels; ``pre`` the pre-processing result (None in the one-level
    case); ``written`` the ids of the blocks whose atlas cells changed (None: upload the whole atlas);
    ``info`` what the re-pack did (``incremental``, ``written``, ``pack_s``).
    """

    version: int
    tf: object
    projection: Projection
    crop: CropBox | None
    index: np.ndarray
    pre: Preprocessed | None = None
    written: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    @property
    def atlas(self) -> Atlas | None:
        return None if self.pre is None else self.pre.atlas

    @property
    def report(self):
        return None if self.pre is None else self.pre.report


class LodState:
    """The LOD state of one volume (see the module docstring).

    Parameters
    ----------
    volume : Volume
    tf : TransferFunction
    budget_mb : float
        Texture budget in MB of atlas voxel data.
    request : PreprocessRequest, optional
        How to pre-process (default: :class:`PreprocessRequest`'s defaults); its strategy is
        resolved once here, and a projection without a window gets the volume's
        :func:`mrviewer.windowing.default_window`.
    value_range : (vmin, vmax), optional
        Range the texels and the TF table are normalized over (default: the volume's); must
        contain the volume's values.

    The constructor computes the first :class:`LodChange` (:attr:`current`); each setter computes
    the next and returns it. Setters are serialised by a lock: one change at a time, on any thread.
    """

    def __init__(self, volume, tf, budget_mb: float = 32.0, request: PreprocessRequest | None = None, *,
                 value_range=None, preview=None):
        self.volume = volume
        #: The blocks from a store's own levels (:class:`mrviewer.preprocess.store_preview.StorePreview`): the first
        #: change has every block at the preview's level; the next (when the preview is ``complete``) the thesis's LOD
        #: from the preview's meta-data, its blocks read from the store's levels; the one after builds the volume's
        #: own pyramid and drops the preview.
        self.preview = preview
        self._store_lod_next = preview is not None and preview.complete
        vmin, vmax = volume.value_range
        if value_range is not None:
            if value_range[0] > vmin or value_range[1] < vmax:
                raise ValueError(f"value_range {value_range} does not contain the volume's {volume.value_range}")
            vmin, vmax = float(value_range[0]), float(value_range[1])
        #: The texel encoding of the atlas and the volume texture (fixed for the volume).
        self.encoding = TexelEncoding.for_range(volume.voxels.dtype, vmin, vmax)
        self.tf = tf
        self.budget_mb = float(budget_mb)
        self.request = self._resolved(request or PreprocessRequest())
        self.grid = block_grid(volume.voxels.shape, self.request.block_size)   # (nbz, nby, nbx)
        #: D, the cells' extinction and the floor of the current TF
        #: (:func:`mrviewer.preprocess.lod.strategy.block_costs`).
        self.memo: dict = {}
        self._lock = threading.Lock()
        self._pre: Preprocessed | None = None
        self._stats = None
        self.current: LodChange = self._compute(-1)

    # -- what the state is --------------------------------------------------------------------
    @property
    def block_size(self) -> int:
        return self.request.block_size

    @property
    def one_level(self) -> bool:
        """True for ``full``'s state: the volume at level 0, no atlas."""
        return not self.request.levels.atlas

    @property
    def projection(self) -> Projection:
        return self.request.projection

    @property
    def store_lod_next(self) -> bool:
        """True when the next change is the thesis's LOD from the preview, its blocks read from the store's levels."""
        return self._store_lod_next

    @property
    def busy(self) -> bool:
        """True while a change is being computed (on any thread)."""
        return self._lock.locked()

    @property
    def incremental(self) -> bool:
        """The re-pack policy of the next changes: only the blocks whose level or visibility changed."""
        return self.request.incremental

    @incremental.setter
    def incremental(self, on: bool) -> None:
        with self._lock:
            self.request = replace(self.request, incremental=bool(on))

    @property
    def crop(self) -> CropBox | None:
        return self.request.crop

    @property
    def classification(self):
        """The TF that decides which blocks are visible: the TF itself for compositing, the
        projection's stand-in (:func:`mrviewer.projection.classification_tf`) otherwise."""
        return classification(self.projection, self.tf, self.volume.value_range)

    @property
    def block_stats(self):
        """(bmin, bmax, bmean) per block, flat: the pyramid's, or :func:`block_min_max` in the one-level case."""
        if self._pre is not None:
            p = self._pre.pyramid
            return p.bmin, p.bmax, p.bmean
        if self._stats is None:
            self._stats = block_min_max(self.volume.voxels, self.block_size)
        return self._stats

    # -- changes ------------------------------------------------------------------------------
    def set_transfer_function(self, tf) -> LodChange:
        return self.change(tf=tf)

    def set_budget(self, budget_mb: float) -> LodChange:
        return self.change(budget_mb=budget_mb)

    def set_view(self, view) -> LodChange:
        """Choose the ``view`` LOD again for ``view`` (:class:`mrviewer.preprocess.lod.strategy.View`);
        for the other strategies the view is kept and nothing is re-packed."""
        return self.change(view=view)

    def set_projection(self, projection: Projection | None) -> LodChange:
        return self.change(projection=projection)

    def set_crop(self, crop: CropBox | None) -> LodChange:
        return self.change(crop=crop)

    def set_strategy(self, strategy) -> LodChange:
        """Choose the levels by another strategy (:class:`mrviewer.modes.LodStrategy`): the viewer's
        first picture by the thesis's LOD, then, off the GL thread, the view LOD."""
        return self.change(strategy=strategy)

    def change(self, *, tf=None, budget_mb: float | None = None, view=None, projection=_KEEP,
               crop=_KEEP, strategy=None) -> LodChange:
        """Change any of these (None / left out: unchanged; ``projection=None`` is compositing,
        ``crop=None`` no crop) and return the new :class:`LodChange`. A change that cannot move the
        packed blocks (a view under a strategy that ignores it) returns :attr:`current` again."""
        with self._lock:
            request = self.request
            if strategy is not None:
                request = replace(request, strategy=LodStrategy.parse(strategy))
            if view is not None:
                request = replace(request, view=view)
            if projection is not _KEEP:
                request = replace(request, projection=projection)
            if crop is not _KEEP:
                request = replace(request, crop=crop)
            request = self._resolved(request)
            moved = (tf is not None and tf is not self.tf) or (budget_mb is not None and budget_mb != self.budget_mb) \
                or request.projection != self.request.projection or request.crop != self.request.crop \
                or request.strategy is not self.request.strategy \
                or (request.view != self.request.view and request.strategy.needs_view and not self.one_level) \
                or self.preview is not None
            self.tf = self.tf if tf is None else tf
            self.budget_mb = self.budget_mb if budget_mb is None else float(budget_mb)
            self.request = request
            if moved:
                self.current = self._compute(self.current.version)
            return self.current

    # -- internals ----------------------------------------------------------------------------
    def _resolved(self, request: PreprocessRequest) -> PreprocessRequest:
        """The request with its strategy decided and a projection's window the volume's default."""
        projection = request.projection or Projection()
        if projection.is_projection and projection.window is None:
            from ..windowing import default_window
            projection = replace(projection, window=default_window(self.volume))
        if projection != request.projection:
            request = replace(request, projection=projection)
        return request.resolved()

    def _compute(self, last_version: int) -> LodChange:
        """Levels, atlas and index for the current TF, budget and request."""
        request = self.request
        cls = self.classification
        written, info = None, {}
        if self.one_level:
            bmin, bmax, bmean = self.block_stats
            visible = np.asarray(cls.visible(bmin, bmax), dtype=bool)
            region = request.region(self.volume)
            if region is not None:
                visible &= region
            index = np.zeros((visible.size, 4), np.uint16)
            index[:, 3] = np.where(visible, 0, INDEX_INVISIBLE)
            index, means = index.reshape(*self.grid, 4), bmean
        elif last_version < 0 and self.preview is not None:
            # every block at the store's level (LevelChoice.force), from the preview's pyramid
            first = replace(request, levels=LevelChoice(force=self.preview.level))
            self._pre = preprocess(self.volume, cls, self.budget_mb, first, pyramid=self.preview.pyramid)
            info = {"preview_level": self.preview.level, "preview_s": self.preview.seconds}
            index, means = self._pre.atlas.index, self._pre.atlas.means
        elif self._store_lod_next:
            # the thesis's LOD (or the request's, when it needs no statistics) from the preview's meta-data; only the
            # blocks it keeps are read, from the store's level of each
            self._store_lod_next = False
            strategy = LodStrategy.THESIS if request.strategy.needs_statistics else request.strategy
            store_request = replace(request, strategy=strategy, incremental=False)
            self._pre = preprocess(self.volume, cls, self.budget_mb, store_request, pyramid=self.preview.pyramid)
            info = {"preview_level": self.preview.level, "store_lod": str(strategy)}
            index, means = self._pre.atlas.index, self._pre.atlas.means
        else:
            if self.preview is not None:          # the volume's own pyramid replaces the preview's
                self.preview, self._pre = None, None
            self._pre, written, info = update(self._pre, self.volume, cls, self.budget_mb, request, self.memo)
            index, means = self._pre.atlas.index, self._pre.atlas.means
        return LodChange(version=last_version + 1, tf=self.tf, projection=request.projection, crop=request.crop,
                         index=self._index_texels(index, means, cls), pre=self._pre, written=written, info=info)

    def _index_texels(self, index: np.ndarray, means, cls) -> np.ndarray:
        """The index as uploaded: invisible entries carry their block's mean in .x (no atlas origin)
        and bit 15 of .w where the block is skippable whole (:mod:`mrviewer.preprocess.skipping`)."""
        index = index.copy()
        invisible = (index[..., 3] & 0xFF) == INDEX_INVISIBLE
        index[..., 0][invisible] = self.encoding.mean_texels(np.asarray(means).reshape(index.shape[:3])[invisible])
        if invisible.any():
            bmin, bmax, _ = self.block_stats
            index[..., 3][skippable_blocks(invisible, bmin, bmax, cls)] |= INDEX_SKIP_WHOLE
        return index
