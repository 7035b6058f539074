"""How far a block-level LOD could go: the first-order image-space oracle against thesis and view.

The ``view`` strategy minimises ``sum_b W_b D[b, l_b]`` with statistics that a TF change turns
into costs in milliseconds. The oracle asks the renderer's own question instead, for one camera:
what does putting block ``b`` at level ``l`` do to the picture? To first order (each block's
change alone, the transmittance of the full-resolution render) a pixel changes by
``sum over the ray's samples s in b of T_s (q_0(s) - q_l(s))``, with ``q`` the premultiplied RGBA of
the opacity-corrected TF (eq. 3.1) at the sample's trilinear value in the full volume (``q_0``)
and in the volume every block of which is reconstructed from level ``l`` (``q_l``, the clamped
trilinear reconstruction of :func:`mrviewer.preprocess.lod.statistics.reconstruct_level`). The oracle's cost

    E[b, l] = sum over pixels | sum_{s in b} T_s (q_0(s) - q_l(s)) |^2

goes through the same allocation (:func:`mrviewer.preprocess.lod.allocation.allocate`) at the same budget.
It costs a numpy ray march per level at the render's resolution (seconds at 128^2, against the
tens of milliseconds of ``view``): a ceiling to measure against, not a strategy.

    python -m benchmarks.lod_ceiling --data-dir .devdata --volume chest --preset CT-Bone --ratios 8 30

Prints PSNR of II against full for thesis, view and the oracle per camera.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.data import load_volume, write_json
from mrviewer import reference
from mrviewer.camera import Camera
from mrviewer.render.context import create_context
from mrviewer.preprocess.lod.allocation import allocate
from mrviewer.preprocess.lod.distortion import premultiplied_rgba
from mrviewer.preprocess.lod.report import budget_texels
from mrviewer.preprocess.lod.thesis import block_visibility
from mrviewer.preprocess.lod.statistics import reconstruct_level
from mrviewer.metrics import psnr
from mrviewer.render.volume_object import MultiResolutionObject, VolumeRenderObject, max_texture_size
from mrviewer.preprocess.pipeline import bytes_per_voxel, load_or_build_pyramid
from mrviewer.render.raycast import RayCaster
from mrviewer.transfer import load_preset
from mrviewer.preprocess.lod.strategy import View
from mrviewer.preprocess.request import LevelChoice, PreprocessRequest


def level_volume(pyramid, level: int, shape) -> np.ndarray:
    """The whole volume with every block reconstructed from ``level`` (float32, ``shape``)."""
    bs = pyramid.block_size
    nbz, nby, nbx = pyramid.grid
    a = reconstruct_level(pyramid.levels[level], bs, level, "trilinear")
    a = a.reshape(nbz, nby, nbx, bs, bs, bs).transpose(0, 3, 1, 4, 2, 5).reshape(nbz * bs, nby * bs, nbx * bs)
    return np.ascontiguousarray(a[:shape[0], :shape[1], :shape[2]])


def oracle_costs(vol, pyramid, tf, camera: Camera, size, step: float = 0.5, max_alpha: float = 0.99) -> np.ndarray:
    """E[b, l] of the module docstring, (n_blocks, n_levels); E[:, 0] = 0."""
    _, o, d, _, dt, _ = reference._rays(vol, tf, camera, size[0], size[1], step)
    vox = vol.voxels
    nl, nb = pyramid.n_levels, pyramid.n_blocks
    ups = {level: level_volume(pyramid, level, vox.shape) for level in range(1, nl)}
    nbz, nby, nbx = pyramid.grid
    grid_xyz = np.array([nbx, nby, nbz])
    dims = np.array(vol.shape_xyz, dtype=np.float64)
    E = np.zeros((nb, nl))
    acc = np.zeros((nl, o.shape[0], 4))               # the running sum of T dq in the current block
    cur = np.full(o.shape[0], -1)                      # each ray's current block
    alpha = np.zeros(o.shape[0])

    def flush(rays):
        rays = rays[cur[rays] >= 0]
        for level in range(1, nl):
            np.add.at(E[:, level], cur[rays], (acc[level, rays] ** 2).sum(-1))
        acc[:, rays] = 0.0

    for active, p in reference._march(o, d, dt, alpha, max_alpha):
        bxyz = np.clip(np.floor(p * dims / pyramid.block_size).astype(np.int64), 0, grid_xyz - 1)
        b = (bxyz[:, 2] * nby + bxyz[:, 1]) * nbx + bxyz[:, 0]
        moved = cur[active] != b
        flush(active[moved])
        cur[active[moved]] = b[moved]
        q0 = premultiplied_rgba(tf, reference.trilinear(vox, p), dt)
        t = 1.0 - alpha[active]
        for level in range(1, nl):
            ql = premultiplied_rgba(tf, reference.trilinear(ups[level], p), dt)
            acc[level, active] += t[:, None] * (q0 - ql)
        alpha[active] += t * q0[:, 3]
    flush(np.arange(o.shape[0]))
    return E


def run(volume: str, preset: str, ratios, azimuths, size: int, data_dir=None, elevation=10.0, zoom=1.2) -> dict:
    vol = load_volume(volume, data_dir)
    tf = load_preset(preset)
    pyramid = load_or_build_pyramid(vol, 16, use_cache=True, progress=False)[0]
    ctx = create_context()
    rc = RayCaster(ctx)
    sz = (size, size)
    rows = []
    max_texture = max_texture_size(ctx)
    visible = block_visibility(pyramid, tf)
    try:
        for az in azimuths:
            cam = Camera(azimuth=az, elevation=elevation, zoom=zoom)
            with VolumeRenderObject.of(ctx, vol, tf) as full:
                ref = rc.render(full, cam, sz, mode="full")
            t0 = time.perf_counter()
            E = oracle_costs(vol, pyramid, tf, cam, sz)
            oracle_s = time.perf_counter() - t0
            for ratio in ratios:
                mb = vol.voxels.nbytes / ratio / 2 ** 20
                row = {"volume": volume, "preset": preset, "ratio": ratio, "azimuth": az, "oracle_s": oracle_s}
                # The oracle's levels: its costs through the allocation the strategies use, at their budget.
                budget, _ = budget_texels(mb, bytes_per_voxel(vol.voxels.dtype), pyramid.block_size, max_texture)
                oracle, _ = allocate(E, visible, pyramid.block_size, budget, max_texture=max_texture)
                for name in ("thesis", "view", "oracle"):
                    request = {"thesis": PreprocessRequest(strategy="thesis"),
                               "view": PreprocessRequest(strategy="view", view=View.of(cam, vol, sz)),
                               "oracle": PreprocessRequest(strategy="tf",
                                                           levels=LevelChoice(per_block=np.maximum(oracle, 0)))}[name]
                    with MultiResolutionObject.of(ctx, vol, tf, replace(request, progress=False), budget_mb=mb) as obj:
                        row[name] = psnr(rc.render(obj, cam, sz, mode="ii"), ref)
                rows.append(row)
                print(f"{volume} {preset} {ratio:g}:1 az {az:5.0f}: thesis {row['thesis']:5.2f}  "
                      f"view {row['view']:5.2f}"
                      f"  oracle {row['oracle']:5.2f} dB  (oracle costs {oracle_s:.1f} s)", flush=True)
    finally:
        rc.release()
        ctx.release()
    return {"size": list(sz), "elevation": elevation, "zoom": zoom, "date": time.strftime("%Y-%m-%d"), "rows": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volume", default="chest")
    ap.add_argument("--preset", default="CT-Bone")
    ap.add_argument("--ratios", nargs="+", type=float, default=[8.0, 30.0])
    ap.add_argument("--azimuths", nargs="+", type=float, default=[0.0, 90.0, 180.0, 270.0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--data-dir", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    res = run(a.volume, a.preset, a.ratios, a.azimuths, a.size, a.data_dir)
    if a.out:
        write_json(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
