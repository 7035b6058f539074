"""The Volume dataclass: voxels plus the geometry and units they are measured in.

Owns :class:`Volume` (voxels, spacing, affine, modality, unit, notes: written by the readers, read by every
later stage) and the slab helpers; a leaf.

Conventions (docs/architecture.md):

* ``voxels`` is indexed ``[z, y, x]`` (slice, row, column): a numpy array in memory, or an
  array that reads on indexing, a ``numpy.memmap`` (a large uncompressed file) or a ``zarr.Array``
  (a chunked store such as OME-Zarr), never read whole (:attr:`Volume.in_memory`; code that needs
  every voxel at once takes ``np.asarray(volume.voxels)``).
* ``spacing`` is ``(sx, sy, sz)`` in millimetres, in x, y, z order (GL texture order).
* ``affine`` is the 4x4 matrix mapping a voxel index ``(x, y, z, 1)`` to patient
  coordinates in millimetres, DICOM LPS convention (+x = patient left, +y = posterior,
  +z = superior).
* Values stay in the modality's unit: HU for CT after rescale slope/intercept.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Largest number of voxels a volume may declare (checked before any allocation): 4096^3.
MAX_VOXELS = 4096 ** 3
#: Largest edge length (voxels) accepted from a header.
MAX_EDGE = 16384


@dataclass
class Volume:
    """A scalar 3-D image in patient space.

    Parameters
    ----------
    voxels : ndarray or array-like, shape (nz, ny, nx)
        Scalar values in the modality's unit (int16 HU for CT is typical); a ``numpy.memmap`` or a
        ``zarr.Array`` for volumes read lazily (``shape``, ``dtype`` and slicing to numpy suffice).
    spacing : tuple of 3 floats
        Voxel size (sx, sy, sz) in mm.
    affine : ndarray, shape (4, 4)
        Voxel index (x, y, z, 1) -> patient LPS millimetres.
    modality : str
        "CT", "MR", or "OT" when unknown.
    unit : str
        Value unit, e.g. "HU" for CT; "" when unknown.
    source : str
        Where the volume came from (path or description), for messages.
    """

    voxels: np.ndarray
    spacing: tuple[float, float, float]
    affine: np.ndarray = field(default_factory=lambda: np.eye(4))
    modality: str = "OT"
    unit: str = ""
    source: str = ""
    notes: list[str] = field(default_factory=list)
    _lazy_range: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.spacing = tuple(float(s) for s in self.spacing)
        self.affine = np.asarray(self.affine, dtype=np.float64)

    @property
    def in_memory(self) -> bool:
        """True when the voxels are a numpy array in memory (not a memory map or a chunked store)."""
        return isinstance(self.voxels, np.ndarray) and not isinstance(self.voxels, np.memmap)

    @property
    def nbytes(self) -> int:
        """The voxels' size in bytes (from shape and dtype; nothing is read)."""
        return int(np.prod(self.voxels.shape, dtype=np.int64)) * np.dtype(self.voxels.dtype).itemsize

    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        """Dimensions in (nx, ny, nz) order."""
        nz, ny, nx = self.voxels.shape
        return nx, ny, nz

    @property
    def extent_mm(self) -> np.ndarray:
        """Physical size of the rendered box (dims x spacing), (x, y, z) in mm."""
        return np.array(self.shape_xyz, dtype=np.float64) * np.array(self.spacing)

    def set_value_range(self, lo: float, hi: float) -> None:
        """Record a lazy volume's (min, max) known from its store's metadata, so that
        :attr:`value_range` need not scan the voxels (ignored for an in-memory volume)."""
        self._lazy_range = (self.voxels, (float(lo), float(hi)))

    @property
    def value_range(self) -> tuple[float, float]:
        """(min, max) of the voxels. A lazily read volume is scanned once, slab by slab
        (:func:`slab_min_max`: bounded memory), and the result kept for these voxels."""
        v = self.voxels
        if self.in_memory:
            return float(v.min()), float(v.max())
        if self._lazy_range is None or self._lazy_range[0] is not v:
            self._lazy_range = (v, slab_min_max(v))
        return self._lazy_range[1]

    def orientation_code(self) -> str:
        """Three-letter code of the patient direction each voxel axis points to (LPS: e.g. 'LPS')."""
        letters = (("L", "R"), ("P", "A"), ("S", "I"))
        code = ""
        for axis in range(3):
            d = self.affine[:3, axis]
            k = int(np.argmax(np.abs(d)))
            code += letters[k][0] if d[k] > 0 else letters[k][1]
        return code

    def is_oblique(self, tol: float = 1e-3) -> bool:
        dirs = self.affine[:3, :3] / np.linalg.norm(self.affine[:3, :3], axis=0)
        return bool(np.any(np.abs(np.abs(dirs) - np.round(np.abs(dirs))) > tol))


#: Bytes of voxels :func:`slab_min_max` reads at a time.
SLAB_BYTES = 64 << 20


def slabs(voxels, slab_bytes: int = SLAB_BYTES):
    """The voxels of an array-like ``[z, y, x]`` as numpy slabs of about ``slab_bytes``, in order: whole
    z-slices (a whole number of the store's z-chunks where it has chunks, so each chunk is read once), and
    where one row of z-chunks is larger than ``slab_bytes``, that row in pieces of whole y-chunks (a 1024^3
    int16 store of 128^3 chunks: 64 MB pieces of its 256 MB rows, not the rows)."""
    nz, ny = int(voxels.shape[0]), int(voxels.shape[1])
    itemsize = np.dtype(voxels.dtype).itemsize
    slice_bytes = max(1, int(np.prod(voxels.shape[1:], dtype=np.int64)) * itemsize)
    step, ystep = max(1, slab_bytes // slice_bytes), ny
    chunks = getattr(voxels, "chunks", None)
    if chunks and all(isinstance(c, (int, np.integer)) and c > 0 for c in chunks[:2]):
        cz, cy = int(chunks[0]), int(chunks[1])
        step = max(cz, step // cz * cz)
        if step * slice_bytes > slab_bytes and ny > cy:
            line_bytes = step * max(1, int(voxels.shape[2])) * itemsize          # one y-line of the chunk row
            ystep = min(ny, max(cy, slab_bytes // line_bytes // cy * cy))
    for z0 in range(0, nz, step):
        if ystep >= ny:
            yield np.asarray(voxels[z0:z0 + step])
        else:
            for y0 in range(0, ny, ystep):
                yield np.asarray(voxels[z0:z0 + step, y0:y0 + ystep])


def slab_min_max(voxels, slab_bytes: int = SLAB_BYTES) -> tuple[float, float]:
    """(min, max) of an array-like ``[z, y, x]``, read :func:`slabs` at a time, so memory stays bounded."""
    lo, hi = np.inf, -np.inf
    for slab in slabs(voxels, slab_bytes):
        lo, hi = min(lo, float(slab.min())), max(hi, float(slab.max()))
    return lo, hi
