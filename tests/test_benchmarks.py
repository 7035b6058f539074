"""Smoke tests of the benchmark code on tiny volumes (seconds): the full benchmarks do not run in CI."""
from __future__ import annotations

import json
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

import preprocess_bench  # noqa: E402
import render_bench  # noqa: E402
import transport  # noqa: E402


def test_preprocess_bench_quick():
    res = preprocess_bench.run(quick=True)
    vol = res["volumes"][0]
    assert vol["total_s"] > 0 and vol["copy_s"] > 0


def test_render_bench_quick(gl_ctx, tmp_path):
    out = tmp_path / "render.json"
    res = render_bench.run(quick=True, out=out, ctx=gl_ctx)
    rows = json.loads(out.read_text())["rows"]
    assert {r["mode"] for r in rows} == {"nb", "ii", "full"}
    assert all(r["fps"] > 0 and r["first_frame_s"] > 0 for r in rows)
    assert res["gl"]["GL_RENDERER"]


def test_transport_round_trip(tmp_path):
    import numpy as np
    from mrviewer.reading import read_volume, sample_path
    vol = read_volume(sample_path())
    transport.pack_volume(vol, tmp_path / "s.vol")
    back = transport.unpack_volume(tmp_path / "s.vol")
    assert np.array_equal(back.voxels, vol.voxels) and np.allclose(back.affine, vol.affine)
    assert back.spacing == vol.spacing
