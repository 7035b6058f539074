"""A small, independent numpy ray caster: the ground truth for the GL ``full`` mode.

Owns the reference render (:func:`render_reference`) and the per-block contributions the LOD benchmarks
compare with; test ground truth, so nothing in reading or preprocess imports it.

No GL, no textures, no lookup table: everything in float64 from the definitions.

* Camera and geometry from :mod:`mrviewer.camera` (``model_matrix``, ``Camera.matrices``), the rays
  from :mod:`mrviewer.rays`: one ray per pixel centre, NDC ``x = (i + 0.5) / W * 2 - 1`` (and ``y``
  likewise from the bottom row), from the near plane (NDC z = -1) toward the far plane (z = +1).
  The ray parameter ``t`` is in millimetres along the normalized world (patient mm) ray; in texture space the ray is
  ``p(t) = o_tex + t * d_tex`` with ``d_tex`` the world direction mapped by the inverse model
  matrix (so anisotropic spacing is in ``d_tex``, not in ``t``).
* Ray-box intersection with the texture-space unit box (slab test, ``t_near`` clamped to 0:
  :func:`mrviewer.rays.intersect_unit_box`).
* Samples on the lattice ``t = t_near + k * dt``, ``k = 0, 1, ...`` while ``t <= t_far``,
  ``dt = step * min(spacing)`` mm.
* Value at ``p``: trilinear interpolation of the voxels at the continuous voxel coordinate
  ``v = clamp(p * dims, 0.5, dims - 0.5)`` (voxel centres at ``i + 0.5``), written out here
  (8 gathers and lerps), in the volume's unit (HU for CT).
* Colour and opacity from :meth:`TransferFunction.evaluate` (the exact piecewise-linear TF;
  ``tf_source="lut"`` instead interpolates the same 4096-texel table as the GL side, linearly
  between texel centres with edge clamping, for measuring how much the table contributes).
* Opacity per ``tf.unit_distance_mm``, corrected per step by eq. 3.1:
  ``a = 1 - (1 - a) ** (dt / unit_distance_mm)``.
* Front-to-back compositing ``C += (1 - A) a c``, ``A += (1 - A) a`` (eq. 2.5-2.6), early ray
  termination when ``A >= max_alpha`` (tested before each sample), then over the background:
  ``rgb + (1 - A) * bg.rgb * bg.a``, alpha ``A + (1 - A) * bg.a``.
* Optional shading (``shading=True``): central differences of the interpolated normalized value
  one voxel apart along each texture axis, Blinn-Phong with a headlight as ``glsl/shading.glsl``.

All rays march in lockstep over ``k`` (a Python loop over steps, vectorized over the rays that
are still active). Meant for tiny volumes and viewports (tests), not for speed.
"""
from __future__ import annotations

import numpy as np

from .modes import Blend, ProjectionColors
from .camera import Camera, model_matrix
from .render.raycast import RenderSettings
from .render.volume_object import LUT_SIZE
from .rays import intersect_unit_box, make_rays

#: The reference's default settings: the GL's, unshaded.
REFERENCE_SETTINGS = RenderSettings(shading=False)

__all__ = ["render_reference", "trilinear", "block_contributions"]

#: Gradients weaker than this (normalized value per mm) are unlit (as glsl/shading.glsl).
GRADIENT_FLOOR = 1e-4


def trilinear(voxels_zyx: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Trilinear value of ``voxels_zyx`` ([z, y, x]) at texture coordinates ``p`` (N, 3: x, y, z).

    The continuous voxel coordinate ``v = p * dims`` is clamped to [0.5, dims - 0.5] (voxel
    centres at ``i + 0.5``, clamp to edge), then interpolated between the 8 nearest centres.
    """
    vox = voxels_zyx
    dims = np.array(vox.shape[::-1], dtype=np.float64)           # (nx, ny, nz)
    v = np.clip(p * dims, 0.5, dims - 0.5) - 0.5                # index space, centres at integers
    i0 = np.floor(v).astype(np.int64)
    i0 = np.minimum(i0, np.maximum(dims.astype(np.int64) - 2, 0))
    w = v - i0                                                   # in [0, 1]
    i1 = np.minimum(i0 + 1, dims.astype(np.int64) - 1)
    x0, y0, z0 = i0.T
    x1, y1, z1 = i1.T
    wx, wy, wz = w.T

    def g(z, y, x):
        return vox[z, y, x].astype(np.float64)

    c00 = g(z0, y0, x0) * (1 - wx) + g(z0, y0, x1) * wx
    c10 = g(z0, y1, x0) * (1 - wx) + g(z0, y1, x1) * wx
    c01 = g(z1, y0, x0) * (1 - wx) + g(z1, y0, x1) * wx
    c11 = g(z1, y1, x0) * (1 - wx) + g(z1, y1, x1) * wx
    c0 = c00 * (1 - wy) + c10 * wy
    c1 = c01 * (1 - wy) + c11 * wy
    return c0 * (1 - wz) + c1 * wz


def _lut_lookup(table: np.ndarray, u: np.ndarray) -> np.ndarray:
    """GL_LINEAR + CLAMP_TO_EDGE lookup of a 1-D table at normalized coordinates ``u``."""
    size = table.shape[0]
    s = np.clip(u * size - 0.5, 0.0, size - 1.0)
    i0 = np.minimum(np.floor(s).astype(np.int64), size - 2) if size > 1 else np.zeros(s.shape, np.int64)
    f = (s - i0)[:, None]
    i1 = np.minimum(i0 + 1, size - 1)
    return table[i0].astype(np.float64) * (1 - f) + table[i1].astype(np.float64) * f


def _rays(volume, tf, camera: Camera, width: int, height: int, step: float):
    """The viewport's rays for ``volume`` and the step: (model, o_tex, d_tex, d_world, dt mm,
    the opacity exponent dt / unit distance of eq. 3.1)."""
    model = model_matrix(volume.shape_xyz, volume.affine)
    o_tex, d_tex, d_world = make_rays(model, camera, width, height)
    dt = float(step) * float(min(volume.spacing))
    if dt <= 0:
        raise ValueError("step must be > 0")
    return model, o_tex, d_tex, d_world, dt, dt / float(tf.unit_distance_mm)


def _march(o_tex, d_tex, dt: float, alpha: np.ndarray, max_alpha: float, k: np.ndarray | None = None,
           jitter: np.ndarray | None = None, interval=None):
    """Front-to-back lattice samples ``t = t_near + (k + j) dt`` inside the unit box: yields (ray ids,
    points (n, 3)) per step, for the rays still inside and below ``max_alpha`` (early ray
    termination). ``alpha`` is the caller's accumulated opacity, updated between steps.

    ``jitter``: each ray's lattice offset ``j`` in [0, 1) (:func:`mrviewer.jitter.pixel_jitter`;
    default 0). ``interval``: the rays' ``(t_near, t_far)`` instead of the unit box's (the crop).

    ``k``: the caller's per-ray lattice index (float array, one per ray, usually zeros) instead of
    one count for all rays: the yielded rays' entries are advanced by one after each step, and the
    caller may advance them further between steps (empty-space skipping, benchmarks/ii_paths.py)."""
    t_near, t_far = intersect_unit_box(o_tex, d_tex) if interval is None else interval
    if jitter is not None:
        t_near = t_near + np.asarray(jitter, dtype=np.float64).ravel() * dt
    active = np.flatnonzero(t_near <= t_far)
    step = 0
    while active.size:
        t = t_near[active] + (step if k is None else k[active]) * dt
        keep = (t <= t_far[active]) & (alpha[active] < max_alpha)
        active, t = active[keep], t[keep]
        if not active.size:
            return
        yield active, o_tex[active] + t[:, None] * d_tex[active]
        if k is None:
            step += 1
        else:
            k[active] += 1


def render_reference(volume, tf, camera: Camera | None = None, size=(512, 512), settings: RenderSettings | None = None,
                     *, tf_source: str = "exact", return_steps: bool = False, projection=None, crop=None):
    """Ray cast ``volume`` with ``tf`` like the GL ``full`` mode; (H, W, 4) float32 RGBA, top row first.

    Parameters
    ----------
    volume : Volume
    tf : TransferFunction
    camera : Camera (default ``Camera()``)
    size : (W, H) in pixels
    settings : RenderSettings
        What the GL render would be given (:class:`mrviewer.render.raycast.RenderSettings`; default
        :data:`REFERENCE_SETTINGS`, unshaded): ``step`` in voxels of the smallest spacing
        (``dt = step * min(spacing)`` mm), ``background``, ``max_alpha`` (early ray termination),
        ``shading`` (Blinn-Phong headlight as glsl/shading.glsl, only where ``tf.shade``) and
        ``jitter`` (each ray's lattice offset by its pixel's :func:`mrviewer.jitter.pixel_jitter`, as
        the GL does by default; False: every lattice starts at ``t_near``). ``mode`` and
        ``skip_empty`` do not apply: the reference is ``full`` without skipping.
    tf_source : "exact" | "lut"
        ``exact``: ``tf.evaluate`` on the interpolated value (default); ``lut``: the baked
        ``tf.lut(vmin, vmax, LUT_SIZE)`` (the GL's table) with linear interpolation between texel centres.
    return_steps : bool
        Also return the number of lattice samples each ray took, (H, W) int.
    projection : mrviewer.projection.Projection, optional
        The blend mode (default compositing). MIP / MinIP / average: the largest / smallest /
        mean interpolated value of the ray's samples (normalized over the value range), shown
        through the window (``clip((x - lo) / (hi - lo))``, grey) or as the TF's colour at ``x``
        (``colors="tf"``), opaque where the ray meets the (cropped) box. The window must be set.
    crop : mrviewer.crop.CropBox, optional
        Only the part of each ray inside this patient-space box is sampled.
    """
    camera = camera or Camera()
    settings = settings or REFERENCE_SETTINGS
    step, background, max_alpha = settings.step, settings.background, settings.max_alpha
    shading, jitter, lut_size = settings.shading, settings.jitter, LUT_SIZE
    w, h = int(size[0]), int(size[1])
    if tf_source not in ("exact", "lut"):
        raise ValueError("tf_source must be 'exact' or 'lut'")
    vox = np.asarray(volume.voxels)
    dims = volume.shape_xyz
    model, o_tex, d_tex, d_world, dt, exponent = _rays(volume, tf, camera, w, h, step)
    vmin, vmax = volume.value_range
    span = max(vmax - vmin, 1e-30)
    table = tf.lut(vmin, vmax, lut_size) if tf_source == "lut" else None
    do_shade = bool(shading and tf.shade)
    texel = 1.0 / np.array(dims, dtype=np.float64)
    normal_matrix = np.linalg.inv(model[:3, :3]).T
    material = (tf.ambient, tf.diffuse, tf.specular, tf.specular_power)

    def value_u(p):
        return (trilinear(vox, p) - vmin) / span

    n = o_tex.shape[0]
    rgb = np.zeros((n, 3))
    alpha = np.zeros(n)
    steps = np.zeros(n, dtype=np.int64)
    interval = ray_interval(o_tex, d_tex, model, crop)
    offsets = None
    if jitter:
        from .jitter import pixel_jitter
        offsets = pixel_jitter(w, h)
    if projection is not None and projection.is_projection:
        out = _project(vox, o_tex, d_tex, dt, interval, offsets, projection, tf, (vmin, span), steps)
        return _finish(out, alpha, background, h, w, steps, return_steps, opaque=True)
    for active, p in _march(o_tex, d_tex, dt, alpha, max_alpha, jitter=offsets, interval=interval):
        steps[active] += 1
        value = trilinear(vox, p)
        if table is None:
            c = tf.evaluate(value).astype(np.float64)
        else:
            c = _lut_lookup(table, (value - vmin) / span)
        a = np.clip(c[:, 3], 0.0, 1.0)
        a = 1.0 - np.power(1.0 - a, exponent)                    # eq. 3.1
        col = c[:, :3]
        if do_shade:
            col = _shade(col, p, d_world[active], value_u, texel, normal_matrix, material)
        one_minus = 1.0 - alpha[active]
        rgb[active] += (one_minus * a)[:, None] * col
        alpha[active] += one_minus * a

    return _finish(rgb, alpha, background, h, w, steps, return_steps)


def ray_interval(o_tex, d_tex, model, crop=None):
    """Each ray's ``(t_near, t_far)`` inside the unit box and, given one, the crop box (as glsl/crop.glsl)."""
    t_near, t_far = intersect_unit_box(o_tex, d_tex)
    if crop is None:
        return t_near, t_far
    m = crop.crop_from_tex(model)
    c_near, c_far = intersect_unit_box(o_tex @ m[:3, :3].T + m[:3, 3], d_tex @ m[:3, :3].T)
    return np.maximum(t_near, c_near), np.minimum(t_far, c_far)


def _project(vox, o_tex, d_tex, dt, interval, offsets, projection, tf, norm, steps):
    """A projection's (n, 4) RGBA per ray (``render_reference``): extremum or mean of the samples' values."""
    vmin, span = norm
    blend = projection.blend
    n = o_tex.shape[0]
    hit = interval[0] <= interval[1]
    ext = np.full(n, np.inf if blend is Blend.MINIP else -np.inf)
    total = np.zeros(n)
    never = np.zeros(n)                               # a projection has no opacity: no early termination
    for active, p in _march(o_tex, d_tex, dt, never, 2.0, jitter=offsets, interval=interval):
        steps[active] += 1
        u = (trilinear(vox, p) - vmin) / span
        if blend is Blend.MIP:
            ext[active] = np.maximum(ext[active], u)
        elif blend is Blend.MINIP:
            ext[active] = np.minimum(ext[active], u)
        else:
            total[active] += u
    hit = hit & (steps > 0)                           # rays with lattice points inside the box
    x = total / np.maximum(steps, 1) if blend is Blend.AVERAGE else np.clip(ext, -1e30, 1e30)
    win = projection.window
    if projection.colors is ProjectionColors.TF:
        rgb = tf.evaluate(vmin + x * span)[:, :3].astype(np.float64)
    else:
        lo, hi = (win.lo - vmin) / span, (win.hi - vmin) / span
        rgb = np.repeat(np.clip((x - lo) / max(hi - lo, 1e-30), 0.0, 1.0)[:, None], 3, axis=1)
    return np.where(hit[:, None], np.concatenate([rgb, np.ones((n, 1))], axis=1), 0.0)


def _finish(rgb, alpha, background, h, w, steps, return_steps, opaque=False):
    """Composite over the background; the (H, W, 4) float32 image, top row first (and the steps)."""
    bg = np.asarray(background, dtype=np.float64)
    if opaque:                                        # rgb holds the projection's RGBA
        rgb, alpha = rgb[:, :3], rgb[:, 3]
    out = np.empty((rgb.shape[0], 4))
    out[:, :3] = rgb + (1.0 - alpha)[:, None] * bg[:3] * bg[3]
    out[:, 3] = alpha + (1.0 - alpha) * bg[3]
    img = np.ascontiguousarray(out.reshape(h, w, 4)[::-1].astype(np.float32))
    if return_steps:
        return img, np.ascontiguousarray(steps.reshape(h, w)[::-1])
    return img


def _shade(color, p, view_dir, value_u, texel, normal_matrix, material):
    """Blinn-Phong headlight, two-sided, as glsl/shading.glsl (gradient of the normalized value)."""
    g = np.empty_like(p)
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = texel[axis]
        g[:, axis] = (value_u(p + e) - value_u(p - e)) / (2.0 * texel[axis])
    g = g @ normal_matrix.T
    ln = np.linalg.norm(g, axis=1)
    amb, dif, spe, power = material
    unlit = color * (amb + dif)
    with np.errstate(invalid="ignore", divide="ignore"):
        nrm = g / ln[:, None]
    ndl = np.abs(np.sum(nrm * -view_dir, axis=1))
    spec = np.power(ndl, power)
    lit = color * (amb + dif * ndl)[:, None] + (spe * spec)[:, None]
    m = np.clip(ln / GRADIENT_FLOOR - 1.0, 0.0, 1.0)[:, None]
    out = np.clip(unlit + (lit - unlit) * m, 0.0, 1.0)
    return np.where((ln < GRADIENT_FLOOR)[:, None], unlit, out)


def block_contributions(volume, tf, camera: Camera | None = None, size=(64, 64), step: float = 0.5,
                        block_size: int = 16, max_alpha: float = 0.99, jitter: bool = True):
    """Per-block compositing weight of the reference ray caster: (contribution, t_max), each (n_blocks,).

    The same rays, sample lattice, trilinear values, exact TF, eq. 3.1 opacity correction and
    early ray termination as :func:`render_reference` (without shading or background). Every
    sample ``s`` lies in the block ``floor(p * dims / block_size)`` (order
    ``b = (bz * nby + by) * nbx + bx``, as :mod:`mrviewer.preprocess.blocking`) and adds to it

    * ``contribution[b] += T_s * a_s``: the sample's compositing weight ``(1 - A) a`` (eq. 2.5-2.6),
      the share of the pixel's colour that the sample gives; summed over all rays, so a block's
      value is its contribution to the image (in pixel units);
    * ``t_max[b] = max(t_max[b], T_s)``: the largest transmittance ``T_s = 1 - A`` (before the
      sample) with which any ray reaches the block; 0 where no sample of any ray falls in it.

    The ground truth for the view-dependent block weights of :mod:`mrviewer.preprocess.lod.visibility`
    (Crassin et al. 2009, GigaVoxels, and Hadwiger et al. 2012 measure block use the same way: by
    what the rays actually reach).

    Parameters
    ----------
    volume : Volume
    tf : TransferFunction
    camera : Camera (default ``Camera()``)
    size : (W, H) rays, one per pixel centre of a W x H viewport
    step : float
        Step length in voxels of the smallest spacing.
    block_size : int
        Block edge in voxels (16).
    max_alpha : float
        Early ray termination threshold (the renderer's 0.99; 1.0 to follow every ray to the end).
    jitter : bool
        The renderer's per-pixel lattice offset (:func:`mrviewer.jitter.pixel_jitter`), as
        :func:`render_reference`.

    Returns
    -------
    contribution, t_max : ndarray (n_blocks,) float64
    """
    camera = camera or Camera()
    w, h = int(size[0]), int(size[1])
    vox = np.asarray(volume.voxels)
    dims = volume.shape_xyz
    bs = int(block_size)
    grid_xyz = np.array([-(-int(n) // bs) for n in dims], dtype=np.int64)      # (nbx, nby, nbz)
    n_blocks = int(np.prod(grid_xyz))
    _, o_tex, d_tex, _, dt, exponent = _rays(volume, tf, camera, w, h, step)
    dims_f = np.array(dims, dtype=np.float64)

    contribution = np.zeros(n_blocks)
    t_max = np.zeros(n_blocks)
    alpha = np.zeros(o_tex.shape[0])
    offsets = None
    if jitter:
        from .jitter import pixel_jitter
        offsets = pixel_jitter(w, h)
    for active, p in _march(o_tex, d_tex, dt, alpha, max_alpha, jitter=offsets):
        a = np.clip(tf.opacity_at(trilinear(vox, p)), 0.0, 1.0)
        a = 1.0 - np.power(1.0 - a, exponent)                    # eq. 3.1
        bxyz = np.clip(np.floor(p * dims_f / bs).astype(np.int64), 0, grid_xyz - 1)
        b = (bxyz[:, 2] * grid_xyz[1] + bxyz[:, 1]) * grid_xyz[0] + bxyz[:, 0]
        trans = 1.0 - alpha[active]
        np.add.at(contribution, b, trans * a)
        np.maximum.at(t_max, b, trans)
        alpha[active] += trans * a
    return contribution, t_max
