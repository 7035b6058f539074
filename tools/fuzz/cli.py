"""Deterministic mutation fuzzer for mrviewer's volume readers (``mrviewer info INPUT``).

The command line (``tools/fuzz_readers.py``): the arguments, the run, the printed report and
``OUT/summary.json``; ``--worker`` makes the process a worker (:mod:`.harness`).
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from .harness import worker_main
from .outcomes import Record
from .run import run_fuzz


def _versions() -> str:
    import platform
    out = [f"Python {platform.python_version()}"]
    for mod, attr in (("numpy", "__version__"), ("nibabel", "__version__"), ("pydicom", "__version__"),
                      ("nrrd", "__version__"), ("pyvista", "__version__")):
        try:
            m = __import__(mod)
            out.append(f"{'pynrrd' if mod == 'nrrd' else mod} {getattr(m, attr)}")
        except Exception:
            pass
    try:
        from vtkmodules.vtkCommonCore import vtkVersion
        out.append(f"vtk {vtkVersion.GetVTKVersion()}")
    except Exception:
        pass
    return ", ".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--count", type=int, default=10000, help="number of inputs (default 10000)")
    p.add_argument("--seed", type=int, default=1, help="run seed (default 1)")
    p.add_argument("--start", type=int, default=0, help="first input index (default 0)")
    p.add_argument("--case", type=int, action="append", default=None,
                   help="run only this input index (repeatable); its files stay in OUT/failures")
    p.add_argument("--out", default="fuzz-out", help="folder for failing inputs and summary.json")
    p.add_argument("--workers", type=int, default=max(1, min(4, os.cpu_count() or 1)))
    p.add_argument("--timeout", type=float, default=20.0, help="seconds per input (default 20)")
    p.add_argument("--as-limit-mb", type=int, default=4096, help="RLIMIT_AS of a worker (default 4096)")
    p.add_argument("--rss-limit-mb", type=int, default=1024,
                   help="peak-RSS growth of a worker counted as a memory blow-up (default 1024)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        return worker_main(a.as_limit_mb)
    res = run_fuzz(a.count, a.seed, workers=a.workers, out=a.out, timeout=a.timeout,
                   as_limit_mb=a.as_limit_mb, rss_limit_mb=a.rss_limit_mb, progress=not a.no_progress,
                   cases=a.case, start=a.start, keep_ok=bool(a.case))
    print(res.summary())
    print()
    print(res.table())
    fails = res.failures
    if a.case:
        for r in res.records:
            print(" ", _safe(r.short()))
            print("    reproduce: mrviewer " + _safe(" ".join(_shq(x) for x in _kept_argv(r))))
    elif fails:
        print(f"\n{len(fails)} failure(s) (inputs kept in {Path(a.out) / 'failures'}):")
        for r in fails:
            print(" ", _safe(r.short()))
            print("    reproduce: mrviewer " + _safe(" ".join(_shq(x) for x in _kept_argv(r))))
    if res.state_dependent and not a.case:
        print(f"\n{len(res.state_dependent)} input(s) with a state-dependent outcome:")
        for r in res.state_dependent:
            print(" ", _safe(r.short()), "--", r.note)
    if res.vm_growth and not a.case:
        print(f"\n{len(res.vm_growth)} worker restart(s): the worker's address space had grown by more than "
              f"{a.rss_limit_mb} MiB after input (index, seed, MiB): {res.vm_growth[:20]}")
    ooms = [r for r in res.records if r.outcome == "oom-error"]
    if ooms and not a.case:
        print(f"\n{len(ooms)} input(s) refused for lack of memory (they pass; kept in {Path(a.out) / 'kept'}):")
        for r in ooms:
            print(" ", _safe(r.short()))
    summary = {"seed": a.seed, "count": res.count, "wall_s": round(res.wall_s, 1), "workers": res.workers,
               "counts": dict(res.counts), "by_format": {k: dict(v) for k, v in res.by_format().items()},
               "versions": _versions(), "failures": [r.short() for r in fails],
               "oom_errors": [r.short() for r in ooms],
               "state_dependent": [f"{r.short()} -- {r.note}" for r in res.state_dependent],
               "vm_growth_restarts": res.vm_growth}
    Path(a.out).mkdir(parents=True, exist_ok=True)
    (Path(a.out) / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"\n{_versions()}")
    return 1 if fails else 0


def _kept_argv(r: Record) -> list:
    """The input's command (`info PATH [args]`, `convert PATH OUT [args]`) pointing into the kept copy."""
    if not r.kept:
        return r.argv
    # every path argument lies in <work>/<index>/; the kept folder mirrors <work>/<index>
    idx = f"{r.index:06d}"

    def moved(arg: str) -> str:
        p = Path(arg)
        base = next((q for q in p.parents if q.name == idx), None)
        return arg if base is None else str(Path(r.kept) / p.relative_to(base))

    return [r.argv[0]] + [moved(a) for a in r.argv[1:]]


def _safe(s: str) -> str:
    """Printable on any terminal: lone surrogates (undecodable file names) escaped."""
    return s.encode("utf-8", "backslashreplace").decode("utf-8")


def _shq(s: str) -> str:
    import shlex
    return shlex.quote(s)
