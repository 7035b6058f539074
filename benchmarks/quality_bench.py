"""Quality against budget: NB and II against the full-resolution render, budgets 100 % .. 1 %.

For each volume and TF preset: one full-resolution reference per camera (``full`` mode, one
single-resolution texture), then for each texture budget (a share of the volume's bytes: 100,
50, 25, 12, 6, 3, 1.5, 1 %) the LOD selection and packing at that budget (the block pyramid is
built once and reused) and the NB and II renders of the same cameras. Metrics
(:mod:`mrviewer.metrics`) pooled over the cameras: PSNR (dB, RGB), mean CIELUV Delta E*uv, and
the share of pixels with Delta E > 6 (clearly visible), over the whole image; the mean Delta E
over the foreground (pixels not background in either image) is recorded too.

    python -m benchmarks.quality_bench --size 192              # the real CTs, CT-Bone and skin
    python -m benchmarks.quality_bench --data-dir .devdata     # CTs packed by transport.py

From Python: ``run({"chest": vol}, ctx=ctx, size=128)`` returns the dict the JSON holds;
``plot(result, path)`` draws the PNG, ``markdown(result)`` the table.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.data import load_volume
from mrviewer.preprocess.request import PreprocessRequest

BUDGETS_PCT = (100.0, 50.0, 25.0, 12.0, 6.0, 3.0, 1.5, 1.0)
PRESETS = ("CT-Bone", "skin")
CAMERAS = ({"azimuth": 20.0, "elevation": 10.0, "zoom": 1.2}, {"azimuth": 200.0, "elevation": 10.0, "zoom": 1.2})
EXAMPLE_PCT = 3.0


def _cam(c):
    from mrviewer.camera import Camera
    return Camera(azimuth=c["azimuth"], elevation=c["elevation"], zoom=c.get("zoom", 1.0))


def _metrics(test: list, ref: list) -> dict:
    from mrviewer.metrics import compare, delta_e_luv
    t, r = np.stack(test), np.stack(ref)
    out = compare(t, r)
    fg = (t[..., :3].max(axis=-1) > 0.02) | (r[..., :3].max(axis=-1) > 0.02)
    de = delta_e_luv(t, r)
    out["mean_de_fg"] = float(de[fg].mean()) if fg.any() else 0.0
    out["fg_share"] = float(fg.mean())
    out["per_camera"] = [{k: v for k, v in compare(a, b).items()} for a, b in zip(test, ref)]
    return out


def run(volumes: dict, *, ctx=None, presets=PRESETS, budgets_pct=BUDGETS_PCT, size: int = 192,
        cameras=CAMERAS, deadline: float | None = None, example_pct: float | None = EXAMPLE_PCT,
        keep_examples: bool = True, verbose: bool = True, labels: dict | None = None) -> dict:
    """Quality of NB and II against full for every volume x preset x budget.

    ``volumes``: short name -> mrviewer Volume (``labels``: short name -> long name for tables,
    default the short name). ``deadline``: ``time.monotonic()`` after which the
    remaining budgets are recorded as skipped. Returns ``{"cases": [...], ...}``; with
    ``keep_examples`` each case holds (in ``_examples``, not JSON) the full, NB and II images of
    the first camera at ``example_pct`` (the nearest budget) for :func:`plot_examples`.
    """
    from mrviewer.render.context import create_context, gl_info
    from mrviewer.render.volume_object import MultiResolutionObject, VolumeRenderObject
    from mrviewer.render.raycast import RayCaster
    from mrviewer.transfer import load_preset
    own = ctx is None
    if own:
        ctx = create_context(330)
    sz = (int(size), int(size))
    res = {"size": list(sz), "cameras": [dict(c) for c in cameras], "budgets_pct": list(budgets_pct),
           "presets": list(presets), "step_voxels": 0.5, "shading": True, "gl": gl_info(ctx), "cases": []}
    ex_pct = None
    if example_pct is not None and budgets_pct:
        ex_pct = min(budgets_pct, key=lambda b: abs(np.log(b / example_pct)))
    rc = RayCaster(ctx)
    try:
        for vname, vol in volumes.items():
            nbytes = vol.voxels.nbytes
            multi = None
            try:
                for preset in presets:
                    tf = load_preset(preset)
                    case = {"volume": vname, "label": (labels or {}).get(vname, vname),
                            "dims_xyz": list(vol.shape_xyz), "bytes": int(nbytes), "preset": preset, "rows": []}
                    res["cases"].append(case)
                    if deadline is not None and time.monotonic() > deadline:
                        case["skipped"] = "time budget"
                        continue
                    t0 = time.perf_counter()
                    full = VolumeRenderObject.of(ctx, vol, tf)
                    try:
                        refs = [rc.render(full, _cam(c), sz, mode="full") for c in cameras]
                    finally:
                        full.release()
                    case["reference_s"] = time.perf_counter() - t0
                    for b in budgets_pct:
                        mb = nbytes * b / 100.0 / 2 ** 20
                        if deadline is not None and time.monotonic() > deadline:
                            case["rows"].append({"budget_pct": b, "budget_mb": mb, "skipped": "time budget"})
                            continue
                        t1 = time.perf_counter()
                        if multi is None:
                            request = PreprocessRequest(strategy="thesis", use_cache=False, progress=False)
                            multi = MultiResolutionObject.of(ctx, vol, tf, request, budget_mb=mb)
                        else:
                            if multi.tf is not tf:
                                multi.budget_mb = mb
                                multi.set_transfer_function(tf)
                            else:
                                multi.set_budget(mb)
                        t_pack = time.perf_counter() - t1
                        r = multi.report
                        row = {"budget_pct": b, "budget_mb": mb, "B": list(r.counts), "invisible": r.invisible,
                               "n_blocks": r.n_blocks, "reduction": r.reduction, "atlas_mb": r.atlas_mb,
                               "packed_pct_of_volume": 100.0 * r.packed_voxels / max(r.full_voxels, 1),
                               "warnings": list(r.warnings), "pack_s": t_pack}
                        for mode in ("nb", "ii"):
                            imgs = [rc.render(multi, _cam(c), sz, mode=mode) for c in cameras]
                            row[mode] = _metrics(imgs, refs)
                            if keep_examples and b == ex_pct:
                                case.setdefault("_examples", {"budget_pct": b, "full": refs[0]})[mode] = imgs[0]
                        row["render_s"] = time.perf_counter() - t1 - t_pack
                        case["rows"].append(row)
                        if verbose:
                            print(f"  quality {vname:10s} {preset:8s} {b:5.1f} % ({mb:7.2f} MB, B {r.counts}, "
                                  f"{r.reduction:6.1f}:1): NB {row['nb']['psnr']:5.1f} dB "
                                  f"dE {row['nb']['mean_de']:.2f} "
                                  f"| II {row['ii']['psnr']:5.1f} dB dE {row['ii']['mean_de']:.2f}",
                                  file=sys.stderr, flush=True)
            finally:
                if multi is not None:
                    multi.release()
    finally:
        rc.release()
        if own:
            ctx.release()
    return res


def strip_examples(res: dict) -> dict:
    """A copy fit for JSON (without the example images)."""
    out = dict(res)
    out["cases"] = [{k: v for k, v in c.items() if not k.startswith("_")} for c in res["cases"]]
    return out


# --------------------------------------------------------------------------------------------
# figures and table
# --------------------------------------------------------------------------------------------
def plot(res: dict, path: Path, title: str = "") -> str:
    """PSNR, mean Delta E and share of Delta E > 6 against the budget (log axis), NB dashed, II solid."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.8))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, case in enumerate(c for c in res["cases"] if c.get("rows")):
        rows = [r for r in case["rows"] if "nb" in r]
        if not rows:
            continue
        x = [r["budget_pct"] for r in rows]
        col = colors[i % len(colors)]
        label = f"{case['volume']}, {case['preset']}"
        for mode, ls in (("nb", "--"), ("ii", "-")):
            psnr = [min(r[mode]["psnr"], 80.0) for r in rows]   # inf (identical) drawn at 80 dB
            axes[0].plot(x, psnr, ls, color=col, marker="o", ms=3, label=f"{label} {mode.upper()}")
            axes[1].plot(x, [r[mode]["mean_de"] for r in rows], ls, color=col, marker="o", ms=3)
            axes[2].plot(x, [100 * r[mode]["share_de_gt6"] for r in rows], ls, color=col, marker="o", ms=3)
    for ax, yl in zip(axes, ("PSNR against full (dB)", "mean CIELUV \u0394E", "pixels with \u0394E > 6 (%)")):
        ax.set_xscale("log")
        ax.set_xlabel("texture budget (% of the volume's bytes)")
        ax.set_ylabel(yl)
        ax.invert_xaxis()
        ax.grid(True, which="both", alpha=0.3)
        ax.set_xticks([100, 50, 25, 12, 6, 3, 1.5, 1])
        ax.get_xaxis().set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, loc="lower center", ncol=4, frameon=False)
    fig.suptitle(title or f"NB (dashed) and II (solid) against full, {res['size'][0]}x{res['size'][1]}, "
                          f"{len(res['cameras'])} cameras", fontsize=10)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return str(path)


def plot_examples(res: dict, path: Path, title: str = "") -> str | None:
    """Per case: full | NB | II at the example budget | II's Delta E map (0..12)."""
    from mrviewer.metrics import delta_e_luv
    cases = [c for c in res["cases"] if "_examples" in c and "nb" in c["_examples"] and "ii" in c["_examples"]]
    if not cases:
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(cases), 4, figsize=(10, 2.6 * len(cases)), squeeze=False)
    for row, c in zip(axes, cases):
        ex = c["_examples"]
        rr = next((r for r in c["rows"] if r.get("budget_pct") == ex["budget_pct"] and "nb" in r), None)
        red = f", {rr['reduction']:.0f}:1" if rr else ""
        for ax, (lab, img) in zip(row[:3], (("full", ex["full"]), (f"NB {ex['budget_pct']:g} %{red}", ex["nb"]),
                                           (f"II {ex['budget_pct']:g} %", ex["ii"]))):
            ax.imshow(np.clip(img[..., :3], 0, 1), interpolation="nearest")
            ax.set_title(f"{c['volume']} {c['preset']}: {lab}", fontsize=7)
            ax.axis("off")
        im = row[3].imshow(delta_e_luv(ex["ii"], ex["full"]), cmap="magma", vmin=0, vmax=12)
        row[3].set_title("\u0394E of II (0..12)", fontsize=7)
        row[3].axis("off")
        fig.colorbar(im, ax=row[3], fraction=0.046)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return str(path)


def markdown(res: dict) -> str:
    lines = ["| volume | preset | budget % | MB | B0 | B1 | B2 | B3 | B4 | reduction | NB PSNR | NB ΔE | NB ΔE>6 | "
             "II PSNR | II ΔE | II ΔE>6 |", "|" + "---|" * 16]
    for c in res["cases"]:
        if c.get("skipped"):
            lines.append(f"| {c.get('label', c['volume'])} | {c['preset']} | skipped: {c['skipped']} |" + " |" * 13)
            continue
        for r in c["rows"]:
            if "nb" not in r:
                lines.append(f"| {c.get('label', c['volume'])} | {c['preset']} | {r['budget_pct']:g} | "
                             f"{r['budget_mb']:.1f} | skipped: {r.get('skipped')} |" + " |" * 11)
                continue
            B = r["B"]

            def f(m):
                p = r[m]["psnr"]
                p = float(p)                    # "inf" from a JSON file, too
                ps = "∞" if not np.isfinite(p) else f"{p:.1f}"
                return f"{ps} | {r[m]['mean_de']:.2f} | {100 * r[m]['share_de_gt6']:.1f} %"
            lines.append(f"| {c.get('label', c['volume'])} | {c['preset']} | {r['budget_pct']:g} | "
                         f"{r['budget_mb']:.1f} | " + " | ".join(str(b) for b in B)
                         + f" | {r['reduction']:.1f}:1 | {f('nb')} | {f('ii')} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volumes", nargs="+", default=["chest", "head"])
    ap.add_argument("--data-dir", type=Path, default=None)
    ap.add_argument("--presets", nargs="+", default=list(PRESETS))
    ap.add_argument("--budgets", nargs="+", type=float, default=list(BUDGETS_PCT))
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--plot", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    vols = {n: load_volume(n, a.data_dir) for n in a.volumes}
    res = run(vols, presets=a.presets, budgets_pct=a.budgets, size=a.size)
    print(markdown(res))
    if a.plot:
        plot(res, a.plot)
    if a.json:
        a.json.write_text(json.dumps(strip_examples(res), indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
