"""Out-of-core pre-processing per chunk on Dask (mrviewer.preprocess.chunked, issue 16 point 3):
bit-identical to the in-memory path whatever the source and its chunking, on the threaded scheduler
and on a 2-worker dask.distributed LocalCluster; memory bounded by the outputs plus a working set."""
from __future__ import annotations

from dataclasses import fields
import pickle
import tracemalloc

import numpy as np
import pytest
import zarr

from benchmarks.phantom import phantom_volume
from mrviewer.errors import InputError
from mrviewer.preprocess import dask_runner
from mrviewer.preprocess.blocking import BlockPyramid, build_pyramid
from mrviewer.preprocess.chunked import build_pyramid_chunked
from mrviewer.preprocess.lod.statistics import DistortionStats
from mrviewer.preprocess.request import PreprocessRequest
from mrviewer.preprocess.lod.strategy import select_levels
from mrviewer.preprocess.packing import pack
from mrviewer.preprocess.pipeline import add_distortion_stats, bytes_per_voxel
from mrviewer.transfer import load_preset
from mrviewer.volume import Volume

#: Small, unaligned source chunks (neither a multiple nor a divisor of 16 or 64).
ODD_CHUNKS = (37, 41, 29)


def assert_identical(a, b, cls=BlockPyramid):
    """Every field equal: arrays by value and dtype, other values by value and type."""
    for f in fields(cls):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "levels":
            assert x.keys() == y.keys()
            for level in x:
                assert x[level].dtype == y[level].dtype and np.array_equal(x[level], y[level]), f"level {level}"
        elif f.name == "distortion_stats":
            assert (x is None) == (y is None)
            if x is not None:
                assert_identical(x, y, DistortionStats)
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), f.name
        else:
            assert type(x) is type(y) and x == y, (f.name, x, y)


def reference(volume: Volume, block_size: int = 16) -> BlockPyramid:
    """The in-memory path: build_pyramid + add_distortion_stats (what the pipeline does)."""
    pyr = build_pyramid(np.asarray(volume.voxels), block_size)
    return add_distortion_stats(volume, pyr)


def store(path, voxels, chunks=ODD_CHUNKS, zarr_format=2):
    z = zarr.create_array(store=str(path), shape=voxels.shape, chunks=chunks, dtype=voxels.dtype,
                          zarr_format=zarr_format)
    z[:] = voxels
    return zarr.open_array(str(path), mode="r")


def memmap_of(path, voxels):
    mm = np.lib.format.open_memmap(str(path), mode="w+", dtype=voxels.dtype, shape=voxels.shape)
    mm[:] = voxels
    mm.flush()
    del mm
    return np.load(str(path), mmap_mode="r")


def traced_peak(fn):
    """(result, peak bytes numpy and Python allocated while ``fn`` ran), by tracemalloc, on 2 worker threads.

    The working set grows with the threads (measured: 4 MiB + 2 MiB per thread for the pyramid alone,
    10 MiB + 13 MiB per thread with the statistics of the CT phantom), so the count is fixed here.
    """
    import dask
    with dask.config.set(num_workers=2):
        tracemalloc.start()
        try:
            out = fn()
            return out, tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()


def output_bytes(pyr: BlockPyramid) -> int:
    n = sum(a.nbytes for a in pyr.levels.values()) + pyr.bmin.nbytes + pyr.bmax.nbytes + pyr.bmean.nbytes
    return n + pyr.hist.nbytes + (pyr.distortion_stats.nbytes if pyr.distortion_stats is not None else 0)


@pytest.fixture(scope="module")
def phantom():
    """The 256^3 CT phantom (0.7-0.9 s to build on the 2-core VM) and its in-memory pyramid + statistics."""
    vol = phantom_volume(256)
    return vol, reference(vol)


@pytest.fixture(scope="module")
def odd():
    """A CT-like volume of 75 x 83 x 97 voxels: edge blocks and edge chunks on every axis (padding)."""
    vol = phantom_volume(97)
    vol.voxels = np.ascontiguousarray(vol.voxels[5:80, 7:90])
    return vol


# --- bit-identical to the in-memory path -------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("zarr_format", [2, 3])
def test_zarr_with_small_unaligned_chunks_gives_the_in_memory_result(phantom, tmp_path, zarr_format):
    """256^3 phantom as Zarr (37 x 41 x 29 chunks): pyramid, block statistics, histograms, LOD statistics,
    then the LOD selection and the packed atlas, all identical to the in-memory path."""
    vol, ref = phantom
    src = store(tmp_path / "v.zarr", vol.voxels, zarr_format=zarr_format)
    pyr = build_pyramid_chunked(src, modality=vol.modality, progress=False)
    assert_identical(pyr, ref)
    tf = load_preset("CT-Bone")
    bpv = bytes_per_voxel(vol.voxels.dtype)
    lv_ref, rep_ref = select_levels(ref, tf, 2.0, PreprocessRequest(strategy="tf"), bytes_per_voxel=bpv)
    lv, rep = select_levels(pyr, tf, 2.0, PreprocessRequest(strategy="tf"), bytes_per_voxel=bpv)
    assert np.array_equal(lv, lv_ref) and rep == rep_ref
    assert set(np.unique(lv)) == {-1, 0, 1, 2, 3, 4}         # every level and invisible blocks: a real test
    a_ref = pack(vol.voxels, ref, lv_ref, rep_ref)
    a = pack(np.asarray(src), pyr, lv, rep)
    for name in ("data", "index", "means", "levels"):
        x, y = getattr(a, name), getattr(a_ref, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name


def test_memmap_source_bounded_memory_and_identical(phantom, tmp_path):
    """The phantom as a memmap: identical result; traced peak = outputs + a small working set.

    Measured (2-core VM, 2 threads): peak 62 MiB, of which outputs 23 MiB (statistics 18), so a
    39 MiB working set against the 64 MiB allowed; the in-memory path needs the 32 MiB volume plus
    206 MiB traced while it builds. (512^3 phantom: 167 MiB with 120 MiB of outputs, against 973 MiB.)
    """
    vol, ref = phantom
    mm = memmap_of(tmp_path / "v.npy", vol.voxels)
    build_pyramid_chunked(mm[:32, :32, :32], progress=False)          # imports outside the trace
    pyr, peak = traced_peak(lambda: build_pyramid_chunked(mm, modality=vol.modality, progress=False))
    assert_identical(pyr, ref)
    assert peak < output_bytes(pyr) + 64 * 2 ** 20, peak / 2 ** 20


@pytest.mark.parametrize("block_size, chunk_blocks", [(16, 4), (16, 3), (8, 5)])
def test_edge_blocks_and_chunks_any_source(odd, tmp_path, block_size, chunk_blocks):
    """A shape that is no multiple of the block or the chunk size: padding as build_pyramid pads,
    from numpy, memmap, Zarr and dask sources."""
    import dask.array as da
    ref = reference(odd, block_size)
    sources = {"numpy": odd.voxels, "memmap": memmap_of(tmp_path / "v.npy", odd.voxels),
               "zarr": store(tmp_path / "v.zarr", odd.voxels),
               "dask": da.from_array(odd.voxels, chunks=ODD_CHUNKS)}
    for name, src in sources.items():
        pyr = build_pyramid_chunked(src, block_size, modality=odd.modality, progress=False, chunk_blocks=chunk_blocks)
        assert_identical(pyr, ref)


def test_float_volume_and_no_statistics(tmp_path):
    """Float data (float32 levels, float bins) and stats=False (no distortion_stats)."""
    rng = np.random.default_rng(4)
    v = rng.normal(100.0, 40.0, (40, 52, 70)).astype(np.float32)
    vol = Volume(v, (1.0, 1.0, 1.0), modality="MR")
    ref = reference(vol)
    assert_identical(build_pyramid_chunked(store(tmp_path / "f.zarr", v), modality="MR", progress=False), ref)
    pyr = build_pyramid_chunked(v, stats=False, progress=False)
    assert pyr.distortion_stats is None
    assert_identical(pyr, build_pyramid(v))


# --- dask.distributed --------------------------------------------------------------------------------
@pytest.mark.slow
def test_local_cluster_two_workers(odd, tmp_path, monkeypatch):
    """A 2-worker LocalCluster (separate processes): identical results through a Client and through
    $MRVIEWER_DASK_SCHEDULER; the memmap travels as its file name, not its data. Cluster start-up
    measured 3.4 s on the 2-core VM, the first run ~4 s (the workers import mrviewer)."""
    import logging
    from distributed import Client, LocalCluster
    ref = reference(odd)
    mm = memmap_of(tmp_path / "v.npy", odd.voxels)
    assert len(pickle.dumps(dask_runner.ArraySource(mm))) < 1000
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None, silence_logs=logging.ERROR)
    with cluster, Client(cluster) as client:
        bars = record_progress(monkeypatch)
        pyr = build_pyramid_chunked(store(tmp_path / "v.zarr", odd.voxels), modality=odd.modality, scheduler=client)
        assert_identical(pyr, ref)
        n_chunks = 2 * 2 * 2                                  # 75 x 83 x 97 in 64^3 chunks
        assert [b["n"] for b in bars] == [n_chunks, n_chunks]
        monkeypatch.setenv("MRVIEWER_DASK_SCHEDULER", cluster.scheduler_address)
        assert_identical(build_pyramid_chunked(mm, modality=odd.modality, progress=False), ref)


# --- schedulers and progress -------------------------------------------------------------------------
def record_progress(monkeypatch) -> list[dict]:
    """Replace tqdm by a recorder of each bar's total and updates."""
    import tqdm
    bars = []

    class Bar:
        def __init__(self, total=None, desc="", **kw):
            self.rec = {"total": total, "desc": desc, "n": 0, "disable": kw.get("disable")}
            bars.append(self.rec)

        def update(self, n=1):
            self.rec["n"] += n

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

    monkeypatch.setattr(tqdm, "tqdm", Bar)
    return bars


def test_progress_counts_every_chunk_on_stderr_bars(odd, monkeypatch):
    bars = record_progress(monkeypatch)
    build_pyramid_chunked(odd.voxels, progress=True, chunk_blocks=2)          # 3 x 3 x 4 chunks of 32^3
    # one task per row of chunks along x (3 x 3 rows), the Dask graph one per chunk
    assert [(b["desc"], b["total"], b["n"]) for b in bars] == [("value range", 9, 9), ("blocks + statistics", 9, 9)]
    bars.clear()
    build_pyramid_chunked(odd.voxels, progress=True, chunk_blocks=2, scheduler="sync")
    assert [(b["desc"], b["total"], b["n"]) for b in bars] == [("value range", 36, 36),
                                                                ("blocks + statistics", 36, 36)]
    assert all(b["disable"] is None for b in bars)                            # tqdm's own TTY test decides
    bars.clear()
    build_pyramid_chunked(odd.voxels, progress=False, stats=False, value_range=(-1024, 3071))
    assert [(b["desc"], b["disable"]) for b in bars] == [("blocks", True)]    # no range pass when given


def test_environment_selects_the_local_schedulers(odd, monkeypatch):
    ref = reference(odd)
    for name in ("sync", "threads"):
        monkeypatch.setenv("MRVIEWER_DASK_SCHEDULER", name)
        assert_identical(build_pyramid_chunked(odd.voxels, modality=odd.modality, progress=False), ref)


@pytest.mark.parametrize("bad", ["processes", "tcp//host:8786", 42])
def test_unknown_scheduler_is_an_input_error(odd, bad):
    with pytest.raises(InputError, match="Dask scheduler"):
        build_pyramid_chunked(odd.voxels[:16, :16, :16], progress=False, scheduler=bad)


def test_unreachable_scheduler_is_one_clear_line(odd, monkeypatch):
    monkeypatch.setattr(dask_runner, "CONNECT_TIMEOUT_S", 1)
    monkeypatch.setenv("MRVIEWER_DASK_SCHEDULER", "tcp://127.0.0.1:9")
    with pytest.raises(InputError, match="tcp://127.0.0.1:9: cannot connect") as exc:
        build_pyramid_chunked(odd.voxels[:16, :16, :16], progress=False)
    assert "\n" not in str(exc.value)


# --- memory ------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_512_cubed_memmap_stays_within_outputs_plus_a_working_set(tmp_path):
    """512^3 int16 memmap (256 MiB): the pyramid, block statistics and histograms in a traced peak of
    outputs (41 MiB) + working set (measured 10 MiB, 51 MiB in all; 32 MiB allowed), where the in-memory
    path needs the 256 MiB volume plus its build (measured 321 MiB traced with np.array of the memmap).
    The statistics are left out to keep this test at a few seconds (with them: 17 s on the VM)."""
    n = 512
    mm = np.lib.format.open_memmap(str(tmp_path / "v.npy"), mode="w+", dtype=np.int16, shape=(n, n, n))
    y, x = np.ogrid[:n, :n]
    yx = ((y * 7 + x * 3) % 1200 - 1000).astype(np.int16)
    for z in range(n):                                  # a slice at a time: 256 MiB file, never in memory
        np.add(yx, np.int16(z % 97), out=mm[z])
    mm.flush()
    del mm
    mm = np.load(str(tmp_path / "v.npy"), mmap_mode="r")
    build_pyramid_chunked(mm[:32, :32, :32], progress=False, stats=False)
    pyr, peak = traced_peak(lambda: build_pyramid_chunked(mm, progress=False, stats=False))
    assert pyr.value_range == (-1000.0, 295.0) and pyr.grid == (32, 32, 32)
    assert peak < output_bytes(pyr) + 32 * 2 ** 20 < mm.nbytes / 3, (peak / 2 ** 20, output_bytes(pyr) / 2 ** 20)
    lv = pyr.levels[4].reshape(32, 32, 32)                 # spot check against the in-memory path on a corner
    corner = build_pyramid(np.asarray(mm[:64, :64, :64]))
    assert np.array_equal(lv[:4, :4, :4].ravel(), corner.levels[4].ravel())


def test_run_boxes_gives_each_box_its_own_region_in_order():
    vox = np.arange(5 * 70 * 150, dtype=np.int16).reshape(5, 70, 150)
    boxes = dask_runner.chunk_boxes(vox.shape, 32)
    got = []
    dask_runner.run_boxes(vox, boxes, lambda region, i: (i, region.copy()), list(range(len(boxes))), got.append,
                          "test", progress=False)
    assert [i for i, _ in got] == list(range(len(boxes)))
    for i, region in got:
        np.testing.assert_array_equal(region, vox[boxes[i]])
