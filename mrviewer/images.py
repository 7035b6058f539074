"""Writing rendered images through OpenImageIO: ``.png`` 8-bit RGBA, ``.exr`` float RGBA, ``.tif``.

Writes go to a temporary file beside the target and are renamed into place, so a failed
write leaves nothing half-written.
"""
from __future__ import annotations

import os
from pathlib import Path
import tempfile

import numpy as np

from .errors import InputError

FORMATS = {".png": "uint8", ".exr": "float", ".tif": "uint16", ".tiff": "uint16"}


def to_uint8(img: np.ndarray) -> np.ndarray:
    return np.rint(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)


def write_image(path, img: np.ndarray) -> Path:
    """Write an (H, W, C) float image in [0, 1]; the file type follows the extension."""
    import OpenImageIO as oiio

    path = Path(path)
    ext = path.suffix.lower()
    if ext not in FORMATS:
        raise InputError(f"{path}: unsupported image type '{ext}'; use .png, .exr or .tif")
    if not path.parent.exists():
        raise InputError(f"{path}: folder {path.parent} does not exist; create it or choose another -o")
    h, w, c = img.shape
    if FORMATS[ext] == "uint8":
        pixels, fmt = to_uint8(img), oiio.UINT8
    elif FORMATS[ext] == "uint16":
        pixels, fmt = np.rint(np.clip(img, 0, 1) * 65535).astype(np.uint16), oiio.UINT16
    else:
        pixels, fmt = np.ascontiguousarray(img, dtype=np.float32), oiio.FLOAT
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=ext, dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)       # mkstemp makes 0600; an image is an ordinary file
    try:
        out = oiio.ImageOutput.create(tmp)
        if out is None:
            raise InputError(f"{path}: OpenImageIO cannot write '{ext}' files ({oiio.geterror()})")
        spec = oiio.ImageSpec(w, h, c, fmt)
        if c == 4:
            spec.alpha_channel = 3
        ok = out.open(tmp, spec) and out.write_image(pixels)
        err = out.geterror()
        out.close()
        if not ok:
            raise InputError(f"{path}: writing failed ({err})")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_image(path) -> np.ndarray:
    """Read an image as float32 (H, W, C) in [0, 1] (tests, comparisons)."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(f"{path}: cannot read image ({oiio.geterror()})")
    try:
        return np.asarray(inp.read_image(format=oiio.FLOAT), dtype=np.float32)
    finally:
        inp.close()
