"""Empty-space skipping of whole invisible blocks (mrviewer/preprocess/skipping.py, glsl/composite.glsl).

The scene is built so that skipping too much shows: two invisible regions, -1000 and +1000,
meet at a block face, and the TF is opaque only between them (|v| < 600). Neither region's
blocks are visible, yet ``full`` (trilinear across the face) and II (blending the two means
across the face, eq. 3.4-3.6) draw a thin opaque sheet there. The blocks on either side of that
face must keep their face shells; blocks farther away may be skipped whole. A small visible
cube gives NB something to draw (NB samples invisible blocks as their means: never opaque).
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from mrviewer.preprocess.blocking import block_min_max
from mrviewer.camera import Camera
from mrviewer.render.volume_object import MultiResolutionObject, VolumeRenderObject
from mrviewer.preprocess.packing import INDEX_INVISIBLE
from mrviewer.render.raycast import RayCaster
from mrviewer.preprocess.skipping import INDEX_SKIP_WHOLE, neighbourhood_reduce, skippable_blocks
from mrviewer.transfer import TransferFunction
from mrviewer.volume import Volume
from mrviewer.preprocess.request import PreprocessRequest

BS = 16
SIZE = (64, 56)
CAMERAS = [Camera(azimuth=70, elevation=25, zoom=1.2), Camera(azimuth=110, elevation=-15, zoom=1.2)]


def make_volume() -> Volume:
    """48 x 80 x 80 voxels (z, y, x), 3 x 5 x 5 blocks: -1000 for x < 32, +1000 beyond, a cube of 0."""
    vox = np.full((48, 80, 80), -1000, np.int16)
    vox[:, :, 32:] = 1000
    vox[20:28, 36:44, 68:76] = 0                          # inside block (z 1, y 2, x 4)
    return Volume(vox, (1.0, 1.0, 1.2), np.diag([1.0, 1.0, 1.2, 1.0]), "CT", "HU", "skipping scene")


def make_tf() -> TransferFunction:
    return TransferFunction("band", color=[[-1000, 1, 0.6, 0.3], [1000, 0.3, 0.6, 1]],
                            opacity=[[-1000, 0], [-600, 0], [0, 0.9], [600, 0], [1000, 0]])


def brute_skippable(vol, tf):
    """The rule written out block by block: invisible, 26 invisible neighbours, transparent hull."""
    bmin, bmax, _ = block_min_max(vol.voxels, BS)
    nbz, nby, nbx = (-(-s // BS) for s in vol.voxels.shape)
    bmin, bmax = bmin.reshape(nbz, nby, nbx), bmax.reshape(nbz, nby, nbx)
    vis = tf.visible(bmin, bmax)
    out = np.zeros((nbz, nby, nbx), bool)
    for z, y, x in itertools.product(range(nbz), range(nby), range(nbx)):
        zs, ys, xs = (slice(max(c - 1, 0), c + 2) for c in (z, y, x))
        out[z, y, x] = (not vis[zs, ys, xs].any()) and not tf.visible(bmin[zs, ys, xs].min(), bmax[zs, ys, xs].max())
    return out


def test_neighbourhood_reduce_matches_a_loop():
    rng = np.random.default_rng(3)
    a = rng.integers(-50, 50, size=(4, 5, 6))
    got = neighbourhood_reduce(a, np.maximum)
    for z, y, x in itertools.product(*(range(s) for s in a.shape)):
        assert got[z, y, x] == a[max(z - 1, 0):z + 2, max(y - 1, 0):y + 2, max(x - 1, 0):x + 2].max()


def test_skippable_blocks_follow_the_rule():
    vol, tf = make_volume(), make_tf()
    bmin, bmax, _ = block_min_max(vol.voxels, BS)
    grid = (3, 5, 5)
    invisible = ~tf.visible(bmin, bmax).reshape(grid)
    got = skippable_blocks(invisible, bmin.reshape(grid), bmax.reshape(grid), tf)
    np.testing.assert_array_equal(got, brute_skippable(vol, tf))
    # the scene exercises every part of the rule:
    assert invisible[:, :, 1].all() and invisible[:, :, 2].all()
    assert not got[:, :, 1:3].any()                       # the hull [-1000, 1000] crosses the band
    assert got[:, :, 0].all()                             # -1000 and its -1000 neighbours
    assert not invisible[1, 2, 4] and not got[0:3, 1:4, 3].any()   # next to the visible cube
    assert got[:, 4, 3].all()                             # +1000 far from the cube


@pytest.fixture(scope="module")
def scene(gl_ctx):
    vol, tf = make_volume(), make_tf()
    full = VolumeRenderObject.of(gl_ctx, vol, tf, PreprocessRequest(block_size=BS))
    multi = MultiResolutionObject.of(gl_ctx, vol, tf, PreprocessRequest(block_size=BS, use_cache=False, progress=False),
                                     budget_mb=64)
    casters = {b: RayCaster(gl_ctx, backend=b) for b in ("fragment", "compute") if b == "fragment"
               or gl_ctx.version_code >= 430}
    yield vol, tf, full, multi, casters
    for c in casters.values():
        c.release()
    full.release()
    multi.release()


def index_words(obj) -> np.ndarray:
    z, y, x = obj.grid
    return np.frombuffer(obj._occupancy.read(), np.uint16).reshape(z, y, x, 4)[..., 3]


def test_the_uploaded_index_carries_the_flag(scene):
    vol, tf, full, multi, _ = scene
    want = brute_skippable(vol, tf)
    for obj in (full, multi):
        w = index_words(obj)
        np.testing.assert_array_equal((w & INDEX_SKIP_WHOLE) != 0, want)
        assert ((w & 0xFF) == INDEX_INVISIBLE)[want].all()


@pytest.mark.parametrize("backend", ["fragment", "compute"])
@pytest.mark.parametrize("mode", ["full", "nb", "ii"])
def test_skipping_whole_blocks_changes_no_pixel(scene, mode, backend):
    """Skip on and off give the same image (max difference measured: 0 on llvmpipe)."""
    vol, tf, full, multi, casters = scene
    assert backend in casters, "no GL 4.3 for the compute backend"
    obj = full if mode == "full" else multi
    for cam in CAMERAS:
        for shading in (False, True):
            on = casters[backend].render(obj, cam, SIZE, mode=mode, shading=shading, skip_empty=True,
                                         background=(0, 0, 0, 0))
            off = casters[backend].render(obj, cam, SIZE, mode=mode, shading=shading, skip_empty=False,
                                          background=(0, 0, 0, 0))
            assert np.abs(on - off).max() <= 1e-6, (mode, backend, cam, shading)
            if mode == "nb":
                assert (on[..., 3] > 0.5).sum() > 10                    # the cube
            else:
                assert (on[..., 3] > 0.1).mean() > 0.2                  # the sheet (measured 0.28), the cube


def test_skipping_the_sheet_blocks_would_show(gl_ctx, monkeypatch):
    """The test above can fail: flag every invisible block (NB's rule) and full and II lose the sheet."""
    import mrviewer.preprocess.lod_state as objects
    vol, tf = make_volume(), make_tf()
    monkeypatch.setattr(objects, "skippable_blocks", lambda invisible, bmin, bmax, tf: invisible)
    rc = RayCaster(gl_ctx)
    with VolumeRenderObject.of(gl_ctx, vol, tf, PreprocessRequest(block_size=BS)) as full, \
            MultiResolutionObject.of(gl_ctx, vol, tf, PreprocessRequest(block_size=BS, use_cache=False, progress=False),
                                     budget_mb=64) as multi:
        for obj, mode in ((full, "full"), (multi, "ii")):
            on = rc.render(obj, CAMERAS[0], SIZE, mode=mode, shading=False, skip_empty=True, background=(0, 0, 0, 0))
            off = rc.render(obj, CAMERAS[0], SIZE, mode=mode, shading=False, skip_empty=False,
                            background=(0, 0, 0, 0))
            assert (off[..., 3] > 0.1).mean() > 0.2
            assert (on[..., 3] > 0.1).mean() < 0.02, mode   # only the cube (measured 0.01)
    rc.release()
