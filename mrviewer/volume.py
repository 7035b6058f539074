"""The Volume dataclass: voxels plus the geometry and units they are measured in.

Conventions (docs/architecture.md):

* ``voxels`` is a numpy array indexed ``[z, y, x]`` (slice, row, column).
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
    voxels : ndarray, shape (nz, ny, nx)
        Scalar values in the modality's unit (int16 HU for CT is typical).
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

    def __post_init__(self) -> None:
        self.spacing = tuple(float(s) for s in self.spacing)
        self.affine = np.asarray(self.affine, dtype=np.float64)

    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        """Dimensions in (nx, ny, nz) order."""
        nz, ny, nx = self.voxels.shape
        return nx, ny, nz

    @property
    def extent_mm(self) -> np.ndarray:
        """Physical size of the rendered box (dims x spacing), (x, y, z) in mm."""
        return np.array(self.shape_xyz, dtype=np.float64) * np.array(self.spacing)

    @property
    def value_range(self) -> tuple[float, float]:
        return float(self.voxels.min()), float(self.voxels.max())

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
