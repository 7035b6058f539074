"""DICOM folders and files (pydicom): header scan, series choice, stacking the slices, per-slice
rescale to the modality unit. The slice geometry (sorting, resampling) is in :mod:`.dicom_geometry`.

Owns DICOM's reading (:func:`read_dicom_dir`, :func:`read_dicom_file`); no state.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import limits
from ..errors import InputError
from ..volume import Volume
from .checks import check_dims, file_progress, finish_volume, int_result_dtype, one_line
from .dicom_geometry import resample_slices, series_axes, series_grid, sorted_slices


# --------------------------------------------------------------------------------------
# DICOM
# --------------------------------------------------------------------------------------

_FORCE_SUFFIXES = {"", ".dcm", ".dicom", ".dic", ".ima"}


def has_dicm_magic(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            head = fh.read(132)
    except OSError:
        return False
    return len(head) == 132 and head[128:132] == b"DICM"


def _dcm_header(f: Path):
    """Header (no pixels) of a DICOM file, or None when f is not DICOM."""
    import pydicom
    from pydicom.errors import InvalidDicomError

    magic = has_dicm_magic(f)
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
            raise InputError(f"{f}: corrupt or truncated DICOM header ({type(e).__name__}: {one_line(e)})")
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
        raise InputError(f"{f}: unreadable DICOM header values ({type(e).__name__}: {one_line(e)})")
    return rec


def read_dicom_file(path: Path, notes: list[str]) -> Volume:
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


def read_dicom_dir(path: Path, series: str | None, notes: list[str]) -> Volume:
    src = str(path)
    files = sorted(p for p in path.rglob("*") if p.is_file() and not p.name.startswith("."))
    if not files:
        raise InputError(f"{src}: empty directory (no files); expected a DICOM series")
    groups: dict[str, list[dict]] = {}
    n_dicom = 0
    for f in file_progress(files, len(files), "scanning DICOM headers"):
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
    first = recs[0]
    _check_series_slices(src, uid, recs)
    row, col, normal, dr, dc = series_axes(src, uid, recs, notes)
    recs, ipp, t, med = sorted_slices(src, uid, recs, normal, notes)
    affine, plan = series_grid(src, uid, recs, ipp, t, med, (row, col, normal, dr, dc), notes)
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
        vox = resample_slices(vox, t, oy, ox, step, nz, ny, nx, fill)
    return finish_volume(vox, affine, src, notes, modality=modality, unit=unit)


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
    check_dims(src, (first["cols"], first["rows"], len(recs)), f"series {uid} has")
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
    for k, r in enumerate(file_progress(recs, len(recs), "reading DICOM slices")):
        f = r["path"]
        ds = None
        try:
            with limits.CappedReader(f) as fh:  # a corrupt element length costs no memory
                ds = pydicom.dcmread(fh, force=not has_dicm_magic(f))
            a = ds.pixel_array
        except MemoryError:
            raise
        except Exception as e:
            hint = _decoder_hint(ds)
            raise InputError(f"{f}: cannot decode the pixel data (truncated or corrupt?) "
                             f"({type(e).__name__}: {one_line(e)}){hint}")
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
    """Per-slice RescaleSlope/Intercept to the modality unit (see the :mod:`mrviewer.reading` doc for the dtype)."""
    slopes = np.array([r["slope"] for r in recs])
    inters = np.array([r["inter"] for r in recs])
    exact = raw.dtype.kind in "iu" and all(float(s).is_integer() for s in slopes) and \
        all(float(i).is_integer() for i in inters)
    out_lo = float((np.minimum(lo * slopes, hi * slopes) + inters).min())
    out_hi = float((np.maximum(lo * slopes, hi * slopes) + inters).max())
    dt = int_result_dtype(out_lo, out_hi, (np.int16, raw.dtype, np.int32)) if exact else None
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
