"""Pre-processing benchmark: blocking + pyramid + stats, LOD, packing, peak memory, cached reload.

Issue 2, "Speed and memory": on the 2-core machine, for the 512x512x133 and 512x512x160 real
CTs and a 512^3 int16 volume (here the phantom of ``benchmarks/phantom.py``), blocking + pyramid
+ stats + LOD + pack (file reading excluded) <= 2 s for 512^3 with peak memory <= 2.5x the
volume's bytes; cached reload <= 0.3 s. Every time is printed beside one plain ``arr.copy()`` of
the same array, so the ratios carry over to other machines.

Usage::

    python -m benchmarks.preprocess_bench            # full run, writes benchmarks/results/*.json
    python -m benchmarks.preprocess_bench --quick    # a tiny phantom, nothing written

From Python (a smoke test)::

    from benchmarks.preprocess_bench import run
    results = run(quick=True)        # returns the dict that the JSON file would hold

Method: each timing is the median of ``repeats`` runs (3). ``metadata`` is
:func:`mrviewer.preprocess.blocking.build_pyramid` (blocking, pyramid, min/max/mean, binary histograms);
``lod`` is :func:`mrviewer.preprocess.lod.select_lod`; ``pack`` is :func:`mrviewer.preprocess.packing.pack`;
``total`` is the median of the per-run sums. Preset "bone", 32 MB budget, 16^3 blocks. Peak memory: the
tracemalloc peak during one full pre-processing (numpy allocations are traced), and the growth of
ru_maxrss in a fresh child process that only loads the volume (from a temporary .npy) and then
pre-processes it. Cached reload: fingerprint (SHA-256 of the voxels) + ``cache.load`` (read and
verify every array's checksum) from a warm entry in a temporary ``MRVIEWER_CACHE``.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import gc
import json
import os
import platform
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from benchmarks.data import LABELS, SERIES, load_with_info, series_path
from benchmarks.phantom import phantom_volume

HERE = Path(__file__).resolve().parent
REPO = HERE.parent               # the peak-RSS child runs from here: this checkout's mrviewer and benchmarks
PRESET = "bone"
BUDGET_MB = 32.0
BLOCK = 16
TARGETS = {"total_s_512^3": 2.0, "peak_x_volume": 2.5, "cached_reload_s": 0.3}


# --------------------------------------------------------------------------------------------
# measurements
# --------------------------------------------------------------------------------------------
def machine_info() -> dict:
    model = platform.processor() or platform.machine()
    cpu: dict = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            k, _, v = (t.strip() for t in line.partition(":"))
            if k == "processor" and cpu:
                break                                   # the first CPU is enough
            cpu.setdefault(k, v)
        model = cpu.get("model name", model)
    except OSError:
        pass
    flags = set(cpu.get("flags", "").split())
    extra = {"cpu_family": cpu.get("cpu family"), "cpu_model_number": cpu.get("model"),
             "cpu_mhz": cpu.get("cpu MHz"),
             "cpu_flags": sorted(flags & {"sse4_2", "avx", "avx2", "avx512f", "avx512bw", "sha_ni"})}
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {"hostname": socket.gethostname(), "platform": platform.platform(), "machine": platform.machine(),
            "cpu_model": model, **extra, "cpu_count": os.cpu_count(), "cpus_usable": usable,
            "python": f"{platform.python_implementation()} {platform.python_version()}",
            "numpy": np.__version__}


def _median_time(fn, repeats: int) -> tuple[float, list[float]]:
    ts = []
    for _ in range(repeats):
        gc.collect()
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), ts


def _preprocess_once(voxels, tf, budget_mb: float | None = None):
    from mrviewer.preprocess.blocking import build_pyramid
    from mrviewer.preprocess.lod import select_lod
    from mrviewer.preprocess.packing import pack
    budget_mb = BUDGET_MB if budget_mb is None else budget_mb
    t0 = time.perf_counter()
    pyr = build_pyramid(voxels, BLOCK)
    t1 = time.perf_counter()
    levels, report = select_lod(pyr, tf, budget_mb)
    t2 = time.perf_counter()
    atlas = pack(voxels, pyr, levels, report)
    t3 = time.perf_counter()
    return pyr, atlas, report, {"metadata": t1 - t0, "lod": t2 - t1, "pack": t3 - t2, "total": t3 - t0}


def _vm_hwm_kib() -> int | None:
    """Peak resident set (VmHWM, KiB) of this process from /proc (Linux), else None."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def _rss_child(npy: str, preset: str | None = None, budget_mb: float | None = None) -> None:
    """Child process: load the volume, then pre-process it; print the peak RSS before and after (KiB).

    Two measures: ru_maxrss, and VmHWM after resetting it (``5 > /proc/self/clear_refs``, Linux).
    """
    from mrviewer.transfer import load_preset
    tf = load_preset(preset or PRESET)
    voxels = np.load(npy, allow_pickle=False)
    _preprocess_once(voxels[:BLOCK, :BLOCK, :BLOCK].copy(), tf, budget_mb)  # imports, thread pool: not counted
    gc.collect()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
        hwm_before = _vm_hwm_kib()
    except OSError:
        hwm_before = None
    _preprocess_once(voxels, tf, budget_mb)
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    hwm_after = _vm_hwm_kib() if hwm_before is not None else None
    print(json.dumps({"before_kib": before, "after_kib": after, "hwm_before_kib": hwm_before,
                      "hwm_after_kib": hwm_after}))


def _rss_delta(voxels: np.ndarray, preset: str | None = None,
               budget_mb: float | None = None) -> tuple[float | None, float | None]:
    """Peak RSS growth (bytes) of pre-processing ``voxels`` in a fresh process: (ru_maxrss, VmHWM)."""
    with tempfile.TemporaryDirectory() as d:
        npy = os.path.join(d, "v.npy")
        np.save(npy, voxels)
        # Through a shell that *forks* python: a process exec'd straight from this (large) one
        # inherits its ru_maxrss (Linux keeps the high-water mark across execve), which would
        # hide the child's own peak; a forked grandchild of a small shell starts from zero.
        cmd = ['/bin/sh', '-c', '"$0" -m benchmarks.preprocess_bench --rss-child "$1" --preset "$2" --budget "$3"; '
               'exit $?', sys.executable, npy, preset or PRESET, str(BUDGET_MB if budget_mb is None else budget_mb)]
        try:
            out = subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=600, cwd=REPO).stdout
        except (subprocess.SubprocessError, OSError) as exc:
            print(f"  (peak-RSS child failed: {exc})", file=sys.stderr)
            return None, None
    r = json.loads(out.strip().splitlines()[-1])
    hwm = None if r["hwm_before_kib"] is None else (r["hwm_after_kib"] - r["hwm_before_kib"]) * 1024.0
    return (r["after_kib"] - r["before_kib"]) * 1024.0, hwm


def bench_volume(name: str, vol, tf, repeats: int, read_s: float | None = None, rss: bool = True, *,
                 budget_mb: float | None = None, preset: str | None = None) -> dict:
    """Every figure for one volume (a mrviewer Volume).

    ``tf`` is the TransferFunction; ``preset`` its name (for the record and the peak-RSS child;
    default PRESET), ``budget_mb`` the texture budget (default BUDGET_MB).
    """
    from mrviewer.preprocess import cache
    budget_mb = BUDGET_MB if budget_mb is None else float(budget_mb)
    preset = preset or PRESET
    voxels = vol.voxels
    nbytes = voxels.nbytes
    res: dict = {"name": name, "shape_zyx": list(voxels.shape), "dtype": str(voxels.dtype),
                 "bytes": int(nbytes), "spacing_xyz_mm": [float(s) for s in vol.spacing],
                 "value_range": [float(voxels.min()), float(voxels.max())], "read_s": read_s,
                 "preset": preset, "budget_mb": budget_mb, "block_size": BLOCK, "repeats": repeats}

    copy_s, copy_runs = _median_time(voxels.copy, repeats)
    res["copy_s"], res["copy_runs_s"] = copy_s, copy_runs

    runs = []
    for _ in range(repeats):
        gc.collect()
        pyr, atlas, report, t = _preprocess_once(voxels, tf, budget_mb)
        runs.append(t)
    for k in ("metadata", "lod", "pack", "total"):
        res[f"{k}_s"] = statistics.median(r[k] for r in runs)
        res[f"{k}_min_s"] = min(r[k] for r in runs)   # less sensitive to other load on the machine
        res[f"{k}_runs_s"] = [r[k] for r in runs]
    res["table_5_1"] = {"read_s": read_s, "metadata_s": res["metadata_s"],
                        "pack_s": res["lod_s"] + res["pack_s"],
                        "total_s": res["total_s"] + (read_s or 0.0) if read_s is not None else res["total_s"],
                        "reduction": report.reduction}
    res["lod"] = {"counts_B": report.counts, "invisible": report.invisible, "n_blocks": report.n_blocks,
                  "grid_zyx": list(pyr.grid), "reduction": report.reduction,
                  "packed_voxels": report.packed_voxels, "atlas_shape_xyz": list(report.atlas_shape),
                  "atlas_mb": report.atlas_mb, "atlas_use": report.atlas_use, "warnings": report.warnings}
    del pyr, atlas

    # peak memory: tracemalloc (in-process, traced numpy allocations) and ru_maxrss (child process)
    gc.collect()
    tracemalloc.start()
    tracemalloc.reset_peak()
    try:
        _preprocess_once(voxels, tf, budget_mb)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    res["tracemalloc_peak_bytes"] = int(peak)
    res["tracemalloc_peak_x"] = peak / nbytes
    d = hwm = None
    if rss:
        d, hwm = _rss_delta(voxels, preset, budget_mb)
    res["maxrss_delta_bytes"] = d
    res["maxrss_delta_x"] = None if d is None else d / nbytes
    res["vmhwm_delta_bytes"] = hwm
    res["vmhwm_delta_x"] = None if hwm is None else hwm / nbytes

    # cached reload from a warm entry
    old = os.environ.get("MRVIEWER_CACHE")
    with tempfile.TemporaryDirectory() as d:
        os.environ["MRVIEWER_CACHE"] = d
        try:
            from mrviewer.preprocess.blocking import build_pyramid
            pyr = build_pyramid(voxels, BLOCK)
            key = cache.fingerprint(voxels, vol.spacing, vol.affine, BLOCK)
            t = time.perf_counter()
            path = cache.save(pyr, key)
            res["cache_save_s"] = time.perf_counter() - t
            res["cache_entry_bytes"] = path.stat().st_size
            del pyr
            fp_runs, load_runs, reload_runs, cached_total_runs = [], [], [], []
            for _ in range(repeats):
                gc.collect()
                t0 = time.perf_counter()
                k = cache.fingerprint(voxels, vol.spacing, vol.affine, BLOCK)
                t1 = time.perf_counter()
                p = cache.load(k)
                t2 = time.perf_counter()
                assert p is not None, "warm cache entry did not load"
                from mrviewer.preprocess.lod import select_lod
                from mrviewer.preprocess.packing import pack
                levels, report = select_lod(p, tf, budget_mb)
                pack(voxels, p, levels, report)
                t3 = time.perf_counter()
                fp_runs.append(t1 - t0)
                load_runs.append(t2 - t1)
                reload_runs.append(t2 - t0)
                cached_total_runs.append(t3 - t0)
                del p
        finally:
            if old is None:
                os.environ.pop("MRVIEWER_CACHE", None)
            else:
                os.environ["MRVIEWER_CACHE"] = old
    res["fingerprint_s"] = statistics.median(fp_runs)
    res["cache_load_s"] = statistics.median(load_runs)
    res["cached_reload_s"] = statistics.median(reload_runs)
    res["cached_reload_runs_s"] = reload_runs
    res["cached_reload_min_s"] = min(reload_runs)
    res["cached_total_s"] = statistics.median(cached_total_runs)
    for k in ("metadata_s", "lod_s", "pack_s", "total_s", "cached_reload_s", "cached_total_s"):
        res[k.replace("_s", "_x_copy")] = res[k] / copy_s if copy_s > 0 else None
    return res


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------
def _fmt(x, nd=3):
    return "-" if x is None else f"{x:.{nd}f}"


def print_report(results: dict, file=sys.stdout) -> None:
    m = results["machine"]
    print(f"machine: {m['cpu_model']}, {m['cpus_usable']} usable cores, {m['python']}, numpy {m['numpy']}, "
          f"{m['platform']}; load average {results['loadavg_start'][0]:.2f} at start, "
          f"{results['loadavg_end'][0]:.2f} at end", file=file)
    print(f"mrviewer from {results['mrviewer']}", file=file)
    print(f"preset {PRESET}, budget {BUDGET_MB:g} MB, blocks {BLOCK}^3; medians of {results['repeats']} runs; "
          "times in s, (x) = multiple of one arr.copy()", file=file)
    hdr = (f"{'volume':32s} {'shape zyx':>13s} {'copy':>6s} {'metadata':>13s} {'lod':>12s} {'pack':>12s} "
           f"{'total':>13s} {'peak tm':>8s} {'rss':>6s} {'reload':>13s}")
    print(hdr, file=file)
    for r in results["volumes"]:
        shape = "x".join(str(s) for s in r["shape_zyx"])

        def tx(k):
            return f"{r[k + '_s']:.3f} ({r[k + '_x_copy']:.1f}x)"
        print(f"{r['name'][:32]:32s} {shape:>13s} {r['copy_s']:6.3f} {tx('metadata'):>13s} {tx('lod'):>12s} "
              f"{tx('pack'):>12s} {tx('total'):>13s} {r['tracemalloc_peak_x']:7.2f}x "
              f"{_fmt(r['maxrss_delta_x'], 2):>5s}x {tx('cached_reload'):>13s}", file=file)
    print("peak tm = tracemalloc peak of one pre-processing / volume bytes; rss = ru_maxrss growth in a fresh "
          "process / volume bytes (VmHWM: " + ", ".join(_fmt(r["vmhwm_delta_x"], 2) + "x" for r in results["volumes"])
          + ")", file=file)
    print("\nThesis Table 5.1 (read excluded from the targets; pack = LOD selection + packing):", file=file)
    print(f"{'volume':32s} {'read':>6s} {'meta-data':>9s} {'pack':>6s} {'total':>6s} {'reduction':>9s}", file=file)
    for r in results["volumes"]:
        t = r["table_5_1"]
        print(f"{r['name'][:32]:32s} {_fmt(t['read_s'], 2):>6s} {t['metadata_s']:9.2f} {t['pack_s']:6.2f} "
              f"{t['total_s']:6.2f} {t['reduction']:7.1f}:1", file=file)
    print("\nThesis Table 5.2 (blocks per level):", file=file)
    print(f"{'volume':32s} {'B0 16^3':>8s} {'B1 8^3':>7s} {'B2 4^3':>7s} {'B3 2^3':>7s} {'B4 1^3':>7s} "
          f"{'invisible':>9s} {'atlas xyz':>13s} {'MB':>5s}", file=file)
    for r in results["volumes"]:
        c = r["lod"]["counts_B"]
        ax = "x".join(str(a) for a in r["lod"]["atlas_shape_xyz"])
        print(f"{r['name'][:32]:32s} {c[0]:8d} {c[1]:7d} {c[2]:7d} {c[3]:7d} {c[4]:7d} {r['lod']['invisible']:9d} "
              f"{ax:>13s} {r['lod']['atlas_mb']:5.1f}", file=file)
    print("\nTargets (issue 2):", file=file)
    for t in results["targets"]:
        print(f"  {'ok  ' if t['met'] else 'MISS'} {t['what']}: {t['value']:.3f} (target {t['target']})", file=file)


def check_targets(volumes: list[dict]) -> list[dict]:
    out = []
    for r in volumes:
        if r["shape_zyx"] == [512, 512, 512]:
            out.append({"what": f"{r['name']}: total", "value": r["total_s"],
                        "target": f"<= {TARGETS['total_s_512^3']} s",
                        "met": r["total_s"] <= TARGETS["total_s_512^3"]})
        out.append({"what": f"{r['name']}: tracemalloc peak / volume bytes", "value": r["tracemalloc_peak_x"],
                    "target": f"<= {TARGETS['peak_x_volume']}",
                    "met": r["tracemalloc_peak_x"] <= TARGETS["peak_x_volume"]})
        if r["maxrss_delta_x"] is not None:
            out.append({"what": f"{r['name']}: ru_maxrss growth / volume bytes", "value": r["maxrss_delta_x"],
                        "target": f"<= {TARGETS['peak_x_volume']}",
                        "met": r["maxrss_delta_x"] <= TARGETS["peak_x_volume"]})
        out.append({"what": f"{r['name']}: cached reload", "value": r["cached_reload_s"],
                    "target": f"<= {TARGETS['cached_reload_s']} s",
                    "met": r["cached_reload_s"] <= TARGETS["cached_reload_s"]})
    return out


def run(quick: bool = False, *, repeats: int | None = None, write: bool | None = None,
        out_dir: str | os.PathLike | None = None, synthetic_n: int | None = None,
        real: bool | None = None, rss: bool | None = None, verbose: bool = True, tag: str = "") -> dict:
    """Run the benchmark; returns the results dict (what the JSON file holds).

    ``quick``: a tiny phantom (48^3 unless ``synthetic_n``), one run, no real CTs, no child
    process, nothing written (unless ``write``). Otherwise: the two real CTs (when found) and the
    512^3 phantom (``benchmarks/phantom.py``), 3 runs each, JSON written to ``benchmarks/results/``.
    """
    from mrviewer.transfer import load_preset
    repeats = repeats or (1 if quick else 3)
    write = (not quick) if write is None else write
    real = (not quick) if real is None else real
    rss = (not quick) if rss is None else rss
    n = synthetic_n or (48 if quick else 512)
    tf = load_preset(PRESET)
    volumes = []
    load_start = os.getloadavg()
    if real:
        for short in SERIES:
            name, path = LABELS[short], series_path(short)
            if not path.is_dir():
                print(f"  skipping {name}: {path} not found", file=sys.stderr)
                continue
            vol, info = load_with_info(short)
            read_s = info["read_s"]
            if verbose:
                print(f"  {name}: read in {read_s:.2f} s, benchmarking ...", file=sys.stderr)
            volumes.append(bench_volume(name, vol, tf, repeats, read_s=read_s, rss=rss))
            del vol
            gc.collect()
    if verbose:
        print(f"  phantom {n}^3: generating ...", file=sys.stderr)
    vol = phantom_volume(n)
    volumes.append(bench_volume(f"phantom {n}^3", vol, tf, repeats, rss=rss))
    import mrviewer
    results = {"benchmark": "preprocess", "date": _dt.datetime.now().isoformat(timespec="seconds"),
               "mrviewer": str(Path(mrviewer.__file__).resolve().parent), "tag": tag,
               "machine": machine_info(), "repeats": repeats, "preset": PRESET, "budget_mb": BUDGET_MB,
               "block_size": BLOCK, "loadavg_start": list(load_start), "loadavg_end": list(os.getloadavg()),
               "volumes": volumes, "targets": check_targets(volumes)}
    if verbose:
        print_report(results)
    if write:
        folder = Path(out_dir) if out_dir is not None else HERE / "results"
        folder.mkdir(parents=True, exist_ok=True)
        suffix = f"-{tag}" if tag else ""
        path = folder / f"preprocess-{socket.gethostname()}-{_dt.date.today().isoformat()}{suffix}.json"
        path.write_text(json.dumps(results, indent=1) + "\n")
        results["json_path"] = str(path)
        if verbose:
            print(f"\nwrote {path}")
    return results


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="a tiny phantom, one run, nothing written")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--no-real", action="store_true", help="skip the real CTs")
    ap.add_argument("--n", type=int, default=None, help="edge of the phantom (default 512)")
    ap.add_argument("--tag", default="", help="suffix of the JSON file name (e.g. 'before')")
    ap.add_argument("--rss-child", metavar="NPY", help=argparse.SUPPRESS)
    ap.add_argument("--preset", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--budget", type=float, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.rss_child:
        _rss_child(a.rss_child, a.preset, a.budget)
        return 0
    run(quick=a.quick, repeats=a.repeats, write=False if a.no_write else None,
        real=False if a.no_real else None, synthetic_n=a.n, tag=a.tag)
    return 0


if __name__ == "__main__":
    sys.exit(main())
