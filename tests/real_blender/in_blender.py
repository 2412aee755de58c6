"""Runs inside a real Blender (``blender -b --python in_blender.py -- SCENARIO OUT``).

Builds a scenario scene from Blender's empty file with the installed extension,
runs the add-on's operator with *Write Files* on (as a user would press the
button), and leaves in OUT what the host-side tests check:

* ``scenario.json``: the operator's result, the scene's own numbers (sphere centre per
  frame, cube centre and size, in mm) and the material names;
* ``images.npz``: every view of every "X-ray ..." Blender image, read back from Blender
  (row 0 the top, as the engine's arrays);
* the EXR files, previews and geometry.json the operator wrote into ``OUT/files``.

Scenarios: ``sphere`` (a NURBS sphere keyframed over frames 1-5, alone) and
``sphere_cube`` (the same, beside a static mesh cube of another material).
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import bpy
import numpy as np

ADDON = "bl_ext.user_default.xray_projector"
FRAMES = (1, 2, 3, 4, 5)
SPHERE_RADIUS_M = 0.03
# The sphere's centre at each frame (metres): it moves in x and z, every frame keyed.
SPHERE_PATH_M = [(-0.015 + 0.0075 * k, 0.002 * k, 0.004 * k - 0.018) for k in range(len(FRAMES))]
TOLERANCE_M = 1e-6  # 0.001 mm between the NURBS sphere and its tessellation
CUBE_SIZE_M = 0.016
CUBE_CENTER_M = (0.004, -0.003, 0.038)  # above the sphere's highest point (z 0.028 m): they never meet


def build(scenario: str, out: Path):
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = FRAMES[0], FRAMES[-1]
    bpy.ops.surface.primitive_nurbs_surface_sphere_add(radius=SPHERE_RADIUS_M, location=SPHERE_PATH_M[0])
    sphere = bpy.context.object
    sphere.name = "Sphere"
    # Blender's NURBS sphere is a sphere only along u (Bezier arcs); around v its cyclic
    # uniform knots bulge between the control points. Bezier v (points 0, 2, ... on the
    # sphere, weights 1/sqrt(2) between) makes every ring an exact circle too.
    sphere.data.splines[0].use_bezier_v = True
    sphere.xray.material = "WATER"
    for frame, center in zip(FRAMES, SPHERE_PATH_M):
        sphere.location = center
        sphere.keyframe_insert("location", frame=frame)
    objects = {"Sphere": {"center_mm": [[1000.0 * c for c in center] for center in SPHERE_PATH_M],
                          "radius_mm": 1000.0 * SPHERE_RADIUS_M, "tolerance_mm": 1000.0 * TOLERANCE_M}}
    if scenario == "sphere_cube":
        bpy.ops.mesh.primitive_cube_add(size=CUBE_SIZE_M, location=CUBE_CENTER_M)
        cube = bpy.context.object
        cube.name = "Cube"
        cube.xray.material = "BONE"
        objects["Cube"] = {"center_mm": [1000.0 * c for c in CUBE_CENTER_M], "size_mm": 1000.0 * CUBE_SIZE_M}
    props = scene.xray
    props.detector_width, props.detector_height = 48, 40
    props.pixel_size = (4.0, 4.0)  # mm
    props.views = 2
    props.tolerance = 1000.0 * TOLERANCE_M  # mm
    props.time_mode = "EVERY_FRAME"
    props.output_path_length = True
    props.output_line_integral = True
    props.write_files = True
    props.output_dir = str(out / "files")
    return scene, objects


def blender_images(scene) -> dict:
    """Every view of every X-ray image, as Blender holds it (stepping the Shown View)."""
    images = importlib.import_module(f"{ADDON}.addon.images")
    count = len(list(Path(scene.xray.output_dir).glob("view_*.exr")))  # one file per rendered view
    views: dict = {}
    for k in range(count):
        scene.xray.preview_view = k  # its update callback shows view k
        for image in bpy.data.images:
            if image.name.startswith(images.IMAGE_PREFIX):
                views.setdefault(image.name[len(images.IMAGE_PREFIX):], []).append(images.image_array(image))
    return {name: np.stack(stack) for name, stack in views.items()}


def main(argv: list[str]) -> int:
    scenario, out = argv[0], Path(argv[1])
    out.mkdir(parents=True, exist_ok=True)
    scene, objects = build(scenario, out)
    result = bpy.ops.xray_projector.render()
    report = {"operator": sorted(result), "objects": objects, "blender": bpy.app.version_string,
              "python": sys.version.split()[0], "numpy": np.__version__}
    if "FINISHED" in result:
        np.savez(out / "images.npz", **blender_images(scene))
    (out / "scenario.json").write_text(json.dumps(report, indent=1))
    return 0 if "FINISHED" in result else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[sys.argv.index("--") + 1:]))
