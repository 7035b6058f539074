"""Fingerprint cache of the TF-independent pre-processing (thesis section 5.2).

Owns the ``.npz`` cache: the fingerprint key, saving, loading, the size limit and LRU eviction, ``info`` and
``clear`` (the folder's names and scan are :mod:`.cache_folder`'s, an entry's contents
:mod:`.cache_entry`'s).

The block pyramid (levels >= 1) and the block meta-data are written once per volume and
loaded on later runs; LOD selection and packing depend on the TF and are recomputed.

* Key: SHA-256 over the voxel bytes, shape, dtype, spacing, affine, block size, histogram
  bins and :data:`FORMAT_VERSION`.
* Entry: one uncompressed ``.npz`` (``np.load(..., allow_pickle=False)``: no pickle) named
  after the first 32 hex digits of the key, with a JSON manifest holding the SHA-256 of
  every array and of the manifest itself.
* Validation on load (:func:`load`): an entry is used only when the bytes *and* the manifest
  are right: every field present with its JSON type and no other field, the manifest's own
  checksum, key and version, block size a power of two in 2..256, grid = the blocks
  covering the shape, the level dtype following from the volume dtype, exactly the arrays
  the block size calls for (``bmin``, ``bmax``, ``bmean``, ``hist``, ``level1`` ..
  ``level{log2(block_size)-1}``, and when the manifest's ``distortion`` object describes them the
  distortion statistics ``dist_indptr``, ``dist_pair``, ``dist_count``: see
  :mod:`mrviewer.preprocess.lod.statistics`) with exactly their shapes and dtypes, every array's
  checksum, value range = (min of ``bmin``, max of ``bmax``), pad value = its minimum, and,
  when the caller passes them, the volume's own shape, dtype and block size; the statistics'
  structure (a row pointer from 0 to the stored pairs, nothing at level 0, pairs i < j < bins,
  counts >= 1 and at most a block's voxels per row). Anything else
  (truncated, corrupt, edited, written by another version) is reported on stderr, treated
  as a miss, deleted and rebuilt; :func:`load` never raises for a bad entry.
* Writes go to a temporary file ``.tmp-*.npz`` in the cache folder, fsync, then
  ``os.replace``: readers never see half an entry. :func:`save` raises
  :class:`CacheWriteError` (an ``OSError``) naming the folder and the fix when the entry
  cannot be written.
* Size limit: ``$MRVIEWER_CACHE_MAX_GB`` gigabytes (10^9 bytes, a positive number, decimals
  allowed; default :data:`DEFAULT_MAX_GB` = 4). Least recently used eviction: a hit touches
  the entry's modification time, and after each write the entries used longest ago are
  deleted until the total fits. The entry just written is never evicted; one that alone
  exceeds the limit is not written at all (:class:`CacheWriteError` says so). Temporary
  files of concurrent writers are left alone while young and deleted once older than
  :data:`STALE_TEMP_SECONDS`. Only files named like entries or temporary files are ever
  deleted, whatever else the folder holds.
* Location: ``$MRVIEWER_CACHE`` or the platform's user cache folder. The folder's file names, its scan and
  the removal of an entry are :mod:`mrviewer.preprocess.cache_folder`'s, shared with the brick stores.
* For ``mrviewer cache info|clear``: :func:`info` (a :class:`CacheInfo` with ``summary()``)
  and :func:`clear`.
* Volumes larger than memory have a Zarr brick store instead (:mod:`mrviewer.preprocess.brick_store`),
  ``bricks/<key[:32]>.zarr`` (:func:`brick_path`): same key; eviction, info and clear count them by
  their files' bytes and remove them whole (``bricks/.tmp-*.zarr``: their temporary folders).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
import hashlib
import json
import math
import os
from pathlib import Path
import sys
import tempfile
import time

import numpy as np

from .blocking import N_BINS, BlockPyramid
from .cache_entry import (FORMAT_VERSION, BadEntry, array_sha, distortion_manifest, entry_arrays,
                          manifest_digest, read_entry)
from .cache_folder import BRICKS, CacheWriteError, cache_dir, remove_entry, scan_folder
from ..errors import InputError


#: Environment variable of the size limit, in gigabytes (10^9 bytes).
MAX_GB_ENV = "MRVIEWER_CACHE_MAX_GB"
#: Size limit when ``$MRVIEWER_CACHE_MAX_GB`` is not set.
DEFAULT_MAX_GB = 4.0
#: A temporary file untouched for this long belongs to a writer that died: deleted.
STALE_TEMP_SECONDS = 3600.0

#: Zip and .npy header bytes per array, on top of the data, and the manifest with its headers
#: (about 1.5 kB for 16^3 blocks): the size check before writing.
_ARRAY_OVERHEAD = 512
_MANIFEST_ESTIMATE = 4096


def max_bytes() -> int:
    """The cache's size limit in bytes: ``$MRVIEWER_CACHE_MAX_GB`` or :data:`DEFAULT_MAX_GB`.

    Raises :class:`~mrviewer.errors.InputError` for a value that is not a positive number.
    """
    text = os.environ.get(MAX_GB_ENV, "").strip()
    if not text:
        return int(DEFAULT_MAX_GB * 1e9)
    try:
        gb = float(text)
    except ValueError:
        gb = float("nan")
    if not (math.isfinite(gb) and gb > 0):
        raise InputError(f"{MAX_GB_ENV}={os.environ[MAX_GB_ENV]!r} is not a positive number of gigabytes; "
                         f"set it to e.g. 4 or 0.5, or unset it for the default of {DEFAULT_MAX_GB:g} GB "
                         "(--no-cache turns the cache off)")
    return max(1, int(gb * 1e9))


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


#: Bytes of voxels hashed per slab of a chunked store (:func:`fingerprint`).
STREAM_SLAB_BYTES = 64 << 20


def _hash_slabs(voxels) -> bytes:
    """SHA-256 over the per-slab SHA-256s of a chunked store's voxels, :func:`mrviewer.volume.slabs` of about
    :data:`STREAM_SLAB_BYTES` (each chunk read once; memory: one slab)."""
    from ..volume import slabs
    h = hashlib.sha256()
    for slab in slabs(voxels, STREAM_SLAB_BYTES):
        h.update(_hash_bytes(memoryview(np.ascontiguousarray(slab)).cast("B")))
    return h.digest()


def fingerprint(voxels, spacing, affine, block_size: int) -> str:
    """Cache key of a volume's pre-processing (hex string).

    In-memory arrays and memory maps are hashed whole (a memory map page by page, not copied); a
    chunked store (a ``zarr.Array``) slab by slab (:func:`_hash_slabs`), so the same voxels in a store
    get another key than in memory.
    """
    h = hashlib.sha256()
    if isinstance(voxels, np.ndarray):
        h.update(_hash_bytes(memoryview(np.ascontiguousarray(voxels)).cast("B")))
        stream = False
    else:
        h.update(_hash_slabs(voxels))
        stream = True
    meta = {"shape": list(voxels.shape), "dtype": np.dtype(voxels.dtype).str,
            "spacing": [round(float(s), 9) for s in spacing],
            "affine": [round(float(v), 9) for v in np.asarray(affine).ravel()], "block": int(block_size),
            "bins": N_BINS, "version": FORMAT_VERSION}
    if stream:
        meta["stream"] = True
    h.update(json.dumps(meta, sort_keys=True).encode())
    return h.hexdigest()


def entry_path(key: str) -> Path:
    return cache_dir() / f"{key[:32]}.npz"


def brick_path(key: str) -> Path:
    """The brick store of ``key`` (:mod:`mrviewer.preprocess.brick_store`)."""
    return cache_dir() / BRICKS / f"{key[:32]}.zarr"


def _fmt_bytes(n: float) -> str:
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.2f} {unit}"
    return f"{int(n)} B"


def save(pyr: BlockPyramid, key: str) -> Path:
    """Write the pyramid atomically, then evict least recently used entries; returns the entry's path.

    Raises :class:`CacheWriteError` when nothing was written (folder not creatable or not
    writable, disk full, the entry alone larger than the limit); no temporary file is left.
    """
    limit = max_bytes()
    folder = cache_dir()
    arrays = entry_arrays(pyr)
    estimate = sum(a.nbytes + _ARRAY_OVERHEAD for a in arrays.values()) + _MANIFEST_ESTIMATE
    if estimate > limit:  # known before hashing or writing anything
        raise CacheWriteError(f"the entry ({_fmt_bytes(estimate)}) alone exceeds the cache limit of "
                              f"{_fmt_bytes(limit)} in {folder}; raise {MAX_GB_ENV} or use --no-cache")
    manifest = {
        "key": key, "version": FORMAT_VERSION, "block_size": int(pyr.block_size), "grid": [int(g) for g in pyr.grid],
        "shape": [int(s) for s in pyr.shape], "dtype": np.dtype(pyr.dtype).str,
        "volume_dtype": np.dtype(pyr.bmin.dtype).str, "pad_value": float(pyr.pad_value),
        "value_range": [float(v) for v in pyr.value_range],
        "sha256": {k: array_sha(a) for k, a in arrays.items()},
        "distortion": distortion_manifest(pyr),
    }
    manifest["manifest_sha256"] = manifest_digest(manifest)
    blob = np.frombuffer(json.dumps(manifest).encode(), dtype=np.uint8)
    path = entry_path(key)
    tmp = None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=folder)
        with os.fdopen(fd, "wb") as f:
            np.savez(f, manifest=blob, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = None
    except OSError as exc:
        raise CacheWriteError(f"cannot write a cache entry in {folder} ({exc}); set MRVIEWER_CACHE "
                              "to a writable folder with free space, or use --no-cache") from exc
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise CacheWriteError(f"the cache entry {path} vanished right after writing ({exc}); "
                              "is another process clearing the cache?") from exc
    if size > limit:  # the estimate above was short: the header overhead is all that differs
        remove_entry(path)
        raise CacheWriteError(f"the entry ({_fmt_bytes(size)}) alone exceeds the cache limit of "
                              f"{_fmt_bytes(limit)} in {folder}; raise {MAX_GB_ENV} or use --no-cache")
    try:
        evict(keep=path, limit=limit)
    except OSError as exc:  # the entry is written; only the clean-up failed
        print(f"mrviewer: could not evict old cache entries in {folder} ({exc}); "
              "check the folder's permissions or run `mrviewer cache clear`", file=sys.stderr)
    return path


def evict(keep: Path | None = None, limit: int | None = None) -> list[Path]:
    """Delete stale temporary files, then entries used longest ago until the total fits ``limit``.

    ``keep`` (the entry just written) is never deleted. Returns the entries deleted.
    """
    limit = max_bytes() if limit is None else limit
    folder = cache_dir()
    entries, temps = scan_folder(folder)
    now = time.time()
    for p, st in temps:
        if now - st.st_mtime > STALE_TEMP_SECONDS:
            try:
                remove_entry(p)
            except OSError:
                pass
    total = sum(st.st_size for _, st in entries)
    removed = []
    for p, st in sorted(entries, key=lambda e: (e[1].st_mtime_ns, e[0].name)):
        if total <= limit:
            break
        if keep is not None and p == keep:
            continue
        try:
            gone = remove_entry(p)
        except OSError as exc:
            print(f"mrviewer: could not evict cache entry {p} ({exc})", file=sys.stderr)
            continue
        total -= st.st_size
        if gone:
            removed.append(p)
    return removed


def load(key: str, *, shape=None, dtype=None, block_size: int | None = None) -> BlockPyramid | None:
    """The cached pyramid for ``key``, or None (missing, or invalid: then the entry is removed).

    ``shape``, ``dtype`` and ``block_size`` (the volume's, when given) must match the entry
    as well. A hit marks the entry as used now (its modification time) for the LRU eviction.
    """
    path = entry_path(key)
    try:
        st = path.stat()
    except OSError:
        return None
    if not path.is_file():
        return None
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise BadEntry("not an .npz archive")
        with z:
            pyr = read_entry(z, key, shape=shape, dtype=dtype, block_size=block_size)
    except Exception as exc:  # corrupt / truncated / edited / foreign entry: never trusted
        print(f"mrviewer: cache entry {path} is invalid ({exc}); rebuilding it", file=sys.stderr)
        try:  # unless a concurrent writer has replaced it meanwhile
            now = path.stat()
            if (now.st_ino, now.st_mtime_ns, now.st_size) == (st.st_ino, st.st_mtime_ns, st.st_size):
                path.unlink()
        except OSError:
            pass
        return None
    try:
        os.utime(path)  # LRU: used now
    except OSError:
        pass
    return pyr


@dataclass
class EntryInfo:
    """One cache entry: ``key`` is the file name's stem (the key's first 32 hex digits)."""
    key: str
    path: Path
    size: int
    last_used: float  # seconds since the epoch (the file's modification time)
    kind: str = "npz"  # or "bricks" (a brick store: a folder)


@dataclass
class CacheInfo:
    """What :func:`info` found; ``entries`` most recently used first."""
    folder: Path
    entries: list[EntryInfo] = field(default_factory=list)
    total_bytes: int = 0
    limit_bytes: int = 0
    temp_files: int = 0
    temp_bytes: int = 0

    @property
    def n_entries(self) -> int:
        return len(self.entries)

    def summary(self) -> str:
        src = "MRVIEWER_CACHE" if os.environ.get("MRVIEWER_CACHE") else "default; MRVIEWER_CACHE changes it"
        lim = "set by " + MAX_GB_ENV if os.environ.get(MAX_GB_ENV, "").strip() else \
            f"default; {MAX_GB_ENV} changes it"
        lines = [f"folder   {self.folder} ({src})",
                 f"entries  {self.n_entries}, {_fmt_bytes(self.total_bytes)} of a {_fmt_bytes(self.limit_bytes)} "
                 f"limit ({lim})"]
        if self.temp_files:
            lines.append(f"temp     {self.temp_files} temporary file(s), {_fmt_bytes(self.temp_bytes)} "
                         "(writes in progress, or left by a crash: removed after an hour)")
        if self.entries:
            lines.append(f"  {'key':32}  {'size':>10}  last used")
            for e in self.entries:
                used = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(e.last_used))
                store = "  (brick store)" if e.kind == "bricks" else ""
                lines.append(f"  {e.key:32}  {_fmt_bytes(e.size):>10}  {used}{store}")
        return "\n".join(lines)


def info() -> CacheInfo:
    """The cache folder's entries, sizes and limit (raises InputError for a bad $MRVIEWER_CACHE_MAX_GB)."""
    limit = max_bytes()
    folder = cache_dir()
    entries, temps = scan_folder(folder)
    items = sorted((EntryInfo(p.stem, p, st.st_size, st.st_mtime, "bricks" if p.suffix == ".zarr" else "npz")
                    for p, st in entries),
                   key=lambda e: (-e.last_used, e.key))
    return CacheInfo(folder=folder, entries=items, total_bytes=sum(e.size for e in items), limit_bytes=limit,
                     temp_files=len(temps), temp_bytes=sum(st.st_size for _, st in temps))


def clear() -> tuple[int, int]:
    """Delete every entry and every stale temporary file; returns (entries removed, bytes freed).

    Temporary files younger than :data:`STALE_TEMP_SECONDS` belong to writers still running and
    are kept; other files in the folder are never touched. Raises :class:`CacheWriteError`
    naming the file when one cannot be deleted.
    """
    entries, temps = scan_folder(cache_dir())
    now = time.time()
    n, freed = 0, 0
    stale = [t for t in temps if now - t[1].st_mtime > STALE_TEMP_SECONDS]
    for is_entry, (p, st) in [(True, e) for e in entries] + [(False, t) for t in stale]:
        try:
            gone = remove_entry(p)
        except OSError as exc:
            raise CacheWriteError(f"cannot delete {p} ({exc}); delete it by hand or fix the "
                                  "folder's permissions") from exc
        if gone:
            freed += st.st_size
            n += is_entry
    return n, freed
