"""A real dask.distributed cluster from the command line (issue 23 point 6).

``dask scheduler`` and ``dask worker --nworkers 2`` run as child processes on 127.0.0.1, started and
ended by the fixtures here (each in its own session, ended whole in the teardown, also when a test or
the start fails). Through them ``mrviewer preprocess --scheduler tcp://...`` (a child process) and
``build_pyramid_chunked(..., scheduler="tcp://...")`` give exactly what the threaded scheduler gives; a
worker killed mid-run, or nothing listening at the address, is one line on stderr and exit status 2.

The in-process ``LocalCluster`` of tests/test_chunked.py missed ``ValueError: No clients found``: its
``Client(cluster)`` is the default client, which ``distributed.as_completed`` fell back on; the Client
that ``--scheduler`` connects is not.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("distributed")

from mrviewer.cli import main  # noqa: E402
from mrviewer.errors import InputError  # noqa: E402
from mrviewer.preprocess import dask_runner  # noqa: E402
from mrviewer.preprocess.chunked import build_pyramid_chunked  # noqa: E402
from mrviewer.reading import read_volume  # noqa: E402
from tests.test_chunked import assert_identical, reference  # noqa: E402

#: Seconds for the scheduler to write its address, and for the workers to join it.
START_S = 60
#: Seconds a ``mrviewer`` child may take before the test calls it a hang.
RUN_S = 60
#: No dashboard, and the HTTP server (health, metrics: it starts without the dashboard too) on the
#: loopback, on a free port, not on 0.0.0.0:8787.
LOOPBACK_HTTP = ["--no-dashboard", "--dashboard-address", "127.0.0.1:0"]


def child_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "MRVIEWER_DASK_SCHEDULER"}
    env.update(PYTHONUNBUFFERED="1", **extra)
    return env


def spawn(args: list[str], log: Path) -> subprocess.Popen:
    """``python -m dask ARGS`` in its own session (a worker's nanny and worker processes share it)."""
    with open(log, "wb") as out:
        return subprocess.Popen([sys.executable, "-m", "dask", *args], stdin=subprocess.DEVNULL, stdout=out,
                                stderr=subprocess.STDOUT, env=child_env(), start_new_session=True)


def end(proc: subprocess.Popen, sig=signal.SIGTERM) -> None:
    """End the session that ``proc`` leads: ``sig``, then SIGKILL after 10 s."""
    for s in (sig, signal.SIGKILL):
        try:
            os.killpg(proc.pid, s)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            continue
        try:                                    # the leader is gone: are the others of its session too?
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.5)


def log_tail(log: Path) -> str:
    return log.read_text(errors="replace")[-3000:] if log.exists() else "(no log)"


def wait_for(cond, what: str, proc: subprocess.Popen, log: Path, timeout: float = START_S):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        if proc.poll() is not None:
            pytest.fail(f"{what}: the process ended (status {proc.returncode}):\n{log_tail(log)}")
        time.sleep(0.1)
    pytest.fail(f"{what}: not within {timeout} s:\n{log_tail(log)}")


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory):
    """The address of a ``dask scheduler`` on 127.0.0.1, on a port of its choosing."""
    d = tmp_path_factory.mktemp("scheduler")
    info, log = d / "scheduler.json", d / "scheduler.log"
    proc = spawn(["scheduler", "--host", "127.0.0.1", "--port", "0", *LOOPBACK_HTTP, "--scheduler-file", str(info)],
                 log)
    try:
        def address():
            try:
                return json.loads(info.read_text())["address"]
            except (OSError, ValueError, KeyError):
                return None
        yield wait_for(address, "dask scheduler", proc, log)
    finally:
        end(proc)


@pytest.fixture(scope="module")
def watcher(scheduler):
    """A Client of the test's own, to see the workers and tasks (not the default client)."""
    from distributed import Client
    with Client(scheduler, timeout=START_S, set_as_default=False) as client:
        yield client


@pytest.fixture
def workers(scheduler, watcher, tmp_path):
    """``dask worker --nworkers 2`` (one thread each) joined to ``scheduler``: the process leading them."""
    log = tmp_path / "worker.log"
    proc = spawn(["worker", scheduler, "--nworkers", "2", "--nthreads", "1", "--host", "127.0.0.1",
                  *LOOPBACK_HTTP, "--local-directory", str(tmp_path / "dask-worker")], log)
    try:
        wait_for(lambda: len(watcher.nthreads()) == 2, "dask worker --nworkers 2", proc, log)
        yield proc
    finally:
        end(proc)
        deadline = time.monotonic() + 10
        while watcher.nthreads() and time.monotonic() < deadline:   # the next test starts from none
            time.sleep(0.1)


@pytest.fixture(scope="module")
def sample_zarr(tmp_path_factory) -> Path:
    """The embedded sample (198 x 230 x 80 CT) as OME-Zarr from ``mrviewer convert``."""
    out = tmp_path_factory.mktemp("sample") / "sample.ome.zarr"
    assert main(["convert", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def phantom_zarr(tmp_path_factory) -> Path:
    """A 192^3 CT phantom as OME-Zarr: 27 chunks, a few seconds on two workers."""
    from benchmarks.phantom import phantom_ct
    d = tmp_path_factory.mktemp("phantom")
    np.save(d / "p.npy", phantom_ct(192))
    assert main(["convert", str(d / "p.npy"), str(d / "p.ome.zarr"), "--spacing", "1,1,1"]) == 0
    return d / "p.ome.zarr"


def mrviewer(*args, **env) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "mrviewer", *args], stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env(**env))


def errors(stderr: str) -> list[str]:
    """stderr without the reader's notes (``mrviewer: note: written by mrviewer from ...``)."""
    return [line for line in stderr.splitlines() if not line.startswith("mrviewer: note:")]


def without_timings(stdout: str) -> list[str]:
    lines = stdout.splitlines()
    i = next(i for i, line in enumerate(lines) if line.startswith("pre-processing times"))
    return lines[:i] + lines[i + 2:]                 # the header and the seconds


def cache_entry(folder: Path) -> dict:
    (entry,) = folder.glob("*.npz")
    with np.load(entry, allow_pickle=False) as z:
        return {name: z[name] for name in z.files}


@pytest.mark.slow
def test_preprocess_through_a_scheduler_equals_the_local_run(scheduler, workers, sample_zarr, tmp_path,
                                                             monkeypatch, capsys):
    """``mrviewer preprocess --scheduler tcp://...`` (a child process; the cache entry it writes) and
    ``build_pyramid_chunked(scheduler="tcp://...")`` here: bit-identical to the threaded scheduler."""
    run = mrviewer("preprocess", str(sample_zarr), "--budget", "32", "--scheduler", scheduler,
                   MRVIEWER_CACHE=str(tmp_path / "cluster"))
    volume = read_volume(str(sample_zarr))
    assert not volume.in_memory                             # the chunked (Dask) path
    kw = dict(modality=volume.modality, value_range=volume.value_range, progress=False)
    local = build_pyramid_chunked(volume.voxels, scheduler="threads", **kw)
    assert_identical(local, reference(read_volume(str(sample_zarr))))
    assert_identical(build_pyramid_chunked(volume.voxels, scheduler=scheduler, **kw), local)

    monkeypatch.setenv("MRVIEWER_CACHE", str(tmp_path / "local"))
    monkeypatch.delenv("MRVIEWER_DASK_SCHEDULER", raising=False)
    capsys.readouterr()
    assert main(["preprocess", str(sample_zarr), "--budget", "32", "--scheduler", "threads"]) == 0
    expected = capsys.readouterr().out
    out, err = run.communicate(timeout=RUN_S)
    assert run.returncode == 0 and errors(err) == [], err
    assert (without_timings(out.replace(str(tmp_path / "cluster"), "CACHE"))
            == without_timings(expected.replace(str(tmp_path / "local"), "CACHE")))
    a, b = cache_entry(tmp_path / "cluster"), cache_entry(tmp_path / "local")
    assert a.keys() == b.keys() and "level1" in a and "dist_pair" in a
    for name in a:
        assert a[name].dtype == b[name].dtype and np.array_equal(a[name], b[name]), name


@pytest.mark.slow
def test_a_worker_killed_mid_run_is_one_line_not_a_hang(scheduler, workers, watcher, phantom_zarr):
    """Both workers killed (SIGKILL, nannies too) while their tasks run: exit status 2, one line
    naming the scheduler, after the no-worker wait (dask_runner.NO_WORKERS_TIMEOUT_S, 10 s)."""
    t0 = time.monotonic()
    run = mrviewer("preprocess", str(phantom_zarr), "--no-cache", "--scheduler", scheduler)
    try:
        deadline = time.monotonic() + RUN_S
        while not any(watcher.processing().values()):
            assert run.poll() is None, run.communicate()
            assert time.monotonic() < deadline, "no task ran"
            time.sleep(0.05)
        os.killpg(workers.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        out, err = run.communicate(timeout=RUN_S)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    took = time.monotonic() - t_kill
    assert run.returncode == 2, (out, err)
    assert "Traceback" not in err and "Exception ignored" not in err, err
    (line,) = errors(err)
    assert line.startswith(f"mrviewer: error: Dask scheduler {scheduler}: no workers for 10 s"), line
    assert f"dask worker {scheduler}" in line
    assert took < 30, f"{took:.1f} s after the kill ({time.monotonic() - t0:.1f} s in all)"


@pytest.mark.slow
def test_nothing_listening_is_one_line_at_once(sample_zarr, tmp_path):
    """``--scheduler tcp://127.0.0.1:PORT`` with no scheduler there: one line, status 2, in seconds, and
    no ``Exception ignored in Client.__del__`` at exit (issue 16)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]                           # free once closed
    t0 = time.monotonic()
    run = mrviewer("preprocess", str(sample_zarr), "--no-cache", "--scheduler", f"tcp://127.0.0.1:{port}")
    out, err = run.communicate(timeout=RUN_S)
    took = time.monotonic() - t0
    assert run.returncode == 2, (out, err)
    assert err.splitlines() == [f"mrviewer: error: Dask scheduler tcp://127.0.0.1:{port}: cannot connect "
                                f"(nothing listens at 127.0.0.1:{port}, connection refused); start one with "
                                "`dask scheduler` or fix --scheduler / $MRVIEWER_DASK_SCHEDULER"], err
    assert took < 8, f"{took:.1f} s"


@pytest.mark.parametrize("exc, says", [
    ("killed", "the workers died running a chunk (KilledWorker: Attempted to run task"),
    ("cancelled", "the run was cancelled (scheduler-connection-lost); check that the scheduler still runs"),
    (FileNotFoundError(2, "No such file or directory", "/data/x.zarr"),
     "a chunk failed on a worker (FileNotFoundError: [Errno 2] No such file or directory: '/data/x.zarr'); "
     "the workers must reach the scheduler and read the volume at the same path"),
], ids=["KilledWorker", "cancelled", "FileNotFoundError"])
def test_distributed_failures_are_one_line_naming_the_scheduler(exc, says):
    """What a future raises from the cluster, as the one-line InputError of ``run_chunks``."""
    from distributed import KilledWorker
    from distributed.client import FutureCancelledError
    if exc == "killed":
        from types import SimpleNamespace              # a WorkerState's address is all its message reads
        exc = KilledWorker("mrviewer-process_chunk-0", SimpleNamespace(address="tcp://127.0.0.1:5"), 3)
    elif exc == "cancelled":
        exc = FutureCancelledError("mrviewer-process_chunk-0", reason="scheduler-connection-lost",
                                   msg="Client lost the connection to the scheduler.")

    class Future:
        def result(self):
            raise exc

    with pytest.raises(InputError) as err:
        dask_runner._result(Future(), "tcp://127.0.0.1:8786")
    text = str(err.value)
    assert text.startswith("Dask scheduler tcp://127.0.0.1:8786: " + says) and "\n" not in text, text
    assert len(text) < 500
