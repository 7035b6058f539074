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


def test_snapshot_of_a_volume_that_fits_is_full_by_default(tmp_path, capsys):
    """The default budget (auto) holds the sample whole: the default mode is full, and says why."""
    out = tmp_path / "sample.png"
    assert main(["snapshot", "-o", str(out), "--size", "72x56", "--preset", "CT-Bone"]) == 0
    text = capsys.readouterr().out
    assert "mode full: the volume fits the budget" in text and "render   full 72x56" in text, text
    assert "B0(16^3)" not in text, text                            # no LOD: nothing to decide
    assert read_image(out).shape == (56, 72, 4)


def test_snapshot_png_of_the_embedded_sample(tmp_path, capsys):
    out = tmp_path / "sample.png"
    assert main(["snapshot", "-o", str(out), "--size", "72x56", "--preset", "CT-Bone", "--mode", "ii"]) == 0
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
    (["--tf-shift", "nan"], "finite"),
    (["--tf-scale", "0"], "positive"),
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
    from mrviewer.render.volume_object import VolumeRenderObject
    from mrviewer.reading import read_volume, sample_path
    from mrviewer.transfer import load_preset
    obj = VolumeRenderObject.of(gl_ctx, read_volume(sample_path()), load_preset("bone"))
    try:
        obj.max_texture = 128          # as if the GPU's GL_MAX_3D_TEXTURE_SIZE were 128
        with pytest.raises(InputError, match="3-D texture limit"):
            obj.full_texture()
    finally:
        obj.release()


def test_atlas_budget_capped_to_the_texture_limit():
    from mrviewer.preprocess.blocking import build_pyramid
    from mrviewer.preprocess.lod import select_lod
    from mrviewer.transfer import TransferFunction
    vox = np.random.default_rng(0).integers(0, 1000, (64, 64, 64)).astype(np.int16)
    pyr = build_pyramid(vox, 16)
    tf = TransferFunction.from_points("all", [[0, 1, 1, 1, 0.5], [1000, 1, 1, 1, 0.5]])
    levels, report = select_lod(pyr, tf, budget_mb=1000, max_texture=32)
    assert any("capped" in w for w in report.warnings)
    assert max(report.atlas_shape) <= 32 and report.packed_voxels <= 32 ** 3
    assert report.counts[0] < pyr.n_blocks          # some blocks had to go down a level


def test_preprocess_prints_times_and_blocks_per_level_and_hits_the_cache(capsys):
    assert main(["preprocess", "--preset", "bone", "--budget", "2"]) == 0
    first = capsys.readouterr().out
    assert "pre-processing times" in first and "blocks per level" in first and "miss, written" in first
    assert "Table 5" not in first                     # the user's words, not the thesis's
    assert "% of its cells filled" in first           # says what the percentage is of
    assert main(["preprocess", "--preset", "bone", "--budget", "2"]) == 0
    second = capsys.readouterr().out
    assert "cache    hit" in second
    # The same LOD both times.
    assert first.split("blocks per level")[1] == second.split("blocks per level")[1]


def test_preprocess_no_cache_writes_nothing(tmp_path, capsys):
    assert main(["preprocess", "--no-cache", "--preset", "skin"]) == 0
    assert "cache    off" in capsys.readouterr().out
    assert not (tmp_path / "cache").exists()


def test_presets_lists_mrviewer_and_slicer_names(capsys):
    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    for name in ("bone", "skin", "dense-bone", "air", "CT-AAA", "CT-Lung", "CT-Muscle", "MR-Default", "CT-Bone"):
        assert name in out


# --- bad options and outputs found by fuzzing: each one line on stderr, exit 2, before any work ----------------
def _one_line_exit_2(r, words):
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mrviewer: error:") and words in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert "render " not in r.stdout, "refused before rendering"


@pytest.mark.parametrize("where, words", [
    ("existing folder", "is a folder"),
    ("under a file", "does not exist"),
    ("/proc", "cannot write"),
])
def test_snapshot_unwritable_output_refused_before_rendering(tmp_path, where, words):
    if where == "existing folder":
        out = tmp_path / "already.png"
        out.mkdir()
    elif where == "under a file":
        (tmp_path / "file.txt").write_text("x")
        out = tmp_path / "file.txt" / "x.png"
    else:
        out = "/proc/x.png"
    _one_line_exit_2(run_cli("snapshot", "-o", str(out), "--size", "16x16"), words)


def test_snapshot_size_beyond_the_gl_is_refused_before_rendering(tmp_path, gl_ctx):
    """16384^2 is inside llvmpipe's GL_MAX_TEXTURE_SIZE, but its 4 GiB float target is refused
    (framebuffer incomplete); a size past GL_MAX_TEXTURE_SIZE/GL_MAX_VIEWPORT_DIMS is named as such."""
    from mrviewer.render.raycast import max_image_size
    out = tmp_path / "x.png"
    mw, mh = max_image_size(gl_ctx)
    r = run_cli("snapshot", "-o", str(out), "--size", f"{mw + 1}x16")
    _one_line_exit_2(r, "GL_MAX_TEXTURE_SIZE")
    if mw >= 16384 and mh >= 16384 and "llvmpipe" in str(gl_ctx.info.get("GL_RENDERER")):
        r = run_cli("snapshot", "-o", str(out), "--size", "16384x16384")
        _one_line_exit_2(r, "16384x16384")
    assert not out.exists()


@pytest.mark.parametrize("args, words", [
    (["--spacing", "1e300,1e300,1e300"], "--spacing"),
    (["--spacing", "nan,1,1"], "--spacing"),
    (["--azimuth", "nan"], "finite angle"),
    (["--azimuth", "inf"], "finite angle"),
    (["--elevation=-inf"], "finite angle"),
    (["--zoom", "nan"], "positive"),
    (["--step", "inf"], "positive"),
])
def test_nonsense_numbers_refused(tmp_path, args, words):
    src = tmp_path / "v.npy"
    np.save(src, np.zeros((4, 5, 6), np.int16))
    cmd = ["snapshot", str(src), "-o", str(tmp_path / "x.png"), "--size", "16x16"]
    if not any(a.startswith("--spacing") for a in args):
        cmd += ["--spacing", "1,1,1"]
    _one_line_exit_2(run_cli(*cmd, *args), words)


def test_block_sizes_accepted_are_the_ones_that_work(capsys):
    for b in ("1", "3", "256"):
        with pytest.raises(SystemExit) as e:
            main(["preprocess", "--no-cache", "--block", b])
        assert e.value.code == 2
    assert main(["preprocess", "--no-cache", "--block", "128", "--budget", "64"]) == 0
    assert "B0(128^3)" in capsys.readouterr().out


def test_closed_stdout_pipe_is_quiet():
    """``mrviewer presets | true``: the reader is gone before the first write."""
    p = subprocess.Popen([sys.executable, "-m", "mrviewer", "presets"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)
    p.stdout.close()                      # before the child (still importing) writes a byte
    err = p.stderr.read().decode()
    p.wait(timeout=120)
    assert err == "", err
    assert p.returncode == 1


def test_snapshot_says_preset_mode_and_backend(tmp_path, capsys, gl_ctx):
    from mrviewer.render.raycast import choose_backend
    assert main(["snapshot", "-o", str(tmp_path / "a.png"), "--size", "16x16", "--preset", "skin"]) == 0
    out = capsys.readouterr().out
    expect = choose_backend(gl_ctx)
    glsl = "GLSL 4.3" if expect == "compute" else "GLSL 3.3"
    # the default mode of a volume that fits the (auto) budget whole is full
    assert f"preset   skin; mode full; blend composite; backend {expect} ({glsl}) on " in out, out


def test_hu_preset_on_non_hu_data_warns_once_and_default_is_not_hu(tmp_path, capsys):
    src = tmp_path / "mr\x1b[31mlike.npy"        # a control byte in the name is printed escaped
    v = np.zeros((24, 24, 24), np.int16)
    v[6:18, 6:18, 6:18] = 600                    # an MR-like range, no air at -1000
    np.save(src, v)
    base = ["snapshot", str(src), "--spacing", "1,1,1", "--size", "16x16", "-o", str(tmp_path / "a.png")]
    assert main(base + ["--preset", "CT-Bone"]) == 0
    err = [l for l in capsys.readouterr().err.splitlines() if "warning" in l]
    assert len(err) == 1 and "CT-Bone" in err[0] and "HU" in err[0], err
    assert "\x1b" not in err[0] and "mr\\x1b[31mlike.npy" in err[0], err
    assert main(base) == 0
    out, err = capsys.readouterr()
    assert "preset   mr-auto" in out and "HU" not in err


def test_info_names_the_backend_auto_runs_and_works_without_gl(tmp_path):
    r = run_cli("info")
    assert r.returncode == 0 and "render backend: " in r.stdout and " on " in r.stdout, r
    r = run_cli("info", env={"__EGL_VENDOR_LIBRARY_FILENAMES": str(tmp_path / "none.json"),
                             "EGL_PLATFORM": "surfaceless"})
    assert r.returncode == 0, r
    assert "render backend: none (no OpenGL" in r.stdout, r.stdout


def test_huge_size_on_software_gl_gets_a_note(capsys):
    """8192^2 on llvmpipe takes minutes (about 2 s per megapixel on 2 cores): say so first."""
    from mrviewer.cli import note_slow_size

    class Ctx:
        def __init__(self, renderer):
            self.info = {"GL_RENDERER": renderer}

    note_slow_size(Ctx("llvmpipe (LLVM 15.0.6, 256 bits)"), (8192, 8192))
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "8192x8192" in err[0] and "minutes" in err[0]
    note_slow_size(Ctx("llvmpipe (LLVM 15.0.6, 256 bits)"), (1024, 1024))
    note_slow_size(Ctx("NVIDIA H100 80GB HBM3/PCIe/SSE2"), (8192, 8192))
    assert capsys.readouterr().err == ""


def test_cache_info_and_clear(tmp_path, capsys, monkeypatch):
    folder = tmp_path / "cache"                       # the autouse fixture's MRVIEWER_CACHE
    assert main(["cache", "info"]) == 0
    assert "entries  0" in capsys.readouterr().out
    assert main(["preprocess", "--preset", "bone", "--budget", "2"]) == 0
    capsys.readouterr()
    assert main(["cache", "info"]) == 0
    out = capsys.readouterr().out
    assert str(folder) in out and "entries  1" in out and "limit" in out, out
    assert main(["cache", "clear"]) == 0
    assert "removed 1 cache entry" in capsys.readouterr().out
    assert not list(folder.glob("*.npz"))
    monkeypatch.setenv("MRVIEWER_CACHE_MAX_GB", "lots")
    assert main(["cache", "info"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "MRVIEWER_CACHE_MAX_GB" in err[0]


def test_preprocess_says_when_the_cache_write_failed(tmp_path, capsys, monkeypatch):
    (tmp_path / "file").write_text("x")
    monkeypatch.setenv("MRVIEWER_CACHE", str(tmp_path / "file" / "cache"))   # under a file: unwritable, even for root
    assert main(["preprocess", "--preset", "bone", "--budget", "2"]) == 0
    out = capsys.readouterr().out
    assert "cache    miss, not written: " in out and "written (" not in out, out


def test_snapshot_tf_shift_and_scale(tmp_path, capsys):
    """--tf-shift moves the preset's ramps (the report names it); far enough, nothing is visible."""
    base, moved, gone = (tmp_path / f"{n}.png" for n in ("base", "moved", "gone"))
    common = ["--size", "48x48", "--preset", "CT-Bone"]
    assert main(["snapshot", "-o", str(base), *common]) == 0
    assert main(["snapshot", "-o", str(moved), *common, "--tf-shift", "300", "--tf-scale", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "CT-Bone (shift +300, scale 0.5)" in out
    a, b = read_image(base), read_image(moved)
    assert np.abs(a[..., :3] - b[..., :3]).mean() > 0.01          # a different picture
    assert main(["snapshot", "-o", str(gone), *common, "--tf-shift", "20000"]) == 0
    g = read_image(gone)
    assert g[..., :3].max() == 0.0                                 # every ramp beyond the data: black
