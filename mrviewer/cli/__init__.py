"""Command line: ``mrviewer info | presets | preprocess | snapshot | view | cache``.

Owns the parser (:func:`build_parser`: the sub-commands and their options) and :func:`main`, the one place
where an error becomes the one-line message and the exit status.

Every user error (:class:`mrviewer.errors.InputError`) ends as one line on stderr,
``mrviewer: error: ...``, and exit status 2, without a traceback.

The package: ``arguments`` (argument types, shared option groups), ``scene`` (the volume, TF, blend
mode and crop the options ask for), ``snapshot`` and ``commands`` (the sub-commands).
"""
from __future__ import annotations

import argparse
from contextlib import contextmanager
import os
import sys

from ..errors import InputError
from ..modes import SamplingMode
from .arguments import (Parser, add_backend_arg, add_pre_args, add_view_args, add_volume_args, parse_color,
                        parse_frames, parse_size, parse_slice_spec)
from .commands import cmd_cache, cmd_info, cmd_preprocess, cmd_presets, cmd_view
from .convert import add_convert_args, cmd_convert
from .scene import tf_of
from .snapshot import note_slow_size, cmd_snapshot

__all__ = ["main", "build_parser", "tf_of", "note_slow_size"]


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="mrviewer", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)

    p = sub.add_parser("info", help="print dims, spacing, dtype, value range, modality, unit, orientation")
    add_volume_args(p)
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("presets", help="list the transfer-function presets (mrviewer's and 3D Slicer's)")
    p.set_defaults(func=cmd_presets)

    p = sub.add_parser("preprocess",
                       help="blocking, pyramid, LOD and packing; prints the times and the blocks per level")
    add_volume_args(p)
    add_pre_args(p)
    add_view_args(p)                  # the camera of --lod view
    p.set_defaults(func=cmd_preprocess)

    p = sub.add_parser("cache", help="the pre-processing cache: info (entries, size, limit) or clear")
    p.add_argument("action", choices=("info", "clear"))
    p.set_defaults(func=cmd_cache)

    p = sub.add_parser("convert", help="write the volume as an OME-Zarr multiscale image (NGFF 0.4, Zarr v2, LPS)")
    add_volume_args(p)
    add_convert_args(p)
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("snapshot", help="render one image headless (EGL) to PNG/EXR")
    add_volume_args(p)
    add_pre_args(p)
    p.add_argument("-o", "--output", required=True, help="output image (.png 8-bit RGBA, .exr float RGBA)")
    p.add_argument("--mode", choices=SamplingMode.choices(), default=None,
                   help="sampling: full (the volume as one texture), nb or ii (its blocks at levels of detail); "
                        "default full where the volume fits the budget whole, else ii")
    p.add_argument("--size", type=parse_size, default=(512, 512), help="WxH pixels (default 512x512)")
    add_view_args(p)
    p.add_argument("--background", type=parse_color, default=(0.0, 0.0, 0.0, 1.0),
                   help="black, white, transparent, #rrggbb, r,g,b[,a]")
    p.add_argument("--no-shading", action="store_true", help="no gradient shading")
    add_backend_arg(p)
    p.add_argument("--repeat", action="store_true", help="render twice and report the second (warm) frame time")
    p.add_argument("--labels", action="store_true",
                   help="orientation labels (L/R, A/P, S/I) at the image's edges (mrviewer.orientation)")
    p.add_argument("--colorbar", action="store_true",
                   help="the TF's legend under the image: value axis in the data's unit, opacity curve, colours")
    p.add_argument("--turntable", type=parse_frames, default=None, metavar="N",
                   help="N frames (1..3600) around the volume from --azimuth, elevation kept; -o is an .mp4 "
                        "(H.264) or a folder of PNGs (a name without a suffix)")
    p.add_argument("--slice", type=parse_slice_spec, default=None, metavar="PLANE:INDEX",
                   help="write one MPR slice instead of a render (no GL): axial|coronal|sagittal:INDEX, INDEX an "
                        "integer (axial counts inferior->superior, coronal anterior->posterior, sagittal "
                        "right->left), 'center' or a percentage such as 40%%; radiological orientation "
                        "(mrviewer.mpr), one pixel per finest in-plane spacing")
    p.add_argument("--no-jitter", action="store_true",
                   help="start every ray's samples at the box face (default: a per-pixel jitter against rings)")
    p.set_defaults(func=cmd_snapshot)

    p = sub.add_parser("view", help="desktop viewer: a window with the TF presets, TF editor and LOD report")
    add_volume_args(p)
    add_pre_args(p)
    p.add_argument("--mode", choices=SamplingMode.choices(), default=None,
                   help="sampling of the refined image: full, nb or ii (default full where the volume fits the "
                        "budget whole, else ii)")
    p.add_argument("--size", type=parse_size, default=(1280, 800), help="window WxH (default 1280x800)")
    add_view_args(p)
    p.add_argument("--background", type=parse_color, default=(0.10, 0.10, 0.12, 1.0),
                   help="black, white, #rrggbb, r,g,b (default 0.1,0.1,0.12)")
    p.add_argument("--no-shading", action="store_true", help="start with gradient shading off (key l)")
    p.add_argument("--no-jitter", action="store_true", help="no per-pixel ray-start jitter")
    p.add_argument("--no-interaction-lod", action="store_true",
                   help="render every frame at full quality (default: nb, 2x step, lower resolution while dragging)")
    p.add_argument("--screenshot-dir", default=".", help="folder for the PNGs of keys s / S (default .)")
    p.add_argument("--script", default=None, metavar="FILE",
                   help="JSON list of timed input actions (tests, demos; see mrviewer.viewer.Script)")
    add_backend_arg(p)
    p.set_defaults(func=cmd_view)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    with _scheduler_env(getattr(args, "scheduler", None)):
        return _run(args)


@contextmanager
def _scheduler_env(scheduler):
    """``--scheduler`` as ``$MRVIEWER_DASK_SCHEDULER`` (what preprocess.dask_runner reads) for this
    command only: the caller's environment is restored afterwards (``main`` called from Python)."""
    if not scheduler:
        yield
        return
    from ..preprocess.dask_runner import SCHEDULER_ENV
    old = os.environ.get(SCHEDULER_ENV)
    os.environ[SCHEDULER_ENV] = scheduler
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(SCHEDULER_ENV, None)
        else:
            os.environ[SCHEDULER_ENV] = old


def _run(args) -> int:
    """Run the parsed command: a user error is one line on stderr and exit status 2."""
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"mrviewer: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mrviewer: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of stdout went away (``mrviewer presets | head``): no traceback, and no
        # second error when Python flushes stdout at exit (the Python docs' recipe).
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
