"""``mrviewer convert PATH OUT.zarr``: any readable volume as an OME-Zarr multiscale image (:mod:`mrviewer.convert`).

Owns the sub-command's options and its report; the conversion itself is :mod:`mrviewer.convert`'s.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..errors import printable
from .scene import volume_of


def _count(text: str) -> int:
    """A whole number >= 1 (``--chunk``, ``--levels``); the finer checks are :mod:`mrviewer.convert`'s."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a whole number") from None
    if not 1 <= v <= 1 << 20:
        raise argparse.ArgumentTypeError(f"'{text}' must be a whole number >= 1")
    return v


def add_convert_args(p: argparse.ArgumentParser) -> None:
    """The options of ``convert`` after the volume's (``OUT``, ``--chunk``, ``--levels``, ``--overwrite``)."""
    from ..convert import BLOCK_SIZE, CHUNK
    p.add_argument("out", metavar="OUT.zarr", help="the OME-Zarr store to write (a folder named *.zarr)")
    p.add_argument("--chunk", type=_count, default=CHUNK, metavar="N",
                   help=f"chunk edge in voxels on every axis and level, a multiple of the block size {BLOCK_SIZE} "
                        f"(default {CHUNK})")
    p.add_argument("--levels", type=_count, default=None, metavar="N",
                   help="pyramid levels (default: halve until every axis is <= the chunk)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT.zarr when it exists (a Zarr store only)")


def disk_bytes(path) -> int:
    """Bytes of the files under ``path`` (a store's size on disk)."""
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB" if n >= 1e5 else f"{n / 1e3:.1f} kB"


def cmd_convert(args) -> int:
    from ..convert import BLOCK_SIZE, check_chunk, check_out, convert, layout
    check_out(args.out, args.overwrite)               # before the read: a refused OUT or chunk costs nothing
    check_chunk(args.chunk, BLOCK_SIZE)
    t0 = time.perf_counter()
    vol = volume_of(args)
    lay = layout(vol, chunk=args.chunk, levels=args.levels)
    out = convert(vol, args.out, chunk=args.chunk, levels=args.levels, overwrite=args.overwrite)
    for note in vol.notes + ([lay.note] if lay.note else []):   # after the work: a failure is one line
        print(f"mrviewer: note: {printable(note)}", file=sys.stderr)
    seconds = time.perf_counter() - t0
    order = "LPS order" + (f" (reoriented from {vol.orientation_code()})" if lay.reoriented else "") \
        if lay.note is None else f"its own voxel order {vol.orientation_code()} (oblique)"
    print(f"wrote    {printable(out)}: OME-NGFF 0.4, Zarr v2, {vol.voxels.dtype}, {order}")
    print(f"source   {printable(vol.source)}: {_mb(vol.nbytes)}")
    for k, shape in enumerate(lay.shapes):
        sx, sy, sz = (s * 2 ** k for s in lay.spacing)
        print(f"level {k}  {'x'.join(map(str, shape[::-1]))} voxels (x, y, z), {sx:g} x {sy:g} x {sz:g} mm, "
              f"chunks {'x'.join(map(str, lay.chunks))}")
    print(f"size     {_mb(disk_bytes(out))} on disk, {len(lay.shapes)} levels, {seconds:.2f} s")
    return 0
