"""Rendering speed: fps of nb, ii and full at 512^2 and 1024^2, 0.5-voxel steps, 32 MB budget.

Thesis Table 5.2 conditions: shading on, the volume filling the viewport (zoom 1.3), a rotating
camera (azimuth steps over the frames), first frame (program compile + texture upload) timed
separately. Both backends: the GLSL 3.3 fragment pass and the same GLSL as a 4.3 compute shader.
Each case is timed in the steady state (:func:`time_case`): rendered continuously for ``--warmup-s``
(default 1 s) first, then each frame's GPU time (a GL time query) and wall time to ``glFinish``, with
the SM clock (``nvidia-smi``) before and after. Volumes are named from their own header
(:func:`benchmarks.data.header_label`).

    python -m benchmarks.render_bench                       # the two real CTs, 512 and 1024
    python -m benchmarks.render_bench --quick               # tiny synthetic volume (CI smoke test)
    python -m benchmarks.render_bench --data-dir .devdata   # volumes packed by transport.py

Writes a JSON file (machine, GL strings, package versions, every figure) to benchmarks/results/.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import socket
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.data import load_with_info, write_json
from benchmarks.steady import WARMUP_S, sm_clock_mhz, warm_up
from mrviewer.camera import Camera
from mrviewer.render.context import create_context, gl_info
from mrviewer.render.volume_object import MultiResolutionObject
from mrviewer.render.raycast import RayCaster
from mrviewer.transfer import load_preset
from mrviewer.volume import Volume
from mrviewer.preprocess.request import PreprocessRequest

ROOT = Path(__file__).resolve().parents[1]


def machine() -> dict:
    cpu = ""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import moderngl
    return {"host": socket.gethostname(), "platform": platform.platform(), "cpu": cpu, "cores": os.cpu_count(),
            "python": platform.python_version(), "numpy": np.__version__, "moderngl": moderngl.__version__}


def synthetic(n: int = 48) -> Volume:
    z, y, x = np.mgrid[:n, :n, :n].astype(np.float32)
    r = np.sqrt((x - n / 2) ** 2 + (y - n / 2) ** 2 + (z - n / 2) ** 2)
    vox = np.where(r < n * 0.4, 40, -1000) + np.where(np.abs(r - n * 0.3) < 2, 900, 0)
    return Volume(vox.astype(np.int16), (1.0, 1.0, 1.0), np.eye(4), "CT", "HU", "synthetic sphere")


def time_case(ctx, rc, obj, size: int, opts: dict, frames: int, warmup_s: float = WARMUP_S,
              max_case_s: float | None = None) -> dict:
    """One case in the steady state: the first frame (the program's compile and first use) timed alone; then
    frames of a camera turning about the volume rendered continuously for at least ``warmup_s``; then ``frames``
    frames timed, each by a GL time query (the GPU's time) and by the wall clock to ``glFinish`` (what a viewer
    waits), the SM clock read before and after (:func:`sm_clock_mhz`). ``max_case_s`` stops the timed frames once
    they took that long (after at least 2)."""
    def cam(i: int) -> Camera:
        return Camera(azimuth=i * 360.0 / max(frames, 1), elevation=10, zoom=1.3)

    t1 = time.perf_counter()
    rc.render(obj, cam(0), (size, size), readback=False, **opts)
    first = time.perf_counter() - t1
    warm = warm_up(lambda i: rc.render(obj, cam(i), (size, size), readback=False, **opts), warmup_s)
    clock = sm_clock_mhz()
    query = ctx.query(time=True)
    wall, gpu = [], []
    for i in range(frames):
        if max_case_s is not None and i >= 2 and sum(wall) > max_case_s:
            break
        t = time.perf_counter()
        with query:
            rc.render(obj, cam(i + 1), (size, size), readback=False, **opts)
        wall.append(time.perf_counter() - t)
        gpu.append(query.elapsed * 1e-9)
    clock_after = sm_clock_mhz()
    # a query that does not see the work (llvmpipe's, of compute dispatches: 1 ns) is not a GPU time
    measured = float(np.median(gpu)) > 0.01 * float(np.median(wall))
    return {"frames": len(wall), "fps": len(wall) / sum(wall), "median_ms": 1000 * float(np.median(wall)),
            "gpu_median_ms": 1000 * float(np.median(gpu)) if measured else None,
            "fps_gpu": len(gpu) / sum(gpu) if measured else None,
            "first_frame_s": first, "warmup_s": float(warmup_s), "warmup_frames": warm,
            "sm_clock_mhz": clock, "sm_clock_after_mhz": clock_after}


def _ms(v) -> str:
    return "     n/a" if v is None else f"{v:8.2f} ms"


def bench_volume(ctx, vol, name, sizes, modes, backends, frames, budget, preset, shading=True, *,
                 deadline: float | None = None, skip: dict | None = None, ii_corners: str = "auto",
                 max_case_s: float | None = None, warmup_s: float = WARMUP_S) -> list[dict]:
    """Rows of fps per backend, size and mode for one volume (each case timed in the steady state: :func:`time_case`).

    ``max_case_s``: stop a case's frames once they took this long (after at least 2 frames); the
    row's ``frames`` says how many were timed.

    ``skip``: mode -> reason, recorded instead of measured (e.g. ``full`` of a volume too big for
    the machine); ``deadline``: a ``time.monotonic()`` after which the remaining cases are
    recorded as skipped ("time budget") instead of measured.
    """
    skip = dict(skip or {})
    tf = load_preset(preset)
    t0 = time.perf_counter()
    obj = MultiResolutionObject.of(ctx, vol, tf, PreprocessRequest(strategy="thesis", use_cache=False, progress=False),
                                   budget_mb=budget)
    ctx.finish()
    t_pre = time.perf_counter() - t0
    r = obj.report
    rows = []
    try:
        for backend in backends:
            rc = RayCaster(ctx, backend=backend, ii_corners=ii_corners)
            try:
                for size in sizes:
                    for mode in modes:
                        why = skip.get(mode)
                        if why is None and deadline is not None and time.monotonic() > deadline:
                            why = "time budget"
                        if why is not None:
                            rows.append({"volume": name, "dims": list(vol.shape_xyz), "backend": backend,
                                         "size": size, "shading": shading, "mode": mode, "skipped": why,
                                         "budget_mb": budget, "preset": preset, "B": r.counts,
                                         "invisible": r.invisible, "reduction": r.reduction,
                                         "atlas_mb": r.atlas_mb, "preprocess_upload_s": t_pre})
                            print(f"{name:6s} {backend:8s} {size:5d}^2 {mode:4s} skipped: {why}", flush=True)
                            continue
                        # "full-noskip": the traditional pipeline, full without the index's empty-space skipping;
                        # "nb-adaptive", "ii-adaptive": RenderSettings.adaptive_step (a level-l sample for 2^l steps)
                        opts = {"mode": mode.split("-")[0], "shading": shading, "skip_empty": mode != "full-noskip",
                                "adaptive_step": mode.endswith("-adaptive")}
                        case = time_case(ctx, rc, obj, size, opts, frames, warmup_s, max_case_s)
                        row = {"volume": name, "dims": list(vol.shape_xyz), "backend": backend, "size": size,
                               "shading": shading, "ii_corners": rc.ii_corners, "mode": mode, **case,
                               "budget_mb": budget, "preset": preset, "B": r.counts, "invisible": r.invisible,
                               "reduction": r.reduction, "atlas_mb": r.atlas_mb, "preprocess_upload_s": t_pre}
                        rows.append(row)
                        clock = "" if case["sm_clock_mhz"] is None else f", SM {case['sm_clock_mhz']} MHz"
                        print(f"{name:6s} {backend:8s} {size:5d}^2 {mode:4s} {'shaded' if shading else 'unshaded'} "
                              f"{row['fps']:8.2f} fps (median {row['median_ms']:8.2f} ms wall, "
                              f"{_ms(row['gpu_median_ms'])} GPU; first frame {row['first_frame_s']:6.2f} s{clock})",
                              flush=True)
            finally:
                rc.release()
    finally:
        obj.release()
    return rows


def run(quick: bool = False, volumes=("chest", "head"), sizes=(512, 1024), modes=("nb", "ii", "full"),
        backends=("fragment", "compute"), frames: int = 12, budget: float = 32.0, preset: str = "CT-Bone",
        data_dir: Path | None = None, out: Path | None = None, ctx=None, shading=(True,),
        ii_corners="auto", warmup_s: float = WARMUP_S) -> dict:
    own_ctx = ctx is None
    if ctx is None:
        try:
            ctx = create_context(430)      # the compute backend needs 4.3; NVIDIA gives 3.3 when asked for 3.3
        except Exception:
            ctx = create_context(330)
    if ctx.version_code < 430:
        backends = tuple(b for b in backends if b != "compute")
    result = {"date": _dt.datetime.now().isoformat(timespec="seconds"), "machine": machine(), "gl": gl_info(ctx),
              "step_voxels": 0.5, "rows": []}
    print(f"GL: {result['gl']['GL_RENDERER']} ({result['gl']['GL_VERSION']})", flush=True)
    if quick:
        result["rows"] += bench_volume(ctx, synthetic(), "synthetic48", (64,), modes, backends, 3, 1.0, preset,
                                       warmup_s=min(warmup_s, 0.05))
    else:
        for name in volumes:
            vol, info = load_with_info(name, data_dir)
            for sh in shading:
                rows = bench_volume(ctx, vol, name, sizes, modes, backends, frames, budget, preset, sh,
                                    ii_corners=ii_corners, warmup_s=warmup_s)
                result["rows"] += [{**row, "label": info["label"]} for row in rows]
    if own_ctx:
        ctx.release()
    if out is not None:
        write_json(out, result)
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--volumes", nargs="+", default=["chest", "head"])
    p.add_argument("--sizes", nargs="+", type=int, default=[512, 1024])
    p.add_argument("--modes", nargs="+", default=["nb", "ii", "full"],
                   help="nb, ii, full, full-noskip (full without empty-space skipping), nb-adaptive, ii-adaptive "
                        "(adaptive sampling per level)")
    p.add_argument("--backends", nargs="+", default=["fragment", "compute"])
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--budget", type=float, default=32.0)
    p.add_argument("--preset", default="CT-Bone")
    p.add_argument("--data-dir", type=Path, default=None)
    p.add_argument("--shading", nargs="+", default=["on"], choices=["on", "off"])
    p.add_argument("--ii-corners", default="auto", choices=["auto", "sparse", "dense"])
    p.add_argument("--warmup-s", type=float, default=WARMUP_S,
                   help="seconds each case renders before it is timed (default %(default)s)")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    out = a.out or ROOT / "benchmarks" / "results" / (
        f"render-{socket.gethostname()}-{_dt.date.today().isoformat()}{'-quick' if a.quick else ''}.json")
    run(a.quick, a.volumes, a.sizes, a.modes, a.backends, a.frames, a.budget, a.preset, a.data_dir, out,
        shading=tuple(v == "on" for v in a.shading), ii_corners=a.ii_corners, warmup_s=a.warmup_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
