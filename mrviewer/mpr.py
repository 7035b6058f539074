"""Multiplanar reformatting (MPR): axial, coronal and sagittal slices of the full-resolution volume.

Owns the slice geometry (:class:`PatientAxes`, :class:`SliceGeometry`: immutable values) and the slice
images; no GL and no state (the viewer's panes, :mod:`mrviewer.viewer.mpr_panes`, hold the cursor).

The slices come from :attr:`Volume.voxels` itself (never from the LOD atlas, which is for 3-D).
The planes are *patient* planes: each voxel axis is matched to the patient axis (LPS: +x left,
+y posterior, +z superior) its affine column points along (:func:`patient_axes`), so whatever
order and direction the voxels are stored in (any flip, any axis permutation), the same
patient gives the same image.

Display convention: radiological, as 3D Slicer's slice views (``vtkMRMLSliceNode``'s
``SetOrientationToAxial/Coronal/Sagittal``) and DICOM viewers show them:

=========  =====================  ==========================  ==============  ================
plane      seen from              image right                 image top       normal (INDEX)
=========  =====================  ==========================  ==============  ================
axial      the feet               patient's left (L)          anterior (A)    inferior → superior
coronal    the front              patient's left (L)          superior (S)    anterior → posterior
sagittal   the patient's left     posterior (P): A on the     superior (S)    right → left
                                  image's left
=========  =====================  ==========================  ==============  ================

``INDEX`` counts slices along the plane's normal in the direction of the growing LPS
coordinate (the last column), from 0 to ``n - 1``: axial 0 is the most inferior slice, coronal 0
the most anterior, sagittal 0 the patient's rightmost. For a volume stored in LPS order
(DICOM's usual), INDEX is the voxel index along that axis.

Display pixels are square: the slice is resampled by linear interpolation
(:func:`skimage.transform.resize`, order 1) to the finer of its two in-plane spacings, so
anisotropic voxels keep their physical aspect. Grey levels are window/level
(:class:`mrviewer.windowing.Window`, default :func:`mrviewer.windowing.default_window`) applied
to the interpolated values.

An oblique volume (affine columns not along the patient axes) is sliced along the voxel axes
nearest to the patient axes: the images are then the voxel planes, up to the angle that
:func:`oblique_note` reports, not exact patient planes (no resampling onto a patient grid).

The cursor (linked slices): a voxel index ``(i, j, k)`` (x, y, z order) or a patient point (LPS
mm) gives the three slice indices (:meth:`PatientAxes.indices`), and a position in a slice image
(:meth:`SliceGeometry.voxel_at`) gives the voxel, whose patient point is
:func:`point_of_voxel`.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .errors import InputError

#: The planes, each with its normal patient axis and the patient axis (and direction) that runs
#: down the image's rows (top to bottom) and along its columns (left to right); axes 0, 1, 2 =
#: LPS x, y, z, direction +1 = toward +L / +P / +S.
PLANES = {
    "axial": {"normal": 2, "rows": (1, +1), "cols": (0, +1)},      # top A -> bottom P, left R -> right L
    "coronal": {"normal": 1, "rows": (2, -1), "cols": (0, +1)},    # top S -> bottom I, left R -> right L
    "sagittal": {"normal": 0, "rows": (2, -1), "cols": (1, +1)},   # top S -> bottom I, left A -> right P
}
#: The patient direction letters of LPS axis k: (toward -, toward +).
LETTERS = (("R", "L"), ("A", "P"), ("I", "S"))
#: Largest angle (degrees) between a voxel axis and its patient axis that counts as aligned.
OBLIQUE_DEG = 0.1


@dataclass(frozen=True)
class PatientAxes:
    """Which voxel axis is each patient axis, and which way it runs.

    Attributes
    ----------
    voxel_axis : tuple of 3 ints
        For LPS x, y, z: the voxel axis (0 = i / x, 1 = j / y, 2 = k / z) along it.
    sign : tuple of 3 ints
        +1 where the voxel index grows toward +L / +P / +S, -1 where it grows the other way.
    dims : tuple of 3 ints
        Voxels along LPS x, y, z.
    spacing : tuple of 3 floats
        Voxel size (mm) along LPS x, y, z.
    oblique_deg : float
        The largest angle between a voxel axis and the patient axis it was matched to.
    """

    voxel_axis: tuple
    sign: tuple
    dims: tuple
    spacing: tuple
    oblique_deg: float

    def indices(self, ijk) -> dict:
        """The three slice indices (``{"axial": .., "coronal": .., "sagittal": ..}``) through voxel ``ijk``
        (x, y, z order; rounded to the nearest voxel and clipped into the volume)."""
        ijk = np.asarray(ijk, dtype=np.float64)
        out = {}
        for plane, spec in PLANES.items():
            p = spec["normal"]
            n = self.dims[p]
            i = int(np.clip(np.rint(ijk[self.voxel_axis[p]]), 0, n - 1))
            out[plane] = i if self.sign[p] > 0 else n - 1 - i
        return out

    def voxel(self, indices: dict) -> np.ndarray:
        """The voxel ``(i, j, k)`` (int, x, y, z order) where the three slices of ``indices`` cross."""
        ijk = np.zeros(3, dtype=np.int64)
        for plane, spec in PLANES.items():
            p = spec["normal"]
            k = int(indices[plane])
            ijk[self.voxel_axis[p]] = k if self.sign[p] > 0 else self.dims[p] - 1 - k
        return ijk

    def voxel_along(self, p: int, k: float) -> float:
        """Voxel index along the voxel axis of patient axis ``p`` at position ``k`` counted toward +p."""
        return k if self.sign[p] > 0 else self.dims[p] - 1 - k


def patient_axes(volume) -> PatientAxes:
    """Match the voxel axes to the patient axes from the affine's columns.

    The matching is the permutation that maximises the sum of ``|cos|`` between each voxel axis's
    direction (its affine column, normalised) and its patient axis: for an aligned volume every
    cosine is ±1; for an oblique one each voxel axis goes to its nearest patient axis, and two
    axes never share one (a 45-degree tie is broken by the permutation's order).
    """
    m = np.asarray(volume.affine, dtype=np.float64)[:3, :3]
    norms = np.linalg.norm(m, axis=0)
    if not np.all(norms > 0) or not np.all(np.isfinite(m)):
        raise InputError(f"{volume.source or 'volume'}: its affine has a zero or non-finite axis; "
                         "slices need a voxel-to-patient mapping of rank 3")
    d = m / norms                                   # d[p, a]: patient component p of voxel axis a
    best = max(itertools.permutations(range(3)), key=lambda perm: sum(abs(d[p, perm[p]]) for p in range(3)))
    sign = tuple(1 if d[p, best[p]] > 0 else -1 for p in range(3))
    dims_xyz = volume.shape_xyz
    cos = min(abs(d[p, best[p]]) for p in range(3))
    return PatientAxes(voxel_axis=tuple(int(a) for a in best), sign=sign,
                       dims=tuple(int(dims_xyz[a]) for a in best),
                       spacing=tuple(float(volume.spacing[a]) for a in best),
                       oblique_deg=float(np.degrees(np.arccos(min(1.0, cos)))))


def oblique_note(volume, axes: PatientAxes | None = None) -> str | None:
    """A one-line note for an oblique volume (None when its axes are within :data:`OBLIQUE_DEG`)."""
    axes = axes or patient_axes(volume)
    if axes.oblique_deg <= OBLIQUE_DEG:
        return None
    return (f"{volume.source or 'volume'} is oblique (a voxel axis is {axes.oblique_deg:.1f} deg from its patient "
            f"axis): the slices follow the nearest voxel axes ({volume.orientation_code()}), not exact patient planes")


@dataclass(frozen=True)
class SliceGeometry:
    """One plane's slice of a volume: its size, spacing and the mapping between image and voxels.

    Attributes
    ----------
    plane : str
        ``axial``, ``coronal`` or ``sagittal``.
    count : int
        Slices along the normal: INDEX runs from 0 to ``count - 1``.
    native_shape : (rows, cols)
        The slice in voxels, before resampling.
    pixel_mm : (row_mm, col_mm)
        Voxel size along the image's rows (vertical) and columns (horizontal).
    shape : (H, W)
        The displayed image: square pixels of ``min(pixel_mm)``.
    """

    plane: str
    axes: PatientAxes
    count: int
    native_shape: tuple
    pixel_mm: tuple
    shape: tuple

    @property
    def spec(self) -> dict:
        return PLANES[self.plane]

    def labels(self) -> dict:
        """The patient direction at each edge of the image: ``{"left": "R", "right": "L", "top": "A", ...}``."""
        (rp, rd), (cp, cd) = self.spec["rows"], self.spec["cols"]
        return {"left": LETTERS[cp][cd < 0], "right": LETTERS[cp][cd > 0],
                "top": LETTERS[rp][rd < 0], "bottom": LETTERS[rp][rd > 0]}

    def check_index(self, index) -> int:
        """``index`` as an int in ``[0, count - 1]``, else an InputError naming the range."""
        try:
            k = int(index)
            ok = k == index
        except (TypeError, ValueError, OverflowError):
            ok = False
        if not ok or not 0 <= k < self.count:
            raise InputError(f"{self.plane} slice {index!r}: give an integer index from 0 to {self.count - 1} "
                             f"({self.count} {self.plane} slices), 'center' or a percentage such as 50%")
        return k

    def voxel_at(self, index: int, u: float, v: float) -> np.ndarray:
        """The voxel coordinate (float, x, y, z order) under the image position ``(u, v)``.

        ``u``, ``v`` are fractions of the image's width and height from its top-left corner (0..1;
        pixel ``(col, row)`` of the ``shape`` image has its centre at ``((col + 0.5) / W, (row + 0.5) / H)``).
        The voxel centres sit at fractions ``(n + 0.5) / N`` of the native slice (corner-aligned,
        as :func:`skimage.transform.resize` maps them).
        """
        (rp, rd), (cp, cd) = self.spec["rows"], self.spec["cols"]
        n = self.spec["normal"]
        rows, cols = self.native_shape
        r = float(v) * rows - 0.5                  # position along the image's rows, in voxels
        c = float(u) * cols - 0.5
        ax = self.axes
        ijk = np.zeros(3)
        ijk[ax.voxel_axis[n]] = ax.voxel_along(n, index)
        ijk[ax.voxel_axis[rp]] = ax.voxel_along(rp, r if rd > 0 else rows - 1 - r)
        ijk[ax.voxel_axis[cp]] = ax.voxel_along(cp, c if cd > 0 else cols - 1 - c)
        return ijk

    def fraction_of(self, ijk) -> tuple[float, float]:
        """The image position ``(u, v)`` (fractions, see :meth:`voxel_at`) of voxel ``ijk``: the
        inverse of :meth:`voxel_at` in the plane."""
        (rp, rd), (cp, cd) = self.spec["rows"], self.spec["cols"]
        ijk = np.asarray(ijk, dtype=np.float64)
        rows, cols = self.native_shape
        ax = self.axes
        r = ax.voxel_along(rp, ijk[ax.voxel_axis[rp]])
        c = ax.voxel_along(cp, ijk[ax.voxel_axis[cp]])
        r = r if rd > 0 else rows - 1 - r
        c = c if cd > 0 else cols - 1 - c
        return (c + 0.5) / cols, (r + 0.5) / rows


def slice_geometry(volume, plane: str, axes: PatientAxes | None = None) -> SliceGeometry:
    """The :class:`SliceGeometry` of ``plane`` for ``volume``."""
    if plane not in PLANES:
        raise InputError(f"unknown slice plane '{plane}'; use axial, coronal or sagittal")
    axes = axes or patient_axes(volume)
    spec = PLANES[plane]
    rp, cp = spec["rows"][0], spec["cols"][0]
    rows, cols = axes.dims[rp], axes.dims[cp]
    row_mm, col_mm = axes.spacing[rp], axes.spacing[cp]
    px = min(row_mm, col_mm)
    shape = (max(1, int(round(rows * row_mm / px))), max(1, int(round(cols * col_mm / px))))
    return SliceGeometry(plane, axes, axes.dims[spec["normal"]], (rows, cols), (row_mm, col_mm), shape)


def parse_index(geometry: SliceGeometry, text) -> int:
    """INDEX of ``--slice PLANE:INDEX``: an integer, ``center`` (``count // 2``) or a percentage
    ``P%`` of the way along the normal (``round(P / 100 * (count - 1))``); out of range is an InputError."""
    t = str(text).strip().lower()
    if t in ("center", "centre", "middle"):
        return geometry.count // 2
    if t.endswith("%"):
        try:
            p = float(t[:-1])
        except ValueError:
            p = float("nan")
        if not 0.0 <= p <= 100.0:                  # NaN fails too
            raise InputError(f"{geometry.plane} slice '{text}': a percentage is from 0% to 100%")
        return int(round(p / 100.0 * (geometry.count - 1)))
    try:
        k = int(t)
    except ValueError:
        raise InputError(f"{geometry.plane} slice '{text}': give an integer index from 0 to {geometry.count - 1}, "
                         f"'center' or a percentage such as 50%") from None
    return geometry.check_index(k)


def native_slice(volume, geometry: SliceGeometry, index: int) -> np.ndarray:
    """The voxels of slice ``index`` as a (rows, cols) array in display orientation (no resampling; a
    view of an in-memory volume, one slice read of a lazy one)."""
    k = geometry.check_index(index)
    ax = geometry.axes
    spec = geometry.spec
    n, (rp, rd), (cp, cd) = spec["normal"], spec["rows"], spec["cols"]
    np_axis = [2 - ax.voxel_axis[p] for p in (n, rp, cp)]      # voxels are [z, y, x]
    sel = [slice(None)] * 3
    sel[np_axis[0]] = int(ax.voxel_along(n, k))
    arr = np.asarray(volume.voxels[tuple(sel)])                 # one slice read (a lazy volume: only it)
    if np_axis[1] > np_axis[2]:                                 # the remaining axes in (rows, cols) order
        arr = arr.T
    if ax.sign[rp] * rd < 0:
        arr = arr[::-1]
    if ax.sign[cp] * cd < 0:
        arr = arr[:, ::-1]
    return arr


def slice_values(volume, plane: str, index: int, axes: PatientAxes | None = None) -> np.ndarray:
    """Slice ``index`` of ``plane`` in the volume's unit, float32 (H, W) with square pixels.

    The one axis whose spacing is coarser is interpolated linearly (corner-aligned, edge values
    held) by :func:`skimage.transform.resize`; the other is the voxels as they are.
    """
    from skimage.transform import resize
    g = slice_geometry(volume, plane, axes)
    arr = np.asarray(native_slice(volume, g, index), dtype=np.float32)
    if arr.shape == g.shape:
        return np.ascontiguousarray(arr)
    return resize(arr, g.shape, order=1, mode="edge", anti_aliasing=False, preserve_range=True).astype(np.float32)


def slice_image(volume, plane: str, index: int, window=None, axes: PatientAxes | None = None) -> np.ndarray:
    """Slice ``index`` of ``plane`` as grey levels in [0, 1], float32 (H, W): :func:`slice_values`
    through ``window`` (a :class:`~mrviewer.windowing.Window`; default the volume's
    :func:`~mrviewer.windowing.default_window`)."""
    from .windowing import default_window
    window = window or default_window(volume)
    return window.apply(slice_values(volume, plane, index, axes))


def voxel_of_point(volume, point_lps) -> np.ndarray:
    """The voxel coordinate (float, x, y, z order) of a patient point (LPS mm): the inverse affine."""
    p = np.append(np.asarray(point_lps, dtype=np.float64), 1.0)
    return np.linalg.solve(np.asarray(volume.affine, dtype=np.float64), p)[:3]


def point_of_voxel(volume, ijk) -> np.ndarray:
    """The patient point (LPS mm) of voxel coordinate ``ijk`` (x, y, z order): the affine."""
    return (np.asarray(volume.affine, dtype=np.float64) @ np.append(np.asarray(ijk, dtype=np.float64), 1.0))[:3]


def indices_of_point(volume, point_lps, axes: PatientAxes | None = None) -> dict:
    """The three slice indices through the voxel nearest to a patient point (LPS mm)."""
    return (axes or patient_axes(volume)).indices(voxel_of_point(volume, point_lps))
