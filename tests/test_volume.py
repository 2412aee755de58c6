"""Voxel volumes (``"type": "volume"``, compute/shapes/volume.py) on the device projector, against
closed forms: a uniform volume is mu times the chord of its box; a linear ramp (clamped beyond the
outer voxel centres, as the kernel's trilinear interpolation is) integrates in closed form along each
ray; a voxelised ball lies within the bound its voxels allow; a mesh of higher priority replaces the
volume inside it; HU become mu of the water and air materials at every energy. RTK's Joseph
projector: tests/test_rtk_volume.py.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from analytic import box_chord, circular_geometry, pixel_rays, scene_dict, sphere_chord
from xray_projector.compute import SceneError, load_scene, render
from xray_projector.compute.reference import reference_render
from xray_projector.compute.shapes.primitives import icosphere, rotation_about

SHAPE = (20, 16, 12)
SPACING = np.array([2.0, 1.5, 2.5])
ORIGIN = np.array([-19.0, -10.5, -12.0])  # voxel (0, 0, 0)'s centre; the box is off the rotation axis
DETECTOR, PIXEL = (48, 40), (1.5, 1.5)


def volume_scene(tmp_path, values, volume=None, materials=None, objects=(), views=2, **top):
    """A scene of one volume (``values`` saved beside it) plus mesh ``objects`` (scene_dict's rows)."""
    np.save(tmp_path / "values.npy", np.asarray(values, dtype=np.float32))
    data = scene_dict(list(objects), materials or {"water": 0.02},
                      circular_geometry(detector=DETECTOR, pixel_size=PIXEL, views=views, start_angle=20.0))
    entry = {"name": "ct", "type": "volume", "material": "water", "values": "values.npy", "unit": "mu",
             "origin": ORIGIN.tolist(), "spacing": SPACING.tolist()}
    entry.update(volume or {})
    entry = {key: value for key, value in entry.items() if value is not None}  # None: leave the field out
    data["objects"].insert(0, entry)
    data.update(top)
    return load_scene(data, base_dir=tmp_path)


def index_rays(scene, view, affine):
    """Each pixel's ray in voxel index space: q(t) = q0 + t dq, t in mm from the source."""
    origins, directions = pixel_rays(scene.geometry.matrices[view], *DETECTOR)
    inverse = np.linalg.inv(affine)
    return origins @ inverse[:3, :3].T + inverse[:3, 3], directions @ inverse[:3, :3].T


def box_interval(q0, dq, shape):
    """[t_in, t_out] of the ray inside the voxels' box, index -0.5 to n - 0.5 (NaN where it misses)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (-0.5 - q0) / dq
        b = (np.array(shape) - 0.5 - q0) / dq
    t0, t1 = np.minimum(a, b).max(axis=-1), np.maximum(a, b).min(axis=-1)
    return t0, np.where(t1 > t0, t1, np.nan)


def clamped_integral(alpha, beta, top, t0, t1):
    """The exact integral of clamp(alpha + beta t, 0, top) over [t0, t1] (beta != 0)."""
    def antiderivative(x):  # of clamp(s, 0, top) from 0
        return np.where(x <= 0, 0.0, np.where(x <= top, x * x / 2, top * top / 2 + top * (x - top)))
    return (antiderivative(alpha + beta * t1) - antiderivative(alpha + beta * t0)) / beta


def axis_affine(rotation=np.eye(3)):
    affine = np.eye(4)
    affine[:3, :3] = rotation @ np.diag(SPACING)
    affine[:3, 3] = rotation @ ORIGIN
    return affine


@pytest.mark.parametrize("mirrored", [False, True])
def test_a_uniform_rotated_volume_is_mu_times_the_chord_of_its_box(tmp_path, mirrored):
    rotation = rotation_about((1.0, 2.0, 0.5), 35.0) @ np.diag([1.0, 1.0, -1.0 if mirrored else 1.0])
    affine = axis_affine(rotation)
    scene = volume_scene(tmp_path, np.full(SHAPE, 0.03), {"affine": affine.tolist(), "origin": None, "spacing": None})
    out = render(scene, outputs=("line_integral", "path_length"))
    for view in range(2):
        q0, dq = index_rays(scene, view, affine)
        t0, t1 = box_interval(q0, dq, SHAPE)
        chord = np.nan_to_num(t1 - t0)
        assert np.count_nonzero(chord > 10.0) > 300
        np.testing.assert_allclose(out["line_integral"][view], 0.03 * chord, atol=2e-5)
        np.testing.assert_allclose(out["path_length.water"][view], 0.03 / 0.02 * chord, atol=1e-3)


def test_a_transform_moves_the_voxels_of_origin_and_spacing(tmp_path):
    """``transform`` (a Blender object's world matrix) applies after origin and spacing: the uniform
    volume is mu times the chord of the box that transform @ affine places."""
    transform = np.eye(4)
    transform[:3, :3] = rotation_about((0.3, -1.0, 2.0), 50.0) * 0.8
    transform[:3, 3] = [4.0, -3.0, 2.5]
    scene = volume_scene(tmp_path, np.full(SHAPE, 0.03), {"transform": transform.tolist()})
    out = render(scene)["line_integral"]
    q0, dq = index_rays(scene, 1, transform @ axis_affine())
    t0, t1 = box_interval(q0, dq, SHAPE)
    chord = np.nan_to_num(t1 - t0)
    assert np.count_nonzero(chord > 10.0) > 300
    np.testing.assert_allclose(out[1], 0.03 * chord, atol=2e-5)


def test_a_linear_ramp_integrates_to_its_closed_form(tmp_path):
    """values = a + b . (i, j, k): trilinear interpolation reproduces it exactly between the voxel
    centres and the kernel clamps it beyond them, so along each ray it is a sum of clamped linear
    functions; the midpoint rule is exact on each linear piece, leaving at most
    |b_i dq_i| step^2 / 8 at each of the two kinks per axis (dq_i: index per mm along the ray),
    plus float32 rounding."""
    a, b = 0.01, np.array([0.002, -0.001, 0.0015])
    i, j, k = np.meshgrid(*(np.arange(n) for n in SHAPE), indexing="ij")
    scene = volume_scene(tmp_path, a + b[0] * i + b[1] * j + b[2] * k)
    out = render(scene)["line_integral"]
    affine = axis_affine()
    for view in range(2):
        q0, dq = index_rays(scene, view, affine)
        t0, t1 = box_interval(q0, dq, SHAPE)
        inside = np.isfinite(t1)
        expected = a * np.nan_to_num(t1 - t0)
        for axis in range(3):
            expected += b[axis] * np.nan_to_num(clamped_integral(q0[..., axis], dq[..., axis], SHAPE[axis] - 1, t0, t1))
        kinks = 2 * np.abs(b * dq).sum(axis=-1) * scene.objects[0].step_mm ** 2 / 8
        assert inside.sum() > 300 and expected.max() > 0.2
        error = np.abs(out[view] - expected)[inside]
        assert np.all(error <= kinks[inside] + 1e-5 * expected[inside] + 1e-6)
        assert error.max() > 1e-7  # not compared with itself
        assert np.all(out[view][~inside] == 0)


def test_a_voxelised_ball_lies_within_its_discretisation_bound(tmp_path):
    """Voxels whose centre lies in the ball hold mu. The interpolated value at a point uses the
    8 centres of its cell, all within sqrt(3) h of it (h the largest voxel size): it is mu deeper
    than sqrt(3) h inside the sphere and 0 farther than that outside, so each ray's integral lies
    between mu (chord(R - sqrt(3) h) - s) and mu (chord(R + sqrt(3) h) + s), s the marching step
    (the midpoint rule misplaces each end of an interval by at most one step)."""
    centre, radius, mu = np.array([2.0, -1.0, 1.5]), 9.0, 0.025
    centres = ORIGIN + np.stack(np.meshgrid(*(np.arange(n) for n in SHAPE), indexing="ij"), axis=-1) * SPACING
    values = np.where(np.linalg.norm(centres - centre, axis=-1) <= radius, mu, 0.0)
    scene = volume_scene(tmp_path, values)
    out = render(scene)["line_integral"]
    reach, step = np.sqrt(3.0) * SPACING.max(), 0.5 * SPACING.min()
    for view in range(2):
        o, d = pixel_rays(scene.geometry.matrices[view], *DETECTOR)
        inner, outer = sphere_chord(o, d, centre, radius - reach), sphere_chord(o, d, centre, radius + reach)
        low = mu * np.maximum(inner - step, 0.0)
        high = np.where(outer > 0, mu * (outer + step), 0.0)
        assert np.all(out[view] >= low - 1e-5) and np.all(out[view] <= high + 1e-5)
        exact = mu * sphere_chord(o, d, centre, radius)
        assert np.count_nonzero(exact > 0.3) > 50
        # the bound is not vacuous: the voxelisation error is a small part of the signal on average
        assert np.abs(out[view] - exact).mean() < 0.1 * exact[exact > 0].mean()


def test_a_mesh_of_higher_priority_replaces_the_volume_inside_it(tmp_path):
    mu_volume, mu_mesh = 0.02, 0.05
    ball = icosphere((1.0, 0.5, -1.0), 7.0, subdivisions=3)
    mesh_only = load_scene(scene_dict([("implant", "metal", 1, *ball)], {"metal": mu_mesh},
                                      circular_geometry(detector=DETECTOR, pixel_size=PIXEL, views=2, start_angle=20.0)))
    chord = reference_render(mesh_only)["path_length.metal"]  # float64 ray caster of the same mesh
    box = (ORIGIN - SPACING / 2, ORIGIN + (np.array(SHAPE) - 0.5) * SPACING)
    for implant_priority, wins in ((1, True), (-1, False)):
        scene = volume_scene(tmp_path, np.full(SHAPE, mu_volume), materials={"water": mu_volume, "metal": mu_mesh},
                             objects=[("implant", "metal", implant_priority, *ball)])
        out = render(scene, outputs=("line_integral", "path_length"))
        for view in range(2):
            o, d = pixel_rays(scene.geometry.matrices[view], *DETECTOR)
            length = box_chord(o, d, *box)
            inside = chord[view] if wins else 0.0
            np.testing.assert_allclose(out["line_integral"][view], mu_mesh * inside + mu_volume * (length - inside),
                                       atol=3e-5)
            np.testing.assert_allclose(out["path_length.metal"][view], inside, atol=2e-3)
        assert np.count_nonzero(chord > 5.0) > 50


WATER = {"table": [[40.0, 0.0268], [100.0, 0.0171]]}  # 1/mm at the table's energies (log-log between)
AIR = {"table": [[40.0, 0.0000295], [100.0, 0.0000186]]}


@pytest.mark.parametrize("energy", [40.0, 70.0, 100.0])
def test_hounsfield_units_become_mu_of_water_and_air_at_the_energy(tmp_path, energy):
    hu = np.full(SHAPE, 350.0)
    hu[:, :, :4] = -1000.0  # an air gap: only air's mu there
    scene = volume_scene(tmp_path, hu, {"unit": "hu", "air": "air"}, materials={"water": WATER, "air": AIR},
                         energy_keV=energy)
    mu_water, mu_air = scene.materials["water"].mu, scene.materials["air"].mu
    out = render(scene, outputs=("line_integral", "path_length"))
    # the same volume as mu by the definition HU = 1000 (mu - mu_water) / (mu_water - mu_air)
    as_mu = volume_scene(tmp_path, mu_water + hu / 1000.0 * (mu_water - mu_air), materials={"water": WATER},
                         energy_keV=energy)
    np.testing.assert_allclose(out["line_integral"], render(as_mu)["line_integral"], rtol=1e-4, atol=1e-6)
    length = out["path_length.water"] + out["path_length.air"]  # (1 + h) + (-h) per mm: the chord
    affine = axis_affine()
    q0, dq = index_rays(scene, 0, affine)
    t0, t1 = box_interval(q0, dq, SHAPE)
    np.testing.assert_allclose(length[0], np.nan_to_num(t1 - t0), atol=2e-3)


def test_a_spectral_render_of_hounsfield_units_takes_each_bins_mu(tmp_path):
    """HU -400 is 0.6 mm of water and 0.4 mm of air per mm at every energy, so under a spectrum
    sampled at the tables' energies the volume renders as a box mesh of that mixture's table."""
    spectrum = {"energies_keV": [40.0, 100.0], "photons": [1.0, 2.0]}
    scene = volume_scene(tmp_path, np.full(SHAPE, -400.0), {"unit": "hu", "air": "air"},
                         materials={"water": WATER, "air": AIR}, spectrum=spectrum)
    mixture = {"table": [[e, 0.6 * w + 0.4 * a] for (e, w), (_, a) in zip(WATER["table"], AIR["table"])]}
    lo, hi = ORIGIN - SPACING / 2, ORIGIN + (np.array(SHAPE) - 0.5) * SPACING
    from xray_projector.compute.shapes.primitives import box

    mesh = scene_dict([("ct", "mix", 0, *box(lo, hi))], {"mix": mixture},
                      circular_geometry(detector=DETECTOR, pixel_size=PIXEL, views=2, start_angle=20.0))
    mesh["spectrum"] = spectrum
    expected = render(load_scene(mesh))["line_integral"]
    got = render(scene)["line_integral"]
    assert expected.max() > 0.2
    np.testing.assert_allclose(got, expected, rtol=2e-4, atol=2e-6)


@pytest.mark.parametrize("change, message", [
    ({"unit": None}, "missing field 'unit'"),
    ({"unit": "kelvin"}, "field 'unit' must be one of 'mu', 'hu'"),
    ({"air": "water"}, "field 'air' applies to \"unit\": \"hu\" volumes only"),
    ({"unit": "hu", "air": "lead"}, "field 'air': unknown material 'lead'"),
    ({"spacing": [1.0, 0.0, 1.0]}, "field 'spacing' must be three positive numbers"),
    ({"affine": np.eye(4).tolist()}, "give either 'affine' or 'origin' and 'spacing', not both"),
    ({"step_voxels": 0}, "field 'step_voxels' must be above 0"),
    ({"transform": np.eye(4)[:3].tolist()}, "field 'transform' must be 4 x 4 rows ending in [0, 0, 0, 1]"),
    ({"spacings": [1, 1, 1]}, "unknown field 'spacings' (did you mean 'spacing'?)"),
])
def test_bad_volume_fields_are_one_line_errors_naming_the_field(tmp_path, change, message):
    with pytest.raises(SceneError) as error:
        volume_scene(tmp_path, np.ones(SHAPE), change)
    assert message in str(error.value) and "objects[0]" in str(error.value) and "\n" not in str(error.value)


def test_a_volume_that_is_not_three_dimensional_is_refused(tmp_path):
    with pytest.raises(SceneError, match=r"\(objects\[0\]\): field 'values': values.npy must hold a 3-D array"):
        volume_scene(tmp_path, np.ones((4, 4)))


def test_label_layers_give_a_volume_its_box_where_it_wins(tmp_path):
    ball = icosphere((1.0, 0.5, -1.0), 7.0, subdivisions=3)
    scene = volume_scene(tmp_path, np.full(SHAPE, 0.02), materials={"water": 0.02, "metal": 0.05},
                         objects=[("implant", "metal", 1, *ball)])
    out = render(scene, outputs=("object_path_length", "label"))
    chord = reference_render(load_scene(scene_dict(
        [("implant", "metal", 1, *ball)], {"metal": 0.05},
        circular_geometry(detector=DETECTOR, pixel_size=PIXEL, views=2, start_angle=20.0))))["path_length.metal"]
    box = (ORIGIN - SPACING / 2, ORIGIN + (np.array(SHAPE) - 0.5) * SPACING)
    o, d = pixel_rays(scene.geometry.matrices[0], *DETECTOR)
    np.testing.assert_allclose(out["object_path_length.ct"][0], box_chord(o, d, *box) - chord[0], atol=2e-3)
    np.testing.assert_allclose(out["object_path_length.implant"][0], chord[0], atol=2e-3)


def test_the_reference_and_the_gradients_refuse_a_volume_naming_it(tmp_path):
    from xray_projector.compute.gradients import vjp

    scene = volume_scene(tmp_path, np.ones(SHAPE))
    with pytest.raises(SceneError, match="object 'ct' is a voxel volume, which the float64 reference does not"):
        reference_render(scene)
    with pytest.raises(SceneError, match="object 'ct' is a voxel volume, which the gradient does not"):
        vjp(scene, np.ones((2, DETECTOR[1], DETECTOR[0])), wrt=("mu",))


def write_ct_series(folder, hu, origin, spacing, rotation):
    """``hu`` [i, j, k] as a DICOM CT series (int16 with slope 1, intercept -1024), one file a slice k,
    written in shuffled order: column i along rotation's first axis, row j along its second."""
    pydicom = pytest.importorskip("pydicom", reason="pydicom not installed (pinned in requirements.txt)")
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    folder.mkdir()
    for k in np.random.default_rng(3).permutation(hu.shape[2]):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.2"  # CT Image Storage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = FileDataset(None, {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID, ds.SOPInstanceUID = meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID
        ds.Modality = "CT"
        ds.ImageOrientationPatient = [*rotation[:, 0], *rotation[:, 1]]
        ds.ImagePositionPatient = list(origin + k * spacing[2] * rotation[:, 2])
        ds.PixelSpacing = [spacing[1], spacing[0]]  # between rows (j), between columns (i)
        ds.Rows, ds.Columns = hu.shape[1], hu.shape[0]
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
        ds.RescaleSlope, ds.RescaleIntercept = 1, -1024
        ds.PixelData = np.ascontiguousarray((hu[:, :, k].T + 1024).astype(np.int16)).tobytes()
        ds.save_as(str(folder / f"slice{k:03d}.dcm"), enforce_file_format=True)
    return pydicom


def test_a_dicom_series_reads_as_the_array_and_affine_it_was_written_from(tmp_path):
    rotation = rotation_about((0.0, 0.0, 1.0), 30.0)
    hu = np.random.default_rng(1).integers(-1000, 1500, SHAPE).astype(np.float64)
    write_ct_series(tmp_path / "series", hu, ORIGIN, SPACING, rotation)
    from_dicom = volume_scene(tmp_path, np.zeros(SHAPE), {"values": "series", "unit": "hu", "origin": None, "spacing": None})
    volume = from_dicom.objects[0]
    np.testing.assert_array_equal(volume.values, hu)
    expected = np.eye(4)
    expected[:3, :3], expected[:3, 3] = rotation @ np.diag(SPACING), ORIGIN
    np.testing.assert_allclose(volume.affine, expected, atol=1e-9)
    as_array = volume_scene(tmp_path, hu, {"unit": "hu", "affine": expected.tolist(), "origin": None, "spacing": None})
    np.testing.assert_array_equal(render(from_dicom)["line_integral"], render(as_array)["line_integral"])


def test_a_dicom_folder_with_unequal_slice_gaps_is_refused(tmp_path):
    write_ct_series(tmp_path / "series", np.zeros(SHAPE), ORIGIN, SPACING, np.eye(3))
    (tmp_path / "series" / "slice005.dcm").unlink()
    with pytest.raises(SceneError, match=r"field 'values': the slices of series are not equally spaced"):
        volume_scene(tmp_path, np.zeros(SHAPE), {"values": "series", "unit": "hu", "origin": None, "spacing": None})


def nifti_affine():
    """A NIfTI affine that is neither axis-aligned nor right-handed: voxel (i, j, k) -> RAS+ mm (x
    to the patient's right, y anterior, z superior: the sform as nibabel holds it), mirrored along i
    as radiological (LAS) files are, turned 35 degrees, off the origin."""
    return axis_affine(rotation_about((1.0, 2.0, 0.5), 35.0) @ np.diag([-1.0, 1.0, 1.0]))


def test_a_nifti_file_projects_as_the_npy_of_its_array_and_affine(tmp_path):
    """int16 stored values with a slope and an intercept (as CT NIfTI files hold HU): nibabel
    rescales them, and the file's sform is the voxel-to-world affine, taken as world mm as it stands."""
    nibabel = pytest.importorskip("nibabel", reason="nibabel not installed (pinned in requirements.txt)")
    stored = np.random.default_rng(2).integers(0, 2500, SHAPE).astype(np.int16)
    image = nibabel.Nifti1Image(stored, nifti_affine())
    image.header.set_slope_inter(0.5, -1000.0)
    nibabel.save(image, str(tmp_path / "scan.nii.gz"))
    from_nifti = volume_scene(tmp_path, np.zeros(SHAPE), {"values": "scan.nii.gz", "unit": "hu",
                                                          "origin": None, "spacing": None})
    hu = 0.5 * stored.astype(np.float64) - 1000.0
    np.testing.assert_array_equal(from_nifti.objects[0].values, hu)
    np.testing.assert_allclose(from_nifti.objects[0].affine, nifti_affine(), atol=1e-5)  # the sform is float32
    as_array = volume_scene(tmp_path, hu, {"unit": "hu", "affine": nifti_affine().tolist(), "origin": None, "spacing": None})
    nifti_image, npy_image = render(from_nifti)["line_integral"], render(as_array)["line_integral"]
    assert np.count_nonzero(npy_image > 0.1) > 300
    np.testing.assert_allclose(nifti_image, npy_image, rtol=1e-4, atol=1e-5)


def test_a_nifti_file_without_nibabel_is_refused_naming_the_package(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "nibabel", None)  # import nibabel raises ImportError
    (tmp_path / "scan.nii.gz").write_bytes(b"\0" * 352)
    with pytest.raises(SceneError) as error:
        volume_scene(tmp_path, np.ones(SHAPE), {"values": "scan.nii.gz"})
    message = str(error.value)
    assert "objects[0]" in message and "field 'values'" in message and "\n" not in message
    assert "reading scan.nii.gz needs the nibabel package (pip install nibabel)" in message


def test_two_overlapping_volumes_resolve_by_priority(tmp_path):
    """A small volume of higher priority inside the first: its own values inside its box, the
    first's outside it (each volume's voxels found at its own offset in the kernel's data)."""
    inner_shape, inner_origin, inner_spacing = (6, 5, 4), np.array([-4.0, -3.0, -2.5]), np.array([1.6, 1.5, 1.7])
    np.save(tmp_path / "inner.npy", np.full(inner_shape, 0.07, dtype=np.float32))
    inner = {"name": "inner", "type": "volume", "material": "water", "values": "inner.npy", "unit": "mu",
             "origin": inner_origin.tolist(), "spacing": inner_spacing.tolist(), "priority": 2}
    np.save(tmp_path / "values.npy", np.full(SHAPE, 0.02, dtype=np.float32))
    scene_data = scene_dict([], {"water": 0.02},
                            circular_geometry(detector=DETECTOR, pixel_size=PIXEL, views=2, start_angle=20.0))
    outer = {"name": "ct", "type": "volume", "material": "water", "values": "values.npy", "unit": "mu",
             "origin": ORIGIN.tolist(), "spacing": SPACING.tolist()}
    scene_data["objects"] = [outer, inner]
    scene = load_scene(scene_data, base_dir=tmp_path)
    out = render(scene)["line_integral"]
    for view in range(2):
        o, d = pixel_rays(scene.geometry.matrices[view], *DETECTOR)
        length = box_chord(o, d, ORIGIN - SPACING / 2, ORIGIN + (np.array(SHAPE) - 0.5) * SPACING)
        small = box_chord(o, d, inner_origin - inner_spacing / 2, inner_origin + (np.array(inner_shape) - 0.5) * inner_spacing)
        assert np.count_nonzero(small > 3.0) > 20
        np.testing.assert_allclose(out[view], 0.07 * small + 0.02 * (length - small), atol=3e-5)


def test_a_view_drawn_in_row_bands_marches_each_pixel_along_its_own_ray(tmp_path):
    """With room for a few hundred fragments the view is drawn in bands of rows, each resolved with
    its own row offset: the ramp volume's image must not change (a wrong offset moves the rays)."""
    from xray_projector.compute.opencl.projector import Projector

    i, j, k = np.meshgrid(*(np.arange(n) for n in SHAPE), indexing="ij")
    scene = volume_scene(tmp_path, 0.01 + 0.002 * i - 0.001 * j + 0.0015 * k, views=1)
    whole = Projector().render(scene)["line_integral"]
    tiled = Projector(strategy="global", max_fragments=400, min_fragments=16)
    banded = tiled.render(scene)["line_integral"]
    assert tiled.stats.views[0].tiles > 4
    np.testing.assert_allclose(banded, whole, rtol=1e-6, atol=1e-7)
