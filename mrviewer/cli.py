"""Command line: ``mrviewer info | presets | preprocess | snapshot | view | cache``.

Every user error (:class:`mrviewer.errors.InputError`) ends as one line on stderr,
``mrviewer: error: ...``, and exit status 2, without a traceback.
"""
from __future__ import annotations

import argparse
import math
import os
import sys

from .errors import InputError, printable
from .render.shaders import MODES

#: Voxel spacings outside this range (mm) are refused: 1 nm .. 10 m covers electron microscopy to
#: whole-body CT; beyond it the physical box overflows or the numbers are a typo.
SPACING_RANGE_MM = (1e-6, 1e4)


def _add_volume_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", nargs="?", default=None,
                   help="volume: DICOM folder, .nii/.nii.gz, .nrrd, .mha/.mhd, .vti, .npy "
                        "(default: the embedded sample)")
    p.add_argument("--series", default=None, help="DICOM SeriesInstanceUID to read when a folder holds several")
    p.add_argument("--spacing", default=None,
                   help="voxel spacing 'sx,sy,sz' in mm (required for .npy, overrides nothing else)")


def _read(args):
    from .reading import read_volume, sample_path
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


def cmd_info(args) -> int:
    from .reading import describe
    vol = _read(args)
    print(describe(vol))
    print(f"render backend: {_auto_backend_words()}")
    return 0


def _auto_backend_words() -> str:
    """What ``--backend auto`` runs here (``info``): the backend and the GL, or why there is no GL."""
    from .render.context import create_context
    from .errors import GLUnavailableError
    from .render.raycast import RayCaster
    try:
        ctx = create_context()
    except GLUnavailableError as exc:
        return f"none ({str(exc).split(';')[0]})"
    try:
        rc = RayCaster(ctx)
        words = _backend_words(rc)
        rc.release()
        return words
    finally:
        ctx.release()


def cmd_presets(args) -> int:
    from .transfer import list_presets
    for name, source, modality in list_presets():
        print(f"{name:32s} {modality:4s} {source}")
    return 0


def _tf(args, volume):
    """The ``--preset`` (default: CT-Bone for data in HU, else MR-Default), with a one-line warning
    when a preset made for HU meets data that is not in HU."""
    from .transfer import load_preset
    name = args.preset or ("CT-Bone" if volume.unit == "HU" else "MR-Default")
    tf = load_preset(name).shifted(args.tf_shift, args.tf_scale)
    if tf.modality == "CT" and volume.unit != "HU":
        unit = f"in {volume.unit}" if volume.unit else "without a unit"
        print(f"mrviewer: warning: preset {tf.name} is made for CT values in HU, but {printable(volume.source)} is "
              f"{volume.modality} {unit}: the TF may show nothing or noise; pick a preset for its modality "
              f"(mrviewer presets)", file=sys.stderr)
    return tf


def _budget(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number of megabytes")
    if not v > 0:
        raise argparse.ArgumentTypeError("the budget must be a positive number of megabytes")
    return v


def _block(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not an integer")
    if v < 2 or v > 128 or v & (v - 1):
        raise argparse.ArgumentTypeError("the block size must be a power of two from 2 to 128")
    return v


def _degrees(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number of degrees") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"'{text}' is not a finite angle; give degrees, e.g. 30 or -20")
    return v


def _add_view_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--azimuth", type=_degrees, default=0.0, help="degrees; 0 = anterior view (default)")
    p.add_argument("--elevation", type=_degrees, default=0.0, help="degrees; positive looks from above")
    p.add_argument("--zoom", type=_positive, default=1.0, help="1 fits the volume's bounding sphere")
    p.add_argument("--step", type=_positive, default=0.5,
                   help="ray step in voxels of the smallest spacing (default 0.5)")


def _add_pre_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default=None,
                   help="TF preset name or JSON file (default CT-Bone / MR-Default); see `mrviewer presets`")
    p.add_argument("--tf-shift", type=_finite, default=0.0, metavar="VALUE",
                   help="move the preset's ramps along the value axis by VALUE (units of the data, HU for CT)")
    p.add_argument("--tf-scale", type=_positive, default=1.0, metavar="FACTOR",
                   help="widen (> 1) or narrow (< 1) the preset's ramps about their centre (default 1)")
    p.add_argument("--budget", type=_budget, default=32.0, help="texture budget in MB of atlas data (default 32)")
    p.add_argument("--block", type=_block, default=16, help="block edge in voxels, a power of two 2..128 (default 16)")
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the pre-processing cache")
    p.add_argument("--lod", choices=("thesis", "tf", "view"), default=None,
                   help="LOD strategy: thesis (shared histogram bins, the thesis's), tf (TF-space distortion), "
                        "view (distortion weighted by visibility from the camera); default view where a camera "
                        "is known (snapshot, view), tf for preprocess")


def cmd_preprocess(args) -> int:
    import time
    from .preprocess.pipeline import preprocess
    t0 = time.perf_counter()
    vol = _read(args)
    t_read = time.perf_counter() - t0
    tf = _tf(args, vol)
    view = None
    if args.lod == "view":
        from .camera import Camera, model_matrix
        from .preprocess.lod.strategy import View
        view = View(Camera(azimuth=args.azimuth, elevation=args.elevation, zoom=args.zoom),
                    model_matrix(vol.shape_xyz, vol.affine), (512, 512))
    pre = preprocess(vol, tf, args.budget, block_size=args.block, use_cache=not args.no_cache,
                     lod=args.lod or "tf", view=view)
    r = pre.report
    for note in vol.notes + r.warnings:
        print(f"mrviewer: note: {printable(note)}", file=sys.stderr)
    total = t_read + pre.timings["metadata"] + pre.timings["pack"]
    nx, ny, nz = vol.shape_xyz
    print(f"volume   {printable(vol.source)}: {nx}x{ny}x{nz} {vol.voxels.dtype}, preset {tf.name}, "
          f"budget {args.budget:g} MB")
    print(f"cache    {_cache_status(pre, args.no_cache)}")
    print("pre-processing times  read (s)  block meta-data (s)  LOD + packing (s)  total (s)  reduction")
    print(f"                      {t_read:8.2f}  {pre.timings['metadata']:19.2f}  {pre.timings['pack']:17.2f}"
          f"  {total:9.2f}  {r.reduction:7.1f}:1")
    print("blocks per level      " + r.level_table().replace("\n", "\n                      "))
    print(r.summary())
    return 0


def _size(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not WxH, e.g. 512x512")
    if not (1 <= w <= 65536 and 1 <= h <= 65536):       # the GL's own limits are checked later
        raise argparse.ArgumentTypeError("width and height must be 1..65536")
    return w, h


def _color(text: str):
    named = {"black": (0, 0, 0, 1), "white": (1, 1, 1, 1), "transparent": (0, 0, 0, 0), "gray": (0.5, 0.5, 0.5, 1)}
    t = text.strip().lower()
    if t in named:
        return tuple(float(v) for v in named[t])
    try:
        if t.startswith("#") and len(t) in (7, 9):
            vals = [int(t[i:i + 2], 16) / 255 for i in range(1, len(t), 2)]
        else:
            vals = [float(v) for v in t.split(",")]
        if len(vals) == 3:
            vals.append(1.0)
        if len(vals) != 4 or not all(0 <= v <= 1 for v in vals):
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}': use black, white, transparent, #rrggbb or r,g,b[,a] in 0..1")
    return tuple(vals)


def cmd_snapshot(args) -> int:
    import time
    from .camera import Camera
    from .render.context import create_context
    from .images import check_output_path, write_image
    from .render.volume_object import MultiResolutionObject, VolumeRenderObject
    from .render.raycast import RayCaster

    out = check_output_path(args.output)          # before any reading or rendering
    ctx = create_context(430 if args.backend == "compute" else 330)   # fail fast without GL
    try:
        rc = RayCaster(ctx, backend=args.backend)
    except ValueError as exc:
        ctx.release()
        raise InputError(f"--backend {args.backend}: {exc}") from None
    obj = None
    try:
        rc.allocate(args.size)                    # a size the GL refuses fails before the work
        _note_slow_size(ctx, args.size)
        vol = _read(args)
        tf = _tf(args, vol)
        camera = Camera(azimuth=args.azimuth, elevation=args.elevation, zoom=args.zoom)
        t0 = time.perf_counter()
        if args.mode == "full":
            obj = VolumeRenderObject(ctx, vol, tf, camera, block_size=args.block)
        else:
            obj = MultiResolutionObject(ctx, vol, tf, camera, budget_mb=args.budget, block_size=args.block,
                                        use_cache=not args.no_cache, lod=args.lod, lod_size=args.size)
        t_prep = time.perf_counter() - t0
        for note in vol.notes:
            print(f"mrviewer: note: {printable(note)}", file=sys.stderr)
        print(f"preset   {tf.name}; mode {args.mode}; backend {_backend_words(rc)}")
        if args.mode != "full":
            for w in obj.report.warnings:
                print(f"mrviewer: warning: {printable(w)}", file=sys.stderr)
            print("blocks per level " + obj.report.level_table().replace("\n", "\n                 "))
            print("         " + obj.report.summary())
        t1 = time.perf_counter()
        img = rc.render(obj, camera, args.size, mode=args.mode, step=args.step, shading=not args.no_shading,
                        background=args.background)
        t_first = time.perf_counter() - t1
        img = rc.render(obj, camera, args.size, mode=args.mode, step=args.step, shading=not args.no_shading,
                        background=args.background) if args.repeat else img
        write_image(out, img)
        info = ctx.info
        print(f"render   {args.mode} {args.size[0]}x{args.size[1]} step {args.step:g} voxel: "
              f"{rc.last_seconds * 1000:.1f} ms (first frame incl. compile {t_first * 1000:.0f} ms, "
              f"pre-processing + upload {t_prep:.2f} s) on {info.get('GL_RENDERER')}")
        print(f"wrote    {out}")
    finally:
        rc.release()
        if obj is not None:
            obj.release()
        ctx.release()
    return 0


def _backend_words(rc) -> str:
    """``compute (GLSL 4.3)`` or ``fragment (GLSL 3.3)``, and the GL it runs on."""
    glsl = "GLSL 4.3" if rc.backend == "compute" else "GLSL 3.3"
    return f"{rc.backend} ({glsl}) on {rc.ctx.info.get('GL_RENDERER')}"


#: Pixels beyond which a software-GL render gets a note that it will be slow (llvmpipe renders II
#: shaded at about 1 fps at 128^2 on the 2-core VM, so this is minutes a frame: docs/benchmarks.md,
#: "Rendering speed on llvmpipe").
SLOW_SOFTWARE_PIXELS = 4096 * 4096


def _note_slow_size(ctx, size) -> None:
    from .render.raycast import is_software_gl
    w, h = size
    if w * h >= SLOW_SOFTWARE_PIXELS and is_software_gl(ctx):
        print(f"mrviewer: note: {w}x{h} on software GL ({ctx.info.get('GL_RENDERER')}) takes minutes; "
              f"a GPU or a smaller --size is faster", file=sys.stderr)


def _cache_status(pre, no_cache: bool) -> str:
    """``hit``, ``miss, written``, ``off`` or ``miss, not written: <why>``, and the entry's path."""
    if no_cache:
        return "off"
    status = pre.cache_status if pre.cache_status == "hit" else f"miss, {pre.cache_status}"
    return status + (f" ({pre.cache_path})" if pre.cache_path else "")


def cmd_view(args) -> int:
    from .viewer import Script, check_display, run_viewer
    check_display()                      # before reading: no display is a one-line error, exit 2
    if args.script:
        Script.load(args.script)         # a bad script fails before the window opens
    from pathlib import Path
    if not Path(args.screenshot_dir).is_dir():
        raise InputError(f"--screenshot-dir {args.screenshot_dir}: not a folder")
    vol = _read(args)
    tf = _tf(args, vol)
    return run_viewer(vol, tf, args)


def cmd_cache(args) -> int:
    """``mrviewer cache info`` (folder, entries, size, limit) / ``mrviewer cache clear``."""
    from .preprocess import cache
    if args.action == "info":
        print(cache.info().summary())
        return 0
    try:
        n, freed = cache.clear()
    except OSError as exc:
        raise InputError(f"cache folder {cache.cache_dir()}: {exc}") from None
    print(f"removed {n} cache entr{'y' if n == 1 else 'ies'} ({freed / 1e6:.1f} MB) from {cache.cache_dir()}")
    return 0


def _add_backend_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=("auto", "fragment", "compute"), default="auto",
                   help="auto (default): the GLSL 4.3 compute shader on a GPU, the GLSL 3.3 fragment pass on "
                        "software GL (llvmpipe) or GL < 4.3, where each is the faster")


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not (math.isfinite(v) and abs(v) < 1e9):
        raise argparse.ArgumentTypeError(f"'{text}' must be a finite number")
    return v


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number")
    if not (v > 0 and v < 1e6):
        raise argparse.ArgumentTypeError(f"'{text}' must be a positive number")
    return v


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``mrviewer: error: ...``, exit status 2)."""

    def error(self, message):  # noqa: D401
        self.exit(2, f"mrviewer: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mrviewer", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("info", help="print dims, spacing, dtype, value range, modality, unit, orientation")
    _add_volume_args(p)
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("presets", help="list the transfer-function presets (mrviewer's and 3D Slicer's)")
    p.set_defaults(func=cmd_presets)

    p = sub.add_parser("preprocess",
                       help="blocking, pyramid, LOD and packing; prints the times and the blocks per level")
    _add_volume_args(p)
    _add_pre_args(p)
    _add_view_args(p)                  # the camera of --lod view
    p.set_defaults(func=cmd_preprocess)

    p = sub.add_parser("cache", help="the pre-processing cache: info (entries, size, limit) or clear")
    p.add_argument("action", choices=("info", "clear"))
    p.set_defaults(func=cmd_cache)

    p = sub.add_parser("snapshot", help="render one image headless (EGL) to PNG/EXR")
    _add_volume_args(p)
    _add_pre_args(p)
    p.add_argument("-o", "--output", required=True, help="output image (.png 8-bit RGBA, .exr float RGBA)")
    p.add_argument("--mode", choices=MODES, default="ii", help="sampling (default ii)")
    p.add_argument("--size", type=_size, default=(512, 512), help="WxH pixels (default 512x512)")
    _add_view_args(p)
    p.add_argument("--background", type=_color, default=(0.0, 0.0, 0.0, 1.0),
                   help="black, white, transparent, #rrggbb, r,g,b[,a]")
    p.add_argument("--no-shading", action="store_true", help="no gradient shading")
    _add_backend_arg(p)
    p.add_argument("--repeat", action="store_true", help="render twice and report the second (warm) frame time")
    p.set_defaults(func=cmd_snapshot)

    p = sub.add_parser("view", help="desktop viewer: a window with the TF presets, TF editor and LOD report")
    _add_volume_args(p)
    _add_pre_args(p)
    p.add_argument("--mode", choices=MODES, default="ii",
                   help="sampling of the refined image (default ii)")
    p.add_argument("--size", type=_size, default=(1280, 800), help="window WxH (default 1280x800)")
    _add_view_args(p)
    p.add_argument("--background", type=_color, default=(0.10, 0.10, 0.12, 1.0),
                   help="black, white, #rrggbb, r,g,b (default 0.1,0.1,0.12)")
    p.add_argument("--no-shading", action="store_true", help="start with gradient shading off (key l)")
    p.add_argument("--no-interaction-lod", action="store_true",
                   help="render every frame at full quality (default: nb, 2x step, lower resolution while dragging)")
    p.add_argument("--screenshot-dir", default=".", help="folder for the PNGs of keys s / S (default .)")
    p.add_argument("--script", default=None, metavar="FILE",
                   help="JSON list of timed input actions (tests, demos; see mrviewer.viewer.Script)")
    _add_backend_arg(p)
    p.set_defaults(func=cmd_view)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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


if __name__ == "__main__":
    sys.exit(main())
