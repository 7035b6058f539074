"""Fingerprint cache of the pre-processing (thesis section 5.2): hits, location, corruption, atomicity,
edited manifests, honest write status, size limit with LRU eviction, info and clear."""
from __future__ import annotations

import errno
import json
import os
import re
import time
from pathlib import Path
import zipfile

import numpy as np
import pytest

import mrviewer
from mrviewer.preprocess import cache, cache_entry
from mrviewer.preprocess.blocking import build_pyramid
from mrviewer.errors import InputError
from mrviewer.preprocess.pipeline import preprocess
from mrviewer.transfer import TransferFunction
from mrviewer.volume import Volume
from mrviewer.preprocess.request import PreprocessRequest

SPACING = (0.7, 0.8, 2.5)


def tf_bone() -> TransferFunction:
    return TransferFunction("t", color=[[-1000, 1, 1, 1], [3000, 1, 1, 1]],
                            opacity=[[-1000, 0], [150, 0], [300, 0.5], [3000, 0.9]])


def make_volume(shape=(40, 36, 50), seed=0, spacing=SPACING) -> Volume:
    rng = np.random.default_rng(seed)
    v = rng.normal(40, 30, shape)
    v[:, :, : shape[2] // 3] = -1000
    v[shape[0] // 2:, shape[1] // 2:, shape[2] // 2:] = rng.normal(800, 300, (shape[0] - shape[0] // 2,
                                                                                shape[1] - shape[1] // 2,
                                                                                shape[2] - shape[2] // 2))
    affine = np.diag([*spacing, 1.0])
    affine[:3, 3] = (-100.0, -120.0, 30.0)
    return Volume(np.clip(np.rint(v), -1024, 3071).astype(np.int16), spacing, affine, modality="CT", unit="HU")


def run(vol, pyramid=None, **request):
    return preprocess(vol, tf_bone(), 0.05, PreprocessRequest(progress=False, **request), pyramid=pyramid)


def assert_same(a, b):
    """Two Preprocessed results hold identical pyramids and atlases."""
    pa, pb = a.pyramid, b.pyramid
    for name in ("bmin", "bmax", "bmean", "hist"):
        x, y = getattr(pa, name), getattr(pb, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    assert pa.levels.keys() == pb.levels.keys()
    for l in pa.levels:
        assert pa.levels[l].dtype == pb.levels[l].dtype and np.array_equal(pa.levels[l], pb.levels[l])
    assert (pa.block_size, pa.grid, pa.shape, np.dtype(pa.dtype), pa.pad_value, pa.value_range) == \
           (pb.block_size, pb.grid, pb.shape, np.dtype(pb.dtype), pb.pad_value, pb.value_range)
    sa, sb = pa.distortion_stats, pb.distortion_stats      # the distortion statistics travel with it
    assert (sa is None) == (sb is None)
    if sa is not None:
        for name in ("indptr", "pair", "count", "bmin", "bmax"):
            x, y = getattr(sa, name), getattr(sb, name)
            assert x.dtype == y.dtype and np.array_equal(x, y), name
        assert (sa.n_bins, sa.value_range, sa.data_range, sa.integer, sa.reconstruction, sa.block_size,
                sa.n_blocks, sa.n_levels) == (sb.n_bins, sb.value_range, sb.data_range, sb.integer,
                                              sb.reconstruction, sb.block_size, sb.n_blocks, sb.n_levels)
    for name in ("data", "index", "means", "levels"):
        assert np.array_equal(getattr(a.atlas, name), getattr(b.atlas, name)), name
    assert a.report.counts == b.report.counts and a.report.atlas_shape == b.report.atlas_shape


def files_in(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*")) if folder.exists() else []


# --- hits and location ----------------------------------------------------------------------------------
def test_second_preprocess_hits_the_cache(cache_env):
    vol = make_volume()
    first = run(vol)
    assert not first.cache_hit and first.cache_path is not None
    assert Path(first.cache_path).parent == cache_env and Path(first.cache_path).is_file()
    second = run(vol)
    assert second.cache_hit and second.cache_path == first.cache_path
    assert_same(first, second)
    # identical to a build without the cache
    assert_same(first, run(vol, use_cache=False))
    assert set(second.timings) >= {"metadata", "pack"}


def test_env_var_chooses_the_folder(tmp_path, monkeypatch):
    a, b = tmp_path / "a", tmp_path / "b" / "nested"
    vol = make_volume(seed=1)
    monkeypatch.setenv("MRVIEWER_CACHE", str(a))
    assert cache.cache_dir() == a
    run(vol)
    assert len(files_in(a)) == 1 and files_in(a)[0].endswith(".npz")
    monkeypatch.setenv("MRVIEWER_CACHE", str(b))
    assert cache.cache_dir() == b
    assert not run(vol).cache_hit            # a different folder: a new entry
    assert len(files_in(b)) == 1
    monkeypatch.setenv("MRVIEWER_CACHE", str(a))
    assert run(vol).cache_hit


def test_without_env_var_uses_the_user_cache_dir(monkeypatch):
    monkeypatch.delenv("MRVIEWER_CACHE", raising=False)
    d = cache.cache_dir()
    assert "mrviewer" in str(d) and d.is_absolute()


def test_use_cache_false_writes_nothing(cache_env, capsys):
    vol = make_volume(seed=2)
    res = run(vol, use_cache=False)
    assert not res.cache_hit and res.cache_path is None
    assert not cache_env.exists() or files_in(cache_env) == []
    run(vol)                                  # now cached ...
    entries = files_in(cache_env)
    assert len(entries) == 1
    res = run(vol, use_cache=False)           # ... but use_cache=False neither reads nor writes
    assert not res.cache_hit and files_in(cache_env) == entries


# --- keys -------------------------------------------------------------------------------------------------
def test_fingerprint_depends_on_voxels_geometry_and_block_size():
    vol = make_volume(seed=3)
    v, sp, aff = vol.voxels, vol.spacing, vol.affine
    key = cache.fingerprint(v, sp, aff, 16)
    assert key == cache.fingerprint(v.copy(), tuple(sp), aff.copy(), 16)
    assert re.fullmatch(r"[0-9a-f]{64}", key)
    w = v.copy()
    w[5, 6, 7] += 1
    x = v.reshape(v.shape[1], v.shape[0], v.shape[2])   # same bytes, other shape
    aff2 = aff.copy()
    aff2[0, 3] += 0.5
    others = [cache.fingerprint(v, sp, aff, 8), cache.fingerprint(v, sp, aff, 32),
              cache.fingerprint(w, sp, aff, 16), cache.fingerprint(x, sp, aff, 16),
              cache.fingerprint(v.view(np.uint16), sp, aff, 16),                          # same bytes, other dtype
              cache.fingerprint(v, (0.7, 0.8, 2.0), aff, 16), cache.fingerprint(v, sp, aff2, 16)]
    assert len({key, *others}) == len(others) + 1


def test_other_block_size_or_geometry_is_another_entry(cache_env):
    vol = make_volume(seed=4)
    run(vol, block_size=16)
    r8 = preprocess(vol, tf_bone(), 0.05, PreprocessRequest(block_size=8, progress=False))
    assert not r8.cache_hit and r8.pyramid.block_size == 8
    moved = Volume(vol.voxels, (0.7, 0.8, 3.0), np.diag([0.7, 0.8, 3.0, 1.0]))
    assert not run(moved).cache_hit
    assert len(files_in(cache_env)) == 3
    assert preprocess(vol, tf_bone(), 0.05, PreprocessRequest(block_size=8, progress=False)).cache_hit
    assert run(vol, block_size=16).cache_hit


# --- corruption -------------------------------------------------------------------------------------------
def _damage_truncate(path: Path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _damage_flip_middle(path: Path):
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    for i in range(mid, mid + 64):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def _damage_forge(path: Path):
    """Rewrite a valid zip with one array changed but the old manifest: only the checksums catch it."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["level1"] = arrays["level1"].copy()
    arrays["level1"].flat[0] += 1
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def _damage_empty(path: Path):
    path.write_bytes(b"")


def _damage_manifest(path: Path):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    m = json.loads(bytes(arrays["manifest"]).decode())
    m["version"] = -1
    arrays["manifest"] = np.frombuffer(json.dumps(m).encode(), dtype=np.uint8)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


@pytest.mark.parametrize("damage", [_damage_truncate, _damage_flip_middle, _damage_forge, _damage_empty,
                                    _damage_manifest], ids=["truncated", "flipped", "forged", "empty", "version"])
def test_damaged_entry_is_detected_and_rebuilt(cache_env, capsys, damage):
    vol = make_volume(seed=5)
    good = run(vol)
    path = Path(good.cache_path)
    capsys.readouterr()
    damage(path)
    assert cache.load(cache.fingerprint(vol.voxels, vol.spacing, vol.affine, 16)) is None  # never trusted
    err = capsys.readouterr().err
    assert str(path) in err and "rebuilding" in err
    assert not path.exists()                  # the bad entry is removed
    damage_again = run(vol)                   # a missing entry: plain rebuild
    assert not damage_again.cache_hit
    damage(path)
    rebuilt = run(vol)                        # the pipeline: detected, rebuilt, rewritten
    assert not rebuilt.cache_hit
    assert "rebuilding" in capsys.readouterr().err
    assert_same(good, rebuilt)
    again = run(vol)
    assert again.cache_hit
    assert_same(good, again)
    assert not [n for n in files_in(cache_env) if not n.endswith(".npz") or n.startswith(".tmp")]


def test_flipped_bytes_anywhere_never_load(cache_env, capsys):
    """Damage at several places (zip headers, manifest, array data): load() is None or exact."""
    vol = make_volume(seed=6, shape=(20, 20, 20))
    good = run(vol)
    path = Path(good.cache_path)
    original = path.read_bytes()
    key = cache.fingerprint(vol.voxels, vol.spacing, vol.affine, 16)
    for frac in np.linspace(0.0, 0.999, 23):
        data = bytearray(original)
        i = int(frac * len(data))
        data[i] ^= 0x5A
        path.write_bytes(bytes(data))
        pyr = cache.load(key)
        if pyr is not None:  # the flip hit bytes nothing reads (e.g. zip padding): must still be exact
            np.testing.assert_array_equal(pyr.levels[1], good.pyramid.levels[1])
            np.testing.assert_array_equal(pyr.hist, good.pyramid.hist)
    capsys.readouterr()


# --- atomic writes -----------------------------------------------------------------------------------------
def test_no_temp_files_left_behind(cache_env, monkeypatch):
    for seed in range(3):
        run(make_volume(seed=10 + seed, shape=(20, 17, 33)))
    names = files_in(cache_env)
    assert len(names) == 3 and all(re.fullmatch(r"[0-9a-f]{32}\.npz", n) for n in names)
    # a write that fails half-way leaves no temp file and no entry
    pyr = build_pyramid(make_volume(seed=20).voxels, 16)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError):
        cache.save(pyr, "f" * 64)
    assert files_in(cache_env) == names


def test_unwritable_cache_folder_is_not_fatal(tmp_path, monkeypatch, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("MRVIEWER_CACHE", str(blocker / "sub"))
    monkeypatch.delenv(cache.MAX_GB_ENV, raising=False)
    vol = make_volume(seed=21)
    res = run(vol)
    assert not res.cache_hit and res.cache_path is None and not res.cache_written
    assert res.cache_status.startswith("not written: ") and str(blocker / "sub") in res.cache_status
    assert "MRVIEWER_CACHE" in res.cache_status          # ... and the fix
    err = capsys.readouterr().err
    assert "could not write the cache" in err and str(blocker / "sub") in err
    assert_same(res, run(vol, use_cache=False))          # the pre-processing itself is complete
    again = run(vol)                                     # still nothing cached: honest again
    assert again.cache_status.startswith("not written: ") and not again.cache_hit


def test_entry_is_a_plain_npz_with_manifest(cache_env):
    res = run(make_volume(seed=22))
    with zipfile.ZipFile(res.cache_path) as zf:
        names = set(zf.namelist())
    assert {"manifest.npy", "bmin.npy", "bmax.npy", "bmean.npy", "hist.npy", "level1.npy",
            "dist_indptr.npy", "dist_pair.npy", "dist_count.npy", "cell_indptr.npy", "cell_bin.npy",
            "cell_count.npy"} <= names
    with np.load(res.cache_path, allow_pickle=False) as z:
        m = json.loads(bytes(z["manifest"]).decode())
        assert all(z[k].dtype != object for k in z.files)
    assert m["version"] == cache.FORMAT_VERSION and set(m["sha256"]) == set(names_without(names, "manifest"))


def names_without(names, drop):
    return {n[:-4] for n in names if n[:-4] != drop}


# --- no pickle ----------------------------------------------------------------------------------------------
def test_package_source_never_unpickles():
    root = Path(mrviewer.__file__).resolve().parent
    offenders = []
    for path in sorted(root.rglob("*.py")):
        for no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if "pickle" not in line:
                continue
            code = line.split("#", 1)[0]
            for m in re.finditer(r"allow_pickle\s*=\s*(\w+)", code):
                if m.group(1) != "False":
                    offenders.append(f"{path.name}:{no}: {line.strip()}")
            if re.search(r"\bimport\s+(c?pickle|dill|joblib|shelve)\b|\bfrom\s+(c?pickle|dill)\b|"
                         r"\bpickle\.(loads?|Unpickler)\b|\.load\(\s*[^)]*allow_pickle\s*=\s*True", code):
                offenders.append(f"{path.name}:{no}: {line.strip()}")
    assert not offenders, "\n".join(offenders)
    # and the cache's np.load passes allow_pickle=False explicitly
    src = (root / "preprocess" / "cache.py").read_text(encoding="utf-8")
    loads = re.findall(r"np\.load\(([^)]*)\)", src)
    assert loads and all("allow_pickle=False" in a for a in loads)


# --- edited manifests ----------------------------------------------------------------------------------------
def _edit(path: Path, mutate, reseal: str = "all"):
    """Rewrite the entry with ``mutate(manifest, arrays)`` applied.

    ``reseal``: "all" recomputes every array checksum (from the arrays now present) and the
    manifest's own checksum, so that only the structural validation can catch the edit;
    "digest" recomputes only the manifest checksum; "none" leaves both stale.
    """
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    m = json.loads(bytes(arrays.pop("manifest")).decode())
    mutate(m, arrays)
    if reseal == "all" and isinstance(m.get("sha256"), dict):
        m["sha256"] = {k: cache_entry.array_sha(a) for k, a in arrays.items()}
    if reseal in ("all", "digest"):
        m["manifest_sha256"] = cache_entry.manifest_digest(m)
    blob = m if isinstance(m, bytes) else json.dumps(m).encode()
    with open(path, "wb") as f:
        np.savez(f, manifest=np.frombuffer(blob, dtype=np.uint8), **arrays)


def _set(name, value):
    return lambda m, a: m.__setitem__(name, value)


def _swap_one_block(m, a):
    """Swap bmin and bmax of one inner block (the value range stays the blocks' range)."""
    bmin, bmax = a["bmin"].copy(), a["bmax"].copy()
    b = int(np.flatnonzero((bmin > bmin.min()) & (bmax < bmax.max()) & (bmin < bmax))[0])
    bmin[b], bmax[b] = bmax[b], bmin[b]
    a["bmin"], a["bmax"] = bmin, bmax


EDITS = {
    # name: (mutation, reseal, substring of the reason on stderr)
    "grid-doubled": (lambda m, a: m.__setitem__("grid", [2 * g for g in m["grid"]]), "all", "does not cover shape"),
    "grid-doubled-unsealed": (lambda m, a: m.__setitem__("grid", [2 * g for g in m["grid"]]), "none",
                              "manifest checksum"),
    "shape-doubled-regridded": (lambda m, a: (m.__setitem__("shape", [2 * s for s in m["shape"]]),
                                              m.__setitem__("grid", [-(-s // 16) for s in m["shape"]])),
                                "all", "array 'bmin'"),
    "block-size-0": (_set("block_size", 0), "all", "power of two"),
    "block-size-negative": (_set("block_size", -16), "all", "power of two"),
    "block-size-huge": (_set("block_size", 2 ** 40), "all", "power of two"),
    "block-size-not-pow2": (_set("block_size", 12), "all", "power of two"),
    "block-size-32": (_set("block_size", 32), "all", "does not cover shape"),
    "block-size-8-regridded": (lambda m, a: (m.__setitem__("block_size", 8),
                                             m.__setitem__("grid", [-(-s // 8) for s in m["shape"]])), "all",
                               "needs"),
    "block-size-float": (_set("block_size", 16.0), "all", "'block_size'"),
    "block-size-bool": (_set("block_size", True), "all", "'block_size'"),
    "grid-string": (_set("grid", "3,3,4"), "all", "'grid'"),
    "grid-two-numbers": (_set("grid", [3, 3]), "all", "'grid'"),
    "shape-floats": (lambda m, a: m.__setitem__("shape", [float(s) for s in m["shape"]]), "all", "'shape'"),
    "shape-zero": (lambda m, a: m.__setitem__("shape", [0, *m["shape"][1:]]), "all", "'shape'"),
    "level-dtype-changed": (_set("dtype", "<i4"), "all", "level dtype"),
    "both-dtypes-changed": (lambda m, a: (m.__setitem__("dtype", "<i4"), m.__setitem__("volume_dtype", "<i4")),
                            "all", "array 'bmin'"),
    "dtype-object": (lambda m, a: (m.__setitem__("dtype", "|O"), m.__setitem__("volume_dtype", "|O")), "all",
                     "not a real scalar"),
    "dtype-bogus": (_set("volume_dtype", "bogus"), "all", "dtype"),
    "dtype-number": (_set("dtype", 3), "all", "'dtype'"),
    "field-missing": (lambda m, a: m.pop("value_range"), "all", "lacks ['value_range']"),
    "sha-missing": (lambda m, a: m.pop("sha256"), "all", "lacks ['sha256']"),
    "field-extra": (_set("comment", "hello"), "all", "unknown fields ['comment']"),
    "version-string": (_set("version", "2"), "all", "'version'"),
    "version-old": (_set("version", 1), "all", "format version 1"),
    "key-other": (_set("key", "0" * 64), "all", "key mismatch"),
    "pad-value-string": (_set("pad_value", "min"), "all", "'pad_value'"),
    "pad-value-wrong": (lambda m, a: m.__setitem__("pad_value", m["pad_value"] + 1), "all", "pad value"),
    "value-range-reversed": (lambda m, a: m.__setitem__("value_range", m["value_range"][::-1]), "all", "reversed"),
    "value-range-shifted": (lambda m, a: (m.__setitem__("value_range", [m["value_range"][0], 1e9])), "all",
                            "not the blocks' range"),
    "value-range-one-number": (lambda m, a: m.__setitem__("value_range", m["value_range"][:1]), "all",
                               "two numbers"),
    "value-range-strings": (_set("value_range", ["a", "b"]), "all", "two numbers"),
    "value-range-null": (_set("value_range", None), "all", "'value_range'"),
    "array-truncated": (lambda m, a: a.__setitem__("level1", a["level1"].ravel()[:-8]), "all", "array 'level1'"),
    "array-truncated-unsealed": (lambda m, a: a.__setitem__("level1", a["level1"].ravel()[:-8]), "digest",
                                 "array 'level1'"),
    "array-dropped": (lambda m, a: a.pop("level2"), "all", "manifest lists arrays"),
    "array-dropped-kept-in-manifest": (lambda m, a: a.pop("level2"), "digest", "entry holds arrays"),
    "array-extra": (lambda m, a: a.__setitem__("level9", np.zeros(3, np.int16)), "all", "manifest lists arrays"),
    "array-extra-unlisted": (lambda m, a: a.__setitem__("junk", np.zeros(3, np.int16)), "digest",
                             "entry holds arrays"),
    "level-reshaped": (lambda m, a: a.__setitem__("level1", a["level1"].reshape(len(a["level1"]), 4, 8, 16)), "all",
                       "array 'level1'"),
    "levels-swapped": (lambda m, a: a.update(level1=a["level2"], level2=a["level1"]), "all", "array 'level1'"),
    "level-dtype-array": (lambda m, a: a.__setitem__("level3", a["level3"].astype(np.int32)), "all",
                          "array 'level3'"),
    "hist-narrow": (lambda m, a: a.__setitem__("hist", a["hist"][:, :64].copy()), "all", "array 'hist'"),
    "hist-wide": (lambda m, a: a.__setitem__("hist", np.concatenate([a["hist"], a["hist"]], axis=1)), "all",
                  "array 'hist'"),
    "bmean-float64": (lambda m, a: a.__setitem__("bmean", a["bmean"].astype(np.float64)), "all", "array 'bmean'"),
    "bmin-short": (lambda m, a: a.__setitem__("bmin", a["bmin"][:-1].copy()), "all", "array 'bmin'"),
    "bmin-above-bmax": (_swap_one_block, "all", "minimum exceeds"),
    "sha-not-hex": (lambda m, a: m["sha256"].__setitem__("bmin", "xyz"), "digest", "checksum strings"),
    "manifest-emptied": (lambda m, a: (m.clear(), m.__setitem__("x", 1)), "none", "lacks"),
}


def _dist_level0(m, a):
    """Give a block's level-0 row the pairs of its level-1 row: a valid row pointer, but D[b, 0] != 0."""
    ip = a["dist_indptr"].copy()
    L = int(np.log2(m["block_size"])) + 1
    b = int(np.flatnonzero(ip[1::L][:len(ip) // L] < ip[2::L][:len(ip) // L])[0])   # a block with level-1 pairs
    ip[b * L + 1] = ip[b * L + 2]
    a["dist_indptr"] = ip


def _cell_empty_row(m, a):
    """Give cell 0's pairs to cell 1: a row pointer over all pairs, but one cell without voxels."""
    ip = a["cell_indptr"].copy()
    ip[1] = 0
    a["cell_indptr"] = ip


def _dist_first(name, f):
    def mutate(m, a):
        x = a[name].copy()
        x[0] = f(x[0], m)
        a[name] = x
    return mutate


# the distortion statistics (mrviewer.preprocess.lod.statistics): resealed, so that only the structure can tell
EDITS.update({
    "dist-dropped": (lambda m, a: a.pop("dist_pair"), "all", "manifest lists arrays"),
    "dist-dropped-kept-in-manifest": (lambda m, a: a.pop("dist_count"), "digest", "entry holds arrays"),
    "dist-manifest-null": (lambda m, a: m.__setitem__("distortion", None), "all", "manifest lists arrays"),
    "dist-manifest-missing": (lambda m, a: m.pop("distortion"), "all", "lacks ['distortion']"),
    "dist-manifest-list": (lambda m, a: m.__setitem__("distortion", [1]), "all", "'distortion' is not"),
    "dist-field-extra": (lambda m, a: m["distortion"].__setitem__("x", 1), "all", "'distortion' has fields"),
    "dist-bins-1": (lambda m, a: m["distortion"].__setitem__("n_bins", 1), "all", "n_bins"),
    "dist-bins-float": (lambda m, a: m["distortion"].__setitem__("n_bins", 256.0), "all", "n_bins"),
    "dist-reconstruction": (lambda m, a: m["distortion"].__setitem__("reconstruction", "cubic"), "all",
                            "reconstruction"),
    "dist-range-outside": (lambda m, a: m["distortion"].__setitem__("value_range", [-5000, 0]), "all",
                           "not within"),
    "dist-nnz": (lambda m, a: m["distortion"].__setitem__("nnz", m["distortion"]["nnz"] + 1), "all",
                 "array 'dist_pair'"),
    "dist-count-dtype": (lambda m, a: a.__setitem__("dist_count", a["dist_count"].astype(np.uint32)), "all",
                         "array 'dist_count'"),
    "dist-indptr-short": (lambda m, a: a.__setitem__("dist_indptr", a["dist_indptr"][:-1].copy()), "all",
                          "array 'dist_indptr'"),
    "dist-count-forged": (_dist_first("dist_count", lambda v, m: v + 1), "digest", "checksum mismatch in 'dist_count'"),
    "dist-count-zero": (_dist_first("dist_count", lambda v, m: 0), "all", "zero count"),
    "dist-count-huge": (_dist_first("dist_count", lambda v, m: 60000), "all", "more voxels than a block"),
    "dist-pair-diagonal": (_dist_first("dist_pair", lambda v, m: (v // m["distortion"]["n_bins"]) *
                                       (m["distortion"]["n_bins"] + 1)), "all", "not i < j"),
    "dist-indptr-start": (_dist_first("dist_indptr", lambda v, m: 1), "all", "row pointer"),
    "dist-level0": (_dist_level0, "all", "level 0"),
    # the cells' value histograms (the visibility's mean extinction)
    "cell-level": (lambda m, a: m["distortion"].__setitem__("cell_level", 2), "all", "'distortion.cell_level'"),
    "cell-nnz": (lambda m, a: m["distortion"].__setitem__("cell_nnz", m["distortion"]["cell_nnz"] - 1), "all",
                 "array 'cell_bin'"),
    "cell-count-forged": (_dist_first("cell_count", lambda v, m: v + 1), "digest",
                          "checksum mismatch in 'cell_count'"),
    "cell-count-sum": (_dist_first("cell_count", lambda v, m: v + 1), "all", "every voxel of each cell"),
    "cell-indptr-empty-row": (_cell_empty_row, "all", "'cell_indptr'"),
})


def _manifest_replace(raw: bytes):
    """Mutation replacing the whole manifest blob (not a JSON object / not JSON / not bytes)."""
    def mutate(path: Path):
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["manifest"] = np.frombuffer(raw, dtype=np.uint8) if isinstance(raw, bytes) else raw
        with open(path, "wb") as f:
            np.savez(f, **arrays)
    return mutate


BLOBS = {
    "manifest-json-array": (_manifest_replace(b"[1, 2, 3]"), "not a JSON object"),
    "manifest-garbage": (_manifest_replace(b"\xff\xfe not json"), "codec"),
    "manifest-int16": (_manifest_replace(np.arange(10, dtype=np.int16)), "not JSON bytes"),
    "manifest-dropped": (lambda p: _drop_manifest(p), "no manifest"),
}


def _drop_manifest(path: Path):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "manifest"}
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def _key(vol, block_size=16):
    return cache.fingerprint(vol.voxels, vol.spacing, vol.affine, block_size)


def _check_detected_and_rebuilt(cache_env, capsys, vol, damage, reason, *, with_volume=False):
    good = run(vol)
    assert good.cache_status == "written"
    path = Path(good.cache_path)
    capsys.readouterr()
    damage(path)
    kw = dict(shape=vol.voxels.shape, dtype=vol.voxels.dtype, block_size=16) if with_volume else {}
    assert cache.load(_key(vol), **kw) is None             # never trusted, no exception
    err = capsys.readouterr().err
    assert str(path) in err and "rebuilding" in err and reason in err, err
    assert not path.exists()                               # deleted
    damage_target = run(vol)                               # a plain miss: rebuilt and written
    assert damage_target.cache_status == "written" and Path(damage_target.cache_path) == path
    damage(path)
    rebuilt = run(vol)                                     # through the pipeline: detected, rebuilt
    assert not rebuilt.cache_hit and rebuilt.cache_status == "written"
    err = capsys.readouterr().err   # the pipeline passes the volume too: its checks may name another reason
    assert f"cache entry {path} is invalid" in err and "rebuilding" in err
    assert_same(good, rebuilt)
    again = run(vol)
    assert again.cache_hit and again.cache_status == "hit"
    assert_same(good, again)
    assert files_in(cache_env) == [path.name]


@pytest.mark.parametrize("name", list(EDITS))
def test_edited_manifest_is_detected_and_rebuilt(cache_env, capsys, name):
    mutate, reseal, reason = EDITS[name]
    _check_detected_and_rebuilt(cache_env, capsys, make_volume(seed=30), lambda p: _edit(p, mutate, reseal), reason)


@pytest.mark.parametrize("name", list(BLOBS))
def test_replaced_manifest_is_detected_and_rebuilt(cache_env, capsys, name):
    damage, reason = BLOBS[name]
    _check_detected_and_rebuilt(cache_env, capsys, make_volume(seed=31), damage, reason)


@pytest.mark.parametrize("field,value,reason", [
    ("shape", lambda s: [s[0] - 1, *s[1:]], "not the volume's"),     # same grid: only the volume can tell
    ("volume_dtype", lambda s: ">i2", "not the volume's"),              # big-endian int16: consistent in itself
])
def test_manifest_consistent_in_itself_but_not_with_the_volume(cache_env, capsys, field, value, reason):
    vol = make_volume(seed=32)

    def mutate(m, a):
        m[field] = value(m[field])
        if field == "volume_dtype":
            m["dtype"] = ">i2"
            for k in a:
                if k != "bmean" and k != "hist":
                    a[k] = a[k].astype(">i2")

    _check_detected_and_rebuilt(cache_env, capsys, vol, lambda p: _edit(p, mutate), reason, with_volume=True)


def test_a_directory_in_place_of_the_entry_is_a_miss_and_not_written(cache_env, capsys):
    vol = make_volume(seed=33)
    cache_env.mkdir(parents=True)
    cache.entry_path(_key(vol)).mkdir()
    res = run(vol)
    assert not res.cache_hit and res.cache_path is None
    assert res.cache_status.startswith("not written: ") and str(cache_env) in res.cache_status
    assert files_in(cache_env) == [cache.entry_path(_key(vol)).name]   # no temp file left
    assert_same(res, run(vol, use_cache=False))


# --- honest write status ----------------------------------------------------------------------------------------
def test_cache_status_hit_written_off(cache_env):
    vol = make_volume(seed=40)
    first, second = run(vol), run(vol)
    assert (first.cache_status, first.cache_written, first.cache_hit) == ("written", True, False)
    assert (second.cache_status, second.cache_written, second.cache_hit) == ("hit", False, True)
    off = run(vol, use_cache=False)
    assert (off.cache_status, off.cache_written, off.cache_path) == ("off", False, None)
    given = run(vol, pyramid=first.pyramid)
    assert given.cache_status == "off" and not given.cache_hit


def test_disk_full_is_not_fatal_and_says_why(cache_env, monkeypatch, capsys):
    vol = make_volume(seed=41)
    run(make_volume(seed=42))                                # an older entry, untouched by the failure
    before = files_in(cache_env)

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", full)
    res = run(vol)
    assert res.cache_status.startswith("not written: ") and "No space left on device" in res.cache_status
    assert str(cache_env) in res.cache_status and not res.cache_written and res.cache_path is None
    assert "could not write the cache" in capsys.readouterr().err
    assert files_in(cache_env) == before                     # no temp file, no entry
    monkeypatch.undo()
    monkeypatch.setenv("MRVIEWER_CACHE", str(cache_env))
    assert_same(res, run(vol))                               # and a later run writes it


def test_entry_larger_than_the_limit_is_not_written(cache_env, monkeypatch):
    older = run(make_volume(seed=43))
    monkeypatch.setenv(cache.MAX_GB_ENV, "0.000001")        # 1000 bytes
    writes = []
    savez = np.savez
    monkeypatch.setattr(np, "savez", lambda *a, **k: (writes.append(1), savez(*a, **k)))
    res = run(make_volume(seed=44))
    assert res.cache_status.startswith("not written: ") and "alone exceeds the cache limit" in res.cache_status
    assert cache.MAX_GB_ENV in res.cache_status and res.cache_path is None
    assert writes == []                                      # known from the array sizes: not even tried
    assert files_in(cache_env) == [Path(older.cache_path).name]   # nothing written, nothing evicted
    # should the size estimate fall short, the written entry is measured, removed and reported all the same
    monkeypatch.setattr(cache, "_ARRAY_OVERHEAD", -10 ** 6)
    res = run(make_volume(seed=44))
    assert writes == [1] and res.cache_status.startswith("not written: ") and "alone exceeds" in res.cache_status
    assert files_in(cache_env) == [Path(older.cache_path).name]


# --- size limit and LRU eviction ----------------------------------------------------------------------------------
def test_limit_from_the_environment(monkeypatch):
    monkeypatch.delenv(cache.MAX_GB_ENV, raising=False)
    assert cache.max_bytes() == 4_000_000_000 == int(cache.DEFAULT_MAX_GB * 1e9)
    monkeypatch.setenv(cache.MAX_GB_ENV, " ")
    assert cache.max_bytes() == 4_000_000_000
    monkeypatch.setenv(cache.MAX_GB_ENV, "0.5")
    assert cache.max_bytes() == 500_000_000
    monkeypatch.setenv(cache.MAX_GB_ENV, "20")
    assert cache.max_bytes() == 20_000_000_000


@pytest.mark.parametrize("bad", ["abc", "0", "-1", "nan", "inf", "4GB"])
def test_bad_limit_is_a_clear_input_error(cache_env, monkeypatch, bad):
    monkeypatch.setenv(cache.MAX_GB_ENV, bad)
    with pytest.raises(InputError, match=cache.MAX_GB_ENV) as e:
        cache.max_bytes()
    assert repr(bad) in str(e.value) and "unset it" in str(e.value)
    import mrviewer.preprocess.pipeline as pipeline
    built = []
    monkeypatch.setattr(pipeline, "build_pyramid", lambda *a, **k: built.append(1))
    with pytest.raises(InputError, match=cache.MAX_GB_ENV):   # before any work
        run(make_volume(seed=45, shape=(8, 8, 8)))
    assert built == []
    with pytest.raises(InputError, match=cache.MAX_GB_ENV):
        cache.info()


def _entries(folder: Path) -> set[str]:
    return {p.name for p in folder.glob("*.npz") if not p.name.startswith(".")}


def _age(path: Path, seconds_ago: float):
    t = time.time() - seconds_ago
    os.utime(path, (t, t))


def test_lru_eviction_order(cache_env, monkeypatch):
    vols = [make_volume(seed=50 + i) for i in range(5)]
    paths = [Path(run(v).cache_path) for v in vols[:4]]      # A, B, C, D
    sizes = [p.stat().st_size for p in paths]
    # same shape: about the same size (the sparse distortion statistics vary a few % with the data;
    # the eviction below needs only 4 * min > 3.5 * max)
    assert max(sizes) - min(sizes) < 0.05 * min(sizes)
    for i, p in enumerate(paths):                            # A used longest ago ... D most recently
        _age(p, 400 - 100 * i)
    mtime_a = paths[0].stat().st_mtime
    assert run(vols[0]).cache_hit                            # a hit on A makes it the most recent
    assert paths[0].stat().st_mtime > mtime_a + 300
    # room for 3.5 entries: writing E must evict B and C (the least recently used), keep A, D, E
    monkeypatch.setenv(cache.MAX_GB_ENV, repr(3.5 * max(sizes) / 1e9))
    e = run(vols[4])
    assert e.cache_status == "written"
    assert _entries(cache_env) == {paths[0].name, paths[3].name, Path(e.cache_path).name}
    assert run(vols[1]).cache_status == "written"            # B comes back: D is now the oldest
    assert _entries(cache_env) == {paths[0].name, Path(e.cache_path).name, paths[1].name}


def test_the_entry_just_written_is_never_evicted(cache_env, monkeypatch):
    vols = [make_volume(seed=60 + i) for i in range(3)]
    old = [Path(run(v).cache_path) for v in vols[:2]]
    for i, p in enumerate(old):
        _age(p, -1000 - i)                                   # even "newer" (future mtime) entries go first
    size = old[0].stat().st_size
    monkeypatch.setenv(cache.MAX_GB_ENV, repr(1.5 * size / 1e9))
    res = run(vols[2])
    assert res.cache_status == "written" and _entries(cache_env) == {Path(res.cache_path).name}


def test_temp_files_young_kept_stale_deleted_others_untouched(cache_env):
    cache_env.mkdir(parents=True)
    young, stale = cache_env / ".tmp-young1.npz", cache_env / ".tmp-stale1.npz"
    young.write_bytes(b"x" * 100)
    stale.write_bytes(b"y" * 100)
    _age(stale, cache.STALE_TEMP_SECONDS + 60)
    _age(young, cache.STALE_TEMP_SECONDS - 60)
    others = [cache_env / "notes.txt", cache_env / "abc.npz", cache_env / ("A" * 32 + ".npz")]
    for p in others:
        p.write_text("not mine")
        _age(p, 10 ** 6)
    res = run(make_volume(seed=70))
    assert res.cache_status == "written"
    assert young.exists() and not stale.exists() and all(p.exists() for p in others)
    inf = cache.info()
    assert inf.n_entries == 1 and inf.temp_files == 1 and inf.temp_bytes == 100
    assert "1 temporary file" in inf.summary()


# --- info and clear ------------------------------------------------------------------------------------------------
def test_info_lists_entries_most_recent_first(cache_env, monkeypatch):
    empty = cache.info()
    assert empty.folder == cache_env and empty.entries == [] and empty.total_bytes == 0
    assert empty.limit_bytes == 4_000_000_000 and str(cache_env) in empty.summary()
    paths = [Path(run(make_volume(seed=80 + i)).cache_path) for i in range(3)]
    for i, p in enumerate(paths):
        _age(p, 1000 - 100 * i)
    monkeypatch.setenv(cache.MAX_GB_ENV, "0.25")
    inf = cache.info()
    assert inf.folder == cache_env and inf.n_entries == 3 and inf.limit_bytes == 250_000_000
    assert [e.path for e in inf.entries] == paths[::-1]
    assert [e.key for e in inf.entries] == [p.stem for p in paths[::-1]]
    assert [e.size for e in inf.entries] == [p.stat().st_size for p in paths[::-1]]
    assert inf.total_bytes == sum(p.stat().st_size for p in paths)
    assert all(abs(e.last_used - e.path.stat().st_mtime) < 1e-6 for e in inf.entries)
    text = inf.summary()
    assert str(cache_env) in text and "250.00 MB limit" in text and cache.MAX_GB_ENV in text
    assert all(p.stem in text for p in paths)
    assert time.strftime("%Y-%m-%d", time.localtime(inf.entries[0].last_used)) in text


def test_clear_removes_entries_and_stale_temps_only(cache_env):
    assert cache.clear() == (0, 0)                           # no folder yet
    paths = [Path(run(make_volume(seed=90 + i)).cache_path) for i in range(2)]
    young, stale = cache_env / ".tmp-young2.npz", cache_env / ".tmp-stale2.npz"
    young.write_bytes(b"a" * 10)
    stale.write_bytes(b"b" * 30)
    _age(stale, cache.STALE_TEMP_SECONDS + 60)
    mine_not = cache_env / "readme.txt"
    mine_not.write_text("keep")
    expected = sum(p.stat().st_size for p in paths) + 30
    assert cache.clear() == (2, expected)
    assert sorted(files_in(cache_env)) == sorted([young.name, mine_not.name])
    assert cache.info().n_entries == 0 and cache.clear() == (0, 0)
    assert run(make_volume(seed=90)).cache_status == "written"   # and the cache works on


def test_invalid_entry_replaced_meanwhile_is_not_deleted(cache_env, monkeypatch, capsys):
    """A reader that finds an invalid entry deletes it only if no writer has replaced it meanwhile."""
    vol = make_volume(seed=100)
    path = Path(run(vol).cache_path)
    good_bytes = path.read_bytes()
    _edit(path, EDITS["grid-doubled"][0])
    validate = cache_entry.validate_manifest

    def racing(*a, **k):                                     # a concurrent writer lands a good entry now
        tmp = path.with_name(".tmp-race.npz")
        tmp.write_bytes(good_bytes)
        os.replace(tmp, path)
        return validate(*a, **k)

    monkeypatch.setattr(cache_entry, "validate_manifest", racing)
    assert cache.load(_key(vol)) is None                     # this reader saw the bad entry ...
    assert "does not cover shape" in capsys.readouterr().err
    assert path.read_bytes() == good_bytes                   # ... and left the new one alone
    monkeypatch.setattr(cache_entry, "validate_manifest", validate)
    assert run(vol).cache_hit
