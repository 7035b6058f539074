"""Transfer functions (TFs): control points over the value axis, baked lookup tables, visibility.

:mod:`mrviewer.transfer.model` holds the :class:`TransferFunction` model (evaluation, LUT baking,
eq. 3.1's :func:`correct_opacity`, exact opacity > 0 intervals, block visibility, the TF's binary
histogram and :func:`bin_index`); :mod:`mrviewer.transfer.presets` the preset library
(``presets/*.json`` and 3D Slicer's XML presets, :func:`load_preset`, :func:`list_presets`).
Every public name of both is re-exported here: ``from mrviewer.transfer import X`` works.
"""
from __future__ import annotations

from .model import TransferFunction, bin_index, correct_opacity
from .presets import (SLICER_SOURCE, SLICER_XML, list_presets, load_preset, load_slicer_presets,
                      preset_from_json_file)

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
