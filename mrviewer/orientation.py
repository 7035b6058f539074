"""Orientation labels: which patient direction each edge of the image points to.

Owns the edge labels (:class:`EdgeLabels`, a value computed from the camera) and their drawing into an
image; no state.

World space is patient space, LPS millimetres (:mod:`mrviewer.camera`): +x is the patient's
left (L, its opposite R), +y posterior (P / A), +z superior (S / I). The camera's view matrix
(:meth:`mrviewer.camera.Camera.matrices`) has the screen's right vector ``r`` and up vector ``u``
in world space as its first two rows; the image's right edge points along ``r``, its left edge
along ``-r``, its top along ``u`` and its bottom along ``-u``. Projecting the patient axes onto
that vector gives its components ``(v_x, v_y, v_z)``; the label names the axes in order of
``|v_k|`` (the largest first), the sign picking the letter (``v_x > 0`` is L, ``< 0`` R, ...).

Oblique directions get two letters (DICOM viewers such as OsiriX also name them by several
letters, heavier first; the threshold here is this module's), as on an 8-point compass rose:
the second axis is named when ``|v_2| >= tan(22.5°) |v_1|``, i.e. when the direction lies more
than 22.5° from the nearest patient axis within the plane of the two; a third axis is never
named. So azimuth 0 (the anterior view) has L on the right and S on top, azimuth 30 has ``LP``
on the right.

Because world space *is* patient space, the labels depend on the camera alone: the volume's
affine (how its voxels are stored: flipped, permuted, oblique) places the volume in that space
and only moves the orbit's centre. Perspective does not change them either: the image plane's
axes are ``r`` and ``u`` at every pixel, so moving toward an edge on screen is moving along that
edge's direction in the patient.

:func:`draw_labels` writes the four labels at the edges of an RGBA float image (white text with
a dark outline, readable over black and white backgrounds alike).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Letters of the +axis and the -axis, per world (LPS) axis.
AXIS_LETTERS = (("L", "R"), ("P", "A"), ("S", "I"))
#: A second axis is named when its weight is at least this fraction of the first's (tan 22.5°).
OBLIQUE_RATIO = float(np.tan(np.radians(22.5)))
#: The edges, in the order :class:`EdgeLabels` lists them.
EDGES = ("right", "left", "top", "bottom")


@dataclass(frozen=True)
class EdgeLabels:
    """The patient direction at each edge of the image, e.g. ``EdgeLabels("L", "R", "S", "I")``."""

    right: str
    left: str
    top: str
    bottom: str

    def as_dict(self) -> dict:
        return {e: getattr(self, e) for e in EDGES}


def direction_letters(v, ratio: float = OBLIQUE_RATIO) -> str:
    """The label of world (LPS) direction ``v``: one letter, or two when oblique (module docs).

    ``v`` need not be unit length. The letters are ordered by weight ``|v_k|``; the second is
    named when its weight is at least ``ratio`` times the first's (ties keep x, y, z order).
    """
    v = np.asarray(v, dtype=np.float64).reshape(3)
    w = np.abs(v)
    if not np.all(np.isfinite(v)) or w.max() == 0:
        raise ValueError(f"direction {v.tolist()} has no orientation")
    order = np.argsort(-w, kind="stable")
    keep = [order[0]] + [k for k in order[1:2] if w[k] >= ratio * w[order[0]] and w[k] > 0]
    return "".join(AXIS_LETTERS[k][0 if v[k] > 0 else 1] for k in keep)


def screen_axes(camera, model: np.ndarray, size=(512, 512)) -> tuple[np.ndarray, np.ndarray]:
    """The screen's right and up vectors in world (LPS) space: rows 0 and 1 of the view matrix."""
    view, _, _ = camera.matrices(np.asarray(model, dtype=np.float64), int(size[0]), int(size[1]))
    return view[0, :3].copy(), view[1, :3].copy()


def edge_labels(camera, model: np.ndarray, size=(512, 512), ratio: float = OBLIQUE_RATIO) -> EdgeLabels:
    """The labels of the image's right, left, top and bottom edges for ``camera`` and a volume of
    model matrix ``model`` (:func:`mrviewer.camera.model_matrix`)."""
    r, u = screen_axes(camera, model, size)
    return EdgeLabels(direction_letters(r, ratio), direction_letters(-r, ratio),
                      direction_letters(u, ratio), direction_letters(-u, ratio))


def volume_edge_labels(camera, volume, size=(512, 512)) -> EdgeLabels:
    """:func:`edge_labels` for a :class:`~mrviewer.volume.Volume` (its model matrix from its affine)."""
    from .camera import model_matrix
    return edge_labels(camera, model_matrix(volume.shape_xyz, volume.affine), size)


# -- drawing -------------------------------------------------------------------------------------
#: Text colour and outline colour (RGB in [0, 1]).
TEXT_RGB = (1.0, 1.0, 1.0)
OUTLINE_RGB = (0.0, 0.0, 0.0)


def label_font_px(width: int, height: int) -> int:
    """Font size for labels on a ``width`` x ``height`` image: 1/16 of the shorter side, 10..48 px."""
    return int(np.clip(round(min(width, height) / 16), 10, 48))


def _font(px: int):
    from PIL import ImageFont
    return ImageFont.load_default(size=px)


def text_masks(size, items, font_px: int, outline_px: int):
    """Coverage masks (float32 in [0, 1], (H, W)) of ``items`` — ``(text, anchor, (x, y))`` with
    Pillow's anchors — as text fill and as fill plus outline (Pillow's text stroke)."""
    from PIL import Image, ImageDraw
    w, h = int(size[0]), int(size[1])
    font = _font(font_px)
    fill = Image.new("L", (w, h), 0)
    outline = Image.new("L", (w, h), 0)
    df, do = ImageDraw.Draw(fill), ImageDraw.Draw(outline)
    for text, anchor, xy in items:
        df.text(xy, text, fill=255, font=font, anchor=anchor)
        do.text(xy, text, fill=255, font=font, anchor=anchor, stroke_width=outline_px, stroke_fill=255)
    return (np.asarray(fill, dtype=np.float32) / 255.0, np.asarray(outline, dtype=np.float32) / 255.0)


def composite_text(img: np.ndarray, fill: np.ndarray, outline: np.ndarray,
                   text_rgb=TEXT_RGB, outline_rgb=OUTLINE_RGB) -> np.ndarray:
    """``img`` (H, W, 4 float, premultiplied as the ray caster's) with the outline, then the text,
    laid over it by the over operator: ``c = c_text m + c (1 - m)``, ``a = m + a (1 - m)``."""
    out = np.array(img, dtype=np.float32, copy=True)
    for mask, rgb in ((outline, outline_rgb), (fill, text_rgb)):
        m = mask[..., None]
        out[..., :3] = np.asarray(rgb, np.float32) * m + out[..., :3] * (1.0 - m)
        out[..., 3:4] = m + out[..., 3:4] * (1.0 - m)
    return out


def label_positions(width: int, height: int, margin: int) -> dict:
    """Pillow anchor and position of each edge's label: centred on the edge, ``margin`` px inside."""
    return {"right": ("rm", (width - 1 - margin, height / 2)), "left": ("lm", (margin, height / 2)),
            "top": ("mt", (width / 2, margin)), "bottom": ("mb", (width / 2, height - 1 - margin))}


def draw_labels(img: np.ndarray, labels: EdgeLabels, font_px: int | None = None) -> np.ndarray:
    """A copy of the RGBA float image ``img`` (H, W, 4) with ``labels`` at its four edges.

    White text with a dark outline of ``font_px / 8`` (at least 1 px), ``font_px``
    (default :func:`label_font_px`) high, centred on each edge.
    """
    h, w = img.shape[:2]
    px = int(font_px or label_font_px(w, h))
    outline_px = max(1, round(px / 8))
    pos = label_positions(w, h, margin=outline_px + max(2, px // 4))
    items = [(getattr(labels, e), *pos[e]) for e in EDGES]
    fill, outline = text_masks((w, h), items, px, outline_px)
    return composite_text(img, fill, outline)
