#!/usr/bin/env python
"""Deterministic mutation fuzzer for mrviewer's volume readers (``mrviewer info INPUT``): the command.

The fuzzer is the package ``tools/fuzz/`` (its docstring and docs/robustness.md say how it works);
this script is its command line, and what each worker process runs (``--worker``).  Run as a
script, its own folder is ``sys.path[0]``: the package imports as ``fuzz``.

Usage::

    python tools/fuzz_readers.py --count 10000 --seed 1 --out fuzz-out
    python tools/fuzz_readers.py --seed 1 --case 1234 --out one   # regenerate one input
"""
import sys

from fuzz.cli import main

if __name__ == "__main__":
    sys.exit(main())
