"""Deterministic mutation fuzzer for mrviewer's volume readers (``mrviewer info INPUT``).

The contract checked for every input: ``mrviewer info INPUT`` either works (exit status 0,
nothing on stderr) or ends with exactly ONE line on stderr that starts ``mrviewer: error: ``
and exit status 2, without a traceback, an abort (signal), a timeout or a memory blow-up;
each input runs under a 4 GiB address-space limit (RLIMIT_AS). A Zarr store's chunks are read by
``mrviewer convert INPUT out.zarr`` instead (``info`` reads a store's metadata only): the same
contract, ``mrviewer: note:`` lines allowed on success, and a failed conversion leaves no
``out.zarr`` (nor a partial folder) behind.

How it works (see docs/robustness.md):

* **Seeds**: small valid files of every format, generated here (no external data needed):
  NIfTI-1 .nii / .nii.gz, NIfTI-2 .nii, a crop of the embedded sample CT (.nii.gz), NRRD
  raw / gzip / text / detached .nhdr+.raw, MetaImage .mha (LOCAL raw, zlib, ASCII) and
  .mhd+.raw, VTK XML .vti (inline base64 raw and zlib, ASCII, appended raw), .npy, a DICOM
  series folder (explicit and implicit VR) and a single DICOM file, Zarr v2 and v3 arrays and an
  OME-Zarr image (each twice: its metadata mutated for ``info``, its chunks for ``convert``).
* **Mutations** (seeded, 1-4 stacked per input): bit flips, interesting byte values,
  truncation, chunk duplication / deletion / insertion, format-aware header edits (numbers
  in text headers, whole NRRD / MetaImage header lines, VTI XML attributes and structure,
  NIfTI-1 binary header fields, .npy header dict, DICOM elements via pydicom and
  series-level edits), and for compressed members a mutation of the decompressed payload
  that is then recompressed.  Plus a fixed list of special inputs (empty files, links to
  /dev/zero and /dev/null, directories with a file extension, ...).
* **Execution**: long-lived worker processes (``--worker``) that set RLIMIT_AS, import
  mrviewer once and call ``mrviewer.cli.main(["info", path])`` for each input with fd 1 and
  fd 2 redirected (so C-level output from VTK and friends is captured); the parent enforces
  a per-input timeout, restarts a worker that died or timed out, and watches each worker's
  peak RSS.

Input ``i`` of a run depends only on ``(seed, i)``: ``--case i`` regenerates it.

Usage::

    python tools/fuzz_readers.py --count 10000 --seed 1 --out fuzz-out
    python tools/fuzz_readers.py --seed 1 --case 1234 --out one   # regenerate one input

Modules (each imports only those above it):

* :mod:`.seeds` the valid seed files; :mod:`.case` one input (files, links, folders);
* :mod:`.byte_mutations`, :mod:`.format_mutations`, :mod:`.dicom_mutations`, :mod:`.zarr_mutations` the
  mutators;
* :mod:`.corpus` the specials, the mutators per reader, input ``i`` of a run;
* :mod:`.harness` the worker process and the parent's handle on it;
* :mod:`.outcomes` the classification of one input's call; :mod:`.report` a run's tallies;
* :mod:`.run` :func:`run_fuzz`, the run over a pool of workers; :mod:`.cli` the command line.

Importable: ``tools/fuzz_readers.py`` (the command, and what each worker runs) imports this
package as ``fuzz``, its sibling folder; elsewhere ``tools/`` is not on ``sys.path``: load
``tools/fuzz/__init__.py`` with importlib under a name registered in ``sys.modules`` (as
tests/test_fuzz.py does).  :func:`run_fuzz` returns a :class:`FuzzResult`.
"""
from __future__ import annotations

from .cli import main
from .corpus import Corpus
from .outcomes import OUTCOMES, PASSING, Record, classify
from .report import FuzzResult
from .run import run_fuzz

__all__ = ["OUTCOMES", "PASSING", "Corpus", "FuzzResult", "Record", "classify", "main", "run_fuzz"]
