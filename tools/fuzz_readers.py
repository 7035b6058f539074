#!/usr/bin/env python
"""Deterministic mutation fuzzer for mrviewer's volume readers (``mrviewer info INPUT``).

The contract checked for every input: ``mrviewer info INPUT`` either works (exit status 0,
nothing on stderr) or ends with exactly ONE line on stderr that starts ``mrviewer: error: ``
and exit status 2, without a traceback, an abort (signal), a timeout or a memory blow-up;
each input runs under a 4 GiB address-space limit (RLIMIT_AS).

How it works (see docs/robustness.md):

* **Seeds**: small valid files of every format, generated here (no external data needed):
  NIfTI-1 .nii / .nii.gz, NIfTI-2 .nii, a crop of the embedded sample CT (.nii.gz), NRRD
  raw / gzip / text / detached .nhdr+.raw, MetaImage .mha (LOCAL raw, zlib, ASCII) and
  .mhd+.raw, VTK XML .vti (inline base64 raw and zlib, ASCII, appended raw), .npy, a DICOM
  series folder (explicit and implicit VR) and a single DICOM file.
* **Mutations** (seeded, 1-4 stacked per input): bit flips, interesting byte values,
  truncation, chunk duplication / deletion / insertion, format-aware header edits (numbers
  in text headers, whole NRRD / MetaImage header lines, VTI XML attributes and structure,
  NIfTI-1 binary header fields, .npy header dict, DICOM elements via pydicom and
  series-level edits), and for compressed members a mutation of the decompressed payload
  that is then recompressed.  Plus a fixed list of special inputs (empty files, links to
  /dev/zero and /dev/null, directories with a file extension, ...).
* **Execution**: long-lived worker processes (``--worker``) that set RLIMIT_AS, import
  mrviewer once and call ``mrviewer.cli.main(["info", path])`` for each input with fd 1 and
  fd 2 redirected (so C-level output from VTK and friends is captured); the parent enforces
  a per-input timeout, restarts a worker that died or timed out, and watches each worker's
  peak RSS.

Input ``i`` of a run depends only on ``(seed, i)``: ``--case i`` regenerates it.

Usage::

    python tools/fuzz_readers.py --count 10000 --seed 1 --out fuzz-out
    python tools/fuzz_readers.py --seed 1 --case 1234 --out one   # regenerate one input

Importable (``tools/`` is not a package; load it with importlib from its path):
:func:`run_fuzz` returns a :class:`FuzzResult`.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import gzip
import io
import json
import os
import random
import re
import select
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PREFIX = b"mrviewer: error: "

#: Every outcome, in report order.  Only the first three meet the contract.
OUTCOMES = ("ok", "clean-error", "oom-error",
            "traceback", "bad-stderr", "control-chars", "noisy-ok", "seed-not-ok",
            "other-rc", "abort", "timeout", "memory")
PASSING = frozenset(("ok", "clean-error", "oom-error"))

_SPACING_ARGS = ["--spacing", "0.5,0.6,2"]


# ======================================================================================
# seeds
# ======================================================================================

@dataclasses.dataclass
class Seed:
    name: str                  # e.g. "nii.gz"
    reader: str                # NIfTI, NRRD, MetaImage, VTI, NPY, DICOM
    files: dict                # relative path -> bytes
    target: str                # relative path given to `mrviewer info`
    args: list = dataclasses.field(default_factory=list)
    main: str = ""             # the file most mutations go to
    header_len: int = 0        # bytes of header in `main` (0: the whole file is header-ish)
    expect_ok: bool = True     # the unmutated seed must read (a single DICOM slice must not)


def _volume(dtype="int16", shape=(4, 5, 6)):
    """A small deterministic [z, y, x] volume with CT-like values."""
    import numpy as np
    nz, ny, nx = shape
    z, y, x = np.mgrid[0:nz, 0:ny, 0:nx]
    v = (-1000 + 37 * x + 101 * y + 211 * z).astype(np.float64)
    return v.astype(dtype)


def _met_header(fields: list[tuple[str, str]]) -> bytes:
    return "".join(f"{k} = {v}\n" for k, v in fields).encode()


def _build_seeds() -> list[Seed]:
    import numpy as np
    seeds: list[Seed] = []
    vol = _volume()                            # [z, y, x] int16, 6 x 5 x 4 (x, y, z)
    nz, ny, nx = vol.shape

    # --- NIfTI ------------------------------------------------------------------------
    import nibabel as nib
    aff = np.array([[-0.5, 0, 0, 10.0], [0, -0.6, 0, 20.0], [0, 0, 2.0, -30.0], [0, 0, 0, 1]])
    xyz = np.ascontiguousarray(vol.transpose(2, 1, 0))
    img = nib.Nifti1Image(xyz, aff)
    img.header.set_qform(aff, 1)
    img.header.set_sform(aff, 1)
    b = img.to_bytes()
    seeds.append(Seed("nii", "NIfTI", {"c.nii": b}, "c.nii", main="c.nii", header_len=352))
    img2 = nib.Nifti1Image(xyz.astype(np.float32) * 0.5, aff)
    img2.header.set_qform(aff, 2)
    seeds.append(Seed("nii.gz", "NIfTI", {"c.nii.gz": gzip.compress(img2.to_bytes(), mtime=0)},
                      "c.nii.gz", main="c.nii.gz", header_len=0))
    img3 = nib.Nifti2Image(xyz, aff)
    seeds.append(Seed("nii-2", "NIfTI", {"c.nii": img3.to_bytes()}, "c.nii", main="c.nii",
                      header_len=544))
    try:  # a crop of the embedded sample CT: a real scanner's header
        from mrviewer.reading import sample_path
        s = nib.load(str(sample_path()))
        cx, cy, cz = (d // 2 for d in s.shape[:3])
        sub = s.slicer[cx - 8:cx + 8, cy - 8:cy + 8, cz - 3:cz + 3]
        sub = nib.Nifti1Image(np.asanyarray(sub.dataobj), sub.affine, sub.header)
        seeds.append(Seed("nii.gz-sample", "NIfTI",
                          {"c.nii.gz": gzip.compress(sub.to_bytes(), mtime=0)}, "c.nii.gz",
                          main="c.nii.gz"))
    except Exception:
        pass

    # --- NRRD (pynrrd writes the files) -------------------------------------------------
    import nrrd
    hdr = {"space": "left-posterior-superior",
           "space directions": np.diag([0.5, 0.6, 2.0]), "space origin": np.array([1.0, 2.0, 3.0]),
           "kinds": ["domain", "domain", "domain"]}
    with tempfile.TemporaryDirectory() as td:
        for enc in ("raw", "gzip", "text"):
            p = os.path.join(td, f"{enc}.nrrd")
            nrrd.write(p, vol, dict(hdr, encoding=enc), index_order="C")
            data = _drop_nrrd_date(Path(p).read_bytes())
            seeds.append(Seed(f"nrrd-{enc}", "NRRD", {"c.nrrd": data}, "c.nrrd", main="c.nrrd",
                              header_len=data.index(b"\n\n") + 2))
        p = os.path.join(td, "c.nhdr")
        nrrd.write(p, vol, dict(hdr, encoding="raw"), detached_header=True, index_order="C")
        files = {"c.nhdr": _drop_nrrd_date(Path(p).read_bytes()), "c.raw": Path(td, "c.raw").read_bytes()}
        seeds.append(Seed("nhdr", "NRRD", files, "c.nhdr", main="c.nhdr"))

    # --- MetaImage (written by hand, as ITK does) ---------------------------------------
    base = [("ObjectType", "Image"), ("NDims", "3"), ("BinaryData", "True"),
            ("BinaryDataByteOrderMSB", "False")]
    geom = [("TransformMatrix", "1 0 0 0 1 0 0 0 1"), ("Offset", "1 2 3"),
            ("CenterOfRotation", "0 0 0"), ("AnatomicalOrientation", "RAI"),
            ("ElementSpacing", "0.5 0.6 2"), ("DimSize", f"{nx} {ny} {nz}"),
            ("ElementType", "MET_SHORT")]
    raw = vol.astype("<i2").tobytes()
    h = _met_header(base + [("CompressedData", "False")] + geom + [("ElementDataFile", "LOCAL")])
    seeds.append(Seed("mha", "MetaImage", {"c.mha": h + raw}, "c.mha", main="c.mha", header_len=len(h)))
    comp = zlib.compress(raw, 6)
    h = _met_header(base + [("CompressedData", "True"), ("CompressedDataSize", str(len(comp)))] + geom
                    + [("ElementDataFile", "LOCAL")])
    seeds.append(Seed("mha-zlib", "MetaImage", {"c.mha": h + comp}, "c.mha", main="c.mha",
                      header_len=len(h)))
    h = _met_header([("ObjectType", "Image"), ("NDims", "3"), ("BinaryData", "False")] + geom
                    + [("ElementDataFile", "LOCAL")])
    txt = ("\n".join(" ".join(str(int(v)) for v in row) for row in vol.reshape(-1, nx)) + "\n").encode()
    seeds.append(Seed("mha-ascii", "MetaImage", {"c.mha": h + txt}, "c.mha", main="c.mha", header_len=len(h)))
    h = _met_header(base + [("CompressedData", "False")] + geom + [("ElementDataFile", "c.raw")])
    seeds.append(Seed("mhd", "MetaImage", {"c.mhd": h, "c.raw": raw}, "c.mhd", main="c.mhd"))

    # --- VTK XML ImageData --------------------------------------------------------------
    import pyvista as pv
    from vtkmodules.vtkIOXML import vtkXMLImageDataWriter
    im = pv.ImageData(dimensions=(nx, ny, nz), spacing=(0.5, 0.6, 2.0), origin=(1.0, 2.0, 3.0))
    im.point_data["scalars"] = vol.ravel()  # x fastest
    with tempfile.TemporaryDirectory() as td:
        p = os.path.join(td, "c.vti")
        for name, kw in (("vti-b64", dict(binary=True, compression=None)),
                         ("vti-zlib", dict(binary=True)), ("vti-ascii", dict(binary=False))):
            im.save(p, **kw)
            seeds.append(Seed(name, "VTI", {"c.vti": Path(p).read_bytes()}, "c.vti", main="c.vti"))
        w = vtkXMLImageDataWriter()
        w.SetInputData(im)
        w.SetFileName(p)
        w.SetDataModeToAppended()
        w.EncodeAppendedDataOff()
        w.SetCompressorTypeToNone()
        w.Write()
        data = Path(p).read_bytes()
        seeds.append(Seed("vti-appended", "VTI", {"c.vti": data}, "c.vti", main="c.vti",
                          header_len=data.index(b"<AppendedData")))

    # --- .npy ---------------------------------------------------------------------------
    buf = io.BytesIO()
    np.save(buf, vol)
    data = buf.getvalue()
    seeds.append(Seed("npy", "NPY", {"c.npy": data}, "c.npy", args=list(_SPACING_ARGS), main="c.npy",
                      header_len=data.index(b"\n") + 1))
    buf = io.BytesIO()
    np.save(buf, vol.astype(">f4") * 0.25)
    data = buf.getvalue()
    seeds.append(Seed("npy-f4be", "NPY", {"c.npy": data}, "c.npy", args=list(_SPACING_ARGS),
                      main="c.npy", header_len=data.index(b"\n") + 1))

    # --- DICOM --------------------------------------------------------------------------
    files = {f"series/s{k:03d}.dcm": _dicom_slice(vol[k], k) for k in range(3)}
    seeds.append(Seed("dicom", "DICOM", files, "series", main="series/s001.dcm"))
    files = {f"series/IM{k:04d}": _dicom_slice(vol[k], k, implicit=True) for k in range(3)}
    seeds.append(Seed("dicom-implicit", "DICOM", files, "series", main="series/IM0001"))
    seeds.append(Seed("dcm-file", "DICOM", {"c.dcm": _dicom_slice(vol[0], 0)}, "c.dcm", main="c.dcm",
                      expect_ok=False))
    return seeds


def _drop_nrrd_date(data: bytes) -> bytes:
    """pynrrd writes '# Complete NRRD file format specification at: ...' and '# on <date>':
    drop the date so that the seeds (and every input) are the same on every run."""
    return re.sub(rb"\n# on [^\n]*", b"", data, count=1)


def _dicom_slice(hu, k: int, *, implicit: bool = False) -> bytes:
    """One CT slice (as tests/test_reading.py's _write_slice), deterministic UIDs."""
    import numpy as np
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, ImplicitVRLittleEndian
    slope, inter = 1.0, -1024.0
    raw = np.rint((np.asarray(hu, dtype=np.float64) - inter) / slope).astype("<i2")
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CTImageStorage
    meta.MediaStorageSOPInstanceUID = f"1.2.826.0.1.3680043.8.498.1.{k + 1}"
    meta.TransferSyntaxUID = ImplicitVRLittleEndian if implicit else ExplicitVRLittleEndian
    meta.ImplementationClassUID = "1.2.826.0.1.3680043.8.498.1"
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = CTImageStorage
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID = "1.2.3"
    ds.SeriesInstanceUID = "1.2.3.4"
    ds.Modality = "CT"
    ds.SeriesDescription = "fuzz seed"
    ds.InstanceNumber = k + 1
    ds.Rows, ds.Columns = raw.shape
    ds.ImagePositionPatient = ["-5.000000", "-7.000000", f"{2.5 * k:.6f}"]
    ds.ImageOrientationPatient = ["1", "0", "0", "0", "1", "0"]
    ds.PixelSpacing = ["0.600000", "0.500000"]
    ds.SliceThickness = "2.5"
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
    ds.RescaleSlope = f"{slope:g}"
    ds.RescaleIntercept = f"{inter:g}"
    ds.PixelData = raw.tobytes()
    buf = io.BytesIO()
    ds.save_as(buf, enforce_file_format=True)
    return buf.getvalue()


# ======================================================================================
# mutations
# ======================================================================================

_INT_VALUES = (0, 1, 2, 3, 7, 8, 16, 0x7f, 0x80, 0xff, 0x100, 0x7fff, 0x8000, 0xffff, 0x10000,
               4096, 16384, 16385, 1 << 24, 0x7fffffff, 0x80000000, 0xffffffff, 1 << 32,
               (1 << 63) - 1, 1 << 63, (1 << 64) - 1, -1, -2, -128, -32768)
_NUM_TOKENS = ("-1", "0", "-0", "1", "2", "3", "0.5", "1e-30", "1e-320", "7", "255", "256", "4096",
               "16384", "16385", "65535", "65536", "100000", "2147483647", "2147483648", "4294967295",
               "4294967296", "9223372036854775807", "9223372036854775808", "18446744073709551616",
               "99999999999999999999999999", "1e30", "1e308", "1e309", "-1e308", "-2147483648",
               "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "0x10", "1,5", "1.2.3", "", " ", "abc",
               "-", "+", "1e", "١", "\x00", "0" * 400)
_STR_TOKENS = ("", " ", "\x00", "\t", "\x1b[31mred\x1b[0m", "\r", "a\nb", "\x85", "\u2028", "é", "ü" * 50,
               "\xff\xfe", "%s%n%x", "{}", "'", '"', "\\", "..", "/", "/dev/zero", "/dev/null",
               "x" * 5000, "LOCAL", "True", "False", "none", "???")



def _pick_file(rng: random.Random, case) -> str:
    names = sorted(case.files)
    if case.main in case.files and rng.random() < 0.75:
        return case.main
    return rng.choice(names)


def _pos(rng: random.Random, data: bytes, header_len: int) -> int:
    n = len(data)
    if n == 0:
        return 0
    hl = header_len or n
    if rng.random() < 0.7:
        return rng.randrange(min(hl, n))
    return rng.randrange(n)


def m_bitflip(rng, case, fname=None):
    fname = fname or _pick_file(rng, case)
    d = bytearray(case.files[fname])
    if not d:
        return None
    k = rng.choice((1, 1, 2, 4, 8, 32))
    hl = case.header_len if fname == case.main else 0
    for _ in range(k):
        p = _pos(rng, d, hl)
        d[p] ^= 1 << rng.randrange(8)
    case.files[fname] = bytes(d)
    return f"bitflip x{k} in {fname}"


def m_bytes(rng, case, fname=None):
    fname = fname or _pick_file(rng, case)
    d = bytearray(case.files[fname])
    if not d:
        return None
    hl = case.header_len if fname == case.main else 0
    width = rng.choice((1, 1, 2, 4, 8))
    v = rng.choice(_INT_VALUES) % (1 << (8 * width))
    endian = rng.choice("<>")
    b = v.to_bytes(width, "little" if endian == "<" else "big")
    p = _pos(rng, d, hl)
    d[p:p + width] = b
    case.files[fname] = bytes(d[:max(len(d), p + width)])
    return f"bytes {b.hex()} at {p} in {fname}"


def m_truncate(rng, case, fname=None):
    fname = fname or _pick_file(rng, case)
    d = case.files[fname]
    if not d:
        return None
    r = rng.random()
    p = rng.randrange(len(d)) if r < 0.6 else (len(d) - rng.randrange(1, min(len(d), 64) + 1) if r < 0.85 else 0)
    case.files[fname] = d[:p]
    return f"truncate {fname} at {p}/{len(d)}"


def m_chunk(rng, case, fname=None):
    fname = fname or _pick_file(rng, case)
    d = case.files[fname]
    if len(d) < 2:
        return None
    a = rng.randrange(len(d))
    n = rng.choice((1, 2, 4, 8, 16, 64, 256, 4096))
    b = min(len(d), a + n)
    op = rng.choice(("dup", "del", "insert", "move", "zero"))
    if op == "dup":
        d = d[:b] + d[a:b] * rng.choice((1, 2, 16)) + d[b:]
    elif op == "del":
        d = d[:a] + d[b:]
    elif op == "insert":
        ins = bytes(rng.randrange(256) for _ in range(n))
        d = d[:a] + ins + d[a:]
    elif op == "move":
        c = rng.randrange(len(d))
        piece = d[a:b]
        rest = d[:a] + d[b:]
        c = min(c, len(rest))
        d = rest[:c] + piece + rest[c:]
    else:
        d = d[:a] + b"\0" * (b - a) + d[b:]
    case.files[fname] = d
    return f"chunk-{op} [{a}:{b}] in {fname}"


_NUM_RE = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def _text_region(case, fname) -> tuple[int, int]:
    d = case.files[fname]
    if fname == case.main and case.header_len:
        return 0, min(case.header_len, len(d))
    if fname.endswith(".npy"):
        try:
            return 10, d.index(b"\n") + 1
        except ValueError:
            return 0, len(d)
    return 0, min(len(d), 1 << 16)


def m_text_number(rng, case, fname=None):
    """Replace 1-3 numbers of a text header by interesting tokens."""
    fname = fname or _pick_file(rng, case)
    d = case.files[fname]
    lo, hi = _text_region(case, fname)
    nums = list(_NUM_RE.finditer(d, lo, hi))
    if not nums:
        return None
    descr = []
    for m in sorted(rng.sample(nums, min(len(nums), rng.choice((1, 1, 1, 2, 3)))),
                    key=lambda m: -m.start()):
        tok = rng.choice(_NUM_TOKENS).encode("utf-8")
        d = d[:m.start()] + tok + d[m.end():]
        descr.append(f"{m.group().decode()}->{tok[:20]!r}")
    case.files[fname] = d
    return f"text-number {', '.join(descr)} in {fname}"


_NRRD_LINES = (
    "type: block", "type: double", "type: int64", "type: uchar", "type: float", "type: foo", "type: ",
    "dimension: 0", "dimension: 4", "dimension: 2", "dimension: 1000", "dimension: -1",
    "sizes: 6 5 4 1", "sizes: 0 5 4", "sizes: -1 5 4", "sizes: 100000 100000 100000", "sizes: 6 5",
    "sizes: 16384 16384 16384", "sizes: 2000 2000 2000", "sizes: 6 5 4 3",
    "encoding: bzip2", "encoding: hex", "encoding: text", "encoding: gzip", "encoding: raw",
    "encoding: foo", "endian: big", "endian: little", "endian: middle",
    "data file: /dev/zero", "data file: /dev/null", "data file: missing.raw", "data file: .",
    "data file: LIST", "data file: c%03d.raw 0 2 1", "data file: c.nrrd",
    "line skip: 1000000", "line skip: -1", "byte skip: -1", "byte skip: 1000000000", "byte skip: -2",
    "space: left-posterior-superior", "space: right-anterior-superior", "space: foo",
    "space dimension: 2", "space dimension: 4",
    "space directions: (1,0,0) (0,1,0) (0,0,1) (0,0,0)", "space directions: none (1,0,0) (0,1,0)",
    "space directions: (nan,0,0) (0,1,0) (0,0,1)", "space directions: (0,0,0) (0,0,0) (0,0,0)",
    "space directions: (1,0) (0,1) (0,0)", "space directions: (1e308,0,0) (0,1e308,0) (0,0,1e308)",
    "space origin: (nan,nan,nan)", "space origin: (1,2)", "space origin: 1 2 3",
    "kinds: RGB-color domain domain", "kinds: domain domain", "kinds: list domain domain",
    "kinds: space space space", "spacings: nan 1 1", "spacings: 0 0 0", "spacings: -1 1 1",
    "block size: 0", "block size: -1", "measurement frame: (1,0,0) (0,1,0)",
    "centerings: cell cell cell", "thicknesses: nan nan nan", "axis mins: 0 0 0",
    "content: \x1b[31mred\x1b[0m", "key:=value", "NRRD0005", "NRRD0001", "NRRD9999", "# comment", "junk line",
    "sizes: 6 5 4\x00", "type: short\r",
)
_MHA_LINES = (
    "NDims = 2", "NDims = 4", "NDims = 0", "NDims = -1", "NDims = abc", "NDims = 1000000000",
    "DimSize = 6 5 4 2", "DimSize = 0 5 4", "DimSize = -6 5 4", "DimSize = 100000 100000 100000",
    "DimSize = 16384 16384 16384", "DimSize = 2000 2000 2000", "DimSize = 6 5", "DimSize = 6 5 4 1",
    "DimSize = 6.5 5 4", "ElementType = MET_DOUBLE", "ElementType = MET_FLOAT", "ElementType = MET_UCHAR",
    "ElementType = MET_ULONG_LONG", "ElementType = MET_FOO", "ElementType = MET_UCHAR_ARRAY",
    "ElementType = ", "ElementNumberOfChannels = 0", "ElementNumberOfChannels = -1",
    "ElementNumberOfChannels = 3", "ElementNumberOfChannels = 1000000000", "ElementNumberOfChannels = x",
    "ElementDataFile = /dev/zero", "ElementDataFile = /dev/null", "ElementDataFile = missing.raw",
    "ElementDataFile = .", "ElementDataFile = LIST", "ElementDataFile = c%03d.raw 1 3 1",
    "ElementDataFile = ", "ElementDataFile = LOCAL LOCAL", "ElementDataFile = c.raw", "ElementDataFile = c.mha",
    "HeaderSize = -1", "HeaderSize = 1000000000", "HeaderSize = -5", "HeaderSize = abc", "HeaderSize = 1e3",
    "CompressedData = True", "CompressedData = False", "CompressedDataSize = 0", "CompressedDataSize = -1",
    "CompressedDataSize = 10", "CompressedDataSize = 1000000000", "CompressedDataSize = x",
    "BinaryData = False", "BinaryData = True", "BinaryDataByteOrderMSB = True", "ElementByteOrderMSB = True",
    "ElementSpacing = 0 0 0", "ElementSpacing = nan 1 1", "ElementSpacing = 1 1", "ElementSpacing = -1 1 1",
    "ElementSpacing = 1e308 1e308 1e308", "ElementSpacing = x y z", "ElementSize = 0 0 0",
    "TransformMatrix = 0 0 0 0 0 0 0 0 0", "TransformMatrix = nan 0 0 0 1 0 0 0 1",
    "TransformMatrix = 1 0 0", "TransformMatrix = 1e308 0 0 0 1e308 0 0 0 1e308",
    "Offset = nan nan nan", "Offset = 1e308 1e308 1e308", "Offset = 1 2", "Origin = inf 0 0",
    "ObjectType = Mesh", "ObjectType = ", "Modality = MET_MOD_CT", "Modality = MET_MOD_MR",
    "AnatomicalOrientation = XYZ", "Comment = \x1b[2J", "ElementMin = nan", "junk line without equals",
    "= value", "NDims\x00 = 3",
)
_LINE_SETS = {"NRRD": _NRRD_LINES, "MetaImage": _MHA_LINES}


def m_header_line(rng, case, fname=None):
    """NRRD / MetaImage: insert, replace, delete, duplicate or swap whole header lines."""
    fname = fname or case.main
    d = case.files.get(fname)
    if d is None or case.reader not in _LINE_SETS:
        return None
    lo, hi = _text_region(case, fname)
    head, tail = d[:hi], d[hi:]
    sep = b"\n\n" if case.reader == "NRRD" and head.endswith(b"\n\n") else b""
    body = head[:len(head) - len(sep)] if sep else head
    lines = body.split(b"\n")
    trailing = lines[-1] == b""
    if trailing:
        lines = lines[:-1]
    if not lines:
        return None
    op = rng.choice(("insert", "replace", "replace", "replace", "delete", "dup", "swap", "garbage"))
    first = 1 if case.reader == "NRRD" else 0  # keep the NRRD magic most of the time
    idx = rng.randrange(first, len(lines)) if len(lines) > first else 0
    new = rng.choice(_LINE_SETS[case.reader]).encode("utf-8")
    if case.reader == "MetaImage" and fname == case.main and fname.endswith(".mha"):
        # the header ends at ElementDataFile: insert before it unless replacing it
        last = len(lines) - 1
        idx = min(idx, last)
    if op == "insert":
        lines.insert(idx, new)
        what = f"insert {new[:40]!r}"
    elif op == "replace":
        key = re.split(rb"[:=]", new, maxsplit=1)[0].strip().lower()
        same = [i for i, ln in enumerate(lines) if re.split(rb"[:=]", ln, maxsplit=1)[0].strip().lower() == key]
        if same:
            idx = rng.choice(same)
        what = f"replace {lines[idx][:40]!r} by {new[:40]!r}"
        lines[idx] = new
    elif op == "delete":
        what = f"delete {lines[idx][:40]!r}"
        del lines[idx]
    elif op == "dup":
        lines.insert(idx, lines[idx])
        what = f"duplicate {lines[idx][:40]!r}"
    elif op == "swap":
        j = rng.randrange(len(lines))
        lines[idx], lines[j] = lines[j], lines[idx]
        what = f"swap lines {idx} and {j}"
    else:
        sep_c = b":" if case.reader == "NRRD" else b"="
        k = lines[idx].split(sep_c, 1)[0]
        val = rng.choice(_STR_TOKENS + _NUM_TOKENS).encode("utf-8")
        lines[idx] = k + sep_c + b" " + val
        what = f"value of {k[:30]!r} -> {val[:30]!r}"
    out = b"\n".join(lines) + (b"\n" if trailing else b"") + sep
    case.files[fname] = out + tail
    if fname == case.main and case.header_len:
        case.header_len = len(out)
    return f"header-line {what} in {fname}"


_VTI_ATTRS = {
    "WholeExtent": ("0 -1 0 4 0 3", "0 2147483647 0 4 0 3", "0 100000 0 100000 0 100000",
                    "0 16383 0 16383 0 16383", "5 0 0 4 0 3", "0 5 0 4", "", "a b c d e f",
                    "-2147483648 2147483647 0 4 0 3", "0 5 0 4 0 3 0 1", "0 0 0 0 0 0", "0 5 0 0 0 3",
                    "0 1999 0 1999 0 1999", "0 9223372036854775807 0 4 0 3"),
    "Extent": ("0 -1 0 4 0 3", "0 100000 0 100000 0 100000", "0 5 0 4", "0 2 0 4 0 3", "",
               "0 2147483647 0 4 0 3", "-5 5 0 4 0 3"),
    "NumberOfComponents": ("-1", "0", "2", "3", "1000000", "2147483647", "-2147483648", "x", ""),
    "NumberOfTuples": ("-1", "0", "1000000000", "x"),
    "type": ("Int8", "UInt8", "UInt64", "Int64", "Float64", "Float32", "String", "Bit", "IdType", "foo", ""),
    "format": ("ascii", "binary", "appended", "foo", ""),
    "offset": ("-1", "0", "1", "1000000000", "99999999999", "x"),
    "byte_order": ("BigEndian", "LittleEndian", "foo"),
    "header_type": ("UInt64", "UInt32", "UInt8", "Int32", "foo"),
    "compressor": ("vtkLZ4DataCompressor", "vtkLZMADataCompressor", "vtkZLibDataCompressor", "foo", ""),
    "Spacing": ("nan nan nan", "0 0 0", "1e308 1e308 1e308", "1 1", "-1 -1 -1", "inf 1 1"),
    "Origin": ("nan nan nan", "1e308 1e308 1e308", "1 1", "inf 0 0"),
    "Direction": ("0 0 0 0 0 0 0 0 0", "nan 0 0 0 1 0 0 0 1", "1 0 0", "1 0 0 1 0 0 0 0 1"),
    "version": ("0.1", "1.0", "2.2", "99", "abc", "-1"),
    "type_vtk": ("PolyData", "UnstructuredGrid", "ImageData", "foo"),
    "Name": ("", "x" * 1000),
    "Scalars": ("missing", ""),
    "RangeMin": ("nan",), "RangeMax": ("inf",),
    "encoding": ("base64", "raw", "foo"),
}
_VTI_STRUCT = (
    ("</Piece>", ""), ("</DataArray>", ""), ("<PointData", "<CellData"), ("<PointData", "<FieldData"),
    ("</VTKFile>", ""), ("<ImageData", "<ImageData Foo=\"1\""), ("<?xml version=\"1.0\"?>", ""),
    ("<VTKFile", "<!-- unclosed comment <VTKFile"),
    ("<?xml version=\"1.0\"?>", "<?xml version=\"1.0\"?>\n<!DOCTYPE VTKFile [<!ENTITY a \"aaaaaaaaaa\">"
     "<!ENTITY b \"&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;\"><!ENTITY c \"&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;\">"
     "<!ENTITY d \"&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;\"><!ENTITY e \"&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;\">"
     "<!ENTITY f \"&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;\"><!ENTITY g \"&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;\">]>"),
    ("Name=\"scalars\"", "Name=\"&g;\""),
    ("<DataArray", "<DataArray NumberOfComponents=\"-1\""),
    ("<DataArray", "<DataArray NumberOfComponents=\"3\""),
    ("<Piece", "<Piece Extent=\"0 5 0 4 0 3\"></Piece><Piece"),
    ("type=\"ImageData\"", "type=\"PolyData\""),
    ("<PointData Scalars=\"scalars\">", "<PointData>"),
)


def m_vti_attr(rng, case, fname=None):
    """VTK XML: replace an attribute value, or a structural edit of the XML."""
    fname = case.main
    d = case.files[fname]
    end = case.header_len or len(d)
    head, tail = d[:end], d[end:]
    if rng.random() < 0.3:
        old, new = rng.choice(_VTI_STRUCT)
        if old.encode() not in head:
            return None
        head = head.replace(old.encode(), new.encode(), 1)
        case.files[fname] = head + tail
        if case.header_len:
            case.header_len = len(head)
        return f"vti-xml {old[:30]!r} -> {new[:30]!r}"
    attrs = list(re.finditer(rb'(\w+)="([^"]*)"', head))
    if not attrs:
        return None
    m = rng.choice(attrs)
    key = m.group(1).decode()
    if key == "type" and b"<VTKFile" in head[max(0, m.start() - 10):m.start()]:
        key = "type_vtk"
    choices = _VTI_ATTRS.get(key)
    val = rng.choice(choices) if choices and rng.random() < 0.8 else rng.choice(_NUM_TOKENS + _STR_TOKENS)
    val_b = val.replace('"', "&quot;").encode("utf-8")
    head = head[:m.start(2)] + val_b + head[m.end(2):]
    case.files[fname] = head + tail
    if case.header_len:
        case.header_len = len(head)
    return f"vti-attr {m.group(1).decode()}={val[:30]!r}"


_U32_VALUES = (0, 1, 2, 239, 240, 241, 0x8000, 0xffff, 0x10000, 0x1000000, 0x10000000, 0x7fffffff,
               0x80000000, 0xfffffff0, 0xffffffff)


def m_vti_binary_header(rng, case, fname=None):
    """VTK XML binary data: the UInt32 size header in front of the data (raw: nbytes; zlib:
    nblocks, block size, last block size, compressed sizes), decoded and re-encoded."""
    import base64
    fname = case.main
    d = case.files[fname]
    v = rng.choice(_U32_VALUES)
    if case.name == "vti-appended":
        at = d.find(b"_", d.find(b"<AppendedData"))
        if at < 0:
            return None
        case.files[fname] = d[:at + 1] + struct.pack("<I", v) + d[at + 5:]
        return f"vti-binary-header nbytes={v:#x} (appended)"
    m = re.search(rb'format="binary"[^>]*>\s*([A-Za-z0-9+/=]+)', d)
    if m is None:
        return None
    text = m.group(1)
    try:
        if case.name == "vti-zlib":
            head = bytearray(base64.b64decode(text[:24]))   # nblocks = 1: 4 UInt32, 24 characters
            i = rng.randrange(len(head) // 4)
            struct.pack_into("<I", head, 4 * i, v)
            new = base64.b64encode(bytes(head)) + text[24:]
            what = f"header[{i}]={v:#x}"
        else:
            raw = bytearray(base64.b64decode(text))
            struct.pack_into("<I", raw, 0, v)
            new = base64.b64encode(bytes(raw))
            what = f"nbytes={v:#x}"
    except Exception:
        return None
    case.files[fname] = d[:m.start(1)] + new + d[m.end(1):]
    return f"vti-binary-header {what}"


# NIfTI-1 header fields: (name, offset, struct code, count, interesting values)
_F_BAD = (0.0, -0.0, -1.0, 1e-30, 1e-45, 1e30, 3.4e38, float("nan"), float("inf"), float("-inf"), 0.5, 2.0)
_NIFTI1_FIELDS = (
    ("sizeof_hdr", 0, "i", 1, (0, -1, 540, 347, 349, 0x5c010000)),
    ("dim[0]", 40, "h", 1, (0, 1, 2, 3, 4, 5, 7, 8, 9, -1, 255, 0x0300)),
    ("dim[1..3]", 42, "h", 3, (-1, 0, 1, 2, 7, 8, 255, 4096, 16384, 16385, 32767, -32768)),
    ("dim[4..7]", 48, "h", 4, (-1, 0, 1, 2, 3, 1000, 32767)),
    ("intent_code", 68, "h", 1, (0, 1001, 1007, 1008, 1011, 2003, 2005, -1, 32767)),
    ("datatype", 70, "h", 1, (0, 1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 768, 1024, 1280, 1536, 1792,
                              2048, 2304, 255, -1, 32767)),
    ("bitpix", 72, "h", 1, (0, 1, 7, 8, 16, 32, 64, 128, -1, 32767)),
    ("pixdim", 76, "f", 8, _F_BAD),
    ("vox_offset", 108, "f", 1, (0.0, 1.0, 347.0, 348.0, 351.5, 352.0, 356.0, 1e6, 2.0**31, 2.0**63, 1e30,
                                 -1.0, -352.0, float("nan"), float("inf"))),
    ("scl_slope", 112, "f", 1, _F_BAD),
    ("scl_inter", 116, "f", 1, _F_BAD),
    ("xyzt_units", 123, "B", 1, (0, 1, 2, 3, 8, 255)),
    ("qform_code", 252, "h", 1, (0, 1, 2, 3, 4, 5, -1, 32767)),
    ("sform_code", 254, "h", 1, (0, 1, 2, 3, 4, 5, -1, 32767)),
    ("quatern", 256, "f", 3, _F_BAD + (1.0, -1.0, 2.0)),
    ("qoffset", 268, "f", 3, _F_BAD),
    ("srow", 280, "f", 12, _F_BAD),
    ("intent_name", 328, "16s", 1, (b"\x1b[31m\n\x00", b"\xff" * 16)),
    ("descrip", 148, "80s", 1, (b"\x1b[2Jhello\n\r\x00", b"\xff" * 80)),
    ("magic", 344, "4s", 1, (b"n+1\0", b"ni1\0", b"n+2\0", b"\0\0\0\0", b"n+1x")),
)


def m_nifti_field(rng, case, fname=None, data=None):
    """NIfTI-1: set one binary header field (or one element of an array field)."""
    fname = fname or case.main
    d = bytearray(case.files[fname] if data is None else data)
    if len(d) < 348 or struct.unpack_from("<i", d, 0)[0] != 348:
        return None
    if rng.random() < 0.15:  # a large volume declared in all three dims (far beyond the file)
        v = rng.choice((1000, 1290, 2000, 4096, 16384))
        struct.pack_into("<4h", d, 40, 3, v, v, v)
        if data is not None:
            return bytes(d), f"nifti dim[1..3]={v}"
        case.files[fname] = bytes(d)
        return f"nifti dim[1..3]={v} in {fname}"
    name, off, code, count, values = rng.choice(_NIFTI1_FIELDS)
    size = struct.calcsize("<" + code)
    i = rng.randrange(count)
    v = rng.choice(values)
    if code == "h":
        v = max(-32768, min(32767, v))
    struct.pack_into("<" + code, d, off + i * size, v)
    vtxt = repr(v) if len(repr(v)) <= 24 else repr(v)[:20] + "..."
    if data is not None:
        return bytes(d), f"nifti {name}[{i}]={vtxt}"
    case.files[fname] = bytes(d)
    return f"nifti {name}[{i}]={vtxt} in {fname}"


def m_npy_header(rng, case, fname=None):
    fname = case.main
    d = case.files[fname]
    nl = d.find(b"\n")
    if not d.startswith(b"\x93NUMPY") or nl < 0:
        return None
    head = d[10:nl].decode("latin-1")
    op = rng.choice(("descr", "fortran", "shape", "version", "hlen"))
    if op == "descr":
        new = rng.choice(("<f8", "|O", "<c8", "|V4", "<U3", "|b1", ">i2", "<M8[s]", "<f2", "<i8", "|S2", "<u8", "x"))
        head = re.sub(r"'descr': '[^']*'", f"'descr': '{new}'", head)
        what = f"descr {new}"
    elif op == "fortran":
        head = head.replace("False", "True")
        what = "fortran_order True"
    elif op == "shape":
        new = rng.choice(("()", "(0, 5, 6)", "(-1, 5, 6)", "(4, 5)", "(4, 5, 6, 1)", "(2, 3, 4)",
                          "(4611686018427387904, 2, 2)", "(100000, 100000, 100000)", "(2000, 2000, 2000)",
                          "(4, 5, 6, 7)", "(1, 5, 6)", "(16385, 2, 2)", "(8, 5, 6)", "(4, 5, 7)", "None"))
        head = re.sub(r"'shape': \([^)]*\)", f"'shape': {new}", head)
        what = f"shape {new}"
    elif op == "version":
        v = rng.choice((b"\x02\x00", b"\x03\x00", b"\x09\x09", b"\x00\x00"))
        case.files[fname] = d[:6] + v + d[8:]
        return f"npy version {v.hex()}"
    else:
        v = rng.choice((0, 1, 10, 0xffff, 0x7fff, nl - 9, nl - 11))
        case.files[fname] = d[:8] + struct.pack("<H", v) + d[10:]
        return f"npy header length {v}"
    hb = head.encode("latin-1")
    pad = (64 - (10 + len(hb) + 1) % 64) % 64
    hb = hb + b" " * pad
    case.files[fname] = d[:8] + struct.pack("<H", len(hb) + 1) + hb + b"\n" + d[nl + 1:]
    return f"npy-header {what}"


def _inner_mutation(rng, case, payload: bytes, nifti: bool):
    """A byte-level (or NIfTI field) mutation of a decompressed payload."""
    if nifti and rng.random() < 0.5:
        r = m_nifti_field(rng, case, data=payload)
        if r is not None:
            return r
    tmp = _Case(files={"p": payload}, main="p", header_len=352 if nifti else 0, reader=case.reader)
    f = rng.choice((m_bitflip, m_bytes, m_truncate, m_chunk, m_chunk))
    what = f(rng, tmp, "p")
    return tmp.files["p"], (what or "none").replace(" in p", "")


def m_gzip_payload(rng, case, fname=None):
    """Compressed members: decompress, mutate the payload, recompress (the stream stays valid)."""
    fname = case.main
    d = case.files[fname]
    if case.name.startswith("nii.gz"):
        try:
            payload = gzip.decompress(d)
        except Exception:
            return None
        payload, what = _inner_mutation(rng, case, payload, nifti=True)
        case.files[fname] = gzip.compress(payload, mtime=0)
        return f"gzip-payload {what}"
    if case.name == "nrrd-gzip" or case.name == "mha-zlib":
        hl = case.header_len
        try:
            d_obj = zlib.decompressobj(32 + 15)
            payload = d_obj.decompress(d[hl:])
        except Exception:
            return None
        payload, what = _inner_mutation(rng, case, payload, nifti=False)
        comp = zlib.compress(payload, 6)
        if case.name == "nrrd-gzip":
            c = zlib.compressobj(6, zlib.DEFLATED, 16 + 15)
            comp = c.compress(payload) + c.flush()
        head = d[:hl]
        if case.name == "mha-zlib" and rng.random() < 0.7:  # keep CompressedDataSize right
            head = re.sub(rb"CompressedDataSize = \d+", b"CompressedDataSize = %d" % len(comp), head)
            case.header_len = len(head)
        case.files[fname] = head + comp
        return f"zlib-payload {what}"
    return None


# --- DICOM (pydicom) ------------------------------------------------------------------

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


_BYTE_MUTATORS = ((m_bitflip, 3), (m_bytes, 3), (m_truncate, 2), (m_chunk, 2))
_MUTATORS = {
    "NIfTI": _BYTE_MUTATORS + ((m_nifti_field, 6), (m_gzip_payload, 6)),
    "NRRD": _BYTE_MUTATORS + ((m_text_number, 4), (m_header_line, 6), (m_gzip_payload, 2)),
    "MetaImage": _BYTE_MUTATORS + ((m_text_number, 4), (m_header_line, 6), (m_gzip_payload, 2)),
    "VTI": _BYTE_MUTATORS + ((m_text_number, 4), (m_vti_attr, 8), (m_vti_binary_header, 3)),
    "NPY": _BYTE_MUTATORS + ((m_text_number, 3), (m_npy_header, 5)),
    "DICOM": ((m_dicom_bytes, 5), (m_dicom_element, 10), (m_dicom_series, 4)),
}


# ======================================================================================
# cases
# ======================================================================================

@dataclasses.dataclass
class _Case:
    files: dict
    main: str = ""
    header_len: int = 0
    reader: str = ""
    name: str = ""
    index: int = -1
    target: str = ""
    args: list = dataclasses.field(default_factory=list)
    mutations: list = dataclasses.field(default_factory=list)
    links: dict = dataclasses.field(default_factory=dict)   # relative path -> link target
    dirs: list = dataclasses.field(default_factory=list)    # extra (empty) directories
    first: str = ""            # outcome in a worker that had run other inputs, before a recheck

    def argv(self, root: Path) -> list:
        return ["info", str(root / self.target)] + list(self.args)

    def write(self, root: Path) -> None:
        root.mkdir(parents=True, exist_ok=True)
        for rel, data in self.files.items():
            p = root / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
        for rel in self.dirs:
            (root / rel).mkdir(parents=True, exist_ok=True)
        for rel, dest in self.links.items():
            p = root / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            os.symlink(dest, p)
        if self.target and not (root / self.target).exists() and not os.path.lexists(root / self.target):
            (root / self.target).mkdir(parents=True, exist_ok=True)  # e.g. a DICOM folder left empty


_EXTS = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd", ".vti", ".npy", ".dcm")


def _specials() -> list[_Case]:
    """Fixed inputs that no byte mutation gives: special files, links, directories."""
    out: list[_Case] = []

    def add(name, target, files=None, links=None, dirs=None, args=None):
        out.append(_Case(files=files or {}, links=links or {}, dirs=dirs or [], target=target,
                         reader="special", name="special", mutations=[name], args=args or []))

    for ext in _EXTS:
        args = list(_SPACING_ARGS) if ext == ".npy" else []
        add(f"empty file c{ext}", f"c{ext}", files={f"c{ext}": b""}, args=args)
        add(f"c{ext} -> /dev/zero", f"c{ext}", links={f"c{ext}": "/dev/zero"}, args=args)
        add(f"c{ext} -> /dev/null", f"c{ext}", links={f"c{ext}": "/dev/null"}, args=args)
        add(f"directory named c{ext}", f"c{ext}", dirs=[f"c{ext}"], args=args)
        add(f"broken link c{ext}", f"c{ext}", links={f"c{ext}": "does-not-exist"}, args=args)
        add(f"1 KiB of 0xff in c{ext}", f"c{ext}", files={f"c{ext}": b"\xff" * 1024}, args=args)
    # file names that an error message must not print raw (it names the file)
    for name in ("e\x1b[2J\x1b[31m.nii", "e\nsecond line.nrrd", "e\rback.mha", "e\udcff.vti",
                 "e\u2028.npy", "e\x85.mhd", "e\x1b]0;title\x07.nii", "e\x7f.nhdr"):
        args = list(_SPACING_ARGS) if name.endswith(".npy") else []
        add(f"empty file named {name!r}", name, files={name: b""}, args=args)
    add("DICOM folder named 'd\\n\\x1b' with junk", "d\n\x1b[1m", files={"d\n\x1b[1m/a.dcm": b"DICM"})
    add("/dev/zero itself", "z", links={"z": "/dev/zero"})
    add("empty folder", "d", dirs=["d"])
    add("folder of non-DICOM files", "d", files={"d/a.txt": b"hello", "d/b": b"\x00" * 10})
    add("mhd: ElementDataFile = /dev/zero", "c.mhd", files={"c.mhd": _met_header([
        ("ObjectType", "Image"), ("NDims", "3"), ("DimSize", "64 64 64"), ("ElementType", "MET_SHORT"),
        ("ElementDataFile", "/dev/zero")])})
    add("mhd: ElementDataFile = /dev/zero, HeaderSize -1", "c.mhd", files={"c.mhd": _met_header([
        ("ObjectType", "Image"), ("NDims", "3"), ("DimSize", "64 64 64"), ("ElementType", "MET_SHORT"),
        ("HeaderSize", "-1"), ("ElementDataFile", "/dev/zero")])})
    add("mhd: compressed data from /dev/zero", "c.mhd", files={"c.mhd": _met_header([
        ("ObjectType", "Image"), ("NDims", "3"), ("DimSize", "64 64 64"), ("ElementType", "MET_SHORT"),
        ("CompressedData", "True"), ("ElementDataFile", "/dev/zero")])})
    add("mhd: ASCII data from /dev/zero", "c.mhd", files={"c.mhd": _met_header([
        ("ObjectType", "Image"), ("NDims", "3"), ("DimSize", "64 64 64"), ("ElementType", "MET_SHORT"),
        ("BinaryData", "False"), ("ElementDataFile", "/dev/zero")])})
    for enc in ("raw", "gzip", "text"):
        add(f"nhdr: data file /dev/zero, encoding {enc}", "c.nhdr", files={"c.nhdr": (
            "NRRD0004\ntype: short\ndimension: 3\nsizes: 64 64 64\nencoding: %s\nendian: little\n"
            "data file: /dev/zero\n" % enc).encode()})
    add("nhdr: data file /dev/zero, byte skip -1", "c.nhdr", files={"c.nhdr": (
        b"NRRD0004\ntype: short\ndimension: 3\nsizes: 64 64 64\nencoding: raw\nendian: little\n"
        b"byte skip: -1\ndata file: /dev/zero\n")})
    add("nhdr: data file is the folder", "c.nhdr", files={"c.nhdr": (
        b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 4 4\nencoding: raw\nendian: little\ndata file: .\n")})
    return out


_UNMUTATED = "none (the seed itself)"


class Corpus:
    """Seeds + specials; ``case(i)`` is a pure function of (seed, i)."""

    def __init__(self, seed: int = 1):
        self.seed = seed
        self.seeds = _build_seeds()
        self.specials = _specials()
        self.readers = sorted({s.reader for s in self.seeds})

    @property
    def n_fixed(self) -> int:
        """Inputs before the mutated ones: the specials, then each seed unmutated."""
        return len(self.specials) + len(self.seeds)

    def seed_of(self, i: int) -> int:
        return (i - len(self.specials)) % len(self.seeds)

    def case(self, i: int) -> _Case:
        ns = len(self.specials)
        if i < ns:
            c = self.specials[i]
            c = dataclasses.replace(c, files=dict(c.files), links=dict(c.links), dirs=list(c.dirs),
                                    mutations=list(c.mutations), index=i)
            return c
        k = (i - ns) % len(self.seeds)
        s = self.seeds[k]
        c = _Case(files=dict(s.files), main=s.main, header_len=s.header_len, reader=s.reader, name=s.name,
                  index=i, target=s.target, args=list(s.args))
        if i < self.n_fixed:
            c.mutations = [_UNMUTATED]
            return c
        rng = random.Random(f"mrviewer-fuzz/{self.seed}/{i}")
        n_mut = rng.choices((1, 2, 3, 4), weights=(55, 25, 12, 8))[0]
        funcs, weights = zip(*_MUTATORS[s.reader])
        tries = 0
        while len(c.mutations) < n_mut and tries < 20:
            tries += 1
            f = rng.choices(funcs, weights=weights)[0]
            try:
                what = f(rng, c)
            except Exception as e:  # a mutator bug must not stop the run: note it, go on
                what = None
                c.mutations.append(f"({f.__name__} failed: {type(e).__name__}: {e})"[:200])
            if what:
                c.mutations.append(what)
        if not c.mutations:
            c.mutations = ["none (no mutation applied)"]
        return c


# ======================================================================================
# worker (a subprocess: `fuzz_readers.py --worker`)
# ======================================================================================

def _worker_main(as_limit_mb: int) -> int:
    import resource
    lim = as_limit_mb << 20
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        lim = min(lim, hard)
    resource.setrlimit(resource.RLIMIT_AS, (lim, hard))
    try:
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    except (ValueError, OSError):
        pass
    # protocol on private fds; fd 0 = /dev/null, fd 1 -> /dev/null (describe() output)
    proto_in = os.fdopen(os.dup(0), "r", encoding="utf-8")
    proto_out = os.fdopen(os.dup(1), "w", encoding="utf-8")
    null = os.open(os.devnull, os.O_RDWR)
    os.dup2(null, 0)
    os.dup2(null, 1)
    import traceback
    import warnings
    import mrviewer.cli
    import mrviewer.reading  # noqa: F401
    for mod in ("nibabel", "pydicom", "nrrd", "pyvista", "vtkmodules.vtkIOXML", "tqdm"):
        try:
            __import__(mod)
        except Exception:
            pass
    saved_filters = list(warnings.filters)
    err_path = os.path.abspath(f"stderr-{os.getpid()}")  # cwd: the run's work folder
    saved2 = os.dup(2)

    def rss_kb():
        """Peak RSS of this process since its exec (VmHWM). Not ``ru_maxrss``: Linux carries that
        over from the parent at fork, so under a large parent (pytest after many tests) it hid
        the worker's own growth."""
        try:
            with open("/proc/self/status") as fh:
                for line in fh:
                    if line.startswith("VmHWM:"):
                        return int(line.split()[1])
        except (OSError, ValueError, IndexError):
            pass
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

    def vm_kb():
        try:
            with open("/proc/self/statm") as fh:
                return int(fh.read().split()[0]) * (os.sysconf("SC_PAGE_SIZE") // 1024)
        except (OSError, ValueError):
            return 0

    proto_out.write(json.dumps({"ready": True, "rss_kb": rss_kb(), "vm_kb": vm_kb(), "pid": os.getpid()}) + "\n")
    proto_out.flush()
    for line in proto_in:
        req = json.loads(line)
        warnings.filters[:] = saved_filters        # each input sees a fresh process's filters
        warnings._filters_mutated()                # and "once"/"default" registries are reset
        warnings.onceregistry.clear()
        sys.stderr.flush()
        sys.stdout.flush()
        fd = os.open(err_path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
        os.dup2(fd, 2)
        os.close(fd)
        exc_line = tb = None
        t0 = time.perf_counter()
        try:
            st = req.get("selftest")  # the harness's own test: each outcome must be detected
            if st == "raise":
                raise RuntimeError("selftest: an exception escaping main()")
            if st == "abort":
                os.abort()
            if st == "hang":
                time.sleep(3600)
            if st == "noise":
                os.write(2, b"a C library writes here\n")
            if st == "memory":
                hog = b"x" * (1536 << 20)  # written, so RSS grows by 1.5 GiB
                del hog
            rc = mrviewer.cli.main(req["argv"])
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            if not isinstance(e.code, int) and e.code is not None:
                print(e.code, file=sys.stderr)
        except BaseException as e:  # noqa: BLE001 -- an exception escaping main() is the finding
            rc = None
            exc_line = "".join(traceback.format_exception_only(type(e), e)).strip().splitlines()[-1][:500]
            tb = "".join(traceback.format_exception(type(e), e, e.__traceback__))[-4000:]
        secs = time.perf_counter() - t0
        try:
            sys.stderr.flush()
            sys.stdout.flush()
        except Exception:
            pass
        os.dup2(saved2, 2)
        with open(err_path, "rb") as fh:
            err = fh.read(65536)
        proto_out.write(json.dumps({"id": req["id"], "rc": rc, "stderr": err.decode("latin-1"),
                                    "exc": exc_line, "tb": tb, "secs": secs, "rss_kb": rss_kb(),
                                    "vm_kb": vm_kb()}) + "\n")
        proto_out.flush()
    try:
        os.unlink(err_path)
    except OSError:
        pass
    return 0


class _Worker:
    def __init__(self, as_limit_mb: int, log_path: Path):
        env = dict(os.environ)
        env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
                   PYTHONFAULTHANDLER="", PYTHONWARNINGS="", PYTHONDONTWRITEBYTECODE="1")
        env.pop("PYTHONFAULTHANDLER")
        env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.log = open(log_path, "ab")
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker",
                                      "--as-limit-mb", str(as_limit_mb)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log,
                                     env=env, cwd=str(log_path.parent))
        self.buf = b""
        self.case = None
        self.deadline = None
        self.started = None
        self.base_rss_kb = 0
        self.base_vm_kb = 0
        self.eof = False
        self.last_note = ""
        self.n_done = 0

    def fileno(self):
        return self.proc.stdout.fileno()

    def read_line(self):
        """A complete line if one is buffered/readable now, else None; sets eof."""
        while b"\n" not in self.buf:
            r, _, _ = select.select([self.fileno()], [], [], 0)
            if not r:
                return None
            chunk = os.read(self.fileno(), 1 << 20)
            if not chunk:
                self.eof = True
                return None
            self.buf += chunk
        line, _, self.buf = self.buf.partition(b"\n")
        return json.loads(line)

    def wait_ready(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            r, _, _ = select.select([self.fileno()], [], [], max(0.0, end - time.monotonic()))
            if r:
                msg = self.read_line()
                if msg is not None and msg.get("ready"):
                    self.base_rss_kb = int(msg["rss_kb"])
                    self.base_vm_kb = int(msg.get("vm_kb", 0))
                    return True
                if self.eof:
                    return False
        return False

    def send(self, case, argv, timeout, selftest=None):
        self.case = case
        self.started = time.monotonic()
        self.deadline = self.started + timeout
        req = {"id": case.index, "argv": argv}
        if selftest:
            req["selftest"] = selftest
        self.proc.stdin.write((json.dumps(req) + "\n").encode())
        self.proc.stdin.flush()

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            pass
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                f.close()
            except Exception:
                pass
        self.log.close()

    def close(self):
        try:
            self.proc.stdin.close()
            self.proc.wait(10)
        except Exception:
            pass
        self.kill()


# ======================================================================================
# classification, the run
# ======================================================================================

_CTRL = re.compile("[\x00-\x08\x0a-\x1f\x7f-\x9f\u2028\u2029]")


def classify(rc, stderr: bytes, exc: str | None = None) -> str:
    """Outcome of one finished call of mrviewer.cli.main (abort/timeout/memory are decided outside)."""
    if exc is not None:
        return "traceback"
    if rc == 0:
        return "ok" if not stderr.strip() else "noisy-ok"
    if rc == 2:
        if stderr.startswith(PREFIX) and stderr.endswith(b"\n") and stderr.count(b"\n") == 1:
            text = stderr[:-1].decode("utf-8", "replace")
            if _CTRL.search(text) or "\r" in text:
                return "control-chars"
            if "not enough memory" in text:
                return "oom-error"
            return "clean-error"
        return "bad-stderr"
    return "other-rc"


@dataclasses.dataclass
class Record:
    index: int
    seed: str
    reader: str
    mutations: list
    outcome: str
    rc: object = None
    stderr: str = ""
    exc: str | None = None
    tb: str | None = None
    secs: float = 0.0
    argv: list = dataclasses.field(default_factory=list)
    kept: str = ""
    note: str = ""

    def short(self) -> str:
        if self.exc:
            detail = self.exc
        else:
            detail = self.stderr.strip().replace("\n", "\\n")
        return (f"#{self.index} [{self.seed}] {self.outcome}: {'; '.join(self.mutations)[:300]} -> "
                f"{detail[:400]!r}")


@dataclasses.dataclass
class FuzzResult:
    seed: int
    count: int
    records: list
    wall_s: float
    workers: int
    vm_growth: list = dataclasses.field(default_factory=list)  # (index, seed, MiB): worker restarted

    @property
    def counts(self) -> collections.Counter:
        return collections.Counter(r.outcome for r in self.records)

    @property
    def state_dependent(self) -> list:
        return [r for r in self.records if r.note]

    @property
    def failures(self) -> list:
        return [r for r in self.records if r.outcome not in PASSING]

    def by_format(self) -> dict:
        out: dict = {}
        for r in self.records:
            out.setdefault(r.seed, collections.Counter())[r.outcome] += 1
        return out

    def table(self) -> str:
        """Counts per outcome and per format (seed), as a Markdown table."""
        cols = [o for o in OUTCOMES if self.counts.get(o)]
        lines = ["| input | n | " + " | ".join(cols) + " |",
                 "|---|---:|" + "---:|" * len(cols)]
        bf = self.by_format()
        for name in sorted(bf, key=lambda n: (n == "special", n)):
            c = bf[name]
            lines.append(f"| {name} | {sum(c.values())} | " + " | ".join(str(c.get(o, 0)) for o in cols) + " |")
        tot = self.counts
        lines.append(f"| **all** | **{len(self.records)}** | "
                     + " | ".join(f"**{tot.get(o, 0)}**" for o in cols) + " |")
        return "\n".join(lines)

    def summary(self) -> str:
        c = self.counts
        parts = ", ".join(f"{o} {c[o]}" for o in OUTCOMES if c.get(o))
        return (f"{len(self.records)} inputs (seed {self.seed}) in {self.wall_s:.1f} s with {self.workers} "
                f"worker(s): {parts}; failures {len(self.failures)}")


def run_fuzz(count: int = 1000, seed: int = 1, *, workers: int = 2, out: str | Path | None = None,
             timeout: float = 20.0, as_limit_mb: int = 4096, rss_limit_mb: int = 1024,
             progress: bool = False, cases=None, start: int = 0, keep_ok: bool = False,
             selftest: dict | None = None, max_rechecks: int = 100) -> FuzzResult:
    """Run inputs ``start .. start+count-1`` (or the given case indices) and classify each.

    Failing inputs are copied to ``out/failures/<index>-<outcome>/`` with ``<index>-<outcome>.json``.
    ``selftest`` ({index: "raise" | "abort" | "hang" | "noise" | "memory"}) makes the worker misbehave
    on purpose for those inputs (the harness's own test).

    An input whose call returned anything but ``ok`` / ``clean-error`` in a worker that had already
    run other inputs is run again in a fresh worker (at most ``max_rechecks`` times a run), and the
    fresh result counts: the contract is about one ``mrviewer info`` process.  A difference is
    kept in ``Record.note`` ("state-dependent").
    """
    t_start = time.monotonic()
    corpus = Corpus(seed)
    indices = list(cases) if cases is not None else list(range(start, start + count))
    own_out = out is None
    out = Path(tempfile.mkdtemp(prefix="mrviewer-fuzz-")) if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="work-", dir=out))
    log_path = work / "workers.log"
    records: list[Record] = []
    bar = None
    if progress:
        try:
            from tqdm import tqdm
            bar = tqdm(total=len(indices), unit="input", desc="fuzzing readers", file=sys.stderr,
                       disable=None, mininterval=0.5)
        except ImportError:
            bar = None

    def new_worker() -> _Worker:
        w = _Worker(as_limit_mb, log_path)
        if not w.wait_ready(120):
            w.kill()
            tail = log_path.read_bytes()[-2000:].decode("utf-8", "replace") if log_path.exists() else ""
            raise RuntimeError(f"fuzz worker failed to start:\n{tail}")
        return w

    def finish(w: _Worker, outcome: str, msg: dict | None):
        case = w.case
        root = work / f"{case.index:06d}"
        rec = Record(index=case.index, seed=case.name, reader=case.reader, mutations=case.mutations,
                     outcome=outcome, argv=case.argv(root),
                     secs=time.monotonic() - w.started)
        if msg is not None:
            rec.rc, rec.stderr, rec.exc, rec.tb = msg["rc"], msg["stderr"], msg["exc"], msg["tb"]
            rec.secs = msg["secs"]
        if outcome in ("abort", "timeout", "memory") and msg is None:
            # what the input wrote to fd 2 before the worker died or hung (e.g. std::bad_alloc)
            try:
                got = (work / f"stderr-{w.proc.pid}").read_bytes()[-4000:].decode("utf-8", "replace")
            except OSError:
                got = ""
            rec.stderr = got + f"[fuzzer] {w.last_note}\n"
        if case.first and case.first != outcome:
            rec.note = (f"state-dependent: {case.first} in a worker that had run other inputs, "
                        f"{outcome} in a fresh one (the fresh result counts)")
        if rec.outcome == "clean-error" and case.mutations == [_UNMUTATED] and \
                corpus.seeds[corpus.seed_of(case.index)].expect_ok:
            rec.outcome = "seed-not-ok"
        if rec.outcome not in PASSING or rec.outcome == "oom-error" or keep_ok:
            sub = "failures" if rec.outcome not in PASSING else "kept"
            dest = out / sub / f"{case.index:06d}-{rec.outcome}"
            if dest.exists():
                shutil.rmtree(dest)
            shutil.copytree(root, dest, symlinks=True)
            rec.kept = str(dest)
            info = dataclasses.asdict(rec)
            info["argv"] = ["info", str(dest / case.target)] + list(case.args)
            info["regenerate"] = f"python tools/fuzz_readers.py --seed {seed} --case {case.index} --out DIR"
            (dest.parent / f"{dest.name}.json").write_text(json.dumps(info, indent=1, default=str))
        shutil.rmtree(root, ignore_errors=True)
        records.append(rec)
        w.case = None
        w.n_done += 1
        if bar is not None:
            bar.update(1)
            bad = sum(1 for r in records if r.outcome not in PASSING)
            if bad:
                bar.set_postfix(failures=bad)

    pool: list[_Worker] = []
    todo = collections.deque(indices)
    rechecks = [0]
    vm_growth: list = []
    try:
        for _ in range(max(1, min(workers, len(indices)))):
            pool.append(new_worker())
        while todo or any(w.case is not None for w in pool):
            for k, w in enumerate(pool):
                if w.case is None and todo:
                    i = todo.popleft()
                    case = corpus.case(i)
                    root = work / f"{i:06d}"
                    if root.exists():
                        shutil.rmtree(root)
                    case.write(root)
                    w.send(case, case.argv(root), timeout, (selftest or {}).get(i))
            busy = [w for w in pool if w.case is not None]
            if not busy:
                continue
            wait = max(0.0, min(w.deadline for w in busy) - time.monotonic())
            ready, _, _ = select.select([w.fileno() for w in busy], [], [], min(wait, 1.0))
            now = time.monotonic()
            for k, w in enumerate(pool):
                if w.case is None:
                    continue
                msg = w.read_line() if w.fileno() in ready or w.buf else None
                if msg is not None:
                    outcome = classify(msg["rc"], msg["stderr"].encode("latin-1"), msg["exc"])
                    grew_mb = (int(msg["rss_kb"]) - w.base_rss_kb) / 1024
                    restart = False
                    if grew_mb > rss_limit_mb:
                        w.last_note = f"peak RSS grew by {grew_mb:.0f} MiB (limit {rss_limit_mb} MiB)"
                        msg = dict(msg, stderr=msg["stderr"] + f"[fuzzer] {w.last_note}\n")
                        outcome = "memory"
                        restart = True
                    vm_grew = (int(msg.get("vm_kb", 0)) - w.base_vm_kb) / 1024
                    if vm_grew > rss_limit_mb and outcome != "memory":
                        restart = True  # hygiene: address space left mapped after this input
                        vm_growth.append((w.case.index, w.case.name, round(vm_grew)))
                    if outcome not in ("ok", "clean-error") and w.n_done > 0 and not w.case.first \
                            and rechecks[0] < max_rechecks:
                        # could an earlier input of this worker have caused it? run it again alone
                        case = w.case
                        case.first = outcome
                        rechecks[0] += 1
                        w.close()
                        pool[k] = new_worker()
                        pool[k].send(case, case.argv(work / f"{case.index:06d}"), timeout,
                                     (selftest or {}).get(case.index))
                        continue
                    finish(w, outcome, msg)
                    if restart:
                        w.close()
                        pool[k] = new_worker()
                elif w.eof or w.proc.poll() is not None:
                    w.proc.wait()
                    rcode = w.proc.returncode
                    if rcode is not None and rcode < 0:
                        try:
                            name = signal.Signals(-rcode).name
                        except ValueError:
                            name = str(-rcode)
                        w.last_note = f"worker killed by signal {name}"
                    else:
                        w.last_note = f"worker exited with status {rcode} (os._exit / abort in C code?)"
                    finish(w, "abort", None)
                    w.kill()
                    pool[k] = new_worker()
                elif now >= w.deadline:
                    w.last_note = f"no answer within {timeout:g} s"
                    finish(w, "timeout", None)
                    w.kill()
                    pool[k] = new_worker()
    finally:
        for w in pool:
            w.close()
        if bar is not None:
            bar.close()
        shutil.rmtree(work, ignore_errors=True)
        if own_out and not any(r.outcome not in PASSING for r in records):
            shutil.rmtree(out, ignore_errors=True)
    records.sort(key=lambda r: r.index)
    return FuzzResult(seed=seed, count=len(records), records=records, wall_s=time.monotonic() - t_start,
                      workers=len(pool), vm_growth=vm_growth)


# ======================================================================================
# command line
# ======================================================================================

def _versions() -> str:
    import platform
    out = [f"Python {platform.python_version()}"]
    for mod, attr in (("numpy", "__version__"), ("nibabel", "__version__"), ("pydicom", "__version__"),
                      ("nrrd", "__version__"), ("pyvista", "__version__")):
        try:
            m = __import__(mod)
            out.append(f"{'pynrrd' if mod == 'nrrd' else mod} {getattr(m, attr)}")
        except Exception:
            pass
    try:
        from vtkmodules.vtkCommonCore import vtkVersion
        out.append(f"vtk {vtkVersion.GetVTKVersion()}")
    except Exception:
        pass
    return ", ".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--count", type=int, default=10000, help="number of inputs (default 10000)")
    p.add_argument("--seed", type=int, default=1, help="run seed (default 1)")
    p.add_argument("--start", type=int, default=0, help="first input index (default 0)")
    p.add_argument("--case", type=int, action="append", default=None,
                   help="run only this input index (repeatable); its files stay in OUT/failures")
    p.add_argument("--out", default="fuzz-out", help="folder for failing inputs and summary.json")
    p.add_argument("--workers", type=int, default=max(1, min(4, os.cpu_count() or 1)))
    p.add_argument("--timeout", type=float, default=20.0, help="seconds per input (default 20)")
    p.add_argument("--as-limit-mb", type=int, default=4096, help="RLIMIT_AS of a worker (default 4096)")
    p.add_argument("--rss-limit-mb", type=int, default=1024,
                   help="peak-RSS growth of a worker counted as a memory blow-up (default 1024)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        return _worker_main(a.as_limit_mb)
    res = run_fuzz(a.count, a.seed, workers=a.workers, out=a.out, timeout=a.timeout,
                   as_limit_mb=a.as_limit_mb, rss_limit_mb=a.rss_limit_mb, progress=not a.no_progress,
                   cases=a.case, start=a.start, keep_ok=bool(a.case))
    print(res.summary())
    print()
    print(res.table())
    fails = res.failures
    if a.case:
        for r in res.records:
            print(" ", _safe(r.short()))
            print("    reproduce: mrviewer " + _safe(" ".join(_shq(x) for x in _kept_argv(r))))
    elif fails:
        print(f"\n{len(fails)} failure(s) (inputs kept in {Path(a.out) / 'failures'}):")
        for r in fails:
            print(" ", _safe(r.short()))
            print("    reproduce: mrviewer " + _safe(" ".join(_shq(x) for x in _kept_argv(r))))
    if res.state_dependent and not a.case:
        print(f"\n{len(res.state_dependent)} input(s) with a state-dependent outcome:")
        for r in res.state_dependent:
            print(" ", _safe(r.short()), "--", r.note)
    if res.vm_growth and not a.case:
        print(f"\n{len(res.vm_growth)} worker restart(s): the worker's address space had grown by more than "
              f"{a.rss_limit_mb} MiB after input (index, seed, MiB): {res.vm_growth[:20]}")
    ooms = [r for r in res.records if r.outcome == "oom-error"]
    if ooms and not a.case:
        print(f"\n{len(ooms)} input(s) refused for lack of memory (they pass; kept in {Path(a.out) / 'kept'}):")
        for r in ooms:
            print(" ", _safe(r.short()))
    summary = {"seed": a.seed, "count": res.count, "wall_s": round(res.wall_s, 1), "workers": res.workers,
               "counts": dict(res.counts), "by_format": {k: dict(v) for k, v in res.by_format().items()},
               "versions": _versions(), "failures": [r.short() for r in fails],
               "oom_errors": [r.short() for r in ooms],
               "state_dependent": [f"{r.short()} -- {r.note}" for r in res.state_dependent],
               "vm_growth_restarts": res.vm_growth}
    Path(a.out).mkdir(parents=True, exist_ok=True)
    (Path(a.out) / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"\n{_versions()}")
    return 1 if fails else 0


def _kept_argv(r: Record) -> list:
    """`info PATH [args]` pointing into the kept copy of the input."""
    if not r.kept:
        return r.argv
    work_root = Path(r.argv[1])
    # argv[1] = <work>/<index>/<target>; the kept folder mirrors <work>/<index>
    idx_dir = next(p for p in work_root.parents if p.name == f"{r.index:06d}")
    return ["info", str(Path(r.kept) / work_root.relative_to(idx_dir))] + r.argv[2:]


def _safe(s: str) -> str:
    """Printable on any terminal: lone surrogates (undecodable file names) escaped."""
    return s.encode("utf-8", "backslashreplace").decode("utf-8")


def _shq(s: str) -> str:
    import shlex
    return shlex.quote(s)


if __name__ == "__main__":
    sys.exit(main())
