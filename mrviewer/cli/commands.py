"""``mrviewer info | presets | preprocess | view | cache``."""
from __future__ import annotations

import sys

from ..errors import InputError, printable
from .scene import _crop, _projection, _read, _tf
from .snapshot import _backend_words


def cmd_info(args) -> int:
    from ..reading import describe
    vol = _read(args)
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
        words = _backend_words(rc)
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
    vol = _read(args)
    t_read = time.perf_counter() - t0
    tf = _tf(args, vol)
    view = None
    if args.lod == "view":
        from ..camera import Camera, model_matrix
        from ..preprocess.lod.strategy import View
        view = View(Camera(azimuth=args.azimuth, elevation=args.elevation, zoom=args.zoom),
                    model_matrix(vol.shape_xyz, vol.affine), (512, 512))
    from ..camera import model_matrix
    from ..crop import block_mask
    from ..preprocess.blocking import block_grid
    from ..projection import classification
    projection, crop = _projection(args, vol), _crop(args, vol)
    region = block_mask(crop, model_matrix(vol.shape_xyz, vol.affine), vol.shape_xyz, args.block,
                        block_grid(vol.voxels.shape, args.block)).ravel()
    pre = preprocess(vol, classification(projection, tf, vol.value_range), args.budget, block_size=args.block,
                     use_cache=not args.no_cache, lod=args.lod or "tf", view=view, projection=projection,
                     region=region)
    r = pre.report
    for note in vol.notes + r.warnings:
        print(f"mrviewer: note: {printable(note)}", file=sys.stderr)
    total = t_read + pre.timings["metadata"] + pre.timings["pack"]
    nx, ny, nz = vol.shape_xyz
    print(f"volume   {printable(vol.source)}: {nx}x{ny}x{nz} {vol.voxels.dtype}, preset {tf.name}, "
          f"budget {args.budget:g} MB")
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
    from ..viewer import Script, check_display, run_viewer
    check_display()                      # before reading: no display is a one-line error, exit 2
    if args.script:
        Script.load(args.script)         # a bad script fails before the window opens
    from pathlib import Path
    if not Path(args.screenshot_dir).is_dir():
        raise InputError(f"--screenshot-dir {args.screenshot_dir}: not a folder")
    vol = _read(args)
    tf = _tf(args, vol)
    args.projection, args.crop_box = _projection(args, vol), _crop(args, vol)
    return run_viewer(vol, tf, args)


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
