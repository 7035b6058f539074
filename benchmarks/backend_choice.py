"""Which backend is faster on this GL: the GLSL 3.3 fragment pass or the same GLSL as a 4.3 compute shader.

The measurement behind ``--backend auto`` (:func:`mrviewer.render.raycast.choose_backend`). The two
backends render the same frames *interleaved* (fragment, compute, fragment, ...), so that load
from other processes on a shared machine falls on both alike; the figure that counts is the
median of the per-pair ratios fragment ms / compute ms (> 1: compute is faster).

    python -m benchmarks.backend_choice                    # the sample CT, 256^2, nb ii full, shaded and not
    python -m benchmarks.backend_choice --volumes chest head --sizes 512

Prints a table and writes JSON (machine, GL, every frame time) with ``--out``.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import sys
from pathlib import Path

import numpy as np

from benchmarks.data import load_volume, write_json
from benchmarks.render_bench import machine
from benchmarks.steady import WARMUP_S, warm_up
from mrviewer.camera import Camera
from mrviewer.render.context import create_context, gl_info
from mrviewer.render.volume_object import MultiResolutionObject
from mrviewer.render.raycast import RayCaster, choose_backend
from mrviewer.transfer import load_preset
from mrviewer.preprocess.request import PreprocessRequest


def measure(ctx, vol, name: str, sizes, modes, shadings, pairs: int, budget: float, preset: str,
            warmup_s: float = WARMUP_S) -> list[dict]:
    rows = []
    tf = load_preset(preset)
    with MultiResolutionObject.of(ctx, vol, tf, PreprocessRequest(strategy="thesis", progress=False),
                                  budget_mb=budget) as obj:
        casters = {b: RayCaster(ctx, backend=b) for b in ("fragment", "compute")}
        try:
            for size in sizes:
                for mode in modes:
                    for shading in shadings:
                        times = {b: [] for b in casters}
                        warm_up(lambda i: [rc.render(obj, Camera(azimuth=15.0 * i, elevation=10.0, zoom=1.3),
                                                     (size, size), mode=mode, shading=shading, readback=False)
                                           for rc in casters.values()], warmup_s)    # the steady state
                        for i in range(pairs + 1):              # pair 0 compiles and warms up
                            cam = Camera(azimuth=15.0 * i, elevation=10.0, zoom=1.3)
                            for b, rc in casters.items():
                                rc.render(obj, cam, (size, size), mode=mode, shading=shading, readback=False)
                                if i:
                                    times[b].append(rc.last_seconds * 1000)
                        f, c = np.array(times["fragment"]), np.array(times["compute"])
                        row = {"volume": name, "size": size, "mode": mode, "shading": shading,
                               "fragment_ms": times["fragment"], "compute_ms": times["compute"],
                               "fragment_median_ms": float(np.median(f)), "compute_median_ms": float(np.median(c)),
                               "ratio_median": float(np.median(f / c))}
                        rows.append(row)
                        print(f"{name:7s} {size:5d}^2 {mode:4s} {'shaded' if shading else 'unshaded':8s} "
                              f"fragment {row['fragment_median_ms']:9.1f} ms  "
                              f"compute {row['compute_median_ms']:9.1f} ms"
                              f"  fragment/compute {row['ratio_median']:5.2f}", flush=True)
        finally:
            for rc in casters.values():
                rc.release()
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--volumes", nargs="+", default=["sample"], help="sample, chest, head")
    p.add_argument("--sizes", nargs="+", type=int, default=[256])
    p.add_argument("--modes", nargs="+", default=["nb", "ii", "full"])
    p.add_argument("--shading", nargs="+", default=["on", "off"], choices=["on", "off"])
    p.add_argument("--pairs", type=int, default=5, help="interleaved fragment/compute frame pairs per case")
    p.add_argument("--budget", type=float, default=32.0)
    p.add_argument("--preset", default="CT-Bone")
    p.add_argument("--data-dir", type=Path, default=None)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    ctx = create_context(330, prefer=430)
    if ctx.version_code < 430:
        print(f"GL {ctx.version_code}: no compute shaders, the fragment pass is the only backend")
        return 0
    result = {"date": _dt.datetime.now().isoformat(timespec="seconds"), "machine": machine(), "gl": gl_info(ctx),
              "auto": choose_backend(ctx), "rows": []}
    print(f"GL: {result['gl']['GL_RENDERER']} ({result['gl']['GL_VERSION']}); auto picks {result['auto']}")
    for name in a.volumes:
        result["rows"] += measure(ctx, load_volume(name, a.data_dir), name, a.sizes, a.modes,
                                  [s == "on" for s in a.shading], a.pairs, a.budget, a.preset)
    ratios = np.array([r["ratio_median"] for r in result["rows"]])
    faster = "compute" if np.median(ratios) > 1 else "fragment"
    print(f"median fragment/compute over {len(ratios)} cases: {np.median(ratios):.2f} "
          f"({int((ratios < 1).sum())} cases faster as fragment): {faster} is the faster here")
    result["faster"] = faster
    if a.out:
        write_json(a.out, result)
    ctx.release()
    return 0


if __name__ == "__main__":
    sys.exit(main())
