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
* **Modality of non-DICOM files** (:func:`guess_modality`): "CT" with unit "HU" when the
  minimum value is HU-like air (``-3100 <= min < -500``); "CT" without a unit when only the
  file name says CT (a token ``ct``); "MR" when the file name holds an MR token (``mr``,
  ``mri``, ``t1``, ``t2``, ``flair``, ...); else "OT". MetaImage's ``Modality`` field
  is used when present.
* **World space of VTK files** (``.vti``, ``pyvista.ImageData``) and of ``.npy``/arrays is
  taken as LPS (origin 0 and identity axes for arrays).
"""
from __future__ import annotations

import os
import re
import sys
import warnings
import zlib
from pathlib import Path

import numpy as np

from .errors import InputError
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
    """Run a reader: library warnings become notes, any exception becomes one InputError line."""
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            vol = reader()
        _warnings_to_notes(caught, vol.notes)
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
        f"source:       {volume.source}",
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
        lines.extend(f"  - {n}" for n in volume.notes)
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
    with open(path, "rb") as fh:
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


def _read_vti(path: Path, notes: list[str]) -> Volume:
    src = str(path)
    with open(path, "rb") as fh:
        head = fh.read(65536).decode("latin-1")
    m = re.search(r"<ImageData[^>]*WholeExtent\s*=\s*\"([^\"]*)\"", head)
    if "<VTKFile" not in head or m is None:
        raise InputError(f"{src}: not a VTK XML ImageData file (no <VTKFile>/<ImageData WholeExtent>)")
    try:
        ext = [int(v) for v in m.group(1).split()]
    except ValueError:
        raise InputError(f"{src}: unreadable WholeExtent '{m.group(1)}'")
    if len(ext) != 6:
        raise InputError(f"{src}: unreadable WholeExtent '{m.group(1)}'")
    _check_dims(src, [ext[1] - ext[0] + 1, ext[3] - ext[2] + 1, ext[5] - ext[4] + 1])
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
    if not src.lower().endswith(".gz"):
        need = int(hdr.get_data_offset()) + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        have = path.stat().st_size
        if have < need:
            raise InputError(f"{src}: truncated: the header declares {need} bytes of data, the file has {have}")
    try:
        raw = np.asanyarray(img.dataobj.get_unscaled())
    except (EOFError, zlib.error, OSError, ValueError) as e:
        raise InputError(f"{src}: truncated or corrupt data ({type(e).__name__}: {_one_line(e)})")
    raw = raw.reshape(raw.shape[:3] + (-1,))[..., 0] if raw.ndim > 3 else raw
    slope = float(img.dataobj.slope) if img.dataobj.slope is not None else 1.0
    inter = float(img.dataobj.inter) if img.dataobj.inter is not None else 0.0
    if not np.isfinite(slope) or slope == 0.0:
        slope = 1.0
    if not np.isfinite(inter):
        inter = 0.0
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


# --------------------------------------------------------------------------------------
# NRRD
# --------------------------------------------------------------------------------------

_NRRD_SPACES = {
    "left-posterior-superior": np.diag([1.0, 1.0, 1.0]), "lps": np.diag([1.0, 1.0, 1.0]),
    "right-anterior-superior": np.diag([-1.0, -1.0, 1.0]), "ras": np.diag([-1.0, -1.0, 1.0]),
    "left-anterior-superior": np.diag([1.0, -1.0, 1.0]), "las": np.diag([1.0, -1.0, 1.0]),
}


def _read_nrrd(path: Path, notes: list[str]) -> Volume:
    import nrrd

    src = str(path)
    try:
        hdr = nrrd.read_header(src)
    except Exception as e:
        raise InputError(f"{src}: not a readable NRRD header ({type(e).__name__}: {_one_line(e)})")
    sizes = [int(s) for s in np.atleast_1d(hdr.get("sizes", []))]
    if not sizes:
        raise InputError(f"{src}: NRRD header without 'sizes'")
    _check_dims(src, sizes)
    dirs = hdr.get("space directions")
    if dirs is not None:
        dirs = np.asarray(dirs, dtype=np.float64)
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
        data, _ = nrrd.read(src, index_order="C")
    except Exception as e:
        raise InputError(f"{src}: truncated or corrupt NRRD data ({type(e).__name__}: {_one_line(e)})")
    data = np.asarray(data)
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
        sp = np.asarray(hdr.get("spacings", [1.0] * len(sizes)), dtype=np.float64)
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


def _met_bool(fields: dict, *keys: str) -> bool:
    for k in keys:
        if k in fields:
            return fields[k].strip().lower() in ("true", "1", "yes")
    return False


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
    channels = int(fields.get("ELEMENTNUMBEROFCHANNELS", "1") or 1)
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
        if not data_path.is_file():
            raise InputError(f"{src}: its data file {data_path} (ElementDataFile) does not exist")
        offset = 0
    binary = fields.get("BINARYDATA", "True").strip().lower() in ("true", "1", "yes")
    compressed = _met_bool(fields, "COMPRESSEDDATA")
    hsize = int(fields.get("HEADERSIZE", "0") or 0)
    dsrc = str(data_path)

    with open(data_path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if data_path != path and hsize > 0:
            offset = hsize
        elif data_path != path and hsize == -1 and not compressed:
            offset = max(size - nbytes, 0)
        fh.seek(offset)
        if not binary:
            text = fh.read().decode("latin-1").split()
            if len(text) < nvox:
                raise InputError(f"{dsrc}: truncated: {len(text)} ASCII values, DimSize needs {nvox}")
            flat = np.array(text[:nvox], dtype=np.float64).astype(dtype)
        elif compressed:
            csize = int(fields.get("COMPRESSEDDATASIZE", "0") or 0) or (size - offset)
            comp = fh.read(csize)
            if len(comp) < csize:
                raise InputError(f"{dsrc}: truncated: CompressedDataSize {csize}, only {len(comp)} bytes present")
            try:
                d = zlib.decompressobj(32 + 15)  # zlib or gzip wrapper
                raw = d.decompress(comp, nbytes)
            except zlib.error as e:
                raise InputError(f"{dsrc}: corrupt compressed voxel data (zlib: {e})")
            if len(raw) < nbytes:
                raise InputError(f"{dsrc}: truncated: {len(raw)} bytes of voxel data after decompression, "
                                 f"DimSize x {etype} needs {nbytes}")
            flat = np.frombuffer(raw, dtype=dtype, count=nvox)
        else:
            if size - offset < nbytes:
                raise InputError(f"{dsrc}: truncated: {size - offset} bytes of voxel data, "
                                 f"DimSize x {etype} needs {nbytes}")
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
        ds = pydicom.dcmread(str(f), stop_before_pixels=True, force=forced)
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


def _read_dicom_series(src: str, uid: str, recs: list[dict], notes: list[str]) -> Volume:
    import pydicom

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
    rows, cols = first["rows"], first["cols"]
    _check_dims(src, (cols, rows, len(recs)), f"series {uid} has")
    bad = [r["path"].name for r in recs if r["ipp"] is None or r["iop"] is None
           or len(r["ipp"]) != 3 or len(r["iop"]) != 6]
    if bad:
        raise InputError(f"{src}: series {uid}: {len(bad)} slice(s) lack ImagePositionPatient/"
                         f"ImageOrientationPatient (e.g. {bad[0]}); cannot place them in space")
    iops = np.array([r["iop"] for r in recs])
    if np.abs(iops - iops[0]).max() > 1e-3:
        raise InputError(f"{src}: series {uid} mixes slice orientations (ImageOrientationPatient differs); "
                         f"cannot stack them into one volume")
    ps = first["ps"]
    if ps is None or len(ps) != 2 or min(ps) <= 0:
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

    ipp = np.array([r["ipp"] for r in recs])
    t = ipp @ normal
    order = np.argsort(t, kind="stable")
    recs = [recs[i] for i in order]
    ipp, t = ipp[order], t[order]
    gaps = np.diff(t)
    pos_gaps = gaps[gaps > 1e-3]
    med = float(np.median(pos_gaps)) if pos_gaps.size else 0.0
    dup = gaps <= max(1e-3, 0.05 * med)
    if dup.any():
        i = int(np.argmax(dup))
        raise InputError(f"{src}: series {uid} has slices at the same position ({int(dup.sum())} duplicate(s), "
                         f"e.g. {recs[i]['path'].name} and {recs[i + 1]['path'].name} at {t[i]:.2f} mm along "
                         f"the normal): several echoes/phases/time points in one series are not supported")

    # --- pixel data, the chosen series only -------------------------------------------
    slopes = np.array([r["slope"] for r in recs])
    inters = np.array([r["inter"] for r in recs])
    raw = None
    lo = np.empty(len(recs))
    hi = np.empty(len(recs))
    for k, r in enumerate(_progress(recs, len(recs), "reading DICOM slices")):
        f = r["path"]
        ds = None
        try:
            ds = pydicom.dcmread(str(f), force=not _has_dicm_magic(f))
            a = ds.pixel_array
        except MemoryError:
            raise
        except Exception as e:
            ts = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
            hint = ""
            if ts is not None and getattr(ts, "is_compressed", False):
                hint = f"; compressed transfer syntax {ts.name}: install pylibjpeg/pylibjpeg-libjpeg or gdcm"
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

    # --- rescale to the modality unit ---------------------------------------------------
    exact = raw.dtype.kind in "iu" and all(float(s).is_integer() for s in slopes) and \
        all(float(i).is_integer() for i in inters)
    out_lo = float((np.minimum(lo * slopes, hi * slopes) + inters).min())
    out_hi = float((np.maximum(lo * slopes, hi * slopes) + inters).max())
    dt = _int_result_dtype(out_lo, out_hi, (np.int16, raw.dtype, np.int32)) if exact else None
    identity = bool(np.all(slopes == 1.0) and np.all(inters == 0.0))
    if dt is None:
        dt = np.dtype(np.float32)
    if identity and dt == raw.dtype:
        vox = raw
    else:
        vox = raw if dt == raw.dtype else np.empty(raw.shape, dtype=dt)
        for k in range(len(recs)):
            if dt.kind == "f":
                vox[k] = raw[k].astype(np.float32) * np.float32(slopes[k]) + np.float32(inters[k])
            elif slopes[k] == 1.0:
                vox[k] = raw[k].astype(np.int32) + int(inters[k])
            else:
                vox[k] = raw[k].astype(np.int64) * int(slopes[k]) + int(inters[k])
    del raw

    modality = first["modality"].upper()
    modality = modality if modality in ("CT", "MR") else "OT"
    unit = "HU" if modality == "CT" else ""

    # --- geometry ---------------------------------------------------------------------
    offs = ipp - ipp[0]
    along = t - t[0]
    inplane = offs - along[:, None] * normal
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
        dz = float((t[-1] - t[0]) / (len(t) - 1))
        affine[:3, 2] = normal * dz
        return _finish(vox, affine, src, notes, modality=modality, unit=unit)

    # --- irregular: resample onto a regular orthogonal grid ----------------------------
    ratio = gaps / med
    whole = np.abs(ratio - np.round(ratio)) <= max(0.05, tol / med)
    if not regular and whole.all():
        step = med
        where = np.nonzero(np.round(ratio) >= 2)[0]
        listed = ", ".join(f"{gaps[i]:.2f} mm between {t[i]:.2f} and {t[i + 1]:.2f}" for i in where[:5])
        more = f" and {where.size - 5} more" if where.size > 5 else ""
        notes.append(f"missing slice(s): {int(np.round(ratio[where]).sum() - where.size)} slice(s) absent, "
                     f"gap of {listed}{more} mm along the slice normal (spacing {med:.3g} mm); filled by "
                     f"linear interpolation")
    elif not regular:
        step = float(gaps[gaps >= 0.5 * med].min())
        notes.append(f"uneven slice gaps ({gaps.min():.3g}-{gaps.max():.3g} mm); resampled onto a regular "
                     f"{step:.3g} mm grid by linear interpolation along the slice normal")
    else:
        step = float((t[-1] - t[0]) / (len(t) - 1))
    if not tilted:
        u = np.zeros_like(u)
        v = np.zeros_like(v)
    umin, umax, vmin, vmax = float(u.min()), float(u.max()), float(v.min()), float(v.max())
    nx = cols + int(np.ceil((umax - umin) / dc - 0.01))
    ny = rows + int(np.ceil((vmax - vmin) / dr - 0.01))
    nz = int(np.floor((t[-1] - t[0]) / step + 1e-3)) + 1
    _check_dims(src, (nx, ny, nz), "resampling would give")
    if tilted:
        stack_dir = ipp[-1] - ipp[0]
        cosang = abs(float(stack_dir @ normal)) / float(np.linalg.norm(stack_dir))
        angle = float(np.degrees(np.arccos(min(1.0, cosang))))
        tag = first["tilt"]
        tagtxt = f", GantryDetectorTilt {float(tag):g} deg" if tag not in (None, "") else ""
        notes.append(f"resampled gantry tilt {angle:.1f} deg{tagtxt} onto a regular grid: slices shifted "
                     f"in-plane by up to {drift:.1f} mm, grid widened to {nx} x {ny} to keep all data")
    fill = float(vox.min())
    out = _resample_slices(vox, t, (vmin - v) / dr, (umin - u) / dc, step, nz, ny, nx, fill)
    del vox
    affine[:3, 2] = normal * step
    affine[:3, 3] = ipp[0] + umin * row + vmin * col
    return _finish(out, affine, src, notes, modality=modality, unit=unit)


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
