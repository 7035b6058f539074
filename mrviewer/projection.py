"""Blend modes: compositing and the three projections (MIP, MinIP, average).

Owns :class:`Projection` (the blend mode with its window and colours: an immutable value, held by the LOD
state's request) and the projections' classification; the blend modes themselves are
:class:`mrviewer.modes.Blend`.

``composite``
    Front-to-back emission-absorption compositing through the TF (thesis eq. 2.5-2.6).
``mip``
    Maximum intensity projection: each ray shows the largest value it meets (Wallis et al.
    1989), the view of contrast-filled vessels in CT and MR angiography.
``minip``
    Minimum intensity projection: the smallest value (airways, emphysema in CT).
``average``
    The mean of the values along the ray (average intensity projection, a synthetic radiograph).

A projection's value ``x`` (the extremum or the mean) is shown grey through a window
(:class:`mrviewer.windowing.Window`, the volume's :func:`~mrviewer.windowing.default_window`
unless one is given), ``g = clip((x - lo) / (hi - lo), 0, 1)``, or coloured by the TF's colour at
``x`` (``colors="tf"``). Rays that meet the volume are opaque; the others show the background.

What a projection makes of the multi-resolution machinery (:func:`classification_tf`): a block
matters to a MIP only where its maximum lies above the window's lower end (below it every value
shows black, the block mean included), to a MinIP only where its minimum lies below the upper end;
to the average every block matters. That is a TF's "visible" (some opacity in the block's
[min, max]), so the LOD selection, the invisible blocks' means and empty-space skipping run on
the stand-in TF :func:`classification_tf` returns. The LOD's costs for MIP and MinIP are the
loss of the block's extremum (:mod:`mrviewer.preprocess.lod.extremum`); for the average, the
grey-level distortion of the stand-in TF (:mod:`mrviewer.preprocess.lod.distortion`).
Empty-space skipping is exact for grey MIP and MinIP (a skipped block could only give black, or
white) and off for the average, to which every sample counts, and for the TF's colours, where every
value has its own colour (their classification is the average's: every block visible).

Reference: Wallis, J. W. et al. (1989). Three-dimensional display in nuclear medicine. IEEE TMI 8(4).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .modes import Blend, ProjectionColors
from .transfer import TransferFunction
from .windowing import Window

__all__ = ["Projection", "classification_tf", "classification"]


@dataclass(frozen=True)
class Projection:
    """A blend mode with the window (and colouring) of a projection; ``window`` None: the default."""

    blend: Blend = Blend.COMPOSITE
    window: Window | None = None
    colors: ProjectionColors = ProjectionColors.GREY

    def __post_init__(self):
        object.__setattr__(self, "blend", Blend.parse(self.blend))
        object.__setattr__(self, "colors", ProjectionColors.parse(self.colors))

    @property
    def is_projection(self) -> bool:
        return self.blend.is_projection

    @property
    def code(self) -> int:
        """The GLSL's ``u_blend``."""
        return self.blend.code


def classification_tf(blend: str, window: Window, value_range) -> TransferFunction:
    """The stand-in TF that decides block visibility, means and skipping for a projection.

    * ``mip``: opacity 0 up to the window's ``lo``, rising above it: a block is visible where
      its maximum exceeds ``lo``;
    * ``minip``: opacity falling to 0 at ``hi``: visible where its minimum is below ``hi``;
    * ``average``: opacity 1 everywhere: every block is visible.

    Its colour is the grey ramp of the window, so its TF-space distortion is the grey-level error
    (the average's LOD cost).
    """
    vmin, vmax = (float(v) for v in value_range)
    lo, hi = window.lo, window.hi
    a, b = min(lo, vmin) - 1.0, max(hi, vmax) + 1.0           # end points past both ranges
    grey = np.array([[a, 0, 0, 0], [lo, 0, 0, 0], [hi, 1, 1, 1], [b, 1, 1, 1]], dtype=np.float64)
    blend = Blend.parse(blend)
    if blend is Blend.MIP:
        opacity = [[a, 0.0], [lo, 0.0], [max(hi, np.nextafter(lo, np.inf)), 1.0], [b, 1.0]]
    elif blend is Blend.MINIP:
        opacity = [[a, 1.0], [min(lo, np.nextafter(hi, -np.inf)), 1.0], [hi, 0.0], [b, 0.0]]
    elif blend is Blend.AVERAGE:
        opacity = [[a, 1.0], [b, 1.0]]
    else:
        raise ValueError(f"classification_tf is for the projections {', '.join(Blend.projections())} (got {blend!r})")
    return TransferFunction(name=f"{blend} {window.describe()}", color=grey, opacity=np.array(opacity),
                            shade=False, modality="OT", source="mrviewer.projection",
                            description=f"block classification of the {blend} projection")


def classification(projection: Projection, tf: TransferFunction, value_range) -> TransferFunction:
    """The TF that decides which blocks are visible under ``projection``: ``tf`` itself for
    compositing, else the projection's :func:`classification_tf` (the average's, every block
    visible, for a projection in the TF's colours, where every value has its own colour)."""
    if not projection.is_projection:
        return tf
    blend = projection.blend if projection.colors is ProjectionColors.GREY else Blend.AVERAGE
    return classification_tf(blend, projection.window, value_range)
