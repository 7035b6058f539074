"""Re-LOD on a settled view: the ``view`` levels chosen for a new camera plus the incremental re-pack.

What the viewer does when the view settles (:meth:`mrviewer.render.volume_object.MultiResolutionObject.set_view`):
visibility from the new camera, the weighted distortion, the allocation, the incremental re-pack
(only blocks whose level changed are packed) and the upload of the changed cells. Timed over an
orbit of cameras, 30 degrees apart, after a first view; the parts are timed separately.

    python -m benchmarks.relod_bench                     # the head CT, CT-Bone and skin, 32 MB
    python -m benchmarks.relod_bench --volume sample

Prints medians and writes JSON with ``--out``.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.data import load_volume, write_json
from mrviewer.camera import Camera
from mrviewer.render.context import create_context, gl_info
from mrviewer.render.volume_object import MultiResolutionObject
from mrviewer.transfer import load_preset
from mrviewer.preprocess.request import PreprocessRequest
from mrviewer.preprocess.lod.strategy import View


def measure(ctx, vol, preset: str, budget_mb: float, views: int, size) -> dict:
    tf = load_preset(preset)
    cams = [Camera(azimuth=30.0 * k, elevation=10.0, zoom=1.2) for k in range(views + 1)]
    request = PreprocessRequest(strategy="view", view=View.of(cams[0], vol, size), incremental=True, progress=False)
    with MultiResolutionObject.of(ctx, vol, tf, request, budget_mb=budget_mb, camera=cams[0]) as obj:
        total, lod_pack, upload, written = [], [], [], []
        for cam in cams[1:]:
            t0 = time.perf_counter()
            obj.set_view(cam, size)
            ctx.finish()
            total.append(time.perf_counter() - t0)
            lod_pack.append(obj.last_repack.get("pack_s", float("nan")))
            upload.append(obj.last_repack.get("upload_s", float("nan")))
            written.append(obj.last_repack.get("written", 0))
        return {"preset": preset, "budget_mb": budget_mb, "views": views,
                "incremental": bool(obj.last_repack.get("incremental")),
                "total_ms": 1000 * float(np.median(total)), "lod_pack_ms": 1000 * float(np.median(lod_pack)),
                "upload_ms": 1000 * float(np.median(upload)), "blocks_written": int(np.median(written)),
                "n_blocks": obj.report.n_blocks, "all_total_ms": [1000 * t for t in total]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volume", default="head")
    ap.add_argument("--presets", nargs="+", default=["CT-Bone", "skin"])
    ap.add_argument("--budget", type=float, default=32.0)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--data-dir", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    ctx = create_context()
    vol = load_volume(a.volume, a.data_dir)
    res = {"gl": gl_info(ctx), "volume": a.volume, "dims_xyz": list(vol.shape_xyz), "rows": []}
    for preset in a.presets:
        row = measure(ctx, vol, preset, a.budget, a.views, (a.size, a.size))
        res["rows"].append(row)
        print(f"{a.volume} {preset:8s} {a.budget:g} MB: re-LOD + re-pack + upload {row['total_ms']:.0f} ms "
              f"(LOD + pack {row['lod_pack_ms']:.0f} ms, upload {row['upload_ms']:.0f} ms, "
              f"{row['blocks_written']} of {row['n_blocks']} blocks written, incremental {row['incremental']})",
              flush=True)
    ctx.release()
    if a.out:
        write_json(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
