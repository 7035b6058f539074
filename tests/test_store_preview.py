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
from mrviewer.preprocess.blocking import block_coords, build_pyramid
from mrviewer.preprocess.lod_state import LodState
from mrviewer.preprocess.request import PreprocessRequest
from mrviewer.preprocess.store_preview import preview_level, store_preview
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
    assert pv.level == level and min(pv.pyramid.levels) == level
    inside = interior(ref)
    assert inside.sum() >= 8
    assert lazy.voxels.store_info.levels == 3
    for lv in range(level, 5):
        got, want = pv.pyramid.levels[lv][inside], ref.levels[lv][inside]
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
    final = st.set_strategy(LodStrategy.TF)                  # the strategy it had: still a change, the real one
    assert st.preview is None and final.version == first.version + 1 and "preview_level" not in final.info
    plain = LodState(lazy, tf, budget, request).current
    assert np.array_equal(final.index, plain.index)
    assert np.array_equal(final.pre.atlas.levels, plain.pre.atlas.levels) and np.array_equal(final.pre.atlas.data,
                                                                                            plain.pre.atlas.data)
