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
"""
from __future__ import annotations

import contextlib
import logging
import os
import re
import sys
import warnings
import zlib
from pathlib import Path

import numpy as np

from . import limits
from .errors import InputError, printable
from .volume import MAX_EDGE, MAX_VOXELS, Volume

__all__ = ["read_volume", "describe", "sample_path", "sample_dicom_path", "guess_modality", "SAMPLE_NAME"]

#: File name of the embedded sample volume in ``sample_data/``.
SAMPLE_NAME = "head_ct_small.nii.gz"
#: Folder name of the embedded sample DICOM series in ``sample_data/``.
SAMPLE_DICOM_NAME = "dicom_ct_small"

SUPPORTED = "a DICOM folder, .nii, .nii.gz, .nrrd, .nhdr, .mha, .mhd, .vti or .npy (with --spacing)"

_LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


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


def guess_modality(name: str, vmin: float) -> tuple[str, str, list[str]]:
    """Guess (modality, unit, notes) of a file without a modality tag. See the module doc."""
    lname = Path(name).name.lower()
    tokens = set(re.split(r"[^a-z0-9]+", lname))
    if -3100.0 <= vmin < -500.0:
        return "CT", "HU", []
    if "ct" in tokens or "cta" in tokens:
        return "CT", "", [f"file name says CT but the values (min {_fmt_num(vmin)}) are not HU; unit left blank"]
    mr = {"mr", "mri", "t1", "t2", "t1w", "t2w", "flair", "dwi", "pd", "pdw", "bold", "swi", "adc", "mprage"}
    if tokens & mr:
        return "MR", "", []
    return "OT", "", []


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------

def _warnings_to_notes(caught, notes: list[str], limit: int = 3) -> None:
    """Library warnings (pydicom, nibabel, ...) become notes instead of stderr noise."""
    seen: list[str] = []
    for w in caught:
        msg = f"{w.category.__name__}: {_one_line(w.message)}"
        if msg not in seen:
            seen.append(msg)
    for msg in seen[:limit]:
        notes.append(f"reader warning: {msg[:300]}")
    if len(seen) > limit:
        notes.append(f"... and {len(seen) - limit} more reader warning(s)")


#: Loggers of the reader libraries: during a read their records are kept, never printed.
#: ("nibabel.global" gets its own stderr handler when nibabel is imported.)
_LIBRARY_LOGGERS = ("nibabel", "nibabel.global", "pydicom", "nrrd", "pyvista", "vtkmodules", "PIL")


class _KeepRecords(logging.Handler):
    """A handler that keeps each record in a list."""

    def __init__(self, records: list) -> None:
        super().__init__(logging.DEBUG)
        self.records = records

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


class _KeepAndStop(logging.Filter):
    """A logger filter that keeps each record in a list and stops it there (no handler runs)."""

    def __init__(self, records: list) -> None:
        super().__init__()
        self.records = records

    def filter(self, record: logging.LogRecord) -> bool:
        self.records.append(record)
        return False


@contextlib.contextmanager
def _library_logs_captured(records: list):
    """Route the reader libraries' log records into ``records`` instead of stderr.

    nibabel logs header problems ("data code 9999 not recognized") through a stderr handler
    of its own (added when nibabel is first imported, possibly during this read). Each library
    logger gets this context's handler instead of its own and a filter that keeps and stops
    what it logs; records reaching the root logger are kept too. Handlers a library adds
    meanwhile are kept for after the read.
    """
    keep, stop = _KeepRecords(records), _KeepAndStop(records)
    names = {n for n in list(logging.root.manager.loggerDict) if n.split(".")[0] in _LIBRARY_LOGGERS}
    saved = []
    for name in sorted(names | set(_LIBRARY_LOGGERS)):
        lg = logging.getLogger(name)
        saved.append((lg, lg.handlers[:], lg.propagate))
        lg.handlers, lg.propagate = [keep], False
        lg.addFilter(stop)  # also stops what goes to a handler the library adds meanwhile
    root = logging.getLogger()
    root.addHandler(keep)
    try:
        yield records
    finally:
        root.removeHandler(keep)
        for lg, handlers, propagate in saved:
            added = [h for h in lg.handlers if h is not keep and h not in handlers]
            lg.handlers, lg.propagate = handlers + added, propagate
            lg.removeFilter(stop)


def _logs_to_notes(records, notes: list[str], limit: int = 3) -> None:
    """Library log lines of WARNING and above become notes of a volume that was read."""
    seen: list[str] = []
    for r in records:
        if r.levelno < logging.WARNING:
            continue
        try:
            msg = f"{r.name}: {_one_line(r.getMessage())}"
        except Exception:  # a library's malformed log call
            msg = f"{r.name}: {_one_line(r.msg)}"
        if msg not in seen:
            seen.append(msg)
    notes.extend(f"reader log: {m[:300]}" for m in seen[:limit])
    if len(seen) > limit:
        notes.append(f"... and {len(seen) - limit} more reader log line(s)")


def _one_line(e) -> str:
    s = str(e).strip()
    return re.sub(r"\s*\n\s*", "; ", s) if s else type(e).__name__


def _fmt_num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else f"{v:.4g}"


def _check_spacing(spacing) -> tuple[float, float, float]:
    try:
        sp = tuple(float(s) for s in spacing)
    except (TypeError, ValueError):
        raise InputError(f"spacing {spacing!r}: give three positive numbers in mm (sx, sy, sz)")
    if len(sp) != 3 or not all(np.isfinite(sp)) or min(sp) <= 0:
        raise InputError(f"spacing {spacing!r}: give three positive numbers in mm (sx, sy, sz)")
    return sp


def _is_imagedata(obj) -> bool:
    mod = type(obj).__module__ or ""
    if not (mod.startswith("pyvista") or mod.startswith("vtk")):
        return False
    from vtkmodules.vtkCommonDataModel import vtkImageData
    return isinstance(obj, vtkImageData)


def _progress(iterable, total: int, desc: str):
    from tqdm import tqdm
    try:
        tty = sys.stderr.isatty()
    except (AttributeError, ValueError):
        tty = False
    return tqdm(iterable, total=total, desc=desc, unit="file", file=sys.stderr,
                disable=not tty, leave=False)


def _check_dims(src: str, dims_xyz, what: str = "header declares") -> None:
    """Refuse absurd sizes before anything is allocated."""
    dims = [int(d) for d in dims_xyz]
    txt = " x ".join(str(d) for d in dims)
    if not dims:
        raise InputError(f"{src}: {what} no dims at all (NDims 0?); the file is corrupt")
    if any(d <= 0 for d in dims):
        raise InputError(f"{src}: {what} dims {txt}: a zero or negative size; the file is corrupt")
    n = int(np.prod(np.array(dims, dtype=object)))
    if max(dims) > MAX_EDGE or n > MAX_VOXELS:
        raise InputError(f"{src}: {what} dims {txt} ({n:.3g} voxels), beyond mrviewer's limits "
                         f"({MAX_EDGE} per edge, {MAX_VOXELS:.3g} voxels): corrupt header?")


def _refuse_2d(src: str, dims_xyz) -> None:
    dims = [int(d) for d in dims_xyz]
    if len(dims) < 3 or min(dims[:3]) < 2:
        txt = " x ".join(str(d) for d in dims)
        raise InputError(f"{src}: a 2-D image ({txt}); a volume needs at least 2 slices along each axis")


#: Largest voxel spacing accepted (mm): beyond it the header's geometry is corrupt.
_MAX_SPACING_MM = 1e5


def _check_spacing_physical(src: str, affine: np.ndarray) -> None:
    """Refuse a voxel size no scanner makes (its squares would overflow in every later norm)."""
    with np.errstate(over="ignore", invalid="ignore"):
        sp = np.sqrt((affine[:3, :3] ** 2).sum(axis=0))
    if not np.isfinite(sp).all() or sp.max() > _MAX_SPACING_MM:
        txt = " x ".join(f"{v:.4g}" for v in sp)
        raise InputError(f"{src}: voxel spacing {txt} mm from the header (spacing/direction fields) is not "
                         f"physical (more than {_MAX_SPACING_MM:g} mm per voxel); the header is corrupt")


def _spacing_of(affine: np.ndarray) -> tuple[float, float, float]:
    return tuple(float(v) for v in np.linalg.norm(affine[:3, :3], axis=0))


def _finish(arr: np.ndarray, affine: np.ndarray, src: str, notes: list[str], *,
            modality: str | None = None, unit: str | None = None, name_hint: str = "") -> Volume:
    """Validate voxels [z, y, x] and geometry, settle dtype and modality, build the Volume."""
    arr = np.asarray(arr)
    if arr.ndim != 3:
        raise InputError(f"{src}: {arr.ndim}-D data of shape {arr.shape}; mrviewer reads 3-D scalar volumes")
    nz, ny, nx = arr.shape
    _refuse_2d(src, (nx, ny, nz))
    k = arr.dtype.kind
    if k == "b":
        arr = arr.astype(np.uint8)
    elif k not in "iuf":
        raise InputError(f"{src}: voxel type {arr.dtype} is not a real scalar; mrviewer reads scalar volumes")
    if arr.dtype.kind == "f":
        if arr.dtype != np.float32:
            arr = arr.astype(np.float32)
        finite = np.isfinite(arr)
        if not finite.all():
            bad = int(finite.size - np.count_nonzero(finite))
            raise InputError(f"{src}: {bad} voxel(s) are NaN or infinite; mrviewer needs finite values "
                             f"(replace them in the file)")
        del finite
    arr = np.ascontiguousarray(arr)
    affine = np.array(affine, dtype=np.float64)
    if affine.shape != (4, 4) or not np.isfinite(affine).all():
        raise InputError(f"{src}: the voxel-to-patient transform is not finite; the header is corrupt")
    _check_spacing_physical(src, affine)
    if abs(np.linalg.det(affine[:3, :3])) < 1e-12:
        raise InputError(f"{src}: degenerate geometry (zero spacing or parallel axes); the header is corrupt")
    affine[3] = (0.0, 0.0, 0.0, 1.0)
    if modality is None:
        modality, guessed_unit, more = guess_modality(name_hint or src, float(arr.min()))
        notes = notes + more
        if unit is None:
            unit = guessed_unit
    if unit is None:
        unit = "HU" if modality == "CT" else ""
    return Volume(voxels=arr, spacing=_spacing_of(affine), affine=affine, modality=modality,
                  unit=unit, source=src, notes=list(notes))


def _int_result_dtype(lo: float, hi: float, candidates) -> np.dtype | None:
    for c in candidates:
        c = np.dtype(c)
        if c.kind in "iu":
            info = np.iinfo(c)
            if info.min <= lo and hi <= info.max:
                return c
    return None


def _rescale(raw: np.ndarray, slope: float, inter: float, prefer=()) -> np.ndarray:
    """raw * slope + inter; integer result kept integer when exact, else float32."""
    slope, inter = float(slope), float(inter)
    if slope == 1.0 and inter == 0.0:
        return raw
    if raw.dtype.kind in "iub" and slope.is_integer() and inter.is_integer():
        a, b = float(raw.min()) * slope + inter, float(raw.max()) * slope + inter
        dt = _int_result_dtype(min(a, b), max(a, b), tuple(prefer) + (raw.dtype, np.int16, np.int32))
        if dt is not None:
            if slope == 1.0:
                out = raw.astype(dt)
                out += dt.type(inter)
                return out
            return (raw.astype(np.int64) * int(slope) + int(inter)).astype(dt)
    out = raw.astype(np.float32)
    if slope != 1.0:
        out *= np.float32(slope)
    if inter != 0.0:
        out += np.float32(inter)
    return out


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


def _has_dicm_magic(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            head = fh.read(132)
    except OSError:
        return False
    return len(head) == 132 and head[128:132] == b"DICM"


# --------------------------------------------------------------------------------------
# numpy / pyvista
# --------------------------------------------------------------------------------------

def _from_array(arr: np.ndarray, spacing, src: str, notes: list[str], name_hint: str = "") -> Volume:
    if spacing is None:
        raise InputError(f"{src}: has no geometry; give --spacing sx,sy,sz (mm)")
    if arr.ndim != 3:
        raise InputError(f"{src}: {arr.ndim}-D array of shape {arr.shape}; expected 3-D [z, y, x]")
    nz, ny, nx = arr.shape
    _check_dims(src, (nx, ny, nz), "array has")
    affine = np.diag([spacing[0], spacing[1], spacing[2], 1.0])
    notes = notes + [f"array axes taken as [z, y, x] with spacing {spacing[0]:g} x {spacing[1]:g} x "
                     f"{spacing[2]:g} mm, origin 0, axes along LPS"]
    return _finish(arr, affine, src, notes, name_hint=name_hint)


def _read_npy(path: Path, spacing, notes: list[str]) -> Volume:
    src = str(path)
    if spacing is None:
        raise InputError(f"{src}: a .npy file has no geometry; give --spacing sx,sy,sz (mm)")
    with limits.CappedReader(path) as fh:  # a corrupt header length costs no memory
        try:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        except Exception as e:
            raise InputError(f"{src}: not a valid .npy file ({_one_line(e)})")
        data_start = fh.tell()
    if len(shape) != 3:
        raise InputError(f"{src}: {len(shape)}-D array of shape {tuple(shape)}; expected 3-D [z, y, x]")
    _check_dims(src, shape[::-1])
    if dtype.hasobject:
        raise InputError(f"{src}: holds Python objects (pickled data); mrviewer reads numeric arrays only")
    need = data_start + int(np.prod(shape)) * dtype.itemsize
    have = path.stat().st_size
    if have < need:
        raise InputError(f"{src}: truncated: the header declares {need} bytes, the file has {have}")
    limits.check_memory(src, need - data_start, f"shape {tuple(shape)} of {dtype}")
    arr = np.load(path, allow_pickle=False)
    return _from_array(arr, spacing, src, notes, name_hint=src)


def _from_imagedata(img, src: str, notes: list[str]) -> Volume:
    nx, ny, nz = (int(d) for d in img.dimensions)
    _check_dims(src, (nx, ny, nz), "image has")
    _refuse_2d(src, (nx, ny, nz))
    scalars = img.point_data.active_scalars
    if scalars is None and len(img.point_data.keys()) > 0:
        scalars = img.point_data[img.point_data.keys()[0]]
    if scalars is None:
        raise InputError(f"{src}: no point-data scalars (cell data only or empty); mrviewer needs point data")
    a = np.asarray(scalars)
    if a.ndim != 1 and not (a.ndim == 2 and a.shape[1] == 1):
        raise InputError(f"{src}: {a.shape[1]}-component point data; mrviewer reads scalar volumes")
    if a.size != nx * ny * nz:
        raise InputError(f"{src}: {a.size} scalars for {nx} x {ny} x {nz} points; the file is corrupt")
    arr = np.array(a.reshape(nz, ny, nx), copy=True)  # VTK: x fastest -> C order [z, y, x]
    direction = np.asarray(getattr(img, "direction_matrix", np.eye(3)), dtype=np.float64)
    affine = np.eye(4)
    affine[:3, :3] = direction @ np.diag(np.asarray(img.spacing, dtype=np.float64))
    affine[:3, 3] = np.asarray(img.origin, dtype=np.float64)
    return _finish(arr, affine, src, notes, name_hint=src)


# --- VTK XML header, checked before VTK reads the file ------------------------------
# VTK allocates what the header declares and aborts the process (std::bad_alloc,
# std::length_error) on absurd values, so every size is checked here first.

_VTK_TYPES = {"Int8": 1, "UInt8": 1, "Int16": 2, "UInt16": 2, "Int32": 4, "UInt32": 4,
              "Int64": 8, "UInt64": 8, "Float32": 4, "Float64": 8}
_VTK_COMPRESSORS = ("vtkZLibDataCompressor", "vtkLZ4DataCompressor", "vtkLZMADataCompressor")
_VTI_TAG = re.compile(rb"<(/?)([A-Za-z_][\w.:-]*)((?:[^<>\"']|\"[^\"]*\"|'[^']*')*)>")
_VTI_MAX_TAGS = 10000


def _xml_attrs(tag: bytes, src: str, at: int) -> dict:
    import xml.etree.ElementTree as ET

    text = tag if tag.endswith(b"/>") else tag[:-1] + b"/>"
    try:
        return dict(ET.fromstring(text).attrib)
    except ET.ParseError:
        raise InputError(f"{src}: malformed XML tag {tag[:80]!r} at byte {at}; not a VTK XML file")


def _vti_scan(fh, src: str) -> tuple[list[tuple], int | None]:
    """The tags of a VTK XML file up to ``<AppendedData>``: ``[(name, attrs or None for an
    end tag, start byte, end byte, empty-element tag?)]`` and where the appended data starts
    (after its ``_``).
    Read in chunks; the text between tags (inline array data) is skipped, never kept."""
    tags: list[tuple] = []
    buf, base = b"", 0
    while True:
        chunk = fh.read(limits.CHUNK)
        buf += chunk
        pos = 0
        for m in _VTI_TAG.finditer(buf):
            name, at = m.group(2).decode("latin-1"), base + m.start()
            attrs = None if m.group(1) else _xml_attrs(m.group(0), src, at)
            tags.append((name, attrs, at, base + m.end(), m.group(3).rstrip().endswith(b"/")))
            pos = m.end()
            if name == "AppendedData" and attrs is not None:
                return tags, _vti_underscore(fh, src, base + pos)
            if len(tags) > _VTI_MAX_TAGS:
                raise InputError(f"{src}: more than {_VTI_MAX_TAGS} XML tags; not a VTK image file")
        cut = buf.rfind(b"<", pos)
        cut = len(buf) if cut < 0 else cut
        base, buf = base + cut, buf[cut:]
        if len(buf) > 65536:
            raise InputError(f"{src}: an XML tag longer than 64 KiB at byte {base}; the file is corrupt")
        if not chunk:
            return tags, None


def _vti_underscore(fh, src: str, pos: int) -> int:
    fh.seek(pos)
    head = fh.read(4096)
    k = len(head) - len(head.lstrip())
    if head[k:k + 1] != b"_":
        raise InputError(f"{src}: <AppendedData> without the '_' that starts its data; the file is corrupt")
    return pos + k + 1


def _vti_extent(src: str, tag: str, attrs: dict, key: str) -> list[int]:
    text = attrs.get(key)
    try:
        ext = [int(v) for v in (text or "").split()]
    except ValueError:
        ext = []
    if len(ext) != 6 or any(ext[2 * i + 1] < ext[2 * i] for i in range(3)):
        raise InputError(f"{src}: unreadable {tag} {key} '{text}': expected 6 integers x0 x1 y0 y1 z0 z1 "
                         f"with x0 <= x1, y0 <= y1, z0 <= z1")
    return ext


def _vti_file_attrs(src: str, tags: list[tuple]) -> dict:
    """The <VTKFile> attributes, checked: type ImageData, header type, compressor, byte order."""
    f = next((a for n, a, *_ in tags if n == "VTKFile" and a is not None), None)
    if f is None:
        raise InputError(f"{src}: not a VTK XML file (no <VTKFile> tag)")
    if f.get("type") != "ImageData":
        raise InputError(f"{src}: VTKFile type '{f.get('type')}', not ImageData; mrviewer reads image volumes")
    checks = (("header_type", ("UInt32", "UInt64"), "UInt32"), ("byte_order", ("LittleEndian", "BigEndian"),
              "LittleEndian"), ("compressor", _VTK_COMPRESSORS + ("",), ""))
    for key, allowed, default in checks:
        f.setdefault(key, default)
        if f[key] not in allowed:
            raise InputError(f"{src}: VTKFile {key} '{f[key]}' is not one of {', '.join(a for a in allowed if a)}")
    return f


def _vti_arrays(src: str, tags: list[tuple], whole: list[int], size: int) -> list[dict]:
    """Each <DataArray> with its section, its tuple count and where its inline text lies."""
    arrays, section, piece, covered = [], None, None, 0
    for i, (name, attrs, start, end, empty) in enumerate(tags):
        if attrs is None:
            section = None if name in ("PointData", "CellData", "FieldData") else section
            continue
        if name == "Piece":
            piece = _vti_extent(src, "Piece", attrs, "Extent")
            if any(piece[2 * k] < whole[2 * k] or piece[2 * k + 1] > whole[2 * k + 1] for k in range(3)):
                raise InputError(f"{src}: Piece Extent '{attrs['Extent']}' lies outside WholeExtent")
            covered += _extent_count(piece)
        elif name in ("PointData", "CellData", "FieldData"):
            section = name
        elif name == "DataArray" and section is not None:
            text = (end, end if empty else tags[i + 1][2] if i + 1 < len(tags) else size)  # to the next tag
            arrays.append(_vti_array(src, attrs, section, piece, whole, text))
    if piece is None:
        raise InputError(f"{src}: no <Piece> in the ImageData; the file holds no image data")
    if covered < _extent_count(whole):  # VTK allocates the whole extent, pieces fill it
        raise InputError(f"{src}: its Piece Extent(s) cover {covered:,} of the {_extent_count(whole):,} points of "
                         f"WholeExtent '{' '.join(str(v) for v in whole)}'; wrong WholeExtent or missing pieces")
    return arrays


def _extent_count(ext, cells: bool = False) -> int:
    """Points (or cells) of a VTK extent x0 x1 y0 y1 z0 z1, as an exact Python int."""
    dims = [ext[2 * k + 1] - ext[2 * k] + 1 for k in range(3)]
    if cells:
        dims = [max(d - 1, 1) for d in dims]
    return int(np.prod(np.array(dims, dtype=object)))


def _vti_array(src: str, attrs: dict, section: str, piece, whole, text) -> dict:
    name = attrs.get("Name", "(unnamed)")
    what = f"{section} DataArray '{name}'"
    vtype, fmt = attrs.get("type", ""), attrs.get("format", "ascii")
    try:
        ncomp = int(attrs.get("NumberOfComponents", "1"))
        offset = int(attrs.get("offset", "0"))
        tuples = int(attrs.get("NumberOfTuples", "0"))
    except ValueError:
        raise InputError(f"{src}: {what}: NumberOfComponents/offset/NumberOfTuples are not integers")
    if vtype not in _VTK_TYPES:
        raise InputError(f"{src}: {what}: type '{vtype}' is not a VTK numeric type "
                         f"({', '.join(_VTK_TYPES)}); mrviewer reads numeric volumes")
    if ncomp < 1:
        raise InputError(f"{src}: {what}: NumberOfComponents {ncomp}; must be a positive integer")
    if fmt not in ("ascii", "binary", "appended") or offset < 0 or tuples < 0:
        raise InputError(f"{src}: {what}: format '{fmt}' offset {offset} NumberOfTuples {tuples}; expected "
                         f"format ascii, binary or appended and non-negative numbers")
    if section == "FieldData":
        count = out = tuples
    elif piece is None:
        raise InputError(f"{src}: {what} outside a <Piece>; the file is corrupt")
    else:
        count = _extent_count(piece, section == "CellData")
        out = _extent_count(whole, section == "CellData")  # what VTK allocates for it
    size = ncomp * _VTK_TYPES[vtype]
    return {"what": what, "fmt": fmt, "offset": offset, "text": text,
            "nbytes": count * size, "values": count * ncomp, "out_bytes": out * size}


def _vti_read_stored(fh, src: str, what: str, pos: int, nbytes: int, b64: bool) -> bytes:
    """The first ``nbytes`` bytes of stored data at ``pos`` (decoded when base64)."""
    import base64
    import binascii

    fh.seek(pos)
    if not b64:
        out = fh.read(nbytes)
    else:
        nchar = 4 * -(-nbytes // 3)
        raw = fh.read(nchar + 256).lstrip()[:nchar]
        try:
            out = base64.b64decode(raw, validate=True)[:nbytes]
        except (binascii.Error, ValueError):
            raise InputError(f"{src}: {what}: its base64 data header is not base64; the file is corrupt")
    if len(out) < nbytes:
        raise InputError(f"{src}: {what}: the file ends inside its data header; truncated file")
    return out


def _vti_check_array(fh, src: str, a: dict, fmt: dict, appended: int | None, size: int) -> int:
    """The array's stored block header must declare exactly its extent's bytes, and the stored
    data must fit where it lies (its inline text or the rest of the file). Returns its
    compression block size (VTK allocates one such block to decompress), 0 when uncompressed."""
    what, n = a["what"], a["nbytes"]
    if a["fmt"] == "ascii":
        have = a["text"][1] - a["text"][0]
        if have < 2 * a["values"] - 1:
            raise InputError(f"{src}: {what}: {have} bytes of ASCII text cannot hold the {a['values']:,} values "
                             f"its extent needs; truncated file or wrong Extent")
        return 0
    if a["fmt"] == "appended":
        if appended is None:
            raise InputError(f"{src}: {what} is format appended but the file has no <AppendedData>")
        pos, b64 = appended + a["offset"], fmt["appended_encoding"] != "raw"
        have = size - pos
    else:
        pos, b64 = a["text"][0], True
        have = a["text"][1] - a["text"][0]
    w = 8 if fmt["header_type"] == "UInt64" else 4
    dt = np.dtype(("<" if fmt["byte_order"] == "LittleEndian" else ">") + f"u{w}")
    block = 0
    if not fmt["compressor"]:
        declared = np.frombuffer(_vti_read_stored(fh, src, what, pos, w, b64), dt)[0]
        stored = w + int(declared)
        if int(declared) != n:
            raise InputError(f"{src}: {what}: its data block declares {int(declared):,} bytes, the extent x "
                             f"NumberOfComponents x type needs {n:,}; wrong Extent or corrupt data")
    else:
        stored, block = _vti_compressed_size(fh, src, what, pos, b64, w, dt, n, have)
    need = 4 * -(-stored // 3) if b64 else stored
    if need > have:
        raise InputError(f"{src}: {what}: needs {need:,} bytes of stored data, only {max(have, 0):,} are in "
                         f"the file; truncated file or wrong Extent")
    return block


def _vti_compressed_size(fh, src, what, pos, b64, w, dt, n, have) -> tuple[int, int]:
    """(stored size, block size) of a compressed array, its block header checked against ``n`` bytes."""
    head = np.frombuffer(_vti_read_stored(fh, src, what, pos, 3 * w, b64), dt).astype(object)
    nblocks, bsize, last = (int(v) for v in head)
    total = 0 if nblocks == 0 else (nblocks - 1) * bsize + (last or bsize)
    if total != n or (nblocks and bsize == 0):
        raise InputError(f"{src}: {what}: its compressed blocks hold {total:,} bytes, the extent x "
                         f"NumberOfComponents x type needs {n:,}; wrong Extent or corrupt data")
    if last > bsize:  # VTK would size a buffer by bsize - last: std::bad_alloc
        raise InputError(f"{src}: {what}: its last compressed block ({last:,} bytes) is larger than the block "
                         f"size ({bsize:,} bytes) of its header; corrupt data")
    hlen = (3 + nblocks) * w
    if (4 * -(-hlen // 3) if b64 else hlen) > have:
        raise InputError(f"{src}: {what}: its header of {nblocks:,} compressed blocks does not fit in the "
                         f"file; truncated file or corrupt data")
    sizes = np.frombuffer(_vti_read_stored(fh, src, what, pos, hlen, b64), dt)[3:]
    body = int(sizes.sum(dtype=np.uint64))
    if b64:  # header and blocks are base64-encoded separately
        return 3 * -(-hlen // 3) + 3 * -(-body // 3), bsize
    return hlen + body, bsize


def _check_vti_header(path: Path, src: str) -> list[int]:
    """Check a .vti file's XML header before VTK reads it; return its WholeExtent."""
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        tags, appended = _vti_scan(fh, src)
        fmt = _vti_file_attrs(src, tags)
        image = next((a for n, a, *_ in tags if n == "ImageData" and a is not None), None)
        if image is None:
            raise InputError(f"{src}: not a VTK XML ImageData file (no <ImageData> tag)")
        whole = _vti_extent(src, "ImageData", image, "WholeExtent")
        _check_dims(src, [whole[1] - whole[0] + 1, whole[3] - whole[2] + 1, whole[5] - whole[4] + 1],
                    "ImageData WholeExtent declares")
        if appended is None and not any(n == "VTKFile" and a is None for n, a, *_ in tags):
            raise InputError(f"{src}: truncated: the file ends before </VTKFile>")
        arrays = _vti_arrays(src, tags, whole, size)
        app = next((a for n, a, *_ in tags if n == "AppendedData" and a is not None), {})
        fmt["appended_encoding"] = app.get("encoding", "raw")
        block = max([_vti_check_array(fh, src, a, fmt, appended, size) for a in arrays] + [0])
        total = sum(a["out_bytes"] for a in arrays)
        blocks = f" in compressed blocks of {limits.fmt_bytes(block)}" if block else ""
        limits.check_memory(src, total + block, f"WholeExtent '{image['WholeExtent']}' with {len(arrays)} "
                            f"DataArray(s){blocks}")
    return whole


def _read_vti(path: Path, notes: list[str]) -> Volume:
    src = str(path)
    ext = _check_vti_header(path, src)
    import pyvista as pv
    from vtkmodules.vtkCommonCore import vtkObject
    from vtkmodules.vtkIOXML import vtkXMLImageDataReader

    reader = vtkXMLImageDataReader()
    reader.SetFileName(src)
    shown = vtkObject.GetGlobalWarningDisplay()
    vtkObject.GlobalWarningDisplayOff()  # VTK would print its errors straight to the terminal
    try:
        reader.Update()
    finally:
        vtkObject.SetGlobalWarningDisplay(shown)
    out = reader.GetOutput()
    want = (ext[1] - ext[0] + 1, ext[3] - ext[2] + 1, ext[5] - ext[4] + 1)
    if out is None or tuple(out.GetDimensions()) != want or out.GetPointData().GetNumberOfArrays() == 0:
        raise InputError(f"{src}: VTK could not read the image data (truncated or corrupt file?)")
    img = pv.wrap(out)
    return _from_imagedata(img, src, notes)


# --------------------------------------------------------------------------------------
# NIfTI
# --------------------------------------------------------------------------------------

def _read_nifti(path: Path, notes: list[str]) -> Volume:
    import nibabel as nib

    src = str(path)
    try:
        img = nib.load(src)
    except Exception as e:
        raise InputError(f"{src}: not a readable NIfTI file ({type(e).__name__}: {_one_line(e)})")
    if not isinstance(img, (nib.Nifti1Image, nib.Nifti2Image)):
        raise InputError(f"{src}: nibabel reads it as {type(img).__name__}, not NIfTI")
    hdr = img.header
    shape = tuple(int(s) for s in hdr.get_data_shape())
    if len(shape) < 3:
        _check_dims(src, shape)
        _refuse_2d(src, shape)
    _check_dims(src, shape)
    _refuse_2d(src, shape[:3])
    extra = shape[3:]
    if int(np.prod(extra, dtype=np.int64)) > 1:
        if len([e for e in extra if e > 1]) > 1 or hdr.get_intent()[0] not in ("none", "time series"):
            raise InputError(f"{src}: {len(shape)}-D image {shape} (vector/multi-component data); "
                             f"mrviewer reads 3-D scalar volumes")
        notes.append(f"{len(shape)}-D image with {int(np.prod(extra))} volumes; took the first")
    dtype = hdr.get_data_dtype()
    if dtype.fields is not None or dtype.kind not in "iuf":
        raise InputError(f"{src}: voxel type {dtype} (RGB or complex) is not supported; mrviewer reads scalar volumes")
    slope = float(img.dataobj.slope) if img.dataobj.slope is not None else 1.0
    inter = float(img.dataobj.inter) if img.dataobj.inter is not None else 0.0
    if not np.isfinite(slope) or slope == 0.0:
        slope = 1.0
    if not np.isfinite(inter):
        inter = 0.0
    out_item = 4 if (slope, inter) != (1.0, 0.0) else dtype.itemsize
    offset = int(img.dataobj.offset)  # img.header's vox_offset is reset to 0 by nibabel
    raw = _nifti_first_volume(path, src, offset, shape, dtype, copies=1 + 2 * max(out_item / dtype.itemsize, 1))
    data = _rescale(raw, slope, inter)
    del raw
    if slope != 1.0 or inter != 0.0:
        notes.append(f"applied scl_slope {slope:g}, scl_inter {inter:g} -> {data.dtype}")
    sform, qform = int(hdr["sform_code"]), int(hdr["qform_code"])
    if sform == 0 and qform == 0:
        notes.append("no qform/sform in the header: orientation unknown, affine from pixdim only")
    affine = _LPS_FROM_RAS @ img.affine
    arr = np.ascontiguousarray(data.transpose(2, 1, 0))  # nibabel [x, y, z] -> [z, y, x]
    del data
    return _finish(arr, affine, src, notes, name_hint=src)


def _nifti_first_volume(path: Path, src: str, offset: int, shape, dtype, copies: float) -> np.ndarray:
    """The stored values [x, y, z] of the first 3-D volume, read without trusting the header:
    the declared size is checked against the file (uncompressed) and the memory available,
    and a gzip stream is decompressed into a buffer of exactly that size, never beyond."""
    n3 = int(np.prod(shape[:3], dtype=np.int64))
    nbytes = n3 * dtype.itemsize
    what = f"dim {' x '.join(str(d) for d in shape)} of {dtype.name} at vox_offset {offset}"
    if src.lower().endswith(".gz"):
        limits.check_memory(src, nbytes, what, copies=copies)
        with open(path, "rb") as fh:
            buf, _ = limits.inflate_exact(fh, src, nbytes, f"the header ({what})", skip=offset)
        return buf.view(dtype).reshape(shape[:3], order="F")
    total = offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    limits.check_fits_file(src, total, path.stat().st_size, f"the header ({what})")
    limits.check_memory(src, nbytes, what, copies=copies)
    flat = np.fromfile(path, dtype=dtype, count=n3, offset=offset)
    return flat.reshape(shape[:3], order="F")


# --------------------------------------------------------------------------------------
# NRRD
# --------------------------------------------------------------------------------------

_NRRD_SPACES = {
    "left-posterior-superior": np.diag([1.0, 1.0, 1.0]), "lps": np.diag([1.0, 1.0, 1.0]),
    "right-anterior-superior": np.diag([-1.0, -1.0, 1.0]), "ras": np.diag([-1.0, -1.0, 1.0]),
    "left-anterior-superior": np.diag([1.0, -1.0, 1.0]), "las": np.diag([1.0, -1.0, 1.0]),
}


#: Longest NRRD header read (the header ends at the first blank line).
_NRRD_HEAD_LIMIT = 1 << 20


def _nrrd_header(path: Path, src: str) -> tuple[dict, int]:
    """(header fields, byte offset of attached data), reading at most 1 MiB of the file."""
    import io

    import nrrd

    with open(path, "rb") as fh:
        head = fh.read(_NRRD_HEAD_LIMIT)
        more = bool(fh.read(1))
    m = re.search(rb"\r?\n\r?\n", head)  # the first blank line ends the header
    if m:
        head = head[:m.end()]
    elif more:
        raise InputError(f"{src}: no end of the NRRD header (a blank line) in its first 1 MiB; "
                         f"not a NRRD file, or a corrupt one")
    cut = "" if m else "; truncated? no blank line ends the header"
    try:
        hdr = nrrd.read_header(io.BytesIO(head))
    except Exception as e:
        raise InputError(f"{src}: not a readable NRRD header ({type(e).__name__}: {_one_line(e)}){cut}")
    if not m and "datafile" not in hdr and "data file" not in hdr:
        raise InputError(f"{src}: truncated: the NRRD header ends without the blank line before its data")
    return hdr, len(head)


def _nrrd_data_file(path: Path, src: str, hdr: dict) -> Path | None:
    name = hdr.get("datafile", hdr.get("data file"))
    if name is None:
        return None
    name = str(name)
    if name.upper().startswith("LIST") or "%" in name:
        raise InputError(f"{src}: NRRD 'data file: {name}' (one file per slice) is not supported; "
                         f"save the volume as one .nrrd")
    dpath = Path(name) if os.path.isabs(name) else path.parent / name
    limits.check_regular_file(dpath, f"the 'data file' of {src}")
    return dpath


def _nrrd_data(path: Path, src: str, hdr: dict, data_start: int, sizes: list[int]) -> np.ndarray:
    """Voxels in C order (the header axes reversed), read without trusting 'sizes': checked
    against the memory available and the file, and decompressed into a buffer of exactly
    that size (pynrrd would decompress all of a gzip stream first)."""
    import nrrd

    try:
        dtype = nrrd.reader._determine_datatype(hdr)
    except KeyError:
        raise InputError(f"{src}: NRRD 'type: {hdr.get('type')}' is not a NRRD scalar type; the header is corrupt")
    n = int(np.prod(sizes, dtype=np.int64))
    nbytes = n * dtype.itemsize
    what = f"'sizes: {' '.join(str(v) for v in sizes)}' of type {hdr.get('type')}"
    limits.check_memory(src, nbytes, what)
    enc = str(hdr.get("encoding", "")).lower()
    skip = int(hdr.get("byteskip", hdr.get("byte skip", 0)))
    lines = int(hdr.get("lineskip", hdr.get("line skip", 0)))
    dpath = _nrrd_data_file(path, src, hdr)
    if enc not in ("raw", "gzip", "gz", "bzip2", "bz2") or (skip < 0 and enc != "raw") or lines < 0:
        with open(path, "rb") as fh:  # ASCII text (bounded by the file's size): pynrrd
            fh.seek(data_start)
            flat = nrrd.read_data(hdr, fh, src, index_order="C").reshape(-1)
        return flat.reshape(sizes[::-1])
    dsrc = str(dpath or path)
    with open(dpath or path, "rb") as fh:
        fh.seek(0 if dpath else data_start)
        for _ in range(lines):
            fh.readline(_NRRD_HEAD_LIMIT)
        flat = _nrrd_stored(fh, dsrc, enc, skip, dtype, n, what)
    return flat.reshape(sizes[::-1])


def _nrrd_stored(fh, dsrc: str, enc: str, skip: int, dtype: np.dtype, n: int, what: str) -> np.ndarray:
    nbytes = n * dtype.itemsize
    if enc == "raw":
        size = os.fstat(fh.fileno()).st_size
        start = size - nbytes if skip == -1 else fh.tell() + skip  # byte skip -1: the data ends the file
        limits.check_fits_file(dsrc, nbytes, size if skip == -1 else size - start, what)
        fh.seek(start)
        return np.fromfile(fh, dtype=dtype, count=n)
    if enc in ("gzip", "gz"):
        buf, more = limits.inflate_exact(fh, dsrc, nbytes, what, skip=skip)
    else:
        import bz2

        buf = limits.empty_bytes(nbytes)
        stream = bz2.BZ2File(fh)
        if skip:
            limits.read_into(stream, limits.empty_bytes(skip))
        filled, more = limits.read_into(stream, buf)
        if filled < nbytes:
            raise InputError(f"{dsrc}: truncated: the {enc} data holds {filled:,} bytes, {what} needs {nbytes:,}")
    if more:
        raise InputError(f"{dsrc}: the {enc} data holds more than the {nbytes:,} bytes {what} declares; "
                         f"the 'sizes' or 'type' field is wrong")
    return buf.view(dtype)


def _check_nrrd_vectors(src: str, hdr: dict, dirs: np.ndarray, sizes: list[int]) -> None:
    """'space directions': one 3-D vector (or none) per axis; 'space origin': one 3-D point."""
    if dirs.ndim != 2 or dirs.shape != (len(sizes), 3):
        raise InputError(f"{src}: NRRD 'space directions' of shape {dirs.shape} for {len(sizes)} axes ('sizes'); "
                         f"mrviewer needs one 3-D vector (or none) per axis")
    origin = hdr.get("space origin")
    if origin is not None and np.asarray(origin).size != 3:
        raise InputError(f"{src}: NRRD 'space origin' has {np.asarray(origin).size} value(s); mrviewer needs a "
                         f"3-D point")


def _read_nrrd(path: Path, notes: list[str]) -> Volume:
    src = str(path)
    hdr, data_start = _nrrd_header(path, src)
    sizes = [int(s) for s in np.atleast_1d(hdr.get("sizes", []))]
    if not sizes:
        raise InputError(f"{src}: NRRD header without 'sizes'")
    _check_dims(src, sizes)
    dirs = hdr.get("space directions")
    if dirs is not None:
        dirs = np.asarray(dirs, dtype=np.float64)
        _check_nrrd_vectors(src, hdr, dirs, sizes)
        spatial = [i for i in range(len(sizes)) if np.all(np.isfinite(dirs[i]))]
    else:
        kinds = [str(k).lower() for k in hdr.get("kinds", ["domain"] * len(sizes))]
        spatial = [i for i, k in enumerate(kinds) if k in ("domain", "space")]
    other = [i for i in range(len(sizes)) if i not in spatial]
    if any(sizes[i] > 1 for i in other):
        raise InputError(f"{src}: {len(other)} non-spatial axis/axes of size {[sizes[i] for i in other]} "
                         f"(vector/multi-component data); mrviewer reads scalar volumes")
    if len(spatial) < 3:
        _refuse_2d(src, [sizes[i] for i in spatial])
    if len(spatial) > 3:
        raise InputError(f"{src}: {len(spatial)}-D NRRD; mrviewer reads 3-D scalar volumes")
    try:
        data = _nrrd_data(path, src, hdr, data_start, sizes)
    except (InputError, MemoryError):
        raise
    except Exception as e:
        raise InputError(f"{src}: truncated or corrupt NRRD data ({type(e).__name__}: {_one_line(e)})")
    # C order: data axes are the header axes reversed; drop size-1 non-spatial axes.
    keep = [len(sizes) - 1 - i for i in spatial]
    drop = tuple(a for a in range(data.ndim) if a not in keep)
    if drop:
        data = data.squeeze(axis=drop)
    space = str(hdr.get("space", "")).lower()
    affine = np.eye(4)
    if dirs is not None:
        D = dirs[spatial][:, :3].T  # columns = axis directions (x, y, z)
        origin = np.asarray(hdr.get("space origin", np.zeros(3)), dtype=np.float64)[:3]
        if space in _NRRD_SPACES:
            flip = _NRRD_SPACES[space]
        else:
            flip = np.eye(3)
            notes.append(f"NRRD space '{space or 'none'}' taken as LPS")
        affine[:3, :3] = flip @ D
        affine[:3, 3] = flip @ origin
    else:
        sp = np.asarray(hdr.get("spacings", [1.0] * len(sizes)), dtype=np.float64).reshape(-1)
        if sp.size != len(sizes):
            raise InputError(f"{src}: NRRD 'spacings' has {sp.size} value(s) for {len(sizes)} axes ('sizes')")
        sp = np.where(np.isfinite(sp), sp, 1.0)
        affine[:3, :3] = np.diag(np.abs(sp[spatial]))
        notes.append("NRRD without space directions: orientation unknown, axes taken as LPS")
    return _finish(data, affine, src, notes, name_hint=src)


# --------------------------------------------------------------------------------------
# MetaImage (.mha / .mhd), hand-written so sizes are checked before allocation
# --------------------------------------------------------------------------------------

_MET_TYPES = {
    "MET_UCHAR": "u1", "MET_CHAR": "i1", "MET_USHORT": "u2", "MET_SHORT": "i2",
    "MET_UINT": "u4", "MET_INT": "i4", "MET_ULONG": "u4", "MET_LONG": "i4",
    "MET_ULONG_LONG": "u8", "MET_LONG_LONG": "i8", "MET_FLOAT": "f4", "MET_DOUBLE": "f8",
}


def _parse_metaimage_header(path: Path) -> tuple[dict, int]:
    """Return (fields with upper-case keys, byte offset just after the header)."""
    src = str(path)
    fields: dict[str, str] = {}
    with open(path, "rb") as fh:
        pos = 0
        while True:
            line = fh.readline(4096)
            if not line:
                break
            pos += len(line)
            text = line.decode("latin-1").strip()
            if not text:
                continue
            if "=" not in text:
                raise InputError(f"{src}: not a MetaImage header (line without '=': {text[:40]!r})")
            key, _, value = text.partition("=")
            key = key.strip().upper()
            fields[key] = value.strip()
            if key == "ELEMENTDATAFILE":
                return fields, pos
            if pos > 1 << 20:
                break
    raise InputError(f"{src}: not a MetaImage file (no ElementDataFile line in the header)")


def _met_floats(src: str, fields: dict, key: str, n: int, default=None) -> np.ndarray:
    if key not in fields:
        if default is None:
            raise InputError(f"{src}: MetaImage header lacks {key}")
        return np.asarray(default, dtype=np.float64)
    try:
        vals = np.array([float(v) for v in fields[key].split()], dtype=np.float64)
    except ValueError:
        raise InputError(f"{src}: unreadable MetaImage {key} '{fields[key]}'")
    if vals.size != n:
        raise InputError(f"{src}: MetaImage {key} has {vals.size} values, NDims needs {n}")
    return vals


def _met_int(src: str, fields: dict, name: str, default: int) -> int:
    text = fields.get(name.upper(), "").strip()
    try:
        return int(text) if text else default
    except ValueError:
        raise InputError(f"{src}: unreadable MetaImage {name} '{text[:40]}': expected an integer")


def _met_bool(fields: dict, *keys: str) -> bool:
    for k in keys:
        if k in fields:
            return fields[k].strip().lower() in ("true", "1", "yes")
    return False


def _met_ascii(fh, dsrc: str, have: int, nvox: int, dtype: np.dtype) -> np.ndarray:
    """ASCII voxel values (BinaryData = False), parsed by numpy in one go."""
    limits.check_memory(dsrc, max(have, 0), "the ASCII voxel text", copies=5)
    try:
        vals = np.fromstring(fh.read().decode("latin-1"), dtype=np.float64, sep=" ")
    except ValueError:  # numpy >= 2.3: text that is no number
        raise InputError(f"{dsrc}: the ASCII voxel data (BinaryData = False) holds text that is not a number; "
                         f"corrupt file or wrong BinaryData")
    if vals.size < nvox:
        raise InputError(f"{dsrc}: truncated: {vals.size} readable ASCII values, DimSize needs {nvox}")
    return vals[:nvox].astype(dtype)


def _met_compressed(fh, dsrc: str, fields: dict, have: int, nbytes: int, what: str) -> np.ndarray:
    """zlib/gzip voxel data, decompressed into a buffer of exactly the declared size."""
    field = fields.get("COMPRESSEDDATASIZE", "").strip()
    try:
        csize = int(field or 0) or have
    except ValueError:
        raise InputError(f"{dsrc}: unreadable MetaImage CompressedDataSize '{field}'")
    if csize < 0 or csize > have:
        raise InputError(f"{dsrc}: CompressedDataSize {csize} does not fit: the file holds {max(have, 0):,} bytes "
                         f"of data past the header; truncated file or wrong CompressedDataSize")
    return limits.inflate_exact(fh, dsrc, nbytes, what, max_in=csize)[0]


def _read_metaimage(path: Path, notes: list[str]) -> Volume:
    src = str(path)
    fields, header_end = _parse_metaimage_header(path)
    if fields.get("OBJECTTYPE", "Image").strip().lower() != "image":
        raise InputError(f"{src}: MetaImage ObjectType '{fields['OBJECTTYPE']}' is not an Image")
    try:
        ndims = int(fields["NDIMS"])
    except (KeyError, ValueError):
        raise InputError(f"{src}: MetaImage header lacks a valid NDims")
    try:
        dims = [int(v) for v in fields.get("DIMSIZE", "").split()]
    except ValueError:
        raise InputError(f"{src}: unreadable MetaImage DimSize '{fields.get('DIMSIZE')}'")
    if len(dims) != ndims:
        raise InputError(f"{src}: MetaImage DimSize '{fields.get('DIMSIZE', '')}' does not match NDims {ndims}")
    channels = _met_int(src, fields, "ElementNumberOfChannels", 1)
    _check_dims(src, dims + ([channels] if channels != 1 else []))
    if ndims < 3:
        _refuse_2d(src, dims)
    if ndims > 3:
        if any(d > 1 for d in dims[3:]):
            raise InputError(f"{src}: {ndims}-D MetaImage; mrviewer reads 3-D scalar volumes")
        dims = dims[:3]
    if channels != 1:
        raise InputError(f"{src}: {channels}-channel MetaImage; mrviewer reads scalar volumes")
    etype = fields.get("ELEMENTTYPE", "").strip().upper()
    if etype not in _MET_TYPES:
        raise InputError(f"{src}: unsupported MetaImage ElementType '{etype or '(missing)'}'")
    msb = _met_bool(fields, "BINARYDATABYTEORDERMSB", "ELEMENTBYTEORDERMSB")
    dtype = np.dtype(_MET_TYPES[etype]).newbyteorder(">" if msb else "<")
    nvox = int(np.prod(dims))
    nbytes = nvox * dtype.itemsize

    datafile = fields["ELEMENTDATAFILE"].strip()
    if datafile.upper() == "LOCAL":
        data_path, offset = path, header_end
    elif datafile.upper().startswith("LIST") or "%" in datafile:
        raise InputError(f"{src}: MetaImage with one file per slice (ElementDataFile {datafile}) is not "
                         f"supported; merge the slices into one .mha")
    else:
        data_path = (path.parent / datafile)
        if not data_path.exists():
            raise InputError(f"{src}: its data file {data_path} (ElementDataFile) does not exist")
        limits.check_regular_file(data_path, f"ElementDataFile of {src}")
        offset = 0
    binary = fields.get("BINARYDATA", "True").strip().lower() in ("true", "1", "yes")
    compressed = _met_bool(fields, "COMPRESSEDDATA")
    hsize = _met_int(src, fields, "HeaderSize", 0)
    what = f"DimSize {' '.join(str(d) for d in dims)} of {etype}"
    limits.check_memory(src, nbytes, what)

    with open(data_path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if data_path != path and hsize > 0:
            offset = hsize
        elif data_path != path and hsize == -1 and not compressed:
            offset = max(size - nbytes, 0)
        fh.seek(offset)
        if not binary:
            flat = _met_ascii(fh, str(data_path), size - offset, nvox, dtype)
        elif compressed:
            flat = _met_compressed(fh, str(data_path), fields, size - offset, nbytes, what).view(dtype)
        else:
            limits.check_fits_file(str(data_path), nbytes, size - offset, what)
            flat = np.fromfile(fh, dtype=dtype, count=nvox)
    arr = flat.reshape(dims[2], dims[1], dims[0]).astype(dtype.newbyteorder("="))  # x fastest

    if "ELEMENTSPACING" in fields:
        spacing = _met_floats(src, fields, "ELEMENTSPACING", ndims)[:3]
    else:
        spacing = _met_floats(src, fields, "ELEMENTSIZE", ndims, [1.0] * ndims)[:3]
    if not np.all(np.isfinite(spacing)) or spacing.min() <= 0:
        raise InputError(f"{src}: MetaImage ElementSpacing {spacing.tolist()} is not positive")
    origin = None
    for key in ("OFFSET", "ORIGIN", "POSITION"):
        if key in fields:
            origin = _met_floats(src, fields, key, ndims)[:3]
            break
    if origin is None:
        origin = np.zeros(3)
    matrix = None
    for key in ("TRANSFORMMATRIX", "ROTATION", "ORIENTATION"):
        if key in fields:
            matrix = _met_floats(src, fields, key, ndims * ndims).reshape(ndims, ndims)[:3, :3]
            break
    if matrix is None:
        matrix = np.eye(3)
    affine = np.eye(4)
    # ITK/MetaIO: row i of TransformMatrix is the direction of voxel axis i (LPS).
    affine[:3, :3] = matrix.T @ np.diag(spacing)
    affine[:3, 3] = origin
    mod = fields.get("MODALITY", "").strip().upper()
    modality = {"MET_MOD_CT": "CT", "MET_MOD_MR": "MR"}.get(mod)
    return _finish(arr, affine, src, notes, modality=modality, name_hint=src)


# --------------------------------------------------------------------------------------
# DICOM
# --------------------------------------------------------------------------------------

_FORCE_SUFFIXES = {"", ".dcm", ".dicom", ".dic", ".ima"}


def _dcm_header(f: Path):
    """Header (no pixels) of a DICOM file, or None when f is not DICOM."""
    import pydicom
    from pydicom.errors import InvalidDicomError

    magic = _has_dicm_magic(f)
    forced = not magic and f.suffix.lower() in _FORCE_SUFFIXES  # old files without the preamble
    try:
        with limits.CappedReader(f) as fh:  # a corrupt element length costs no memory
            ds = pydicom.dcmread(fh, stop_before_pixels=True, force=forced)
    except InvalidDicomError:
        return None
    except PermissionError:
        raise InputError(f"{f}: permission denied; check the file's permissions")
    except Exception as e:
        if magic:
            raise InputError(f"{f}: corrupt or truncated DICOM header ({type(e).__name__}: {_one_line(e)})")
        return None
    if forced:
        try:  # without the DICM magic, accept only what really looks like DICOM
            if not any(k in ds for k in ("SOPClassUID", "Modality", "Rows")):
                return None
        except Exception:
            return None
    return ds


def _sop_class(ds):
    meta = getattr(ds, "file_meta", None)
    uid = (meta.get("MediaStorageSOPClassUID") if meta is not None else None) or ds.get("SOPClassUID")
    return uid


def _claims_image(ds) -> bool:
    """True for a file whose SOP class is an image storage class (so it should have pixels)."""
    try:
        uid = _sop_class(ds)
        return uid is not None and "Image Storage" in str(getattr(uid, "name", ""))
    except Exception:
        return False


def _floats(ds, name: str):
    v = ds.get(name)
    if v is None:
        return None
    items = v if hasattr(v, "__iter__") and not isinstance(v, (str, bytes)) else [v]
    try:
        return [float(x) for x in items]
    except (TypeError, ValueError):
        return None


def _slice_record(f: Path, ds) -> dict | None:
    """What we need from one slice's header, or None when it is not an image."""
    try:
        if "Rows" not in ds or "Columns" not in ds or "DirectoryRecordSequence" in ds:
            return None
        rec = {
            "path": f,
            "series": str(ds.get("SeriesInstanceUID", "") or "(no SeriesInstanceUID)"),
            "rows": int(ds.Rows), "cols": int(ds.Columns),
            "frames": int(ds.get("NumberOfFrames", 1) or 1),
            "ipp": _floats(ds, "ImagePositionPatient"),
            "iop": _floats(ds, "ImageOrientationPatient"),
            "ps": _floats(ds, "PixelSpacing") or _floats(ds, "ImagerPixelSpacing"),
            "slope": float(ds.get("RescaleSlope", 1) or 1),
            "inter": float(ds.get("RescaleIntercept", 0) or 0),
            "modality": str(ds.get("Modality", "") or ""),
            "desc": str(ds.get("SeriesDescription", "") or ""),
            "tilt": ds.get("GantryDetectorTilt"),
            "spp": int(ds.get("SamplesPerPixel", 1) or 1),
            "bits": int(ds.get("BitsAllocated", 16) or 16),
        }
    except Exception as e:
        raise InputError(f"{f}: unreadable DICOM header values ({type(e).__name__}: {_one_line(e)})")
    return rec


def _read_dicom_file(path: Path, notes: list[str]) -> Volume:
    src = str(path)
    ds = _dcm_header(path)
    if ds is None:
        raise InputError(f"{src}: not a DICOM file")
    rec = _slice_record(path, ds)
    if rec is None:
        raise InputError(f"{src}: a DICOM file without an image (no Rows/Columns)")
    if rec["frames"] > 1:
        raise InputError(f"{src}: multi-frame (enhanced) DICOM with {rec['frames']} frames is not supported; "
                         f"export the series as single-frame slices into a folder")
    raise InputError(f"{src}: a single DICOM slice is a 2-D image; a volume needs at least 2 slices: "
                     f"give the folder that holds the whole series")


def _read_dicom_dir(path: Path, series: str | None, notes: list[str]) -> Volume:
    src = str(path)
    files = sorted(p for p in path.rglob("*") if p.is_file() and not p.name.startswith("."))
    if not files:
        raise InputError(f"{src}: empty directory (no files); expected a DICOM series")
    groups: dict[str, list[dict]] = {}
    n_dicom = 0
    for f in _progress(files, len(files), "scanning DICOM headers"):
        ds = _dcm_header(f)
        if ds is None:
            continue
        n_dicom += 1
        rec = _slice_record(f, ds)
        if rec is not None:
            groups.setdefault(rec["series"], []).append(rec)
        elif _claims_image(ds):
            raise InputError(f"{f}: truncated or corrupt DICOM file: an image (SOP class "
                             f"{_sop_class(ds).name}) without Rows/Columns; remove or replace it")
    if not groups:
        if n_dicom == 0:
            raise InputError(f"{src}: no DICOM files among its {len(files)} file(s); expected a DICOM series "
                             f"(for other formats give the file itself)")
        raise InputError(f"{src}: {n_dicom} DICOM file(s) but no images among them (reports, DICOMDIR, ...)")

    def label(uid):
        d = groups[uid][0]["desc"]
        return f"{uid} ({len(groups[uid])} slices{', ' + d if d else ''})"

    ranked = sorted(groups, key=lambda u: (-len(groups[u]), u))
    if series is not None:
        if series not in groups:
            raise InputError(f"{src}: no series {series} here; available: " + "; ".join(label(u) for u in ranked))
        uid = series
    else:
        uid = ranked[0]
    if len(groups) > 1:
        others = [u for u in ranked if u != uid]
        more = "; ".join(label(u) for u in others[:5]) + ("; ..." if len(others) > 5 else "")
        notes.append(f"folder holds {len(groups)} series; took {label(uid)}; use --series UID for another: {more}")
    return _read_dicom_series(src, uid, groups[uid], notes)


#: A gap along the slice normal this many times the typical gap is no run of missing slices:
#: the slice beyond it is misplaced (dropped, with a note, when it is a single end slice) or,
#: when that is ambiguous, the series is refused.
_OUTLIER_GAP = 10.0
#: Slice positions spread over more than this along the normal (mm) fit no patient.
_MAX_SPAN_MM = 3000.0


def _read_dicom_series(src: str, uid: str, recs: list[dict], notes: list[str]) -> Volume:
    first = recs[0]
    _check_series_slices(src, uid, recs)
    row, col, normal, dr, dc = _series_axes(src, uid, recs, notes)
    recs, ipp, t, med = _sorted_slices(src, uid, recs, normal, notes)
    affine, plan = _series_grid(src, uid, recs, ipp, t, med, (row, col, normal, dr, dc), notes)
    _check_series_memory(src, uid, recs, plan)
    raw, lo, hi = _read_slice_pixels(recs, first["rows"], first["cols"])
    vox = _rescale_slices(raw, recs, lo, hi)
    del raw
    modality = first["modality"].upper()
    modality = modality if modality in ("CT", "MR") else "OT"
    unit = "HU" if modality == "CT" else ""
    if plan is not None:
        nz, ny, nx, step, oy, ox = plan
        fill = float(vox.min())
        vox = _resample_slices(vox, t, oy, ox, step, nz, ny, nx, fill)
    return _finish(vox, affine, src, notes, modality=modality, unit=unit)


def _check_series_slices(src: str, uid: str, recs: list[dict]) -> None:
    """One stackable grey-scale series: single-frame, same size, positions and orientations known."""
    first = recs[0]
    if any(r["frames"] > 1 for r in recs):
        raise InputError(f"{src}: series {uid} is multi-frame (enhanced) DICOM, not supported; "
                         f"export it as single-frame slices")
    if any(r["spp"] != 1 for r in recs):
        raise InputError(f"{src}: series {uid} holds colour images (SamplesPerPixel {first['spp']}); "
                         f"mrviewer reads grey-scale CT/MR")
    if len(recs) < 2:
        raise InputError(f"{src}: series {uid} has a single slice: a 2-D image; a volume needs at least 2 slices")
    sizes = sorted({(r["cols"], r["rows"]) for r in recs})
    if len(sizes) > 1:
        txt = ", ".join(f"{c}x{r}" for c, r in sizes)
        raise InputError(f"{src}: series {uid} mixes slice sizes ({txt}); cannot stack them into one volume")
    _check_dims(src, (first["cols"], first["rows"], len(recs)), f"series {uid} has")
    bad = [r["path"].name for r in recs if r["ipp"] is None or r["iop"] is None
           or len(r["ipp"]) != 3 or len(r["iop"]) != 6]
    if bad:
        raise InputError(f"{src}: series {uid}: {len(bad)} slice(s) lack ImagePositionPatient/"
                         f"ImageOrientationPatient (e.g. {bad[0]}); cannot place them in space")
    if not all(np.isfinite(r["ipp"]).all() and np.isfinite(r["iop"]).all() for r in recs):
        raise InputError(f"{src}: series {uid}: ImagePositionPatient/ImageOrientationPatient values that are "
                         f"not finite numbers; the headers are corrupt")
    iops = np.array([r["iop"] for r in recs])
    if np.abs(iops - iops[0]).max() > 1e-3:
        raise InputError(f"{src}: series {uid} mixes slice orientations (ImageOrientationPatient differs); "
                         f"cannot stack them into one volume")


def _series_axes(src: str, uid: str, recs: list[dict], notes: list[str]):
    """(row, column, normal) unit vectors and the (row, column) pixel spacing of a series."""
    first = recs[0]
    ps = first["ps"]
    if ps is None or len(ps) != 2 or not np.isfinite(ps).all() or min(ps) <= 0:
        ps = [1.0, 1.0]
        notes.append("no PixelSpacing in the headers: assumed 1 x 1 mm")
    elif any(r["ps"] is None or np.abs(np.subtract(r["ps"], ps)).max() > 1e-4 for r in recs):
        raise InputError(f"{src}: series {uid} mixes pixel spacings; cannot stack them into one volume")
    dr, dc = float(ps[0]), float(ps[1])  # PixelSpacing = (row spacing, column spacing)
    row = np.array(first["iop"][:3])
    col = np.array(first["iop"][3:])
    if min(np.linalg.norm(row), np.linalg.norm(col), np.linalg.norm(np.cross(row, col))) < 0.5:
        raise InputError(f"{src}: series {uid}: ImageOrientationPatient {first['iop']} is not two unit "
                         f"direction cosines; the headers are corrupt")
    row /= np.linalg.norm(row)
    col /= np.linalg.norm(col)
    normal = np.cross(row, col)
    normal /= np.linalg.norm(normal)
    return row, col, normal, dr, dc


def _sorted_slices(src: str, uid: str, recs: list[dict], normal, notes: list[str]):
    """Slices sorted along the normal, a single misplaced end slice dropped: (recs, ipp, t, median gap)."""
    ipp = np.array([r["ipp"] for r in recs])
    t = ipp @ normal
    order = np.argsort(t, kind="stable")
    recs, ipp, t = [recs[i] for i in order], ipp[order], t[order]
    keep = _misplaced_slice(src, uid, recs, t, notes)
    if keep is not None:
        recs, ipp, t = [recs[i] for i in keep], ipp[keep], t[keep]
    span = float(t[-1] - t[0])
    if span > _MAX_SPAN_MM:
        raise InputError(f"{src}: series {uid}: slice positions span {span / 1000:.2f} m along the slice normal "
                         f"(from {recs[0]['path'].name} to {recs[-1]['path'].name}), more than any patient: "
                         f"ImagePositionPatient is wrong in some slices")
    gaps = np.diff(t)
    pos_gaps = gaps[gaps > 1e-3]
    med = float(np.median(pos_gaps)) if pos_gaps.size else 0.0
    dup = gaps <= max(1e-3, 0.05 * med)
    if dup.any():
        i = int(np.argmax(dup))
        raise InputError(f"{src}: series {uid} has slices at the same position ({int(dup.sum())} duplicate(s), "
                         f"e.g. {recs[i]['path'].name} and {recs[i + 1]['path'].name} at {t[i]:.2f} mm along "
                         f"the normal): several echoes/phases/time points in one series are not supported")
    return recs, ipp, t, med


def _misplaced_slice(src: str, uid: str, recs: list[dict], t: np.ndarray, notes: list[str]):
    """Indices of the slices to keep when one end slice lies far beyond the others (with a note);
    None when all is well; refuses a jump that leaves more than one slice on each side."""
    gaps = np.diff(t)
    pos = np.sort(gaps[gaps > 1e-3])
    if len(t) < 3 or pos.size < 2:
        return None
    ref = float(np.median(pos[:-1]))  # the typical gap, the largest one left out
    big = np.nonzero(gaps > _OUTLIER_GAP * ref)[0]
    if big.size == 0:
        return None
    i = int(big[0])
    if big.size == 1 and i in (0, len(gaps) - 1):
        k = 0 if i == 0 else len(t) - 1
        notes.append(f"dropped slice {recs[k]['path'].name}: its ImagePositionPatient lies {gaps[i]:.1f} mm "
                     f"along the slice normal from the next slice, {gaps[i] / ref:.0f} times the typical gap "
                     f"of {ref:.3g} mm (a misplaced slice)")
        return np.delete(np.arange(len(t)), k)
    raise InputError(f"{src}: series {uid}: slice positions jump by {gaps[i]:.1f} mm between "
                     f"{recs[i]['path'].name} and {recs[i + 1]['path'].name} ({big.size} such jump(s), the "
                     f"typical gap is {ref:.3g} mm): ImagePositionPatient is wrong in some slices or the series "
                     f"holds separate stacks; give a folder with one contiguous stack")


def _series_grid(src: str, uid: str, recs, ipp, t, med, axes, notes: list[str]):
    """(affine, resampling plan or None): a regular untilted series is used as it is; else the
    plan (nz, ny, nx, step, row offsets, column offsets) of a regular orthogonal grid."""
    row, col, normal, dr, dc = axes
    rows, cols = recs[0]["rows"], recs[0]["cols"]
    gaps = np.diff(t)
    inplane = (ipp - ipp[0]) - (t - t[0])[:, None] * normal
    u = inplane @ row  # in-plane drift along the row direction (mm)
    v = inplane @ col  # ... along the column direction (mm)
    drift = float(np.hypot(u, v).max())
    tilted = drift > 0.05 * min(dr, dc)
    tol = max(1e-3, 0.02 * med)
    regular = bool(np.abs(gaps - med).max() <= tol)
    affine = np.eye(4)
    affine[:3, 0] = row * dc
    affine[:3, 1] = col * dr
    affine[:3, 3] = ipp[0]
    if regular and not tilted:
        affine[:3, 2] = normal * float((t[-1] - t[0]) / (len(t) - 1))
        return affine, None
    step = _resampled_step(gaps, med, tol, regular, t, notes)
    if not tilted:
        u = np.zeros_like(u)
        v = np.zeros_like(v)
    _check_drift(src, uid, recs, t, u, v, cols * dc, rows * dr)
    umin, umax, vmin, vmax = float(u.min()), float(u.max()), float(v.min()), float(v.max())
    nx = cols + int(np.ceil((umax - umin) / dc - 0.01))
    ny = rows + int(np.ceil((vmax - vmin) / dr - 0.01))
    nz = int(np.floor((t[-1] - t[0]) / step + 1e-3)) + 1
    _check_dims(src, (nx, ny, nz), "resampling would give")
    if tilted:
        stack_dir = ipp[-1] - ipp[0]
        cosang = abs(float(stack_dir @ normal)) / float(np.linalg.norm(stack_dir))
        angle = float(np.degrees(np.arccos(min(1.0, cosang))))
        tag = recs[0]["tilt"]
        tagtxt = f", GantryDetectorTilt {float(tag):g} deg" if tag not in (None, "") else ""
        notes.append(f"resampled gantry tilt {angle:.1f} deg{tagtxt} onto a regular grid: slices shifted "
                     f"in-plane by up to {drift:.1f} mm, grid widened to {nx} x {ny} to keep all data")
    affine[:3, 2] = normal * step
    affine[:3, 3] = ipp[0] + umin * row + vmin * col
    return affine, (nz, ny, nx, step, (vmin - v) / dr, (umin - u) / dc)


def _resampled_step(gaps, med, tol, regular, t, notes: list[str]) -> float:
    """Slice spacing of the regular grid (see the module doc), with a note on why it is needed."""
    ratio = gaps / med
    whole = np.abs(ratio - np.round(ratio)) <= max(0.05, tol / med)
    if not regular and whole.all():
        where = np.nonzero(np.round(ratio) >= 2)[0]
        listed = ", ".join(f"{gaps[i]:.2f} mm between {t[i]:.2f} and {t[i + 1]:.2f}" for i in where[:5])
        more = f" and {where.size - 5} more" if where.size > 5 else ""
        notes.append(f"missing slice(s): {int(np.round(ratio[where]).sum() - where.size)} slice(s) absent, "
                     f"gap of {listed}{more} mm along the slice normal (spacing {med:.3g} mm); filled by "
                     f"linear interpolation")
        return med
    if not regular:
        step = float(gaps[gaps >= 0.5 * med].min())
        notes.append(f"uneven slice gaps ({gaps.min():.3g}-{gaps.max():.3g} mm); resampled onto a regular "
                     f"{step:.3g} mm grid by linear interpolation along the slice normal")
        return step
    return float((t[-1] - t[0]) / (len(t) - 1))


def _check_drift(src: str, uid: str, recs, t, u, v, width: float, height: float) -> None:
    """In-plane drift (gantry tilt) wider than the field of view: some slice's position is wrong."""
    if float(np.ptp(u)) <= width and float(np.ptp(v)) <= height:
        return
    fit = lambda a: np.polyval(np.polyfit(t - t[0], a, 1), t - t[0])  # noqa: E731 - a tilt drifts linearly
    k = int(np.argmax(np.hypot(u - fit(u), v - fit(v))))
    raise InputError(f"{src}: series {uid}: slice positions drift in-plane by {float(np.ptp(u)):.1f} x "
                     f"{float(np.ptp(v)):.1f} mm, more than the {width:.0f} x {height:.0f} mm field of view "
                     f"(e.g. {recs[k]['path'].name}): ImagePositionPatient is wrong in some slices")


def _check_series_memory(src: str, uid: str, recs: list[dict], plan) -> None:
    """The stacked slices (and the resampled grid) must fit in memory, checked before any pixel read."""
    n, rows, cols = len(recs), recs[0]["rows"], recs[0]["cols"]
    item_in = max(1, max(r["bits"] for r in recs) // 8)
    exact = all(float(r["slope"]).is_integer() and float(r["inter"]).is_integer() for r in recs)
    item_out = max(item_in, 2) if exact else 4
    stack = n * rows * cols
    need = stack * (item_in + item_out)
    what = f"series {uid} of {n} slices of {cols} x {rows} (Rows/Columns)"
    if plan is not None:
        nz, ny, nx = plan[:3]
        need = max(need, stack * item_out + nz * ny * nx * item_out)
        what += f", resampled onto {nz} slices of {nx} x {ny} (from ImagePositionPatient),"
    limits.check_memory(src, stack * item_in, what, copies=need / (stack * item_in))


def _read_slice_pixels(recs: list[dict], rows: int, cols: int):
    """The slices' stored pixels stacked [slice, row, column], with each slice's min and max."""
    import pydicom

    raw = None
    lo = np.empty(len(recs))
    hi = np.empty(len(recs))
    for k, r in enumerate(_progress(recs, len(recs), "reading DICOM slices")):
        f = r["path"]
        ds = None
        try:
            with limits.CappedReader(f) as fh:  # a corrupt element length costs no memory
                ds = pydicom.dcmread(fh, force=not _has_dicm_magic(f))
            a = ds.pixel_array
        except MemoryError:
            raise
        except Exception as e:
            hint = _decoder_hint(ds)
            raise InputError(f"{f}: cannot decode the pixel data (truncated or corrupt?) "
                             f"({type(e).__name__}: {_one_line(e)}){hint}")
        if a.shape != (rows, cols):
            raise InputError(f"{f}: pixel data of shape {a.shape}, the header says {rows}x{cols}")
        if raw is None:
            raw = np.empty((len(recs), rows, cols), dtype=a.dtype)
        elif a.dtype != raw.dtype:
            raw = raw.astype(np.result_type(raw.dtype, a.dtype))
        raw[k] = a
        lo[k], hi[k] = a.min(), a.max()
        del ds, a
    return raw, lo, hi


def _decoder_hint(ds) -> str:
    """What to install when a slice's transfer syntax is compressed; '' when not (or unknown)."""
    try:
        ts = ds.file_meta.TransferSyntaxUID
        if ts.is_compressed:
            return f"; compressed transfer syntax {ts.name}: install pylibjpeg/pylibjpeg-libjpeg or gdcm"
    except Exception:  # no file meta, or a UID that is no transfer syntax (pydicom raises ValueError)
        pass
    return ""


def _rescale_slices(raw: np.ndarray, recs: list[dict], lo, hi) -> np.ndarray:
    """Per-slice RescaleSlope/Intercept to the modality unit (see the module doc for the dtype)."""
    slopes = np.array([r["slope"] for r in recs])
    inters = np.array([r["inter"] for r in recs])
    exact = raw.dtype.kind in "iu" and all(float(s).is_integer() for s in slopes) and \
        all(float(i).is_integer() for i in inters)
    out_lo = float((np.minimum(lo * slopes, hi * slopes) + inters).min())
    out_hi = float((np.maximum(lo * slopes, hi * slopes) + inters).max())
    dt = _int_result_dtype(out_lo, out_hi, (np.int16, raw.dtype, np.int32)) if exact else None
    identity = bool(np.all(slopes == 1.0) and np.all(inters == 0.0))
    if dt is None:
        dt = np.dtype(np.float32)
    if identity and dt == raw.dtype:
        return raw
    vox = raw if dt == raw.dtype else np.empty(raw.shape, dtype=dt)
    for k in range(len(recs)):
        if dt.kind == "f":
            vox[k] = raw[k].astype(np.float32) * np.float32(slopes[k]) + np.float32(inters[k])
        elif slopes[k] == 1.0:
            vox[k] = raw[k].astype(np.int32) + int(inters[k])
        else:
            vox[k] = raw[k].astype(np.int64) * int(slopes[k]) + int(inters[k])
    return vox


def _interp_axis(a: np.ndarray, pos: np.ndarray, axis: int):
    """Linear interpolation of a (float32) along one axis at positions pos; plus a validity mask."""
    n = a.shape[axis]
    i0 = np.floor(pos + 1e-6).astype(np.intp)
    f = np.clip(pos - i0, 0.0, 1.0).astype(np.float32)
    valid = (pos >= -1e-6) & (pos <= n - 1 + 1e-6)
    v0 = np.take(a, np.clip(i0, 0, n - 1), axis=axis)
    if np.all(f < 1e-6):
        return v0, valid
    v1 = np.take(a, np.clip(i0 + 1, 0, n - 1), axis=axis)
    shape = [1] * a.ndim
    shape[axis] = -1
    f = f.reshape(shape)
    return v0 + (v1 - v0) * f, valid


def _shift_slice(img: np.ndarray, oy: float, ox: float, ny: int, nx: int):
    """out[y, x] = img[y + oy, x + ox] (bilinear); returns (out, valid rows, valid columns)."""
    a = img.astype(np.float32, copy=False)
    tmp, vy = _interp_axis(a, np.arange(ny) + oy, 0)
    out, vx = _interp_axis(tmp, np.arange(nx) + ox, 1)
    return out, vy, vx


def _resample_slices(vox, t, oy, ox, step, nz, ny, nx, fill) -> np.ndarray:
    """Regular slices at t[0] + k*step: linear along the normal between neighbouring slices,
    each slice shifted in-plane by (oy, ox) pixels."""
    out = np.empty((nz, ny, nx), dtype=vox.dtype)
    is_int = vox.dtype.kind in "iu"
    cache: dict[int, np.ndarray] = {}

    def shifted(i):
        if i not in cache:
            if len(cache) > 2:
                cache.pop(min(cache))
            cache[i] = _shift_slice(vox[i], oy[i], ox[i], ny, nx)
        return cache[i]

    for k in range(nz):
        s = t[0] + k * step
        i = int(np.clip(np.searchsorted(t, s, side="right") - 1, 0, len(t) - 2))
        w = float(np.clip((s - t[i]) / (t[i + 1] - t[i]), 0.0, 1.0))
        if w < 1e-6:
            res, vy, vx = shifted(i)
        elif w > 1 - 1e-6:
            res, vy, vx = shifted(i + 1)
        else:
            (a0, vy0, vx0), (a1, vy1, vx1) = shifted(i), shifted(i + 1)
            res = a0 * np.float32(1.0 - w) + a1 * np.float32(w)
            vy, vx = vy0 & vy1, vx0 & vx1  # inside both neighbouring slices, else fill
        out[k] = np.rint(res) if is_int else res
        out[k, ~vy, :] = fill
        out[k][:, ~vx] = fill
    return out
