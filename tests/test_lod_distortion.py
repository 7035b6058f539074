"""The distortion table D[b, l] (mrviewer.preprocess.lod.distortion; Ljung et al. 2004, DESIGN.md eq.):
exact reference, fast statistics path against it within the binning bound, structural facts,
TF changes without new statistics, and the statistics in the fingerprint cache."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mrviewer.preprocess.blocking import build_pyramid, downsample_volume
from mrviewer.preprocess.lod.distortion import binning_error, distortion_table, exact_distortion, premultiplied_rgba
from mrviewer.preprocess.lod.statistics import RECONSTRUCTIONS, default_value_range, distortion_stats, upsample_matrix
from mrviewer.preprocess.pipeline import load_or_build_pyramid_status
from mrviewer.transfer import TransferFunction, load_preset
from mrviewer.volume import Volume


def ct_volume(shape=(40, 36, 50), seed=0) -> np.ndarray:
    """int16 CT-like: air third, soft tissue, a bone-ish octant, noise; not a multiple of 16."""
    rng = np.random.default_rng(seed)
    v = rng.normal(40, 60, shape)
    v[:, :, : shape[2] // 3] = rng.normal(-1000, 20, (shape[0], shape[1], shape[2] // 3))
    z, y, x = np.ogrid[:shape[0], :shape[1], :shape[2]]
    ball = (z - 25) ** 2 + (y - 20) ** 2 + (x - 32) ** 2 < 12 ** 2
    v[ball] = rng.normal(700, 250, int(ball.sum()))
    return np.clip(np.rint(v), -1024, 3071).astype(np.int16)


def tf_ramp(lo=100.0, hi=900.0, name="ramp") -> TransferFunction:
    return TransferFunction(name, color=[[-1024, 1.0, 0.5, 0.2], [hi, 1.0, 1.0, 0.9], [3071, 1, 1, 1]],
                            opacity=[[-1024, 0.0], [lo, 0.0], [hi, 0.8], [3071, 0.8]])


def bound(D_exact, eps, n_vox):
    """Bound (3) of the module: |D~ - D| <= 4 eps sqrt(N D) + 4 eps^2 N."""
    return 4 * eps * np.sqrt(n_vox * D_exact) + 4 * eps ** 2 * n_vox


# --- the exact reference ----------------------------------------------------------------------------
def test_exact_by_hand_on_one_block():
    """One 4^3 block, nearest: D[0, l] summed by hand over its voxels."""
    rng = np.random.default_rng(1)
    v = rng.integers(0, 1000, (4, 4, 4)).astype(np.int16)
    p = build_pyramid(v, 4)
    tf = tf_ramp(200, 800)
    D = exact_distortion(v, p, tf, "nearest", skip_invisible=False)
    q0 = premultiplied_rgba(tf, v)
    for level in (1, 2):
        f = 1 << level
        vl = np.repeat(np.repeat(np.repeat(p.levels[level][0], f, 0), f, 1), f, 2)
        assert np.array_equal(vl, downsample_volume(v, level, 4).repeat(f, 0).repeat(f, 1).repeat(f, 2))
        assert D[0, level] == pytest.approx(((q0 - premultiplied_rgba(tf, vl)) ** 2).sum(), rel=1e-12)
    assert D[0, 0] == 0


def test_trilinear_upsampling_is_clamped_linear_interpolation():
    w = upsample_matrix(16, 1)                   # 8 samples -> 16 voxels
    assert np.allclose(w.sum(axis=1), 1.0)
    assert np.allclose(w[0], np.eye(8)[0]) and np.allclose(w[15], np.eye(8)[7])   # clamped at the boundary
    assert np.allclose(w[1], 0.75 * np.eye(8)[0] + 0.25 * np.eye(8)[1])           # u = 1.5/2 - 0.5 = 0.25
    assert np.allclose(upsample_matrix(16, 4), 1.0)                               # one sample: constant
    # a linear ramp inside the block is reproduced exactly away from the clamp
    v = np.broadcast_to(np.arange(16, dtype=np.int16)[None, None, :] * 10, (16, 16, 16)).copy()
    p = build_pyramid(v, 16)
    tf = TransferFunction("lin", color=[[0, 1, 1, 1], [150, 1, 1, 1]], opacity=[[0, 0.0], [150, 1.0]])
    Dn = exact_distortion(v, p, tf, "nearest")
    Dt = exact_distortion(v, p, tf, "trilinear")
    assert 0 < Dt[0, 1] < Dn[0, 1]              # interpolation reconstructs a ramp better than repetition


def test_exact_zero_at_level0_nonnegative_and_invisible_blocks_zero():
    v = ct_volume()
    p = build_pyramid(v, 16)
    tf = tf_ramp()
    for rec in RECONSTRUCTIONS:
        D = exact_distortion(v, p, tf, rec, skip_invisible=False)
        assert D.shape == (p.n_blocks, p.n_levels) and D.dtype == np.float64
        assert np.all(D[:, 0] == 0) and np.all(D >= 0)
        invisible = ~tf.visible(p.bmin, p.bmax)
        assert invisible.any() and np.all(D[invisible] == 0)
        assert np.all(D[~invisible, 1:].sum(axis=1) > 0)
        assert np.array_equal(D, exact_distortion(v, p, tf, rec))     # skipping invisible blocks changes nothing


def test_padding_voxels_do_not_count():
    """A volume of 17^3: edge blocks are mostly padding; D counts only the 1 voxel layer inside."""
    rng = np.random.default_rng(2)
    v = rng.integers(0, 1000, (17, 17, 17)).astype(np.int16)
    p = build_pyramid(v, 16)
    tf = tf_ramp(0, 1000)
    D = exact_distortion(v, p, tf, "nearest")
    corner = p.n_blocks - 1                     # block (1, 1, 1): one voxel inside, 4095 padding
    q0 = premultiplied_rgba(tf, v[16, 16, 16])
    for level in range(1, p.n_levels):
        s = 16 >> level
        ql = premultiplied_rgba(tf, p.levels[level][corner, 0, 0, 0] if s > 1 else p.levels[level][corner].ravel()[0])
        assert D[corner, level] == pytest.approx(((q0 - ql) ** 2).sum(), rel=1e-12, abs=1e-15)


# --- fast against exact ---------------------------------------------------------------------------------
def _volumes():
    yield "ct", ct_volume()
    rng = np.random.default_rng(3)
    yield "float", (rng.normal(0, 1, (20, 33, 18)).cumsum(axis=2) * 100).astype(np.float32)


@pytest.mark.parametrize("rec", RECONSTRUCTIONS)
@pytest.mark.parametrize("n_bins", [32, 256])
def test_fast_within_the_binning_bound_of_exact(rec, n_bins):
    """|D~ - D| <= 4 eps sqrt(N D) + 4 eps^2 N per block and level (module bound (3)), and close in total."""
    for label, v in _volumes():
        p = build_pyramid(v, 16)
        stats = distortion_stats(v, p, n_bins, rec)
        for tf in (tf_ramp(), tf_ramp(-300, 200), load_preset("CT-Bone"), load_preset("skin")):
            if label == "float":
                tf = tf_ramp(-200, 400)
            De = exact_distortion(v, p, tf, rec)
            Df = distortion_table(stats, tf)
            eps = binning_error(stats, tf)
            assert np.all(Df >= 0) and np.all(Df[:, 0] == 0)
            slack = 1e-9 * (1 + De)
            assert np.all(np.abs(Df - De) <= bound(De, eps, 16 ** 3) + slack), (label, tf.name)
            if n_bins == 256:               # the measured binning error at 256 bins: ~1 % of the total
                assert abs(Df.sum() - De.sum()) <= 0.03 * De.sum(), (label, tf.name)


def test_measured_binning_error_on_the_blocks_that_matter():
    """At 256 bins over the CT window (16 HU) the blocks with D >= 1 % of the largest are within 3 %
    (measured 0.6-0.9 % max, 0.1 % median over seeds; bound (3) is worst case, loose for small D);
    the table of a TF shifted by 50 HU is not (measured 14-24 % max, 3 % median)."""
    v = ct_volume(seed=4)
    p = build_pyramid(v, 16)
    stats = distortion_stats(v, p, 256, "trilinear", value_range=default_value_range(p, "CT"))
    tf = tf_ramp()
    De = exact_distortion(v, p, tf, "trilinear")
    Df = distortion_table(stats, tf)
    big = De[:, 1:] >= 0.01 * De.max()

    def rel(D):
        return np.abs(D - De)[:, 1:][big] / De[:, 1:][big]

    assert 0 < rel(Df).max() < 0.03 and np.median(rel(Df)) < 0.005   # measured: 0.6 % and 0.1 %
    wrong = distortion_table(stats, tf_ramp(150, 950))
    assert rel(wrong).max() > 0.10 and np.median(rel(wrong)) > 0.02


def test_fast_on_the_sample(sample_volume):
    v = sample_volume.voxels
    p = build_pyramid(v, 16)
    stats = distortion_stats(v, p, 256, "trilinear", value_range=default_value_range(p, sample_volume.modality))
    tf = load_preset("CT-Bone") if sample_volume.modality == "CT" else tf_ramp(*np.percentile(v, [60, 95]))
    De = exact_distortion(v, p, tf, "trilinear")
    Df = distortion_table(stats, tf)
    eps = binning_error(stats, tf)
    assert De.sum() > 0
    assert np.all(np.abs(Df - De) <= bound(De, eps, 16 ** 3) + 1e-9 * (1 + De))
    assert abs(Df.sum() - De.sum()) <= 0.03 * De.sum()


@pytest.fixture(scope="module")
def sample_volume():
    from mrviewer.reading import read_volume, sample_path
    return read_volume(sample_path())


# --- structural facts ---------------------------------------------------------------------------------
def test_block_mapping_to_one_q_has_zero_distortion():
    """Values of a block all in a range where q is constant (opacity 0 or a flat plateau): D = 0 at every level."""
    rng = np.random.default_rng(5)
    v = np.full((32, 16, 16), 0, np.int16)
    v[:16] = rng.integers(1500, 2500, (16, 16, 16))     # block 0: on the plateau of tf (constant q != 0)
    v[16:] = rng.integers(-900, -100, (16, 16, 16))     # block 1: zero opacity
    v[20, 5, 5] = 3000                                  # ... except one voxel: block 1 must then see D > 0
    p = build_pyramid(v, 16)
    tf = TransferFunction("plateau", color=[[-1024, 1, 0, 0], [1000, 0.2, 0.9, 0.3], [3071, 0.2, 0.9, 0.3]],
                          opacity=[[-1024, 0.0], [0, 0.0], [1000, 0.6], [3071, 0.6]])
    stats = distortion_stats(v, p, 64, "trilinear")
    for D in (exact_distortion(v, p, tf, "trilinear"), exact_distortion(v, p, tf, "nearest"),
              distortion_table(stats, tf)):
        assert np.all(D[0] == 0)
        assert np.all(D[1, 1:] > 0)


def test_a_tf_change_changes_d_without_new_statistics():
    v = ct_volume(seed=6)
    p = build_pyramid(v, 16)
    stats = distortion_stats(v, p, 128, "trilinear")
    before = {k: a.copy() for k, a in stats.arrays().items()}
    D1 = distortion_table(stats, tf_ramp(100, 900))
    D2 = distortion_table(stats, tf_ramp(-300, 100))
    D3 = distortion_table(stats, tf_ramp(100, 900), step_mm=0.5)   # eq. 3.1: a shorter step, less opacity
    assert not np.allclose(D1, D2) and np.all(D3 <= D1 + 1e-12) and D3.sum() < D1.sum()
    assert all(np.array_equal(before[k], a) for k, a in stats.arrays().items())   # statistics untouched
    assert np.array_equal(D1, distortion_table(stats, tf_ramp(100, 900)))        # deterministic
    De = exact_distortion(v, p, tf_ramp(-300, 100), "trilinear")
    assert np.corrcoef(D2[:, 1:].ravel(), De[:, 1:].ravel())[0, 1] > 0.99


def test_statistics_layout():
    v = ct_volume(seed=7)
    p = build_pyramid(v, 16)
    s = distortion_stats(v, p, 64, "nearest")
    assert s.indptr.shape == (p.n_blocks * p.n_levels + 1,) and s.indptr[0] == 0 and s.indptr[-1] == s.nnz
    assert np.all(np.diff(s.indptr)[::p.n_levels] == 0)               # nothing at level 0
    i, j = np.divmod(s.pair.astype(np.int64), 64)
    assert np.all(i < j) and np.all(s.count > 0)
    rows = np.add.reduceat(s.count.astype(np.int64), s.indptr[:-1][np.diff(s.indptr) > 0])
    assert rows.max() <= 16 ** 3
    assert s.nbytes == sum(a.nbytes for a in (s.indptr, s.pair, s.count, s.cell_indptr, s.cell_bin, s.cell_count))
    # the cells' histograms: 8 cells of 8^3 per 16^3 block, each counting its 512 voxels once
    assert s.cell_level == 3 and s.cell_edge == 2 and s.cell_indptr.shape == (p.n_blocks * 8 + 1,)
    per_cell = np.add.reduceat(s.cell_count.astype(np.int64), s.cell_indptr[:-1])
    assert np.all(per_cell == 512) and np.all(s.cell_bin < 64)
    # threads change nothing
    t = distortion_stats(v, p, 64, "nearest", workers=1)
    assert all(np.array_equal(a, b) for a, b in zip(s.arrays().values(), t.arrays().values()))


def test_bad_arguments():
    v = ct_volume(seed=8)
    p = build_pyramid(v, 16)
    with pytest.raises(ValueError, match="n_bins"):
        distortion_stats(v, p, 300)
    with pytest.raises(ValueError, match="reconstruction"):
        distortion_stats(v, p, 64, "cubic")
    with pytest.raises(ValueError, match="reconstruction"):
        exact_distortion(v, p, tf_ramp(), "cubic")
    with pytest.raises(ValueError, match="value_range"):
        distortion_stats(v, p, 64, value_range=(-5000, 0))
    with pytest.raises(ValueError, match="pyramid"):
        distortion_stats(v[:-1], p, 64)


def test_default_value_range():
    v = ct_volume(seed=9)
    v[0, 0, 0], v[0, 0, 1] = -3024, 3071
    p = build_pyramid(v.astype(np.int16), 16)
    assert default_value_range(p, "CT") == (-1024.0, 3071.0)
    assert default_value_range(p, "MR") == (-3024.0, 3071.0)


# --- the cache ------------------------------------------------------------------------------------------
def _vol(seed=10):
    return Volume(ct_volume(seed=seed), (0.7, 0.8, 2.5), np.diag([0.7, 0.8, 2.5, 1.0]), modality="CT", unit="HU")


def _same_stats(a, b):
    assert all(x.dtype == y.dtype and np.array_equal(x, y) for x, y in zip(a.arrays().values(), b.arrays().values()))
    assert (a.n_bins, a.value_range, a.data_range, a.integer, a.reconstruction) == \
           (b.n_bins, b.value_range, b.data_range, b.integer, b.reconstruction)


def test_cache_round_trip_stores_and_restores_the_statistics(cache_env):
    vol = _vol()
    pyr, status, path = load_or_build_pyramid_status(vol, progress=False)
    assert status == "written" and pyr.distortion_stats is not None
    assert pyr.distortion_stats.value_range == default_value_range(pyr, "CT")   # CT: within the 12-bit window
    assert pyr.distortion_stats.value_range[0] == -1024.0
    again, status2, _ = load_or_build_pyramid_status(vol, progress=False)
    assert status2 == "hit"
    _same_stats(pyr.distortion_stats, again.distortion_stats)
    tf = load_preset("CT-Bone")
    assert np.array_equal(distortion_table(pyr.distortion_stats, tf), distortion_table(again.distortion_stats, tf))
    off, status3, _ = load_or_build_pyramid_status(vol, use_cache=False, progress=False)
    assert status3 == "off"
    _same_stats(pyr.distortion_stats, off.distortion_stats)


def test_corrupt_statistics_are_detected_and_rebuilt(cache_env, capsys):
    vol = _vol(seed=11)
    pyr, _, path = load_or_build_pyramid_status(vol, progress=False)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["dist_count"] = arrays["dist_count"].copy()
    arrays["dist_count"][len(arrays["dist_count"]) // 2] += 3
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    capsys.readouterr()
    rebuilt, status, path2 = load_or_build_pyramid_status(vol, progress=False)
    err = capsys.readouterr().err
    assert "checksum mismatch in 'dist_count'" in err and "rebuilding" in err
    assert status == "written" and path2 == path
    _same_stats(pyr.distortion_stats, rebuilt.distortion_stats)
    assert load_or_build_pyramid_status(vol, progress=False)[1] == "hit"


def test_entry_without_statistics_gets_them_added(cache_env):
    vol = _vol(seed=12)
    bare, status, path = load_or_build_pyramid_status(vol, progress=False, distortion=False)
    assert status == "written" and bare.distortion_stats is None
    assert load_or_build_pyramid_status(vol, progress=False, distortion=False)[1] == "hit"
    full, status, path2 = load_or_build_pyramid_status(vol, progress=False)
    assert status == "written" and path2 == path and full.distortion_stats is not None
    hit, status, _ = load_or_build_pyramid_status(vol, progress=False)
    assert status == "hit"
    _same_stats(full.distortion_stats, hit.distortion_stats)
    assert Path(path).is_file()
