"""Command line: ``mrviewer info | presets | preprocess | snapshot``.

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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mrviewer", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("info", help="print dims, spacing, dtype, value range, modality, unit, orientation")
    _add_volume_args(p)
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("presets", help="list the transfer-function presets (mrviewer's and 3D Slicer's)")
    p.set_defaults(func=cmd_presets)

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
