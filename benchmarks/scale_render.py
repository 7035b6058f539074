"""The large phantom from OME-Zarr to the screen: its brick store built, then NB and II frame rates at a budget.

The GPU half of the scale figures (issue 16, point 5; :mod:`benchmarks.scale_bench` is the CPU half).
For the n^3 int16 phantom (:mod:`benchmarks.phantom`) as OME-Zarr (:func:`benchmarks.scale_bench.prepare`),
each step in its own process (peak RSS from ``VmHWM``, as in :mod:`benchmarks.scale_bench`):

* ``read``: one plain read pass over the store's level 0 (the floor the build is measured against);
* ``build``: the store pre-processed into its brick store, the cache entry (``$MRVIEWER_CACHE`` =
  ``WORK/cache``; a cache hit when it exists, so delete that folder to time the build again);
* ``render``: what ``mrviewer snapshot`` and the viewer do: the store and its brick store opened,
  the LOD chosen under ``--budget`` MB and the atlas packed from the brick store (level-0 blocks
  read from the source), then frames at 0.5-voxel steps over a rotating camera, per sampling mode,
  image size and backend; a TF change (re-pack from the store) timed; one PNG written.

    python -m benchmarks.scale_render --n 2048 --work /tmp/scale --budget 512 --out results.json --png out.png

``--source npy`` skips the conversion: the steps open the phantom's ``.npy`` memory-mapped (the same
chunked build and brick store; peak RSS then counts the mapped file's resident pages too).

Prints one line per step and per frame-rate case.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from benchmarks.scale_bench import finish, prepare, run_code

#: The volume a step opens: the OME-Zarr store, or (``--source npy``) the phantom's .npy memory-mapped, as CT in HU.
OPEN = """
import numpy as np
A = json.loads(sys.argv[3])


def open_volume():
    from mrviewer.reading import read_volume
    if A["source"] == "zarr":
        return read_volume(STORE)
    from mrviewer.volume import Volume
    v = read_volume(NPY, spacing=(1.0, 1.0, 1.0))
    return Volume(v.voxels, (1.0, 1.0, 1.0), np.eye(4), "CT", "HU", NPY)
"""

BUILD = OPEN + """
import time
from mrviewer.preprocess.pipeline import load_or_build_pyramid_status
t = time.perf_counter()
vol = open_volume()
pyr, status, path = load_or_build_pyramid_status(vol, 16, use_cache=True, progress=False,
                                                 distortion=A["lod"] != "thesis")
RESULT = {"seconds": time.perf_counter() - t, "blocks": int(pyr.n_blocks), "cache": status, "store": path}
"""

RENDER = OPEN + """
import time
from mrviewer.camera import Camera
from mrviewer.images import write_image
from mrviewer.render.context import create_context, gl_info
from mrviewer.render.raycast import RayCaster, RenderSettings
from mrviewer.render.volume_object import MultiResolutionObject
from mrviewer.transfer import load_preset


def memory_mb():
    # (resident now, peak resident) of this process, MB
    st = {ln.split(":")[0]: int(ln.split()[1]) / 1024 for ln in open("/proc/self/status") if ln.startswith("Vm")}
    return {"rss_mb": st.get("VmRSS"), "peak_rss_mb": st.get("VmHWM")}


ctx = create_context()
memory = {"context": memory_mb()}
t = time.perf_counter()
vol = open_volume()
obj = MultiResolutionObject(ctx, vol, load_preset(A["preset"]), budget_mb=A["budget"], progress=False, lod=A["lod"])
t_open = time.perf_counter() - t
memory["packed"] = memory_mb()
r = obj.report
rows = []
for backend in A["backends"]:
    rc = RayCaster(ctx, backend=backend)
    for size in A["sizes"]:
        for mode in A["modes"]:
            settings = RenderSettings(mode=mode)
            rc.render(obj, Camera(elevation=10, zoom=1.3), (size, size), settings, readback=False)
            times = []
            for i in range(A["frames"]):
                cam = Camera(azimuth=(i + 1) * 360.0 / A["frames"], elevation=10, zoom=1.3)
                rc.render(obj, cam, (size, size), settings, readback=False)
                times.append(rc.last_seconds)
            rows.append({"backend": backend, "size": size, "mode": mode, "fps": len(times) / sum(times),
                         "median_ms": 1000 * float(np.median(times))})
            print("CASE " + json.dumps(rows[-1]), flush=True)
    if A["png"] and backend == A["backends"][0]:
        write_image(A["png"], rc.render(obj, Camera(azimuth=30, elevation=10, zoom=1.3), (1024, 1024),
                                        RenderSettings(mode="ii")))
    rc.release()
memory["rendered"] = memory_mb()
t = time.perf_counter()
obj.set_transfer_function(load_preset(A["repack_preset"]))
t_repack = time.perf_counter() - t
memory["re-packed"] = memory_mb()
RESULT = {"seconds": t_open, "repack_seconds": t_repack, "repack_preset": A["repack_preset"], "gl": gl_info(ctx),
          "B": r.counts, "invisible": r.invisible, "atlas_shape": list(r.atlas_shape), "atlas_mb": r.atlas_mb,
          "reduction": r.reduction, "budget_mb": A["budget"], "preset": A["preset"], "lod": A["lod"], "frames": rows,
          "memory": memory}
obj.release()
"""


#: One plain read pass, slab by slab (a store's slabs its chunks' height, as scale_bench's read step).
READ = OPEN + """
import time
v = open_volume().voxels
step = getattr(v, "chunks", (64,))[0]
t = time.perf_counter()
for z in range(0, v.shape[0], step):
    np.asarray(v[z:z + step]).sum(dtype=np.int64)
RESULT = {"seconds": time.perf_counter() - t}
"""


def echo(line: str) -> None:
    """A render step's frame-rate case, as it comes."""
    if line.startswith("CASE "):
        c = json.loads(line[5:])
        print(f"    {c['backend']:8s} {c['size']:5d}^2 {c['mode']:3s} {c['fps']:8.1f} fps "
              f"(median {c['median_ms']:.2f} ms)", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2048)
    ap.add_argument("--work", type=Path, default=Path("/tmp/mrviewer-scale"))
    ap.add_argument("--steps", nargs="+", default=["read", "build", "render"], choices=["read", "build", "render"])
    ap.add_argument("--budget", type=float, default=512.0, help="texture budget, MB")
    ap.add_argument("--preset", default="CT-Bone")
    ap.add_argument("--repack-preset", default="skin")
    ap.add_argument("--sizes", nargs="+", type=int, default=[512, 1024])
    ap.add_argument("--modes", nargs="+", default=["nb", "ii"])
    ap.add_argument("--backends", nargs="+", default=["compute", "fragment"])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--source", choices=["zarr", "npy"], default="zarr",
                    help="what the steps open: the OME-Zarr store, or the .npy memory-mapped (no conversion)")
    ap.add_argument("--lod", choices=["tf", "thesis"], default="tf",
                    help="the LOD strategy (thesis: the build skips the LOD statistics, which it does not use)")
    ap.add_argument("--png", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    npy, store, prep = prepare(a.n, a.work, make_store=a.source == "zarr")
    for what, sec in prep.items():
        print(f"{a.n}^3 {what} {sec:.1f} s", flush=True)
    env = dict(os.environ, MRVIEWER_CACHE=str(a.work / "cache"))
    result = {"n": a.n, "prepare": prep, "cpus": os.cpu_count(), "steps": {}}
    args = json.dumps({"source": a.source, "lod": a.lod, "budget": a.budget, "preset": a.preset,
                       "repack_preset": a.repack_preset, "sizes": a.sizes, "modes": a.modes, "backends": a.backends,
                       "frames": a.frames,
                       "png": str(a.png) if a.png else None})
    codes = {"read": READ, "build": BUILD, "render": RENDER}
    for name in a.steps:
        r = run_code(codes[name], store, npy, env=env, extra=args, echo=echo)
        result["steps"][name] = r
        extra = f", re-pack for {a.repack_preset} {r['repack_seconds']:.1f} s, atlas {r['atlas_mb']:.0f} MB" \
            if name == "render" else ""
        print(f"{a.n}^3 {name:7s} {r['seconds']:8.2f} s  peak RSS {r['peak_rss_mb']:8.0f} MB{extra}", flush=True)
        for when, m in r.get("memory", {}).items():
            print(f"    {when:10s} resident {m['rss_mb']:7.0f} MB, peak {m['peak_rss_mb']:7.0f} MB", flush=True)
    return finish(result, a.out)


if __name__ == "__main__":
    raise SystemExit(main())
