"""VTK XML ImageData ``.vti``: the XML header is checked here (sizes, types, block headers), then
VTK (``vtkXMLImageDataReader``, wrapped by pyvista) reads the file.

Owns the ``.vti`` header check and reading (:func:`read_vti`); no state.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from .. import limits
from ..errors import InputError
from ..volume import Volume
from .arrays import from_imagedata
from .checks import check_dims


# --- VTK XML header, checked before VTK reads the file ------------------------------
# VTK allocates what the header declares and aborts the process (std::bad_alloc,
# std::length_error) on absurd values, so every size is checked here first.

_VTK_TYPES = {"Int8": 1, "UInt8": 1, "Int16": 2, "UInt16": 2, "Int32": 4, "UInt32": 4,
              "Int64": 8, "UInt64": 8, "Float32": 4, "Float64": 8}
_VTK_COMPRESSORS = ("vtkZLibDataCompressor", "vtkLZ4DataCompressor", "vtkLZMADataCompressor")
_VTI_TAG = re.compile(rb"<(/?)([A-Za-z_][\w.:-]*)((?:[^<>\"']|\"[^\"]*\"|'[^']*')*)>")
_VTI_MAX_TAGS = 10000


def _xml_attrs(tag: bytes, src: str, at: int) -> dict:
    import xml.etree.ElementTree as ET

    text = tag if tag.endswith(b"/>") else tag[:-1] + b"/>"
    try:
        return dict(ET.fromstring(text).attrib)
    except ET.ParseError:
        raise InputError(f"{src}: malformed XML tag {tag[:80]!r} at byte {at}; not a VTK XML file")


def _vti_scan(fh, src: str) -> tuple[list[tuple], int | None]:
    """The tags of a VTK XML file up to ``<AppendedData>``: ``[(name, attrs or None for an
    end tag, start byte, end byte, empty-element tag?)]`` and where the appended data starts
    (after its ``_``).
    Read in chunks; the text between tags (inline array data) is skipped, never kept."""
    tags: list[tuple] = []
    buf, base = b"", 0
    while True:
        chunk = fh.read(limits.CHUNK)
        buf += chunk
        pos = 0
        for m in _VTI_TAG.finditer(buf):
            name, at = m.group(2).decode("latin-1"), base + m.start()
            attrs = None if m.group(1) else _xml_attrs(m.group(0), src, at)
            tags.append((name, attrs, at, base + m.end(), m.group(3).rstrip().endswith(b"/")))
            pos = m.end()
            if name == "AppendedData" and attrs is not None:
                return tags, _vti_underscore(fh, src, base + pos)
            if len(tags) > _VTI_MAX_TAGS:
                raise InputError(f"{src}: more than {_VTI_MAX_TAGS} XML tags; not a VTK image file")
        cut = buf.rfind(b"<", pos)
        cut = len(buf) if cut < 0 else cut
        base, buf = base + cut, buf[cut:]
        if len(buf) > 65536:
            raise InputError(f"{src}: an XML tag longer than 64 KiB at byte {base}; the file is corrupt")
        if not chunk:
            return tags, None


def _vti_underscore(fh, src: str, pos: int) -> int:
    fh.seek(pos)
    head = fh.read(4096)
    k = len(head) - len(head.lstrip())
    if head[k:k + 1] != b"_":
        raise InputError(f"{src}: <AppendedData> without the '_' that starts its data; the file is corrupt")
    return pos + k + 1


def _vti_extent(src: str, tag: str, attrs: dict, key: str) -> list[int]:
    text = attrs.get(key)
    try:
        ext = [int(v) for v in (text or "").split()]
    except ValueError:
        ext = []
    if len(ext) != 6 or any(ext[2 * i + 1] < ext[2 * i] for i in range(3)):
        raise InputError(f"{src}: unreadable {tag} {key} '{text}': expected 6 integers x0 x1 y0 y1 z0 z1 "
                         f"with x0 <= x1, y0 <= y1, z0 <= z1")
    return ext


def _vti_file_attrs(src: str, tags: list[tuple]) -> dict:
    """The <VTKFile> attributes, checked: type ImageData, header type, compressor, byte order."""
    f = next((a for n, a, *_ in tags if n == "VTKFile" and a is not None), None)
    if f is None:
        raise InputError(f"{src}: not a VTK XML file (no <VTKFile> tag)")
    if f.get("type") != "ImageData":
        raise InputError(f"{src}: VTKFile type '{f.get('type')}', not ImageData; mrviewer reads image volumes")
    checks = (("header_type", ("UInt32", "UInt64"), "UInt32"), ("byte_order", ("LittleEndian", "BigEndian"),
              "LittleEndian"), ("compressor", _VTK_COMPRESSORS + ("",), ""))
    for key, allowed, default in checks:
        f.setdefault(key, default)
        if f[key] not in allowed:
            raise InputError(f"{src}: VTKFile {key} '{f[key]}' is not one of {', '.join(a for a in allowed if a)}")
    return f


def _vti_arrays(src: str, tags: list[tuple], whole: list[int], size: int) -> list[dict]:
    """Each <DataArray> with its section, its tuple count and where its inline text lies."""
    arrays, section, piece, covered = [], None, None, 0
    for i, (name, attrs, start, end, empty) in enumerate(tags):
        if attrs is None:
            section = None if name in ("PointData", "CellData", "FieldData") else section
            continue
        if name == "Piece":
            piece = _vti_extent(src, "Piece", attrs, "Extent")
            if any(piece[2 * k] < whole[2 * k] or piece[2 * k + 1] > whole[2 * k + 1] for k in range(3)):
                raise InputError(f"{src}: Piece Extent '{attrs['Extent']}' lies outside WholeExtent")
            covered += _extent_count(piece)
        elif name in ("PointData", "CellData", "FieldData"):
            section = name
        elif name == "DataArray" and section is not None:
            text = (end, end if empty else tags[i + 1][2] if i + 1 < len(tags) else size)  # to the next tag
            arrays.append(_vti_array(src, attrs, section, piece, whole, text))
    if piece is None:
        raise InputError(f"{src}: no <Piece> in the ImageData; the file holds no image data")
    if covered < _extent_count(whole):  # VTK allocates the whole extent, pieces fill it
        raise InputError(f"{src}: its Piece Extent(s) cover {covered:,} of the {_extent_count(whole):,} points of "
                         f"WholeExtent '{' '.join(str(v) for v in whole)}'; wrong WholeExtent or missing pieces")
    return arrays


def _extent_count(ext, cells: bool = False) -> int:
    """Points (or cells) of a VTK extent x0 x1 y0 y1 z0 z1, as an exact Python int."""
    dims = [ext[2 * k + 1] - ext[2 * k] + 1 for k in range(3)]
    if cells:
        dims = [max(d - 1, 1) for d in dims]
    return int(np.prod(np.array(dims, dtype=object)))


def _vti_array(src: str, attrs: dict, section: str, piece, whole, text) -> dict:
    name = attrs.get("Name", "(unnamed)")
    what = f"{section} DataArray '{name}'"
    vtype, fmt = attrs.get("type", ""), attrs.get("format", "ascii")
    try:
        ncomp = int(attrs.get("NumberOfComponents", "1"))
        offset = int(attrs.get("offset", "0"))
        tuples = int(attrs.get("NumberOfTuples", "0"))
    except ValueError:
        raise InputError(f"{src}: {what}: NumberOfComponents/offset/NumberOfTuples are not integers")
    if vtype not in _VTK_TYPES:
        raise InputError(f"{src}: {what}: type '{vtype}' is not a VTK numeric type "
                         f"({', '.join(_VTK_TYPES)}); mrviewer reads numeric volumes")
    if ncomp < 1:
        raise InputError(f"{src}: {what}: NumberOfComponents {ncomp}; must be a positive integer")
    if fmt not in ("ascii", "binary", "appended") or offset < 0 or tuples < 0:
        raise InputError(f"{src}: {what}: format '{fmt}' offset {offset} NumberOfTuples {tuples}; expected "
                         f"format ascii, binary or appended and non-negative numbers")
    if section == "FieldData":
        count = out = tuples
    elif piece is None:
        raise InputError(f"{src}: {what} outside a <Piece>; the file is corrupt")
    else:
        count = _extent_count(piece, section == "CellData")
        out = _extent_count(whole, section == "CellData")  # what VTK allocates for it
    size = ncomp * _VTK_TYPES[vtype]
    return {"what": what, "fmt": fmt, "offset": offset, "text": text,
            "nbytes": count * size, "values": count * ncomp, "out_bytes": out * size}


def _vti_read_stored(fh, src: str, what: str, pos: int, nbytes: int, b64: bool) -> bytes:
    """The first ``nbytes`` bytes of stored data at ``pos`` (decoded when base64)."""
    import base64
    import binascii

    fh.seek(pos)
    if not b64:
        out = fh.read(nbytes)
    else:
        nchar = 4 * -(-nbytes // 3)
        raw = fh.read(nchar + 256).lstrip()[:nchar]
        try:
            out = base64.b64decode(raw, validate=True)[:nbytes]
        except (binascii.Error, ValueError):
            raise InputError(f"{src}: {what}: its base64 data header is not base64; the file is corrupt")
    if len(out) < nbytes:
        raise InputError(f"{src}: {what}: the file ends inside its data header; truncated file")
    return out


def _vti_check_array(fh, src: str, a: dict, fmt: dict, appended: int | None, size: int) -> int:
    """The array's stored block header must declare exactly its extent's bytes, and the stored
    data must fit where it lies (its inline text or the rest of the file). Returns its
    compression block size (VTK allocates one such block to decompress), 0 when uncompressed."""
    what, n = a["what"], a["nbytes"]
    if a["fmt"] == "ascii":
        have = a["text"][1] - a["text"][0]
        if have < 2 * a["values"] - 1:
            raise InputError(f"{src}: {what}: {have} bytes of ASCII text cannot hold the {a['values']:,} values "
                             f"its extent needs; truncated file or wrong Extent")
        return 0
    if a["fmt"] == "appended":
        if appended is None:
            raise InputError(f"{src}: {what} is format appended but the file has no <AppendedData>")
        pos, b64 = appended + a["offset"], fmt["appended_encoding"] != "raw"
        have = size - pos
    else:
        pos, b64 = a["text"][0], True
        have = a["text"][1] - a["text"][0]
    w = 8 if fmt["header_type"] == "UInt64" else 4
    dt = np.dtype(("<" if fmt["byte_order"] == "LittleEndian" else ">") + f"u{w}")
    block = 0
    if not fmt["compressor"]:
        declared = np.frombuffer(_vti_read_stored(fh, src, what, pos, w, b64), dt)[0]
        stored = w + int(declared)
        if int(declared) != n:
            raise InputError(f"{src}: {what}: its data block declares {int(declared):,} bytes, the extent x "
                             f"NumberOfComponents x type needs {n:,}; wrong Extent or corrupt data")
    else:
        stored, block = _vti_compressed_size(fh, src, what, pos, b64, w, dt, n, have)
    need = 4 * -(-stored // 3) if b64 else stored
    if need > have:
        raise InputError(f"{src}: {what}: needs {need:,} bytes of stored data, only {max(have, 0):,} are in "
                         f"the file; truncated file or wrong Extent")
    return block


def _vti_compressed_size(fh, src, what, pos, b64, w, dt, n, have) -> tuple[int, int]:
    """(stored size, block size) of a compressed array, its block header checked against ``n`` bytes."""
    head = np.frombuffer(_vti_read_stored(fh, src, what, pos, 3 * w, b64), dt).astype(object)
    nblocks, bsize, last = (int(v) for v in head)
    total = 0 if nblocks == 0 else (nblocks - 1) * bsize + (last or bsize)
    if total != n or (nblocks and bsize == 0):
        raise InputError(f"{src}: {what}: its compressed blocks hold {total:,} bytes, the extent x "
                         f"NumberOfComponents x type needs {n:,}; wrong Extent or corrupt data")
    if last > bsize:  # VTK would size a buffer by bsize - last: std::bad_alloc
        raise InputError(f"{src}: {what}: its last compressed block ({last:,} bytes) is larger than the block "
                         f"size ({bsize:,} bytes) of its header; corrupt data")
    hlen = (3 + nblocks) * w
    if (4 * -(-hlen // 3) if b64 else hlen) > have:
        raise InputError(f"{src}: {what}: its header of {nblocks:,} compressed blocks does not fit in the "
                         f"file; truncated file or corrupt data")
    sizes = np.frombuffer(_vti_read_stored(fh, src, what, pos, hlen, b64), dt)[3:]
    body = int(sizes.sum(dtype=np.uint64))
    if b64:  # header and blocks are base64-encoded separately
        return 3 * -(-hlen // 3) + 3 * -(-body // 3), bsize
    return hlen + body, bsize


def _check_vti_header(path: Path, src: str) -> list[int]:
    """Check a .vti file's XML header before VTK reads it; return its WholeExtent."""
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        tags, appended = _vti_scan(fh, src)
        fmt = _vti_file_attrs(src, tags)
        image = next((a for n, a, *_ in tags if n == "ImageData" and a is not None), None)
        if image is None:
            raise InputError(f"{src}: not a VTK XML ImageData file (no <ImageData> tag)")
        whole = _vti_extent(src, "ImageData", image, "WholeExtent")
        check_dims(src, [whole[1] - whole[0] + 1, whole[3] - whole[2] + 1, whole[5] - whole[4] + 1],
                   "ImageData WholeExtent declares")
        if appended is None and not any(n == "VTKFile" and a is None for n, a, *_ in tags):
            raise InputError(f"{src}: truncated: the file ends before </VTKFile>")
        arrays = _vti_arrays(src, tags, whole, size)
        app = next((a for n, a, *_ in tags if n == "AppendedData" and a is not None), {})
        fmt["appended_encoding"] = app.get("encoding", "raw")
        block = max([_vti_check_array(fh, src, a, fmt, appended, size) for a in arrays] + [0])
        total = sum(a["out_bytes"] for a in arrays)
        blocks = f" in compressed blocks of {limits.fmt_bytes(block)}" if block else ""
        limits.check_memory(src, total + block, f"WholeExtent '{image['WholeExtent']}' with {len(arrays)} "
                            f"DataArray(s){blocks}")
    return whole


def read_vti(path: Path, notes: list[str]) -> Volume:
    src = str(path)
    ext = _check_vti_header(path, src)
    import pyvista as pv
    from vtkmodules.vtkCommonCore import vtkObject
    from vtkmodules.vtkIOXML import vtkXMLImageDataReader

    reader = vtkXMLImageDataReader()
    reader.SetFileName(src)
    shown = vtkObject.GetGlobalWarningDisplay()
    vtkObject.GlobalWarningDisplayOff()  # VTK would print its errors straight to the terminal
    try:
        reader.Update()
    finally:
        vtkObject.SetGlobalWarningDisplay(shown)
    out = reader.GetOutput()
    want = (ext[1] - ext[0] + 1, ext[3] - ext[2] + 1, ext[5] - ext[4] + 1)
    if out is None or tuple(out.GetDimensions()) != want or out.GetPointData().GetNumberOfArrays() == 0:
        raise InputError(f"{src}: VTK could not read the image data (truncated or corrupt file?)")
    img = pv.wrap(out)
    return from_imagedata(img, src, notes)
