"""Zarr and OME-Zarr stores read lazily (mrviewer.reading.zarr_store), memory-mapped raw files, and
``mrviewer info`` on them without reading a voxel. Stores are written here with ``zarr`` directly
(small, with chunks that do not divide the shape)."""
from __future__ import annotations

import json
import pickle
import subprocess
import sys
from pathlib import Path

import dask.array as da
import nibabel as nib
import numpy as np
import pytest
import zarr

from mrviewer import cli, mpr
from mrviewer.errors import InputError
from mrviewer.reading import describe, read_volume, sample_dicom_path
from mrviewer.reading.zarr_store import V2_FILES, V3_FILE, StoreArray, StoreView, read_block, read_zarr
from phantoms import asymmetric_phantom

#: Chunks that divide none of the test shapes: every edge has a partial chunk.
CHUNKS = (7, 9, 11)


def _axes(names="zyx", unit="millimeter", lead=()):
    out = [{"name": n, "type": {"t": "time", "c": "channel"}[n]} for n in lead]
    return out + [{"name": n, "type": "space", **({"unit": unit} if unit else {})} for n in names]


def write_ome(path: Path, data: np.ndarray, scale, translation=None, *, fmt: int = 2, axes=None, extra=None,
              chunks=CHUNKS, levels: int = 1) -> Path:
    """An OME-Zarr image: NGFF 0.4 on Zarr format 2, or 0.5 on format 3; level k halves level 0 (striding)."""
    ndim = data.ndim
    axes = axes or _axes(lead="tc"[:ndim - 3] if ndim > 3 else ())
    g = zarr.open_group(str(path), mode="w", zarr_format=fmt)
    datasets = []
    for k in range(levels):
        lvl = data[(slice(None),) * (ndim - 3) + (slice(None, None, 2 ** k),) * 3]
        a = g.create_array(str(k), shape=lvl.shape, dtype=lvl.dtype, chunks=(1,) * (ndim - 3) + chunks[-3:])
        a[...] = lvl
        tf = [{"type": "scale", "scale": [1.0] * (ndim - 3) + [float(s) * 2 ** k for s in scale]}]
        if translation is not None:
            tf.append({"type": "translation", "translation": [0.0] * (ndim - 3) + list(translation)})
        datasets.append({"path": str(k), "coordinateTransformations": tf})
    ms = {"axes": axes, "datasets": datasets, "name": "test"}
    if fmt == 2:
        g.attrs["multiscales"] = [{"version": "0.4", **ms}]
    else:
        g.attrs["ome"] = {"version": "0.5", "multiscales": [ms]}
    if extra:
        g.attrs.update(extra)
    return path


def mrviewer_attrs(vol, value_range=None):
    lo, hi = value_range or (float(vol.voxels.min()), float(vol.voxels.max()))
    return {"mrviewer": {"version": 1, "affine": vol.affine.tolist(), "modality": vol.modality, "unit": vol.unit,
                         "source": "phantom.nii", "value_range": [lo, hi]}}


def chunk_files(store: Path) -> list[Path]:
    """Every chunk file of every level (not the metadata)."""
    return [p for p in store.rglob("*") if p.is_file() and p.name not in (*V2_FILES, V3_FILE)]


def _info(capsys, path, *args) -> tuple[int, str, str]:
    rc = cli.main(["info", str(path), *args])
    out, err = capsys.readouterr()
    return rc, out, err


# --------------------------------------------------------------------------------------
# OME-Zarr: voxels, spacing, affine, patient geometry
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("fmt", [2, 3])
def test_ome_with_mrviewer_attrs_keeps_voxels_and_geometry(tmp_path, fmt):
    """A store of a flipped phantom in its own voxel order, with mrviewer's affine: the same volume back."""
    ph = asymmetric_phantom((24, 28, 32), spacing=(0.8, 0.9, 1.25), flip=(True, False, True), modality="CT",
                         unit="HU")
    ph.voxels = ph.voxels.astype(np.int16)
    store = write_ome(tmp_path / "ph.ome.zarr", ph.voxels, scale=ph.spacing[::-1], fmt=fmt, levels=2,
                      extra=mrviewer_attrs(ph))
    v = read_volume(store)
    assert isinstance(v.voxels, StoreArray) and isinstance(v.voxels, zarr.Array) and not v.in_memory
    assert v.voxels.shape == ph.voxels.shape and v.voxels.dtype == np.int16
    np.testing.assert_array_equal(v.voxels[...], ph.voxels)
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(v.voxels))[...], ph.voxels)   # to dask workers
    np.testing.assert_array_equal(v.voxels[5:29, 3:26:2, 1:23:3], ph.voxels[5:29, 3:26:2, 1:23:3])
    np.testing.assert_allclose(v.affine, ph.affine)
    assert v.spacing == pytest.approx(ph.spacing)
    assert v.orientation_code() == ph.orientation_code() == "RPI"
    assert mpr.patient_axes(v) == mpr.patient_axes(ph)
    assert (v.modality, v.unit) == ("CT", "HU") and v.value_range == ph.value_range
    assert any("written by mrviewer from phantom.nii" in n for n in v.notes)
    assert not any("orientation assumed" in n for n in v.notes)
    text = describe(v)
    assert f"OME-NGFF {'0.4' if fmt == 2 else '0.5'}), Zarr format {fmt}, level 0 ('0') of 2" in text
    assert "chunks:       11 x 9 x 7 (x, y, z)" in text and "recorded in the store, not read" in text


def test_ome_without_mrviewer_attrs_is_lps_from_scale_and_translation(tmp_path):
    """Another tool's store, voxels in LPS order: affine = diag(scale) + translation, orientation assumed
    (noted); the patient is the same as the source volume's: MPR slices of every plane agree."""
    ph = asymmetric_phantom((24, 28, 32), spacing=(0.8, 0.9, 1.25), flip=(True, True, False))
    lps = ph.voxels[:, ::-1, ::-1]                              # flips undone: x left, y posterior, z superior
    origin = ph.affine[:3, :3] @ np.array([23, 27, 0]) + ph.affine[:3, 3]   # patient position of lps[0, 0, 0]
    store = write_ome(tmp_path / "lps.zarr", lps, scale=ph.spacing[::-1], translation=origin[::-1])
    v = read_volume(store)
    np.testing.assert_allclose(v.affine, np.array([[0.8, 0, 0, origin[0]], [0, 0.9, 0, origin[1]],
                                                   [0, 0, 1.25, origin[2]], [0, 0, 0, 1]]))
    assert v.orientation_code() == "LPS" and any("orientation assumed" in n for n in v.notes)
    mem = type(v)(np.asarray(v.voxels), v.spacing, v.affine)
    for plane in ("axial", "coronal", "sagittal"):
        k = mpr.slice_geometry(ph, plane).count // 3
        np.testing.assert_array_equal(mpr.slice_values(mem, plane, k), mpr.slice_values(ph, plane, k))
    # the world position of a voxel centre agrees: NGFF's translation + scale * index
    np.testing.assert_allclose(mpr.point_of_voxel(v, (3, 4, 5)), origin + np.array([3 * 0.8, 4 * 0.9, 5 * 1.25]))


def test_units_axis_names_and_multiscale_transform(tmp_path):
    """Micrometres become mm; axes stored x, y, z (x slowest) map to LPS by name; the multiscale's own
    transform applies after the dataset's (world = s2 * (s1 * i + t1) + t2)."""
    data = np.arange(24 * 26 * 28, dtype=np.uint16).reshape(24, 26, 28)   # array axes: x, y, z
    store = write_ome(tmp_path / "um.zarr", data, scale=[10.0, 20.0, 30.0], translation=[1.0, 2.0, 3.0],
                      axes=_axes(names="xyz", unit="micrometer"))
    attrs = json.loads((store / ".zattrs").read_text())
    attrs["multiscales"][0]["coordinateTransformations"] = [{"type": "scale", "scale": [2.0, 2.0, 2.0]},
                                                            {"type": "translation", "translation": [5.0, 6.0, 7.0]}]
    (store / ".zattrs").write_text(json.dumps(attrs))
    v = read_volume(store)
    # voxel axis x is the last array axis (named z): 2 * 30 um = 0.06 mm along patient z
    expect = np.zeros((4, 4))
    expect[0, 2], expect[1, 1], expect[2, 0], expect[3, 3] = 0.02, 0.04, 0.06, 1.0
    expect[:3, 3] = (2 * 1.0 + 5.0) * 1e-3, (2 * 2.0 + 6.0) * 1e-3, (2 * 3.0 + 7.0) * 1e-3
    np.testing.assert_allclose(v.affine, expect, atol=1e-12)
    assert v.orientation_code() == "SPL"


def test_leading_axes_are_indexed_away_lazily(tmp_path):
    """NGFF 0.5 / Zarr v3 t, c, z, y, x with t = c = 1 and float64: a 3-D float32 view, read on slicing."""
    data = np.random.default_rng(1).normal(size=(1, 1, 24, 30, 26))
    store = write_ome(tmp_path / "tczyx.zarr", data, scale=[2.0, 1.0, 1.0], fmt=3)
    v = read_volume(store)
    assert isinstance(v.voxels, StoreView) and v.voxels.shape == (24, 30, 26) and v.voxels.dtype == np.float32
    assert v.voxels.chunks == CHUNKS and v.nbytes == 24 * 30 * 26 * 4
    np.testing.assert_array_equal(v.voxels[2:9, ::4, 5], data[0, 0, 2:9, ::4, 5].astype(np.float32))
    np.testing.assert_array_equal(np.asarray(v.voxels), data[0, 0].astype(np.float32))
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(v.voxels))[3], data[0, 0, 3].astype(np.float32))
    np.testing.assert_array_equal(da.from_array(v.voxels, chunks=v.voxels.chunks).compute(),
                                  data[0, 0].astype(np.float32))
    assert any("float64 voxels converted to float32" in n for n in v.notes)


def test_bioformats2raw_layout(tmp_path):
    root = tmp_path / "b2r.zarr"
    zarr.open_group(str(root), mode="w", zarr_format=2).attrs["bioformats2raw.layout"] = 3
    data = np.ones((24, 24, 24), np.int16)
    write_ome(root / "0", data, scale=[1, 1, 1])
    v = read_volume(root)
    assert v.voxels.shape == (24, 24, 24) and any("bioformats2raw" in n for n in v.notes)


# --------------------------------------------------------------------------------------
# plain arrays, dispatch
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("fmt", [2, 3])
def test_plain_array(tmp_path, fmt):
    data = (np.arange(25 * 26 * 27) % 251).astype(np.uint8).reshape(25, 26, 27)
    a = zarr.create_array(str(tmp_path / "plain"), shape=data.shape, dtype=data.dtype, chunks=CHUNKS, zarr_format=fmt)
    a[...] = data
    v = read_volume(tmp_path / "plain")                        # a folder not named .zarr: found by its metadata
    assert isinstance(v.voxels, StoreArray) and v.spacing == (1.0, 1.0, 1.0)
    np.testing.assert_array_equal(v.voxels[...], data)
    assert any("spacing taken as 1 x 1 x 1 mm" in n for n in v.notes)
    assert read_volume(tmp_path / "plain", spacing=(0.5, 0.6, 0.7)).spacing == (0.5, 0.6, 0.7)
    a.attrs["spacing"] = [0.3, 0.4, 2.0]
    v = read_volume(tmp_path / "plain", spacing=(0.5, 0.6, 0.7))
    np.testing.assert_allclose(v.affine, np.diag([0.3, 0.4, 2.0, 1.0]))
    assert any("--spacing ignored" in n for n in v.notes)
    assert f"Zarr array, Zarr format {fmt}" in describe(v) and "value range:  not read (lazy)" in describe(v)


def test_level_array_of_an_image_says_so(tmp_path):
    store = write_ome(tmp_path / "img.zarr", np.zeros((24, 24, 24), np.int16), scale=[2, 1, 1])
    v = read_volume(store / "0")
    assert any("is a level of the OME-Zarr image" in n for n in v.notes)


def test_dispatch_keeps_dicom_folders():
    v = read_volume(sample_dicom_path())
    assert v.in_memory and v.modality == "CT"


# --------------------------------------------------------------------------------------
# nothing read at open; describe
# --------------------------------------------------------------------------------------

def test_open_and_describe_read_no_chunk(tmp_path, capsys):
    """Every chunk file replaced by garbage: open, describe and ``mrviewer info`` still work (so they read
    no chunk), the recorded value range is the volume's; the first voxel read then fails cleanly."""
    ph = asymmetric_phantom((24, 28, 32), modality="CT", unit="HU")
    store = write_ome(tmp_path / "ph.zarr", ph.voxels.astype(np.int16), scale=[1, 1, 1], levels=2,
                      extra=mrviewer_attrs(ph, value_range=(-1000.0, 1000.0)))
    files = chunk_files(store)
    assert len(files) > 20                                      # (chunks of the background only are not written)
    for f in files:
        f.write_bytes(b"not a chunk")
    v = read_volume(store)
    text = describe(v)
    assert "value range:  -1000 .. 1000 HU (recorded in the store, not read)" in text
    assert "on disk:" in text and "files" in text
    assert v.value_range == (-1000.0, 1000.0)
    rc, out, err = _info(capsys, store)
    assert rc == 0 and "OME-Zarr (OME-NGFF 0.4)" in out, err
    with pytest.raises(InputError, match="cannot read voxels"):
        v.voxels[0]


def test_describe_in_memory_unchanged(tmp_path):
    """An in-memory volume: the same lines as before (no storage lines), its range read."""
    vol = read_volume(np.arange(2 * 3 * 4, dtype=np.int16).reshape(2, 3, 4), spacing=(1, 2, 3))
    lines = describe(vol).splitlines()
    assert [ln.split(":")[0] for ln in lines[:11]] == ["source", "dims", "spacing", "extent", "dtype", "value range",
                                                       "modality", "unit", "orientation", "oblique", "origin"]
    assert lines[1] == "dims:         4 x 3 x 2 (x, y, z), 24 voxels, 0.0 MiB"
    assert lines[5] == "value range:  0 .. 23" and not any(ln.startswith(("storage", "chunks")) for ln in lines)


# --------------------------------------------------------------------------------------
# bad metadata: one line, exit 2
# --------------------------------------------------------------------------------------

def _edit_zattrs(store: Path, fn) -> None:
    attrs = json.loads((store / ".zattrs").read_text())
    fn(attrs)
    (store / ".zattrs").write_text(json.dumps(attrs))


def _ms(attrs):
    return attrs["multiscales"][0]


def _set_zarray(store: Path, **fields) -> None:
    meta = json.loads((store / "0" / ".zarray").read_text())
    meta.update(fields)
    (store / "0" / ".zarray").write_text(json.dumps(meta))


BAD = {
    "malformed .zattrs": (lambda s: (s / ".zattrs").write_text('{"multiscales": [}'), "malformed JSON"),
    "multiscales not a list": (lambda s: _edit_zattrs(s, lambda a: a.update(multiscales={"a": 1})), "multiscales"),
    "NGFF 0.3": (lambda s: _edit_zattrs(s, lambda a: _ms(a).update(version="0.3")), "version '0.3'"),
    "level 0 missing": (lambda s: __import__("shutil").rmtree(s / "0"), "is missing"),
    "dataset path escapes": (lambda s: _edit_zattrs(s, lambda a: _ms(a)["datasets"][0].update(path="../x")),
                             "not a relative path"),
    "two space axes": (lambda s: _edit_zattrs(s, lambda a: _ms(a)["axes"][0].update(type="channel", name="c")),
                       "three space axes"),
    "axes not a list": (lambda s: _edit_zattrs(s, lambda a: _ms(a).update(axes="zyx")), "axes"),
    "negative scale": (lambda s: _edit_zattrs(s, lambda a: _ms(a)["datasets"][0]["coordinateTransformations"][0]
                                              .update(scale=[1, -1, 1])), "outside"),
    "NaN scale": (lambda s: (s / ".zattrs").write_text((s / ".zattrs").read_text().replace("2.0", "NaN", 1)),
                  "finite numbers"),
    "no scale": (lambda s: _edit_zattrs(s, lambda a: _ms(a)["datasets"][0].update(coordinateTransformations=[])),
                 "'scale'"),
    "unknown unit": (lambda s: _edit_zattrs(s, lambda a: _ms(a)["axes"][2].update(unit="furlong")), "furlong"),
    "bad mrviewer affine": (lambda s: _edit_zattrs(s, lambda a: a.update(mrviewer={"version": 1, "affine": [[1]]})),
                            "mrviewer.affine"),
    "mrviewer range min > max": (lambda s: _edit_zattrs(s, lambda a: a.update(
        mrviewer={"version": 1, "value_range": [5, 1]})), "min > max"),
    "complex dtype": (lambda s: zarr.create_array(str(s / "0"), shape=(24, 24, 24), dtype="complex64", zarr_format=2,
                                                  overwrite=True), "not a real scalar"),
    "shape beyond limits": (lambda s: _set_zarray(s, shape=[24, 24, 10 ** 6]), "beyond mrviewer's limits"),
    "axis count vs array": (lambda s: _set_zarray(s, shape=[1, 24, 24, 24], chunks=[1, 7, 9, 11]), "axes"),
    "malformed .zarray": (lambda s: (s / "0" / ".zarray").write_text("{"), "malformed JSON"),
    "no multiscales": (lambda s: (s / ".zattrs").write_text("{}"), "without OME-NGFF"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_metadata_is_one_line_exit_2(tmp_path, capsys, case):
    store = write_ome(tmp_path / "bad.zarr", np.zeros((24, 24, 24), np.int16), scale=[2.0, 1.0, 1.0])
    damage, words = BAD[case]
    damage(store)
    rc, out, err = _info(capsys, store)
    assert rc == 2 and out == "", (case, out, err)
    assert len(err.splitlines()) == 1 and err.startswith("mrviewer: error: ") and str(store) in err, err
    assert words in err, err


def test_bad_stores_of_other_shapes(tmp_path, capsys):
    g = zarr.open_group(str(tmp_path / "t.zarr"), mode="w", zarr_format=3)
    g.create_array("0", shape=(3, 24, 24, 24), dtype=np.int16, chunks=(1, 8, 8, 8))
    g.attrs["ome"] = {"version": "0.5", "multiscales": [{"axes": _axes(lead="c"), "datasets": [
        {"path": "0", "coordinateTransformations": [{"type": "scale", "scale": [1, 1, 1, 1]}]}]}]}
    zarr.create_array(str(tmp_path / "flat"), shape=(24, 24), dtype=np.int16, zarr_format=2)
    (tmp_path / "file.zarr").write_bytes(b"PK\x03\x04")
    (tmp_path / "empty.zarr").mkdir()
    for name, words in (("t.zarr", "axis 'c' has 3 entries"), ("flat", "2-D Zarr array"),
                        ("file.zarr", "not a folder"), ("empty.zarr", "no Zarr metadata")):
        rc, out, err = _info(capsys, tmp_path / name)
        assert rc == 2 and len(err.splitlines()) == 1 and words in err, (name, err)


# --------------------------------------------------------------------------------------
# corrupt chunks: one clean error where the voxels are read
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("fmt", [2, 3])
def test_corrupt_chunk_is_one_clean_error_when_read(tmp_path, fmt):
    data = np.arange(24 * 26 * 28, dtype=np.int32).reshape(24, 26, 28)
    store = write_ome(tmp_path / "c.zarr", data, scale=[1, 1, 1], fmt=fmt)
    v = read_volume(store)
    files = sorted(chunk_files(store))
    files[5].write_bytes(files[5].read_bytes()[:7])            # truncated
    files[9].write_bytes(b"\xff" * 64)                          # garbage
    np.testing.assert_array_equal(v.voxels[:7, :9, :11], data[:7, :9, :11])   # an intact chunk reads
    for read in (lambda: v.voxels[...], lambda: np.asarray(v.voxels), lambda: v.value_range,
                 lambda: da.from_zarr(v.voxels).sum().compute(), lambda: read_block(v.voxels, np.s_[:, :, :])):
        with pytest.raises(InputError) as e:
            read()
        msg = str(e.value)
        assert msg.startswith(f"{store} (array '0'): cannot read voxels [") and "corrupt" in msg, msg
        assert "\n" not in msg
    with pytest.raises(IndexError):                             # a bad index stays the caller's error
        v.voxels[99]


def test_corrupt_chunk_through_the_cli_is_one_stderr_line(tmp_path):
    """A command that reads the voxels (an MPR slice): exit 2, one stderr line, nothing from asyncio."""
    store = write_ome(tmp_path / "c.zarr", np.ones((24, 24, 24), np.int16), scale=[1, 1, 1])
    for f in chunk_files(store)[::3]:
        f.write_bytes(b"junk")
    r = subprocess.run([sys.executable, "-m", "mrviewer", "snapshot", str(store), "--slice", "axial:center",
                        "-o", str(tmp_path / "s.png")], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if not ln.startswith("mrviewer: note: ")]
    assert r.returncode == 2 and len(lines) == 1 and "cannot read voxels" in lines[0], r.stderr


# --------------------------------------------------------------------------------------
# memory-mapped raw files
# --------------------------------------------------------------------------------------

def test_large_npy_and_nii_are_memory_mapped(tmp_path, monkeypatch):
    data = (np.arange(24 * 26 * 28) % 3000 - 1024).astype(np.int16).reshape(24, 26, 28)
    np.save(tmp_path / "a.npy", data)
    nib.save(nib.Nifti1Image(data.transpose(2, 1, 0), np.diag([-0.5, -0.6, 0.7, 1.0])), tmp_path / "a.nii")
    assert read_volume(tmp_path / "a.npy", spacing=(1, 1, 1)).in_memory      # 1 GiB default: read
    monkeypatch.setenv("MRVIEWER_MMAP_BYTES", str(data.nbytes - 1))
    v = read_volume(tmp_path / "a.npy", spacing=(1, 2, 3))
    assert isinstance(v.voxels, np.memmap) and not v.in_memory
    np.testing.assert_array_equal(v.voxels, data)
    w = read_volume(tmp_path / "a.nii")
    assert isinstance(w.voxels, np.memmap) and w.voxels.flags.c_contiguous
    np.testing.assert_array_equal(w.voxels, data)
    np.testing.assert_allclose(w.affine, np.diag([0.5, 0.6, 0.7, 1.0]))
    assert (w.modality, w.unit) == ("CT", "HU")                 # HU-like air seen in the sampled slices
    assert "memory-mapped file" in describe(w) and "value range:  not read (lazy)" in describe(w)
    assert w.value_range == (float(data.min()), float(data.max()))
    monkeypatch.setenv("MRVIEWER_MMAP_BYTES", str(data.nbytes))                # not larger: read
    assert read_volume(tmp_path / "a.nii").in_memory


def test_scaled_or_compressed_nifti_is_not_mapped(tmp_path, monkeypatch):
    monkeypatch.setenv("MRVIEWER_MMAP_BYTES", "0")
    data = np.arange(24 * 24 * 24, dtype=np.int16).reshape(24, 24, 24)
    img = nib.Nifti1Image(data.transpose(2, 1, 0), np.eye(4))
    img.header.set_slope_inter(2.0, -5.0)
    nib.save(img, tmp_path / "s.nii")
    v = read_volume(tmp_path / "s.nii")
    assert v.in_memory and any("scl_slope 2 / scl_inter -5 to apply" in n for n in v.notes)
    np.testing.assert_array_equal(v.voxels, data.astype(np.int32) * 2 - 5)
    nib.save(nib.Nifti1Image(data.transpose(2, 1, 0), np.eye(4)), tmp_path / "g.nii.gz")
    assert read_volume(tmp_path / "g.nii.gz").in_memory


def test_bad_mmap_threshold(tmp_path, monkeypatch):
    np.save(tmp_path / "a.npy", np.zeros((4, 4, 4), np.int16))
    monkeypatch.setenv("MRVIEWER_MMAP_BYTES", "lots")
    with pytest.raises(InputError, match="MRVIEWER_MMAP_BYTES='lots'"):
        read_volume(tmp_path / "a.npy", spacing=(1, 1, 1))


def test_read_zarr_direct_call(tmp_path):
    """The public reader also works by itself, on a path string."""
    write_ome(tmp_path / "d.zarr", np.zeros((24, 24, 24), np.int8), scale=[1, 1, 1])
    assert read_zarr(str(tmp_path / "d.zarr")).voxels.dtype == np.int8


# --------------------------------------------------------------------------------------
# mutated metadata: every outcome is a Volume or one of the reader's own messages
# --------------------------------------------------------------------------------------

_JUNK = [None, -1, 0, 1e308, 2 ** 70, "x", "", [], {}, [1, 2], True, float("nan"), [[1]], {"type": "scale"}]


def _mutate(doc, rng):
    """``doc`` with one value somewhere in its JSON tree replaced by junk, or one key dropped."""
    paths = []

    def walk(node, path):
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for k, v in items:
            paths.append(path + (k,))
            walk(v, path + (k,))
    walk(doc, ())
    *head, last = paths[rng.integers(len(paths))]
    parent = doc
    for k in head:
        parent = parent[k]
    if isinstance(parent, dict) and rng.random() < 0.25:
        del parent[last]
    else:
        parent[last] = _JUNK[rng.integers(len(_JUNK))]
    return doc


@pytest.mark.parametrize("fmt", [2, 3])
def test_mutated_metadata_never_escapes_the_checks(tmp_path, fmt):
    """150 seeded mutations of the group's and level 0's metadata: each read gives a Volume (then describe
    works) or an InputError worded by the reader, never the last-resort "cannot read Zarr store (...)"
    of an exception nobody checked for."""
    ph = asymmetric_phantom((24, 24, 24), modality="CT", unit="HU")
    clean = tmp_path / "clean.zarr"
    write_ome(clean, ph.voxels.astype(np.int16), scale=[1.5, 1, 1], translation=[1, 2, 3], fmt=fmt,
              extra=mrviewer_attrs(ph))
    files = [".zattrs", "0/.zarray"] if fmt == 2 else ["zarr.json", "0/zarr.json"]
    rng = np.random.default_rng(16)
    outcomes = {"ok": 0, "error": 0}
    for i in range(150):
        store = tmp_path / f"m{i}.zarr"
        __import__("shutil").copytree(clean, store)
        name = files[i % 2]
        (store / name).write_text(json.dumps(_mutate(json.loads((store / name).read_text()), rng)))
        try:
            describe(read_volume(store))
            outcomes["ok"] += 1
        except InputError as e:
            assert "cannot read Zarr store (" not in str(e), (i, name, str(e))
            outcomes["error"] += 1
    assert outcomes["ok"] > 10 and outcomes["error"] > 10, outcomes
