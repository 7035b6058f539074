"""The crop box: a box in patient space (LPS mm) outside which nothing is rendered.

Owns :class:`CropBox` (an immutable value; the LOD state holds the one in use,
:class:`~mrviewer.preprocess.request.PreprocessRequest`'s ``crop``), its parsing and its block mask.

A :class:`CropBox` is an axis-aligned box in patient coordinates, ``lo <= r <= hi`` (LPS mm:
+x left, +y posterior, +z superior). It can be given in millimetres or as fractions of the
volume's patient bounding box (:meth:`CropBox.from_fractions`: 0 is the right, anterior and
inferior end of each axis, 1 the left, posterior and superior end), from the CLI as
``--crop`` (:func:`parse_crop`) or from Python.

What the crop does:

* **Per sample**: each ray is cut to the part inside both the volume's box and the crop box
  (two slab tests, ``glsl/crop.glsl`` and :func:`mrviewer.reference.render_reference`), so no
  sample outside the crop is taken, in every sampling and blend mode; blocks the box cuts are
  clipped exactly at its faces.
* **Per block**: blocks entirely outside the box (with a one-voxel margin, the reach of the
  trilinear filter and the gradient taps) are invisible to the LOD selection
  (:func:`block_mask`): they take no budget and no atlas space, and the ray skips them.

For an oblique volume the box stays axis-aligned in patient space; in texture space it is a
parallelepiped, whose bounding box is what :func:`block_mask` tests (conservative).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["CropBox", "parse_crop", "patient_bounds", "block_mask"]


def patient_bounds(model: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The patient-space (LPS mm) bounding box of the volume's box: (lo, hi), each (3,)."""
    corners = np.array([[i, j, k, 1.0] for i in (0, 1) for j in (0, 1) for k in (0, 1)]) @ np.asarray(model).T
    return corners[:, :3].min(axis=0), corners[:, :3].max(axis=0)


@dataclass(frozen=True)
class CropBox:
    """An axis-aligned box ``lo <= r <= hi`` in patient LPS millimetres."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self):
        lo = tuple(float(v) for v in self.lo)
        hi = tuple(float(v) for v in self.hi)
        if len(lo) != 3 or len(hi) != 3 or not all(math.isfinite(v) for v in lo + hi):
            raise ValueError("a crop box needs three finite lower and three finite upper bounds")
        if not all(h > l for l, h in zip(lo, hi)):
            raise ValueError(f"crop box: every upper bound must exceed its lower bound (lo {lo}, hi {hi})")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @classmethod
    def from_fractions(cls, model: np.ndarray, lo, hi) -> "CropBox":
        """The box from fractions (0..1) of the volume's patient bounding box per LPS axis."""
        blo, bhi = patient_bounds(model)
        f0, f1 = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        return cls(tuple(blo + f0 * (bhi - blo)), tuple(blo + f1 * (bhi - blo)))

    def crop_from_tex(self, model: np.ndarray) -> np.ndarray:
        """4x4 map from texture coordinates to the box's unit coordinates (inside: [0, 1]^3)."""
        lo, hi = np.array(self.lo), np.array(self.hi)
        m = np.eye(4)
        m[:3, :3] = np.diag(1.0 / (hi - lo))
        m[:3, 3] = -lo / (hi - lo)
        return m @ np.asarray(model, dtype=np.float64)

    def texture_bounds(self, model: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The texture-space bounding box (x, y, z) of the crop box's corners: (lo, hi)."""
        inv = np.linalg.inv(np.asarray(model, dtype=np.float64))
        c = np.array([[x, y, z, 1.0] for x in (self.lo[0], self.hi[0]) for y in (self.lo[1], self.hi[1])
                      for z in (self.lo[2], self.hi[2])]) @ inv.T
        return c[:, :3].min(axis=0), c[:, :3].max(axis=0)

    def describe(self) -> str:
        return ("crop L-R {:.1f}..{:.1f}, P-A {:.1f}..{:.1f}, S-I {:.1f}..{:.1f} mm"
                .format(self.lo[0], self.hi[0], self.lo[1], self.hi[1], self.lo[2], self.hi[2]))


def block_mask(crop: CropBox | None, model: np.ndarray, dims_xyz, block_size: int, grid) -> np.ndarray:
    """Blocks that meet the crop box, with a one-voxel margin: bool (nbz, nby, nbx); all True without a crop.

    Block ``(bx, by, bz)`` spans voxel coordinates ``[b bs, (b + 1) bs]`` per axis (texture
    coordinate times the dims); it is kept where that range, grown by one voxel, overlaps the
    crop box's texture-space bounding box.
    """
    grid = tuple(int(g) for g in grid)
    if crop is None:
        return np.ones(grid, dtype=bool)
    dims = np.asarray(dims_xyz, dtype=np.float64)
    tlo, thi = crop.texture_bounds(model)
    vlo, vhi = tlo * dims - 1.0, thi * dims + 1.0                 # voxel coordinates, one-voxel margin
    keep = []
    for axis, n in zip(range(3), grid[::-1]):                     # x, y, z against nbx, nby, nbz
        b = np.arange(n)
        keep.append((b * block_size < vhi[axis]) & ((b + 1) * block_size > vlo[axis]))
    kx, ky, kz = keep
    return kz[:, None, None] & ky[None, :, None] & kx[None, None, :]


def parse_crop(text: str, model: np.ndarray) -> CropBox:
    """``--crop``: ``X0:X1,Y0:Y1,Z0:Z1`` as fractions of the patient bounding box (LPS axes: 0 = the
    right, anterior, inferior end), or the same in millimetres with a trailing ``mm``
    (``--crop=-120:120,-90:60,-300:0mm``)."""
    t = text.strip().lower().replace(" ", "")
    mm = t.endswith("mm")
    body = t[:-2] if mm else t
    how = ("give X0:X1,Y0:Y1,Z0:Z1 in fractions 0..1 of the volume's L-R, A-P, I-S extent "
           "(e.g. --crop 0:1,0.2:1,0:0.8) or in LPS mm with a trailing mm (e.g. --crop=-120:120,-90:60,-300:0mm)")
    try:
        pairs = [tuple(float(v) for v in part.split(":")) for part in body.split(",")]
        if len(pairs) != 3 or any(len(p) != 2 for p in pairs):
            raise ValueError
        lo, hi = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError
    except ValueError:
        raise InputError(f"--crop '{text}': {how}") from None
    if np.any(hi <= lo):
        raise InputError(f"--crop '{text}': each range needs its end above its start; {how}")
    if not mm and (np.any(lo < 0) or np.any(hi > 1)):
        raise InputError(f"--crop '{text}': fractions must lie in 0..1 (for millimetres end with mm); {how}")
    box = CropBox(tuple(lo), tuple(hi)) if mm else CropBox.from_fractions(model, lo, hi)
    blo, bhi = patient_bounds(model)
    if np.any(np.array(box.hi) <= blo) or np.any(np.array(box.lo) >= bhi):
        raise InputError(f"--crop '{text}': the box misses the volume (its LPS bounds are "
                         f"{np.round(blo, 1).tolist()} .. {np.round(bhi, 1).tolist()} mm)")
    return box
