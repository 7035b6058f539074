"""What the GPU can spare for the atlas: ``--budget auto``.

Owns the query of the GL's free texture memory, the rule that turns it into a texture budget, and
what the budget allows where ``--mode`` is not given (:func:`default_mode`: ``full`` for a volume
that fits whole, else ``ii``):

* NVIDIA: ``GL_NVX_gpu_memory_info``, ``GPU_MEMORY_INFO_CURRENT_AVAILABLE_VIDMEM_NVX`` (0x9049, KB);
* AMD: ``GL_ATI_meminfo``, ``TEXTURE_FREE_MEMORY_ATI`` (0x87FC, four KB values, the first the free total);
* software GL (Mesa's llvmpipe: textures live in system memory): a stated fallback, a quarter of the
  system's memory, at most :data:`FALLBACK_MAX_MB` (the machine's total, not what happens to be free, so
  that the same machine always chooses the same budget and so the same levels);
* any other GL that says nothing: :data:`UNKNOWN_MB`.

The budget is :data:`SHARE` of what is free (the rest stays for the render targets, the window and
other programs), capped by the largest atlas ``GL_MAX_3D_TEXTURE_SIZE`` allows
(:func:`mrviewer.preprocess.lod.report.budget_texels` caps it the same way). The query runs
``glGetIntegerv`` through the context's own GL (``eglGetProcAddress``), only where the extension
is advertised, so it never raises a GL error.
"""
from __future__ import annotations

import ctypes
import ctypes.util
from dataclasses import dataclass

import numpy as np

#: Share of the free texture memory the atlas may take.
SHARE = 0.5
#: The software-GL fallback's ceiling (MB).
FALLBACK_MAX_MB = 1024.0
#: A GL that says nothing and is not software: this much (MB).
UNKNOWN_MB = 512.0

GPU_MEMORY_INFO_CURRENT_AVAILABLE_VIDMEM_NVX = 0x9049
TEXTURE_FREE_MEMORY_ATI = 0x87FC


@dataclass(frozen=True)
class BudgetChoice:
    """The texture budget chosen, and why (what ``snapshot`` and the viewer's HUD say)."""

    mb: float
    reason: str

    def describe(self) -> str:
        return f"{self.mb:.0f} MB ({self.reason})"


def free_texture_memory_kb(ctx) -> tuple[int | None, str]:
    """(free KB, the source's name) from the GL's memory extensions, or (None, why not)."""
    extensions = set(getattr(ctx, "extensions", ()) or ())
    for ext, enum, count in (("GL_NVX_gpu_memory_info", GPU_MEMORY_INFO_CURRENT_AVAILABLE_VIDMEM_NVX, 1),
                             ("GL_ATI_meminfo", TEXTURE_FREE_MEMORY_ATI, 4)):
        if ext in extensions:
            values = _get_integers(enum, count)
            if values is not None and values[0] > 0:
                return int(values[0]), ext
    return None, "the GL reports no free memory"


def _get_integers(enum: int, count: int):
    """``glGetIntegerv(enum)`` in the current context, or None where the GL cannot be reached."""
    name = ctypes.util.find_library("EGL") or "libEGL.so.1"
    try:
        egl = ctypes.CDLL(name)
        egl.eglGetProcAddress.restype = ctypes.c_void_p
        egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
        addr = egl.eglGetProcAddress(b"glGetIntegerv")
    except (OSError, AttributeError):
        return None
    if not addr:
        return None
    fn = ctypes.CFUNCTYPE(None, ctypes.c_uint, ctypes.POINTER(ctypes.c_int))(addr)
    out = (ctypes.c_int * max(count, 4))()
    fn(enum, out)
    return list(out[:count])


def system_memory_mb() -> float | None:
    """``MemTotal`` of /proc/meminfo in MB (None where there is none)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def auto_budget(ctx, max_texture: int, bytes_per_voxel: int = 2) -> BudgetChoice:
    """The texture budget for ``--budget auto`` on ``ctx`` (see the module docstring)."""
    from .raycast import is_software_gl
    cap_mb = float(max_texture) ** 3 * bytes_per_voxel / 2 ** 20
    kb, source = free_texture_memory_kb(ctx)
    if kb is not None:
        mb, reason = SHARE * kb / 1024.0, f"half of the {kb / 1024.0:,.0f} MB free on the GPU ({source})"
    elif is_software_gl(ctx):
        system = system_memory_mb() or 4 * FALLBACK_MAX_MB
        mb = min(system / 4.0, FALLBACK_MAX_MB)
        reason = (f"software GL reports no GPU memory: a quarter of the {system:,.0f} MB of system memory, "
                  f"at most {FALLBACK_MAX_MB:.0f} MB")
    else:
        mb, reason = UNKNOWN_MB, f"{source}: the stated default"
    if mb > cap_mb:
        mb, reason = cap_mb, reason + f", capped by the largest 3-D texture ({max_texture}^3)"
    return BudgetChoice(max(float(int(mb)), 1.0), reason)


#: ``--budget auto``: the value the command line passes for it.
AUTO = "auto"
#: The budget where no GL can be asked (``mrviewer preprocess`` on a machine without GL).
NO_GL_MB = 32.0


def resolve_budget(value, volume, ctx=None) -> BudgetChoice:
    """``--budget``: a number of MB as it is, or :data:`AUTO` asked of ``ctx`` (:func:`auto_budget`;
    without ``ctx``, of a headless context made for the question, or :data:`NO_GL_MB` without GL)."""
    if value != AUTO:
        return BudgetChoice(float(value), "--budget")
    from ..preprocess.pipeline import bytes_per_voxel
    from .volume_object import max_texture_size
    bpv = bytes_per_voxel(volume.voxels.dtype)
    if ctx is not None:
        return auto_budget(ctx, max_texture_size(ctx), bpv)
    from ..errors import GLUnavailableError
    from .context import create_context
    try:
        own = create_context(330)
    except GLUnavailableError:
        return BudgetChoice(NO_GL_MB, f"no GL to ask what the GPU can spare: {NO_GL_MB:g} MB")
    try:
        return auto_budget(own, max_texture_size(own), bpv)
    finally:
        own.release()


def fits_whole(volume, budget_mb: float, max_texture: int) -> bool:
    """Whether the whole volume, as one 3-D texture, fits the budget and the GL's 3-D texture limit
    and is in memory: then ``full`` draws it losslessly and at once. A volume read lazily (Zarr, a
    memory map) goes through its blocks, which are read chunk by chunk."""
    from ..preprocess.pipeline import bytes_per_voxel
    nbytes = float(np.prod(volume.voxels.shape, dtype=np.float64)) * bytes_per_voxel(volume.voxels.dtype)
    return volume.in_memory and max(volume.shape_xyz) <= max_texture and nbytes <= float(budget_mb) * 2 ** 20


def default_mode(volume, budget: BudgetChoice, max_texture: int):
    """The sampling where ``--mode`` is not given, and why: ``full`` for a volume that fits the budget
    whole (:func:`fits_whole`), else ``ii`` over the packed blocks."""
    from ..modes import SamplingMode
    if fits_whole(volume, budget.mb, max_texture):
        return SamplingMode.FULL, "the volume fits the budget: drawn whole, at full resolution"
    return SamplingMode.II, "the volume does not fit the budget whole: its blocks at levels of detail"
