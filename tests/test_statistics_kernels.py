"""The compiled LOD statistics (mrviewer.preprocess.lod.statistics_kernels, issue 23 point 2) against the numpy
reference: every array of DistortionStats and of the per-block rows equal bit for bit (they are exact counts),
on int16 CT-like, uint8, float32 and other volumes, odd shapes (padded edge blocks), block sizes 8 and 16,
both reconstructions, the chunked (Dask) path; the switch between them; the numba cache folder.

The first run on a machine compiles the kernels (about 10 s on the 2-core VM, once: numba's cache keeps them
under the mrviewer cache folder, and a later run loads them in a fraction of a second)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks.phantom import phantom_volume
from mrviewer.preprocess.blocking import build_pyramid, gather_level0
from mrviewer.preprocess.chunked import build_pyramid_chunked
from mrviewer.preprocess.kernels import KERNELS_ENV, kernel_impl, numba_available
from mrviewer.preprocess.lod.statistics import (block_stats_rows, default_value_range, distortion_stats,
                                                kernel_bin_params, reconstruct_level, upsample_matrix, value_bins)



def test_numba_imports():
    """numba is a dependency (pyproject.toml): the kernels below must run, never skip."""
    assert numba_available()

REPO = Path(__file__).resolve().parents[1]


def ct_like(shape=(40, 36, 50), seed=0) -> np.ndarray:
    """int16 CT-like, not a multiple of 16: air (a third, below the window too), soft tissue, a bone ball."""
    rng = np.random.default_rng(seed)
    v = rng.normal(40, 60, shape)
    v[:, :, : shape[2] // 3] = rng.normal(-1010, 25, (shape[0], shape[1], shape[2] // 3))
    v[:4] = -3024                                                 # outside the field of view: below the CT window
    z, y, x = np.ogrid[:shape[0], :shape[1], :shape[2]]
    ball = (z - 25) ** 2 + (y - 20) ** 2 + (x - 32) ** 2 < 12 ** 2
    v[ball] = rng.normal(700, 250, int(ball.sum()))
    return np.clip(np.rint(v), -3024, 3071).astype(np.int16)


def smooth_uint8(shape=(33, 29, 45), seed=1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = rng.normal(0, 1, shape).cumsum(axis=0).cumsum(axis=2)
    v = (v - v.min()) / (v.max() - v.min()) * 250 + rng.normal(0, 2, shape)
    return np.clip(np.rint(v), 0, 255).astype(np.uint8)


def float_field(shape=(20, 33, 18), seed=3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.normal(0, 1, shape).cumsum(axis=2) * 100).astype(np.float32)


VOLUMES = {"int16": ct_like, "uint8": smooth_uint8, "float32": float_field}


def assert_same_stats(a, b):
    """Every array (value, dtype, shape) and every scalar field of two DistortionStats equal."""
    for name, x in a.arrays().items():
        y = b.arrays()[name]
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
    for f in ("n_bins", "value_range", "data_range", "integer", "reconstruction", "block_size", "n_blocks",
              "n_levels", "cell_level"):
        assert getattr(a, f) == getattr(b, f), f


def both(v, pyr, *args, **kw):
    ref = distortion_stats(v, pyr, *args, impl="numpy", **kw)
    got = distortion_stats(v, pyr, *args, impl="numba", **kw)
    assert_same_stats(ref, got)
    return ref


# --- bit for bit -------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", sorted(VOLUMES))
@pytest.mark.parametrize("block_size", [8, 16])
@pytest.mark.parametrize("rec", ["trilinear", "nearest"])
def test_distortion_stats_bit_for_bit(kind, block_size, rec):
    v = VOLUMES[kind]()
    pyr = build_pyramid(v, block_size)
    ref = both(v, pyr, 256, rec)
    assert ref.nnz > 1000 and ref.count.sum() > 0                 # a real test: many off-diagonal pairs
    both(v, pyr, 37, rec, workers=2)                              # K not a power of two, two threads


def test_ct_window_and_bins():
    """The CT window (values below it in bin 0: uniform blocks, no pairs), 64 bins, the default volume range."""
    v = ct_like()
    v[:16] = -3024                                                # the first row of blocks below the window
    pyr = build_pyramid(v, 16)
    ref = both(v, pyr, 256, "trilinear", value_range=default_value_range(pyr, "CT"))
    first_row = pyr.grid[1] * pyr.grid[2] * pyr.n_levels
    assert ref.indptr[first_row] == 0 and ref.nnz > 1000
    both(v, pyr, 64, "trilinear")


def test_other_dtypes_and_ranges():
    """int32 (the exact integer division), float64, an integer volume with a fractional bin range (the float
    formula), a constant volume (one bin), a non-contiguous view, big-endian int16."""
    base = ct_like((24, 20, 30), seed=5)
    cases = [base.astype(np.int32) * 1000, base.astype(np.float64) / 7.0, np.full((18, 17, 20), 7, np.uint8),
             np.swapaxes(base, 0, 2), base.astype(">i2")]
    for v in cases:
        pyr = build_pyramid(np.ascontiguousarray(v), 8)
        both(v, pyr, 256, "trilinear")
    pyr = build_pyramid(base, 8)
    both(base, pyr, 100, "trilinear", value_range=(-500.5, 1200.25))


def test_block_rows_bit_for_bit():
    """block_stats_rows (the chunked path's piece): the six arrays and their dtypes, for all the blocks and for
    a subset of them (edge blocks included)."""
    v = ct_like()
    for bs in (8, 16):
        pyr = build_pyramid(v, bs)
        for ids in (np.arange(pyr.n_blocks), np.arange(pyr.n_blocks)[::3]):
            v0 = gather_level0(v, ids, bs, pyr.pad_value).reshape(ids.size, -1)
            levels = {level: pyr.levels[level][ids] for level in range(1, pyr.n_levels)}
            for rec in ("trilinear", "nearest"):
                args = (v0, levels, ids, v.shape, bs, -1024.0, 3071.0, 256, rec)
                ref = block_stats_rows(*args, impl="numpy")
                got = block_stats_rows(*args, impl="numba")
                for x, y in zip(ref, got):
                    assert x.dtype == y.dtype and np.array_equal(x, y)


@pytest.mark.parametrize("block_size, chunk_blocks", [(16, 3), (8, 5)])
def test_chunked_path_same_with_both(monkeypatch, block_size, chunk_blocks):
    """build_pyramid_chunked (Dask's threads calling block_stats_rows per chunk) gives the same statistics with
    either implementation, and the same as the in-memory build."""
    vol = phantom_volume(64)
    vol.voxels = np.ascontiguousarray(vol.voxels[3:60, 5:62, 1:51])       # edge blocks and chunks everywhere
    got = {}
    for impl in ("numpy", "numba"):
        monkeypatch.setenv(KERNELS_ENV, impl)
        got[impl] = build_pyramid_chunked(vol.voxels, block_size, modality=vol.modality, progress=False,
                                          chunk_blocks=chunk_blocks).distortion_stats
    assert_same_stats(got["numpy"], got["numba"])
    pyr = build_pyramid(vol.voxels, block_size)
    mem = distortion_stats(vol.voxels, pyr, 256, "trilinear", value_range=default_value_range(pyr, vol.modality),
                           impl="numba")
    assert_same_stats(mem, got["numba"])


@pytest.mark.slow
def test_prange_driver_bit_for_bit():
    """The kernels' parallel=True drivers (the benchmark's comparison; compiled separately, ~10 s once)."""
    for kind in ("int16", "float32"):
        v = VOLUMES[kind]()
        pyr = build_pyramid(v, 16)
        ref = distortion_stats(v, pyr, 256, "trilinear", impl="numpy")
        assert_same_stats(ref, distortion_stats(v, pyr, 256, "trilinear", impl="numba-prange", workers=2))


# --- the kernels' pieces -----------------------------------------------------------------------------
def test_bins_are_value_bins():
    """The binning kernel gives value_bins exactly: the table (<= 16-bit integers), the integer division,
    the float formula (ranges cut inside the data, fractional ones), an empty range."""
    from mrviewer.preprocess.lod.statistics_kernels import bin_values
    rng = np.random.default_rng(2)
    cases = [(np.arange(-32768, 32768).astype(np.int16), -1024.0, 3071.0, 256),
             (np.arange(256).astype(np.uint8), 3.0, 250.0, 37),
             (rng.integers(-2 ** 31, 2 ** 31 - 1, 5000).astype(np.int32), -1e6, 3e6, 256),
             (rng.integers(-2000, 4000, 5000).astype(np.int16), -500.5, 1200.25, 100),
             (rng.normal(0, 1e3, 5000).astype(np.float32), -900.0, 1500.0, 256),
             (rng.normal(0, 1e3, 5000), -900.0, 1500.0, 256),
             (rng.normal(0, 1e3, 5000).astype(np.float32), 5.0, 5.0, 256)]
    for values, lo, hi, k in cases:
        got = bin_values(values, kernel_bin_params(values.dtype, lo, hi, k))
        assert got.dtype == np.uint8 and np.array_equal(got, value_bins(values, lo, hi, k)), values.dtype


def test_reconstruction_is_the_interpolation():
    """The reference's trilinear reconstruction (separable float32 two-tap passes, the kernels' definition) is
    the matrix form of upsample_matrix up to float32 rounding."""
    rng = np.random.default_rng(4)
    for bs, level in ((16, 1), (16, 2), (16, 3), (8, 2), (32, 4)):
        s = bs >> level
        a = rng.normal(0, 500, (3, s, s, s)).astype(np.float32)
        w = upsample_matrix(bs, level)
        exact = np.einsum("zk,yj,xi,nkji->nzyx", w, w, w, a.astype(np.float64))
        got = reconstruct_level(a, bs, level, "trilinear")
        assert got.dtype == np.float32 and np.allclose(got, exact, rtol=0, atol=1e-3)


# --- the switch and the cache ------------------------------------------------------------------------
def test_kernel_switch(monkeypatch):
    monkeypatch.delenv(KERNELS_ENV, raising=False)
    assert kernel_impl() == "numba"                               # the default where numba imports
    monkeypatch.setenv(KERNELS_ENV, "numpy")
    assert kernel_impl() == "numpy" and kernel_impl("numba") == "numba"
    v = smooth_uint8()
    pyr = build_pyramid(v, 16)
    monkeypatch.setenv(KERNELS_ENV, "cuda")
    with pytest.raises(ValueError, match="kernels must be one of"):
        kernel_impl()
    with pytest.raises(ValueError, match="kernels must be one of"):
        build_pyramid(v, 16)                                      # the pyramid's kernel asks the same switch
    with pytest.raises(ValueError):
        distortion_stats(v, pyr, impl="fortran")


def _child(code: str, **env) -> str:
    e = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    e.update(env, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-c", code], env=e, cwd=REPO, check=True, capture_output=True,
                          text=True).stdout.strip()


def test_numba_cache_folder_defaults_under_the_mrviewer_cache(tmp_path):
    """NUMBA_CACHE_DIR defaults to <mrviewer cache>/numba (site-packages may be read-only); a value set is kept,
    also when numba was imported first."""
    code = ("import os, numba; from mrviewer.preprocess.lod import statistics_kernels; "
            "print(os.environ['NUMBA_CACHE_DIR'], numba.config.CACHE_DIR)")
    out = _child(code, MRVIEWER_CACHE=str(tmp_path / "c")).split()
    assert out == [str(tmp_path / "c" / "numba")] * 2
    out = _child(code, MRVIEWER_CACHE=str(tmp_path / "c"), NUMBA_CACHE_DIR=str(tmp_path / "mine")).split()
    assert out == [str(tmp_path / "mine")] * 2
    code = "import numba; from mrviewer.preprocess.lod import statistics_kernels; print(numba.config.CACHE_DIR)"
    assert _child(code, MRVIEWER_CACHE=str(tmp_path / "d")) == str(tmp_path / "d" / "numba")


def test_kernels_are_cached_on_disk():
    """After a call, the kernels' machine code is in numba's cache folder: a second process loads it."""
    import numba
    v = smooth_uint8()
    distortion_stats(v, build_pyramid(v, 16), impl="numba", workers=1)
    index = list(Path(numba.config.CACHE_DIR).rglob("statistics_kernels._run_serial-*.nbi"))
    assert index and list(index[0].parent.glob("statistics_kernels._run_serial-*.nbc"))
