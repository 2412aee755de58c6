"""Runs inside a real Blender (``blender -b --python materials_in_blender.py -- OUT``): issue 12's materials,
shapes, presets and menus with the installed extension.

Builds, from Blender's empty file: a mesh of two closed boxes whose faces use the slot materials "Bone"
(the bone preset) and "Soft" (a custom μ), and a straight curve with a round bevel and caps (a cylinder).
Renders one view at 70 and at 40 keV with the add-on's API (no files) and leaves in OUT:

* ``result.json``: the boxes (mm), the curve's length and radius (mm), the view's matrix and detector, the channel
  names, where xraylib was imported from, the shipped presets Blender finds, the applied C-arm preset's
  SID and SDD, and whether the menu entries are registered;
* ``images.npz``: the channels of each energy (``<channel>@<keV>``).
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import bpy
import numpy as np

ADDON = "bl_ext.user_default.xray_projector"
BONE_BOX = ((-0.0337, -0.0151, -0.0213), (-0.0042, 0.0183, 0.0171))  # metres
SOFT_BOX = ((0.0061, -0.0222, -0.0192), (0.0314, 0.0119, 0.0236))
DETECTOR = (40, 64)  # pixels of 2.3 mm: the boxes and the vessel above them in view
CUBE_FACES = ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3))
VESSEL = {"half_length": 0.03, "radius": 0.008, "z": 0.034}  # metres, along x above the boxes


def corners(lo, hi) -> list:
    return [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]


def build(scene):
    mesh = bpy.data.meshes.new("Boxes")
    mesh.from_pydata(corners(*BONE_BOX) + corners(*SOFT_BOX), [],
                     list(CUBE_FACES) + [tuple(i + 8 for i in f) for f in CUBE_FACES])
    mesh.polygons.foreach_set("material_index", [0] * 6 + [1] * 6)
    bone, soft = bpy.data.materials.new("Bone"), bpy.data.materials.new("Soft")
    bone.xray.material = "BONE"
    soft.xray.material, soft.xray.custom_mu = "CUSTOM", 0.0211
    mesh.materials.append(bone)
    mesh.materials.append(soft)
    scene.collection.objects.link(bpy.data.objects.new("Boxes", mesh))
    curve = bpy.data.curves.new("Vessel", "CURVE")
    curve.dimensions = "3D"
    spline = curve.splines.new("POLY")
    spline.points.add(1)
    spline.points[0].co = (-VESSEL["half_length"], 0.0, VESSEL["z"], 1.0)
    spline.points[1].co = (VESSEL["half_length"], 0.0, VESSEL["z"], 1.0)
    curve.bevel_depth, curve.bevel_resolution, curve.use_fill_caps = VESSEL["radius"], 12, True
    vessel = bpy.data.objects.new("Vessel", curve)
    vessel.xray.material, vessel.xray.custom_mu, vessel.xray.custom_name = "CUSTOM", 0.05, "vessel"
    scene.collection.objects.link(vessel)
    props = scene.xray
    props.detector_width, props.detector_height, props.pixel_size, props.views = DETECTOR + ((2.3, 2.3), 1)
    props.output_path_length = True


def presets_and_menus(scene) -> dict:
    found = sorted(p.name for d in bpy.utils.preset_paths("xray_projector/geometry") for p in Path(d).glob("*.py"))
    c_arm = next(Path(d) / "C-arm.py" for d in bpy.utils.preset_paths("xray_projector/geometry")
                 if (Path(d) / "C-arm.py").is_file())
    saved = (scene.xray.sid, scene.xray.sdd)
    bpy.ops.script.execute_preset(filepath=str(c_arm), menu_idname="XRAY_PROJECTOR_PT_geometry_presets")
    applied = (scene.xray.sid, scene.xray.sdd)
    scene.xray.sid, scene.xray.sdd = saved
    menus = {name: any("xray" in getattr(f, "__module__", "") for f in getattr(bpy.types, name)._dyn_ui_initialize())
             for name in ("TOPBAR_MT_render", "TOPBAR_MT_file_import", "TOPBAR_MT_file_export")}
    return {"geometry_presets": found, "c_arm_sid_sdd": applied, "menus": menus}


def main(argv: list[str]) -> int:
    out = Path(argv[0])
    out.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    build(scene)
    api = importlib.import_module(f"{ADDON}.addon.api")
    arrays, report = {}, {}
    for energy in (70.0, 40.0):
        scene.xray.energy_kev = energy
        result = api.render_scene(scene, write_files=False, update_images=False)
        arrays.update({f"{name}@{energy:g}": array[0] for name, array in result.arrays.items()})
        report["matrix"] = result.scene.geometry.matrices[0].tolist()
        report["detector"] = list(DETECTOR)
    import xraylib

    vessel = scene.objects["Vessel"].evaluated_get(bpy.context.evaluated_depsgraph_get())
    points = np.array([v.co[:] for v in vessel.to_mesh().vertices])
    vessel.to_mesh_clear()
    end = points[points[:, 0] == points[:, 0].min()]  # the end ring (and its cap's copies of it)
    sides = len(np.unique(np.round(np.arctan2(end[:, 2] - VESSEL["z"], end[:, 1]), 6)))

    report.update(boxes_mm=[[[1000.0 * c for c in corner] for corner in box] for box in (BONE_BOX, SOFT_BOX)],
                  vessel_mm={key: 1000.0 * value for key, value in VESSEL.items()}, bevel_sides=sides,
                  channels=sorted(arrays), xraylib=xraylib.__file__, blender=bpy.app.version_string,
                  **presets_and_menus(scene))
    np.savez(out / "images.npz", **arrays)
    (out / "result.json").write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[sys.argv.index("--") + 1:]))
