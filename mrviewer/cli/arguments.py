"""The command line's argument types and shared option groups (one-line argparse errors).

Owns the argument types (budget, block size, size, colour, slice, frames...) and the option groups the
sub-commands share; their choices are :mod:`mrviewer.modes`'s. No state.
"""
from __future__ import annotations

import argparse
import math

from ..errors import InputError
from ..modes import Backend, Blend, LodStrategy, ProjectionColors


def add_volume_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", nargs="?", default=None,
                   help="volume: DICOM folder, .nii/.nii.gz, .nrrd, .mha/.mhd, .vti, .npy, a .zarr folder "
                        "(OME-Zarr image or 3-D Zarr array) (default: the embedded sample)")
    p.add_argument("--series", default=None, help="DICOM SeriesInstanceUID to read when a folder holds several")
    p.add_argument("--spacing", default=None,
                   help="voxel spacing 'sx,sy,sz' in mm (required for .npy; for a plain Zarr array without a "
                        "'spacing' attribute; overrides nothing else)")


def _budget(text: str):
    """``--budget``: ``auto`` (what the GPU can spare, :mod:`mrviewer.render.gpu_memory`) or megabytes."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number of megabytes (or auto)")
    if not (v > 0 and math.isfinite(v)):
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


def add_view_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--azimuth", type=_degrees, default=0.0, help="degrees; 0 = anterior view (default)")
    p.add_argument("--elevation", type=_degrees, default=0.0, help="degrees; positive looks from above")
    p.add_argument("--zoom", type=_positive, default=1.0, help="1 fits the volume's bounding sphere")
    p.add_argument("--step", type=_positive, default=0.5,
                   help="ray step in voxels of the smallest spacing (default 0.5)")


def add_pre_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default=None,
                   help="TF preset name or JSON file (default CT-Bone / MR-Default); see `mrviewer presets`")
    p.add_argument("--tf-shift", type=_finite, default=0.0, metavar="VALUE",
                   help="move the preset's ramps along the value axis by VALUE (units of the data, HU for CT)")
    p.add_argument("--tf-scale", type=_positive, default=1.0, metavar="FACTOR",
                   help="widen (> 1) or narrow (< 1) the preset's ramps about their centre (default 1)")
    p.add_argument("--budget", type=_budget, default="auto",
                   help="texture budget in MB of atlas data, or auto (default): half of the GPU's free memory "
                        "(a quarter of the system memory, at most 1 GB, on software GL); a volume whose "
                        "visible blocks fit it is drawn at full resolution")
    p.add_argument("--block", type=_block, default=16, help="block edge in voxels, a power of two 2..128 (default 16)")
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the pre-processing cache")
    p.add_argument("--lod", choices=LodStrategy.choices(), default=None,
                   help="LOD strategy: thesis (shared histogram bins, the thesis's), tf (TF-space distortion), "
                        "view (distortion weighted by visibility from the camera); default view where a camera "
                        "is known (snapshot, view), tf for preprocess")
    p.add_argument("--blend", choices=Blend.choices(), default=Blend.COMPOSITE.value,
                   help="composite (default: the TF), mip / minip (maximum / minimum intensity projection) or "
                        "average, grey through --window/--level; the LOD follows the blend mode")
    p.add_argument("--projection-colors", choices=ProjectionColors.choices(), default=ProjectionColors.GREY.value,
                   help="a projection in grey through the window (default) or in the TF's colours")
    p.add_argument("--window", type=_positive, default=None, metavar="W",
                   help="grey-scale window width in the data's unit, for slices and projections "
                        "(default: the volume's own window)")
    p.add_argument("--level", type=_finite, default=None, metavar="L",
                   help="grey-scale window centre in the data's unit (default: the volume's own window)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="the Dask scheduler of the out-of-core pre-processing of memory-mapped or Zarr volumes: "
                        "tcp://HOST:PORT (dask.distributed), threads (default) or sync; also "
                        "$MRVIEWER_DASK_SCHEDULER")
    p.add_argument("--crop", default=None, metavar="X0:X1,Y0:Y1,Z0:Z1",
                   help="render only inside a box: fractions 0..1 of the L-R, A-P, I-S extent (0 = right, "
                        "anterior, inferior), or LPS mm with a trailing mm (write --crop=-100:100,...mm)")


def parse_size(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not WxH, e.g. 512x512")
    if not (1 <= w <= 65536 and 1 <= h <= 65536):       # the GL's own limits are checked later
        raise argparse.ArgumentTypeError("width and height must be 1..65536")
    return w, h


def parse_color(text: str):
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


def parse_slice_spec(text: str):
    """``--slice PLANE:INDEX`` as (plane, INDEX text); INDEX's range is checked once the volume is read."""
    from ..mpr import PLANES
    plane, sep, index = text.strip().lower().partition(":")
    ok_index = index.isdigit() or index in ("center", "centre", "middle") or \
        (index.endswith("%") and index[:-1].replace(".", "", 1).isdigit())
    if not sep or plane not in PLANES or not ok_index:
        raise argparse.ArgumentTypeError(f"'{text}': use PLANE:INDEX with PLANE axial, coronal or sagittal and INDEX "
                                         f"an integer >= 0, 'center' or a percentage, e.g. axial:40 or sagittal:center")
    return plane, index


def parse_frames(text: str) -> int:
    """``--turntable N``: a whole number of frames in :data:`mrviewer.turntable.FRAMES_RANGE`."""
    from ..turntable import FRAMES_RANGE, check_frames
    try:
        return check_frames(text)
    except InputError:
        lo, hi = FRAMES_RANGE
        raise argparse.ArgumentTypeError(f"'{text}': give a whole number of frames from {lo} to {hi}") from None


def add_backend_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=Backend.choices(), default=Backend.AUTO.value,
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


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``mrviewer: error: ...``, exit status 2)."""

    def error(self, message):  # noqa: D401
        self.exit(2, f"mrviewer: error: {message} (see {self.prog} --help)\n")
