"""Multi-resolution vs full resolution on the real chest and head CTs of ../shared/data.

Same view, TF and step; PSNR and mean CIELUV Delta E of NB and II against the ``full`` mode,
at two texture budgets. Floors and ceilings come from measurements on llvmpipe (Mesa 22.3.6,
128 x 128, azimuth 20, elevation 10, shaded), with margins of 1.5 dB and 0.35 Delta E for
another Mesa's code generation; the measured values are listed beside each case.
"""
from __future__ import annotations

import pytest

from mrviewer.camera import Camera
from mrviewer.metrics import compare
from mrviewer.render.volume_object import MultiResolutionObject, VolumeRenderObject
from mrviewer.render.raycast import RayCaster
from mrviewer.reading import read_volume
from mrviewer.transfer import load_preset
from mrviewer.preprocess.request import PreprocessRequest

SIZE = (128, 128)
CAMERA = Camera(azimuth=20, elevation=10)

# (series, preset, budget MB) -> measured (NB psnr, NB dE, II psnr, II dE) on llvmpipe.
MEASURED = {
    ("lidc-idri-0001_chest_ct", "skin", 16): (26.97, 1.890, 27.75, 1.664),
    ("lidc-idri-0001_chest_ct", "skin", 4): (24.81, 2.243, 25.27, 2.022),
    ("lidc-idri-0001_chest_ct", "bone", 16): (36.50, 0.301, 38.88, 0.108),
    ("lidc-idri-0001_chest_ct", "bone", 4): (23.31, 2.571, 23.25, 2.586),
    ("cptac-gbm_c3n-01192_head_ct", "skin", 16): (32.87, 0.909, 34.53, 0.740),
    ("cptac-gbm_c3n-01192_head_ct", "skin", 4): (30.74, 1.260, 31.66, 1.120),
    ("cptac-gbm_c3n-01192_head_ct", "bone", 16): (32.51, 0.819, 32.38, 0.768),
    ("cptac-gbm_c3n-01192_head_ct", "bone", 4): (29.03, 1.466, 29.12, 1.446),
}
PSNR_MARGIN, DE_MARGIN = 1.5, 0.35


@pytest.fixture(scope="module")
def rc(gl_ctx):
    caster = RayCaster(gl_ctx)
    yield caster
    caster.release()


@pytest.fixture(scope="module", params=["lidc-idri-0001_chest_ct", "cptac-gbm_c3n-01192_head_ct"])
def ct(request, shared_data):
    return request.param, read_volume(shared_data / request.param)


@pytest.mark.parametrize("preset", ["skin", "bone"])
def test_multiresolution_quality_against_full(gl_ctx, rc, ct, preset, tmp_path, monkeypatch):
    monkeypatch.setenv("MRVIEWER_CACHE", str(tmp_path))
    name, vol = ct
    tf = load_preset(preset)
    full = VolumeRenderObject.of(gl_ctx, vol, tf)
    try:
        ref = rc.render(full, CAMERA, SIZE, mode="full")
    finally:
        full.release()
    assert ref[..., 3].mean() > 0.2
    for budget in (16, 4):
        multi = MultiResolutionObject.of(gl_ctx, vol, tf, PreprocessRequest(strategy="thesis", progress=False),
                                         budget_mb=budget)
        try:
            r = multi.report
            assert r.atlas_mb <= budget
            assert sum(r.counts[1:]) > 0, "the budget must force lower levels"
            nb = compare(rc.render(multi, CAMERA, SIZE, mode="nb"), ref)
            ii = compare(rc.render(multi, CAMERA, SIZE, mode="ii"), ref)
        finally:
            multi.release()
        m_nb_psnr, m_nb_de, m_ii_psnr, m_ii_de = MEASURED[(name, preset, budget)]
        print(f"{name} {preset} {budget} MB (reduction {r.reduction:.1f}:1, B0..B4 {r.counts}): "
              f"NB {nb['psnr']:.2f} dB dE {nb['mean_de']:.3f} | II {ii['psnr']:.2f} dB dE {ii['mean_de']:.3f}")
        assert nb["psnr"] > m_nb_psnr - PSNR_MARGIN and ii["psnr"] > m_ii_psnr - PSNR_MARGIN
        assert nb["mean_de"] < m_nb_de + DE_MARGIN and ii["mean_de"] < m_ii_de + DE_MARGIN
        if preset == "skin":
            # Skin surfaces cross many block faces: II's continuity wins on both metrics
            # (measured margins 0.46-1.66 dB and 0.14-0.23 Delta E).
            assert ii["psnr"] > nb["psnr"] + 0.2, (nb, ii)
            assert ii["mean_de"] < nb["mean_de"] - 0.05, (nb, ii)
        else:
            # Bone: thin and low-contrast structures dominate the error at 4 MB and the two
            # samplings are within 0.15 dB; II is never clearly worse.
            assert ii["psnr"] > nb["psnr"] - 0.5 and ii["mean_de"] < nb["mean_de"] + 0.1, (nb, ii)
