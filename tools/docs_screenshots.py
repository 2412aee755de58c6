"""Runs inside Blender: the screenshots of docs/blender.md's walk-through (tools/docs_screenshots.sh).

``blender -b --python tools/docs_screenshots.py -- make OUT`` saves ``OUT/walkthrough.blend``, the
walk-through's scene: Blender's default scene with the cube replaced by a NURBS sphere of soft
tissue holding a mesh cylinder of bone (a Blender material "Bone" set to Cortical Bone), the
sphere keyed to move over frames 1-24, the X-ray Projector engine chosen, the circular geometry
fitted to the objects.

``blender OUT/walkthrough.blend --python tools/docs_screenshots.py -- shoot OUT`` (the GUI, under
Xvfb): from a timer, one step a few seconds apart each, sets up the window for a shot, grabs the X
screen with ``xwd`` (Blender's own screen.screenshot writes black images under Xvfb with mesa),
crops the area the shot is about and writes it as ``OUT/<name>.png``; then quits.
"""

from __future__ import annotations

import math
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import bpy
import mathutils
import numpy as np

MODE, OUT = sys.argv[sys.argv.index("--") + 1], Path(sys.argv[sys.argv.index("--") + 2])
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "real_blender"))
WAIT_S = 3.0  # between setting up a shot and grabbing it: Blender redraws, the preview renders


# --------------------------------------------------------------------------- the scene


def make():
    bpy.ops.wm.read_homefile()  # Blender's default scene and its Layout workspace
    scene = bpy.context.scene
    for name in ("Cube", "Light"):  # the X-ray scene needs neither
        bpy.data.objects.remove(bpy.data.objects[name], do_unlink=True)
    bpy.ops.surface.primitive_nurbs_surface_sphere_add(radius=0.12, location=(0.0, 0.0, 0.0))
    sphere = bpy.context.object
    sphere.name = "Body"
    for frame, x in ((1, -0.05), (24, 0.05)):
        sphere.location.x = x
        sphere.keyframe_insert("location", frame=frame)
    bpy.ops.mesh.primitive_cylinder_add(radius=0.03, depth=0.2, location=(0.0, 0.0, 0.0))
    bone = bpy.context.object
    bone.name = "Bone"
    bone.parent = sphere
    material = bpy.data.materials.new("Bone")
    material.xray.material = "BONE"
    bone.data.materials.append(material)
    bone.xray.priority = 1  # the bone owns the segments it shares with the body
    scene.frame_start, scene.frame_end = 1, 24
    scene.render.engine = "XRAY_PROJECTOR"
    scene.render.resolution_x, scene.render.resolution_y = 480, 360
    scene.view_settings.view_transform = "Standard"
    camera = bpy.data.objects["Camera"]
    camera.location, camera.rotation_euler = (0.0, -1.2, 0.0), (math.pi / 2, 0.0, 0.0)
    camera.data.lens = 60.0
    xray = scene.xray
    xray.detector_width, xray.detector_height, xray.views = 160, 120, 24
    xray.write_files = False
    bpy.ops.xray_projector.fit_geometry()
    bpy.context.view_layer.objects.active = bone
    bpy.ops.wm.save_as_mainfile(filepath=str(OUT / "walkthrough.blend"))


# --------------------------------------------------------------------------- grabbing


def write_png(path: Path, rgb: np.ndarray) -> None:
    """An 8-bit RGB PNG of ``rgb`` (H, W, 3), row 0 the top."""
    height, width, _ = rgb.shape
    raw = np.hstack([np.zeros((height, 1), np.uint8), rgb.reshape(height, width * 3)])  # filter 0 per row

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw.tobytes(), 9))
    path.write_bytes(png + chunk(b"IEND", b""))


def grab_area(name: str, area) -> None:
    """``OUT/name.png``: the pixels of ``area`` on the X screen now."""
    from xwd import read_xwd

    dump = OUT / "screen.xwd"
    win = window()
    win.cursor_warp(win.width - 1, 0)  # no tooltip under the pointer
    subprocess.run(f"xwd -root -silent -display {os.environ['DISPLAY']} > {dump}", shell=True, check=True)
    screen = read_xwd(dump)
    top = screen.shape[0] - (area.y + area.height)
    write_png(OUT / f"{name}.png", np.ascontiguousarray(screen[top:top + area.height, area.x:area.x + area.width]))
    print(f"docs_screenshots: {name}", flush=True)


def window():
    return bpy.context.window_manager.windows[0]


def properties_editor():
    """The large area as a Properties editor (its tabs exist once it has been drawn); nothing to grab."""
    main_area("PROPERTIES")


def properties(context: str, pages: int = 0):
    """The Properties editor on tab ``context``, scrolled down ``pages`` pages."""
    area = main_area("PROPERTIES")
    area.spaces.active.context = context
    region = next(r for r in area.regions if r.type == "WINDOW")
    with bpy.context.temp_override(window=window(), area=area, region=region):
        for _ in range(pages):
            bpy.ops.view2d.scroll_down(page=True)
    area.tag_redraw()
    return area


def main_area(kind: str):
    """The Layout's large area (the 3D viewport) as an editor of ``kind``."""
    area = max(window().screen.areas, key=lambda a: a.width * a.height)
    area.type = kind
    return area


# --------------------------------------------------------------------------- the shots, in order


def shot_engine():
    return "render_engine", properties("RENDER")


def output_tab():
    properties("OUTPUT")  # laid out at the next redraw: only then can it scroll


def shot_panels():
    return "xray_panels", properties("OUTPUT", pages=1)  # below Blender's Format, Frame Range, Output


def shot_material():
    return "material", properties("MATERIAL")


def shot_render_result():
    bpy.ops.render.render()  # F12 (blocking here: the shot follows it)
    area = main_area("IMAGE_EDITOR")
    space = area.spaces.active
    space.image = bpy.data.images["Render Result"]  # its header lists the passes (Combined shown)
    with bpy.context.temp_override(window=window(), area=area, region=area.regions[-1]):
        bpy.ops.image.view_all(fit_view=True)
    return "render_result", area


def shot_viewport():
    area = main_area("VIEW_3D")
    space = area.spaces.active
    space.shading.type = "RENDERED"
    view = space.region_3d
    view.view_perspective = "PERSP"
    view.view_location = (0.0, 0.0, 0.0)
    # from above at 35° off the vertical: the gantry circles open, no horizon in view
    view.view_rotation = mathutils.Euler((0.6, 0.0, 0.5)).to_quaternion()
    view.view_distance = 1.6
    bpy.context.scene.xray.show_geometry_overlay = True
    bpy.data.objects["Camera"].hide_set(True)  # its drawing (frame, black up-triangle) would hide the overlay
    return "viewport_preview", area


def shot_sweep():
    area = main_area("IMAGE_EDITOR")
    with bpy.context.temp_override(window=window(), area=area):
        bpy.ops.xray_projector.render("EXEC_DEFAULT")  # switches the editor to the line integral
    bpy.context.scene.xray.preview_view = 6
    with bpy.context.temp_override(window=window(), area=area, region=area.regions[-1]):
        bpy.ops.image.view_all(fit_view=True)
    return "ct_sweep", area


SHOTS = [properties_editor, shot_engine, output_tab, shot_panels, shot_material, shot_render_result, shot_viewport,
         shot_sweep]


def shoot():
    pending: list = []

    def step():
        try:
            if pending:
                grab_area(*pending.pop())
            if SHOTS:
                shot = SHOTS.pop(0)()
                if shot is not None:
                    pending.append(shot)
                return WAIT_S
        except Exception:  # a failed shot ends the run (the shell entry misses its file) instead of hanging
            import traceback

            traceback.print_exc()
        bpy.ops.wm.quit_blender()
        return None

    bpy.app.timers.register(step, first_interval=WAIT_S)


{"make": make, "shoot": shoot}[MODE]()
