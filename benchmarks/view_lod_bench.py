"""The view LOD from voxels in memory (issue 23, point 2): ``preprocess`` of one volume, several times in one process.

The first call pays numba's start in this process (its import and code generator, ~0.75 s on the 2-core VM, the
kernels themselves loaded from the disk cache); later calls are what the viewer pays on each new volume or budget.
Each call builds the pyramid, the LOD statistics, the view LOD and the atlas (no cache); the times are split as
``preprocess`` reports them (block meta-data; LOD + packing).

The volume: the first ``--slices`` slices of the ``--n``^3 CT phantom (:mod:`benchmarks.phantom`; default the
512x512x275 of the issue), or ``--npy`` (CT in HU, ``--spacing``).

    python -m benchmarks.view_lod_bench [--n 512 --slices 275] [--budget 16] [--repeats 3] [--out results.json]
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from benchmarks.data import write_json


def volume(n: int, slices: int, npy: str | None, spacing: float):
    from mrviewer.volume import Volume
    if npy is not None:
        return Volume(np.load(npy), (spacing,) * 3, np.eye(4), "CT", "HU", npy)
    from benchmarks.phantom import phantom_volume
    v = phantom_volume(n)
    return Volume(np.ascontiguousarray(v.voxels[:slices]), v.spacing, np.eye(4), "CT", "HU",
                  f"phantom {n}^3, {slices} slices")


def run(vol, budget_mb: float, repeats: int, preset: str = "CT-Bone") -> list[dict]:
    """``preprocess`` of ``vol`` with the view LOD, ``repeats`` times: seconds of each call and its split."""
    from mrviewer.camera import Camera
    from mrviewer.modes import LodStrategy
    from mrviewer.preprocess.lod.strategy import View
    from mrviewer.preprocess.pipeline import preprocess
    from mrviewer.preprocess.request import PreprocessRequest
    from mrviewer.projection import Projection, classification
    from mrviewer.transfer import load_preset
    tf = load_preset(preset, volume=vol)
    request = PreprocessRequest(strategy=LodStrategy.VIEW, view=View.of(Camera(), vol), projection=Projection(),
                                use_cache=False, progress=False)
    rows = []
    for i in range(repeats):
        t = time.perf_counter()
        pre = preprocess(vol, classification(request.projection, tf, vol.value_range), budget_mb, request)
        rows.append({"call": i + 1, "seconds": time.perf_counter() - t, "metadata_s": pre.timings["metadata"],
                     "lod_pack_s": pre.timings["pack"], "reduction": pre.report.reduction})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--slices", type=int, default=275)
    ap.add_argument("--npy", help="a CT's voxels [z, y, x] in HU instead of the phantom")
    ap.add_argument("--spacing", type=float, default=0.7, help="mm, with --npy")
    ap.add_argument("--budget", type=float, default=16.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    vol = volume(a.n, a.slices, a.npy, a.spacing)
    nx, ny, nz = vol.shape_xyz
    rows = run(vol, a.budget, a.repeats)
    print(f"view LOD of {nx}x{ny}x{nz}, --budget {a.budget:g}, {len(os.sched_getaffinity(0))} cores")
    for r in rows:
        print(f"  call {r['call']}: {r['seconds']:.2f} s (block meta-data {r['metadata_s']:.2f} s, LOD + packing "
              f"{r['lod_pack_s']:.2f} s), {r['reduction']:.1f}:1")
    if a.out:
        write_json(a.out, {"shape_xyz": [nx, ny, nz], "budget_mb": a.budget, "cores": len(os.sched_getaffinity(0)),
                           "calls": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
