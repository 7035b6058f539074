"""``mrviewer info | presets | preprocess | view | cache``.

Owns those sub-commands' runs: what each prints and its exit status (``snapshot`` is :mod:`.snapshot`'s,
``convert`` :mod:`.convert`'s). ``view`` builds the viewer's options once here.
"""
from __future__ import annotations

import sys

from ..errors import InputError, printable
from ..modes import LodStrategy
from ..projection import classification
from .scene import crop_of, projection_of, request_of, tf_of, volume_of
from .snapshot import backend_words


def cmd_info(args) -> int:
    from ..reading import describe
    vol = volume_of(args)
    print(describe(vol))
    print(f"render backend: {_auto_backend_words()}")
    return 0


def _auto_backend_words() -> str:
    """What ``--backend auto`` runs here (``info``): the backend and the GL, or why there is no GL."""
    from ..render.context import create_context
    from ..errors import GLUnavailableError
    from ..render.raycast import RayCaster
    try:
        ctx = create_context()
    except GLUnavailableError as exc:
        return f"none ({str(exc).split(';')[0]})"
    try:
        rc = RayCaster(ctx)
        words = backend_words(rc)
        rc.release()
        return words
    finally:
        ctx.release()


def cmd_presets(args) -> int:
    from ..transfer import list_presets
    for name, source, modality in list_presets():
        print(f"{name:32s} {modality:4s} {source}")
    return 0


def cmd_preprocess(args) -> int:
    import time
    from ..preprocess.pipeline import preprocess
    t0 = time.perf_counter()
    vol = volume_of(args)
    t_read = time.perf_counter() - t0
    tf = tf_of(args, vol)
    view = None
    if args.lod == LodStrategy.VIEW:          # preprocess has a camera only when the view LOD asks for one
        from ..camera import Camera
        from ..preprocess.lod.strategy import View
        view = View.of(Camera(azimuth=args.azimuth, elevation=args.elevation, zoom=args.zoom), vol)
    request = request_of(args, vol, view)
    from ..render.gpu_memory import resolve_budget
    budget = resolve_budget(args.budget, vol)
    pre = preprocess(vol, classification(request.projection, tf, vol.value_range), budget.mb, request)
    r = pre.report
    for note in vol.notes + r.warnings:
        print(f"mrviewer: note: {printable(note)}", file=sys.stderr)
    total = t_read + pre.timings["metadata"] + pre.timings["pack"]
    nx, ny, nz = vol.shape_xyz
    print(f"volume   {printable(vol.source)}: {nx}x{ny}x{nz} {vol.voxels.dtype}, preset {tf.name}, "
          f"budget {budget.describe()}")
    print(f"cache    {_cache_status(pre, args.no_cache)}")
    print("pre-processing times  read (s)  block meta-data (s)  LOD + packing (s)  total (s)  reduction")
    print(f"                      {t_read:8.2f}  {pre.timings['metadata']:19.2f}  {pre.timings['pack']:17.2f}"
          f"  {total:9.2f}  {r.reduction:7.1f}:1")
    print("blocks per level      " + r.level_table().replace("\n", "\n                      "))
    print(r.summary())
    return 0


def _cache_status(pre, no_cache: bool) -> str:
    """``hit``, ``miss, written``, ``off`` or ``miss, not written: <why>``, and the entry's path."""
    if no_cache:
        return "off"
    status = pre.cache_status if pre.cache_status == "hit" else f"miss, {pre.cache_status}"
    return status + (f" ({pre.cache_path})" if pre.cache_path else "")


def cmd_view(args) -> int:
    """``mrviewer view``: the display and the script are checked here, once, before the volume is
    read (either wrong is one line, exit 2); the :class:`~mrviewer.viewer.options.ViewerOptions`
    are built here, once, from the arguments."""
    from pathlib import Path
    from ..camera import Camera
    from ..viewer import Script, ViewerOptions, check_display, run_viewer
    check_display()                      # before reading: no display is a one-line error, exit 2
    script = Script.load(args.script) if args.script else None   # a bad script fails before the window opens
    if not Path(args.screenshot_dir).is_dir():
        raise InputError(f"--screenshot-dir {args.screenshot_dir}: not a folder")
    vol = volume_of(args)
    tf = tf_of(args, vol)
    options = ViewerOptions(
        mode=args.mode, budget_mb=args.budget, block_size=args.block, use_cache=not args.no_cache, lod=args.lod,
        projection=projection_of(args, vol), crop=crop_of(args, vol), step=args.step,
        shading=not args.no_shading, jitter=not args.no_jitter, background=args.background, backend=args.backend,
        camera=Camera(azimuth=args.azimuth, elevation=args.elevation, zoom=args.zoom),
        interaction_lod=not args.no_interaction_lod, size=args.size, mpr_window=(args.window, args.level),
        screenshot_dir=args.screenshot_dir, script=script)
    return run_viewer(vol, tf, options)


def cmd_cache(args) -> int:
    """``mrviewer cache info`` (folder, entries, size, limit) / ``mrviewer cache clear``."""
    from ..preprocess import cache
    if args.action == "info":
        print(cache.info().summary())
        return 0
    try:
        n, freed = cache.clear()
    except OSError as exc:
        raise InputError(f"cache folder {cache.cache_dir()}: {exc}") from None
    print(f"removed {n} cache entr{'y' if n == 1 else 'ies'} ({freed / 1e6:.1f} MB) from {cache.cache_dir()}")
    return 0
