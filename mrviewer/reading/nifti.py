"""NIfTI ``.nii`` / ``.nii.gz`` (nibabel for the header and affine; the voxels read here, sizes
checked first), RAS turned into LPS.

Owns NIfTI's reading (:func:`read_nifti`); no state.

An uncompressed ``.nii`` whose first volume holds more than :func:`.checks.mmap_threshold` bytes is
memory-mapped (``numpy.memmap``, nothing read) when its stored values are the values: no scl_slope /
scl_inter to apply (slope 1 and intercept 0, or unset) and an integer or float32 type; the modality is
guessed from a few z-slices (:func:`.checks.sampled_min`). A scaled or
float64 file is read and rescaled as before (the memory check then decides), with a note saying why
it was not mapped.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import limits
from ..errors import InputError
from ..volume import Volume
from .checks import (check_dims, check_mappable, finish_lazy_volume, finish_volume, mapped_note, mmap_threshold,
                     one_line, refuse_2d, rescale, sampled_min)


_LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


# --------------------------------------------------------------------------------------
# NIfTI
# --------------------------------------------------------------------------------------

def read_nifti(path: Path, notes: list[str]) -> Volume:
    import nibabel as nib

    src = str(path)
    try:
        img = nib.load(src)
    except Exception as e:
        raise InputError(f"{src}: not a readable NIfTI file ({type(e).__name__}: {one_line(e)})")
    if not isinstance(img, (nib.Nifti1Image, nib.Nifti2Image)):
        raise InputError(f"{src}: nibabel reads it as {type(img).__name__}, not NIfTI")
    hdr = img.header
    shape = tuple(int(s) for s in hdr.get_data_shape())
    if len(shape) < 3:
        check_dims(src, shape)
        refuse_2d(src, shape)
    check_dims(src, shape)
    refuse_2d(src, shape[:3])
    extra = shape[3:]
    if int(np.prod(extra, dtype=np.int64)) > 1:
        if len([e for e in extra if e > 1]) > 1 or hdr.get_intent()[0] not in ("none", "time series"):
            raise InputError(f"{src}: {len(shape)}-D image {shape} (vector/multi-component data); "
                             f"mrviewer reads 3-D scalar volumes")
        notes.append(f"{len(shape)}-D image with {int(np.prod(extra))} volumes; took the first")
    dtype = hdr.get_data_dtype()
    if dtype.fields is not None or dtype.kind not in "iuf":
        raise InputError(f"{src}: voxel type {dtype} (RGB or complex) is not supported; mrviewer reads scalar volumes")
    slope = float(img.dataobj.slope) if img.dataobj.slope is not None else 1.0
    inter = float(img.dataobj.inter) if img.dataobj.inter is not None else 0.0
    if not np.isfinite(slope) or slope == 0.0:
        slope = 1.0
    if not np.isfinite(inter):
        inter = 0.0
    out_item = 4 if (slope, inter) != (1.0, 0.0) else dtype.itemsize
    offset = int(img.dataobj.offset)  # img.header's vox_offset is reset to 0 by nibabel
    affine = _LPS_FROM_RAS @ img.affine
    nbytes = int(np.prod(shape[:3], dtype=np.int64)) * dtype.itemsize
    if not src.lower().endswith(".gz") and nbytes > mmap_threshold():
        if (slope, inter) == (1.0, 0.0) and (dtype.kind in "iu" or dtype == np.float32):
            return _mapped_nifti(path, src, offset, shape, dtype, affine, hdr, notes)
        why = f"scl_slope {slope:g} / scl_inter {inter:g} to apply" if (slope, inter) != (1.0, 0.0) else f"{dtype}"
        notes.append(f"not memory-mapped although {limits.fmt_bytes(nbytes)} ({why}): read into memory")
    raw = _nifti_first_volume(path, src, offset, shape, dtype, copies=1 + 2 * max(out_item / dtype.itemsize, 1))
    data = rescale(raw, slope, inter)
    del raw
    if slope != 1.0 or inter != 0.0:
        notes.append(f"applied scl_slope {slope:g}, scl_inter {inter:g} -> {data.dtype}")
    _orientation_note(hdr, notes)
    arr = np.ascontiguousarray(data.transpose(2, 1, 0))  # nibabel [x, y, z] -> [z, y, x]
    del data
    return finish_volume(arr, affine, src, notes, name_hint=src)


def _orientation_note(hdr, notes: list[str]) -> None:
    if int(hdr["sform_code"]) == 0 and int(hdr["qform_code"]) == 0:
        notes.append("no qform/sform in the header: orientation unknown, affine from pixdim only")


def _mapped_nifti(path: Path, src: str, offset: int, shape, dtype, affine, hdr, notes: list[str]) -> Volume:
    """The first 3-D volume as a read-only ``numpy.memmap`` ``[z, y, x]``: the file's Fortran-order
    ``[x, y, z]`` transposed, which is C-contiguous; the size is checked against the file first."""
    total = offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    what = f"dim {' x '.join(str(d) for d in shape)} of {dtype.name} at vox_offset {offset}"
    limits.check_fits_file(src, total, path.stat().st_size, f"the header ({what})")
    n3 = int(np.prod(shape[:3], dtype=np.int64))
    check_mappable(src, n3 * dtype.itemsize)
    mm = np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=tuple(shape[:3]), order="F")
    notes.append(mapped_note(n3 * dtype.itemsize))
    _orientation_note(hdr, notes)
    arr = mm.transpose(2, 1, 0)
    return finish_lazy_volume(arr, affine, src, notes, name_hint=src, vmin=sampled_min(arr))


def _nifti_first_volume(path: Path, src: str, offset: int, shape, dtype, copies: float) -> np.ndarray:
    """The stored values [x, y, z] of the first 3-D volume, read without trusting the header:
    the declared size is checked against the file (uncompressed) and the memory available,
    and a gzip stream is decompressed into a buffer of exactly that size, never beyond."""
    n3 = int(np.prod(shape[:3], dtype=np.int64))
    nbytes = n3 * dtype.itemsize
    what = f"dim {' x '.join(str(d) for d in shape)} of {dtype.name} at vox_offset {offset}"
    if src.lower().endswith(".gz"):
        limits.check_memory(src, nbytes, what, copies=copies)
        with open(path, "rb") as fh:
            buf, _ = limits.inflate_exact(fh, src, nbytes, f"the header ({what})", skip=offset)
        return buf.view(dtype).reshape(shape[:3], order="F")
    total = offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    limits.check_fits_file(src, total, path.stat().st_size, f"the header ({what})")
    limits.check_memory(src, nbytes, what, copies=copies)
    flat = np.fromfile(path, dtype=dtype, count=n3, offset=offset)
    return flat.reshape(shape[:3], order="F")
