"""Fingerprint cache of the TF-independent pre-processing (thesis section 5.2).

The block pyramid (levels >= 1) and the block meta-data are written once per volume and
loaded on later runs; LOD selection and packing depend on the TF and are recomputed.

* Key: SHA-256 over the voxel bytes, shape, dtype, spacing, affine, block size, histogram
  bins and :data:`FORMAT_VERSION`.
* Entry: one uncompressed ``.npz`` (``np.load(..., allow_pickle=False)``: no pickle) with a
  JSON manifest holding the SHA-256 of every array; an entry whose manifest or checksums
  do not match (truncated, corrupt, written by another version) is deleted and rebuilt.
* Writes go to a temporary file in the cache folder, fsync, then ``os.replace``: readers
  never see half an entry.
* Location: ``$MRVIEWER_CACHE`` or the platform's user cache folder.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
import hashlib
import json
import os
from pathlib import Path
import sys
import tempfile

import numpy as np

from .blocking import N_BINS, BlockPyramid

FORMAT_VERSION = 1


def cache_dir() -> Path:
    env = os.environ.get("MRVIEWER_CACHE")
    if env:
        return Path(env)
    import platformdirs
    return Path(platformdirs.user_cache_dir("mrviewer"))


def _hash_bytes(buf: memoryview, workers: int = 4) -> bytes:
    """SHA-256 of ``buf`` in parallel chunks (hashlib releases the GIL), combined by a final hash."""
    n = len(buf)
    if n < 1 << 24:
        return hashlib.sha256(buf).digest()
    step = -(-n // workers)
    parts = [buf[i:i + step] for i in range(0, n, step)]
    with ThreadPoolExecutor(len(parts)) as ex:
        digests = list(ex.map(lambda p: hashlib.sha256(p).digest(), parts))
    return hashlib.sha256(b"".join(digests)).digest()


def fingerprint(voxels: np.ndarray, spacing, affine, block_size: int) -> str:
    """Cache key of a volume's pre-processing (hex string)."""
    arr = np.ascontiguousarray(voxels)
    h = hashlib.sha256()
    h.update(_hash_bytes(memoryview(arr).cast("B")))
    meta = {"shape": list(arr.shape), "dtype": arr.dtype.str, "spacing": [round(float(s), 9) for s in spacing],
            "affine": [round(float(v), 9) for v in np.asarray(affine).ravel()], "block": int(block_size),
            "bins": N_BINS, "version": FORMAT_VERSION}
    h.update(json.dumps(meta, sort_keys=True).encode())
    return h.hexdigest()


def _arrays(pyr: BlockPyramid) -> dict[str, np.ndarray]:
    arrays = {"bmin": pyr.bmin, "bmax": pyr.bmax, "bmean": pyr.bmean, "hist": pyr.hist}
    arrays.update({f"level{l}": a for l, a in pyr.levels.items()})
    return arrays


def entry_path(key: str) -> Path:
    return cache_dir() / f"{key[:32]}.npz"


def save(pyr: BlockPyramid, key: str) -> Path:
    """Write the pyramid atomically; returns the entry's path."""
    folder = cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    arrays = _arrays(pyr)
    manifest = {
        "key": key, "version": FORMAT_VERSION, "block_size": pyr.block_size, "grid": list(pyr.grid),
        "shape": list(pyr.shape), "dtype": np.dtype(pyr.dtype).str, "pad_value": pyr.pad_value,
        "value_range": list(pyr.value_range),
        "sha256": {k: hashlib.sha256(np.ascontiguousarray(a).data).hexdigest() for k, a in arrays.items()},
    }
    path = entry_path(key)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, manifest=np.frombuffer(json.dumps(manifest).encode(), dtype=np.uint8), **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


def load(key: str) -> BlockPyramid | None:
    """The cached pyramid for ``key``, or None (missing, or corrupt: then the entry is removed)."""
    path = entry_path(key)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            manifest = json.loads(bytes(z["manifest"]).decode())
            if manifest.get("key") != key or manifest.get("version") != FORMAT_VERSION:
                raise ValueError("key or version mismatch")
            arrays = {k: z[k] for k in manifest["sha256"]}
        for k, a in arrays.items():
            if hashlib.sha256(np.ascontiguousarray(a).data).hexdigest() != manifest["sha256"][k]:
                raise ValueError(f"checksum mismatch in '{k}'")
        levels = {int(k[5:]): a for k, a in arrays.items() if k.startswith("level")}
        return BlockPyramid(block_size=int(manifest["block_size"]), grid=tuple(manifest["grid"]),
                            shape=tuple(manifest["shape"]), dtype=np.dtype(manifest["dtype"]),
                            pad_value=float(manifest["pad_value"]), value_range=tuple(manifest["value_range"]),
                            levels=levels, bmin=arrays["bmin"], bmax=arrays["bmax"], bmean=arrays["bmean"],
                            hist=arrays["hist"])
    except Exception as exc:  # corrupt / truncated / foreign entry: never trusted
        print(f"mrviewer: cache entry {path} is unreadable ({exc}); rebuilding it", file=sys.stderr)
        try:
            path.unlink()
        except OSError:
            pass
        return None
