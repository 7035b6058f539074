"""Which implementation of the pre-processing's hot loops runs: the numpy reference or the compiled kernels.

Owns :data:`KERNELS`, ``$MRVIEWER_KERNELS`` (:data:`KERNELS_ENV`), :func:`kernel_impl` and the numba cache
folder. The compiled kernels are :mod:`.pyramid_kernels` (the per-block pyramid, min/max/mean and binary
histograms of :func:`mrviewer.preprocess.blocking.process_blocks`) and :mod:`.lod.statistics_kernels` (the LOD
statistics); each repeats its numpy reference's definitions, and the tests compare every array bit for bit.

The numba cache: a second process loads the machine code instead of compiling it. ``NUMBA_CACHE_DIR``
defaults here, before numba is imported, to ``<mrviewer cache>/numba``
(:func:`mrviewer.preprocess.cache_folder.cache_dir`): numba's own default writes ``__pycache__`` beside the
kernels' source, which a read-only site-packages refuses. Numba's files are keyed by source path, modification
time and CPU, so an edit or another machine compiles anew. Every kernel module imports this one first.
"""
from __future__ import annotations

import functools
import os

from ..modes import Kernels
from .cache_folder import cache_dir

__all__ = ["KERNELS", "KERNELS_ENV", "kernel_impl", "numba_available"]

#: The implementations (:class:`mrviewer.modes.Kernels`): the numpy reference, the compiled kernels on Python
#: threads, or (the LOD statistics only) on numba's own threads (``parallel=True``: compiled once more; the
#: comparison in :mod:`.lod.statistics_kernels`).
KERNELS = Kernels.choices()
#: Environment variable choosing the implementation when ``impl`` is not given (default numba where it imports).
KERNELS_ENV = "MRVIEWER_KERNELS"

if not os.environ.get("NUMBA_CACHE_DIR"):
    try:
        os.environ["NUMBA_CACHE_DIR"] = str(cache_dir() / "numba")
    except Exception:                     # no cache folder to be had: numba's own default
        pass


@functools.cache
def numba_available() -> bool:
    """Whether numba imports (installed and working); its cache folder is then set."""
    try:
        import numba
    except ImportError:
        return False
    if not numba.config.CACHE_DIR and os.environ.get("NUMBA_CACHE_DIR"):   # numba was imported before it was set
        numba.config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]
    return True


def kernel_impl(impl: str | None = None) -> Kernels:
    """The implementation to run: ``impl``, else ``$MRVIEWER_KERNELS``, else numba where it imports, else numpy."""
    name = (impl or os.environ.get(KERNELS_ENV, "")).strip().lower()
    if not name:
        return Kernels.NUMBA if numba_available() else Kernels.NUMPY
    if name not in KERNELS:
        raise ValueError(f"kernels must be one of {KERNELS}, got {name!r} (impl or ${KERNELS_ENV})")
    kernels = Kernels(name)
    if kernels.compiled and not numba_available():
        raise RuntimeError(f"the numba kernels were asked for (impl or ${KERNELS_ENV}) but numba does not import")
    return kernels
