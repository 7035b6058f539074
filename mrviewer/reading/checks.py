"""Checks and helpers that every reader of :mod:`mrviewer.reading` shares (no format, no reader library).

Owns the checks and notes every format's reader shares; no state.

Sizes and spacings refused before anything is allocated, the final
:class:`~mrviewer.volume.Volume` (dtype, geometry, modality guess), exact integer rescaling,
library warnings and log lines (nibabel, pydicom, pynrrd, VTK, ...) kept as notes, never on
stderr. A leaf: it imports none of the other reading modules.
"""
from __future__ import annotations

import contextlib
import logging
import os
import re
import sys
from pathlib import Path

import numpy as np

from .. import limits
from ..errors import InputError
from ..volume import MAX_EDGE, MAX_VOXELS, Volume


def guess_modality(name: str, vmin: float) -> tuple[str, str, list[str]]:
    """Guess (modality, unit, notes) of a file without a modality tag. See the :mod:`mrviewer.reading` doc."""
    lname = Path(name).name.lower()
    tokens = set(re.split(r"[^a-z0-9]+", lname))
    if -3100.0 <= vmin < -500.0:
        return "CT", "HU", []
    if "ct" in tokens or "cta" in tokens:
        return "CT", "", [f"file name says CT but the values (min {fmt_num(vmin)}) are not HU; unit left blank"]
    mr = {"mr", "mri", "t1", "t2", "t1w", "t2w", "flair", "dwi", "pd", "pdw", "bold", "swi", "adc", "mprage"}
    if tokens & mr:
        return "MR", "", []
    return "OT", "", []


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------

def warnings_to_notes(caught, notes: list[str], limit: int = 3) -> None:
    """Library warnings (pydicom, nibabel, ...) become notes instead of stderr noise."""
    seen: list[str] = []
    for w in caught:
        msg = f"{w.category.__name__}: {one_line(w.message)}"
        if msg not in seen:
            seen.append(msg)
    for msg in seen[:limit]:
        notes.append(f"reader warning: {msg[:300]}")
    if len(seen) > limit:
        notes.append(f"... and {len(seen) - limit} more reader warning(s)")


#: Loggers of the reader libraries: during a read their records are kept, never printed.
#: ("nibabel.global" gets its own stderr handler when nibabel is imported.)
_LIBRARY_LOGGERS = ("nibabel", "nibabel.global", "pydicom", "nrrd", "pyvista", "vtkmodules", "PIL",
                    "zarr", "numcodecs", "ome_zarr")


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
def library_logs_captured(records: list):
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


def logs_to_notes(records, notes: list[str], limit: int = 3) -> None:
    """Library log lines of WARNING and above become notes of a volume that was read."""
    seen: list[str] = []
    for r in records:
        if r.levelno < logging.WARNING:
            continue
        try:
            msg = f"{r.name}: {one_line(r.getMessage())}"
        except Exception:  # a library's malformed log call
            msg = f"{r.name}: {one_line(r.msg)}"
        if msg not in seen:
            seen.append(msg)
    notes.extend(f"reader log: {m[:300]}" for m in seen[:limit])
    if len(seen) > limit:
        notes.append(f"... and {len(seen) - limit} more reader log line(s)")


def one_line(e) -> str:
    s = str(e).strip()
    return re.sub(r"\s*\n\s*", "; ", s) if s else type(e).__name__


def fmt_num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else f"{v:.4g}"


def check_spacing(spacing) -> tuple[float, float, float]:
    try:
        sp = tuple(float(s) for s in spacing)
    except (TypeError, ValueError):
        raise InputError(f"spacing {spacing!r}: give three positive numbers in mm (sx, sy, sz)")
    if len(sp) != 3 or not all(np.isfinite(sp)) or min(sp) <= 0:
        raise InputError(f"spacing {spacing!r}: give three positive numbers in mm (sx, sy, sz)")
    return sp


def file_progress(iterable, total: int, desc: str):
    from tqdm import tqdm
    try:
        tty = sys.stderr.isatty()
    except (AttributeError, ValueError):
        tty = False
    return tqdm(iterable, total=total, desc=desc, unit="file", file=sys.stderr,
                disable=not tty, leave=False)


def check_dims(src: str, dims_xyz, what: str = "header declares") -> None:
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


def refuse_2d(src: str, dims_xyz) -> None:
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


def finish_volume(arr: np.ndarray, affine: np.ndarray, src: str, notes: list[str], *,
                  modality: str | None = None, unit: str | None = None, name_hint: str = "") -> Volume:
    """Validate voxels [z, y, x] and geometry, settle dtype and modality, build the Volume."""
    arr = np.asarray(arr)
    if arr.ndim != 3:
        raise InputError(f"{src}: {arr.ndim}-D data of shape {arr.shape}; mrviewer reads 3-D scalar volumes")
    nz, ny, nx = arr.shape
    refuse_2d(src, (nx, ny, nz))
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
    affine = _checked_affine(src, affine)
    if modality is None:
        modality, guessed_unit, more = guess_modality(name_hint or src, float(arr.min()))
        notes = notes + more
        if unit is None:
            unit = guessed_unit
    if unit is None:
        unit = "HU" if modality == "CT" else ""
    return Volume(voxels=arr, spacing=_spacing_of(affine), affine=affine, modality=modality,
                  unit=unit, source=src, notes=list(notes))


def _checked_affine(src: str, affine) -> np.ndarray:
    """The voxel-to-patient 4x4 as float64, refused when not finite, not physical or degenerate."""
    affine = np.array(affine, dtype=np.float64)
    if affine.shape != (4, 4) or not np.isfinite(affine).all():
        raise InputError(f"{src}: the voxel-to-patient transform is not finite; the header is corrupt")
    _check_spacing_physical(src, affine)
    if abs(np.linalg.det(affine[:3, :3])) < 1e-12:
        raise InputError(f"{src}: degenerate geometry (zero spacing or parallel axes); the header is corrupt")
    affine[3] = (0.0, 0.0, 0.0, 1.0)
    return affine


# --------------------------------------------------------------------------------------
# lazy volumes: memory-mapped files and chunked stores
# --------------------------------------------------------------------------------------

#: Uncompressed voxel data larger than this (bytes) is memory-mapped instead of read (.nii, .npy);
#: the environment variable ``MRVIEWER_MMAP_BYTES`` overrides it.
MMAP_BYTES = 1 << 30


def mmap_threshold() -> int:
    """Bytes of voxel data above which a raw file is memory-mapped: ``MRVIEWER_MMAP_BYTES`` or :data:`MMAP_BYTES`."""
    text = os.environ.get("MRVIEWER_MMAP_BYTES", "").strip()
    if not text:
        return MMAP_BYTES
    try:
        value = float(text)
        if not (np.isfinite(value) and value >= 0):
            raise ValueError
    except ValueError:
        raise InputError(f"MRVIEWER_MMAP_BYTES='{text}': give a number of bytes >= 0 (unset: {MMAP_BYTES})") from None
    return int(value)


def mapped_note(nbytes: int) -> str:
    return (f"memory-mapped ({limits.fmt_bytes(nbytes)}, above the {limits.fmt_bytes(mmap_threshold())} threshold "
            f"of MRVIEWER_MMAP_BYTES): voxels read on demand")


def check_mappable(src: str, nbytes: int) -> None:
    """A memory map costs address space, not memory: refuse one beyond what RLIMIT_AS leaves."""
    head = limits.available_memory().get("address-space limit")
    if head is not None and nbytes > head:
        raise InputError(f"{src}: mapping its {limits.fmt_bytes(nbytes)} of voxels needs more address space than "
                         f"the {limits.fmt_bytes(head)} this process may still map (ulimit -v); raise the limit")


def _modality_by_name(name: str, vmin: float | None) -> tuple[str, str, list[str]]:
    """:func:`guess_modality` for voxels that were not read: by ``vmin`` when known, else by the name only."""
    if vmin is not None:
        return guess_modality(name, vmin)
    modality, unit, _ = guess_modality(name, float("nan"))  # NaN: never HU-like, so the name decides
    if modality != "CT":
        return modality, unit, []
    return modality, unit, ["file name says CT; the unit is not known without reading the voxels: left blank"]


#: z-slices a memory-mapped volume's modality guess looks at (:func:`sampled_min`).
SAMPLE_SLICES = 5


def sampled_min(voxels, n: int = SAMPLE_SLICES) -> float:
    """Minimum over ``n`` evenly spaced z-slices (the first and last included): an upper bound of the
    volume's minimum, enough for :func:`guess_modality`'s HU-like air test (CT has air at its borders)."""
    ks = np.unique(np.linspace(0, int(voxels.shape[0]) - 1, n).round().astype(int))
    return float(min(np.asarray(voxels[int(k)]).min() for k in ks))


def finish_lazy_volume(voxels, affine, src: str, notes: list[str], *, modality: str | None = None,
                       unit: str | None = None, name_hint: str = "", value_range: tuple[float, float] | None = None,
                       vmin: float | None = None) -> Volume:
    """:func:`finish_volume` for voxels that are not read (a ``numpy.memmap``, a Zarr array): the same shape,
    dtype and geometry rules, but no value is looked at. The dtype must already be final (an integer type
    or float32); float voxels are not checked for NaN/inf (a note says so). ``value_range``, when the
    source records one, is kept as the volume's range (no scan); the modality guess uses its minimum, else
    ``vmin`` (e.g. :func:`sampled_min`), else the name alone."""
    if len(voxels.shape) != 3:
        raise InputError(f"{src}: {len(voxels.shape)}-D data of shape {tuple(voxels.shape)}; "
                         f"mrviewer reads 3-D scalar volumes")
    nz, ny, nx = (int(n) for n in voxels.shape)
    check_dims(src, (nx, ny, nz))
    refuse_2d(src, (nx, ny, nz))
    dt = np.dtype(voxels.dtype)
    if not (dt.kind in "iu" or dt == np.float32):
        raise InputError(f"{src}: voxel type {dt} cannot be read lazily; mrviewer reads integer or float32 volumes")
    affine = _checked_affine(src, affine)
    notes = list(notes)
    if dt.kind == "f":
        notes.append("float voxels read lazily: not checked for NaN/inf")
    if modality is None:
        modality, guessed_unit, more = _modality_by_name(name_hint or src, vmin if value_range is None
                                                         else value_range[0])
        notes += more
        if unit is None:
            unit = guessed_unit
    if unit is None:
        unit = "HU" if modality == "CT" else ""
    vol = Volume(voxels=voxels, spacing=_spacing_of(affine), affine=affine, modality=modality, unit=unit,
                 source=src, notes=notes)
    if value_range is not None:
        # Volume.value_range's cache of a lazy volume's scan (mrviewer.volume), filled from the source's record
        vol.set_value_range(*value_range)
    return vol


def int_result_dtype(lo: float, hi: float, candidates) -> np.dtype | None:
    for c in candidates:
        c = np.dtype(c)
        if c.kind in "iu":
            info = np.iinfo(c)
            if info.min <= lo and hi <= info.max:
                return c
    return None


def rescale(raw: np.ndarray, slope: float, inter: float, prefer=()) -> np.ndarray:
    """raw * slope + inter; integer result kept integer when exact, else float32."""
    slope, inter = float(slope), float(inter)
    if slope == 1.0 and inter == 0.0:
        return raw
    if raw.dtype.kind in "iub" and slope.is_integer() and inter.is_integer():
        a, b = float(raw.min()) * slope + inter, float(raw.max()) * slope + inter
        dt = int_result_dtype(min(a, b), max(a, b), tuple(prefer) + (raw.dtype, np.int16, np.int32))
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
