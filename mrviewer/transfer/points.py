"""Piecewise-linear evaluation and control-point / number validation behind :mod:`mrviewer.transfer.model`.

Owns the control-point and JSON-number checks and :func:`interp_right`; no state.
"""
from __future__ import annotations

import numpy as np

__all__ = ["checked_range", "interp_right", "check_points", "json_number", "as_float"]


# --------------------------------------------------------------------------------------------
# piecewise-linear helpers
# --------------------------------------------------------------------------------------------
def checked_range(vmin, vmax) -> tuple[float, float]:
    """(vmin, vmax) as floats; ValueError when vmax < vmin."""
    vmin, vmax = float(vmin), float(vmax)
    if vmax < vmin:
        raise ValueError(f"vmax ({vmax}) < vmin ({vmin})")
    return vmin, vmax


def interp_right(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation, clamped at the ends, right-continuous at repeated ``xp``."""
    n = xp.shape[0]
    if n == 1:
        return np.full(x.shape, fp[0], dtype=np.float64)
    # j = last index with xp[j] <= x; below xp[0] -> -1, clamp to the first segment.
    j = np.searchsorted(xp, x, side="right") - 1
    jj = np.clip(j, 0, n - 2)
    x0 = xp[jj]
    x1 = xp[jj + 1]
    f0 = fp[jj]
    f1 = fp[jj + 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (x - x0) / (x1 - x0)
    res = f0 + np.clip(t, 0.0, 1.0) * (f1 - f0)
    # (x1 == x0 cannot happen inside [xp[0], xp[-1]) since j is the *last* index with xp[j] <= x;
    # only at the clamped ends, handled here.)
    res = np.where(j < 0, fp[0], res)
    res = np.where(j >= n - 1, fp[-1], res)
    return res


def check_points(arr, ncols: int, what: str) -> np.ndarray:
    try:
        a = np.array(arr, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what}: not a table of numbers ({exc})") from None
    if a.ndim == 1 and a.size == ncols:
        a = a.reshape(1, ncols)
    if a.ndim != 2 or a.shape[1] != ncols:
        raise ValueError(f"{what}: expected rows of {ncols} numbers, got shape {a.shape}")
    if a.shape[0] < 1:
        raise ValueError(f"{what}: needs at least one point")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: contains NaN or infinity")
    d = np.diff(a[:, 0])
    if np.any(d < 0):
        k = int(np.argmax(d < 0))
        raise ValueError(f"{what}: values not ascending ({a[k, 0]:g} then {a[k + 1, 0]:g})")
    bad = (a[:, 1:] < 0) | (a[:, 1:] > 1)
    if np.any(bad):
        r, c = np.argwhere(bad)[0]
        label = {2: ("alpha",), 4: ("r", "g", "b"), 5: ("r", "g", "b", "opacity")}[ncols]
        raise ValueError(f"{what}: {label[c]} = {a[r, c + 1]:g} at value {a[r, 0]:g} is outside [0, 1]")
    return a


# --------------------------------------------------------------------------------------------
# JSON values and 5-column point tables (TransferFunction.from_points / the presets/ JSON format)
# --------------------------------------------------------------------------------------------
def json_number(v: float):
    """Integral floats as ints in JSON (readability); others unchanged (repr round-trips exactly)."""
    return int(v) if float(v).is_integer() and abs(v) < 2**53 else v


def as_float(v, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{what} must be a number")
    return float(v)
