"""The command line: snapshot (EGL headless), preprocess, presets, and their error handling."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from mrviewer.cli import main
from mrviewer.errors import InputError
from mrviewer.images import read_image


def run_cli(*args, env=None):
    e = dict(os.environ)
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "mrviewer", *args], capture_output=True, text=True, env=e,
                          timeout=600)


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MRVIEWER_CACHE", str(tmp_path / "cache"))


def test_snapshot_png_of_the_embedded_sample(tmp_path, capsys):
    out = tmp_path / "sample.png"
    assert main(["snapshot", "-o", str(out), "--size", "72x56", "--preset", "CT-Bone"]) == 0
    text = capsys.readouterr().out
    assert "B0(16^3)" in text and "reduction" in text, text       # the LOD report
    assert "render   ii 72x56" in text and " ms " in text, text     # the render time
    img = read_image(out)
    assert img.shape == (56, 72, 4)
    assert img[..., :3].max() > 0.5, "the sample is visible"
    assert np.allclose(img[..., 3], 1.0), "opaque black background by default"
    assert np.allclose(img[0, 0, :3], 0.0)


def test_snapshot_exr_is_float_and_matches_png(tmp_path):
    png, exr = tmp_path / "a.png", tmp_path / "a.exr"
    args = ["--size", "40x40", "--mode", "nb", "--azimuth", "90", "--background", "transparent", "--no-shading"]
    assert main(["snapshot", "-o", str(png), *args]) == 0
    assert main(["snapshot", "-o", str(exr), *args]) == 0
    a, b = read_image(png), read_image(exr)
    assert b.dtype == np.float32 and a.shape == b.shape == (40, 40, 4)
    assert np.abs(a - np.clip(b, 0, 1)).max() <= 0.5 / 255 + 1e-6   # PNG = EXR rounded to 8 bits
    assert b[0, 0, 3] == 0.0, "transparent background"
    assert len(np.unique(np.round(b[..., 3], 5))) > 20, "EXR keeps fractional alpha"


def test_snapshot_full_mode_on_a_real_ct(tmp_path, shared_data):
    out = tmp_path / "head.png"
    r = run_cli("snapshot", str(shared_data / "cptac-gbm_c3n-01192_head_ct"), "-o", str(out), "--mode", "full",
                "--size", "48x48", "--preset", "skin")
    assert r.returncode == 0, r.stderr
    assert out.exists() and read_image(out)[..., :3].max() > 0.3


@pytest.mark.parametrize("args, words", [
    (["--preset", "no-such-preset"], "unknown preset"),
    (["--size", "12"], "WxH"),
    (["--zoom", "0"], "positive"),
    (["--background", "mauve-ish"], "#rrggbb"),
    (["--budget", "-3"], "budget"),
    (["--block", "12"], "power of two"),
])
def test_snapshot_bad_options_one_line_exit_2(tmp_path, args, words):
    out = tmp_path / "x.png"
    r = run_cli("snapshot", "-o", str(out), "--size", "16x16", *args) if "--size" not in args else \
        run_cli("snapshot", "-o", str(out), *args)
    assert r.returncode == 2, r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mrviewer: error:") and words in lines[0], r.stderr
    assert "Traceback" not in r.stderr and not out.exists()


def test_snapshot_output_folder_missing(tmp_path, capsys):
    out = tmp_path / "nowhere" / "x.png"
    assert main(["snapshot", "-o", str(out), "--size", "16x16"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0]
    assert not out.parent.exists()


def test_snapshot_without_egl_says_how_to_install(tmp_path):
    """No usable EGL at all (glvnd finds no vendor): one line naming the Mesa packages, exit 2."""
    out = tmp_path / "x.png"
    r = run_cli("snapshot", "-o", str(out), env={"__EGL_VENDOR_LIBRARY_FILENAMES": str(tmp_path / "none.json"),
                                                 "EGL_PLATFORM": "surfaceless"})
    assert r.returncode == 2, r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "libegl1 libegl-mesa0 libgl1-mesa-dri" in lines[0], r.stderr
    assert not out.exists()


def test_full_texture_over_the_gpu_limit_is_refused(gl_ctx):
    from mrviewer.objects import VolumeRenderObject
    from mrviewer.reading import read_volume, sample_path
    from mrviewer.transfer import load_preset
    obj = VolumeRenderObject(gl_ctx, read_volume(sample_path()), load_preset("bone"))
    try:
        obj.max_texture = 128          # as if the GPU's GL_MAX_3D_TEXTURE_SIZE were 128
        with pytest.raises(InputError, match="3-D texture limit"):
            obj.full_texture()
    finally:
        obj.release()


def test_atlas_budget_capped_to_the_texture_limit():
    from mrviewer.blocking import build_pyramid
    from mrviewer.lod import select_lod
    from mrviewer.transfer import TransferFunction
    vox = np.random.default_rng(0).integers(0, 1000, (64, 64, 64)).astype(np.int16)
    pyr = build_pyramid(vox, 16)
    tf = TransferFunction.from_points("all", [[0, 1, 1, 1, 0.5], [1000, 1, 1, 1, 0.5]])
    levels, report = select_lod(pyr, tf, budget_mb=1000, max_texture=32)
    assert any("capped" in w for w in report.warnings)
    assert max(report.atlas_shape) <= 32 and report.packed_voxels <= 32 ** 3
    assert report.counts[0] < pyr.n_blocks          # some blocks had to go down a level


def test_preprocess_prints_the_thesis_tables_and_hits_the_cache(capsys):
    assert main(["preprocess", "--preset", "bone", "--budget", "2"]) == 0
    first = capsys.readouterr().out
    assert "Table 5.1" in first and "Table 5.2" in first and "miss, written" in first
    assert main(["preprocess", "--preset", "bone", "--budget", "2"]) == 0
    second = capsys.readouterr().out
    assert "cache    hit" in second
    # The same LOD both times.
    assert first.split("Table 5.2")[1] == second.split("Table 5.2")[1]


def test_preprocess_no_cache_writes_nothing(tmp_path, capsys):
    assert main(["preprocess", "--no-cache", "--preset", "skin"]) == 0
    assert "cache    off" in capsys.readouterr().out
    assert not (tmp_path / "cache").exists()


def test_presets_lists_mrviewer_and_slicer_names(capsys):
    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    for name in ("bone", "skin", "dense-bone", "air", "CT-AAA", "CT-Lung", "CT-Muscle", "MR-Default", "CT-Bone"):
        assert name in out
