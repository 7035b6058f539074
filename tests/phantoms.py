"""Small synthetic volumes for tests whose answer is known by construction.

:func:`asymmetric_phantom` places markers at fixed *patient* positions (LPS mm about the volume
centre) whatever order the voxels are stored in, so a test can store the same patient with any
axis flipped (a RAS-stored NIfTI, a DICOM series read feet first) and expect the same anatomy
on screen: the orientation of slices, labels and renders is then tested, not assumed.
"""
from __future__ import annotations

import numpy as np

from mrviewer.volume import Volume

#: Marker values: the body, and one marker per patient direction.
BODY, LEFT, ANTERIOR, SUPERIOR = 100.0, 1000.0, 600.0, 300.0


def asymmetric_phantom(shape_xyz=(40, 48, 56), spacing=(1.0, 1.0, 1.0), flip=(False, False, False),
                       modality: str = "OT", unit: str = "") -> Volume:
    """A body with three markers, each on one side only: its answer to "where is left" is known.

    Patient coordinates ``r`` (LPS mm) are measured from the box centre; ``h`` is the box's
    half-extent per axis. Over a background of 0:

    * the body, an ellipsoid of semi-axes ``0.8 h`` (value :data:`BODY`);
    * LEFT: a ball of radius ``0.15 h_x`` at ``r = (+0.5 h_x, 0, 0)``, the patient's left;
    * ANTERIOR: a ball of radius ``0.15 h_y`` at ``(0, -0.5 h_y, 0)``, in front (anterior is -y);
    * SUPERIOR: a ball of radius ``0.15 h_z`` at ``(0, 0, +0.5 h_z)``, toward the head.

    ``flip[k]`` stores voxel axis k reversed (the affine's column k negated and the origin moved),
    so the voxels change but the patient does not. The affine maps voxel index (x, y, z, 1) to LPS
    mm, as every reader's does.
    """
    nx, ny, nz = (int(n) for n in shape_xyz)
    sp = np.asarray(spacing, dtype=np.float64)
    dims = np.array([nx, ny, nz], dtype=np.float64)
    half = dims * sp / 2.0
    affine = np.eye(4)
    for k in range(3):
        sign = -1.0 if flip[k] else 1.0
        affine[k, k] = sign * sp[k]
        # voxel centre i sits at (i + 0.5) * sp - half (unflipped) or half - (i + 0.5) * sp (flipped)
        affine[k, 3] = sign * (0.5 * sp[k] - half[k])
    iz, iy, ix = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    r = [affine[k, k] * idx + affine[k, 3] for k, idx in enumerate((ix, iy, iz))]
    vox = np.zeros((nz, ny, nx), dtype=np.float32)
    body = sum((r[k] / (0.8 * half[k])) ** 2 for k in range(3)) <= 1.0
    vox[body] = BODY
    for k, (sign, value) in enumerate(((+1, LEFT), (-1, ANTERIOR), (+1, SUPERIOR))):
        c = np.zeros(3)
        c[k] = sign * 0.5 * half[k]
        ball = sum((r[j] - c[j]) ** 2 for j in range(3)) <= (0.15 * half[k]) ** 2
        vox[ball] = value
    return Volume(vox, tuple(sp), affine, modality=modality, unit=unit,
                  source=f"asymmetric phantom {nx}x{ny}x{nz} flip {tuple(bool(f) for f in flip)}")


def tube_phantom(n: int = 64, radius_vox: float = 0.6, seed: int = 3) -> Volume:
    """Soft tissue with one thin bright tube: the case a MIP at a reduced budget must keep.

    An ``n^3`` int16 volume in HU-like values, 1 mm voxels: air (-1000) outside a ball of radius
    ``0.45 n`` filled with smooth soft tissue (40 +- 15, Gaussian-smoothed noise from ``seed``), and
    through it a tube of radius ``radius_vox`` voxels at +600 (contrast-filled, a vessel about
    one voxel wide) along a circle of radius ``0.3 n`` in the plane ``z = x``, partial-volume
    blended over one voxel so that its peak survives at level 0 only.
    """
    from scipy.ndimage import gaussian_filter
    rng = np.random.default_rng(seed)
    c = (n - 1) / 2.0
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(np.float64) - c
    tissue = 40.0 + 15.0 * gaussian_filter(rng.standard_normal((n, n, n)), 3.0) / 0.05
    vox = np.where(x * x + y * y + z * z <= (0.45 * n) ** 2, np.clip(tissue, 0, 90), -1000.0)
    # distance to the circle of radius R in the plane spanned by (1, 0, 1)/sqrt2 and (0, 1, 0)
    u = (x + z) / np.sqrt(2.0)
    w = (x - z) / np.sqrt(2.0)                       # the plane's normal component
    R = 0.3 * n
    d = np.sqrt((np.hypot(u, y) - R) ** 2 + w * w)
    share = np.clip(radius_vox + 0.5 - d, 0.0, 1.0)  # one-voxel partial-volume ramp
    vox = vox * (1 - share) + 600.0 * share
    return Volume(np.rint(vox).astype(np.int16), (1.0, 1.0, 1.0), np.eye(4), modality="CT", unit="HU",
                  source=f"tube phantom {n}^3")
