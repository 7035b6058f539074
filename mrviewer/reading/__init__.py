"""Read CT/MR volumes into a :class:`mrviewer.volume.Volume`.

The package owns turning a source into a :class:`~mrviewer.volume.Volume` (:func:`read_volume`,
:func:`describe`, the sample paths); it holds no state and never imports :mod:`mrviewer.cli`,
:mod:`mrviewer.render`, :mod:`mrviewer.viewer` or :mod:`mrviewer.reference` (tests/test_layering.py).

Supported sources (:func:`read_volume`):

* a DICOM folder (pydicom): one series, sorted by position along the slice normal,
  rescaled to the modality unit (HU for CT);
* NIfTI ``.nii`` / ``.nii.gz`` (nibabel), NRRD ``.nrrd`` / ``.nhdr`` (pynrrd),
  MetaImage ``.mha`` / ``.mhd`` (hand-written header parser), VTK XML ``.vti`` (pyvista),
  ``.npy`` (needs a spacing);
* a Zarr store (a folder with ``.zgroup``/``.zarray``/``.zattrs`` or ``zarr.json``, or named ``.zarr``):
  an OME-Zarr image (OME-NGFF 0.4/0.5) or a plain 3-D array, read lazily (:mod:`.zarr_store`);
* from Python: a ``pyvista.ImageData`` or a numpy array ``[z, y, x]`` (needs a spacing).

Conventions (see :mod:`mrviewer.volume`): voxels ``[z, y, x]`` C-contiguous, spacing
``(sx, sy, sz)`` mm, affine voxel ``(x, y, z, 1)`` -> patient LPS mm.

* **Lazy volumes.** A Zarr store is never read at open: ``Volume.voxels`` is its ``zarr.Array``
  (:class:`.zarr_store.StoreArray`, whose failed reads are one InputError). Uncompressed NIfTI and
  ``.npy`` voxel data larger than :data:`.checks.MMAP_BYTES` (1 GiB; ``MRVIEWER_MMAP_BYTES`` overrides)
  is memory-mapped (``numpy.memmap``) instead of read, when its stored values are the values (no NIfTI
  scl_slope/scl_inter, an integer or float32 type); otherwise it is read as before. Lazy float voxels
  are not checked for NaN/inf. :func:`describe` reads no voxel of a lazy volume.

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
* :mod:`.arrays` -- ``.npy`` files (numpy), numpy arrays and ``pyvista.ImageData``;
* :mod:`.zarr_store` -- Zarr v2/v3 stores and OME-Zarr images (zarr), lazily;
* :mod:`.zarr_metadata` -- their JSON metadata (OME-NGFF multiscales, mrviewer's attributes), checked.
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
from .arrays import from_array, from_imagedata, is_imagedata, read_npy
# library_logs_captured and logs_to_notes are also used from here (tests/test_reading.py: reading.logs_to_notes)
from .checks import (check_spacing, fmt_num, guess_modality, library_logs_captured, logs_to_notes, one_line,
                     warnings_to_notes)
from .dicom import has_dicm_magic, read_dicom_dir, read_dicom_file
from .metaimage import read_metaimage
from .nifti import read_nifti
from .nrrd import read_nrrd
from .vti import read_vti
from .zarr_metadata import is_zarr_store  # no zarr import: telling a store from a DICOM folder stays cheap

__all__ = ["read_volume", "describe", "sample_path", "sample_dicom_path", "guess_modality", "SAMPLE_NAME"]

#: File name of the embedded sample volume in ``sample_data/``.
SAMPLE_NAME = "head_ct_small.nii.gz"
#: Folder name of the embedded sample DICOM series in ``sample_data/``.
SAMPLE_DICOM_NAME = "dicom_ct_small"

SUPPORTED = ("a DICOM folder, a Zarr / OME-Zarr store, .nii, .nii.gz, .nrrd, .nhdr, .mha, .mhd, .vti or .npy "
             "(with --spacing)")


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
        spacing = check_spacing(spacing)
    if isinstance(source, np.ndarray):
        return _guarded("numpy array", "numpy array", lambda: from_array(source, spacing, "numpy array", []))
    if is_imagedata(source):
        import pyvista as pv
        notes = [] if spacing is None else ["spacing argument ignored: pyvista.ImageData has its own spacing"]
        return _guarded("pyvista.ImageData", "pyvista.ImageData",
                        lambda: from_imagedata(pv.wrap(source), "pyvista.ImageData", notes))
    if not isinstance(source, (str, os.PathLike)):
        raise InputError(f"cannot read a {type(source).__name__}: give a path, a pyvista.ImageData "
                         f"or a numpy array [z, y, x] with spacing")

    path = Path(source)
    src = str(path)
    if not path.exists():
        raise InputError(f"{src}: no such file or directory")
    zarr_path = _is_zarr_path(path)
    if not path.is_dir() and not zarr_path:
        limits.check_regular_file(path)
    notes: list[str] = []
    if series is not None and (zarr_path or not path.is_dir()):
        notes.append("--series ignored: not a DICOM folder")

    if zarr_path:
        from .zarr_store import read_zarr
        kind, reader = "Zarr store", lambda: read_zarr(path, spacing=spacing, notes=notes)
    elif path.is_dir():
        kind, reader = "DICOM folder", lambda: read_dicom_dir(path, series, notes)
    else:
        kind, fn = _kind_of_file(path)
        if fn is not read_npy and spacing is not None:
            notes.append(f"--spacing ignored: {kind} carries its own geometry")
        if fn is read_npy:
            reader = lambda: read_npy(path, spacing, notes)  # noqa: E731
        else:
            reader = lambda: fn(path, notes)  # noqa: E731
    return _guarded(src, kind, reader)


def _guarded(src: str, kind: str, reader) -> Volume:
    """Run a reader: library warnings and log lines become notes (never stderr), any exception
    becomes one InputError line."""
    try:
        records: list[logging.LogRecord] = []
        with warnings.catch_warnings(record=True) as caught, library_logs_captured(records):
            warnings.simplefilter("always")
            vol = reader()
        warnings_to_notes(caught, vol.notes)
        logs_to_notes(records, vol.notes)
        return vol
    except InputError:
        raise
    except PermissionError as e:
        raise InputError(f"{getattr(e, 'filename', None) or src}: permission denied; check the file's permissions")
    except MemoryError:
        raise InputError(f"{src}: not enough memory to read this {kind}")
    except Exception as e:  # last resort: never let a library exception escape
        raise InputError(f"{src}: cannot read {kind} ({type(e).__name__}: {one_line(e)})")


def describe(volume: Volume) -> str:
    """Multi-line human description of a volume, for ``mrviewer info``.

    A lazy volume (memory map, Zarr store) is described from its metadata alone: no voxel is read; its
    value range is the store's recorded one (mrviewer's attribute) or "not read (lazy)", and lines for
    its storage, chunks and size on disk follow.
    """
    nx, ny, nz = volume.shape_xyz
    sx, sy, sz = volume.spacing
    ex, ey, ez = volume.extent_mm
    unit = f" {volume.unit}" if volume.unit else ""
    origin = volume.affine[:3, 3]
    info = getattr(volume.voxels, "store_info", None)
    if volume.in_memory:
        lo, hi = volume.value_range
        value_range = f"{fmt_num(lo)} .. {fmt_num(hi)}{unit}"
    elif info is not None and info.value_range is not None:
        lo, hi = info.value_range
        value_range = f"{fmt_num(lo)} .. {fmt_num(hi)}{unit} (recorded in the store, not read)"
    else:
        value_range = "not read (lazy)"
    lines = [
        f"source:       {printable(volume.source)}",
        f"dims:         {nx} x {ny} x {nz} (x, y, z), {nx * ny * nz:,} voxels, "
        f"{volume.nbytes / 2**20:.1f} MiB",
        f"spacing:      {sx:.4g} x {sy:.4g} x {sz:.4g} mm",
        f"extent:       {ex:.1f} x {ey:.1f} x {ez:.1f} mm",
        f"dtype:        {volume.voxels.dtype}",
        f"value range:  {value_range}",
        f"modality:     {volume.modality}",
        f"unit:         {volume.unit or '(none)'}",
        f"orientation:  {volume.orientation_code()} (patient directions of voxel axes x, y, z)",
        f"oblique:      {'yes' if volume.is_oblique() else 'no'}",
        f"origin:       ({origin[0]:.2f}, {origin[1]:.2f}, {origin[2]:.2f}) mm LPS",
    ]
    if not volume.in_memory:
        lines += _storage_lines(volume, info)
    if volume.notes:
        lines.append("notes:")
        lines.extend(f"  - {printable(n)}" for n in volume.notes)  # notes may quote file bytes
    return "\n".join(lines)


def _storage_lines(volume: Volume, info) -> list[str]:
    """``storage``, ``chunks`` and ``on disk`` lines of a lazy volume, from metadata and file sizes only."""
    if info is None:   # a memory-mapped file
        name = getattr(volume.voxels, "filename", None) or volume.source
        try:
            size = f"{limits.fmt_bytes(os.stat(name).st_size)} (1 file)"
        except (OSError, TypeError):
            size = "unknown"
        return [f"storage:      memory-mapped file, read on demand ({printable(name)})", f"on disk:      {size}"]
    from .zarr_store import store_disk_usage
    kind = f"OME-Zarr (OME-NGFF {info.ngff}), Zarr format {info.zarr_format}, level 0 ('{printable(info.array)}') " \
           f"of {info.levels}" if info.ngff else f"Zarr array, Zarr format {info.zarr_format}"
    cz, cy, cx = info.chunks
    total, files, complete = store_disk_usage(info.path)
    size = f"{limits.fmt_bytes(total)} in {files:,} files" + ("" if complete else " (and more; not all counted)")
    return [f"storage:      {kind}, read on demand",
            f"chunks:       {cx} x {cy} x {cz} (x, y, z), {info.nchunks:,} chunks, {printable(info.codecs)}",
            f"on disk:      {size}"]


# --------------------------------------------------------------------------------------
# dispatch by file kind
# --------------------------------------------------------------------------------------

def _is_zarr_path(path: Path) -> bool:
    """A folder holding Zarr metadata, or a path named ``.zarr`` (``.ome.zarr``) -- a file so named is
    given to the Zarr reader too, which refuses it in one line."""
    return path.name.lower().endswith(".zarr") or is_zarr_store(path)

def _kind_of_file(path: Path):
    name = path.name.lower()
    table = [
        (".nii.gz", "NIfTI file", read_nifti), (".nii", "NIfTI file", read_nifti),
        (".nrrd", "NRRD file", read_nrrd), (".nhdr", "NRRD file", read_nrrd),
        (".mha", "MetaImage file", read_metaimage), (".mhd", "MetaImage file", read_metaimage),
        (".vti", "VTK image file", read_vti), (".npy", ".npy file", read_npy),
        (".dcm", "DICOM file", read_dicom_file), (".ima", "DICOM file", read_dicom_file),
    ]
    for suffix, kind, fn in table:
        if name.endswith(suffix):
            return kind, fn
    if has_dicm_magic(path):
        return "DICOM file", read_dicom_file
    suffix = "".join(path.suffixes[-2:]) or "(none)"
    raise InputError(f"{path}: unsupported file type '{suffix}'; mrviewer reads {SUPPORTED}")
