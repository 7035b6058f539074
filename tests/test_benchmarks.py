"""Smoke tests of the benchmark code on tiny volumes (seconds): the full benchmarks do not run in CI."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from benchmarks import preprocess_bench, render_bench, transport

REPO = Path(__file__).resolve().parents[1]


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



def test_a_packed_volume_is_named_from_its_own_header(tmp_path):
    """``chest.vol`` packed from another CT is labelled after that CT (its source), not after "chest"."""
    from benchmarks.data import LABELS, load_with_info
    from mrviewer.reading import read_volume, sample_path
    vol = read_volume(sample_path())
    transport.pack_volume(vol, tmp_path / "chest.vol")
    _, info = load_with_info("chest", tmp_path)
    assert info["label"] != LABELS["chest"] and sample_path().name in info["label"], info["label"]
    vol.source = "/somewhere/lidc-idri-0001_chest_ct"
    transport.pack_volume(vol, tmp_path / "head.vol")
    assert load_with_info("head", tmp_path)[1]["label"] == LABELS["chest"]


# --- issue 5: phantom, quality against budget, the VTK peer, the one-run entry point -----------
import numpy as np  # noqa: E402

from benchmarks import phantom, quality_bench, vtk_peer  # noqa: E402
from benchmarks import run as bench_run  # noqa: E402


def test_phantom_deterministic_and_ct_like():
    a = phantom.phantom_ct(48, workers=1)
    b = phantom.phantom_ct(48, workers=2)
    assert a.dtype == np.int16 and a.shape == (48, 48, 48)
    assert np.array_equal(a, b), "the phantom must not depend on the thread count"
    assert a.min() >= -1024 and a.max() <= 3071
    assert np.mean(a < -900) > 0.3                          # air around the body
    assert np.mean((a > -200) & (a < 100)) > 0.2           # soft tissue
    assert np.mean(a > 250) > 0.005                        # bone and contrast
    assert np.mean((a > -950) & (a < -700)) > 0.02         # lungs
    vol = phantom.phantom_volume(48)
    assert np.allclose(vol.spacing, phantom.FOV_MM / 48) and vol.modality == "CT"


def test_quality_bench_tiny(gl_ctx, tmp_path):
    vol = phantom.phantom_volume(32)
    res = quality_bench.run({"p32": vol}, ctx=gl_ctx, presets=["CT-Bone"], budgets_pct=[100, 5], size=32,
                            example_pct=5, verbose=False)
    rows = res["cases"][0]["rows"]
    assert [r["budget_pct"] for r in rows] == [100, 5]
    assert rows[0]["ii"]["psnr"] > 40                      # everything at level 0: II ~ full (eq. 4.6)
    assert rows[1]["reduction"] > rows[0]["reduction"]
    for r in rows:
        for m in ("nb", "ii"):
            assert 0 <= r[m]["share_de_gt6"] <= 1 and r[m]["mean_de"] >= 0
    assert Path(quality_bench.plot(res, tmp_path / "q.png")).stat().st_size > 1000
    assert Path(quality_bench.plot_examples(res, tmp_path / "e.png")).stat().st_size > 1000
    assert "CT-Bone" in quality_bench.markdown(res)
    json.dumps(bench_run._clean(quality_bench.strip_examples(res)))


def test_vtk_peer_tiny(tmp_path):
    vol = phantom.phantom_volume(32)
    out = vtk_peer.run_peer(vol, "p32", sizes=[(40, 40)], frames=2, backends=["fragment"],
                            image_path=tmp_path / "peer.png", time_s=120, verbose=False, warmup_s=0.05)
    assert out["mrviewer"]["status"] == "ok", out["mrviewer"]
    assert all(r["warmup_frames"] >= 1 for r in out["mrviewer"]["rows"])    # each case rendered before it was timed
    st = vtk_peer.vtk_status()
    if st["vtk"] is None:
        assert out["vtk"]["vtk"]["status"].startswith("vtk not available")
        return
    v = out["vtk"]["vtk"]
    assert v["status"] == "ok", v
    assert v["first_frame_s"] > 0 and v["sizes"][0]["fps"] > 0
    assert {r["mode"] for r in out["ratios"]} == {"full", "nb", "ii"}
    full = next(c for c in out["compare"] if c["mode"] == "full")
    assert full["silhouette_iou"] > 0.9, full              # the same camera: the pictures line up
    assert abs(full["centroid_offset_px"][0]) < 1 and abs(full["centroid_offset_px"][1]) < 1
    assert (tmp_path / "peer.png").stat().st_size > 1000


def test_vtk_peer_without_vtk(monkeypatch):
    monkeypatch.setattr(vtk_peer, "vtk_status", lambda: {"vtk": None, "pyvista": None, "reason": "vtk not available"})
    out = vtk_peer.run_peer(phantom.phantom_volume(16), "p16", sizes=[(16, 16)], frames=1, modes=["full"],
                            backends=["fragment"], verbose=False, warmup_s=0.05)
    assert out["vtk"]["vtk"]["status"] == "vtk not available"
    assert out["ratios"] == [] and out["mrviewer"]["status"] == "ok"


def test_run_quick(gl_ctx, tmp_path):
    res = bench_run.run(["--quick", "--out", str(tmp_path)], ctx=gl_ctx)
    data = json.loads(Path(res["json_path"]).read_text())
    assert data["gl"]["GL_RENDERER"] and data["machine"]["cpu_count"] and data["packages"]["numpy"]
    assert data["table_5_1"][0]["table_5_1"]["total_s"] > 0
    assert {r["mode"] for r in data["table_5_2"]} == {"nb", "ii", "full"}
    assert data["quality"]["cases"][0]["rows"][0]["nb"]["psnr"]
    assert data["peer"] and data["peer"][0]["mrviewer"]["status"] == "ok"
    md = Path(res["json_path"]).with_suffix(".md").read_text()
    assert "Table 5.1" in md and "Table 5.2" in md
    assert list(tmp_path.glob("quality_budget_quick.png"))


def test_benchmark_scripts_print_their_help():
    """Every benchmark's ``python -m benchmarks.NAME -h`` works (argparse help strings are %-formatted)."""
    import subprocess
    for name in ("run", "render_bench", "preprocess_bench", "quality_bench", "vtk_peer", "phantom", "compare"):
        r = subprocess.run([sys.executable, "-m", f"benchmarks.{name}", "-h"], capture_output=True, text=True,
                           timeout=120, cwd=REPO)
        assert r.returncode == 0 and "usage" in r.stdout, (name, r.stderr[-500:])


def test_compare_exports_a_revision_and_tabulates(tmp_path):
    from benchmarks import compare
    tree = compare.export_rev("HEAD", tmp_path)
    assert (tree / "glsl" / "composite.glsl").is_file() and (tree / "benchmarks" / "render_bench.py").is_file()
    row = {"volume": "v", "backend": "compute", "size": 512, "shading": True, "mode": "ii"}
    text = compare.table({"rows": [dict(row, median_ms=10.0)]},
                         {"rows": [dict(row, median_ms=4.0), dict(row, mode="nb")]})
    assert "| v | compute | 512² | shaded | ii | 10.00 | 4.00 | 2.50 |" in text and "| nb |" not in text


def test_compare_applies_a_patch_to_a_copy_of_the_base(tmp_path, capsys):
    from benchmarks import compare
    base = compare.export_rev("HEAD", tmp_path / "base")
    patch = tmp_path / "p.patch"
    old = (base / "glsl" / "sampling_full.glsl").read_text().splitlines()
    patch.write_text("--- a/glsl/sampling_full.glsl\n+++ b/glsl/sampling_full.glsl\n"
                     f"@@ -1,2 +1,3 @@\n {old[0]}\n+// patched\n {old[1]}\n")
    this = compare.patched_copy(base, patch, tmp_path / "this")
    assert (this / "glsl" / "sampling_full.glsl").read_text().splitlines()[:2] == [old[0], "// patched"]
    assert (base / "glsl" / "sampling_full.glsl").read_text().splitlines() == old   # the base is untouched
    (tmp_path / "bad.patch").write_text(patch.read_text().replace(old[0], "no such line"))
    with pytest.raises(SystemExit) as exit_info:
        compare.patched_copy(base, tmp_path / "bad.patch", tmp_path / "other")
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.patch does not apply" in err[0] and "--base-rev" in err[0]



from benchmarks import ii_paths  # noqa: E402


@pytest.mark.parametrize("level,reach,axis_share", [(0, 0, 1 / 16), (1, 0, 1 / 8), (0, 1, 1 / 8), (2, 1, 1 / 4)])
def test_ii_paths_shell_axes_match_the_shell_volume(level, reach, axis_share):
    """Uniform points: each axis is in the shell (within D of a face) with probability 2 D."""
    rng = np.random.default_rng(7)
    levels = np.full((6, 7, 8), level, np.uint16)
    reaches = np.full((6, 7, 8), reach, np.int64)
    v = rng.uniform(0, 1, size=(400_000, 3)) * np.array([8, 7, 6]) * 16
    counts = np.bincount(ii_paths.shell_axes(v, levels, reaches, 16), minlength=4)
    share = counts / counts.sum()
    s = axis_share
    want = [(1 - s) ** 3, 3 * s * (1 - s) ** 2, 3 * s * s * (1 - s), s ** 3]
    np.testing.assert_allclose(share, want, atol=0.004)


def test_ii_paths_on_a_small_volume(tmp_path, monkeypatch):
    """The emulation runs end to end; samples of a blocky sphere take every path but the corner often."""
    vol = render_bench.synthetic(48)
    monkeypatch.setattr(ii_paths, "load_volume", lambda name, data_dir: vol)
    out = tmp_path / "paths.json"
    assert ii_paths.main(["--volumes", "sphere", "--size", "48", "--out", str(out)]) == 0
    r = json.loads(out.read_text())["rows"][0]
    assert r["iterations"] > 20 and sum(r["lanes"].values()) > 1000
    assert abs(sum(r["lane_share"].values()) - 1) < 1e-9 and abs(sum(r["tap_share"].values()) - 1) < 1e-9
    assert r["lane_share"]["fast"] > 0.3 and r["lane_share"]["face"] > 0.05
    # a warp pays for a path whenever one lane takes it: more warp-steps than lanes see the face path
    assert r["warp_step_share"]["face"] > r["lane_share"]["face"]


def test_view_lod_bench_times_each_call_and_splits_it():
    from benchmarks import view_lod_bench
    rows = view_lod_bench.run(view_lod_bench.volume(64, 40, None, 0.7), 0.02, 2)
    assert [r["call"] for r in rows] == [1, 2]
    for r in rows:
        assert r["seconds"] >= r["metadata_s"] + r["lod_pack_s"] > 0 and r["reduction"] > 1
