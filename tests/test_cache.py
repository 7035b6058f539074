"""Fingerprint cache of the pre-processing (thesis section 5.2): hits, location, corruption, atomicity."""
from __future__ import annotations

import json
import re
from pathlib import Path
import zipfile

import numpy as np
import pytest

import mrviewer
from mrviewer import cache
from mrviewer.blocking import build_pyramid
from mrviewer.pipeline import preprocess
from mrviewer.transfer import TransferFunction
from mrviewer.volume import Volume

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


@pytest.fixture
def cache_env(tmp_path, monkeypatch):
    folder = tmp_path / "cache"
    monkeypatch.setenv("MRVIEWER_CACHE", str(folder))
    return folder


def run(vol, **kw):
    return preprocess(vol, tf_bone(), 0.05, progress=False, **kw)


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
    r8 = preprocess(vol, tf_bone(), 0.05, block_size=8, progress=False)
    assert not r8.cache_hit and r8.pyramid.block_size == 8
    moved = Volume(vol.voxels, (0.7, 0.8, 3.0), np.diag([0.7, 0.8, 3.0, 1.0]))
    assert not run(moved).cache_hit
    assert len(files_in(cache_env)) == 3
    assert preprocess(vol, tf_bone(), 0.05, block_size=8, progress=False).cache_hit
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
    res = run(make_volume(seed=21))
    assert not res.cache_hit and res.cache_path is None
    assert "could not write the cache" in capsys.readouterr().err


def test_entry_is_a_plain_npz_with_manifest(cache_env):
    res = run(make_volume(seed=22))
    with zipfile.ZipFile(res.cache_path) as zf:
        names = set(zf.namelist())
    assert {"manifest.npy", "bmin.npy", "bmax.npy", "bmean.npy", "hist.npy", "level1.npy"} <= names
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
    src = (root / "cache.py").read_text(encoding="utf-8")
    loads = re.findall(r"np\.load\(([^)]*)\)", src)
    assert loads and all("allow_pickle=False" in a for a in loads)
