"""What one pre-processing run needs, besides the volume, the TF and the budget: the request.

Owns :class:`PreprocessRequest` and :class:`LevelChoice`, immutable values changed by ``replace``.

:class:`PreprocessRequest` gathers what used to ride along as 11 to 17 loose arguments from the
CLI to the upload: the LOD strategy (resolved once, :meth:`PreprocessRequest.resolved`), the
view, the blend mode, the region (the crop box), the block size, the levels (the thesis's LOD,
a forced level, explicit levels, or the one-level case of ``full``), the limits (the largest 3-D
texture) and the cache use. The CLI, the viewer, the benchmarks and the Python API build it the
same way; :class:`mrviewer.preprocess.lod_state.LodState` keeps one and replaces its fields as the
user changes the view, the blend mode or the crop.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..camera import model_matrix
from ..crop import CropBox, block_mask
from ..modes import LodStrategy
from ..projection import Projection
from .blocking import block_grid
from .lod.strategy import View


@dataclass(frozen=True)
class LevelChoice:
    """Levels that override the LOD selection (tests, experiments), or the one-level case.

    * ``force``: every visible block at this level, whatever the strategy (eq. 4.6 checks);
    * ``per_block``: an int or (n_blocks,) levels for the visible blocks; with ``pack_invisible``
      every block is packed at its level (no mean fall-back);
    * ``atlas=False``: the one-level case of ``full``: every visible block at level 0, sampled
      from the volume's own texture, so no pyramid, no atlas and no LOD statistics are built.
    """

    force: int | None = None
    per_block: object = None
    pack_invisible: bool = False
    atlas: bool = True

    @property
    def chosen(self) -> bool:
        """True when the levels are given, not chosen by the strategy."""
        return self.force is not None or self.per_block is not None or not self.atlas


#: The levels the LOD strategy chooses (no override).
BY_STRATEGY = LevelChoice()
#: The one-level case: the volume itself at level 0 (``full``).
ONE_LEVEL = LevelChoice(atlas=False)


@dataclass(frozen=True)
class PreprocessRequest:
    """The pre-processing's settings (see the module docstring); immutable, changed by ``replace``.

    ``strategy`` None means :meth:`mrviewer.modes.LodStrategy.default` for the view (``view`` with a
    camera, else ``tf``); :meth:`resolved` fixes it once. ``max_texture`` is the GL's
    ``GL_MAX_3D_TEXTURE_SIZE`` (the atlas must fit it). ``incremental``: re-pack only the blocks whose
    level or visibility changed (:func:`mrviewer.preprocess.packing.repack`) on a later change.
    """

    strategy: LodStrategy | None = None
    view: View | None = None
    projection: Projection | None = None
    crop: CropBox | None = None
    block_size: int = 16
    levels: LevelChoice = BY_STRATEGY
    max_texture: int = 2048
    use_cache: bool = True
    progress: bool = True
    incremental: bool = False

    def resolved(self) -> "PreprocessRequest":
        """The request with its strategy decided (:meth:`mrviewer.modes.LodStrategy.resolve`)."""
        strategy = LodStrategy.resolve(self.strategy, self.view is not None)
        if strategy.needs_view and self.view is None:
            raise ValueError("the 'view' LOD strategy needs a camera (View)")
        return self if strategy is self.strategy else replace(self, strategy=strategy)

    @property
    def needs_statistics(self) -> bool:
        """Whether the run reads the LOD statistics (not for the thesis's LOD or given levels)."""
        return self.resolved().strategy.needs_statistics and self.levels.force is None and self.levels.atlas

    def region(self, volume) -> np.ndarray | None:
        """The blocks that meet the crop box, (n_blocks,) bool (:func:`mrviewer.crop.block_mask`); None without one."""
        if self.crop is None:
            return None
        model = model_matrix(volume.shape_xyz, volume.affine)
        grid = block_grid(volume.voxels.shape, self.block_size)
        return block_mask(self.crop, model, volume.shape_xyz, self.block_size, grid).ravel()
