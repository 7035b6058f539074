"""Command line: ``mrviewer info | presets | preprocess | snapshot | view``.

Every user error (:class:`mrviewer.errors.InputError`) ends as one line on stderr,
``mrviewer: error: ...``, and exit status 2, without a traceback.
"""
from __future__ import annotations

import argparse
import sys

from .errors import InputError


def _add_volume_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", nargs="?", default=None,
                   help="volume: DICOM folder, .nii/.nii.gz, .nrrd, .mha/.mhd, .vti, .npy (default: the embedded sample)")
    p.add_argument("--series", default=None, help="DICOM SeriesInstanceUID to read when a folder holds several")
    p.add_argument("--spacing", default=None,
                   help="voxel spacing 'sx,sy,sz' in mm (required for .npy, overrides nothing else)")


def _read(args):
    from .reading import read_volume, sample_path
    path = args.path if args.path is not None else sample_path()
    spacing = None
    if args.spacing is not None:
        try:
            spacing = tuple(float(s) for s in args.spacing.split(","))
            if len(spacing) != 3 or min(spacing) <= 0:
                raise ValueError
        except ValueError:
            raise InputError(f"--spacing '{args.spacing}': give three positive numbers in mm, e.g. --spacing 0.7,0.7,2.5")
    return read_volume(path, series=args.series, spacing=spacing)


def cmd_info(args) -> int:
    from .reading import describe
    vol = _read(args)
    print(describe(vol))
    return 0


def cmd_presets(args) -> int:
    from .transfer import list_presets
    for name, source, modality in list_presets():
        print(f"{name:32s} {modality:4s} {source}")
    return 0


def _tf(args, volume):
    from .transfer import load_preset
    name = args.preset or ("CT-Bone" if volume.modality == "CT" else "MR-Default")
    return load_preset(name)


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


def _add_view_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--azimuth", type=float, default=0.0, help="degrees; 0 = anterior view (default)")
    p.add_argument("--elevation", type=float, default=0.0, help="degrees; positive looks from above")
    p.add_argument("--zoom", type=_positive, default=1.0, help="1 fits the volume's bounding sphere")
    p.add_argument("--step", type=_positive, default=0.5, help="ray step in voxels of the smallest spacing (default 0.5)")


def _add_pre_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default=None, help="TF preset name or JSON file (default CT-Bone / MR-Default); see `mrviewer presets`")
    p.add_argument("--budget", type=_budget, default=32.0, help="texture budget in MB of atlas data (default 32)")
    p.add_argument("--block", type=_block, default=16, help="block edge in voxels, a power of two (default 16)")
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the pre-processing cache")


def cmd_preprocess(args) -> int:
    import time
    from .pipeline import preprocess
    t0 = time.perf_counter()
    vol = _read(args)
    t_read = time.perf_counter() - t0
    tf = _tf(args, vol)
    pre = preprocess(vol, tf, args.budget, block_size=args.block, use_cache=not args.no_cache)
    r = pre.report
    for note in vol.notes + r.warnings:
        print(f"mrviewer: note: {note}", file=sys.stderr)
    total = t_read + pre.timings["metadata"] + pre.timings["pack"]
    nx, ny, nz = vol.shape_xyz
    print(f"volume   {vol.source}: {nx}x{ny}x{nz} {vol.voxels.dtype}, preset {tf.name}, budget {args.budget:g} MB")
    print(f"cache    {'hit' if pre.cache_hit else ('off' if args.no_cache else 'miss, written')}"
          + (f" ({pre.cache_path})" if pre.cache_path else ""))
    print("Table 5.1  read (s)  meta-data (s)  pack (s)  total (s)  reduction")
    print(f"           {t_read:8.2f}  {pre.timings['metadata']:13.2f}  {pre.timings['pack']:8.2f}  {total:9.2f}"
          f"  {r.reduction:7.1f}:1")
    print("Table 5.2  " + r.level_table().replace("\n", "\n           "))
    print(r.summary())
    return 0


def _size(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not WxH, e.g. 512x512")
    if not (1 <= w <= 16384 and 1 <= h <= 16384):
        raise argparse.ArgumentTypeError("width and height must be 1..16384")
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
    from .context import create_context
    from .images import FORMATS, write_image
    from .objects import MultiResolutionObject, VolumeRenderObject
    from .raycast import RayCaster
    from pathlib import Path

    out = Path(args.output)
    if out.suffix.lower() not in FORMATS:
        raise InputError(f"{out}: unsupported image type '{out.suffix}'; use .png or .exr")
    ctx = create_context(430 if args.backend == "compute" else 330)   # fail fast without GL
    vol = _read(args)
    tf = _tf(args, vol)
    camera = Camera(azimuth=args.azimuth, elevation=args.elevation, zoom=args.zoom)
    t0 = time.perf_counter()
    if args.mode == "full":
        obj = VolumeRenderObject(ctx, vol, tf, camera, block_size=args.block)
    else:
        obj = MultiResolutionObject(ctx, vol, tf, camera, budget_mb=args.budget, block_size=args.block,
                                    use_cache=not args.no_cache)
    t_prep = time.perf_counter() - t0
    rc = RayCaster(ctx, backend=args.backend)
    try:
        for note in vol.notes:
            print(f"mrviewer: note: {note}", file=sys.stderr)
        if args.mode != "full":
            for w in obj.report.warnings:
                print(f"mrviewer: warning: {w}", file=sys.stderr)
            print("LOD      " + obj.report.level_table().replace("\n", "\n         "))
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
        obj.release()
        ctx.release()
    return 0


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

    p = sub.add_parser("preprocess", help="blocking, pyramid, LOD and packing; prints thesis Tables 5.1/5.2")
    _add_volume_args(p)
    _add_pre_args(p)
    p.set_defaults(func=cmd_preprocess)

    p = sub.add_parser("snapshot", help="render one image headless (EGL) to PNG/EXR")
    _add_volume_args(p)
    _add_pre_args(p)
    p.add_argument("-o", "--output", required=True, help="output image (.png 8-bit RGBA, .exr float RGBA)")
    p.add_argument("--mode", choices=("full", "nb", "ii"), default="ii", help="sampling (default ii)")
    p.add_argument("--size", type=_size, default=(512, 512), help="WxH pixels (default 512x512)")
    _add_view_args(p)
    p.add_argument("--background", type=_color, default=(0.0, 0.0, 0.0, 1.0), help="black, white, transparent, #rrggbb, r,g,b[,a]")
    p.add_argument("--no-shading", action="store_true", help="no gradient shading")
    p.add_argument("--backend", choices=("fragment", "compute"), default="fragment",
                   help="GLSL 3.3 fragment pass (default) or GLSL 4.3 compute shader")
    p.add_argument("--repeat", action="store_true", help="render twice and report the second (warm) frame time")
    p.set_defaults(func=cmd_snapshot)

    p = sub.add_parser("view", help="desktop viewer: a window with the TF presets, TF editor and LOD report")
    _add_volume_args(p)
    _add_pre_args(p)
    p.add_argument("--mode", choices=("full", "nb", "ii"), default="ii", help="sampling of the refined image (default ii)")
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


if __name__ == "__main__":
    sys.exit(main())
