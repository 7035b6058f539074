"""Make ``sample_data/dicom_ct_small/`` from the LIDC-IDRI-0001 chest CT (see ATTRIBUTION.md).

    python sample_data/make_dicom_sample.py [DICOM_FOLDER]

DICOM_FOLDER defaults to ``../shared/data/lidc-idri-0001_chest_ct`` beside the checkout.
Deterministic: the same input gives byte-identical files (UIDs derived from the source UIDs).

A small real DICOM series, so that the DICOM reader runs on a fresh clone without the large
series: 16 consecutive axial slices from the middle of the chest (2.5 mm apart, as acquired),
each downsampled 4 x 4 in-plane by block averaging in HU (512 x 512 -> 128 x 128,
0.703 -> 2.8125 mm), stored as int16 with the original rescale (slope 1, intercept -1024).
Pixels outside the scan field (stored as -2048 HU in this series) are set to air (-1024 HU)
before averaging, and the Pixel Padding Value attribute is dropped. ImagePositionPatient moves to the centre
of each slice's first 4 x 4 block. Only the attributes a reader of the geometry and values
needs are kept (plus the de-identification record of the source); UIDs are new.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pydicom
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

HERE = Path(__file__).resolve().parent
DEFAULT_SOURCE = HERE.parent.parent / "shared" / "data" / "lidc-idri-0001_chest_ct"
OUT_NAME = "dicom_ct_small"
FIRST, COUNT, FACTOR = 58, 16, 4

KEEP = ("SpecificCharacterSet", "ImageType", "SOPClassUID", "StudyDate", "SeriesDate", "Modality",
        "Manufacturer", "ManufacturerModelName", "PatientID", "PatientIdentityRemoved",
        "DeidentificationMethod", "BodyPartExamined", "SliceThickness", "KVP", "PatientPosition",
        "SeriesNumber", "InstanceNumber", "ImageOrientationPatient", "SliceLocation", "SamplesPerPixel",
        "PhotometricInterpretation", "BitsAllocated", "BitsStored", "HighBit", "PixelRepresentation",
        "WindowCenter", "WindowWidth", "RescaleIntercept", "RescaleSlope")


def _uid(*parts: str) -> str:
    return generate_uid(entropy_srcs=["mrviewer dicom_ct_small", *parts])


def _downsample(ds) -> np.ndarray:
    """The slice in HU, outside the scan field set to air, 4 x 4 block means, rounded; as stored values."""
    slope, inter = float(ds.RescaleSlope), float(ds.RescaleIntercept)
    hu = np.maximum(ds.pixel_array.astype(np.float64) * slope + inter, -1024.0)
    r, c = hu.shape
    f = FACTOR
    hu = hu[: r - r % f, : c - c % f].reshape(r // f, f, c // f, f).mean(axis=(1, 3))
    return np.rint((np.rint(hu) - inter) / slope).astype(np.int16)


def make(source: Path, out: Path) -> None:
    files = sorted(source.glob("*.dcm"))
    slices = [pydicom.dcmread(f) for f in files]
    slices.sort(key=lambda d: float(d.ImagePositionPatient[2]))
    chosen = slices[FIRST:FIRST + COUNT]
    out.mkdir(exist_ok=True)
    for old in out.glob("*.dcm"):
        old.unlink()
    study = _uid(chosen[0].StudyInstanceUID)
    series = _uid(chosen[0].SeriesInstanceUID)
    frame = _uid(chosen[0].FrameOfReferenceUID)
    total = 0
    for i, src in enumerate(chosen):
        px = _downsample(src)
        ds = Dataset()
        for name in KEEP:
            if name in src:
                setattr(ds, name, src.data_element(name).value)
        ds.SOPInstanceUID = _uid(src.SOPInstanceUID)
        ds.StudyInstanceUID, ds.SeriesInstanceUID, ds.FrameOfReferenceUID = study, series, frame
        ds.SeriesDescription = "LIDC-IDRI-0001 chest CT, 4x4 in-plane mean"
        row_dir = np.array(src.ImageOrientationPatient[:3], float)
        col_dir = np.array(src.ImageOrientationPatient[3:], float)
        sy, sx = (float(v) for v in src.PixelSpacing)      # row spacing, column spacing
        shift = (FACTOR - 1) / 2
        ipp = np.array(src.ImagePositionPatient, float) + shift * sx * row_dir + shift * sy * col_dir
        ds.ImagePositionPatient = [f"{v:.6f}" for v in ipp]
        ds.PixelSpacing = [f"{sy * FACTOR:.6f}", f"{sx * FACTOR:.6f}"]
        ds.Rows, ds.Columns = px.shape
        ds.InstanceNumber = i + 1
        ds.PixelData = px.tobytes()
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = ds.SOPClassUID
        meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        meta.ImplementationClassUID = _uid("implementation")
        ds.file_meta = meta
        path = out / f"{i:03d}.dcm"
        ds.save_as(path, enforce_file_format=True)
        total += path.stat().st_size
    print(f"{out}: {COUNT} slices of {px.shape[1]} x {px.shape[0]}, {total / 1e6:.2f} MB")


if __name__ == "__main__":
    src = Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT_SOURCE
    make(src, HERE / OUT_NAME)
