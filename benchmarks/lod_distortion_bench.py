"""Distortion table D[b, l] (mrviewer.preprocess.lod.distortion): speed of the fast path, agreement with the exact one.

For each real CT (LIDC-IDRI-0001 chest, CPTAC-GBM head) and each TF (CT-Bone, skin):

* build time, entry size and pair count of the TF-independent statistics (once per volume);
* time of :func:`distortion_table` after a TF change (best and median of repeats);
* fast vs exact (same reconstruction): Spearman rank correlation over the visible blocks' levels
  1..4, relative L1 error sum|D~ - D| / sum D, and the largest relative error of the blocks with
  D >= 1 % of the largest;
* nearest vs trilinear exact: Spearman rank correlation (does nearest rank blocks like trilinear?).

Usage: ``python -m benchmarks.lod_distortion_bench [--data DIR] [--bins 256] [--out results.json]``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.data import SERIES, SHARED_DATA, load_volume
from mrviewer.preprocess.blocking import build_pyramid
from mrviewer.preprocess.lod.distortion import binning_error, distortion_table, exact_distortion
from mrviewer.preprocess.lod.statistics import RECONSTRUCTIONS, default_value_range, distortion_stats
from mrviewer.transfer import load_preset

DATASETS = tuple(SERIES.values())
TFS = ("CT-Bone", "skin")


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation (average ranks for ties), numpy only."""
    def ranks(x):
        order = np.argsort(x, kind="stable")
        r = np.empty(x.size, np.float64)
        r[order] = np.arange(x.size)
        xs = x[order]
        starts = np.flatnonzero(np.r_[True, xs[1:] != xs[:-1]])
        ends = np.r_[starts[1:], x.size]
        avg = (starts + ends - 1) / 2.0
        r[order] = np.repeat(avg, ends - starts)
        return r
    ra, rb = ranks(np.asarray(a, float)), ranks(np.asarray(b, float))
    return float(np.corrcoef(ra, rb)[0, 1]) if a.size > 1 else float("nan")


def timed(f, repeats: int = 1):
    ts, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t)
    return out, ts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(SHARED_DATA))
    ap.add_argument("--bins", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--datasets", nargs="*", default=list(DATASETS))
    ap.add_argument("--out", help="write the results as JSON here")
    args = ap.parse_args(argv)

    rows, builds, alloc_rows = [], [], []
    try:
        from mrviewer.preprocess.lod.allocation import allocate
    except ImportError:
        allocate = None
    for name in args.datasets:
        vol = load_volume(name, args.data)
        v = vol.voxels
        pyr, tp = timed(lambda: build_pyramid(v, 16))
        vr = default_value_range(pyr, vol.modality)
        stats = {}
        for rec in RECONSTRUCTIONS:
            stats[rec], tb = timed(lambda: distortion_stats(v, pyr, args.bins, rec, value_range=vr), 2)
            builds.append({"data": name, "shape": list(v.shape), "reconstruction": rec, "bins": args.bins,
                           "value_range": list(vr), "pyramid_s": tp[0], "stats_build_s": min(tb),
                           "nnz": stats[rec].nnz, "stats_mb": stats[rec].nbytes / 1e6})
            print(f"{name} {rec}: stats build {min(tb):.2f} s (pyramid {tp[0]:.2f} s), {stats[rec].nnz} pairs, "
                  f"{stats[rec].nbytes / 1e6:.1f} MB, bins over {vr}", flush=True)
        for tfname in TFS:
            tf = load_preset(tfname)
            vis = np.asarray(tf.visible(pyr.bmin, pyr.bmax), bool)
            exact = {}
            for rec in RECONSTRUCTIONS:
                exact[rec], te = timed(lambda: exact_distortion(v, pyr, tf, rec))
                Df, tt = timed(lambda: distortion_table(stats[rec], tf), args.repeats)
                De = exact[rec]
                a, b = De[vis, 1:].ravel(), Df[vis, 1:].ravel()
                big = a >= 0.01 * a.max() if a.size else a.astype(bool)
                row = {"data": name, "tf": tfname, "reconstruction": rec, "visible_blocks": int(vis.sum()),
                       "n_blocks": pyr.n_blocks, "table_ms_best": 1e3 * min(tt),
                       "table_ms_median": 1e3 * float(np.median(tt)),
                       "exact_s": te[0], "spearman_fast_exact": spearman(a, b),
                       "rel_l1": float(np.abs(a - b).sum() / max(a.sum(), 1e-300)),
                       "max_rel_big": float((np.abs(a - b)[big] / a[big]).max()) if big.any() else 0.0,
                       "eps": binning_error(stats[rec], tf)}
                rows.append(row)
            a, b = exact["nearest"][vis, 1:].ravel(), exact["trilinear"][vis, 1:].ravel()
            rho = spearman(a, b)
            for r in rows[-2:]:
                r["spearman_nearest_trilinear"] = rho
            print(f"  {tfname}: nearest vs trilinear exact Spearman {rho:.4f}", flush=True)
            if allocate is not None:
                tables = {"exact trilinear": exact["trilinear"], "exact nearest": exact["nearest"],
                          "fast trilinear": distortion_table(stats["trilinear"], tf),
                          "fast nearest": distortion_table(stats["nearest"], tf)}
                for ratio in (8, 32):
                    budget = int(np.prod(v.shape)) // ratio
                    res = {"data": name, "tf": tfname, "reduction": ratio}
                    for label, D in tables.items():
                        lv, _ = allocate(D, vis, 16, budget)
                        ok = lv >= 0
                        res[label] = float(exact["trilinear"][np.flatnonzero(ok), lv[ok]].sum())
                    alloc_rows.append(res)
                    print(f"  {tfname} {ratio}:1 exact trilinear D of the LOD chosen by: " +
                          ", ".join(f"{k} {res[k]:.4g}" for k in tables), flush=True)

    hdr = (f"{'data':30s} {'TF':8s} {'recon':9s} {'vis':>6s} {'table ms':>9s} {'exact s':>8s} "
           f"{'rho f/e':>8s} {'L1 rel':>7s} {'max rel':>8s} {'eps':>6s} {'rho n/t':>8s}")
    print("\n" + hdr)
    for r in rows:
        print(f"{r['data']:30s} {r['tf']:8s} {r['reconstruction']:9s} {r['visible_blocks']:6d} "
              f"{r['table_ms_best']:9.1f} {r['exact_s']:8.1f} {r['spearman_fast_exact']:8.4f} {r['rel_l1']:7.4f} "
              f"{r['max_rel_big']:8.4f} {r['eps']:6.3f} {r['spearman_nearest_trilinear']:8.4f}")
    if allocate is not None:
        psnr_note = ("LOD quality without rendering: the exact trilinear D summed over the levels that "
                     "mrviewer.preprocess.lod.allocation.allocate chooses from each table "
                     "(no PSNR: that needs the renderer)")
        print(f"\n{'data':30s} {'TF':8s} {'ratio':>5s} " + " ".join(f"{k:>16s}" for k in
              ("exact trilinear", "exact nearest", "fast trilinear", "fast nearest")))
        for r in alloc_rows:
            print(f"{r['data']:30s} {r['tf']:8s} {r['reduction']:5d} " + " ".join(
                f"{r[k]:16.5g}" for k in ("exact trilinear", "exact nearest", "fast trilinear", "fast nearest")))
    else:
        psnr_note = "mrviewer.preprocess.lod.allocation not available: the LOD each table gives is not compared"
    print("\n" + psnr_note)
    if args.out:
        machine = {"platform": platform.platform(), "cpus": os.cpu_count(), "python": sys.version.split()[0],
                   "numpy": np.__version__}
        Path(args.out).write_text(json.dumps({"machine": machine, "builds": builds, "rows": rows,
                                              "allocation": alloc_rows, "note": psnr_note}, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
