"""The GL ray caster (``full`` mode) equals a small independent numpy ray caster (issue 3, section 3).

``mrviewer.reference.render_reference`` re-implements, in float64 numpy and from the definitions,
what the shaders do: rays through pixel centres, the unit-box slab test, the sample lattice
``t = t_near + k dt``, trilinear interpolation at voxel centres ``i + 0.5`` with clamp to edge,
the exact piecewise-linear TF (``tf.evaluate``, not the baked LUT), eq. 3.1 opacity correction,
front-to-back compositing with early termination at A >= 0.99, and the background.

Scene: a tiny anisotropic CT-like volume, 20 x 24 x 16 voxels of 0.9 x 0.7 x 1.6 mm, three
Gaussian blobs on air plus a linear ramp (no axis symmetric, trilinear matters); a 4-point TF with
opacity per 2 mm (so eq. 3.1's exponent is dt / unit_distance, not dt); a translucent coloured
background (so the background formula is checked in rgb and alpha); several cameras including a
non-trivial one (az 30, el 20, zoom 1.3), a panned one, a top view, portrait and landscape viewports,
two step lengths.

Tolerances (MEASURED on Mesa 22.3.6 llvmpipe, LLVM 15, fragment and compute backends, every case
below, unshaded and shaded):

    max |GL - reference| over all pixels and channels: 7.7e-6 .. 1.4e-5
    mean |GL - reference|:                              1.6e-8 .. 9.2e-8

Where the difference comes from:
  * the LUT: the GL side looks the TF up in a 4096-texel table with linear interpolation; that is
    exact for a piecewise-linear TF except within one texel (range/4096 = 0.44 HU here) of a control
    point. The reference with ``tf_source="lut"`` (same table, same interpolation) is within
    1.1e-6 .. 3.1e-6 of GL, and exact-TF vs LUT-TF references differ by 8.3e-6 .. 1.4e-5: the table
    is most of the residual (the exact TF is the reference on purpose: it checks the table too);
  * float32 (GL) vs float64 (reference) in the ray set-up, sample positions and compositing, and
    llvmpipe's texture filtering (for 16-bit unorm texels it filters in float): the remaining ~3e-6.

So on software GL the thresholds are MAX_TOL = 5e-4 (1/8 of an 8-bit level, ~35x the measured max)
and MEAN_TOL = 5e-6 (~50x the measured mean): room for Mesa 25's different code generation, while
every bug tried in ``test_reference_catches_bugs`` exceeds them by a factor of 10 or more
(measured: x or y flipped 0.84 max, x/y spacing swapped 0.71, half-voxel offset 0.62, image upside
down 0.84, opacity unit distance ignored 0.18, a quarter-voxel pan 0.15, 0.5 degree of azimuth
0.029, step 10 % longer 5.4e-3 max / 1.3e-4 mean). The skip_empty bug that this test caught
(skipping the half-voxel face shell of invisible blocks, since fixed in composite.glsl) gave 0.093.

On a GPU the texture unit's filter weights have about 8 fractional bits. Simulated in the reference
(trilinear weights rounded to 1/256) that gives max 0.6e-3 .. 3.7e-3 and mean 5e-6 .. 1.7e-5 on
this scene, so for a hardware renderer the thresholds are HW_TOL = 1e-2 / 1e-4: an estimate, not
measured on a GPU. Geometry bugs stay far above it; the 10 % step error is caught on software GL only.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import mrviewer.reference as reference
from mrviewer.preprocess.blocking import block_min_max
from mrviewer.camera import Camera
from mrviewer.render.context import create_context
from mrviewer.render.volume_object import VolumeRenderObject
from mrviewer.render.raycast import RayCaster
from mrviewer.reference import render_reference
from mrviewer.transfer import TransferFunction
from mrviewer.volume import Volume
from mrviewer.preprocess.request import PreprocessRequest
from mrviewer.render.raycast import RenderSettings

BACKGROUND = (0.1, 0.2, 0.3, 0.5)
SPACING = (0.9, 0.7, 1.6)


def make_volume() -> Volume:
    """20 x 24 x 16 int16 HU: three Gaussian blobs on air plus a ramp, nothing symmetric."""
    nx, ny, nz = 20, 24, 16
    sx, sy, sz = SPACING
    z, y, x = np.meshgrid(np.arange(nz) + 0.5, np.arange(ny) + 0.5, np.arange(nx) + 0.5, indexing="ij")
    X, Y, Z = x * sx, y * sy, z * sz
    f = -1000.0 + 9.0 * X - 4.0 * Y + 5.0 * Z
    for cx, cy, cz, s, a in [(6.5, 6.0, 8.0, 3.8, 1700), (11.5, 11.5, 15.0, 3.0, 1500),
                             (6.0, 12.5, 18.5, 2.6, 1300)]:
        f += a * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2 + (Z - cz) ** 2) / (2 * s * s))
    affine = np.diag([sx, sy, sz, 1.0])
    affine[:3, 3] = (-8.0, 3.0, 12.0)
    return Volume(np.rint(f).astype(np.int16), SPACING, affine, modality="CT", unit="HU", source="blobs")


def make_tf() -> TransferFunction:
    """Zero opacity below -300 HU, moderate above; opacity per 2 mm."""
    return TransferFunction.from_points(
        "blobs", [[-300, 0.1, 0.05, 0.0, 0.0], [-100, 0.9, 0.4, 0.2, 0.36],
                  [150, 1.0, 0.8, 0.5, 0.70], [500, 0.6, 0.9, 1.0, 0.96]],
        unit_distance_mm=2.0, ambient=0.2, diffuse=0.7, specular=0.3, specular_power=12.0)


# (id, camera, viewport (W, H), step in voxels)
CASES = [
    ("front", Camera(), (48, 40), 0.5),
    ("az30_el20_zoom1.3", Camera(30.0, 20.0, 1.3), (48, 40), 0.5),
    ("az-115_el-35_zoom1.6_step0.37", Camera(-115.0, -35.0, 1.6), (48, 40), 0.37),
    ("az75_el60_pan_portrait", Camera(75.0, 60.0, 0.9, pan=(0.1, -0.05)), (36, 50), 0.5),
    ("back_zoom1.2", Camera(180.0, 0.0, 1.2), (48, 40), 0.5),
    ("top", Camera(0.0, 90.0, 1.0), (40, 48), 0.8),
]
MAIN = CASES[1]
SOFTWARE_TOL = (5e-4, 5e-6)   # (max, mean) |GL - reference| on llvmpipe: see the module docstring
HW_TOL = (1e-2, 1e-4)         # hardware filter weights (estimated, see the module docstring)


@pytest.fixture(scope="module")
def gl(request):
    # One GL context per process: moderngl does not switch the current context between standalone
    # contexts, so a second create_context() would take over the GL calls of the session's context
    # (tests/conftest.py's gl_ctx, also made by create_context) and releasing it would leave that one
    # dangling. Use the session's context where conftest offers it, else our own.
    # GLUnavailableError fails the tests: they must never skip.
    try:
        ctx, own = request.getfixturevalue("gl_ctx"), False
    except pytest.FixtureLookupError:
        ctx, own = create_context(), True
    vol, tf = make_volume(), make_tf()
    casters = {"fragment": RayCaster(ctx)}
    if ctx.version_code >= 430:  # llvmpipe: 4.5; the compute test fails (never skips) without it
        casters["compute"] = RayCaster(ctx, backend="compute")
    obj = VolumeRenderObject.of(ctx, vol, tf, PreprocessRequest(block_size=8))
    renderer = ctx.info.get("GL_RENDERER", "")
    software = any(s in renderer.lower() for s in ("llvmpipe", "softpipe", "swrast"))
    tol = SOFTWARE_TOL if software else HW_TOL
    yield {"ctx": ctx, "vol": vol, "tf": tf, "casters": casters, "obj": obj, "tol": tol,
           "renderer": renderer}
    obj.release()
    for c in casters.values():
        c.release()
    if own:
        ctx.release()


def render_gl(gl, camera, size, step, backend="fragment", **kw):
    kw.setdefault("skip_empty", False)
    kw.setdefault("shading", False)
    return gl["casters"][backend].render(gl["obj"], camera, size, mode="full", step=step,
                                         background=BACKGROUND, **kw)


def diff(a, b):
    d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    return float(d.max()), float(d.mean())


def assert_close(gl_img, ref_img, tol, what):
    assert gl_img.shape == ref_img.shape and gl_img.dtype == ref_img.dtype == np.float32
    mx, mean = diff(gl_img, ref_img)
    print(f"{what}: max {mx:.3g}, mean {mean:.3g} (tolerance {tol[0]:g}, {tol[1]:g})")
    assert mx <= tol[0], f"{what}: max |GL - reference| = {mx:.3g} > {tol[0]:g}"
    assert mean <= tol[1], f"{what}: mean |GL - reference| = {mean:.3g} > {tol[1]:g}"


# ------------------------------------------------------------------------------------------
def test_scene_is_not_trivial():
    """Rays composite many samples, some terminate early, some blocks are empty (for skipping)."""
    vol, tf = make_volume(), make_tf()
    _, cam, size, step = MAIN
    img, steps = render_reference(vol, tf, cam, size, RenderSettings(step=step, shading=False, background=(0, 0, 0, 0)),
                                  return_steps=True)
    a = img[..., 3]
    hit = a > 0.05
    assert 0.1 < hit.mean() < 0.6                         # object and empty background in view
    assert (a >= 0.99).mean() > 0.02                      # early ray termination happens
    assert ((a > 0.2) & (a < 0.9)).mean() > 0.03          # and translucent rays too
    assert np.median(steps[hit]) > 30                     # many samples per ray
    assert steps.max() < 255 * 255                        # within the shader's loop bounds
    bmin, bmax, _ = block_min_max(vol.voxels, 8)
    vis = tf.visible(bmin, bmax)
    assert 0 < (~vis).sum() < vis.size                    # invisible blocks next to visible ones


@pytest.mark.parametrize("backend", ["fragment", "compute"])
@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_gl_full_equals_reference(gl, case, backend):
    name, cam, size, step = case
    assert backend in gl["casters"], f"no GL 4.3 for the compute backend ({gl['ctx'].version_code})"
    ref = render_reference(gl["vol"], gl["tf"], cam, size, RenderSettings(step=step, shading=False,
                                                                          background=BACKGROUND))
    assert ref.shape == (size[1], size[0], 4)
    img = render_gl(gl, cam, size, step, backend)
    assert_close(img, ref, gl["tol"], f"{name} [{backend}, {gl['renderer']}]")


@pytest.mark.parametrize("case", [CASES[0], CASES[2]], ids=[CASES[0][0], CASES[2][0]])
def test_gl_full_equals_reference_shaded(gl, case):
    """Blinn-Phong headlight shading (central differences) agrees too; measured max 9.4e-6."""
    name, cam, size, step = case
    ref = render_reference(gl["vol"], gl["tf"], cam, size, RenderSettings(step=step, shading=True,
                                                                          background=BACKGROUND))
    img = render_gl(gl, cam, size, step, shading=True)
    assert_close(img, ref, gl["tol"], f"{name} shaded")
    unshaded = render_reference(gl["vol"], gl["tf"], cam, size, RenderSettings(step=step, shading=False,
                                                                               background=BACKGROUND))
    assert diff(ref, unshaded)[0] > 0.1                  # shading really changed the image


def test_skip_empty_does_not_change_the_image(gl):
    """Empty-space skipping (8^3 blocks, 4 of 18 invisible) gives the reference image too."""
    worst = (0.0, 0.0)
    for name, cam, size, step in CASES:
        ref = render_reference(gl["vol"], gl["tf"], cam, size, RenderSettings(step=step, shading=False,
                                                                              background=BACKGROUND))
        noskip = render_gl(gl, cam, size, step, skip_empty=False)
        skip = render_gl(gl, cam, size, step, skip_empty=True)
        mx, mean = diff(skip, ref)
        print(f"{name}: skip vs reference max {mx:.3g} mean {mean:.3g}; "
              f"skip vs no skip max {diff(skip, noskip)[0]:.3g}")
        worst = (max(worst[0], mx), max(worst[1], mean))
    assert worst[0] <= gl["tol"][0] and worst[1] <= gl["tol"][1], f"skip_empty vs reference: {worst}"


# ------------------------------------------------------------------------------------------
def _shifted_trilinear(voxels, p):
    """A half-voxel offset bug: samples at voxel coordinate p * dims + 0.5 (centres at i, not i + 0.5)."""
    return _TRILINEAR(voxels, p + 0.5 / np.array(voxels.shape[::-1], dtype=np.float64))


_TRILINEAR = reference.trilinear


def test_reference_catches_bugs(gl, monkeypatch):
    """Plausible renderer bugs, emulated in the reference, land far outside the software tolerance.

    The GL image agrees with the correct reference; each buggy reference differs from the correct
    one by at least 10x the software-GL tolerance (both metrics, except the subtle step error, which
    must exceed it on one). Measured values are in the module docstring.
    """
    name, cam, size, step = MAIN
    vol, tf = gl["vol"], gl["tf"]
    tol_max, tol_mean = SOFTWARE_TOL

    def ref(v=vol, t=tf, c=cam, s=step):
        return render_reference(v, t, c, size, RenderSettings(step=s, shading=False, background=BACKGROUND))

    def vol_with(voxels=None, spacing=None):
        sp = spacing or vol.spacing
        aff = vol.affine.copy()
        aff[:3, :3] = np.diag(sp)
        return Volume(np.ascontiguousarray(voxels if voxels is not None else vol.voxels), sp, aff)

    good = ref()
    assert_close(render_gl(gl, cam, size, step), good, gl["tol"], f"{name} correct reference")
    bugs = {
        "x flipped": ref(vol_with(vol.voxels[:, :, ::-1])),
        "y flipped": ref(vol_with(vol.voxels[:, ::-1, :])),
        "x/y spacing swapped": ref(vol_with(spacing=(SPACING[1], SPACING[0], SPACING[2]))),
        "quarter-voxel pan": ref(c=dataclasses.replace(cam, pan=(0.01, 0.0))),
        "azimuth +0.5 deg": ref(c=dataclasses.replace(cam, azimuth=cam.azimuth + 0.5)),
        "step 10% longer": ref(s=step * 1.1),
        "opacity unit distance ignored": ref(t=dataclasses.replace(tf, unit_distance_mm=1.0)),
        "image upside down": good[::-1],
    }
    monkeypatch.setattr(reference, "trilinear", _shifted_trilinear)
    bugs["half-voxel offset"] = ref()
    monkeypatch.undo()
    for what, bad in bugs.items():
        mx, mean = diff(good, bad)
        print(f"{what}: max {mx:.3g}, mean {mean:.3g}")
        assert mx > 10 * tol_max or mean > 10 * tol_mean, f"{what} would go unnoticed: {mx:.3g}, {mean:.3g}"
        if what != "step 10% longer":   # all but the subtlest bug: far out on both metrics
            assert mx > 10 * tol_max and mean > 10 * tol_mean, f"{what}: {mx:.3g}, {mean:.3g}"


def test_reference_api():
    """Shape, dtype, row order, background, early termination and the LUT option."""
    vol, tf = make_volume(), make_tf()
    cam, size = Camera(30.0, 20.0, 1.3), (48, 40)
    img, steps = render_reference(vol, tf, cam, size, RenderSettings(shading=False, background=(0.2, 0.4, 0.6, 1.0)),
                                  return_steps=True)
    assert img.shape == (40, 48, 4) and img.dtype == np.float32 and steps.shape == (40, 48)
    # corners miss the volume: pure background, no samples
    np.testing.assert_allclose(img[0, 0], (0.2, 0.4, 0.6, 1.0), atol=1e-7)
    assert steps[0, 0] == 0
    # top row first, head up: a slab at the top (high z) of the volume lands in the image's top half
    slab = np.full(vol.voxels.shape, -1000, np.int16)
    slab[-4:] = 500
    clear = RenderSettings(shading=False, background=(0, 0, 0, 0))
    top = render_reference(Volume(slab, vol.spacing, vol.affine), tf, Camera(), size, clear)
    rows = top[..., 3].max(axis=1)
    assert rows[: size[1] // 2].max() > 0.9 and rows[size[1] // 2:].max() == 0.0
    # early termination at max_alpha: A stops within one sample's opacity above it
    a_step = 1 - (1 - 0.96) ** (0.5 * min(vol.spacing) / tf.unit_distance_mm)
    stopped = render_reference(vol, tf, cam, size, RenderSettings(shading=False, background=(0, 0, 0, 0),
                                                                  max_alpha=0.5))[..., 3]
    assert 0.5 <= stopped.max() <= 0.5 + 0.5 * a_step + 1e-6
    # the LUT path agrees with the exact TF to the LUT's precision
    lut = render_reference(vol, tf, cam, size, RenderSettings(shading=False, background=(0.2, 0.4, 0.6, 1.0)),
                           tf_source="lut")
    assert diff(img, lut)[0] < 5e-5
    with pytest.raises(ValueError):
        render_reference(vol, tf, cam, size, tf_source="nearest")
