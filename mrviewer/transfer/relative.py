"""Volume-relative transfer functions: presets defined on the volume's own intensity distribution.

Owns :class:`ForegroundAnchors` and the resolution of a relative TF for a volume (:func:`resolve_for`).

MR has no absolute unit: the same tissue is 40 on one scanner and 900 on another, so a preset in
fixed values (3D Slicer's ``MR-Default`` ramps in from 20) puts one series' background inside its
opacity ramp and another's tissue below it. A *relative* TF (``values == "foreground"``; in JSON
``"values": "foreground"``) gives its control points in a coordinate ``x`` anchored on the volume:

    v = t + x * (p - t)

- ``t``: Otsu's threshold between background and foreground (Otsu 1979; the same threshold as the
  default window, :func:`mrviewer.windowing.foreground_threshold`), so ``x = 0`` separates air and
  noise (``x < 0``) from tissue;
- ``p``: the :data:`UPPER_PERCENTILE` (99.5th) percentile of the voxels above ``t``
  (:func:`mrviewer.windowing.foreground_percentiles`), so ``x = 1`` is the brightest tissue
  except a 0.5 % tail (vessels, fat, noise spikes).

:func:`resolve_for` maps every colour and opacity control value of a relative TF through that
equation for one volume and returns an ordinary absolute TF (``values == "absolute"``);
absolute TFs (the CT presets, in HU) pass through unchanged. Because ``t`` and ``p`` follow any
linear change of the intensities (``a * v + b``, ``a > 0``: Otsu's threshold on a fixed number of
bins over the value range, and percentiles, are both equivariant), a relative preset resolved for
the rescaled volume is the original resolution rescaled the same way: the image does not depend
on the scanner's scale. A volume whose foreground is empty (a constant volume) has ``p = t``; its
span ``p - t`` is then taken as one unit of the data (every voxel lies at ``x = 0``).

``TransferFunction.shifted`` applies to the resolved TF, so ``--tf-shift`` stays in units of the
data after resolution (the CLI resolves first, then shifts).

References
----------
Otsu, N. (1979). A threshold selection method from gray-level histograms. IEEE Trans. SMC 9(1).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..windowing import foreground_percentiles, foreground_threshold
from .model import TransferFunction

__all__ = [
    "FOREGROUND",
    "UPPER_PERCENTILE",
    "DEFAULT_RELATIVE_PRESET",
    "ForegroundAnchors",
    "foreground_anchors",
    "resolve_for",
    "is_relative",
]

#: ``TransferFunction.values`` (and the JSON ``"values"``) of a volume-relative TF.
FOREGROUND = "foreground"
#: The percentile of the foreground (voxels above Otsu's threshold) where ``x = 1``.
UPPER_PERCENTILE = 99.5
#: The preset mrviewer takes for data not in HU (MR, or no unit): relative, so it fits any scale.
DEFAULT_RELATIVE_PRESET = "mr-auto"


@dataclass(frozen=True)
class ForegroundAnchors:
    """The two values a relative TF is anchored on: ``x = 0`` at ``threshold``, ``x = 1`` at ``upper``."""

    threshold: float
    upper: float

    @property
    def span(self) -> float:
        """``upper - threshold``; one unit of the data where the foreground is empty (``upper <= threshold``)."""
        d = self.upper - self.threshold
        return d if d > 0 else 1.0

    def to_values(self, x) -> np.ndarray:
        """Absolute values of relative coordinates ``x``: ``threshold + x * span`` (float64)."""
        return self.threshold + np.asarray(x, dtype=np.float64) * self.span

    def to_relative(self, values) -> np.ndarray:
        """Relative coordinates of absolute ``values`` (the inverse of :meth:`to_values`)."""
        return (np.asarray(values, dtype=np.float64) - self.threshold) / self.span

    def describe(self) -> str:
        return (f"x = 0 at {self.threshold:.6g} (Otsu threshold), x = 1 at {self.upper:.6g} "
                f"({UPPER_PERCENTILE:g}th percentile of the foreground)")


def _voxels(volume):
    """The voxel array of a :class:`~mrviewer.volume.Volume` or of an array itself, as it is: a lazy
    store or a memory map is not read whole here (:func:`~mrviewer.windowing.sample_voxels` reads only
    its sample; ``np.asarray`` of a 2 GiB Zarr array held twice its size, issue 23). Anything without
    a shape (a nested list) becomes an array."""
    vox = getattr(volume, "voxels", volume)
    return vox if hasattr(vox, "shape") and hasattr(vox, "dtype") else np.asarray(vox)


def foreground_anchors(volume) -> ForegroundAnchors:
    """The anchors of ``volume`` (a Volume or a voxel array): Otsu's ``t`` and the foreground's
    :data:`UPPER_PERCENTILE` percentile (both on the strided sample of :mod:`mrviewer.windowing`)."""
    vox = _voxels(volume)
    if int(np.prod(vox.shape, dtype=np.int64)) == 0:
        raise ValueError("an empty volume has no intensity distribution to anchor a relative TF on")
    t = foreground_threshold(vox)
    upper = float(foreground_percentiles(vox, [UPPER_PERCENTILE], threshold=t)[0])
    return ForegroundAnchors(float(t), upper)


def is_relative(tf: TransferFunction) -> bool:
    """True for a TF whose control values are relative to a volume (``values == "foreground"``)."""
    return tf.values == FOREGROUND


def resolve_for(tf: TransferFunction, volume, anchors: ForegroundAnchors | None = None) -> TransferFunction:
    """``tf`` with its control values in the units of ``volume`` (a Volume or a voxel array).

    A relative TF's values ``x`` become ``t + x * (p - t)`` (module docstring) and ``values``
    becomes ``"absolute"``; name, colours, opacities and shading are kept, and the description
    records the anchors. An absolute TF is returned as it is. ``anchors`` (from
    :func:`foreground_anchors`) saves computing them again for the same volume.
    """
    if not is_relative(tf):
        return tf
    a = anchors if anchors is not None else foreground_anchors(volume)

    def move(points):
        p = np.array(points, dtype=np.float64)
        p[:, 0] = a.to_values(p[:, 0])
        return p

    desc = f"{tf.description} Resolved for this volume: {a.describe()}.".strip()
    return replace(tf, color=move(tf.color), opacity=move(tf.opacity), values="absolute", description=desc)
