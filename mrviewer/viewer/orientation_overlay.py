"""The 3-D view's orientation labels: L/R, A/P, S/I at the edges of the render area.

The labels are :func:`mrviewer.orientation.edge_labels` of the viewer's camera and volume (one
or two letters each, see that module), drawn each frame with Dear ImGui's foreground draw list,
centred on each edge of the render area (window coordinates: the area is the window's left part,
the panel on its right), white with a dark outline so they read over any background. Key ``o``
and the panel's "labels (o)" checkbox toggle them; they are on by default.
:class:`OrientationOverlay` owns only that switch; the labels are computed from the viewer's state.
"""
from __future__ import annotations

from ..orientation import EDGES, EdgeLabels, edge_labels

#: Label height in window pixels: 1/30 of the render area's shorter side, 14..24 px.
FONT_PX_RANGE = (14.0, 24.0)
#: Gap between a label and its edge (window pixels).
MARGIN_PX = 6.0
#: Outline offsets (window pixels) drawn in dark under the white text.
_OUTLINE = [(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy]


def font_px(area_w: float, area_h: float) -> float:
    lo, hi = FONT_PX_RANGE
    return float(min(max(min(area_w, area_h) / 30.0, lo), hi))


def label_rects(labels: EdgeLabels, area, sizes: dict, margin: float = MARGIN_PX) -> dict:
    """Each edge's label box ``[x0, y0, x1, y1]`` (window px) in a render area ``(w, h)`` at the
    window's top left, for text sizes ``sizes[edge] = (tw, th)``: centred on its edge, ``margin`` inside."""
    w, h = area
    rects = {}
    for e in EDGES:
        tw, th = sizes[e]
        x = {"right": w - margin - tw, "left": margin}.get(e, 0.5 * (w - tw))
        y = {"top": margin, "bottom": h - margin - th}.get(e, 0.5 * (h - th))
        rects[e] = [float(x), float(y), float(x + tw), float(y + th)]
    return rects


class OrientationOverlay:
    """The labels of the :class:`~mrviewer.viewer.app.Viewer` ``v``: on/off, drawn by :meth:`draw`."""

    def __init__(self, on: bool = True):
        self.on = bool(on)
        self.rects = None                  # the boxes drawn last frame (window px), for the state

    def labels(self, v) -> EdgeLabels:
        return edge_labels(v.camera, v.obj.model, v.area_px())

    def set(self, v, on: bool) -> None:
        self.on = bool(on)
        v.status("orientation labels " + ("on" if self.on else "off"))

    def toggle(self, v) -> None:
        self.set(v, not self.on)

    def state(self, v) -> dict:
        """``{"on", "right", "left", "top", "bottom", "rects"}`` for the viewer's state."""
        return {"on": self.on, **self.labels(v).as_dict(), "rects": self.rects if self.on else None}

    def draw(self, v) -> None:
        """Between ``imgui.new_frame`` and ``imgui.render``: the four labels over the render area."""
        if not self.on:
            self.rects = None
            return
        from imgui_bundle import imgui
        labels = self.labels(v)
        area = v.area_logical()
        size = font_px(*area)
        font = imgui.get_font()
        texts = labels.as_dict()
        scale = size / max(imgui.get_font_size(), 1.0)     # the font's glyphs scale linearly with its size
        sizes = {}
        for e in EDGES:
            s = imgui.calc_text_size(texts[e])
            sizes[e] = (float(s.x) * scale, float(s.y) * scale)
        self.rects = label_rects(labels, area, sizes)
        dl = imgui.get_foreground_draw_list()
        dark, white = imgui.IM_COL32(0, 0, 0, 230), imgui.IM_COL32(255, 255, 255, 255)
        for e in EDGES:
            x, y = self.rects[e][:2]
            for dx, dy in _OUTLINE:
                dl.add_text(font, size, imgui.ImVec2(x + dx, y + dy), dark, texts[e])
            dl.add_text(font, size, imgui.ImVec2(x, y), white, texts[e])
