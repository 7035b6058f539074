"""Transfer functions (TFs): control points over the value axis, baked lookup tables, visibility.

The package owns the TF as a value: a :class:`TransferFunction`'s points are read-only and a change makes a
new one; whoever draws holds the one in use (the LOD state, the viewer).

:mod:`mrviewer.transfer.model` holds the :class:`TransferFunction` model (evaluation, LUT baking,
eq. 3.1's :func:`correct_opacity`, exact opacity > 0 intervals, block visibility, the TF's binary
histogram); :mod:`mrviewer.transfer.bins` the value-to-bin mapping it shares with the block
histograms (:func:`bin_index`); :mod:`mrviewer.transfer.presets` the preset library
(``presets/*.json`` and 3D Slicer's XML presets, :func:`load_preset`, :func:`list_presets`);
:mod:`mrviewer.transfer.relative` the presets relative to the volume's intensities (MR: ``x = 0`` at
the Otsu threshold, ``x = 1`` at the foreground's 99.5th percentile; :func:`resolve_for`,
``load_preset(name, volume=vol)``).
Every public name of these is re-exported here: ``from mrviewer.transfer import X`` works. Behind the
model, :mod:`mrviewer.transfer.points` holds the piecewise-linear evaluation and the checks of control
points and JSON numbers (not re-exported).
"""
from __future__ import annotations

from .bins import bin_index
from .model import VALUE_AXES, TransferFunction, correct_opacity
from .presets import (RELATIVE_NOTE, SLICER_SOURCE, SLICER_XML, list_presets, load_preset, load_slicer_presets,
                      preset_from_json_file)
from .relative import (DEFAULT_RELATIVE_PRESET, FOREGROUND, UPPER_PERCENTILE, ForegroundAnchors,
                       foreground_anchors, is_relative, resolve_for)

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
    "RELATIVE_NOTE",
    "VALUE_AXES",
    "FOREGROUND",
    "UPPER_PERCENTILE",
    "DEFAULT_RELATIVE_PRESET",
    "ForegroundAnchors",
    "foreground_anchors",
    "is_relative",
    "resolve_for",
]
