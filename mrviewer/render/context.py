"""OpenGL contexts: EGL headless through moderngl (Mesa llvmpipe on CPUs, the vendor's driver on GPUs).

Owns creating a context (:func:`create_context`, asking for GL 4.3 then 3.3) and describing it
(:func:`gl_info`); the caller owns and releases the context.
"""
from __future__ import annotations

from ..errors import GLUnavailableError

EGL_HINT = ("install Mesa's EGL and software GL (Debian/Ubuntu: apt-get install libegl1 libegl-mesa0 "
            "libgl1-mesa-dri) or run on a machine with a GPU driver")


def create_context(require: int = 330, prefer: int | None = 430):
    """A headless moderngl context of at least GL ``require`` (330 for the fragment ray caster).

    Asks for GL ``prefer`` first (4.3, for the compute backend: some drivers, NVIDIA's among
    them, give exactly the version asked for), then for ``require``; ``prefer=None`` asks for
    ``require`` alone.
    """
    if prefer is not None and prefer > require:
        try:
            import moderngl
            return moderngl.create_standalone_context(backend="egl", require=prefer)
        except Exception:
            pass                         # fall back to ``require`` (its error is the one reported)
    try:
        import moderngl
    except ImportError as exc:  # pragma: no cover - a dependency
        raise GLUnavailableError(f"moderngl is not installed ({exc}); pip install moderngl") from None
    try:
        return moderngl.create_standalone_context(backend="egl", require=require)
    except Exception as exc:
        raise GLUnavailableError(
            f"no OpenGL {require // 100}.{require % 100 // 10} context through EGL ({type(exc).__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else 'no detail'}); {EGL_HINT}") from None


def gl_info(ctx) -> dict:
    info = ctx.info
    return {k: info.get(k) for k in ("GL_VENDOR", "GL_RENDERER", "GL_VERSION", "GL_MAX_3D_TEXTURE_SIZE")}
