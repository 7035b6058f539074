"""The peer: VTK's GPU ray cast mapper (what PyVista's ``add_volume`` uses) beside mrviewer.

Same volume, same TF (control points of a mrviewer :class:`~mrviewer.transfer.TransferFunction`,
e.g. 3D Slicer's CT-Bone, turned into a ``vtkColorTransferFunction`` + ``vtkPiecewiseFunction``,
opacity unit distance 1 mm in both), same camera (eye, focal point, view-up, vertical view angle
and clipping range from :meth:`mrviewer.camera.Camera.matrices`), same viewport, same step
(VTK: ``SetSampleDistance(0.5 * min spacing)``, auto-adjust off, no jitter, one ray per pixel),
shading on with the preset's ambient/diffuse/specular/power and one headlight, black background.

Each renderer runs in its **own child process** (``--child vtk`` / ``--child mrviewer``): two GL
contexts (moderngl's EGL and VTK's) never share a process, the process RSS is each renderer's
own, and a crash or a hang of one (killed at the time limit) is recorded, not fatal. The parent
(:func:`run_peer`) writes the volume to a temporary ``.npy``, starts the children, compares the
pictures (PSNR, CIELUV Delta E, silhouette overlap) and draws them side by side.

Measured per renderer and viewport: first frame (pipeline set-up + texture upload + shader
compile + one frame), fps over a rotating camera (wall clock around each frame up to glFinish /
``WaitForCompletion``), process RSS before/after and its peak, GPU memory through NVML
(``pynvml``) or ``nvidia-smi`` where present. Without VTK the result says "vtk not available".

Headless VTK: ``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow`` (set for the child when unset),
``vtkRenderWindow.SetOffScreenRendering(1)``. Only ``vtkmodules`` sub-modules are imported (not
``import vtk``), so the trimmed wheel of ../shared/tools/vtk-for-device works. ``--api pyvista``
uses ``pyvista.Plotter(off_screen=True).add_volume(..., mapper='gpu')`` and then sets the same
property and mapper settings.

    python -m benchmarks.vtk_peer --phantom 256 --size 192 --frames 4     # parent: both children
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.phantom import phantom_volume

ROOT = Path(__file__).resolve().parents[1]      # the children run here: this checkout's mrviewer and benchmarks
PICTURE = {"azimuth": 30.0, "elevation": 10.0, "zoom": 1.3}


# --------------------------------------------------------------------------------------------
# shared helpers (parent and children)
# --------------------------------------------------------------------------------------------
def rotating_cameras(frames: int, start: dict = PICTURE) -> list[dict]:
    """Camera parameters of the timed frames: a full turn in azimuth after the picture's camera."""
    return [{**start, "azimuth": start["azimuth"] + (i + 1) * 360.0 / frames} for i in range(frames)]


def camera_params(cam: dict, dims_xyz, affine, size) -> dict:
    """mrviewer's camera as VTK needs it: eye, focal point, view-up, vertical view angle, clipping."""
    from mrviewer.camera import Camera, model_matrix
    c = Camera(azimuth=cam["azimuth"], elevation=cam["elevation"], zoom=cam.get("zoom", 1.0))
    model = model_matrix(dims_xyz, affine)
    w, h = size
    _, proj, _ = c.matrices(model, w, h)
    eye, target, up, _ = c.frame(model)
    return {"position": [float(v) for v in eye], "focal_point": [float(v) for v in target],
            "view_up": [float(v) for v in up], "view_angle": math.degrees(2 * math.atan(1.0 / proj[1, 1])),
            "clipping": [float(proj[2, 3] / (proj[2, 2] - 1)), float(proj[2, 3] / (proj[2, 2] + 1))]}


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


def vtk_status() -> dict:
    """Whether VTK (and PyVista) import here, with versions; no GL is touched."""
    st = {"vtk": None, "pyvista": None, "reason": None}
    if importlib.util.find_spec("vtkmodules") is None:
        st["reason"] = "vtk not available"
        return st
    try:
        from vtkmodules.vtkCommonCore import vtkVersion
        st["vtk"] = vtkVersion.GetVTKVersion()
    except Exception as exc:  # a broken or trimmed install
        st["reason"] = f"vtk not available ({type(exc).__name__}: {exc})"
        return st
    if importlib.util.find_spec("pyvista") is not None:
        try:
            import importlib.metadata as md
            st["pyvista"] = md.version("pyvista")
        except Exception:
            st["pyvista"] = "importable"
    return st


# --------------------------------------------------------------------------------------------
# the VTK child
# --------------------------------------------------------------------------------------------
def _vtk_points(points: np.ndarray) -> list[tuple]:
    """Control points with repeated values nudged apart (VTK keeps one point per value)."""
    rows, last = [], None
    for row in np.asarray(points, float):
        v = float(row[0])
        if last is not None and v <= last:
            v = last + 1e-3
        rows.append((v, *[float(c) for c in row[1:]]))
        last = v
    return rows


def vtk_property(tf):
    """A vtkVolumeProperty with the TF's colour and opacity points and shading parameters."""
    from vtkmodules.vtkCommonDataModel import vtkPiecewiseFunction
    from vtkmodules.vtkRenderingCore import vtkColorTransferFunction, vtkVolumeProperty
    ctf = vtkColorTransferFunction()
    ctf.SetColorSpaceToRGB()
    for v, r, g, b in _vtk_points(tf.color):
        ctf.AddRGBPoint(v, r, g, b)
    otf = vtkPiecewiseFunction()
    for v, a in _vtk_points(tf.opacity):
        otf.AddPoint(v, a)
    prop = vtkVolumeProperty()
    prop.SetColor(ctf)
    prop.SetScalarOpacity(otf)
    prop.SetScalarOpacityUnitDistance(float(tf.unit_distance_mm))
    prop.SetInterpolationTypeToLinear()
    prop.SetAmbient(tf.ambient)
    prop.SetDiffuse(tf.diffuse)
    prop.SetSpecular(tf.specular)
    prop.SetSpecularPower(tf.specular_power)
    prop.SetDisableGradientOpacity(1)
    return prop, (ctf, otf)


def vtk_image(vol):
    """vtkImageData sharing the voxels (x fastest), placed by the volume's affine (LPS mm)."""
    from vtkmodules.util import numpy_support
    from vtkmodules.vtkCommonDataModel import vtkImageData
    nx, ny, nz = vol.shape_xyz
    img = vtkImageData()
    img.SetDimensions(nx, ny, nz)
    img.SetSpacing(*vol.spacing)
    a = np.asarray(vol.affine, float)
    img.SetOrigin(*a[:3, 3])
    rot = a[:3, :3] / np.array(vol.spacing)[None, :]
    if not np.allclose(rot, np.eye(3)):
        img.SetDirectionMatrix(*rot.ravel())
    flat = np.ascontiguousarray(vol.voxels).reshape(-1)
    arr = numpy_support.numpy_to_vtk(flat, deep=False)
    arr.SetName("values")
    img.GetPointData().SetScalars(arr)
    return img, flat          # keep ``flat`` alive as long as ``img``


def _gl_strings(text: str) -> dict:
    out = {}
    for line in text.splitlines():
        for key, name in (("OpenGL vendor string", "GL_VENDOR"), ("OpenGL renderer string", "GL_RENDERER"),
                          ("OpenGL version string", "GL_VERSION")):
            if line.strip().startswith(key):
                out[name] = line.split(":", 1)[1].strip()
    return out


def _set_vtk_camera(cam_obj, p: dict) -> None:
    cam_obj.SetPosition(*p["position"])
    cam_obj.SetFocalPoint(*p["focal_point"])
    cam_obj.SetViewUp(*p["view_up"])
    cam_obj.SetViewAngle(p["view_angle"])
    cam_obj.SetClippingRange(*p["clipping"])


def _readback(rw, size) -> np.ndarray:
    from vtkmodules.util import numpy_support
    from vtkmodules.vtkRenderingCore import vtkWindowToImageFilter
    w2i = vtkWindowToImageFilter()
    w2i.SetInput(rw)
    w2i.SetInputBufferTypeToRGB()
    w2i.ReadFrontBufferOff()
    w2i.Update()
    w, h = size
    a = numpy_support.vtk_to_numpy(w2i.GetOutput().GetPointData().GetScalars()).reshape(h, w, -1)
    return np.ascontiguousarray(a[::-1, :, :3]).astype(np.float32) / 255.0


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
        times = []
        cap = spec.get("max_case_s")
        for cam in spec["cameras"]:
            if time.monotonic() > deadline or (cap is not None and len(times) >= 2 and sum(times) > cap):
                break
            _set_vtk_camera(ren.GetActiveCamera(), camera_params(cam, dims, affine, size))
            t = time.perf_counter()
            rw.Render()
            rw.WaitForCompletion()
            times.append(time.perf_counter() - t)
        row = {"size": list(size), "frames": len(times), "frame_s": times, "picture": str(pic_path),
               "camera": pcam}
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
            obj = VolumeRenderObject(ctx, vol, tf)
        else:
            obj = MultiResolutionObject(ctx, vol, tf, budget_mb=float(spec.get("budget_mb", 32.0)),
                                        use_cache=False, progress=False, lod="thesis")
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
                        row.update(frames=len(times), frame_s=times, draw_s=gpu_times)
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


# --------------------------------------------------------------------------------------------
# the parent
# --------------------------------------------------------------------------------------------
def _run_child(kind: str, spec: dict, workdir: Path, timeout: float) -> dict:
    spec_path = workdir / f"spec-{kind}-{spec.get('api', '')}.json"
    out_path = workdir / f"result-{kind}-{spec.get('api', '')}.json"
    spec_path.write_text(json.dumps(spec))
    env = dict(os.environ)
    env.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    cmd = [sys.executable, "-m", "benchmarks.vtk_peer", "--child", kind, "--spec", str(spec_path.resolve()),
           "--result", str(out_path.resolve())]
    t = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=max(timeout, 5.0), env=env, cwd=ROOT)
    except subprocess.TimeoutExpired as exc:
        tail = (exc.stderr or b"")[-2000:] if isinstance(exc.stderr, bytes) else (exc.stderr or "")[-2000:]
        return {"status": f"timeout after {timeout:.0f} s", "stderr_tail": str(tail)}
    wall = time.perf_counter() - t
    if p.returncode != 0 or not out_path.exists():
        return {"status": f"failed (exit {p.returncode})", "stderr_tail": p.stderr[-3000:], "wall_s": wall}
    res = json.loads(out_path.read_text())
    res["status"] = "ok"
    res["wall_s"] = wall
    return res


def _mask(img: np.ndarray, thr: float = 0.02) -> np.ndarray:
    return np.asarray(img, np.float64)[..., :3].max(axis=-1) > thr


def alignment(a: np.ndarray, b: np.ndarray) -> dict:
    """Do the two pictures line up? Silhouette IoU and centroid / bounding-box offsets in pixels."""
    ma, mb = _mask(a), _mask(b)
    inter, union = np.logical_and(ma, mb).sum(), np.logical_or(ma, mb).sum()
    out = {"silhouette_iou": float(inter / union) if union else None}
    if ma.any() and mb.any():
        ya, xa = np.nonzero(ma)
        yb, xb = np.nonzero(mb)
        out["centroid_offset_px"] = [float(xb.mean() - xa.mean()), float(yb.mean() - ya.mean())]
        out["bbox_a_xyxy"] = [int(xa.min()), int(ya.min()), int(xa.max()), int(ya.max())]
        out["bbox_b_xyxy"] = [int(xb.min()), int(yb.min()), int(xb.max()), int(yb.max())]
    return out


def side_by_side(panels: list[tuple[str, np.ndarray]], path: Path, title: str = "") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.6), squeeze=False)
    for ax, (label, img) in zip(axes[0], panels):
        ax.imshow(np.clip(img[..., :3], 0, 1), interpolation="nearest")
        ax.set_title(label, fontsize=8)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_peer(vol, name: str, *, preset: str = "CT-Bone", sizes=((192, 192),), frames: int = 4,
             apis=("vtk",), modes=("full", "nb", "ii"), backends=("fragment", "compute"),
             budget_mb: float = 32.0, step: float = 0.5, shading: bool = True,
             image_path: Path | None = None, time_s: float = 600.0, keep_dir: Path | None = None,
             max_case_s: float | None = None, verbose: bool = True) -> dict:
    """mrviewer and VTK on ``vol`` in two child processes; the comparison and the figures to quote.

    Returns a dict: ``mrviewer`` and ``vtk[api]`` (each child's result or its status), ``compare``
    per size (image metrics, alignment), ``ratios`` (mrviewer fps / VTK fps per mode, backend,
    size), and ``image`` (the side-by-side PNG when ``image_path``).
    """
    t_start = time.monotonic()
    st = vtk_status()
    sizes = [tuple(int(v) for v in s) for s in sizes]
    out = {"volume": name, "dims_xyz": list(vol.shape_xyz), "spacing_mm": list(vol.spacing), "preset": preset,
           "sizes": [list(s) for s in sizes], "frames": frames, "step_voxels": step, "shading": shading,
           "picture_camera": PICTURE, "camera_path": "azimuth +360/frames per frame, elevation 10, zoom 1.3",
           "budget_mb": budget_mb, "vtk_status": st, "vtk": {}}
    work = Path(tempfile.mkdtemp(prefix="mrv-peer-"))
    try:
        npy = work / "volume.npy"
        np.save(npy, np.ascontiguousarray(vol.voxels))
        base = {"npy": str(npy), "spacing": list(vol.spacing), "affine": np.asarray(vol.affine).tolist(),
                "name": name, "preset": preset, "sizes": [list(s) for s in sizes], "step": step,
                "shading": shading, "picture_camera": PICTURE, "cameras": rotating_cameras(frames),
                "out_dir": str(work), "max_case_s": max_case_s}
        n_children = 1 + (len(apis) if st["vtk"] else 0)

        def share():
            left = time_s - (time.monotonic() - t_start)
            return left

        left = share()
        spec = {**base, "modes": list(modes), "backends": list(backends), "budget_mb": budget_mb,
                "time_s": max(left / n_children - 30.0, 5.0)}
        if verbose:
            print(f"  peer: mrviewer on {name} ...", file=sys.stderr, flush=True)
        out["mrviewer"] = _run_child("mrviewer", spec, work, timeout=max(left - 10.0 * (n_children - 1), 10.0))
        if not st["vtk"]:
            out["vtk"]["vtk"] = {"status": st["reason"] or "vtk not available"}
        else:
            for i, api in enumerate(apis):
                if api == "pyvista" and not st["pyvista"]:
                    out["vtk"][api] = {"status": "pyvista not available"}
                    continue
                left = share()
                if left < 15:
                    out["vtk"][api] = {"status": "skipped: time budget"}
                    continue
                if verbose:
                    print(f"  peer: VTK ({api}) on {name} ...", file=sys.stderr, flush=True)
                spec = {**base, "api": api, "time_s": max(left / (len(apis) - i) - 30.0, 5.0)}
                out["vtk"][api] = _run_child("vtk", spec, work, timeout=max(left / (len(apis) - i), 10.0))
        _compare(out, sizes)
        if image_path is not None:
            out["image"] = _figure(out, sizes[-1], Path(image_path))
        if keep_dir is not None:
            keep_dir = Path(keep_dir)
            keep_dir.mkdir(parents=True, exist_ok=True)
            for f in work.glob("*.npy"):
                if f.name != "volume.npy":
                    shutil.copy(f, keep_dir / f.name)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return out


def _mrv_row(mrv: dict, mode: str, backend: str, size) -> dict | None:
    for r in mrv.get("rows", []):
        if r["mode"] == mode and r["backend"] == backend and tuple(r["size"]) == tuple(size):
            return r
    return None


def _vtk_row(v: dict, size) -> dict | None:
    for r in v.get("sizes", []):
        if tuple(r["size"]) == tuple(size):
            return r
    return None


def _compare(out: dict, sizes) -> None:
    from mrviewer.metrics import compare
    mrv = out.get("mrviewer", {})
    out["compare"], out["ratios"] = [], []
    if mrv.get("status") != "ok":
        return
    backends = sorted({r["backend"] for r in mrv["rows"]})
    for api, v in out["vtk"].items():
        if v.get("status") != "ok":
            continue
        for size in sizes:
            vr = _vtk_row(v, size)
            if vr is None:
                continue
            vimg = np.load(vr["picture"])
            for mode in ("full", "nb", "ii"):
                for backend in backends:
                    mr = _mrv_row(mrv, mode, backend, size)
                    if mr is None:
                        continue
                    if backend == ("fragment" if "fragment" in backends else backends[0]):
                        mimg = np.load(mr["picture"])
                        c = compare(mimg, vimg)
                        c.update(alignment(mimg, vimg))
                        out["compare"].append({"api": api, "size": list(size), "mode": mode, "backend": backend,
                                               **c})
                    if mr.get("fps") and vr.get("fps"):
                        out["ratios"].append({"api": api, "size": list(size), "mode": mode, "backend": backend,
                                              "mrviewer_fps": mr["fps"], "vtk_fps": vr["fps"],
                                              "ratio": mr["fps"] / vr["fps"],
                                              "first_frame_mrviewer_s": mr.get("first_frame_s"),
                                              "first_frame_vtk_s": v.get("first_frame_s")})
            vr["picture_loaded"] = True


def _figure(out: dict, size, path: Path) -> str | None:
    mrv = out.get("mrviewer", {})
    if mrv.get("status") != "ok":
        return None
    panels = []
    backend = "fragment" if any(r["backend"] == "fragment" for r in mrv["rows"]) else mrv["rows"][0]["backend"]
    for mode in ("full", "ii"):
        r = _mrv_row(mrv, mode, backend, size)
        if r is not None:
            fps = f", {r['fps']:.2f} fps" if r.get("fps") else ""
            budget = "" if mode == "full" else f" ({out['budget_mb']:g} MB)"
            panels.append((f"mrviewer {mode}{budget}{fps}", np.load(r["picture"])))
    vimg = None
    for api, v in out["vtk"].items():
        vr = _vtk_row(v, size) if v.get("status") == "ok" else None
        if vr is not None:
            vimg = np.load(vr["picture"])
            fps = f", {vr['fps']:.2f} fps" if vr.get("fps") else ""
            panels.append((f"VTK {v.get('vtk_version', '')} ({api}){fps}", vimg))
            break
    if vimg is not None and panels:
        diff = np.abs(panels[0][1][..., :3] - vimg[..., :3])
        panels.append(("|mrviewer full - VTK| x 4", np.clip(4 * diff, 0, 1)))
    if not panels:
        return None
    gl = mrv.get("gl", {}).get("GL_RENDERER", "")
    side_by_side(panels, path, f"{out['volume']}, {out['preset']}, {size[0]}x{size[1]}, 0.5-voxel steps, "
                               f"shaded, one headlight; {gl}")
    return str(path)


def print_peer(out: dict, file=sys.stderr) -> None:
    mrv = out.get("mrviewer", {})
    print(f"peer on {out['volume']} ({'x'.join(map(str, out['dims_xyz']))}), {out['preset']}: "
          f"mrviewer {mrv.get('status')}; " + ", ".join(f"VTK {k} {v.get('status')}" for k, v in out["vtk"].items()),
          file=file)
    for r in out.get("ratios", []):
        print(f"  {r['size'][0]}^2 {r['mode']:4s} {r['backend']:8s}: mrviewer {r['mrviewer_fps']:.3f} fps, "
              f"VTK ({r['api']}) {r['vtk_fps']:.3f} fps, ratio {r['ratio']:.2f}", file=file)
    for c in out.get("compare", []):
        print(f"  {c['size'][0]}^2 {c['mode']:4s} vs VTK ({c['api']}): PSNR {c['psnr']:.1f} dB, mean dE "
              f"{c['mean_de']:.2f}, dE>6 {100 * c['share_de_gt6']:.1f} %, IoU {c.get('silhouette_iou') or 0:.3f}, "
              f"centroid offset {c.get('centroid_offset_px')}", file=file)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--child", choices=["vtk", "mrviewer"], help=argparse.SUPPRESS)
    ap.add_argument("--spec", help=argparse.SUPPRESS)
    ap.add_argument("--result", help=argparse.SUPPRESS)
    ap.add_argument("--phantom", type=int, default=128, help="edge of the phantom (default 128)")
    ap.add_argument("--size", type=int, nargs="+", default=[192])
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--api", nargs="+", default=["vtk"], choices=["vtk", "pyvista"])
    ap.add_argument("--preset", default="CT-Bone")
    ap.add_argument("--image", type=Path, default=None, help="write the side-by-side PNG here")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    if a.child:
        spec = json.loads(Path(a.spec).read_text())
        res = child_vtk(spec) if a.child == "vtk" else child_mrviewer(spec)
        Path(a.result).write_text(json.dumps(res))
        return 0
    vol = phantom_volume(a.phantom)
    out = run_peer(vol, f"phantom {a.phantom}^3", preset=a.preset, sizes=[(s, s) for s in a.size],
                   frames=a.frames, apis=a.api, image_path=a.image)
    print_peer(out, sys.stdout)
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
