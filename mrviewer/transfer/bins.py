"""The bin mapping shared by the TF's opaque bins and the block histograms
(:meth:`mrviewer.transfer.model.TransferFunction.opaque_bins`, :mod:`mrviewer.preprocess.blocking`).

Owns :func:`bin_index`, the one definition of a value's bin; no state.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["bin_index"]

_CHUNK = 1 << 20  # elements per chunk in bin_index (bounds the temporaries to a few MB)


def _index_dtype(nbins: int):
    return np.int16 if nbins <= np.iinfo(np.int16).max else np.int32


def bin_index(values, vmin: float, vmax: float, nbins: int = 1024) -> np.ndarray:
    """Bin of each value among ``nbins`` equal-width bins over [vmin, vmax] (vectorized).

    Bin ``k`` covers ``[vmin + k*w, vmin + (k+1)*w)`` with ``w = (vmax - vmin) / nbins``; the last
    bin includes ``vmax``; values outside [vmin, vmax] are clamped into the end bins. This is the
    mapping of :meth:`TransferFunction.opaque_bins`.

    Returns an array of the input's shape, dtype int16 (int32 when nbins > 32767).

    Integer input with integer ``vmin``/``vmax`` (the usual case: int16 HU with the volume's
    range) is computed exactly, ``k = (v - vmin) * nbins // (vmax - vmin)``, in int32 (int64
    where needed) chunk by chunk, so no float copy and no full-size temporary of the volume is
    made. Other input is computed in float32 chunks (a value exactly on a bin edge may then fall
    one bin off where float32 rounds). ``vmax == vmin`` puts everything in bin 0.
    """
    nbins = int(nbins)
    if nbins < 1:
        raise ValueError("nbins must be >= 1")
    vmin = float(vmin)
    vmax = float(vmax)
    if not (math.isfinite(vmin) and math.isfinite(vmax)):
        raise ValueError("vmin and vmax must be finite")
    if vmax < vmin:
        raise ValueError(f"vmax ({vmax}) < vmin ({vmin})")
    a = np.asarray(values)
    odt = _index_dtype(nbins)
    if a.dtype.kind not in "biuf":
        raise TypeError(f"bin_index needs numeric values, got dtype {a.dtype}")
    if vmax == vmin or a.size == 0:
        return np.zeros(a.shape, dtype=odt)
    flat = a.reshape(-1)  # a view when contiguous
    out = np.empty(flat.size, dtype=odt)
    integer = a.dtype.kind in "biu" and vmin.is_integer() and vmax.is_integer()
    if integer:
        lo, hi = int(vmin), int(vmax)
        rng = hi - lo
        info = np.iinfo(a.dtype) if a.dtype.kind != "b" else np.iinfo(np.uint8)
        span = max(abs(int(info.min) - lo), abs(int(info.max) - lo))
        if rng * nbins < 2**31 and span < 2**31:
            wdt = np.int32
        elif rng * nbins < 2**62:
            wdt = np.int64
        else:
            integer = False
    if integer:
        for s in range(0, flat.size, _CHUNK):
            x = flat[s:s + _CHUNK].astype(wdt)
            x -= lo
            np.clip(x, 0, rng, out=x)
            x *= nbins
            x //= rng
            np.minimum(x, nbins - 1, out=x)
            out[s:s + _CHUNK] = x
    else:
        scale = np.float32(nbins / (vmax - vmin))
        for s in range(0, flat.size, _CHUNK):
            x = flat[s:s + _CHUNK].astype(np.float32)
            x -= np.float32(vmin)
            x *= scale
            np.floor(x, out=x)
            np.clip(x, 0, nbins - 1, out=x)  # also maps +-inf; NaN stays NaN -> see below
            x[np.isnan(x)] = 0
            out[s:s + _CHUNK] = x
    return out.reshape(a.shape)
