"""The viewer's screenshots: where they are written (``--screenshot-dir``), the pixels read back
from a colour texture or the window's back buffer, and the PNG written; :class:`Screenshots`, the
:class:`~mrviewer.viewer.app.Viewer`'s actions that take them (a mixin, as :mod:`.input`'s handlers: the
viewer owns the screenshot folder and the pending window shot)."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np


def screenshot_path(screenshot_dir: Path, source, path=None, what: str = "volume") -> Path:
    """Where a screenshot goes: a relative ``path`` inside ``--screenshot-dir`` (its sub-folders
    made), an absolute one as it is, none a timestamped name in ``--screenshot-dir`` (after the
    volume's ``source`` file name and ``what``)."""
    if not path:
        stem = Path(source or "volume").name.split(".")[0] or "volume"
        return screenshot_dir / f"mrviewer-{stem}-{what}-{time.strftime('%Y%m%d-%H%M%S')}.png"
    path = Path(path).expanduser()
    if path.is_absolute():
        return path
    path = screenshot_dir / path
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def texture_image(tex, size) -> np.ndarray:
    """An RGBA8 texture of ``size`` (w, h) as float RGBA, top row first, opaque."""
    aw, ah = size
    raw = np.frombuffer(tex.read(), dtype=np.uint8).reshape(ah, aw, 4)
    img = raw[::-1].astype(np.float32) / 255.0
    img[..., 3] = 1.0
    return img


def window_image(wnd) -> np.ndarray:
    """The window's GL back buffer (volume and panel) as float RGB, top row first."""
    bw, bh = wnd.buffer_size
    raw = np.frombuffer(wnd.fbo.read(viewport=(0, 0, bw, bh), components=3), dtype=np.uint8)
    return raw.reshape(bh, bw, 3)[::-1].astype(np.float32) / 255.0


def write_screenshot(path: Path, img) -> None:
    """Write ``img`` as PNG at ``path`` and say so on stdout."""
    from ..images import write_image
    write_image(path, img)
    print(f"mrviewer: wrote {path}", flush=True)


class Screenshots:
    """The viewer's screenshot actions (keys, panel and script call them)."""

    def screenshot_path(self, path=None, what: str = "volume") -> Path:
        """Where a screenshot goes: a relative ``path`` inside ``--screenshot-dir`` (its sub-folders
        made), an absolute one as it is, none a timestamped name in ``--screenshot-dir``."""
        return screenshot_path(self.screenshot_dir, self.volume.source, path, what)

    def save_screenshot(self, path=None) -> Path:
        """The volume at refined quality (the cached image when current, else rendered now) as PNG
        (``path``: see :meth:`screenshot_path`)."""
        path = self.screenshot_path(path, "volume")
        hi_key = self._keys()[1]
        aw, ah = self.area_px()
        if self.refiner.shown_key == hi_key:
            img = texture_image(self.refiner.shown.tex, (aw, ah))
        else:
            img = self.rc.render(self.obj, self.camera, (aw, ah), self._settings(lo=False))
        write_screenshot(path, img)
        self.status(f"wrote {path}")
        return path

    def request_window_screenshot(self, path=None) -> None:
        """The whole window (volume and panel) from the GL back buffer, at the end of this frame
        (``path``: see :meth:`screenshot_path`)."""
        self._window_shot = self.screenshot_path(path, "window")

    def _take_window_screenshot(self) -> None:
        path, self._window_shot = self._window_shot, None
        write_screenshot(path, window_image(self.wnd))
        self.status(f"wrote {path}")
