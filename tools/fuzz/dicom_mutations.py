"""DICOM mutations (pydicom): elements of one slice or of every slice, series-level edits
(positions, missing / extra / duplicate files, sub-folders), byte-level edits of one slice.

Same protocol as byte_mutations: ``m_*(rng, case, fname=None)`` returns a description or None.
"""
from __future__ import annotations

import io
import random

from .byte_mutations import m_bitflip, m_bytes, m_chunk, m_truncate


_DS_BAD = ("0", "-0", "-1", "nan", "NaN", "inf", "-inf", "1e30", "-1e30", "1e308", "1e-30", "abc", "",
           "1e400", "99999999999999999", "  ", "1.5")
_DICOM_EDITS = {
    "Rows": ("US", (0, 1, 2, 3, 7, 9, 16, 255, 256, 4096, 32768, 65535)),
    "Columns": ("US", (0, 1, 2, 5, 7, 16, 255, 256, 4096, 32768, 65535)),
    "BitsAllocated": ("US", (0, 1, 8, 12, 24, 32, 64, 65535)),
    "BitsStored": ("US", (0, 1, 8, 12, 17, 32, 64)),
    "HighBit": ("US", (0, 7, 15, 16, 31, 255)),
    "PixelRepresentation": ("US", (0, 1, 2, 65535)),
    "SamplesPerPixel": ("US", (0, 1, 2, 3, 4, 65535)),
    "PlanarConfiguration": ("US", (0, 1, 2)),
    "PhotometricInterpretation": ("CS", ("MONOCHROME1", "RGB", "PALETTE COLOR", "YBR_FULL_422", "", "XYZ")),
    "NumberOfFrames": ("IS", ("0", "1", "2", "3", "-1", "1000000", "abc", "")),
    "ImagePositionPatient": ("DS3", _DS_BAD),
    "ImageOrientationPatient": ("DS6", _DS_BAD + ("1\\0\\0\\1\\0\\0", "0\\0\\0\\0\\0\\0", "1\\0\\0",
                                                  "1\\0\\0\\0\\1\\0\\0", "1\\1\\0\\0\\1\\1", "1e30\\0\\0\\0\\1\\0")),
    "PixelSpacing": ("DS2", _DS_BAD + ("1", "1\\1\\1", "1e-30\\1e-30")),
    "RescaleSlope": ("DS", _DS_BAD), "RescaleIntercept": ("DS", _DS_BAD),
    "SliceThickness": ("DS", _DS_BAD), "GantryDetectorTilt": ("DS", _DS_BAD + ("90", "89.9", "45")),
    "SeriesInstanceUID": ("UI", ("", "1.2.3.5", "1" * 64, "\x1b[31m")),
    "Modality": ("CS", ("MR", "", "XYZ", "CT\\MR", "\x1b[31m")),
    "SeriesDescription": ("LO", ("\x1b[2J\rhello\nworld", "x" * 64, "")),
    "SOPClassUID": ("UI", ("", "1.2.840.10008.5.1.4.1.1.481.3", "1.2.840.10008.5.1.4.1.1.4",
                           "1.2.840.10008.1.3.10")),
    "TransferSyntaxUID": ("TS", ("1.2.840.10008.1.2.4.50", "1.2.840.10008.1.2.4.90", "1.2.840.10008.1.2.5",
                                 "1.2.840.10008.1.2.1.99", "1.2.840.10008.1.2.2", "1.2.840.10008.1.2",
                                 "1.2.840.10008.1.2.1", "1.2.3.4", "")),
    "PixelData": ("PX", ("half", "empty", "double", "one-byte", "delete")),
}


class _PydicomLenient:
    """Temporarily let pydicom write invalid values (restored afterwards)."""

    def __enter__(self):
        import logging
        import warnings
        from pydicom import config
        self.cfg = config
        self.warn = warnings.catch_warnings()
        self.warn.__enter__()
        warnings.simplefilter("ignore")
        self.log = logging.getLogger("pydicom")
        self.log_disabled = self.log.disabled
        self.log.disabled = True
        self.saved = (config.settings.reading_validation_mode, config.settings.writing_validation_mode)
        config.settings.reading_validation_mode = config.IGNORE
        config.settings.writing_validation_mode = config.IGNORE
        return self

    def __exit__(self, *exc):
        self.cfg.settings.reading_validation_mode, self.cfg.settings.writing_validation_mode = self.saved
        self.log.disabled = self.log_disabled
        self.warn.__exit__(*exc)
        return False


def _dicom_edit(rng, data: bytes, key: str | None = None):
    import pydicom
    from pydicom.dataelem import DataElement
    ds = pydicom.dcmread(io.BytesIO(data), force=True)
    key = key or rng.choice(sorted(_DICOM_EDITS))
    vr, values = _DICOM_EDITS[key]
    if rng.random() < 0.12 and key not in ("TransferSyntaxUID",):
        if key in ds:
            del ds[key]
        what = f"delete {key}"
    elif vr == "TS":
        v = rng.choice(values)
        ds.file_meta.TransferSyntaxUID = v
        what = f"TransferSyntaxUID={v}"
    elif vr == "PX":
        v = rng.choice(values)
        px = ds.PixelData if "PixelData" in ds else b""
        if v == "delete":
            if "PixelData" in ds:
                del ds.PixelData
        else:
            ds.PixelData = {"half": px[:len(px) // 2], "empty": b"", "double": px + px, "one-byte": px[:1]}[v]
        what = f"PixelData {v}"
    elif vr.startswith("DS") and len(vr) == 3:
        n = int(vr[2])
        cur = [str(x) for x in (ds.get(key).value if key in ds else ["0"] * n)]
        v = rng.choice(values)
        if "\\" in v:
            new = v
        else:
            cur = (cur + ["0"] * n)[:n]
            cur[rng.randrange(n)] = v
            new = "\\".join(cur)
        ds[key] = DataElement(ds[key].tag if key in ds else pydicom.datadict.tag_for_keyword(key), "DS",
                              new.encode("latin-1"))
        what = f"{key}={new!r}"
    else:
        v = rng.choice(values)
        tag = pydicom.datadict.tag_for_keyword(key)
        raw_vr = vr
        if isinstance(v, str):
            ds[key] = DataElement(tag, raw_vr, v.encode("latin-1", "replace") if raw_vr in ("DS", "IS") else v)
        else:
            ds[key] = DataElement(tag, raw_vr, v)
        what = f"{key}={v!r}"
    buf = io.BytesIO()
    ds.save_as(buf, enforce_file_format=False)
    return buf.getvalue(), what


def m_dicom_element(rng, case, fname=None):
    """DICOM: edit one element of one slice, or the same edit of every slice."""
    names = sorted(n for n in case.files if n.startswith("series/")) or [case.main]
    every = rng.random() < 0.4 and len(names) > 1
    key = rng.choice(sorted(_DICOM_EDITS))
    targets = names if every else [rng.choice(names)]
    same = rng.random()  # every slice gets the same edit (same value)
    what = "?"
    with _PydicomLenient():
        for n in targets:
            try:
                case.files[n], what = _dicom_edit(random.Random(same), case.files[n], key)
            except Exception as e:  # pydicom refused to write that value: no mutation
                return None if n == targets[0] else f"dicom {what} (then {type(e).__name__})"
    return f"dicom {what} in {'every slice' if every else targets[0]}"


def m_dicom_series(rng, case, fname=None):
    """DICOM series-level edits: outlier / drifting / duplicate positions, missing, extra files."""
    import pydicom
    names = sorted(n for n in case.files if n.startswith("series/"))
    if len(names) < 2:
        return None
    op = rng.choice(("outlier", "outlier", "drift", "drift", "dup-file", "delete", "junk", "second-series",
                     "subfolder", "hidden", "dir-named-dcm", "reverse"))
    n = rng.choice(names)
    if op in ("outlier", "drift"):
        with _PydicomLenient():
            try:
                ds = pydicom.dcmread(io.BytesIO(case.files[n]), force=True)
                ipp = [float(x) for x in ds.ImagePositionPatient]
            except Exception:  # an earlier mutation broke that slice: nothing to move
                return None
            if op == "outlier":
                v = rng.choice((1e6, -1e6, 1e10, 1e30, 1e300, 16384 * 2.5 + 1, 16380 * 2.5, 1000.0, 40960.0,
                                0.01, 2.5 + 1e-7, -2.5, 5.0001, 2.6, 7.5e5, 1e-3, 2.5 * 4096))
                axis = 2
                ipp[axis] = v
            else:  # in-plane drift (a gantry tilt), on one axis or both: widens the resampled grid
                v = rng.choice((0.3, 1.0, 10.0, 100.0, 1000.0, 3000.0, 8000.0, 8190.0, 1e5, 1e30, -8000.0))
                axis = rng.choice((0, 1, "xy"))
                for ax in ((0, 1) if axis == "xy" else (axis,)):
                    ipp[ax] += v
            ds.ImagePositionPatient = [f"{x:.10g}"[:16] for x in ipp]
            buf = io.BytesIO()
            try:
                ds.save_as(buf, enforce_file_format=False)
            except Exception:
                return None
            case.files[n] = buf.getvalue()
        return f"dicom-series {op} IPP[{axis}] of {n} = {v:g}"
    if op == "dup-file":
        case.files[n.replace("series/", "series/copy_")] = case.files[n]
    elif op == "delete":
        k = rng.choice((1, len(names) - 1))
        for m in rng.sample(names, k):
            del case.files[m]
    elif op == "junk":
        case.files["series/notes.txt"] = rng.choice((b"hello\n", b"\x00" * 200, b"DICM" * 50, b""))
    elif op == "second-series":
        with _PydicomLenient():
            try:
                ds = pydicom.dcmread(io.BytesIO(case.files[n]), force=True)
                ds.SeriesInstanceUID = "1.2.3.99"
                buf = io.BytesIO()
                ds.save_as(buf, enforce_file_format=False)
            except Exception:
                return None
            case.files["series/other.dcm"] = buf.getvalue()
    elif op == "subfolder":
        for m in names:
            case.files[m.replace("series/", "series/sub/")] = case.files[m]
    elif op == "hidden":
        case.files["series/.hidden"] = b"\x00\x01garbage"
    elif op == "dir-named-dcm":
        case.dirs.append("series/empty.dcm")
    else:
        data = [case.files[m] for m in names]
        for m, b in zip(names, reversed(data)):
            case.files[m] = b
    return f"dicom-series {op} ({n})"


def m_dicom_bytes(rng, case, fname=None):
    """Byte-level mutation of one DICOM slice."""
    names = sorted(n for n in case.files if n.startswith("series/")) or [case.main]
    fname = rng.choice(names)
    f = rng.choice((m_bitflip, m_bytes, m_truncate, m_chunk))
    saved = case.header_len
    case.header_len = 0
    try:
        return f(rng, case, fname)
    finally:
        case.header_len = saved
