"""Writing rendered images through OpenImageIO: ``.png`` 8-bit RGBA, ``.exr`` float RGBA, ``.tif``.

Owns the image files: the output-path checks, the atomic write and :func:`read_image`; no state.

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


def check_output_path(path) -> Path:
    """Refuse an output image path that cannot be written, before any work is done.

    The extension must be a known image type, the path must not be a folder, and a file must be
    creatable in its folder (tried for real: a temporary file is made and removed, so read-only
    folders, ``/proc`` and full disks are caught too).
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in FORMATS:
        raise InputError(f"{path}: unsupported image type '{path.suffix}'; use .png, .exr or .tif")
    if path.is_dir():
        raise InputError(f"{path}: is a folder; give a file name, e.g. {path / ('image' + ext)}")
    parent = path.parent
    if not parent.is_dir():
        raise InputError(f"{path}: folder {parent} does not exist; create it or choose another -o")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=ext, dir=parent)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise InputError(f"{path}: cannot write in {parent} ({exc.strerror or exc}); choose another -o") from None
    return path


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
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=ext, dir=path.parent)
    except OSError as exc:
        raise InputError(f"{path}: cannot write in {path.parent} ({exc.strerror or exc}); choose another -o") from None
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
    except OSError as exc:
        raise InputError(f"{path}: writing failed ({exc.strerror or exc})") from None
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
