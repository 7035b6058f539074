"""The embedded samples in sample_data/: what a fresh clone renders and reads without ../shared."""
from __future__ import annotations

import numpy as np

from mrviewer.reading import read_volume, sample_dicom_path, sample_path


def test_embedded_dicom_series_reads_as_a_real_ct():
    vol = read_volume(sample_dicom_path())
    assert vol.voxels.shape == (16, 128, 128) and vol.voxels.dtype == np.int16
    np.testing.assert_allclose(vol.spacing, (2.8125, 2.8125, 2.5))
    assert vol.modality == "CT" and vol.unit == "HU"
    assert not vol.notes, vol.notes                   # regular, untilted: read as it is
    v = vol.voxels
    assert v.min() == -1024                           # air (outside the scan field set to air)
    assert (v > 300).mean() > 0.005                   # bone: spine and ribs
    assert 0.2 < ((v > -200) & (v < 200)).mean() < 0.7   # soft tissue of a chest section


def test_embedded_dicom_series_is_the_chest_ct_averaged(shared_data):
    """The 16 slices are slices 59-74 of LIDC-IDRI-0001, 4 x 4 in-plane means in HU (air below -1024
    clamped), rounded: the same numbers as averaging the full series here, and the same place."""
    full = read_volume(shared_data / "lidc-idri-0001_chest_ct")
    small = read_volume(sample_dicom_path())
    hu = np.maximum(full.voxels[58:74].astype(np.float64), -1024)
    mean = hu.reshape(16, 128, 4, 128, 4).mean(axis=(2, 4))
    assert np.array_equal(small.voxels, np.rint(mean).astype(np.int16))
    centre = full.affine @ np.array([1.5, 1.5, 58, 1.0])   # the first 4 x 4 block's centre, slice 59
    np.testing.assert_allclose(small.affine[:3, 3], centre[:3], atol=1e-4)


def test_embedded_ct_sample_is_found():
    assert sample_path().is_file() and sample_path().name == "head_ct_small.nii.gz"
