"""Seeded mutation fuzzing of every reader through ``mrviewer info`` (and ``mrviewer convert`` for the
chunks of Zarr stores; tools/fuzz_readers.py, the package tools/fuzz/).

Contract for every input: exit 0, or exactly one ``mrviewer: error: `` line on stderr and
exit 2; no traceback, abort, timeout or memory blow-up (workers run under RLIMIT_AS 4 GiB); a failed
conversion leaves no output behind.
Needs no external data (the fuzzer builds its own seed files).  The long run (>= 10^4
inputs) and its recorded result are in docs/robustness.md.
"""
from __future__ import annotations

import importlib.util
import subprocess
import sys
import time
from pathlib import Path

import pytest

#: The fuzzer's package (tools/fuzz_readers.py is its command line, and what the workers run).
PACKAGE = Path(__file__).resolve().parents[1] / "tools" / "fuzz"

#: Inputs of the CI run: the fixed ones (specials, every unmutated seed) and mutated ones.
COUNT = 1000
SEED = 20240501


def _load_fuzzer():
    """The package from its path (tools/ is not on sys.path here), under a name of its own."""
    name = "mrviewer_fuzz"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, PACKAGE / "__init__.py",
                                                  submodule_search_locations=[str(PACKAGE)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod           # registered before it executes: its modules import it (relative imports)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def fz():
    return _load_fuzzer()


def test_command_line_entry(tmp_path):
    """tools/fuzz_readers.py started as a script, from any folder, finds its package (tools/fuzz/)."""
    r = subprocess.run([sys.executable, str(PACKAGE.parent / "fuzz_readers.py"), "--help"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "--count" in r.stdout, r.stderr


def test_corpus_is_deterministic_and_covers_every_reader(fz):
    a = fz.Corpus(SEED)
    time.sleep(1.1)                   # a writer that stamps the time (pynrrd does) would show
    b = fz.Corpus(SEED)
    assert {s.reader for s in a.seeds} == {"NIfTI", "NRRD", "MetaImage", "VTI", "NPY", "DICOM", "Zarr", "Zarr-chunks"}
    assert {s.command for s in a.seeds if s.reader == "Zarr-chunks"} == {"convert"}
    for i in (0, a.n_fixed - 1, a.n_fixed, a.n_fixed + 17, 5000):
        ca, cb = a.case(i), b.case(i)
        assert ca.files == cb.files and ca.mutations == cb.mutations and ca.links == cb.links
    # another run seed gives other inputs
    c = fz.Corpus(SEED + 1)
    assert any(a.case(i).files != c.case(i).files for i in range(a.n_fixed, a.n_fixed + 20))


def test_classify():
    fz = _load_fuzzer()
    assert fz.classify(0, b"") == "ok"
    assert fz.classify(0, b"nibabel says hi\n") == "noisy-ok"
    assert fz.classify(2, b"mrviewer: error: x.nii: corrupt\n") == "clean-error"
    assert fz.classify(2, b"log line\nmrviewer: error: x.nii: corrupt\n") == "bad-stderr"
    assert fz.classify(2, b"mrviewer: error: x.nii: bad \x1b[31m value\n") == "control-chars"
    assert fz.classify(2, b"mrviewer: error: x.nii: not enough memory to read this NIfTI file\n") == "oom-error"
    assert fz.classify(None, b"", "ValueError: boom") == "traceback"
    assert fz.classify(1, b"") == "other-rc"
    # a conversion that works may note things (after its work); info may not, and neither may fail noisily
    assert fz.classify(0, b"mrviewer: note: axes taken as [z, y, x]\n", notes_ok=True) == "ok"
    assert fz.classify(0, b"mrviewer: note: axes taken as [z, y, x]\n") == "noisy-ok"
    assert fz.classify(0, b"mrviewer: note: a\nzarr says hi\n", notes_ok=True) == "noisy-ok"
    assert fz.classify(2, b"mrviewer: note: a\nmrviewer: error: x.zarr: corrupt\n", notes_ok=True) == "bad-stderr"


@pytest.mark.slow
def test_fuzz_every_reader(fz, tmp_path):
    """>= 500 seeded inputs over every reader: zero failures (on a 2-core CI machine < 60 s)."""
    t0 = time.monotonic()
    res = fz.run_fuzz(COUNT, SEED, workers=2, out=tmp_path, timeout=20.0)
    wall = time.monotonic() - t0
    print(f"\n{res.summary()}\n{res.table()}")
    assert res.count == COUNT >= 500
    readers = {r.reader for r in res.records}
    assert {"NIfTI", "NRRD", "MetaImage", "VTI", "NPY", "DICOM", "Zarr", "Zarr-chunks"} <= readers
    fails = res.failures
    if fails:
        lines = [f"{len(fails)} of {res.count} inputs broke the `mrviewer info` contract "
                 f"(seed {SEED}; inputs kept under {tmp_path / 'failures'}; regenerate one with "
                 f"`python tools/fuzz_readers.py --seed {SEED} --case N`):"]
        for r in fails:
            stderr = (r.exc or r.stderr or "").strip().replace("\n", "\\n")
            lines.append(f"  #{r.index} format {r.seed}, outcome {r.outcome}, mutation "
                         f"{'; '.join(r.mutations)[:300]}: stderr {stderr[:500]!r}")
        pytest.fail("\n".join(lines), pytrace=False)
    # every seed, unmutated, must read (else the fuzzing would only exercise error paths)
    assert res.counts["ok"] > 0
    assert wall < 120, f"fuzz run took {wall:.0f} s"


@pytest.mark.slow
def test_harness_detects_every_failure_kind(fz, tmp_path):
    """The workers misbehave on purpose: each kind of failure must be caught and classified,
    and the run must go on after a dead or hung worker."""
    first = fz.Corpus(SEED).n_fixed  # mutated inputs from here
    kinds = {first: "raise", first + 1: "abort", first + 2: "hang", first + 3: "noise", first + 4: "memory"}
    # 10 s per input: the memory case writes 1.5 GiB, which took over 3 s once on a loaded 2-core
    # machine (then classified as a timeout); the hang case waits the whole 10 s.
    corpus = fz.Corpus(SEED)
    convert = next(i for i in range(first + 6, first + 200) if corpus.case(i).command == "convert")
    kinds[convert] = "half-written"
    res = fz.run_fuzz(cases=list(kinds) + [first + 5], seed=SEED, workers=2, out=tmp_path, timeout=10.0,
                      selftest=kinds)
    got = {r.index: r.outcome for r in res.records}
    assert got[first] == "traceback"
    assert got[first + 1] == "abort"
    assert got[first + 2] == "timeout"
    assert got[first + 3] in ("noisy-ok", "bad-stderr")
    assert got[first + 4] == "memory"
    assert got[first + 5] in fz.PASSING
    assert got[convert] == "half-written"          # a clean error line, but the output was left behind
    assert "RuntimeError: selftest" in next(r for r in res.records if r.index == first).exc
    for i in kinds:  # kept for reproduction
        assert list((tmp_path / "failures").glob(f"{i:06d}-*.json"))
