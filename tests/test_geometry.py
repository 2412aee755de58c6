"""The projection conventions of compute/geometry.py's docstring, against projections
computed by hand (similar triangles), not against the module's own formulas.

The geometry used throughout: source-isocentre distance 500 mm, source-detector
distance 1000 mm (magnification 2 at the isocentre), an 11 x 7 detector of
2 x 4 mm pixels, so the principal point is at column 5, row 3.
"""

from __future__ import annotations

import numpy as np
import pytest

from xray_projector.compute.geometry import (
    circular_matrices,
    orientation_sign,
    principal_axis,
    ray_directions,
    source_position,
)

SID, SDD = 500.0, 1000.0
DETECTOR = (11, 7)  # (W, H)
PIXEL = (2.0, 4.0)  # (du, dv) mm


def matrix(angle: float, offset=(0.0, 0.0)) -> np.ndarray:
    return circular_matrices(SID, SDD, DETECTOR, PIXEL, [angle], offset)[0]


def project(p: np.ndarray, point) -> tuple[float, float, float]:
    """(u, v, w) of a world point: P (x, y, z, 1) = (u*w, v*w, w)."""
    h = p @ np.array([*point, 1.0])
    return h[0] / h[2], h[1] / h[2], h[2]


# At angle 0 the source is at (0, -500, 0) looking along +y; u is +x, v is -z.
# The point (10, 0, 20) is 500 mm in front of the source, magnified 2x onto the
# detector: 20 mm along +x is 10 pixels of 2 mm right of column 5, 40 mm up
# (+z) is 10 pixels of 4 mm above row 3.
# At 90 degrees (counter-clockwise about +z) the source is at (500, 0, 0) looking
# along -x, and u is +y: the point (0, 10, 20) lands on the same pixel.
# At 180 degrees the source is at (0, 500, 0), looking along -y, u is -x.
@pytest.mark.parametrize(
    "angle, point, expected",
    [
        (0.0, (10.0, 0.0, 20.0), (15.0, -7.0, 500.0)),
        (0.0, (0.0, 0.0, 0.0), (5.0, 3.0, 500.0)),
        (0.0, (-5.0, 250.0, 0.0), (5.0 - 5.0 * (1000.0 / 750.0) / 2.0, 3.0, 750.0)),
        (90.0, (0.0, 10.0, 20.0), (15.0, -7.0, 500.0)),
        (180.0, (10.0, 0.0, -20.0), (-5.0, 13.0, 500.0)),
    ],
)
def test_world_points_land_where_similar_triangles_put_them(angle, point, expected):
    u, v, w = project(matrix(angle), point)
    assert (u, v, w) == pytest.approx(expected, abs=1e-9)


def test_w_is_positive_in_front_of_the_source_and_negative_behind():
    p = matrix(0.0)
    assert project(p, (0.0, -400.0, 0.0))[2] == pytest.approx(100.0)
    assert project(p, (0.0, -600.0, 0.0))[2] == pytest.approx(-100.0)


@pytest.mark.parametrize("angle, source", [(0.0, (0.0, -500.0, 0.0)), (90.0, (500.0, 0.0, 0.0)),
                                           (180.0, (0.0, 500.0, 0.0)), (270.0, (-500.0, 0.0, 0.0))])
def test_the_source_is_the_null_vector(angle, source):
    p = matrix(angle)
    np.testing.assert_allclose(p @ np.array([*source, 1.0]), 0.0, atol=1e-9)
    np.testing.assert_allclose(source_position(p), source, atol=1e-9)


def test_pixel_centers_are_integer_coordinates_and_row_0_is_the_top():
    """The ray of column i, row j goes through (u, v) = (i, j): for column 7, row 1 at angle 0
    the detector point is 2 pixels (4 mm) right of and 2 pixels (8 mm) above the principal
    point, 1000 mm from the source, so the ray runs along (4, 1000, 8)."""
    rays = ray_directions(matrix(0.0), *DETECTOR)
    assert rays.shape == (7, 11, 3)
    want = np.array([4.0, 1000.0, 8.0])
    np.testing.assert_allclose(rays[1, 7], want / np.linalg.norm(want), atol=1e-12)
    np.testing.assert_allclose(rays[3, 5], (0.0, 1.0, 0.0), atol=1e-12)  # the principal ray
    assert rays[0, 5, 2] > 0 > rays[6, 5, 2]  # row 0 looks up (+z), the last row down
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(principal_axis(matrix(0.0)), (0.0, 1.0, 0.0), atol=1e-12)


def test_principal_point_offset_shifts_the_image_in_pixels():
    u, v, _ = project(matrix(0.0, offset=(1.5, -2.0)), (0.0, 0.0, 0.0))
    assert (u, v) == pytest.approx((6.5, 1.0), abs=1e-9)


def test_circular_matrices_keep_handedness():
    assert all(orientation_sign(matrix(a)) == 1.0 for a in (0.0, 37.0, 90.0, 180.0, 300.0))
