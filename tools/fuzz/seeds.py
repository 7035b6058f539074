"""The seeds: small valid files of every format, generated here (no external data needed).

NIfTI-1 .nii / .nii.gz, NIfTI-2 .nii, a crop of the embedded sample CT (.nii.gz), NRRD raw /
gzip / text / detached .nhdr+.raw, MetaImage .mha (LOCAL raw, zlib, ASCII) and .mhd+.raw, VTK
XML .vti (inline base64 raw and zlib, ASCII, appended raw), .npy, a DICOM series folder
(explicit and implicit VR) and a single DICOM file, Zarr v2 and v3 arrays and an OME-Zarr image.
Every seed is the same bytes on every run.

Zarr seeds come twice: as reader "Zarr" (``mrviewer info``: the metadata, which is all that ``info``
reads of a store) and as "Zarr-chunks" (``mrviewer convert``: every chunk decoded; their mutations
touch only the chunks, so that a mutated shape cannot make a conversion legitimately long).
"""
from __future__ import annotations

import dataclasses
import gzip
import io
import os
import re
import tempfile
import zlib
from pathlib import Path


SPACING_ARGS = ["--spacing", "0.5,0.6,2"]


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
    command: str = "info"      # "convert": the input converted to OUTPUT (every voxel read)


def _volume(dtype="int16", shape=(4, 5, 6)):
    """A small deterministic [z, y, x] volume with CT-like values."""
    import numpy as np
    nz, ny, nx = shape
    z, y, x = np.mgrid[0:nz, 0:ny, 0:nx]
    v = (-1000 + 37 * x + 101 * y + 211 * z).astype(np.float64)
    return v.astype(dtype)


def met_header(fields: list[tuple[str, str]]) -> bytes:
    return "".join(f"{k} = {v}\n" for k, v in fields).encode()


def build_seeds() -> list[Seed]:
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
    h = met_header(base + [("CompressedData", "False")] + geom + [("ElementDataFile", "LOCAL")])
    seeds.append(Seed("mha", "MetaImage", {"c.mha": h + raw}, "c.mha", main="c.mha", header_len=len(h)))
    comp = zlib.compress(raw, 6)
    h = met_header(base + [("CompressedData", "True"), ("CompressedDataSize", str(len(comp)))] + geom
                   + [("ElementDataFile", "LOCAL")])
    seeds.append(Seed("mha-zlib", "MetaImage", {"c.mha": h + comp}, "c.mha", main="c.mha",
                      header_len=len(h)))
    h = met_header([("ObjectType", "Image"), ("NDims", "3"), ("BinaryData", "False")] + geom
                   + [("ElementDataFile", "LOCAL")])
    txt = ("\n".join(" ".join(str(int(v)) for v in row) for row in vol.reshape(-1, nx)) + "\n").encode()
    seeds.append(Seed("mha-ascii", "MetaImage", {"c.mha": h + txt}, "c.mha", main="c.mha", header_len=len(h)))
    h = met_header(base + [("CompressedData", "False")] + geom + [("ElementDataFile", "c.raw")])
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
    seeds.append(Seed("npy", "NPY", {"c.npy": data}, "c.npy", args=list(SPACING_ARGS), main="c.npy",
                      header_len=data.index(b"\n") + 1))
    buf = io.BytesIO()
    np.save(buf, vol.astype(">f4") * 0.25)
    data = buf.getvalue()
    seeds.append(Seed("npy-f4be", "NPY", {"c.npy": data}, "c.npy", args=list(SPACING_ARGS),
                      main="c.npy", header_len=data.index(b"\n") + 1))

    # --- DICOM --------------------------------------------------------------------------
    files = {f"series/s{k:03d}.dcm": _dicom_slice(vol[k], k) for k in range(3)}
    seeds.append(Seed("dicom", "DICOM", files, "series", main="series/s001.dcm"))
    files = {f"series/IM{k:04d}": _dicom_slice(vol[k], k, implicit=True) for k in range(3)}
    seeds.append(Seed("dicom-implicit", "DICOM", files, "series", main="series/IM0001"))
    seeds.append(Seed("dcm-file", "DICOM", {"c.dcm": _dicom_slice(vol[0], 0)}, "c.dcm", main="c.dcm",
                      expect_ok=False))

    # --- Zarr ---------------------------------------------------------------------------
    for name, files, main in _zarr_stores(vol):
        seeds.append(Seed(name, "Zarr", files, "c.zarr", main=main))
        chunk = sorted(f for f in files if not f.endswith(ZARR_METADATA))[0]
        seeds.append(Seed(name + "-chunks", "Zarr-chunks", dict(files), "c.zarr", main=chunk, command="convert"))
    return seeds


#: The file names of Zarr metadata (every other file of a store is a chunk).
ZARR_METADATA = (".zarray", ".zattrs", ".zgroup", "zarr.json")


def _folder_files(root: Path) -> dict:
    """Every file under ``root``, by its path relative to it."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _zarr_stores(vol) -> list:
    """(name, files under c.zarr/, main file) of a plain v2 array, a plain v3 array and an OME-Zarr image."""
    import numpy as np
    import zarr
    from mrviewer.convert import convert
    from mrviewer.volume import Volume
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, main in ((2, ".zarray"), (3, "zarr.json")):
            path = Path(tmp) / f"v{fmt}" / "c.zarr"
            a = zarr.create_array(str(path), shape=vol.shape, chunks=(2, 3, 4), dtype=vol.dtype, zarr_format=fmt,
                                  attributes={"spacing": [0.5, 0.6, 2.0]})
            a[...] = vol
            out.append((f"zarr-v{fmt}", {f"c.zarr/{k}": v for k, v in _folder_files(path).items()}, f"c.zarr/{main}"))
        path = Path(tmp) / "c.zarr"
        aff = np.diag([0.5, 0.6, 2.0, 1.0])
        convert(Volume(vol, (0.5, 0.6, 2.0), aff, "CT", "HU", "fuzz seed"), path, chunk=16, progress=False)
        out.append(("ome-zarr", {f"c.zarr/{k}": v for k, v in _folder_files(path).items()}, "c.zarr/.zattrs"))
    return out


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
