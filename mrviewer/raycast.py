"""The RayCaster: the GL program that draws a VolumeRenderObject or a MultiResolutionObject.

One full-screen pass of the GLSL 3.3 fragment shader (``backend='fragment'``, the thesis's
design), or the same GLSL as a 4.3 compute shader (``backend='compute'``, much faster on
datacenter GPUs, which shade fragments on a small part of the chip). ``render`` returns an
``(H, W, 4)`` float32 RGBA array, top row first, composited over the background; ``draw``
renders the same image into a given framebuffer (the desktop viewer's window) without readback.
"""
from __future__ import annotations

from dataclasses import dataclass
import time

import numpy as np

from .camera import Camera
from .shaders import SAMPLING_FILES, raycast_sources

MODES = tuple(SAMPLING_FILES)
II_CORNERS = {"sparse": (), "dense": ("II_DENSE",)}


@dataclass
class RenderSettings:
    """What a render depends on besides the object and the camera."""

    mode: str = "ii"
    step: float = 0.5            # in voxels of the smallest spacing
    shading: bool = True
    background: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    max_alpha: float = 0.99      # early ray termination
    skip_empty: bool = True


def _settings(settings: RenderSettings | None, overrides: dict) -> RenderSettings:
    settings = settings or RenderSettings()
    if overrides:
        settings = RenderSettings(**{**settings.__dict__, **overrides})
    return settings


def _mat(m: np.ndarray) -> bytes:
    return np.asarray(m, dtype=np.float32).T.tobytes()  # GLSL matrices are column-major


class RayCaster:
    """GL programs (one per sampling mode, compiled on first use) and the render target."""

    def __init__(self, ctx, backend: str = "fragment", ii_corners: str = "auto"):
        """``ii_corners``: ``"sparse"`` fetches only the II corners with non-zero weight (best on
        SIMD CPUs: llvmpipe), ``"dense"`` all eight without branches (best on SIMT GPUs);
        ``"auto"`` picks by the GL renderer."""
        if backend not in ("fragment", "compute"):
            raise ValueError("backend must be 'fragment' or 'compute'")
        if ii_corners == "auto":
            renderer = str(ctx.info.get("GL_RENDERER", "")).lower()
            ii_corners = "sparse" if ("llvmpipe" in renderer or "softpipe" in renderer) else "dense"
        if ii_corners not in II_CORNERS:
            raise ValueError(f"ii_corners must be 'auto' or one of {', '.join(II_CORNERS)}")
        self.ii_corners = ii_corners
        if backend == "compute" and ctx.version_code < 430:
            raise ValueError(f"the compute backend needs OpenGL 4.3 (this context: {ctx.version_code})")
        self.ctx = ctx
        self.backend = backend
        self._programs: dict[str, object] = {}
        self._vao = {}
        self._target = None
        self._target_size = None
        self.last_seconds = float("nan")

    def _flags(self) -> tuple:
        return II_CORNERS[self.ii_corners]

    def program(self, mode: str):
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; use one of {', '.join(MODES)}")
        if mode not in self._programs:
            src = raycast_sources(mode, self.backend, self._flags())
            if self.backend == "compute":
                self._programs[mode] = self.ctx.compute_shader(src["compute_shader"])
            else:
                prog = self.ctx.program(**src)
                self._programs[mode] = prog
                self._vao[mode] = self.ctx.vertex_array(prog, [])
        return self._programs[mode]

    def _ensure_target(self, width: int, height: int):
        if self._target_size == (width, height):
            return
        self._release_target()
        tex = self.ctx.texture((width, height), 4, dtype="f4")
        if self.backend == "compute":
            self._target = (tex, None)
        else:
            self._target = (tex, self.ctx.framebuffer(color_attachments=[tex]))
        self._target_size = (width, height)

    @staticmethod
    def _set(prog, name, value):
        if name not in prog:
            return  # optimized out by the GLSL compiler
        u = prog[name]
        if isinstance(value, (bytes, bytearray)):
            u.write(value)
        else:
            u.value = value

    def uniforms(self, obj, camera: Camera, size, settings: RenderSettings) -> dict:
        """Every uniform of the ray caster for this object, camera, viewport and settings."""
        w, h = size
        model = obj.model
        view, proj, _ = camera.matrices(model, w, h)
        world_from_clip = np.linalg.inv(proj @ view)
        tex_from_world = np.linalg.inv(model)
        lin = model[:3, :3]
        spacing_min = float(min(obj.volume.spacing))
        step_mm = settings.step * spacing_min
        tf = obj.tf
        vals = {
            "u_world_from_clip": _mat(world_from_clip),
            "u_tex_from_world": _mat(tex_from_world),
            "u_normal_matrix": np.asarray(np.linalg.inv(lin).T, np.float32).T.tobytes(),
            "u_texel": tuple(1.0 / float(d) for d in obj.dims),
            "u_step": step_mm,
            "u_opacity_exponent": step_mm / float(tf.unit_distance_mm),
            "u_max_alpha": float(settings.max_alpha),
            "u_skip_empty": bool(settings.skip_empty),
            "u_shading": bool(settings.shading and tf.shade),
            "u_material": (float(tf.ambient), float(tf.diffuse), float(tf.specular), float(tf.specular_power)),
            "u_background": tuple(float(c) for c in settings.background),
        }
        return vals

    def render(self, obj, camera: Camera | None = None, size=(512, 512), settings: RenderSettings | None = None,
               *, readback: bool = True, **overrides):
        """Render ``obj`` and return an (H, W, 4) float32 RGBA image, top row first.

        Keyword overrides are RenderSettings fields (mode, step, shading, background, ...).
        ``readback=False`` leaves the image on the GPU and returns None (frame timing);
        :attr:`last_seconds` is the GPU time of the frame up to ``glFinish``.
        """
        settings = _settings(settings, overrides)
        camera = camera or obj.camera
        w, h = int(size[0]), int(size[1])
        self._ensure_target(w, h)
        prog = self._prepare(obj, camera, (w, h), settings)
        tex, fbo = self._target
        t0 = time.perf_counter()
        if self.backend == "compute":
            self._set(prog, "u_size", (w, h))
            tex.bind_to_image(0, read=False, write=True)
            prog.run((w + 7) // 8, (h + 7) // 8, 1)
            self.ctx.memory_barrier()
        else:
            fbo.use()
            self.ctx.viewport = (0, 0, w, h)
            self._vao[settings.mode].render(mode=self.ctx.TRIANGLES, vertices=3)
        self.ctx.finish()
        self.last_seconds = time.perf_counter() - t0
        if not readback:
            return None
        img = np.frombuffer(tex.read(), dtype=np.float32).reshape(h, w, 4)
        return np.ascontiguousarray(img[::-1])

    def _prepare(self, obj, camera: Camera, size, settings: RenderSettings):
        """Compile (on first use) the mode's program, bind the object's textures, set every uniform."""
        prog = self.program(settings.mode)
        values = obj.bind(settings.mode)
        values.update(self.uniforms(obj, camera, size, settings))
        for name, value in values.items():
            self._set(prog, name, value)
        return prog

    def draw(self, obj, camera: Camera | None, size, framebuffer, settings: RenderSettings | None = None,
             *, viewport=None, scissor=None, finish: bool = True, **overrides) -> None:
        """Ray cast ``obj`` straight into ``framebuffer`` (a window's, or any colour target); no readback.

        ``size`` (w, h) is the image the camera frames (its aspect ratio); ``viewport`` (x, y, w, h)
        places it in the framebuffer's pixels (default ``(0, 0, w, h)``); ``scissor`` (x, y, w, h),
        if given, shades only those pixels (the viewer refines a frame in strips this way). The
        output is the same as :meth:`render`'s: composited over ``settings.background``, written
        without blending (blending, depth test and face culling are switched off). Fragment
        backend only. With ``finish``, :attr:`last_seconds` is the time up to ``glFinish``.
        """
        if self.backend != "fragment":
            raise ValueError("RayCaster.draw needs the fragment backend (the compute backend writes an image: use render)")
        import moderngl
        settings = _settings(settings, overrides)
        camera = camera or obj.camera
        w, h = int(size[0]), int(size[1])
        prog = self._prepare(obj, camera, (w, h), settings)
        self.ctx.disable(moderngl.BLEND | moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        t0 = time.perf_counter()
        framebuffer.use()
        self.ctx.viewport = tuple(int(v) for v in viewport) if viewport is not None else (0, 0, w, h)
        if scissor is not None:
            self.ctx.scissor = tuple(int(v) for v in scissor)
        try:
            self._vao[settings.mode].render(mode=self.ctx.TRIANGLES, vertices=3)
        finally:
            if scissor is not None:
                self.ctx.scissor = None
        if finish:
            self.ctx.finish()
            self.last_seconds = time.perf_counter() - t0

    def sample_points(self, obj, points: np.ndarray, mode: str = "ii") -> np.ndarray:
        """Values (in the volume's unit) of the sampling mode at texture coordinates ``points``.

        ``points`` is (N, 3) in [0, 1]^3 (x, y, z). Runs the mode's ``sample_value`` GLSL in a
        GLSL 4.3 compute shader (a probe for tests and tools; needs GL 4.3).
        """
        from .shaders import SAMPLING_FILES, _with_defines, compose
        if self.ctx.version_code < 430:
            raise ValueError("sample_points needs OpenGL 4.3")
        key = ("probe", mode)
        if key not in self._programs:
            src = ("#version 430\nlayout(local_size_x = 64) in;\n" + compose("common.glsl")
                   + compose(SAMPLING_FILES[mode]) + """
layout(std430, binding = 0) readonly buffer Points { vec4 points[]; };
layout(std430, binding = 1) writeonly buffer Values { float values[]; };
uniform uint u_count;
void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i < u_count) values[i] = sample_value(points[i].xyz) * u_value_scale;
}""")
            self._programs[key] = self.ctx.compute_shader(
                _with_defines(src, self._flags()))
        prog = self._programs[key]
        pts = np.zeros((len(points), 4), np.float32)
        pts[:, :3] = points
        for name, value in obj.bind(mode).items():
            self._set(prog, name, value)
        self._set(prog, "u_count", len(pts))
        src_buf, dst_buf = self.ctx.buffer(pts.tobytes()), self.ctx.buffer(reserve=max(len(pts), 1) * 4)
        try:
            src_buf.bind_to_storage_buffer(0)
            dst_buf.bind_to_storage_buffer(1)
            prog.run((len(pts) + 63) // 64)
            self.ctx.finish()
            u = np.frombuffer(dst_buf.read(), np.float32)[:len(pts)]
        finally:
            src_buf.release()
            dst_buf.release()
        return obj.vmin + u.astype(np.float64) * (obj.vmax - obj.vmin)

    def _release_target(self):
        if self._target is not None:
            for obj in self._target:
                if obj is not None:
                    obj.release()
        self._target = None
        self._target_size = None

    def release(self) -> None:
        self._release_target()
        for vao in self._vao.values():
            vao.release()
        for prog in self._programs.values():
            prog.release()
        self._programs.clear()
        self._vao.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()
