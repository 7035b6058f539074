"""Turntable: N frames around the volume, written as an ``.mp4`` or as a folder of PNGs.

Owns the frames' cameras, their rendering loop and the video / PNG writing with its :class:`TurntableStats`;
the render object and ray caster are the caller's.

Frame ``k`` of ``N`` looks from azimuth ``a0 + 360° k / N`` (``a0`` the start camera's), with the
start camera's elevation, zoom and pan, so frame 0 is the start view and frame N would repeat
it. Every frame is rendered with the interaction-free full-quality path
(:meth:`mrviewer.render.raycast.RayCaster.render` with the snapshot's ``RenderSettings``); a
:class:`~mrviewer.render.volume_object.MultiResolutionObject` with the ``view`` LOD gets
``set_view(camera, size)`` before each frame, so each frame has the levels chosen for it (the
cost is reported per frame in :attr:`TurntableStats.relod_seconds`).

Video (:func:`video_frame`): the RGBA float frame composited over the background, ``rgb + (1 -
a) bg_rgb`` (the ray caster's colours are premultiplied and already hold ``bg_a`` of the
background, so this is the frame over the opaque background colour), to RGB uint8; H.264 in
yuv420p through imageio-ffmpeg (``imageio_ffmpeg.write_frames``). yuv420p needs an even width
and height: an odd size is padded by one row / column repeating the edge pixels (the image is
not scaled; the video is then one pixel wider or taller than ``--size``).

Nothing half-written: the video goes to a temporary file, the PNGs to a temporary folder, both
beside the target, renamed into place when every frame is written, removed on failure.
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .modes import LodStrategy
from .errors import InputError

#: Frame counts accepted.
FRAMES_RANGE = (1, 3600)
#: Video frames per second.
FPS = 30
#: imageio-ffmpeg's quality (1..10; 10 is best): 8 keeps CT edges clean at a few hundred kB a minute.
QUALITY = 8
VIDEO_SUFFIXES = (".mp4",)
#: The PNG file name of frame k.
FRAME_NAME = "frame_{:04d}.png"


def check_frames(n) -> int:
    """``n`` as a frame count, or an InputError naming ``--turntable`` and the range."""
    lo, hi = FRAMES_RANGE
    try:
        v = int(n)
        ok = v == float(n) and lo <= v <= hi
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise InputError(f"--turntable {n}: give a whole number of frames from {lo} to {hi}, e.g. --turntable 36")
    return v


def output_kind(path) -> str:
    """``"video"`` for a ``.mp4``, ``"frames"`` for a folder or a name without a suffix."""
    path = Path(path)
    if path.is_dir() or path.suffix == "":
        return "frames"
    if path.suffix.lower() in VIDEO_SUFFIXES:
        return "video"
    raise InputError(f"{path}: a turntable is written as .mp4 or as a folder of PNGs (a name without a suffix); "
                     f"'{path.suffix}' is neither, e.g. -o spin.mp4 or -o spin_frames")


def check_output(path) -> tuple[Path, str]:
    """Refuse a turntable output that cannot be written, before any rendering: (path, kind).

    A video needs a writable folder (tried for real); a frame folder must not exist or be empty
    (its frames would be mixed with another run's), and its parent must be writable.
    """
    path = Path(path)
    kind = output_kind(path)
    if kind == "video" and path.is_dir():
        raise InputError(f"{path}: is a folder; give a file name, e.g. {path / 'spin.mp4'}")
    if kind == "frames" and path.is_dir() and any(path.iterdir()):
        raise InputError(f"{path}: folder is not empty; give a new or empty folder for the turntable's PNGs")
    if kind == "frames" and path.exists() and not path.is_dir():
        raise InputError(f"{path}: exists and is not a folder; give a folder for the turntable's PNGs")
    parent = path.parent
    if not parent.is_dir():
        raise InputError(f"{path}: folder {parent} does not exist; create it or choose another -o")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=parent)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise InputError(f"{path}: cannot write in {parent} ({exc.strerror or exc}); choose another -o") from None
    return path, kind


def turntable_cameras(start, n: int) -> list:
    """The N cameras: azimuth ``start.azimuth + 360 k / N``, the rest of ``start`` kept."""
    return [replace(start, azimuth=float(start.azimuth + 360.0 * k / n), pan=tuple(start.pan)) for k in range(n)]


def video_frame(img: np.ndarray, background) -> np.ndarray:
    """RGB uint8 (H', W', 3) of an RGBA float frame over ``background``, padded to even H', W'."""
    from .images import to_uint8
    bg = np.asarray(background, dtype=np.float32)[:3]
    rgb = img[..., :3] + (1.0 - img[..., 3:4]) * bg
    out = to_uint8(rgb)
    h, w = out.shape[:2]
    if h % 2 or w % 2:
        out = np.pad(out, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    return np.ascontiguousarray(out)


@dataclass
class TurntableStats:
    """What a turntable took: seconds per frame for rendering (GPU, ``RayCaster.last_seconds``),
    for choosing the view LOD again (``set_view``; empty when the object has no view LOD) and in
    all (render, LOD, decoration and writing)."""

    render_seconds: list = field(default_factory=list)
    relod_seconds: list = field(default_factory=list)
    frame_seconds: list = field(default_factory=list)

    def summary(self) -> str:
        n = len(self.frame_seconds)
        if not n:
            return "no frames"
        text = (f"{n} frames in {sum(self.frame_seconds):.2f} s ({1000 * np.mean(self.frame_seconds):.0f} ms a frame: "
                f"render {1000 * np.mean(self.render_seconds):.0f} ms")
        if self.relod_seconds:
            text += f", view LOD {1000 * np.mean(self.relod_seconds):.0f} ms"
        return text + ")"


def render_frames(rc, obj, cameras, size, settings, decorate=None, stats: TurntableStats | None = None,
                  incremental: bool = True):
    """Yield the RGBA float frame of each camera (``decorate(img, camera)`` applied when given).

    Objects with a ``view`` LOD choose their levels again for each camera first; with
    ``incremental`` the object re-packs incrementally meanwhile (only the blocks whose level
    changed are packed and uploaded; the same levels, so the same image up to float rounding:
    on the 512x512x160 head CT at 32 MB, 55 ms a frame against 180 ms for a full re-pack).
    """
    relod = getattr(obj, "lod", None) == LodStrategy.VIEW and hasattr(obj, "set_view")
    was = obj.state.incremental if relod else None
    if relod:
        obj.state.incremental = bool(incremental)
    try:
        for cam in cameras:
            t0 = time.perf_counter()
            if relod:
                obj.set_view(cam, size)
                if stats is not None:
                    stats.relod_seconds.append(time.perf_counter() - t0)
            img = rc.render(obj, cam, size, settings)
            if stats is not None:
                stats.render_seconds.append(rc.last_seconds)
            if decorate is not None:
                img = decorate(img, cam)
            yield img
            if stats is not None:
                stats.frame_seconds.append(time.perf_counter() - t0)
    finally:
        if relod:
            obj.state.incremental = was


def _progress(frames, n: int, progress):
    """``frames`` wrapped in a tqdm bar on stderr (off when stderr is not a terminal, or ``progress=False``)."""
    from tqdm import tqdm
    disable = not progress or (progress == "auto" and not sys.stderr.isatty())
    return tqdm(frames, total=n, desc="turntable", unit="frame", file=sys.stderr, disable=disable, leave=False)


def write_video(path, frames, background, fps: float = FPS, quality: float = QUALITY) -> tuple[int, tuple]:
    """Write RGBA float ``frames`` as an H.264 ``.mp4`` (temporary file, renamed at the end).

    Returns (frames written, (width, height) of the video).
    """
    import imageio_ffmpeg
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    writer, count, size = None, 0, None
    try:
        for img in frames:
            rgb = video_frame(img, background)
            if writer is None:
                size = (rgb.shape[1], rgb.shape[0])
                writer = imageio_ffmpeg.write_frames(tmp, size, fps=fps, quality=quality, macro_block_size=2,
                                                     ffmpeg_log_level="error")
                writer.send(None)
            writer.send(rgb)
            count += 1
        if writer is not None:
            writer.close()                # ffmpeg finishes the file (its exit status is not reported)
            writer = None
        if count and os.path.getsize(tmp) == 0:
            raise OSError("ffmpeg wrote nothing")
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except OSError as exc:                # ffmpeg's pipe (imageio-ffmpeg raises IOError), the disk
        why = (exc.strerror or str(exc)).strip().splitlines()[0]
        raise InputError(f"{path}: writing the video failed ({why})") from None
    finally:
        if writer is not None:
            writer.close()
        if os.path.exists(tmp):
            os.unlink(tmp)
    return count, size


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def write_png_folder(path, frames) -> tuple[int, tuple]:
    """Write RGBA float ``frames`` as ``frame_0000.png``, ... into the folder ``path`` (made in a
    temporary folder beside it, renamed at the end; an existing empty folder is replaced)."""
    from .images import write_image
    path = Path(path)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=path.parent))
    count, size = 0, None
    try:
        for k, img in enumerate(frames):
            write_image(tmp / FRAME_NAME.format(k), img)
            size = (img.shape[1], img.shape[0])
            count += 1
        os.chmod(tmp, 0o777 & ~_umask())
        if path.is_dir():
            path.rmdir()                 # empty (check_output), so nothing is lost
        os.replace(tmp, path)
    except OSError as exc:
        raise InputError(f"{path}: writing the frames failed ({exc.strerror or exc})") from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return count, size


def turntable(rc, obj, start, n: int, path, size=(512, 512), settings=None, decorate=None, progress="auto",
              incremental: bool = True) -> TurntableStats:
    """Render ``n`` frames around ``obj`` from the start camera ``start`` and write them to ``path``
    (``.mp4`` at :data:`FPS` frames a second, or a folder of PNGs); returns the :class:`TurntableStats`.

    ``settings``: the RenderSettings of every frame (the background also underlies the video);
    ``decorate(img, camera)``: labels, legend, ... applied to each frame before it is written;
    ``progress``: a tqdm bar on stderr, ``"auto"`` when stderr is a terminal; ``incremental``: the
    view LOD's re-packs between frames incremental (:func:`render_frames`).
    """
    from .render.raycast import RenderSettings
    n = check_frames(n)
    path, kind = check_output(path)
    settings = settings or RenderSettings()
    stats = TurntableStats()
    cams = turntable_cameras(start, n)
    frames = _progress(render_frames(rc, obj, cams, size, settings, decorate, stats, incremental), n, progress)
    if kind == "video":
        write_video(path, frames, settings.background)
    else:
        write_png_folder(path, frames)
    return stats
