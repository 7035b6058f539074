"""The brick stores in the cache: when a volume goes to one, finding, opening or building it.

Owns the decision (:func:`brick_store_bytes`, 1 GiB by default) and the cache policy of a brick store: a
hit, a rebuild, a store for this run only in $TMPDIR.

The store's format, writer and reader are :mod:`mrviewer.preprocess.brick_store`; the cache's view of the
stores (its info, eviction and clearing) is :mod:`mrviewer.preprocess.cache_folder`'s scan.
"""
from __future__ import annotations

import atexit
import os
from pathlib import Path
import shutil
import sys
import tempfile

from .blocking import BlockPyramid
from . import cache
from .brick_store import build_brick_store, open_brick_store
from .cache_folder import CacheWriteError, remove_store, tree_stat
from ..errors import InputError, printable

__all__ = ["BRICK_STORE_BYTES", "BRICK_STORE_ENV", "brick_store_bytes", "load_or_build_store"]


#: Volumes of more bytes than this go to a brick store (1 GiB); ``$MRVIEWER_BRICK_STORE_BYTES`` overrides it.
BRICK_STORE_BYTES = 1 << 30


BRICK_STORE_ENV = "MRVIEWER_BRICK_STORE_BYTES"


def brick_store_bytes() -> int:
    """The volume size above which the pre-processing goes to a brick store (``$MRVIEWER_BRICK_STORE_BYTES``)."""
    text = os.environ.get(BRICK_STORE_ENV, "").strip()
    if not text:
        return BRICK_STORE_BYTES
    try:
        n = int(float(text))
    except (ValueError, OverflowError):
        n = -1
    if n < 0:
        raise InputError(f"{BRICK_STORE_ENV}={text!r} is not a number of bytes; set it to e.g. 1073741824, "
                         f"or unset it for the default of {BRICK_STORE_BYTES} (1 GiB)")
    return n


def _session_store(voxels, block_size: int, kw: dict) -> BlockPyramid:
    """A store in a fresh folder of the system's temporary folder ($TMPDIR), removed at exit (``atexit``)."""
    try:
        folder = Path(tempfile.mkdtemp(prefix="mrviewer-bricks-"))
    except OSError as exc:
        raise InputError(f"cannot create a temporary brick store in {tempfile.gettempdir()} ({exc}); "
                         "set TMPDIR to a writable folder with room") from None
    atexit.register(shutil.rmtree, folder, True)
    return open_brick_store(_build(voxels, folder / "pyramid.zarr", "", block_size, kw), verify=False)


def _build(voxels, path: Path, key: str, block_size: int, kw: dict) -> Path:
    try:
        return build_brick_store(voxels, path, key, block_size, **kw)
    except CacheWriteError as exc:
        raise InputError(str(exc)) from None


def load_or_build_store(volume, block_size: int = 16, *, use_cache: bool = True, progress: bool = True,
                        distortion: bool = True):
    """:func:`~mrviewer.preprocess.pipeline.load_or_build_pyramid_status` for a volume above :func:`brick_store_bytes`:
    (pyramid on a brick store, cache status, path).

    A valid store for the volume's fingerprint is a hit (opened, its folder's time touched for the LRU); an
    invalid one is reported in one line, removed and rebuilt. ``use_cache=False``: a store in $TMPDIR removed
    at exit (status "off"). A store alone larger than the cache limit, or a cache folder that cannot be
    written, is used for this run and removed at exit (status "not written: ..."). Write failures during the
    build raise InputError (nothing is left behind).
    """
    kw = dict(stats=distortion, modality=volume.modality, value_range=volume.value_range, progress=progress)
    if not use_cache:
        return _session_store(volume.voxels, block_size, kw), "off", None
    limit = cache.max_bytes()
    key = cache.fingerprint(volume.voxels, volume.spacing, volume.affine, block_size)
    path = cache.brick_path(key)
    if path.exists():
        try:
            pyr = open_brick_store(path, key, shape=volume.voxels.shape, dtype=volume.voxels.dtype,
                                   block_size=block_size)
        except Exception as exc:  # damaged, unfinished, edited, foreign: never trusted
            print(f"mrviewer: brick store {path} is invalid ({printable(exc)}); rebuilding it", file=sys.stderr)
            pyr = None
        if pyr is not None and (pyr.distortion_stats is not None or not distortion):
            try:
                os.utime(path)  # LRU: used now
            except OSError:
                pass
            return pyr, "hit", str(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        probe = Path(tempfile.mkdtemp(prefix=".tmp-", suffix=".zarr", dir=path.parent))
        probe.rmdir()
    except OSError as exc:
        print(f"mrviewer: cannot write brick stores in {path.parent} ({exc}); using a temporary one", file=sys.stderr)
        return _session_store(volume.voxels, block_size, kw), f"not written: {exc}", None
    _build(volume.voxels, path, key, block_size, kw)
    size = tree_stat(path).st_size
    pyr = open_brick_store(path, key, verify=False)
    if size > limit:
        atexit.register(remove_store, path)
        why = (f"the brick store ({size / 1e9:.2f} GB) alone exceeds the cache limit of {limit / 1e9:.2f} GB in "
               f"{path.parent}; raise {cache.MAX_GB_ENV} to keep it (removed at exit)")
        print(f"mrviewer: {why}", file=sys.stderr)
        return pyr, f"not written: {why}", None
    try:
        cache.evict(keep=path, limit=limit)
    except OSError as exc:
        print(f"mrviewer: could not evict old cache entries in {cache.cache_dir()} ({exc})", file=sys.stderr)
    return pyr, "written", str(path)
