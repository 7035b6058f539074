"""Render speed of two versions of mrviewer in one run (same machine, same minute): a base and this tree.

    python -m benchmarks.compare --base-rev HEAD~1 -- --data-dir .devdata --sizes 512 --frames 12
    python -m benchmarks.compare --base-dir /tmp/old -- --quick
    python -m benchmarks.compare --base-rev 7bf2979 --patch /tmp/block-cursor-faces.patch -- --sizes 512

The base is a git revision (``git archive`` of mrviewer/, glsl/, presets/ and benchmarks/ into a
temporary folder) or a folder holding such a copy (for machines without the repository's .git).
"This" is this tree, or with ``--patch`` a copy of the base with a unified diff applied (``git
apply -p1``, paths from the repository root): an experiment measured against the revision it
was written for, without landing in the tree.

Arguments after ``--`` go to ``render_bench.py`` for both runs, each in its own process (its own
GL context and imports): ``python -m benchmarks.render_bench`` run in the tree's root, so that the
tree's own benchmarks/ and mrviewer/ are imported (``--data-dir`` is made absolute first). Prints
median frame times side by side with the ratio base / this, and writes both JSON files and the
table to ``--out`` (default benchmarks/results/compare-<host>-<date>).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import shutil
import socket
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("mrviewer", "glsl", "presets", "benchmarks")


def export_rev(rev: str, dest: Path) -> Path:
    """Unpack ``rev``'s PARTS into ``dest`` (git archive)."""
    data = subprocess.run(["git", "-C", str(ROOT), "archive", rev, *PARTS], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(data)) as tar:
        tar.extractall(dest, filter="data")
    return dest


def patched_copy(tree: Path, patch: Path, dest: Path) -> Path:
    """Copy ``tree``'s PARTS into ``dest`` and apply the unified diff ``patch`` there (git apply -p1)."""
    for part in PARTS:
        shutil.copytree(tree / part, dest / part, ignore=shutil.ignore_patterns("__pycache__", "results"))
    r = subprocess.run(["git", "apply", "-p1", str(Path(patch).resolve())], cwd=dest, capture_output=True, text=True)
    if r.returncode != 0:
        why = (r.stderr.strip().splitlines() or ["git apply failed"])[0]
        print(f"compare.py: {patch} does not apply to {tree} ({why}); give the --base-rev it was written for",
              file=sys.stderr)
        raise SystemExit(2)
    return dest


def absolute_paths(args: list[str]) -> list[str]:
    """``args`` with the folder of ``--data-dir`` made absolute (render_bench runs in another folder)."""
    out = []
    for i, a in enumerate(args):
        if i and args[i - 1] == "--data-dir":
            out.append(str(Path(a).resolve()))
        elif a.startswith("--data-dir="):
            out.append("--data-dir=" + str(Path(a.split("=", 1)[1]).resolve()))
        else:
            out.append(a)
    return out


def bench(tree: Path, args: list[str], out: Path) -> dict:
    """``python -m benchmarks.render_bench ARGS --out OUT`` in ``tree``: the tree's benchmarks/ and
    mrviewer/ come first on sys.path (the working folder), not this checkout's."""
    out = Path(out).resolve()
    env = dict(os.environ)
    env.pop("PYTHONSAFEPATH", None)             # it would keep the working folder off sys.path
    subprocess.run([sys.executable, "-m", "benchmarks.render_bench", *absolute_paths(args), "--out", str(out)],
                   check=True, cwd=Path(tree).resolve(), env=env)
    return json.loads(out.read_text())


def key(row: dict) -> tuple:
    return row["volume"], row["backend"], row["size"], "shaded" if row["shading"] else "unshaded", row["mode"]


def table(base: dict, this: dict) -> str:
    b = {key(r): r for r in base["rows"] if "median_ms" in r}
    lines = ["| volume | backend | viewport | shading | mode | base ms | this ms | base / this |",
             "|---|---|---|---|---|---|---|---|"]
    for r in this["rows"]:
        if "median_ms" not in r or key(r) not in b:
            continue
        m0, m1 = b[key(r)]["median_ms"], r["median_ms"]
        v, be, size, sh, mode = key(r)
        lines.append(f"| {v} | {be} | {size}² | {sh} | {mode} | {m0:.2f} | {m1:.2f} | {m0 / m1:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    rest = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--base-rev", help="git revision of the base")
    g.add_argument("--base-dir", type=Path, help="folder with the base's mrviewer/, glsl/, presets/, benchmarks/")
    p.add_argument("--patch", type=Path, default=None,
                   help="measure the base with this unified diff applied (git apply -p1) instead of this tree")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(own)
    out = a.out or ROOT / "benchmarks" / "results" / f"compare-{socket.gethostname()}-{_dt.date.today().isoformat()}"
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        base_tree = a.base_dir or export_rev(a.base_rev, Path(tmp) / "base")
        this_tree = patched_copy(base_tree, a.patch, Path(tmp) / "this") if a.patch else ROOT
        base = bench(base_tree, rest, out / "base.json")
        this = bench(this_tree, rest, out / "this.json")
    this_name = f"base + {a.patch}" if a.patch else str(ROOT)
    text = (f"base: {a.base_rev or a.base_dir}; this: {this_name}; GL: {this['gl']['GL_RENDERER']}; "
            f"render_bench.py {' '.join(rest)}\n\n" + table(base, this) + "\n")
    (out / "compare.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
