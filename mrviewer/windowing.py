"""Window/level: the grey-scale mapping of the slice views and the projection blend modes.

Owns :class:`Window` (an immutable value) and the default window; no state.

A window of centre ``level`` and ``width`` maps a value ``v`` to the grey ``g`` in [0, 1],

    g = clip((v - (level - width / 2)) / width, 0, 1),

the linear VOI function of DICOM (PS3.3 C.11.2.1.2, without its half-unit offsets). The MPR
slices (:mod:`mrviewer.mpr`) and the MIP, MinIP and average projections draw their grey levels
this way.

The default window comes from the volume's own values (:func:`default_window`), so that MR,
which has no absolute unit, opens as readable as CT does:

1. the foreground threshold ``t`` is Otsu's (Otsu 1979, :func:`skimage.filters.threshold_otsu`)
   on a sample of the voxels (:func:`foreground_threshold`);
2. the window spans the 1st to the 99.5th percentile of the voxels above ``t``
   (:func:`foreground_percentiles`).

References
----------
Otsu, N. (1979). A threshold selection method from gray-level histograms. IEEE Trans. SMC 9(1).
DICOM PS3.3, C.11.2.1.2, Window Center and Window Width.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Voxels looked at for the threshold and the percentiles (a strided sample above this count):
#: 2^21 values give the percentiles to well under a histogram bin of 256 over the range.
SAMPLE_VOXELS = 1 << 21
#: The default window's percentiles of the foreground.
DEFAULT_PERCENTILES = (1.0, 99.5)


@dataclass(frozen=True)
class Window:
    """A grey-scale window: centre ``level`` and ``width`` (> 0), in the volume's unit."""

    level: float
    width: float

    def __post_init__(self):
        if not (np.isfinite(self.level) and np.isfinite(self.width) and self.width > 0):
            raise ValueError(f"a window needs a finite level and a positive width (got L {self.level}, "
                             f"W {self.width})")

    @classmethod
    def from_range(cls, lo: float, hi: float) -> "Window":
        """The window from ``lo`` (black) to ``hi`` (white); a zero span becomes one unit wide."""
        lo, hi = float(lo), float(hi)
        return cls(0.5 * (lo + hi), max(hi - lo, 1e-6 * max(abs(lo), abs(hi), 1.0)))

    @property
    def lo(self) -> float:
        return self.level - 0.5 * self.width

    @property
    def hi(self) -> float:
        return self.level + 0.5 * self.width

    def apply(self, values) -> np.ndarray:
        """Grey levels in [0, 1] (float32) of ``values``."""
        v = np.asarray(values, dtype=np.float64)
        return np.clip((v - self.lo) / self.width, 0.0, 1.0).astype(np.float32)

    def shifted(self, shift: float = 0.0, scale: float = 1.0) -> "Window":
        """The window moved by ``shift`` and widened by ``scale`` (as ``TransferFunction.shifted``)."""
        if not scale > 0:
            raise ValueError("the window scale must be > 0")
        return Window(self.level + float(shift), self.width * float(scale))

    def describe(self) -> str:
        return f"W {self.width:g} L {self.level:g}"


def sample_voxels(voxels) -> np.ndarray:
    """A sample of about :data:`SAMPLE_VOXELS` values (every voxel when fewer).

    * in memory: every ``s``-th voxel of the flat array;
    * a memory map: the regular sub-grid of every ``s``-th voxel per axis (only those pages are read);
    * a chunked store (a ``chunks`` attribute): whole chunks on a regular sub-lattice of the chunk grid,
      each chunk read once and then strided, so a store larger than memory is read only in part.
    """
    if isinstance(voxels, np.ndarray) and not isinstance(voxels, np.memmap):
        flat = voxels.reshape(-1)
        return flat[::max(1, flat.size // SAMPLE_VOXELS)]
    shape = tuple(int(n) for n in voxels.shape)
    n = int(np.prod(shape, dtype=np.int64))
    chunks = getattr(voxels, "chunks", None)
    if not chunks or isinstance(voxels, np.memmap) or n <= 4 * SAMPLE_VOXELS:
        s = max(1, int(np.ceil((n / SAMPLE_VOXELS) ** (1.0 / 3.0))))
        return np.asarray(voxels[::s, ::s, ::s]).reshape(-1)
    chunks = tuple(int(c) for c in chunks)
    grid = [-(-a // c) for a, c in zip(shape, chunks)]
    per_chunk = int(np.prod(chunks, dtype=np.int64))
    want = max(1, 4 * SAMPLE_VOXELS // per_chunk)                 # chunks to read (4x the sample)
    k = max(1, int(np.floor((np.prod(grid) / want) ** (1.0 / 3.0))))
    picks = [range(k // 2 % g, g, k) for g in grid]               # a centred sub-lattice of chunks
    total = np.prod([len(r) for r in picks]) * per_chunk
    s = max(1, int(np.ceil((total / SAMPLE_VOXELS) ** (1.0 / 3.0))))
    out = []
    for iz in picks[0]:
        for iy in picks[1]:
            for ix in picks[2]:
                sel = tuple(slice(i * c, min((i + 1) * c, a)) for i, c, a in zip((iz, iy, ix), chunks, shape))
                out.append(np.asarray(voxels[sel])[::s, ::s, ::s].reshape(-1))
    return np.concatenate(out)


def foreground_threshold(voxels: np.ndarray) -> float:
    """Otsu's threshold between background and foreground (on a sample of the voxels).

    A constant volume has no foreground split: its value is returned.
    """
    from skimage.filters import threshold_otsu
    s = sample_voxels(voxels)
    lo, hi = float(s.min()), float(s.max())
    if hi <= lo:
        return lo
    return float(threshold_otsu(s.astype(np.float64), nbins=256))


def foreground_percentiles(voxels: np.ndarray, q=DEFAULT_PERCENTILES, threshold: float | None = None) -> np.ndarray:
    """Percentiles ``q`` (0..100) of the voxels above the foreground threshold.

    ``threshold`` defaults to :func:`foreground_threshold`; when no voxel lies above it (a
    constant volume) the percentiles of all voxels are returned.
    """
    s = sample_voxels(voxels)
    t = foreground_threshold(voxels) if threshold is None else float(threshold)
    fg = s[s > t]
    return np.percentile((fg if fg.size else s).astype(np.float64), q)


def default_window(volume) -> Window:
    """The window a volume opens with: the 1st to 99.5th percentile of its foreground."""
    lo, hi = foreground_percentiles(volume.voxels)
    return Window.from_range(lo, hi)
