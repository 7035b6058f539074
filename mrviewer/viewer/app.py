"""The viewer's application: :class:`Viewer` and :func:`run_viewer`, ``mrviewer view``.

The :class:`Viewer` owns what the user changes while it runs -- the sampling mode, step, shading,
budget, camera and TF -- and the actions that keys, panel and script call to change them, the frame
loop and the screenshots (the window's input handlers are :mod:`.input`'s mixin, the screenshots
:mod:`.screenshots`'). It starts from a
:class:`~mrviewer.viewer.options.ViewerOptions` and is composed of pieces that own the rest: the
:class:`~mrviewer.render.volume_object.MultiResolutionObject` (the LOD state and its textures), the
:class:`~mrviewer.viewer.refinement.Repacker` (re-packs, re-LOD and the versions the cached images are
keyed on), the :class:`~mrviewer.viewer.refinement.Refiner` (the image on screen), the
:class:`~mrviewer.viewer.scene.SceneControls` (blend mode, crop, jitter), the
:class:`~mrviewer.viewer.panel.Panel`, the MPR panes and the orientation labels. A piece that changes
another's state calls that piece's method instead of writing its attributes (one stand-in is
left, for the render object: the window previewed during a projection's ctrl-drag,
:func:`mrviewer.viewer.scene._preview_projection`)."""
from __future__ import annotations

import collections
import sys
import time
from dataclasses import replace
from pathlib import Path

from ..errors import InputError, printable
from ..modes import LodStrategy, SamplingMode
from .controls import BUDGET_MAX_MB, BUDGET_MIN_MB, DEG_PER_PX, ZOOM_PER_CLICK
from .input import InputHandlers
from .mpr_panes import MprPanes
from .orientation_overlay import OrientationOverlay
from .panel import Panel, editor_range
from .background import BackgroundLod, next_refinement
from .refinement import Refiner, Repacker, render_settings
from .scene import SceneControls
from .options import ViewerOptions
from .screenshots import Screenshots
from .window import Blit, gui_renderer, open_window, sync_display, window_gl_versions, window_id


class Viewer(InputHandlers, Screenshots):
    """State, input handlers, actions and the frame loop of ``mrviewer view``.

    ``options`` (:class:`~mrviewer.viewer.options.ViewerOptions`) are the start; from then on the
    viewer owns the mode, step, shading, budget, camera and TF it draws with, the
    :class:`~mrviewer.render.volume_object.MultiResolutionObject` its LOD state and textures, the
    :class:`~mrviewer.viewer.refinement.Repacker` the re-packs and the versions the cached images
    are keyed on, the :class:`~mrviewer.viewer.scene.SceneControls` the blend mode, crop and jitter.
    """

    def __init__(self, wnd, volume, tf, options: ViewerOptions | None = None):
        from imgui_bundle import imgui
        from ..preprocess.lod.strategy import View
        from ..preprocess.request import PreprocessRequest
        from ..preprocess.store_preview import preview_level, store_preview
        from ..render.volume_object import MultiResolutionObject
        from ..render.raycast import RayCaster, choose_backend
        from .tf_editor import Histogram, TFCanvas, TFEditModel
        from ..transfer import list_presets

        o = options or ViewerOptions()
        self.options = o
        self.wnd = wnd
        self.ctx = wnd.ctx
        try:
            self.backend = choose_backend(self.ctx, o.backend)
        except ValueError as exc:
            raise InputError(f"--backend {o.backend}: {exc}") from None
        self.volume = volume
        self.script = o.script
        self.screenshot_dir = o.screenshot_dir
        self.mode = o.mode
        self.step = o.step
        self.shading = bool(o.shading)
        self.background = o.background
        self.interaction_lod = bool(o.interaction_lod)
        self.settle_s = 0.2
        self.show_panel = True
        self.home = o.camera
        self.camera = replace(self.home)
        self.quit_requested = False

        wnd.exit_key = None                       # Esc goes through on_key_event (clean exit)
        imgui.create_context()
        imgui.get_io().set_ini_filename("")
        self.gui = gui_renderer(wnd)
        self.io = imgui.get_io()
        self.mpr = MprPanes(self.ctx, volume, self.gui)   # the MPR slices beside the 3-D view (key x)
        self.mpr.set_window_from(*o.mpr_window)

        from ..render.gpu_memory import resolve_budget
        #: the budget chosen at start (``auto``: what the GPU can spare) and why; the HUD shows it
        self.budget_choice = resolve_budget(o.budget_mb, volume, self.ctx)
        self.budget = float(min(max(self.budget_choice.mb, BUDGET_MIN_MB), BUDGET_MAX_MB))
        if o.mode is None:                    # full for a volume that fits the budget whole, else ii
            from ..render.gpu_memory import default_mode
            from ..render.volume_object import max_texture_size
            self.mode = default_mode(volume, self.budget_choice, max_texture_size(self.ctx))[0]
        self.tf = tf
        # The LOD strategy is the request's (None: LodStrategy.default, ``view`` for this camera). The first
        # picture comes from what is cheap, the thesis's LOD (no LOD statistics); the final strategy's
        # levels are built in the background and replace it (viewer/background.py).
        final = LodStrategy.resolve(o.lod, has_camera=True)
        first = LodStrategy.THESIS if final.needs_statistics else final
        request = PreprocessRequest(strategy=first, view=View.of(replace(self.camera), volume, self.area_px()),
                                    projection=o.projection, crop=o.crop, block_size=o.block_size,
                                    use_cache=o.use_cache, incremental=True)
        t_first = time.perf_counter()
        # A large multiscale store: the first picture from its own coarse level (preprocess/store_preview.py).
        level = preview_level(volume, self.budget, o.block_size) if self.mode.multiresolution else None
        preview = store_preview(volume, level, o.block_size) if level is not None else None
        self.obj = MultiResolutionObject.of(self.ctx, volume, tf, request, budget_mb=self.budget, preview=preview)
        #: seconds from the voxels in memory to the first picture's textures (its LOD and upload)
        self.first_lod_s = time.perf_counter() - t_first
        self.lod_worker = BackgroundLod()
        self._final_lod = final
        if final is not first or preview is not None:     # started once the first picture is on screen
            self.lod_worker.defer(*next_refinement(self.obj.state, final))
        # re-packing and re-LOD; the levels were chosen for this view
        self.repacker = Repacker(self.obj, tf, self.budget, self._view_key())
        self.rc = RayCaster(self.ctx, backend=self.backend)
        # blend mode, crop box, jitter, the TF's ctrl-drag (keys b, c, j)
        self.scene = SceneControls(self, blend=self.obj.projection.blend, crop=o.crop, jitter=o.jitter)
        self._blitter = Blit(self.ctx)

        self.presets = [name for name, _, _ in list_presets()]
        self._tf_cache = {}
        self.hist = Histogram(volume.voxels, self.obj.vmin, self.obj.vmax)
        self.editor = TFEditModel(tf, on_change=self._on_tf_edit)
        self.canvas = TFCanvas(self.editor, self.hist, self._display_range(tf))

        # render state: the image on screen and its refinement
        self.refiner = Refiner(self.ctx, self.rc, self.obj)
        # input state
        self._drag = None                  # (button, pan?) while a drag that began in the render area goes on
        self._last_input = -1e9
        self._window_shot = None
        self.status_line = ("", 0.0)       # (text, when): the panel shows it for a few seconds
        self.panel = Panel(self)
        self.orientation = OrientationOverlay()   # L/R, A/P, S/I at the view's edges (key o)
        # timing
        self.frames = 0
        self._t_last = time.perf_counter()
        self.fps = 0.0
        self.frame_ms = 0.0
        self._frame_times = collections.deque()

    # -- geometry -------------------------------------------------------------------------------
    def panel_width(self) -> int:
        """Panel width in window (logical) pixels, 0 when hidden."""
        if not self.show_panel:
            return 0
        return int(min(390, max(250, 0.36 * self.wnd.width)))

    def mpr_width(self) -> int:
        """The MPR column's width in window (logical) pixels, 0 when hidden."""
        return self.mpr.width(self.wnd.width, self.wnd.height, self.panel_width())

    def area_logical(self):
        return max(1, self.wnd.width - self.panel_width() - self.mpr_width()), max(1, self.wnd.height)

    def area_center_logical(self):
        w, h = self.area_logical()
        return w // 2, h // 2

    def area_px(self):
        """The render area in framebuffer pixels (HiDPI: buffer size, not window size)."""
        bw, bh = self.wnd.buffer_size
        pw = int(round((self.panel_width() + self.mpr_width()) * self.wnd.pixel_ratio))
        return max(1, bw - pw), max(1, bh)

    def window_id(self) -> int:
        return window_id(self.wnd)

    # -- transfer functions ------------------------------------------------------------------------
    def _load_tf(self, name: str):
        """The preset ``name``; a relative one (``mr-auto``, ...) resolved for this viewer's volume
        (so :meth:`set_preset` and :meth:`next_preset` show it in the data's values), cached."""
        from ..transfer import load_preset
        if name not in self._tf_cache:
            self._tf_cache[name] = load_preset(name, volume=self.volume)
        return self._tf_cache[name]

    def _display_range(self, tf):
        """Default value range of the TF editor for ``tf`` (see :func:`~mrviewer.viewer.panel.editor_range`)."""
        return editor_range(self.hist, self.obj.vmin, self.obj.vmax, tf)

    def preset_index(self) -> int:
        base = self.tf.name[:-len(" (edited)")] if self.tf.name.endswith(" (edited)") else self.tf.name
        return self.presets.index(base) if base in self.presets else -1

    # -- actions (keys, panel and script call these) -------------------------------------------
    def set_preset(self, name: str) -> None:
        tf = self._load_tf(name)
        self.editor.reset(tf)
        self.canvas.set_range(*self._display_range(tf))
        self.apply_tf(tf, final=True)
        self.status(f"preset {tf.name}")

    def next_preset(self, d: int = 1) -> None:
        i = self.preset_index()
        self.set_preset(self.presets[(i + d) % len(self.presets)] if i >= 0 else self.presets[0])

    def set_mode(self, mode: SamplingMode | str) -> None:
        try:
            self.mode = SamplingMode.parse(mode)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        self.status(f"mode {self.mode}")

    def cycle_mode(self) -> None:
        self.set_mode(self.mode.next())

    def set_budget(self, mb: float) -> None:
        mb = float(min(max(mb, BUDGET_MIN_MB), BUDGET_MAX_MB))
        if mb != self.budget:
            self.budget = mb
            self.repacker.schedule(f"budget {mb:g} MB")

    def change_budget(self, factor: float) -> None:
        self.set_budget(self.budget * factor)

    def set_shading(self, on: bool) -> None:
        self.shading = bool(on)
        self.status("shading " + ("on" if on else "off"))

    def set_step(self, step: float) -> None:
        self.step = float(min(max(step, 0.05), 8.0))

    def set_interaction_lod(self, on: bool) -> None:
        """Cheap frames while the user interacts (on), or every frame refined (off)."""
        self.interaction_lod = bool(on)
        self.status("interaction LOD " + ("on" if self.interaction_lod else "off"))

    def reset_view(self) -> None:
        h = self.home
        self.camera.azimuth, self.camera.elevation, self.camera.zoom, self.camera.pan = \
            h.azimuth, h.elevation, h.zoom, tuple(h.pan)
        self.status("view reset")

    def orbit(self, dx_px: float, dy_px: float) -> None:
        c = self.camera
        c.azimuth = (c.azimuth - dx_px * DEG_PER_PX + 180.0) % 360.0 - 180.0
        c.elevation = (c.elevation + dy_px * DEG_PER_PX + 180.0) % 360.0 - 180.0
        self.touch()

    def pan_px(self, dx_px: float, dy_px: float) -> None:
        w, h = self.area_logical()
        s = 2.0 / max(1.0, min(w, h)) / max(self.camera.zoom, 1e-6)
        px, py = self.camera.pan
        self.camera.pan = (px - dx_px * s, py + dy_px * s)
        self.touch()

    def zoom_by(self, clicks: float) -> None:
        self.camera.zoom = float(min(max(self.camera.zoom * ZOOM_PER_CLICK ** clicks, 0.05), 100.0))
        self.touch()

    def quit(self) -> None:
        self.quit_requested = True

    def status(self, text: str) -> None:
        self.status_line = (text, time.perf_counter())

    def touch(self) -> None:
        """Note user interaction now (interaction LOD: cheap frames until the view settles)."""
        self._last_input = time.perf_counter()

    def touch_clock(self) -> None:
        """After a long pause (script), do not count it in the frame rate."""
        self._t_last = time.perf_counter()
        self._frame_times.clear()

    # -- TF changes and re-packing -------------------------------------------------------------
    def _on_tf_edit(self, tf, final: bool) -> None:
        self.apply_tf(tf, final=final)

    def apply_tf(self, tf, final: bool = True) -> None:
        """Use ``tf``: final changes re-pack (after one frame showing it); drags preview."""
        self.tf = tf
        if self.editor.tf is not tf:
            self.editor.show(tf)
        if final:
            self.repacker.schedule("transfer function")
            return
        self.touch()
        if self.lod_worker.holds_state:   # the state is the worker's: the TF table alone meanwhile
            self.obj.preview_transfer_function(tf)
            self.repacker.previewed()
            return
        self.repacker.drag(tf, self.budget)

    def _refine_when_shown(self) -> None:
        """Start the deferred background change once this state's picture is on screen, or at once when a re-pack
        or the user's input wants the state (at the end of a frame: a script step at the next one sees it under
        way). Meanwhile nothing else changes the state: the change would run here, on the GL thread."""
        if self.lod_worker.pending and (self.shown() or self.repacker.job is not None or self.interacting()):
            self.lod_worker.start_deferred()

    def apply_background(self, change) -> None:
        """Upload a change the background worker finished (None: nothing yet); the picture refines. While the
        state still stands on a store's preview, the next refinement is deferred until this picture is shown."""
        if change is None:
            return
        self.obj.apply(change)
        what, seconds = self.lod_worker.what, self.lod_worker.last_seconds
        self.repacker.applied(f"{what} (background)", seconds)
        self.status(f"refined: {what} in {seconds:.1f} s")
        if self.obj.state.preview is not None:
            self.lod_worker.defer(*next_refinement(self.obj.state, self._final_lod))

    def _run_job(self) -> None:
        what = self.repacker.run_job(self.tf, self.budget)
        if what is not None:
            self.status(f"re-packed ({what}) in {self.repacker.last_repack[1] * 1000:.0f} ms")


    def attach(self) -> None:
        """Make this viewer the window's event handler."""
        w = self.wnd
        w.key_event_func = self.on_key_event
        w.unicode_char_entered_func = self.on_unicode_char_entered
        w.mouse_position_event_func = self.on_mouse_position_event
        w.mouse_press_event_func = self.on_mouse_press_event
        w.mouse_release_event_func = self.on_mouse_release_event
        w.mouse_drag_event_func = self.on_mouse_drag_event
        w.mouse_scroll_event_func = self.on_mouse_scroll_event
        w.resize_func = self.on_resize
        w.close_func = self.on_close

    # -- rendering ---------------------------------------------------------------------------
    def _settings(self, lo: bool):
        return render_settings(self.mode, self.step, self.shading, self.background, lo, self.scene.jitter)

    def _keys(self):
        aw, ah = self.area_px()
        c = self.camera
        common = (c.azimuth, c.elevation, c.zoom, tuple(c.pan), aw, ah, self.shading, self.background,
                  self.repacker.tf_version, self.repacker.pack_version, self.scene.jitter)
        return common + ("lo",), common + (self.mode, self.step)

    def interacting(self) -> bool:
        return (self._drag is not None or self.editor.dragging
                or time.perf_counter() - self._last_input < self.settle_s)

    def shown(self) -> bool:
        """The refined image of what the GPU holds now is on screen and no re-pack is pending (a LOD
        being built in the background may still replace it)."""
        return (self.repacker.job is None and not self.interacting() and self.refiner.shown_key == self._keys()[1]
                and self.refiner.swaps_since_shown >= 2)

    def settled(self) -> bool:
        """The refined image of the final state is on screen: nothing is pending, in the background neither."""
        return not self.lod_worker.holds_state and self.shown()

    def _view_key(self):
        c = self.camera
        return (c.azimuth, c.elevation, c.zoom, tuple(c.pan), tuple(self.area_px()))

    def _update_volume(self) -> None:
        waiting = self.interacting() or self.lod_worker.holds_state
        if self.repacker.relod_if_view_moved(self.camera, self.area_px(), self._view_key(), waiting):
            self.status(f"LOD chosen for this view in {self.repacker.last_relod * 1000:.0f} ms")
        self.refiner.update(self.camera, self.area_px(), self._keys(), self._settings, self.interaction_lod,
                            self.interacting)

    def _blit(self) -> None:
        if self.refiner.shown is not None:
            self._blitter.draw(self.wnd, self.refiner.shown.tex, self.area_px())

    def sync_display(self) -> None:
        """glFinish and XSync: what was swapped is on the X server."""
        sync_display(self.wnd)

    # -- state for the HUD and the script --------------------------------------------------------
    def state(self) -> dict:
        r = self.obj.report
        c = self.camera
        return {
            "preset": self.tf.name, "mode": self.mode, "step": self.step, "shading": self.shading,
            "backend": self.rc.backend, "backend_label": self.backend_label(), "gl_version": int(self.ctx.version_code),
            "gl_renderer": str(self.ctx.info.get("GL_RENDERER", "")),
            "budget_mb": self.budget, "camera": [c.azimuth, c.elevation, c.zoom, list(c.pan)],
            "blocks_per_level": list(map(int, r.counts)), "invisible": int(r.invisible),
            "reduction": float(r.reduction), "atlas_mb": float(r.atlas_mb),
            "last_repack_s": None if self.repacker.last_repack is None else self.repacker.last_repack[1],
            "last_repack": dict(self.obj.last_repack), "lod": self.obj.lod, "last_relod_s": self.repacker.last_relod,
            "lod_shown": str(r.strategy), "lossless": bool(r.lossless), "first_lod_s": self.first_lod_s,
            "store_level": self.obj.change.info.get("preview_level"),
            "store_lod": self.obj.change.info.get("store_lod"),
            "lod_refining": self.lod_worker.busy, "lod_refine_s": self.lod_worker.last_seconds,
            "frame_ms": self.frame_ms, "frames": self.frames, "clock_s": time.perf_counter(),
            "lo": self.refiner.lo_info, "refined": self.refiner.refined_info, "fps": self.fps,
            "window": list(self.wnd.size), "buffer": list(self.wnd.buffer_size), "area_px": list(self.area_px()),
            "panel_px": int(round(self.panel_width() * self.wnd.pixel_ratio)),
            "tf_points": len(self.tf.opacity), "interaction_lod": self.interaction_lod,
            "tf_canvas": {"rect": None if self.canvas.rect is None else [float(v) for v in self.canvas.rect],
                          "range": [self.canvas.lo, self.canvas.hi]},
            "panel_fit": self.panel.fit, "panel_fit_worst": self.panel.fit_worst,
            "orientation_labels": self.orientation.state(self),
            "mpr": dict(self.mpr.state(), upload_ms=self.mpr.last_update_ms),
            "scene": self.scene.state(),
        }

    def backend_label(self) -> str:
        """The ray caster's backend and its GLSL: ``compute (GLSL 4.3)`` or ``fragment (GLSL 3.3)``."""
        return self.rc.backend.label

    def canvas_tolerances(self):
        w = max(100.0, self.panel_width() - 20.0)
        return 7.0 / w * (self.canvas.hi - self.canvas.lo), 7.0 / 130.0

    # -- the frame loop -------------------------------------------------------------------------
    def busy(self) -> bool:
        return (self.repacker.job is not None or self.refiner.refine is not None or self.interacting()
                or self.refiner.shown_key != self._keys()[1] or (self.script is not None and not self.script.done))

    def frame(self) -> None:
        from imgui_bundle import imgui
        t0 = time.perf_counter()
        dt = max(1e-6, t0 - self._t_last)
        self._t_last = t0
        self._frame_times.append(t0)
        while len(self._frame_times) > 2 and t0 - self._frame_times[0] > 1.0:
            self._frame_times.popleft()
        if len(self._frame_times) > 1:        # frames over the last second
            self.fps = (len(self._frame_times) - 1) / max(1e-6, t0 - self._frame_times[0])
        self.io.delta_time = min(dt, 1.0)
        if self.script is not None:
            self.script.step(self)
        if self.quit_requested:
            return
        self.apply_background(self.lod_worker.poll())
        if not self.lod_worker.holds_state:   # the state is the worker's until its change is in
            self._run_job()
        self._update_volume()
        self.wnd.use()
        self.ctx.scissor = None
        self.wnd.clear(*self.background[:3], 1.0)
        self._blit()
        imgui.new_frame()
        self.panel.draw()
        self.orientation.draw(self)
        self.mpr.draw(self)
        imgui.render()
        self.gui.render(imgui.get_draw_data())
        if self._window_shot is not None:
            self._take_window_screenshot()
        self.frame_ms = 0.9 * self.frame_ms + 0.1 * (time.perf_counter() - t0) * 1000 if self.frames else \
            (time.perf_counter() - t0) * 1000
        self.wnd.swap_buffers()          # also dispatches the window's events to the handlers
        self.refiner.swapped()
        self.frames += 1
        self._refine_when_shown()

    def run(self) -> None:
        self.attach()
        try:
            while not self.wnd.is_closing and not self.quit_requested:
                t0 = time.perf_counter()
                self.frame()
                spent = time.perf_counter() - t0
                if not self.busy() and spent < 1 / 60:
                    time.sleep(1 / 60 - spent)
        finally:
            self.release()

    def release(self) -> None:
        """Free every GL object the viewer made (textures, framebuffers, programs, atlas) and imgui."""
        from imgui_bundle import imgui
        self.lod_worker.shutdown()            # a change under way finishes before the textures go
        self.refiner.release()
        self._blitter.release()
        self.rc.release()
        self.obj.release()
        self.mpr.release()
        try:
            self.gui.shutdown()
        finally:
            imgui.destroy_context()


def run_viewer(volume, tf, options: ViewerOptions | None = None) -> int:
    """``mrviewer view``: open the window, run until quit, release everything. Returns 0.

    The caller has checked the display (:func:`~mrviewer.viewer.window.check_display`) and loaded the
    script (:meth:`Script.load`) into ``options``: :func:`mrviewer.cli.commands.cmd_view` does, before
    reading the volume."""
    o = options or ViewerOptions()
    title = f"mrviewer: {Path(volume.source).name if volume.source else 'volume'}"
    wnd = open_window(o.size, title, window_gl_versions(o.backend))
    try:
        viewer = Viewer(wnd, volume, tf, o)
        for note in volume.notes + viewer.obj.report.warnings + ([viewer.mpr.note] if viewer.mpr.note else []):
            print(f"mrviewer: note: {printable(note)}", file=sys.stderr)
        viewer.run()
        if o.script is not None:
            print(f"mrviewer: script: closed after {viewer.frames} frames; GL resources released", flush=True)
    finally:
        wnd.close()
        wnd.destroy()
    return 0
