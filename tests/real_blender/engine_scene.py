"""Runs inside a real Blender (``blender -b --python engine_scene.py -- OUT``): a scene for the
X-ray render engine, saved as ``OUT/engine.blend``, and the truth the host-side test needs.

A NURBS sphere (Bezier along v: an exact sphere) keyframed over frames 1-5, a perspective
camera with every intrinsic off its default (focal length, vertical sensor fit, shift,
resolution percentage, pixel aspect), the engine selected and multilayer EXR output with
``#`` placeholders. ``OUT/engine.json`` holds, per frame, the sphere's centre and Blender's
own camera frame (``camera.data.view_frame(scene=scene)`` in world mm) and the camera's
position: the pixel rays the host computes its chords along, independent of addon/camera.py.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import bpy

FRAMES = (1, 2, 3, 4, 5)
SPHERE_RADIUS_M = 0.03
SPHERE_PATH_M = [(-0.02 + 0.01 * k, 0.003 * k, 0.005 * k - 0.01) for k in range(len(FRAMES))]
TOLERANCE_MM = 0.001


def exact_nurbs_sphere(radius_m: float, location) -> object:
    """Blender's NURBS sphere with Bezier v: every ring an exact circle (see in_blender.py)."""
    bpy.ops.surface.primitive_nurbs_surface_sphere_add(radius=radius_m, location=location)
    sphere = bpy.context.object
    sphere.name = "Sphere"
    sphere.data.splines[0].use_bezier_v = True
    return sphere


def add_camera(scene) -> object:
    """The engine's camera, every intrinsic off its default, at a 60 x 50 (80 %) render of aspect 1.2."""
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    scene.collection.objects.link(cam)
    cam.location = (0.02, -0.7, 0.01)
    cam.rotation_euler = (math.pi / 2 - 0.02, 0.0, 0.03)
    cam.data.lens, cam.data.sensor_height, cam.data.sensor_fit = 80.0, 18.0, "VERTICAL"
    cam.data.shift_x, cam.data.shift_y = -0.05, 0.03
    scene.camera = cam
    render = scene.render
    render.engine = "XRAY_PROJECTOR"
    render.resolution_x, render.resolution_y, render.resolution_percentage = 60, 50, 80
    render.pixel_aspect_x, render.pixel_aspect_y = 1.2, 1.0
    return cam


def multilayer_exr(scene, filepath: str) -> None:
    settings = scene.render.image_settings
    settings.file_format, settings.color_depth, settings.exr_codec = "OPEN_EXR_MULTILAYER", "32", "ZIP"
    scene.render.filepath = filepath


def build(out: Path):
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = FRAMES[0], FRAMES[-1]
    sphere = exact_nurbs_sphere(SPHERE_RADIUS_M, SPHERE_PATH_M[0])
    sphere.xray.material = "WATER"
    for frame, center in zip(FRAMES, SPHERE_PATH_M):
        sphere.location = center
        sphere.keyframe_insert("location", frame=frame)
    cam = add_camera(scene)
    multilayer_exr(scene, str(out / "frames" / "xray_###"))
    scene.xray.output_path_length = True
    scene.xray.tolerance = TOLERANCE_MM  # mm
    return scene, sphere, cam


def camera_frame(scene, cam) -> dict:
    """Blender's own camera frame (``view_frame``) and the camera's place, in world mm."""
    world = cam.matrix_world
    corners = [list(world @ corner * 1000.0) for corner in cam.data.view_frame(scene=scene)]
    return {"frame_mm": corners, "source_mm": [1000.0 * c for c in world.translation]}


def render_size(scene) -> list:
    render = scene.render
    return [render.resolution_x * render.resolution_percentage // 100,
            render.resolution_y * render.resolution_percentage // 100]


def truth(scene, sphere, cam) -> dict:
    frames = {}
    for frame in FRAMES:
        scene.frame_set(frame)
        frames[str(frame)] = {"center_mm": [1000.0 * c for c in sphere.matrix_world.translation],
                              **camera_frame(scene, cam)}
    return {"frames": frames, "size": render_size(scene), "radius_mm": 1000.0 * SPHERE_RADIUS_M,
            "tolerance_mm": TOLERANCE_MM, "blender": bpy.app.version_string}


def main(argv: list[str]) -> int:
    out = Path(argv[0])
    out.mkdir(parents=True, exist_ok=True)
    scene, sphere, cam = build(out)
    report = truth(scene, sphere, cam)
    scene.frame_set(FRAMES[0])
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "engine.blend"))
    (out / "engine.json").write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[sys.argv.index("--") + 1:]))
