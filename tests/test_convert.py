"""``mrviewer convert``: OME-Zarr (NGFF 0.4, Zarr v2) in LPS order with a mean pyramid, streamed, atomic.

Every store is checked with zarr and ome-zarr-py directly (not through mrviewer's reader), against
answers computed here: the unflipped phantom for the LPS order, the original affine for the world
placement of every voxel, a NaN-padded numpy mean for the pyramid.
"""
from __future__ import annotations

import errno
import json
import sys
import tracemalloc

import dask
import numpy as np
import pytest
import zarr

from mrviewer import convert as cv
from mrviewer.cli import main
from mrviewer.errors import InputError
from mrviewer.volume import Volume
from phantoms import ANTERIOR, LEFT, SUPERIOR, asymmetric_phantom

SHAPE, SPACING = (37, 45, 70), (0.8, 1.0, 1.5)    # odd sizes; 70 -> 35 -> 18 -> 9: two passes at chunk 16


def _permuted(vol: Volume, perm) -> Volume:
    """The same patient with the voxel axes permuted: new voxel axis a is the old axis perm[a]."""
    vox = np.ascontiguousarray(np.transpose(vol.voxels, [2 - perm[2 - q] for q in range(3)]))
    affine = vol.affine.copy()
    affine[:, :3] = vol.affine[:, list(perm)]
    return Volume(vox, tuple(vol.spacing[a] for a in perm), affine, source=f"{vol.source} perm {perm}")


def _reference_level(level0: np.ndarray, k: int, integer: bool) -> np.ndarray:
    """Level k as the mean over the 2^k-cubes of level 0 (edge cells: the voxels present), float64."""
    f = 1 << k
    shape = [-(-n // f) for n in level0.shape]
    padded = np.full([n * f for n in shape], np.nan)
    padded[tuple(slice(0, n) for n in level0.shape)] = level0
    mean = np.nanmean(padded.reshape(shape[0], f, shape[1], f, shape[2], f), axis=(1, 3, 5))
    return np.rint(mean) if integer else mean


def _world_of_store(transforms, idx_zyx: np.ndarray) -> np.ndarray:
    """NGFF 0.4 scale then translation of [z, y, x] indices, returned as LPS (x, y, z) mm."""
    scale, trans = transforms[0]["scale"], transforms[1]["translation"]
    return (np.asarray(trans) + np.asarray(scale) * idx_zyx)[:, ::-1]


def _check_world_placement(store_path, vol: Volume, step: int = 1) -> None:
    """Every ``step``-th voxel of level 0, placed by NGFF's transforms, lands on a voxel centre of the
    original volume (through its own affine) holding the same value."""
    g = zarr.open_group(str(store_path), mode="r")
    level0 = g["0"][:]
    idx = np.stack(np.meshgrid(*(np.arange(0, n, step) for n in level0.shape), indexing="ij"), -1).reshape(-1, 3)
    world = _world_of_store(g.attrs["multiscales"][0]["datasets"][0]["coordinateTransformations"], idx)
    ijk = (np.linalg.inv(vol.affine) @ np.c_[world, np.ones(len(world))].T)[:3].T
    assert np.abs(ijk - np.rint(ijk)).max() < 1e-6
    ijk = np.rint(ijk).astype(int)
    np.testing.assert_array_equal(level0[tuple(idx.T)], np.asarray(vol.voxels)[ijk[:, 2], ijk[:, 1], ijk[:, 0]])


def _ome_nodes(path):
    from ome_zarr.format import FormatV04
    from ome_zarr.io import parse_url
    from ome_zarr.reader import Reader
    return list(Reader(parse_url(str(path), fmt=FormatV04()))())


def _left_over(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("flip, perm", [((False, False, False), None), ((True, False, True), None),
                                        ((True, True, True), (2, 0, 1)), ((False, True, False), (1, 0, 2))])
def test_aligned_volumes_are_stored_in_lps_order(tmp_path, flip, perm):
    lps = asymmetric_phantom(SHAPE, SPACING)                   # stored in LPS order: the expected level 0
    vol = asymmetric_phantom(SHAPE, SPACING, flip=flip)
    if perm is not None:
        vol = _permuted(vol, perm)
    out = cv.convert(vol, tmp_path / "p.ome.zarr", chunk=16, progress=False)
    g = zarr.open_group(str(out), mode="r")
    level0 = g["0"][:]
    np.testing.assert_array_equal(level0, lps.voxels)
    # the markers where LPS order puts them: LEFT at high x, ANTERIOR at low y, SUPERIOR at high z
    for value, axis, high in ((LEFT, 2, True), (ANTERIOR, 1, False), (SUPERIOR, 0, True)):
        centre = np.argwhere(level0 == value)[:, axis].mean()
        assert (centre > level0.shape[axis] / 2) == high, (value, centre)
    meta = g.attrs["mrviewer"]
    np.testing.assert_allclose(meta["affine"], lps.affine, atol=1e-12)
    assert meta["version"] == 1 and meta["value_range"] == [0.0, LEFT] and meta["source"] == vol.source
    _check_world_placement(out, vol)

    ms = g.attrs["multiscales"][0]
    assert ms["version"] == "0.4" and ms["type"] == "mean"
    assert [a["name"] for a in ms["axes"]] == ["z", "y", "x"] and {a["unit"] for a in ms["axes"]} == {"millimeter"}
    shapes = [(70, 45, 37), (35, 23, 19), (18, 12, 10), (9, 6, 5)]
    assert [d["path"] for d in ms["datasets"]] == ["0", "1", "2", "3"]
    for k, d in enumerate(ms["datasets"]):
        arr = g[d["path"]]
        assert arr.shape == shapes[k] and arr.dtype == np.float32
        assert all(c % 16 == 0 for c in arr.chunks)
        zarray = json.loads((out / d["path"] / ".zarray").read_text())
        assert zarray["zarr_format"] == 2 and zarray["dimension_separator"] == "/"
        assert zarray["compressor"]["id"] == "blosc" and zarray["compressor"]["cname"] == "zstd"
        # level k's voxel j is centred on level-0 voxels j 2^k .. j 2^k + 2^k - 1
        scale, trans = d["coordinateTransformations"][0]["scale"], d["coordinateTransformations"][1]["translation"]
        np.testing.assert_allclose(scale, np.array(SPACING[::-1]) * 2 ** k)
        np.testing.assert_allclose(trans, lps.affine[:3, 3][::-1] + (2 ** k - 1) / 2 * np.array(SPACING[::-1]))
        if k:
            # float32 store of float64 means: at most one float32 rounding apart
            np.testing.assert_allclose(arr[:], _reference_level(lps.voxels, k, False), rtol=1e-6, atol=0)
    assert not (out / cv.SUMS).exists()

    node = _ome_nodes(out)[0]                                    # ome-zarr-py reads the multiscales and axes
    assert [a["name"] for a in node.metadata["axes"]] == ["z", "y", "x"]
    assert [tuple(d.shape) for d in node.data] == shapes
    assert node.metadata["coordinateTransformations"] == [d["coordinateTransformations"] for d in ms["datasets"]]


def test_integer_pyramid_is_the_rounded_mean_of_level_0(tmp_path):
    rng = np.random.default_rng(7)
    vox = rng.integers(-2000, 32767, size=(33, 20, 47), dtype=np.int16)
    vol = Volume(vox, (1.0, 1.0, 1.0), np.diag([1.0, -1.0, 1.0, 1.0]), modality="CT", unit="HU", source="ints")
    out = cv.convert(vol, tmp_path / "i.zarr", chunk=16, levels=7, progress=False)   # down to one voxel
    g = zarr.open_group(str(out), mode="r")
    level0 = g["0"][:]
    np.testing.assert_array_equal(level0, vox[:, ::-1, :])
    for k in range(1, 7):
        assert g[str(k)].dtype == np.int16
        np.testing.assert_array_equal(g[str(k)][:], _reference_level(level0, k, True))
    assert g["6"].shape == (1, 1, 1)
    assert g.attrs["mrviewer"]["value_range"] == [float(vox.min()), float(vox.max())]
    assert (g.attrs["mrviewer"]["modality"], g.attrs["mrviewer"]["unit"]) == ("CT", "HU")


def test_sums_never_overflow():
    assert cv.sum_dtype(np.int16, 5) == np.int32          # 8^5 * 32768 = 2^30
    assert cv.sum_dtype(np.uint16, 5) == np.int32         # 8^5 * 65535 < 2^31
    assert cv.sum_dtype(np.uint16, 6) == np.int64
    assert cv.sum_dtype(np.int32, 1) == np.int64
    assert cv.sum_dtype(np.float32, 1) == np.float64


def test_oblique_volume_keeps_its_voxel_order(tmp_path):
    vol = asymmetric_phantom((24, 20, 16), SPACING)
    a = np.radians(20.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    vol.affine[:3] = rot @ vol.affine[:3]
    lay = cv.layout(vol, chunk=16)
    assert lay.note is not None and "oblique" in lay.note and not lay.reoriented
    out = cv.convert(vol, tmp_path / "o.zarr", chunk=16, progress=False)
    g = zarr.open_group(str(out), mode="r")
    np.testing.assert_array_equal(g["0"][:], vol.voxels)
    np.testing.assert_allclose(g.attrs["mrviewer"]["affine"], vol.affine)
    assert g.attrs["multiscales"][0]["datasets"][0]["coordinateTransformations"][0]["scale"] == list(SPACING[::-1])


def test_cli_converts_the_embedded_sample(tmp_path, capsys):
    from mrviewer.reading import read_volume, sample_path
    out = tmp_path / "sample.zarr"
    assert main(["convert", str(out)]) == 0
    text = capsys.readouterr().out
    assert "OME-NGFF 0.4, Zarr v2" in text and "level 2" in text and "on disk" in text
    vol = read_volume(sample_path())
    g = zarr.open_group(str(out), mode="r")
    assert g.attrs["mrviewer"]["value_range"] == list(vol.value_range)
    assert (g.attrs["mrviewer"]["modality"], g.attrs["mrviewer"]["unit"]) == (vol.modality, vol.unit)
    assert all(c == 64 for k in range(3) for c in g[str(k)].chunks)
    _check_world_placement(out, vol, step=3)
    assert len(_ome_nodes(out)[0].data) == 3
    assert _left_over(tmp_path) == ["sample.zarr"]


def test_cli_overwrite_replaces_a_store(tmp_path, capsys):
    out = tmp_path / "s.zarr"
    assert main(["convert", str(out), "--chunk", "128"]) == 0
    assert main(["convert", str(out), "--chunk", "32", "--levels", "2", "--overwrite"]) == 0
    g = zarr.open_group(str(out), mode="r")
    assert g["0"].chunks == (32, 32, 32) and sorted(g.array_keys()) == ["0", "1"]
    assert _left_over(tmp_path) == ["s.zarr"]


@pytest.mark.parametrize("args, words", [
    (["{out}"], "exists; pass --overwrite"),
    (["{tmp}/new.zarr", "--chunk", "40"], "multiple of the block size 16"),
    (["{tmp}/new.zarr", "--chunk", "8"], "multiple of the block size 16"),
    (["{tmp}/new.zarr", "--chunk", "4096"], "at most 256"),
    (["{tmp}/new.zarr", "--levels", "99"], "--levels 99"),
    (["{tmp}/new.tif"], "*.zarr"),
    (["{tmp}/no/such/new.zarr"], "does not exist"),
    (["{tmp}/plain.zarr", "--overwrite"], "is not a Zarr store"),
])
def test_cli_bad_input_one_line_exit_2(tmp_path, capsys, args, words):
    out = tmp_path / "s.zarr"
    cv.convert(asymmetric_phantom((8, 8, 8)), out, chunk=16, progress=False)
    (tmp_path / "plain.zarr").mkdir()
    (tmp_path / "plain.zarr" / "notes.txt").write_text("mine")
    before = _left_over(tmp_path)
    assert main(["convert", *(a.format(out=out, tmp=tmp_path) for a in args)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mrviewer: error:") and err.count("\n") == 1 and words in err, err
    assert _left_over(tmp_path) == before and (tmp_path / "plain.zarr" / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize("exc", [OSError(errno.ENOSPC, "No space left on device"), KeyboardInterrupt()])
@pytest.mark.parametrize("existing", [False, True])
def test_failure_mid_write_leaves_nothing(tmp_path, monkeypatch, exc, existing):
    out = tmp_path / "f.zarr"
    vol = asymmetric_phantom(SHAPE, SPACING)
    if existing:
        cv.convert(asymmetric_phantom((8, 8, 8)), out, chunk=16, progress=False)
        old = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    writes, setitem = [], zarr.Array.__setitem__

    def failing(self, key, value):
        writes.append(key)
        if len(writes) == 5:                # a few chunks are written, then the disk fills up / Ctrl-C
            raise exc
        setitem(self, key, value)

    monkeypatch.setattr(zarr.Array, "__setitem__", failing)
    with pytest.raises(InputError if isinstance(exc, OSError) else KeyboardInterrupt) as info:
        cv.convert(vol, out, chunk=16, progress=False, overwrite=existing)
    if isinstance(exc, OSError):
        assert "No space left on device" in str(info.value) and "nothing was written" in str(info.value)
    assert len(writes) >= 5
    assert _left_over(tmp_path) == (["f.zarr"] if existing else [])          # no temporary folder either
    if existing:                                                            # the old store is untouched
        assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == old


class _Watched:
    """An array-like over a zarr.Array that records the largest read and refuses to be read whole."""

    def __init__(self, array) -> None:
        self.array, self.shape, self.dtype, self.ndim, self.largest = array, array.shape, array.dtype, 3, 0

    def __getitem__(self, index):
        out = self.array[index]
        self.largest = max(self.largest, out.size)
        return out

    def __array__(self, *args, **kwargs):
        raise AssertionError("the converter read the whole volume")


def test_converter_streams_chunk_by_chunk(tmp_path):
    n, chunk = 128, 32
    src = zarr.open_array(str(tmp_path / "src.zarr"), mode="w", shape=(n,) * 3, chunks=(chunk,) * 3,
                          dtype="float32", zarr_format=2)
    rng = np.random.default_rng(1)
    for z in range(0, n, 32):
        src[z:z + 32] = rng.standard_normal((32, n, n), dtype=np.float32)
    affine = np.diag([-1.0, 1.0, -1.0, 1.0])                            # x and z flipped on the way
    watched = _Watched(src)
    vol = Volume(watched, (1.0, 1.0, 1.0), affine, source="zarr source")
    with dask.config.set(num_workers=2):                                # chunks in flight: per thread
        cv.convert(Volume(np.zeros((16, 16, 16), np.float32), (1, 1, 1), affine), tmp_path / "warm.zarr",
                   chunk=16, progress=False)                            # imports and dask's pool, untraced
        tracemalloc.start()
        try:
            cv.convert(vol, tmp_path / "big.zarr", chunk=chunk, progress=False)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
    print(f"converting a {n}^3 float32 Zarr ({vol.nbytes / 2**20:.0f} MiB) in {chunk}^3 chunks, 2 threads: peak "
          f"traced allocation {peak / 2**20:.2f} MiB, largest read {watched.largest} voxels")
    # Measured on the 2-core VM: peak 2.2-2.6 MiB of the 8 MiB volume over several runs: one 64-chunk box's
    # dask state (~0.6 MiB) and a few 128-256 KiB chunks (float32 voxels, float64 sums) per thread; a 256^3
    # volume (64 MiB) peaks at 3.8 MiB the same way. Reading the volume whole would take 8 MiB at once.
    assert peak < vol.nbytes / 2
    assert watched.largest <= chunk ** 3
    g = zarr.open_group(str(tmp_path / "big.zarr"), mode="r")
    np.testing.assert_array_equal(g["0"][:], src[:][::-1, :, ::-1])
    np.testing.assert_allclose(g["2"][:], _reference_level(g["0"][:], 2, False), rtol=1e-5, atol=1e-6)


def test_unaligned_source_chunks(tmp_path):
    vol = asymmetric_phantom((40, 36, 50), SPACING, flip=(True, False, True))
    src = zarr.open_array(str(tmp_path / "src.zarr"), mode="w", shape=vol.voxels.shape, chunks=(7, 11, 9),
                          dtype="float32", zarr_format=2)
    src[:] = vol.voxels
    a = cv.convert(vol, tmp_path / "a.zarr", chunk=16, progress=False)
    b = cv.convert(Volume(src, vol.spacing, vol.affine), tmp_path / "b.zarr", chunk=16, progress=False)
    ga, gb = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    assert sorted(ga.array_keys()) == ["0", "1", "2"]
    for k in ga.array_keys():
        np.testing.assert_array_equal(ga[k][:], gb[k][:])


def test_read_only_memmap_source(tmp_path):
    vol = asymmetric_phantom((20, 18, 33), SPACING, flip=(True, True, False))
    np.save(tmp_path / "v.npy", vol.voxels)
    mapped = Volume(np.load(tmp_path / "v.npy", mmap_mode="r"), vol.spacing, vol.affine, source="memmap")
    assert not mapped.in_memory
    a = cv.convert(vol, tmp_path / "a.zarr", chunk=16, progress=False)
    b = cv.convert(mapped, tmp_path / "b.zarr", chunk=16, progress=False)
    ga, gb = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    for k in ga.array_keys():
        np.testing.assert_array_equal(ga[k][:], gb[k][:])


def test_round_trip_through_read_volume(tmp_path):
    from mrviewer.reading import read_volume
    vol = asymmetric_phantom(SHAPE, SPACING, flip=(True, True, False), modality="CT", unit="HU")
    back = read_volume(cv.convert(vol, tmp_path / "r.zarr", chunk=16, progress=False))
    lps = asymmetric_phantom(SHAPE, SPACING)
    assert not back.in_memory
    np.testing.assert_array_equal(np.asarray(back.voxels), lps.voxels)
    np.testing.assert_allclose(back.affine, lps.affine, atol=1e-12)
    np.testing.assert_allclose(back.spacing, SPACING)
    assert (back.modality, back.unit, back.value_range) == ("CT", "HU", (0.0, LEFT))


def test_progress_counts_every_chunk_written(tmp_path, monkeypatch):
    bars = []

    class Bar:
        def __init__(self, total, **kwargs):
            self.total, self.n, self.kwargs = total, 0, kwargs
            bars.append(self)

        def update(self, n):
            self.n += n

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

    monkeypatch.setattr("tqdm.tqdm", Bar)
    cv.convert(asymmetric_phantom(SHAPE, SPACING), tmp_path / "b.zarr", chunk=16)
    (bar,) = bars
    shapes = [(70, 45, 37), (35, 23, 19), (18, 12, 10), (9, 6, 5)]
    assert bar.total == bar.n == sum(int(np.prod([-(-n // 16) for n in s])) for s in shapes) == 45 + 12 + 2 + 1
    assert bar.kwargs["file"] is sys.stderr and bar.kwargs["unit"] == "chunk"
