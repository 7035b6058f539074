"""The result of a run: counts per outcome and per format, the summary line, the Markdown table."""
from __future__ import annotations

import collections
import dataclasses

from .outcomes import OUTCOMES, PASSING


@dataclasses.dataclass
class FuzzResult:
    seed: int
    count: int
    records: list
    wall_s: float
    workers: int
    vm_growth: list = dataclasses.field(default_factory=list)  # (index, seed, MiB): worker restarted

    @property
    def counts(self) -> collections.Counter:
        return collections.Counter(r.outcome for r in self.records)

    @property
    def state_dependent(self) -> list:
        return [r for r in self.records if r.note]

    @property
    def failures(self) -> list:
        return [r for r in self.records if r.outcome not in PASSING]

    def by_format(self) -> dict:
        out: dict = {}
        for r in self.records:
            out.setdefault(r.seed, collections.Counter())[r.outcome] += 1
        return out

    def table(self) -> str:
        """Counts per outcome and per format (seed), as a Markdown table."""
        cols = [o for o in OUTCOMES if self.counts.get(o)]
        lines = ["| input | n | " + " | ".join(cols) + " |",
                 "|---|---:|" + "---:|" * len(cols)]
        bf = self.by_format()
        for name in sorted(bf, key=lambda n: (n == "special", n)):
            c = bf[name]
            lines.append(f"| {name} | {sum(c.values())} | " + " | ".join(str(c.get(o, 0)) for o in cols) + " |")
        tot = self.counts
        lines.append(f"| **all** | **{len(self.records)}** | "
                     + " | ".join(f"**{tot.get(o, 0)}**" for o in cols) + " |")
        return "\n".join(lines)

    def summary(self) -> str:
        c = self.counts
        parts = ", ".join(f"{o} {c[o]}" for o in OUTCOMES if c.get(o))
        return (f"{len(self.records)} inputs (seed {self.seed}) in {self.wall_s:.1f} s with {self.workers} "
                f"worker(s): {parts}; failures {len(self.failures)}")
