"""Zarr stores as lazy volumes (zarr 3): OME-Zarr multiscale images and plain 3-D Zarr arrays.

Owns the lazy voxels of a store (:class:`StoreArray`, :class:`StoreView`, whose reads raise one InputError)
and :func:`read_zarr`; the metadata is :mod:`.zarr_metadata`'s.

What is read (:func:`read_zarr`)
--------------------------------
* An **OME-NGFF multiscale image** group: version 0.4 (Zarr format 2, ``.zattrs["multiscales"]``) or
  0.5 (format 3, ``zarr.json`` attributes ``ome.multiscales``). Level 0 (``datasets[0]``, the finest)
  of the first multiscale is the volume; a bioformats2raw layout is read through its image ``0``.
* A **plain Zarr array** (v2 ``.zarray``, v3 ``zarr.json`` with ``node_type`` "array"), 3-D ``[z, y, x]``,
  spacing from its attribute ``"spacing"`` ``[sx, sy, sz]`` (mm), else the ``--spacing`` given, else 1 mm (noted).

Axes: exactly three of type ``space``, last; before them at most two other axes (``t``, ``c``), each of
length 1, indexed away lazily (:class:`StoreView`). An axis without a type is typed by its name (x, y, z:
space; t: time; c: channel).

Geometry (issue 16's layout, the one :mod:`mrviewer.convert` writes): mrviewer's attribute ``mrviewer.affine`` (voxel
index (x, y, z, 1) -> LPS mm) when present. Otherwise NGFF's transforms: world = S * index + T per axis,
S and T composed from the dataset's ``coordinateTransformations`` then the multiscale's (``scale``
multiplies, ``translation`` adds, in list order); spatial units converted to mm (none given: mm, noted);
the axes named x, y, z are taken as the patient's LPS x, y, z (names other than x, y, z: positional
[z, y, x]); a note says the orientation was assumed. Spacing must lie in
:data:`mrviewer.limits.SPACING_RANGE_MM`.

Voxels: a :class:`StoreArray` (a ``zarr.Array``) or, with leading axes or a dtype that must change
(bool -> uint8, float16/float64 -> float32), a :class:`StoreView` of one; nothing is read at open (only
metadata JSON). A read that fails (a corrupt or truncated chunk, an unreadable file) raises one
:class:`~mrviewer.errors.InputError` naming the store and the region, from the array's own selection
methods, so every reader of the voxels (slicing, ``np.asarray``, ``dask.array.from_zarr``) gets it.
A *missing* chunk is no error in Zarr: it reads as the array's fill value.
"""
from __future__ import annotations

import asyncio
import functools
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from .. import limits
from ..errors import InputError
from ..volume import Volume
from .checks import check_dims, finish_lazy_volume, one_line, refuse_2d
from .zarr_metadata import (V2_FILES, V3_FILE, ZarrNode, bad_metadata, check_spacing_range, checked_axes,
                            compose_transforms, finite_numbers, first_multiscale, is_ngff_image, is_zarr_store,
                            mm_factors, mrviewer_attrs, ngff_affine, read_node)

__all__ = ["read_zarr", "read_level", "open_level", "is_zarr_store", "read_block", "store_disk_usage", "StoreArray",
           "StoreView", "StoreInfo", "V2_FILES", "V3_FILE"]

#: A read error of these types is the caller's (a bad index), not the store's: it stays as it is.
_CALLER_ERRORS = (IndexError, TypeError, InputError)


@dataclass(frozen=True)
class StoreInfo:
    """What ``mrviewer info`` shows of a store, from its metadata only."""

    path: str                      # the store (folder) opened
    array: str                     # the level-0 array inside it ("" for a plain array)
    zarr_format: int               # 2 or 3
    ngff: str | None               # OME-NGFF version, None for a plain array
    levels: int                    # datasets of the multiscale (1 for a plain array)
    chunks: tuple[int, int, int]   # chunk shape [z, y, x]
    nchunks: int                   # chunks of the level-0 array
    codecs: str                    # e.g. "blosc zstd"
    value_range: tuple[float, float] | None  # mrviewer's attribute, when present
    #: every multiscale level's array path (level 0 first) and its voxel size over level 0's, per [z, y, x]
    #: (2^k for the levels mrviewer convert writes); () for a plain array
    level_paths: tuple[str, ...] = ()
    level_factors: tuple[tuple[float, float, float], ...] = ()
    #: the voxel offset of level k's first voxel centre in level 0's voxels, per [z, y, x]
    level_offsets: tuple[tuple[float, float, float], ...] = ()


# --------------------------------------------------------------------------------------
# the voxels: a zarr.Array whose reads fail cleanly, and a 3-D view of one
# --------------------------------------------------------------------------------------

def _drain_pending_reads(timeout: float = 5.0) -> None:
    """Let zarr's event loop finish the chunk reads a failed selection left running: otherwise asyncio
    prints "Task was destroyed but it is pending!" on stderr when the process exits."""
    from zarr.core.sync import sync

    async def wait_others() -> None:
        others = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        if others:
            await asyncio.wait(others, timeout=timeout)
    try:
        sync(wait_others())
    except Exception:  # best effort: the error being reported matters more
        pass


def _region(selection, shape) -> str:
    """``[0:64, 0:64, 0:64]`` for a basic selection, else ``a selection``."""
    sel = selection if isinstance(selection, tuple) else (selection,)
    if not all(isinstance(s, (int, np.integer, slice)) or s is Ellipsis for s in sel) or sel.count(Ellipsis) > 1:
        return "a selection"
    if Ellipsis in sel:
        k = sel.index(Ellipsis)
        sel = sel[:k] + (slice(None),) * (len(shape) - len(sel) + 1) + sel[k + 1:]
    sel = sel + (slice(None),) * (len(shape) - len(sel))
    words = [str(int(s)) if not isinstance(s, slice) else "{}:{}".format(*s.indices(int(n))[:2])
             for s, n in zip(sel, shape)]
    return "[" + ", ".join(words) + "]"


def _read_error(where: str, selection, shape, exc: Exception) -> InputError:
    return InputError(f"{where}: cannot read voxels {_region(selection, shape)} ({type(exc).__name__}: "
                      f"{one_line(exc)}): a chunk is corrupt, truncated or unreadable; restore the store's "
                      f"chunk files or write the store again")


def _guarded(base):
    """A ``zarr.Array`` selection method whose failure is one InputError naming the store."""
    @functools.wraps(base)
    def method(self, selection=Ellipsis, *args, **kwargs):
        try:
            return base(self, selection, *args, **kwargs)
        except _CALLER_ERRORS:
            raise
        except Exception as exc:
            _drain_pending_reads()
            info = self.store_info
            where = f"{info.path} (array '{info.array}')" if info and info.array else (info.path if info else "store")
            raise _read_error(where, selection, self.shape, exc) from None
    return method


@dataclass(frozen=False, repr=False, eq=False)
class StoreArray(zarr.Array):
    """A ``zarr.Array`` opened read-only by :func:`read_zarr`, with its :class:`StoreInfo`; every read
    (``[]``, ``oindex``, ``vindex``, ``blocks``, ``np.asarray``) that fails raises one InputError."""

    store_info: StoreInfo | None = None

    get_basic_selection = _guarded(zarr.Array.get_basic_selection)
    get_orthogonal_selection = _guarded(zarr.Array.get_orthogonal_selection)
    get_mask_selection = _guarded(zarr.Array.get_mask_selection)
    get_coordinate_selection = _guarded(zarr.Array.get_coordinate_selection)
    get_block_selection = _guarded(zarr.Array.get_block_selection)


class StoreView:
    """A store array seen as 3-D ``[z, y, x]``: ``lead`` leading length-1 axes (t, c) indexed away and
    values converted to ``dtype`` as they are read. Has ``shape``, ``dtype``, ``chunks`` and basic
    slicing to numpy (``dask.array.from_array(view, chunks=view.chunks)`` works); reads nothing itself."""

    def __init__(self, array: StoreArray, lead: int, dtype) -> None:
        self.array, self.lead, self.dtype = array, int(lead), np.dtype(dtype)
        self.shape = tuple(int(n) for n in array.shape[self.lead:])
        self.chunks = tuple(int(n) for n in array.chunks[self.lead:])
        self.ndim = len(self.shape)
        self.store_info = array.store_info

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    @property
    def nbytes(self) -> int:
        return self.size * self.dtype.itemsize

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, key) -> np.ndarray:
        key = key if isinstance(key, tuple) else (key,)
        out = np.asarray(self.array[(0,) * self.lead + key])
        return out.astype(self.dtype, copy=False)

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        out = self[...]
        return out if dtype is None else out.astype(dtype, copy=False)

    def __repr__(self) -> str:
        return f"<StoreView {self.shape} {self.dtype} of {self.array!r}>"


def read_block(voxels, selection, source: str = "") -> np.ndarray:
    """``voxels[selection]`` as a numpy array, for any voxels (array, memmap, store); a read that fails is
    one InputError naming ``source`` (a :class:`StoreArray`'s own message is kept)."""
    try:
        return np.asarray(voxels[selection])
    except _CALLER_ERRORS:
        raise
    except Exception as exc:
        raise _read_error(source or "volume", selection, voxels.shape, exc) from None


# --------------------------------------------------------------------------------------
# metadata
# --------------------------------------------------------------------------------------

def _codec_words(arr) -> str:
    words = []
    for c in (*arr.filters, *arr.compressors):
        name = getattr(c, "codec_id", None) or type(c).__name__.removesuffix("Codec").lower()
        cname = getattr(c, "cname", None)
        words.append(f"{name} {getattr(cname, 'value', cname)}" if cname is not None else name)
    return ", ".join(words) or "uncompressed"


def _open_array(folder: Path, src: str, fmt: int) -> zarr.Array:
    node = read_node(folder, src)
    if node.kind != "array" or node.zarr_format != fmt:
        raise InputError(f"{src}: {folder} is a Zarr format {node.zarr_format} {node.kind}, not an array of "
                         f"format {fmt}; the store is damaged or not an OME-Zarr image")
    try:
        return zarr.open_array(str(folder), mode="r", zarr_format=fmt)
    except Exception as e:
        raise InputError(f"{src}: zarr {zarr.__version__} cannot open the array {folder} ({type(e).__name__}: "
                         f"{one_line(e)}); its metadata is damaged or uses a codec or feature zarr does not know")


def _check_shape(arr, names, src: str) -> int:
    """Refuse a shape or chunk that cannot be read; returns the number of leading (t, c) axes."""
    shape, lead = tuple(int(n) for n in arr.shape), arr.ndim - 3
    for k in range(lead):
        if shape[k] != 1:
            raise InputError(f"{src}: axis '{names[k]}' has {shape[k]} entries; mrviewer reads one scalar volume "
                             f"(one time point and channel): write that one out as its own image")
    nz, ny, nx = shape[lead:]
    check_dims(src, (nx, ny, nz), "the array's metadata declares")
    refuse_2d(src, (nx, ny, nz))
    chunk = tuple(int(c) for c in arr.chunks)
    if min(chunk) < 1:
        raise InputError(f"{src}: chunk shape {chunk} has an edge of 0; the array's metadata is damaged")
    limits.check_memory(src, math.prod(chunk) * np.dtype(arr.dtype).itemsize,
                        f"a chunk of {' x '.join(map(str, chunk))} {arr.dtype}", copies=4,
                        fix="write the store with smaller chunks (mrviewer convert writes 64^3)")
    return lead


def _voxels(arr, lead: int, src: str, info: StoreInfo, notes: list[str]):
    """The level-0 array as the Volume's voxels: the StoreArray, or a StoreView when axes or dtype must change."""
    dt = np.dtype(arr.dtype)
    if dt.kind == "b":
        target = np.dtype(np.uint8)
    elif dt.kind == "f" and dt != np.float32 and dt.itemsize in (2, 8):
        target = np.dtype(np.float32)
        notes.append(f"{dt} voxels converted to float32 as they are read")
    elif dt.kind in "iu" or dt == np.float32:
        target = dt
    else:
        raise InputError(f"{src}: voxel type {dt} is not a real scalar; mrviewer reads integer or float volumes")
    sa = StoreArray(arr._async_array, store_info=info)
    return sa if lead == 0 and target == dt else StoreView(sa, lead, target)


# --------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------

def read_zarr(path, *, spacing=None, notes: list[str] | None = None) -> Volume:
    """Open a Zarr store (OME-Zarr image or plain 3-D array, see the module doc) as a lazy Volume.

    Only metadata is read; ``Volume.voxels`` is a :class:`StoreArray` (or :class:`StoreView`). ``spacing``
    (the ``--spacing`` option, (sx, sy, sz) mm) is used for a plain array without a ``spacing`` attribute.
    Bad metadata is one :class:`~mrviewer.errors.InputError` naming the file and the fix.
    """
    path = Path(path)
    src = str(path)
    notes = [] if notes is None else notes
    if not path.is_dir():
        raise InputError(f"{src}: not a folder; a Zarr store is a folder (unzip a zipped store first)")
    node = read_node(path, src)
    if node.kind == "array":
        return _plain_array(path, src, node, spacing, notes)
    ms, version, count = first_multiscale(node.attrs, node.attrs_file)
    if ms is None:
        if "bioformats2raw.layout" in node.attrs and is_zarr_store(path / "0"):
            notes.append("bioformats2raw layout: read its image '0'")
            return read_zarr(path / "0", spacing=spacing, notes=notes)
        members = sorted(p.name for p in path.iterdir() if is_zarr_store(p))[:5]
        raise InputError(f"{src}: a Zarr group without OME-NGFF 'multiscales' metadata; give an OME-Zarr image "
                         f"or one of its arrays ({', '.join(members) or 'it has none'})")
    if spacing is not None:
        notes.append("--spacing ignored: an OME-Zarr image carries its own geometry")
    if count > 1:
        notes.append(f"the store holds {count} multiscale images; read the first")
    return _image(path, src, node, ms, version, notes)


def _image(path: Path, src: str, node: ZarrNode, ms: dict, version: str, notes: list[str]) -> Volume:
    where = node.attrs_file
    datasets = ms.get("datasets")
    if not isinstance(datasets, list) or not datasets or not all(isinstance(d, dict) for d in datasets):
        raise bad_metadata(where, "multiscale 'datasets' is not a non-empty list of objects")
    apath = datasets[0].get("path")
    if not isinstance(apath, str) or not apath.strip("/") or apath.startswith("/") or ".." in apath.split("/"):
        raise bad_metadata(where, f"dataset path {apath!r} is not a relative path inside the store")
    if not (path / apath).is_dir():
        raise InputError(f"{src}: level 0 '{apath}' named by the multiscale metadata is missing ({path / apath} "
                         f"does not exist); the store is incomplete: copy it again or write it again")
    arr = _open_array(path / apath, src, node.zarr_format)
    axes = checked_axes(ms.get("axes"), arr.ndim, where)
    names = [n for n, _, _ in axes]
    lead = _check_shape(arr, names, src)
    s, t = compose_transforms(datasets[0].get("coordinateTransformations"), arr.ndim, where, "dataset 0", required=True)
    s2, t2 = compose_transforms(ms.get("coordinateTransformations"), arr.ndim, where, "multiscale", required=False)
    s, t = s * s2, t * s2 + t2
    mm = mm_factors(axes, where, notes)
    sp_mm, origin_mm = s[-3:] * mm, t[-3:] * mm
    check_spacing_range(where, sp_mm)
    mrv = mrviewer_attrs(node.attrs, where, notes)
    if "affine" in mrv:
        affine = mrv["affine"]
        norms = np.linalg.norm(affine[:3, :3], axis=0)
        check_spacing_range(where, norms)
        if not np.allclose(np.sort(norms), np.sort(sp_mm), rtol=1e-4):
            notes.append("mrviewer.affine's spacing differs from the NGFF scale of level 0: used the affine")
    else:
        affine = ngff_affine(names[-3:], sp_mm, origin_mm, notes)
        notes.append("orientation assumed: no mrviewer affine, the NGFF axes x, y, z taken as patient LPS "
                     "(+x left, +y posterior, +z superior)")
    if "source" in mrv:
        notes.append(f"written by mrviewer from {mrv['source']}")
    paths, factors, offsets = _levels(datasets, arr.ndim, where, s, t, s2, t2)
    info = StoreInfo(path=src, array=apath, zarr_format=node.zarr_format, ngff=version, levels=len(datasets),
                     chunks=tuple(int(c) for c in arr.chunks[lead:]), nchunks=int(arr.nchunks),
                     codecs=_codec_words(arr), value_range=mrv.get("value_range"), level_paths=paths,
                     level_factors=factors, level_offsets=offsets)
    voxels = _voxels(arr, lead, src, info, notes)
    return finish_lazy_volume(voxels, affine, src, notes, modality=mrv.get("modality"), unit=mrv.get("unit"),
                              name_hint=src, value_range=mrv.get("value_range"))


def _levels(datasets, ndim: int, where, s0, t0, s2, t2):
    """The multiscale levels whose paths and transforms are sound, in order from level 0: their paths, voxel
    sizes over level 0's and first voxel centres in level 0's voxels ([z, y, x]). The list stops at the first
    level that is not (a damaged coarse level costs its first picture, not the volume)."""
    paths, factors, offsets = [], [], []
    for d in datasets:
        p = d.get("path")
        if not isinstance(p, str) or not p.strip("/") or p.startswith("/") or ".." in p.split("/"):
            break
        try:
            s, t = compose_transforms(d.get("coordinateTransformations"), ndim, where, "a dataset", required=True)
        except InputError:
            break
        s, t = s * s2, t * s2 + t2
        f, o = s[-3:] / s0[-3:], (t[-3:] - t0[-3:]) / s0[-3:]
        if not (np.all(np.isfinite(f)) and np.all(f >= 1) and np.all(np.isfinite(o))):
            break
        paths.append(p)
        factors.append(tuple(float(x) for x in f))
        offsets.append(tuple(float(x) for x in o))
    return tuple(paths), tuple(factors), tuple(offsets)


def open_level(info: StoreInfo, k: int):
    """Multiscale level ``k`` of the store (:attr:`StoreInfo.level_paths`) opened lazily, [z, y, x], read in the
    dtype the volume's voxels have (a :class:`StoreArray` or :class:`StoreView`); a damaged level is one
    InputError naming it."""
    src = info.path
    arr = _open_array(Path(info.path) / info.level_paths[k], src, info.zarr_format)
    if arr.ndim < 3:
        raise InputError(f"{src}: level {k} ('{info.level_paths[k]}') is {arr.ndim}-D; the store is damaged")
    lead = arr.ndim - 3
    if any(int(n) != 1 for n in arr.shape[:lead]):
        raise InputError(f"{src}: level {k} ('{info.level_paths[k]}') has shape {tuple(arr.shape)}, unlike level 0")
    return _voxels(arr, lead, src, info, [])


def read_level(info: StoreInfo, k: int) -> np.ndarray:
    """Multiscale level ``k`` of the store read whole (:func:`open_level`), after a check that it fits memory."""
    level = open_level(info, k)
    limits.check_memory(info.path, math.prod(level.shape) * np.dtype(level.dtype).itemsize,
                        f"level {k} of the store", copies=2, fix="give a smaller --budget")
    return read_block(level, Ellipsis, info.path)


def _plain_array(path: Path, src: str, node: ZarrNode, spacing, notes: list[str]) -> Volume:
    arr = _open_array(path, src, node.zarr_format)
    if arr.ndim != 3:
        raise InputError(f"{src}: a {arr.ndim}-D Zarr array of shape {tuple(arr.shape)}; mrviewer reads 3-D "
                         f"arrays [z, y, x] (an OME-Zarr image of more axes: open the image's group)")
    _check_shape(arr, ["z", "y", "x"], src)
    if "spacing" in node.attrs:
        sp = finite_numbers(node.attrs["spacing"], 3, node.attrs_file, "attribute 'spacing' [sx, sy, sz]")
        if spacing is not None:
            notes.append("--spacing ignored: the array's 'spacing' attribute gives it")
    elif spacing is not None:
        sp = np.array(spacing, dtype=np.float64)
    else:
        sp = np.ones(3)
        notes.append("no 'spacing' attribute: spacing taken as 1 x 1 x 1 mm (give --spacing sx,sy,sz)")
    check_spacing_range(node.attrs_file, sp)
    if is_ngff_image(path.parent):
        notes.append(f"this array is a level of the OME-Zarr image {path.parent}: open that folder for its geometry")
    notes.append("array axes taken as [z, y, x], origin 0, axes along LPS")
    info = StoreInfo(path=src, array="", zarr_format=node.zarr_format, ngff=None, levels=1,
                     chunks=tuple(int(c) for c in arr.chunks), nchunks=int(arr.nchunks),
                     codecs=_codec_words(arr), value_range=None)
    return finish_lazy_volume(_voxels(arr, 0, src, info, notes), np.diag([*sp, 1.0]), src, notes, name_hint=src)


def store_disk_usage(path, max_files: int = 200_000) -> tuple[int, int, bool]:
    """(bytes, files, complete) of the files under a store folder; stops after ``max_files`` files
    (``complete`` False) so that a store of millions of chunks costs no long walk."""
    total = files = 0
    for root, _, names in os.walk(path):
        for n in names:
            try:
                total += os.lstat(os.path.join(root, n)).st_size
            except OSError:
                continue
            files += 1
            if files >= max_files:
                return total, files, False
    return total, files, True
