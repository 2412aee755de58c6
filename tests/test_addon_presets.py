"""Presets (geometry, material set), the Render and File > Import / Export menu entries.

bpy from PyPI with the add-on enabled (tests/blender_env.py; user presets go to its temporary
BLENDER_USER_SCRIPTS). Truths: the values written in the shipped preset files, the values set before
a user preset was saved, and a render of the scene a file was exported from.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import blender_env  # noqa: E402  (sets BLENDER_USER_* before bpy)
from analytic import circular_geometry, cube_scene_dict  # noqa: E402

bpy = blender_env.bpy

PRESETS = blender_env.ROOT / "xray_projector" / "presets" / "xray_projector"


def mod(name):
    return blender_env.addon_module(name)


def apply_preset(path: Path, menu: str):
    assert bpy.ops.script.execute_preset(filepath=str(path), menu_idname=menu) == {"FINISHED"}


def preset_paths(menu: str) -> list:
    return bpy.utils.preset_paths(getattr(bpy.types, menu).preset_subdir)


def test_shipped_geometry_presets_are_found_and_set_their_values(scene):
    found = {p.name for d in preset_paths("XRAY_PROJECTOR_PT_geometry_presets") for p in Path(d).glob("*.py")}
    assert {"C-arm.py", "Micro-CT.py", "Chest_Radiograph.py"} <= found
    apply_preset(PRESETS / "geometry" / "Chest_Radiograph.py", "XRAY_PROJECTOR_PT_geometry_presets")
    s = mod("addon.api").settings_for(scene)
    assert (s.sid, s.sdd, s.detector, s.pixel_size, s.views) == (1650.0, 1800.0, (3000, 3000), (0.143, 0.143), 1)
    assert s.start_angle == pytest.approx(180.0)
    apply_preset(PRESETS / "geometry" / "Micro-CT.py", "XRAY_PROJECTOR_PT_geometry_presets")
    s = mod("addon.api").settings_for(scene)
    assert (s.sid, s.sdd, s.detector, s.pixel_size, s.views, s.arc) == (150.0, 300.0, (1024, 1024), (0.05, 0.05), 720, 360.0)
    assert s.sdd / s.sid == 2.0 and s.pixel_size[0] * s.sid / s.sdd == pytest.approx(0.025)  # 25 µm at the axis
    apply_preset(PRESETS / "geometry" / "C-arm.py", "XRAY_PROJECTOR_PT_geometry_presets")
    s = mod("addon.api").settings_for(scene)
    assert (s.sid, s.sdd, s.views, s.arc) == (785.0, 1200.0, 248, pytest.approx(200.0))
    # the 30 x 40 cm panel: 480 x 616 pixels of 0.616 mm
    assert s.detector[0] * s.pixel_size[0] == pytest.approx(379.5, abs=0.1)


def test_a_user_geometry_preset_goes_to_the_user_folder_and_applies_back(scene):
    props = scene.xray
    props.sid, props.sdd, props.views = 612.5, 987.25, 17
    props.detector_width, props.detector_height = 33, 21
    props.pixel_size = (0.31, 0.29)
    props.start_angle = math.radians(12.5)
    assert bpy.ops.xray_projector.geometry_preset_add(name="My Rig") == {"FINISHED"}
    user = Path(bpy.utils.user_resource("SCRIPTS", path="presets/xray_projector/geometry"))
    path = user / "My_Rig.py"
    assert path.is_file() and str(user).startswith(os.environ["BLENDER_USER_SCRIPTS"])
    expected = mod("addon.api").settings_for(scene)
    apply_preset(PRESETS / "geometry" / "C-arm.py", "XRAY_PROJECTOR_PT_geometry_presets")
    assert mod("addon.api").settings_for(scene).sid == 785.0
    apply_preset(path, "XRAY_PROJECTOR_PT_geometry_presets")
    back = mod("addon.api").settings_for(scene)
    for name in ("sid", "sdd", "views", "detector", "pixel_size", "start_angle", "arc", "geometry"):
        assert getattr(back, name) == getattr(expected, name), name
    # the shipped presets cannot be removed, the user's can
    assert bpy.ops.xray_projector.geometry_preset_add(name="My_Rig", remove_name=True) == {"FINISHED"}
    assert not path.exists()


def test_material_set_presets_by_name(scene):
    bone, blood, other = (bpy.data.materials.new(name) for name in ("Femur Bone", "blood.001", "Paint"))
    apply_preset(PRESETS / "materials" / "Tissues_by_Name.py", "XRAY_PROJECTOR_PT_material_presets")
    assert (bone.xray.material, blood.xray.material, other.xray.material) == ("BONE", "BLOOD", "SOFT_TISSUE")
    assert not other.xray.is_property_set("material")  # left as it was
    other.xray.material = "CUSTOM"
    other.xray.custom_mu = 0.125
    bone.xray.use_density_override, bone.xray.density = True, 1.7
    assert bpy.ops.xray_projector.material_preset_add(name="Study") == {"FINISHED"}
    path = Path(bpy.utils.user_resource("SCRIPTS", path="presets/xray_projector/materials")) / "Study.py"
    fresh = blender_env.reset()
    assert fresh is not None
    bone = bpy.data.materials.new("Femur Bone")  # "Paint" and "blood.001" are missing here: no error
    apply_preset(path, "XRAY_PROJECTOR_PT_material_presets")
    assert (bone.xray.material, bone.xray.use_density_override, bone.xray.density) == ("BONE", True, pytest.approx(1.7))
    paint = bpy.data.materials.new("Paint")
    apply_preset(path, "XRAY_PROJECTOR_PT_material_presets")
    assert (paint.xray.material, paint.xray.custom_mu) == ("CUSTOM", pytest.approx(0.125))


def test_menus_hold_the_entries(scene):
    from types import SimpleNamespace

    menus = mod("addon.menus")
    found = {}
    for menu, draw in menus.MENUS:
        assert draw in getattr(bpy.types, menu)._dyn_ui_initialize()
        calls = []
        layout = SimpleNamespace(operator=lambda op, **kw: calls.append((op, kw.get("text"))), separator=lambda: None)
        draw(SimpleNamespace(layout=layout), bpy.context)
        found[menu] = calls
    assert found["TOPBAR_MT_render"] == [("xray_projector.render", None)]
    assert found["TOPBAR_MT_file_import"] == [("xray_projector.import_scene", "X-ray Projector Scene (.json)")]
    assert found["TOPBAR_MT_file_export"] == [("xray_projector.export_scene", "X-ray Projector Scene (.json)")]


def test_export_then_import_into_an_empty_file_renders_the_same(scene, tmp_path):
    ob = blender_env.nurbs_sphere(radius_m=0.03)
    bone = bpy.data.materials.new("Bone")
    bone.xray.material = "BONE"
    ob.data.materials.append(bone)
    cube = bpy.data.objects.new("Box", bpy.data.meshes.new("Box"))
    cube.data.from_pydata([(x, y, z) for x in (0.03, 0.05) for y in (-0.01, 0.01) for z in (-0.02, 0.02)], [],
                          [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)])
    scene.collection.objects.link(cube)
    cube.xray.material = "CUSTOM"
    cube.xray.custom_mu, cube.xray.priority = 0.04, 1
    props = blender_env.small_geometry(scene, width=24, height=20, pixel_mm=4.0, views=3)
    props.output_path_length = True
    props.energy_kev = 50.0
    path = tmp_path / "scene.json"
    assert bpy.ops.xray_projector.export_scene(filepath=str(path)) == {"FINISHED"}
    render = mod("addon.api").render_scene
    before = render(scene, write_files=False, update_images=False).arrays
    fresh = blender_env.reset()
    assert not fresh.objects
    assert bpy.ops.xray_projector.import_scene(filepath=str(path)) == {"FINISHED"}
    assert {o.name for o in fresh.objects} == {"Sphere", "Box"}
    fresh.xray.output_path_length = True  # the outputs are a render's choice, not the scene file's
    after = render(fresh, write_files=False, update_images=False).arrays
    assert set(after) == set(before) == {"line_integral", "path_length.bone", "path_length.custom_Box"}
    assert before["path_length.bone"].max() > 50 and before["path_length.custom_Box"].max() > 15
    for name in before:
        np.testing.assert_allclose(after[name], before[name], atol=2e-4, err_msg=name)


def test_import_errors_are_one_line_reports(scene, tmp_path):
    data = cube_scene_dict(circular_geometry())
    data["materials"] = {"water": {"composition": "H2O", "density": 1.0}}  # renders, but has no panel form
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    with pytest.raises(RuntimeError, match=r"^Error: material 'water': only \{'mu': \.\.\.\} materials and the "
                                           r"add-on's presets .* found \{'composition': 'H2O', 'density': 1\.0\}$"):
        bpy.ops.xray_projector.import_scene(filepath=str(bad))
    assert not scene.objects  # nothing half imported
    with pytest.raises(RuntimeError, match=r"^Error: .*missing\.json: cannot read scene file: No such file"):
        bpy.ops.xray_projector.import_scene(filepath=str(tmp_path / "missing.json"))
