"""Runs inside a real Blender (``blender -b --python new_features_in_blender.py -- SCENARIO OUT [NPY]``):
the scenes of tests/real_blender/test_new_features.py, built from Blender's empty file with the
installed extension. Each leaves ``OUT/scene.json``: Blender's own numbers (matrices, camera frame,
sizes in mm) that the host computes its closed-form truths from.

* ``volume OUT NPY``: a volume Empty (X-ray Volume panel, the ``.npy`` NPY, turned and scaled)
  with a mesh cube of higher priority inside it, seen by the engine's camera; label and object
  path-length passes on; saved as ``OUT/volume.blend`` for ``-E XRAY_PROJECTOR -f 1``.
* ``sweep OUT PYLIB``: an exact NURBS sphere under a helix onto a cylindrical detector, the sweep
  operator run as the button runs it: with DICOM on (refused: a curved detector), then with toolkit
  geometry files into ``OUT/files``; the helix onto a flat detector with DICOM, refused while
  Blender's Python lacks pydicom, then with the folder PYLIB (a copy of pydicom) on its path into
  ``OUT/flat``.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import bpy
import numpy as np
from mathutils import Vector

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from engine_scene import add_camera, camera_frame, exact_nurbs_sphere, multilayer_exr, render_size  # noqa: E402

VOXEL_MM = (8.0, 8.0, 9.0)
CT_ANGLES, CT_SCALE = (0.3, -0.2, 0.5), (1.1, 0.9, 1.2)
# the implant: turned as the CT, stretched along its y (about the view direction) so that in some pixels
# its path is longer than the CT's around it
CUBE_SIZE_M, CUBE_CENTER_M, CUBE_SCALE = 0.028, (0.001, -0.001, 0.001), (1.0, 1.6, 1.0)
CT_MU, CUBE_MU, SPHERE_MU = 0.02, 0.05, 0.02  # 1/mm
HELIX = {"views": 4, "arc": 360.0, "pitch": 1.0, "start_z": -20.0, "sid": 800.0, "sdd": 1200.0,
         "detector": [24, 16], "pixel_mm": 4.0, "detector_radius": 1000.0}
SPHERE_RADIUS_M, SPHERE_CENTER_M, TOLERANCE_MM = 0.02, (0.005, -0.003, 0.002), 0.001


def custom(ob, name: str, mu: float) -> None:
    ob.xray.material, ob.xray.custom_name, ob.xray.custom_mu = "CUSTOM", name, mu


def volume_empty(npy: str, shape) -> object:
    """The CT Empty, turned and scaled, placed so that its voxels' box is centred at the origin."""
    ct = bpy.data.objects.new("CT", None)
    ct.empty_display_type = "CUBE"
    bpy.context.scene.collection.objects.link(ct)
    ct.rotation_euler, ct.scale = CT_ANGLES, CT_SCALE
    centre_mm = Vector([(n - 1) / 2 * size for n, size in zip(shape, VOXEL_MM)])  # local mm (the voxels' unit)
    ct.location = -(ct.matrix_basis.to_3x3() @ centre_mm) / 1000.0
    ct.xray.volume_file, ct.xray.volume_unit, ct.xray.volume_voxel_size = npy, "mu", VOXEL_MM
    custom(ct, "ct_stuff", CT_MU)
    return ct


def volume(out: Path, npy: str) -> dict:
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    cam = add_camera(scene)
    multilayer_exr(scene, str(out / "frames" / "xray_###"))
    shape = list(np.load(npy, mmap_mode="r").shape)
    ct = volume_empty(npy, shape)
    bpy.ops.mesh.primitive_cube_add(size=CUBE_SIZE_M, location=CUBE_CENTER_M, rotation=CT_ANGLES)
    cube = bpy.context.object
    cube.scale = CUBE_SCALE
    cube.name = "Implant"
    custom(cube, "implant", CUBE_MU)
    cube.xray.priority = 1
    scene.xray.output_object_path_length = scene.xray.output_label = True
    bpy.context.view_layer.update()
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "volume.blend"))
    metres_to_mm = [[1.0] * 3 + [1000.0]] * 3 + [[1.0] * 4]  # the Empty's local unit is the voxels' mm
    return {"size": render_size(scene), **camera_frame(scene, cam), "shape": shape, "voxel_mm": VOXEL_MM,
            "ct_matrix": [[a * s for a, s in zip(row, scale)] for row, scale in zip(ct.matrix_world, metres_to_mm)],
            "cube_matrix_mm": [[1000.0 * a for a in row[:3]] + [1000.0 * row[3]] for row in cube.matrix_world[:3]]
            + [[0.0, 0.0, 0.0, 1.0]], "cube_half_m": CUBE_SIZE_M / 2, "ct_mu": CT_MU, "cube_mu": CUBE_MU}


def sweep(out: Path, pydicom_dir: str) -> dict:
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    custom(exact_nurbs_sphere(SPHERE_RADIUS_M, SPHERE_CENTER_M), "sphere_stuff", SPHERE_MU)
    props = scene.xray
    props.detector_width, props.detector_height = HELIX["detector"]
    props.pixel_size = (HELIX["pixel_mm"], HELIX["pixel_mm"])
    props.views, props.sid, props.sdd = HELIX["views"], HELIX["sid"], HELIX["sdd"]
    props.geometry, props.arc = "HELICAL", math.radians(HELIX["arc"])
    props.pitch, props.start_z = HELIX["pitch"], HELIX["start_z"]
    props.detector_shape, props.detector_radius = "cylindrical", HELIX["detector_radius"]
    props.tolerance = TOLERANCE_MM
    props.output_line_integral = True
    props.write_files, props.output_dir = True, str(out / "files")
    props.export_toolkit_geometry = True
    props.write_dicom = True  # DICOM's tags and matrices know flat detectors only: refused before rendering
    refused = refusal()
    not_rendered = not (out / "files" / "view_0000.exr").exists()
    props.write_dicom = False
    curved = sorted(bpy.ops.xray_projector.render())
    props.detector_shape, props.write_dicom, props.output_dir = "flat", True, str(out / "no_pydicom")
    without_pydicom = refusal()  # pydicom is not bundled: Blender's Python lacks it until a user adds it
    sys.path.append(pydicom_dir)
    props.output_dir = str(out / "flat")
    flat = sorted(bpy.ops.xray_projector.render())
    return {"operator": curved, "flat_operator": flat, "refused": refused, "not_rendered": not_rendered,
            "without_pydicom": without_pydicom,
            "helix": HELIX, "sphere_mm": [1000.0 * c for c in SPHERE_CENTER_M], "radius_mm": 1000.0 * SPHERE_RADIUS_M,
            "tolerance_mm": TOLERANCE_MM, "mu": SPHERE_MU}


def refusal() -> str:
    """The one-line report of a render the operator refuses."""
    try:
        bpy.ops.xray_projector.render()
    except RuntimeError as exc:
        return str(exc).strip()
    return "not refused"


def main(argv: list[str]) -> int:
    scenario, out = argv[0], Path(argv[1])
    out.mkdir(parents=True, exist_ok=True)
    report = (volume if scenario == "volume" else sweep)(out, argv[2])
    report["blender"] = bpy.app.version_string
    (out / "scene.json").write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[sys.argv.index("--") + 1:]))
