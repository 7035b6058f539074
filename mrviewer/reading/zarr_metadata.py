"""Zarr and OME-NGFF metadata: the JSON documents of a store read and checked, before zarr opens anything.

Owns the metadata's parsing and checks (:class:`ZarrNode`, :func:`read_node`, ...); no state.

Pure JSON and numpy (no zarr import): which files make a folder a Zarr node (format 2 ``.zgroup`` /
``.zarray`` / ``.zattrs``, format 3 ``zarr.json``), the OME-NGFF 0.4/0.5 ``multiscales`` (axes,
datasets, ``coordinateTransformations`` composed as world = S * index + T), mrviewer's own attributes,
units to millimetres and the voxel-to-LPS affine that NGFF's scale and translation give. Each check
that fails is one :class:`~mrviewer.errors.InputError` naming the metadata file and the fix. Used by
:mod:`.zarr_store`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import limits
from ..errors import InputError

#: Files whose presence makes a folder a Zarr node (format 2, format 3).
V2_FILES, V3_FILE = (".zgroup", ".zarray", ".zattrs"), "zarr.json"
#: OME-NGFF versions read.
NGFF_VERSIONS = ("0.4", "0.5")
#: Largest metadata JSON file read (bytes).
MAX_JSON_BYTES = 16 << 20
#: Millimetres per NGFF (UDUNITS-2) length unit.
MM_PER_UNIT = {"angstrom": 1e-7, "picometer": 1e-9, "nanometer": 1e-6, "micrometer": 1e-3, "millimeter": 1.0,
               "centimeter": 10.0, "decimeter": 100.0, "meter": 1000.0, "inch": 25.4, "foot": 304.8}


def is_zarr_store(path) -> bool:
    """True for a folder holding Zarr metadata (``.zgroup``/``.zarray``/``.zattrs`` or ``zarr.json``)."""
    p = Path(path)
    return p.is_dir() and any((p / f).is_file() for f in (*V2_FILES, V3_FILE))


def _load_json(file: Path) -> dict:
    try:
        size = file.stat().st_size
        if size > MAX_JSON_BYTES:
            raise InputError(f"{file}: {limits.fmt_bytes(size)} of metadata; not Zarr metadata (at most "
                             f"{limits.fmt_bytes(MAX_JSON_BYTES)})")
        limits.check_regular_file(file, "Zarr metadata")
        doc = json.loads(file.read_bytes().decode("utf-8"))
    except json.JSONDecodeError as e:
        raise InputError(f"{file}: malformed JSON ({e.msg} at line {e.lineno} column {e.colno}); the store's "
                         f"metadata is damaged: restore it or write the store again") from None
    except UnicodeDecodeError:
        raise InputError(f"{file}: not UTF-8 text; the store's metadata is damaged") from None
    if not isinstance(doc, dict):
        raise InputError(f"{file}: holds a JSON {type(doc).__name__}, not an object; the store's metadata is damaged")
    return doc


@dataclass(frozen=True)
class ZarrNode:
    zarr_format: int
    kind: str            # "group" or "array"
    attrs: dict
    attrs_file: Path     # where the attributes live (for messages)


def read_node(folder: Path, src: str) -> ZarrNode:
    """Format, kind and attributes of the Zarr node at ``folder``, from its metadata files alone."""
    if (folder / V3_FILE).is_file():
        doc = _load_json(folder / V3_FILE)
        kind, attrs = doc.get("node_type"), doc.get("attributes", {})
        if doc.get("zarr_format") != 3 or kind not in ("group", "array"):
            raise InputError(f"{folder / V3_FILE}: zarr_format {doc.get('zarr_format')!r}, node_type {kind!r}; "
                             f"expected 3 and 'group' or 'array'")
        where = folder / V3_FILE
        fmt = 3
    elif any((folder / f).is_file() for f in V2_FILES):
        kind = "array" if (folder / ".zarray").is_file() else "group"
        doc = _load_json(folder / (".zarray" if kind == "array" else ".zgroup")) \
            if (folder / (".zarray" if kind == "array" else ".zgroup")).is_file() else {"zarr_format": 2}
        if doc.get("zarr_format") != 2:
            raise InputError(f"{folder}: Zarr v2 metadata with zarr_format {doc.get('zarr_format')!r}; expected 2")
        where = folder / ".zattrs"
        attrs = _load_json(where) if where.is_file() else {}
        fmt = 2
    else:
        raise InputError(f"{src}: no Zarr metadata in {folder} (.zgroup/.zarray or zarr.json): not a Zarr store, "
                         f"or an incomplete copy of one")
    if not isinstance(attrs, dict):
        raise InputError(f"{where}: attributes are a JSON {type(attrs).__name__}, not an object")
    return ZarrNode(fmt, kind, attrs, where)


def bad_metadata(where, what: str) -> InputError:
    return InputError(f"{where}: {what}; fix the metadata or write the store again")


def finite_numbers(values, n: int, where, what: str) -> np.ndarray:
    ok = isinstance(values, list) and len(values) == n and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    arr = np.array(values, dtype=np.float64) if ok else None
    if arr is None or not np.isfinite(arr).all():
        raise bad_metadata(where, f"{what} is {json.dumps(values)[:80]}, not a list of {n} finite numbers")
    return arr


def compose_transforms(transforms, ndim: int, where, what: str, required: bool) -> tuple[np.ndarray, np.ndarray]:
    """(S, T) of world = S * index + T from a ``coordinateTransformations`` list (NGFF 0.4/0.5)."""
    s, t = np.ones(ndim), np.zeros(ndim)
    if transforms is None and not required:
        return s, t
    if not isinstance(transforms, list) or not all(isinstance(x, dict) for x in transforms) or (
            required and not any(x.get("type") == "scale" for x in transforms)):
        raise bad_metadata(where, f"{what} coordinateTransformations must be a list with a 'scale' (NGFF 0.4)")
    for x in transforms:
        kind = x.get("type")
        if "path" in x:
            raise bad_metadata(where, f"{what} {kind} is stored in a file ('path'), which mrviewer does not read")
        if kind == "scale":
            k = finite_numbers(x.get("scale"), ndim, where, f"{what} scale")
            s, t = s * k, t * k
        elif kind == "translation":
            t = t + finite_numbers(x.get("translation"), ndim, where, f"{what} translation")
        elif kind != "identity":
            raise bad_metadata(where, f"{what} transformation type {kind!r} (NGFF 0.4/0.5 allow scale and translation)")
    return s, t


def checked_axes(axes, ndim: int, where) -> list[tuple[str, str, str | None]]:
    """(name, type, unit) per array axis; three space axes last, other axes before them."""
    if not isinstance(axes, list) or len(axes) != ndim or not all(
            isinstance(a, dict) and isinstance(a.get("name"), str) and isinstance(a.get("type", ""), (str, type(None)))
            for a in axes):
        raise bad_metadata(where, f"multiscale axes must be a list of {ndim} objects with a 'name' and a 'type' "
                                  f"(one per array axis)")
    guess = {"x": "space", "y": "space", "z": "space", "t": "time", "c": "channel"}
    out = [(a["name"], a.get("type") or guess.get(a["name"].lower(), ""), a.get("unit")) for a in axes]
    kinds = [k for _, k, _ in out]
    if kinds.count("space") != 3 or kinds[-3:] != ["space"] * 3 or ndim > 5:
        raise InputError(f"{where}: axes {', '.join(n + ':' + (k or '?') for n, k, _ in out)}; mrviewer reads "
                         f"images with three space axes last (z, y, x) and at most t and c before them")
    return out


def first_multiscale(attrs: dict, where) -> tuple[dict | None, str | None, int]:
    """(first multiscale, NGFF version, number of multiscales) of a group's attributes; (None, None, 0)
    when there are none."""
    ome = attrs.get("ome")
    if isinstance(ome, dict) and "multiscales" in ome:
        ms, version = ome["multiscales"], ome.get("version")
    elif "multiscales" in attrs:
        ms = attrs["multiscales"]
        version = ms[0].get("version") if isinstance(ms, list) and ms and isinstance(ms[0], dict) else None
    else:
        return None, None, 0
    if not isinstance(ms, list) or not ms or not isinstance(ms[0], dict):
        raise bad_metadata(where, "'multiscales' is not a non-empty list of objects (OME-NGFF)")
    if version not in NGFF_VERSIONS:
        raise InputError(f"{where}: OME-NGFF version {version!r}; mrviewer reads {' and '.join(NGFF_VERSIONS)}: "
                         f"convert the store to one of them (e.g. ome-zarr, bioformats2raw)")
    return ms[0], version, len(ms)


def mrviewer_attrs(attrs: dict, where, notes: list[str]) -> dict:
    """mrviewer's own attributes (``affine``, ``modality``, ``unit``, ``source``, ``value_range``), checked."""
    m = attrs.get("mrviewer")
    if m is None:
        return {}
    if not isinstance(m, dict):
        raise bad_metadata(where, "attribute 'mrviewer' is not an object")
    if m.get("version") != 1:
        notes.append(f"mrviewer attributes of version {m.get('version')!r} not known (1 is): ignored")
        return {}
    out: dict = {}
    if "affine" in m:
        rows = m["affine"]
        if not isinstance(rows, list) or len(rows) != 4:
            raise bad_metadata(where, "mrviewer.affine is not a 4x4 list of numbers")
        out["affine"] = np.stack([finite_numbers(r, 4, where, "a row of mrviewer.affine") for r in rows])
    for key in ("modality", "unit", "source"):
        if key in m:
            if not isinstance(m[key], str) or len(m[key]) > 1024:
                raise bad_metadata(where, f"mrviewer.{key} is not a string")
            out[key] = m[key]
    if "value_range" in m:
        lo, hi = finite_numbers(m["value_range"], 2, where, "mrviewer.value_range")
        if lo > hi:
            raise bad_metadata(where, f"mrviewer.value_range [{lo:g}, {hi:g}] has min > max")
        out["value_range"] = (float(lo), float(hi))
    return out


def check_spacing_range(where, sp_mm) -> None:
    lo, hi = limits.SPACING_RANGE_MM
    if not all(lo <= float(v) <= hi for v in sp_mm):   # NaN fails too
        txt = " x ".join(f"{float(v):.4g}" for v in sp_mm)
        raise bad_metadata(where, f"voxel spacing {txt} mm (scale times unit) is outside {lo:g} .. {hi:g} mm")


def mm_factors(axes, where, notes: list[str]) -> np.ndarray:
    """Millimetres per unit of each space axis (no unit: mm, noted)."""
    units = [u for _, _, u in axes[-3:]]
    bad = [u for u in units if u is not None and (not isinstance(u, str) or u.lower() not in MM_PER_UNIT)]
    if bad:
        raise InputError(f"{where}: space axis unit {bad[0]!r} is not a length unit mrviewer knows "
                         f"({', '.join(MM_PER_UNIT)})")
    if None in units:
        notes.append("a space axis has no unit: taken as millimetres")
    return np.array([1.0 if u is None else MM_PER_UNIT[u.lower()] for u in units])


def ngff_affine(names, sp_mm, origin_mm, notes: list[str]) -> np.ndarray:
    """Voxel index (x, y, z, 1) -> LPS mm from NGFF's world = S * index + T, the axes named x, y, z
    taken as LPS x, y, z (array axis j of the three space axes is voxel axis 2 - j)."""
    lower = [n.lower() for n in names]
    if sorted(lower) == ["x", "y", "z"]:
        world = ["xyz".index(n) for n in lower]
    else:
        world = [2, 1, 0]
        notes.append(f"space axes named {', '.join(names)}: taken as z, y, x")
    aff = np.zeros((4, 4))
    aff[3, 3] = 1.0
    for j in range(3):
        aff[world[j], 2 - j], aff[world[j], 3] = sp_mm[j], origin_mm[j]
    return aff


def is_ngff_image(folder: Path) -> bool:
    """Whether ``folder`` holds OME-NGFF multiscale metadata (damaged metadata: False)."""
    try:
        attrs = read_node(folder, str(folder)).attrs if is_zarr_store(folder) else {}
    except InputError:
        return False
    return "multiscales" in attrs or "multiscales" in (attrs.get("ome") if isinstance(attrs.get("ome"), dict) else {})
