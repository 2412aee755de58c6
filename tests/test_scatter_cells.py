"""Where the scatter estimate puts each coarse cell's material (compute/reference.py's
``cell_crossings``, compute/physics/scatter.py's ``cell_spans``), against closed forms."""

from __future__ import annotations

import numpy as np

from scatter_integral import box_piece
from scatter_reference import Setup, Slab
from test_scatter import slab_scene
from xray_projector.compute import load_scene
from xray_projector.compute.physics.scatter import cell_spans
from xray_projector.compute.reference import cell_crossings


def test_cell_crossings_of_a_slab_are_its_faces_along_each_cell_centre_ray():
    """Cells of 5 pixels on the 64 x 48 detector (13 x 10, the last ones partial): each centre ray
    through pixel (5 k + 2, 5 l + 2) enters and leaves the box where the box's planes say; rays that
    miss it (none here: the slab fills the beam) would be NaN."""
    setup, slab = Setup(), Slab()
    scene = load_scene(slab_scene(setup, slab, 60.0), base_dir=".")
    crossings = cell_crossings(scene, 0, 5)
    width, height = setup.detector
    lines, columns = np.mgrid[0:-(-height // 5), 0:-(-width // 5)]
    x = (5 * columns.ravel() + 2 + 0.5 - width / 2) * setup.pixel_mm
    z = -(5 * lines.ravel() + 2 + 0.5 - height / 2) * setup.pixel_mm
    directions = np.stack([x, np.full(x.shape, setup.sdd), z], 1)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    source = np.broadcast_to([0.0, -setup.sid, 0.0], directions.shape)
    enter, leave = box_piece(slab.half).interval(source, directions)
    np.testing.assert_allclose(crossings, np.stack([enter, leave], 1), rtol=1e-9)


def test_a_cell_spreads_its_path_lengths_over_its_crossings_or_centres_them_on_the_mid_plane():
    thickness = np.array([160.0, 50.0, 30.0, 0.0])
    crossings = np.array([[900.0, 1100.0], [980.0, 1020.0], [np.nan, np.nan], [np.nan, np.nan]])
    middle = np.full(4, 1000.0)
    spans = cell_spans(thickness, crossings, middle)
    # a hollow ray: 160 mm over 200 mm; a span shorter than T grows about its middle; no crossing: mid-plane
    np.testing.assert_allclose(spans, [[900.0, 1100.0, 0.8], [975.0, 1025.0, 1.0], [985.0, 1015.0, 1.0],
                                       [1000.0, 1000.0, 0.0]])
