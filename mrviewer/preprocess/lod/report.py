"""The LOD report (what the thesis's Table 5.2 reports) and level arithmetic shared by every strategy.

Owns :class:`LodReport` and the level arithmetic (:func:`level_voxels`, :func:`relevel`,
:func:`budget_texels`).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ...modes import LodStrategy
from ..atlas_format import atlas_dims
from ..blocking import BlockPyramid

#: Level of an invisible block (no texture memory).
INVISIBLE = -1


@dataclass
class LodReport:
    """What the thesis reports per volume and TF (Table 5.2 block counts, reduction)."""

    block_size: int
    counts: list[int]            # blocks per level: B0, B1, ... (B0 = full resolution)
    invisible: int
    n_blocks: int
    full_voxels: int             # voxels of the volume at full resolution
    packed_voxels: int           # voxels of the packed blocks
    atlas_shape: tuple[int, int, int]   # (x, y, z) texels
    bytes_per_voxel: int
    budget_mb: float
    warnings: list[str] = field(default_factory=list)
    strategy: str = LodStrategy.THESIS   # which LOD strategy chose the levels (mrviewer.preprocess.lod)
    #: Every visible block at level 0 because they all fit the budget: the strategy had nothing to decide.
    lossless: bool = False

    @property
    def reduction(self) -> float:
        """Data reduction ratio: full-resolution voxels / packed voxels."""
        return self.full_voxels / max(self.packed_voxels, 1)

    @property
    def atlas_mb(self) -> float:
        return float(np.prod(self.atlas_shape)) * self.bytes_per_voxel / 2 ** 20

    @property
    def atlas_use(self) -> float:
        """Share of the atlas texels holding block data (the rest is unused padding)."""
        return self.packed_voxels / max(float(np.prod(self.atlas_shape)), 1.0)

    def level_table(self) -> str:
        names = [f"B{l}({self.block_size >> l}^3)" for l in range(len(self.counts))]
        head = "  ".join(f"{n:>10s}" for n in names) + f"  {'invisible':>10s}"
        row = "  ".join(f"{c:>10d}" for c in self.counts) + f"  {self.invisible:>10d}"
        return head + "\n" + row

    def summary(self) -> str:
        x, y, z = self.atlas_shape
        return (f"blocks {self.n_blocks} ({self.block_size}^3), visible {self.n_blocks - self.invisible}, "
                f"invisible {self.invisible}; reduction {self.reduction:.1f}:1; "
                f"atlas {x}x{y}x{z} = {self.atlas_mb:.1f} MB of {self.budget_mb:g} MB budget "
                f"({100 * self.atlas_use:.0f} % of its cells filled); "
                + ("every visible block at full resolution (they fit the budget)" if self.lossless
                   else f"LOD {self.strategy}"))


def level_voxels(levels: np.ndarray, block_size: int) -> np.ndarray:
    """Samples per block at the given levels (0 for invisible blocks)."""
    lv = np.asarray(levels).astype(np.int64)          # int8 levels: block_size >> l must not wrap
    edge = np.where(lv >= 0, np.int64(block_size) >> np.maximum(lv, 0), 0)
    return edge ** 3


def relevel(pyramid: BlockPyramid, selected: np.ndarray, levels: np.ndarray, report: LodReport,
            max_texture: int = 2048, include_invisible: bool = False) -> tuple[np.ndarray, LodReport]:
    """Replace the levels of the visible blocks by ``levels`` (ignores the budget); a new report.

    With ``include_invisible`` the invisible blocks are packed too (at ``levels``): then no
    block falls back to its mean, which the eq. 4.6 identity tests need.
    """
    lv = np.asarray(levels, dtype=np.int64).ravel()
    if lv.size != pyramid.n_blocks or lv.min() < 0 or lv.max() >= pyramid.n_levels:
        raise ValueError(f"levels must be {pyramid.n_blocks} values in 0..{pyramid.n_levels - 1}")
    out = np.where((selected >= 0) | include_invisible, lv, INVISIBLE).astype(np.int8)
    packed = int(level_voxels(out, pyramid.block_size).sum())
    counts = [int(np.count_nonzero(out == l)) for l in range(pyramid.n_levels)]
    return out, replace(report, counts=counts, packed_voxels=packed,
                        atlas_shape=atlas_dims(packed, pyramid.block_size, max_texture), warnings=[])


def budget_texels(budget_mb: float, bytes_per_voxel: int, block_size: int, max_texture: int) -> tuple[int, list]:
    """The budget in atlas texels, capped to the largest atlas GL_MAX_3D_TEXTURE_SIZE allows, and
    the warning when it was capped (every strategy reports the same)."""
    cap = (max_texture // block_size) ** 3 * block_size ** 3
    want = float(budget_mb) * 2 ** 20 / bytes_per_voxel
    if want > cap:
        return int(cap), [f"budget capped to {cap * bytes_per_voxel / 2**20:.0f} MB: "
                          f"the GPU's 3-D textures are at most {max_texture}^3"]
    return int(want), []
