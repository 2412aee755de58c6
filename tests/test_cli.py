"""The command line (compute/cli.py), run as ``python -m xray_projector`` in a subprocess.

User errors must give one ``xray_projector: error: ...`` line naming the field
or object at fault, a non-zero exit code, no traceback and no output files.
"""

from __future__ import annotations

import copy
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import xray_projector
from xray_projector.compute import cli
from xray_projector.compute.opencl import device as device_module
from xray_projector.compute.errors import DeviceError
from xray_projector.compute.io.folder import RECORD_NAME
from xray_projector.compute.io.output import read_exr

from analytic import circular_geometry, cube_scene_dict
from test_output import decode_png

BASE_SCENE = cube_scene_dict(circular_geometry(detector=(32, 24), pixel_size=(4.0, 4.0), views=2))


def run_cli(*args, cwd=None, env=None, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "xray_projector", *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def write_scene(folder: Path, scene, name="scene.json") -> Path:
    path = folder / name
    path.write_text(scene if isinstance(scene, str) else json.dumps(scene))  # json.dumps writes NaN as NaN
    return path


def assert_user_error(result, *fragments, code=2):
    assert result.returncode == code, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr, result.stderr
    assert "xray_projector: error: " in result.stderr, result.stderr
    message = result.stderr.split("xray_projector: error: ", 1)[1]
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def _missing_geometry(scene):
    del scene["geometry"]


def _unknown_material(scene):
    scene["objects"][0]["material"] = "unobtainium"


def _nan_coordinate(scene):
    scene["objects"][0]["vertices"][3][1] = math.nan


def _open_mesh(scene):
    scene["objects"][0]["triangles"] = scene["objects"][0]["triangles"][:-1]


def _empty_scene(scene):
    scene["objects"] = []


def _bad_detector(scene):
    scene["geometry"]["detector"] = [32]


@pytest.mark.parametrize(
    "edit, fragments",
    [
        ("malformed", ["scene.json", "not valid JSON", "line 1"]),
        (_missing_geometry, ["missing field 'geometry'"]),
        (_unknown_material, ["object 'cube'", "unknown material 'unobtainium'", "water"]),
        (_nan_coordinate, ["object 'cube'", "'vertices'", "row 3", "not finite"]),
        (_open_mesh, ["object 'cube'", "not closed"]),
        (_empty_scene, ["'objects' is empty"]),
        (_bad_detector, ["geometry", "'detector'"]),
    ],
    ids=["malformed-json", "missing-field", "unknown-material", "nan-coordinate", "open-mesh", "empty-scene", "bad-detector"],
)
def test_scene_errors_exit_2_name_the_fault_and_write_nothing(tmp_path, edit, fragments):
    if edit == "malformed":
        scene = '{"format": "xray-projector-scene", "version": 1, "materials": {'
    else:
        scene = copy.deepcopy(BASE_SCENE)
        edit(scene)
    path = write_scene(tmp_path, scene)
    out = tmp_path / "out"
    result = run_cli("render", path, "--out", out)
    assert_user_error(result, *fragments, code=2)
    assert not out.exists()


def test_missing_scene_file(tmp_path):
    result = run_cli("render", tmp_path / "nope.json", "--out", tmp_path / "out")
    assert_user_error(result, "nope.json", "cannot read scene file", code=2)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "option, fragments",
    [
        (["--views", "5:9"], ["--views", "views 0 to 1"]),
        (["--views", "a:b"], ["--views", "integers"]),
        (["--outputs", "line_integral,colour"], ["--outputs", "'colour'", "path_length"]),
    ],
)
def test_bad_options_exit_2(tmp_path, option, fragments):
    path = write_scene(tmp_path, BASE_SCENE)
    result = run_cli("render", path, "--out", tmp_path / "out", *option)
    assert_user_error(result, *fragments, code=2)
    assert not (tmp_path / "out").exists()


def test_argparse_errors_exit_2_without_traceback(tmp_path):
    result = run_cli("render", "scene.json", cwd=tmp_path)  # --out missing
    assert result.returncode == 2
    assert "--out" in result.stderr and "Traceback" not in result.stderr
    result = run_cli(cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    result = run_cli("render", "s.json", "--out", "o", "--strategy", "fastest", cwd=tmp_path)
    assert result.returncode == 2 and "fastest" in result.stderr
    assert sorted(os.listdir(tmp_path)) == []


def test_version():
    result = run_cli("--version")
    assert result.returncode == 0
    assert result.stdout.strip() == f"xray_projector {xray_projector.__version__}"


def test_unwritable_output_folder_exits_1_and_writes_nothing(tmp_path):
    path = write_scene(tmp_path, BASE_SCENE)
    blocker = tmp_path / "blocker"
    blocker.write_text("a file, not a folder")
    result = run_cli("render", path, "--out", blocker / "out")
    assert_user_error(result, "cannot create output folder", "blocker", "is not a folder", code=1)
    assert blocker.read_text() == "a file, not a folder"
    assert sorted(os.listdir(tmp_path)) == ["blocker", "scene.json"]


def test_existing_files_are_kept_without_overwrite(tmp_path):
    path = write_scene(tmp_path, BASE_SCENE)
    out = tmp_path / "out"
    out.mkdir()
    (out / "view_0001.exr").write_text("precious")
    result = run_cli("render", path, "--out", out)
    assert_user_error(result, "view_0001.exr", "already exists", "--overwrite", code=1)
    assert os.listdir(out) == ["view_0001.exr"]
    assert (out / "view_0001.exr").read_text() == "precious"


def test_unknown_device_exits_1_and_writes_nothing(tmp_path):
    path = write_scene(tmp_path, BASE_SCENE)
    result = run_cli("render", path, "--out", tmp_path / "out", "--device", "no-such-device-anywhere")
    assert_user_error(result, "no-such-device-anywhere", code=1)
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- devices


def test_devices_lists_the_opencl_devices():
    result = run_cli("devices")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert lines[0].split()[:3] == ["SPEC", "PLATFORM", "DEVICE"]
    assert any(line.startswith("0:0 ") for line in lines[1:]), result.stdout
    assert "--device" in result.stderr


def test_devices_without_opencl_says_what_to_install(monkeypatch, capsys):
    def no_platform():
        raise DeviceError(device_module.INSTALL_HINT)

    monkeypatch.setattr(device_module, "list_devices", no_platform)
    assert cli.main(["devices"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("xray_projector: error: ")
    assert "pip install pocl-binary-distribution" in err and "GPU driver" in err

    monkeypatch.setattr(device_module, "list_devices", lambda: [])
    assert cli.main(["devices"]) == 1
    err = capsys.readouterr().err
    assert "OpenCL ICD" in err and "pip install pocl-binary-distribution" in err


def test_devices_table_from_device_info(monkeypatch, capsys):
    entries = [
        device_module.DeviceInfo("0:0", "Fake Platform", "Fake GPU", "GPU", True, 8192),
        device_module.DeviceInfo("1:0", "Other", "Slow CPU", "CPU", False, 1024),
    ]
    monkeypatch.setattr(device_module, "list_devices", lambda: entries)
    assert cli.main(["devices"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[1].split()[:4] == ["0:0", "Fake", "Platform", "Fake"]
    assert "8192 MiB" in out[1] and "no" in out[2].split()


def test_parse_views():
    assert cli.parse_views(None, 4) == [0, 1, 2, 3]
    assert cli.parse_views("1:3", 4) == [1, 2]
    assert cli.parse_views("2:", 4) == [2, 3]
    assert cli.parse_views(":1", 4) == [0]
    assert cli.parse_views("0:4:2", 4) == [0, 2]
    assert cli.parse_views("3", 4) == [3]
    assert cli.parse_views("-1", 4) == [3]
    for bad in ("4", "2:2", "0:9", "x", "1:2:0", "1:2:3:4"):
        with pytest.raises(cli.UsageError):
            cli.parse_views(bad, 4)


# --------------------------------------------------------------------------- end to end (needs compute/rendering.py)


def test_render_end_to_end(tmp_path):
    from xray_projector.compute.shapes.primitives import icosphere

    vertices, triangles = icosphere((15.0, 0.0, 10.0), 20.0, 3)  # off centre: orientation shows
    scene = copy.deepcopy(BASE_SCENE)
    scene["objects"] = [
        {"name": "ball", "material": "water", "vertices": vertices.tolist(), "triangles": np.asarray(triangles).tolist()}
    ]
    scene["i0"] = 1000.0
    path = write_scene(tmp_path, scene)
    out = tmp_path / "out"
    result = run_cli("render", path, "--out", out, "--outputs", "line_integral,intensity,path_length")
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    assert "rendering view 2/2" in result.stderr
    assert sorted(os.listdir(out)) == [RECORD_NAME, "geometry.json", "preview_0000.png", "preview_0001.png",
                                       "view_0000.exr", "view_0001.exr"]

    mu = 0.01929
    # Centre (15, 0, 10) magnified 1.5 onto 4 mm pixels: view 0 (u = +x, v = -z) at column 21.1, row 7.75;
    # view 1 (180 degrees, u = -x) at column 9.9, row 7.75.
    for name, column in (("view_0000.exr", 21), ("view_0001.exr", 10)):
        channels, header = read_exr(out / name)
        assert set(channels) == {"line_integral", "intensity", "path_length.water"}
        line = channels["line_integral"]
        assert line.shape == (24, 32) and line.dtype == np.float32
        assert np.all(np.isfinite(line)) and line.min() >= 0
        row_max, column_max = np.unravel_index(np.argmax(line), line.shape)
        assert abs(row_max - 8) <= 1 and abs(column_max - column) <= 1, (row_max, column_max)
        assert line[8, column] == pytest.approx(mu * 40.0, rel=0.03)
        assert line[0, 0] == 0 and line[23, 31] == 0
        np.testing.assert_allclose(channels["intensity"], 1000.0 * np.exp(-line), rtol=1e-5)
        np.testing.assert_allclose(channels["path_length.water"] * mu, line, rtol=1e-5, atol=1e-6)
        assert header["software"] == f"xray_projector {xray_projector.__version__}"

    geometry = json.loads((out / "geometry.json").read_text())
    assert [v["angle"] for v in geometry["views"]] == [0.0, 180.0]
    width, height, bits, pixels = decode_png((out / "preview_0000.png").read_bytes())
    assert (width, height, bits) == (32, 24, 8)
    assert pixels[0, 0] == 0 and pixels[8, 21] > 200

    # Rendering again into the same folder needs --overwrite.
    again = run_cli("render", path, "--out", out, "--views", "1")
    assert_user_error(again, "already exists", code=1)
    again = run_cli("render", path, "--out", out, "--views", "1", "--overwrite", "--no-preview")
    assert again.returncode == 0, again.stderr


def test_scene_format_doc_example_renders_as_documented(tmp_path):
    text = (Path(__file__).resolve().parent.parent / "docs" / "scene-format.md").read_text(encoding="utf-8")
    section = text.split("## A complete example", 1)[1]
    example = section.split("```json", 1)[1].split("```", 1)[0]
    path = write_scene(tmp_path, example)
    result = run_cli("render", path, "--out", tmp_path / "out", "--no-preview")
    assert result.returncode == 0, result.stderr
    for view in range(4):
        channels, header = read_exr(tmp_path / "out" / f"view_{view:04d}.exr")
        assert header["angle"] == 90.0 * view
        # The doc says: 24 mm of water and 16 mm of bone on the central ray.
        assert channels["line_integral"][47:49, 63:65] == pytest.approx(0.01929 * 24 + 0.049344 * 16, rel=1e-3)


def test_render_on_several_devices_writes_the_same_files(tmp_path):
    """``--device A,B`` splits the views over two contexts; the files are byte-identical."""
    path = write_scene(tmp_path, copy.deepcopy(BASE_SCENE))
    one, two = tmp_path / "one", tmp_path / "two"
    assert run_cli("render", path, "--out", one, "--outputs", "line_integral,intensity").returncode == 0
    result = run_cli("render", path, "--out", two, "--outputs", "line_integral,intensity", "--device", "0:0,0:0")
    assert result.returncode == 0, result.stderr
    assert "2 devices" in result.stderr
    names = sorted(p.name for p in one.iterdir())
    assert names == sorted(p.name for p in two.iterdir())
    for name in names:
        assert (one / name).read_bytes() == (two / name).read_bytes(), name


def test_photon_counting_scene_writes_one_channel_per_energy_window(tmp_path):
    """A photon-counting detector gives (views, windows, H, W) arrays; the files carry one
    channel per window, named after its thresholds, with render's values."""
    from xray_projector.compute import load_scene, render

    scene = copy.deepcopy(BASE_SCENE)
    scene["materials"] = {"water": {"composition": "H2O", "density": 1.0}}
    scene.update(spectrum={"energies_keV": [40.0, 60.0, 80.0], "photons": [1, 2, 1], "bin_width_keV": None},
                 detector={"kind": "photon_counting", "thresholds_keV": [30, 50]}, n0=1e4, seed=2)
    path = write_scene(tmp_path, scene)
    result = run_cli("render", path, "--out", tmp_path / "out", "--outputs", "line_integral,intensity")
    assert result.returncode == 0, result.stderr
    want = render(load_scene(path), outputs=("line_integral", "intensity"))
    assert want["line_integral"].shape == (2, 2, 24, 32)
    for view in range(2):
        channels, _ = read_exr(tmp_path / "out" / f"view_{view:04d}.exr")
        assert sorted(channels) == ["intensity.30-50keV", "intensity.50keV+", "line_integral.30-50keV",
                                    "line_integral.50keV+"]
        for k, window in enumerate(("30-50keV", "50keV+")):
            np.testing.assert_array_equal(channels[f"line_integral.{window}"], want["line_integral"][view, k])
    # the two windows see different attenuation: water attenuates 40 keV photons more than 60-80 keV ones
    assert want["line_integral"][:, 0].max() > want["line_integral"][:, 1].max()


def _imaging_scene():
    """BASE_SCENE with a spectrum, an energy-integrating detector and photon noise."""
    scene = copy.deepcopy(BASE_SCENE)
    scene["materials"] = {"water": {"composition": "H2O", "density": 1.0}}
    scene.update(spectrum={"energies_keV": [40.0, 60.0, 80.0], "photons": [1, 2, 1], "bin_width_keV": None},
                 n0=1e4, seed=5)
    return scene


def test_counts_output_writes_the_detector_counts_render_gives(tmp_path):
    """``--outputs counts`` writes the detected counts (after noise) as an EXR channel, equal to
    what ``render(..., outputs=("counts",))`` gives in this process for the same scene."""
    from xray_projector.compute import load_scene, render
    from xray_projector.compute.physics.absorption import flat_signal

    path = write_scene(tmp_path, _imaging_scene())
    result = run_cli("render", path, "--out", tmp_path / "out", "--outputs", "counts")
    assert result.returncode == 0, result.stderr
    scene = load_scene(path)
    want = render(scene, outputs=("counts",))
    paths = render(scene, outputs=("path_length",))["path_length.water"]
    assert want["counts"].shape == (2, 24, 32)
    flat = 1e4 * float(flat_signal(scene.imaging.spectrum, scene.imaging.detector)[0])
    for view in range(2):
        channels, _ = read_exr(tmp_path / "out" / f"view_{view:04d}.exr")
        assert set(channels) == {"line_integral", "counts"}
        counts = channels["counts"]
        assert counts.dtype == np.float32 and counts.shape == (24, 32)
        np.testing.assert_array_equal(counts, want["counts"][view])
        # Unattenuated pixels count the flat field, with Poisson noise; behind the cube fewer.
        empty = paths[view] == 0
        assert 100 < empty.sum() < empty.size
        assert counts[empty].mean() == pytest.approx(flat, rel=0.01)
        assert counts[empty].std() > 0
        assert counts[~empty].mean() < counts[empty].mean()


def test_counts_output_needs_imaging_settings(tmp_path):
    path = write_scene(tmp_path, copy.deepcopy(BASE_SCENE))
    result = run_cli("render", path, "--out", tmp_path / "out", "--outputs", "line_integral,counts")
    assert_user_error(result, "--outputs counts", "imaging settings")
    assert not (tmp_path / "out").exists()
