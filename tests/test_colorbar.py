"""The colour bar (mrviewer.colorbar): its size, the value range it shows, and its pixels read back
against the TF: the colour strip against ``tf.evaluate``, the opacity curve against ``tf.opacity_at``,
the fill under the curve against the TF's colour; a grey window's strip against ``Window.apply``."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mrviewer.colorbar import (MIN_WIDTH, PAD, append_legend, legend, legend_function, legend_size, value_range,
                               volume_legend)
from mrviewer.transfer import load_preset
from mrviewer.transfer.model import TransferFunction
from mrviewer.windowing import Window

#: A TF with a rising and a falling ramp, an opacity plateau of 0.8 (below the curve plot's top, so
#: the background shows above it everywhere) and colours changing inside the ramps.
TF = TransferFunction.from_points("test", [[-1000, 0.1, 0.1, 0.9, 0.0], [0, 0.1, 0.1, 0.9, 0.0],
                                           [200, 0.9, 0.2, 0.1, 0.8], [600, 0.9, 0.9, 0.2, 0.8],
                                           [900, 1.0, 1.0, 1.0, 0.1], [3000, 1.0, 1.0, 1.0, 0.1]])
#: Colour levels are 8-bit in the Agg buffer: 1/255 measured at the strip's inner pixels; 1.5/255 allowed.
COLOR_TOL = 1.5 / 255


def inner(box):
    """The box less its one-pixel border (where the plots' frames are drawn)."""
    x0, y0, x1, y1 = box
    return x0 + 1, y0 + 1, x1 - 1, y1 - 1


def test_value_range_is_where_the_visible_tf_changes_padded():
    # bone: constant (transparent) below 150 HU and constant above 1500 HU
    lo, hi = value_range(load_preset("bone"), -1024, 3071)
    assert (lo, hi) == pytest.approx((150 - PAD * 1350, 1500 + PAD * 1350))
    # CT-Bone: changes from -16.4 HU to its last point at 3071, which the volume's range clips
    lo, hi = value_range(load_preset("CT-Bone"), -1024, 3071)
    span = 3071 + 16.4458
    assert lo == pytest.approx(-16.4458 - PAD * span) and hi == 3071
    # a volume whose range holds only part of the TF: clipped to it
    assert value_range(TF, 100, 400) == (100, 400)
    w = Window(40, 400)
    assert value_range(w, -1024, 3071) == pytest.approx((-160 - PAD * 400, 240 + PAD * 400))


def test_legend_has_the_asked_size_and_boxes_inside_it():
    leg = legend(TF, -1024, 3071, (400, 130), unit="HU")
    assert leg.image.shape == (130, 400, 4) and leg.image.dtype == np.float32
    for x0, y0, x1, y1 in (leg.curve_box, leg.strip_box):
        assert 0 < x0 < x1 < 400 and 0 < y0 < y1 < 130
    assert leg.curve_box[3] <= leg.strip_box[1]            # the strip under the curve
    assert legend_size(100) == (MIN_WIDTH, 84) and legend_size(1000) == (1000, 300)


@pytest.mark.parametrize("background", [(0.0, 0.0, 0.0, 1.0), (1.0, 1.0, 1.0, 1.0)])
def test_colour_strip_matches_the_tf(background):
    leg = legend(TF, -1024, 3071, (420, 140), unit="HU", background=background)
    x0, y0, x1, y1 = inner(leg.strip_box)
    values = leg.column_values()[1:-1]
    expected = TF.evaluate(values)[:, :3]
    strip = leg.image[y0:y1, x0:x1, :3]
    assert np.abs(strip - expected[None]).max() <= COLOR_TOL


def test_opacity_curve_and_its_fill_are_drawn_where_the_tf_says():
    leg = legend(TF, -1024, 3071, (420, 160), unit="HU")
    img = leg.image
    x0, y0, x1, y1 = inner(leg.curve_box)
    values = leg.column_values()[1:-1]
    alpha = TF.opacity_at(values)
    face = img[y0 + 1, x0 + 1, :3]                        # above the plateau of 0.8: the plot's background
    differs = np.any(np.abs(img[y0:y1, x0:x1, :3] - face) > 2 / 255, axis=2)     # (rows, columns)
    top = np.argmax(differs, axis=0) + y0                  # per column: the first row the curve marks
    expected = leg.curve_row(alpha)
    # The line is 1.2 px wide and antialiased, so its first marked row lies above the curve's own row: by
    # 0.6-0.8 px on the plateaus and up to 1.93 px on the steep ramps (the line's vertical thickness there is
    # 1.2 px / cos(slope)), measured; 3 px allowed. Against another TF's curve (bone) the rows differ by 49 px.
    shown = alpha > 0.05                                   # at opacity ~0 the line runs along the plot's frame
    assert np.abs(top - expected)[shown].max() <= 3.0
    # The fill under the curve has the TF's colour: 4 px under the line, where the curve is high enough.
    cols = np.flatnonzero(shown & (leg.curve_row(alpha) + 4 < y1 - 1))
    fill = img[np.ceil(expected[cols]).astype(int) + 4, x0 + cols, :3]
    assert np.abs(fill - TF.evaluate(values[cols])[:, :3]).max() <= COLOR_TOL


def test_grey_window_legend():
    w = Window(level=40, width=400)
    leg = legend(w, -1024, 3071, (300, 110), unit="HU")
    x0, y0, x1, y1 = inner(leg.strip_box)
    grey = w.apply(leg.column_values()[1:-1])
    strip = leg.image[y0:y1, x0:x1, :3]
    assert np.abs(strip - grey[None, :, None]).max() <= COLOR_TOL
    assert leg.lo < w.lo < w.hi < leg.hi


def test_legend_function_picks_the_window_of_grey_projections():
    w = Window(100, 50)
    assert legend_function(TF, None) is TF
    assert legend_function(TF, SimpleNamespace(blend="composite", window=w, colors="grey")) is TF
    assert legend_function(TF, SimpleNamespace(blend="mip", window=w, colors="grey")) is w
    assert legend_function(TF, SimpleNamespace(blend="mip", window=w, colors="tf")) is TF


def test_append_legend_under_an_image_and_text_contrasts_with_the_background():
    from mrviewer.volume import Volume
    vol = Volume(np.linspace(-1000, 2000, 8 ** 3, dtype=np.float32).reshape(8, 8, 8), (1, 1, 1), unit="HU")
    for bg, dark_text in (((0, 0, 0, 1), False), ((1, 1, 1, 1), True)):
        img = np.zeros((50, 120, 4), np.float32)
        img[..., 3] = 1
        leg = volume_legend(TF, vol, 120, background=bg)
        out = append_legend(img, leg, bg)
        lw, lh = legend_size(120)
        assert leg.image.shape[:2] == (lh, lw)
        assert out.shape == (50 + lh, max(120, lw), 4)
        ox = (lw - 120) // 2
        assert np.array_equal(out[:50, ox:ox + 120], img)
        assert np.all(out[:50, :ox, :3] == bg[0])             # the sides of a narrow image: the background
        below = leg.image[leg.strip_box[3] + 3:, :, :3].mean(axis=2)     # the tick labels and the unit
        ink = below.min() if dark_text else below.max()
        assert (ink < 0.2) if dark_text else (ink > 0.8)
