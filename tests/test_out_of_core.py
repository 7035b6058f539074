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


# --------------------------------------------------------------------------------------
# memory: a Zarr array is never held whole (issue 23, point 5)
# --------------------------------------------------------------------------------------

_PEAK_CHILD = """
import sys
# The slab reads (the value range, the fingerprint) scaled down with the volume: at 4 MB a slab is one
# row of 64^3 chunks here (32 MB, 1/8 of the 512^3 array), as a 64 MB slab is one row of 128^3 chunks
# (256 MB, 1/8) of the issue's 2 GiB 1024^3 array.
# (Only where the test asks: SMALL_SLABS; the 1024^3 test runs the real sizes.)
import os
import mrviewer.volume, mrviewer.preprocess.cache
if os.environ.get("SMALL_SLABS"):
    mrviewer.volume.slab_min_max.__defaults__ = (4 << 20,)
    mrviewer.preprocess.cache.STREAM_SLAB_BYTES = 4 << 20
from mrviewer.cli import main
import mrviewer.preprocess.pipeline, mrviewer.preprocess.chunked, skimage.filters  # noqa: F401
if sys.argv[1] == "baseline":      # the imports and the store opened: the peak every run starts from
    from mrviewer.reading import read_volume
    read_volume(sys.argv[2], spacing=(1.0, 1.0, 1.0))
    rc = 0
else:
    rc = main(sys.argv[1:])
peak = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")][0]
sys.stdout.write("\\npeak_kib %d\\n" % peak)
sys.exit(rc)
"""


def _peak_mb(*args, env) -> tuple[float, str]:
    """The child's (``_PEAK_CHILD``) peak RSS in MiB and its standard output."""
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-c", _PEAK_CHILD, *(str(a) for a in args)], capture_output=True,
                       text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    return int(r.stdout.rsplit("peak_kib", 1)[1]) / 1024, r.stdout


@pytest.mark.slow
def test_preprocess_of_a_zarr_array_holds_no_copy_of_it(tmp_path):
    """``mrviewer preprocess X.zarr`` (a plain Zarr array: no unit, so the relative default preset is
    resolved on the volume), a miss and then a cache hit, holds no copy of the array: its peak RSS
    stays under the imports and the opened store (the baseline) plus the volume's size. Before the
    fix, resolving the relative TF took ``np.asarray`` of the whole array, 2x its size (Dask's chunks
    and their concatenation): 4.26 GB for the issue's 2 GiB 1024^3 array, and here (2-core VM)
    baseline 50 MB, miss and hit 566 MB for this 256 MB one. Now the TF reads the windowing's strided
    sample of a few chunks: miss 189 MB, hit 175 MB, the rest being one slab read (the value range,
    the fingerprint), the pyramid build (a few chunks per thread), the blocks' meta-data and the 2 MB
    atlas. One copy (baseline + 256 MB) fails the bound; two did."""
    import os
    import zarr
    n, c = 512, 64
    path = tmp_path / "x.zarr"
    arr = zarr.open_array(str(path), mode="w", shape=(n,) * 3, chunks=(c,) * 3, dtype="i2")
    ax = (np.arange(n, dtype=np.float32) - n / 2) / (n / 2)
    for z in range(0, n, c):                 # a smooth body in -1000 air: some blocks invisible, the LOD bites
        zz, yy, xx = ax[z:z + c, None, None], ax[None, :, None], ax[None, None, :]
        r2 = zz ** 2 * 0.6 + yy ** 2 / 0.5 + (xx / 0.8) ** 2
        body = 40 + 300 * np.sin(8 * zz) * np.cos(6 * yy) * np.cos(5 * xx)
        arr[z:z + c] = np.where(r2 < 1, body, -1000).astype(np.int16)
    volume_mb = n ** 3 * 2 / 2 ** 20
    env = {**os.environ, "MRVIEWER_CACHE": str(tmp_path / "cache"), "SMALL_SLABS": "1",
           "MRVIEWER_BRICK_STORE_BYTES": str(16 << 20)}      # the brick-store path that 1024^3 takes
    base, _ = _peak_mb("baseline", path, env=env)
    run = ["preprocess", path, "--spacing", "1,1,1", "--budget", "2", "--lod", "thesis"]
    (miss, out_miss), (hit, out_hit) = _peak_mb(*run, env=env), _peak_mb(*run, env=env)
    assert "cache    miss, written" in out_miss and "cache    hit" in out_hit, (out_miss, out_hit)
    for what, peak in (("miss", miss), ("hit", hit)):
        assert peak < base + volume_mb, (what, peak, base, volume_mb)


@pytest.mark.slow
def test_a_1024_cubed_zarr_array_stays_within_the_readme_memory_bound(tmp_path):
    """The issue's 1024^3 int16 Zarr array (2 GiB, 128^3 chunks), ``preprocess --lod tf --budget 64`` (the brick
    store with the LOD statistics, then the LOD and the atlas) in a child process, a miss and then a cache hit:
    peak RSS within what the README states, the baseline (imports, the store opened) plus the budget plus
    0.5 GB plus 500 bytes a block (262,144 blocks: 131 MB); 2.2 GB in all, against the 2 GiB array and the
    4.3 GB measured before issue 23. Measured on the 2-core VM: baseline 50 MB, miss 598 MB, hit 365 MB, bound
    751 MB. The slab reads of the value range and the fingerprint take 64 MB pieces of a chunk row (a row of 128^3
    chunks is 256 MB here): reading whole rows the miss peaked at 739 MB and the hit at 740 MB."""
    import os
    import zarr
    n, c, budget = 1024, 128, 64
    path = tmp_path / "x.zarr"
    arr = zarr.open_array(str(path), mode="w", shape=(n,) * 3, chunks=(c,) * 3, dtype="i2")
    ax = (np.arange(n, dtype=np.float32) - n / 2) / (n / 2)
    for z in range(0, n, c):
        zz, yy, xx = ax[z:z + c, None, None], ax[None, :, None], ax[None, None, :]
        r2 = zz ** 2 * 0.6 + yy ** 2 / 0.5 + (xx / 0.8) ** 2
        body = 40 + 300 * np.sin(8 * zz) * np.cos(6 * yy) * np.cos(5 * xx)
        arr[z:z + c] = np.where(r2 < 1, body, -1000).astype(np.int16)
    env = {**os.environ, "MRVIEWER_CACHE": str(tmp_path / "cache")}
    base, _ = _peak_mb("baseline", path, env=env)
    bound = base + budget + 512 + 500 * (n // 16) ** 3 / 2 ** 20
    run = ["preprocess", path, "--spacing", "1,1,1", "--budget", str(budget), "--lod", "tf"]
    (miss, out_miss), (hit, out_hit) = _peak_mb(*run, env=env), _peak_mb(*run, env=env)
    assert "cache    miss, written" in out_miss and "cache    hit" in out_hit, (out_miss, out_hit)
    assert miss < bound and hit < bound, (miss, hit, base, bound)
    print(f"1024^3: baseline {base:.0f} MB, miss {miss:.0f} MB, hit {hit:.0f} MB, bound {bound:.0f} MB")
