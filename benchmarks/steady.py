"""Timing in the steady state, shared by the frame benchmarks (no mrviewer or GL imports: the VTK child uses it too).

An idle GPU's clock rises only under load (an H100 idles at 345 MHz and runs at 1980 MHz), and short cases timed
cold gave figures 2-3x off. So each case renders continuously for :data:`WARMUP_S` before its frames are timed
(:func:`warm_up`), and the SM clock is read beside it (:func:`sm_clock_mhz`).
"""
from __future__ import annotations

import subprocess
import time

__all__ = ["WARMUP_S", "warm_up", "sm_clock_mhz"]

#: Seconds each case renders continuously before its frames are timed.
WARMUP_S = 1.0


def warm_up(render_frame, seconds: float = WARMUP_S) -> int:
    """Call ``render_frame(i)`` (i = 1, 2, ...; it must wait for the GPU) for at least ``seconds``; the frames done."""
    t_end, i = time.perf_counter() + float(seconds), 0
    while time.perf_counter() < t_end:
        i += 1
        render_frame(i)
    return i


def sm_clock_mhz() -> int | None:
    """The GPU's SM clock now (``nvidia-smi``), or None where there is none to ask (software GL, other vendors)."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=clocks.sm", "--format=csv,noheader,nounits"],
                             capture_output=True, text=True, timeout=10)
        return int(out.stdout.split()[0]) if out.returncode == 0 and out.stdout.split() else None
    except (OSError, ValueError, subprocess.SubprocessError):
        return None
