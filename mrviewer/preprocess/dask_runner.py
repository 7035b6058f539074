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
  stderr counts the chunks (a dask callback locally, ``as_completed`` with distributed). A cluster run
  never hangs and never ends in distributed's traceback: no workers for :data:`NO_WORKERS_TIMEOUT_S`, a
  lost scheduler, dead workers (``KilledWorker``) or a failing read on a worker are an
  :class:`~mrviewer.errors.InputError` naming the scheduler (the CLI's one line, exit status 2).

* :func:`run_boxes`: the default local case without Dask's graph, for a source that slices (numpy, memmap,
  Zarr): each chunk's box read and computed on a thread pool of Dask's ``num_workers`` (default: the CPUs), a
  few chunks ahead, the results consumed here in chunk order. Dask's threaded scheduler costs about 1.4 ms a
  chunk in its graph (from_zarr, rechunk, a Delayed and a sink per chunk, the culling): 0.7 s of the 3 s
  build of a 512^3 store on 2 cores, 40 s at 2048^3.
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
#: Seconds a refused connection to a dask.distributed scheduler is retried (one still starting).
REFUSED_RETRY_S = 1.0
#: Seconds a dask.distributed run waits for a worker (none joined yet, or all died and no nanny restarts
#: one) before it gives up.
NO_WORKERS_TIMEOUT_S = 10.0
#: Seconds without a result before the cluster's workers are counted (one scheduler call).
HEALTH_CHECK_S = 1.0
#: Seconds between looks at the completed futures while none is ready.
POLL_S = 0.02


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
                _refused(s)
                client = Client(s, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
            except (OSError, TimeoutError, ValueError) as exc:
                raise InputError(f"Dask scheduler {s}: cannot connect ({' '.join(str(exc).split())}); start one "
                                 f"with `dask scheduler` or fix --scheduler / ${SCHEDULER_ENV}") from None
            try:
                yield client, None
            finally:
                _close(client)
        else:
            raise InputError(f"Dask scheduler {s!r}: use 'threads', 'sync' or a dask.distributed address "
                             f"such as tcp://HOST:8786 (--scheduler / ${SCHEDULER_ENV})")
        return
    from distributed import Client
    if not isinstance(scheduler, Client):
        raise InputError(f"Dask scheduler {scheduler!r}: give an address tcp://HOST:PORT or a dask.distributed Client")
    yield scheduler, None


def _refused(address: str) -> None:
    """Raise OSError at once when nothing listens at a ``tcp://`` address (refused, or an unknown host).

    ``distributed`` retries a refused connection until its timeout (:data:`CONNECT_TIMEOUT_S`), for a
    scheduler that is still starting; a wrong port or host then cost the whole timeout. They are retried
    here for :data:`REFUSED_RETRY_S` only. Other failures (no route, a host that does not answer) are
    left to ``Client``. A scheduler logs this probe as a connection "closed before handshake" (INFO).
    """
    import socket
    import time
    from distributed.comm import parse_address, parse_host_port
    scheme, loc = parse_address(address)
    if scheme != "tcp":
        return
    host, port = parse_host_port(loc, 8786)
    deadline = time.monotonic() + REFUSED_RETRY_S
    while True:
        try:
            socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S).close()
            return
        except (ConnectionRefusedError, socket.gaierror) as exc:
            if time.monotonic() >= deadline:
                raise OSError(f"nothing listens at {host}:{port}, connection refused"
                              if isinstance(exc, ConnectionRefusedError) else
                              f"unknown host {host}: {exc.strerror or exc}") from None
            time.sleep(0.1)
        except OSError:
            return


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


#: Chunks computed ahead of the one consumed, per worker thread (they and their results are what is held).
AHEAD_PER_WORKER = 2


def chunk_boxes(shape, edge) -> list[tuple[slice, slice, slice]]:
    """The chunks of edge ``edge`` (one int, or (z, y, x)) of a [z, y, x] ``shape`` (edge chunks shorter), in C order
    of the chunk grid."""
    import itertools
    edges = (int(edge),) * 3 if np.ndim(edge) == 0 else tuple(int(e) for e in edge)
    axes = [[slice(a, min(a + e, int(n))) for a in range(0, int(n), e)] for n, e in zip(shape, edges)]
    return list(itertools.product(*axes))


def run_boxes(voxels, boxes: list, fn, args: list, consume, desc: str, progress: bool = True) -> None:
    """``consume(fn(voxels[box], args[i]))`` for every box, computed on a thread pool (Dask's ``num_workers``,
    default the CPUs), at most :data:`AHEAD_PER_WORKER` boxes a worker ahead, consumed here in box order. Each box
    is one read and one task (:func:`~mrviewer.preprocess.chunked.build_pyramid_chunked` makes its boxes rows of
    chunks: a zarr read has a fixed cost of about a millisecond)."""
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor
    import dask
    from tqdm import tqdm
    workers = int(dask.config.get("num_workers", None) or os.cpu_count() or 1)

    def task(i):
        return fn(np.asarray(voxels[boxes[i]]), args[i])

    with tqdm(total=len(boxes), desc=desc, unit="box", file=sys.stderr, disable=None if progress else True,
              leave=False) as bar, ThreadPoolExecutor(workers, thread_name_prefix="mrviewer-chunk") as pool:
        pending, nxt = deque(), 0
        try:
            while pending or nxt < len(boxes):
                while nxt < len(boxes) and len(pending) < workers * AHEAD_PER_WORKER:
                    pending.append(pool.submit(task, nxt))
                    nxt += 1
                consume(pending.popleft().result())
                bar.update(1)
        finally:
            for f in pending:
                f.cancel()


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
            _run_distributed(tasks, consume, client, bar)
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


def _run_distributed(tasks: list, consume, client, bar) -> None:
    """``run_chunks`` through a dask.distributed Client: ``consume`` here, per future, as each completes.

    ``as_completed`` is given the Client's event loop: without ``loop`` it asks ``default_client()``,
    and the Client that :func:`dask_scheduler` connects is not the default (``set_as_default=False``),
    so it raised ``ValueError: No clients found`` (issue 23 point 6; a test's ``Client(cluster)`` is the
    default, which hid it). The wait is bounded: a cluster without workers for :data:`NO_WORKERS_TIMEOUT_S`,
    a lost scheduler, a task whose workers died (``KilledWorker``) or a failing read on a worker end in
    an :class:`InputError` naming the scheduler.
    """
    import time
    from distributed import as_completed
    address = _address(client)
    pending = as_completed(client.compute(tasks), loop=client.loop)
    last = time.monotonic()                             # the last result, or the last check of the workers
    workers_seen = last                                 # the last time the cluster had a worker
    while not pending.is_empty():
        batch = pending.next_batch(block=False)
        if not batch:
            now = time.monotonic()
            if now - last >= HEALTH_CHECK_S:
                last = now
                if _n_workers(client, address):
                    workers_seen = now
                elif now - workers_seen >= NO_WORKERS_TIMEOUT_S:
                    raise InputError(f"Dask scheduler {address}: no workers for {NO_WORKERS_TIMEOUT_S:g} s, "
                                     f"{pending.count()} of {len(tasks)} chunks left; start workers with "
                                     f"`dask worker {address}` or fix --scheduler / ${SCHEDULER_ENV}")
            time.sleep(POLL_S)
            continue
        for future in batch:
            consume(_result(future, address))
            bar.update(1)
        del batch, future                               # the cluster drops the results
        last = workers_seen = time.monotonic()


def _close(client) -> None:
    """Close a Client we connected, quietly and within :data:`CONNECT_TIMEOUT_S`.

    After the scheduler went away the Client is still trying to reconnect; closing cancels that, which
    distributed logs as a traceback on stderr: that log is muted, the user's one line says it all.
    """
    import logging
    log = logging.getLogger("distributed.client")
    level = log.level
    if client.status != "running":
        log.setLevel(logging.CRITICAL)
    try:
        client.close(timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError):
        pass                                            # the results are in (or an InputError is on its way)
    finally:
        log.setLevel(level)


def _address(client) -> str:
    return str(getattr(client.scheduler, "address", None) or client)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if len(text) > 300:
        text = text[:297] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _n_workers(client, address: str) -> int:
    """How many workers the scheduler has; an InputError when the Client lost it."""
    if client.status != "running":
        raise InputError(f"Dask scheduler {address}: lost the connection (client {client.status}); "
                         "check that the scheduler still runs, then run again")
    try:
        return len(client.nthreads(callback_timeout=CONNECT_TIMEOUT_S))
    except (OSError, TimeoutError) as exc:
        raise InputError(f"Dask scheduler {address}: no answer ({_one_line(exc)}); "
                         "check that the scheduler still runs, then run again") from None


def _result(future, address: str):
    """``future.result()``, with dask.distributed's failures as one-line InputErrors naming the scheduler."""
    from concurrent.futures import CancelledError
    from distributed import KilledWorker
    try:
        return future.result()
    except KilledWorker as exc:
        raise InputError(f"Dask scheduler {address}: the workers died running a chunk ({_one_line(exc)}); "
                         "see the workers' logs (memory limit?) and run again") from None
    except CancelledError as exc:
        why = getattr(exc, "reason", None) or type(exc).__name__
        raise InputError(f"Dask scheduler {address}: the run was cancelled ({why}); "
                         "check that the scheduler still runs, then run again") from None
    except (OSError, TimeoutError) as exc:
        raise InputError(f"Dask scheduler {address}: a chunk failed on a worker ({_one_line(exc)}); the "
                         "workers must reach the scheduler and read the volume at the same path") from None
