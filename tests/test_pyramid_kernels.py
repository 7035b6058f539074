"""The compiled pyramid kernel (mrviewer.preprocess.pyramid_kernels) against its numpy reference, bit for bit.

process_blocks' outputs (the levels, bmin, bmax, bmean, the packed binary histograms) must be the same arrays
with impl="numba" and impl="numpy", for every dtype the readers give, every block size, ranges where the fused
integer mapping applies and where numpy's bins are passed in, and through the two builders that call it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks.phantom import phantom_volume
from mrviewer.preprocess.blocking import block_outputs, build_pyramid, process_blocks
from mrviewer.preprocess.chunked import build_pyramid_chunked
from mrviewer.preprocess.kernels import KERNELS_ENV


def blocks_of(dtype, bs: int, n: int = 37, seed: int = 0) -> np.ndarray:
    """Blocks of ``dtype`` with the dtype's extremes in them (wide sums, both ends of the bins)."""
    rng = np.random.default_rng(seed)
    dt = np.dtype(dtype)
    if dt.kind == "f":
        b = rng.normal(0, 700, (n, bs, bs, bs)).cumsum(axis=3)
        b[0, 0, 0, 0], b[-1, -1, -1, -1] = -1e30 if dt.itemsize == 8 else -3e4, 3.3e4
        return b.astype(dt)
    info = np.iinfo(dt)
    b = rng.integers(info.min, info.max, (n, bs, bs, bs), endpoint=True, dtype=np.int64)
    b[1] = info.max                                              # a uniform block at the top of the range
    b[2, ::2] = info.min
    return b.astype(dt)


def outputs(blocks, vmin, vmax, impl):
    bs = blocks.shape[1]
    out = block_outputs(blocks.shape[0] + 3, blocks.dtype, bs)
    for a in (out["bmin"], out["bmax"], out["bmean"], out["hist"], *out["levels"].values()):
        a[...] = 0
    process_blocks(blocks, vmin, vmax, int(np.log2(bs)) + 1, out, start=2, impl=impl)
    return out


def assert_same(a, b):
    for name in ("bmin", "bmax", "bmean", "hist"):
        assert a[name].dtype == b[name].dtype and np.array_equal(a[name], b[name]), name
    assert a["levels"].keys() == b["levels"].keys()
    for level, x in a["levels"].items():
        y = b["levels"][level]
        assert x.dtype == y.dtype and np.array_equal(x, y), level


@pytest.mark.parametrize("dtype", ["int16", "uint16", "uint8", "int8", "int32", "uint32", "float32", "float64"])
@pytest.mark.parametrize("bs", [2, 8, 16, 32])
def test_process_blocks_bit_for_bit(dtype, bs):
    b = blocks_of(dtype, bs)
    vmin, vmax = float(b.min()), float(b.max())
    assert_same(outputs(b, vmin, vmax, "numpy"), outputs(b, vmin, vmax, "numba"))


@pytest.mark.parametrize("dtype", ["int16", "uint8", "float32"])
def test_empty_range_and_narrow_ranges(dtype):
    """vmax == vmin (numpy's bins passed in), and a range inside the data's dtype."""
    b = np.full((4, 16, 16, 16), 7, dtype)
    assert_same(outputs(b, 7.0, 7.0, "numpy"), outputs(b, 7.0, 7.0, "numba"))
    b = blocks_of(dtype, 16)
    b = np.clip(b, -1024, 3071).astype(dtype) if dtype != "uint8" else b
    vmin, vmax = float(b.min()), float(b.max())
    assert_same(outputs(b, vmin, vmax, "numpy"), outputs(b, vmin, vmax, "numba"))


def test_builders_give_the_same_pyramid(monkeypatch):
    """build_pyramid (threads over block rows) and build_pyramid_chunked (Dask's tasks) with either
    implementation: the same pyramid."""
    vol = phantom_volume(64)
    v = np.ascontiguousarray(vol.voxels[3:60, 5:62, 1:51])           # edge blocks everywhere
    got = {}
    for impl in ("numpy", "numba"):
        monkeypatch.setenv(KERNELS_ENV, impl)
        got[impl] = (build_pyramid(v, 16), build_pyramid_chunked(v, 16, stats=False, progress=False, chunk_blocks=3))
    for a in (*got["numpy"], got["numba"][1]):
        b = got["numba"][0]
        for name in ("bmin", "bmax", "bmean", "hist"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        for level in b.levels:
            assert np.array_equal(a.levels[level], b.levels[level]), level


def test_pyramid_kernel_is_cached_on_disk():
    import numba
    b = blocks_of("int16", 16, n=3)
    outputs(b, float(b.min()), float(b.max()), "numba")
    assert list(Path(numba.config.CACHE_DIR).rglob("pyramid_kernels._kernel-*.nbi"))
