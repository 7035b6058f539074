"""Window/level and the volume's default window, on in-memory and lazily read voxels."""
from __future__ import annotations

import numpy as np
import pytest

from mrviewer.windowing import SAMPLE_VOXELS, Window, sample_voxels, default_window, foreground_percentiles, \
    foreground_threshold
from mrviewer.volume import Volume


class CountingStore:
    """A [z, y, x] array-like with chunks that counts the voxels read (a stand-in for a zarr.Array)."""

    def __init__(self, data, chunks):
        self.data, self.chunks = data, chunks
        self.shape, self.dtype = data.shape, data.dtype
        self.read = 0

    def __getitem__(self, sel):
        out = np.asarray(self.data[sel])
        self.read += out.size
        return out


def _two_class(shape, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.normal(20, 5, shape)
    z, y, x = np.indices(shape)
    c = (np.array(shape) - 1) / 2
    inside = ((z - c[0]) / c[0]) ** 2 + ((y - c[1]) / c[1]) ** 2 + ((x - c[2]) / c[2]) ** 2 < 0.5
    v[inside] = rng.normal(200, 20, int(inside.sum()))
    return np.clip(v, 0, 400).astype(np.int16)


def test_window_maps_as_dicom_voi():
    w = Window(40, 400)
    assert (w.lo, w.hi) == (-160, 240)
    assert np.allclose(w.apply([-1000, -160, 40, 240, 3000]), [0, 0, 0.5, 1, 1])
    assert Window.from_range(-160, 240) == w
    assert w.shifted(10, 2.0) == Window(50, 800)
    with pytest.raises(ValueError):
        Window(0, 0)


def test_lazy_sample_reads_part_of_a_large_store_and_agrees():
    """A chunked store larger than the sample is read only in part (whole chunks on a sub-lattice),
    and its threshold and percentiles agree with the in-memory ones to a bin or two."""
    data = _two_class((192, 200, 208))
    store = CountingStore(data, (32, 32, 32))
    s = sample_voxels(store)
    assert SAMPLE_VOXELS // 4 <= s.size <= 2 * SAMPLE_VOXELS
    assert store.read < 0.6 * data.size, store.read / data.size
    # Otsu's threshold lies anywhere in the empty gap between the classes (a flat optimum), so the
    # two thresholds are compared by the foreground they cut: the same voxels above both.
    t_mem, t_lazy = foreground_threshold(data), foreground_threshold(store)
    assert (data > t_mem).mean() == pytest.approx((data > t_lazy).mean(), abs=1e-4), (t_mem, t_lazy)
    p_mem, p_lazy = foreground_percentiles(data), foreground_percentiles(store)
    assert np.allclose(p_mem, p_lazy, atol=4.0), (p_mem, p_lazy)


def test_memmap_sample_and_default_window(tmp_path):
    data = _two_class((40, 48, 56), seed=1)
    np.save(tmp_path / "v.npy", data)
    mm = np.load(tmp_path / "v.npy", mmap_mode="r")
    vol = Volume(mm, (1.0, 1.0, 1.0))
    assert not vol.in_memory
    w_lazy, w_mem = default_window(vol), default_window(Volume(data, (1.0, 1.0, 1.0)))
    assert abs(w_lazy.level - w_mem.level) < 5 and abs(w_lazy.width - w_mem.width) < 10
    assert w_lazy.lo > 100                                   # the window is the foreground's, not the background
