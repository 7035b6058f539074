"""What the options make of a volume: the reading, the TF (``--preset``, ``--tf-shift/--tf-scale``),
the blend mode with its window and the crop box.

Owns the translation of parsed options into the library's values -- the Volume, the TF, the
:class:`~mrviewer.projection.Projection`, the :class:`~mrviewer.crop.CropBox` and the
:class:`~mrviewer.preprocess.request.PreprocessRequest` (:func:`request_of`) -- built the same way for every
sub-command. No state.
"""
from __future__ import annotations

import sys

from ..errors import InputError, printable
from ..limits import SPACING_RANGE_MM


def volume_of(args):
    from ..reading import read_volume, sample_path
    path = args.path if args.path is not None else sample_path()
    spacing = None
    if args.spacing is not None:
        lo, hi = SPACING_RANGE_MM
        try:
            spacing = tuple(float(s) for s in args.spacing.split(","))
            if len(spacing) != 3 or not all(lo <= s <= hi for s in spacing):   # NaN fails too
                raise ValueError
        except ValueError:
            raise InputError(f"--spacing '{args.spacing}': give three numbers in mm from {lo:g} to {hi:g}, "
                             f"e.g. --spacing 0.7,0.7,2.5") from None
    return read_volume(path, series=args.series, spacing=spacing)


def tf_of(args, volume):
    """The ``--preset`` (default: CT-Bone for data in HU, else ``mr-auto``, relative to the volume's
    intensities), resolved for ``volume`` (:func:`mrviewer.transfer.resolve_for`), then moved by
    ``--tf-shift`` (units of the data) and ``--tf-scale``; with a one-line warning when a preset made
    for HU meets data that is not in HU (the default never picks one for such data)."""
    from ..transfer import DEFAULT_RELATIVE_PRESET, load_preset
    name = args.preset or ("CT-Bone" if volume.unit == "HU" else DEFAULT_RELATIVE_PRESET)
    tf = load_preset(name, volume=volume).shifted(args.tf_shift, args.tf_scale)
    if tf.modality == "CT" and volume.unit != "HU":
        unit = f"in {volume.unit}" if volume.unit else "without a unit"
        print(f"mrviewer: warning: preset {tf.name} is made for CT values in HU, but {printable(volume.source)} is "
              f"{volume.modality} {unit}: the TF may show nothing or noise; pick a preset for its modality "
              f"(mrviewer presets)", file=sys.stderr)
    return tf


def projection_of(args, volume):
    """The blend mode of ``--blend`` / ``--projection-colors``, with ``--window/--level`` for a projection."""
    from ..modes import Blend
    from ..projection import Projection
    if not Blend.parse(args.blend).is_projection:
        return Projection()
    return Projection(args.blend, grey_window_of(args, volume), args.projection_colors)


def crop_of(args, volume):
    """The ``--crop`` box (:func:`mrviewer.crop.parse_crop`), or None."""
    if args.crop is None:
        return None
    from ..camera import model_matrix
    from ..crop import parse_crop
    return parse_crop(args.crop, model_matrix(volume.shape_xyz, volume.affine))


def grey_window_of(args, volume):
    """The grey-scale window of ``--window W --level L``; either left out comes from the volume's
    default window (:func:`mrviewer.windowing.default_window`)."""
    from ..windowing import Window, default_window
    if args.window is not None and args.level is not None:
        return Window(args.level, args.window)
    auto = default_window(volume)
    return Window(auto.level if args.level is None else args.level, auto.width if args.window is None else args.window)


def request_of(args, volume, view=None):
    """The :class:`~mrviewer.preprocess.request.PreprocessRequest` of the options: ``--lod`` (None: the
    default for ``view``, :meth:`mrviewer.modes.LodStrategy.default`), the blend mode, ``--crop``,
    ``--block`` and ``--no-cache``; ``view`` the camera's, where the command has one."""
    from ..preprocess.request import PreprocessRequest
    return PreprocessRequest(strategy=args.lod, view=view, projection=projection_of(args, volume),
                             crop=crop_of(args, volume), block_size=args.block, use_cache=not args.no_cache)
