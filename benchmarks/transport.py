"""Carry real volumes to a machine without ../shared (the GPU machine): a compact file format.

``pack_volume`` writes a JSON header line and the voxels split into high and low byte planes,
LZMA-compressed (a 512x512x160 int16 CT: 82 MB -> about 25 MB); ``unpack_volume`` reads it
back into a :class:`mrviewer.volume.Volume`. No pickle.
"""
from __future__ import annotations

import json
import lzma
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from mrviewer.volume import Volume  # noqa: E402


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


if __name__ == "__main__":
    from mrviewer.reading import read_volume
    src, dst = sys.argv[1], sys.argv[2]
    pack_volume(read_volume(src), dst)
