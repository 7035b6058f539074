"""One input of a run: its files, links and folders, written under a folder and given to
``mrviewer info`` (or, for a Zarr store's chunks, ``mrviewer convert`` into :data:`OUTPUT`)."""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

#: What a ``convert`` input writes, beside its files; it must not exist after a failed conversion.
OUTPUT = "out.zarr"


@dataclasses.dataclass
class Case:
    files: dict
    main: str = ""
    header_len: int = 0
    reader: str = ""
    name: str = ""
    index: int = -1
    target: str = ""
    args: list = dataclasses.field(default_factory=list)
    mutations: list = dataclasses.field(default_factory=list)
    links: dict = dataclasses.field(default_factory=dict)   # relative path -> link target
    dirs: list = dataclasses.field(default_factory=list)    # extra (empty) directories
    first: str = ""            # outcome in a worker that had run other inputs, before a recheck
    command: str = "info"      # or "convert" (into OUTPUT)

    def argv(self, root: Path) -> list:
        if self.command == "convert":
            return ["convert", str(root / self.target), str(root / OUTPUT)] + list(self.args)
        return ["info", str(root / self.target)] + list(self.args)

    def half_written(self, root: Path) -> list:
        """What a failed ``convert`` left beside the input: its output or a partial folder (none may remain)."""
        if self.command != "convert":
            return []
        return sorted(p.name for p in root.iterdir() if p.name == OUTPUT or p.name.startswith(f".{OUTPUT}."))

    def write(self, root: Path) -> None:
        root.mkdir(parents=True, exist_ok=True)
        for rel, data in self.files.items():
            p = root / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
        for rel in self.dirs:
            (root / rel).mkdir(parents=True, exist_ok=True)
        for rel, dest in self.links.items():
            p = root / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            os.symlink(dest, p)
        if self.target and not (root / self.target).exists() and not os.path.lexists(root / self.target):
            (root / self.target).mkdir(parents=True, exist_ok=True)  # e.g. a DICOM folder left empty
