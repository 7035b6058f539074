"""The README's Python example runs as written on a fresh clone (the embedded sample, no ../shared)."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from mrviewer.images import read_image

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs_and_writes_its_image(tmp_path, monkeypatch):
    code = re.search(r"From Python:\n\n```python\n(.*?)```", README.read_text(), re.S).group(1)
    assert "sample_path()" in code and "write_image(" in code
    out = tmp_path / "head.png"
    assert code.count('"/tmp/head.png"') == 1
    monkeypatch.setenv("MRVIEWER_CACHE", str(tmp_path / "cache"))
    exec(compile(code.replace('"/tmp/head.png"', repr(str(out))), str(README), "exec"), {})
    img = read_image(out)
    assert img.shape == (512, 512, 4)
    assert img[..., :3].max() > 0.5 and np.allclose(img[0, 0, :3], 0.0)   # the skull on black
