"""``.npy`` files (numpy's own header reader, checked before ``np.load``), numpy arrays ``[z, y, x]``
and ``pyvista.ImageData`` (pyvista / VTK) as volumes; world space taken as LPS.

Owns those three sources' reading into a Volume; no state.

A ``.npy`` file of more than :func:`.checks.mmap_threshold` bytes of an integer, bool (seen as uint8)
or float32 type is memory-mapped (``np.load(mmap_mode="r")``), not read (but for the few z-slices of the
modality guess, :func:`.checks.sampled_min`); other types are read as before.
"""
from __future__ import annotations

import re

from pathlib import Path

import numpy as np

from .. import limits
from ..errors import InputError
from ..volume import Volume
from .checks import (check_dims, check_mappable, finish_lazy_volume, finish_volume, mapped_note, mmap_threshold,
                     one_line, refuse_2d, sampled_min)


# --------------------------------------------------------------------------------------
# numpy / pyvista
# --------------------------------------------------------------------------------------

def is_imagedata(obj) -> bool:
    mod = type(obj).__module__ or ""
    if not (mod.startswith("pyvista") or mod.startswith("vtk")):
        return False
    from vtkmodules.vtkCommonDataModel import vtkImageData
    return isinstance(obj, vtkImageData)


def from_array(arr: np.ndarray, spacing, src: str, notes: list[str], name_hint: str = "",
               lazy: bool = False) -> Volume:
    if spacing is None:
        raise InputError(f"{src}: has no geometry; give --spacing sx,sy,sz (mm)")
    if arr.ndim != 3:
        raise InputError(f"{src}: {arr.ndim}-D array of shape {arr.shape}; expected 3-D [z, y, x]")
    nz, ny, nx = arr.shape
    check_dims(src, (nx, ny, nz), "array has")
    affine = np.diag([spacing[0], spacing[1], spacing[2], 1.0])
    notes = notes + [f"array axes taken as [z, y, x] with spacing {spacing[0]:g} x {spacing[1]:g} x "
                     f"{spacing[2]:g} mm, origin 0, axes along LPS"]
    if lazy:
        return finish_lazy_volume(arr, affine, src, notes, name_hint=name_hint, vmin=sampled_min(arr))
    return finish_volume(arr, affine, src, notes, name_hint=name_hint)


def read_npy(path: Path, spacing, notes: list[str]) -> Volume:
    src = str(path)
    if spacing is None:
        raise InputError(f"{src}: a .npy file has no geometry; give --spacing sx,sy,sz (mm)")
    with limits.CappedReader(path) as fh:  # a corrupt header length costs no memory
        try:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        except Exception as e:
            # numpy's header parser names the offending Python object by its address: drop it, so the
            # message is the same on every run.
            why = re.sub(r"<(\w+(?:\.\w+)*) object at 0x[0-9a-fA-F]+>", r"a \1", one_line(e))
            raise InputError(f"{src}: not a valid .npy file ({why})")
        data_start = fh.tell()
    if len(shape) != 3:
        raise InputError(f"{src}: {len(shape)}-D array of shape {tuple(shape)}; expected 3-D [z, y, x]")
    check_dims(src, shape[::-1])
    if dtype.hasobject:
        raise InputError(f"{src}: holds Python objects (pickled data); mrviewer reads numeric arrays only")
    need = data_start + int(np.prod(shape)) * dtype.itemsize
    have = path.stat().st_size
    if have < need:
        raise InputError(f"{src}: truncated: the header declares {need} bytes, the file has {have}")
    nbytes = need - data_start
    if nbytes > mmap_threshold():
        if dtype.kind in "biu" or dtype == np.float32:
            check_mappable(src, nbytes)
            mm = np.load(path, mmap_mode="r", allow_pickle=False)
            notes.append(mapped_note(nbytes) + ("; Fortran order: z-slabs are strided reads" if fortran else ""))
            return from_array(mm.view(np.uint8) if dtype.kind == "b" else mm, spacing, src, notes, name_hint=src,
                              lazy=True)
        notes.append(f"not memory-mapped although {limits.fmt_bytes(nbytes)} ({dtype}): read into memory")
    limits.check_memory(src, nbytes, f"shape {tuple(shape)} of {dtype}")
    arr = np.load(path, allow_pickle=False)
    return from_array(arr, spacing, src, notes, name_hint=src)


def from_imagedata(img, src: str, notes: list[str]) -> Volume:
    nx, ny, nz = (int(d) for d in img.dimensions)
    check_dims(src, (nx, ny, nz), "image has")
    refuse_2d(src, (nx, ny, nz))
    scalars = img.point_data.active_scalars
    if scalars is None and len(img.point_data.keys()) > 0:
        scalars = img.point_data[img.point_data.keys()[0]]
    if scalars is None:
        raise InputError(f"{src}: no point-data scalars (cell data only or empty); mrviewer needs point data")
    a = np.asarray(scalars)
    if a.ndim != 1 and not (a.ndim == 2 and a.shape[1] == 1):
        raise InputError(f"{src}: {a.shape[1]}-component point data; mrviewer reads scalar volumes")
    if a.size != nx * ny * nz:
        raise InputError(f"{src}: {a.size} scalars for {nx} x {ny} x {nz} points; the file is corrupt")
    arr = np.array(a.reshape(nz, ny, nx), copy=True)  # VTK: x fastest -> C order [z, y, x]
    direction = np.asarray(getattr(img, "direction_matrix", np.eye(3)), dtype=np.float64)
    affine = np.eye(4)
    affine[:3, :3] = direction @ np.diag(np.asarray(img.spacing, dtype=np.float64))
    affine[:3, 3] = np.asarray(img.origin, dtype=np.float64)
    return finish_volume(arr, affine, src, notes, name_hint=src)
