"""NRRD ``.nrrd`` / ``.nhdr`` (pynrrd for the header and ASCII data; raw and compressed data read
here, sizes checked first), with detached data files.

Owns NRRD's reading (:func:`read_nrrd`); no state.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from .. import limits
from ..errors import InputError
from ..volume import Volume
from .checks import check_dims, finish_volume, one_line, refuse_2d


# --------------------------------------------------------------------------------------
# NRRD
# --------------------------------------------------------------------------------------

_NRRD_SPACES = {
    "left-posterior-superior": np.diag([1.0, 1.0, 1.0]), "lps": np.diag([1.0, 1.0, 1.0]),
    "right-anterior-superior": np.diag([-1.0, -1.0, 1.0]), "ras": np.diag([-1.0, -1.0, 1.0]),
    "left-anterior-superior": np.diag([1.0, -1.0, 1.0]), "las": np.diag([1.0, -1.0, 1.0]),
}


#: Longest NRRD header read (the header ends at the first blank line).
_NRRD_HEAD_LIMIT = 1 << 20


def _nrrd_header(path: Path, src: str) -> tuple[dict, int]:
    """(header fields, byte offset of attached data), reading at most 1 MiB of the file."""
    import io

    import nrrd

    with open(path, "rb") as fh:
        head = fh.read(_NRRD_HEAD_LIMIT)
        more = bool(fh.read(1))
    m = re.search(rb"\r?\n\r?\n", head)  # the first blank line ends the header
    if m:
        head = head[:m.end()]
    elif more:
        raise InputError(f"{src}: no end of the NRRD header (a blank line) in its first 1 MiB; "
                         f"not a NRRD file, or a corrupt one")
    cut = "" if m else "; truncated? no blank line ends the header"
    try:
        hdr = nrrd.read_header(io.BytesIO(head))
    except Exception as e:
        raise InputError(f"{src}: not a readable NRRD header ({type(e).__name__}: {one_line(e)}){cut}")
    if not m and "datafile" not in hdr and "data file" not in hdr:
        raise InputError(f"{src}: truncated: the NRRD header ends without the blank line before its data")
    return hdr, len(head)


def _nrrd_data_file(path: Path, src: str, hdr: dict) -> Path | None:
    name = hdr.get("datafile", hdr.get("data file"))
    if name is None:
        return None
    name = str(name)
    if name.upper().startswith("LIST") or "%" in name:
        raise InputError(f"{src}: NRRD 'data file: {name}' (one file per slice) is not supported; "
                         f"save the volume as one .nrrd")
    dpath = Path(name) if os.path.isabs(name) else path.parent / name
    limits.check_regular_file(dpath, f"the 'data file' of {src}")
    return dpath


def _nrrd_data(path: Path, src: str, hdr: dict, data_start: int, sizes: list[int]) -> np.ndarray:
    """Voxels in C order (the header axes reversed), read without trusting 'sizes': checked
    against the memory available and the file, and decompressed into a buffer of exactly
    that size (pynrrd would decompress all of a gzip stream first)."""
    import nrrd

    try:
        dtype = nrrd.reader._determine_datatype(hdr)
    except KeyError:
        raise InputError(f"{src}: NRRD 'type: {hdr.get('type')}' is not a NRRD scalar type; the header is corrupt")
    n = int(np.prod(sizes, dtype=np.int64))
    nbytes = n * dtype.itemsize
    what = f"'sizes: {' '.join(str(v) for v in sizes)}' of type {hdr.get('type')}"
    limits.check_memory(src, nbytes, what)
    enc = str(hdr.get("encoding", "")).lower()
    skip = int(hdr.get("byteskip", hdr.get("byte skip", 0)))
    lines = int(hdr.get("lineskip", hdr.get("line skip", 0)))
    dpath = _nrrd_data_file(path, src, hdr)
    if enc not in ("raw", "gzip", "gz", "bzip2", "bz2") or (skip < 0 and enc != "raw") or lines < 0:
        with open(path, "rb") as fh:  # ASCII text (bounded by the file's size): pynrrd
            fh.seek(data_start)
            flat = nrrd.read_data(hdr, fh, src, index_order="C").reshape(-1)
        return flat.reshape(sizes[::-1])
    dsrc = str(dpath or path)
    with open(dpath or path, "rb") as fh:
        fh.seek(0 if dpath else data_start)
        for _ in range(lines):
            fh.readline(_NRRD_HEAD_LIMIT)
        flat = _nrrd_stored(fh, dsrc, enc, skip, dtype, n, what)
    return flat.reshape(sizes[::-1])


def _nrrd_stored(fh, dsrc: str, enc: str, skip: int, dtype: np.dtype, n: int, what: str) -> np.ndarray:
    nbytes = n * dtype.itemsize
    if enc == "raw":
        size = os.fstat(fh.fileno()).st_size
        start = size - nbytes if skip == -1 else fh.tell() + skip  # byte skip -1: the data ends the file
        limits.check_fits_file(dsrc, nbytes, size if skip == -1 else size - start, what)
        fh.seek(start)
        return np.fromfile(fh, dtype=dtype, count=n)
    if enc in ("gzip", "gz"):
        buf, more = limits.inflate_exact(fh, dsrc, nbytes, what, skip=skip)
    else:
        import bz2

        buf = limits.empty_bytes(nbytes)
        stream = bz2.BZ2File(fh)
        if skip:
            limits.read_into(stream, limits.empty_bytes(skip))
        filled, more = limits.read_into(stream, buf)
        if filled < nbytes:
            raise InputError(f"{dsrc}: truncated: the {enc} data holds {filled:,} bytes, {what} needs {nbytes:,}")
    if more:
        raise InputError(f"{dsrc}: the {enc} data holds more than the {nbytes:,} bytes {what} declares; "
                         f"the 'sizes' or 'type' field is wrong")
    return buf.view(dtype)


def _check_nrrd_vectors(src: str, hdr: dict, dirs: np.ndarray, sizes: list[int]) -> None:
    """'space directions': one 3-D vector (or none) per axis; 'space origin': one 3-D point."""
    if dirs.ndim != 2 or dirs.shape != (len(sizes), 3):
        raise InputError(f"{src}: NRRD 'space directions' of shape {dirs.shape} for {len(sizes)} axes ('sizes'); "
                         f"mrviewer needs one 3-D vector (or none) per axis")
    origin = hdr.get("space origin")
    if origin is not None and np.asarray(origin).size != 3:
        raise InputError(f"{src}: NRRD 'space origin' has {np.asarray(origin).size} value(s); mrviewer needs a "
                         f"3-D point")


def read_nrrd(path: Path, notes: list[str]) -> Volume:
    src = str(path)
    hdr, data_start = _nrrd_header(path, src)
    sizes = [int(s) for s in np.atleast_1d(hdr.get("sizes", []))]
    if not sizes:
        raise InputError(f"{src}: NRRD header without 'sizes'")
    check_dims(src, sizes)
    dirs = hdr.get("space directions")
    if dirs is not None:
        dirs = np.asarray(dirs, dtype=np.float64)
        _check_nrrd_vectors(src, hdr, dirs, sizes)
        spatial = [i for i in range(len(sizes)) if np.all(np.isfinite(dirs[i]))]
    else:
        kinds = [str(k).lower() for k in hdr.get("kinds", ["domain"] * len(sizes))]
        spatial = [i for i, k in enumerate(kinds) if k in ("domain", "space")]
    other = [i for i in range(len(sizes)) if i not in spatial]
    if any(sizes[i] > 1 for i in other):
        raise InputError(f"{src}: {len(other)} non-spatial axis/axes of size {[sizes[i] for i in other]} "
                         f"(vector/multi-component data); mrviewer reads scalar volumes")
    if len(spatial) < 3:
        refuse_2d(src, [sizes[i] for i in spatial])
    if len(spatial) > 3:
        raise InputError(f"{src}: {len(spatial)}-D NRRD; mrviewer reads 3-D scalar volumes")
    try:
        data = _nrrd_data(path, src, hdr, data_start, sizes)
    except (InputError, MemoryError):
        raise
    except Exception as e:
        raise InputError(f"{src}: truncated or corrupt NRRD data ({type(e).__name__}: {one_line(e)})")
    # C order: data axes are the header axes reversed; drop size-1 non-spatial axes.
    keep = [len(sizes) - 1 - i for i in spatial]
    drop = tuple(a for a in range(data.ndim) if a not in keep)
    if drop:
        data = data.squeeze(axis=drop)
    space = str(hdr.get("space", "")).lower()
    affine = np.eye(4)
    if dirs is not None:
        D = dirs[spatial][:, :3].T  # columns = axis directions (x, y, z)
        origin = np.asarray(hdr.get("space origin", np.zeros(3)), dtype=np.float64)[:3]
        if space in _NRRD_SPACES:
            flip = _NRRD_SPACES[space]
        else:
            flip = np.eye(3)
            notes.append(f"NRRD space '{space or 'none'}' taken as LPS")
        affine[:3, :3] = flip @ D
        affine[:3, 3] = flip @ origin
    else:
        sp = np.asarray(hdr.get("spacings", [1.0] * len(sizes)), dtype=np.float64).reshape(-1)
        if sp.size != len(sizes):
            raise InputError(f"{src}: NRRD 'spacings' has {sp.size} value(s) for {len(sizes)} axes ('sizes')")
        sp = np.where(np.isfinite(sp), sp, 1.0)
        affine[:3, :3] = np.diag(np.abs(sp[spatial]))
        notes.append("NRRD without space directions: orientation unknown, axes taken as LPS")
    return finish_volume(data, affine, src, notes, name_hint=src)
