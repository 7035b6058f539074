"""The viewer's input: the window's event handlers (mouse, keys, typed characters, resize, close)
and the key bindings, as a mixin of :class:`~mrviewer.viewer.app.Viewer`, whose actions they call.
The script (:mod:`mrviewer.viewer.script`) drives the same handlers. The mixin owns no state of
its own beyond the drag in progress (``_drag``, the Viewer's); it changes the other pieces through
their methods."""
from __future__ import annotations

from ..modes import SamplingMode
from .controls import DEG_PER_PX


class InputHandlers:
    """The window's callbacks of the :class:`~mrviewer.viewer.app.Viewer` (mixed into it)."""

    def _over_gui(self, x, y) -> bool:
        return x >= self.area_logical()[0] or self.io.want_capture_mouse

    def on_mouse_position_event(self, x, y, dx, dy):
        self.gui.mouse_position_event(x, y, dx, dy)
        self.mpr.hover(x, y)

    def on_mouse_press_event(self, x, y, button):
        self.gui.mouse_press_event(x, y, button)
        if not self.io.want_capture_mouse and self.mpr.press(x, y, button == self.wnd.mouse.left):
            return                       # in an MPR pane: cursor (left) or window (right)
        if self._over_gui(x, y):
            return
        if button == self.wnd.mouse.left and bool(self.wnd.modifiers.ctrl):
            self._drag = (button, "tf")              # ctrl+left: TF shift / scale (mrviewer.viewer.scene)
            self.scene.begin_tf_drag()
            return
        pan = button in (self.wnd.mouse.right, self.wnd.mouse.middle) or bool(self.wnd.modifiers.shift)
        self._drag = (button, pan)
        self.touch()

    def on_mouse_drag_event(self, x, y, dx, dy):
        self.gui.mouse_drag_event(x, y, dx, dy)
        if self.mpr.drag(x, y):
            return
        if self._drag is None:
            return
        if self._drag[1] == "tf":
            self.scene.drag_tf(dx, dy)
        elif self._drag[1]:
            self.pan_px(dx, dy)
        else:
            self.orbit(dx, dy)

    def on_mouse_release_event(self, x, y, button):
        self.gui.mouse_release_event(x, y, button)
        self.mpr.release_mouse()
        if self._drag is not None and self._drag[0] == button:
            if self._drag[1] == "tf":
                self.scene.end_tf_drag()
            self._drag = None
            self.touch()

    def on_mouse_scroll_event(self, x_offset, y_offset):
        self.gui.mouse_scroll_event(x_offset, y_offset)
        if self.io.want_capture_mouse or self.mpr.scroll(y_offset):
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
            "1": lambda: self.set_mode(SamplingMode.NB), "2": lambda: self.set_mode(SamplingMode.II),
            "3": lambda: self.set_mode(SamplingMode.FULL),
            "m": self.cycle_mode, "p": lambda: self.next_preset(1), "P": lambda: self.next_preset(-1),
            "+": lambda: self.change_budget(2.0), "=": lambda: self.change_budget(2.0),
            "-": lambda: self.change_budget(0.5), "_": lambda: self.change_budget(0.5),
            "l": lambda: self.set_shading(not self.shading), "r": self.reset_view,
            "i": self._toggle_lod, "s": lambda: self.save_screenshot(),
            "S": lambda: self.request_window_screenshot(), "h": self._toggle_panel, "q": self.quit,
            "o": lambda: self.orientation.toggle(self), "x": lambda: self.set_mpr(not self.mpr.shown),
            "b": self.scene.cycle_blend, "c": self.scene.reset_crop,
            "j": lambda: self.scene.set_jitter(not self.scene.jitter),
        }
        fn = actions.get(char)
        if fn is not None:
            fn()

    def set_mpr(self, on: bool) -> None:
        """Show or hide the MPR slices (the 3-D view narrows or widens by their column)."""
        self.mpr.show(on)
        self.status("MPR slices " + ("on" if on else "off"))

    def _toggle_lod(self):
        self.set_interaction_lod(not self.interaction_lod)

    def show_key_help(self, on: bool = True) -> None:
        """Open (or close) the panel's Keys section on the next frame."""
        self.panel.open_keys(on)

    def _toggle_panel(self):
        self.show_panel = not self.show_panel

    def on_resize(self, width, height):
        self.gui.resize(width, height)

    def on_close(self):
        self.quit_requested = True
