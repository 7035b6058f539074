"""Running inputs in child processes: the worker (a subprocess: ``fuzz_readers.py --worker``)
and the parent's handle on one worker.

A worker sets RLIMIT_AS, imports mrviewer once and calls ``mrviewer.cli.main(["info", path])``
for each input with fd 1 and fd 2 redirected (so C-level output from VTK and friends is
captured); one JSON line per request and per answer on its stdin / stdout.  The parent
(:mod:`.run`) enforces the per-input timeout, restarts a worker that died or timed out, and
watches each worker's peak RSS.
"""
from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
#: What a worker process runs (with ``--worker``): the command-line entry beside this package.
ENTRY = Path(__file__).resolve().parents[1] / "fuzz_readers.py"


def _warm_up() -> None:
    """One small conversion to OME-Zarr (Dask's and Zarr's thread pools, the codecs), left in no file."""
    import shutil
    import tempfile
    import numpy as np
    from mrviewer.convert import convert
    from mrviewer.volume import Volume
    tmp = tempfile.mkdtemp(prefix="warm-up-", dir=".")
    try:
        v = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6)
        convert(Volume(v, (1.0, 1.0, 1.0), np.eye(4), "CT", "HU", "warm-up"), Path(tmp) / "w.zarr", chunk=16,
                progress=False)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def worker_main(as_limit_mb: int) -> int:
    import resource
    lim = as_limit_mb << 20
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        lim = min(lim, hard)
    resource.setrlimit(resource.RLIMIT_AS, (lim, hard))
    try:
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    except (ValueError, OSError):
        pass
    # protocol on private fds; fd 0 = /dev/null, fd 1 -> /dev/null (describe() output)
    proto_in = os.fdopen(os.dup(0), "r", encoding="utf-8")
    proto_out = os.fdopen(os.dup(1), "w", encoding="utf-8")
    null = os.open(os.devnull, os.O_RDWR)
    os.dup2(null, 0)
    os.dup2(null, 1)
    import traceback
    import warnings
    import mrviewer.cli
    import mrviewer.reading  # noqa: F401
    for mod in ("nibabel", "pydicom", "nrrd", "pyvista", "vtkmodules.vtkIOXML", "tqdm"):
        try:
            __import__(mod)
        except Exception:
            pass
    saved_filters = list(warnings.filters)
    err_path = os.path.abspath(f"stderr-{os.getpid()}")  # cwd: the run's work folder
    saved2 = os.dup(2)

    def rss_kb():
        """Peak RSS of this process since its exec (VmHWM). Not ``ru_maxrss``: Linux carries that
        over from the parent at fork, so under a large parent (pytest after many tests) it hid
        the worker's own growth."""
        try:
            with open("/proc/self/status") as fh:
                for line in fh:
                    if line.startswith("VmHWM:"):
                        return int(line.split()[1])
        except (OSError, ValueError, IndexError):
            pass
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

    def vm_kb():
        try:
            with open("/proc/self/statm") as fh:
                return int(fh.read().split()[0]) * (os.sysconf("SC_PAGE_SIZE") // 1024)
        except (OSError, ValueError):
            return 0

    _warm_up()      # zarr, dask, ome-zarr imported and their thread pools started: the baseline, not an input's growth
    proto_out.write(json.dumps({"ready": True, "rss_kb": rss_kb(), "vm_kb": vm_kb(), "pid": os.getpid()}) + "\n")
    proto_out.flush()
    for line in proto_in:
        req = json.loads(line)
        warnings.filters[:] = saved_filters        # each input sees a fresh process's filters
        warnings._filters_mutated()                # and "once"/"default" registries are reset
        warnings.onceregistry.clear()
        sys.stderr.flush()
        sys.stdout.flush()
        fd = os.open(err_path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
        os.dup2(fd, 2)
        os.close(fd)
        exc_line = tb = None
        t0 = time.perf_counter()
        try:
            st = req.get("selftest")  # the harness's own test: each outcome must be detected
            if st == "raise":
                raise RuntimeError("selftest: an exception escaping main()")
            if st == "abort":
                os.abort()
            if st == "hang":
                time.sleep(3600)
            if st == "noise":
                os.write(2, b"a C library writes here\n")
            if st == "half-written":      # a failed convert that leaves its output behind
                os.makedirs(req["argv"][2], exist_ok=True)
                print("mrviewer: error: selftest: a conversion failed", file=sys.stderr)
                raise SystemExit(2)
            if st == "memory":
                hog = b"x" * (1536 << 20)  # written, so RSS grows by 1.5 GiB
                del hog
            rc = mrviewer.cli.main(req["argv"])
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            if not isinstance(e.code, int) and e.code is not None:
                print(e.code, file=sys.stderr)
        except BaseException as e:  # noqa: BLE001 -- an exception escaping main() is the finding
            rc = None
            exc_line = "".join(traceback.format_exception_only(type(e), e)).strip().splitlines()[-1][:500]
            tb = "".join(traceback.format_exception(type(e), e, e.__traceback__))[-4000:]
        secs = time.perf_counter() - t0
        try:
            sys.stderr.flush()
            sys.stdout.flush()
        except Exception:
            pass
        os.dup2(saved2, 2)
        with open(err_path, "rb") as fh:
            err = fh.read(65536)
        proto_out.write(json.dumps({"id": req["id"], "rc": rc, "stderr": err.decode("latin-1"),
                                    "exc": exc_line, "tb": tb, "secs": secs, "rss_kb": rss_kb(),
                                    "vm_kb": vm_kb()}) + "\n")
        proto_out.flush()
    try:
        os.unlink(err_path)
    except OSError:
        pass
    return 0


class Worker:
    def __init__(self, as_limit_mb: int, log_path: Path):
        env = dict(os.environ)
        env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
                   PYTHONFAULTHANDLER="", PYTHONWARNINGS="", PYTHONDONTWRITEBYTECODE="1")
        env.pop("PYTHONFAULTHANDLER")
        env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.log = open(log_path, "ab")
        self.proc = subprocess.Popen([sys.executable, str(ENTRY), "--worker",
                                      "--as-limit-mb", str(as_limit_mb)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log,
                                     env=env, cwd=str(log_path.parent))
        self.buf = b""
        self.case = None
        self.deadline = None
        self.started = None
        self.base_rss_kb = 0
        self.base_vm_kb = 0
        self.eof = False
        self.last_note = ""
        self.n_done = 0

    def fileno(self):
        return self.proc.stdout.fileno()

    def read_line(self):
        """A complete line if one is buffered/readable now, else None; sets eof."""
        while b"\n" not in self.buf:
            r, _, _ = select.select([self.fileno()], [], [], 0)
            if not r:
                return None
            chunk = os.read(self.fileno(), 1 << 20)
            if not chunk:
                self.eof = True
                return None
            self.buf += chunk
        line, _, self.buf = self.buf.partition(b"\n")
        return json.loads(line)

    def wait_ready(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            r, _, _ = select.select([self.fileno()], [], [], max(0.0, end - time.monotonic()))
            if r:
                msg = self.read_line()
                if msg is not None and msg.get("ready"):
                    self.base_rss_kb = int(msg["rss_kb"])
                    self.base_vm_kb = int(msg.get("vm_kb", 0))
                    return True
                if self.eof:
                    return False
        return False

    def send(self, case, argv, timeout, selftest=None):
        self.case = case
        self.started = time.monotonic()
        self.deadline = self.started + timeout
        req = {"id": case.index, "argv": argv}
        if selftest:
            req["selftest"] = selftest
        self.proc.stdin.write((json.dumps(req) + "\n").encode())
        self.proc.stdin.flush()

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            pass
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                f.close()
            except Exception:
                pass
        self.log.close()

    def close(self):
        try:
            self.proc.stdin.close()
            self.proc.wait(10)
        except Exception:
            pass
        self.kill()
