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

The parts: :mod:`benchmarks.vtk_scene` (the volume, TF and camera as VTK's),
:mod:`benchmarks.peer_children` (the two children), :mod:`benchmarks.peer_compare` (the pictures
compared, the figure); this module is the parent and the command line.

    python -m benchmarks.vtk_peer --phantom 256 --size 192 --frames 4     # parent: both children
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.peer_children import child_mrviewer, child_vtk
from benchmarks.peer_compare import _compare, _figure
from benchmarks.phantom import phantom_volume
from benchmarks.steady import WARMUP_S
from benchmarks.vtk_scene import vtk_status

ROOT = Path(__file__).resolve().parents[1]      # the children run here: this checkout's mrviewer and benchmarks
PICTURE = {"azimuth": 30.0, "elevation": 10.0, "zoom": 1.3}


def rotating_cameras(frames: int, start: dict = PICTURE) -> list[dict]:
    """Camera parameters of the timed frames: a full turn in azimuth after the picture's camera."""
    return [{**start, "azimuth": start["azimuth"] + (i + 1) * 360.0 / frames} for i in range(frames)]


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


def run_peer(vol, name: str, *, preset: str = "CT-Bone", sizes=((192, 192),), frames: int = 4,
             apis=("vtk",), modes=("full", "nb", "ii"), backends=("fragment", "compute"),
             budget_mb: float = 32.0, step: float = 0.5, shading: bool = True,
             image_path: Path | None = None, time_s: float = 600.0, keep_dir: Path | None = None,
             max_case_s: float | None = None, verbose: bool = True, warmup_s: float = WARMUP_S) -> dict:
    """mrviewer and VTK on ``vol`` in two child processes; the comparison and the figures to quote.

    Each case of both renderers is rendered continuously for ``warmup_s`` before its frames are timed, the SM
    clock read beside it (:mod:`benchmarks.steady`).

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
                "out_dir": str(work), "max_case_s": max_case_s, "warmup_s": float(warmup_s)}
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
    ap.add_argument("--warmup-s", type=float, default=WARMUP_S, help="seconds each case renders before it is timed")
    a = ap.parse_args(argv)
    if a.child:
        spec = json.loads(Path(a.spec).read_text())
        res = child_vtk(spec) if a.child == "vtk" else child_mrviewer(spec)
        Path(a.result).write_text(json.dumps(res))
        return 0
    vol = phantom_volume(a.phantom)
    out = run_peer(vol, f"phantom {a.phantom}^3", preset=a.preset, sizes=[(s, s) for s in a.size],
                   frames=a.frames, apis=a.api, image_path=a.image, warmup_s=a.warmup_s)
    print_peer(out, sys.stdout)
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
