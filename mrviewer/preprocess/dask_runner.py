"""Dask plumbing of the out-of-core pre-processing: the volume as a Dask array, the scheduler, per-chunk runs.

Owns the Dask side (the array, the scheduler, per-chunk runs and their progress); it knows nothing of
blocks.

* :func:`as_dask`: a [z, y, x] source (numpy array, ``numpy.memmap``, ``zarr.Array``, dask array, any
  array-like) as a ``dask.array`` with chunks of a given edge (``from_zarr`` then ``rechunk`` for Zarr,
  whose own chunks may be small and unaligned; ``from_array`` otherwise).
* :func:`dask_scheduler`: the local threaded scheduler by default; an address ``tcp://HOST:PORT``, a
  ``dask.distributed.Client`` or ``$MRVIEWER_DASK_SCHEDULER`` select dask.distributed.
* :func:`run_chunks`: computes one Delayed per chunk and hands each result to a consumer as it comes,
  so results never pile up: locally a sink task per chunk stores it (as ``dask.array.store`` does);
  with distributed the client stores each result as it completes (``as_completed``). A tqdm bar on
  stderr counts the chunks (a dask callback locally, ``as_completed`` with distributed).

No scheduling of our own: dask orders and runs the tasks in both cases.
"""
from __future__ import annotations

from contextlib import contextmanager
import mmap
import os
import sys
import uuid

import numpy as np

from ..errors import InputError

#: Environment variable naming the dask.distributed scheduler ("tcp://HOST:PORT"), or "threads" / "sync".
SCHEDULER_ENV = "MRVIEWER_DASK_SCHEDULER"
#: Seconds to wait for a dask.distributed scheduler to answer before giving up.
CONNECT_TIMEOUT_S = 10


class ArraySource:
    """A numpy array or memmap for ``dask.array.from_array``, read by slicing, never copied whole.

    ``from_array`` copies anything with ``copy`` and ``__array_function__`` (a memmap would be read
    whole); this wrapper has neither. A memmap of a whole file region (not a view of another memmap,
    not copy-on-write) is reopened from that file where it is unpickled (dask.distributed workers)
    instead of being pickled with its data.
    """

    def __init__(self, array: np.ndarray):
        self.shape, self.dtype, self.ndim = tuple(array.shape), array.dtype, array.ndim
        self._array = array
        self._file = None
        if isinstance(array, np.memmap) and isinstance(array.base, mmap.mmap) and array.filename and array.mode != "c":
            order = "C" if array.flags.c_contiguous else "F" if array.flags.f_contiguous else None
            if order is not None:
                self._file = dict(filename=array.filename, dtype=array.dtype, mode="r", offset=array.offset,
                                  shape=self.shape, order=order)

    def __getitem__(self, key) -> np.ndarray:
        if self._array is None:
            self._array = np.memmap(**self._file)
        return np.asarray(self._array[key])

    def __getstate__(self):
        state = dict(self.__dict__)
        if self._file is not None:
            state["_array"] = None
        return state


def as_dask(voxels, chunk_edge: int):
    """``voxels`` [z, y, x] as a dask array with chunks of ``chunk_edge`` voxels on every axis (edge chunks shorter)."""
    import dask.array as da
    import zarr
    name = f"mrviewer-source-{uuid.uuid4().hex}"     # no tokenize: it would hash a numpy source whole
    if isinstance(voxels, da.Array):
        x = voxels
    elif isinstance(voxels, zarr.Array):
        x = da.from_zarr(voxels, name=name)
    elif isinstance(voxels, np.ndarray):
        return da.from_array(ArraySource(voxels), chunks=chunk_edge, name=name, asarray=True,
                             meta=np.empty((0, 0, 0), voxels.dtype))
    else:
        x = da.from_array(voxels, chunks=chunk_edge, name=name)
    return x.rechunk(chunk_edge)


@contextmanager
def dask_scheduler(scheduler=None):
    """Yield ``(client, local)``: a dask.distributed Client (else None) or the name of the local scheduler.

    ``scheduler``: None (``$MRVIEWER_DASK_SCHEDULER``, else the threaded scheduler), "threads", "sync",
    an address such as "tcp://HOST:PORT" (a Client is connected and closed afterwards) or a Client.
    """
    if scheduler is None:
        scheduler = os.environ.get(SCHEDULER_ENV, "").strip() or "threads"
    if isinstance(scheduler, str):
        s = scheduler.strip()
        if s.lower() in ("threads", "threading"):
            yield None, "threads"
        elif s.lower() in ("sync", "synchronous", "single-threaded"):
            yield None, "sync"
        elif "://" in s:
            try:
                from distributed import Client
            except ImportError:
                raise InputError(f"Dask scheduler {s}: dask.distributed is not installed; "
                                 "pip install 'mrviewer[cluster]' (or distributed)") from None
            try:
                client = Client(s, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
            except (OSError, TimeoutError, ValueError) as exc:
                raise InputError(f"Dask scheduler {s}: cannot connect ({exc}); start one with `dask scheduler` "
                                 f"or fix --scheduler / ${SCHEDULER_ENV}") from None
            try:
                yield client, None
            finally:
                client.close()
        else:
            raise InputError(f"Dask scheduler {s!r}: use 'threads', 'sync' or a dask.distributed address "
                             f"such as tcp://HOST:8786 (--scheduler / ${SCHEDULER_ENV})")
        return
    from distributed import Client
    if not isinstance(scheduler, Client):
        raise InputError(f"Dask scheduler {scheduler!r}: give an address tcp://HOST:PORT or a dask.distributed Client")
    yield scheduler, None


def chunk_tasks(fn, regions: list, *args) -> list:
    """One Delayed ``fn(region, *args_i)`` per chunk; each of ``args`` is a list (one item per chunk) or a constant.

    dask.order breaks ties between independent tasks by key, running the greatest first (measured,
    dask 2026.11: chunks named 0..n-1 ran n-1 first, threaded and sync alike), so the keys count down
    from the first chunk: the chunks run in their C order, which keeps what waits in
    :class:`~mrviewer.preprocess.chunked.ChunkCollector` short. Another order (a rechunked source's
    shared chunks lead dask.order) only delays the collector's appends, never changes results.
    """
    import dask
    token, n = uuid.uuid4().hex, len(regions)
    per = [a if isinstance(a, list) else [a] * n for a in args]
    return [dask.delayed(fn, pure=False)(r, *(a[i] for a in per),
                                         dask_key_name=f"mrviewer-{fn.__name__}-{token}-{n - 1 - i:09d}")
            for i, r in enumerate(regions)]


def run_chunks(tasks: list, consume, client, local: str | None, desc: str, progress: bool = True) -> None:
    """Compute the dask ``tasks`` (Delayed), calling ``consume(result)`` once per task as each finishes.

    Locally ``consume`` runs in a sink task per chunk, in the worker threads (it must be thread-safe),
    so a result is dropped once stored; with a Client it runs here, per ``as_completed`` future.
    """
    import dask
    from tqdm import tqdm
    with tqdm(total=len(tasks), desc=desc, unit="chunk", file=sys.stderr, disable=None if progress else True,
              leave=False) as bar:
        if client is not None:
            from distributed import as_completed
            for future in as_completed(client.compute(tasks)):
                consume(future.result())
                bar.update(1)
                del future                              # the cluster drops the result
            return
        from dask.callbacks import Callback
        token = uuid.uuid4().hex
        n = len(tasks)
        keys = {f"mrviewer-store-{token}-{i:09d}" for i in range(n)}
        sinks = [dask.delayed(consume, pure=False)(t, dask_key_name=f"mrviewer-store-{token}-{n - 1 - i:09d}")
                 for i, t in enumerate(tasks)]

        def done(key, result, dsk, state, worker_id):   # the local scheduler's loop, in this thread
            if key in keys:
                bar.update(1)

        with Callback(posttask=done):
            dask.compute(*sinks, scheduler=local)
