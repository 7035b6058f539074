"""The Zarr brick store (mrviewer.preprocess.brick_store, issue 16 point 3): the cache entry of volumes above
$MRVIEWER_BRICK_STORE_BYTES, equal to the in-memory pre-processing, a hit without rebuilding, never trusted
when damaged, nothing half-written, counted by cache info / evict / clear, streamed in bounded memory."""
from __future__ import annotations

import errno
import json
import os
from pathlib import Path
import subprocess
import sys
import time

import numpy as np
import pytest
import zarr

from benchmarks.phantom import phantom_volume
from mrviewer.errors import InputError
from mrviewer.preprocess import brick_cache, brick_store, cache
from mrviewer.preprocess.chunked import ChunkCollector, build_pyramid_chunked
from mrviewer.preprocess.pipeline import load_or_build_pyramid_status
from mrviewer.preprocess.request import PreprocessRequest
from mrviewer.volume import Volume
from tests.test_chunked import output_bytes, reference, store, traced_peak

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def bricks_env(cache_env, monkeypatch):
    """Every volume of more than 1000 bytes goes to a brick store, in chunks of 1000 blocks and 300007
    entries: several chunks per array, bands (1024 blocks at 256^3) that end inside a chunk."""
    monkeypatch.setenv(brick_cache.BRICK_STORE_ENV, "1000")
    monkeypatch.setattr(brick_store, "CHUNK_BYTES", 1)
    monkeypatch.setattr(brick_store, "CHUNK_BLOCKS", 1000)
    monkeypatch.setattr(brick_store, "CHUNK_ENTRIES", 300_007)
    return cache_env


@pytest.fixture(scope="module")
def phantom():
    """The 256^3 CT phantom and its in-memory pyramid + statistics (build_pyramid + add_distortion_stats)."""
    vol = phantom_volume(256)
    return vol, reference(vol)


@pytest.fixture(scope="module")
def small():
    """A 75 x 83 x 97 CT-like volume (edge blocks and chunks on every axis) and its in-memory result."""
    vol = phantom_volume(97)
    vol.voxels = np.ascontiguousarray(vol.voxels[5:80, 7:90])
    return vol, reference(vol)


def lazy(vol, path) -> Volume:
    """``vol`` as a Zarr store with small unaligned chunks (37 x 41 x 29) at ``path`` (written once), opened lazily."""
    src = zarr.open_array(str(path), mode="r") if Path(path).exists() else store(path, vol.voxels)
    return Volume(src, vol.spacing, vol.affine, modality=vol.modality)


def assert_equal_to(pyr, ref):
    """The store's pyramid equals the in-memory one array by array (dtype, shape, values; lazy ones read
    whole here), levels / hist / the statistics' entries being Zarr arrays, the rest numpy."""
    for name in ("block_size", "grid", "shape", "dtype", "pad_value", "value_range"):
        assert getattr(pyr, name) == getattr(ref, name), name
    lazy_arrays = [(pyr.levels[lv], ref.levels[lv]) for lv in ref.levels] + [(pyr.hist, ref.hist)]
    assert pyr.levels.keys() == ref.levels.keys()
    a, b = pyr.distortion_stats, ref.distortion_stats
    lazy_arrays += [(getattr(a, n), getattr(b, n)) for n in ("pair", "count", "cell_bin", "cell_count")]
    for x, y in lazy_arrays:
        assert isinstance(x, zarr.Array)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(np.asarray(x[...]), y)
    for x, y in [(getattr(pyr, n), getattr(ref, n)) for n in ("bmin", "bmax", "bmean")] + \
                [(getattr(a, n), getattr(b, n)) for n in ("indptr", "cell_indptr")]:
        assert isinstance(x, np.ndarray) and x.dtype == y.dtype and np.array_equal(x, y)
    for name in ("n_bins", "value_range", "data_range", "integer", "reconstruction", "block_size", "n_blocks",
                 "n_levels", "cell_level", "nnz", "cell_nnz"):
        assert getattr(a, name) == getattr(b, name), name


def no_rebuild(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("rebuilt")
    monkeypatch.setattr(brick_store, "build_pyramid_chunked", boom)


def listing(folder: Path) -> list[str]:
    return sorted(os.listdir(folder)) if folder.exists() else []


# --- equal to the in-memory path, a hit the second time -----------------------------------------------------
@pytest.mark.slow
def test_store_equals_the_in_memory_path_and_the_second_run_is_a_hit(phantom, bricks_env, tmp_path, monkeypatch):
    vol, ref = phantom
    src = lazy(vol, tmp_path / "v.zarr")
    pyr, status, path = load_or_build_pyramid_status(src, progress=False)
    key = cache.fingerprint(src.voxels, src.spacing, src.affine, 16)
    assert status == "written" and Path(path) == cache.brick_path(key) == bricks_env / "bricks" / f"{key[:32]}.zarr"
    assert listing(bricks_env) == ["bricks"] and listing(bricks_env / "bricks") == [f"{key[:32]}.zarr"]
    assert pyr.levels[1].chunks[0] == 1000 and pyr.distortion_stats.pair.chunks == (300_007,)
    assert pyr.distortion_stats.nnz > 3 * 300_007                      # several chunks, a partial last one
    assert_equal_to(pyr, ref)
    no_rebuild(monkeypatch)                                             # the second run must not build
    hit, status, path2 = load_or_build_pyramid_status(lazy(vol, tmp_path / "v.zarr"), progress=False)
    assert (status, path2) == ("hit", path)
    assert_equal_to(hit, ref)


def test_atlas_from_the_store_equals_the_in_memory_atlas(small, bricks_env, tmp_path):
    """preprocess() on the brick store (LOD selection and packing reading its arrays): the same atlas as
    the volume in memory without any cache, at a budget that leaves blocks at every level."""
    from mrviewer.preprocess.pipeline import preprocess
    from mrviewer.transfer import load_preset
    vol, _ = small
    tf = load_preset("CT-Bone")
    mem = preprocess(vol, tf, 0.3, PreprocessRequest(progress=False, use_cache=False))
    assert set(np.unique(mem.atlas.levels)) >= {0, 1, 2}
    for status in ("written", "hit"):
        pre = preprocess(lazy(vol, tmp_path / "v.zarr"), tf, 0.3, PreprocessRequest(progress=False))
        assert pre.cache_status == status and isinstance(pre.pyramid.levels[1], zarr.Array)
        for name in ("data", "index", "levels"):
            x, y = getattr(pre.atlas, name), getattr(mem.atlas, name)
            assert x.dtype == y.dtype and np.array_equal(x, y), name


def test_store_without_statistics_is_rebuilt_when_they_are_asked_for(small, bricks_env, tmp_path):
    vol, ref = small
    pyr, status, _ = load_or_build_pyramid_status(lazy(vol, tmp_path / "v.zarr"), progress=False, distortion=False)
    assert status == "written" and pyr.distortion_stats is None
    assert np.array_equal(np.asarray(pyr.levels[2][...]), ref.levels[2])
    pyr, status, _ = load_or_build_pyramid_status(lazy(vol, tmp_path / "v.zarr"), progress=False)
    assert status == "written"
    assert_equal_to(pyr, ref)
    assert load_or_build_pyramid_status(lazy(vol, tmp_path / "v.zarr"), progress=False)[1] == "hit"


# --- damaged stores: a miss with one note, rebuilt ----------------------------------------------------------
def _chunk(store_path: Path, array: str, i: int = 1) -> Path:
    files = sorted(p for p in (store_path / array / "c").rglob("*") if p.is_file())
    return files[min(i, len(files) - 1)]


def _edit_manifest(store_path: Path, mutate) -> None:
    meta = store_path / "zarr.json"
    doc = json.loads(meta.read_text())
    mutate(doc["attributes"])
    meta.write_text(json.dumps(doc))


def _flip(path: Path) -> None:
    b = bytearray(path.read_bytes())
    b[len(b) // 2] ^= 0x10
    path.write_bytes(bytes(b))


DAMAGE = {
    "no manifest": (lambda p: _edit_manifest(p, lambda a: a.pop(brick_store.MANIFEST_ATTR)), "no manifest"),
    "manifest edited": (lambda p: _edit_manifest(
        p, lambda a: a[brick_store.MANIFEST_ATTR]["entry"].update(pad_value=0.0)), "manifest checksum"),
    "chunk truncated": (lambda p: _chunk(p, "levels/1").write_bytes(_chunk(p, "levels/1").read_bytes()[:100]),
                        "truncated or incomplete"),
    "chunk deleted": (lambda p: _chunk(p, "hist").unlink(), "truncated or incomplete"),
    "byte flipped": (lambda p: _flip(_chunk(p, "pair")), "fails its CRC-32C"),
    "not a store": (lambda p: (p / "zarr.json").unlink(), "not a brick store"),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_damaged_store_is_rebuilt_with_one_note(small, bricks_env, tmp_path, capsys, damage):
    vol, ref = small
    _, status, path = load_or_build_pyramid_status(lazy(vol, tmp_path / "v.zarr"), progress=False)
    assert status == "written"
    fn, reason = DAMAGE[damage]
    fn(Path(path))
    capsys.readouterr()
    pyr, status, path2 = load_or_build_pyramid_status(lazy(vol, tmp_path / "v.zarr"), progress=False)
    err = capsys.readouterr().err.strip().splitlines()
    assert status == "written" and path2 == path
    assert len(err) == 1 and "is invalid" in err[0] and reason in err[0] and "rebuilding" in err[0], err
    assert_equal_to(pyr, ref)
    assert listing(bricks_env / "bricks") == [Path(path).name]         # the damaged one is gone, no temp left
    assert load_or_build_pyramid_status(lazy(vol, tmp_path / "v.zarr"), progress=False)[1] == "hit"


# --- nothing half-written -----------------------------------------------------------------------------------
def test_exception_mid_build_leaves_nothing(small, bricks_env, tmp_path, monkeypatch):
    vol, ref = small
    calls = {"n": 0}
    real = brick_store._Appender.append

    def failing(exc):
        def append(self, a):
            calls["n"] += 1
            if calls["n"] == 5:                                # after some chunks are on disk
                raise exc
            real(self, a)
        return append

    monkeypatch.setattr(brick_store._Appender, "append", failing(RuntimeError("injected")))
    with pytest.raises(RuntimeError, match="injected"):
        load_or_build_pyramid_status(lazy(vol, tmp_path / "v.zarr"), progress=False)
    assert listing(bricks_env / "bricks") == []
    calls["n"] = 0
    monkeypatch.setattr(brick_store._Appender, "append", failing(OSError(errno.ENOSPC, "No space left on device")))
    with pytest.raises(InputError, match="cannot write the brick store .*No space left on device") as exc:
        load_or_build_pyramid_status(lazy(vol, tmp_path / "v.zarr"), progress=False)
    assert "\n" not in str(exc.value)
    assert listing(bricks_env / "bricks") == []
    monkeypatch.setattr(brick_store._Appender, "append", real)
    pyr, status, _ = load_or_build_pyramid_status(lazy(vol, tmp_path / "v.zarr"), progress=False)
    assert status == "written"
    assert_equal_to(pyr, ref)


# --- cache info, evict, clear -------------------------------------------------------------------------------
def _tree_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def test_cache_info_evict_and_clear_count_brick_stores(small, bricks_env, tmp_path, monkeypatch):
    vol, _ = small
    _, status, path = load_or_build_pyramid_status(lazy(vol, tmp_path / "v.zarr"), progress=False)
    path = Path(path)
    tiny = Volume(np.arange(125, dtype=np.int16).reshape(5, 5, 5), (1.0, 1.0, 1.0))       # 250 B: an .npz entry
    _, status_npz, npz = load_or_build_pyramid_status(tiny, progress=False)
    assert status == status_npz == "written" and npz.endswith(".npz")
    os.utime(path, (time.time() - 100, time.time() - 100))              # the store was used longest ago
    stale = bricks_env / "bricks" / ".tmp-crashed.zarr"
    (stale / "levels").mkdir(parents=True)
    (stale / "levels" / "zarr.json").write_bytes(b"x" * 70)
    old = time.time() - cache.STALE_TEMP_SECONDS - 60
    for p in (stale / "levels" / "zarr.json", stale / "levels", stale):
        os.utime(p, (old, old))
    size = _tree_bytes(path)
    inf = cache.info()
    assert inf.n_entries == 2 and inf.temp_files == 1 and inf.temp_bytes == 70
    store_info = [e for e in inf.entries if e.kind == "bricks"]
    assert len(store_info) == 1 and store_info[0].path == path and store_info[0].size == size
    assert store_info[0].key == path.stem and inf.total_bytes == size + Path(npz).stat().st_size
    assert f"{path.stem}" in inf.summary() and "(brick store)" in inf.summary()
    limit_gb = (Path(npz).stat().st_size + 10) / 1e9                   # room for the .npz only
    monkeypatch.setenv(cache.MAX_GB_ENV, f"{limit_gb:.9f}")
    assert cache.evict() == [path]                                      # LRU first; the stale temp is gone too
    assert listing(bricks_env / "bricks") == [] and Path(npz).exists()
    monkeypatch.delenv(cache.MAX_GB_ENV)
    load_or_build_pyramid_status(lazy(vol, tmp_path / "v.zarr"), progress=False)
    expected = _tree_bytes(path) + Path(npz).stat().st_size
    assert cache.clear() == (2, expected)
    assert listing(bricks_env / "bricks") == [] and cache.info().n_entries == 0


def test_threshold_from_the_environment(small, cache_env, monkeypatch):
    vol, _ = small
    monkeypatch.setenv(brick_cache.BRICK_STORE_ENV, str(vol.nbytes))    # not above it: today's .npz entry
    _, status, path = load_or_build_pyramid_status(vol, progress=False)
    assert status == "written" and path.endswith(".npz")
    assert brick_cache.brick_store_bytes() == vol.nbytes
    monkeypatch.delenv(brick_cache.BRICK_STORE_ENV)
    assert brick_cache.brick_store_bytes() == 1 << 30
    for bad in ("lots", "-5"):
        monkeypatch.setenv(brick_cache.BRICK_STORE_ENV, bad)
        with pytest.raises(InputError, match=brick_cache.BRICK_STORE_ENV):
            load_or_build_pyramid_status(vol, progress=False)


# --- temporary stores: --no-cache, and a store larger than the cache limit ---------------------------------
SESSION = """
import json, sys
import numpy as np
from benchmarks.phantom import phantom_volume
from mrviewer.preprocess.pipeline import load_or_build_pyramid_status
vol = phantom_volume(48)
off = load_or_build_pyramid_status(vol, use_cache=False, progress=False)
import os
os.environ["MRVIEWER_CACHE_MAX_GB"] = "0.000001"
big = load_or_build_pyramid_status(vol, progress=False)
paths = [off[0].extra["brick_store"], big[0].extra["brick_store"]]
assert all(os.path.isdir(p) for p in paths)
assert np.asarray(big[0].levels[1][...]).shape == (27, 8, 8, 8)
print(json.dumps({"status": [off[1], big[1]], "paths": paths}))
"""


def test_no_cache_and_over_the_limit_stores_are_removed_at_exit(tmp_path):
    """--no-cache: a store in $TMPDIR; a store alone above the cache limit: kept for the run. Both are
    removed when the process exits (atexit), which only a separate process can show."""
    env = dict(os.environ, MRVIEWER_CACHE=str(tmp_path / "cache"), MRVIEWER_BRICK_STORE_BYTES="1000",
               TMPDIR=str(tmp_path / "tmp"), PYTHONPATH=str(ROOT))
    (tmp_path / "tmp").mkdir()
    out = subprocess.run([sys.executable, "-c", SESSION], env=env, cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["status"][0] == "off" and res["status"][1].startswith("not written: the brick store")
    assert "alone exceeds the cache limit" in out.stderr
    off, big = (Path(p) for p in res["paths"])
    assert off.is_relative_to(tmp_path / "tmp") and big.parent == tmp_path / "cache" / "bricks"
    assert not off.exists() and not big.exists()
    assert listing(tmp_path / "tmp") == [] and listing(tmp_path / "cache" / "bricks") == []


# --- memory -------------------------------------------------------------------------------------------------
class _Discard(ChunkCollector):
    """Drops every chunk's results: the build's own working set, without any outputs."""

    def _allocate(self):
        pass

    def add(self, res):
        pass

    def result(self):
        return None


@pytest.mark.slow
def test_streaming_writer_memory_stays_well_below_the_result(phantom, tmp_path):
    """256^3 phantom from Zarr (37 x 41 x 29 chunks), traced peaks, default store chunks, the synchronous
    scheduler (on threads the peak also depends on whether the workers' temporaries, up to ~25 MiB a call of
    :data:`~mrviewer.preprocess.chunked.STATS_BLOCKS` blocks, overlap a band's flush: the writer's share then
    measured 4-16 MiB over runs of the same code).

    Measured on the 2-core VM (MiB): the build alone, results dropped, 26.2-26.3; the brick store 34.8-35.0
    (the result it writes: 23.1). The writer's own share, 8.6-8.8 MiB (a third of the result), is one band
    of pending statistics (a quarter of them at 256^3, 1/32 at 2048^3), the unfilled last chunk of each
    array (<= 1 MiB each) and Zarr's encoding of one chunk. It grows with a band, not with the volume.
    Allowed: half the result, and below the in-memory collector."""
    vol, ref = phantom
    src = store(tmp_path / "v.zarr", vol.voxels)
    vr = ref.value_range
    sliced = brick_store._Slices(src)                      # what build_brick_store reads a Zarr source through
    kw = dict(modality="CT", progress=False, value_range=vr, scheduler="synchronous")
    build_pyramid_chunked(sliced, collector=_Discard, **kw)                  # imports outside the trace
    _, base = traced_peak(lambda: build_pyramid_chunked(sliced, collector=_Discard, **kw))
    pyr, in_memory = traced_peak(lambda: build_pyramid_chunked(sliced, **kw))
    out = output_bytes(pyr)
    del pyr
    path, streamed = traced_peak(lambda: brick_store.build_brick_store(src, tmp_path / "b.zarr", "", **kw))
    mib = 2 ** 20
    numbers = (base / mib, in_memory / mib, streamed / mib, out / mib)
    assert streamed - base < out / 2, numbers                          # the writer's own memory
    assert streamed < in_memory, numbers
    assert_equal_to(brick_store.open_brick_store(path), ref)
