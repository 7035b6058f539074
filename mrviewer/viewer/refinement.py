"""The viewer's rendering policy, apart from its window and events: the cached image and its
interaction-LOD refinement (:class:`Refiner`), and re-packing and re-LOD of the atlas
(:class:`Repacker`).

The :class:`Refiner` owns the colour targets, the image on screen and its key, the refinement in
progress and the swaps since it was shown (:meth:`Refiner.swapped`). The :class:`Repacker` owns
the re-pack schedule, the TF and budget packed, the view the levels were chosen for, and the
versions of the atlas and the TF table the cached images are keyed on, with the last re-pack's
time; other pieces tell it what changed (:meth:`Repacker.applied`, :meth:`Repacker.previewed`)
and never write them. The LOD state itself is the render object's
(:class:`mrviewer.preprocess.lod_state.LodState`, ``obj.state``): a re-pack is one change of it,
uploaded by ``obj.apply``.

Rendering policy (interaction LOD, as the thesis proposes):

* the ray-cast image is cached; the window redraws only the image and the panel until
  something that changes the image changes (camera, TF, mode, budget, step, size...);
* while the user drags (orbit, pan, a TF point) or scrolls, and for ``settle_s`` after, every
  change gets a cheap frame: ``nb`` (``full`` stays ``full``), twice the ray step, at a
  fraction of the resolution that adapts to keep such frames near 60 ms;
* when the view settles the image is refined in the chosen mode at the full step and the full
  framebuffer resolution, in horizontal strips of about ``strip_s`` seconds each (scissored
  draws), so the window stays responsive even on a software rasterizer; the refined image is
  shown when complete.

Re-packing (TF or budget changes: LOD selection + packing with the cached pyramid + atlas
upload) is incremental (``PreprocessRequest(incremental=True)``, :func:`mrviewer.preprocess.packing.repack`):
only the blocks whose visibility or level changed are packed and written into the atlas
texture; a full re-pack when the atlas's free cells do not suffice. It runs synchronously on
the main thread, after one frame that shows "re-packing...".
While a TF point is dragged, the atlas is re-packed on every move when the last re-pack took
less than ``FAST_REPACK_S``; otherwise only the TF table is uploaded until the mouse is
released (:meth:`MultiResolutionObject.preview_transfer_function`).
"""
from __future__ import annotations

import math
import time
from dataclasses import replace

from ..modes import LodStrategy, SamplingMode

FAST_REPACK_S = 0.06      # re-pack on every TF drag move when the last re-pack was faster than this


def render_settings(mode: SamplingMode, step: float, shading: bool, background, lo: bool, jitter: bool = True):
    """The ray caster's settings of a frame: ``mode`` at ``step``, or for a cheap interaction frame
    (``lo``) the mode's :attr:`~mrviewer.modes.SamplingMode.interaction` mode at twice the step."""
    from ..render.raycast import RenderSettings
    mode = SamplingMode.parse(mode)
    if lo:
        return RenderSettings(mode=mode.interaction, step=step * 2.0, shading=shading, background=background,
                              jitter=jitter)
    return RenderSettings(mode=mode, step=step, shading=shading, background=background, jitter=jitter)


class Target:
    """An RGBA8 colour texture with its framebuffer."""

    def __init__(self, ctx, size):
        import moderngl
        self.size = (int(size[0]), int(size[1]))
        self.tex = ctx.texture(self.size, 4, dtype="f1")
        self.tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.tex.repeat_x = self.tex.repeat_y = False
        self.fbo = ctx.framebuffer(color_attachments=[self.tex])

    def release(self):
        self.fbo.release()
        self.tex.release()


class _Refine:
    def __init__(self, key, size):
        self.key = key
        self.size = size
        self.row = 0          # rows done, from the bottom
        self.seconds = 0.0
        self.strips = 0


class Refiner:
    """The image on screen, cached by the key of what it shows, and its interaction LOD: a cheap
    frame (:meth:`render_lo`) for each change while interacting, then the refined image in strips
    (:meth:`refine_strip`), one strip a frame (:meth:`update`)."""

    def __init__(self, ctx, rc, obj):
        self.ctx = ctx
        self.rc = rc                       # the viewer's RayCaster
        self.obj = obj                     # the viewer's MultiResolutionObject
        self.strip_s = 0.05
        self.lo_scale = 0.5
        self.lo = None
        self.hi = [None, None]             # [shown, work]
        self.shown = None                  # the Target on screen
        self.shown_key = None
        self.refine = None
        self.swaps_since_shown = 0
        self.lo_info = ""
        self.refined_info = ""
        self.refine_rate = None            # seconds per pixel of the last refine strips

    def _target(self, current, size):
        if current is not None and current.size == tuple(size):
            return current
        if current is not None:
            current.release()
        return Target(self.ctx, size)

    def render_lo(self, camera, area, s, key) -> None:
        """A cheap frame (settings ``s``) of the render ``area`` (framebuffer px) at ``lo_scale``, shown now."""
        aw, ah = area
        lw, lh = max(1, int(round(aw * self.lo_scale))), max(1, int(round(ah * self.lo_scale)))
        self.lo = self._target(self.lo, (lw, lh))
        self.rc.draw(self.obj, camera, (lw, lh), self.lo.fbo, s)
        t = self.rc.last_seconds
        self.lo_info = f"{s.mode} {lw}x{lh} step {s.step:g}: {t * 1000:.0f} ms"
        # keep interactive frames near 60 ms: adapt the resolution scale (0.15 .. 0.5)
        if t > 0.09:
            self.lo_scale = max(0.15, self.lo_scale * max(0.6, math.sqrt(0.06 / t)))
        elif t < 0.03:
            self.lo_scale = min(0.5, self.lo_scale * 1.15)
        self.shown, self.shown_key = self.lo, key
        self.swaps_since_shown = 0

    def refine_strip(self, camera, area, s, key, interaction_lod: bool) -> None:
        """The next strip of the refined image (settings ``s``) of ``key``; the whole image at once
        without ``interaction_lod``. Shown when its last strip is drawn."""
        aw, ah = area
        r = self.refine
        if r is None or r.key != key:
            self.hi[1] = self._target(self.hi[1], (aw, ah))
            r = self.refine = _Refine(key, (aw, ah))
        if interaction_lod:       # strips of about strip_s seconds, from the last strips' speed
            rows = 16 if self.refine_rate is None else int(self.strip_s / max(self.refine_rate * aw, 1e-12))
            rows = int(min(max(rows, 1), ah - r.row))
        else:
            rows = ah - r.row
        self.rc.draw(self.obj, camera, (aw, ah), self.hi[1].fbo, s, scissor=(0, r.row, aw, rows))
        t = self.rc.last_seconds
        self.refine_rate = t / max(1, rows * aw)
        r.row += rows
        r.seconds += t
        r.strips += 1
        if r.row >= ah:
            self.hi[0], self.hi[1] = self.hi[1], self.hi[0]
            self.shown, self.shown_key = self.hi[0], key
            self.swaps_since_shown = 0
            self.refined_info = f"{s.mode} {aw}x{ah} step {s.step:g}: {r.seconds * 1000:.0f} ms in {r.strips} strip(s)"
            self.refine = None

    def swapped(self) -> None:
        """The window swapped its buffers (the image shown has been on screen one more frame)."""
        self.swaps_since_shown += 1

    def update(self, camera, area, keys, settings, interaction_lod: bool, interacting) -> None:
        """One frame's rendering towards ``keys`` (the cheap and the refined image's key):
        ``settings(lo)`` gives the render settings, ``interacting()`` whether the user interacts."""
        lo_key, hi_key = keys
        if self.shown_key == hi_key:
            return
        if interaction_lod:
            refining_this = self.refine is not None and self.refine.key == hi_key
            if self.shown_key != lo_key and not refining_this:
                self.render_lo(camera, area, settings(lo=True), lo_key)
                return
            if interacting():
                return
        self.refine_strip(camera, area, settings(lo=False), hi_key, interaction_lod)

    def release(self) -> None:
        """Free the colour targets."""
        for t in [self.lo] + self.hi:
            if t is not None:
                t.release()
        self.lo, self.hi, self.shown = None, [None, None], None


class Repacker:
    """Re-packing of the viewer's :class:`~mrviewer.render.volume_object.MultiResolutionObject` on TF and budget
    changes (scheduled: run a frame later), on TF drags, and re-LOD on a settled view; and the
    versions of the atlas and the TF table that the cached images are keyed on.

    It owns those versions and :attr:`last_repack`: a change made elsewhere (the blend mode, the
    crop box, :mod:`mrviewer.viewer.scene`) is told to it through :meth:`applied` or :meth:`previewed`."""

    def __init__(self, obj, tf, budget, lod_key):
        self.obj = obj
        self.lod_key = lod_key             # the view the levels were chosen for
        self.last_relod = None             # seconds of the last re-LOD + re-pack + upload on a settled view
        self.packed = (tf, budget)         # the TF and budget the atlas holds
        self.tf_version = 0
        self.pack_version = 0
        self.job = None                    # what is to be re-packed
        self.job_announced = False
        self.last_repack = None            # (what, seconds)

    # -- what changed: the one place the versions move --------------------------------------------
    def applied(self, what: str, seconds: float) -> None:
        """A change of the LOD state was uploaded (``what``, in ``seconds``): the atlas, the index
        and the TF table or the blend uniforms may all have moved."""
        self.last_repack = (what, seconds)
        self.pack_version += 1
        self.tf_version += 1

    def previewed(self) -> None:
        """Only what the shader reads besides the atlas moved (a TF table or a window previewed
        while dragging): the images are out of date, the packed blocks are not."""
        self.tf_version += 1

    def relodded(self, view_key, seconds: float) -> None:
        """The ``view`` LOD was chosen again for ``view_key`` (in ``seconds``) and uploaded."""
        self.last_relod = seconds
        self.lod_key = view_key
        self.pack_version += 1

    # -- re-packs -------------------------------------------------------------------------------
    def schedule(self, what: str) -> None:
        self.job = what
        self.job_announced = False

    def repack_now(self, what: str, tf, budget) -> None:
        """Re-pack for ``tf`` and ``budget`` (one change of the LOD state) and upload it."""
        t0 = time.perf_counter()
        self.obj.apply(self.obj.state.change(tf=tf, budget_mb=budget))
        self.packed = (tf, budget)
        self.applied(what, time.perf_counter() - t0)

    def run_job(self, tf, budget) -> str | None:
        """The scheduled re-pack, for ``tf`` and ``budget``: what it re-packed, None when none ran."""
        if self.job is None:
            return None
        if not self.job_announced:      # this frame shows "re-packing..."; the next one does it
            self.job_announced = True
            return None
        what, self.job = self.job, None
        self.repack_now(what, tf, budget)
        return what

    def drag(self, tf, budget) -> None:
        """A TF drag move: re-pack now when the last re-pack was fast, else only upload the TF table."""
        if self.last_repack is not None and self.last_repack[1] < FAST_REPACK_S:
            self.repack_now("transfer function (drag)", tf, budget)
        else:
            self.obj.preview_transfer_function(tf)
            self.previewed()

    def relod_if_view_moved(self, camera, area, view_key, interacting: bool) -> bool:
        """On a settled view that differs from the one the ``view`` LOD was chosen for: choose the
        levels for this view and re-pack incrementally (only changed blocks are uploaded)."""
        if self.obj.lod != LodStrategy.VIEW or interacting or view_key == self.lod_key:
            return False
        t0 = time.perf_counter()
        self.obj.set_view(replace(camera), area)
        self.relodded(view_key, time.perf_counter() - t0)
        return True
