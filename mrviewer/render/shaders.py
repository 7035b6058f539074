"""Shader composition: a tiny ``#include`` step over the files in ``glsl/``.

Owns the include step and the sources of a ray-cast program (:func:`raycast_sources`); no state.

``#include "file.glsl"`` is replaced by the file's text, recursively, in place. Each file is
inlined at most once (include guards are implicit): a repeated include becomes a one-line
marker comment, so a file may name every file it uses whatever the includer already pulled in.
``#include NAME`` takes the file that ``defines[NAME]`` names (``SAMPLING_FILE``: the sampling
file of the requested mode). Paths are relative to the GLSL folder, not to the including file.
The step knows nothing of the preprocessor: an ``#include`` inside ``#ifdef`` is expanded all
the same. A missing file, an undefined NAME, an include cycle or a malformed ``#include`` line
raise :class:`ShaderIncludeError`. The result is plain GLSL for moderngl.
"""
from __future__ import annotations

import posixpath
import re
from pathlib import Path

from ..modes import Backend, SamplingMode
from ..resources import glsl_dir

#: ``#include "file"`` or ``#include NAME`` alone on its line (a trailing ``//`` comment allowed).
_INCLUDE = re.compile(r'^[ \t]*#[ \t]*include[ \t]+(?:"([^"]+)"|(\w+))[ \t]*(?://[^\n]*)?$', re.M)
#: Any ``#include`` line, to catch those ``_INCLUDE`` does not understand.
_ANY_INCLUDE = re.compile(r'^[ \t]*#[ \t]*include\b[^\n]*$', re.M)


class ShaderIncludeError(ValueError):
    """A broken ``#include``: a missing file, an undefined NAME, a cycle or a malformed line."""


def compose(name: str, defines: dict[str, str] | None = None, root: str | Path | None = None) -> str:
    """The source of ``name`` in the GLSL folder with its includes expanded.

    ``defines`` maps macro names used in ``#include NAME`` lines to file names. ``root`` is the
    folder the file names are relative to (default: the package's ``glsl/``, :func:`glsl_dir`).
    """
    folder = Path(root) if root is not None else glsl_dir()
    defines = defines or {}
    seen: set[str] = set()
    stack: list[str] = []           # the files being expanded, outermost first

    def expand(fname: str, includer: str | None) -> str:
        path = folder / fname
        if not path.is_file():
            where = f'{includer}: #include "{fname}"' if includer else f'"{fname}"'
            raise ShaderIncludeError(f"{where}: no such GLSL file {path}")
        seen.add(fname)
        stack.append(fname)
        text = path.read_text()
        bad = _ANY_INCLUDE.findall(_INCLUDE.sub("", text))
        if bad:
            raise ShaderIncludeError(f'{fname}: malformed include line {bad[0].strip()!r} (use #include "file" '
                                     "or #include NAME, alone on the line)")

        def repl(m):
            target = m.group(1) or defines.get(m.group(2))
            if target is None:
                raise ShaderIncludeError(f"{fname}: #include {m.group(2)} is not defined")
            target = posixpath.normpath(target)
            if target in stack:
                chain = " -> ".join(stack[stack.index(target):] + [target])
                raise ShaderIncludeError(f"include cycle: {chain}")
            if target in seen:
                return f"// ---- {target} (included above)"
            return f"// ---- {target}\n" + expand(target, fname) + f"\n// ---- end {target}"
        out = _INCLUDE.sub(repl, text)
        stack.pop()
        return out

    return expand(posixpath.normpath(name), None)


def with_defines(src: str, flags) -> str:
    """Insert ``#define FLAG`` lines after the ``#version`` line."""
    if not flags:
        return src
    head, _, rest = src.partition("\n")
    return head + "\n" + "".join(f"#define {f}\n" for f in flags) + rest


def raycast_sources(mode: SamplingMode, backend: Backend = Backend.FRAGMENT, flags=()) -> dict[str, str]:
    """Vertex+fragment (``backend='fragment'``) or compute sources for a sampling mode
    (:class:`mrviewer.modes.SamplingMode`: its :attr:`~mrviewer.modes.SamplingMode.glsl_file` is ``SAMPLING_FILE``).

    ``flags`` are preprocessor switches, e.g. ``II_DENSE`` (all eight II corners, branch-free).
    """
    defines = {"SAMPLING_FILE": SamplingMode.parse(mode).glsl_file}
    if Backend.parse(backend) is Backend.COMPUTE:
        return {"compute_shader": with_defines(compose("raycast.comp", defines), flags)}
    return {"vertex_shader": compose("raycast.vert"),
            "fragment_shader": with_defines(compose("raycast.frag", defines), flags)}
