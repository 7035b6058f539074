"""The benchmarks' volumes by name: the real CT series, where they lie, and one loader.

Names (what ``--volumes`` / ``--volume`` take):

* ``chest``, ``head``: the real CTs of :data:`SERIES` (short name -> DICOM series folder; the
  folder's own name works too). ``DATA_DIR/NAME.vol`` (packed by :mod:`benchmarks.transport`)
  when ``data_dir`` holds one, else the DICOM series in ``data_dir``, else in
  :data:`SHARED_DATA` (``../shared/data`` beside the checkout);
* ``phantomN``: :func:`benchmarks.phantom.phantom_volume` at N^3 (``phantom``: 512^3), generated;
* ``sample``: the embedded sample CT (:func:`mrviewer.reading.sample_path`).

Results go out the same way: :func:`write_json` (the ``--out`` of every benchmark).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The real data folder beside the checkout (tests/conftest.py's ``shared_data``).
SHARED_DATA = ROOT.parent / "shared" / "data"
#: The real CTs: short name -> series folder in SHARED_DATA.
SERIES = {"chest": "lidc-idri-0001_chest_ct", "head": "cptac-gbm_c3n-01192_head_ct"}
#: Short name -> the name tables and figures give.
LABELS = {"chest": "chest CT (LIDC-IDRI-0001)", "head": "head CT (CPTAC-GBM C3N-01192)"}


def label(name: str) -> str:
    """The long name of ``name`` for tables (``phantom512`` -> ``phantom 512^3``)."""
    if name.startswith("phantom"):
        return f"phantom {_phantom_n(name)}^3"
    if name == "sample":
        return "embedded sample CT"
    return LABELS.get(name, name)


def header_label(name: str, vol) -> str:
    """The long name of a read volume, from its own header: the series of :data:`LABELS` whose folder the volume
    came from (``Volume.source``, kept by :mod:`benchmarks.transport` too), else its modality and source's name.
    A ``chest.vol`` packed from another CT is then named after that CT, not after ``chest``."""
    src = Path(str(vol.source)).name
    for short, folder in SERIES.items():
        if src == folder:
            return LABELS[short]
    return f"{vol.modality} {src or name}"


def series_path(name: str, data_dir: Path | str | None = None) -> Path:
    """The DICOM folder of ``name`` (short or series name): in ``data_dir`` when there, else in SHARED_DATA."""
    folder = SERIES.get(name, name)
    if data_dir is not None and (Path(data_dir) / folder).is_dir():
        return Path(data_dir) / folder
    return SHARED_DATA / folder


def _phantom_n(name: str) -> int:
    return int(name[len("phantom"):] or 512)


def load_with_info(name: str, data_dir: Path | str | None = None):
    """(Volume, info) for ``name`` (see the module docstring).

    ``info``: ``source``, ``how``, ``read_s`` (None for a generated volume), ``generate_s`` (the
    phantom's), ``label``. Raises FileNotFoundError when a real CT is in neither place.
    """
    if name.startswith("phantom"):
        from benchmarks.phantom import phantom_volume
        n = _phantom_n(name)
        t = time.perf_counter()
        vol = phantom_volume(n)
        return vol, {"source": "benchmarks/phantom.py", "how": "generated", "generate_s": time.perf_counter() - t,
                     "read_s": None, "label": label(name)}
    from mrviewer.reading import read_volume, sample_path
    if name == "sample":
        t = time.perf_counter()
        vol = read_volume(sample_path())
        return vol, {"source": str(sample_path()), "how": "embedded sample (mrviewer.reading.read_volume)",
                     "read_s": time.perf_counter() - t, "label": label(name)}
    if data_dir is not None and (Path(data_dir) / f"{name}.vol").exists():
        from benchmarks.transport import unpack_volume
        t = time.perf_counter()
        vol = unpack_volume(Path(data_dir) / f"{name}.vol")
        return vol, {"source": str(Path(data_dir) / f"{name}.vol"), "how": "unpacked (transport.py, LZMA)",
                     "read_s": time.perf_counter() - t, "label": header_label(name, vol)}
    path = series_path(name, data_dir)
    if not path.exists():
        raise FileNotFoundError(f"{name}: neither {data_dir}/{name}.vol nor {path}")
    t = time.perf_counter()
    vol = read_volume(path)
    return vol, {"source": str(path), "how": "DICOM (mrviewer.reading.read_volume)",
                 "read_s": time.perf_counter() - t, "label": header_label(name, vol)}


def load_volume(name: str, data_dir: Path | str | None = None):
    """The :class:`mrviewer.volume.Volume` of ``name`` (see the module docstring)."""
    return load_with_info(name, data_dir)[0]


def write_json(path, obj) -> None:
    """Write a benchmark's result as indented JSON at ``path`` (folders made), and say so."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=1))
    print(f"wrote {path}")
