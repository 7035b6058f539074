"""The crop box: per-sample clipping against the reference, blocks outside it invisible, --crop."""
from __future__ import annotations

import numpy as np
import pytest

from mrviewer.camera import Camera, model_matrix
from mrviewer.cli import main
from mrviewer.crop import CropBox, block_mask, parse_crop, patient_bounds
from mrviewer.errors import InputError
from mrviewer.preprocess.blocking import block_grid
from mrviewer.projection import Projection
from mrviewer.reference import render_reference
from mrviewer.render.raycast import RayCaster
from mrviewer.render.volume_object import MultiResolutionObject, VolumeRenderObject
from mrviewer.windowing import Window
from tests.phantoms import LEFT, asymmetric_phantom
from mrviewer.preprocess.request import LevelChoice, PreprocessRequest

SIZE = (56, 48)


@pytest.fixture(scope="module")
def caster(gl_ctx):
    rc = RayCaster(gl_ctx, backend="fragment")
    yield rc
    rc.release()


def _phantom(flip=(False, False, False)):
    return asymmetric_phantom((40, 48, 56), spacing=(1.0, 0.8, 1.1), flip=flip, modality="CT", unit="HU")


def _marker_tf():
    from mrviewer.transfer import TransferFunction
    return TransferFunction(name="markers", color=np.array([[0, 1, 1, 1], [1000, 1, 0.5, 0.2]]),
                            opacity=np.array([[0, 0.0], [80, 0.0], [120, 0.08], [1000, 0.6]]))


def test_fractions_are_patient_directions():
    """Fractions run right -> left, anterior -> posterior, inferior -> superior whatever the storage."""
    for flip in ((False, False, False), (True, False, True)):
        vol = _phantom(flip)
        model = model_matrix(vol.shape_xyz, vol.affine)
        lo, hi = patient_bounds(model)
        box = parse_crop("0.5:1,0:1,0:1", model)
        assert np.allclose(box.lo, [(lo[0] + hi[0]) / 2, lo[1], lo[2]]) and np.allclose(box.hi, hi)
        mm = parse_crop("-5:20,-30:30,-40:40mm", model)
        assert mm.lo == (-5.0, -30.0, -40.0) and mm.hi == (20.0, 30.0, 40.0)


@pytest.mark.parametrize("text", ["0:1,0:1", "a:b,0:1,0:1", "0.5:0.2,0:1,0:1", "0:2,0:1,0:1",
                                  "500:600,0:1,0:1mm", "nan:1,0:1,0:1"])
def test_bad_crop_is_one_clear_error(text):
    vol = _phantom()
    with pytest.raises(InputError, match="--crop"):
        parse_crop(text, model_matrix(vol.shape_xyz, vol.affine))


@pytest.mark.parametrize("blend", ["composite", "mip"])
def test_crop_matches_reference(gl_ctx, caster, blend):
    """Per-sample clipping: full and II (all blocks at level 0) against the reference, two cameras."""
    vol = _phantom((True, False, False))
    tf = _marker_tf()
    model = model_matrix(vol.shape_xyz, vol.affine)
    crop = CropBox.from_fractions(model, (0.3, 0.1, 0.2), (0.9, 0.7, 0.85))
    pr = Projection(blend, Window.from_range(0, 1000)) if blend == "mip" else None
    full = VolumeRenderObject.of(gl_ctx, vol, tf, PreprocessRequest(block_size=8, projection=pr, crop=crop))
    request = PreprocessRequest(levels=LevelChoice(force=0), block_size=8, projection=pr, crop=crop, use_cache=False,
                                progress=False)
    ii = MultiResolutionObject.of(gl_ctx, vol, tf, request)
    try:
        for cam in (Camera(azimuth=35, elevation=25), Camera(azimuth=200, elevation=-40)):
            ref = render_reference(vol, tf, cam, SIZE, projection=full.projection, crop=crop)
            uncut = render_reference(vol, tf, cam, SIZE, projection=full.projection)
            assert np.abs(ref - uncut).max() >= 0.09              # the crop changes the image (the body: 0.1)
            for obj, mode in ((full, "full"), (ii, "ii")):
                img = caster.render(obj, cam, SIZE, mode=mode, shading=False)
                # Measured on Mesa 22.3 llvmpipe: <= 2e-3 (the TF table against the exact TF)
                assert float(np.abs(img - ref).max()) <= 1e-2, (blend, mode, cam)
    finally:
        full.release()
        ii.release()


def test_crop_removes_a_marker(gl_ctx, caster):
    """Cropping away the patient's left half removes the LEFT marker from the MIP."""
    vol = _phantom()
    model = model_matrix(vol.shape_xyz, vol.affine)
    pr = Projection("mip", Window.from_range(0, LEFT))
    cam = Camera()
    obj = VolumeRenderObject.of(gl_ctx, vol, _marker_tf(), PreprocessRequest(block_size=8, projection=pr))
    try:
        whole = caster.render(obj, cam, SIZE, mode="full")[..., 0]
        obj.set_crop(CropBox.from_fractions(model, (0, 0, 0), (0.5, 1, 1)))   # the right half only
        right = caster.render(obj, cam, SIZE, mode="full")[..., 0]
    finally:
        obj.release()
    assert whole.max() > 0.95 and right.max() < 0.7               # LEFT (1000) is white, the rest <= 0.6


def test_blocks_outside_take_no_budget(gl_ctx):
    """Blocks outside the box (one-voxel margin) are invisible to the LOD: fewer blocks, less atlas."""
    vol = _phantom()
    model = model_matrix(vol.shape_xyz, vol.affine)
    crop = CropBox.from_fractions(model, (0.0, 0.0, 0.0), (0.5, 1.0, 1.0))
    mask = block_mask(crop, model, vol.shape_xyz, 8, block_grid(vol.voxels.shape, 8))
    assert 0.4 < mask.mean() < 0.7
    tf = _marker_tf()
    whole = MultiResolutionObject.of(gl_ctx, vol, tf, PreprocessRequest(block_size=8, use_cache=False, progress=False),
                                     budget_mb=1.0)
    cut = MultiResolutionObject.of(gl_ctx, vol, tf, PreprocessRequest(block_size=8, use_cache=False, progress=False,
                                                                      crop=crop), budget_mb=1.0)
    try:
        vis_whole = whole.pre.atlas.levels >= 0
        vis_cut = cut.pre.atlas.levels >= 0
        assert not np.any(vis_cut & ~mask.ravel())                # nothing outside is packed
        assert np.array_equal(vis_cut, vis_whole & mask.ravel())
        assert cut.report.packed_voxels < 0.7 * whole.report.packed_voxels
        cut.set_crop(None)                                        # reset: everything back
        assert np.array_equal(cut.pre.atlas.levels >= 0, vis_whole)
    finally:
        whole.release()
        cut.release()


def test_cli_blend_crop_and_jitter(tmp_path, capsys):
    out = tmp_path / "mip.png"
    rc = main(["snapshot", "--blend", "mip", "--crop", "0:1,0:1,0.3:1", "--no-jitter", "--size", "48x40",
               "--mode", "nb", "--no-cache", "-o", str(out)])
    assert rc == 0 and out.is_file()
    text = capsys.readouterr().out
    assert "blend mip W" in text and "crop L-R" in text
    assert main(["snapshot", "--crop", "0:1,0:1", "-o", str(tmp_path / "x.png")]) == 2
    assert "--crop '0:1,0:1'" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
