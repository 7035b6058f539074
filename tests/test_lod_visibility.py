"""Visibility weights W = T^2 from the camera (mrviewer.preprocess.lod.visibility, issue 13 point 3).

Checked against geometry that has one right answer (an opaque slab in front of the patient, seen
from the front and from behind; a transparent TF) and against the numpy reference ray caster's
per-block compositing weights (:func:`mrviewer.reference.block_contributions`).

Agreement (MEASURED on the 160^3 phantom below, 10^3 blocks, bone preset, 96x96 reference rays at
0.5-voxel steps followed to the end, the default 96-ray grid at level 3), az 0 / az 60 el 20, and in
brackets the same W put to the test with the opposite camera (what a wrong camera gives):

    Spearman rho(W, reference T_max^2), blocks the reference rays reach   0.62 / 0.81  (-0.08 / -0.11)
    Spearman rho(W, reference contribution), blocks the reference draws   0.33 / 0.44  (-0.03 / -0.34)
    share of the reference's image contribution in blocks with W >= 0.1  0.990 / 0.997 (0.74 / 0.70)
    top decile of contribution with W > 0.5                              1.00 / 1.00  (0.59 / 0.48)
    hidden blocks (reference T^2 < 1e-4) with W > 0.1                     0.08 / 0.20  (0.89 / 1.00)

rho(W, contribution) is modest by design: W is the largest T^2 with which the block is *entered*,
so every block in front shares W = 1 whatever it draws (its own opacity is the distortion's
business, see the module notes); what W must get right is *which* blocks are seen, and that the
other figures measure. Floors: rho(W, T^2) > 0.5, rho(W, contribution) > 0.2, share > 0.95, top
decile 0.9, hidden-but-weighted < 0.3: below the measured values (deterministic: a fixed phantom)
with a margin of 0.1 or more, and each failed by the wrong camera.
"""
from __future__ import annotations

import numpy as np
import pytest

from mrviewer.preprocess.blocking import build_pyramid
from mrviewer.camera import Camera, model_matrix
from mrviewer.preprocess.lod.visibility import (block_extinction, block_weights, coarse_rays, floor_weights,
                                     spacing_of)
from mrviewer.rays import make_rays
from mrviewer.reference import block_contributions, render_reference
from mrviewer.transfer import TransferFunction, load_preset
from mrviewer.volume import Volume
from mrviewer.render.raycast import RenderSettings


#: Opaque above 400 HU: 0.9 per mm (16 mm of it leave T = 1e-16).
OPAQUE = TransferFunction.from_points("opaque", [[-1000, 1, 1, 1, 0.0], [200, 1, 1, 1, 0.0],
                                                 [400, 1, 1, 1, 0.9], [3000, 1, 1, 1, 0.9]])
CLEAR = TransferFunction.from_points("clear", [[-1000, 1, 1, 1, 0.0], [3000, 1, 1, 1, 0.0]])


def _slab_volume():
    """64^3 air, 4^3 blocks; an opaque slab over block row by = 1 (y 16..31: anterior of the middle)
    and a bone blob in block row by = 2 behind it (from the front). Identity affine: voxel y grows
    toward posterior (+y in LPS), and the anterior camera (az 0) looks along +y."""
    rng = np.random.default_rng(1)
    v = (-1000 + rng.normal(0, 5, (64, 64, 64))).astype(np.int16)
    v[:, 16:32, :] = 1000
    v[24:40, 36:44, 24:40] = 1200
    return Volume(v, (1.0, 1.0, 1.0), np.eye(4), "CT", "HU")


@pytest.fixture(scope="module")
def slab():
    vol = _slab_volume()
    return vol, build_pyramid(vol.voxels), model_matrix(vol.shape_xyz, vol.affine)


def test_coarse_rays_are_the_ray_casters_rays():
    vol = _slab_volume()
    m = model_matrix(vol.shape_xyz, vol.affine)
    cam = Camera(azimuth=30, elevation=20, zoom=1.3, pan=(0.1, -0.05))
    for size in ((40, 30), (24, 36)):
        a = coarse_rays(m, cam, size, size)
        b = make_rays(m, cam, *size)
        for x, y in zip(a, b):
            np.testing.assert_allclose(x, y, atol=1e-12)
    o, d, _ = coarse_rays(m, cam, (800, 400), 64)
    assert o.shape == (64 * 32, 3)


def test_anterior_slab_hides_what_is_behind_it(slab):
    vol, pyr, m = slab
    for az, front, behind, before in ((0, 1, (2, 3), 0), (180, 1, (0,), (2, 3))):
        w = block_weights(pyr, OPAQUE, Camera(azimuth=az), m, (128, 128), level=2).reshape(pyr.grid)
        by = w.transpose(1, 0, 2).reshape(4, -1)            # [by, (bz, bx)]
        assert by[front].min() > 0.99, (az, by[front].min())            # the slab's front face
        for b in np.atleast_1d(before):
            assert by[b].min() > 0.99                                   # air in front of the slab
        for b in behind:
            assert by[b].max() < 1e-3, (az, b, by[b].max())
    # The same from level 3 (cells of 8 voxels) and the defaults.
    w = block_weights(pyr, OPAQUE, Camera(), m, (128, 128)).reshape(pyr.grid)
    assert w[:, 1].min() > 0.99 and w[:, 2:].max() < 1e-3


def test_transparent_tf_weights_every_reached_block_one(slab):
    vol, pyr, m = slab
    cam = Camera(azimuth=35, elevation=25, zoom=4.0, pan=(0.3, 0.2))   # some blocks out of view
    size, rays = (60, 45), (60, 45)
    w = block_weights(pyr, CLEAR, cam, m, size, rays=rays)            # defaults: 8-voxel steps
    fine = block_weights(pyr, CLEAR, cam, m, size, rays=rays, level=1, step=0.5)   # 1-voxel steps
    # Every block the same rays pass through, found by dense sampling (0.05 voxel steps).
    o, d, _ = make_rays(m, cam, *size)
    from mrviewer.rays import intersect_unit_box
    t0, t1 = intersect_unit_box(o, d)
    hit = t0 < t1
    dims = np.array(vol.shape_xyz, float)
    u = np.linspace(0, 1, 2000)[None, :]
    t = t0[hit, None] + (t1[hit] - t0[hit])[:, None] * u
    v = np.clip(np.floor((o[hit, None, :] + t[..., None] * d[hit, None, :]) * dims / 16), 0, 3).astype(int)
    reached = np.zeros(pyr.n_blocks, bool)
    reached[((v[..., 2] * 4 + v[..., 1]) * 4 + v[..., 0]).ravel()] = True
    assert 0 < reached.sum() < pyr.n_blocks                 # the view leaves some blocks out
    for x in (w, fine):
        assert np.all(x[~reached] == 0.0)
        assert np.all(x[x > 0] == 1.0)
    # Point samples miss blocks whose corner a ray clips by less than a step. Measured: 1-voxel
    # steps find 37 of the 38 blocks, 8-voxel steps (the defaults) 36.
    assert np.count_nonzero(fine == 1.0) >= reached.sum() - 1
    assert np.count_nonzero(w == 1.0) >= 0.9 * reached.sum()


def test_floor_weights_axis_views():
    v = np.full((64, 64, 64), -1000, np.int16)
    v[8:56, 8:56, 8:56] = 1000                                 # an opaque cube, 3 blocks deep
    v[24:40, 24:40, 24:40] = -1000                             # hollow inside
    vol = Volume(v, (1.0, 1.0, 1.0), np.eye(4))
    pyr = build_pyramid(v)
    m = model_matrix(vol.shape_xyz, vol.affine)
    f = floor_weights(pyr, OPAQUE, m, level=2).reshape(pyr.grid)
    assert f.shape == (4, 4, 4) and f.min() >= 0 and f.max() <= 1
    # Blocks touching the outside are seen from some axis; the cavity's blocks (1..2)^3 are not.
    assert f[1:3, 1:3, 1:3].max() < 1e-3
    outer = np.ones((4, 4, 4), bool)
    outer[1:3, 1:3, 1:3] = False
    assert f[outer].min() > 0.99
    # A transparent TF: every block 1.
    assert np.all(floor_weights(pyr, CLEAR, m) == 1.0)


def test_arguments_and_reduce_sum(slab):
    vol, pyr, m = slab
    np.testing.assert_allclose(spacing_of(m, pyr), vol.spacing)
    ext = block_extinction(pyr, OPAQUE, 3)
    assert ext.shape == (pyr.n_blocks, 2, 2, 2) and ext.dtype == np.float32
    a = block_weights(pyr, OPAQUE, Camera(), m, (64, 64), extinction=ext)
    np.testing.assert_array_equal(a, block_weights(pyr, OPAQUE, Camera(), m, (64, 64)))
    s = block_weights(pyr, OPAQUE, Camera(), m, (64, 64), reduce="sum").reshape(pyr.grid)
    assert s.max() == pytest.approx(1.0) and s.min() >= 0.0
    assert s[:, 1].sum() > 100 * s[:, 2:].sum()             # the slab draws, what is behind not
    with pytest.raises(ValueError):
        block_weights(pyr, OPAQUE, Camera(), m, (64, 64), reduce="mean")
    with pytest.raises(ValueError):
        block_weights(pyr, OPAQUE, Camera(), m, (64, 64), extinction=ext[:, :1])
    with pytest.raises(ValueError):
        block_extinction(pyr, OPAQUE, 0)


def test_reference_contributions_sum_to_the_image_alpha(slab):
    vol, pyr, m = slab
    tf = TransferFunction.from_points("soft", [[-1000, 1, 1, 1, 0.0], [200, 1, 1, 1, 0.0],
                                               [1300, 1, 1, 1, 0.05]])
    cam = Camera(azimuth=20, elevation=10)
    con, tmax = block_contributions(vol, tf, cam, (24, 24), step=0.5)
    img = render_reference(vol, tf, cam, (24, 24), RenderSettings(step=0.5, shading=False, background=(0, 0, 0, 0)))
    assert con.sum() == pytest.approx(float(img[..., 3].astype(np.float64).sum()), rel=1e-5)
    assert tmax.max() == 1.0 and np.all((tmax >= 0) & (tmax <= 1))


@pytest.fixture(scope="module")
def phantom():
    from benchmarks.phantom import phantom_volume
    vol = phantom_volume(160)
    return vol, build_pyramid(vol.voxels), model_matrix(vol.shape_xyz, vol.affine)


def _spearman(a, b):
    from scipy.stats import spearmanr
    return float(spearmanr(a, b)[0])


@pytest.mark.parametrize("az,el", [(0, 0), (60, 20)])
def test_agrees_with_the_reference_ray_caster(phantom, az, el):
    vol, pyr, m = phantom
    tf = load_preset("bone")
    cam = Camera(azimuth=az, elevation=el)
    size = (96, 96)
    con, tmax = block_contributions(vol, tf, cam, size, step=0.5, max_alpha=1.0)
    drawn, reached = con > 0, tmax > 0
    hidden = reached & (tmax ** 2 < 1e-4)
    top = con >= np.quantile(con[drawn], 0.9)
    assert hidden.sum() > 30 and top.sum() > 30

    def figures(w):
        return (_spearman(w[reached], tmax[reached] ** 2), _spearman(w[drawn], con[drawn]),
                con[w >= 0.1].sum() / con.sum(), np.mean(w[top] > 0.5), np.mean(w[hidden] > 0.1))

    rho_t, rho_c, share, top_ok, hidden_seen = figures(block_weights(pyr, tf, cam, m, size))
    assert rho_t > 0.5 and rho_c > 0.2 and share > 0.95 and top_ok >= 0.9 and hidden_seen < 0.3, \
        (rho_t, rho_c, share, top_ok, hidden_seen)
    # The test can fail: the weights of the opposite view fail every floor.
    rho_t, rho_c, share, top_ok, hidden_seen = figures(
        block_weights(pyr, tf, Camera(azimuth=az + 180, elevation=-el), m, size))
    assert rho_t < 0.5 and rho_c < 0.2 and share < 0.95 and top_ok < 0.9 and hidden_seen > 0.3


def _cells_brute(vol, pyr, fn):
    """Mean of fn(v) over each 8^3 cell of level-0 voxels (edge padding included): (n_blocks, 2, 2, 2)."""
    from mrviewer.preprocess.blocking import gather_level0
    v0 = gather_level0(vol.voxels, np.arange(pyr.n_blocks), 16, pyr.pad_value)
    return fn(v0.astype(np.float64)).reshape(-1, 2, 8, 2, 8, 2, 8).mean(axis=(2, 4, 6))


def test_cell_extinction_is_the_transmittance_of_each_cell():
    from mrviewer.preprocess.lod.statistics import bin_average, distortion_stats, value_bins
    from mrviewer.preprocess.lod.visibility import cell_extinction, extinction_of
    rng = np.random.default_rng(4)
    # Values 0..200 (fewer integers than bins: every bin one integer, so the mean is exact), 40^3 with
    # edge blocks (padding counts, as in the pyramid's level-3 means).
    v = rng.integers(0, 201, (40, 37, 45)).astype(np.int16)
    vol = Volume(v, (1.0, 1.0, 1.0), np.eye(4), "CT", "HU")
    pyr = build_pyramid(v)
    tf = TransferFunction.from_points("ramp", [[0, 1, 1, 1, 0.0], [120, 1, 1, 1, 0.6], [200, 1, 1, 1, 0.95]])
    L = 8.0

    def transmittance(x):
        return np.exp(-extinction_of(tf, x) * L)

    want = -np.log(_cells_brute(vol, pyr, transmittance)) / L
    got = cell_extinction(distortion_stats(v, pyr, 256, "trilinear"), tf, L)
    assert got.shape == (pyr.n_blocks, 2, 2, 2) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    # Coarse bins (16 integers each): the cells' mean transmittance within the largest deviation of
    # a value's transmittance from its bin's mean.
    stats = distortion_stats(v, pyr, 13, "trilinear")
    x = np.arange(0, 201)
    bar = bin_average(stats, lambda y: transmittance(y)[:, None])[:, 0]
    bound = np.abs(transmittance(x) - bar[value_bins(x, 0, 200, 13)]).max()
    err = np.abs(np.exp(-cell_extinction(stats, tf, L) * L) - np.exp(-want * L)).max()
    assert 0 < err <= bound + 1e-6
    with pytest.raises(ValueError, match="length_mm"):
        cell_extinction(stats, tf, 0.0)


def test_a_thin_plate_hides_what_is_behind_it_under_cell_extinction():
    """A 3-voxel bone plate in air inside 8-voxel cells: the cells' mean value (-250 HU) is clear under
    the TF, so the level-3 means let every ray through (W = 1 behind the plate). The cells'
    transmittance lets through the share of their voxels that are air: 5 of 8 (T = 5/8, W = 0.39)."""
    from mrviewer.preprocess.lod.statistics import distortion_stats
    from mrviewer.preprocess.lod.visibility import cell_extinction
    v = np.full((64, 64, 64), -1000, np.int16)
    v[:, 17:20, :] = 1000                                    # y 17..19, inside block row by = 1
    vol = Volume(v, (1.0, 1.0, 1.0), np.eye(4), "CT", "HU")
    pyr = build_pyramid(v)
    m = model_matrix(vol.shape_xyz, vol.affine)
    ext = cell_extinction(distortion_stats(v, pyr, 256, "trilinear"), OPAQUE, 8.0)
    means = block_weights(pyr, OPAQUE, Camera(), m, (128, 128)).reshape(pyr.grid)
    cells = block_weights(pyr, OPAQUE, Camera(), m, (128, 128), extinction=ext).reshape(pyr.grid)
    assert means[:, 1].min() > 0.99 and cells[:, 1].min() > 0.99      # the plate's own blocks: seen
    assert means[:, 2:].min() > 0.99                                  # the level-3 means: no plate
    behind = cells[:, 2:]
    assert np.allclose(behind, (5 / 8) ** 2, atol=0.02), (behind.min(), behind.max())   # the plate shows
    fl = floor_weights(pyr, OPAQUE, m, extinction=ext).reshape(pyr.grid)
    assert fl[:, 2:].max() > 0.99                                     # seen from the sides and behind
