"""CT volumes in the add-on (bpy from PyPI): an Empty with an X-ray Volume File, projected by the
render engine (F12) and by the sweep operator, and the label layers as F12 passes.

The truth is ``compute.render`` of a volume object written here by hand: its ``affine`` built
from the Empty's location, Euler angles and scale (not from Blender's matrix) times the file's
own voxel-to-mm affine, so a wrong placement, unit or order of the two shows.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import blender_env  # noqa: E402  (sets BLENDER_USER_* before bpy)
from test_addon_engine import add_box, add_sphere, camera_scene, mod, multilayer_exr, read_layers  # noqa: E402

bpy = blender_env.bpy

SHAPE = (12, 10, 8)
VOXEL_MM = (4.0, 3.0, 5.0)
CT_MU = 0.02  # 1/mm, the custom material a "mu" volume's values scale as


def euler_xyz(angles) -> np.ndarray:
    """Blender's XYZ Euler rotation: about x first, then y, then z (world axes)."""
    (cx, cy, cz), (sx, sy, sz) = np.cos(angles), np.sin(angles)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def placement(location_m, angles, scale) -> np.ndarray:
    """The Empty's local mm -> world mm (the scene's unit: 1 m)."""
    matrix = np.eye(4)
    matrix[:3, :3] = euler_xyz(angles) @ np.diag(scale)
    matrix[:3, 3] = np.asarray(location_m) * 1000.0
    return matrix


def ramp_values() -> np.ndarray:
    """mu rising along every index, so a turned or mirrored grid gives another image."""
    i, j, k = np.meshgrid(*(np.arange(n) for n in SHAPE), indexing="ij")
    return (0.01 + 0.002 * i + 0.001 * j + 0.0015 * k).astype(np.float32)


def volume_empty(path, location_m, angles, scale, unit="mu"):
    """An Empty of display type Cube placing the volume file ``path``."""
    ob = bpy.data.objects.new("CT", None)
    ob.empty_display_type = "CUBE"
    bpy.context.scene.collection.objects.link(ob)
    ob.location, ob.rotation_euler, ob.scale = location_m, angles, scale
    ob.xray.volume_file = str(path)
    ob.xray.volume_unit = unit
    ob.xray.volume_voxel_size = VOXEL_MM
    ob.xray.material, ob.xray.custom_name, ob.xray.custom_mu = "CUSTOM", "ct_stuff", CT_MU
    bpy.context.view_layer.update()  # what Blender's event loop does before it lists the passes
    return ob


def by_hand(data: dict, volume: dict, materials: dict) -> dict:
    """The add-on's scene dict (its geometry) with the objects and materials written here."""
    return {**data, "objects": [volume], "materials": materials}


def compute_render(data: dict, outputs=("line_integral",)) -> dict:
    compute = mod("compute")
    return compute.render(compute.load_scene(data, allow_outside_paths=True), outputs=outputs)


def f12(scene, path) -> dict:
    multilayer_exr(scene, str(path))
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    return read_layers(path)[0]


def frame_dict(scene) -> dict:
    """The scene dict of an engine frame (the camera's view at the render's size)."""
    return mod("addon.extract").build_scene_dict(scene, mod("addon.engine").frame_settings(scene)).scene


def test_f12_projects_a_volume_empty_as_its_hand_written_volume_and_follows_the_empty(scene, tmp_path):
    np.save(tmp_path / "ct.npy", ramp_values())
    camera_scene(scene, size=(48, 40), percentage=100, aspect=(1.0, 1.0))
    first = ((0.01, 0.02, -0.005), (0.3, -0.2, 0.5), (1.2, 0.9, 1.1))
    ob = volume_empty(tmp_path / "ct.npy", *first)
    images = []
    for location, angles, scale in (first, ((-0.02, 0.05, 0.01), (-0.4, 0.6, 1.9), (0.8, 1.3, 1.0))):
        ob.location, ob.rotation_euler, ob.scale = location, angles, scale
        passes = f12(scene, tmp_path / "frame.exr")
        affine = placement(location, angles, scale) @ np.diag([*VOXEL_MM, 1.0])
        volume = {"name": "CT", "type": "volume", "values": str(tmp_path / "ct.npy"), "unit": "mu",
                  "material": "ct_stuff", "affine": affine.tolist()}
        expected = compute_render(by_hand(frame_dict(scene), volume, {"ct_stuff": {"mu": CT_MU}}))["line_integral"][0]
        assert np.count_nonzero(expected > 0.3) > 80
        np.testing.assert_allclose(passes["Line Integral"], expected, rtol=1e-5, atol=1e-5)
        images.append(passes["Line Integral"])
    assert np.abs(images[0] - images[1]).max() > 0.5  # the second placement is another image


def test_the_sweep_operator_places_a_nifti_volume_by_its_affine_then_the_empty(scene, tmp_path):
    """HU in a NIfTI file (its own mirrored affine): the Empty's matrix applies after it."""
    nibabel = pytest.importorskip("nibabel", reason="nibabel not installed (pinned in requirements.txt)")
    hu = np.round((ramp_values() - 0.01) * 1e5 - 900.0).astype(np.float32)  # -900 to about 1000 HU
    file_affine = np.diag([-3.0, 2.5, 4.0, 1.0])
    file_affine[:3, 3] = [15.0, -10.0, -12.0]
    nibabel.save(nibabel.Nifti1Image(hu, file_affine), str(tmp_path / "ct.nii.gz"))
    place = ((0.004, -0.01, 0.02), (0.2, 0.1, -0.7), (1.0, 1.5, 1.0))
    volume_empty(tmp_path / "ct.nii.gz", *place, unit="hu")
    props = blender_env.small_geometry(scene, width=40, height=32, pixel_mm=2.0, views=2)
    props.output_dir = str(tmp_path / "sweep")
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    read_exr = mod("compute.io.output").read_exr
    rendered = np.stack([read_exr(tmp_path / "sweep" / f"view_{k:04d}.exr")[0]["line_integral"] for k in range(2)])
    volume = {"name": "CT", "type": "volume", "values": str(tmp_path / "ct.nii.gz"), "unit": "hu",
              "material": "water", "air": "air", "affine": (placement(*place) @ file_affine).tolist()}
    materials = {"water": {"database": "water", "density": 1.0}, "air": {"database": "air"}}
    expected = compute_render(by_hand(mod("addon.api").scene_dict(scene), volume, materials))["line_integral"]
    assert np.count_nonzero(expected > 0.5) > 100
    np.testing.assert_allclose(rendered, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("content,message", [
    (None, "No such file or directory"),
    (b"not an array", "ct.npy"),
])
def test_a_bad_volume_file_is_a_one_line_error_naming_the_object(scene, tmp_path, content, message):
    path = tmp_path / "ct.npy"
    if content is not None:
        path.write_bytes(content)
    camera_scene(scene, size=(32, 24), percentage=100, aspect=(1.0, 1.0))
    volume_empty(path, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    multilayer_exr(scene, str(tmp_path / "refused.exr"))
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.render.render(write_still=True)
    text = str(caught.value).strip()
    assert len(text.splitlines()) == 1 and "Traceback" not in text
    assert "'CT'" in text and "field 'values'" in text and message in text, text
    assert not (tmp_path / "refused.exr").exists()


def two_box_mesh(centres_m, size_m, materials) -> object:
    """One mesh object of two closed boxes, each of its own material slot (so two scene objects)."""
    box = mod("compute.shapes.primitives").box
    vertices, faces, indices = [], [], []
    for slot, centre in enumerate(centres_m):
        v, triangles = box(np.asarray(centre) - size_m / 2, np.asarray(centre) + size_m / 2)
        faces += (triangles + len(vertices)).tolist()
        vertices += v.tolist()
        indices += [slot] * len(triangles)
    mesh = bpy.data.meshes.new("Box")
    mesh.from_pydata(vertices, [], faces)
    mesh.polygons.foreach_set("material_index", indices)
    for name, mu in materials:
        material = bpy.data.materials.new(name)
        material.xray.material, material.xray.custom_name, material.xray.custom_mu = "CUSTOM", name, mu
        mesh.materials.append(material)
    ob = bpy.data.objects.new("Box", mesh)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def test_f12_label_passes_equal_the_engines_label_layers(scene, tmp_path):
    """Object path lengths and the label as passes, one per scene object named as the extraction
    names it (a mesh of two X-ray materials is two objects), equal to compute.render's arrays."""
    np.save(tmp_path / "ct.npy", np.full(SHAPE, 0.015, dtype=np.float32))
    volume_empty(tmp_path / "ct.npy", (-0.01, 0.0, 0.0), (0.1, 0.2, 0.3), (1.0, 1.0, 1.0)).xray.priority = -1
    add_sphere((0.035, 0.0, 0.01)).xray.priority = 1
    two_box_mesh([(-0.06, 0.0, 0.0), (-0.02, 0.01, 0.02)], 0.025, [("box_a", 0.03), ("box_b", 0.04)])
    camera_scene(scene, size=(48, 40), percentage=100, aspect=(1.0, 1.0))
    scene.xray.output_object_path_length = True
    scene.xray.output_label = True
    listed = set(mod("addon.engine").expected_channels(scene))
    passes = f12(scene, tmp_path / "labels.exr")
    expected = compute_render(frame_dict(scene), outputs=("line_integral", "object_path_length", "label"))
    objects = {name.partition(".")[2] for name in expected if name.startswith("object_path_length.")}
    assert objects == {"CT", "Sphere", "Box[box_a]", "Box[box_b]"}
    assert {f"object_path_length.{name}" for name in objects} | {"label"} <= listed  # registered before the render
    for name in objects:
        layer = expected[f"object_path_length.{name}"][0]
        assert layer.max() > 5.0, name
        assert np.array_equal(passes[f"Object Path Length {name}"], layer), name
    assert np.array_equal(passes["Label"], expected["label"][0])
    assert set(np.unique(passes["Label"])) == {0.0, 1.0, 2.0, 3.0, 4.0}  # air, and each object where it wins
    # the header's legend names the object of each number: where it is the label, its path is the longest
    legend = read_layers(tmp_path / "labels.exr")[1]["X-ray Labels"]
    assert legend == "1 CT, 2 Sphere, 3 Box[box_a], 4 Box[box_b]"
    longest = np.max([passes[f"Object Path Length {name}"] for name in objects], axis=0)
    for number, name in (entry.split(" ", 1) for entry in legend.split(", ")):
        where = passes["Label"] == float(number)
        assert np.array_equal(passes[f"Object Path Length {name}"][where], longest[where]), name


def test_the_volume_panel_draws_its_settings_for_an_empty(scene, tmp_path):
    from types import SimpleNamespace

    from test_addon import FakeLayout

    ob = volume_empty(tmp_path / "ct.npy", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), unit="hu")
    panel = bpy.types.XRAY_PROJECTOR_PT_volume
    assert panel.poll(SimpleNamespace(object=ob)) and not bpy.types.XRAY_PROJECTOR_PT_object.poll(SimpleNamespace(object=ob))
    drawn = []
    for unit in ("hu", "mu"):
        ob.xray.volume_unit = unit
        fake = SimpleNamespace(layout=FakeLayout(drawn))
        panel.draw_header(fake, SimpleNamespace(object=ob))
        panel.draw(fake, SimpleNamespace(object=ob, scene=scene))
    assert {"include", "volume_file", "volume_unit", "volume_air", "material", "custom_mu", "volume_voxel_size",
            "priority"} <= set(drawn)


def test_an_exported_volume_imports_as_an_empty_that_projects_the_same(scene, tmp_path):
    np.save(tmp_path / "ct.npy", ramp_values())
    camera_scene(scene, size=(48, 40), percentage=100, aspect=(1.0, 1.0))
    ob = volume_empty(tmp_path / "ct.npy", (0.01, 0.02, -0.005), (0.3, -0.2, 0.5), (1.2, 0.9, 1.1))
    data = frame_dict(scene)
    placed = np.array(ob.matrix_world)  # evaluated by the extraction
    before = compute_render(data)["line_integral"]
    bpy.data.objects.remove(ob)
    created = mod("addon.import_scene").import_scene(data, scene, set_geometry=False, set_imaging=False)
    assert [(o.name, o.type) for o in created] == [("CT", "EMPTY")]
    imported = created[0]
    # the .npy's voxel axes are the Empty's: its scale goes into the voxel size, its rotation and place stay
    np.testing.assert_allclose(np.array(imported.matrix_world)[:3, :3] * imported.xray.volume_voxel_size,
                               placed[:3, :3] * VOXEL_MM, atol=1e-6)
    np.testing.assert_allclose(np.array(imported.matrix_world)[:3, 3], placed[:3, 3], atol=1e-9)
    assert imported.xray.volume_file == str(tmp_path / "ct.npy") and imported.xray.volume_unit == "mu"
    after = compute_render(frame_dict(scene))["line_integral"]
    assert before.max() > 0.3
    np.testing.assert_allclose(after, before, rtol=1e-5, atol=1e-5)


def test_label_passes_of_a_photon_counting_frame_have_no_energy_windows(scene, tmp_path):
    """The label layers are geometry alone: one pass each beside the per-window passes."""
    add_sphere((0.0, 0.0, 0.0))
    camera_scene(scene, size=(32, 24), percentage=100, aspect=(1.0, 1.0))
    props = scene.xray
    props.imaging, props.detector_kind, props.thresholds_kev = "DETECTOR", "PHOTON_COUNTING", "30, 60"
    props.output_object_path_length = props.output_label = True
    listed = mod("addon.engine").expected_channels(scene)
    assert "label" in listed and "object_path_length.Sphere" in listed and not any(".label" in c for c in listed)
    passes = f12(scene, tmp_path / "counting.exr")
    expected = compute_render(frame_dict(scene), outputs=("object_path_length", "label"))
    assert expected["label"][0].max() == 1.0
    assert np.array_equal(passes["Label"], expected["label"][0])
    assert np.array_equal(passes["Object Path Length Sphere"], expected["object_path_length.Sphere"][0])


def test_an_animated_volume_empty_is_projected_where_it_is_at_the_first_view_with_a_warning(scene, tmp_path):
    np.save(tmp_path / "ct.npy", ramp_values())
    ob = volume_empty(tmp_path / "ct.npy", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    ob.keyframe_insert("location", frame=1)
    ob.location = (0.02, 0.0, 0.0)
    ob.keyframe_insert("location", frame=10)
    blender_env.small_geometry(scene, width=40, height=32, pixel_mm=2.0, views=2)
    result = mod("addon.api").render_scene(scene, write_files=False, update_images=False, time_mode="SWEEP",
                                           frames=(1, 10))
    assert any("volume 'CT' moves between the view times: it is projected where it is at frame 1" in w
               for w in result.warnings)
    volume = {"name": "CT", "type": "volume", "values": str(tmp_path / "ct.npy"), "unit": "mu",
              "material": "ct_stuff", "spacing": list(VOXEL_MM)}
    expected = compute_render(by_hand(result.scene_dict, volume, {"ct_stuff": {"mu": CT_MU}}))["line_integral"]
    assert expected.max() > 0.3
    np.testing.assert_allclose(result.arrays["line_integral"], expected, rtol=1e-5, atol=1e-5)


def test_fit_to_objects_fits_the_voxels_not_the_empty_cube(scene, tmp_path):
    """A scene of one volume Empty and a geometry never set: the render's automatic fit sees the
    voxels' box (SID four times its largest radius or half-height about its centre)."""
    np.save(tmp_path / "ct.npy", ramp_values())
    volume_empty(tmp_path / "ct.npy", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    scene.xray.views, scene.xray.detector_width, scene.xray.detector_height = 2, 64, 48  # no geometry setting
    scene.xray.output_dir = str(tmp_path / "fitted")
    assert bpy.ops.xray_projector.render() == {"FINISHED"}  # its first click fits the geometry
    low, high = -0.5 * np.array(VOXEL_MM), (np.array(SHAPE) - 0.5) * np.array(VOXEL_MM)
    half = (high - low) / 2
    extent = max(np.hypot(half[0], half[1]), half[2])
    assert 4.0 * extent <= scene.xray.sid <= 4.0 * extent * 1.01
    read_exr = mod("compute.io.output").read_exr
    image = np.stack([read_exr(tmp_path / "fitted" / f"view_{k:04d}.exr")[0]["line_integral"] for k in range(2)])
    assert image.max() > 0.3
    assert not image[:, [0, -1], :].any() and not image[:, :, [0, -1]].any()  # seen whole


def test_an_hu_volumes_path_length_passes_are_its_water_and_air(scene, tmp_path):
    np.save(tmp_path / "ct.npy", np.full(SHAPE, -200.0, dtype=np.float32))
    volume_empty(tmp_path / "ct.npy", (0.0, 0.0, 0.0), (0.2, 0.1, 0.0), (1.0, 1.0, 1.0), unit="hu")
    camera_scene(scene, size=(32, 24), percentage=100, aspect=(1.0, 1.0))
    listed = mod("addon.engine").expected_channels(scene)
    assert [c for c in listed if c.startswith("path_length.")] == ["path_length.water", "path_length.air"]
    passes = f12(scene, tmp_path / "hu.exr")
    expected = compute_render(frame_dict(scene), outputs=("path_length",))
    # HU -200: each mm of ray is 0.8 mm of water and 0.2 mm of air
    assert expected["path_length.water"][0].max() > 10.0
    np.testing.assert_allclose(expected["path_length.air"][0], expected["path_length.water"][0] / 4, rtol=1e-5,
                               atol=1e-5)
    for material in ("water", "air"):
        assert np.array_equal(passes[f"Path Length {material}"], expected[f"path_length.{material}"][0])
