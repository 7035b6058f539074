"""Scripted input for ``mrviewer view --script FILE``: timed actions (JSON) that drive the viewer
through the same handlers and actions as the window's input, for tests and demos.
:class:`Script` owns the checked actions and its place in them; ``mrviewer view`` loads it once
(:meth:`Script.load`, before reading the volume) and passes it in the viewer's options."""
from __future__ import annotations

import json
import select
import sys
import time
from pathlib import Path

from ..errors import InputError
from .controls import DEG_PER_PX


class Script:
    """Timed actions from a JSON file: a list of one-key objects, run in order, one per frame.

    ``{"preset": "skin"}``, ``{"mode": "nb"}``, ``{"rotate": [daz, del]}`` (degrees, as a left
    drag of that many pixels over several frames), ``{"pan": [dx, dy]}`` (pixels, right drag),
    ``{"zoom": clicks}`` (wheel), ``{"key": "s"}`` (a typed character, or a key name such as
    "PAGE_DOWN", "ESCAPE", "LEFT"), ``{"budget": MB | "up" | "down"}``, ``{"shading": bool}``,
    ``{"step": voxels}``, ``{"interaction_lod": bool}``, ``{"reset": true}``,
    ``{"screenshot": "vol.png"}``, ``{"screenshot_window": "win.png"}`` (GL back buffer; a relative
    path is inside ``--screenshot-dir``, an absolute one as it is),
    ``{"tf_drag": [[v0, a0], [v1, a1]]}`` (press at (value, opacity) in the TF editor, drag,
    release: moves a point or adds one), ``{"tf_add": [v, a]}``, ``{"tf_move": [i, v, a]}``,
    ``{"tf_remove": i}``, ``{"tf_target": "opacity" | "color"}``, ``{"resize": [w, h]}``,
    ``{"keys_help": bool}`` (open or close the panel's Keys section),
    ``{"mpr": bool}`` (show or hide the MPR slices), ``{"mpr_click": [plane, u, v]}`` (a left click at
    fractions (u, v) of that slice's image from its top left, through the mouse handlers: the
    linked cursor), ``{"mpr_scroll": [plane, clicks]}`` (the wheel over that slice),
    ``{"mpr_slice": [plane, index]}``, ``{"mpr_window": [width, level]}``,
    ``{"blend": "mip"}`` (the blend mode), ``{"crop": [[x0, y0, z0], [x1, y1, z1]]}`` (fractions per LPS
    axis, as the panel's sliders; ``{"crop": null}`` resets), ``{"jitter": bool}``,
    ``{"tf_shift_drag": [dx, dy]}`` (a ctrl+left drag of that many pixels in the 3-D view: the TF's
    shift and scale, the LOD chosen again on release),
    ``{"wait": seconds}``, ``{"frames": n}``, ``{"settle": true}`` (until the refined image is
    on screen and no LOD is being built in the background), ``{"refined": seconds}`` (until the LOD
    built in the background is in, at most that long), ``{"pause": "tag"}`` (until the refined image
    of what the GPU holds is on screen, then print ``mrviewer: script: paused TAG ...`` with the
    window id and the viewer's state as JSON on stdout and wait for a line on stdin, at most 120 s: a
    test takes its X screenshot meanwhile), ``{"print": "tag"}`` (the state, without waiting),
    ``{"quit": true}``.
    """

    KEYS = {"preset", "mode", "rotate", "pan", "zoom", "key", "budget", "shading", "step", "interaction_lod",
            "reset", "screenshot", "screenshot_window", "tf_drag", "tf_add", "tf_move", "tf_remove", "tf_target",
            "resize", "keys_help", "mpr", "mpr_click", "mpr_scroll", "mpr_slice", "mpr_window",
            "blend", "crop", "jitter", "tf_shift_drag",
            "wait", "frames", "settle", "refined", "pause", "print", "quit"}

    def __init__(self, actions, source: str = "script"):
        if not isinstance(actions, list):
            raise InputError(f"{source}: a script is a JSON list of actions, "
                             'e.g. [{"preset": "skin"}, {"quit": true}]')
        for k, a in enumerate(actions):
            if not isinstance(a, dict) or len(a) != 1 or next(iter(a)) not in self.KEYS:
                raise InputError(f"{source}: action {k} ({json.dumps(a)[:80]}) is not one of "
                                 f"{{{', '.join(sorted(self.KEYS))}}} as a one-key object")
        self.actions = actions
        self.source = source
        self.done = False
        self._gen = None

    @classmethod
    def load(cls, path) -> "Script":
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise InputError(f"--script {path}: cannot read it ({exc.strerror or exc})") from None
        try:
            actions = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"--script {path}: not JSON ({exc})") from None
        return cls(actions, source=f"--script {path}")

    def step(self, v) -> None:
        """Advance by one frame's worth of actions on ``v`` (the :class:`~mrviewer.viewer.app.Viewer`)."""
        if self.done:
            return
        if self._gen is None:
            self._gen = self._run(v)
        try:
            next(self._gen)
        except StopIteration:
            self.done = True

    def _run(self, v):
        for action in self.actions:
            (name, arg), = action.items()
            yield from getattr(self, "_do_" + name)(v, arg)
            yield

    # each action is a generator: it yields once per frame it spans
    def _do_preset(self, v, arg):
        v.set_preset(str(arg))
        yield from ()

    def _do_mode(self, v, arg):
        v.set_mode(str(arg))
        yield from ()

    def _drag(self, v, button, dx_total, dy_total, steps=6):
        x0, y0 = v.area_center_logical()
        v.on_mouse_position_event(x0, y0, 0, 0)
        v.on_mouse_press_event(x0, y0, button)
        yield
        x, y = float(x0), float(y0)
        for k in range(steps):
            dx, dy = dx_total / steps, dy_total / steps
            x, y = x + dx, y + dy
            v.on_mouse_drag_event(int(round(x)), int(round(y)), dx, dy)
            yield
        v.on_mouse_release_event(int(round(x)), int(round(y)), button)

    def _do_blend(self, v, arg):
        v.scene.set_blend(str(arg))
        yield from ()

    def _do_crop(self, v, arg):
        if arg is None:
            v.scene.reset_crop()
        else:
            lo, hi = arg
            v.scene.set_crop([float(x) for x in lo], [float(x) for x in hi])
        yield from ()

    def _do_jitter(self, v, arg):
        v.scene.set_jitter(bool(arg))
        yield from ()

    def _do_tf_shift_drag(self, v, arg, steps=6):
        dx, dy = (float(a) for a in arg)
        v.scene.begin_tf_drag()
        for _ in range(steps):
            v.scene.drag_tf(dx / steps, dy / steps)
            yield
        v.scene.end_tf_drag()

    def _do_rotate(self, v, arg):
        daz, delev = (float(a) for a in arg)
        yield from self._drag(v, v.wnd.mouse.left, -daz / DEG_PER_PX, delev / DEG_PER_PX)

    def _do_pan(self, v, arg):
        dx, dy = (float(a) for a in arg)
        yield from self._drag(v, v.wnd.mouse.right, dx, dy)

    def _do_zoom(self, v, arg):
        v.on_mouse_scroll_event(0.0, float(arg))
        yield from ()

    def _do_key(self, v, arg):
        name = str(arg)
        if len(name) == 1:
            v.on_unicode_char_entered(name)
        else:
            key = getattr(v.wnd.keys, name.upper(), None)
            if key is None:
                raise InputError(f"{self.source}: unknown key name '{name}'")
            v.on_key_event(key, v.wnd.keys.ACTION_PRESS, v.wnd.modifiers)
            v.on_key_event(key, v.wnd.keys.ACTION_RELEASE, v.wnd.modifiers)
        yield from ()

    def _do_budget(self, v, arg):
        if arg == "up":
            v.change_budget(2.0)
        elif arg == "down":
            v.change_budget(0.5)
        else:
            v.set_budget(float(arg))
        yield from ()

    def _do_shading(self, v, arg):
        v.set_shading(bool(arg))
        yield from ()

    def _do_step(self, v, arg):
        v.set_step(float(arg))
        yield from ()

    def _do_interaction_lod(self, v, arg):
        v.set_interaction_lod(bool(arg))
        yield from ()

    def _do_reset(self, v, arg):
        v.reset_view()
        yield from ()

    def _do_screenshot(self, v, arg):
        while not v.settled():
            yield
        v.save_screenshot(arg)

    def _do_screenshot_window(self, v, arg):
        v.request_window_screenshot(arg)
        yield
        yield

    def _do_tf_target(self, v, arg):
        v.editor.set_target("color" if str(arg).startswith("colo") else "opacity")
        yield from ()

    def _do_tf_drag(self, v, arg):
        (v0, a0), (v1, a1) = arg
        tv, ta = v.canvas_tolerances()
        v.editor.press(float(v0), float(a0), "left", tv, ta)
        yield
        for k in range(1, 5):
            t = k / 4
            v.editor.drag(v0 + t * (v1 - v0), a0 + t * (a1 - a0))
            yield
        v.editor.release()

    def _do_tf_add(self, v, arg):
        v.editor.add_point(float(arg[0]), float(arg[1]))
        yield from ()

    def _do_tf_move(self, v, arg):
        v.editor.move_point(int(arg[0]), float(arg[1]), float(arg[2]))
        yield from ()

    def _do_tf_remove(self, v, arg):
        v.editor.remove_point(int(arg))
        yield from ()

    def _do_resize(self, v, arg):
        v.wnd.size = (int(arg[0]), int(arg[1]))
        for _ in range(3):
            yield

    def _do_keys_help(self, v, arg):
        v.show_key_help(bool(arg))
        yield
        yield

    def _do_mpr(self, v, arg):
        v.set_mpr(bool(arg))
        yield
        yield

    def _mpr_point(self, v, plane, u, w):
        """Wait for the panes' layout, move the mouse to (u, w) of ``plane``'s image (one frame, so
        that imgui sees the mouse off its windows) and give that window point."""
        plane = str(plane)
        if plane not in ("axial", "coronal", "sagittal"):
            raise InputError(f"{self.source}: unknown MPR plane '{plane}'; use axial, coronal or sagittal")
        while plane not in v.mpr.panes:
            yield
        x, y = v.mpr.image_point(plane, float(u), float(w))
        v.on_mouse_position_event(x, y, 0, 0)
        yield
        return x, y

    def _do_mpr_click(self, v, arg):
        x, y = yield from self._mpr_point(v, arg[0], arg[1], arg[2])
        v.on_mouse_press_event(x, y, v.wnd.mouse.left)
        yield
        v.on_mouse_release_event(x, y, v.wnd.mouse.left)

    def _do_mpr_scroll(self, v, arg):
        yield from self._mpr_point(v, arg[0], 0.5, 0.5)
        v.on_mouse_scroll_event(0.0, float(arg[1]))

    def _do_mpr_slice(self, v, arg):
        v.mpr.set_index(str(arg[0]), int(arg[1]))
        yield from ()

    def _do_mpr_window(self, v, arg):
        from ..windowing import Window
        v.mpr.set_window(Window(float(arg[1]), float(arg[0])))
        yield from ()

    def _do_wait(self, v, arg):
        t_end = time.perf_counter() + float(arg)
        while time.perf_counter() < t_end:
            yield

    def _do_frames(self, v, arg):
        for _ in range(int(arg)):
            yield

    def _do_refined(self, v, arg):
        v.apply_background(v.lod_worker.wait(timeout=float(arg) if arg not in (True, None) else 120.0))
        v.touch_clock()
        yield

    def _do_settle(self, v, arg):
        while not v.settled():
            yield

    def _do_pause(self, v, arg):
        while not v.shown():              # the picture on screen now: a background LOD may still come
            yield
        v.sync_display()
        print(f"mrviewer: script: paused {arg} window=0x{v.window_id():x} state={json.dumps(v.state())}", flush=True)
        try:
            ready, _, _ = select.select([sys.stdin], [], [], 120.0)
            if ready:
                sys.stdin.readline()
        except (OSError, ValueError):
            time.sleep(1.0)   # no usable stdin: give an observer a second
        v.touch_clock()

    def _do_print(self, v, arg):
        print(f"mrviewer: script: state {arg} {json.dumps(v.state())}", flush=True)
        yield from ()

    def _do_quit(self, v, arg):
        if arg:
            v.quit()
        yield from ()

