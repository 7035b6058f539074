"""MetaImage ``.mha`` / ``.mhd`` (ITK MetaIO), read by a hand-written header parser (no library) so
that sizes are checked before anything is allocated.

Owns MetaImage's header parser and reading (:func:`read_metaimage`); no state.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .. import limits
from ..errors import InputError
from ..volume import Volume
from .checks import check_dims, finish_volume, refuse_2d


# --------------------------------------------------------------------------------------
# MetaImage (.mha / .mhd), hand-written so sizes are checked before allocation
# --------------------------------------------------------------------------------------

_MET_TYPES = {
    "MET_UCHAR": "u1", "MET_CHAR": "i1", "MET_USHORT": "u2", "MET_SHORT": "i2",
    "MET_UINT": "u4", "MET_INT": "i4", "MET_ULONG": "u4", "MET_LONG": "i4",
    "MET_ULONG_LONG": "u8", "MET_LONG_LONG": "i8", "MET_FLOAT": "f4", "MET_DOUBLE": "f8",
}


def _parse_metaimage_header(path: Path) -> tuple[dict, int]:
    """Return (fields with upper-case keys, byte offset just after the header)."""
    src = str(path)
    fields: dict[str, str] = {}
    with open(path, "rb") as fh:
        pos = 0
        while True:
            line = fh.readline(4096)
            if not line:
                break
            pos += len(line)
            text = line.decode("latin-1").strip()
            if not text:
                continue
            if "=" not in text:
                raise InputError(f"{src}: not a MetaImage header (line without '=': {text[:40]!r})")
            key, _, value = text.partition("=")
            key = key.strip().upper()
            fields[key] = value.strip()
            if key == "ELEMENTDATAFILE":
                return fields, pos
            if pos > 1 << 20:
                break
    raise InputError(f"{src}: not a MetaImage file (no ElementDataFile line in the header)")


def _met_floats(src: str, fields: dict, key: str, n: int, default=None) -> np.ndarray:
    if key not in fields:
        if default is None:
            raise InputError(f"{src}: MetaImage header lacks {key}")
        return np.asarray(default, dtype=np.float64)
    try:
        vals = np.array([float(v) for v in fields[key].split()], dtype=np.float64)
    except ValueError:
        raise InputError(f"{src}: unreadable MetaImage {key} '{fields[key]}'")
    if vals.size != n:
        raise InputError(f"{src}: MetaImage {key} has {vals.size} values, NDims needs {n}")
    return vals


def _met_int(src: str, fields: dict, name: str, default: int) -> int:
    text = fields.get(name.upper(), "").strip()
    try:
        return int(text) if text else default
    except ValueError:
        raise InputError(f"{src}: unreadable MetaImage {name} '{text[:40]}': expected an integer")


def _met_bool(fields: dict, *keys: str) -> bool:
    for k in keys:
        if k in fields:
            return fields[k].strip().lower() in ("true", "1", "yes")
    return False


def _met_ascii(fh, dsrc: str, have: int, nvox: int, dtype: np.dtype) -> np.ndarray:
    """ASCII voxel values (BinaryData = False), parsed by numpy in one go."""
    limits.check_memory(dsrc, max(have, 0), "the ASCII voxel text", copies=5)
    try:
        vals = np.fromstring(fh.read().decode("latin-1"), dtype=np.float64, sep=" ")
    except ValueError:  # numpy >= 2.3: text that is no number
        raise InputError(f"{dsrc}: the ASCII voxel data (BinaryData = False) holds text that is not a number; "
                         f"corrupt file or wrong BinaryData")
    if vals.size < nvox:
        raise InputError(f"{dsrc}: truncated: {vals.size} readable ASCII values, DimSize needs {nvox}")
    return vals[:nvox].astype(dtype)


def _met_compressed(fh, dsrc: str, fields: dict, have: int, nbytes: int, what: str) -> np.ndarray:
    """zlib/gzip voxel data, decompressed into a buffer of exactly the declared size."""
    field = fields.get("COMPRESSEDDATASIZE", "").strip()
    try:
        csize = int(field or 0) or have
    except ValueError:
        raise InputError(f"{dsrc}: unreadable MetaImage CompressedDataSize '{field}'")
    if csize < 0 or csize > have:
        raise InputError(f"{dsrc}: CompressedDataSize {csize} does not fit: the file holds {max(have, 0):,} bytes "
                         f"of data past the header; truncated file or wrong CompressedDataSize")
    return limits.inflate_exact(fh, dsrc, nbytes, what, max_in=csize)[0]


def read_metaimage(path: Path, notes: list[str]) -> Volume:
    src = str(path)
    fields, header_end = _parse_metaimage_header(path)
    if fields.get("OBJECTTYPE", "Image").strip().lower() != "image":
        raise InputError(f"{src}: MetaImage ObjectType '{fields['OBJECTTYPE']}' is not an Image")
    try:
        ndims = int(fields["NDIMS"])
    except (KeyError, ValueError):
        raise InputError(f"{src}: MetaImage header lacks a valid NDims")
    try:
        dims = [int(v) for v in fields.get("DIMSIZE", "").split()]
    except ValueError:
        raise InputError(f"{src}: unreadable MetaImage DimSize '{fields.get('DIMSIZE')}'")
    if len(dims) != ndims:
        raise InputError(f"{src}: MetaImage DimSize '{fields.get('DIMSIZE', '')}' does not match NDims {ndims}")
    channels = _met_int(src, fields, "ElementNumberOfChannels", 1)
    check_dims(src, dims + ([channels] if channels != 1 else []))
    if ndims < 3:
        refuse_2d(src, dims)
    if ndims > 3:
        if any(d > 1 for d in dims[3:]):
            raise InputError(f"{src}: {ndims}-D MetaImage; mrviewer reads 3-D scalar volumes")
        dims = dims[:3]
    if channels != 1:
        raise InputError(f"{src}: {channels}-channel MetaImage; mrviewer reads scalar volumes")
    etype = fields.get("ELEMENTTYPE", "").strip().upper()
    if etype not in _MET_TYPES:
        raise InputError(f"{src}: unsupported MetaImage ElementType '{etype or '(missing)'}'")
    msb = _met_bool(fields, "BINARYDATABYTEORDERMSB", "ELEMENTBYTEORDERMSB")
    dtype = np.dtype(_MET_TYPES[etype]).newbyteorder(">" if msb else "<")
    nvox = int(np.prod(dims))
    nbytes = nvox * dtype.itemsize

    datafile = fields["ELEMENTDATAFILE"].strip()
    if datafile.upper() == "LOCAL":
        data_path, offset = path, header_end
    elif datafile.upper().startswith("LIST") or "%" in datafile:
        raise InputError(f"{src}: MetaImage with one file per slice (ElementDataFile {datafile}) is not "
                         f"supported; merge the slices into one .mha")
    else:
        data_path = (path.parent / datafile)
        if not data_path.exists():
            raise InputError(f"{src}: its data file {data_path} (ElementDataFile) does not exist")
        limits.check_regular_file(data_path, f"ElementDataFile of {src}")
        offset = 0
    binary = fields.get("BINARYDATA", "True").strip().lower() in ("true", "1", "yes")
    compressed = _met_bool(fields, "COMPRESSEDDATA")
    hsize = _met_int(src, fields, "HeaderSize", 0)
    what = f"DimSize {' '.join(str(d) for d in dims)} of {etype}"
    limits.check_memory(src, nbytes, what)

    with open(data_path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if data_path != path and hsize > 0:
            offset = hsize
        elif data_path != path and hsize == -1 and not compressed:
            offset = max(size - nbytes, 0)
        fh.seek(offset)
        if not binary:
            flat = _met_ascii(fh, str(data_path), size - offset, nvox, dtype)
        elif compressed:
            flat = _met_compressed(fh, str(data_path), fields, size - offset, nbytes, what).view(dtype)
        else:
            limits.check_fits_file(str(data_path), nbytes, size - offset, what)
            flat = np.fromfile(fh, dtype=dtype, count=nvox)
    arr = flat.reshape(dims[2], dims[1], dims[0]).astype(dtype.newbyteorder("="))  # x fastest

    if "ELEMENTSPACING" in fields:
        spacing = _met_floats(src, fields, "ELEMENTSPACING", ndims)[:3]
    else:
        spacing = _met_floats(src, fields, "ELEMENTSIZE", ndims, [1.0] * ndims)[:3]
    if not np.all(np.isfinite(spacing)) or spacing.min() <= 0:
        raise InputError(f"{src}: MetaImage ElementSpacing {spacing.tolist()} is not positive")
    origin = None
    for key in ("OFFSET", "ORIGIN", "POSITION"):
        if key in fields:
            origin = _met_floats(src, fields, key, ndims)[:3]
            break
    if origin is None:
        origin = np.zeros(3)
    matrix = None
    for key in ("TRANSFORMMATRIX", "ROTATION", "ORIENTATION"):
        if key in fields:
            matrix = _met_floats(src, fields, key, ndims * ndims).reshape(ndims, ndims)[:3, :3]
            break
    if matrix is None:
        matrix = np.eye(3)
    affine = np.eye(4)
    # ITK/MetaIO: row i of TransformMatrix is the direction of voxel axis i (LPS).
    affine[:3, :3] = matrix.T @ np.diag(spacing)
    affine[:3, 3] = origin
    mod = fields.get("MODALITY", "").strip().upper()
    modality = {"MET_MOD_CT": "CT", "MET_MOD_MR": "MR"}.get(mod)
    return finish_volume(arr, affine, src, notes, modality=modality, name_hint=src)
