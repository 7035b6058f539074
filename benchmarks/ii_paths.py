"""Which II path each sample takes, and what a SIMT warp pays for it: a CPU emulation.

Interblock Interpolation (glsl/sampling_ii.glsl) has four paths: *fast* (at least D from every
face of its block: one NB fetch), *face* (within D of one face: the own and one neighbouring
block), *edge* (two faces: four blocks) and *corner* (three: eight blocks). A GPU runs 32 lanes
in lockstep and pays, at every step of the compositing loop, for each path that any lane of
the warp takes. This tool marches the benchmark's rays in numpy with the ray caster's rules
(render_bench's camera, 0.5-voxel steps, empty-space skipping of interiors and of whole blocks,
early ray termination; the rays and the lattice march of :mod:`mrviewer.reference`) and groups
the lanes into the warps of the compute shader (8x8 work groups: warps of 8 x 4 pixels). It
reports, for the samples and for the six gradient taps of each opaque sample:

* the share of lanes on each path;
* the share of warp-steps in which at least one lane takes each path.

Approximations: the opacity that drives early termination (and decides which samples are
opaque, i.e. shaded) is that of the full-resolution trilinear value, not of II's value; skipped
steps count as steps of the loop, as on the GPU.

    python -m benchmarks.ii_paths --data-dir .devdata                 # chest and head, 512^2
    python -m benchmarks.ii_paths --volumes chest --size 256 --azimuth 0 30 60

Writes JSON (every figure and the settings) to benchmarks/results/.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import socket
import time
from pathlib import Path

import numpy as np

from benchmarks.data import load_volume
from mrviewer.camera import Camera
from mrviewer.preprocess.packing import INDEX_INVISIBLE, index_levels, index_reach
from mrviewer.preprocess.pipeline import preprocess
from mrviewer.rays import intersect_unit_box
from mrviewer.reference import _march, _rays, trilinear
from mrviewer.preprocess.skipping import skippable_blocks
from mrviewer.transfer import correct_opacity, load_preset
from mrviewer.preprocess.request import PreprocessRequest

HERE = Path(__file__).resolve().parent

PATHS = ("fast", "face", "edge", "corner")
WARP = (8, 4)          # pixels (x, y) of one 32-lane warp in an 8x8 work group


def shell_axes(v: np.ndarray, levels: np.ndarray, reach: np.ndarray, block_size: int) -> np.ndarray:
    """Number of axes (0..3) on which voxel coordinates ``v`` (n, 3; x, y, z) are within II's D of a face.

    D = max(delta_own, delta of the reach level), delta_l = 0.5 * 2^l / block_size (invisible
    blocks count as level 0), as ``ii_fast_delta`` in glsl/sampling_ii.glsl.
    """
    grid = np.array(levels.shape[::-1])
    q = v / block_size
    b = np.clip(np.floor(q).astype(np.int64), 0, grid - 1)
    lv = levels[b[:, 2], b[:, 1], b[:, 0]].astype(np.int64)
    own = np.where(lv == INDEX_INVISIBLE, 0, lv)
    d = 0.5 * np.exp2(np.maximum(own, reach[b[:, 2], b[:, 1], b[:, 0]])) / block_size
    local = q - b
    return ((local < d[:, None]) | (local > 1.0 - d[:, None])).sum(axis=1)


def _path_counts(n_axes: np.ndarray) -> np.ndarray:
    return np.bincount(np.minimum(n_axes, 3), minlength=4)[:4]


def analyse(volume, tf, camera: Camera, size: int = 512, budget_mb: float = 32.0, step: float = 0.5,
            max_alpha: float = 0.99, block_size: int = 16, max_iterations: int = 255 * 255) -> dict:
    """Lane and warp-step shares of II's paths for one volume, TF and camera (see the module doc)."""
    pre = preprocess(volume, tf, budget_mb, PreprocessRequest(block_size=block_size, progress=False))
    levels = index_levels(pre.atlas.index)                      # (nbz, nby, nbx)
    reach = index_reach(pre.atlas.index).astype(np.int64)
    invisible = levels == INDEX_INVISIBLE
    whole = skippable_blocks(invisible, pre.pyramid.bmin, pre.pyramid.bmax, tf)
    grid = np.array(invisible.shape[::-1])
    dims = np.array(volume.shape_xyz, dtype=np.float64)
    _, o, d, _, dt, _ = _rays(volume, tf, camera, size, size, step)
    t_near = intersect_unit_box(o, d)[0]                        # where a skip's jump counts from
    vox = np.asarray(volume.voxels)
    n = o.shape[0]
    px, py = np.arange(n) % size, np.arange(n) // size
    warp = (py // WARP[1]) * (-(-size // WARP[0])) + px // WARP[0]
    n_warps = int(warp.max()) + 1
    k = np.zeros(n)                                             # each ray's lattice index (skips jump it)
    alpha = np.zeros(n)
    lanes = np.zeros(4, np.int64)
    taps = np.zeros(4, np.int64)
    warp_any = np.zeros(4, np.int64)
    tap_warp_any = np.zeros(4, np.int64)
    warp_steps = tap_warp_steps = skipped = 0
    it = 0

    def warps_with(mask, rays):
        hit = np.zeros(n_warps, bool)
        hit[warp[rays[mask]]] = True
        return int(hit.sum())

    for active, p in _march(o, d, dt, alpha, max_alpha, k):
        it += 1
        v = np.clip(p * dims, 0.5, dims - 0.5)
        b = np.clip(np.floor(v / block_size).astype(np.int64), 0, grid - 1)
        inv = invisible[b[:, 2], b[:, 1], b[:, 0]]
        inset = np.where(whole[b[:, 2], b[:, 1], b[:, 0]], 0.0, 0.5)[:, None]
        lo, hi = b * block_size + inset, (b + 1) * block_size - inset
        skip = inv & np.all((v >= lo) & (v <= hi), axis=1)
        if skip.any():                                          # jump past the skipped box
            r = active[skip]
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = (lo[skip] / dims - o[r]) / d[r]
                t2 = (hi[skip] / dims - o[r]) / d[r]
            t_exit = np.nanmin(np.where(np.isnan(t1), np.inf, np.maximum(t1, t2)), axis=1)
            k[r] = np.maximum(k[r], np.floor((t_exit - t_near[r]) / dt))     # _march adds this step's 1
        warp_steps += warps_with(np.ones(active.size, bool), active)
        skipped += int(skip.sum())
        rays, vs = active[~skip], v[~skip]
        axes = shell_axes(vs, levels, reach, block_size)
        lanes += _path_counts(axes)
        for j in range(4):
            warp_any[j] += warps_with(np.minimum(axes, 3) == j, rays)
        a = correct_opacity(np.clip(tf.evaluate(trilinear(vox, vs / dims))[:, 3], 0.0, 1.0), dt, tf.unit_distance_mm)
        alpha[rays] += (1.0 - alpha[rays]) * a
        opaque = a > 0
        if opaque.any():
            ro, vo = rays[opaque], vs[opaque]
            tap_warp_steps += warps_with(np.ones(ro.size, bool), ro)
            per_ray = np.zeros((ro.size, 4), np.int64)
            for i in range(6):
                off = np.zeros(3)
                off[i // 2] = 1.0 if i % 2 == 0 else -1.0
                ax = np.minimum(shell_axes(np.clip(vo + off, 0.5, dims - 0.5), levels, reach, block_size), 3)
                per_ray[np.arange(ro.size), ax] += 1
            taps += per_ray.sum(axis=0)
            for j in range(4):
                tap_warp_any[j] += warps_with(per_ray[:, j] > 0, ro)
        if it >= max_iterations:
            break
    rep = pre.report
    return {
        "size": size, "azimuth": camera.azimuth, "elevation": camera.elevation, "zoom": camera.zoom,
        "budget_mb": budget_mb, "B": list(map(int, rep.counts)), "invisible": int(rep.invisible),
        "skip_whole_blocks": int(whole.sum()), "iterations": it, "warp_steps": warp_steps,
        "skipped_lane_steps": skipped,
        "lanes": {pth: int(c) for pth, c in zip(PATHS, lanes)},
        "lane_share": {pth: float(c / max(lanes.sum(), 1)) for pth, c in zip(PATHS, lanes)},
        "warp_step_share": {pth: float(c / max(warp_steps, 1)) for pth, c in zip(PATHS, warp_any)},
        "taps": {pth: int(c) for pth, c in zip(PATHS, taps)},
        "tap_share": {pth: float(c / max(taps.sum(), 1)) for pth, c in zip(PATHS, taps)},
        "tap_warp_step_share": {pth: float(c / max(tap_warp_steps, 1)) for pth, c in zip(PATHS, tap_warp_any)},
        "opaque_per_sample": float(taps.sum() / 6 / max(lanes.sum(), 1)),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, help="folder of .vol files packed by transport.py")
    ap.add_argument("--volumes", nargs="+", default=["chest", "head"])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--azimuth", type=float, nargs="+", default=[30.0])
    ap.add_argument("--budget", type=float, default=32.0, help="texture budget, MB")
    ap.add_argument("--preset", default="CT-Bone")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    tf = load_preset(a.preset)
    rows = []
    for name in a.volumes:
        vol = load_volume(name, a.data_dir)
        for az in a.azimuth:
            t0 = time.perf_counter()
            r = analyse(vol, tf, Camera(azimuth=az, elevation=10, zoom=1.3), a.size, a.budget)
            r.update(volume=name, seconds=time.perf_counter() - t0)
            rows.append(r)
            ls, ws, ts, tw = r["lane_share"], r["warp_step_share"], r["tap_share"], r["tap_warp_step_share"]
            print(f"{name} {a.size}^2 azimuth {az:g}: lanes " + " ".join(f"{p} {ls[p]:.3f}" for p in PATHS)
                  + "; warp-steps with " + " ".join(f"{p} {ws[p]:.3f}" for p in PATHS[1:]))
            print("    taps " + " ".join(f"{p} {ts[p]:.3f}" for p in PATHS) + "; tap warp-steps with "
                  + " ".join(f"{p} {tw[p]:.3f}" for p in PATHS[1:]) + f"; opaque samples {r['opaque_per_sample']:.3f}")
    out = a.out or HERE / "results" / f"ii-paths-{socket.gethostname()}-{_dt.date.today().isoformat()}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"date": _dt.datetime.now().isoformat(timespec="seconds"), "preset": a.preset,
                               "warp_pixels": WARP, "rows": rows}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
