"""Locate the package's data folders (``glsl/`` and ``presets/``).

Owns where the data folders are; no state.

In a wheel they are installed as ``mrviewer/glsl`` and ``mrviewer/presets`` (see the
``package-dir`` mapping in pyproject.toml); in a source checkout or an editable install
they are the top-level ``glsl/`` and ``presets/`` folders beside ``mrviewer/``.
"""
from __future__ import annotations

from pathlib import Path

_PKG = Path(__file__).resolve().parent


def data_dir(name: str) -> Path:
    """Return the folder ``name`` ("glsl" or "presets"), installed or in the checkout."""
    for candidate in (_PKG / name, _PKG.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"mrviewer data folder '{name}' not found next to {_PKG}; reinstall mrviewer")


def glsl_dir() -> Path:
    return data_dir("glsl")


def presets_dir() -> Path:
    return data_dir("presets")
