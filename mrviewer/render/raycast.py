"""The RayCaster: the GL program that draws a VolumeRenderObject or a MultiResolutionObject.

The :class:`RayCaster` owns its programs (one per sampling mode), their vertex arrays and its render target,
and releases them; :class:`RenderSettings` is the per-render value (mode, step, shading, blend,
background...). It draws any render object and holds none.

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

from ..camera import Camera
from ..errors import InputError
from ..modes import Backend, IICorners, SamplingMode
from .shaders import compose, raycast_sources, with_defines


def is_software_gl(ctx) -> bool:
    """True for Mesa's CPU rasterizers (llvmpipe, softpipe): GL without a GPU."""
    renderer = str(ctx.info.get("GL_RENDERER", "")).lower()
    return "llvmpipe" in renderer or "softpipe" in renderer


def choose_backend(ctx, backend: Backend = Backend.AUTO) -> Backend:
    """The backend ``auto`` stands for on ``ctx``: compute or fragment (:class:`mrviewer.modes.Backend`).

    The GLSL 4.3 compute shader where the GL has compute shaders and runs on a GPU (13-30x the
    fragment pass on an H100, docs/benchmarks.md); the GLSL 3.3 fragment pass on Mesa's CPU
    rasterizers, where it is the faster of the two (llvmpipe, docs/benchmarks.md), and on GL
    below 4.3. An explicit fragment or compute is checked and returned as it is.
    """
    backend = Backend.parse(backend)
    if backend is Backend.COMPUTE and ctx.version_code < backend.version_code:
        raise ValueError(f"the compute backend needs OpenGL 4.3 (this context: {ctx.version_code}); "
                         f"use backend 'fragment' or 'auto'")
    if backend is not Backend.AUTO:
        return backend
    compute = ctx.version_code >= Backend.COMPUTE.version_code and not is_software_gl(ctx)
    return Backend.COMPUTE if compute else Backend.FRAGMENT


def max_image_size(ctx) -> tuple[int, int]:
    """The largest (width, height) the GL allows for an image: GL_MAX_TEXTURE_SIZE and
    GL_MAX_VIEWPORT_DIMS (a driver may still refuse a smaller float target: see :meth:`RayCaster.render`)."""
    info = ctx.info
    tex = int(info.get("GL_MAX_TEXTURE_SIZE") or 0) or 1 << 30
    vw, vh = (tuple(int(v) for v in info.get("GL_MAX_VIEWPORT_DIMS") or (tex, tex)) + (tex,))[:2]
    return min(tex, vw), min(tex, vh)


def check_image_size(ctx, size) -> None:
    """Refuse an image size beyond the GL's limits (:func:`max_image_size`), naming them."""
    w, h = (int(v) for v in size)
    mw, mh = max_image_size(ctx)
    if w > mw or h > mh:
        raise InputError(f"image size {w}x{h} exceeds this GL's limit of {mw}x{mh} (GL_MAX_TEXTURE_SIZE, "
                         f"GL_MAX_VIEWPORT_DIMS of {ctx.info.get('GL_RENDERER')}); choose a smaller --size")


@dataclass
class RenderSettings:
    """What a render depends on besides the object and the camera."""

    mode: SamplingMode = SamplingMode.II
    step: float = 0.5            # in voxels of the smallest spacing
    shading: bool = True
    background: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    max_alpha: float = 0.99      # early ray termination
    skip_empty: bool = True
    jitter: bool = True          # per-pixel ray-start offset (mrviewer.jitter); off: every lattice starts at t_near
    #: composite: a sample in a level-l block stands for 2^l lattice points, opacity corrected (Ljung et al. 2006;
    #: glsl/composite.glsl); off: every lattice point sampled
    adaptive_step: bool = False


def _settings(settings: RenderSettings | None, overrides: dict) -> RenderSettings:
    settings = settings or RenderSettings()
    if overrides:
        settings = RenderSettings(**{**settings.__dict__, **overrides})
    return settings


def _mat(m: np.ndarray) -> bytes:
    return np.asarray(m, dtype=np.float32).T.tobytes()  # GLSL matrices are column-major


class RayCaster:
    """GL programs (one per sampling mode, compiled on first use) and the render target."""

    def __init__(self, ctx, backend: Backend = Backend.AUTO, ii_corners: IICorners = IICorners.AUTO):
        """``backend``: :class:`mrviewer.modes.Backend`, ``auto`` by default (:func:`choose_backend`);
        :attr:`backend` holds the one in use. ``ii_corners``: :class:`mrviewer.modes.IICorners`;
        ``auto`` takes ``sparse`` on software GL, ``dense`` on a GPU."""
        backend = choose_backend(ctx, backend)
        ii_corners = IICorners.parse(ii_corners)
        if ii_corners is IICorners.AUTO:
            ii_corners = IICorners.SPARSE if is_software_gl(ctx) else IICorners.DENSE
        self.ii_corners = ii_corners
        self.ctx = ctx
        self.backend = backend
        self._programs: dict[str, object] = {}
        self._vao = {}
        self._target = None
        self._target_size = None
        self.last_seconds = float("nan")

    def _flags(self) -> tuple:
        return self.ii_corners.defines

    def program(self, mode: SamplingMode):
        mode = SamplingMode.parse(mode)
        if mode not in self._programs:
            src = raycast_sources(mode, self.backend, self._flags())
            if self.backend is Backend.COMPUTE:
                self._programs[mode] = self.ctx.compute_shader(src["compute_shader"])
            else:
                prog = self.ctx.program(**src)
                self._programs[mode] = prog
                self._vao[mode] = self.ctx.vertex_array(prog, [])
        return self._programs[mode]

    def allocate(self, size) -> None:
        """Make the ``(w, h)`` render target now, so that a size the GL refuses fails before any work."""
        self._ensure_target(int(size[0]), int(size[1]))

    def _ensure_target(self, width: int, height: int):
        if self._target_size == (width, height):
            return
        self._release_target()
        check_image_size(self.ctx, (width, height))
        tex = fbo = None
        try:
            tex = self.ctx.texture((width, height), 4, dtype="f4")
            if self.backend is not Backend.COMPUTE:
                fbo = self.ctx.framebuffer(color_attachments=[tex])
        except Exception as exc:
            if tex is not None:
                tex.release()
            raise InputError(f"the GL cannot make a {width}x{height} float RGBA image "
                             f"({str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__}; "
                             f"{width * height * 16 / 2**30:.1f} GiB on {self.ctx.info.get('GL_RENDERER')}); "
                             f"choose a smaller --size") from None
        self._target = (tex, fbo)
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
            "u_adaptive_step": bool(settings.adaptive_step),
            "u_shading": bool(settings.shading and tf.shade),
            "u_material": (float(tf.ambient), float(tf.diffuse), float(tf.specular), float(tf.specular_power)),
            "u_background": tuple(float(c) for c in settings.background),
            "u_jitter": bool(settings.jitter),
            "u_pixel_origin": (0, 0),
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
        if self.backend is Backend.COMPUTE:
            self._set(prog, "u_size", (w, h))
            tex.bind_to_image(0, read=False, write=True)
            prog.run((w + 7) // 8, (h + 7) // 8, 1)
            self.ctx.memory_barrier()
        else:
            fbo.use()
            self.ctx.viewport = (0, 0, w, h)
            self._vao[SamplingMode.parse(settings.mode)].render(mode=self.ctx.TRIANGLES, vertices=3)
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
        without blending (blending, depth test and face culling are switched off; the scissor
        is off afterwards). Both backends: the fragment pass shades the framebuffer's pixels
        directly; the compute backend casts the rays of the viewport's pixels inside the scissor
        (one dispatch over just that rectangle, with the viewport's size as the image size, so
        every pixel gets the ray it has in the whole image) into an rgba32f image, then copies
        them into the framebuffer with one textured pass (``texelFetch``: the floats as they
        are). With ``finish``, :attr:`last_seconds` is the time up to ``glFinish``.
        """
        import moderngl
        settings = _settings(settings, overrides)
        camera = camera or obj.camera
        w, h = int(size[0]), int(size[1])
        vp = tuple(int(v) for v in viewport) if viewport is not None else (0, 0, w, h)
        sc = tuple(int(v) for v in scissor) if scissor is not None else None
        prog = self._prepare(obj, camera, (w, h), settings)
        self._set(prog, "u_pixel_origin", vp[:2])          # the jitter counts pixels from the viewport's corner
        self.ctx.disable(moderngl.BLEND | moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        t0 = time.perf_counter()
        if self.backend is Backend.COMPUTE:
            self._draw_compute(prog, framebuffer, vp, sc)
        else:
            framebuffer.use()
            self.ctx.viewport = vp
            if sc is not None:
                self.ctx.scissor = sc
            try:
                self._vao[SamplingMode.parse(settings.mode)].render(mode=self.ctx.TRIANGLES, vertices=3)
            finally:
                if sc is not None:
                    self.ctx.scissor = None
        if finish:
            self.ctx.finish()
            self.last_seconds = time.perf_counter() - t0

    def _draw_compute(self, prog, framebuffer, vp, sc) -> None:
        """:meth:`draw`'s compute path: dispatch over the viewport cut to the scissor, then copy."""
        vx, vy, vw, vh = vp
        x0, y0, x1, y1 = 0, 0, vw, vh                       # the pixels to shade, in viewport pixels
        if sc is not None:
            sx, sy, sw, sh = sc
            x0, y0 = max(x0, sx - vx), max(y0, sy - vy)
            x1, y1 = min(x1, sx + sw - vx), min(y1, sy + sh - vy)
        if x1 <= x0 or y1 <= y0:
            return
        tw, th = self._target_size or (0, 0)
        if tw < vw or th < vh:                               # the image only grows here (strips, lo frames)
            self._ensure_target(max(tw, vw), max(th, vh))
        tex = self._target[0]
        self._set(prog, "u_size", (vw, vh))
        self._set(prog, "u_rect", (x0, y0, x1 - x0, y1 - y0))
        tex.bind_to_image(0, read=False, write=True)
        try:
            prog.run((x1 - x0 + 7) // 8, (y1 - y0 + 7) // 8, 1)
        finally:
            self._set(prog, "u_rect", (0, 0, 0, 0))          # render() shades the whole image
        self.ctx.memory_barrier()
        key = ("draw-copy",)
        if key not in self._programs:                        # released with the ray-cast programs
            copy_fs = ("#version 330 core\nuniform sampler2D u_image;\nuniform ivec2 u_origin;\nout vec4 frag_color;\n"
                       "void main() { frag_color = texelFetch(u_image, ivec2(gl_FragCoord.xy) - u_origin, 0); }\n")
            self._programs[key] = self.ctx.program(vertex_shader=raycast_sources(SamplingMode.FULL)["vertex_shader"],
                                                   fragment_shader=copy_fs)
            self._vao[key] = self.ctx.vertex_array(self._programs[key], [])
        copy = self._programs[key]
        framebuffer.use()
        self.ctx.viewport = vp
        self.ctx.scissor = (vx + x0, vy + y0, x1 - x0, y1 - y0)
        tex.use(location=0)
        copy["u_image"].value = 0
        copy["u_origin"].value = (vx, vy)
        try:
            self._vao[key].render(mode=self.ctx.TRIANGLES, vertices=3)
        finally:
            self.ctx.scissor = None

    def sample_points(self, obj, points: np.ndarray, mode: SamplingMode = SamplingMode.II) -> np.ndarray:
        """Values (in the volume's unit) of the sampling mode at texture coordinates ``points``.

        ``points`` is (N, 3) in [0, 1]^3 (x, y, z). Runs the mode's ``sample_value`` GLSL in a
        GLSL 4.3 compute shader (a probe for tests and tools; needs GL 4.3).
        """
        mode = SamplingMode.parse(mode)
        if self.ctx.version_code < Backend.COMPUTE.version_code:
            raise ValueError("sample_points needs OpenGL 4.3")
        key = ("probe", mode)
        if key not in self._programs:
            # The sampling file includes common.glsl (sample_value, the uniforms) itself.
            src = ("#version 430\nlayout(local_size_x = 64) in;\n" + compose(mode.glsl_file) + """
layout(std430, binding = 0) readonly buffer Points { vec4 points[]; };
layout(std430, binding = 1) writeonly buffer Values { float values[]; };
uniform uint u_count;
void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i < u_count) values[i] = sample_value(points[i].xyz) * u_value_scale;
}""")
            self._programs[key] = self.ctx.compute_shader(
                with_defines(src, self._flags()))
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
