"""Transfer-function editor of the desktop viewer: histogram, opacity curve and colours.

Two parts:

* :class:`TFEditModel` -- the editing logic in value/opacity coordinates, without any GUI:
  pick, add, drag and remove control points of the TF's opacity points (``target="opacity"``)
  or colour points (``target="color"``). Every change makes a new :class:`TransferFunction`
  (``dataclasses.replace``; TFs are values) and calls ``on_change(tf, final)``: ``final`` is
  False while a point is dragged and True when the gesture ends (mouse release, a removal,
  a colour edit). The viewer previews non-final changes and re-packs on final ones. The
  mouse handlers of the imgui canvas and the viewer's ``--script`` both call these methods.
* :class:`TFCanvas` -- the imgui canvas: the volume's histogram (log scale, grey bars),
  the TF colour times opacity filled under the opacity curve, the curve and its points, and a
  colour strip with the colour points below.

:class:`Histogram` holds the volume's value histogram once (fine bins over the full value
range, from at most ~8 M voxels) and re-bins it for the editor's display range.

What each owns: the model the TF being edited, the target (opacity or colour points), the
selection and the gesture (:meth:`TFEditModel.reset` for a preset, :meth:`TFEditModel.show` for
a TF the editing goes on from, :meth:`TFEditModel.set_target`); the canvas its display range
(:meth:`TFCanvas.set_range`) and its cached columns. The viewer owns the TF it draws with.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

EDITED = " (edited)"


class Histogram:
    """Value histogram of a volume, fine bins over [vmin, vmax], re-binned for display."""

    def __init__(self, voxels: np.ndarray, vmin: float, vmax: float, bins: int = 4096, max_samples: int = 8_000_000):
        if isinstance(voxels, np.ndarray) and not isinstance(voxels, np.memmap):
            flat = voxels.reshape(-1)
            stride = max(1, -(-flat.size // max_samples))
            sample = flat[::stride]
        else:                          # a memory map or a chunked store: part of it (mrviewer.windowing)
            from ..windowing import sample_voxels
            sample = sample_voxels(voxels)
            stride = int(np.prod(voxels.shape, dtype=np.int64)) / max(sample.size, 1)
        self.vmin, self.vmax = float(vmin), float(vmax)
        hi = self.vmax if self.vmax > self.vmin else self.vmin + 1.0
        self.counts, self.edges = np.histogram(sample, bins=bins, range=(self.vmin, hi))
        self.counts = self.counts.astype(np.float64) * stride

    def percentile(self, q: float, skip_min_spike: bool = False) -> float:
        """Value below which a fraction ``q`` (0..1) of the voxels lie (bin resolution).

        ``skip_min_spike`` leaves out the lowest bin when it holds over 1 % of the voxels and
        the next bins are empty (padding, e.g. CT's -3024 outside the field of view)."""
        counts = self.counts
        if skip_min_spike and counts.sum() > 0 and counts[0] > 0.01 * counts.sum() and counts[1:8].sum() == 0:
            counts = counts.copy()
            counts[0] = 0
        c = np.cumsum(counts)
        if c[-1] <= 0:
            return self.vmax
        i = int(np.searchsorted(c, q * c[-1]))
        return float(self.edges[min(i + 1, len(self.edges) - 1)])

    def rebin(self, lo: float, hi: float, n: int) -> np.ndarray:
        """Counts in ``n`` equal bins over [lo, hi] (fine bins assigned by their centres)."""
        centres = 0.5 * (self.edges[:-1] + self.edges[1:])
        if hi <= lo:
            return np.zeros(n)
        k = np.floor((centres - lo) / (hi - lo) * n).astype(np.int64)
        ok = (k >= 0) & (k < n)
        return np.bincount(k[ok], weights=self.counts[ok], minlength=n)[:n]

    def log_heights(self, lo: float, hi: float, n: int) -> np.ndarray:
        """Bar heights in [0, 1] on a log scale: log(1 + count) / log(1 + max count)."""
        c = self.rebin(lo, hi, n)
        top = np.log1p(c.max()) if c.size and c.max() > 0 else 1.0
        return np.log1p(c) / top


def _edited_name(name: str) -> str:
    return name if name.endswith(EDITED) else name + EDITED


class TFEditModel:
    """Control-point editing of a TransferFunction (no GUI; see the module docstring)."""

    def __init__(self, tf, on_change=None):
        self.tf = tf
        self.on_change = on_change or (lambda tf, final: None)
        self.target = "opacity"      # or "color"
        self.selected: int | None = None
        self.dragging = False
        self._gesture_changed = False

    # -- points ------------------------------------------------------------------------------
    def reset(self, tf) -> None:
        """A new TF from outside (a preset): drop the selection and any gesture."""
        self.tf = tf
        self.selected = None
        self.dragging = False
        self._gesture_changed = False

    def show(self, tf) -> None:
        """A TF from outside that the editing goes on from (the TF's ctrl-drag shift): the
        selection and any gesture stay."""
        self.tf = tf

    def set_target(self, target: str) -> None:
        """Edit the ``"opacity"`` or the ``"color"`` points (the selection is dropped)."""
        if target not in ("opacity", "color"):
            raise ValueError(f"unknown TF editor target {target!r}; use opacity or color")
        self.target, self.selected = target, None

    def points(self) -> np.ndarray:
        """(k, 2) ``(value, y)`` of the editable points: y = opacity, or 0 for colour points."""
        if self.target == "opacity":
            return np.asarray(self.tf.opacity, dtype=np.float64)
        c = np.asarray(self.tf.color, dtype=np.float64)
        return np.stack([c[:, 0], np.zeros(len(c))], axis=1)

    def pick(self, value: float, y: float, tol_value: float, tol_y: float) -> int | None:
        """Index of the point nearest to (value, y) within the tolerances (ellipse), else None."""
        p = self.points()
        if len(p) == 0:
            return None
        dy = (p[:, 1] - y) / max(tol_y, 1e-12) if self.target == "opacity" else np.zeros(len(p))
        d = ((p[:, 0] - value) / max(tol_value, 1e-12)) ** 2 + dy ** 2
        i = int(np.argmin(d))
        return i if d[i] <= 1.0 else None

    def _set(self, arr: np.ndarray, final: bool, field: str | None = None) -> None:
        field = field or ("opacity" if self.target == "opacity" else "color")
        self.tf = replace(self.tf, name=_edited_name(self.tf.name), **{field: arr})
        if not final:
            self._gesture_changed = True
        self.on_change(self.tf, final)

    def add_point(self, value: float, y: float = 0.0, final: bool = True) -> int:
        """Insert a point at ``value`` (opacity ``y``; a colour point takes the TF's colour there)."""
        value = float(value)
        if self.target == "opacity":
            arr = np.asarray(self.tf.opacity, dtype=np.float64)
            row = np.array([value, float(np.clip(y, 0.0, 1.0))])
        else:
            arr = np.asarray(self.tf.color, dtype=np.float64)
            rgb = self.tf.evaluate(np.array([value]))[0, :3]
            row = np.array([value, *rgb.astype(np.float64)])
        i = int(np.searchsorted(arr[:, 0], value, side="right"))
        self.selected = i
        self._set(np.insert(arr, i, row, axis=0), final)
        return i

    def move_point(self, i: int, value: float, y: float | None = None, final: bool = True) -> None:
        """Move point ``i``; its value stays between its neighbours' (the points stay sorted)."""
        arr = np.array(self.tf.opacity if self.target == "opacity" else self.tf.color, dtype=np.float64)
        if not 0 <= i < len(arr):
            raise IndexError(f"no {self.target} point {i} (the TF has {len(arr)})")
        lo = arr[i - 1, 0] if i > 0 else -np.inf
        hi = arr[i + 1, 0] if i + 1 < len(arr) else np.inf
        arr[i, 0] = float(np.clip(value, lo, hi))
        if self.target == "opacity" and y is not None:
            arr[i, 1] = float(np.clip(y, 0.0, 1.0))
        self.selected = i
        self._set(arr, final)

    def remove_point(self, i: int) -> bool:
        """Remove point ``i`` (a TF keeps at least one point of each kind); True if removed."""
        arr = np.asarray(self.tf.opacity if self.target == "opacity" else self.tf.color, dtype=np.float64)
        if len(arr) <= 1 or not 0 <= i < len(arr):
            return False
        self.selected = None
        self._set(np.delete(arr, i, axis=0), True)
        return True

    def set_color(self, i: int, rgb) -> None:
        """Colour of colour point ``i`` (final change)."""
        arr = np.array(self.tf.color, dtype=np.float64)
        arr[i, 1:4] = np.clip(np.asarray(rgb, dtype=np.float64)[:3], 0.0, 1.0)
        self.selected = i
        self._set(arr, True, field="color")

    # -- mouse gestures (the canvas and the viewer's script call these) -----------------------
    def press(self, value: float, y: float, button: str, tol_value: float, tol_y: float) -> None:
        """Left: select and start dragging the point under the mouse, or add one there.
        Right: remove the point under the mouse."""
        i = self.pick(value, y, tol_value, tol_y)
        if button == "right":
            if i is not None:
                self.remove_point(i)
            return
        self._gesture_changed = False
        if i is None:
            self.add_point(value, y, final=False)
        else:
            self.selected = i
        self.dragging = True

    def drag(self, value: float, y: float) -> None:
        if self.dragging and self.selected is not None:
            self.move_point(self.selected, value, y, final=False)

    def release(self) -> None:
        """End a gesture: one final change if anything changed during it."""
        was = self.dragging
        self.dragging = False
        if was and self._gesture_changed:
            self._gesture_changed = False
            self.on_change(self.tf, True)


def _col(r: float, g: float, b: float, a: float = 1.0) -> int:
    from imgui_bundle import imgui
    return imgui.IM_COL32(int(np.clip(r, 0, 1) * 255), int(np.clip(g, 0, 1) * 255),
                          int(np.clip(b, 0, 1) * 255), int(np.clip(a, 0, 1) * 255))


class TFCanvas:
    """The imgui TF canvas: state of the display range and cached columns."""

    def __init__(self, model: TFEditModel, hist: Histogram, value_range: tuple[float, float]):
        self.model = model
        self.hist = hist
        self.lo, self.hi = float(value_range[0]), float(value_range[1])
        self.full_range = (hist.vmin, hist.vmax)
        self._cache_key = None
        self.rect = None
        self._mouse_gesture = False
        self._bars = None
        self._cols = None

    def set_range(self, lo: float, hi: float) -> None:
        """Show the values ``lo`` .. ``hi``."""
        self.lo, self.hi = float(lo), float(hi)

    # value <-> x
    def _v2x(self, v, x0, w):
        return x0 + (np.asarray(v, dtype=np.float64) - self.lo) / max(self.hi - self.lo, 1e-12) * w

    def _x2v(self, x, x0, w):
        return self.lo + (x - x0) / max(w, 1e-12) * (self.hi - self.lo)

    def draw(self, width: float, height: float = 130.0, strip: float = 12.0) -> None:
        """Draw the canvas at the cursor and handle its mouse input through the model."""
        from imgui_bundle import imgui
        m = self.model
        n = max(8, int(width // 2))
        key = (id(m.tf), self.lo, self.hi, n)
        if key != self._cache_key:
            self._bars = self.hist.log_heights(self.lo, self.hi, n)
            centres = self.lo + (np.arange(n) + 0.5) / n * (self.hi - self.lo)
            self._cols = m.tf.evaluate(centres)
            self._cache_key = key
        p0 = imgui.get_cursor_screen_pos()
        x0, y0 = p0.x, p0.y
        w, h = float(width), float(height)
        total = h + strip + 4
        self.rect = (x0, y0, w, h)       # window coordinates of the plot (tests, scripts)
        imgui.invisible_button("##tfcanvas", imgui.ImVec2(w, total),
                               imgui.ButtonFlags_.mouse_button_left | imgui.ButtonFlags_.mouse_button_right)
        hovered = imgui.is_item_hovered()
        dl = imgui.get_window_draw_list()
        dl.push_clip_rect(imgui.ImVec2(x0, y0), imgui.ImVec2(x0 + w, y0 + total), True)
        dl.add_rect_filled(imgui.ImVec2(x0, y0), imgui.ImVec2(x0 + w, y0 + h), _col(0.10, 0.10, 0.12))
        bw = w / n
        for i in range(n):          # histogram, log scale
            bh = self._bars[i] * h
            if bh > 0.5:
                dl.add_rect_filled(imgui.ImVec2(x0 + i * bw, y0 + h - bh), imgui.ImVec2(x0 + (i + 1) * bw, y0 + h),
                                   _col(0.42, 0.42, 0.45))
        for i in range(n):          # TF colour under the opacity curve
            r, g, b, a = self._cols[i]
            if a > 0:
                dl.add_rect_filled(imgui.ImVec2(x0 + i * bw, y0 + h - a * h), imgui.ImVec2(x0 + (i + 1) * bw, y0 + h),
                                   _col(r, g, b, 0.55))
        op = np.asarray(m.tf.opacity, dtype=np.float64)
        xs = self._v2x(op[:, 0], x0, w)
        pts = [imgui.ImVec2(x0 - 2, y0 + h - op[0, 1] * h)]
        pts += [imgui.ImVec2(float(x), float(y0 + h - a * h)) for x, a in zip(xs, op[:, 1])]
        pts.append(imgui.ImVec2(x0 + w + 2, y0 + h - op[-1, 1] * h))
        dl.add_polyline(pts, _col(1, 1, 1, 0.9), 0, 1.5)
        sy = y0 + h + 4                                    # colour strip
        for i in range(n):
            r, g, b, _ = self._cols[i]
            dl.add_rect_filled(imgui.ImVec2(x0 + i * bw, sy), imgui.ImVec2(x0 + (i + 1) * bw, sy + strip),
                               _col(r, g, b))
        if m.target == "opacity":
            for i, (x, a) in enumerate(zip(xs, op[:, 1])):
                c = imgui.ImVec2(float(x), float(y0 + h - a * h))
                rgb = m.tf.evaluate(np.array([op[i, 0]]))[0]
                dl.add_circle_filled(c, 5.0 if i == m.selected else 4.0, _col(*rgb[:3]))
                dl.add_circle(c, 6.0 if i == m.selected else 4.5, _col(1, 1, 0.3) if i == m.selected else _col(1, 1, 1),
                              0, 1.5)
        else:
            col = np.asarray(m.tf.color, dtype=np.float64)
            for i, x in enumerate(self._v2x(col[:, 0], x0, w)):
                c = imgui.ImVec2(float(x), sy + strip / 2)
                dl.add_circle_filled(c, 5.0, _col(*col[i, 1:4]))
                dl.add_circle(c, 6.0, _col(1, 1, 0.3) if i == m.selected else _col(1, 1, 1), 0, 1.5)
        dl.pop_clip_rect()
        # mouse -> model, in data coordinates
        mp = imgui.get_mouse_pos()
        v = float(self._x2v(mp.x, x0, w))
        a = float(np.clip((y0 + h - mp.y) / h, 0.0, 1.0))
        tol_v = 7.0 / w * (self.hi - self.lo)
        tol_a = 7.0 / h
        if hovered and imgui.is_mouse_clicked(imgui.MouseButton_.left):
            m.press(v, a, "left", tol_v, tol_a)
            self._mouse_gesture = m.dragging
        elif hovered and imgui.is_mouse_clicked(imgui.MouseButton_.right):
            m.press(v, a, "right", tol_v, tol_a)
        elif self._mouse_gesture and m.dragging and imgui.is_mouse_down(imgui.MouseButton_.left):
            io = imgui.get_io()
            if io.mouse_delta.x != 0 or io.mouse_delta.y != 0:
                m.drag(v, a)
        if self._mouse_gesture and not imgui.is_mouse_down(imgui.MouseButton_.left):
            self._mouse_gesture = False     # only the canvas's own gestures end here (not a script's)
            m.release()
        if hovered:
            o = m.tf.opacity_at(np.array([v]))[0]
            imgui.set_tooltip(f"value {v:.0f}   opacity {o:.3f}")
