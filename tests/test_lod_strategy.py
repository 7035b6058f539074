"""The LOD strategies end to end: thesis | tf | view, their defaults, the CLI, and quality on a real CT."""
from __future__ import annotations

import numpy as np
import pytest

from mrviewer.camera import Camera, model_matrix
from mrviewer.cli import main
from mrviewer.preprocess.lod import INVISIBLE, level_voxels
from mrviewer.preprocess.lod.strategy import View, select_levels
from mrviewer.preprocess.pipeline import load_or_build_pyramid
from mrviewer.transfer import TransferFunction
from mrviewer.volume import Volume
from mrviewer.preprocess.request import PreprocessRequest


def slab_phantom() -> Volume:
    """64^3 (4^3 blocks of 16^3): air in front (low y: the anterior side, where azimuth 0 looks
    from), an opaque textured slab in block row y = 1, textured tissue behind it (rows 2, 3)."""
    rng = np.random.default_rng(7)
    v = np.full((64, 64, 64), -1000.0)
    v[:, 16:28, :] = 1500 + 400 * rng.standard_normal((64, 12, 64))        # the slab, opaque
    v[:, 28:, :] = 900 + 500 * rng.standard_normal((64, 36, 64))           # behind it
    return Volume(np.clip(np.rint(v), -1024, 3071).astype(np.int16), (1.0, 1.0, 1.0), np.eye(4), "CT", "HU",
                  "slab phantom")


def tf_opaque() -> TransferFunction:
    return TransferFunction("opaque", color=[[-1000, 1, 1, 1], [3000, 1, 0.8, 0.6]],
                            opacity=[[-1000, 0], [200, 0], [400, 0.95], [3000, 0.95]])


def test_view_gives_hidden_blocks_the_coarsest_level_and_the_visible_surface_level_0():
    vol = slab_phantom()
    pyr, _, _ = load_or_build_pyramid(vol, 16, use_cache=False, progress=False)
    tf = tf_opaque()
    budget_mb = 20 * 16 ** 3 * 2 / 2 ** 20                                  # 20 of the 48 visible blocks at 16^3
    view = View(Camera(), model_matrix(vol.shape_xyz, vol.affine), (256, 256))
    lv_view, rep = select_levels(pyr, tf, budget_mb, PreprocessRequest(strategy="view", view=view))
    lv_tf, _ = select_levels(pyr, tf, budget_mb, PreprocessRequest(strategy="tf"))
    assert rep.strategy == "view"
    g_view = lv_view.reshape(pyr.grid)            # (bz, by, bx)
    g_tf = lv_tf.reshape(pyr.grid)
    assert (g_view[:, 0, :] == INVISIBLE).all()
    assert (g_view[:, 1, :] == 0).all(), g_view[:, 1, :]                    # the surface the camera sees
    hidden = g_view[1:3, 2, 1:3]                  # behind the slab, and not on any face of the volume
    assert (hidden == pyr.n_levels - 1).all(), hidden
    assert (g_tf[1:3, 2, 1:3] < pyr.n_levels - 1).any(), "without visibility the hidden blocks get budget"
    for lv in (lv_view, lv_tf):
        assert level_voxels(lv, 16).sum() <= budget_mb * 2 ** 20 / 2


def test_strategies_never_exceed_the_budget_and_name_themselves():
    vol = slab_phantom()
    pyr, _, _ = load_or_build_pyramid(vol, 16, use_cache=False, progress=False)
    view = View(Camera(azimuth=30, elevation=20), model_matrix(vol.shape_xyz, vol.affine), (200, 120))
    for mb in (0.05, 0.2, 0.6, 5.0):
        for strategy in ("thesis", "tf", "view"):
            lv, rep = select_levels(pyr, tf_opaque(), mb, PreprocessRequest(strategy=strategy, view=view))
            assert rep.strategy == strategy
            assert int(np.prod(rep.atlas_shape)) * 2 <= mb * 2 ** 20 or rep.warnings, (strategy, mb)
    with pytest.raises(ValueError, match="camera"):
        select_levels(pyr, tf_opaque(), 1.0, PreprocessRequest(strategy="view"))
    with pytest.raises(ValueError, match="unknown LOD strategy"):
        select_levels(pyr, tf_opaque(), 1.0, PreprocessRequest(strategy="best"))


def test_thesis_lod_builds_no_lod_statistics(tmp_path, monkeypatch):
    """The thesis's LOD reads the block histograms only: its pre-processing skips the statistics (most of
    a large volume's build), and the same levels come out as from a pyramid that has them; a later
    tf LOD from the cache adds them."""
    from mrviewer.preprocess.pipeline import preprocess
    monkeypatch.setenv("MRVIEWER_CACHE", str(tmp_path))
    vol, tf = slab_phantom(), tf_opaque()
    thesis = preprocess(vol, tf, 0.2, PreprocessRequest(strategy="thesis", progress=False))
    assert thesis.pyramid.distortion_stats is None and thesis.cache_status == "written"
    full, _, _ = load_or_build_pyramid(vol, 16, use_cache=False, progress=False)
    assert full.distortion_stats is not None
    with_stats = preprocess(vol, tf, 0.2, PreprocessRequest(strategy="thesis", progress=False), pyramid=full)
    assert np.array_equal(thesis.atlas.levels, with_stats.atlas.levels)
    later = preprocess(vol, tf, 0.2, PreprocessRequest(strategy="tf", progress=False))
    assert later.pyramid.distortion_stats is not None and later.cache_status == "written"


def test_cli_lod_defaults_and_choice(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MRVIEWER_CACHE", str(tmp_path / "cache"))
    assert main(["preprocess", "--preset", "skin", "--budget", "2"]) == 0
    assert capsys.readouterr().out.rstrip().endswith("LOD tf")                      # no camera: tf
    assert main(["preprocess", "--preset", "skin", "--budget", "2", "--lod", "view", "--azimuth", "90"]) == 0
    assert capsys.readouterr().out.rstrip().endswith("LOD view")
    out = tmp_path / "a.png"
    assert main(["snapshot", "-o", str(out), "--size", "24x24", "--budget", "2"]) == 0
    assert "LOD view" in capsys.readouterr().out                                    # a camera: view
    assert main(["snapshot", "-o", str(out), "--size", "24x24", "--budget", "2", "--lod", "thesis"]) == 0
    assert "LOD thesis" in capsys.readouterr().out


#: PSNR (dB) of II against full at 128^2 on llvmpipe (Mesa 22.3.6), azimuth 0, elevation 10,
#: zoom 1.2, 8:1 of the volume's bytes (benchmarks/lod_quality.py): thesis, tf, view; and at 45
#: degrees of azimuth from the camera view was chosen for: thesis, view.
MEASURED = {
    ("lidc-idri-0001_chest_ct", "skin"): ((23.7, 29.2, 38.6), (25.2, 35.4)),
    ("lidc-idri-0001_chest_ct", "CT-Bone"): ((28.0, 27.5, 33.3), (28.1, 30.9)),
    ("cptac-gbm_c3n-01192_head_ct", "skin"): ((31.9, 33.8, 41.6), (32.5, 38.1)),
    ("cptac-gbm_c3n-01192_head_ct", "CT-Bone"): ((33.8, 33.2, 39.5), (33.8, 37.7)),
}


@pytest.mark.slow
@pytest.mark.parametrize("series, preset", list(MEASURED))
def test_view_lod_beats_the_thesis_lod_on_the_real_cts(gl_ctx, shared_data, cache_env, series, preset):
    """II against full on the real CTs at 8:1: the view LOD beats the thesis LOD for its camera,
    and 45 degrees away it stays no worse than the thesis LOD by more than 1 dB (the floor).

    Measured gains of view over thesis: 5.3 to 14.9 dB (MEASURED); the floor asserted is 2 dB,
    which leaves 3.3 dB or more for another Mesa's code generation. 45 degrees away view was
    better by 2.8 to 10.2 dB; asserted: not worse than thesis - 1 dB (the issue's floor)."""
    from mrviewer.metrics import psnr
    from mrviewer.render.volume_object import MultiResolutionObject, VolumeRenderObject
    from mrviewer.render.raycast import RayCaster
    from mrviewer.reading import read_volume
    from mrviewer.transfer import load_preset
    vol = read_volume(shared_data / series)
    tf = load_preset(preset)
    cam, off = Camera(azimuth=0.0, elevation=10.0, zoom=1.2), Camera(azimuth=45.0, elevation=10.0, zoom=1.2)
    size = (128, 128)
    mb = vol.voxels.nbytes / 8 / 2 ** 20
    rc = RayCaster(gl_ctx)
    got, got_off = {}, {}
    try:
        with VolumeRenderObject.of(gl_ctx, vol, tf) as full:
            ref, ref_off = rc.render(full, cam, size, mode="full"), rc.render(full, off, size, mode="full")
        for strategy in ("thesis", "view"):
            view = View.of(cam, vol, size) if strategy == "view" else None
            request = PreprocessRequest(strategy=strategy, view=view, progress=False)
            with MultiResolutionObject.of(gl_ctx, vol, tf, request, budget_mb=mb) as obj:
                assert obj.report.reduction >= 8.0 and obj.report.strategy == strategy
                got[strategy] = psnr(rc.render(obj, cam, size, mode="ii"), ref)
                got_off[strategy] = psnr(rc.render(obj, off, size, mode="ii"), ref_off)
    finally:
        rc.release()
    assert got["view"] >= got["thesis"] + 2.0, (got, MEASURED[(series, preset)])
    assert got_off["view"] >= got_off["thesis"] - 1.0, (got_off, MEASURED[(series, preset)])
