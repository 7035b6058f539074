"""LOD selection under a texture budget and atlas packing, on synthetic volumes and one real CT."""
from __future__ import annotations


import numpy as np
import pytest

from mrviewer.preprocess.blocking import block_coords, build_pyramid
from mrviewer.preprocess.lod import INVISIBLE, LodReport, block_significance, level_voxels, select_lod
from mrviewer.preprocess.packing import INDEX_INVISIBLE, atlas_dims, block_placement, index_levels, index_reach, pack
from mrviewer.transfer import TransferFunction, load_preset
from mrviewer.preprocess.request import PreprocessRequest


# --- helpers ---------------------------------------------------------------------------------------
def tf_op(points, name="t") -> TransferFunction:
    """A TF with the given (value, alpha) opacity points and grey colour."""
    pts = np.asarray(points, dtype=float)
    color = np.column_stack([pts[:, 0], np.full(len(pts), 0.5), np.full(len(pts), 0.5), np.full(len(pts), 0.5)])
    return TransferFunction(name, color=color, opacity=pts)


def padded_blocks(voxels: np.ndarray, bs: int) -> np.ndarray:
    """(n_blocks, bs, bs, bs), block order (bz * nby + by) * nbx + bx, padded with the minimum."""
    shape = tuple(-(-n // bs) * bs for n in voxels.shape)
    p = np.full(shape, voxels.min(), dtype=voxels.dtype)
    p[:voxels.shape[0], :voxels.shape[1], :voxels.shape[2]] = voxels
    nbz, nby, nbx = (n // bs for n in shape)
    return p.reshape(nbz, bs, nby, bs, nbx, bs).transpose(0, 2, 4, 1, 3, 5).reshape(-1, bs, bs, bs)


def report_for(pyr, levels, max_texture=2048) -> LodReport:
    """A LodReport for hand-chosen levels (what select_lod would report for them)."""
    bs = pyr.block_size
    packed = int(level_voxels(levels, bs).sum())
    counts = [int(np.count_nonzero(levels == l)) for l in range(pyr.n_levels)]
    return LodReport(block_size=bs, counts=counts, invisible=int(np.count_nonzero(levels < 0)),
                     n_blocks=pyr.n_blocks, full_voxels=int(np.prod(pyr.shape)), packed_voxels=packed,
                     atlas_shape=atlas_dims(packed, bs, max_texture), bytes_per_voxel=2, budget_mb=1e9)


def unpack_all(atlas):
    """Vectorized unpack through the index: {level: (block ids, (k, s, s, s) texels, flat atlas indices)}."""
    flat = atlas.index.reshape(-1, 4).astype(np.int64)
    lev = index_levels(flat)
    Z, Y, X = atlas.data.shape
    out = {}
    for level in np.unique(lev):
        if level == INDEX_INVISIBLE:
            continue
        ids = np.flatnonzero(lev == level)
        s = atlas.block_size >> int(level)
        r = np.arange(s)
        zi = (flat[ids, 2, None] + r)[:, :, None, None]
        yi = (flat[ids, 1, None] + r)[:, None, :, None]
        xi = (flat[ids, 0, None] + r)[:, None, None, :]
        assert zi.max() < Z and yi.max() < Y and xi.max() < X, "block reaches outside the atlas"
        out[int(level)] = (ids, atlas.data[zi, yi, xi], (zi * Y + yi) * X + xi)
    return out


def check_atlas(atlas, pyr, voxels, levels):
    """Unpacking reproduces every block at its level exactly; no overlap; dims; index; means."""
    bs = pyr.block_size
    lv = np.asarray(levels)
    flat_index = atlas.index.reshape(-1, 4)
    assert atlas.index.shape == pyr.grid + (4,) and atlas.index.dtype == np.uint16
    # invisible blocks: level code INDEX_INVISIBLE (low byte) in the index
    np.testing.assert_array_equal(index_levels(flat_index) == INDEX_INVISIBLE, lv < 0)
    np.testing.assert_array_equal(index_levels(flat_index)[lv >= 0], lv[lv >= 0])
    # reach (high byte): coarsest visible level in the 3x3x3 neighbourhood, by brute force
    g = np.where(lv >= 0, lv, 0).reshape(atlas.grid)
    nbz, nby, nbx = atlas.grid
    brute = np.zeros_like(g)
    for z in range(nbz):
        for y in range(nby):
            for x in range(nbx):
                brute[z, y, x] = g[max(z - 1, 0):z + 2, max(y - 1, 0):y + 2, max(x - 1, 0):x + 2].max()
    np.testing.assert_array_equal(index_reach(atlas.index), brute)
    np.testing.assert_array_equal(atlas.levels, lv)
    # atlas dims: multiples of the block size, within max texture, as the report says
    assert atlas.shape_xyz == tuple(atlas.report.atlas_shape)
    assert all(d % bs == 0 and d > 0 for d in atlas.shape_xyz)
    assert atlas.data.dtype == pyr.dtype
    # every block back at its level, exactly
    ref0 = padded_blocks(voxels, bs)
    covered = np.zeros(atlas.data.size, np.int64)
    unpacked = unpack_all(atlas)
    assert set(unpacked) == {int(l) for l in np.unique(lv[lv >= 0])}
    for level, (ids, texels, flat_idx) in unpacked.items():
        assert np.all(flat_index[ids, :3] % (bs >> level) == 0), "origin not aligned to the block's size"
        expect = ref0[ids] if level == 0 else pyr.levels[level][ids]
        np.testing.assert_array_equal(texels, expect, err_msg=f"level {level}")
        covered += np.bincount(flat_idx.ravel(), minlength=atlas.data.size)
    # no two blocks overlap: each texel covered at most once, covered texels = packed voxels
    assert covered.max() <= 1
    assert int(covered.sum()) == atlas.report.packed_voxels == int(level_voxels(lv, bs).sum())
    # the unused texels hold the pad value (invisible under air-hiding TFs)
    assert np.all(atlas.data.ravel()[covered == 0] == pyr.pad_value)
    # block means for invisible and 1^3 blocks
    assert atlas.means.shape == pyr.grid
    np.testing.assert_array_equal(atlas.means.ravel(), pyr.bmean)
    np.testing.assert_allclose(atlas.means.ravel(), ref0.reshape(len(ref0), -1).mean(axis=1), rtol=1e-6, atol=1e-3)


def check_report(report, pyr, levels, tf=None):
    bs = pyr.block_size
    visible = np.count_nonzero(np.asarray(levels) >= 0)
    assert sum(report.counts) == visible
    assert sum(report.counts) + report.invisible == pyr.n_blocks == report.n_blocks
    assert report.counts == [int(np.count_nonzero(levels == l)) for l in range(pyr.n_levels)]
    assert report.full_voxels == int(np.prod(pyr.shape))
    assert report.packed_voxels == sum(c * (bs >> l) ** 3 for l, c in enumerate(report.counts))
    assert report.reduction == pytest.approx(report.full_voxels / max(report.packed_voxels, 1))
    assert report.atlas_mb == pytest.approx(np.prod(report.atlas_shape) * report.bytes_per_voxel / 2 ** 20)
    assert np.prod(report.atlas_shape) >= report.packed_voxels
    assert "invisible" in report.level_table() and "reduction" in report.summary()


# --- visibility ---------------------------------------------------------------------------------------
def blocks_volume(contents, bs=16, grid=(2, 3, 4)):
    """A volume whose block b is filled by contents(b, rng) -> (bs, bs, bs) int16 values."""
    rng = np.random.default_rng(1)
    nbz, nby, nbx = grid
    v = np.empty((nbz * bs, nby * bs, nbx * bs), np.int16)
    for b in range(nbz * nby * nbx):
        bx, by, bz = block_coords(np.array([b]), grid)[0]
        v[bz * bs:(bz + 1) * bs, by * bs:(by + 1) * bs, bx * bs:(bx + 1) * bs] = contents(b, rng)
    return v


def test_invisible_blocks_are_exactly_those_without_opaque_values():
    bs = 16
    # block ranges [lo, hi]: edge cases around the TF's open interval (100, 200) of opacity > 0
    ranges = [(-1000, -900), (-1000, 100), (50, 100), (100, 100), (100, 101), (150, 150), (199, 199),
              (199, 300), (200, 200), (200, 3000), (-1000, 3000), (0, 99), (201, 250), (99, 101),
              (-50, 250), (-1000, -1000), (120, 130), (180, 220), (300, 400), (100, 200),
              (60, 90), (1000, 2000), (-200, 100), (200, 201)]

    def contents(b, rng):
        lo, hi = ranges[b]
        x = rng.integers(lo, hi + 1, (bs, bs, bs)).astype(np.int16)
        x.flat[0], x.flat[1] = lo, hi
        if lo < 100 and hi > 200:   # no voxel inside (100, 200), yet the range crosses it
            x[x > 100] = hi
            x[x <= 100] = lo
            x.flat[0], x.flat[1] = lo, hi
        return x

    v = blocks_volume(contents, bs, grid=(2, 3, 4))
    tf = tf_op([[-1000, 0], [100, 0], [150, 1], [200, 0], [3000, 0]])
    pyr = build_pyramid(v, bs)
    levels, report = select_lod(pyr, tf, 1000)
    ref = padded_blocks(v, bs).reshape(pyr.n_blocks, -1)
    # brute force: any value (integer and half-integer steps) in [min, max] with opacity > 0?
    expect = []
    for b in range(pyr.n_blocks):
        lo, hi = int(ref[b].min()), int(ref[b].max())
        assert (lo, hi) == ranges[b]
        vals = np.arange(2 * lo, 2 * hi + 1) / 2.0
        expect.append(bool(np.any(tf.evaluate(vals)[:, 3] > 0)))
    expect = np.array(expect)
    assert expect.sum() not in (0, pyr.n_blocks)
    np.testing.assert_array_equal(levels >= 0, expect)
    assert report.invisible == int((~expect).sum())
    np.testing.assert_array_equal(levels[~expect], INVISIBLE)
    check_report(report, pyr, levels)


# --- budget -----------------------------------------------------------------------------------------------
def significance_volume():
    """4x4x4 blocks of 16^3: 16 'rich' blocks (values over many opaque bins), 16 'poor' ones
    (one opaque bin), 32 of air. TF opaque on (0, 1000]. Returns (voxels, rich ids, poor ids)."""
    bs = 16
    kinds = np.array(["air"] * 32 + ["rich"] * 16 + ["poor"] * 16)
    np.random.default_rng(7).shuffle(kinds)

    def contents(b, rng):
        if kinds[b] == "air":
            return rng.integers(-1000, -950, (bs, bs, bs))
        if kinds[b] == "rich":
            return rng.integers(1, 1000, (bs, bs, bs))
        return rng.integers(500, 502, (bs, bs, bs))

    v = blocks_volume(contents, bs, grid=(4, 4, 4))
    return v, np.flatnonzero(kinds == "rich"), np.flatnonzero(kinds == "poor")


SIG_TF = [[-1000, 0], [0, 0], [1, 0.5], [1000, 0.5], [1001, 0]]


def monotone_in_significance(levels, sig):
    """Less significant blocks are never at a finer level than more significant ones."""
    vis = np.flatnonzero(levels >= 0)
    s, l = sig[vis], levels[vis].astype(int)
    return bool(np.all((s[:, None] < s[None, :]) <= (l[:, None] >= l[None, :])))


def test_budget_larger_than_needed_keeps_level_0():
    v, rich, poor = significance_volume()
    tf = tf_op(SIG_TF)
    pyr = build_pyramid(v, 16)
    levels, report = select_lod(pyr, tf, 1.0)   # needs 32 * 16^3 * 2 B = 0.25 MB
    assert (levels[np.r_[rich, poor]] == 0).all() and report.counts[0] == 32
    assert report.invisible == 32 and not report.warnings
    assert report.reduction == pytest.approx(64 / 32)
    check_report(report, pyr, levels)


def test_smaller_budget_fits_and_lowers_least_significant_first():
    v, rich, poor = significance_volume()
    tf = tf_op(SIG_TF)
    pyr = build_pyramid(v, 16)
    sig = block_significance(pyr, tf)
    assert sig[rich].min() > 10 * sig[poor].max() > 0  # significance differs clearly
    full_mb = 32 * 16 ** 3 * 2 / 2 ** 20
    # a moderate budget: only poor blocks go down, the rich ones stay at full resolution
    levels, report = select_lod(pyr, tf, 0.6 * full_mb)
    assert report.atlas_mb <= 0.6 * full_mb and not report.warnings
    assert (levels[rich] == 0).all() and (levels[poor] >= 1).sum() >= 12
    assert monotone_in_significance(levels, sig)
    check_report(report, pyr, levels)
    # tighter budgets: everything fits, rich blocks never below poor ones, poor ones go further
    prev = levels
    for frac in (0.3, 0.1, 0.05, 0.032):   # 0.03125: one 16^3 slot, the smallest atlas
        budget = frac * full_mb
        levels, report = select_lod(pyr, tf, budget)
        assert report.atlas_mb <= budget + 1e-12, (frac, report.summary())
        assert not report.warnings
        assert monotone_in_significance(levels, sig)
        assert levels[poor].min() >= levels[rich].max()
        assert levels[poor].mean() > levels[rich].mean() or levels[rich].min() == pyr.n_levels - 1
        check_report(report, pyr, levels)
        atlas = pack(v, pyr, levels, report)
        check_atlas(atlas, pyr, v, levels)
        prev = levels
    assert (prev[poor] >= 2).all()  # one 16^3 slot for 32 blocks: at most 4^3 each


def test_every_feasible_budget_fits_without_warning():
    """Regression: the atlas's slot rounding used to make select_lod give up after 8 tries and
    return an over-budget atlas with a false 'too small' warning (~5 % of budgets here)."""
    v, rich, poor = significance_volume()
    tf = tf_op(SIG_TF)
    pyr = build_pyramid(v, 16)
    sig = block_significance(pyr, tf)
    slot_mb = 16 ** 3 * 2 / 2 ** 20
    for budget in np.r_[np.linspace(slot_mb, 0.3, 97), 0.0150566, 0.0151, 0.0152]:
        levels, report = select_lod(pyr, tf, budget)
        assert report.atlas_mb <= budget and not report.warnings, (budget, report.summary(), report.warnings)
        assert monotone_in_significance(levels, sig)


def test_budget_too_small_even_for_1_voxel_blocks_warns_without_crash():
    v, rich, poor = significance_volume()
    tf = tf_op(SIG_TF)
    pyr = build_pyramid(v, 16)
    for budget in (0.03 * 32 * 16 ** 3 * 2 / 2 ** 20, 1e-7, 0.0):  # all below one 16^3 slot (8 KiB)
        levels, report = select_lod(pyr, tf, budget)
        assert report.warnings and "too small" in report.warnings[0]
        assert (levels[np.r_[rich, poor]] == pyr.n_levels - 1).all()
        assert report.counts[-1] == 32 and sum(report.counts[:-1]) == 0
        check_report(report, pyr, levels)
        atlas = pack(v, pyr, levels, report)
        check_atlas(atlas, pyr, v, levels)


def test_force_level():
    v, rich, poor = significance_volume()
    tf = tf_op(SIG_TF)
    pyr = build_pyramid(v, 16)
    for lvl in range(pyr.n_levels):
        levels, report = select_lod(pyr, tf, 1e-6, force_level=lvl)  # the budget is ignored
        assert (levels[np.r_[rich, poor]] == lvl).all() and (levels[levels != lvl] == INVISIBLE).all()
        assert report.counts[lvl] == 32
        check_report(report, pyr, levels)
        check_atlas(pack(v, pyr, levels, report), pyr, v, levels)
    for bad in (-1, pyr.n_levels):
        with pytest.raises(ValueError, match="force_level"):
            select_lod(pyr, tf, 32, force_level=bad)


def test_no_visible_blocks():
    v = np.full((20, 20, 20), -1000, np.int16)
    pyr = build_pyramid(v, 16)
    levels, report = select_lod(pyr, tf_op(SIG_TF), 32)
    assert (levels == INVISIBLE).all() and report.invisible == pyr.n_blocks and report.packed_voxels == 0
    atlas = pack(v, pyr, levels, report)
    assert (index_levels(atlas.index) == INDEX_INVISIBLE).all()


# --- packing ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bs,shape,seed", [(16, (50, 40, 70), 0), (8, (30, 27, 41), 1), (4, (9, 13, 10), 2)])
def test_pack_mixed_levels_roundtrip_and_no_overlap(bs, shape, seed):
    rng = np.random.default_rng(seed)
    v = rng.integers(-1024, 3000, shape).astype(np.int16)
    pyr = build_pyramid(v, bs)
    levels = rng.integers(-1, pyr.n_levels, pyr.n_blocks).astype(np.int8)
    levels[:pyr.n_levels + 1] = np.arange(-1, pyr.n_levels)   # every level present
    atlas = pack(v, pyr, levels, report_for(pyr, levels))
    check_atlas(atlas, pyr, v, levels)


def test_pack_small_max_texture_non_cubic():
    bs = 16
    v = np.random.default_rng(4).integers(0, 1000, (64, 80, 80)).astype(np.int16)  # 4x5x5 = 100 blocks
    pyr = build_pyramid(v, bs)
    levels = np.full(pyr.n_blocks, INVISIBLE, np.int8)
    levels[:20] = 0                    # 20 slots: no a*b*c == 20 with a, b, c <= 4 -> 24 = 2x3x4
    levels[20:30] = 1
    levels[30:36] = 3
    rep = report_for(pyr, levels, max_texture=64)
    assert all(d <= 64 and d % bs == 0 for d in rep.atlas_shape)
    assert len(set(rep.atlas_shape)) > 1, rep.atlas_shape
    atlas = pack(v, pyr, levels, rep)
    check_atlas(atlas, pyr, v, levels)
    # select_lod with max_texture=64 caps the budget to 64^3 and fits it
    tf = tf_op([[-1, 0], [0, 1], [1000, 1]])
    levels, report = select_lod(pyr, tf, 1000, max_texture=64)
    assert any("capped" in w for w in report.warnings)
    assert all(d <= 64 and d % bs == 0 for d in report.atlas_shape)
    assert report.counts[0] < 64 and report.atlas_mb <= 64 ** 3 * 2 / 2 ** 20
    check_atlas(pack(v, pyr, levels, report), pyr, v, levels)


@pytest.mark.parametrize("n_slots", [1, 2, 7, 20, 24, 100, 4069, 4096, 5000])
def test_atlas_dims(n_slots):
    bs = 16
    for mt in (2048, 256, 128):
        m = mt // bs
        if n_slots > m ** 3:
            with pytest.raises(ValueError):
                atlas_dims(n_slots * bs ** 3, bs, mt)
            continue
        dims = atlas_dims(n_slots * bs ** 3, bs, mt)
        assert all(d % bs == 0 and bs <= d <= mt for d in dims), (n_slots, mt, dims)
        g = [d // bs for d in dims]
        prod = g[0] * g[1] * g[2]
        assert prod >= n_slots
        # within 3 % of the smallest grid of slots that fits (brute force over all grids within
        # the limit), and the most cubic of those
        grids = [(a, b, -(-n_slots // (a * b))) for a in range(1, m + 1) for b in range(1, m + 1)
                 if -(-n_slots // (a * b)) <= m]
        best = min(a * b * c for a, b, c in grids)
        assert best <= prod <= max(best, int(best * 1.03))
        near = [max(t) - min(t) for t in grids if t[0] * t[1] * t[2] <= max(best, int(best * 1.03))]
        assert max(g) - min(g) == min(near)
    assert atlas_dims(256 ** 3, 16) == (256, 256, 256)
    # 631 slots (a prime): not a 2 x 4 x 79 sliver
    dims = atlas_dims(631 * 16 ** 3, 16)
    assert max(dims) / min(dims) < 2, dims


def test_block_placement_largest_first_without_gaps():
    bs = 8
    rng = np.random.default_rng(5)
    levels = rng.integers(-1, 4, 200).astype(np.int8)
    packed = int(level_voxels(levels, bs).sum())
    shape = atlas_dims(packed, bs)
    origin = block_placement(levels, bs, shape)
    assert (origin[levels < 0] == -1).all()
    gx, gy = shape[0] // bs, shape[1] // bs
    slot = ((origin[:, 2] // bs) * gy + origin[:, 1] // bs) * gx + origin[:, 0] // bs
    # level-0 blocks take the first slots, in block order; coarser levels follow, never before
    n0 = int(np.count_nonzero(levels == 0))
    np.testing.assert_array_equal(slot[levels == 0], np.arange(n0))
    for l in range(1, 4):
        if (levels == l).any() and (levels == l - 1).any():
            assert slot[levels == l].min() >= slot[levels == l - 1].max()
    # no gaps: the used slots are exactly the first ceil(packed / bs^3)
    used = np.unique(slot[levels >= 0])
    np.testing.assert_array_equal(used, np.arange(-(-packed // bs ** 3)))


# --- real CT ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def chest(shared_data):
    """The real chest CT (the shared_data fixture skips without ../shared/data, and fails with
    MRVIEWER_REQUIRE_TEST_DATA=1)."""
    from mrviewer.reading import read_volume
    return read_volume(shared_data / "lidc-idri-0001_chest_ct")


@pytest.mark.slow
def test_real_chest_ct_end_to_end(chest):
    from mrviewer.preprocess.pipeline import preprocess
    v = chest.voxels
    assert v.shape == (133, 512, 512) and v.dtype == np.int16
    tf = load_preset("bone")
    res = preprocess(chest, tf, 32.0, PreprocessRequest(use_cache=False, progress=False))
    pyr, atlas, report = res.pyramid, res.atlas, res.report
    assert not res.cache_hit and pyr.grid == (9, 32, 32) and pyr.pad_value == float(v.min())
    # block statistics against brute force over every block
    ref = padded_blocks(v, 16).reshape(pyr.n_blocks, -1)
    np.testing.assert_array_equal(pyr.bmin, ref.min(axis=1))
    np.testing.assert_array_equal(pyr.bmax, ref.max(axis=1))
    # visibility: bone's opacity is > 0 above 150 HU (up to the end point and beyond)
    np.testing.assert_array_equal(res.atlas.levels >= 0, ref.max(axis=1) > 150)
    # the budget holds, every visible block unpacks exactly, nothing overlaps
    assert report.atlas_mb <= 32.0 and not report.warnings
    check_report(report, pyr, atlas.levels)
    check_atlas(atlas, pyr, v, atlas.levels)
    assert report.reduction > 1.0
    # a tight budget on real data: fits, more significant blocks are not coarser
    levels, rep = select_lod(pyr, tf, 2.0)
    assert rep.atlas_mb <= 2.0 and rep.counts[0] < report.counts[0]
    assert monotone_in_significance(levels, block_significance(pyr, tf))
    check_atlas(pack(v, pyr, levels, rep), pyr, v, levels)


def test_first_free_is_argwhere_of_the_free_cells():
    """The re-pack's free-cell search reads z-slabs until it has enough: the same cells as argwhere."""
    from mrviewer.preprocess.packing import first_free
    rng = np.random.default_rng(0)
    for shape, p in [((5, 7, 9), 0.5), ((64, 64, 64), 0.999), ((3, 1, 1), 0.0), ((10, 10, 10), 1.0),
                     ((40, 3, 5), 0.97)]:
        occ = rng.random(shape) < p
        ref = np.argwhere(~occ)
        for n in (0, 1, 3, 17, len(ref), len(ref) + 1):
            got = first_free(occ, n)
            if n > len(ref):
                assert got is None
            else:
                assert got.shape == (n, 3) and np.array_equal(got, ref[:n]), (shape, n)


def test_brick_order_is_a_permutation_brick_by_brick():
    from mrviewer.preprocess.packing import brick_order
    grid = (5, 9, 17)                                   # (nbz, nby, nbx): bricks cut at the grid's edges too
    ids = np.random.default_rng(3).permutation(int(np.prod(grid)))[:300]
    got = brick_order(ids, grid, edge=4)
    assert sorted(got.tolist()) == sorted(ids.tolist())
    bx, by, bz = (got % 17) // 4, (got // 17 % 9) // 4, got // (17 * 9) // 4
    key = (bz * 3 + by) * 5 + bx
    assert np.all(np.diff(key) >= 0)                    # each brick's blocks together, bricks in C order
    same = np.diff(key) == 0
    assert np.all(np.diff(got)[same] > 0)               # ascending inside a brick


def test_a_store_gathers_the_same_blocks_whatever_the_box():
    import zarr
    from mrviewer.preprocess.blocking import gather_from_store, gather_level0
    rng = np.random.default_rng(5)
    vox = rng.integers(-1000, 2000, (37, 45, 70)).astype(np.int16)
    store = zarr.create_array(store=zarr.storage.MemoryStore(), shape=vox.shape, chunks=(16, 16, 16), dtype=vox.dtype)
    store[...] = vox
    ids = rng.permutation(3 * 3 * 5)[:20]
    want = gather_level0(vox, ids, 16, -1024)
    for box in (1, 2, 8):
        assert np.array_equal(gather_from_store(store, ids, 16, -1024, box), want), box


@pytest.mark.parametrize("max_texture", [2048, 4096])
def test_atlas_dims_bounded_search_equals_the_whole_search(max_texture):
    from mrviewer.preprocess.atlas_format import _grid_slots
    rng = np.random.default_rng(11)
    m = max_texture // 16
    ns = list(range(1, 400)) + rng.integers(400, m ** 3, 300).tolist() + [m ** 3, m ** 3 - 1, 7919, 104729]
    for n in ns:
        whole = _grid_slots(n, m, m)                        # every x and y side up to the texture's
        assert atlas_dims(n * 4096, 16, max_texture) == tuple(16 * g for g in whole), n
