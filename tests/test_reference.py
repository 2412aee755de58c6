"""The float64 reference ray caster against closed-form chords.

Tessellation error is bounded rigorously rather than with a fudge factor:
an inscribed mesh lies between two analytic solids (e.g. the balls of radius
``r_in`` = smallest face-plane distance and ``R``), so its chord along every
ray lies between their chords. The tests assert that bracket (plus 1e-9 mm
for rounding) on every pixel, and that ``unpaired`` is 0.
"""

from __future__ import annotations

import numpy as np
import pytest

import analytic as an
from xray_projector.compute import load_scene
from xray_projector.compute.shapes import primitives as pr
from xray_projector.compute import reference as ref
from xray_projector.compute.geometry import circular_matrices
from xray_projector.compute.scene.model import Material, MeshObject, Scene
from xray_projector.compute.shapes.mesh import orient_closed_mesh, signed_volume

EPS = 1e-9  # mm: rounding allowance on a bracket


def _scene(objects, materials, geometry):
    return load_scene(an.scene_dict(objects, materials, geometry))


def _single(vertices, triangles, geometry, material="water", mu=0.02):
    return _scene([("object", material, 0, vertices, triangles)], {material: mu}, geometry)


def _rays(scene, view=0):
    g = scene.geometry
    return an.pixel_rays(g.matrices[view], g.width, g.height)


def _inner_radius(vertices, triangles, center):
    """Smallest distance from ``center`` to a face plane: the mesh contains that ball."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return float(np.einsum("ij,ij->i", a - np.asarray(center), n).min())


def _assert_bracket(value, low, high, eps=EPS):
    assert np.all(value >= low - eps), f"below the bracket by {np.max(low - value):.3g}"
    assert np.all(value <= high + eps), f"above the bracket by {np.max(value - high):.3g}"


def _interval_minus(a0, a1, b0, b1):
    """Length of [a0, a1] minus [b0, b1] (NaN endpoints: empty), clipped to t >= 0."""
    a_len = an.clip_interval(a0, a1)
    lo = np.maximum(np.maximum(a0, b0), 0.0)
    hi = np.minimum(a1, b1)
    overlap = np.where(np.isfinite(hi - lo), np.maximum(hi - lo, 0.0), 0.0)
    return a_len - overlap


GEOMETRY = an.circular_geometry(detector=(64, 48), pixel_size=(2.0, 2.0), start_angle=30.0)


def _mirrored_geometry():
    """det(M) < 0: the circular view with its u axis mirrored."""
    p = circular_matrices(800.0, 1200.0, (64, 48), (2.0, 2.0), [30.0])[0]
    flip = np.array([[-1.0, 0.0, 63.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return an.matrices_geometry([flip @ p], (64, 48), (2.0, 2.0))


# --------------------------------------------------------------------------- primitives


ROTATION = pr.rotation_about((1.0, 2.0, 0.5), 37.0)
PRIMITIVES = {
    "uv_sphere": lambda: pr.uv_sphere((1.0, -2.0, 3.0), 5.0, 12, 24),
    "uv_sphere_minimal": lambda: pr.uv_sphere((0, 0, 0), 1.0, 2, 3),
    "icosphere": lambda: pr.icosphere((1.0, 0.0, 0.0), 2.0, 2),
    "icosahedron": lambda: pr.icosphere((0, 0, 0), 1.0, 0),
    "ellipsoid": lambda: pr.ellipsoid((0, 1, 2), (3.0, 2.0, 1.0), ROTATION, 10, 20),
    "ellipsoid_reflected": lambda: pr.ellipsoid((0, 1, 2), (3.0, 2.0, 1.0), -ROTATION, 10, 20),
    "ellipsoid_ico": lambda: pr.ellipsoid((0, 0, 0), (3.0, 2.0, 1.0), ROTATION, subdivisions=2),
    "torus": lambda: pr.torus((1, 2, 3), 3.0, 1.0, 24, 12),
    "torus_rotated": lambda: pr.torus((1, 2, 3), 3.0, 1.0, 24, 12, ROTATION),
    "box": lambda: pr.box((-1.0, 0.0, 2.0), (3.0, 1.0, 5.0)),
}


@pytest.mark.parametrize("name", sorted(PRIMITIVES))
def test_primitive_is_closed_outward_float64(name):
    vertices, triangles = PRIMITIVES[name]()
    assert vertices.dtype == np.float64 and vertices.ndim == 2 and vertices.shape[1] == 3
    assert triangles.dtype == np.int64 and triangles.ndim == 2 and triangles.shape[1] == 3
    assert triangles.min() == 0 and triangles.max() == len(vertices) - 1  # every vertex used
    oriented = orient_closed_mesh(vertices, triangles, name)  # raises if not closed
    assert np.array_equal(oriented, triangles), "the loader had to flip the mesh"
    assert signed_volume(vertices, triangles) > 0
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    assert area.min() > 1e-6 * area.max(), "zero-area triangle"
    assert len(np.unique(np.sort(triangles, axis=1), axis=0)) == len(triangles), "duplicate triangle"


def test_primitive_vertices_lie_on_the_surface():
    v, _ = pr.uv_sphere((1.0, 2.0, 3.0), 7.0, 9, 13)
    assert np.allclose(np.linalg.norm(v - (1, 2, 3), axis=1), 7.0, rtol=0, atol=1e-12)
    v, _ = pr.icosphere((1.0, 2.0, 3.0), 7.0, 3)
    assert np.allclose(np.linalg.norm(v - (1, 2, 3), axis=1), 7.0, rtol=0, atol=1e-12)
    v, _ = pr.ellipsoid((1.0, 2.0, 3.0), (4.0, 3.0, 2.0), ROTATION, 9, 13)
    local = ((v - (1, 2, 3)) @ ROTATION) / (4.0, 3.0, 2.0)
    assert np.allclose(np.linalg.norm(local, axis=1), 1.0, rtol=0, atol=1e-12)
    v, _ = pr.torus((1.0, 2.0, 3.0), 5.0, 2.0, 17, 11, ROTATION)
    assert np.allclose(an.torus_tube_distance(v, (1, 2, 3), 5.0, ROTATION), 2.0, rtol=0, atol=1e-12)
    assert np.allclose(ROTATION @ ROTATION.T, np.eye(3)) and np.isclose(np.linalg.det(ROTATION), 1.0)


def _convergence(volumes, exact):
    errors = np.abs(np.asarray(volumes) - exact) / exact
    ratios = errors[:-1] / errors[1:]
    return errors, ratios


def test_primitive_volumes_converge_to_analytic():
    # inscribed meshes: volume error O(h^2), so halving h divides it by about 4
    sphere = 4.0 / 3.0 * np.pi * 5.0**3
    errors, ratios = _convergence(
        [signed_volume(*pr.uv_sphere((1, 2, 3), 5.0, n, 2 * n)) for n in (8, 16, 32, 64)], sphere
    )
    assert np.all(ratios > 3.8) and np.all(ratios < 4.2) and errors[-1] < 3e-3, (errors, ratios)
    errors, ratios = _convergence([signed_volume(*pr.icosphere((0, 0, 0), 5.0, s)) for s in (1, 2, 3, 4)], sphere)
    assert np.all(ratios > 3.5) and np.all(ratios < 4.5) and errors[-1] < 3e-3, (errors, ratios)

    radii = (3.0, 2.0, 1.0)
    ellipsoid = 4.0 / 3.0 * np.pi * np.prod(radii)
    errors, ratios = _convergence(
        [signed_volume(*pr.ellipsoid((0, 0, 0), radii, ROTATION, n, 2 * n)) for n in (8, 16, 32, 64)], ellipsoid
    )
    assert np.all(ratios > 3.8) and np.all(ratios < 4.2) and errors[-1] < 3e-3, (errors, ratios)
    # -ROTATION is a reflection: same solid, still outward
    assert np.isclose(signed_volume(*pr.ellipsoid((0, 0, 0), radii, -ROTATION, 64, 128)),
                      signed_volume(*pr.ellipsoid((0, 0, 0), radii, ROTATION, 64, 128)), rtol=1e-12)

    torus = 2.0 * np.pi**2 * 3.0 * 1.0**2
    errors, ratios = _convergence(
        [signed_volume(*pr.torus((0, 0, 0), 3.0, 1.0, 2 * n, n, ROTATION)) for n in (8, 16, 32, 64)], torus
    )
    assert np.all(ratios > 3.8) and np.all(ratios < 4.2) and errors[-1] < 3e-3, (errors, ratios)

    assert signed_volume(*pr.box((-1.0, 0.0, 2.0), (3.0, 1.0, 5.0))) == pytest.approx(12.0, rel=1e-14)


def test_primitive_arguments_are_checked():
    with pytest.raises(ValueError):
        pr.uv_sphere((0, 0, 0), 1.0, 1, 8)
    with pytest.raises(ValueError):
        pr.uv_sphere((0, 0, 0), -1.0)
    with pytest.raises(ValueError):
        pr.torus((0, 0, 0), 1.0, 2.0)
    with pytest.raises(ValueError):
        pr.box((0, 0, 0), (1, 0, 1))
    with pytest.raises(ValueError):
        pr.ellipsoid((0, 0, 0), (1, 1, 1), np.zeros((3, 3)))


# --------------------------------------------------------------------------- analytic helpers


def test_analytic_chords_agree_with_each_other_and_sampling():
    rng = np.random.default_rng(7)
    o = rng.normal(size=(300, 3)) * 3.0 + (0.0, -60.0, 0.0)
    d = rng.normal(size=(300, 3)) * 0.15 + (0.0, 1.0, 0.0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    center = (1.0, 2.0, -1.0)
    # an ellipsoid with equal radii is the sphere, whatever the rotation
    assert np.allclose(an.ellipsoid_chord(o, d, center, (9.0, 9.0, 9.0), ROTATION), an.sphere_chord(o, d, center, 9.0),
                       atol=1e-10)
    # a ray from inside counts from its origin only
    assert an.sphere_chord(np.zeros(3), np.array([1.0, 0.0, 0.0]), (0, 0, 0), 2.0) == pytest.approx(2.0)
    assert an.box_chord(np.array([0.5, 0.5, 0.5]), np.array([0.0, 0.0, 1.0]), (0, 0, 0), (1, 1, 1)) == pytest.approx(0.5)
    # the torus quartic against dense sampling of the implicit inside test
    t = np.linspace(0.0, 140.0, 140001)
    length = an.torus_chord(o, d, center, 14.0, 5.0, ROTATION)
    step_error = []
    for k in range(0, 300, 10):
        inside = an.torus_tube_distance(o[k] + t[:, None] * d[k], center, 14.0, ROTATION) < 5.0
        step_error.append(abs(inside.sum() * (t[1] - t[0]) - length[k]))
    assert max(step_error) < 4e-3  # two intervals at most, each endpoint within one 1e-3 sample
    assert (length > 0).sum() > 30


# --------------------------------------------------------------------------- single solids


@pytest.mark.parametrize("kind", ["uv", "ico", "uv_mirrored"])
def test_sphere_matches_analytic_within_tessellation(kind):
    center, radius = np.array([4.0, 1.0, -3.0]), 25.0
    if kind == "ico":
        vertices, triangles = pr.icosphere(center, radius, 4)
    else:
        vertices, triangles = pr.uv_sphere(center, radius, 48, 96)
    geometry = _mirrored_geometry() if kind == "uv_mirrored" else GEOMETRY
    scene = _single(vertices, triangles, geometry)
    result = ref.reference_view(scene, 0)
    assert result["unpaired"] == 0
    length = result["path_length.water"]
    assert length.shape == (48, 64)
    o, d = _rays(scene)
    r_in = _inner_radius(vertices, triangles, center)
    exact = an.sphere_chord(o, d, center, radius)
    _assert_bracket(length, an.sphere_chord(o, d, center, r_in), exact)
    # the chord error is largest at grazing rays: at most the chord of the outer ball tangent to the inner one
    worst = 2.0 * np.sqrt(radius**2 - r_in**2)
    assert np.abs(length - exact).max() <= worst
    core = an.sphere_chord(o, d, center, 0.8 * radius) > 0  # away from the silhouette
    assert np.abs(length - exact)[core].max() <= 2.0 * (radius - r_in) / 0.6 + EPS
    assert (exact > 0).sum() > 800  # the sphere covers a good part of the detector
    np.testing.assert_allclose(result["line_integral"], 0.02 * length, rtol=1e-14, atol=0)
    if kind == "uv_mirrored":  # the mirrored detector sees the mirrored image
        plain = ref.reference_view(_single(vertices, triangles, GEOMETRY), 0)["path_length.water"]
        np.testing.assert_allclose(length, plain[:, ::-1], rtol=0, atol=1e-9)


def test_sphere_error_shrinks_with_tessellation():
    center, radius = np.array([4.0, 1.0, -3.0]), 25.0
    errors = []
    for n in (12, 24, 48):
        scene = _single(*pr.uv_sphere(center, radius, n, 2 * n), GEOMETRY)
        result = ref.reference_view(scene, 0)
        assert result["unpaired"] == 0
        o, d = _rays(scene)
        exact = an.sphere_chord(o, d, center, radius)
        core = an.sphere_chord(o, d, center, 0.8 * radius) > 0
        errors.append(np.abs(result["path_length.water"] - exact)[core].mean())
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all(ratios > 3.0) and np.all(ratios < 5.0), (errors, ratios)


def test_sphere_on_the_detector_corner_circular():
    """A sphere centred on the ray of the last pixel: a quarter of its image is on the detector."""
    o, d = _rays(_single(*pr.box((-1, -1, -1), (1, 1, 1)), GEOMETRY))
    center = o[47, 63] + 800.0 * d[47, 63]
    radius = 20.0
    vertices, triangles = pr.uv_sphere(center, radius, 40, 80)
    scene = _single(vertices, triangles, GEOMETRY)
    result = ref.reference_view(scene, 0)
    assert result["unpaired"] == 0
    length = result["path_length.water"]
    exact = an.sphere_chord(o, d, center, radius)
    _assert_bracket(length, an.sphere_chord(o, d, center, _inner_radius(vertices, triangles, center)), exact)
    assert length[47, 63] == pytest.approx(2 * radius, abs=0.05)
    assert length[0, 0] == 0 and (length[:, 40:] > 0).sum() > 150 and (length[:, :32] > 0).sum() == 0


def test_sphere_on_the_detector_corner_pole_ray():
    """P = K [I | 0]: pixel (0, 0) looks along +z, exactly through both poles of a UV sphere.

    Row 0 rays lie in the plane y = 0 of a meridian: exact edge and vertex
    hits that only the symbolic tie rule counts right.
    """
    f = 1024.0
    matrix = [[f, 0.0, 0.0, 0.0], [0.0, f, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]
    geometry = an.matrices_geometry([matrix], (64, 48))
    center, radius = np.array([0.0, 0.0, 600.0]), 30.0
    vertices, triangles = pr.uv_sphere(center, radius, 32, 64)
    scene = _single(vertices, triangles, geometry)
    result = ref.reference_view(scene, 0)
    assert result["ties"] > 0, "no exact tie was exercised"
    assert result["unpaired"] == 0
    length = result["path_length.water"]
    assert length[0, 0] == pytest.approx(2 * radius, abs=1e-9)  # pole to pole
    o, d = _rays(scene)
    exact = an.sphere_chord(o, d, center, radius)
    _assert_bracket(length, an.sphere_chord(o, d, center, _inner_radius(vertices, triangles, center)), exact)
    image_radius = f * radius / np.sqrt(600.0**2 - radius**2)
    assert (exact > 0).sum() == pytest.approx(np.pi * image_radius**2 / 4, rel=0.05)


def test_rotated_ellipsoid_matches_analytic():
    center = np.array([3.0, -2.0, 4.0])
    radii = np.array([34.0, 21.0, 12.0])
    rotation = pr.rotation_about((1.0, 1.0, 0.3), 35.0) @ pr.rotation_about((0.0, 0.0, 1.0), 20.0)
    n_theta, n_phi = 48, 96
    vertices, triangles = pr.ellipsoid(center, radii, rotation, n_theta, n_phi)
    scene = _single(vertices, triangles, GEOMETRY, "soft", 0.019)
    result = ref.reference_view(scene, 0)
    assert result["unpaired"] == 0
    length = result["path_length.soft"]
    o, d = _rays(scene)
    # the mesh is the image of an inscribed unit UV sphere, which contains the ball of radius s
    s = _inner_radius(*pr.uv_sphere((0, 0, 0), 1.0, n_theta, n_phi), (0, 0, 0))
    exact = an.ellipsoid_chord(o, d, center, radii, rotation)
    _assert_bracket(length, an.ellipsoid_chord(o, d, center, s * radii, rotation), exact)
    core = an.ellipsoid_chord(o, d, center, 0.8 * radii, rotation) > 0
    assert np.abs(length - exact)[core].max() < 0.1
    assert (exact > 0).sum() > 600


def test_torus_matches_analytic_with_two_intervals():
    center, major, minor = np.array([2.0, 0.0, -1.0]), 30.0, 10.0
    # seen 12 degrees off edge-on: central rays cross the near and the far side of the ring
    rotation = pr.rotation_about((1.0, 0.0, 0.0), 12.0) @ pr.rotation_about((0.0, 0.0, 1.0), 10.0)
    vertices, triangles = pr.torus(center, major, minor, 96, 48, rotation)
    scene = _single(vertices, triangles, GEOMETRY)
    result = ref.reference_view(scene, 0)
    assert result["unpaired"] == 0
    length = result["path_length.water"]
    o, d = _rays(scene)
    # the mesh surface lies in the shell r_in <= distance to the core circle <= r_out
    n = 12
    bary = np.array([(a, b, n - a - b) for a in range(n + 1) for b in range(n + 1 - a)], dtype=np.float64) / n
    samples = np.einsum("sk,mkx->msx", bary, vertices[triangles])
    distance = an.torus_tube_distance(samples, center, major, rotation)
    margin = 1e-3  # the shell sampled at 1/12 of a triangle: its curvature error is far smaller
    r_in, r_out = distance.min() - margin, distance.max() + margin
    assert minor - 0.1 < r_in < minor < r_out < minor + 0.1
    low = an.torus_chord(o, d, center, major, r_in, rotation)
    high = an.torus_chord(o, d, center, major, r_out, rotation)
    _assert_bracket(length, low, high)
    exact = an.torus_chord(o, d, center, major, minor, rotation)
    intervals = an.torus_intervals(o, d, center, major, minor, rotation)
    twice = np.isfinite(intervals[..., 1, 0])
    assert twice.sum() > 100, "the view should have rays crossing both sides of the ring"
    # rays crossing both sides well inside the tube: small relative error
    core = twice & np.isfinite(an.torus_intervals(o, d, center, major, 0.8 * minor, rotation)[..., 1, 0])
    assert core.sum() > 50
    assert (np.abs(length - exact)[core] / exact[core]).max() < 0.01


def test_box_exact_edge_and_vertex_hits():
    """P = [I | 0]: pixel (i, j) looks along (i, j, 1); the box edges pass exactly through pixel rays.

    Box chords have no tessellation error, so the reference must be exact.
    """
    geometry = an.matrices_geometry([[[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0]]], (12, 9))
    lo, hi = (2.0, 1.0, 1.0), (10.0, 7.0, 2.0)
    scene = _single(*pr.box(lo, hi), geometry)
    result = ref.reference_view(scene, 0)
    assert result["ties"] > 20
    assert result["unpaired"] == 0
    o, d = _rays(scene)
    exact = an.box_chord(o, d, lo, hi)
    np.testing.assert_allclose(result["path_length.water"], exact, rtol=0, atol=1e-12)
    assert (exact > 0).sum() > 20

    # two boxes sharing the face x = 6: every ray splits exactly, nothing counted twice or lost
    left, right = ((2.0, 1.0, 1.0), (6.0, 7.0, 2.0)), ((6.0, 1.0, 1.0), (10.0, 7.0, 2.0))
    scene = _scene(
        [("left", "a", 0, *pr.box(*left)), ("right", "b", 0, *pr.box(*right))], {"a": 0.5, "b": 0.25}, geometry
    )
    result = ref.reference_view(scene, 0)
    assert result["unpaired"] == 0
    np.testing.assert_allclose(result["path_length.a"], an.box_chord(o, d, *left), rtol=0, atol=1e-12)
    np.testing.assert_allclose(result["path_length.b"], an.box_chord(o, d, *right), rtol=0, atol=1e-12)
    np.testing.assert_allclose(result["line_integral"], 0.5 * an.box_chord(o, d, *left) + 0.25 * an.box_chord(o, d, *right),
                               rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- several objects


def test_nested_spheres_priority():
    outer_c, outer_r = np.array([0.0, 0.0, 0.0]), 38.0
    inner_c, inner_r = np.array([8.0, -5.0, 6.0]), 15.0
    outer = pr.uv_sphere(outer_c, outer_r, 48, 96)
    inner = pr.icosphere(inner_c, inner_r, 4)
    mu_w, mu_b = 0.02, 0.5
    materials = {"water": mu_w, "bone": mu_b}

    def run(objects):
        result = ref.reference_view(_scene(objects, materials, GEOMETRY), 0)
        assert result["unpaired"] == 0
        return result

    nested = run([("water", "water", 0, *outer), ("bone", "bone", 1, *inner)])
    alone_outer = ref.reference_view(_single(*outer, GEOMETRY), 0)["path_length.water"]
    alone_inner = ref.reference_view(_single(*inner, GEOMETRY), 0)["path_length.water"]
    # exact bookkeeping: the dense sphere takes its own chord out of the water
    np.testing.assert_allclose(nested["path_length.bone"], alone_inner, rtol=0, atol=1e-9)
    np.testing.assert_allclose(nested["path_length.water"], alone_outer - alone_inner, rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        nested["line_integral"], mu_w * (alone_outer - alone_inner) + mu_b * alone_inner, rtol=1e-13, atol=1e-12
    )
    # against the closed form, within the tessellation brackets of both spheres
    o, d = _rays(_single(*outer, GEOMETRY))
    lo_o = an.sphere_chord(o, d, outer_c, _inner_radius(*outer, outer_c))
    hi_o = an.sphere_chord(o, d, outer_c, outer_r)
    lo_i = an.sphere_chord(o, d, inner_c, _inner_radius(*inner, inner_c))
    hi_i = an.sphere_chord(o, d, inner_c, inner_r)
    _assert_bracket(nested["path_length.bone"], lo_i, hi_i)
    _assert_bracket(nested["path_length.water"], lo_o - hi_i, hi_o - lo_i)
    _assert_bracket(nested["line_integral"], mu_w * lo_o + (mu_b - mu_w) * lo_i, mu_w * hi_o + (mu_b - mu_w) * hi_i)
    closed_form = mu_w * (hi_o - hi_i) + mu_b * hi_i
    core = an.sphere_chord(o, d, inner_c, 0.8 * inner_r) > 0
    assert core.sum() > 100
    assert (np.abs(nested["line_integral"] - closed_form)[core] / closed_form[core]).max() < 0.005

    # the water wins when it has the higher priority, or equal priority and comes first
    for objects in (
        [("water", "water", 1, *outer), ("bone", "bone", 0, *inner)],
        [("water", "water", 0, *outer), ("bone", "bone", 0, *inner)],
    ):
        hidden = run(objects)
        np.testing.assert_array_equal(hidden["path_length.bone"], 0.0)
        np.testing.assert_allclose(hidden["path_length.water"], alone_outer, rtol=0, atol=1e-9)
    # equal priority, bone listed first: bone wins
    first = run([("bone", "bone", 0, *inner), ("water", "water", 0, *outer)])
    np.testing.assert_allclose(first["path_length.bone"], nested["path_length.bone"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(first["path_length.water"], nested["path_length.water"], rtol=0, atol=1e-9)


@pytest.mark.parametrize("a_wins", [True, False])
def test_overlapping_spheres_split_by_priority(a_wins):
    ca, ra = np.array([-12.0, 0.0, 2.0]), 25.0
    cb, rb = np.array([14.0, 3.0, -4.0]), 22.0
    mesh_a = pr.uv_sphere(ca, ra, 40, 80)
    mesh_b = pr.icosphere(cb, rb, 4)
    pa, pb = (2, 1) if a_wins else (1, 2)
    scene = _scene([("A", "a", pa, *mesh_a), ("B", "b", pb, *mesh_b)], {"a": 0.03, "b": 0.07}, GEOMETRY)
    result = ref.reference_view(scene, 0)
    assert result["unpaired"] == 0
    o, d = _rays(scene)
    ia_out = an.sphere_interval(o, d, ca, ra)
    ia_in = an.sphere_interval(o, d, ca, _inner_radius(*mesh_a, ca))
    ib_out = an.sphere_interval(o, d, cb, rb)
    ib_in = an.sphere_interval(o, d, cb, _inner_radius(*mesh_b, cb))
    win, lose = ("a", "b") if a_wins else ("b", "a")
    w_in, w_out, l_in, l_out = (ia_in, ia_out, ib_in, ib_out) if a_wins else (ib_in, ib_out, ia_in, ia_out)
    # the winner keeps its chord; the loser keeps its chord minus the winner's: monotone in both sets
    _assert_bracket(result[f"path_length.{win}"], an.clip_interval(*w_in), an.clip_interval(*w_out))
    _assert_bracket(result[f"path_length.{lose}"], _interval_minus(*l_in, *w_out), _interval_minus(*l_out, *w_in))
    overlap = _interval_minus(*l_out, *w_out) < an.clip_interval(*l_out) - 5.0
    assert overlap.sum() > 50, "the spheres should overlap on many rays"
    alone = ref.reference_view(_single(*(mesh_a if a_wins else mesh_b), GEOMETRY), 0)["path_length.water"]
    np.testing.assert_allclose(result[f"path_length.{win}"], alone, rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        result["line_integral"], 0.03 * result["path_length.a"] + 0.07 * result["path_length.b"], rtol=1e-13, atol=1e-13
    )
    closed_form = _interval_minus(*l_out, *w_out)
    core = overlap & (an.sphere_chord(o, d, ca, 0.8 * ra) > 0) & (an.sphere_chord(o, d, cb, 0.8 * rb) > 0)
    assert core.sum() > 20
    assert np.abs(result[f"path_length.{lose}"] - closed_form)[core].max() < 0.2


# --------------------------------------------------------------------------- API and diagnostics


def test_open_mesh_is_reported_unpaired():
    vertices, triangles = pr.uv_sphere((0.0, 0.0, 0.0), 25.0, 16, 32)
    geometry = _single(vertices, triangles, GEOMETRY).geometry
    # a hole on the side facing the source (the source is at angle 30 degrees, near -y)
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    facing = np.argmin(((a + b + c) / 3) @ np.array([np.sin(np.radians(30)), -np.cos(np.radians(30)), 0.0]) * -1)
    open_mesh = np.delete(triangles, facing, axis=0)
    scene = Scene({"water": Material("water", 0.02)}, [MeshObject("holey", "water", 0, vertices, open_mesh)], geometry)
    result = ref.reference_view(scene, 0)
    assert result["unpaired"] > 0
    assert result["unpaired_pixels"].shape == (result["unpaired"], 2)


def test_pixel_subsets_and_render_stack():
    vertices, triangles = pr.uv_sphere((0.0, 0.0, 0.0), 25.0, 24, 48)
    geometry = an.circular_geometry(detector=(64, 48), pixel_size=(2.0, 2.0), views=3)
    scene = _scene(
        [("w", "water", 0, vertices, triangles), ("b", "bone", 1, *pr.box((-5, -5, -5), (5, 5, 12)))],
        {"water": 0.02, "bone": 0.4},
        geometry,
    )
    full = ref.reference_render(scene)
    assert full["line_integral"].shape == (3, 48, 64)
    assert set(full) == {"line_integral", "intensity", "path_length.water", "path_length.bone", "unpaired",
                         "ties"}
    np.testing.assert_allclose(full["intensity"], np.exp(-full["line_integral"]), rtol=1e-15)
    assert full["unpaired"].tolist() == [0, 0, 0]
    view1 = ref.reference_view(scene, 1)
    for key in ("line_integral", "path_length.water", "path_length.bone"):
        np.testing.assert_array_equal(full[key][1], view1[key])
    rng = np.random.default_rng(3)
    pixels = np.column_stack([rng.integers(0, 64, 200), rng.integers(0, 48, 200)])
    pixels[-1] = pixels[0]  # duplicates are fine
    part = ref.reference_render(scene, views=[2, 0], pixels=pixels)
    assert part["line_integral"].shape == (2, 200)
    for n, view in enumerate((2, 0)):
        for key in ("line_integral", "path_length.water", "path_length.bone"):
            np.testing.assert_allclose(part[key][n], full[key][view][pixels[:, 1], pixels[:, 0]], rtol=1e-12, atol=1e-12)
    empty = ref.reference_view(scene, 0, pixels=np.zeros((0, 2), dtype=np.int64))
    assert empty["line_integral"].shape == (0,) and empty["unpaired"] == 0
    with pytest.raises(ValueError):
        ref.reference_view(scene, 0, pixels=[[64, 0]])
    with pytest.raises(IndexError):
        ref.reference_view(scene, 3)
