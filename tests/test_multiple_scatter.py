"""The multiple-scatter kernels' geometry (compute/physics/multiple_scatter.py): how far the body
reaches about a cell's ray, against a closed form. Their agreement with the Monte Carlo's every
order is tests/test_scatter.py's test_all_orders_of_scatter_agree_with_the_monte_carlo."""

from __future__ import annotations

import warnings

import numpy as np

from xray_projector.compute.physics.multiple_scatter import lateral_reach, pairwise_distances

PITCH = 4.0  # mm between cell centres on the detector


def test_the_disc_about_a_ray_reaches_the_nearest_edge_of_the_body():
    """A cylinder's thickness map, its axis along v (the chord 2 sqrt(R^2 - u^2) for |v| <= Y,
    none beyond): from a ray at (u, v) inside, the largest disc in the footprint reaches
    min(R - |u|, Y - |v|); the nearest cell the rays miss lies within one pitch beyond that edge,
    and ``scale`` multiplies the whole."""
    radius, half_length, scale = 100.0, 60.0, 0.5
    u, v = (a.ravel() for a in np.meshgrid(np.arange(-40, 41) * PITCH, np.arange(-30, 31) * PITCH))
    thickness = np.where(np.abs(v) <= half_length, 2 * np.sqrt(np.clip(radius**2 - u**2, 0, None)), 0.0)
    points = np.stack([u, v, np.zeros_like(u)], 1)
    reach = lateral_reach(points, thickness, np.full(len(u), scale)) / scale
    inside = thickness > 0
    edge = np.minimum(radius - np.abs(u), half_length - np.abs(v))[inside]
    assert np.all(reach[inside] >= edge - 1e-9)
    assert np.all(reach[inside] <= edge + PITCH + 1e-9)
    assert np.isinf(lateral_reach(points[inside], thickness[inside], np.ones(inside.sum()))).all()  # no edge in view


def test_pairwise_distances_equal_the_differences_norms_on_a_detector_far_from_the_origin():
    """Cells of a 300 x 240 mm detector 1 m from the origin, tilted: the Gram-matrix distances
    agree with the norms of the differences to 1e-5 mm, and a point's distance to itself is 0."""
    u, v = np.meshgrid(np.linspace(0, 300, 32), np.linspace(0, 240, 24), indexing="ij")
    axes = np.array([[0.8, 0.6, 0.0], [0.0, 0.0, 1.0]])
    points = np.stack([u.ravel(), v.ravel()], axis=1) @ axes + np.array([700.0, -500.0, 400.0])
    distances = pairwise_distances(points[:100], points)
    np.testing.assert_allclose(distances, np.linalg.norm(points[:100, None] - points[None], axis=2), rtol=0, atol=1e-5)
    assert np.all(np.abs(distances[np.arange(100), np.arange(100)]) < 1e-4)


def test_no_cell_reaches_anywhere_where_every_ray_misses_the_body():
    """A view whose cells all miss the body (a blank view): every reach is 0, and no warning (of an
    empty mean) is raised."""
    points = np.stack([np.arange(12.0) * PITCH, np.zeros(12), np.zeros(12)], 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reach = lateral_reach(points, np.zeros(12), np.full(12, 0.5))
    np.testing.assert_array_equal(reach, np.zeros(12))


def test_penetrable_strips_shares_equal_each_rings_transmission_averaged_over_its_energies():
    """The shares behind penetrable strips come from the strips' mean transmission tabulated in tan a;
    against the closed form at every ring's own angle and each scattered energy (the cylinder's 120 kVp
    groups, 30 um lead, ratio 8, one gap) they agree to 1e-5."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from scatter_reference import Setup
    from test_scatter import SPECTRUM, cylinder_scene

    from xray_projector.compute import load_scene
    from xray_projector.compute.physics.scatter import scatter_tables

    grid = {"ratio": 8, "lines_per_cm": 60, "strip_um": 30}
    scene = load_scene(cylinder_scene(Setup(), {"csv": SPECTRUM}, {"grid": grid}), base_dir=".")
    m = scatter_tables([scene.materials["water"].spec], scene.imaging.spectrum, scene.imaging.detector).multiple
    strips = scene.imaging.scatter.grid
    tabulated = m._grid_shares(8.0, strips, 1 / 1500)[:, :, 3]
    ideal = m._grid_shares(8.0, None, 1 / 1500)[:, :, 3]
    energies = m.energies[:, None, None, None, None] * m.fraction_centres  # (B, 1, 1, 1, F)
    passed = strips.transmission(((1 - ideal) / 8.0)[..., None], energies)  # (B, T, L, r, F)
    weights = m.energy_fractions[:, :, None, None, :]
    totals = weights.sum(axis=-1)
    direct = np.where(totals > 0, (passed * weights).sum(axis=-1) / np.where(totals > 0, totals, 1.0), ideal)
    assert direct.max() > 0.5 and np.abs(direct - ideal).max() > 0.05  # the strips matter here
    np.testing.assert_allclose(tabulated, direct, rtol=0, atol=1e-5)
