"""Volumes read lazily (an OME-Zarr store, a memory map) through the whole pipeline: the chunked
pre-processing, the cache, the level-0 gather from the store, the render, the CLI's --scheduler."""
from __future__ import annotations

import numpy as np
import pytest

from mrviewer.camera import Camera
from mrviewer.cli import main
from mrviewer.convert import convert
from mrviewer.preprocess import cache
from mrviewer.preprocess.blocking import block_grid, gather_level0
from mrviewer.reading import read_volume
from mrviewer.render.raycast import RayCaster
from mrviewer.render.volume_object import MultiResolutionObject
from mrviewer.transfer import load_preset
from mrviewer.volume import Volume
from mrviewer.preprocess.request import PreprocessRequest


@pytest.fixture(scope="module")
def ct_store(tmp_path_factory):
    """A 70x81x93 CT-like volume (int16, not a whole number of blocks) as OME-Zarr, chunks 32^3."""
    from scipy.ndimage import gaussian_filter
    rng = np.random.default_rng(5)
    v = gaussian_filter(rng.standard_normal((70, 81, 93)), 3.0)
    v = np.rint(-1000 + (v - v.min()) / (v.max() - v.min()) * 2500).astype(np.int16)
    vol = Volume(v, (0.8, 0.8, 1.5), np.diag([0.8, 0.8, 1.5, 1.0]), modality="CT", unit="HU", source="ct")
    path = tmp_path_factory.mktemp("store") / "ct.zarr"
    convert(vol, path, chunk=32, progress=False)
    return path, vol


def test_store_renders_as_the_volume_in_memory(gl_ctx, ct_store, cache_env):
    """The chunked pre-processing of the store, its cache entry and the level-0 blocks read from it
    give the same atlas and the same pixels as the voxels in memory (II at a reduced budget)."""
    path, _ = ct_store
    lazy = read_volume(path)
    assert not lazy.in_memory
    mem = read_volume(path)
    mem.voxels = np.asarray(mem.voxels)
    tf, cam = load_preset("CT-Bone"), Camera(azimuth=40, elevation=15)
    rc = RayCaster(gl_ctx, backend="fragment")
    imgs, atlases = [], []
    try:
        for vol in (mem, lazy, lazy):            # the second lazy run is a cache hit
            obj = MultiResolutionObject.of(gl_ctx, vol, tf, PreprocessRequest(progress=False), budget_mb=0.2,
                                           camera=cam)
            atlases.append((obj.pre.atlas.data.copy(), obj.pre.atlas.index.copy(), obj.pre.cache_status))
            imgs.append(rc.render(obj, cam, (64, 56), mode="ii"))
            obj.release()
    finally:
        rc.release()
    assert [a[2] for a in atlases] == ["written", "written", "hit"]    # the store gets its own key
    for data, index, _ in atlases[1:]:
        assert np.array_equal(data, atlases[0][0]) and np.array_equal(index, atlases[0][1])
    assert np.array_equal(imgs[0], imgs[1]) and np.array_equal(imgs[0], imgs[2])
    assert imgs[0][..., 3].mean() > 0.05


def test_fingerprint_streams_a_store(ct_store):
    path, vol = ct_store
    a = read_volume(path)
    b = read_volume(path)
    k_store = cache.fingerprint(a.voxels, a.spacing, a.affine, 16)
    assert k_store == cache.fingerprint(b.voxels, b.spacing, b.affine, 16)
    assert k_store != cache.fingerprint(np.asarray(a.voxels), a.spacing, a.affine, 16)


def test_gather_level0_from_a_store_with_unaligned_chunks(tmp_path):
    import zarr
    a = np.random.default_rng(1).integers(-1000, 2000, (70, 81, 93)).astype(np.int16)
    z = zarr.open_array(tmp_path / "g.zarr", mode="w", shape=a.shape, chunks=(37, 41, 29), dtype=a.dtype)
    z[:] = a
    n = int(np.prod(block_grid(a.shape, 16)))
    for ids in (np.arange(n), np.random.default_rng(2).choice(n, 17, replace=False), np.array([n - 1, 0])):
        assert np.array_equal(gather_level0(z, ids, 16, -1000), gather_level0(a, ids, 16, -1000))


def test_memmap_volume_is_preprocessed_per_chunk(gl_ctx, tmp_path, monkeypatch):
    """A .npy above the memory-map threshold is mapped and pre-processed per chunk: the same levels."""
    data = np.random.default_rng(3).integers(-1000, 1500, (40, 48, 56)).astype(np.int16)
    np.save(tmp_path / "v.npy", data)
    monkeypatch.setenv("MRVIEWER_MMAP_BYTES", "1000")
    lazy = read_volume(tmp_path / "v.npy", spacing=(1.0, 1.0, 1.0))
    assert isinstance(lazy.voxels, np.memmap)
    mem = Volume(data, lazy.spacing, lazy.affine, modality=lazy.modality, unit=lazy.unit)
    tf = load_preset("CT-Bone")
    objs = [MultiResolutionObject.of(gl_ctx, v, tf, PreprocessRequest(strategy="tf", use_cache=False, progress=False),
                                     budget_mb=0.05)
            for v in (mem, lazy)]
    try:
        assert np.array_equal(objs[0].pre.atlas.levels, objs[1].pre.atlas.levels)
        assert np.array_equal(objs[0].pre.atlas.data, objs[1].pre.atlas.data)
    finally:
        for o in objs:
            o.release()


def test_cli_snapshot_of_a_store_and_the_scheduler(ct_store, tmp_path, capsys):
    path, _ = ct_store
    out = tmp_path / "s.png"
    assert main(["snapshot", str(path), "--scheduler", "sync", "--size", "32x32", "--no-cache", "-o", str(out)]) == 0
    assert out.is_file()
    capsys.readouterr()
    assert main(["snapshot", str(path), "--scheduler", "nonsense", "--size", "32x32", "--no-cache",
                 "-o", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Dask scheduler 'nonsense'" in err[0] and not (tmp_path / "x.png").exists()


def test_corrupt_chunk_is_one_line_and_no_cache_entry(ct_store, tmp_path, capsys, cache_env):
    import shutil
    src, _ = ct_store
    path = tmp_path / "bad.zarr"
    shutil.copytree(src, path)
    chunk = next(p for p in sorted((path / "0").rglob("*")) if p.is_file() and not p.name.startswith("."))
    chunk.write_bytes(b"not a blosc chunk" * 10)
    rc = main(["snapshot", str(path), "--size", "32x32", "-o", str(tmp_path / "x.png")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "bad.zarr" in err[0], err
    assert not (tmp_path / "x.png").exists()
    assert not list(cache_env.glob("*.npz")) if cache_env.exists() else True
