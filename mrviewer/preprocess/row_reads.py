"""Bounded reads of the pyramid's big arrays, which may live on disk (issue 16, point 4).

Owns the read bound (:data:`MAX_READ_ENTRIES`) and the bounded reads; no state.

A pyramid opened from a brick store keeps its large per-block arrays -- the levels
(n_blocks, s, s, s), the binary histograms (n_blocks, 128) and the distortion statistics' CSR
entries (``pair``, ``count``, ``cell_bin``, ``cell_count``) -- as array-likes read by slicing
(``zarr.Array``: ``.shape``, ``.dtype``, ``a[i:j]`` returns numpy). For a 2048^3 volume they are
GiBs, so the level of detail and the packing read them through these helpers, at most
:data:`MAX_READ_ENTRIES` elements per read (one row more only where a single row is larger):

* :func:`row_ranges` -- consecutive row ranges of a dense array, for per-row reductions;
* :func:`csr_row_ranges` / :func:`csr_row_sums` -- row ranges of a CSR matrix whose entries are
  bounded, and the per-row sums of a weight of the entries (a segmented ``np.add.reduceat`` per
  range: each row is summed from its own entries alone, so the sums equal the whole-array ones
  bit for bit);
* :func:`take_rows` -- the rows of given ids: one fancy index of a numpy array; from a store,
  zarr's orthogonal selection (only the chunks holding the rows are read) or, for a plain
  sliceable array, one slice per window of ids whose span is bounded.

Numpy arrays go through the same ranges (slices of them are views, no copy), so the result never
depends on where the data lives.
"""
from __future__ import annotations

import numpy as np

__all__ = ["MAX_READ_ENTRIES", "read_bound", "row_entries", "row_ranges", "csr_row_ranges", "csr_row_sums",
           "read_rows", "take_rows"]

#: The most elements one read takes from a pyramid array (4 Mi: 8 MiB of int16 samples, and
#: temporaries of tens of MiB in the reductions that follow).
MAX_READ_ENTRIES = 1 << 22


def read_bound(max_entries: int | None = None) -> int:
    """``max_entries``, or :data:`MAX_READ_ENTRIES` as it is now (tests lower it), at least 1."""
    return max(1, int(MAX_READ_ENTRIES if max_entries is None else max_entries))


def row_entries(arr) -> int:
    """Elements per row (first-axis index) of ``arr``."""
    return int(np.prod(arr.shape[1:], dtype=np.int64))


def row_ranges(n_rows: int, entries_per_row: int, max_entries: int | None = None):
    """Consecutive ``(r0, r1)`` covering ``0 .. n_rows``, each of at most ``max_entries`` elements
    (at least one row)."""
    step = max(1, read_bound(max_entries) // max(1, int(entries_per_row)))
    return [(r0, min(r0 + step, int(n_rows))) for r0 in range(0, int(n_rows), step)]


def read_rows(arr, r0: int, r1: int) -> np.ndarray:
    """``arr[r0:r1]`` as numpy (a view of a numpy array)."""
    return np.asarray(arr[r0:r1])


def csr_row_ranges(indptr: np.ndarray, max_entries: int | None = None) -> list[tuple[int, int]]:
    """Consecutive row ranges ``(r0, r1)`` of a CSR matrix covering all its rows, each holding at
    most ``max_entries`` entries (a single larger row forms its own range).

    Greedy: each range ends at the last row boundary within ``indptr[r0] + max_entries``; as many
    ranges as ``nnz / max_entries`` (plus the rows that exceed it).
    """
    ip = np.asarray(indptr)
    n = ip.size - 1
    bound = read_bound(max_entries)
    out, r0 = [], 0
    while r0 < n:
        r1 = int(np.searchsorted(ip, ip[r0] + bound, side="right")) - 1
        r1 = min(max(r1, r0 + 1), n)
        out.append((r0, r1))
        r0 = r1
    return out


def csr_row_sums(indptr: np.ndarray, weights, max_entries: int | None = None) -> np.ndarray:
    """Per-row sums of the entries' weights of a CSR matrix, (n_rows,) float64; empty rows 0.

    ``weights(e0, e1)`` returns the float64 weights of entries ``e0 .. e1 - 1`` (it reads the entry
    arrays' slices). One ``np.add.reduceat`` over the non-empty rows of each range of
    :func:`csr_row_ranges`: a row's sum is computed from its own entries alone, in the same order,
    so any split into ranges gives the whole-array result bit for bit.
    """
    ip = np.asarray(indptr, dtype=np.int64)
    out = np.zeros(ip.size - 1, dtype=np.float64)
    for r0, r1 in csr_row_ranges(ip, max_entries):
        e0, e1 = int(ip[r0]), int(ip[r1])
        if e1 == e0:
            continue
        local = ip[r0:r1 + 1] - e0
        rows = np.flatnonzero(local[1:] > local[:-1])
        out[r0 + rows] = np.add.reduceat(np.asarray(weights(e0, e1), dtype=np.float64), local[rows])
    return out


def take_rows(arr, ids, max_entries: int | None = None) -> np.ndarray:
    """``arr[ids]`` (rows by first-axis index), reading at most ``max_entries`` elements per read.

    A numpy array (or memory map): one fancy index. Otherwise the ids are taken in ascending
    order, at most ``max_entries // row`` at a time: by ``get_orthogonal_selection`` where the
    array has it (zarr: only the chunks holding those rows are read), else by one slice per window
    of ids spanning at most that many rows. The rows come back in the order of ``ids``.
    """
    ids = np.asarray(ids, dtype=np.int64).ravel()
    if isinstance(arr, np.ndarray):
        return arr[ids]
    out = np.empty((ids.size,) + tuple(arr.shape[1:]), dtype=arr.dtype)
    if ids.size == 0:
        return out
    order = None
    if ids.size > 1 and np.any(ids[1:] < ids[:-1]):
        order = np.argsort(ids, kind="stable")
        ids = ids[order]
    per = max(1, read_bound(max_entries) // max(1, row_entries(arr)))
    got = np.empty_like(out) if order is not None else out
    if hasattr(arr, "get_orthogonal_selection"):
        rest = (slice(None),) * (len(arr.shape) - 1)
        for i0 in range(0, ids.size, per):
            got[i0:i0 + per] = arr.get_orthogonal_selection((ids[i0:i0 + per],) + rest)
    else:
        i0 = 0
        while i0 < ids.size:                       # windows of ids within ``per`` rows of the first
            i1 = int(np.searchsorted(ids, ids[i0] + per, side="left"))
            lo, hi = int(ids[i0]), int(ids[i1 - 1]) + 1
            got[i0:i1] = read_rows(arr, lo, hi)[ids[i0:i1] - lo]
            i0 = i1
    if order is not None:
        out[order] = got
    return out
