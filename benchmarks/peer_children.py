"""The peer's children: each renderer in its own process, as a spec file says (:mod:`benchmarks.vtk_peer`).

:func:`child_vtk` (VTK's GPU ray cast mapper, raw VTK or PyVista, on the scene of
:mod:`benchmarks.vtk_scene`) and :func:`child_mrviewer` (full / nb / ii, each backend) load the
volume the parent wrote, render the picture per viewport, time the rotating camera and measure the
process (:func:`rss_bytes`, :func:`gpu_memory`). The parent starts them as
``python -m benchmarks.vtk_peer --child vtk|mrviewer --spec SPEC.json --result RESULT.json``.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

from benchmarks.vtk_scene import _gl_strings, _readback, _set_vtk_camera, camera_params, vtk_image, vtk_property
from benchmarks.steady import WARMUP_S, sm_clock_mhz, warm_up
from mrviewer.preprocess.request import PreprocessRequest


# --------------------------------------------------------------------------------------------
# measuring and loading (both children)
# --------------------------------------------------------------------------------------------
def rss_bytes() -> dict:
    """VmRSS and VmHWM (peak) of this process, bytes (Linux), else {}."""
    out = {}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM"):
                out[k] = int(v.split()[0]) * 1024
    except OSError:
        pass
    return out


def gpu_memory() -> dict | None:
    """GPU memory in use: the device's and this process's (bytes), by NVML or nvidia-smi; None without."""
    pid = os.getpid()
    try:
        import pynvml  # nvidia-ml-py
        pynvml.nvmlInit()
        try:
            h = pynvml.nvmlDeviceGetHandleByIndex(0)
            used = int(pynvml.nvmlDeviceGetMemoryInfo(h).used)
            mine = None
            for fn in ("nvmlDeviceGetComputeRunningProcesses", "nvmlDeviceGetGraphicsRunningProcesses"):
                try:
                    for p in getattr(pynvml, fn)(h):
                        if p.pid == pid and p.usedGpuMemory is not None:
                            mine = (mine or 0) + int(p.usedGpuMemory)
                except pynvml.NVMLError:
                    pass
            return {"source": "pynvml", "device_used_bytes": used, "process_bytes": mine}
        finally:
            pynvml.nvmlShutdown()
    except Exception:
        pass
    smi = shutil.which("nvidia-smi")
    if not smi:
        return None
    try:
        used = subprocess.run([smi, "--query-gpu=memory.used", "--format=csv,noheader,nounits", "-i", "0"],
                              capture_output=True, text=True, timeout=20).stdout.strip().splitlines()
        apps = subprocess.run([smi, "--query-compute-apps=pid,used_memory", "--format=csv,noheader,nounits"],
                              capture_output=True, text=True, timeout=20).stdout.strip().splitlines()
        mine = None
        for line in apps:
            parts = [t.strip() for t in line.split(",")]
            if len(parts) == 2 and parts[0].isdigit() and int(parts[0]) == pid:
                mine = int(float(parts[1])) * 2 ** 20
        return {"source": "nvidia-smi", "device_used_bytes": int(float(used[0])) * 2 ** 20 if used else None,
                "process_bytes": mine}
    except (OSError, subprocess.SubprocessError, ValueError):
        return None


def _load_spec_volume(spec: dict):
    from mrviewer.volume import Volume
    vox = np.load(spec["npy"], allow_pickle=False)
    return Volume(vox, tuple(spec["spacing"]), np.array(spec["affine"]), "CT", "HU", spec.get("name", ""))


# --------------------------------------------------------------------------------------------
# the VTK child
# --------------------------------------------------------------------------------------------
def child_vtk(spec: dict) -> dict:
    """Render with VTK as ``spec`` says; returns timings, memory, GL strings; pictures as .npy."""
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    from mrviewer.transfer import load_preset
    api = spec.get("api", "vtk")
    deadline = time.monotonic() + float(spec.get("time_s", 1e9))
    vol = _load_spec_volume(spec)
    tf = load_preset(spec["preset"])
    res = {"renderer": "vtk", "api": api, "pid": os.getpid(), "sizes": []}
    t_imp = time.perf_counter()
    from vtkmodules.vtkCommonCore import vtkVersion
    import vtkmodules.vtkRenderingOpenGL2  # noqa: F401  (registers the OpenGL factories)
    import vtkmodules.vtkRenderingVolumeOpenGL2  # noqa: F401
    from vtkmodules.vtkRenderingCore import vtkLight
    if api == "pyvista":
        import pyvista as pv
    res["import_s"] = time.perf_counter() - t_imp
    res["vtk_version"] = vtkVersion.GetVTKVersion()
    mem0, gpu0 = rss_bytes(), gpu_memory()
    t0 = time.perf_counter()    # first frame: pipeline + window + upload + compile + one frame
    sizes = [tuple(s) for s in spec["sizes"]]
    w, h = sizes[0]
    prop, keep = vtk_property(tf)
    prop.SetShade(1 if (spec.get("shading", True) and tf.shade) else 0)
    img, flat = vtk_image(vol)
    step_mm = float(spec.get("step", 0.5)) * float(min(vol.spacing))
    if api == "pyvista":
        res["pyvista_version"] = pv.__version__
        pl = pv.Plotter(off_screen=True, window_size=(w, h), lighting="none")
        pl.set_background("black")
        # PyVista's default 8x MSAA: off, as in the raw-VTK window (equal work per pixel)
        try:
            pl.disable_anti_aliasing()
        except Exception:
            pass
        pl.render_window.SetMultiSamples(0)
        grid = pv.wrap(img)
        actor = pl.add_volume(grid, scalars="values", mapper="gpu", show_scalar_bar=False)
        actor.SetProperty(prop)
        mapper = actor.GetMapper()
        pl.add_light(pv.Light(light_type="headlight"))
        ren, rw = pl.renderer, pl.render_window
    else:
        from vtkmodules.vtkRenderingCore import vtkRenderer, vtkRenderWindow, vtkVolume
        from vtkmodules.vtkRenderingVolumeOpenGL2 import vtkOpenGLGPUVolumeRayCastMapper
        mapper = vtkOpenGLGPUVolumeRayCastMapper()
        mapper.SetInputData(img)
        actor = vtkVolume()
        actor.SetMapper(mapper)
        actor.SetProperty(prop)
        ren = vtkRenderer()
        ren.SetBackground(0.0, 0.0, 0.0)
        ren.AddVolume(actor)
        ren.RemoveAllLights()
        ren.SetAutomaticLightCreation(0)
        light = vtkLight()
        light.SetLightTypeToHeadlight()
        ren.AddLight(light)
        rw = vtkRenderWindow()
        rw.SetOffScreenRendering(1)
        rw.SetMultiSamples(0)
        rw.SetSize(w, h)
        rw.AddRenderer(ren)
    mapper.SetBlendModeToComposite()
    mapper.SetAutoAdjustSampleDistances(0)
    mapper.SetLockSampleDistanceToInputSpacing(0)
    mapper.SetSampleDistance(step_mm)
    mapper.SetImageSampleDistance(1.0)
    mapper.SetUseJittering(0)
    res["window_class"] = rw.GetClassName()
    res["sample_distance_mm"] = step_mm
    dims, affine = vol.shape_xyz, vol.affine
    _set_vtk_camera(ren.GetActiveCamera(), camera_params(spec["picture_camera"], dims, affine, (w, h)))
    if api == "pyvista":
        pl.show(auto_close=False)
    else:
        rw.Render()
    rw.WaitForCompletion()
    res["first_frame_s"] = time.perf_counter() - t0
    res["gl"] = _gl_strings(rw.ReportCapabilities() or "")
    res["memory"] = {"rss_before": mem0, "rss_after_first_frame": rss_bytes(), "gpu_before": gpu0,
                     "gpu_after_first_frame": gpu_memory()}
    for size in sizes:
        if tuple(rw.GetSize()) != tuple(size):
            rw.SetSize(*size)
        # the picture (after one warm-up frame at this size)
        pcam = camera_params(spec["picture_camera"], dims, affine, size)
        _set_vtk_camera(ren.GetActiveCamera(), pcam)
        rw.Render()
        rw.WaitForCompletion()
        pic = _readback(rw, size)
        pic_path = Path(spec["out_dir"]) / f"vtk-{api}-{size[0]}x{size[1]}.npy"
        np.save(pic_path, pic)
        vtk_cams = [camera_params(cam, dims, affine, size) for cam in spec["cameras"]]

        def frame(i):
            _set_vtk_camera(ren.GetActiveCamera(), vtk_cams[i % len(vtk_cams)])
            rw.Render()
            rw.WaitForCompletion()

        warm = warm_up(frame, float(spec.get("warmup_s", WARMUP_S)))     # the steady state (benchmarks/steady.py)
        clock = sm_clock_mhz()
        times = []
        cap = spec.get("max_case_s")
        for i in range(len(vtk_cams)):
            if time.monotonic() > deadline or (cap is not None and len(times) >= 2 and sum(times) > cap):
                break
            t = time.perf_counter()
            frame(i)
            times.append(time.perf_counter() - t)
        row = {"size": list(size), "frames": len(times), "frame_s": times, "picture": str(pic_path),
               "camera": pcam, "warmup_frames": warm, "sm_clock_mhz": clock, "sm_clock_after_mhz": sm_clock_mhz()}
        if times:
            row["fps"] = len(times) / sum(times)
            row["median_ms"] = 1000.0 * float(np.median(times))
        if len(times) < len(spec["cameras"]):
            row["note"] = "time cap: fewer frames"
        res["sizes"].append(row)
    res["memory"]["rss_end"] = rss_bytes()
    res["memory"]["gpu_end"] = gpu_memory()
    del keep, flat
    return res


# --------------------------------------------------------------------------------------------
# the mrviewer child
# --------------------------------------------------------------------------------------------
def child_mrviewer(spec: dict) -> dict:
    """Render with mrviewer (full / nb / ii, each backend) as ``spec`` says."""
    from mrviewer.camera import Camera
    from mrviewer.render.context import create_context, gl_info
    from mrviewer.render.volume_object import MultiResolutionObject, VolumeRenderObject
    from mrviewer.render.raycast import RayCaster
    from mrviewer.transfer import load_preset
    deadline = time.monotonic() + float(spec.get("time_s", 1e9))
    vol = _load_spec_volume(spec)
    tf = load_preset(spec["preset"])
    sizes = [tuple(s) for s in spec["sizes"]]
    modes = spec.get("modes", ["full", "nb", "ii"])
    shading = bool(spec.get("shading", True))
    step = float(spec.get("step", 0.5))
    res = {"renderer": "mrviewer", "pid": os.getpid(), "rows": [], "memory": {}}
    mem0, gpu0 = rss_bytes(), gpu_memory()
    res["memory"]["rss_before"], res["memory"]["gpu_before"] = mem0, gpu0
    t0 = time.perf_counter()
    try:
        ctx = create_context(430)
    except Exception:
        ctx = create_context(330)
    res["gl"] = gl_info(ctx)
    backends = [b for b in spec.get("backends", ["fragment", "compute"]) if b != "compute" or ctx.version_code >= 430]
    t_ctx = time.perf_counter() - t0
    casters = {b: RayCaster(ctx, backend=b) for b in backends}
    pcam = spec["picture_camera"]
    cams = spec["cameras"]

    def cam_of(c):
        return Camera(azimuth=c["azimuth"], elevation=c["elevation"], zoom=c.get("zoom", 1.0))

    groups = []
    if "full" in modes:
        groups.append(("full", ["full"]))
    multi_modes = [m for m in modes if m in ("nb", "ii")]
    if multi_modes:
        groups.append(("multi", multi_modes))
    first_done = False
    for kind, gmodes in groups:
        t1 = time.perf_counter()
        if kind == "full":
            obj = VolumeRenderObject.of(ctx, vol, tf)
        else:
            request = PreprocessRequest(strategy="thesis", use_cache=False, progress=False)
            obj = MultiResolutionObject.of(ctx, vol, tf, request, budget_mb=float(spec.get("budget_mb", 32.0)))
            res["lod"] = {"B": obj.report.counts, "invisible": obj.report.invisible,
                          "reduction": obj.report.reduction, "atlas_mb": obj.report.atlas_mb,
                          "budget_mb": obj.report.budget_mb}
        setup = time.perf_counter() - t1
        try:
            for backend in backends:
                rc = casters[backend]
                for size in sizes:
                    for mode in gmodes:
                        t2 = time.perf_counter()
                        img = rc.render(obj, cam_of(pcam), size, mode=mode, shading=shading, step=step)
                        first = time.perf_counter() - t2
                        row = {"backend": backend, "size": list(size), "mode": mode, "first_render_s": first}
                        if not first_done:      # context + object + upload + compile + one frame
                            row["first_frame_s"] = t_ctx + setup + first
                            first_done = True
                        elif size == sizes[0] and backend == backends[0] and mode == gmodes[0]:
                            row["first_frame_s"] = setup + first
                        key = f"mrviewer-{mode}-{backend}-{size[0]}x{size[1]}.npy"
                        np.save(Path(spec["out_dir"]) / key, np.ascontiguousarray(img[..., :3]))
                        row["picture"] = str(Path(spec["out_dir"]) / key)
                        warm = warm_up(lambda i: rc.render(obj, cam_of(cams[i % len(cams)]), size, mode=mode,
                                                           shading=shading, step=step, readback=False),
                                       float(spec.get("warmup_s", WARMUP_S)))
                        row.update(warmup_frames=warm, sm_clock_mhz=sm_clock_mhz())
                        times, gpu_times = [], []
                        cap = spec.get("max_case_s")
                        for c in cams:
                            if time.monotonic() > deadline or (cap is not None and len(times) >= 2
                                                               and sum(times) > cap):
                                break
                            t = time.perf_counter()
                            rc.render(obj, cam_of(c), size, mode=mode, shading=shading, step=step, readback=False)
                            times.append(time.perf_counter() - t)
                            gpu_times.append(rc.last_seconds)
                        row.update(frames=len(times), frame_s=times, draw_s=gpu_times,
                                   sm_clock_after_mhz=sm_clock_mhz())
                        if times:
                            row["fps"] = len(times) / sum(times)
                            row["median_ms"] = 1000.0 * float(np.median(times))
                        if len(times) < len(cams):
                            row["note"] = "time cap: fewer frames"
                        res["rows"].append(row)
            res["memory"][f"rss_after_{kind}"] = rss_bytes()
            res["memory"][f"gpu_after_{kind}"] = gpu_memory()
        finally:
            obj.release()
    for rc in casters.values():
        rc.release()
    ctx.release()
    return res
