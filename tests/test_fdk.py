"""FDK reconstruction, HU calibration and geometry export (compute/reconstruction/fdk.py).

Projections are closed-form line integrals of an ellipsoid phantom (chord
lengths), so the test does not depend on the projector.
"""

import xml.etree.ElementTree as ET

import numpy as np
import pytest

pytest.importorskip("xraylib")

from xray_projector.compute.errors import SceneError
from xray_projector.compute.reconstruction.fdk import (
    TO_RTK,
    VolumeGrid,
    astra_cone_vec,
    backproject_numpy,
    backproject_opencl,
    fdk,
    filter_projections,
    parker_weight,
    ramp_filter,
    rtk_matrices,
    rtk_projection_origin,
    to_hu,
    water_calibration,
    write_rtk_geometry,
)
from xray_projector.compute.geometry import Geometry, circular_angles, circular_matrices, ray_directions, source_position
from xray_projector.compute.physics.materials import material_from_spec
from xray_projector.compute.physics.spectrum import Spectrum

ENERGY = 70.0
MU_WATER = float(material_from_spec("water", {"database": "water"}).mu(ENERGY))
MU_AIR = float(material_from_spec("air", {"database": "air"}).mu(ENERGY))
MU_BONE = float(material_from_spec("bone", {"database": "cortical_bone"}).mu(ENERGY))

BONE_CENTER = (25.0, -12.0, 8.0)  # off-centre and asymmetric, so any flip of x, y or z shows
BONE_AXES = (10.0, 7.0, 6.0)
POCKET_CENTER = (-20.0, 15.0, -4.0)
POCKET_AXES = (7.0, 7.0, 7.0)
WATER_AXES = (52.0, 44.0, 38.0)
AIR_AXES = (60.0, 56.0, 44.0)

# additive ellipsoids: (centre, semi-axes, mu added inside)
PHANTOM = [
    ((0.0, 0.0, 0.0), AIR_AXES, MU_AIR),
    ((0.0, 0.0, 0.0), WATER_AXES, MU_WATER - MU_AIR),
    (BONE_CENTER, BONE_AXES, MU_BONE - MU_WATER),
    (POCKET_CENTER, POCKET_AXES, MU_AIR - MU_WATER),
]

GRID = VolumeGrid((64, 64, 64), (2.0, 2.0, 2.0))


def circular(views=180, arc=360.0, offset=(0.0, 0.0), detector=(128, 96), pixel=(2.0, 2.0), sid=800.0, sdd=1200.0):
    angles = circular_angles(views, 0.0, arc)
    return Geometry(circular_matrices(sid, sdd, detector, pixel, angles, offset), detector, pixel, None, angles)


def line_integrals(geometry, ellipsoids):
    """Closed-form line integrals through axis-aligned ellipsoids (chord formula)."""
    width, height = geometry.detector
    out = np.zeros((geometry.views, height, width))
    for k, matrix in enumerate(geometry.matrices):
        source = source_position(matrix)
        d = ray_directions(matrix, width, height)
        for center, axes, mu in ellipsoids:
            p = (source - np.asarray(center)) / np.asarray(axes)
            q = d / np.asarray(axes)
            qq = np.einsum("hwi,hwi->hw", q, q)
            pq = q @ p
            disc = pq * pq - qq * (p @ p - 1.0)
            out[k] += mu * np.where(disc > 0, 2.0 * np.sqrt(np.maximum(disc, 0.0)) / qq, 0.0)
    return out


def inside(grid, center, axes, margin=0.0):
    xs, ys, zs = grid.axes()
    r = sum(((a[None, None, :] if i == 0 else a[None, :, None] if i == 1 else a[:, None, None]) - c) ** 2 / (s + margin) ** 2
            for i, (a, c, s) in enumerate(zip((xs, ys, zs), center, axes)))
    return r <= 1.0


def mid_plane(grid, half_height):
    zs = grid.axes()[2]
    return np.broadcast_to((np.abs(zs) <= half_height)[:, None, None], grid.array_shape)


@pytest.fixture(scope="module")
def full_scan(backend):
    # a principal point off the detector centre checks the filter and weights use it
    geometry = circular(views=180, offset=(0.5, -0.25))
    volume = fdk(line_integrals(geometry, PHANTOM), geometry, GRID, backend=backend)
    return geometry, volume


def water_roi(grid, half_height=8.0, margin=5.0):
    return (inside(grid, (0, 0, 0), WATER_AXES, -margin) & ~inside(grid, BONE_CENTER, BONE_AXES, margin)
            & ~inside(grid, POCKET_CENTER, POCKET_AXES, margin) & mid_plane(grid, half_height))


def test_fdk_reproduces_phantom_mu_near_the_mid_plane(full_scan):
    _, volume = full_scan
    calibration = water_calibration(Spectrum.monochromatic(ENERGY))
    assert calibration.mu_water == pytest.approx(MU_WATER, rel=1e-12)
    assert calibration.mu_air == pytest.approx(MU_AIR, rel=1e-12)
    hu = calibration.to_hu(volume)
    water = hu[water_roi(GRID)]
    assert abs(water.mean()) < 2.0, water.mean()
    assert np.median(np.abs(water)) < 6.0  # point-sampled sharp edges alias: ~7 HU rms, 4 HU median
    bone = hu[inside(GRID, BONE_CENTER, BONE_AXES, -3.0)]
    bone_true = to_hu(MU_BONE, MU_WATER, MU_AIR)
    assert abs(bone.mean() - bone_true) < 10.0, (bone.mean(), bone_true)


def test_hu_of_water_is_0_and_air_is_minus_1000_after_calibration(full_scan):
    _, volume = full_scan
    hu = water_calibration(Spectrum.monochromatic(ENERGY)).to_hu(volume)
    assert abs(hu[water_roi(GRID)].mean()) < 2.0
    pocket = hu[inside(GRID, POCKET_CENTER, POCKET_AXES, -2.5)]
    assert abs(pocket.mean() + 1000.0) < 5.0, pocket.mean()
    shell = inside(GRID, (0, 0, 0), AIR_AXES, -2.5) & ~inside(GRID, (0, 0, 0), WATER_AXES, 2.5) & mid_plane(GRID, 20.0)
    assert abs(hu[shell].mean() + 1000.0) < 5.0, hu[shell].mean()
    assert to_hu(MU_WATER, MU_WATER, MU_AIR) == 0.0 and to_hu(MU_AIR, MU_WATER, MU_AIR) == -1000.0


def bone_centroid(volume):
    xs, ys, zs = GRID.axes()
    mask = volume > 0.5 * (MU_WATER + MU_BONE)
    weights = np.where(mask, volume, 0.0)
    total = weights.sum()
    return np.array([
        (weights * xs[None, None, :]).sum() / total,
        (weights * ys[None, :, None]).sum() / total,
        (weights * zs[:, None, None]).sum() / total,
    ])


def test_off_center_object_is_reconstructed_at_its_position(full_scan, backend):
    geometry, volume = full_scan
    np.testing.assert_allclose(bone_centroid(volume), BONE_CENTER, atol=0.5)
    # projections taken with the opposite rotation direction, reconstructed with
    # this geometry, put the bone elsewhere: the test would catch a flipped direction
    flipped = circular(views=180, arc=-360.0, offset=(0.5, -0.25))
    wrong = fdk(line_integrals(flipped, PHANTOM), geometry, GRID, backend=backend)
    assert np.linalg.norm(bone_centroid(wrong) - np.array(BONE_CENTER)) > 10.0


@pytest.mark.parametrize("arc", [200.0, -200.0])
def test_short_scan_with_parker_weights(arc, backend):
    # fan half-angle atan(127 / 1200) = 6.0 degrees, so 200 degrees >= 180 + fan
    geometry = circular(views=100, arc=arc)
    volume = fdk(line_integrals(geometry, PHANTOM), geometry, GRID, backend=backend)
    hu = to_hu(volume, MU_WATER, MU_AIR)
    water = hu[water_roi(GRID)]
    assert abs(water.mean()) < 3.0, water.mean()
    assert water.std() < 12.0, water.std()  # wrong Parker weights give ~65 HU
    np.testing.assert_allclose(bone_centroid(volume), BONE_CENTER, atol=0.5)


def test_parker_weights_of_redundant_rays_sum_to_one():
    rng = np.random.default_rng(0)
    delta = np.radians(8.0)
    gamma = rng.uniform(-delta, delta, 2000)
    beta = rng.uniform(0.0, np.pi + 2 * delta, 2000)
    partner = beta + np.pi + 2 * gamma
    use = partner <= np.pi + 2 * delta
    total = parker_weight(beta[use], gamma[use], delta) + parker_weight(partner[use], -gamma[use], delta)
    np.testing.assert_allclose(total, 1.0, atol=1e-12)


def test_ramp_filter_from_spatial_kernel():
    response = ramp_filter(128, 1.5, "ram-lak")
    assert len(response) == 129  # padded to 256 >= 2 x 128
    freq = np.fft.rfftfreq(256, d=1.5)
    assert 0 < response[0] < 0.01 * response[-1]  # small positive DC, not zero
    middle = slice(20, 100)
    np.testing.assert_allclose(response[middle], np.abs(freq[middle]), rtol=0.02)  # |f|, cycles/mm
    shepp = ramp_filter(128, 1.5, "shepp-logan")
    assert shepp[-1] == pytest.approx(response[-1] * 2 / np.pi)
    with pytest.raises(SceneError, match="unknown filter"):
        ramp_filter(128, 1.0, "butterworth")


def test_opencl_backprojector_equals_numpy_reference(opencl_queue):
    queue = opencl_queue
    geometry = circular(views=40, offset=(0.3, -0.2))
    filtered = filter_projections(line_integrals(geometry, PHANTOM), geometry)
    grid = VolumeGrid((40, 36, 30), (3.0, 3.2, 2.5), center=(1.0, -2.0, 3.0))
    reference = backproject_numpy(filtered, geometry, grid)
    device = backproject_opencl(filtered, geometry, grid, queue=queue, max_views_per_launch=16)
    assert device.dtype == np.float32 and device.shape == (30, 36, 40)
    assert np.abs(device - reference).max() < 1e-4 * np.abs(reference).max()


def test_fdk_input_errors():
    geometry = circular(views=10)
    with pytest.raises(SceneError, match="10 views"):
        filter_projections(np.zeros((9, 96, 128)), geometry)
    with pytest.raises(SceneError, match="detector"):
        filter_projections(np.zeros((10, 96, 127)), geometry)
    with pytest.raises(SceneError, match="unknown backend"):
        fdk(np.zeros((10, 96, 128)), geometry, GRID, backend="cuda")


# --------------------------------------------------------------------------- export


def test_rtk_geometry_xml_maps_every_point_like_our_matrices(tmp_path):
    geometry = circular(views=12, offset=(1.5, -2.0), detector=(64, 48), pixel=(0.75, 0.5))
    path = tmp_path / "geometry.xml"
    write_rtk_geometry(path, geometry)
    root = ET.parse(path).getroot()
    assert root.tag == "RTKThreeDCircularGeometry" and root.get("version") == "3"
    assert float(root.find("SourceToIsocenterDistance").text) == 800.0
    assert float(root.find("SourceToDetectorDistance").text) == 1200.0
    assert float(root.find("ProjectionOffsetX").text) == pytest.approx(-1.5 * 0.75)
    assert float(root.find("ProjectionOffsetY").text) == pytest.approx(-2.0 * 0.5)
    projections = root.findall("Projection")
    assert len(projections) == 12
    angles = [float(p.find("GantryAngle").text) for p in projections]
    np.testing.assert_allclose(angles, geometry.angles % 360.0)
    written = np.array([[float(x) for x in p.find("Matrix").text.split()] for p in projections]).reshape(-1, 3, 4)
    np.testing.assert_allclose(written, rtk_matrices(geometry), rtol=1e-14)
    # RTK sees our point X at RTK coordinates TO_RTK X, on row-reversed projections
    rng = np.random.default_rng(1)
    points = rng.uniform(-60, 60, (50, 3))
    ox, oy = rtk_projection_origin(geometry)
    for ours, theirs in zip(geometry.matrices, written):
        a = np.c_[points, np.ones(50)] @ ours.T
        i, j = a[:, 0] / a[:, 2], a[:, 1] / a[:, 2]
        b = np.c_[points @ TO_RTK.T, np.ones(50)] @ theirs.T
        u, v = b[:, 0] / b[:, 2], b[:, 1] / b[:, 2]
        np.testing.assert_allclose(u, ox + i * 0.75, atol=1e-9)
        np.testing.assert_allclose(v, oy + (48 - 1 - j) * 0.5, atol=1e-9)


def test_astra_cone_vec_rays_hit_the_same_pixels():
    geometry = circular(views=8, offset=(0.7, 1.2), detector=(64, 48), pixel=(0.75, 0.5))
    vectors = astra_cone_vec(geometry)
    assert vectors.shape == (8, 12)
    width, height = geometry.detector
    for matrix, row in zip(geometry.matrices, vectors):
        source, center, u, v = row[:3], row[3:6], row[6:9], row[9:]
        np.testing.assert_allclose(source, source_position(matrix), atol=1e-9)
        for i, j in [(0, 0), (63, 0), (10, 40), (31.5, 23.5)]:
            point = center + (i - (width - 1) / 2) * u + (j - (height - 1) / 2) * v
            image = matrix @ np.append(point, 1.0)
            np.testing.assert_allclose(image[:2] / image[2], (i, j), atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(u), 0.75)
        np.testing.assert_allclose(v / 0.5, (0.0, 0.0, -1.0), atol=1e-12)
    np.testing.assert_allclose(astra_cone_vec(geometry, voxel_size=2.0), vectors / 2.0)


def test_export_rejects_non_circular_geometry():
    geometry = circular(views=4)
    tilted = geometry.matrices.copy()
    rotation = np.array([[1, 0, 0], [0, np.cos(0.2), -np.sin(0.2)], [0, np.sin(0.2), np.cos(0.2)]])
    tilted[:, :, :3] = tilted[:, :, :3] @ rotation
    bad = Geometry(tilted, geometry.detector, geometry.pixel_size)
    with pytest.raises(SceneError, match="circular"):
        rtk_matrices(bad)


def test_calibration_from_volume_maps_the_masked_means_to_0_and_minus_1000_hu():
    from xray_projector.compute.reconstruction.fdk import calibration_from_volume

    rng = np.random.default_rng(4)
    volume = np.full((6, 5, 4), 0.05)
    water, air = np.zeros(volume.shape, bool), np.zeros(volume.shape, bool)
    water[:3], air[4:] = True, True
    volume[water] = 0.0193 + rng.normal(0, 1e-4, water.sum())
    volume[air] = 2e-5 + rng.normal(0, 1e-6, air.sum())
    calibration = calibration_from_volume(volume, water, air)
    assert calibration.mu_water == pytest.approx(volume[water].sum() / water.sum(), rel=1e-12)
    hu = calibration.to_hu(volume)
    assert hu[water].mean() == pytest.approx(0.0, abs=1e-9)
    assert hu[air].mean() == pytest.approx(-1000.0, abs=1e-9)
    assert calibration_from_volume(volume, water).mu_air == 0.0  # no air mask: mu_air 0
    with pytest.raises(SceneError, match="water mask selects no voxels"):
        calibration_from_volume(volume, np.zeros(volume.shape, bool))
