"""The Zarr brick store: the TF-independent pre-processing of a large volume on disk (issue 16, point 3).

Owns the brick store's on-disk format, its writer (:class:`BrickCollector`, :func:`build_brick_store`) and
its checked reader (:func:`open_brick_store`).

The cache entry of a volume larger than :func:`mrviewer.preprocess.brick_cache.brick_store_bytes` (the ``.npz`` entry of
:mod:`mrviewer.preprocess.cache` would be read whole): one Zarr format 3 group, ``<key[:32]>.zarr`` in the
cache's ``bricks`` folder.

* ``levels/<l>`` (n_blocks, s, s, s) and ``hist`` (n_blocks, N_BINS // 8) uint8, chunked by
  blocks; the statistics' CSR entries ``pair``, ``count``, ``cell_bin``,
  ``cell_count`` (1-D); chunks of about :data:`CHUNK_BYTES`. :func:`open_brick_store` gives them as the
  ``zarr.Array`` objects themselves (read lazily, by slices).
* ``bmin``, ``bmax``, ``bmean``, ``indptr``, ``cell_indptr``: small (a few bytes per block), read into
  memory on open.
* Every chunk: Blosc zstd (level 1, byte shuffle), then a CRC-32C (Zarr's ``crc32c`` codec): a changed
  byte fails the chunk's check when read.
* The manifest, the group attribute ``mrviewer_bricks``, written last: ``entry`` is the cache entry's
  manifest (:mod:`mrviewer.preprocess.cache_entry`: key, format version, block size, grid, shape, dtypes,
  pad value, value range, the SHA-256 of every array's bytes, hashed while streamed, the statistics'
  description; sealed by its own checksum), ``stored`` the chunk files and bytes on disk of every array,
  and the whole sealed again.

:func:`open_brick_store` trusts a store only when the manifest and the store agree: the entry rules of
``cache_entry`` (exactly the arrays the block size calls for, their shapes and dtypes), every array's
chunks all present with the recorded total size, the CRC-32C of every chunk file (``verify``), the
small arrays' SHA-256, value range and row pointers; it raises :class:`BadEntry` otherwise.

:class:`BrickCollector` is the :func:`~mrviewer.preprocess.chunked.build_pyramid_chunked` collector that
writes the store: dense outputs into a band buffer by block box, each complete band (a contiguous
range of block ids) appended to the arrays in whole Zarr chunks, the statistics band by band, so memory
stays a few chunks, the bands in progress, each array's unfilled last chunk and the small arrays (a Zarr
source is read by slicing, :class:`_Slices`, so the chunks run in order). :func:`build_brick_store` builds into
``.tmp-*.zarr`` beside the final path and renames it into place (no fsync of each chunk file: a store
that a power loss cut short fails the size or CRC check and is rebuilt).
"""
from __future__ import annotations

from functools import partial
import hashlib
import math
import os
from pathlib import Path
import shutil
import tempfile

import numpy as np

from .blocking import BlockPyramid, block_outputs
from .cache_entry import (BadEntry, FORMAT_VERSION, MANIFEST_FIELDS, array_sha, manifest_digest, require,
                          validate_manifest)
from .cache_folder import CacheWriteError, remove_store
from .chunked import ChunkCollector, append_band, block_rows, build_pyramid_chunked
from .lod.statistics import DistortionStats, count_dtype

__all__ = ["BrickCollector", "build_brick_store", "open_brick_store", "BadEntry"]

#: Bytes per chunk (before compression) of every array, at least :data:`CHUNK_BLOCKS` blocks (per-block
#: arrays) or :data:`CHUNK_ENTRIES` entries (1-D): 1024 blocks of int16 level 1, 8192 of level 2 and of
#: hist, 512 Ki uint16 entries. Zarr holds ~2.5 x a chunk while it encodes it (measured: 20 MiB traced to
#: write 8 MiB); 4 MiB chunks put the writer's own peak at half the 256^3 phantom's 23 MiB result.
CHUNK_BYTES = 1 << 20
CHUNK_BLOCKS = 1024
CHUNK_ENTRIES = 1 << 16
#: Layout version of the store (on top of the cache's FORMAT_VERSION, which is part of the key).
STORE_VERSION = 1
MANIFEST_ATTR = "mrviewer_bricks"
#: Store array -> cache entry name (``levels/<l>`` -> ``level<l>``).
_ENTRY = {"bmin": "bmin", "bmax": "bmax", "bmean": "bmean", "hist": "hist", "indptr": "dist_indptr",
          "pair": "dist_pair", "count": "dist_count", "cell_indptr": "cell_indptr", "cell_bin": "cell_bin",
          "cell_count": "cell_count"}
_SMALL = ("bmin", "bmax", "bmean", "indptr", "cell_indptr")


def _entry_name(path: str) -> str | None:
    if path.startswith("levels/") and path[7:].isdigit():
        return f"level{int(path[7:])}"
    return _ENTRY.get(path)


def _codecs():
    from zarr.codecs import BloscCodec, Crc32cCodec
    return [BloscCodec(cname="zstd", clevel=1, shuffle="shuffle"), Crc32cCodec()]


def _chunk_files(folder: Path) -> tuple[int, int]:
    """(number, total bytes) of the chunk files of the array stored in ``folder``."""
    n = size = 0
    for root, _, files in os.walk(folder / "c"):
        for f in files:
            n += 1
            size += os.stat(os.path.join(root, f)).st_size
    return n, size


class _Appender:
    """Appends rows to a Zarr array in whole chunks (a partial last chunk waits for more rows or
    :meth:`close`), hashing them in order: the SHA-256 of the whole array's bytes, as ``array_sha``."""

    def __init__(self, arr, grow: bool):
        self.arr, self.grow, self.c = arr, grow, int(arr.chunks[0])
        self.n = 0
        self.tail = None
        self.sha = hashlib.sha256()

    def append(self, a: np.ndarray) -> None:
        a = np.ascontiguousarray(a)
        if a.shape[0] == 0:
            return
        self.sha.update(a.data)
        if self.tail is not None:
            fill = min(self.c - self.tail.shape[0], a.shape[0])
            self.tail, a = np.concatenate([self.tail, a[:fill]]), a[fill:]
            if self.tail.shape[0] < self.c:
                return
            self._write(self.tail)
            self.tail = None
        whole = a.shape[0] // self.c * self.c
        if whole:
            self._write(a[:whole])
        if whole < a.shape[0]:
            self.tail = a[whole:].copy()

    def _write(self, a: np.ndarray) -> None:
        """Write ``a`` at row ``n`` (a chunk boundary), one chunk per call: Zarr encodes the chunks of one
        write together (measured: 20 MiB traced to write 8 MiB in 2 MiB chunks at once)."""
        n1 = self.n + a.shape[0]
        if self.grow:
            self.arr.resize((n1,) + tuple(self.arr.shape[1:]))
        for r0 in range(0, a.shape[0], self.c):
            self.arr[self.n + r0:self.n + min(r0 + self.c, a.shape[0])] = a[r0:r0 + self.c]
        self.n = n1

    def close(self) -> str:
        if self.tail is not None:
            self._write(self.tail)
            self.tail = None
        return self.sha.hexdigest()


class _Staged:
    """A ``_Growable`` stand-in for ``append_band``: each ``reserve`` is a fresh buffer, taken once filled."""

    def __init__(self, dtype):
        self.dtype, self.buf = np.dtype(dtype), None

    def reserve(self, m: int) -> np.ndarray:
        self.buf = np.empty(m, self.dtype)
        return self.buf

    def take(self) -> np.ndarray:
        buf, self.buf = self.buf, None
        return buf


class BrickCollector(ChunkCollector):
    """A :class:`~mrviewer.preprocess.chunked.ChunkCollector` writing a new brick store at ``folder``.

    Use as ``build_pyramid_chunked(..., collector=functools.partial(BrickCollector, folder, key))``; the
    build then returns ``folder`` with the manifest written (:meth:`result`). Write failures raise
    :class:`~mrviewer.preprocess.cache_folder.CacheWriteError` naming the folder.
    """

    def __init__(self, folder, key: str, spec, dtype, chunk_grid, *, chunk_blocks: int | None = None,
                 chunk_entries: int | None = None):
        self.folder, self.key = Path(folder), str(key)
        self.chunk_blocks_store = int(chunk_blocks or CHUNK_BLOCKS)        # the chunks' least rows
        self.chunk_entries = int(chunk_entries or CHUNK_ENTRIES)
        self._guard(super().__init__, spec, dtype, chunk_grid)

    def _guard(self, fn, *args):
        try:
            return fn(*args)
        except OSError as exc:
            raise CacheWriteError(f"cannot write the brick store {self.folder} ({exc}); free disk space there "
                                  "or set MRVIEWER_CACHE (TMPDIR with --no-cache) to a folder with room") from exc

    def _allocate(self) -> None:
        import zarr
        self.group = zarr.open_group(str(self.folder), mode="w", zarr_format=3)
        nb, bs = self.n_blocks, self.spec.block_size
        shapes = block_outputs(0, self.dtype, bs)
        self.small = {n: np.empty(nb, shapes[n].dtype) for n in ("bmin", "bmax", "bmean")}
        self.bands: dict[int, dict] = {}
        levels = self.group.require_group("levels")
        self.dense = {("hist", None): _Appender(self._array(self.group, "hist", shapes["hist"], nb), False)}
        for lv, a in shapes["levels"].items():
            self.dense[("levels", lv)] = _Appender(self._array(levels, str(lv), a, nb), False)
        if self.spec.stats is not None:
            dts = {"pair": np.uint16, "count": count_dtype(bs), "cell_bin": np.uint8, "cell_count": np.uint16}
            self.sparse = {n: _Appender(self._array(self.group, n, np.empty(0, dt), 0), True) for n, dt in dts.items()}

    def _array(self, group, name: str, like: np.ndarray, n: int):
        row = like.dtype.itemsize * math.prod(like.shape[1:])
        chunk = max(self.chunk_blocks_store if like.ndim > 1 else self.chunk_entries, CHUNK_BYTES // row)
        return group.create_array(name, shape=(n,) + like.shape[1:], chunks=(chunk,) + like.shape[1:],
                                  dtype=like.dtype, compressors=_codecs(), fill_value=0,
                                  config={"write_empty_chunks": True})

    def add(self, res) -> None:
        self._guard(super().add, res)

    def _store_dense(self, res) -> None:
        box = tuple(slice(o, o + n) for o, n in zip(res.origin, res.blocks_shape))
        for name in ("bmin", "bmax", "bmean"):
            self._grid(self.small[name])[box] = getattr(res, name).reshape(res.blocks_shape)
        band = res.index[0]
        if band not in self.bands:
            b0, b1 = self.band_range(band)
            self.bands[band] = block_outputs(b1 - b0, self.dtype, self.spec.block_size)
        buf = self.bands[band]
        z0 = band * self.spec.chunk_blocks
        rel = (slice(box[0].start - z0, box[0].stop - z0),) + box[1:]
        band_grid = (-1,) + tuple(self.spec.grid[1:])
        for name, lv, a in self.dense_parts(res):
            if name in self.small:
                continue
            target = buf[name] if lv is None else buf[name][lv]
            target.reshape(band_grid + target.shape[1:])[rel] = a.reshape(res.blocks_shape + a.shape[1:])

    def _flush(self, parts: list) -> None:
        """Append a complete band: the statistics one layer of blocks (nby * nbx ids) at a time, so only a
        layer's entries are copied into row order at once; then the band's dense outputs."""
        if self.spec.stats is not None:
            layer = self.spec.grid[1] * self.spec.grid[2]
            b0, b1 = self.band_range(self.next_band)
            for per, nnz, i, names in ((self.spec.n_levels, self.row_nnz, 1, ("pair", "count")),
                                       (self.spec.cells_per_block, self.cell_nnz, 2, ("cell_bin", "cell_count"))):
                prepared = []
                for p in parts:                      # (ids, entry offset of each block, counts, arrays)
                    counts, arrays = p[i]
                    off = np.zeros(p[0].size + 1, np.int64)
                    np.cumsum(counts.reshape(-1, per).sum(axis=1), out=off[1:])
                    prepared.append((p[0], off, counts, arrays))
                for l0 in range(b0, b1, layer):
                    sub = []
                    for ids, off, counts, arrays in prepared:
                        j0, j1 = np.searchsorted(ids, [l0, l0 + layer])
                        if j1 > j0:
                            e0, e1 = off[j0], off[j1]
                            sub.append((block_rows(ids[j0:j1], per), counts[j0 * per:j1 * per],
                                        [a[e0:e1] for a in arrays]))
                    staged = [_Staged(self.sparse[n].arr.dtype) for n in names]
                    append_band(staged, nnz[1 + l0 * per:1 + (l0 + layer) * per], l0 * per, sub)
                    for st, n in zip(staged, names):
                        self.sparse[n].append(st.take())
        buf = self.bands.pop(self.next_band)
        for (name, lv), app in self.dense.items():
            app.append(buf[name] if lv is None else buf[name][lv])

    def result(self) -> Path:
        """Close the arrays, write the small ones and the manifest (last); the store's folder."""
        self._check_complete()
        return self._guard(self._seal)

    def _seal(self) -> Path:
        sha = {}
        for (name, lv), app in self.dense.items():
            sha["hist" if lv is None else f"level{lv}"] = app.close()
        small = dict(self.small)
        distortion = None
        if self.spec.stats is not None:
            for name, app in self.sparse.items():
                sha[_ENTRY[name]] = app.close()
            small["indptr"], small["cell_indptr"] = np.cumsum(self.row_nnz), np.cumsum(self.cell_nnz)
            f = self._stats_fields()
            distortion = {"n_bins": f["n_bins"], "reconstruction": f["reconstruction"],
                          "value_range": [float(v) for v in f["value_range"]], "nnz": self.sparse["pair"].n,
                          "cell_level": f["cell_level"], "cell_nnz": self.sparse["cell_bin"].n}
        for name, a in small.items():
            self._array(self.group, name, a, a.shape[0])[:] = a
            sha[_ENTRY[name]] = array_sha(a)
        p = self.pyramid_fields()
        entry = {"key": self.key, "version": FORMAT_VERSION, "block_size": p["block_size"],
                 "grid": [int(g) for g in p["grid"]], "shape": [int(s) for s in p["shape"]],
                 "dtype": np.dtype(p["dtype"]).str, "volume_dtype": self.dtype.str, "pad_value": p["pad_value"],
                 "value_range": [float(v) for v in p["value_range"]], "sha256": sha, "distortion": distortion}
        entry["manifest_sha256"] = manifest_digest(entry)
        stored = {path: list(_chunk_files(self.folder / path)) for path, _ in _arrays(self.group)}
        manifest = {"store_version": STORE_VERSION, "entry": entry, "stored": stored}
        manifest["manifest_sha256"] = manifest_digest(manifest)
        self.group.attrs[MANIFEST_ATTR] = manifest
        return self.folder


def _arrays(group) -> list:
    import zarr
    return sorted((name, a) for name, a in group.members(max_depth=None) if isinstance(a, zarr.Array))


def _verify_crc(store: Path, name: str) -> None:
    """Every chunk file of array ``name`` ends with the CRC-32C of the bytes before it (read, not decoded)."""
    import google_crc32c
    for root, _, files in os.walk(store / name / "c"):
        for f in files:
            data = Path(root, f).read_bytes()
            require(len(data) >= 4 and np.uint32(google_crc32c.value(data[:-4])).tobytes() == data[-4:],
                    f"chunk {Path(root, f).relative_to(store)} fails its CRC-32C")


def _check_indptr(ip: np.ndarray, nnz: int, what: str, every: int = 0, positive: bool = False) -> None:
    d = np.diff(ip)
    require(ip[0] == 0 and ip[-1] == nnz and not np.any(d <= 0 if positive else d < 0),
            f"'{what}' is not a row pointer over the stored entries")
    require(not every or not np.any(d[::every]), f"'{what}' gives level 0 a distortion")


def open_brick_store(path, key: str | None = None, *, shape=None, dtype=None, block_size: int | None = None,
                     verify: bool = True) -> BlockPyramid:
    """The :class:`BlockPyramid` of a brick store: ``levels``, ``hist`` and the statistics' ``pair``, ``count``,
    ``cell_bin``, ``cell_count`` are the store's ``zarr.Array`` objects, the rest numpy.

    ``key``, ``shape``, ``dtype``, ``block_size`` (when given) must match the manifest; ``verify`` checks the
    CRC-32C of every chunk file (reads the store's bytes once, decodes nothing). Raises :class:`BadEntry`
    (or a Zarr/JSON error of a damaged store) when anything is wrong (module docstring).
    """
    import zarr
    path = Path(path)
    require((path / "zarr.json").is_file(), "no zarr.json: not a brick store")
    group = zarr.open_group(str(path), mode="r", zarr_format=3)
    m = group.attrs.get(MANIFEST_ATTR)
    require(isinstance(m, dict), "no manifest (a build that did not finish)")
    require(set(m) == {"store_version", "entry", "stored", "manifest_sha256"}, f"manifest fields {sorted(m)}")
    require(m["manifest_sha256"] == manifest_digest(m), "manifest checksum mismatch (the manifest was edited)")
    require(m["store_version"] == STORE_VERSION, f"store version {m['store_version']!r}, expected {STORE_VERSION}")
    entry, stored = m["entry"], m["stored"]
    require(isinstance(entry, dict) and set(entry) == set(MANIFEST_FIELDS), "the manifest's entry has the wrong fields")
    for name, typ in MANIFEST_FIELDS.items():
        require(isinstance(entry[name], typ) and not isinstance(entry[name], bool), f"entry field '{name}' type")
    arrays = dict(_arrays(group))
    names = {p: _entry_name(p) for p in arrays}
    require(None not in names.values(), f"unknown arrays {sorted(p for p, n in names.items() if n is None)}")
    want = validate_manifest(entry, list(names.values()) + ["manifest"], entry["key"] if key is None else key,
                             shape, dtype, block_size)
    require(isinstance(stored, dict) and set(stored) == set(arrays), "the manifest's stored sizes name other arrays")
    for p, a in arrays.items():
        shp, dt = want[names[p]]
        require(a.shape == shp and a.dtype == dt, f"array '{p}' is {a.dtype}{list(a.shape)}, expected {dt}{list(shp)}")
        n_chunks = math.prod(-(-s // c) for s, c in zip(a.shape, a.chunks))
        on_disk = list(_chunk_files(path / p))
        require(on_disk == stored[p] and on_disk[0] == n_chunks,
                f"array '{p}' has {on_disk[0]} chunk files of {on_disk[1]} bytes, the manifest says "
                f"{stored[p]} ({n_chunks} chunks): truncated or incomplete")
        if verify:
            _verify_crc(path, p)
    small = {n: np.asarray(arrays[n][:]) for n in _SMALL if n in arrays}
    for n, a in small.items():
        require(array_sha(a) == entry["sha256"][_ENTRY[n]], f"checksum mismatch in '{n}'")
    bmin, bmax, vr = small["bmin"], small["bmax"], entry["value_range"]
    require(float(bmin.min()) == float(vr[0]) and float(bmax.max()) == float(vr[1]),
            f"value range {vr} is not the blocks' range [{bmin.min()}, {bmax.max()}]")
    require(not np.any(bmin > bmax), "a block minimum exceeds its maximum")
    bs, nb = entry["block_size"], math.prod(entry["grid"])
    n_levels = int(np.log2(bs)) + 1
    pyr = BlockPyramid(block_size=bs, grid=tuple(entry["grid"]), shape=tuple(entry["shape"]),
                       dtype=np.dtype(entry["dtype"]), pad_value=float(entry["pad_value"]),
                       value_range=(float(vr[0]), float(vr[1])),
                       levels={int(p[7:]): a for p, a in arrays.items() if p.startswith("levels/")},
                       bmin=bmin, bmax=bmax, bmean=small["bmean"], hist=arrays["hist"],
                       extra={"brick_store": str(path)})
    d = entry["distortion"]
    if d is not None:
        _check_indptr(small["indptr"], d["nnz"], "dist_indptr", every=n_levels)
        _check_indptr(small["cell_indptr"], d["cell_nnz"], "cell_indptr", positive=True)
        pyr.distortion_stats = DistortionStats(
            n_bins=d["n_bins"], value_range=(float(d["value_range"][0]), float(d["value_range"][1])),
            data_range=pyr.value_range, integer=bool(np.issubdtype(bmin.dtype, np.integer)),
            reconstruction=d["reconstruction"], block_size=bs, n_blocks=nb, n_levels=n_levels,
            indptr=small["indptr"], pair=arrays["pair"], count=arrays["count"], bmin=bmin, bmax=bmax,
            cell_level=d["cell_level"], cell_indptr=small["cell_indptr"], cell_bin=arrays["cell_bin"],
            cell_count=arrays["cell_count"])
    return pyr


class _Slices:
    """A ``zarr.Array`` source read by slicing in each chunk task (``dask.array.from_array``) rather than
    ``from_zarr`` + ``rechunk``: with unaligned source chunks the rechunk's shared reads lead dask.order away
    from the chunks' C order, bands complete late and their statistics wait in memory (measured, 256^3
    phantom, 37 x 41 x 29 chunks, sync: traced peak 51 MiB, chunks first run (1,1,1), (0,0,1), (1,0,1), ...;
    sliced: 39 MiB in C order, 4.1 s instead of 4.7 s, though a source chunk may be decoded by several tasks)."""

    def __init__(self, array):
        self.array, self.shape, self.dtype, self.ndim = array, tuple(array.shape), array.dtype, array.ndim

    def __getitem__(self, key) -> np.ndarray:
        return np.asarray(self.array[key])


def build_brick_store(voxels, path, key: str = "", block_size: int = 16, **kw) -> Path:
    """Build the brick store of ``voxels`` at ``path`` atomically: into ``.tmp-*.zarr`` beside it, manifest
    last, renamed into place (an invalid store there is replaced). ``kw``: :func:`build_pyramid_chunked`'s,
    plus ``chunk_blocks_store`` / ``chunk_entries`` (:class:`BrickCollector`). On any exception the
    temporary folder is removed and nothing is left."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", suffix=".zarr", dir=path.parent))
    opts = {"chunk_blocks": kw.pop("chunk_blocks_store", None), "chunk_entries": kw.pop("chunk_entries", None)}
    import zarr
    if isinstance(voxels, zarr.Array):
        voxels = _Slices(voxels)
    try:
        build_pyramid_chunked(voxels, block_size, collector=partial(BrickCollector, tmp, key, **opts), **kw)
        if path.exists():
            remove_store(path)
        os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


