"""The colour bar: a legend of the transfer function (or grey-scale window) for a snapshot.

Owns the legend's drawing and layout (:class:`Legend`, the pixel boxes); functions only, no state.

The legend (:func:`legend`) is a strip of two plots over one value axis in the volume's unit
(HU for CT), drawn with matplotlib's Agg backend (no display):

* the *curve* plot: the TF's opacity ``alpha(v)`` (per ``unit_distance_mm``, 0..1) as a line, the
  area under it filled with the TF's colour ``rgb(v)``, so colour and opacity read together;
* the *colour strip* below it: ``rgb(v)`` alone, one sample per pixel column, with the value
  ticks and the unit under it.

For a :class:`~mrviewer.windowing.Window` (the grey-scale views: MIP, MinIP, average) the strip
is the grey ramp ``g(v)`` of the window and the curve is ``g(v)``; the title gives W and L.

The value range shown (:func:`value_range`) is where the TF's control points lie within the
volume's value range, narrowed to where its visible output — ``(r a, g a, b a, a)``, colour
weighted by opacity — changes (so end points such as -3024 / 3071 HU that only hold a constant
do not squash the ramps into a sliver), and widened by :data:`PAD` of that span on each side.
For a window: its ``[lo, hi]``, widened by :data:`PAD`.

The plots sit at whole-pixel boxes (:class:`Legend` gives them), and column ``i`` of the strip
shows the value ``lo + (i + 0.5) / n (hi - lo)`` over its ``n`` columns: tests and callers can
read values back from pixels. :func:`append_legend` puts the legend under an image.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .modes import Blend, ProjectionColors

#: Fraction of the shown span added on each side of the TF's (or window's) span.
PAD = 0.05
#: Smallest legend width (px): below it the tick labels do not fit; narrower images are padded.
MIN_WIDTH = 240


@dataclass
class Legend:
    """A drawn legend: ``image`` (H, W, 4) float32 RGBA; the value range ``lo``..``hi``; the pixel
    boxes ``(x0, y0, x1, y1)`` (top-left origin, x1 / y1 exclusive) of the curve plot and of the
    colour strip; ``unit`` the value axis's label."""

    image: np.ndarray
    lo: float
    hi: float
    curve_box: tuple[int, int, int, int]
    strip_box: tuple[int, int, int, int]
    unit: str = ""

    def column_values(self) -> np.ndarray:
        """The value shown at each pixel column of the plots (``x0 .. x1 - 1``)."""
        x0, _, x1, _ = self.strip_box
        n = x1 - x0
        return self.lo + (np.arange(n) + 0.5) / n * (self.hi - self.lo)

    def curve_row(self, y) -> np.ndarray:
        """The (fractional) pixel row of curve height ``y`` in [0, 1] (0 at the plot's bottom edge)."""
        _, y0, _, y1 = self.curve_box
        return y1 - np.asarray(y, dtype=np.float64) * (y1 - y0)


def _is_window(f) -> bool:
    return hasattr(f, "level") and hasattr(f, "width") and hasattr(f, "apply")


def value_range(f, vmin: float, vmax: float) -> tuple[float, float]:
    """The value range a legend of ``f`` (a TransferFunction or a Window) shows (module docs)."""
    vmin, vmax = float(vmin), float(vmax)
    if _is_window(f):
        lo, hi = f.lo, f.hi
    else:
        pts = np.unique(np.concatenate([f.color[:, 0], f.opacity[:, 0]]))
        inside = pts[(pts > vmin) & (pts < vmax)]
        xs = np.unique(np.concatenate([[vmin, vmax], inside])) if vmax > vmin else pts
        rgba = f.evaluate(xs).astype(np.float64)
        visible = np.concatenate([rgba[:, :3] * rgba[:, 3:4], rgba[:, 3:4]], axis=1)
        change = np.flatnonzero(np.any(np.abs(np.diff(visible, axis=0)) > 1e-6, axis=1))
        if change.size:
            lo, hi = xs[change[0]], xs[change[-1] + 1]
        elif inside.size > 1:
            lo, hi = inside[0], inside[-1]
        else:
            lo, hi = vmin, vmax
    span = hi - lo
    if not span > 0:
        span = max(abs(lo), 1.0)
        lo, hi = lo - 0.5 * span, hi + 0.5 * span
    lo, hi = lo - PAD * span, hi + PAD * span
    if not _is_window(f) and vmax > vmin:
        lo, hi = max(lo, vmin), min(hi, vmax)
    return float(lo), float(hi)


def legend_colors(f, values) -> tuple[np.ndarray, np.ndarray]:
    """(RGB (N, 3), curve (N,)) of ``f`` at ``values``: the TF's colour and opacity, or a window's
    grey ramp as both."""
    if _is_window(f):
        g = f.apply(values).astype(np.float64)
        return np.repeat(g[:, None], 3, axis=1), g
    rgba = f.evaluate(values).astype(np.float64)
    return np.clip(rgba[:, :3], 0, 1), np.clip(rgba[:, 3], 0, 1)


def _text_color(background) -> tuple:
    """Black on a light background, white on a dark or transparent one (Rec. 709 luma)."""
    r, g, b, a = (tuple(background) + (1.0,))[:4]
    luma = 0.2126 * r + 0.7152 * g + 0.0722 * b
    return (0.0, 0.0, 0.0) if a >= 0.5 and luma >= 0.5 else (1.0, 1.0, 1.0)


def legend_size(image_width: int) -> tuple[int, int]:
    """(width, height) of the legend for an image ``image_width`` px wide: that width (at least
    :data:`MIN_WIDTH`) and a height of 30 % of it, 84..300 px."""
    w = max(int(image_width), MIN_WIDTH)
    return w, int(np.clip(round(0.3 * w), 84, 300))


def legend(f, vmin: float, vmax: float, size=None, unit: str = "", background=(0.0, 0.0, 0.0, 1.0),
           title: str | None = None) -> Legend:
    """Draw the legend of ``f`` (a TransferFunction or a Window) for a volume with values
    ``vmin``..``vmax`` in ``unit``; ``size`` (W, H) px, default :func:`legend_size` of 512.

    The legend's background is ``background`` (the snapshot's), its text black or white to
    contrast with it; ``title`` defaults to the TF's name or the window's W/L.
    """
    from matplotlib.figure import Figure          # a Figure on an Agg canvas: no pyplot, no global backend
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.patches import Polygon

    w, h = (int(v) for v in (size or legend_size(512)))
    lo, hi = value_range(f, vmin, vmax)
    ink = _text_color(background)
    font_px = float(np.clip(h / 9.0, 7.0, 16.0))
    fs = font_px * 72.0 / 100.0                    # points at 100 dpi
    # whole-pixel boxes: left/right margins, title, curve, gap, strip, tick labels
    left = int(round(3.2 * font_px)) + 4
    right = int(round(1.5 * font_px))
    top = int(round(1.6 * font_px))
    bottom = int(round(2.9 * font_px))
    strip_h = max(6, int(round(0.14 * h)))
    gap = 2
    curve_h = max(8, h - top - bottom - strip_h - gap)
    x0, x1 = left, w - right
    cy0, cy1 = top, top + curve_h
    sy0, sy1 = cy1 + gap, cy1 + gap + strip_h
    n = x1 - x0

    fig = Figure(figsize=(w / 100.0, h / 100.0), dpi=100)
    fig.patch.set_facecolor(tuple(background))
    canvas = FigureCanvasAgg(fig)

    def axes(y0, y1):
        return fig.add_axes((x0 / w, 1.0 - y1 / h, n / w, (y1 - y0) / h))

    values = lo + (np.arange(n) + 0.5) / n * (hi - lo)
    rgb, curve = legend_colors(f, values)
    face = tuple(0.82 * np.asarray(background[:3], float) + 0.18 * np.array([0.5, 0.5, 0.5])) + (1.0,)

    ax = axes(cy0, cy1)
    ax.set_facecolor(face)
    ax.set_xlim(lo, hi)
    ax.set_ylim(0.0, 1.0)
    fill = ax.imshow(rgb[None], extent=(lo, hi, 0.0, 1.0), aspect="auto", interpolation="nearest", origin="lower")
    poly = Polygon(np.r_[[[lo, 0.0]], np.c_[values, curve], [[hi, 0.0]]], closed=True, transform=ax.transData)
    fill.set_clip_path(poly)
    ax.plot(values, curve, color=ink, linewidth=1.2 * 72 / 100, solid_capstyle="butt")
    ax.set_xticks([])
    ax.set_yticks([0.0, 1.0])
    ax.set_ylabel("grey" if _is_window(f) else "opacity", fontsize=fs, color=ink, labelpad=1)
    name = title if title is not None else (f"W {f.width:g}  L {f.level:g}" if _is_window(f) else f.name)
    ax.set_title(name, fontsize=fs, color=ink, pad=2)

    sx = axes(sy0, sy1)
    sx.imshow(rgb[None], extent=(lo, hi, 0.0, 1.0), aspect="auto", interpolation="nearest", origin="lower")
    sx.set_xlim(lo, hi)
    sx.set_yticks([])
    sx.set_xlabel(unit or "value", fontsize=fs, color=ink, labelpad=1)
    for a in (ax, sx):
        a.tick_params(colors=ink, labelsize=fs, length=max(2.0, fs / 3), pad=1)
        for spine in a.spines.values():
            spine.set_color(ink)
            spine.set_linewidth(0.5)
    sx.xaxis.get_major_locator().set_params(nbins=max(3, n // int(5 * font_px)))
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba(), dtype=np.float32)[:h, :w] / 255.0
    out = np.array(img, dtype=np.float32)
    out[..., :3] *= out[..., 3:4]                  # premultiplied, as the ray caster's images
    return Legend(out, lo, hi, (x0, cy0, x1, cy1), (x0, sy0, x1, sy1), unit)


def legend_function(tf, projection=None, volume=None):
    """What the legend shows for a render: the grey window of a grey-scale projection (MIP,
    MinIP, average: ``projection.blend`` not ``"composite"`` and ``projection.colors`` ``"grey"``;
    its ``window``, else the volume's :func:`~mrviewer.windowing.default_window`), else ``tf``."""
    if projection is None or not Blend.parse(projection.blend).is_projection \
            or ProjectionColors.parse(projection.colors) is not ProjectionColors.GREY:
        return tf
    window = getattr(projection, "window", None)
    if window is None:
        from .windowing import default_window
        window = default_window(volume)
    return window


def volume_legend(f, volume, width: int, background=(0.0, 0.0, 0.0, 1.0)) -> Legend:
    """The legend of ``f`` for ``volume`` (its value range and unit), as wide as an image of ``width``."""
    vmin, vmax = volume.value_range
    return legend(f, vmin, vmax, legend_size(width), unit=volume.unit or "", background=background)


def append_legend(img: np.ndarray, leg: Legend, background=(0.0, 0.0, 0.0, 1.0)) -> np.ndarray:
    """``img`` (H, W, 4) with the legend under it. A legend wider than the image (images under
    :data:`MIN_WIDTH`) centres the image over it, the sides filled with ``background``."""
    h, w = img.shape[:2]
    lh, lw = leg.image.shape[:2]
    width = max(w, lw)
    bg = np.asarray(background, np.float32)
    fill = np.concatenate([bg[:3] * bg[3], bg[3:4]])
    out = np.empty((h + lh, width, 4), np.float32)
    out[:] = fill
    ox = (width - w) // 2
    out[:h, ox:ox + w] = img
    lx = (width - lw) // 2
    out[h:, lx:lx + lw] = leg.image
    return out
