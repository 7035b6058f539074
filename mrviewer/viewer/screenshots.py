"""The viewer's screenshots: where they are written (``--screenshot-dir``), the pixels read back
from a colour texture or the window's back buffer, and the PNG written. Functions only: no state
(the :class:`~mrviewer.viewer.app.Viewer` owns the screenshot folder and the pending window shot)."""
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
