"""Blend modes (composite, MIP, MinIP, average), their LOD, and the ray-start jitter.

Every GL image is compared with the numpy reference ray caster (:mod:`mrviewer.reference`),
which casts the same rays with the same jitter hash.
"""
from __future__ import annotations

import numpy as np
import pytest

from mrviewer.camera import Camera
from mrviewer.jitter import pixel_jitter
from mrviewer.modes import Blend
from mrviewer.projection import Projection, classification_tf
from mrviewer.reference import render_reference
from mrviewer.render.raycast import RayCaster
from mrviewer.render.volume_object import MultiResolutionObject, VolumeRenderObject
from mrviewer.transfer import load_preset
from mrviewer.volume import Volume
from mrviewer.windowing import Window
from tests.phantoms import tube_phantom
from mrviewer.preprocess.request import LevelChoice, PreprocessRequest
from mrviewer.render.raycast import RenderSettings

SIZE = (56, 48)
CAMERAS = [Camera(azimuth=30, elevation=20), Camera(azimuth=-110, elevation=-35, zoom=1.3)]
#: GL against the reference, every blend mode (grey levels, full and II at level 0). Measured on
#: Mesa 22.3 llvmpipe: at most 2e-5 (16-bit texels, float32 lattice against float64); the bound
#: leaves room for one texel step through a window 1/8 of the range (8 / 65535 = 1.2e-4).
TOL_EXACT = 5e-4


@pytest.fixture(scope="module")
def caster(gl_ctx):
    rc = RayCaster(gl_ctx, backend="fragment")
    yield rc
    rc.release()


@pytest.fixture(scope="module")
def smooth_volume():
    """A smooth 40x36x32 field with structure at every value, for the exact comparisons."""
    from scipy.ndimage import gaussian_filter
    rng = np.random.default_rng(11)
    v = gaussian_filter(rng.standard_normal((32, 36, 40)), 2.5)
    v = np.rint((v - v.min()) / (v.max() - v.min()) * 1000.0).astype(np.int16)
    return Volume(v, (1.0, 0.9, 1.2), np.diag([1.0, 0.9, 1.2, 1.0]), modality="CT", unit="HU", source="smooth")


def _projection(blend: str, colors: str = "grey") -> Projection:
    return Projection(blend, Window.from_range(300, 700), colors)


@pytest.mark.parametrize("blend", [b.value for b in Blend.projections()])
def test_projection_matches_reference(gl_ctx, caster, smooth_volume, blend):
    """full and II with every block at level 0 (eq. 4.6) against the reference, two cameras, jitter on."""
    tf = load_preset("CT-Bone")
    pr = _projection(blend)
    full = VolumeRenderObject.of(gl_ctx, smooth_volume, tf, PreprocessRequest(block_size=8, projection=pr))
    request = PreprocessRequest(levels=LevelChoice(force=0), block_size=8, projection=pr, use_cache=False,
                                progress=False)
    ii = MultiResolutionObject.of(gl_ctx, smooth_volume, tf, request)
    try:
        for cam in CAMERAS:
            ref = render_reference(smooth_volume, tf, cam, SIZE, projection=pr)
            assert ref[..., :3].std() > 0.05                 # the window shows structure
            for obj, mode in ((full, "full"), (ii, "ii")):
                img = caster.render(obj, cam, SIZE, mode=mode, shading=False)
                err = float(np.abs(img - ref).max())
                assert err <= TOL_EXACT, (blend, mode, cam, err)
    finally:
        full.release()
        ii.release()


def test_projections_differ_as_defined(gl_ctx, caster, smooth_volume):
    """MIP >= average >= MinIP per pixel (grey through one window), and none equals another."""
    tf = load_preset("CT-Bone")
    imgs = {}
    for blend in [b.value for b in Blend.projections()]:
        obj = VolumeRenderObject.of(gl_ctx, smooth_volume, tf, PreprocessRequest(block_size=8,
                                                                                 projection=_projection(blend)))
        imgs[blend] = caster.render(obj, CAMERAS[0], SIZE, mode="full")[..., 0]
        obj.release()
    hit = imgs["mip"] > 0
    assert np.all(imgs["mip"][hit] >= imgs["average"][hit] - 1e-6)
    assert np.all(imgs["average"][hit] >= imgs["minip"][hit] - 1e-6)
    assert imgs["mip"].mean() > imgs["average"].mean() + 0.1 > imgs["minip"].mean() + 0.2


def test_projection_in_tf_colours(gl_ctx, caster, smooth_volume):
    """colors='tf': the TF's colour at the extremum, as the reference computes it."""
    tf = load_preset("CT-Bone")
    pr = _projection("mip", "tf")
    obj = VolumeRenderObject.of(gl_ctx, smooth_volume, tf, PreprocessRequest(block_size=8, projection=pr))
    try:
        img = caster.render(obj, CAMERAS[0], SIZE, mode="full")
        ref = render_reference(smooth_volume, tf, CAMERAS[0], SIZE, projection=pr)
        # the 4096-texel TF table against the exact TF: one texel of CT-Bone's steepest colour ramp
        assert float(np.abs(img - ref).max()) <= 5e-3
        assert np.ptp(img[..., 0] - img[..., 2]) > 0.1         # coloured, not grey
    finally:
        obj.release()


@pytest.mark.parametrize("mode", ["full", "nb", "ii"])
@pytest.mark.parametrize("blend", ["mip", "minip"])
def test_skipping_changes_no_projection_pixel(gl_ctx, caster, smooth_volume, blend, mode):
    """Empty-space skipping of the projection's invisible blocks leaves every pixel as it is."""
    tf = load_preset("CT-Bone")
    pr = Projection(blend, Window.from_range(450, 650) if blend == "mip" else Window.from_range(150, 300))
    request = PreprocessRequest(block_size=8, projection=pr, use_cache=False, progress=False)
    obj = (VolumeRenderObject.of(gl_ctx, smooth_volume, tf, request) if mode == "full" else
           MultiResolutionObject.of(gl_ctx, smooth_volume, tf, request, budget_mb=0.05))
    try:
        if mode != "full":
            assert obj.report.invisible > 0                  # the window leaves blocks to skip
        on = caster.render(obj, CAMERAS[0], SIZE, mode=mode)
        off = caster.render(obj, CAMERAS[0], SIZE, mode=mode, skip_empty=False)
        assert float(np.abs(on - off).max()) <= 1e-6
    finally:
        obj.release()


def test_classification_marks_what_a_projection_can_show():
    w = Window.from_range(100, 200)
    lo = np.array([0.0, 0.0, 150.0, 210.0])
    hi = np.array([90.0, 120.0, 160.0, 300.0])
    assert classification_tf("mip", w, (0, 400)).visible(lo, hi).tolist() == [False, True, True, True]
    assert classification_tf("minip", w, (0, 400)).visible(lo, hi).tolist() == [True, True, True, False]
    assert classification_tf("average", w, (0, 400)).visible(lo, hi).all()


def test_mip_lod_keeps_a_thin_bright_tube(gl_ctx, caster):
    """A MIP at 1/16 of the data keeps a one-voxel vessel with the extremum LOD; the LOD chosen for a
    soft-tissue TF (the TF-weighted error: what the MIP had before) loses half its brightness.

    The vessel's pixels are where the full-resolution MIP is above 0.3 (180 HU in a 0..600 window;
    the tissue reaches 90 HU, 0.15). Their mean grey over the full-resolution one, II, 64^2,
    measured on Mesa 22.3 llvmpipe: extremum costs 1.00, CT-Muscle's LOD 0.52 (at 1/32 of the
    data: 0.88 and 0.23).
    """
    vol = tube_phantom(64)
    window = Window.from_range(0, 600)
    cam = Camera(azimuth=45, zoom=2.0)
    size = (64, 64)
    mip = Projection("mip", window)
    bone = load_preset("CT-Bone")
    full = VolumeRenderObject.of(gl_ctx, vol, bone, PreprocessRequest(block_size=8, projection=mip))
    ref = caster.render(full, cam, size, mode="full")[..., 0]
    full.release()
    tube = ref > 0.3
    assert tube.sum() > 150
    budget = vol.voxels.nbytes / 16 / 2**20
    request = PreprocessRequest(strategy="tf", block_size=8, use_cache=False, progress=False)
    composite = MultiResolutionObject.of(gl_ctx, vol, load_preset("CT-Muscle"), request, budget_mb=budget)
    levels = composite.pre.atlas.levels.copy()
    composite.release()
    levels[levels < 0] = 3            # blocks the TF hid: their mean, the pyramid's last level
    kept = {}
    for name, choice in (("extremum", LevelChoice()), ("tf", LevelChoice(per_block=levels))):
        request = PreprocessRequest(block_size=8, projection=mip, levels=choice, use_cache=False, progress=False)
        obj = MultiResolutionObject.of(gl_ctx, vol, bone, request, budget_mb=budget)
        assert obj.report.packed_voxels <= vol.voxels.size / 16
        img = caster.render(obj, cam, size, mode="ii")[..., 0]
        kept[name] = float(img[tube].mean() / ref[tube].mean())
        obj.release()
    assert kept["extremum"] >= 0.9, kept
    assert kept["tf"] <= 0.75, kept


def test_extremum_costs_follow_the_pyramid():
    from mrviewer.preprocess.blocking import build_pyramid
    from mrviewer.preprocess.lod.extremum import extremum_costs, level_extrema
    vol = tube_phantom(32)
    pyr = build_pyramid(vol.voxels, 8)
    mx = level_extrema(pyr, "max")
    assert np.array_equal(mx[:, 0], pyr.bmax)
    assert np.all(np.diff(mx, axis=1) <= 0)                   # averaging never raises a maximum
    assert np.allclose(mx[:, -1], pyr.levels[pyr.n_levels - 1].reshape(-1))
    c = extremum_costs(pyr, "mip", Window.from_range(0, 600))
    assert np.all(c[:, 0] == 0) and c.max() > 0.1
    mn = level_extrema(pyr, "min")
    assert np.all(np.diff(mn, axis=1) >= 0)


# --- jitter --------------------------------------------------------------------------------

def test_jitter_hash_matches_the_gl(gl_ctx, caster, smooth_volume):
    """The GL's jitter is pixel_jitter's: GL and reference agree with jitter on (and with it off),
    and differ when only one of them jitters."""
    tf = load_preset("CT-Bone")
    obj = VolumeRenderObject.of(gl_ctx, smooth_volume, tf, PreprocessRequest(block_size=8))
    try:
        cam = CAMERAS[0]
        on = caster.render(obj, cam, SIZE, mode="full", shading=False)
        off = caster.render(obj, cam, SIZE, mode="full", shading=False, jitter=False)
        ref_on = render_reference(smooth_volume, tf, cam, SIZE)
        ref_off = render_reference(smooth_volume, tf, cam, SIZE, RenderSettings(shading=False, jitter=False))
        assert float(np.abs(on - ref_on).max()) <= 5e-3
        assert float(np.abs(off - ref_off).max()) <= 5e-3
        assert float(np.abs(on - ref_off).max()) > 2e-2
        again = caster.render(obj, cam, SIZE, mode="full", shading=False)
        assert np.array_equal(on, again)                      # deterministic
    finally:
        obj.release()
    j = pixel_jitter(64, 64)
    assert 0 <= j.min() and j.max() < 1 and abs(j.mean() - 0.5) < 0.05


def test_ii_level0_equals_full_with_the_same_jitter(gl_ctx, caster, smooth_volume):
    """Eq. 4.6: II with every block at level 0 is the full-resolution render, jitter on."""
    tf = load_preset("CT-Bone")
    full = VolumeRenderObject.of(gl_ctx, smooth_volume, tf, PreprocessRequest(block_size=8))
    request = PreprocessRequest(levels=LevelChoice(force=0, pack_invisible=False), block_size=8, use_cache=False,
                                progress=False)
    ii = MultiResolutionObject.of(gl_ctx, smooth_volume, tf, request)
    try:
        for cam in CAMERAS:
            a = caster.render(full, cam, SIZE, mode="full")
            b = caster.render(ii, cam, SIZE, mode="ii")
            assert float(np.abs(a - b).max()) <= 2e-3, cam
    finally:
        full.release()
        ii.release()


def _ring_energy(img: np.ndarray, truth: np.ndarray, radius: float = 36.0) -> float:
    """Energy of the rings in ``img``: the radial spectrum of the error's azimuthal mean, at
    periods under 4 pixels.

    The sphere is round, so rings are azimuthally coherent: averaging the error ``img - truth``
    over each half-pixel annulus keeps them and averages the jitter's noise away. A Hann-windowed
    FFT of that profile, summed over frequencies above 1/4 cycle per pixel (the rings are 2-4 pixels
    apart at these steps), is their energy; the error's slow part (the coarse step's bias, which
    jitter does not remove) lies below that band.
    """
    h, w = img.shape
    yy, xx = np.mgrid[0:h, 0:w]
    rad = np.hypot(xx - (w - 1) / 2, yy - (h - 1) / 2)
    inside = rad < radius
    bins = (2 * rad[inside]).astype(int)
    n = np.bincount(bins, minlength=int(2 * radius))
    profile = np.bincount(bins, (img - truth)[inside], minlength=int(2 * radius)) / np.maximum(n, 1)
    power = np.abs(np.fft.rfft(profile * np.hanning(profile.size))) ** 2
    return float(power[np.fft.rfftfreq(profile.size, d=0.5) > 0.25].sum())


@pytest.mark.parametrize("step", [2.0, 0.5])
def test_jitter_removes_wood_grain_rings(gl_ctx, caster, step):
    """A smooth sphere with a one-voxel edge under a narrow opacity ramp: concentric rings without
    jitter, fine noise with it (:func:`_ring_energy` against a 1/8-voxel-step render).

    Measured on Mesa 22.3 llvmpipe, 128^2: step 2: 1.57 -> 0.60; step 0.5: 0.33 -> 0.13. The test
    asks for at least a halving.
    """
    from mrviewer.transfer import TransferFunction
    n = 64
    z, y, x = np.mgrid[0:n, 0:n, 0:n] - (n - 1) / 2
    r = np.sqrt(x * x + y * y + z * z)
    vox = np.clip(1000.0 * (24.0 - r) + 500.0, 0, 1000).astype(np.int16)
    vol = Volume(vox, (1.0, 1.0, 1.0), np.eye(4), modality="CT", unit="HU", source="sphere")
    tf = TransferFunction(name="surface", color=np.array([[0, 1, 1, 1], [1000, 1, 1, 1]]),
                          opacity=np.array([[0, 0.0], [450, 0.0], [520, 1.0], [1000, 1.0]]))
    obj = VolumeRenderObject.of(gl_ctx, vol, tf, PreprocessRequest(block_size=8))
    size, cam = (128, 128), Camera()
    try:
        truth = caster.render(obj, cam, size, mode="full", step=0.125, jitter=False)[..., 0]
        rings = {j: _ring_energy(caster.render(obj, cam, size, mode="full", step=step, jitter=j)[..., 0], truth)
                 for j in (False, True)}
    finally:
        obj.release()
    assert rings[True] < 0.5 * rings[False], rings
