"""What load_scene refuses in a geometry before anything is rendered (issue 13): circular
trajectories whose numbers overflow float64, and objects reaching behind the source at some view."""

from __future__ import annotations

import numpy as np
import pytest

from analytic import circular_geometry, matrices_geometry, scene_dict
from xray_projector.compute import SceneError, load_scene
from xray_projector.compute.geometry import circular_matrices
from xray_projector.compute.shapes.primitives import box, uv_sphere


def one_line_error(data) -> str:
    with pytest.raises(SceneError) as caught:
        load_scene(data)
    message = str(caught.value)
    assert "\n" not in message
    return message


def ball_scene(geometry, center=(0.0, 0.0, 0.0), radius=20.0):
    return scene_dict([("ball", "water", 0, *uv_sphere(center, radius, 8, 16))], {"water": 0.02}, geometry)


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"pixel_size": [1e-320, 1e-320]}, "pixel_size"),
        ({"pixel_size": [1.0, 5e9]}, "pixel_size"),
        ({"sid": 1e300, "sdd": 1e301}, "sid"),
        ({"sdd": 1e10}, "sdd"),
        ({"principal_point_offset": [0.0, 1e300]}, "principal_point_offset"),
    ],
)
def test_circular_values_that_overflow_are_refused_naming_the_field(changes, field):
    geometry = circular_geometry(detector=(16, 12), views=4)
    geometry.update(changes)
    assert f"geometry: field '{field}' must lie" in one_line_error(ball_scene(geometry))


@pytest.mark.parametrize("factor", [1e-300, 1e-310, 1e300])
def test_matrices_scaled_beyond_float64_are_refused_naming_the_view(factor):
    """A matrix may be scaled by any positive factor, but one of 1e-300 made the ray directions
    overflow (an all-NaN view), one of 1e-310 a numpy traceback."""
    good = circular_matrices(800.0, 1200.0, (16, 12), (2.0, 2.0), [0.0, 90.0])
    geometry = matrices_geometry([good[0], good[1] * factor], (16, 12), (2.0, 2.0))
    assert "geometry: view 1: the matrix's entries are of size" in one_line_error(ball_scene(geometry))


def test_the_largest_accepted_circular_values_give_finite_matrices():
    geometry = circular_geometry(detector=(16, 12), pixel_size=(1e-6, 1e-6), sid=1e8, sdd=1e9, views=3)
    scene = load_scene(ball_scene(geometry))
    assert np.all(np.isfinite(scene.geometry.matrices))


def test_object_reaching_behind_the_source_at_one_view_is_found_at_load():
    """24 views, 15 degrees apart: at view 16 (240 degrees) the source (-692.8, 400, 0) lies inside the box."""
    source = 800.0 * np.array([np.sin(np.radians(240.0)), -np.cos(np.radians(240.0)), 0.0])
    block = box(source - 5.0, source + 5.0)
    data = scene_dict([("ball", "water", 0, *uv_sphere((0, 0, 0), 20.0, 8, 16)), ("block", "water", 0, *block)],
                      {"water": 0.02}, circular_geometry(detector=(16, 12), views=24))
    message = one_line_error(data)
    assert "view 16:" in message and "'block'" in message and "behind the source" in message


def test_object_whose_box_but_not_mesh_crosses_the_source_plane_is_accepted():
    """One object of two balls, one in front of the source and one wholly behind it (the projector
    culls that one): the object's box crosses the source plane, no triangle does."""
    front, behind = uv_sphere((0, 0, 0), 20.0, 8, 16), uv_sphere((0, -1000.0, 0), 20.0, 8, 16)
    vertices = np.vstack([front[0], behind[0]])
    triangles = np.vstack([front[1], behind[1] + len(front[0])])
    data = scene_dict([("pair", "water", 0, vertices, triangles)], {"water": 0.02},
                      circular_geometry(detector=(16, 12), views=1))
    assert load_scene(data).geometry.views == 1


def test_matrices_may_carry_one_gantry_angle_per_view():
    good = circular_matrices(800.0, 1200.0, (16, 12), (2.0, 2.0), [0.0, 90.0])
    geometry = matrices_geometry(good, (16, 12), (2.0, 2.0))
    assert load_scene(ball_scene(geometry)).geometry.angles is None
    geometry["angles"] = [0.0, 90.0]
    assert list(load_scene(ball_scene(geometry)).geometry.angles) == [0.0, 90.0]
    geometry["angles"] = [0.0]
    assert "field 'angles' must list one number per view (2)" in one_line_error(ball_scene(geometry))
