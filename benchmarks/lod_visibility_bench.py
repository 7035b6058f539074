"""Visibility weights benchmark (issue 13, point 3): time and agreement of ``block_weights``.

Target: :func:`mrviewer.preprocess.lod.visibility.block_weights` <= 20 ms for a 512^3 volume (32^3 blocks)
on the 2-core machine. Measured on the 512^3 phantom (benchmarks/phantom.py) and the two real CTs,
presets bone and skin, several views; each time the median of ``--repeats`` runs (5):

* ``weights_ms``: ``block_weights`` with the defaults, TF applied inside (the whole cost);
* ``weights_cached_ms``: the same with the extinction kept (:func:`block_extinction`, per TF);
* ``extinction_ms``, ``floor_ms``: the per-TF parts (:func:`block_extinction`, :func:`floor_weights`).

Agreement with the reference ray caster (:func:`mrviewer.reference.block_contributions`, 192^2
rays at 1-voxel steps followed to the end, the same camera and TF) for a sweep of ray grids and
levels: Spearman rho of W against the reference's per-block largest T^2 (blocks its rays reach) and
against its contribution sum T*alpha (blocks it draws); ``share``: the reference's image
contribution in blocks with W >= 0.1; ``false_hidden``: blocks the reference sees with T^2 > 0.5
that get W < 0.1; ``false_seen``: blocks the reference reaches with T^2 < 1e-3 that get W > 0.1;
also for ``reduce="sum"``.

Usage::

    python -m benchmarks.lod_visibility_bench [--out benchmarks/results/lod-visibility-vm.json]
    python -m benchmarks.lod_visibility_bench --quick       # 128^3 phantom only, fewer cases
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np

from benchmarks.data import LABELS, SERIES, load_volume, series_path, write_json
from benchmarks.phantom import phantom_volume

PRESETS = ("bone", "skin")
VIEWS = ((0, 0), (90, 0), (180, 0), (60, 20))
SIZE = (512, 512)
TARGET_MS = 20.0


def _median_ms(fn, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * statistics.median(ts)


def _spearman(a, b):
    from scipy.stats import spearmanr
    if a.size < 3 or np.all(a == a[0]) or np.all(b == b[0]):
        return float("nan")
    return float(spearmanr(a, b)[0])


def agreement(w, con, tmax):
    drawn, reached = con > 0, tmax > 0
    t2 = tmax ** 2
    seen = t2 > 0.5
    hid = reached & (t2 < 1e-3)
    return {
        "rho_T2": _spearman(w[reached], t2[reached]),
        "rho_contribution": _spearman(w[drawn], con[drawn]),
        "share_w_ge_0.1": float(con[w >= 0.1].sum() / max(con.sum(), 1e-30)),
        "false_hidden": float(np.mean(w[seen] < 0.1)) if seen.any() else float("nan"),
        "false_seen": float(np.mean(w[hid] > 0.1)) if hid.any() else float("nan"),
        "blocks_reached": int(reached.sum()), "blocks_drawn": int(drawn.sum()),
    }


def run_volume(name, vol, repeats, sweep, ref_size):
    from mrviewer.preprocess.blocking import build_pyramid
    from mrviewer.camera import Camera, model_matrix
    from mrviewer.preprocess.lod.statistics import default_value_range, distortion_stats
    from mrviewer.preprocess.lod.visibility import (block_extinction, block_weights, cell_extinction, floor_weights,
                                                    spacing_of)
    from mrviewer.reference import block_contributions
    from mrviewer.transfer import load_preset

    pyr = build_pyramid(vol.voxels)
    model = model_matrix(vol.shape_xyz, vol.affine)
    stats = distortion_stats(vol.voxels, pyr, value_range=default_value_range(pyr, vol.modality))
    length = 8 * float(spacing_of(model, pyr).min())
    out = {"volume": name, "shape_zyx": list(vol.voxels.shape), "spacing": list(vol.spacing),
           "blocks": list(pyr.grid), "cases": [], "sweep": []}
    print(f"\n{name}: {vol.voxels.shape} voxels, {pyr.grid} blocks", flush=True)
    for preset in PRESETS:
        tf = load_preset(preset)
        block_weights(pyr, tf, Camera(), model, SIZE)                 # warm up
        ext_ms = _median_ms(lambda: block_extinction(pyr, tf), repeats)
        floor_ms = _median_ms(lambda: floor_weights(pyr, tf, model), max(1, repeats // 2))
        ext = block_extinction(pyr, tf)
        cell_ms = _median_ms(lambda: cell_extinction(stats, tf, length), repeats)
        cells = cell_extinction(stats, tf, length)
        for az, el in VIEWS:
            cam = Camera(azimuth=az, elevation=el)
            ms = _median_ms(lambda: block_weights(pyr, tf, cam, model, SIZE), repeats)
            cms = _median_ms(lambda: block_weights(pyr, tf, cam, model, SIZE, extinction=ext), repeats)
            w = block_weights(pyr, tf, cam, model, SIZE)
            case = {"preset": preset, "azimuth": az, "elevation": el, "weights_ms": ms,
                    "weights_cached_ms": cms, "extinction_ms": ext_ms, "floor_ms": floor_ms,
                    "cell_extinction_ms": cell_ms,
                    "blocks_w_gt_0": int(np.count_nonzero(w > 0)),
                    "blocks_w_gt_0.5": int(np.count_nonzero(w > 0.5))}
            out["cases"].append(case)
            print(f"  {preset:5s} az {az:4d} el {el:3d}: block_weights {ms:6.1f} ms (extinction kept "
                  f"{cms:5.1f}); extinction {ext_ms:5.1f} ms (cells' transmittance {cell_ms:5.1f} ms), "
                  f"floor {floor_ms:6.1f} ms; W>0 {case['blocks_w_gt_0']}, "
                  f"W>0.5 {case['blocks_w_gt_0.5']}", flush=True)
        for az, el in sweep:
            cam = Camera(azimuth=az, elevation=el)
            t = time.perf_counter()
            con, tmax = block_contributions(vol, tf, cam, ref_size, step=1.0, max_alpha=1.0)
            ref_s = time.perf_counter() - t
            for level in (2, 3):
                for rays in (48, 64, 96, 128):
                    for reduce in ("max", "sum", "max-cells"):
                        if reduce != "max" and (rays != 96 or level != 3):
                            continue
                        kw = {"reduce": "max", "extinction": cells} if reduce == "max-cells" else {"reduce": reduce}
                        ms = _median_ms(lambda: block_weights(pyr, tf, cam, model, ref_size, rays=rays,
                                                              level=level, **kw), 3)
                        w = block_weights(pyr, tf, cam, model, ref_size, rays=rays, level=level, **kw)
                        a = agreement(w, con, tmax)
                        a.update({"preset": preset, "azimuth": az, "elevation": el, "level": level,
                                  "rays": rays, "reduce": reduce, "weights_ms": ms, "reference_s": ref_s})
                        out["sweep"].append(a)
                        print(f"  {preset:5s} az {az:3d} el {el:2d} L{level} rays {rays:3d} {reduce}: {ms:5.1f} ms "
                              f"rho(T2) {a['rho_T2']:.3f} rho(contrib) {a['rho_contribution']:.3f} "
                              f"share {a['share_w_ge_0.1']:.4f} false hidden {a['false_hidden']:.3f} "
                              f"false seen {a['false_seen']:.3f}", flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", help="write the results as JSON")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="a 128^3 phantom, one sweep view")
    a = ap.parse_args(argv)
    res = {"benchmark": "lod_visibility", "target_ms_512^3": TARGET_MS, "viewport": list(SIZE),
           "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                       "python": platform.python_version(), "numpy": np.__version__},
           "date": time.strftime("%Y-%m-%d %H:%M"), "volumes": []}
    if a.quick:
        res["volumes"].append(run_volume("phantom 128^3", phantom_volume(128), 2, [(0, 0)], (96, 96)))
    else:
        res["volumes"].append(run_volume("phantom 512^3", phantom_volume(512), a.repeats,
                                         [(0, 0), (90, 20)], (192, 192)))
        for short in SERIES:
            name, path = LABELS[short], series_path(short)
            if path.is_dir():
                res["volumes"].append(run_volume(name, load_volume(short), a.repeats, [(0, 0)], (192, 192)))
            else:
                print(f"skipping {name}: {path} not found")
    worst = max(c["weights_ms"] for v in res["volumes"] for c in v["cases"])
    res["worst_weights_ms"] = worst
    print(f"\nworst block_weights time {worst:.1f} ms (target {TARGET_MS:g} ms for 512^3)")
    if a.out:
        write_json(a.out, res)
    return res


if __name__ == "__main__":
    main()
