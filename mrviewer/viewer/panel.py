"""The viewer's side panel (Dear ImGui), one method per section: volume and timing, transfer
function, TF editor, sampling, texture budget, view; a one-line HUD when the panel is hidden.
Also the layout helpers that keep every line inside the panel's width, the measure of it, and
the TF editor's default value range. The :class:`Panel` shows the viewer's state and calls its
actions; it owns only its layout: the Keys section's open request and the width measure."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..modes import SamplingMode
from .controls import KEY_HELP


def imgui_overflow() -> tuple[float, float, float]:
    """In the imgui window being drawn: how far its items so far reach past the right edge of its
    content region (px, <= 0 when every one fits; imgui's own extent of the items laid out, so
    text, rows of buttons and labels count as drawn, before clipping), the widest extent and the
    content width (the window less its padding and scrollbar)."""
    from imgui_bundle import imgui
    win = imgui.internal.get_current_window()
    right, left = float(win.work_rect.max.x), float(win.work_rect.min.x)
    reach = float(win.dc.cursor_max_pos.x)
    return reach - right, reach - left, right - left


def editor_range(hist, vmin: float, vmax: float, tf) -> tuple:
    """Default value range of the TF editor: where the voxels are (0.1 % .. 99.9 %, ignoring a
    padding spike at the minimum such as CT's -3024 outside the field of view), widened to
    the TF's control points inside the volume's range."""
    lo, top = hist.percentile(0.001, skip_min_spike=True), hist.percentile(0.999)
    pts = [v for v in np.asarray(tf.opacity)[:, 0] if vmin < v < vmax]
    lo, top = min([lo] + pts), max([top] + pts)
    lo = max(vmin, lo - 0.02 * (top - lo))
    if top <= lo:
        lo, top = vmin, vmax
    return lo, min(vmax, top)


# Every line of the panel fits its content width (checked in tests/test_viewer.py at 800 px):
# text that can grow (file names, timings, counts, the GL renderer) wraps, rows of buttons flow
# onto a new line when the next one does not fit, and labelled widgets leave room for the label.
# ``panel_fit`` measures it each frame from imgui's own layout (the right-most extent of the
# items drawn against the content region's right edge).
def wrapped(text: str, disabled: bool = False) -> None:
    from imgui_bundle import imgui
    imgui.push_text_wrap_pos(0.0)
    (imgui.text_disabled if disabled else imgui.text)(text)
    imgui.pop_text_wrap_pos()


def flow(width: float) -> None:
    """Put the next item (``width`` px) on the line of the previous one if it fits there."""
    from imgui_bundle import imgui
    right = imgui.internal.get_current_window().work_rect.max.x
    if imgui.get_item_rect_max().x + imgui.get_style().item_spacing.x + width <= right:
        imgui.same_line()


def button_w(label: str) -> float:
    from imgui_bundle import imgui
    return imgui.calc_text_size(label).x + 2 * imgui.get_style().frame_padding.x


def toggle_w(label: str) -> float:
    """A checkbox's or radio button's width: the box, the inner spacing, the label."""
    from imgui_bundle import imgui
    return imgui.get_frame_height() + imgui.get_style().item_inner_spacing.x + imgui.calc_text_size(label).x


def radio_row(options, current, pick) -> None:
    """One radio button per option, flowing onto new lines as the width needs; ``pick(option)`` on a click."""
    from imgui_bundle import imgui
    for k, option in enumerate(options):
        if k:
            flow(toggle_w(option))
        if imgui.radio_button(option, current == option):
            pick(option)


def room_for_label(label: str) -> None:
    """Size the next labelled widget so that it and its label fill the content width."""
    from imgui_bundle import imgui
    imgui.set_next_item_width(-(imgui.calc_text_size(label).x + imgui.get_style().item_inner_spacing.x))


def timing_lines(what: str, info: str) -> None:
    """``refined: ii 890x800 step 0.5`` and, indented below it, ``2086 ms in 25 strip(s)``."""
    head, _, tail = (info or "-").partition(": ")
    wrapped(f"{what}: {head}")
    if tail:
        wrapped(f"  {tail}")


class Panel:
    """The panel of the viewer ``v`` (:class:`~mrviewer.viewer.app.Viewer`), drawn each frame by
    :meth:`draw`: it shows the viewer's state and calls its actions."""

    def __init__(self, v):
        self.v = v
        self.keys_open = None              # open (True) / close (False) the Keys section next frame
        self._fit_frame = None
        self.fit = None                    # this frame's panel layout against its width (see _fit_check)
        self.fit_worst = None              # the frame whose panel reached furthest past its width

    def open_keys(self, on: bool = True) -> None:
        """Open (or close) the Keys section on the next frame."""
        self.keys_open = bool(on)

    def _fit_check(self, section: str) -> None:
        """Note how far the items drawn so far reach past the content region's right edge."""
        over, widest, _ = imgui_overflow()
        fit = self._fit_frame
        fit["widest_px"] = max(fit["widest_px"], widest)
        if over > fit["overflow_px"]:
            fit["overflow_px"] = over
            if over > 0 and fit["section"] is None:
                fit["section"] = section

    def draw(self) -> None:
        from imgui_bundle import imgui
        v = self.v
        W, H = v.wnd.size
        pw = v.panel_width()
        if not pw:
            self._hud()
            return
        imgui.set_next_window_pos(imgui.ImVec2(W - pw, 0), imgui.Cond_.always)
        imgui.set_next_window_size(imgui.ImVec2(pw, H), imgui.Cond_.always)
        flags = (imgui.WindowFlags_.no_move | imgui.WindowFlags_.no_resize | imgui.WindowFlags_.no_collapse
                 | imgui.WindowFlags_.no_saved_settings)
        imgui.begin("mrviewer", None, flags)
        self._fit_frame = {"content_px": imgui_overflow()[2], "widest_px": 0.0,
                           "overflow_px": -float("inf"), "section": None}
        self._volume_and_timing()
        self._fit_check("volume and timing")
        self._transfer_function()
        self._fit_check("Transfer function")
        self._tf_editor()
        self._fit_check("TF editor")
        self._sampling()
        self._fit_check("Sampling")
        v.scene.panel_section()
        self._fit_check("Blend, crop")
        self._texture_budget()
        self._fit_check("Texture budget")
        v.mpr.panel_section(v)
        self._fit_check("MPR slices")
        self._view()
        self._fit_check("View")
        fit = self._fit_frame
        worst = self.fit_worst
        if worst is None or fit["overflow_px"] > worst["overflow_px"]:
            self.fit_worst = dict(fit, frame=v.frames, window=list(v.wnd.size))
        self.fit = fit
        imgui.end()

    def _hud(self) -> None:
        """The panel hidden: one line of frame rate, mode, preset and backend at the top left."""
        from imgui_bundle import imgui
        v = self.v
        imgui.set_next_window_pos(imgui.ImVec2(8, 8))
        imgui.set_next_window_bg_alpha(0.5)
        flags = (imgui.WindowFlags_.no_decoration | imgui.WindowFlags_.always_auto_resize
                 | imgui.WindowFlags_.no_inputs | imgui.WindowFlags_.no_saved_settings)
        imgui.begin("hud", None, flags)
        imgui.text(f"{v.fps:5.1f} fps  {v.frame_ms:5.1f} ms   {v.mode}   {v.tf.name}   "
                   f"{v.rc.backend}   (h: panel)")
        imgui.end()

    def _volume_and_timing(self) -> None:
        from imgui_bundle import imgui
        v = self.v
        vol = v.volume
        nx, ny, nz = vol.shape_xyz
        sx, sy, sz = vol.spacing
        wrapped(f"{Path(vol.source).name if vol.source else 'volume'}")
        wrapped(f"{nx} x {ny} x {nz} {vol.voxels.dtype}, {vol.modality} {vol.unit}".rstrip())
        wrapped(f"spacing {sx:.3f} x {sy:.3f} x {sz:.3f} mm")
        imgui.text(f"{v.fps:5.1f} fps   frame {v.frame_ms:5.1f} ms")
        wrapped(f"backend {v.backend_label()}")
        refine = v.refiner.refine
        if refine is not None:
            frac = refine.row / max(1, refine.size[1])
            imgui.progress_bar(frac, imgui.ImVec2(-1, 0), f"refining {v.mode} {100 * frac:.0f} %")
        else:
            timing_lines("refined", v.refiner.refined_info)
        timing_lines("interactive", v.refiner.lo_info)

    def _transfer_function(self) -> None:
        from imgui_bundle import imgui
        v = self.v
        imgui.separator_text("Transfer function")
        room_for_label("preset")
        if imgui.begin_combo("preset", v.tf.name):
            cur = v.preset_index()
            for i, name in enumerate(v.presets):
                clicked, _ = imgui.selectable(name, i == cur)
                if clicked:
                    v.set_preset(name)
            imgui.end_combo()
        if imgui.button("< prev"):
            v.next_preset(-1)
        flow(button_w("next >"))
        if imgui.button("next >"):
            v.next_preset(1)
        flow(toggle_w("shading (l)"))
        changed, on = imgui.checkbox("shading (l)", v.shading)
        if changed:
            v.set_shading(on)

    def _tf_editor(self) -> None:
        from imgui_bundle import imgui
        v = self.v
        if imgui.collapsing_header("TF editor", imgui.TreeNodeFlags_.default_open):
            e = v.editor
            if imgui.radio_button("opacity points", e.target == "opacity"):
                e.set_target("opacity")
            flow(toggle_w("colour points"))
            if imgui.radio_button("colour points", e.target == "color"):
                e.set_target("color")
            avail = imgui.get_content_region_avail().x
            v.canvas.draw(max(100.0, avail), 130.0)
            room_for_label("range")
            lo, hi = v.canvas.full_range
            changed, a, b = imgui.drag_float_range2("range", v.canvas.lo, v.canvas.hi,
                                                    max(1.0, (hi - lo) / 500), lo, hi, "%.0f", "%.0f")
            if changed and b > a:
                v.canvas.set_range(a, b)
            if e.selected is not None:
                pts = e.points()
                if e.selected < len(pts):
                    if e.target == "opacity":
                        wrapped(f"point {e.selected}: value {pts[e.selected, 0]:.0f}, "
                                f"opacity {pts[e.selected, 1]:.3f}")
                    else:
                        col = list(np.asarray(v.tf.color)[e.selected, 1:4])
                        label = f"value {pts[e.selected, 0]:.0f}"
                        room_for_label(label)
                        changed, col = imgui.color_edit3(label, col)
                        if changed:
                            e.set_color(e.selected, col)
            wrapped("drag: move  click: add", disabled=True)
            wrapped("right-click: remove", disabled=True)

    def _sampling(self) -> None:
        from imgui_bundle import imgui
        v = self.v
        imgui.separator_text("Sampling")
        radio_row(SamplingMode.choices(), v.mode, v.set_mode)
        flow(toggle_w("interaction LOD"))
        changed, lod = imgui.checkbox("interaction LOD", v.interaction_lod)
        if changed:
            v.set_interaction_lod(lod)
        room_for_label("step")
        changed, step = imgui.slider_float("step", v.step, 0.1, 2.0, "%.2f vox")
        if changed:
            v.set_step(step)

    def _texture_budget(self) -> None:
        from imgui_bundle import imgui
        v = self.v
        imgui.separator_text("Texture budget")
        if imgui.button(" - "):
            v.change_budget(0.5)
        budget = f"{v.budget:g} MB"
        flow(imgui.calc_text_size(budget).x)
        imgui.text(budget)
        flow(button_w(" + "))
        if imgui.button(" + "):
            v.change_budget(2.0)
        if v.budget == v.budget_choice.mb:
            imgui.text_wrapped(f"chosen: {v.budget_choice.reason}")
        if v.lod_worker.busy:
            imgui.text_wrapped(f"refining: {v.lod_worker.progress()}")
        report = v.obj.report
        if report is not None and report.lossless:
            imgui.text_wrapped("every visible block at full resolution")
        rp = v.repacker
        if rp.job is not None:
            flow(imgui.calc_text_size("re-packing...").x)
            imgui.text_colored(imgui.ImVec4(1.0, 0.8, 0.2, 1.0), "re-packing...")
        elif rp.last_repack is not None:
            info = v.obj.last_repack
            what = ""
            if info:
                what = (", incremental: " if info.get("incremental") else ", full: ") \
                    + f"{info.get('written', 0)} blocks written and uploaded"
            wrapped(f"re-packed in {rp.last_repack[1] * 1000:.0f} ms{what}", disabled=True)
        r = v.obj.report
        relod = "" if rp.last_relod is None else f", re-chosen on settle in {rp.last_relod * 1000:.0f} ms"
        wrapped(f"LOD {v.obj.lod}{relod}")
        wrapped("  ".join(f"B{i} {c}" for i, c in enumerate(r.counts)))
        wrapped(f"invisible {r.invisible} of {r.n_blocks} blocks ({r.block_size}^3)")
        ax, ay, az = r.atlas_shape
        wrapped(f"reduction {r.reduction:.1f}:1")
        wrapped(f"atlas {r.atlas_mb:.1f} MB ({100 * r.atlas_use:.0f} %), {ax}x{ay}x{az} texels")
        for w in r.warnings:
            wrapped(f"warning: {w}")

    def _view(self) -> None:
        from imgui_bundle import imgui
        v = self.v
        imgui.separator_text("View")
        c = v.camera
        imgui.text(f"azimuth {c.azimuth:.0f}  elevation {c.elevation:.0f}")
        imgui.text(f"zoom {c.zoom:.2f}")
        changed, on = imgui.checkbox("labels (o)", v.orientation.on)
        if changed:
            v.orientation.set(v, on)
        for k, (label, fn) in enumerate((("reset (r)", v.reset_view), ("PNG (s)", v.save_screenshot),
                                         ("window (S)", v.request_window_screenshot), ("quit (q)", v.quit))):
            if k:
                flow(button_w(label))
            if imgui.button(label):
                fn()
        text, t = v.status_line
        if text and time.perf_counter() - t < 6.0:
            wrapped(text)
        if self.keys_open is not None:
            imgui.set_next_item_open(self.keys_open)
            self.keys_open = None
        if imgui.collapsing_header("Keys"):
            for k, what in KEY_HELP:
                wrapped(f"{k}: {what}")
        wrapped(f"GL {v.ctx.version_code // 100}.{v.ctx.version_code % 100 // 10}: "
                f"{v.ctx.info.get('GL_RENDERER', '?')}", disabled=True)
