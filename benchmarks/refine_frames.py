"""Frame time while the LOD refines in the background against the settled frame time (issue 23, point 3).

The viewer (``mrviewer view``, a private Xvfb, Mesa's GLX) opens a volume whose final LOD is built in the
background: the thesis's LOD of a volume in memory, or a large OME-Zarr's own coarse level
(:mod:`mrviewer.preprocess.store_preview`). A script rotates the view in ``--rotations`` drags (8 frames each)
while the background change runs, waits for it, and rotates as much again once settled. Between two state
prints it counts the frames drawn and the wall time: the mean frame time of each phase, and their ratio (the
issue's target: <= 2). The run is refused as a measurement when the refinement ended before the first phase
did (give a larger volume or a smaller budget).

    python -m benchmarks.refine_frames VOLUME [--budget MB] [--size WxH] [--mode nb] [--rotations 12]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def xvfb() -> tuple[subprocess.Popen, str]:
    """A private X server and its display (Xvfb picks a free number with -displayfd)."""
    proc = subprocess.Popen(["Xvfb", "-displayfd", "1", "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    return proc, ":" + proc.stdout.readline().strip()


def script(rotations: int) -> list[dict]:
    turns = [{"rotate": [15, 0]}] * rotations
    return [{"frames": 3}, {"print": "refining-start"}, *turns, {"print": "refining-end"}, {"refined": 1200},
            {"settle": True}, {"print": "settled-start"}, *turns, {"print": "settled-end"}, {"quit": True}]


def phase(states: dict, name: str) -> dict:
    a, b = states[f"{name}-start"], states[f"{name}-end"]
    frames = b["frames"] - a["frames"]
    return {"frames": frames, "seconds": b["clock_s"] - a["clock_s"],
            "frame_ms": 1000 * (b["clock_s"] - a["clock_s"]) / max(frames, 1),
            "refining": bool(a["lod_refining"] and b["lod_refining"])}


def run(volume: str, budget: str, size: str, mode: str, rotations: int) -> dict:
    volume = str(Path(volume).resolve())              # the viewer runs in a temporary folder
    server, display = xvfb()
    try:
        with tempfile.TemporaryDirectory() as work:
            Path(work, "s.json").write_text(json.dumps(script(rotations)))
            env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
            # a fresh pre-processing cache, but the compiled kernels of the user's (no JIT in the figures)
            from mrviewer.preprocess.cache_folder import cache_dir
            env.setdefault("NUMBA_CACHE_DIR", str(cache_dir() / "numba"))
            env.update(DISPLAY=display, MRVIEWER_CACHE=str(Path(work, "cache")),
                       PYTHONPATH=str(REPO) + os.pathsep + env.get("PYTHONPATH", ""))
            out = subprocess.run([sys.executable, "-m", "mrviewer", "view", volume, "--script", "s.json", "--size",
                                  size, "--mode", mode, "--budget", budget, "--no-cache"], cwd=work, env=env,
                                 capture_output=True, text=True, timeout=1800)
    finally:
        server.terminate()
    if out.returncode != 0:
        raise SystemExit(f"the viewer failed:\n{out.stderr[-3000:]}")
    states = {m.group(1): json.loads(m.group(2)) for m in
              (re.match(r"mrviewer: script: state (\S+) (.*)$", line) for line in out.stdout.splitlines()) if m}
    first, last = states["refining-start"], states["settled-end"]
    res = {"volume": volume, "budget": budget, "size": size, "mode": mode, "renderer": last["gl_renderer"],
           "store_level": first.get("store_level"), "first_lod_s": first["first_lod_s"],
           "refine_s": last["lod_refine_s"], "refining": phase(states, "refining"), "settled": phase(states, "settled")}
    res["ratio"] = res["refining"]["frame_ms"] / res["settled"]["frame_ms"]
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("volume")
    ap.add_argument("--budget", default="64")
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--mode", default="nb")
    ap.add_argument("--rotations", type=int, default=12)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    r = run(a.volume, a.budget, a.size, a.mode, a.rotations)
    for name in ("refining", "settled"):
        p = r[name]
        print(f"{name:9s} {p['frames']:4d} frames in {p['seconds']:6.2f} s: {p['frame_ms']:7.1f} ms a frame"
              + ("" if name == "settled" or p["refining"] else "  (the refinement ended during this phase)"))
    print(f"ratio {r['ratio']:.2f} (first LOD {r['first_lod_s']:.2f} s, store level {r['store_level']}, "
          f"background {r['refine_s']:.1f} s; {r['renderer']})")
    if a.out:
        a.out.write_text(json.dumps(r, indent=1))
    return 0 if r["refining"]["refining"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
