"""The viewer's MPR panes (mrviewer.viewer.mpr_panes) without a window: the column's layout, the
linked cursor through the mouse handlers' logic, the planes' outlines in 3-D, the textures
(headless GL)."""
from __future__ import annotations

import numpy as np
import pytest

from mrviewer import mpr
from mrviewer.windowing import Window
from tests.phantoms import LEFT
from tests.test_mpr import centroid, stored


def test_panes_layout_hit_and_linked_cursor():
    from mrviewer.viewer.mpr_panes import PANE_ORDER, MprState, strip_width
    vol = stored((1, 0, 1), (2, 0, 1), spacing=(0.8, 1.0, 1.5))
    s = MprState(vol)
    assert s.width(1280, 800, 390) == 0                     # hidden: no column
    s.shown = True
    w = s.width(1280, 800, 390)
    assert w == strip_width(1280, 800, 390) == 266
    panes = s.layout(500, w, 800)
    for n, p in enumerate(PANE_ORDER):                      # stacked top to bottom, each a third
        rx, ry, rw, rh = panes[p]["rect"]
        assert (rx, rw) == (500, w) and ry == pytest.approx(n * 800 / 3) and rh == pytest.approx(800 / 3)
        ix, iy, iw, ih = panes[p]["image"]
        assert rx <= ix and ix + iw <= rx + rw + 1e-9 and ry <= iy and iy + ih <= ry + rh + 1e-9
        g = s.geoms[p]
        assert iw / ih == pytest.approx(g.native_shape[1] * g.pixel_mm[1] / (g.native_shape[0] * g.pixel_mm[0]))
        hp, u, v = s.hit(*s.image_point(p, 0.3, 0.6))
        assert hp == p and (u, v) == pytest.approx((0.3, 0.6))
    assert s.hit(100, 100) is None
    # a left click on the LEFT marker in the axial slice: the cursor is in the marker, the axial
    # slice stays, the coronal and sagittal slices go through it
    k = s.indices["axial"]
    img = mpr.slice_values(vol, "axial", k)
    u, v = centroid(img == LEFT)
    before = dict(s.indices)
    assert s.press(*s.image_point("axial", u, v), left=True)
    assert s.cursor_value() == LEFT and s.indices["axial"] == before["axial"]
    assert s.indices["sagittal"] > before["sagittal"]       # the patient's left: a higher sagittal index
    cu, cv = s.geoms["axial"].fraction_of(s.cursor_voxel())
    h, wpx = s.geoms["axial"].native_shape
    assert abs(cu - u) * wpx <= 0.5 + 1e-9 and abs(cv - v) * h <= 0.5 + 1e-9   # the crosshair is at the click
    # dragging to the image's centre takes the cursor to the central voxel
    assert s.drag(*s.image_point("axial", 0.5, 0.5)) and s.release_mouse() and not s.release_mouse()
    assert s.indices["sagittal"] == int(np.rint(0.5 * s.geoms["sagittal"].count - 0.5))
    assert s.indices["coronal"] == int(np.rint(0.5 * s.geoms["coronal"].count - 0.5))
    assert not s.drag(0, 0)                                  # no drag after the release
    # the wheel over the coronal slice steps it; over the 3-D view it does nothing here
    s.hover(*s.image_point("coronal", 0.5, 0.5))
    c = s.indices["coronal"]
    assert s.scroll(2.0) and s.indices["coronal"] == c + 2
    assert s.scroll(-1.0) and s.indices["coronal"] == c + 1
    s.hover(10, 10)
    assert not s.scroll(1.0)
    # a right drag: 128 px right doubles the width, 256 px down raises the level by one width
    w0 = s.window
    x, y = s.image_point("sagittal", 0.5, 0.5)
    assert s.press(x, y, left=False) and s.drag(x + 128, y + 256) and s.release_mouse()
    assert s.window.width == pytest.approx(2 * w0.width) and s.window.level == pytest.approx(w0.level + w0.width)
    st = s.state()
    assert st["shown"] and set(st["panes"]) == set(PANE_ORDER) and st["cursor_value"] == s.cursor_value()
    # view --window W --level L: either one alone keeps the default's other
    s.set_window_from(300.0, None)
    assert (s.window.width, s.window.level) == (300.0, s.auto_window.level)
    s.set_window_from(None, -600.0)
    assert (s.window.width, s.window.level) == (s.auto_window.width, -600.0)


def test_plane_outlines_project_as_the_camera_sees_them():
    """From the anterior view (azimuth 0) the patient's left is on the image's right: the leftmost
    sagittal plane projects right of the centre, the rightmost left of it; the axial plane through
    the centre is seen edge-on (its corners on the middle row), the top one above it."""
    from mrviewer.camera import Camera, model_matrix
    from mrviewer.viewer.mpr_panes import plane_outline, project
    vol = stored((0, 1, 1), (1, 2, 0), shape_xyz=(40, 48, 55))      # an odd count: a slice through the centre
    axes = mpr.patient_axes(vol)
    model = model_matrix(vol.shape_xyz, vol.affine)
    area = (300, 200)
    last = axes.dims[0] - 1
    left = project(plane_outline(vol, axes, "sagittal", last), Camera(), model, area)
    right = project(plane_outline(vol, axes, "sagittal", 0), Camera(), model, area)
    assert np.all(left[:, 0] > 150) and np.all(right[:, 0] < 150)
    g = mpr.slice_geometry(vol, "axial", axes)
    ax = project(plane_outline(vol, axes, "axial", g.count // 2), Camera(), model, area)
    assert np.allclose(ax[:, 1], 100.0, atol=1e-6)
    top = project(plane_outline(vol, axes, "axial", g.count - 1), Camera(), model, area)
    assert np.all(top[:, 1] < 100.0)
    assert project(plane_outline(vol, axes, "axial", 0), Camera(elevation=90.0), model, area) is not None


def test_pane_textures_hold_the_windowed_slices(gl_ctx):
    """Each plane's R8 texture holds its native slice through the window as 8 bits (shown grey by
    the RRR1 swizzle); only a slice whose index or window changed is uploaded again."""
    from mrviewer.images import to_uint8
    from mrviewer.viewer.mpr_panes import PANE_ORDER, MprPanes
    vol = stored((1, 1, 0), (2, 0, 1), spacing=(0.8, 1.0, 1.5))
    panes = MprPanes(gl_ctx, vol)
    try:
        assert panes.update() > 0 and panes.uploads == 3
        for p in PANE_ORDER:
            g = panes.geoms[p]
            tex = panes.textures[p]
            rows, cols = g.native_shape
            assert tex.size == (cols, rows) and tex.components == 1 and tex.swizzle == "RRR1"
            got = np.frombuffer(tex.read(alignment=1), dtype=np.uint8).reshape(rows, cols)
            expect = to_uint8(panes.window.apply(mpr.native_slice(vol, g, panes.indices[p])))
            assert np.array_equal(got, expect), p
        assert panes.update() == 0.0 and panes.uploads == 3
        panes.set_index("coronal", 3)
        panes.update()
        assert panes.uploads == 4
        panes.set_window(Window(550.0, 900.0))
        panes.update()
        assert panes.uploads == 7
    finally:
        panes.release()
    assert panes.textures == {}
