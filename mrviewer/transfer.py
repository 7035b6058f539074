"""Transfer functions (TFs): control points over the value axis, baked lookup tables, visibility.

A :class:`TransferFunction` maps a scalar value (HU for CT, the scanner's unit for MR) to colour
and opacity by piecewise-linear interpolation between control points, colour and opacity each
with their own points (as VTK and 3D Slicer do), clamped to the end points beyond the ends.

Opacity convention
------------------
Opacity is **per unit length**: ``alpha`` is the opacity of a slab ``unit_distance_mm``
millimetres thick (VTK's / Slicer's "scalar opacity unit distance"; 1 mm for every bundled
preset and for Slicer's). A ray caster stepping ``step_mm`` corrects each sample with
thesis eq. 3.1, :func:`correct_opacity`::

    alpha_step = 1 - (1 - alpha) ** (step_mm / unit_distance_mm)

Piecewise-linear semantics
--------------------------
Control-point values must be non-decreasing. A value repeated in consecutive points makes a
jump (3D Slicer's presets use them: CT-Lung's -600/-599 is almost one, uCT-Bone-8bit has exact
duplicates). At a jump the function is *right-continuous*: it takes the value of the last point
with that value; just below it, the limit from the left. :meth:`evaluate`, :meth:`lut`,
:meth:`positive_intervals`, :meth:`visible` and :meth:`opaque_bins` all follow these semantics
exactly, so "a block is invisible" means that the renderer's exact TF gives it zero opacity.

Presets
-------
``presets/NAME.json`` (format in ``presets/README.md``) and 3D Slicer's
``presets/slicer_volume_rendering_presets.xml``; :func:`load_preset` finds either by name,
:func:`list_presets` lists them.
"""
from __future__ import annotations

import difflib
import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
import numpy as np

from .errors import InputError

__all__ = [
    "TransferFunction",
    "correct_opacity",
    "bin_index",
    "load_preset",
    "list_presets",
    "load_slicer_presets",
    "preset_from_json_file",
    "SLICER_XML",
    "SLICER_SOURCE",
]

#: File name of 3D Slicer's presets inside the presets folder.
SLICER_XML = "slicer_volume_rendering_presets.xml"
#: ``source`` of TFs read from Slicer's XML.
SLICER_SOURCE = "3D Slicer presets"

_CHUNK = 1 << 20  # elements per chunk in bin_index (bounds the temporaries to a few MB)


# --------------------------------------------------------------------------------------------
# eq. 3.1
# --------------------------------------------------------------------------------------------
def correct_opacity(alpha, step_mm, unit_distance_mm=1.0):
    """Opacity of one ray step of ``step_mm`` mm, given ``alpha`` per ``unit_distance_mm`` (eq. 3.1).

    ``alpha_step = 1 - (1 - alpha) ** (step_mm / unit_distance_mm)``. Vectorized over ``alpha``
    (and broadcast over ``step_mm``); float32 input stays float32, a Python scalar gives a float.
    ``alpha`` is clipped to [0, 1]; alpha = 1 stays 1 for any positive step, a zero step gives 0.
    """
    if np.any(np.asarray(unit_distance_mm) <= 0):
        raise ValueError("unit_distance_mm must be > 0")
    if np.any(np.asarray(step_mm) < 0):
        raise ValueError("step_mm must be >= 0")
    a = np.asarray(alpha)
    out_dtype = a.dtype if a.dtype.kind == "f" else np.float64
    a64 = np.clip(a.astype(np.float64, copy=False), 0.0, 1.0)
    ratio = np.asarray(step_mm, dtype=np.float64) / np.asarray(unit_distance_mm, dtype=np.float64)
    out = 1.0 - np.power(1.0 - a64, ratio)
    if np.ndim(out) == 0 and np.ndim(alpha) == 0 and not isinstance(alpha, np.ndarray):
        return float(out)
    return np.asarray(out, dtype=out_dtype)


# --------------------------------------------------------------------------------------------
# bin mapping shared with the block histograms (mrviewer/blocking.py)
# --------------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------------
# piecewise-linear helpers
# --------------------------------------------------------------------------------------------
def _value_range(vmin, vmax) -> tuple[float, float]:
    """(vmin, vmax) as floats; ValueError when vmax < vmin."""
    vmin, vmax = float(vmin), float(vmax)
    if vmax < vmin:
        raise ValueError(f"vmax ({vmax}) < vmin ({vmin})")
    return vmin, vmax


def _interp_right(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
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


def _check_points(arr, ncols: int, what: str) -> np.ndarray:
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
# TransferFunction
# --------------------------------------------------------------------------------------------
@dataclass(eq=False)
class TransferFunction:
    """A 1-D transfer function: colour and opacity control points plus shading parameters.

    Parameters
    ----------
    name : str
    color : ndarray (N, 4)
        Rows ``(value, r, g, b)``, r, g, b in [0, 1], values non-decreasing.
    opacity : ndarray (M, 2)
        Rows ``(value, alpha)``, alpha in [0, 1] per ``unit_distance_mm``, values non-decreasing.
    ambient, diffuse, specular, specular_power, shade
        Phong shading parameters (VTK / Slicer meaning).
    unit_distance_mm : float
        Ray length (mm) that ``alpha`` is defined for; see :func:`correct_opacity`.
    modality : str
        "CT", "MR", "US"...: what value axis the points are meant for.
    source : str
        Where it came from, e.g. "mrviewer" or "3D Slicer presets".
    description : str
        One line for humans.

    Slicer's ``gradientOpacity`` is not represented (ignored on import).

    The point arrays are validated, copied to float64 and made read-only: treat a TF as a value
    and derive new ones with ``dataclasses.replace`` (which validates again).
    """

    name: str
    color: np.ndarray
    opacity: np.ndarray
    ambient: float = 0.1
    diffuse: float = 0.9
    specular: float = 0.2
    specular_power: float = 10.0
    shade: bool = True
    unit_distance_mm: float = 1.0
    modality: str = "CT"
    source: str = ""
    description: str = ""

    def __post_init__(self) -> None:
        self.color = _check_points(self.color, 4, f"TF '{self.name}' color")
        self.opacity = _check_points(self.opacity, 2, f"TF '{self.name}' opacity")
        self.color.setflags(write=False)
        self.opacity.setflags(write=False)
        for k in ("ambient", "diffuse", "specular", "specular_power", "unit_distance_mm"):
            v = float(getattr(self, k))
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"TF '{self.name}': {k} = {v:g} must be a finite number >= 0")
            setattr(self, k, v)
        if self.unit_distance_mm <= 0:
            raise ValueError(f"TF '{self.name}': unit_distance_mm must be > 0")
        self.shade = bool(self.shade)

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_points(cls, name: str, points, **kwargs) -> "TransferFunction":
        """From rows ``(value, r, g, b, opacity)`` (the design card's format); kwargs as the class."""
        p = _check_points_5(points, f"TF '{name}' points")
        return cls(name=name, color=p[:, :4], opacity=p[:, [0, 4]], **kwargs)

    def __eq__(self, other) -> bool:
        if not isinstance(other, TransferFunction):
            return NotImplemented
        return (self.name == other.name
                and np.array_equal(self.color, other.color)
                and np.array_equal(self.opacity, other.opacity)
                and self.shading == other.shading
                and self.unit_distance_mm == other.unit_distance_mm
                and self.modality == other.modality
                and self.source == other.source
                and self.description == other.description)

    __hash__ = None

    @property
    def shading(self) -> dict:
        """``{"shade", "ambient", "diffuse", "specular", "specular_power"}``."""
        return {"shade": self.shade, "ambient": self.ambient, "diffuse": self.diffuse,
                "specular": self.specular, "specular_power": self.specular_power}

    def same_function(self, other: "TransferFunction") -> bool:
        """True when colour, opacity, shading and unit distance are equal (names and sources may differ)."""
        return (np.array_equal(self.color, other.color) and np.array_equal(self.opacity, other.opacity)
                and self.shading == other.shading and self.unit_distance_mm == other.unit_distance_mm)

    # -- evaluation -----------------------------------------------------------------------
    def evaluate(self, values) -> np.ndarray:
        """RGBA (float32, shape ``values.shape + (4,)``) by piecewise-linear interpolation.

        Colour and opacity are interpolated separately over their own points, clamped to the
        end points beyond the ends, right-continuous at repeated values. Computed in float64:
        meant for tables and block statistics; bake :meth:`lut` for whole volumes.
        """
        x = np.asarray(values, dtype=np.float64)
        out = np.empty(x.shape + (4,), dtype=np.float32)
        for c in range(3):
            out[..., c] = _interp_right(x, self.color[:, 0], self.color[:, c + 1])
        out[..., 3] = _interp_right(x, self.opacity[:, 0], self.opacity[:, 1])
        return out

    def opacity_at(self, values) -> np.ndarray:
        """Opacity only (float64), same semantics as :meth:`evaluate`."""
        x = np.asarray(values, dtype=np.float64)
        return _interp_right(x, self.opacity[:, 0], self.opacity[:, 1])

    def lut(self, vmin: float, vmax: float, size: int = 4096, step_mm: float | None = None) -> np.ndarray:
        """Baked RGBA table, shape (size, 4) float32, sampled at texel centres over [vmin, vmax].

        Texel ``i`` holds ``evaluate(vmin + (i + 0.5) / size * (vmax - vmin))``. Upload it as a
        1-D (or size x 1 2-D) texture with GL_LINEAR filtering and GL_CLAMP_TO_EDGE; then for a
        value ``v`` the texture coordinate is the normalized value itself::

            s = (v - vmin) / (vmax - vmin)          // no half-texel scale/bias needed

        because GL_LINEAR puts texel i's centre at s = (i + 0.5) / size, exactly where it was
        sampled; between centres GL interpolates linearly, and within half a texel of either
        end (s < 0.5/size or s > 1 - 0.5/size, and outside [0, 1]) edge clamping returns the
        end texel. (A table sampled at ``vmin + i/(size-1)*(vmax-vmin)`` would instead need
        ``s = (u * (size - 1) + 0.5) / size``.) The table approximates the exact TF to within
        one texel width ``(vmax - vmin) / size`` around each control point.

        Alpha is per ``unit_distance_mm``; with ``step_mm`` it is pre-corrected by eq. 3.1 for
        that step (only valid for a fixed step length).
        """
        size = int(size)
        if size < 1:
            raise ValueError("size must be >= 1")
        vmin, vmax = _value_range(vmin, vmax)
        x = vmin + (np.arange(size, dtype=np.float64) + 0.5) / size * (vmax - vmin)
        table = self.evaluate(x)
        if step_mm is not None:
            table[:, 3] = correct_opacity(table[:, 3], step_mm, self.unit_distance_mm)
        return table

    # -- visibility -------------------------------------------------------------------------
    @property
    def _intervals(self) -> list[tuple[float, float, bool]]:
        return self._compute_intervals()

    def _compute_intervals(self) -> list[tuple[float, float, bool]]:
        """Maximal intervals where opacity > 0 as ``(lo, hi, lo_closed)``; ``hi`` is always open."""
        xs = self.opacity[:, 0]
        al = self.opacity[:, 1]
        n = xs.shape[0]
        # distinct values and the function's value there (right-continuous: the last duplicate)
        ux, first = np.unique(xs, return_index=True)
        last = np.r_[first[1:], n] - 1
        # Pieces in order: (-inf, X0), {X0}, (X0, X1), {X1}, ..., {Xk}, (Xk, inf),
        # each (left, right, left_closed, positive).
        pieces = [(-math.inf, float(ux[0]), False, al[0] > 0)]
        for k in range(ux.shape[0]):
            X = float(ux[k])
            pieces.append((X, X, True, al[last[k]] > 0))
            if k + 1 < ux.shape[0]:
                # open segment between the last point at X and the first at the next value
                a0 = al[last[k]]
                a1 = al[first[k + 1]]
                pieces.append((X, float(ux[k + 1]), False, max(a0, a1) > 0))
        pieces.append((float(ux[-1]), math.inf, False, al[-1] > 0))
        out: list[tuple[float, float, bool]] = []
        cur = None
        for left, right, lclosed, pos in pieces:
            if pos:
                if cur is None:
                    cur = [left, right, lclosed]
                else:
                    cur[1] = right
            elif cur is not None:
                out.append((cur[0], cur[1], cur[2]))
                cur = None
        if cur is not None:
            out.append((cur[0], cur[1], cur[2]))
        # Right-continuity means a positive run never ends on a point piece, so every hi is
        # open (or +inf) -- visible() relies on it.
        return out

    def positive_intervals(self) -> list[tuple[float, float]]:
        """The maximal value intervals ``(lo, hi)`` where opacity > 0, exact from the control points.

        ``hi`` is excluded (opacity is 0 there) or ``+inf``; ``lo`` is excluded too -- where the
        opacity ramps up from 0 at ``lo`` -- unless opacity jumps at ``lo`` (a repeated control
        value; see :meth:`positive_intervals_detailed`), or is ``-inf``. Ends clamped with
        opacity > 0 extend to -inf / +inf. Sorted and disjoint.
        """
        return [(lo, hi) for lo, hi, _ in self._intervals]

    def positive_intervals_detailed(self) -> list[tuple[float, float, bool]]:
        """As :meth:`positive_intervals` with a third item: True when ``lo`` itself has opacity > 0."""
        return list(self._intervals)

    def visible(self, block_min, block_max) -> np.ndarray:
        """Per block: does some value in [block_min, block_max] have opacity > 0? (bool ndarray)

        Vectorized over broadcastable arrays of per-block minima and maxima (any numeric dtype).
        Exact: a block whose maximum equals the value where an opacity ramp starts from 0 is
        invisible; one whose minimum equals the value where a ramp reaches 0 is invisible.
        NaN gives False.
        """
        bmin = np.asarray(block_min, dtype=np.float64)
        bmax = np.asarray(block_max, dtype=np.float64)
        bmin, bmax = np.broadcast_arrays(bmin, bmax)
        iv = self._intervals
        if not iv:
            return np.zeros(bmin.shape, dtype=bool)
        lo = np.array([t[0] for t in iv])
        hi = np.array([t[1] for t in iv])
        closed = np.array([t[2] for t in iv])
        # first interval ending after bmin (his are strictly increasing, all open)
        j = np.searchsorted(hi, bmin, side="right")
        ok = j < len(iv)
        jc = np.minimum(j, len(iv) - 1)
        l = lo[jc]
        reach = (bmax > l) | (closed[jc] & (bmax >= l))
        return ok & reach & (bmax >= bmin)

    def opaque_bins(self, vmin: float, vmax: float, nbins: int = 1024, extend_ends: bool = False) -> np.ndarray:
        """The TF's binary histogram: which of ``nbins`` bins over [vmin, vmax] hold a value with opacity > 0.

        Bin ``k`` covers ``[vmin + k*w, vmin + (k+1)*w)``, ``w = (vmax - vmin)/nbins``; the last bin
        includes ``vmax`` (the mapping of :func:`bin_index`). With ``extend_ends`` the first bin
        also covers everything below vmin and the last everything above vmax, matching
        :func:`bin_index`'s clamping of out-of-range values. ``vmax == vmin``: only bin 0 is used
        (it holds the single value vmin), as in :func:`bin_index`.
        """
        nbins = int(nbins)
        if nbins < 1:
            raise ValueError("nbins must be >= 1")
        vmin, vmax = _value_range(vmin, vmax)
        if vmax == vmin:  # bin_index puts everything in bin 0
            res = np.zeros(nbins, dtype=bool)
            res[0] = bool(self._intervals) if extend_ends else bool(self.visible(vmin, vmin))
            return res
        k = np.arange(nbins + 1, dtype=np.float64)
        edges = vmin + (k * (vmax - vmin)) / nbins
        edges[-1] = vmax
        a = edges[:-1].copy()
        b = edges[1:].copy()
        if extend_ends:
            a[0] = -math.inf
            b[-1] = math.inf
        iv = self._intervals
        if not iv:
            return np.zeros(nbins, dtype=bool)
        lo = np.array([t[0] for t in iv])
        hi = np.array([t[1] for t in iv])
        # half-open bin [a, b) meets an interval with open hi iff a < hi and b > lo (lo open or closed)
        j = np.searchsorted(hi, a, side="right")
        ok = j < len(iv)
        jc = np.minimum(j, len(iv) - 1)
        res = ok & (b > lo[jc])
        if not extend_ends:  # the last bin is closed at vmax
            res[-1] = bool(self.visible(a[-1], vmax))
        return res

    # -- serialization ----------------------------------------------------------------------
    def to_json_dict(self) -> dict:
        """A dict in the presets/ JSON format ("points" when colour and opacity share values)."""
        d: dict = {"name": self.name, "modality": self.modality, "description": self.description,
                   "source": self.source, "unit_distance_mm": self.unit_distance_mm,
                   "shading": self.shading}
        if np.array_equal(self.color[:, 0], self.opacity[:, 0]):
            d["points"] = [[_num(v) for v in row] for row in
                           np.column_stack([self.color, self.opacity[:, 1]]).tolist()]
        else:
            d["color"] = [[_num(v) for v in row] for row in self.color.tolist()]
            d["opacity"] = [[_num(v) for v in row] for row in self.opacity.tolist()]
        return d

    @classmethod
    def from_json_dict(cls, d: dict, default_name: str | None = None) -> "TransferFunction":
        """From the presets/ JSON format; raises ValueError naming the problem (KeyError-free)."""
        if not isinstance(d, dict):
            raise ValueError("top level must be a JSON object")
        name = d.get("name", default_name)
        if not isinstance(name, str) or not name:
            raise ValueError("missing key 'name'")
        kw: dict = {}
        if "points" in d:
            if "color" in d or "opacity" in d:
                raise ValueError("give either 'points' or 'color' + 'opacity', not both")
            p = _check_points_5(d["points"], "'points'")
            color, opacity = p[:, :4], p[:, [0, 4]]
        else:
            missing = [k for k in ("color", "opacity") if k not in d]
            if len(missing) == 2:
                raise ValueError("missing key 'points' (or 'color' and 'opacity')")
            if missing:
                raise ValueError(f"missing key '{missing[0]}'")
            color = _check_points(d["color"], 4, "'color'")
            opacity = _check_points(d["opacity"], 2, "'opacity'")
        shading = d.get("shading", {})
        if not isinstance(shading, dict):
            raise ValueError("'shading' must be an object")
        unknown = set(shading) - {"shade", "ambient", "diffuse", "specular", "specular_power"}
        if unknown:
            raise ValueError(f"unknown key(s) in 'shading': {', '.join(sorted(unknown))}")
        for k in ("ambient", "diffuse", "specular", "specular_power"):
            if k in shading:
                kw[k] = _as_float(shading[k], f"shading.{k}")
        if "shade" in shading:
            if not isinstance(shading["shade"], (bool, int)):
                raise ValueError("shading.shade must be true or false")
            kw["shade"] = bool(shading["shade"])
        if "unit_distance_mm" in d:
            kw["unit_distance_mm"] = _as_float(d["unit_distance_mm"], "unit_distance_mm")
        for k in ("modality", "source", "description"):
            if k in d:
                if not isinstance(d[k], str):
                    raise ValueError(f"'{k}' must be a string")
                kw[k] = d[k]
        try:
            return cls(name=name, color=color, opacity=opacity, **kw)
        except ValueError as exc:
            # strip the "TF 'x' " prefix: the caller names the file
            msg = str(exc)
            prefix = f"TF '{name}' "
            raise ValueError(msg[len(prefix):] if msg.startswith(prefix) else msg) from None


def _num(v: float):
    """Integral floats as ints in JSON (readability); others unchanged (repr round-trips exactly)."""
    return int(v) if float(v).is_integer() and abs(v) < 2**53 else v


def _as_float(v, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{what} must be a number")
    return float(v)


def _check_points_5(points, what: str) -> np.ndarray:
    p = _check_points(points, 5, what)
    return p


# --------------------------------------------------------------------------------------------
# 3D Slicer presets
# --------------------------------------------------------------------------------------------
def _slicer_numbers(text: str, group: int, what: str) -> np.ndarray:
    toks = text.split()
    if not toks:
        raise ValueError(f"{what} is empty")
    try:
        count = int(float(toks[0]))
        nums = [float(t) for t in toks[1:]]
    except ValueError:
        raise ValueError(f"{what}: not a list of numbers") from None
    if count != len(nums):
        raise ValueError(f"{what}: says {count} numbers but {len(nums)} follow")
    if count == 0 or count % group:
        raise ValueError(f"{what}: {count} numbers is not a whole number of {group}-tuples")
    return np.array(nums, dtype=np.float64).reshape(-1, group)


def _slicer_modality(name: str) -> str:
    prefix = name.split("-", 1)[0].upper()
    return {"CT": "CT", "UCT": "CT", "MR": "MR", "DTI": "MR", "US": "US"}.get(prefix, "OT")


def load_slicer_presets(path) -> dict[str, TransferFunction]:
    """Parse a 3D Slicer volume-rendering presets file (``<VolumeProperty .../>`` elements).

    Each ``VolumeProperty`` gives ``name``, ``scalarOpacity="N v a v a ..."`` and
    ``colorTransfer="N v r g b ..."`` (the leading N counts the numbers that follow), and the
    shading attributes ``ambient diffuse specular specularPower shade``. Slicer's opacity is per
    1 mm (VTK's ScalarOpacityUnitDistance default), so ``unit_distance_mm = 1``.
    ``gradientOpacity``, ``interpolation`` and ``effectiveRange`` are ignored.

    Returns name -> TransferFunction in file order. Raises InputError naming the file (and the
    preset) for an unreadable file or a malformed entry.
    """
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except OSError as exc:
        raise InputError(f"{path}: cannot read Slicer presets ({exc.strerror or exc})") from None
    except ET.ParseError as exc:
        raise InputError(f"{path}: not a valid Slicer presets XML file ({exc})") from None
    out: dict[str, TransferFunction] = {}
    elems = [root] if root.tag == "VolumeProperty" else list(root.iter("VolumeProperty"))
    if not elems:
        raise InputError(f"{path}: no <VolumeProperty> presets in this file")
    for i, el in enumerate(elems):
        a = el.attrib
        name = a.get("name") or f"preset{i + 1}"
        try:
            for key in ("scalarOpacity", "colorTransfer"):
                if key not in a:
                    raise ValueError(f"missing attribute '{key}'")
            opacity = _slicer_numbers(a["scalarOpacity"], 2, "scalarOpacity")
            color = _slicer_numbers(a["colorTransfer"], 4, "colorTransfer")

            def num(key, default):
                return float(a[key]) if key in a else default

            tf = TransferFunction(
                name=name, color=color, opacity=opacity,
                ambient=num("ambient", 0.1), diffuse=num("diffuse", 0.9),
                specular=num("specular", 0.2), specular_power=num("specularPower", 10.0),
                shade=bool(int(float(a.get("shade", "1")))), unit_distance_mm=1.0,
                modality=_slicer_modality(name), source=SLICER_SOURCE)
        except ValueError as exc:
            msg = str(exc)
            prefix = f"TF '{name}' "
            msg = msg[len(prefix):] if msg.startswith(prefix) else msg
            raise InputError(f"{path}: Slicer preset '{name}': {msg}") from None
        out[name] = tf
    return out


# --------------------------------------------------------------------------------------------
# preset lookup
# --------------------------------------------------------------------------------------------
def _presets_dir() -> Path:
    from .resources import presets_dir
    return presets_dir()


def preset_from_json_file(path) -> TransferFunction:
    """Load one JSON preset file; InputError naming the file and the problem when malformed."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"preset file '{path}' not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read preset ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    try:
        return TransferFunction.from_json_dict(d, default_name=path.stem)
    except ValueError as exc:
        raise InputError(f"{path}: bad preset: {exc}") from None


def _json_files(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.json"), key=lambda p: p.stem.lower())


def _json_header(path: Path) -> tuple[str, str, str]:
    """(name, source, modality) of a JSON preset without full validation."""
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a readable JSON preset ({exc})") from None
    if not isinstance(d, dict):
        raise InputError(f"{path}: bad preset: top level must be a JSON object")
    return (str(d.get("name", path.stem)), str(d.get("source", "")), str(d.get("modality", "CT")))


def list_presets() -> list[tuple[str, str, str]]:
    """``(name, source, modality)`` of every preset: mrviewer's JSON ones first, then Slicer's.

    A Slicer preset whose name (case-insensitively) is also a JSON preset is listed once, as the
    JSON one, since :func:`load_preset` gives that.
    """
    folder = _presets_dir()
    rows = [_json_header(p) for p in _json_files(folder)]
    taken = {r[0].lower() for r in rows} | {p.stem.lower() for p in _json_files(folder)}
    xml = folder / SLICER_XML
    if xml.is_file():
        for name, tf in load_slicer_presets(xml).items():
            if name.lower() not in taken:
                rows.append((name, tf.source, tf.modality))
    return rows


def _looks_like_path(s: str) -> bool:
    return s.lower().endswith(".json") or "/" in s or "\\" in s


def load_preset(name_or_path) -> TransferFunction:
    """A TF from a JSON file path, a mrviewer preset name, or a 3D Slicer preset name.

    Names match exactly first, then case-insensitively; a JSON preset (by file stem or its
    "name") takes precedence over a Slicer preset of the same name. An unknown name raises
    InputError: ``unknown preset 'X'; did you mean 'A' or 'B'? (mrviewer presets lists all)``.
    """
    if isinstance(name_or_path, Path) or _looks_like_path(str(name_or_path)):
        return preset_from_json_file(name_or_path)
    name = str(name_or_path)
    folder = _presets_dir()
    json_files = _json_files(folder)
    # JSON presets, by stem and by declared name
    json_names: dict[str, Path] = {}
    for p in json_files:
        json_names.setdefault(p.stem, p)
    for p in json_files:
        json_names.setdefault(_json_header(p)[0], p)
    xml = folder / SLICER_XML
    slicer = load_slicer_presets(xml) if xml.is_file() else {}

    for exact in (True, False):
        key = name if exact else name.lower()
        for n, p in json_names.items():
            if (n if exact else n.lower()) == key:
                return preset_from_json_file(p)
        for n, tf in slicer.items():
            if (n if exact else n.lower()) == key:
                return tf

    candidates = list(dict.fromkeys(list(json_names) + list(slicer)))
    lowered = {c.lower(): c for c in candidates}
    close = difflib.get_close_matches(name.lower(), list(lowered), n=3, cutoff=0.6)
    # also suggest names that contain the query (e.g. "aaa" -> "CT-AAA")
    if len(close) < 3 and len(name) >= 3:
        for c in lowered:
            if name.lower() in c and c not in close:
                close.append(c)
            if len(close) >= 3:
                break
    if close:
        sugg = [f"'{lowered[c]}'" for c in close]
        hint = sugg[0] if len(sugg) == 1 else ", ".join(sugg[:-1]) + " or " + sugg[-1]
        raise InputError(f"unknown preset '{name}'; did you mean {hint}? (mrviewer presets lists all)")
    raise InputError(f"unknown preset '{name}' (mrviewer presets lists all)")
