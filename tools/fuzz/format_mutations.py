"""Format-aware mutations (all formats but DICOM, see dicom_mutations): whole NRRD / MetaImage
header lines, VTI XML attributes, structure and binary size headers, NIfTI-1 binary header
fields, the .npy header dict, and for compressed members a mutation of the decompressed payload
that is then recompressed.

Same protocol as byte_mutations: ``m_*(rng, case, fname=None)`` returns a description or None.
"""
from __future__ import annotations

import gzip
import re
import struct
import zlib

from .byte_mutations import NUM_TOKENS, STR_TOKENS, m_bitflip, m_bytes, m_chunk, m_truncate, text_region
from .case import Case


_NRRD_LINES = (
    "type: block", "type: double", "type: int64", "type: uchar", "type: float", "type: foo", "type: ",
    "dimension: 0", "dimension: 4", "dimension: 2", "dimension: 1000", "dimension: -1",
    "sizes: 6 5 4 1", "sizes: 0 5 4", "sizes: -1 5 4", "sizes: 100000 100000 100000", "sizes: 6 5",
    "sizes: 16384 16384 16384", "sizes: 2000 2000 2000", "sizes: 6 5 4 3",
    "encoding: bzip2", "encoding: hex", "encoding: text", "encoding: gzip", "encoding: raw",
    "encoding: foo", "endian: big", "endian: little", "endian: middle",
    "data file: /dev/zero", "data file: /dev/null", "data file: missing.raw", "data file: .",
    "data file: LIST", "data file: c%03d.raw 0 2 1", "data file: c.nrrd",
    "line skip: 1000000", "line skip: -1", "byte skip: -1", "byte skip: 1000000000", "byte skip: -2",
    "space: left-posterior-superior", "space: right-anterior-superior", "space: foo",
    "space dimension: 2", "space dimension: 4",
    "space directions: (1,0,0) (0,1,0) (0,0,1) (0,0,0)", "space directions: none (1,0,0) (0,1,0)",
    "space directions: (nan,0,0) (0,1,0) (0,0,1)", "space directions: (0,0,0) (0,0,0) (0,0,0)",
    "space directions: (1,0) (0,1) (0,0)", "space directions: (1e308,0,0) (0,1e308,0) (0,0,1e308)",
    "space origin: (nan,nan,nan)", "space origin: (1,2)", "space origin: 1 2 3",
    "kinds: RGB-color domain domain", "kinds: domain domain", "kinds: list domain domain",
    "kinds: space space space", "spacings: nan 1 1", "spacings: 0 0 0", "spacings: -1 1 1",
    "block size: 0", "block size: -1", "measurement frame: (1,0,0) (0,1,0)",
    "centerings: cell cell cell", "thicknesses: nan nan nan", "axis mins: 0 0 0",
    "content: \x1b[31mred\x1b[0m", "key:=value", "NRRD0005", "NRRD0001", "NRRD9999", "# comment", "junk line",
    "sizes: 6 5 4\x00", "type: short\r",
)
_MHA_LINES = (
    "NDims = 2", "NDims = 4", "NDims = 0", "NDims = -1", "NDims = abc", "NDims = 1000000000",
    "DimSize = 6 5 4 2", "DimSize = 0 5 4", "DimSize = -6 5 4", "DimSize = 100000 100000 100000",
    "DimSize = 16384 16384 16384", "DimSize = 2000 2000 2000", "DimSize = 6 5", "DimSize = 6 5 4 1",
    "DimSize = 6.5 5 4", "ElementType = MET_DOUBLE", "ElementType = MET_FLOAT", "ElementType = MET_UCHAR",
    "ElementType = MET_ULONG_LONG", "ElementType = MET_FOO", "ElementType = MET_UCHAR_ARRAY",
    "ElementType = ", "ElementNumberOfChannels = 0", "ElementNumberOfChannels = -1",
    "ElementNumberOfChannels = 3", "ElementNumberOfChannels = 1000000000", "ElementNumberOfChannels = x",
    "ElementDataFile = /dev/zero", "ElementDataFile = /dev/null", "ElementDataFile = missing.raw",
    "ElementDataFile = .", "ElementDataFile = LIST", "ElementDataFile = c%03d.raw 1 3 1",
    "ElementDataFile = ", "ElementDataFile = LOCAL LOCAL", "ElementDataFile = c.raw", "ElementDataFile = c.mha",
    "HeaderSize = -1", "HeaderSize = 1000000000", "HeaderSize = -5", "HeaderSize = abc", "HeaderSize = 1e3",
    "CompressedData = True", "CompressedData = False", "CompressedDataSize = 0", "CompressedDataSize = -1",
    "CompressedDataSize = 10", "CompressedDataSize = 1000000000", "CompressedDataSize = x",
    "BinaryData = False", "BinaryData = True", "BinaryDataByteOrderMSB = True", "ElementByteOrderMSB = True",
    "ElementSpacing = 0 0 0", "ElementSpacing = nan 1 1", "ElementSpacing = 1 1", "ElementSpacing = -1 1 1",
    "ElementSpacing = 1e308 1e308 1e308", "ElementSpacing = x y z", "ElementSize = 0 0 0",
    "TransformMatrix = 0 0 0 0 0 0 0 0 0", "TransformMatrix = nan 0 0 0 1 0 0 0 1",
    "TransformMatrix = 1 0 0", "TransformMatrix = 1e308 0 0 0 1e308 0 0 0 1e308",
    "Offset = nan nan nan", "Offset = 1e308 1e308 1e308", "Offset = 1 2", "Origin = inf 0 0",
    "ObjectType = Mesh", "ObjectType = ", "Modality = MET_MOD_CT", "Modality = MET_MOD_MR",
    "AnatomicalOrientation = XYZ", "Comment = \x1b[2J", "ElementMin = nan", "junk line without equals",
    "= value", "NDims\x00 = 3",
)
_LINE_SETS = {"NRRD": _NRRD_LINES, "MetaImage": _MHA_LINES}


def m_header_line(rng, case, fname=None):
    """NRRD / MetaImage: insert, replace, delete, duplicate or swap whole header lines."""
    fname = fname or case.main
    d = case.files.get(fname)
    if d is None or case.reader not in _LINE_SETS:
        return None
    lo, hi = text_region(case, fname)
    head, tail = d[:hi], d[hi:]
    sep = b"\n\n" if case.reader == "NRRD" and head.endswith(b"\n\n") else b""
    body = head[:len(head) - len(sep)] if sep else head
    lines = body.split(b"\n")
    trailing = lines[-1] == b""
    if trailing:
        lines = lines[:-1]
    if not lines:
        return None
    op = rng.choice(("insert", "replace", "replace", "replace", "delete", "dup", "swap", "garbage"))
    first = 1 if case.reader == "NRRD" else 0  # keep the NRRD magic most of the time
    idx = rng.randrange(first, len(lines)) if len(lines) > first else 0
    new = rng.choice(_LINE_SETS[case.reader]).encode("utf-8")
    if case.reader == "MetaImage" and fname == case.main and fname.endswith(".mha"):
        # the header ends at ElementDataFile: insert before it unless replacing it
        last = len(lines) - 1
        idx = min(idx, last)
    if op == "insert":
        lines.insert(idx, new)
        what = f"insert {new[:40]!r}"
    elif op == "replace":
        key = re.split(rb"[:=]", new, maxsplit=1)[0].strip().lower()
        same = [i for i, ln in enumerate(lines) if re.split(rb"[:=]", ln, maxsplit=1)[0].strip().lower() == key]
        if same:
            idx = rng.choice(same)
        what = f"replace {lines[idx][:40]!r} by {new[:40]!r}"
        lines[idx] = new
    elif op == "delete":
        what = f"delete {lines[idx][:40]!r}"
        del lines[idx]
    elif op == "dup":
        lines.insert(idx, lines[idx])
        what = f"duplicate {lines[idx][:40]!r}"
    elif op == "swap":
        j = rng.randrange(len(lines))
        lines[idx], lines[j] = lines[j], lines[idx]
        what = f"swap lines {idx} and {j}"
    else:
        sep_c = b":" if case.reader == "NRRD" else b"="
        k = lines[idx].split(sep_c, 1)[0]
        val = rng.choice(STR_TOKENS + NUM_TOKENS).encode("utf-8")
        lines[idx] = k + sep_c + b" " + val
        what = f"value of {k[:30]!r} -> {val[:30]!r}"
    out = b"\n".join(lines) + (b"\n" if trailing else b"") + sep
    case.files[fname] = out + tail
    if fname == case.main and case.header_len:
        case.header_len = len(out)
    return f"header-line {what} in {fname}"


_VTI_ATTRS = {
    "WholeExtent": ("0 -1 0 4 0 3", "0 2147483647 0 4 0 3", "0 100000 0 100000 0 100000",
                    "0 16383 0 16383 0 16383", "5 0 0 4 0 3", "0 5 0 4", "", "a b c d e f",
                    "-2147483648 2147483647 0 4 0 3", "0 5 0 4 0 3 0 1", "0 0 0 0 0 0", "0 5 0 0 0 3",
                    "0 1999 0 1999 0 1999", "0 9223372036854775807 0 4 0 3"),
    "Extent": ("0 -1 0 4 0 3", "0 100000 0 100000 0 100000", "0 5 0 4", "0 2 0 4 0 3", "",
               "0 2147483647 0 4 0 3", "-5 5 0 4 0 3"),
    "NumberOfComponents": ("-1", "0", "2", "3", "1000000", "2147483647", "-2147483648", "x", ""),
    "NumberOfTuples": ("-1", "0", "1000000000", "x"),
    "type": ("Int8", "UInt8", "UInt64", "Int64", "Float64", "Float32", "String", "Bit", "IdType", "foo", ""),
    "format": ("ascii", "binary", "appended", "foo", ""),
    "offset": ("-1", "0", "1", "1000000000", "99999999999", "x"),
    "byte_order": ("BigEndian", "LittleEndian", "foo"),
    "header_type": ("UInt64", "UInt32", "UInt8", "Int32", "foo"),
    "compressor": ("vtkLZ4DataCompressor", "vtkLZMADataCompressor", "vtkZLibDataCompressor", "foo", ""),
    "Spacing": ("nan nan nan", "0 0 0", "1e308 1e308 1e308", "1 1", "-1 -1 -1", "inf 1 1"),
    "Origin": ("nan nan nan", "1e308 1e308 1e308", "1 1", "inf 0 0"),
    "Direction": ("0 0 0 0 0 0 0 0 0", "nan 0 0 0 1 0 0 0 1", "1 0 0", "1 0 0 1 0 0 0 0 1"),
    "version": ("0.1", "1.0", "2.2", "99", "abc", "-1"),
    "type_vtk": ("PolyData", "UnstructuredGrid", "ImageData", "foo"),
    "Name": ("", "x" * 1000),
    "Scalars": ("missing", ""),
    "RangeMin": ("nan",), "RangeMax": ("inf",),
    "encoding": ("base64", "raw", "foo"),
}
_VTI_STRUCT = (
    ("</Piece>", ""), ("</DataArray>", ""), ("<PointData", "<CellData"), ("<PointData", "<FieldData"),
    ("</VTKFile>", ""), ("<ImageData", "<ImageData Foo=\"1\""), ("<?xml version=\"1.0\"?>", ""),
    ("<VTKFile", "<!-- unclosed comment <VTKFile"),
    ("<?xml version=\"1.0\"?>", "<?xml version=\"1.0\"?>\n<!DOCTYPE VTKFile [<!ENTITY a \"aaaaaaaaaa\">"
     "<!ENTITY b \"&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;\"><!ENTITY c \"&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;\">"
     "<!ENTITY d \"&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;\"><!ENTITY e \"&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;\">"
     "<!ENTITY f \"&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;\"><!ENTITY g \"&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;\">]>"),
    ("Name=\"scalars\"", "Name=\"&g;\""),
    ("<DataArray", "<DataArray NumberOfComponents=\"-1\""),
    ("<DataArray", "<DataArray NumberOfComponents=\"3\""),
    ("<Piece", "<Piece Extent=\"0 5 0 4 0 3\"></Piece><Piece"),
    ("type=\"ImageData\"", "type=\"PolyData\""),
    ("<PointData Scalars=\"scalars\">", "<PointData>"),
)


def m_vti_attr(rng, case, fname=None):
    """VTK XML: replace an attribute value, or a structural edit of the XML."""
    fname = case.main
    d = case.files[fname]
    end = case.header_len or len(d)
    head, tail = d[:end], d[end:]
    if rng.random() < 0.3:
        old, new = rng.choice(_VTI_STRUCT)
        if old.encode() not in head:
            return None
        head = head.replace(old.encode(), new.encode(), 1)
        case.files[fname] = head + tail
        if case.header_len:
            case.header_len = len(head)
        return f"vti-xml {old[:30]!r} -> {new[:30]!r}"
    attrs = list(re.finditer(rb'(\w+)="([^"]*)"', head))
    if not attrs:
        return None
    m = rng.choice(attrs)
    key = m.group(1).decode()
    if key == "type" and b"<VTKFile" in head[max(0, m.start() - 10):m.start()]:
        key = "type_vtk"
    choices = _VTI_ATTRS.get(key)
    val = rng.choice(choices) if choices and rng.random() < 0.8 else rng.choice(NUM_TOKENS + STR_TOKENS)
    val_b = val.replace('"', "&quot;").encode("utf-8")
    head = head[:m.start(2)] + val_b + head[m.end(2):]
    case.files[fname] = head + tail
    if case.header_len:
        case.header_len = len(head)
    return f"vti-attr {m.group(1).decode()}={val[:30]!r}"


_U32_VALUES = (0, 1, 2, 239, 240, 241, 0x8000, 0xffff, 0x10000, 0x1000000, 0x10000000, 0x7fffffff,
               0x80000000, 0xfffffff0, 0xffffffff)


def m_vti_binary_header(rng, case, fname=None):
    """VTK XML binary data: the UInt32 size header in front of the data (raw: nbytes; zlib:
    nblocks, block size, last block size, compressed sizes), decoded and re-encoded."""
    import base64
    fname = case.main
    d = case.files[fname]
    v = rng.choice(_U32_VALUES)
    if case.name == "vti-appended":
        at = d.find(b"_", d.find(b"<AppendedData"))
        if at < 0:
            return None
        case.files[fname] = d[:at + 1] + struct.pack("<I", v) + d[at + 5:]
        return f"vti-binary-header nbytes={v:#x} (appended)"
    m = re.search(rb'format="binary"[^>]*>\s*([A-Za-z0-9+/=]+)', d)
    if m is None:
        return None
    text = m.group(1)
    try:
        if case.name == "vti-zlib":
            head = bytearray(base64.b64decode(text[:24]))   # nblocks = 1: 4 UInt32, 24 characters
            i = rng.randrange(len(head) // 4)
            struct.pack_into("<I", head, 4 * i, v)
            new = base64.b64encode(bytes(head)) + text[24:]
            what = f"header[{i}]={v:#x}"
        else:
            raw = bytearray(base64.b64decode(text))
            struct.pack_into("<I", raw, 0, v)
            new = base64.b64encode(bytes(raw))
            what = f"nbytes={v:#x}"
    except Exception:
        return None
    case.files[fname] = d[:m.start(1)] + new + d[m.end(1):]
    return f"vti-binary-header {what}"


# NIfTI-1 header fields: (name, offset, struct code, count, interesting values)
_F_BAD = (0.0, -0.0, -1.0, 1e-30, 1e-45, 1e30, 3.4e38, float("nan"), float("inf"), float("-inf"), 0.5, 2.0)
_NIFTI1_FIELDS = (
    ("sizeof_hdr", 0, "i", 1, (0, -1, 540, 347, 349, 0x5c010000)),
    ("dim[0]", 40, "h", 1, (0, 1, 2, 3, 4, 5, 7, 8, 9, -1, 255, 0x0300)),
    ("dim[1..3]", 42, "h", 3, (-1, 0, 1, 2, 7, 8, 255, 4096, 16384, 16385, 32767, -32768)),
    ("dim[4..7]", 48, "h", 4, (-1, 0, 1, 2, 3, 1000, 32767)),
    ("intent_code", 68, "h", 1, (0, 1001, 1007, 1008, 1011, 2003, 2005, -1, 32767)),
    ("datatype", 70, "h", 1, (0, 1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 768, 1024, 1280, 1536, 1792,
                              2048, 2304, 255, -1, 32767)),
    ("bitpix", 72, "h", 1, (0, 1, 7, 8, 16, 32, 64, 128, -1, 32767)),
    ("pixdim", 76, "f", 8, _F_BAD),
    ("vox_offset", 108, "f", 1, (0.0, 1.0, 347.0, 348.0, 351.5, 352.0, 356.0, 1e6, 2.0**31, 2.0**63, 1e30,
                                 -1.0, -352.0, float("nan"), float("inf"))),
    ("scl_slope", 112, "f", 1, _F_BAD),
    ("scl_inter", 116, "f", 1, _F_BAD),
    ("xyzt_units", 123, "B", 1, (0, 1, 2, 3, 8, 255)),
    ("qform_code", 252, "h", 1, (0, 1, 2, 3, 4, 5, -1, 32767)),
    ("sform_code", 254, "h", 1, (0, 1, 2, 3, 4, 5, -1, 32767)),
    ("quatern", 256, "f", 3, _F_BAD + (1.0, -1.0, 2.0)),
    ("qoffset", 268, "f", 3, _F_BAD),
    ("srow", 280, "f", 12, _F_BAD),
    ("intent_name", 328, "16s", 1, (b"\x1b[31m\n\x00", b"\xff" * 16)),
    ("descrip", 148, "80s", 1, (b"\x1b[2Jhello\n\r\x00", b"\xff" * 80)),
    ("magic", 344, "4s", 1, (b"n+1\0", b"ni1\0", b"n+2\0", b"\0\0\0\0", b"n+1x")),
)


def m_nifti_field(rng, case, fname=None, data=None):
    """NIfTI-1: set one binary header field (or one element of an array field)."""
    fname = fname or case.main
    d = bytearray(case.files[fname] if data is None else data)
    if len(d) < 348 or struct.unpack_from("<i", d, 0)[0] != 348:
        return None
    if rng.random() < 0.15:  # a large volume declared in all three dims (far beyond the file)
        v = rng.choice((1000, 1290, 2000, 4096, 16384))
        struct.pack_into("<4h", d, 40, 3, v, v, v)
        if data is not None:
            return bytes(d), f"nifti dim[1..3]={v}"
        case.files[fname] = bytes(d)
        return f"nifti dim[1..3]={v} in {fname}"
    name, off, code, count, values = rng.choice(_NIFTI1_FIELDS)
    size = struct.calcsize("<" + code)
    i = rng.randrange(count)
    v = rng.choice(values)
    if code == "h":
        v = max(-32768, min(32767, v))
    struct.pack_into("<" + code, d, off + i * size, v)
    vtxt = repr(v) if len(repr(v)) <= 24 else repr(v)[:20] + "..."
    if data is not None:
        return bytes(d), f"nifti {name}[{i}]={vtxt}"
    case.files[fname] = bytes(d)
    return f"nifti {name}[{i}]={vtxt} in {fname}"


def m_npy_header(rng, case, fname=None):
    fname = case.main
    d = case.files[fname]
    nl = d.find(b"\n")
    if not d.startswith(b"\x93NUMPY") or nl < 0:
        return None
    head = d[10:nl].decode("latin-1")
    op = rng.choice(("descr", "fortran", "shape", "version", "hlen"))
    if op == "descr":
        new = rng.choice(("<f8", "|O", "<c8", "|V4", "<U3", "|b1", ">i2", "<M8[s]", "<f2", "<i8", "|S2", "<u8", "x"))
        head = re.sub(r"'descr': '[^']*'", f"'descr': '{new}'", head)
        what = f"descr {new}"
    elif op == "fortran":
        head = head.replace("False", "True")
        what = "fortran_order True"
    elif op == "shape":
        new = rng.choice(("()", "(0, 5, 6)", "(-1, 5, 6)", "(4, 5)", "(4, 5, 6, 1)", "(2, 3, 4)",
                          "(4611686018427387904, 2, 2)", "(100000, 100000, 100000)", "(2000, 2000, 2000)",
                          "(4, 5, 6, 7)", "(1, 5, 6)", "(16385, 2, 2)", "(8, 5, 6)", "(4, 5, 7)", "None"))
        head = re.sub(r"'shape': \([^)]*\)", f"'shape': {new}", head)
        what = f"shape {new}"
    elif op == "version":
        v = rng.choice((b"\x02\x00", b"\x03\x00", b"\x09\x09", b"\x00\x00"))
        case.files[fname] = d[:6] + v + d[8:]
        return f"npy version {v.hex()}"
    else:
        v = rng.choice((0, 1, 10, 0xffff, 0x7fff, nl - 9, nl - 11))
        case.files[fname] = d[:8] + struct.pack("<H", v) + d[10:]
        return f"npy header length {v}"
    hb = head.encode("latin-1")
    pad = (64 - (10 + len(hb) + 1) % 64) % 64
    hb = hb + b" " * pad
    case.files[fname] = d[:8] + struct.pack("<H", len(hb) + 1) + hb + b"\n" + d[nl + 1:]
    return f"npy-header {what}"


def _inner_mutation(rng, case, payload: bytes, nifti: bool):
    """A byte-level (or NIfTI field) mutation of a decompressed payload."""
    if nifti and rng.random() < 0.5:
        r = m_nifti_field(rng, case, data=payload)
        if r is not None:
            return r
    tmp = Case(files={"p": payload}, main="p", header_len=352 if nifti else 0, reader=case.reader)
    f = rng.choice((m_bitflip, m_bytes, m_truncate, m_chunk, m_chunk))
    what = f(rng, tmp, "p")
    return tmp.files["p"], (what or "none").replace(" in p", "")


def m_gzip_payload(rng, case, fname=None):
    """Compressed members: decompress, mutate the payload, recompress (the stream stays valid)."""
    fname = case.main
    d = case.files[fname]
    if case.name.startswith("nii.gz"):
        try:
            payload = gzip.decompress(d)
        except Exception:
            return None
        payload, what = _inner_mutation(rng, case, payload, nifti=True)
        case.files[fname] = gzip.compress(payload, mtime=0)
        return f"gzip-payload {what}"
    if case.name == "nrrd-gzip" or case.name == "mha-zlib":
        hl = case.header_len
        try:
            d_obj = zlib.decompressobj(32 + 15)
            payload = d_obj.decompress(d[hl:])
        except Exception:
            return None
        payload, what = _inner_mutation(rng, case, payload, nifti=False)
        comp = zlib.compress(payload, 6)
        if case.name == "nrrd-gzip":
            c = zlib.compressobj(6, zlib.DEFLATED, 16 + 15)
            comp = c.compress(payload) + c.flush()
        head = d[:hl]
        if case.name == "mha-zlib" and rng.random() < 0.7:  # keep CompressedDataSize right
            head = re.sub(rb"CompressedDataSize = \d+", b"CompressedDataSize = %d" % len(comp), head)
            case.header_len = len(head)
        case.files[fname] = head + comp
        return f"zlib-payload {what}"
    return None
