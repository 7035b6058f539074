"""The desktop viewer, ``mrviewer view``: a real window under Xvfb, real screenshots from the X server.

The viewer runs in a subprocess on the embedded sample CT, driven by ``--script`` (actions that
call the same handlers as the window's mouse and key callbacks) and, for one drag and one key,
by real X input through xdotool (XTEST). At each ``pause`` the viewer prints its window id and
state and waits; the test then takes a screenshot of the window with ``xwd`` (the X server's
pixels, not an offscreen buffer) and checks them. Xvfb, xwd (x11-apps) and xdotool are Debian
packages that ``.ci/run`` installs; without them these tests fail, they never skip.
"""
from __future__ import annotations

import json
import os
import queue
import re
import shutil
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.xvfb

REPO = Path(__file__).resolve().parents[1]
BACKGROUND = (0.2, 0.3, 0.4)
BG8 = np.array([round(c * 255) for c in BACKGROUND])


def _need(tool: str, package: str) -> str:
    exe = shutil.which(tool)
    if exe is None:
        pytest.fail(f"{tool} is not installed: the viewer tests need it (Debian: apt-get install {package}; "
                    f".ci/run installs it when missing)", pytrace=False)
    return exe


def read_xwd(path) -> np.ndarray:
    """An XWD file (``xwd`` output, ZPixmap, 24/32-bit TrueColor) as (H, W, 3) uint8."""
    b = Path(path).read_bytes()
    h = struct.unpack(">25I", b[:100])
    header_size, _, fmt, depth, width, height = h[:6]
    byte_order, bits_per_pixel, bytes_per_line = h[7], h[11], h[12]
    red_mask, green_mask, blue_mask = h[14], h[15], h[16]
    ncolors = h[19]
    assert fmt == 2 and bits_per_pixel == 32, f"unexpected XWD format {fmt}, {bits_per_pixel} bpp"
    offset = header_size + 12 * ncolors
    raw = np.frombuffer(b, dtype="<u4" if byte_order == 0 else ">u4", count=height * bytes_per_line // 4,
                        offset=offset).reshape(height, bytes_per_line // 4)[:, :width]

    def channel(mask):
        shift = (mask & -mask).bit_length() - 1
        return ((raw & mask) >> shift).astype(np.uint8)

    return np.stack([channel(red_mask), channel(green_mask), channel(blue_mask)], axis=-1)


@pytest.fixture(scope="module")
def xvfb():
    """A private X server (Xvfb picks a free display number itself with -displayfd)."""
    exe = _need("Xvfb", "xvfb")
    proc = subprocess.Popen([exe, "-displayfd", "1", "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = [None]
    t = threading.Thread(target=lambda: line.__setitem__(0, proc.stdout.readline()), daemon=True)
    t.start()
    t.join(20)
    if not line[0] or not line[0].strip().isdigit():
        proc.kill()
        why = proc.stderr.read() if proc.poll() is not None else "no display number in 20 s"
        pytest.fail(f"Xvfb did not start: {why}", pytrace=False)
    display = f":{line[0].strip()}"
    yield display
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(extra)
    return env


def test_view_without_display_is_one_line_exit_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mrviewer", "view"], cwd=tmp_path, env=_env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("mrviewer: error: no display") and "mrviewer snapshot" in lines[0], lines[0]
    assert r.stdout == ""


def test_view_bad_script_is_one_line_exit_2(tmp_path, xvfb):
    bad = tmp_path / "bad.json"
    bad.write_text('[{"spin": 3}]')
    r = subprocess.run([sys.executable, "-m", "mrviewer", "view", "--script", str(bad)], cwd=tmp_path,
                       env=_env(DISPLAY=xvfb), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "action 0" in r.stderr


def test_open_window_falls_back_to_the_next_gl_version(tmp_path, xvfb):
    """The window asks for GL 4.3 first where the backend may be compute; a version the GL cannot
    give (9.9 here) falls through to the next one, and none left is one clear error."""
    code = ("import sys\n"
            "from mrviewer.viewer import open_window, window_gl_versions\n"
            "from mrviewer.errors import GLUnavailableError\n"
            "assert window_gl_versions('auto') == ((4, 3), (3, 3)) and window_gl_versions('compute') == ((4, 3),)\n"
            "assert window_gl_versions('fragment') == ((3, 3),)\n"
            "w = open_window((64, 48), 't', ((9, 9), (3, 3)))\n"
            "print('version', w.ctx.version_code, flush=True)\n"
            "w.close(); w.destroy()\n"
            "try:\n"
            "    open_window((64, 48), 't', ((9, 9),))\n"
            "except GLUnavailableError as exc:\n"
            "    print('error', exc, flush=True)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_env(DISPLAY=xvfb), capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 2 and lines[0].startswith("version ") and int(lines[0].split()[1]) >= 330, r.stdout
    assert lines[1].startswith("error cannot open an OpenGL 9.9 window on ") and "9.9: " in lines[1], lines[1]
    assert "mrviewer snapshot" in lines[1]


class _Viewer:
    """The viewer subprocess: its stdout lines through a queue, stdin to resume a pause."""

    def __init__(self, args, display, cwd):
        self.err = open(cwd / "viewer.stderr", "w+")
        self.proc = subprocess.Popen([sys.executable, "-m", "mrviewer", "view", *args], cwd=cwd,
                                     env=_env(DISPLAY=display, MRVIEWER_CACHE=str(cwd / "cache")),
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.err, text=True)
        self.lines = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()
        self.out = []

    def _pump(self):
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def next_line(self, timeout=90.0) -> str:
        try:
            line = self.lines.get(timeout=timeout)
        except queue.Empty:
            line = None
        if line is None:
            self.err.seek(0)
            pytest.fail(f"viewer stopped or hung; stdout so far:\n{''.join(self.out)}\n"
                        f"stderr:\n{self.err.read()[-3000:]}", pytrace=False)
        self.out.append(line)
        return line

    def resume(self):
        self.proc.stdin.write("\n")
        self.proc.stdin.flush()

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        self.err.close()


def _diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.float32) - b.astype(np.float32)).mean())


@pytest.mark.slow
def test_viewer_under_xvfb(tmp_path, xvfb):
    xwd = _need("xwd", "x11-apps")
    xdotool = _need("xdotool", "xdotool")
    display_env = _env(DISPLAY=xvfb)
    shot = tmp_path / "volume.png"
    winshot = tmp_path / "window_gl.png"
    script = [
        {"pause": "bone"},                       # initial: CT-Bone, ii, refined
        {"preset": "skin"}, {"pause": "skin"},
        {"rotate": [60, 0]}, {"pause": "rotated"},
        {"mode": "nb"}, {"pause": "nb"},
        # the test sends a real X drag and key "3" here (xdotool), handled in these frames:
        {"frames": 4}, {"pause": "xinput"},
        {"mode": "nb"}, {"pause": "nb2"},
        {"budget": 0.5}, {"pause": "budget"},
        # the test clicks into the TF editor here (xdotool): a new opacity point
        {"frames": 4}, {"pause": "tf_click"},
        {"tf_drag": [[-750.0, 0.0], [-700.0, 0.06]]}, {"pause": "tf_drag"},
        {"screenshot": str(shot)}, {"screenshot_window": str(winshot)},
        {"zoom": 2}, {"pan": [20, 0]}, {"reset": True}, {"settle": True}, {"print": "end"},
        {"quit": True},
    ]
    (tmp_path / "script.json").write_text(json.dumps(script))
    t0 = time.perf_counter()
    v = _Viewer(["--size", "640x480", "--mode", "ii", "--background", ",".join(map(str, BACKGROUND)),
                 "--script", "script.json"],
                xvfb, tmp_path)
    shots, states = {}, {}
    try:
        while True:
            line = v.next_line()
            if "GL resources released" in line:
                break
            m = re.match(r"mrviewer: script: state end (.*)$", line.strip())
            if m:
                states["end"] = json.loads(m.group(1))
            m = re.match(r"mrviewer: script: paused (\S+) window=(0x[0-9a-f]+) state=(.*)$", line.strip())
            if not m:
                continue
            tag, wid, state = m.group(1), m.group(2), json.loads(m.group(3))
            out = tmp_path / f"{tag}.xwd"
            subprocess.run([xwd, "-silent", "-id", wid, "-out", str(out)], env=display_env, check=True, timeout=30)
            shots[tag], states[tag] = read_xwd(out), state
            if tag == "nb":
                # real X input: a 100-pixel left drag in the render area, then key "3" (mode full)
                subprocess.run([xdotool, "mousemove", "--window", wid, "200", "240", "mousedown", "1",
                                "mousemove", "--window", wid, "150", "240", "mousemove", "--window", wid, "100", "240",
                                "mouseup", "1", "key", "3"], env=display_env, check=True, timeout=30)
            if tag == "budget":
                # real X input: a click into the TF editor's plot at -850 HU, opacity 0.7
                x0, y0, w, h = state["tf_canvas"]["rect"]
                lo, hi = state["tf_canvas"]["range"]
                x = int(round(x0 + (-850.0 - lo) / (hi - lo) * w))
                y = int(round(y0 + 0.3 * h))
                assert y < 478, "the TF editor's plot is below the window"
                subprocess.run([xdotool, "mousemove", "--window", wid, str(x), str(y), "click", "1",
                                "mousemove", "--window", wid, "100", "100"], env=display_env, check=True, timeout=30)
            v.resume()
        assert v.proc.wait(30) == 0
    finally:
        v.close()
    elapsed = time.perf_counter() - t0

    from mrviewer.images import read_image, write_image
    for tag, img in shots.items():              # kept beside the test's tmp_path for a person to look at
        write_image(tmp_path / f"{tag}.png", img.astype(np.float32) / 255.0)
    bone = shots["bone"]
    assert bone.shape == (480, 640, 3), bone.shape
    # no --backend: auto, the fragment pass on software GL or GL < 4.3, else the compute shader
    st = states["bone"]
    soft = "llvmpipe" in st["gl_renderer"].lower() or "softpipe" in st["gl_renderer"].lower()
    assert st["backend"] == ("fragment" if soft or st["gl_version"] < 430 else "compute"), st
    assert st["backend_label"] == {"fragment": "fragment (GLSL 3.3)", "compute": "compute (GLSL 4.3)"}[st["backend"]]
    area_w = states["bone"]["area_px"][0]
    assert 300 <= area_w < 640 and states["bone"]["panel_px"] == 640 - area_w

    def area(img):
        return img[:, :area_w]

    # the volume is visible: a good part of the render area is not the background
    for tag in ("bone", "skin", "rotated", "xinput", "budget"):
        fg = np.abs(area(shots[tag]).astype(int) - BG8).max(axis=-1) > 40
        assert 0.08 < fg.mean() < 0.9, (tag, fg.mean())
    # the panel is there: imgui's dark window background with light text, not the clear colour
    panel = shots["bone"][:, area_w + 2:]
    near_bg = (np.abs(panel.astype(int) - BG8).max(axis=-1) < 12).mean()
    text = (panel.min(axis=-1) > 200).mean()
    dark = (panel.max(axis=-1) < 40).mean()
    assert near_bg < 0.05 and text > 0.005 and dark > 0.3, (near_bg, text, dark)
    # the image changes with the preset and with the rotation (measured: 7.5 and 7.9 grey levels)
    assert states["skin"]["preset"] == "skin" and states["bone"]["preset"] == "CT-Bone"
    assert _diff(area(shots["bone"]), area(shots["skin"])) > 2.5
    assert states["rotated"]["camera"][0] == pytest.approx(60.0)
    assert _diff(area(shots["skin"]), area(shots["rotated"])) > 2.5
    # mode switch: the refined image is made in that mode at the full step
    assert states["rotated"]["refined"].startswith("ii ") and "step 0.5" in states["rotated"]["refined"]
    assert states["nb"]["mode"] == "nb" and states["nb"]["refined"].startswith("nb ")
    # real X input: the drag orbited by 100 px x 0.4 deg/px, the key switched to full
    assert states["xinput"]["camera"][0] == pytest.approx(100.0, abs=0.5)
    assert states["xinput"]["mode"] == "full" and states["xinput"]["refined"].startswith("full ")
    assert _diff(area(shots["nb"]), area(shots["xinput"])) > 2.5
    # budget: re-packed with lower levels under 0.5 MB (the sample needs about 5 MB at level 0)
    b = states["budget"]
    assert b["budget_mb"] == 0.5 and b["atlas_mb"] <= 0.5 and sum(b["blocks_per_level"][1:]) > 0
    assert b["reduction"] > states["nb2"]["reduction"] and b["last_repack_s"] is not None
    assert _diff(area(shots["nb2"]), area(shots["budget"])) > 0.5
    # TF editor: a real click added an opacity point (re-packed), a scripted drag another one
    assert states["tf_click"]["tf_points"] == b["tf_points"] + 1, states["tf_click"]
    assert states["tf_click"]["preset"] == "skin (edited)"
    assert states["tf_click"]["invisible"] < b["invisible"]      # -850 HU now shows: air blocks are visible
    assert _diff(area(shots["budget"]), area(shots["tf_click"])) > 2.5
    assert states["tf_drag"]["tf_points"] == b["tf_points"] + 2
    assert _diff(area(shots["tf_click"]), area(shots["tf_drag"])) > 0.2
    # reset view
    assert states["end"]["camera"] == [0.0, 0.0, 1.0, [0.0, 0.0]]
    # the PNG keys' code paths
    vol = read_image(shot)
    assert vol.shape[:2] == (480, area_w)
    win = read_image(winshot)
    assert win.shape[:2] == (480, 640)
    assert elapsed < 120, elapsed


def _run_script(args, script, display, cwd, on_pause=None):
    """Run the viewer on ``script`` (written to cwd/script.json); at each pause an xwd screenshot.

    Returns ({tag: (H, W, 3) uint8}, {tag: state}, stdout lines); ``on_pause(tag, wid, state)``
    runs while the viewer waits."""
    xwd = _need("xwd", "x11-apps")
    (cwd / "script.json").write_text(json.dumps(script))
    v = _Viewer([*args, "--script", "script.json"], display, cwd)
    shots, states = {}, {}
    try:
        while True:
            line = v.next_line().strip()
            if "GL resources released" in line:
                break
            m = re.match(r"mrviewer: script: state (\S+) (.*)$", line)
            if m:
                states[m.group(1)] = json.loads(m.group(2))
            m = re.match(r"mrviewer: script: paused (\S+) window=(0x[0-9a-f]+) state=(.*)$", line)
            if not m:
                continue
            tag, wid, state = m.group(1), m.group(2), json.loads(m.group(3))
            out = cwd / f"{tag}.xwd"
            subprocess.run([xwd, "-silent", "-id", wid, "-out", str(out)], env=_env(DISPLAY=display), check=True,
                           timeout=30)
            shots[tag], states[tag] = read_xwd(out), state
            if on_pause is not None:
                on_pause(tag, wid, state)
            v.resume()
        assert v.proc.wait(30) == 0
    finally:
        v.close()
    from mrviewer.images import write_image
    for tag, img in shots.items():              # kept in cwd for a person to look at
        write_image(cwd / f"{tag}.png", img.astype(np.float32) / 255.0)
    return shots, states, v.out


@pytest.mark.slow
def test_viewer_compute_backend_matches_fragment(tmp_path, xvfb):
    """``--backend compute`` (the compute shader into an image, copied into the viewer's targets,
    refined in strips) shows the fragment backend's picture; the panel says which one runs."""
    script = [{"rotate": [30, 10]}, {"pause": "view"}, {"quit": True}]
    shots, states = {}, {}
    for backend in ("fragment", "compute"):
        cwd = tmp_path / backend
        cwd.mkdir()
        sh, st, _ = _run_script(["--size", "480x360", "--mode", "ii", "--background", ",".join(map(str, BACKGROUND)),
                                 "--backend", backend], script, xvfb, cwd)
        shots[backend], states[backend] = sh["view"], st["view"]
    for backend, st in states.items():
        assert st["backend"] == backend, st
        assert st["backend_label"] == f"{backend} (GLSL {'4.3' if backend == 'compute' else '3.3'})"
        assert st["camera"][:2] == [pytest.approx(30.0), pytest.approx(10.0)]
        # refined in strips (the first refine starts with 16 rows): the compute path's scissored dispatches
        assert st["refined"].startswith("ii ") and int(re.search(r"in (\d+) strip", st["refined"]).group(1)) >= 2, st
    assert states["compute"]["gl_version"] >= 430
    same = ("camera", "area_px", "blocks_per_level", "invisible", "reduction", "atlas_mb", "mode", "step", "shading")
    assert {k: states["fragment"][k] for k in same} == {k: states["compute"][k] for k in same}, states
    aw = states["fragment"]["area_px"][0]
    a, b = shots["fragment"][:, :aw].astype(int), shots["compute"][:, :aw].astype(int)
    fg = np.abs(a - BG8).max(axis=-1) > 40
    assert 0.08 < fg.mean() < 0.9, fg.mean()                  # the head is in the picture
    # the two backends' floats differ in the last bits (<= 1/255 in test_render; 1.2e-4 measured
    # on llvmpipe), so an 8-bit value may round the other way: at most 1 level, on few pixels
    # (measured: 29 of 187200 channels at 390x480, 0.015 %; bound 0.5 %)
    d = np.abs(a - b)
    assert d.max() <= 1 and (d > 0).mean() < 0.005, (d.max(), (d > 0).mean(), (d > 1).mean(), states)


@pytest.mark.slow
def test_script_screenshots_go_to_screenshot_dir(tmp_path, xvfb):
    """A relative path in a script's screenshot actions is inside --screenshot-dir (sub-folders
    made), an absolute one stays as given; key s names its file in --screenshot-dir too."""
    cwd, shots_dir, elsewhere = tmp_path / "cwd", tmp_path / "shots", tmp_path / "elsewhere"
    for d in (cwd, shots_dir, elsewhere):
        d.mkdir()
    script = [{"settle": True}, {"screenshot": "vol.png"}, {"screenshot": "sub/dir/vol2.png"},
              {"screenshot_window": "win.png"}, {"screenshot": str(elsewhere / "vol3.png")},
              {"screenshot_window": str(elsewhere / "win3.png")}, {"key": "s"}, {"frames": 2}, {"quit": True}]
    _, _, out = _run_script(["--size", "400x300", "--mode", "nb", "--screenshot-dir", str(shots_dir)],
                            script, xvfb, cwd)
    wrote = [line.split("mrviewer: wrote ", 1)[1].strip() for line in out if line.startswith("mrviewer: wrote ")]
    expected = [shots_dir / "vol.png", shots_dir / "sub" / "dir" / "vol2.png", shots_dir / "win.png",
                elsewhere / "vol3.png", elsewhere / "win3.png"]
    assert [Path(w) for w in wrote[:5]] == expected, wrote
    assert len(wrote) == 6 and Path(wrote[5]).parent == shots_dir, wrote        # key s
    assert re.fullmatch(r"mrviewer-head_ct_small-volume-\d{8}-\d{6}\.png", Path(wrote[5]).name), wrote[5]
    from mrviewer.images import read_image
    vols = [read_image(p) for p in (expected[0], expected[1], expected[3], Path(wrote[5]))]
    assert vols[0].shape[:2] == (300, 400 - 250)                  # the render area (the panel is 250 px)
    for img in vols[1:]:
        assert np.array_equal(img, vols[0])                       # the same settled view each time
    for p in (expected[2], expected[4]):
        assert read_image(p).shape[:2] == (300, 400)
    # nothing landed in the working folder
    assert sorted(p.name for p in cwd.iterdir() if p.suffix == ".png") == [], list(cwd.iterdir())


def test_imgui_overflow_measures_what_does_not_fit():
    """The panel-fit measure (imgui's layout extent against the content width) sees a line that
    is cut off and passes wrapped text, flowed buttons and label-sized widgets."""
    from imgui_bundle import imgui
    from mrviewer.viewer.panel import button_w, flow, imgui_overflow, room_for_label, wrapped
    ctx = imgui.create_context()
    try:
        io = imgui.get_io()
        io.set_ini_filename("")
        io.display_size = imgui.ImVec2(800, 600)
        io.delta_time = 1 / 60
        io.fonts.get_tex_data_as_rgba32()
        long_line = "reduction 6.9:1   atlas 1.0 MB (100 %)   64x64x128 texels"
        results = {}
        for frame in range(2):                    # imgui lays a window out fully from its second frame
            imgui.new_frame()
            imgui.set_next_window_pos(imgui.ImVec2(512, 0))
            imgui.set_next_window_size(imgui.ImVec2(288, 600))
            imgui.begin("panel", None, imgui.WindowFlags_.no_saved_settings)
            wrapped(long_line)
            wrapped("a_file_name_without_any_space_that_is_longer_than_the_panel.nii.gz")
            for k, label in enumerate(("reset (r)", "PNG (s)", "window (S)", "quit (q)")):
                if k:
                    flow(button_w(label))
                imgui.button(label)
            room_for_label("preset")
            imgui.slider_float("preset", 0.5, 0.0, 1.0)
            results["fits"] = imgui_overflow()
            imgui.text(long_line)                     # one line, cut off at the panel's edge
            results["cut"] = imgui_overflow()
            imgui.end()
            imgui.render()
        over, widest, content = results["fits"]
        assert content == pytest.approx(288 - 2 * imgui.get_style().window_padding.x)
        assert -0.5 < over <= 0.0, results                   # the slider and its label reach the edge
        over, widest, content = results["cut"]
        assert over == pytest.approx(imgui.calc_text_size(long_line).x - content, abs=1.0), results
        assert over > 100
    finally:
        imgui.destroy_context(ctx)


@pytest.mark.slow
def test_panel_text_fits_at_800px(tmp_path, xvfb):
    """At a window width of 800 px no line of the panel reaches past its content width, in any frame:
    with a long file name, the Keys section open, an opacity and a colour point selected, after a
    re-pack, while refining."""
    from mrviewer.reading import sample_path
    src = sample_path()
    name = "cptac-gbm_c3n-01192_head_ct_series_3_thin_bone_kernel_1mm.nii.gz"
    shutil.copyfile(src, tmp_path / name)
    script = [{"pause": "start"}, {"keys_help": True}, {"tf_drag": [[-750.0, 0.0], [-700.0, 0.06]]},
              {"pause": "opacity_point"}, {"tf_target": "color"}, {"tf_add": [500.0, 0.0]}, {"pause": "colour_point"},
              {"budget": 1}, {"pause": "repacked"}, {"rotate": [-40, 20]}, {"frames": 3}, {"print": "moved"},
              {"pause": "end"}, {"quit": True}]
    shots, states, _ = _run_script([name, "--size", "800x600", "--mode", "nb"], script, xvfb, tmp_path)
    assert shots["start"].shape == (600, 800, 3)
    assert states["start"]["panel_px"] == 288                   # 0.36 x 800
    for tag in ("start", "opacity_point", "colour_point", "repacked", "moved", "end"):
        fit = states[tag]["panel_fit"]
        # the measure is live: the content width is the panel less padding and scrollbar, and the
        # widgets that fill the width (progress bar, sliders with their labels) reach its edge
        assert 230 < fit["content_px"] < 288 and fit["widest_px"] >= fit["content_px"] - 0.5, (tag, fit)
        # imgui lays items out at whole pixels; less than half a pixel past the edge is no cut
        assert fit["overflow_px"] < 0.5 and fit["section"] is None, (tag, fit)
    worst = states["end"]["panel_fit_worst"]
    assert worst["overflow_px"] < 0.5 and worst["section"] is None, worst     # every frame, not only these


# --------------------------------------------------------------------------------------------
# headless parts of the viewer: RayCaster.draw, incremental re-packing, the TF editor's model
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sample():
    from mrviewer.reading import read_volume, sample_path
    return read_volume(sample_path())


@pytest.mark.parametrize("backend", ["fragment", "compute"])
def test_draw_into_framebuffer_matches_render(gl_ctx, sample, backend):
    """RayCaster.draw (the window path) gives render()'s image, also when refined in scissored strips
    and placed at an offset viewport; the compute backend casts into its image and copies it over."""
    from mrviewer.camera import Camera
    from mrviewer.preprocess.request import PreprocessRequest
    from mrviewer.render.volume_object import MultiResolutionObject
    from mrviewer.render.raycast import RayCaster
    from mrviewer.transfer import load_preset
    if backend == "compute":
        assert gl_ctx.version_code >= 430, f"GL {gl_ctx.version_code} < 4.3: the compute backend cannot be tested"
    w, h = 72, 56
    W, H, x0, y0 = 100, 90, 17, 23                            # a bigger framebuffer, the image at (x0, y0)
    clear = (0.25, 0.5, 0.75, 0.125)
    with MultiResolutionObject.of(gl_ctx, sample, load_preset("skin"), PreprocessRequest(progress=False),
                                  budget_mb=2) as obj, \
            RayCaster(gl_ctx, backend=backend) as rc:
        assert rc.backend == backend
        cam, cam2 = Camera(azimuth=30, elevation=10), Camera(azimuth=-100, elevation=40)
        tex = gl_ctx.texture((w, h), 4, dtype="f4")
        fbo = gl_ctx.framebuffer(color_attachments=[tex])
        big = gl_ctx.texture((W, H), 4, dtype="f4")
        big_fbo = gl_ctx.framebuffer(color_attachments=[big])
        tex8 = gl_ctx.texture((w, h), 4, dtype="f1")
        fbo8 = gl_ctx.framebuffer(color_attachments=[tex8])

        def read(t, width, height, dtype=np.float32):
            return np.frombuffer(t.read(), dtype).reshape(height, width, 4)[::-1]

        try:
            for mode in ("nb", "ii"):
                kw = {"mode": mode, "background": (0.0, 0.0, 0.0, 0.0)}     # alpha: where the head is
                ref = rc.render(obj, cam, (w, h), **kw)
                assert 0.1 < (ref[..., 3] > 0.5).mean() < 0.9, "the head covers part of the image"
                # another view, rendered before each draw below: the compute backend's image then
                # holds other pixels, which a strip must not show (nor render() after strips)
                other = rc.render(obj, cam2, (w, h), **kw)
                assert np.abs(other - ref).max() > 0.5
                fbo.clear(0.0, 0.0, 0.0, 0.0)
                rc.draw(obj, cam, (w, h), fbo, **kw)
                assert np.array_equal(read(tex, w, h), ref), mode
                rc.render(obj, cam2, (w, h), **kw)
                fbo.clear(0.0, 0.0, 0.0, 0.0)
                for ys in range(0, h, 10):                    # strips, as the viewer refines
                    rc.draw(obj, cam, (w, h), fbo, **kw, scissor=(0, ys, w, min(10, h - ys)))
                assert np.array_equal(read(tex, w, h), ref), mode
                # render() after strip draws (of the other view) is the whole image again
                for ys in range(0, h, 10):
                    rc.draw(obj, cam2, (w, h), fbo, **kw, scissor=(0, ys, w, min(10, h - ys)))
                assert np.array_equal(read(tex, w, h), other), mode
                assert np.array_equal(rc.render(obj, cam, (w, h), **kw), ref), mode
                rc.render(obj, cam2, (w, h), **kw)
                # at an offset viewport, in strips of 7 rows whose scissor also covers pixels outside
                # the viewport (left of it, below and above it): only the viewport's pixels change
                big_fbo.clear(*clear)
                for ys in range(y0 - 5, y0 + h + 5, 7):
                    rc.draw(obj, cam, (w, h), big_fbo, **kw, viewport=(x0, y0, w, h), scissor=(0, ys, W, 7))
                got = read(big, W, H)[::-1]                   # bottom row first, as GL's y
                placed = got[y0:y0 + h, x0:x0 + w][::-1]
                if backend == "compute":                      # the same rays by construction
                    assert np.array_equal(placed, ref), mode
                else:   # v_ndc is interpolated at other window positions: the last float bits of the
                    # rays differ (measured <= 3.9e-5 on llvmpipe); bound: a quarter of an 8-bit level
                    assert np.abs(placed - ref).max() <= 1e-3, mode
                outside = np.ones((H, W), bool)
                outside[y0:y0 + h, x0:x0 + w] = False
                assert np.all(got[outside] == np.float32(clear)), mode
                rc.render(obj, cam2, (w, h), **kw)
                # into an RGBA8 target (the viewer's): whole and in strips the same bytes, render()'s
                # floats rounded to 8 bits (GL's float-to-unorm conversion: at most 1 level off)
                fbo8.clear(0.0, 0.0, 0.0, 0.0)
                rc.draw(obj, cam, (w, h), fbo8, **kw)
                whole8 = read(tex8, w, h, np.uint8).copy()
                fbo8.clear(0.0, 0.0, 0.0, 0.0)
                for ys in range(0, h, 9):
                    rc.draw(obj, cam, (w, h), fbo8, **kw, scissor=(0, ys, w, 9))
                assert np.array_equal(read(tex8, w, h, np.uint8), whole8), mode
                assert np.abs(whole8.astype(int) - np.rint(np.clip(ref, 0, 1) * 255)).max() <= 1, mode
        finally:
            for o in (fbo, tex, big_fbo, big, fbo8, tex8):
                o.release()


@pytest.mark.slow
def test_incremental_repack_matches_full_repack(gl_ctx, sample):
    """Only changed blocks are written, yet every block's texels and the images equal a full pack's."""
    from mrviewer.camera import Camera
    from mrviewer.preprocess.request import PreprocessRequest
    from mrviewer.render.volume_object import MultiResolutionObject
    from mrviewer.render.raycast import RayCaster
    from mrviewer.transfer import load_preset
    from mrviewer.preprocess.packing import index_levels
    seen_incremental = 0
    for budget in (32.0, 1.0):
        inc = MultiResolutionObject.of(gl_ctx, sample, load_preset("CT-Bone"),
                                       PreprocessRequest(progress=False, incremental=True), budget_mb=budget)
        full = MultiResolutionObject.of(gl_ctx, sample, load_preset("CT-Bone"),
                                        PreprocessRequest(progress=False, incremental=False), budget_mb=budget)
        rc = RayCaster(gl_ctx)
        try:
            for name in ("skin", "CT-AAA", "CT-Bone", "bone", "skin"):
                tf = load_preset(name)
                inc.set_transfer_function(tf)
                full.set_transfer_function(tf)
                a, b = inc.pre.atlas, full.pre.atlas
                assert np.array_equal(a.levels, b.levels), name
                assert a.report.counts == b.report.counts and a.report.invisible == b.report.invisible
                assert np.prod(a.shape_xyz) * a.report.bytes_per_voxel <= budget * 2 ** 20
                ia, ib = a.index.reshape(-1, 4), b.index.reshape(-1, 4)
                assert np.array_equal(ia[:, 3], ib[:, 3])               # levels and reach
                for blk in np.flatnonzero(a.levels >= 0):
                    s = a.block_size >> int(index_levels(ia[blk]))
                    (xa, ya, za), (xb, yb, zb) = ia[blk, :3], ib[blk, :3]
                    assert np.array_equal(a.data[za:za + s, ya:ya + s, xa:xa + s],
                                          b.data[zb:zb + s, yb:yb + s, xb:xb + s])
                if inc.last_repack["incremental"]:
                    seen_incremental += 1
                    assert inc.last_repack["written"] < int((a.levels >= 0).sum())
                for mode in ("nb", "ii"):            # the GPU atlas got the written blocks
                    ra = rc.render(inc, Camera(azimuth=30), (64, 64), mode=mode)
                    rb = rc.render(full, Camera(azimuth=30), (64, 64), mode=mode)
                    assert np.abs(ra - rb).max() < 1e-3, (budget, name, mode)
        finally:
            rc.release()
            inc.release()
            full.release()
    assert seen_incremental >= 4


def test_tf_editor_model_add_move_remove():
    from mrviewer.viewer.tf_editor import TFEditModel
    from mrviewer.transfer import load_preset
    tf = load_preset("skin")
    changes = []
    m = TFEditModel(tf, on_change=lambda t, final: changes.append((t, final)))
    n = len(tf.opacity)
    m.press(-800.0, 0.3, "left", tol_value=20.0, tol_y=0.05)         # empty spot: a new point, dragged
    assert len(m.tf.opacity) == n + 1 and m.dragging and changes[-1][1] is False
    i = m.selected
    m.drag(-5000.0, 1.7)                                               # clamped to its neighbours / [0, 1]
    assert m.tf.opacity[i, 0] == m.tf.opacity[i - 1, 0] and m.tf.opacity[i, 1] == 1.0
    m.release()
    assert changes[-1][1] is True and m.tf.name == "skin (edited)"
    assert np.all(np.diff(m.tf.opacity[:, 0]) >= 0)
    m.press(float(m.tf.opacity[2, 0]), float(m.tf.opacity[2, 1]), "right", tol_value=1.0, tol_y=0.01)
    assert len(m.tf.opacity) == n and changes[-1][1] is True
    m.target = "color"
    k = len(m.tf.color)
    m.add_point(500.0)
    assert len(m.tf.color) == k + 1
    m.set_color(m.selected, (0.0, 1.0, 0.0))
    assert np.allclose(m.tf.evaluate(np.array([500.0]))[0, :3], (0.0, 1.0, 0.0))
    assert tf.name == "skin" and len(tf.opacity) == n                 # TFs are values: the preset is untouched


def test_viewer_chooses_the_view_lod_again_when_the_view_settles(tmp_path, xvfb):
    """Default ``view`` LOD: a rotation keeps the atlas while dragging, and once the view settles
    the levels are chosen for the new camera (an incremental re-pack) before the refined frame;
    the panel's state names the strategy and the time of that re-LOD."""
    script = [{"settle": True}, {"print": "start"}, {"rotate": [90, 0]}, {"settle": True}, {"print": "turned"},
              {"quit": True}]
    _, states, _ = _run_script(["--size", "400x300", "--mode", "nb", "--budget", "1"], script, xvfb, tmp_path)
    a, b = states["start"], states["turned"]
    assert a["lod"] == "view" and a["last_relod_s"] is None
    assert b["lod"] == "view" and b["last_relod_s"] is not None and b["last_relod_s"] > 0
    assert b["camera"][0] != a["camera"][0]
    assert b["last_repack"]["incremental"], b["last_repack"]
    assert b["blocks_per_level"] != a["blocks_per_level"], "the levels follow the view"


@pytest.mark.slow
def test_viewer_blend_crop_tf_shift_and_mpr(tmp_path, xvfb):
    """The radiologist's tools in the window (issue 15): a blend-mode switch to MIP (grey, opaque where
    the rays meet the volume), a crop that takes blocks out of the LOD, a ctrl-drag TF shift that
    re-chooses the LOD on release, the MPR slices with a linked click, and the reset."""
    script = [
        {"settle": True}, {"pause": "composite"},
        {"blend": "mip"}, {"settle": True}, {"pause": "mip"},
        {"crop": [[0.0, 0.0, 0.5], [1.0, 1.0, 1.0]]}, {"settle": True}, {"pause": "crop"},
        {"blend": "composite"}, {"tf_shift_drag": [-60, 0]}, {"settle": True}, {"pause": "shift"},
        {"crop": None}, {"mpr": True}, {"mpr_click": ["axial", 0.25, 0.5]}, {"settle": True}, {"pause": "mpr"},
        {"quit": True},
    ]
    shots, states, _ = _run_script(["--size", "640x480", "--mode", "nb", "--background",
                                    ",".join(map(str, BACKGROUND))], script, xvfb, tmp_path)
    c, m, k, s, p = (states[t] for t in ("composite", "mip", "crop", "shift", "mpr"))
    area_w = c["area_px"][0]
    # MIP: grey (r = g = b) over the volume's footprint, and a different image than compositing
    mip = shots["mip"][:, :area_w].astype(int)
    fg = np.abs(mip - BG8).max(axis=-1) > 12
    assert m["scene"]["blend"] == "mip" and m["scene"]["window"] is not None
    assert fg.mean() > 0.1 and np.abs(mip[fg][:, 0] - mip[fg][:, 2]).mean() < 3
    assert _diff(shots["composite"][:, :area_w], shots["mip"][:, :area_w]) > 2.5
    # crop: the upper half of the I-S axis only; blocks below it leave the LOD (more invisible blocks)
    assert k["scene"]["crop"] == [[0.0, 0.0, 0.5], [1.0, 1.0, 1.0]] and k["scene"]["crop_box"] is not None
    assert k["invisible"] > m["invisible"]
    assert _diff(shots["mip"][:, :area_w], shots["crop"][:, :area_w]) > 1.0
    # TF shift: the preset's points moved down by 60 px x 1/600 of the editor's range; re-packed on release
    assert s["scene"]["blend"] == "composite" and s["preset"] != c["preset"], (s["preset"], c["preset"])
    assert s["last_repack_s"] is not None
    # MPR on, the click (a quarter across the axial slice) moved the sagittal slice; the crop was reset
    assert p["mpr"]["shown"] and p["scene"]["crop_box"] is None
    assert p["mpr"]["indices"]["sagittal"] != p["mpr"]["counts"]["sagittal"] // 2, p["mpr"]
    assert p["area_px"][0] < area_w                 # the 3-D view narrowed for the slice column


@pytest.mark.slow
def test_first_picture_at_once_then_the_view_lod_from_the_background(tmp_path, xvfb, shared_data):
    """A real chest CT at a budget that bites: the viewer opens on the thesis's LOD (no LOD statistics)
    while the view LOD is built off the GL thread; the window keeps drawing meanwhile, and the picture
    is replaced in place when the background change is in."""
    script = [{"pause": "first"}, {"refined": 240}, {"settle": True}, {"pause": "refined"}, {"quit": True}]
    shots, states, _ = _run_script([str(shared_data / "lidc-idri-0001_chest_ct"), "--size", "480x360",
                                    "--mode", "ii", "--budget", "8", "--background", ",".join(map(str, BACKGROUND))],
                                   script, xvfb, tmp_path)
    first, refined = states["first"], states["refined"]
    for tag, img in shots.items():              # kept beside the test's tmp_path for a person to look at
        from mrviewer.images import write_image
        write_image(tmp_path / f"{tag}.png", img.astype(np.float32) / 255.0)
    assert first["lod_shown"] == "thesis" and first["lod_refining"], first
    assert not first["lossless"]                             # the budget bites: 8 MB for a 67 MB CT
    assert refined["lod_shown"] == "view" and not refined["lod_refining"], refined
    assert refined["lod_refine_s"] > 0, refined   # started once the first picture was on screen, so not compared
    area_w = first["area_px"][0]
    a, b = shots["first"][:, :area_w], shots["refined"][:, :area_w]
    assert np.abs(a.astype(int) - BG8).max(axis=-1).mean() > 5      # the first picture shows the CT
    assert _diff(a, b) > 0.05                                       # and the refined one replaced it
    print(f"first LOD {first['first_lod_s']:.2f} s, view LOD in the background {refined['lod_refine_s']:.1f} s; "
          f"frame {first['frame_ms']:.0f} ms while refining, {refined['frame_ms']:.0f} ms settled")


@pytest.mark.slow
def test_a_large_store_opens_on_its_own_coarse_level_then_refines(tmp_path, xvfb, shared_data):
    """The chest CT as OME-Zarr (mrviewer convert) at a budget its blocks fit only at level 2: the first picture
    is every block at the store's level 2, read from the store (no pyramid of the volume built), and the
    volume's own pyramid and view LOD replace it from the background."""
    from mrviewer.convert import convert
    from mrviewer.reading import read_volume
    store = convert(read_volume(shared_data / "lidc-idri-0001_chest_ct"), tmp_path / "chest.zarr", progress=False)
    script = [{"pause": "first"}, {"refined": 240}, {"pause": "store"}, {"refined": 240}, {"settle": True},
              {"pause": "refined"}, {"quit": True}]
    shots, states, _ = _run_script([str(store), "--size", "480x360", "--mode", "ii", "--budget", "8", "--no-cache",
                                    "--background", ",".join(map(str, BACKGROUND))], script, xvfb, tmp_path)
    first, middle, refined = states["first"], states["store"], states["refined"]
    # 9,216 blocks: 72 MB at level 0, 9 MB at level 1, 1.1 MB at level 2 (int16)
    assert first["store_level"] == 2 and first["lod_refining"], first
    assert set(i for i, n in enumerate(first["blocks_per_level"]) if n) == {2}, first["blocks_per_level"]
    # then the thesis's LOD of the preview's meta-data, its finer blocks read from the store's levels 0 and 1
    assert middle["store_lod"] == "thesis" and middle["store_level"] == 2 and middle["lod_refining"], middle
    assert sum(middle["blocks_per_level"][:2]) > 0 and middle["atlas_mb"] > 4 * first["atlas_mb"], middle
    assert refined["store_level"] is None and refined["lod_shown"] == "view" and not refined["lod_refining"]
    assert refined["blocks_per_level"][0] > 0                        # the final LOD has full-resolution blocks
    area_w = first["area_px"][0]
    a, b = shots["first"][:, :area_w], shots["refined"][:, :area_w]
    fa = np.abs(a.astype(int) - BG8).max(axis=-1) > 12
    fb = np.abs(b.astype(int) - BG8).max(axis=-1) > 12
    assert fa.mean() > 0.05 and _diff(a, b) > 0.05                  # the coarse picture shows, then is replaced
    assert (fa & fb).sum() / (fa | fb).sum() > 0.7                  # by the same anatomy (footprint IoU)
    m = shots["store"][:, :area_w]
    assert _diff(m, b) < _diff(a, b)                                 # the middle stage is nearer the final picture
    print(f"first picture (store level 2) {first['first_lod_s']:.2f} s, blocks from the store "
          f"{middle['lod_refine_s']:.2f} s, final in the background "
          f"{refined['lod_refine_s']:.1f} s")
