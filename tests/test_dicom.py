"""DICOM output (compute/io/dicom.py, the CLI's ``dicom``): a multi-frame XA file read back with
pydicom holds the acquisition geometry in the standard tags (against the scene's own sid, sdd,
pixel pitch and angles), the pixels within half a rescale step of the images, and the exact 3x4
matrices, times and view indices in the private block.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

# pinned in requirements.txt; absent in the Debian 13 root of tools/test_pocl6.sh (its python3-pydicom is 2.4)
pydicom = pytest.importorskip("pydicom", reason="pydicom is not installed (pip install pydicom==3.0.2)")

from analytic import circular_geometry, cube_scene_dict
from xray_projector.compute.io.dicom import PRIVATE_CREATOR, XA_SOP_CLASS, read_private_geometry, write_dicom
from xray_projector.compute.io.output import read_exr
from xray_projector.compute.loading import read_geometry


def helical_geometry():
    return read_geometry({"type": "helical", "sid": 750.0, "sdd": 1150.0, "detector": [40, 30],
                          "pixel_size": [1.5, 1.25], "views": 6, "start_angle": 170.0, "arc": 720.0,
                          "table_feed": 30.0, "times": [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]}, "t")


def test_an_xa_file_holds_the_geometry_in_standard_tags_and_the_matrices_exactly(tmp_path):
    geometry = helical_geometry()
    images = np.random.default_rng(5).uniform(-0.2, 4.0, (6, 30, 40)).astype(np.float32)
    write_dicom(tmp_path / "sweep.dcm", geometry, images, frame_time_ms=40.0)
    ds = pydicom.dcmread(tmp_path / "sweep.dcm")
    assert ds.SOPClassUID == XA_SOP_CLASS and ds.Modality == "XA" and ds.file_meta.MediaStorageSOPClassUID == XA_SOP_CLASS
    assert (int(ds.NumberOfFrames), ds.Rows, ds.Columns) == (6, 30, 40)
    assert float(ds.DistanceSourceToDetector) == pytest.approx(1150.0)
    assert float(ds.DistanceSourceToPatient) == pytest.approx(750.0)
    assert [float(x) for x in ds.ImagerPixelSpacing] == [1.25, 1.5]  # row spacing, then column spacing
    assert float(ds.FrameTime) == 40.0 and ds.FrameIncrementPointer == pydicom.tag.Tag("FrameTime")
    assert float(ds.PositionerPrimaryAngle) == pytest.approx(170.0) and ds.PositionerMotion == "DYNAMIC"
    np.testing.assert_allclose([float(x) for x in ds.PositionerPrimaryAngleIncrement], 120.0 * np.arange(6))
    assert ds.PixelIntensityRelationship == "LOG" and ds.PixelIntensityRelationshipSign == -1
    slope, intercept = float(ds.RescaleSlope), float(ds.RescaleIntercept)
    values = ds.pixel_array * slope + intercept
    assert values.shape == (6, 30, 40) and slope <= (images.max() - images.min()) / 65535 * (1 + 1e-6)
    assert np.abs(values - images).max() <= 0.5 * slope * (1 + 1e-6)
    private = read_private_geometry(ds)
    np.testing.assert_array_equal(private["matrices"], geometry.matrices)
    np.testing.assert_array_equal(private["times"], geometry.times)
    assert list(private["views"]) == list(range(6)) and private["output"] == "line_integral"
    assert ds.private_block(0x0009, PRIVATE_CREATOR)[0x00].VR == "OD"
    assert "matrix" in json.loads(private["conventions"])


def test_a_wider_angle_than_dicoms_range_is_wrapped_into_it(tmp_path):
    geometry = read_geometry({"type": "circular", "sid": 800.0, "sdd": 1200.0, "detector": [8, 6],
                              "pixel_size": [1.0, 1.0], "start_angle": 300.0}, "t")
    write_dicom(tmp_path / "one.dcm", geometry, np.zeros((1, 6, 8)))
    ds = pydicom.dcmread(tmp_path / "one.dcm")
    assert float(ds.PositionerPrimaryAngle) == pytest.approx(-60.0) and ds.PositionerMotion == "STATIC"
    assert float(ds.RescaleSlope) == 1.0 and not ds.pixel_array.any()


def cli(*args):
    return subprocess.run([sys.executable, "-m", "xray_projector", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def test_the_dicom_command_converts_a_render_folder(tmp_path):
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(cube_scene_dict(circular_geometry(detector=(32, 24), pixel_size=(4.0, 4.0), views=4))))
    rendered = cli("render", scene, "--out", tmp_path / "out", "--views", "1:3", "--no-preview",
                   "--outputs", "line_integral,intensity")
    assert rendered.returncode == 0, rendered.stderr
    done = cli("dicom", tmp_path / "out", "--out", tmp_path / "sweep.dcm", "--channel", "intensity")
    assert done.returncode == 0, done.stderr
    ds = pydicom.dcmread(tmp_path / "sweep.dcm")
    private = read_private_geometry(ds)
    assert list(private["views"]) == [1, 2] and ds.PixelIntensityRelationship == "LIN"
    for frame, view in enumerate((1, 2)):
        channels, header = read_exr(tmp_path / "out" / f"view_{view:04d}.exr")
        np.testing.assert_array_equal(private["matrices"][frame], header["projection_matrix"])
        values = ds.pixel_array[frame] * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
        assert np.abs(values - channels["intensity"]).max() <= 0.5 * float(ds.RescaleSlope) * (1 + 1e-6)
    assert float(ds.PositionerPrimaryAngleIncrement[1]) == pytest.approx(90.0)
    again = cli("dicom", tmp_path / "out", "--out", tmp_path / "sweep.dcm")
    assert again.returncode == 1 and "already exists" in again.stderr and "Traceback" not in again.stderr
    missing = cli("dicom", tmp_path / "out", "--out", tmp_path / "other.dcm", "--channel", "counts")
    assert missing.returncode == 1 and "has no channel 'counts'" in missing.stderr
    empty = cli("dicom", tmp_path, "--out", tmp_path / "other.dcm")
    assert empty.returncode == 1 and "not a finished render folder" in empty.stderr
