"""MR presets relative to the volume's own intensities (issue 15, point 1): the rule, the format, the
default selection, and the acceptance on real MR as a metric.

The rule (:mod:`mrviewer.transfer.relative`): a control value ``x`` of a relative preset is
``t + x * (p - t)`` for a volume with Otsu threshold ``t`` and foreground 99.5th percentile ``p``.

The acceptance metric (:func:`silhouette_metric`): the head mask (Otsu foreground, its largest
connected component, holes filled) rendered through the same ray caster with a step TF gives the
head's silhouette; then, per camera,

(a) the mean rendered opacity outside the silhouette (dilated by 2 px) is ~0: background transparent;
(b) the share of all rendered opacity that lies inside the silhouette is ~1;
(c) the mean opacity inside the silhouette is high: the head is visible.
"""
from __future__ import annotations

import argparse
import json
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import ndimage as ndi

from mrviewer.camera import Camera
from mrviewer.errors import InputError
from mrviewer.transfer import (DEFAULT_RELATIVE_PRESET, RELATIVE_NOTE, TransferFunction, foreground_anchors,
                               is_relative, list_presets, load_preset, load_slicer_presets, resolve_for)
from mrviewer.volume import Volume
from mrviewer.windowing import foreground_percentiles, foreground_threshold

RELATIVE = ("mr-auto", "mr-bright")


def graded_head(shape=(40, 48, 44), seed=1) -> np.ndarray:
    """A synthetic 'head': zero background, an ellipsoid of tissue with a radial gradient and noise."""
    z, y, x = np.indices(shape, dtype=np.float64)
    c = (np.array(shape) - 1) / 2
    r = np.sqrt(((z - c[0]) / (0.4 * shape[0])) ** 2 + ((y - c[1]) / (0.4 * shape[1])) ** 2
                + ((x - c[2]) / (0.4 * shape[2])) ** 2)
    rng = np.random.default_rng(seed)
    v = np.where(r < 1, 60 + 140 * (1 - r) + rng.normal(0, 5, shape), 0.0)
    return np.clip(v, 0, 255).astype(np.uint8)


# --- the rule ------------------------------------------------------------------------------------
def test_resolution_follows_the_rule():
    vox = graded_head()
    t = foreground_threshold(vox)
    p = foreground_percentiles(vox, [99.5], threshold=t)[0]
    a = foreground_anchors(vox)
    assert (a.threshold, a.upper) == (t, p) and 0 < t < p
    for name in RELATIVE:
        rel = load_preset(name)
        res = resolve_for(rel, vox)
        assert res.values == "absolute" and res.name == name and not is_relative(res)
        np.testing.assert_allclose(res.opacity[:, 0], t + rel.opacity[:, 0] * (p - t), rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.color[:, 0], t + rel.color[:, 0] * (p - t), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(res.opacity[:, 1], rel.opacity[:, 1])
        np.testing.assert_array_equal(res.color[:, 1:], rel.color[:, 1:])
        assert res.shading == rel.shading and "Resolved for this volume" in res.description
    # a Volume and its voxel array resolve alike; load_preset(volume=) is resolve_for
    vol = Volume(vox, (1, 1, 1), modality="MR")
    assert load_preset("mr-auto", volume=vol) == resolve_for(load_preset("mr-auto"), vox)


def test_mr_auto_hides_background_and_shows_the_foreground():
    vox = graded_head()
    tf = load_preset("mr-auto", volume=vox)
    a = foreground_anchors(vox)
    assert tf.opacity_at(0) == 0 and tf.opacity_at(a.threshold) == 0       # x <= 0: transparent
    assert not tf.visible(0, a.threshold)
    fg = vox[vox > a.threshold]
    assert np.all(tf.opacity_at(fg) > 0)                                  # every foreground voxel shows
    assert tf.opacity_at(a.upper) == pytest.approx(0.45)                  # x = 1


@pytest.mark.parametrize("scale, offset", [(10.0, 100.0), (0.25, -40.0), (3.0, 0.0)])
def test_relative_preset_is_invariant_to_a_linear_intensity_change(scale, offset):
    """``a * v + b`` (a > 0): the anchors and so every control value move the same way, and each voxel
    keeps its colour and opacity. Measured: equal to ~1e-13 relative (float rounding)."""
    vox = graded_head()
    moved = vox.astype(np.float64) * scale + offset
    a0, a1 = foreground_anchors(vox), foreground_anchors(moved)
    assert a1.threshold == pytest.approx(a0.threshold * scale + offset, rel=1e-9, abs=1e-9)
    assert a1.upper == pytest.approx(a0.upper * scale + offset, rel=1e-9, abs=1e-9)
    for name in RELATIVE:
        t0, t1 = load_preset(name, volume=vox), load_preset(name, volume=moved)
        np.testing.assert_allclose(t1.opacity[:, 0], t0.opacity[:, 0] * scale + offset, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(t1.color[:, 0], t0.color[:, 0] * scale + offset, rtol=1e-9, atol=1e-9)
        v = np.unique(vox).astype(np.float64)
        np.testing.assert_allclose(t1.evaluate(v * scale + offset), t0.evaluate(v), atol=1e-6)


def test_absolute_mr_default_is_not_invariant():
    """The failure the rule removes: Slicer's MR-Default (a ramp from 20 in fixed values) puts the same
    zero background inside its ramp once the scanner's scale has an offset of 100."""
    vox = graded_head()
    moved = vox.astype(np.float64) * 10 + 100
    mr = load_preset("MR-Default", volume=moved)
    assert mr == load_preset("MR-Default")                                # absolute: not resolved
    assert mr.opacity_at(0) == 0 and mr.opacity_at(100) > 0.2
    assert load_preset("mr-auto", volume=moved).opacity_at(100) == 0


def test_constant_volume_resolves_to_a_transparent_tf():
    vox = np.full((8, 9, 10), 37, np.int16)
    a = foreground_anchors(vox)
    assert a.threshold == a.upper == 37 and a.span == 1.0                # empty foreground: one unit
    for name in RELATIVE:
        tf = load_preset(name, volume=vox)
        np.testing.assert_allclose(tf.opacity[:, 0], 37 + load_preset(name).opacity[:, 0])
        assert not tf.visible(37, 37)                                      # x = 0 everywhere: nothing


def test_all_zero_background_with_one_tissue_value():
    """The test_cli volume (zeros, a cube at 600): x = 1 is the cube's value, the zeros are below t."""
    vox = np.zeros((24, 24, 24), np.int16)
    vox[6:18, 6:18, 6:18] = 600
    a = foreground_anchors(vox)
    assert 0 < a.threshold < 600 and a.upper == 600
    tf = load_preset("mr-auto", volume=vox)
    assert not tf.visible(0, 0) and tf.opacity_at(600) == pytest.approx(0.45)
    assert load_preset("mr-bright", volume=vox).opacity_at(600) > 0


def test_empty_volume_is_refused():
    with pytest.raises(ValueError, match="empty volume"):
        foreground_anchors(np.zeros((0, 4, 4)))


# --- the format and the library ---------------------------------------------------------------------
def test_relative_presets_load_unresolved_and_refuse_a_table():
    for name in RELATIVE:
        tf = load_preset(name)
        assert is_relative(tf) and tf.modality == "MR" and tf.source == "mrviewer"
        d = tf.to_json_dict()
        assert d["values"] == "foreground"
        assert TransferFunction.from_json_dict(json.loads(json.dumps(d))) == tf
        with pytest.raises(ValueError, match="resolve it for the volume first"):
            tf.lut(0, 255)
        assert resolve_for(tf, graded_head()).lut(0, 255).shape == (4096, 4)
    # absolute presets: no "values" key written, unchanged by resolution, equal when loaded either way
    bone = load_preset("CT-Bone")
    assert "values" not in bone.to_json_dict() and resolve_for(bone, graded_head()) is bone
    assert load_preset("CT-Bone", volume=graded_head()) == bone


def test_bad_values_key_is_refused_with_the_file(tmp_path):
    p = tmp_path / "x.json"
    p.write_text(json.dumps({"values": "percent", "points": [[0, 1, 1, 1, 0], [1, 1, 1, 1, 1]]}))
    with pytest.raises(InputError, match=r"x\.json: bad preset: values 'percent' must be one of absolute, foreground"):
        load_preset(str(p))
    p.write_text(json.dumps({"values": 1, "points": [[0, 1, 1, 1, 0]]}))
    with pytest.raises(InputError, match="'values' must be a string"):
        load_preset(str(p))


def test_list_marks_relative_presets_and_names_do_not_shadow_slicer():
    rows = {name: (source, modality) for name, source, modality in list_presets()}
    for name in RELATIVE:
        assert rows[name] == (f"mrviewer ({RELATIVE_NOTE})", "MR")
    marked = {n for n, (s, _) in rows.items() if RELATIVE_NOTE in s}
    assert marked == {n for n in rows if is_relative(load_preset(n))}
    from mrviewer.resources import presets_dir
    from mrviewer.transfer import SLICER_XML
    slicer = {n.lower() for n in load_slicer_presets(presets_dir() / SLICER_XML)}
    assert not {n.lower() for n in RELATIVE} & slicer                     # own names: no shadowing
    mr = load_preset("MR-Default")                                        # Slicer's, absolute, as before
    assert not is_relative(mr) and mr.opacity_at(20) == 0 and mr.opacity_at(40) == pytest.approx(0.15)


def test_presets_command_shows_which_are_relative(capsys):
    from mrviewer.cli import main
    assert main(["presets"]) == 0
    lines = {l.split()[0]: l for l in capsys.readouterr().out.splitlines()}
    assert RELATIVE_NOTE in lines["mr-auto"] and RELATIVE_NOTE not in lines["CT-Bone"]


# --- default selection --------------------------------------------------------------------------------
def _args(**kw):
    return argparse.Namespace(**{"preset": None, "tf_shift": 0.0, "tf_scale": 1.0, **kw})


def test_cli_default_is_relative_for_non_hu_and_ct_bone_for_hu(capsys):
    from mrviewer.cli import tf_of
    vox = graded_head()
    for modality, unit in (("MR", ""), ("OT", ""), ("MR", "a.u."), ("CT", "")):
        vol = Volume(vox, (1, 1, 1), modality=modality, unit=unit, source="x.npy")
        tf = tf_of(_args(), vol)
        assert tf.name == DEFAULT_RELATIVE_PRESET and tf.modality == "MR" and tf.values == "absolute"
        assert tf == load_preset(DEFAULT_RELATIVE_PRESET, volume=vol)
    assert capsys.readouterr().err == ""                                  # no HU warning for the default
    ct = Volume(vox.astype(np.int16) - 1000, (1, 1, 1), modality="CT", unit="HU")
    assert tf_of(_args(), ct) == load_preset("CT-Bone")


def test_cli_shift_applies_after_resolution_in_data_units(capsys):
    from mrviewer.cli import tf_of
    vol = Volume(graded_head(), (1, 1, 1), modality="MR")
    resolved = load_preset("mr-auto", volume=vol)
    tf = tf_of(_args(tf_shift=7.0, tf_scale=2.0), vol)
    assert tf.same_function(resolved.shifted(7.0, 2.0))
    c = resolved.ramp_centre()
    np.testing.assert_allclose(tf.opacity[:, 0], c + (resolved.opacity[:, 0] - c) * 2 + 7)
    # an explicit HU preset on MR still warns, once
    tf_of(_args(preset="CT-Bone"), vol)
    assert capsys.readouterr().err.count("made for CT values in HU") == 1


def test_viewer_resolves_presets_for_its_volume():
    """Viewer._load_tf (behind set_preset and next_preset) resolves a relative preset for the viewer's
    volume and caches it; absolute presets come unchanged."""
    from mrviewer.viewer.app import Viewer
    vol = Volume(graded_head(), (1, 1, 1), modality="MR")
    fake = SimpleNamespace(volume=vol, _tf_cache={})
    tf = Viewer._load_tf(fake, "mr-bright")
    assert tf == load_preset("mr-bright", volume=vol) and not is_relative(tf)
    assert Viewer._load_tf(fake, "mr-bright") is tf
    assert Viewer._load_tf(fake, "CT-Bone") == load_preset("CT-Bone")


def test_snapshot_default_on_mr_like_npy(tmp_path, capsys, gl_ctx):
    from mrviewer.cli import main
    src = tmp_path / "mr.npy"
    np.save(src, graded_head())
    assert main(["snapshot", str(src), "--spacing", "1,1,1", "--size", "16x16", "-o", str(tmp_path / "a.png")]) == 0
    out, err = capsys.readouterr()
    assert "preset   mr-auto;" in out and "warning" not in err, (out, err)


# --- acceptance on real MR: the silhouette metric ---------------------------------------------------
SIZE = (96, 96)
CAMERAS = {"anterior": Camera(), "left": Camera(azimuth=90), "superior": Camera(elevation=90)}
#: A step TF for the 0/1 head mask: opaque where the mask is 1 (trilinear value >= 0.5).
MASK_TF = TransferFunction("head mask", color=[[0, 1, 1, 1]], opacity=[[0.49, 0.0], [0.5, 1.0]], shade=False,
                           modality="OT")
#: The noise of a magnitude MR: Rician, sigma 22 gives the background median of ~26 of the issue's
#: series (Rayleigh median 1.177 sigma; measured 28 on chris_t1 and 27 on FLAIR outside the head).
NOISE_SIGMA = 22.0
#: Thresholds of the metric (measured, llvmpipe, see the tests): (a) mr-auto <= 0.0001, MR-Default
#: on the noise floor >= 0.13; (b) mr-auto >= 0.9996, MR-Default on the noise floor <= 0.68;
#: (c) mr-auto >= 0.948.
MAX_OUTSIDE, MIN_INSIDE_SHARE, MIN_INSIDE_MEAN = 0.005, 0.99, 0.9


def head_mask(vox: np.ndarray) -> np.ndarray:
    """Otsu foreground, its largest connected component, holes filled (bool, the voxels' shape)."""
    lab, n = ndi.label(vox > foreground_threshold(vox))
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return ndi.binary_fill_holes(lab == int(np.argmax(sizes)))


def with_rician_noise(vol: Volume, sigma: float = NOISE_SIGMA, seed: int = 15) -> Volume:
    """``|v + n1 + i n2|`` with n1, n2 ~ N(0, sigma): the noise floor of a magnitude MR image."""
    rng = np.random.default_rng(seed)
    v = vol.voxels.astype(np.float32)
    re = v + rng.normal(0, sigma, v.shape).astype(np.float32)
    im = rng.normal(0, sigma, v.shape).astype(np.float32)
    noisy = np.round(np.sqrt(re * re + im * im)).astype(np.uint16)
    return Volume(noisy, vol.spacing, vol.affine, vol.modality, vol.unit, vol.source + " + Rician noise")


def rescaled(vol: Volume, factor: int = 1, offset: int = 0) -> Volume:
    """``factor * v + offset`` as uint16: the same MR stored on another scanner's scale."""
    vox = vol.voxels.astype(np.uint16) * np.uint16(factor) + np.uint16(offset)
    return Volume(vox, vol.spacing, vol.affine, vol.modality, vol.unit, f"{vol.source} x {factor} + {offset}")


def silhouette_metric(alpha: np.ndarray, silhouette: np.ndarray) -> tuple[float, float, float]:
    """(a) mean opacity outside the silhouette dilated by 2 px, (b) the share of the total opacity
    inside the silhouette, (c) the mean opacity inside it."""
    inside = silhouette > 0.5
    near = ndi.binary_dilation(inside, iterations=2)
    total = float(alpha.sum())
    return (float(alpha[~near].mean()), float(alpha[inside].sum()) / total if total > 0 else 0.0,
            float(alpha[inside].mean()))


@pytest.fixture(scope="module")
def rc(gl_ctx):
    from mrviewer.render.raycast import RayCaster
    caster = RayCaster(gl_ctx)
    yield caster
    caster.release()


def render_alpha(gl_ctx, rc, vol: Volume, tf, shading=True) -> dict[str, np.ndarray]:
    """The rendered opacity per camera ("full" mode: the TF alone decides, no LOD)."""
    from mrviewer.render.volume_object import VolumeRenderObject
    obj = VolumeRenderObject.of(gl_ctx, vol, tf)
    try:
        return {k: rc.render(obj, cam, SIZE, mode="full", shading=shading, background=(0, 0, 0, 0))
                for k, cam in CAMERAS.items()}
    finally:
        obj.release()


@pytest.fixture(scope="module", params=["chris_t1.nii.gz", "FLAIR.nrrd"])
def real_mr(request, shared_data, gl_ctx, rc):
    """A real MR, its head mask's silhouettes, and the same data with the issue's noise floor."""
    from mrviewer.reading import read_volume
    vol = read_volume(shared_data / "formats" / request.param)
    mask = head_mask(vol.voxels)
    mvol = Volume(mask.astype(np.uint8), vol.spacing, vol.affine, "OT", "", "head mask")
    sil = {k: img[..., 3] for k, img in render_alpha(gl_ctx, rc, mvol, MASK_TF, shading=False).items()}
    for k, s in sil.items():   # measured: 21-28 % of the image (chris_t1), 17-23 % (FLAIR)
        assert 0.1 < (s > 0.5).mean() < 0.8, f"{request.param}: the head must fill part of the {k} view"
    return SimpleNamespace(name=request.param, vol=vol, noisy=with_rician_noise(vol), mask=mask, sil=sil)


def metrics(gl_ctx, rc, data, vol, tf) -> dict[str, tuple[float, float, float]]:
    return {k: silhouette_metric(img[..., 3], data.sil[k]) for k, img in render_alpha(gl_ctx, rc, vol, tf).items()}


@pytest.mark.parametrize("noise", [False, True], ids=["as-stored", "noise-floor"])
def test_mr_auto_shows_the_head_and_keeps_the_background_transparent(gl_ctx, rc, real_mr, noise):
    """Measured on llvmpipe (Mesa 22.3), 96 px, cameras anterior / left / superior:
    chris_t1 as stored: (a) 0.0000 (b) 1.0000 (c) 0.973-0.975; with the noise floor: (a) <= 0.0001,
    (b) >= 0.9996, (c) 0.966-0.970. FLAIR as stored: (a) 0.0000 (b) >= 0.9998 (c) 0.957-0.972; with
    the noise floor (a) 0.0000 (b) 0.9999 (c) 0.948-0.966."""
    vol = real_mr.noisy if noise else real_mr.vol
    if noise:   # the noise floor of the series: background median ~26
        assert 20 < np.median(vol.voxels[~real_mr.mask]) < 35
    tf = load_preset("mr-auto", volume=vol)
    for cam, (outside, share, mean_in) in metrics(gl_ctx, rc, real_mr, vol, tf).items():
        what = f"{vol.source} {cam}: outside {outside:.4f} share {share:.4f} in {mean_in:.3f}"
        assert outside <= MAX_OUTSIDE, what
        assert share >= MIN_INSIDE_SHARE, what
        assert mean_in >= MIN_INSIDE_MEAN, what


def test_mr_bright_stays_inside_the_head(gl_ctx, rc, real_mr):
    """Only bright structures: (a) and (b) as mr-auto, and some of the head shows. Measured (as stored /
    with the noise floor): (a) 0.0000, (b) 1.0000, (c) 0.128-0.198 / 0.086-0.125 on chris_t1,
    0.167-0.199 / 0.097-0.115 on FLAIR."""
    for vol in (real_mr.vol, real_mr.noisy):
        tf = load_preset("mr-bright", volume=vol)
        for cam, (outside, share, mean_in) in metrics(gl_ctx, rc, real_mr, vol, tf).items():
            what = f"{real_mr.name} {vol.source} {cam}: outside {outside:.4f} share {share:.4f} in {mean_in:.3f}"
            assert outside <= MAX_OUTSIDE and share >= MIN_INSIDE_SHARE, what
            assert 0.05 <= mean_in < 0.5, what


def test_slicer_mr_default_fails_the_metric_on_a_noise_floor(gl_ctx, rc, real_mr):
    """The metric catches the issue's foggy box: Slicer's absolute MR-Default on the same data with the
    noise floor has the background inside its ramp (opacity from 20 up). Measured: (a) 0.13-0.20 and
    (b) 0.55-0.68 on chris_t1, (a) 0.18-0.23 and (b) 0.45-0.58 on FLAIR, every camera. On the files as
    stored it passes ((a) 0.0000, (b) 0.995-0.9985): their backgrounds are exactly 0 (FLAIR is
    skull-stripped), below 20, so only a noise floor shows the failure."""
    tf = load_preset("MR-Default", volume=real_mr.noisy)
    for cam, (outside, share, _) in metrics(gl_ctx, rc, real_mr, real_mr.noisy, tf).items():
        assert outside > 0.05 and share < 0.9, f"{real_mr.name} {cam}: outside {outside:.4f} share {share:.4f}"


def test_mr_auto_image_does_not_depend_on_the_scanner_scale(gl_ctx, rc, real_mr):
    """The same MR stored as 16 v + 100 (a 12-bit scanner range) renders the same image with mr-auto.
    Both are uint16 (a uint8 texture filters with other rounding: 0.047 max against uint16 on llvmpipe,
    at either scale). Measured: max RGBA difference 0.0 for every camera on both files; Slicer's
    MR-Default, absolute, differs by 0.99 (the background, now 100, lies inside its ramp: a fogged box)."""
    base, big = rescaled(real_mr.vol), rescaled(real_mr.vol, 16, 100)
    for name, bound in (("mr-auto", 1 / 255), ("MR-Default", None)):
        a = render_alpha(gl_ctx, rc, base, load_preset(name, volume=base))
        b = render_alpha(gl_ctx, rc, big, load_preset(name, volume=big))
        diff = max(float(np.abs(a[cam] - b[cam]).max()) for cam in CAMERAS)
        if bound is None:
            assert diff > 0.3, f"{real_mr.name}: {name} should change with the scale ({diff:.4f})"
        else:
            assert diff <= bound, f"{real_mr.name}: {name} changes with the scale by {diff:.5f}"
