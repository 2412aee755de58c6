"""The scatter estimate's per-view sums as restructured for speed (issue 18; compute/physics/scatter.py's
``CellGrid`` and ``emitting_rays``, compute/physics/multiple_scatter.py's profiles, kernels/scatter.cl's
``multiple_sum``) against straightforward float64 loops over the cells of the formulas they replace."""

from __future__ import annotations

import dataclasses
from functools import partial

import numpy as np
import pytest

from scatter_reference import Setup
from xray_projector.compute import load_scene
from xray_projector.compute.physics.scatter import cell_grid, emitting_rays, scatter_tables

WIDTH, HEIGHT, CELL = 37, 23, 5  # partial cells in the last row and column


def cell_pixels(a: int, b: int):
    return slice(a * CELL, min((a + 1) * CELL, HEIGHT)), slice(b * CELL, min((b + 1) * CELL, WIDTH))


def test_cell_means_centres_and_emitting_rays_equal_loops_over_each_cells_pixels():
    rng = np.random.default_rng(18)
    paths = rng.uniform(0.0, 50.0, (2, HEIGHT, WIDTH)) * (rng.uniform(size=(HEIGHT, WIDTH)) > 0.3)
    paths[:, :CELL, :CELL] = 0.0  # a cell the rays miss
    grid = cell_grid(WIDTH, HEIGHT, CELL)
    positions, seen, photons = emitting_rays(paths, CELL)
    j, i = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    for a in range(grid.shape[0]):
        for b in range(grid.shape[1]):
            rows, columns = cell_pixels(a, b)
            np.testing.assert_allclose(grid.means(paths)[:, a, b], paths[:, rows, columns].mean(axis=(1, 2)),
                                       rtol=1e-12)
            np.testing.assert_allclose(grid.centres[:, a, b], [i[rows, columns].mean(), j[rows, columns].mean()])
            thick = paths[:, rows, columns].sum(axis=0)
            p = a * grid.shape[1] + b
            if thick.sum() == 0:
                assert seen[p] == photons[p] == 0 and tuple(positions[p]) == (b * CELL, a * CELL)
                continue
            centre = [(thick * i[rows, columns]).sum() / thick.sum(), (thick * j[rows, columns]).sum() / thick.sum()]
            np.testing.assert_allclose(positions[p], centre, rtol=1e-12)
            np.testing.assert_allclose([seen[p], photons[p]], [(thick**2).sum() / thick.sum(),
                                                               thick.sum()**2 / (thick**2).sum()], rtol=1e-12)


def interpolated_to_pixels(coarse: np.ndarray, centres: np.ndarray, width: int, height: int) -> np.ndarray:
    """Bilinear between the cells' centres, constant beyond: np.interp along u, then along v."""
    rows = np.stack([np.interp(np.arange(width), centres[0, 0], row) for row in coarse])
    return np.stack([np.interp(np.arange(height), centres[1, :, 0], column) for column in rows.T], axis=1)


def test_upsampling_is_np_interp_along_each_axis():
    grid = cell_grid(WIDTH, HEIGHT, CELL)
    coarse = np.random.default_rng(3).uniform(size=(2,) + grid.shape)
    both = grid.upsample(coarse)
    for k in range(2):
        np.testing.assert_allclose(both[k], interpolated_to_pixels(coarse[k], grid.centres, WIDTH, HEIGHT), rtol=1e-12)


def multiple_scatter_loop(tables, cells, grid_ratio: float, pixel_area: float) -> np.ndarray:
    """(2, cells): docs/physics.md's multiple scatter, term by term in float64: each emitting cell's
    kernels interpolated in (water thickness, gap, lateral radius) by scipy per energy group, the grid's
    shares in its focal curvature 1 / sdd, weighted and summed, at each receiving cell's distance
    (np.interp over the rings)."""
    from scipy.interpolate import RegularGridInterpolator, interp1d

    m = tables.multiple
    ratio = list(m.grid_ratios).index(grid_ratio)
    axes = (m.thicknesses, m.gaps, m.lateral_radii)
    frame, points, thickness = cells.frame, cells.points, cells.thickness
    gaps = frame["sdd"] - cells.spans[:, 1] * (cells.directions @ frame["normal"])
    inside = thickness > 0
    out = np.zeros((2, len(points)))
    for p in np.flatnonzero(inside):
        nearest = min((np.linalg.norm(points[p] - e) for e in points[~inside]), default=np.inf)
        reach = nearest * (frame["sdd"] - gaps[p] - thickness[p] / 2) / frame["sdd"]
        profile = np.zeros((2, len(m.radii)))
        for b in range(len(m.photons)):
            at = [np.clip(x, axis[0], axis[-1]) for x, axis in
                  zip((cells.mu_mix[p, b] * thickness[p] / m.water_mu[b], gaps[p], reach), axes)]
            passing = interp1d(m.focal_curvatures, m.passing[b, :, :, :, ratio], axis=3)(1.0 / frame["sdd"])
            kernel = m.radial[b] * passing  # (T, G, L, r)
            for c in range(2):
                weighted = kernel * m.weights[c, b][:, None, None, None]
                profile[c] += m.photons[b] * RegularGridInterpolator(axes, weighted)([at])[0]
        for q in range(len(points)):
            distance = np.linalg.norm(points[q] - points[p])
            rings = np.array([np.interp(distance, m.radii, row) for row in profile])
            out[:, q] += cells.photons[p] * pixel_area * rings
    return out


def cylinder_estimates(queue):
    """tests/test_scatter.py's cylinder behind its ratio 8 grid on 16 x 12 cells of 4 pixels: a function
    making its ``ScatterEstimate`` with or without multiple scatter, on ``lanes`` work items per cell,
    and a view's ``ScatterEstimate.view`` arguments."""
    from test_scatter import GRID, SPECTRUM, cylinder_scene
    from xray_projector.compute import render
    from xray_projector.compute.opencl.scatter import ScatterEstimate
    from xray_projector.compute.reference import ray_crossings

    setup = Setup()
    scene = load_scene(cylinder_scene(setup, {"csv": SPECTRUM}, {"cell_px": 4, "grid": GRID}), base_dir=".")
    paths = render(scene, outputs=("path_length",))["path_length.water"][0][None].astype(np.float64)
    imaging, geometry = scene.imaging, scene.geometry
    tables = scatter_tables([scene.materials["water"].spec], imaging.spectrum, imaging.detector)
    half = np.array([setup.radius, setup.radius, setup.half_height])

    def estimate(multiple: bool, lanes: int = 1):
        chosen = dataclasses.replace(imaging.scatter, multiple=multiple)
        return ScatterEstimate(queue, tables, chosen, *geometry.detector, geometry.pixel_size, np.stack([-half, half]),
                               lanes=lanes)

    return estimate, (paths, geometry.matrices[0], partial(ray_crossings, scene, 0, 4))


def test_multiple_scatter_on_the_device_equals_a_float64_loop_over_the_cells(opencl_queue):
    """The estimate with multiple scatter less the estimate without equals the loop, upsampled."""
    from test_scatter import GRID

    make, view = cylinder_estimates(opencl_queue)
    estimates = {multiple: make(multiple) for multiple in (True, False)}
    images = {multiple: estimate.view(*view) for multiple, estimate in estimates.items()}
    cells, grid = estimates[True].cells(*view), estimates[True].grid
    loop = multiple_scatter_loop(estimates[True].tables, cells, GRID["ratio"], Setup().pixel_mm**2)
    assert 0 < cells.thickness.tolist().count(0.0) < len(cells.thickness)  # cells that miss: finite lateral radii
    for k in range(2):
        expected = GRID["primary_transmission"] * interpolated_to_pixels(loop[k].reshape(grid.shape), grid.centres,
                                                                         grid.width, grid.height)
        added = images[True][k] - images[False][k]
        assert expected.max() > 0.1 * images[False][k].max()  # not a negligible part
        np.testing.assert_allclose(added, expected, rtol=0, atol=2e-6 * expected.max())


def test_the_first_order_summed_in_a_gpus_lanes_equals_one_work_item_per_cell(opencl_queue):
    """64 work items per receiving cell, each summing every 64th emitter, added up in local memory
    (a GPU's launch), give one item's sums over all emitters to float rounding."""
    make, view = cylinder_estimates(opencl_queue)
    one, lanes = (make(False, lanes).view(*view) for lanes in (1, 64))
    for k in range(2):
        np.testing.assert_allclose(lanes[k], one[k], rtol=1e-5, atol=1e-6 * one[k].max())


@pytest.mark.parametrize("ratio", [0.0, 8.0])
def test_the_kernels_behind_the_grid_are_the_tables_product(ratio):
    """``grid_kernels`` (made once per render and source distance) holds radial x passing x detector
    weights per (b, t, g, l), passing at the grid's ratio and focal curvature (here nodes of the table)."""
    from test_scatter import cylinder_scene

    scene = load_scene(cylinder_scene(Setup(), 60.0, {}), base_dir=".")
    m = scatter_tables([scene.materials["water"].spec], scene.imaging.spectrum, scene.imaging.detector).multiple
    focus = 3  # a grid focused at 1 / m.focal_curvatures[3] mm
    kernels = m.grid_kernels(ratio, focal_curvature=m.focal_curvatures[focus])
    r = list(m.grid_ratios).index(ratio)
    for b, t, g, lateral in [(0, 0, 0, 0), (0, 5, 2, 7), (0, 9, 4, 3)]:
        for c in range(2):
            product = m.radial[b, t, g, lateral] * m.passing[b, t, g, lateral, r, focus] * m.weights[c, b, t]
            np.testing.assert_allclose(kernels[b, t, g, lateral, c], product, rtol=1e-14)
