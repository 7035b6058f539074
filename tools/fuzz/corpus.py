"""The corpus of a run: the fixed inputs (specials, then each seed unmutated), then mutated
seeds, 1-4 seeded mutations stacked per input.  Input ``i`` depends only on ``(seed, i)``."""
from __future__ import annotations

import dataclasses
import random

from .byte_mutations import m_bitflip, m_bytes, m_chunk, m_text_number, m_truncate
from .case import Case
from .dicom_mutations import m_dicom_bytes, m_dicom_element, m_dicom_series
from .format_mutations import (m_gzip_payload, m_header_line, m_nifti_field, m_npy_header, m_vti_attr,
                               m_vti_binary_header)
from .seeds import SPACING_ARGS, build_seeds, met_header
from .zarr_mutations import m_json_field, m_zarr_chunk


#: The mutators of each reader, with their weights.
_BYTE_MUTATORS = ((m_bitflip, 3), (m_bytes, 3), (m_truncate, 2), (m_chunk, 2))
_MUTATORS = {
    "NIfTI": _BYTE_MUTATORS + ((m_nifti_field, 6), (m_gzip_payload, 6)),
    "NRRD": _BYTE_MUTATORS + ((m_text_number, 4), (m_header_line, 6), (m_gzip_payload, 2)),
    "MetaImage": _BYTE_MUTATORS + ((m_text_number, 4), (m_header_line, 6), (m_gzip_payload, 2)),
    "VTI": _BYTE_MUTATORS + ((m_text_number, 4), (m_vti_attr, 8), (m_vti_binary_header, 3)),
    "NPY": _BYTE_MUTATORS + ((m_text_number, 3), (m_npy_header, 5)),
    "DICOM": ((m_dicom_bytes, 5), (m_dicom_element, 10), (m_dicom_series, 4)),
    "Zarr": _BYTE_MUTATORS + ((m_text_number, 4), (m_json_field, 10)),
    "Zarr-chunks": ((m_zarr_chunk, 1),),
}


_EXTS = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd", ".vti", ".npy", ".dcm", ".zarr")


def _specials() -> list[Case]:
    """Fixed inputs that no byte mutation gives: special files, links, directories."""
    out: list[Case] = []

    def add(name, target, files=None, links=None, dirs=None, args=None):
        out.append(Case(files=files or {}, links=links or {}, dirs=dirs or [], target=target,
                        reader="special", name="special", mutations=[name], args=args or []))

    for ext in _EXTS:
        args = list(SPACING_ARGS) if ext == ".npy" else []
        add(f"empty file c{ext}", f"c{ext}", files={f"c{ext}": b""}, args=args)
        add(f"c{ext} -> /dev/zero", f"c{ext}", links={f"c{ext}": "/dev/zero"}, args=args)
        add(f"c{ext} -> /dev/null", f"c{ext}", links={f"c{ext}": "/dev/null"}, args=args)
        add(f"directory named c{ext}", f"c{ext}", dirs=[f"c{ext}"], args=args)
        add(f"broken link c{ext}", f"c{ext}", links={f"c{ext}": "does-not-exist"}, args=args)
        add(f"1 KiB of 0xff in c{ext}", f"c{ext}", files={f"c{ext}": b"\xff" * 1024}, args=args)
    # file names that an error message must not print raw (it names the file)
    for name in ("e\x1b[2J\x1b[31m.nii", "e\nsecond line.nrrd", "e\rback.mha", "e\udcff.vti",
                 "e\u2028.npy", "e\x85.mhd", "e\x1b]0;title\x07.nii", "e\x7f.nhdr"):
        args = list(SPACING_ARGS) if name.endswith(".npy") else []
        add(f"empty file named {name!r}", name, files={name: b""}, args=args)
    add("DICOM folder named 'd\\n\\x1b' with junk", "d\n\x1b[1m", files={"d\n\x1b[1m/a.dcm": b"DICM"})
    add("/dev/zero itself", "z", links={"z": "/dev/zero"})
    add("empty folder", "d", dirs=["d"])
    add("folder of non-DICOM files", "d", files={"d/a.txt": b"hello", "d/b": b"\x00" * 10})
    add("mhd: ElementDataFile = /dev/zero", "c.mhd", files={"c.mhd": met_header([
        ("ObjectType", "Image"), ("NDims", "3"), ("DimSize", "64 64 64"), ("ElementType", "MET_SHORT"),
        ("ElementDataFile", "/dev/zero")])})
    add("mhd: ElementDataFile = /dev/zero, HeaderSize -1", "c.mhd", files={"c.mhd": met_header([
        ("ObjectType", "Image"), ("NDims", "3"), ("DimSize", "64 64 64"), ("ElementType", "MET_SHORT"),
        ("HeaderSize", "-1"), ("ElementDataFile", "/dev/zero")])})
    add("mhd: compressed data from /dev/zero", "c.mhd", files={"c.mhd": met_header([
        ("ObjectType", "Image"), ("NDims", "3"), ("DimSize", "64 64 64"), ("ElementType", "MET_SHORT"),
        ("CompressedData", "True"), ("ElementDataFile", "/dev/zero")])})
    add("mhd: ASCII data from /dev/zero", "c.mhd", files={"c.mhd": met_header([
        ("ObjectType", "Image"), ("NDims", "3"), ("DimSize", "64 64 64"), ("ElementType", "MET_SHORT"),
        ("BinaryData", "False"), ("ElementDataFile", "/dev/zero")])})
    for enc in ("raw", "gzip", "text"):
        add(f"nhdr: data file /dev/zero, encoding {enc}", "c.nhdr", files={"c.nhdr": (
            "NRRD0004\ntype: short\ndimension: 3\nsizes: 64 64 64\nencoding: %s\nendian: little\n"
            "data file: /dev/zero\n" % enc).encode()})
    add("nhdr: data file /dev/zero, byte skip -1", "c.nhdr", files={"c.nhdr": (
        b"NRRD0004\ntype: short\ndimension: 3\nsizes: 64 64 64\nencoding: raw\nendian: little\n"
        b"byte skip: -1\ndata file: /dev/zero\n")})
    add("nhdr: data file is the folder", "c.nhdr", files={"c.nhdr": (
        b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 4 4\nencoding: raw\nendian: little\ndata file: .\n")})
    return out


UNMUTATED = "none (the seed itself)"


class Corpus:
    """Seeds + specials; ``case(i)`` is a pure function of (seed, i)."""

    def __init__(self, seed: int = 1):
        self.seed = seed
        self.seeds = build_seeds()
        self.specials = _specials()
        self.readers = sorted({s.reader for s in self.seeds})

    @property
    def n_fixed(self) -> int:
        """Inputs before the mutated ones: the specials, then each seed unmutated."""
        return len(self.specials) + len(self.seeds)

    def seed_of(self, i: int) -> int:
        return (i - len(self.specials)) % len(self.seeds)

    def case(self, i: int) -> Case:
        ns = len(self.specials)
        if i < ns:
            c = self.specials[i]
            c = dataclasses.replace(c, files=dict(c.files), links=dict(c.links), dirs=list(c.dirs),
                                    mutations=list(c.mutations), index=i)
            return c
        k = (i - ns) % len(self.seeds)
        s = self.seeds[k]
        c = Case(files=dict(s.files), main=s.main, header_len=s.header_len, reader=s.reader, name=s.name,
                 index=i, target=s.target, args=list(s.args), command=s.command)
        if i < self.n_fixed:
            c.mutations = [UNMUTATED]
            return c
        rng = random.Random(f"mrviewer-fuzz/{self.seed}/{i}")
        n_mut = rng.choices((1, 2, 3, 4), weights=(55, 25, 12, 8))[0]
        funcs, weights = zip(*_MUTATORS[s.reader])
        tries = 0
        while len(c.mutations) < n_mut and tries < 20:
            tries += 1
            f = rng.choices(funcs, weights=weights)[0]
            try:
                what = f(rng, c)
            except Exception as e:  # a mutator bug must not stop the run: note it, go on
                what = None
                c.mutations.append(f"({f.__name__} failed: {type(e).__name__}: {e})"[:200])
            if what:
                c.mutations.append(what)
        if not c.mutations:
            c.mutations = ["none (no mutation applied)"]
        return c
