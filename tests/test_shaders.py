"""The ``#include`` step (mrviewer/render/shaders.py) on its own, and the real sources it composes.

The first tests run ``compose`` on throw-away GLSL files in a temporary folder (``root=``): an
include is inlined in place, nested includes work, a file is inlined once however often it is
included, ``#include NAME`` takes ``defines[NAME]``, and a missing file, an undefined NAME, a
cycle or a malformed line raise ``ShaderIncludeError`` naming the file. The rest compose the
real ``glsl/`` sources of every mode, backend and II corner variant: no ``#include`` is left,
each sampling file's ``sample_block`` is defined exactly once, every file is inlined once, and
the programs compile on the test GL.
"""
from __future__ import annotations

import re

import pytest

from mrviewer.resources import glsl_dir
from mrviewer.modes import SamplingMode
from mrviewer.render.shaders import ShaderIncludeError, compose, raycast_sources, with_defines


def write(folder, **files):
    """Write ``name_glsl="text"`` keyword arguments as ``name.glsl`` files in ``folder``."""
    for key, text in files.items():
        (folder / key.replace("_glsl", ".glsl")).write_text(text)
    return folder


def code_lines(src: str) -> list[str]:
    """The lines of ``src`` that are not blank and not ``//`` comments (the include markers)."""
    return [s for s in (line.strip() for line in src.splitlines()) if s and not s.startswith("//")]


# ---- compose on temporary files ------------------------------------------------------------------

def test_include_is_inlined_in_place(tmp_path):
    write(tmp_path, main_glsl='float a;\n#include "b.glsl"\nfloat c;\n', b_glsl="float b;\n")
    src = compose("main.glsl", root=tmp_path)
    assert code_lines(src) == ["float a;", "float b;", "float c;"]
    assert "// ---- b.glsl\n" in src and "// ---- end b.glsl" in src
    assert src.index("float a;") < src.index("// ---- b.glsl") < src.index("float b;") \
        < src.index("// ---- end b.glsl") < src.index("float c;")


def test_root_may_be_a_string_and_defaults_to_the_package_glsl(tmp_path):
    write(tmp_path, main_glsl="float x;\n")
    assert compose("main.glsl", root=str(tmp_path)) == "float x;\n"
    assert compose("common.glsl") == compose("common.glsl", root=glsl_dir())


def test_nested_includes(tmp_path):
    write(tmp_path, a_glsl='float a0;\n#include "b.glsl"\nfloat a1;\n',
          b_glsl='float b0;\n#include "c.glsl"\nfloat b1;\n', c_glsl="float c;\n")
    assert code_lines(compose("a.glsl", root=tmp_path)) == ["float a0;", "float b0;", "float c;", "float b1;",
                                                            "float a1;"]


def test_indented_include_and_trailing_comment(tmp_path):
    write(tmp_path, a_glsl='  #include "b.glsl"   // the b part\n\t# include "c.glsl"\nfloat a;\n',
          b_glsl="float b;\n", c_glsl="float c;\n")
    assert code_lines(compose("a.glsl", root=tmp_path)) == ["float b;", "float c;", "float a;"]


def test_each_file_is_inlined_once(tmp_path):
    # a uses b and c, c uses b too: b's text comes once, where a first includes it, and the
    # repeat leaves a one-line marker.
    write(tmp_path, a_glsl='#include "b.glsl"\n#include "c.glsl"\n#include "b.glsl"\nfloat a;\n',
          b_glsl="float b;\n", c_glsl='#include "b.glsl"\nfloat c;\n')
    src = compose("a.glsl", root=tmp_path)
    assert code_lines(src) == ["float b;", "float c;", "float a;"]
    assert src.count("// ---- b.glsl (included above)") == 2
    # A later compose starts afresh.
    assert code_lines(compose("c.glsl", root=tmp_path)) == ["float b;", "float c;"]


def test_same_file_under_another_spelling_is_one_file(tmp_path):
    (tmp_path / "sub").mkdir()
    write(tmp_path, a_glsl='#include "sub/b.glsl"\n#include "sub/../sub/b.glsl"\n')
    (tmp_path / "sub" / "b.glsl").write_text("float b;\n")
    assert code_lines(compose("a.glsl", root=tmp_path)) == ["float b;"]


def test_include_name_takes_the_define(tmp_path):
    write(tmp_path, a_glsl="#include SAMPLING_FILE\nfloat a;\n", one_glsl="float one;\n", two_glsl="float two;\n")
    assert code_lines(compose("a.glsl", {"SAMPLING_FILE": "one.glsl"}, root=tmp_path)) == ["float one;", "float a;"]
    assert code_lines(compose("a.glsl", {"SAMPLING_FILE": "two.glsl"}, root=tmp_path)) == ["float two;", "float a;"]


def test_undefined_include_name_raises(tmp_path):
    write(tmp_path, a_glsl="#include SAMPLING_FILE\n")
    with pytest.raises(ShaderIncludeError, match=r"a\.glsl: #include SAMPLING_FILE is not defined"):
        compose("a.glsl", root=tmp_path)
    with pytest.raises(ShaderIncludeError, match="SAMPLING_FILE"):
        compose("a.glsl", {"OTHER": "a.glsl"}, root=tmp_path)


def test_missing_include_names_the_file_and_its_includer(tmp_path):
    write(tmp_path, a_glsl='#include "b.glsl"\n', b_glsl='float b;\n#include "gone.glsl"\n')
    with pytest.raises(ShaderIncludeError, match=r'b\.glsl: #include "gone\.glsl": no such GLSL file') as info:
        compose("a.glsl", root=tmp_path)
    assert str(tmp_path / "gone.glsl") in str(info.value)
    with pytest.raises(ShaderIncludeError, match=r'"nothere\.glsl": no such GLSL file'):
        compose("nothere.glsl", root=tmp_path)
    with pytest.raises(ValueError):                    # ShaderIncludeError is a ValueError
        compose("a.glsl", {"X": "y"}, root=tmp_path / "no-such-folder")


@pytest.mark.parametrize("files, chain", [
    ({"a_glsl": '#include "a.glsl"\n'}, "a.glsl -> a.glsl"),
    ({"a_glsl": '#include "b.glsl"\n', "b_glsl": '#include "a.glsl"\n'}, "a.glsl -> b.glsl -> a.glsl"),
    ({"a_glsl": '#include "b.glsl"\n', "b_glsl": '#include "c.glsl"\n', "c_glsl": '#include "b.glsl"\n'},
     "b.glsl -> c.glsl -> b.glsl"),
])
def test_include_cycle_raises(tmp_path, files, chain):
    write(tmp_path, **files)
    with pytest.raises(ShaderIncludeError, match="include cycle: " + re.escape(chain)):
        compose("a.glsl", root=tmp_path)


def test_cycle_through_a_define_raises(tmp_path):
    write(tmp_path, a_glsl="#include NEXT\n", b_glsl='#include "a.glsl"\n')
    with pytest.raises(ShaderIncludeError, match=re.escape("a.glsl -> b.glsl -> a.glsl")):
        compose("a.glsl", {"NEXT": "b.glsl"}, root=tmp_path)


@pytest.mark.parametrize("line", ["#include <b.glsl>", '#include "b.glsl" float x;', "#include", "#include 'b.glsl'"])
def test_malformed_include_line_raises(tmp_path, line):
    write(tmp_path, a_glsl=f"float a;\n{line}\n", b_glsl="float b;\n")
    with pytest.raises(ShaderIncludeError, match=r"a\.glsl: malformed include line"):
        compose("a.glsl", root=tmp_path)


def test_include_in_a_comment_or_identifier_is_text(tmp_path):
    write(tmp_path, a_glsl="// #include \"b.glsl\" is how\nfloat my_include;\n")
    assert compose("a.glsl", root=tmp_path) == "// #include \"b.glsl\" is how\nfloat my_include;\n"


def test_version_line_and_flags(tmp_path):
    write(tmp_path, a_glsl='#version 330 core\n#include "b.glsl"\n', b_glsl="#ifdef FAST\nfloat b;\n#endif\n")
    src = compose("a.glsl", root=tmp_path)
    assert src.splitlines()[0] == "#version 330 core"             # compose keeps #version first
    assert with_defines(src, ()) == src
    flagged = with_defines(src, ("FAST", "II_DENSE")).splitlines()
    assert flagged[:3] == ["#version 330 core", "#define FAST", "#define II_DENSE"]
    assert flagged[3:] == src.splitlines()[1:]


# ---- the real sources --------------------------------------------------------------------------

VARIANTS = [(mode, backend, flags) for mode in SamplingMode.choices() for backend in ("fragment", "compute")
            for flags in ((), ("II_DENSE",))]
_DEF = r"^[ \t]*{ret}[ \t]+{name}[ \t]*\([^;{{}}]*\)[ \t]*\{{"
_FUNC_DEF = re.compile(r"^[ \t]*(?:float|int|uint|bool|void|[iu]?vec[234]|mat[234]|Ray)[ \t]+(\w+)[ \t]*\([^;{}]*\)"
                       r"[ \t]*\{", re.M)


def _defs(src: str, ret: str, name: str) -> int:
    return len(re.findall(_DEF.format(ret=ret, name=name), src, re.M))


@pytest.mark.parametrize("mode, backend, flags", VARIANTS)
def test_real_sources_compose(mode, backend, flags):
    for stage, src in raycast_sources(mode, backend, flags).items():
        assert not re.search(r"^[ \t]*#[ \t]*include\b", src, re.M), (stage, "an #include was left")
        assert src.splitlines()[0].startswith("#version "), stage
        assert src.count("#version") == 1, stage
        names = _FUNC_DEF.findall(src)
        assert len(names) == len(set(names)), (stage, sorted(n for n in set(names) if names.count(n) > 1))
        if stage == "vertex_shader":
            continue
        # The sampling interface: one definition each (the prototypes in common.glsl aside), from
        # the mode's own sampling file, and no preprocessor switch to hide another one.
        assert _defs(src, "float", "sample_block") == 1, stage
        assert _defs(src, "bool", "skip_whole_block") == 1, stage
        assert "SAMPLING_II" not in src
        own = src.index(f"// ---- {SamplingMode(mode).glsl_file}\n")
        assert own < src.index("float sample_block(vec3 v, ivec3 b, uvec4 e) {") \
            < src.index(f"// ---- end {SamplingMode(mode).glsl_file}")
        # Every file inlined once, here and only here; the others are markers.
        for f in ("common.glsl", "transfer.glsl", "shading.glsl", "ray_setup.glsl", "composite.glsl",
                  SamplingMode(mode).glsl_file):
            assert src.count(f"// ---- {f}\n") == 1, (stage, f)
        atlas = mode in ("nb", "ii")
        assert src.count("// ---- atlas.glsl\n") == int(atlas), stage
        assert src.count("uniform sampler3D u_atlas;") == int(atlas), stage


@pytest.mark.parametrize("mode", SamplingMode.choices())
def test_sampling_file_alone_has_what_it_uses(mode):
    """A sampling file composes on its own (the sample probe, RayCaster.sample_points, does that)."""
    src = compose(SamplingMode(mode).glsl_file)
    assert src.count("uniform vec3 u_dims;") == 1                  # common.glsl, once
    assert _defs(src, "float", "sample_value") == 1
    assert _defs(src, "float", "sample_block") == 1 and _defs(src, "bool", "skip_whole_block") == 1
    if mode in ("nb", "ii"):
        for name in ("pow2i", "block_delta", "atlas_sample", "nb_block_sample", "nb_block_sample_select"):
            assert len(re.findall(rf"^\w+ {name}\(", src, re.M)) == 1, name


def test_composite_includes_what_it_uses():
    """composite.glsl alone defines tap_offset, the TF, shading and the ray before using them."""
    src = compose("composite.glsl")
    use = src.index("vec3 sample_differences(")
    for definition in ("vec3 tap_offset(int i) {", "vec2 intersect_box(", "struct Ray", "vec4 transfer(float u) {",
                       "float correct_opacity(float a) {", "vec3 shade(", "vec3 voxel_coord(vec3 p) {",
                       "float sample_block(vec3 v, ivec3 b, uvec4 e);"):
        assert src.count(definition) == 1 and src.index(definition) < use, definition


def test_every_glsl_file_composes_alone():
    for path in sorted(glsl_dir().glob("*.*")):
        if path.suffix in (".glsl", ".vert", ".frag", ".comp"):
            src = compose(path.name, {"SAMPLING_FILE": "sampling_full.glsl"})
            assert not re.search(r"^[ \t]*#[ \t]*include\b", src, re.M), path.name


@pytest.mark.parametrize("mode", SamplingMode.choices())
def test_real_sources_compile(gl_ctx, mode):
    """Each mode's programs, both II corner variants, compile and link on the test GL."""
    for flags in ((), ("II_DENSE",)):
        prog = gl_ctx.program(**raycast_sources(mode, "fragment", flags))
        prog.release()
        if gl_ctx.version_code >= 430:
            comp = gl_ctx.compute_shader(raycast_sources(mode, "compute", flags)["compute_shader"])
            comp.release()
