"""The preset library: mrviewer's JSON presets in ``presets/`` and 3D Slicer's XML presets.

Owns the preset names and files (JSON and Slicer's XML) and their loading; no state.

``presets/NAME.json`` (format in ``presets/README.md``) and 3D Slicer's
``presets/slicer_volume_rendering_presets.xml``; :func:`load_preset` finds either by name,
:func:`list_presets` lists them. The TFs are :class:`~mrviewer.transfer.model.TransferFunction`.

A JSON preset with ``"values": "foreground"`` is *relative* to the volume's intensities
(:mod:`mrviewer.transfer.relative`: ``x = 0`` at the volume's Otsu threshold, ``x = 1`` at its
foreground's 99.5th percentile); ``load_preset(name, volume=vol)`` resolves it for ``vol``.
mrviewer's relative presets (``mr-auto``, ``mr-bright``) have names of their own, so none
shadows a Slicer preset (Slicer's ``MR-Default`` stays its absolute ramp from 20).
"""
from __future__ import annotations

import difflib
import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..errors import InputError
from .model import TransferFunction
from .relative import FOREGROUND, resolve_for

__all__ = [
    "load_preset",
    "list_presets",
    "load_slicer_presets",
    "preset_from_json_file",
    "SLICER_XML",
    "SLICER_SOURCE",
    "RELATIVE_NOTE",
]

#: File name of 3D Slicer's presets inside the presets folder.
SLICER_XML = "slicer_volume_rendering_presets.xml"
#: ``source`` of TFs read from Slicer's XML.
SLICER_SOURCE = "3D Slicer presets"
#: What :func:`list_presets` adds to the source of a relative preset.
RELATIVE_NOTE = "relative to the volume's intensities"


# --------------------------------------------------------------------------------------------
# 3D Slicer presets
# --------------------------------------------------------------------------------------------
def _slicer_numbers(text: str, group: int, what: str) -> np.ndarray:
    toks = text.split()
    if not toks:
        raise ValueError(f"{what} is empty")
    try:
        count = int(float(toks[0]))
        nums = [float(t) for t in toks[1:]]
    except ValueError:
        raise ValueError(f"{what}: not a list of numbers") from None
    if count != len(nums):
        raise ValueError(f"{what}: says {count} numbers but {len(nums)} follow")
    if count == 0 or count % group:
        raise ValueError(f"{what}: {count} numbers is not a whole number of {group}-tuples")
    return np.array(nums, dtype=np.float64).reshape(-1, group)


def _slicer_modality(name: str) -> str:
    prefix = name.split("-", 1)[0].upper()
    return {"CT": "CT", "UCT": "CT", "MR": "MR", "DTI": "MR", "US": "US"}.get(prefix, "OT")


def load_slicer_presets(path) -> dict[str, TransferFunction]:
    """Parse a 3D Slicer volume-rendering presets file (``<VolumeProperty .../>`` elements).

    Each ``VolumeProperty`` gives ``name``, ``scalarOpacity="N v a v a ..."`` and
    ``colorTransfer="N v r g b ..."`` (the leading N counts the numbers that follow), and the
    shading attributes ``ambient diffuse specular specularPower shade``. Slicer's opacity is per
    1 mm (VTK's ScalarOpacityUnitDistance default), so ``unit_distance_mm = 1``.
    ``gradientOpacity``, ``interpolation`` and ``effectiveRange`` are ignored.

    Returns name -> TransferFunction in file order. Raises InputError naming the file (and the
    preset) for an unreadable file or a malformed entry.
    """
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except OSError as exc:
        raise InputError(f"{path}: cannot read Slicer presets ({exc.strerror or exc})") from None
    except ET.ParseError as exc:
        raise InputError(f"{path}: not a valid Slicer presets XML file ({exc})") from None
    out: dict[str, TransferFunction] = {}
    elems = [root] if root.tag == "VolumeProperty" else list(root.iter("VolumeProperty"))
    if not elems:
        raise InputError(f"{path}: no <VolumeProperty> presets in this file")
    for i, el in enumerate(elems):
        a = el.attrib
        name = a.get("name") or f"preset{i + 1}"
        try:
            for key in ("scalarOpacity", "colorTransfer"):
                if key not in a:
                    raise ValueError(f"missing attribute '{key}'")
            opacity = _slicer_numbers(a["scalarOpacity"], 2, "scalarOpacity")
            color = _slicer_numbers(a["colorTransfer"], 4, "colorTransfer")

            def num(key, default):
                return float(a[key]) if key in a else default

            tf = TransferFunction(
                name=name, color=color, opacity=opacity,
                ambient=num("ambient", 0.1), diffuse=num("diffuse", 0.9),
                specular=num("specular", 0.2), specular_power=num("specularPower", 10.0),
                shade=bool(int(float(a.get("shade", "1")))), unit_distance_mm=1.0,
                modality=_slicer_modality(name), source=SLICER_SOURCE)
        except ValueError as exc:
            msg = str(exc)
            prefix = f"TF '{name}' "
            msg = msg[len(prefix):] if msg.startswith(prefix) else msg
            raise InputError(f"{path}: Slicer preset '{name}': {msg}") from None
        out[name] = tf
    return out


# --------------------------------------------------------------------------------------------
# preset lookup
# --------------------------------------------------------------------------------------------
def _presets_dir() -> Path:
    from ..resources import presets_dir
    return presets_dir()


def preset_from_json_file(path) -> TransferFunction:
    """Load one JSON preset file; InputError naming the file and the problem when malformed."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"preset file '{path}' not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read preset ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    try:
        return TransferFunction.from_json_dict(d, default_name=path.stem)
    except ValueError as exc:
        raise InputError(f"{path}: bad preset: {exc}") from None


def _json_files(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.json"), key=lambda p: p.stem.lower())


def _json_header(path: Path) -> tuple[str, str, str, str]:
    """(name, source, modality, values) of a JSON preset without full validation."""
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a readable JSON preset ({exc})") from None
    if not isinstance(d, dict):
        raise InputError(f"{path}: bad preset: top level must be a JSON object")
    return (str(d.get("name", path.stem)), str(d.get("source", "")), str(d.get("modality", "CT")),
            str(d.get("values", "absolute")))


def list_presets() -> list[tuple[str, str, str]]:
    """``(name, source, modality)`` of every preset: mrviewer's JSON ones first, then Slicer's.

    A Slicer preset whose name (case-insensitively) is also a JSON preset is listed once, as the
    JSON one, since :func:`load_preset` gives that. A relative preset (``"values": "foreground"``)
    has ``(...; RELATIVE_NOTE)`` added to its source: ``mrviewer (relative to the volume's intensities)``.
    """
    folder = _presets_dir()
    rows = [(name, f"{source} ({RELATIVE_NOTE})" if values == FOREGROUND else source, modality)
            for name, source, modality, values in map(_json_header, _json_files(folder))]
    taken = {r[0].lower() for r in rows} | {p.stem.lower() for p in _json_files(folder)}
    xml = folder / SLICER_XML
    if xml.is_file():
        for name, tf in load_slicer_presets(xml).items():
            if name.lower() not in taken:
                rows.append((name, tf.source, tf.modality))
    return rows


def _looks_like_path(s: str) -> bool:
    return s.lower().endswith(".json") or "/" in s or "\\" in s


def load_preset(name_or_path, volume=None) -> TransferFunction:
    """A TF from a JSON file path, a mrviewer preset name, or a 3D Slicer preset name.

    Names match exactly first, then case-insensitively; a JSON preset (by file stem or its
    "name") takes precedence over a Slicer preset of the same name. An unknown name raises
    InputError: ``unknown preset 'X'; did you mean 'A' or 'B'? (mrviewer presets lists all)``.

    With ``volume`` (a Volume or a voxel array) a relative preset is resolved for it
    (:func:`~mrviewer.transfer.relative.resolve_for`); absolute ones come unchanged either way.
    Without it a relative preset comes in its relative coordinate (``values == "foreground"``).
    """
    tf = _find_preset(name_or_path)
    return tf if volume is None else resolve_for(tf, volume)


def _find_preset(name_or_path) -> TransferFunction:
    """:func:`load_preset` without the resolution."""
    if isinstance(name_or_path, Path) or _looks_like_path(str(name_or_path)):
        return preset_from_json_file(name_or_path)
    name = str(name_or_path)
    folder = _presets_dir()
    json_files = _json_files(folder)
    # JSON presets, by stem and by declared name
    json_names: dict[str, Path] = {}
    for p in json_files:
        json_names.setdefault(p.stem, p)
    for p in json_files:
        json_names.setdefault(_json_header(p)[0], p)
    xml = folder / SLICER_XML
    slicer = load_slicer_presets(xml) if xml.is_file() else {}

    for exact in (True, False):
        key = name if exact else name.lower()
        for n, p in json_names.items():
            if (n if exact else n.lower()) == key:
                return preset_from_json_file(p)
        for n, tf in slicer.items():
            if (n if exact else n.lower()) == key:
                return tf

    candidates = list(dict.fromkeys(list(json_names) + list(slicer)))
    lowered = {c.lower(): c for c in candidates}
    close = difflib.get_close_matches(name.lower(), list(lowered), n=3, cutoff=0.6)
    # also suggest names that contain the query (e.g. "aaa" -> "CT-AAA")
    if len(close) < 3 and len(name) >= 3:
        for c in lowered:
            if name.lower() in c and c not in close:
                close.append(c)
            if len(close) >= 3:
                break
    if close:
        sugg = [f"'{lowered[c]}'" for c in close]
        hint = sugg[0] if len(sugg) == 1 else ", ".join(sugg[:-1]) + " or " + sugg[-1]
        raise InputError(f"unknown preset '{name}'; did you mean {hint}? (mrviewer presets lists all)")
    raise InputError(f"unknown preset '{name}' (mrviewer presets lists all)")
