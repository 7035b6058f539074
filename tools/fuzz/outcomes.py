"""The outcome of one input: the classification of a finished call, and its record."""
from __future__ import annotations

import dataclasses
import re


PREFIX = b"mrviewer: error: "


#: Every outcome, in report order.  Only the first three meet the contract.
OUTCOMES = ("ok", "clean-error", "oom-error",
            "traceback", "bad-stderr", "control-chars", "noisy-ok", "seed-not-ok", "half-written",
            "other-rc", "abort", "timeout", "memory")
PASSING = frozenset(("ok", "clean-error", "oom-error"))


_CTRL = re.compile("[\x00-\x08\x0a-\x1f\x7f-\x9f\u2028\u2029]")


NOTE = b"mrviewer: note: "


def classify(rc, stderr: bytes, exc: str | None = None, *, notes_ok: bool = False) -> str:
    """Outcome of one finished call of mrviewer.cli.main (abort/timeout/memory are decided outside).

    ``notes_ok``: a command that works may write ``mrviewer: note:`` lines (``convert`` does, after its
    work); ``info`` writes nothing to stderr when it works."""
    if exc is not None:
        return "traceback"
    if rc == 0:
        if notes_ok and all(line.startswith(NOTE) for line in stderr.splitlines()):
            return "ok"
        return "ok" if not stderr.strip() else "noisy-ok"
    if rc == 2:
        if stderr.startswith(PREFIX) and stderr.endswith(b"\n") and stderr.count(b"\n") == 1:
            text = stderr[:-1].decode("utf-8", "replace")
            if _CTRL.search(text) or "\r" in text:
                return "control-chars"
            if "not enough memory" in text:
                return "oom-error"
            return "clean-error"
        return "bad-stderr"
    return "other-rc"


@dataclasses.dataclass
class Record:
    index: int
    seed: str
    reader: str
    mutations: list
    outcome: str
    rc: object = None
    stderr: str = ""
    exc: str | None = None
    tb: str | None = None
    secs: float = 0.0
    argv: list = dataclasses.field(default_factory=list)
    kept: str = ""
    note: str = ""

    def short(self) -> str:
        if self.exc:
            detail = self.exc
        else:
            detail = self.stderr.strip().replace("\n", "\\n")
        return (f"#{self.index} [{self.seed}] {self.outcome}: {'; '.join(self.mutations)[:300]} -> "
                f"{detail[:400]!r}")
