"""The texel encoding of the atlas and of the single-resolution volume texture.

Owns :class:`TexelEncoding` (an immutable value, fixed per volume by the LOD state).

Integer data is stored as ``v - vmin`` in 16-bit (8-bit for uint8) normalized texels when the
range fits, otherwise rescaled; :func:`value_scale` turns a fetched texel into the normalized
value ``u = (v - vmin) / (vmax - vmin)`` that indexes the TF table. Pure functions over numpy
arrays: the LOD state computes the index's mean texels with them, the GL objects the uploads.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TexelEncoding:
    """How values in ``[vmin, vmax]`` become texels: moderngl's dtype, numpy's, the top integer, exactness."""

    gl_dtype: str
    store: type
    top: int
    exact: bool
    vmin: float
    vmax: float

    @classmethod
    def for_range(cls, dtype, vmin: float, vmax: float) -> "TexelEncoding":
        span = vmax - vmin
        if np.issubdtype(dtype, np.integer) and np.dtype(dtype).itemsize == 1 and span <= 255:
            return cls("f1", np.uint8, 255, True, float(vmin), float(vmax))
        if np.issubdtype(dtype, np.integer) and span <= 65535:
            return cls("nu2", np.uint16, 65535, True, float(vmin), float(vmax))
        return cls("nu2", np.uint16, 65535, False, float(vmin), float(vmax))

    def encode(self, values: np.ndarray) -> np.ndarray:
        """Volume values -> texel integers (exact ``v - vmin`` when the encoding is exact)."""
        store, top = self.store, self.top
        if self.exact:
            # v - vmin in the texel type with modular arithmetic: exact because 0 <= v - vmin <= top,
            # and one temporary of the texel size instead of int32 copies.
            out = values.astype(store)
            out -= store(int(self.vmin) % (top + 1))
            return out
        span = max(self.vmax - self.vmin, 1e-30)
        return np.rint((values.astype(np.float32) - np.float32(self.vmin)) * np.float32(top / span)).clip(
            0, top).astype(store)

    @property
    def value_scale(self) -> float:
        """Factor from a fetched normalized texel to u in [0, 1] over [vmin, vmax]."""
        return self.top / max(self.vmax - self.vmin, 1e-30) if self.exact else 1.0

    def mean_texels(self, means: np.ndarray) -> np.ndarray:
        """Block means as 16-bit normalized texel values (what the volume texture would return
        for them, times 65535), for the .x of invisible index entries."""
        span = self.top if self.exact else max(self.vmax - self.vmin, 1e-30)
        norm = (np.asarray(means, np.float64) - self.vmin) / span
        return np.rint(norm * 65535.0).clip(0, 65535).astype(np.uint16)
