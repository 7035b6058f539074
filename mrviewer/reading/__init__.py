"""Read CT/MR volumes into a :class:`mrviewer.volume.Volume`.

Supported sources (:func:`read_volume`):

* a DICOM folder (pydicom): one series, sorted by position along the slice normal,
  rescaled to the modality unit (HU for CT);
* NIfTI ``.nii`` / ``.nii.gz`` (nibabel), NRRD ``.nrrd`` / ``.nhdr`` (pynrrd),
  MetaImage ``.mha`` / ``.mhd`` (hand-written header parser), VTK XML ``.vti`` (pyvista),
  ``.npy`` (needs a spacing);
* from Python: a ``pyvista.ImageData`` or a numpy array ``[z, y, x]`` (needs a spacing).

Conventions (see :mod:`mrviewer.volume`): voxels ``[z, y, x]`` C-contiguous, spacing
``(sx, sy, sz)`` mm, affine voxel ``(x, y, z, 1)`` -> patient LPS mm.

Rules worth knowing
-------------------
* **Dtype.** Values are rescaled to the modality unit (DICOM RescaleSlope/Intercept per
  slice, NIfTI scl_slope/scl_inter). When slope and intercept are integers the result is
  exact and stays an integer array: int16 when it fits (DICOM prefers int16, the other
  formats keep their stored integer type when it fits, else int16, else int32); any
  fractional slope or intercept gives float32. float64 data becomes float32. NaN/inf are
  refused.
* **DICOM geometry.** Slices are sorted by ``ImagePositionPatient . n`` with
  ``n = row_cosine x column_cosine``. When the slice positions are regular and lie along
  ``n`` the slices are used as they are. Otherwise (a missing slice, uneven gaps, gantry
  tilt: positions drifting in-plane) the series is **resampled** onto a regular orthogonal
  grid: linear interpolation along ``n`` between the two neighbouring slices, each
  shifted in-plane (bilinear) by its drift; the grid is widened in-plane so that no
  acquired data is lost; a voxel not covered by both neighbouring slices gets the series
  minimum (outside the scan field). The result is oblique for a tilted series (z runs along
  the slice normal), but orthogonal: no shear is left in the affine. The new
  slice spacing is the median gap when every gap is a whole multiple of it (missing
  slices), else the smallest gap that is at least half the median (so a single
  overlapping pair does not blow up the slice count). Integer data is rounded back to its
  integer type. Every such step is reported in ``Volume.notes``.
* **Misplaced DICOM slices.** A gap along the normal of 10 or more times the typical gap is
  no run of missing slices: when a single end slice lies beyond it, that slice is dropped
  (a note names it); a jump with more than one slice on each side, or positions spanning
  more than 3 m, is refused (ImagePositionPatient is wrong, or the folder holds separate
  stacks). In-plane drift wider than the field of view is refused too.
* **Bad input costs no memory** (:mod:`mrviewer.limits`). Before anything is allocated,
  a declared size is checked against the file (uncompressed data must fit past its offset)
  and against the memory this process may still use (MemAvailable, RLIMIT_AS/RLIMIT_DATA
  minus what is mapped, the cgroup limit); compressed data (gzip, zlib, bzip2) is
  decompressed into a buffer of exactly the declared size, never beyond; devices, FIFOs and
  sockets are refused up front. A ``.vti`` file's XML header (extents, DataArray types,
  components, block headers) is checked before VTK reads it, since VTK aborts the process on
  absurd sizes. Library warnings and log lines become notes, never stderr; messages escape
  control characters (:func:`mrviewer.errors.printable`).
* **Modality of non-DICOM files** (:func:`guess_modality`): "CT" with unit "HU" when the
  minimum value is HU-like air (``-3100 <= min < -500``); "CT" without a unit when only the
  file name says CT (a token ``ct``); "MR" when the file name holds an MR token (``mr``,
  ``mri``, ``t1``, ``t2``, ``flair``, ...); else "OT". MetaImage's ``Modality`` field
  is used when present.
* **World space of VTK files** (``.vti``, ``pyvista.ImageData``) and of ``.npy``/arrays is
  taken as LPS (origin 0 and identity axes for arrays).

Modules
-------
* :mod:`.checks` -- what every reader shares: size, spacing and geometry checks, building the
  Volume (dtype, modality guess), exact rescaling, library warnings and log lines as notes;
* :mod:`.dicom` -- DICOM folders and files (pydicom): headers, series choice, pixels, rescale;
* :mod:`.dicom_geometry` -- DICOM slice geometry: sort along the normal, misplaced slices,
  the regular grid, gantry-tilt/gap resampling (numpy);
* :mod:`.nifti` -- NIfTI (nibabel);
* :mod:`.nrrd` -- NRRD (pynrrd);
* :mod:`.metaimage` -- MetaImage (hand-written header parser);
* :mod:`.vti` -- VTK XML ImageData (its XML header checked here, then read by VTK/pyvista);
* :mod:`.arrays` -- ``.npy`` files (numpy), numpy arrays and ``pyvista.ImageData``.
"""
from __future__ import annotations

import logging
import os
import warnings
from pathlib import Path

import numpy as np

from .. import limits
from ..errors import InputError, printable
from ..volume import Volume
from .arrays import _from_array, _from_imagedata, _is_imagedata, _read_npy
# _library_logs_captured and _logs_to_notes are also used as mrviewer.reading._... (tests/test_reading.py)
from .checks import (_check_spacing, _fmt_num, _library_logs_captured, _logs_to_notes, _one_line,
                     _warnings_to_notes, guess_modality)
from .dicom import _has_dicm_magic, _read_dicom_dir, _read_dicom_file
from .metaimage import _read_metaimage
from .nifti import _read_nifti
from .nrrd import _read_nrrd
from .vti import _read_vti

__all__ = ["read_volume", "describe", "sample_path", "sample_dicom_path", "guess_modality", "SAMPLE_NAME"]

#: File name of the embedded sample volume in ``sample_data/``.
SAMPLE_NAME = "head_ct_small.nii.gz"
#: Folder name of the embedded sample DICOM series in ``sample_data/``.
SAMPLE_DICOM_NAME = "dicom_ct_small"

SUPPORTED = "a DICOM folder, .nii, .nii.gz, .nrrd, .nhdr, .mha, .mhd, .vti or .npy (with --spacing)"


# --------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------

def _sample(name: str) -> Path:
    import mrviewer

    pkg = Path(mrviewer.__file__).resolve().parent
    candidates = (pkg.parent / "sample_data" / name, pkg / "sample_data" / name)
    for c in candidates:
        if c.exists():
            return c
    raise InputError(f"embedded sample {name} not found (looked in {candidates[0].parent} and "
                     f"{candidates[1].parent}); give a volume PATH or reinstall mrviewer")


def sample_path() -> Path:
    """Path of the embedded sample CT (``sample_data/head_ct_small.nii.gz``), the default volume.

    Looked up beside the package in a checkout / editable install, then inside the
    installed package (``mrviewer/sample_data``).
    """
    return _sample(SAMPLE_NAME)


def sample_dicom_path() -> Path:
    """Folder of the embedded sample DICOM series (``sample_data/dicom_ct_small``): 16 real
    chest CT slices of 128 x 128 (LIDC-IDRI-0001, downsampled; ``sample_data/ATTRIBUTION.md``)."""
    return _sample(SAMPLE_DICOM_NAME)


def read_volume(source, *, series: str | None = None,
                spacing: tuple[float, float, float] | None = None) -> Volume:
    """Read a volume from a path, a ``pyvista.ImageData`` or a numpy array ``[z, y, x]``.

    Parameters
    ----------
    source : str, Path, pyvista.ImageData or ndarray
        A DICOM folder or a volume file (see :data:`SUPPORTED`), or in-memory data.
    series : str, optional
        DICOM SeriesInstanceUID to read when a folder holds several series
        (default: the series with most slices).
    spacing : (sx, sy, sz), optional
        Voxel size in mm; required for ``.npy`` files and numpy arrays, ignored (with a
        note) for formats that carry their own geometry.

    Raises
    ------
    InputError
        For any bad input, with one line naming the file and the problem.
    """
    if spacing is not None:
        spacing = _check_spacing(spacing)
    if isinstance(source, np.ndarray):
        return _guarded("numpy array", "numpy array", lambda: _from_array(source, spacing, "numpy array", []))
    if _is_imagedata(source):
        import pyvista as pv
        notes = [] if spacing is None else ["spacing argument ignored: pyvista.ImageData has its own spacing"]
        return _guarded("pyvista.ImageData", "pyvista.ImageData",
                        lambda: _from_imagedata(pv.wrap(source), "pyvista.ImageData", notes))
    if not isinstance(source, (str, os.PathLike)):
        raise InputError(f"cannot read a {type(source).__name__}: give a path, a pyvista.ImageData "
                         f"or a numpy array [z, y, x] with spacing")

    path = Path(source)
    src = str(path)
    if not path.exists():
        raise InputError(f"{src}: no such file or directory")
    if not path.is_dir():
        limits.check_regular_file(path)
    notes: list[str] = []
    if series is not None and not path.is_dir():
        notes.append("--series ignored: not a DICOM folder")

    if path.is_dir():
        kind, reader = "DICOM folder", lambda: _read_dicom_dir(path, series, notes)
    else:
        kind, fn = _kind_of_file(path)
        if fn is not _read_npy and spacing is not None:
            notes.append(f"--spacing ignored: {kind} carries its own geometry")
        if fn is _read_npy:
            reader = lambda: _read_npy(path, spacing, notes)  # noqa: E731
        else:
            reader = lambda: fn(path, notes)  # noqa: E731
    return _guarded(src, kind, reader)


def _guarded(src: str, kind: str, reader) -> Volume:
    """Run a reader: library warnings and log lines become notes (never stderr), any exception
    becomes one InputError line."""
    try:
        records: list[logging.LogRecord] = []
        with warnings.catch_warnings(record=True) as caught, _library_logs_captured(records):
            warnings.simplefilter("always")
            vol = reader()
        _warnings_to_notes(caught, vol.notes)
        _logs_to_notes(records, vol.notes)
        return vol
    except InputError:
        raise
    except PermissionError as e:
        raise InputError(f"{getattr(e, 'filename', None) or src}: permission denied; check the file's permissions")
    except MemoryError:
        raise InputError(f"{src}: not enough memory to read this {kind}")
    except Exception as e:  # last resort: never let a library exception escape
        raise InputError(f"{src}: cannot read {kind} ({type(e).__name__}: {_one_line(e)})")


def describe(volume: Volume) -> str:
    """Multi-line human description of a volume, for ``mrviewer info``."""
    nx, ny, nz = volume.shape_xyz
    sx, sy, sz = volume.spacing
    ex, ey, ez = volume.extent_mm
    lo, hi = volume.value_range
    unit = f" {volume.unit}" if volume.unit else ""
    origin = volume.affine[:3, 3]
    lines = [
        f"source:       {printable(volume.source)}",
        f"dims:         {nx} x {ny} x {nz} (x, y, z), {volume.voxels.size:,} voxels, "
        f"{volume.voxels.nbytes / 2**20:.1f} MiB",
        f"spacing:      {sx:.4g} x {sy:.4g} x {sz:.4g} mm",
        f"extent:       {ex:.1f} x {ey:.1f} x {ez:.1f} mm",
        f"dtype:        {volume.voxels.dtype}",
        f"value range:  {_fmt_num(lo)} .. {_fmt_num(hi)}{unit}",
        f"modality:     {volume.modality}",
        f"unit:         {volume.unit or '(none)'}",
        f"orientation:  {volume.orientation_code()} (patient directions of voxel axes x, y, z)",
        f"oblique:      {'yes' if volume.is_oblique() else 'no'}",
        f"origin:       ({origin[0]:.2f}, {origin[1]:.2f}, {origin[2]:.2f}) mm LPS",
    ]
    if volume.notes:
        lines.append("notes:")
        lines.extend(f"  - {printable(n)}" for n in volume.notes)  # notes may quote file bytes
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# dispatch by file kind
# --------------------------------------------------------------------------------------

def _kind_of_file(path: Path):
    name = path.name.lower()
    table = [
        (".nii.gz", "NIfTI file", _read_nifti), (".nii", "NIfTI file", _read_nifti),
        (".nrrd", "NRRD file", _read_nrrd), (".nhdr", "NRRD file", _read_nrrd),
        (".mha", "MetaImage file", _read_metaimage), (".mhd", "MetaImage file", _read_metaimage),
        (".vti", "VTK image file", _read_vti), (".npy", ".npy file", _read_npy),
        (".dcm", "DICOM file", _read_dicom_file), (".ima", "DICOM file", _read_dicom_file),
    ]
    for suffix, kind, fn in table:
        if name.endswith(suffix):
            return kind, fn
    if _has_dicm_magic(path):
        return "DICOM file", _read_dicom_file
    suffix = "".join(path.suffixes[-2:]) or "(none)"
    raise InputError(f"{path}: unsupported file type '{suffix}'; mrviewer reads {SUPPORTED}")
