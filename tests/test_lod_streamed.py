"""The LOD and the packing read a pyramid whose big arrays live on disk (issue 16, points 3-4).

A pyramid with statistics is built in memory; copies of it keep the big arrays (the levels, the
binary histograms, the statistics' CSR entries) as zarr arrays with small chunks, or behind
:class:`SliceOnly`, which allows nothing but first-axis slices and records the elements of every
read. Everything the LOD and the packing compute from them -- the distortion table, the cells'
extinction, the view weights, the thesis significance, the levels of every strategy, the packed
atlas and an incremental re-pack -- must equal the in-memory pyramid's bit for bit, and with the
read bound lowered to :data:`BOUND` no read may exceed it (several reads per array prove the
chunking ran).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import zarr

from mrviewer.camera import Camera, model_matrix
from mrviewer.preprocess import row_reads
from mrviewer.preprocess.lod.distortion import bin_means, distortion_table, exact_distortion
from mrviewer.preprocess.lod.extremum import level_extrema
from mrviewer.preprocess.lod.statistics import bin_average, cell_mean
from mrviewer.preprocess.request import PreprocessRequest
from mrviewer.preprocess.lod.strategy import View, select_levels
from mrviewer.preprocess.lod.thesis import block_significance
from mrviewer.preprocess.lod.visibility import (block_extinction, block_weights, cell_extinction, extinction_of,
                                                floor_weights)
from mrviewer.preprocess.packing import CHUNK_BLOCKS, pack, repack
from mrviewer.preprocess.pipeline import load_or_build_pyramid
from mrviewer.preprocess.row_reads import csr_row_ranges, csr_row_sums, row_ranges, take_rows
from mrviewer.transfer import TransferFunction, load_preset
from mrviewer.volume import Volume

#: The read bound of these tests (elements): below every big array of the fixture's pyramid (the
#: level-1 array has 100 x 512 samples, the histograms 100 x 128 bytes), above its largest row.
BOUND = 4096

BIG_STATS = ("pair", "count", "cell_bin", "cell_count")


class SliceOnly:
    """A read-only array "on disk": ``a[i:j]`` (first axis, step 1) only; logs each read's elements.

    Fancy indexing, other keys and conversion of the whole (``np.asarray``) raise, so a consumer
    that reads any other way fails the test.
    """

    def __init__(self, a: np.ndarray, log: list):
        self._a, self.log = a, log
        self.shape, self.dtype, self.ndim, self.size, self.nbytes = a.shape, a.dtype, a.ndim, a.size, a.nbytes

    def __getitem__(self, key):
        if isinstance(key, tuple) and len(key) == 1:
            key = key[0]
        if not (isinstance(key, slice) and key.step in (None, 1)):
            raise AssertionError(f"not a first-axis slice: {key!r}")
        out = self._a[key].copy()
        self.log.append(out.size)
        return out

    def __array__(self, *args, **kwargs):
        raise AssertionError(f"the whole array {self.shape} was read")

    def __len__(self):
        raise AssertionError("len() of an on-disk array")


def ct_volume() -> Volume:
    """int16 CT-like, 60 x 70 x 76 (not a multiple of 16: 4 x 5 x 5 = 100 blocks, edge padding),
    anisotropic: air third, soft tissue, a bone ball, noise."""
    rng = np.random.default_rng(3)
    shape = (60, 70, 76)
    v = rng.normal(40, 60, shape)
    v[:, :, :25] = rng.normal(-1000, 20, (60, 70, 25))
    z, y, x = np.ogrid[:60, :70, :76]
    ball = (z - 30) ** 2 + (y - 35) ** 2 + (x - 48) ** 2 < 16 ** 2
    v[ball] = rng.normal(700, 250, int(ball.sum()))
    return Volume(np.clip(np.rint(v), -1024, 3071).astype(np.int16), (0.8, 0.8, 1.5), np.eye(4), "CT", "HU", "ct")


def on_disk(pyr, wrap):
    """A copy of ``pyr`` whose big arrays are ``wrap(name, array)``; the rest stays numpy."""
    st = pyr.distortion_stats
    return replace(pyr, levels={lv: wrap(f"level{lv}", a) for lv, a in pyr.levels.items()},
                   hist=wrap("hist", pyr.hist),
                   distortion_stats=replace(st, **{n: wrap(n, getattr(st, n)) for n in BIG_STATS}))


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    vol = ct_volume()
    pyr, _, _ = load_or_build_pyramid(vol, 16, use_cache=False, progress=False)
    st = pyr.distortion_stats
    assert max(np.diff(st.indptr).max(), np.diff(st.cell_indptr).max(), 512) < BOUND < st.nnz
    logs: dict[str, list] = {}

    def slice_only(name, a):
        return SliceOnly(a, logs.setdefault(name, []))

    root = tmp_path_factory.mktemp("store")

    def as_zarr(name, a):
        chunks = (7,) + a.shape[1:] if a.ndim > 1 else (999,)        # small, unaligned chunks
        z = zarr.open_array(root / name, mode="w", shape=a.shape, chunks=chunks, dtype=a.dtype)
        z[...] = a
        return z

    return vol, pyr, {"slice-only": on_disk(pyr, slice_only), "zarr": on_disk(pyr, as_zarr)}, logs


@pytest.fixture
def bounded(monkeypatch, case):
    """The read bound lowered to BOUND, the read logs cleared."""
    monkeypatch.setattr(row_reads, "MAX_READ_ENTRIES", BOUND)
    for log in case[3].values():
        log.clear()
    return case[3]


def check_reads(logs, names):
    """Each of these arrays was read, and no read of it took more than BOUND elements."""
    for name in names:
        log = logs[name]
        assert log, f"{name} was not read"
        assert max(log) <= BOUND, (name, max(log))


def tfs():
    return [load_preset("bone"), load_preset("skin"),
            TransferFunction("ramp", color=[[-1024, 1.0, 0.5, 0.2], [900, 1.0, 1.0, 0.9], [3071, 1, 1, 1]],
                             opacity=[[-1024, 0.0], [100, 0.0], [900, 0.8], [3071, 0.8]])]


def whole_table(stats, tf):
    """The distortion table as before this change: one gather and one reduceat over every entry."""
    qbar = bin_means(stats, tf)
    M = ((qbar[:, None, :] - qbar[None, :, :]) ** 2).sum(axis=-1).ravel()
    out = np.zeros(stats.n_blocks * stats.n_levels)
    w = M[stats.pair]
    w *= stats.count
    ip = stats.indptr
    nonempty = np.flatnonzero(ip[1:] > ip[:-1])
    out[nonempty] = np.add.reduceat(w, ip[nonempty])
    D = out.reshape(stats.n_blocks, stats.n_levels)
    D[~np.asarray(tf.visible(stats.bmin, stats.bmax), dtype=bool)] = 0.0
    return D


def whole_cell_mean(stats, values):
    """cell_mean as before this change (one reduceat over every entry)."""
    w = np.asarray(values, dtype=np.float64)[stats.cell_bin] * stats.cell_count
    ip = stats.cell_indptr
    out = np.zeros(ip.size - 1)
    rows = np.flatnonzero(ip[1:] > ip[:-1])
    out[rows] = np.add.reduceat(w, ip[rows])
    out /= float(1 << (3 * stats.cell_level))
    return out.reshape(stats.n_blocks, *(3 * (stats.cell_edge,)))


# --- the helpers -----------------------------------------------------------------------------------
def test_csr_row_ranges_bound_the_entries_and_cover_every_row():
    rng = np.random.default_rng(0)
    nnz_per_row = rng.integers(0, 40, 500)
    nnz_per_row[[0, 77, 499]] = 0
    nnz_per_row[123] = 250                                  # one row over the bound: a range of its own
    ip = np.concatenate([[0], np.cumsum(nnz_per_row)])
    ranges = csr_row_ranges(ip, 100)
    assert ranges[0][0] == 0 and ranges[-1][1] == 500
    assert all(a[1] == b[0] for a, b in zip(ranges, ranges[1:]))
    sizes = np.array([ip[r1] - ip[r0] for r0, r1 in ranges])
    assert (sizes <= 100).sum() == len(ranges) - 1 and (123, 124) in ranges
    w = rng.random(ip[-1])
    for bound in (1, 7, 100, 10 ** 9):
        got = csr_row_sums(ip, lambda e0, e1: w[e0:e1], bound)
        ref = np.zeros(500)
        ne = np.flatnonzero(nnz_per_row)
        ref[ne] = np.add.reduceat(w, ip[ne])
        assert np.array_equal(got, ref), bound
    assert np.array_equal(csr_row_sums(np.zeros(6, np.int64), lambda e0, e1: w[e0:e1], 3), np.zeros(5))
    assert row_ranges(10, 4, 9) == [(0, 2), (2, 4), (4, 6), (6, 8), (8, 10)]
    assert row_ranges(3, 50, 9) == [(0, 1), (1, 2), (2, 3)]


@pytest.mark.parametrize("kind", ["slice-only", "zarr", "numpy"])
def test_take_rows_is_fancy_indexing_in_bounded_reads(tmp_path, kind):
    a = np.arange(300 * 8).reshape(300, 2, 4).astype(np.int16)
    log = []
    if kind == "slice-only":
        src = SliceOnly(a, log)
    elif kind == "zarr":
        src = zarr.open_array(tmp_path / "a", mode="w", shape=a.shape, chunks=(13, 2, 4), dtype=a.dtype)
        src[...] = a
    else:
        src = a
    rng = np.random.default_rng(1)
    for ids in (np.array([], np.int64), np.array([5]), np.sort(rng.choice(300, 40, replace=False)),
                rng.integers(0, 300, 60), np.arange(300), np.array([299, 0, 150, 150])):
        log.clear()
        got = take_rows(src, ids, 80)                       # 10 rows of 8 elements per read
        assert got.dtype == a.dtype and np.array_equal(got, a[ids]), ids
        assert all(n <= 80 for n in log)
    if kind == "slice-only":
        take_rows(src, np.arange(300), 80)
        assert len(log) >= 30


# --- the LOD and the packing on the on-disk pyramid --------------------------------------------------
@pytest.mark.parametrize("kind", ["slice-only", "zarr"])
def test_distortion_table_and_cell_extinction_are_identical(case, bounded, kind):
    vol, pyr, disk, _ = case
    st, sd = pyr.distortion_stats, disk[kind].distortion_stats
    length = 8 * 0.8
    for tf in tfs():
        D = whole_table(st, tf)
        assert np.array_equal(distortion_table(st, tf), D)                  # numpy, bounded ranges
        assert np.array_equal(distortion_table(st, tf, max_entries=10 ** 9), D)   # numpy, one range
        assert np.array_equal(distortion_table(sd, tf), D)
        t = bin_average(st, lambda x: np.exp(-extinction_of(tf, x) * length)[:, None])[:, 0]
        assert np.array_equal(cell_mean(sd, t), whole_cell_mean(st, t))
        assert np.array_equal(cell_extinction(sd, tf, length), cell_extinction(st, tf, length))
    if kind == "slice-only":
        check_reads(bounded, BIG_STATS)
        assert len(bounded["pair"]) > 3 * len(tfs())                        # chunked, not one read


@pytest.mark.parametrize("kind", ["slice-only", "zarr"])
def test_significance_extinction_weights_and_extrema_are_identical(case, bounded, kind):
    vol, pyr, disk, _ = case
    pd = disk[kind]
    model = model_matrix(vol.shape_xyz, vol.affine)
    for tf in tfs():
        assert np.array_equal(block_significance(pd, tf), block_significance(pyr, tf))
        for level in (1, 2, 3):
            assert np.array_equal(block_extinction(pd, tf, level), block_extinction(pyr, tf, level))
        ext = cell_extinction(pd.distortion_stats, tf, 8 * 0.8)               # from the on-disk cells
        cam = Camera(azimuth=40, elevation=15)
        assert np.array_equal(block_weights(pd, tf, cam, model, (96, 80), rays=48),
                              block_weights(pyr, tf, cam, model, (96, 80), rays=48))
        assert np.array_equal(floor_weights(pd, tf, model), floor_weights(pyr, tf, model))     # block_extinction
        assert np.array_equal(block_weights(pd, tf, cam, model, (96, 80), rays=48, extinction=ext),
                              block_weights(pyr, tf, cam, model, (96, 80), rays=48, extinction=ext))
    for kind_ in ("max", "min"):
        assert np.array_equal(level_extrema(pd, kind_), level_extrema(pyr, kind_))
    assert np.array_equal(exact_distortion(vol.voxels, pd, tfs()[2], "trilinear"),
                          exact_distortion(vol.voxels, pyr, tfs()[2], "trilinear"))
    if kind == "slice-only":
        check_reads(bounded, ["hist", "level1", "level2", "level3"])
        assert len(bounded["hist"]) > 1 and len(bounded["level1"]) > 1


@pytest.mark.parametrize("kind", ["slice-only", "zarr"])
def test_levels_atlas_and_incremental_repack_are_identical(case, bounded, kind):
    vol, pyr, disk, _ = case
    pd = disk[kind]
    view = View(Camera(azimuth=200, elevation=-10), model_matrix(vol.shape_xyz, vol.affine), (128, 96))
    budget = 30 * 16 ** 3 * 2 / 2 ** 20                     # 30 full blocks of the ~70 visible
    bone, skin = load_preset("bone"), load_preset("skin")
    repacked = 0
    for strategy in ("thesis", "tf", "view"):
        memo_n, memo_d = {}, {}
        sel = {}
        for name, p, memo in (("numpy", pyr, memo_n), ("disk", pd, memo_d)):
            lv1, rep1 = select_levels(p, skin, budget, PreprocessRequest(strategy=strategy, view=view), memo=memo)
            lv2, rep2 = select_levels(p, bone, budget, PreprocessRequest(strategy=strategy, view=view), memo=memo)
            chunk = 7 if name == "disk" else CHUNK_BLOCKS   # the on-disk copy also in small gathers
            a1 = pack(vol.voxels, p, lv1, rep1, chunk_blocks=chunk)
            prev = replace(a1, data=a1.data.copy())
            sel[name] = (lv1, rep1, lv2, rep2, a1, repack(prev, vol.voxels, p, lv2, rep2, chunk_blocks=chunk))
        (l1, r1, l2, r2, a1, res), (m1, s1, m2, s2, b1, res_d) = sel["numpy"], sel["disk"]
        assert np.array_equal(l1, m1) and np.array_equal(l2, m2) and r1 == s1 and r2 == s2, strategy
        assert len(np.unique(l1)) > 2, (strategy, np.unique(l1))              # a real mix of levels
        assert np.array_equal(a1.data, b1.data) and np.array_equal(a1.index, b1.index)
        assert np.array_equal(a1.means, b1.means) and np.array_equal(a1.levels, b1.levels)
        assert (res is None) == (res_d is None), strategy
        if res is not None:
            repacked += 1
            (a2, w2), (b2, v2) = res, res_d
            assert w2.size > 0 and np.array_equal(w2, v2)
            assert np.array_equal(a2.data, b2.data) and np.array_equal(a2.index, b2.index)
    assert repacked >= 2, "the incremental re-pack must run for most strategies"
    if kind == "slice-only":
        check_reads(bounded, ["hist", "level1", "level2", "pair", "cell_bin"])
