"""The RayCaster: the GL program that draws a VolumeRenderObject or a MultiResolutionObject.

One full-screen pass of the GLSL 3.3 fragment shader (``backend='fragment'``, the thesis's
design), or the same GLSL as a 4.3 compute shader (``backend='compute'``, much faster on
datacenter GPUs, which shade fragments on a small part of the chip). ``render`` returns an
``(H, W, 4)`` float32 RGBA array, top row first, composited over the background.
"""
from __future__ import annotations

from dataclasses import dataclass
import time

import numpy as np

from .camera import Camera
from .shaders import SAMPLING_FILES, raycast_sources

MODES = tuple(SAMPLING_FILES)


@dataclass
class RenderSettings:
    """What a render depends on besides the object and the camera."""

    mode: str = "ii"
    step: float = 0.5            # in voxels of the smallest spacing
    shading: bool = True
    background: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    max_alpha: float = 0.99      # early ray termination
    skip_empty: bool = True


def _mat(m: np.ndarray) -> bytes:
    return np.asarray(m, dtype=np.float32).T.tobytes()  # GLSL matrices are column-major


class RayCaster:
    """GL programs (one per sampling mode, compiled on first use) and the render target."""

    def __init__(self, ctx, backend: str = "fragment"):
        if backend not in ("fragment", "compute"):
            raise ValueError("backend must be 'fragment' or 'compute'")
        if backend == "compute" and ctx.version_code < 430:
            raise ValueError(f"the compute backend needs OpenGL 4.3 (this context: {ctx.version_code})")
        self.ctx = ctx
        self.backend = backend
        self._programs: dict[str, object] = {}
        self._vao = {}
        self._target = None
        self._target_size = None
        self.last_seconds = float("nan")

    def program(self, mode: str):
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; use one of {', '.join(MODES)}")
        if mode not in self._programs:
            src = raycast_sources(mode, self.backend)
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
        settings = settings or RenderSettings()
        if overrides:
            settings = RenderSettings(**{**settings.__dict__, **overrides})
        camera = camera or obj.camera
        w, h = int(size[0]), int(size[1])
        prog = self.program(settings.mode)
        self._ensure_target(w, h)
        values = obj.bind(settings.mode)
        values.update(self.uniforms(obj, camera, (w, h), settings))
        for name, value in values.items():
            self._set(prog, name, value)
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
