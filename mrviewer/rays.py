"""The pixel rays of an orbit camera through the volume box in texture space, shared by the reference ray
caster (:mod:`mrviewer.reference`) and the LOD's visibility march (:mod:`mrviewer.preprocess.lod.visibility`).

Owns the ray set-up both share (:func:`make_rays`, :func:`intersect_unit_box`); a leaf above
:mod:`mrviewer.camera`, no state.

One ray per pixel centre, NDC ``x = (i + 0.5) / W * 2 - 1`` (and ``y`` likewise from the bottom row), from the
near plane (NDC z = -1) toward the far plane (z = +1), with the camera matrices of :mod:`mrviewer.camera`; in
texture space a ray is ``p(t) = o_tex + t * d_tex``, ``t`` in millimetres along the normalized world (patient
mm) direction, ``d_tex`` that direction mapped by the inverse model matrix. The volume box is the texture-space
unit box [0, 1]^3 (:func:`intersect_unit_box`).
"""
from __future__ import annotations

import numpy as np

from .camera import Camera

__all__ = ["make_rays", "intersect_unit_box"]


def make_rays(model: np.ndarray, camera: Camera, width: int, height: int, grid=None):
    """Rays through the pixel centres, bottom row first: (o_tex, d_tex, d_world), each (H*W, 3).

    Row ``j`` of the result (index ``j * width + i``) is the pixel at column ``i``, row ``j``
    counted from the bottom of the image (GL's window convention). ``grid = (gw, gh)`` casts
    the rays through the centres of a ``gw x gh`` grid of cells over the same ``width x height``
    viewport instead (a coarse sampling of the same frustum: :mod:`mrviewer.preprocess.lod.visibility`).
    """
    view, proj, _ = camera.matrices(model, width, height)
    world_from_clip = np.linalg.inv(proj @ view)
    tex_from_world = np.linalg.inv(model)
    gw, gh = (width, height) if grid is None else (int(grid[0]), int(grid[1]))
    x = (np.arange(gw) + 0.5) / gw * 2.0 - 1.0
    y = (np.arange(gh) + 0.5) / gh * 2.0 - 1.0
    xx, yy = np.meshgrid(x, y)                      # (H, W), row 0 = bottom
    n = xx.size
    near = np.stack([xx.ravel(), yy.ravel(), -np.ones(n), np.ones(n)], axis=1) @ world_from_clip.T
    far = np.stack([xx.ravel(), yy.ravel(), np.ones(n), np.ones(n)], axis=1) @ world_from_clip.T
    o = near[:, :3] / near[:, 3:]
    d = far[:, :3] / far[:, 3:] - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o_tex = o @ tex_from_world[:3, :3].T + tex_from_world[:3, 3]
    d_tex = d @ tex_from_world[:3, :3].T
    return o_tex, d_tex, d


def intersect_unit_box(o: np.ndarray, d: np.ndarray):
    """Slab test of rays ``o + t d`` against [0, 1]^3: (t_near, t_far), t_near clamped to >= 0.

    A ray misses where ``t_near > t_far``. Axis-parallel components are handled exactly (the
    slab is then all of t or none of it).
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0 = (0.0 - o) * inv
        t1 = (1.0 - o) * inv
    tmin = np.minimum(t0, t1)
    tmax = np.maximum(t0, t1)
    par = d == 0.0                                  # parallel to a slab: inside it or never
    inside = (o >= 0.0) & (o <= 1.0)
    tmin = np.where(par, np.where(inside, -np.inf, np.inf), tmin)
    tmax = np.where(par, np.where(inside, np.inf, -np.inf), tmax)
    t_near = np.maximum(tmin.max(axis=1), 0.0)
    t_far = tmax.min(axis=1)
    return t_near, t_far
