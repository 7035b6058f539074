"""The :class:`TransferFunction` model: control points, evaluation, baked LUTs, visibility, eq. 3.1.

Owns :class:`TransferFunction` (a value: read-only points, new ones by ``dataclasses.replace`` or
:meth:`~TransferFunction.shifted`) and :func:`correct_opacity`.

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

The preset library (JSON presets, 3D Slicer's XML) is :mod:`mrviewer.transfer.presets`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .points import as_float, check_points, checked_range, interp_right, json_number

__all__ = [
    "TransferFunction",
    "correct_opacity",
    "VALUE_AXES",
]

#: What a TF's control values are: ``"absolute"`` (the data's unit: HU for CT) or ``"foreground"``
#: (the relative coordinate of :mod:`mrviewer.transfer.relative`, resolved per volume).
VALUE_AXES = ("absolute", "foreground")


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
    values : str
        What the control values are (:data:`VALUE_AXES`): ``"absolute"`` (default), values in the
        data's unit; ``"foreground"``, the volume-relative coordinate ``x`` of
        :mod:`mrviewer.transfer.relative` (``x = 0`` at the volume's Otsu threshold, ``x = 1`` at its
        foreground's 99.5th percentile). A relative TF is resolved to an absolute one for a volume
        (:func:`~mrviewer.transfer.relative.resolve_for`) before it is baked or rendered.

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
    values: str = "absolute"

    def __post_init__(self) -> None:
        if self.values not in VALUE_AXES:
            raise ValueError(f"TF '{self.name}' values '{self.values}' must be one of {', '.join(VALUE_AXES)}")
        self.color = check_points(self.color, 4, f"TF '{self.name}' color")
        self.opacity = check_points(self.opacity, 2, f"TF '{self.name}' opacity")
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
        p = check_points(points, 5, f"TF '{name}' points")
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
                and self.description == other.description
                and self.values == other.values)

    __hash__ = None

    @property
    def shading(self) -> dict:
        """``{"shade", "ambient", "diffuse", "specular", "specular_power"}``."""
        return {"shade": self.shade, "ambient": self.ambient, "diffuse": self.diffuse,
                "specular": self.specular, "specular_power": self.specular_power}

    def same_function(self, other: "TransferFunction") -> bool:
        """True when colour, opacity, shading and unit distance are equal (names and sources may differ)."""
        return (np.array_equal(self.color, other.color) and np.array_equal(self.opacity, other.opacity)
                and self.shading == other.shading and self.unit_distance_mm == other.unit_distance_mm
                and self.values == other.values)

    def ramp_centre(self) -> float:
        """The centre that :meth:`shifted` scales about: the middle of the hull of the values where
        opacity > 0 (:meth:`positive_intervals`), clipped to the control values' range (an opacity
        held beyond the last point counts up to that point); the middle of all control values
        when the TF is transparent everywhere."""
        pts = np.concatenate([self.color[:, 0], self.opacity[:, 0]])
        first, last = float(pts.min()), float(pts.max())
        iv = self.positive_intervals()
        if not iv:
            return 0.5 * (first + last)
        lo = min(max(iv[0][0], first), last)
        hi = max(min(iv[-1][1], last), first)
        return 0.5 * (lo + hi)

    def shifted(self, shift: float = 0.0, scale: float = 1.0) -> "TransferFunction":
        """The same TF moved along the value axis: 3D Slicer's "Shift", with a window-width scale.

        Every control value ``v`` becomes ``c + (v - c) * scale + shift`` with ``c`` =
        :meth:`ramp_centre`, so ``shifted(s, k).evaluate(c + (v - c) k + s) == evaluate(v)``:
        ``shift`` moves the ramps by that many units of the data (HU for CT), ``scale`` > 1 widens
        them about their centre and < 1 narrows them (window/level for the grey-scale views).
        Colours, opacities and shading are unchanged; the name records the change. On a relative
        TF (``values == "foreground"``) the shift is in its relative coordinate; resolve it first
        (:func:`~mrviewer.transfer.relative.resolve_for`) to shift in units of the data, as the CLI does.
        """
        shift, scale = float(shift), float(scale)
        if not math.isfinite(shift):
            raise ValueError(f"TF shift must be a finite number, got {shift}")
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"TF scale must be a finite number > 0, got {scale}")
        if shift == 0.0 and scale == 1.0:
            return self
        c = self.ramp_centre()

        def move(points):
            p = np.array(points, dtype=np.float64)
            p[:, 0] = c + (p[:, 0] - c) * scale + shift
            return p

        label = [f"shift {shift:+g}"] * (shift != 0.0) + [f"scale {scale:g}"] * (scale != 1.0)
        return replace(self, name=f"{self.name} ({', '.join(label)})", color=move(self.color),
                       opacity=move(self.opacity))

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
            out[..., c] = interp_right(x, self.color[:, 0], self.color[:, c + 1])
        out[..., 3] = interp_right(x, self.opacity[:, 0], self.opacity[:, 1])
        return out

    def opacity_at(self, values) -> np.ndarray:
        """Opacity only (float64), same semantics as :meth:`evaluate`."""
        x = np.asarray(values, dtype=np.float64)
        return interp_right(x, self.opacity[:, 0], self.opacity[:, 1])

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
        that step (only valid for a fixed step length). A relative TF (``values == "foreground"``)
        has no table until it is resolved for a volume: ValueError.
        """
        if self.values != "absolute":
            raise ValueError(f"TF '{self.name}' is relative to a volume's intensities (values '{self.values}'): "
                             f"resolve it for the volume first (mrviewer.transfer.resolve_for)")
        size = int(size)
        if size < 1:
            raise ValueError("size must be >= 1")
        vmin, vmax = checked_range(vmin, vmax)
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
        # open (or +inf) -- _meets_positive() (so visible() and opaque_bins()) relies on it.
        return out

    @staticmethod
    def _meets_positive(iv: list, start: np.ndarray, stop: np.ndarray, stop_closed: bool) -> np.ndarray:
        """Per range ``[start, stop]`` (``stop_closed``) or ``[start, stop)``: does it meet one of ``iv``?

        The one interval search behind :meth:`visible` (closed blocks) and :meth:`opaque_bins`
        (half-open bins). ``iv`` is a non-empty :meth:`_compute_intervals` list; ``start`` and
        ``stop`` are float64 arrays of one shape. A range with ``stop < start`` is not rejected
        here (callers that need it check it); NaN gives False.
        """
        lo = np.array([t[0] for t in iv])
        hi = np.array([t[1] for t in iv])
        closed = np.array([t[2] for t in iv])
        # first interval ending after start (his are strictly increasing, all open); the range
        # meets it iff it reaches its lo: stop > lo, or stop == lo with both lo and stop closed
        j = np.searchsorted(hi, start, side="right")
        ok = j < len(iv)
        jc = np.minimum(j, len(iv) - 1)
        l = lo[jc]
        reach = stop > l
        if stop_closed:
            reach = reach | (closed[jc] & (stop >= l))
        return ok & reach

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
        return self._meets_positive(iv, bmin, bmax, stop_closed=True) & (bmax >= bmin)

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
        vmin, vmax = checked_range(vmin, vmax)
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
        # half-open bin [a, b) meets an interval with open hi iff a < hi and b > lo (lo open or closed)
        res = self._meets_positive(iv, a, b, stop_closed=False)
        if not extend_ends:  # the last bin is closed at vmax
            res[-1] = bool(self.visible(a[-1], vmax))
        return res

    # -- serialization ----------------------------------------------------------------------
    def to_json_dict(self) -> dict:
        """A dict in the presets/ JSON format ("points" when colour and opacity share values)."""
        d: dict = {"name": self.name, "modality": self.modality, "description": self.description,
                   "source": self.source, "unit_distance_mm": self.unit_distance_mm,
                   "shading": self.shading}
        if self.values != "absolute":
            d["values"] = self.values
        if np.array_equal(self.color[:, 0], self.opacity[:, 0]):
            d["points"] = [[json_number(v) for v in row] for row in
                           np.column_stack([self.color, self.opacity[:, 1]]).tolist()]
        else:
            d["color"] = [[json_number(v) for v in row] for row in self.color.tolist()]
            d["opacity"] = [[json_number(v) for v in row] for row in self.opacity.tolist()]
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
            p = check_points(d["points"], 5, "'points'")
            color, opacity = p[:, :4], p[:, [0, 4]]
        else:
            missing = [k for k in ("color", "opacity") if k not in d]
            if len(missing) == 2:
                raise ValueError("missing key 'points' (or 'color' and 'opacity')")
            if missing:
                raise ValueError(f"missing key '{missing[0]}'")
            color = check_points(d["color"], 4, "'color'")
            opacity = check_points(d["opacity"], 2, "'opacity'")
        shading = d.get("shading", {})
        if not isinstance(shading, dict):
            raise ValueError("'shading' must be an object")
        unknown = set(shading) - {"shade", "ambient", "diffuse", "specular", "specular_power"}
        if unknown:
            raise ValueError(f"unknown key(s) in 'shading': {', '.join(sorted(unknown))}")
        for k in ("ambient", "diffuse", "specular", "specular_power"):
            if k in shading:
                kw[k] = as_float(shading[k], f"shading.{k}")
        if "shade" in shading:
            if not isinstance(shading["shade"], (bool, int)):
                raise ValueError("shading.shade must be true or false")
            kw["shade"] = bool(shading["shade"])
        if "unit_distance_mm" in d:
            kw["unit_distance_mm"] = as_float(d["unit_distance_mm"], "unit_distance_mm")
        for k in ("modality", "source", "description", "values"):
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
