"""Runs inside a real Blender: the live X-ray viewport preview, for tests/real_blender/test_viewport_gui.py.

``blender -b --python viewport_gui.py -- make OUT``: saves ``OUT/viewport.blend``, a NURBS
sphere at the origin seen by a camera, the X-ray Projector engine chosen.

``blender OUT/viewport.blend --python viewport_gui.py -- shoot OUT`` (the GUI, under Xvfb):
from a timer, makes the 3D viewport fill the window with every panel, overlay and gizmo
hidden, looks through the camera in Rendered shading, then grabs the X screen with ``xwd``
each second until the region's middle is darker than its corners (the preview arrived) or 150 s have
passed, and writes ``OUT/screen.xwd`` plus ``OUT/view.json``: the window region's rectangle
(pixels from the bottom left), the screen's height and the region's perspective matrix
(Blender's own, world units to clip space). Then it switches the X-ray geometry overlay on
(every overlay of Blender's own hidden), grabs ``OUT/overlay.xwd`` and quits.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import bpy

SPHERE_RADIUS_M = 0.05
WAIT_S = 40.0


def make(out: Path):
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    bpy.ops.surface.primitive_nurbs_surface_sphere_add(radius=SPHERE_RADIUS_M, location=(0.0, 0.0, 0.0))
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(camera)
    camera.location = (0.0, -0.6, 0.0)
    camera.rotation_euler = (1.5707963267948966, 0.0, 0.0)  # looking along +y at the sphere
    camera.data.lens = 50.0
    camera.data.show_passepartout = False  # it greys the region outside the camera frame
    scene.camera = camera
    scene.render.resolution_x, scene.render.resolution_y = 1280, 800  # the frame fills the screen's region
    scene.render.engine = "XRAY_PROJECTOR"
    scene.view_settings.view_transform = "Standard"  # the display shows the transmission itself (sRGB)
    xray = scene.xray  # the geometry the overlay draws (lengths in mm)
    xray.sid, xray.sdd = 700.0, 1100.0
    xray.detector_width, xray.detector_height = 400, 300
    xray.pixel_size = (1.0, 1.0)
    xray.views, xray.start_angle, xray.preview_view = 4, 0.0, 0
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "viewport.blend"))


def view3d():
    window = bpy.context.window_manager.windows[0]
    area = next(a for a in window.screen.areas if a.type == "VIEW_3D")
    return window, area


def prepare_view():
    window, area = view3d()
    with bpy.context.temp_override(window=window, area=area):
        bpy.ops.screen.screen_full_area(use_hide_panels=True)
    window, area = view3d()
    space = area.spaces.active
    space.overlay.show_overlays = False
    space.show_gizmo = False
    space.show_region_header = space.show_region_tool_header = False  # they overlap the region
    space.region_3d.view_perspective = "CAMERA"
    with bpy.context.temp_override(window=window, area=area, region=_window_region(area)):
        bpy.ops.view3d.view_center_camera()  # the camera frame fills the region
    space.shading.type = "RENDERED"


def _window_region(area):
    return next(r for r in area.regions if r.type == "WINDOW")


def grab(out: Path, name: str = "screen.xwd"):
    subprocess.run(f"xwd -root -silent -display {os.environ['DISPLAY']} > {out / name}", shell=True, check=True)


def show_geometry_overlay():
    """*Show Geometry* on, with Blender's own overlays on (Python draw handlers are among them) but
    each of them hidden, so only the X-ray overlay is drawn over the preview."""
    _, area = view3d()
    overlay = area.spaces.active.overlay
    overlay.show_overlays = True
    for name in ("show_floor", "show_axis_x", "show_axis_y", "show_axis_z", "show_cursor", "show_text",
                 "show_stats", "show_extras", "show_object_origins", "show_outline_selected",
                 "show_relationship_lines", "show_annotation"):
        setattr(overlay, name, False)
    bpy.context.scene.xray.show_geometry_overlay = True


def sphere_shown(out: Path, rect: dict, screen_height: int) -> bool:
    """Whether the region's middle (where the sphere is) is clearly darker than its corners."""
    sys.path.insert(0, str(Path(__file__).parent))
    from xwd import read_xwd, crop_region

    grey = crop_region(read_xwd(out / "screen.xwd"), rect, screen_height).mean(axis=-1)
    height, width = grey.shape
    middle = grey[height // 2 - 2:height // 2 + 3, width // 2 - 2:width // 2 + 3].mean()
    corners = [grey[:5, :5].mean(), grey[:5, -5:].mean(), grey[-5:, :5].mean(), grey[-5:, -5:].mean()]
    return bool(middle < min(corners) - 20.0)


def record(out: Path) -> tuple[dict, int]:
    window, area = view3d()
    region = _window_region(area)
    rect = {"x": region.x, "y": region.y, "width": region.width, "height": region.height}
    matrix = [list(row) for row in area.spaces.active.region_3d.perspective_matrix]
    view = {"region": rect, "screen_height": window.height, "perspective_matrix": matrix,
            "blender": bpy.app.version_string}
    (out / "view.json").write_text(json.dumps(view))
    return rect, window.height


def shoot(out: Path):
    state = {"started": None}

    def step():
        if state["started"] is None:
            prepare_view()
            state["started"] = time.monotonic()
            return 1.0
        for area in bpy.context.window_manager.windows[0].screen.areas:
            area.tag_redraw()
        rect, screen_height = record(out)
        if state.get("overlay"):
            grab(out, "overlay.xwd")
            bpy.ops.wm.quit_blender()
            return None
        grab(out)
        if not sphere_shown(out, rect, screen_height) and time.monotonic() - state["started"] < WAIT_S:
            return 1.0
        print("viewport_gui: grabbed after", round(time.monotonic() - state["started"], 1), "s", flush=True)
        show_geometry_overlay()
        state["overlay"] = True
        return 1.0

    bpy.app.timers.register(step, first_interval=1.0)


def main():
    argv = sys.argv[sys.argv.index("--") + 1:]
    command, out = argv[0], Path(argv[1])
    out.mkdir(parents=True, exist_ok=True)
    {"make": make, "shoot": shoot}[command](out)


main()
