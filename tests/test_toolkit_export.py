"""Geometry for reconstruction toolkits (compute/reconstruction/toolkits.py, ``export-geometry``):
every exported view puts world points on the pixel our matrix puts them on, by each toolkit's
own definition of its parameters (LEAP's ``set_modularbeam`` docstring: ``s(x)``, ``t(x)``
with ``n = u x v``; TIGRE's ``computeDeltas_Siddon``, ``eulerZYZ`` and ``kernelPixelDetector``
(Common/CUDA/Siddon_projection.cu) with its Python wrapper's [z, y, x] and [v, u] orders
(cuda_interface/_types.pxd); CIL's pixel placement as its ASTRA plugin builds it
(convert_geometry_to_astra_vec_3D.py: ``Rz(-theta)`` of the system, ``top`` panels with ``-y``);
ASTRA's ``cone_vec`` read back by our reader, RTK's XML by RTK itself in tests/test_rtk.py and
tests/test_rtk_geometry.py). LEAP, TIGRE and CIL do not install here (no wheels on PyPI; TIGRE's
name there is another project), so no reconstruction runs with them; ASTRA's 2D CPU algorithms
reconstruct in tests/test_astra_reconstruction.py.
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
from xray_projector.compute.reconstruction.toolkits import (ASTRA_FILE, CIL_FILE, LEAP_FILE, RTK_FILE, TIGRE_FILE,
                                                            cil_geometry, leap_modular_beam, tigre_geometry,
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
    assert ASTRA_FILE in files and not {LEAP_FILE, TIGRE_FILE, CIL_FILE} & set(files)
    for name in (LEAP_FILE, TIGRE_FILE, CIL_FILE):
        assert "view 0: the detector's rows and columns are not perpendicular" in left_out[name]


def test_export_geometry_writes_the_files_and_refuses_to_replace_them(tmp_path):
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(cube_scene_dict(GEOMETRIES["tilted cone_vec"])))
    command = [sys.executable, "-m", "xray_projector", "export-geometry", str(scene), "--out", str(tmp_path / "out")]
    first = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted([ASTRA_FILE, CIL_FILE, LEAP_FILE, TIGRE_FILE])
    assert f"WARNING: {RTK_FILE} not written: geometry export: needs a circular or helical trajectory" in first.stderr
    again = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert again.returncode == 1 and "already exists" in again.stderr and "Traceback" not in again.stderr
    assert subprocess.run(command + ["--overwrite"], capture_output=True, text=True, timeout=300).returncode == 0


# 1e-9 of the source-to-detector distance, in mm on the detector
MM_TOLERANCE = 1e-9 * 1200.0


def line_meets_plane(source, points, plane_point, normal) -> np.ndarray:
    """Where the lines from ``source`` through ``points`` meet the plane."""
    t = ((plane_point - source) @ normal) / ((points - source) @ normal)
    return source + t[:, None] * (points - source)


def tigre_rotation(alpha, theta, psi) -> np.ndarray:
    """TIGRE's eulerZYZ, entry by entry as Siddon_projection.cu writes it."""
    ca, sa, ct, st, cp, sp = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta), np.cos(psi), np.sin(psi)
    return np.array([[ca * ct * cp - sa * sp, -ca * ct * sp - sa * cp, ca * st],
                     [sa * ct * cp + ca * sp, -sa * ct * sp + ca * cp, sa * st],
                     [-st * cp, st * sp, ct]])


def tigre_pixels(tigre: dict, view: int) -> np.ndarray:
    """(column, row) in TIGRE's projection image of POINTS: a pixel (row r, column c) of the
    Python projections lies at ``R (DSO - DSD, dU (c - nU/2 + 0.5) + offU, dV (r - nV/2 + 0.5) +
    offV) - offOrigin`` in the image-centred frame, the source at ``R (DSO, 0, 0) - offOrigin``
    (kernelPixelDetector's ``pixelV = nV - v - 1`` with computeDeltas_Siddon's top-corner origin
    and ``-dV`` step); Python gives [z, y, x], [v, u] and rotDetector [yaw, pitch, roll]."""
    dsd, dso = tigre["DSD"][view], tigre["DSO"][view]
    n_v, n_u = tigre["nDetector"]
    d_v, d_u = tigre["dDetector"]
    off_v, off_u = tigre["offDetector"][view]
    assert tigre["rotDetector"][view] == [0.0, 0.0, 0.0] and tigre["COR"][view] == 0.0
    rotation = tigre_rotation(*tigre["angles"][view])
    shift = -np.array(tigre["offOrigin"][view])[::-1]  # x, y, z
    source = rotation @ np.array([dso, 0.0, 0.0]) + shift
    corner = rotation @ np.array([dso - dsd, -d_u * (n_u / 2 - 0.5) + off_u, -d_v * (n_v / 2 - 0.5) + off_v]) + shift
    step_u, step_v = rotation @ np.array([0.0, d_u, 0.0]), rotation @ np.array([0.0, 0.0, d_v])
    hits = line_meets_plane(source, POINTS, corner, rotation[:, 0]) - corner
    return np.c_[hits @ step_u / d_u**2, hits @ step_v / d_v**2]


@pytest.mark.parametrize("name", GEOMETRIES)
def test_tigre_geometry_puts_points_on_our_pixels_by_tigres_kernel(name):
    geometry = read_geometry(GEOMETRIES[name], "t")
    tigre = json.loads(toolkit_files(geometry)[0][TIGRE_FILE])
    assert tigre["nDetector"] == [DETECTOR[1], DETECTOR[0]] and np.allclose(tigre["dDetector"], PIXEL[::-1])
    for k, matrix in enumerate(geometry.matrices):
        column, row = tigre_pixels(tigre, k).T
        ours = our_pixels(matrix)
        np.testing.assert_allclose(column * PIXEL[0], ours[:, 0] * PIXEL[0], rtol=0, atol=MM_TOLERANCE)
        # TIGRE's row 0 is the bottom one: our rows reversed
        np.testing.assert_allclose((DETECTOR[1] - 1 - row) * PIXEL[1], ours[:, 1] * PIXEL[1], rtol=0, atol=MM_TOLERANCE)


def test_tigre_geometry_of_a_circular_sweep_is_the_textbook_one():
    geometry = read_geometry(GEOMETRIES["circular"], "t")
    tigre = tigre_geometry(geometry)
    np.testing.assert_allclose(tigre["DSO"], 800.0, rtol=1e-12)
    np.testing.assert_allclose(tigre["DSD"], 1200.0, rtol=1e-12)
    np.testing.assert_allclose(tigre["offOrigin"], 0.0, atol=1e-9)
    # principal point 1.5 columns right of the centre and 2 rows up: the detector centre lies
    # 1.5 * 1.5 mm to -u and 2 * 1.25 mm down (TIGRE's -v)
    np.testing.assert_allclose(tigre["offDetector"], [[-2.5, -2.25]] * geometry.views, atol=1e-9)
    # TIGRE's source starts on +x (ours on -y) and turns with alpha about +z, as ours does
    expected = np.angle(np.exp(1j * (np.radians(geometry.angles) - np.pi / 2)))
    np.testing.assert_allclose(np.array(tigre["angles"]), np.c_[expected, np.zeros((geometry.views, 2))], atol=1e-12)


def cil_pixels(system: dict, panel: dict, view: int | None = None, angle_deg: float = 0.0) -> np.ndarray:
    """(horizontal, vertical) indices of POINTS in CIL's panel: the system of view ``view``
    (Cone3D_Flex) or, turned by ``Rz(-angle)``, the Cone3D one; pixel (h, k) of a ``top-left``
    panel at ``detector + (h - (Nh-1)/2) px x - (k - (Nv-1)/2) py y``."""
    def vector(name):
        return np.array(system[name + "_set"][view] if view is not None else system[name])

    a = np.radians(-angle_deg)
    turn = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    source, detector = turn @ vector("source_position"), turn @ vector("detector_position")
    x, y = turn @ vector("detector_direction_x"), turn @ vector("detector_direction_y")
    assert panel["origin"] == "top-left"
    (n_h, n_v), (p_h, p_v) = panel["num_pixels"], panel["pixel_size"]
    hits = line_meets_plane(source, POINTS, detector, np.cross(x, y)) - detector
    return np.c_[hits @ x / p_h + (n_h - 1) / 2, -(hits @ y) / p_v + (n_v - 1) / 2]


@pytest.mark.parametrize("name", GEOMETRIES)
def test_cil_geometry_puts_points_on_our_pixels_by_cils_definition(name):
    geometry = read_geometry(GEOMETRIES[name], "t")
    cil = json.loads(toolkit_files(geometry)[0][CIL_FILE])
    assert ("cone3d" in cil) == (name == "circular")  # a helix or a tilted detector is no one system turned
    for k, matrix in enumerate(geometry.matrices):
        pixel_mm = np.array(PIXEL)
        np.testing.assert_allclose(cil_pixels(cil["cone3d_flex"]["system"], cil["panel"], view=k) * pixel_mm,
                                   our_pixels(matrix) * pixel_mm, rtol=0, atol=MM_TOLERANCE)
        if "cone3d" in cil:
            turned = cil_pixels(cil["cone3d"]["system"], cil["panel"], angle_deg=cil["cone3d"]["angles"][k])
            np.testing.assert_allclose(turned * pixel_mm, our_pixels(matrix) * pixel_mm, rtol=0, atol=MM_TOLERANCE)


def test_cil_cone3d_of_a_circular_sweep_starts_on_minus_y_and_negates_the_angles():
    geometry = read_geometry(GEOMETRIES["circular"], "t")
    cone3d = cil_geometry(geometry)["cone3d"]
    np.testing.assert_allclose(cone3d["system"]["source_position"], [0.0, -800.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(cone3d["system"]["detector_position"], [-2.25, 400.0, -2.5], atol=1e-9)
    np.testing.assert_allclose(cone3d["system"]["detector_direction_y"], [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(cone3d["angles"], -geometry.angles, atol=1e-12)
