"""Transfer functions: interpolation, LUT texel mapping, visibility, bins, presets, eq. 3.1."""
from __future__ import annotations

import json
import math
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from mrviewer.errors import InputError
from mrviewer.resources import presets_dir
from mrviewer.transfer import (SLICER_XML, TransferFunction, bin_index, correct_opacity,
                               list_presets, load_preset, load_slicer_presets)

XML = presets_dir() / SLICER_XML


def tf_op(points, name="t"):
    """A TF with the given (value, alpha) opacity points and grey colour."""
    pts = np.asarray(points, dtype=float)
    color = np.column_stack([pts[:, 0], np.full(len(pts), 0.5), np.full(len(pts), 0.5), np.full(len(pts), 0.5)])
    return TransferFunction(name, color=color, opacity=pts)


# --- evaluate ------------------------------------------------------------------------------
def test_evaluate_hand_values():
    tf = TransferFunction("t", color=[[0, 0, 0, 0], [100, 1, 0.5, 0.25]],
                          opacity=[[10, 0.0], [20, 1.0], [40, 0.5]])
    rgba = tf.evaluate([-5, 0, 25, 50, 100, 200, 15, 30, 40])
    assert rgba.dtype == np.float32 and rgba.shape == (9, 4)
    exp_rgb = [[0, 0, 0], [0, 0, 0], [0.25, 0.125, 0.0625], [0.5, 0.25, 0.125], [1, 0.5, 0.25],
               [1, 0.5, 0.25], [0.15, 0.075, 0.0375], [0.3, 0.15, 0.075], [0.4, 0.2, 0.1]]
    exp_a = [0, 0, 0.875, 0.5, 0.5, 0.5, 0.5, 0.75, 0.5]
    np.testing.assert_allclose(rgba[:, :3], exp_rgb, atol=1e-6)
    np.testing.assert_allclose(rgba[:, 3], exp_a, atol=1e-6)
    # matches np.interp where values are strictly ascending
    x = np.linspace(-50, 150, 401)
    np.testing.assert_allclose(tf.evaluate(x)[:, 3], np.interp(x, tf.opacity[:, 0], tf.opacity[:, 1]), atol=1e-7)
    # shape is kept
    assert tf.evaluate(np.zeros((2, 3))).shape == (2, 3, 4)


def test_from_points_and_jump_is_right_continuous():
    tf = TransferFunction.from_points("j", [[0, 1, 0, 0, 0.0], [10, 1, 0, 0, 0.0],
                                            [10, 0, 1, 0, 0.6], [20, 0, 0, 1, 0.6]])
    assert tf.color.shape == (4, 4) and tf.opacity.shape == (4, 2)
    a = tf.evaluate([9.999, 10, 10.001])
    np.testing.assert_allclose(a[:, 3], [0, 0.6, 0.6], atol=1e-6)
    np.testing.assert_allclose(a[1, :3], [0, 1, 0])
    assert tf.positive_intervals_detailed() == [(10.0, math.inf, True)]
    assert tf.visible([0, 10, 0], [9.99, 12, 10]).tolist() == [False, True, True]


def test_single_point_is_constant():
    tf = TransferFunction.from_points("c", [[5, 0.1, 0.2, 0.3, 0.4]])
    np.testing.assert_allclose(tf.evaluate([-1e9, 5, 1e9])[:, 3], 0.4, atol=1e-7)
    assert tf.positive_intervals() == [(-math.inf, math.inf)]


# --- lut -----------------------------------------------------------------------------------
def test_lut_texel_centres():
    tf = TransferFunction.from_points("r", [[0, 0, 0, 0, 0], [1000, 1, 1, 1, 1]])
    size = 8
    lut = tf.lut(0, 1000, size)
    assert lut.shape == (8, 4) and lut.dtype == np.float32
    centres = (np.arange(size) + 0.5) / size * 1000
    np.testing.assert_allclose(lut[:, 3], centres / 1000, atol=1e-6)
    np.testing.assert_allclose(lut, tf.evaluate(centres))
    # emulate GL_LINEAR + CLAMP_TO_EDGE at s = (v - vmin)/(vmax - vmin): between texel centres
    # it reproduces the (linear) TF exactly.
    v = np.linspace(centres[0], centres[-1], 57)
    s = v / 1000
    t = s * size - 0.5
    i0 = np.clip(np.floor(t).astype(int), 0, size - 1)
    i1 = np.clip(i0 + 1, 0, size - 1)
    f = t - np.floor(t)
    gl = lut[i0, 3] * (1 - f) + lut[i1, 3] * f
    np.testing.assert_allclose(gl, tf.evaluate(v)[:, 3], atol=1e-6)


def test_lut_step_correction():
    tf = TransferFunction.from_points("r", [[0, 0, 0, 0, 0.5], [10, 1, 1, 1, 0.5]], unit_distance_mm=2.0)
    lut = tf.lut(0, 10, 4, step_mm=1.0)
    np.testing.assert_allclose(lut[:, 3], 1 - 0.5 ** 0.5, atol=1e-6)


# --- positive_intervals / visible ------------------------------------------------------------
def test_intervals_ramp_plateau_and_gaps():
    tf = tf_op([[-1000, 0], [0, 0], [100, 0.5], [200, 0.5], [300, 0], [400, 0], [500, 0.2], [600, 0]])
    assert tf.positive_intervals() == [(0.0, 300.0), (400.0, 600.0)]
    mins = np.array([-50, -50, 300, 300, 250, 600, 590, 150, -2000, 0, 299.9])
    maxs = np.array([0, 0.001, 400, 400.5, 260, 900, 700, 160, 2000, 0, 300])
    exp = [False, True, False, True, True, False, True, True, True, False, True]
    assert tf.visible(mins, maxs).tolist() == exp
    # scalar and broadcasting
    assert tf.visible(0, 0).shape == ()
    assert tf.visible(np.zeros((2, 3)), 50).shape == (2, 3)


def test_intervals_touching_at_a_zero():
    tf = tf_op([[0, 0], [10, 1], [20, 0], [30, 1]])
    assert tf.positive_intervals() == [(0.0, 20.0), (20.0, math.inf)]
    assert tf.visible([20, 19, 20, -5], [20, 20, 20.5, 0]).tolist() == [False, True, True, False]


def test_end_clamped_opacity():
    tf = tf_op([[-500, 0.3], [-400, 0]])  # like Slicer's CT-Air: positive below the first point
    assert tf.positive_intervals() == [(-math.inf, -400.0)]
    assert tf.visible([-3000, -400, -401], [-2000, 100, -400]).tolist() == [True, False, True]
    tf2 = tf_op([[100, 0], [200, 0.1]])
    assert tf2.positive_intervals() == [(100.0, math.inf)]
    assert tf2.visible([5000, -10], [6000, 100]).tolist() == [True, False]
    assert tf_op([[0, 0], [1, 0]]).positive_intervals() == []
    assert not tf_op([[0, 0], [1, 0]]).visible([-1e9], [1e9])[0]


def test_visible_integer_blocks_and_nan():
    tf = load_preset("CT-Bone")  # opacity ramps from 0 at -16.4458 HU
    mins = np.array([-1024, -1024, -17, -16], dtype=np.int16)
    maxs = np.array([-17, -16, -17, -16], dtype=np.int16)
    assert tf.visible(mins, maxs).tolist() == [False, True, False, True]
    assert not tf.visible(np.nan, 100.0)


def test_visible_matches_brute_force():
    rng = np.random.default_rng(1)
    tf = tf_op([[-100, 0], [-50, 0], [-20, 0.3], [0, 0], [10, 0], [10, 0.2], [30, 0.2], [40, 0], [60, 0]])
    grid = np.arange(-120, 81)  # integer values: blocks of integer data
    pos = tf.opacity_at(grid) > 0
    lo = rng.integers(-120, 81, 500)
    hi = np.minimum(lo + rng.integers(0, 30, 500), 80)
    brute = np.array([pos[(grid >= a) & (grid <= b)].any() for a, b in zip(lo, hi)])
    vis = tf.visible(lo, hi)
    assert np.all(vis[brute])  # never hides a block with a visible value
    # where visible() says yes but no integer is positive, a real value in between is
    fine = np.linspace(-120, 80, 20001)
    fpos = tf.opacity_at(fine) > 0
    for a, b in zip(lo[vis & ~brute], hi[vis & ~brute]):
        assert fpos[(fine > a) & (fine < b)].any()


# --- opaque_bins / bin_index -----------------------------------------------------------------
def test_opaque_bins_matches_brute_force():
    tf = tf_op([[-1000, 0], [-600, 0], [-599, 0.15], [-400, 0.15], [-399, 0], [100, 0], [100, 0.4],
                [250, 0.4], [260, 0]])
    vmin, vmax, nbins = -1024.0, 3071.0, 1024
    bins = tf.opaque_bins(vmin, vmax, nbins)
    assert bins.shape == (nbins,) and bins.dtype == bool
    # brute force: a fine grid plus every control value and bin edge, binned with bin_index
    w = (vmax - vmin) / nbins
    edges = vmin + np.arange(nbins + 1) * w
    x = np.unique(np.r_[np.linspace(vmin, vmax, 400001), edges, tf.opacity[:, 0],
                        np.nextafter(tf.opacity[:, 0], np.inf), np.nextafter(tf.opacity[:, 0], -np.inf)])
    x = x[(x >= vmin) & (x <= vmax)]
    brute = np.zeros(nbins, dtype=bool)
    brute[bin_index(x[tf.opacity_at(x) > 0], vmin, vmax, nbins)] = True
    np.testing.assert_array_equal(bins, brute)
    # the last bin includes vmax
    tf_end = tf_op([[0, 0], [10, 0], [10, 1]])
    assert tf_end.opaque_bins(-10, 10, 4).tolist() == [False, False, False, True]
    tf_gap = tf_op([[0, 0], [10, 0], [10.5, 1]])
    assert tf_gap.opaque_bins(-10, 10, 4).tolist() == [False, False, False, False]
    # extend_ends counts values beyond [vmin, vmax] in the end bins (bin_index clamps them)
    tf_low = tf_op([[-2000, 0.5], [-1500, 0]])
    assert not tf_low.opaque_bins(-1024, 3071, 16).any()
    assert tf_low.opaque_bins(-1024, 3071, 16, extend_ends=True).tolist() == [True] + [False] * 15


def _positive_somewhere(tf, a, b, b_closed):
    """Brute force: is the opacity > 0 at some value of [a, b] (b_closed) or [a, b)? Exact for a
    piecewise-linear TF: it is linear between consecutive candidates (a, b, every control value
    inside), so it is positive in such an open gap iff it is positive at the gap's midpoint."""
    xs = tf.opacity[:, 0]
    cand = np.unique(np.r_[a, b, xs[(xs > a) & (xs < b)]])
    probe = np.r_[cand if b_closed else cand[cand < b], (cand[:-1] + cand[1:]) / 2]
    return bool(np.any(tf.opacity_at(probe) > 0))


@pytest.mark.parametrize("points", [
    [[-100, 0], [-50, 0], [-20, 0.3], [0, 0], [10, 0], [10, 0.2], [30, 0.2], [40, 0], [60, 0]],  # ramps, jump
    [[0, 0], [10, 1], [20, 0], [30, 1]],                  # intervals touching at a zero, open to +inf
    [[-500, 0.3], [-400, 0]],                             # positive below the first point
    [[5, 0], [5, 0.5], [5, 0], [15, 0]],                  # a positive point only (duplicates)
    [[0, 0], [0, 1], [20, 1], [20, 0], [20, 0.5], [25, 0]],
    [[0, 0], [1, 0]],                                     # never visible
    [[7, 0.4]],                                           # one point: visible everywhere
])
def test_visible_and_opaque_bins_share_one_search_and_match_brute_force(points):
    """visible() and opaque_bins() (both on TransferFunction._meets_positive) against brute force."""
    tf = tf_op(points)
    xs = np.unique(np.r_[tf.opacity[:, 0], -600, 100])
    cand = np.r_[xs, xs - 1e-6, xs + 1e-6, (xs[:-1] + xs[1:]) / 2]  # (nextafter(0) would underflow opacity_at)
    rng = np.random.default_rng(7)
    lo, hi = rng.choice(cand, 400), rng.choice(cand, 400)
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    brute = [_positive_somewhere(tf, a, b, True) for a, b in zip(lo, hi)]
    assert tf.visible(lo, hi).tolist() == brute
    assert not tf.visible(hi[hi > lo], lo[hi > lo]).any()  # empty ranges (max < min)
    for vmin, vmax, nbins in [(-600.0, 100.0, 70), (-30.0, 30.0, 12), (0.0, 20.0, 4), (-3.0, 17.0, 1)]:
        w = (vmax - vmin) / nbins
        edges = vmin + np.arange(nbins + 1) * w
        edges[-1] = vmax
        below, above = min(vmin, xs[0]) - 1, max(vmax, xs[-1]) + 1  # beyond the control points: constant
        for extend in (False, True):
            exp = [_positive_somewhere(tf, below if extend and k == 0 else edges[k],
                                       above if extend and k == nbins - 1 else edges[k + 1], k == nbins - 1)
                   for k in range(nbins)]
            assert tf.opaque_bins(vmin, vmax, nbins, extend_ends=extend).tolist() == exp, (vmin, vmax, nbins, extend)


def test_bin_index_edges_and_dtypes():
    vmin, vmax, n = -1024, 3071, 1024
    v = np.array([-1024, -1023, 3070, 3071, -3000, 30000, 0], dtype=np.int16)
    k = bin_index(v, vmin, vmax, n)
    assert k.dtype.kind == "i" and k.shape == v.shape
    expected = np.clip((v.astype(np.int64) - vmin) * n // (vmax - vmin), 0, n - 1)
    np.testing.assert_array_equal(k, expected)
    assert k[0] == 0 and k[3] == n - 1 and k[4] == 0 and k[5] == n - 1
    # exactly on an edge: value vmin + k*w goes to bin k
    assert bin_index(np.array([0, 4, 8, 12, 15, 16], np.int16), 0, 16, 4).tolist() == [0, 1, 2, 3, 3, 3]
    # float input agrees with integer input, and with the bin definition
    f = np.linspace(vmin, vmax, 10007).astype(np.float32)
    kf = bin_index(f, vmin, vmax, n)
    exact = np.clip(np.floor((f.astype(np.float64) - vmin) / ((vmax - vmin) / n)), 0, n - 1)
    assert np.mean(kf == exact) > 0.999 and np.all(np.abs(kf - exact) <= 1)
    # other integer types, 3-D, non-contiguous, constant range
    vol = np.arange(-1024, 3072, dtype=np.int16).reshape(4, 32, 32)
    np.testing.assert_array_equal(bin_index(vol, vmin, vmax, n),
                                  bin_index(vol.astype(np.int32), vmin, vmax, n))
    np.testing.assert_array_equal(bin_index(vol[:, ::2, 1::3], vmin, vmax, n),
                                  bin_index(vol, vmin, vmax, n)[:, ::2, 1::3])
    assert bin_index(np.array([0, 255], np.uint8), 0, 255, 256).tolist() == [0, 255]
    assert not bin_index(np.array([5, 5], np.int16), 5, 5).any()
    with pytest.raises(ValueError):
        bin_index(v, 10, 0)


def test_bin_index_int16_chunked_large():
    # more than one chunk, and the int path makes no float64 copy (checked via the result only)
    v = np.random.default_rng(0).integers(-1024, 3072, size=(3_000_000,), dtype=np.int16)
    k = bin_index(v, -1024, 3071)
    np.testing.assert_array_equal(k, (v.astype(np.int64) + 1024) * 1024 // 4095 - ((v == 3071)))


# --- eq. 3.1 --------------------------------------------------------------------------------
def test_correct_opacity():
    a = np.array([0.0, 0.1, 0.5, 0.9, 1.0], dtype=np.float32)
    np.testing.assert_allclose(correct_opacity(a, 1.0, 1.0), a, atol=1e-7)
    np.testing.assert_allclose(correct_opacity(a, 2.5, 2.5), a, atol=1e-7)
    half = correct_opacity(a, 0.5, 1.0)
    assert half.dtype == np.float32
    # two half steps composite to one full step: 1 - (1 - h)^2 == a
    np.testing.assert_allclose(1 - (1 - half.astype(np.float64)) ** 2, a, atol=1e-6)
    assert correct_opacity(0.5, 2.0, 1.0) == pytest.approx(0.75)
    assert correct_opacity(1.0, 0.01) == 1.0
    assert correct_opacity(0.3, 0.0) == 0.0


# --- Slicer XML -----------------------------------------------------------------------------
def test_every_slicer_preset_parses_with_counts():
    presets = load_slicer_presets(XML)
    root = ET.parse(XML).getroot()
    elems = list(root.iter("VolumeProperty"))
    assert len(presets) == len(elems) >= 25
    for el in elems:
        tf = presets[el.get("name")]
        n_op = int(el.get("scalarOpacity").split()[0])
        n_col = int(el.get("colorTransfer").split()[0])
        assert tf.opacity.size == n_op and tf.color.size == n_col
        assert tf.unit_distance_mm == 1.0 and tf.source == "3D Slicer presets"
        assert tf.specular_power == float(el.get("specularPower"))
        assert tf.shade == (el.get("shade") == "1")


def test_ct_aaa_equals_xml_values():
    el = next(e for e in ET.parse(XML).getroot().iter("VolumeProperty") if e.get("name") == "CT-AAA")
    op = np.array(el.get("scalarOpacity").split()[1:], float).reshape(-1, 2)
    col = np.array(el.get("colorTransfer").split()[1:], float).reshape(-1, 4)
    tf = load_preset("CT-AAA")
    np.testing.assert_array_equal(tf.opacity, op)
    np.testing.assert_array_equal(tf.color, col)
    assert (tf.ambient, tf.diffuse, tf.specular, tf.specular_power, tf.shade) == (0.1, 0.9, 0.2, 10.0, True)
    assert tf.same_function(load_slicer_presets(XML)["CT-AAA"])
    assert load_preset("ct-aaa").same_function(tf)


def test_malformed_slicer_file(tmp_path):
    p = tmp_path / "bad.xml"
    p.write_text('<MRML><VolumeProperty name="X" scalarOpacity="4 0 0 1" colorTransfer="4 0 1 1 1"/></MRML>')
    with pytest.raises(InputError, match=r"bad\.xml.*'X'.*4 numbers but 3"):
        load_slicer_presets(p)


# --- JSON presets ---------------------------------------------------------------------------
def test_json_presets_load_and_show_something():
    files = sorted(presets_dir().glob("*.json"))
    names = {f.stem for f in files}
    assert {"bone", "skin", "dense-bone", "air", "CT-Muscle", "CT-AAA", "CT-Lung", "MR-Default"} <= names
    for f in files:
        tf = load_preset(f.stem)
        assert tf.name == f.stem
        assert tf.positive_intervals(), f
        assert tf.unit_distance_mm > 0
        # round trip
        assert TransferFunction.from_json_dict(json.loads(json.dumps(tf.to_json_dict()))) == tf
        assert load_preset(str(f)) == tf


def test_thesis_presets_hu_ranges():
    air = load_preset("air")
    assert air.opacity_at(-970) == 0 and not air.visible(-3024, -970)
    assert np.all(air.opacity_at(np.arange(-950, -400)) > 0)
    assert air.opacity_at(-300) == 0
    bone = load_preset("bone")
    assert bone.opacity_at(100) == 0 and bone.opacity_at(1500) > 0.5
    dense = load_preset("dense-bone")
    assert dense.opacity_at(500) == 0 and dense.opacity_at(700) > 0.5
    skin = load_preset("skin")
    assert skin.opacity_at(-600) == 0 and skin.opacity_at(0) > 0.3
    for tf in (air, bone, dense, skin):  # outside air and padding stay invisible
        assert not tf.visible(-3024, -1000)


def test_list_presets():
    rows = list_presets()
    names = [r[0] for r in rows]
    assert names.index("bone") < names.index("CT-Bone")
    assert len(names) == len({n.lower() for n in names})  # JSON versions shadow Slicer's
    assert "CT-Cardiac3" in names and "CT-AAA" in names
    src = dict((r[0], r[1]) for r in rows)
    assert src["bone"] == "mrviewer" and src["CT-Bone"] == "3D Slicer presets"
    assert dict((r[0], r[2]) for r in rows)["MR-Default"] == "MR"


def test_unknown_preset_suggests():
    with pytest.raises(InputError) as ei:
        load_preset("CT-Bonez")
    msg = str(ei.value)
    assert "\n" not in msg
    assert re.match(r"unknown preset 'CT-Bonez'; did you mean 'CT-Bone.*\? \(mrviewer presets lists all\)$", msg)
    with pytest.raises(InputError, match="mrviewer presets lists all"):
        load_preset("zzzzzzzzzzzz")


@pytest.mark.parametrize("content, problem", [
    ('{"name": "x", "points": [[0, 1, 1, 1, 0], [10, 1, 1', "not valid JSON"),
    ('{"name": "x"}', "missing key 'points'"),
    ('{"name": "x", "color": [[0, 1, 1, 1]]}', "missing key 'opacity'"),
    ('{"name": "x", "points": [[10, 1, 1, 1, 0], [0, 1, 1, 1, 1]]}', "not ascending"),
    ('{"name": "x", "points": [[0, 1, 1, 1, 0], [10, 1, 1, 1, 1.5]]}', r"opacity = 1\.5 .*outside \[0, 1\]"),
    ('{"name": "x", "color": [[0, 1, 1, 1]], "opacity": [[0, -0.1]]}', r"alpha = -0\.1.*outside \[0, 1\]"),
    ('{"name": "x", "points": [[0, 1, 1, 0]]}', "rows of 5 numbers"),
])
def test_malformed_json_preset(tmp_path, content, problem):
    p = tmp_path / "broken.json"
    p.write_text(content)
    with pytest.raises(InputError) as ei:
        load_preset(str(p))
    msg = str(ei.value)
    assert str(p) in msg and re.search(problem, msg), msg
    assert "\n" not in msg


def test_missing_json_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_preset(str(tmp_path / "nope.json"))


def test_shifted_moves_and_scales_the_ramps_about_their_centre():
    tf = TransferFunction.from_points("ramp", [[-1000, 0, 0, 0, 0.0], [100, 1, 0.5, 0.2, 0.0],
                                              [300, 1, 1, 1, 0.8], [3000, 1, 1, 1, 0.8]])
    # positive from 100 to +inf: the finite hull is 100 .. 3000 (the last point), centre 1550
    assert tf.ramp_centre() == pytest.approx(0.5 * (100 + 3000))
    c = tf.ramp_centre()
    v = np.linspace(-1500, 3500, 2001)
    for shift, scale in ((250.0, 1.0), (0.0, 0.5), (-120.0, 2.5)):
        moved = tf.shifted(shift, scale)
        np.testing.assert_allclose(moved.evaluate(c + (v - c) * scale + shift), tf.evaluate(v), atol=1e-12)
        assert moved.shading == tf.shading and moved.name.startswith("ramp (")
    assert tf.shifted() is tf
    assert tf.shifted(100).positive_intervals()[0][0] == pytest.approx(200.0)
    for bad in ((math.nan, 1.0), (0.0, 0.0), (0.0, -1.0), (0.0, math.inf)):
        with pytest.raises(ValueError):
            tf.shifted(*bad)
    clear = TransferFunction.from_points("clear", [[0, 1, 1, 1, 0.0], [10, 1, 1, 1, 0.0]])
    assert clear.ramp_centre() == 5.0                              # transparent: the points' middle
