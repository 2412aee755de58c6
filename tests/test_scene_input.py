"""Bad input found while loading (issue 13, "One-line errors"; issue 14, one field reader):
each case is one ``SceneError`` line naming the file and field, never another exception,
never a huge allocation, and data files stay inside the scene's folder unless allowed."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from xray_projector.compute import SceneError, load_scene
from xray_projector.compute.loading import MAX_DETECTOR_SIDE, MAX_VIEWS
from xray_projector.compute.shapes.nurbs.surface import MAX_GRID

from analytic import CUBE_TRIANGLES, CUBE_VERTICES, circular_geometry, cube_scene_dict

SAMPLES = Path(__file__).resolve().parent.parent / "sample_scenes"
BASE = cube_scene_dict(circular_geometry(detector=(16, 12), pixel_size=(4.0, 4.0), views=2))
HUGE = 10**400  # beyond the float range: float(HUGE) raises OverflowError


def scene(**top) -> dict:
    data = copy.deepcopy(BASE)
    data.update(top)
    return data


def one_line_error(data, *fragments, **options) -> str:
    with pytest.raises(SceneError) as info:
        load_scene(data, **options)
    message = str(info.value)
    assert "\n" not in message and len(message) < 600, message
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    return message


def write(folder: Path, data, name="scene.json") -> Path:
    path = folder / name
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


# --------------------------------------------------------------------------- the file itself


def test_a_latin1_scene_file_is_a_one_line_error_and_exit_2(tmp_path):
    path = tmp_path / "latin1.json"
    path.write_bytes(json.dumps(scene(description="Röntgen")).encode("latin-1").replace(b"\\u00f6", "ö".encode("latin-1")))
    assert b"\xf6" in path.read_bytes()
    one_line_error(path, str(path), "not UTF-8", "0xf6")
    result = subprocess.run([sys.executable, "-m", "xray_projector", "render", str(path), "--out", str(tmp_path / "out")],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "not UTF-8" in result.stderr and not (tmp_path / "out").exists()


@pytest.mark.parametrize("depth", [1000, 100_000])
def test_json_nested_very_deep_is_a_one_line_error(tmp_path, depth):
    text = json.dumps(scene(materials="MARK")).replace('"MARK"', "[" * depth + "]" * depth)
    path = tmp_path / "deep.json"
    path.write_text(text)
    one_line_error(path, str(path))


def test_a_deeply_nested_dict_value_is_a_one_line_error():
    deep = []
    for _ in range(5000):
        deep = [deep]
    data = scene()
    data["objects"][0]["vertices"] = deep
    one_line_error(data, "'vertices'")


# --------------------------------------------------------------------------- .npy files


def mesh_scene_with(vertices) -> dict:
    data = scene()
    data["objects"][0]["vertices"] = vertices
    return data


def test_an_npz_file_is_refused(tmp_path):
    np.savez(tmp_path / "v.npz", vertices=np.array(CUBE_VERTICES, dtype=float))
    one_line_error(mesh_scene_with("v.npz"), "'vertices'", "v.npz", "not a .npy file", base_dir=tmp_path)


def test_an_npy_of_strings_is_refused(tmp_path):
    np.save(tmp_path / "v.npy", np.array([["a", "b", "c"]] * 8))
    one_line_error(mesh_scene_with("v.npy"), "'vertices'", "v.npy", "not numbers", base_dir=tmp_path)


def test_an_npy_header_claiming_1e11_rows_is_refused_without_allocating(tmp_path):
    path = tmp_path / "v.npy"
    with open(path, "wb") as handle:
        np.lib.format.write_array_header_1_0(handle, {"descr": "<f8", "fortran_order": False, "shape": (10**11, 3)})
        handle.write(np.zeros(24).tobytes())
    tracemalloc.start()
    try:
        one_line_error(mesh_scene_with("v.npy"), "'vertices'", "(100000000000, 3)", base_dir=tmp_path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20e6


def test_an_npy_mesh_inside_the_folder_loads_exactly(tmp_path):
    np.save(tmp_path / "v.npy", 20.0 * np.array(CUBE_VERTICES, dtype=np.float32))
    np.save(tmp_path / "t.npy", np.array(CUBE_TRIANGLES, dtype=np.int16))
    data = mesh_scene_with("v.npy")
    data["objects"][0]["triangles"] = "t.npy"
    mesh = load_scene(write(tmp_path, data)).objects[0]
    np.testing.assert_array_equal(mesh.vertices, 20.0 * np.array(CUBE_VERTICES))
    assert mesh.vertices.dtype == np.float64 and mesh.triangles.dtype == np.int64


# --------------------------------------------------------------------------- numbers


def huge_mu(data):
    data["materials"]["water"]["mu"] = HUGE


def huge_sid(data):
    data["geometry"]["sid"] = HUGE


def huge_detector(data):
    data["geometry"]["detector"] = [HUGE, 12]


def huge_vertex(data):
    data["objects"][0]["vertices"][0][0] = HUGE


def huge_index(data):
    data["objects"][0]["triangles"][0][0] = HUGE


def huge_views(data):
    data["geometry"]["views"] = HUGE


@pytest.mark.parametrize("edit, field", [(huge_mu, "'mu'"), (huge_sid, "'sid'"), (huge_detector, "'detector'"),
                                         (huge_vertex, "'vertices'"), (huge_index, "'triangles'"),
                                         (huge_views, "'views'")])
def test_integers_beyond_the_float_range_are_one_line_errors(tmp_path, edit, field):
    data = scene()
    edit(data)
    path = tmp_path / "huge.json"
    path.write_text(json.dumps(data))  # JSON keeps the 401 digits
    message = one_line_error(path, field)
    assert "0000000000" not in message  # the number is described, not printed


@pytest.mark.parametrize(
    "edit, fragments",
    [
        ({"views": 10**12}, ["'views'", f"from 1 to {MAX_VIEWS}"]),
        ({"detector": [100_000, 100_000]}, ["'detector'", f"from 1 to {MAX_DETECTOR_SIDE}"]),
    ],
)
def test_absurd_sizes_are_refused_at_the_field(edit, fragments):
    data = scene()
    data["geometry"].update(edit)
    one_line_error(data, "geometry", *fragments)


def test_a_nurbs_grid_of_100000_squared_is_refused_at_the_field():
    data = json.loads((SAMPLES / "ellipsoid_phantom.json").read_text())
    data["objects"][0]["grid"] = [100_000, 100_000]
    one_line_error(data, "'grid'", f"at most {MAX_GRID}", base_dir=SAMPLES)


def test_the_limits_themselves_load():
    data = scene()
    data["geometry"].update(views=3, detector=[MAX_DETECTOR_SIDE, 1])
    assert load_scene(data).geometry.detector == (MAX_DETECTOR_SIDE, 1)


# --------------------------------------------------------------------------- data paths


def test_data_paths_stay_inside_the_scene_folder_unless_allowed(tmp_path):
    inside, outside = tmp_path / "scenes", tmp_path / "elsewhere"
    inside.mkdir()
    outside.mkdir()
    np.save(outside / "v.npy", 20.0 * np.array(CUBE_VERTICES))
    for reference in ("../elsewhere/v.npy", str(outside / "v.npy")):
        path = write(inside, mesh_scene_with(reference))
        one_line_error(path, "'vertices'", "outside the scene's folder", "allow_outside_paths")
        loaded = load_scene(path, allow_outside_paths=True)
        np.testing.assert_array_equal(loaded.objects[0].vertices, 20.0 * np.array(CUBE_VERTICES))


def test_a_symbolic_link_out_of_the_folder_is_refused(tmp_path):
    (tmp_path / "elsewhere").mkdir()
    np.save(tmp_path / "elsewhere" / "v.npy", 20.0 * np.array(CUBE_VERTICES))
    folder = tmp_path / "scenes"
    folder.mkdir()
    (folder / "v.npy").symlink_to(tmp_path / "elsewhere" / "v.npy")
    one_line_error(write(folder, mesh_scene_with("v.npy")), "outside the scene's folder")


SECRET = "root:x:0:0:SECRET-LINE:/root:/bin/bash\n"


@pytest.mark.parametrize("field", ["spectrum", "table"])
def test_a_foreign_csv_is_refused_and_never_quoted(tmp_path, field):
    folder = tmp_path / "scenes"
    folder.mkdir()
    (tmp_path / "passwd").write_text(SECRET * 3)
    if field == "spectrum":
        data = scene(spectrum={"csv": "../passwd"})
    else:
        data = scene(materials={"water": {"table": "../passwd"}})
    path = write(folder, data)
    one_line_error(path, "outside the scene's folder")
    message = one_line_error(path, "passwd", allow_outside_paths=True)
    assert "SECRET" not in message and "root:x" not in message


# --------------------------------------------------------------------------- unknown fields


@pytest.mark.parametrize(
    "edit, fragments",
    [
        (lambda d: d.update(energy_kev=60), ["<dict>", "unknown field 'energy_kev'", "did you mean 'energy_keV'?"]),
        (lambda d: d["geometry"].update(sdd2=5), ["geometry", "unknown field 'sdd2'", "did you mean 'sdd'?"]),
        (lambda d: d["objects"][0].update(materail="water"), ["object 'cube'", "did you mean 'material'?"]),
        (lambda d: d["materials"]["water"].update(densty=1.0), ["material 'water'", "unknown field 'densty'"]),
        (lambda d: d.update(detector={"psf_sigma": 1.0}), ["detector", "did you mean 'psf_sigma_px'?"]),
        (lambda d: d.update(focal_spot={"size_mm": 1, "sample": 2}), ["focal_spot", "did you mean 'samples'?"]),
        (lambda d: d.update(spectrum={"energy_keV": 60, "bin_width": 1}), ["spectrum", "did you mean 'bin_width_keV'?"]),
    ],
)
def test_unknown_fields_are_errors_naming_field_place_and_the_likely_name(edit, fragments):
    data = scene()
    edit(data)
    one_line_error(data, *fragments)


def test_notes_are_accepted_in_every_object_of_the_file():
    data = scene(description="a cube", comment="by hand", note="water")
    data["materials"]["water"]["note"] = "at 70 keV"
    data["objects"][0]["comment"] = "40 mm"
    data["geometry"]["description"] = "two views"
    loaded = load_scene(data)
    assert loaded.materials["water"].mu == 0.01929 and loaded.geometry.views == 2


@pytest.mark.parametrize("name", ["organ_phantom.json", "heart_phantom.json", "ellipsoid_phantom.json"])
def test_every_sample_scene_still_loads(name):
    loaded = load_scene(SAMPLES / name)
    assert len(loaded.objects) == len(json.loads((SAMPLES / name).read_text())["objects"])
