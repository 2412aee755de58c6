"""CT volumes, label passes, helical sweeps onto a cylindrical detector, DICOM and toolkit files in
the real Blender 4.3.2 (tests/real_blender/new_features_in_blender.py builds the scenes there).

The truths are closed forms along rays worked out here from Blender's own numbers: the camera
frame (``view_frame``) and the objects' world matrices for F12, the helix and the cylinder of the
geometry's definition (compute/geometry.py's docstring) for the sweep. The files are read with
this machine's OpenEXR and pydicom packages.
"""

from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

import analytic  # tests/, on sys.path by tests/conftest.py
from xray_projector.compute.io.output import read_exr

from real_blender_env import output  # tests/real_blender, on sys.path by conftest.py
from test_real_engine import frame_rays

SCRIPT = "/repo/tests/real_blender/new_features_in_blender.py"
SHAPE = (10, 8, 6)
CHORD_ATOL_MM = 2e-3  # float32 rays and sums against float64 chords


def placed_box_chord(source, directions, matrix, low, high):
    """Chords of the box ``low..high`` of a local frame that ``matrix`` (4 x 4) maps to world mm.

    The ray is taken into the local frame without renormalising, so its parameter stays world mm."""
    inverse = np.linalg.inv(np.asarray(matrix))
    return analytic.box_chord(inverse[:3, :3] @ source + inverse[:3, 3], directions @ inverse[:3, :3].T, low, high)


def read_passes(path) -> tuple[dict, dict]:
    """A multilayer EXR's passes of its view layer ({pass: (H, W)}, row 0 the top) and its header."""
    with OpenEXR.File(str(path), separate_channels=True) as exr:  # closing it empties its dicts
        (part,) = exr.parts  # Blender writes one part holding every pass
        passes = {name.split(".")[1]: np.array(channel.pixels) for name, channel in part.channels.items()
                  if name.split(".")[-1] in ("X", "R")}
        header = dict(part.header)
    return passes, header


def test_f12_projects_a_volume_empty_with_an_implant_and_its_label_passes(blender, work):
    out = work / "volume"
    out.host.mkdir()
    np.save(out.host / "ct.npy", np.full(SHAPE, 0.02, dtype=np.float32))  # the scene's CT_MU, uniform
    result = blender.python(SCRIPT, ["volume", out.inside, f"{out.inside}/ct.npy"], timeout=300)
    assert result.returncode == 0, output(result)
    truth = json.loads((out.host / "scene.json").read_text())
    result = blender.run(["-b", f"{out.inside}/volume.blend", "-E", "XRAY_PROJECTOR", "-f", "1"], timeout=300)
    assert result.returncode == 0, output(result)
    passes, header = read_passes(out.host / "frames" / "xray_001.exr")

    width, height = truth["size"]
    source = np.array(truth["source_mm"])
    rays = frame_rays(truth, width, height)
    voxel = np.array(truth["voxel_mm"])
    ct_box = placed_box_chord(source, rays, truth["ct_matrix"], -0.5 * voxel, (np.array(SHAPE) - 0.5) * voxel)
    half = truth["cube_half_m"]
    cube = placed_box_chord(source, rays, truth["cube_matrix_mm"], [-half] * 3, [half] * 3)
    assert (cube > 10.0).sum() > 5 and (ct_box - cube > 40.0).sum() > 30  # both really in view
    assert np.all(cube <= ct_box + 1e-9)  # the implant lies inside the volume's box
    expected = truth["cube_mu"] * cube + truth["ct_mu"] * (ct_box - cube)
    assert passes["Line Integral"].shape == (height, width)
    np.testing.assert_allclose(passes["Line Integral"], expected, atol=truth["cube_mu"] * CHORD_ATOL_MM, rtol=1e-5)

    assert header["X-ray Labels"] == "1 CT, 2 Implant"
    paths = {"CT": ct_box - cube, "Implant": cube}
    for name, chord in paths.items():
        np.testing.assert_allclose(passes[f"Object Path Length {name}"], chord, atol=CHORD_ATOL_MM, rtol=1e-5)
    # a few pixels of each label: air, the CT's longest path, the implant's (clear of ties)
    label = np.where(cube > ct_box - cube, 2.0, np.where(ct_box > 0, 1.0, 0.0))
    clear = (np.abs(ct_box - 2 * cube) > 1.0) | (ct_box == 0.0)
    for number in (0.0, 1.0, 2.0):
        where = np.argwhere(clear & (label == number))[:5]
        assert len(where) > 0, number
        assert [passes["Label"][j, i] for j, i in where] == [number] * len(where), number


def helix_rays(helix: dict, view: int):
    """The source (mm) and unit rays (H, W, 3) of one view onto the cylinder of the geometry's
    definition: column i at the fan angle (i - u0) du / R on a cylinder whose axis, parallel to the
    detector's v axis (-z), lies R in front of the detector centre; views arc / views apart,
    raised by pitch * H * dv * sid / sdd per turn."""
    width, height = helix["detector"]
    du = dv = helix["pixel_mm"]
    sid, sdd, radius = helix["sid"], helix["sdd"], helix["detector_radius"]
    degrees = view * helix["arc"] / helix["views"]
    angle = np.radians(degrees)
    z = helix["start_z"] + helix["pitch"] * height * dv * sid / sdd * degrees / 360.0
    u_axis, normal = np.array([np.cos(angle), np.sin(angle), 0.0]), np.array([-np.sin(angle), np.cos(angle), 0.0])
    source = np.array([sid * np.sin(angle), -sid * np.cos(angle), z])
    axis_point = source + (sdd - radius) * normal
    gamma = (np.arange(width) - (width - 1) / 2) * du / radius
    rows = (np.arange(height) - (height - 1) / 2) * dv
    pixels = (axis_point + radius * (np.sin(gamma)[None, :, None] * u_axis + np.cos(gamma)[None, :, None] * normal)
              - rows[:, None, None] * np.array([0.0, 0.0, 1.0]))
    directions = pixels - source
    return source, directions / np.linalg.norm(directions, axis=-1, keepdims=True)


def sphere_truth(report: dict) -> tuple[np.ndarray, np.ndarray]:
    """The line integral's bounds per view (V, H, W): the chords of the sphere shrunk and grown by
    the tessellation's tolerance."""
    bounds = []
    for view in range(report["helix"]["views"]):
        source, rays = helix_rays(report["helix"], view)
        bounds.append([report["mu"] * analytic.sphere_chord(source, rays, report["sphere_mm"], report["radius_mm"] + d)
                       for d in (-report["tolerance_mm"], report["tolerance_mm"])])
    return tuple(np.array(bounds).transpose(1, 0, 2, 3))


def test_the_sweep_operator_writes_a_curved_helix_with_dicom_and_toolkit_files(blender, work):
    out = work / "sweep"
    out.host.mkdir()
    pydicom = pytest.importorskip("pydicom", reason="pydicom (requirements.txt) is not installed in .venv")
    # what a user does to give Blender's Python pydicom (pure Python, not bundled in the zip)
    site = Path(pydicom.__file__).parent.parent
    for folder in [site / "pydicom", *site.glob(f"pydicom-{pydicom.__version__}.dist-info")]:  # it reads its metadata
        shutil.copytree(folder, out.host / "pylib" / folder.name)
    result = blender.python(SCRIPT, ["sweep", out.inside, f"{out.inside}/pylib"], timeout=300)
    assert result.returncode == 0, output(result)
    report = json.loads((out.host / "scene.json").read_text())
    assert report["operator"] == ["FINISHED"], report
    helix, files = report["helix"], out.host / "files"
    low, high = sphere_truth(report)
    assert (low > 0.5).sum() > 4 * helix["views"]  # the sphere is in every view
    rendered = np.stack([read_exr(files / f"view_{k:04d}.exr")[0]["line_integral"] for k in range(helix["views"])])
    slack = report["mu"] * CHORD_ATOL_MM
    assert np.all(rendered >= low - slack) and np.all(rendered <= high + slack), np.abs(rendered - low).max()

    assert report["refused"].count("\n") == 0 and '"DICOM" (Output panel) is for flat detectors' in report["refused"]
    assert report["not_rendered"], report  # refused before a view was rendered
    assert not (files / "projections.dcm").exists()

    assert "DICOM output needs pydicom" in report["without_pydicom"], report
    assert report["flat_operator"] == ["FINISHED"], report
    flat = out.host / "flat"
    ds = pydicom.dcmread(flat / "projections.dcm")
    assert int(ds.NumberOfFrames) == helix["views"]
    assert float(ds.DistanceSourceToDetector) == helix["sdd"] and float(ds.DistanceSourceToPatient) == helix["sid"]
    assert [float(v) for v in ds.ImagerPixelSpacing] == [helix["pixel_mm"]] * 2
    values = ds.pixel_array * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
    flat_exr = np.stack([read_exr(flat / f"view_{k:04d}.exr")[0]["line_integral"] for k in range(helix["views"])])
    assert flat_exr.max() > 0.5 and np.abs(values - flat_exr).max() <= float(ds.RescaleSlope) / 2 + 1e-6

    rtk = ElementTree.parse(files / "rtk_geometry.xml").getroot()
    assert float(rtk.findtext("RadiusCylindricalDetector")) == helix["detector_radius"]
    assert float(rtk.findtext("SourceToIsocenterDistance")) == helix["sid"]
    angles = [float(p.findtext("GantryAngle")) for p in rtk.iter("Projection")]
    assert angles == pytest.approx([k * helix["arc"] / helix["views"] for k in range(helix["views"])], abs=1e-9)
    assert (files / "geometry.json").is_file()
    assert not (files / "astra_cone_vec.txt").exists()  # ASTRA's cone_vec describes flat detectors only
