"""Shader composition: a tiny ``#include`` step over the files in ``glsl/``.

``#include "file.glsl"`` is replaced by the file's text, recursively, each file at most once
(include guards are implicit). ``#include SAMPLING_FILE`` takes the sampling file of the
requested mode. The result is plain GLSL for moderngl.
"""
from __future__ import annotations

import re

from .resources import glsl_dir

#: The sampling modes and the GLSL file implementing each; the one list of modes (the CLI, the
#: ray caster and the viewer, which cycles through them in this order, all read it).
SAMPLING_FILES = {"nb": "sampling_nb.glsl", "ii": "sampling_ii.glsl", "full": "sampling_full.glsl"}
MODES = tuple(SAMPLING_FILES)
_INCLUDE = re.compile(r'^\s*#include\s+(?:"([^"]+)"|(\w+))\s*$', re.M)


def compose(name: str, defines: dict[str, str] | None = None) -> str:
    """The source of ``glsl/name`` with its includes expanded.

    ``defines`` maps macro names used in ``#include NAME`` lines to file names.
    """
    folder = glsl_dir()
    defines = defines or {}
    seen: set[str] = set()

    def expand(fname: str) -> str:
        if fname in seen:
            return ""
        seen.add(fname)
        text = (folder / fname).read_text()

        def repl(m):
            target = m.group(1) or defines.get(m.group(2))
            if target is None:
                raise KeyError(f"{fname}: #include {m.group(2)} is not defined")
            return f"// ---- {target}\n" + expand(target) + f"\n// ---- end {target}"
        return _INCLUDE.sub(repl, text)

    return expand(name)


def _with_defines(src: str, flags) -> str:
    """Insert ``#define FLAG`` lines after the ``#version`` line."""
    if not flags:
        return src
    head, _, rest = src.partition("\n")
    return head + "\n" + "".join(f"#define {f}\n" for f in flags) + rest


def raycast_sources(mode: str, backend: str = "fragment", flags=()) -> dict[str, str]:
    """Vertex+fragment (``backend='fragment'``) or compute sources for a sampling mode.

    ``flags`` are preprocessor switches, e.g. ``II_DENSE`` (all eight II corners, branch-free).
    """
    if mode not in SAMPLING_FILES:
        raise ValueError(f"unknown sampling mode {mode!r}; use one of {', '.join(SAMPLING_FILES)}")
    defines = {"SAMPLING_FILE": SAMPLING_FILES[mode]}
    if backend == "compute":
        return {"compute_shader": _with_defines(compose("raycast.comp", defines), flags)}
    return {"vertex_shader": compose("raycast.vert"),
            "fragment_shader": _with_defines(compose("raycast.frag", defines), flags)}
