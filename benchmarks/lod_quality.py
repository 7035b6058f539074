"""Image quality of the three LOD strategies at the same budget: thesis, tf and view.

For each volume, TF preset, budget (a reduction of the volume's bytes, ~8:1 and ~30:1) and
camera (four around the patient): the ``full`` render is the reference; the LOD is chosen by
each strategy (``view`` for that camera) at the same budget, and II renders the same camera.
Metrics (:mod:`mrviewer.metrics`): PSNR (dB), mean CIELUV Delta E*uv, share of pixels with
Delta E > 6. For ``view`` the same levels are also rendered from a camera 45 degrees of azimuth
away (``view+45``): the view-independent floor must keep that within 1 dB of ``thesis`` there.

    python -m benchmarks.lod_quality --size 256 --out results.json     # both real CTs
    python -m benchmarks.lod_quality --volumes sample --size 128        # the embedded sample
    python -m benchmarks.lod_quality --data-dir .devdata --size 512     # CTs packed by transport.py

Prints one line per case and a markdown table; ``--plot`` draws PSNR against budget.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.data import load_volume, write_json
from mrviewer.modes import LodStrategy
from mrviewer.camera import Camera
from mrviewer.render.context import create_context, gl_info
from mrviewer.metrics import compare
from mrviewer.render.volume_object import MultiResolutionObject, VolumeRenderObject
from mrviewer.preprocess.pipeline import load_or_build_pyramid
from mrviewer.render.raycast import RayCaster
from mrviewer.transfer import load_preset
from mrviewer.preprocess.request import PreprocessRequest
from mrviewer.preprocess.lod.strategy import View

STRATEGIES = LodStrategy.choices()
AZIMUTHS = (0.0, 90.0, 180.0, 270.0)
OFFSET_DEG = 45.0


def run(volumes, presets=("CT-Bone", "skin"), ratios=(8.0, 30.0), azimuths=AZIMUTHS, size: int = 256,
        elevation: float = 10.0, zoom: float = 1.2, ctx=None, data_dir=None, verbose=True) -> dict:
    own = ctx is None
    ctx = ctx or create_context()
    rc = RayCaster(ctx)
    sz = (size, size)
    res = {"gl": gl_info(ctx), "size": list(sz), "elevation": elevation, "zoom": zoom, "offset_deg": OFFSET_DEG,
           "date": time.strftime("%Y-%m-%d"), "rows": []}
    try:
        for vname in volumes:
            vol = load_volume(vname, data_dir)
            load_or_build_pyramid(vol, 16, use_cache=True, progress=False)   # cached: lod_s times the LOD alone
            for preset in presets:
                tf = load_preset(preset)
                cams = [Camera(azimuth=a, elevation=elevation, zoom=zoom) for a in azimuths]
                offs = [Camera(azimuth=a + OFFSET_DEG, elevation=elevation, zoom=zoom) for a in azimuths]
                with VolumeRenderObject.of(ctx, vol, tf) as full:
                    refs = [rc.render(full, c, sz, mode="full") for c in cams]
                    refs_off = [rc.render(full, c, sz, mode="full") for c in offs]
                for ratio in ratios:
                    mb = vol.voxels.nbytes / ratio / 2 ** 20
                    for k, cam in enumerate(cams):
                        for strategy in STRATEGIES:
                            t0 = time.perf_counter()
                            view = View.of(cam, vol, sz) if strategy == "view" else None
                            request = PreprocessRequest(strategy=strategy, view=view, progress=False)
                            obj = MultiResolutionObject.of(ctx, vol, tf, request, budget_mb=mb)
                            obj_s = time.perf_counter() - t0
                            try:
                                r = obj.report
                                row = {"volume": vname, "preset": preset, "ratio": ratio, "budget_mb": mb,
                                       "azimuth": cam.azimuth, "strategy": strategy, "B": list(r.counts),
                                       "reduction": r.reduction, "packed_voxels": r.packed_voxels, "lod_s": obj_s}
                                row.update(compare(rc.render(obj, cam, sz, mode="ii"), refs[k]))
                                off = compare(rc.render(obj, offs[k], sz, mode="ii"), refs_off[k])
                                row["off45"] = {key: off[key] for key in ("psnr", "mean_de", "share_de_gt6")}
                            finally:
                                obj.release()
                            res["rows"].append(row)
                            if verbose:
                                print(f"{vname:6s} {preset:8s} {ratio:4.0f}:1 az {cam.azimuth:5.0f} {strategy:6s} "
                                      f"({r.reduction:5.1f}:1) PSNR {row['psnr']:5.1f} dB dE {row['mean_de']:5.2f} "
                                      f">6 {100 * row['share_de_gt6']:4.1f} %  | +45: {row['off45']['psnr']:5.1f} dB",
                                      flush=True)
    finally:
        rc.release()
        if own:
            ctx.release()
    return res


def summary(res: dict) -> list[dict]:
    """Per volume x preset x ratio: the mean over cameras of each strategy, and view's gains."""
    out = []
    keys = sorted({(r["volume"], r["preset"], r["ratio"]) for r in res["rows"]})
    for v, p, q in keys:
        rows = [r for r in res["rows"] if (r["volume"], r["preset"], r["ratio"]) == (v, p, q)]
        s = {"volume": v, "preset": p, "ratio": q}
        for st in STRATEGIES:
            rr = [r for r in rows if r["strategy"] == st]
            s[st] = {m: float(np.mean([r[m] for r in rr])) for m in ("psnr", "mean_de", "share_de_gt6")}
            s[st]["off45_psnr"] = float(np.mean([r["off45"]["psnr"] for r in rr]))
        by_cam = {}
        for r in rows:
            by_cam.setdefault(r["azimuth"], {})[r["strategy"]] = r
        s["view_gain_min_db"] = float(min(c["view"]["psnr"] - c["thesis"]["psnr"] for c in by_cam.values()))
        s["off45_margin_min_db"] = float(min(c["view"]["off45"]["psnr"] - c["thesis"]["off45"]["psnr"]
                                             for c in by_cam.values()))
        out.append(s)
    return out


def markdown(res: dict) -> str:
    lines = ["| volume | preset | budget | thesis PSNR / dE / >6 | tf | view | view - thesis (worst camera) "
             "| 45 deg away: view - thesis (worst) |", "|---|---|---|---|---|---|---|---|"]
    for s in summary(res):
        cell = lambda st: (f"{s[st]['psnr']:.1f} / {s[st]['mean_de']:.2f} / "  # noqa: E731
                           f"{100 * s[st]['share_de_gt6']:.1f} %")
        lines.append(f"| {s['volume']} | {s['preset']} | {s['ratio']:.0f}:1 | {cell('thesis')} | {cell('tf')} | "
                     f"{cell('view')} | {s['view_gain_min_db']:+.1f} dB | {s['off45_margin_min_db']:+.1f} dB |")
    return "\n".join(lines)


def plot(res: dict, path: Path) -> None:
    """PSNR of II against full over the budget (reduction ratio), one panel per volume x preset,
    the three strategies as lines (means over the cameras); view 45 degrees away dotted."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cases = sorted({(r["volume"], r["preset"]) for r in res["rows"]})
    fig, axes = plt.subplots(1, len(cases), figsize=(4.2 * len(cases), 3.8), squeeze=False)
    for ax, (v, p) in zip(axes[0], cases):
        rows = [r for r in res["rows"] if (r["volume"], r["preset"]) == (v, p)]
        ratios = sorted({r["ratio"] for r in rows})
        for st, style in (("thesis", "s-"), ("tf", "^-"), ("view", "o-")):
            y = [np.mean([r["psnr"] for r in rows if r["strategy"] == st and r["ratio"] == q]) for q in ratios]
            ax.plot(ratios, y, style, ms=4, label=st)
        y45 = [np.mean([r["off45"]["psnr"] for r in rows if r["strategy"] == "view" and r["ratio"] == q])
               for q in ratios]
        ax.plot(ratios, y45, "o:", ms=3, color="C2", alpha=0.7, label="view, 45\u00b0 away")
        ax.set_xscale("log")
        ax.set_xticks(ratios)
        ax.get_xaxis().set_major_formatter(matplotlib.ticker.FuncFormatter(lambda q, _: f"{q:g}:1"))
        ax.get_xaxis().set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("data reduction (budget)")
        ax.set_ylabel("PSNR of II against full (dB)")
        ax.set_title(f"{v}, {p}", fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"LOD strategies at the same budget, {res['size'][0]}x{res['size'][1]}, "
                 f"{res['gl']['GL_RENDERER']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volumes", nargs="+", default=["chest", "head"])
    ap.add_argument("--presets", nargs="+", default=["CT-Bone", "skin"])
    ap.add_argument("--ratios", nargs="+", type=float, default=[8.0, 30.0])
    ap.add_argument("--azimuths", nargs="+", type=float, default=list(AZIMUTHS))
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--data-dir", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--plot", type=Path, default=None, help="PNG of PSNR against budget")
    a = ap.parse_args(argv)
    res = run(a.volumes, a.presets, a.ratios, a.azimuths, a.size, data_dir=a.data_dir)
    res["summary"] = summary(res)
    print(markdown(res))
    if a.out:
        write_json(a.out, res)
    if a.plot:
        plot(res, a.plot)
        print(f"wrote {a.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
