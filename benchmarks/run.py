"""The benchmark, in one run: thesis Tables 5.1 and 5.2, quality against budget, VTK side by side.

Parts (``--parts``, default all):

* ``tables``  -- per volume, Table 5.1 (read, meta-data, pack, total seconds, reduction; one
  ``arr.copy()`` as the machine's yardstick; peak memory; cached reload) through
  ``preprocess_bench.bench_volume``, and Table 5.2 (B0..B4, NB / II / full fps at each viewport,
  0.5-voxel steps, shading on, zoom 1.3 so the volume fills the viewport, the camera turning a
  full circle in azimuth over the frames; the first frame -- upload + compile -- separately)
  through ``render_bench.bench_volume``;
* ``quality`` -- ``quality_bench``: PSNR, mean CIELUV Delta E, share of Delta E > 6 of NB and II
  against full, budgets 100 % .. 1 % of the volume's bytes, on the real CTs, CT-Bone and skin;
* ``peer``    -- ``vtk_peer``: the same volume, TF (Slicer CT-Bone), camera, viewport and step in
  VTK's GPU ray cast mapper (raw VTK, optionally through PyVista), fps, first frame, memory,
  the two pictures side by side; "vtk not available" when VTK does not import.

Volumes (``--volumes``, loaded by ``benchmarks/data.py``): ``chest`` and ``head`` (the real CTs:
``--data-dir DIR`` holding ``chest.vol`` / ``head.vol`` from ``transport.py``, else ../shared/data
through ``mrviewer.reading.read_volume``) and ``phantomN`` (``benchmarks/phantom.py`` at N^3,
generated here). One volume is in memory at a time.

Profiles: the default is the CPU one (small viewports and few frames, so that a 2-core llvmpipe
machine finishes in minutes); ``--gpu`` is the thesis's conditions (512^2 and 1024^2 viewports,
24 frames, both backends, 1024^3 in full mode too); ``--quick`` is a seconds-long smoke test
on a tiny phantom. Every option below overrides the profile.

``--budget-seconds S`` guards the wall time: a part or case that would start after S seconds
is recorded as skipped ("time budget"), the peer's children are given the time left and killed
at its end. The JSON is rewritten after every part, so a run cut short still leaves its figures.

Output: ``bench-<host>-<date>[-tag].json`` (machine, CPU, GL vendor/renderer/version strings,
package versions, every figure) and ``.md`` (the tables) in ``--out`` (default
benchmarks/results/), PNGs (``quality_budget_<profile>.png``, ``quality_examples_<profile>.png``,
``peer_side_by_side_<profile>.png``) in ``--images`` (default docs/images/, or ``--out`` when
given).

    python -m benchmarks.run                                          # CPU run, everything
    python -m benchmarks.run --gpu --data-dir .devdata --out $OUT/bench --budget-seconds 480
    python -m benchmarks.run --quick --out /tmp/q                     # smoke test
"""
from __future__ import annotations

import argparse
import datetime as _dt
import gc
import importlib
import json
import math
import os
import resource
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks import preprocess_bench, quality_bench, render_bench, vtk_peer
from benchmarks.data import load_with_info
from benchmarks.steady import WARMUP_S

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

PROFILES = {
    "cpu": dict(volumes=["chest", "head", "phantom512", "phantom1024"], sizes=[64, 128], frames=3,
                backends=["fragment"], repeats=3, rss=True, quality_size=192, quality_volumes=["chest", "head"],
                quality_presets=["CT-Bone", "skin"], budgets=[100, 50, 25, 12, 6, 3, 1.5, 1],
                peer_volumes=["phantom512"], peer_sizes=[192], peer_frames=4, peer_api=["vtk"],
                peer_backends=["fragment"], full_max_voxels=512 ** 3, peer_max_voxels=512 ** 3,
                budget_seconds=1500.0, max_case_s=None, modes=["nb", "ii", "full"], warmup_s=WARMUP_S),
    "gpu": dict(volumes=["chest", "head", "phantom512", "phantom1024"], sizes=[512, 1024], frames=24,
                backends=["fragment", "compute"], repeats=3, rss=True, quality_size=512,
                quality_volumes=["chest", "head"], quality_presets=["CT-Bone", "skin"],
                budgets=[100, 50, 25, 12, 6, 3, 1.5, 1], peer_volumes=["phantom512"], peer_sizes=[512, 1024],
                peer_frames=24, peer_api=["vtk"], peer_backends=["fragment", "compute"],
                full_max_voxels=2048 ** 3, peer_max_voxels=2048 ** 3, budget_seconds=480.0,
                max_case_s=6.0, modes=["nb", "ii", "full", "full-noskip"], warmup_s=WARMUP_S),
    "quick": dict(volumes=["phantom32"], sizes=[32], frames=2, backends=["fragment"], repeats=1, rss=False,
                  quality_size=32, quality_volumes=["phantom32"], quality_presets=["CT-Bone"], budgets=[100, 10],
                  peer_volumes=["phantom32"], peer_sizes=[32], peer_frames=2, peer_api=["vtk"],
                  peer_backends=["fragment"], full_max_voxels=512 ** 3, peer_max_voxels=512 ** 3,
                  budget_seconds=300.0, max_case_s=None, modes=["nb", "ii", "full"], warmup_s=0.05),
}
BASE_BUDGET_MB = 32.0          # Table 5.2 budget for volumes up to 512^3 (the thesis's 256^3 16-bit texture)


def budget_for(vol, base_mb: float) -> float:
    """``base_mb`` for volumes up to 512^3 voxels, scaled with the voxel count above (1024^3: 8x)."""
    return float(base_mb) * max(1.0, vol.voxels.size / 512 ** 3)


# --------------------------------------------------------------------------------------------
# machine and packages
# --------------------------------------------------------------------------------------------
def _version(mod: str):
    try:
        import importlib.metadata as md
        return md.version(mod)
    except Exception:
        try:
            return getattr(importlib.import_module(mod), "__version__", "importable")
        except Exception:
            return None


def packages() -> dict:
    out = {k: _version(k) for k in ("numpy", "moderngl", "matplotlib", "tqdm", "pyvista", "pynvml",
                                    "nvidia-ml-py", "pydicom", "OpenImageIO")}
    out["vtk"] = vtk_peer.vtk_status().get("vtk")
    out["mrviewer"] = _version("mrviewer")
    return out


def git_info() -> dict:
    try:
        rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10)
        if rev.returncode != 0:
            return {}
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain"], capture_output=True,
                               text=True, timeout=10).stdout
        return {"commit": rev.stdout.strip(), "dirty_files": len([ln for ln in dirty.splitlines() if ln.strip()])}
    except (OSError, subprocess.SubprocessError):
        return {}


def machine() -> dict:
    m = preprocess_bench.machine_info()
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                m["mem_total_bytes"] = int(line.split()[1]) * 1024
    except OSError:
        pass
    m["loadavg"] = list(os.getloadavg())
    smi = shutil.which("nvidia-smi")
    if smi:
        try:
            q = subprocess.run([smi, "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
                               capture_output=True, text=True, timeout=20).stdout.strip()
            m["gpus"] = [ln.strip() for ln in q.splitlines() if ln.strip()]
        except (OSError, subprocess.SubprocessError):
            pass
    return m


# --------------------------------------------------------------------------------------------
# output
# --------------------------------------------------------------------------------------------
def _clean(x):
    """JSON-safe: numpy scalars to Python, non-finite floats to strings."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else ("inf" if x > 0 else "-inf" if x < 0 else "nan")
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, Path):
        return str(x)
    return x


def write_json(results: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_clean(results), indent=1) + "\n")
    os.replace(tmp, path)


def _f(x, nd=2):
    return "–" if x is None else f"{x:.{nd}f}"


def markdown(results: dict) -> str:
    """The tables of this run, as docs/benchmarks.md shows them."""
    m, gl = results["machine"], results.get("gl") or {}
    out = [f"Run of {results['date']} (`{results.get('json_name', '')}`), profile `{results['profile']}`: "
           f"{m.get('cpu_model')}, {m.get('cpus_usable')} usable cores, "
           f"{(m.get('mem_total_bytes') or 0) / 2**30:.0f} GiB; GL: {gl.get('GL_VENDOR')} / "
           f"{gl.get('GL_RENDERER')} / {gl.get('GL_VERSION')}"
           + (f"; GPUs: {', '.join(m['gpus'])}" if m.get("gpus") else "") + ".", ""]
    t51 = results.get("table_5_1") or []
    if t51:
        out += ["Table 5.1 (seconds; *pack* = LOD selection + packing; *total* includes reading; `arr.copy()` "
                "is one numpy pass over the same array; peak = extra memory / volume bytes):", "",
                "| data | size x×y×z | read | meta-data | pack | total | reduction | `arr.copy()` | total / copy "
                "| peak (tracemalloc) | peak (RSS) | cached reload | budget MB |", "|" + "---|" * 13]
        for r in t51:
            t = r["table_5_1"]
            x, y, z = r["shape_zyx"][2], r["shape_zyx"][1], r["shape_zyx"][0]
            read = _f(t["read_s"]) if t["read_s"] is not None else f"– (gen. {_f(r.get('generate_s'), 1)})"
            out.append(f"| {r['name']} | {x}×{y}×{z} | {read} | {t['metadata_s']:.2f} | {t['pack_s']:.2f} | "
                       f"{t['total_s']:.2f} | {t['reduction']:.1f}:1 | {r['copy_s']:.3f} | "
                       f"{r['total_x_copy']:.0f}× | {r['tracemalloc_peak_x']:.2f}× | "
                       f"{_f(r.get('maxrss_delta_x'))}{'×' if r.get('maxrss_delta_x') is not None else ''} | "
                       f"{r['cached_reload_s']:.3f} | {r['budget_mb']:g} |")
        out.append("")
    rows = results.get("table_5_2") or []
    if rows:
        out += ["Table 5.2 (fps over the rotating camera; first frame = upload + compile + one frame, seconds):", "",
                "| data | B0 | B1 | B2 | B3 | B4 | invisible | reduction | budget MB | backend | viewport | "
                "NB fps | II fps | full fps | full without skipping fps | first frame NB / II / full (s) |",
                "|" + "---|" * 16]
        keyed = {}
        for r in rows:
            keyed.setdefault((r["volume"], r["backend"], r["size"]), {})[r["mode"]] = r
        for (vol, backend, size), md in keyed.items():
            any_r = next(iter(md.values()))
            B = any_r["B"]

            def fps(mode):
                r = md.get(mode)
                if r is None:
                    return "–"
                return f"*{r['skipped']}*" if "skipped" in r else f"{r['fps']:.2f}"

            def first(mode):
                r = md.get(mode)
                return "–" if r is None or "skipped" in r else f"{r['first_frame_s']:.2f}"
            out.append(f"| {vol} | " + " | ".join(str(b) for b in B) + f" | {any_r['invisible']} | "
                       f"{any_r['reduction']:.1f}:1 | {any_r['budget_mb']:g} | {backend} | {size}² | {fps('nb')} | "
                       f"{fps('ii')} | {fps('full')} | {fps('full-noskip')} | "
                       f"{first('nb')} / {first('ii')} / {first('full')} |")
        out.append("")
    q = results.get("quality")
    if q and q.get("cases"):
        out += [f"Quality against budget ({q['size'][0]}×{q['size'][1]}, {len(q['cameras'])} cameras pooled, "
                "metrics against `full`; ΔE>6 = share of pixels):", "", quality_bench.markdown(q), ""]
    peers = results.get("peer") or []
    for p in peers:
        if "skipped" in p:
            out += [f"Peer on {p.get('volume')}: skipped ({p['skipped']}).", ""]
            continue
        vt = ", ".join(f"{k}: {v.get('status')}" for k, v in p.get("vtk", {}).items())
        mrv = p.get("mrviewer", {})
        out += [f"Peer on {p['volume']} ({'×'.join(map(str, p['dims_xyz']))}), {p['preset']}, "
                f"{p['frames']} frames; mrviewer: {mrv.get('status')}; VTK {vt}.", ""]
        if p.get("ratios"):
            out += ["| viewport | mode | backend | mrviewer fps | VTK fps | **mrviewer / VTK** | "
                    "first frame mrviewer / VTK (s) |", "|" + "---|" * 7]
            for r in p["ratios"]:
                out.append(f"| {r['size'][0]}² | {r['mode']} | {r['backend']} ({r['api']}) | {r['mrviewer_fps']:.2f} | "
                           f"{r['vtk_fps']:.2f} | **{r['ratio']:.2f}** | {_f(r.get('first_frame_mrviewer_s'))} / "
                           f"{_f(r.get('first_frame_vtk_s'))} |")
            out.append("")
        if p.get("compare"):
            out += ["| viewport | mrviewer mode vs VTK | PSNR | mean ΔE | ΔE>6 | silhouette IoU | "
                    "centroid offset (px) |",
                    "|" + "---|" * 7]
            for c in p["compare"]:
                off = c.get("centroid_offset_px") or [float("nan")] * 2
                out.append(f"| {c['size'][0]}² | {c['mode']} vs VTK ({c['api']}) | {c['psnr']:.1f} | "
                           f"{c['mean_de']:.2f} | "
                           f"{100 * c['share_de_gt6']:.1f} % | {_f(c.get('silhouette_iou'), 3)} | "
                           f"{off[0]:+.2f}, {off[1]:+.2f} |")
            out.append("")
        mem = _peer_memory(p)
        if mem:
            out += ["| renderer | RSS before (MiB) | RSS after first frame / objects (MiB) | peak RSS (MiB) | "
                    "GPU memory used, change (MiB) |", "|---|---|---|---|---|"] + mem + [""]
    if results.get("skipped"):
        out += ["Skipped: " + "; ".join(results["skipped"]), ""]
    return "\n".join(out)


def _mib(b):
    return "–" if b is None else f"{b / 2**20:.0f}"


def _peer_memory(p: dict) -> list[str]:
    lines = []
    mrv = p.get("mrviewer", {})
    if mrv.get("status") == "ok":
        m = mrv["memory"]
        before = m.get("rss_before", {}).get("VmRSS")
        for kind in ("full", "multi"):
            a = m.get(f"rss_after_{kind}")
            if a is None:
                continue
            g0, g1 = m.get("gpu_before"), m.get(f"gpu_after_{kind}")
            gd = None
            if g0 and g1 and g0.get("device_used_bytes") is not None and g1.get("device_used_bytes") is not None:
                gd = g1["device_used_bytes"] - g0["device_used_bytes"]
            lines.append("| mrviewer ("
                         f"{'full texture' if kind == 'full' else 'atlas, ' + str(p['budget_mb']) + ' MB'}) | "
                         f"{_mib(before)} | {_mib(a.get('VmRSS'))} | {_mib(a.get('VmHWM'))} | {_mib(gd)} |")
    for api, v in p.get("vtk", {}).items():
        if v.get("status") != "ok":
            continue
        m = v["memory"]
        g0, g1 = m.get("gpu_before"), m.get("gpu_after_first_frame")
        gd = None
        if g0 and g1 and g0.get("device_used_bytes") is not None and g1.get("device_used_bytes") is not None:
            gd = g1["device_used_bytes"] - g0["device_used_bytes"]
        lines.append(f"| VTK ({api}) | {_mib(m.get('rss_before', {}).get('VmRSS'))} | "
                     f"{_mib(m.get('rss_after_first_frame', {}).get('VmRSS'))} | "
                     f"{_mib(m.get('rss_end', {}).get('VmHWM'))} | {_mib(gd)} |")
    return lines


# --------------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------------
def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--gpu", action="store_true", help="the GPU profile (512^2/1024^2, 24 frames, both backends)")
    g.add_argument("--quick", action="store_true", help="a seconds-long smoke test on a tiny phantom")
    ap.add_argument("--parts", nargs="+", choices=["tables", "quality", "peer"], default=["tables", "quality", "peer"])
    ap.add_argument("--volumes", nargs="+", help="Table 5.1/5.2 volumes: chest head phantomN ...")
    ap.add_argument("--data-dir", type=Path, default=None, help="folder with chest.vol / head.vol (transport.py)")
    ap.add_argument("--out", type=Path, default=None, help="folder for the JSON and .md (default benchmarks/results)")
    ap.add_argument("--images", type=Path, default=None, help="folder for the PNGs (default docs/images, or --out)")
    ap.add_argument("--tag", default="", help="suffix of the file names")
    ap.add_argument("--budget-seconds", type=float, default=None, help="wall-time guard (profile default)")
    ap.add_argument("--preset", default="CT-Bone", help="TF of Tables 5.1/5.2 and the peer (default CT-Bone)")
    ap.add_argument("--budget-mb", type=float, default=BASE_BUDGET_MB,
                    help="Table 5.1/5.2 texture budget for volumes up to 512^3, scaled with the voxels above")
    ap.add_argument("--sizes", nargs="+", type=int, help="Table 5.2 viewports (square)")
    ap.add_argument("--frames", type=int, help="Table 5.2 frames per case")
    ap.add_argument("--backends", nargs="+", choices=["fragment", "compute"])
    ap.add_argument("--modes", nargs="+", choices=["nb", "ii", "full", "full-noskip"],
                    help="Table 5.2 modes (full-noskip: full without empty-space skipping; GPU profile: all four)")
    ap.add_argument("--repeats", type=int, help="Table 5.1 runs per volume (median)")
    ap.add_argument("--no-rss", action="store_true", help="skip the peak-RSS child of Table 5.1")
    ap.add_argument("--full-max-voxels", type=float, help="largest volume rendered in full mode (default: CPU 512^3)")
    ap.add_argument("--quality-volumes", nargs="+")
    ap.add_argument("--quality-presets", nargs="+")
    ap.add_argument("--quality-size", type=int)
    ap.add_argument("--budgets", nargs="+", type=float, help="quality budgets, %% of the volume's bytes")
    ap.add_argument("--peer-volumes", nargs="+")
    ap.add_argument("--peer-sizes", nargs="+", type=int)
    ap.add_argument("--peer-frames", type=int)
    ap.add_argument("--peer-api", nargs="+", choices=["vtk", "pyvista"])
    ap.add_argument("--peer-backends", nargs="+", choices=["fragment", "compute"])
    ap.add_argument("--peer-max-voxels", type=float, help="largest volume given to the peer (default: CPU 512^3)")
    ap.add_argument("--max-case-s", type=float, help="stop timing a case's frames after this many seconds "
                    "(at least 2 frames; GPU profile 6 s, CPU none)")
    ap.add_argument("--warmup-s", type=float, help="seconds each frame case renders before it is timed "
                    "(the steady state; default 1 s, quick 0.05)")
    a = ap.parse_args(argv)
    a.profile = "gpu" if a.gpu else "quick" if a.quick else "cpu"
    prof = PROFILES[a.profile]
    for k, v in prof.items():
        if getattr(a, k, None) is None:
            setattr(a, k, v)
    if a.no_rss:
        a.rss = False
    return a


def run(argv=None, ctx=None) -> dict:
    """Run the benchmark; ``ctx``: a moderngl context to use (else one is made and released)."""
    a = parse(argv)
    t_start = time.monotonic()
    deadline = t_start + float(a.budget_seconds)
    write = a.out is not None or a.profile != "quick"
    out_dir = Path(a.out) if a.out is not None else HERE / "results"
    img_dir = Path(a.images) if a.images is not None else (out_dir if a.out is not None else ROOT / "docs" / "images")
    stem = f"bench-{socket.gethostname()}-{_dt.date.today().isoformat()}-{a.profile}" + (f"-{a.tag}" if a.tag else "")
    json_path = out_dir / f"{stem}.json"

    from mrviewer.render.context import create_context, gl_info
    own_ctx = ctx is None
    if own_ctx:
        try:
            ctx = create_context(430)   # the compute backend needs 4.3 (NVIDIA gives 3.3 when asked for 3.3)
        except Exception:
            ctx = create_context(330)
    results = {"benchmark": "mrviewer benchmarks/run.py", "date": _dt.datetime.now().isoformat(timespec="seconds"),
               "profile": a.profile, "argv": list(sys.argv[1:] if argv is None else argv),
               "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
               "machine": machine(), "gl": gl_info(ctx), "packages": packages(), "git": git_info(),
               "python_executable": sys.executable, "json_name": json_path.name,
               "conditions": {"step_voxels": 0.5, "shading": True, "zoom": 1.3, "elevation": 10,
                              "camera_path": "azimuth (i+1)*360/frames", "preset": a.preset,
                              "budget_rule": f"{a.budget_mb:g} MB up to 512^3 voxels, "
                                             "scaled with the voxel count above"},
               "volumes": [], "table_5_1": [], "table_5_2": [], "quality": None, "peer": [], "skipped": []}
    print(f"mrviewer benchmarks, profile {a.profile}; GL: {results['gl'].get('GL_RENDERER')} "
          f"({results['gl'].get('GL_VERSION')}); time budget {a.budget_seconds:.0f} s", flush=True)

    def save():
        results["wall_s"] = time.monotonic() - t_start
        results["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        results["loadavg_end"] = list(os.getloadavg())
        if write:
            write_json(results, json_path)
            (out_dir / f"{stem}.md").write_text(markdown(results) + "\n")

    def late(what: str) -> bool:
        if time.monotonic() > deadline:
            results["skipped"].append(f"{what}: time budget")
            print(f"  skipped {what}: time budget", file=sys.stderr, flush=True)
            return True
        return False

    want_tables = "tables" in a.parts
    want_quality = "quality" in a.parts
    want_peer = "peer" in a.parts
    order = []
    for v in (a.volumes if want_tables else []) + (a.quality_volumes if want_quality else []) + \
            (a.peer_volumes if want_peer else []):
        if v not in order:
            order.append(v)
    try:
        for name in order:
            if late(f"volume {name}"):
                continue
            try:
                vol, info = load_with_info(name, a.data_dir)
            except (FileNotFoundError, OSError) as exc:
                results["skipped"].append(f"{name}: {exc}")
                print(f"  skipped {name}: {exc}", file=sys.stderr)
                continue
            label = info["label"]
            results["volumes"].append({"name": name, "label": label, "dims_xyz": list(vol.shape_xyz),
                                       "spacing_mm": list(vol.spacing), "bytes": int(vol.voxels.nbytes),
                                       "value_range": list(vol.value_range), **info})
            print(f"{label}: {'x'.join(map(str, vol.shape_xyz))}, {vol.voxels.nbytes / 2**20:.0f} MiB, "
                  f"{info['how']} in {info.get('read_s') or info.get('generate_s'):.2f} s", flush=True)
            budget = budget_for(vol, a.budget_mb)
            if want_tables and name in a.volumes and not late(f"Table 5.1 {name}"):
                from mrviewer.transfer import load_preset
                r = preprocess_bench.bench_volume(label, vol, load_preset(a.preset), a.repeats, read_s=info["read_s"],
                                                  rss=a.rss, budget_mb=budget, preset=a.preset)
                r["generate_s"] = info.get("generate_s")
                r["how"] = info["how"]
                results["table_5_1"].append(r)
                print(f"  Table 5.1: meta-data {r['metadata_s']:.2f} s, pack {r['table_5_1']['pack_s']:.2f} s, "
                      f"total {r['table_5_1']['total_s']:.2f} s, reduction {r['lod']['reduction']:.1f}:1, "
                      f"copy {r['copy_s']:.3f} s", flush=True)
                save()
            if want_tables and name in a.volumes and not late(f"Table 5.2 {name}"):
                skip = {}
                if vol.voxels.size > a.full_max_voxels:
                    skip["full"] = skip["full-noskip"] = (f"skipped ({vol.voxels.nbytes / 2**30:.0f} GiB "
                                                          f"full texture; --full-max-voxels)")
                backends = [b for b in a.backends if b != "compute" or ctx.version_code >= 430]
                if len(backends) < len(a.backends):
                    results["skipped"].append(f"compute backend: GL {ctx.version_code} < 4.3")
                rows = render_bench.bench_volume(ctx, vol, label, a.sizes, a.modes, backends, a.frames, budget,
                                                 a.preset, True, deadline=deadline, skip=skip,
                                                 max_case_s=a.max_case_s, warmup_s=a.warmup_s)
                results["table_5_2"] += rows
                save()
                gc.collect()
            if want_quality and name in a.quality_volumes:
                # run it now: one volume in memory at a time
                if not late(f"quality {name}"):
                    q = quality_bench.run({name: vol}, ctx=ctx, presets=a.quality_presets, budgets_pct=a.budgets,
                                          size=a.quality_size, deadline=deadline, labels={name: label})
                    if results["quality"] is None:
                        results["quality"] = q
                    else:
                        results["quality"]["cases"] += q["cases"]
                    save()
            if want_peer and name in a.peer_volumes and not late(f"peer {name}"):
                if vol.voxels.size > a.peer_max_voxels:
                    results["peer"].append({"volume": label, "skipped": f"{'x'.join(map(str, vol.shape_xyz))} "
                                            f"is over this profile's peer limit (--peer-max-voxels)"})
                else:
                    p = vtk_peer.run_peer(vol, label, preset=a.preset, sizes=[(s, s) for s in a.peer_sizes],
                                          frames=a.peer_frames, apis=a.peer_api, backends=a.peer_backends,
                                          budget_mb=budget, time_s=deadline - time.monotonic(),
                                          max_case_s=a.max_case_s, warmup_s=a.warmup_s,
                                          image_path=img_dir / f"peer_side_by_side_{a.profile}"
                                                                f"{'_' + name if len(a.peer_volumes) > 1 else ''}"
                                                                f"{('_' + a.tag) if a.tag else ''}.png"
                                          if write else None)
                    results["peer"].append(p)
                    vtk_peer.print_peer(p, sys.stdout)
                save()
            del vol
            gc.collect()
        q = results["quality"]
        if q and write and q.get("cases"):
            tag = f"_{a.tag}" if a.tag else ""
            gl = results["gl"].get("GL_RENDERER", "")
            q["plot"] = quality_bench.plot(q, img_dir / f"quality_budget_{a.profile}{tag}.png",
                                           f"NB (dashed) and II (solid) against full, {q['size'][0]}x{q['size'][1]}, "
                                           f"{len(q['cameras'])} cameras; {gl}")
            q["examples"] = quality_bench.plot_examples(q, img_dir / f"quality_examples_{a.profile}{tag}.png",
                                                        f"at {quality_bench.EXAMPLE_PCT:g} % of the volume's "
                                                        f"bytes; {gl}")
    finally:
        if own_ctx:
            ctx.release()
        save()
    if write:
        print(f"wrote {json_path} and {json_path.with_suffix('.md')}")
    print("\n" + markdown(results))
    results["json_path"] = str(json_path) if write else None
    return results


def main(argv=None) -> int:
    run(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
