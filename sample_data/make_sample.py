"""Make ``sample_data/head_ct_small.nii.gz`` from the CPTAC-GBM head CT (see ATTRIBUTION.md).

    python sample_data/make_sample.py [DICOM_FOLDER]

DICOM_FOLDER defaults to ``../shared/data/cptac-gbm_c3n-01192_head_ct`` beside the checkout.
Deterministic: the same input gives a byte-identical file (gzip mtime 0). Needs scipy
(connected components for the head mask), which mrviewer itself does not need.

Steps:

1. read the series with mrviewer's own reader (int16 HU, 512 x 512 x 160, 0.475 x 0.475 x 1.25 mm);
2. 2 x 2 x 2 block averaging, rounded to int16 HU (-> 256 x 256 x 80, 0.95 x 0.95 x 2.5 mm);
3. head mask: > -400 HU, opened (3 iterations, 6-connectivity) to cut the thin head rest away,
   largest connected component, dilated back by 4 voxels, holes filled slice by slice;
   everything outside the mask (air, head rest, table, outside the scan field) set to -1024 HU
   (this is what keeps the file under 3 MB);
4. crop to the mask's bounding box plus a 3-voxel margin (the face is inside the mask, so
   the anterior side is kept);
5. write NIfTI-1 with the RAS affine (DICOM LPS with x and y negated), spacing doubled,
   origin moved to the centre of the first 2 x 2 x 2 block of the crop; qform = sform, code 1.
"""
from __future__ import annotations

import gzip
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
from scipy import ndimage as ndi

from mrviewer.reading import SAMPLE_NAME, read_volume

HERE = Path(__file__).resolve().parent
DEFAULT_SOURCE = HERE.parent.parent / "shared" / "data" / "cptac-gbm_c3n-01192_head_ct"
FACTOR = 2
MARGIN = 3


def make(source: Path, out: Path) -> None:
    vol = read_volume(source)
    a = vol.voxels
    nz, ny, nx = (s - s % FACTOR for s in a.shape)
    a = a[:nz, :ny, :nx]
    f = FACTOR
    d = a.reshape(nz // f, f, ny // f, f, nx // f, f).astype(np.float32).mean(axis=(1, 3, 5))
    d = np.rint(d).astype(np.int16)

    st = ndi.generate_binary_structure(3, 1)
    opened = ndi.binary_opening(d > -400, structure=st, iterations=3)
    lab, _ = ndi.label(opened)
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    body = ndi.binary_dilation(lab == np.argmax(sizes), structure=st, iterations=4)
    body = np.stack([ndi.binary_fill_holes(s) for s in body])
    d = np.where(body, d, np.int16(-1024)).astype(np.int16)

    lo, hi = [], []
    for axis in range(3):
        other = tuple(i for i in range(3) if i != axis)
        idx = np.nonzero(body.any(axis=other))[0]
        lo.append(max(int(idx.min()) - MARGIN, 0))
        hi.append(min(int(idx.max()) + 1 + MARGIN, d.shape[axis]))
    crop = np.ascontiguousarray(d[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])

    # voxel (x, y, z) of the result -> original voxel index f*(i + offset) + (f-1)/2
    z0, y0, x0 = lo
    scale = np.eye(4)
    scale[:3, :3] *= f
    scale[:3, 3] = (f * x0 + (f - 1) / 2, f * y0 + (f - 1) / 2, f * z0 + (f - 1) / 2)
    lps = vol.affine @ scale
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ lps

    img = nib.Nifti1Image(crop.transpose(2, 1, 0), ras)  # nibabel wants [x, y, z]
    hdr = img.header
    hdr.set_data_dtype(np.int16)
    hdr.set_xyzt_units("mm", "sec")
    img.set_qform(ras, code=1)
    img.set_sform(ras, code=1)
    hdr["descrip"] = b"TCIA CPTAC-GBM C3N-01192 head CT, 2x2x2 avg, cropped"
    data = gzip.compress(img.to_bytes(), compresslevel=9, mtime=0)
    out.write_bytes(data)
    print(f"{out}: {crop.shape[2]} x {crop.shape[1]} x {crop.shape[0]} voxels, "
          f"{len(data) / 1e6:.2f} MB, HU {crop.min()}..{crop.max()}")


if __name__ == "__main__":
    src = Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT_SOURCE
    make(src, HERE / SAMPLE_NAME)
