"""``mrviewer snapshot``: one render (or an MPR slice, or a turntable) headless, to an image file.

Owns the snapshot's run: the context, ray caster and render object it creates and releases, the decorations
(labels, legend), the output checks and the backend's one-line description.
"""
from __future__ import annotations

import sys

from ..errors import InputError, printable
from ..modes import Backend, SamplingMode
from ..preprocess.lod.strategy import View
from ..render.gpu_memory import default_mode, resolve_budget
from .scene import grey_window_of, request_of, tf_of, volume_of


def cmd_snapshot(args) -> int:
    import time
    from ..camera import Camera
    from ..render.context import create_context
    from ..images import check_output_path, write_image
    from ..render.volume_object import MultiResolutionObject, VolumeRenderObject, max_texture_size
    from ..render.raycast import RayCaster

    out = _check_snapshot_output(args, check_output_path)   # before any reading or rendering
    if getattr(args, "slice", None) is not None:  # an MPR slice needs no GL
        return _snapshot_slice(args, out)
    backend = Backend.parse(args.backend)
    ctx = create_context(backend.version_code)   # fail fast without GL
    try:
        rc = RayCaster(ctx, backend=backend)
    except ValueError as exc:
        ctx.release()
        raise InputError(f"--backend {args.backend}: {exc}") from None
    obj = None
    try:
        rc.allocate(args.size)                    # a size the GL refuses fails before the work
        note_slow_size(ctx, args.size)
        vol = volume_of(args)
        tf = tf_of(args, vol)
        camera = Camera(azimuth=args.azimuth, elevation=args.elevation, zoom=args.zoom)
        t0 = time.perf_counter()
        budget = resolve_budget(args.budget, vol, ctx)
        mode, why = (SamplingMode.parse(args.mode), "--mode") if args.mode is not None else \
            default_mode(vol, budget, max_texture_size(ctx))
        kind = MultiResolutionObject if mode.multiresolution else VolumeRenderObject
        obj = kind.of(ctx, vol, tf, request_of(args, vol, View.of(camera, vol, args.size)), budget_mb=budget.mb)
        t_prep = time.perf_counter() - t0
        for note in vol.notes:
            print(f"mrviewer: note: {printable(note)}", file=sys.stderr)
        blend = obj.projection.blend + (f" {obj.projection.window.describe()}" if obj.projection.is_projection else "")
        print(f"preset   {tf.name}; mode {mode}; blend {blend}; backend {backend_words(rc)}"
              + (f"; {obj.crop.describe()}" if obj.crop is not None else ""))
        print(f"budget   {budget.describe()}; mode {mode}: {why}")
        if mode.multiresolution:
            for w in obj.report.warnings:
                print(f"mrviewer: warning: {printable(w)}", file=sys.stderr)
            print("blocks per level " + obj.report.level_table().replace("\n", "\n                 "))
            print("         " + obj.report.summary())
        settings = _render_settings(args, mode)
        decorate = _decorations(args, vol, tf, settings, obj.projection)
        if args.turntable is not None:
            return _snapshot_turntable(args, rc, obj, camera, settings, decorate, out)
        t1 = time.perf_counter()
        img = rc.render(obj, camera, args.size, settings)
        t_first = time.perf_counter() - t1
        img = rc.render(obj, camera, args.size, settings) if args.repeat else img
        write_image(out, decorate(img, camera))
        info = ctx.info
        print(f"render   {mode} {args.size[0]}x{args.size[1]} step {args.step:g} voxel: "
              f"{rc.last_seconds * 1000:.1f} ms (first frame incl. compile {t_first * 1000:.0f} ms, "
              f"pre-processing + upload {t_prep:.2f} s) on {info.get('GL_RENDERER')}")
        print(f"wrote    {out}")
    finally:
        rc.release()
        if obj is not None:
            obj.release()
        ctx.release()
    return 0


def _snapshot_slice(args, out) -> int:
    """``snapshot --slice PLANE:INDEX``: one MPR slice (:mod:`mrviewer.mpr`) as a grey image, without GL."""
    from .. import mpr
    from ..images import write_image
    plane, index_text = args.slice
    vol = volume_of(args)
    axes = mpr.patient_axes(vol)
    geom = mpr.slice_geometry(vol, plane, axes)
    index = mpr.parse_index(geom, index_text)
    window = grey_window_of(args, vol)
    note = mpr.oblique_note(vol, axes)
    for n in vol.notes + ([note] if note else []):
        print(f"mrviewer: note: {printable(n)}", file=sys.stderr)
    grey = mpr.slice_image(vol, plane, index, window, axes)
    write_image(out, grey[:, :, None])
    h, w = grey.shape
    edge = geom.labels()
    print(f"slice    {plane} {index} of 0..{geom.count - 1}, {w}x{h} px at {min(geom.pixel_mm):.3g} mm, "
          f"{window.describe()}; left {edge['left']}, right {edge['right']}, top {edge['top']}")
    print(f"wrote    {out}")
    return 0


def _render_settings(args, mode: SamplingMode):
    """The RenderSettings of ``snapshot``'s options in ``mode`` (the same for every frame it renders)."""
    from ..render.raycast import RenderSettings
    return RenderSettings(mode=mode, step=args.step, shading=not args.no_shading, background=args.background,
                          jitter=not args.no_jitter)


def _check_snapshot_output(args, check_image_path):
    """``-o``: an image path, or with ``--turntable`` an ``.mp4`` or a PNG folder (checked before any work)."""
    if getattr(args, "turntable", None) is None:
        return check_image_path(args.output)
    from ..turntable import check_output
    return check_output(args.output)[0]


def _decorations(args, volume, tf, settings, projection=None):
    """``decorate(img, camera)`` of ``--labels`` (orientation labels at the edges) and ``--colorbar``
    (the legend of the TF, or of ``projection``'s grey window); the identity without either."""
    from ..colorbar import append_legend, legend_function, volume_legend
    from ..orientation import draw_labels, volume_edge_labels
    leg = None
    if args.colorbar:
        f = legend_function(tf, projection, volume)
        leg = volume_legend(f, volume, args.size[0], settings.background)

    def decorate(img, camera):
        if args.labels:
            img = draw_labels(img, volume_edge_labels(camera, volume, args.size))
        return img if leg is None else append_legend(img, leg, settings.background)
    return decorate


def _snapshot_turntable(args, rc, obj, camera, settings, decorate, out) -> int:
    """``snapshot --turntable N``: N frames about the volume (:mod:`mrviewer.turntable`) to ``out``."""
    from ..turntable import turntable
    stats = turntable(rc, obj, camera, args.turntable, out, args.size, settings, decorate=decorate)
    print(f"turntable {stats.summary()} on {rc.ctx.info.get('GL_RENDERER')}")
    print(f"wrote    {out}")
    return 0


def backend_words(rc) -> str:
    """``compute (GLSL 4.3)`` or ``fragment (GLSL 3.3)``, and the GL it runs on."""
    return f"{rc.backend.label} on {rc.ctx.info.get('GL_RENDERER')}"


#: Pixels beyond which a software-GL render gets a note that it will be slow (llvmpipe renders II
#: shaded at about 1 fps at 128^2 on the 2-core VM, so this is minutes a frame: docs/benchmarks.md,
#: "Rendering speed on llvmpipe").
SLOW_SOFTWARE_PIXELS = 4096 * 4096


def note_slow_size(ctx, size) -> None:
    from ..render.raycast import is_software_gl
    w, h = size
    if w * h >= SLOW_SOFTWARE_PIXELS and is_software_gl(ctx):
        print(f"mrviewer: note: {w}x{h} on software GL ({ctx.info.get('GL_RENDERER')}) takes minutes; "
              f"a GPU or a smaller --size is faster", file=sys.stderr)
