"""mrviewer: multi-resolution GPU volume rendering of large CT and MR volumes.

The top level owns only the names it re-exports (:class:`Volume`, :class:`InputError`, ``__version__``);
which module owns what, and the layering, are in docs/architecture.md.

Pre-processing (flat 16^3 blocking, per-block pyramids, TF-driven LOD under a texture
budget, atlas packing) and a GLSL ray caster with Nearest Block and Interblock
Interpolation sampling, after Ljung, Lundstrom & Ynnerman and Towfeek (2007).
"""
from .errors import InputError
from .volume import Volume

__version__ = "0.1.0"
__all__ = ["Volume", "InputError", "__version__"]
