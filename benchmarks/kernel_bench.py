"""Compiled kernels of the pre-processing (issue 23, point 2): the pyramid and the LOD statistics, numpy reference
against numba.

For each volume (the embedded sample CT, the 256^3 CT phantom of :mod:`benchmarks.phantom`):

* :func:`mrviewer.preprocess.blocking.build_pyramid` (16^3 blocks: levels, min/max/mean, binary histograms) by the
  numpy reference and by the compiled kernel (:mod:`mrviewer.preprocess.pyramid_kernels`), on 1 thread and on
  every core, every array compared;

* :func:`mrviewer.preprocess.lod.statistics.distortion_stats` (trilinear, 256 bins over the CT window, 16^3
  blocks) by the numpy reference and by the numba kernels, on 1 thread and on every core: voxels/s (the
  volume's voxels over the best of ``--repeats`` wall times) and the speed-up;
* "numba" runs serial ``nogil`` kernels on Python threads (the default); "numba-prange" runs the kernels'
  ``parallel=True`` drivers on numba's threads (``numba.set_num_threads``), for comparison;
* every array of the statistics compared bit for bit between the implementations (the run fails otherwise).

The kernels' first-call costs, each in a fresh process on the sample: with an empty numba cache (the JIT
compilation), and again with that cache filled (what every later process pays); plus the import.

Usage: ``python -m benchmarks.kernel_bench [--n 256] [--repeats 3] [--threads N] [--out results.json]``;
``--quick`` for a smoke run (a 64^3 phantom, no compile measurement); ``--sample X.npy`` takes the sample's
voxels (a CT) from a ``.npy`` (a machine without the NIfTI reader).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

#: The child process of the compile measurement: import, then the first call on the sample (numba, 1 thread).
_FIRST_CALL = """
import json, sys, time
t0 = time.perf_counter()
from mrviewer.preprocess.lod import statistics_kernels  # noqa: F401
t1 = time.perf_counter()
from benchmarks.kernel_bench import sample_volume
from mrviewer.preprocess.blocking import build_pyramid
from mrviewer.preprocess.lod.statistics import default_value_range, distortion_stats
vol = sample_volume(sys.argv[1] or None)
pyr = build_pyramid(vol.voxels, 16)
vr = default_value_range(pyr, vol.modality)
t2 = time.perf_counter()
distortion_stats(vol.voxels, pyr, 256, "trilinear", value_range=vr, workers=1, impl="numba")
t3 = time.perf_counter()
distortion_stats(vol.voxels, pyr, 256, "trilinear", value_range=vr, workers=1, impl="numba")
t4 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "first_call_s": t3 - t2, "second_call_s": t4 - t3}))
"""


def sample_volume(npy: str | None = None):
    """The embedded sample CT, or its voxels from ``npy`` (modality CT)."""
    from mrviewer.reading import read_volume, sample_path
    from mrviewer.volume import Volume
    if npy:
        return Volume(np.load(npy), (1.0, 1.0, 1.0), modality="CT")
    return read_volume(sample_path())


def first_call_costs(sample: str | None = None) -> dict:
    """The compile and cached first-call costs, each in a fresh process, sharing a temporary numba cache."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=str(REPO))
        runs = []
        for _ in range(2):
            out = subprocess.run([sys.executable, "-c", _FIRST_CALL, sample or ""], env=env, cwd=REPO,
                                 check=True, capture_output=True, text=True).stdout
            runs.append(json.loads(out.strip().splitlines()[-1]))
    return {"compile": runs[0], "cached": runs[1]}


def best_time(f, repeats: int):
    out, best = None, float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t)
    return out, best


def volumes(n: int, quick: bool, sample: str | None):
    from benchmarks.phantom import phantom_volume
    if not quick:
        yield "sample CT", sample_volume(sample)
    yield f"phantom {n}^3", phantom_volume(n)


PYRAMID_ARRAYS = ("bmin", "bmax", "bmean", "hist")


def pyramid_rows(name: str, v: np.ndarray, counts, repeats: int) -> list[dict]:
    """build_pyramid by the numpy reference and the compiled kernel, every array compared."""
    from mrviewer.preprocess.blocking import build_pyramid
    rows, ref = [], None
    for impl in ("numpy", "numba"):
        for w in counts:
            build_pyramid(v, 16, workers=w, impl=impl)                                   # warm (JIT)
            pyr, t = best_time(lambda: build_pyramid(v, 16, workers=w, impl=impl), repeats)
            arrays = {k: getattr(pyr, k) for k in PYRAMID_ARRAYS} | {f"level {l}": a for l, a in pyr.levels.items()}
            ref = arrays if ref is None else ref
            if not all(a.dtype == ref[k].dtype and np.array_equal(a, ref[k]) for k, a in arrays.items()):
                raise AssertionError(f"{name}: the pyramid by {impl} on {w} threads differs from the numpy reference")
            rows.append({"stage": "pyramid", "volume": name, "shape": list(v.shape), "dtype": str(v.dtype),
                         "impl": impl, "threads": w, "seconds": t, "mvox_s": v.size / t / 1e6})
    return rows


def run(n: int = 256, repeats: int = 3, threads: int | None = None, quick: bool = False,
        sample: str | None = None) -> dict:
    from mrviewer.preprocess.blocking import build_pyramid
    from mrviewer.preprocess.lod import statistics_kernels as kern
    from mrviewer.preprocess.lod.statistics import default_value_range, distortion_stats
    threads = threads or os.cpu_count() or 1
    counts = sorted({1, threads})
    rows = []
    for name, vol in volumes(64 if quick else n, quick, sample):
        v = vol.voxels
        rows += pyramid_rows(name, v, counts, repeats)
        pyr = build_pyramid(v, 16)
        vr = default_value_range(pyr, vol.modality)
        ref = None
        for impl in ("numpy", "numba", "numba-prange"):
            for w in counts:
                distortion_stats(v, pyr, 256, "trilinear", value_range=vr, workers=w, impl=impl)   # warm (JIT)
                stats, t = best_time(lambda: distortion_stats(v, pyr, 256, "trilinear", value_range=vr, workers=w,
                                                              impl=impl), repeats)
                arrays = stats.arrays()
                if ref is None:
                    ref = arrays
                same = all(a.dtype == ref[k].dtype and np.array_equal(a, ref[k]) for k, a in arrays.items())
                if not same:
                    raise AssertionError(f"{name}: {impl} on {w} threads differs from the numpy reference")
                rows.append({"stage": "statistics", "volume": name, "shape": list(v.shape), "dtype": str(v.dtype),
                             "impl": impl,
                             "threads": w, "seconds": t, "mvox_s": v.size / t / 1e6, "nnz": stats.nnz,
                             "cell_nnz": stats.cell_nnz})
    for r in rows:
        base = next(b for b in rows if (b["stage"], b["volume"]) == (r["stage"], r["volume"]) and b["impl"] == "numpy"
                    and b["threads"] == 1)
        r["speedup_vs_numpy_1"] = base["seconds"] / r["seconds"]
    return {"machine": {"platform": platform.platform(), "processor": platform.processor(),
                        "cpu_count": os.cpu_count(), "numba_threads": kern.num_threads(),
                        "numpy": np.__version__, "numba": __import__("numba").__version__},
            "rows": rows, "first_call": None if quick else first_call_costs(sample)}


def report(res: dict) -> str:
    lines = [f"{'stage':10s} {'volume':16s} {'impl':13s} {'thr':>3s} {'seconds':>8s} {'Mvox/s':>8s} {'x numpy-1':>9s}"]
    for r in res["rows"]:
        lines.append(f"{r['stage']:10s} {r['volume']:16s} {r['impl']:13s} {r['threads']:3d} {r['seconds']:8.3f} "
                     f"{r['mvox_s']:8.1f} "
                     f"{r['speedup_vs_numpy_1']:9.1f}")
    fc = res["first_call"]
    if fc:
        for k in ("compile", "cached"):
            c = fc[k]
            lines.append(f"first call, {k:7s} cache: import {c['import_s']:.2f} s, "
                         f"first call {c['first_call_s']:.2f} s, second {c['second_call_s']:.3f} s")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256, help="phantom edge (default 256)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, help="the 'all cores' thread count (default the CPU count)")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--sample", help="the sample CT's voxels as .npy (default: read the embedded sample)")
    ap.add_argument("--out", help="write the results as JSON here")
    args = ap.parse_args(argv)
    res = run(args.n, args.repeats, args.threads, args.quick, args.sample)
    print(report(res))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
