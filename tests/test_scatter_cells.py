"""Where the scatter estimate puts each coarse cell's material (compute/reference.py's
``ray_crossings``, compute/physics/scatter.py's ``emitting_rays`` and ``cell_spans``), against
closed forms."""

from __future__ import annotations

import numpy as np

from scatter_integral import box_piece
from scatter_reference import Setup, Slab
from test_scatter import slab_scene
from xray_projector.compute import load_scene
from xray_projector.compute.physics.scatter import cell_spans, emitting_rays
from xray_projector.compute.reference import ray_crossings


def test_ray_crossings_of_a_slab_are_its_faces_along_each_ray():
    """One ray in each cell of 5 pixels on the 64 x 48 detector (13 x 10, the last ones partial),
    through (5 k + 2.5, 5 l + 2 + k / 13) and so off every cell's centre, enters and leaves the box
    where the box's planes say; rays that miss it (none here: the slab fills the beam) would be NaN."""
    setup, slab = Setup(), Slab()
    scene = load_scene(slab_scene(setup, slab, 60.0), base_dir=".")
    width, height = setup.detector
    lines, columns = np.mgrid[0:-(-height // 5), 0:-(-width // 5)]
    positions = np.stack([5 * columns.ravel() + 2.5, 5 * lines.ravel() + 2.0 + columns.ravel() / 13], axis=1)
    crossings = ray_crossings(scene, 0, 5, positions)
    x = (positions[:, 0] + 0.5 - width / 2) * setup.pixel_mm
    z = -(positions[:, 1] + 0.5 - height / 2) * setup.pixel_mm
    directions = np.stack([x, np.full(x.shape, setup.sdd), z], 1)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    source = np.broadcast_to([0.0, -setup.sid, 0.0], directions.shape)
    enter, leave = box_piece(slab.half).interval(source, directions)
    np.testing.assert_allclose(crossings, np.stack([enter, leave], 1), rtol=1e-9)


def test_a_cell_emits_from_its_centre_of_material_at_the_thickness_its_material_lies_in():
    """2 x 2 cells of a 3 x 4 detector (the last row of cells partial): a silhouette cell whose
    left pixels miss emits from its right column, at that column's 38 mm, with two pixels' photons;
    a uniform cell from its centre with all four; a cell of 10 and 30 mm at their T-weighted middle
    with (40)^2 / (10^2 + 30^2) = 1.6 pixels' photons at 1000 / 40 = 25 mm; an empty one not at all."""
    paths = np.zeros((2, 3, 4))
    paths[0, :2, 1] = 38.0
    paths[0, :2, 2:] = 20.0
    paths[1, :2, 2:] = 5.0  # two materials: their sum counts
    paths[0, 2, 0:2] = [10.0, 30.0]
    positions, seen, photons = emitting_rays(paths, 2)
    np.testing.assert_allclose(positions, [[1.0, 0.5], [2.5, 0.5], [0.75, 2.0], [2.0, 2.0]])
    np.testing.assert_allclose(seen, [38.0, 25.0, 25.0, 0.0])
    np.testing.assert_allclose(photons, [2.0, 4.0, 1.6, 0.0])
    cells = paths.sum(axis=0)
    np.testing.assert_allclose(seen * photons, [cells[:2, :2].sum(), cells[:2, 2:].sum(), 40.0, 0.0])


def test_a_cell_spreads_its_path_lengths_over_its_crossings_or_centres_them_on_the_mid_plane():
    thickness = np.array([160.0, 50.0, 30.0, 0.0])
    crossings = np.array([[900.0, 1100.0], [980.0, 1020.0], [np.nan, np.nan], [np.nan, np.nan]])
    middle = np.full(4, 1000.0)
    spans = cell_spans(thickness, crossings, middle)
    # a hollow ray: 160 mm over 200 mm; a span shorter than T grows about its middle; no crossing: mid-plane
    np.testing.assert_allclose(spans, [[900.0, 1100.0, 0.8], [975.0, 1025.0, 1.0], [985.0, 1015.0, 1.0],
                                       [1000.0, 1000.0, 0.0]])
