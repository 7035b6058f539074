"""MPR slices (mrviewer.mpr, ``snapshot --slice``): radiological orientation whatever the storage
order, physical aspect, window/level, the linked cursor, the CLI; one real chest CT."""
from __future__ import annotations

import numpy as np
import pytest

from mrviewer import mpr
from mrviewer.errors import InputError
from mrviewer.volume import Volume
from mrviewer.windowing import Window, default_window
from tests.phantoms import ANTERIOR, BODY, LEFT, SUPERIOR, asymmetric_phantom

#: Storage orders of the same patient: voxel-axis flips, and permutations (new voxel axis a is
#: old axis order[a]) with flips.
STORAGES = [((0, 0, 0), (0, 1, 2)), ((1, 0, 0), (0, 1, 2)), ((0, 1, 1), (0, 1, 2)), ((1, 1, 1), (0, 1, 2)),
            ((0, 0, 0), (2, 0, 1)), ((1, 0, 1), (1, 2, 0)), ((0, 1, 0), (2, 1, 0)), ((1, 1, 0), (1, 0, 2))]


def permuted(vol: Volume, order) -> Volume:
    """The same patient with the voxel axes permuted: new voxel axis a is old axis ``order[a]``
    (voxels transposed, the affine's columns permuted, the origin kept)."""
    order = tuple(order)
    aff = vol.affine.copy()
    aff[:3, :3] = vol.affine[:3, list(order)]
    vox = vol.voxels.transpose([2 - order[2 - m] for m in range(3)])     # numpy axes are [z, y, x]
    return Volume(np.ascontiguousarray(vox), tuple(vol.spacing[a] for a in order), aff, modality=vol.modality,
                  unit=vol.unit, source=f"{vol.source} order {order}")


def stored(flip, order, **kw) -> Volume:
    return permuted(asymmetric_phantom(flip=tuple(bool(f) for f in flip), **kw), order)


def centroid(mask) -> tuple[float, float]:
    """(u, v): the mask's centroid as fractions of the image width and height (pixel centres)."""
    rows, cols = np.nonzero(mask)
    h, w = mask.shape
    return (cols.mean() + 0.5) / w, (rows.mean() + 0.5) / h


# ---------------------------------------------------------------------------------------------
# orientation
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("flip,order", STORAGES)
def test_markers_appear_where_radiology_puts_them(flip, order):
    """LEFT on the image's right in axial and coronal, ANTERIOR at the top of axial and on the left
    of sagittal, SUPERIOR at the top of coronal and sagittal; each marker's centroid lies where
    its patient position puts it (a marker at +0.5 h sits at 0.25 from the image's centre)."""
    vol = stored(flip, order)
    axes = mpr.patient_axes(vol)
    imgs = {p: mpr.slice_values(vol, p, mpr.slice_geometry(vol, p, axes).count // 2, axes) for p in mpr.PLANES}
    expect = {("axial", LEFT): (0.75, 0.5), ("axial", ANTERIOR): (0.5, 0.25),
              ("coronal", LEFT): (0.75, 0.5), ("coronal", SUPERIOR): (0.5, 0.25),
              ("sagittal", ANTERIOR): (0.25, 0.5), ("sagittal", SUPERIOR): (0.5, 0.25)}
    for (plane, marker), (u, v) in expect.items():
        img = imgs[plane]
        mask = img == marker
        assert mask.sum() > 10, (plane, marker)
        cu, cv = centroid(mask)
        # the slice at count // 2 is half a voxel off the marker's centre: 1.5 px of tolerance
        h, w = img.shape
        assert abs(cu - u) * w < 1.5 and abs(cv - v) * h < 1.5, (plane, marker, cu, cv)
    # and what is not in a plane is not there: the superior marker is off the central axial slice
    assert not np.any(imgs["axial"] == SUPERIOR) and not np.any(imgs["sagittal"] == LEFT)
    g = mpr.slice_geometry(vol, "sagittal", axes)
    assert g.labels() == {"left": "A", "right": "P", "top": "S", "bottom": "I"}
    assert mpr.slice_geometry(vol, "axial", axes).labels() == {"left": "R", "right": "L", "top": "A", "bottom": "P"}
    assert mpr.slice_geometry(vol, "coronal", axes).labels() == {"left": "R", "right": "L", "top": "S",
                                                                 "bottom": "I"}


def test_every_storage_order_gives_the_same_images():
    ref = asymmetric_phantom()
    for flip, order in STORAGES:
        vol = stored(flip, order)
        for plane in mpr.PLANES:
            n = mpr.slice_geometry(ref, plane).count
            for k in (0, n // 3, n // 2, n - 1):
                a, b = mpr.slice_values(ref, plane, k), mpr.slice_values(vol, plane, k)
                assert a.shape == b.shape and np.array_equal(a, b), (flip, order, plane, k)


def test_slices_match_nibabel_reorientation():
    """An independent route: nibabel's io_orientation / apply_orientation reorders the voxels so that
    each array axis grows with the affine's x, y, z (nibabel names that "RAS"; our affine's
    x, y, z are L, P, S); the radiological slices are then plain array slices. The slices chosen
    cut the markers (sagittal 10 and 15: ANTERIOR, SUPERIOR and LEFT; coronal 12; axial 14, 21)."""
    from nibabel.orientations import apply_orientation, axcodes2ornt, io_orientation, ornt_transform
    for flip, order in STORAGES:
        vol = stored(flip, order, shape_xyz=(20, 24, 28))
        xyz = vol.voxels.transpose(2, 1, 0)                       # nibabel's order: [x, y, z]
        ornt = ornt_transform(io_orientation(vol.affine), axcodes2ornt(("R", "A", "S")))
        lps = apply_orientation(xyz, ornt)                         # [x: R->L, y: A->P, z: I->S]
        for k in (3, 10, 15):
            assert np.array_equal(mpr.native_slice(vol, mpr.slice_geometry(vol, "sagittal"), k), lps[k, :, ::-1].T)
        for k in (5, 12):
            assert np.array_equal(mpr.native_slice(vol, mpr.slice_geometry(vol, "coronal"), k), lps[:, k, ::-1].T)
        for k in (14, 21):
            assert np.array_equal(mpr.native_slice(vol, mpr.slice_geometry(vol, "axial"), k), lps[:, :, k].T)
        assert np.isin([LEFT, ANTERIOR, SUPERIOR], lps[10:16]).all()


@pytest.mark.parametrize("flip,order", STORAGES[:5])
def test_index_counts_along_the_lps_axis(flip, order):
    """INDEX grows with the LPS coordinate along the normal: axial inferior -> superior, coronal
    anterior -> posterior, sagittal right -> left."""
    vol = stored(flip, order)
    axes = mpr.patient_axes(vol)
    for plane, axis in (("sagittal", 0), ("coronal", 1), ("axial", 2)):
        g = mpr.slice_geometry(vol, plane, axes)
        z = [mpr.point_of_voxel(vol, g.voxel_at(k, 0.5, 0.5))[axis] for k in range(g.count)]
        assert np.all(np.diff(z) > 0), (plane, z[:3])
        assert np.allclose(np.diff(z), axes.spacing[axis])


# ---------------------------------------------------------------------------------------------
# aspect, window/level
# ---------------------------------------------------------------------------------------------
def test_anisotropic_voxels_keep_their_physical_aspect():
    """Spacing (0.5, 1, 2) mm, stored permuted and flipped: square pixels of the finer in-plane
    spacing (axial, coronal 0.5 mm, sagittal 1 mm), and the image of a phantom sampled finely and
    isotropically in that plane (same patient box 40 x 48 x 56 mm): the same size, the body's
    mask nearly the same (IoU measured 0.971-0.986) and each threshold set of the markers at the
    same place (centroids measured within 1.4 px of 0.5-1 mm)."""
    aniso = stored((1, 0, 1), (2, 0, 1), shape_xyz=(80, 48, 28), spacing=(0.5, 1.0, 2.0))
    fine = {"axial": asymmetric_phantom(shape_xyz=(80, 96, 112), spacing=(0.5, 0.5, 0.5)),
            "sagittal": asymmetric_phantom(shape_xyz=(80, 48, 56), spacing=(0.5, 1.0, 1.0))}
    fine["coronal"] = fine["axial"]
    for plane, px in (("axial", 0.5), ("coronal", 0.5), ("sagittal", 1.0)):
        g, gf = mpr.slice_geometry(aniso, plane), mpr.slice_geometry(fine[plane], plane)
        assert min(g.pixel_mm) == px and g.shape == gf.shape
        assert g.shape == (round(g.native_shape[0] * g.pixel_mm[0] / px), round(g.native_shape[1] * g.pixel_mm[1] / px))
        img = mpr.slice_values(aniso, plane, g.count // 2)
        ref = mpr.slice_values(fine[plane], plane, gf.count // 2)
        assert img.shape == ref.shape == g.shape
        body, body_ref = img >= BODY / 2, ref >= BODY / 2
        assert (body & body_ref).sum() / (body | body_ref).sum() > 0.96, plane
        for t in ((BODY + SUPERIOR) / 2, (SUPERIOR + ANTERIOR) / 2, (ANTERIOR + LEFT) / 2):
            a, b = img >= t, ref >= t
            assert a.any() == b.any(), (plane, t)
            if b.any():
                d = (np.array(centroid(a)) - np.array(centroid(b))) * g.shape[::-1]
                assert np.all(np.abs(d) < 2.0), (plane, t, d)


def test_window_level_maps_linearly_and_clips():
    """g = clip((v - (L - W/2)) / W, 0, 1): with L 550, W 900 the body (100) is black, ANTERIOR (600)
    is 500/900, LEFT (1000) white; the default is the volume's default_window."""
    vol = asymmetric_phantom()
    k = mpr.slice_geometry(vol, "axial").count // 2
    values = mpr.slice_values(vol, "axial", k)
    grey = mpr.slice_image(vol, "axial", k, Window(550.0, 900.0))
    assert grey.dtype == np.float32 and grey.min() >= 0 and grey.max() <= 1
    assert np.all(grey[values == BODY] == 0.0) and np.all(grey[values == LEFT] == 1.0)
    assert np.allclose(grey[values == ANTERIOR], 500.0 / 900.0, atol=1e-6)
    assert np.allclose(grey, np.clip((values - 100.0) / 900.0, 0, 1), atol=1e-6)
    w = default_window(vol)
    assert np.array_equal(mpr.slice_image(vol, "axial", k), w.apply(values))


# ---------------------------------------------------------------------------------------------
# the cursor
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("flip,order", STORAGES)
def test_cursor_round_trips(flip, order):
    """point -> indices -> the crossing's position in each slice image -> click there -> the same
    voxel and its patient point, within half a voxel of the point."""
    vol = stored(flip, order, spacing=(0.8, 1.0, 1.5))
    axes = mpr.patient_axes(vol)
    rng = np.random.default_rng(1)
    half = np.array(axes.dims) * np.array(axes.spacing) / 2          # the patient box, LPS, about 0
    for point in rng.uniform(-0.95, 0.95, (12, 3)) * half:
        idx = mpr.indices_of_point(vol, point, axes)
        ijk = axes.voxel(idx)
        assert axes.indices(ijk) == idx
        centre = mpr.point_of_voxel(vol, ijk)
        assert np.all(np.abs(centre - point) <= 0.5 * np.array(axes.spacing) + 1e-9), (centre, point)
        for plane in mpr.PLANES:
            g = mpr.slice_geometry(vol, plane, axes)
            u, v = g.fraction_of(ijk)
            assert 0 < u < 1 and 0 < v < 1
            back = g.voxel_at(idx[plane], u, v)
            assert np.allclose(back, ijk), (plane, back, ijk)
            assert np.allclose(mpr.point_of_voxel(vol, back), centre)


def test_a_click_on_a_marker_lands_in_the_marker():
    """Clicking the LEFT marker's pixels in the axial image gives voxels of the LEFT marker."""
    for flip, order in STORAGES[:4]:
        vol = stored(flip, order)
        g = mpr.slice_geometry(vol, "axial")
        k = g.count // 2
        img = mpr.slice_values(vol, "axial", k)
        h, w = img.shape
        rows, cols = np.nonzero(img == LEFT)
        for r, c in zip(rows[::7], cols[::7]):
            ijk = np.rint(g.voxel_at(k, (c + 0.5) / w, (r + 0.5) / h)).astype(int)
            assert vol.voxels[ijk[2], ijk[1], ijk[0]] == LEFT


def test_index_parsing_and_bounds():
    vol = asymmetric_phantom()                       # 40 x 48 x 56: 56 axial slices
    g = mpr.slice_geometry(vol, "axial")
    assert mpr.parse_index(g, "center") == 28 and mpr.parse_index(g, "0%") == 0
    assert mpr.parse_index(g, "100%") == 55 and mpr.parse_index(g, "50%") == 28 and mpr.parse_index(g, "55") == 55
    for bad in ("56", "-1", "abc", "101%", "x%", "2.5"):
        with pytest.raises(InputError) as e:
            mpr.parse_index(g, bad)
        assert "\n" not in str(e.value)
    with pytest.raises(InputError, match="from 0 to 55"):
        mpr.slice_values(vol, "axial", 56)
    with pytest.raises(InputError, match="axial, coronal or sagittal"):
        mpr.slice_geometry(vol, "transverse")


def test_oblique_volume_uses_the_nearest_axes_and_says_so():
    vol = asymmetric_phantom()
    assert mpr.oblique_note(vol) is None
    for deg in (20.0, 45.0):
        a = np.radians(deg)
        rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        aff = vol.affine.copy()
        aff[:3, :3] = rot @ vol.affine[:3, :3]
        obl = Volume(vol.voxels, vol.spacing, aff, source="tilted")
        axes = mpr.patient_axes(obl)
        assert sorted(axes.voxel_axis) == [0, 1, 2] and axes.oblique_deg == pytest.approx(deg)
        note = mpr.oblique_note(obl, axes)
        assert note and "oblique" in note and f"{deg:.1f} deg" in note
        for plane in mpr.PLANES:
            g = mpr.slice_geometry(obl, plane, axes)
            assert mpr.slice_image(obl, plane, g.count // 2).shape == g.shape
        if deg < 45:      # each voxel axis has one nearest patient axis: the unrotated images
            assert axes.voxel_axis == (0, 1, 2) and axes.sign == (1, 1, 1)
            for plane in mpr.PLANES:
                assert np.array_equal(mpr.slice_values(obl, plane, 5), mpr.slice_values(vol, plane, 5))


# ---------------------------------------------------------------------------------------------
# the CLI
# ---------------------------------------------------------------------------------------------
def _write_nifti(vol: Volume, path) -> None:
    """``vol`` as NIfTI (nibabel: [x, y, z] voxels, RAS affine)."""
    import nibabel as nib
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ vol.affine
    nib.Nifti1Image(np.ascontiguousarray(vol.voxels.transpose(2, 1, 0)), ras).to_filename(str(path))


@pytest.fixture
def phantom_file(tmp_path):
    path = tmp_path / "phantom.nii.gz"
    _write_nifti(stored((1, 0, 1), (1, 2, 0), spacing=(0.8, 1.0, 1.5)), path)
    return path


def test_snapshot_slice_writes_the_grey_slice_without_gl(phantom_file, tmp_path, capsys, monkeypatch):
    from mrviewer import cli
    from mrviewer.images import read_image
    from mrviewer.reading import read_volume
    import mrviewer.render.context as context

    def no_gl(*a, **k):
        raise AssertionError("a slice snapshot must not create a GL context")
    monkeypatch.setattr(context, "create_context", no_gl)
    ref = asymmetric_phantom(spacing=(0.8, 1.0, 1.5))
    for spec, plane, index in (("coronal:center", "coronal", None), ("sagittal:25%", "sagittal", None),
                               ("axial:7", "axial", 7)):
        out = tmp_path / f"{plane}.png"
        rc = cli.main(["snapshot", str(phantom_file), "--slice", spec, "--window", "900", "--level", "550",
                       "-o", str(out)])
        assert rc == 0
        g = mpr.slice_geometry(ref, plane)
        k = index if index is not None else mpr.parse_index(g, spec.split(":")[1])
        img = read_image(out)
        assert img.shape == (*g.shape, 1), (plane, img.shape, g.shape)
        expect = np.rint(mpr.slice_image(ref, plane, k, Window(550, 900)) * 255) / 255
        assert np.allclose(img[..., 0], expect, atol=1e-6), plane
    text = capsys.readouterr().out
    assert "axial 7 of 0..55" in text and "W 900 L 550" in text and "left R, right L, top A" in text
    # --window alone keeps the default level (and the other way round)
    vol = read_volume(phantom_file)
    auto = default_window(vol)
    out = tmp_path / "w.png"
    assert cli.main(["snapshot", str(phantom_file), "--slice", "axial:center", "--window", "300", "-o", str(out)]) == 0
    assert f"W 300 L {auto.level:g}" in capsys.readouterr().out


@pytest.mark.parametrize("spec", ["axial:abc", "foo:3", "axial", "axial:-1", "coronal:1.5"])
def test_snapshot_bad_slice_spec_is_one_line_exit_2(spec, tmp_path, capsys):
    from mrviewer import cli
    with pytest.raises(SystemExit) as e:
        cli.main(["snapshot", "--slice", spec, "-o", str(tmp_path / "s.png")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mrviewer: error: argument --slice"), err


@pytest.mark.parametrize("spec,words", [("axial:56", "from 0 to 55"), ("sagittal:101%", "0% to 100%")])
def test_snapshot_slice_out_of_range_is_one_line_exit_2(spec, words, phantom_file, tmp_path, capsys):
    from mrviewer import cli
    rc = cli.main(["snapshot", str(phantom_file), "--slice", spec, "-o", str(tmp_path / "s.png")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and words in err[0], err
    assert not (tmp_path / "s.png").exists()


# ---------------------------------------------------------------------------------------------
# real data: the LIDC-IDRI-0001 chest CT
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def chest(shared_data):
    from mrviewer.reading import read_volume
    return read_volume(shared_data / "lidc-idri-0001_chest_ct")


def test_chest_ct_axial_slice_is_the_dicom_image_as_viewers_show_it(chest, shared_data):
    """A DICOM slice with ImageOrientationPatient (1,0,0, 0,1,0) is displayed as stored (row 0 at the
    top, column 0 on the left): that is radiological (patient's left on the right, anterior at
    the top). The axial MPR slice through its position is its own rescaled pixels."""
    import pydicom
    files = sorted((shared_data / "lidc-idri-0001_chest_ct").rglob("*.dcm"))
    ds = pydicom.dcmread(files[len(files) // 2])
    assert np.allclose([float(v) for v in ds.ImageOrientationPatient], [1, 0, 0, 0, 1, 0])
    hu = ds.pixel_array * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
    idx = mpr.indices_of_point(chest, [float(v) for v in ds.ImagePositionPatient])
    assert np.array_equal(mpr.slice_values(chest, "axial", idx["axial"]), hu.astype(np.float32))


def test_chest_ct_right_lung_is_the_larger_on_the_images_left(chest):
    """Anatomy: the right lung holds about 53-56 % of the lung volume (the heart lies left). Over
    all axial slices, the air inside the body on the image's left of the body's midline (the
    patient's right) is measured at 52.7 % here; a mirrored display would give 47.3 %."""
    from scipy import ndimage as ndi
    g = mpr.slice_geometry(chest, "axial")
    left = right = 0
    for k in range(g.count):
        a = mpr.slice_values(chest, "axial", k)
        body = ndi.binary_fill_holes(a > -400)
        cols = np.nonzero(body.any(axis=0))[0]
        if cols.size == 0:
            continue
        mid = 0.5 * (cols.min() + cols.max())
        _, x = np.nonzero(body & (a < -400))
        left += int((x < mid).sum())
        right += int((x >= mid).sum())
    frac = left / (left + right)
    assert 0.51 < frac < 0.6, frac


def test_chest_ct_slices_do_not_depend_on_storage(chest, tmp_path):
    """The chest CT written as a RAS NIfTI with its axes permuted (z, x, y) and read back by
    mrviewer's reader gives the same three slices as the DICOM series."""
    vol = permuted(chest, (2, 0, 1))
    path = tmp_path / "chest_permuted.nii"
    _write_nifti(vol, path)
    from mrviewer.reading import read_volume
    back = read_volume(path)
    assert back.orientation_code() != chest.orientation_code()
    for plane in mpr.PLANES:
        k = mpr.slice_geometry(chest, plane).count // 3
        assert np.array_equal(mpr.slice_values(back, plane, k), mpr.slice_values(chest, plane, k)), plane

