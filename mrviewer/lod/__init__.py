"""Level of detail: which resolution each block gets under the texture budget.

* :mod:`.report` -- the LOD report (blocks per level, reduction) and level arithmetic;
* :mod:`.thesis` -- the thesis's selection by shared histogram bins (Towfeek 2007, 3.3).
"""
from .report import INVISIBLE, LodReport, level_voxels, relevel
from .thesis import block_significance, block_visibility, fit_levels, select_lod

__all__ = ["INVISIBLE", "LodReport", "level_voxels", "relevel", "block_significance", "block_visibility",
           "fit_levels", "select_lod"]
