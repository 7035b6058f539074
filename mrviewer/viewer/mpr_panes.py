"""The viewer's MPR panes: the axial, coronal and sagittal slices (:mod:`mrviewer.mpr`) in a column
between the 3-D view and the panel, with a linked cursor.

Layout: when shown (key ``x``, the panel's "MPR slices" section, the script's ``{"mpr": true}``),
a column of :func:`strip_width` window pixels is taken from the right of the render area and
cut into three panes, axial on top, then coronal, then sagittal. Each slice keeps its physical
aspect inside its pane (letterboxed), in radiological orientation, with the patient direction
letters at its edges and the plane's colour (3D Slicer's: axial red, coronal green, sagittal
yellow) on its frame and name.

Cursor: a left click or drag in a slice puts the cursor there: that slice stays, the other two
move through the clicked voxel (:meth:`MprState.click`); the crosshair in each slice shows where
the other two cut it. The wheel over a slice steps it by one slice; a right drag changes the
window (horizontal: width x 2 per 128 px, vertical: level by width / 256 per px). The slice
planes are outlined in the 3-D view in their colours (projected with the viewer's camera, drawn
over the volume, no depth test).

Drawing: the slices are sampled on the CPU from the full-resolution voxels (a strided view, no
copy), windowed to 8 bits and uploaded into one R8 texture per plane (shown grey by a ``RRR1``
swizzle, linear filtering with mipmaps, so the GPU does the aspect resampling); a texture is
updated only when its slice index or the window changed. Dear ImGui's background draw list
draws the textures, the crosshair and the labels. :class:`MprState` is the logic (no GL),
:class:`MprPanes` adds the textures and the drawing and owns and releases the textures.
"""
from __future__ import annotations

import time

import numpy as np

from .. import mpr
from ..windowing import Window, default_window

#: Top to bottom in the column.
PANE_ORDER = ("axial", "coronal", "sagittal")
#: 3D Slicer's slice colours (vtkMRMLSliceNode: red #F34A33, green #6EB04B, yellow #EDD54C).
COLOURS = {"axial": (243, 74, 51), "coronal": (110, 176, 75), "sagittal": (237, 213, 76)}
#: The plane whose normal is LPS axis k.
PLANE_OF_AXIS = {0: "sagittal", 1: "coronal", 2: "axial"}
#: Common CT windows (width, level in HU), offered for volumes in HU.
CT_WINDOWS = (("soft tissue", 400.0, 40.0), ("lung", 1500.0, -600.0), ("bone", 1800.0, 400.0),
              ("brain", 80.0, 40.0))
#: Gap (window px) between a pane's edge and its image.
MARGIN_PX = 3.0


def strip_width(window_w: float, window_h: float, panel_w: float) -> int:
    """The MPR column's width (window px): a third of the height (square panes), at most half of
    what the panel leaves."""
    return int(max(0, min(window_h / 3.0, (window_w - panel_w) / 2.0)))


def fit_rect(rect, width_mm: float, height_mm: float, margin: float = MARGIN_PX):
    """The largest ``[x, y, w, h]`` of aspect ``width_mm : height_mm`` centred in ``rect`` less ``margin``."""
    x, y, w, h = rect
    w, h = max(1.0, w - 2 * margin), max(1.0, h - 2 * margin)
    s = min(w / width_mm, h / height_mm)
    iw, ih = width_mm * s, height_mm * s
    return [x + margin + 0.5 * (w - iw), y + margin + 0.5 * (h - ih), iw, ih]


class MprState:
    """Which slices are shown, the cursor, the window and the panes' layout; the input that
    changes them. No GL (tests use it as it is)."""

    def __init__(self, volume):
        self.volume = volume
        self.axes = mpr.patient_axes(volume)
        self.geoms = {p: mpr.slice_geometry(volume, p, self.axes) for p in PANE_ORDER}
        self.indices = {p: g.count // 2 for p, g in self.geoms.items()}
        self.auto_window = default_window(volume)
        self.window = self.auto_window
        self.shown = False
        self.planes_3d = True
        self.note = mpr.oblique_note(volume, self.axes)
        self.panes = {}                  # plane -> {"rect": [x, y, w, h], "image": [x, y, w, h]} (window px)
        self.mouse = (0.0, 0.0)
        self._drag = None                # ("cursor", plane) or ("window", x0, y0, window0)

    def show(self, on: bool) -> None:
        """Show (True) or hide the slices' column."""
        self.shown = bool(on)

    # -- the cursor and the slices ---------------------------------------------------------------
    def cursor_voxel(self) -> np.ndarray:
        return self.axes.voxel(self.indices)

    def cursor_point(self) -> np.ndarray:
        return mpr.point_of_voxel(self.volume, self.cursor_voxel())

    def cursor_value(self) -> float:
        i, j, k = (int(c) for c in self.cursor_voxel())
        return float(self.volume.voxels[k, j, i])

    def set_index(self, plane: str, index: int) -> None:
        self.indices[plane] = int(np.clip(int(index), 0, self.geoms[plane].count - 1))

    def set_cursor_voxel(self, ijk) -> None:
        self.indices = self.axes.indices(ijk)

    def set_cursor_point(self, point_lps) -> None:
        self.indices = mpr.indices_of_point(self.volume, point_lps, self.axes)

    def click(self, plane: str, u: float, v: float) -> None:
        """A click at ``(u, v)`` (fractions of the slice image from its top left) in ``plane``: the
        other two slices move through the voxel there (clamped into the volume)."""
        u, v = float(np.clip(u, 0.0, 1.0)), float(np.clip(v, 0.0, 1.0))
        k = self.indices[plane]
        self.set_cursor_voxel(self.geoms[plane].voxel_at(k, u, v))
        self.indices[plane] = k

    def set_window(self, window: Window) -> None:
        self.window = window

    def set_window_from(self, width=None, level=None) -> None:
        """``--window W --level L``: either left out (None) keeps the volume's default window's."""
        if width is not None or level is not None:
            a = self.auto_window
            self.window = Window(a.level if level is None else float(level), a.width if width is None else float(width))

    # -- layout and input (window px, top-left origin) ---------------------------------------------
    def width(self, window_w: float, window_h: float, panel_w: float) -> int:
        """The column's width, 0 when hidden."""
        return strip_width(window_w, window_h, panel_w) if self.shown else 0

    def layout(self, x0: float, strip_w: float, window_h: float) -> dict:
        """The panes of a column ``strip_w`` wide from ``x0``, the window's height tall."""
        h = window_h / 3.0
        self.panes = {}
        for n, p in enumerate(PANE_ORDER):
            g = self.geoms[p]
            rect = [float(x0), n * h, float(strip_w), h]
            (rows, cols), (rmm, cmm) = g.native_shape, g.pixel_mm
            self.panes[p] = {"rect": rect, "image": fit_rect(rect, cols * cmm, rows * rmm)}
        return self.panes

    def hit(self, x: float, y: float):
        """``(plane, u, v)`` of a window point inside a pane (u, v may lie outside [0, 1] in the
        letterbox margins), None elsewhere or when hidden."""
        if not self.shown:
            return None
        for p, pane in self.panes.items():
            rx, ry, rw, rh = pane["rect"]
            if rx <= x < rx + rw and ry <= y < ry + rh:
                ix, iy, iw, ih = pane["image"]
                return p, (x - ix) / iw, (y - iy) / ih
        return None

    def image_point(self, plane: str, u: float, v: float) -> tuple[float, float]:
        """The window point of ``(u, v)`` in ``plane``'s image (the inverse of :meth:`hit`)."""
        ix, iy, iw, ih = self.panes[plane]["image"]
        return ix + u * iw, iy + v * ih

    def hover(self, x: float, y: float) -> None:
        self.mouse = (float(x), float(y))

    def press(self, x: float, y: float, left: bool) -> bool:
        """A press of the left (``left``) or another button: True when it is in a pane (and handled here)."""
        self.hover(x, y)
        hit = self.hit(x, y)
        if hit is None:
            return False
        plane, u, v = hit
        if left:
            self._drag = ("cursor", plane)
            self.click(plane, u, v)
        else:
            self._drag = ("window", float(x), float(y), self.window)
        return True

    def drag(self, x: float, y: float) -> bool:
        """A drag move: True while a drag that began in a pane goes on."""
        self.hover(x, y)
        d = self._drag
        if d is None:
            return False
        if d[0] == "cursor":
            plane = d[1]
            ix, iy, iw, ih = self.panes[plane]["image"]
            self.click(plane, (x - ix) / iw, (y - iy) / ih)
        else:
            _, x0, y0, w0 = d
            self.window = Window(w0.level + (y - y0) * w0.width / 256.0, w0.width * 2.0 ** ((x - x0) / 128.0))
        return True

    def release_mouse(self) -> bool:
        """A button release: True when it ended a drag that began in a pane."""
        was, self._drag = self._drag is not None, None
        return was

    def scroll(self, clicks: float) -> bool:
        """The wheel at the last mouse position: one slice per click in the pane under it."""
        hit = self.hit(*self.mouse)
        if hit is None:
            return False
        plane = hit[0]
        self.set_index(plane, self.indices[plane] + int(np.sign(clicks)) * max(1, int(round(abs(clicks)))))
        return True

    def state(self) -> dict:
        return {"shown": self.shown, "indices": dict(self.indices),
                "counts": {p: g.count for p, g in self.geoms.items()},
                "cursor_voxel": [int(c) for c in self.cursor_voxel()],
                "cursor_lps": [float(c) for c in self.cursor_point()], "cursor_value": self.cursor_value(),
                "window": [self.window.width, self.window.level], "planes_3d": self.planes_3d,
                "panes": {p: {k: [float(c) for c in r] for k, r in pane.items()} for p, pane in self.panes.items()}
                if self.shown else None, "note": self.note}


def plane_outline(volume, axes, plane: str, index: int) -> np.ndarray:
    """The four corners (LPS mm, (4, 3)) of slice ``index`` of ``plane``: the voxel grid's edges
    (half a voxel beyond the outer centres) in the plane through the slice's voxel centres."""
    spec = mpr.PLANES[plane]
    n, (rp, _), (cp, _) = spec["normal"], spec["rows"], spec["cols"]
    corners = []
    for a, b in ((0, 0), (0, 1), (1, 1), (1, 0)):
        ijk = np.zeros(3)
        ijk[axes.voxel_axis[n]] = axes.voxel_along(n, index)
        ijk[axes.voxel_axis[rp]] = -0.5 + a * axes.dims[rp]
        ijk[axes.voxel_axis[cp]] = -0.5 + b * axes.dims[cp]
        corners.append(mpr.point_of_voxel(volume, ijk))
    return np.array(corners)


def project(points_lps, camera, model, area) -> np.ndarray | None:
    """Window points (px, top-left origin, in a render area ``(w, h)`` at the window's top left) of
    patient points, through the camera's view and projection; None when one lies behind the eye."""
    w, h = area
    view, proj, _ = camera.matrices(model, w, h)
    p = np.c_[np.asarray(points_lps, dtype=np.float64), np.ones(len(points_lps))] @ (proj @ view).T
    if np.any(p[:, 3] <= 1e-9):
        return None
    ndc = p[:, :2] / p[:, 3:4]
    return np.c_[(ndc[:, 0] + 1.0) * 0.5 * w, (1.0 - ndc[:, 1]) * 0.5 * h]


class MprPanes(MprState):
    """:class:`MprState` with a texture per plane and the drawing (Dear ImGui's background draw
    list). ``gui``: the viewer's imgui renderer, told about the textures (None: headless use)."""

    def __init__(self, ctx, volume, gui=None):
        super().__init__(volume)
        self.ctx = ctx
        self.gui = gui
        self.textures = {}
        self._keys = {}
        self.last_update_ms = 0.0        # the last frame that updated a texture: its upload time
        self.uploads = 0

    def _texture(self, plane):
        import moderngl
        tex = self.textures.get(plane)
        if tex is None:
            rows, cols = self.geoms[plane].native_shape
            tex = self.ctx.texture((cols, rows), 1, dtype="f1", alignment=1)
            tex.swizzle = "RRR1"
            tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            tex.repeat_x = tex.repeat_y = False
            self.textures[plane] = tex
            if self.gui is not None:
                self.gui.register_texture(tex)
        return tex

    def update(self) -> float:
        """Upload the slices whose index or window changed; the seconds it took (0 when none)."""
        from ..images import to_uint8
        t0 = time.perf_counter()
        changed = False
        for p in PANE_ORDER:
            key = (self.indices[p], self.window)
            if self._keys.get(p) == key:
                continue
            grey = to_uint8(self.window.apply(mpr.native_slice(self.volume, self.geoms[p], self.indices[p])))
            tex = self._texture(p)
            tex.write(np.ascontiguousarray(grey))
            tex.build_mipmaps()
            self._keys[p] = key
            self.uploads += 1
            changed = True
        dt = time.perf_counter() - t0
        if changed:
            self.last_update_ms = dt * 1000.0
        return dt if changed else 0.0

    def draw(self, v) -> None:
        """Between ``imgui.new_frame`` and ``imgui.render``: the panes right of the viewer ``v``'s
        render area and the planes' outlines in it."""
        if not self.shown:
            self.panes = {}
            return
        from imgui_bundle import imgui
        aw, ah = v.area_logical()
        self.layout(aw, self.width(v.wnd.width, v.wnd.height, v.panel_width()), v.wnd.height)
        self.update()
        dl = imgui.get_background_draw_list()
        col = {p: imgui.IM_COL32(*COLOURS[p], 255) for p in PANE_ORDER}
        ijk = self.cursor_voxel()
        for p in PANE_ORDER:
            self._draw_pane(dl, p, ijk, col)
        if self.planes_3d:
            self._draw_planes(dl, v, col, (aw, ah))

    def _draw_pane(self, dl, p: str, ijk, col) -> None:
        """One pane: its slice, the crosshair through the cursor voxel ``ijk``, the frame, the
        plane's name and index, the patient direction at the image's edges."""
        from imgui_bundle import imgui
        V = imgui.ImVec2
        g = self.geoms[p]
        rx, ry, rw, rh = self.panes[p]["rect"]
        ix, iy, iw, ih = self.panes[p]["image"]
        dl.add_rect_filled(V(rx, ry), V(rx + rw, ry + rh), imgui.IM_COL32(0, 0, 0, 255))
        dl.add_image(self.textures[p].glo, V(ix, iy), V(ix + iw, iy + ih))
        u, w = g.fraction_of(ijk)
        x, y = ix + u * iw, iy + w * ih
        spec = mpr.PLANES[p]
        # the vertical line is the plane whose normal runs along the columns, the horizontal one the
        # plane whose normal runs down the rows
        vert, horiz = PLANE_OF_AXIS[spec["cols"][0]], PLANE_OF_AXIS[spec["rows"][0]]
        dl.add_line(V(x, iy), V(x, iy + ih), imgui.IM_COL32(*COLOURS[vert], 170), 1.0)
        dl.add_line(V(ix, y), V(ix + iw, y), imgui.IM_COL32(*COLOURS[horiz], 170), 1.0)
        dl.add_rect(V(rx + 0.5, ry + 0.5), V(rx + rw - 0.5, ry + rh - 0.5), col[p], 0.0, 0, 1.0)
        dl.add_text(V(rx + 4, ry + 2), col[p], f"{p} {self.indices[p]}/{g.count - 1}")
        lab = g.labels()
        th = imgui.get_text_line_height()
        at = {"left": (ix + 2, iy + 0.5 * (ih - th)),
              "right": (ix + iw - 2 - imgui.calc_text_size(lab["right"]).x, iy + 0.5 * (ih - th)),
              "top": (ix + 0.5 * iw - 4, max(iy + 2, ry + th + 2)),      # below the plane's name
              "bottom": (ix + 0.5 * iw - 4, iy + ih - th - 2)}
        for edge, (tx, ty) in at.items():
            dl.add_text(V(tx, ty), imgui.IM_COL32(255, 255, 255, 220), lab[edge])

    def _draw_planes(self, dl, v, col, area) -> None:
        """The three slices' outlines over the 3-D view."""
        from imgui_bundle import imgui
        from ..camera import model_matrix
        model = model_matrix(self.volume.shape_xyz, self.volume.affine)
        for p in PANE_ORDER:
            pts = project(plane_outline(self.volume, self.axes, p, self.indices[p]), v.camera, model, area)
            if pts is None:
                continue
            for a in range(4):
                b = (a + 1) % 4
                dl.add_line(imgui.ImVec2(*pts[a]), imgui.ImVec2(*pts[b]), col[p], 1.5)

    def panel_section(self, v) -> None:
        """The panel's "MPR slices" section (drawn by :class:`~mrviewer.viewer.panel.Panel`): show or
        hide (key x), the planes in 3-D, the slice indices, the window, the cursor."""
        from imgui_bundle import imgui
        from .panel import button_w, flow, room_for_label, toggle_w, wrapped
        imgui.separator_text("MPR slices")
        changed, on = imgui.checkbox("show (x)", self.shown)
        if changed:
            v.set_mpr(on)
        flow(toggle_w("planes in 3-D"))
        changed, on = imgui.checkbox("planes in 3-D", self.planes_3d)
        if changed:
            self.planes_3d = on
        if not self.shown:
            return
        for p in PANE_ORDER:
            room_for_label(p)
            changed, k = imgui.slider_int(p, self.indices[p], 0, self.geoms[p].count - 1)
            if changed:
                self.set_index(p, k)
        w = self.window
        room_for_label("width")
        changed, width = imgui.drag_float("width", w.width, max(w.width / 200.0, 1e-3), 1e-3, 1e9, "%.4g")
        room_for_label("level")
        c2, level = imgui.drag_float("level", w.level, max(w.width / 400.0, 1e-3), -1e9, 1e9, "%.4g")
        if (changed or c2) and width > 0:
            self.set_window(Window(level, width))
        presets = [("auto", self.auto_window.width, self.auto_window.level)]
        presets += list(CT_WINDOWS) if self.volume.unit == "HU" else []
        for n, (name, width, level) in enumerate(presets):
            if n:
                flow(button_w(name))
            if imgui.button(name):
                self.set_window(Window(level, width))
        i, j, k = self.cursor_voxel()
        x, y, z = self.cursor_point()
        wrapped(f"cursor ({i}, {j}, {k}): {self.cursor_value():.6g} {self.volume.unit}".rstrip())
        wrapped(f"LPS {x:.1f}, {y:.1f}, {z:.1f} mm")
        wrapped(f"slices uploaded in {self.last_update_ms:.1f} ms", disabled=True)
        wrapped("click/drag: cursor  wheel: slice  right-drag: window", disabled=True)
        if self.note:
            wrapped(f"note: {self.note}", disabled=True)

    def release(self) -> None:
        """Free the textures (and tell the imgui renderer)."""
        for tex in self.textures.values():
            if self.gui is not None:
                self.gui.remove_texture(tex)
            tex.release()
        self.textures, self._keys = {}, {}
