"""Numerical stress tests: every case prints its error against float64 and bounds it."""

import copy
import dataclasses
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from analytic import box_chord, circular_geometry, matrices_geometry, pixel_rays, scene_dict
from xray_projector.compute import SceneError, load_scene
from xray_projector.compute.geometry import circular_matrices, source_position
from xray_projector.compute.loading import read_geometry
from xray_projector.compute.shapes.primitives import box, icosphere, rotation_about, uv_sphere
from xray_projector.compute.opencl.projector import Projector
from xray_projector.compute.reference import reference_view

TOL_MM = 1e-3


def compare(scene, projector=None, views=(0,), tol=TOL_MM, label=""):
    """Render ``views`` and bound the per-material path-length error against float64."""
    projector = projector or Projector()
    out = projector.render(scene, views=list(views), outputs=("line_integral", "path_length"))
    assert projector.stats.unpaired_pixels == 0
    worst = 0.0
    for k, view in enumerate(views):
        ref = reference_view(scene, view)
        assert ref["unpaired"] == 0
        for name in scene.material_names():
            worst = max(worst, float(np.max(np.abs(out[f"path_length.{name}"][k] - ref[f"path_length.{name}"]))))
    print(f"{label}: max path-length error {worst:.3g} mm")
    assert worst <= tol
    return out


def shifted_matrices(offset, **circular):
    """Circular matrices looking at ``offset`` instead of the origin."""
    m = circular_matrices(
        circular["sid"], circular["sdd"], circular["detector"], circular["pixel_size"], circular["angles"]
    )
    shift = np.eye(4)
    shift[:3, 3] = -np.asarray(offset, dtype=np.float64)
    return m @ shift


def test_objects_far_from_the_origin():
    offset = np.array([1e4, -1e4, 1e4])
    ball = uv_sphere(offset + [5.0, 0.0, 3.0], 30.0, 24, 48)
    block = box(offset + [-20.0, -10.0, -25.0], offset + [10.0, 15.0, 5.0])
    m = shifted_matrices(offset, sid=800.0, sdd=1200.0, detector=(64, 48), pixel_size=(3.0, 3.0), angles=[0.0, 70.0])
    scene = load_scene(scene_dict([("ball", "a", 1, *ball), ("block", "b", 0, *block)], {"a": 0.02, "b": 0.05},
                                  matrices_geometry(m, (64, 48), (3.0, 3.0))))
    compare(scene, views=(0, 1), label="objects 1e4 mm from the origin")


def test_source_far_away():
    ball = uv_sphere((5.0, 0.0, 3.0), 30.0, 24, 48)
    geometry = circular_geometry(detector=(64, 48), pixel_size=(0.5, 0.5), sid=1e4, sdd=1.5e4, views=2, start_angle=33.0)
    scene = load_scene(scene_dict([("ball", "water", 0, *ball)], {"water": 0.02}, geometry))
    compare(scene, views=(0, 1), label="source 1e4 mm away")


def test_sub_pixel_triangles():
    """Tetrahedra a thousandth of a pixel across, each around one pixel's ray."""
    p = np.array([[100.0, 0.0, 16.0, 0.0], [0.0, 100.0, 16.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    size = 1e-3 * 100.0 / 100.0  # 1e-3 pixel at z = 100 mm with f = 100 px
    objects = []
    rng = np.random.default_rng(3)
    for j in range(4, 28, 3):
        for i in range(4, 28, 3):
            center = np.array([(i - 16) / 100.0 * 100.0, (j - 16) / 100.0 * 100.0, 100.0])
            vertices = center + size * np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) / 2
            vertices += rng.normal(scale=0.05 * size, size=vertices.shape)
            objects.append((f"speck_{i}_{j}", "water", 0, vertices, [[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]]))
    scene = load_scene(scene_dict(objects, {"water": 1.0}, matrices_geometry([p], (32, 32))))
    out = compare(scene, tol=1e-6, label="1e-3 pixel tetrahedra")
    assert np.count_nonzero(out["line_integral"][0]) == len(objects)  # every speck seen by its own ray


def test_triangles_covering_the_whole_detector():
    slab = box((-3000.0, 100.0, -3000.0), (3000.0, 110.0, 3000.0))
    geometry = circular_geometry(detector=(48, 40), pixel_size=(8.0, 8.0))
    scene = load_scene(scene_dict([("slab", "water", 0, *slab)], {"water": 1.0}, geometry))
    projector = Projector()
    out = projector.render(scene)["line_integral"][0]
    o, d = pixel_rays(scene.geometry.matrices[0], 48, 40)
    expected = box_chord(o, d, np.array([-3000.0, 100.0, -3000.0]), np.array([3000.0, 110.0, 3000.0]))
    error = float(np.max(np.abs(out - expected)))
    print(f"whole-detector triangles: max error {error:.3g} mm")
    assert error <= TOL_MM and expected.min() >= 10.0


def test_shared_faces_with_priorities():
    left = box((-20.0, -10.0, -10.0), (0.0, 10.0, 10.0))
    right = box((0.0, -10.0, -10.0), (20.0, 10.0, 10.0))
    overlay = box((-5.0, -10.0, -10.0), (5.0, 10.0, 10.0))  # coincident faces with both
    geometry = circular_geometry(detector=(48, 40), pixel_size=(2.0, 2.0), views=2, start_angle=45.0)
    scene = load_scene(
        scene_dict([("left", "a", 0, *left), ("right", "b", 0, *right), ("overlay", "c", 1, *overlay)],
                   {"a": 0.01, "b": 0.02, "c": 0.04}, geometry)
    )
    compare(scene, views=(0, 1), label="coincident faces")


def test_a_thousand_nested_spheres():
    """Pixels through the centre cross 2,000 surfaces; inner spheres win."""
    objects = []
    vertices, triangles = icosphere((0.0, 0.0, 0.0), 1.0, 1)
    for k in range(1000):
        radius = 60.0 - 0.055 * k
        objects.append((f"shell_{k}", f"m{k % 7}", k, vertices * radius, triangles))
    materials = {f"m{k}": 0.001 * (k + 1) for k in range(7)}
    geometry = circular_geometry(detector=(12, 10), pixel_size=(12.0, 12.0))
    scene = load_scene(scene_dict(objects, materials, geometry))
    projector = Projector()
    compare(scene, projector=projector, tol=5 * TOL_MM, label="1000 nested spheres")
    assert projector.stats.views[0].scratch_words > 2 * 2000  # the long lists took the scratch path


def test_4096_detector_tiles_within_a_memory_budget():
    ball = uv_sphere((0.0, 0.0, 0.0), 60.0, 32, 64)
    geometry = circular_geometry(detector=(4096, 4096), pixel_size=(0.05, 0.05))
    scene = load_scene(scene_dict([("ball", "water", 0, *ball)], {"water": 0.02}, geometry))
    whole = Projector(strategy="global")
    a = whole.render(scene)["line_integral"][0]
    tiled = Projector(strategy="global", max_fragments=2_000_000)
    b = tiled.render(scene)["line_integral"][0]
    assert tiled.stats.views[0].tiles > 1
    assert tiled.device_bytes < whole.device_bytes
    np.testing.assert_array_equal(a, b)
    px = np.random.default_rng(0).integers(0, 4096, size=(4000, 2))
    ref = reference_view(scene, 0, px)["line_integral"]
    error = float(np.max(np.abs(b[px[:, 1], px[:, 0]] - ref))) / 0.02
    print(f"4096x4096 tiled: max path-length error {error:.3g} mm on 4000 pixels, "
          f"{tiled.device_bytes / 2**20:.0f} MiB on the device")
    assert error <= TOL_MM


def test_object_almost_touching_the_source():
    geometry = circular_geometry(detector=(48, 40), pixel_size=(6.0, 6.0))
    # the source is at (0, -800, 0); the sphere's surface passes 1e-3 mm in front of it
    ball = uv_sphere((0.0, -800.0 + 50.001, 0.0), 50.0, 48, 96)
    scene = load_scene(scene_dict([("ball", "water", 0, *ball)], {"water": 0.02}, geometry))
    compare(scene, label="object 1e-3 mm from the source")


def test_object_behind_the_source_plane_is_reported():
    geometry = circular_geometry(detector=(32, 24), pixel_size=(6.0, 6.0))
    ball = uv_sphere((0.0, -800.0, 0.0), 50.0, 12, 24)  # around the source
    with pytest.raises(SceneError, match="view 0: object 'ball' reaches behind the source"):
        load_scene(scene_dict([("ball", "water", 0, *ball)], {"water": 0.02}, geometry))
    # a scene given another geometry after loading still meets the projector's own check
    opposite = dict(geometry, start_angle=180.0)
    scene = load_scene(scene_dict([("ball", "water", 0, *ball)], {"water": 0.02}, opposite))
    scene.geometry = read_geometry(geometry, "moved")
    with pytest.raises(SceneError, match="'ball'.*behind the source"):
        Projector().render(scene)


# --------------------------------------------------------------------------- face planes through the source
# A ray lying in the plane of a face that contains the source (the detector row
# in the orbit plane, for a box resting on z = 0) must get the path length of
# a ray nudged to one side of that plane, the same for every face along it.


def nudged_rays(matrix, pixels, step):
    """Source and unit directions of the rays through ``pixels`` + ``step`` (detector pixels)."""
    points = np.column_stack([np.asarray(pixels, dtype=np.float64) + step, np.ones(len(pixels))])
    d = points @ np.linalg.inv(matrix[:, :3]).T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(source_position(matrix), d.shape), d


def nudged_matrices(matrices, step):
    """Matrices whose pixel (i, j) looks along the ray of (i, j) + ``step``."""
    shift = np.array([[1.0, 0.0, -step[0]], [0.0, 1.0, -step[1]], [0.0, 0.0, 1.0]])
    return np.array([shift @ m for m in matrices])


def assert_one_side_of_the_plane(scene, pixels, limits, label):
    """Per view: every pixel's path length equals one of ``limits[view]`` (two arrays, the
    rays nudged to either side), and the float64 reference gives the same."""
    projector = Projector()
    out = projector.render(scene, outputs=("path_length",))["path_length.water"]
    assert projector.stats.unpaired_pixels == 0
    worst = 0.0
    for view, (below, above) in enumerate(limits):
        got = out[view][pixels[:, 1], pixels[:, 0]]
        off = np.minimum(np.abs(got - below), np.abs(got - above))
        ref = reference_view(scene, view, pixels)
        assert ref["unpaired"] == 0
        worst = max(worst, float(off.max()), float(np.abs(got - ref["path_length.water"]).max()))
        assert np.abs(below - above).max() > 10.0, "the case should have rays on both sides of the plane"
    print(f"{label}: max distance from a one-sided limit or the reference {worst:.3g} mm")
    assert worst <= TOL_MM


def box_limits(matrices, pixels, lo, hi, step, rotation=np.eye(3)):
    """Closed-form chords of a box ``rotation @ [lo, hi]`` along the rays nudged by -step and +step."""
    limits = []
    for m in matrices:
        pair = []
        for sign in (-1.0, 1.0):
            o, d = nudged_rays(m, pixels, sign * np.asarray(step))
            pair.append(box_chord(o @ rotation, d @ rotation, lo, hi))
        limits.append(pair)
    return limits


@pytest.mark.parametrize("detector, offset", [((64, 49), 0.0), ((64, 48), 0.5)], ids=["odd rows", "even rows"])
def test_box_resting_on_the_orbit_plane(detector, offset):
    """Circular geometry: the bottom face lies in the orbit plane z = 0, with the source and
    one detector row (the middle one of an odd detector, or with the principal point moved)."""
    lo, hi = np.array([-30.0, -25.0, 0.0]), np.array([40.0, 35.0, 20.0])
    geometry = circular_geometry(detector=detector, pixel_size=(2.0, 2.0), views=12, start_angle=7.0,
                                 principal_point_offset=[0.0, offset])
    scene = load_scene(scene_dict([("slab", "water", 0, *box(lo, hi))], {"water": 1.0}, geometry))
    row = (detector[1] - 1) // 2 + int(offset > 0)
    pixels = np.array([(i, row) for i in range(detector[0])])
    limits = box_limits(scene.geometry.matrices, pixels, lo, hi, (0.0, 1e-6))
    assert_one_side_of_the_plane(scene, pixels, limits, f"box on the orbit plane, {detector}")


def test_box_face_through_the_source_seen_along_a_column():
    """Views at 0 and 180 degrees: the face x = 0 holds the source and the middle column's rays."""
    lo, hi = np.array([0.0, -20.0, -15.0]), np.array([40.0, 20.0, 25.0])
    geometry = circular_geometry(detector=(65, 40), pixel_size=(2.0, 2.0), views=2)
    scene = load_scene(scene_dict([("block", "water", 0, *box(lo, hi))], {"water": 1.0}, geometry))
    pixels = np.array([(32, j) for j in range(40)])
    limits = box_limits(scene.geometry.matrices, pixels, lo, hi, (1e-6, 0.0))
    assert_one_side_of_the_plane(scene, pixels, limits, "box face x = 0 through the source")


def test_tilted_face_through_the_source_seen_along_a_diagonal():
    """Matrices: P = K [I | 0] maps the plane x = y, which a box turned 45 degrees about z has a
    face in (up to rounding of its corners), onto the detector diagonal i = j."""
    matrix = np.array([[100.0, 0.0, 16.0, 0.0], [0.0, 100.0, 16.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    rotation = rotation_about((0.0, 0.0, 1.0), 45.0)
    lo, hi = np.array([0.0, -10.0, 80.0]), np.array([30.0, 0.0, 120.0])
    vertices, triangles = box(lo, hi)
    scene = load_scene(scene_dict([("turned", "water", 0, vertices @ rotation.T, triangles)], {"water": 1.0},
                                  matrices_geometry([matrix], (33, 33))))
    pixels = np.array([(k, k) for k in range(33)])
    limits = box_limits([matrix], pixels, lo, hi, (1e-6, 0.0), rotation)
    assert_one_side_of_the_plane(scene, pixels, limits, "turned box, face plane through the source")


def hexagonal_prism(radius, z0, z1):
    """A closed outward prism over a regular hexagon about the z axis, its end caps fans of six."""
    angles = np.radians(np.arange(6) * 60.0 + 15.0)
    ring = np.column_stack([radius * np.cos(angles), radius * np.sin(angles)])
    vertices = np.vstack([np.column_stack([ring, np.full(6, z0)]), np.column_stack([ring, np.full(6, z1)]),
                          [[0.0, 0.0, z0], [0.0, 0.0, z1]]])
    triangles = []
    for k in range(6):
        n = (k + 1) % 6
        triangles += [[k, n, 6 + n], [k, 6 + n, 6 + k], [12, n, k], [13, 6 + k, 6 + n]]
    return vertices, np.array(triangles)


def test_prism_resting_on_the_orbit_plane():
    """A fan of six triangles in the orbit plane; the one-sided limits are the reference's rays
    through the detector moved by a millionth of a pixel either way."""
    detector = (64, 49)
    geometry = circular_geometry(detector=detector, pixel_size=(2.0, 2.0), views=12, start_angle=3.0)
    scene = load_scene(scene_dict([("prism", "water", 0, *hexagonal_prism(45.0, 0.0, 30.0))], {"water": 1.0},
                                  geometry))
    pixels = np.array([(i, 24) for i in range(detector[0])])
    sides = []
    for step in (-1e-6, 1e-6):
        moved = copy.copy(scene)
        moved.geometry = dataclasses.replace(scene.geometry, matrices=nudged_matrices(scene.geometry.matrices,
                                                                                      (0.0, step)))
        sides.append([reference_view(moved, view, pixels)["path_length.water"] for view in range(12)])
    limits = list(zip(*sides))
    assert_one_side_of_the_plane(scene, pixels, limits, "hexagonal prism on the orbit plane")


VALID = scene_dict(
    [("ball", "water", 0, *icosphere((0, 0, 0), 10.0, 0))],
    {"water": 0.02},
    circular_geometry(detector=(8, 6), pixel_size=(4.0, 4.0), views=2),
)

junk = st.recursive(
    st.none() | st.booleans() | st.integers(-5, 5) | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=4),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=8,
)


def paths(tree, prefix=()):
    yield prefix
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from paths(value, prefix + (key,))
    elif isinstance(tree, list):
        for k, value in enumerate(tree[:3]):
            yield from paths(value, prefix + (k,))


ALL_PATHS = [p for p in paths(VALID) if p]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edits=st.lists(st.tuples(st.sampled_from(ALL_PATHS), st.booleans(), junk), min_size=1, max_size=3))
def test_fuzzed_scenes_give_a_clear_error_or_a_valid_scene(edits):
    scene = copy.deepcopy(VALID)
    for path, delete, value in edits:
        parent = scene
        try:
            for key in path[:-1]:
                parent = parent[key]
            if delete:
                del parent[path[-1]]
            else:
                parent[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue
    try:
        json.dumps(scene)
    except (TypeError, ValueError):
        return
    try:
        loaded = load_scene(scene)
    except SceneError as exc:
        assert str(exc)  # a message, never a crash
    else:
        assert loaded.objects and loaded.geometry.views >= 1
