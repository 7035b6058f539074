"""Zarr-aware mutations: a field of a store's JSON metadata replaced or deleted, and a store's chunk
files damaged (flipped, overwritten, truncated, emptied, swapped or deleted).

Same protocol as byte_mutations: ``m_*(rng, case, fname=None)`` returns a description or None.
"""
from __future__ import annotations

import json

from .byte_mutations import m_bitflip, m_bytes, m_chunk, m_truncate
from .seeds import ZARR_METADATA

#: Values a metadata field is replaced by: wrong types, hostile sizes, unknown names.
_JSON_VALUES = (None, True, 0, -1, 1, 2, 3, 7, 2 ** 31, 2 ** 63, 2 ** 64, 1e308, float("nan"), float("inf"), -0.5,
                "", "x", "<i8", "|O", "<U3", "|b1", ">f8", "<c8", "int64", "float16", "bool", "complex64", "r8",
                "zstd", "blosc", "gzip", "bytes", "transpose", "F", "C", "/", ".", "\x1b[31m", "a\nb", "../..",
                "/dev/zero", "x" * 5000, [], {}, [1], [0, 0, 0], [-1, 5, 6], [2, 3], [4, 5, 6, 7],
                [100000, 100000, 100000], [2000, 2000, 2000], [16385, 2, 2], [1, 1, 1], [1e308, 1, 1],
                ["z", "y", "x"], [{"name": "x"}], {"name": "zstd"}, {"id": "blosc", "cname": "nope"},
                {"id": "nope"}, [{"type": "scale", "scale": [0, 0, 0]}], [{"type": "translation"}])


def _paths(node, prefix=()):
    """Every (path, value) of a JSON document, depth first; a path is a tuple of keys and indices."""
    yield prefix, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, prefix + (i,))


def m_json_field(rng, case, fname=None):
    """One field of a metadata file (the case's main one 75% of the time) replaced or deleted."""
    names = sorted(f for f in case.files if f.endswith(ZARR_METADATA))
    if not names:
        return None
    fname = fname or (case.main if case.main in names and rng.random() < 0.75 else rng.choice(names))
    try:
        doc = json.loads(case.files[fname])
    except (ValueError, UnicodeDecodeError):
        return None
    paths = [p for p, _ in _paths(doc) if p]
    if not paths:
        return None
    path = rng.choice(paths)
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    last = path[-1]
    if rng.random() < 0.2:
        del parent[last]
        what = "deleted"
    else:
        value = rng.choice(_JSON_VALUES)
        parent[last] = value
        what = f"= {json.dumps(value)[:40]}"
    case.files[fname] = json.dumps(doc).encode()        # NaN and Infinity as JSON's readers see them
    return f"json {'/'.join(map(str, path))[:80]} {what} in {fname}"


def m_zarr_chunk(rng, case, fname=None):
    """One chunk file damaged: bytes flipped or overwritten, cut, emptied, swapped with another, or deleted."""
    chunks = sorted(f for f in case.files if not f.endswith(ZARR_METADATA))
    if not chunks:
        return None
    fname = fname or (case.main if case.main in chunks and rng.random() < 0.5 else rng.choice(chunks))
    op = rng.choice(("bitflip", "bytes", "truncate", "chunk", "empty", "swap", "delete"))
    if op == "empty":
        case.files[fname] = b""
        return f"zarr chunk {fname} emptied"
    if op == "delete":            # a missing chunk reads as the fill value: no error
        del case.files[fname]
        return f"zarr chunk {fname} deleted"
    if op == "swap":
        other = rng.choice(chunks)
        case.files[fname], case.files[other] = case.files[other], case.files[fname]
        return f"zarr chunks {fname} and {other} swapped"
    mutate = {"bitflip": m_bitflip, "bytes": m_bytes, "truncate": m_truncate, "chunk": m_chunk}[op]
    return mutate(rng, case, fname)
