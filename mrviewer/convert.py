"""Write any readable volume as an OME-Zarr multiscale image, chunk by chunk (``mrviewer convert``).

Owns the OME-Zarr layout mrviewer writes (:class:`Layout`) and the conversion's streaming and atomic write;
mrviewer's reader of such stores is :mod:`mrviewer.reading.zarr_store`.

The layout (issue 16's conventions: OME-NGFF 0.4, Zarr format 2):

* one group; datasets ``"0"``, ``"1"``, ... with ``chunk``-voxel chunks on every axis (a multiple of
  the block size), Blosc zstd, the source's dtype; axes z, y, x in millimetres;
* **level 0 in LPS order** for a volume aligned with the patient axes (within
  :data:`mrviewer.mpr.OBLIQUE_DEG`; :func:`mrviewer.mpr.patient_axes` matches them): x runs to the
  patient's left, y posterior, z superior, by exact flips and a transpose. The stored affine ``A P``
  (``P`` the index permutation with flips) is diagonal-positive, so NGFF's ``scale`` and ``translation``
  alone place every voxel centre in LPS mm, as napari, Fiji and Neuroglancer show it. An oblique volume
  keeps its own voxel order (a note: NGFF's transform leaves out the rotation that mrviewer's ``affine``
  keeps);
* level ``k``: ``ceil(n / 2^k)`` voxels per axis, voxel ``j`` the mean of the level-0 voxels
  ``j 2^k .. j 2^k + 2^k - 1`` present (edge cells: those they have), from exact sums carried from level
  to level (:func:`sum_dtype`), so level ``k`` is the mean of level 0's 2^k-cubes, not a mean of rounded
  means; integers rounded (``numpy.rint``, exact to +-0.5) as :mod:`mrviewer.preprocess.blocking` rounds
  its block pyramid. Scale ``2^k`` x level 0's, translation level 0's + ``(2^k - 1) / 2`` x its spacing
  (the cell's centre), ``"type": "mean"``; down to the first level whose every axis is <= ``chunk``;
* ``.zattrs["mrviewer"]``: ``version`` 1, ``affine`` (level 0 as stored), ``modality``, ``unit``,
  ``source``, ``value_range``.

Streaming: passes of :data:`PASS_LEVELS` levels, each box by box (``chunk * 2^PASS_LEVELS`` voxels of
its base level per axis), one dask graph per box: the box is ``dask.array.from_array`` of the source's
matching box (a numpy array, a ``numpy.memmap`` or a ``zarr.Array``, read in pieces that its flips and
transpose turn into chunks aligned with the store's), the sums ``dask.array.coarsen``, the writes
:func:`dask.array.store`. A pass leaves the exact sums of its top level to the next one in a hidden
array. Memory is the state of one box's graph and a few chunks per thread, whatever the volume's size
(tests/test_convert.py measures it). The scheduler is dask's local threaded one, always: the writes go
through this process's :class:`_Guard` into a local folder. The multiscales metadata is written and
validated by ome-zarr-py (:func:`ome_zarr.writer.write_multiscales_metadata`, format 0.4); its
``write_multiscale`` names the datasets ``s0``, ``s1``, ... and stores whole levels, so not the arrays.

Atomic: all goes into a hidden folder beside ``out``, renamed to ``out`` at the end; after a failure or
Ctrl-C it is removed once the writes in flight have finished. An existing ``out`` is refused unless
``overwrite`` (and then only a Zarr store is replaced).
"""
from __future__ import annotations

import itertools
import os
import shutil
import sys
import tempfile
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError, printable

#: mrviewer's default block edge (voxels), of which a chunk edge must be a multiple.
BLOCK_SIZE = 16
#: Default chunk edge (voxels): 4 blocks of 16.
CHUNK = 64
#: Largest chunk edge: a 256^3 chunk is 32 MiB of int16 (its sums and mean 64 and 128 MiB), a few per thread.
MAX_CHUNK = 256
#: The NGFF axes of every level, [z, y, x] in millimetres.
AXES = [{"name": n, "type": "space", "unit": "millimeter"} for n in ("z", "y", "x")]
#: The version of ``.zattrs["mrviewer"]``.
ATTRS_VERSION = 1
#: The hidden folder, inside the temporary store, of the exact sums a pass leaves to the next.
SUMS = ".mrviewer-sums"


@dataclass(frozen=True)
class Layout:
    """Where each voxel of the source goes, and the levels of the store (pure: nothing is read).

    ``order[q]`` / ``flip[q]``: the source array axis that stored axis ``q`` (z, y, x) comes from, and
    whether it runs the other way; ``affine``: voxel index (x, y, z, 1) of level 0 as stored -> LPS mm;
    ``spacing``: its (sx, sy, sz) mm; ``shapes``: every level's (nz, ny, nx); ``chunks``: (cz, cy, cx) of
    every level; ``note``: why the store is not in LPS order (an oblique volume), else None.
    """

    order: tuple
    flip: tuple
    affine: np.ndarray
    spacing: tuple
    shapes: tuple
    chunks: tuple
    note: str | None

    @property
    def reoriented(self) -> bool:
        return self.order != (0, 1, 2) or any(self.flip)

    def transforms(self, level: int) -> list[dict]:
        """NGFF 0.4 ``coordinateTransformations`` of ``level`` ([z, y, x] order): scale, then translation."""
        f = 2.0 ** level
        sp = np.array(self.spacing[::-1], dtype=np.float64)           # (sz, sy, sx)
        t0 = np.asarray(self.affine[:3, 3], dtype=np.float64)[::-1]
        return [{"type": "scale", "scale": [float(v) for v in sp * f]},
                {"type": "translation", "translation": [float(v) for v in t0 + (f - 1.0) / 2.0 * sp]}]


def level_shapes(shape, chunk: int, levels: int | None = None) -> tuple:
    """Shapes of the pyramid's levels: ``ceil(n / 2^k)`` per axis, down to the first level whose every
    axis is <= ``chunk``, or ``levels`` levels (refused beyond the level of one voxel)."""
    shapes = [tuple(int(n) for n in shape)]
    if levels is None:
        while max(shapes[-1]) > chunk:
            shapes.append(tuple(-(-n // 2) for n in shapes[-1]))
        return tuple(shapes)
    most = 1 + int(np.ceil(np.log2(max(shapes[0])))) if max(shapes[0]) > 1 else 1
    if not 1 <= int(levels) <= most:
        raise InputError(f"--levels {levels}: a {'x'.join(map(str, shape[::-1]))} volume has 1 to {most} levels "
                         f"(halving down to one voxel); give a number in that range")
    while len(shapes) < int(levels):
        shapes.append(tuple(-(-n // 2) for n in shapes[-1]))
    return tuple(shapes)


def check_chunk(chunk: int, block_size: int) -> int:
    """``chunk`` as an int, refused unless a positive multiple of ``block_size`` (a power of two)."""
    from .preprocess.blocking import check_block_size
    try:
        bs = check_block_size(block_size)
    except ValueError as exc:
        raise InputError(f"block size: {exc}") from None
    if int(chunk) != chunk or chunk < bs or int(chunk) % bs:
        raise InputError(f"--chunk {chunk}: chunks must be a multiple of the block size {bs} "
                         f"(e.g. {max(bs, 4 * bs)}), so that blocks never straddle chunks")
    if chunk > MAX_CHUNK:
        raise InputError(f"--chunk {chunk}: at most {MAX_CHUNK} voxels (a few chunks per thread are in memory); "
                         f"the default is {CHUNK}")
    return int(chunk)


def layout(volume, *, block_size: int = BLOCK_SIZE, chunk: int = CHUNK, levels: int | None = None) -> Layout:
    """The store's layout for ``volume``: LPS order for an aligned volume, its own order for an oblique one.

    The new index ``x'_p`` along LPS axis ``p`` is the old index ``i_a`` along voxel axis
    ``a = voxel_axis[p]``, reversed where ``sign[p] < 0``: ``i = P x'`` with ``P[a, p] = sign[p]`` and
    ``P[a, 3] = n_p - 1`` for a reversed axis, so the stored affine is ``A P``.
    """
    from .mpr import OBLIQUE_DEG, patient_axes
    chunk = check_chunk(chunk, block_size)
    axes = patient_axes(volume)
    note = None
    if axes.oblique_deg > OBLIQUE_DEG:
        note = (f"{volume.source or 'volume'} is oblique (a voxel axis is {axes.oblique_deg:.1f} deg from its "
                f"patient axis): the store keeps its voxel order {volume.orientation_code()}, and NGFF's scale and "
                f"translation leave out the rotation that mrviewer's own 'affine' attribute keeps")
        order, flip, affine, spacing = (0, 1, 2), (False, False, False), volume.affine.copy(), volume.spacing
        shape = tuple(volume.voxels.shape)
    else:
        perm = np.zeros((4, 4))
        perm[3, 3] = 1.0
        for p in range(3):
            a = axes.voxel_axis[p]
            perm[a, p] = axes.sign[p]
            perm[a, 3] = 0.0 if axes.sign[p] > 0 else axes.dims[p] - 1
        affine = volume.affine @ perm
        # stored array axis q is LPS axis 2 - q, from source array axis 2 - voxel_axis[2 - q]
        order = tuple(2 - axes.voxel_axis[2 - q] for q in range(3))
        flip = tuple(axes.sign[2 - q] < 0 for q in range(3))
        spacing, shape = tuple(axes.spacing), tuple(axes.dims[::-1])
    return Layout(order=order, flip=flip, affine=affine, spacing=tuple(float(s) for s in spacing),
                  shapes=level_shapes(shape, chunk, levels), chunks=(chunk,) * 3, note=note)


#: Levels one pass adds to its base. A pass works box by box, ``chunk * 2^PASS_LEVELS`` voxels of its base
#: level per axis (64 chunks), one dask graph each: a few hundred tasks' state, whatever the volume's size.
PASS_LEVELS = 2


class _Region:
    """A box ``[start, stop)`` of an array-like, read on indexing (what one box's graph reads)."""

    def __init__(self, array, start, stop) -> None:
        self.array, self.start = array, tuple(int(a) for a in start)
        self.shape = tuple(int(b) - int(a) for a, b in zip(start, stop))
        self.dtype, self.ndim = np.dtype(array.dtype), 3

    def __getitem__(self, index):
        return self.array[tuple(slice(o + (s.start or 0), o + (n if s.stop is None else s.stop))
                                for s, o, n in zip(index, self.start, self.shape))]


def _source_chunks(shape, lay: Layout) -> tuple:
    """Chunks of a source box such that, flipped and transposed, they are ``lay.chunks`` from its index 0."""
    out = [None] * 3
    for q, i in enumerate(lay.order):
        n, c = int(shape[i]), lay.chunks[q]
        full, rest = divmod(n, c)
        ch = (c,) * full + ((rest,) if rest else ())
        out[i] = ch[::-1] if lay.flip[q] else ch
    return tuple(out)


def level0_box(voxels, lay: Layout, start, stop):
    """The dask array of the stored level 0's box ``[start, stop)`` ([z, y, x] as stored): the matching box
    of the source, read in pieces that its flips and transpose turn into chunks aligned with the store's."""
    import dask.array as da
    lo, hi, flips = [0] * 3, [0] * 3, [slice(None)] * 3
    for q, i in enumerate(lay.order):
        n = int(voxels.shape[i])
        lo[i], hi[i] = (n - stop[q], n - start[q]) if lay.flip[q] else (start[q], stop[q])
        if lay.flip[q]:
            flips[i] = slice(None, None, -1)
    box = _Region(voxels, lo, hi)
    x = da.from_array(box, chunks=_source_chunks(box.shape, lay), name=False, lock=False)
    return x[tuple(flips)].transpose(lay.order)


def _counts(lo: int, hi: int, level: int, n0: int) -> np.ndarray:
    """Level-0 voxels in cells ``lo .. hi - 1`` of ``level`` along an axis of ``n0`` voxels."""
    j = np.arange(lo, hi, dtype=np.int64)
    f = 1 << level
    return np.minimum((j + 1) * f, n0) - j * f


def _integer(dtype) -> bool:
    return np.issubdtype(dtype, np.integer) or np.dtype(dtype) == np.bool_


def sum_dtype(dtype, level: int) -> np.dtype:
    """The exact accumulator of the sums over ``8^level`` voxels of ``dtype``: int32 while it cannot overflow
    (16-bit data down to level 5), else int64; float64 for floating-point data."""
    if not _integer(dtype):
        return np.dtype(np.float64)
    info = np.iinfo(np.uint8 if np.dtype(dtype) == np.bool_ else dtype)
    return np.dtype(np.int32 if 8 ** level * max(-int(info.min), int(info.max)) < 2 ** 31 else np.int64)


def _cell_sum(x: np.ndarray, axis=None, dtype=None) -> np.ndarray:
    """Sums over the 2x2x2 cells of ``x`` reshaped ``(a, 2, b, 2, c, 2)``, ``axis`` (1, 3, 5) (the reduction
    of :func:`dask.array.coarsen`): pairwise strided adds along z, y, x in ``dtype``, as
    :mod:`mrviewer.preprocess.blocking` does; 12x faster than ``numpy.sum`` over three axes (64^3 int16).
    Without ``axis`` (dask's call for the result's type) it is ``numpy.sum``."""
    if axis is None:
        return np.sum(x, dtype=dtype)
    assert tuple(axis) == (1, 3, 5) and x.ndim == 6
    s = np.add(x[:, 0], x[:, 1], dtype=dtype)
    s = s[:, :, 0] + s[:, :, 1]
    return s[..., 0] + s[..., 1]


def _mean_block(s: np.ndarray, level: int, shape0, dtype, offset, block_info=None) -> np.ndarray:
    """A block of ``level`` (its box starts at ``offset`` + the block's place): its sums over the level-0
    voxels divided by their number, in ``dtype`` (integers rounded, ``numpy.rint``, as the block pyramid of
    :mod:`mrviewer.preprocess.blocking`). The count is ``8^level`` but at the volume's far edges."""
    loc = block_info[0]["array-location"]
    cz, cy, cx = (_counts(o + lo, o + hi, level, n) for (lo, hi), o, n in zip(loc, offset, shape0))
    full = 8 ** level
    if cz.min() * cy.min() * cx.min() == full:
        mean = s / float(full)
    else:
        mean = s / ((cz[:, None] * cy[None, :])[:, :, None] * cx[None, None, :])    # exact count per cell
    if _integer(dtype):
        np.rint(mean, out=mean)
    return mean.astype(dtype)


def box_levels(sums, base: int, top: int, origin, lay: Layout, dtype) -> list:
    """Levels ``base + 1 .. top`` of one box (dask arrays chunked as ``lay.chunks``) from the exact sums of
    level ``base`` over it (level 0: the voxels), with the sums of ``top`` last: ``[(mean, sums), ...]``.

    Level ``k``'s sums are level ``k - 1``'s summed over 2x2x2 cells (:func:`dask.array.coarsen`, in
    :func:`sum_dtype`); an odd axis (only at the volume's far edge: boxes start at multiples of
    ``chunk * 2^PASS_LEVELS``) is padded with one zero first, which adds nothing to a sum; the mean
    divides by the level-0 voxels each cell holds."""
    import dask.array as da
    c, out = lay.chunks, []
    for k in range(base + 1, top + 1):
        pad = [(0, n % 2) for n in sums.shape]
        if any(p for _, p in pad):
            sums = da.pad(sums, pad, mode="constant").rechunk(c)
        sums = da.coarsen(_cell_sum, sums, {0: 2, 1: 2, 2: 2}, dtype=sum_dtype(dtype, k)).rechunk(c)
        offset = tuple(int(o) >> (k - base) for o in origin)
        out.append((sums.map_blocks(_mean_block, k, lay.shapes[0], dtype, offset, dtype=dtype), sums))
    return out


class _Target:
    """A :func:`dask.array.store` target: a Zarr array written through a :class:`_Guard`, counted in the
    progress bar (``counted``), keeping the range of the values given (``ranged``: level 0's, no extra task)."""

    def __init__(self, array, guard: "_Guard", counted: bool = True, ranged: bool = False) -> None:
        self.array, self.guard, self.counted, self.ranged = array, guard, counted, ranged
        self.shape, self.dtype, self.ndim = array.shape, array.dtype, array.ndim
        self.lo, self.hi = np.inf, -np.inf

    def __setitem__(self, key, value) -> None:
        with self.guard:
            self.array[key] = value
            lo, hi = (float(value.min()), float(value.max())) if self.ranged else (self.lo, self.hi)
            with self.guard.cond:
                self.lo, self.hi = min(self.lo, lo), max(self.hi, hi)
                if self.counted:
                    self.guard.bar.update(1)


class _Guard:
    """The writes in flight (a context per write). After :meth:`shut` no write starts, and :meth:`shut`
    returns once those in flight have finished, so that the temporary folder can be removed without a late
    chunk re-creating it (after an error, dask's threads still finish the tasks they run)."""

    def __init__(self, bar) -> None:
        self.bar, self.cond, self.active, self.closed = bar, threading.Condition(), 0, False

    def __enter__(self) -> None:
        with self.cond:
            if self.closed:
                raise InputError("conversion stopped")
            self.active += 1

    def __exit__(self, *exc) -> None:
        with self.cond:
            self.active -= 1
            self.cond.notify_all()

    def shut(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.wait_for(lambda: self.active == 0)


def _compressor():
    from numcodecs import Blosc
    return Blosc(cname="zstd", clevel=3, shuffle=Blosc.SHUFFLE)


def _is_zarr_folder(path: Path) -> bool:
    """True for a folder holding Zarr metadata at its top (v2 ``.zgroup``/``.zarray`` or v3 ``zarr.json``)."""
    return path.is_dir() and any((path / n).is_file() for n in (".zgroup", ".zarray", "zarr.json"))


def check_out(out, overwrite: bool = False) -> Path:
    """``out`` as a Path, refused when it does not end in ``.zarr``, its folder is missing, or it exists
    (unless ``overwrite``, and then only a Zarr store)."""
    out = Path(out)
    if out.suffix.lower() != ".zarr":
        raise InputError(f"{printable(out)}: the output must be a folder named *.zarr (e.g. volume.ome.zarr)")
    if not out.parent.is_dir():
        raise InputError(f"{printable(out)}: the folder {printable(out.parent)} does not exist; create it first")
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise InputError(f"{printable(out)} exists; pass --overwrite to replace it, or choose another name")
        if out.is_symlink() or not _is_zarr_folder(out):
            raise InputError(f"{printable(out)} exists and is not a Zarr store; it is not replaced, even with "
                             f"--overwrite: remove it yourself or choose another name")
    return out


def _create(group, name: str, shape, chunks, dtype):
    return group.create_array(name, shape=shape, chunks=chunks, dtype=dtype, compressors=_compressor(),
                              fill_value=0, chunk_key_encoding={"name": "v2", "separator": "/"})


def _boxes(shape, edge: int):
    """The origins and ends of the boxes of edge ``edge`` tiling ``shape``."""
    for origin in itertools.product(*(range(0, int(n), edge) for n in shape)):
        yield origin, tuple(min(o + edge, int(n)) for o, n in zip(origin, shape))


def _write_levels(group, voxels, lay: Layout, guard: _Guard) -> tuple[float, float]:
    """Write every level into ``group``, pass after pass, box by box; the value range of level 0.

    Pass 1 reads the source and writes levels 0 .. PASS_LEVELS; where levels remain, it keeps the exact
    sums of its top level in a hidden array (removed at the end), the base of the next pass."""
    import dask
    import dask.array as da
    c, dtype, n_levels = lay.chunks, np.dtype(voxels.dtype), len(lay.shapes)
    levels = [_Target(_create(group, str(k), shape, c, dtype), guard, ranged=k == 0)
              for k, shape in enumerate(lay.shapes)]
    base, sums_src = 0, None
    while True:
        top = min(base + PASS_LEVELS, n_levels - 1)
        keep = None
        if top < n_levels - 1:
            keep = _Target(_create(group, f"{SUMS}/{top}", lay.shapes[top], c, sum_dtype(dtype, top)), guard, False)
        for start, stop in _boxes(lay.shapes[base], c[0] << PASS_LEVELS):
            if base == 0:
                box = level0_box(voxels, lay, start, stop)
            else:
                box = da.from_array(_Region(sums_src, start, stop), chunks=c, name=False, lock=False)
            parts = box_levels(box, base, top, start, lay, dtype)
            jobs = [(box, levels[0], 0)] if base == 0 else []          # (dask array, target, levels coarser)
            jobs += [(mean, levels[base + j], j) for j, (mean, _) in enumerate(parts, start=1)]
            if keep is not None:
                jobs.append((parts[-1][1], keep, top - base))
            stored = da.store([a for a, _, _ in jobs], [t for _, t, _ in jobs], lock=False, compute=False,
                              regions=[_slices(start, stop, j) for _, _, j in jobs])
            dask.compute(stored, scheduler="threads")
        if keep is None:
            return levels[0].lo, levels[0].hi
        base, sums_src = top, keep.array


def _slices(start, stop, shift: int) -> tuple:
    """The box ``[start, stop)`` of a level, seen ``shift`` levels coarser."""
    return tuple(slice(o >> shift, -(-e // (1 << shift))) for o, e in zip(start, stop))


def _write(tmp: Path, volume, lay: Layout, progress: bool, name: str) -> None:
    import zarr
    from ome_zarr.format import FormatV04
    with warnings.catch_warnings():               # ome-zarr 0.18's writer makes a deprecated Scaler at import
        warnings.simplefilter("ignore", DeprecationWarning)
        from ome_zarr.writer import write_multiscales_metadata
    from tqdm import tqdm
    group = zarr.open_group(str(tmp), mode="w", zarr_format=2)
    total = sum(int(np.prod([-(-n // c) for n, c in zip(shape, lay.chunks)])) for shape in lay.shapes)
    with tqdm(total=total, unit="chunk", desc=f"convert {name}", file=sys.stderr,
              disable=None if progress else True, leave=False) as bar:      # None: off when not a terminal
        guard = _Guard(bar)
        try:
            lo, hi = _write_levels(group, volume.voxels, lay, guard)
        finally:
            guard.shut()                      # no write starts now; those in flight have finished
    shutil.rmtree(tmp / SUMS, ignore_errors=True)
    datasets = [{"path": str(k), "coordinateTransformations": lay.transforms(k)} for k in range(len(lay.shapes))]
    write_multiscales_metadata(group, datasets, fmt=FormatV04(), axes=AXES, name=name)
    attrs = dict(group.attrs)
    rounded = ", rounded to the nearest integer" if _integer(volume.voxels.dtype) else ""
    attrs["multiscales"][0]["type"] = "mean"
    attrs["multiscales"][0]["metadata"] = {"method": "mrviewer.convert.box_levels",
                                           "description": f"2x2x2 mean from exact sums of level 0{rounded}"}
    attrs["mrviewer"] = {"version": ATTRS_VERSION, "affine": [[float(v) for v in row] for row in lay.affine],
                         "modality": str(volume.modality), "unit": str(volume.unit), "source": str(volume.source),
                         "value_range": [lo, hi]}
    group.attrs.put(attrs)


def convert(volume, out, *, block_size: int = BLOCK_SIZE, chunk: int = CHUNK, levels: int | None = None,
            progress: bool = True, overwrite: bool = False) -> Path:
    """Write ``volume`` as an OME-Zarr multiscale image at ``out`` (the module's layout), chunk by chunk.

    Parameters
    ----------
    volume : mrviewer.volume.Volume
        Its voxels may be a numpy array, a ``numpy.memmap`` or a ``zarr.Array``; never read whole.
    out : path
        The store to write, a folder named ``*.zarr``; refused when it exists unless ``overwrite``.
    block_size : int
        mrviewer's block edge; ``chunk`` must be a multiple of it.
    chunk : int
        Chunk edge in voxels, the same on every axis and level (default 64).
    levels : int, optional
        Number of levels; default: down to the first level whose every axis is <= ``chunk``.
    progress : bool
        A tqdm bar over the chunks written, on stderr (when it is a terminal).

    Returns
    -------
    Path
        ``out``. :func:`layout` tells the shapes and chunks; :func:`layout`'s ``note`` is the one
        note a conversion has (an oblique volume).

    Raises
    ------
    InputError
        A bad chunk, level count or output path, or a file-system error while writing (one line);
        nothing is left at ``out``.
    """
    lay = layout(volume, block_size=block_size, chunk=chunk, levels=levels)
    out = check_out(out, overwrite)
    name = out.name[:-len(".zarr")] or out.name
    if name.lower().endswith(".ome"):
        name = name[:-4]
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    except OSError as exc:
        raise InputError(f"{printable(out)}: cannot write in {printable(out.parent)} ({exc.strerror})") from None
    try:
        _write(tmp, volume, lay, progress, name)
        _replace(tmp, out)
    except OSError as exc:
        raise InputError(f"{printable(out)}: writing failed ({exc.strerror or exc}); nothing was written") from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


def _replace(tmp: Path, out: Path) -> None:
    """Rename ``tmp`` to ``out``; an existing ``out`` (checked to be a Zarr store) is moved aside first
    and removed only once the new store is in place."""
    if not (out.exists() or out.is_symlink()):
        os.rename(tmp, out)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
    os.rename(out, old / "store")
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old / "store", out)
        shutil.rmtree(old, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)
