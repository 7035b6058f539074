"""Flat blocking: block grid, padding, per-block pyramid, block statistics, binary histograms.

Every expectation here is computed independently with plain numpy (pad, cut into blocks,
average (2^l)^3 cells in float64 straight from level 0) and compared with mrviewer.preprocess.blocking.
"""
from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from mrviewer.preprocess.blocking import (N_BINS, block_grid, block_min_max, build_pyramid, check_block_size,
                               downsample_volume, gather_level0)
from mrviewer.transfer import bin_index


# --- independent reference helpers -----------------------------------------------------------
def padded(voxels: np.ndarray, bs: int) -> np.ndarray:
    """The volume padded up to whole blocks with its minimum."""
    shape = tuple(-(-n // bs) * bs for n in voxels.shape)
    out = np.full(shape, voxels.min(), dtype=voxels.dtype)
    out[:voxels.shape[0], :voxels.shape[1], :voxels.shape[2]] = voxels
    return out


def blocks_of(voxels: np.ndarray, bs: int) -> np.ndarray:
    """(n_blocks, bs, bs, bs) in block order b = (bz * nby + by) * nbx + bx, padded."""
    p = padded(voxels, bs)
    nbz, nby, nbx = (n // bs for n in p.shape)
    return p.reshape(nbz, bs, nby, bs, nbx, bs).transpose(0, 2, 4, 1, 3, 5).reshape(-1, bs, bs, bs)


def ref_level(blocks: np.ndarray, level: int, integer: bool) -> np.ndarray:
    """Level ``level`` of every block: mean of (2^l)^3 cells of level 0 in float64, rounded for ints."""
    f = 1 << level
    n, bs = blocks.shape[0], blocks.shape[1]
    s = bs // f
    m = blocks.astype(np.float64).reshape(n, s, f, s, f, s, f).mean(axis=(2, 4, 6))
    return np.rint(m) if integer else m


def ct_like(shape, seed=0) -> np.ndarray:
    """A small CT-like int16 volume: air -1000, a noisy soft-tissue ellipsoid, a bone shell, a lung."""
    rng = np.random.default_rng(seed)
    nz, ny, nx = shape
    z, y, x = np.meshgrid(*(np.linspace(-1, 1, n) for n in shape), indexing="ij")
    r = (z / 0.9) ** 2 + (y / 0.8) ** 2 + (x / 0.85) ** 2
    v = np.full(shape, -1000.0)
    v[r < 1] = 40
    v[(r < 1) & (r > 0.8)] = 900
    v[((x - 0.3) ** 2 + y ** 2 + z ** 2) < 0.08] = -850
    v += rng.normal(0, 15, shape)
    return np.clip(np.rint(v), -1024, 3071).astype(np.int16)


# --- grid and padding ----------------------------------------------------------------------------
@pytest.mark.parametrize("shape,bs,grid", [((37, 20, 45), 16, (3, 2, 3)), ((16, 32, 48), 16, (1, 2, 3)),
                                           ((9, 8, 17), 8, (2, 1, 3)), ((33, 64, 31), 32, (2, 2, 1))])
def test_block_grid(shape, bs, grid):
    assert block_grid(shape, bs) == grid
    pyr = build_pyramid(np.zeros(shape, np.int16), bs)
    assert pyr.grid == grid and pyr.n_blocks == int(np.prod(grid)) and pyr.shape == shape
    assert pyr.n_levels == int(np.log2(bs)) + 1
    for l in range(1, pyr.n_levels):
        assert pyr.levels[l].shape == (pyr.n_blocks,) + (bs >> l,) * 3
    assert pyr.bmin.shape == pyr.bmax.shape == pyr.bmean.shape == (pyr.n_blocks,)
    assert pyr.hist.shape == (pyr.n_blocks, N_BINS // 8) and pyr.hist.dtype == np.uint8


def test_padding_is_volume_minimum_not_zero():
    v = np.full((20, 18, 17), 100, np.int16)   # non-multiples of 16 on every axis
    v[0, 0, 0] = -1024                          # the minimum: air, invisible under any air-hiding TF
    pyr = build_pyramid(v, 16)
    assert pyr.pad_value == -1024.0
    assert pyr.value_range == (-1024.0, 100.0)
    # the far corner block (1, 1, 1) holds 4*2*1 real voxels of 100, the rest is padding
    b = (1 * 2 + 1) * 2 + 1
    blk = gather_level0(v, np.array([b]), 16, pyr.pad_value)[0]
    assert np.count_nonzero(blk == 100) == 4 * 2 * 1
    assert np.count_nonzero(blk == -1024) == 16 ** 3 - 8
    assert pyr.bmin[b] == -1024 and pyr.bmax[b] == 100
    # the 1^3 level and the mean include the padding, so they are near -1024, not near 0
    expect = (8 * 100 + (16 ** 3 - 8) * -1024) / 16 ** 3
    assert pyr.bmean[b] == pytest.approx(expect, rel=1e-6)
    assert pyr.levels[4][b].item() == np.rint(expect)
    # the padded voxels of an edge block's level 0 equal the minimum
    np.testing.assert_array_equal(gather_level0(v, np.arange(pyr.n_blocks), 16, pyr.pad_value),
                                  blocks_of(v, 16))


def test_float_volume_padding_and_levels():
    rng = np.random.default_rng(3)
    v = rng.normal(0.5, 2.0, (19, 23, 9)).astype(np.float32)
    pyr = build_pyramid(v, 8)
    assert pyr.pad_value == pytest.approx(float(v.min()))
    assert pyr.dtype == np.float32
    ref = blocks_of(v, 8)
    for l in range(1, pyr.n_levels):
        assert pyr.levels[l].dtype == np.float32
        np.testing.assert_allclose(pyr.levels[l], ref_level(ref, l, integer=False), rtol=0, atol=1e-5)
    np.testing.assert_array_equal(pyr.bmin, ref.reshape(len(ref), -1).min(axis=1))


# --- levels, stats, histograms against brute force ------------------------------------------------
@pytest.mark.parametrize("bs,shape", [(16, (37, 50, 45)), (8, (21, 30, 17)), (32, (40, 33, 70))])
def test_levels_stats_histograms_brute_force(bs, shape):
    v = ct_like(shape, seed=bs)
    pyr = build_pyramid(v, bs)
    ref = blocks_of(v, bs)
    flat = ref.reshape(len(ref), -1)
    assert pyr.n_blocks == len(ref)

    # every level equals an independent 2x2x2 (i.e. (2^l)^3) mean of the padded level-0 block
    for l in range(1, pyr.n_levels):
        assert pyr.levels[l].dtype == np.int16
        np.testing.assert_array_equal(pyr.levels[l], ref_level(ref, l, integer=True).astype(np.int16))
    assert pyr.levels[pyr.n_levels - 1].shape[1:] == (1, 1, 1)

    # min, max, mean
    np.testing.assert_array_equal(pyr.bmin, flat.min(axis=1))
    np.testing.assert_array_equal(pyr.bmax, flat.max(axis=1))
    assert pyr.bmean.dtype == np.float32
    np.testing.assert_allclose(pyr.bmean, flat.astype(np.float64).mean(axis=1), rtol=1e-6, atol=1e-3)

    # binary histogram bits against a per-block np.unique of bin_index
    vmin, vmax = float(v.min()), float(v.max())
    assert pyr.value_range == (vmin, vmax)
    bits = pyr.histogram_bits()
    assert bits.shape == (pyr.n_blocks, N_BINS) and bits.dtype == bool
    for b in range(pyr.n_blocks):
        expect = np.zeros(N_BINS, bool)
        expect[np.unique(bin_index(flat[b], vmin, vmax, N_BINS))] = True
        assert np.array_equal(bits[b], expect), f"block {b}"
    # bit order "big": bin 0 is the top bit of byte 0
    assert np.array_equal(pyr.hist, np.packbits(bits, axis=1))


@pytest.mark.parametrize("dtype", [np.int8, np.uint8, np.int16, np.uint16, np.int32, np.float32])
def test_histograms_and_levels_for_other_dtypes(dtype):
    """The fused <=16-bit integer histogram path and the bin_index fallback agree with brute force."""
    rng = np.random.default_rng(4)
    info = np.iinfo(dtype) if np.issubdtype(dtype, np.integer) else None
    lo, hi = (int(info.min), int(info.max)) if info is not None else (-5000, 5000)
    hi = min(hi, 2 ** 20)
    v = rng.integers(lo, hi, (20, 18, 11), endpoint=True).astype(dtype)
    v[:4, :4, :4] = v.flat[0]  # a constant corner block
    pyr = build_pyramid(v, 8)
    ref = blocks_of(v, 8)
    flat = ref.reshape(len(ref), -1)
    vmin, vmax = float(v.min()), float(v.max())
    bits = pyr.histogram_bits()
    for b in range(pyr.n_blocks):
        expect = np.zeros(N_BINS, bool)
        expect[np.unique(bin_index(flat[b], vmin, vmax, N_BINS))] = True
        assert np.array_equal(bits[b], expect), f"block {b}"
    integer = info is not None
    for l in range(1, pyr.n_levels):
        if integer:
            np.testing.assert_array_equal(pyr.levels[l], ref_level(ref, l, True).astype(dtype))
        else:
            np.testing.assert_allclose(pyr.levels[l], ref_level(ref, l, False), rtol=1e-6, atol=1e-3)


def test_histogram_bin_edges_and_constant_volume():
    v = np.array([0, 1023, 1024, 4095], np.int16).repeat(1024).reshape(16, 16, 16)
    pyr = build_pyramid(v, 16)  # range 0..4095 -> bins of width 4: 1023 in bin 255, 1024 in 256
    assert set(np.flatnonzero(pyr.histogram_bits()[0])) == {0, 255, 256, 1023}
    c = np.full((10, 10, 10), 7, np.int16)
    pyr = build_pyramid(c, 8)  # vmax == vmin: everything in bin 0; padding = 7 as well
    assert pyr.histogram_bits()[:, 0].all() and not pyr.histogram_bits()[:, 1:].any()
    assert (pyr.bmean == 7).all() and all((pyr.levels[l] == 7).all() for l in pyr.levels)


def test_rounding_of_integer_means_is_half_to_even():
    v = np.zeros((2, 2, 2), np.int16)
    v[0, 0, :] = [1, 1]
    v[0, 1, :] = [1, 1]             # sum 4 over 8 voxels -> 0.5 -> 0 (half to even, like np.rint)
    w = v.copy()
    w[1, 1, :] = [2, 2]             # sum 8 -> 1.0
    u = np.full((2, 2, 2), 3, np.int16)
    u[0, 0, 0] = 7                  # sum 28 -> 3.5 -> 4
    for arr, expect in ((v, 0), (w, 1), (u, 4)):
        pyr = build_pyramid(arr, 2)
        assert pyr.levels[1].ravel().tolist() == [expect]


# --- block size ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [0, 1, 3, 6, 12, 24, 512, -16])
def test_invalid_block_size_rejected(bad):
    with pytest.raises(ValueError, match="power of two"):
        check_block_size(bad)
    with pytest.raises(ValueError):
        build_pyramid(np.zeros((8, 8, 8), np.int16), bad)


@pytest.mark.parametrize("bs", [2, 4, 8, 16, 32, 64])
def test_valid_block_sizes(bs):
    assert check_block_size(bs) == bs
    pyr = build_pyramid(ct_like((20, 12, 24)), bs)
    assert pyr.block_size == bs and pyr.level_edge(pyr.n_levels - 1) == 1


def test_rejects_non_3d():
    with pytest.raises(ValueError, match="3-D"):
        build_pyramid(np.zeros((16, 16), np.int16))


# --- memory, threads, consistency --------------------------------------------------------------------
def test_build_pyramid_makes_no_float64_copy_of_the_volume():
    v = ct_like((128, 128, 128), seed=5)
    build_pyramid(v[:16, :16, :16], 16, workers=2)  # warm up imports / thread pool code paths
    tracemalloc.start()
    try:
        build_pyramid(v, 16, workers=2)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # Measured (numpy 2.4, 2-core x86-64): peak 1.17-1.36x the volume's 4 MiB with 2 workers
    # (0.75x with workers=1): two block-row slabs in flight plus the outputs (~0.16x). A float64
    # copy alone would be 4x, an int32 copy 2x on top of the outputs. Bound: 2.0x.
    assert peak < 2.0 * v.nbytes, f"peak traced memory {peak / v.nbytes:.2f}x the volume"


def test_workers_give_identical_results():
    v = ct_like((70, 40, 36), seed=9)  # 5 block rows
    a = build_pyramid(v, 16, workers=1)
    b = build_pyramid(v, 16, workers=2)
    calls = []
    c = build_pyramid(v, 16, workers=2, progress=calls.append)
    assert sum(calls) == a.grid[0]
    for p in (b, c):
        for name in ("bmin", "bmax", "bmean", "hist"):
            np.testing.assert_array_equal(getattr(a, name), getattr(p, name))
        assert a.levels.keys() == p.levels.keys()
        for l in a.levels:
            np.testing.assert_array_equal(a.levels[l], p.levels[l])
        assert (a.grid, a.shape, a.pad_value, a.value_range) == (p.grid, p.shape, p.pad_value, p.value_range)


def assemble(level_blocks: np.ndarray, grid) -> np.ndarray:
    """(n_blocks, s, s, s) -> the volume [z, y, x] of those blocks side by side."""
    nbz, nby, nbx = grid
    s = level_blocks.shape[1]
    return level_blocks.reshape(nbz, nby, nbx, s, s, s).transpose(0, 3, 1, 4, 2, 5).reshape(nbz * s, nby * s, nbx * s)


@pytest.mark.parametrize("bs", [8, 16])
def test_downsample_volume_matches_pyramid_levels(bs):
    v = ct_like((37, 29, 50), seed=11)
    pyr = build_pyramid(v, bs)
    np.testing.assert_array_equal(downsample_volume(v, 0, bs), padded(v, bs))
    for l in range(1, pyr.n_levels):
        d = downsample_volume(v, l, bs)
        assert d.dtype == v.dtype
        np.testing.assert_array_equal(d, assemble(pyr.levels[l], pyr.grid))


def test_block_min_max_matches_pyramid():
    v = ct_like((40, 20, 33), seed=2)
    pyr = build_pyramid(v, 16)
    bmin, bmax, bmean = block_min_max(v, 16)
    np.testing.assert_array_equal(bmin, pyr.bmin)
    np.testing.assert_array_equal(bmax, pyr.bmax)
    np.testing.assert_allclose(bmean, pyr.bmean, rtol=1e-6, atol=1e-3)
