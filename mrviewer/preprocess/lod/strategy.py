"""The three LOD strategies and the one entry point that runs them.

Owns :class:`View` (the camera and viewport the ``view`` LOD was chosen for, an immutable value) and
:func:`select_levels`, the one entry point; the memo of a TF's costs that it fills is the caller's
(:attr:`mrviewer.preprocess.lod_state.LodState.memo`).

* ``thesis`` -- the thesis's selection (:mod:`.thesis`): blocks lowered by the number of
  histogram bins they share with the TF's opaque bins (Towfeek 2007, section 3.3). Kept as
  the thesis's reproduction.
* ``tf`` -- the TF-space distortion D[b, l] alone (:mod:`.distortion`; Ljung et al. 2004):
  minimise sum_b D[b, l_b] under the budget (:mod:`.allocation`).
* ``view`` -- the distortion weighted by the block's visibility from a camera,
  W[b] = T^2 (:mod:`.visibility`; ray-guided refinement after Crassin et al. 2009 and Hadwiger
  et al. 2012): minimise sum_b W'[b] D[b, l_b] with W' = (1 - f) W + f W_floor, where the floor
  W_floor (the largest transmittance over the six axis directions) keeps views the levels were
  not chosen for from falling apart. Both march cells of 8 voxels whose extinction comes from
  their voxels' transmittance (:func:`mrviewer.preprocess.lod.visibility.cell_extinction`, from the cached
  statistics).

The default is ``view`` where a camera is known (snapshot, viewer) and ``tf`` otherwise
(:meth:`mrviewer.modes.LodStrategy.default`); every LOD report names the strategy that ran.

For the projections (:mod:`mrviewer.projection`) ``tf`` is the projection's stand-in TF (which
blocks matter to it), and ``tf`` and ``view`` both allocate by view-independent costs: the loss of
the block's extremum for MIP and MinIP (:mod:`.extremum`), the grey-level distortion of the
stand-in TF for the average (the visibility march models absorption, which a projection has not).
A ``region`` (the crop box's blocks, :func:`mrviewer.crop.block_mask`) makes every block outside it
invisible, for every strategy.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ...modes import Blend, LodStrategy
from .report import LodReport, budget_texels


#: Share of the view-independent floor in the ``view`` weights (``W' = (1 - f) W + f W_floor``).
FLOOR_SHARE = 0.05


@dataclass(frozen=True, eq=False)
class View:
    """The camera a ``view`` LOD is chosen for: the camera, the volume's model matrix, the viewport.

    Compared by identity: each View a caller makes is a new view to choose the levels for."""

    camera: object
    model: np.ndarray
    size: tuple[int, int] = (512, 512)

    @classmethod
    def of(cls, camera, volume, size=(512, 512)) -> "View":
        """The View of ``camera`` on ``volume`` (its model matrix) for a ``size`` viewport."""
        from ...camera import model_matrix
        return cls(camera, model_matrix(volume.shape_xyz, volume.affine), tuple(int(v) for v in size))


def block_costs(pyramid, tf, strategy: LodStrategy, view: View | None = None, *, floor_share: float = FLOOR_SHARE,
                memo: dict | None = None):
    """The cost table (n_blocks, n_levels) the allocation minimises: D for ``tf``, W' D for ``view``.

    ``memo`` (a dict the caller keeps) holds what depends on the TF alone, D, the cells'
    extinction and the floor, for the TF it was computed for: a new view of the same TF then costs
    the visibility march and the allocation only (the viewer's re-LOD on a settled view)."""
    from .distortion import distortion_table
    stats = pyramid_stats(pyramid)
    if memo is None or memo.get("tf") is not tf or memo.get("pyramid") is not pyramid:
        memo = {} if memo is None else memo
        memo.clear()
        memo.update(tf=tf, pyramid=pyramid, D=distortion_table(stats, tf))
    D = memo["D"]
    if strategy is LodStrategy.TF:
        return D
    if view is None:
        raise ValueError("the 'view' LOD strategy needs a camera (View)")
    from .visibility import block_weights, cell_extinction, floor_weights, spacing_of
    level = stats.cell_level
    length = (1 << level) * float(spacing_of(view.model, pyramid).min())
    key = ("extinction", length)
    if key not in memo:
        memo[key] = cell_extinction(stats, tf, length)
    ext = memo[key]
    w = block_weights(pyramid, tf, view.camera, view.model, view.size, level=level, extinction=ext)
    if floor_share > 0:
        key = ("floor", tuple(np.asarray(view.model).ravel()))
        if key not in memo:
            memo[key] = floor_weights(pyramid, tf, view.model, level=level, extinction=ext)
        w = (1.0 - floor_share) * w + floor_share * memo[key]
    return D * w[:, None]


def pyramid_stats(pyramid):
    """The TF-independent distortion statistics of a pyramid (built with it, cached with it)."""
    stats = getattr(pyramid, "distortion_stats", None)
    if stats is None:
        raise ValueError("this pyramid has no distortion statistics; build it with "
                         "mrviewer.preprocess.pipeline.load_or_build_pyramid")
    return stats


def projection_costs(pyramid, tf, projection, memo: dict | None = None) -> np.ndarray:
    """The cost table of a projection (see the module's docstring), memoised per projection."""
    memo = {} if memo is None else memo
    key = ("projection", projection, tf.name)
    if key not in memo:
        if Blend(projection.blend).is_extremum:
            from .extremum import extremum_costs
            memo[key] = extremum_costs(pyramid, projection.blend, projection.window)
        else:
            from .distortion import distortion_table
            memo[key] = distortion_table(pyramid_stats(pyramid), tf)
    return memo[key]


def select_levels(pyramid, tf, budget_mb: float, request=None, *, bytes_per_voxel: int = 2, memo: dict | None = None,
                  region=None) -> tuple[np.ndarray, LodReport]:
    """Levels per block (``INVISIBLE`` = -1) under ``budget_mb`` by the request's strategy, and the report.

    ``request`` (:class:`mrviewer.preprocess.request.PreprocessRequest`, resolved; default: the
    thesis's LOD) gives the strategy, the view, the blend mode and the texture limit. ``thesis`` is
    :func:`mrviewer.preprocess.lod.thesis.select_lod`; ``tf`` and ``view`` allocate by
    :func:`mrviewer.preprocess.lod.allocation.allocate` on :func:`block_costs` (``memo``: see there),
    or, for a projection (:class:`mrviewer.projection.Projection` other than compositing, with ``tf``
    its stand-in TF), on :func:`projection_costs`. ``region`` (n_blocks,) bool, the request's crop
    box's blocks (:meth:`~mrviewer.preprocess.request.PreprocessRequest.region`): blocks outside it
    are invisible.
    """
    from .thesis import block_visibility, select_lod
    strategy = LodStrategy.parse(request.strategy) if request is not None else LodStrategy.THESIS
    view = request.view if request is not None else None
    projection = request.projection if request is not None else None
    max_texture = request.max_texture if request is not None else 2048
    if strategy is LodStrategy.THESIS:
        levels, report = select_lod(pyramid, tf, budget_mb, bytes_per_voxel=bytes_per_voxel,
                                    max_texture=max_texture, region=region)
        return levels, replace(report, strategy=strategy)
    from .allocation import allocate, allocation_report
    bs = pyramid.block_size
    budget_mb = float(budget_mb)
    budget_voxels, warnings = budget_texels(budget_mb, bytes_per_voxel, bs, max_texture)
    visible = block_visibility(pyramid, tf)
    if region is not None:
        visible = visible & np.asarray(region, dtype=bool).ravel()
    if projection is not None and projection.is_projection:
        cost = projection_costs(pyramid, tf, projection, memo)
        label = f"{strategy}, {projection.blend} costs"
    else:
        cost, label = block_costs(pyramid, tf, strategy, view, memo=memo), strategy
    levels, info = allocate(cost, visible, bs, budget_voxels, max_texture=max_texture)
    report = allocation_report(levels, pyramid, budget_mb=budget_mb, bytes_per_voxel=bytes_per_voxel,
                               max_texture=max_texture, warnings=warnings + list(info.warnings), strategy=label)
    return levels, report
