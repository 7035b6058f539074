"""``--budget auto`` (what the GPU can spare) and the lossless case: visible blocks that fit the
budget at level 0 are drawn at full resolution, and no LOD statistics are built for them."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mrviewer.camera import Camera
from mrviewer.metrics import psnr
from mrviewer.preprocess.lod.strategy import View
from mrviewer.preprocess.request import PreprocessRequest
from mrviewer.reading import read_volume, sample_path
from mrviewer.render import gpu_memory
from mrviewer.render.gpu_memory import AUTO, auto_budget, resolve_budget
from mrviewer.render.raycast import RayCaster
from mrviewer.render.volume_object import MultiResolutionObject, VolumeRenderObject
from mrviewer.transfer import load_preset

SIZE = (96, 80)
CAM = Camera(azimuth=25, elevation=10, zoom=1.1)


@pytest.fixture(scope="module")
def sample():
    return read_volume(sample_path())


def test_a_number_is_taken_as_it_is(sample):
    assert resolve_budget(12.5, sample) == gpu_memory.BudgetChoice(12.5, "--budget")


def test_auto_on_software_gl_is_the_stated_fallback(gl_ctx, sample):
    choice = resolve_budget(AUTO, sample, gl_ctx)
    assert "software GL" in choice.reason and 1.0 <= choice.mb <= gpu_memory.FALLBACK_MAX_MB


def test_auto_takes_half_of_what_the_gpu_reports_capped_by_the_largest_texture(monkeypatch):
    nvidia = SimpleNamespace(extensions={"GL_NVX_gpu_memory_info"}, info={"GL_RENDERER": "NVIDIA H100"})
    monkeypatch.setattr(gpu_memory, "_get_integers", lambda enum, count: [8 * 1024 * 1024])   # 8 GiB free, in KB
    choice = auto_budget(nvidia, max_texture=2048)
    assert choice.mb == 4096 and "GL_NVX_gpu_memory_info" in choice.reason
    small = auto_budget(nvidia, max_texture=512)                       # 512^3 x 2 bytes = 256 MB
    assert small.mb == 256 and "capped by the largest 3-D texture" in small.reason
    amd = SimpleNamespace(extensions={"GL_ATI_meminfo"}, info={"GL_RENDERER": "AMD"})
    monkeypatch.setattr(gpu_memory, "_get_integers", lambda enum, count: [1024 * 1024, 0, 0, 0][:count])
    assert auto_budget(amd, max_texture=2048).mb == 512
    silent = SimpleNamespace(extensions=set(), info={"GL_RENDERER": "Some GPU"})
    assert auto_budget(silent, max_texture=2048).mb == gpu_memory.UNKNOWN_MB


def test_visible_blocks_that_fit_are_drawn_at_full_resolution_without_lod_statistics(gl_ctx, sample):
    """The view LOD with a budget the visible blocks fit: every one at level 0, no statistics built,
    and II draws what ``full`` draws (PSNR >= 50 dB: II at one level is trilinear, eq. 4.6, but for
    the invisible blocks' means at the visible surface's edge, which the 8-bit image barely shows)."""
    tf = load_preset("CT-Bone")
    request = PreprocessRequest(view=View.of(CAM, sample, SIZE), use_cache=False, progress=False)
    with RayCaster(gl_ctx) as rc, VolumeRenderObject.of(gl_ctx, sample, tf) as full, \
            MultiResolutionObject.of(gl_ctx, sample, tf, request, budget_mb=64.0) as obj:
        report = obj.report
        assert report.lossless and report.counts[0] == report.n_blocks - report.invisible
        assert obj.pre.pyramid.distortion_stats is None
        assert "every visible block at full resolution" in report.summary()
        quality = psnr(rc.render(obj, CAM, SIZE, mode="ii"), rc.render(full, CAM, SIZE, mode="full"))
        assert quality >= 50.0, quality
        obj.set_budget(0.25)                          # now the budget bites: the view LOD, with its statistics
        assert not obj.report.lossless and obj.report.counts[0] < obj.report.n_blocks - obj.report.invisible
        assert obj.pre.pyramid.distortion_stats is not None


def test_a_budget_that_bites_builds_the_statistics_and_lowers_blocks(gl_ctx, sample):
    tf = load_preset("CT-Bone")
    request = PreprocessRequest(strategy="tf", use_cache=False, progress=False)
    with MultiResolutionObject.of(gl_ctx, sample, tf, request, budget_mb=0.25) as obj:
        assert not obj.report.lossless and obj.pre.pyramid.distortion_stats is not None
        assert np.any(obj.pre.atlas.levels > 0)


def test_the_default_mode_is_full_for_a_volume_that_fits_whole(sample):
    from mrviewer.modes import SamplingMode
    from mrviewer.render.gpu_memory import BudgetChoice, default_mode
    whole_mb = sample.voxels.size * 2 / 2 ** 20
    assert default_mode(sample, BudgetChoice(whole_mb * 1.01, "test"), 2048)[0] is SamplingMode.FULL
    assert default_mode(sample, BudgetChoice(whole_mb * 0.99, "test"), 2048)[0] is SamplingMode.II
    assert default_mode(sample, BudgetChoice(1024.0, "test"), max(sample.shape_xyz) - 1)[0] is SamplingMode.II
