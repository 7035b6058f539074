"""The peer's comparison: mrviewer's pictures and fps against VTK's (:mod:`benchmarks.vtk_peer`).

Per API, viewport and mode: PSNR and CIELUV Delta E (:func:`mrviewer.metrics.compare`), silhouette
IoU and centroid / bounding-box offsets (:func:`alignment`), the fps ratio mrviewer / VTK; and the
pictures side by side with their difference (:func:`side_by_side`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _mask(img: np.ndarray, thr: float = 0.02) -> np.ndarray:
    return np.asarray(img, np.float64)[..., :3].max(axis=-1) > thr


def alignment(a: np.ndarray, b: np.ndarray) -> dict:
    """Do the two pictures line up? Silhouette IoU and centroid / bounding-box offsets in pixels."""
    ma, mb = _mask(a), _mask(b)
    inter, union = np.logical_and(ma, mb).sum(), np.logical_or(ma, mb).sum()
    out = {"silhouette_iou": float(inter / union) if union else None}
    if ma.any() and mb.any():
        ya, xa = np.nonzero(ma)
        yb, xb = np.nonzero(mb)
        out["centroid_offset_px"] = [float(xb.mean() - xa.mean()), float(yb.mean() - ya.mean())]
        out["bbox_a_xyxy"] = [int(xa.min()), int(ya.min()), int(xa.max()), int(ya.max())]
        out["bbox_b_xyxy"] = [int(xb.min()), int(yb.min()), int(xb.max()), int(yb.max())]
    return out


def side_by_side(panels: list[tuple[str, np.ndarray]], path: Path, title: str = "") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.6), squeeze=False)
    for ax, (label, img) in zip(axes[0], panels):
        ax.imshow(np.clip(img[..., :3], 0, 1), interpolation="nearest")
        ax.set_title(label, fontsize=8)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _mrv_row(mrv: dict, mode: str, backend: str, size) -> dict | None:
    for r in mrv.get("rows", []):
        if r["mode"] == mode and r["backend"] == backend and tuple(r["size"]) == tuple(size):
            return r
    return None


def _vtk_row(v: dict, size) -> dict | None:
    for r in v.get("sizes", []):
        if tuple(r["size"]) == tuple(size):
            return r
    return None


def _compare(out: dict, sizes) -> None:
    from mrviewer.metrics import compare
    mrv = out.get("mrviewer", {})
    out["compare"], out["ratios"] = [], []
    if mrv.get("status") != "ok":
        return
    backends = sorted({r["backend"] for r in mrv["rows"]})
    for api, v in out["vtk"].items():
        if v.get("status") != "ok":
            continue
        for size in sizes:
            vr = _vtk_row(v, size)
            if vr is None:
                continue
            vimg = np.load(vr["picture"])
            for mode in ("full", "nb", "ii"):
                for backend in backends:
                    mr = _mrv_row(mrv, mode, backend, size)
                    if mr is None:
                        continue
                    if backend == ("fragment" if "fragment" in backends else backends[0]):
                        mimg = np.load(mr["picture"])
                        c = compare(mimg, vimg)
                        c.update(alignment(mimg, vimg))
                        out["compare"].append({"api": api, "size": list(size), "mode": mode, "backend": backend,
                                               **c})
                    if mr.get("fps") and vr.get("fps"):
                        out["ratios"].append({"api": api, "size": list(size), "mode": mode, "backend": backend,
                                              "mrviewer_fps": mr["fps"], "vtk_fps": vr["fps"],
                                              "ratio": mr["fps"] / vr["fps"],
                                              "first_frame_mrviewer_s": mr.get("first_frame_s"),
                                              "first_frame_vtk_s": v.get("first_frame_s")})
            vr["picture_loaded"] = True


def _figure(out: dict, size, path: Path) -> str | None:
    mrv = out.get("mrviewer", {})
    if mrv.get("status") != "ok":
        return None
    panels = []
    backend = "fragment" if any(r["backend"] == "fragment" for r in mrv["rows"]) else mrv["rows"][0]["backend"]
    for mode in ("full", "ii"):
        r = _mrv_row(mrv, mode, backend, size)
        if r is not None:
            fps = f", {r['fps']:.2f} fps" if r.get("fps") else ""
            budget = "" if mode == "full" else f" ({out['budget_mb']:g} MB)"
            panels.append((f"mrviewer {mode}{budget}{fps}", np.load(r["picture"])))
    vimg = None
    for api, v in out["vtk"].items():
        vr = _vtk_row(v, size) if v.get("status") == "ok" else None
        if vr is not None:
            vimg = np.load(vr["picture"])
            fps = f", {vr['fps']:.2f} fps" if vr.get("fps") else ""
            panels.append((f"VTK {v.get('vtk_version', '')} ({api}){fps}", vimg))
            break
    if vimg is not None and panels:
        diff = np.abs(panels[0][1][..., :3] - vimg[..., :3])
        panels.append(("|mrviewer full - VTK| x 4", np.clip(4 * diff, 0, 1)))
    if not panels:
        return None
    gl = mrv.get("gl", {}).get("GL_RENDERER", "")
    side_by_side(panels, path, f"{out['volume']}, {out['preset']}, {size[0]}x{size[1]}, 0.5-voxel steps, "
                               f"shaded, one headlight; {gl}")
    return str(path)
