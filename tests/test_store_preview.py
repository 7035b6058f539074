"""The first picture of a multiscale store from its own coarse level (mrviewer.preprocess.store_preview).

The store's level k (mrviewer convert: the mean of level 0's 2^k-cubes, rounded) is, inside the volume, the block
pyramid's level k exactly; the preview's LOD puts every block there; the next change of the LOD state replaces it
by the volume's own pyramid, with the same result as a state that never had a preview.
"""
from __future__ import annotations

import numpy as np
import pytest

from benchmarks.phantom import phantom_volume
from mrviewer.convert import convert
from mrviewer.modes import LodStrategy
from mrviewer.preprocess.blocking import block_coords, build_pyramid, gather_level0
from mrviewer.preprocess.lod_state import LodState
from mrviewer.preprocess.request import PreprocessRequest
from mrviewer.preprocess.store_preview import StoreLevelBlocks, preview_level, store_preview
from mrviewer.reading import read_volume
from mrviewer.transfer import load_preset

SHAPE = slice(2, 61), slice(0, 57), slice(5, 64)          # 59 x 57 x 59: edge blocks on every axis


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    vol = phantom_volume(64)
    vol.voxels = np.ascontiguousarray(vol.voxels[SHAPE])
    # chunk 16: levels 0, 1, 2 (59 -> 30 -> 15 voxels, down to the first level within a chunk)
    path = convert(vol, tmp_path_factory.mktemp("pv") / "p.zarr", chunk=16, progress=False)
    return vol, read_volume(path)


def interior(pyr) -> np.ndarray:
    """The blocks wholly inside the volume (no padding)."""
    xyz = block_coords(np.arange(pyr.n_blocks), pyr.grid)
    inside = np.ones(pyr.n_blocks, bool)
    for axis, n in zip((2, 1, 0), pyr.shape):              # coords are (bx, by, bz); shape is (nz, ny, nx)
        inside &= (xyz[:, axis] + 1) * pyr.block_size <= n
    return inside


@pytest.mark.parametrize("level", [1, 2])
def test_store_levels_are_the_block_pyramid_inside_the_volume(stored, level):
    vol, lazy = stored
    ref = build_pyramid(vol.voxels, 16)
    pv = store_preview(lazy, level)
    assert pv.level == level and pv.complete
    assert min(k for k, a in pv.pyramid.levels.items() if isinstance(a, np.ndarray)) == level
    inside = interior(ref)
    assert inside.sum() >= 8
    assert lazy.voxels.store_info.levels == 3
    for lv in range(1, 5):
        got, want = pv.pyramid.levels[lv][np.flatnonzero(inside)], ref.levels[lv][inside]
        if lv < level:                                       # read from the store's level on demand
            assert isinstance(pv.pyramid.levels[lv], StoreLevelBlocks)
        if lv <= 2:                                          # the store's own level: exact
            assert np.array_equal(got, want), lv
        else:                                                # from level 2's rounded means: within +-1 of exact
            assert np.abs(got.astype(int) - want).max() <= 1, lv
    # the meta-data are those of level `level`'s samples: the range lies within the block's true one
    assert np.all(pv.pyramid.bmin[inside] >= ref.bmin[inside]) and np.all(pv.pyramid.bmax[inside] <= ref.bmax[inside])


def test_preview_level_is_the_finest_that_fits(stored):
    _, lazy = stored
    n_blocks = 4 * 4 * 4
    level0_mb = n_blocks * 16 ** 3 * 2 / 2 ** 20             # 0.5 MB of int16
    assert preview_level(lazy, level0_mb) is None            # fits whole: the volume's own LOD
    assert preview_level(lazy, level0_mb / 2) == 1
    assert preview_level(lazy, level0_mb / 8) == 1
    assert preview_level(lazy, level0_mb / 9) == 2
    assert preview_level(lazy, level0_mb / 64) == 2
    assert preview_level(lazy, level0_mb / 65) is None       # the store holds no level 3
    vol, _ = stored
    assert preview_level(vol, level0_mb / 8) is None         # in memory: no store to read


def test_the_next_change_builds_the_volumes_own_lod(stored):
    vol, lazy = stored
    tf = load_preset("CT-Bone")
    request = PreprocessRequest(strategy=LodStrategy.TF, use_cache=False, progress=False)
    budget = 0.05
    st = LodState(lazy, tf, budget, request, preview=store_preview(lazy, preview_level(lazy, budget)))
    first = st.current
    assert first.info["preview_level"] == 2 and st.preview is not None
    levels = first.pre.atlas.levels
    assert (levels >= 0).any() and np.all(levels[levels >= 0] == 2)
    store = st.set_strategy(LodStrategy.TF)       # the thesis's LOD from the preview, blocks from the store's levels
    assert store.info["store_lod"] == "thesis" and st.preview is not None and store.version == first.version + 1
    kept = store.pre.atlas.levels
    assert (kept[kept >= 0] < 2).any(), "the budget lets some blocks go finer than the preview's level"
    assert store.pre.report.atlas_mb <= budget
    ref = build_pyramid(vol.voxels, 16)
    inside = interior(ref)
    index = store.pre.atlas.index.reshape(-1, 4).astype(np.int64)
    data = store.pre.atlas.data
    for lv in np.unique(kept[kept >= 0]):         # what it packed is the block pyramid's level inside the volume
        ids = np.flatnonzero((kept == lv) & inside)
        want = gather_level0(vol.voxels, ids, 16, ref.pad_value) if lv == 0 else ref.levels[lv][ids]
        r = np.arange(16 >> int(lv))
        got = data[(index[ids, 2, None] + r)[:, :, None, None], (index[ids, 1, None] + r)[:, None, :, None],
                   (index[ids, 0, None] + r)[:, None, None, :]]
        assert ids.size and np.array_equal(got, want), lv
    final = st.set_strategy(LodStrategy.TF)                  # the strategy it had: still a change, the real one
    assert st.preview is None and final.version == store.version + 1 and "preview_level" not in final.info
    plain = LodState(lazy, tf, budget, request).current
    assert np.array_equal(final.index, plain.index)
    assert np.array_equal(final.pre.atlas.levels, plain.pre.atlas.levels) and np.array_equal(final.pre.atlas.data,
                                                                                            plain.pre.atlas.data)
