"""One entry of the fingerprint cache (:mod:`mrviewer.preprocess.cache`): what it holds and how it is checked.

Owns an entry's contents and the manifest's rules (:data:`MANIFEST_FIELDS`, :func:`validate_manifest`,
:class:`BadEntry`), which the brick stores' manifests follow too.

An entry is an uncompressed ``.npz`` of the pyramid's arrays (:func:`entry_arrays`) and a JSON
manifest (:func:`manifest_digest` seals it). :func:`read_entry` turns an opened entry back into a
:class:`~mrviewer.preprocess.blocking.BlockPyramid` only when the bytes *and* the manifest are right (the
rules are listed in :mod:`mrviewer.preprocess.cache`), and raises :class:`BadEntry` otherwise.
"""
from __future__ import annotations

import hashlib
import json
import math
import re

import numpy as np

from .blocking import N_BINS, BlockPyramid, block_grid, check_block_size

_HEX64_RE = re.compile(r"[0-9a-f]{64}")

#: Entry format; part of the key. 2: manifest checksum and ``volume_dtype`` added. 3: the distortion
#: statistics (``distortion`` field, arrays ``dist_indptr``, ``dist_pair``, ``dist_count``). 4: their
#: cell histograms (``cell_indptr``, ``cell_bin``, ``cell_count``; fields ``cell_level``, ``cell_nnz``).
#: 5: the statistics' trilinear reconstruction in elementwise float32 passes (the same on every CPU, which
#: BLAS products were not; the compiled kernels match it bit for bit).
FORMAT_VERSION = 5
#: Manifest fields and their JSON types (exactly these, no others).
MANIFEST_FIELDS = {"key": str, "version": int, "block_size": int, "grid": list, "shape": list, "dtype": str,
                   "volume_dtype": str, "pad_value": (int, float), "value_range": list, "sha256": dict,
                   "distortion": (dict, type(None)), "manifest_sha256": str}
#: Fields of the manifest's ``distortion`` object (exactly these) and their JSON types.
_DIST_FIELDS = {"n_bins": int, "reconstruction": str, "value_range": list, "nnz": int, "cell_level": int,
                "cell_nnz": int}
_MAX_MANIFEST_BYTES = 1 << 20


def entry_arrays(pyr: BlockPyramid) -> dict[str, np.ndarray]:
    arrays = {"bmin": pyr.bmin, "bmax": pyr.bmax, "bmean": pyr.bmean, "hist": pyr.hist}
    arrays.update({f"level{l}": a for l, a in pyr.levels.items()})
    if pyr.distortion_stats is not None:
        arrays.update(pyr.distortion_stats.arrays())
    return arrays


def distortion_manifest(pyr: BlockPyramid):
    """The manifest's ``distortion`` object: what the stored statistics are (None without them)."""
    st = pyr.distortion_stats
    if st is None:
        return None
    return {"n_bins": int(st.n_bins), "reconstruction": str(st.reconstruction),
            "value_range": [float(v) for v in st.value_range], "nnz": int(st.nnz),
            "cell_level": int(st.cell_level), "cell_nnz": int(st.cell_nnz)}


def array_sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).data).hexdigest()


def manifest_digest(manifest: dict) -> str:
    """SHA-256 of a manifest's fields other than ``manifest_sha256`` (canonical JSON)."""
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


class BadEntry(ValueError):
    pass


def require(cond: bool, what: str) -> None:
    if not cond:
        raise BadEntry(what)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _same_float(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


def _read_manifest(z) -> dict:
    require("manifest" in z.files, "no manifest")
    raw = z["manifest"]
    require(raw.dtype == np.uint8 and raw.ndim == 1 and raw.size <= _MAX_MANIFEST_BYTES, "manifest is not JSON bytes")
    m = json.loads(bytes(raw).decode("utf-8"))
    require(isinstance(m, dict), "manifest is not a JSON object")
    missing, extra = set(MANIFEST_FIELDS) - set(m), set(m) - set(MANIFEST_FIELDS)
    require(not missing, f"manifest lacks {sorted(missing)}")
    require(not extra, f"manifest has unknown fields {sorted(extra)}")
    for name, typ in MANIFEST_FIELDS.items():
        v = m[name]
        require(isinstance(v, typ) and not isinstance(v, bool), f"manifest field '{name}' is not a JSON {typ}")
    return m


def validate_manifest(m: dict, files: list[str], key: str, shape, dtype, block_size) -> dict[str, tuple]:
    """Check the manifest in itself and against the caller's volume; the arrays' expected (shape, dtype)."""
    require(m["manifest_sha256"] == manifest_digest(m), "manifest checksum mismatch (the manifest was edited)")
    require(m["key"] == key, "key mismatch")
    require(m["version"] == FORMAT_VERSION, f"format version {m['version']!r}, expected {FORMAT_VERSION}")
    bs = m["block_size"]
    try:
        check_block_size(bs)
    except ValueError as exc:
        raise BadEntry(str(exc)) from None
    for name in ("grid", "shape"):
        v = m[name]
        require(len(v) == 3 and all(_is_int(x) and x >= 1 for x in v), f"'{name}' is not 3 positive integers")
    require(tuple(m["grid"]) == block_grid(m["shape"], bs),
            f"grid {m['grid']} does not cover shape {m['shape']} in blocks of {bs}")
    try:
        vdt, ldt = np.dtype(m["volume_dtype"]), np.dtype(m["dtype"])
    except TypeError as exc:
        raise BadEntry(f"bad dtype ({exc})") from None
    require(vdt.kind in "biuf" and not vdt.hasobject, f"volume dtype {vdt} is not a real scalar")
    want_ldt = vdt if np.issubdtype(vdt, np.integer) else np.dtype(np.float32)
    require(ldt == want_ldt, f"level dtype {ldt} does not follow from the volume dtype {vdt}")
    if shape is not None:
        require(tuple(m["shape"]) == tuple(int(s) for s in shape),
                f"shape {m['shape']} is not the volume's {tuple(shape)}")
    if dtype is not None:
        require(vdt == np.dtype(dtype), f"volume dtype {vdt} is not the volume's {np.dtype(dtype)}")
    if block_size is not None:
        require(bs == int(block_size), f"block size {bs} is not the requested {block_size}")
    vr = m["value_range"]
    require(len(vr) == 2 and all(_is_num(x) for x in vr), "'value_range' is not two numbers")
    require(not vr[0] > vr[1], f"value range {vr} is reversed")
    require(_same_float(float(m["pad_value"]), float(vr[0])), "pad value is not the minimum of the value range")
    nb = math.prod(m["grid"])
    n_levels = int(np.log2(bs)) + 1
    want = {"bmin": ((nb,), vdt), "bmax": ((nb,), vdt), "bmean": ((nb,), np.dtype(np.float32)),
            "hist": ((nb, N_BINS // 8), np.dtype(np.uint8))}
    want.update({f"level{l}": ((nb,) + (bs >> l,) * 3, ldt) for l in range(1, n_levels)})
    want.update(_validate_distortion(m["distortion"], vr, nb, n_levels, bs))
    sha = m["sha256"]
    require(set(sha) == set(want), f"manifest lists arrays {sorted(sha)}, block size {bs} needs {sorted(want)}")
    require(all(isinstance(v, str) and _HEX64_RE.fullmatch(v) for v in sha.values()), "bad checksum strings")
    require(set(files) == set(want) | {"manifest"}, f"entry holds arrays {sorted(files)}, expected {sorted(want)}")
    return want


def _validate_distortion(d, value_range, nb: int, n_levels: int, bs: int) -> dict[str, tuple]:
    """The ``distortion`` object checked in itself; the statistics' arrays' expected (shape, dtype)."""
    if d is None:
        return {}
    from .lod.statistics import MAX_BINS, RECONSTRUCTIONS, count_dtype
    missing, extra = set(_DIST_FIELDS) - set(d), set(d) - set(_DIST_FIELDS)
    require(not missing and not extra, f"'distortion' has fields {sorted(d)}, expected {sorted(_DIST_FIELDS)}")
    for name, typ in _DIST_FIELDS.items():
        require(isinstance(d[name], typ) and not isinstance(d[name], bool), f"'distortion.{name}' is not a JSON {typ}")
    require(2 <= d["n_bins"] <= MAX_BINS, f"'distortion.n_bins' {d['n_bins']} is not in 2..{MAX_BINS}")
    require(d["reconstruction"] in RECONSTRUCTIONS, f"'distortion.reconstruction' {d['reconstruction']!r} is unknown")
    dr = d["value_range"]
    require(len(dr) == 2 and all(_is_num(x) for x in dr), "'distortion.value_range' is not two numbers")
    require(value_range[0] <= dr[0] <= dr[1] <= value_range[1],
            f"'distortion.value_range' {dr} is not within the value range {value_range}")
    require(d["nnz"] >= 0, "'distortion.nnz' is negative")
    require(d["cell_nnz"] >= 0, "'distortion.cell_nnz' is negative")
    from .lod.statistics import cell_level_for
    require(d["cell_level"] == cell_level_for(bs), f"'distortion.cell_level' {d['cell_level']} is not "
                                                   f"{cell_level_for(bs)} for {bs}^3 blocks")
    n_cells = nb * (bs >> d["cell_level"]) ** 3
    return {"dist_indptr": ((nb * n_levels + 1,), np.dtype(np.int64)),
            "dist_pair": ((d["nnz"],), np.dtype(np.uint16)), "dist_count": ((d["nnz"],), count_dtype(bs)),
            "cell_indptr": ((n_cells + 1,), np.dtype(np.int64)), "cell_bin": ((d["cell_nnz"],), np.dtype(np.uint8)),
            "cell_count": ((d["cell_nnz"],), np.dtype(np.uint16))}


def _load_distortion(d, arrays, pyr_range, volume_dtype, bs: int, nb: int, n_levels: int, bmin, bmax):
    """DistortionStats from checked arrays, after the structural checks the checksums cannot make."""
    if d is None:
        return None
    from .lod.statistics import DistortionStats
    ip, pair, count = arrays["dist_indptr"], arrays["dist_pair"], arrays["dist_count"]
    k, nnz = d["n_bins"], d["nnz"]
    require(ip[0] == 0 and ip[-1] == nnz and not np.any(np.diff(ip) < 0),
            "'dist_indptr' is not a row pointer over the stored pairs")
    require(not np.any(np.diff(ip)[::n_levels]), "'dist_indptr' gives level 0 a distortion")
    i, j = np.divmod(pair.astype(np.int64), k)
    require(not np.any(i >= j) and not np.any(j >= k), "'dist_pair' holds a pair that is not i < j < n_bins")
    require(not np.any(count == 0), "'dist_count' holds a zero count")
    if nnz:
        rows = np.add.reduceat(count.astype(np.int64), ip[:-1][np.diff(ip) > 0])
        require(not np.any(rows > bs ** 3), "'dist_count' counts more voxels than a block holds")
    cip, cbin, ccount = arrays["cell_indptr"], arrays["cell_bin"], arrays["cell_count"]
    cl, cnnz = d["cell_level"], d["cell_nnz"]
    require(cip[0] == 0 and cip[-1] == cnnz and not np.any(np.diff(cip) <= 0),
            "'cell_indptr' is not a row pointer with every cell non-empty")
    require(not np.any(cbin >= k), "'cell_bin' holds a bin beyond n_bins")
    require(np.array_equal(np.add.reduceat(ccount.astype(np.int64), cip[:-1]),
                           np.full(cip.size - 1, 1 << (3 * cl))),
            "'cell_count' does not count every voxel of each cell once")
    return DistortionStats(n_bins=k, value_range=(float(d["value_range"][0]), float(d["value_range"][1])),
                           data_range=pyr_range, integer=bool(np.issubdtype(volume_dtype, np.integer)),
                           reconstruction=d["reconstruction"], block_size=bs, n_blocks=nb, n_levels=n_levels,
                           indptr=ip, pair=pair, count=count, bmin=bmin, bmax=bmax, cell_level=cl,
                           cell_indptr=cip, cell_bin=cbin, cell_count=ccount)



def read_entry(z, key: str, *, shape=None, dtype=None, block_size: int | None = None) -> BlockPyramid:
    """The pyramid of an opened entry (an ``NpzFile``), checked; raises :class:`BadEntry` (or any
    exception of a corrupt archive) when anything is wrong."""
    m = _read_manifest(z)
    want = validate_manifest(m, z.files, key, shape, dtype, block_size)
    arrays = {}
    for k, (shp, dt) in want.items():
        a = z[k]
        require(a.shape == shp and a.dtype == dt, f"array '{k}' is {a.dtype}{list(a.shape)}, "
                                                  f"expected {dt}{list(shp)}")
        require(array_sha(a) == m["sha256"][k], f"checksum mismatch in '{k}'")
        arrays[k] = a
    bmin, bmax = arrays["bmin"], arrays["bmax"]
    vr = m["value_range"]
    require(_same_float(float(bmin.min()), float(vr[0])) and _same_float(float(bmax.max()), float(vr[1])),
            f"value range {vr} is not the blocks' range [{bmin.min()}, {bmax.max()}]")
    require(not np.any(bmin > bmax), "a block minimum exceeds its maximum")
    levels = {int(k[5:]): a for k, a in arrays.items() if k.startswith("level")}
    nb, n_levels = math.prod(m["grid"]), int(np.log2(m["block_size"])) + 1
    stats = _load_distortion(m["distortion"], arrays, (float(vr[0]), float(vr[1])), bmin.dtype,
                             m["block_size"], nb, n_levels, bmin, bmax)
    return BlockPyramid(block_size=m["block_size"], grid=tuple(m["grid"]), shape=tuple(m["shape"]),
                        dtype=np.dtype(m["dtype"]), pad_value=float(m["pad_value"]),
                        value_range=(float(vr[0]), float(vr[1])), levels=levels, bmin=bmin, bmax=bmax,
                        bmean=arrays["bmean"], hist=arrays["hist"], distortion_stats=stats)
