"""The "rtk" geometry type (docs/scene-format.md) against RTK itself (itk-rtk, an optional test
dependency): a geometry built with RTK's ``AddProjection`` (every parameter non-zero, each
projection different) and written by RTK's own XML writer is read back to matrices that put
every world point on the pixel RTK's ``GetMatrix`` puts it on, with the source where RTK's
``GetSourcePosition`` says, through the frame change and row order documented there. A circular
sweep exported by ``fdk.write_rtk_geometry`` reads back to its own matrices, and a helical one,
read by RTK's own XML reader (which checks each written matrix against its parameters), gives
RTK's matrices that put points on our pixels.
"""

import numpy as np
import pytest

itk = pytest.importorskip("itk", reason="itk-rtk not installed (optional test dependency: pip install itk-rtk)")
try:
    from itk import RTK as rtk
except (ImportError, AttributeError) as exc:
    pytest.skip(f"itk is installed without RTK (pip install itk-rtk): {exc}", allow_module_level=True)

from xray_projector.compute import SceneError
from xray_projector.compute.geometry import Geometry, circular_angles, circular_matrices, source_position
from xray_projector.compute.loading import read_geometry
from xray_projector.compute.reconstruction.fdk import write_rtk_geometry

pytestmark = pytest.mark.filterwarnings("ignore:builtin type .* has no __module__ attribute:DeprecationWarning")

DETECTOR = (48, 36)
PIXEL = (1.5, 1.25)
ORIGIN = (-30.0, -25.0)  # mm of the RTK projection image's pixel (0, 0), off centre
# AddProjection(sid, sdd, gantry, projection offset x, y, out of plane, in plane, source offset x, y)
PROJECTIONS = [
    (800.0, 1200.0, 30.0, 3.0, -2.0, 7.0, 11.0, 5.0, -4.0),
    (790.0, 1180.0, 123.0, -1.5, 2.5, -4.0, 3.0, -2.0, 6.0),
    (805.0, 1210.0, 250.0, 0.0, 1.0, 2.0, -8.0, 1.0, 0.5),
]


def vnl(matrix) -> np.ndarray:
    return np.array(itk.array_from_vnl_matrix(matrix.GetVnlMatrix().as_matrix()))


def written_by_rtk(path):
    geometry = rtk.ThreeDCircularProjectionGeometry.New()
    for parameters in PROJECTIONS:
        geometry.AddProjection(*parameters)
    writer = rtk.ThreeDCircularProjectionGeometryXMLFileWriter.New()
    writer.SetFilename(str(path))
    writer.SetObject(geometry)
    writer.WriteFile()
    return geometry


def test_a_geometry_written_by_rtk_reads_back_to_rtks_own_matrices(tmp_path):
    theirs = written_by_rtk(tmp_path / "rtk.xml")
    ours = read_geometry({"type": "rtk", "file": "rtk.xml", "detector": list(DETECTOR), "pixel_size": list(PIXEL),
                          "detector_origin": list(ORIGIN)}, "t", tmp_path)
    assert ours.views == len(PROJECTIONS)
    np.testing.assert_allclose(ours.angles, [p[2] for p in PROJECTIONS])
    to_rtk = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # RTK (x, y, z) = ours (x, z, -y)
    points = np.random.default_rng(3).uniform(-60.0, 60.0, (40, 3))
    for k, matrix in enumerate(ours.matrices):
        source = np.array(theirs.GetSourcePosition(k))[:3] @ to_rtk  # RTK's homogeneous source, back to ours
        np.testing.assert_allclose(source_position(matrix), source, atol=1e-9)
        rtk_h = np.c_[points @ to_rtk.T, np.ones(len(points))] @ vnl(theirs.GetMatrix(k)).T
        detector_mm = rtk_h[:, :2] / rtk_h[:, 2:]
        column = (detector_mm[:, 0] - ORIGIN[0]) / PIXEL[0]
        rtk_row = (detector_mm[:, 1] - ORIGIN[1]) / PIXEL[1]
        h = np.c_[points, np.ones(len(points))] @ matrix.T
        assert np.all(h[:, 2] > 0)  # in front of the source
        np.testing.assert_allclose(h[:, 0] / h[:, 2], column, atol=1e-8)
        np.testing.assert_allclose(h[:, 1] / h[:, 2], DETECTOR[1] - 1 - rtk_row, atol=1e-8)


def test_our_rtk_export_of_a_circular_sweep_reads_back_to_its_matrices(tmp_path):
    angles = circular_angles(7, 20.0, 200.0)
    matrices = circular_matrices(800.0, 1200.0, DETECTOR, PIXEL, angles, (0.5, -0.25))
    write_rtk_geometry(tmp_path / "sweep.xml", Geometry(matrices, DETECTOR, PIXEL, None, angles))
    back = read_geometry({"type": "rtk", "file": "sweep.xml", "detector": list(DETECTOR),
                          "pixel_size": list(PIXEL)}, "t", tmp_path)
    for ours, theirs in zip(matrices, back.matrices):
        scale = np.linalg.norm(theirs[2, :3]) / np.linalg.norm(ours[2, :3])
        np.testing.assert_allclose(theirs / scale, ours, rtol=0, atol=1e-9 * np.abs(ours).max())


def test_a_matrix_that_disagrees_with_its_parameters_is_refused_naming_the_projection(tmp_path):
    written_by_rtk(tmp_path / "rtk.xml")
    text = (tmp_path / "rtk.xml").read_text()
    (tmp_path / "rtk.xml").write_text(text.replace("<GantryAngle>123</GantryAngle>", "<GantryAngle>124</GantryAngle>"))
    with pytest.raises(SceneError, match="rtk.xml projection 1: its <Matrix> disagrees with its parameters"):
        read_geometry({"type": "rtk", "file": "rtk.xml", "detector": list(DETECTOR), "pixel_size": list(PIXEL)},
                      "scene.json: geometry", tmp_path)


def test_a_helical_export_is_read_by_rtk_to_our_matrices(tmp_path):
    helix = read_geometry({"type": "helical", "sid": 800.0, "sdd": 1200.0, "detector": list(DETECTOR),
                           "pixel_size": list(PIXEL), "views": 9, "start_angle": 15.0, "arc": 720.0,
                           "table_feed": 36.0, "start_z": -20.0, "principal_point_offset": [0.5, -1.5]}, "t")
    write_rtk_geometry(tmp_path / "helix.xml", helix)
    reader = rtk.ThreeDCircularProjectionGeometryXMLFileReader.New()
    reader.SetFilename(str(tmp_path / "helix.xml"))
    reader.GenerateOutputInformation()
    theirs = reader.GetOutputObject()
    to_rtk = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    origin = (-(DETECTOR[0] - 1) / 2 * PIXEL[0], -(DETECTOR[1] - 1) / 2 * PIXEL[1])  # fdk.rtk_projection_origin
    points = np.random.default_rng(4).uniform(-60.0, 60.0, (40, 3))
    for k, matrix in enumerate(helix.matrices):
        source = np.array(theirs.GetSourcePosition(k))[:3] @ to_rtk
        np.testing.assert_allclose(source_position(matrix), source, atol=1e-6)
        rtk_h = np.c_[points @ to_rtk.T, np.ones(len(points))] @ vnl(theirs.GetMatrix(k)).T
        detector_mm = rtk_h[:, :2] / rtk_h[:, 2:]
        h = np.c_[points, np.ones(len(points))] @ matrix.T
        np.testing.assert_allclose(h[:, 0] / h[:, 2], (detector_mm[:, 0] - origin[0]) / PIXEL[0], atol=1e-6)
        np.testing.assert_allclose(h[:, 1] / h[:, 2], DETECTOR[1] - 1 - (detector_mm[:, 1] - origin[1]) / PIXEL[1],
                                   atol=1e-6)
    back = read_geometry({"type": "rtk", "file": "helix.xml", "detector": list(DETECTOR), "pixel_size": list(PIXEL)},
                         "t", tmp_path)
    for ours, read in zip(helix.matrices, back.matrices):
        np.testing.assert_allclose(read / np.linalg.norm(read[2, :3]), ours / np.linalg.norm(ours[2, :3]), atol=1e-9)
