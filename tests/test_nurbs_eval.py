"""Rational evaluation, exact quadrics, mesh convergence and the automatic grid."""

import numpy as np
import pytest

from xray_projector.compute.shapes.nurbs.basis import Direction, NurbsPatch, NurbsSurface, TimeModel
from xray_projector.compute.shapes.nurbs.grid import (
    choose_grid,
    chord_error,
    isocenter_pixel_mm,
    paper_rule_grid,
    tolerance_for_geometry,
    uniform_grid,
)
from xray_projector.compute.shapes.nurbs.mesh import build_topology
from xray_projector.compute.shapes.nurbs.library import (
    ELLIPSOID_SEAM_SPEC,
    ELLIPSOID_SPEC,
    TUBE_SPEC,
    ellipsoid_chord,
    ellipsoid_net,
    rotation_matrix,
    surface_from_spec,
    tube_net,
)
from xray_projector.compute.loading import read_geometry
from xray_projector.compute.shapes.mesh import orient_closed_mesh, signed_volume

CASES = [
    ((3.0, -2.0, 1.0), (40.0, 40.0, 40.0), (0.0, 0.0, 0.0)),
    ((1.0, 2.0, 3.0), (60.0, 35.0, 20.0), (20.0, 30.0, 40.0)),
]


def ellipsoid(center, radii, angles, cyclic=True):
    rot = rotation_matrix(angles)
    spec = ELLIPSOID_SPEC if cyclic else ELLIPSOID_SEAM_SPEC
    return surface_from_spec(ellipsoid_net(center, radii, rot, cyclic=cyclic), spec), rot


def quadric(points, center, radii, rot):
    q = ((points - np.asarray(center)) @ rot) / np.asarray(radii)
    return (q**2).sum(axis=-1) - 1.0


def surface_distance(points, center, radii, rot):
    """First-order distance |f| / |grad f| to the ellipsoid (exact for spheres to O(d^2/R))."""
    q = ((points - np.asarray(center)) @ rot) / np.asarray(radii)
    f = (q**2).sum(axis=-1) - 1.0
    grad = 2.0 * (q / np.asarray(radii)) @ rot.T
    return np.abs(f) / np.linalg.norm(grad, axis=-1)


def mesh_of(surface, grid):
    pts = surface.evaluate_grid(grid.u, grid.v)
    topo = build_topology([pts], surface.cyclic)
    return topo.vertices(pts), topo.triangles


@pytest.mark.parametrize("cyclic", [True, False])
@pytest.mark.parametrize("center,radii,angles", CASES)
def test_exact_quadric_to_1e12(center, radii, angles, cyclic):
    s, rot = ellipsoid(center, radii, angles, cyclic)
    rng = np.random.default_rng(1)
    u = rng.uniform(*s.u.domain, 4000)
    v = rng.uniform(*s.v.domain, 4000)
    assert np.abs(quadric(s.evaluate(u, v), center, radii, rot)).max() < 1e-12
    g = s.evaluate_grid(s.u.uniform_parameters(37), s.v.uniform_parameters(23))
    assert np.abs(quadric(g, center, radii, rot)).max() < 1e-12
    # knots, breaks and ends are on it too
    g = s.evaluate_grid(s.u.breaks(), s.v.breaks())
    assert np.abs(quadric(g, center, radii, rot)).max() < 1e-12


def test_rational_evaluation_matches_brute_force():
    rng = np.random.default_rng(3)
    du = Direction.from_knots(6, 3, [0, 0, 0, 0.3, 0.5, 0.7, 1, 1, 1])
    dv = Direction.from_blender(5, 4, endpoint=True)
    net = rng.normal(size=(6, 5, 4))
    net[..., 3] = rng.uniform(0.3, 3.0, (6, 5))
    patch = NurbsPatch(net, du, dv)
    u = rng.uniform(*du.domain, 50)
    v = rng.uniform(*dv.domain, 50)
    bu = du.basis_matrix(u)
    bv = dv.basis_matrix(v)
    w = net[..., 3]
    for k in range(50):
        weights = np.outer(bu[k], bv[k]) * w
        ref = (weights[..., None] * net[..., :3]).sum(axis=(0, 1)) / weights.sum()
        np.testing.assert_allclose(patch.evaluate(u[k], v[k])[0], ref, rtol=0, atol=1e-12)
    grid = patch.evaluate_grid(u[:7], v[:9])
    pts = patch.evaluate(np.repeat(u[:7], 9), np.tile(v[:9], 7)).reshape(7, 9, 3)
    np.testing.assert_allclose(grid, pts, atol=1e-12)


@pytest.mark.parametrize("cyclic", [True, False])
def test_mesh_volume_converges_to_analytic(cyclic):
    center, radii, angles = CASES[1]
    s, _ = ellipsoid(center, radii, angles, cyclic)
    exact = 4.0 / 3.0 * np.pi * np.prod(radii)
    errors = []
    for n in (8, 16, 32, 64, 128):
        v, t = mesh_of(s, uniform_grid(s, 2 * n, n))
        t = orient_closed_mesh(v, t, "ellipsoid")
        vol = signed_volume(v, t)
        assert 0 < vol < exact  # inscribed polyhedron
        errors.append(abs(vol - exact) / exact)
    assert all(b < a for a, b in zip(errors, errors[1:]))
    # second order: halving the spacing quarters the error
    assert errors[-1] < 0.3 * errors[-2]
    assert errors[-1] < 5e-4


@pytest.mark.parametrize("tolerance", [0.2, 0.05])
@pytest.mark.parametrize("center,radii,angles", CASES)
def test_automatic_grid_meets_tolerance(center, radii, angles, tolerance):
    s, rot = ellipsoid(center, radii, angles)
    grid = choose_grid(s, tolerance)
    assert grid.method == "tolerance" and grid.error_mm <= tolerance
    assert grid.error_mm > 0.5 * tolerance  # not grossly over-resolved
    v, t = mesh_of(s, grid)
    # dense barycentric sampling of every triangle against the true surface
    n = 8
    a, b = np.meshgrid(np.arange(n + 1), np.arange(n + 1))
    keep = a + b <= n
    bary = np.stack([a[keep], b[keep], n - a[keep] - b[keep]], axis=1) / n
    samples = np.einsum("sk,tkc->tsc", bary, v[t])
    dense = surface_distance(samples, center, radii, rot).max()
    assert dense <= tolerance
    assert dense == pytest.approx(grid.error_mm, rel=0.02)


def test_fewer_triangles_than_the_paper_rule_for_the_same_error():
    surfaces = [ellipsoid(*CASES[1])[0]]
    line = np.stack([np.linspace(-40, 40, 7), 10 * np.sin(np.linspace(0, 3, 7)), np.linspace(0, 30, 7)], axis=1)
    surfaces.append(surface_from_spec(tube_net(line, 6.0), TUBE_SPEC))
    for s in surfaces:
        rule = paper_rule_grid(s, voxel_mm=1.0)
        err = chord_error(s, rule)
        ours = choose_grid(s, err)
        assert ours.error_mm <= err
        assert ours.triangles < 0.8 * rule.triangles, (ours.describe(), rule.describe())


def test_grid_over_time_covers_every_shape():
    # a sphere that grows 3x between keys: the grid must meet the tolerance at the largest
    small = ellipsoid_net((0, 0, 0), (10, 10, 10))
    big = ellipsoid_net((0, 0, 0), (30, 30, 30))
    u = Direction.from_blender(8, 3, bezier=True, cyclic=True)
    v = Direction.from_blender(5, 3, endpoint=True, bezier=True)
    s = NurbsSurface(np.stack([small, big]), u, v, TimeModel([0.0, 1.0]))
    grid = choose_grid(s, 0.05)
    for t in (0.0, 0.5, 1.0):
        assert chord_error(s, grid, [t]) <= 0.05
    static_big = choose_grid(NurbsSurface(big, u, v), 0.05)
    assert grid.shape == pytest.approx(static_big.shape, rel=0.1)


def test_kinks_are_grid_lines():
    # order 2 (bilinear) direction: every knot is a kink and must be sampled
    rng = np.random.default_rng(5)
    net = np.zeros((6, 4, 4))
    net[..., 0] = np.arange(6)[:, None] * 10.0
    net[..., 1] = np.arange(4)[None, :] * 10.0
    net[..., 2] = rng.uniform(-5, 5, (6, 4))
    net[..., 3] = 1.0
    s = NurbsSurface(net, Direction.from_blender(6, 2, endpoint=True), Direction.from_blender(4, 3, endpoint=True))
    grid = choose_grid(s, 0.05)
    for k in s.u.breaks():
        assert np.min(np.abs(grid.u - k)) < 1e-12


def test_default_tolerance_is_a_tenth_of_a_pixel_at_the_isocenter():
    desc = {"type": "circular", "sid": 800.0, "sdd": 1200.0, "detector": [640, 480], "pixel_size": [0.75, 0.75], "views": 4}
    geom = read_geometry(desc, "test")
    assert isocenter_pixel_mm(geom) == pytest.approx(0.5)
    assert tolerance_for_geometry(geom) == pytest.approx(0.05)
    matrices = read_geometry(
        {"type": "matrices", "detector": [640, 480], "pixel_size": [0.75, 0.75], "matrices": geom.matrices.tolist()}, "test"
    )
    assert isocenter_pixel_mm(matrices) == pytest.approx(0.5, rel=1e-6)


def test_ellipsoid_chord_closed_form():
    center, radii, angles = CASES[1]
    rot = rotation_matrix(angles)
    o = np.array([[0.0, -500.0, 0.0]] * 3)
    d = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.001], [1.0, 0.0, 0.0]])
    lengths = ellipsoid_chord(o, d, center, radii, rot)
    assert lengths[2] == 0.0 and lengths[0] > 0
    # check against brute force sampling of the quadric along the ray
    s = np.linspace(0, 1000, 2_000_001)
    inside = quadric(o[0] + s[:, None] * d[0], center, radii, rot) < 0
    assert lengths[0] == pytest.approx(inside.sum() * (s[1] - s[0]), abs=2e-3)
