"""The desktop viewer, ``mrviewer view [PATH]``: a moderngl-window window with an imgui panel.

The volume is drawn by the same :class:`~mrviewer.raycast.RayCaster` as the snapshots
(:meth:`RayCaster.draw` into the viewer's own colour targets, then one textured pass into the
window), next to a fixed panel on the right (Dear ImGui through imgui-bundle and
``moderngl_window.integrations.imgui_bundle``). Either backend draws: ``--backend auto`` (the
default) is :func:`mrviewer.raycast.choose_backend`'s pick on the window's GL, the GLSL 4.3
compute shader (cast into an image, then copied into the target) on a GPU, the GLSL 3.3 fragment
pass on llvmpipe or GL < 4.3; the window asks for GL 4.3 where compute may run, else 3.3, and
the panel says which backend runs.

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
upload) is incremental (``MultiResolutionObject(incremental=True)``, :func:`mrviewer.packing.repack`):
only the blocks whose visibility or level changed are packed and written into the atlas
texture; a full re-pack when the atlas's free cells do not suffice. It runs synchronously on
the main thread, after one frame that shows "re-packing...".
While a TF point is dragged, the atlas is re-packed on every move when the last re-pack took
less than ``FAST_REPACK_S``; otherwise only the TF table is uploaded until the mouse is
released (:meth:`MultiResolutionObject.preview_transfer_function`).

Every input goes through the handlers the window calls (``on_mouse_press_event``, ...,
``on_unicode_char_entered``) or the actions they call (``set_preset``, ``set_mode``, ...). The
``--script FILE`` option (JSON list of actions, see :class:`Script`) drives the same handlers,
for tests and demos.
"""
from __future__ import annotations

import collections
import json
import math
import os
import select
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from .errors import GLUnavailableError, InputError, printable

NO_DISPLAY = ("no display: `mrviewer view` opens a window and needs a desktop session (DISPLAY and "
              "WAYLAND_DISPLAY are unset); render images headless with `mrviewer snapshot [PATH] -o OUT.png`")

DEG_PER_PX = 0.4          # orbit speed
ZOOM_PER_CLICK = 1.12     # wheel
BUDGET_MIN_MB, BUDGET_MAX_MB = 0.25, 4096.0
FAST_REPACK_S = 0.06      # re-pack on every TF drag move when the last re-pack was faster than this
MODES = ("nb", "ii", "full")

KEY_HELP = [
    ("left drag", "rotate (orbit about the volume centre)"),
    ("right/middle drag, shift+left", "pan"),
    ("wheel", "zoom"),
    ("arrows", "rotate by 5 degrees"),
    ("1 / 2 / 3, m", "mode nb / ii / full, cycle"),
    ("p / P, PgDn / PgUp", "next / previous preset"),
    ("+ / -", "texture budget x2 / /2 (re-pack)"),
    ("l", "shading on/off"),
    ("i", "interaction LOD on/off"),
    ("r", "reset view"),
    ("s / S", "save the volume / the whole window as PNG"),
    ("h", "hide/show the panel"),
    ("q, Esc", "quit"),
]


def check_display() -> None:
    """Raise InputError (one line, exit 2) when there is no display to open a window on."""
    if sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")) and not os.environ.get("DISPLAY") \
            and not os.environ.get("WAYLAND_DISPLAY"):
        raise InputError(NO_DISPLAY)


def window_gl_versions(backend: str = "auto") -> tuple:
    """The GL versions to ask the window for, in order: 4.3 where the backend may be compute
    (``auto`` falls back to 3.3, ``compute`` needs 4.3), 3.3 for ``fragment``."""
    return {"auto": ((4, 3), (3, 3)), "compute": ((4, 3),), "fragment": ((3, 3),)}[backend]


def open_window(size, title: str, gl_versions=((3, 3),)):
    """A moderngl-window (pyglet) window with a core context of the first of ``gl_versions``
    that can be made, made current."""
    where = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or "the default display"
    errors = []
    try:
        import moderngl_window as mglw
        cls = mglw.get_local_window_cls("pyglet")
    except Exception as exc:  # pragma: no cover - a dependency
        raise GLUnavailableError(f"cannot load moderngl-window's pyglet window ({type(exc).__name__}: {exc})") from None
    for version in gl_versions:
        try:
            wnd = cls(title=title, size=tuple(int(v) for v in size), gl_version=tuple(version), vsync=False,
                      resizable=True, aspect_ratio=None, samples=0, cursor=True)
        except Exception as exc:  # no X server, no GLX, no GL of this version...
            errors.append(f"{version[0]}.{version[1]}: {type(exc).__name__}: "
                          f"{str(exc).splitlines()[0] if str(exc) else 'no detail'}")
            continue
        mglw.activate_context(window=wnd)
        return wnd
    asked = " or ".join(f"{a}.{b}" for a, b in gl_versions)
    raise GLUnavailableError(f"cannot open an OpenGL {asked} window on {where} ({'; '.join(errors)}); "
                             "render images headless with `mrviewer snapshot [PATH] -o OUT.png`")


# ---------------------------------------------------------------------------------------------
# scripted input
# ---------------------------------------------------------------------------------------------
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
    ``{"wait": seconds}``, ``{"frames": n}``, ``{"settle": true}`` (until the refined image is
    on screen), ``{"pause": "tag"}`` (settle, then print ``mrviewer: script: paused TAG ...``
    with the window id and the viewer's state as JSON on stdout and wait for a line on stdin,
    at most 120 s: a test takes its X screenshot meanwhile), ``{"print": "tag"}`` (the state,
    without waiting), ``{"quit": true}``.
    """

    KEYS = {"preset", "mode", "rotate", "pan", "zoom", "key", "budget", "shading", "step", "interaction_lod",
            "reset", "screenshot", "screenshot_window", "tf_drag", "tf_add", "tf_move", "tf_remove", "tf_target",
            "resize", "keys_help", "wait", "frames", "settle", "pause", "print", "quit"}

    def __init__(self, actions, source: str = "script"):
        if not isinstance(actions, list):
            raise InputError(f"{source}: a script is a JSON list of actions, e.g. [{{\"preset\": \"skin\"}}, {{\"quit\": true}}]")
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

    def step(self, v: "Viewer") -> None:
        """Advance by one frame's worth of actions."""
        if self.done:
            return
        if self._gen is None:
            self._gen = self._run(v)
        try:
            next(self._gen)
        except StopIteration:
            self.done = True

    def _run(self, v: "Viewer"):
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
        v.interaction_lod = bool(arg)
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
        v.editor.target = "color" if str(arg).startswith("colo") else "opacity"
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

    def _do_wait(self, v, arg):
        t_end = time.perf_counter() + float(arg)
        while time.perf_counter() < t_end:
            yield

    def _do_frames(self, v, arg):
        for _ in range(int(arg)):
            yield

    def _do_settle(self, v, arg):
        while not v.settled():
            yield

    def _do_pause(self, v, arg):
        while not v.settled():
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


# ---------------------------------------------------------------------------------------------
# the viewer
# ---------------------------------------------------------------------------------------------
_BLIT_VS = """
#version 330 core
out vec2 v_uv;
void main() {
    vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
    v_uv = p;
    gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}
"""
_BLIT_FS = """
#version 330 core
uniform sampler2D u_image;
in vec2 v_uv;
out vec4 frag_color;
void main() { frag_color = vec4(texture(u_image, v_uv).rgb, 1.0); }
"""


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


def _gui_renderer(wnd):
    """moderngl-window's imgui-bundle renderer, fed through imgui's input queue.

    The stock integration writes ``io.mouse_down`` directly, so a press and a release that
    arrive in the same frame (a quick click, xdotool) are lost; ``add_mouse_*_event`` queue them.
    """
    from moderngl_window.integrations.imgui_bundle import ModernglWindowRenderer

    class Renderer(ModernglWindowRenderer):
        _buttons = {1: 0, 2: 1, 3: 2}      # moderngl-window left/right/middle -> imgui 0/1/2

        def mouse_position_event(self, x, y, dx, dy):
            self.io.add_mouse_pos_event(*map(float, self._mouse_pos_viewport(x, y)))

        def mouse_drag_event(self, x, y, dx, dy):
            self.io.add_mouse_pos_event(*map(float, self._mouse_pos_viewport(x, y)))

        def mouse_press_event(self, x, y, button):
            self.io.add_mouse_pos_event(*map(float, self._mouse_pos_viewport(x, y)))
            if button in self._buttons:
                self.io.add_mouse_button_event(self._buttons[button], True)

        def mouse_release_event(self, x, y, button):
            self.io.add_mouse_pos_event(*map(float, self._mouse_pos_viewport(x, y)))
            if button in self._buttons:
                self.io.add_mouse_button_event(self._buttons[button], False)

        def mouse_scroll_event(self, x_offset, y_offset):
            self.io.add_mouse_wheel_event(float(x_offset), float(y_offset))

    return Renderer(wnd)


class _Target:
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


class Viewer:
    """State, input handlers, actions and the frame loop of ``mrviewer view``."""

    def __init__(self, wnd, volume, tf, *, mode="ii", budget_mb=32.0, block_size=16, use_cache=True,
                 step=0.5, shading=True, background=(0.10, 0.10, 0.12, 1.0), camera=None,
                 interaction_lod=True, screenshot_dir=".", script: Script | None = None, backend="auto",
                 lod: str | None = None):
        """``backend``: the ray caster's, ``"auto"`` (:func:`mrviewer.raycast.choose_backend`: compute
        on a GPU with GL 4.3, fragment on llvmpipe or GL < 4.3), ``"fragment"`` or ``"compute"``.
        ``lod``: the LOD strategy (:mod:`mrviewer.lod.strategy`), default ``view``: the levels are
        chosen for the camera, and chosen again (an incremental re-pack) each time the view settles."""
        import moderngl
        from imgui_bundle import imgui
        from .camera import Camera
        from .objects import MultiResolutionObject
        from .raycast import RayCaster, choose_backend
        from .tf_editor import Histogram, TFCanvas, TFEditModel
        from .transfer import list_presets

        if mode not in MODES:
            raise InputError(f"unknown mode '{mode}'; use nb, ii or full")
        self.wnd = wnd
        self.ctx = wnd.ctx
        try:
            self.backend = choose_backend(self.ctx, backend)
        except ValueError as exc:
            raise InputError(f"--backend {backend}: {exc}") from None
        self.volume = volume
        self.script = script
        self.screenshot_dir = Path(screenshot_dir)
        self.mode = mode
        self.step = float(step)
        self.shading = bool(shading)
        self.background = tuple(float(c) for c in background)
        self.interaction_lod = bool(interaction_lod)
        self.settle_s = 0.2
        self.strip_s = 0.05
        self.lo_scale = 0.5
        self.show_panel = True
        self.home = camera or Camera()
        self.camera = Camera(self.home.azimuth, self.home.elevation, self.home.zoom, tuple(self.home.pan))
        self.quit_requested = False

        wnd.exit_key = None                       # Esc goes through on_key_event (clean exit)
        imgui.create_context()
        imgui.get_io().set_ini_filename("")
        self.gui = _gui_renderer(wnd)
        self.io = imgui.get_io()

        self.budget = float(budget_mb)
        self.tf = tf
        t0 = time.perf_counter()
        self.obj = MultiResolutionObject(self.ctx, volume, tf, replace(self.camera), budget_mb=self.budget,
                                         block_size=block_size, use_cache=use_cache, incremental=True,
                                         lod=lod or "view", lod_size=self.area_px())
        self._lod_key = self._view_key()   # the view the levels were chosen for
        self.last_relod = None             # seconds of the last re-LOD + re-pack + upload on a settled view
        self.prep_seconds = time.perf_counter() - t0
        self._packed = (tf, self.budget)
        self.rc = RayCaster(self.ctx, backend=self.backend)
        self._blit_prog = self.ctx.program(vertex_shader=_BLIT_VS, fragment_shader=_BLIT_FS)
        self._blit_vao = self.ctx.vertex_array(self._blit_prog, [])
        self._moderngl = moderngl

        self.presets = [name for name, _, _ in list_presets()]
        self._tf_cache = {}
        self.hist = Histogram(volume.voxels, self.obj.vmin, self.obj.vmax)
        self.editor = TFEditModel(tf, on_change=self._on_tf_edit)
        self.canvas = TFCanvas(self.editor, self.hist, self._display_range(tf))

        # render state
        self.tf_version = 0
        self.pack_version = 0
        self._lo = None
        self._hi = [None, None]            # [shown, work]
        self._shown = None                 # the _Target on screen
        self._shown_key = None
        self._refine = None
        self._swaps_since_shown = 0
        self._lo_seconds = float("nan")
        self._lo_info = ""
        self._refined_info = ""
        self._refine_rate = None           # seconds per pixel of the last refine strips
        # input state
        self._drag = None                  # (button, pan?) while a drag that began in the render area goes on
        self._last_input = -1e9
        self._job = None
        self._job_announced = False
        self.last_repack = None            # (what, seconds)
        self._window_shot = None
        self._status = ("", 0.0)
        self._keys_open = None             # open (True) / close (False) the panel's Keys section next frame
        self._fit_frame = None
        self.panel_fit = None              # this frame's panel layout against its width (see _fit_check)
        self.panel_fit_worst = None        # the frame whose panel reached furthest past its width
        # timing
        self.frames = 0
        self._t_last = time.perf_counter()
        self._fps = 0.0
        self._frame_ms = 0.0
        self._frame_times = collections.deque()

    # -- geometry -------------------------------------------------------------------------------
    def panel_width(self) -> int:
        """Panel width in window (logical) pixels, 0 when hidden."""
        if not self.show_panel:
            return 0
        return int(min(390, max(250, 0.36 * self.wnd.width)))

    def area_logical(self):
        return max(1, self.wnd.width - self.panel_width()), max(1, self.wnd.height)

    def area_center_logical(self):
        w, h = self.area_logical()
        return w // 2, h // 2

    def area_px(self):
        """The render area in framebuffer pixels (HiDPI: buffer size, not window size)."""
        bw, bh = self.wnd.buffer_size
        pw = int(round(self.panel_width() * self.wnd.pixel_ratio))
        return max(1, bw - pw), max(1, bh)

    def window_id(self) -> int:
        try:
            return int(self.wnd._window._window)     # pyglet on X11: the X window id
        except Exception:
            return 0

    # -- transfer functions ------------------------------------------------------------------------
    def _load_tf(self, name: str):
        from .transfer import load_preset
        if name not in self._tf_cache:
            self._tf_cache[name] = load_preset(name)
        return self._tf_cache[name]

    def _display_range(self, tf):
        """Default value range of the TF editor: where the voxels are (0.1 % .. 99.9 %, ignoring a
        padding spike at the minimum such as CT's -3024 outside the field of view), widened to
        the TF's control points inside the volume's range."""
        vmin, vmax = self.obj.vmin, self.obj.vmax
        lo, top = self.hist.percentile(0.001, skip_min_spike=True), self.hist.percentile(0.999)
        pts = [v for v in np.asarray(tf.opacity)[:, 0] if vmin < v < vmax]
        lo, top = min([lo] + pts), max([top] + pts)
        lo = max(vmin, lo - 0.02 * (top - lo))
        if top <= lo:
            lo, top = vmin, vmax
        return lo, min(vmax, top)

    def preset_index(self) -> int:
        base = self.tf.name[:-len(" (edited)")] if self.tf.name.endswith(" (edited)") else self.tf.name
        return self.presets.index(base) if base in self.presets else -1

    # -- actions (keys, panel and script call these) -------------------------------------------
    def set_preset(self, name: str) -> None:
        tf = self._load_tf(name)
        self.editor.reset(tf)
        self.canvas.lo, self.canvas.hi = self._display_range(tf)
        self.apply_tf(tf, final=True)
        self.status(f"preset {tf.name}")

    def next_preset(self, d: int = 1) -> None:
        i = self.preset_index()
        self.set_preset(self.presets[(i + d) % len(self.presets)] if i >= 0 else self.presets[0])

    def set_mode(self, mode: str) -> None:
        if mode not in MODES:
            raise InputError(f"unknown mode '{mode}'; use nb, ii or full")
        self.mode = mode
        self.status(f"mode {mode}")

    def cycle_mode(self) -> None:
        self.set_mode(MODES[(MODES.index(self.mode) + 1) % len(MODES)])

    def set_budget(self, mb: float) -> None:
        mb = float(min(max(mb, BUDGET_MIN_MB), BUDGET_MAX_MB))
        if mb != self.budget:
            self.budget = mb
            self._schedule_repack(f"budget {mb:g} MB")

    def change_budget(self, factor: float) -> None:
        self.set_budget(self.budget * factor)

    def set_shading(self, on: bool) -> None:
        self.shading = bool(on)
        self.status("shading " + ("on" if on else "off"))

    def set_step(self, step: float) -> None:
        self.step = float(min(max(step, 0.05), 8.0))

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
        self._status = (text, time.perf_counter())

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
            self.editor.tf = tf
        if final:
            self._schedule_repack("transfer function")
            return
        self.touch()
        if self.last_repack is not None and self.last_repack[1] < FAST_REPACK_S:
            self._repack_now("transfer function (drag)")
        else:
            self.obj.preview_transfer_function(tf)
            self.tf_version += 1

    def _schedule_repack(self, what: str) -> None:
        self._job = what
        self._job_announced = False

    def _repack_now(self, what: str) -> None:
        tf, budget = self.tf, self.budget
        t0 = time.perf_counter()
        if self._packed[0] is not tf:
            self.obj.budget_mb = budget
            self.obj.set_transfer_function(tf)
        elif self._packed[1] != budget:
            self.obj.set_budget(budget)
        self._packed = (tf, budget)
        dt = time.perf_counter() - t0
        self.last_repack = (what, dt)
        self.pack_version += 1
        self.tf_version += 1

    def _run_job(self) -> None:
        if self._job is None:
            return
        if not self._job_announced:      # this frame shows "re-packing..."; the next one does it
            self._job_announced = True
            return
        what, self._job = self._job, None
        self._repack_now(what)
        self.status(f"re-packed ({what}) in {self.last_repack[1] * 1000:.0f} ms")

    # -- input handlers (the window's callbacks; the script calls them too) ----------------------
    def _over_gui(self, x, y) -> bool:
        return x >= self.area_logical()[0] or self.io.want_capture_mouse

    def on_mouse_position_event(self, x, y, dx, dy):
        self.gui.mouse_position_event(x, y, dx, dy)

    def on_mouse_press_event(self, x, y, button):
        self.gui.mouse_press_event(x, y, button)
        if self._over_gui(x, y):
            return
        pan = button in (self.wnd.mouse.right, self.wnd.mouse.middle) or bool(self.wnd.modifiers.shift)
        self._drag = (button, pan)
        self.touch()

    def on_mouse_drag_event(self, x, y, dx, dy):
        self.gui.mouse_drag_event(x, y, dx, dy)
        if self._drag is None:
            return
        if self._drag[1]:
            self.pan_px(dx, dy)
        else:
            self.orbit(dx, dy)

    def on_mouse_release_event(self, x, y, button):
        self.gui.mouse_release_event(x, y, button)
        if self._drag is not None and self._drag[0] == button:
            self._drag = None
            self.touch()

    def on_mouse_scroll_event(self, x_offset, y_offset):
        self.gui.mouse_scroll_event(x_offset, y_offset)
        if self.io.want_capture_mouse:
            return
        self.zoom_by(y_offset)

    def on_key_event(self, key, action, modifiers):
        self.gui.key_event(key, action, modifiers)
        if action != self.wnd.keys.ACTION_PRESS or self.io.want_text_input:
            return
        k = self.wnd.keys
        if key == k.ESCAPE:
            self.quit()
        elif key == k.PAGE_DOWN:
            self.next_preset(1)
        elif key == k.PAGE_UP:
            self.next_preset(-1)
        elif key in (k.LEFT, k.RIGHT, k.UP, k.DOWN):
            d = 5.0 / DEG_PER_PX
            self.orbit(*{k.LEFT: (d, 0), k.RIGHT: (-d, 0), k.UP: (0, d), k.DOWN: (0, -d)}[key])

    def on_unicode_char_entered(self, char):
        self.gui.unicode_char_entered(char)
        if self.io.want_text_input:
            return
        actions = {
            "1": lambda: self.set_mode("nb"), "2": lambda: self.set_mode("ii"), "3": lambda: self.set_mode("full"),
            "m": self.cycle_mode, "p": lambda: self.next_preset(1), "P": lambda: self.next_preset(-1),
            "+": lambda: self.change_budget(2.0), "=": lambda: self.change_budget(2.0),
            "-": lambda: self.change_budget(0.5), "_": lambda: self.change_budget(0.5),
            "l": lambda: self.set_shading(not self.shading), "r": self.reset_view,
            "i": self._toggle_lod, "s": lambda: self.save_screenshot(),
            "S": lambda: self.request_window_screenshot(), "h": self._toggle_panel, "q": self.quit,
        }
        fn = actions.get(char)
        if fn is not None:
            fn()

    def _toggle_lod(self):
        self.interaction_lod = not self.interaction_lod
        self.status("interaction LOD " + ("on" if self.interaction_lod else "off"))

    def show_key_help(self, on: bool = True) -> None:
        """Open (or close) the panel's Keys section on the next frame."""
        self._keys_open = bool(on)

    def _toggle_panel(self):
        self.show_panel = not self.show_panel

    def on_resize(self, width, height):
        self.gui.resize(width, height)

    def on_close(self):
        self.quit_requested = True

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
        from .raycast import RenderSettings
        if lo:
            mode = "full" if self.mode == "full" else "nb"
            return RenderSettings(mode=mode, step=self.step * 2.0, shading=self.shading, background=self.background)
        return RenderSettings(mode=self.mode, step=self.step, shading=self.shading, background=self.background)

    def _keys(self):
        aw, ah = self.area_px()
        c = self.camera
        common = (c.azimuth, c.elevation, c.zoom, tuple(c.pan), aw, ah, self.shading, self.background,
                  self.tf_version, self.pack_version)
        return common + ("lo",), common + (self.mode, self.step)

    def interacting(self) -> bool:
        return (self._drag is not None or self.editor.dragging
                or time.perf_counter() - self._last_input < self.settle_s)

    def settled(self) -> bool:
        """The refined image of the current state is on screen and nothing is pending."""
        return (self._job is None and not self.interacting() and self._shown_key == self._keys()[1]
                and self._swaps_since_shown >= 2)

    def _target(self, current, size):
        if current is not None and current.size == tuple(size):
            return current
        if current is not None:
            current.release()
        return _Target(self.ctx, size)

    def _render_lo(self, key):
        aw, ah = self.area_px()
        lw, lh = max(1, int(round(aw * self.lo_scale))), max(1, int(round(ah * self.lo_scale)))
        self._lo = self._target(self._lo, (lw, lh))
        s = self._settings(lo=True)
        self.rc.draw(self.obj, self.camera, (lw, lh), self._lo.fbo, s)
        t = self.rc.last_seconds
        self._lo_seconds = t
        self._lo_info = f"{s.mode} {lw}x{lh} step {s.step:g}: {t * 1000:.0f} ms"
        # keep interactive frames near 60 ms: adapt the resolution scale (0.15 .. 0.5)
        if t > 0.09:
            self.lo_scale = max(0.15, self.lo_scale * max(0.6, math.sqrt(0.06 / t)))
        elif t < 0.03:
            self.lo_scale = min(0.5, self.lo_scale * 1.15)
        self._shown, self._shown_key = self._lo, key
        self._swaps_since_shown = 0

    def _refine_strip(self, key):
        aw, ah = self.area_px()
        r = self._refine
        if r is None or r.key != key:
            self._hi[1] = self._target(self._hi[1], (aw, ah))
            r = self._refine = _Refine(key, (aw, ah))
        s = self._settings(lo=False)
        if self.interaction_lod:       # strips of about strip_s seconds, from the last strips' speed
            rows = 16 if self._refine_rate is None else int(self.strip_s / max(self._refine_rate * aw, 1e-12))
            rows = int(min(max(rows, 1), ah - r.row))
        else:
            rows = ah - r.row
        self.rc.draw(self.obj, self.camera, (aw, ah), self._hi[1].fbo, s, scissor=(0, r.row, aw, rows))
        t = self.rc.last_seconds
        self._refine_rate = t / max(1, rows * aw)
        r.row += rows
        r.seconds += t
        r.strips += 1
        if r.row >= ah:
            self._hi[0], self._hi[1] = self._hi[1], self._hi[0]
            self._shown, self._shown_key = self._hi[0], key
            self._swaps_since_shown = 0
            self._refined_info = f"{s.mode} {aw}x{ah} step {s.step:g}: {r.seconds * 1000:.0f} ms in {r.strips} strip(s)"
            self._refine = None

    def _view_key(self):
        c = self.camera
        return (c.azimuth, c.elevation, c.zoom, tuple(c.pan), tuple(self.area_px()))

    def _relod_if_view_moved(self) -> bool:
        """On a settled view that differs from the one the ``view`` LOD was chosen for: choose the
        levels for this view and re-pack incrementally (only changed blocks are uploaded)."""
        if self.obj.lod != "view" or self.interacting() or self._view_key() == self._lod_key:
            return False
        t0 = time.perf_counter()
        self.obj.set_view(replace(self.camera), self.area_px())
        self.last_relod = time.perf_counter() - t0
        self._lod_key = self._view_key()
        self.pack_version += 1
        return True

    def _update_volume(self) -> None:
        if self._relod_if_view_moved():
            self.status(f"LOD chosen for this view in {self.last_relod * 1000:.0f} ms")
        lo_key, hi_key = self._keys()
        if self._shown_key == hi_key:
            return
        if self.interaction_lod:
            refining_this = self._refine is not None and self._refine.key == hi_key
            if self._shown_key != lo_key and not refining_this:
                self._render_lo(lo_key)
                return
            if self.interacting():
                return
        self._refine_strip(hi_key)

    def _blit(self) -> None:
        if self._shown is None:
            return
        aw, ah = self.area_px()
        self.wnd.use()
        self.ctx.disable(self._moderngl.BLEND)
        self.ctx.viewport = (0, 0, aw, ah)
        self._shown.tex.use(location=0)
        self._blit_prog["u_image"].value = 0
        self._blit_vao.render(mode=self._moderngl.TRIANGLES, vertices=3)
        bw, bh = self.wnd.buffer_size
        self.ctx.viewport = (0, 0, bw, bh)

    # -- screenshots -------------------------------------------------------------------------
    def _default_path(self, what: str) -> Path:
        stem = Path(self.volume.source or "volume").name.split(".")[0] or "volume"
        return self.screenshot_dir / f"mrviewer-{stem}-{what}-{time.strftime('%Y%m%d-%H%M%S')}.png"

    def screenshot_path(self, path=None, what: str = "volume") -> Path:
        """Where a screenshot goes: a relative ``path`` inside ``--screenshot-dir`` (its sub-folders
        made), an absolute one as it is, none a timestamped name in ``--screenshot-dir``."""
        if not path:
            return self._default_path(what)
        path = Path(path).expanduser()
        if path.is_absolute():
            return path
        path = self.screenshot_dir / path
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def save_screenshot(self, path=None) -> Path:
        """The volume at refined quality (the cached image when current, else rendered now) as PNG
        (``path``: see :meth:`screenshot_path`)."""
        from .images import write_image
        path = self.screenshot_path(path, "volume")
        lo_key, hi_key = self._keys()
        aw, ah = self.area_px()
        if self._shown_key == hi_key:
            raw = np.frombuffer(self._shown.tex.read(), dtype=np.uint8).reshape(ah, aw, 4)
            img = raw[::-1].astype(np.float32) / 255.0
            img[..., 3] = 1.0
        else:
            img = self.rc.render(self.obj, self.camera, (aw, ah), self._settings(lo=False))
        write_image(path, img)
        self.status(f"wrote {path}")
        print(f"mrviewer: wrote {path}", flush=True)
        return path

    def request_window_screenshot(self, path=None) -> None:
        """The whole window (volume and panel) from the GL back buffer, at the end of this frame
        (``path``: see :meth:`screenshot_path`)."""
        self._window_shot = self.screenshot_path(path, "window")

    def _take_window_screenshot(self) -> None:
        from .images import write_image
        path, self._window_shot = self._window_shot, None
        bw, bh = self.wnd.buffer_size
        raw = np.frombuffer(self.wnd.fbo.read(viewport=(0, 0, bw, bh), components=3), dtype=np.uint8)
        img = raw.reshape(bh, bw, 3)[::-1].astype(np.float32) / 255.0
        write_image(path, img)
        self.status(f"wrote {path}")
        print(f"mrviewer: wrote {path}", flush=True)

    def sync_display(self) -> None:
        """glFinish and XSync: what was swapped is on the X server."""
        self.ctx.finish()
        try:
            from pyglet.libs.x11 import xlib
            xlib.XSync(self.wnd._window._x_display, False)
        except Exception:
            pass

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
            "last_repack_s": None if self.last_repack is None else self.last_repack[1],
            "last_repack": dict(self.obj.last_repack), "lod": self.obj.lod, "last_relod_s": self.last_relod,
            "lo": self._lo_info, "refined": self._refined_info, "fps": self._fps,
            "window": list(self.wnd.size), "buffer": list(self.wnd.buffer_size), "area_px": list(self.area_px()),
            "panel_px": int(round(self.panel_width() * self.wnd.pixel_ratio)),
            "tf_points": len(self.tf.opacity), "interaction_lod": self.interaction_lod,
            "tf_canvas": {"rect": None if self.canvas.rect is None else [float(v) for v in self.canvas.rect],
                          "range": [self.canvas.lo, self.canvas.hi]},
            "panel_fit": self.panel_fit, "panel_fit_worst": self.panel_fit_worst,
        }

    def backend_label(self) -> str:
        """The ray caster's backend and its GLSL: ``compute (GLSL 4.3)`` or ``fragment (GLSL 3.3)``."""
        return f"{self.rc.backend} (GLSL {'4.3' if self.rc.backend == 'compute' else '3.3'})"

    def canvas_tolerances(self):
        w = max(100.0, self.panel_width() - 20.0)
        return 7.0 / w * (self.canvas.hi - self.canvas.lo), 7.0 / 130.0

    # -- the panel -------------------------------------------------------------------------------
    # Every line of the panel fits its content width (checked in tests/test_viewer.py at 800 px):
    # text that can grow (file names, timings, counts, the GL renderer) wraps, rows of buttons flow
    # onto a new line when the next one does not fit, and labelled widgets leave room for the label.
    # ``panel_fit`` measures it each frame from imgui's own layout (the right-most extent of the
    # items drawn against the content region's right edge).
    @staticmethod
    def _wrapped(text: str, disabled: bool = False) -> None:
        from imgui_bundle import imgui
        imgui.push_text_wrap_pos(0.0)
        (imgui.text_disabled if disabled else imgui.text)(text)
        imgui.pop_text_wrap_pos()

    @staticmethod
    def _flow(width: float) -> None:
        """Put the next item (``width`` px) on the line of the previous one if it fits there."""
        from imgui_bundle import imgui
        right = imgui.internal.get_current_window().work_rect.max.x
        if imgui.get_item_rect_max().x + imgui.get_style().item_spacing.x + width <= right:
            imgui.same_line()

    @staticmethod
    def _button_w(label: str) -> float:
        from imgui_bundle import imgui
        return imgui.calc_text_size(label).x + 2 * imgui.get_style().frame_padding.x

    @staticmethod
    def _toggle_w(label: str) -> float:
        """A checkbox's or radio button's width: the box, the inner spacing, the label."""
        from imgui_bundle import imgui
        return imgui.get_frame_height() + imgui.get_style().item_inner_spacing.x + imgui.calc_text_size(label).x

    @staticmethod
    def _room_for_label(label: str) -> None:
        """Size the next labelled widget so that it and its label fill the content width."""
        from imgui_bundle import imgui
        imgui.set_next_item_width(-(imgui.calc_text_size(label).x + imgui.get_style().item_inner_spacing.x))

    def _timing_lines(self, what: str, info: str) -> None:
        """``refined: ii 890x800 step 0.5`` and, indented below it, ``2086 ms in 25 strip(s)``."""
        head, _, tail = (info or "-").partition(": ")
        self._wrapped(f"{what}: {head}")
        if tail:
            self._wrapped(f"  {tail}")

    def _fit_check(self, section: str) -> None:
        """Note how far the items drawn so far reach past the content region's right edge."""
        over, widest, _ = imgui_overflow()
        fit = self._fit_frame
        fit["widest_px"] = max(fit["widest_px"], widest)
        if over > fit["overflow_px"]:
            fit["overflow_px"] = over
            if over > 0 and fit["section"] is None:
                fit["section"] = section

    def _draw_panel(self) -> None:
        from imgui_bundle import imgui
        W, H = self.wnd.size
        pw = self.panel_width()
        if not pw:
            imgui.set_next_window_pos(imgui.ImVec2(8, 8))
            imgui.set_next_window_bg_alpha(0.5)
            flags = (imgui.WindowFlags_.no_decoration | imgui.WindowFlags_.always_auto_resize
                     | imgui.WindowFlags_.no_inputs | imgui.WindowFlags_.no_saved_settings)
            imgui.begin("hud", None, flags)
            imgui.text(f"{self._fps:5.1f} fps  {self._frame_ms:5.1f} ms   {self.mode}   {self.tf.name}   "
                       f"{self.rc.backend}   (h: panel)")
            imgui.end()
            return
        imgui.set_next_window_pos(imgui.ImVec2(W - pw, 0), imgui.Cond_.always)
        imgui.set_next_window_size(imgui.ImVec2(pw, H), imgui.Cond_.always)
        flags = (imgui.WindowFlags_.no_move | imgui.WindowFlags_.no_resize | imgui.WindowFlags_.no_collapse
                 | imgui.WindowFlags_.no_saved_settings)
        imgui.begin("mrviewer", None, flags)
        self._fit_frame = {"content_px": imgui_overflow()[2], "widest_px": 0.0,
                           "overflow_px": -float("inf"), "section": None}
        v = self.volume
        nx, ny, nz = v.shape_xyz
        sx, sy, sz = v.spacing
        self._wrapped(f"{Path(v.source).name if v.source else 'volume'}")
        self._wrapped(f"{nx} x {ny} x {nz} {v.voxels.dtype}, {v.modality} {v.unit}".rstrip())
        self._wrapped(f"spacing {sx:.3f} x {sy:.3f} x {sz:.3f} mm")
        imgui.text(f"{self._fps:5.1f} fps   frame {self._frame_ms:5.1f} ms")
        self._wrapped(f"backend {self.backend_label()}")
        if self._refine is not None:
            frac = self._refine.row / max(1, self._refine.size[1])
            imgui.progress_bar(frac, imgui.ImVec2(-1, 0), f"refining {self.mode} {100 * frac:.0f} %")
        else:
            self._timing_lines("refined", self._refined_info)
        self._timing_lines("interactive", self._lo_info)
        self._fit_check("volume and timing")

        imgui.separator_text("Transfer function")
        self._room_for_label("preset")
        if imgui.begin_combo("preset", self.tf.name):
            cur = self.preset_index()
            for i, name in enumerate(self.presets):
                clicked, _ = imgui.selectable(name, i == cur)
                if clicked:
                    self.set_preset(name)
            imgui.end_combo()
        if imgui.button("< prev"):
            self.next_preset(-1)
        self._flow(self._button_w("next >"))
        if imgui.button("next >"):
            self.next_preset(1)
        self._flow(self._toggle_w("shading (l)"))
        changed, on = imgui.checkbox("shading (l)", self.shading)
        if changed:
            self.set_shading(on)
        self._fit_check("Transfer function")

        if imgui.collapsing_header("TF editor", imgui.TreeNodeFlags_.default_open):
            e = self.editor
            if imgui.radio_button("opacity points", e.target == "opacity"):
                e.target, e.selected = "opacity", None
            self._flow(self._toggle_w("colour points"))
            if imgui.radio_button("colour points", e.target == "color"):
                e.target, e.selected = "color", None
            avail = imgui.get_content_region_avail().x
            self.canvas.draw(max(100.0, avail), 130.0)
            self._room_for_label("range")
            lo, hi = self.canvas.full_range
            changed, a, b = imgui.drag_float_range2("range", self.canvas.lo, self.canvas.hi,
                                                    max(1.0, (hi - lo) / 500), lo, hi, "%.0f", "%.0f")
            if changed and b > a:
                self.canvas.lo, self.canvas.hi = a, b
            if e.selected is not None:
                pts = e.points()
                if e.selected < len(pts):
                    if e.target == "opacity":
                        self._wrapped(f"point {e.selected}: value {pts[e.selected, 0]:.0f}, "
                                      f"opacity {pts[e.selected, 1]:.3f}")
                    else:
                        col = list(np.asarray(self.tf.color)[e.selected, 1:4])
                        label = f"value {pts[e.selected, 0]:.0f}"
                        self._room_for_label(label)
                        changed, col = imgui.color_edit3(label, col)
                        if changed:
                            e.set_color(e.selected, col)
            self._wrapped("drag: move  click: add", disabled=True)
            self._wrapped("right-click: remove", disabled=True)
        self._fit_check("TF editor")

        imgui.separator_text("Sampling")
        for k, m in enumerate(MODES):
            if k:
                self._flow(self._toggle_w(m))
            if imgui.radio_button(m, self.mode == m):
                self.set_mode(m)
        self._flow(self._toggle_w("interaction LOD"))
        changed, lod = imgui.checkbox("interaction LOD", self.interaction_lod)
        if changed:
            self.interaction_lod = lod
        self._room_for_label("step")
        changed, step = imgui.slider_float("step", self.step, 0.1, 2.0, "%.2f vox")
        if changed:
            self.set_step(step)
        self._fit_check("Sampling")

        imgui.separator_text("Texture budget")
        if imgui.button(" - "):
            self.change_budget(0.5)
        budget = f"{self.budget:g} MB"
        self._flow(imgui.calc_text_size(budget).x)
        imgui.text(budget)
        self._flow(self._button_w(" + "))
        if imgui.button(" + "):
            self.change_budget(2.0)
        if self._job is not None:
            self._flow(imgui.calc_text_size("re-packing...").x)
            imgui.text_colored(imgui.ImVec4(1.0, 0.8, 0.2, 1.0), "re-packing...")
        elif self.last_repack is not None:
            info = self.obj.last_repack
            what = ""
            if info:
                what = (", incremental: " if info.get("incremental") else ", full: ") \
                    + f"{info.get('written', 0)} blocks written and uploaded"
            self._wrapped(f"re-packed in {self.last_repack[1] * 1000:.0f} ms{what}", disabled=True)
        r = self.obj.report
        relod = "" if self.last_relod is None else f", re-chosen on settle in {self.last_relod * 1000:.0f} ms"
        self._wrapped(f"LOD {self.obj.lod}{relod}")
        self._wrapped("  ".join(f"B{i} {c}" for i, c in enumerate(r.counts)))
        self._wrapped(f"invisible {r.invisible} of {r.n_blocks} blocks ({r.block_size}^3)")
        ax, ay, az = r.atlas_shape
        self._wrapped(f"reduction {r.reduction:.1f}:1")
        self._wrapped(f"atlas {r.atlas_mb:.1f} MB ({100 * r.atlas_use:.0f} %), {ax}x{ay}x{az} texels")
        for w in r.warnings:
            self._wrapped(f"warning: {w}")
        self._fit_check("Texture budget")

        imgui.separator_text("View")
        c = self.camera
        imgui.text(f"azimuth {c.azimuth:.0f}  elevation {c.elevation:.0f}")
        imgui.text(f"zoom {c.zoom:.2f}")
        for k, (label, fn) in enumerate((("reset (r)", self.reset_view), ("PNG (s)", self.save_screenshot),
                                         ("window (S)", self.request_window_screenshot), ("quit (q)", self.quit))):
            if k:
                self._flow(self._button_w(label))
            if imgui.button(label):
                fn()
        text, t = self._status
        if text and time.perf_counter() - t < 6.0:
            self._wrapped(text)
        if self._keys_open is not None:
            imgui.set_next_item_open(self._keys_open)
            self._keys_open = None
        if imgui.collapsing_header("Keys"):
            for k, what in KEY_HELP:
                self._wrapped(f"{k}: {what}")
        self._wrapped(f"GL {self.ctx.version_code // 100}.{self.ctx.version_code % 100 // 10}: "
                      f"{self.ctx.info.get('GL_RENDERER', '?')}", disabled=True)
        self._fit_check("View")
        fit = self._fit_frame
        worst = self.panel_fit_worst
        if worst is None or fit["overflow_px"] > worst["overflow_px"]:
            self.panel_fit_worst = dict(fit, frame=self.frames, window=list(self.wnd.size))
        self.panel_fit = fit
        imgui.end()

    # -- the frame loop -------------------------------------------------------------------------
    def busy(self) -> bool:
        return (self._job is not None or self._refine is not None or self.interacting()
                or self._shown_key != self._keys()[1] or (self.script is not None and not self.script.done))

    def frame(self) -> None:
        from imgui_bundle import imgui
        t0 = time.perf_counter()
        dt = max(1e-6, t0 - self._t_last)
        self._t_last = t0
        self._frame_times.append(t0)
        while len(self._frame_times) > 2 and t0 - self._frame_times[0] > 1.0:
            self._frame_times.popleft()
        if len(self._frame_times) > 1:        # frames over the last second
            self._fps = (len(self._frame_times) - 1) / max(1e-6, t0 - self._frame_times[0])
        self.io.delta_time = min(dt, 1.0)
        if self.script is not None:
            self.script.step(self)
        if self.quit_requested:
            return
        self._run_job()
        self._update_volume()
        self.wnd.use()
        self.ctx.scissor = None
        self.wnd.clear(*self.background[:3], 1.0)
        self._blit()
        imgui.new_frame()
        self._draw_panel()
        imgui.render()
        self.gui.render(imgui.get_draw_data())
        if self._window_shot is not None:
            self._take_window_screenshot()
        self._frame_ms = 0.9 * self._frame_ms + 0.1 * (time.perf_counter() - t0) * 1000 if self.frames else \
            (time.perf_counter() - t0) * 1000
        self.wnd.swap_buffers()          # also dispatches the window's events to the handlers
        self._swaps_since_shown += 1
        self.frames += 1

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
        for t in [self._lo] + self._hi:
            if t is not None:
                t.release()
        self._lo, self._hi, self._shown = None, [None, None], None
        for o in (self._blit_vao, self._blit_prog):
            o.release()
        self.rc.release()
        self.obj.release()
        try:
            self.gui.shutdown()
        finally:
            imgui.destroy_context()


def run_viewer(volume, tf, args) -> int:
    """``mrviewer view``: open the window, run until quit, release everything. Returns 0."""
    from .camera import Camera
    script = Script.load(args.script) if getattr(args, "script", None) else None
    backend = getattr(args, "backend", "auto")
    if backend not in ("auto", "fragment", "compute"):
        raise InputError(f"--backend {backend}: use auto, fragment or compute")
    check_display()
    title = f"mrviewer: {Path(volume.source).name if volume.source else 'volume'}"
    wnd = open_window(args.size, title, window_gl_versions(backend))
    try:
        viewer = Viewer(wnd, volume, tf, mode=args.mode, budget_mb=args.budget, block_size=args.block,
                        use_cache=not args.no_cache, step=args.step, shading=not args.no_shading,
                        background=args.background,
                        camera=Camera(azimuth=args.azimuth, elevation=args.elevation, zoom=args.zoom),
                        interaction_lod=not args.no_interaction_lod, screenshot_dir=args.screenshot_dir,
                        script=script, backend=backend, lod=args.lod)
        for note in volume.notes + viewer.obj.report.warnings:
            print(f"mrviewer: note: {printable(note)}", file=sys.stderr)
        viewer.run()
        if script is not None:
            print(f"mrviewer: script: closed after {viewer.frames} frames; GL resources released", flush=True)
    finally:
        wnd.close()
        wnd.destroy()
    return 0
