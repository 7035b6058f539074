"""The run: the corpus's inputs through a pool of workers, each outcome classified and recorded."""
from __future__ import annotations

import collections
import dataclasses
import json
import select
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

from .corpus import UNMUTATED, Corpus
from .harness import Worker
from .outcomes import PASSING, Record, classify
from .report import FuzzResult


def _fresh(case, work: Path) -> Path:
    """The input's folder under ``work``, written anew (whatever an earlier run of it left is gone)."""
    root = work / f"{case.index:06d}"
    if root.exists():
        shutil.rmtree(root)
    case.write(root)
    return root


def run_fuzz(count: int = 1000, seed: int = 1, *, workers: int = 2, out: str | Path | None = None,
             timeout: float = 20.0, as_limit_mb: int = 4096, rss_limit_mb: int = 1024,
             progress: bool = False, cases=None, start: int = 0, keep_ok: bool = False,
             selftest: dict | None = None, max_rechecks: int = 100) -> FuzzResult:
    """Run inputs ``start .. start+count-1`` (or the given case indices) and classify each.

    Failing inputs are copied to ``out/failures/<index>-<outcome>/`` with ``<index>-<outcome>.json``.
    ``selftest`` ({index: "raise" | "abort" | "hang" | "noise" | "memory" | "half-written"}) makes the worker misbehave
    on purpose for those inputs (the harness's own test).

    An input whose call returned anything but ``ok`` / ``clean-error`` in a worker that had already
    run other inputs is run again in a fresh worker (at most ``max_rechecks`` times a run), and the
    fresh result counts: the contract is about one ``mrviewer info`` process.  A difference is
    kept in ``Record.note`` ("state-dependent").
    """
    t_start = time.monotonic()
    corpus = Corpus(seed)
    indices = list(cases) if cases is not None else list(range(start, start + count))
    own_out = out is None
    out = Path(tempfile.mkdtemp(prefix="mrviewer-fuzz-")) if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="work-", dir=out))
    log_path = work / "workers.log"
    records: list[Record] = []
    bar = None
    if progress:
        try:
            from tqdm import tqdm
            bar = tqdm(total=len(indices), unit="input", desc="fuzzing readers", file=sys.stderr,
                       disable=None, mininterval=0.5)
        except ImportError:
            bar = None

    def new_worker() -> Worker:
        w = Worker(as_limit_mb, log_path)
        if not w.wait_ready(120):
            w.kill()
            tail = log_path.read_bytes()[-2000:].decode("utf-8", "replace") if log_path.exists() else ""
            raise RuntimeError(f"fuzz worker failed to start:\n{tail}")
        return w

    def finish(w: Worker, outcome: str, msg: dict | None):
        case = w.case
        root = work / f"{case.index:06d}"
        rec = Record(index=case.index, seed=case.name, reader=case.reader, mutations=case.mutations,
                     outcome=outcome, argv=case.argv(root),
                     secs=time.monotonic() - w.started)
        if msg is not None:
            rec.rc, rec.stderr, rec.exc, rec.tb = msg["rc"], msg["stderr"], msg["exc"], msg["tb"]
            rec.secs = msg["secs"]
        if outcome in ("abort", "timeout", "memory") and msg is None:
            # what the input wrote to fd 2 before the worker died or hung (e.g. std::bad_alloc)
            try:
                got = (work / f"stderr-{w.proc.pid}").read_bytes()[-4000:].decode("utf-8", "replace")
            except OSError:
                got = ""
            rec.stderr = got + f"[fuzzer] {w.last_note}\n"
        if case.first and case.first != outcome:
            rec.note = (f"state-dependent: {case.first} in a worker that had run other inputs, "
                        f"{outcome} in a fresh one (the fresh result counts)")
        if rec.outcome == "clean-error" and case.mutations == [UNMUTATED] and \
                corpus.seeds[corpus.seed_of(case.index)].expect_ok:
            rec.outcome = "seed-not-ok"
        if rec.outcome not in PASSING or rec.outcome == "oom-error" or keep_ok:
            sub = "failures" if rec.outcome not in PASSING else "kept"
            dest = out / sub / f"{case.index:06d}-{rec.outcome}"
            if dest.exists():
                shutil.rmtree(dest)
            shutil.copytree(root, dest, symlinks=True)
            rec.kept = str(dest)
            info = dataclasses.asdict(rec)
            info["argv"] = case.argv(dest)
            info["regenerate"] = f"python tools/fuzz_readers.py --seed {seed} --case {case.index} --out DIR"
            (dest.parent / f"{dest.name}.json").write_text(json.dumps(info, indent=1, default=str))
        shutil.rmtree(root, ignore_errors=True)
        records.append(rec)
        w.case = None
        w.n_done += 1
        if bar is not None:
            bar.update(1)
            bad = sum(1 for r in records if r.outcome not in PASSING)
            if bad:
                bar.set_postfix(failures=bad)

    pool: list[Worker] = []
    todo = collections.deque(indices)
    rechecks = [0]
    vm_growth: list = []
    try:
        for _ in range(max(1, min(workers, len(indices)))):
            pool.append(new_worker())
        while todo or any(w.case is not None for w in pool):
            for k, w in enumerate(pool):
                if w.case is None and todo:
                    i = todo.popleft()
                    case = corpus.case(i)
                    root = _fresh(case, work)
                    w.send(case, case.argv(root), timeout, (selftest or {}).get(i))
            busy = [w for w in pool if w.case is not None]
            if not busy:
                continue
            wait = max(0.0, min(w.deadline for w in busy) - time.monotonic())
            ready, _, _ = select.select([w.fileno() for w in busy], [], [], min(wait, 1.0))
            now = time.monotonic()
            for k, w in enumerate(pool):
                if w.case is None:
                    continue
                msg = w.read_line() if w.fileno() in ready or w.buf else None
                if msg is not None:
                    outcome = classify(msg["rc"], msg["stderr"].encode("latin-1"), msg["exc"],
                                       notes_ok=w.case.command != "info")
                    left = w.case.half_written(work / f"{w.case.index:06d}") if outcome != "ok" else []
                    if left and outcome in PASSING:
                        outcome = "half-written"
                        msg = dict(msg, stderr=msg["stderr"] + f"[fuzzer] left behind: {', '.join(left)}\n")
                    grew_mb = (int(msg["rss_kb"]) - w.base_rss_kb) / 1024
                    restart = False
                    if grew_mb > rss_limit_mb:
                        w.last_note = f"peak RSS grew by {grew_mb:.0f} MiB (limit {rss_limit_mb} MiB)"
                        msg = dict(msg, stderr=msg["stderr"] + f"[fuzzer] {w.last_note}\n")
                        outcome = "memory"
                        restart = True
                    vm_grew = (int(msg.get("vm_kb", 0)) - w.base_vm_kb) / 1024
                    if vm_grew > rss_limit_mb and outcome != "memory":
                        restart = True  # hygiene: address space left mapped after this input
                        vm_growth.append((w.case.index, w.case.name, round(vm_grew)))
                    if outcome not in ("ok", "clean-error") and w.n_done > 0 and not w.case.first \
                            and rechecks[0] < max_rechecks:
                        # could an earlier input of this worker have caused it? run it again alone
                        case = w.case
                        case.first = outcome
                        rechecks[0] += 1
                        w.close()
                        pool[k] = new_worker()
                        root = _fresh(case, work)    # the input afresh: without what its first run wrote
                        pool[k].send(case, case.argv(root), timeout, (selftest or {}).get(case.index))
                        continue
                    finish(w, outcome, msg)
                    if restart:
                        w.close()
                        pool[k] = new_worker()
                elif w.eof or w.proc.poll() is not None:
                    w.proc.wait()
                    rcode = w.proc.returncode
                    if rcode is not None and rcode < 0:
                        try:
                            name = signal.Signals(-rcode).name
                        except ValueError:
                            name = str(-rcode)
                        w.last_note = f"worker killed by signal {name}"
                    else:
                        w.last_note = f"worker exited with status {rcode} (os._exit / abort in C code?)"
                    finish(w, "abort", None)
                    w.kill()
                    pool[k] = new_worker()
                elif now >= w.deadline:
                    w.last_note = f"no answer within {timeout:g} s"
                    finish(w, "timeout", None)
                    w.kill()
                    pool[k] = new_worker()
    finally:
        for w in pool:
            w.close()
        if bar is not None:
            bar.close()
        shutil.rmtree(work, ignore_errors=True)
        if own_out and not any(r.outcome not in PASSING for r in records):
            shutil.rmtree(out, ignore_errors=True)
    records.sort(key=lambda r: r.index)
    return FuzzResult(seed=seed, count=len(records), records=records, wall_s=time.monotonic() - t_start,
                      workers=len(pool), vm_growth=vm_growth)
