"""The LOD state apart from the GL objects: computed on another thread, uploaded on the GL's;
``full`` as the one-level case of the same state."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
import threading

import numpy as np
import pytest

from mrviewer.camera import Camera
from mrviewer.modes import LodStrategy
from mrviewer.preprocess.atlas_format import INDEX_INVISIBLE
from mrviewer.preprocess.lod.strategy import View
from mrviewer.preprocess.lod_state import LodState
from mrviewer.reading import read_volume, sample_path
from mrviewer.preprocess.request import ONE_LEVEL, LevelChoice, PreprocessRequest
from mrviewer.render.raycast import RayCaster
from mrviewer.render.volume_object import MultiResolutionObject, VolumeRenderObject, max_texture_size
from mrviewer.transfer import load_preset

SIZE = (64, 56)
CAM = Camera(azimuth=30, elevation=15, zoom=1.2)


@pytest.fixture(scope="module")
def sample():
    return read_volume(sample_path())


@pytest.fixture(scope="module")
def rc(gl_ctx):
    with RayCaster(gl_ctx) as caster:
        yield caster


def _request(gl_ctx, vol, **fields):
    return PreprocessRequest(view=View.of(CAM, vol, SIZE), max_texture=max_texture_size(gl_ctx), use_cache=False,
                             progress=False, **fields)


def test_a_change_made_on_another_thread_draws_what_a_synchronous_one_draws(gl_ctx, rc, sample):
    """The state re-chooses the levels for a new TF on a worker thread; the GL thread uploads the
    change; the image equals, bit for bit, that of an object built with that TF from the start."""
    bone, skin = load_preset("CT-Bone"), load_preset("skin")
    state = LodState(sample, bone, 1.0, _request(gl_ctx, sample))   # a full re-pack: the same atlas as fresh
    threads = []

    def work():
        threads.append(threading.get_ident())
        return state.set_transfer_function(skin)
    with MultiResolutionObject(gl_ctx, state, CAM) as obj:
        before = rc.render(obj, CAM, SIZE, mode="ii")
        with ThreadPoolExecutor(1) as pool:
            change = pool.submit(work).result()
        assert threads and threads[0] != threading.get_ident()
        assert change.version == 1 and change.tf is skin
        assert obj.tf is bone                        # nothing reached the GPU until applied
        assert np.array_equal(rc.render(obj, CAM, SIZE, mode="ii"), before)
        obj.apply(change)
        after = rc.render(obj, CAM, SIZE, mode="ii")
        obj.apply(state.current)                     # the same version again: ignored
        assert obj.change is change
    with MultiResolutionObject(gl_ctx, LodState(sample, skin, 1.0, _request(gl_ctx, sample))) as fresh:
        assert np.array_equal(fresh.pre.atlas.levels, change.atlas.levels)
        assert np.array_equal(fresh.pre.atlas.data, change.atlas.data)
        assert np.array_equal(rc.render(fresh, CAM, SIZE, mode="ii"), after)
    assert not np.array_equal(before, after)


def test_an_older_change_than_the_one_uploaded_is_ignored(gl_ctx, sample):
    state = LodState(sample, load_preset("CT-Bone"), 1.0, _request(gl_ctx, sample))
    first = state.current
    second = state.set_budget(0.5)
    third = state.set_budget(2.0)
    assert (first.version, second.version, third.version) == (0, 1, 2)
    with MultiResolutionObject(gl_ctx, state) as obj:   # uploads the current one, the third
        obj.apply(second)
        assert obj.change is third and obj.report.budget_mb == 2.0
        assert obj.last_repack["incremental"] is False   # a skipped version uploads the atlas whole


def test_full_is_the_one_level_case_of_the_same_state(gl_ctx, sample, tmp_path, monkeypatch):
    """``full``'s state has no pyramid, atlas or LOD statistics (nothing is cached), and its
    visible blocks are exactly those of a state whose every visible block is forced to level 0."""
    monkeypatch.setenv("MRVIEWER_CACHE", str(tmp_path))
    tf = load_preset("CT-Bone")
    one = LodState(sample, tf, 32.0, PreprocessRequest(levels=ONE_LEVEL, progress=False))
    assert one.one_level and one.current.pre is None and one.current.atlas is None
    assert not any(tmp_path.iterdir())               # no pre-processing ran, so no cache entry
    forced = LodState(sample, tf, 32.0, PreprocessRequest(levels=LevelChoice(force=0), use_cache=False,
                                                           progress=False))
    level = one.current.index[..., 3] & 0xFF
    assert set(np.unique(level)) <= {0, INDEX_INVISIBLE}
    assert np.array_equal(level, forced.current.index[..., 3] & 0xFF)
    hidden = level == INDEX_INVISIBLE              # their means (x) and skip-whole flags (w) too
    assert hidden.any() and np.array_equal(one.current.index[hidden], forced.current.index[hidden])
    with pytest.raises(ValueError, match="one-level"):
        MultiResolutionObject(gl_ctx, one)
    with VolumeRenderObject(gl_ctx, one) as obj:
        assert obj.change is one.current


def test_the_lod_default_is_decided_once(sample):
    tf = load_preset("CT-Bone")
    assert PreprocessRequest().resolved().strategy is LodStrategy.TF
    assert PreprocessRequest(view=View.of(CAM, sample)).resolved().strategy is LodStrategy.VIEW
    assert PreprocessRequest(strategy="thesis", view=View.of(CAM, sample)).resolved().strategy is LodStrategy.THESIS
    with pytest.raises(ValueError, match="needs a camera"):
        PreprocessRequest(strategy="view").resolved()
    with pytest.raises(ValueError, match="unknown LOD strategy 'best'; use one of thesis, tf, view"):
        LodState(sample, tf, 1.0, PreprocessRequest(strategy="best", use_cache=False, progress=False))
