"""The pre-processing cache's folder: where it is, what its files are named, the one scan of it and the
removal of an entry, and the error of a write that failed.

Owns the cache folder's location, file-name patterns, scan and removals, and :class:`CacheWriteError`.

What both kinds of entry share: the ``.npz`` entries of :mod:`mrviewer.preprocess.cache` (``<key[:32]>.npz``,
temporary files ``.tmp-*.npz``) and the Zarr brick stores of :mod:`mrviewer.preprocess.brick_store`
(``bricks/<key[:32]>.zarr``, temporary folders ``bricks/.tmp-*.zarr``). The cache's info, eviction and
clearing (:mod:`mrviewer.preprocess.cache`) see the folder through :func:`scan_folder` and delete through
:func:`remove_entry`; only files and folders named like entries or temporary ones are ever touched.

A leaf: it imports nothing of mrviewer, so the cache, the brick store and the brick cache all import it.
"""
from __future__ import annotations

from collections import namedtuple
import os
from pathlib import Path
import re
import shutil
import stat
import uuid

__all__ = ["BRICKS", "ENTRY_RE", "STORE_RE", "STORE_TEMP_RE", "TEMP_RE", "CacheWriteError", "TreeStat", "cache_dir",
           "remove_entry", "remove_store", "scan_folder", "tree_stat"]


#: Sub-folder of the cache holding the brick stores.
BRICKS = "bricks"
#: A ``.npz`` cache entry and a writer's temporary file of one (in the cache folder).
ENTRY_RE = re.compile(r"[0-9a-f]{32}\.npz")
TEMP_RE = re.compile(r"\.tmp-.*\.npz")
#: A brick store and a temporary one (being built, or being deleted) (in :data:`BRICKS`).
STORE_RE = re.compile(r"[0-9a-f]{32}\.zarr")
STORE_TEMP_RE = re.compile(r"\.tmp-.*\.zarr")


class CacheWriteError(OSError):
    """The cache entry was not written; the message names the folder and the fix."""


def cache_dir() -> Path:
    """The cache folder: ``$MRVIEWER_CACHE`` or the platform's user cache folder."""
    env = os.environ.get("MRVIEWER_CACHE")
    if env:
        return Path(env)
    import platformdirs
    return Path(platformdirs.user_cache_dir("mrviewer"))


#: A folder's :func:`tree_stat`: the fields of ``os.stat_result`` that the cache reads.
TreeStat = namedtuple("TreeStat", "st_size st_mtime st_mtime_ns")


def tree_stat(path: Path) -> TreeStat:
    """Bytes of the files under ``path`` and its newest modification time (the folder's own included)."""
    st = path.stat()
    size, newest = 0, st.st_mtime_ns
    for root, _, files in os.walk(path):
        for f in files:
            try:
                s = os.stat(os.path.join(root, f))
            except FileNotFoundError:
                continue
            size, newest = size + s.st_size, max(newest, s.st_mtime_ns)
    return TreeStat(size, newest / 1e9, newest)


def _names(folder: Path) -> list[str]:
    try:
        return os.listdir(folder)
    except (FileNotFoundError, NotADirectoryError):
        return []


def _scan_files(folder: Path) -> tuple[list, list]:
    """(entries, temps) of ``.npz`` files in ``folder``: lists of (path, stat)."""
    entries, temps = [], []
    for name in _names(folder):
        kind = entries if ENTRY_RE.fullmatch(name) else temps if TEMP_RE.fullmatch(name) else None
        if kind is None:
            continue
        p = folder / name
        try:
            st = p.stat()
        except FileNotFoundError:
            continue
        if stat.S_ISREG(st.st_mode):
            kind.append((p, st))
    return entries, temps


def _scan_stores(folder: Path) -> tuple[list, list]:
    """(stores, temporary stores) in ``folder``: lists of (path, TreeStat). A store's time is its folder's
    modification time (touched on each hit: the LRU clock); a temporary one's, its newest file's."""
    stores, temps = [], []
    for name in _names(folder):
        p = Path(folder, name)
        is_store = bool(STORE_RE.fullmatch(name))
        if not (is_store or STORE_TEMP_RE.fullmatch(name)) or not p.is_dir():
            continue
        try:
            t = tree_stat(p)
            if is_store:
                st = p.stat()
                t = TreeStat(t.st_size, st.st_mtime, st.st_mtime_ns)
        except FileNotFoundError:
            continue
        (stores if is_store else temps).append((p, t))
    return stores, temps


def scan_folder(folder: Path) -> tuple[list, list]:
    """(entries, temps) of the cache folder ``folder``: lists of (path, stat), the ``.npz`` entries and temporary
    files, then the brick stores and their temporary folders (:data:`BRICKS`: a :class:`TreeStat` each, their
    files' bytes); anything that vanishes meanwhile is skipped."""
    entries, temps = _scan_files(folder)
    stores, store_temps = _scan_stores(folder / BRICKS)
    return entries + stores, temps + store_temps


def remove_store(path) -> bool:
    """Delete a store: renamed to ``.tmp-*`` first (atomic: never seen half deleted), then removed."""
    path = Path(path)
    gone = path.parent / f".tmp-del-{uuid.uuid4().hex}.zarr"
    try:
        os.rename(path, gone)
    except FileNotFoundError:
        return False
    shutil.rmtree(gone, ignore_errors=True)
    return True


def remove_entry(path: Path) -> bool:
    """Delete what :func:`scan_folder` found: a file, or a brick store whole; False when it was gone already."""
    if path.suffix == ".zarr" and path.is_dir():
        return remove_store(path)
    try:
        path.unlink()
        return True
    except FileNotFoundError:
        return False
