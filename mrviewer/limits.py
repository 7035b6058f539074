"""Checks that keep a bad header from costing memory: sizes against the file and against the
memory this process may still use, regular files only, and bounded decompression.

Owns the memory and size checks every reader runs, the bounded decompression (:class:`CappedReader`,
:func:`inflate_exact`) and :data:`SPACING_RANGE_MM`; a leaf below the readers and the CLI (it imports only
:mod:`mrviewer.errors`).

Every reader runs these *before* it allocates what a header declares: a 132-byte ``.nii.gz``
that declares 1024^3 voxels, a ``CompressedDataSize`` of 100 GB or ``/dev/zero`` named
``.nrrd`` must end as one :class:`~mrviewer.errors.InputError` line, never as a
``MemoryError`` after gigabytes were touched.

Also the value limits that the readers and the command line share (:data:`SPACING_RANGE_MM`).
"""
from __future__ import annotations

import io
import os
import stat
import zlib
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["available_memory", "check_memory", "check_regular_file", "check_fits_file",
           "inflate_into", "inflate_exact", "read_into", "fmt_bytes", "empty_bytes", "CappedReader",
           "SPACING_RANGE_MM"]

#: Voxel spacings outside this range (mm) are refused (by the readers and by ``--spacing``): 1 nm .. 10 m
#: covers electron microscopy to whole-body CT; beyond it the physical box overflows or the numbers are a typo.
SPACING_RANGE_MM = (1e-6, 1e4)

#: Compressed bytes read per step of a bounded decompression.
CHUNK = 1 << 20
#: Largest piece one decompression step may produce (keeps a zip bomb's steps small).
MAX_PIECE = 1 << 26

_FILE_KINDS = ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
               (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"),
               (stat.S_ISDIR, "a directory"))


def fmt_bytes(n: float) -> str:
    """``1536`` -> ``'1.5 KiB'``."""
    n = float(n)
    for unit in ("bytes", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{int(n)} bytes" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} PiB"  # pragma: no cover


def _proc_kib(path: str, key: str) -> int | None:
    """Value in bytes of a ``Key:  1234 kB`` line of a /proc file, or None."""
    try:
        with open(path, "rb") as fh:
            for line in fh:
                if line.startswith(key.encode() + b":"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _free_physical() -> int | None:
    """MemAvailable (Linux), else free pages from sysconf, else None."""
    avail = _proc_kib("/proc/meminfo", "MemAvailable")
    if avail is not None:
        return avail
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def _cgroup_headroom() -> int | None:
    """memory.max - memory.current of this process's cgroup (v2), or None."""
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit == "max":
            return None
        return int(limit) - int(Path("/sys/fs/cgroup/memory.current").read_text().strip())
    except (OSError, ValueError):
        return None


def _rlimit_headroom() -> int | None:
    """RLIMIT_AS / RLIMIT_DATA soft limit minus the address space already mapped, or None."""
    try:
        import resource
    except ImportError:  # not POSIX
        return None
    used = _proc_kib("/proc/self/status", "VmSize")
    out = None
    for name in ("RLIMIT_AS", "RLIMIT_DATA"):
        lim = getattr(resource, name, None)
        if lim is None:
            continue
        soft = resource.getrlimit(lim)[0]
        if soft == resource.RLIM_INFINITY or soft < 0:
            continue
        head = soft - (used or 0)
        out = head if out is None else min(out, head)
    return out


def available_memory() -> dict[str, int]:
    """Bytes this process may still allocate, per source: ``{"free memory": .., "address-space
    limit": .., "cgroup limit": ..}`` (only the sources that say something; empty when none does)."""
    found = {"free memory": _free_physical(), "address-space limit": _rlimit_headroom(),
             "cgroup limit": _cgroup_headroom()}
    return {k: max(int(v), 0) for k, v in found.items() if v is not None}


def check_memory(src: str, nbytes: int, what: str, *, copies: float = 2.0, fix: str = "") -> None:
    """Refuse to read ``nbytes`` (times ``copies`` working copies) when it cannot fit.

    ``what`` names the header fields that declare the size, e.g. ``"dim 1024 x 1024 x 1024
    of int16"``; the message says which limit it exceeds.
    """
    need = int(nbytes * copies)
    avail = available_memory()
    if not avail:
        return
    source, have = min(avail.items(), key=lambda kv: kv[1])
    if need <= have:
        return
    hint = fix or "a wrong size in the header, or a volume too big for this machine"
    raise InputError(f"{src}: {what} declares {fmt_bytes(nbytes)} of voxel data; reading it needs about "
                     f"{fmt_bytes(need)}, more than the {fmt_bytes(have)} available ({source}): {hint}")


def check_regular_file(path, what: str = "") -> None:
    """Refuse a character device (``/dev/zero``), FIFO, socket... before anything reads it."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise InputError(f"{path}: no such file{' (' + what + ')' if what else ''}")
    if stat.S_ISREG(mode):
        return
    kind = next((txt for test, txt in _FILE_KINDS if test(mode)), "not a regular file")
    role = f" ({what})" if what else ""
    raise InputError(f"{path}{role}: {kind}, not a regular file; mrviewer reads volume files and DICOM folders")


def check_fits_file(src: str, need: int, have: int, what: str) -> None:
    """Uncompressed data: the ``need`` bytes that ``what`` declares must be in the file (``have``)."""
    if have < need:
        raise InputError(f"{src}: truncated or wrong header: {what} declares {need:,} bytes of data, "
                         f"the file holds {max(have, 0):,}")


class CappedReader(io.BufferedReader):
    """A binary file whose ``read(n)`` never asks for more than what is left of the file.

    Python allocates ``n`` bytes before reading; a corrupt length field (a DICOM element of
    4 GiB in a file of 1 KiB, a .npy header length of 4 GiB) would cost that much memory
    with a plain file object. Give this to a library reader (pydicom, numpy) instead.
    """

    def __init__(self, path) -> None:
        super().__init__(io.FileIO(os.fspath(path), "rb"))
        self._size = os.fstat(self.fileno()).st_size

    def read(self, n: int | None = -1) -> bytes:
        if n is not None and n > 0:
            n = min(n, max(self._size - self.tell(), 0))
            if n == 0:
                return b""
        return super().read(n)


def empty_bytes(nbytes: int) -> np.ndarray:
    """An uninitialised byte buffer: its pages are only touched as data arrives."""
    return np.empty(int(nbytes), dtype=np.uint8)


def inflate_exact(fh, src: str, nbytes: int, what: str, *, skip: int = 0,
                  max_in: int | None = None) -> tuple[np.ndarray, bool]:
    """Exactly ``nbytes`` decompressed from ``fh`` (:func:`inflate_into`) into a new buffer, and
    whether the stream holds more; a corrupt or short stream is an InputError naming ``src``
    and ``what`` (the header fields that declared the size)."""
    buf = empty_bytes(nbytes)
    try:
        filled, more = inflate_into(fh, buf, skip=skip, max_in=max_in)
    except zlib.error as e:
        raise InputError(f"{src}: corrupt compressed voxel data (zlib: {e}); the file is damaged") from None
    if filled < nbytes:
        raise InputError(f"{src}: truncated: the compressed data holds {filled:,} bytes of voxels, "
                         f"{what} declares {nbytes:,}")
    return buf, more


def inflate_into(fh, out, *, skip: int = 0, max_in: int | None = None) -> tuple[int, bool]:
    """Decompress a zlib or gzip stream (several gzip members too) from ``fh`` into ``out``.

    Never produces more than ``skip + len(out)`` bytes, whatever the stream holds: the first
    ``skip`` bytes are dropped, the rest fills ``out``. Reads at most ``max_in`` compressed
    bytes. Returns ``(bytes filled, whether the stream holds more than fits)``. Raises
    ``zlib.error`` on corrupt data.
    """
    view = memoryview(out).cast("B")
    n, filled = len(view), 0
    d = zlib.decompressobj(32 + zlib.MAX_WBITS)
    left = max_in
    pending = b""
    while filled < n:
        if d.eof:  # end of a member: another gzip member may follow
            rest = d.unused_data
            if not rest:
                rest, left = _next_chunk(fh, left)
            if rest[:2] != b"\x1f\x8b":
                return filled, False  # the stream ended; trailing bytes are not data
            d, pending = zlib.decompressobj(32 + zlib.MAX_WBITS), rest
        if not pending:
            pending, left = _next_chunk(fh, left)
            if not pending:
                return filled, False  # input ended: truncated
        want = min(skip if skip else n - filled, MAX_PIECE)
        piece = d.decompress(pending, want)
        pending = d.unconsumed_tail  # after the end of a member the rest is in d.unused_data
        if skip:
            skip -= len(piece)
        else:
            view[filled:filled + len(piece)] = piece
            filled += len(piece)
    return filled, _has_more(d, pending, fh, left)


def _next_chunk(fh, left: int | None) -> tuple[bytes, int | None]:
    k = CHUNK if left is None else min(CHUNK, left)
    if k <= 0:
        return b"", left
    data = fh.read(k)
    return data, (None if left is None else left - len(data))


def _has_more(d, pending: bytes, fh, left: int | None) -> bool:
    """After ``out`` is full: would the stream produce one more byte?"""
    while not d.eof:
        if not pending:
            pending, left = _next_chunk(fh, left)
            if not pending:
                return False
        if d.decompress(pending, 1):
            return True
        pending = d.unconsumed_tail
    return False


def read_into(stream, out) -> tuple[int, bool]:
    """``readinto`` from a (decompressing) stream until ``out`` is full or the stream ends.

    Returns ``(bytes filled, whether the stream holds more)``; never reads more than
    ``len(out) + 1`` bytes.
    """
    view = memoryview(out).cast("B")
    filled = 0
    while filled < len(view):
        k = stream.readinto(view[filled:filled + MAX_PIECE])
        if not k:
            return filled, False
        filled += k
    return filled, bool(stream.read(1))
