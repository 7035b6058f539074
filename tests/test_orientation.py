"""Orientation labels (mrviewer.orientation): the letters for known cameras, independence of how
the voxels are stored, and the tie to rendered pixels: the phantom's LEFT / ANTERIOR / SUPERIOR
markers appear on the side of the image whose label names them."""
from __future__ import annotations

import numpy as np
import pytest

from mrviewer.camera import Camera, model_matrix
from mrviewer.orientation import EDGES, EdgeLabels, direction_letters, draw_labels, edge_labels, volume_edge_labels
from mrviewer.reference import render_reference
from mrviewer.transfer.model import TransferFunction
from mrviewer.volume import Volume
from mrviewer.render.raycast import RenderSettings
from tests.phantoms import ANTERIOR, BODY, LEFT, SUPERIOR, asymmetric_phantom

MODEL = model_matrix((40, 48, 56), np.eye(4))


@pytest.mark.parametrize("az, el, expected", [
    (0, 0, ("L", "R", "S", "I")),          # anterior view: the patient's left on the image's right
    (180, 0, ("R", "L", "S", "I")),        # posterior view
    (90, 0, ("P", "A", "S", "I")),         # from the patient's left
    (-90, 0, ("A", "P", "S", "I")),        # from the patient's right
    (0, 90, ("L", "R", "P", "A")),         # from above the head, anterior at the bottom
    (0, -90, ("L", "R", "A", "P")),        # from the feet (the axial convention: A on top, L on the right)
    (30, 0, ("LP", "RA", "S", "I")),       # oblique: tan 30° = 0.58 >= tan 22.5° = 0.41
    (20, 0, ("L", "R", "S", "I")),         # tan 20° = 0.36 < 0.41: one letter
    (0, 30, ("L", "R", "SP", "IA")),
    (90, 60, ("P", "A", "RS", "LI")),
])
def test_labels_for_known_cameras(az, el, expected):
    assert edge_labels(Camera(azimuth=az, elevation=el), MODEL) == EdgeLabels(*expected)


def test_direction_letters_order_by_weight_and_threshold():
    assert direction_letters([0.2, -0.9, 0.0]) == "A"           # 0.2 / 0.9 = 0.22 < tan 22.5°
    assert direction_letters([0.5, -0.9, 0.1]) == "AL"          # the heavier first
    assert direction_letters([0.0, 0.0, -3.0]) == "I"           # any length
    assert direction_letters([-0.6, 0.5, 0.45]) == "RP"         # never a third letter
    with pytest.raises(ValueError):
        direction_letters([0.0, 0.0, 0.0])


def permuted(vol: Volume, order) -> Volume:
    """The same patient stored with its voxel axes permuted: new voxel axis i is old axis ``order[i]``."""
    xyz = np.transpose(vol.voxels, (2, 1, 0))                  # [x, y, z]
    new = np.ascontiguousarray(np.transpose(np.transpose(xyz, order), (2, 1, 0)))
    affine = vol.affine.copy()
    affine[:, :3] = vol.affine[:, list(order)]
    return Volume(new, tuple(vol.spacing[k] for k in order), affine, modality=vol.modality, unit=vol.unit,
                  source=f"{vol.source} permuted {order}")


STORAGES = [dict(flip=f) for f in [(False, False, False), (True, False, False), (False, True, True),
                                   (True, True, True)]]


@pytest.mark.parametrize("az, el", [(0, 0), (180, 0), (90, 0), (30, 20), (-120, -40), (0, 90), (0, -90)])
def test_labels_do_not_depend_on_voxel_storage(az, el):
    cam = Camera(azimuth=az, elevation=el)
    base = volume_edge_labels(cam, asymmetric_phantom())
    for kw in STORAGES:
        vol = asymmetric_phantom(**kw)
        assert volume_edge_labels(cam, vol) == base, kw
        for order in ((2, 0, 1), (1, 0, 2)):
            assert volume_edge_labels(cam, permuted(vol, order)) == base, (kw, order)


# -- labels against rendered pixels ----------------------------------------------------------------
#: Shows only values >= 900: the marker kept by ``only_marker`` (1000), never the body (100).
MARKER_TF = TransferFunction.from_points("marker", [[0, 1, 1, 1, 0], [800, 1, 1, 1, 0], [900, 1, 1, 1, 1],
                                                    [2000, 1, 1, 1, 1]], modality="OT", shade=False)
MARKERS = {"L": LEFT, "A": ANTERIOR, "S": SUPERIOR}


def only_marker(vol: Volume, value: float) -> Volume:
    """``vol`` with the marker of ``value`` set to 1000 and every other marker set back to the body."""
    vox = np.where(vol.voxels == value, 1000.0, np.minimum(vol.voxels, BODY)).astype(np.float32)
    return Volume(vox, vol.spacing, vol.affine, source=vol.source)


def blob_offset(img: np.ndarray) -> np.ndarray:
    """The opacity-weighted centroid of the image less its centre, in pixels: (right, up)."""
    a = img[..., 3]
    h, w = a.shape
    ys, xs = np.mgrid[0:h, 0:w]
    assert a.sum() > 5.0, "the marker is not in the image"
    cx, cy = (a * xs).sum() / a.sum(), (a * ys).sum() / a.sum()
    return np.array([cx - (w - 1) / 2, (h - 1) / 2 - cy])


def check_labels_name_the_blobs(labels: EdgeLabels, offsets: dict, size: int) -> None:
    """Each marker letter on an edge's label: the marker's blob lies toward that edge (more than 2 px);
    a blob clearly off centre (> 12 % of the image) along an axis: that side's label names it."""
    sides = {"right": (0, 1), "left": (0, -1), "top": (1, 1), "bottom": (1, -1)}
    for letter, d in offsets.items():
        for edge, (axis, sign) in sides.items():
            if letter in getattr(labels, edge):
                assert sign * d[axis] > 2.0, (letter, edge, labels, d)
            if sign * d[axis] > 0.12 * size:
                assert letter in getattr(labels, edge), (letter, edge, labels, d)


# Measured (reference renderer, 96 px, zoom 1.6, these cameras): a marker named on an edge lies 8.5-24.7 px
# toward it; one not named on either edge of an axis lies at most 7.8 px off centre along it (45/30: the A
# marker 7.8 px down, its weight 0.35 / 0.87 < tan 22.5°). The checks' 2 px and 12 % (11.5 px) sit between;
# mirrored labels fail every camera.
@pytest.mark.parametrize("az, el", [(0, 0), (180, 0), (90, 0), (-90, 0), (30, 0), (0, 90), (0, -90),
                                    (45, 30), (-120, -40)])
def test_reference_renders_put_each_marker_where_its_label_says(az, el):
    size = 96
    cam = Camera(azimuth=az, elevation=el, zoom=1.6)
    for kw in (dict(flip=(False, False, False)), dict(flip=(True, False, True))):
        vol = asymmetric_phantom(**kw)
        labels = volume_edge_labels(cam, vol, (size, size))
        offsets = {letter: blob_offset(render_reference(only_marker(vol, value), MARKER_TF, cam, (size, size),
                                                        RenderSettings(step=1.0, shading=False, background=(0, 0, 0,
                                                                                                            0))))
                   for letter, value in MARKERS.items()}
        check_labels_name_the_blobs(labels, offsets, size)


def test_gl_render_puts_the_left_marker_where_the_label_says(gl_ctx):
    """The same on the GL ray caster (full mode, 64 px), for two cameras on a flipped, permuted phantom."""
    from mrviewer.render.raycast import RayCaster
    from mrviewer.render.volume_object import VolumeRenderObject
    vol = only_marker(permuted(asymmetric_phantom(flip=(True, True, False)), (2, 0, 1)), LEFT)
    with RayCaster(gl_ctx, backend="fragment") as rc:
        for az, el in ((30, 10), (200, -30)):
            cam = Camera(azimuth=az, elevation=el, zoom=1.6)
            with VolumeRenderObject.of(gl_ctx, vol, MARKER_TF, camera=cam) as obj:
                img = rc.render(obj, cam, (64, 64), mode="full", step=1.0, shading=False,
                                background=(0.0, 0.0, 0.0, 0.0))
            check_labels_name_the_blobs(volume_edge_labels(cam, vol, (64, 64)), {"L": blob_offset(img)}, 64)


# -- drawing ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("grey", [0.0, 1.0])
def test_drawn_labels_sit_at_their_edges_and_read_over_black_and_white(grey):
    h, w = 120, 160
    img = np.zeros((h, w, 4), np.float32)
    img[..., :3], img[..., 3] = grey, 1.0
    out = draw_labels(img, EdgeLabels("LP", "RA", "S", "I"), font_px=16)
    changed = np.any(np.abs(out - img) > 1e-6, axis=2)
    bands = {"right": (slice(None), slice(w - 40, w)), "left": (slice(None), slice(0, 40)),
             "top": (slice(0, 30), slice(None)), "bottom": (slice(h - 30, h), slice(None))}
    for edge in EDGES:
        band = np.zeros_like(changed)
        band[bands[edge]] = True
        assert changed[band].any(), edge
    centre = changed[35:h - 35, 45:w - 45]
    assert not centre.any()                        # nothing drawn away from the edges
    assert out.shape == img.shape and np.all(out[..., 3] == 1.0)
    lum = out[..., :3].mean(axis=2)[changed]
    assert lum.max() > 0.95 and lum.min() < 0.05   # white text and its dark outline, on either background


def test_cli_snapshot_labels_and_colorbar(tmp_path, gl_ctx):
    from mrviewer.cli import main
    from mrviewer.colorbar import legend_size
    from mrviewer.images import read_image
    args = ["--size", "96x80", "--azimuth", "30", "--preset", "bone", "--budget", "2"]
    for name, extra in (("plain", []), ("labels", ["--labels"]), ("both", ["--labels", "--colorbar"])):
        assert main(["snapshot", "-o", str(tmp_path / f"{name}.png"), *args, *extra]) == 0
    plain, labels, both = (read_image(tmp_path / f"{n}.png") for n in ("plain", "labels", "both"))
    assert labels.shape == plain.shape == (80, 96, 4)
    changed = np.any(labels != plain, axis=2)
    assert changed[:, 80:].any() and changed[:, :16].any()     # "LP" on the right, "RA" on the left
    assert not changed[20:60, 24:72].any()                      # the middle untouched
    lw, lh = legend_size(96)
    assert both.shape == (80 + lh, lw, 4)
    ox = (lw - 96) // 2
    assert np.array_equal(both[:80, ox:ox + 96], labels)
