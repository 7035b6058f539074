"""Out-of-core scale figures: the phantom in memory against the same phantom from OME-Zarr.

For an n^3 int16 phantom (:mod:`benchmarks.phantom`), written once as a ``.npy`` (memory-mapped
while generated) and converted to OME-Zarr (``mrviewer.convert``, 64^3 chunks), each step runs in
its own process so that its peak resident memory (``VmHWM`` of ``/proc/self/status``) is its own:

* ``baseline``: the imports and the store opened (the peak RSS every step starts from);
* ``read``: one plain read pass over the store's level 0, slab by slab (the I/O and decompression
  floor);
* ``in-memory``: the ``.npy`` loaded into memory, ``build_pyramid`` and the LOD statistics;
* ``zarr``: the store read lazily and pre-processed per chunk on Dask (threads;
  :func:`mrviewer.preprocess.chunked.build_pyramid_chunked`, the value range from the store);
* ``zarr-pyramid``: the same without the LOD statistics (the blocking, pyramid and block
  statistics alone: the ablation that says where the time goes);
* ``first-picture``: the viewer's first LOD state of the store from its own coarse level
  (:mod:`mrviewer.preprocess.store_preview`; ``--budget`` MB, default 256): the level read, its blocks'
  meta-data, the LOD and the atlas packed (the CPU side of the first picture; the upload is the atlas's size);
* ``store-lod``: after ``first-picture``, the next change: the thesis's LOD from the coarse level's meta-data,
  the blocks it keeps read from the store's finer levels (:class:`~mrviewer.preprocess.store_preview.StoreLevelBlocks`);
* ``npy-read``, ``npy-pyramid``, ``npy``: the read pass, the pyramid alone and the build with the LOD statistics
  from the ``.npy`` memory-mapped (no decompression: the page cache's floor; the build makes its own range pass);
* ``zarr-cluster``: the same on a ``dask.distributed.LocalCluster`` of 2 workers x 1 thread (with
  ``--cluster``).

    python -m benchmarks.scale_bench --n 1024 --work /tmp/scale --out results.json

Prints one line per step (seconds, peak RSS) and the ratio of each to the read pass.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.data import write_json

STEP_CODE = {
    "baseline": """
import time
from mrviewer.reading import read_volume
import mrviewer.preprocess.pipeline, mrviewer.preprocess.chunked  # noqa: F401  (what the steps import)
t = time.perf_counter()
read_volume(STORE)
RESULT = {"seconds": time.perf_counter() - t}
""",
    "read": """
import numpy as np, time
from mrviewer.reading import read_volume
v = read_volume(STORE).voxels
t = time.perf_counter()
step = v.chunks[0]
for z in range(0, v.shape[0], step):
    np.asarray(v[z:z + step]).sum(dtype=np.int64)
RESULT = {"seconds": time.perf_counter() - t}
""",
    "in-memory": """
import numpy as np, time
from mrviewer.volume import Volume
from mrviewer.preprocess.pipeline import load_or_build_pyramid_status
t = time.perf_counter()
vox = np.load(NPY)
vol = Volume(vox, (1.0, 1.0, 1.0), np.eye(4), "CT", "HU", "phantom")
pyr, _, _ = load_or_build_pyramid_status(vol, 16, use_cache=False, progress=False)
RESULT = {"seconds": time.perf_counter() - t, "blocks": int(pyr.n_blocks)}
""",
    "zarr": """
import time
from mrviewer.reading import read_volume
from mrviewer.preprocess.pipeline import load_or_build_pyramid_status
t = time.perf_counter()
vol = read_volume(STORE)
pyr, _, _ = load_or_build_pyramid_status(vol, 16, use_cache=False, progress=False)
RESULT = {"seconds": time.perf_counter() - t, "blocks": int(pyr.n_blocks)}
""",
    "zarr-pyramid": """
import time
from mrviewer.reading import read_volume
from mrviewer.preprocess.chunked import build_pyramid_chunked
t = time.perf_counter()
vol = read_volume(STORE)
pyr = build_pyramid_chunked(vol.voxels, 16, stats=False, value_range=vol.value_range, progress=False)
RESULT = {"seconds": time.perf_counter() - t, "blocks": int(pyr.n_blocks)}
""",
    "first-picture": """
import time
from mrviewer.reading import read_volume
from mrviewer.modes import LodStrategy
from mrviewer.preprocess.lod_state import LodState
from mrviewer.preprocess.request import PreprocessRequest
from mrviewer.preprocess.store_preview import preview_level, store_preview
from mrviewer.transfer import load_preset
BUDGET_MB = float(sys.argv[3] or 256)
t = time.perf_counter()
vol = read_volume(STORE)
level = preview_level(vol, BUDGET_MB)
state = LodState(vol, load_preset("CT-Bone"), BUDGET_MB, PreprocessRequest(strategy=LodStrategy.THESIS, progress=False),
                 preview=store_preview(vol, level))
RESULT = {"seconds": time.perf_counter() - t, "level": level, "budget_mb": BUDGET_MB,
          "atlas_mb": state.current.pre.report.atlas_mb}
""",
    "store-lod": """
import time
from mrviewer.reading import read_volume
from mrviewer.modes import LodStrategy
from mrviewer.preprocess.lod_state import LodState
from mrviewer.preprocess.request import PreprocessRequest
from mrviewer.preprocess.store_preview import preview_level, store_preview
from mrviewer.transfer import load_preset
BUDGET_MB = float(sys.argv[3] or 256)
vol = read_volume(STORE)
level = preview_level(vol, BUDGET_MB)
state = LodState(vol, load_preset("CT-Bone"), BUDGET_MB, PreprocessRequest(strategy=LodStrategy.THESIS, progress=False),
                 preview=store_preview(vol, level))
t = time.perf_counter()
change = state.set_strategy(LodStrategy.TF)
r = change.pre.report
RESULT = {"seconds": time.perf_counter() - t, "level": level, "budget_mb": BUDGET_MB, "atlas_mb": r.atlas_mb,
          "blocks_per_level": [int(n) for n in r.counts], "store_lod": change.info.get("store_lod")}
""",
    "npy-read": """
import numpy as np, time
v = np.load(NPY, mmap_mode="r")
t = time.perf_counter()
for z in range(0, v.shape[0], 64):
    np.asarray(v[z:z + 64]).sum(dtype=np.int64)
RESULT = {"seconds": time.perf_counter() - t}
""",
    "npy-pyramid": """
import numpy as np, time
from mrviewer.preprocess.chunked import build_pyramid_chunked
t = time.perf_counter()
pyr = build_pyramid_chunked(np.load(NPY, mmap_mode="r"), 16, stats=False, progress=False)
RESULT = {"seconds": time.perf_counter() - t, "blocks": int(pyr.n_blocks)}
""",
    "npy": """
import numpy as np, time
from mrviewer.preprocess.chunked import build_pyramid_chunked
t = time.perf_counter()
pyr = build_pyramid_chunked(np.load(NPY, mmap_mode="r"), 16, stats=True, modality="CT", progress=False)
RESULT = {"seconds": time.perf_counter() - t, "blocks": int(pyr.n_blocks)}
""",
    "zarr-cluster": """
import time
from distributed import Client, LocalCluster
from mrviewer.reading import read_volume
from mrviewer.preprocess.chunked import build_pyramid_chunked
with LocalCluster(n_workers=2, threads_per_worker=1, processes=True) as cluster, Client(cluster) as client:
    t = time.perf_counter()
    vol = read_volume(STORE)
    pyr = build_pyramid_chunked(vol.voxels, 16, stats=True, modality=vol.modality, value_range=vol.value_range,
                                scheduler=client, progress=False)
    RESULT = {"seconds": time.perf_counter() - t, "blocks": int(pyr.n_blocks)}
""",
}

WRAP = """
import json, resource, sys
STORE, NPY = sys.argv[1], sys.argv[2]
{code}
# VmHWM: this process's own peak resident set (ru_maxrss would carry the parent's over fork + exec)
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")]
RESULT["peak_rss_mb"] = (int(hwm[0].split()[1]) if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) / 1024
print("RESULT " + json.dumps(RESULT))
"""


def run_code(code: str, store: Path, npy: Path, *, env=None, extra: str = "", echo=None) -> dict:
    """Run a step's code in its own process (``WRAP``): its RESULT, with its peak RSS.

    ``extra`` is the step's ``sys.argv[3]``; ``echo`` gets every other line the step prints."""
    proc = subprocess.run([sys.executable, "-c", WRAP.format(code=code), str(store), str(npy), extra],
                          capture_output=True, text=True, env=env)
    line = None
    for out in proc.stdout.splitlines():
        if out.startswith("RESULT "):
            line = out
        elif echo is not None:
            echo(out)
    if proc.returncode != 0 or line is None:
        raise SystemExit(f"step failed:\n{proc.stderr[-3000:]}")
    return json.loads(line[7:])


def run_step(name: str, store: Path, npy: Path, extra: str = "") -> dict:
    return run_code(STEP_CODE[name], store, npy, extra=extra)


def finish(result: dict, out) -> int:
    """Print each step's time against the read pass's (when there is one); write the results to ``out``."""
    print_ratios(result["steps"])
    if out is not None:
        write_json(out, result)
    return 0


def print_ratios(steps: dict) -> None:
    """Each step's time against the read pass's (when there is one)."""
    for name, r in steps.items():
        read = "npy-read" if name.startswith("npy") else "read"
        base = steps.get(read, {}).get("seconds")
        if base and name not in ("baseline", "render", read):
            print(f"    {name:13s} {r['seconds'] / base:6.1f} x the {read} pass")


def prepare(n: int, work: Path, *, make_store: bool = True) -> tuple[Path, Path, dict]:
    """The phantom as .npy and (``make_store``) as OME-Zarr in ``work`` (kept between runs)."""
    import numpy as np
    from benchmarks.phantom import phantom_ct
    from mrviewer.convert import convert
    from mrviewer.volume import Volume
    work.mkdir(parents=True, exist_ok=True)
    npy, store = work / f"phantom{n}.npy", work / f"phantom{n}.zarr"
    times = {}
    if not npy.exists():
        t = time.perf_counter()
        mm = np.lib.format.open_memmap(npy, mode="w+", dtype=np.int16, shape=(n,) * 3)
        phantom_ct(n, out=mm, workers=os.cpu_count())
        mm.flush()
        del mm
        times["generate_s"] = time.perf_counter() - t
    if make_store and not store.exists():
        t = time.perf_counter()
        vox = np.load(npy, mmap_mode="r")
        convert(Volume(vox, (1.0, 1.0, 1.0), np.eye(4), "CT", "HU", "phantom"), store, chunk=64, progress=False)
        times["convert_s"] = time.perf_counter() - t
    return npy, store, times


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--work", type=Path, default=Path("/tmp/mrviewer-scale"))
    ap.add_argument("--steps", nargs="+", default=["baseline", "read", "in-memory", "zarr"], choices=list(STEP_CODE))
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--budget", type=float, default=256.0, help="MB, for first-picture (default 256)")
    a = ap.parse_args(argv)
    npy, store, prep = prepare(a.n, a.work, make_store=any(not s.startswith("npy") for s in a.steps))
    result = {"n": a.n, "prepare": prep, "steps": {}}
    for name in a.steps:
        r = run_step(name, store, npy, str(a.budget))
        result["steps"][name] = r
        print(f"{a.n}^3 {name:13s} {r['seconds']:8.2f} s  peak RSS {r['peak_rss_mb']:8.0f} MB", flush=True)
    return finish(result, a.out)


if __name__ == "__main__":
    raise SystemExit(main())
