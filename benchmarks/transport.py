"""Carry real volumes to a machine without ../shared (the GPU machine): a compact file format.

``pack_volume`` writes a JSON header line and the voxels split into high and low byte planes,
LZMA-compressed (a 512x512x160 int16 CT: 82 MB -> about 25 MB); ``unpack_volume`` reads it
back into a :class:`mrviewer.volume.Volume`. No pickle. The benchmarks' ``--data-dir DIR`` takes
``DIR/chest.vol`` and ``DIR/head.vol`` (``benchmarks/data.py``).

    python -m benchmarks.transport ../shared/data/lidc-idri-0001_chest_ct .devdata/chest.vol
"""
from __future__ import annotations

import argparse
import json
import lzma

import numpy as np

from mrviewer.volume import Volume


def pack_volume(vol: Volume, path) -> None:
    v = np.ascontiguousarray(vol.voxels)
    if v.dtype != np.int16:
        raise ValueError("pack_volume carries int16 volumes only")
    u = v.view(np.uint16)
    planes = np.stack([(u >> 8).astype(np.uint8), (u & 255).astype(np.uint8)])
    head = {"shape": list(v.shape), "spacing": list(vol.spacing), "affine": np.asarray(vol.affine).tolist(),
            "modality": vol.modality, "unit": vol.unit, "source": vol.source}
    with open(path, "wb") as f:
        f.write(json.dumps(head).encode() + b"\n")
        f.write(lzma.compress(planes.tobytes(), preset=6))


def unpack_volume(path) -> Volume:
    with open(path, "rb") as f:
        head = json.loads(f.readline())
        raw = lzma.decompress(f.read())
    shape = tuple(head["shape"])
    planes = np.frombuffer(raw, np.uint8).reshape((2,) + shape)
    u = (planes[0].astype(np.uint16) << 8) | planes[1]
    return Volume(u.view(np.int16), tuple(head["spacing"]), np.array(head["affine"]), head["modality"],
                  head["unit"], head["source"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", help="a volume mrviewer.reading.read_volume reads (a DICOM folder, NIfTI, ...)")
    ap.add_argument("dst", help="the .vol file to write")
    a = ap.parse_args(argv)
    from mrviewer.reading import read_volume
    pack_volume(read_volume(a.src), a.dst)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
