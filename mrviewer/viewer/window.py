"""The viewer's window: the display check, the GL versions to ask for, opening a moderngl-window
(pyglet) window, the imgui renderer that feeds the window's input to Dear ImGui, the pass that
puts the ray-cast image into the window, and the X11 details (window id, XSync). Functions and
the :class:`Blit` pass (which owns its program); ``mrviewer view`` checks the display once, before
reading the volume (:func:`check_display`)."""
from __future__ import annotations

import os
import sys

from ..errors import GLUnavailableError, InputError
from ..modes import Backend

NO_DISPLAY = ("no display: `mrviewer view` opens a window and needs a desktop session (DISPLAY and "
              "WAYLAND_DISPLAY are unset); render images headless with `mrviewer snapshot [PATH] -o OUT.png`")


def check_display() -> None:
    """Raise InputError (one line, exit 2) when there is no display to open a window on."""
    if sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")) and not os.environ.get("DISPLAY") \
            and not os.environ.get("WAYLAND_DISPLAY"):
        raise InputError(NO_DISPLAY)


def window_gl_versions(backend: Backend | str = Backend.AUTO) -> tuple:
    """The GL versions to ask the window for, in order (:attr:`mrviewer.modes.Backend.gl_versions`):
    4.3 where the backend may be compute (``auto`` falls back to 3.3, ``compute`` needs 4.3), 3.3
    for ``fragment``."""
    try:
        return Backend.parse(backend).gl_versions
    except ValueError as exc:
        raise InputError(f"--backend {backend}: {exc}") from None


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


def gui_renderer(wnd):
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


class Blit:
    """One textured pass that draws an image (a colour texture) into the window's render area."""

    def __init__(self, ctx):
        import moderngl
        self.ctx = ctx
        self.prog = ctx.program(vertex_shader=_BLIT_VS, fragment_shader=_BLIT_FS)
        self.vao = ctx.vertex_array(self.prog, [])
        self._moderngl = moderngl

    def draw(self, wnd, tex, area) -> None:
        """``tex`` over the ``area`` (framebuffer px) at the window's bottom left; then the whole
        window's viewport again."""
        aw, ah = area
        wnd.use()
        self.ctx.disable(self._moderngl.BLEND)
        self.ctx.viewport = (0, 0, aw, ah)
        tex.use(location=0)
        self.prog["u_image"].value = 0
        self.vao.render(mode=self._moderngl.TRIANGLES, vertices=3)
        bw, bh = wnd.buffer_size
        self.ctx.viewport = (0, 0, bw, bh)

    def release(self) -> None:
        for o in (self.vao, self.prog):
            o.release()


def window_id(wnd) -> int:
    try:
        return int(wnd._window._window)     # pyglet on X11: the X window id
    except Exception:
        return 0


def sync_display(wnd) -> None:
    """glFinish and XSync: what was swapped is on the X server."""
    wnd.ctx.finish()
    try:
        from pyglet.libs.x11 import xlib
        xlib.XSync(wnd._window._x_display, False)
    except Exception:
        pass
