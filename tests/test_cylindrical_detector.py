"""Cylindrical detectors (``"detector_shape": "cylindrical"``, docs/scene-format.md) against
constructions by hand: pixel centres placed on the cylinder in closed form (fan angle
``(i - (W-1)/2) du / radius``, rows as on a flat detector), rays from the source through them,
and rendered line integrals against float64 chords along those rays.
"""

from __future__ import annotations

import io

import numpy as np
import pytest

from analytic import circular_geometry, scene_dict, sphere_chord
from xray_projector.compute import SceneError, load_scene, render
from xray_projector.compute.geometry import column_matrices, view_cosine_weights
from xray_projector.compute.loading import read_geometry
from xray_projector.compute.shapes.primitives import uv_sphere

SID, SDD = 500.0, 1000.0
DETECTOR = (48, 20)
PIXEL = (12.0, 3.0)  # a wide fan (+-16 degrees), so curved and flat rays part by many pixels at the edges


def cylindrical(views=1, **extra) -> dict:
    return circular_geometry(DETECTOR, PIXEL, SID, SDD, views, detector_shape="cylindrical", **extra)


def pixel_centres(angle_deg: float, radius: float = SDD, z: float = 0.0, shift=(0.0, 0.0)):
    """Source (3,) and pixel centres (H, W, 3) on the cylinder, built from the definition: the
    cylinder's axis ``radius`` in front of the detector centre along the rotation axis; ``shift``
    moves every point by that fraction of a pixel along the columns and rows."""
    a = np.radians(angle_deg)
    source = np.array([SID * np.sin(a), -SID * np.cos(a), z])
    e_u, e_v, e_w = np.array([np.cos(a), np.sin(a), 0.0]), np.array([0.0, 0.0, -1.0]), np.array([-np.sin(a), np.cos(a), 0.0])
    width, height = DETECTOR
    j, i = np.mgrid[0:height, 0:width] + np.array(shift)[::-1, None, None]
    gamma = (i - (width - 1) / 2) * PIXEL[0] / radius
    axis = source + (SDD - radius) * e_w
    centres = (axis + (radius * np.sin(gamma))[..., None] * e_u + (radius * np.cos(gamma))[..., None] * e_w
               + ((j - (height - 1) / 2) * PIXEL[1])[..., None] * e_v)
    return source, centres


def rays(source, centres):
    directions = centres - source
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    return np.broadcast_to(source, directions.shape), directions


@pytest.mark.parametrize("radius", [None, 1400.0])
def test_every_column_view_puts_its_pixel_centres_where_the_cylinder_has_them(radius):
    extra = {} if radius is None else {"detector_radius": radius}
    geometry = read_geometry(cylindrical(views=3, start_angle=20.0, **extra), "t")
    assert geometry.cylindrical and geometry.detector_radius == (radius or SDD)
    for k, angle in enumerate([20.0, 140.0, 260.0]):
        source, centres = pixel_centres(angle, radius or SDD)
        columns = column_matrices(geometry.matrices[k], DETECTOR[0], PIXEL, geometry.detector_radius)
        for i, matrix in enumerate(columns):
            h = np.c_[centres[:, i], np.ones(DETECTOR[1])] @ matrix.T
            assert np.all(h[:, 2] > 0)
            np.testing.assert_allclose(h[:, 0] / h[:, 2], 0.0, atol=1e-9)  # the column's own pixel centres
            np.testing.assert_allclose(h[:, 1] / h[:, 2], np.arange(DETECTOR[1]), atol=1e-9)
            np.testing.assert_allclose(np.linalg.solve(matrix[:, :3], -matrix[:, 3]), source, atol=1e-9)


BALL_CENTRE, BALL_RADIUS = np.array([60.0, 25.0, -6.0]), 55.0


def sphere_bounds(source, centres, subdivisions=(48, 96)):
    """Chords of the tessellation's inscribed ball and of the sphere along the exact rays."""
    vertices, triangles = uv_sphere(tuple(BALL_CENTRE), BALL_RADIUS, *subdivisions)
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    normals = np.cross(b - a, c - a)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    inner = float(np.min(np.abs(np.einsum("ij,ij->i", a - BALL_CENTRE, normals))))
    origins, directions = rays(source, centres)
    return sphere_chord(origins, directions, BALL_CENTRE, inner), sphere_chord(origins, directions, BALL_CENTRE,
                                                                                BALL_RADIUS)


def sphere_scene(geometry: dict) -> dict:
    vertices, triangles = uv_sphere(tuple(BALL_CENTRE), BALL_RADIUS, 48, 96)
    return scene_dict([("ball", "water", 0, vertices, triangles)], {"water": 1.0}, geometry)


@pytest.mark.parametrize("radius", [None, 1400.0])
def test_a_sphere_on_a_cylindrical_detector_has_its_chords_along_the_exact_rays(radius):
    extra = {} if radius is None else {"detector_radius": radius}
    scene = load_scene(sphere_scene(cylindrical(views=2, start_angle=-35.0, **extra)))
    out = render(scene, outputs=("line_integral",))["line_integral"]
    for k, angle in enumerate([-35.0, 145.0]):
        source, centres = pixel_centres(angle, radius or SDD)
        low, high = sphere_bounds(source, centres)
        assert np.count_nonzero(low > 20.0) > 100  # well in view, reaching the detector's outer columns
        assert np.all(out[k] <= high + 1e-3) and np.all(out[k] >= low - 1e-3)
        # the flat detector's rays through the same columns miss these bounds: the test tells the shapes apart
        flat = scene.geometry.matrices[k]
        flat_low, flat_high = sphere_bounds(source, flat_pixel_centres(flat))
        assert np.abs(flat_high - high).max() > 10.0


def flat_pixel_centres(matrix):
    """Points along the flat detector's pixel rays (any point on a ray will do for its direction)."""
    inverse = np.linalg.inv(matrix[:, :3])
    j, i = np.mgrid[0:DETECTOR[1], 0:DETECTOR[0]]
    source = np.linalg.solve(matrix[:, :3], -matrix[:, 3])
    return source + np.stack([i, j, np.ones_like(i)], axis=-1).astype(float) @ inverse.T


def convex_chord(origins, directions, planes):
    """Length of each ray inside a convex polyhedron given as planes ``n . x <= d`` (float64)."""
    normals, offsets = planes[:, :3], planes[:, 3]
    along = directions @ normals.T  # (..., faces)
    start = offsets - origins @ normals.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = start / along
    enter = np.max(np.where(along < 0, t, -np.inf), axis=-1)
    leave = np.min(np.where(along > 0, t, np.inf), axis=-1)
    return np.clip(leave - np.maximum(enter, 0.0), 0.0, None)


def box_on_a_column(column: int, angle_deg: float):
    """A box turned so its vertical edge nearest the source lies in the plane of ``column``'s rays,
    the two faces meeting there both facing the source: those pixels' rays enter through the edge."""
    source, centres = pixel_centres(angle_deg)
    towards = centres[0, column] - source
    towards[2] = 0.0
    towards /= np.linalg.norm(towards)
    edge = source + (SID - 30.0) * towards
    across = np.array([-towards[1], towards[0], 0.0])
    axes = [(towards + across) / np.sqrt(2), (towards - across) / np.sqrt(2)]  # the faces' inward directions
    half = 30.0
    centre = edge + half * (axes[0] + axes[1])
    corners = np.array([centre + sx * half * axes[0] + sy * half * axes[1] + [0.0, 0.0, sz * 20.0]
                        for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)])
    triangles = np.array([[0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4],
                          [2, 6, 7], [2, 7, 3], [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5]])
    planes = []
    for axis in axes:
        planes += [np.r_[axis, axis @ centre + half], np.r_[-axis, -axis @ centre + half]]
    planes += [np.r_[0.0, 0.0, 1.0, centre[2] + 20.0], np.r_[0.0, 0.0, -1.0, -centre[2] + 20.0]]
    return corners, triangles, np.array(planes), (source, centres)


def coarse_ball():
    """A coarse convex ball (few, large triangles whose edges cross many pixel rays) and the
    planes of its faces, ``n . x <= d``, for ``convex_chord``."""
    vertices, triangles = uv_sphere(tuple(BALL_CENTRE), BALL_RADIUS, 5, 7)
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    normals = np.cross(b - a, c - a)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return vertices, triangles, np.c_[normals, np.einsum("ij,ij->i", normals, a)]


def orient_outward(vertices, triangles):
    centre = vertices.mean(axis=0)
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), a - centre) < 0
    triangles = triangles.copy()
    triangles[flip] = triangles[flip][:, ::-1]
    return triangles


def test_pixels_on_a_shared_edge_of_a_closed_mesh_count_once_and_every_pixel_matches_its_chord():
    column = 31
    vertices, triangles, planes, (source, centres) = box_on_a_column(column, 0.0)
    triangles = orient_outward(vertices, triangles)
    scene = load_scene(scene_dict([("box", "water", 0, vertices, triangles)], {"water": 1.0}, cylindrical()))
    paths = render(scene, outputs=("path_length",))["path_length.water"][0]
    truth = convex_chord(*rays(source, centres), planes)
    on_edge = truth[:, column]
    assert np.count_nonzero(on_edge > 20.0) >= 8  # the column's rays cross the box through the shared edge
    np.testing.assert_allclose(paths, truth, atol=2e-3)


def test_a_coarse_closed_mesh_matches_its_exact_chords_on_every_pixel_of_a_curved_view():
    vertices, triangles, planes = coarse_ball()
    scene = load_scene(scene_dict([("ball", "water", 0, vertices, triangles)], {"water": 1.0},
                                  cylindrical(views=3, start_angle=10.0)))
    paths = render(scene, outputs=("path_length",))["path_length.water"]
    for k, angle in enumerate([10.0, 130.0, 250.0]):
        truth = convex_chord(*rays(*pixel_centres(angle)), planes)
        assert np.count_nonzero(truth > 0) > 150
        np.testing.assert_allclose(paths[k], truth, atol=2e-3)


def test_sub_pixel_rays_of_a_cylindrical_pixel_sample_its_arc():
    vertices, triangles, planes = coarse_ball()
    data = scene_dict([("ball", "water", 0, vertices, triangles)], {"water": 0.05}, cylindrical(start_angle=25.0))
    data["rays_per_pixel"] = 2
    line = render(load_scene(data), outputs=("line_integral",))["line_integral"][0]
    offsets = [-0.25, 0.25]  # the 2 x 2 sub-pixel centres, in pixels
    transmission = np.mean([np.exp(-0.05 * convex_chord(*rays(*pixel_centres(25.0, shift=(du, dv))), planes))
                            for du in offsets for dv in offsets], axis=0)
    np.testing.assert_allclose(line, -np.log(transmission), atol=2e-4)
    edge = np.abs(line - 0.05 * convex_chord(*rays(*pixel_centres(25.0)), planes))
    assert edge.max() > 0.05  # pixels on the ball's outline: the sub-pixel rays do differ from the centre's


def test_geometry_json_records_the_detector_shape_and_radius():
    from xray_projector.compute.io.output import geometry_document

    document = geometry_document(read_geometry(cylindrical(detector_radius=1250.0), "t"))
    assert document["detector_shape"] == "cylindrical" and document["detector_radius"] == 1250.0
    assert "detector_radius" not in geometry_document(read_geometry(circular_geometry(DETECTOR, PIXEL, SID, SDD), "t"))


def test_a_helical_sweep_takes_a_cylindrical_detector_too():
    geometry = circular_geometry(DETECTOR, PIXEL, SID, SDD, 2, detector_shape="cylindrical", start_angle=-35.0,
                                 table_feed=24.0, start_z=-8.0)
    geometry["type"] = "helical"
    out = render(load_scene(sphere_scene(geometry)), outputs=("line_integral",))["line_integral"]
    for k, (angle, z) in enumerate([(-35.0, -8.0), (145.0, 4.0)]):
        low, high = sphere_bounds(*pixel_centres(angle, z=z))
        assert np.count_nonzero(low > 20.0) > 100
        assert np.all(out[k] <= high + 1e-3) and np.all(out[k] >= low - 1e-3)


def test_cosine_weights_of_a_cylindrical_view_are_the_cone_angle_cosines():
    geometry = read_geometry(cylindrical(start_angle=70.0), "t")
    source, centres = pixel_centres(70.0)
    offset = centres - source
    cone = np.hypot(offset[..., 0], offset[..., 1]) / np.linalg.norm(offset, axis=-1)
    np.testing.assert_allclose(view_cosine_weights(geometry, 0), cone, atol=1e-12)


@pytest.mark.parametrize("change, message", [
    ({"detector_shape": "spherical"}, "field 'detector_shape' must be one of 'flat', 'cylindrical', found 'spherical'"),
    ({"detector_radius": 900.0}, "field 'detector_radius' needs \"detector_shape\": \"cylindrical\""),
    ({"detector_shape": "cylindrical", "detector_radius": 300.0}, r"field 'detector_radius' must be at least sdd / 2"),
    ({"detector_shape": "cylindrical", "detector_radius": -1.0}, "field 'detector_radius' must"),
])
def test_bad_detector_shape_fields_are_refused_naming_the_field(change, message):
    with pytest.raises(SceneError, match=message):
        read_geometry(dict(circular_geometry(DETECTOR, PIXEL, SID, SDD), **change), "scene.json: geometry")


def test_a_geometry_of_matrices_has_no_detector_shape_field():
    geometry = {"type": "matrices", "detector": [2, 2], "pixel_size": [1.0, 1.0], "detector_shape": "cylindrical",
                "matrices": [[[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 10.0]]]}
    with pytest.raises(SceneError, match="detector_shape"):
        read_geometry(geometry, "scene.json: geometry")


def test_fdk_of_a_sphere_seen_by_a_cylindrical_detector_gives_back_its_mu_at_its_place():
    from xray_projector.compute.reconstruction.fdk import VolumeGrid, fdk

    # a wide fan (+-14 degrees) and a ball far off the axis: read as a flat detector, the same
    # projections put the ball's mu 1 % high and its centre 0.2 mm off
    centre, radius, mu = np.array([40.0, -12.0, 2.0]), 18.0, 0.02
    vertices, triangles = uv_sphere(tuple(centre), radius, 48, 96)
    geometry = circular_geometry((96, 32), (3.0, 3.0), 300.0, 600.0, 72, detector_shape="cylindrical")
    scene = load_scene(scene_dict([("ball", "water", 0, vertices, triangles)], {"water": mu}, geometry))
    projections = render(scene, outputs=("line_integral",))["line_integral"]
    grid = VolumeGrid((40, 40, 40), (3.0, 3.0, 3.0))
    volume = fdk(projections, scene.geometry, grid, backend="numpy")
    xs, ys, zs = grid.axes()
    distance = np.sqrt((xs[None, None, :] - centre[0]) ** 2 + (ys[None, :, None] - centre[1]) ** 2
                       + (zs[:, None, None] - centre[2]) ** 2)
    near_mid_plane = np.broadcast_to((np.abs(zs) <= 9.0)[:, None, None], volume.shape)
    core = volume[(distance < radius - 6.0) & near_mid_plane]
    assert abs(core.mean() / mu - 1.0) < 0.003, core.mean()
    outside = volume[(distance > radius + 6.0) & near_mid_plane]
    # the views' streaks (about 1.5 % of mu, as with a flat detector) average out
    assert abs(outside.mean()) < 0.002 * mu and np.abs(outside).mean() < 0.025 * mu
    weights = np.where(volume > 0.5 * mu, volume, 0.0)
    found = [(weights * axis).sum() / weights.sum() for axis in (xs[None, None, :], ys[None, :, None])]
    np.testing.assert_allclose(found, centre[:2], atol=0.1)


def test_toolkit_exports_for_flat_detectors_leave_a_cylindrical_sweep_out_naming_why():
    from xray_projector.compute.reconstruction.fdk import astra_cone_vec
    from xray_projector.compute.reconstruction.toolkits import ASTRA_CYL_FILE, RTK_FILE, toolkit_files

    geometry = read_geometry(cylindrical(views=4), "t")
    files, left_out = toolkit_files(geometry)
    assert sorted(files) == [ASTRA_CYL_FILE, RTK_FILE]
    assert b"<RadiusCylindricalDetector>1000.0</RadiusCylindricalDetector>" in files[RTK_FILE]
    assert np.loadtxt(io.BytesIO(files[ASTRA_CYL_FILE])).shape == (4, 13)
    assert left_out and all("detector is cylindrical" in why for why in left_out.values())
    with pytest.raises(SceneError, match="ASTRA cone_vec: .* cylindrical"):
        astra_cone_vec(geometry)


def test_the_float64_reference_traces_a_cylindrical_view_along_the_curved_rays():
    from xray_projector.compute.reference import reference_view

    vertices, triangles, planes = coarse_ball()
    scene = load_scene(scene_dict([("ball", "water", 0, vertices, triangles)], {"water": 1.0},
                                  cylindrical(start_angle=40.0, detector_radius=1300.0)))
    full = convex_chord(*rays(*pixel_centres(40.0, 1300.0)), planes)
    pixels = np.argwhere(full >= 0)[::23][:, ::-1]  # (i, j) of every 23rd pixel, in the ball and beside it
    traced = reference_view(scene, 0, pixels)
    truth = full[pixels[:, 1], pixels[:, 0]]
    assert np.count_nonzero(truth > 10.0) >= 10 and np.count_nonzero(truth == 0) >= 10
    np.testing.assert_allclose(traced["path_length.water"], truth, atol=1e-9)


@pytest.mark.parametrize("radius", [None, 1400.0])
def test_astra_cyl_cone_vec_rows_put_astras_pixels_on_ours(radius):
    from xray_projector.compute.reconstruction.toolkits import astra_cyl_cone_vec_rows

    extra = {} if radius is None else {"detector_radius": radius}
    angles = [15.0, 135.0, 255.0]
    geometry = read_geometry(cylindrical(views=3, start_angle=15.0, principal_point_offset=[1.5, -2.0], **extra), "t")
    width, height = DETECTOR
    for row, angle in zip(astra_cyl_cone_vec_rows(geometry), angles):
        source, d, u, v, r = row[0:3], row[3:6], row[6:9], row[9:12], row[12]
        # ASTRA's pixel (row, column), as its documentation and kernels define it
        radial = -np.cross(u, v) * r / (np.linalg.norm(u) * np.linalg.norm(v))
        axis, tangent = d - radial, u * r / np.linalg.norm(u)
        rows, columns = np.mgrid[0:height, 0:width]
        theta = (columns - (width - 1) / 2) * np.linalg.norm(u) / r
        astra = (axis + np.cos(theta)[..., None] * radial + np.sin(theta)[..., None] * tangent
                 + (rows - (height - 1) / 2)[..., None] * v)
        ours_source, ours = pixel_centres(angle, radius or SDD, shift=(-1.5, 2.0))  # the principal point moved
        np.testing.assert_allclose(source, ours_source, atol=1e-9)
        np.testing.assert_allclose(astra[::-1], ours, atol=1e-9)  # ASTRA's row 0 is our last


def test_dicom_output_refuses_a_cylindrical_render_naming_the_shape(tmp_path):
    import json

    from xray_projector.compute.errors import OutputError
    from xray_projector.compute.io.dicom import render_folder_frames
    from xray_projector.compute.io.output import geometry_document

    document = geometry_document(read_geometry(cylindrical(), "t"), files=["view_0000.exr"])
    (tmp_path / "geometry.json").write_text(json.dumps(document))
    with pytest.raises(OutputError, match="DICOM output is for flat detectors; this render's detector is cylindrical"):
        render_folder_frames(tmp_path, "line_integral")


def column_plane_point(source, centres, column: int, height: float, reach: float):
    """A point in the plane of ``column``'s rays: along the ray towards the column's line at row
    ``height`` (a whole row puts it on a pixel's ray), ``reach`` of the way to the detector."""
    rows = centres.shape[0]
    low, high = centres[0, column], centres[rows - 1, column]
    return source + reach * (low + (high - low) * height / (rows - 1) - source)


def random_polytope(rng, source, centres):
    """A random closed convex mesh in view (the hull of points on an ellipsoid), some of its
    corners moved into column planes (two a plane, so edges, but no face, lie in one) and onto
    pixel rays: its triangles meet on the columns' boundaries in every way. Returns vertices,
    outward triangles and its faces' planes ``n . x <= d``."""
    from scipy.spatial import ConvexHull

    width, height = centres.shape[1], centres.shape[0]
    centre = source + 0.5 * (centres[height // 2, width // 2 + rng.integers(-6, 7)] - source)
    directions = rng.normal(size=(40, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = centre + directions * rng.uniform([25.0, 25.0, 10.0], [45.0, 45.0, 20.0])
    columns = rng.choice(width, size=4, replace=False)
    snapped = [column_plane_point(source, centres, c, float(rng.integers(2, height - 2)) + shift, reach)
               for c in columns for shift, reach in ((0.0, rng.uniform(0.46, 0.5)), (rng.uniform(-3, 3), 0.54))]
    hull = ConvexHull(np.concatenate([points, snapped]))
    vertices = hull.points
    triangles = orient_outward(vertices, hull.simplices)
    return vertices, triangles, np.c_[hull.equations[:, :3], -hull.equations[:, 3]]


@pytest.mark.parametrize("seed", range(4))
def test_random_closed_meshes_lose_or_double_no_crossing_across_column_boundaries(seed):
    """Watertightness on curved rays: each pixel's ray crosses a closed convex mesh exactly twice
    or not at all (the fragments count them: none lost, none doubled where triangles meet, on a
    column plane or off it), and its path length is the float64 chord along the exact ray."""
    from xray_projector.compute.opencl.projector import Projector

    rng = np.random.default_rng(seed)
    radius = (SDD, 1400.0)[seed % 2]
    angle = float(rng.uniform(0.0, 360.0))
    source, centres = pixel_centres(angle, radius)
    vertices, triangles, planes = random_polytope(rng, source, centres)
    geometry = cylindrical(start_angle=angle, detector_radius=radius)
    scene = load_scene(scene_dict([("hull", "water", 0, vertices, triangles)], {"water": 1.0}, geometry))
    projector = Projector()
    paths = projector.render(scene, outputs=("path_length",))["path_length.water"][0]
    truth = convex_chord(*rays(source, centres), planes)
    crossed = truth > 0.0
    assert np.count_nonzero(truth > 5.0) > 60 and len(np.unique(np.nonzero(crossed)[1])) > 8  # many columns
    np.testing.assert_allclose(paths, truth, atol=2e-3)
    stats = projector.stats.views[0]
    assert stats.unpaired_pixels == 0
    # Two crossings per pixel whose ray meets the hull, none for the others; a ray touching it
    # (through a corner or along an edge moved onto a pixel's ray: chord 0, within 1e-6 mm of
    # the hull) may count a zero-length pair or none.
    touching = convex_chord(*rays(source, centres), planes + [0.0, 0.0, 0.0, 1e-6]) > 0.0
    assert 2 * np.count_nonzero(truth > 1e-3) <= stats.fragments <= 2 * np.count_nonzero(touching)


def test_a_volume_beside_a_mesh_on_a_cylindrical_detector_integrates_along_the_curved_rays(tmp_path):
    """Scenes with voxel volumes take the one-column views (the resolve marches volumes along a
    view's own rays): a volume ramping along x (trilinear, so linear between the outer voxel
    centres and flat beyond them) beside a coarse ball adds, per pixel, a float64 quadrature of
    the ramp along the exact curved ray and mu times the ball's chord."""
    shape, spacing, origin = (20, 20, 10), 2.0, np.array([-80.0, -20.0, -10.0])
    ramp = 0.01 + 0.002 * np.arange(shape[0])
    np.save(tmp_path / "values.npy", np.broadcast_to(ramp[:, None, None], shape).astype(np.float32))
    vertices, triangles, ball_planes = coarse_ball()
    data = scene_dict([("ball", "bone", 0, vertices, triangles)], {"water": 0.02, "bone": 0.05},
                      cylindrical(start_angle=15.0))
    data["objects"].append({"name": "ct", "type": "volume", "material": "water", "values": "values.npy",
                            "unit": "mu", "origin": origin.tolist(), "spacing": [spacing] * 3})
    line = render(load_scene(data, base_dir=tmp_path), outputs=("line_integral",))["line_integral"][0]
    low, high = origin - spacing / 2, origin + (np.array(shape) - 0.5) * spacing
    origins, directions = rays(*pixel_centres(15.0))
    with np.errstate(divide="ignore"):
        ends = np.stack([(low - origins) / directions, (high - origins) / directions])
    enter, leave = ends.min(axis=0).max(axis=-1), ends.max(axis=0).min(axis=-1)
    steps = (np.arange(4000) + 0.5) / 4000  # midpoint rule over each ray's stretch inside the box
    length = np.clip(leave - enter, 0.0, None)
    x = origins[..., 0, None] + (enter[..., None] + steps * length[..., None]) * directions[..., 0, None]
    index = np.clip((x - origin[0]) / spacing, 0.0, shape[0] - 1)
    volume = np.interp(index, np.arange(shape[0]), ramp).mean(axis=-1) * length
    ball = convex_chord(origins, directions, ball_planes)
    assert np.count_nonzero(length > 10.0) > 40 and np.count_nonzero(ball > 10.0) > 100
    np.testing.assert_allclose(line, volume + 0.05 * ball, atol=2e-4)


def test_a_curved_view_too_large_for_the_append_buffer_is_drawn_in_row_bands_with_the_same_chords():
    """Row bands (the append buffer's overflow path) give each band's columns their own rays and
    rows: the coarse ball drawn in several bands still matches its exact chords on every pixel."""
    from xray_projector.compute.opencl.projector import Projector

    vertices, triangles, planes = coarse_ball()
    scene = load_scene(scene_dict([("ball", "water", 0, vertices, triangles)], {"water": 1.0},
                                  cylindrical(start_angle=40.0)))
    projector = Projector(max_fragments=400, min_fragments=100)
    paths = projector.render(scene, outputs=("path_length",))["path_length.water"][0]
    assert projector.stats.views[0].tiles > 2
    np.testing.assert_allclose(paths, convex_chord(*rays(*pixel_centres(40.0)), planes), atol=2e-3)


def test_a_slab_spanning_over_90_degrees_of_fan_is_refused_naming_it():
    """A slab just in front of the source, from -45 to +89 degrees about the cylinder's axis: in
    front of the view's flat source plane, yet behind the planes of the columns on the other side
    (its corners' angle to them exceeds 90 degrees), so no column's flat view can draw it."""
    low, high = np.array([-10.0, -495.0, -5.0]), np.array([400.0, -490.0, 5.0])
    corners = np.array([[x, y, z] for z in (low[2], high[2]) for y in (low[1], high[1]) for x in (low[0], high[0])])
    triangles = orient_outward(corners, np.array([[0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4],
                                                  [2, 6, 7], [2, 7, 3], [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5]]))
    scene = load_scene(scene_dict([("slab", "water", 0, corners, triangles)], {"water": 1.0}, cylindrical()))
    with pytest.raises(SceneError, match=r"view 0: object\(s\) 'slab' reach behind the source \(they cross a column"):
        render(scene)
