"""Views that cannot show the scene (issue 13, item 3).

A matrix that puts every object behind the source (``w < 0``) is ``-P`` of a good
view: load_scene reads it as ``P`` and warns naming the view. A view that draws no
triangle (it looks away from every object) renders, but warns naming the view,
through ``compute.render`` and on the command line's stderr.
"""

import json
import logging

import numpy as np
import pytest

from analytic import cube_scene_dict, matrices_geometry
from xray_projector.compute import load_scene, render
from xray_projector.compute.geometry import circular_matrices

DETECTOR, PIXEL = (32, 24), (4.0, 4.0)
GOOD = circular_matrices(800.0, 1200.0, DETECTOR, PIXEL, [30.0])[0]


def looking_away(matrix, degrees=60.0):
    """The same source and detector turned by ``degrees`` about the detector's v axis:
    the cube at the isocentre stays in front of the source (w > 0) but off the detector."""
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    k = np.array([[1200.0 / PIXEL[0], 0.0, (DETECTOR[0] - 1) / 2], [0.0, 1200.0 / PIXEL[1], (DETECTOR[1] - 1) / 2],
                  [0.0, 0.0, 1.0]])
    turn = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return k @ turn @ np.linalg.inv(k) @ matrix


def test_a_negated_matrix_is_read_as_its_positive_twin_with_a_warning(caplog):
    scene_data = cube_scene_dict(matrices_geometry([GOOD, -GOOD, -2.5 * GOOD], DETECTOR, PIXEL))
    with caplog.at_level(logging.WARNING):
        scene = load_scene(scene_data)
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert any("view 1" in m and "behind the source" in m for m in warnings), warnings
    assert any("view 2" in m and "behind the source" in m for m in warnings), warnings
    assert not any("view 0" in m for m in warnings), warnings
    np.testing.assert_array_equal(scene.geometry.matrices[1], GOOD)
    np.testing.assert_array_equal(scene.geometry.matrices[2], 2.5 * GOOD)
    line = render(scene)["line_integral"]
    assert line[0].max() > 0.5  # the cube is there
    np.testing.assert_array_equal(line[1], line[0])
    np.testing.assert_allclose(line[2], line[0], rtol=0, atol=1e-5)


def test_a_good_matrix_loads_without_a_warning(caplog):
    with caplog.at_level(logging.WARNING):
        scene = load_scene(cube_scene_dict(matrices_geometry([GOOD], DETECTOR, PIXEL)))
    assert not caplog.records
    np.testing.assert_array_equal(scene.geometry.matrices[0], GOOD)


@pytest.mark.parametrize("rays_per_pixel", [1, 2])
def test_a_view_that_draws_no_triangle_warns_naming_it(caplog, rays_per_pixel):
    away = looking_away(GOOD)
    corners = np.array([[x, y, z, 1.0] for x in (-20, 20) for y in (-20, 20) for z in (-20, 20)])
    w = corners @ away[2]
    assert np.all(w > 0)  # in front of the source: not a sign to correct
    scene_data = cube_scene_dict(matrices_geometry([GOOD, away], DETECTOR, PIXEL))
    scene_data["rays_per_pixel"] = rays_per_pixel
    with caplog.at_level(logging.WARNING):
        scene = load_scene(scene_data)
    assert not caplog.records
    np.testing.assert_array_equal(scene.geometry.matrices[1], away)
    with caplog.at_level(logging.WARNING):
        line = render(scene)["line_integral"]
    assert line[0].max() > 0.5 and line[1].max() == 0.0
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    named = [m for m in warnings if "no triangle" in m]
    assert len(named) == 1 and "view 1" in named[0] and "view 0" not in named[0], warnings


def test_the_command_line_warns_on_stderr(tmp_path):
    from test_cli import run_cli, write_scene

    scene_data = cube_scene_dict(matrices_geometry([GOOD, looking_away(GOOD), -GOOD], DETECTOR, PIXEL))
    path = write_scene(tmp_path, json.dumps(scene_data))
    result = run_cli("render", path, "--out", tmp_path / "out", "--no-preview")
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if "WARNING" in line]
    assert any("view 2" in line and "behind the source" in line for line in lines), result.stderr
    assert any("view 1" in line and "no triangle" in line for line in lines), result.stderr
    assert not any("view 0" in line for line in lines), result.stderr
