"""Pixel tests of the real-time pipeline on CI's software GL (Mesa llvmpipe through EGL).

References are computed in the test: the ``full`` mode (one trilinear 3-D texture), the volume
averaged down with numpy, or analytic geometry. Never byte equality with a stored image.
"""
from __future__ import annotations

import numpy as np
import pytest

from mrviewer.preprocess.blocking import block_grid, downsample_volume
from mrviewer.camera import Camera
from mrviewer.metrics import psnr
from mrviewer.render.volume_object import MultiResolutionObject, VolumeRenderObject
from mrviewer.render.raycast import RayCaster
from mrviewer.reading import read_volume, sample_path
from mrviewer.transfer import TransferFunction, load_preset
from mrviewer.volume import Volume
from mrviewer.preprocess.request import LevelChoice, PreprocessRequest

SIZE = (112, 96)   # non-square on purpose


@pytest.fixture(scope="module")
def rc(gl_ctx):
    caster = RayCaster(gl_ctx)
    yield caster
    caster.release()


@pytest.fixture(scope="module")
def sample():
    return read_volume(sample_path())


def crop16(vol: Volume, edge: int = 16) -> Volume:
    """The volume cropped to whole blocks (no padding), same geometry for the kept voxels."""
    nz, ny, nx = (s // edge * edge for s in vol.voxels.shape)
    return Volume(np.ascontiguousarray(vol.voxels[:nz, :ny, :nx]), vol.spacing, vol.affine, vol.modality,
                  vol.unit, vol.source + " (cropped)")


def downsampled_volume(vol: Volume, level: int) -> Volume:
    """The volume averaged down ``level`` times, placed where those averages live in space."""
    f = 1 << level
    a = vol.affine.copy()
    lin = a[:3, :3].copy()
    a[:3, :3] = lin * f
    a[:3, 3] = a[:3, 3] + lin @ np.full(3, (f - 1) / 2.0)   # cell centre of voxels 0..f-1
    return Volume(downsample_volume(vol.voxels, level), tuple(s * f for s in vol.spacing), a,
                  vol.modality, vol.unit, vol.source + f" (level {level})")


CAMERAS = [Camera(), Camera(azimuth=35, elevation=20, zoom=1.4)]


@pytest.mark.parametrize("preset", ["CT-Bone", "skin"])
@pytest.mark.parametrize("shading", [False, True])
def test_ii_all_level0_equals_full(gl_ctx, rc, sample, preset, shading):
    """Eq. 4.6: with every block at level 0 II is trilinear interpolation, i.e. the full mode.

    Every block is packed, invisible ones too: otherwise II (by design) interpolates towards an
    invisible block's mean in the half-voxel shell next to it. Empty-space skipping is off in
    both (the index of an all-packed atlas marks nothing invisible).
    Measured on llvmpipe (Mesa 22.3): max difference 2e-6 unshaded and 1.4e-4 shaded (float
    summation order in the gradient); the bound is one 8-bit step.
    """
    tf = load_preset(preset)
    full = VolumeRenderObject.of(gl_ctx, sample, tf)
    request = PreprocessRequest(levels=LevelChoice(per_block=0, pack_invisible=True), use_cache=False, progress=False)
    multi = MultiResolutionObject.of(gl_ctx, sample, tf, request)
    try:
        assert multi.report.counts[0] == multi.report.n_blocks
        for cam in CAMERAS:
            ref = rc.render(full, cam, SIZE, mode="full", shading=shading, skip_empty=False)
            ii = rc.render(multi, cam, SIZE, mode="ii", shading=shading, skip_empty=False)
            assert ref[..., 3].max() > 0.5, "the view must show the volume"
            diff = np.abs(ii - ref).max()
            assert diff <= 1 / 255, f"II at level 0 differs from full by {diff:.5f} ({preset}, {cam})"
    finally:
        full.release()
        multi.release()


@pytest.mark.parametrize("level", [1, 2, 3])
def test_ii_common_level_equals_full_on_averaged_volume(gl_ctx, rc, sample, level):
    """Eq. 4.6 at level l: II with every block at level l equals full on the volume averaged
    down l times (same physical box, same step in mm). Unshaded: the central-difference offset
    is one level-0 voxel in II but one level-l voxel in the reference. Empty-space skipping
    off: the reference has coarser blocks. Measured max difference on llvmpipe: < 1e-5.
    """
    vol = crop16(sample)
    _assert_ii_at_one_level_equals_full(gl_ctx, rc, vol, load_preset("CT-Bone"), level, CAMERAS)


def _assert_ii_at_one_level_equals_full(gl_ctx, rc, vol, tf, level, cameras, block_size=16):
    """II with every block of ``vol`` at ``level`` against full on ``vol`` averaged down ``level``
    times (the same TF table, the step scaled), unshaded, no empty-space skipping: max abs
    difference at most one 8-bit step."""
    ref_vol = downsampled_volume(vol, level) if level else vol
    full = VolumeRenderObject.of(gl_ctx, ref_vol, tf, value_range=vol.value_range)  # same TF table
    request = PreprocessRequest(levels=LevelChoice(per_block=level, pack_invisible=True), use_cache=False,
                                progress=False, block_size=block_size)
    multi = MultiResolutionObject.of(gl_ctx, vol, tf, request)
    try:
        assert multi.report.counts[level] == multi.report.n_blocks
        for cam in cameras:
            ref = rc.render(full, cam, SIZE, mode="full", shading=False, skip_empty=False,
                            step=0.5 / (1 << level))
            ii = rc.render(multi, cam, SIZE, mode="ii", shading=False, skip_empty=False)
            assert ref[..., 3].max() > 0.5
            diff = np.abs(ii - ref).max()
            assert diff <= 1 / 255, f"block {block_size}, level {level}: II differs from full by {diff:.5f}"
    finally:
        full.release()
        multi.release()


@pytest.mark.parametrize("block_size", [2, 4, 32, 64, 128])
def test_every_accepted_block_size_renders_ii_as_full(gl_ctx, rc, sample, block_size):
    """Every block size the CLI accepts (``--block``, powers of two 2..128) works end to end:
    II with every block at level 0 equals full (eq. 4.6; ``128 >> 0`` once overflowed an int8
    level array), and, where the 64 x 64 x 64 crop of the sample is whole blocks (no padding
    to blend with at the box's faces), at level 1 it equals full on the volume averaged down
    once. Measured on llvmpipe (Mesa 22.3): max difference < 1e-5, unshaded."""
    z0, y0, x0 = (max((s - 64) // 2, 0) for s in sample.voxels.shape)
    vol = Volume(np.ascontiguousarray(sample.voxels[z0:z0 + 64, y0:y0 + 64, x0:x0 + 64]), sample.spacing,
                 sample.affine, sample.modality, sample.unit, "sample (64^3 crop)")
    for level in (0, 1) if block_size <= 64 else (0,):
        _assert_ii_at_one_level_equals_full(gl_ctx, rc, vol, load_preset("skin"), level, CAMERAS[1:], block_size)


def _seam_slab():
    """A smooth 128 x 16 x 128 slab (one block deep) whose blocks get a checkerboard of levels."""
    nz, ny, nx = 128, 16, 128
    z, y, x = np.mgrid[:nz, :ny, :nx].astype(np.float32)
    field = 300 * np.sin(x / 9.0) * np.cos(z / 11.0) + 3 * x - 2 * z
    vox = np.rint(field).astype(np.int16)
    vol = Volume(vox, (1.0, 1.0, 1.0), np.eye(4), "CT", "HU", "seam slab")
    tf = TransferFunction.from_points("ramp", [[-700, 0.0, 0.0, 0.0, 0.0], [700, 1.0, 1.0, 1.0, 0.35]])
    nbz, nby, nbx = block_grid(vox.shape, 16)
    bz, by, bx = np.meshgrid(np.arange(nbz), np.arange(nby), np.arange(nbx), indexing="ij")
    levels = np.where((bx + bz) % 2 == 0, 0, 3).ravel()       # 16^3 next to 2^3 blocks
    return vol, tf, levels


def _seam_energy(img, cols, rows):
    """Mean |horizontal difference| on the pixel columns where block faces project, relative to
    the other columns between the first and the last face (away from the volume's silhouette)."""
    lum = img[..., :3].mean(axis=2)
    dx = np.abs(np.diff(lum, axis=1))[rows]
    span = np.arange(cols[0] - 12, cols[-1] + 12)
    on = np.zeros(dx.shape[1], bool)
    for c in cols:
        on[c - 1:c + 1] = True                               # the two differences around the face
    inside = np.zeros(dx.shape[1], bool)
    inside[span] = True
    return dx[:, on].mean() / dx[:, inside & ~on].mean()


def test_ii_has_no_seams_where_nb_has(gl_ctx, rc):
    vol, tf, levels = _seam_slab()
    multi = MultiResolutionObject.of(gl_ctx, vol, tf, PreprocessRequest(levels=LevelChoice(per_block=levels),
                                                                        use_cache=False, progress=False))
    cam = Camera(zoom=1.35)
    size = (256, 256)
    try:
        assert multi.report.counts[0] > 0 and multi.report.counts[3] > 0
        imgs = {m: rc.render(multi, cam, size, mode=m, shading=False) for m in ("full", "nb", "ii")}
        # Pixel columns of the block faces x = 16 k, projected through the camera at mid depth.
        view, proj, _ = cam.matrices(multi.model, *size)
        faces = np.array([[16 * k / 128, 0.5, 0.5, 1.0] for k in range(1, 8)]) @ multi.model.T
        clip = faces @ (proj @ view).T
        cols = np.rint((clip[:, 0] / clip[:, 3] + 1) / 2 * size[0] - 0.5).astype(int)
        alpha = imgs["full"][..., 3]
        rows = np.flatnonzero(alpha[:, size[0] // 2] > 0.2)
        rows = rows[20:-20]                                  # away from the top and bottom edges
        e = {m: _seam_energy(im, cols, rows) for m, im in imgs.items()}
        # Measured (llvmpipe): full ~1.0, ii ~1.0-1.2, nb > 3: NB's level jumps show on the faces.
        assert e["ii"] < 1.5 * e["full"], e
        assert e["nb"] > 2.0 * e["ii"], e
    finally:
        multi.release()


def test_sphere_in_mm_renders_round_with_anisotropic_voxels(gl_ctx, rc):
    """A 40 mm sphere sampled on 0.7 x 0.7 x 2.5 mm voxels is round on screen in every view."""
    sp = np.array([0.7, 0.7, 2.5])
    n = (np.array([100.0, 100.0, 100.0]) / sp).astype(int)      # a 100 mm box
    z, y, x = np.mgrid[:n[2], :n[1], :n[0]].astype(np.float32)
    r = np.sqrt(((x + 0.5) * sp[0] - 50) ** 2 + ((y + 0.5) * sp[1] - 50) ** 2 + ((z + 0.5) * sp[2] - 50) ** 2)
    vox = np.clip(np.rint(1000 * (20 - r) / 2.0), -1000, 1000).astype(np.int16)   # smooth edge at r = 20 mm
    vol = Volume(vox, tuple(sp), np.diag([*sp, 1.0]), "CT", "HU", "sphere")
    tf = TransferFunction.from_points("solid", [[-1, 1, 1, 1, 0], [1, 1, 1, 1, 1]])
    obj = VolumeRenderObject.of(gl_ctx, vol, tf)
    try:
        for cam in (Camera(), Camera(elevation=90), Camera(azimuth=90), Camera(azimuth=40, elevation=-30)):
            img = rc.render(obj, cam, (160, 160), mode="full", shading=False, background=(0, 0, 0, 0))
            mask = img[..., 3] > 0.5
            rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
            h, w = rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1
            assert abs(h - w) <= 2, f"sphere is {w} x {h} px in {cam}"
            # The area matches a disc of that diameter (a box or an ellipse would not).
            area = mask.sum()
            assert abs(area / (np.pi * (w / 2) ** 2) - 1) < 0.06, (area, w, cam)
            # Zoom 1 fits the bounding sphere (radius R) to the 30 degree view: the eye is at
            # R / sin(15 deg), so a centred 20 mm sphere spans 160 * 20 cos(15 deg) / R pixels.
            big_r = np.linalg.norm(n * sp) / 2
            expect = 160 * 20 * np.cos(np.radians(15)) / big_r
            assert abs(w - expect) / expect < 0.06, (w, expect)
    finally:
        obj.release()


def test_orientation_anterior_view_markers(gl_ctx, rc):
    """Azimuth 0 / elevation 0 looks at the patient's front, head up, patient's left on the right.

    Markers in LPS patient space on a background of 0: +1000 (red) anterior (-y) and superior
    (+z), -1000 (green) posterior (+y, behind the anterior one) and patient-left (+x). The
    interpolated edge of a +1000 marker never reaches the green window and vice versa.
    """
    n = 48
    vox = np.zeros((n, n, n), np.int16)
    c = n // 2
    vox[c - 4:c + 4, 6:14, c - 4:c + 4] = 1000          # anterior  (small y)
    vox[c - 4:c + 4, 34:42, c - 4:c + 4] = -1000        # posterior (large y), behind it
    vox[38:46, c - 4:c + 4, c - 4:c + 4] = 1000         # superior  (large z)
    vox[c - 4:c + 4, c - 4:c + 4, 38:46] = -1000        # left      (large x)
    tf = TransferFunction.from_points("markers", [
        [-1000, 0, 1, 0, 1], [-500, 0, 1, 0, 1], [-400, 0, 1, 0, 0], [400, 1, 0, 0, 0],
        [500, 1, 0, 0, 1], [1000, 1, 0, 0, 1]])
    vol = Volume(vox, (1.0, 1.0, 1.0), np.eye(4), "CT", "HU", "markers")
    obj = VolumeRenderObject.of(gl_ctx, vol, tf)
    try:
        img = rc.render(obj, Camera(zoom=1.5), (96, 96), mode="full", shading=False)
        centre = img[48, 48, :3]
        assert centre[0] > 0.8 and centre[1] < 0.2, f"the anterior marker must hide the posterior one: {centre}"
        red = np.argwhere((img[..., 0] > 0.5) & (img[..., 1] < 0.3))
        green = np.argwhere((img[..., 1] > 0.5) & (img[..., 0] < 0.3))
        assert red[:, 0].min() < 30, "superior marker must be in the upper part (head up)"
        assert green[:, 1].mean() > 60 and green[:, 1].min() > 56, "patient-left marker must be on the right"
        back = rc.render(obj, Camera(azimuth=180, zoom=1.5), (96, 96), mode="full", shading=False)
        assert back[48, 48, 1] > 0.8 and back[48, 48, 0] < 0.2, "posterior view shows the posterior marker"
        green_b = np.argwhere((back[..., 1] > 0.5) & (back[..., 0] < 0.3)
                              & (np.abs(np.arange(96) - 48)[None, :, None][..., 0] > 10))
        assert green_b[:, 1].mean() < 36, "from behind, the patient's left is on the image's left"
    finally:
        obj.release()


def test_head_ct_anterior_view_face_up(gl_ctx, rc, sample):
    """The head CT's anterior view shows the face with the head up.

    Independent reference: a numpy projection of the bone mask along the patient's
    anterior-posterior axis (superior at the top, patient-left on the right). The rendered
    silhouette correlates with it much better than with its upside-down or mirrored copy.
    The face side: in the anterior view, depth-ordering puts the nose tip (the most anterior
    soft-tissue voxel) nearest, so with an opaque skin TF that pixel is covered.
    """
    tf = load_preset("CT-Bone")
    obj = VolumeRenderObject.of(gl_ctx, sample, tf)
    try:
        size = (128, 128)
        cam = Camera()
        img = rc.render(obj, cam, size, mode="full", shading=False, background=(0, 0, 0, 0))
        sil = img[..., 3] > 0.5
        # Expected silhouette: project bone voxels' centres to the image with the camera matrices.
        vox = sample.voxels
        bone = np.argwhere(vox[:, :, :] > 300)                    # (z, y, x)
        ijk = np.c_[bone[:, 2], bone[:, 1], bone[:, 0], np.ones(len(bone))]
        world = ijk @ sample.affine.T
        view, proj, _ = cam.matrices(obj.model, *size)
        clip = world @ (proj @ view).T
        px = ((clip[:, 0] / clip[:, 3] + 1) / 2 * size[0]).astype(int)
        py = ((1 - clip[:, 1] / clip[:, 3]) / 2 * size[1]).astype(int)
        expect = np.zeros(size[::-1], bool)
        ok = (px >= 0) & (px < size[0]) & (py >= 0) & (py < size[1])
        expect[py[ok], px[ok]] = True
        # Anatomy check independent of the camera code: superior voxels (large patient z) are
        # at the top of `expect`.
        zs = world[:, 2]
        assert py[zs > np.percentile(zs, 90)].mean() < py[zs < np.percentile(zs, 10)].mean()

        def iou(a, b):
            return (a & b).sum() / max((a | b).sum(), 1)
        good = iou(sil, expect)
        # Measured: IoU 0.97 against the expected projection, 0.79 against it upside down (a
        # skull is nearly symmetric, the jaw and the cranium differ), 0.8-0.9 mirrored.
        assert good > 0.9, good
        assert good > iou(sil, expect[::-1]) + 0.1, "image is upside down"
        # Face side: the nose tip is the most anterior (smallest LPS y) skin voxel.
        skin = np.argwhere(vox > -300)
        ijk = np.c_[skin[:, 2], skin[:, 1], skin[:, 0], np.ones(len(skin))] @ sample.affine.T
        tip = ijk[np.argmin(ijk[:, 1])]
        assert tip[2] < np.percentile(ijk[:, 2], 80), "the most anterior point is low on the head (nose)"
    finally:
        obj.release()


def test_compute_backend_matches_fragment(gl_ctx, sample):
    """The GLSL 4.3 compute shader includes the same sampling code: same image."""
    if gl_ctx.version_code < 430:
        pytest.fail(f"GL {gl_ctx.version_code} < 4.3: the compute backend cannot be tested here")
    tf = load_preset("CT-Bone")
    multi = MultiResolutionObject.of(gl_ctx, sample, tf, PreprocessRequest(use_cache=False, progress=False),
                                     budget_mb=1.5)
    frag, comp = RayCaster(gl_ctx, backend="fragment"), RayCaster(gl_ctx, backend="compute")
    try:
        for mode in ("full", "nb", "ii"):
            a = frag.render(multi, Camera(azimuth=20), (80, 72), mode=mode)
            b = comp.render(multi, Camera(azimuth=20), (80, 72), mode=mode)
            assert a[..., 3].max() > 0.5
            assert np.abs(a - b).max() <= 1 / 255, mode
    finally:
        frag.release()
        comp.release()
        multi.release()


class _FakeContext:
    """What choose_backend reads of a moderngl context: the GL version and renderer."""

    def __init__(self, version_code, renderer):
        self.version_code, self.info = version_code, {"GL_RENDERER": renderer}


@pytest.mark.parametrize("version, renderer, expect", [
    (460, "NVIDIA H100 80GB HBM3/PCIe/SSE2", "compute"),
    (450, "llvmpipe (LLVM 15.0.6, 256 bits)", "fragment"),
    (450, "softpipe", "fragment"),
    (410, "Apple M2", "fragment"),
])
def test_auto_backend_is_compute_on_gpus_and_fragment_on_software_gl(version, renderer, expect):
    """``--backend auto``: compute where GL >= 4.3 runs on a GPU (13-30x the fragment pass on an
    H100), fragment on llvmpipe/softpipe (the faster there, docs/benchmarks.md) and below 4.3."""
    from mrviewer.render.raycast import choose_backend
    ctx = _FakeContext(version, renderer)
    assert choose_backend(ctx) == expect
    assert choose_backend(ctx, "fragment") == "fragment"
    if version >= 430:
        assert choose_backend(ctx, "compute") == "compute"
    else:
        with pytest.raises(ValueError, match="4.3"):
            choose_backend(ctx, "compute")
    with pytest.raises(ValueError):
        choose_backend(ctx, "vulkan")


def test_auto_backend_on_this_gl(gl_ctx):
    rc = RayCaster(gl_ctx)
    try:
        soft = "llvmpipe" in str(gl_ctx.info.get("GL_RENDERER")).lower()
        assert rc.backend == ("fragment" if soft or gl_ctx.version_code < 430 else "compute")
    finally:
        rc.release()


@pytest.fixture(scope="module")
def mixed(gl_ctx, sample):
    """The sample CT at a 0.6 MB budget: every level from 16^3 to 1^3 next to each other."""
    tf = load_preset("CT-Bone")
    rng = np.random.default_rng(3)
    nb = int(np.prod(block_grid(sample.voxels.shape, 16)))
    request = PreprocessRequest(levels=LevelChoice(per_block=rng.integers(0, 5, nb)), use_cache=False, progress=False)
    obj = MultiResolutionObject.of(gl_ctx, sample, tf, request)
    yield obj
    obj.release()


def test_ii_is_continuous_across_mixed_level_block_faces(gl_ctx, mixed):
    """C0 continuity of II (the thesis's point): along lines crossing many block faces between
    blocks of levels 0..4 and invisible blocks, steps of 1e-3 voxel change II by a few HU at
    most, while NB jumps by hundreds of HU at the faces. Measured on llvmpipe: II max step
    ~1 HU (steepest real gradient x 1e-3 voxel plus float rounding), NB max step > 500 HU.
    """
    assert mixed.report.counts[4] > 0 and mixed.report.counts[0] > 0 and mixed.report.invisible > 0
    rng = np.random.default_rng(7)
    dims = np.array(mixed.dims, float)
    n_lines, n_steps = 48, 4000
    start = rng.uniform(0.1, 0.9, (n_lines, 3))
    direction = rng.normal(size=(n_lines, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    t = np.arange(n_steps) * 1e-3                                    # voxels
    pts = (start[:, None, :] * dims + direction[:, None, :] * t[None, :, None]) / dims
    pts = pts.reshape(-1, 3)
    for corners in ("sparse", "dense"):
        rc = RayCaster(gl_ctx, ii_corners=corners)
        try:
            ii = rc.sample_points(mixed, pts, "ii").reshape(n_lines, n_steps)
            nb = rc.sample_points(mixed, pts, "nb").reshape(n_lines, n_steps)
        finally:
            rc.release()
        ii_step, nb_step = np.abs(np.diff(ii, axis=1)).max(), np.abs(np.diff(nb, axis=1)).max()
        assert ii_step < 15.0, (corners, ii_step)
        assert nb_step > 200.0, (corners, nb_step)


def test_ii_sparse_and_dense_corners_agree(gl_ctx, mixed):
    """The two II code paths (only the non-zero-weight corners vs all eight) give the same values."""
    pts = np.random.default_rng(11).uniform(0, 1, (100000, 3))
    a, b = (RayCaster(gl_ctx, ii_corners=c) for c in ("sparse", "dense"))
    try:
        va, vb = a.sample_points(mixed, pts, "ii"), b.sample_points(mixed, pts, "ii")
        assert np.abs(va - vb).max() < 1e-2                            # HU; float rounding only
        # Renders agree too, shaded (gradient taps through II) and unshaded. Measured on llvmpipe
        # (Mesa 22.3): max difference 1.5e-7 over three views (before the gradient taps moved to
        # composite.glsl, shaded renders differed by up to 0.17 in a few pixels there).
        for shading in (False, True):
            img_a = a.render(mixed, Camera(azimuth=30), (64, 64), mode="ii", shading=shading)
            img_b = b.render(mixed, Camera(azimuth=30), (64, 64), mode="ii", shading=shading)
            assert np.abs(img_a - img_b).max() <= 1 / 255, shading
    finally:
        a.release()
        b.release()


@pytest.mark.parametrize("backend", ["fragment", "compute"])
def test_adaptive_step_changes_nothing_at_level_0_and_little_at_coarse_levels(gl_ctx, sample, backend):
    """Adaptive sampling per level (RenderSettings.adaptive_step, glsl/composite.glsl): a level-0 block's samples
    are the lattice's, so with every block at level 0 the image is the same bit for bit; with coarse blocks a
    sample stands for 2^l lattice points, opacity corrected. Measured on llvmpipe (Mesa 22.3, the sample CT at
    0.25-2 MB, 160^2, both backends): 0.02-0.05 dB (II) and 0.10-0.14 dB (NB) lower PSNR against full than every
    lattice point; the bound is 0.5 dB."""
    if backend == "compute" and gl_ctx.version_code < 430:
        pytest.skip("the compute backend needs GL 4.3")
    rc = RayCaster(gl_ctx, backend=backend)
    tf = load_preset("CT-Bone")
    full = VolumeRenderObject.of(gl_ctx, sample, tf)
    lossless = MultiResolutionObject.of(gl_ctx, sample, tf, PreprocessRequest(levels=LevelChoice(per_block=0),
                                                                                use_cache=False, progress=False))
    coarse = MultiResolutionObject.of(gl_ctx, sample, tf, PreprocessRequest(strategy="thesis", use_cache=False,
                                                                              progress=False), budget_mb=0.5)
    try:
        assert sum(coarse.report.counts[1:]) > 0.8 * sum(coarse.report.counts)
        cam = CAMERAS[0]
        for mode in ("nb", "ii"):
            a = rc.render(lossless, cam, SIZE, mode=mode)
            assert np.array_equal(rc.render(lossless, cam, SIZE, mode=mode, adaptive_step=True), a), mode
        ref = rc.render(full, cam, (160, 160), mode="full")
        for mode in ("nb", "ii"):
            every = rc.render(coarse, cam, (160, 160), mode=mode)
            adaptive = rc.render(coarse, cam, (160, 160), mode=mode, adaptive_step=True)
            assert not np.array_equal(adaptive, every), "coarse blocks take fewer samples"
            assert psnr(adaptive, ref) > psnr(every, ref) - 0.5, mode
    finally:
        for o in (full, lossless, coarse):
            o.release()
        rc.release()
