"""Geometry for reconstruction toolkits (compute/reconstruction/toolkits.py, ``export-geometry``):
every exported view puts world points on the pixel our matrix puts them on, by each toolkit's
own definition of its parameters (LEAP's ``set_modularbeam`` docstring: ``s(x)``, ``t(x)``
with ``n = u x v``; ASTRA's ``cone_vec`` read back by our reader, RTK's XML by RTK itself in
tests/test_rtk.py and tests/test_rtk_geometry.py). LEAP and ASTRA do not install here (no
CPU cone-beam wheels), so no reconstruction runs with them.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np
import pytest

from analytic import circular_geometry, cube_scene_dict
from test_trajectories import DETECTOR, PIXEL, cone_vec, helical, tilted_vectors
from xray_projector.compute.geometry import Geometry
from xray_projector.compute.loading import read_geometry
from xray_projector.compute.reconstruction.toolkits import (ASTRA_FILE, LEAP_FILE, RTK_FILE, leap_modular_beam,
                                                            toolkit_files)

GEOMETRIES = {
    "circular": circular_geometry(detector=DETECTOR, pixel_size=PIXEL, views=5, principal_point_offset=[1.5, -2.0]),
    "helical": helical(views=6, arc=720.0, table_feed=25.0, start_z=-10.0),
    "tilted cone_vec": cone_vec(tilted_vectors()),
}
POINTS = np.random.default_rng(11).uniform(-40.0, 40.0, (30, 3))


def our_pixels(matrix) -> np.ndarray:
    h = np.c_[POINTS, np.ones(len(POINTS))] @ matrix.T
    return h[:, :2] / h[:, 2:]


@pytest.mark.parametrize("name", GEOMETRIES)
def test_leap_modular_beam_puts_points_on_our_pixels_by_leaps_definition(name):
    geometry = read_geometry(GEOMETRIES[name], "t")
    leap = leap_modular_beam(geometry)
    assert (leap["numAngles"], leap["numRows"], leap["numCols"]) == (geometry.views, DETECTOR[1], DETECTOR[0])
    for k, matrix in enumerate(geometry.matrices):
        y, c = leap["sourcePositions"][k].astype(float), leap["moduleCenters"][k].astype(float)
        v, u = leap["rowVectors"][k].astype(float), leap["colVectors"][k].astype(float)
        n = np.cross(u, v)
        ratio = ((c - y) @ n) / ((POINTS - y) @ n)
        s = ratio * ((POINTS - y) @ u) - (c - y) @ u
        t = ratio * ((POINTS - y) @ v) - (c - y) @ v
        column = s / leap["pixelWidth"] + (DETECTOR[0] - 1) / 2
        row = t / leap["pixelHeight"] + (DETECTOR[1] - 1) / 2
        # float32 vectors: 1e-7 of 1000 mm on 1.5 mm pixels
        np.testing.assert_allclose(np.c_[column, row], our_pixels(matrix), atol=2e-3)
    assert leap["pixelWidth"] == pytest.approx(PIXEL[0]) and leap["pixelHeight"] == pytest.approx(PIXEL[1])


@pytest.mark.parametrize("name", GEOMETRIES)
def test_astra_text_reads_back_to_the_same_matrices(name, tmp_path):
    geometry = read_geometry(GEOMETRIES[name], "t")
    files, left_out = toolkit_files(geometry)
    assert (RTK_FILE in left_out) == (name == "tilted cone_vec")  # RTK's detector turns with the gantry
    (tmp_path / ASTRA_FILE).write_bytes(files[ASTRA_FILE])
    back = read_geometry(cone_vec(ASTRA_FILE), "t", tmp_path)
    for ours, theirs in zip(geometry.matrices, back.matrices):
        np.testing.assert_allclose(our_pixels(theirs), our_pixels(ours), atol=1e-9)
    leap = np.load(io.BytesIO(files[LEAP_FILE]))
    assert leap["sourcePositions"].dtype == np.float32 and int(leap["numAngles"]) == geometry.views


def test_skewed_pixels_leave_leap_out_naming_the_view():
    skewed = np.array([[1.0, 0.3, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ np.array(
        [[1200.0, 31.5, 0.0, 25200.0], [0.0, 23.5, -1200.0, 18800.0], [0.0, 1.0, 0.0, 800.0]])
    geometry = Geometry(np.stack([skewed]), (64, 48), (1.0, 1.0))
    files, left_out = toolkit_files(geometry)
    assert ASTRA_FILE in files and LEAP_FILE not in files
    assert "view 0: the detector's rows and columns are not perpendicular" in left_out[LEAP_FILE]


def test_export_geometry_writes_the_files_and_refuses_to_replace_them(tmp_path):
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(cube_scene_dict(GEOMETRIES["tilted cone_vec"])))
    command = [sys.executable, "-m", "xray_projector", "export-geometry", str(scene), "--out", str(tmp_path / "out")]
    first = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [ASTRA_FILE, LEAP_FILE]
    assert f"WARNING: {RTK_FILE} not written: geometry export: needs a circular or helical trajectory" in first.stderr
    again = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert again.returncode == 1 and "already exists" in again.stderr and "Traceback" not in again.stderr
    assert subprocess.run(command + ["--overwrite"], capture_output=True, text=True, timeout=300).returncode == 0
