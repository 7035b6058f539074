"""Visibility from the camera: the weight ``W[b]`` of each block in the view-weighted LOD.

Owns W[b] (:func:`block_weights`, :func:`floor_weights`) and the cells' extinction; the pixel rays are
:mod:`mrviewer.rays`'. No state.

The picture is made of what the rays reach (DESIGN.md, "Beyond the thesis"): a block behind opaque
skin or bone contributes nothing to the image whatever its distortion. The view-weighted LOD
minimises ``sum_b W[b] D[b, l_b]`` under the budget, with ``D`` the TF distortion of
:mod:`mrviewer.preprocess.lod.distortion` and

    ``W[b] = T_b^2``,

``T_b`` the transmittance under the TF from the camera to the block: to first order a change
``dq`` of the premultiplied RGBA of a sample changes the pixel by ``T dq``, so a squared error
``|dq|^2`` shows as ``T^2 |dq|^2``.

How ``T_b`` is measured (:func:`block_weights`): a coarse grid of the renderer's own rays (the
pixel-centre rays of :func:`mrviewer.rays.make_rays` for the real viewport's camera matrices,
only fewer of them: 96 on the longer side by default) is marched through a coarse copy of the
volume -- the cells of pyramid level ``level`` (default 3: 2^3 cells per 16^3 block, 8 voxels on a
side), each with an extinction ``sigma`` per mm (a step of ``dt`` mm has opacity
``1 - exp(-sigma dt)``; for one value ``sigma = -ln(1 - alpha) / unit_distance_mm``, thesis eq.
3.1). The LOD strategies give each cell the extinction of its voxels' mean transmittance
(:func:`cell_extinction`, from the cached cell histograms); without it the level's mean values
are used (:func:`block_extinction`), which lose thin bone. Each ray accumulates its optical
depth front to back; each block gets the largest ``T^2`` with which any ray *enters* it (the
transmittance is non-increasing along a ray, so the first sample of a ray in a block is that ray's
largest). Rays stop when ``T^2`` falls below :data:`T2_MIN`; blocks no ray reaches get 0 (outside the
view or hidden); the allocation adds a floor (:func:`floor_weights`).

Why the largest entry ``T^2`` and not a sum of compositing weights ``T alpha``: the distortion
``D`` already carries the block's own opacity (it is measured on premultiplied RGBA), so the
weight must say only how well the block is *seen*, not how much it shows; a sum over rays would
also scale with the block's projected area, which ``D`` (a sum over the block's voxels) already
has. ``block_weights(..., reduce="sum")`` gives the area- and opacity-weighted alternative
``sum T^2 alpha`` (normalised to [0, 1]) for comparison. Measured against the reference ray
caster's per-block contribution (:func:`mrviewer.reference.block_contributions`; 512^3 phantom and
the two real CTs, bone and skin): ``max`` ranks the blocks' contributions better than ``sum``
(Spearman 0.51-0.92 against 0.33-0.84) besides ranking their transmittance (0.71-0.96 against
about 0), because ``sum`` of a coarse ray grid is dominated by how many of its few rays happen to
cross the block.

This is the CPU, view-at-a-time form of ray-guided visibility: GigaVoxels (Crassin et al. 2009)
and Hadwiger et al. (2012) record, per brick, what the rays of the last frame touched; here a
coarse ray grid answers the same question before the frame.

References
----------
.. [1] C. Crassin, F. Neyret, S. Lefebvre, E. Eisemann, "GigaVoxels: ray-guided streaming for
       efficient and detailed voxel rendering", I3D 2009.
.. [2] M. Hadwiger, J. Beyer, W.-K. Jeong, H. Pfister, "Interactive volume exploration of petascale
       microscopy data streams using a visualization-driven virtual memory approach", IEEE TVCG
       18(12), 2012.
.. [3] P. Ljung, C. Lundstrom, A. Ynnerman, K. Museth, "Transfer function based adaptive
       decompression for volume rendering of large medical data sets", IEEE VolVis 2004.
.. [4] S. Towfeek, "Multiresolution volume rendering", Linkoping University, 2007 (eq. 3.1).
"""
from __future__ import annotations

import numpy as np

from ..blocking import BlockPyramid
from ..row_reads import read_rows, row_entries, row_ranges
from ...camera import Camera
from ...rays import intersect_unit_box, make_rays

__all__ = ["block_extinction", "cell_extinction", "coarse_rays", "block_weights", "floor_weights", "spacing_of"]

#: Opacity is clamped below this before ``-ln(1 - alpha)`` (alpha = 1 would be infinite extinction).
ALPHA_MAX = 1.0 - 1e-9


def spacing_of(model: np.ndarray, pyramid: BlockPyramid) -> np.ndarray:
    """Voxel size (sx, sy, sz) in mm from a model matrix (texture -> world) and the volume's shape."""
    dims = np.array(pyramid.shape[::-1], dtype=np.float64)          # (nx, ny, nz)
    return np.linalg.norm(np.asarray(model, dtype=np.float64)[:3, :3], axis=0) / dims


def block_extinction(pyramid: BlockPyramid, tf, level: int = 3) -> np.ndarray:
    """Extinction per mm of every sample of pyramid level ``level``: (n_blocks, s, s, s) float32.

    ``sigma = -ln(1 - alpha(v)) / tf.unit_distance_mm`` with ``alpha`` the TF opacity (per
    ``unit_distance_mm``) of the level's value ``v`` (a 2^level-voxel mean), clamped to
    ``ALPHA_MAX``. A path of ``L`` mm through the sample has opacity ``1 - exp(-sigma L)``, which is
    eq. 3.1 for any step length. Integer data go through an exact table over the value range.

    Parameters
    ----------
    pyramid : BlockPyramid
    tf : TransferFunction
    level : int
        1 .. ``pyramid.n_levels - 1`` (level 0 is not stored in the pyramid).

    The level's samples (numpy, or an array on disk read by slicing) are read in ranges of blocks
    of at most :data:`mrviewer.preprocess.row_reads.MAX_READ_ENTRIES` samples.
    """
    if level not in pyramid.levels:
        raise ValueError(f"level must be one of {sorted(pyramid.levels)} (stored pyramid levels)")
    vals = pyramid.levels[level]
    ranges = row_ranges(vals.shape[0], row_entries(vals))          # bounded reads (row_reads)
    table, lo = None, 0
    if np.issubdtype(vals.dtype, np.integer) and ranges:
        ext = [(int(v.min()), int(v.max())) for v in (read_rows(vals, r0, r1) for r0, r1 in ranges)]
        lo, hi = min(e[0] for e in ext), max(e[1] for e in ext)
        if hi - lo <= 1 << 20:
            table = extinction_of(tf, np.arange(lo, hi + 1)).astype(np.float32)
    out = np.empty(vals.shape, dtype=np.float32)
    for r0, r1 in ranges:
        v = read_rows(vals, r0, r1)
        out[r0:r1] = table[np.subtract(v, lo, dtype=np.int32)] if table is not None else extinction_of(tf, v)
    return out


def extinction_of(tf, values) -> np.ndarray:
    """``sigma(v) = -ln(1 - alpha(v)) / tf.unit_distance_mm`` (alpha clamped to :data:`ALPHA_MAX`), float64."""
    a = np.clip(tf.opacity_at(np.asarray(values, dtype=np.float64)), 0.0, ALPHA_MAX)
    return -np.log1p(-a) / float(tf.unit_distance_mm)


def cell_extinction(stats, tf, length_mm: float) -> np.ndarray:
    """The extinction of each cell from the transmittance of its level-0 voxels, (n_blocks, s, s, s) float32.

    ``sigma_cell = -ln(mean_v exp(-sigma(v) L)) / L`` with ``L = length_mm`` (the cell's edge,
    ``2^c`` times the smallest spacing): a cell passes the rays in the proportion its voxels
    would, each taken as a column of ``L`` mm. ``stats`` are the pyramid's
    :class:`~mrviewer.preprocess.lod.statistics.DistortionStats`; their cells are the samples of pyramid level
    ``stats.cell_level``, so the result replaces :func:`block_extinction` at that level
    (``block_weights(..., level=stats.cell_level, extinction=...)``).

    Why not :func:`block_extinction` (``sigma`` of the cell's *mean value*): a rib of 2 voxels in
    a cell of 8 averages to soft tissue and lets every ray through. Why not the mean of ``sigma``
    (exact for a plate across the cell's face): it closes the gaps between ribs and bone
    trabeculae, which let the rays through. Measured over both real CTs and the 256^3 phantom
    (docs/benchmarks.md, "Level of detail"): this form is never the worst of the three and the
    best on the phantom.

    Cost per TF: the bins' mean transmittance (:func:`mrviewer.preprocess.lod.statistics.bin_average`) and one
    segmented sum over the stored (cell, bin) pairs (a few ms for a 512 x 512 x 160 CT).
    """
    from .statistics import bin_average, cell_mean
    length = float(length_mm)
    if not length > 0:
        raise ValueError("length_mm must be > 0")
    t = bin_average(stats, lambda x: np.exp(-extinction_of(tf, x) * length)[:, None])[:, 0]
    mean_t = np.maximum(cell_mean(stats, t), 1e-30)
    return (-np.log(mean_t) / length).astype(np.float32)


def coarse_rays(model: np.ndarray, camera: Camera, size, rays=64):
    """A coarse grid of the viewport's rays: (o_tex, d_tex, d_world), each (n, 3), bottom row first.

    The camera matrices are those of the real ``size = (W, H)`` viewport (so the frustum and its
    aspect are the renderer's); the rays go through the centres of a ``gw x gh`` grid of cells
    covering the viewport, exactly as :func:`mrviewer.rays.make_rays` (which this equals when
    ``(gw, gh) = (W, H)``). ``rays`` is ``(gw, gh)``, or an int for the longer side (the shorter
    side in proportion).
    """
    w, h = int(size[0]), int(size[1])
    if np.ndim(rays) == 0:
        r = int(rays)
        gw, gh = (r, max(1, round(r * h / w))) if w >= h else (max(1, round(r * w / h)), r)
    else:
        gw, gh = int(rays[0]), int(rays[1])
    if gw < 1 or gh < 1:
        raise ValueError("rays must be >= 1 per side")
    return make_rays(model, camera, w, h, grid=(gw, gh))


#: Steps the visibility march takes per vectorized batch (:func:`block_weights`).
MARCH_BATCH = 32
#: A ray stops once ``T^2 < T2_MIN`` (the blocks behind it keep 0 unless another ray sees them).
T2_MIN = 1e-6


def block_weights(pyramid: BlockPyramid, tf, camera: Camera, model: np.ndarray, size=(512, 512), *,
                  rays=96, level: int = 3, step: float = 1.0,
                  reduce: str = "max", extinction: np.ndarray | None = None) -> np.ndarray:
    """View-dependent block weights ``W = T^2`` in [0, 1], (n_blocks,) float64.

    Parameters
    ----------
    pyramid : BlockPyramid
    tf : TransferFunction
        Opacity per ``tf.unit_distance_mm``.
    camera : Camera
    model : ndarray (4, 4)
        Texture -> world (:func:`mrviewer.camera.model_matrix` of the volume's dims and affine).
    size : (W, H)
        The viewport in pixels (its aspect shapes the frustum).
    rays : int or (gw, gh)
        The coarse ray grid (:func:`coarse_rays`); 96 on the longer side by default: fewer rays
        leave blocks between them unseen, and 96 keeps nearly all of the reference's image
        contribution in blocks with W >= 0.1 within the 20 ms target on 512^3 (measured by
        ``benchmarks.lod_visibility_bench``; figures in docs/benchmarks.md, "Level of detail").
    level : int
        Pyramid level whose samples give the opacity (default 3: cells of 8 voxels). Level 2
        (4 voxels) agrees a little better with the reference but costs about twice as much, over
        the 20 ms target on the 512^3 phantom (the same benchmark).
    step : float
        Ray step in cells of the smallest spacing (``dt = step * 2^level * min(spacing)`` mm);
        each sample's opacity is corrected to ``dt`` (eq. 3.1).
    reduce : "max" | "sum"
        ``max``: the largest ``T^2`` with which any ray enters the block (default; see the module
        notes). ``sum``: ``sum T^2 a`` over the block's samples of every ray (``a`` the step's
        opacity), divided by its maximum over the blocks: an image-contribution weight.
    extinction : ndarray, optional
        :func:`block_extinction` of this pyramid, TF and level, when the caller keeps it (it
        depends on the TF only, not on the view).
    Returns
    -------
    W : ndarray (n_blocks,) float64
        0 for blocks that no ray reaches.

    Notes
    -----
    Vectorized over (active rays x :data:`MARCH_BATCH` steps: rays that stopped are dropped between
    batches); the only Python loop is over batches of steps.
    The block of a sample is ``floor(v / block_size)`` of its voxel coordinate ``v = p * dims``
    (voxel centres at ``i + 0.5``), as the ray caster's index lookup.
    """
    if reduce not in ("max", "sum"):
        raise ValueError("reduce must be 'max' or 'sum'")
    bs = pyramid.block_size
    s = pyramid.level_edge(level)
    f = bs // s
    sig = extinction if extinction is not None else block_extinction(pyramid, tf, level)
    if sig.shape != (pyramid.n_blocks, s, s, s):
        raise ValueError(f"extinction must have shape {(pyramid.n_blocks, s, s, s)}")
    sig_flat = sig.reshape(-1)
    nbz, nby, nbx = pyramid.grid
    dims = np.array(pyramid.shape[::-1], dtype=np.float64)            # (nx, ny, nz)
    dt = float(step) * f * float(spacing_of(model, pyramid).min())
    if not dt > 0:
        raise ValueError("step must be > 0")
    tau_stop = -0.5 * np.log(T2_MIN)

    o_tex, d_tex, _ = coarse_rays(model, camera, size, rays)
    t0, t1 = intersect_unit_box(o_tex, d_tex)
    hit = np.flatnonzero(t0 < t1)
    w = np.zeros(pyramid.n_blocks)
    if not hit.size:
        return w
    # Voxel coordinates in cell units: c(t) = (o + t d) * dims / f.
    oc = (o_tex[hit] * dims / f).astype(np.float32)
    dc = (d_tex[hit] * dims / f).astype(np.float32)
    tn = t0[hit].astype(np.float32)
    nsteps = np.ceil((t1[hit] - t0[hit]) / dt).astype(np.int32)
    tau = np.zeros(hit.size, np.float32)
    cmax = np.array([nbx * s - 1, nby * s - 1, nbz * s - 1], dtype=np.int32)
    shift = int(np.log2(s))
    s3 = s ** 3
    chunk = MARCH_BATCH
    ks = np.arange(chunk, dtype=np.float32)
    dt32 = np.float32(dt)
    total = np.zeros(pyramid.n_blocks) if reduce == "sum" else None
    k0 = 0
    while oc.shape[0]:
        kk = k0 + ks                                                    # (K,) step numbers
        tt = tn[:, None] + (kk + np.float32(0.5)) * dt32                # midpoints, (n, K)
        valid = kk[None, :] < nsteps[:, None]
        c = np.empty(tt.shape + (3,), np.int32)
        for ax in range(3):                                             # 3 axes, not voxels
            ca = oc[:, ax, None] + tt * dc[:, ax, None]
            np.floor(ca, out=ca)
            c[..., ax] = np.clip(ca, 0, cmax[ax])
        b = ((c[..., 2] >> shift) * nby + (c[..., 1] >> shift)) * nbx + (c[..., 0] >> shift)
        loc = (((c[..., 2] & (s - 1)) * s + (c[..., 1] & (s - 1))) * s + (c[..., 0] & (s - 1)))
        od = sig_flat[b * s3 + loc] * dt32
        od[~valid] = 0.0
        cum = np.cumsum(od, axis=1)
        before = tau[:, None] + (cum - od)
        if reduce == "max":
            entry = np.empty(b.shape, bool)
            entry[:, 0] = True
            np.not_equal(b[:, 1:], b[:, :-1], out=entry[:, 1:])
            entry &= valid
            t2 = np.exp(np.float32(-2.0) * before[entry])
            np.maximum.at(w, b[entry], t2.astype(np.float64))
        else:
            contrib = np.exp(np.float32(-2.0) * before) * -np.expm1(-od)
            np.add.at(total, b[valid], contrib[valid].astype(np.float64))
        tau = tau + cum[:, -1]
        k0 += chunk
        keep = (tau < tau_stop) & (nsteps > k0)
        if not keep.all():
            oc, dc, tn, nsteps, tau = oc[keep], dc[keep], tn[keep], nsteps[keep], tau[keep]
    if reduce == "sum":
        m = total.max()
        w = total / m if m > 0 else total
    return w


def floor_weights(pyramid: BlockPyramid, tf, model: np.ndarray, *, level: int = 3,
                  extinction: np.ndarray | None = None) -> np.ndarray:
    """View-independent block weights: the largest ``T^2`` over the six axis views, (n_blocks,).

    For each of the directions +-x, +-y, +-z, parallel (orthographic) rays along that axis of the
    voxel grid, one per cell of pyramid level ``level``; ``T`` at a cell is the transmittance
    through the cells in front of it (each a path of ``2^level * spacing`` mm with extinction
    :func:`block_extinction`, i.e. eq. 3.1 per cell). A block's weight is the largest ``T^2`` of
    its cells over the six directions -- the block as seen from its best axis view. Blended into
    :func:`block_weights` it keeps blocks that another view would show from being starved
    (DESIGN.md: a view-chosen LOD seen from 120 degrees away is worse than the thesis LOD).
    Cells outside the volume (edge-block padding) are transparent. Values in [0, 1]; every block
    inside the volume gets some ray, so unlike :func:`block_weights` no block is 0 by being
    out of view, only by being buried.
    """
    bs = pyramid.block_size
    s = pyramid.level_edge(level)
    f = bs // s
    sig = extinction if extinction is not None else block_extinction(pyramid, tf, level)
    nbz, nby, nbx = pyramid.grid
    vol = sig.reshape(nbz, nby, nbx, s, s, s).transpose(0, 3, 1, 4, 2, 5).reshape(nbz * s, nby * s, nbx * s)
    vol = vol.astype(np.float64)
    nz, ny, nx = pyramid.shape
    inside = [-(-n // f) for n in (nz, ny, nx)]                         # cells touching the volume
    vol[inside[0]:] = 0.0
    vol[:, inside[1]:] = 0.0
    vol[:, :, inside[2]:] = 0.0
    sx, sy, sz = spacing_of(model, pyramid)
    best = np.zeros_like(vol)
    for axis, length in ((0, sz), (1, sy), (2, sx)):                    # 3 axes x 2 directions
        od = vol * (f * length)
        fwd = np.cumsum(od, axis=axis) - od                             # optical depth in front
        np.maximum(best, np.exp(-2.0 * fwd), out=best)
        bwd = np.flip(np.cumsum(np.flip(od, axis), axis=axis), axis) - od
        np.maximum(best, np.exp(-2.0 * bwd), out=best)
    return best.reshape(nbz, s, nby, s, nbx, s).max(axis=(1, 3, 5)).reshape(-1)
