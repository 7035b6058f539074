"""Tests of mrviewer.reading on the real data in ../shared/data and on small synthetic files."""
from __future__ import annotations

import gzip
import os
import shutil
import subprocess
import sys
from pathlib import Path

import nibabel as nib
import nrrd
import numpy as np
import pydicom
import pytest
import pyvista as pv
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

from mrviewer import cli
from mrviewer.errors import InputError
from mrviewer.reading import describe, read_volume, sample_path
from mrviewer.volume import Volume

LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


# --------------------------------------------------------------------------------------
# fixtures: each big series is read once per session
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def chest_dir(shared_data) -> Path:
    return shared_data / "lidc-idri-0001_chest_ct"


@pytest.fixture(scope="session")
def head_dir(shared_data) -> Path:
    return shared_data / "cptac-gbm_c3n-01192_head_ct"


@pytest.fixture(scope="session")
def formats(shared_data) -> Path:
    return shared_data / "formats"


@pytest.fixture(scope="session")
def chest(chest_dir) -> Volume:
    return read_volume(chest_dir)


@pytest.fixture(scope="session")
def head(head_dir) -> Volume:
    return read_volume(head_dir)


def _by_position(folder: Path) -> list[Path]:
    """DICOM slices of a single-series folder, sorted by z (axial series)."""
    recs = []
    for f in folder.glob("*.dcm"):
        ds = pydicom.dcmread(f, stop_before_pixels=True)
        recs.append((float(ds.ImagePositionPatient[2]), f))
    return [f for _, f in sorted(recs)]


@pytest.fixture(scope="session")
def chest_files(chest_dir) -> list[Path]:
    return _by_position(chest_dir)


@pytest.fixture(scope="session")
def head_files(head_dir) -> list[Path]:
    return _by_position(head_dir)


def _copy(files, dest: Path, names=None) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(files):
        shutil.copyfile(f, dest / (names[i] if names else f.name))
    return dest


def _run_info(capsys, *args) -> tuple[int, str, str]:
    rc = cli.main(["info", *[str(a) for a in args]])
    out, err = capsys.readouterr()
    return rc, out, err


# --------------------------------------------------------------------------------------
# synthetic DICOM
# --------------------------------------------------------------------------------------

def _write_slice(path: Path, hu: np.ndarray, ipp, iop, ps, *, slope=1.0, inter=0.0, series_uid="1.2.3.4",
                 modality="CT", instance=1, tilt=None) -> None:
    raw = np.rint((hu - inter) / slope).astype("<i2")
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = CTImageStorage
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID = "1.2.3"
    ds.SeriesInstanceUID = series_uid
    ds.Modality = modality
    ds.InstanceNumber = instance
    ds.Rows, ds.Columns = raw.shape
    ds.ImagePositionPatient = [f"{v:.6f}" for v in ipp]
    ds.ImageOrientationPatient = [f"{v:.7f}" for v in iop]
    ds.PixelSpacing = [f"{v:.6f}" for v in ps]
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
    ds.RescaleSlope = f"{slope:g}"
    ds.RescaleIntercept = f"{inter:g}"
    if tilt is not None:
        ds.GantryDetectorTilt = f"{tilt:g}"
    ds.PixelData = raw.tobytes()
    ds.save_as(path, enforce_file_format=True)


def _ramp(p: np.ndarray) -> np.ndarray:
    """A linear function of patient position (mm) -> value; linear interpolation reproduces it."""
    return 2.0 * p[..., 0] - 1.5 * p[..., 1] + 3.0 * p[..., 2] + 10.0


def _write_ramp_series(folder: Path, zs, *, tilt_deg=0.0, rows=24, cols=20, ps=(0.8, 0.6),
                       origin=(-5.0, -7.0, 0.0)) -> None:
    """Slices at patient z = zs (tilted about x by tilt_deg, as a gantry tilt: positions move in z
    only while the slice plane is tilted), values = _ramp(patient position); slope 0.1 -> float HU."""
    a = np.radians(tilt_deg)
    row = np.array([1.0, 0.0, 0.0])
    col = np.array([0.0, np.cos(a), -np.sin(a)])
    folder.mkdir(parents=True, exist_ok=True)
    r, c = np.mgrid[0:rows, 0:cols]
    order = np.random.default_rng(0).permutation(len(zs))
    for n, i in enumerate(order):
        ipp = np.array(origin) + np.array([0.0, 0.0, zs[i]])
        p = ipp + (c[..., None] * ps[1]) * row + (r[..., None] * ps[0]) * col
        _write_slice(folder / f"s{n:03d}.dcm", _ramp(p), ipp, list(row) + list(col), ps, slope=0.1,
                     instance=n + 1, tilt=tilt_deg if tilt_deg else None)


def _check_ramp(vol: Volume, min_valid: float) -> None:
    nz, ny, nx = vol.voxels.shape
    z, y, x = np.mgrid[0:nz, 0:ny, 0:nx]
    idx = np.stack([x, y, z, np.ones_like(x)], axis=-1).astype(np.float64)
    p = idx @ vol.affine.T
    expected = _ramp(p[..., :3])
    fill = vol.voxels.min()
    valid = vol.voxels != fill
    assert valid.mean() >= min_valid
    err = np.abs(vol.voxels.astype(np.float64) - expected)[valid]
    assert err.max() < 0.06, err.max()


# --------------------------------------------------------------------------------------
# DICOM: real series
# --------------------------------------------------------------------------------------

def test_chest_series(chest, chest_files):
    v = chest
    assert v.voxels.shape == (133, 512, 512)
    assert v.voxels.dtype == np.int16 and v.voxels.flags.c_contiguous
    assert v.spacing == pytest.approx((0.703125, 0.703125, 2.5), abs=1e-4)
    assert v.modality == "CT" and v.unit == "HU"
    assert v.orientation_code() == "LPS" and not v.is_oblique()
    lo, hi = v.value_range
    assert lo in (-1024, -2048, -3024) and hi >= 1500
    assert np.median(v.voxels[:, 5:30, 200:300]) == pytest.approx(-1000, abs=40)  # air in front of the chest
    # origin = position of the lowest slice; voxels[0] = that file's pixels rescaled
    first = pydicom.dcmread(chest_files[0])
    last = pydicom.dcmread(chest_files[-1])
    assert np.allclose(v.affine[:3, 3], [float(x) for x in first.ImagePositionPatient])
    assert np.allclose(v.affine @ [0, 0, 132, 1], [float(x) for x in last.ImagePositionPatient] + [1])
    hu0 = first.pixel_array * float(first.RescaleSlope) + float(first.RescaleIntercept)
    assert np.array_equal(v.voxels[0], hu0)
    assert not any("series" in n for n in v.notes)  # 069.xml is ignored, one series


def test_head_series(head):
    v = head
    assert v.voxels.shape == (160, 512, 512)
    assert v.voxels.dtype == np.int16
    assert v.spacing == pytest.approx((0.474609, 0.474609, 1.25), abs=1e-4)
    assert v.value_range == (-3024.0, 15720.0)
    assert v.modality == "CT" and v.unit == "HU"
    assert v.affine[2, 2] > 0  # slices sorted inferior -> superior
    assert np.median(v.voxels[80, 10:40, 200:300]) == pytest.approx(-1000, abs=40)


def test_slice_order_by_position_not_name(chest, chest_files, tmp_path):
    pick = chest_files[60:66]
    names = [f"{n}.dcm" for n in ("zz", "aa", "mm", "bb", "yy", "cc")]  # unrelated to position
    v = read_volume(_copy(pick, tmp_path / "shuffled", names))
    assert v.voxels.shape == (6, 512, 512)
    assert np.array_equal(v.voxels, chest.voxels[60:66])
    assert np.allclose(v.affine, chest.affine @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 60], [0, 0, 0, 1]]))


def test_multi_series_folder(chest, head, chest_files, head_files, tmp_path):
    d = _copy(chest_files[10:16], tmp_path / "mixed")
    _copy(head_files[40:44], d, [f"h{i}.dcm" for i in range(4)])
    chest_uid = pydicom.dcmread(chest_files[0], stop_before_pixels=True).SeriesInstanceUID
    head_uid = pydicom.dcmread(head_files[0], stop_before_pixels=True).SeriesInstanceUID
    v = read_volume(d)
    assert v.voxels.shape == (6, 512, 512)
    assert np.array_equal(v.voxels, chest.voxels[10:16])
    note = " ".join(v.notes)
    assert "2 series" in note and chest_uid in note and head_uid in note and "--series" in note
    h = read_volume(d, series=head_uid)
    assert h.voxels.shape == (4, 512, 512)
    assert np.array_equal(h.voxels, head.voxels[40:44])
    with pytest.raises(InputError) as e:
        read_volume(d, series="1.2.3.999")
    assert "1.2.3.999" in str(e.value) and chest_uid in str(e.value) and head_uid in str(e.value)


def test_missing_slice_reported_and_filled(chest, chest_files, tmp_path):
    files = chest_files[70:77]
    d = _copy(files[:3] + files[4:], tmp_path / "gap")
    v = read_volume(d)
    assert any("missing slice" in n and "5.00 mm" in n for n in v.notes), v.notes
    assert v.voxels.shape == (7, 512, 512)
    assert v.spacing[2] == pytest.approx(2.5, abs=1e-3)
    ref = chest.voxels[70:77]
    assert np.array_equal(v.voxels[[0, 1, 2, 4, 5, 6]], ref[[0, 1, 2, 4, 5, 6]])
    mid = np.rint((ref[2].astype(np.float32) + ref[4]) / 2)
    assert np.abs(v.voxels[3] - mid).max() <= 1
    assert np.allclose(v.affine, chest.affine @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 70], [0, 0, 0, 1]]))


def test_gantry_tilt_resampled(shared_data):
    src = shared_data / "dcm_qa_ct_ge_head_gantry_tilt"
    v = read_volume(src)
    notes = " ".join(v.notes)
    assert "gantry tilt 18.5 deg" in notes and "uneven slice gaps" in notes
    # regular orthogonal grid, z along the slice normal, no shear
    a = v.affine[:3, :3]
    cols = a / np.linalg.norm(a, axis=0)
    assert np.allclose(cols.T @ cols, np.eye(3), atol=1e-6)
    assert v.spacing == pytest.approx((0.48828, 0.48828, 4.0019), abs=1e-3)
    ds = pydicom.dcmread(src / "01.dcm", stop_before_pixels=True)
    iop = np.array([float(x) for x in ds.ImageOrientationPatient])
    normal = np.cross(iop[:3], iop[3:])
    assert np.allclose(cols[:, 2], normal / np.linalg.norm(normal), atol=1e-6)
    nz, ny, nx = v.voxels.shape
    assert nz == 37 and nx == 512 and ny > 512  # widened in-plane so no data is lost
    assert v.voxels.dtype == np.int16 and v.modality == "CT"
    # an input slice whose position lies on the output grid: the brain patch agrees in patient space
    files = sorted(src.glob("*.dcm"))
    s = pydicom.dcmread(files[5])
    ipp = np.array([float(x) for x in s.ImagePositionPatient])
    img = s.pixel_array * float(s.RescaleSlope) + float(s.RescaleIntercept)
    r0, c0 = 250, 256
    p = ipp + c0 * 0.48828125 * iop[:3] + r0 * 0.48828125 * iop[3:]
    x, y, z, _ = np.linalg.inv(v.affine) @ np.append(p, 1)
    assert abs(z - round(z)) < 1e-3 and abs(x - round(x)) < 1e-3
    zi, yi, xi = int(round(z)), int(np.floor(y)), int(round(x))
    got = v.voxels[zi, yi - 20:yi + 20, xi - 20:xi + 20].astype(float).mean()
    want = img[r0 - 20:r0 + 20, c0 - 20:c0 + 20].mean()
    assert abs(got - want) < 3


@pytest.mark.parametrize("zs,tilt,note", [
    ([0, 2, 4, 6, 8, 10], 20.0, "gantry tilt 20.0"),               # regular gaps, tilted
    ([0, 1.5, 3, 4.0, 8.0, 12.0, 16.0], 0.0, "uneven slice gaps"),  # uneven, not tilted
    ([0, 2, 4, 8, 10, 12], 0.0, "missing slice"),                  # one missing
    ([0, 2, 4, 4.7, 9.7, 14.7, 19.7], -15.0, "gantry tilt 15.0"),  # uneven and tilted
])
def test_resampling_reproduces_a_linear_field(tmp_path, zs, tilt, note):
    _write_ramp_series(tmp_path / "ramp", zs, tilt_deg=tilt)
    v = read_volume(tmp_path / "ramp")
    assert any(note in n for n in v.notes), v.notes
    assert v.voxels.dtype == np.float32  # slope 0.1
    a = v.affine[:3, :3] / np.linalg.norm(v.affine[:3, :3], axis=0)
    assert np.allclose(a.T @ a, np.eye(3), atol=1e-6)
    _check_ramp(v, min_valid=0.5)


def test_regular_synthetic_series_needs_no_resampling(tmp_path):
    _write_ramp_series(tmp_path / "r", [0, 2.5, 5, 7.5, 10])
    v = read_volume(tmp_path / "r")
    assert v.notes == [] and v.voxels.shape == (5, 24, 20)
    assert v.spacing == pytest.approx((0.6, 0.8, 2.5))  # PixelSpacing is (row, column) spacing
    _check_ramp(v, min_valid=0.999)


def test_dicom_int16_rescale(tmp_path):
    d = tmp_path / "mr"
    d.mkdir()
    rng = np.random.default_rng(1)
    for i in range(3):
        hu = rng.integers(-1000, 2000, size=(8, 9)).astype(float)
        _write_slice(d / f"{i}.dcm", hu, [0, 0, 3.0 * i], [1, 0, 0, 0, 1, 0], [1.0, 1.0], slope=1, inter=-1024)
    v = read_volume(d)
    assert v.voxels.dtype == np.int16 and v.spacing == pytest.approx((1, 1, 3))


# --------------------------------------------------------------------------------------
# other formats
# --------------------------------------------------------------------------------------

def test_nifti_oblique_affine_preserved(formats):
    f = formats / "CT_pitch.nii.gz"
    img = nib.load(f)
    v = read_volume(f)
    assert v.voxels.shape == (58, 248, 175)
    assert np.allclose(v.affine, LPS_FROM_RAS @ img.affine)
    assert v.is_oblique()
    assert v.spacing == pytest.approx(tuple(np.linalg.norm(img.affine[:3, :3], axis=0)))
    raw = np.asanyarray(img.dataobj)
    assert v.voxels.dtype == np.uint8
    assert np.array_equal(v.voxels, raw.transpose(2, 1, 0))


def test_nifti_scl_slope_gives_float(formats):
    f = formats / "CT_AVM.nii.gz"
    img = nib.load(f)
    v = read_volume(f)
    assert v.voxels.dtype == np.float32
    raw = np.asanyarray(img.dataobj.get_unscaled()).transpose(2, 1, 0)
    assert np.allclose(v.voxels, raw * img.dataobj.slope + img.dataobj.inter, rtol=1e-6)


def test_nifti_integer_intercept_keeps_integers(tmp_path):
    raw = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6)  # [x, y, z]
    aff = np.diag([0.5, 0.6, 2.0, 1.0])
    aff[:3, 3] = (10, 20, 30)
    img = nib.Nifti1Image(raw, aff)
    img.header.set_slope_inter(1.0, -1024.0)
    nib.save(img, tmp_path / "ct_int.nii.gz")
    v = read_volume(tmp_path / "ct_int.nii.gz")
    assert v.voxels.dtype.kind == "i"
    assert np.array_equal(v.voxels, raw.transpose(2, 1, 0).astype(np.int32) - 1024)
    assert v.modality == "CT" and v.unit == "HU"  # min -1024: HU-like air
    assert np.allclose(v.affine @ [1, 2, 3, 1], LPS_FROM_RAS @ aff @ [1, 2, 3, 1])
    img.header.set_slope_inter(0.5, 0.0)
    nib.save(img, tmp_path / "half.nii")
    w = read_volume(tmp_path / "half.nii")
    assert w.voxels.dtype == np.float32 and np.allclose(w.voxels, raw.transpose(2, 1, 0) * 0.5)


def test_nrrd_lps_oblique(formats):
    f = formats / "FLAIR.nrrd"
    data, hdr = nrrd.read(str(f))  # Fortran order [x, y, z]
    v = read_volume(f)
    assert v.voxels.shape == (140, 160, 124)
    assert np.array_equal(v.voxels, data.transpose(2, 1, 0))
    assert np.allclose(v.affine[:3, :3], np.asarray(hdr["space directions"]).T)
    assert np.allclose(v.affine[:3, 3], hdr["space origin"])
    assert v.is_oblique() and v.modality == "MR"


def test_nrrd_ras_space_converted(tmp_path):
    data = np.arange(3 * 4 * 5, dtype=np.int16).reshape(3, 4, 5)  # [x, y, z] (Fortran index order)
    dirs = np.array([[0.5, 0.1, 0.0], [0.0, 0.7, 0.2], [0.0, 0.0, 2.0]])
    origin = np.array([1.0, 2.0, 3.0])
    nrrd.write(str(tmp_path / "lps.nrrd"), data, {"space": "left-posterior-superior",
                                                  "space directions": dirs, "space origin": origin})
    flip = np.diag([-1.0, -1.0, 1.0])
    nrrd.write(str(tmp_path / "ras.nrrd"), data, {"space": "right-anterior-superior",
                                                  "space directions": dirs @ flip, "space origin": flip @ origin})
    a, b = read_volume(tmp_path / "lps.nrrd"), read_volume(tmp_path / "ras.nrrd")
    assert np.array_equal(a.voxels, data.transpose(2, 1, 0)) and np.array_equal(a.voxels, b.voxels)
    assert np.allclose(a.affine, b.affine)
    assert np.allclose(a.affine[:3, :3], dirs.T) and np.allclose(a.affine[:3, 3], origin)


def test_mha_against_vtk(formats):
    f = formats / "mha.mha"
    v = read_volume(f)
    ref = pv.read(f)  # vtkMetaImageReader, independent of our parser
    nx, ny, nz = ref.dimensions
    assert v.voxels.shape == (nz, ny, nx) == (37, 64, 64)
    assert v.voxels.dtype == np.int16
    assert np.array_equal(v.voxels, np.asarray(ref.point_data.active_scalars).reshape(nz, ny, nx))
    assert v.spacing == pytest.approx(ref.spacing)
    assert np.allclose(v.affine[:3, 3], ref.origin)
    assert np.allclose(v.affine[:3, :3], np.asarray(ref.direction_matrix) @ np.diag(ref.spacing))
    assert np.allclose(v.affine[:3, :3], np.diag([3.4375, -3.4375, 3.8]))  # TransformMatrix 1 0 0 0 -1 0 0 0 1


def test_mhd_with_raw_file(formats, tmp_path):
    ref = read_volume(formats / "mha.mha")
    nz, ny, nx = ref.voxels.shape
    (tmp_path / "vol.raw").write_bytes(ref.voxels.astype(">i2").tobytes())
    (tmp_path / "vol.mhd").write_text(
        "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = True\n"
        "TransformMatrix = 1 0 0 0 -1 0 0 0 1\nOffset = -108.281 82.3795 -47.8356\n"
        f"ElementSpacing = 3.4375 3.4375 3.8\nDimSize = {nx} {ny} {nz}\nElementType = MET_SHORT\n"
        "ElementDataFile = vol.raw\n")
    v = read_volume(tmp_path / "vol.mhd")
    assert np.array_equal(v.voxels, ref.voxels)
    assert np.allclose(v.affine, ref.affine, atol=1e-3)


def _asymmetric(nz=7, ny=6, nx=5) -> np.ndarray:
    z, y, x = np.mgrid[0:nz, 0:ny, 0:nx]
    return (100 * z + 10 * y + x).astype(np.int16)


def test_pyvista_imagedata_round_trip(tmp_path):
    arr = _asymmetric()
    nz, ny, nx = arr.shape
    img = pv.ImageData(dimensions=(nx, ny, nz), spacing=(0.5, 0.7, 1.9), origin=(1.0, 2.0, 3.0))
    img.point_data["v"] = arr.ravel()  # C order of [z, y, x] = VTK's x-fastest order
    assert img.point_data["v"][1] == 1 and img.point_data["v"][nx] == 10  # the layout this test relies on
    v = read_volume(img)
    assert np.array_equal(v.voxels, arr)
    assert v.spacing == pytest.approx((0.5, 0.7, 1.9))
    assert np.allclose(v.affine @ [1, 2, 3, 1], [1 + 0.5, 2 + 1.4, 3 + 5.7, 1])
    img.save(tmp_path / "a.vti")
    w = read_volume(tmp_path / "a.vti")
    assert np.array_equal(w.voxels, arr) and np.allclose(w.affine, v.affine)


def test_vti_with_direction_matrix(tmp_path):
    arr = _asymmetric()
    nz, ny, nx = arr.shape
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    img = pv.ImageData(dimensions=(nx, ny, nz), spacing=(0.5, 0.7, 1.9), direction_matrix=rot)
    img.point_data["v"] = arr.ravel()
    img.save(tmp_path / "r.vti")
    v = read_volume(tmp_path / "r.vti")
    assert np.array_equal(v.voxels, arr)
    assert np.allclose(v.affine[:3, :3], rot @ np.diag([0.5, 0.7, 1.9]))


def test_npy_and_array(tmp_path, capsys):
    arr = _asymmetric().astype(np.float32)
    np.save(tmp_path / "a.npy", arr)
    v = read_volume(tmp_path / "a.npy", spacing=(1.0, 2.0, 3.0))
    assert np.array_equal(v.voxels, arr) and v.spacing == (1.0, 2.0, 3.0)
    assert np.allclose(v.affine, np.diag([1.0, 2.0, 3.0, 1.0]))
    w = read_volume(np.asfortranarray(arr), spacing=(1, 2, 3))
    assert np.array_equal(w.voxels, arr) and w.voxels.flags.c_contiguous
    with pytest.raises(InputError, match="spacing"):
        read_volume(arr)
    rc, out, err = _run_info(capsys, tmp_path / "a.npy", "--spacing", "1,2,3")
    assert rc == 0 and "5 x 6 x 7" in out
    rc, out, err = _run_info(capsys, tmp_path / "a.npy")
    assert rc == 2 and "--spacing" in err and str(tmp_path / "a.npy") in err


def test_describe(chest):
    text = describe(chest)
    for part in ("512 x 512 x 133", "0.7031 x 0.7031 x 2.5 mm", "int16", "HU", "CT", "LPS", "oblique:      no"):
        assert part in text


def test_sample(capsys):
    p = sample_path()
    assert p.name == "head_ct_small.nii.gz" and p.stat().st_size < 3.2e6
    v = read_volume(p)
    nz, ny, nx = v.voxels.shape
    assert v.voxels.dtype == np.int16 and v.modality == "CT" and v.unit == "HU"
    assert 128 <= nx <= 240 and 128 <= ny <= 240 and 80 <= nz <= 160
    assert v.spacing == pytest.approx((0.949218, 0.949218, 2.5), abs=1e-3)
    assert v.orientation_code() == "LPS"
    # the face is inside: tissue within a few voxels of the anterior (low y) edge
    body = v.voxels > -400
    first_tissue_row = int(np.argmax(body.any(axis=(0, 2))))
    assert 1 <= first_tissue_row <= 6
    assert v.value_range[0] >= -1200 and v.value_range[1] > 2000
    rc, out, err = _run_info(capsys)  # no path: the embedded sample
    assert rc == 0 and "head_ct_small.nii.gz" in out and "CT" in out


# --------------------------------------------------------------------------------------
# bad input: one line on stderr, exit code 2, names the file
# --------------------------------------------------------------------------------------

def _nifti_header_only(path: Path, shape) -> None:
    hdr = nib.Nifti1Header()
    hdr.set_data_dtype(np.int16)
    hdr.set_data_shape(shape)
    hdr["vox_offset"] = 352
    path.write_bytes(hdr.binaryblock + b"\x00" * 4)


def _small_series(folder: Path, n: int = 4, shape=(32, 32), zs=None, series_uid="1.2.3.4") -> list[Path]:
    """n synthetic CT slices (random HU, 1 mm pixels, 2.5 mm apart unless zs), sorted by position."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(7)
    zs = [2.5 * i for i in range(n)] if zs is None else zs
    files = []
    for i, z in enumerate(zs):
        f = folder / f"s{i:03d}.dcm"
        _write_slice(f, rng.integers(-1000, 1500, size=shape).astype(float), [-16.0, -16.0, z],
                     [1, 0, 0, 0, 1, 0], [1.0, 1.0], inter=-1024, instance=i + 1, series_uid=series_uid)
        files.append(f)
    return files


def _write_mha(path: Path, arr: np.ndarray, extra: str = "") -> None:
    """A MetaImage with its int16 voxels [z, y, x] after the header (ElementDataFile = LOCAL)."""
    nz, ny, nx = arr.shape
    path.write_bytes(("ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n"
                      f"ElementSpacing = 1 1 2\nDimSize = {nx} {ny} {nz}\nElementType = MET_SHORT\n{extra}"
                      "ElementDataFile = LOCAL\n").encode() + arr.astype("<i2").tobytes())


def _bad_cases(tmp: Path) -> dict:
    """name -> (path given to mrviewer info, text the message must name). Every input is made
    here (synthetic or from the embedded sample): no ../shared/data needed."""
    slices = _small_series(tmp / "series", n=4)
    cases = {}
    p = tmp / "missing.nii.gz"
    cases["nonexistent"] = (p, p)

    blob = sample_path().read_bytes()  # a real CT .nii.gz
    p = tmp / "half.nii.gz"
    p.write_bytes(blob[: len(blob) // 2])
    cases["truncated nii.gz"] = (p, p)

    raw = gzip.decompress(blob)
    p = tmp / "half.nii"
    p.write_bytes(raw[: len(raw) // 2])
    cases["truncated nii"] = (p, p)

    d = _copy(slices[:3], tmp / "dicom_trunc_pixels")
    data = slices[3].read_bytes()
    bad = d / "cut.dcm"
    bad.write_bytes(data[: int(len(data) * 0.6)])
    cases["truncated DICOM pixels"] = (d, bad)

    d = _copy(slices[:3], tmp / "dicom_trunc_header")
    bad = d / "cut.dcm"
    bad.write_bytes(data[:400])
    cases["truncated DICOM header"] = (d, bad)

    d = tmp / "empty"
    d.mkdir()
    cases["empty directory"] = (d, d)

    d = tmp / "not_dicom"
    d.mkdir()
    (d / "readme.txt").write_text("hello\n")
    (d / "069.xml").write_text('<?xml version="1.0" encoding="UTF-8"?>\n<LidcReadMessage uid="1.2.3">'
                               '<ResponseHeader><Version>1.8.1</Version></ResponseHeader></LidcReadMessage>\n')
    (d / "x.dcm").write_bytes(b"\x00" * 50)
    cases["no DICOM in directory"] = (d, d)

    p = tmp / "huge.mha"
    p.write_text("ObjectType = Image\nNDims = 3\nDimSize = 100000 100000 100000\nElementType = MET_SHORT\n"
                 "ElementSpacing = 1 1 1\nElementDataFile = LOCAL\n")
    cases["absurd mha dims"] = (p, p)

    p = tmp / "huge.nii"
    _nifti_header_only(p, (30000, 30000, 30000))
    cases["absurd nifti dims"] = (p, p)

    a = np.zeros((4, 5, 6), np.float32)
    a[1, 2, 3] = np.nan
    p = tmp / "nan.nii.gz"
    nib.save(nib.Nifti1Image(a, np.eye(4)), p)
    cases["NaN nifti"] = (p, p)

    p = tmp / "inf.npy"
    np.save(p, np.full((3, 4, 5), np.inf, np.float32))
    cases["inf npy"] = ([p, "--spacing", "1,1,1"], p)

    p = tmp / "flat.nii.gz"
    nib.save(nib.Nifti1Image(np.zeros((10, 12, 1), np.int16), np.eye(4)), p)
    cases["2-D nifti"] = (p, p)

    cases["single DICOM slice"] = (slices[0], slices[0])

    d = _copy(slices[:1], tmp / "one_slice")
    cases["folder with one slice"] = (d, d)

    p = tmp / "picture.png"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 100)
    cases["unsupported extension"] = (p, p)

    p = tmp / "nospacing.npy"
    np.save(p, np.zeros((3, 4, 5), np.int16))
    cases["npy without spacing"] = (p, p)

    d = tmp / "mixed_sizes"
    d.mkdir()
    for i, shape in enumerate([(8, 8), (8, 8), (8, 10)]):
        _write_slice(d / f"{i}.dcm", np.zeros(shape), [0, 0, 2.0 * i], [1, 0, 0, 0, 1, 0], [1, 1])
    cases["mixed Rows/Columns"] = (d, d)

    _write_mha(tmp / "ok.mha", np.random.default_rng(3).integers(-1000, 1000, (37, 64, 64)))
    mha = (tmp / "ok.mha").read_bytes()
    p = tmp / "cut.mha"
    p.write_bytes(mha[: len(mha) // 2])
    cases["truncated mha"] = (p, p)

    noise = np.random.default_rng(4).integers(0, 4000, (64, 60, 40)).astype(np.int16)  # [x, y, z]
    nrrd.write(str(tmp / "ok.nrrd"), noise, {"encoding": "gzip", "space": "left-posterior-superior",
                                             "space directions": np.diag([0.9, 0.9, 3.0])})
    nr = (tmp / "ok.nrrd").read_bytes()
    p = tmp / "cut.nrrd"
    p.write_bytes(nr[: len(nr) // 2])
    cases["truncated nrrd"] = (p, p)

    p = tmp / "text.nii"
    p.write_text("this is not a NIfTI file\n" * 40)
    cases["garbage nii"] = (p, p)

    img = pv.ImageData(dimensions=(4, 5, 6))
    img.point_data["v"] = np.arange(120, dtype=np.float32)
    img.save(tmp / "ok.vti")
    vti = (tmp / "ok.vti").read_bytes()
    p = tmp / "cut.vti"
    p.write_bytes(vti[: len(vti) * 2 // 3])
    cases["truncated vti"] = (p, p)

    _nifti_header_only(tmp / "huge_gz.nii", (1024, 1024, 1024))  # 2 GiB of int16 declared...
    p = tmp / "huge.nii.gz"
    p.write_bytes(gzip.compress((tmp / "huge_gz.nii").read_bytes()))  # ... in a file of ~130 bytes
    cases["nii.gz declaring 1024^3"] = (p, p)

    p = tmp / "csize.mha"
    _write_mha(p, np.zeros((4, 5, 6)), "CompressedData = True\nCompressedDataSize = 99999999999\n")
    cases["mha CompressedDataSize beyond the file"] = (p, p)

    p = tmp / "zero.nrrd"
    p.symlink_to("/dev/zero")
    cases["character device as .nrrd"] = (p, p)

    p = tmp / "pipe.nii"
    os.mkfifo(p)
    cases["FIFO as .nii"] = (p, p)

    p = tmp / "bomb.nrrd"
    p.write_bytes(b"NRRD0004\ntype: short\ndimension: 3\nsizes: 8 8 8\nencoding: gzip\nendian: little\n\n"
                  + gzip.compress(b"\0" * 50_000_000))
    cases["nrrd gzip bomb"] = (p, p)

    d = tmp / "dicom_jump"
    _small_series(d, zs=[0.0, 2.5, 5.0, 7505.0, 7507.5], shape=(16, 16))
    cases["DICOM slice positions jump"] = (d, d)

    p = tmp / "dt9999.nii"
    _nifti_header_only(p, (4, 4, 4))
    raw = bytearray(p.read_bytes() + b"\0" * 128)
    raw[70:72] = np.int16(9999).tobytes()  # datatype
    p.write_bytes(bytes(raw))
    cases["NIfTI datatype 9999"] = (p, p)

    p = tmp / "ctrl.mha"
    p.write_bytes(b"ObjectType = Image\nNDims = 3\nDimSize = 4 4 4\nElementType = MET_\x1b[31mEVIL\x00X\n"
                  b"ElementDataFile = LOCAL\n" + b"\0" * 128)
    cases["control bytes in a header"] = (p, p)
    return cases


@pytest.fixture(scope="module")
def bad_cases(tmp_path_factory):
    return _bad_cases(tmp_path_factory.mktemp("bad"))


BAD = ["nonexistent", "truncated nii.gz", "truncated nii", "truncated DICOM pixels", "truncated DICOM header",
       "empty directory", "no DICOM in directory", "absurd mha dims", "absurd nifti dims", "NaN nifti",
       "inf npy", "2-D nifti", "single DICOM slice", "folder with one slice", "unsupported extension",
       "npy without spacing", "mixed Rows/Columns", "truncated mha", "truncated nrrd", "garbage nii",
       "truncated vti", "nii.gz declaring 1024^3", "mha CompressedDataSize beyond the file",
       "character device as .nrrd", "FIFO as .nii", "nrrd gzip bomb", "DICOM slice positions jump",
       "NIfTI datatype 9999", "control bytes in a header"]


@pytest.mark.parametrize("case", BAD)
def test_bad_input_one_clear_line(case, bad_cases, capfd):
    args, named = bad_cases[case]
    rc, out, err = _run_info(capfd, *(args if isinstance(args, list) else [args]))
    lines = err.strip().splitlines()
    assert rc == 2, (case, out, err)
    assert len(lines) == 1, err
    assert lines[0].startswith("mrviewer: error: ")
    assert str(named) in lines[0]


def test_bad_input_specific_messages(bad_cases, capfd):
    expect = {"absurd mha dims": "100000 x 100000 x 100000", "absurd nifti dims": "30000 x 30000 x 30000",
              "NaN nifti": "NaN", "inf npy": "infinite", "2-D nifti": "at least 2 slices",
              "single DICOM slice": "at least 2 slices", "folder with one slice": "at least 2 slices",
              "empty directory": "empty", "mixed Rows/Columns": "mixes slice sizes",
              "unsupported extension": "unsupported file type", "nonexistent": "no such file",
              "truncated nii": "truncated", "truncated mha": "truncated",
              "nii.gz declaring 1024^3": "dim 1024 x 1024 x 1024", "nrrd gzip bomb": "'sizes' or 'type'",
              "mha CompressedDataSize beyond the file": "CompressedDataSize 99999999999",
              "character device as .nrrd": "character device", "FIFO as .nii": "FIFO",
              "DICOM slice positions jump": "ImagePositionPatient", "NIfTI datatype 9999": "9999",
              "control bytes in a header": "MET_\\x1b[31MEVIL\\x00X"}
    for case, text in expect.items():
        args = bad_cases[case][0]
        rc, _, err = _run_info(capfd, *(args if isinstance(args, list) else [args]))
        assert rc == 2 and text in err, (case, err)


def test_bad_input_subprocess_no_traceback(bad_cases):
    for case in ("truncated nii.gz", "truncated vti"):
        r = subprocess.run([sys.executable, "-m", "mrviewer", "info", str(bad_cases[case][0])],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, r.stderr
        assert "Traceback" not in r.stderr
        assert r.stderr.startswith("mrviewer: error: ") and len(r.stderr.strip().splitlines()) == 1


def test_bad_python_inputs():
    with pytest.raises(InputError):
        read_volume(12345)
    with pytest.raises(InputError, match="2-D"):
        read_volume(pv.ImageData(dimensions=(4, 5, 1)).copy())  # no scalars / flat
    with pytest.raises(InputError):
        read_volume(np.zeros((3, 4)), spacing=(1, 1, 1))
    with pytest.raises(InputError):
        read_volume(np.zeros((3, 4, 5)), spacing=(1, 0, 1))


# --------------------------------------------------------------------------------------
# bad headers found by fuzzing: checked before anything is allocated (4 GB address space)
# --------------------------------------------------------------------------------------

_LIMITED_INFO = """
import resource, sys
limit = int(sys.argv[1])
if limit:
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
from mrviewer.cli import main
rc = main(["info", *sys.argv[2:]])
try:  # this process's own peak (ru_maxrss would also count the parent's memory at fork)
    peak = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")][0]
except (OSError, IndexError):
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
sys.stdout.write("\\nmaxrss_kib %d\\n" % peak)
sys.exit(rc)
"""


def _info_limited(*args, limit: int = 4_000_000_000):
    """``mrviewer info ARGS`` in a child limited to ``limit`` bytes of address space (as
    ``ulimit -v 4000000``): (completed process, the child's peak resident memory in MiB)."""
    r = subprocess.run([sys.executable, "-c", _LIMITED_INFO, str(limit), *(str(a) for a in args)],
                       capture_output=True, text=True, timeout=300)
    rss = int(r.stdout.rsplit("maxrss_kib", 1)[1]) / 1024 if "maxrss_kib" in r.stdout else None
    return r, rss


def _assert_one_error_line(r, named, *texts) -> str:
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])  # a VTK abort is -6 (SIGABRT)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mrviewer: error: "), r.stderr
    assert "Traceback" not in r.stderr and str(named) in lines[0]
    for t in texts:
        assert t in lines[0], (t, lines[0])
    return lines[0]


def _vti_text(tmp: Path, **writer) -> str:
    """A small valid .vti (5 x 6 x 7 int16) as text; writer: 'appended' / 'raw' / 'compress'."""
    from vtkmodules.vtkIOXML import vtkXMLImageDataWriter

    img = pv.ImageData(dimensions=(5, 6, 7))
    img.point_data["v"] = _asymmetric().ravel()
    w = vtkXMLImageDataWriter()
    w.SetInputData(img)
    f = tmp / "src.vti"
    w.SetFileName(str(f))
    w.SetDataModeToAppended() if writer.get("appended") else w.SetDataModeToBinary()
    w.SetEncodeAppendedData(not writer.get("raw", False))
    if not writer.get("compress", True):
        w.SetCompressorTypeToNone()
    w.Write()
    return f.read_bytes().decode("latin-1")


def _with_extent(text: str, ext: str) -> str:
    import re
    text = re.sub(r'WholeExtent="[^"]*"', f'WholeExtent="{ext}"', text)
    return re.sub(r'Piece Extent="[^"]*"', f'Piece Extent="{ext}"', text)


@pytest.mark.parametrize("writer", [{}, {"compress": False}, {"appended": True, "raw": True},
                                    {"appended": True, "raw": True, "compress": False}, {"appended": True}])
@pytest.mark.parametrize("edit,texts", [
    ("ncomp", ("NumberOfComponents -1", "positive integer")),  # VTK: std::length_error, SIGABRT
    ("0 2047 0 2047 0 1023", ("DataArray 'v'",)),                # VTK: std::bad_alloc, SIGABRT
    ("0 4095 0 4095 0 4095", ("DataArray 'v'",)),
])
def test_vti_header_checked_before_vtk(tmp_path, writer, edit, texts):
    text = _vti_text(tmp_path, **writer)
    if edit == "ncomp":
        text = text.replace('<DataArray type="Int16"', '<DataArray NumberOfComponents="-1" type="Int16"', 1)
    else:
        text = _with_extent(text, edit)
    p = tmp_path / "bad.vti"
    p.write_bytes(text.encode("latin-1"))
    r, rss = _info_limited(p)
    _assert_one_error_line(r, p, *texts)
    assert rss < 1024, rss
    with pytest.raises(InputError, match="DataArray 'v'"):  # in-process too, whatever the memory
        read_volume(p)


def test_vti_valid_variants_still_read(tmp_path):
    for writer in ({}, {"compress": False}, {"appended": True, "raw": True}, {"appended": True}):
        p = tmp_path / "ok.vti"
        p.write_bytes(_vti_text(tmp_path, **writer).encode("latin-1"))
        assert np.array_equal(read_volume(p).voxels, _asymmetric()), writer


def test_vti_sizes_checked_against_file_and_memory(tmp_path, monkeypatch):
    from mrviewer import limits

    p = tmp_path / "raw.vti"
    text = _vti_text(tmp_path, appended=True, raw=True, compress=False)
    p.write_bytes(text.encode("latin-1"))
    data = p.read_bytes()
    cut = tmp_path / "cut.vti"
    cut.write_bytes(data[:data.index(b"_", data.index(b"<AppendedData")) + 300])  # its data cut short
    with pytest.raises(InputError, match=r"DataArray 'v': needs 424 bytes of stored data, only 299 are in"):
        read_volume(cut)
    monkeypatch.setattr(limits, "available_memory", lambda: {"address-space limit": 100})
    with pytest.raises(InputError, match=r"WholeExtent '0 4 0 5 0 6'.*100 bytes available \(address-space"):
        read_volume(p)


def test_nifti_gz_declared_size_never_allocated(tmp_path, monkeypatch):
    """132 bytes that declare 1024^3 int16: refused before 2 GiB are allocated."""
    from mrviewer import limits

    _nifti_header_only(tmp_path / "h.nii", (1024, 1024, 1024))
    p = tmp_path / "huge.nii.gz"
    p.write_bytes(gzip.compress((tmp_path / "h.nii").read_bytes()))
    assert p.stat().st_size < 200
    r, rss = _info_limited(p)
    _assert_one_error_line(r, p, "dim 1024 x 1024 x 1024 of int16", "available (address-space limit)")
    assert rss < 1024, rss
    r, rss = _info_limited(p, limit=0)  # no limit: the stream is read, never the declared size allocated
    _assert_one_error_line(r, p, "dim 1024 x 1024 x 1024")
    assert rss < 1024, rss
    monkeypatch.setattr(limits, "available_memory", lambda: {"free memory": 64 << 40})
    with pytest.raises(InputError, match=r"truncated: the compressed data holds 0 bytes of voxels.*2,147,483,648"):
        read_volume(p)


def test_nifti_uncompressed_declared_size_fits_the_file(tmp_path):
    p = tmp_path / "big.nii"
    _nifti_header_only(p, (1024, 1024, 512))
    with pytest.raises(InputError, match=r"dim 1024 x 1024 x 512 of int16 at vox_offset 352\) declares "
                                         r"1,073,742,176 bytes of data, the file holds 352"):
        read_volume(p)


def test_metaimage_sizes(tmp_path, monkeypatch):
    from mrviewer import limits

    p = tmp_path / "csize.mha"
    _write_mha(p, np.zeros((4, 5, 6)), "CompressedData = True\nCompressedDataSize = 99999999999\n")
    r, rss = _info_limited(p)
    _assert_one_error_line(r, p, "CompressedDataSize 99999999999", "does not fit")
    assert rss < 1024, rss
    import zlib
    vox = np.arange(4 * 5 * 6, dtype="<i2").reshape(4, 5, 6)
    comp = zlib.compress(vox.tobytes())
    head = ("ObjectType = Image\nNDims = 3\nDimSize = 6 5 4\nElementType = MET_SHORT\nCompressedData = True\n"
            f"CompressedDataSize = {len(comp)}\nElementDataFile = LOCAL\n").encode()
    (tmp_path / "z.mha").write_bytes(head + comp + b"trailing bytes are not data")
    assert np.array_equal(read_volume(tmp_path / "z.mha").voxels, vox)
    (tmp_path / "bomb.mha").write_bytes(head.replace(b"6 5 4", b"6 5 40") + zlib.compress(b"\0" * 10**8))
    monkeypatch.setattr(limits, "available_memory", lambda: {"free memory": 3000})
    with pytest.raises(InputError, match=r"DimSize 6 5 40 of MET_SHORT declares 2.3 KiB of voxel data; reading it "
                                         r"needs about 4.7 KiB, more than the 2.9 KiB available \(free memory\)"):
        read_volume(tmp_path / "bomb.mha")
    raw = tmp_path / "zero.raw"
    raw.symlink_to("/dev/zero")
    (tmp_path / "dev.mhd").write_text("ObjectType = Image\nNDims = 3\nDimSize = 6 5 4\nElementType = MET_SHORT\n"
                                      "ElementDataFile = zero.raw\n")
    with pytest.raises(InputError, match=r"zero.raw \(ElementDataFile of .*dev.mhd\): a character device"):
        read_volume(tmp_path / "dev.mhd")


def test_non_regular_files_refused_up_front(tmp_path):
    p = tmp_path / "zero.nrrd"
    p.symlink_to("/dev/zero")
    r, rss = _info_limited(p)
    _assert_one_error_line(r, p, "a character device, not a regular file")
    assert rss < 1024, rss
    fifo = tmp_path / "pipe.nii.gz"
    os.mkfifo(fifo)  # reading it would block for ever
    r, _ = _info_limited(fifo)
    _assert_one_error_line(r, fifo, "a FIFO (named pipe), not a regular file")


def test_nrrd_data_read_bounded(tmp_path):
    data = np.random.default_rng(5).integers(-1000, 3000, (9, 8, 7)).astype(np.int16)  # [x, y, z]
    hdr = {"space": "left-posterior-superior", "space directions": np.diag([0.5, 0.6, 2.0])}
    for enc in ("raw", "gzip", "bzip2", "ascii"):
        for detached in (False, True):
            f = tmp_path / f"{enc}.{'nhdr' if detached else 'nrrd'}"
            nrrd.write(str(f), data, dict(hdr, encoding=enc), detached_header=detached)
            assert np.array_equal(read_volume(f).voxels, data.transpose(2, 1, 0)), (enc, detached)
    head = b"NRRD0004\ntype: short\ndimension: 3\nsizes: 8 8 8\nencoding: gzip\nendian: little\n\n"
    p = tmp_path / "bomb.nrrd"
    p.write_bytes(head + gzip.compress(b"\0" * 200_000_000))  # 200 MB in 200 KB
    r, rss = _info_limited(p)
    _assert_one_error_line(r, p, "holds more than the 1,024 bytes 'sizes: 8 8 8' of type short declares")
    assert rss < 500, rss
    p = tmp_path / "short.nrrd"
    p.write_bytes(head.replace(b"gzip", b"raw") + b"\0" * 100)
    with pytest.raises(InputError, match=r"'sizes: 8 8 8' of type short declares 1,024 bytes of data, the file "
                                         r"holds 100"):
        read_volume(p)
    p = tmp_path / "cut_header.nrrd"
    p.write_bytes(head[:40])
    with pytest.raises(InputError, match="truncated"):
        read_volume(p)


# --- DICOM slice positions ------------------------------------------------------------

@pytest.mark.parametrize("far", [7500.0, 20000.0])
@pytest.mark.parametrize("which", [2, 5])  # a middle slice (leaves a gap) or the last one
def test_dicom_misplaced_slice_dropped(tmp_path, far, which):
    zs = [2.5 * i for i in range(6)]
    zs[which] += far
    files = _small_series(tmp_path / "s", zs=zs, shape=(16, 16))
    v = read_volume(tmp_path / "s")
    note = " ".join(v.notes)
    assert f"dropped slice {files[which].name}" in note and "misplaced" in note, v.notes
    assert v.voxels.shape == ((6 if which == 2 else 5), 16, 16)  # a middle one is re-interpolated
    assert v.spacing[2] == pytest.approx(2.5)
    if which == 2:
        assert "missing slice" in note
    ref = read_volume(_copy([f for i, f in enumerate(files) if i != which], tmp_path / "ref"))  # without it
    assert np.array_equal(v.voxels, ref.voxels) and np.allclose(v.affine, ref.affine)


def test_dicom_far_slice_of_three_is_no_duplicate(tmp_path):
    """Gaps 2.5 and 20000 mm: the median gap used to make 2.5 mm look like 'the same position'."""
    files = _small_series(tmp_path / "s", zs=[0.0, 2.5, 20000.0], shape=(16, 16))
    v = read_volume(tmp_path / "s")
    assert v.voxels.shape == (2, 16, 16) and any(f"dropped slice {files[2].name}" in n for n in v.notes)


@pytest.mark.parametrize("zs,text", [
    ([0.0, 2.5, 5.0, 7505.0, 7507.5], "jump by 7500.0 mm"),    # two slices beyond the gap: ambiguous
    ([0.0, 2.5, 5.0, 505.0, 507.5, 510.0], "jump by 500.0 mm"),  # two stacks
    ([0.0, 7500.0], "span 7.50 m"),                                # two slices: which one is wrong?
    ([0.0, 2.5, 7502.5, 15002.5], "span 15.00 m"),
])
def test_dicom_ambiguous_positions_refused(tmp_path, capfd, zs, text):
    _small_series(tmp_path / "s", zs=zs, shape=(16, 16))
    rc, out, err = _run_info(capfd, tmp_path / "s")
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert text in err and "ImagePositionPatient" in err and "same position" not in err, err


def test_dicom_in_plane_outlier_refused(tmp_path):
    files = _small_series(tmp_path / "s", n=5, shape=(16, 16))
    ds = pydicom.dcmread(files[2])
    ds.ImagePositionPatient = [7500.0, -16.0, 5.0]
    ds.save_as(files[2])
    with pytest.raises(InputError, match=rf"drift in-plane by 7516.0 x 0.0 mm.*e\.g\. {files[2].name}"):
        read_volume(tmp_path / "s")


def test_dicom_resampled_size_checked_against_memory(tmp_path, monkeypatch):
    from mrviewer import limits

    _small_series(tmp_path / "s", zs=[0.0, 2.5, 5.0, 10.0, 12.5], shape=(16, 16))  # one missing: resampled
    assert read_volume(tmp_path / "s").voxels.shape == (6, 16, 16)
    monkeypatch.setattr(limits, "available_memory", lambda: {"free memory": 4000})
    with pytest.raises(InputError, match=r"5 slices of 16 x 16 \(Rows/Columns\), resampled onto 6 slices of "
                                         r"16 x 16 .*3.9 KiB available \(free memory\)"):
        read_volume(tmp_path / "s")


def test_dicom_real_slice_moved_7_5_m(chest, chest_files, tmp_path):
    """Real slices (LIDC-IDRI-0001), one ImagePositionPatient moved 7.5 m: dropped, not a 3008-slice volume."""
    d = _copy(chest_files[40:48], tmp_path / "moved")
    f = d / chest_files[47].name
    ds = pydicom.dcmread(f)
    ds.ImagePositionPatient = [float(x) for x in ds.ImagePositionPatient[:2]] + \
        [float(ds.ImagePositionPatient[2]) + 7500.0]
    ds.save_as(f)
    r, rss = _info_limited(d)
    assert r.returncode == 0 and "512 x 512 x 7 (x, y, z)" in r.stdout and "dropped slice" in r.stdout, r.stderr
    assert rss < 1024
    v = read_volume(d)
    assert np.array_equal(v.voxels, chest.voxels[40:47])


# --- only mrviewer's line on stderr ---------------------------------------------------

def test_library_log_lines_do_not_reach_stderr(bad_cases):
    """nibabel logs 'data code 9999 not recognized' through its own stderr handler."""
    import logging

    p = bad_cases["NIfTI datatype 9999"][0]
    r = subprocess.run([sys.executable, "-m", "mrviewer", "info", str(p)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("mrviewer: error: "), r.stderr
    assert "not attempting fix" not in r.stderr and "9999" in r.stderr
    before = {n: (list(lg.handlers), lg.propagate, list(lg.filters)) for n, lg in
              ((n, logging.getLogger(n)) for n in ("nibabel", "nibabel.global", "pydicom"))}
    with pytest.raises(InputError):
        read_volume(p)
    after = {n: (list(lg.handlers), lg.propagate, list(lg.filters)) for n, lg in
             ((n, logging.getLogger(n)) for n in ("nibabel", "nibabel.global", "pydicom"))}
    assert after == before  # the libraries' own logging is restored after the read


def test_library_log_records_become_notes(tmp_path):
    import logging

    from mrviewer import reading

    records: list = []
    with reading.library_logs_captured(records):
        logging.getLogger("nibabel.global").error("from nibabel: %s", "kept")
        logging.getLogger("pydicom.somewhere").warning("from pydicom")
    notes: list = []
    reading.logs_to_notes(records, notes)
    assert notes == ["reader log: nibabel.global: from nibabel: kept", "reader log: pydicom.somewhere: from pydicom"]


# --- control bytes from files are printed escaped -------------------------------------

def test_control_bytes_escaped_in_messages(bad_cases, capfd):
    p = bad_cases["control bytes in a header"][0]
    rc, out, err = _run_info(capfd, p)
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "\x1b" not in err and "\x00" not in err
    assert r"MET_\x1b[31MEVIL\x00X" in err
    r = subprocess.run([sys.executable, "-m", "mrviewer", "info", str(p)], capture_output=True, timeout=120)
    assert b"\x1b" not in r.stderr and b"\x00" not in r.stderr and r.stderr.count(b"\n") == 1


def test_input_error_is_always_printable():
    from mrviewer.errors import printable

    assert printable("a\x1b[31mb\x00c\nd\u200be") == r"a\x1b[31mb\x00c\nd\u200be"
    assert printable("Zürich CT 1.2 mm") == "Zürich CT 1.2 mm"
    e = InputError("x.mha: bad ElementType 'MET_\x1b[31m\x00'\nsecond line")
    assert str(e) == r"x.mha: bad ElementType 'MET_\x1b[31m\x00'\nsecond line"
    assert str(InputError(str(e))) == str(e)  # escaping twice changes nothing
    assert len(str(InputError("y" * 100_000))) <= 2000


# --- the shared checks ---------------------------------------------------------------

def test_limits_helpers(tmp_path):
    import io

    from mrviewer import limits

    avail = limits.available_memory()
    assert avail and all(isinstance(v, int) and v >= 0 for v in avail.values())
    limits.check_memory("f", 1000, "x")  # fits anywhere
    with pytest.raises(InputError, match="f: dims 9 declares 8.0 EiB|f: dims 9 declares .* more than"):
        limits.check_memory("f", 2 ** 63, "dims 9")
    data = bytes(range(256)) * 4000
    for comp in (gzip.compress(data), __import__("zlib").compress(data),
                 gzip.compress(data[:1000]) + gzip.compress(data[1000:])):  # two gzip members
        buf = limits.empty_bytes(len(data) - 10)
        assert limits.inflate_into(io.BytesIO(comp), buf, skip=10) == (len(data) - 10, False)
        assert bytes(buf) == data[10:]
        assert limits.inflate_into(io.BytesIO(comp), limits.empty_bytes(100)) == (100, True)
        assert limits.inflate_into(io.BytesIO(comp), limits.empty_bytes(len(data) + 1))[0] == len(data)
    bomb = gzip.compress(b"\0" * 100_000_000)
    assert limits.inflate_into(io.BytesIO(bomb), limits.empty_bytes(10)) == (10, True)
    (tmp_path / "f").write_bytes(b"x")
    limits.check_regular_file(tmp_path / "f")
    with pytest.raises(InputError, match="a directory"):
        limits.check_regular_file(tmp_path)
    with pytest.raises(InputError, match=r"declares 10 bytes of data, the file holds 3"):
        limits.check_fits_file("f", 10, 3, "sizes 10")


def test_corrupt_length_fields_cost_no_memory(tmp_path, capfd):
    """A DICOM element or a .npy header declaring ~4 GiB in a small file: Python would allocate
    the declared size before reading (MemoryError under a 4 GB limit); the readers cap it."""
    import struct

    files = _small_series(tmp_path / "s", n=3, shape=(8, 8))
    b = bytearray(files[1].read_bytes())
    i = b.index(b"\xe0\x7f\x10\x00OW\x00\x00")  # PixelData, explicit VR OW: a 4-byte length follows
    b[i + 8:i + 12] = struct.pack("<I", 0xFFFFFFF0)
    files[1].write_bytes(bytes(b))
    r, rss = _info_limited(tmp_path / "s")
    assert r.returncode == 0 and "8 x 8 x 3 (x, y, z)" in r.stdout, r.stderr  # the pixels are all there
    assert rss < 1024, rss
    p = tmp_path / "big_header.npy"
    p.write_bytes(b"\x93NUMPY\x02\x00" + struct.pack("<I", 0xFFFFFFF0) + b"{'descr': '<i2'")
    r, rss = _info_limited(p, "--spacing", "1,1,1")
    _assert_one_error_line(r, p, "not a valid .npy file")
    assert rss < 1024, rss
    rc, _, err = _run_info(capfd, p, "--spacing", "1,1,1")
    assert rc == 2 and "not a valid .npy file" in err and len(err.strip().splitlines()) == 1, err


def test_npy_with_an_unparsable_header_gets_the_same_message_every_run(tmp_path):
    """numpy's header parser names the offending object by its address (``<ast.Name object at
    0x7f...>``); the message drops it, so it names the problem and is the same on every run."""
    hdr = b"{'descr': foo, 'fortran_order': False, 'shape': (2, 2, 2), }"
    hdr += b" " * (118 - len(hdr)) + b"\n"
    p = tmp_path / "x.npy"
    p.write_bytes(b"\x93NUMPY\x01\x00" + len(hdr).to_bytes(2, "little") + hdr + b"\0" * 16)
    with pytest.raises(InputError) as e:
        read_volume(p, spacing=(1.0, 1.0, 1.0))
    msg = str(e.value)
    assert "not a valid .npy file" in msg and "a ast.Name" in msg and "0x" not in msg
