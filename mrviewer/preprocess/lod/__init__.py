"""Level of detail: which resolution each block gets under the texture budget.

The package owns the choice of levels (a pure function of the pyramid, the TF, the budget and the request);
the chosen levels are held by :class:`mrviewer.preprocess.lod_state.LodState`.

* :mod:`.report` -- the LOD report (blocks per level, reduction) and level arithmetic;
* :mod:`.thesis` -- the thesis's selection by shared histogram bins (Towfeek 2007, 3.3);
* :mod:`.statistics` -- the TF-independent statistics, built once per volume and cached;
* :mod:`.distortion` -- the TF-space distortion table D[b, l] (Ljung et al. 2004);
* :mod:`.visibility` -- the block weights W = T^2 from a camera;
* :mod:`.allocation` -- minimise the weighted distortion under the budget;
* :mod:`.strategy` -- ``thesis``, ``tf`` and ``view`` behind one entry point.
"""
from .report import INVISIBLE, LodReport, level_voxels, relevel
from .thesis import block_significance, block_visibility, fit_levels, select_lod

__all__ = ["INVISIBLE", "LodReport", "level_voxels", "relevel", "block_significance", "block_visibility",
           "fit_levels", "select_lod"]
