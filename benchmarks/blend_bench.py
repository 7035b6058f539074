"""Blend modes and ray jitter: frame times, and the GL against the numpy reference, on one GL.

For each volume, blend mode (composite, mip, minip, average) and sampling mode (nb, ii; ``full``
where asked), fps at 0.5-voxel steps over a rotating camera (as :mod:`benchmarks.render_bench`),
with the LOD chosen for the blend mode under the budget. Composite is timed with jitter on (the
default) and off, so the jitter's cost is measured in the same run. A correctness check runs first:
every blend mode on a small smooth volume against :func:`mrviewer.reference.render_reference`
(full, and II with every block at level 0, eq. 4.6), jitter on: the largest difference per case.

    python -m benchmarks.blend_bench                          # the two real CTs, 512^2
    python -m benchmarks.blend_bench --data-dir .devdata      # volumes packed by transport.py
    python -m benchmarks.blend_bench --quick                  # the check and a tiny volume

Projections use the window given by ``--window LO HI`` (HU; default 100..1500, a CT angiography
MIP's), so nothing needs scikit-image on the GPU machine.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import time
from pathlib import Path

import numpy as np

from benchmarks.data import load_volume, write_json
from benchmarks.render_bench import machine, synthetic
from benchmarks.steady import WARMUP_S, sm_clock_mhz, warm_up
from mrviewer.camera import Camera
from mrviewer.modes import Blend
from mrviewer.projection import Projection
from mrviewer.reference import render_reference
from mrviewer.render.context import create_context, gl_info
from mrviewer.render.raycast import RayCaster, RenderSettings
from mrviewer.render.volume_object import MultiResolutionObject, VolumeRenderObject
from mrviewer.transfer import load_preset
from mrviewer.volume import Volume
from mrviewer.windowing import Window
from mrviewer.preprocess.request import LevelChoice, PreprocessRequest


def smooth_volume() -> Volume:
    """A smooth 40x36x32 field with structure at every value (the tests' comparison volume)."""
    from scipy.ndimage import gaussian_filter
    v = gaussian_filter(np.random.default_rng(11).standard_normal((32, 36, 40)), 2.5)
    v = np.rint((v - v.min()) / (v.max() - v.min()) * 1000.0).astype(np.int16)
    return Volume(v, (1.0, 0.9, 1.2), np.diag([1.0, 0.9, 1.2, 1.0]), modality="CT", unit="HU", source="smooth")


def check(ctx, backends) -> list[dict]:
    """Every blend mode against the reference: rows of the largest absolute difference."""
    vol, tf = smooth_volume(), load_preset("CT-Bone")
    cam, size = Camera(azimuth=30, elevation=20), (56, 48)
    rows = []
    for blend in Blend.choices():
        pr = Projection(blend, Window.from_range(300, 700)) if blend != "composite" else None
        ref = render_reference(vol, tf, cam, size, projection=pr)
        full = VolumeRenderObject.of(ctx, vol, tf, PreprocessRequest(block_size=8, projection=pr))
        ii = MultiResolutionObject.of(ctx, vol, tf, PreprocessRequest(levels=LevelChoice(force=0), block_size=8,
                                                                      projection=pr, use_cache=False, progress=False))
        for backend in backends:
            rc = RayCaster(ctx, backend=backend)
            for obj, mode in ((full, "full"), (ii, "ii")):
                img = rc.render(obj, cam, size, mode=mode, shading=False)
                err = float(np.abs(img - ref).max())
                rows.append({"blend": blend, "backend": backend, "mode": mode, "max_abs_diff": err})
                print(f"check  {blend:9s} {backend:8s} {mode:4s} max |GL - reference| = {err:.2e}", flush=True)
            rc.release()
        full.release()
        ii.release()
    return rows


def bench(ctx, vol, name, size, modes, backends, frames, budget, window, warmup_s: float = WARMUP_S) -> list[dict]:
    tf = load_preset("CT-Bone")
    rows = []
    for blend in Blend.choices():
        pr = Projection(blend, window) if blend != "composite" else None
        t0 = time.perf_counter()
        obj = MultiResolutionObject.of(ctx, vol, tf, PreprocessRequest(strategy="tf", use_cache=False, progress=False,
                                                                       projection=pr), budget_mb=budget)
        t_pre = time.perf_counter() - t0
        r = obj.report
        for backend in backends:
            rc = RayCaster(ctx, backend=backend)
            for mode in modes:
                for jitter in ((True, False) if blend == "composite" else (True,)):
                    settings = RenderSettings(mode=mode, jitter=jitter)
                    rc.render(obj, Camera(elevation=10, zoom=1.3), (size, size), settings, readback=False)
                    warm_up(lambda i: rc.render(obj, Camera(azimuth=i * 15.0, elevation=10, zoom=1.3), (size, size),
                                                settings, readback=False), warmup_s)      # the steady state
                    clock = sm_clock_mhz()
                    times = []
                    for i in range(frames):
                        cam = Camera(azimuth=(i + 1) * 360.0 / frames, elevation=10, zoom=1.3)
                        rc.render(obj, cam, (size, size), settings, readback=False)
                        times.append(rc.last_seconds)
                    row = {"volume": name, "dims": list(vol.shape_xyz), "blend": blend, "backend": backend,
                           "mode": mode, "jitter": jitter, "size": size, "fps": len(times) / sum(times),
                           "median_ms": 1000 * float(np.median(times)), "budget_mb": budget, "B": r.counts,
                           "invisible": r.invisible, "strategy": r.strategy, "lod_pack_s": t_pre,
                           "sm_clock_mhz": clock, "warmup_s": warmup_s}
                    rows.append(row)
                    print(f"{name:6s} {blend:9s} {backend:8s} {mode:4s} jitter {'on ' if jitter else 'off'} "
                          f"{row['fps']:8.1f} fps (median {row['median_ms']:7.2f} ms; invisible {r.invisible}, "
                          f"B {r.counts})", flush=True)
            rc.release()
        obj.release()
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--volumes", nargs="+", default=["chest", "head"])
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--modes", nargs="+", default=["nb", "ii"])
    p.add_argument("--backends", nargs="+", default=["compute"])
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--budget", type=float, default=32.0)
    p.add_argument("--window", nargs=2, type=float, default=(100.0, 1500.0), metavar=("LO", "HI"))
    p.add_argument("--data-dir", type=Path, default=None)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    try:
        ctx = create_context(430)
    except Exception:
        ctx = create_context(330)
    backends = [b for b in a.backends if b != "compute" or ctx.version_code >= 430]
    result = {"date": _dt.datetime.now().isoformat(timespec="seconds"), "machine": machine(), "gl": gl_info(ctx),
              "step_voxels": 0.5, "window": list(a.window)}
    print(f"GL: {result['gl']['GL_RENDERER']} ({result['gl']['GL_VERSION']})", flush=True)
    result["check"] = check(ctx, backends)
    window = Window.from_range(*a.window)
    rows = []
    if a.quick:
        rows += bench(ctx, synthetic(), "synthetic48", 64, a.modes, backends, 3, 1.0, window, warmup_s=0.05)
    else:
        for name in a.volumes:
            rows += bench(ctx, load_volume(name, a.data_dir), name, a.size, a.modes, backends, a.frames, a.budget,
                          window)
    result["rows"] = rows
    ctx.release()
    if a.out is not None:
        write_json(a.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
