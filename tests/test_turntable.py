"""Turntable (mrviewer.turntable, ``snapshot --turntable N``): the cameras, the frames against single
renders (PNG folder: exactly; H.264 mp4: within what yuv420p compression changes), odd sizes, nothing
left behind on failure, and the CLI's checks before any rendering."""
from __future__ import annotations

import numpy as np
import pytest

from mrviewer.camera import Camera
from mrviewer.cli import main
from mrviewer.errors import InputError
from mrviewer.images import read_image, to_uint8
from mrviewer.render.raycast import RayCaster, RenderSettings
from mrviewer.render.volume_object import MultiResolutionObject
from mrviewer.transfer.model import TransferFunction
from mrviewer.turntable import FRAME_NAME, check_frames, check_output, turntable, turntable_cameras, video_frame
from tests.phantoms import asymmetric_phantom
from mrviewer.preprocess.request import PreprocessRequest
from mrviewer.preprocess.lod.strategy import View

SIZE = (32, 32)
START = Camera(azimuth=10, elevation=20, zoom=1.2)
SETTINGS = RenderSettings(mode="ii")
#: Body faint grey, the markers red to blue: colour edges that yuv420p's chroma subsampling blurs.
TF = TransferFunction.from_points("tt", [[0, 0, 0, 0, 0], [50, 0.8, 0.8, 0.8, 0.0], [150, 0.8, 0.8, 0.8, 0.05],
                                         [250, 1, 0, 0, 0.5], [1000, 0, 0, 1, 1]], modality="OT")


def make_object(ctx, vol, camera):
    """A multi-resolution object with the ``view`` LOD chosen for ``camera`` (a small budget: levels vary)."""
    request = PreprocessRequest(strategy="view", view=View.of(camera, vol, SIZE), block_size=8, use_cache=False,
                                progress=False)
    return MultiResolutionObject.of(ctx, vol, TF, request, budget_mb=0.02, camera=camera)


@pytest.fixture(scope="module")
def singles(gl_ctx):
    """Frame k rendered on its own: a fresh object whose LOD is chosen for camera k, one render."""
    vol = asymmetric_phantom()
    out = []
    with RayCaster(gl_ctx) as rc:
        for cam in turntable_cameras(START, 3):
            with make_object(gl_ctx, vol, cam) as obj:
                out.append(rc.render(obj, cam, SIZE, SETTINGS))
    return vol, out


def test_cameras_go_round_from_the_start_azimuth():
    cams = turntable_cameras(Camera(azimuth=-30, elevation=25, zoom=2.0, pan=(0.1, 0.0)), 8)
    assert [c.azimuth for c in cams] == pytest.approx([-30 + 45 * k for k in range(8)])
    assert all(c.elevation == 25 and c.zoom == 2.0 and c.pan == (0.1, 0.0) for c in cams)


@pytest.mark.parametrize("n", [0, 3601, "1.5", "x", -2])
def test_bad_frame_counts_are_refused(n):
    with pytest.raises(InputError, match="--turntable"):
        check_frames(n)
    assert check_frames("36") == 36 and check_frames(1) == 1 and check_frames(3600) == 3600


def test_png_folder_frames_equal_single_renders_exactly(gl_ctx, singles, tmp_path):
    vol, refs = singles
    out = tmp_path / "spin"
    repacks = []

    def note_repack(img, cam):
        repacks.append(dict(obj.last_repack))
        return img
    with RayCaster(gl_ctx) as rc, make_object(gl_ctx, vol, START) as obj:
        stats = turntable(rc, obj, START, 3, out, SIZE, SETTINGS, decorate=note_repack, progress=False)
        assert not obj.incremental                        # restored after the turntable
    assert sorted(p.name for p in out.iterdir()) == [FRAME_NAME.format(k) for k in range(3)]
    assert len(stats.relod_seconds) == 3                  # the view LOD chosen again for every frame
    # frames 1 and 2 re-packed incrementally (about 110 of 122 visible blocks written), and still exact
    assert all(r["incremental"] for r in repacks) and min(r["written"] for r in repacks[1:]) > 0
    for k, ref in enumerate(refs):
        assert np.array_equal(to_uint8(read_image(out / FRAME_NAME.format(k))), to_uint8(ref)), k
    assert [p.name for p in tmp_path.iterdir()] == ["spin"]   # no temporary folder left


def luma(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])


def read_video(path):
    import imageio_ffmpeg
    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    return (w, h), [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in gen]


def test_mp4_frames_match_single_renders_within_yuv420_compression(gl_ctx, singles, tmp_path):
    vol, refs = singles
    out = tmp_path / "spin.mp4"
    with RayCaster(gl_ctx) as rc, make_object(gl_ctx, vol, START) as obj:
        turntable(rc, obj, START, 3, out, SIZE, SETTINGS, progress=False)
    size, frames = read_video(out)
    assert size == SIZE and len(frames) == 3
    expected = [luma(video_frame(r, SETTINGS.background)) for r in refs]
    # H.264 at quality 8 in yuv420p, 32x32: the luma of frame k is within 8.4-10.1 levels (of 255) of
    # render k, measured (chroma at half resolution smears the red/blue edges; RGB differs by up to 67);
    # the other renders differ from it by 61-79. 16 allowed, and frame k must be closest to render k.
    for k, f in enumerate(frames):
        err = [np.abs(luma(f) - e).max() for e in expected]
        assert err[k] <= 16, (k, err)
        assert int(np.argmin(err)) == k, (k, err)
    assert [p.name for p in tmp_path.iterdir()] == ["spin.mp4"]


def test_odd_size_is_padded_to_even_for_yuv420(gl_ctx, tmp_path):
    vol = asymmetric_phantom()
    out = tmp_path / "odd.mp4"
    with RayCaster(gl_ctx) as rc, make_object(gl_ctx, vol, START) as obj:
        turntable(rc, obj, START, 1, out, (33, 31), SETTINGS, progress=False)
        ref = video_frame(rc.render(obj, START, (33, 31), SETTINGS), SETTINGS.background)
    assert ref.shape == (32, 34, 3)
    assert np.array_equal(ref[:31, 33], ref[:31, 32]) and np.array_equal(ref[31], ref[30])   # edge copies
    size, frames = read_video(out)
    assert size == (34, 32) and len(frames) == 1
    assert np.abs(luma(frames[0]) - luma(ref)).max() <= 16       # as above


@pytest.mark.parametrize("name", ["spin.mp4", "spin"])
def test_a_failing_frame_leaves_nothing_behind(gl_ctx, tmp_path, name):
    vol = asymmetric_phantom()

    def decorate(img, cam):
        if cam.azimuth > START.azimuth + 100:             # the second of three frames
            raise RuntimeError("disk on fire")
        return img
    with RayCaster(gl_ctx) as rc, make_object(gl_ctx, vol, START) as obj:
        with pytest.raises(RuntimeError, match="disk on fire"):
            turntable(rc, obj, START, 3, tmp_path / name, SIZE, SETTINGS, decorate=decorate, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_output_checks(tmp_path):
    assert check_output(tmp_path / "a.mp4") == (tmp_path / "a.mp4", "video")
    assert check_output(tmp_path / "frames") == (tmp_path / "frames", "frames")
    assert check_output(tmp_path) == (tmp_path, "frames")            # an empty folder
    (tmp_path / "x.txt").write_text("x")
    for bad, words in ((tmp_path, "not empty"), (tmp_path / "a.gif", ".mp4 or as a folder"),
                       (tmp_path / "no" / "a.mp4", "does not exist"), (tmp_path / "x.txt", ".mp4 or as a folder")):
        with pytest.raises(InputError, match=words):
            check_output(bad)


@pytest.mark.parametrize("args, words", [
    (["--turntable", "0", "-o", "spin.mp4"], "from 1 to 3600"),
    (["--turntable", "3601", "-o", "spin.mp4"], "from 1 to 3600"),
    (["--turntable", "ten", "-o", "spin.mp4"], "from 1 to 3600"),
    (["--turntable", "3", "-o", "spin.gif"], ".mp4 or as a folder of PNGs"),
])
def test_cli_bad_turntable_is_one_line_exit_2(tmp_path, capsys, monkeypatch, args, words):
    monkeypatch.chdir(tmp_path)
    try:
        rc = main(["snapshot", "--size", "16x16", *args])
    except SystemExit as exc:                             # argparse's own error exit
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mrviewer: error:") and words in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_cli_turntable_with_labels_and_colorbar(tmp_path, capsys, gl_ctx):
    from mrviewer.colorbar import legend_size
    out = tmp_path / "frames"
    assert main(["snapshot", "-o", str(out), "--size", "40x40", "--turntable", "2", "--labels", "--colorbar",
                 "--preset", "bone", "--budget", "2"]) == 0
    assert "turntable 2 frames" in capsys.readouterr().out
    lw, lh = legend_size(40)
    frames = [read_image(out / FRAME_NAME.format(k)) for k in range(2)]
    assert all(f.shape == (40 + lh, lw, 4) for f in frames)
    assert not np.array_equal(frames[0][:40], frames[1][:40])        # the volume turned
    assert np.array_equal(frames[0][40:], frames[1][40:])            # the legend did not
