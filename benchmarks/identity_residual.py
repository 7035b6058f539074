"""Residual of the eq. 4.6 identity (II with every block at level 0 vs full) on this machine's GL.

On llvmpipe the texture filter works in float and the residual is ~1e-6; a GPU's texture unit
interpolates with few-bit fixed-point weights, which this measures. Also checks that the compute
backend gives the fragment backend's image. Prints and writes JSON.

    python -m benchmarks.identity_residual                     # prints the cases
    python -m benchmarks.identity_residual /tmp/identity.json  # and writes them as JSON
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mrviewer.camera import Camera
from mrviewer.render.context import create_context, gl_info
from mrviewer.render.volume_object import MultiResolutionObject, VolumeRenderObject
from mrviewer.render.raycast import RayCaster
from mrviewer.reading import read_volume, sample_path
from mrviewer.transfer import load_preset
from mrviewer.preprocess.request import LevelChoice, PreprocessRequest


def main(out=None) -> dict:
    ctx = create_context(330)
    vol = read_volume(sample_path())
    res = {"gl": gl_info(ctx), "cases": []}
    for preset in ("CT-Bone", "skin"):
        tf = load_preset(preset)
        full = VolumeRenderObject.of(ctx, vol, tf)
        request = PreprocessRequest(levels=LevelChoice(per_block=0, pack_invisible=True), use_cache=False,
                                    progress=False)
        multi = MultiResolutionObject.of(ctx, vol, tf, request)
        backends = ["fragment"] + (["compute"] if ctx.version_code >= 430 else [])
        imgs = {}
        for backend in backends:
            rc = RayCaster(ctx, backend=backend)
            for shading in (False, True):
                for cam in (Camera(), Camera(azimuth=35, elevation=20, zoom=1.4)):
                    a = rc.render(full, cam, (256, 256), mode="full", shading=shading, skip_empty=False)
                    b = rc.render(multi, cam, (256, 256), mode="ii", shading=shading, skip_empty=False)
                    d = np.abs(a - b)[..., :3]
                    imgs[(backend, shading, cam.azimuth)] = a
                    case = {"preset": preset, "backend": backend, "shading": shading, "azimuth": cam.azimuth,
                            "max": float(d.max()), "mean": float(d.mean()),
                            "share_over_1_255": float(np.mean(d.max(axis=2) > 1 / 255))}
                    res["cases"].append(case)
                    print(json.dumps(case))
            rc.release()
        if "compute" in backends:
            dd = max(float(np.abs(imgs[("fragment", s, az)] - imgs[("compute", s, az)]).max())
                     for s in (False, True) for az in (0.0, 35.0))
            res.setdefault("fragment_vs_compute_max", {})[preset] = dd
            print(f"{preset}: fragment vs compute max difference {dd:.2e}")
        full.release()
        multi.release()
    # II corner variants (sparse vs dense) on random mixed levels 0..4, shaded and unshaded.
    from mrviewer.preprocess.blocking import block_grid
    nb = int(np.prod(block_grid(vol.voxels.shape, 16)))
    levels = LevelChoice(per_block=np.random.default_rng(3).integers(0, 5, nb))
    mixed = MultiResolutionObject.of(ctx, vol, load_preset("CT-Bone"),
                                     PreprocessRequest(levels=levels, use_cache=False, progress=False))
    rcs = {c: RayCaster(ctx, ii_corners=c) for c in ("sparse", "dense")}
    for shading in (False, True):
        a, b = (rcs[c].render(mixed, Camera(azimuth=30), (128, 128), mode="ii", shading=shading) for c in rcs)
        d = float(np.abs(a - b).max())
        res.setdefault("ii_sparse_vs_dense_max", {})["shaded" if shading else "unshaded"] = d
        print(f"II sparse vs dense corners, random mixed levels, shading {shading}: max difference {d:.2e}")
    if out:
        Path(out).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", nargs="?", default=None, help="write the results as JSON here")
    main(ap.parse_args().out)
